"""Video files in and out, over PyAV (FFmpeg).

* :class:`VideoReader` -- exact frame count, fast sequential decoding (RGB or grey), random
  access with a small cache for a frame strip, thumbnails, clean handling of truncated files.
* :class:`VideoWriter` -- H.264 (libx264, yuv420p) at an exact frame rate, written atomically,
  optionally carrying over the audio of a source file, trimmed to the video.
* :func:`probe` -- a :class:`VideoInfo` summary; :func:`file_sha256` -- a content hash for
  settings records.
* 4:2:0 planes without colour conversion (the export's yuv passthrough):
  ``VideoReader.frames(yuv=True)`` yields :class:`Yuv420` in the file's
  :class:`VideoColour` (:attr:`VideoReader.yuv_colour`), :meth:`VideoWriter.write` takes
  them as they are; :func:`yuv420_to_rgb` converts a box exactly as the whole frame
  converts, :func:`rgb_to_yuv420` as the writer does, and :func:`splice_rgb` writes back
  only the changed pixels of a box.

Frame indices are 0-based positions in presentation order; timestamps are seconds since the
first frame of the video stream. Images follow docs/dev/CONVENTIONS.md: RGB ``(H, W, 3)``
uint8, grey ``(H, W)`` uint8.

Every problem a user can cause (missing file, not a video, no video stream, a truncated or
damaged file, an unsupported output name) raises :class:`studio.errors.VideoError` naming the
file and the problem; PyAV exceptions never leave this module.
"""

from __future__ import annotations

import contextlib
import errno
import math
import platform
import threading
import weakref
from collections import OrderedDict
from collections.abc import Iterator
from dataclasses import dataclass
from fractions import Fraction
from pathlib import Path
from typing import Literal

import av
import cv2
import numpy as np
from av.video.reformatter import ColorRange, Colorspace, VideoReformatter

from studio.errors import FileWriteError, StudioError, VideoError
from studio.io.atomic import atomic_path, write_error
from studio.io.files import file_sha256  # re-exported: records import it from here

__all__ = [
    "VideoColour",
    "VideoInfo",
    "VideoReader",
    "VideoWriter",
    "Yuv420",
    "rgb_to_yuv420",
    "splice_rgb",
    "yuv420_to_rgb",
    "yuv_colour_of",
    "file_sha256",
    "frame_rate_fraction",
    "probe",
]

# 8-bit pixel formats whose first plane is the luma (Y) plane, one byte per pixel.
_Y_FIRST_8BIT = frozenset(
    "yuv420p yuvj420p yuv422p yuvj422p yuv444p yuvj444p yuv440p yuvj440p yuv411p yuv410p "
    "nv12 nv21 nv16 gray".split()
)
# Limited-range luma (16..235) to full range (0..255).
_LIMITED_TO_FULL = np.clip(np.round((np.arange(256) - 16) * (255 / 219)), 0, 255).astype(np.uint8)

# Output containers the writer accepts, and the audio codecs they carry without re-encoding
# that common players (QuickTime, browsers, PsychoPy) also play.
_OUTPUT_FORMATS = {".mp4": "mp4", ".m4v": "mp4", ".mov": "mov", ".mkv": "matroska"}
_REMUX_AUDIO = {
    "mp4": {"aac", "mp3", "alac", "ac3"},
    "mov": {"aac", "mp3", "alac", "ac3", "pcm_s16le", "pcm_s24le"},
    "matroska": {"aac", "mp3", "ac3", "opus", "vorbis", "flac", "pcm_s16le", "pcm_s24le"},
}
_DISK_FULL = frozenset({errno.EFBIG, errno.ENOSPC, errno.EDQUOT})
_AAC_RATES = (96000, 88200, 64000, 48000, 44100, 32000, 24000, 22050, 16000, 12000, 11025, 8000)


# --------------------------------------------------------------------------------------------
# small helpers


def _av_message(err: BaseException) -> str:
    """A short description of a PyAV/FFmpeg error, without errno noise."""
    text = getattr(err, "strerror", None) or str(err) or type(err).__name__
    return str(text).strip().rstrip(".")


def frame_rate_fraction(fps: float | int | str | Fraction) -> Fraction:
    """The exact frame rate meant by ``fps``.

    Integers and fractions are taken as they are; floats near an integer snap to it, floats
    near an NTSC rate ``N * 1000 / 1001`` (29.97, 23.976, 59.94) snap to that fraction, and
    other floats become the nearest fraction with a denominator of at most 1001.

    Parameters
    ----------
    fps : float, int, str or Fraction
        e.g. ``25``, ``29.97``, ``"30000/1001"``, ``Fraction(24000, 1001)``.

    Returns
    -------
    rate : Fraction
    """
    if isinstance(fps, Fraction | int) and not isinstance(fps, bool):
        rate = Fraction(fps)
    elif isinstance(fps, str):
        rate = Fraction(fps.strip())
    else:
        value = float(fps)
        if not math.isfinite(value):
            raise ValueError(f"frame rate must be a finite number, not {fps!r}")
        ntsc = round(value * 1.001)
        if abs(value - round(value)) < 1e-6:
            rate = Fraction(round(value))
        elif ntsc > 0 and abs(value - ntsc * 1000 / 1001) < 0.005:
            rate = Fraction(ntsc * 1000, 1001)
        else:
            rate = Fraction(value).limit_denominator(1001)
    if rate <= 0:
        raise ValueError(f"frame rate must be positive, not {fps!r}")
    return rate


def _open_input(path: Path) -> av.container.InputContainer:
    """Open ``path`` with PyAV, turning every failure into a :class:`VideoError`."""
    if not path.exists():
        raise VideoError("file not found", path)
    if path.is_dir():
        raise VideoError("is a folder, not a video file", path)
    try:
        size = path.stat().st_size
        with open(path, "rb") as f:
            head = f.read(12)
    except OSError as e:
        raise VideoError(f"cannot be read ({e.strerror or e})", path) from None
    if size == 0:
        raise VideoError("file is empty", path)
    try:
        return av.open(str(path), mode="r")
    except av.error.InvalidDataError:
        if head[4:8] == b"ftyp":
            raise VideoError(
                "cannot be opened: the MP4/MOV index ('moov' atom) is missing, so the file is "
                "truncated or damaged (was the recording interrupted?)",
                path,
            ) from None
        raise VideoError("is not a video file (or a format FFmpeg cannot read)", path) from None
    except (av.FFmpegError, OSError) as e:
        raise VideoError(f"cannot be opened ({_av_message(e)})", path) from None


def _stream_duration(stream) -> float | None:
    """Duration of a stream in seconds from its header, or None if it does not say."""
    if stream.duration and stream.time_base:
        return float(stream.duration * stream.time_base)
    tag = (stream.metadata or {}).get("DURATION")  # Matroska writes it as a tag
    if tag:
        with contextlib.suppress(ValueError):
            h, m, sec = tag.split(":")
            return int(h) * 3600 + int(m) * 60 + float(sec)
    return None


def _to_rgb(frame: av.VideoFrame) -> np.ndarray:
    return frame.to_ndarray(format="rgb24")


def _to_grey(frame: av.VideoFrame) -> np.ndarray:
    """Full-range luma, read straight from the Y plane when the pixel format allows."""
    fmt = frame.format.name
    if fmt in _Y_FIRST_8BIT:
        plane = frame.planes[0]
        y = np.frombuffer(plane, np.uint8).reshape(frame.height, plane.line_size)
        y = y[:, : frame.width]
        if fmt == "gray" or fmt.startswith("yuvj") or frame.color_range == ColorRange.JPEG:
            return y.copy()
        return cv2.LUT(y, _LIMITED_TO_FULL)
    return frame.to_ndarray(format="gray")


def _replay(kept: list, rest: Iterator) -> Iterator:
    """The frames of ``kept`` (each let go once yielded), then those of ``rest``."""
    kept.reverse()
    while kept:
        yield kept.pop()
    del kept
    yield from rest


class _PacketError(Exception):
    """Internal: the decoder rejected a packet that belongs to the usable part of the file."""

    def __init__(self, err: BaseException):
        super().__init__(_av_message(err))
        self.err = err


@dataclass(frozen=True)
class VideoInfo:
    """What :func:`probe` reports about a video file.

    Attributes
    ----------
    path : Path
    fps : float
        Average frame rate (``rate`` as a float).
    rate : Fraction
        Exact average frame rate, e.g. ``Fraction(30000, 1001)``.
    n_frames : int
        Number of decodable frames (exact; counted from the packets).
    size : (width, height)
    duration : float
        ``n_frames / rate`` in seconds.
    codec : str
        Video codec name, e.g. ``"h264"``.
    has_audio : bool
    audio_codec : str or None
    truncated_at : int or None
        ``None`` for a complete file; otherwise the index of the first frame the file should
        have but does not (see :attr:`VideoReader.truncated_at`).
    note : str or None
        A remark that is not damage, e.g. a header that promises more frames than the file
        holds (see :attr:`VideoReader.note`).
    """

    path: Path
    fps: float
    rate: Fraction
    n_frames: int
    size: tuple[int, int]
    duration: float
    codec: str
    has_audio: bool
    audio_codec: str | None = None
    truncated_at: int | None = None
    note: str | None = None

    @property
    def width(self) -> int:
        return self.size[0]

    @property
    def height(self) -> int:
        return self.size[1]


