"""Algorithm 1 end to end on rendered frames, and every kind of bad input."""
import math
from pathlib import Path

import numpy as np
import pytest
import torch

from drivers.sim.render import RenderStyle
from planning import stages
from planning.frames import CellGeometry
from planning.job import load_job
from planning.validate import ConfigError
from vision import errors as er
from vision import regressor as rg
from vision import shape_dataset as sd
from vision import thresholds as th
from vision.pipeline import ColorSegmenter, Perception
from vision.shape_dataset import LabelNode

JOB = load_job("config/jobs/default.yaml")
SETUP = stages.Setup(JOB, CellGeometry())
CLEAN = RenderStyle.clean()


def lnode(batch, i=0):
    n = stages.nodes_from_batch(SETUP, batch)[i]
    return LabelNode(n.stage, n.k, n.s0, n.Ltilde, n.l, n.base, n.gripper, n.shape)


NODE2 = lnode(stages.stage2(SETUP, 0.9, 0.5, 0.26, fast=False))
NODE3 = lnode(stages.stage3(SETUP, 0.05, 0.7, 0.2, fast=False))
CAM = sd.dataset_camera([(JOB, NODE2), (JOB, NODE3)])


def frame(node, seed=0, style=CLEAN):
    return sd.render(CAM, JOB, node, np.random.default_rng(seed), style=style)[0]


class NaNRegressor:
    img_size, line_px, sha256 = 64, 1.5, "0" * 64

    def predict(self, images):
        return np.full((len(images), 4), np.nan)


@pytest.fixture(scope="module")
def perc():
    return Perception(None, CAM, regressor=None)


@pytest.mark.parametrize("node", [NODE2, NODE3], ids=["stage2", "stage3"])
def test_a_frame_that_follows_the_plan(perc, node):
    est = perc.process(frame(node), node, JOB)
    assert est.reason == "" and est.confidence >= 0.5
    assert est.stage == node.stage
    assert est.errors["shape"] < 1.5e-3 and est.errors["tangent"] < 0.06
    assert est.shape.shape == (101, 3) and np.all(np.isfinite(est.shape))
    assert set(est.timings) >= {"segment", "medial_axis", "to_plane", "characterize", "errors", "total"}
    assert est.observed.stage == node.stage


def test_a_frame_off_the_plan_is_seen_as_it_is():
    true = lnode(stages.stage2(SETUP, 0.6, 0.7, 0.23, fast=False))
    # planned NODE2, the strip (and the gripper) elsewhere: no gripper anchor from the plan
    est = Perception(None, CAM, regressor=None, gripper_anchor=False).process(frame(true), NODE2, JOB)
    assert est.confidence >= 0.5
    assert er.shape_error(est.shape, true.shape) < 1.5e-3
    assert est.errors["shape"] > 5e-3                   # far from the plan: what triggers a recovery
    assert est.observed.k == pytest.approx(0.7, abs=0.06)


def bad(est, word):
    assert est.confidence < 0.5 and word in est.reason
    assert est.shape.shape == (101, 3)
    assert all(math.isnan(v) for v in est.errors.values())


def test_empty_frame(perc):
    bad(perc.process(np.zeros((480, 640, 3), np.uint8), NODE2, JOB), "empty")
    bad(perc.process(None, NODE2, JOB), "empty")
    bad(perc.process(np.zeros((0, 0, 3), np.uint8), NODE2, JOB), "empty")


def test_no_strip_in_view(perc):
    away = LabelNode(2, NODE2.k, NODE2.s0, NODE2.Ltilde, 0.0, NODE2.base, NODE2.gripper,
                     NODE2.shape + np.array([5.0, 0.0, 0.0]))
    bad(perc.process(frame(away), NODE2, JOB), "no strip")


def two_strip_frame(dx):
    a = frame(NODE2)
    other = NODE2.shape + np.array([dx, 0.0, 0.0])
    b = frame(LabelNode(2, 0, 0, 1, 0, list(other[0]), list(other[-1]), other))
    m = np.all(b == np.array(JOB.dlo.color_bgr, np.uint8), axis=2)
    img = a.copy()
    img[m] = b[m]
    return img


