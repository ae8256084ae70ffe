"""studio.io.camera.CameraSource -- a generated video file stands in for the camera."""

from __future__ import annotations

import threading
import time

import numpy as np
import pytest

from studio.errors import VideoError
from studio.io.camera import CameraSource, CapturedFrame
from studio.io.synthvideo import read_frame_code, synth_frame, write_test_video

W, H = 160, 120


@pytest.fixture(scope="module")
def clip(tmp_path_factory):
    """50 frames at 25 fps: 2 s of "camera" when paced."""
    return write_test_video(tmp_path_factory.mktemp("camera") / "camera.mp4", 50, 25, (W, H))


def _wait_until(predicate, timeout=10.0):
    deadline = time.perf_counter() + timeout
    while not predicate():
        if time.perf_counter() > deadline:
            raise AssertionError("condition not reached")
        time.sleep(0.005)


def test_paced_file_plays_at_its_frame_rate(clip):
    start = time.perf_counter()
    with CameraSource(clip, pace=True) as cam:
        assert cam.is_file and cam.fps == 25.0 and (cam.width, cam.height) == (W, H)
        seen = list(cam.iter_frames(timeout=2.0))
        elapsed = time.perf_counter() - start
        assert cam.ended
        assert cam.captured == 50
        assert cam.captured == cam.consumed + cam.dropped
    # 50 frames at 25 fps take 2 s; unpaced decoding of this clip takes a few milliseconds
    assert elapsed >= 1.5
    assert seen[-1].index == 49
    assert seen[-1].capture_ts - start >= 1.5  # frame 49 is due 49 / 25 s after frame 0
    indices = [f.index for f in seen]
    assert indices == sorted(set(indices))


def test_frames_are_rgb_and_numbered(clip):
    with CameraSource(clip, pace=False) as cam:
        frame = cam.latest(timeout=5.0)
    assert isinstance(frame, CapturedFrame)
    assert frame.rgb.shape == (H, W, 3) and frame.rgb.dtype == np.uint8
    assert read_frame_code(frame.rgb) == frame.index
    # RGB order, not OpenCV's BGR
    assert np.abs(frame.rgb.astype(int) - synth_frame(frame.index, W, H)).mean() < 4.0


def test_slow_consumer_gets_the_newest_frame_and_drops_are_counted(clip):
    with CameraSource(clip, pace=False) as cam:
        first = cam.latest(timeout=5.0)
        _wait_until(lambda: cam.ended)  # a consumer busy while the whole file is captured
        newest = cam.latest(timeout=5.0)
        assert cam.latest(timeout=0.5) is None  # ended and drained
        assert newest.index == 49  # the newest frame, not the oldest of a backlog
        assert read_frame_code(newest.rgb) == 49
        assert first.index < 49
        assert (cam.captured, cam.consumed, cam.dropped) == (50, 2, 48)


def test_stop_counts_unconsumed_frame_as_dropped(clip):
    cam = CameraSource(clip, pace=False)
    _wait_until(lambda: cam.ended)
    assert cam.stop()
    assert not cam.running
    assert (cam.captured, cam.consumed, cam.dropped) == (50, 0, 50)
    assert cam.latest(timeout=0.1) is None


def test_source_that_cannot_be_opened(tmp_path):
    with pytest.raises(VideoError, match="not found") as e:
        CameraSource(tmp_path / "missing.mp4")
    assert "missing.mp4" in str(e.value)
    text = tmp_path / "notes.mp4"
    text.write_text("not a video\n" * 100)
    with pytest.raises(VideoError, match="notes.mp4"):
        CameraSource(text)
    with pytest.raises(VideoError, match="camera 99"):
        CameraSource(99)
    with pytest.raises(VideoError, match="folder"):
        CameraSource(str(tmp_path))


class _FakeCamera:
    """A capture that delivers ``n_good`` frames, then fails (or raises) on every read."""

    def __init__(self, n_good=3, raise_after=False, idle=None):
        self.n_good = n_good
        self.raise_after = raise_after
        self.idle = idle  # an Event: read() waits on it briefly and then fails
        self.reads = 0
        self.released = False

    def isOpened(self):  # noqa: N802
        return True

    def get(self, prop):
        return 0.0

    def read(self):
        self.reads += 1
        if self.idle is not None:
            self.idle.wait(0.02)
            return False, None
        if self.reads <= self.n_good:
            return True, np.full((H, W, 3), self.reads, np.uint8)
        if self.raise_after:
            raise RuntimeError("driver crashed")
        return False, None

    def release(self):
        self.released = True


def test_camera_that_vanishes_raises_cleanly():
    fake = _FakeCamera(n_good=3)
    cam = CameraSource(7, open_capture=lambda source: fake, max_failures=5)
    frames = []
    with pytest.raises(VideoError, match="camera 7") as e:
        while True:
            frame = cam.latest(timeout=5.0)
            assert frame is not None, "latest() timed out instead of raising"
            frames.append(frame)
    assert "stopped delivering frames" in str(e.value)
    assert 1 <= len(frames) <= 3 and frames[-1].index == 2
    assert cam.error is not None and "camera 7" in str(cam.error)
    with pytest.raises(VideoError):  # raised again, every time
        cam.latest(timeout=0.1)
    assert cam.stop() and fake.released and not cam.running
    assert cam.captured == cam.consumed + cam.dropped == 3


def test_capture_exception_becomes_error():
    fake = _FakeCamera(n_good=2, raise_after=True)
    with CameraSource(0, open_capture=lambda source: fake) as cam:
        _wait_until(lambda: not cam.running)
        assert "driver crashed" in str(cam.error)
        assert cam.latest(timeout=1.0).index == 1  # the frame captured before the failure
        with pytest.raises(VideoError, match="camera 0"):
            cam.latest(timeout=1.0)
    assert fake.released


def test_timeout_and_stop_while_waiting():
    idle = threading.Event()
    fake = _FakeCamera(idle=idle)
    cam = CameraSource(3, open_capture=lambda source: fake, max_failures=10**9)
    assert cam.latest(timeout=0.1) is None  # nothing arrived: a timeout, not an error
    assert cam.error is None and cam.running
    result = []
    waiter = threading.Thread(target=lambda: result.append(cam.latest()))
    waiter.start()  # waits without a timeout ...
    time.sleep(0.05)
    assert cam.stop()  # ... and stop() wakes it
    waiter.join(5.0)
    assert not waiter.is_alive() and result == [None]
    idle.set()


def test_open_failure_of_custom_capture():
    class Closed(_FakeCamera):
        def isOpened(self):  # noqa: N802
            return False

    with pytest.raises(VideoError, match="camera 5: cannot be opened"):
        CameraSource(5, open_capture=lambda source: Closed())
    with pytest.raises(VideoError, match="boom"):
        CameraSource(5, open_capture=lambda source: (_ for _ in ()).throw(OSError("boom")))


def test_digit_string_is_a_camera_index():
    fake = _FakeCamera(n_good=1)
    opened = []

    def factory(source):
        opened.append(source)
        return fake

    with CameraSource("2", open_capture=factory, max_failures=1) as cam:
        assert cam.source == 2 and not cam.is_file
    assert opened == [2]
