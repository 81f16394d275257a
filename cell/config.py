"""The cell configuration: config/cell.yaml (the lab cell) and config/mock.yaml (the same cell on mocks).

A config may start with ``base: cell.yaml`` and override sections (deep merge),
which is how mock.yaml stays the lab cell with its drivers swapped. Every field
the cell reads goes through ``planning.validate.Fields`` so a bad file fails
with one line naming the field. The driver sections (robot, gripper, camera)
are validated here for the keys the cell itself needs (``type``, host) and
passed whole to ``drivers.factory``, which owns the rest.
"""
from __future__ import annotations

import copy
from dataclasses import dataclass, field
from pathlib import Path

from planning.frames import CellGeometry, GripperGeometry
from planning.validate import ConfigError, Fields, load_yaml

ROOT = Path(__file__).resolve().parent.parent
DEFAULT_CONFIG = ROOT / "config" / "cell.yaml"
MOCK_CONFIG = ROOT / "config" / "mock.yaml"

TOP_KEYS = {"base", "name", "robot", "gripper", "camera", "calibration", "geometry", "limits", "control",
            "perception", "recovery", "session", "sim", "wire"}


@dataclass(frozen=True)
class ControlConfig:
    rate_hz: float = 500.0
    lookahead: float = 0.1        # s, servoJ lookahead
    gain: float = 300.0           # servoJ gain
    speed_scale: float = 0.5      # fraction of the UR5e's joint v/a/j limits ruckig may use
    home_speed: float = 0.5       # rad/s, moveJ to home
    rest_speed: float = 1e-3      # rad/s: below this on every joint the arm is at rest
    plan_speed: float = 0.05      # m/s, gripper speed along the plan when nodes carry no time
    contact_speed_scale: float = 1.0   # stages II/III streamed at this fraction of the planned speed
    watchdog_hz: float = 10.0     # the controller stops the arm when the loop is silent for 1/this s


@dataclass(frozen=True)
class PerceptionConfig:
    models_dir: Path | None
    thresholds: Path
    eps: float | None = None      # override of thresholds.yaml (documented in the session provenance)
    n_frames: int | None = None
    max_age: float = 0.2          # s: an estimate older than this is stale and never acted on
    min_confidence: float = 0.5   # below: the frame does not count towards a recovery
    elastica_min_k: float = 0.0   # planned k below this: the elastica term is left out (not observable)
    # the segmenter looks at the corridor around the plan first (the whole frame when a strip
    # crosses its border or none is in it): ~1.8x cheaper per frame with the ONNX Runtime regressor
    # (bench/perception.py --yolo --baseline)
    segment_window: bool = True
    # int8: the segmenter's forward pass on ONNX Runtime's quantized graph (vision.yolo_int8),
    # ~1.7x cheaper than fp32 with the same masks to a few percent IoU (bench/segmenter.py --precision int8)
    segmenter_precision: str = "int8"
    # {"regressor": sha, "segmenter": sha}: the files in models_dir must have these SHA-256 before
    # they are loaded (vision.model_files.verified); a model left out is checked against what
    # else records it (the regressor: thresholds.yaml's model_sha256)
    model_sha256: dict = field(default_factory=dict)
    # LOAD learns the job's appearance from the hanging strip (vision/adapt_load.py): a second
    # opinion where the segmenter sees no usable strip
    adapt: bool = True


