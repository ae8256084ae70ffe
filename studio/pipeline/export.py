"""Stimulus export: a tracked video re-rendered with the face manipulated.

For every frame of the source video: the colour appearance parameters of the frame under the
tracked shape (:meth:`AAM.project_appearance`), the manipulation
(:class:`studio.core.manipulate.ManipulationPipeline`: smoothing, delay, transfer, limits,
gains, fold guard), the manipulated appearance texture and shape synthesised by the output
model, rendered with feathered compositing into the frame (or onto a plain colour) and
written as H.264 with the source's audio carried over. Same frame count and rate as the
source. Frames where tracking failed are written unmodified and flagged.

Next to ``OUT.mp4`` the export writes

* ``OUT.json``: the settings record (every setting, the sha256 of the source video, the
  track and the model files, studio version, renderer, frame count); :func:`reproduce`
  re-runs an export from it;
* ``OUT.params.csv``: the manipulated shape, appearance and pose parameters per frame.

:func:`export_set` runs a condition matrix (e.g. gains x targets) across processes and writes
one manifest of the outputs.

Decoding, compute/render and encoding run in three threads connected by small queues
(PyAV releases the GIL while it decodes and encodes; numpy and the GL driver do while they
work), so on two cores the three stages overlap.
"""

from __future__ import annotations

import concurrent.futures as cf
import csv
import dataclasses
import itertools
import json
import math
import multiprocessing
import os
import platform
import queue
import threading
import time
from collections.abc import Callable, Iterator, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

import studio
from studio.core.manipulate import (
    Manipulation,
    ManipulationPipeline,
    model_fingerprint,
    reference_pose,
)
from studio.core.model import AAM
from studio.core.threads import limit_blas_threads
from studio.core.warp import sample_points
from studio.errors import Cancelled, StudioError
from studio.io.atomic import atomic_path, write_json_atomic

EXPORT_FORMAT = "studio-export"
EXPORT_VERSION = 1
SET_FORMAT = "studio-export-set"
MANIFEST_FORMAT = "studio-export-manifest"
RENDERERS = ("gl", "cpu")
BACKGROUNDS = ("composite", "plain", "video")

Progress = Callable[[int, int], None]
Cancel = Callable[[], bool]


class ExportError(StudioError):
    """An export cannot run: inputs that do not fit together, a changed input on reproduce,
    a malformed settings or set file."""


# ============================================================================ settings


@dataclass(frozen=True, eq=False)
class ExportSettings:
    """Everything besides the inputs that decides an exported stimulus.

    Attributes
    ----------
    manipulation : studio.core.manipulate.Manipulation
    background : "composite" (the face feathered into the source frame), "plain" (the
        face on ``background_colour``) or "video" (the face feathered into frames of
        ``background_video``, e.g. the target person's own video for a map or copy: see
        :class:`BackgroundVideo`)
    background_colour : (r, g, b) uint8 for the plain background
    background_video, background_track : the canvas video for ``background="video"`` and
        its track (a track CSV or ``.npy`` of points, with the output model's template): where
        the face sits in each canvas frame
    background_frame : one frame of ``background_video`` as a still canvas, the face's pose
        following the source's head movement from that frame's pose (see
        :class:`BackgroundVideo`); None runs the canvas video in sequence (looping) with the
        face at the canvas's own tracked pose
    feather_px : width of the feathered edge of the face, pixels
    colour_match : "none", "mean" or "meanstd" (see :func:`studio.core.render_cpu.composite`)
    detail : 0..1, how much of each frame's own detail, the part of its appearance the
        model cannot represent (the projection residual in the base frame: skin texture,
        the teeth and eyes of that frame), is carried onto the manipulated face. 0 (the
        default) renders the face from the model alone, as the paper does; 1 adds the whole
        residual, warped with the manipulated shape, so gain 1 gives back the frame (to
        resampling) and gains change only what the model represents. Not with a transfer
        onto another person (it would carry the source's identity)
    crf, preset : libx264 quality and speed
    """

    manipulation: Manipulation = field(default_factory=Manipulation)
    background: str = "composite"
    background_colour: tuple[int, int, int] = (128, 128, 128)
    background_video: str | None = None
    background_track: str | None = None
    background_frame: int | None = None
    feather_px: float = 4.0
    colour_match: str = "none"
    detail: float = 0.0
    crf: int = 18
    preset: str = "veryfast"

    def __post_init__(self) -> None:
        s = object.__setattr__
        s(self, "manipulation", Manipulation.coerce(self.manipulation))
        if self.background not in BACKGROUNDS:
            raise ValueError(
                f"background must be 'composite', 'plain' or 'video', got {self.background!r}"
            )
        for name in ("background_video", "background_track"):
            v = getattr(self, name)
            s(self, name, None if v is None else str(v))
        if self.background == "video" and (
            self.background_video is None or self.background_track is None
        ):
            raise ValueError("background 'video' needs background_video and background_track")
        f = self.background_frame
        if f is not None:
            if isinstance(f, bool) or int(f) != f or int(f) < 0:
                raise ValueError(f"background_frame must be a frame index >= 0, got {f!r}")
            s(self, "background_frame", int(f))
        col = tuple(int(c) for c in self.background_colour)
        if len(col) != 3 or not all(0 <= c <= 255 for c in col):
            raise ValueError(f"background_colour must be three values 0..255, got {col}")
        s(self, "background_colour", col)
        s(self, "feather_px", float(self.feather_px))
        if not self.feather_px >= 0:
            raise ValueError(f"feather_px must be >= 0, got {self.feather_px}")
        if self.colour_match not in ("none", "mean", "meanstd"):
            raise ValueError(f"colour_match must be none, mean or meanstd: {self.colour_match!r}")
        s(self, "detail", float(self.detail))
        if not (0.0 <= self.detail <= 1.0):
            raise ValueError(f"detail must be in [0, 1], got {self.detail}")
        if self.detail > 0 and self.manipulation.transfer_target is not None:
            raise ValueError(
                "detail carries the source person's own appearance into the output; it "
                "cannot be used with a transfer onto another model (set detail 0)"
            )
        s(self, "crf", int(self.crf))

    def replace(self, **changes: Any) -> ExportSettings:
        """A copy with ``changes``; manipulation fields may be given directly."""
        own = {f.name for f in dataclasses.fields(self)}
        mine = {k: v for k, v in changes.items() if k in own}
        manip = {k: v for k, v in changes.items() if k not in own}
        if manip:
            mine["manipulation"] = mine.get("manipulation", self.manipulation).replace(**manip)
        return dataclasses.replace(self, **mine)

    def to_dict(self) -> dict[str, Any]:
        return {
            "manipulation": self.manipulation.to_dict(),
            "background": self.background,
            "background_colour": list(self.background_colour),
            "background_video": self.background_video,
            "background_track": self.background_track,
            "background_frame": self.background_frame,
            "feather_px": self.feather_px,
            "colour_match": self.colour_match,
            "detail": self.detail,
            "crf": self.crf,
            "preset": self.preset,
        }

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> ExportSettings:
        """From :meth:`to_dict`, or a flat dict mixing export and manipulation fields."""
        own = {f.name for f in dataclasses.fields(cls)}
        kw = {k: v for k, v in d.items() if k in own}
        rest = {k: v for k, v in d.items() if k not in own}
        m = Manipulation.coerce(kw.pop("manipulation", None))
        if rest:
            m = m.replace(**rest)
        return cls(manipulation=m, **kw)

    @classmethod
    def coerce(cls, settings: Any) -> ExportSettings:
        if settings is None:
            return cls()
        if isinstance(settings, cls):
            return settings
        if isinstance(settings, Mapping):
            return cls.from_dict(settings)
        return cls(manipulation=Manipulation.coerce(settings))


