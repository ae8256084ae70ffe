"""studio.io.video: VideoReader, VideoWriter, probe, file_sha256 -- on generated videos."""

from __future__ import annotations

import hashlib
import subprocess
import sys
import warnings
from fractions import Fraction
from pathlib import Path

import av
import cv2
import numpy as np
import pytest

from studio.errors import StudioError, VideoError
from studio.io.synthvideo import (
    read_frame_code,
    sine_tone,
    synth_frame,
    write_test_audio,
    write_test_video,
)
from studio.io.video import (
    VideoReader,
    VideoWriter,
    file_sha256,
    frame_rate_fraction,
    probe,
)

W, H = 160, 120
REAL_VIDEO = Path(__file__).resolve().parents[3] / "shared" / "data" / "video"


@pytest.fixture(scope="module")
def videos(tmp_path_factory):
    """Small generated videos shared by the tests of this module."""
    d = tmp_path_factory.mktemp("videos")
    return {
        # moov atom at the end (as a camera writes), B-frames, keyframe every 10 frames
        "mp4": write_test_video(d / "clip.mp4", 60, 25, (W, H), gop=10, audio=True),
        "faststart": write_test_video(d / "fast.mp4", 60, 25, (W, H), gop=10, faststart=True),
        "ntsc": write_test_video(d / "ntsc.mp4", 30, "30000/1001", (W, H)),
        # Matroska: no frame count in the header, PCM audio
        "mkv": write_test_video(d / "clip.mkv", 40, 25, (W, H), gop=10, audio=True),
        "dir": d,
    }


def _codes(frames):
    return [read_frame_code(img) for _, _, img in frames]


# --------------------------------------------------------------------------------------------
# synthetic data


def test_synth_frames_carry_their_index():
    for i in (0, 1, 2, 77, 4095):
        assert read_frame_code(synth_frame(i, W, H)) == i
    assert not np.array_equal(synth_frame(3, W, H), synth_frame(4, W, H))
    with pytest.raises(ValueError):
        synth_frame(4096, W, H)


def test_sine_tone_pulses():
    tone = sine_tone(4410, 44100, 441.0, amplitude=0.5, pulse_period=0.05)
    assert tone.dtype == np.float32 and tone.shape == (4410,)
    # on during the first 25 ms of every 50 ms, silent in the rest
    assert np.abs(tone[:1102]).max() == pytest.approx(0.5, abs=1e-3)
    assert np.abs(tone[1103:2205]).max() == 0.0


# --------------------------------------------------------------------------------------------
# reader: properties and sequential decoding


def test_reader_properties(videos):
    with VideoReader(videos["mp4"]) as r:
        assert r.path == videos["mp4"]
        assert (r.fps, r.rate, r.n_frames, len(r)) == (25.0, Fraction(25), 60, 60)
        assert (r.width, r.height) == (W, H)
        assert r.duration == pytest.approx(60 / 25)
        assert r.has_audio and r.audio_codec == "aac"
        assert r.codec == "h264"
        assert r.truncated_at is None and not r.truncated and r.problem is None
        assert r.timestamp(30) == pytest.approx(1.2)
    with VideoReader(videos["ntsc"]) as r:
        assert r.rate == Fraction(30000, 1001)
        assert r.n_frames == 30
        assert not r.has_audio and r.audio_codec is None


def test_probe(videos):
    info = probe(videos["ntsc"])
    assert info.rate == Fraction(30000, 1001)
    assert info.fps == pytest.approx(29.97002997)
    assert info.n_frames == 30
    assert info.size == (W, H) and (info.width, info.height) == (W, H)
    assert info.duration == pytest.approx(30 * 1001 / 30000)
    assert info.codec == "h264" and not info.has_audio and info.truncated_at is None


def test_frames_sequential_exact(videos):
    with VideoReader(videos["ntsc"]) as r:
        got = list(r.frames())
    assert [i for i, _, _ in got] == list(range(30))
    assert _codes(got) == list(range(30))
    times = np.array([t for _, t, _ in got])
    np.testing.assert_allclose(times, np.arange(30) * 1001 / 30000, atol=1e-9)
    for i, _, img in got:
        assert img.shape == (H, W, 3) and img.dtype == np.uint8 and img.flags.writeable
        # H.264 at crf 18: close to the frame that was encoded
        assert np.abs(img.astype(int) - synth_frame(i, W, H)).mean() < 4.0