@dataclass(frozen=True)
class RecoveryConfig:
    max_recoveries: int = 3
    # LOAD: a measured hanging length this far off the job's is reported as a correction
    length_tolerance: float = 0.02
    # LOAD plans with the measured hanging length less this fraction of it: vision measures the
    # length to ~0.5 mm, and a strip hanging above the tray at the touch swings its tip off it
    # when the gripper turns (the plan's anchoring), so the true strip is pressed by up to this
    # margin at the touch instead (bench/plan_follow.py: 50/50 open-loop placements with it)
    press_margin: float = 0.005
    # m: the transport ends with the (planned) strip tip this far above the tray, above the first
    # stage II node at its tilt, and comes straight down from there (PlannerSettings.touch_lift =
    # the press margin + this). It covers LOAD's length error: a strip measured 1.2 mm short
    # touched during the transport's last sideways move with 1 mm and was dragged into the wrong
    # bow (campaign jobs 010, 014, 017, 021, 022).
    touch_clearance: float = 0.004
    # PLAN predicts where the strip comes to rest after the fingers open (the rod model with the
    # job's nominal strip) and re-plans with the target moved against it (cell/release_model.py)
    release_compensation: bool = True
    rest_timeout: float = 3.0       # s: the arm must reach rest within this after a stop request
    stale_limit: float = 1.0        # s without a usable estimate while placing -> FAULT (camera lost)
    # RECOVER looks at the strip at rest for up to observe_s and keeps up to observe_frames usable
    # estimates: the median one is the observed state; if its error is within eps the divergence
    # was the camera's (a glitch while moving), and the cell resumes the plan instead of re-planning
    # from a wrong observation
    observe_frames: int = 5
    observe_s: float = 1.5
    # LOAD measures the held strip's EI from its cantilever sag (cell/measure_stiffness.py) and
    # PLAN plans with it (the plan's forces scale with EI); the session records both EIs
    measure_stiffness: bool = False
    # PLAN pins a curled strip's tip where LOAD sees it will land (PlannerSettings.touch_offset)
    # instead of shifting the straight-strip plan by that much. Off: open loop it keeps agreeing
    # curls from sliding (bench/continuation.py), but in closed loop perception read the aimed
    # touch's first nodes as tip slips the rod did not make (0.0 mm), identified a friction of
    # 0.03-0.13 and the re-plans were blocked: the same campaign jobs placed 8/22 with it, 16/22
    # without (docs/BENCHMARKS.md, session 10)
    aim_touch: bool = False

    def touch_lift(self, free_length: float) -> float:
        """m: how far above the first stage II node the transport ends (PlannerSettings.touch_lift)."""
        return self.press_margin * free_length + self.touch_clearance


@dataclass(frozen=True)
class SessionConfig:
    flush_s: float = 1.0
    image_format: str = "jpeg"     # what perception sees is what is logged, so replay is exact
    jpeg_quality: int = 90
    state_rate_hz: float = 50.0    # robot state / command decimation for the log


@dataclass(frozen=True)
class SimConfig:
    """Model error of the simulated strip (mock cell only) and the campaign's random bounds."""

    model_error: dict = field(default_factory=dict)
    bounds: dict = field(default_factory=dict)
    seed: int = 0
    engine: str = "rod"            # drivers.sim.engine.ENGINES: which physics plays the true strip


@dataclass(frozen=True)
class CellConfig:
    name: str
    source: str
    robot: dict
    gripper: dict
    camera: dict
    calibration: dict               # name -> Path (camera, tray, ...); None entries are absent
    geometry: CellGeometry
    limits: dict
    control: ControlConfig
    perception: PerceptionConfig
    recovery: RecoveryConfig
    session: SessionConfig
    sim: SimConfig | None
    raw: dict = field(default_factory=dict, compare=False)

    @property
    def is_mock(self) -> bool:
        return all(d.get("type") == "mock" for d in (self.robot, self.gripper, self.camera))


def deep_merge(base: dict, over: dict) -> dict:
    out = copy.deepcopy(base)
    for k, v in over.items():
        # a driver section that changes its type is replaced whole: the real driver's keys
        # (host, port) mean nothing to the mock
        same_kind = not (isinstance(v, dict) and isinstance(out.get(k), dict)
                         and "type" in v and v.get("type") != out[k].get("type"))
        if isinstance(v, dict) and isinstance(out.get(k), dict) and same_kind:
            out[k] = deep_merge(out[k], v)
        else:
            out[k] = copy.deepcopy(v)
    return out


