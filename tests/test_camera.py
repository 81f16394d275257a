"""Cameras: the OpenCV reader on a recorded video file; the mock camera's timing, dropouts and frozen
frames on simulated time (with a fake renderer, and the real one when it exists)."""
import itertools
import time

import cv2
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from drivers.camera import Camera, Frame
from drivers.clock import SimClock
from drivers.mock_camera import MockCamera, world_scene
from drivers.opencv_camera import CameraError, OpenCVCamera

N_FRAMES, FPS, W, H = 40, 50.0, 64, 48


@pytest.fixture(scope="module")
def video(tmp_path_factory):
    path = tmp_path_factory.mktemp("cam") / "rec.avi"
    wr = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"MJPG"), FPS, (W, H))
    assert wr.isOpened()
    for i in range(N_FRAMES):
        wr.write(np.full((H, W, 3), 5 * i, np.uint8))   # the frame number, readable through JPEG
    wr.release()
    return str(path)


def frame_number(f: Frame) -> int:
    return round(float(f.image.mean()) / 5)


def test_reader_delivers_the_file_in_order_at_its_rate(video):
    cam = OpenCVCamera(video)
    assert isinstance(cam, Camera)
    t0 = time.monotonic()
    with cam:
        seen = []
        last = -1
        while True:
            f = cam.wait_frame(last, timeout=2.0)
            if f is None:
                break
            seen.append(f)
            last = f.index
    elapsed = time.monotonic() - t0
    assert cam.eof
    idx = [f.index for f in seen]
    assert idx == sorted(set(idx)) and idx[-1] == N_FRAMES - 1
    assert [frame_number(f) for f in seen] == idx              # the image is the frame it says it is
    assert all(b.t > a.t for a, b in itertools.pairwise(seen))
    assert all(b.source_t > a.source_t for a, b in itertools.pairwise(seen))
    assert elapsed > 0.7 * N_FRAMES / FPS                      # paced like a camera, not dumped
    assert len(seen) + cam.dropped == N_FRAMES                 # every frame is either seen or dropped
    assert seen[0].image.shape == (H, W, 3) and seen[0].image.dtype == np.uint8


def test_a_slow_consumer_gets_the_latest_frame_and_the_rest_count_as_dropped(video):
    with OpenCVCamera(video) as cam:
        taken = []
        while not cam.eof:
            time.sleep(0.1)                                    # 10 Hz consumer on a 50 Hz source
            f = cam.latest()
            if f is not None and (not taken or f.index != taken[-1].index):
                taken.append(f)
        f = cam.latest()
        if f.index != taken[-1].index:
            taken.append(f)
    assert cam.dropped >= N_FRAMES // 2
    assert len(taken) + cam.dropped == N_FRAMES
    assert taken[-1].dropped == cam.dropped
    assert all(b.index - a.index >= 2 for a, b in itertools.pairwise(taken[1:]))


def test_unpaced_looping_file_keeps_delivering(video):
    with OpenCVCamera(video, pace=False, loop=True) as cam:
        time.sleep(0.3)
        assert cam.frames_read > N_FRAMES                      # wrapped around
        assert not cam.eof and cam.running


def test_a_missing_source_fails_clearly(tmp_path):
    with pytest.raises(CameraError, match="cannot open"):
        OpenCVCamera(str(tmp_path / "nope.avi")).start()


# -- mock camera ---------------------------------------------------------------------------------
class FakeWorld:
    def __init__(self):
        self.x = 0.0

    def shape(self):
        s = np.linspace(0, 0.1, 11)
        return np.stack([s + self.x, np.zeros_like(s), np.zeros_like(s)], axis=1)


def fake_render(calls):
    def render(camera_model, strip_xy, dlo, extras, rng):
        calls.append((strip_xy.copy(), extras["t"]))
        img = np.zeros((8, 8, 3), np.uint8)
        img[:] = int(strip_xy[0, 0] * 1000) % 256
        return img
    return render


def mock_cam(fps=30.0):
    clock, world, calls = SimClock(), FakeWorld(), []
    cam = MockCamera(camera_model=object(), world=world, dlo=None, clock=clock, fps=fps,
                     render=fake_render(calls))
    return clock, world, calls, cam


def test_mock_frames_are_due_at_the_frame_rate_and_render_the_world():
    clock, world, calls, cam = mock_cam()
    assert isinstance(cam, Camera)
    assert cam.latest() is None
    cam.start()
    f0 = cam.latest()
    assert f0.index == 0 and f0.t == 0.0
    clock.advance(0.02)
    assert cam.latest() is f0                                  # the next frame is due at 33 ms
    world.x = 0.05
    clock.advance(0.02)
    f1 = cam.latest()
    assert f1.index == 1 and f1.t == pytest.approx(1 / 30)
    assert int(f1.image[0, 0, 0]) == 50                        # it rendered the moved strip
    assert len(calls) == 2 and calls[1][1] == f1.t


def test_mock_counts_frames_nobody_looked_at_as_dropped():
    clock, _world, calls, cam = mock_cam()
    cam.start()
    cam.latest()
    clock.advance(0.5)                                         # 15 frames later
    f = cam.latest()
    assert f.index == 15 and f.dropped == 14 and len(calls) == 2


def test_mock_dropout_and_frozen_frames():
    clock, world, _calls, cam = mock_cam()
    cam.start()
    cam.latest()
    cam.inject("dropout", duration=0.2)
    for _ in range(5):
        clock.advance(1 / 30)
        assert cam.latest().index == 0                         # nothing new during the dropout
    clock.advance(0.1)
    f = cam.latest()
    assert f.index > 5 and f.dropped >= 5
    cam.inject("frozen", duration=0.5)
    world.x = 0.09
    clock.advance(1 / 30)
    g = cam.latest()
    assert g.index == f.index + 1 and g.t > f.t
    assert np.array_equal(g.image, f.image)                    # new timestamp, same picture
    with pytest.raises(ValueError):
        cam.inject("smoke")


