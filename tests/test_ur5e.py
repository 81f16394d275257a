"""UR5e kinematics against an independent DH product, the closed-form IK and finite differences."""
import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.spatial.transform import Rotation

from planning.frames import GripperGeometry
from planning.ur5e import ROBOTIQ_2F85_TCP_Z, UR5e, flange_T_tcp_for

# Written out here on purpose (not imported): the oracle must not share code with the model.
DH_D = [0.1625, 0.0, 0.0, 0.1333, 0.0997, 0.0996]
DH_A = [0.0, -0.425, -0.3922, 0.0, 0.0, 0.0]
DH_ALPHA = [math.pi / 2, 0.0, 0.0, math.pi / 2, -math.pi / 2, 0.0]


def naive_fk(q, n=6):
    T = np.eye(4)
    for th, d, a, al in list(zip(q, DH_D, DH_A, DH_ALPHA))[:n]:
        Rz = np.array([[math.cos(th), -math.sin(th), 0, 0], [math.sin(th), math.cos(th), 0, 0],
                       [0, 0, 1, 0], [0, 0, 0, 1]])
        Tz = np.eye(4); Tz[2, 3] = d
        Tx = np.eye(4); Tx[0, 3] = a
        Rx = np.array([[1, 0, 0, 0], [0, math.cos(al), -math.sin(al), 0],
                       [0, math.sin(al), math.cos(al), 0], [0, 0, 0, 1]])
        T = T @ Rz @ Tz @ Tx @ Rx
    return T


joint = st.floats(-math.pi, math.pi, allow_nan=False)
qs = st.lists(joint, min_size=6, max_size=6).map(np.array)


@pytest.fixture(scope="module")
def kin():
    return UR5e()


@pytest.fixture(scope="module")
def flange():
    return UR5e(np.eye(4))


def test_zero_pose_matches_ur_convention(flange):
    # UR controller base frame: the arm stretched along -x at q = 0.
    T = flange.fk(np.zeros(6))
    np.testing.assert_allclose(T[:3, 3], [-0.425 - 0.3922, -(0.1333 + 0.0996), 0.1625 - 0.0997], atol=1e-12)
    np.testing.assert_allclose(T[:3, :3], [[1, 0, 0], [0, 0, -1], [0, 1, 0]], atol=1e-12)


def test_upright_pose(flange):
    T = flange.fk([0, -math.pi / 2, 0, -math.pi / 2, 0, 0])
    np.testing.assert_allclose(T[:3, 3], [0.0, -0.2329, 0.1625 + 0.425 + 0.3922 + 0.0997], atol=1e-12)


@settings(max_examples=60, deadline=None)
@given(qs)
def test_fk_matches_naive_dh(q):
    k = UR5e(np.eye(4))
    np.testing.assert_allclose(k.fk(q), naive_fk(q), atol=1e-12)


def test_default_tcp_is_robotiq(kin, flange):
    assert kin.flange_T_tcp[2, 3] == pytest.approx(ROBOTIQ_2F85_TCP_Z)
    q = np.array([0.3, -1.2, 1.1, -1.4, -1.5, 0.2])
    np.testing.assert_allclose(kin.fk(q), flange.fk(q) @ kin.flange_T_tcp, atol=1e-12)
    # At q = 0 the flange z axis is -y of the base.
    assert kin.fk(np.zeros(6))[1, 3] == pytest.approx(-0.2329 - ROBOTIQ_2F85_TCP_Z)


def test_tcp_from_gripper_geometry():
    T = flange_T_tcp_for(GripperGeometry(tcp_depth=0.02))
    assert T[2, 3] == pytest.approx(ROBOTIQ_2F85_TCP_Z - 0.02)
    # Other spellings of the same transform.
    np.testing.assert_allclose(UR5e(0.154).flange_T_tcp, T)
    np.testing.assert_allclose(UR5e([0, 0, 0.154, 0, 0, 0]).flange_T_tcp, T)
    with pytest.raises(ValueError):
        UR5e(np.zeros(3))


