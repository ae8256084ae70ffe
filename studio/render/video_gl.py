"""The video pass on the GPU (moderngl): :mod:`studio.core.render_video` is its oracle.

Per frame: the extended mesh (face, mouth strips, ring; three vertices per triangle,
~20 KB) is uploaded; of the frame only the face's box is touched: the region holding the
output box and the canvas pixels the samples reach is converted to RGBA with the detail
layer as alpha (:func:`studio.core.render_video.sharp_rgba`, OpenCV, ~1.6 ms for a 1080p
face) and written, at its place, into the sampled texture and into the colour target
(pixels the mesh does not cover keep it); the appearance change goes into a small float
texture of the base frame's size and, when an eye is stretched, the fill (the labelled
frames' eye patches over their union box, finer than the base frame, or for models
without patches the model's own texture: :class:`studio.core.fill_patches.FillTexture`,
placed by the ``u_fill_origin`` / ``u_fill_scale`` uniforms) into another; the
triangles are drawn in runs, each with the program holding only the terms its weights use
(the appearance change's term left out when the change is zero everywhere, as with a shape
gain alone; the fill's only on the eyes' triangles), and the output box is read back
(:meth:`VideoGL.draw_box`; :meth:`draw` pastes it into a copy of the canvas).

What a frame costs (bench/profile_video_gl.py, bench/llvmpipe_pixel_cost.py): llvmpipe's
pixels. Its plain program (the ring, the face without an appearance change) costs what one
LINEAR RGBA8 fetch costs: 12-15 ns of CPU per pixel at the face's triangle sizes when
drawn again and again, 20-25 in the export's frames (4 in a rectangle of two triangles,
which llvmpipe rasterises whole; the sharp term's arithmetic is free); the appearance
change's float fetch makes a face pixel 1.5-2.2 times as dear. A 1080p face of ~250k pixels
(~45% of them the ring) is ~5 ms of draws with a shape gain, ~7 ms with an appearance gain
too, besides ~1.5 ms for the region's detail layer and ~1.2 ms for the uploads and
the readback. Tried and not kept: the change in RGBA32F or RGBA16F (no faster; f16 moves
pixels), the colour target filled by a GPU copy (no cheaper than the upload). Estimated
and not built: a deferred pass (the mesh writing its sample positions, one rectangle of the
box sampling them at the rectangle's rate: writing and reading the map, and the box's
corners, cost about what it saves).

The triangles are drawn in reverse order with no depth buffer (painter's order: the
lowest-numbered triangle is drawn last and wins where triangles overlap, as in the
oracle): the same pixels as the depth test on the triangle index it replaced, without the
depth clear and test, which cost llvmpipe about 3 ms of CPU per 1080p face
(bench/profile_frame_renderer.py).

Shaders: ``resources/shaders/video.vert.glsl`` and ``video.frag.glsl`` (with
``sharp.glsl``). Each sample is one fetch filtered by the texture unit, which quantises
the bilinear fractions (and, on llvmpipe, the filtered RGBA8 values) to 8 bits, and the
target is 8-bit: the result differs from the CPU oracle by a level or two (and where a
pixel centre lies within a rounding error of a triangle edge the two may pick different
triangles of the continuous warp).

moderngl is imported lazily.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import cv2
import numpy as np

from studio.core.fill_patches import FillTexture
from studio.core.render_video import (
    SHARPEN_GAIN,
    FillSource,
    RingMesh,
    VideoMesh,
    change_for,
    sharp_rgba,
)
from studio.render import gl as _gl
from studio.render.gl import _make_current, _set, load_shader

if TYPE_CHECKING:  # pragma: no cover
    from studio.core.model import AAM
    from studio.core.texture import Texturer


class VideoGL:
    """Video mode with moderngl, for :class:`studio.render.compositor.Compositor`.

    Parameters
    ----------
    model : AAM
    size : (width, height)
    options : ComposeOptions
    texturer : Texturer
        The output model's.
    ctx : moderngl.Context, optional
        Default: a standalone EGL context (released by :meth:`close`); raises
        :class:`studio.render.gl.GLUnavailable` when none can be made.
    """

    name = "gl"

    def __init__(self, model: AAM, size: tuple[int, int], options, texturer: Texturer, ctx=None):
        import moderngl

        self._mgl = moderngl
        self.size = (int(size[0]), int(size[1]))
        self.fill = bool(options.fill)
        self.mesh = RingMesh(model, fill=self.fill)
        self.change = change_for(model, texturer)
        self.fill_source = FillSource(model, self.mesh, self.change)
        self._own_ctx = ctx is None
        self.ctx = _gl.create_context() if ctx is None else ctx  # looked up at call time
        _make_current(self.ctx)
        c = self.ctx
        self._vert = load_shader("video.vert.glsl")
        self._frag = load_shader("video.frag.glsl")
        n_vert = 3 * len(self.mesh.triangles)
        self.n_triangles = len(self.mesh.triangles)
        self.vbo = c.buffer(reserve=n_vert * 9 * 4)
        # programs by the terms they compute (appearance change, fill, cavity; see
        # video.frag.glsl): the ones the mesh's kinds use compiled below, any other when
        # first drawn with
        self.progs: dict[tuple[bool, bool, bool], object] = {}
        self.vaos: dict[tuple[bool, bool, bool], object] = {}
        # the triangles in drawing order (reversed) cut into runs of one kind (face,
        # mouth strip, gap, ring): each run is drawn with the program holding only the
        # terms its weights use, so the ring and the teeth (about half the pixels) skip
        # the appearance change's float fetch, which llvmpipe computes for every pixel
        # of a draw whatever the branch; the face's fill regions (the eyes' triangles) are
        # runs of their own, so a stretched eye does not put the fill's float fetch on
        # every face pixel (with no eye stretched they are drawn with the face, as one)
        kind = np.asarray(self.mesh.kind).astype(np.int64)
        for r, region in enumerate(self.mesh.regions):
            kind[np.asarray(region, np.int64)] = 4 + r  # regions index the face's triangles
        kind = kind[::-1]
        cuts = np.flatnonzero(np.diff(kind)) + 1
        self.runs = list(
            zip(np.concatenate([[0], cuts]).tolist(), np.concatenate([cuts, [len(kind)]]).tolist())
        )
        # the programs the mesh's kinds draw with, compiled now, as the two programs
        # before them were (llvmpipe still JIT-compiles each at its first draw: live mode
        # draws a warm-up frame): the face with and without the appearance change (none
        # when it is zero: a shape gain alone) and the fill, the gap with the cavity, the
        # strips and the ring plain; the first frame draws each (:meth:`draw_box`)
        for key in ((True, False, False), (True, True, False), (False, True, False)):
            if key[1] and not self.fill:
                continue
            self._program(key)
        self._program((False, False, True))
        self._program((False, False, False))
        self._cold = set(self.progs)  # compiled, not drawn yet
        # the last draw_box's draws: (program key, first triangle, end), in drawing order
        self.last_draws: list[tuple[tuple[bool, bool, bool], int, int]] = []
        w, h = self.size
        linear = (moderngl.LINEAR, moderngl.LINEAR)
        # RGBA8: llvmpipe uploads and reads RGBA8 ~10x faster than RGB8 (a 860x760 box:
        # 0.4 / 0.2 ms against 3.6 / 10 ms); OpenCV converts in ~1 ms
        self.canvas_tex = c.texture((w, h), 4)
        self.canvas_tex.filter = linear
        self.canvas_tex.repeat_x = self.canvas_tex.repeat_y = False
        self.target_tex = c.texture((w, h), 4)
        self.fbo = c.framebuffer([self.target_tex])  # no depth: painter's order
        hb, wb = self.change.shape[:2]
        self.delta_tex = c.texture((wb, hb), 3, dtype="f4")
        # the fill texture: the labelled frames' patches (their union box, finer than the
        # base frame) or the model's appearance (the base frame); FillSource says which
        hf, wf = self.fill_source.texture_shape
        self.fill_tex = c.texture((wf, hf), 3, dtype="f4")
        for t in (self.delta_tex, self.fill_tex):
            t.filter = linear
            t.repeat_x = t.repeat_y = False
        self.fill_tex.write(np.zeros((hf, wf, 3), np.float32).tobytes())

    def _program(self, key: tuple[bool, bool, bool]):
        """The program and vertex array computing the terms ``key`` = (appearance change,
        fill, cavity) says."""
        if key not in self.progs:
            delta, fill, cavity = (int(k) for k in key)
            src = (
                f"#version 330\n#define DELTA {delta}\n#define FILL {fill}\n"
                f"#define CAVITY {cavity}\n" + self._frag
            )
            prog = self.ctx.program(vertex_shader=self._vert, fragment_shader=src)
            self.progs[key] = prog
            self.vaos[key] = self.ctx.vertex_array(
                prog,
                [(self.vbo, "2f 2f 2f 3f", "in_pos", "in_src", "in_base", "in_weight")],
                skip_errors=True,
            )
            _set(prog, "u_canvas", 0)
            _set(prog, "u_delta", 1)
            _set(prog, "u_fill", 2)
            _set(prog, "u_sharpen", float(SHARPEN_GAIN))
        return self.progs[key], self.vaos[key]

    @property
    def gl_renderer(self) -> str:
        return str(self.ctx.info.get("GL_RENDERER", "unknown"))

    def info(self) -> str:
        return self.gl_renderer

    def __call__(self, canvas, src, dst, lam, lam_c) -> np.ndarray:
        return self.draw(canvas, *self.prepare(canvas, src, dst, lam, lam_c))

    def box(self, canvas, src, dst, lam, lam_c):
        """``(box, pixels)`` of :meth:`draw_box` for these shapes and parameters."""
        return self.draw_box(canvas, *self.prepare(canvas, src, dst, lam, lam_c))

    def prepare(self, canvas, src, dst, lam, lam_c):
        """The frame's mesh, appearance change and fill (None when no fill weight is on)."""
        mesh = self.mesh.frame(src, dst, canvas)
        delta, fill = self.fill_source(canvas, src, dst, mesh, lam, lam_c, self.fill)
        return mesh, delta, fill

    def draw(
        self,
        canvas: np.ndarray,
        mesh: VideoMesh,
        delta: np.ndarray,
        fill: FillTexture | np.ndarray | None = None,
    ) -> np.ndarray:
        """:func:`studio.core.render_video.render_video` on the GPU (same arguments)."""
        out = canvas.copy()
        box, pixels = self.draw_box(canvas, mesh, delta, fill)
        if box is not None:
            x0, y0, x1, y1 = box
            out[y0:y1, x0:x1] = pixels
        return out

    def draw_box(
        self,
        canvas: np.ndarray,
        mesh: VideoMesh,
        delta: np.ndarray,
        fill: FillTexture | np.ndarray | None = None,
    ) -> tuple[tuple[int, int, int, int] | None, np.ndarray | None]:
        """:func:`studio.core.render_video.render_video_box` on the GPU: ``(box,
        pixels)``, the output inside ``mesh.box`` (outside it the output is the canvas),
        or ``(None, None)`` when the mesh misses the frame."""
        mgl = self._mgl
        _make_current(self.ctx)
        h, w = canvas.shape[:2]
        if (w, h) != self.size:
            raise ValueError(f"canvas must be {self.size[1]}x{self.size[0]}, got {w}x{h}")
        box = mesh.box((w, h))
        if box is None:
            return None, None
        x0, y0, x1, y1 = box
        bw, bh = x1 - x0, y1 - y0
        sx0, sy0, sx1, sy1 = mesh.source_box((w, h))
        # one region holding both boxes goes, at its place in the frame, into the sampled
        # texture and into the colour target (the pixels the mesh does not cover keep it)
        ux0, uy0 = min(x0, sx0), min(y0, sy0)
        ux1, uy1 = max(x1, sx1), max(y1, sy1)
        # RGB and the detail layer (the region holds the source box with its margin, so the
        # layer is the one the CPU oracle computes on the source box, where it is sampled)
        region = sharp_rgba(canvas[uy0:uy1, ux0:ux1])  # contiguous: written without a copy
        view = (ux0, uy0, ux1 - ux0, uy1 - uy0)
        self.canvas_tex.write(region, viewport=view)
        self.target_tex.write(region, viewport=view)
        # reversed: the lowest-numbered triangle is drawn last (painter's order)
        v = np.empty((len(mesh.dst), 3, 9), np.float32)
        v[..., 0:2] = mesh.dst
        v[..., 2:4] = mesh.src
        v[..., 4:6] = mesh.base
        v[..., 6:9] = mesh.weight
        self.vbo.write(np.ascontiguousarray(v[::-1]))
        # per run, the terms its weights use (a zero weight adds nothing: the same pixels),
        # and no appearance change where it is zero everywhere (a shape gain alone: adding
        # 0 is the same pixels, and the face, ~55% of the pixels, skips its float fetch);
        # consecutive runs with one program are one draw
        change = bool(np.any(delta))
        used = (mesh.weight[::-1] > 0).any(axis=1)  # (n_tri, 3): the terms each uses
        n = len(used)  # the model's mesh; fewer triangles only in tests
        runs = [(a, min(b, n)) for a, b in self.runs if a < n]
        draws = []
        for (a, b), on in zip(runs, np.logical_or.reduceat(used, [a for a, _ in runs]).tolist()):
            key = (on[0] and change, on[1] and fill is not None, on[2])
            if draws and draws[-1][0] == key:
                draws[-1] = (key, draws[-1][1], b)
            else:
                draws.append((key, a, b))
        self.last_draws = draws
        if any(key[0] for key, _, _ in draws):
            self.delta_tex.write(np.ascontiguousarray(delta, np.float32))
        if fill is not None and any(key[1] for key, _, _ in draws):
            if not isinstance(fill, FillTexture):
                fill = FillTexture(np.asarray(fill, np.float32), np.zeros(2), 1.0)
            img = np.ascontiguousarray(fill.image, np.float32)
            if (img.shape[1], img.shape[0]) != self.fill_tex.size:
                self.fill_tex.release()
                self.fill_tex = self.ctx.texture((img.shape[1], img.shape[0]), 3, dtype="f4")
                self.fill_tex.filter = (mgl.LINEAR, mgl.LINEAR)
                self.fill_tex.repeat_x = self.fill_tex.repeat_y = False
            self.fill_tex.write(img.tobytes())
        self.canvas_tex.use(location=0)
        self.delta_tex.use(location=1)
        self.fill_tex.use(location=2)
        self.ctx.disable(mgl.BLEND)
        self.ctx.disable(mgl.CULL_FACE)
        self.ctx.disable(mgl.DEPTH_TEST)  # the colour target holds the canvas
        fbo = self.fbo
        fbo.use()
        fbo.viewport = (0, 0, w, h)
        # the compiled programs this frame does not use, each drawn once on the first
        # triangle (which the first draw below covers again: the same pixels): llvmpipe
        # JIT-compiles a program at its first draw, so all meet it at the first frame (a
        # warm-up), not the first frame whose gains need them (an appearance gain after a
        # shape gain alone, a stretched eye)
        if self._cold and draws and draws[0][1] == 0:
            for key in sorted(self._cold - {key for key, _, _ in draws}):
                prog, vao = self._program(key)
                _set(prog, "u_frame_size", (float(w), float(h)))
                vao.render(mgl.TRIANGLES, vertices=3, first=0)
            self._cold = set()
        for key, a, b in draws:
            prog, vao = self._program(key)
            if key[1]:
                _set(prog, "u_fill_origin", tuple(float(v) for v in fill.origin))
                _set(prog, "u_fill_scale", float(fill.scale))
            _set(prog, "u_cavity", tuple(float(c) for c in mesh.cavity))
            _set(prog, "u_frame_size", (float(w), float(h)))
            vao.render(mgl.TRIANGLES, vertices=3 * (b - a), first=3 * a)
        data = fbo.read(viewport=(x0, y0, bw, bh), components=4, alignment=1)
        rgba = np.frombuffer(data, np.uint8).reshape(bh, bw, 4)
        return box, cv2.cvtColor(rgba, cv2.COLOR_RGBA2RGB)

    def close(self) -> None:
        if self.ctx is None:
            return
        _make_current(self.ctx)
        for o in (
            *self.vaos.values(),
            self.vbo,
            *self.progs.values(),
            self.fbo,
            self.target_tex,
            self.canvas_tex,
            self.delta_tex,
            self.fill_tex,
        ):
            o.release()
        if self._own_ctx:
            self.ctx.release()
        self.ctx = None