def _resolve_doc(path: Path, seen: tuple = ()) -> dict:
    doc = load_yaml(path)
    base = doc.pop("base", None)
    if base is None:
        return doc
    if not isinstance(base, str):
        raise ConfigError(f"{path.name}: base: must be a file name, got {base!r}")
    bpath = (path.parent / base).resolve()
    if bpath in seen:
        raise ConfigError(f"{path.name}: base: {base} includes itself (fix: remove the cycle)")
    return deep_merge(_resolve_doc(bpath, seen + (path.resolve(),)), doc)


def _path(v: str | None, rel: Path) -> Path | None:
    if v is None:
        return None
    p = Path(v)
    return p if p.is_absolute() else (rel / p)


def _driver(f: Fields, key: str, kinds: tuple[str, ...], need_host: bool) -> dict:
    d = f.sub(key)
    kind = d.string("type", choices=kinds)
    if kind != "mock" and need_host:
        d.string("host")
    return dict(d.data)


def _geometry(f: Fields) -> CellGeometry:
    g = f.sub("geometry", {})
    g.unknown({"base_T_tray", "tray_size", "workspace", "gripper"})
    gr = g.sub("gripper", {})
    defaults = GripperGeometry()
    gr.unknown(set(defaults.__dataclass_fields__))
    grip = GripperGeometry(**{k: gr.num(k, getattr(defaults, k), ge=0.0) for k in defaults.__dataclass_fields__})
    d = CellGeometry()
    ws = g.vector("workspace", 6, list(d.workspace))
    if not all(ws[i] < ws[i + 3] for i in range(3)):
        raise g.error("workspace", f"min must be below max on every axis, got {ws}")
    size = g.vector("tray_size", 2, list(d.tray_size))
    if min(size) <= 0:
        raise g.error("tray_size", f"must be > 0, got {size}")
    return CellGeometry(base_T_tray=tuple(g.vector("base_T_tray", 6, list(d.base_T_tray))), gripper=grip,
                        tray_size=tuple(size), workspace=tuple(ws))


# keys a real robot refuses: check_links: false removes a check; max_missed / miss_window configure
# the owner's deadline monitor, which the real cell does not run (its loop is in the control child,
# whose stale-state limit and the controller's watchdog stop a loop that falls behind)
REAL_REFUSED = {
    "max_missed": "not used on a real robot: the control child's stale-state limit (limits.state_timeout) and "
                  "the controller watchdog (limits.watchdog_hz) stop a late loop (fix: remove it)",
    "miss_window": "not used on a real robot: the control child's stale-state limit (limits.state_timeout) and "
                   "the controller watchdog (limits.watchdog_hz) stop a late loop (fix: remove it)",
}


def _limits(f: Fields, robot: dict, geometry: CellGeometry, control: ControlConfig) -> tuple[dict, ControlConfig]:
    """The ``limits`` mapping, every key checked against safety.limits.TABLE here (one line at
    load time, not in the control child), with ``watchdog_hz`` from either section (they must
    agree) so that the child's Limits carry it."""
    import dataclasses

    from safety.limits import limits_from_config
    lim = f.sub("limits", {})
    out = dict(lim.data)
    in_control = isinstance(f.data.get("control"), dict) and "watchdog_hz" in f.data["control"]
    if "watchdog_hz" in out:
        w = lim.num("watchdog_hz")
        if in_control and w != control.watchdog_hz:
            raise lim.error("watchdog_hz", f"{w:g} Hz differs from control.watchdog_hz {control.watchdog_hz:g} Hz "
                                           f"(fix: set one of them)")
        control = dataclasses.replace(control, watchdog_hz=w)
    else:
        out["watchdog_hz"] = control.watchdog_hz
    limits_from_config(out, geometry, None, f.source)
    if robot.get("type") != "mock":
        if out.get("check_links") is False:
            raise lim.error("check_links", "false turns off the arm's link checks against the keep-out planes; "
                                           "refused on a real robot (fix: remove it; a dry run may set it)")
        for k, why in REAL_REFUSED.items():
            if k in out:
                raise lim.error(k, why)
    return out, control


