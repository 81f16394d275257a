"""UR5e kinematics: pinocchio model built from the official DH table.

Frames follow the UR controller (and ur_rtde): ``base`` is the controller's base
frame (not ROS ``base_link``, which is rotated by pi about z), the flange is DH
frame 6 (``tool0``), the TCP is ``flange_T_tcp`` after it. At q = 0 the flange
sits at (a2 + a3, -(d4 + d6), d1 - d5) = (-0.8172, -0.2329, 0.0628).

Standard DH per joint i: T_i = Rz(q_i) Tz(d_i) Tx(a_i) Rx(alpha_i). pinocchio puts
the fixed part of link i-1 into joint i's placement and the revolute-Z motion
after it, which is the same product.

Two IK solvers: damped least squares on the SE(3) log error warm-started from a
seed (fast, continuous along a path), and the closed-form 8-branch solution
(Hawkins 2013) used as its fallback/seed and as a test oracle.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import pinocchio as pin

# Official UR5e DH (m, rad).
D = np.array([0.1625, 0.0, 0.0, 0.1333, 0.0997, 0.0996])
A = np.array([0.0, -0.425, -0.3922, 0.0, 0.0, 0.0])
ALPHA = np.array([np.pi / 2, 0.0, 0.0, np.pi / 2, -np.pi / 2, 0.0])

# Robotiq 2F-85 on a UR5e: flange to fingertips (coupling + gripper body + fingers).
ROBOTIQ_2F85_TCP_Z = 0.174

TWO_PI = 2.0 * np.pi
_EYE6 = np.eye(6)
_EYE6.flags.writeable = False


def flange_T_tcp_for(gripper=None, fingertip_z: float = ROBOTIQ_2F85_TCP_Z) -> np.ndarray:
    """Flange -> TCP for a gripper mounted on the flange axis.

    The TCP lies on the flange z axis; ``planning.frames`` puts it
    ``gripper.tcp_depth`` back from the finger exit point towards the flange.
    """
    depth = 0.0 if gripper is None else float(getattr(gripper, "tcp_depth", 0.0))
    T = np.eye(4)
    T[2, 3] = fingertip_z - depth
    return T


def _as_transform(flange_T_tcp) -> np.ndarray:
    if flange_T_tcp is None:
        return flange_T_tcp_for()
    a = np.asarray(flange_T_tcp, dtype=float)
    if a.shape == (4, 4):
        return a.copy()
    if a.shape == ():                       # a bare z offset
        T = np.eye(4)
        T[2, 3] = float(a)
        return T
    if a.shape == (6,):                     # UR pose [x, y, z, rx, ry, rz]
        T = np.eye(4)
        T[:3, :3] = pin.exp3(a[3:])
        T[:3, 3] = a[:3]
        return T
    raise ValueError(f"flange_T_tcp: expected 4x4, a UR pose or a z offset, got shape {a.shape}")


def dh_link(theta, d, a, alpha) -> np.ndarray:
    """One standard-DH link transform Rz(theta) Tz(d) Tx(a) Rx(alpha); theta may be (N,)."""
    theta = np.asarray(theta, dtype=float)
    ct, st = np.cos(theta), np.sin(theta)
    ca, sa = np.cos(alpha), np.sin(alpha)
    T = np.zeros(theta.shape + (4, 4))
    T[..., 0, 0], T[..., 0, 1], T[..., 0, 2], T[..., 0, 3] = ct, -st * ca, st * sa, a * ct
    T[..., 1, 0], T[..., 1, 1], T[..., 1, 2], T[..., 1, 3] = st, ct * ca, -ct * sa, a * st
    T[..., 2, 1], T[..., 2, 2], T[..., 2, 3] = sa, ca, d
    T[..., 3, 3] = 1.0
    return T


def dh_fk_batch(Q) -> np.ndarray:
    """Flange poses (N, 4, 4) for joint vectors (N, 6): the plain numpy DH product, vectorised."""
    Q = np.atleast_2d(np.asarray(Q, dtype=float))
    T = np.broadcast_to(np.eye(4), (Q.shape[0], 4, 4)).copy()
    for i in range(6):
        T = T @ dh_link(Q[:, i], D[i], A[i], ALPHA[i])
    return T


def _rigid_inv(T: np.ndarray) -> np.ndarray:
    """Inverse of (..., 4, 4) rigid transforms."""
    Rt = np.swapaxes(T[..., :3, :3], -1, -2)
    out = np.zeros_like(T)
    out[..., :3, :3] = Rt
    out[..., :3, 3] = -(Rt @ T[..., :3, 3:4])[..., 0]
    out[..., 3, 3] = 1.0
    return out


@dataclass
class IKStats:
    """How the last ik() call ended (for benchmarks and diagnostics)."""

    iterations: int = 0
    used_analytic: bool = False
    error: float = float("nan")


class UR5e:
    """UR5e kinematics with a configurable flange -> TCP transform."""

    q_min = np.full(6, -TWO_PI)
    q_max = np.full(6, TWO_PI)
    v_max = np.full(6, np.pi)              # 180 deg/s on every UR5e joint
    # Streaming acceleration limit (rad/s^2): well inside what the arm can do,
    # gentle enough for a strip hanging from the fingers.
    a_max = np.full(6, 8.0)
    # Above the tray region, tool pointing down (TCP z = -base z, TCP x = -base x)
    # with the default Robotiq TCP: TCP at about (0.45, -0.10, 0.30).
    # Shoulder-left, elbow-up, wrist-down branch; see tests/test_ur5e.py.
    HOME_Q = np.array([2.6296, -1.6898, 1.7176, -1.5986, -1.5708, 1.0588])

    def __init__(self, flange_T_tcp=None):
        self.flange_T_tcp = _as_transform(flange_T_tcp)
        self.tcp_T_flange = np.linalg.inv(self.flange_T_tcp)
        self.model = self._build_model(self.flange_T_tcp)
        self.data = self.model.createData()
        self.tcp_frame = self.model.getFrameId("tcp")
        self.flange_frame = self.model.getFrameId("flange")
        self.last_ik = IKStats()

    # -- model -------------------------------------------------------------
    @staticmethod
    def _build_model(flange_T_tcp: np.ndarray) -> pin.Model:
        model = pin.Model()
        model.name = "ur5e"
        parent = 0
        placement = pin.SE3.Identity()
        names = ("shoulder_pan", "shoulder_lift", "elbow", "wrist_1", "wrist_2", "wrist_3")
        for i, name in enumerate(names):
            jid = model.addJoint(parent, pin.JointModelRZ(), placement, name + "_joint",
                                 max_effort=np.array([150.0 if i < 3 else 28.0]),
                                 max_velocity=np.array([np.pi]),
                                 min_config=np.array([-TWO_PI]),
                                 max_config=np.array([TWO_PI]))
            # Kinematics only; a unit inertia keeps the model valid for algorithms that need one.
            model.appendBodyToJoint(jid, pin.Inertia.FromSphere(1.0, 0.05), pin.SE3.Identity())
            link = dh_link(0.0, D[i], A[i], ALPHA[i])
            placement = pin.SE3(link[:3, :3], link[:3, 3])
            parent = jid
        flange = model.addFrame(pin.Frame("flange", parent, 0, placement, pin.FrameType.OP_FRAME))
        tcp = placement * pin.SE3(flange_T_tcp[:3, :3], flange_T_tcp[:3, 3])
        model.addFrame(pin.Frame("tcp", parent, flange, tcp, pin.FrameType.OP_FRAME))
        return model

    # -- forward kinematics ------------------------------------------------
    def _frame(self, q, frame_id: int) -> pin.SE3:
        pin.framesForwardKinematics(self.model, self.data, np.asarray(q, dtype=float))
        return self.data.oMf[frame_id]

    def fk(self, q) -> np.ndarray:
        """Base -> TCP (4x4)."""
        return self._frame(q, self.tcp_frame).homogeneous

    def fk_flange(self, q) -> np.ndarray:
        return self._frame(q, self.flange_frame).homogeneous

    def fk_pose(self, q) -> np.ndarray:
        """UR pose [x, y, z, rx, ry, rz] of the TCP in the base frame."""
        M = self._frame(q, self.tcp_frame)
        return np.concatenate([M.translation, pin.log3(M.rotation)])

    def link_points(self, q) -> np.ndarray:
        """(6, 3) base-frame points for collision checks: elbow, wrist 1, wrist 2, wrist 3
        (DH frames 2-5), flange and TCP."""
        pin.framesForwardKinematics(self.model, self.data, np.asarray(q, dtype=float))
        d = self.data
        return np.array([d.oMi[3].translation, d.oMi[4].translation, d.oMi[5].translation,
                         d.oMi[6].translation, d.oMf[self.flange_frame].translation,
                         d.oMf[self.tcp_frame].translation])

    def fk_batch(self, Q) -> np.ndarray:
        """TCP poses (N, 4, 4) for (N, 6) joint vectors (vectorised numpy DH)."""
        return dh_fk_batch(Q) @ self.flange_T_tcp

    def jacobian(self, q, local: bool = False) -> np.ndarray:
        """6x6 TCP Jacobian [v; w]: world-aligned axes at the TCP point (or TCP-local)."""
        q = np.asarray(q, dtype=float)
        ref = pin.ReferenceFrame.LOCAL if local else pin.ReferenceFrame.LOCAL_WORLD_ALIGNED
        pin.computeJointJacobians(self.model, self.data, q)
        pin.updateFramePlacements(self.model, self.data)
        return pin.getFrameJacobian(self.model, self.data, self.tcp_frame, ref)

    def tcp_velocity(self, q, dq) -> np.ndarray:
        """TCP twist [v, w] in base axes."""
        return self.jacobian(q) @ np.asarray(dq, dtype=float)

    def within_limits(self, q) -> bool:
        q = np.asarray(q, dtype=float)
        return bool(np.isfinite(q).all() and (q >= self.q_min).all() and (q <= self.q_max).all())

    # -- inverse kinematics ------------------------------------------------
    def _dls(self, target: pin.SE3, q0: np.ndarray, tol: float, max_iter: int,
             damping: float) -> tuple[np.ndarray | None, int, float]:
        """Damped least squares on the local SE(3) log error; None when it does not converge."""
        q = q0.copy()
        model, data, fid = self.model, self.data, self.tcp_frame
        err_n = np.inf
        eye = _EYE6
        best_n, best_it = np.inf, 0
        for it in range(1, max_iter + 1):
            pin.framesForwardKinematics(model, data, q)
            M = data.oMf[fid].actInv(target)
            err = pin.log6(M).vector
            err_n = math.sqrt(float(err.dot(err)))        # np.linalg.norm's own formula for a vector
            if err_n < tol:
                return q, it, err_n
            if err_n < 0.9 * best_n:
                best_n, best_it = err_n, it
            elif it - best_it >= 5:
                return None, it, err_n          # stalled (unreachable or stuck at a singularity)
            J = pin.computeFrameJacobian(model, data, q, fid, pin.ReferenceFrame.LOCAL)
            # Right Jacobian of log keeps the step exact for large rotation errors.
            J = pin.Jlog6(M) @ J
            lam = damping * damping * (1.0 + err_n)
            dq = J.T @ np.linalg.solve(J @ J.T + lam * eye, err)
            step = np.abs(dq).max()
            if step > 0.5:                      # trust region: stay on the seed's branch
                dq *= 0.5 / step
            q = q + dq
            if not np.isfinite(q).all():
                return None, it, np.inf
        return None, max_iter, err_n

    def _wrap_near(self, q, seed) -> np.ndarray | None:
        """Shift each joint by multiples of 2 pi to be nearest the seed, inside the limits."""
        q = np.asarray(q, dtype=float)
        seed = np.asarray(seed, dtype=float)
        out = q + TWO_PI * np.round((seed - q) / TWO_PI)
        # The nearest copy may fall just outside +/-2 pi; try the neighbour on the inside.
        out = np.where(out > self.q_max, out - TWO_PI, out)
        out = np.where(out < self.q_min, out + TWO_PI, out)
        if not self.within_limits(out):
            return None
        return out

    def ik(self, T, q_seed=None, tol: float = 1e-5, max_iter: int = 100,
           damping: float = 1e-3, jump_check: float = 0.1) -> np.ndarray | None:
        """Joint angles placing the TCP at T (4x4, base frame), nearest the seed; None if unreachable.

        tol bounds the SE(3) log error (m and rad mixed, TCP-local). DLS from the
        seed first; a result that moved any joint more than ``jump_check`` rad (it
        may have slid onto another branch near a singularity), a failure or a
        result outside the joint limits is checked against the analytic branches,
        each polished by DLS, and the solution nearest the seed wins.
        """
        T = np.asarray(T, dtype=float)
        if T.shape != (4, 4) or not np.all(np.isfinite(T)):
            return None
        seed = self.HOME_Q if q_seed is None else np.asarray(q_seed, dtype=float)
        if not self.maybe_reachable(T):
            self.last_ik = IKStats(0, False, float("inf"))
            return None
        target = pin.SE3(T[:3, :3], T[:3, 3])
        q, it, err = self._dls(target, seed.copy(), tol, max_iter, damping)
        if q is not None:
            q = self._wrap_near(q, seed)
            if q is not None and np.max(np.abs(q - seed)) <= jump_check:
                self.last_ik = IKStats(it, False, err)
                return q
        best, best_d = q, (np.inf if q is None else float(np.linalg.norm(q - seed)))
        self.last_ik = IKStats(it, False, err)
        sols, valid = self.ik_analytic(T)
        cands = [w for w in (self._wrap_near(s, seed) for s in sols[valid]) if w is not None]
        for c in sorted(cands, key=lambda c: float(np.linalg.norm(c - seed))):
            if float(np.linalg.norm(c - seed)) >= best_d:
                break                       # sorted: nothing further can be nearer
            qc, it2, err2 = self._dls(target, c, tol, 20, damping)
            qc = None if qc is None else self._wrap_near(qc, seed)
            if qc is None:
                continue
            d = float(np.linalg.norm(qc - seed))
            if d < best_d:
                best, best_d = qc, d
                self.last_ik = IKStats(it + it2, True, err2)
            break
        return best

    def maybe_reachable(self, T) -> bool:
        """Cheap necessary condition: the wrist centre (flange - d6 z) lies outside the d4 cylinder
        about the base axis and within shoulder-to-wrist reach. False: certainly unreachable."""
        Tf = np.asarray(T, dtype=float) @ self.tcp_T_flange
        c = Tf[:3, 3] - D[5] * Tf[:3, 2]
        if np.hypot(c[0], c[1]) < D[3] - 1e-9:
            return False
        reach = np.hypot(abs(A[1]) + abs(A[2]), D[3]) + D[4]
        return bool(np.linalg.norm(c - (0.0, 0.0, D[0])) <= reach + 1e-9)

    def ik_pose(self, pose, q_seed=None, **kw) -> np.ndarray | None:
        """IK for a UR pose [x, y, z, rx, ry, rz]."""
        return self.ik(_as_transform(np.asarray(pose, dtype=float)), q_seed, **kw)

    def ik_analytic(self, T) -> tuple[np.ndarray, np.ndarray]:
        """All 8 closed-form branches for TCP pose T: (8, 6) angles in (-pi, pi] and (8,) validity.

        Branch order: shoulder (+/-) x wrist (+/-) x elbow (+/-). A branch is invalid
        where the position is out of reach or the wrist is singular (sin q5 = 0).
        """
        T06 = np.asarray(T, dtype=float) @ self.tcp_T_flange
        a2, a3, d4, d6 = A[1], A[2], D[3], D[5]
        p = T06[:3, 3]
        R = T06[:3, :3]
        p05 = p - d6 * R[:, 2]
        r05 = np.hypot(p05[0], p05[1])
        if r05 < abs(d4):
            return np.zeros((8, 6)), np.zeros(8, dtype=bool)
        # Shoulder: two q1 (the wrist centre seen from either side of the base axis).
        phi = np.arccos(np.clip(d4 / r05, -1.0, 1.0))
        q1 = np.arctan2(p05[1], p05[0]) + np.array([phi, -phi]) + np.pi / 2
        c1, s1 = np.cos(q1), np.sin(q1)
        c5 = (p[0] * s1 - p[1] * c1 - d4) / d6
        ok1 = np.abs(c5) <= 1.0 + 1e-9
        a5 = np.arccos(np.clip(c5, -1.0, 1.0))
        # Wrist: +/- q5 for each q1 -> 4 combinations (order: q1 branch, then q5 sign).
        q1w = np.repeat(q1, 2)
        q5 = np.stack([a5, -a5], axis=1).reshape(-1)
        s1w, c1w = np.sin(q1w), np.cos(q1w)
        s5 = np.sin(q5)
        wrist_ok = np.repeat(ok1, 2) & (np.abs(s5) > 1e-9)
        s5s = np.where(wrist_ok, s5, 1.0)
        # x and y axes of the base expressed in frame 6 (rows of R06) fix q6.
        q6 = np.where(wrist_ok, np.arctan2((-R[0, 1] * s1w + R[1, 1] * c1w) / s5s,
                                           (R[0, 0] * s1w - R[1, 0] * c1w) / s5s), 0.0)
        T01 = dh_link(q1w, D[0], A[0], ALPHA[0])
        T45 = dh_link(q5, D[4], A[4], ALPHA[4])
        T56 = dh_link(q6, D[5], A[5], ALPHA[5])
        T14 = _rigid_inv(T01) @ T06 @ _rigid_inv(T56) @ _rigid_inv(T45)
        # Joints 2-4 are parallel: a planar 2-link arm in the x-y plane of frame 1.
        px, py = T14[:, 0, 3], T14[:, 1, 3]
        c3 = (px * px + py * py - a2 * a2 - a3 * a3) / (2 * a2 * a3)
        ok3 = np.abs(c3) <= 1.0 + 1e-9
        a3c = np.arccos(np.clip(c3, -1.0, 1.0))
        q3 = np.stack([a3c, -a3c], axis=1).reshape(-1)       # elbow +/- -> 8 branches
        pxe, pye = np.repeat(px, 2), np.repeat(py, 2)
        q2 = np.arctan2(pye, pxe) - np.arctan2(a3 * np.sin(q3), a2 + a3 * np.cos(q3))
        # R14 = Rz(q2 + q3 + q4) Rx(pi/2): its first column gives the sum.
        q234 = np.repeat(np.arctan2(T14[:, 1, 0], T14[:, 0, 0]), 2)
        q4 = q234 - q2 - q3
        sols = np.stack([np.repeat(q1w, 2), q2, q3, q4, np.repeat(q5, 2), np.repeat(q6, 2)], axis=1)
        valid = np.repeat(wrist_ok, 2) & np.repeat(ok3, 2)
        sols = np.where(valid[:, None], sols, 0.0)
        sols = np.arctan2(np.sin(sols), np.cos(sols))    # wrap to (-pi, pi]
        # Guard against round-off at the reach boundary: keep only branches that close the loop
        # (pinocchio FK of the flange: ~1 us per branch).
        model, data, fid = self.model, self.data, self.flange_frame
        for i in np.flatnonzero(valid):
            pin.framesForwardKinematics(model, data, sols[i])
            M = data.oMf[fid]
            if (np.max(np.abs(M.translation - T06[:3, 3])) > 1e-6
                    or np.max(np.abs(M.rotation - T06[:3, :3])) > 1e-6):
                valid[i] = False
        return sols, valid
