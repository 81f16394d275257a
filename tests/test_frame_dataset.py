"""Camera-like frame dataset: stage shapes, YOLO polygon labels, real-frame merging, rendered frames."""
from __future__ import annotations

import argparse
import json

import cv2
import numpy as np
import pytest
import yaml
from hypothesis import given, settings
from hypothesis import strategies as st

from planning.validate import ConfigError
from vision import frame_dataset as fd


def iou(a, b) -> float:
    return float((a & b).sum() / max(1, (a | b).sum()))


@settings(max_examples=60, deadline=None)
@given(seed=st.integers(0, 2 ** 32 - 1), stage=st.integers(1, 3), direction=st.sampled_from(["right", "left"]),
       Lf=st.floats(0.1, 0.3))
def test_stage_shapes_are_inextensible_and_stay_above_the_tray(seed, stage, direction, Lf):
    sh = fd.sample_strip_shape(np.random.default_rng(seed), Lf, x_tip=0.01, stage=stage, direction=direction)
    xy = sh.xyphi[:, :2]
    assert sh.xyphi.shape == (101, 3) and sh.stage == stage
    length = np.linalg.norm(np.diff(xy, axis=0), axis=1).sum()
    assert length == pytest.approx(Lf, rel=0.01)          # chords slightly under the arclength
    assert xy[:, 1].min() > -1e-3
    np.testing.assert_allclose(sh.gripper, sh.xyphi[-1])
    if stage in (2, 3):
        assert xy[0] == pytest.approx((0.01, 0.0), abs=1e-9)  # the tip touches the tray at x_tip
    if stage == 3:   # the flat tail lies on the tray, pointing away from the laying direction
        assert sh.xyphi[1, 1] == 0.0
        assert np.cos(sh.xyphi[0, 2]) == pytest.approx(1.0 if direction == "right" else -1.0)
    # tangents agree with the chords (the shape is a curve with the stated angles)
    chords = np.arctan2(np.diff(xy[:, 1]), np.diff(xy[:, 0]))
    mid = 0.5 * (sh.xyphi[:-1, 2] + sh.xyphi[1:, 2])
    assert np.abs(np.angle(np.exp(1j * (chords - mid)))).max() < 0.1


@settings(max_examples=40, deadline=None)
@given(seed=st.integers(0, 2 ** 16), thick=st.integers(3, 12))
def test_polygon_labels_round_trip_to_the_mask(seed, thick):
    rng = np.random.default_rng(seed)
    w, h = 320, 240
    # a curve that does not cross itself (a polygon has no holes): x increases, y wanders
    pts = np.column_stack([np.linspace(40, 280, 8), 120 + np.cumsum(rng.normal(0, 15, 8))])
    mask = np.zeros((h, w), np.uint8)
    cv2.polylines(mask, [pts.astype(np.int32)], False, 1, thick)
    mask = mask.astype(bool)
    lines = fd.frame_labels([mask], w, h)
    assert len(lines) == 1 and lines[0].startswith("0 ")
    path = _write(lines)
    back = fd.polygons_to_mask(fd.read_label_file(path), w, h)
    assert iou(back, mask) > 0.8


def _write(lines, tmp=None):
    import tempfile
    from pathlib import Path

    p = Path(tempfile.mkdtemp()) / "l.txt"
    p.write_text("\n".join(lines) + "\n")
    return p


def test_split_mask_becomes_one_instance():
    mask = np.zeros((240, 320), bool)
    mask[40:120, 100:108] = True     # the strip cut in two by a finger
    mask[130:200, 100:108] = True
    lines = fd.frame_labels([mask], 320, 240)
    assert len(lines) == 1
    back = fd.polygons_to_mask(fd.read_label_file(_write(lines)), 320, 240)
    assert iou(back, mask) > 0.85


@pytest.mark.parametrize("line,msg", [("1 0.1 0.1 0.2 0.2 0.3 0.1", "class 1"),
                                      ("0 0.1 0.1 0.2 0.2 0.3", ">= 3 x y pairs"),
                                      ("0 0.1 0.1 0.2 1.4 0.3 0.1", r"\[0, 1\]"),
                                      ("0 a b c d e f", "not numbers")])
def test_bad_label_lines_name_the_file_and_line(tmp_path, line, msg):
    p = tmp_path / "x.txt"
    p.write_text("0 0.1 0.1 0.2 0.2 0.3 0.1\n" + line + "\n")
    with pytest.raises(ConfigError, match=f"x.txt:2: .*{msg}"):
        fd.read_label_file(p)


