"""Video-pixel face rendering: the frame's own face warped to the manipulated shape.

The CPU reference (test oracle) of the GL video pass in :mod:`studio.render.video_gl`;
:class:`studio.render.compositor.Compositor` runs one or the other. (One module of ~800
lines: the extended mesh, the kernels and the pass are together the definition the one
shader must match.)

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

SPLIT_RANGE = (0.2, 0.8)
"""Where the mouth's strips may meet, as fractions of the way from upper to lower lip."""

SPLIT_SAMPLES = 33
SPLIT_SOFTNESS = 0.03
"""The soft minimum's temperature, in luminance (0..1), for :meth:`MouthStrips.split`."""

UPPER_TEETH_LEVEL = 0.6
"""Across the mouth (whiteness, the least of R, G, B, averaged along its width), a sample
is teeth from this far between the darkest and the whitest (:meth:`MouthStrips.split`)."""

UPPER_TEETH_CONTRAST = (0.2, 0.3)
"""Whiteness (0..1) between the darkest and the whitest across the mouth below the first of
which the mouth shows no teeth to keep up, from the second surely (smoothly between: a
hard 0.25 moved the split by 3 px between two frames whose teeth differed by 2 levels;
:meth:`MouthStrips.split`)."""

UPPER_GAP = (0.02, 0.04)
"""Teeth that start at most ``UPPER_GAP[0]`` of the face size below the upper inner lip
hang from it (the upper teeth, behind the thin shadow of the lip); from ``UPPER_GAP[1]``
on they are the lower teeth seen through an open mouth (speaker-e's frames 11 and 120:
the same teeth, 28 px below the upper lip in frame 11, moved 40 px down with the lower
lip, 37 px, and the chin, 34 px, while the nose moved 11 px); blended in between
(:meth:`MouthStrips.split`)."""

UPPER_CAVITY = (0.02, 0.03)
"""Teeth under the upper lip are kept up only when they end at least ``UPPER_CAVITY[1]``
of the face size above the lower inner lip (blended from ``UPPER_CAVITY[0]``): a run of
teeth from lip to lip is also what speaker-e's thin upper row touching the lower teeth
looks like (frames 33, 54, 102), where the darkest line is right (:meth:`MouthStrips.split`)."""

CAVITY_LEVEL = 0.2
"""The reflection stops where the canvas below the split gets this far from the darkest
so far to the whitest below the split (whiteness: the least of R, G, B): the end of the
dark between the rows, before the tongue's lit surface, the lower teeth or the lower lip's
inner edge, which a wider mouth moves down with the jaw (:meth:`MouthStrips.interior`).
At 0.4 (the lower teeth's level: the reflection reached into the tongue) speaker-e's widest
mouth at gains 1.5-2 showed the tongue's top mirrored, with the split's dark line repeated
below it: a horizontal fold across the mouth (bench/mouth_crop.py,
docs/images/mouth-crop.png)."""

CAVITY_STRETCH = (1.0, 1.6)
"""The gap's half height (output px) over the canvas depth it reflects: from the first the
cavity colour starts to replace the reflection in the gap's middle, from the second it is
all cavity there, and the reflection is drawn over at most the second times its depth,
the rest of the gap's middle being the cavity colour (:meth:`MouthStrips.vertices`,
:meth:`MouthStrips.cavity_weight`). A dark band of a few canvas rows drawn over tens of
output rows repeats each of its rows over several output rows: its horizontal texture
becomes vertical streaks (speaker-b frame 73 at gain 2 before: 2.7-4.3 px of dark reflected
into each half of a 36 px gap)."""

CAVITY_RAMP = 0.015
"""The cavity colour fades in over at least this fraction of the face size from each strip
(the reflection's reach when the canvas has less dark to reflect: a hard edge at the
upper teeth otherwise; :meth:`MouthStrips.vertices`)."""

UPPER_REVEAL_ROOM = 0.6
"""The upper teeth, held to the skull while the upper lip rises past the canvas's, come down
into at most this fraction of the output's gap, so the cavity keeps the rest
(:meth:`MouthStrips.vertices`)."""

UPPER_CROWN_CONTRAST = (0.2, 0.6)
"""The upper teeth a raised lip uncovers more of are the canvas's, held to the skull, once
their whiteness stands this fraction of it above the mouth's darkest: from the first
smoothly to the second (a relative measure: speaker-b's teeth in a dim frame reach 85 of
255 over a cavity at 25; faded, so the teeth do not jump between frames;
:meth:`MouthStrips._crown`)."""

UPPER_CROWN_CENTRE = 16.0
"""Whiteness levels (0..255) added to a row's score at the ends of ``UPPER_CROWN_ROW``'s
range, linearly from 0 at its middle: rows alike (teeth are much the same down their
length) give the middle, not whichever wins by a level, so the row stays put between frames
(:meth:`MouthStrips._crown_row`)."""