def test_frames_grey_is_luma(videos):
    with VideoReader(videos["mp4"]) as r:
        greys = list(r.frames(0, 5, grey=True))
        rgbs = list(r.frames(0, 5))
    assert [i for i, _, _ in greys] == list(range(5))
    for (_, _, g), (_, _, rgb) in zip(greys, rgbs):
        assert g.shape == (H, W) and g.dtype == np.uint8 and g.flags.c_contiguous
        diff = np.abs(g.astype(int) - cv2.cvtColor(rgb, cv2.COLOR_RGB2GRAY).astype(int))
        assert diff.mean() < 2.0  # full range, same weights; differs only near colour edges
    assert _codes(greys) == list(range(5))


@pytest.mark.parametrize("start, stop", [(0, 3), (17, 23), (10, 11), (55, None), (59, 80)])
def test_frames_range_seeks(videos, start, stop):
    with VideoReader(videos["mp4"]) as r:
        got = list(r.frames(start, stop))
    want = list(range(start, min(60, stop or 60)))
    assert [i for i, _, _ in got] == want
    assert _codes(got) == want
    assert [t for _, t, _ in got] == pytest.approx([i / 25 for i in want])


def test_frames_empty_range(videos):
    with VideoReader(videos["mp4"]) as r:
        assert list(r.frames(30, 30)) == []
        assert list(r.frames(70)) == []


def test_n_frames_without_header_count(videos):
    """Matroska headers carry no frame count: it is counted from the packets."""
    with av.open(str(videos["mkv"])) as c:
        assert c.streams.video[0].frames == 0
    with VideoReader(videos["mkv"]) as r:
        assert r.n_frames == 40
        assert r.has_audio and r.audio_codec == "pcm_s16le"
        assert _codes(r.frames()) == list(range(40))
        assert read_frame_code(r.read(33)) == 33
        assert r.truncated_at is None


@pytest.mark.parametrize(
    "name, codec",
    [
        ("mpeg4.avi", "mpeg4"),
        ("h264.avi", "libx264"),  # B-frames with decode-order timestamps: frames are counted
        ("raw.h264", "libx264"),  # no timestamps at all, no time-based seeking
        ("mjpeg.avi", "mjpeg"),
        ("vp8.webm", "libvpx"),
    ],
)
def test_other_containers_and_codecs(tmp_path, name, codec):
    path = write_test_video(tmp_path / name, 30, 25, (W, H), codec=codec)
    with VideoReader(path) as r:
        assert r.n_frames == 30 and r.fps == 25.0 and (r.width, r.height) == (W, H)
        got = list(r.frames())
        assert [i for i, _, _ in got] == list(range(30))
        assert _codes(got) == list(range(30))
        assert [t for _, t, _ in got] == pytest.approx(np.arange(30) / 25)
        assert _codes(r.frames(12, 15)) == [12, 13, 14]
        for i in (20, 5, 29, 0, 21):
            assert read_frame_code(r.read(i)) == i
        assert r.truncated_at is None


def test_independent_iterators(videos):
    with VideoReader(videos["mp4"]) as r:
        a, b = r.frames(0, 10), r.frames(20, 30)
        pairs = [(next(a)[0], next(b)[0]) for _ in range(10)]
        assert read_frame_code(r.read(45)) == 45  # random access in between
    assert pairs == [(i, 20 + i) for i in range(10)]


# --------------------------------------------------------------------------------------------
# reader: random access and thumbnails


def test_read_random_access(videos):
    order = [0, 59, 5, 4, 3, 31, 30, 32, 33, 9, 10, 58, 0, 21]
    with VideoReader(videos["mp4"], cache_size=4) as r:
        for i in order:
            img = r.read(i)
            assert img.shape == (H, W, 3) and img.dtype == np.uint8
            assert read_frame_code(img) == i
            assert read_frame_code(r.read(i, grey=True)) == i


def test_read_matches_sequential_and_is_a_copy(videos):
    with VideoReader(videos["faststart"]) as r:
        seq = {i: img for i, _, img in r.frames(20, 26)}
        for i in (25, 22, 20, 23):
            np.testing.assert_array_equal(r.read(i), seq[i])
        first = r.read(22)
        first[:] = 0  # modifying a result must not change later reads (cached frame)
        np.testing.assert_array_equal(r.read(22), seq[22])


