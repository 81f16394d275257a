"""Each constraint alone (fault injection: a configuration built to violate it), and the batch codes."""
import dataclasses
import math

import numpy as np
import pytest
from hypothesis import example, given, settings
from hypothesis import strategies as st

from planning import constraints as C
from planning import stages as S
from planning.frames import CellGeometry, GripperGeometry
from planning.job import load_job
from planning.ur5e import UR5e


@pytest.fixture(scope="module")
def setup():
    return S.Setup(load_job("config/jobs/default.yaml"), CellGeometry())


def test_stability_check_threshold():
    assert C.stability_check(2, 0.5, 1.0, 0.95) is None
    r = C.stability_check(2, 0.5, 1.0, 0.96)
    assert r and r.startswith("stability")
    assert C.stability_check(1, 0.0, 0.0, 10.0) is None


def test_self_intersection_detects_a_loop_and_passes_an_arc():
    t = np.linspace(0, 1.9 * math.pi, 101)
    # a prolate trochoid: crosses itself at t = pi -+ 2.63 (sin d = 0.3 d)
    x, y = np.sin(t) + 0.3 * t, 1 - np.cos(t)
    loop = np.stack([x, y, np.unwrap(np.arctan2(np.gradient(y), np.gradient(x)))], axis=1)
    assert C.self_intersection(loop) is not None
    assert C.self_intersection(loop[:80]) is None            # stopped before the crossing
    arc = np.stack([np.cos(t / 3), np.sin(t / 3), t / 3 + math.pi / 2], axis=1)
    assert C.self_intersection(arc) is None
    # the figure-eight elastica crosses itself within half a period
    from planning import elastica as E
    sh = E.shape(0.95, 0.25, 1.0, np.linspace(0, 0.8, 101)).xyphi()
    r = C.self_intersection(sh)
    assert r and "crosses" in r
    assert C.curl(sh, math.radians(170)) is not None


def test_penetration_anywhere_along_the_arc():
    sh = np.zeros((101, 3))
    sh[:, 0] = np.linspace(0, 0.1, 101)
    sh[:, 1] = 0.01
    assert C.penetration(sh, 0.0) is None
    sh[60, 1] = -0.002
    r = C.penetration(sh, 0.0)
    assert r and "sample 60/100" in r


def test_friction_cone_and_unilateral():
    mu = 0.5
    g = math.atan(mu)
    assert C.friction(2, math.pi / 2 + 0.99 * g, mu) is None
    assert C.friction(2, math.pi / 2 + 1.01 * g, mu).startswith("friction")
    assert C.friction(3, math.pi / 2 - 1.01 * g, mu).startswith("friction")
    assert "pull" in C.friction(2, -math.pi / 2, 5.0)      # inside a wide cone but pulling
    assert C.friction(1, 0.0, mu) is None


def test_stage3_friction_window_from_design():
    """mu = 0.5: k in [0.526, 0.851] (DESIGN §4)."""
    g = math.atan(0.5)
    lo, hi = math.sin(math.pi / 4 - g / 2), math.sin(math.pi / 4 + g / 2)
    assert abs(lo - 0.526) < 1e-3 and abs(hi - 0.851) < 1e-3
    for k, ok in ((lo - 0.01, False), (lo + 0.01, True), (hi - 0.01, True), (hi + 0.01, False)):
        assert (C.friction(3, 2 * math.asin(k), 0.5) is None) == ok


def test_finger_clearance_tray_and_strip():
    geom = GripperGeometry()
    th = 0.01
    shape = np.zeros((101, 3))
    shape[:, 1] = np.linspace(0.0, 0.2, 101)
    shape[:, 2] = math.pi / 2
    grip = shape[-1]
    assert C.finger_clearance(grip, shape, geom, th, 0.0, 0.01) is None
    low = grip.copy()
    low[1] = 0.005
    shape_low = shape.copy()
    shape_low[:, 1] -= 0.195
    assert "above the tray" in C.finger_clearance(low, shape_low, geom, th, 0.0, 0.01)
    # a strip that runs back into the lower finger pad
    bad = shape.copy()
    bad[40, :2] = grip[:2] + np.array([0.5 * th + 0.5 * geom.finger_width, 0.02])
    assert "runs into" in C.finger_clearance(grip, bad, geom, th, 0.0, 0.01)


