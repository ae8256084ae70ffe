"""OpenGL (moderngl) face renderer: the fast path of :mod:`studio.core.render_cpu`.

Two layers:

:class:`FaceDrawer`
    The drawing code. Takes any moderngl context and draws into a framebuffer it is
    given, so the same code serves the offscreen renderer below and, later, a Qt
    ``QOpenGLWidget`` (``moderngl.create_context()`` inside ``initializeGL``, then
    ``ctx.detect_framebuffer()`` as the target in ``paintGL``, with ``flip_y=True``).
:class:`GLRenderer`
    Offscreen rendering with readback, in a standalone EGL context unless one is given:
    ``set_mesh`` once per model, ``set_texture`` once per appearance change, then per
    frame ``render`` (face colour and coverage) or ``render_composited`` (the face
    feathered, optionally colour-matched, into the frame).

Per frame, ``render_composited`` uploads the part of the frame under the face's bounding
box into the colour target, uploads the vertex positions and boundary segments (a few KB),
draws the mesh once (the feathering is computed per fragment from the boundary segments,
the blending is fixed-function) and reads the bounding box back; the rest of the output is
a copy of the input frame. The face is drawn in the coordinates of its own box (the points
translated by whole pixels, in a viewport whose size depends on the box's size only), so the
same face gives the same bytes wherever it lies and whatever the frame's size: live's
model-only face, drawn in a box round it, is the export's. Colour matching adds a second
upload of that region (into a texture the statistics pass samples), one mesh draw into the
depth buffer alone that sums the band statistics with integer atomics (OpenGL 4.3), and a
read of that 16 KB buffer; the gain and offset are computed on the CPU
(:func:`render_cpu.colour_transfer`, the oracle's own formula) and the composite draw
reuses the resolved depths (depth test EQUAL). (Computing the gain on the GPU, to spare
the CPU the wait, was tried: no faster on llvmpipe.)

A context belongs to the thread that created it: make and use a renderer in one thread.

The conventions (pixel centres at integers, top-left rule, lowest-numbered triangle wins,
bilinear sampling with clamp-to-edge, feather = smoothstep of the distance to the mesh
boundary) are those of :mod:`studio.core.render_cpu`; ``tests/render/test_gl.py`` checks
the agreement. Textures are uploaded as 32-bit float and filtered in the shader with float
weights (GPU texture units use 8-bit weights), so ``render`` agrees with the CPU to float
precision on any GPU; the composited output goes through an 8-bit target and 8-bit
blending, so it differs from the CPU result by at most about one level (two, rarely).

moderngl is imported lazily (inside functions), never at module level.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from studio.core.render_cpu import (
    COLOUR_MATCH_MODES,
    ColourMatch,
    boundary_edges,
    colour_transfer,
    default_band_px,
    distance_to_segments,
    plain_image,
    prepare_texture,
)
from studio.errors import StudioError

if TYPE_CHECKING:  # pragma: no cover
    import moderngl

SHADER_DIR = Path(__file__).resolve().parents[2] / "resources" / "shaders"
MAX_BOUNDARY_EDGES = 512  # must match boundary.glsl
STATS_BUCKETS = 256  # see face_stats.frag.glsl for the layout
STATS_WORDS = 16
FACE_LEVELS = 65535  # face values are quantised to 1/FACE_LEVELS in the statistics pass
MAX_STATS_BUCKET_PIXELS = 65537  # no bucket word overflows below this many pixels


class GLUnavailable(StudioError):
    """No usable OpenGL context (no EGL, no GPU driver, or too old a GL version); callers
    can fall back to :mod:`studio.core.render_cpu`."""


def load_shader(name: str) -> str:
    """Source of ``resources/shaders/<name>``, with ``#include "file"`` lines expanded."""
    text = (SHADER_DIR / name).read_text(encoding="utf-8")
    out = []
    for line in text.splitlines():
        s = line.strip()
        if s.startswith("#include"):
            out.append(load_shader(s.split('"')[1]))
        else:
            out.append(line)
    return "\n".join(out) + "\n"


_made_context = False  # create_context has run in this process (see set_llvmpipe_threads)


def create_context() -> moderngl.Context:
    """A standalone (headless) EGL context; raises :class:`GLUnavailable` when impossible."""
    global _made_context
    try:
        import moderngl
    except ImportError as e:  # pragma: no cover
        raise GLUnavailable(f"moderngl is not installed: {e}") from None
    _made_context = True
    try:
        ctx = moderngl.create_standalone_context(backend="egl")
    except Exception as e:
        raise GLUnavailable(f"cannot create an EGL OpenGL context: {e}") from None
    if ctx.version_code < 330:
        ctx.release()
        raise GLUnavailable(f"OpenGL 3.3 is needed, the driver offers {ctx.version_code}")
    return ctx


