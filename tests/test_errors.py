"""The three errors, the equivalences of the elastica parameters, thresholds.yaml."""
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from planning import elastica
from planning.validate import ConfigError
from vision import errors as er
from vision import thresholds as th

S = np.linspace(0.0, 0.18, 101)


def shape_of(k, s0, Lt, x0=0.0, y0=0.0, phi0=1.2):
    return elastica.shape(k, s0, Lt, S, x0, y0, phi0).xyphi()


@given(dx=st.floats(-0.05, 0.05), dy=st.floats(-0.05, 0.05), da=st.floats(-3.0, 3.0))
def test_shape_and_tangent_errors_of_rigid_offsets(dx, dy, da):
    a = shape_of(0.5, 0.06, 0.25)
    b = a.copy()
    b[:, 0] += dx
    b[:, 1] += dy
    b[:, 2] += da + 2 * np.pi          # a full turn is no error
    assert er.shape_error(b, a) == pytest.approx(np.hypot(dx, dy), abs=1e-12)
    assert er.tangent_error(b, a) == pytest.approx(abs(da), abs=1e-9)
    assert er.shape_error(a, a) == 0.0


def test_shape_error_resamples_to_the_label():
    a = shape_of(0.5, 0.06, 0.25)
    sub = a[::2]                      # 51 samples of the same curve
    assert er.shape_error(sub, a) < 2e-4


@settings(max_examples=40)
@given(p1=st.floats(-3, 3), p2=st.floats(-3, 3), n=st.integers(-3, 3))
def test_phase_distance_is_a_metric_mod_one(p1, p2, n):
    d = er.phase_distance(p1, p2)
    assert 0.0 <= d <= 0.5 + 1e-12
    assert d == pytest.approx(er.phase_distance(p2, p1), abs=1e-9)
    assert d == pytest.approx(er.phase_distance(p1 + n, p2), abs=1e-9)


@settings(max_examples=30, deadline=None)
@given(k=st.floats(0.05, 0.9), Lt=st.floats(0.2, 0.8), p=st.floats(0, 1), n=st.integers(-2, 2))
def test_period_equivalence_draws_the_same_curve_and_has_zero_error(k, Lt, p, n):
    a = {"k": k, "s0": p * Lt, "Ltilde": Lt}
    b = {"k": k, "s0": (p + n) * Lt, "Ltilde": Lt}
    assert er.elastica_error(b, a, 0.18) == pytest.approx(0.0, abs=1e-9)
    assert er.shape_error(shape_of(k, (p + n) * Lt, Lt), shape_of(k, p * Lt, Lt)) < 1e-9


def test_mirror_counts_only_when_it_draws_the_same_curve():
    Lt = 0.3
    lab = {"k": 0.6, "s0": 0.25 * Lt, "Ltilde": Lt}
    mirror = {"k": 0.6, "s0": 0.75 * Lt, "Ltilde": Lt}
    # a bent arc and its mirror are different shapes: the error is the half-period phase
    assert er.elastica_error(mirror, lab, 0.18) == pytest.approx(0.5, abs=1e-9)
    assert er.shape_error(shape_of(0.6, 0.75 * Lt, Lt), shape_of(0.6, 0.25 * Lt, Lt)) > 0.01
    # a straight estimate draws its mirror too: only k and L~ differ
    straight = {"k": 0.0, "s0": 0.75 * Lt, "Ltilde": Lt}
    assert er.elastica_error(straight, lab, 0.18) == pytest.approx(0.6, abs=1e-9)


def test_straight_label_compares_the_modulus_only():
    lab = {"k": 0.0, "s0": 0.1, "Ltilde": 0.72}
    est = {"k": 0.02, "s0": 0.37, "Ltilde": 3.0}
    assert er.elastica_error(est, lab, 0.18) == pytest.approx(0.02)


def test_elastica_error_components():
    lab = {"k": 0.5, "s0": 0.05, "Ltilde": 0.2}
    est = {"k": 0.53, "s0": 0.21 * 0.24, "Ltilde": 0.24}
    want = np.sqrt(0.03 ** 2 + (0.04 / 0.18) ** 2 + 0.04 ** 2)
    assert er.elastica_error(est, lab, 0.18) == pytest.approx(want, rel=1e-9)


def test_accuracy_is_the_weighted_sum():
    a = shape_of(0.5, 0.06, 0.25)
    b = a + np.array([0.001, 0.0, 0.01])
    p = {"k": 0.5, "s0": 0.06, "Ltilde": 0.25}
    e = er.all_errors(b, a, p, p, 0.18, {"shape": 100.0, "elastica": 1.0, "tangent": 10.0})
    assert e.accuracy == pytest.approx(100 * 0.001 + 10 * 0.01)


def test_thresholds_round_trip_and_model_check(tmp_path):
    rng = np.random.default_rng(0)
    errs = {"shape": rng.gamma(2, 0.001, 200), "elastica": rng.gamma(2, 0.1, 200),
            "tangent": rng.gamma(2, 0.01, 200)}
    t = th.derive(errs, "a" * 64, quantile=0.95, n_frames=3)
    assert t.weights["shape"] == pytest.approx(1 / np.std(errs["shape"]))
    acc = sum(t.weights[n] * errs[n] for n in th.NAMES)
    assert np.mean(acc <= t.eps) == pytest.approx(0.95, abs=0.01)
    p = t.save(tmp_path / "thresholds.yaml")
    u = th.load(p)
    assert u.weights == pytest.approx(t.weights) and u.eps == pytest.approx(t.eps) and u.n_frames == 3
    u.check_model("a" * 64)
    with pytest.raises(ConfigError, match="model_sha256"):
        u.check_model("b" * 64)


@pytest.mark.parametrize("doc,field", [
    ({"weights": {"shape": 1, "elastica": 1, "tangent": 1}, "eps": -1, "n_frames": 3, "model_sha256": "a" * 64}, "eps"),
    ({"weights": {"shape": 1, "elastica": 1}, "eps": 1, "n_frames": 3, "model_sha256": "a" * 64}, "tangent"),
    ({"weights": {"shape": 1, "elastica": 1, "tangent": 1}, "eps": 1, "n_frames": 3, "model_sha256": "xyz"},
     "model_sha256"),
    ({"weights": {"shape": 1, "elastica": 1, "tangent": 1}, "eps": 1, "n_frames": 0, "model_sha256": "a" * 64},
     "n_frames"),
])
def test_bad_thresholds_name_the_field(doc, field):
    with pytest.raises(ConfigError, match=field):
        th.from_dict(doc, "thresholds.yaml")