def test_two_strips(perc):
    # crossing strips merge into one blob: never a confident shape, and the reason says why
    est = perc.process(two_strip_frame(0.05), NODE2, JOB)
    assert est.confidence < 0.5 and est.reason
    # apart, the segmenter counts them and the pipeline refuses the frame
    seg = ColorSegmenter(JOB.dlo.color_bgr)
    img = two_strip_frame(0.10)
    assert seg.segment(img).n_instances == 2
    p = Perception(None, CAM, seg, regressor=None)      # an injected segmenter gets no plan hint
    bad(p.process(img, NODE2, JOB), "strips")


@pytest.mark.skipif(not (Path("models") / "segmenter.pt").is_file(), reason="models/segmenter.pt absent")
@pytest.mark.parametrize("dx", [0.05, 0.07, 0.10, -0.07, -0.10])
def test_two_strips_with_the_shipped_models_never_give_a_confident_wrong_shape(shipped, dx):
    """A second strip of the job's colour beside the planned one: the network may take either, both
    or neither; whatever it takes, a confident estimate is the planned strip's shape, and any other
    outcome says why it is not confident."""
    est = shipped.process(two_strip_frame(dx), NODE2, JOB)
    if est.confidence >= 0.5:
        assert est.errors["shape"] < 3e-3, (est.errors, est.reason)
    else:
        assert est.reason, est


@pytest.fixture(scope="module")
def shipped():
    return Perception("models", CAM, threads=1)


def test_mask_touching_the_edge(perc):
    # the strip (and the plan) partly out of view on the left
    sh = NODE2.shape - np.array([0.11, 0.0, 0.0])
    out = LabelNode(2, NODE2.k, NODE2.s0, NODE2.Ltilde, 0.0, list(sh[0]), list(sh[-1]), sh)
    img = frame(out)
    assert np.any(np.all(img[:, :2] == np.array(JOB.dlo.color_bgr, np.uint8), axis=2))   # precondition
    bad(perc.process(img, out, JOB), "edge")


def test_nan_from_the_network_is_never_confident():
    p = Perception(None, CAM, regressor=NaNRegressor())
    est = p.process(frame(NODE2), NODE2, JOB)
    assert est.confidence < 0.5 and "not finite" in est.reason
    assert np.all(np.isfinite(est.shape))               # the refinement from the plan still ran


def test_the_regressor_path_and_model_files(tmp_path):
    torch.manual_seed(0)
    reg = rg.Regressor(rg.build("resnet18s").eval(), "resnet18s", 64)
    path = tmp_path / "regressor.pt"
    sha = reg.save(path)
    loaded = rg.load(path)
    assert loaded.sha256 == sha == rg.file_sha256(path)
    p = Perception(tmp_path, CAM)
    est = p.process(frame(NODE2), NODE2, JOB)
    assert est.resnet and est.resnet["shape"].shape == (101, 3)
    assert est.errors["shape"] < 1.5e-3                 # an untrained net: the refinement still wins
    # thresholds made for another model are refused
    th.Thresholds({"shape": 1, "elastica": 1, "tangent": 1}, 1.0, 3, "f" * 64).save(tmp_path / "thresholds.yaml")
    with pytest.raises(ConfigError, match="model_sha256"):
        Perception(tmp_path, CAM)
    th.Thresholds({"shape": 100, "elastica": 1, "tangent": 10}, 1.0, 3, sha).save(tmp_path / "thresholds.yaml")
    est = Perception(tmp_path, CAM).process(frame(NODE2), NODE2, JOB)
    assert est.exceeds is False and math.isfinite(est.errors["accuracy"])