def _real_folder(root, n=5):
    (root / "images").mkdir(parents=True)
    (root / "labels").mkdir()
    for i in range(n):
        cv2.imwrite(str(root / "images" / f"lab{i}.jpg"), np.full((48, 64, 3), 30 * i, np.uint8))
        (root / "labels" / f"lab{i}.txt").write_text("0 0.1 0.1 0.5 0.1 0.5 0.9\n" if i else "")
    return root


def test_real_frames_merge_into_the_splits(tmp_path):
    real = _real_folder(tmp_path / "real")
    out = tmp_path / "ds"
    info = fd.merge_real(out, real, val_fraction=0.2, repeat=3)
    assert info["n_real"] == 5 and info["n_real_val"] == 1
    assert len(list((out / "images" / "train").iterdir())) == 4 * 3
    assert len(list((out / "images" / "val").iterdir())) == 1
    for img in (out / "images" / "train").iterdir():
        assert (out / "labels" / "train" / f"{img.stem}.txt").is_file()
    data = yaml.safe_load((out / "data.yaml").read_text())
    assert data["nc"] == 1 and data["train"] == "images/train"
    (real / "labels" / "lab3.txt").unlink()
    with pytest.raises(ConfigError, match="lab3.jpg has no label"):
        fd.merge_real(tmp_path / "ds2", real)
    with pytest.raises(ConfigError, match="needs images/ and labels/"):
        fd.merge_real(tmp_path / "ds3", tmp_path / "nowhere")


def _args(**kw):
    p = argparse.ArgumentParser()
    fd.configure_parser(p)
    argv = []
    for k, v in kw.items():
        flag = "--" + k.replace("_", "-")
        argv += [flag] if v is True else [flag, str(v)]
    return p.parse_args(argv)


def test_cli_checks_arguments(tmp_path):
    with pytest.raises(ConfigError, match="--n 0 without --real"):
        fd.run(_args(out=tmp_path / "a", n=0))
    with pytest.raises(ConfigError, match="--val-fraction"):
        fd.run(_args(out=tmp_path / "a", n=3, val_fraction=1.5))


@pytest.fixture(scope="module")
def rendered(tmp_path_factory):
    pytest.importorskip("drivers.sim.render", reason="drivers.sim.render (the mock camera's renderer) not built yet")
    out = tmp_path_factory.mktemp("frames")
    fd.generate(out, 16, seed=5, val_fraction=0.25, p_two=0.25, p_empty=0.15, progress=False)
    return out


def test_generated_dataset_has_yolo_layout_and_matching_labels(rendered):
    recs = [json.loads(ln) for ln in (rendered / "frames.jsonl").read_text().splitlines()]
    assert len(recs) == 16 and sum(r["split"] == "val" for r in recs) == 4
    assert {r["instances"] for r in recs} >= {1}
    for r in recs:
        img = cv2.imread(str(rendered / r["image"]))
        assert img.shape == (240, 320, 3)
        lab = rendered / r["image"].replace("images/", "labels/").replace(".png", ".txt")
        assert len(fd.read_label_file(lab)) == r["instances"]
    assert yaml.safe_load((rendered / "data.yaml").read_text())["names"] == {0: "strip"}


def test_labels_trace_the_renderer_mask():
    pytest.importorskip("drivers.sim.render", reason="drivers.sim.render not built yet")
    profiles = fd.food_profiles()
    for seed in range(4):
        fr = fd.render_frame(np.random.default_rng(seed), profiles, n_strips=1, stage=1 + seed % 3)
        assert len(fr.masks) == 1
        lines = fd.frame_labels(fr.masks, 320, 240)
        back = fd.polygons_to_mask(fd.read_label_file(_write(lines)), 320, 240)
        assert iou(back, fr.masks[0]) > 0.8
        assert (fr.image[fr.masks[0]].astype(int) - fr.image[~fr.masks[0]].mean(0)).any()


def test_generation_is_deterministic(rendered, tmp_path):
    fd.generate(tmp_path, 16, seed=5, val_fraction=0.25, p_two=0.25, p_empty=0.15, progress=False)
    for lab in (rendered / "labels" / "train").iterdir():
        assert (tmp_path / "labels" / "train" / lab.name).read_text() == lab.read_text()