@dataclass
class ExportResult:
    """What an export produced.

    Attributes
    ----------
    path, record_path, params_path : the video, ``OUT.json`` and ``OUT.params.csv``
    n_frames : frames written (the source's frame count)
    fps : frame rate (the source's)
    failed_frames : indices of frames passed through unmodified (tracking failed)
    renderer : the renderer actually used ("gl" or "cpu")
    seconds : wall time of the export
    """

    path: Path
    record_path: Path
    params_path: Path
    n_frames: int
    fps: float
    failed_frames: list[int]
    renderer: str
    seconds: float
    notes: list[str] = field(default_factory=list)

    @property
    def speed(self) -> float:
        """Exported video seconds per wall-clock second (3 means three times real time)."""
        return (self.n_frames / self.fps) / self.seconds if self.seconds > 0 else math.inf


# ============================================================================ inputs


def _load_model(model: AAM | str | Path | None) -> tuple[AAM | None, Path | None]:
    if model is None or isinstance(model, AAM):
        return model, None
    from studio.io.model_file import load_model

    p = Path(model)
    return load_model(p), p


@dataclass
class _TrackPoints:
    """A track as (n_frames, n_points, 2) points and a validity mask."""

    points: np.ndarray
    ok: np.ndarray
    path: Path | None = None


def _track_points(track: Any, n_frames: int, n_points: int) -> _TrackPoints:
    """Accept a ``studio.pipeline.track.Track``, a track CSV path, or an array
    (n_frames, n_points, 2) with NaN rows where tracking failed (or an ``.npy`` of one)."""
    path = None
    if isinstance(track, (str, Path)):
        path = Path(track)
        if path.suffix.lower() == ".npy":
            try:
                track = np.load(path, allow_pickle=False)
            except (OSError, ValueError) as e:
                raise ExportError(f"cannot read the track points ({e})", path) from None
        else:
            from studio.pipeline.track import read_track_csv

            track = read_track_csv(path)
    if isinstance(track, np.ndarray):
        pts = np.asarray(track, dtype=np.float64)
        ok = np.all(np.isfinite(pts.reshape(len(pts), -1)), axis=1)
    else:
        pts, ok = _points_of_track(track)
    if pts.ndim != 3 or pts.shape[1:] != (n_points, 2):
        raise ExportError(
            f"the track has points of shape {pts.shape[1:]} but the model has {n_points} points",
            path,
        )
    if len(pts) < n_frames:  # frames beyond the track's end count as failed
        pad = np.full((n_frames - len(pts), n_points, 2), np.nan)
        pts = np.concatenate([pts, pad])
        ok = np.concatenate([ok, np.zeros(n_frames - len(ok), dtype=bool)])
    return _TrackPoints(pts[:n_frames], ok[:n_frames].copy(), path)


def _points_of_track(track: Any) -> tuple[np.ndarray, np.ndarray]:
    """A ``studio.pipeline.track.Track`` as points indexed by video frame (its rows start at
    ``frame_index[0]``, which need not be 0) and where it has a fit."""
    pts = np.asarray(track.points, dtype=np.float64)
    ok = np.all(np.isfinite(pts.reshape(len(pts), -1)), axis=1)
    success = getattr(track, "success", None)
    if success is not None:
        ok &= np.asarray(success, dtype=bool).reshape(-1)[: len(pts)]
    index = getattr(track, "frame_index", None)
    if index is None:
        return pts, ok
    index = np.asarray(index, dtype=np.int64).reshape(-1)
    n = int(index.max()) + 1 if len(index) else 0
    full = np.full((n, *pts.shape[1:]), np.nan)
    full_ok = np.zeros(n, dtype=bool)
    full[index] = pts
    full_ok[index] = ok
    return full, full_ok


