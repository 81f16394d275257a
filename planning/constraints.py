"""Constraints on a planned configuration (DESIGN §4-§5).

Each constraint is its own function returning ``None`` when satisfied or a
one-line reason. ``batch_codes`` evaluates all of them at once on a ``Batch`` of
stage configurations (numpy, no Python loop over configurations) and returns a
code per configuration (``OK`` or the first failing constraint), which the
planner uses in its search; the per-node functions check the final path exactly.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from planning import fasteval, stability
from planning.frames import GripperGeometry
from planning.stages import Batch, Setup, tcp_positions_axes

OK = 0
CODES = ("ok", "stability", "self-intersection", "penetration", "friction", "finger clearance",
         "workspace", "reachability", "tray footprint", "tool tilt", "bend radius", "anchoring",
         "contact force")
(STABILITY, SELF_INTERSECTION, PENETRATION, FRICTION, FINGERS, WORKSPACE, REACH, FOOTPRINT, TILT, BEND,
 ANCHOR, FORCE) = range(1, 13)

PEN_TOL = 1e-5        # m: table interpolation error is ~2e-6 L~
SEARCH_MARGIN = 1e-5  # m: the batched checks are this much stricter than the per-node ones


@dataclass(frozen=True)
class Tolerances:
    """Margins of the checks (the planner's safety margins, in SI units)."""

    reach_margin: float = 0.02     # m inside the UR5e's position envelope (exact IK decides at the end)
    joint_jump: float = 0.35       # rad: the largest joint change between consecutive nodes
    wrist_margin: float = 0.1      # |sin q5| above this (the search keeps twice that) avoids the wrist singularity
    stage1_approach: float = 0.01  # m: the hanging tip keeps this above the tray unless over the target
    approach_radius: float = 0.005  # m: within this of the target (horizontally) the tip may descend
    back_tilt: float = math.radians(20.0)  # the strip at the gripper may lean this far back past vertical
    max_turn: float = math.radians(170.0)  # largest tangent spread along the free part (no curls)
    # Smallest bend radius along the free arc, in strip thicknesses. The simulated strip
    # (drivers/sim/strip.py, fold_kink) creases food bent tighter than thickness / 2; twice the
    # thickness keeps a factor 4 on that, which covers its discrete curvature and model error.
    bend_radius_factor: float = 1.0
    # Anchoring (stages II/III): the contact holds the strip only while it pushes on the tray; a
    # strip touching with no force swings its tip off the contact when the gripper moves. The
    # straight, unbent strip hanging from the gripper at its clamp angle would put its tip
    # ``offset`` from the planned tip: that is where an unpressed tip goes. Within
    # anchor_free_offset, with the gripper within anchor_free_turn of vertical, that is harmless
    # (the touch, the straight-down press after it). Elsewhere the straight strip must reach
    # anchor_depth + anchor_length_frac L_f into the tray, so that the real one must bend about
    # its contact. (The hanging length's own uncertainty is not in anchor_length_frac: the cell
    # plans with the measured length less recovery.press_margin, so the true strip is pressed by
    # that margin at the touch, cell.runtime.planned_job_for_length.) With anchor_ramp_offset > 0
    # the depth is instead required in proportion to the offset beyond anchor_free_offset (full at
    # + anchor_ramp_offset): the planner's fallback when the grid has no straight-down press for a
    # strip (Planner.plan, meta.touch).
    anchor_depth: float = 0.5e-3   # m
    anchor_length_frac: float = 0.0
    anchor_free_offset: float = 0.6e-3   # m
    anchor_free_turn: float = math.radians(0.6)
    anchor_ramp_offset: float = 0.0      # m
    anchor_fallback_ramp: float = 2.0e-3  # m
    # The contact force stays this far inside the friction cone: the true strip's force differs
    # from the model's (gravity, stiffness error, a discrete contact patch) by a few degrees. (The
    # low arcs ride this edge in stage III, k ~0.82: 10 deg took a straight strip's slide at the
    # II -> III transition from 1.13 / 1.24 to 0.74 / 0.81 mm, rod / MuJoCo, default job, but its
    # salmon_left dry run then FAULTed on perception's false tip slips at the end of stage III.)
    friction_margin: float = math.radians(5.0)
    # ... and this much more at the stage II -> III hand-over (the tip within handover_phi of flat
    # in stage II, the laid part shorter than handover_l L_f in stage III). There the tip force's
    # direction is ill-conditioned: 7-9 deg per mm of gripper-to-tip error at the last stage II
    # nodes, 13-24 deg/mm in early stage III, against 2 deg/mm at mid stage II (finite differences
    # of the closed form, default job). A real strip touches down ~0.35 mm off the planned tip and
    # with a 1 mm bow its tip stands ~1.3 deg steeper, which turns that force 3-15 deg: the low
    # arcs rode the cone there (k 0.82, 21 deg off the normal) and the tip slid 0.8-1.0 mm in the
    # one node where k rose at a flat tip (rod and MuJoCo alike). 15 deg more there: rod held slip
    # 0.16-0.35 mm on the bundled jobs (was 0.32-1.43), MuJoCo default 0.00 (was 0.70).
    handover_friction_margin: float = math.radians(15.0)
    handover_phi: float = math.radians(15.0)
    handover_l: float = 0.2


# ---------------------------------------------------------------- single-node checks

def stability_check(stage: int, k: float, Lt: float, suspended: float) -> str | None:
    """Pinned tip (II) or lift-off inflection (III), clamped gripper: L_s < c_PC(k) L~."""
    if stage == 1:
        return None   # straight strip, clamped gripper, free tip, no gravity: stable
    c = float(stability.c_pc_conservative(k))
    if not math.isfinite(c) or suspended >= c * Lt:
        return (f"stability: suspended length {suspended:.4f} m >= c_PC({k:.3f}) L~ = "
                f"{c:.4f} x {Lt:.4f} m (a conjugate point lies on the arc)")
    return None


def max_curvature(k: float, s0: float, Lt: float, suspended: float) -> float:
    """Largest |kappa| (1/m) of the elastica on the free arc s in [0, suspended] (closed form).

    The arc starts at an inflection (the pinned tip in stage II, the lift-off point in stage
    III), where kappa = 0; |kappa| = 2 k sigma |cn| then grows monotonically for a quarter period
    and reaches its peak 2 k sigma there, so the maximum is |kappa(suspended)| on shorter arcs.
    """
    if k <= 0.0 or suspended <= 0.0:
        return 0.0
    from planning import elastica
    if suspended >= 0.25 * Lt:
        return float(2.0 * k * elastica.sigma(k, Lt))
    return float(abs(elastica.curvature(k, s0, Lt, suspended)))


def min_bend_radius(stage: int, k: float, s0: float, Lt: float, suspended: float, r_min: float) -> str | None:
    """The free arc bends nowhere tighter than ``r_min``: max |kappa| <= 1 / r_min (stage I is straight)."""
    if stage == 1:
        return None
    kap = max_curvature(k, s0, Lt, suspended)
    if kap * r_min > 1.0 + 1e-9:
        return (f"bend radius: the strip bends to a radius of {1e3 / kap:.1f} mm, "
                f"tighter than the minimum {1e3 * r_min:.1f} mm")
    return None


def swing_depth(gripper, suspended: float, height: float) -> float:
    """How far (m) a straight strip of the suspended length, hanging from the gripper at its
    clamp angle, would reach below the tray (negative: it would hang clear of it)."""
    g = np.asarray(gripper, dtype=float)
    return float(height - (g[..., 1] - suspended * np.sin(g[..., 2])))


def contact_force(stage: int, EI: float, k: float, Lt: float, limit: float) -> str | None:
    """The end force lambda_r = EI sigma^2 (the tip or lift-off contact and the fingers take it)
    stays below the food's limit: a short arc of a strongly bent elastica presses with
    hundreds of newtons, which crushes food and lets any instability release a jump."""
    if stage == 1:
        return None
    from planning import elastica
    f = float(elastica.force_magnitude(EI, k, Lt))
    if not f <= limit * (1.0 + 1e-9):
        return f"contact force: the strip would press with {f:.1f} N, more than its limit {limit:.1f} N"
    return None


def straight_offset(gripper, tip_x, suspended):
    """Where (m, along the tray, from the planned tip) the straight strip hanging from the
    gripper at its clamp angle would put its tip."""
    g = np.asarray(gripper, dtype=float)
    return g[..., 0] - np.asarray(suspended) * np.cos(g[..., 2]) - np.asarray(tip_x)


def anchor_need(L_f: float, offset, gripper_phi, tol: Tolerances):
    """How far (m) the unbent strip must reach into the tray when an unpressed tip would go
    ``offset`` from the planned one with the gripper at ``gripper_phi``."""
    off = np.abs(np.asarray(offset, dtype=float)) - tol.anchor_free_offset
    full = tol.anchor_depth + tol.anchor_length_frac * L_f
    if tol.anchor_ramp_offset > 0.0:
        return full * np.clip(off / tol.anchor_ramp_offset, 0.0, 1.0)
    turned = np.abs(np.asarray(gripper_phi, dtype=float) - math.pi / 2) > tol.anchor_free_turn
    return np.where((off > 0.0) | turned, full, 0.0)


def anchoring(stage: int, gripper, suspended: float, height: float, L_f: float, tip_x: float,
              tol: Tolerances = Tolerances()) -> str | None:
    """The contact pushes, or an unpressed strip would hang where the plan puts it anyway."""
    if stage == 1:
        return None
    off = float(straight_offset(gripper, tip_x, suspended))
    d = swing_depth(gripper, suspended, height)
    need = float(anchor_need(L_f, off, float(np.asarray(gripper, dtype=float)[2]), tol))
    if need > 0.0 and d < need - 1e-9:
        return (f"anchoring: the unbent strip would reach only {d * 1e3:.1f} mm into the tray below the "
                f"gripper (needs {need * 1e3:.1f} mm): unpressed, its tip would swing {off * 1e3:+.1f} mm "
                f"off the contact instead of bending about it")
    return None


def _segments_cross(p: np.ndarray) -> tuple[int, int] | None:
    a, b = p[:-1], p[1:]
    i, j = np.triu_indices(len(a), k=2)
    d1, d2, r = b[i] - a[i], b[j] - a[j], a[j] - a[i]
    cr = d1[:, 0] * d2[:, 1] - d1[:, 1] * d2[:, 0]
    ok = np.abs(cr) > 1e-18
    den = np.where(ok, cr, 1.0)
    t = (r[:, 0] * d2[:, 1] - r[:, 1] * d2[:, 0]) / den
    u = (r[:, 0] * d1[:, 1] - r[:, 1] * d1[:, 0]) / den
    hit = ok & (t >= 0) & (t <= 1) & (u >= 0) & (u <= 1)
    if not hit.any():
        return None
    m = int(np.argmax(hit))
    return int(i[m]), int(j[m])


def self_intersection(shape) -> str | None:
    """The sampled free part must not cross itself."""
    sh = np.asarray(shape, dtype=float)
    # Tangents inside an open half-plane make the curve monotone along its bisector: no crossing.
    if float(sh[:, 2].max() - sh[:, 2].min()) < math.pi - 1e-9:
        return None
    p = sh[:, :2]
    hit = _segments_cross(p)
    if hit is None:
        return None
    n = len(p) - 1
    return f"self-intersection: the arc crosses itself between samples {hit[0]}/{n} and {hit[1]}/{n}"


def curl(shape, max_turn: float) -> str | None:
    """The tangent's spread along the free part stays below ``max_turn`` (< pi): the strip is
    monotone along some direction, so it can neither loop nor cross itself."""
    phi = np.asarray(shape, dtype=float)[:, 2]
    spread = float(phi.max() - phi.min())
    if spread > max_turn + 1e-9:
        return (f"self-intersection: the strip curls (its tangent turns {math.degrees(spread):.0f} deg, "
                f"more than {math.degrees(max_turn):.0f} deg)")
    return None


def penetration(shape, height: float, tol: float = PEN_TOL) -> str | None:
    """No point of the strip below the tray surface."""
    y = np.asarray(shape, dtype=float)[:, 1]
    i = int(np.argmin(y))
    if y[i] < height - tol:
        return (f"penetration: sample {i}/{len(y) - 1} is {height - y[i]:.4f} m below the tray "
                f"at x = {shape[i][0]:.4f} m")
    return None


def approach(shape, height: float, dist_to_target: float, margin: float, radius: float = 0.0) -> str | None:
    """Stage I: the hanging tip stays ``margin`` above the tray except right over the target
    (a funnel: within ``radius`` horizontally it may touch down; beyond, the height grows with
    the distance up to ``margin``), so the tip never scrapes the tray on its way in."""
    need = height + min(margin, max(dist_to_target - radius, 0.0))
    tip = float(np.asarray(shape)[0, 1])
    if tip < need - 1e-9:
        return f"penetration: the hanging tip is {need - tip:.4f} m too low {dist_to_target:.3f} m from the target"
    return None


def friction_margin_at(stage, a, L_f: float, tol: Tolerances):
    """The friction margin (rad) of stage II/III configurations: ``a`` is the tip angle phi(0)
    (stage II) or the laid length l (stage III); Tolerances.friction_margin, plus
    handover_friction_margin at the stage II -> III hand-over (the tip within handover_phi of
    flat, or less than handover_l L_f laid). Elementwise over arrays."""
    a = np.asarray(a, dtype=float)
    if stage == 2:
        near = np.minimum(np.abs(np.remainder(a, np.pi)), np.pi - np.abs(np.remainder(a, np.pi))) \
            <= tol.handover_phi + 1e-12
    elif stage == 3:
        near = a < tol.handover_l * L_f - 1e-12
    else:
        near = np.zeros(a.shape, dtype=bool)
    return tol.friction_margin + np.where(near, tol.handover_friction_margin, 0.0)


def friction(stage: int, psi: float, mu: float, normal_angle: float = math.pi / 2,
             margin: float = 0.0) -> str | None:
    """Non-slip: the tip (II) or lift-off (III) force +lambda_r (cos psi, sin psi) inside the cone.

    |psi - alpha(n)| <= atan mu - margin with mu = min(mu1, mu2), and it must push (unilateral).
    """
    if stage == 1:
        return None
    d = math.remainder(psi - normal_angle, 2 * math.pi)
    if math.cos(d) <= 0:
        return f"friction: the contact force would pull the strip off the tray (psi = {math.degrees(psi):.1f} deg)"
    if abs(d) > math.atan(mu) - margin + 1e-12:
        return (f"friction: the contact force is {math.degrees(abs(d)):.1f} deg off the normal, "
                f"outside the cone atan({mu:g}) = {math.degrees(math.atan(mu)):.1f} deg less the "
                f"{math.degrees(margin):.0f} deg margin")
    return None


def finger_outline(gripper, geom: GripperGeometry, thickness: float) -> np.ndarray:
    """Plane polygons (3, 4, 2): the two finger pads and the gripper body, from the exit point."""
    g = np.asarray(gripper, dtype=float)
    return _outline(g[None, :], geom, thickness)[0]


def _outline(g: np.ndarray, geom: GripperGeometry, thickness: float) -> np.ndarray:
    """Corners (N, 3, 4, 2) of the finger pads and body for gripper poses (N, 3)."""
    t = np.stack([np.cos(g[:, 2]), np.sin(g[:, 2])], axis=-1)
    n = np.stack([-t[:, 1], t[:, 0]], axis=-1)
    b0, b1 = 0.5 * thickness, 0.5 * thickness + geom.finger_width
    fl, bl, br = geom.finger_length, geom.body_length, geom.body_radius
    ab = np.array([
        [[0, b0], [fl, b0], [fl, b1], [0, b1]],
        [[0, -b0], [fl, -b0], [fl, -b1], [0, -b1]],
        [[fl, -br], [fl + bl, -br], [fl + bl, br], [fl, br]],
    ], dtype=float)
    return (g[:, None, None, :2] + ab[None, :, :, 0:1] * t[:, None, None, :]
            + ab[None, :, :, 1:2] * n[:, None, None, :])


def open_pad_penetration(points, gripper, geom: GripperGeometry, width: float, thickness: float) -> float:
    """How deep (m) the strip's points (N, 2) reach into the finger pads opened to ``width`` at the
    gripper pose (x, y, phi): the largest overlap across the jaw axis of a point (inflated by half
    the strip's thickness) inside a pad's extent along the fingers; 0 where all are clear. The
    released strip sweeps through the open fingers as it lays down (drivers/sim/strip.py
    ``release(fingers=...)``): the pads are not an obstacle of the rod, so this says where they
    would have been one."""
    g = np.asarray(gripper, dtype=float)
    t = np.array([math.cos(g[2]), math.sin(g[2])])
    n = np.array([-t[1], t[0]])
    d = np.asarray(points, dtype=float)[:, :2] - g[:2]
    a, b = d @ t, np.abs(d @ n)
    r, w = 0.5 * thickness, 0.5 * width
    inside = (a > -r) & (a < geom.finger_length + r) & (b > w - r) & (b < w + geom.finger_width + r)
    return float(np.max(np.where(inside, b - (w - r), 0.0), initial=0.0))


def _strip_in_gripper(shape: np.ndarray, geom: GripperGeometry, thickness: float) -> np.ndarray:
    """(N,) True where a strip sample (all but the exit point) is inside a finger pad or the body."""
    g = shape[:, -1, :]
    t = np.stack([np.cos(g[:, 2]), np.sin(g[:, 2])], axis=-1)
    d = shape[:, :-1, :2] - g[:, None, :2]
    a = d[..., 0] * t[:, None, 0] + d[..., 1] * t[:, None, 1]
    b = -d[..., 0] * t[:, None, 1] + d[..., 1] * t[:, None, 0]
    r = 0.5 * thickness
    fl, fw, bl, br = geom.finger_length, geom.finger_width, geom.body_length, geom.body_radius
    ab = np.abs(b)
    # Pads (inflated by the strip's half thickness), the gap between them (a fold back into the
    # grasp) and the body. The strip leaves the fingertips along -t, so its own exit stays clear.
    pad = (a > -r) & (a < fl + r) & (ab > 0.5 * thickness) & (ab < 0.5 * thickness + fw + r)
    gap = (a > 0) & (a < fl + r) & (ab <= 0.5 * thickness)
    body = (a > fl - r) & (a < fl + bl + r) & (ab < br + r)
    return (pad | gap | body).any(axis=1)


def finger_clearance(gripper, shape, geom: GripperGeometry, thickness: float, height: float,
                     clearance: float) -> str | None:
    """Fingers and gripper body at least ``clearance`` above the tray and clear of the free strip."""
    poly = finger_outline(gripper, geom, thickness)
    low = float(poly[..., 1].min()) - height
    if low < clearance - 1e-9:
        return f"finger clearance: the gripper is {low:.4f} m above the tray, needs {clearance:.4f} m"
    if _strip_in_gripper(np.asarray(shape, dtype=float)[None], geom, thickness)[0]:
        return "finger clearance: the free strip runs into the fingers or the gripper body"
    return None


def finger_height(gripper, geom: GripperGeometry, thickness: float, height: float) -> np.ndarray:
    """Lowest point of the fingers/body above the tray for gripper poses (..., 3)."""
    g = np.atleast_2d(np.asarray(gripper, dtype=float))
    return _outline(g, geom, thickness)[..., 1].min(axis=(1, 2)) - height


def gripper_tilt(gripper_phi: float, direction: str, back_tilt: float) -> str | None:
    """The strip leaves the fingers upward, leaning at most ``back_tilt`` back past vertical.

    Leaning further back means the strip curls over itself towards the gripper and the wrist
    turns over the laid strip: shapes the constraints above allow but no one would execute.
    """
    lean = (gripper_phi - math.pi / 2) * (1.0 if direction == "right" else -1.0)
    if lean > back_tilt + 1e-9 or math.sin(gripper_phi) <= 0.0:
        return (f"tool tilt: the strip leaves the fingers at {math.degrees(gripper_phi):.0f} deg, "
                f"outside the allowed tool tilt")
    return None


def workspace(tcp_xyz, box) -> str | None:
    """TCP inside the safety workspace box [xmin, ymin, zmin, xmax, ymax, zmax] (base frame)."""
    p = np.asarray(tcp_xyz, dtype=float)[:3]
    lo, hi = np.asarray(box[:3]), np.asarray(box[3:])
    if np.any(p < lo) or np.any(p > hi):
        return f"workspace: TCP ({p[0]:.3f}, {p[1]:.3f}, {p[2]:.3f}) m is outside the box {list(box)}"
    return None


def tray_footprint(points_tray_xy, tray_size) -> str | None:
    """Points that must lie on the tray (the tip, the flat segment) inside its footprint."""
    p = np.atleast_2d(np.asarray(points_tray_xy, dtype=float))
    hx, hy = 0.5 * tray_size[0], 0.5 * tray_size[1]
    bad = (np.abs(p[:, 0]) > hx + 1e-9) | (np.abs(p[:, 1]) > hy + 1e-9)
    if bad.any():
        q = p[int(np.argmax(bad))]
        return f"tray footprint: the strip would lie at ({q[0]:.3f}, {q[1]:.3f}) m, off the {tray_size} m tray"
    return None


def reach_envelope(p_tcp: np.ndarray, z_tcp: np.ndarray, tcp_offset: float, margin: float,
                   wrist_margin: float = 0.0, q1_ref: float | None = None) -> np.ndarray:
    """(N,) True where the UR5e can plausibly reach this TCP position/approach axis.

    A necessary condition (the exact IK on the final path decides): the wrist
    centre within the reach sqrt((a2 + a3 + d5)^2 + d4^2) of the shoulder, outside the d4
    cylinder about the base axis, and (given the shoulder branch nearest ``q1_ref``)
    |sin q5| above ``wrist_margin`` -- q5 follows from q1 and the flange position
    alone (Hawkins' closed form), so the wrist singularity is cheap to avoid.
    """
    from planning.ur5e import A, D
    p06 = p_tcp - tcp_offset * z_tcp
    p05 = p06 - D[5] * z_tcp
    rel = p05 - np.array([0.0, 0.0, D[0]])
    reach = math.hypot(abs(A[1]) + abs(A[2]) + D[4], D[3]) - margin   # p05 = p04 + d5 z4
    radial = np.hypot(p05[:, 0], p05[:, 1])
    ok = (np.linalg.norm(rel, axis=1) <= reach) & (radial >= D[3] + margin)
    if wrist_margin > 0.0 and q1_ref is not None:
        psi = np.arctan2(p05[:, 1], p05[:, 0])
        phi = np.arccos(np.clip(D[3] / np.maximum(radial, 1e-9), -1.0, 1.0))
        q1a, q1b = psi + phi + np.pi / 2, psi - phi + np.pi / 2
        da = np.abs(np.remainder(q1a - q1_ref + np.pi, 2 * np.pi) - np.pi)
        db = np.abs(np.remainder(q1b - q1_ref + np.pi, 2 * np.pi) - np.pi)
        q1 = np.where(da <= db, q1a, q1b)
        c5 = (p06[:, 0] * np.sin(q1) - p06[:, 1] * np.cos(q1) - D[3]) / D[5]
        ok &= np.sqrt(np.maximum(1.0 - np.minimum(c5 * c5, 1.0), 0.0)) >= wrist_margin
        ok &= np.abs(c5) <= 1.0
    return ok


def reachability(kin, T, q_seed, q_prev=None, tol: Tolerances = Tolerances()):
    """IK warm-started from the seed: (q, None) or (None, reason).

    Checks joint limits, the wrist singularity margin and the joint jump from the previous node.
    """
    q = kin.ik(T, q_seed)
    if q is None:
        return None, "reachability: no IK solution for the TCP pose near the previous joints"
    q = np.asarray(q, dtype=float)
    if not (np.all(q >= kin.q_min) and np.all(q <= kin.q_max)):
        return None, "reachability: the IK solution is outside the joint limits"
    if abs(math.sin(q[4])) < tol.wrist_margin:
        return None, f"reachability: wrist singularity (q5 = {math.degrees(q[4]):.1f} deg)"
    if q_prev is not None:
        jump = float(np.max(np.abs(q - np.asarray(q_prev))))
        if jump > tol.joint_jump:
            j = int(np.argmax(np.abs(q - np.asarray(q_prev))))
            return None, f"reachability: joint {j + 1} jumps {math.degrees(jump):.1f} deg between nodes"
    return q, None


# ---------------------------------------------------------------- batched codes for the search

def batch_codes(setup: Setup, batch: Batch, tol: Tolerances = Tolerances(),
                tcp_offset: float = 0.174, target_tray_xy=None, q1_ref: float | None = -1.7832,
                with_fingers: bool = False, masks: dict | None = None):
    """Code per configuration: OK or the first failing constraint (cheapest checks first).

    With ``with_fingers`` also the fingers' lowest height above the tray (the planner's goal
    test and heuristic use it). ``masks``: a dict that receives, per constraint name (CODES),
    where that constraint alone fails (every check runs on every configuration, so a
    configuration blocked by several constraints shows in each: planning/release_reach.py asks
    which constraints bind).
    """
    n = len(batch)
    code = np.zeros(n, dtype=np.int8)
    job, geom = setup.job, setup.geometry

    def mark(bad, c):
        nonlocal code
        code = np.where((code == OK) & bad, c, code).astype(np.int8)
        if masks is not None:
            masks[CODES[c]] = masks.get(CODES[c], np.zeros(n, dtype=bool)) | np.broadcast_to(bad, (n,))

    if batch.stage != 1:
        d = np.remainder(batch.psi - job.surface.normal_angle + np.pi, 2 * np.pi) - np.pi
        marg = friction_margin_at(batch.stage, batch.phi0 if batch.stage == 2 else batch.l, setup.L_f, tol)
        mark((np.abs(d) > math.atan(job.surface.mu) - marg + 1e-12) | (np.cos(d) <= 0), FRICTION)
        tab = fasteval.table(setup.direction)
        rows = tab.row(batch.k)
        off = np.abs(batch.k - tab.ks[rows]) > 1e-9   # off the grid: conservative c_PC
        cpc = np.where(off, stability.c_pc_conservative(batch.k), tab.c_pc[rows])
        mark(~(batch.suspended < cpc * batch.Lt), STABILITY)
        si = tab.si_ratio[np.minimum(rows + off.astype(int), len(tab.ks) - 1)]
        mark(~(batch.suspended < si * batch.Lt), SELF_INTERSECTION)
        ph = batch.shape[:, :, 2]
        mark(ph.max(axis=1) - ph.min(axis=1) > tol.max_turn + 1e-9, SELF_INTERSECTION)
        r_min = tol.bend_radius_factor * job.dlo.thickness
        kap = tab.max_curvature(batch.k, batch.suspended / batch.Lt) / batch.Lt
        mark(kap * r_min * (1.0 + 1e-4) > 1.0, BEND)   # a hair stricter than the per-node check
        mark(batch.shape[:, :, 1].min(axis=1) < setup.h - 0.5 * PEN_TOL, PENETRATION)
        g = batch.gripper
        depth = setup.h - (g[:, 1] - batch.suspended * np.sin(g[:, 2]))
        need = anchor_need(setup.L_f, straight_offset(g, batch.shape[:, 0, 0], batch.suspended), g[:, 2], tol)
        mark((need > 0.0) & (depth < need + SEARCH_MARGIN), ANCHOR)
        from planning import elastica
        lam = elastica.force_magnitude(job.dlo.EI, batch.k, batch.Lt)
        mark(~(lam <= job.dlo.contact_force_limit * (1.0 - 1e-6)), FORCE)
    else:
        tip_y = batch.shape[:, 0, 1]
        if target_tray_xy is None:
            target_tray_xy = setup.touch_gripper_tray()[:2]
        dist = np.hypot(batch.grip_tray[:, 0] - target_tray_xy[0], batch.grip_tray[:, 1] - target_tray_xy[1])
        need = np.minimum(tol.stage1_approach, np.maximum(dist - tol.approach_radius, 0.0))
        mark(tip_y < setup.h + need - 1e-9, PENETRATION)
    low = _outline(batch.gripper, geom.gripper, job.dlo.thickness)[..., 1].min(axis=(1, 2)) - setup.h
    mark(low < job.clearance + SEARCH_MARGIN, FINGERS)
    if batch.stage != 1:
        mark(_strip_in_gripper(batch.shape, geom.gripper, job.dlo.thickness), FINGERS)
    gphi = batch.gripper[:, 2]
    lean = (gphi - math.pi / 2) * setup.sign
    mark((lean > tol.back_tilt + 1e-9) | (np.sin(gphi) <= 0.0), TILT)
    p, z = tcp_positions_axes(setup, batch)
    box = np.asarray(geom.workspace, dtype=float)
    mark(np.any(p < box[:3], axis=1) | np.any(p > box[3:], axis=1), WORKSPACE)
    mark(~reach_envelope(p, z, tcp_offset, tol.reach_margin, 2.0 * tol.wrist_margin, q1_ref), REACH)
    return (code, low) if with_fingers else code
