"""The campaign benches' shared runner: jobs in-process or as Ray tasks, results streamed, resumable.

``bench/campaign.py`` and ``bench/plan_follow.py`` describe each job as a ``spec`` (a JSON-able
dict made in the driver from the seed and the job index alone) and name a module-level function
``"module:function"`` that runs one spec and returns its row. This module runs the specs:

- ``--workers 0`` (or no Ray installed): one after the other in this process, the baseline;
- ``--workers N``: as Ray tasks on a local Ray of N CPUs started for the run (loopback only, no
  dashboard, the workers' logs kept out of the driver's output);
- ``--address HOST:PORT`` (or ``auto``): on that Ray cluster; the repository (less .venv, .git
  and runs/) travels to the workers as the job's ``working_dir``; every node needs the project's
  dependencies (``pip install -e '.[scale]'``)::

      head$    ray start --head --port 6379 --disable-usage-stats --include-dashboard=false
      node$    ray start --address HEAD:6379 --disable-usage-stats
      head$    .venv/bin/python bench/campaign.py --n 1000 --address HEAD:6379 --out runs/c1000.jsonl
               (interrupted: the same command with --resume)

Rows stream to one JSON-lines file as they finish (a header line naming the campaign, then one
row per job), and ``<out>.summary.json`` holds the summary and the rows in job order at the end.
``--resume`` reads the file, keeps its rows and runs only the jobs it lacks; the header must
name the same campaign (seed, draws, bounds, engine, ...), else one line says which option
differs. The jobs are the same for any worker count because nothing but (seed, index) feeds a
job's randomness (``job_rng``) and the driver draws all of them before any runs.

Ray is the optional extra ``pip install -e '.[scale]'``.
"""
from __future__ import annotations

import argparse
import importlib
import json
import math
import os
import socket
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

from planning.validate import ConfigError

# streams of a job's randomness: the job itself (geometry, food, friction of the job) and the
# strip's model error are drawn from separate streams, so bounds that draw more (a rest
# curvature) leave the jobs' geometry as it was
STREAM_JOB, STREAM_MODEL_ERROR = 0, 1
# row keys that depend on the machine, not on the job (left out when runs are compared)
TIMING_KEYS = frozenset({"wall", "cpu", "worker", "plan_s"})
SHIP_EXCLUDES = [".venv", ".git", "runs", "*.mcap", "__pycache__", ".hypothesis", ".pytest_cache",
                 "*.egg-info", ".ruff_cache"]
FORMAT = "dlo-cell-campaign/1"
LOCAL_START_TRIES = 3      # starts of a local Ray before its start-up timeout is the run's error


def job_rng(seed: int, index: int, stream: int) -> np.random.Generator:
    """The generator of job ``index``'s ``stream``: a function of (seed, index, stream) only.

    (index, stream) is the SeedSequence's spawn key, not more entropy words: numpy pads entropy
    with zeros, so ``default_rng([seed, i, 0])`` would be the very stream of ``default_rng([seed, i])``
    (plan_follow's length error) and ``default_rng([seed, 0, 0])`` that of ``default_rng(seed)``."""
    return np.random.default_rng(np.random.SeedSequence(int(seed), spawn_key=(int(index), int(stream))))


def ray_available() -> str | None:
    """None when Ray can be imported, else why not (one line)."""
    try:
        import ray  # noqa: F401
    except ImportError as e:
        return f"Ray is not installed ({e}); fix: pip install -e '.[scale]'"
    return None


def check_engine(engine: str) -> None:
    """Raise ConfigError (one line) when ``engine`` cannot be made on this machine."""
    from drivers.sim.engine import ENGINES
    if engine not in ENGINES:
        raise ConfigError(f"--engine: unknown engine {engine!r} (fix: one of {', '.join(ENGINES)})")
    if engine == "mujoco":
        try:
            importlib.import_module("drivers.sim.mujoco_strip")
        except ImportError as e:
            raise ConfigError(f"--engine mujoco: the MuJoCo strip is not importable ({e}); "
                              "fix: pip install -e '.[dev]' or --engine rod") from None