class BackgroundVideo:
    """The canvas of ``background="video"``: frames of another video, typically the target
    person's own for a map or copy (the source's behaviour on the target's face, in a video
    of the target), and where the face sits in them.

    The face's pose in output frame ``i`` is ``A_i o Ref^-1 o Q_i`` (similarities, model
    frame to image): ``Q_i`` the manipulated pose of the source's face, ``Ref`` the source's
    reference pose (the median pose of its track, which the pose gain scales about), both
    in the output model's frame, and ``A_i`` the pose of the canvas person's own face,
    fitted to the canvas track with the output model's shape model. So the source's head
    movement *relative to its reference* is carried onto the canvas face, in model-frame
    units (it scales with the face). With ``pose_gain`` 0 the face sits exactly where the
    canvas face is.

    The canvas frame itself is moved rigidly with the face (:meth:`moved_canvas`: the
    image similarity taking ``A_i`` to the output pose), so the canvas person's head, hair
    and shoulders follow the face and the face's border meets its own head, not a double
    contour. The canvas's edges are repeated where the move uncovers them.

    Still (``frame`` given): every output frame is drawn from that one canvas frame (pick
    one with the mouth closed and a typical pose, e.g. the target's neutral frame).
    Sequence (``frame`` None): output frame ``i`` is canvas frame ``i`` (looping when the
    canvas is shorter) and ``A_i`` its tracked pose (the nearest tracked frame's where the
    canvas track has none); use ``pose_gain`` 0 there, so the face and head move as in the
    canvas video instead of adding the source's movement to it.

    Parameters
    ----------
    video, track : the canvas video and its track (CSV, ``.npy`` or points array)
    model : the output model (the target's for a map, the copy model for a copy)
    frame : the still frame's index, or None for the sequence
    """

    def __init__(self, video: str | Path, track: Any, model: AAM, frame: int | None = None):
        from studio.io.video import VideoReader

        self.path = Path(video)
        self.reader = VideoReader(self.path)
        try:
            n = self.reader.n_frames
            self.size = (self.reader.width, self.reader.height)
            tp = _track_points(track, n, model.template.n_points)
            self.track_path = tp.path
            self.frame = frame
            if frame is not None:
                if not 0 <= frame < n:
                    raise ExportError(
                        f"background frame {frame} is outside the video's 0..{n - 1}", self.path
                    )
                if not tp.ok[frame]:
                    raise ExportError(
                        f"the background track has no face in frame {frame}", tp.path or self.path
                    )
                self._still = self.reader.read(frame)
            elif not tp.ok.any():
                raise ExportError("the background track has no face in any frame", tp.path)
            # each canvas frame's nearest tracked frame (itself where tracked)
            ok = np.flatnonzero(tp.ok)
            at = np.arange(n)
            pos = np.searchsorted(ok, at)
            before = ok[np.clip(pos - 1, 0, len(ok) - 1)]
            after = ok[np.clip(pos, 0, len(ok) - 1)]
            self._nearest = np.where(np.abs(at - before) <= np.abs(after - at), before, after)
            self._points = tp.points
            self._shape = model.shape
            self._anchor: dict[int, np.ndarray] = {}
            self.n_frames = n
        except BaseException:
            self.reader.close()
            raise

    def index(self, i: int) -> int:
        """The canvas frame of output frame ``i``."""
        return self.frame if self.frame is not None else int(i) % self.n_frames

    def canvas(self, i: int) -> np.ndarray:
        """(h, w, 3) uint8 canvas for output frame ``i`` (do not modify it)."""
        if self.frame is not None:
            return self._still
        return self.reader.read(self.index(i))

    def anchor(self, i: int) -> np.ndarray:
        """(4,) pose ``A_i`` of the canvas face for output frame ``i``."""
        j = int(self._nearest[self.index(i)])
        if j not in self._anchor:
            self._anchor[j] = self._shape.project(self._points[j])[1]
        return self._anchor[j]

    def pose(self, i: int, pose: np.ndarray, reference: np.ndarray) -> np.ndarray:
        """``A_i o reference^-1 o pose``: the output pose of frame ``i`` on the canvas."""
        from studio.core.shape import compose_similarity, invert_similarity

        rel = compose_similarity(invert_similarity(reference), pose)
        return compose_similarity(self.anchor(i), rel)

    def moved_canvas(self, i: int, face_pose: np.ndarray) -> np.ndarray:
        """The canvas of frame ``i`` moved rigidly with the face: warped by the image
        similarity ``face_pose o A_i^-1`` (the canvas face's pose onto the output pose), so
        the canvas person's head, hair and neck follow the face and its border meets the
        canvas without a double contour. Exactly the canvas when the face sits at ``A_i``
        (pose gain 0). Pixels moved in from outside repeat the canvas's edge."""
        import cv2

        from studio.core.shape import compose_similarity, invert_similarity, similarity_matrix

        img = self.canvas(i)
        move = similarity_matrix(compose_similarity(face_pose, invert_similarity(self.anchor(i))))
        if np.allclose(move, np.eye(3), rtol=0.0, atol=1e-9):
            return img
        return cv2.warpAffine(
            img,
            move[:2].astype(np.float64),
            self.size,
            flags=cv2.INTER_LINEAR,
            borderMode=cv2.BORDER_REPLICATE,
        )

    def close(self) -> None:
        self.reader.close()


def _sha256(path: Path | None) -> str | None:
    if path is None:
        return None
    from studio.io.video import file_sha256

    return file_sha256(path)


def _model_record(model: AAM | None, path: Path | None) -> dict | None:
    if model is None:
        return None
    return {
        "path": None if path is None else str(path.resolve()),
        "sha256": _sha256(path),
        "fingerprint": model_fingerprint(model),
        "person": model.meta.get("person", ""),
        "template": model.template.name,
        "n_shape_modes": model.n_shape_modes,
        "n_appearance_modes": model.n_appearance_modes,
    }


def machine_info() -> dict[str, Any]:
    """CPU, core count and Python/numpy versions, for records and benchmarks."""
    import av

    return {
        "platform": platform.platform(),
        "processor": platform.processor() or platform.machine(),
        "cpu_count": os.cpu_count(),
        "python": platform.python_version(),
        "numpy": np.__version__,
        "pyav": av.__version__,
    }


# ============================================================================ per-frame numerics