def test_missing_and_corrupt_model_files_name_the_rebuild_command(tmp_path):
    with pytest.raises(rg.ModelFileError, match="dlo-cell train regressor"):
        Perception(tmp_path, CAM)
    (tmp_path / "regressor.pt").write_bytes(b"not a model at all")
    with pytest.raises(rg.ModelFileError, match="dlo-cell train regressor"):
        Perception(tmp_path, CAM)
    assert issubclass(rg.ModelFileError, ConfigError)   # the CLI turns it into exit 2


def test_colour_segmenter_alone_and_with_the_plan_hint():
    seg = ColorSegmenter(JOB.dlo.color_bgr)
    img = frame(NODE2)
    r = seg.segment(img)
    assert r.n_instances == 1 and r.reason == "" and r.mask.sum() > 200
    # strip-coloured clutter far from the plan is ignored with the hint, counted without it
    img2 = img.copy()
    img2[300:370, 500:600] = JOB.dlo.color_bgr
    assert seg.segment(img2).n_instances == 2
    hint = CAM.project(NODE2.shape[:, :2])
    r2 = seg.segment(img2, hint_px=hint, hint_radius=30)
    assert r2.n_instances == 1 and not r2.mask[300:370, 500:600].any()


def test_a_slipped_tip_is_seen_with_the_gripper_where_planned(perc):
    slid = NODE2.shape.copy()
    w = np.linspace(1.0, 0.0, 101)[:, None]             # the tip slid 6 mm, the fingers held on
    slid[:, 0:1] += 0.006 * w
    true = LabelNode(2, NODE2.k, NODE2.s0, NODE2.Ltilde, 0.0, list(slid[0]), list(slid[-1]), slid)
    est = perc.process(frame(true), NODE2, JOB)
    assert est.confidence >= 0.5
    assert est.base[0] == pytest.approx(slid[0, 0], abs=0.002)
    assert er.shape_error(est.shape, slid) < 1.5e-3


def test_a_segmenter_that_raises_gives_a_reason_not_a_crash():
    class Broken:
        def segment(self, image):
            raise RuntimeError("CUDA out of memory")

    est = Perception(None, CAM, Broken(), regressor=None).process(frame(NODE2), NODE2, JOB)
    bad(est, "segmenter failed")


def hide(img, node, s_from, s_to):
    """Paint the strip between two arclength fractions over with the background (a segmenter
    that misses that part)."""
    import cv2

    out = img.copy()
    sh = np.asarray(node.shape, float)
    px = CAM.project(sh[int(s_from * 100):int(s_to * 100) + 1, :2])
    r = math.ceil(1.5 * JOB.dlo.thickness / CAM.metres_per_pixel(sh[50, :2])) + 2
    for u, v in px:
        cv2.circle(out, (round(u), round(v)), r, CLEAN.background_bgr, -1)
    return out


@pytest.mark.parametrize("cut", [(0.0, 0.1), (0.9, 1.0)], ids=["tip", "fingers"])
def test_a_centreline_short_at_one_end_is_still_confident(perc, cut):
    # live frames: the mask stops short of the tip or of the fingers; the fit is still good
    est = perc.process(hide(frame(NODE2), NODE2, *cut), NODE2, JOB)
    assert est.reason == "" and est.confidence >= 0.5
    assert est.errors["shape"] < 1.5e-3


def test_half_a_strip_is_not_confident(perc):
    est = perc.process(hide(frame(NODE2), NODE2, 0.0, 0.5), NODE2, JOB)
    assert est.confidence < 0.5 and est.reason


class BlindSegmenter:
    """A model segmenter that sees nothing."""

    def segment(self, image):
        from vision.pipeline import SegResult

        return SegResult(np.zeros(np.asarray(image).shape[:2], bool), None, 0.0, 0, "no strip in view")


