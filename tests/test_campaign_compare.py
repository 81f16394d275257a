"""bench/campaign_compare.py on tiny synthetic rows files: pairing, agreement, failed criteria, bad input."""
from __future__ import annotations

import json

import pytest

from bench import campaign_compare as cc

HEAD = {"script": "campaign", "seed": 0, "draws": "per-job", "bounds": {"rest_curvature": [-0.3, 0.3]},
        "engine": "rod", "fps": 5.0, "no_models": True, "eps": 8.0, "config": {"name": "mock"}}


def row(i, state="DONE", success=True, tip=0.001, slip=0.0, reason="50 mm above the release", causes=None, **kw):
    r = {"index": i, "job": f"campaign-{i:03d}-steak-left", "state": state, "success": success, "reason": reason,
         "recoveries": sum((causes or {}).values()), "recoveries_by_cause": causes or {}, "tip_error": tip,
         "flat": True, "slip": slip, "folded": False, "released": state == "DONE", "laid_fraction": 0.7,
         "model_error": {"rest_curvature": -0.1 * i}, "wall": 1.0, "cpu": 1.0}
    r.update(kw)
    return r


def write(path, rows, **head):
    h = {"format": cc.FORMAT, "campaign": {**HEAD, **head}}
    path.write_text("\n".join(json.dumps(x) for x in [h, *rows]) + "\n")
    return path


@pytest.fixture
def sides(tmp_path):
    a0 = write(tmp_path / "a0.jsonl", [row(0), row(2, success=False, slip=0.0054)])
    a1 = write(tmp_path / "a1.jsonl", [row(1), row(3, state="FAULT", success=False, reason="blocked by friction"),
                                       row(4, tip_at_release=-0.004, tip_error_signed=-0.0007, release_shift=0.0033),
                                       row(9)])
    b = write(tmp_path / "b.jsonl", [
        row(0, success=False, tip=0.0039, reason="50 mm above the release; NOT PLACED: laid tip -5.8 mm from the target"),
        row(1), row(2, success=False, slip=0.0014), row(3, success=False, tip=0.012, causes={"accuracy": 1}),
        row(4, success=False, tip=0.019, slip=0.0012, flat=False, tip_at_release=-0.0042, tip_error_signed=-0.019,
            release_shift=-0.0148)], engine="mujoco")
    return [a0, a1], [b]


def test_a_job_is_compared_only_where_both_sides_have_it_and_the_sides_halves_are_merged(sides):
    (ha, ra), (hb, rb) = cc.read_rows(sides[0]), cc.read_rows(sides[1])
    assert sorted(ra) == [0, 1, 2, 3, 4, 9] and sorted(rb) == [0, 1, 2, 3, 4]
    assert cc.first_difference(ha, hb) is None                # only the engine differs
    pairs = cc.pair_rows(ra, rb)
    assert [p.index for p in pairs] == [0, 1, 2, 3, 4]
    assert [p.index for p in cc.pair_rows(ra, rb, only=[1, 3, 9])] == [1, 3]