# ----------------------------------------------------------------------------- options
def add_arguments(ap: argparse.ArgumentParser, default_out: str) -> None:
    """The options both campaign scripts share (how to run and what the model error draws)."""
    ap.add_argument("--workers", type=int, default=None,
                    help="local Ray workers (default: this machine's CPU count when Ray is installed); "
                         "0 = sequential in this process")
    ap.add_argument("--address", help="run on this Ray cluster: its head's HOST:PORT, or auto on one of its nodes "
                                      "(ray://HOST:10001 from outside it needs ray[client])")
    ap.add_argument("--out", default=default_out, help="results, one JSON row per line as jobs finish "
                                                       "(and OUT.summary.json at the end)")
    ap.add_argument("--resume", action="store_true", help="keep the rows already in --out and run only the rest")
    ap.add_argument("--compare", action="store_true",
                    help="run the campaign sequentially, then on 1 and 2 local Ray workers; print the wall times")
    ap.add_argument("--only", type=int, nargs="*", help="run only these job indices (the same draws as the full run)")
    ap.add_argument("--engine", default="rod", help="physics of the true strip: rod or mujoco (sim.engine)")
    ap.add_argument("--rest-curvature", type=float, metavar="A",
                    help="rad: draw the strip's rest curvature in [-A, A] (both signs; over sim.bounds)")
    ap.add_argument("--friction-scale", type=float, nargs=2, metavar=("LO", "HI"),
                    help="draw the true friction as [LO, HI] of the job's (over sim.bounds)")
    ap.add_argument("--draws", choices=("per-job", "sequential"), default="per-job",
                    help="per-job: each job's randomness from (seed, index) alone; sequential: one stream "
                         "through all jobs, as the scripts drew before (the older figures' jobs)")


def bounds_doc(config_bounds: dict, args) -> dict:
    """sim.bounds with the command line's overrides (validated by ModelErrorBounds)."""
    from drivers.sim.model_error import ModelErrorBounds
    doc = dict(config_bounds or {})
    if args.rest_curvature is not None:
        a = float(args.rest_curvature)
        if not math.isfinite(a) or a < 0:
            raise ConfigError(f"--rest-curvature: must be a magnitude >= 0 rad, got {args.rest_curvature:g} "
                              "(fix: e.g. --rest-curvature 0.3 for [-0.3, 0.3])")
        doc["rest_curvature"] = [-a, a]
    if args.friction_scale is not None:
        lo, hi = (float(v) for v in args.friction_scale)
        doc["friction_scale"] = [lo, hi]
    ModelErrorBounds.from_config(doc, "sim.bounds (with the command line's overrides)")
    return doc


def validate_run_options(args) -> None:
    if args.workers is not None and args.workers < 0:
        raise ConfigError(f"--workers: must be >= 0, got {args.workers} (fix: 0 for sequential, N for N workers)")
    if args.compare and (args.address or args.resume):
        raise ConfigError("--compare: runs locally from scratch (fix: drop --address/--resume)")
    if args.address and args.workers == 0:
        raise ConfigError("--address: needs Ray (fix: drop --workers 0)")
    if args.n is not None and args.n < 0:
        raise ConfigError(f"--n: must be >= 0, got {args.n}")
    check_engine(args.engine)
    if args.address:
        _reachable(args.address)


# ----------------------------------------------------------------------------- results file
def _plain(v):
    """JSON-able, with NaN/inf as null (a strict JSON file)."""
    if isinstance(v, dict):
        return {str(k): _plain(x) for k, x in v.items()}
    if isinstance(v, (list, tuple)):
        return [_plain(x) for x in v]
    if isinstance(v, (np.floating, float)):
        f = float(v)
        return f if math.isfinite(f) else None
    if isinstance(v, (np.integer,)):
        return int(v)
    if isinstance(v, np.bool_):
        return bool(v)
    if isinstance(v, np.ndarray):
        return _plain(v.tolist())
    if v is None or isinstance(v, (str, int, bool)):
        return v
    return str(v)


def summary_path(out: Path) -> Path:
    return out.with_name(out.name.rsplit(".", 1)[0] + ".summary.json") if "." in out.name \
        else out.with_name(out.name + ".summary.json")