class _Projector:
    """:meth:`AAM.project_appearance` with the per-frame work cut down: the pixels'
    vertices and barycentric weights are gathered once, and the (block-)orthonormal
    appearance basis is one matrix."""

    def __init__(self, model: AAM):
        base = model.base
        tri = base.pixel_vertices
        self.v = [np.ascontiguousarray(tri[:, k]) for k in range(3)]
        self.w = [np.ascontiguousarray(base.bary[:, k : k + 1]) for k in range(3)]
        app = model.appearance
        self.channels = app.channels
        self.mean = app.mean.reshape(-1)
        self.basis = np.ascontiguousarray(app.basis())
        self.sd = app.sd
        self.face_size = model.face_size

    def __call__(self, image: np.ndarray, points: np.ndarray) -> np.ndarray:

        from studio.core.model import level_image, scale_points
        from studio.core.template import face_size

        pts = np.asarray(points, dtype=np.float64)
        fs = face_size(pts)
        if self.face_size / max(fs, 1e-6) >= 0.75:  # level_image's test: no shrinking
            # no shrinking: only the face's bounding box (plus the bilinear neighbours) is
            # ever sampled, so convert just that
            h, w = image.shape[:2]
            x0 = int(np.clip(np.floor(pts[:, 0].min()) - 2, 0, w))
            y0 = int(np.clip(np.floor(pts[:, 1].min()) - 2, 0, h))
            x1 = int(np.clip(np.ceil(pts[:, 0].max()) + 3, 0, w))
            y1 = int(np.clip(np.ceil(pts[:, 1].max()) + 3, 0, h))
            if x1 - x0 < 2 or y1 - y0 < 2:
                x0, y0, x1, y1 = 0, 0, w, h
            small = image[y0:y1, x0:x1].astype(np.float32) * np.float32(1.0 / 255.0)
            pts = pts - [x0, y0]
        else:
            img = image.astype(np.float32) * np.float32(1.0 / 255.0)
            small, f = level_image(img, fs, self.face_size)
            pts = scale_points(pts, f)
        xy = self.w[0] * pts[self.v[0]] + self.w[1] * pts[self.v[1]] + self.w[2] * pts[self.v[2]]
        vals = sample_points(small, xy.astype(np.float32, copy=False))
        self.last_values = vals
        return (self.basis @ (vals.reshape(-1) - self.mean)) / self.sd


def _fill_linear(images: np.ndarray, mask: np.ndarray, rounds: int) -> np.ndarray:
    """The border fill of :func:`studio.core.render_cpu.prepare_texture` without its clip,
    applied to a stack (k, h, w, c) of base-frame images: the fill is linear, so the filled
    mean plus the filled modes is the filled texture."""
    import cv2

    out = images.copy()
    filled = mask.astype(bool).copy()
    out[:, ~filled] = 0.0
    kernel = np.ones((3, 3), np.float32)
    k, h, w, c = out.shape
    flat = out.transpose(1, 2, 0, 3).reshape(h, w, k * c)
    for _ in range(rounds):
        wgt = filled.astype(np.float32)
        num = np.stack(
            [
                cv2.filter2D(
                    np.ascontiguousarray(flat[..., j] * wgt),
                    -1,
                    kernel,
                    borderType=cv2.BORDER_CONSTANT,
                )
                for j in range(k * c)
            ],
            axis=-1,
        )
        den = cv2.filter2D(wgt, -1, kernel, borderType=cv2.BORDER_CONSTANT)
        grow = (~filled) & (den > 0.5)
        if not grow.any():
            break
        flat[grow] = num[grow] / den[grow, None]
        filled |= grow
    if not filled.all():
        flat[~filled] = flat[mask.astype(bool)].mean(0)
    return flat.reshape(h, w, k, c).transpose(2, 0, 1, 3)


class _Texturer:
    """The output model's appearance texture for parameters (sd), already border-filled
    for the renderers: ``clip(A0 + sum_i A_i sd_i lambda_i)`` over the whole base frame."""

    def __init__(self, model: AAM):
        from studio.core.render_cpu import TEXTURE_PAD_PX

        app = model.appearance
        base = app.base
        c = app.channels
        k = app.n_modes
        stack = np.zeros((k + 1, *base.shape, c), np.float32)
        stack[0][base.pixels[:, 0], base.pixels[:, 1]] = app.mean
        # the synthesis modes: the basis itself, or its border-blended version for a
        # multi-segment model (AppearanceModel.synthesis_basis)
        B = app.synthesis_basis().reshape(k, base.n_pixels, c) * app.sd[:, None, None]
        stack[1:, base.pixels[:, 0], base.pixels[:, 1]] = B
        filled = _fill_linear(stack, base.mask, TEXTURE_PAD_PX)
        self.mean = np.ascontiguousarray(filled[0])
        self.modes = np.ascontiguousarray(filled[1:].reshape(k, -1))
        self.shape = self.mean.shape
        self._rows, self._cols = base.pixels[:, 0], base.pixels[:, 1]

    def __call__(
        self, appearance_params: np.ndarray, detail: np.ndarray | None = None
    ) -> np.ndarray:
        """The texture for ``appearance_params`` (sd), plus ``detail`` (h, w, c) float32
        (base-frame values added before the clip, e.g. from :meth:`residual`)."""
        tex = self._unclipped(appearance_params)
        if detail is not None:
            tex += detail
        return np.clip(tex, 0.0, 1.0, out=tex)

    def _unclipped(self, appearance_params: np.ndarray) -> np.ndarray:
        lam = np.asarray(appearance_params, dtype=np.float32)
        return self.mean + (lam @ self.modes).reshape(self.shape) if len(lam) else self.mean.copy()

    def residual(
        self, values: np.ndarray, appearance_params: np.ndarray, weight: float = 1.0
    ) -> np.ndarray:
        """(h, w, c) float32: ``weight`` times what the model leaves out of ``values``
        ((m, c) base-frame samples of a frame, whose parameters are ``appearance_params``):
        the samples minus the model's synthesis, inside the mask, zero outside."""
        rec = self._unclipped(appearance_params)[self._rows, self._cols]
        out = np.zeros(self.shape, np.float32)
        v = np.asarray(values, dtype=np.float32).reshape(len(self._rows), -1)
        out[self._rows, self._cols] = (v - rec) * np.float32(weight)
        return out