# --------------------------------------------------------------------------------------------
# reading


class VideoReader:
    """Read the frames of a video file: sequentially (fast), by index, or as thumbnails.

    Opening a file demuxes it once, without decoding, to count its frames exactly and to
    record the timestamp and keyframe flag of each (about 10 us per frame), and decodes the
    first 16 frames to check that the stream decodes and that its timestamps can be trusted.

    Parameters
    ----------
    path : str or Path
    cache_size : int
        Number of decoded frames :meth:`read` keeps (as compact YUV frames, not RGB), so that
        stepping back and forth in a labelling UI's frame strip rarely decodes twice.
    prime : bool
        Keep the decoder that checked the first frames while opening, and the frames it
        decoded, for the first :meth:`frames` call that starts at frame 0: a reader that
        reads the file once from its start (an export) does not decode those frames twice
        nor wait for a new decoder's first frame (at 1080p the check costs about 0.2 s of
        CPU). A :meth:`frames` call from a later frame, or :meth:`close`, lets them go.
    threads : int
        Decoder threads of :meth:`frames` (and of the opening check): 0 lets FFmpeg choose
        (frame threads over the machine's cores: the fastest decoding alone), 1 decodes
        in the thread that iterates, which costs less CPU per frame and leaves the cores
        to the other stages of a pipeline whose decoding is not its slowest part.

    Attributes
    ----------
    path : Path
    fps : float
        Average frame rate.
    rate : Fraction
        The same, exactly (``Fraction(30000, 1001)`` for 29.97).
    n_frames : int
        Number of frames in the file, counted from its packets, not taken from its header
        (a header that promises more is :attr:`note`, not damage).
    header_frames : int or None
        The frame count the header promises (estimated from its duration when it gives no
        count), or None when it says nothing.
    note : str or None
        A remark about the file that is not damage: the header promises more frames than
        the file holds. ``truncated_at`` is set only with evidence of damage (an MP4 index
        whose sample data lies beyond the end of the file, a read or decode error).
    width, height : int
        Frame size in pixels, as stored (see ``rotation``).
    duration : float
        ``n_frames / rate``, seconds.
    codec : str
        Video codec, e.g. ``"h264"``.
    has_audio : bool
    audio_codec : str or None
    rotation : int
        Display rotation in degrees recorded by the camera (phones). Frames are returned as
        stored, not rotated.
    yuv_colour : VideoColour or None
        The matrix of the decoded 4:2:0 frames, when :meth:`frames` can yield them as
        :class:`Yuv420` (8-bit yuv420p, limited range, BT.601/709 or untagged); else None.

    Raises
    ------
    VideoError
        The file is missing, is not a video, has no video stream, is truncated so badly that
        it cannot be opened (an MP4 whose index was never written), or cannot be decoded.

    Notes
    -----
    A reader is not thread-safe, but each :meth:`frames` iterator owns its own decoder, so
    several iterators (and :meth:`read`) can be used side by side in one thread.

    Examples
    --------
    >>> with VideoReader("clip.mp4") as video:            # doctest: +SKIP
    ...     for index, t, grey in video.frames(grey=True):
    ...         fit(grey)
    ...     if video.truncated_at is not None:
    ...         print(video.problem)
    """

    def __init__(
        self, path: str | Path, *, cache_size: int = 32, prime: bool = False, threads: int = 0
    ):
        self.path = Path(path)
        self._closed = False
        if int(threads) < 0:
            raise ValueError(f"threads must be >= 0, not {threads}")
        self._threads = int(threads)
        #: (container, stream, frames decoded, their decoder) kept by the opening check
        self._primed: tuple | None = None
        self._cache_size = max(1, int(cache_size))
        self._cache: OrderedDict[int, av.VideoFrame] = OrderedDict()
        self._truncated_at: int | None = None
        self._problem: str | None = None
        self._dropped_last = False
        #: A remark about the file that is not damage, e.g. a header that promises more
        #: frames than the file holds; None when there is none.
        self.note: str | None = None
        container = _open_input(self.path)
        try:
            self._read_header(container)
            self._build_index(container)
            self._ra = container
            self._ra_stream = container.streams.video[self._stream_pos]
            self._ra_iter: Iterator[tuple[int, av.VideoFrame]] | None = None
            self._ra_next = 0
            self._check_decoding(prime=prime)
        except BaseException:
            container.close()
            raise

    # -- opening ------------------------------------------------------------------------------

    def _read_header(self, container) -> None:
        streams = container.streams.video
        if not streams:
            n_audio = len(container.streams.audio)
            only = f" (only {n_audio} audio stream{'s' if n_audio > 1 else ''})" if n_audio else ""
            raise VideoError(f"contains no video stream{only}", self.path)
        stream = streams[0]
        self._stream_pos = 0
        if stream.codec_context is None:
            raise VideoError("no decoder is available for its video codec", self.path)
        cc = stream.codec_context
        rate = stream.average_rate or stream.guessed_rate or stream.base_rate
        if not rate or rate <= 0:
            raise VideoError("its video stream has no frame rate", self.path)
        self.rate = Fraction(rate.numerator, rate.denominator)
        self.fps = float(self.rate)
        self.width = int(cc.width)
        self.height = int(cc.height)
        if self.width <= 0 or self.height <= 0:
            raise VideoError("its video stream has no frame size", self.path)
        self.codec = cc.name
        self._time_base = stream.time_base or Fraction(1, 1)
        self._header_frames = int(stream.frames or 0)
        self._header_duration = _stream_duration(stream)
        audio = container.streams.audio
        self.has_audio = bool(audio)
        self.audio_codec = audio[0].codec_context.name if audio and audio[0].codec_context else None

    def _n_complete_packets(self, stream) -> int | None:
        """For MP4/MOV: how many video samples of the index lie wholly inside the file."""
        if self._header_frames <= 0:
            return None
        entries = stream.index_entries
        if len(entries) != self._header_frames:
            return None
        size = self.path.stat().st_size
        last = entries[len(entries) - 1]
        if last.pos + last.size <= size:
            return None  # complete
        return sum(1 for e in entries if e.pos + e.size <= size)

    def _build_index(self, container) -> None:
        """Demux every video packet once: presentation timestamps and keyframe flags."""
        stream = container.streams.video[self._stream_pos]
        limit = self._n_complete_packets(stream)
        pts: list[int | None] = []  # decode order
        dts: list[int | None] = []
        keys: list[bool] = []
        durs: list[int] = []
        read_problem = None
        # Decode timestamp of the last complete packet of a truncated file: the decoder is
        # never given the cut-off packet after it (a frame-threaded decoder that rejects it
        # also loses the frames still in flight).
        self._last_dts: int | None = None
        n_packets = 0
        n_discard = 0  # packets an edit list hides (decoded, never shown)
        last_end = None  # byte offset where the last packet read ends
        try:
            for packet in container.demux(stream):
                if packet.size == 0:
                    continue
                if limit is not None and n_packets >= limit:
                    break
                n_packets += 1
                if limit is not None:
                    self._last_dts = packet.dts
                if packet.is_discard:
                    n_discard += 1
                    continue
                pts.append(packet.pts if packet.pts is not None else packet.dts)
                dts.append(packet.dts)
                keys.append(bool(packet.is_keyframe))
                durs.append(int(packet.duration or 0))
                last_end = (
                    None if packet.pos is None or packet.pos < 0 else packet.pos + packet.size
                )
        except (av.FFmpegError, OSError) as e:
            read_problem = _av_message(e)

        # Does the header promise more frames than the file holds? That alone is a note
        # (phone and web videos often over-promise: edit lists, a duration rounded up, a
        # recorder that wrote its header first), not damage: the frames counted are the
        # frames there. The file is *truncated* only with evidence: its MP4 index lists
        # samples whose data lies beyond the end of the file, or reading failed midway.
        self.header_frames: int | None = self._header_frames or None
        expected = f"{self._header_frames}"
        short = len(pts) + n_discard < self._header_frames
        if self._header_frames == 0 and self._header_duration is not None:
            # No frame count in the header (Matroska, WebM): compare with its duration.
            about = round(self._header_duration * self.fps)
            self.header_frames = about
            short = len(pts) < about - 1
            expected = f"about {about}"
        truncated = limit is not None or read_problem is not None
        size = self.path.stat().st_size
        if (
            (truncated or short)
            and limit is None
            and len(pts) > 1
            and dts[-2] is not None
            and (read_problem is not None or (last_end is not None and last_end >= size))
        ):
            # Without an index of packet sizes, a last packet that ends at the very end of
            # a file that holds less than promised (or whose reading failed) may be cut
            # off: drop it. (Demuxers drop a packet they can see is incomplete themselves.)
            for column in (pts, dts, keys, durs):
                column.pop()
            self._last_dts = dts[-1]
            self._dropped_last = True
        if not pts:
            why = f" ({read_problem})" if read_problem else ""
            raise VideoError(f"its video stream contains no frames{why}", self.path)

        n_after_gap = 0
        if any(t is None for t in pts):
            self._use_count_mode(len(pts))
            n = len(pts)
        else:
            order = np.argsort(np.asarray(pts, np.int64), kind="stable")
            pts_arr = np.asarray(pts, np.int64)[order]
            key_arr = np.asarray(keys, bool)[order]
            dur_arr = np.asarray(durs, np.int64)[order]
            n = len(pts_arr)
            if truncated or short:
                # With B-frames, the last packets of a cut file may be frames whose
                # neighbours in display order are missing: keep the run of frames without a
                # gap, so that frame i stays the video's i-th frame.
                steps = np.diff(pts_arr)
                gaps = np.flatnonzero((dur_arr[:-1] > 0) & (steps > dur_arr[:-1]))
                if len(gaps):
                    n = int(gaps[0]) + 1
                    n_after_gap = len(pts_arr) - n
            self._pts = pts_arr[:n]
            self._index_of = {int(t): i for i, t in enumerate(self._pts)}
            self._key_idx = np.flatnonzero(key_arr[:n]).astype(np.int64)
            if len(self._key_idx) == 0 or self._key_idx[0] != 0:
                self._key_idx = np.concatenate([[0], self._key_idx]).astype(np.int64)
            self._times = (self._pts - self._pts[0]).astype(np.float64) * float(self._time_base)
        self.n_frames = int(n)
        self.duration = float(self.n_frames / self.rate)
        if truncated:
            detail = f"; {read_problem}" if read_problem else ""
            self._mark_truncated(
                self.n_frames,
                f"the file is truncated: it holds {self.n_frames} of {expected} frames{detail}",
            )
        elif self.n_frames < self._header_frames or (short and not self._header_frames):
            hidden = f" ({n_discard} more are hidden by its edit list)" if n_discard else ""
            if n_after_gap:
                hidden += (
                    f"; {n_after_gap} frames after a hole in the display order at its end are "
                    "left out (the file looks cut off)"
                )
            self.note = (
                f"the header promises {expected} frames; the file holds {self.n_frames}{hidden}"
            )

    def _use_count_mode(self, n: int) -> None:
        """Index frames by counting decoded frames, for streams without usable timestamps.

        Raw H.264 files have no timestamps; AVI files with B-frames carry decode-order
        timestamps that do not follow the frames out of the decoder. Such files are decoded
        from the start for every backward jump (forward reads still continue decoding).
        """
        self._pts = None
        self._index_of: dict[int, int] | None = None
        self._key_idx = np.array([0], np.int64)
        self._last_dts = None
        self._times = np.arange(n, dtype=np.float64) / self.fps

    def _set_threads(self, stream) -> None:
        if self._threads == 1:
            stream.thread_type = "NONE"
            stream.codec_context.thread_count = 1
        else:
            stream.thread_type = "AUTO"
            stream.codec_context.thread_count = self._threads

    def _check_decoding(self, n_check: int = 16, prime: bool = False) -> None:
        """Decode the first frames: the stream must decode, and the frames' timestamps must
        be the packets' in display order (else fall back to counting frames). ``prime``:
        keep the container, the decoder and the frames (:attr:`_primed`)."""
        container = _open_input(self.path)
        kept = False
        try:
            stream = container.streams.video[self._stream_pos]
            self._set_threads(stream)
            want = min(n_check, self.n_frames)
            got: list[int | None] = []
            frames: list[av.VideoFrame] = []
            first = None
            decoded = self._decoded(container, stream)
            try:
                for frame in decoded:
                    first = frame if first is None else first
                    got.append(frame.pts)
                    if prime:
                        frames.append(frame)
                    if len(got) >= want:
                        break
            except _PacketError as e:
                raise VideoError(f"its video stream cannot be decoded ({e})", self.path) from None
            if first is None:
                raise VideoError(
                    "its video stream cannot be decoded (no frame came out)", self.path
                )
            self.rotation = int(getattr(first, "rotation", 0) or 0)
            self.yuv_colour = yuv_colour_of(first)
            if self._pts is not None and got != self._pts[: len(got)].tolist():
                self._use_count_mode(self.n_frames)
            if prime:
                self._primed = (container, stream, frames, decoded)
                kept = True
        finally:
            if not kept:
                container.close()

    def _unprime(self) -> tuple | None:
        """The primed decoder (see ``prime``), handed over once; None when there is none."""
        primed, self._primed = self._primed, None
        return primed

    def _drop_primed(self) -> None:
        primed = self._unprime()
        if primed is not None:
            container, _, kept, decoded = primed
            kept.clear()
            decoded.close()
            container.close()

    # -- public state -------------------------------------------------------------------------

    @property
    def truncated_at(self) -> int | None:
        """Index of the first frame that could not be delivered, or ``None``.

        Set when opening finds the file shorter than its header says, or when iterating with
        :meth:`frames` ends early (file cut off, or a damaged frame with ``on_error="stop"``).
        Frames ``0 .. truncated_at - 1`` are good; a caller can keep a partial result.
        """
        return self._truncated_at

    @property
    def truncated(self) -> bool:
        """Whether :attr:`truncated_at` is set."""
        return self._truncated_at is not None

    @property
    def problem(self) -> str | None:
        """A sentence for the user describing why the video ended early, or ``None``."""
        return self._problem

    def _mark_truncated(self, index: int, problem: str) -> None:
        if self._truncated_at is None or index < self._truncated_at:
            self._truncated_at = int(index)
            self._problem = problem

    def info(self) -> VideoInfo:
        """A :class:`VideoInfo` summary of this video."""
        return VideoInfo(
            path=self.path,
            fps=self.fps,
            rate=self.rate,
            n_frames=self.n_frames,
            size=(self.width, self.height),
            duration=self.duration,
            codec=self.codec,
            has_audio=self.has_audio,
            audio_codec=self.audio_codec,
            truncated_at=self._truncated_at,
            note=self.note,
        )

    def timestamp(self, frame_index: int) -> float:
        """Seconds from the first frame to frame ``frame_index``."""
        return float(self._times[self._check_index(frame_index)])

    def __len__(self) -> int:
        return self.n_frames

    def __repr__(self) -> str:
        return (
            f"VideoReader({str(self.path)!r}, {self.width}x{self.height}, "
            f"{self.n_frames} frames at {self.fps:.6g} fps)"
        )

    # -- decoding machinery --------------------------------------------------------------------

    def _check_open(self) -> None:
        if self._closed:
            raise VideoError("the video reader has been closed", self.path)

    def _check_index(self, frame_index: int) -> int:
        i = int(frame_index)
        if not 0 <= i < self.n_frames:
            raise IndexError(f"frame index {frame_index} outside 0..{self.n_frames - 1}")
        return i

    def _keyframe_before(self, index: int) -> int:
        k = int(np.searchsorted(self._key_idx, index, side="right")) - 1
        return int(self._key_idx[max(k, 0)])

    def _seek_points(self, target: int) -> list[int]:
        """Keyframes to try seeking to, best first: the one at/before ``target``, then earlier."""
        if self._pts is None or target == 0:
            return [0]
        k = int(np.searchsorted(self._key_idx, target, side="right")) - 1
        points = [int(self._key_idx[k])] if k >= 0 else []
        if k >= 1:
            points.append(int(self._key_idx[k - 1]))
        if not points or points[-1] != 0:
            points.append(0)
        return points

    def _decoded(self, container, stream) -> Iterator[av.VideoFrame]:
        """Demux and decode ``stream`` from the current position, frames in display order.

        A packet outside the usable part of the file (the cut-off last packet of a truncated
        file) that the decoder rejects is skipped; any other rejected packet raises
        :class:`_PacketError`. A read error ends the stream after flushing the decoder.
        """
        cc = stream.codec_context
        last_dts = self._last_dts
        packets = container.demux(stream)
        while True:
            try:
                packet = next(packets)
            except StopIteration:
                return
            except (av.FFmpegError, OSError):
                with contextlib.suppress(av.FFmpegError):
                    yield from cc.decode(None)
                return
            if last_dts is not None and packet.dts is not None and packet.dts > last_dts:
                continue  # beyond the complete part of a truncated file
            try:
                frames = cc.decode(packet)
            except av.FFmpegError as e:
                usable = self._index_of is None or (
                    packet.pts is not None and packet.pts in self._index_of
                )
                if usable and packet.size > 0:
                    raise _PacketError(e) from None
                continue
            yield from frames

    def _seek(self, container, stream, index: int) -> None:
        try:
            if self._pts is None:
                try:
                    container.seek(0)
                except av.FFmpegError:  # raw streams: rewind the file itself
                    container.seek(0, unsupported_byte_offset=True)
            else:
                container.seek(int(self._pts[index]), stream=stream, backward=True)
        except (av.FFmpegError, OSError) as e:
            raise VideoError(
                f"cannot seek to frame {index} ({_av_message(e)})", self.path
            ) from None

    def _iter_from(
        self, container, stream, target: int, fresh: bool = False, decoded=None
    ) -> Iterator[tuple[int, av.VideoFrame]]:
        """``(index, frame)`` in display order from the first frame with index >= target.

        Seeks to the keyframe at or before ``target`` (not needed for frame 0 of a ``fresh``,
        just opened container); if the demuxer lands after ``target`` (seen with some edit
        lists), retries from an earlier keyframe, then from the start. ``decoded``: the
        frames of a ``fresh`` container from frame 0 (the primed decoder's), in place of
        decoding it anew.
        """
        for point in self._seek_points(target):
            if not (fresh and point == 0):
                self._seek(container, stream, point)
                decoded = None
            fresh = False
            expected = point
            first = True
            overshot = False
            if decoded is None:
                decoded = self._decoded(container, stream)
            for frame in decoded:
                if self._index_of is None or frame.pts is None:
                    idx = expected
                else:
                    idx = self._index_of.get(frame.pts)
                    if idx is None:
                        continue
                if first and point > 0 and idx > target:
                    overshot = True
                    break
                first = False
                expected = idx + 1
                if idx >= target:
                    yield idx, frame
            if not overshot:
                return
            decoded = None

    def _fetch(self, index: int) -> av.VideoFrame:
        """Decoded frame ``index`` for :meth:`read`: from the cache, by decoding on from the
        previous request, or by seeking."""
        frame = self._cache.get(index)
        if frame is not None:
            self._cache.move_to_end(index)
            return frame
        key = self._keyframe_before(index)
        if self._ra_iter is None or not key <= self._ra_next <= index:
            self._ra_iter = self._iter_from(self._ra, self._ra_stream, key)
            self._ra_next = key
        keep_from = index - self._cache_size + 1
        try:
            for idx, frame in self._ra_iter:
                self._ra_next = idx + 1
                if idx >= keep_from:
                    self._cache[idx] = frame
                    self._cache.move_to_end(idx)
                    while len(self._cache) > self._cache_size:
                        self._cache.popitem(last=False)
                if idx >= index:
                    break
        except _PacketError as e:
            self._ra_iter = None
            raise VideoError(f"cannot decode frame {index} ({e})", self.path) from None
        frame = self._cache.get(index)
        if frame is None:
            self._ra_iter = None
            raise VideoError(f"frame {index} cannot be decoded (the file is damaged)", self.path)
        return frame

    # -- public reading -----------------------------------------------------------------------

    def frames(
        self,
        start: int = 0,
        stop: int | None = None,
        *,
        grey: bool = False,
        on_error: Literal["raise", "stop"] = "raise",
        yuv: bool = False,
    ) -> Iterator[tuple[int, float, np.ndarray]]:
        """Decode frames ``start .. stop - 1`` in order.

        Parameters
        ----------
        start, stop : int
            Frame range, like a slice (``stop=None`` for the end).
        grey : bool
            Yield grey images taken straight from the decoded luma plane (no RGB
            conversion; limited-range luma is stretched to 0..255), close to
            ``cv2.cvtColor(rgb, cv2.COLOR_RGB2GRAY)``.
        on_error : {"raise", "stop"}
            What to do when the decoder rejects a damaged frame in the middle of the file:
            raise :class:`VideoError`, or stop cleanly and set :attr:`truncated_at`.
            A file that is cut off always stops cleanly and sets :attr:`truncated_at`.
        yuv : bool
            Yield :class:`Yuv420` frames, the decoder's planes without any colour
            conversion (in :attr:`yuv_colour`; a ValueError when that is None).

        Yields
        ------
        frame_index : int
        timestamp : float
            Seconds since the first frame of the video.
        image : (height, width, 3) uint8 RGB, or (height, width) uint8 grey, or Yuv420
            A new array each time; the caller may keep or modify it.
        """
        self._check_open()
        if on_error not in ("raise", "stop"):
            raise ValueError(f"on_error must be 'raise' or 'stop', not {on_error!r}")
        start = max(0, int(start))
        stop = self.n_frames if stop is None else min(int(stop), self.n_frames)
        if yuv:
            colour = self.yuv_colour
            if colour is None:
                raise ValueError(f"{self.path}: its frames are not 8-bit limited-range yuv420p")
            return self._frames(start, stop, lambda f: _to_yuv(f, colour), on_error)
        return self._frames(start, stop, _to_grey if grey else _to_rgb, on_error)

    def _frames(self, start, stop, convert, on_error):
        if start >= stop:
            return
        decoded = None  # the primed decoder's frames, when it is used
        if start == 0 and self._primed is not None:
            container, _, kept, rest = self._unprime()
            decoded = _replay(kept, rest)
            del kept, rest
        else:
            self._drop_primed()
            container = _open_input(self.path)
        try:
            stream = container.streams.video[self._stream_pos]
            if decoded is None:
                self._set_threads(stream)
            times = self._times
            expected = start
            try:
                frames = self._iter_from(container, stream, start, fresh=True, decoded=decoded)
                decoded = None
                for idx, frame in frames:
                    if idx >= stop:
                        break
                    if self._closed:
                        raise VideoError("the video reader was closed while reading", self.path)
                    yield idx, float(times[idx]), convert(frame)
                    expected = idx + 1
            except _PacketError as e:
                problem = f"frame {expected} cannot be decoded ({e}); the file is damaged"
                if on_error == "raise":
                    raise VideoError(problem, self.path) from None
                self._mark_truncated(expected, problem)
                return
            if expected < stop:
                self._mark_truncated(
                    expected,
                    f"decoding ended after {expected} of {self.n_frames} frames "
                    "(the file is damaged or truncated)",
                )
        finally:
            container.close()

    def read(self, frame_index: int, *, grey: bool = False) -> np.ndarray:
        """Decode one frame by index (random access).

        Seeks to the keyframe at or before the frame and decodes forward; requests that
        move forward a little continue decoding without seeking, and the last
        ``cache_size`` frames decoded are kept, so a frame strip stays responsive.

        Parameters
        ----------
        frame_index : int
            ``0 <= frame_index < n_frames``.
        grey : bool
            Return the grey (luma) image as :meth:`frames` does.

        Returns
        -------
        image : (height, width, 3) uint8 RGB, or (height, width) uint8 grey
            A new array; modifying it does not affect later reads.

        Raises
        ------
        IndexError
            ``frame_index`` is outside the video.
        VideoError
            The frame cannot be decoded.
        """
        self._check_open()
        frame = self._fetch(self._check_index(frame_index))
        return _to_grey(frame) if grey else _to_rgb(frame)

    def thumbnails(
        self, n: int, size: int | tuple[int, int] = 96, *, exact: bool = True
    ) -> tuple[np.ndarray, np.ndarray]:
        """Evenly spaced small frames for an overview strip.

        Parameters
        ----------
        n : int
            Number of thumbnails (fewer if the video has fewer frames).
        size : int or (width, height)
            An int is the length of the longer side (aspect ratio kept); a pair is the exact
            thumbnail size.
        exact : bool
            True: exactly evenly spaced frames, decoded with as few seeks as possible.
            False: the keyframe nearest each position instead (one decode per thumbnail, much
            faster on long files with sparse keyframes; duplicates are dropped, so fewer than
            ``n`` may come back).

        Returns
        -------
        indices : (m,) int64
            Frame index of each thumbnail, increasing.
        images : (m, thumb_height, thumb_width, 3) uint8 RGB
        """
        self._check_open()
        n = int(n)
        if n <= 0:
            raise ValueError(f"number of thumbnails must be positive, not {n}")
        if isinstance(size, int | np.integer):
            scale = int(size) / max(self.width, self.height)
            tw = max(1, round(self.width * scale))
            th = max(1, round(self.height * scale))
        else:
            tw, th = (int(v) for v in size)
        targets = np.unique(np.round(np.linspace(0, self.n_frames - 1, n)).astype(np.int64))
        if not exact:
            keys = self._key_idx
            nearest = np.abs(targets[:, None] - keys[None, :]).argmin(axis=1)
            targets = np.unique(keys[nearest])

        self._ra_iter = None  # thumbnails move the random-access decoder
        indices, images = [], []
        it: Iterator[tuple[int, av.VideoFrame]] | None = None
        pos = -1
        for target in (int(t) for t in targets):
            if it is None or not self._keyframe_before(target) <= pos <= target:
                it = self._iter_from(self._ra, self._ra_stream, target)
            try:
                for idx, frame in it:
                    pos = idx + 1
                    if idx >= target:
                        small = frame.reformat(
                            width=tw, height=th, format="rgb24", interpolation="AREA"
                        )
                        indices.append(idx)
                        images.append(small.to_ndarray())
                        break
                else:
                    it = None
            except _PacketError:
                it = None
        self._ra_iter = None
        if not images:
            raise VideoError("no thumbnails could be decoded", self.path)
        return np.asarray(indices, np.int64), np.stack(images)

    # -- closing ------------------------------------------------------------------------------

    def close(self) -> None:
        """Release the file. Iterators from :meth:`frames` stop with a VideoError if used."""
        if self._closed:
            return
        self._closed = True
        self._cache.clear()
        self._ra_iter = None
        self._drop_primed()
        self._ra.close()

    def __enter__(self) -> VideoReader:
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def probe(path: str | Path) -> VideoInfo:
    """Summarise a video file: frame rate, exact frame count, size, duration, codecs.

    Raises
    ------
    VideoError
        As :class:`VideoReader`.
    """
    with VideoReader(path, cache_size=1) as reader:
        return reader.info()


