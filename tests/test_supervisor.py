"""The supervisor's transition table, enumerated: every (state, event) pair."""
from __future__ import annotations

import itertools

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from cell.supervisor import (
    ACTIVE,
    HISTORY,
    MOTION,
    TERMINAL,
    TRANSITIONS,
    Event,
    State,
    Supervisor,
    TransitionError,
)


def _at(state: State, paused_from: State = State.TRANSPORT) -> Supervisor:
    sup = Supervisor()
    sup.state = state
    if state is State.PAUSED:
        sup._paused_from = paused_from
    return sup


@pytest.mark.parametrize("state,event", list(itertools.product(State, Event)))
def test_every_pair_follows_the_table(state, event):
    sup = _at(state)
    key = (state, event)
    if key not in TRANSITIONS:
        with pytest.raises(TransitionError):
            sup.fire(event, "enumerated")
        assert sup.state is state and sup.history == []
        assert sup.try_fire(event) is False
        return
    dst = sup.fire(event, "enumerated")
    expect = State.TRANSPORT if TRANSITIONS[key] == HISTORY else TRANSITIONS[key]
    assert dst is expect
    rec = sup.history[-1]
    assert (rec.src, rec.event, rec.dst, rec.cause) == (state, event, expect, "enumerated")


@pytest.mark.parametrize("state", sorted(ACTIVE, key=lambda s: s.value))
def test_trip_and_link_loss_fault_every_active_state(state):
    for ev in (Event.SAFETY_TRIP, Event.LINK_LOST):
        sup = _at(state)
        assert sup.fire(ev, "protective stop") is State.FAULT
        assert sup.reason() == "protective stop"


def test_fault_is_left_only_by_reset():
    exits = {ev for (s, ev), d in TRANSITIONS.items() if s is State.FAULT}
    assert exits == {Event.RESET}
    assert TRANSITIONS[(State.FAULT, Event.RESET)] is State.IDLE


def test_terminal_states_ignore_trips():
    for s in TERMINAL:
        assert (s, Event.SAFETY_TRIP) not in TRANSITIONS
        assert (s, Event.START) not in TRANSITIONS


def test_every_state_is_reachable_from_idle():
    seen, frontier = {State.IDLE}, [State.IDLE]
    while frontier:
        s = frontier.pop()
        for (src, _), dst in TRANSITIONS.items():
            if src is s:
                targets = list(MOTION) if dst == HISTORY else [dst]
                for d in targets:
                    if d not in seen:
                        seen.add(d)
                        frontier.append(d)
    assert seen == set(State)


def test_happy_path_with_one_recovery_records_causes():
    sup = Supervisor(clock=iter(range(100)).__next__)
    log = []
    sup.subscribe(log.append)
    steps = [(Event.START, "job default"), (Event.CONNECTED, "checks ok"), (Event.HOMED, "at home"),
             (Event.LOADED, "length 0.180 m"), (Event.ENTER_TRANSPORT, "plan 120 nodes"),
             (Event.ENTER_TIP_ROLL, "node 40"), (Event.DIVERGED, "e=3.1>2.0 for 3 frames"),
             (Event.ENTER_TIP_ROLL, "replanned from stage 2"), (Event.ENTER_LAY, "node 80"),
             (Event.PATH_END, "last node"), (Event.RELEASED, "opened"), (Event.RETRACTED, "clear")]
    for ev, cause in steps:
        sup.fire(ev, cause)
    assert sup.state is State.DONE
    assert [r.cause for r in log] == [c for _, c in steps]
    assert [r.t for r in log] == list(range(len(steps)))
    assert [r.dst for r in log][6] is State.RECOVER


def test_pause_returns_to_the_state_it_came_from():
    for s in MOTION:
        sup = _at(s)
        sup.fire(Event.PAUSE, "operator")
        assert sup.state is State.PAUSED
        assert sup.fire(Event.RESUME, "operator") is s


