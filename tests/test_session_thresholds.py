"""thresholds.yaml from nominal sessions: the derivation against the closed loop's own rule, and
`dlo-cell thresholds` on a recorded dry-run session."""
from __future__ import annotations

import math

import numpy as np
import pytest
from _cell_util import record_until

from cell.cli import main
from cell.closed_loop import ClosedLoop, LoopParams, Verdict
from planning.validate import ConfigError
from cell import session_thresholds as st
from vision import thresholds as th

SHA = "ab" * 32


def synthetic(rng, n, name, k_straight=0.0):
    e = np.abs(rng.normal(0, [0.002, 0.05, 0.02], (n, 3)))
    e[n // 2:n // 2 + 4] *= 6.0                     # a nominal bump: 4 frames well above the rest
    k = np.where(rng.random(n) < k_straight, 0.01, 0.5)
    return st.SessionErrors(name, e, k, SHA)


def recoveries(s, thr, min_k):
    """The real loop (cell.closed_loop) over a session's decided frames with these thresholds."""
    loop = ClosedLoop(LoopParams(weights=thr.weights, eps=thr.eps, n_frames=thr.n_frames, elastica_min_k=min_k))
    n = 0
    for i, (e, k) in enumerate(zip(s.errors, s.planned_k)):
        d = loop.update(float(i), float(i), dict(zip(th.NAMES, e)), 1.0, planned_k=float(k))
        if d.verdict is Verdict.RECOVER:
            n += 1
            loop.reset()
    return n


def test_run_level_is_the_largest_eps_that_n_frames_in_a_row_exceed():
    e = np.array([1.0, 5.0, 6.0, 7.0, 2.0, 8.0])
    assert st.run_level(e, 3) == 5.0 and st.run_level(e, 1) == 8.0 and st.run_level(e, 2) == 6.0
    assert st.run_level(e[:2], 3) == 0.0


@pytest.mark.parametrize("seed", range(5))
def test_derived_thresholds_replay_the_sessions_without_a_recovery_and_no_slack_beyond_margin(seed):
    rng = np.random.default_rng(seed)
    min_k = 0.05
    runs = [synthetic(rng, int(rng.integers(40, 200)), f"s{i}", k_straight=0.3) for i in range(4)]
    thr = st.derive(runs, n_frames=3, margin=1.25, elastica_min_k=min_k)
    allE = np.vstack([s.errors for s in runs])
    use = np.concatenate([s.planned_k for s in runs]) >= min_k
    assert thr.weights["shape"] == pytest.approx(1 / allE[:, 0].std())
    assert thr.weights["elastica"] == pytest.approx(1 / allE[use, 1].std())
    assert thr.model_sha256 == SHA and thr.stats["method"] == "sessions" and thr.stats["frames"] == len(allE)
    assert all(recoveries(s, thr, min_k) == 0 for s in runs)
    # without the margin the tightest session sits exactly at the edge: just below it, the loop recovers
    tight = th.Thresholds(thr.weights, thr.eps / 1.25 * 0.999, 3, SHA)
    assert max(recoveries(s, tight, min_k) for s in runs) >= 1


def test_bad_session_sets_are_refused():
    rng = np.random.default_rng(0)
    a, b = synthetic(rng, 50, "a"), synthetic(rng, 50, "b")
    with pytest.raises(ConfigError, match="different regressors"):
        st.derive([a, st.SessionErrors("b", b.errors, b.planned_k, "cd" * 32)])
    with pytest.raises(ConfigError, match="none given"):
        st.derive([])
    with pytest.raises(ConfigError, match="decided frames"):
        st.derive([st.SessionErrors("c", a.errors[:5], a.planned_k[:5], SHA)])
    with pytest.raises(ConfigError, match="margin"):
        st.derive([a], margin=0.5)
    no_model = st.derive([st.SessionErrors("d", a.errors, a.planned_k, "absent")])
    assert no_model.model_sha256 == "0" * 64


@pytest.fixture(scope="module")
def recorded(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("sessthr")
    path, _res, run = record_until(tmp, "nominal.mcap", 4.0)
    return tmp, path, run


def test_thresholds_command_on_a_recorded_session(recorded, capsys):
    tmp, path, run = recorded
    out = tmp / "derived.yaml"
    assert main(["thresholds", str(path), "--out", str(out)]) == 0
    thr = th.load(out)
    assert thr.stats["method"] == "sessions" and thr.n_frames == 3 and thr.eps > 0
    assert "from sessions" in out.read_text().splitlines()[0]
    # the frames it used are the ones the loop decided on in that run
    decided = [d for d in run.closed.decisions if d.verdict.value in st.DECIDED and math.isfinite(d.error)]
    assert thr.stats["frames"] == len(decided) > 5
    # bad input: one line, exit 2
    capsys.readouterr()
    assert main(["thresholds", str(tmp / "none.mcap"), "--out", str(out)]) == 2
    bad = tmp / "bad.mcap"
    bad.write_bytes(b"not an mcap file")
    assert main(["thresholds", str(bad), "--out", str(out)]) == 2
    assert main(["thresholds", str(path), "--out", str(out), "--margin", "0.9"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 3 and all("Traceback" not in e for e in err)