def test_gripper_tilt_and_workspace():
    assert C.gripper_tilt(math.pi / 2, "right", math.radians(20)) is None
    assert C.gripper_tilt(math.pi / 2 + math.radians(25), "right", math.radians(20)) is not None
    assert C.gripper_tilt(math.pi / 2 + math.radians(25), "left", math.radians(20)) is None
    box = (-0.5, -0.5, 0.0, 0.5, 0.5, 0.5)
    assert C.workspace([0.1, 0.1, 0.1], box) is None
    assert C.workspace([0.1, 0.1, -0.01], box).startswith("workspace")


def test_tray_footprint():
    assert C.tray_footprint([[0.0, 0.0], [0.19, 0.1]], (0.4, 0.3)) is None
    assert C.tray_footprint([[0.0, 0.0], [0.21, 0.1]], (0.4, 0.3)).startswith("tray footprint")


def test_reachability_limits_jump_and_far_pose():
    kin = UR5e()
    T = kin.fk(kin.HOME_Q)
    q, r = C.reachability(kin, T, kin.HOME_Q, kin.HOME_Q)
    assert r is None and np.allclose(kin.fk(q), T, atol=1e-5)
    far = T.copy()
    far[:3, 3] = (2.0, 0.0, 0.3)
    assert C.reachability(kin, far, kin.HOME_Q)[1].startswith("reachability")
    q_prev = kin.HOME_Q + np.array([0, 0, 0, 0, 0, 1.0])
    assert "jumps" in C.reachability(kin, T, kin.HOME_Q, q_prev)[1]


def test_reach_envelope_agrees_with_fk():
    kin = UR5e()
    rng = np.random.default_rng(1)
    for _ in range(200):
        q = kin.HOME_Q + rng.normal(0, 0.8, 6)
        T = kin.fk(q)
        ok = C.reach_envelope(T[:3, 3][None], T[:3, 2][None], 0.174, 0.0, 0.3, q1_ref=q[0])[0]
        assert ok == (abs(math.sin(q[4])) >= 0.3)
    T = kin.fk(kin.HOME_Q)
    T[:3, 3] = (1.5, 0.0, 0.2)
    assert not C.reach_envelope(T[:3, 3][None], T[:3, 2][None], 0.174, 0.0)[0]


def test_batch_codes_agree_with_single_checks(setup):
    rng = np.random.default_rng(3)
    n = 300
    phi = rng.uniform(0, math.pi / 2, n)
    k = rng.integers(2, 190, n) * 0.005
    Lt = rng.uniform(0.1, 0.6, n)
    b = S.stage2(setup, phi, k, Lt, fast=False)
    codes = C.batch_codes(setup, b)
    nodes = S.nodes_from_batch(setup, b)
    job = setup.job
    tol = C.Tolerances()
    seen = set()
    for i, nd in enumerate(nodes):
        r = (C.friction(2, nd.psi, job.surface.mu, margin=float(C.friction_margin_at(2, nd.base[2], setup.L_f, tol)))
             or C.stability_check(2, nd.k, nd.Ltilde, setup.L_f)
             or C.contact_force(2, job.dlo.EI, nd.k, nd.Ltilde, job.dlo.contact_force_limit)
             or C.anchoring(2, nd.gripper, setup.L_f, setup.h, setup.L_f, float(nd.shape[0][0]), tol)
             or C.self_intersection(nd.shape) or C.curl(nd.shape, tol.max_turn)
             or C.penetration(nd.shape, setup.h)
             or C.finger_clearance(nd.gripper, nd.shape, setup.geometry.gripper, job.dlo.thickness, setup.h,
                                   job.clearance)
             or C.gripper_tilt(nd.gripper[2], "right", tol.back_tilt)
             or C.min_bend_radius(2, nd.k, nd.s0, nd.Ltilde, setup.L_f, tol.bend_radius_factor * job.dlo.thickness))
        seen.add(C.CODES[codes[i]])
        if codes[i] in (C.OK,):
            assert r is None, r
        if r is None and codes[i] not in (C.OK, C.WORKSPACE, C.REACH):
            # the batch may only be stricter by its tiny search margin / its conservative table bound
            assert codes[i] in (C.FINGERS, C.BEND, C.ANCHOR, C.FORCE)
    assert {"ok", "friction", "stability"} <= seen


