"""Safety limits of the cell, read from the config's ``limits`` section.

Everything is in the robot base frame and SI units. Every key of ``limits`` is
optional and listed in ``TABLE`` with the UR5e's hardware bound, the cell's safe
range and the cell's default: a value outside the range is refused with one line
naming the key and the bound; a value inside it but looser than the default is
accepted and listed in ``Limits.loosened`` (printed at start and recorded in the
session's provenance by cell.build). The tray plane is always a keep-out plane
(``keep_out`` adds planes, never removes it). ``check_links: false``, ``max_missed``
and ``miss_window`` are refused on a real robot (cell.config): the first removes a
check, and the real cell's loop lives in the control child, whose overruns are
caught by its stale-state limit (``state_timeout``) and the controller's watchdog
(``watchdog_hz``), not by the owner's deadline monitor those two keys configure.

    tcp_speed: 0.25            m/s, linear TCP speed (ISO 10218-1 reduced speed)
    tcp_force: 40.0            N, TCP force magnitude that counts as a collision
    force_samples: 3           consecutive samples above tcp_force before it trips
    joint_speed_scale: 1.0     fraction of the UR5e joint speed limit (180 deg/s)
    joint_acc: [6] or number   rad/s^2 (default: 2 x the UR5e streaming limit)
    joint_min/joint_max: [6]   rad (default +/- 2 pi)
    max_joint_step: 0.01       rad, largest change of any joint between two servo commands
    workspace: [xmin, ymin, zmin, xmax, ymax, zmax]   (default: geometry.workspace)
    keep_out: [{point: [3], normal: [3], margin: m}, ...]  more planes the TCP must stay
                               >= margin on the normal's side of (the tray plane is always one)
    tray_margin: 0.002         m, margin of the tray plane
    state_timeout: 0.05        s, robot state timestamp not advancing -> link lost
    camera_timeout: 0.5        s, no new camera frame -> camera lost
    max_missed: 10             control deadlines missed within miss_window -> trip (dry run)
    miss_window: 1.0           s (dry run)
    check_links: true          elbow, wrist and flange points also kept out of the keep-out planes
    watchdog_hz: 10.0          Hz, the controller stops the arm when the loop is silent for 1/this s
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from planning.validate import ConfigError, Fields

TWO_PI = 2.0 * math.pi


@dataclass(frozen=True)
class UR5eHardware:
    """The UR5e's own bounds (UR5e data sheet; ur_rtde's argument checks)."""

    joint_range: float = TWO_PI          # rad, +/- 360 deg on every joint
    joint_speed: float = math.pi         # rad/s, 180 deg/s base/shoulder/elbow and wrists
    joint_acc: float = 40.0              # rad/s^2, ur_rtde's UR_JOINT_ACCELERATION_MAX
    tcp_speed: float = 1.0               # m/s, the data sheet's typical TCP speed
    tcp_force: float = 50.0              # N, the TCP F/T sensor's force range
    reach: float = 0.85                  # m, from the base axis
    control_hz: float = 500.0            # the controller's cycle: no watchdog kick comes faster


HW = UR5eHardware()


@dataclass(frozen=True)
class LimitSpec:
    """One ``limits`` key: the cell's default, the range the config may set (``lo``/``hi``;
    ``lo_open``: lo itself excluded), the hardware bound within it (``hw``, None: no hardware
    bound) and which way loosens (``up``: larger values, ``down``: smaller, ``out``: a bigger box)."""

    key: str
    unit: str
    default: object
    lo: float | None
    hi: float | None
    hw: float | None = None
    hw_text: str = ""
    looser: str = "up"
    lo_open: bool = False
    note: str = ""


TABLE: tuple[LimitSpec, ...] = (
    LimitSpec("tcp_speed", "m/s", 0.25, 0.0, HW.tcp_speed, HW.tcp_speed, "the UR5e's TCP speed (1 m/s)",
              lo_open=True, note="the gate's TCP speed check; the streamer's and the child's speed caps"),
    LimitSpec("tcp_force", "N", 40.0, 0.0, HW.tcp_force, HW.tcp_force, "the UR5e F/T sensor's range (50 N)",
              lo_open=True, note="ForceMonitor: |F| above this counts as a collision"),
    LimitSpec("force_samples", "samples", 3, 1, 10, note="consecutive samples above tcp_force before the trip"),
    LimitSpec("joint_speed_scale", "x 180 deg/s", 1.0, 0.0, 1.0, 1.0, "180 deg/s on every UR5e joint",
              looser="", lo_open=True, note="the gate's joint speed limit = scale x pi rad/s"),
    LimitSpec("joint_acc", "rad/s^2", 16.0, 0.0, HW.joint_acc, HW.joint_acc, "ur_rtde's joint acceleration bound "
              "(40 rad/s^2)", lo_open=True, note="the gate's joint acceleration check (default 2 x streaming)"),
    LimitSpec("joint_min", "rad", -TWO_PI, -HW.joint_range, HW.joint_range, HW.joint_range, "the UR5e joint range "
              "(+/-2 pi)", looser="down", note="the gate's joint range"),
    LimitSpec("joint_max", "rad", TWO_PI, -HW.joint_range, HW.joint_range, HW.joint_range, "the UR5e joint range "
              "(+/-2 pi)", note="the gate's joint range"),
    LimitSpec("max_joint_step", "rad", 0.01, 0.0, 0.02, lo_open=True,
              note="the gate: largest joint change between two servo commands (pi rad/s moves 0.0063 per 2 ms)"),
    LimitSpec("workspace", "m", (-0.8, -0.8, 0.0, 0.8, 0.8, 0.9), -HW.reach, HW.reach, HW.reach,
              "the UR5e's reach (0.85 m); z from the table (0) to 1.0 m", looser="out",
              note="the gate's TCP box (default geometry.workspace)"),
    LimitSpec("keep_out", "planes", (), None, None, looser="",
              note="planes added to the tray plane (never replacing it)"),
    LimitSpec("tray_margin", "m", 0.002, 0.0, 0.05, looser="down", note="the tray plane's margin"),
    LimitSpec("state_timeout", "s", 0.05, 0.004, 0.2,
              note="dry run: StateFreshnessMonitor; wall clock (real cell, --wire): the control child's "
                   "stale-state limit, round(state_timeout x rate_hz) cycles"),
    LimitSpec("camera_timeout", "s", 0.5, 0.0, 2.0, lo_open=True, note="CameraStalenessMonitor"),
    LimitSpec("max_missed", "deadlines", 10, 0, 100,
              note="dry run only (DeadlineMonitor); refused on a real robot"),
    LimitSpec("miss_window", "s", 1.0, 0.0, 10.0, looser="down", lo_open=True,
              note="dry run only (DeadlineMonitor); refused on a real robot"),
    LimitSpec("check_links", "bool", True, None, None, looser="",
              note="false refused on a real robot (cell.config)"),
    LimitSpec("watchdog_hz", "Hz", 10.0, 2.0, HW.control_hz / 4, HW.control_hz,
              "the controller's 500 Hz cycle (a watchdog period of at least 4 of its cycles)",
              looser="down", note="Limits.watchdog_hz: the controller watchdog the control child arms; "
                                  "also control.watchdog_hz"),
)
SPECS = {s.key: s for s in TABLE}
KEYS = set(SPECS)
WORKSPACE_Z_MAX = 1.0     # m above the base: the UR5e's reach above its shoulder


@dataclass(frozen=True)
class KeepOut:
    """Half-space the TCP must stay in: normal . (p - point) >= margin (normal is unit)."""

    point: np.ndarray
    normal: np.ndarray
    margin: float = 0.0

    def distance(self, p) -> float:
        """Signed clearance above the plane minus the margin (>= 0: allowed)."""
        return float(np.dot(self.normal, np.asarray(p, dtype=float) - self.point)) - self.margin


def tray_keep_out(base_T_tray, margin: float = 0.002) -> KeepOut:
    """The tray plane (its frame's x-y plane; normal = tray z) from a UR pose or 4x4."""
    from planning.frames import pose_to_matrix
    T = np.asarray(base_T_tray, dtype=float)
    if T.shape != (4, 4):
        T = pose_to_matrix(T)
    n = T[:3, 2] / np.linalg.norm(T[:3, 2])
    return KeepOut(T[:3, 3].copy(), n, float(margin))


def _default_v() -> np.ndarray:
    return np.full(6, np.pi)


@dataclass(frozen=True)
class Limits:
    workspace: np.ndarray = field(default_factory=lambda: np.array([-0.8, -0.8, 0.0, 0.8, 0.8, 0.9]))
    keep_out: tuple = ()
    tcp_speed: float = 0.25
    q_min: np.ndarray = field(default_factory=lambda: np.full(6, -TWO_PI))
    q_max: np.ndarray = field(default_factory=lambda: np.full(6, TWO_PI))
    v_max: np.ndarray = field(default_factory=_default_v)
    a_max: np.ndarray = field(default_factory=lambda: np.full(6, 16.0))
    max_step: np.ndarray = field(default_factory=lambda: np.full(6, 0.01))
    tcp_force: float = 40.0
    force_samples: int = 3
    state_timeout: float = 0.05
    camera_timeout: float = 0.5
    max_missed: int = 10
    miss_window: float = 1.0
    check_links: bool = True      # elbow, wrists and flange must respect the keep-out planes too
    # Hz: the controller stops the arm when the control loop has not kicked its watchdog for
    # 1/watchdog_hz s (drivers.control_process arms it in the child)
    watchdog_hz: float = 10.0
    # one line per configured value looser than the cell's default (printed at start, recorded)
    loosened: tuple = field(default=(), compare=False)

    def __post_init__(self):
        ws = np.asarray(self.workspace, dtype=float)
        if ws.shape != (6,) or np.any(ws[3:] <= ws[:3]):
            raise ValueError(f"workspace: expected [xmin, ymin, zmin, xmax, ymax, zmax] with max > min, got {ws}")
        for name in ("q_min", "q_max", "v_max", "a_max", "max_step"):
            a = np.asarray(getattr(self, name), dtype=float)
            if a.shape == ():
                a = np.full(6, float(a))
            if a.shape != (6,) or not np.all(np.isfinite(a)):
                raise ValueError(f"{name}: expected 6 finite numbers, got {a}")
            object.__setattr__(self, name, a)
        object.__setattr__(self, "workspace", ws)
        if np.any(self.q_max <= self.q_min):
            raise ValueError("joint limits: every joint_max must exceed joint_min")
        for name in ("v_max", "a_max", "max_step"):
            if np.any(getattr(self, name) <= 0):
                raise ValueError(f"{name}: every limit must be > 0")
        if not self.tcp_speed > 0 or not self.tcp_force > 0:
            raise ValueError("tcp_speed and tcp_force must be > 0")

    @staticmethod
    def from_config(data: dict | None, geometry=None, kin=None, source: str = "") -> Limits:
        return limits_from_config(data, geometry, kin, source)

    # -- pure checks (None: allowed, else the reason) ------------------------
    def joint_position_violation(self, q) -> str | None:
        bad = np.flatnonzero((q < self.q_min) | (q > self.q_max))
        if bad.size:
            j = int(bad[0])
            return f"joint {j} at {q[j]:.4f} rad outside [{self.q_min[j]:.4f}, {self.q_max[j]:.4f}]"
        return None

    def tcp_position_violation(self, p) -> str | None:
        ws = self.workspace
        if np.any(p < ws[:3]) or np.any(p > ws[3:]):
            return (f"TCP ({p[0]:.3f}, {p[1]:.3f}, {p[2]:.3f}) m outside the workspace box "
                    f"[{', '.join(f'{v:.3f}' for v in ws)}]")
        for i, k in enumerate(self.keep_out):
            d = k.distance(p)
            if d < 0:
                return f"TCP {-d * 1000:.1f} mm inside keep-out plane {i} (margin {k.margin * 1000:.1f} mm)"
        return None


def _bound_error(f: Fields, key: str, v: float, spec: LimitSpec, what: str = "") -> ConfigError | None:
    """The one-line refusal of ``v`` outside the spec's range (None: inside)."""
    name = f"{what} = " if what else ""
    u = spec.unit
    if spec.lo is not None and (v <= spec.lo if spec.lo_open else v < spec.lo):
        if spec.hw is not None and spec.looser == "down" and -v > spec.hw:
            return f.error(key, f"{name}{v:g} {u} is beyond {spec.hw_text} (fix: at least {spec.lo:g})")
        rel = ">" if spec.lo_open else ">="
        return f.error(key, f"{name}{v:g} {u} is outside the cell's range (fix: {rel} {spec.lo:g})")
    if spec.hi is not None and v > spec.hi:
        if spec.hw is not None and v > spec.hw:
            return f.error(key, f"{name}{v:g} {u} is beyond {spec.hw_text} (fix: at most {spec.hi:g})")
        return f.error(key, f"{name}{v:g} {u} is beyond the cell's safe range (fix: at most {spec.hi:g})")
    return None


def _looser(value, default, looser: str) -> bool:
    v, d = np.asarray(value, float), np.asarray(default, float)
    if looser == "up":
        return bool(np.any(v > d + 1e-12))
    if looser == "down":
        return bool(np.any(v < d - 1e-12))
    return False


def _fmt(v) -> str:
    a = np.asarray(v, float)
    if a.shape == () or np.all(a == a.flat[0]):
        return f"{float(a.flat[0]):g}"
    return "[" + ", ".join(f"{x:g}" for x in a) + "]"


def limits_from_config(data: dict | None, geometry=None, kin=None, source: str = "") -> Limits:
    """Limits from the config's ``limits`` mapping (unknown keys rejected, every value within its
    ``TABLE`` range), geometry for the workspace and tray plane defaults, kin for the joint limit
    defaults. ``Limits.loosened``: one line per value looser than the cell's default."""
    f = Fields(data or {}, "limits", source)
    f.unknown(KEYS)
    v_kin = np.asarray(getattr(kin, "v_max", _default_v()), dtype=float)
    a_kin = np.asarray(getattr(kin, "a_max", np.full(6, 8.0)), dtype=float)
    q_min_kin = np.asarray(getattr(kin, "q_min", np.full(6, -TWO_PI)), dtype=float)
    q_max_kin = np.asarray(getattr(kin, "q_max", np.full(6, TWO_PI)), dtype=float)
    loosened: list[str] = []

    def warn_if_looser(key, value, default):
        spec = SPECS[key]
        if _looser(value, default, spec.looser):
            loosened.append(f"{source}limits.{key}: {_fmt(value)} {spec.unit} is looser than the cell's "
                            f"{_fmt(default)} {spec.unit}")

    def scalar(key, default=None, integer=False):
        spec = SPECS[key]
        d = spec.default if default is None else default
        v = f.integer(key, int(d)) if integer else f.num(key, float(d))
        err = _bound_error(f, key, float(v), spec)
        if err is not None:
            raise err
        warn_if_looser(key, v, d)
        return v

    def vec6(key, default):
        """6 numbers, or one number for every joint, each within the key's range."""
        spec = SPECS[key]
        default = np.asarray(default, dtype=float)
        if not f.has(key):
            return default
        v = f.data[key]
        if isinstance(v, (int, float)) and not isinstance(v, bool):
            out = np.full(6, f.num(key))
        else:
            out = np.asarray(f.vector(key, 6), dtype=float)
        for j, x in enumerate(out):
            err = _bound_error(f, key, float(x), spec, "" if np.all(out == out[0]) else f"[{j}]")
            if err is not None:
                raise err
        warn_if_looser(key, out, default)
        return out

    scale = scalar("joint_speed_scale")
    ws_spec = SPECS["workspace"]
    ws_default = np.asarray(getattr(geometry, "workspace", ws_spec.default), dtype=float)
    ws = np.asarray(f.vector("workspace", 6, list(ws_default)), dtype=float)
    if np.any(ws[3:] <= ws[:3]):
        raise f.error("workspace", f"each max must exceed its min, got {ws.tolist()} "
                      "(fix: [xmin, ymin, zmin, xmax, ymax, zmax])")
    lo_ws = np.array([-HW.reach, -HW.reach, 0.0])
    hi_ws = np.array([HW.reach, HW.reach, WORKSPACE_Z_MAX])
    if np.any(ws[:3] < lo_ws) or np.any(ws[3:] > hi_ws):
        raise f.error("workspace", f"{ws.tolist()} m is beyond {ws_spec.hw_text} (fix: within "
                      f"{np.r_[lo_ws, hi_ws].tolist()})")
    box0 = np.asarray(ws_spec.default, dtype=float)
    if np.any(ws[:3] < box0[:3] - 1e-12) or np.any(ws[3:] > box0[3:] + 1e-12):
        loosened.append(f"{source}limits.workspace: {_fmt(ws)} m is larger than the cell's {_fmt(box0)} m")
    margin = scalar("tray_margin")
    planes = []
    if geometry is not None and getattr(geometry, "base_T_tray", None) is not None:
        planes.append(tray_keep_out(geometry.base_T_tray, margin))     # always: keep_out only adds
    if f.has("keep_out"):
        raw = f.data["keep_out"]
        if not isinstance(raw, list):
            raise f.error("keep_out", "must be a list of {point, normal, margin} (fix: [] adds none; the tray "
                          "plane is always kept)")
        for i, item in enumerate(raw):
            pf = Fields(item, f"limits.keep_out[{i}]", source)
            pf.unknown({"point", "normal", "margin"})
            n = np.asarray(pf.vector("normal", 3), dtype=float)
            if np.linalg.norm(n) < 1e-9:
                raise pf.error("normal", "must not be zero (fix: the plane's outward normal)")
            planes.append(KeepOut(np.asarray(pf.vector("point", 3), dtype=float), n / np.linalg.norm(n),
                                  pf.num("margin", margin, ge=0.0)))
    q_min = vec6("joint_min", q_min_kin)
    q_max = vec6("joint_max", q_max_kin)
    if np.any(q_max <= q_min):
        raise f.error("joint_max", "every joint_max must exceed its joint_min")
    a_default = 2.0 * a_kin      # twice the streaming limit: the gate catches what no jerk-limited stream makes
    values = dict(
        workspace=ws, keep_out=tuple(planes),
        tcp_speed=scalar("tcp_speed"),
        q_min=q_min, q_max=q_max,
        v_max=v_kin * scale,
        a_max=vec6("joint_acc", a_default),
        max_step=vec6("max_joint_step", np.full(6, SPECS["max_joint_step"].default)),
        tcp_force=scalar("tcp_force"),
        force_samples=scalar("force_samples", integer=True),
        state_timeout=scalar("state_timeout"),
        camera_timeout=scalar("camera_timeout"),
        max_missed=scalar("max_missed", integer=True),
        miss_window=scalar("miss_window"),
        check_links=f.boolean("check_links", True),
        watchdog_hz=scalar("watchdog_hz"),
    )
    try:
        return Limits(**values, loosened=tuple(loosened))
    except ValueError as e:
        raise ConfigError(f"{source}limits: {e}") from None