UPPER_CROWN_SOFTNESS = 4.0
"""The soft minimum's temperature, in whiteness levels (0..255), over the rows the crown
may continue (:meth:`MouthStrips._crown_row`: the row moves smoothly between frames)."""

UPPER_CROWN_ROW = (0.15, 0.85)
"""The row of the canvas's upper teeth that the crown a raised upper lip uncovers continues
is chosen within these fractions of the way from the upper lip to the split (the lip's
shadow on the teeth, dim, is not chosen); the crown's columns, the teeth and the dark lines between
them, go on upwards, none of it stretched (:meth:`MouthStrips._crown_row`)."""

UPPER_CROWN_MAX = 0.5
"""The crown uncovered is at most this many times the canvas's upper strip high (a lip
raised further would show the gum; beyond it the teeth rise with the lip: at 1.0 speaker-b's
teeth at gain 2 grew to twice their height in the frame; :meth:`MouthStrips.vertices`)."""

REFLECT_DEPTH = 0.5
"""The gap's middle samples the canvas this fraction of the way into the lower strip (the
tongue rather than the lower teeth), at most (:meth:`MouthStrips.vertices`)."""

CAVITY_DEPTH = 0.03
"""The cavity colour fades out as the reflection reaches this fraction of the face size
into the canvas's interior (:meth:`MouthStrips.cavity_weight`)."""

MIN_CAVITY_PIXELS = 40
"""Fewer canvas pixels inside the inner lips than this: the cavity colour is the model's."""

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


def smoothstep(t: np.ndarray) -> np.ndarray:
    """``3 t^2 - 2 t^3`` of ``t`` clipped to [0, 1]."""
    t = np.clip(t, 0.0, 1.0)
    return t * t * (3.0 - 2.0 * t)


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


def _strip(x: list[int], y: list[int]) -> list[list[int]]:
    """Triangles between two vertex chains of equal length sharing their end points."""
    n = len(x)
    out = [[x[0], x[1], y[1]]]
    for k in range(1, n - 2):
        out += [[x[k], x[k + 1], y[k + 1]], [x[k], y[k + 1], y[k]]]
    out.append([x[n - 2], x[n - 1], y[n - 2]])
    return out


def _soft_argmin(v: np.ndarray, t: np.ndarray, softness: float = SPLIT_SOFTNESS) -> float:
    """The soft minimum's position: ``t`` weighted by ``exp(-(v - min v) / softness)``."""
    w = np.exp(-(v - v.min()) / softness)
    return float((w * t).sum() / w.sum())


def _crossing(t: np.ndarray, v: np.ndarray, lim: float, i: int) -> float:
    """Where ``v`` crosses ``lim`` between samples ``i - 1`` and ``i``, interpolated (``t[i]``
    at the first sample)."""
    if i <= 0:
        return float(t[0])
    a = (lim - v[i - 1]) / (v[i] - v[i - 1]) if v[i] != v[i - 1] else 1.0
    return float(t[i - 1] + np.clip(a, 0.0, 1.0) * (t[i] - t[i - 1]))


def _similarity(a: np.ndarray, b: np.ndarray):
    """The least-squares similarity (rotation, scale, shift) taking points ``a`` to ``b``
    ((n, 2) each), as a function of (m, 2) points."""
    ma, mb = a.mean(0), b.mean(0)
    za = (a[:, 0] - ma[0]) + 1j * (a[:, 1] - ma[1])
    zb = (b[:, 0] - mb[0]) + 1j * (b[:, 1] - mb[1])
    k = complex(np.vdot(za, zb) / max(float(np.vdot(za, za).real), 1e-12))

    def apply(p: np.ndarray) -> np.ndarray:
        z = k * ((p[:, 0] - ma[0]) + 1j * (p[:, 1] - ma[1]))
        return np.stack([z.real + mb[0], z.imag + mb[1]], axis=1)

    return apply