def test_stages_never_go_backwards():
    order = {State.TRANSPORT: 1, State.TIP_ROLL: 2, State.LAY: 3}
    for (s, _), d in TRANSITIONS.items():
        if s in order and d in order:
            assert order[d] > order[s]


@settings(max_examples=200, deadline=None)
@given(st.lists(st.sampled_from(list(Event)), max_size=40))
def test_random_event_sequences_keep_a_consistent_history(events):
    sup = Supervisor()
    for ev in events:
        before = sup.state
        fired = sup.try_fire(ev, ev.value)
        if not fired:
            assert sup.state is before
    for a, b in zip(sup.history, sup.history[1:]):
        assert a.dst is b.src
        if a.dst is State.FAULT:
            assert b.event is Event.RESET


# -- the closed loop's decision (pure function of the estimates it is fed) ----------------------

def _loop(**kw):
    from cell.closed_loop import ClosedLoop, LoopParams
    return ClosedLoop(LoopParams(weights={"shape": 1000.0, "elastica": 10.0, "tangent": 50.0}, eps=5.0,
                                 n_frames=3, **kw))


def test_closed_loop_needs_n_consecutive_usable_frames_above_eps():
    import math

    from cell.closed_loop import Verdict
    loop = _loop()
    high = {"shape": 0.004, "elastica": 0.2, "tangent": 0.05}    # 4 + 2 + 2.5 = 8.5 > 5
    assert loop.update(1.0, 1.0, high, 0.9).verdict is Verdict.HIGH
    # an unusable frame in between neither counts nor clears the run
    assert loop.update(1.1, 1.1, {k: math.nan for k in high}, 0.9).verdict is Verdict.UNUSABLE
    assert loop.update(1.2, 1.2, high, 0.1).verdict is Verdict.UNUSABLE
    assert loop.update(1.3, 1.3, high, 0.9).verdict is Verdict.HIGH
    assert loop.update(2.0, 1.0, high, 0.9).verdict is Verdict.STALE     # 1 s old frame
    assert loop.update(1.5, 1.5, high, 0.9).verdict is Verdict.RECOVER


def test_elastica_term_is_left_out_only_for_nearly_straight_planned_nodes():
    from cell.closed_loop import Verdict
    loop = _loop(elastica_min_k=0.05)
    ill = {"shape": 0.001, "elastica": 0.9, "tangent": 0.01}        # 1 + 9 + 0.5: L~ unobservable
    d = loop.update(1.0, 1.0, ill, 0.9, planned_k=0.01)
    assert d.verdict is Verdict.OK and abs(d.error - 1.5) < 1e-9
    d = loop.update(1.1, 1.1, ill, 0.9, planned_k=0.3)
    assert d.verdict is Verdict.HIGH and abs(d.error - 10.5) < 1e-9
    d = loop.update(1.2, 1.2, ill, 0.9)                             # no planned k (stage I): all terms
    assert abs(d.error - 10.5) < 1e-9


def test_elastica_term_is_left_out_for_a_straight_stage_one_node_at_the_touch():
    """The plan's last transport node is a straight strip (k ~ 0.005); at the touch the strip
    already shows stage II and its L~ is as unobservable: that frame must not ask for a recovery.
    Sessions recorded before the rule (stages 2, 3 only) replay as they ran."""
    from cell.closed_loop import Verdict
    ill = {"shape": 0.001, "elastica": 0.9, "tangent": 0.01}
    loop = _loop(elastica_min_k=0.05)
    d = loop.update(1.0, 1.0, ill, 0.9, planned_k=0.005, planned_stage=1)
    assert d.verdict is Verdict.OK and abs(d.error - 1.5) < 1e-9
    old = _loop(elastica_min_k=0.05, elastica_min_k_stages=(2, 3))
    d = old.update(1.0, 1.0, ill, 0.9, planned_k=0.005, planned_stage=1)
    assert d.verdict is Verdict.HIGH and abs(d.error - 10.5) < 1e-9
    assert old.update(1.1, 1.1, ill, 0.9, planned_k=0.005, planned_stage=2).verdict is Verdict.OK