def _sim(f: Fields) -> SimConfig | None:
    if not f.has("sim"):
        return None
    from drivers.sim.model_error import ModelErrorBounds  # owns the model-error keys and their ranges

    s = f.sub("sim")
    from drivers.sim.engine import ENGINES

    s.unknown({"model_error", "bounds", "seed", "engine"})
    engine = s.string("engine", "rod", choices=ENGINES)
    me = s.sub("model_error", {})
    b = s.sub("bounds", {})
    where = f"{f.source.rstrip(': ')}: sim" if f.source else "sim"
    for sec in (me, b):
        ModelErrorBounds.from_config(sec.data, where)
    return SimConfig(model_error=dict(me.data), bounds=dict(b.data), seed=s.integer("seed", 0, ge=0),
                     engine=engine)


def config_from_dict(doc: dict, source: str, rel: Path) -> CellConfig:
    src = f"{Path(source).name}: " if source else ""
    f = Fields(doc, "", src)
    f.unknown(TOP_KEYS)
    robot = _driver(f, "robot", ("ur_rtde", "mock"), need_host=True)
    gripper = _driver(f, "gripper", ("robotiq", "mock"), need_host=True)
    camera = _driver(f, "camera", ("opencv", "mock"), need_host=False)
    cal = f.sub("calibration", {})
    cal_paths = {str(k): _path(cal.string(str(k)), rel) if cal.has(str(k)) else None for k in cal.data}
    c = f.sub("control", {})
    c.unknown(set(ControlConfig.__dataclass_fields__))
    dc = ControlConfig()
    control = ControlConfig(
        rate_hz=c.num("rate_hz", dc.rate_hz, ge=50.0, le=1000.0),
        lookahead=c.num("lookahead", dc.lookahead, ge=0.03, le=0.2),
        gain=c.num("gain", dc.gain, ge=100.0, le=2000.0),
        speed_scale=c.num("speed_scale", dc.speed_scale, gt=0.0, le=1.0),
        home_speed=c.num("home_speed", dc.home_speed, gt=0.0, le=3.0),
        rest_speed=c.num("rest_speed", dc.rest_speed, gt=0.0),
        plan_speed=c.num("plan_speed", dc.plan_speed, gt=0.0, le=0.25),
        watchdog_hz=c.num("watchdog_hz", dc.watchdog_hz, ge=2.0, le=125.0),   # >= 4 control cycles
        contact_speed_scale=c.num("contact_speed_scale", dc.contact_speed_scale, gt=0.0, le=1.0),
    )
    p = f.sub("perception", {})
    p.unknown({"models_dir", "thresholds", "eps", "n_frames", "max_age", "min_confidence", "elastica_min_k",
               "segment_window", "segmenter_precision", "model_sha256", "adapt"})
    from vision.model_files import ABSENT, FILES, expected_hashes
    pins = p.sub("model_sha256", {})
    pins.unknown(set(FILES))
    model_sha256 = {k: v for k, v in expected_hashes(pins.data, f"{src}perception.model_sha256").items()
                    if v is not None}
    if ABSENT in model_sha256.values():
        raise pins.error(next(k for k, v in model_sha256.items() if v == ABSENT),
                         "must be a SHA-256 (fix: the file's sha256sum, or leave the key out)")
    # models_dir: null runs perception without learned models (the colour segmenter and the
    # plan-seeded refinement); thresholds then are not tied to a model hash
    no_models = "models_dir" in p.data and p.data["models_dir"] is None
    perception = PerceptionConfig(
        models_dir=None if no_models else _path(p.string("models_dir", "models"), ROOT),
        thresholds=_path(p.string("thresholds", "models/thresholds.yaml"), ROOT),
        eps=p.num("eps", gt=0.0) if p.has("eps") else None,
        n_frames=p.integer("n_frames", ge=1) if p.has("n_frames") else None,
        max_age=p.num("max_age", 0.2, gt=0.0),
        min_confidence=p.num("min_confidence", 0.5, ge=0.0, le=1.0),
        elastica_min_k=p.num("elastica_min_k", 0.0, ge=0.0, lt=1.0),
        segment_window=p.boolean("segment_window", True),
        segmenter_precision=p.string("segmenter_precision", "int8", choices=("int8", "fp32", "auto")),
        model_sha256=model_sha256,
        adapt=p.boolean("adapt", True),
    )
    r = f.sub("recovery", {})
    r.unknown(set(RecoveryConfig.__dataclass_fields__))
    dr = RecoveryConfig()
    recovery = RecoveryConfig(
        max_recoveries=r.integer("max_recoveries", dr.max_recoveries, ge=0, le=20),
        length_tolerance=r.num("length_tolerance", dr.length_tolerance, gt=0.0, lt=0.5),
        press_margin=r.num("press_margin", dr.press_margin, ge=0.0, lt=0.05),
        touch_clearance=r.num("touch_clearance", dr.touch_clearance, ge=0.0, le=0.05),
        release_compensation=r.boolean("release_compensation", dr.release_compensation),
        rest_timeout=r.num("rest_timeout", dr.rest_timeout, gt=0.0),
        stale_limit=r.num("stale_limit", dr.stale_limit, gt=0.0),
        observe_frames=r.integer("observe_frames", dr.observe_frames, ge=1, le=100),
        observe_s=r.num("observe_s", dr.observe_s, gt=0.0, le=30.0),
        measure_stiffness=r.boolean("measure_stiffness", dr.measure_stiffness),
        aim_touch=r.boolean("aim_touch", dr.aim_touch),
    )
    se = f.sub("session", {})
    se.unknown(set(SessionConfig.__dataclass_fields__))
    ds = SessionConfig()
    session = SessionConfig(
        flush_s=se.num("flush_s", ds.flush_s, gt=0.0, le=10.0),
        image_format=se.string("image_format", ds.image_format, choices=("jpeg", "png")),
        jpeg_quality=se.integer("jpeg_quality", ds.jpeg_quality, ge=10, le=100),
        state_rate_hz=se.num("state_rate_hz", ds.state_rate_hz, gt=0.0, le=500.0),
    )
    geometry = _geometry(f)
    limits, control = _limits(f, robot, geometry, control)
    return CellConfig(name=f.string("name", Path(source).stem if source else "cell"), source=str(source),
                      robot=robot, gripper=gripper, camera=camera, calibration=cal_paths,
                      geometry=geometry, limits=limits, control=control, perception=perception,
                      recovery=recovery, session=session, sim=_sim(f), raw=doc)


