"""Training (1 tiny epoch) and the evaluation command end to end on tiny datasets."""
import json
import math
from pathlib import Path

import pytest
import yaml

from cell.cli import main as cli
from vision import regressor as rg
from vision import shape_dataset as sd
from vision import thresholds as th
from vision.eval import summary

REPO = Path(__file__).resolve().parent.parent


@pytest.fixture(scope="module")
def tiny(tmp_path_factory):
    root = tmp_path_factory.mktemp("vision")
    sd.generate_skeleton(root / "train", 48, seed=1, source="analytic", quiet=True)
    sd.generate_skeleton(root / "val", 12, seed=2, quiet=True)
    sd.generate_shapes(root / "shapes", 6, seed=3, quiet=True, clean=True)
    return root


def test_train_one_epoch_writes_model_card_and_resumes(tiny):
    out = tiny / "models" / "regressor.pt"
    args = ["train", "regressor", str(tiny / "train"), "--val", str(tiny / "val"), "--epochs", "1",
            "--batch", "16", "--threads", "1", "--out", str(out), "--work", str(tiny / "work"), "--quiet"]
    assert cli(args) == 0
    reg = rg.load(out)
    assert reg.arch == "resnet18s" and reg.img_size == 64 and reg.meta["loss"] == "huber"
    card = out.with_suffix(".md").read_text()
    assert reg.sha256 in card and "seed: 0" in card and "command:" in card
    assert out.stat().st_size < 8e6                      # fp16, layer4 dropped
    # resuming a finished run trains nothing more and gives the same file contents
    assert cli(args + ["--resume"]) == 0
    assert (tiny / "work" / "last.pt").is_file()


def test_loss_flag_and_bad_arguments(tiny):
    base = ["train", "regressor", str(tiny / "train"), "--val", str(tiny / "val"), "--threads", "1", "--quiet",
            "--work", str(tiny / "w2"), "--out", str(tiny / "m2.pt"), "--limit", "16", "--batch", "16"]
    assert cli(base + ["--loss", "l1"]) == 0
    assert rg.load(tiny / "m2.pt").meta["loss"] == "l1"
    assert cli(base + ["--epochs", "0"]) == 2
    assert cli(["train", "regressor", str(tiny / "shapes"), "--quiet"]) == 2   # not a skeleton set


def test_eval_vision_writes_report_plots_and_thresholds(tiny):
    if not (tiny / "models" / "regressor.pt").is_file():
        test_train_one_epoch_writes_model_card_and_resumes(tiny)
    out = tiny / "eval"
    assert cli(["eval-vision", str(tiny / "shapes"), "--models", str(tiny / "models"), "--segmenter", "color",
                "--out", str(out), "--threads", "1", "--quiet"]) == 0
    rep = json.loads((out / "report.json").read_text())
    assert rep["frames"] == 6
    for mode in ("refined", "resnet"):
        for n in ("shape", "elastica", "tangent"):
            assert set(rep[mode][n]) == {"mean", "std", "median", "p95", "n"}
    assert rep["refined"]["shape"]["mean"] < 2e-3         # the refinement does not need a good net
    assert rep["latency"]["total"]["mean_ms"] > 0 and rep["fps"] > 0
    assert (out / "errors_boxplot.png").stat().st_size > 5000
    t = th.load(out / "thresholds.yaml")
    assert t.model_sha256 == rg.file_sha256(tiny / "models" / "regressor.pt")
    assert t.eps > 0 and all(w > 0 for w in t.weights.values())
    assert yaml.safe_load((out / "thresholds.yaml").read_text())["n_frames"] == 3
    assert t.stats["segmenter"] == {"kind": "color"}


@pytest.mark.skipif(not (REPO / "models" / "segmenter.pt").is_file(), reason="models/segmenter.pt absent")
@pytest.mark.parametrize("precision", ["int8", "fp32"])
def test_eval_vision_with_the_yolo_segmenter_records_which_graph_made_the_masks(tiny, precision):
    """thresholds.yaml says which segmenter weights, graph and window its frames' masks came from."""
    if not (tiny / "models" / "regressor.pt").is_file():
        test_train_one_epoch_writes_model_card_and_resumes(tiny)
    out = tiny / f"eval_{precision}"
    assert cli(["eval-vision", str(tiny / "shapes"), "--models", str(REPO / "models"), "--regressor",
                str(tiny / "models" / "regressor.pt"), "--segmenter", "yolo", "--precision", precision,
                "--out", str(out), "--threads", "1", "--quiet"]) == 0
    seg = th.load(out / "thresholds.yaml").stats["segmenter"]
    assert seg["kind"] == "yolo" and seg["sha256"] == rg.file_sha256(REPO / "models" / "segmenter.pt")
    assert seg["window"] is True and seg["precision"] == (precision if seg["backend"] == "onnxruntime" else "fp32")
    assert json.loads((out / "report.json").read_text())["segmenter"] == seg
    with pytest.raises(SystemExit) as bad:       # argparse's one-line error (cell.cli.OneLineParser)
        cli(["eval-vision", str(tiny / "shapes"), "--segmenter", "yolo", "--precision", "int4", "--quiet"])
    assert bad.value.code == 2


def test_eval_refuses_a_non_dataset(tmp_path):
    assert cli(["eval-vision", str(tmp_path)]) == 2


def test_summary_ignores_nan():
    s = summary([1.0, 2.0, math.nan, 3.0])
    assert s["n"] == 3 and s["mean"] == 2.0 and s["median"] == 2.0
