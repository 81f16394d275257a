"""Pure motion math for the controller-side trajectories the simulator generates.

movel interpolates the TCP pose (position linearly, rotation along the geodesic)
with a trapezoidal speed profile; speedj/speedl ramp a velocity; stopl turns a
tool deceleration into the joint deceleration the arm model understands. No
state, no I/O: every function is testable on its own.
"""
from __future__ import annotations

import numpy as np
import pinocchio as pin


def trapezoid_duration(d: float, v: float, a: float) -> float:
    """Time to cover distance ``d`` >= 0 from rest to rest with speed <= v and acceleration <= a."""
    d, v, a = abs(float(d)), float(v), float(a)
    if d <= 0.0:
        return 0.0
    if not (v > 0 and a > 0):
        raise ValueError(f"trapezoid: speed and acceleration must be > 0, got v={v}, a={a}")
    if d <= v * v / a:                       # never reaches v: triangle profile
        return 2.0 * np.sqrt(d / a)
    return d / v + v / a


def trapezoid_position(t: float, d: float, v: float, a: float) -> float:
    """Distance covered at time ``t`` along the profile of ``trapezoid_duration``."""
    d, v, a = abs(float(d)), float(v), float(a)
    if d <= 0.0:
        return 0.0
    T = trapezoid_duration(d, v, a)
    t = min(max(float(t), 0.0), T)
    v_peak = min(v, np.sqrt(d * a))          # peak speed actually reached
    t_acc = v_peak / a
    if t <= t_acc:
        return 0.5 * a * t * t
    if t <= T - t_acc:
        return 0.5 * a * t_acc * t_acc + v_peak * (t - t_acc)
    tr = T - t
    return d - 0.5 * a * tr * tr


def pose_to_se3(pose) -> pin.SE3:
    p = np.asarray(pose, dtype=float)
    return pin.SE3(pin.exp3(p[3:]), p[:3].copy())


def rotvec(R) -> np.ndarray:
    return np.asarray(pin.log3(np.asarray(R, dtype=float)))


def se3_to_pose(M: pin.SE3) -> np.ndarray:
    return np.concatenate([M.translation, pin.log3(M.rotation)])


def pose_distance(p0, p1) -> tuple[float, float]:
    """(translation m, rotation rad) between two UR poses."""
    a, b = pose_to_se3(p0), pose_to_se3(p1)
    return (float(np.linalg.norm(b.translation - a.translation)),
            float(np.linalg.norm(pin.log3(a.rotation.T @ b.rotation))))


def interpolate_pose(p0, p1, s: float) -> np.ndarray:
    """The pose a fraction ``s`` in [0, 1] of the way: straight line, geodesic rotation."""
    a, b = pose_to_se3(p0), pose_to_se3(p1)
    s = float(np.clip(s, 0.0, 1.0))
    R = a.rotation @ pin.exp3(s * pin.log3(a.rotation.T @ b.rotation))
    t = (1.0 - s) * a.translation + s * b.translation
    return np.concatenate([t, pin.log3(R)])


def pose_trans(p_from, p_from_to) -> np.ndarray:
    """URScript ``pose_trans``: p_from composed with p_from_to."""
    return se3_to_pose(pose_to_se3(p_from) * pose_to_se3(p_from_to))


def movel_duration(p0, p1, v: float, a: float) -> float:
    """A movel's duration: translation at (v, a) in m; a pure rotation uses the same numbers in rad."""
    dist, ang = pose_distance(p0, p1)
    return max(trapezoid_duration(dist, v, a), trapezoid_duration(ang, v, a))


def ramp_toward(current, target, a: float, dt: float) -> np.ndarray:
    """Move a velocity vector toward ``target`` by at most ``a*dt`` along the difference (all axes in step)."""
    current = np.asarray(current, dtype=float)
    diff = np.asarray(target, dtype=float) - current
    big = float(np.max(np.abs(diff))) if diff.size else 0.0
    step = float(a) * float(dt)
    if big <= step or big == 0.0:
        return current + diff
    return current + diff * (step / big)


def joint_decel_for_tool_decel(dq, tcp_speed_lin: float, a_tool: float, floor: float = 0.1) -> float:
    """Joint deceleration (rad/s^2) that stops the joints in the time a tool deceleration would.

    stopl(a) brings the TCP speed |v| to zero in |v|/a seconds; the arm model decelerates
    joints at a common rate, so that rate is max|dq| / (|v|/a).
    """
    vmax = float(np.max(np.abs(dq)))
    if vmax == 0.0:
        return max(float(a_tool), floor)
    if tcp_speed_lin <= 1e-9:
        return max(vmax * 50.0, floor)           # wrist-only motion: stop within ~20 ms
    t_stop = float(tcp_speed_lin) / max(float(a_tool), 1e-9)
    return max(vmax / t_stop, floor)


def dls_joint_velocity(J: np.ndarray, twist, damping: float = 1e-3) -> np.ndarray:
    """Joint velocity for a TCP twist [v, w] (damped least squares, safe near singularities)."""
    J = np.asarray(J, dtype=float)
    return J.T @ np.linalg.solve(J @ J.T + damping * damping * np.eye(J.shape[0]), np.asarray(twist, float))