def test_read_out_of_range(videos):
    with VideoReader(videos["mp4"]) as r:
        with pytest.raises(IndexError):
            r.read(60)
        with pytest.raises(IndexError):
            r.read(-1)


def test_thumbnails_exact(videos):
    with VideoReader(videos["mp4"]) as r:
        idx, thumbs = r.thumbnails(7, size=80)
        assert idx.tolist() == np.round(np.linspace(0, 59, 7)).astype(int).tolist()
        assert thumbs.shape == (7, 60, 80, 3) and thumbs.dtype == np.uint8
        for i, t in zip(idx, thumbs):
            want = cv2.resize(r.read(int(i)), (80, 60), interpolation=cv2.INTER_AREA)
            assert np.abs(t.astype(int) - want.astype(int)).mean() < 2.0
        idx2, thumbs2 = r.thumbnails(3, size=(32, 16))
        assert thumbs2.shape == (3, 16, 32, 3)


def test_thumbnails_keyframes(videos):
    with VideoReader(videos["mp4"]) as r:
        idx, thumbs = r.thumbnails(6, size=40, exact=False)
        keys = set(r._key_idx.tolist())
        assert set(idx.tolist()) <= keys and len(idx) == len(thumbs) >= 2
        assert np.all(np.diff(idx) > 0)


def test_closed_reader(videos):
    r = VideoReader(videos["mp4"])
    it = r.frames()
    next(it)
    r.close()
    r.close()  # idempotent
    with pytest.raises(VideoError, match="closed"):
        next(it)
    with pytest.raises(VideoError, match="closed"):
        r.read(3)


# --------------------------------------------------------------------------------------------
# reader: bad input


def test_missing_file(tmp_path):
    with pytest.raises(VideoError, match="not found") as e:
        VideoReader(tmp_path / "nope.mp4")
    assert e.value.path == tmp_path / "nope.mp4" and "nope.mp4" in str(e.value)


def test_folder_and_empty_file(tmp_path):
    with pytest.raises(VideoError, match="folder"):
        VideoReader(tmp_path)
    (tmp_path / "empty.mp4").write_bytes(b"")
    with pytest.raises(VideoError, match="empty"):
        VideoReader(tmp_path / "empty.mp4")


def test_not_a_video(tmp_path):
    path = tmp_path / "notes.mp4"
    path.write_text("these are my notes, not a video\n" * 50)
    with pytest.raises(VideoError, match="not a video") as e:
        VideoReader(path)
    assert "notes.mp4" in str(e.value)


def test_no_video_stream(tmp_path):
    for name in ("tone.wav", "tone.m4a"):
        path = write_test_audio(tmp_path / name, 0.5)
        with pytest.raises(VideoError, match="no video stream") as e:
            VideoReader(path)
        assert name in str(e.value)


