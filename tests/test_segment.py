"""The shipped segmenter (models/segmenter.pt) on rendered frames, bad frames, and offline operation."""
from __future__ import annotations

import json
import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np
import pytest

from vision.segment import (ModelFileError, SegResult, YoloSegmenter, inner_edge_touched, mask_box, snap_roi,
                            touches_edge)

REPO = Path(__file__).resolve().parent.parent
WEIGHTS = REPO / "models" / "segmenter.pt"
needs_model = pytest.mark.skipif(not WEIGHTS.is_file(), reason=f"{WEIGHTS} absent: run 'dlo-cell train segmenter'")


def iou(a, b) -> float:
    return float((a & b).sum() / max(1, (a | b).sum()))


@pytest.fixture(scope="module")
def seg():
    if not WEIGHTS.is_file():
        pytest.skip(f"{WEIGHTS} absent: run 'dlo-cell train segmenter'")
    return YoloSegmenter(WEIGHTS)


def _frames(n_strips, seeds, stage=None):
    pytest.importorskip("drivers.sim.render", reason="drivers.sim.render not built yet")
    from vision import frame_dataset as fd

    profiles = fd.food_profiles()
    return [fd.render_frame(np.random.default_rng(1000 + s), profiles, n_strips=n_strips, stage=stage) for s in seeds]


def _cell_frame(name, stage, with_strip=True, seed=0):
    """A frame as the mock cell's camera sees it: 640x480 webcam on the plane, the renderer's default style."""
    pytest.importorskip("drivers.sim.render", reason="drivers.sim.render not built yet")
    from drivers.camera_model import looking_at_plane
    from drivers.sim.render import render_with_mask
    from planning.job import load_dlo_profile
    from vision import frame_dataset as fd

    cam = looking_at_plane((-0.12, 0.18, -0.03, 0.24), width=640, height=480, elevation=0.15)
    dlo = load_dlo_profile(name)
    sh = fd.sample_strip_shape(np.random.default_rng(stage), dlo.free_length, 0.0, stage=stage, direction="right")
    return render_with_mask(cam, sh.xyphi if with_strip else None, dlo, gripper_xyphi=sh.gripper,
                            tray=(0.0, (-0.15, 0.25)), rng=np.random.default_rng(seed))


@needs_model
def test_cell_frames_give_the_render_mask(seg):
    ious = []
    for name in ("steak", "salmon", "bass_fillet", "yellow_cheese"):
        for stage in (1, 2, 3):
            img, truth = _cell_frame(name, stage)
            res = seg.segment(img)
            assert res.n_instances == 1 and res.ok, (name, stage, res.reason, res.all_confidences)
            assert res.box is not None and res.confidence >= seg.conf
            ious.append(iou(res.mask, truth))
    # the pale bass fillet lying on the pale tray is the weak case
    assert np.mean(ious) > 0.8 and sum(v > 0.8 for v in ious) >= 9, np.round(ious, 3)


@needs_model
def test_random_dataset_like_frames(seg):
    """Frames as varied as the training set (clutter, lighting, zoom): aggregate figures, see bench/segmenter.py."""
    ious, found = [], 0
    for fr in _frames(1, range(12)):
        res = seg.segment(fr.image)
        found += res.n_instances >= 1
        if res.n_instances:
            ious.append(iou(res.mask, fr.masks[0]))
    assert found >= 9, found
    assert np.median(ious) > 0.75, np.round(ious, 3)


@needs_model
@pytest.mark.xfail(reason="the CPU-trained model misses the second strip (small, pale or behind the other "
                          "gripper) in most two-strip frames (bench/segmenter.py --seed 12345: 7/20 counted 2); "
                          "a better-trained segmenter is needed", strict=False)
