"""The script port (TCP 30003): URScript text in, programs started on the controller.

A client sends ``def name(): ... end`` blocks (a program; it replaces the running one)
or single statements. ur_rtde uploads its ``rtde_control`` script, which runs as the
``ControlScript`` emulation (drivers/ursim/control_script.py); other programs run as
``GenericProgram`` (drivers/ursim/programs.py).
"""
from __future__ import annotations

import logging
import re
import socket

from drivers.ursim.control_script import RT_CMDS, STOP_SCRIPT, ControlScript
from drivers.ursim.net import ConnectionServer
from drivers.ursim.programs import (
    _NUM,
    GenericProgram,
    IdleProgram,
    Program,
    move_path,
    parse_move,
    program_name,
    register_offset,
    split_programs,
)

log = logging.getLogger("ursim.script")

PORT = 30003

__all__ = ["PORT", "RT_CMDS", "STOP_SCRIPT", "ControlScript", "GenericProgram", "IdleProgram", "Program",
           "ScriptServer", "make_program", "move_path", "parse_move", "program_name", "register_offset",
           "split_programs"]


def make_program(text: str):
    if "RTDE Control Script" in text or program_name(text) == "rtde_control":
        return ControlScript(text)
    return GenericProgram(text)


# -- the port ------------------------------------------------------------------------------
class ScriptServer(ConnectionServer):
    """Accepts script clients; each connection's text is split into programs and statements."""

    thread_name = "script-conn"

    def handle(self, sock: socket.socket) -> None:
        buf = ""
        while True:
            data = sock.recv(65536)
            if not data:
                return
            buf += data.decode("utf-8", "replace")
            items, buf = split_programs(buf)
            for kind, text in items:
                self._run(kind, text)

    def _run(self, kind: str, text: str) -> None:
        ctl = self.ctl
        if kind == "program":
            ctl.submit_program(make_program(text))
            return
        mv = parse_move(text)
        m = re.match(r"(stopl|stopj)\((" + _NUM + r")", text)
        if m or mv is not None:
            # A secondary statement that moves the arm: run it as a one-line program.
            ctl.submit_program(make_program(f"def statement():\n  {text}\nend\n"), "statement")
        elif text.startswith("protective_stop"):
            ctl.protective_stop("protective_stop() sent to the script port")
        elif text.startswith("textmsg"):
            ctl.log_event(f"textmsg {text[8:-1]}")
        else:
            ctl.log_event(f"script port statement not simulated: {text[:80]}")