def load_config(path: str | Path | None = None, *, dry_run: bool = False) -> CellConfig:
    """cell.yaml by default, mock.yaml for a dry run; relative paths resolve against the repository."""
    p = Path(path) if path is not None else (MOCK_CONFIG if dry_run else DEFAULT_CONFIG)
    doc = _resolve_doc(p)
    cfg = config_from_dict(doc, str(p), ROOT)
    if dry_run and not cfg.is_mock:
        raise ConfigError(f"{p.name}: --dry-run needs robot, gripper and camera of type mock "
                          f"(fix: use config/mock.yaml or drop --dry-run)")
    if not dry_run:
        check_real_peripherals(cfg)
    return cfg


def check_real_peripherals(cfg: CellConfig) -> None:
    """A real robot with a mock camera or gripper is refused outside dry runs: the mock camera
    renders the simulated strip (the tray registration and camera calibration checks are skipped)
    and the mock gripper holds nothing, so the arm would move for a strip nobody sees."""
    if cfg.robot.get("type") == "mock":
        return
    src = f"{Path(cfg.source).name}: " if cfg.source else ""
    for key in ("camera", "gripper"):
        if getattr(cfg, key).get("type") == "mock":
            raise ConfigError(f"{src}{key}.type: mock with a real robot (robot.type: {cfg.robot.get('type')}) "
                              f"is refused outside dry runs (fix: the real {key}, or --dry-run with "
                              f"config/mock.yaml)")
