"""Safety limits of the cell, read from the config's ``limits`` section.

Everything is in the robot base frame and SI units. Keys of ``limits`` (all optional):

    tcp_speed: 0.25            m/s, linear TCP speed (ISO 10218-1 reduced speed)
    tcp_force: 40.0            N, TCP force magnitude that counts as a collision
    force_samples: 3           consecutive samples above tcp_force before it trips
    joint_speed_scale: 1.0     fraction of the UR5e joint speed limit
    joint_acc: [6] or number   rad/s^2 (default: 2 x the UR5e streaming limit)
    joint_min/joint_max: [6]   rad (default +/- 2 pi)
    max_joint_step: 0.01       rad, largest change of any joint between two servo commands
    workspace: [xmin, ymin, zmin, xmax, ymax, zmax]   (default: geometry.workspace)
    keep_out: [{point: [3], normal: [3], margin: m}, ...]  the TCP must stay >= margin on
                               the normal's side of each plane (default: the tray plane)
    tray_margin: 0.002         m, margin of the default tray plane
    state_timeout: 0.05        s, robot state timestamp not advancing -> link lost
    camera_timeout: 0.5        s, no new camera frame -> camera lost
    max_missed: 10             control deadlines missed within miss_window -> trip
    miss_window: 1.0           s
    check_links: true          elbow, wrist and flange points also kept out of the keep-out planes
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from planning.validate import ConfigError, Fields

KEYS = {"tcp_speed", "tcp_force", "force_samples", "joint_speed_scale", "joint_acc", "joint_min",
        "joint_max", "max_joint_step", "workspace", "keep_out", "tray_margin", "state_timeout",
        "camera_timeout", "max_missed", "miss_window", "check_links"}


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
    q_min: np.ndarray = field(default_factory=lambda: np.full(6, -2 * np.pi))
    q_max: np.ndarray = field(default_factory=lambda: np.full(6, 2 * np.pi))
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


def limits_from_config(data: dict | None, geometry=None, kin=None, source: str = "") -> Limits:
    """Limits from the config's ``limits`` mapping (unknown keys rejected), geometry for the
    workspace and tray plane defaults, kin for the joint limit defaults."""
    f = Fields(data or {}, "limits", source)
    f.unknown(KEYS)
    v_kin = np.asarray(getattr(kin, "v_max", _default_v()), dtype=float)
    a_kin = np.asarray(getattr(kin, "a_max", np.full(6, 8.0)), dtype=float)
    q_min_kin = np.asarray(getattr(kin, "q_min", np.full(6, -2 * np.pi)), dtype=float)
    q_max_kin = np.asarray(getattr(kin, "q_max", np.full(6, 2 * np.pi)), dtype=float)

    def vec6(key, default, positive=True):
        """6 numbers, or one number for every joint."""
        if not f.has(key):
            return np.asarray(default, dtype=float)
        v = f.data[key]
        if isinstance(v, (int, float)) and not isinstance(v, bool):
            return np.full(6, f.num(key, gt=0.0) if positive else f.num(key))
        out = np.asarray(f.vector(key, 6), dtype=float)
        if positive and np.any(out <= 0):
            raise f.error(key, f"every value must be > 0, got {out.tolist()}")
        return out

    scale = f.num("joint_speed_scale", 1.0, gt=0.0, le=1.0)
    ws_default = list(getattr(geometry, "workspace", Limits().workspace))
    ws = np.asarray(f.vector("workspace", 6, ws_default), dtype=float)
    if np.any(ws[3:] <= ws[:3]):
        raise f.error("workspace", f"each max must exceed its min, got {ws.tolist()} "
                      "(fix: [xmin, ymin, zmin, xmax, ymax, zmax])")
    margin = f.num("tray_margin", 0.002, ge=0.0)
    if f.has("keep_out"):
        raw = f.data["keep_out"]
        if not isinstance(raw, list):
            raise f.error("keep_out", "must be a list of {point, normal, margin} (fix: use [] for none)")
        planes = []
        for i, item in enumerate(raw):
            pf = Fields(item, f"limits.keep_out[{i}]", source)
            pf.unknown({"point", "normal", "margin"})
            n = np.asarray(pf.vector("normal", 3), dtype=float)
            if np.linalg.norm(n) < 1e-9:
                raise pf.error("normal", "must not be zero (fix: the plane's outward normal)")
            planes.append(KeepOut(np.asarray(pf.vector("point", 3), dtype=float), n / np.linalg.norm(n),
                                  pf.num("margin", margin, ge=0.0)))
        keep = tuple(planes)
    elif geometry is not None and getattr(geometry, "base_T_tray", None) is not None:
        keep = (tray_keep_out(geometry.base_T_tray, margin),)
    else:
        keep = ()
    q_min = vec6("joint_min", q_min_kin, positive=False)
    q_max = vec6("joint_max", q_max_kin, positive=False)
    if np.any(q_max <= q_min):
        raise f.error("joint_max", "every joint_max must exceed its joint_min")
    try:
        return Limits(
            workspace=ws, keep_out=keep,
            tcp_speed=f.num("tcp_speed", 0.25, gt=0.0, le=1.0),
            q_min=q_min, q_max=q_max,
            v_max=v_kin * scale,
            # Twice the streaming limit: the gate catches what no jerk-limited stream produces.
            a_max=vec6("joint_acc", 2.0 * a_kin),
            max_step=vec6("max_joint_step", np.full(6, 0.01)),
            tcp_force=f.num("tcp_force", 40.0, gt=0.0),
            force_samples=f.integer("force_samples", 3, ge=1),
            state_timeout=f.num("state_timeout", 0.05, gt=0.0),
            camera_timeout=f.num("camera_timeout", 0.5, gt=0.0),
            max_missed=f.integer("max_missed", 10, ge=0),
            miss_window=f.num("miss_window", 1.0, gt=0.0),
            check_links=f.boolean("check_links", True),
        )
    except ValueError as e:
        raise ConfigError(f"{source}limits: {e}") from None