# --------------------------------------------------------------------------------------------
# writing

# AVColorSpace / AVColorPrimaries / AVColorTransferCharacteristic SMPTE170M (BT.601, as used by
# the RGB -> YUV conversion below) and AVCOL_RANGE_MPEG, written into the H.264 stream so that
# players convert back with the same matrix.
_AVCOL_SMPTE170M = 6
_AVCOL_RANGE_MPEG = 1


# --------------------------------------------------------------------------------------------
# yuv 4:2:0 frames (the export's passthrough: only the face's box goes through RGB)

# A decoded frame's AVColorSpace tag -> the matrix swscale converts it with, which is what
# ``frame.to_ndarray(format="rgb24")`` (the reader's RGB) uses: the tag's, BT.601 when the
# file says nothing (checked on the shared clips: speaker-e untagged decodes as BT.601,
# speaker-f tagged BT.709 as BT.709, both limited range).
_MATRIX_OF_AVCOL = {1: "bt709", 2: "bt601", 5: "bt601", 6: "bt601"}
_SWS_OF_MATRIX = {"bt601": Colorspace.ITU601, "bt709": Colorspace.ITU709}
_AVCOL_OF_MATRIX = {"bt601": _AVCOL_SMPTE170M, "bt709": 1}
_AVCOL_RANGE_JPEG = 2

