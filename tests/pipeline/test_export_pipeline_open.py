"""The export's opening and hand-offs (issue 8, point 6): the video opens beside the model
loading, its first decoded frames are used once (the reader's ``prime``), the decoder runs
in the decode stage's thread, the decoder may run further ahead at the start -- and none of
it changes a byte of the output, the error raised, or leaves a thread behind."""

from __future__ import annotations

import threading

import numpy as np
import pytest

import studio.io.video as V
import studio.pipeline.export.video as EV
from studio.core.synthetic import SyntheticFace
from studio.errors import StudioError, VideoError
from studio.pipeline import export as E
from studio.pipeline.export.stages import Beside
from tests.pipeline.export_inputs import save_person, talking_video

W, H, N, FPS = 160, 128, 20, 25  # more frames than the reader's opening check decodes


@pytest.fixture(scope="module")
def data(tmp_path_factory):
    d = tmp_path_factory.mktemp("export_open")
    face = SyntheticFace.create(0)
    save_person(d / "A.npz", face, n_images=10, seed=1, shape_modes=4, appearance_modes=6)
    pts = talking_video(
        d / "src.mp4", face, N, (W, H), FPS, amplitude=0.8, step=0.4, scale=70.0, n_modes=4
    )
    pts[7] = np.nan  # a lost frame: written as decoded
    np.save(d / "track.npy", pts)
    return d


def _export(d, out, **kw):
    s = E.ExportSettings(manipulation={"shape_gain": 1.5})
    return E.export_video(
        d / "src.mp4", d / "A.npz", d / "track.npy", out, s, renderer="cpu", record=False, **kw
    )


@pytest.fixture(scope="module")
def reference(data):
    """The output with FFmpeg's decoder threads and the old queue (4 frames)."""
    mp = pytest.MonkeyPatch()
    try:
        mp.setattr(EV, "DECODE_THREADS", 0)
        mp.setattr(EV, "DECODE_AHEAD_MAX", EV.QUEUE_FRAMES)
        res = _export(data, data / "reference.mp4")
    finally:
        mp.undo()
    assert res.n_frames == N and res.failed_frames == [7]
    return (data / "reference.mp4").read_bytes()


def test_the_same_bytes_with_any_decoder_threads_and_queue(data, reference, monkeypatch):
    for threads, ahead in ((1, 16), (1, 4), (2, 16), (0, 16)):
        monkeypatch.setattr(EV, "DECODE_THREADS", threads)
        monkeypatch.setattr(EV, "DECODE_AHEAD_MAX", ahead)
        out = data / f"t{threads}-a{ahead}.mp4"
        res = _export(data, out)
        assert res.n_frames == N and res.failed_frames == [7]
        assert out.read_bytes() == reference, (threads, ahead)


def test_the_video_is_decoded_once(data, monkeypatch):
    """The opening's decoder (its first 16 frames) goes on into the decode stage: the export
    opens the video twice (the index, the check), not a third time to decode it."""
    opened = []
    real = V._open_input

    def counted(path):
        opened.append(path)
        return real(path)

    monkeypatch.setattr(V, "_open_input", counted)
    _export(data, data / "once.mp4")
    assert [p.name for p in opened] == ["src.mp4", "src.mp4"]


def test_decode_queue_bounded_by_bytes(data, monkeypatch):
    sizes = []
    real = EV.queue.Queue

    def spy(maxsize=0):
        sizes.append(maxsize)
        return real(maxsize)

    monkeypatch.setattr(EV.queue, "Queue", spy)
    _export(data, data / "queue.mp4")
    assert sizes == [EV.DECODE_AHEAD_MAX, EV.QUEUE_FRAMES]  # a small frame: the most
    sizes.clear()
    frame = W * H * 3 // 2  # yuv 4:2:0 bytes
    monkeypatch.setattr(EV, "DECODE_AHEAD_BYTES", 9 * frame)
    _export(data, data / "queue.mp4")
    assert sizes == [9, EV.QUEUE_FRAMES]
    sizes.clear()
    monkeypatch.setattr(EV, "DECODE_AHEAD_BYTES", frame)
    _export(data, data / "queue.mp4")
    assert sizes == [EV.QUEUE_FRAMES, EV.QUEUE_FRAMES]  # never fewer than the encoder's


def _no_new_threads(before):
    return [t for t in threading.enumerate() if t not in before and t.is_alive()]


def test_a_bad_model_is_the_error_and_the_reader_is_closed(data, tmp_path, monkeypatch):
    closed = []
    real_close = V.VideoReader.close

    def close(self):
        closed.append(self.path.name)
        real_close(self)

    monkeypatch.setattr(V.VideoReader, "close", close)
    bad = tmp_path / "broken.npz"
    bad.write_bytes(b"not a model file")
    before = set(threading.enumerate())
    with pytest.raises(StudioError) as e:
        E.export_video(data / "src.mp4", bad, data / "track.npy", tmp_path / "o.mp4")
    assert "broken.npz" in str(e.value)
    assert closed == ["src.mp4"]  # the reader opened beside the model was closed
    assert _no_new_threads(before) == []
    assert not (tmp_path / "o.mp4").exists()


def test_a_bad_model_wins_over_a_bad_video(data, tmp_path):
    bad = tmp_path / "broken.npz"
    bad.write_bytes(b"not a model file")
    video = tmp_path / "notavideo.mp4"
    video.write_bytes(b"no video here" * 100)
    with pytest.raises(StudioError) as e:
        E.export_video(video, bad, data / "track.npy", tmp_path / "o.mp4")
    assert "broken.npz" in str(e.value) and not isinstance(e.value, VideoError)


def test_a_bad_video_is_the_error(data, tmp_path):
    video = tmp_path / "notavideo.mp4"
    video.write_bytes(b"no video here" * 100)
    before = set(threading.enumerate())
    with pytest.raises(VideoError) as e:
        E.export_video(video, data / "A.npz", data / "track.npy", tmp_path / "o.mp4")
    assert "notavideo.mp4" in str(e.value)
    assert _no_new_threads(before) == []
    assert not (tmp_path / "o.mp4").exists()


def test_beside_returns_raises_and_disposes():
    main = threading.get_ident()
    ran_in = []

    def work():
        ran_in.append(threading.get_ident())
        return 42

    b = Beside(work, "beside-test")
    assert b.result() == 42 and ran_in and ran_in[0] != main

    b = Beside(lambda: (_ for _ in ()).throw(VideoError("cannot open", "x.mp4")), "beside-err")
    with pytest.raises(VideoError, match="cannot open"):
        b.result()

    disposed = []
    b = Beside(lambda: "reader", "beside-discard")
    b.discard(disposed.append)
    assert disposed == ["reader"]

    b = Beside(lambda: 1 / 0, "beside-discard-err")
    b.discard(disposed.append)  # an error nobody wants is dropped, nothing to dispose
    assert disposed == ["reader"]
