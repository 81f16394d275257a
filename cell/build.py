"""Assemble a cell from its config: drivers, safety, kinematics, perception, the planner.

The dry run builds the mock cell on one ``SimClock``: the mock UR5e, the mock
gripper whose listener attaches the simulated strip (``cell.world.SimWorld``),
and the mock camera rendering that strip through a pinhole camera looking at
the job's placement plane. The real cell reads the tray and camera registration
named in the config. Either way every command goes through
``safety.gate.GatedRobot`` and the monitors watch the state.
"""
from __future__ import annotations

import dataclasses
import hashlib
import math
import sys
from pathlib import Path

import numpy as np

from cell.closed_loop import LoopParams
from cell.config import CellConfig
from cell.runtime import CellParts
from planning.validate import ConfigError


def file_sha256(path) -> str:
    p = Path(path)
    if not p.is_file():
        return "absent"
    h = hashlib.sha256()
    with open(p, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


def mock_camera_model(job, cfg: CellConfig):
    """A webcam looking at the job's plane in profile, framing the tray span and the hanging strip."""
    from drivers.camera_model import looking_at_plane
    L = job.dlo.length
    sign = 1.0 if job.direction == "right" else -1.0
    start_x = (job.start.x - job.plane.x) * math.cos(job.plane.yaw) + (job.start.y - job.plane.y) * math.sin(
        job.plane.yaw)
    xs = [job.target.x, job.target.x + sign * L * 1.05, start_x]
    h = job.surface.height
    top = job.start.z - job.plane.z + 0.03
    region = (min(xs) - 0.04, max(xs) + 0.04, h - 0.02, max(top, h + 0.05))
    cam = cfg.camera
    return looking_at_plane(region, width=int(cam.get("width", 640)), height=int(cam.get("height", 480)),
                            elevation=math.radians(8.0))


def _real_geometry_and_camera(job, cfg: CellConfig):
    from planning.frames import matrix_to_pose
    from vision.registration import camera_for_job, load_tray_yaml
    geometry = cfg.geometry
    checks = {}
    tray = cfg.calibration.get("tray")
    if tray is not None and Path(tray).is_file():
        reg = load_tray_yaml(tray)
        geometry = dataclasses.replace(geometry, base_T_tray=tuple(matrix_to_pose(reg.base_T_tray)))
        checks["tray registration"] = "ok"
    else:
        checks["tray registration"] = f"missing {tray} (fix: run 'dlo-cell register tray')"
    cam = cfg.calibration.get("camera")
    if cam is None or not Path(cam).is_file():
        raise ConfigError(f"{cfg.source}: calibration.camera: missing file {cam} "
                          f"(fix: run 'dlo-cell calibrate camera' and 'dlo-cell register camera')")
    from planning.frames import pose_to_matrix
    model = camera_for_job(cam, pose_to_matrix(geometry.base_T_tray), job.plane)
    checks["camera calibration"] = "ok"
    return geometry, model, checks


def model_expectations(cfg: CellConfig) -> tuple[dict, str]:
    """The SHA-256 each model file must have before it is loaded, and where that is recorded: the
    config's perception.model_sha256 pins; the regressor's, unpinned, from thresholds.yaml (the
    loop's weights are only valid for that model)."""
    exp = dict(cfg.perception.model_sha256)
    where = [f"{Path(cfg.source).name} perception.model_sha256"] if exp else []
    thr = Path(cfg.perception.thresholds)
    if "regressor" not in exp and cfg.perception.models_dir is not None and thr.is_file():
        from vision import thresholds as th
        exp["regressor"] = th.load(thr).model_sha256
        where.append(f"{thr.name} model_sha256")
    return exp, " / ".join(where)


def loop_params(cfg: CellConfig, perception) -> tuple[LoopParams, dict]:
    """Weights, eps and N from the configured thresholds.yaml (``perception.thresholds``, checked
    against the loaded regressor), config overrides."""
    from vision import thresholds as th
    path = cfg.perception.thresholds
    if not Path(path).is_file():
        raise ConfigError(f"perception.thresholds: no file {path} (fix: run 'dlo-cell eval-vision DATASET' "
                          f"to write it for the shipped model)")
    t = th.load(path)
    reg = getattr(perception, "regressor", None)
    if reg is not None:
        t.check_model(reg.sha256, str(path))
    elif cfg.perception.models_dir is not None:
        raise ConfigError(f"perception.models_dir: no regressor loaded from {cfg.perception.models_dir} "
                          f"(fix: run 'dlo-cell train regressor' or set models_dir: null)")
    src = str(path)
    p = cfg.perception
    params = LoopParams(weights=dict(t.weights), eps=p.eps or float(t.eps), n_frames=p.n_frames or int(t.n_frames),
                        max_age=p.max_age, min_confidence=p.min_confidence, elastica_min_k=p.elastica_min_k)
    info = {"source": src, "model_sha256": t.model_sha256, "eps_file": float(t.eps), "n_frames_file": int(t.n_frames),
            "eps": params.eps, "n_frames": params.n_frames, "weights": params.weights}
    return params, info


# m, the farthest the TCP gets from each joint axis (UR5e with the gripper), for the joint speed caps
WIRE_LEVER = np.array([1.0, 1.0, 0.6, 0.35, 0.3, 0.25])

# cycles without a new state before the child stops the arm: the loopback simulator (and the mock
# arm in the child) are Python sharing the host's cores with perception and the simulated strip, and
# stall for tens of ms under load, so they get at least this many; the real controller's stream does
# not: the lab cell uses limits.state_timeout (default 0.05 s = 25 cycles at 500 Hz)
WIRE_STALE_CYCLES = 150
# the controller watchdog's frequency on the loopback simulator: a normal-priority Python child on
# this shared host was measured silent for up to ~150 ms (load 15 on 2 cores), past a 100 ms
# watchdog; the lab cell arms control.watchdog_hz (10 Hz: stopped 0.10 s after the last kick)
WIRE_WATCHDOG_HZ = 2.0


def wire_robot(cfg: CellConfig, kin, src: str = "", geometry=None, simulated: bool = True):
    """The driver in a ``ControlProcess`` child (its own GIL, the driver built there), and the
    owner's views of it: (ControlProcess, WireRobot, WireGate). Every wall-clock run uses it: the
    lab cell's ur_rtde driver, ``--wire``'s against the loopback controller, ``--realtime``'s mock
    arm (a 500 Hz thread beside the planner and perception misses its deadlines on the GIL).
    ``simulated``: the arm behind the driver is Python on this host (the loopback controller or
    the mock), so its state stream may stall for longer than a real controller's."""
    from cell.runtime import WireGate, WireRobot
    from drivers.control_process import ControlProcess
    c = cfg.control
    # ruckig in the child caps joint speeds only (no TCP-speed timing as PlanStreamer does): cap each
    # joint so that its share of the TCP speed stays at half the gate's limit (the joints' shares add)
    tcp = float((cfg.limits or {}).get("tcp_speed", 0.25))
    # limits.state_timeout as the child's stale-state limit, in its cycles
    stale = max(1, int(round(float((cfg.limits or {}).get("state_timeout", 0.05)) * c.rate_hz)))
    v = np.minimum(np.asarray(kin.v_max) * c.speed_scale, 0.5 * tcp / WIRE_LEVER)
    acc = np.minimum(np.asarray(kin.a_max) * c.speed_scale, 4.0 * v)    # full speed within 0.25 s
    cp = ControlProcess(dict(cfg.robot), dict(cfg.limits or {}), period=1.0 / c.rate_hz, v_max=v, a_max=acc,
                        lookahead=c.lookahead, gain=c.gain,
                        # the lab cell's child takes SCHED_FIFO where permitted (drivers/rt.py says why
                        # not otherwise) and locks its memory: a normal-priority child was seen silent
                        # for ~150 ms on a loaded host, past a 10 Hz watchdog. The loopback simulator
                        # and the mock arm are Python on the same cores: FIFO there would starve them
                        priority=None if simulated else 80, lock_memory=not simulated,
                        stale_limit=max(stale, WIRE_STALE_CYCLES) if simulated else stale,
                        flange_T_tcp=kin.flange_T_tcp, geometry=geometry,
                        watchdog_hz=min(c.watchdog_hz, WIRE_WATCHDOG_HZ) if simulated else c.watchdog_hz)
    return cp, WireRobot(cp), WireGate(cp)


def build_parts(job, cfg: CellConfig, *, realtime: bool = False, perception=None, render=None,
                loop: LoopParams | None = None, wire: bool = False) -> CellParts:
    """``realtime``: on the wall clock, with the 500 Hz loop and the driver in a ``ControlProcess``
    (always: the lab cell, ``--wire``, ``--realtime``); else the deterministic lock-step dry run.
    ``wire``: the robot config names the loopback controller simulator (``--wire``)."""
    from drivers.clock import SimClock, WallClock
    from drivers.factory import make_camera, make_gripper, make_robot
    from planning.planner import Planner, PlannerSettings
    from planning.ur5e import UR5e, flange_T_tcp_for
    from safety.gate import GatedRobot, SafetyGate
    from safety.limits import limits_from_config
    from safety.monitors import CameraStalenessMonitor, MonitorSet

    if wire and not realtime:
        raise ConfigError("--wire: runs on the wall clock only (programming error: pass realtime=True)")
    if not realtime and cfg.robot.get("type") != "mock":
        raise ConfigError("robot.type: a real robot runs on the wall clock only (programming error: pass "
                          "realtime=True)")
    if not wire:
        # --wire's loopback controller is the dry run's arm; any other real robot needs real peripherals
        from cell.config import check_real_peripherals
        check_real_peripherals(cfg)
    src = f"{Path(cfg.source).name}: " if cfg.source else ""
    clock = WallClock() if realtime else SimClock()
    checks: dict = {}
    world = None
    simulated = cfg.camera.get("type") == "mock" and cfg.gripper.get("type") == "mock"
    if simulated:
        geometry = cfg.geometry
        camera_model = mock_camera_model(job, cfg)
        checks["calibration present"] = "ok"   # the mock cell's transforms are the true ones
    else:
        geometry, camera_model, c = _real_geometry_and_camera(job, cfg)
        checks.update(c)
    kin = UR5e(flange_T_tcp_for(geometry.gripper))
    limits = limits_from_config(cfg.limits, geometry, kin, src)
    for line in limits.loosened:   # accepted, but never silently: here at start and in the session
        print(f"dlo-cell: warning: {line}", file=sys.stderr)
    control_process = None
    if realtime:
        control_process, robot, gated = wire_robot(cfg, kin, src, geometry,
                                                   simulated=wire or cfg.robot.get("type") == "mock")
    else:
        robot = make_robot(cfg.robot, clock, kin, src)
        gated = GatedRobot(robot, SafetyGate(limits, kin))
    monitors = MonitorSet.from_limits(limits, camera=False)
    if realtime:
        # the child watches the state stream at 500 Hz (its stale-cycle limit stops the arm) and the
        # owner watches the child's heartbeat (WireLoop.fault); the owner's view of the timestamps
        # has its own scheduling delay on top, so its freshness and deadline monitors stay out
        from safety.monitors import ForceMonitor, SafetyModeMonitor
        monitors = MonitorSet([m for m in monitors.monitors if isinstance(m, (SafetyModeMonitor, ForceMonitor))])
    if simulated:
        from cell.world import SimWorld
        from drivers.sim.model_error import ModelError
        from drivers.sim.engine import make_strip
        sim = cfg.sim
        me = ModelError.from_config(dict(sim.model_error) if sim else {}, src.rstrip(": "),
                                    rng=np.random.default_rng(sim.seed if sim else 0))
        try:
            strip = make_strip(sim.engine if sim else "rod", job.dlo, job.surface, me)
        except RuntimeError as e:
            raise ConfigError(f"{src}sim.engine: {e}") from None
        world = SimWorld(job, geometry, robot, kin, strip, clock)
        gripper = make_gripper(cfg.gripper, clock, listener=world.on_gripper, object_width=world.object_width,
                               source=src)
    else:
        gripper = make_gripper(cfg.gripper, clock, source=src)
    camera = make_camera(cfg.camera, clock, camera_model=camera_model, world=world, dlo=job.dlo, render=render,
                         source=src)
    vision_proc = None
    if realtime and perception is None:
        # the live estimates come from a child process (the GIL would starve the 500 Hz thread); it
        # starts first and loads its models while the rest is built (waited for below): in series,
        # the imports and the two model loads took 63 s of start-up at load 13 on this 2-core host
        from cell.vision_proc import VisionProcess
        thr = cfg.perception.thresholds if Path(cfg.perception.thresholds).is_file() else None
        expect, expect_src = model_expectations(cfg)
        vision_proc = VisionProcess(cfg.perception.models_dir, camera_model, threads=1, thresholds=thr,
                                    model_sha256=expect, model_sha256_source=expect_src,
                                    segment_window=cfg.perception.segment_window,
                                    segmenter_precision=cfg.perception.segmenter_precision, wait=False)
    if perception is None:
        from vision.model_files import ABSENT
        from vision.pipeline import Perception
        # the configured thresholds (not models_dir's own file): the logged exceeds and accuracy
        # errors then use the weights the loop decides with
        thr = cfg.perception.thresholds if Path(cfg.perception.thresholds).is_file() else None
        expect, expect_src = model_expectations(cfg)
        # with a vision process this instance only serves the checks (regressor hash, thresholds):
        # the segmenter is loaded (and its hash checked) in the child alone
        try:
            perception = Perception(cfg.perception.models_dir, camera_model, threads=1, thresholds=thr,
                                    model_sha256={**expect, "segmenter": ABSENT} if vision_proc else expect,
                                    model_sha256_source=expect_src,
                                    segment_window=cfg.perception.segment_window,
                                    segmenter_precision=cfg.perception.segmenter_precision)
        except BaseException:
            if vision_proc is not None:
                vision_proc.close(timeout=1.0)
            raise
    if vision_proc is not None:
        try:
            vision_proc.wait_ready()       # closes the child if it failed
        except RuntimeError as e:
            raise ConfigError(f"perception.models_dir: {e} (fix: rebuild the models, see models/*.md)") from None
    thr_info = {}
    if loop is None:
        loop, thr_info = loop_params(cfg, perception)
    reg = getattr(perception, "regressor", None)
    models = cfg.perception.models_dir or Path("/nonexistent")
    provenance = {
        "model_error": dataclasses.asdict(world.strip.model_error) if world is not None else None,
        "hashes": {
            "regressor": getattr(reg, "sha256", None) or file_sha256(Path(models) / "regressor.pt"),
            "segmenter": file_sha256(Path(models) / "segmenter.pt"),
            "thresholds": file_sha256(cfg.perception.thresholds),
            **{f"calibration.{k}": file_sha256(v) if v is not None else "none"
               for k, v in cfg.calibration.items()},
        },
        "thresholds": thr_info,
        "limits_loosened": list(limits.loosened),
        "loop_params": dataclasses.asdict(loop),
        "camera_model": camera_model.to_dict(),
        "geometry": dataclasses.asdict(geometry),
    }

    def close():
        for fn in (getattr(camera, "stop", None), getattr(gripper, "disconnect", None),
                   getattr(robot, "disconnect", None), getattr(vision_proc, "close", None)):
            try:
                if fn is not None:
                    fn()
            except Exception:
                pass

    parts = CellParts(clock=clock, robot=robot, gated=gated, gripper=gripper, camera=camera, kin=kin,
                      perception=vision_proc or perception, planner_factory=lambda j: Planner(
                          j, geometry, kin, settings=PlannerSettings(
                              touch_lift=cfg.recovery.touch_lift(j.dlo.free_length))),
                      loop_params=loop, monitors=monitors, world=world, camera_model=camera_model,
                      geometry=geometry, camera_monitor=CameraStalenessMonitor(limits.camera_timeout),
                      provenance=provenance, checks=checks, close=close, wire=control_process)
    return parts