@settings(max_examples=30, deadline=None)
@given(qs)
def test_fk_pose_is_ur_rotvec(q):
    k = UR5e()
    T = k.fk(q)
    p = k.fk_pose(q)
    np.testing.assert_allclose(p[:3], T[:3, 3], atol=1e-12)
    np.testing.assert_allclose(Rotation.from_rotvec(p[3:]).as_matrix(), T[:3, :3], atol=1e-9)
    assert np.linalg.norm(p[3:]) <= math.pi + 1e-9


def test_fk_batch(kin):
    Q = np.random.default_rng(3).uniform(-3, 3, (20, 6))
    B = kin.fk_batch(Q)
    for q, T in zip(Q, B):
        np.testing.assert_allclose(T, kin.fk(q), atol=1e-12)


@settings(max_examples=30, deadline=None)
@given(qs)
def test_jacobian_matches_finite_differences(q):
    k = UR5e()
    J = k.jacobian(q)
    h = 1e-6
    T0 = k.fk(q)
    for i in range(6):
        dq = np.zeros(6); dq[i] = h
        T1 = k.fk(q + dq)
        v = (T1[:3, 3] - T0[:3, 3]) / h
        w = Rotation.from_matrix(T1[:3, :3] @ T0[:3, :3].T).as_rotvec() / h
        np.testing.assert_allclose(J[:3, i], v, atol=1e-5)
        np.testing.assert_allclose(J[3:, i], w, atol=1e-5)


@settings(max_examples=60, deadline=None)
@given(qs)
def test_analytic_ik_contains_truth_and_closes(q):
    k = UR5e()
    T = k.fk(q)
    sols, valid = k.ik_analytic(T)
    assert sols.shape == (8, 6) and valid.shape == (8,)
    if abs(math.sin(q[4])) < 1e-3:
        return     # wrist singular: q4/q6 split is arbitrary
    assert valid.any()
    for s in sols[valid]:
        np.testing.assert_allclose(naive_fk(s) @ k.flange_T_tcp, T, atol=1e-8)
    d = np.abs(np.angle(np.exp(1j * (sols[valid] - q)))).max(axis=1)
    assert d.min() < 1e-6


@settings(max_examples=60, deadline=None)
@given(qs, st.lists(st.floats(-0.05, 0.05), min_size=6, max_size=6).map(np.array))
def test_ik_warm_start_round_trip(q, noise):
    k = UR5e()
    T = k.fk(q)
    r = k.ik(T, q + noise)
    assert r is not None
    np.testing.assert_allclose(k.fk(r), T, atol=1e-4)
    assert k.within_limits(r)


def test_ik_returns_seed_branch(kin):
    # From a seed on each analytic branch, IK must stay on that branch.
    T = kin.fk(kin.HOME_Q)
    sols, valid = kin.ik_analytic(T)
    for s in sols[valid]:
        r = kin.ik(T, s + 0.01)
        np.testing.assert_allclose(r, s, atol=1e-4)


def test_ik_nearest_from_far_seed(kin):
    # A far seed: the answer is the analytic branch nearest the seed (mod 2 pi copies included).
    rng = np.random.default_rng(7)
    for _ in range(20):
        q = rng.uniform(-math.pi, math.pi, 6)
        seed = rng.uniform(-2 * math.pi, 2 * math.pi, 6)
        T = kin.fk(q)
        r = kin.ik(T, seed)
        assert r is not None
        np.testing.assert_allclose(kin.fk(r), T, atol=1e-4)
        sols, valid = kin.ik_analytic(T)
        best = min(np.linalg.norm(kin._wrap_near(s, seed) - seed) for s in sols[valid])
        assert np.linalg.norm(r - seed) <= best + 1e-3


def test_ik_respects_joint_limits(kin):
    # A seed beyond +2 pi on one joint: the result must come back inside the limits.
    q = kin.HOME_Q.copy()
    q[5] = 2 * math.pi - 0.01
    seed = q.copy()
    seed[5] = 2 * math.pi + 0.3
    r = kin.ik(kin.fk(q), seed)
    assert r is not None and kin.within_limits(r)
    assert r[5] == pytest.approx(q[5], abs=1e-4)