def test_two_strips_are_counted(seg):
    found = [seg.segment(fr.image) for fr in _frames(2, range(3)) if len(fr.masks) == 2]
    assert found
    assert all(r.n_instances == 2 and "2 strips" in r.reason and not r.ok for r in found), \
        [(r.n_instances, r.all_confidences) for r in found]


@needs_model
def test_empty_frames_give_no_detection(seg):
    blank = np.full((240, 320, 3), 127, np.uint8)
    r = seg.segment(blank)
    assert r.n_instances == 0 and r.confidence == 0.0 and not r.mask.any() and r.reason
    for name in ("steak", "salmon"):
        img, truth = _cell_frame(name, 2, with_strip=False)   # the gripper alone over the tray
        assert not truth.any()
        r = seg.segment(img)
        assert r.n_instances == 0 and "no strip" in r.reason, r.all_confidences


@needs_model
def test_bad_frames_never_raise(seg):
    for bad in (None, np.zeros((0, 0, 3), np.uint8), np.zeros((240, 320), np.uint8),
                np.full((240, 320, 3), np.nan), np.zeros((4, 4, 3), np.uint8)):
        r = seg.segment(bad)
        assert isinstance(r, SegResult) and r.n_instances == 0 and r.reason


def test_missing_or_corrupt_weights_name_the_rebuild_command(tmp_path):
    with pytest.raises(ModelFileError, match="dlo-cell train segmenter"):
        YoloSegmenter(tmp_path / "nope.pt")
    bad = tmp_path / "bad.pt"
    bad.write_bytes(b"\x00garbage" * 500)
    with pytest.raises(ModelFileError, match="unreadable.*dlo-cell train segmenter"):
        YoloSegmenter(bad)


def test_mask_helpers():
    m = np.zeros((20, 30), bool)
    m[5:9, 10:20] = True
    assert mask_box(m) == (10, 5, 20, 9)
    assert not touches_edge(m)
    m[0, 12] = True
    assert touches_edge(m)
    assert mask_box(np.zeros((4, 4), bool)) is None


def test_ultralytics_makes_no_network_call(tmp_path):
    """Build from yolov8n-seg.yaml, check a dataset (the Arial.ttf path), train 1 epoch and predict, in a
    subprocess that records every socket/urllib audit event; a bare ultralytics import records some."""
    script = textwrap.dedent(r"""
        import json, sys
        events = []
        sys.addaudithook(lambda ev, args: events.append(ev) if ev.split(".")[0] in ("socket", "urllib") else None)
        import numpy as np, cv2
        from pathlib import Path
        root = Path(sys.argv[1])
        for split in ("train", "val"):
            for d in ("images", "labels"):
                (root / d / split).mkdir(parents=True, exist_ok=True)
            for i in range(2):
                img = np.full((64, 64, 3), 200, np.uint8)
                cv2.rectangle(img, (10 + i, 10), (20 + i, 50), (40, 40, 160), -1)
                cv2.imwrite(str(root / "images" / split / f"{i}.png"), img)
                (root / "labels" / split / f"{i}.txt").write_text("0 0.16 0.16 0.33 0.16 0.33 0.8 0.16 0.8\n")
        (root / "data.yaml").write_text("train: images/train\nval: images/val\nnc: 1\nnames: {0: strip}\n")
        if sys.argv[2] == "offline":
            from vision.yolo_offline import ultralytics_offline, OFFLINE_TRAIN_ARGS
            ul = ultralytics_offline(root / "cfg")
        else:   # negative control: the plain dataset check alone goes looking for the network
            from ultralytics.data.utils import check_det_dataset
            check_det_dataset(str(root / "data.yaml"))
            print("EVENTS " + json.dumps(sorted(set(events))))
            sys.exit(0)
        m = ul.YOLO("yolov8n-seg.yaml")
        m.train(data=str(root / "data.yaml"), epochs=1, imgsz=64, batch=2, workers=0, project=str(root / "runs"),
                name="t", exist_ok=True, verbose=False, **OFFLINE_TRAIN_ARGS)
        m.predict(np.zeros((64, 64, 3), np.uint8), imgsz=64, verbose=False)
        # the ONNX Runtime forward pass: export (ultralytics) and inference stay offline too
        import os
        os.environ["DLO_CELL_CACHE"] = str(root / "cache")
        from vision.segment import YoloSegmenter
        s = YoloSegmenter(root / "runs" / "t" / "weights" / "last.pt", imgsz=64, backend="onnxruntime")
        s.segment(np.random.default_rng(0).integers(0, 256, (64, 64, 3), dtype=np.uint8))
        assert s.backend == "onnxruntime" and list((root / "cache").glob("segmenter-*.onnx"))
        # and the regressor's export (torch.onnx) with its ONNX Runtime session
        from vision import regressor as rg
        r = rg.build("resnet18s")
        reg = rg.Regressor(net=r.eval(), arch="resnet18s", img_size=64, sha256="0" * 64)
        assert reg.use_onnxruntime(1) and reg.predict(np.zeros((64, 64), np.float32)).shape == (1, 4)
        print("EVENTS " + json.dumps(sorted(set(events))))
    """)
    (tmp_path / "s.py").write_text(script)

    def events(mode, sub):
        env = {"PATH": "/usr/bin:/bin", "HOME": str(tmp_path), "YOLO_CONFIG_DIR": str(tmp_path / sub / "cfg"),
               "PYTHONPATH": str(REPO)}
        out = subprocess.run([sys.executable, str(tmp_path / "s.py"), str(tmp_path / sub), mode], cwd=REPO,
                             env=env, capture_output=True, text=True, timeout=240, check=False)
        line = [ln for ln in out.stdout.splitlines() if ln.startswith("EVENTS ")]
        assert line, out.stderr[-2000:]
        return json.loads(line[-1][7:])

    assert events("offline", "a") == []
    assert "socket.getaddrinfo" in events("plain", "b")   # the check can fail: plain ultralytics looks online