def test_truncated_mp4_moov_at_end(videos, tmp_path):
    """Cut in half, an MP4 whose index (moov) is at the end cannot be opened at all."""
    data = videos["mp4"].read_bytes()
    cut = tmp_path / "cut.mp4"
    cut.write_bytes(data[: len(data) // 2])
    with pytest.raises(VideoError, match="moov") as e:
        VideoReader(cut)
    assert "cut.mp4" in str(e.value)


def test_truncated_mp4_faststart(videos, tmp_path):
    """A faststart MP4 cut in half opens; its frames stop cleanly where the data ends."""
    data = videos["faststart"].read_bytes()
    cut = tmp_path / "cut_fast.mp4"
    cut.write_bytes(data[: len(data) // 2])
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        with VideoReader(cut) as r:
            n = r.n_frames
            assert 5 < n < 60
            assert r.truncated and r.truncated_at == n
            assert "truncated" in r.problem and "60" in r.problem
            got = list(r.frames())
            assert [i for i, _, _ in got] == list(range(n))
            assert _codes(got) == list(range(n))  # every frame delivered is intact
            assert read_frame_code(r.read(n - 1)) == n - 1
            assert probe(cut).truncated_at == n


def test_truncated_mkv(videos, tmp_path):
    data = videos["mkv"].read_bytes()
    cut = tmp_path / "cut.mkv"
    cut.write_bytes(data[: len(data) // 2])
    with VideoReader(cut) as r:
        # a Matroska file holding less than its duration says: a note, not damage (the
        # demuxer drops the cut-off block; frames after a hole in display order are left
        # out so that frame i stays the i-th frame)
        assert 5 < r.n_frames < 40 and r.truncated_at is None
        assert "about 40" in r.note and r.header_frames == 40
        assert _codes(r.frames()) == list(range(r.n_frames))
        assert r.truncated_at is None


def _damage_packet(src: Path, dst: Path, frame: int) -> None:
    """Copy ``src`` with the H.264 NAL length prefix of decode-order packet ``frame`` broken."""
    with av.open(str(src)) as c:
        packets = [p for p in c.demux(c.streams.video[0]) if p.size]
        pos = packets[frame].pos
    data = bytearray(src.read_bytes())
    data[pos : pos + 4] = b"\xff\xff\xff\xff"
    dst.write_bytes(bytes(data))


def test_decode_error_midway(videos, tmp_path):
    bad = tmp_path / "damaged.mp4"
    _damage_packet(videos["faststart"], bad, 30)  # packet 30 is a keyframe (gop 10)
    with VideoReader(bad) as r:
        assert r.n_frames == 60 and r.truncated_at is None  # the index is intact
        got = []
        with pytest.raises(VideoError, match="cannot be decoded") as e:
            for item in r.frames():
                got.append(item)
        assert "damaged.mp4" in str(e.value)
        assert 0 < len(got) <= 30 and _codes(got) == list(range(len(got)))

        # on_error="stop": the same frames, then a clean stop with the position recorded
        with warnings.catch_warnings():
            warnings.simplefilter("error")
            got2 = list(r.frames(on_error="stop"))
        assert [i for i, _, _ in got2] == [i for i, _, _ in got]
        assert r.truncated_at == len(got2) and "cannot be decoded" in r.problem
        # frames before the damage remain readable by index
        assert read_frame_code(r.read(3)) == 3


def test_on_error_validated(videos):
    with VideoReader(videos["mp4"]) as r, pytest.raises(ValueError):
        r.frames(on_error="ignore")


# --------------------------------------------------------------------------------------------
# helpers


def test_file_sha256(tmp_path):
    path = tmp_path / "data.bin"
    payload = bytes(range(256)) * 5000
    path.write_bytes(payload)
    assert file_sha256(path) == hashlib.sha256(payload).hexdigest()
    assert file_sha256(path, chunk_size=1000) == hashlib.sha256(payload).hexdigest()
    with pytest.raises(StudioError, match="not found"):
        file_sha256(tmp_path / "missing.bin")


@pytest.mark.parametrize(
    "fps, rate",
    [
        (25, Fraction(25)),
        (25.0, Fraction(25)),
        (29.97, Fraction(30000, 1001)),
        (23.976, Fraction(24000, 1001)),
        (59.94, Fraction(60000, 1001)),
        ("30000/1001", Fraction(30000, 1001)),
        (Fraction(24000, 1001), Fraction(24000, 1001)),
        (12.5, Fraction(25, 2)),
    ],
)
def test_frame_rate_fraction(fps, rate):
    assert frame_rate_fraction(fps) == rate


@pytest.mark.parametrize("fps", [0, -25, float("nan"), float("inf")])
def test_frame_rate_fraction_invalid(fps):
    with pytest.raises(ValueError):
        frame_rate_fraction(fps)


# --------------------------------------------------------------------------------------------
# writer


def _write(path, n, fps=25, size=(W, H), **kw):
    with VideoWriter(path, fps, size[0], size[1], **kw) as w:
        for i in range(n):
            w.write(synth_frame(i, *size))
    return path


@pytest.mark.parametrize(
    "fps, rate", [(25, Fraction(25)), (30, Fraction(30)), (29.97, Fraction(30000, 1001))]
)
def test_writer_roundtrip(tmp_path, fps, rate):
    path = _write(tmp_path / "out.mp4", 37, fps)
    with av.open(str(path)) as c:
        v = c.streams.video[0]
        assert v.codec_context.name == "h264"
        assert v.codec_context.pix_fmt == "yuv420p"
        assert v.frames == 37
        assert v.average_rate == rate
        assert not c.streams.audio
        frames = list(c.decode(v))
    assert len(frames) == 37
    assert [read_frame_code(f.to_ndarray(format="rgb24")) for f in frames] == list(range(37))
    times = [float(f.pts * f.time_base) for f in frames]
    np.testing.assert_allclose(times, np.arange(37) / float(rate), atol=1e-6)
    with VideoReader(path) as r:
        assert r.rate == rate and r.n_frames == 37
        img = r.read(12)
    assert np.abs(img.astype(int) - synth_frame(12, W, H)).mean() < 4.0  # BT.601 both ways


def test_writer_mkv_and_mov(tmp_path):
    for name in ("out.mkv", "out.mov"):
        path = _write(tmp_path / name, 12, 30)
        with VideoReader(path) as r:
            assert (r.codec, r.n_frames, r.rate) == ("h264", 12, Fraction(30))
            assert _codes(r.frames()) == list(range(12))


def test_writer_odd_size_is_padded(tmp_path):
    w, h = 161, 121
    path = tmp_path / "odd.mp4"
    with VideoWriter(path, 25, w, h) as out:
        assert out.output_size == (162, 122)
        for i in range(3):
            out.write(synth_frame(i, w, h))
    with VideoReader(path) as r:
        assert (r.width, r.height) == (162, 122)
        img = r.read(1)
    src = synth_frame(1, w, h)
    assert np.abs(img[:h, :w].astype(int) - src).mean() < 4.0
    # the padding repeats the last column / row
    assert np.abs(img[:h, w].astype(int) - img[:h, w - 1]).mean() < 4.0
    assert np.abs(img[h, :w].astype(int) - img[h - 1, :w]).mean() < 4.0


def test_writer_rejects_wrong_frames(tmp_path):
    with VideoWriter(tmp_path / "x.mp4", 25, W, H) as w:
        w.write(synth_frame(0, W, H))
        with pytest.raises(ValueError):
            w.write(np.zeros((H, W), np.uint8))
        with pytest.raises(ValueError):
            w.write(np.zeros((H, W, 3), np.float32))
        with pytest.raises(ValueError):
            w.write(np.zeros((H + 2, W, 3), np.uint8))


def _temp_files(folder: Path) -> list[str]:
    return sorted(p.name for p in folder.iterdir() if p.name.startswith("."))


def test_writer_is_atomic(tmp_path):
    target = tmp_path / "stimulus.mp4"
    target.write_bytes(b"previous version")
    with pytest.raises(RuntimeError):
        with VideoWriter(target, 25, W, H) as w:
            w.write(synth_frame(0, W, H))
            assert _temp_files(tmp_path)  # writing goes to a temporary file
            assert target.read_bytes() == b"previous version"
            raise RuntimeError("export failed")
    assert target.read_bytes() == b"previous version"
    assert _temp_files(tmp_path) == []

    w = VideoWriter(target, 25, W, H)  # abandoned without close
    w.write(synth_frame(0, W, H))
    del w
    assert _temp_files(tmp_path) == [] and target.read_bytes() == b"previous version"

    _write(target, 5)
    assert _temp_files(tmp_path) == []
    assert probe(target).n_frames == 5


def test_writer_without_frames_saves_nothing(tmp_path):
    target = tmp_path / "empty.mp4"
    with pytest.raises(VideoError, match="no frames"):
        with VideoWriter(target, 25, W, H):
            pass
    assert not target.exists() and _temp_files(tmp_path) == []


def test_writer_bad_arguments(videos, tmp_path):
    with pytest.raises(VideoError, match="avi"):
        VideoWriter(tmp_path / "x.avi", 25, W, H)
    with pytest.raises(VideoError, match="no audio") as e:
        VideoWriter(tmp_path / "x.mp4", 25, W, H, audio_from=videos["ntsc"])
    assert "ntsc.mp4" in str(e.value)
    with pytest.raises(VideoError, match="not found"):
        VideoWriter(tmp_path / "x.mp4", 25, W, H, audio_from=tmp_path / "gone.mp4")
    assert _temp_files(tmp_path) == [] and not (tmp_path / "x.mp4").exists()


def _audio_of(path):
    """(codec, stream duration s, decoded samples (n,) float32 of channel 0, sample rate)."""
    with av.open(str(path)) as c:
        a = c.streams.audio[0]
        codec, rate = a.codec_context.name, a.sample_rate
        duration = float(a.duration * a.time_base)
        samples = np.concatenate([f.to_ndarray()[0] for f in c.decode(a)])
    return codec, duration, samples.astype(np.float32), rate


def _packets(path, kind="audio"):
    with av.open(str(path)) as c:
        return [bytes(p) for p in c.demux(getattr(c.streams, kind)[0]) if p.size]


def test_writer_remuxes_aac_audio(tmp_path):
    src = write_test_video(
        tmp_path / "src.mp4", 50, 25, (W, H), audio=True, audio_duration=3.0, channels=2
    )
    out = _write(tmp_path / "out.mp4", 30, 25, audio_from=src)  # video: 1.2 s
    codec, duration, samples, rate = _audio_of(out)
    assert codec == "aac" and rate == 44100
    packet = 1024 / 44100
    assert 1.2 <= duration <= 1.2 + packet + 1e-6  # trimmed to the video, whole packets
    assert abs(len(samples) / rate - duration) <= packet
    # remuxed, not re-encoded: the packets are the source's, byte for byte
    out_packets = _packets(out)
    assert out_packets == _packets(src)[: len(out_packets)]
    assert probe(out).has_audio and probe(out).n_frames == 30


def test_writer_reencodes_pcm_audio_to_aac(tmp_path):
    src = write_test_video(tmp_path / "src.mkv", 50, 25, (W, H), audio=True, audio_duration=3.0)
    out = _write(tmp_path / "out.mp4", 30, 25, audio_from=src)
    codec, duration, samples, rate = _audio_of(out)
    assert codec == "aac" and rate == 44100
    assert duration == pytest.approx(1.2, abs=0.002)
    tone = sine_tone(len(samples), rate)
    n = round(1.1 * rate)  # compare well inside the clip (AAC smears the last frame)
    assert np.sqrt(np.mean((samples[:n] - tone[:n]) ** 2)) < 0.02  # same tone, in phase


@pytest.mark.parametrize("src_name", ["src.mp4", "src.mkv"])  # remux and re-encode
def test_writer_audio_start_keeps_sync(tmp_path, src_name):
    """Output time 0 = source time 0.3 s: the pulses (0.2 s on, 0.2 s off) shift with it."""
    src = write_test_video(
        tmp_path / src_name, 50, 25, (W, H), audio=True, audio_duration=2.0, pulse_period=0.4
    )
    out = _write(tmp_path / "out.mp4", 20, 25, audio_from=src, audio_start=0.3)
    _, duration, samples, rate = _audio_of(out)
    assert duration == pytest.approx(0.8, abs=1024 / 44100 + 1e-6)

    def loud(t0, t1):
        return np.sqrt(np.mean(samples[round(t0 * rate) : round(t1 * rate)] ** 2))

    # output t in [0, 0.1) is source 0.3..0.4 (silent), [0.1, 0.3) is 0.4..0.6 (tone), ...
    assert loud(0.02, 0.08) < 0.01
    assert loud(0.12, 0.28) > 0.15
    assert loud(0.32, 0.48) < 0.01
    assert loud(0.52, 0.68) > 0.15


# --------------------------------------------------------------------------------------------
# architecture and real data


def test_io_modules_do_not_import_qt():
    code = (
        "import sys\n"
        "import studio.io.video, studio.io.camera, studio.io.synthvideo\n"
        "bad = {'PySide6', 'pyqtgraph', 'moderngl'} & set(sys.modules)\n"
        "assert not bad, bad\n"
    )
    subprocess.run([sys.executable, "-c", code], check=True)


@pytest.mark.realdata
@pytest.mark.skipif(not REAL_VIDEO.is_dir(), reason="../shared/data/video is absent")
def test_real_videos():
    for path in sorted(REAL_VIDEO.glob("*.mp4")):
        with av.open(str(path)) as c:
            header = c.streams.video[0].frames
        with VideoReader(path) as r:
            assert r.n_frames == header and r.truncated_at is None
            for i, _, img in r.frames(0, 4):
                np.testing.assert_array_equal(img, r.read(i))
            last = r.read(r.n_frames - 1)  # one decode of the whole (single-GOP) file
            assert last.shape == (r.height, r.width, 3)
            assert r.read(r.n_frames - 5).shape == last.shape  # from the cache
            idx, thumbs = r.thumbnails(4, 64, exact=False)
            assert len(thumbs) == len(idx) >= 1 and max(thumbs.shape[1:3]) == 64
