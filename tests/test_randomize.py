"""Domain randomisation: seeded specs, a held-out split disjoint from training, valid rendered images."""
from __future__ import annotations

import json
import math

import numpy as np
import pytest

from planning.validate import ConfigError
from vision import frame_dataset as fd
from vision import randomize as rz


def test_a_seed_gives_the_same_scene_and_other_seeds_and_splits_other_scenes():
    for seed in (0, 1, 12345):
        for split in rz.SPLITS:
            assert rz.draw_scene(seed, split) == rz.draw_scene(seed, split)
    specs = [rz.draw_scene(s, "train").to_dict() for s in range(20)]
    assert len({json.dumps(d, sort_keys=True) for d in specs}) == 20
    assert rz.draw_scene(3, "train").to_dict() != {**rz.draw_scene(3, "holdout").to_dict(), "split": "train"}


def _overlap(a, b) -> bool:
    return any(lo1 < hi2 and lo2 < hi1 for lo1, hi1 in a for lo2, hi2 in b)


def test_holdout_families_and_colours_are_never_drawn_in_training():
    tr, ho = rz.families("train"), rz.families("holdout")
    for key in ("texture", "background", "tray"):
        assert not set(tr[key]) & set(ho[key]), key
    assert not _overlap(tr["hue_bands"], ho["hue_bands"])
    seen = {"texture": set(), "background": set(), "tray": set()}
    for seed in range(400):
        s = rz.draw_scene(seed, "train", profile_bgr=(80, 140, 250))
        seen["texture"].add(s.food.texture)
        seen["background"].add(s.background)
        seen["tray"].add(s.tray)
        if not s.food.from_profile:
            assert rz.in_bands(rz.hue_of_bgr(s.food.color_bgr), rz.TRAIN_HUE_BANDS)
        h = rz.draw_scene(seed, "holdout")
        assert h.food.texture in ho["texture"] and h.background in ho["background"] and h.tray in ho["tray"]
        assert not h.food.from_profile
        assert rz.in_bands(rz.hue_of_bgr(h.food.color_bgr), rz.HOLDOUT_HUE_BANDS)
    # training draws every one of its families (and so none of the held-out ones)
    assert seen == {"texture": set(tr["texture"]), "background": set(tr["background"]), "tray": set(tr["tray"])}


def test_camera_light_and_optics_stay_in_the_issue_ranges():
    kinds = set()
    for seed in range(300):
        s = rz.draw_scene(seed, "train")
        c = s.camera
        assert 0.3 <= c.min_distance <= 1.0 and 500 <= c.fx_640 <= 1000
        for a in (c.elevation, c.azimuth, c.roll):
            assert abs(a) <= math.radians(15.0) + 1e-12
        assert 0 <= s.optics.blur_sigma <= 2.0 and 0.5 <= s.optics.noise_sigma <= 8.0
        assert s.optics.jpeg_quality == 0 or 30 <= s.optics.jpeg_quality <= 95
        kinds.add(s.light.kind)
        if s.light.kind == "low":
            assert s.light.gain[1] <= 0.6
    assert kinds == set(rz.LIGHTS)


def test_bad_split_is_a_config_error():
    with pytest.raises(ConfigError, match="split"):
        rz.draw_scene(0, "test")


def test_scene_camera_frames_the_region_from_at_least_its_distance():
    region = (-0.1, 0.1, -0.03, 0.2)
    centre = np.array([[0.0, 0.085]])
    for seed in range(30):
        spec = rz.draw_scene(seed, "train").camera
        cam = rz.scene_camera(spec, region, 640, 480)
        assert cam.K[0, 0] == pytest.approx(spec.fx_640)
        assert float(cam.depth(centre)[0]) >= spec.min_distance * math.cos(math.radians(15)) ** 2 - 1e-9
        u, v = cam.project(centre)[0]
        assert 0 <= u < 640 and 0 <= v < 480            # the region's centre is in view
    # roll turns the image of a horizontal line by the roll angle (distortion off)
    import dataclasses
    spec = dataclasses.replace(rz.draw_scene(0, "train").camera, roll=math.radians(10), azimuth=0.0,
                               elevation=0.0, dist=(0.0,) * 5, side=1)
    cam = rz.scene_camera(spec, region, 640, 480)
    a, b = cam.project(np.array([[-0.05, 0.085], [0.05, 0.085]]))
    assert abs(math.degrees(math.atan2(b[1] - a[1], b[0] - a[0]))) == pytest.approx(10.0, abs=0.5)


