"""Recovery end to end on the lock-step dry run (issue 13 item 4): the shape diverges in stage II
or III, the arm rests, the re-plan starts from the observed shape and the job ends placed or in a
FAULT that says why; a DONE with the tip off the target is never a silent success. Each test
asserts on the session's events and the simulated strip's own report (the judge), not only on
the exit state. Faults are injected into the simulated strip (cell/world.py's rod), the cell
only sees them through the camera."""
from __future__ import annotations

import math

import numpy as np
import pytest
from _cell_util import JOBS, make_run, write_config

from cell.session import read_session
from cell.supervisor import State

EPS = 8.0   # write_config's thresholds


def _slippery_job(tmp_path, mu=0.2):
    """default.yaml on a tray whose friction the job gives as ``mu``: its plans lean the contact
    force up to 6 deg off the normal (the bundled jobs' 7 deg stay inside the cone of a tray with
    40 % less friction than they say, so nothing slips while held there)."""
    text = (JOBS / "default.yaml").read_text()
    text = text.replace("mu_dlo_tray: 0.6, mu_tray_table: 0.5", f"mu_dlo_tray: {mu}, mu_tray_table: {mu}")
    assert f"mu_dlo_tray: {mu}" in text
    p = tmp_path / "slippery.yaml"
    p.write_text(text.replace("name: default", "name: slippery"))
    return p


def _push(box, amp, stage, after, whole=False):
    """A fault: ``after`` nodes into ``stage`` of the first plan the simulated strip is pushed along
    the plane's x: its free part by a half sine of amplitude ``amp`` (the fingers' end kept), or
    with ``whole`` what lies on the tray is moved ``amp`` along it (its contacts' stick anchors
    moved, the rod's own equilibrium settles the rest)."""
    def when(run):
        if run.plan is None or run.recoveries:
            return False
        idx = [j for j, n in enumerate(run.plan.nodes) if n.stage == stage]
        return bool(idx) and run.streamer.node_index() >= idx[0] + after

    def push():
        w = box["run"].p.world
        with w._lock:
            s = w.strip
            if whole:
                on = np.isfinite(s.anchor)
                assert on.any(), "nothing on the tray to push"
                s.anchor[on] += amp
                s._equilibrate()
                return
            p = s.nodes()[: s.N + 1].copy()
            u = s.s[: s.N + 1] / s.Lf
            p[:, 0] += amp * np.sin(np.pi * u)
            s.reset(w.gripper_in_plane(), p)
    return when, push


def _run(tmp_path, job=JOBS / "default.yaml", push=None, **cfg):
    box = {}
    faults = [(*push(box), "push")] if push is not None else []
    run, _parts, sess = make_run(job, write_config(tmp_path, **cfg), tmp_path / "s.mcap", faults=faults)
    box["run"] = run
    res = run.run()
    sess.close()
    d = read_session(tmp_path / "s.mcap")
    return res, [m for _, m in d.topic("/cell/events")], d


def _kinds(ev, kind):
    return [m for m in ev if m["kind"] == kind]


def _over_eps(d, stage):
    return [m for _, m in d.topic("/vision/errors") if m["stage"] == stage and m["weighted"] is not None
            and math.isfinite(m["weighted"]) and m["weighted"] > EPS]


def _rested_then(res):
    """Every RECOVER was entered from a placing state and left for a plan or a FAULT."""
    rec = [i for i, t in enumerate(res.transitions) if t.dst is State.RECOVER]
    assert rec, "no recovery"
    for i in rec:
        nxt = res.transitions[i + 1]
        assert nxt.src is State.RECOVER and nxt.dst in (State.TRANSPORT, State.TIP_ROLL, State.LAY, State.FAULT)
    return rec