@needs_model
def test_onnxruntime_forward_pass_gives_the_torch_masks(seg, tmp_path, monkeypatch):
    """The ONNX Runtime backend swaps only the network's forward pass: detections, scores and masks
    match the torch path's, and the export is cached under the weights' hash."""
    pytest.importorskip("onnxruntime")
    monkeypatch.setenv("DLO_CELL_CACHE", str(tmp_path))
    ref = YoloSegmenter(WEIGHTS, backend="torch")
    ort = YoloSegmenter(WEIGHTS, backend="onnxruntime")
    assert ort.backend == "onnxruntime" and ref.backend == "torch"
    assert len(list(tmp_path.glob("segmenter-*.onnx"))) == 1
    frames = [_cell_frame(n, 2)[0] for n in ("steak", "salmon")] + [f.image for f in _frames(2, range(3))]
    for img in frames:
        a, b = ref.segment(img), ort.segment(img)
        assert a.n_instances == b.n_instances
        assert a.confidence == pytest.approx(b.confidence, abs=0.01)
        if a.mask.any():
            assert iou(a.mask, b.mask) > 0.98
    with pytest.raises(ValueError, match="backend"):
        YoloSegmenter(WEIGHTS, backend="tensorrt")
    # a damaged cached graph is exported again, not a start-up failure
    (cached,) = tmp_path.glob("segmenter-*.onnx")
    cached.write_bytes(b"\x00not a graph" * 200)
    again = YoloSegmenter(WEIGHTS, backend="onnxruntime")
    assert again.backend == "onnxruntime" and cached.stat().st_size > 100_000
    b = again.segment(frames[0])
    assert iou(b.mask, ref.segment(frames[0]).mask) > 0.98


