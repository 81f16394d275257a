"""Perception against the simulator's truth: frames from a dry run where the segmenter's box
cut an end off the strip, and rendered frames with the same defect.

YOLOv8-seg crops every instance mask to its predicted box, so a box a little short of the strip
cuts the tip (or the gripper end) off straight; the fit then read the strip as starting
centimetres up: a lifted tip in stage II, a tip 8-10 mm along the tray in stage III (8-16 mm
shape error at high confidence, false recoveries). The pipeline regrows cut ends with the
mask's own colour (vision.pipeline.complete_cut_mask); a centreline that reaches the fingers
but is short is matched from its true place on the strip (vision.characterize.tip_gap).

Late in stage III (demo3.mcap, l >= 87 mm of 180 mm laid) the strip rises from the tray in a
tight hook that curls back, next to a pink look-alike line of the scene's clutter: YOLO's mask
lost the hook's return arm (inside its box) and took in the line, the medial axis ran through
the line, and every frame to the release read 20-75 mm off (confidence 0) or, just before,
3 mm off at confidence 0.82. The mask is now redrawn with the strip's own colour, seeded by
the network's mask (complete_cut_mask): the look-alike drops out, the arm comes back.

In campaign 018 (s018.mcap, a white bass fillet, stage II from t = 13.9 s) the tip rolls up to a
thin pink clutter line on the tray. YOLO's instance holds the line and only a thin band of the
strip (its box cutting the gripper end off), so the line is most of the mask's eroded core: its
colour was taken for the strip's, the strip itself dropped as the look-alike, the mask kept as
it was and the medial axis bridged into the line (38-42 mm off, confidence 0, a recovery). Where
the mask holds two colours the one nearer the job's strip colour is the strip (_strip_mode).
"""
import json
from pathlib import Path

import cv2
import numpy as np
import pytest

from drivers.camera import Frame
from drivers.camera_model import PinholeCamera
from planning import stages
from planning.frames import CellGeometry
from planning.job import job_from_dict, load_job
from planning.stages import PlanNode
from vision import characterize as ch
from vision import errors as er
from vision import shape_dataset as sd
from vision.pipeline import CONF_OK, ColorSegmenter, Perception, SegResult, complete_cut_mask
from vision.shape_dataset import LabelNode

DATA = Path(__file__).parent / "data" / "pipeline_truth"
MODELS = Path(__file__).resolve().parents[1] / "models"
TOL = 2.5e-3   # m, mean point distance to the true strip


def measured_or_doubtful(est, truth, tol=TOL):
    """The contract: a confident estimate is right; a wrong one is not confident and says why."""
    err = er.shape_error(est.shape, truth)
    if est.confidence >= CONF_OK:
        assert err < tol, f"confident ({est.confidence:.2f}) but {err * 1e3:.1f} mm from the truth"
    else:
        assert est.reason, "a low-confidence estimate must give its reason"
    return err


# ------------------------------------------------------------------ logged frames (real models)
def _logged(meta_path: Path, what: str):
    """(Perception, job, frames) of a logged-session case file."""
    if not (MODELS / "segmenter.pt").is_file() or not (MODELS / "regressor.pt").is_file():
        pytest.skip("models/segmenter.pt or regressor.pt absent")
    meta = json.loads(meta_path.read_text())
    cam = PinholeCamera.from_dict(meta["camera_model"], "camera_model")
    return Perception(MODELS, cam, threads=1), job_from_dict(meta["job"], what), meta["frames"]


def _perceive(perc, job, frames, name: str):
    """(frame record, estimate, its shape error against the truth, truth) of one logged frame."""
    f = next(x for x in frames if x["image"] == name)
    img = cv2.imread(str(DATA / f["image"]), cv2.IMREAD_COLOR)
    truth = np.asarray(f["truth"], float)
    est = perc.process(Frame(image=img, t=f.get("t", 0.0), index=f["frame"]), PlanNode.from_json(f["node"]), job)
    return f, est, measured_or_doubtful(est, truth), truth


@pytest.fixture(scope="module")
def session():
    return _logged(DATA / "frames.json", "session job")


