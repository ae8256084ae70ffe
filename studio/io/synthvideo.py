"""Small synthetic test videos: moving coloured shapes, a frame-number code, a sine tone.

Used by the studio's own tests (video reader/writer, camera source, tracking and export
pipelines) so that no test depends on a real recording. Everything is deterministic: frame
``i`` of a video written here is :func:`synth_frame` ``(i, width, height)`` up to H.264
compression error, and its index can be read back from the pixels with
:func:`read_frame_code`, which makes seeking and frame-count tests exact.

The writers use PyAV directly (not :class:`studio.io.video.VideoWriter`), so the writer can be
tested against files made independently of it, and so tests can make files the writer never
makes (moov atom at the end, Matroska with PCM audio, long GOPs with B-frames).
"""

from __future__ import annotations

import functools
from fractions import Fraction
from pathlib import Path

import av
import numpy as np

__all__ = [
    "CODE_BITS",
    "read_frame_code",
    "sine_tone",
    "synth_frame",
    "write_test_audio",
    "write_test_video",
]

#: Number of bits in the frame-number code drawn in each frame (indices 0 .. 2**CODE_BITS - 1).
CODE_BITS = 12

# Audio codec per container when the caller does not choose one.
_DEFAULT_AUDIO_CODEC = {
    ".mp4": "aac",
    ".m4v": "aac",
    ".mov": "aac",
    ".m4a": "aac",
    ".mkv": "pcm_s16le",
    ".wav": "pcm_s16le",
}