@needs_model
def test_int8_graph_gives_the_fp32_masks_and_is_cached_by_hash_and_recipe(seg, tmp_path, monkeypatch):
    """The quantized graph (vision.yolo_int8) keeps the detections and masks of the fp32 one on
    frames like the training set's and the cell's; it is made once, named by the weights' hash and
    the recipe, and the head's last convolutions (scores beside pixel coordinates) stay in float."""
    pytest.importorskip("onnxruntime")
    import onnx

    from vision import yolo_int8

    monkeypatch.setenv("DLO_CELL_CACHE", str(tmp_path))
    q = YoloSegmenter(WEIGHTS, precision="int8")
    assert (q.backend, q.precision) == ("onnxruntime", "int8")
    (made,) = tmp_path.glob(f"segmenter-*-{yolo_int8.RECIPE}.onnx")
    from vision.regressor import file_sha256

    assert made.name.startswith(f"segmenter-{file_sha256(WEIGHTS)[:16]}-")
    assert len(list(tmp_path.glob("segmenter-*.onnx"))) == 2       # the fp32 export it was made from
    fp32 = YoloSegmenter(WEIGHTS)
    assert fp32.precision == "fp32"
    frames = [fr for fr in _frames(1, range(12))]
    agree, counts, truth = [], 0, []
    for fr in frames:
        a, b = fp32.segment(fr.image), q.segment(fr.image)
        counts += a.n_instances == b.n_instances
        if a.mask.any() or b.mask.any():
            agree.append(iou(a.mask, b.mask))
        if b.n_instances and fr.masks:
            truth.append(iou(b.mask, fr.masks[0]))
    for name in ("steak", "salmon"):
        img, mask = _cell_frame(name, 2)
        b = q.segment(img)
        assert b.n_instances == 1 and b.ok and iou(b.mask, mask) > 0.8, (name, b.reason, b.all_confidences)
    assert counts >= 11 and np.mean(agree) > 0.95 and np.median(truth) > 0.75, (counts, np.round(agree, 3))
    nodes = onnx.load(str(made)).graph.node
    names = {n.name for n in nodes}
    head_out = [n for n in names if n.endswith("cv3.0.2/Conv")]
    assert head_out, "the class tower's last convolution is in the graph, unquantized"
    kept_float = set(yolo_int8.float_nodes(onnx.load(str(next(p for p in tmp_path.glob("segmenter-*.onnx")
                                                                     if p != made))).graph.node))
    assert any(n.endswith("cv3.0.2/Conv") for n in kept_float)
    assert not any(n.endswith("cv3.0.0/conv/Conv") or "/proto/" in n for n in kept_float)
    assert any(n.op_type == "QuantizeLinear" for n in nodes)
    # 7-bit weights: exact on AVX2's saturating u8s8 kernels, so the integer kernels ONNX Runtime
    # picks on this CPU give the graph's own float reference (its Q/DQ nodes unfused) to rounding
    from onnx import numpy_helper

    w8 = [numpy_helper.to_array(t) for t in onnx.load(str(made)).graph.initializer]
    assert max(int(np.abs(w.astype(int)).max()) for w in w8 if w.dtype == np.int8) <= 64
    calib = yolo_int8.calibration_inputs(n=yolo_int8.N_CHECK)
    exact = yolo_int8.fused_matches_reference(made, calib)
    assert exact.ok and exact.worst_score_diff < 0.03, exact
    # the start-up check ran on this CPU and its verdict is cached beside the graph
    assert q.graph_check is not None and q.graph_check.ok and "checked" in q.precision_note
    (note,) = tmp_path.glob(f"{made.stem}.check-{yolo_int8.cpu_signature()}-*.json")
    assert json.loads(note.read_text())["ok"] is True
    # a quantizer that fails (another onnxruntime's tools): the fp32 graph runs, with a warning
    def broken(*a, **k):
        raise RuntimeError("quantizer exploded")

    monkeypatch.setattr(yolo_int8, "quantize", broken)
    monkeypatch.setenv("DLO_CELL_CACHE", str(tmp_path / "fresh"))
    with pytest.warns(RuntimeWarning, match="fp32 graph"):
        fallback = YoloSegmenter(WEIGHTS, precision="int8")
    assert (fallback.backend, fallback.precision) == ("onnxruntime", "fp32")
    with pytest.raises(ValueError, match="int8 runs on ONNX Runtime"):
        YoloSegmenter(WEIGHTS, backend="torch", precision="int8")
    with pytest.raises(ValueError, match="precision"):
        YoloSegmenter(WEIGHTS, precision="int4")


