"""Gripper: the mock's motion and object detection on simulated time; the real URCap client against the
fake URCap server on loopback (protocol, e-stop, timeouts, refusals)."""
import socket
import time

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from drivers.clock import SimClock
from drivers.fake_urcap import FakeURCap
from drivers.gripper import STROKE, GripperError, ObjectStatus, pos_from_width, width_from_pos
from drivers.mock_gripper import FULL_STROKE_TIME, GripperModel, MockGripper
from drivers.robotiq import RobotiqURCap


def mock(object_width=None, listener=None):
    clock = SimClock()
    g = MockGripper(clock, object_width=object_width, listener=listener, activation_time=0.5)
    g.connect()
    return clock, g


def test_width_and_position_are_inverse():
    for w in (0.0, 0.01, 0.03, 0.085):
        assert width_from_pos(pos_from_width(w)) == pytest.approx(w, abs=STROKE / 230)
    assert width_from_pos(0) == STROKE and width_from_pos(255) == 0.0


def test_mock_activation_takes_its_time_and_moves_need_it():
    clock, g = mock()
    with pytest.raises(GripperError, match="activation"):
        g.move(100)
    g.activate()
    assert g.state().activated
    assert clock.now() == pytest.approx(0.5, abs=0.01)


def test_full_stroke_at_max_speed_takes_about_0_7_s_and_slow_is_slower():
    clock, g = mock()
    g.activate()
    t0 = clock.now()
    g.close(force=50, speed=255)
    st = g.wait()
    assert st.object_status == ObjectStatus.AT_POSITION and st.pos == 255
    t_fast = clock.now() - t0
    assert t_fast == pytest.approx(FULL_STROKE_TIME * 255 / 230, rel=0.05)
    t0 = clock.now()
    g.open(speed=0)
    g.wait(timeout=10.0)
    assert clock.now() - t0 > 5 * t_fast


def test_closing_on_the_strip_stops_at_its_width_and_tells_the_listener():
    events = []
    _clock, g = mock(object_width=0.012, listener=lambda ev, t, w: events.append((ev, t, w)))
    g.activate()
    g.close(force=20, speed=128)
    st = g.wait()
    assert st.object_detected and st.object_status == ObjectStatus.OBJECT_CLOSING
    assert st.width == pytest.approx(0.012, abs=0.0005)
    assert events and events[0][0] == "grasp" and events[0][2] == pytest.approx(0.012, abs=0.0005)
    g.open()
    st = g.wait()
    assert not st.object_detected and st.pos == 0
    assert [e[0] for e in events] == ["grasp", "release"]
    assert events[1][1] > events[0][1]


def test_mock_faults_and_estop_are_reported():
    clock, g = mock()
    g.activate()
    g.close()
    clock.advance(0.1)
    g.inject("fault", code=0x0E)
    st = g.state()
    assert st.fault == 0x0E and "overcurrent" in st.fault_text and not st.moving
    with pytest.raises(GripperError, match="overcurrent"):
        g.wait()
    g.inject("clear")
    g.inject("estop")
    assert g.state().estopped
    with pytest.raises(GripperError, match="e-stopped"):
        g.open()


def test_bad_arguments_are_rejected():
    _clock, g = mock()
    g.activate()
    for bad in (-1, 256, 3.7e9, float("nan"), True, "10"):
        with pytest.raises(ValueError):
            g.move(bad)


# -- the real client against the fake URCap --------------------------------------------------------
@pytest.fixture
def urcap():
    model = GripperModel(activation_time=0.2)
    with FakeURCap(model) as srv:
        yield srv


def client(srv, timeout=1.0):
    c = RobotiqURCap(*srv.address, timeout=timeout, poll=0.01)
    c.connect()
    return c


def test_client_speaks_the_urcap_text_protocol(urcap):
    c = client(urcap)
    c.activate()
    assert "SET ACT 1" in urcap.requests and "GET STA" in urcap.requests
    assert c.state().activated
    c.move(200, speed=255, force=100)
    assert "SET POS 200 SPE 255 FOR 100 GTO 1" in urcap.requests
    st = c.wait(timeout=3.0)
    assert st.pos == 200 and st.requested == 200 and st.object_status == ObjectStatus.AT_POSITION
    c.disconnect()


def test_client_sees_the_object(urcap):
    urcap.model.object_width = 0.02
    c = client(urcap)
    c.activate()
    c.close(force=30, speed=255)
    st = c.wait(timeout=3.0)
    assert st.object_detected and st.width == pytest.approx(0.02, abs=0.001)


def test_client_reports_an_estopped_gripper(urcap):
    c = client(urcap)
    c.activate()
    urcap.model.estopped = True
    assert c.get("POS") is None
    assert c.state().estopped
    with pytest.raises(GripperError, match="refused"):
        c.move(10)


def test_client_times_out_on_a_silent_urcap(urcap):
    urcap.silent = True
    c = client(urcap, timeout=0.2)
    t0 = time.monotonic()
    with pytest.raises(GripperError, match="no reply within 0.2 s"):
        c.get("STA")
    assert time.monotonic() - t0 < 1.0
    assert not c.connected


def test_client_reports_a_dropped_connection(urcap):
    c = client(urcap)
    c.get("STA")
    urcap.drop_all()
    with pytest.raises(GripperError, match="closed the connection|socket error"):
        c.get("STA")


def test_client_reports_nobody_listening():
    s = socket.socket()
    s.bind(("127.0.0.1", 0))
    port = s.getsockname()[1]
    s.close()
    c = RobotiqURCap("127.0.0.1", port, timeout=0.5)
    with pytest.raises(GripperError, match="cannot connect"):
        c.connect()


def test_client_rejects_unexpected_replies(urcap):
    c = client(urcap)
    with pytest.raises(GripperError, match="unexpected reply"):
        c.get("XYZ")
    with pytest.raises(GripperError, match="refused"):
        c.set(XYZ=1)


def test_strip_listener_releases_the_simulated_strip_when_the_fingers_open():
    from drivers.mock_gripper import strip_listener

    class Strip:
        held = True
        released_at = None

        def release(self, t):
            self.held, self.released_at = False, t
    strip = Strip()
    clock, g = mock(object_width=0.01, listener=strip_listener(strip))
    g.activate()
    g.close()
    g.wait()
    assert strip.held
    g.open()
    g.wait()
    assert not strip.held and strip.released_at is not None and strip.released_at <= clock.now()


@settings(max_examples=40, deadline=None)
@given(st.lists(st.tuples(st.integers(0, 255), st.integers(0, 255), st.floats(0.0, 0.5)), min_size=1, max_size=8),
       st.one_of(st.none(), st.floats(0.0, 0.085)))
def test_model_positions_stay_in_range_and_never_pass_the_object(cmds, width):
    m = GripperModel(object_width=width, activation_time=0.0)
    m.set({"ACT": 1})
    m.step(0.01)
    contact = None if width is None else pos_from_width(width)
    for pos, spe, wait in cmds:
        start = m.pos
        m.set({"POS": pos, "SPE": spe, "FOR": 50, "GTO": 1})
        t = 0.0
        while t < wait:
            m.step(0.005)
            t += 0.005
            assert 0 <= m.pos <= 255
            if contact is not None and start <= contact:
                assert m.pos <= contact + 1e-9          # closing never goes through the strip
        # it moves no faster than its speed setting allows
        assert abs(m.pos - start) <= m.rate() * (wait + 0.005) + 1e-9