SPLICE_MARGIN = 8
"""Luma pixels a box handed to :func:`splice_rgb` must reach beyond the pixels it changes
(or end at the frame's edge): swscale's RGB -> 4:2:0 chroma filter reads up to 2 chroma
samples (4 px) across a box's edge, so chroma further in equals the whole frame's."""


@dataclass(frozen=True)
class VideoColour:
    """How a video's limited-range (16..235) yuv values mean RGB, and the tags written.

    Attributes
    ----------
    matrix : ``"bt601"`` or ``"bt709"``, the YCbCr matrix
    primaries, trc : int
        AVColorPrimaries / AVColorTransferCharacteristic written into the file (tags only;
        no conversion is made). Default SMPTE 170M, what :class:`VideoWriter` always wrote.
    """

    matrix: str = "bt601"
    primaries: int = _AVCOL_SMPTE170M
    trc: int = _AVCOL_SMPTE170M

    def __post_init__(self) -> None:
        if self.matrix not in _SWS_OF_MATRIX:
            raise ValueError(f"matrix must be 'bt601' or 'bt709', got {self.matrix!r}")

    @property
    def colorspace(self) -> int:
        """The AVColorSpace tag of :attr:`matrix`."""
        return _AVCOL_OF_MATRIX[self.matrix]

    @property
    def sws(self) -> Colorspace:
        """The swscale colourspace of :attr:`matrix`."""
        return _SWS_OF_MATRIX[self.matrix]