def _skewed_graph(fp32_onnx: Path, out_dir: Path) -> Path:
    """A stand-in int8 graph that gives other detections than fp32, on any CPU: the fp32 graph with
    the class towers' last biases raised (every score up, as a saturating kernel did to some)."""
    import onnx
    from onnx import numpy_helper

    m = onnx.load(str(fp32_onnx))
    biases = {n.input[2] for n in m.graph.node if n.op_type == "Conv" and len(n.input) > 2
              and n.name.endswith("/Conv") and "/cv3." in n.name and ".2/" in n.name}
    assert biases
    for t in m.graph.initializer:
        if t.name in biases:
            t.CopyFrom(numpy_helper.from_array(numpy_helper.to_array(t) + np.float32(3.0), t.name))
    out = out_dir / "segmenter_int8.onnx"
    onnx.save(m, str(out))
    return out


@needs_model
def test_an_int8_graph_that_disagrees_with_fp32_on_this_cpu_is_not_run(tmp_path, monkeypatch):
    """The start-up check compares the int8 graph with fp32 on calibration frames: a graph that
    disagrees runs as fp32 with a warning (the verdict cached per CPU); ``auto`` takes int8 only
    when it agrees and is the faster here."""
    pytest.importorskip("onnxruntime")
    from vision import segment, yolo_int8

    monkeypatch.setenv("DLO_CELL_CACHE", str(tmp_path))
    monkeypatch.setattr(yolo_int8, "quantize", lambda fp32, out, imgsz=320: _skewed_graph(fp32, out))
    with pytest.warns(RuntimeWarning, match="disagrees with the fp32 graph"):
        s = YoloSegmenter(WEIGHTS, precision="int8")
    assert (s.backend, s.precision) == ("onnxruntime", "fp32")
    assert not s.graph_check.ok and s.graph_check.bad and "disagrees" in s.precision_note
    # the verdict is read back, not computed again, at the next start on this CPU
    def no_check(*a, **k):
        raise AssertionError("checked again")

    monkeypatch.setattr(yolo_int8, "check", no_check)
    with pytest.warns(RuntimeWarning, match="disagrees"):
        assert YoloSegmenter(WEIGHTS, precision="auto").precision == "fp32"
    # another CPU (another signature): checked there
    monkeypatch.setattr(yolo_int8, "cpu_signature", lambda: "another-cpu")
    with pytest.raises(AssertionError, match="checked again"):
        YoloSegmenter(WEIGHTS, precision="int8")
    # the real check on a graph that agrees (here fp32 itself as the "int8" graph): auto times both
    monkeypatch.undo()
    monkeypatch.setenv("DLO_CELL_CACHE", str(tmp_path / "same"))
    monkeypatch.setattr(yolo_int8, "quantize", lambda fp32, out, imgsz=320: fp32)
    for times, want in (([0.010, 0.020], "int8"), ([0.020, 0.010], "fp32")):
        monkeypatch.setattr(segment, "time_forward", lambda sessions, *a, _t=times, **k: list(_t))
        a = YoloSegmenter(WEIGHTS, precision="auto")
        assert a.graph_check.ok and a.graph_check.worst_score_diff == 0.0
        assert a.precision == want and f"{want} runs" in a.precision_note, a.precision_note