def test_a_model_that_misses_the_strip_gets_a_colour_second_opinion():
    img = frame(NODE2)
    est = Perception(None, CAM, BlindSegmenter(), regressor=None).process(img, NODE2, JOB)
    assert est.confidence >= 0.5 and est.errors["shape"] < 1.5e-3
    bad(Perception(None, CAM, BlindSegmenter(), regressor=None, color_fallback=False).process(img, NODE2, JOB),
        "no strip")
    away = LabelNode(2, NODE2.k, NODE2.s0, NODE2.Ltilde, 0.0, NODE2.base, NODE2.gripper,
                     NODE2.shape + np.array([5.0, 0.0, 0.0]))
    bad(Perception(None, CAM, BlindSegmenter(), regressor=None).process(frame(away), NODE2, JOB), "no strip")


class WindowOnlySegmenter:
    """A model segmenter that looks at the window it is given and sees nothing there; records
    which passes it was asked for."""

    takes_roi = True

    def __init__(self):
        self.calls = []

    def segment(self, image, roi=None, whole_if_empty=True):
        from vision.segment import empty_result

        self.calls.append("window" if roi is not None else "whole")
        r = empty_result(np.asarray(image).shape, "no strip in the window" if roi is not None else "no strip in view")
        if roi is not None and not whole_if_empty:
            r.roi = tuple(int(v) for v in roi)
        elif roi is not None:
            self.calls.append("whole")
        return r


def test_an_empty_window_asks_the_strips_colour_before_the_whole_frame():
    seg = WindowOnlySegmenter()
    est = Perception(None, CAM, seg, regressor=None).process(frame(NODE2), NODE2, JOB)
    assert est.confidence >= 0.5 and est.errors["shape"] < 1.5e-3
    assert seg.calls == ["window"]                  # the colour near the plan found it: no whole-frame pass
    away = LabelNode(2, NODE2.k, NODE2.s0, NODE2.Ltilde, 0.0, NODE2.base, NODE2.gripper,
                     NODE2.shape + np.array([5.0, 0.0, 0.0]))
    seg.calls.clear()
    bad(Perception(None, CAM, seg, regressor=None).process(frame(away), NODE2, JOB), "no strip")
    assert seg.calls == ["window", "whole"]         # nothing of its colour near the plan: the model decides
    seg.calls.clear()
    Perception(None, CAM, seg, regressor=None, color_fallback=False).process(frame(NODE2), NODE2, JOB)
    assert seg.calls == ["window", "whole"]


def test_a_mask_far_thicker_than_the_strip_is_no_centreline(perc):
    """A strip on a slab of its own colour: the mask is the slab, its medial axis no centreline."""
    import cv2

    img = frame(NODE2)
    sh = np.asarray(NODE2.shape, float)
    px = np.round(CAM.project(sh[:, :2])).astype(np.int32)
    w = round(4 * JOB.dlo.thickness / CAM.metres_per_pixel(sh[50, :2]))
    cv2.polylines(img, [px.reshape(-1, 1, 2)], False, tuple(int(c) for c in JOB.dlo.color_bgr), w)
    est = perc.process(img, NODE2, JOB)
    bad(est, "thick")
    assert "characterize" not in est.timings


def test_a_centreline_far_longer_than_the_strip_says_so_at_once_with_its_length(perc):
    """The job says the strip is 40 % shorter than it is: no fit can make that centreline usable, so
    none is tried (a fit there costs 2-3x a good frame), and the cell still reads the measured length."""
    import dataclasses

    short = dataclasses.replace(JOB, dlo=dataclasses.replace(JOB.dlo, length=JOB.dlo.grasp_length
                                                             + 0.6 * JOB.dlo.free_length))
    est = perc.process(frame(NODE2), NODE2, short)
    bad(est, "centreline")
    assert "characterize" not in est.timings
    assert est.centreline_length == pytest.approx(JOB.dlo.free_length, rel=0.1)


def _limits_off(monkeypatch):
    from vision import pipeline as pl

    for k, v in (("MASK_EXPLAINED_MIN", 0.0), ("BAND_COVERED_MIN", 0.0), ("GRIPPER_GAP_MAX_FRAC", math.inf),
                 ("END_GAP_MAX", math.inf), ("END_GAP_SOFT", math.inf), ("END_GAP_OFF_PLAN", math.inf),
                 ("END_ANGLE_OFF_PLAN", math.inf)):
        monkeypatch.setattr(pl, k, v)


