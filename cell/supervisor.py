"""The cell's supervisor: an explicit state machine with one transition table.

Every state change goes through ``Supervisor.fire(event, cause)`` and is
recorded (time, from, event, to, cause), so a session shows why the cell did
what it did. A safety trip or a lost link goes to FAULT from every active
state; FAULT (like DONE and ABORT) is left only by an operator RESET.

PAUSED returns to the state it was entered from: the table names the
history pseudo-state ``HISTORY`` for that (the statechart convention), the
supervisor resolves it to the remembered state.
"""
from __future__ import annotations

from collections.abc import Callable
from dataclasses import asdict, dataclass
from enum import Enum


class State(str, Enum):
    IDLE = "IDLE"
    CONNECT = "CONNECT"
    HOME = "HOME"
    LOAD = "LOAD"            # open, operator inserts the strip, close, object detected, length measured
    PLAN = "PLAN"
    TRANSPORT = "TRANSPORT"  # stage I
    TIP_ROLL = "TIP_ROLL"    # stage II
    LAY = "LAY"              # stage III
    RELEASE = "RELEASE"
    RETREAT = "RETREAT"
    DONE = "DONE"
    RECOVER = "RECOVER"      # decelerate to rest, re-plan from the observed state
    PAUSED = "PAUSED"
    FAULT = "FAULT"
    ABORT = "ABORT"


class Event(str, Enum):
    START = "START"                    # operator starts a job
    CONNECTED = "CONNECTED"            # connect checks passed
    CONNECT_FAILED = "CONNECT_FAILED"
    HOMED = "HOMED"
    LOADED = "LOADED"                  # strip grasped, object detected, hanging length measured
    LOAD_FAILED = "LOAD_FAILED"        # no object detected / strip not seen
    ENTER_TRANSPORT = "ENTER_TRANSPORT"  # the executed node's stage: 1
    ENTER_TIP_ROLL = "ENTER_TIP_ROLL"    # 2
    ENTER_LAY = "ENTER_LAY"              # 3
    PLAN_FAILED = "PLAN_FAILED"
    PATH_END = "PATH_END"              # last node reached: fingers a clearance above the tray
    RELEASED = "RELEASED"
    RETRACTED = "RETRACTED"
    DIVERGED = "DIVERGED"              # accuracy error > eps for N frames
    RECOVERY_EXHAUSTED = "RECOVERY_EXHAUSTED"
    PAUSE = "PAUSE"
    RESUME = "RESUME"
    STOP = "STOP"                      # operator stop (Ctrl-C): robot to rest, job abandoned
    SAFETY_TRIP = "SAFETY_TRIP"        # protective/emergency stop, gate or monitor trip
    LINK_LOST = "LINK_LOST"            # robot, gripper or camera stream lost
    RESET = "RESET"                    # operator reset


HISTORY = "HISTORY"  # pseudo-state: the state PAUSED was entered from

TERMINAL = frozenset({State.DONE, State.FAULT, State.ABORT})
ACTIVE = frozenset(set(State) - TERMINAL - {State.IDLE})
MOTION = frozenset({State.HOME, State.TRANSPORT, State.TIP_ROLL, State.LAY, State.RETREAT})
PLACING = frozenset({State.TRANSPORT, State.TIP_ROLL, State.LAY})
STAGE_STATE = {1: State.TRANSPORT, 2: State.TIP_ROLL, 3: State.LAY}
STAGE_EVENT = {1: Event.ENTER_TRANSPORT, 2: Event.ENTER_TIP_ROLL, 3: Event.ENTER_LAY}