def test_colour_refinement_sharpens_a_coarse_mask():
    """A mask as coarse as YOLO's 1/4-resolution prototypes, refined with the strip's colour."""
    import cv2

    from vision.segment import refine_mask

    rng = np.random.default_rng(0)
    img = np.full((240, 320, 3), (90, 160, 60), np.uint8) + rng.integers(0, 6, (240, 320, 3)).astype(np.uint8)
    truth = np.zeros((240, 320), np.uint8)
    cv2.polylines(truth, [np.array([[60, 40], [150, 120], [260, 150]], np.int32)], False, 1, 5)
    truth = truth.astype(bool)
    img[truth] = (60, 80, 200)
    small = cv2.resize(truth.astype(np.float32), (80, 60), interpolation=cv2.INTER_AREA)
    coarse = cv2.resize(small, (320, 240), interpolation=cv2.INTER_LINEAR) > 0.3
    refined, used = refine_mask(img, coarse)
    assert used and iou(refined, truth) > 0.95 > iou(coarse, truth)
    # a background of the strip's own colour: refinement must refuse, not grow the mask over it
    same = np.full_like(img, (60, 80, 200))
    out, used = refine_mask(same, coarse)
    assert not used and (out == coarse).all()


@needs_model
def test_model_card_matches_the_shipped_weights():
    from vision.train_segmenter import MAX_MODEL_BYTES, sha256

    card = (REPO / "models" / "segmenter.md").read_text()
    assert f"SHA-256: `{sha256(WEIGHTS)}`" in card
    assert "mask mAP50:" in card and "mask mAP50-95:" in card and "command: `dlo-cell train segmenter" in card
    assert WEIGHTS.stat().st_size <= MAX_MODEL_BYTES


def test_train_command_rejects_bad_arguments(tmp_path, capsys):
    import argparse

    from planning.validate import ConfigError
    from vision import train_segmenter as ts

    p = argparse.ArgumentParser()
    ts.configure_parser(p)
    with pytest.raises(ConfigError, match="dlo-cell dataset frames"):
        ts.run(p.parse_args(["--data", str(tmp_path / "none")]))
    (tmp_path / "data.yaml").write_text("train: images/train\nval: images/val\nnc: 1\nnames: {0: strip}\n")
    with pytest.raises(ConfigError, match="--imgsz: must be a multiple of 32"):
        ts.run(p.parse_args(["--data", str(tmp_path), "--imgsz", "300"]))
    with pytest.raises(ConfigError, match="--resume: .* not found"):
        ts.run(p.parse_args(["--data", str(tmp_path), "--resume", "--runs", str(tmp_path / "runs")]))


def test_window_snaps_to_whole_strides_inside_the_frame():
    """snap_roi: the window holds the asked box (where the frame allows), lies in the frame, has
    sides the network takes without resampling, and is None where it would be the frame."""
    from vision.segment import snap_roi

    rng = np.random.default_rng(3)
    for _ in range(300):
        H, W = int(rng.integers(200, 1100)), int(rng.integers(200, 1500))
        scale = 320 / max(H, W)
        x0, y0 = rng.uniform(-50, W), rng.uniform(-50, H)
        box = (x0, y0, x0 + rng.uniform(1, W / 2), y0 + rng.uniform(1, H / 2))
        win = snap_roi(box, (H, W), scale)
        if win is None:
            continue
        a, b, c, d = win
        assert 0 <= a < c <= W and 0 <= b < d <= H
        assert (c - a) * (d - b) < 0.8 * W * H
        for lo, hi, size, want_lo, want_hi in ((a, c, W, box[0], box[2]), (b, d, H, box[1], box[3])):
            side = hi - lo
            steps = side * scale / 32
            assert side == size or abs(steps - round(steps)) < 0.05, (side, scale)
            assert lo <= max(0, want_lo) + 1 and hi >= min(size, want_hi) - 1
    assert snap_roi((0, 0, 640, 480), (480, 640), 0.5) is None
    from vision.segment import inner_edge_touched

    m = np.zeros((40, 60), bool)
    m[10:20, 0:5] = True                       # on the window's left side
    assert inner_edge_touched(m, (100, 50, 160, 90), (480, 640))
    assert not inner_edge_touched(m, (0, 50, 60, 90), (480, 640))   # that side is the frame's
    assert snap_roi((np.nan, 0, 10, 10), (480, 640), 0.5) is None


