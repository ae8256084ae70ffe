"""Video-pixel face rendering: the frame's own face warped to the manipulated shape.

The CPU reference (test oracle) of the GL video pass in :mod:`studio.render.video_gl`;
:class:`studio.render.compositor.Compositor` runs one or the other. (One module of ~900
lines: the extended mesh, the kernels and the pass are together the definition the one
shader must match; the mouth's strips, mesh data the shader draws like any other, are
:mod:`studio.core.mouth_strips`.)

The algorithm
-------------
For an output pixel ``x`` inside the face,

    out(x) = I(W_c(W_o^-1(x))) + w_d(x) * dA(W_o^-1(x))

where ``I`` is the canvas frame, ``W_c`` and ``W_o`` the piecewise-affine warps from the
base frame to the tracked shape (``canvas_points``) and to the manipulated shape
(``out_points``), and ``dA = A(lambda_out) - A(lambda_canvas)`` the change of appearance
the model predicts, synthesised in the base frame and low-passed there (``CHANGE_SIGMA``:
the model's modes carry its training frames' fine texture, which would blur the frame's
own; only the smooth change, shading and colour, is added; sampled bilinearly). With it,
sharpness (the 1-2 px band) at shape and appearance gain 0.5 went from 0.81 / 0.83 / 0.85
to 0.92 / 0.91 / 0.90 on speaker-d / a / b (bench/bench_realism.py); gain 1 is unchanged
(the change is 0). The frame is sampled sharply (:func:`sample_sharp`:
bilinear, plus the fine detail bilinear sampling loses, from a detail layer, weighted by
the sample's fractional offset): a 1080p face shifted by half a pixel keeps 1.007 of its
fine-detail energy (difference of Gaussians at 1 and 2 px) and is within 54-55 dB of a
bicubic resampling; Catmull-Rom keeps 0.975, bilinear sampling alone 0.86 (issue 8).

No seam. The model's mesh is extended by a *ring*: its outer boundary pushed out along
the rays from the outline's centroid by ``RING_FRACTION`` of the face size (plus the
outline's displacement, so the manipulated outline stays inside the ring), with two
triangles between each outline edge and the ring. Ring vertices sit at the same place in
the canvas and the output, so the displacement falls continuously to zero at the ring and
every pixel outside it is the canvas, untouched. The appearance change fades to zero
inside the face, over a band of ``EDGE_FADE`` of the base face size along the base mesh's
border (:class:`AppearanceChange`: the border texels mix face and background, their
change is noise), so nothing is carried onto the ring and there is no colour step. Where
the mouth is drawn as strips (below), which carry no change, and opens past the frame's, it
fades to zero towards the inner lips too, over ``MOUTH_FADE`` of the face size (the lips'
texels there mix lip and teeth: the change stopping at the strips drew speaker-a's inner
lips as a white outline at appearance gain 2).

Pixels the frame does not have. Where the manipulated mouth opens wider than the frame's,
warping would stretch the frame's teeth. Instead the inner mouth is cut into strips
(:class:`MouthStrips`, for templates with an 8-point ``mouth_inner`` group such as
iBUG-68): the upper teeth hang from the upper lip and the tongue and lower teeth follow the
lower lip, each at the canvas's own scale, split below the upper teeth when they hang right
under the upper lip above a cavity, else at the darkest line across the canvas's mouth
(where the teeth meet, or the shadow under the upper teeth of an open mouth;
:meth:`MouthStrips.split`); the gap that opens between them is the oral cavity, what a
wider mouth shows between the rows: the dark just below the split line reflected (from the
line down until the canvas brightens, the tongue's lit surface, the lower teeth or the
lower lip, :meth:`MouthStrips.interior`, and back), each reflection drawn over at most
``CAVITY_STRETCH[1]`` times its canvas depth, and in the gap's middle beyond the
reflections the cavity colour (the darkest quarter of the canvas's mouth interior), faded
in over at least ``CAVITY_RAMP`` of the face size. The tongue and the lower teeth are drawn
once, with the lower lip. Where a gain raises the upper lip past the canvas's, the upper
teeth stay with the skull (the similarity of the nose and the eyes' corners from the canvas
to the output carries their lower edge) and the lip uncovers more of their crown: one row
of the canvas's teeth, bright and without a catch-light, continued upwards under the lip's
own shadow, at most ``UPPER_CROWN_MAX`` of the upper strip and ``UPPER_REVEAL_ROOM`` of the
gap (carried up with the lip, speaker-b's teeth rose away from the nose and dlib read its
widest mouths as narrower than the source's: 1.227 of the source's opening at gain 1.5,
1.276 held; bench/lip_edges.py). (Reflecting the interior down to the lower teeth drew
speaker-e's tongue twice, mirrored, with the split's dark line repeated between: a fold
across the mouth at gain 1.5; a few canvas rows of dark drawn into a wide gap were vertical
streaks at gain 2; bench/mouth_crop.py, docs/images/mouth-crop.png.) Where the mouth closes
more than the frame's, the strips keep their height and the canvas between them is left
out. Inner lips that cross are drawn touching.

Where an eye opens wider than the frame's, a fill is blended in with the weight

    w_f = smoothstep(FILL_STRETCH[0], FILL_STRETCH[1], s)

of the local stretch ``s``: per vertex of the eye, the area of its incident eye triangles
in the output over their area in the canvas (regularised by ``(0.01 face size)^2`` so a
closed eye gives a finite ratio), interpolated linearly across each eye triangle. The
weight lives on the eye's triangles only (triangle corners carry their own attributes),
so the lids stay video pixels. The fill (:class:`FillSource`) is the labelled frame's own
eye nearest in shape among those open about as wide, kept in the model at about native
resolution, shape-normalised, and colour-matched to the frame over the eye's ring
(:mod:`studio.core.fill_patches`; speaker-e's blinks opened at gain 0.5 kept 0.06 of an open
eye's fine detail with the model's eye, 0.53 with it); in models without patches (model
files of version 1) it is the model's own appearance ``A(lambda_out)``, whose eye is a few
texels high (a blink opened by a gain shows a blurred iris).

Coverage and overlap follow :mod:`studio.core.render_cpu` (pixel centres at integers,
vertices snapped to 1/256 px, top-left rule, lowest-numbered triangle wins: the face's
triangles come before the mouth's strips, then the ring's). Per-pixel attributes are
interpolated linearly in the output triangle, as the GPU does with ``noperspective``
varyings.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import TYPE_CHECKING

import numpy as np

from studio.core.fill_patches import FillTexture, PatchFill
from studio.core.mouth_strips import MouthStrips, cavity_colour, smoothstep
from studio.core.render_cpu import boundary_edges, rasterise_triangles, signed_areas
from studio.core.template import face_size

if TYPE_CHECKING:  # pragma: no cover
    from studio.core.model import AAM
    from studio.core.template import Template
    from studio.core.texture import Texturer

SHARPEN_SIGMA = 0.7
SHARPEN_GAIN = 1.4
"""The sharp sampling of :func:`sample_sharp`. On a 1080p face crop (speaker-e's frame
60), at sample offsets (0.5, 0.5), (0.25, 0), (0.5, 0), (0.1, 0.3), (0.37, 0.81) px it keeps
1.007 / 1.015 / 1.020 / 1.006 / 1.013 of the fine-detail energy (difference of Gaussians
at 1 and 2 px, grey; 1.003-1.015 on the tests' blurred noise) and is within 53.7-55.5 dB
PSNR of a bicubic resampling (Keys' kernel, a = -0.6, which keeps 0.999); at gain 1.3 it
kept 0.993 at (0.5, 0.5), 0.986 on the noise. Bilinear alone keeps 0.86 at (0.5, 0.5),
Catmull-Rom 0.975. It costs the GL pass one texture fetch where a 4x4 bicubic kernel
costs five bilinear ones at least (on llvmpipe each fetch over a 1080p face is ~3 ms of
CPU)."""

DETAIL_OFFSET = 128
"""The detail layer is stored plus this, in 8 bits."""

RING_FRACTION = 0.15
"""How far the ring lies outside the face outline, as a fraction of the face size (0.2
costs the GL pass 12% more pixels)."""

FILL_STRETCH = (1.15, 1.8)
"""The stretch (area ratio output/canvas) at which the fill starts and where it is full."""

FILL_REGULARISER = 0.01
"""The stretch's areas get ``(FILL_REGULARISER * face size)**2`` added."""

EDGE_FADE = 0.06
"""The appearance change fades to 0 over this fraction of the base face size inside the
base mesh's border (:class:`AppearanceChange`)."""

MOUTH_FADE = 0.015
"""Where the mouth opens past the frame's, the appearance change fades to 0 over this
fraction of the base face size towards the inner lips (:func:`change_for`,
:meth:`FillSource.mouth_opening`): the strips are drawn without the change, and the lips'
texels next to them carry the interior's (the base frame's mouth is nearly closed, a
tracked inner lip lying on the teeth's or the saliva's highlight puts it in the lip's
texels, and the low-pass spreads the interior's into them), so at appearance gain 2 the
change stopped at the strips' edge in a step: speaker-a's frame 94 showed the inner-lip
polygon as a white outline (bench/mouth_crop.py, docs/images/mouth-crop-a.png). Where the
mouth closes (gain 0.5) the change at the lips' edge is what covers the teeth, and dlib
read speaker-d's opening at 0.5 as 0.661 with the fade always on (at 0.03; 0.634
without; acceptance 0.35-0.65): there it is kept. 0.008 left a faint outline."""

MOUTH_OPEN_RAMP = 0.01
"""The fade is on in full once the gap's half height (the largest of the three pairs')
reaches this fraction of the face size, smoothly from 0 (no gap)."""

CHANGE_SIGMA = 0.012
"""The appearance change is low-passed (a Gaussian of this fraction of the base face size,
1.5 texels on a 128-texel face) before it is added (:class:`AppearanceChange`): the
model's modes carry the fine texture of its training frames at the base frame's
resolution, which, subtracted from the frame, blurred the frame's own detail (speaker-d
at appearance gain 0.5 kept 0.83 of its 1-2 px band); only the change's smooth part
(shading, a blush, the mouth's darkness) is the model's to make. 0.02 kept more
sharpness (speaker-d 0.943 at gain 0.5 against 0.919) but blurred the mouth's darkening
enough that dlib read speaker-d's opening at gain 0.5 as 0.654 (acceptance 0.35-0.65;
0.629 at 0.012)."""

TAP_MARGIN = 3
"""Pixels a sample can reach beyond its position: 1 for bilinear, plus the 2 of the detail
layer's blur (OpenCV's 5-tap kernel at sigma 0.7), so the layer computed on a crop of the
frame with this margin is the layer of the whole frame where it is sampled."""


# ---------------------------------------------------------------------------- sampling
def _rows(image: np.ndarray) -> tuple[np.ndarray, int, int]:
    """``image`` (H, W, C) as one element per pixel (a void view), for fast gathers:
    ``np.take`` of whole rows is ~5x faster than fancy indexing an (N, C) array."""
    h, w = image.shape[:2]
    flat = np.ascontiguousarray(image).reshape(h * w, -1)
    return flat.view(np.dtype((np.void, flat.strides[0]))).ravel(), h, w


def _gather(rows: np.ndarray, idx: np.ndarray, dtype, c: int) -> np.ndarray:
    return np.take(rows, idx).view(dtype).reshape(len(idx), c)


def sharp_rgba(rgb: np.ndarray) -> np.ndarray:
    """(H, W, 4) uint8: ``rgb`` (H, W, 3) uint8 with its *detail layer* as the fourth
    channel: the grey image minus its Gaussian blur (sigma ``SHARPEN_SIGMA``) plus 128,
    rounded and saturated (OpenCV's integer arithmetic, the same for both renderers).
    :func:`sample_sharp` reads it; the GL pass uploads it as its RGBA texture."""
    import cv2

    rgb = np.ascontiguousarray(rgb)
    grey = cv2.cvtColor(rgb, cv2.COLOR_RGB2GRAY)
    blur = cv2.GaussianBlur(grey, (0, 0), SHARPEN_SIGMA)
    detail = cv2.addWeighted(grey, 1.0, blur, -1.0, float(DETAIL_OFFSET))
    out = cv2.cvtColor(rgb, cv2.COLOR_RGB2RGBA)
    cv2.mixChannels([detail], [out], [0, 3])
    return out


def sample_sharp(rgba: np.ndarray, x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """Sharp samples of a frame at ``(x, y)``: bilinear, with the detail bilinear sampling
    loses put back,

        out = bilinear(rgb) + SHARPEN_GAIN * (fx (1 - fx) + fy (1 - fy)) * bilinear(d)

    where ``d`` is the detail layer (:func:`sharp_rgba`, less 128) and ``fx, fy`` the
    fractional parts of the position: bilinear sampling attenuates fine detail most half
    way between pixels and not at all on them, so at pixel centres this is the frame
    exactly. The detail is the grey image's, added to the three channels alike (video's
    colour carries no detail at that scale). Pixel centres at integers, edge pixels
    repeated. See :data:`SHARPEN_GAIN` for how it compares with bicubic kernels.

    Parameters
    ----------
    rgba : (H, W, 4) uint8, from :func:`sharp_rgba`
    x, y : (n,) float64

    Returns
    -------
    (n, 3) float32 in 0..255 units (not clipped)
    """
    s = sample_bilinear(rgba, x, y)
    fx = (x - np.floor(x)).astype(np.float32)
    fy = (y - np.floor(y)).astype(np.float32)
    gain = np.float32(SHARPEN_GAIN) * (fx * (1 - fx) + fy * (1 - fy))
    return s[:, :3] + (gain * (s[:, 3] - np.float32(DETAIL_OFFSET)))[:, None]


def sample_bilinear(image: np.ndarray, x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """Bilinear samples of ``image`` at ``(x, y)`` (texel centres at integers, edge
    texels repeated), as :func:`studio.core.render_cpu.sample_bilinear` computes them.

    image : (Hb, Wb, C) float32 or uint8; x, y : (n,) float64. Returns (n, C) float32.
    """
    rows, hb, wb = _rows(image)
    c = image.shape[2]
    x = np.clip(x, 0.0, wb - 1.0)
    y = np.clip(y, 0.0, hb - 1.0)
    x0 = np.minimum(np.floor(x).astype(np.intp), max(wb - 2, 0))
    y0 = np.minimum(np.floor(y).astype(np.intp), max(hb - 2, 0))
    x1 = np.minimum(x0 + 1, wb - 1)
    y1 = np.minimum(y0 + 1, hb - 1)
    fx = (x - x0).astype(np.float32)[:, None]
    fy = (y - y0).astype(np.float32)[:, None]

    def at(yy, xx):
        return _gather(rows, yy * wb + xx, image.dtype, c).astype(np.float32, copy=False)

    top = at(y0, x0) * (1.0 - fx) + at(y0, x1) * fx
    bot = at(y1, x0) * (1.0 - fx) + at(y1, x1) * fx
    return top * (1.0 - fy) + bot * fy


# ---------------------------------------------------------------------------- the mesh
def boundary_loop(triangles: np.ndarray, points: np.ndarray) -> np.ndarray:
    """(k,) int32: the vertices of the mesh's outer boundary in order (of the loops the
    boundary edges form, the one enclosing the largest area in ``points``)."""
    edges = boundary_edges(triangles)
    if len(edges) == 0:
        raise ValueError("the mesh has no boundary")
    nbrs: dict[int, list[int]] = {}
    for a, b in edges:
        nbrs.setdefault(int(a), []).append(int(b))
        nbrs.setdefault(int(b), []).append(int(a))
    seen: set[int] = set()
    best, best_area = None, -1.0
    for start in nbrs:
        if start in seen:
            continue
        loop = [start]
        seen.add(start)
        prev, cur = -1, start
        while True:
            nxt = [v for v in nbrs[cur] if v != prev and (v not in seen or v == start)]
            if not nxt or nxt[0] == start:
                break
            prev, cur = cur, nxt[0]
            loop.append(cur)
            seen.add(cur)
        p = points[loop]
        area = 0.5 * abs(
            float(np.dot(p[:, 0], np.roll(p[:, 1], -1)) - np.dot(p[:, 1], np.roll(p[:, 0], -1)))
        )
        if area > best_area:
            best, best_area = loop, area
    return np.asarray(best, dtype=np.int32)


def fill_regions(template: Template, exclude: np.ndarray | None = None) -> list[np.ndarray]:
    """The triangle sets (each (k,) int32) whose interiors the frame may lack: the inner
    mouth and each eye (triangles with all three vertices in the template's
    ``mouth_inner``, ``right_eye`` or ``left_eye`` point group), less ``exclude``."""
    return [t for _, t in named_fill_regions(template, exclude)]


def named_fill_regions(
    template: Template, exclude: np.ndarray | None = None
) -> list[tuple[str, np.ndarray]]:
    """:func:`fill_regions` with each set's point group name."""
    tri = template.triangles
    out = []
    for g in ("mouth_inner", "right_eye", "left_eye"):
        pts = template.groups.get(g) if getattr(template, "groups", None) else None
        if pts is None or len(pts) < 3:
            continue
        inside = np.isin(tri, np.asarray(pts)).all(axis=1)
        if exclude is not None:
            inside[exclude] = False
        if inside.any():
            out.append((g, np.nonzero(inside)[0].astype(np.int32)))
    return out


@dataclass(frozen=True)
class VideoMesh:
    """One frame's extended mesh, unindexed (three corners per triangle), as both
    renderers draw it.

    Attributes
    ----------
    dst : (n_tri, 3, 2) float64, corner positions in the output frame (px)
    src : (n_tri, 3, 2) float64, corner positions in the canvas (px)
    base : (n_tri, 3, 2) float64, corner positions in the base frame (texels)
    weight : (n_tri, 3, 3) float64, per corner: the appearance-change weight (before the
        smoothstep), the fill weight (the model's own appearance), the cavity weight
    cavity : (3,) float64 in [0, 1], the cavity colour (RGB)
    """

    dst: np.ndarray
    src: np.ndarray
    base: np.ndarray
    weight: np.ndarray
    cavity: np.ndarray = field(default_factory=lambda: np.zeros(3))

    def box(self, size: tuple[int, int]) -> tuple[int, int, int, int] | None:
        """(x0, y0, x1, y1), exclusive ends: every output pixel centre the mesh can cover,
        clipped to a (width, height) frame; None when it misses the frame."""
        return _box(self.dst.reshape(-1, 2), size, 0)

    def source_box(self, size: tuple[int, int]) -> tuple[int, int, int, int]:
        """(x0, y0, x1, y1): the canvas pixels the samples can reach (taps included),
        clipped to the frame (never empty: a sample outside reads the edge)."""
        b = _box(self.src.reshape(-1, 2), size, TAP_MARGIN)
        if b is None:  # entirely outside: clamp to the nearest edge pixels
            p = self.src.reshape(-1, 2)
            x = int(np.clip(np.floor(p[:, 0].mean()), 0, size[0] - 1))
            y = int(np.clip(np.floor(p[:, 1].mean()), 0, size[1] - 1))
            return x, y, x + 1, y + 1
        return b


def _box(p: np.ndarray, size: tuple[int, int], margin: int) -> tuple[int, int, int, int] | None:
    w, h = size
    x0 = max(0, int(np.floor(p[:, 0].min())) - margin)
    y0 = max(0, int(np.floor(p[:, 1].min())) - margin)
    x1 = min(w, int(np.ceil(p[:, 0].max())) + 1 + margin)
    y1 = min(h, int(np.ceil(p[:, 1].max())) + 1 + margin)
    if x1 <= x0 or y1 <= y0:
        return None
    return x0, y0, x1, y1


class RingMesh:
    """A model's mesh extended by the ring and the mouth strips (see the module
    docstring), made once per model; :meth:`frame` gives one frame's :class:`VideoMesh`.

    Parameters
    ----------
    model : AAM
        Its template's triangles and groups, the base frame's points, the mean appearance
        (the cavity colour when the canvas shows no mouth interior).
    fill : bool
        Fill what the frame lacks (the mouth's gap, stretched eyes); else the plain warp.
    """

    def __init__(self, model: AAM, fill: bool = True):
        template = model.template
        tri = np.asarray(template.triangles, dtype=np.int32)
        base_pts = np.asarray(model.base.base_points, dtype=np.float64)
        n = len(base_pts)
        self.n_points = n
        use_strips = fill and MouthStrips.applies(template)
        self.strips = MouthStrips(template, base_pts, n) if use_strips else None
        n_extra = 0 if self.strips is None else self.strips.n_vertices
        loop = boundary_loop(tri, base_pts)
        k = len(loop)
        ring = n + n_extra + np.arange(k)  # ring vertex i sits outside loop[i]
        nxt = np.roll(np.arange(k), -1)
        quads_a = np.stack([loop, loop[nxt], ring[nxt]], axis=1)
        quads_b = np.stack([loop, ring[nxt], ring], axis=1)
        keep = np.ones(len(tri), bool)
        parts = []
        kinds = []  # 0 face, 1 upper/lower strip, 2 gap, 3 ring
        if self.strips is not None:
            keep[self.strips.replaced] = False
        face = tri[keep]
        parts.append(face)
        kinds.append(np.zeros(len(face), np.int8))
        if self.strips is not None:
            st = self.strips
            for t, kind in ((st.upper_tris, 1), (st.gap_tris, 2), (st.lower_tris, 1)):
                parts.append(t)
                kinds.append(np.full(len(t), kind, np.int8))
        parts += [quads_a, quads_b]
        kinds += [np.full(k, 3, np.int8), np.full(k, 3, np.int8)]
        self.triangles = np.concatenate(parts).astype(np.int32)
        self.kind = np.concatenate(kinds)
        self.n_template_kept = int(keep.sum())
        self.template_index = np.nonzero(keep)[0]  # template triangle of each kept one
        self.loop = loop
        self.ring_first = n + n_extra
        self.base_points = base_pts
        self.regions = []  # eyes (and the mouth without strips): indices into face
        self.region_names = []  # their point groups
        if fill:
            exclude = None if self.strips is None else self.strips.replaced
            remap = -np.ones(len(tri), np.int64)
            remap[keep] = np.arange(int(keep.sum()))
            for name, r in named_fill_regions(template, exclude):
                self.regions.append(remap[r])
                self.region_names.append(name)
        self.template_triangles = tri
        self.cavity_fallback = np.array([0.2, 0.08, 0.08])
        if self.strips is not None:
            self.cavity_fallback = _model_cavity(model, self.strips)

    def ring_points(self, src: np.ndarray, dst: np.ndarray) -> np.ndarray:
        """(k, 2) float64: the ring for a canvas shape ``src`` and output shape ``dst``."""
        b = src[self.loop]
        c = b.mean(axis=0)
        ray = b - c
        ray /= np.maximum(np.linalg.norm(ray, axis=1, keepdims=True), 1e-9)
        disp = np.linalg.norm(dst[self.loop] - b, axis=1, keepdims=True)
        return b + ray * (RING_FRACTION * face_size(src) + disp)

    def stretch_weights(self, src: np.ndarray, dst: np.ndarray) -> np.ndarray:
        """(n_template_kept, 3) float64: the fill weight at each corner of each kept
        template triangle (0 outside the fill regions)."""
        out = np.zeros((self.n_template_kept, 3))
        if not self.regions:
            return out
        eps = (FILL_REGULARISER * face_size(src)) ** 2
        tri = self.triangles[: self.n_template_kept]
        a_src = np.abs(signed_areas(src, tri))
        a_dst = np.abs(signed_areas(dst, tri))
        lo, hi = FILL_STRETCH
        for region in self.regions:
            t = tri[region]
            idx = t.reshape(-1)
            num = np.bincount(idx, np.repeat(a_dst[region], 3), self.n_points)
            den = np.bincount(idx, np.repeat(a_src[region], 3), self.n_points)
            st = (num + eps) / (den + eps)
            out[region] = smoothstep((st[t] - lo) / (hi - lo))
        return out

    def frame(
        self,
        canvas_points: np.ndarray,
        out_points: np.ndarray,
        canvas: np.ndarray | None = None,
    ) -> VideoMesh:
        """The extended mesh for one frame: the tracked and the manipulated shape
        ((n_points, 2) float64 each, canvas pixels), and the canvas (for the cavity
        colour; the model's when None)."""
        src = np.asarray(canvas_points, dtype=np.float64)
        dst = np.asarray(out_points, dtype=np.float64)
        if self.strips is not None:
            src = self.strips.uncross(src)
            dst = self.strips.uncross(dst)
        ring = self.ring_points(src, dst)
        base = self.base_points
        src_x, dst_x, base_x = [src], [dst], [base]
        if self.strips is not None:
            s, d, b, depth = self.strips.vertices(src, dst, base, canvas)
            src_x.append(s)
            dst_x.append(d)
            base_x.append(b)
        loop_base = base[self.loop]
        src_all = np.concatenate([*src_x, ring])
        dst_all = np.concatenate([*dst_x, ring])
        base_all = np.concatenate([*base_x, loop_base])
        t = self.triangles
        weight = np.zeros((len(t), 3, 3))
        # appearance change: on the face; not on the teeth or the gap (they are the
        # frame's or the cavity's); none on the ring: the change is faded to zero at the
        # base mesh's border already (AppearanceChange), which is where the ring samples
        # it, so the GL pass skips the fetch there
        weight[self.kind == 0, :, 0] = 1.0
        weight[: self.n_template_kept, :, 1] = self.stretch_weights(src, dst)
        if self.strips is not None:  # the cavity: 0 at the gap's edges, 1 in its middle
            gap = self.kind == 2
            wc = np.zeros(len(src_all))
            st = self.strips
            w_mid = st.cavity_weight(depth, face_size(src), st.gap_half(d, dst))
            wc[st.middle] = np.tile(w_mid, 3)
            weight[gap, :, 2] = wc[t[gap]]
        cavity = self.cavity_fallback
        if self.strips is not None and canvas is not None:
            cavity = cavity_colour(canvas, src, self.strips, self.cavity_fallback)
        return VideoMesh(
            dst=dst_all[t], src=src_all[t], base=base_all[t], weight=weight, cavity=cavity
        )


def _model_cavity(model: AAM, strips: MouthStrips) -> np.ndarray:
    """The model's mean appearance inside the inner mouth: the mean of its darkest quarter."""
    app = model.appearance
    base = model.base
    img = np.asarray(app.image(None), np.float64)
    if img.ndim == 2:
        img = img[..., None]
    if img.shape[-1] == 1:
        img = np.repeat(img, 3, axis=-1)
    tri_of_pixel = base.tri_index
    inside = np.isin(tri_of_pixel, strips.replaced)
    if not inside.any():
        return np.array([0.2, 0.08, 0.08])
    px = img[base.pixels[inside, 0], base.pixels[inside, 1]]
    lum = px @ [0.299, 0.587, 0.114]
    k = max(1, len(px) // 4)
    return np.clip(px[np.argpartition(lum, k - 1)[:k]].mean(0), 0.0, 1.0)


# ---------------------------------------------------------------------------- rendering
def edge_fade(mask: np.ndarray, band: float) -> np.ndarray:
    """(hb, wb) float32: 1 inside the base-frame ``mask`` farther than ``band`` texels from
    its border, falling (smoothstep of the distance) to 0 at the border, 0 outside."""
    import cv2

    m = np.asarray(mask).astype(np.uint8)
    d = cv2.distanceTransform(m, cv2.DIST_L2, cv2.DIST_MASK_PRECISE)
    return smoothstep((d - 0.5) / max(band, 1e-6)).astype(np.float32)


def polygon_distance(polygon: np.ndarray, shape: tuple[int, int]) -> np.ndarray:
    """(h, w) float64: each pixel centre's distance from the ``polygon`` ((n, 2), x then y),
    0 inside it (even-odd rule)."""
    h, w = shape
    yy, xx = np.mgrid[0:h, 0:w]
    p = np.stack([xx.ravel(), yy.ravel()], axis=1).astype(np.float64)  # (m, 2)
    a = np.asarray(polygon, np.float64)
    b = np.roll(a, -1, axis=0)
    e = b - a  # (n, 2)
    t = ((p[:, None] - a[None]) * e[None]).sum(-1) / np.maximum((e * e).sum(-1), 1e-12)
    q = a[None] + np.clip(t, 0.0, 1.0)[..., None] * e[None]
    d = np.sqrt(((p[:, None] - q) ** 2).sum(-1)).min(axis=1)
    # inside: the edges a horizontal ray to the right crosses
    y0, y1 = a[None, :, 1], b[None, :, 1]
    py, px = p[:, 1:2], p[:, 0:1]
    spans = (y0 > py) != (y1 > py)
    x_at = a[None, :, 0] + (py - y0) / np.where(y1 != y0, y1 - y0, 1.0) * e[None, :, 0]
    inside = (spans & (x_at > px)).sum(axis=1) % 2 == 1
    return np.where(inside, 0.0, d).reshape(h, w)


def lowpass_in_mask(images: np.ndarray, mask: np.ndarray, sigma: float) -> np.ndarray:
    """(k, hb, wb, c) float32: each of ``images`` (k, hb, wb, c) blurred by a Gaussian of
    ``sigma`` texels inside the base-frame ``mask`` only (normalised convolution: the blur of
    the masked image over the blur of the mask, so texels outside the mask neither
    contribute nor darken the border); 0 outside the mask."""
    import cv2

    m = np.asarray(mask, bool)
    mf = m.astype(np.float32)
    norm = cv2.GaussianBlur(mf, (0, 0), sigma, borderType=cv2.BORDER_CONSTANT)
    inv = np.where(m, 1.0 / np.maximum(norm, 1e-6), 0.0).astype(np.float32)
    k, hb, wb, c = images.shape
    # the k * c channels side by side: one blur call (OpenCV takes up to 512 channels)
    stack = (np.asarray(images, np.float32) * mf[None, :, :, None]).transpose(1, 2, 0, 3)
    stack = np.ascontiguousarray(stack.reshape(hb, wb, k * c))
    out = np.empty_like(stack)
    for j in range(0, k * c, 512):
        out[..., j : j + 512] = cv2.GaussianBlur(
            stack[..., j : j + 512], (0, 0), sigma, borderType=cv2.BORDER_CONSTANT
        ).reshape(hb, wb, -1)
    out *= inv[..., None]
    return np.ascontiguousarray(out.reshape(hb, wb, k, c).transpose(2, 0, 1, 3))


class AppearanceChange:
    """The base-frame textures of the video pass, for one output model.

    The appearance change ``A(lambda_out) - A(lambda_canvas)`` is low-passed inside the
    base mesh (a Gaussian of ``sigma`` texels, ``CHANGE_SIGMA`` of the base face size in
    the renderers: the modes are blurred once, the change being linear in them), so that
    only its smooth part is added and the frame's own fine detail survives every
    appearance gain, and faded to 0 over a band of ``EDGE_FADE`` of the base face size
    inside the base mesh's border: the model's border texels mix face and background (jaw
    against the neck, brows against the forehead), so their change is noise, and the ring
    carries no change outward.

    Parameters
    ----------
    texturer : Texturer
        The output model's (:class:`studio.core.texture.Texturer`).
    mask : (hb, wb) bool
        The base frame's mask.
    band : float
        Width of the fade, texels.
    sigma : float
        The low-pass's standard deviation, texels (0: none).
    inner : (n, 2) float64, optional
        A polygon in the base frame drawn without the change (the mouth's strips' inner
        lips): where a frame's mouth opens past the canvas's (the ``opening`` of
        :meth:`__call__`), the change is 0 inside it and fades to 0 towards it, times a
        smoothstep of the texels' distance from it over ``inner_band``.
    """

    def __init__(
        self,
        texturer: Texturer,
        mask: np.ndarray,
        band: float,
        sigma: float = 0.0,
        inner: np.ndarray | None = None,
        inner_band: float = 0.0,
    ):
        self.texturer = texturer
        self._args = (mask, band, sigma)
        self.inner = None if inner is None else np.asarray(inner, np.float64)
        self.inner_band = float(inner_band)
        fade = edge_fade(mask, band)
        self.mouth_fade = None
        if inner is not None:
            d = polygon_distance(inner, np.asarray(mask).shape)
            self.mouth_fade = smoothstep(d / max(inner_band, 1e-6)).astype(np.float32)
        k = texturer.modes.shape[0]
        c = texturer.shape[-1]
        modes = texturer.modes.reshape(k, *texturer.shape[:2], c)
        if sigma > 0 and k:
            modes = lowpass_in_mask(modes, mask, sigma)
        modes = modes * fade[None, :, :, None]
        self.modes = np.ascontiguousarray(modes.reshape(k, -1), np.float32)
        self.shape = texturer.shape
        self.fade = fade

    def with_inner(self, inner: np.ndarray | None, inner_band: float) -> AppearanceChange:
        """This change with ``inner`` (a base-frame polygon, (n, 2) float64, or None) as
        what is drawn without it; itself when it has that already."""
        same = (inner is None and self.inner is None) or (
            inner is not None
            and self.inner is not None
            and np.array_equal(np.asarray(inner, np.float64), self.inner)
            and inner_band == self.inner_band
        )
        if same:
            return self
        mask, band, sigma = self._args
        return AppearanceChange(self.texturer, mask, band, sigma, inner, inner_band)

    def __call__(
        self,
        out_appearance: np.ndarray,
        canvas_appearance: np.ndarray,
        with_fill: bool,
        opening: float = 0.0,
    ) -> tuple[np.ndarray, np.ndarray | None]:
        """The change ((hb, wb, 3) float32, faded, not clipped) and, when ``with_fill``,
        the model's own texture ``A(out)`` (clipped to [0, 1]), else None. ``opening``
        (0..1): how far the change is faded towards ``inner`` (the mouth opened past the
        frame, :meth:`FillSource.mouth_opening`); 0, or no ``inner``: not at all."""
        d = np.asarray(out_appearance, np.float32) - np.asarray(canvas_appearance, np.float32)
        if d.any():
            # einsum, not the BLAS pool: its threads fight llvmpipe's (20 ms against 0.3)
            delta = np.einsum("k,kn->n", d, self.modes).reshape(self.shape)
        else:  # (a shape gain alone: no change to synthesise, ~0.4 ms at 1080p)
            delta = np.zeros(self.shape, np.float32)
        if self.mouth_fade is not None and opening > 0:
            a = np.float32(min(float(opening), 1.0))
            delta = delta * ((1 - a) + a * self.mouth_fade)[..., None]
        fill = None
        if with_fill:  # Texturer's synthesis, without the BLAS pool (see above)
            tx = self.texturer
            lam = np.asarray(out_appearance, np.float32)
            fill = tx.mean.copy()
            if len(lam):
                fill += np.einsum("k,kn->n", lam, tx.modes).reshape(tx.shape)
            np.clip(fill, 0.0, 1.0, out=fill)
        if delta.shape[-1] == 1:  # a grey model changes the three channels alike
            delta = np.repeat(delta, 3, axis=-1)
            fill = None if fill is None else np.repeat(fill, 3, axis=-1)
        return np.ascontiguousarray(delta, np.float32), fill


def change_for(model: AAM, texturer: Texturer, fill: bool = True) -> AppearanceChange:
    """The renderers' :class:`AppearanceChange` for ``model``: the fade over ``EDGE_FADE``
    and the low-pass at ``CHANGE_SIGMA`` of the base face size; with ``fill`` and a template
    whose mouth is drawn as strips, the fade to 0 towards the inner lips over
    ``MOUTH_FADE`` for frames whose mouth opens past the canvas's (:func:`mouth_polygon`)."""
    fs = face_size(model.base.base_points)
    inner = mouth_polygon(model, fill)
    return AppearanceChange(
        texturer, model.base.mask, EDGE_FADE * fs, CHANGE_SIGMA * fs, inner, MOUTH_FADE * fs
    )


def mouth_polygon(model: AAM, fill: bool = True) -> np.ndarray | None:
    """(8, 2) float64: the base frame's inner-lip polygon, the outline of the mouth's strips,
    which the renderers draw without the appearance change; None when they draw no strips
    (no ``fill``, or a template without an 8-point ``mouth_inner`` group)."""
    if not (fill and MouthStrips.applies(model.template)):
        return None
    g = list(model.template.groups["mouth_inner"])  # corner, upper lip, corner, lower lip
    return np.asarray(model.base.base_points, np.float64)[g]


def render_video(
    canvas: np.ndarray,
    mesh: VideoMesh,
    delta: np.ndarray,
    fill: np.ndarray | FillTexture | None = None,
) -> np.ndarray:
    """The video pass on the CPU.

    Parameters
    ----------
    canvas : (H, W, 3) uint8 RGB
    mesh : VideoMesh
    delta : (hb, wb, 3) float32
        The appearance change in the base frame (:class:`AppearanceChange`).
    fill : FillTexture or (hb, wb, 3) float32, optional
        What the fill weights blend in (:class:`FillSource`): the labelled frames' patches
        or the model's own appearance (an array: in the base frame); None skips the fill.

    Returns
    -------
    (H, W, 3) uint8: the canvas outside the mesh, exactly (:func:`render_video_box`
    pasted into a copy of the canvas).
    """
    out = canvas.copy()
    box, pixels = render_video_box(canvas, mesh, delta, fill)
    if box is not None:
        x0, y0, x1, y1 = box
        out[y0:y1, x0:x1] = pixels
    return out


def render_video_box(
    canvas: np.ndarray,
    mesh: VideoMesh,
    delta: np.ndarray,
    fill: np.ndarray | FillTexture | None = None,
) -> tuple[tuple[int, int, int, int] | None, np.ndarray | None]:
    """The video pass on the CPU, inside the output box only (arguments as
    :func:`render_video`).

    Returns
    -------
    box : (x0, y0, x1, y1), exclusive ends: ``mesh.box``, every pixel the mesh can cover;
        None when the mesh misses the frame (the output is the canvas)
    pixels : (y1 - y0, x1 - x0, 3) uint8, the output inside ``box`` (the canvas where the
        mesh does not cover it); None with ``box``
    """
    h, w = canvas.shape[:2]
    box = mesh.box((w, h))
    if box is None:
        return None, None
    x0, y0, x1, y1 = box
    out = canvas[y0:y1, x0:x1].copy()
    n_tri = len(mesh.dst)
    verts = (mesh.dst - [x0, y0]).reshape(-1, 2)  # integer offsets keep the snapping
    tri = np.arange(3 * n_tri, dtype=np.int32).reshape(n_tri, 3)
    labels = rasterise_triangles(verts, tri, (y1 - y0, x1 - x0))
    ys, xs = np.nonzero(labels >= 0)
    if len(xs) == 0:
        return box, out
    t = labels[ys, xs]
    # per triangle, the affine map from the output pixel to its attributes (canvas
    # position, base-frame position, weights): attrs (n_tri, 7, 3) @ inverse corners
    corners = mesh.dst - [x0, y0]  # (n_tri, 3, 2)
    m = np.concatenate([corners.transpose(0, 2, 1), np.ones((n_tri, 1, 3))], axis=1)
    inv = np.zeros_like(m)
    ok = np.abs(np.linalg.det(m)) > 1e-12
    inv[ok] = np.linalg.inv(m[ok])
    attrs = np.concatenate([mesh.src, mesh.base, mesh.weight], axis=2)  # (n_tri, 3, 7)
    maps = np.ascontiguousarray(attrs.transpose(0, 2, 1) @ inv)  # (n_tri, 7, 3)
    rows = maps.reshape(n_tri, -1).view(np.dtype((np.void, 21 * 8))).ravel()
    mp = np.take(rows, t).view(np.float64).reshape(len(t), 7, 3)
    fx = xs.astype(np.float64)[:, None]
    fy = ys.astype(np.float64)[:, None]
    val = mp[:, :, 0] * fx + mp[:, :, 1] * fy + mp[:, :, 2]  # (n, 7)
    src, base, wgt = val[:, 0:2], val[:, 2:4], val[:, 4:7]

    sx0, sy0, sx1, sy1 = mesh.source_box((w, h))
    crop = sharp_rgba(canvas[sy0:sy1, sx0:sx1])
    v = sample_sharp(crop, src[:, 0] - sx0, src[:, 1] - sy0) * np.float32(1.0 / 255.0)
    wd = smoothstep(wgt[:, 0])
    v += wd[:, None] * sample_bilinear(delta, base[:, 0], base[:, 1])
    if fill is not None:
        if not isinstance(fill, FillTexture):
            fill = FillTexture(np.asarray(fill, np.float32), np.zeros(2), 1.0)
        wf = np.clip(wgt[:, 1], 0.0, 1.0)
        on = wf > 0
        if on.any():
            qx, qy = fill.coords(base[on, 0], base[on, 1])
            f = sample_bilinear(fill.image, qx, qy)
            v[on] = v[on] * (1.0 - wf[on, None]) + f * wf[on, None]
    wc = smoothstep(wgt[:, 2])
    on = wc > 0
    if on.any():
        v[on] = v[on] * (1.0 - wc[on, None]) + mesh.cavity[None, :] * wc[on, None]
    vals = np.clip(np.floor(np.clip(v, 0.0, 1.0) * 255.0 + 0.5), 0, 255).astype(np.uint8)
    out[ys, xs] = vals
    return box, out


class FillSource:
    """Per frame, the appearance change and what the fill weights blend in, for both video
    renderers: where a stretched region has labelled-frame patches (the model's
    ``fill_patches``), the nearest labelled frame's, colour-matched (:class:`PatchFill`);
    else the model's own appearance (models without patches: as before them).

    Parameters
    ----------
    model : AAM
    mesh : RingMesh
    change : AppearanceChange
    """

    def __init__(self, model: AAM, mesh: RingMesh, change: AppearanceChange):
        self.mesh = mesh
        # the change as the mesh draws it: none on the mouth's strips, faded to 0 towards
        # them (change_for makes it so when the mesh fills; here whatever was passed)
        fs = face_size(model.base.base_points)
        inner = mouth_polygon(model, mesh.strips is not None)
        self.change = change.with_inner(inner, MOUTH_FADE * fs)
        self.patches = PatchFill(model, mesh.region_names)

    def mouth_opening(self, canvas_points: np.ndarray, out_points: np.ndarray) -> float:
        """0..1: how far the change is faded towards the inner lips for these shapes, a
        smoothstep of the gap's half height (the widest pair's, output px) over
        ``MOUTH_OPEN_RAMP`` of the canvas's face size; 0 without strips."""
        st = self.mesh.strips
        if st is None:
            return 0.0
        src = st.uncross(np.asarray(canvas_points, np.float64))
        dst = st.uncross(np.asarray(out_points, np.float64))
        half = float(st.half_gap(src, dst).max())
        ramp = MOUTH_OPEN_RAMP * max(face_size(src), 1e-9)
        return float(smoothstep(np.asarray(half / ramp)))

    @property
    def texture_shape(self) -> tuple[int, int]:
        """(h, w) of the fill texture (the patches' union box, or the base frame)."""
        return tuple(self.patches.shape) if self.patches.active else self.change.shape[:2]

    def __call__(
        self,
        canvas: np.ndarray,
        canvas_points: np.ndarray,
        out_points: np.ndarray,
        mesh: VideoMesh,
        out_appearance: np.ndarray,
        canvas_appearance: np.ndarray,
        fill: bool = True,
    ) -> tuple[np.ndarray, FillTexture | None]:
        """(the appearance change (hb, wb, 3) float32, the fill texture or None when no
        fill weight is on)."""
        n = self.mesh.n_template_kept
        wf = mesh.weight[:n, :, 1]
        on = [bool((wf[r] > 0).any()) for r in self.mesh.regions]
        use = fill and any(on)
        pf = self.patches
        need_model = use and (not pf.active or any(o and not u for o, u in zip(on, pf.use)))
        opening = self.mouth_opening(canvas_points, out_points)
        delta, model_fill = self.change(out_appearance, canvas_appearance, need_model, opening)
        if not use:
            return delta, None
        if not pf.active:
            return delta, FillTexture(model_fill, np.zeros(2), 1.0)
        tex = pf(canvas, canvas_points, out_points, on, delta, model_fill)
        return delta, tex


class VideoRenderer:
    """Video mode on the CPU, for :class:`studio.render.compositor.Compositor`.

    ``__call__(canvas, canvas_points, out_points, out_appearance, canvas_appearance,
    texturer)`` returns the output frame (H, W, 3) uint8.
    """

    name = "cpu"

    def __init__(self, model: AAM, size: tuple[int, int], options, texturer: Texturer) -> None:
        self.size = (int(size[0]), int(size[1]))
        self.fill = bool(options.fill)
        self.mesh = RingMesh(model, fill=self.fill)
        self.change = change_for(model, texturer, self.fill)
        self.fill_source = FillSource(model, self.mesh, self.change)

    def __call__(self, canvas, src, dst, lam, lam_c) -> np.ndarray:
        return render_video(canvas, *self.prepare(canvas, src, dst, lam, lam_c))

    def box(self, canvas, src, dst, lam, lam_c):
        """``(box, pixels)`` of :func:`render_video_box` for these shapes and parameters."""
        return render_video_box(canvas, *self.prepare(canvas, src, dst, lam, lam_c))

    def prepare(self, canvas, src, dst, lam, lam_c):
        """The frame's mesh, appearance change and fill (None when no fill weight is on)."""
        mesh = self.mesh.frame(src, dst, canvas)
        delta, fill = self.fill_source(canvas, src, dst, mesh, lam, lam_c, self.fill)
        return mesh, delta, fill

    def close(self) -> None:
        pass

    def info(self) -> str:
        return "studio.core.render_video"