def _table() -> dict[tuple[State, Event], State | str]:
    S, E = State, Event
    t: dict[tuple[State, Event], State | str] = {
        (S.IDLE, E.START): S.CONNECT,
        (S.CONNECT, E.CONNECTED): S.HOME,
        (S.CONNECT, E.CONNECT_FAILED): S.FAULT,
        (S.HOME, E.HOMED): S.LOAD,
        (S.LOAD, E.LOADED): S.PLAN,
        (S.LOAD, E.LOAD_FAILED): S.ABORT,
        (S.PLAN, E.PLAN_FAILED): S.ABORT,
        (S.RECOVER, E.PLAN_FAILED): S.FAULT,   # mid-placement: the strip is on the tray
        (S.RECOVER, E.RECOVERY_EXHAUSTED): S.FAULT,
        (S.RELEASE, E.RELEASED): S.RETREAT,
        (S.RETREAT, E.RETRACTED): S.DONE,
        (S.PAUSED, E.RESUME): HISTORY,
    }
    # A plan (fresh or re-planned) starts in whatever stage its first node is in.
    for src in (S.PLAN, S.RECOVER):
        for stage, ev in STAGE_EVENT.items():
            t[(src, ev)] = STAGE_STATE[stage]
    # Stages advance forward only; a stage may be skipped (a re-plan from stage III).
    for a in (1, 2, 3):
        for b in (1, 2, 3):
            if b > a:
                t[(STAGE_STATE[a], STAGE_EVENT[b])] = STAGE_STATE[b]
        t[(STAGE_STATE[a], E.PATH_END)] = S.RELEASE
        t[(STAGE_STATE[a], E.DIVERGED)] = S.RECOVER
    for s in MOTION:
        t[(s, E.PAUSE)] = S.PAUSED
    for s in ACTIVE:
        t[(s, E.SAFETY_TRIP)] = S.FAULT
        t[(s, E.LINK_LOST)] = S.FAULT
        t[(s, E.STOP)] = S.ABORT
    t[(S.IDLE, E.STOP)] = S.ABORT
    for s in TERMINAL:
        t[(s, E.RESET)] = S.IDLE
    return t


TRANSITIONS: dict[tuple[State, Event], State | str] = _table()


class TransitionError(RuntimeError):
    """An event the table has no entry for in the current state (a bug in the caller)."""


@dataclass(frozen=True)
class Transition:
    t: float
    src: State
    event: Event
    dst: State
    cause: str

    def to_json(self) -> dict:
        d = asdict(self)
        d.update(src=self.src.value, event=self.event.value, dst=self.dst.value)
        return d


class Supervisor:
    """Holds the state; ``fire`` looks the event up in TRANSITIONS and records the change."""

    def __init__(self, clock: Callable[[], float] = lambda: 0.0,
                 on_transition: Callable[[Transition], None] | None = None):
        self.state = State.IDLE
        self.history: list[Transition] = []
        self._clock = clock
        self._listeners = [on_transition] if on_transition else []
        self._paused_from: State | None = None

    def subscribe(self, fn: Callable[[Transition], None]) -> None:
        self._listeners.append(fn)

    def can(self, event: Event) -> bool:
        return (self.state, event) in TRANSITIONS

    def fire(self, event: Event, cause: str = "") -> State:
        key = (self.state, event)
        if key not in TRANSITIONS:
            raise TransitionError(f"no transition from {self.state.value} on {event.value} ({cause})")
        dst = TRANSITIONS[key]
        if dst == HISTORY:
            dst = self._paused_from or State.FAULT
            self._paused_from = None
        if dst is State.PAUSED:
            self._paused_from = self.state
        rec = Transition(float(self._clock()), self.state, event, State(dst), cause)
        self.state = rec.dst
        self.history.append(rec)
        for fn in self._listeners:
            fn(rec)
        return self.state

    def try_fire(self, event: Event, cause: str = "") -> bool:
        """Fire when the table allows it (trips arriving in a terminal state are dropped)."""
        if not self.can(event):
            return False
        self.fire(event, cause)
        return True

    @property
    def active(self) -> bool:
        return self.state in ACTIVE

    @property
    def terminal(self) -> bool:
        return self.state in TERMINAL

    def reason(self) -> str:
        """The cause of the last transition into the current state."""
        return self.history[-1].cause if self.history else ""