@pytest.mark.slow
def test_a_wrong_bow_at_the_touch_is_lifted_and_touched_again(tmp_path):
    """(a) pushed toward the bow the plan does not take just after the touch: the strip holds the
    other bow (error over eps, perception's fit from the planned bow gives up); at rest the cell
    sees the other branch, lifts the strip back to hanging and touches again."""
    res, ev, d = _run(tmp_path, push=lambda box: _push(box, -0.01, 2, 1))
    assert _kinds(ev, "fault_injected")
    # the divergence is seen in stage II: the accuracy error over eps, or first the tip pushed
    # along the tray (the slip watch), whichever comes first; the wrong bow is then seen at rest
    slid = [m for m in _kinds(ev, "friction_identified") if m["recovery"] == 1]
    assert _over_eps(d, 2) or slid, "stage II's divergence was seen neither as an error over eps nor as a slip"
    _rested_then(res)
    wb = _kinds(ev, "wrong_bow")
    assert wb and wb[0]["observed_bow"] * wb[0]["planned_sign"] < 0 and abs(wb[0]["observed_bow"]) > 0.003
    rp = _kinds(ev, "replanned")
    assert rp and rp[0]["source"] == "unpress" and rp[0]["observed"]["stage"] == 1
    # placed: the judge (the simulated strip) has the tip on the target, flat, unfolded. Its slip
    # count keeps what the tip slid in the other bow before the recovery (a few mm), so its
    # "success" (slip <= 1 mm over the whole job) is not asked for here
    assert res.state is State.DONE, res.reason
    pl = res.placement
    assert pl["tip_error"] <= 0.005 and pl["flat"] and not pl["folded"], pl
    assert pl["laid_check"]["ok"] is True


@pytest.mark.slow
def test_a_slip_re_plans_with_the_friction_it_shows(tmp_path):
    """(b) the tray has 60 % less friction than the job says: the tip slides ~0.1 m while held.
    The friction the slip shows bounds the true one from above and the re-plan uses less; with
    this plan's force angles and the planner's 5 deg cone margin no plan exists for it, so the
    job ends in a FAULT that names the friction, the strip lifted off the tray."""
    res, ev, _d = _run(tmp_path, job=_slippery_job(tmp_path), sim={"model_error": {"friction_scale": 0.4}})
    _rested_then(res)
    fid = _kinds(ev, "friction_identified")
    assert fid, "no friction identified from the slip"
    mu_true = 0.2 * 0.4
    assert fid[0]["mu_upper"] > mu_true and fid[0]["mu"] < 0.2 and abs(fid[0]["slip_m"]) > 0.003
    assert fid[0]["mu_upper"] < 1.5 * mu_true          # the bound is informative, not just below the job's
    if res.state is State.FAULT:
        assert "friction" in res.reason and "lifted" in res.reason, res.reason
        assert not res.placement["released"]
    else:
        assert res.state is State.DONE and res.success, res.reason


@pytest.mark.slow
def test_done_with_the_tip_off_target_says_so(tmp_path):
    """40 % less friction than the job says: nothing slips while held, but the strip springs
    ~16 mm when the fingers open. The cell's own look at the laid strip says so."""
    res, ev, _d = _run(tmp_path, job=_slippery_job(tmp_path), sim={"model_error": {"friction_scale": 0.6}})
    lc = _kinds(ev, "laid_check")
    assert lc and lc[0]["seen"] >= 1, "the laid strip was not looked at"
    assert res.state is State.DONE
    true_err = res.placement["tip_error"]
    assert true_err > 0.008                             # the judge: the simulated strip's own tip
    assert abs(abs(lc[0]["error"]) - true_err) < 0.003   # the cell's view agrees to perception's few mm
    assert lc[0]["ok"] is False and not res.success and "NOT PLACED" in res.reason, res.reason