class MouthStrips:
    """The inner mouth as rigid teeth and a dark gap (see the module docstring).

    The inner-lip polygon of an 8-point ``mouth_inner`` group in iBUG order (corners at
    positions 0 and 4, upper lip 1-3, lower lip 7-5) is cut along each upper/lower pair
    into strips that meet at the darkest point of the canvas between the lips
    (:meth:`split`: where the teeth meet, or the shadow under the upper teeth of an open
    mouth): the upper one (the upper teeth) hangs from the upper lip without stretching,
    its lower edge held to the skull where the lip rises past the canvas's (the lip
    uncovers more of the crown: a row of the teeth continued, :meth:`_crown`), the lower one
    (the tongue and the lower teeth, which move with the jaw) the lower lip, and the gap
    between them, where the output opens wider than the canvas, is the oral cavity: the dark
    of the canvas below the line where the strips meet, reflected, drawn over at most
    ``CAVITY_STRETCH[1]`` times its depth, and the cavity colour in the gap's middle beyond
    it (:meth:`vertices`). Where the output opens less, the strips keep their height and the
    canvas around that line is left out.
    """

    def __init__(self, template: Template, base_points: np.ndarray, first_vertex: int):
        g = np.asarray(template.groups["mouth_inner"], dtype=np.int64)
        self.corners = (int(g[0]), int(g[4]))
        self.upper = g[[1, 2, 3]]
        self.lower = g[[7, 6, 5]]
        inner = np.isin(template.triangles, g).all(axis=1)
        self.replaced = np.nonzero(inner)[0].astype(np.int32)  # the template's own
        a = first_vertex + np.arange(3)  # below the upper lip
        b = first_vertex + 3 + np.arange(3)  # above the lower lip
        c = first_vertex + 6 + np.arange(3)  # the middle of the gap
        pa = first_vertex + 9 + np.arange(3)  # where the reflection from a ends
        pb = first_vertex + 12 + np.arange(3)  # where the reflection from b ends
        k = first_vertex + 15 + np.arange(3)  # the end of the upper lip's shadow on the teeth
        e = first_vertex + 18 + np.arange(3)  # the end of the crown a raised lip uncovers
        c0, c4 = self.corners
        up = [c0, *self.upper.tolist(), c4]
        ach = [c0, *a.tolist(), c4]
        bch = [c0, *b.tolist(), c4]
        cch = [c0, *c.tolist(), c4]
        pach = [c0, *pa.tolist(), c4]
        pbch = [c0, *pb.tolist(), c4]
        lo = [c0, *self.lower.tolist(), c4]
        kch = [c0, *k.tolist(), c4]
        ech = [c0, *e.tolist(), c4]
        self.upper_tris = np.asarray(
            _strip(up, kch) + _strip(kch, ech) + _strip(ech, ach), np.int32
        )
        # (the cavity weight is 0 at the mouth's corners: giving the triangles between the
        # reflections' ends the middle's weight there too drew the cavity colour as a
        # hard-edged wedge into each corner on speaker-e's frame 122)
        self.gap_tris = np.asarray(
            _strip(ach, pach) + _strip(pach, cch) + _strip(cch, pbch) + _strip(pbch, bch),
            np.int32,
        )
        self.lower_tris = np.asarray(_strip(bch, lo), np.int32)
        self.middle = np.concatenate([c, pa, pb])  # the vertices of the cavity's weight
        self.n_vertices = 21
        # the points that move with the skull (the nose, the eyes' corners): the similarity
        # from the canvas's to the output's carries the upper teeth
        groups = template.groups
        bp = np.asarray(base_points, np.float64)
        skull: list[int] = []
        for name in ("nose_bridge", "nose_base"):
            skull += [int(i) for i in groups.get(name, ())]
        for name in ("right_eye", "left_eye"):
            eye = np.asarray(groups.get(name, ()), np.int64)
            if len(eye):
                skull += [int(eye[np.argmin(bp[eye, 0])]), int(eye[np.argmax(bp[eye, 0])])]
        self.skull = np.asarray(sorted(set(skull)), np.int64)
        self.sign = 1.0
        if self._opening(bp, 1.0).sum() < 0:
            self.sign = -1.0

    @staticmethod
    def applies(template: Template) -> bool:
        g = template.groups.get("mouth_inner") if getattr(template, "groups", None) else None
        return g is not None and len(g) == 8

    def _normal(self, p: np.ndarray, sign: float) -> np.ndarray:
        v = p[self.corners[1]] - p[self.corners[0]]
        n = np.array([-v[1], v[0]]) * sign
        return n / max(float(np.linalg.norm(n)), 1e-9)

    def _opening(self, p: np.ndarray, sign: float) -> np.ndarray:
        n = self._normal(p, sign)
        return (p[self.lower] - p[self.upper]) @ n

    def uncross(self, points: np.ndarray) -> np.ndarray:
        """``points`` with each upper/lower pair whose lips cross (the lower inner lip above
        the upper, as fits and gains give for pressed lips) moved to its midpoint: lips that
        cross are drawn touching, so the lips' triangles do not fold over each other."""
        o = self._opening(points, self.sign)
        if (o >= 0).all():
            return points
        out = points.copy()
        for k in np.nonzero(o < 0)[0]:
            i, j = self.upper[k], self.lower[k]
            out[i] = out[j] = 0.5 * (points[i] + points[j])
        return out

    def split(self, canvas: np.ndarray | None, src: np.ndarray) -> np.ndarray:
        """(3,) float64: where the upper and the lower strips meet in the canvas, as a
        fraction of the way from the upper lip to the lower (the same for the three
        pairs, so the split is straight across the mouth). 0.5 without a canvas or with
        the mouth (nearly) closed.

        Scanning down from the upper inner lip across the mouth (profiles averaged along
        its width, so a gap between two teeth does not count): teeth that start right
        under the upper lip (within ``UPPER_GAP`` of the face size: the lip's thin shadow)
        are the upper teeth and stay in the upper strip when a cavity shows below them
        (they end at least ``UPPER_CAVITY`` of the face size above the lower lip); the
        split is then the darkest line below them (between the two rows when both show),
        never inside them. Otherwise (no teeth; teeth further down: the lower ones seen
        through an open mouth; or one bright run from lip to lip, which two rows meeting
        at a faint line also give) the split is the darkest line across the mouth within
        ``SPLIT_RANGE`` (teeth meet at a dark line; under the upper teeth of an open mouth
        lies its shadow). Both are soft minima (temperature ``SPLIT_SOFTNESS`` in
        luminance), blended by smooth weights of the teeth's distances from the lips."""
        out = np.full(3, 0.5)
        prof = self._profile(canvas, src)
        if prof is None:
            return out
        t = np.linspace(0.0, 1.0, SPLIT_SAMPLES)
        lo, hi = SPLIT_RANGE
        keep = (t >= lo) & (t <= hi)
        f = _soft_argmin(prof[keep], t[keep])
        upper = self._upper_teeth(canvas, src, prof)
        if upper is not None:
            f_up, w = upper
            f = w * f_up + (1.0 - w) * f
        out[:] = f
        return out

    def _upper_teeth(
        self, canvas: np.ndarray, src: np.ndarray, lum: np.ndarray
    ) -> tuple[float, float] | None:
        """(split, weight): the split below the first run of teeth scanning down from the
        upper inner lip, and how surely that run is the upper teeth with a cavity below
        (``UPPER_GAP``, ``UPPER_CAVITY``); None without teeth or when the run reaches the
        lower lip."""
        wh = self._profile(canvas, src, white=True)
        lo_c, hi_c = UPPER_TEETH_CONTRAST
        if wh is None or wh.max() - wh.min() <= lo_c:
            return None
        sure = float(smoothstep(np.asarray((wh.max() - wh.min() - lo_c) / (hi_c - lo_c))))
        t = np.linspace(0.0, 1.0, SPLIT_SAMPLES)
        lim = wh.min() + UPPER_TEETH_LEVEL * (wh.max() - wh.min())
        bright = wh > lim
        i0 = int(np.argmax(bright))  # the first teeth sample (there is one: max > lim)
        t0 = _crossing(t, wh, lim, i0)
        ends = np.nonzero(~bright[i0:])[0]
        if len(ends) == 0:  # the teeth reach the lower lip: not told from two rows meeting
            return None
        i1 = i0 + int(ends[0])  # the first sample below the run
        t1 = _crossing(t, wh, lim, i1)
        nxt = np.nonzero(bright[i1:])[0]  # the next run (the lower teeth), if any
        i2 = i1 + int(nxt[0]) if len(nxt) else SPLIT_SAMPLES
        f_up = max(_soft_argmin(lum[i1:i2], t[i1:i2]), t1)
        o = float(np.maximum(self._opening(src, self.sign), 0.0).mean())
        fs = max(face_size(src), 1e-9)
        g0, g1 = UPPER_GAP
        w = 1.0 - float(smoothstep(np.asarray((t0 * o / fs - g0) / (g1 - g0))))
        # and a cavity below them, not just the lower lip's edge (two rows meeting at a
        # faint line read as one run down to the lower lip's shadow)
        c0, c1 = UPPER_CAVITY
        w *= float(smoothstep(np.asarray(((1.0 - t1) * o / fs - c0) / (c1 - c0))))
        return float(np.clip(f_up, 0.0, 1.0)), w * sure

    def _profile(
        self,
        canvas: np.ndarray | None,
        src: np.ndarray,
        per_pair: bool = False,
        white: bool = False,
    ) -> np.ndarray | None:
        """(SPLIT_SAMPLES,) float64: the canvas's luminance (0..1) across the mouth, from
        the upper inner lip to the lower, averaged along its width and smoothed (with
        ``white``, its whiteness: the least of R, G, B); with ``per_pair``,
        (SPLIT_SAMPLES, 3): its whiteness around each upper/lower pair's line. None
        without a canvas or with the mouth (nearly) closed."""
        prof = self._profiles(canvas, src)
        if prof is None:
            return None
        if per_pair:
            return prof[:, 2:5]
        return prof[:, 1] if white else prof[:, 0]

    def _profiles(self, canvas: np.ndarray | None, src: np.ndarray) -> np.ndarray | None:
        """(SPLIT_SAMPLES, 5) float64: :meth:`_profile`'s luminance, whiteness and the
        three pairs' whiteness as columns, computed together (inside :meth:`vertices`, once
        per frame); None without a canvas or with the mouth (nearly) closed."""
        if canvas is None:
            return None
        memo = getattr(self, "_memo", None)
        if memo is not None and memo[0] is canvas and memo[1] is src and memo[3] is not None:
            return memo[3]
        if self._opening(src, self.sign).mean() < 4.0:
            return None
        rgb = self._samples(canvas, src)
        # the whiteness (the least channel: teeth are bright in all three, a pink tongue
        # is not), and the luminance
        lum = rgb @ [0.299, 0.587, 0.114]
        wh = rgb.min(axis=2)
        cols = [lum.mean(axis=1), wh.mean(axis=1)]
        # per pair: around each pair's line (a third of a segment each side)
        cols += [wh[:, max(0, 6 * k - 2) : 6 * k + 3].mean(1) for k in range(3)]
        prof = np.stack(cols, axis=1) / 255.0
        for _ in range(2):  # the ends repeated (np.pad's "edge", at a tenth of its cost)
            prof = np.concatenate([prof[:1], prof, prof[-1:]])
            prof = 0.25 * prof[:-2] + 0.5 * prof[1:-1] + 0.25 * prof[2:]
        memo = getattr(self, "_memo", None)
        if memo is not None and memo[0] is canvas and memo[1] is src:
            self._memo = (*memo[:3], prof)
        return prof

    def _samples(self, canvas: np.ndarray, src: np.ndarray) -> np.ndarray:
        """(SPLIT_SAMPLES, 13, 3) float64: the canvas across the mouth, bilinear, along
        each line from the upper inner lip to the lower (7 points per segment between the
        three pairs). Inside :meth:`vertices` the three profiles of one frame share them."""
        memo = getattr(self, "_memo", None)
        if memo is not None and memo[0] is canvas and memo[1] is src:
            return memo[2]
        import cv2

        t = np.linspace(0.0, 1.0, SPLIT_SAMPLES)
        up, low = src[self.upper], src[self.lower]  # (3, 2) each
        rows = up[None] + t[:, None, None] * (low - up)[None]  # (n_t, 3, 2)
        s = np.linspace(0.0, 1.0, 7)[:-1]
        pts = [
            rows[:, k][:, None] + s[None, :, None] * (rows[:, k + 1] - rows[:, k])[:, None]
            for k in range(2)
        ]
        pts = np.concatenate([*pts, rows[:, 2][:, None]], axis=1)  # (n_t, 13, 2)
        xy = pts.astype(np.float32).reshape(1, -1, 2)
        rgb = cv2.remap(canvas, xy, None, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
        rgb = rgb.reshape(len(t), -1, 3).astype(np.float64)
        if getattr(self, "_memo_on", False):
            self._memo = (canvas, src, rgb, None)
        return rgb

    def interior(self, canvas: np.ndarray | None, src: np.ndarray, f: np.ndarray) -> np.ndarray:
        """(3,) float64: per upper/lower pair, the fraction of the lower strip, from the
        split down, that stays dark (before the whiteness, the least of R, G, B, gets
        ``CAVITY_LEVEL`` of the way from the darkest so far to the whitest below the split:
        the tongue's lit surface, the lower teeth, the lower lip), less two samples: what
        the gap may reflect (0 without a profile)."""
        prof = self._profile(canvas, src, per_pair=True)
        out = np.zeros(3)
        if prof is None:
            return out
        t = np.linspace(0.0, 1.0, SPLIT_SAMPLES)
        step = t[1]
        for k in range(3):
            f0 = float(f[k])
            below = t >= f0
            v = prof[below, k]
            lim = np.minimum.accumulate(v) + CAVITY_LEVEL * (v.max() - v.min())
            over = np.nonzero(v > lim)[0]
            t_lim = 1.0
            if len(over):  # the crossing, interpolated between samples (no frame-to-frame jumps)
                i = int(over[0])
                t_lim = float(t[below][i])
                if i > 0:
                    a = (lim[i] - v[i - 1]) / max(v[i] - v[i - 1], 1e-9)
                    t_lim -= (1.0 - float(np.clip(a, 0.0, 1.0))) * step
                t_lim -= 2 * step
            out[k] = np.clip((t_lim - f0) / max(1.0 - f0, 1e-9), 0.0, 1.0)
        return out

    def vertices(
        self,
        src: np.ndarray,
        dst: np.ndarray,
        base: np.ndarray,
        canvas: np.ndarray | None = None,
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """The 21 strip vertices (3 below the upper teeth, 3 above the lower strip, 3 in
        the gap's middle, 3 where the reflection from the upper strip ends, 3 where the
        one from the lower strip ends, 3 where the upper lip's shadow on the teeth ends, 3
        where the crown a raised lip uncovers ends) in the canvas, the output and the base
        frame, each (21, 2) float64, and how far (canvas px, (3,)) the gap's middle reaches
        into the canvas's interior."""
        self._memo_on, self._memo = True, None  # the three profiles share their samples
        try:
            return self._vertices(src, dst, base, canvas)
        finally:
            self._memo_on, self._memo = False, None

    def _vertices(self, src, dst, base, canvas):
        o_c = np.maximum(self._opening(src, self.sign), 0.0)
        o_d = np.maximum(self._opening(dst, self.sign), 0.0)
        h = np.minimum(o_c, o_d)  # the strips' heights together (across the mouth), px
        f = self.split(canvas, src)
        teeth = self._crown(canvas, src, f)
        h_u = f * h
        h_l = h - h_u
        u, lo = self.upper, self.lower

        def along(p: np.ndarray, px: np.ndarray, o: np.ndarray) -> np.ndarray:
            # the points ``px`` (across the mouth) down from the upper lip, on the segment
            # between the lips (its middle where the lips touch)
            t = np.where(o > 1e-9, px / np.maximum(o, 1e-9), 0.5)[:, None]
            return p[u] + t * (p[lo] - p[u])

        def cut(p: np.ndarray, o: np.ndarray) -> np.ndarray:
            # the points a strip's height from each lip, on the segment between them
            a = along(p, h_u, o)
            b = along(p, o - h_l, o)
            return np.concatenate([a, b, 0.5 * (a + b)])

        s = cut(src, o_c)
        d = cut(dst, o_d)
        b = cut(base, o_c)  # the base frame follows the canvas's fractions
        # the upper teeth are fixed to the skull: where the upper lip rises past the
        # canvas's (its teeth's lower edge would rise with it, away from the nose), they
        # keep their place under the nose and the lip uncovers more of their crown: the
        # row UPPER_CROWN_ROW down their run continued upwards (k to e), under the lip's
        # own shadow (up to k), never a stretch; within UPPER_REVEAL_ROOM of the gap
        extra, k_px = self._reveal(src, dst, s[0:3], d[0:3], o_c, o_d, h, h_u, teeth)
        d[0:3] = along(dst, h_u + extra, o_d)
        d[6:9] = 0.5 * (d[0:3] + d[3:6])
        o_g = o_d - extra  # the output's opening the gap is drawn over
        # the gap samples the canvas's dark interior below the split (before the tongue's
        # lit surface, the lower teeth, the lower lip: interior), reflected: it runs from
        # the split line down into it and back, so it has the frame's own texture and
        # colour and meets both strips without a step. Each reflection is drawn over at
        # most CAVITY_STRETCH[1] times its canvas depth (vertices pa, pb); between them the
        # gap is the cavity colour (cavity_weight), not a few canvas rows repeated
        r = np.minimum(self.reflection(o_c, o_g, f), self.interior(canvas, src, f))
        s[6:9] = s[3:6] + r[:, None] * (src[lo] - s[3:6])
        depth = r * (1.0 - f) * np.minimum(o_c, o_d)  # canvas px
        half = 0.5 * np.maximum(o_g - o_c, 0.0)
        # (one reach across the mouth, from the pairs' least depth: the cavity's edge runs
        # along the lips, where the pairs' own reaches drew it as a zigzag; at least
        # CAVITY_RAMP of the face size, over which the cavity colour fades in)
        fs = max(face_size(src), 1e-9)
        reach_px = max(CAVITY_STRETCH[1] * float(depth.min()), CAVITY_RAMP * fs)
        reach = np.clip(reach_px / np.maximum(half, 1e-9), 0.0, 1.0)
        reach = np.where(half > 1e-9, reach, 1.0)[:, None]
        k_s = along(src, k_px, o_c)
        k_d = along(dst, k_px, o_d)
        k_b = along(base, k_px, o_c)
        s = np.concatenate([s, s[6:9], s[6:9], k_s, k_s])
        d = np.concatenate(
            [
                d,
                d[0:3] + reach * (d[6:9] - d[0:3]),
                d[3:6] + reach * (d[6:9] - d[3:6]),
                k_d,
                along(dst, k_px + extra, o_d),
            ]
        )
        b = np.concatenate([b, b[6:9], b[6:9], k_b, k_b])
        return s, d, b, depth

    def _crown(
        self, canvas: np.ndarray | None, src: np.ndarray, f: np.ndarray
    ) -> tuple[float, float] | None:
        """(weight, row): how surely the canvas's upper strip (above the split ``f``) holds
        the upper teeth hanging from the lip, and the row their crown continues
        (:meth:`_crown_row`, a fraction of the way from the upper lip to the lower); None
        without teeth. The teeth are the whitest across the mouth (the least of R, G, B;
        from ``UPPER_TEETH_LEVEL`` of the way from the darkest), start within
        ``UPPER_GAP`` of the face size under the lip, and the weight fades in with their
        contrast (``UPPER_CROWN_CONTRAST``)."""
        wh = self._profile(canvas, src, white=True)
        if wh is None:
            return None
        c0, c1 = UPPER_CROWN_CONTRAST
        rel = (wh.max() - wh.min()) / max(float(wh.max()), 1e-9)
        w = float(smoothstep(np.asarray((rel - c0) / (c1 - c0))))
        t = np.linspace(0.0, 1.0, SPLIT_SAMPLES)
        f_mean = float(f.mean())
        lim = wh.min() + UPPER_TEETH_LEVEL * (wh.max() - wh.min())
        bright = (wh > lim) & (t < f_mean)
        if w <= 0.0 or not bright.any():
            return None
        i0 = int(np.argmax(bright))
        t0 = min(_crossing(t, wh, lim, i0), f_mean)
        o = float(np.maximum(self._opening(src, self.sign), 0.0).mean())
        fs = max(face_size(src), 1e-9)
        g0, g1 = UPPER_GAP
        w *= 1.0 - float(smoothstep(np.asarray((t0 * o / fs - g0) / (g1 - g0))))
        return w, self._crown_row(canvas, src, f_mean)

    def _crown_row(self, canvas: np.ndarray, src: np.ndarray, f: float) -> float:
        """The row of the upper teeth (a fraction of the way down the mouth) that a crown
        uncovered above them continues: of the rows within ``UPPER_CROWN_ROW`` of the way
        from the upper lip to the split ``f``, sampled along the mouth at 1 px,
        the one that is bright (its median whiteness the rows' highest: teeth, not the dark
        below them) and even (its brightest part standing least above its median: a
        catch-light on a tooth continued upwards is a streak), nearest the range's middle
        among rows alike (``UPPER_CROWN_CENTRE``), as a soft minimum
        (``UPPER_CROWN_SOFTNESS``) so the row moves smoothly between frames."""
        import cv2

        lo, hi = UPPER_CROWN_ROW
        u = np.linspace(0.0, 1.0, 9)
        rows = (lo + u * (hi - lo)) * f
        up, low = src[self.upper], src[self.lower]
        p = up[None] + rows[:, None, None] * (low - up)[None]  # (9, 3, 2)
        width = float(np.linalg.norm(p[0, 2] - p[0, 0]))
        n = int(np.clip(np.ceil(width), 8, 1024))
        s = np.linspace(0.0, 2.0, n)
        k = np.minimum(s.astype(int), 1)
        frac = (s - k)[None, :, None]
        pts = p[:, k] + frac * (p[:, k + 1] - p[:, k])  # (9, n, 2), along each row
        xy = pts.astype(np.float32).reshape(1, -1, 2)
        rgb = cv2.remap(canvas, xy, None, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
        wh = rgb.reshape(len(rows), n, 3).min(axis=2).astype(np.float64)
        m = max(1, n // 10)  # the middle 80% along the mouth (the corners are lip)
        wh = wh[:, m:-m]
        wh.sort(axis=1)
        m_ = wh.shape[1]
        med = wh[:, m_ // 2]
        score = (wh[:, min(m_ - 1, int(0.98 * m_))] - med) + (med.max() - med)
        score = score + UPPER_CROWN_CENTRE * np.abs(u - 0.5)  # ties: the range's middle
        return _soft_argmin(score, rows, UPPER_CROWN_SOFTNESS)

    def _reveal(self, src, dst, a_src, a_dst, o_c, o_d, h, h_u, teeth):
        """(extra, k): per pair, how far (px across the mouth) the upper teeth come down
        from under the drawn upper lip past the canvas's strip, held to the skull, and how
        far below the lip the crown's continued row starts (the lip's shadow above it)."""
        zero = np.zeros(3)
        if teeth is None or len(self.skull) < 3:
            return zero, zero
        w, row = teeth
        # the crown's row, and the lip's shadow above it, inside the upper strip
        k_px = np.minimum(row * o_c, h_u)
        held = _similarity(src[self.skull], dst[self.skull])(a_src)
        n = self._normal(dst, self.sign)
        extra = (held - a_dst) @ n  # how far below the lip-carried strip the skull puts it
        room = UPPER_REVEAL_ROOM * np.maximum(o_d - h, 0.0)
        crown = UPPER_CROWN_MAX * h_u  # (then the gum would show)
        return w * np.clip(extra, 0.0, np.minimum(room, crown)), k_px

    def gap_half(self, d: np.ndarray, dst: np.ndarray) -> np.ndarray:
        """(3,) float64: half the height per pair (output px, across the mouth) of the gap
        the strip vertices ``d`` (:meth:`vertices`) leave between the rows."""
        n = self._normal(dst, self.sign)
        return 0.5 * np.maximum((d[3:6] - d[0:3]) @ n, 0.0)

    def reflection(self, o_c: np.ndarray, o_d: np.ndarray, f: np.ndarray) -> np.ndarray:
        """(3,) float64: how far into the canvas's lower strip the gap's middle samples, as a
        fraction of that strip (0 where the output does not open wider than the canvas)."""
        o_c = np.maximum(o_c, 0.0)
        h = np.minimum(o_c, np.maximum(o_d, 0.0))
        h_l = (1.0 - f) * h
        gap = np.maximum(o_d - h, 0.0)
        depth = np.minimum(0.5 * gap, REFLECT_DEPTH * h_l)
        return np.where(h_l > 1e-9, depth / np.maximum(h_l, 1e-9), 0.0)

    def half_gap(self, src: np.ndarray, dst: np.ndarray) -> np.ndarray:
        """(3,) float64: half the gap's height per pair (output px): how far the output
        opens wider than the canvas, halved (0 where it does not)."""
        o_c = np.maximum(self._opening(src, self.sign), 0.0)
        o_d = np.maximum(self._opening(dst, self.sign), 0.0)
        return 0.5 * np.maximum(o_d - o_c, 0.0)

    @staticmethod
    def cavity_weight(
        depth: np.ndarray, scale: float, half_gap: np.ndarray | None = None
    ) -> np.ndarray:
        """(3,) float64: the cavity colour's weight at the gap's middle vertices for the
        reflection's ``depth`` into the canvas (px): 1 below a pixel (a closed mouth in the
        canvas has no interior to show), 0 from ``CAVITY_DEPTH * scale`` px on; and, with
        the gap's ``half_gap`` (output px), at least the weight of the reflection's stretch
        ``half_gap / depth`` (0 up to ``CAVITY_STRETCH[0]``, 1 from ``CAVITY_STRETCH[1]``:
        a few canvas rows drawn over many output rows are streaks)."""
        depth = np.asarray(depth, np.float64)
        keep = smoothstep((depth - 1.0) / max(CAVITY_DEPTH * scale, 1e-9))
        if half_gap is not None:
            stretch = np.asarray(half_gap, np.float64) / np.maximum(depth, 1e-9)
            lo, hi = CAVITY_STRETCH
            keep = keep * (1.0 - smoothstep((stretch - lo) / (hi - lo)))
        return 1.0 - keep


def cavity_colour(
    canvas: np.ndarray, canvas_points: np.ndarray, strips: MouthStrips, fallback: np.ndarray
) -> np.ndarray:
    """(3,) float64 in [0, 1]: the colour of the oral cavity, the mean of the darkest
    quarter of the canvas's pixels inside its inner-lip polygon (``fallback`` when it holds
    fewer than ``MIN_CAVITY_PIXELS``)."""
    import cv2

    c0, c4 = strips.corners
    poly = canvas_points[[c0, *strips.upper.tolist(), c4, *strips.lower[::-1].tolist()]]
    x0, y0 = np.floor(poly.min(0)).astype(int)
    x1, y1 = np.ceil(poly.max(0)).astype(int) + 1
    h, w = canvas.shape[:2]
    x0, y0, x1, y1 = max(x0, 0), max(y0, 0), min(x1, w), min(y1, h)
    if x1 - x0 < 2 or y1 - y0 < 2:
        return np.asarray(fallback, np.float64)
    mask = np.zeros((y1 - y0, x1 - x0), np.uint8)
    cv2.fillPoly(mask, [np.round((poly - [x0, y0]) * 16).astype(np.int32)], 1, shift=4)
    px = canvas[y0:y1, x0:x1][mask.astype(bool)]
    if len(px) < MIN_CAVITY_PIXELS:
        return np.asarray(fallback, np.float64)
    lum = px.astype(np.float64) @ [0.299, 0.587, 0.114]
    k = max(1, len(px) // 4)
    dark = px[np.argpartition(lum, k - 1)[:k]]
    return dark.mean(0) / 255.0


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