def test_batch_masks_say_each_failing_constraint(setup):
    """batch_codes(masks=): each constraint's own failures, which the code (the first failing
    check) hides behind an earlier one: no mask on an OK node, the code's own mask on every other,
    and a node can fail several at once (what planning/release_reach.py's binding test reads)."""
    rng = np.random.default_rng(5)
    n = 400
    l = rng.uniform(0.7, 0.95, n) * setup.L_f
    k = rng.integers(60, 190, n) * 0.005
    Lt = rng.uniform(0.05, 0.6, n)
    b = S.stage3(setup, l, k, Lt)
    masks = {}
    codes = C.batch_codes(setup, b, masks=masks)
    assert np.array_equal(codes, C.batch_codes(setup, b))        # asking for masks changes nothing
    assert set(masks) <= set(C.CODES[1:]) and all(m.shape == (n,) and m.dtype == bool for m in masks.values())
    any_bad = np.zeros(n, dtype=bool)
    for m in masks.values():
        any_bad |= m
    assert np.array_equal(any_bad, codes != C.OK)
    for i in np.flatnonzero(codes != C.OK):
        assert masks[C.CODES[codes[i]]][i]
    assert (sum(m.astype(int) for m in masks.values()) >= 2).any()


def test_anchoring_needs_the_strip_pressed_onto_the_tray(setup):
    """The straight strip touching the tray is the swing limit: turned at the same height it hangs
    clear and its tip would swing off the contact; pressed lower it would reach into the tray."""
    L_f, h, tol = setup.L_f, setup.h, C.Tolerances()
    touch = (0.0, h + L_f, math.pi / 2)
    assert C.swing_depth(touch, L_f, h) == pytest.approx(0.0, abs=1e-12)
    assert C.anchoring(2, touch, L_f, h, L_f, 0.0, tol) is None              # the touch itself
    press = (0.0, h + L_f - 0.0003, math.pi / 2)                             # straight down: no swing
    assert C.anchoring(2, press, L_f, h, L_f, 0.0, tol) is None
    turned = (0.0, h + L_f, math.pi / 2 + 0.2)
    assert C.swing_depth(turned, L_f, h) < 0
    assert "anchoring" in C.anchoring(2, turned, L_f, h, L_f, 0.0, tol)
    aside = (0.002, h + L_f, math.pi / 2)                                    # the tip would follow 2 mm
    assert "anchoring" in C.anchoring(2, aside, L_f, h, L_f, 0.0, tol)
    need = tol.anchor_depth + tol.anchor_length_frac * L_f   # a strip shorter by the LOAD tolerance
    deep = (0.0, h + L_f - need - 0.001, math.pi / 2 + 0.02)
    assert C.anchoring(2, deep, L_f, h, L_f, 0.0, tol) is None
    shallow = (0.0, h + L_f - 0.5 * need, math.pi / 2 + math.radians(3.0))
    assert "anchoring" in C.anchoring(2, shallow, L_f, h, L_f, 0.0, tol)
    # the planner's fallback: the depth needed grows with the offset an unpressed tip would take
    ramp = dataclasses.replace(tol, anchor_ramp_offset=0.002)
    offs = np.array([0.0, tol.anchor_free_offset, tol.anchor_free_offset + 0.001, 0.01])
    got = C.anchor_need(L_f, offs, np.full(4, math.pi / 2), ramp)
    assert got[0] == got[1] == 0.0 and 0.0 < got[2] < got[3] == pytest.approx(need)


def test_contact_force_limit_scales_with_the_period(setup):
    from planning import elastica
    dlo = setup.job.dlo
    lim = dlo.contact_force_limit
    assert lim == pytest.approx(dlo.max_contact_force if dlo.max_contact_force is not None
                                else dlo.crush_force)
    # lambda_r = EI (4 K(k) / L~)^2: halving the period quadruples the force
    f1 = float(elastica.force_magnitude(dlo.EI, 0.6, 0.2))
    assert float(elastica.force_magnitude(dlo.EI, 0.6, 0.1)) == pytest.approx(4 * f1)
    Lt_min = 4 * float(__import__("scipy.special", fromlist=["ellipk"]).ellipk(0.36)) * math.sqrt(dlo.EI / lim)
    assert C.contact_force(3, dlo.EI, 0.6, Lt_min * 1.01, lim) is None
    assert "contact force" in C.contact_force(3, dlo.EI, 0.6, Lt_min * 0.99, lim)


def test_friction_margin_shrinks_the_cone():
    mu = 0.6
    edge = math.pi / 2 + math.atan(mu) - math.radians(3.0)
    assert C.friction(2, edge, mu) is None
    assert "margin" in C.friction(2, edge, mu, margin=math.radians(5.0))