@pytest.mark.parametrize("family", rz.TRAIN_TEXTURES + rz.HOLDOUT_TEXTURES)
def test_every_texture_family_renders_a_valid_image_with_the_strip_in_its_mask(family):
    import dataclasses

    profiles = fd.food_profiles()
    seed = 7
    split = "train" if family in rz.TRAIN_TEXTURES else "holdout"
    spec = rz.draw_scene(seed, split)
    spec = dataclasses.replace(spec, food=dataclasses.replace(spec.food, texture=family, thickness_scale=2.0,
                                                              amount=0.8))
    frames = [fd.render_frame(np.random.default_rng(seed), profiles, size=(320, 240), stage=2,
                              scene_spec=spec) for _ in range(2)]
    a, b = frames
    assert a.image.dtype == np.uint8 and a.image.shape == (240, 320, 3)
    np.testing.assert_array_equal(a.image, b.image)      # deterministic for a seed
    assert len(a.masks) == 1 and a.masks[0].sum() >= 15
    assert a.info["texture"] == family and a.info["scene_split"] == split
    m = a.masks[0]
    # the pattern paints the strip: inside the mask the image differs from the bare scene's colour spread
    assert float(a.image[m].std()) > 0.0
    # holes leave the label; whatever family, most of the strip stays one connected piece
    import cv2
    _, _, stats, _ = cv2.connectedComponentsWithStats(m.astype(np.uint8))
    assert stats[1:, cv2.CC_STAT_AREA].max() >= 0.8 * m.sum()


def test_randomised_frame_and_shape_sets_keep_the_folder_contracts(tmp_path):
    from vision import shape_dataset as sd

    meta = fd.generate(tmp_path / "fr", 6, seed=2, randomize="train", p_plain=0.3, progress=False)
    assert meta["randomize"] == "train"
    recs = [json.loads(x) for x in (tmp_path / "fr" / "frames.jsonl").read_text().splitlines()]
    assert len(recs) == 6 and {r["split"] for r in recs} <= {"train", "val"}
    assert all(r.get("texture", rz.TRAIN_TEXTURES[0]) in rz.TRAIN_TEXTURES for r in recs)
    for r in recs:     # the YOLO labels parse
        fd.read_label_file(tmp_path / "fr" / r["image"].replace("images", "labels").replace(".png", ".txt"))
    sd.generate_shapes(tmp_path / "sh", 3, seed=5, quiet=True, randomize="holdout", width=320, height=240)
    labels = sd.read_labels(tmp_path / "sh")
    keys = {"image", "L", "k", "s0", "Ltilde", "l", "base", "shape", "stage", "gripper"}
    for d in labels:
        assert keys <= set(d) and len(d["shape"]) == 101
        assert d["scene"]["texture"] in rz.HOLDOUT_TEXTURES and d["strip_px"] > 0
    assert (tmp_path / "sh" / "camera.yaml").is_file()
    with pytest.raises(ConfigError, match="clean"):
        sd.generate_shapes(tmp_path / "bad", 2, randomize="holdout", clean=True, quiet=True)


def test_dataset_cli_rejects_a_bad_p_plain(tmp_path):
    from cell.cli import main as cli

    assert cli(["dataset", "frames", "--out", str(tmp_path / "x"), "--n", "2", "--randomize", "train",
                "--p-plain", "2"]) == 2


def test_the_regressor_fine_tune_recipe_runs_in_small_form_on_randomised_skeletons(tmp_path):
    """The CPU recipe end to end, tiny: randomised skeleton set -> fine-tune from the shipped regressor."""
    from cell.cli import main as cli
    from vision import regressor as rg
    from vision import shape_dataset as sd

    meta = sd.generate_skeleton(tmp_path / "skel", 4, seed=4, quiet=True, randomize="train")
    assert meta["randomize"] == "train" and meta["n"] >= 2
    out = tmp_path / "reg.pt"
    assert cli(["train", "regressor", str(tmp_path / "skel"), "--val", str(tmp_path / "skel"), "--epochs", "1",
                "--batch", "2", "--threads", "1", "--lr", "1e-4", "--init", "models/regressor.pt",
                "--out", str(out), "--work", str(tmp_path / "work"), "--quiet"]) == 0
    reg = rg.load(out)
    assert reg.meta["init"].endswith("regressor.pt") and reg.arch == "resnet18s"
    with pytest.raises(ConfigError, match="source render"):
        sd.generate_skeleton(tmp_path / "bad", 2, randomize="train", source="analytic", quiet=True)


def test_heldout_bench_figures_count_usable_frames_and_confident_frames_over_10_mm():
    import importlib.util
    from pathlib import Path

    path = Path(__file__).resolve().parents[1] / "bench" / "perception_heldout.py"
    spec = importlib.util.spec_from_file_location("perception_heldout", path)
    bench = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(bench)

    def rec(conf, shape_m, reason=""):
        return {"confidence": conf, "reason": reason, "refined": {"shape": shape_m, "tangent": 0.01}}

    recs = [rec(0.9, 0.001), rec(0.6, 0.012), rec(0.2, 0.5, "no strip in view"),
            rec(0.1, float("nan"), "mask 25 mm thick, the strip 8 mm; centreline 0.3 m long")]
    f = bench.figures(recs)
    assert f["frames"] == 4 and f["usable"] == 2 and f["usable_pct"] == 50.0
    assert f["confident_over_10mm"] == 1 and f["shape_mm_mean"] == pytest.approx(6.5)
    assert f["reasons"] == {"no strip in view": 1, "mask": 1, "centreline": 1}
    assert bench.figures([])["usable"] == 0 and bench.figures([])["shape_mm_mean"] is None