def test_ik_unreachable(kin):
    T = np.eye(4)
    T[:3, 3] = (1.5, 0.0, 0.3)
    assert kin.ik(T, kin.HOME_Q) is None
    _, valid = kin.ik_analytic(T)
    assert not valid.any()
    assert kin.ik(np.full((4, 4), np.nan), kin.HOME_Q) is None


def test_home_is_above_tray_tool_down(kin):
    T = kin.fk(kin.HOME_Q)
    np.testing.assert_allclose(T[:3, 3], [0.45, -0.10, 0.30], atol=2e-3)
    np.testing.assert_allclose(T[:3, 2], [0, 0, -1], atol=1e-3)
    # Elbow up: the elbow and wrist joints sit well above the TCP (clear of the tray).
    for n in (2, 3, 4, 5):
        assert naive_fk(kin.HOME_Q, n)[2, 3] > T[2, 3] + 0.15
    assert kin.within_limits(kin.HOME_Q)


def test_limits_arrays(kin):
    np.testing.assert_allclose(kin.v_max, math.pi)
    np.testing.assert_allclose(kin.q_max, 2 * math.pi)
    np.testing.assert_allclose(kin.q_min, -2 * math.pi)
    assert np.all(kin.a_max > 0) and kin.a_max.shape == (6,)


def test_link_points_match_partial_dh(kin):
    q = np.array([0.4, -1.1, 1.3, -1.7, -1.4, 0.6])
    pts = kin.link_points(q)
    for row, n in enumerate((2, 3, 4, 5, 6)):
        np.testing.assert_allclose(pts[row], naive_fk(q, n)[:3, 3], atol=1e-12)
    np.testing.assert_allclose(pts[5], kin.fk(q)[:3, 3], atol=1e-12)


@settings(max_examples=200, deadline=None)
@given(qs)
def test_reach_precheck_never_rejects_a_reachable_pose(q):
    k = UR5e()
    assert k.maybe_reachable(k.fk(q))


def test_reach_precheck_rejects_far_poses(kin):
    for p in ((1.5, 0, 0.3), (0, 0, 1.4), (0.0, 0.05, 0.5)):
        T = np.eye(4); T[:3, 3] = p
        T[:3, :3] = [[1, 0, 0], [0, -1, 0], [0, 0, -1]]
        _, valid = kin.ik_analytic(T)
        assert not kin.maybe_reachable(T)          # beyond reach / inside the base cylinder
        assert not valid.any() and kin.ik(T, kin.HOME_Q) is None


def test_frames_rotation_conversions_are_scipys():
    """planning.frames' numpy rotation vector <-> matrix (the plan path no longer imports
    scipy.spatial) give scipy's values: random, tiny (Taylor branch), near-pi and slightly
    non-orthogonal (scipy's SVD projection) inputs, batched and single."""
    from planning import frames as F
    rng = np.random.default_rng(2)
    ax = rng.normal(0, 1, (50, 3))
    ax /= np.linalg.norm(ax, axis=1)[:, None]
    rv = np.concatenate([rng.normal(0, 1.2, (300, 3)), rng.normal(0, 1e-4, (30, 3)), np.zeros((1, 3)),
                         ax * (np.pi - rng.uniform(0, 1e-7, (50, 1)))])
    R = Rotation.from_rotvec(rv).as_matrix()
    np.testing.assert_allclose(F.rotvec_to_matrix(rv), R, rtol=0, atol=1e-15)
    np.testing.assert_allclose(F.rotvec_to_matrix(rv[7]), R[7], rtol=0, atol=1e-15)
    np.testing.assert_allclose(F.matrix_to_rotvec(R), Rotation.from_matrix(R).as_rotvec(), rtol=0, atol=1e-12)
    Rn = R[:20] + rng.normal(0, 1e-8, (20, 3, 3))
    np.testing.assert_allclose(F.matrix_to_rotvec(Rn), Rotation.from_matrix(Rn).as_rotvec(), rtol=0, atol=1e-12)
    T = F.pose_to_matrix([0.1, 0.2, 0.3, *rv[3]])
    np.testing.assert_allclose(F.matrix_to_pose(T), [0.1, 0.2, 0.3, *rv[3]], atol=1e-12)
    with pytest.raises(ValueError):
        F.matrix_to_rotvec(-np.eye(3))