def test_a_shape_off_the_plan_whose_end_misses_the_fingers_is_not_the_held_strip():
    """The checks as numbers (vision.pipeline.unexplained): a look-alike fitted with the fingers'
    anchor ends a few mm from them (held-out frames: 6-13 mm, off by 11-19 mm) on a shape that is
    not the plan's (another stage, a short centreline); a right shape off the plan ends <= 2.3 mm
    from them, and on the plan's shape the loose limits stay (a dry run's loop: up to 3.5 mm)."""
    from vision import pipeline as pl
    from vision.explain import Explained

    def x(end_gap, gripper_gap=0.0005, end_angle=0.01):
        return Explained(1.0, 1.0, 0.8, gripper_gap, end_gap, 2.0, end_angle)

    t, L = 0.005, 0.135
    assert pl.off_plan(2, 2, 0.134, L) == ""
    assert pl.off_plan(1, 3, 0.134, L) == "stage 1 where the plan has 3"
    short = pl.off_plan(1, 1, 0.122, L)
    assert "90 % of the strip" in short and "stage" not in short
    assert "stage 1 where the plan has 2 and a centreline" in pl.off_plan(1, 2, 0.12, L)
    # the same 6 mm end gap: the plan's shape is explained, an off-plan one is not
    assert pl.unexplained(x(0.006), t, L) == []
    assert pl.unexplained(x(0.006), t, L, pl.off_plan(2, 2, 0.134, L)) == []
    why = pl.unexplained(x(0.006), t, L, pl.off_plan(1, 2, 0.134, L))
    assert len(why) == 1 and "6.0 mm from the fingers on stage 1 where the plan has 2" in why[0]
    assert pl.unexplained(x(0.0046), t, L, short) and not pl.unexplained(x(0.0023), t, L, short)
    # the fingers unknown (no anchor): nan gaps never refuse
    assert pl.unexplained(x(math.nan, math.nan, math.nan), t, L, short) == []
    # the fingers clamp the strip: an estimate of another shape than the plan's leaving them at
    # another angle is not the held strip (a look-alike 14.5 mm off ended 2.2 mm from them, 0.77 rad
    # off their angle); on the plan's shape the loop's touch frames reach 0.29 rad: no limit
    assert pl.unexplained(x(0.0022, 0.003, 0.06), t, L, short) == []
    why = pl.unexplained(x(0.0022, 0.003, 0.77), t, L, short)
    assert len(why) == 1 and "0.77 rad off their angle on a centreline 90 % of the strip" in why[0]
    assert pl.unexplained(x(0.0022, 0.003, 0.77), t, L, "") == []


def test_explain_measures_the_estimates_angle_at_the_fingers():
    """end_angle: the estimate's tangent at its gripper end against the fingers' angle (wrapped)."""
    import cv2

    from vision.explain import explain

    sh = np.asarray(NODE2.shape, float)
    t = JOB.dlo.thickness
    m = np.zeros((CAM.height, CAM.width), np.uint8)
    px = CAM.project(sh[:, :2])
    cv2.polylines(m, [np.round(px).astype(np.int32).reshape(-1, 1, 2)], False, 1,
                  max(1, round(t / CAM.metres_per_pixel(sh[50, :2]))))
    args = {"width_m": t, "hide_m": 1.5 * t + 0.003, "tol_m": 0.5 * t + 0.002}
    g = np.asarray(NODE2.gripper, float)
    assert explain(m.astype(bool), CAM, sh, gripper_xy=g, **args).end_angle < 1e-6   # the plan: clamped
    turned = g.copy()
    turned[2] += 2 * np.pi - 0.4                                                      # wraps to -0.4
    assert explain(m.astype(bool), CAM, sh, gripper_xy=turned, **args).end_angle == pytest.approx(0.4, abs=1e-9)
    assert math.isnan(explain(m.astype(bool), CAM, sh, gripper_xy=g[:2], **args).end_angle)   # no angle given
    assert math.isnan(explain(m.astype(bool), CAM, sh[:, :2], gripper_xy=g, **args).end_angle)


