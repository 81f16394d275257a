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