def _frames():
    return [f["image"] for f in json.loads((DATA / "frames.json").read_text())["frames"]]


@pytest.mark.parametrize("name", _frames())
def test_logged_frame_matches_the_truth(session, name):
    f, est, err, truth = _perceive(*session, name)
    if not f.get("measurable", True):
        # the segmenter these frames were logged with saw no strip there and the colour fallback only
        # the look-alike: doubted, with why. A better segmenter may measure the frame; it must never
        # read it confidently wrong (the contract)
        measured_or_doubtful(est, truth)
        return
    # these frames can be measured: the fix must measure them, not only doubt them
    assert est.confidence >= CONF_OK and err < TOL, (f["note"], err, est.reason)
    assert abs(est.shape[0, 0] - truth[0, 0]) < 3e-3          # the tip where it lies
    assert est.stage == f["node"]["stage"]


S018 = DATA / "s018.json"


@pytest.fixture(scope="module")
def s018_session():
    return _logged(S018, "s018 job")


@pytest.mark.parametrize("name", [f["image"] for f in json.loads(S018.read_text())["frames"]])
def test_a_clutter_line_at_the_tip_is_not_taken_for_the_strip(s018_session, name):
    """The mask holds more of the pink line than of the white strip: the strip's colour tells them apart."""
    f, est, err, truth = _perceive(*s018_session, name)
    assert est.confidence >= CONF_OK and not est.reason and err < 1.5e-3, (f["note"], err, est.reason)
    assert abs(est.shape[0, 0] - truth[0, 0]) < 3e-3 and abs(est.shape[0, 1] - truth[0, 1]) < 3e-3
    # the tip has rolled down onto the tray: the end of stage II, read (as the clean frames before
    # it were) as stage II or as stage III with nothing laid yet
    assert est.stage == 2 or (est.stage == 3 and est.l < 2e-3), (est.stage, est.l)


# ------------------------------------------------------------------ rendered frames (mock renderer)
JOB = load_job("config/jobs/default.yaml")
SETUP = stages.Setup(JOB, CellGeometry())


def lnode(batch):
    n = stages.nodes_from_batch(SETUP, batch)[0]
    return LabelNode(n.stage, n.k, n.s0, n.Ltilde, n.l, n.base, n.gripper, n.shape)


NODE2 = lnode(stages.stage2(SETUP, 0.9, 0.5, 0.26, fast=False))
NODE3 = lnode(stages.stage3(SETUP, 0.05, 0.7, 0.2, fast=False))
CAM = sd.dataset_camera([(JOB, NODE2), (JOB, NODE3)])


class BoxCutSegmenter:
    """A model-like segmenter whose mask is cropped to a box short of one end (ultralytics' crop_mask)."""

    def __init__(self, node, end: str, cut_m: float):
        self.node, self.end, self.cut_m = node, end, cut_m
        self.colour = ColorSegmenter(tuple(JOB.dlo.color_bgr))

    def segment(self, image):
        seg = self.colour.segment(image)
        sh = np.asarray(self.node.shape, float)
        i = round(self.cut_m / JOB.dlo.free_length * 100)
        keep_pts = sh[i:] if self.end == "tip" else sh[:101 - i]
        px = CAM.project(keep_pts[:, :2])
        x0, y0 = np.floor(px.min(0)).astype(int)
        x1, y1 = np.ceil(px.max(0)).astype(int) + 1
        m = np.zeros_like(seg.mask)
        m[y0:y1, x0:x1] = seg.mask[y0:y1, x0:x1]
        ys, xs = np.nonzero(m)
        return SegResult(m, (int(xs.min()), int(ys.min()), int(xs.max()) + 1, int(ys.max()) + 1), 0.9, 1)


@pytest.mark.parametrize("node,end", [(NODE2, "tip"), (NODE3, "tip"), (NODE3, "gripper")],
                         ids=["stage2-tip", "stage3-tip", "stage3-gripper"])