def test_the_estimate_must_explain_the_mask_band_centreline_and_fingers():
    """vision.explain on masks drawn from known shapes: the estimate's own band explains it fully;
    a mask of another shape, a strip hidden over a stretch, a mask away from the fingers do not."""
    import cv2

    from vision.explain import explain

    sh = np.asarray(NODE2.shape, float)
    t = JOB.dlo.thickness
    w = t / CAM.metres_per_pixel(sh[50, :2])

    def mask_of(shape, lo=0.0, hi=1.0):
        m = np.zeros((CAM.height, CAM.width), np.uint8)
        px = CAM.project(np.asarray(shape)[int(lo * 100):int(hi * 100) + 1, :2])
        cv2.polylines(m, [np.round(px).astype(np.int32).reshape(-1, 1, 2)], False, 1, max(1, round(w)))
        return m.astype(bool)

    args = {"width_m": t, "gripper_xy": NODE2.gripper, "hide_m": 1.5 * t + 0.003, "tol_m": 0.5 * t + 0.002}
    own = explain(mask_of(sh), CAM, sh, **args)
    assert own.mask_explained > 0.97 and own.band_covered > 0.97 and own.iou > 0.7
    assert own.gripper_gap < 0.002 and own.end_gap < 1e-9
    other = lnode(stages.stage2(SETUP, 0.6, 0.7, 0.23, fast=False)).shape   # another bend, same fingers
    dev = er.shape_error(other, sh)
    assert dev > 0.01
    x = explain(mask_of(other), CAM, sh, **args)
    assert x.mask_explained < 0.85 and x.band_covered < 0.85, (dev, x)
    hidden = explain(mask_of(sh, 0.3, 1.0), CAM, sh, **args)                  # the tip's 30 % hidden
    assert hidden.mask_explained > 0.97 and 0.6 < hidden.band_covered < 0.8, hidden
    away = sh.copy()
    away[:, 0] += 0.05                                                           # a look-alike 5 cm off
    x = explain(mask_of(away), CAM, sh, **args)
    assert x.gripper_gap > 0.04 and x.mask_explained < 0.2
    # an estimate whose gripper end is not at the fingers
    assert explain(mask_of(sh), CAM, away, **args).end_gap == pytest.approx(0.05, abs=1e-6)
    assert not np.isfinite(explain(np.zeros((CAM.height, CAM.width), bool), CAM, sh, **args).gripper_gap)


def test_a_lookalike_or_a_decoy_never_gives_a_confident_wrong_shape(monkeypatch):
    """Strip-coloured look-alikes beside the strip (bench/perception_hard.py's faults): with the
    explain checks no frame is confident and off by more than 10 mm; without them (the control:
    the build before) one of the same frames was, so the test can fail."""
    from bench.perception_hard import perturb

    perc = Perception(None, CAM, regressor=None)
    sh = np.asarray(NODE3.shape, float)
    px = CAM.project(sh[:, :2])
    w = JOB.dlo.thickness / CAM.metres_per_pixel(sh[50, :2])
    imgs = [perturb(frame(NODE3), f, px, w, JOB.dlo.color_bgr, np.random.default_rng(s))
            for f in ("lookalike", "decoy") for s in range(6)]

    def wrong(p):
        out = []
        for im in imgs:
            e = p.process(im, NODE3, JOB)
            if e.ok and er.shape_error(e.shape, NODE3.shape) > 0.010:
                out.append(e)
        return out

    assert wrong(perc) == []
    with monkeypatch.context() as m:
        _limits_off(m)
        assert len(wrong(perc)) >= 1
    refused = perc.process(imgs[4], NODE3, JOB)
    assert not refused.ok and "of the mask" in refused.reason and refused.explained["mask_explained"] < 0.85
    assert refused.to_json()["explained"]["mask_explained"] == refused.explained["mask_explained"]