class ResultsFile:
    """JSON lines: ``{"format", "campaign": identity}`` then one row per finished job."""

    def __init__(self, path: Path, identity: dict, resume: bool):
        self.path = Path(path)
        self.identity = _plain(identity)
        self.done: dict[int, dict] = {}
        self.path.parent.mkdir(parents=True, exist_ok=True)
        if resume and self.path.exists():
            self._load()
        lines = [json.dumps({"format": FORMAT, "campaign": self.identity})]
        lines += [json.dumps(r) for _, r in sorted(self.done.items())]
        # rewritten whole (a torn last line from a killed run is dropped), then appended to
        tmp = self.path.with_name(self.path.name + ".tmp")
        tmp.write_text("\n".join(lines) + "\n")
        os.replace(tmp, self.path)
        self._fh = open(self.path, "a")  # noqa: SIM115 - open for the whole run; close() ends it

    def _load(self) -> None:
        text = self.path.read_text().splitlines()
        try:
            head = json.loads(text[0]) if text else None
        except json.JSONDecodeError:
            head = None
        if not isinstance(head, dict) or head.get("format") != FORMAT:
            raise ConfigError(f"--resume: {self.path} is not a campaign results file "
                              "(fix: another --out, or drop --resume to start it again)")
        old = head.get("campaign", {})
        for k in sorted(set(old) | set(self.identity)):
            if old.get(k) != self.identity.get(k):
                raise ConfigError(f"--resume: {self.path} holds another campaign ({k}: {old.get(k)!r} there, "
                                  f"{self.identity.get(k)!r} now; fix: the same options, or another --out)")
        for line in text[1:]:
            try:
                row = json.loads(line)
            except json.JSONDecodeError:
                continue                      # a row cut short when the run was killed: run it again
            if isinstance(row, dict) and isinstance(row.get("index"), int) and "infra_error" not in row:
                self.done[row["index"]] = row

    def write(self, row: dict) -> None:
        self._fh.write(json.dumps(_plain(row)) + "\n")
        self._fh.flush()

    def close(self) -> None:
        self._fh.close()


# ----------------------------------------------------------------------------- running
def run_spec(entry: str, context: dict, spec: dict) -> dict:
    """One job: ``entry``'s function on the spec, its row with the index, name, wall time and where it ran.
    An exception in the job is the job's result (a crash row), not the campaign's end."""
    mod, fn = entry.split(":")
    func = getattr(importlib.import_module(mod), fn)
    t0, c0 = time.perf_counter(), time.process_time()
    try:
        row = dict(func(context, spec))
    except ConfigError:
        raise
    except Exception as e:  # noqa: BLE001 - a crashed job is reported with its reason
        row = {"state": "CRASH", "success": False, "reason": f"{type(e).__name__}: {e}"}
    # cpu: this process's CPU seconds for the job (on a shared host the wall time says how busy
    # the others were; the CPU time says what the job cost)
    return {"index": spec["index"], "job": spec["name"], **row, "wall": time.perf_counter() - t0,
            "cpu": time.process_time() - c0, "worker": f"{socket.gethostname()}:{os.getpid()}"}


@dataclass
class RunStats:
    mode: str                 # "sequential", "ray-local-N", "ray-cluster"
    rows: list = field(default_factory=list)      # every row, job order (resumed ones included)
    ran: int = 0              # jobs run by this call
    startup_s: float = 0.0    # Ray start-up and connection
    jobs_s: float = 0.0       # from the first submission to the last row
    total_s: float = 0.0


def _reachable(address: str, timeout: float = 5.0) -> None:
    """A HOST:PORT cluster address answers a TCP connect (ray.init would retry it for minutes)."""
    hostport = address.split("://", 1)[-1]
    if hostport == "auto" or ":" not in hostport:
        return
    host, _, port = hostport.rpartition(":")
    try:
        socket.create_connection((host, int(port)), timeout=timeout).close()
    except (OSError, ValueError) as e:
        raise ConfigError(f"--address {address}: nothing answers there ({e}); fix: start the cluster's head "
                          "(ray start --head --port PORT) or give its HOST:PORT") from None


def _init_ray(workers: int, address: str | None):
    import ray
    os.environ.setdefault("RAY_USAGE_STATS_ENABLED", "0")
    common = {"include_dashboard": False, "log_to_driver": False, "logging_level": "ERROR",
              "configure_logging": True}
    if address:
        _reachable(address)
        try:
            ray.init(address=address, runtime_env={"working_dir": str(ROOT), "excludes": SHIP_EXCLUDES}, **common)
        except (ConnectionError, RuntimeError, ValueError) as e:
            raise ConfigError(f"--address {address}: no Ray cluster there ({str(e).splitlines()[0][:160]}); "
                              "fix: start one (ray start --head) or give its HOST:PORT") from None
    else:
        # a fresh local instance of our own ("local": never one found running on the machine,
        # which address=None would join), N CPUs, no dashboard, no usage report; its workers
        # import the project from this checkout. (Ray 2.61 resolves a 127.0.0.1 node address to
        # the host's own and its servers listen on the node's interfaces, token-authenticated;
        # nothing here connects beyond this machine.)
        # (the raylet started by init passes its environment to the workers; the caller's is put back)
        before = os.environ.get("PYTHONPATH")
        paths = [p for p in (before or "").split(os.pathsep) if p]
        os.environ["PYTHONPATH"] = os.pathsep.join([str(ROOT), *[p for p in paths if p != str(ROOT)]])
        try:
            for attempt in range(LOCAL_START_TRIES):
                try:
                    ray.init(address="local", num_cpus=workers, **common)
                    break
                except Exception as e:  # Ray raises a bare Exception for this
                    # Ray 2.61 waits a fixed 30 s for its raylet to register (ray/_private/node.py); on a
                    # host loaded 6x over its cores that can run out: start it again, the same way
                    if "timed out during startup" not in str(e) or attempt == LOCAL_START_TRIES - 1:
                        raise
                    ray.shutdown()
                    print(f"campaign_runner: the local Ray did not start in time (try {attempt + 1} of "
                          f"{LOCAL_START_TRIES}, host load {os.getloadavg()[0]:.1f}); starting it again",
                          file=sys.stderr)
        finally:
            if before is None:
                os.environ.pop("PYTHONPATH", None)
            else:
                os.environ["PYTHONPATH"] = before
    return ray


