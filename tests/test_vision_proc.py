"""cell/vision_proc.py: perception in its own process (real-time runs) gives what the in-process
call gives, is warm before the first frame, and reports a bad models folder at start."""
import time

import numpy as np
import pytest

from cell.vision_proc import VisionProcess
from drivers.camera import Frame
from planning import stages
from planning.frames import CellGeometry
from planning.job import load_job
from vision import shape_dataset as sd
from vision.pipeline import Perception

JOB = load_job("config/jobs/default.yaml")
SETUP = stages.Setup(JOB, CellGeometry())
NODE = stages.nodes_from_batch(SETUP, stages.stage2(SETUP, 0.9, 0.5, 0.26, fast=False))[0]
CAM = sd.dataset_camera([(JOB, NODE)])


@pytest.fixture(scope="module")
def proc():
    vp = VisionProcess("models", CAM, threads=1)
    yield vp
    vp.close()


def test_child_matches_the_in_process_call_and_is_warm(proc):
    img = sd.render(CAM, JOB, NODE, np.random.default_rng(3))[0]
    fr = Frame(image=img, t=1.0, index=7)
    local = Perception("models", CAM, threads=1).process(fr, NODE, JOB)
    t0 = time.perf_counter()
    remote = proc.process(fr, NODE, JOB)
    first = time.perf_counter() - t0
    assert remote.confidence == pytest.approx(local.confidence)
    assert remote.reason == local.reason
    np.testing.assert_allclose(remote.shape, local.shape, atol=1e-9)
    # the networks were warmed before the constructor returned: the first frame costs what the
    # next ones do, not the seconds of the lazy set-up
    t0 = time.perf_counter()
    proc.process(fr, NODE, JOB)
    second = time.perf_counter() - t0
    assert first < 3 * second + 0.5, (first, second)


def test_an_error_in_the_child_is_raised_in_the_parent_and_the_child_lives_on(proc):
    fr = Frame(image=np.zeros((CAM.height, CAM.width, 3), np.uint8), t=1.0, index=1)
    with pytest.raises(RuntimeError):
        proc.process(fr, None, JOB)        # perception needs a planned node to compare with
    img = sd.render(CAM, JOB, NODE, np.random.default_rng(4))[0]
    assert proc.process(Frame(image=img, t=2.0, index=2), NODE, JOB).confidence > 0.5


def test_a_bad_models_folder_fails_at_start_with_the_reason(tmp_path):
    (tmp_path / "regressor.pt").write_bytes(b"\x00garbage" * 100)
    with pytest.raises(RuntimeError, match="vision process: .*regressor"):
        VisionProcess(tmp_path, CAM, threads=1, ready_timeout=120.0)


def test_the_child_takes_the_appearance_learned_in_the_parent(proc):
    """At LOAD the parent learns the strip's appearance (vision/adapt_load.py); the child's
    perception then segments a food the models never saw with it."""
    import dataclasses

    from drivers.sim.render import SceneRenderer
    from vision.adapt import learn

    green = dataclasses.replace(JOB.dlo, color_bgr=(60, 125, 45))
    r = SceneRenderer(CAM, green, tray=(JOB.surface.height, (-1.0, 1.0)), rng=np.random.default_rng(5))
    imgs = [r.render(NODE.shape, NODE.gripper, np.random.default_rng(s))[0] for s in (10, 11, 12)]
    model = learn(imgs[:2], [NODE.shape] * 2, CAM, JOB.dlo, grippers=[NODE.gripper] * 2)
    assert model.ok, model.note
    fr = Frame(image=imgs[2], t=3.0, index=3)
    before = proc.process(fr, NODE, JOB)
    with pytest.raises(RuntimeError, match="schema"):
        proc.set_appearance({"schema": 99})       # a bad model leaves the child as it was
    proc.set_appearance(model.to_dict())
    after = proc.process(fr, NODE, JOB)
    assert not before.ok and after.ok, (before.reason, after.reason)
    assert after.timings.get("adapted") == 1.0 and after.errors["shape"] < 0.003


def test_the_child_perceives_with_the_rest_curvature_set_in_the_parent(proc):
    img = sd.render(CAM, JOB, NODE, np.random.default_rng(4))[0]
    fr = Frame(image=img, t=2.0, index=9)
    local = Perception("models", CAM, threads=1)
    local.set_rest_curvature(1.2)
    proc.set_rest_curvature(1.2)
    try:
        want, got = local.process(fr, NODE, JOB), proc.process(fr, NODE, JOB)
    finally:
        proc.set_rest_curvature(0.0)
    np.testing.assert_allclose(got.shape, want.shape, atol=1e-9)
    assert got.confidence == pytest.approx(want.confidence)
    local.set_rest_curvature(0.0)        # the curvature changes the estimate: the child did take it
    assert np.abs(local.process(fr, NODE, JOB).shape - got.shape).max() > 1e-7