def test_a_strip_hidden_over_a_stretch_is_not_confident_and_a_clean_frame_is_explained(perc):
    est = perc.process(frame(NODE2), NODE2, JOB)
    assert est.ok and est.explained["mask_explained"] > 0.95 and est.explained["band_covered"] > 0.95
    assert "explain" in est.timings
    mid = perc.process(hide(frame(NODE2), NODE2, 0.35, 0.6), NODE2, JOB)
    assert not mid.ok and mid.reason


class CountingSegmenter:
    """A model segmenter (the strip's colour near nothing in particular) that counts its calls."""

    def __init__(self):
        self.calls = 0
        self._colour = ColorSegmenter(tuple(JOB.dlo.color_bgr))

    def segment(self, image):
        self.calls += 1
        return self._colour.segment(image)


def test_the_segmenter_runs_every_nth_frame_while_the_last_mask_tracks_the_strip():
    """segment_every=3: between the segmenter's frames the last confident mask seeds the colour
    redraw, the estimates stay as good; a refused frame, a new job or a camera gap segments again."""
    import dataclasses

    seg = CountingSegmenter()
    p = Perception(None, CAM, seg, regressor=None, segment_every=3)
    errs, tracked = [], []
    for i in range(7):                                  # the strip creeping 1 mm a frame
        sh = NODE2.shape.copy()
        sh[:, 0] += 0.001 * i
        true = LabelNode(2, NODE2.k, NODE2.s0, NODE2.Ltilde, 0.0, list(sh[0]), list(sh[-1]), sh)
        e = p.process(frame(true, seed=i), true, JOB)
        assert e.ok, (i, e.reason)
        errs.append(er.shape_error(e.shape, sh))
        tracked.append("tracked" in e.timings)
    assert seg.calls == 3 and tracked == [False, True, True, False, True, True, False], tracked
    assert max(errs) < 1.5e-3, errs
    bad(p.process(np.zeros((480, 640, 3), np.uint8), NODE2, JOB), "empty")   # tracking a frame it could not see
    n = seg.calls
    assert p.process(frame(NODE2), NODE2, JOB).ok and seg.calls == n + 1      # refused: the segmenter again
    other = dataclasses.replace(JOB, dlo=dataclasses.replace(JOB.dlo, name="another strip"))
    p.process(frame(NODE2), NODE2, other)
    assert seg.calls == n + 2                                                 # a new job: segment
    from drivers.camera import Frame

    assert "tracked" in p.process(Frame(image=frame(NODE2), t=1.0, index=1), NODE2, other).timings
    late = p.process(Frame(image=frame(NODE2), t=1.5, index=2), NODE2, other)  # 0.5 s later: segment
    assert "tracked" not in late.timings and late.ok and seg.calls == n + 3
    every = Perception(None, CAM, CountingSegmenter(), regressor=None)
    for _ in range(3):
        every.process(frame(NODE2), NODE2, JOB)
    assert every._segmenter.calls == 3                                        # the default: every frame


def test_the_strips_rest_curvature_reaches_the_fit(monkeypatch):
    from vision import characterize as ch
    p = Perception(None, CAM, regressor=None)
    seen = []
    real = ch.characterize

    def spy(obs, node, ctx, *a, **kw):
        seen.append(ctx.kappa0)
        return real(obs, node, ctx, *a, **kw)
    monkeypatch.setattr(ch, "characterize", spy)
    img = frame(NODE2)
    p.process(img, NODE2, JOB)
    p.set_rest_curvature(0.65)
    est = p.process(img, NODE2, JOB)
    p.set_rest_curvature(float("nan"))          # an unmeasured curl is a straight strip
    p.process(img, NODE2, JOB)
    assert seen == [0.0, 0.65, 0.0]
    # a straight strip's frame seen as slightly curled: the tip stays where it is (no flat prior pull)
    assert est.reason == "" and est.errors["shape"] < 1.5e-3