def set_llvmpipe_threads(n: int) -> bool:
    """Have llvmpipe (Mesa's CPU renderer) rasterise with ``n`` worker threads, ``0`` for
    none (the thread that draws rasterises), in every GL context of this process.

    Mesa reads ``LP_NUM_THREADS`` once per process, when the first context is made (later
    contexts share its screen, even after every context is released), so this sets the
    variable only if :func:`create_context` has not run yet and the environment does not
    set it already; it returns whether the count is now ``n`` for the contexts to come.
    Measured on the 2-core host under load 8-11 (bench/bench_export.py, two runs of two
    rounds each way): ``0`` took 3-4% less CPU per exported frame (1080p 77.4 against
    80.9 ms, 720p 40.1 against 41.4, medians), but the render stage then rasterises alone
    and its wall time grows; so it is not the default anywhere. Live mode and the window
    should keep llvmpipe's threads (the draw's latency). No effect on other drivers.
    """
    import os

    n = int(n)
    if n < 0:
        raise ValueError(f"thread count must be >= 0, got {n}")
    current = os.environ.get("LP_NUM_THREADS")
    if current is not None:
        return current.strip() == str(n)  # the user's (or an earlier call's) choice stands
    if _made_context:
        return False
    os.environ["LP_NUM_THREADS"] = str(n)
    return True


def _clip_box(points: np.ndarray, size: tuple[int, int]) -> tuple[int, int, int, int] | None:
    """(x, y, w, h) of the pixels that can be covered by a mesh with these vertices,
    clipped to a (width, height) frame; None when the mesh misses the frame."""
    w, h = size
    lo = np.floor(points.min(0)).astype(np.int64) - 1
    hi = np.ceil(points.max(0)).astype(np.int64) + 2
    x0, y0 = max(0, int(lo[0])), max(0, int(lo[1]))
    x1, y1 = min(w, int(hi[0])), min(h, int(hi[1]))
    if x1 <= x0 or y1 <= y0:
        return None
    return x0, y0, x1 - x0, y1 - y0


def _face_box(points: np.ndarray) -> tuple[int, int, int, int]:
    """(x, y, w, h) of the pixels that can be covered by a mesh with these vertices,
    unclipped (:func:`_clip_box` before the clipping)."""
    lo = np.floor(points.min(0)).astype(np.int64) - 1
    hi = np.ceil(points.max(0)).astype(np.int64) + 2
    return int(lo[0]), int(lo[1]), int(hi[0] - lo[0]), int(hi[1] - lo[1])


def _pow2(n: int) -> int:
    """The smallest power of two >= n (and >= 16)."""
    return max(16, 1 << (int(n) - 1).bit_length())


def _set(prog: Any, name: str, value: Any) -> None:
    """Set a uniform if the compiler kept it (unused uniforms are optimised away)."""
    if name in prog:
        prog[name].value = value