@pytest.mark.slow
def test_a_push_mid_stage_iii_is_seen_and_the_strip_placed_from_the_observed_shape(tmp_path):
    """(c) mid stage III the laid part is pushed 15 mm along the tray. Either the push holds long
    enough for the camera to see it, and the cell rests, re-plans stage III from the observed shape
    (not a re-touch: rolling on lays the tip on the target) and the judge finds the strip on the
    target, flat; or the strip springs back under the plan's own contact force before the next
    frames (the plan with the hand-over's wider friction margin, planning/constraints.py, does:
    the rod's tip is 2.5 mm off one frame after the push), and then the cell must neither recover
    nor see an error over eps, and the judge must find the tip back on the target. What may never
    happen: a push that holds and goes unseen. Known weakness: the tip's motion is read as a slip
    (the friction lowered for the re-plan), which is conservative, not as the push it was."""
    res, ev, d = _run(tmp_path, push=lambda box: _push(box, 0.015, 3, 8, whole=True))
    fi = _kinds(ev, "fault_injected")
    assert fi
    pl = res.placement
    if not any(t.dst is State.RECOVER for t in res.transitions):
        t_push = fi[0]["t"]
        after = [np.asarray(m["shape"])[0, 0] for t, m in d.topic("/sim/truth") if t > t_push][:3]
        before = [np.asarray(m["shape"])[0, 0] for t, m in d.topic("/sim/truth") if t <= t_push][-1]
        assert after and abs(after[-1] - before) < 0.005, \
            f"the push held ({(after[-1] - before) * 1e3:+.1f} mm three frames on) and the cell did not recover"
        assert not _over_eps(d, 3), "the error crossed eps in stage III and the cell did not recover"
        assert res.state is State.DONE and pl["tip_error"] <= 0.005 and pl["flat"] and not pl["folded"], pl
        return
    rec = _rested_then(res)
    # the slip watch sees the tip move two frames after the push, before the accuracy error
    # reaches eps (the push moves the strip without bending it much)
    cause = res.transitions[rec[0]].cause
    assert _over_eps(d, 3) or "the tip slid" in cause, cause
    assert not _kinds(ev, "tip_off"), "the tip at rest was off the pin: this case expects it within tolerance"
    rp = _kinds(ev, "replanned")
    assert rp and rp[0].get("source") != "unpress" and rp[0]["observed"]["stage"] == 3, rp
    if res.state is State.FAULT:
        assert "re-plan failed" in res.reason or "recoveries used" in res.reason, res.reason
    else:
        # placed on the target, flat, unfolded by the judge; its slip count (<= 1 mm for its
        # "success") holds the push itself, so "success" is not asked for here
        assert res.state is State.DONE, res.reason
        assert pl["tip_error"] <= 0.005 and pl["flat"] and not pl["folded"], pl
        assert pl["laid_check"]["ok"] is True


@pytest.mark.slow
def test_a_natural_curl_against_the_plan_is_turned_after_two_wrong_bows_and_placed(tmp_path):
    """(a, rest curvature) a curl of -0.008 rad, below what LOAD can tell from straight (so the
    wrist is not turned for it), takes the other bow at the touch. The cell lifts the strip and
    touches again; the curl takes the other bow again (its own choice, not a push), so the cell
    turns the wrist by pi, which mirrors the curl into the planned bow, and places the strip."""
    res, ev, d = _run(tmp_path, sim={"model_error": {"rest_curvature": -0.008}})
    curl = _kinds(ev, "curl_measured")
    assert curl and not curl[0].get("tool_turned"), "LOAD turned the wrist: the curl was seen"
    assert _over_eps(d, 2), "the accuracy error never crossed eps in stage II"
    _rested_then(res)
    wb = _kinds(ev, "wrong_bow")
    assert [w["again"] for w in wb] == [False, True]
    assert all(w["observed_bow"] * w["planned_sign"] < 0 for w in wb)
    assert [m["source"] for m in _kinds(ev, "replanned")] == ["unpress", "unpress"]
    turn = _kinds(ev, "bow_turn")
    assert len(turn) == 1 and turn[0]["tool_turned"], turn
    assert res.state is State.DONE, res.reason
    pl = res.placement
    assert pl["success"] and pl["tip_error"] <= 0.003 and pl["slip"] < 0.001, pl
