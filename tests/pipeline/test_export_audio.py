"""The exported stimulus keeps the source's sound (issue 12: audio was checked only as
present): the same tone, as long as the video, not shifted. Decoded with PyAV here and
compared with the tone the test wrote (its frequency from an FFT, its start from the
pulses' onsets), not with the exporter's own audio code."""

from __future__ import annotations

import av
import numpy as np
import pytest

from studio.core.builder import build_aam
from studio.core.synthetic import SyntheticFace, make_training_set
from studio.io.model_file import save_model
from studio.io.synthvideo import write_test_audio
from studio.io.video import VideoWriter
from studio.pipeline import export as E
from studio.pipeline.track import Track, write_track_csv

W, H, N, FPS = 160, 144, 25, 25
TONE_HZ = 660.0
PULSE_S = 0.2  # the tone is switched on and off: onsets show any shift


def _audio(path):
    """(samples (n,) float mono, sample rate) of a file's first audio stream."""
    with av.open(str(path)) as c:
        stream = c.streams.audio[0]
        rate = stream.rate
        chunks = []
        for frame in c.decode(stream):
            a = frame.to_ndarray().astype(np.float64)
            if a.ndim == 2 and frame.format.is_planar:
                a = a.mean(0)
            elif a.ndim == 2:
                a = a.reshape(-1, len(frame.layout.channels)).mean(1)
            chunks.append(a.reshape(-1))
    return np.concatenate(chunks), rate


def _envelope_onsets(x, rate):
    """Times (s) where the tone's envelope (20 ms RMS) rises through half its peak."""
    win = max(1, int(0.02 * rate))
    env = np.sqrt(np.convolve(x**2, np.ones(win) / win, mode="same"))
    on = env > 0.5 * env.max()
    return np.flatnonzero(on[1:] & ~on[:-1]) / rate


@pytest.fixture(scope="module")
def exported(tmp_path_factory):
    d = tmp_path_factory.mktemp("audio")
    face = SyntheticFace.create(0)
    images, shapes, _, _ = make_training_set(10, seed=1, face=face, image_shape=(H, W))
    model = build_aam(
        images, shapes, face.template, shape_modes=3, appearance_modes=4, fit_sizes=(32.0,)
    )
    save_model(d / "A.npz", model)
    tone = write_test_audio(d / "tone.m4a", duration=N / FPS, tone_hz=TONE_HZ, pulse_period=PULSE_S)
    pts = []
    with VideoWriter(d / "src.mp4", FPS, W, H, audio_from=tone, preset="veryfast") as w:
        for i in range(N):
            s = face.shape(0.5 * np.sin(np.arange(5) + 0.3 * i), 70.0, 0.0, (W / 2, H / 2))
            w.write(face.render(s, (H, W)))
            pts.append(s)
    P = np.array(pts)
    sp, pose = zip(*(model.shape.project(p) for p in P))
    track = Track(
        points=P,
        success=np.ones(N, bool),
        residual=np.full(N, 0.01),
        shape_params=np.array(sp),
        pose=np.array(pose),
        appearance_params=None,
        timestamps=np.arange(N) / FPS,
        fit_ms=np.zeros(N),
        frame_index=np.arange(N),
    )
    write_track_csv(d / "track.csv", track, model)
    out = E.export_video(
        d / "src.mp4",
        d / "A.npz",
        d / "track.csv",
        d / "out.mp4",
        {"shape_gain": 1.5},
        renderer="cpu",
    )
    return d / "src.mp4", out.path


def test_the_export_has_the_source_tone(exported):
    src, out = exported
    x, rate = _audio(out)
    assert rate == _audio(src)[1]
    spectrum = np.abs(np.fft.rfft(x * np.hanning(len(x))))
    peak = np.fft.rfftfreq(len(x), 1 / rate)[np.argmax(spectrum)]
    assert abs(peak - TONE_HZ) < 3.0
    assert np.sqrt(np.mean(x**2)) > 0.01  # not silence


def test_the_sound_lasts_as_long_as_the_video(exported):
    _, out = exported
    x, rate = _audio(out)
    # AAC pads a few ms at the ends: within one video frame of N / FPS
    assert abs(len(x) / rate - N / FPS) < 1.0 / FPS


def test_the_sound_is_not_shifted(exported):
    """The tone's onsets (every PULSE_S) are where the source has them, within 10 ms."""
    src, out = exported
    a = _envelope_onsets(*_audio(src))
    b = _envelope_onsets(*_audio(out))
    assert len(a) >= 3 and len(b) == len(a)
    # the source's own onsets are the written ones: every PULSE_S from PULSE_S on
    np.testing.assert_allclose(a, PULSE_S * np.arange(1, len(a) + 1), atol=0.01)
    np.testing.assert_allclose(b, a, atol=0.01)