def _open_writer(path: Path, rate, size, s: ExportSettings, audio_from, notes: list[str]):
    """A :class:`VideoWriter` with x264's CPU flags pinned (``reproducible``), so the same
    inputs give the same file."""
    from studio.io.video import VideoWriter

    w = VideoWriter(path, rate, size[0], size[1], crf=s.crf, audio_from=audio_from, preset=s.preset)
    if w.x264_asm is None:
        notes.append("the encoder's CPU flags could not be pinned: re-exports may differ slightly")
    return w, w.x264_asm


# ============================================================================ rendering


class _CPURender:
    name = "cpu"

    def __init__(self, model: AAM, size: tuple[int, int]):
        self.base = model.base
        self.triangles = model.template.triangles
        self.size = size

    def __call__(self, texture, dst, frame, s: ExportSettings) -> np.ndarray:
        from studio.core.render_cpu import render_composited

        plain = s.background == "plain"
        return render_composited(
            texture,
            self.base.base_points,
            self.triangles,
            dst,
            frame,
            feather_px=s.feather_px,
            colour_match=s.colour_match,
            tex_mask=None,  # the texture comes border-filled (_Texturer)
            background=s.background_colour if plain else None,
        )

    def close(self) -> None:
        pass

    def info(self) -> str:
        return "studio.core.render_cpu"


class _GLRender:
    name = "gl"

    def __init__(self, model: AAM, size: tuple[int, int]):
        from studio.render.gl import GLRenderer

        w, h = size
        self.r = GLRenderer(w, h)
        self.r.set_mesh(model.base.base_points, model.template.triangles)

    def __call__(self, texture, dst, frame, s: ExportSettings) -> np.ndarray:
        self.r.set_texture(texture)  # border-filled already (_Texturer)
        plain = s.background == "plain"
        return self.r.render_composited(
            dst,
            frame,
            feather_px=s.feather_px,
            colour_match=s.colour_match,
            background=s.background_colour if plain else None,
        )

    def close(self) -> None:
        self.r.release()

    def info(self) -> str:
        return self.r.gl_renderer


def _make_renderer(name: str, model: AAM, size: tuple[int, int], notes: list[str]):
    if name not in RENDERERS:
        raise ValueError(f"renderer must be 'gl' or 'cpu', got {name!r}")
    if name == "gl":
        from studio.render.gl import GLUnavailable

        try:
            return _GLRender(model, size)
        except GLUnavailable as e:
            notes.append(f"OpenGL unavailable ({e}); rendered on the CPU")
    return _CPURender(model, size)


# ============================================================================ the export


def _output_reference(pipe: ManipulationPipeline) -> np.ndarray:
    """The pipeline's reference pose (source frame) in the output model's frame."""
    from studio.core.manipulate import pose_to_target_frame

    ref = pipe.state.reference_pose
    al = pipe.state.alignment
    return ref if al is None else pose_to_target_frame(ref, al)


def _params_header(n_shape: int, n_app: int) -> list[str]:
    return (
        ["frame", "tracked", "pose_a", "pose_b", "pose_tx", "pose_ty"]
        + [f"shape_{i}" for i in range(n_shape)]
        + [f"appearance_{i}" for i in range(n_app)]
    )


def _fmt(v: float) -> str:
    return repr(float(v))


class _Stage(threading.Thread):
    """A worker thread that records its exception for the main thread to re-raise."""

    def __init__(self, target: Callable[[], None], name: str):
        super().__init__(name=name, daemon=True)
        self._fn = target
        self.error: BaseException | None = None

    def run(self) -> None:
        try:
            self._fn()
        except BaseException as e:  # noqa: BLE001 - handed to the main thread
            self.error = e


_END = object()


def _put(q: queue.Queue, item: Any, stop: threading.Event) -> bool:
    while not stop.is_set():
        try:
            q.put(item, timeout=0.1)
            return True
        except queue.Full:
            continue
    return False


def export_video(
    video: str | Path,
    model: AAM | str | Path,
    track: Any,
    out_path: str | Path,
    settings: Any = None,
    target_model: AAM | str | Path | None = None,
    renderer: str = "gl",
    progress: Progress | None = None,
    cancel: Cancel | None = None,
    *,
    record: bool = True,
) -> ExportResult:
    """Export a stimulus: ``video`` re-rendered with the face manipulated.

    Parameters
    ----------
    video : source video file
    model : the source person's AAM (or its model file; a file is recorded by sha256)
    track : the track of ``video`` with ``model``: a ``Track``, a track CSV path, or
        (n_frames, n_points, 2) points with NaN where tracking failed
    out_path : the output video (.mp4, .mov, .mkv)
    settings : ExportSettings, Manipulation (core or the document's) or a dict
    target_model : the model the behaviour is copied/mapped onto, when the manipulation
        names a transfer target
    renderer : "gl" (falls back to "cpu" without OpenGL, noted in the result) or "cpu"
    progress : called with (frames done, total)
    cancel : polled once per frame; True stops the export, removes the partial output and
        raises :class:`studio.errors.Cancelled`
    record : write ``OUT.json`` and ``OUT.params.csv``

    Returns
    -------
    ExportResult
    """
    # the per-frame products are small: BLAS threads would only compete with decode/encode
    with limit_blas_threads(1):
        return _export_video(
            video,
            model,
            track,
            out_path,
            settings,
            target_model,
            renderer,
            progress,
            cancel,
            record,
        )


