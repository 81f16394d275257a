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