def test_agreement_counts_the_placed_disagreements_and_the_failures_of_another_kind(sides):
    ra, rb = cc.read_rows(sides[0])[1], cc.read_rows(sides[1])[1]
    s = cc.summary(cc.pair_rows(ra, rb), ("rod", "mujoco"))
    # 0: placed / not placed (laid check) DIFF; 1: both placed; 2: both not placed on slip, exactly;
    # 3: FAULT / not placed on tip (agree, another kind); 4: placed / not placed DIFF
    assert s["jobs"] == 5 and s["agree"] == 3 and s["agree_exactly"] == 2
    assert s["disagree"] == [0, 4] and s["differ_in_kind"] == [3]
    assert s["both_placed"] == 1 and s["neither"] == 2 and s["only_rod"] == 2 and s["only_mujoco"] == 0
    assert s["sides"]["rod"]["placed"] == 3 and s["sides"]["mujoco"]["placed"] == 1
    assert s["sides"]["mujoco"]["recoveries_by_cause"] == {"accuracy": 1}
    assert s["both_done"] == 4                                # job 3 FAULTed on the rod
    assert s["by_food"] == {"steak": {"jobs": 5, "rod": 3, "mujoco": 1, "agree": 3}}
    assert cc.food_of("campaign-002-bass_fillet-right") == "bass_fillet" and cc.food_of("default") == "?"
    # |tip| differences on the jobs both DONE (0, 1, 2, 4): 2.9, 0, 0, 18 mm
    assert s["paired_median_abs_diff"]["tip_mm"] == pytest.approx(1.45)
    # the release's move of the tip, where rows carry it (job 4 only)
    assert s["release_shift_mm"]["jobs"] == 1
    assert s["release_shift_mm"]["rod_median"] == pytest.approx(3.3)
    assert s["release_shift_mm"]["median_abs_diff"] == pytest.approx(18.1)


def test_the_failed_criteria_are_read_from_the_truth_and_the_cells_own_laid_check():
    assert cc.failed_criteria(row(0)) == []
    assert cc.failed_criteria(row(0, tip=0.0051, slip=0.0011, flat=False, folded=True)) == ["tip", "slip", "flat", "fold"]
    assert cc.failed_criteria(row(0, tip=0.005, slip=0.001)) == []          # the bounds are inclusive, as the world's
    assert cc.failed_criteria(row(0, reason="x; NOT PLACED: laid tip +10.9 mm from the target")) == ["laid_check"]
    assert cc.failed_criteria(row(0, released=False, tip=None)) == ["released"]
    assert cc.outcome_detail(row(0, success=False, slip=0.002)) == "not placed: slip"
    assert cc.outcome_detail(row(0, state="FAULT", success=False)) == "FAULT"
    assert cc.outcome_detail(row(0, success=False)) == "not placed: ?"      # a failure nothing in the row names


def test_the_command_prints_the_table_and_the_disagreeing_jobs_with_both_reasons(sides, tmp_path, capsys):
    out = tmp_path / "cmp.json"
    assert cc.main(["--a", *map(str, sides[0]), "--b", *map(str, sides[1]), "--json", str(out)]) == 0
    text = capsys.readouterr().out
    assert "outcome agrees on 3/5" in text and "placed by rod only 2, by mujoco only 0" in text
    assert "NOT PLACED: laid tip -5.8 mm" in text and "in one side only: 1 jobs" in text
    assert "tip -4.2 mm at release -> -19.0 mm at rest (release moved it -14.8 mm)" in text
    doc = json.loads(out.read_text())
    assert [j["index"] for j in doc["jobs"] if not j["agree"]] == [0, 4]
    assert doc["jobs"][4]["mujoco"] == "not placed: tip+slip+flat"


def test_bad_input_is_one_line_and_exit_2(sides, tmp_path, capsys):
    other = write(tmp_path / "other.jsonl", [row(0)], seed=1, engine="mujoco")
    assert cc.main(["--a", str(sides[0][0]), "--b", str(other)]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "seed" in err and "fix:" in err
    assert cc.main(["--a", str(sides[0][0]), "--b", str(other), "--any-campaign"]) == 0
    capsys.readouterr()
    (tmp_path / "junk.jsonl").write_text("not json\n")
    assert cc.main(["--a", str(tmp_path / "junk.jsonl"), "--b", str(sides[1][0])]) == 2
    assert "not a campaign rows file" in capsys.readouterr().err
    assert cc.main(["--a", str(tmp_path / "missing.jsonl"), "--b", str(sides[1][0])]) == 2
    assert "no such rows file" in capsys.readouterr().err
    assert cc.main(["--a", str(sides[0][1]), "--b", str(sides[1][0]), "--only", "7"]) == 2
    assert "no job is in both sides" in capsys.readouterr().err
