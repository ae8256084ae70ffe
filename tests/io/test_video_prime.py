"""VideoReader(prime=True, threads=...) and the reader's yuv frames handed to the writer
without a copy: the same frames and the same file bytes as before, with fewer decodes and
copies (the export's hand-offs, issue 8)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

import studio.io.video as V
from studio.io.synthvideo import read_frame_code, write_test_video
from studio.io.video import VideoReader, VideoWriter, Yuv420

W, H = 160, 120
N = 40  # more than the 16 frames the opening check decodes


@pytest.fixture(scope="module")
def videos(tmp_path_factory):
    d = tmp_path_factory.mktemp("prime")
    return {
        "mp4": write_test_video(d / "clip.mp4", N, 25, (W, H), gop=10, bframes=2),
        # no timestamps: frames are counted
        "raw": write_test_video(d / "raw.h264", 30, 25, (W, H)),
        "dir": d,
    }


def _all(reader, **kw):
    return list(reader.frames(**kw))


def _same(a, b) -> bool:
    if len(a) != len(b):
        return False
    for (i, t, x), (j, u, y) in zip(a, b):
        if i != j or t != u:
            return False
        if isinstance(x, Yuv420):
            if not all(np.array_equal(p, q) for p, q in zip((x.y, x.u, x.v), (y.y, y.u, y.v))):
                return False
        elif not np.array_equal(x, y):
            return False
    return True


class _Opens:
    """Counts the containers the reader opens (the opening's two, then one per frames()
    call that decodes anew)."""

    def __init__(self, monkeypatch):
        self.n = 0
        real = V._open_input

        def counted(path):
            self.n += 1
            return real(path)

        monkeypatch.setattr(V, "_open_input", counted)


@pytest.mark.parametrize("name", ["mp4", "raw"])
@pytest.mark.parametrize("kind", [{}, {"grey": True}, {"yuv": True}])
def test_primed_frames_are_the_frames(videos, name, kind):
    path = videos[name]
    with VideoReader(path) as r:
        want = _all(r, **kind)
    with VideoReader(path, prime=True) as r:
        got = _all(r, **kind)
        again = _all(r, **kind)  # the second call decodes anew
    assert [i for i, _, _ in want] == list(range(len(want)))
    assert _same(got, want) and _same(again, want)
    if not kind:
        assert [read_frame_code(img) for _, _, img in got] == list(range(len(want)))


def test_primed_decoder_is_used_once(videos, monkeypatch):
    opens = _Opens(monkeypatch)
    r = VideoReader(videos["mp4"], prime=True)
    assert opens.n == 2  # the index, the check (kept)
    assert r._primed is not None and len(r._primed[2]) == 16
    codes = [read_frame_code(img) for _, _, img in r.frames()]
    assert codes == list(range(N)) and opens.n == 2  # no new decoder
    assert r._primed is None
    assert [i for i, _, _ in r.frames(0, 3)] == [0, 1, 2] and opens.n == 3
    r.close()

    # without prime, every frames() call opens its own decoder
    opens.n = 0
    with VideoReader(videos["mp4"]) as r:
        assert r._primed is None
        assert [i for i, _, _ in r.frames(0, 20)] == list(range(20)) and opens.n == 3


def test_primed_then_a_later_start(videos, monkeypatch):
    with VideoReader(videos["mp4"], prime=True) as r:
        opens = _Opens(monkeypatch)
        got = [read_frame_code(img) for _, _, img in r.frames(25, 31)]
        assert got == list(range(25, 31))
        assert r._primed is None and opens.n == 1  # let go, decoded anew from a keyframe
        assert [read_frame_code(img) for _, _, img in r.frames(0, 18)] == list(range(18))


def test_primed_ranges_from_zero(videos):
    with VideoReader(videos["mp4"]) as r:
        want = _all(r)
    for stop in (5, 16, 17, N):  # inside, at and beyond the kept frames
        with VideoReader(videos["mp4"], prime=True) as r:
            assert _same(list(r.frames(0, stop)), want[:stop])


def test_primed_released_by_close(videos):
    r = VideoReader(videos["mp4"], prime=True)
    container = r._primed[0]
    r.close()
    assert r._primed is None
    with pytest.raises(Exception):  # noqa: B017 - PyAV's error for a closed container
        next(container.demux())


def test_primed_iterator_sees_close(videos):
    r = VideoReader(videos["mp4"], prime=True)
    it = r.frames()
    assert next(it)[0] == 0
    r.close()
    with pytest.raises(V.VideoError, match="closed"):
        next(it)


def test_primed_truncated_file_stops_cleanly(videos, tmp_path):
    fast = write_test_video(tmp_path / "fast.mp4", 60, 25, (W, H), gop=10, faststart=True)
    cut = tmp_path / "cut.mp4"
    data = fast.read_bytes()
    cut.write_bytes(data[: len(data) // 2])
    with VideoReader(cut) as r:
        want = _all(r)
        n = r.n_frames
    with VideoReader(cut, prime=True) as r:
        got = _all(r)
        assert r.truncated_at == n
    assert _same(got, want) and len(got) == n


@pytest.mark.parametrize("threads", [1, 2])
def test_decoder_threads_give_the_same_frames(videos, threads):
    with VideoReader(videos["mp4"]) as r:
        want = _all(r, yuv=True)
        r_want = [read_frame_code(r.read(i)) for i in (30, 3)]
    for prime in (False, True):
        with VideoReader(videos["mp4"], threads=threads, prime=prime) as r:
            assert _same(_all(r, yuv=True), want)
            assert [read_frame_code(r.read(i)) for i in (30, 3)] == r_want


def test_decoder_threads_set_on_the_stream(videos, monkeypatch):
    seen = []
    real = VideoReader._set_threads

    def spy(self, stream):
        real(self, stream)
        seen.append((str(stream.thread_type), stream.codec_context.thread_count))

    monkeypatch.setattr(VideoReader, "_set_threads", spy)
    with VideoReader(videos["mp4"], threads=1) as r:
        list(r.frames(0, 2))
    assert seen == [("ThreadType.NONE", 1)] * 2  # the check, then frames()
    seen.clear()
    with VideoReader(videos["mp4"]) as r:
        list(r.frames(0, 2))
    assert seen == [("ThreadType.AUTO", 0)] * 2  # FFmpeg's choice, as before


def test_threads_validated(videos):
    with pytest.raises(ValueError, match="threads"):
        VideoReader(videos["mp4"], threads=-1)


# --------------------------------------------------------------------------------------------
# the reader's yuv frames go to the writer without a copy


def _write_yuv(path: Path, frames, colour, fps=25):
    with VideoWriter(path, fps, W, H, colour=colour, preset="veryfast") as w:
        for f in frames:
            w.write(f)
    return path


def test_reader_yuv_planes_are_its_frame(videos):
    with VideoReader(videos["mp4"]) as r:
        yuv = next(iter(r.frames(yuv=True)))[2]
    own = yuv._own_frame()
    assert own is not None and (own.width, own.height, own.format.name) == (W, H, "yuv420p")
    for k, p in enumerate((yuv.y, yuv.u, yuv.v)):
        assert p.flags.c_contiguous
        assert np.shares_memory(p, np.frombuffer(own.planes[k], np.uint8))
    # a copy, or planes replaced, are plain arrays again
    assert yuv.copy()._own_frame() is None
    yuv.y = yuv.y.copy()
    assert yuv._own_frame() is None


def test_writer_encodes_the_readers_frame_to_the_same_bytes(videos, tmp_path, monkeypatch):
    with VideoReader(videos["mp4"]) as r:
        colour = r.yuv_colour
        frames = [f for _, _, f in r.frames(yuv=True)]
    # the reader's planes modified in place (as the passthrough's splice does)
    frames[3].y[10:20, 30:50] = 200
    frames[3].u[5:8, 15:20] = 90
    copies = [f.copy() for f in frames]  # plain arrays: the writer copies them into a frame
    made = []
    real = V._av_frame

    def counted(*a, **k):
        made.append(1)
        return real(*a, **k)

    monkeypatch.setattr(V, "_av_frame", counted)
    a = _write_yuv(tmp_path / "own.mp4", frames, colour)
    assert made == []  # no copy into a new frame
    b = _write_yuv(tmp_path / "copied.mp4", copies, colour)
    assert len(made) == N
    assert a.read_bytes() == b.read_bytes()
    with VideoReader(a) as r:
        back = next(f for i, _, f in r.frames(yuv=True) if i == 3)
    # the modification is in the file (crf 18: within a few grey levels)
    assert abs(float(back.y[12:18, 33:47].mean()) - 200) < 3


def test_writer_takes_replaced_planes(videos, tmp_path):
    with VideoReader(videos["mp4"]) as r:
        colour = r.yuv_colour
        frames = [f for _, _, f in r.frames(0, 6, yuv=True)]
    flat = np.full((H, W), 120, np.uint8)
    frames[2].y = flat  # not the frame's buffer any more: the writer must use this array
    a = _write_yuv(tmp_path / "replaced.mp4", frames, colour)
    b = _write_yuv(tmp_path / "copies.mp4", [f.copy() for f in frames], colour)
    assert a.read_bytes() == b.read_bytes()
    with VideoReader(a) as r:
        y2 = next(f for i, _, f in r.frames(yuv=True) if i == 2).y
    assert np.abs(y2.astype(int) - 120).max() <= 2


def test_padded_rows_give_plain_planes(tmp_path):
    """A width whose rows a new frame pads (not a multiple of the alignment) gives plain
    contiguous arrays, as before, and the writer copies them."""
    path = write_test_video(tmp_path / "odd.mp4", 4, 25, (166, 120))
    with VideoReader(path) as r:
        yuv = next(iter(r.frames(yuv=True)))[2]
    assert yuv.y.shape == (120, 166) and yuv.y.flags.c_contiguous and yuv.u.flags.c_contiguous
    assert yuv._own_frame() is None