def run_jobs(entry: str, context: dict, specs: list[dict], *, workers: int, address: str | None,
             out: Path, identity: dict, resume: bool = False, on_row=None) -> RunStats:
    """Run ``specs`` (sequentially when ``workers`` == 0 and no ``address``), stream the rows to
    ``out``, call ``on_row(row)`` as each finishes; the rows of every spec in job order."""
    t0 = time.perf_counter()
    res = ResultsFile(out, identity, resume)
    todo = [s for s in specs if s["index"] not in res.done]
    rows = {i: r for i, r in res.done.items() if i in {s["index"] for s in specs}}
    mode = "sequential" if workers == 0 and not address else ("ray-cluster" if address else f"ray-local-{workers}")
    stats = RunStats(mode=mode)
    try:
        if mode == "sequential":
            t1 = time.perf_counter()
            for spec in todo:
                row = run_spec(entry, context, spec)
                res.write(row)
                rows[row["index"]] = row
                if on_row:
                    on_row(row)
        else:
            ray = _init_ray(workers, address)
            try:
                t1 = time.perf_counter()
                stats.startup_s = t1 - t0
                task = ray.remote(num_cpus=1, max_retries=2)(run_spec)
                ctx = ray.put(context)
                pending = {task.remote(entry, ctx, spec): spec for spec in todo}
                while pending:
                    ready, _ = ray.wait(list(pending), num_returns=1)
                    for ref in ready:
                        spec = pending.pop(ref)
                        try:
                            row = ray.get(ref)
                        except ray.exceptions.RayTaskError as e:
                            cause = e.cause if isinstance(getattr(e, "cause", None), Exception) else e
                            if isinstance(cause, ConfigError):
                                raise cause from None
                            raise
                        except ray.exceptions.RayError as e:   # a lost worker or node: run it again on --resume
                            row = {"index": spec["index"], "job": spec["name"], "state": "CRASH", "success": False,
                                   "infra_error": f"{type(e).__name__}: {str(e).splitlines()[0][:200]}"}
                        res.write(row)
                        rows[row["index"]] = row
                        if on_row:
                            on_row(row)
            finally:
                ray.shutdown()
    finally:
        res.close()
    stats.ran = len(todo)
    stats.jobs_s = time.perf_counter() - t1
    stats.total_s = time.perf_counter() - t0
    stats.rows = [rows[i] for i in sorted(rows)]
    return stats


def resolve_workers(args) -> tuple[int, str | None]:
    """(workers, note): Ray by default when it is installed, else the sequential path with why."""
    why = ray_available()
    if args.address:
        if why:
            raise ConfigError(f"--address: {why}")
        return max(args.workers or 0, 1), None
    if args.workers is None:
        if why:
            return 0, f"sequential in this process: {why}"
        return max(1, os.cpu_count() or 1), None
    if args.workers > 0 and why:
        raise ConfigError(f"--workers {args.workers}: {why} (or --workers 0)")
    return args.workers, None


def comparable(row: dict) -> dict:
    return {k: v for k, v in _plain(row).items() if k not in TIMING_KEYS}