def test_mock_newest_frame_time_advances_without_a_render_and_stops_in_a_dropout():
    """What a staleness monitor reads while perception is busy: the newest frame the camera has,
    whether or not anyone took it, and nothing new while the camera drops out."""
    clock, _world, calls, cam = mock_cam()
    assert cam.newest_t() is None
    cam.start()
    cam.latest()
    clock.advance(0.25)
    assert cam.newest_t() == pytest.approx(7 / 30) and len(calls) == 1    # no render to know it
    f = cam.latest()
    cam.inject("dropout", duration=0.5)
    clock.advance(0.3)
    assert cam.newest_t() == f.t                                           # the last one before it
    clock.advance(0.3)
    assert cam.newest_t() > f.t + 0.5


def test_world_scene_tolerates_no_world():
    strip, extras = world_scene(None)
    assert strip.shape == (0, 3) and extras == {}


def test_mock_camera_renders_the_simulated_strip_with_the_real_renderer():
    pytest.importorskip("drivers.sim.render")
    from drivers.camera_model import looking_at_plane
    from planning.job import load_dlo_profile

    class Strip:                              # a hanging strip, 0.1 m, held at the top
        def __init__(self):
            self.x = 0.0
            self.gripper = np.array([0.0, 0.12, np.pi / 2])

        def shape(self):
            y = np.linspace(0.02, 0.12, 41)
            return np.stack([np.full_like(y, self.x), y, np.full_like(y, np.pi / 2)], axis=1)
    cam_model = looking_at_plane((-0.1, 0.1, 0.0, 0.15), width=160, height=120)
    world, clock = Strip(), SimClock()
    from drivers.sim.render import RenderStyle
    cam = MockCamera(cam_model, world, load_dlo_profile("salmon"), clock, fps=15, tray=(0.0, (-0.2, 0.2)),
                     style=RenderStyle.clean())
    cam.start()
    f = cam.latest()
    assert f.image.dtype == np.uint8 and f.image.shape == (120, 160, 3)
    world.x = 0.05
    clock.advance(1 / 15)
    g = cam.latest()
    assert g.index == 1
    # Clean style: only the strip moved, from the column of x = 0 to that of x = 0.05 (rows below the
    # gripper, which stayed).
    v = cam_model.project(np.array([[0.0, 0.06], [0.0, 0.03]]))[:, 1]
    rows = slice(int(min(v)), int(max(v)) + 1)
    diff = np.abs(g.image[rows].astype(int) - f.image[rows].astype(int)).sum(axis=(0, 2))
    cols = np.flatnonzero(diff > 0.2 * diff.max())
    u0 = cam_model.project(np.array([[0.0, 0.07]]))[0][0]
    u1 = cam_model.project(np.array([[0.05, 0.07]]))[0][0]
    assert abs(u1 - u0) > 10
    assert cols.size and np.all((np.abs(cols - u0) < 8) | (np.abs(cols - u1) < 8)), (cols, u0, u1)
    assert np.any(np.abs(cols - u0) < 8) and np.any(np.abs(cols - u1) < 8)


@settings(max_examples=40, deadline=None)
@given(st.lists(st.floats(0.0, 0.2), min_size=1, max_size=40), st.floats(5.0, 60.0))
def test_mock_frames_are_either_seen_or_dropped(gaps, fps):
    clock, _world, calls, cam = mock_cam(fps)
    cam.start()
    seen = set()
    for g in gaps:
        clock.advance(g)
        f = cam.latest()
        seen.add(f.index)
        assert f.t <= clock.now() + 1e-9 < f.t + 1 / fps + 2e-9   # the newest frame due, never a future one
    last = cam.latest()
    assert len(seen) + last.dropped == last.index + 1
    assert len(calls) == len(seen)                          # one render per frame looked at


class FakeCapture:
    """A VideoCapture stand-in: records settings, delivers ``good`` frames, then fails every read."""

    def __init__(self, source, *a, good=3):
        self.source, self.props, self.good, self.reads = source, {}, good, 0

    def isOpened(self):
        return True

    def set(self, prop, value):
        self.props[prop] = value
        return True

    def get(self, prop):
        return self.props.get(prop, 0.0)

    def grab(self):
        self.reads += 1
        return self.reads <= self.good

    def retrieve(self):
        return True, np.zeros((4, 4, 3), np.uint8)

    def release(self):
        pass


def test_device_settings_are_applied_and_a_dead_device_is_reported(monkeypatch):
    caps = []

    def make(source, *a):
        caps.append(FakeCapture(source))
        return caps[-1]
    monkeypatch.setattr(cv2, "VideoCapture", make)
    cam = OpenCVCamera(2, width=640, height=480, fps=30, exposure=-6, max_read_failures=5)
    cam.start()
    th = cam._thread
    th.join(timeout=2.0)
    props = caps[0].props
    assert caps[0].source == 2
    assert props[cv2.CAP_PROP_FRAME_WIDTH] == 640 and props[cv2.CAP_PROP_FRAME_HEIGHT] == 480
    assert props[cv2.CAP_PROP_FPS] == 30 and props[cv2.CAP_PROP_EXPOSURE] == -6
    assert not cam.running and "5 reads failed" in cam.error
    f = cam.latest()
    assert f.index == 2 and cam.frames_read == 3          # the last good frame stays, and ages
    cam.stop()