@pytest.mark.parametrize("k", [0.5, 0.85, 0.92, 0.96])
def test_self_crossing_table_is_conservative(k):
    """The planner's per-k first-crossing ratio: arcs up to it never cross (fine polyline), a bit
    beyond it they do (k above the figure-eight modulus); below sin(pi/4) nothing crosses."""
    from planning import elastica as E
    from planning import fasteval
    tab = fasteval.table("right")
    r = tab.si_ratio[tab.row(k)]
    if k < 0.9089:
        assert not np.isfinite(r)
        return
    fine = E.shape(k, 0.25, 1.0, np.linspace(0, r, 1001)).xyphi()
    assert C.self_intersection(fine) is None
    over = E.shape(k, 0.25, 1.0, np.linspace(0, r + 0.02, 1001)).xyphi()
    assert C.self_intersection(over) is not None


@settings(max_examples=60, deadline=None)
@given(k=st.floats(0.02, 0.97), Lt=st.floats(0.05, 2.0), frac=st.floats(0.0, 0.95),
       left=st.booleans())
def test_max_curvature_against_dense_samples_and_the_shape(k, Lt, frac, left):
    """Closed-form max |kappa| on the free arc = the max over dense samples of the curvature, and
    = the max turning rate of the tangent of the sampled shape (an independent oracle)."""
    from planning import elastica as E
    s0 = (0.75 if left else 0.25) * Lt
    susp = frac * Lt
    got = C.max_curvature(k, s0, Lt, susp)
    s = np.linspace(0.0, susp, 4001)
    dense = float(np.max(np.abs(E.curvature(k, s0, Lt, s)))) if susp > 0 else 0.0
    assert got >= dense - 1e-9 and got <= dense * (1 + 1e-4) + 1e-9
    if susp > 0.05 * Lt:
        sh = E.shape(k, s0, Lt, s)
        turn = np.abs(np.diff(sh.phi) / np.diff(s))
        assert abs(float(turn.max()) - got) <= 2e-3 * got + 1e-9


@settings(max_examples=60, deadline=None, derandomize=True)
@example(k=0.9375, Lt=1.0, frac=2.225073858507203e-309, direction="right")   # found by a random run
@given(k=st.floats(0.006, 0.975), Lt=st.floats(0.05, 1.0), frac=st.floats(0.0, 0.95),
       direction=st.sampled_from(["right", "left"]))
def test_batch_bend_bound_is_conservative_and_tight(k, Lt, frac, direction):
    """The search's table bound (any k between grid rows) never under-states the exact value and
    stays within a few per cent of it."""
    from planning import fasteval
    tab = fasteval.table(direction)
    s0 = (0.25 if direction == "right" else 0.75) * Lt
    exact = C.max_curvature(k, s0, Lt, frac * Lt)
    bound = float(tab.max_curvature(np.array([k]), np.array([frac]))[0]) / Lt
    assert bound >= exact * (1 - 1e-9) - 1e-12
    # ... and is no looser than the exact value one table step on, one grid k beyond the next
    # (an off-grid k reads the row above its cell: up to two steps above k)
    k_hi = min((math.ceil(k / fasteval.K_STEP - 1e-9) + 1) * fasteval.K_STEP, tab.ks[-1])
    s0_hi = (0.25 if direction == "right" else 0.75) * Lt
    # (plus 0.01 / L~: near the inflection the curvature is ~0 and the cell's bound is absolute;
    # a radius of 100 L~ is far from any bend limit)
    assert bound <= C.max_curvature(k_hi, s0_hi, Lt, min(frac + tab.dw, fasteval.W_MAX) * Lt) * (1 + 1e-6) + 1e-2 / Lt