def _code_geometry(width: int, height: int) -> tuple[int, int, int]:
    """Block width, bar height and left margin of the frame-number code."""
    block = max(4, width // (CODE_BITS + 2))
    if block * CODE_BITS > width:
        raise ValueError(f"frame {width}x{height} is too narrow for a {CODE_BITS}-bit code")
    bar = max(4, min(block, height // 6))
    left = (width - block * CODE_BITS) // 2
    return block, bar, left


@functools.lru_cache(maxsize=8)
def _background(width: int, height: int) -> np.ndarray:
    """The static colour gradient behind the shapes, (height, width, 3) uint8, read-only."""
    y, x = np.mgrid[0:height, 0:width]
    img = np.empty((height, width, 3), np.uint8)
    img[..., 0] = 40 + (120 * x) // max(1, width - 1)
    img[..., 1] = 60 + (80 * y) // max(1, height - 1)
    img[..., 2] = 140
    img.flags.writeable = False
    return img


def synth_frame(index: int, width: int = 360, height: int = 288) -> np.ndarray:
    """Render frame ``index`` of the synthetic test video.

    A horizontal colour gradient, a red disc moving left to right, a green square moving top
    to bottom, a blue bar whose width cycles, and along the top edge the frame index as a
    ``CODE_BITS``-bit binary code of black/white blocks (most significant bit on the left).

    Parameters
    ----------
    index : int
        Frame index, ``0 <= index < 2**CODE_BITS``.
    width, height : int
        Frame size in pixels (at least 56 x 24).

    Returns
    -------
    rgb : (height, width, 3) uint8
    """
    if not 0 <= index < 2**CODE_BITS:
        raise ValueError(f"frame index {index} outside 0..{2**CODE_BITS - 1}")
    if width < 56 or height < 24:
        raise ValueError(f"synthetic frames need at least 56x24 pixels, not {width}x{height}")
    img = _background(width, height).copy()
    block, bar, left = _code_geometry(width, height)
    body_top = bar + 2
    body_h = height - body_top

    # Red disc, moving right and wrapping around (drawn in its bounding box).
    radius = max(3, min(width, body_h) // 8)
    cx = (radius + 3 * index) % width
    cy = body_top + body_h // 3
    y0, y1 = max(0, cy - radius), min(height, cy + radius + 1)
    x0, x1 = max(0, cx - radius), min(width, cx + radius + 1)
    yy, xx = np.ogrid[y0:y1, x0:x1]
    img[y0:y1, x0:x1][(xx - cx) ** 2 + (yy - cy) ** 2 <= radius**2] = (220, 30, 30)

    # Green square, moving down and wrapping around.
    side = max(4, min(width, body_h) // 6)
    sx = (2 * width) // 3
    sy = body_top + (2 * index) % max(1, body_h - side)
    img[sy : sy + side, sx : sx + side] = (30, 200, 60)

    # Blue bar near the bottom, its width cycling with period 32 frames.
    bw = (width // 2) * (1 + (index % 32)) // 32
    img[height - max(3, body_h // 10) :, :bw] = (20, 40, 230)

    # Frame-number code.
    img[:bar, :] = 128
    for b in range(CODE_BITS):
        bit = (index >> (CODE_BITS - 1 - b)) & 1
        x0 = left + b * block
        img[:bar, x0 + 1 : x0 + block - 1] = 255 if bit else 0
    return img


def read_frame_code(image: np.ndarray) -> int:
    """Read the frame index drawn by :func:`synth_frame` back from a (decoded) frame.

    Parameters
    ----------
    image : (H, W, 3) uint8 RGB or (H, W) uint8 grey
        A frame of a synthetic test video, possibly after lossy compression.

    Returns
    -------
    index : int
    """
    image = np.asarray(image)
    height, width = image.shape[:2]
    block, bar, left = _code_geometry(width, height)
    grey = image if image.ndim == 2 else image.astype(np.int32).sum(axis=2) // 3
    yc = bar // 2
    index = 0
    for b in range(CODE_BITS):
        xc = left + b * block + block // 2
        patch = grey[max(0, yc - 1) : yc + 2, xc - 1 : xc + 2]
        index = (index << 1) | int(patch.mean() > 128)
    return index


def sine_tone(
    n_samples: int,
    sample_rate: int = 44100,
    tone_hz: float = 440.0,
    amplitude: float = 0.3,
    pulse_period: float | None = None,
) -> np.ndarray:
    """A sine tone, optionally gated into pulses.

    Parameters
    ----------
    n_samples, sample_rate : int
    tone_hz, amplitude : float
    pulse_period : float, optional
        If given, the tone sounds during the first half of every ``pulse_period`` seconds
        and is silent in the second half (sample ``k`` sounds when
        ``(k / sample_rate) % pulse_period < pulse_period / 2``), which makes audio offsets
        measurable.

    Returns
    -------
    samples : (n_samples,) float32 in [-amplitude, amplitude]
    """
    t = np.arange(n_samples, dtype=np.float64) / sample_rate
    tone = amplitude * np.sin(2 * np.pi * tone_hz * t)
    if pulse_period is not None:
        tone[(t % pulse_period) >= pulse_period / 2] = 0.0
    return tone.astype(np.float32)


def _as_rate(fps: float | int | str | Fraction) -> Fraction:
    rate = Fraction(fps) if not isinstance(fps, float) else Fraction(fps).limit_denominator(1001)
    if rate <= 0:
        raise ValueError(f"frame rate must be positive, not {fps!r}")
    return rate


def _add_audio_stream(container, codec: str, sample_rate: int, channels: int):
    layout = "mono" if channels == 1 else "stereo"
    stream = container.add_stream(codec, rate=sample_rate)
    stream.codec_context.layout = layout
    return stream


class _ToneEncoder:
    """Encode a sine tone into an audio stream piecewise, so audio interleaves with video."""

    def __init__(self, container, stream, n_samples, sample_rate, channels, tone_hz, pulse):
        self.container = container
        self.stream = stream
        self.tone = sine_tone(n_samples, sample_rate, tone_hz, pulse_period=pulse)
        self.sample_rate = sample_rate
        self.layout = "mono" if channels == 1 else "stereo"
        self.channels = channels
        self.pos = 0

    def encode_until(self, n_samples: int, chunk: int = 1024) -> None:
        end = min(n_samples, len(self.tone))
        while self.pos < end:
            piece = self.tone[self.pos : min(end, self.pos + chunk)]
            planar = np.repeat(piece[None, :], self.channels, axis=0)  # (channels, n)
            frame = av.AudioFrame.from_ndarray(planar, format="fltp", layout=self.layout)
            frame.sample_rate = self.sample_rate
            frame.pts = self.pos
            frame.time_base = Fraction(1, self.sample_rate)
            for packet in self.stream.encode(frame):
                self.container.mux(packet)
            self.pos += len(piece)

    def finish(self) -> None:
        self.encode_until(len(self.tone))
        for packet in self.stream.encode(None):
            self.container.mux(packet)


def write_test_video(
    path: str | Path,
    n_frames: int = 50,
    fps: float | int | str | Fraction = 25,
    size: tuple[int, int] = (360, 288),
    *,
    audio: bool = False,
    audio_codec: str | None = None,
    audio_duration: float | None = None,
    tone_hz: float = 440.0,
    pulse_period: float | None = None,
    sample_rate: int = 44100,
    channels: int = 1,
    codec: str = "libx264",
    crf: int = 18,
    gop: int | None = None,
    bframes: int | None = None,
    faststart: bool = False,
) -> Path:
    """Write a synthetic test video (frames from :func:`synth_frame`), optionally with a tone.

    Parameters
    ----------
    path : str or Path
        Output file; the container follows the extension (.mp4, .mov, .mkv, .avi ...).
    n_frames : int
        Number of video frames.
    fps : float, int, str or Fraction
        Frame rate; ``"30000/1001"`` or ``Fraction(30000, 1001)`` for NTSC 29.97.
    size : (width, height)
        Frame size; even numbers for H.264 with yuv420p.
    audio : bool
        Add an audio stream with a sine tone of ``tone_hz``.
    audio_codec : str, optional
        Audio encoder; default aac for mp4/mov, pcm_s16le for mkv.
    audio_duration : float, optional
        Length of the tone in seconds; default the video duration ``n_frames / fps``.
    tone_hz, pulse_period : float
        Tone frequency, and optional on/off gating, see :func:`sine_tone`.
    sample_rate, channels : int
        Audio sample rate and channel count (1 or 2).
    codec : str
        Video encoder (``libx264``, ``mpeg4``, ``mjpeg`` ...).
    crf : int
        Quality for libx264.
    gop : int, optional
        Keyframe interval (frames); libx264 default (250) if not given.
    bframes : int, optional
        Maximum number of consecutive B-frames; encoder default if not given.
    faststart : bool
        For mp4/mov, move the moov atom (the index) to the front of the file. The default
        (False) leaves it at the end, as a camera or a killed recorder would.

    Returns
    -------
    path : Path
    """
    path = Path(path)
    width, height = size
    rate = _as_rate(fps)
    suffix = path.suffix.lower()
    options = {"movflags": "+faststart"} if faststart and suffix in {".mp4", ".mov", ".m4v"} else {}
    with av.open(str(path), mode="w", options=options) as container:
        stream_options = {}
        if codec == "libx264":
            stream_options = {"crf": str(crf), "preset": "veryfast"}
        stream = container.add_stream(codec, rate=rate, options=stream_options)
        stream.width = width
        stream.height = height
        stream.pix_fmt = "yuvj420p" if codec == "mjpeg" else "yuv420p"
        stream.codec_context.time_base = 1 / rate
        if gop is not None:
            stream.codec_context.gop_size = gop
        if bframes is not None:
            stream.codec_context.max_b_frames = bframes
        tone = None
        if audio:
            acodec = audio_codec or _DEFAULT_AUDIO_CODEC.get(suffix, "aac")
            astream = _add_audio_stream(container, acodec, sample_rate, channels)
            seconds = float(n_frames / rate) if audio_duration is None else audio_duration
            n_samples = round(seconds * sample_rate)
            tone = _ToneEncoder(
                container, astream, n_samples, sample_rate, channels, tone_hz, pulse_period
            )
        for i in range(n_frames):
            frame = av.VideoFrame.from_ndarray(synth_frame(i, width, height), format="rgb24")
            frame.pts = i
            frame.time_base = 1 / rate
            for packet in stream.encode(frame):
                container.mux(packet)
            if tone is not None:
                tone.encode_until(round((i + 1) / rate * sample_rate))
        for packet in stream.encode(None):
            container.mux(packet)
        if tone is not None:
            tone.finish()
    return path


def write_test_audio(
    path: str | Path,
    duration: float = 1.0,
    *,
    tone_hz: float = 440.0,
    pulse_period: float | None = None,
    sample_rate: int = 44100,
    channels: int = 1,
    codec: str | None = None,
) -> Path:
    """Write an audio-only file (no video stream) with a sine tone, e.g. a ``.wav`` or ``.m4a``.

    Returns
    -------
    path : Path
    """
    path = Path(path)
    acodec = codec or _DEFAULT_AUDIO_CODEC.get(path.suffix.lower(), "aac")
    with av.open(str(path), mode="w") as container:
        stream = _add_audio_stream(container, acodec, sample_rate, channels)
        n_samples = round(duration * sample_rate)
        _ToneEncoder(
            container, stream, n_samples, sample_rate, channels, tone_hz, pulse_period
        ).finish()
    return path
