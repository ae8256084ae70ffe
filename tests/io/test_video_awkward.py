"""Frame counts come from the file, not its header: awkward files made with PyAV
(B-frames, variable frame rate, a rotation tag, an odd size, a header that promises more
frames than the file holds) give exactly the frames PyAV itself decodes."""

from __future__ import annotations

from fractions import Fraction
from pathlib import Path

import av
import numpy as np
import pytest

from studio.io.synthvideo import read_frame_code, synth_frame
from studio.io.video import VideoReader, probe

W, H = 160, 120


def _write(path: Path, n: int, pts_of, *, size=(W, H), pix="yuv420p", tb=Fraction(1, 25),
           rotation=None, bframes=None, gop=None) -> Path:  # fmt: skip
    with av.open(str(path), "w") as c:
        s = c.add_stream("libx264", rate=25, options={"preset": "veryfast", "crf": "18"})
        s.width, s.height = size
        s.pix_fmt = pix
        s.codec_context.time_base = tb
        if bframes is not None:
            s.codec_context.max_b_frames = bframes
        if gop is not None:
            s.codec_context.gop_size = gop
        if rotation is not None:
            s.set_display_rotation(rotation)
        for i in range(n):
            f = av.VideoFrame.from_ndarray(synth_frame(i, *size), format="rgb24")
            f.pts, f.time_base = pts_of(i), tb
            for p in s.encode(f):
                c.mux(p)
        for p in s.encode(None):
            c.mux(p)
    return path


def _pyav_frames(path: Path) -> tuple[list[int], list[float]]:
    """Frame codes and times of every frame PyAV decodes (the reference)."""
    codes, times = [], []
    with av.open(str(path)) as c:
        for f in c.decode(video=0):
            codes.append(read_frame_code(f.to_ndarray(format="rgb24")))
            times.append(float(f.time))
    return codes, [t - times[0] for t in times]


CASES = {
    "bframes": dict(n=40, pts_of=lambda i: i, bframes=3, gop=12),
    "vfr": dict(n=30, pts_of=lambda i: 3 * i + (i % 3 == 1) - (i % 5 == 4), tb=Fraction(1, 75)),
    "rotated": dict(n=20, pts_of=lambda i: i, rotation=90),
    "odd_size": dict(n=20, pts_of=lambda i: i, size=(161, 121), pix="yuv444p"),
    # frames before 0 are hidden by an edit list: the header counts 30 samples, 28 show
    "over_promising": dict(n=30, pts_of=lambda i: i - 2),
}


@pytest.fixture(scope="module")
def awkward(tmp_path_factory):
    d = tmp_path_factory.mktemp("awkward")
    return {name: _write(d / f"{name}.mp4", **kw) for name, kw in CASES.items()}


@pytest.mark.parametrize("name", list(CASES))
def test_every_decodable_frame_is_delivered(awkward, name):
    path = awkward[name]
    codes, times = _pyav_frames(path)
    with VideoReader(path) as r:
        got = list(r.frames(on_error="stop"))
        assert r.n_frames == len(codes) == len(got)
        assert [read_frame_code(img) for _, _, img in got] == codes
        np.testing.assert_allclose([t for _, t, _ in got], times, atol=1e-9)
        assert [i for i, _, _ in got] == list(range(len(codes)))
        assert r.truncated_at is None and r.problem is None
        grey = list(r.frames(grey=True))
        assert len(grey) == len(codes)


def test_header_over_promising_is_a_note(awkward):
    path = awkward["over_promising"]
    with av.open(str(path)) as c:
        assert c.streams.video[0].frames == 30  # what the header says
    with VideoReader(path) as r:
        assert r.header_frames == 30 and r.n_frames == 28
        assert r.note == (
            "the header promises 30 frames; the file holds 28 (2 more are hidden by its edit list)"
        )
        assert read_frame_code(r.read(27)) == 2 + 27
    info = probe(path)
    assert info.n_frames == 28 and info.truncated_at is None and "promises 30" in info.note


def test_rotation_and_odd_size_are_reported(awkward):
    with VideoReader(awkward["rotated"]) as r:
        assert abs(r.rotation) == 90 and r.note is None
    with VideoReader(awkward["odd_size"]) as r:
        assert (r.width, r.height) == (161, 121)
        assert r.read(5).shape == (121, 161, 3)


@pytest.mark.parametrize("rotation", [90, -90, 180])
def test_writer_carries_a_rotation_tag(tmp_path, rotation):
    from studio.io.video import VideoWriter

    out = tmp_path / "r.mp4"
    with VideoWriter(out, 25, W, H, rotation=rotation) as w:
        for i in range(3):
            w.write(synth_frame(i, W, H))
    with VideoReader(out) as r:
        assert r.rotation % 360 == rotation % 360 and (r.width, r.height) == (W, H)
        assert [read_frame_code(img) for _, _, img in r.frames()] == [0, 1, 2]
    with VideoWriter(tmp_path / "u.mp4", 25, W, H) as w:
        w.write(synth_frame(0, W, H))
    with VideoReader(tmp_path / "u.mp4") as r:
        assert r.rotation == 0