def _export_video(
    video, model, track, out_path, settings, target_model, renderer, progress, cancel, record
) -> ExportResult:
    from studio.io.video import VideoReader

    t0 = time.perf_counter()
    s = ExportSettings.coerce(settings)
    m = s.manipulation
    out_path = Path(out_path)
    video = Path(video)
    src, src_path = _load_model(model)
    tgt, tgt_path = _load_model(target_model)
    assert src is not None
    if m.transfer_target is None:
        tgt, tgt_path = None, None
    elif tgt is None:
        raise ExportError(
            f"the settings carry the face onto {m.transfer_target!r}; give that model "
            f"(target_model / --target)"
        )
    notes: list[str] = []
    reader = VideoReader(video)
    bg: BackgroundVideo | None = None
    try:
        n = reader.n_frames
        rate = reader.rate
        size = (reader.width, reader.height)
        tp = _track_points(track, n, src.template.n_points)
        if not tp.ok.any():
            notes.append("tracking failed on every frame: the output is the source")
        ref = None
        if tp.ok.any():
            ref = reference_pose(
                np.stack(
                    [
                        src.shape.project(p)[1]
                        for p in tp.points[tp.ok][:: max(1, tp.ok.sum() // 200)]
                    ]
                )
            )
        pipe = ManipulationPipeline(src, m, tgt, fps=float(rate), reference=ref)
        out_model = pipe.output_model
        n_values = 4 + out_model.n_shape_modes + out_model.n_appearance_modes
        project = _Projector(src)
        texturer = _Texturer(out_model)
        if s.background == "video":
            bg = BackgroundVideo(
                s.background_video, s.background_track, out_model, s.background_frame
            )
            size = bg.size
        render = _make_renderer(renderer, out_model, size, notes)
        rows: list[list[str]] = []
        failed: list[int] = []
        stop = threading.Event()
        q_in: queue.Queue = queue.Queue(maxsize=6)
        q_out: queue.Queue = queue.Queue(maxsize=6)
        writer, x264_asm = _open_writer(
            out_path, rate, size, s, video if reader.has_audio else None, notes
        )

        def decode() -> None:
            for i, _, img in reader.frames():
                if not _put(q_in, (i, img), stop):
                    return
            _put(q_in, _END, stop)

        def encode() -> None:
            while True:
                try:
                    item = q_out.get(timeout=0.1)
                except queue.Empty:
                    if stop.is_set():
                        return
                    continue
                if item is _END:
                    return
                writer.write(item)

        dec, enc = _Stage(decode, "export-decode"), _Stage(encode, "export-encode")
        dec.start()
        enc.start()
        done = 0
        try:
            while True:
                for st in (dec, enc):
                    if st.error is not None:
                        raise st.error
                try:
                    item = q_in.get(timeout=0.1)
                except queue.Empty:
                    if not dec.is_alive() and dec.error is None and q_in.empty():
                        break
                    continue
                if item is _END:
                    break
                if cancel is not None and cancel():
                    raise Cancelled()
                i, frame = item
                canvas = frame if bg is None else bg.canvas(i)
                if tp.ok[i]:
                    pts = tp.points[i]
                    p, q = src.shape.project(pts)
                    lam = project(frame, pts)
                    o = pipe.step(i, p, lam, q)
                    if bg is not None:
                        o.pose = bg.pose(i, o.pose, _output_reference(pipe))
                        canvas = bg.moved_canvas(i, o.pose)
                    detail = None
                    if s.detail > 0:  # no transfer: the output model is the source's
                        detail = texturer.residual(project.last_values, lam, s.detail)
                    texture = texturer(o.appearance_params, detail)
                    dst = out_model.shape_instance(o.shape_params, o.pose)
                    image = render(texture, dst, canvas, s)
                    rows.append(
                        [
                            str(i),
                            "1",
                            *map(_fmt, o.pose),
                            *map(_fmt, o.shape_params),
                            *map(_fmt, o.appearance_params),
                        ]
                    )
                else:
                    image = canvas
                    failed.append(i)
                    rows.append([str(i), "0"] + [""] * n_values)
                if not _put(q_out, image, stop):
                    break
                done += 1
                if progress is not None:
                    progress(done, n)
            _put(q_out, _END, stop)
            enc.join()
            if enc.error is not None:
                raise enc.error
            if dec.error is not None:
                raise dec.error
            if done < n:
                notes.append(f"the source decoded only {done} of {n} frames")
            writer.close()
        except BaseException:
            stop.set()
            dec.join(timeout=5)
            enc.join(timeout=5)
            writer.abort()
            raise
        finally:
            render_info = render.info()
            render.close()
    finally:
        reader.close()
        if bg is not None:
            bg.close()
    seconds = time.perf_counter() - t0
    record_path = out_path.with_suffix(".json")
    params_path = out_path.with_name(out_path.stem + ".params.csv")
    result = ExportResult(
        path=out_path,
        record_path=record_path,
        params_path=params_path,
        n_frames=done,
        fps=float(rate),
        failed_frames=failed,
        renderer=render.name,
        seconds=seconds,
        notes=notes,
    )
    if record:
        header = _params_header(out_model.n_shape_modes, out_model.n_appearance_modes)
        with atomic_path(params_path) as tmp, open(tmp, "w", newline="", encoding="utf-8") as f:
            w = csv.writer(f)
            w.writerow(header)
            w.writerows(rows)
        rec = {
            "format": EXPORT_FORMAT,
            "version": EXPORT_VERSION,
            "studio_version": studio.__version__,
            "created": time.strftime("%Y-%m-%dT%H:%M:%S%z"),
            "output": {
                "path": str(out_path.resolve()),
                "sha256": _sha256(out_path),
                "codec": "h264",
                "n_frames": done,
                "fps": float(rate),
                "rate": f"{rate.numerator}/{rate.denominator}",
                "size": list(size),
                "audio": bool(reader.has_audio),
                "crf": s.crf,
                "preset": s.preset,
                "x264_asm": x264_asm,
            },
            "source": {
                "path": str(video.resolve()),
                "sha256": _sha256(video),
                "n_frames": n,
            },
            "track": {
                "path": None if tp.path is None else str(tp.path.resolve()),
                "sha256": _sha256(tp.path),
                "n_tracked": int(tp.ok.sum()),
            },
            "background_video": None
            if bg is None
            else {
                "path": str(bg.path.resolve()),
                "sha256": _sha256(bg.path),
                "track": None if bg.track_path is None else str(bg.track_path.resolve()),
                "track_sha256": _sha256(bg.track_path),
                "frame": bg.frame,
            },
            "model": _model_record(src, src_path),
            "target_model": _model_record(tgt, tgt_path),
            "renderer": render.name,
            "renderer_requested": renderer,
            "renderer_info": render_info,
            "settings": s.to_dict(),
            "frame_count": done,
            "failed_frames": failed,
            "params_csv": params_path.name,
            "seconds": round(seconds, 3),
            "machine": machine_info(),
            "notes": notes,
        }
        write_json_atomic(record_path, rec)
    return result


# ============================================================================ reproduce


def _read_json(path: Path, name: str, kind: str, fmt: str) -> dict:
    """A JSON file of the given ``format``; errors name the file and the problem."""
    try:
        d = json.loads(path.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise ExportError(f"no such {name}", path) from None
    except json.JSONDecodeError as e:
        raise ExportError(f"not valid JSON: {e.msg}", path, e.lineno) from None
    if not isinstance(d, dict) or d.get("format") != fmt:
        got = d.get("format") if isinstance(d, dict) else None
        raise ExportError(f"not {kind} (format {got!r})", path)
    return d


def read_record(path: str | Path) -> dict:
    """A settings record written by :func:`export_video`."""
    path = Path(path)
    rec = _read_json(path, "settings record", "an export settings record", EXPORT_FORMAT)
    if int(rec.get("version", -1)) > EXPORT_VERSION:
        raise ExportError(f"record version {rec.get('version')} is newer than this studio", path)
    return rec


def reproduce(
    settings_json: str | Path,
    out_path: str | Path | None = None,
    *,
    check_inputs: bool = True,
    renderer: str | None = None,
    progress: Progress | None = None,
    cancel: Cancel | None = None,
) -> ExportResult:
    """Re-run the export a settings record describes.

    ``out_path`` defaults to ``OUT.reproduced.mp4`` beside the original. With
    ``check_inputs`` the source video, track and model files must still have the sha256s
    the record holds (else :class:`ExportError` naming the file).
    """
    rec_path = Path(settings_json)
    rec = read_record(rec_path)
    inputs = {"source video": rec["source"], "track": rec["track"], "model": rec["model"]}
    if rec.get("target_model"):
        inputs["target model"] = rec["target_model"]
    bgr = rec.get("background_video")
    if bgr:
        inputs["background video"] = {"path": bgr["path"], "sha256": bgr.get("sha256")}
        if bgr.get("track"):
            inputs["background track"] = {"path": bgr["track"], "sha256": bgr.get("track_sha256")}
    for what, r in inputs.items():
        if not r.get("path"):
            raise ExportError(
                f"the {what} was given as an object, not a file, so the export cannot be "
                f"reproduced from the record",
                rec_path,
            )
        p = Path(r["path"])
        if not p.exists():
            raise ExportError(f"the {what} {p} no longer exists", rec_path)
        if check_inputs and r.get("sha256") and _sha256(p) != r["sha256"]:
            raise ExportError(f"the {what} {p} has changed since the export", rec_path)
    if out_path is None:
        orig = Path(rec["output"]["path"])
        out_path = orig.with_name(orig.stem + ".reproduced" + orig.suffix)
    return export_video(
        rec["source"]["path"],
        rec["model"]["path"],
        rec["track"]["path"],
        out_path,
        ExportSettings.from_dict(rec["settings"]),
        target_model=(rec.get("target_model") or {}).get("path"),
        renderer=renderer or rec.get("renderer", "cpu"),
        progress=progress,
        cancel=cancel,
    )


# ============================================================================ export sets


@dataclass
class Condition:
    """One cell of an export set: its factor values and where its output goes."""

    index: int
    factors: dict[str, Any]
    settings: dict[str, Any]
    target: str | None
    out_path: Path


def _resolve(base: Path, p: Any) -> str | None:
    if p is None:
        return None
    q = Path(p)
    return str(q if q.is_absolute() else (base / q).resolve())


def _label(v: Any) -> str:
    if v is None:
        return "none"
    if isinstance(v, float):
        return f"{v:g}"
    if isinstance(v, (str, Path)):
        return Path(str(v)).stem
    return str(v)


def read_export_set(set_json: str | Path) -> tuple[dict, list[Condition]]:
    """Read an export set file and expand its condition matrix.

    Format (paths relative to the file)::

        {"format": "studio-export-set", "version": 1,
         "video": "clip.mp4", "model": "A.npz", "track": "clip.track.csv",
         "output_dir": "stimuli", "renderer": "cpu",
         "settings": {"background": "composite", "transfer_mode": "map", ...},
         "conditions": {"shape_gain": [0.25, 0.5, 1, 1.5], "target": ["A.npz", "B.npz"]},
         "name": "{video}_{target}_sg{shape_gain}"}

    ``conditions`` is a dict of factor -> values (all combinations) or a list of dicts (the
    cells themselves). A factor is any export or manipulation setting, or ``target`` (a
    model file; ``null`` for none; the source model itself is allowed). ``name`` formats
    the output stem from the factor values (and ``video``); by default factor=value pairs.
    """
    path = Path(set_json)
    d = _read_json(path, "export set file", "an export set", SET_FORMAT)
    for key in ("video", "model", "track"):
        if key not in d:
            raise ExportError(f"the export set names no {key!r}", path)
    base = path.parent
    conds = d.get("conditions", {})
    if isinstance(conds, Mapping):
        names = list(conds)
        values = [v if isinstance(v, list) else [v] for v in conds.values()]
        cells = [dict(zip(names, combo)) for combo in itertools.product(*values)]
    elif isinstance(conds, list):
        cells = [dict(c) for c in conds]
    else:
        raise ExportError("'conditions' must be a dict of lists or a list of dicts", path)
    if not cells:
        cells = [{}]
    out_dir = Path(_resolve(base, d.get("output_dir", ".")))
    video = _resolve(base, d["video"])
    template = d.get("name")
    ext = d.get("extension", ".mp4")
    out: list[Condition] = []
    seen: set[str] = set()
    base_settings = dict(d.get("settings", {}))
    for i, cell in enumerate(cells):
        st = dict(base_settings)
        target = _resolve(base, st.pop("target", None))
        for k, v in cell.items():
            if k == "target":
                target = _resolve(base, v)
            else:
                st[k] = v
        if target is not None:
            st["transfer_target"] = Path(target).stem
        else:
            st["transfer_target"] = None
        try:
            ExportSettings.from_dict(st)
        except (TypeError, ValueError) as e:
            raise ExportError(f"condition {i} ({cell}): {e}", path) from None
        labels = {k: _label(v) for k, v in cell.items()}
        if template:
            try:
                stem = template.format(video=Path(video).stem, index=i, **labels)
            except (KeyError, IndexError) as e:
                raise ExportError(f"'name' uses an unknown factor {e}", path) from None
        else:
            stem = "_".join([Path(video).stem] + [f"{k}{v}" for k, v in labels.items()])
        if stem in seen:
            stem = f"{stem}_{i}"
        seen.add(stem)
        out.append(Condition(i, dict(cell), st, target, out_dir / f"{stem}{ext}"))
    return d, out


def _run_condition(args: dict) -> dict:
    """One condition in a worker process (module-level, so spawn can import it)."""
    try:
        res = export_video(
            args["video"],
            args["model"],
            args["track"],
            args["out_path"],
            ExportSettings.from_dict(args["settings"]),
            target_model=args["target"],
            renderer=args["renderer"],
        )
        return {
            "status": "ok",
            "path": str(res.path),
            "record": str(res.record_path),
            "params": str(res.params_path),
            "n_frames": res.n_frames,
            "failed_frames": len(res.failed_frames),
            "renderer": res.renderer,
            "seconds": round(res.seconds, 3),
            "sha256": _sha256(res.path),
        }
    except (StudioError, ValueError, OSError) as e:
        return {"status": "error", "error": f"{type(e).__name__}: {e}"}


def export_set(
    set_json: str | Path,
    workers: int = 2,
    progress: Progress | None = None,
    cancel: Cancel | None = None,
    renderer: str | None = None,
) -> Path:
    """Run every condition of an export set across ``workers`` processes (spawned) and
    write the manifest ``<output_dir>/<set name>.manifest.json``; returns its path.

    ``progress`` gets (conditions done, total). ``cancel`` is polled while waiting: True
    cancels the conditions not yet started (running ones finish) and raises
    :class:`Cancelled` after writing the manifest of what was done.
    A condition that fails is recorded in the manifest with its error; the others go on.
    """
    set_path = Path(set_json)
    d, conds = read_export_set(set_path)
    base = set_path.parent
    common = {
        "video": _resolve(base, d["video"]),
        "model": _resolve(base, d["model"]),
        "track": _resolve(base, d["track"]),
        "renderer": renderer or d.get("renderer", "gl"),
    }
    jobs = [
        {**common, "out_path": str(c.out_path), "settings": c.settings, "target": c.target}
        for c in conds
    ]
    results: list[dict | None] = [None] * len(jobs)
    t0 = time.perf_counter()
    cancelled = False
    total = len(jobs)
    if progress is not None:
        progress(0, total)
    workers = max(1, int(workers))
    ctx = multiprocessing.get_context("spawn")
    with cf.ProcessPoolExecutor(max_workers=min(workers, total), mp_context=ctx) as pool:
        futs = {pool.submit(_run_condition, j): k for k, j in enumerate(jobs)}
        pending = set(futs)
        done_n = 0
        while pending:
            done, pending = cf.wait(pending, timeout=0.2, return_when=cf.FIRST_COMPLETED)
            for f in done:
                k = futs[f]
                if f.cancelled():
                    results[k] = {"status": "cancelled"}
                else:
                    try:
                        results[k] = f.result()
                    except Exception as e:  # noqa: BLE001 - a crashed worker
                        results[k] = {"status": "error", "error": f"{type(e).__name__}: {e}"}
                done_n += 1
                if progress is not None:
                    progress(done_n, total)
            if not cancelled and cancel is not None and cancel():
                cancelled = True
                for f in pending:
                    f.cancel()
    out_dir = conds[0].out_path.parent if conds else base
    manifest_path = out_dir / f"{set_path.stem}.manifest.json"
    manifest = {
        "format": MANIFEST_FORMAT,
        "version": EXPORT_VERSION,
        "studio_version": studio.__version__,
        "created": time.strftime("%Y-%m-%dT%H:%M:%S%z"),
        "set": str(set_path.resolve()),
        "set_sha256": _sha256(set_path),
        "workers": workers,
        "seconds": round(time.perf_counter() - t0, 3),
        "inputs": common,
        "conditions": [
            {
                "index": c.index,
                "factors": c.factors,
                "target": c.target,
                "output": str(c.out_path),
                **(results[c.index] or {"status": "cancelled"}),
            }
            for c in conds
        ],
    }
    write_json_atomic(manifest_path, manifest)
    if cancelled:
        raise Cancelled()
    return manifest_path


def iter_manifest(manifest_path: str | Path) -> Iterator[dict]:
    """The condition entries of a manifest written by :func:`export_set`."""
    d = json.loads(Path(manifest_path).read_text(encoding="utf-8"))
    if d.get("format") != MANIFEST_FORMAT:
        raise ExportError("not an export manifest", manifest_path)
    yield from d["conditions"]


__all__ = [
    "Condition",
    "ExportError",
    "ExportResult",
    "ExportSettings",
    "export_set",
    "export_video",
    "iter_manifest",
    "machine_info",
    "read_export_set",
    "read_record",
    "reproduce",
]