@needs_model
def test_a_window_around_the_strip_gives_its_mask_cheaper_and_a_cut_strip_the_whole_frame(seg):
    """The cell passes the corridor around the plan: the strip inside it is segmented on the window;
    a window that cuts the strip, or holds none, makes the network look at the whole frame."""
    import time

    cuts = 0
    for name, stage in (("steak", 2), ("salmon", 3), ("yellow_cheese", 1)):
        img, truth = _cell_frame(name, stage)
        x0, y0, x1, y1 = mask_box(truth)
        whole = seg.segment(img)
        win = seg.segment(img, roi=(x0 - 40, y0 - 40, x1 + 40, y1 + 40))
        assert win.roi is not None and win.ok, (name, stage, win.reason)
        assert iou(win.mask, truth) > 0.8 and iou(win.mask, whole.mask) > 0.8
        cut = seg.segment(img, roi=(x0, y0, (x0 + x1) // 2, (y0 + y1) // 2))
        assert cut.roi is None and iou(cut.mask, truth) > 0.8, (name, stage)
        # most of the strip in the window, its far third cut off: the network sees it cross the
        # window's border (not an empty window), so the whole frame, even for a caller that asks
        # for the window alone
        for side in range(4):
            roi = [x0 - 40, y0 - 40, x1 + 40, y1 + 40]
            w, h = x1 - x0, y1 - y0
            if side == 0:
                roi[2] = x1 - w // 3
            elif side == 1:
                roi[0] = x0 + w // 3
            elif side == 2:
                roi[3] = y1 - h // 3
            else:
                roi[1] = y0 + h // 3
            win_ = snap_roi(roi, img.shape[:2], seg.imgsz / max(img.shape[:2]))
            if win_ is None or not (truth.any() and inner_edge_touched(
                    truth[win_[1]:win_[3], win_[0]:win_[2]], win_, img.shape[:2])):
                continue             # the snapped window still holds the strip whole: no cut to see
            cut = seg.segment(img, roi=roi, whole_if_empty=False)
            assert cut.roi is None and cut.n_instances == 1 and iou(cut.mask, truth) > 0.8, \
                (name, stage, side, cut.reason)
            cuts += 1
    assert cuts >= 6, cuts
    # a window beside the strip (on whichever side has room): none in it, so the whole frame
    W = img.shape[1]
    far_box = (x1 + 70, y0, x1 + 200, y1) if x1 + 200 < W else (x0 - 200, y0, x0 - 70, y1)
    assert far_box[0] >= 0 and far_box[2] <= W, (x0, x1, W)
    far = seg.segment(img, roi=far_box)
    assert far.roi is None and far.n_instances == 1 and iou(far.mask, truth) > 0.8
    alone = seg.segment(img, roi=far_box, whole_if_empty=False)     # the caller's cheaper second opinion first
    assert alone.roi is not None and alone.n_instances == 0 and "window" in alone.reason
    # the saving: the window is a fraction of the frame
    img, truth = _cell_frame("steak", 2)
    x0, y0, x1, y1 = mask_box(truth)
    t_whole, t_win = [], []
    for _ in range(5):
        t = time.perf_counter()
        seg.segment(img)
        t_whole.append(time.perf_counter() - t)
        t = time.perf_counter()
        seg.segment(img, roi=(x0 - 40, y0 - 40, x1 + 40, y1 + 40))
        t_win.append(time.perf_counter() - t)
    assert min(t_win) < min(t_whole), (t_win, t_whole)
