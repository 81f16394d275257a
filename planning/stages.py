"""The three placement stage spaces (DESIGN §5): configuration -> free-part shape and gripper pose.

- Stage I, free transport: the straight hanging strip (phi = pi/2, k = 0) moved by
  its gripper pose (x, y, z, yaw) in the tray frame; the strip hangs in the vertical
  plane through the gripper with that yaw.
- Stage II, tip rolling: tip pinned at the target, C2 = (phi(0), k, L~), s0 = L~/4
  (right) or 3 L~/4 (left).
- Stage III, rolling placement: flat segment [0, l] on the tray, then the elastica
  from the lift-off inflection (phi = 0 right, pi left), C3 = (l, k, L~).

Every builder is vectorised over configurations and returns a ``Batch``: 101 shape
samples of the free part (s = 0 .. L_f, the flat part included), the gripper pose
at s = L_f, the axis angle and the suspended (elastica) length. ``fast=True`` uses
the per-k tables (grid k only), ``fast=False`` the closed form (any k).
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field
from functools import lru_cache

import numpy as np

from planning import elastica, fasteval, frames
from planning.frames import CellGeometry
from planning.job import Job, PlanePose

N_SHAPE = 101


@dataclass(frozen=True)
class Setup:
    """What the stage builders need from a job and the cell."""

    job: Job
    geometry: CellGeometry
    tip_x: float | None = None      # tip x in the plane (default: the job target); replans may move it
    # m, plane x: a curled strip's hanging tip sits this far from where the straight strip's would
    # (PlannerSettings.touch_offset): the transport ends this much the other way, so that it
    # touches down on the pinned tip
    touch_shift: float = 0.0

    @property
    def L_f(self) -> float:
        return self.job.dlo.free_length

    @property
    def h(self) -> float:
        return self.job.surface.height

    @property
    def direction(self) -> str:
        return self.job.direction

    @property
    def sign(self) -> float:
        return 1.0 if self.direction == "right" else -1.0

    @property
    def phi_flat(self) -> float:
        return 0.0 if self.direction == "right" else math.pi

    @property
    def phi_end2(self) -> float:
        """phi(0) at the end of stage II."""
        return self.phi_flat

    @property
    def x_tip(self) -> float:
        return self.job.target.x if self.tip_x is None else self.tip_x

    @property
    def s0_frac(self) -> float:
        return 0.25 if self.direction == "right" else 0.75

    def table(self) -> fasteval.KTable:
        return fasteval.table(self.direction)

    def base_T_plane(self, frame=None) -> np.ndarray:
        return frames.base_T_plane(self.geometry, self.plane if frame is None else frame_pose(frame))

    @property
    def plane(self) -> PlanePose:
        return self.job.plane

    def plane_frame(self) -> np.ndarray:
        p = self.job.plane
        return np.array([p.x, p.y, p.z, p.yaw])

    def touch_gripper_tray(self) -> np.ndarray:
        """Stage I goal: gripper (x, y, z, yaw) in the tray frame with the tip on the target."""
        p = self.job.plane
        c, s = math.cos(p.yaw), math.sin(p.yaw)
        x = self.x_tip - self.touch_shift
        return np.array([p.x + x * c, p.y + x * s, p.z + self.h + self.L_f, p.yaw])


def frame_pose(frame) -> PlanePose:
    f = [float(v) for v in frame]
    return PlanePose(f[0], f[1], f[2], f[3])


@dataclass
class Batch:
    """N configurations of one stage with their shapes (plane coordinates, y up)."""

    stage: int
    k: np.ndarray
    Lt: np.ndarray
    l: np.ndarray
    phi0: np.ndarray
    shape: np.ndarray        # (N, 101, 3): x, y, phi from the tip to the gripper
    psi: np.ndarray          # (N,) elastica axis angle
    suspended: np.ndarray    # (N,) length of the contact-free elastica part
    frame: np.ndarray        # (N, 4) vertical plane of the strip in the tray frame
    s0: np.ndarray = field(default=None)
    grip_tray: np.ndarray | None = None   # stage I: (N, 4) gripper in the tray frame

    def __len__(self) -> int:
        return len(self.k)

    @property
    def gripper(self) -> np.ndarray:
        return self.shape[:, -1, :]

    @property
    def base(self) -> np.ndarray:
        return self.shape[:, 0, :]


def _col(a, n=None) -> np.ndarray:
    a = np.atleast_1d(np.asarray(a, dtype=float))
    return np.broadcast_to(a, (n,)).copy() if n is not None else a


def _s_grid(L_f: float) -> np.ndarray:
    return np.linspace(0.0, L_f, N_SHAPE)


def _local(setup: Setup, k, w, fast: bool):
    """Tip-local unit-period (x, y, phi) of the inflection-tip elastica at w = s / L~ (N, M)."""
    if fast:
        # Bilinear in (k row, w) on the interleaved table; exact rows on the grid, O(dk^2) between.
        tab = setup.table()
        kf = np.clip(np.asarray(k, dtype=float) / fasteval.K_STEP - 1.0, 0.0, len(tab.ks) - 1.0)
        r0 = np.minimum(kf.astype(int), len(tab.ks) - 2)
        tk = kf - r0
        tk = np.where(tk < 1e-9, 0.0, tk)
        f = np.clip(w / tab.dw, 0.0, fasteval.N_W - 1 - 1e-9)
        j = f.astype(int)
        t = (f - j)[..., None]
        flat = tab.xyphi.reshape(-1, 3)
        idx = r0[:, None] * fasteval.N_W + j          # flat row-major index: one take per corner
        out = np.take(flat, idx, axis=0)
        out += (np.take(flat, idx + 1, axis=0) - out) * t
        if np.any(tk):
            idx += fasteval.N_W
            hi = np.take(flat, idx, axis=0)
            hi += (np.take(flat, idx + 1, axis=0) - hi) * t
            out += (hi - out) * tk[:, None, None]
        return out[..., 0], out[..., 1], out[..., 2]
    sh = elastica.shape(np.asarray(k)[:, None], setup.s0_frac, 1.0, w)
    return sh.x, sh.y, sh.phi


def _rotate(x, y, ang):
    c, s = np.cos(ang), np.sin(ang)
    return c * x - s * y, s * x + c * y


def stage1(setup: Setup, grip_tray) -> Batch:
    """Straight hanging strip for gripper poses (N, 4) = (x, y, z, yaw) in the tray frame.

    Plane coordinates: x is the gripper's projection on the job plane's x axis, y its
    height above the plane origin. ``frame`` is the strip's own vertical plane (yaw),
    placed so the strip has the same plane coordinates in it; it equals the job
    plane at the touch pose.
    """
    g = np.atleast_2d(np.asarray(grip_tray, dtype=float))
    n = len(g)
    p = setup.job.plane
    ex = np.array([math.cos(p.yaw), math.sin(p.yaw)])
    gx = (g[:, 0] - p.x) * ex[0] + (g[:, 1] - p.y) * ex[1]
    gy = g[:, 2] - p.z
    s = _s_grid(setup.L_f)
    shape = np.empty((n, N_SHAPE, 3))
    shape[:, :, 0] = gx[:, None]
    shape[:, :, 1] = gy[:, None] - setup.L_f + s[None, :]
    shape[:, :, 2] = math.pi / 2
    fr = np.empty((n, 4))
    fr[:, 0] = g[:, 0] - gx * np.cos(g[:, 3])
    fr[:, 1] = g[:, 1] - gx * np.sin(g[:, 3])
    fr[:, 2] = p.z
    fr[:, 3] = g[:, 3]
    z = np.zeros(n)
    return Batch(stage=1, k=z, Lt=z.copy(), l=z.copy(), phi0=np.full(n, math.pi / 2), shape=shape,
                 psi=np.full(n, math.pi / 2), suspended=np.full(n, setup.L_f), frame=fr, s0=z.copy(),
                 grip_tray=g.copy())


def stage2(setup: Setup, phi0, k, Lt, fast: bool = True) -> Batch:
    """Tip pinned at (x_tip, h) with tangent phi0; elastica (k, L~) with s0 at the inflection."""
    phi0, k, Lt = np.broadcast_arrays(_col(phi0), _col(k), _col(Lt))
    phi0, k, Lt = phi0.astype(float), k.astype(float), Lt.astype(float)
    n = len(k)
    s = _s_grid(setup.L_f)
    w = s[None, :] / Lt[:, None]
    lx, ly, lp = _local(setup, k, w, fast)
    rx, ry = _rotate(lx, ly, phi0[:, None])
    shape = np.empty((n, N_SHAPE, 3))
    shape[:, :, 0] = setup.x_tip + Lt[:, None] * rx
    shape[:, :, 1] = setup.h + Lt[:, None] * ry
    shape[:, :, 2] = phi0[:, None] + lp
    psi = np.asarray(elastica.psi_from_tip(k, setup.s0_frac, 1.0, phi0), dtype=float)
    return Batch(stage=2, k=k, Lt=Lt, l=np.zeros(n), phi0=phi0, shape=shape, psi=psi,
                 suspended=np.full(n, setup.L_f), frame=np.tile(setup.plane_frame(), (n, 1)),
                 s0=setup.s0_frac * Lt)


def stage3(setup: Setup, l, k, Lt, fast: bool = True) -> Batch:
    """Flat [0, l] on the tray from the tip, then the elastica from the lift-off inflection."""
    l, k, Lt = np.broadcast_arrays(_col(l), _col(k), _col(Lt))
    l, k, Lt = l.astype(float), k.astype(float), Lt.astype(float)
    n = len(k)
    s = _s_grid(setup.L_f)[None, :]
    flat = s <= l[:, None]
    w = np.maximum(s - l[:, None], 0.0) / Lt[:, None]
    lx, ly, lp = _local(setup, k, w, fast)
    rx, ry = _rotate(lx, ly, setup.phi_flat)
    x_lift = setup.x_tip + setup.sign * l
    shape = np.empty((n, N_SHAPE, 3))
    shape[:, :, 0] = np.where(flat, setup.x_tip + setup.sign * s, x_lift[:, None] + Lt[:, None] * rx)
    shape[:, :, 1] = np.where(flat, setup.h, setup.h + Lt[:, None] * ry)
    shape[:, :, 2] = np.where(flat, setup.phi_flat, setup.phi_flat + lp)
    psi = np.asarray(elastica.psi_from_tip(k, setup.s0_frac, 1.0, setup.phi_flat), dtype=float)
    return Batch(stage=3, k=k, Lt=Lt, l=l, phi0=np.full(n, setup.phi_flat), shape=shape, psi=psi,
                 suspended=setup.L_f - l, frame=np.tile(setup.plane_frame(), (n, 1)),
                 s0=setup.s0_frac * Lt)


def tcp_poses(setup: Setup, batch: Batch) -> np.ndarray:
    """UR TCP poses (N, 6) in the robot base frame for the batch's gripper poses (vectorised
    ``frames.tcp_pose``: the same frames, one rotation conversion for the whole batch)."""
    g = batch.gripper
    n = len(g)
    t = np.stack([np.cos(g[:, 2]), np.sin(g[:, 2]), np.zeros(n)], axis=-1)
    nrm = np.stack([-np.sin(g[:, 2]), np.cos(g[:, 2]), np.zeros(n)], axis=-1)
    z = -t
    if setup.geometry.tool_turned:
        nrm = -nrm                                                    # frames.plane_T_tcp: turned by pi
    R_pt = np.stack([nrm, np.cross(z, nrm), z], axis=-1)              # plane_T_tcp rotation
    p_pt = np.concatenate([g[:, :2], np.zeros((n, 1))], axis=1) + setup.geometry.gripper.tcp_depth * t
    yaw = batch.frame[:, 3]
    c, s = np.cos(yaw), np.sin(yaw)
    R_tp = np.zeros((n, 3, 3))                                        # tray_T_plane rotation
    R_tp[:, :, 0] = np.stack([c, s, np.zeros(n)], axis=-1)
    R_tp[:, 2, 1] = 1.0
    R_tp[:, :, 2] = np.stack([s, -c, np.zeros(n)], axis=-1)
    bT = _base_T_tray(tuple(setup.geometry.base_T_tray))
    R = bT[:3, :3] @ R_tp @ R_pt
    p = (bT[:3, :3] @ (np.einsum("nij,nj->ni", R_tp, p_pt) + batch.frame[:, :3]).T).T + bT[:3, 3]
    return np.concatenate([p, frames.matrix_to_rotvec(R)], axis=1)


def tcp_positions_axes(setup: Setup, batch: Batch) -> tuple[np.ndarray, np.ndarray]:
    """TCP positions and approach (z) axes (N, 3) in the base frame, vectorised."""
    g = batch.gripper
    t = np.stack([np.cos(g[:, 2]), np.sin(g[:, 2])], axis=-1)
    pts = g[:, :2] + setup.geometry.gripper.tcp_depth * t
    bT = _base_T_tray(tuple(setup.geometry.base_T_tray))
    yaw = batch.frame[:, 3]
    ex = np.stack([np.cos(yaw), np.sin(yaw), np.zeros_like(yaw)], axis=-1)
    ey = np.array([0.0, 0.0, 1.0])
    origin = batch.frame[:, :3]
    p_tray = origin + pts[:, 0:1] * ex + pts[:, 1:2] * ey
    z_tray = -(t[:, 0:1] * ex + t[:, 1:2] * ey)
    p_base = p_tray @ bT[:3, :3].T + bT[:3, 3]
    z_base = z_tray @ bT[:3, :3].T
    return p_base, z_base


@lru_cache(maxsize=16)
def _base_T_tray(pose: tuple) -> np.ndarray:
    return frames.pose_to_matrix(pose)


@dataclass
class PlanNode:
    """One planned configuration: the plan JSON node keys plus ``frame`` and ``t``."""

    stage: int
    k: float
    s0: float
    Ltilde: float
    l: float
    psi: float
    base: list          # [x, y, phi(0)] of the tip, plane frame
    gripper: list       # [x, y, phi] at s = L_f, plane frame
    tcp: list           # UR pose of the TCP in the base frame
    q: list | None      # joint angles (rad) or None before IK
    shape: np.ndarray   # (101, 3)
    frame: list = field(default_factory=lambda: [0.0, 0.0, 0.0, 0.0])  # [x, y, z, yaw] tray frame
    t: float = 0.0

    def to_json(self) -> dict:
        return {
            "stage": int(self.stage), "k": float(self.k), "s0": float(self.s0),
            "Ltilde": float(self.Ltilde), "l": float(self.l), "psi": float(self.psi),
            "base": [float(v) for v in self.base], "gripper": [float(v) for v in self.gripper],
            "tcp": [float(v) for v in self.tcp],
            "q": None if self.q is None else [float(v) for v in self.q],
            "shape": np.asarray(self.shape, dtype=float).round(9).tolist(),
            "frame": [float(v) for v in self.frame], "t": float(self.t),
        }

    @classmethod
    def from_json(cls, d: dict) -> PlanNode:
        return cls(stage=int(d["stage"]), k=float(d["k"]), s0=float(d["s0"]), Ltilde=float(d["Ltilde"]),
                   l=float(d["l"]), psi=float(d["psi"]), base=list(d["base"]), gripper=list(d["gripper"]),
                   tcp=list(d["tcp"]), q=None if d.get("q") is None else list(d["q"]),
                   shape=np.asarray(d["shape"], dtype=float), frame=list(d.get("frame", [0, 0, 0, 0])),
                   t=float(d.get("t", 0.0)))


def nodes_from_batch(setup: Setup, batch: Batch, Lt_link: float | None = None) -> list[PlanNode]:
    """PlanNodes (without q) for every configuration of a batch.

    Stage I nodes carry the stage II link's L~ (the straight strip is the k -> 0
    limit of every period) and its inflection phase, so (k, s0, L~, base) still
    reproduce the straight shape through the closed form.
    """
    tcps = tcp_poses(setup, batch)
    out = []
    for i in range(len(batch)):
        Lt = float(batch.Lt[i]) if batch.stage != 1 else float(Lt_link or 4.0 * setup.L_f)
        out.append(PlanNode(
            stage=batch.stage, k=float(batch.k[i]), s0=setup.s0_frac * Lt, Ltilde=Lt, l=float(batch.l[i]),
            psi=float(batch.psi[i]), base=batch.base[i].tolist(), gripper=batch.gripper[i].tolist(),
            tcp=tcps[i].tolist(), q=None, shape=batch.shape[i].copy(), frame=batch.frame[i].tolist()))
    return out
