"""One exported frame: tracked points -> manipulated parameters -> composited image.

:class:`FrameRenderer` is the whole per-frame work of an export, in one object, so that the
export loop (:func:`studio.pipeline.export.export_video`) and the window's preview call the
same code and the preview shows exactly the exported pixels.

Usage (the export does exactly this, frame by frame)::

    fr = FrameRenderer(model, settings, size=(w, h), fps=25.0,
                       reference=track_reference(model, points, ok))
    for i, frame in enumerate(frames):
        out = fr.render(i, frame, points[i] if ok[i] else None)
        out.image        # (h, w, 3) uint8: the stimulus frame
        out.row()        # its row of OUT.params.csv
    fr.close()

The manipulation is streaming (:class:`studio.core.manipulate.ManipulationPipeline`):
with smoothing or a delay, frame ``i``'s output depends on the frames rendered before it;
without them (and with the same ``reference``) every frame depends only on itself, so a
preview may render any single frame and get the exported pixels. :meth:`reset` starts
the stream again.

What is drawn (:attr:`FrameRenderer.face`):

``"video"``
    The canvas frame's own pixels warped from the canvas face's tracked shape to the
    manipulated shape, plus the appearance change the model predicts
    (:class:`studio.render.compositor.Compositor` in video mode). The canvas is the
    source frame for gains, pose gain, offsets and the temporal controls; for a copy or
    map onto a background video it is the target's frame (moved with the face), with the
    target's tracked shape and the target model's projection of that frame.
``"model-only"``
    The paper's model-only face feathered into the canvas (``render="model"``), or onto
    the plain background colour. A copy or map without a background video is always
    model-only on the plain colour: no pixel of the source person's frame is used.

Frames without a tracked face: the canvas unmodified (the source frame, or the
background video's frame), as before; in a copy or map without a background video, the
last composited frame (plain colour before the first), so the source's frame never shows.

The yuv passthrough (:attr:`FrameRenderer.yuv_passthrough`): in video mode on the source's
own frames, :meth:`FrameRenderer.render` also takes the decoder's 4:2:0 planes
(:class:`studio.io.video.Yuv420`). Only the projector's box and the compositor's region
(:meth:`studio.render.compositor.Compositor.region`, with the margin of
:data:`studio.io.video.SPLICE_MARGIN`) are converted to RGB, with the same swscale
conversion and matrix the whole-frame RGB path uses (so the compositor sees the same
pixels), and only the pixels the compositor changed are converted back and written into
the planes (:func:`studio.io.video.splice_rgb`): every other byte of the output is the
decoded frame's, and a 1080p frame never goes through RGB as a whole (the RGB -> yuv420p
conversion of the whole frame was a third of the export's CPU time). The model-only face
and a background video's canvas take the RGB path: the first's region is the feathered
model render (with a colour-matching band, or the plain colour over the whole frame), not
bounded by ``Compositor.region``; the second's canvas is another video's frame, moved
with the face (resampled as a whole), so no byte of a decoded frame passes through.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from studio.core.manipulate import ManipulationPipeline, reference_pose
from studio.core.model import AAM
from studio.core.texture import Projector
from studio.io.video import SPLICE_MARGIN, Yuv420, splice_rgb, yuv420_to_rgb
from studio.render.compositor import ComposeOptions, Compositor

from .inputs import BackgroundVideo
from .settings import ExportSettings

FACES = ("video", "model-only")


def face_of(settings: Any) -> str:
    """What :class:`FrameRenderer` draws for these settings, without building one:
    ``"video"`` (the frame's own pixels) or ``"model-only"`` (``render="model"``, a plain
    background, or a copy or map without a background video). An export set whose
    conditions should all be made the same way can compare this across them."""
    s = ExportSettings.coerce(settings)
    transfer = s.manipulation.transfer_target is not None
    plain_only = transfer and s.background != "video"
    if s.render == "video" and s.background != "plain" and not plain_only:
        return "video"
    return "model-only"


def track_reference(model: AAM, points: np.ndarray, ok: np.ndarray) -> np.ndarray | None:
    """The reference pose the pose gain scales about: the median pose of (up to about 200
    evenly spaced) tracked frames. ``points`` (n_frames, n_points, 2), ``ok`` (n_frames,)
    bool. None when no frame is tracked."""
    ok = np.asarray(ok, dtype=bool)
    if not ok.any():
        return None
    sel = np.asarray(points)[ok][:: max(1, int(ok.sum()) // 200)]
    return reference_pose(np.stack([model.shape.project(p)[1] for p in sel]))


class FaceBoxProjector(Projector):
    """:class:`studio.core.texture.Projector` that, when the face must be shrunk to the
    model's size first (a face larger than the model's base frame: every HD video), shrinks
    only the face's box instead of the whole frame.

    A 1080p frame converted to float and shrunk with INTER_AREA costs the export more than
    everything else it does on the CPU (50-80 ms per frame on the shared machine); the
    face's box is a tenth of it. INTER_AREA averages source pixel ``x`` into shrunk pixel
    ``u`` over ``[u / f, (u + 1) / f)``, so a box starting at column ``x0`` gives the same
    shrunk pixels as the whole frame when ``x0 * f`` is an integer. The box's corner is
    chosen (up to :attr:`ALIGN_SEARCH_PX` further out) where ``x0 * f`` is nearest an
    integer; the remaining misalignment is a few thousandths of a shrunk pixel, and the
    appearance parameters agree with the whole frame's to about 1e-3 sd
    (tests/pipeline/test_export_render.py). Cutting the box without aligning it moved them
    by up to 0.13 sd on speaker-e (5 grey levels at the worst texture pixel).
    """

    ALIGN_SEARCH_PX = 96

    def __init__(self, model: AAM):
        super().__init__(model)
        self._plans: tuple[bytes, tuple[int, int], tuple] | None = None

    def _plan(self, pts: np.ndarray, w: int, h: int) -> tuple[float, tuple | None]:
        """``(f, crop)`` for ``pts`` in a (w, h) frame: the shrink factor and the aligned
        box of :meth:`_shrink_box` (None where there is none: no shrinking, or the box too
        small). :meth:`box` and :meth:`__call__` of the same frame ask twice (the export
        converts the box before projecting): the last answer is kept."""
        key = pts.tobytes()
        last = self._plans
        if last is not None and last[0] == key and last[1] == (w, h):
            return last[2]
        lo, hi = pts.min(axis=0), pts.max(axis=0)
        # studio.core.template.face_size (the mean of the two extents), from lo and hi
        f = self.face_size / max(0.5 * float((hi[0] - lo[0]) + (hi[1] - lo[1])), 1e-6)
        plan = (f, self._shrink_box(pts, f, w, h, (lo, hi)) if f < 0.75 else None)
        self._plans = (key, (w, h), plan)
        return plan

    def box(self, points: np.ndarray, size: tuple[int, int]) -> tuple[int, int, int, int]:
        """(x0, y0, x1, y1), exclusive ends: the pixels of a (width, height) frame that
        :meth:`__call__` reads for ``points`` (the whole frame where it falls back to
        shrinking all of it), so a caller holding the frame as yuv converts only these."""
        pts = np.asarray(points, dtype=np.float64)
        w, h = int(size[0]), int(size[1])
        f, crop = self._plan(pts, w, h)
        if f >= 0.75:  # no shrinking: Projector's box
            return self.sample_box(pts, (w, h))
        return crop or (0, 0, w, h)

    def _shrink_box(
        self,
        pts: np.ndarray,
        f: float,
        w: int,
        h: int,
        extent: tuple[np.ndarray, np.ndarray] | None = None,
    ) -> tuple[int, int, int, int] | None:
        """The aligned box :meth:`__call__` shrinks by ``f`` (< 0.75), or None where it is
        too small and the whole frame is shrunk instead (``extent``: the points' minimum
        and maximum, when known)."""
        m = math.ceil(2.0 / f) + 2  # bilinear neighbours of the samples, in source px
        lo, hi = (pts.min(axis=0), pts.max(axis=0)) if extent is None else extent
        x0 = self._aligned(min(max(math.floor(lo[0]) - m, 0), w), f)
        y0 = self._aligned(min(max(math.floor(lo[1]) - m, 0), h), f)
        x1 = min(max(math.ceil(hi[0]) + m + 1, 0), w)
        y1 = min(max(math.ceil(hi[1]) + m + 1, 0), h)
        if x1 - x0 < 4 or y1 - y0 < 4:
            return None
        return x0, y0, x1, y1

    def _aligned(self, lo: int, f: float) -> int:
        """The start ``x0`` in ``[lo - ALIGN_SEARCH_PX, lo]`` (and >= 0) with ``x0 * f``
        nearest an integer (0 is exact)."""
        if lo <= 0:
            return 0
        cand = np.arange(max(0, lo - self.ALIGN_SEARCH_PX), lo + 1)
        ph = cand * f
        err = np.abs(ph - np.round(ph))
        return int(cand[np.argmin(err)])

    def __call__(self, image: np.ndarray, points: np.ndarray) -> np.ndarray:
        import cv2

        pts = np.asarray(points, dtype=np.float64)
        h, w = image.shape[:2]
        f, crop = self._plan(pts, w, h)
        if crop is None:  # no shrinking (the base class converts only the box), or too small
            return super().__call__(image, pts)
        x0, y0, x1, y1 = crop
        # shrunk and sampled in 0..255 and scaled to 0..1 after (both are linear): the
        # scale costs a few thousand samples instead of the whole box (~1 ms at 1080p)
        box = image[y0:y1, x0:x1].astype(np.float32)
        small = cv2.resize(box, None, fx=f, fy=f, interpolation=cv2.INTER_AREA)
        # (x - x0 + 0.5) f - 0.5: the whole frame's shrunk coordinates minus x0 f
        pts = (pts - [x0, y0] + 0.5) * f - 0.5
        vals = self.sample(small, pts)
        vals *= np.float32(1.0 / 255.0)
        return self._params(vals)


BOX_SLACK = 24
"""Pixels the passthrough's RGB box reaches beyond the tracked shape's region (the
manipulated face's ring moves out with its displacement; beyond the slack the rest is
converted once the manipulated shape is known)."""

BOX_QUANTUM = 32
"""The passthrough's RGB box has its width and height rounded up to a multiple of this
(where the frame allows), so swscale's contexts keep their size from frame to frame."""


