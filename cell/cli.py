"""`dlo-cell` entry point: one subcommand per module, imported only when used.

Each subcommand module exposes ``configure(parser)`` and ``run(args) -> int``.
Bad input (``ConfigError``, argparse errors) prints one line and exits 2; no
traceback reaches the operator.
"""
from __future__ import annotations

import argparse
import importlib
import os
import sys

from planning.validate import ConfigError

# name -> (module, one-line help)
COMMANDS: dict[str, tuple[str, str]] = {
    "plan": ("cell.commands.plan", "plan a placement job: elastica stages I-III, JSON and plot"),
    "run": ("cell.commands.run", "run a placement job on the cell (or --dry-run on the mocks)"),
    "measure": ("cell.commands.measure", "measure the held strip's bending stiffness on the cell (cantilever sag)"),
    "replay": ("cell.commands.replay", "re-run perception and decisions on a recorded session MCAP"),
    "adapt": ("cell.commands.adapt", "learn the job's appearance (strip vs scene colours) from a session's LOAD frames"),
    "calibrate": ("vision.commands.calibrate", "camera intrinsics from board images"),
    "register": ("vision.commands.register", "register the tray or the camera in the robot base frame"),
    "dataset": ("vision.commands.dataset", "generate the synthetic and camera-like datasets"),
    "train": ("vision.commands.train", "train the segmenter or the elastica regressor"),
    "eval-vision": ("vision.commands.eval_vision", "evaluate the perception pipeline, write thresholds.yaml"),
    "thresholds": ("cell.commands.thresholds", "derive thresholds.yaml from sessions of nominal placements"),
    "ursim": ("drivers.ursim.command", "start the loopback UR controller simulator"),
}


class OneLineParser(argparse.ArgumentParser):
    def error(self, message):  # argparse's default prints the usage too
        self.exit(2, f"{self.prog}: error: {message} (fix: see '{self.prog} --help')\n")


def _top_help() -> str:
    width = max(len(n) for n in COMMANDS)
    lines = ["usage: dlo-cell COMMAND [options]", "", "commands:"]
    lines += [f"  {n:<{width}}  {h}" for n, (_, h) in COMMANDS.items()]
    lines += ["", "'dlo-cell COMMAND --help' shows a command's options."]
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    os.environ.setdefault("YOLO_OFFLINE", "1")  # ultralytics: never reach the network
    argv = list(sys.argv[1:] if argv is None else argv)
    if not argv or argv[0] in ("-h", "--help"):
        print(_top_help())
        return 0 if argv else 2
    name = argv[0]
    if name not in COMMANDS:
        print(f"dlo-cell: error: unknown command {name!r} (fix: one of {', '.join(COMMANDS)})", file=sys.stderr)
        return 2
    module_name, helptext = COMMANDS[name]
    try:
        module = importlib.import_module(module_name)
    except ModuleNotFoundError as e:
        if e.name and module_name.startswith(e.name):
            print(f"dlo-cell: error: command {name!r} is not available in this build", file=sys.stderr)
            return 2
        raise
    parser = OneLineParser(prog=f"dlo-cell {name}", description=helptext)
    module.configure(parser)
    try:
        args = parser.parse_args(argv[1:])
        return int(module.run(args) or 0)
    except ConfigError as e:
        print(f"dlo-cell {name}: error: {e}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"dlo-cell {name}: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