class FaceDrawer:
    """Draws the textured face mesh with a given moderngl context into a given framebuffer.

    Everything that does not change per frame (programs, texture, texture coordinates,
    boundary topology) is created once; a frame costs :meth:`set_points` (two small buffer
    writes) and one draw per pass.

    Parameters
    ----------
    ctx : moderngl.Context
        Standalone or from a Qt GL widget. OpenGL 3.3 is enough except for
        :meth:`band_statistics` (colour matching), which needs 4.3.

    Notes
    -----
    In a ``QOpenGLWidget`` (format with a depth buffer)::

        def initializeGL(self):
            self.ctx = moderngl.create_context()
            self.drawer = FaceDrawer(self.ctx)        # then set_mesh, set_texture
            self.frame_tex = self.ctx.texture((w, h), 3)

        def paintGL(self):
            fbo = self.ctx.detect_framebuffer()
            fbo.viewport = letterbox                   # the frame's place in the widget
            fbo.clear(depth=1.0)
            self.frame_tex.write(frame)                # (h, w, 3) uint8
            self.drawer.set_points(dst_points)
            self.drawer.draw_frame(fbo, self.frame_tex, flip_y=True)
            gain, offset = (1, 1, 1), (0, 0, 0)
            stats = self.drawer.band_statistics(self.frame_tex, (w, h), band_px)  # optional
            if stats is not None:
                gain, offset = colour_transfer("meanstd", *stats)
            self.drawer.draw_face(fbo, (w, h), "composite", feather_px, gain, offset,
                                  flip_y=True)            # depth "less" on the widget's buffer
    """

    def __init__(self, ctx: moderngl.Context):
        import moderngl

        self.ctx = ctx
        vert = load_shader("face.vert.glsl")
        self._plain = ctx.program(
            vertex_shader=vert, fragment_shader=load_shader("face_plain.frag.glsl")
        )
        self._comp = ctx.program(
            vertex_shader=vert, fragment_shader=load_shader("face_composite.frag.glsl")
        )
        self._stats_prog = None
        if ctx.version_code >= 430:
            self._stats_prog = ctx.program(
                vertex_shader=vert, fragment_shader=load_shader("face_stats.frag.glsl")
            )
        self._frame_prog = ctx.program(
            vertex_shader=load_shader("frame.vert.glsl"),
            fragment_shader=load_shader("frame.frag.glsl"),
        )
        self._frame_vao = ctx.vertex_array(self._frame_prog, [])
        self._edges_ubo = ctx.buffer(reserve=MAX_BOUNDARY_EDGES * 16)
        self._stats_buf = ctx.buffer(reserve=STATS_BUCKETS * STATS_WORDS * 4)
        self._texture: moderngl.Texture | None = None
        self._tri: np.ndarray | None = None
        self._edges: np.ndarray | None = None
        self._pos_buf: moderngl.Buffer | None = None
        self._tex_buf: moderngl.Buffer | None = None
        self._vaos: dict[str, moderngl.VertexArray] = {}
        self._depth_fbo: moderngl.Framebuffer | None = None
        self._n_points = 0
        self._moderngl = moderngl

    # ------------------------------------------------------------------ per model
    def set_mesh(self, tex_points: np.ndarray, triangles: np.ndarray) -> None:
        """Set the mesh: base-frame vertex positions (n_points, 2) and triangles (n, 3)."""
        tex = np.asarray(tex_points, dtype=np.float64)
        tri = np.asarray(triangles, dtype=np.int32)
        if tex.ndim != 2 or tex.shape[1] != 2:
            raise ValueError(f"tex_points must be (n_points, 2), got {tex.shape}")
        if tri.ndim != 2 or tri.shape[1] != 3 or len(tri) == 0:
            raise ValueError(f"triangles must be (n_triangles, 3), got {tri.shape}")
        if tri.min() < 0 or tri.max() >= len(tex):
            raise ValueError(f"triangles index points outside 0..{len(tex) - 1}")
        edges = boundary_edges(tri)
        if len(edges) > MAX_BOUNDARY_EDGES:
            raise ValueError(
                f"the mesh has {len(edges)} boundary edges; the GL renderer supports "
                f"{MAX_BOUNDARY_EDGES}"
            )
        self._tri = tri
        self._edges = edges
        self._n_points = len(tex)
        n_vert = 3 * len(tri)
        for vao in self._vaos.values():
            vao.release()
        for buf in (self._pos_buf, self._tex_buf):
            if buf is not None:
                buf.release()
        self._tex_buf = self.ctx.buffer(tex[tri.reshape(-1)].astype("f4").tobytes())
        self._pos_buf = self.ctx.buffer(reserve=n_vert * 36)
        self._vaos = {}
        progs = {"plain": self._plain, "composite": self._comp}
        if self._stats_prog is not None:
            progs["stats"] = self._stats_prog
        for key, prog in progs.items():
            self._vaos[key] = self.ctx.vertex_array(
                prog,
                [
                    (self._pos_buf, "3f 3f 3f", "in_a", "in_b", "in_c"),
                    (self._tex_buf, "2f", "in_tex"),
                ],
                skip_errors=True,  # a driver may drop an attribute a pass does not need
            )
            _set(prog, "u_n_triangles", float(len(tri)))
            if "Boundary" in prog:
                prog["Boundary"].binding = 0

    # ------------------------------------------------------------------ per appearance
    def set_texture(self, texture: np.ndarray, tex_mask: np.ndarray | None = None) -> None:
        """Upload the base-frame texture (see :func:`studio.core.render_cpu.prepare_texture`).

        texture : (Hb, Wb, 3) float32 in [0, 1] or uint8; tex_mask : (Hb, Wb), optional.
        """
        tex = prepare_texture(texture, tex_mask)
        hb, wb = tex.shape[:2]
        if self._texture is None or self._texture.size != (wb, hb):
            if self._texture is not None:
                self._texture.release()
            self._texture = self.ctx.texture((wb, hb), 3, dtype="f4")
            nearest = self._moderngl.NEAREST  # the shaders filter (bilinear.glsl)
            self._texture.filter = (nearest, nearest)
            self._texture.repeat_x = False
            self._texture.repeat_y = False
        self._texture.write(tex.tobytes())

    # ------------------------------------------------------------------ per frame
    def set_points(self, dst_points: np.ndarray) -> None:
        """Upload the output-frame vertex positions (n_points, 2) float64.

        Each vertex carries its whole triangle: the three corners' positions and their
        distances to the mesh boundary, which the fragment shaders use to skip the exact
        distance computation away from the boundary.
        """
        if self._tri is None or self._pos_buf is None or self._edges is None:
            raise RuntimeError("set_mesh must be called before set_points")
        dst = np.asarray(dst_points, dtype=np.float64)
        if dst.shape != (self._n_points, 2):
            raise ValueError(f"dst_points must be ({self._n_points}, 2), got {dst.shape}")
        if not np.all(np.isfinite(dst)):
            raise ValueError("dst_points contains NaN or inf")
        seg = np.concatenate([dst[self._edges[:, 0]], dst[self._edges[:, 1]]], axis=1)
        corner = np.empty((len(dst), 3), np.float32)
        corner[:, :2] = dst
        corner[:, 2] = distance_to_segments(dst[:, 0], dst[:, 1], seg)
        per_tri = corner[self._tri].reshape(len(self._tri), 1, 9)
        self._pos_buf.write(np.repeat(per_tri, 3, axis=1).tobytes())
        self._edges_ubo.write(seg.astype("f4").tobytes())

    def _prepare(self, prog: Any, frame_size: tuple[int, int], flip_y: bool) -> None:
        if self._texture is None:
            raise RuntimeError("set_texture must be called before drawing")
        _set(prog, "u_frame_size", (float(frame_size[0]), float(frame_size[1])))
        _set(prog, "u_flip_y", -1.0 if flip_y else 1.0)
        _set(prog, "u_n_edges", 0 if self._edges is None else len(self._edges))
        _set(prog, "u_texture", 0)
        self._texture.use(location=0)
        self._edges_ubo.bind_to_uniform_block(0)

    def draw_face(
        self,
        target: moderngl.Framebuffer,
        frame_size: tuple[int, int],
        mode: str = "composite",
        feather_px: float = 0.0,
        gain: Sequence[float] = (1.0, 1.0, 1.0),
        offset: Sequence[float] = (0.0, 0.0, 0.0),
        flip_y: bool = False,
        depth: str = "less",
    ) -> None:
        """Draw the face into ``target`` (with the viewport the caller set on it).

        Parameters
        ----------
        target : moderngl.Framebuffer
        frame_size : (W, H)
            Size of the output frame the points are in; the viewport maps it.
        mode : "plain" or "composite"
            "plain" writes the texture colour with alpha 1, no blending. "composite"
            blends ``face * gain + offset`` with alpha = feather weight over the target.
        flip_y : bool
            True for on-screen framebuffers (image row 0 at the top).
        depth : "less", "equal" or "none"
            "less": the target's depth buffer must be cleared to 1; where triangles overlap
            the lowest-numbered wins, as in the CPU oracle. "equal": the depth buffer
            already holds this mesh's depths from :meth:`band_statistics` on the same
            depth buffer; each pixel is drawn once, by the same triangle. "none": no depth
            test (overlapping triangles of a folded mesh then blend twice).
        """
        mgl = self._moderngl
        if mode not in ("plain", "composite"):
            raise ValueError(f"mode must be 'plain' or 'composite', got {mode!r}")
        if depth not in ("less", "equal", "none"):
            raise ValueError(f"depth must be 'less', 'equal' or 'none', got {depth!r}")
        prog = self._plain if mode == "plain" else self._comp
        self._prepare(prog, frame_size, flip_y)
        if mode == "composite":
            _set(prog, "u_feather_px", float(feather_px))
            _set(prog, "u_gain", tuple(float(g) for g in gain))
            _set(prog, "u_offset", tuple(float(o) for o in offset))
        target.use()
        ctx = self.ctx
        ctx.disable(mgl.CULL_FACE)
        if depth == "none":
            ctx.disable(mgl.DEPTH_TEST)
        else:
            ctx.enable(mgl.DEPTH_TEST)
            ctx.depth_func = "<" if depth == "less" else "=="
            target.depth_mask = depth == "less"
        if mode == "composite":
            ctx.enable(mgl.BLEND)
            ctx.blend_func = (mgl.SRC_ALPHA, mgl.ONE_MINUS_SRC_ALPHA)
            ctx.blend_equation = mgl.FUNC_ADD
        else:
            ctx.disable(mgl.BLEND)
        self._vaos[mode].render(mgl.TRIANGLES)
        target.depth_mask = True
        ctx.disable(mgl.BLEND)
        ctx.disable(mgl.DEPTH_TEST)

    def draw_frame(
        self, target: moderngl.Framebuffer, frame_texture: moderngl.Texture, flip_y: bool = True
    ) -> None:
        """Draw a video frame texture over the whole viewport of ``target`` (on-screen
        views, where the face is then drawn over it with :meth:`draw_face`)."""
        mgl = self._moderngl
        target.use()
        self.ctx.disable(mgl.BLEND)
        self.ctx.disable(mgl.DEPTH_TEST)
        _set(self._frame_prog, "u_flip_y", -1.0 if flip_y else 1.0)
        _set(self._frame_prog, "u_frame", 0)
        frame_texture.use(location=0)
        self._frame_vao.render(mgl.TRIANGLE_STRIP, vertices=4)

    def band_statistics(
        self,
        reference: moderngl.Texture,
        frame_size: tuple[int, int],
        band_px: float,
        depth_target: moderngl.Framebuffer | None = None,
        viewport: tuple[int, int, int, int] | None = None,
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray] | None:
        """Mean and std of the face and of ``reference`` over the face pixels within
        ``band_px`` of the boundary, computed on the GPU at the frame's resolution.

        Parameters
        ----------
        reference : moderngl.Texture
            The original frame, (W, H) RGB8, image row y in texel row y. It must not be
            attached to ``depth_target``.
        frame_size : (W, H)
        depth_target : moderngl.Framebuffer, optional
            A framebuffer of size (W, H) with a depth buffer and no colour attachment to
            draw into (by default one owned by the drawer). Its depth is cleared (within
            ``viewport``) and afterwards holds the mesh's resolved depths, so a
            composite pass on the same depth buffer can use ``depth="equal"``.
        viewport : (x, y, w, h), optional
            The region to clear; it must contain the mesh's pixels. Default: all.

        Returns
        -------
        (mean_face, std_face, mean_ref, std_ref), each (3,) float64 in [0, 1] units, or
        None when no pixel is in the band.
        """
        mgl = self._moderngl
        if self._stats_prog is None:
            raise GLUnavailable(
                f"colour matching on the GPU needs OpenGL 4.3; this context offers "
                f"{self.ctx.version_code}"
            )
        per_bucket = -(-int(frame_size[0]) // 16) * -(-int(frame_size[1]) // 16)
        if per_bucket > MAX_STATS_BUCKET_PIXELS:
            raise ValueError(
                f"frames of {frame_size[0]}x{frame_size[1]} are too large for GPU colour matching"
            )
        prog = self._stats_prog
        self._prepare(prog, frame_size, flip_y=False)
        _set(prog, "u_band_px", float(band_px))
        _set(prog, "u_reference", 1)
        reference.use(location=1)
        target = self._depth_target(frame_size) if depth_target is None else depth_target
        target.use()
        target.viewport = (0, 0, int(frame_size[0]), int(frame_size[1]))
        target.clear(depth=1.0, viewport=viewport)
        self._stats_buf.clear()
        self._stats_buf.bind_to_storage_buffer(0)
        ctx = self.ctx
        ctx.disable(mgl.BLEND)
        ctx.disable(mgl.CULL_FACE)
        ctx.enable(mgl.DEPTH_TEST)
        ctx.depth_func = "<"
        self._vaos["stats"].render(mgl.TRIANGLES)
        ctx.disable(mgl.DEPTH_TEST)
        ctx.memory_barrier(mgl.SHADER_STORAGE_BARRIER_BIT | mgl.BUFFER_UPDATE_BARRIER_BIT)
        raw = np.frombuffer(self._stats_buf.read(), dtype="<u4").reshape(STATS_BUCKETS, STATS_WORDS)
        return _stats_from_sums(raw)

    def _depth_target(self, frame_size: tuple[int, int]) -> moderngl.Framebuffer:
        if self._depth_fbo is None or self._depth_fbo.size != tuple(frame_size):
            if self._depth_fbo is not None:
                self._depth_fbo.depth_attachment.release()
                self._depth_fbo.release()
            rb = self.ctx.depth_renderbuffer(tuple(frame_size))
            self._depth_fbo = self.ctx.framebuffer(depth_attachment=rb)
        return self._depth_fbo

    def release(self) -> None:
        """Free every GL object this drawer made (not the context)."""
        for vao in self._vaos.values():
            vao.release()
        self._vaos = {}
        objs = [
            self._plain,
            self._comp,
            self._stats_prog,
            self._frame_prog,
            self._frame_vao,
            self._edges_ubo,
            self._stats_buf,
            self._texture,
            self._pos_buf,
            self._tex_buf,
        ]
        if self._depth_fbo is not None:
            objs += [self._depth_fbo.depth_attachment, self._depth_fbo]
        for o in objs:
            if o is not None:
                o.release()
        self._texture = self._pos_buf = self._tex_buf = self._depth_fbo = None


def _stats_from_sums(raw: np.ndarray) -> tuple[np.ndarray, ...] | None:
    """Means and stds from the statistics buffer (256, 16) uint32, in exact integer
    arithmetic up to the final division."""
    tot = [int(v) for v in raw.astype(np.uint64).sum(axis=0)]
    n = tot[0]
    if n == 0:
        return None
    face_sum = tot[1:4]
    face_sq = [lo + (hi << 16) for lo, hi in zip(tot[4:7], tot[7:10])]
    ref_sum = tot[10:13]
    ref_sq = tot[13:16]

    def mean_std(s1: list[int], s2: list[int], scale: int) -> tuple[np.ndarray, np.ndarray]:
        m = np.array([a / n for a in s1], dtype=np.float64) / scale
        var = np.array([(n * b - a * a) / (n * n) for a, b in zip(s1, s2)], dtype=np.float64)
        return m, np.sqrt(np.maximum(var, 0.0)) / scale

    mf, sf = mean_std(face_sum, face_sq, FACE_LEVELS)
    mr, sr = mean_std(ref_sum, ref_sq, 255)
    return mf, sf, mr, sr


def _make_current(ctx) -> None:
    """Make ``ctx`` the current context of this thread and leave it current.

    (moderngl's ``with ctx:`` on an EGL standalone context makes *no* context current on
    exit, so code after it that expects a current context fails; entering without exiting
    is what a standalone context's creation does too.)"""
    if ctx is not None and hasattr(ctx, "__enter__"):
        ctx.__enter__()


def _in_own_context(method):
    """Run a GLRenderer method with the renderer's own context current. Several standalone
    contexts may live in one thread (one per GUI panel); creating or releasing one changes
    which is current, and a draw or readback in the wrong context fails or returns stale
    pixels."""
    import functools

    @functools.wraps(method)
    def wrapper(self, *args, **kwargs):
        _make_current(self.ctx)
        return method(self, *args, **kwargs)

    return wrapper


class _FaceTargets:
    """:meth:`GLRenderer.render_composited`'s render targets, ``size`` (w, h): an RGB8
    canvas holding the frame's part under the face (blended into in place) and a depth
    buffer, framebuffers on both and on the depth alone, and a copy of the frame's part for
    colour matching (made when first needed)."""

    def __init__(self, ctx: moderngl.Context, size: tuple[int, int]):
        self.ctx = ctx
        self.size = (int(size[0]), int(size[1]))
        self.depth = ctx.depth_renderbuffer(self.size)
        self.canvas = ctx.texture(self.size, 3)
        self.fbo = ctx.framebuffer([self.canvas], self.depth)
        self.depth_fbo = ctx.framebuffer(depth_attachment=self.depth)
        self.reference: moderngl.Texture | None = None

    def reference_texture(self) -> moderngl.Texture:
        if self.reference is None:
            self.reference = self.ctx.texture(self.size, 3)
        return self.reference

    def release(self) -> None:
        for o in (self.fbo, self.depth_fbo, self.canvas, self.depth, self.reference):
            if o is not None:
                o.release()
        self.reference = None


class GLRenderer:
    """Offscreen face renderer with readback, for export and tests.

    Every public method makes the renderer's own context current for its duration.

    Parameters
    ----------
    width, height : int
        Size of the output frames.
    ctx : moderngl.Context, optional
        An existing context; by default a standalone EGL context is created (and released
        by :meth:`release`). Raises :class:`GLUnavailable` when that fails.
    background : (r, g, b) uint8
        The plain colour used when no frame is given.

    Examples
    --------
    >>> r = GLRenderer(640, 480)                                  # doctest: +SKIP
    >>> r.set_mesh(tex_points, triangles); r.set_texture(texture, tex_mask)
    >>> out = r.render_composited(dst_points, frame, feather_px=6, colour_match="mean")
    """

    def __init__(
        self,
        width: int,
        height: int,
        ctx: moderngl.Context | None = None,
        background: Sequence[int] = (0, 0, 0),
    ):
        if width <= 0 or height <= 0:
            raise ValueError(f"frame size must be positive, got {width}x{height}")
        self.width = int(width)
        self.height = int(height)
        self._own_ctx = ctx is None
        self.ctx = create_context() if ctx is None else ctx
        self.background = tuple(int(c) for c in background)
        _make_current(self.ctx)
        self.drawer = FaceDrawer(self.ctx)
        size = (self.width, self.height)
        # frame-sized targets for ``render`` and ``band_statistics``
        self._depth = self.ctx.depth_renderbuffer(size)
        self._depth_fbo = self.ctx.framebuffer(depth_attachment=self._depth)  # depth only
        self._reference: moderngl.Texture | None = None  # the frame, for band_statistics
        self._plain_fbos: dict[str, moderngl.Framebuffer] = {}
        self._face: _FaceTargets | None = None  # render_composited's, the face's box's size
        self._plain: tuple[tuple[int, ...], np.ndarray] | None = None  # see _plain_frame

    def _face_targets(self, width: int, height: int) -> _FaceTargets:
        """``render_composited``'s targets, at least (width, height) pixels (rounded up to
        64, they only grow): the face is drawn at their origin, so they need only the
        face's box, not the frame (llvmpipe's cost grows with the target's size)."""
        t = self._face
        if t is None or width > t.size[0] or height > t.size[1]:
            w0, h0 = (0, 0) if t is None else t.size
            size = (-(-max(w0, width) // 64) * 64, -(-max(h0, height) // 64) * 64)
            if t is not None:
                t.release()
            t = self._face = _FaceTargets(self.ctx, size)
        return t

    @property
    def gl_renderer(self) -> str:
        """The driver's GL_RENDERER string, e.g. ``"llvmpipe (LLVM 15.0.6, 256 bits)"``."""
        return str(self.ctx.info.get("GL_RENDERER", "unknown"))

    @_in_own_context
    def set_mesh(self, tex_points: np.ndarray, triangles: np.ndarray) -> None:
        """Set the mesh (once per model): tex_points (n_points, 2), triangles (n, 3) int32."""
        self.drawer.set_mesh(tex_points, triangles)

    @_in_own_context
    def set_texture(self, texture: np.ndarray, tex_mask: np.ndarray | None = None) -> None:
        """Upload the base-frame texture (once per appearance change)."""
        self.drawer.set_texture(texture, tex_mask)

    def _check_frame(self, frame: np.ndarray) -> np.ndarray:
        f = np.asarray(frame)
        if f.shape != (self.height, self.width, 3) or f.dtype != np.uint8:
            raise ValueError(
                f"frame must be ({self.height}, {self.width}, 3) uint8, got {f.shape} {f.dtype}"
            )
        return f

    @_in_own_context
    def render(
        self,
        dst_points: np.ndarray,
        frame: np.ndarray | None = None,
        dtype: type = np.float32,
    ) -> tuple[np.ndarray, np.ndarray]:
        """The face warped onto ``dst_points``, like :func:`render_cpu.render_face`.

        Parameters
        ----------
        dst_points : (n_points, 2) float64
        frame : (H, W, 3) uint8, optional
            When given, the face is pasted over it (hard edge) instead of over zeros.
        dtype : np.float32 or np.uint8
            float32 renders into a 32-bit float target (agrees with the CPU oracle to
            float precision); uint8 into an 8-bit one (values rounded to 1/255).

        Returns
        -------
        rgb : (H, W, 3) float32 in [0, 1] or uint8
        coverage : (H, W) float32
        """
        dt = np.dtype(dtype)
        if dt not in (np.dtype(np.float32), np.dtype(np.uint8)):
            raise ValueError(f"dtype must be float32 or uint8, got {dtype}")
        key = "f4" if dt == np.float32 else "f1"
        pts = np.asarray(dst_points, dtype=np.float64)
        self.drawer.set_points(pts)
        h, w = self.height, self.width
        if frame is None:
            rgb = np.zeros((h, w, 3), dt)
        else:
            f = self._check_frame(frame)
            rgb = f.astype(np.float32) * np.float32(1.0 / 255.0) if key == "f4" else f.copy()
        cov = np.zeros((h, w), np.float32)
        box = _clip_box(pts, (w, h))
        if box is None:
            return rgb, cov
        x, y, bw, bh = box
        fbo = self._plain_fbo(key)
        fbo.use()
        fbo.viewport = (0, 0, w, h)
        fbo.clear(0.0, 0.0, 0.0, 0.0, depth=1.0, viewport=box)
        self.drawer.draw_face(fbo, (w, h), mode="plain", depth="less")
        data = fbo.read(viewport=box, components=4, dtype=key, alignment=1)
        rgba = np.frombuffer(data, dt).reshape(bh, bw, 4)
        inside = rgba[..., 3] > (0.5 if key == "f4" else 127)
        cov[y : y + bh, x : x + bw] = inside
        if frame is None:
            rgb[y : y + bh, x : x + bw] = rgba[..., :3]
        else:
            rgb[y : y + bh, x : x + bw][inside] = rgba[..., :3][inside]
        return rgb, cov

    def _plain_fbo(self, key: str) -> moderngl.Framebuffer:
        if key not in self._plain_fbos:
            tex = self.ctx.texture((self.width, self.height), 4, dtype=key)
            self._plain_fbos[key] = self.ctx.framebuffer([tex], self._depth)
        return self._plain_fbos[key]

    @_in_own_context
    def band_statistics(
        self, dst_points: np.ndarray, frame: np.ndarray, band_px: float
    ) -> tuple[np.ndarray, ...] | None:
        """GPU colour-matching statistics (see :meth:`FaceDrawer.band_statistics`):
        ``(mean_face, std_face, mean_frame, std_frame)`` or None when the band is empty."""
        self.drawer.set_points(dst_points)
        if self._reference is None:
            self._reference = self.ctx.texture((self.width, self.height), 3)
        ref = self._reference
        ref.write(np.ascontiguousarray(self._check_frame(frame)).tobytes())
        return self.drawer.band_statistics(ref, (self.width, self.height), band_px, self._depth_fbo)

    def _plain_frame(self, colour: tuple[int, ...]) -> np.ndarray:
        """A frame of the plain colour, kept for the next frame: a copy of it costs a
        memcpy (making one: :func:`studio.core.render_cpu.plain_image`)."""
        if self._plain is None or self._plain[0] != colour:
            frame = plain_image(self.height, self.width, colour)
            frame.flags.writeable = False
            self._plain = (colour, frame)
        return self._plain[1]

    @_in_own_context
    def render_composited(
        self,
        dst_points: np.ndarray,
        frame: np.ndarray | None,
        feather_px: float = 4.0,
        colour_match: ColourMatch = "none",
        band_px: float | None = None,
        background: Sequence[int] | None = None,
    ) -> np.ndarray:
        """The face feathered into ``frame``, like :func:`render_cpu.render_composited`.

        Parameters
        ----------
        dst_points : (n_points, 2) float64
        frame : (H, W, 3) uint8 RGB or None
            None blends onto the plain ``background`` colour (the renderer's default
            background when that is None too).
        feather_px, colour_match, band_px
            As in :func:`studio.core.render_cpu.composite`.
        background : (r, g, b), optional
            Blend onto this colour even when a frame is given (the frame is then only the
            colour-matching reference).

        Returns
        -------
        (H, W, 3) uint8
        """
        if colour_match not in COLOUR_MATCH_MODES:
            raise ValueError(
                f"colour_match must be one of {COLOUR_MATCH_MODES}, got {colour_match!r}"
            )
        if frame is None and colour_match != "none":
            raise ValueError("colour matching needs the original frame")
        h, w = self.height, self.width
        pts = np.asarray(dst_points, dtype=np.float64)
        plain = frame is None or background is not None
        if frame is not None:
            frame = self._check_frame(frame)
        if plain:
            colour = self.background if background is None else tuple(int(c) for c in background)
            out = self._plain_frame(colour).copy()
        else:
            out = frame.copy()
        box = _clip_box(pts, (w, h)) if np.all(np.isfinite(pts)) else None
        if box is None:
            self.drawer.set_points(pts)  # (raises on bad points)
            return out
        x, y, bw, bh = box
        # The face is drawn at the targets' origin, in the coordinates of its own box
        # (``_face_box``: integer-translated points), in a viewport of a power-of-two size
        # that depends on the box's size only: the rasteriser and the shaders then see the
        # same numbers wherever the face is and whatever the frame's size, so a face drawn
        # in a box round it (live, studio.pipeline.live.rendering.BoxedCompositor) is the
        # whole frame's face byte for byte. The scissor keeps the frame's part of the box.
        ox, oy, fw, fh = _face_box(pts)
        t = self._face_targets(fw, fh)
        self.drawer.set_points(pts - np.array([ox, oy], np.float64))
        view = _pow2(max(fw, fh))
        inner = (x - ox, y - oy, bw, bh)  # the frame's part of the face's box, box pixels
        fbo = t.fbo
        fbo.viewport = (0, 0, view, view)
        fbo.scissor = inner
        if plain:
            fbo.use()
            fbo.clear(*(c / 255.0 for c in colour), 1.0, viewport=inner)
        else:
            t.canvas.write(
                np.ascontiguousarray(frame[y : y + bh, x : x + bw]).tobytes(), viewport=inner
            )
        gain, offset = (1.0, 1.0, 1.0), (0.0, 0.0, 0.0)
        depth = "less"
        dfbo = t.depth_fbo
        dfbo.scissor = inner
        try:
            if colour_match != "none":
                # the statistics pass reads a separate copy of the frame (sampling the canvas
                # while it is a render target makes llvmpipe flush it) and leaves the resolved
                # depths in the shared depth buffer, so the composite pass tests "equal"
                ref = t.reference_texture()
                ref.write(
                    np.ascontiguousarray(frame[y : y + bh, x : x + bw]).tobytes(), viewport=inner
                )
                bwidth = default_band_px(feather_px) if band_px is None else float(band_px)
                stats = self.drawer.band_statistics(ref, (view, view), bwidth, dfbo, inner)
                if stats is not None:
                    g, o = colour_transfer(colour_match, *stats)
                    gain, offset = tuple(g), tuple(o)
                depth = "equal"
            elif not plain:  # (the plain canvas clear above cleared the depth too)
                dfbo.viewport = (0, 0, view, view)
                dfbo.clear(depth=1.0, viewport=inner)
            fbo.scissor = inner
            fbo.use()
            self.drawer.draw_face(
                fbo,
                (view, view),
                mode="composite",
                feather_px=feather_px,
                gain=gain,
                offset=offset,
                depth=depth,
            )
            data = fbo.read(viewport=inner, components=3, dtype="f1", alignment=1)
        finally:
            fbo.scissor = None
            dfbo.scissor = None
        out[y : y + bh, x : x + bw] = np.frombuffer(data, np.uint8).reshape(bh, bw, 3)
        return out

    def release(self) -> None:
        """Free the GL objects (and the context, when this renderer created it)."""
        if self.ctx is None:
            return
        _make_current(self.ctx)
        self.drawer.release()
        objs = [self._depth_fbo, self._depth, self._reference]
        for fbo in self._plain_fbos.values():
            objs += [fbo, *fbo.color_attachments]
        for o in objs:
            if o is not None:
                o.release()
        self._plain_fbos = {}
        if self._face is not None:
            self._face.release()
            self._face = None
        if self._own_ctx:
            self.ctx.release()
        self.ctx = None

    def __enter__(self) -> GLRenderer:
        return self

    def __exit__(self, *exc: object) -> None:
        self.release()