def test_an_end_cut_off_by_the_detection_box_is_regrown(node, end):
    img = sd.render(CAM, JOB, node, np.random.default_rng(3))[0]
    seg = BoxCutSegmenter(node, end, 0.015)
    cut = seg.segment(img).mask
    grown, added = complete_cut_mask(img, cut, 0.2 * JOB.dlo.free_length / CAM.metres_per_pixel(node.shape[50, :2]))
    full = ColorSegmenter(tuple(JOB.dlo.color_bgr)).segment(img).mask
    assert added > 0 and grown.sum() > 0.9 * full.sum()
    assert (grown & ~cv2.dilate(full.astype(np.uint8), np.ones((5, 5), np.uint8)).astype(bool)).sum() == 0
    est = Perception(None, CAM, seg, regressor=None).process(img, node, JOB)
    assert est.confidence >= CONF_OK and not est.reason
    assert er.shape_error(est.shape, node.shape) < 1.5e-3
    assert est.stage == node.stage


def test_look_alike_clutter_inside_the_box_is_not_added():
    img = sd.render(CAM, JOB, NODE3, np.random.default_rng(4))[0]
    seg = BoxCutSegmenter(NODE3, "tip", 0.0)
    m = seg.segment(img).mask
    ys, xs = np.nonzero(m)
    # a disc of the strip's colour away from the strip, inside and outside the mask's box
    c_in = (int(xs.min()) + 4, int(ys.min()) + 4)
    out = img.copy()
    cv2.circle(out, c_in, 3, tuple(int(v) for v in JOB.dlo.color_bgr), -1)
    grown, _ = complete_cut_mask(out, m, 40)
    assert not grown[c_in[1], c_in[0]] or m[c_in[1], c_in[0]]


def test_a_short_centreline_at_the_fingers_lacks_its_tip():
    ctx = ch.Context(L_f=JOB.dlo.free_length, thickness=JOB.dlo.thickness)
    sh = np.asarray(NODE2.shape, float)
    seen = sh[10:, :2]                       # 18 mm missing at the tip, the end at the fingers
    gap = ch.tip_gap(seen, ctx.L_f, NODE2.gripper, ctx.finger_reach)
    assert abs(gap - 0.1 * ctx.L_f) < 2e-3
    assert ch.tip_gap(sh[:85, :2], ctx.L_f, NODE2.gripper, ctx.finger_reach) == 0.0   # fingers hide it
    res = ch.characterize(seen, NODE2, ctx, regressor=None)
    assert res.stage == 2 and er.shape_error(res.shape, sh) < 1.5e-3


def test_a_look_alike_in_the_instance_drops_out_and_a_lost_arm_comes_back():
    """The late stage III failure on a render: the instance holds a lighter look-alike line joined
    by a neck, and misses a stretch of the lifted arm inside its box."""
    img = sd.render(CAM, JOB, NODE3, np.random.default_rng(5))[0].copy()
    full = ColorSegmenter(tuple(JOB.dlo.color_bgr)).segment(img).mask
    sh = np.asarray(NODE3.shape, float)
    px = CAM.project(sh[:, :2])
    # a pink line (the strip's colour, lighter) beside the gripper end, drawn into the image
    a = px[-1] + (25, 10)
    b = a + (15, -45)
    cv2.line(img, tuple(int(v) for v in a), tuple(int(v) for v in b), (110, 112, 185), 5)
    line = np.zeros(full.shape, np.uint8)
    cv2.line(line, tuple(int(v) for v in a), tuple(int(v) for v in b), 1, 5)
    neck = np.zeros(full.shape, np.uint8)
    cv2.line(neck, tuple(int(v) for v in px[-1]), tuple(int(v) for v in a), 1, 2)
    lost = np.zeros(full.shape, np.uint8)
    cv2.polylines(lost, [np.round(px[70:90]).astype(np.int32)], False, 1, 15)
    seg = (full & ~lost.astype(bool)) | line.astype(bool) | neck.astype(bool)
    grown, added = complete_cut_mask(img, seg, 0.2 * JOB.dlo.free_length / CAM.metres_per_pixel(sh[50, :2]))
    assert added > 0.8 * (full & lost.astype(bool)).sum()          # the arm is back
    assert (grown & line.astype(bool)).sum() == 0                    # the look-alike is out
    assert grown.sum() > 0.9 * full.sum()