def _grow(box, m: int, size) -> tuple[int, int, int, int]:
    """``box`` grown by ``m`` px on every side, its corner taken down to even, clipped."""
    w, h = size
    x0 = max(0, box[0] - m) // 2 * 2
    y0 = max(0, box[1] - m) // 2 * 2
    return x0, y0, min(w, box[2] + m), min(h, box[3] + m)


def _union(a, b) -> tuple[int, int, int, int]:
    return min(a[0], b[0]), min(a[1], b[1]), max(a[2], b[2]), max(a[3], b[3])


def _inside(a, b) -> bool:
    return b[0] <= a[0] and b[1] <= a[1] and a[2] <= b[2] and a[3] <= b[3]


def _quantised(box, size, q: int = BOX_QUANTUM) -> tuple[int, int, int, int]:
    """``box`` with its corner even and its width and height rounded up to multiples of
    ``q`` (even), moved back inside the frame where it would leave it, clipped when the
    frame is smaller."""
    w, h = size
    out = []
    for lo, hi, n in ((box[0], box[2], w), (box[1], box[3], h)):
        lo = max(0, lo) // 2 * 2
        length = -(-(min(n, hi) - lo) // q) * q
        hi = lo + length
        if hi > n:  # move back to end at the frame's edge (the corner even), clipped
            lo = max(0, (n - length) // 2 * 2)
            hi = n
        out.append((lo, hi))
    (x0, x1), (y0, y1) = out
    return x0, y0, x1, y1


def _quantised_within(box, outer, q: int = BOX_QUANTUM) -> tuple[int, int, int, int]:
    """``box`` (its corner even, inside ``outer``, whose corner is even) with its width and
    height rounded up to multiples of ``q``, moved back to end at ``outer``'s end where it
    would leave it (its corner even), clipped to ``outer``: swscale reconfigures its
    context (twice the conversion's cost) whenever the size changes."""
    out = []
    for lo, hi, olo, ohi in (
        (box[0], box[2], outer[0], outer[2]),
        (box[1], box[3], outer[1], outer[3]),
    ):
        length = -(-(hi - lo) // q) * q
        hi = lo + length
        if hi > ohi:
            lo, hi = max(olo, (ohi - length) // 2 * 2), ohi
        out.append((lo, hi))
    (x0, x1), (y0, y1) = out
    return x0, y0, x1, y1


def _changed(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """(h, w) bool: the pixels where two (h, w, 3) uint8 images differ, by OpenCV (numpy's
    ``(a != b).any(axis=2)`` takes 40x longer on a 1080p face's box): the absolute
    differences, each nonzero one set to 255, to grey: a pixel's grey is 0 exactly where
    all three differences are (any one channel at 255 gives at least 29), 3-4x faster than
    the float channel sum of ``cv2.transform`` it replaces."""
    import cv2

    d = cv2.absdiff(a, b)
    cv2.threshold(d, 0, 255, cv2.THRESH_BINARY, dst=d)
    return cv2.cvtColor(d, cv2.COLOR_RGB2GRAY) > 0


def _framed(frame: np.ndarray, box, inner, pixels: np.ndarray) -> np.ndarray:
    """A new (y1 - y0, x1 - x0, 3) array: ``pixels`` at ``inner`` (a box inside ``box``,
    frame coordinates) and ``frame``'s pixels around it; the same as copying the box out
    of ``frame`` and pasting ``pixels`` in, without copying the inner box twice (it is
    most of the splice's box)."""
    x0, y0, x1, y1 = box
    ix0, iy0, ix1, iy1 = inner
    out = np.empty((y1 - y0, x1 - x0, *frame.shape[2:]), frame.dtype)
    out[iy0 - y0 : iy1 - y0, ix0 - x0 : ix1 - x0] = pixels
    out[: iy0 - y0] = frame[y0:iy0, x0:x1]
    out[iy1 - y0 :] = frame[iy1:y1, x0:x1]
    out[iy0 - y0 : iy1 - y0, : ix0 - x0] = frame[iy0:iy1, x0:ix0]
    out[iy0 - y0 : iy1 - y0, ix1 - x0 :] = frame[iy0:iy1, ix1:x1]
    return out


def _fmt(v: float) -> str:
    return repr(float(v))


@dataclass
class RenderedFrame:
    """One output frame and the parameters it was drawn with.

    Attributes
    ----------
    index : frame index
    image : (H, W, 3) uint8 RGB, the stimulus frame (do not modify: it may be the canvas),
        or a :class:`~studio.io.video.Yuv420` when the frame was given as one (the yuv
        passthrough, see :meth:`FrameRenderer.render`)
    tracked : whether the frame had a tracked face (else ``image`` is the fallback)
    pose : (4,) float64 manipulated similarity pose, output model frame -> image; None
        when not tracked
    shape_params, appearance_params : manipulated parameters of the output model, sd
    pending : the work still to do on ``image`` (the passthrough's write-back when the
        renderer defers it, :attr:`FrameRenderer.defer_splice`), or None; :meth:`finish`
        does it
    """

    index: int
    image: np.ndarray
    tracked: bool
    pose: np.ndarray | None = None
    shape_params: np.ndarray | None = None
    appearance_params: np.ndarray | None = None
    pending: Callable[[], None] | None = field(default=None, repr=False, compare=False)

    def finish(self) -> Any:
        """``image``, with the pending work done (once)."""
        if self.pending is not None:
            work, self.pending = self.pending, None
            work()
        return self.image

    def row(self) -> list[str]:
        """The frame's row of ``OUT.params.csv`` (see
        :func:`studio.pipeline.export.record.params_header`)."""
        if not self.tracked:
            return [str(self.index), "0"]
        return [
            str(self.index),
            "1",
            *map(_fmt, self.pose),
            *map(_fmt, self.shape_params),
            *map(_fmt, self.appearance_params),
        ]


class FrameRenderer:
    """The per-frame renderer of an export (and of the window's preview).

    Parameters
    ----------
    model : AAM
        The source person's model (the track's).
    settings : ExportSettings (or anything :meth:`ExportSettings.coerce` takes)
    target_model : AAM, optional
        The model a copy or map carries the face onto (when the settings name one).
    size : (width, height)
        The output frame size: the source's, or the background video's.
    renderer : "gl" or "cpu" ("gl" falls back to the CPU, noted in :attr:`notes`)
    fps : frame rate (times for the smoothing filter and the gain ramp)
    reference : (4,) the source's reference pose for the pose gain
        (:func:`track_reference` of the track); None takes the first rendered frame's
    background : BackgroundVideo, optional
        The canvas video for ``settings.background == "video"`` (the caller opens and
        closes it).
    ctx : moderngl.Context, optional
        A GL context to render in (the window's); by default a standalone EGL one.

    Attributes
    ----------
    face : "video" or "model-only", what is drawn (see the module's docstring)
    output_model : AAM, the model whose parameters are drawn
    renderer_name : "gl" or "cpu", the renderer actually used
    notes : list of str, what the user should know (fallbacks, settings that did not apply)
    """

    def __init__(
        self,
        model: AAM,
        settings: Any = None,
        *,
        target_model: AAM | None = None,
        size: tuple[int, int],
        renderer: str = "gl",
        fps: float = 25.0,
        reference: np.ndarray | None = None,
        background: BackgroundVideo | None = None,
        ctx: Any = None,
    ):
        s = ExportSettings.coerce(settings)
        self.settings = s
        self.notes: list[str] = []
        transfer = s.manipulation.transfer_target is not None
        if s.background == "video" and background is None:
            raise ValueError("background 'video' needs the BackgroundVideo (background=...)")
        self.background = background if s.background == "video" else None
        self.pipe = ManipulationPipeline(
            model, s.manipulation, target_model if transfer else None, fps=fps, reference=reference
        )
        self.model = model
        self.output_model = self.pipe.output_model
        self.size = (int(size[0]), int(size[1]))
        self.project = FaceBoxProjector(model)
        # copy/map drawn on the plain colour: the source's frame is never a canvas
        self.plain_only = transfer and self.background is None
        colour_match = s.colour_match
        if self.plain_only:
            if s.background == "composite":
                self.notes.append(
                    "a copy or map without a background video is drawn model-only on the plain "
                    "background colour (no pixel of the source person's frame is used)"
                )
            if colour_match != "none":
                self.notes.append("colour matching needs a canvas: not applied")
                colour_match = "none"
        video = face_of(s) == "video"
        if s.render == "video" and not video and s.background == "plain":
            self.notes.append("a plain background has no frame pixels: the face is model-only")
        self.face = "video" if video else "model-only"
        if video and s.detail > 0:
            self.notes.append(
                "detail applies to the model-only face; the video path keeps all of the "
                "frame's detail"
            )
        plain = s.background == "plain" or self.plain_only
        self.options = ComposeOptions(
            mode="video" if video else "model",
            feather_px=s.feather_px,
            colour_match=colour_match,
            background=s.background_colour if plain else None,
            detail=0.0 if video else s.detail,
        )
        # the canvas appearance of a background video: the output model's projection of
        # each canvas frame under its own track (cached per canvas frame)
        self._canvas_project = (
            FaceBoxProjector(self.output_model) if video and self.background is not None else None
        )
        self._canvas_lam: dict[int, np.ndarray] = {}
        self.compositor = Compositor(self.output_model, self.size, renderer, self.options, ctx=ctx)
        self.notes.extend(self.compositor.notes)
        self.renderer_name = self.compositor.name
        self._last: np.ndarray | None = None
        #: whether :meth:`render` can keep a Yuv420 frame as yuv (video mode on the source's
        #: own frames; see the module's docstring)
        self.yuv_passthrough = self.face == "video" and self.background is None
        #: with the passthrough, leave each frame's write-back (the box's conversion to yuv
        #: and :func:`~studio.io.video.splice_rgb`) to :meth:`RenderedFrame.finish`: the
        #: export's encode stage calls it, beside the next frame's rendering
        self.defer_splice = False
        self._rgb: np.ndarray | None = None  # the frame-sized RGB of the passthrough's boxes

    # ------------------------------------------------------------------ info
    def info(self) -> str:
        """The compositor in words (mode and GL_RENDERER / CPU)."""
        return self.compositor.info()

    @property
    def n_values(self) -> int:
        """Values per tracked row of the parameters CSV after ``frame, tracked``."""
        m = self.output_model
        return 4 + m.n_shape_modes + m.n_appearance_modes

    def reset(self) -> None:
        """Start the manipulation stream again (smoothing, delay)."""
        self.pipe.reset()
        self._last = None

    def _reference_out(self) -> np.ndarray:
        """The pipeline's reference pose (source frame) in the output model's frame."""
        from studio.core.manipulate import pose_to_target_frame

        ref = self.pipe.state.reference_pose
        al = self.pipe.state.alignment
        return ref if al is None else pose_to_target_frame(ref, al)

    def _plain(self) -> np.ndarray:
        w, h = self.size
        return np.broadcast_to(
            np.asarray(self.settings.background_colour, np.uint8), (h, w, 3)
        ).copy()

    # ------------------------------------------------------------------ the frame
    def render(
        self, i: int, frame: np.ndarray | Yuv420, points: np.ndarray | None
    ) -> RenderedFrame:
        """Frame ``i`` of the output.

        Parameters
        ----------
        i : frame index in the source video (times, the delay, the background frame)
        frame : (h, w, 3) uint8 RGB, the source frame; or its 4:2:0 planes (Yuv420), which
            with :attr:`yuv_passthrough` are modified in place (only the pixels the face
            changes) and returned as the image; else converted to RGB first
        points : (n_points, 2) float64, the tracked shape in ``frame``, or None where
            tracking failed

        Returns
        -------
        RenderedFrame
        """
        if isinstance(frame, Yuv420):
            if self.yuv_passthrough:
                return self._render_yuv(i, frame, points)
            frame = yuv420_to_rgb(frame)
        bg = self.background
        if points is None or not np.all(np.isfinite(points)):
            if self.plain_only:
                image = self._last if self._last is not None else self._plain()
            else:
                image = frame if bg is None else bg.canvas(i)
            return RenderedFrame(int(i), image, False)
        pts = np.asarray(points, dtype=np.float64)
        p, q = self.model.shape.project(pts)
        lam = self.project(frame, pts)
        o = self.pipe.step(i, p, lam, q)
        canvas_points = None
        canvas_lam = None
        if self.plain_only:
            canvas = None
        elif bg is not None:
            o.pose = bg.pose(i, o.pose, self._reference_out())
            canvas = bg.moved_canvas(i, o.pose)
            if self.face == "video":
                canvas_points = bg.moved_points(i, o.pose)
                canvas_lam = self._background_appearance(i)
        else:
            canvas = frame
            canvas_points, canvas_lam = pts, lam
        dst = self.output_model.shape_instance(o.shape_params, o.pose)
        if self.face == "video":
            image = self.compositor.compose(
                canvas, canvas_points, dst, o.appearance_params, canvas_lam
            )
        else:
            values = self.project.last_values if self.options.detail > 0 else None
            image = self.compositor.compose(
                canvas,
                None,
                dst,
                o.appearance_params,
                canvas_appearance=lam if values is not None else None,
                canvas_values=values,
            )
        if self.plain_only:
            self._last = image
        return RenderedFrame(int(i), image, True, o.pose, o.shape_params, o.appearance_params)

    def _render_yuv(self, i: int, yuv: Yuv420, points: np.ndarray | None) -> RenderedFrame:
        """:meth:`render` of the yuv passthrough: video mode, the source frame as canvas.

        One box goes to RGB before the projection: the projector's box and (a bound of,
        :meth:`~studio.render.compositor.Compositor.region_bound`) the compositor's
        region for the tracked shape, with :data:`BOX_SLACK` for the
        manipulation's displacement and the splice's margin, its size rounded up to
        :data:`BOX_QUANTUM` (swscale reconfigures for every new size); once the
        manipulated shape is known, anything of its region beyond that box is converted
        too. The compositor draws into the frame-sized RGB buffer (valid only there), and
        the box goes back into the planes where it changed (at once, or in
        :meth:`RenderedFrame.finish` with :attr:`defer_splice`)."""
        if points is None or not np.all(np.isfinite(points)):
            return RenderedFrame(int(i), yuv, False)
        w, h = self.size
        if (yuv.width, yuv.height) != (w, h):
            raise ValueError(f"frame must be {w}x{h}, got {yuv.width}x{yuv.height}")
        if self._rgb is None:
            self._rgb = np.zeros((h, w, 3), np.uint8)
        buf = self._rgb  # valid only inside the boxes converted for this frame
        pts = np.asarray(points, dtype=np.float64)
        # the tracked face's region, bounded without the ring (Compositor.region_bound):
        # the exact region is computed once, for the manipulated shape, below
        guess = self.compositor.region_bound(pts)
        box = self.project.box(pts, self.size)
        if guess is not None:
            box = _union(box, _grow(guess, BOX_SLACK, self.size))
        box = _quantised(box, self.size)
        yuv420_to_rgb(yuv, box, out=buf)
        p, q = self.model.shape.project(pts)
        lam = self.project(buf, pts)
        o = self.pipe.step(i, p, lam, q)
        dst = self.output_model.shape_instance(o.shape_params, o.pose)
        done = RenderedFrame(int(i), yuv, True, o.pose, o.shape_params, o.appearance_params)
        region = self.compositor.region(pts, dst)
        if region is None:  # the face misses the frame: the output is the frame
            return done
        need = _grow(region, SPLICE_MARGIN, self.size)  # the splice's chroma taps
        if not _inside(need, box):  # a displacement beyond the slack (rare)
            box = _union(box, need)
            yuv420_to_rgb(yuv, box, out=buf)
        import cv2

        out_box, pixels = self.compositor.compose_box(buf, pts, dst, o.appearance_params, lam)
        if out_box is None:
            return done
        ox0, oy0, ox1, oy1 = out_box
        changed = _changed(pixels, buf[oy0:oy1, ox0:ox1])
        rx, ry, rw, rh = cv2.boundingRect(changed.view(np.uint8))
        if rw == 0:  # nothing changed (gain 1): the frame as decoded
            return done
        # the splice's box: the changed pixels' bounding box with the chroma filter's
        # margin (inside ``need``, so inside the converted box), not the whole RGB box,
        # its size quantised as that box's is
        grown = _grow((ox0 + rx, oy0 + ry, ox0 + rx + rw, oy0 + ry + rh), SPLICE_MARGIN, self.size)
        x0, y0, x1, y1 = _quantised_within(grown, box)
        # where the two boxes overlap (every changed pixel is in both)
        ix0, iy0, ix1, iy1 = max(x0, ox0), max(y0, oy0), min(x1, ox1), min(y1, oy1)
        inner = (slice(iy0 - y0, iy1 - y0), slice(ix0 - x0, ix1 - x0))
        outer = (slice(iy0 - oy0, iy1 - oy0), slice(ix0 - ox0, ix1 - ox0))
        # a new array (buf is the next frame's soon)
        new = _framed(buf, (x0, y0, x1, y1), (ix0, iy0, ix1, iy1), pixels[outer])
        mask = np.zeros(new.shape[:2], bool)
        mask[inner] = changed[outer]

        def splice() -> None:
            splice_rgb(yuv, new, (x0, y0), mask)

        if self.defer_splice:
            done.pending = splice
        else:
            splice()
        return done

    def _background_appearance(self, i: int) -> np.ndarray:
        """The output model's appearance parameters of the background canvas of frame
        ``i`` under its tracked shape (cached per canvas frame)."""
        bg = self.background
        j = bg.index(i)
        lam = self._canvas_lam.get(j)
        if lam is None:
            lam = self._canvas_project(bg.canvas(i), bg.points(i))
            if bg.frame is None and len(self._canvas_lam) > 256:
                self._canvas_lam.clear()
            self._canvas_lam[j] = lam
        return lam

    def close(self) -> None:
        """Free the compositor (GL objects and context)."""
        self.compositor.close()

    def __enter__(self) -> FrameRenderer:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


__all__ = ["FACES", "FrameRenderer", "RenderedFrame", "face_of", "track_reference"]
