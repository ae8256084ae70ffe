"""How ``studio track`` decodes (issue 8's decode work carried over to tracking): from frame
0 the reader's opening check's decoder goes on into the tracking (``prime``: its first
frames decoded once), decoding ahead takes one decoder thread (TRACK_DECODE_THREADS) --
and none of it changes the track."""

from __future__ import annotations

import numpy as np
import pytest

import studio.io.video as V
import studio.pipeline.track as T
from tests.pipeline.test_track import background, synth, talking, write_video  # noqa: F401

N = 24  # more frames than the reader's opening check decodes (16)


@pytest.fixture(scope="module")
def video(synth, background, tmp_path_factory):  # noqa: F811
    _, face = synth
    truth = [talking(face, i) for i in range(N)]
    return write_video(
        tmp_path_factory.mktemp("track_decode") / "t.mp4", face, background, truth
    ), truth


def _counted(monkeypatch):
    opened, decoded = [], []
    real_open, real_decoded = V._open_input, V.VideoReader._decoded

    def counted_open(path):
        opened.append(path)
        return real_open(path)

    def counted_decoded(self, container, stream):
        for f in real_decoded(self, container, stream):
            decoded.append(f.pts)
            yield f

    monkeypatch.setattr(V, "_open_input", counted_open)
    monkeypatch.setattr(V.VideoReader, "_decoded", counted_decoded)
    return opened, decoded


@pytest.mark.parametrize("prefetch", [0, 8])
def test_from_frame_0_every_frame_is_decoded_once(synth, video, monkeypatch, prefetch):  # noqa: F811
    model, _ = synth
    path, truth = video
    opened, decoded = _counted(monkeypatch)
    track = T.track_video(path, model, init_points=truth[0], prefetch=prefetch)
    assert track.n_frames == N and track.complete
    assert len(opened) == 2  # the index, the check (whose decoder goes on): not a third
    assert len(decoded) == N  # not N + 16


def test_from_a_later_frame_the_check_is_not_kept(synth, video, monkeypatch):  # noqa: F811
    model, _ = synth
    path, truth = video
    opened, decoded = _counted(monkeypatch)
    track = T.track_video(path, model, init_points=truth[5], start=5)
    assert track.n_frames == N - 5
    assert len(opened) == 3 and len(decoded) == 16 + N  # the check's, then from the start


def test_the_same_track_with_any_decoder_threads(synth, video, monkeypatch):  # noqa: F811
    """The decoder's threads and the prime change no point: the track is the one of the
    unprimed reader with FFmpeg's threads (the old way), exactly."""
    model, _ = synth
    path, truth = video
    real = V.VideoReader

    def old_reader(p, **kw):
        return real(p)

    monkeypatch.setattr(V, "VideoReader", old_reader)
    ref = T.track_video(path, model, init_points=truth[0])
    monkeypatch.setattr(V, "VideoReader", real)
    for threads, prefetch in ((1, 8), (0, 8), (2, 8), (1, 0)):
        monkeypatch.setattr(T, "TRACK_DECODE_THREADS", threads)
        tr = T.track_video(path, model, init_points=truth[0], prefetch=prefetch)
        np.testing.assert_array_equal(tr.points, ref.points)
        np.testing.assert_array_equal(tr.shape_params, ref.shape_params)
        np.testing.assert_array_equal(tr.appearance_params, ref.appearance_params)
