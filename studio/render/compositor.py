"""The one compositor: frame, tracked shape, manipulated parameters -> output frame.

Export, live mode and the GUI preview all call :class:`Compositor`, so the preview shows
exactly what is exported and what a participant sees.

Two render modes (:data:`RENDER_MODES`):

``"video"`` (the default)
    The stimulus is made from the frame's own pixels, at the frame's full resolution: the
    face is warped (piecewise affine, sharp sampling) from its tracked shape to
    the manipulated shape, and the change of appearance the model predicts (manipulated
    minus tracked, synthesised in the base frame) is added. An outer ring of vertices that
    map to themselves makes the warp continuous into the untouched frame (no seam). A mouth
    opened wider than the frame's keeps its teeth at their size (upper teeth with the
    upper lip, tongue and lower teeth with the lower) with the oral cavity opening between
    them; an eye opened wider blends in the model's own appearance. At gain 1 (output
    shape and appearance those of the canvas) the output is the canvas, exactly. See
    :mod:`studio.core.render_video` (the CPU oracle) and :mod:`studio.render.video_gl`.
``"model"``
    The paper's model-only face: the output model's appearance texture for the manipulated
    parameters warped onto the manipulated shape and feathered into the canvas (or onto a
    plain colour), optionally colour-matched and carrying the frame's residual detail.
    Bit-for-bit what ``studio.pipeline.export`` rendered before the compositor existed.

``renderer="gl"`` renders with moderngl on an EGL context (:mod:`studio.render.gl`),
falling back to the CPU oracle (noted in :attr:`Compositor.notes`) when no context can be
made. moderngl is imported lazily.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import numpy as np

from studio.core.render_cpu import COLOUR_MATCH_MODES
from studio.core.texture import Texturer

if TYPE_CHECKING:  # pragma: no cover
    from studio.core.model import AAM

RENDER_MODES = ("video", "model")
"""``"video"`` (default): the frame's own pixels; ``"model"``: the paper's model-only face."""

RENDERERS = ("gl", "cpu")


@dataclass(frozen=True)
class ComposeOptions:
    """How :class:`Compositor` draws the face.

    Attributes
    ----------
    mode : ``"video"`` or ``"model"``
    feather_px : float
        Model mode: width of the feathered edge, px.
    colour_match : ``"none"``, ``"mean"`` or ``"meanstd"``
        Model mode: match the face's colour to a band of the canvas around it.
    background : (r, g, b) or None
        Model mode: a plain background colour; None composites into the canvas.
    detail : float
        Model mode: weight of the frame's residual (what the model leaves out of the
        tracked frame) carried onto the face; 0 = none.
    fill : bool
        Video mode: fill mouth/eye interiors the frame lacks from the model's appearance.
    """

    mode: str = "video"
    feather_px: float = 4.0
    colour_match: str = "none"
    background: tuple[int, int, int] | None = None
    detail: float = 0.0
    fill: bool = True

    def __post_init__(self) -> None:
        if self.mode not in RENDER_MODES:
            raise ValueError(f"render mode must be one of {RENDER_MODES}, got {self.mode!r}")
        if self.colour_match not in COLOUR_MATCH_MODES:
            raise ValueError(
                f"colour_match must be one of {COLOUR_MATCH_MODES}, got {self.colour_match!r}"
            )
        if not self.feather_px >= 0:
            raise ValueError(f"feather_px must be >= 0, got {self.feather_px}")
        if not self.detail >= 0:
            raise ValueError(f"detail must be >= 0, got {self.detail}")
        if self.background is not None:
            bg = tuple(int(c) for c in self.background)
            if len(bg) != 3 or min(bg) < 0 or max(bg) > 255:
                raise ValueError(f"background must be (r, g, b) in 0..255, got {self.background}")
            object.__setattr__(self, "background", bg)


class _ModelCPU:
    """Model mode on the CPU: :func:`studio.core.render_cpu.render_composited`."""

    name = "cpu"

    def __init__(self, model: AAM, size: tuple[int, int]):
        self.tex_points = model.base.base_points
        self.triangles = model.template.triangles
        self.shape = (int(size[1]), int(size[0]), 3)

    def __call__(self, texture, dst, canvas, o: ComposeOptions) -> np.ndarray:
        from studio.core.render_cpu import render_composited

        return render_composited(
            texture,
            self.tex_points,
            self.triangles,
            dst,
            canvas,
            feather_px=o.feather_px,
            colour_match=o.colour_match,
            tex_mask=None,  # the texture comes border-filled (Texturer)
            background=o.background if canvas is not None else (o.background or (0, 0, 0)),
            out_shape=self.shape,
        )

    def close(self) -> None:
        pass

    def info(self) -> str:
        return "studio.core.render_cpu"


class _ModelGL:
    """Model mode with moderngl: :meth:`studio.render.gl.GLRenderer.render_composited`."""

    name = "gl"

    def __init__(self, model: AAM, size: tuple[int, int], ctx=None):
        from studio.render.gl import GLRenderer

        w, h = size
        self.r = GLRenderer(w, h, ctx=ctx)
        self.r.set_mesh(model.base.base_points, model.template.triangles)

    def __call__(self, texture, dst, canvas, o: ComposeOptions) -> np.ndarray:
        self.r.set_texture(texture)  # border-filled already (Texturer)
        return self.r.render_composited(
            dst,
            canvas,
            feather_px=o.feather_px,
            colour_match=o.colour_match,
            background=o.background,
        )

    def close(self) -> None:
        self.r.release()

    def info(self) -> str:
        return self.r.gl_renderer


class Compositor:
    """Draws the manipulated face into a frame; one per output size and output model.

    Parameters
    ----------
    model : AAM
        The *output* model: the one whose shape and appearance parameters are given (the
        target's model in a copy or map).
    size : (width, height)
        Size of the frames composed.
    renderer : ``"gl"`` or ``"cpu"``
        ``"gl"`` falls back to ``"cpu"`` when no OpenGL context can be made (noted in
        :attr:`notes`).
    options : ComposeOptions
    ctx : moderngl.Context, optional
        A context to render in (e.g. a Qt widget's); by default a standalone EGL one.

    Attributes
    ----------
    name : ``"gl"`` or ``"cpu"``, the renderer actually used
    notes : list of str, what the user should know (e.g. the GL fallback)

    Examples
    --------
    >>> with Compositor(model, (1920, 1080)) as comp:           # doctest: +SKIP
    ...     out = comp.compose(frame, tracked, manipulated, lam_out, lam_tracked)
    """

    def __init__(
        self,
        model: AAM,
        size: tuple[int, int],
        renderer: str = "gl",
        options: ComposeOptions = ComposeOptions(),
        ctx: Any = None,
    ):
        if renderer not in RENDERERS:
            raise ValueError(f"renderer must be one of {RENDERERS}, got {renderer!r}")
        if not isinstance(options, ComposeOptions):
            raise TypeError(f"options must be ComposeOptions, got {type(options).__name__}")
        w, h = int(size[0]), int(size[1])
        if w <= 0 or h <= 0:
            raise ValueError(f"frame size must be positive, got {w}x{h}")
        self.model = model
        self.size = (w, h)
        self.options = options
        self.notes: list[str] = []
        self._texturer = Texturer(model)
        self._impl: Any = None
        self.name = "cpu"
        if renderer == "gl":
            from studio.render.gl import GLUnavailable

            try:
                self._impl = self._make_gl(ctx)
                self.name = "gl"
            except GLUnavailable as e:
                self.notes.append(f"OpenGL unavailable ({e}); rendered on the CPU")
        if self._impl is None:
            self._impl = self._make_cpu()

    # ------------------------------------------------------------------ construction
    def _make_gl(self, ctx):
        if self.options.mode == "model":
            return _ModelGL(self.model, self.size, ctx)
        from studio.render.video_gl import VideoGL

        return VideoGL(self.model, self.size, self.options, self._texturer, ctx)

    def _make_cpu(self):
        if self.options.mode == "model":
            return _ModelCPU(self.model, self.size)
        from studio.core.render_video import VideoRenderer

        return VideoRenderer(self.model, self.size, self.options, self._texturer)

    # ------------------------------------------------------------------ use
    def info(self) -> str:
        """The renderer in words: ``"studio.core.render_cpu"`` or the GL_RENDERER string,
        with the mode, e.g. ``"video: llvmpipe (LLVM 15.0.6, 256 bits)"``."""
        return f"{self.options.mode}: {self._impl.info()}"

    def _check(self, name: str, a: np.ndarray | None, shape: tuple[int, ...]) -> np.ndarray:
        if a is None:
            raise ValueError(f"{name} is needed in {self.options.mode} mode")
        arr = np.asarray(a, dtype=np.float64)
        if arr.shape != shape:
            raise ValueError(f"{name} must be {shape}, got {arr.shape}")
        if not np.all(np.isfinite(arr)):
            raise ValueError(f"{name} contains NaN or inf")
        return arr

    def compose(
        self,
        canvas: np.ndarray | None,
        canvas_points: np.ndarray | None,
        out_points: np.ndarray,
        out_appearance: np.ndarray,
        canvas_appearance: np.ndarray | None = None,
        canvas_values: np.ndarray | None = None,
    ) -> np.ndarray:
        """The output frame.

        Parameters
        ----------
        canvas : (H, W, 3) uint8 RGB or None
            The frame the face goes into: the source frame for gains, the target person's
            frame for a copy or map onto their video. None (model mode only) draws onto
            the plain ``options.background`` colour (black when that is None).
        canvas_points : (n_points, 2) float64 or None
            The tracked shape of the face in ``canvas`` (the model's template). Video mode.
        out_points : (n_points, 2) float64
            The manipulated shape, in canvas pixels.
        out_appearance : (k,) float64
            The manipulated appearance parameters of the model, sd.
        canvas_appearance : (k,) float64, optional
            The model's appearance parameters of ``canvas`` under ``canvas_points``, sd.
            Needed in video mode and for model-mode detail.
        canvas_values : (m, c) float32, optional
            The base-frame samples of the canvas (``Projector.last_values``), for model-mode
            detail.

        Returns
        -------
        (H, W, 3) uint8, a new array
        """
        o = self.options
        k = self.model.n_appearance_modes
        canvas, dst, lam = self._checked(canvas, out_points, out_appearance)
        if o.mode == "model":
            if canvas is None and o.colour_match != "none":
                raise ValueError("colour matching needs a canvas")
            detail = None
            if o.detail > 0:
                if canvas_values is None or canvas_appearance is None:
                    raise ValueError("detail needs canvas_values and canvas_appearance")
                lam_c = self._check("canvas_appearance", canvas_appearance, (k,))
                detail = self._texturer.residual(canvas_values, lam_c, o.detail)
            texture = self._texturer(lam, detail)
            return self._impl(texture, dst, canvas, o)
        return self._impl(
            canvas, *self._video_args(canvas, canvas_points, dst, lam, canvas_appearance)
        )

    def _checked(self, canvas, out_points, out_appearance):
        """(canvas as an array or None, out_points, out_appearance), checked."""
        w, h = self.size
        n = self.model.template.n_points
        k = self.model.n_appearance_modes
        dst = self._check("out_points", out_points, (n, 2))
        lam = self._check("out_appearance", out_appearance, (k,))
        if canvas is not None:
            canvas = np.asarray(canvas)
            if canvas.shape != (h, w, 3) or canvas.dtype != np.uint8:
                raise ValueError(
                    f"canvas must be ({h}, {w}, 3) uint8, got {canvas.shape} {canvas.dtype}"
                )
        return canvas, dst, lam

    def _video_args(self, canvas, canvas_points, dst, lam, canvas_appearance):
        if canvas is None:
            raise ValueError("video mode needs a canvas (the frame's own pixels)")
        n = self.model.template.n_points
        k = self.model.n_appearance_modes
        src = self._check("canvas_points", canvas_points, (n, 2))
        lam_c = self._check("canvas_appearance", canvas_appearance, (k,))
        return src, dst, lam, lam_c

    def compose_box(
        self,
        canvas: np.ndarray,
        canvas_points: np.ndarray,
        out_points: np.ndarray,
        out_appearance: np.ndarray,
        canvas_appearance: np.ndarray,
    ) -> tuple[tuple[int, int, int, int] | None, np.ndarray | None]:
        """Video mode: :meth:`compose`'s output inside the box of the pixels it may
        change, without the copy of the whole frame (about 1-2 ms at 1080p) a caller that
        only needs the face's pixels (the export's yuv passthrough) would throw away.

        Parameters as :meth:`compose` (all needed).

        Returns
        -------
        box : (x0, y0, x1, y1), exclusive ends, inside :meth:`region`; outside it
            :meth:`compose`'s output is the canvas exactly. None when the face misses the
            frame.
        pixels : (y1 - y0, x1 - x0, 3) uint8, a new array: ``compose(...)[y0:y1, x0:x1]``
            exactly; None with ``box``
        """
        if self.options.mode != "video":
            raise ValueError("compose_box is for video mode; model mode draws the whole frame")
        canvas, dst, lam = self._checked(canvas, out_points, out_appearance)
        return self._impl.box(
            canvas, *self._video_args(canvas, canvas_points, dst, lam, canvas_appearance)
        )

    def region(
        self, canvas_points: np.ndarray, out_points: np.ndarray
    ) -> tuple[int, int, int, int] | None:
        """The box of the frame :meth:`compose` works in, for these shapes.

        Video mode: ``(x0, y0, x1, y1)``, exclusive ends, clipped to the frame, holding
        every canvas pixel :meth:`compose` reads (the samples' taps, the mouth's profiles
        and cavity colour) and every output pixel it may change: outside it the output is
        the canvas exactly, and what the canvas holds there does not matter. None when the
        face misses the frame (the output is the canvas). A caller holding the canvas in
        another form (the export's yuv planes) converts only this box. Model mode: the
        whole frame.

        Parameters
        ----------
        canvas_points, out_points : (n_points, 2) float64, as for :meth:`compose`
        """
        w, h = self.size
        if self.options.mode != "video":
            return 0, 0, w, h
        from studio.core.render_video import TAP_MARGIN

        mesh = self._impl.mesh  # the RingMesh both video renderers draw
        src = np.asarray(canvas_points, dtype=np.float64)
        dst = np.asarray(out_points, dtype=np.float64)
        if mesh.strips is not None:
            src, dst = mesh.strips.uncross(src), mesh.strips.uncross(dst)
        # the ring encloses the mesh (the strips lie between the lips); the margin holds
        # the sampling taps and the bilinear neighbours of the mouth's profiles
        p = np.concatenate([src, dst, mesh.ring_points(src, dst)])
        m = TAP_MARGIN + 1
        lo, hi = p.min(axis=0), p.max(axis=0)  # two reductions, not four (called twice a frame)
        x0 = max(0, int(np.floor(lo[0])) - m)
        y0 = max(0, int(np.floor(lo[1])) - m)
        x1 = min(w, int(np.ceil(hi[0])) + 1 + m)
        y1 = min(h, int(np.ceil(hi[1])) + 1 + m)
        if x1 <= x0 or y1 <= y0:
            return None
        return x0, y0, x1, y1

    def region_bound(self, canvas_points: np.ndarray) -> tuple[int, int, int, int] | None:
        """A box holding :meth:`region` ``(canvas_points, canvas_points)`` (the face as
        tracked, unmanipulated), found without the ring and the uncrossing (a fifth of
        :meth:`region`'s cost): for a caller that must convert the canvas before it knows
        the manipulated shape (the export's yuv passthrough projects the frame first, then
        manipulates).

        With the output shape the canvas's, the ring lies ``RING_FRACTION * face_size``
        out along unit rays from the uncrossed outline, whose points, like the whole
        uncrossed shape, stay inside the shape's bounding box (uncrossing moves a pair to
        its midpoint), so its face size is at most the shape's: the box is the shape's
        bounding box grown by that reach and :meth:`region`'s margin (and 1 px for the
        rays' rounding), clipped. It is larger than :meth:`region` by the rays' slant at
        the box's sides (a few px). Video mode; model mode: the whole frame. None when the
        box misses the frame.

        Parameters
        ----------
        canvas_points : (n_points, 2) float64, the tracked shape in the canvas
        """
        import math

        w, h = self.size
        if self.options.mode != "video":
            return 0, 0, w, h
        from studio.core.render_video import RING_FRACTION, TAP_MARGIN

        src = np.asarray(canvas_points, dtype=np.float64)
        lo, hi = src.min(axis=0), src.max(axis=0)
        fs = 0.5 * float((hi[0] - lo[0]) + (hi[1] - lo[1]))  # studio.core.template.face_size
        reach = RING_FRACTION * fs
        m = TAP_MARGIN + 2
        x0 = max(0, math.floor(lo[0] - reach) - m)
        y0 = max(0, math.floor(lo[1] - reach) - m)
        x1 = min(w, math.ceil(hi[0] + reach) + 1 + m)
        y1 = min(h, math.ceil(hi[1] + reach) + 1 + m)
        if x1 <= x0 or y1 <= y0:
            return None
        return x0, y0, x1, y1

    def close(self) -> None:
        """Free the renderer (GL objects and context)."""
        if self._impl is not None:
            self._impl.close()
            self._impl = None

    def __enter__(self) -> Compositor:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