def compare(entry: str, context: dict, specs: list[dict], out: Path, identity: dict, on_row=None,
            worker_counts=(1, 2)) -> list[RunStats]:
    """The same campaign sequentially, then on each local Ray worker count, each into its own file
    (OUT.seq.jsonl, OUT.ray1.jsonl, ...); prints the wall times and whether the rows agree."""
    why = ray_available()
    if why:
        raise ConfigError(f"--compare: {why}")
    stem = out.name.rsplit(".", 1)[0]
    runs = []
    for w in (0, *worker_counts):
        tag = "seq" if w == 0 else f"ray{w}"
        load = os.getloadavg()[0] if hasattr(os, "getloadavg") else math.nan
        print(f"--- {tag}: {'sequential, in this process' if w == 0 else f'{w} local Ray worker(s)'} "
              f"(host load average {load:.1f})")
        sys.stdout.flush()
        runs.append(run_jobs(entry, context, specs, workers=w, address=None, out=out.with_name(f"{stem}.{tag}.jsonl"),
                             identity=identity, on_row=on_row))
    base = runs[0]
    print()
    print(f"{'mode':16s} {'jobs':>4s} {'startup_s':>9s} {'jobs_s':>8s} {'total_s':>8s} {'vs seq':>7s} "
          f"{'job_cpu_s':>9s} {'job_wall_s':>10s}  same rows")
    for r in runs:
        cpu = sum(x.get("cpu") or 0.0 for x in r.rows)
        wall = sum(x.get("wall") or 0.0 for x in r.rows)
        same = [comparable(a) == comparable(b) for a, b in zip(r.rows, base.rows)]
        agree = "yes" if all(same) and len(r.rows) == len(base.rows) else \
            f"NO (jobs {[a['index'] for a, s in zip(r.rows, same) if not s]})"
        print(f"{r.mode:16s} {r.ran:4d} {r.startup_s:9.2f} {r.jobs_s:8.2f} {r.total_s:8.2f} "
              f"{base.total_s / r.total_s if r.total_s else math.nan:6.2f}x {cpu:9.1f} {wall:10.1f}  {agree}")
    load = os.getloadavg()[0] if hasattr(os, "getloadavg") else math.nan
    print(f"(host: {os.cpu_count()} CPUs, load average {load:.1f} at the end; the sequential run is the baseline; "
          "job_cpu_s / job_wall_s: the jobs' own CPU and wall seconds, summed)")
    return runs


def write_summary(out: Path, args, identity: dict, summary: dict, stats: RunStats) -> Path:
    p = summary_path(Path(out))
    doc = {"format": FORMAT, "args": vars(args), "campaign": identity, "mode": stats.mode,
           "wall": {"startup_s": stats.startup_s, "jobs_s": stats.jobs_s, "total_s": stats.total_s, "ran": stats.ran},
           "summary": summary, "rows": stats.rows}
    p.write_text(json.dumps(_plain(doc), indent=1))
    return p


def _free_contact(strip):
    s = np.asarray(strip.s, dtype=float)
    m = np.asarray(strip.contact_mask, dtype=bool)[: s.size]
    return (s, m) if s.size >= 2 and m.size == s.size else (None, None)


def laid_fraction(strip) -> float:
    """Fraction of the free length laid down: from the tip to the last node on the tray (the
    lift-off line; the plan's laid length l), from the engine interface's ``s`` and
    ``contact_mask``. A curled tip that rises off the tray still counts as laid (it lies behind the
    lift-off line), which ``touching_fraction`` does not."""
    s, m = _free_contact(strip)
    if s is None:
        return math.nan
    on = np.flatnonzero(m)
    return float((s[on[-1]] - s[0]) / max(s[-1] - s[0], 1e-12)) if on.size else 0.0


def touching_fraction(strip) -> float:
    """Fraction of the free length touching the tray (segments with both ends in contact)."""
    s, m = _free_contact(strip)
    if s is None:
        return math.nan
    both = m[:-1] & m[1:]
    return float(np.diff(s)[both].sum() / max(s[-1] - s[0], 1e-12))


def recovery_cause(text: str) -> str:
    """The kind of a DIVERGED transition's cause, as cell/runtime.py words them."""
    t = text.lower()
    if "accuracy error" in t:
        return "accuracy"
    if "no usable estimate" in t:
        return "no_estimate"
    if "hanging strip" in t or "longer than at load" in t:
        return "grasp_slip"
    if "slip" in t or "friction" in t:
        return "slip"
    return "other"


def recoveries(transitions) -> list[dict]:
    """Each recovery (a DIVERGED transition into RECOVER): the stage it left, its kind and cause."""
    out = []
    for tr in transitions:
        d = tr.to_json() if hasattr(tr, "to_json") else dict(tr)
        if d.get("event") == "DIVERGED":
            out.append({"t": d.get("t"), "from": d.get("src"), "kind": recovery_cause(str(d.get("cause", ""))),
                        "cause": str(d.get("cause", ""))[:160]})
    return out