def test_min_bend_radius_fault_injection(setup):
    """A valid stage III configuration fails only the bend radius once the minimum radius exceeds
    its tightest bend, in the single check and in the batch codes, and passes just below it."""
    l = 0.05
    kk, LL = np.meshgrid(np.arange(20, 190, 10) * 0.005, np.linspace(0.1, 0.6, 26))
    grid = S.stage3(setup, l, kk.ravel(), LL.ravel())
    ok = np.flatnonzero(C.batch_codes(setup, grid, C.Tolerances(bend_radius_factor=1e-6)) == C.OK)
    assert ok.size
    i = int(ok[len(ok) // 2])
    k, Lt = float(kk.ravel()[i]), float(LL.ravel()[i])
    b = S.stage3(setup, l, k, Lt, fast=False)
    susp = setup.L_f - l
    kap = C.max_curvature(k, setup.s0_frac * Lt, Lt, susp)
    assert kap > 0
    th = setup.job.dlo.thickness
    above = C.Tolerances(bend_radius_factor=1.01 / (kap * th))
    below = C.Tolerances(bend_radius_factor=0.99 / (kap * th))
    assert C.min_bend_radius(3, k, setup.s0_frac * Lt, Lt, susp, 1.01 / kap).startswith("bend radius")
    assert C.min_bend_radius(3, k, setup.s0_frac * Lt, Lt, susp, 0.99 / kap) is None
    assert C.min_bend_radius(1, 0.0, 0.0, 1.0, 1.0, 1.0) is None        # stage I is straight
    assert int(C.batch_codes(setup, b, below)[0]) == C.OK
    assert int(C.batch_codes(setup, b, above)[0]) == C.BEND and C.CODES[C.BEND] == "bend radius"


def test_contact_force_bound_comes_from_the_food():
    """crush_pressure x width x contact_length (the thickness unless given); an explicit
    max_contact_force overrides it; only a strip with neither keeps the stiffness rule, and says so."""
    import dataclasses

    from planning.job import FORCE_FACTOR, load_dlo_profile
    from planning.validate import ConfigError
    steak = load_dlo_profile("steak")
    assert steak.contact_force_source == "crush_pressure"
    assert steak.contact_force_limit == pytest.approx(steak.crush_pressure * steak.width * steak.thickness)
    longer = dataclasses.replace(steak, contact_length=0.02)
    assert longer.contact_force_limit == pytest.approx(steak.crush_pressure * steak.width * 0.02)
    # the bound does not move with the stiffness (the legacy rule scaled with EI)
    assert dataclasses.replace(steak, EI=steak.EI / 10).contact_force_limit == steak.contact_force_limit
    over = dataclasses.replace(steak, max_contact_force=30.0)
    assert over.contact_force_limit == 30.0 and over.contact_force_source == "max_contact_force"
    bare = dataclasses.replace(steak, crush_pressure=None)
    assert bare.contact_force_source == "stiffness"
    assert bare.contact_force_limit == pytest.approx(FORCE_FACTOR * steak.EI / steak.free_length ** 2)
    # every bundled food profile carries a crush pressure of food magnitude (kPa, not MPa)
    for name in ("steak", "salmon", "bass_fillet", "yellow_cheese"):
        d = load_dlo_profile(name)
        assert 1e4 <= d.crush_pressure <= 2e5 and d.crush_force < 40.0, name
    doc = {"name": "s", "length": 0.2, "EI": 0.01, "width": 0.05, "thickness": 0.005, "grasp_length": 0.02,
           "crush_pressure": -5}
    from planning.job import _dlo_from
    from planning.validate import Fields
    with pytest.raises(ConfigError, match="crush_pressure"):
        _dlo_from(Fields(doc, "dlo", ""))


def test_open_pad_penetration_is_the_overlap_across_the_jaw_axis():
    geom = GripperGeometry()
    g = (0.1, 0.05, math.pi / 2)            # vertical: pads from the exit point up, across plane x
    w, t = 0.04, 0.006
    clear = np.array([[0.1, 0.06], [0.1 + 0.5 * w - 0.5 * t - 1e-4, 0.07], [0.1 + 0.03, 0.04]])
    assert C.open_pad_penetration(clear, g, geom, w, t) == 0.0      # between the pads, and below them
    hit = np.array([[0.1 + 0.5 * w + 0.002, 0.07]])                 # 2 mm into the +x pad's face
    assert C.open_pad_penetration(hit, g, geom, w, t) == pytest.approx(0.002 + 0.5 * t)
    mirrored = np.array([[0.1 - 0.5 * w - 0.002, 0.07]])
    assert C.open_pad_penetration(mirrored, g, geom, w, t) == pytest.approx(0.002 + 0.5 * t)
    beyond = np.array([[0.1 + 0.5 * w + geom.finger_width + t, 0.07], [0.1 + 0.5 * w, 0.05 + geom.finger_length + t]])
    assert C.open_pad_penetration(beyond, g, geom, w, t) == 0.0     # past the pad's outer face or its tip
