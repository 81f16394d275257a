"""Datasets 1 and 2: valid planner nodes on the grid, the DESIGN §6 folder format."""
import json
import math

import cv2
import numpy as np
import pytest

from cell.cli import main as cli
from drivers.camera_model import PinholeCamera, looking_at_plane
from planning import stability
from vision import shape_dataset as sd

KEYS = {"image", "L", "k", "s0", "Ltilde", "l", "base", "shape", "stage", "gripper"}


@pytest.fixture(scope="module")
def nodes():
    return sd.sample_nodes(sd.default_jobs(), 60, np.random.default_rng(0))


def test_nodes_are_valid_and_on_the_grid(nodes):
    stages_seen = {n.stage for _, n in nodes}
    assert stages_seen == {1, 2, 3}
    for job, n in nodes:
        L, Lf = job.dlo.length, job.dlo.free_length
        if n.stage == 1:
            assert n.k == 0.0 and np.allclose(n.shape[:, 2], math.pi / 2)
            continue
        assert n.k / 0.005 == pytest.approx(round(n.k / 0.005), abs=1e-6)
        assert n.Ltilde / (0.02 * L) == pytest.approx(round(n.Ltilde / (0.02 * L)), abs=1e-6)
        susp = Lf - (n.l if n.stage == 3 else 0.0)
        # independent check of stability: the Jacobi conjugate point lies beyond the arc
        assert susp < stability.conjugate_ratio(n.k)[0] * n.Ltilde
        assert n.shape[:, 1].min() >= job.surface.height - 1e-4        # no penetration
        if n.stage == 2:
            d = (n.base[2] - math.pi / 2) / math.radians(2.0)
            assert d == pytest.approx(round(d), abs=1e-6)
        else:
            assert n.l / (0.05 * L) == pytest.approx(round(n.l / (0.05 * L)), abs=1e-6)


def test_regression_targets_are_relative_to_the_base(nodes):
    for job, n in nodes:
        t = sd.regression_targets(n, job.dlo.free_length)
        arc = job.dlo.free_length - (n.l if n.stage == 3 else 0.0)
        assert t["q"] == pytest.approx(arc / n.Ltilde)
        if n.stage != 1:
            assert t["p"] == pytest.approx(0.25 if job.direction == "right" else 0.75)


def check_folder(out, n, kind):
    cam = PinholeCamera.from_yaml(out / "camera.yaml")
    labels = [json.loads(x) for x in (out / "labels.jsonl").read_text().splitlines()]
    assert len(labels) == n
    for d in labels:
        assert KEYS <= set(d)
        sh = np.asarray(d["shape"])
        assert sh.shape == (101, 3)
        assert np.allclose(sh[0], d["base"], atol=1e-6) and np.allclose(sh[-1], d["gripper"], atol=1e-6)
        img = cv2.imread(str(out / d["image"]), cv2.IMREAD_UNCHANGED)
        assert img is not None
        if kind == "shapes":
            assert img.shape == (cam.height, cam.width, 3)
        else:
            assert img.shape == (64, 64) and img.max() > 100
    assert json.loads((out / "meta.json").read_text())["kind"] == kind


def test_shapes_dataset_folder_format(tmp_path):
    out = tmp_path / "shapes"
    assert cli(["dataset", "shapes", str(out), "--n", "5", "--seed", "3", "--quiet"]) == 0
    check_folder(out, 5, "shapes")
    assert cli(["dataset", "shapes", str(out), "--n", "5", "--quiet"]) == 2      # exists: refuse


@pytest.mark.parametrize("source", ["render", "analytic"])
def test_skeleton_dataset_folder_format(tmp_path, source):
    out = tmp_path / source
    assert cli(["dataset", "skeleton", str(out), "--n", "6", "--source", source, "--quiet"]) == 0
    check_folder(out, 6, "skeleton")


def test_rendered_and_analytic_skeletons_agree(nodes):
    from vision.skeleton_image import ImageSpec

    cam = sd.dataset_camera(nodes)
    for i, (job, n) in enumerate(nodes[:8]):
        _, mask = sd.render(cam, job, n, np.random.default_rng(i), image=False)
        a = sd.skeleton_from_mask(mask, cam, job, n, ImageSpec())
        b = sd.analytic_skeleton(job, n, ImageSpec(), np.random.default_rng(i), (0, 0), 0, 0)
        assert np.abs(a - b).sum() / b.sum() < 0.2


def test_bad_arguments_exit_2(tmp_path):
    assert cli(["dataset", "shapes", str(tmp_path / "x"), "--n", "0"]) == 2
    assert cli(["dataset", "skeleton", str(tmp_path / "y"), "--size", "8"]) == 2


def test_fallback_drawing_depends_on_its_generator_alone(nodes):
    """The plain drawing (no renderer) draws its noise from the caller's generator: the same seed gives
    the same image whatever drew from OpenCV's process-wide RNG in between, another seed another one."""
    job, node = nodes[0]
    cam = looking_at_plane((-0.2, 0.2, -0.02, 0.3), width=160, height=120)
    draw = lambda seed: sd._fallback_render(cam, np.asarray(node.shape), job.dlo, np.asarray(node.gripper),
                                            np.random.default_rng(seed), job.surface.height)[0]
    a = draw(3)
    cv2.randn(np.zeros((64, 64), np.int16), 0, 50)     # another OpenCV user in the same process
    assert np.array_equal(a, draw(3))
    assert not np.array_equal(a, draw(4))
