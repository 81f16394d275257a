"""Stiffness from the sag (planning/stiffness.py) judged by the discrete rod (drivers/sim/strip.py,
an energy minimiser that shares no code with the heavy-elastica fit): EI within 15 % over
1e-4 to 1e-1 N m^2, with a natural curl of either sign and perception-like noise on the points."""
from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from drivers.sim.model_error import ModelError
from drivers.sim.strip import SimStrip
from planning import heavy as hv
from planning.job import Surface, load_dlo_profile
from planning.stiffness import SagView, fit_stiffness, measuring_poses

STEAK = load_dlo_profile("steak")


def _views(EI, curl, noise, rng, n_seg=40, frames=4):
    dlo = dataclasses.replace(STEAK, EI=EI)
    views = []
    for clamp, mirrored in measuring_poses(0.0, 0.3):
        rod = SimStrip(dlo, Surface(-1.0), ModelError(rest_curvature=-curl if mirrored else curl), n_seg)
        rod.reset(clamp)
        p = rod.shape()[:, :2]
        # perception sees the centreline from a little off the fingers to the tip, with noise, in
        # each of the frames the cell takes while it holds the pose (15 fps: under a second)
        p = np.concatenate([p[:-2] + rng.normal(0.0, noise, size=p[:-2].shape) for _ in range(frames)])
        views.append(SagView(clamp=clamp, points=p, mirrored=mirrored))
    return dlo, views


@pytest.mark.parametrize("EI, curl", [(1e-4, -0.2), (1e-3, 0.15), (1e-3, -0.2), (1e-2, 0.15), (1e-1, -0.2),
                                      (1e-1, 0.15)])
def test_stiffness_from_the_rods_sag_within_15_percent(EI, curl):
    rng = np.random.default_rng(int(EI * 1e5) + int(curl * 100 + 50))
    dlo, views = _views(EI, curl, 3e-4, rng)
    fit = fit_stiffness(views, w=hv.weight_per_length(dlo), L_f=dlo.free_length, length=dlo.length)
    assert fit.EI == pytest.approx(EI, rel=0.15), fit
    assert fit.rms < 1e-3
    # the stated uncertainty covers the error (3 sigma, plus the judge's own discretisation)
    assert abs(fit.EI / EI - 1.0) < 3 * fit.EI_rel_sigma + 0.05
    if fit.curl_resolved:
        assert fit.curl == pytest.approx(curl, abs=0.05), fit
    else:
        assert EI < 1e-3                 # only a meat-soft strip hides its curl


def test_too_few_points_is_refused():
    with pytest.raises(ValueError, match="points"):
        fit_stiffness([SagView((0, 0, 0), np.zeros((3, 2)))], w=1.0, L_f=0.1, length=0.12)


@pytest.mark.parametrize("EI", [1e-4, 1e-2])
def test_collocation_hang_agrees_with_the_shooting_integrator(EI):
    """``hang`` (collocation, both ends at once) against planning.heavy.hanging (RK4 shooting from the
    tip, continued in the weight; reliable for a clamp held level): the same curved heavy cantilever,
    tip within 0.1 mm."""
    from planning.stiffness import hang_xy, model_centreline
    w, L_f, k0 = 3.7, 0.18, 2.0
    xy = model_centreline((0.01, 0.3, 0.0), EI=EI, w=w, L_f=L_f, length=1.0, curl=k0)
    arc = hv.hanging((0.01, 0.3, 0.0), EI=EI, w=w, L_f=L_f, kappa0=lambda s: np.full_like(s, k0))
    assert np.hypot(xy[0, 0] - arc.x[0], xy[0, 1] - arc.y[0]) < 1e-4
    assert np.allclose(xy[-1], (0.01, 0.3))
    assert float(np.hypot(*np.diff(xy, axis=0).T).sum()) == pytest.approx(L_f, rel=1e-3)
    assert hang_xy((0.0, 0.0), np.full(11, np.pi / 2), 1.0)[0] == pytest.approx((0.0, -1.0))


def test_a_stray_piece_in_one_frame_does_not_move_the_fit():
    """The default mock job's 14 mm rms fit: one frame of 30 held a look-alike stick 18 cm below the
    strip; the robust loss keeps EI, the frames' jackknife says the rest agree, and the clamp's doubt
    (0.2 mm) covers an actual 0.2 mm clamp offset."""
    rng = np.random.default_rng(3)
    EI = 3e-3
    dlo, views = _views(EI, 0.1, 3e-4, rng, frames=6)
    n1 = len(views[0].points) // 6
    frame = np.repeat(np.arange(6), n1)
    stray = views[0].points.copy()
    stray[:40] = np.c_[np.linspace(0.0, 0.05, 40), np.full(40, 0.12)]     # 40 points far off the strip
    views = [SagView(views[0].clamp, stray, views[0].mirrored, frame=frame),
             SagView((views[1].clamp[0], views[1].clamp[1] + 2e-4, views[1].clamp[2]), views[1].points,
                     views[1].mirrored, frame=frame)]
    fit = fit_stiffness(views, w=hv.weight_per_length(dlo), L_f=dlo.free_length, length=dlo.length,
                        clamp_sigma=(2e-4, 2e-4, 0.0))
    assert fit.EI == pytest.approx(EI, rel=0.1), fit
    assert fit.rms_robust < 1e-3 < fit.rms                   # most points fit, the stray ones do not
    assert fit.n_blocks == 12
    assert fit.EI_sigma_clamp > fit.EI_sigma_frames > 0.0
    assert abs(fit.EI / EI - 1.0) < 3 * fit.EI_rel_sigma