def yuv_colour_of(frame: av.VideoFrame) -> VideoColour | None:
    """The :class:`VideoColour` a decoded frame is in, when it can be passed through as
    yuv420p (8-bit 4:2:0, limited or unspecified range, BT.601/BT.709 or untagged, which
    swscale and so the reader read as BT.601); None otherwise (full range, 10-bit, 4:2:2,
    BT.2020, ...), and for an odd height: swscale converts odd-height 4:2:0 frames with
    interpolated chroma (up to 243 levels from the even-height path on random chroma), so a
    box would not convert as the whole frame does. Then only the RGB path applies."""
    if frame.format.name != "yuv420p" or int(frame.color_range) == _AVCOL_RANGE_JPEG:
        return None
    if frame.height % 2:
        return None
    matrix = _MATRIX_OF_AVCOL.get(int(frame.colorspace))
    if matrix is None:
        return None
    prim, trc = int(frame.color_primaries), int(frame.color_trc)
    return VideoColour(
        matrix,
        prim if prim not in (0, 2) else _AVCOL_SMPTE170M,
        trc if trc not in (0, 2) else _AVCOL_SMPTE170M,
    )


@dataclass
class Yuv420:
    """One 8-bit 4:2:0 frame as three planes (limited range).

    Attributes
    ----------
    y : (height, width) uint8, luma
    u, v : ((height + 1) // 2, (width + 1) // 2) uint8, chroma (Cb, Cr); sample ``(r, c)``
        covers luma pixels ``2r..2r+1, 2c..2c+1``
    colour : VideoColour, the matrix the planes are in
    """

    y: np.ndarray
    u: np.ndarray
    v: np.ndarray
    colour: VideoColour = VideoColour()

    def __post_init__(self) -> None:
        h, w = self.y.shape
        c = ((h + 1) // 2, (w + 1) // 2)
        if self.u.shape != c or self.v.shape != c:
            raise ValueError(
                f"chroma planes of a {w}x{h} frame must be {c}, got {self.u.shape}, {self.v.shape}"
            )
        if not self.y.dtype == self.u.dtype == self.v.dtype == np.uint8:
            raise ValueError("yuv planes must be uint8")

    @property
    def width(self) -> int:
        return int(self.y.shape[1])

    @property
    def height(self) -> int:
        return int(self.y.shape[0])

    def copy(self) -> Yuv420:
        return Yuv420(self.y.copy(), self.u.copy(), self.v.copy(), self.colour)

    def _own_frame(self) -> av.VideoFrame | None:
        """The yuv420p VideoFrame whose buffers the planes are (the reader's, see
        :func:`_to_yuv`), so :class:`VideoWriter` encodes it without a copy; None when the
        planes are other arrays (made so, or replaced since)."""
        own = getattr(self, "_frame", None)
        if own is None:
            return None
        frame, y, u, v = own
        if self.y is not y or self.u is not u or self.v is not v:
            return None
        return frame


_SWS = threading.local()


def _reformatter(direction: str) -> VideoReformatter:
    """This thread's swscale context for one direction (``"rgb"``, ``"yuv"``), kept: a new
    one per box (what ``frame.reformat`` makes), or one reconfigured for the other
    direction or another size, costs about as much as converting a 1080p face's box
    (measured: 2.2 ms of CPU per 600 x 560 box at a fixed size, 4.2 ms when the size
    changes every call); its slice threads would compete with the export's other stages,
    so boxes convert with threads=1."""
    d = getattr(_SWS, "d", None)
    if d is None:
        d = _SWS.d = {}
    r = d.get(direction)
    if r is None:
        r = d[direction] = VideoReformatter()
    return r


def _plane(frame: av.VideoFrame, k: int, h: int, w: int) -> np.ndarray:
    p = frame.planes[k]
    return np.frombuffer(p, np.uint8).reshape(-1, p.line_size)[:h, :w].copy()


def _av_frame(
    y: np.ndarray, u: np.ndarray, v: np.ndarray, colour: VideoColour, size=None
) -> av.VideoFrame:
    """A yuv420p VideoFrame of ``size`` (default: y's) holding the planes (top left)."""
    h, w = y.shape if size is None else (size[1], size[0])
    f = av.VideoFrame(w, h, "yuv420p")
    for p, a in zip(f.planes, (y, u, v)):
        np.frombuffer(p, np.uint8).reshape(-1, p.line_size)[: a.shape[0], : a.shape[1]] = a
    f.colorspace = colour.colorspace
    f.color_range = ColorRange.MPEG
    return f


def _scratch(fmt: str, w: int, h: int) -> av.VideoFrame:
    """This thread's reusable input frame of ``fmt`` and size (swscale reads it during
    the call only): a new VideoFrame per box costs its allocation and, for
    ``av.VideoFrame.from_ndarray``, a copy (0.3 ms for a 1080p face's box)."""
    d = getattr(_SWS, "frames", None)
    if d is None:
        d = _SWS.frames = {}
    key = (fmt, w, h)
    f = d.get(key)
    if f is None:
        if len(d) >= 8:  # the passthrough's boxes are quantised: a few sizes
            d.clear()
        f = d[key] = av.VideoFrame(w, h, fmt)
    return f


def _rows(frame: av.VideoFrame, k: int, h: int, row_bytes: int) -> np.ndarray:
    """(h, row_bytes) uint8 view of plane ``k`` of ``frame`` (writable, not copied)."""
    p = frame.planes[k]
    return np.frombuffer(p, np.uint8).reshape(-1, p.line_size)[:h, :row_bytes]


def _to_yuv(frame: av.VideoFrame, colour: VideoColour) -> Yuv420:
    """The planes of a decoded frame (copied: the decoder keeps its buffers for the frames
    that refer to them). A frame not in ``colour`` (a stream that changes format midway)
    is converted to it.

    The copy goes into a new yuv420p VideoFrame whose planes (views, when its rows have
    no padding) the Yuv420 holds, so :meth:`VideoWriter.write` encodes that frame as it
    is: one copy of the frame between decoder and encoder instead of two (0.4-0.5 ms of
    CPU per 1080p frame each). The new frame carries none of the decoded one's
    properties (picture type, side data), which libx264 would act on."""
    if yuv_colour_of(frame) != colour:
        frame = frame.reformat(
            format="yuv420p", dst_colorspace=colour.sws, dst_color_range=ColorRange.MPEG
        )
    h, w = frame.height, frame.width
    ch, cw = (h + 1) // 2, (w + 1) // 2
    own = av.VideoFrame(w, h, "yuv420p")
    sizes = ((h, w), (ch, cw), (ch, cw))
    if any(own.planes[k].line_size != sizes[k][1] for k in range(3)):
        # rows with padding: plain arrays (the planes of a Yuv420 are contiguous)
        return Yuv420(
            _plane(frame, 0, h, w), _plane(frame, 1, ch, cw), _plane(frame, 2, ch, cw), colour
        )
    planes = []
    for k, (ph, pw) in enumerate(sizes):
        dst = _rows(own, k, ph, pw)
        np.copyto(dst, _rows(frame, k, ph, pw))
        planes.append(dst)
    yuv = Yuv420(*planes, colour)
    yuv._frame = (own, *planes)
    return yuv


def _clip_box(box, w: int, h: int) -> tuple[int, int, int, int]:
    x0, y0, x1, y1 = (int(b) for b in box)
    x0, y0 = max(0, x0), max(0, y0)
    return x0, y0, max(x0, min(w, x1)), max(y0, min(h, y1))


def yuv420_to_rgb(
    yuv: Yuv420, box: tuple[int, int, int, int] | None = None, out: np.ndarray | None = None
) -> np.ndarray:
    """RGB of a box of a 4:2:0 frame, exactly as the whole frame's conversion gives it.

    The box is converted by swscale with the frame's matrix and limited range, as
    :meth:`VideoReader.frames` converts whole frames; its corner is taken down to even
    coordinates so its chroma samples are the frame's (swscale upsamples 4:2:0 by
    repetition, so the box's pixels equal the whole frame's exactly:
    tests/io/test_video_yuv.py).

    Parameters
    ----------
    yuv : Yuv420
    box : (x0, y0, x1, y1), exclusive ends, clipped to the frame; None for the whole frame
    out : (height, width, 3) uint8, optional
        A frame-sized buffer: the box is written at its place in it (the rest is left
        alone) and ``out`` is returned.

    Returns
    -------
    (y1 - y0, x1 - x0, 3) uint8 RGB (a new array), or ``out``
    """
    h, w = yuv.height, yuv.width
    x0, y0, x1, y1 = _clip_box((0, 0, w, h) if box is None else box, w, h)
    # the crop: corner down to even, ends up to even where the frame allows (an odd-height
    # crop takes swscale's interpolating path, which differs from the whole frame's)
    ax, ay = x0 - x0 % 2, y0 - y0 % 2
    bx, by = min(w, x1 + x1 % 2), min(h, y1 + y1 % 2)
    if x1 <= x0 or y1 <= y0:
        rgb = np.zeros((y1 - y0, x1 - x0, 3), np.uint8)
        if out is None:
            return rgb
        return out
    cw, ch = (bx - ax + 1) // 2, (by - ay + 1) // 2
    f = _scratch("yuv420p", bx - ax, by - ay)
    _rows(f, 0, by - ay, bx - ax)[:] = yuv.y[ay:by, ax:bx]
    _rows(f, 1, ch, cw)[:] = yuv.u[ay // 2 : ay // 2 + ch, ax // 2 : ax // 2 + cw]
    _rows(f, 2, ch, cw)[:] = yuv.v[ay // 2 : ay // 2 + ch, ax // 2 : ax // 2 + cw]
    f.colorspace = yuv.colour.colorspace
    f.color_range = ColorRange.MPEG
    # swscale writes rgba a third faster than rgb24, with the same RGB bytes (the reader's
    # rgb24: tests/io/test_video_yuv.py); OpenCV drops the fourth channel on its way from
    # the converted frame's buffer (read in place) to the result, in the copy there was
    g = _reformatter("rgb").reformat(f, format="rgba", threads=1)
    rgba = _rows(g, 0, by - ay, 4 * (bx - ax)).reshape(by - ay, bx - ax, 4)
    rgba = rgba[y0 - ay : y1 - ay, x0 - ax : x1 - ax]
    if out is None:
        return cv2.cvtColor(rgba, cv2.COLOR_RGBA2RGB)
    dst = out[y0:y1, x0:x1]
    if cv2.cvtColor(rgba, cv2.COLOR_RGBA2RGB, dst=dst) is not dst:  # pragma: no cover
        # OpenCV made a new array (an out it cannot write in place): copy it over
        dst[:] = cv2.cvtColor(rgba, cv2.COLOR_RGBA2RGB)
    return out


def rgb_to_yuv420(
    rgb: np.ndarray, colour: VideoColour = VideoColour()
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``(y, u, v)`` planes of an RGB image, as :class:`VideoWriter` converts its frames
    (swscale, ``colour``'s matrix, limited range; an odd width or height is padded by
    repeating the last column/row first, so the last chroma samples are the writer's).

    Parameters
    ----------
    rgb : (h, w, 3) uint8 RGB, or (h, w, 4) uint8 RGBA (the GL readback's layout: the
        fourth channel is ignored, the planes are those of its first three), either
        possibly a view with a row stride

    Returns
    -------
    y : (h, w) uint8; u, v : ((h + 1) // 2, (w + 1) // 2) uint8
    """
    arr = np.asarray(rgb)
    if arr.ndim != 3 or arr.shape[2] not in (3, 4) or arr.dtype != np.uint8:
        raise ValueError(f"rgb must be (h, w, 3) or (h, w, 4) uint8, got {arr.shape} {arr.dtype}")
    h, w, c = arr.shape
    if h % 2 or w % 2:
        arr = np.pad(arr, ((0, h % 2), (0, w % 2), (0, 0)), mode="edge")
    ph, pw = arr.shape[:2]
    # swscale reads rgba 2.2x faster than rgb24 (its SIMD input path) and gives the same
    # bytes (tests/io/test_video_yuv.py compares with the writer's rgb24 conversion); the
    # RGB -> RGBA conversion (or the RGBA copy) goes straight into a reused input frame
    f = _scratch("rgba", pw, ph)
    dst = _rows(f, 0, ph, 4 * pw).reshape(ph, pw, 4)
    if c == 3:
        cv2.cvtColor(arr, cv2.COLOR_RGB2RGBA, dst=dst)
    else:
        dst[:] = arr
    f = _reformatter("yuv").reformat(
        f,
        format="yuv420p",
        dst_colorspace=colour.sws,
        dst_color_range=ColorRange.MPEG,
        threads=1,
    )
    ch, cw = (h + 1) // 2, (w + 1) // 2
    return _plane(f, 0, h, w), _plane(f, 1, ch, cw), _plane(f, 2, ch, cw)


def _chroma_mask(changed: np.ndarray) -> np.ndarray:
    """((bh + 1) // 2, (bw + 1) // 2) uint8, nonzero where any of the (up to) four pixels
    a chroma sample covers is ``changed`` ((bh, bw) bool or 0/1 uint8): pairs of rows
    or-ed by OpenCV, then each pair of bytes read as one uint16 (6x faster than four
    strided numpy ors, 70x than ``.any`` over a reshape)."""
    m = changed.view(np.uint8)
    bh, bw = m.shape
    if bh % 2 or bw % 2:
        m = np.pad(m, ((0, bh % 2), (0, bw % 2)))
    rows = cv2.bitwise_or(m[0::2], m[1::2])  # contiguous, an even number of columns
    return cv2.compare(rows.view(np.uint16), 0, cv2.CMP_NE)


def splice_rgb(yuv: Yuv420, rgb: np.ndarray, origin: tuple[int, int], changed: np.ndarray) -> None:
    """Write the ``changed`` pixels of an RGB box into a 4:2:0 frame, in place.

    The box is converted with the frame's matrix (:func:`rgb_to_yuv420`); a luma sample is
    written where its pixel is ``changed``, a chroma sample where any of the (up to) four
    pixels it covers is. Every other byte of ``yuv`` stays as it was, so the frame outside
    the changed pixels is the decoded frame exactly (no +-1 step from a round trip through
    RGB at the box's edge).

    For the chroma written to equal the whole frame's conversion of the same pixels, the
    box must reach :data:`SPLICE_MARGIN` pixels beyond the changed ones on every side (or
    end at the frame's edge).

    Parameters
    ----------
    yuv : Yuv420, modified
    rgb : (bh, bw, 3) uint8 RGB, or (bh, bw, 4) uint8 RGBA (the fourth channel ignored),
        the box's pixels
    origin : (x0, y0), the box's top left corner in the frame; both even
    changed : (bh, bw) bool, the pixels to write
    """
    x0, y0 = int(origin[0]), int(origin[1])
    bh, bw = rgb.shape[:2]
    if x0 % 2 or y0 % 2:
        raise ValueError(f"the box's corner must be even, got ({x0}, {y0})")
    if x0 < 0 or y0 < 0 or x0 + bw > yuv.width or y0 + bh > yuv.height:
        raise ValueError(
            f"a {bw}x{bh} box at ({x0}, {y0}) is not inside the {yuv.width}x{yuv.height} frame"
        )
    if changed.shape != (bh, bw):
        raise ValueError(f"changed must be {(bh, bw)}, got {changed.shape}")
    changed = np.ascontiguousarray(changed, dtype=bool)
    if bh == 0 or bw == 0 or not changed.any():
        return
    ny, nu, nv = rgb_to_yuv420(rgb, yuv.colour)
    # cv2.copyTo writes into the planes' views in place (5x np.copyto(where=))
    cv2.copyTo(ny, changed.view(np.uint8), yuv.y[y0 : y0 + bh, x0 : x0 + bw])
    m = _chroma_mask(changed)
    cy, cx = y0 // 2, x0 // 2
    ch, cw = m.shape
    cv2.copyTo(nu, m, yuv.u[cy : cy + ch, cx : cx + cw])
    cv2.copyTo(nv, m, yuv.v[cy : cy + ch, cx : cx + cw])


class _AudioCarrier:
    """Copy the first audio stream of a source file into a :class:`VideoWriter`'s output.

    Packets are remuxed unchanged when the output container (and common players) accept the
    codec, otherwise decoded and re-encoded to AAC. Source time ``ref`` seconds (the source's
    first video frame plus ``audio_start``) becomes output time 0, so audio stays in sync with
    a video whose frame 0 is that source frame. Output ends at the video's duration: exactly
    when re-encoding, within one audio packet (about 23 ms for AAC) when remuxing.
    """

    def __init__(self, source: Path, fmt: str, audio_start: float):
        self.source = source
        self._in = _open_input(source)
        try:
            streams = self._in.streams.audio
            if not streams:
                raise VideoError("has no audio stream to carry over", source)
            self._ain = streams[0]
            if self._ain.codec_context is None:
                raise VideoError("no decoder is available for its audio codec", source)
            video = self._in.streams.video
            v0 = Fraction(0)
            if video and video[0].start_time is not None:
                v0 = video[0].start_time * video[0].time_base
            self._ref = v0 + Fraction(audio_start).limit_denominator(10**9)
            self.codec = self._ain.codec_context.name
            self.remux = self.codec in _REMUX_AUDIO[fmt]
        except BaseException:
            self._in.close()
            raise
        self._packets = self._in.demux(self._ain)
        self._pending = None
        self._src_done = False
        self.problem: str | None = None

    # -- setup --------------------------------------------------------------------------------

    def add_stream(self, container) -> None:
        if self.remux:
            try:
                self._out = container.add_stream_from_template(self._ain)
                self._tick = self._ain.time_base
                self._offset = round(self._ref / self._tick)
                return
            except ValueError:
                self.remux = False
        cc = self._ain.codec_context
        src_rate = int(cc.sample_rate or 48000)
        self._rate = src_rate if src_rate in _AAC_RATES else 48000
        self._layout = "mono" if cc.channels == 1 else "stereo"
        self._out = container.add_stream("aac", rate=self._rate)
        self._out.codec_context.layout = self._layout
        self._out.codec_context.bit_rate = 128_000 if self._layout == "mono" else 192_000
        self._resampler = av.AudioResampler(format="fltp", layout=self._layout, rate=self._rate)
        self._buf = np.zeros((1 if self._layout == "mono" else 2, 0), np.float32)
        self._out_pos = 0  # samples encoded
        self._skip: int | None = None  # samples to drop (>0) or pad (<0) before the first

    # -- feeding ------------------------------------------------------------------------------

    def _next_packet(self):
        if self._pending is not None:
            packet, self._pending = self._pending, None
            return packet
        if self._src_done:
            return None
        while True:
            try:
                packet = next(self._packets)
            except StopIteration:
                self._src_done = True
                return None
            except (av.FFmpegError, OSError) as e:
                self._src_done = True
                self.problem = f"the audio of {self.source} ends early ({_av_message(e)})"
                return None
            if packet.size > 0 or not self.remux:
                return packet

    def pump(self, container, until: Fraction) -> None:
        """Write the audio for output time ``[.., until)`` seconds."""
        if self.remux:
            self._pump_remux(container, until)
        else:
            self._pump_encode(container, until)

    def _pump_remux(self, container, until: Fraction) -> None:
        tick = self._tick
        while (packet := self._next_packet()) is not None:
            if packet.pts is None:
                continue
            start = (packet.pts - self._offset) * tick
            if start >= until:
                self._pending = packet
                return
            if start + (packet.duration or 0) * tick < 0:
                continue  # before the output starts (a packet ending at 0 is kept: priming)
            packet.pts -= self._offset
            if packet.dts is not None:
                packet.dts -= self._offset
            packet.stream = self._out
            container.mux(packet)

    def _decode_more(self) -> bool:
        """Decode source audio into the sample buffer; False once the source is exhausted."""
        packet = self._next_packet()
        try:
            frames = self._ain.codec_context.decode(packet)  # None flushes
        except av.FFmpegError as e:
            self.problem = f"the audio of {self.source} is damaged ({_av_message(e)})"
            frames = []
        pieces = []
        for frame in frames:
            if self._skip is None:
                t0 = Fraction(0) if frame.pts is None else frame.pts * frame.time_base
                self._skip = round((self._ref - t0) * self._rate)
            for res in self._resampler.resample(frame):
                pieces.append(res.to_ndarray())
        if packet is None:
            pieces.extend(r.to_ndarray() for r in self._resampler.resample(None))
        if pieces:
            data = np.concatenate([self._buf, *pieces], axis=1).astype(np.float32, copy=False)
            if self._skip is not None and self._skip != 0:
                if self._skip > 0:  # the source starts before the output: drop the excess
                    drop = min(self._skip, data.shape[1])
                    data = data[:, drop:]
                    self._skip -= drop
                else:  # the source starts after the output: pad with silence
                    data = np.concatenate(
                        [np.zeros((data.shape[0], -self._skip), np.float32), data], 1
                    )
                    self._skip = 0
            self._buf = data
        return packet is not None

    def _pump_encode(self, container, until: Fraction) -> None:
        target = round(until * self._rate)
        more = True
        while self._out_pos + self._buf.shape[1] < target and more:
            more = self._decode_more()
        k = min(target - self._out_pos, self._buf.shape[1])
        if k <= 0:
            return
        frame = av.AudioFrame.from_ndarray(
            np.ascontiguousarray(self._buf[:, :k]), format="fltp", layout=self._layout
        )
        frame.sample_rate = self._rate
        frame.pts = self._out_pos
        frame.time_base = Fraction(1, self._rate)
        for packet in self._out.encode(frame):
            container.mux(packet)
        self._out_pos += k
        self._buf = self._buf[:, k:]

    def finish(self, container, duration: Fraction) -> None:
        self.pump(container, duration)
        if not self.remux:
            for packet in self._out.encode(None):
                container.mux(packet)
        self.close()

    def close(self) -> None:
        self._in.close()


def _discard(container, tmp: Path) -> None:
    """Finalizer for a writer that was never closed: drop its temporary file."""
    with contextlib.suppress(Exception):
        container.close()
    with contextlib.suppress(OSError):
        tmp.unlink()


def x264_asm_flags() -> str | None:
    """The x264 CPU flags to encode with, for output that is the same on every run.

    Measured on an AMD EPYC (Zen 4) with the FFmpeg that PyAV ships: with x264's own CPU
    detection, which selects its AVX-512 code, encoding the same frames twice gives
    different streams (even with one thread); with the flags capped at AVX2 every run is
    identical, and as fast. Returns the highest of ``AVX2``, ``AVX``, ``SSE4.2``,
    ``SSSE3``, ``SSE2`` this x86-64 Linux CPU has, or None elsewhere (x264 then detects;
    other platforms were not seen to vary).
    """
    if platform.machine().lower() not in ("x86_64", "amd64"):
        return None
    try:
        with open("/proc/cpuinfo", encoding="utf-8") as f:
            line = next((ln for ln in f if ln.startswith("flags")), "")
    except OSError:
        return None
    flags = set(line.split(":", 1)[-1].split())
    for name, need in (
        ("AVX2", {"avx2", "fma", "bmi1", "bmi2", "avx"}),
        ("AVX", {"avx", "sse4_2"}),
        ("SSE4.2", {"sse4_2"}),
        ("SSSE3", {"ssse3"}),
        ("SSE2", {"sse2"}),
    ):
        if need <= flags:
            return name
    return None


_WRITER_SWS_THREADS = 1
"""swscale threads of :meth:`VideoWriter.write`'s RGB conversion: one, in the writer's
thread (as :func:`rgb_to_yuv420`): slice threads cost more CPU per frame and compete with
the encoder's threads for the cores; the bytes are the same either way."""


class VideoWriter:
    """Write an H.264 video (libx264, yuv420p) at an exact frame rate, atomically.

    Frames go to a temporary file beside ``path``; :meth:`close` finishes it and moves it into
    place with ``os.replace``. If anything fails, or the ``with`` block raises, the temporary
    file is removed and an existing file at ``path`` is left untouched.

    Parameters
    ----------
    path : str or Path
        ``.mp4`` (or ``.m4v``), ``.mov`` or ``.mkv``. MP4/MOV files are written with the index
        at the front ("faststart").
    fps : float, int, str or Fraction
        Frame rate; see :func:`frame_rate_fraction` (29.97 means exactly 30000/1001). Frame
        ``i`` is stamped at exactly ``i / fps``.
    width, height : int
        Size of the frames given to :meth:`write`. H.264 in yuv420p needs even sizes; an odd
        width or height is padded by repeating the last column/row, see ``output_size``.
    crf : int
        libx264 constant rate factor (0 lossless, 18 visually lossless, 23 default).
    audio_from : str or Path, optional
        A file whose first audio stream is carried over: copied without re-encoding when the
        codec suits the container (AAC, MP3, ALAC, AC-3 in MP4), otherwise re-encoded to AAC;
        trimmed to the video's duration.
    audio_start : float
        Where in the source (seconds after its first video frame) output frame 0 begins, for
        a video made from a later part of the source.
    preset : str
        libx264 speed preset (``"ultrafast"`` .. ``"veryslow"``).
    rotation : int
        Display rotation in degrees written into the file (as a phone's video carries it:
        pass :attr:`VideoReader.rotation` of the source); the frames are stored as given.
    colour : VideoColour, optional
        The matrix RGB frames are converted with and the colour tags written; default
        BT.601 with SMPTE 170M tags. :class:`Yuv420` frames must be in it (pass the
        source's :attr:`VideoReader.yuv_colour` to write its planes as they are).

    Attributes
    ----------
    path : Path
    rate : Fraction
    fps : float
    output_size : (width, height)
        Size in the file (``width``/``height`` rounded up to even).
    n_written : int
        Frames written so far.

    Raises
    ------
    VideoError
        Unsupported file extension, an ``audio_from`` file that is missing or has no audio,
        or a failure while writing (e.g. the disk is full).

    Examples
    --------
    >>> out = VideoWriter("stimulus.mp4", 25, 360, 288, audio_from="source.mp4")  # doctest: +SKIP
    >>> with out:  # doctest: +SKIP
    ...     for image in images:
    ...         out.write(image)
    """

    def __init__(
        self,
        path: str | Path,
        fps: float | int | str | Fraction,
        width: int,
        height: int,
        crf: int = 18,
        audio_from: str | Path | None = None,
        *,
        audio_start: float = 0.0,
        preset: str = "medium",
        reproducible: bool = True,
        rotation: int = 0,
        colour: VideoColour | None = None,
    ):
        self.path = Path(path)
        self.colour = VideoColour() if colour is None else colour
        fmt = _OUTPUT_FORMATS.get(self.path.suffix.lower())
        if fmt is None:
            raise VideoError(
                f"cannot write '{self.path.suffix}' videos; use .mp4, .m4v, .mov or .mkv",
                self.path,
            )
        self.rate = frame_rate_fraction(fps)
        self.fps = float(self.rate)
        self.width, self.height = int(width), int(height)
        if self.width < 1 or self.height < 1:
            raise ValueError(f"frame size must be positive, not {width}x{height}")
        self.output_size = (self.width + self.width % 2, self.height + self.height % 2)
        self.n_written = 0
        self._closed = False
        self._audio = None
        self._rgba: av.VideoFrame | None = None  # RGB frames' reused input (see write)
        self._sws: VideoReformatter | None = None
        if audio_from is not None:
            self._audio = _AudioCarrier(Path(audio_from), fmt, audio_start)
        self._atomic = atomic_path(self.path, suffix=self.path.suffix)
        self._tmp = self._atomic.__enter__()
        try:
            options = {"movflags": "+faststart"} if fmt in ("mp4", "mov") else {}
            self._container = av.open(str(self._tmp), mode="w", format=fmt, options=options)
            x264_options = {"crf": str(int(crf)), "preset": preset}
            self.x264_asm = x264_asm_flags() if reproducible else None
            if self.x264_asm is not None:
                x264_options["x264-params"] = f"asm={self.x264_asm}"
            stream = self._container.add_stream("libx264", rate=self.rate, options=x264_options)
            stream.width, stream.height = self.output_size
            stream.pix_fmt = "yuv420p"
            cc = stream.codec_context
            cc.time_base = 1 / self.rate
            cc.colorspace = self.colour.colorspace
            cc.color_primaries = self.colour.primaries
            cc.color_trc = self.colour.trc
            cc.color_range = _AVCOL_RANGE_MPEG
            if rotation % 360:
                # the display rotation players apply (a phone video's tag, carried over so
                # the stimulus plays upright as its source does); frames stay as given
                stream.set_display_rotation(int(rotation))
            self._stream = stream
            if self._audio is not None:
                self._audio.add_stream(self._container)
        except BaseException as e:
            self._abort(e)
            if isinstance(e, av.FFmpegError | OSError):
                raise self._failure("cannot be written", e) from None
            raise
        self._finalizer = weakref.finalize(self, _discard, self._container, self._tmp)

    @property
    def audio_problem(self) -> str | None:
        """Why the carried-over audio ended before the video, if it did because of damage."""
        return None if self._audio is None else self._audio.problem

    def write(self, image: np.ndarray | Yuv420) -> None:
        """Append one frame.

        Parameters
        ----------
        image : (height, width, 3) uint8 RGB, or a Yuv420 in :attr:`colour` (its planes
            go to the encoder as they are)
        """
        if self._closed:
            raise VideoError("the video writer is already closed", self.path)
        if isinstance(image, Yuv420):
            return self._encode(self._yuv_frame(image))
        arr = np.asarray(image)
        if arr.dtype != np.uint8 or arr.shape != (self.height, self.width, 3):
            raise ValueError(
                f"expected a ({self.height}, {self.width}, 3) uint8 RGB image, "
                f"got {arr.shape} {arr.dtype}"
            )
        self._encode(self._rgb_frame(arr))

    def _rgb_frame(self, arr: np.ndarray) -> av.VideoFrame:
        """The yuv420p frame of an RGB image, as :func:`rgb_to_yuv420` converts: RGB ->
        RGBA straight into the writer's reused input frame (swscale's SIMD input path,
        2.2x faster than rgb24 for the same bytes: tests/io/test_video_yuv.py::
        test_rgba_input_converts_as_rgb24), an odd last column/row repeated there, and
        the writer's own swscale context (kept: a new one per frame costs its set-up)."""
        pw, ph = self.output_size
        if self._rgba is None:
            self._rgba = av.VideoFrame(pw, ph, "rgba")
            self._sws = VideoReformatter()
        dst = _rows(self._rgba, 0, ph, 4 * pw).reshape(ph, pw, 4)
        h, w = self.height, self.width
        inner = dst[:h, :w]
        if cv2.cvtColor(arr, cv2.COLOR_RGB2RGBA, dst=inner) is not inner:  # pragma: no cover
            inner[:] = cv2.cvtColor(arr, cv2.COLOR_RGB2RGBA)
        if pw > w:  # as np.pad(mode="edge"): the last column, then the last row, repeated
            dst[:h, w] = dst[:h, w - 1]
        if ph > h:
            dst[h] = dst[h - 1]
        return self._sws.reformat(
            self._rgba,
            format="yuv420p",
            dst_colorspace=self.colour.sws,
            dst_color_range=ColorRange.MPEG,
            threads=_WRITER_SWS_THREADS,
        )

    def _yuv_frame(self, yuv: Yuv420) -> av.VideoFrame:
        if (yuv.height, yuv.width) != (self.height, self.width):
            raise ValueError(
                f"expected a {self.width}x{self.height} frame, got {yuv.width}x{yuv.height}"
            )
        if yuv.colour.matrix != self.colour.matrix:
            raise ValueError(f"a {yuv.colour.matrix} frame given to a {self.colour.matrix} writer")
        y = yuv.y
        pad_w = self.output_size[0] - self.width
        pad_h = self.output_size[1] - self.height
        if pad_w or pad_h:  # as write() pads RGB: the last column/row repeated
            y = np.pad(y, ((0, pad_h), (0, pad_w)), mode="edge")
        else:
            own = yuv._own_frame()
            if own is not None:  # the reader's frame: encoded as it is (x264 copies it)
                own.colorspace = self.colour.colorspace
                own.color_range = ColorRange.MPEG
                return own
        return _av_frame(y, yuv.u, yuv.v, self.colour)

    def _encode(self, frame: av.VideoFrame) -> None:
        frame.pts = self.n_written
        frame.time_base = 1 / self.rate
        try:
            for packet in self._stream.encode(frame):
                self._container.mux(packet)
            self.n_written += 1
            if self._audio is not None:
                self._audio.pump(self._container, self.n_written / self.rate)
        except (av.FFmpegError, OSError) as e:
            self._abort(e)
            raise self._failure("writing failed", e) from None

    def close(self) -> None:
        """Finish the file and move it into place. Idempotent."""
        if self._closed:
            return
        if self.n_written == 0:
            err = VideoError("no frames were written, so no video was saved", self.path)
            self._abort(err)
            raise err
        try:
            for packet in self._stream.encode(None):
                self._container.mux(packet)
            if self._audio is not None:
                self._audio.finish(self._container, self.n_written / self.rate)
            self._container.close()
        except (av.FFmpegError, OSError) as e:
            self._abort(e)
            raise self._failure("writing failed", e) from None
        self._closed = True
        self._finalizer.detach()
        self._atomic.__exit__(None, None, None)

    def abort(self) -> None:
        """Stop without saving: remove the temporary file, leave ``path`` untouched."""
        if not self._closed:
            self._abort(VideoError("writing was aborted", self.path))

    def _abort(self, exc: BaseException) -> None:
        self._closed = True
        finalizer = getattr(self, "_finalizer", None)
        if finalizer is not None:
            finalizer.detach()
        container = getattr(self, "_container", None)
        if container is not None:
            with contextlib.suppress(Exception):
                container.close()
        if self._audio is not None:
            with contextlib.suppress(Exception):
                self._audio.close()
        # atomic_path removes the temporary file when the exception is thrown into it (and
        # re-raises an OSError as a FileWriteError, which the caller raises itself)
        with contextlib.suppress(FileWriteError):
            self._atomic.__exit__(type(exc), exc, exc.__traceback__)

    def _failure(self, what: str, e: BaseException) -> StudioError:
        """The error for a failed write: a :class:`FileWriteError` when the disk is full or
        a size limit was reached, else a :class:`VideoError`."""
        if isinstance(e, OSError) and getattr(e, "errno", None) in _DISK_FULL:
            return write_error(self.path, e)
        return VideoError(f"{what} ({_av_message(e)})", self.path)

    def __enter__(self) -> VideoWriter:
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        if exc_type is None:
            self.close()
        else:
            self.abort()
