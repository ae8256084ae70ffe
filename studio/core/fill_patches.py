"""The labelled frames' own pixels for what a frame lacks: eye and inner-mouth patches.

Where the video render (:mod:`studio.core.render_video`) opens an eye wider than the
frame's, the frame has no pixels for the opened eye: the model's appearance there is the
PCA of twenty frames at the base frame's resolution (an eye a few texels high), so a blink
opened by a gain showed a blurred iris. A model therefore keeps, for each labelled frame,
the frame's own pixels of each eye and of the inner mouth, *shape-normalised* (warped from
the frame's labels to the base frame's mean shape, piecewise affine) at ``scale`` texels
per base texel, so at about the labelled frames' native resolution (:class:`FillPatches`,
built by :func:`build_fill_patches`, stored in the model file as uint8).

At render time (:class:`PatchFill`) the fill texture of a stretched eye is the patch of the
labelled frame whose eye shape is nearest the manipulated one among the frames whose eye is
open about as wide, the sharpest of near-ties (:func:`nearest_patches`), colour-matched to
the frame by a gain and an offset per channel that give the patch's ring (the box's texels
around the region: lids and skin) the mean and the spread of the output's ring
(:func:`ring_match`). Because the patch is stored in the base frame, the renderers' own
piecewise-affine mapping from the output pixel to the base frame warps it to the
manipulated eye shape; the fill weight of the renderers blends it in.

Patch texel coordinates: texel ``(i, j)`` of a region's patch has its centre at base-frame
position ``x0 + (i + 0.5) / scale - 0.5`` (and likewise for y), ``(x0, y0)`` the box's
first base texel: the pixel-centre convention of ``cv2.resize``, so a base-frame position
``b`` is patch position ``(b - x0 + 0.5) * scale - 0.5``.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np

from studio.core.model import level_image, scale_points
from studio.core.shape import apply_similarity, fit_similarity
from studio.core.template import Template, face_size
from studio.core.warp import BaseFrame

FILL_PATCH_REGIONS = ("right_eye", "left_eye", "mouth_inner")
"""The template point groups whose interiors get patches (those the template has)."""

BOX_MARGIN = 0.3
"""A region's box reaches this fraction of its larger side beyond its points, each side:
the ring the colour match is measured over (lids, the skin around the lips)."""

MAX_SCALE = 6
"""Patch texels per base texel at most (a 1080p face of 500 px on a 128-texel base is 4)."""

OPEN_FRACTION = (0.8, 0.95)
"""A labelled frame fills a region when its region (aligned to the base frame) is at least
about as large as the manipulated one: its eligibility rises (smoothstep) from 0 at
``OPEN_FRACTION[0]`` of the target's area to 1 at ``OPEN_FRACTION[1]``, so an eye is filled
from an eye open about as wide, never stretched from a closed one, and a frame fades out
of the choice as the target opens past it instead of dropping out (when no frame is open
as wide, the areas count relative to the widest)."""

NEAREST_SOFTNESS = 0.005
"""The candidates are weighted ``eligibility * exp(-d / NEAREST_SOFTNESS + prior)``
(``d``: shape distance in units of the region's width): the nearest dominates, and the
choice fades instead of popping as the shape moves from one labelled frame to another."""

SHARPNESS_PRIOR = 2.0
"""Each labelled frame's log-weight gets this times its region's fine-detail energy over
the sharpest frame's (:func:`patch_sharpness`). Open eyes differ in shape by less than
``NEAREST_SOFTNESS`` (speaker-e's three nearest to a blink opened at gain 0.5: within 0.005
of the eye's width), so shape alone blended three eyes of different gaze into a doubled,
softer one (0.49 of an open eye's detail against 0.52 from the nearest alone); the
prior picks the sharpest of those near-ties, the same one from frame to frame."""

ELIGIBILITY_POWER = 4.0
"""The eligibility enters the weight to this power, so neither the distance nor the
sharpness prior lets a frame less open than the target (eligibility 0.3 at 0.85 of its
area: weight 0.008) win over one open as wide: a half-shut eye's lash line is sharp too
(speaker-a's opened blinks kept 0.275 of an open eye's detail with the power 1, against
0.336 from the nearest open eye alone)."""

MAX_BLEND = 2
"""At most this many labelled frames are blended (the heaviest; weights under 1e-3 drop)."""

GAIN_RANGE = (0.8, 1.25)
"""The colour match's gain (ring spread over ring spread) is kept in this range."""


@dataclass
class FillPatches:
    """The labelled frames' region patches of a model (see the module docstring).

    Attributes
    ----------
    scale : int
        Patch texels per base texel.
    names : tuple of str
        The regions (template point groups), in the order of ``boxes`` and ``patches``.
    boxes : (n_regions, 4) int64
        Each region's box in base texels: x0, y0, x1, y1 (exclusive ends).
    patches : tuple of (n_train, (y1 - y0) * scale, (x1 - x0) * scale, 3) uint8
        Each labelled frame's pixels of each box, shape-normalised (0 outside the mesh).
    shapes : (n_train, n_points, 2) float64
        The labelled frames' landmarks, in their images.
    """

    scale: int
    names: tuple[str, ...]
    boxes: np.ndarray
    patches: tuple[np.ndarray, ...] = field(repr=False)
    shapes: np.ndarray = field(repr=False)

    @property
    def n_train(self) -> int:
        return len(self.shapes)

    def index(self, name: str) -> int | None:
        return self.names.index(name) if name in self.names else None


def region_box(base: BaseFrame, points: np.ndarray) -> tuple[int, int, int, int]:
    """(x0, y0, x1, y1) base texels: the box of ``points`` (base frame) with ``BOX_MARGIN``,
    inside the base frame."""
    lo = points.min(0)
    hi = points.max(0)
    m = BOX_MARGIN * float((hi - lo).max())
    h, w = base.shape
    x0 = max(0, int(np.floor(lo[0] - m)))
    y0 = max(0, int(np.floor(lo[1] - m)))
    x1 = min(w, int(np.ceil(hi[0] + m)) + 1)
    y1 = min(h, int(np.ceil(hi[1] + m)) + 1)
    return x0, y0, x1, y1


def patch_frame(base: BaseFrame, box: Sequence[int], scale: int) -> BaseFrame:
    """The base frame's mesh in a region's patch: ``box`` of the base frame at ``scale``."""
    x0, y0, x1, y1 = (int(v) for v in box)
    pts = (np.asarray(base.base_points, np.float64) - [x0, y0] + 0.5) * scale - 0.5
    return BaseFrame.build(pts, base.triangles, ((y1 - y0) * scale, (x1 - x0) * scale))


def default_scale(shapes: Sequence[np.ndarray], base: BaseFrame) -> int:
    """Patch texels per base texel: the labelled faces' median size over the base face's,
    rounded, 1 to ``MAX_SCALE``."""
    fs = float(np.median([face_size(np.asarray(s)) for s in shapes]))
    r = fs / max(face_size(base.base_points), 1e-9)
    return int(np.clip(np.round(r), 1, MAX_SCALE))


def build_fill_patches(
    images: Sequence[np.ndarray],
    shapes: Sequence[np.ndarray],
    base: BaseFrame,
    template: Template,
    scale: int | None = None,
) -> FillPatches | None:
    """Each labelled frame's eye and inner-mouth pixels, shape-normalised (see the module
    docstring); None when the template has none of ``FILL_PATCH_REGIONS``.

    Parameters
    ----------
    images : (h, w, 3) uint8 RGB (or (h, w) grey) labelled frames
    shapes : (n_points, 2) float64 landmarks, one per image
    base : the model's render base frame
    template : the template (its point groups name the regions)
    scale : patch texels per base texel (default :func:`default_scale`)
    """
    groups = getattr(template, "groups", None) or {}
    names = [g for g in FILL_PATCH_REGIONS if g in groups and len(groups[g]) >= 3]
    if not names:
        return None
    k = default_scale(shapes, base) if scale is None else int(scale)
    if k < 1:
        raise ValueError(f"scale must be >= 1, got {scale}")
    boxes = [region_box(base, base.base_points[np.asarray(groups[g])]) for g in names]
    frames = [patch_frame(base, b, k) for b in boxes]
    target = face_size(base.base_points) * k
    out = [np.zeros((len(images), *f.shape, 3), np.uint8) for f in frames]
    for i, (img, pts) in enumerate(zip(images, shapes)):
        img = np.asarray(img)
        if img.ndim == 2:
            img = np.repeat(img[..., None], 3, axis=2)
        pts = np.asarray(pts, np.float64)
        # sharper than the labelled frame would only interpolate; coarser is anti-aliased
        small, f = level_image(img, face_size(pts), target)
        p = scale_points(pts, f)
        small = small.astype(np.float32) if small.dtype != np.float32 else small
        for r, frame in enumerate(frames):
            v = frame.warp(small, p)
            if img.dtype != np.uint8:  # float images are in [0, 1]
                v = v * 255.0
            out[r][i] = frame.to_image(np.clip(np.floor(v + 0.5), 0, 255).astype(np.uint8))
    return FillPatches(
        scale=k,
        names=tuple(names),
        boxes=np.asarray(boxes, np.int64),
        patches=tuple(out),
        shapes=np.stack([np.asarray(s, np.float64) for s in shapes]),
    )


# ------------------------------------------------------------------- choosing a patch
def _polygon_areas(p: np.ndarray) -> np.ndarray:
    """(...,) the areas of polygons (..., k, 2) (shoelace)."""
    x, y = p[..., 0], p[..., 1]
    return 0.5 * np.abs(
        (x * np.roll(y, -1, axis=-1)).sum(-1) - (y * np.roll(x, -1, axis=-1)).sum(-1)
    )


def stable_points(template: Template) -> np.ndarray:
    """Indices of the points that align a face to the base frame for comparing regions: all
    but the jaw and the mouth (they move with speech), or all when the template has no
    such groups."""
    groups = getattr(template, "groups", None) or {}
    moving = set()
    for g in ("jaw", "mouth_outer", "mouth_inner"):
        moving.update(int(v) for v in groups.get(g, []))
    keep = [i for i in range(template.n_points) if i not in moving]
    return np.asarray(keep if len(keep) >= 3 else range(template.n_points), np.int64)


def aligned(points: np.ndarray, base_points: np.ndarray, stable: np.ndarray) -> np.ndarray:
    """``points`` mapped into the base frame by the similarity fitted on ``stable``."""
    q = fit_similarity(points[stable], base_points[stable])
    return apply_similarity(q, points)


def region_descriptor(points: np.ndarray, idx: np.ndarray) -> tuple[np.ndarray, float, float]:
    """A region's shape for the nearest-shape choice: its (aligned) points less their
    centroid, its area and its width (the largest extent)."""
    p = np.asarray(points, np.float64)[idx]
    width = max(float((p.max(0) - p.min(0)).max()), 1e-9)
    return p - p.mean(0), float(_polygon_areas(p)), width


def nearest_patches(
    target: np.ndarray,
    candidates: np.ndarray,
    idx: np.ndarray,
    prior: np.ndarray | None = None,
) -> list[tuple[int, float]]:
    """The labelled frames to fill a region from, with their weights (summing to 1),
    heaviest first.

    Parameters
    ----------
    target : (n_points, 2) float64, the manipulated shape aligned to the base frame
    candidates : (n_train, n_points, 2) float64, the labelled shapes aligned likewise
    idx : the region's point indices
    prior : (n_train,) float64, optional, added to each candidate's log-weight

    Each candidate's weight is its eligibility (its region's area over the target's,
    through ``OPEN_FRACTION``; relative to the widest candidate when none is as wide as the
    target) to the power ``ELIGIBILITY_POWER`` times ``exp(-d / NEAREST_SOFTNESS + prior)``,
    ``d`` the root mean square distance between the region's points less their centroid,
    over the target region's width; the
    ``MAX_BLEND`` heaviest are kept. The weights are continuous in the target shape except
    where a frame leaves the heaviest ``MAX_BLEND``.
    """
    t, t_area, width = region_descriptor(target, idx)
    c = np.asarray(candidates, np.float64)[:, idx]  # (n, k, 2)
    areas = _polygon_areas(c)
    c = c - c.mean(axis=1, keepdims=True)
    dist = np.sqrt(((c - t[None]) ** 2).sum(-1).mean(-1)) / width
    ratio = areas / max(t_area, 1e-12)
    ratio = ratio / min(1.0, max(float(ratio.max()), 1e-12))  # none as wide: the widest is 1
    lo, hi = OPEN_FRACTION
    e = np.clip((ratio - lo) / (hi - lo), 0.0, 1.0)
    e = e * e * (3.0 - 2.0 * e)
    if not (e > 0).any():  # every candidate's region collapsed: by distance alone
        e = np.ones_like(e)
    # log-weights, shifted so the heaviest is exp(0): no underflow however far the frames
    with np.errstate(divide="ignore"):
        logw = ELIGIBILITY_POWER * np.log(e) - dist / NEAREST_SOFTNESS
    if prior is not None:
        logw = logw + np.asarray(prior, np.float64)
    logw -= logw.max()
    w = np.exp(logw)
    order = np.argsort(-w, kind="stable")[:MAX_BLEND]
    w = w[order] / w[order].sum()
    keep = w > 1e-3
    order, w = order[keep], w[keep] / w[keep].sum()
    return [(int(j), float(v)) for j, v in zip(order, w)]


def patch_sharpness(patches: np.ndarray, frame: BaseFrame, idx: np.ndarray) -> np.ndarray:
    """(n_train,) float64: each patch's fine-detail energy (the mean square of the
    difference of Gaussians at 1 and 2 texels of its grey image) inside the region's
    polygon (the base shape's ``idx`` points in the patch ``frame``)."""
    import cv2

    m = np.zeros(frame.shape, np.uint8)
    poly = np.round(frame.base_points[idx] * 16).astype(np.int32)
    cv2.fillPoly(m, [poly], 1, shift=4)
    inside = m.astype(bool)
    if not inside.any():
        return np.zeros(len(patches))
    out = []
    for p in patches:
        g = cv2.cvtColor(np.ascontiguousarray(p), cv2.COLOR_RGB2GRAY).astype(np.float32)
        band = cv2.GaussianBlur(g, (0, 0), 1.0) - cv2.GaussianBlur(g, (0, 0), 2.0)
        out.append(float(np.mean(band[inside] ** 2)))
    return np.asarray(out)


def ring_match(patch_ring: np.ndarray, frame_ring: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Per channel gain and offset taking ``patch_ring`` (m, 3) to ``frame_ring`` (m, 3):
    the gain is the ratio of their standard deviations (kept in ``GAIN_RANGE``; 1 where the
    patch's ring is flat), the offset matches the means: ``frame ~ gain * patch + offset``."""
    mp, mf = patch_ring.mean(0), frame_ring.mean(0)
    sp, sf = patch_ring.std(0), frame_ring.std(0)
    flat = sp < 1e-3
    g = np.where(flat, 1.0, np.clip(sf / np.where(flat, 1.0, sp), *GAIN_RANGE))
    return g, mf - g * mp


# ------------------------------------------------------------------- the fill texture
@dataclass(frozen=True)
class FillTexture:
    """The texture the renderers blend in where the fill weight is on.

    Attributes
    ----------
    image : (h, w, 3) float32 in [0, 1]
    origin : (2,) float64, the base texel (x, y) of the texture's first texel's box
    scale : float, texture texels per base texel

    A base-frame position ``b`` is texture position ``(b - origin + 0.5) * scale - 0.5``
    (the model's own appearance at the base frame's resolution: origin 0, scale 1).
    """

    image: np.ndarray
    origin: np.ndarray
    scale: float

    def coords(self, bx: np.ndarray, by: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        s = float(self.scale)
        return (bx - self.origin[0] + 0.5) * s - 0.5, (by - self.origin[1] + 0.5) * s - 0.5


class PatchFill:
    """Per frame, the fill texture of the stretched regions from the labelled frames'
    patches (see the module docstring), for the video renderers.

    Parameters
    ----------
    model : AAM
        Its ``fill_patches`` (None: :attr:`active` is False and the renderers use the
        model's own appearance as before).
    regions : sequence of str
        The names of the fill regions the renderer weighs (``RingMesh.region_names``);
        those with a patch are filled from it, the others from the model's appearance.
    """

    def __init__(self, model, regions: Sequence[str]):
        fp = getattr(model, "fill_patches", None)
        self.regions = list(regions)
        self.use = [fp is not None and fp.index(r) is not None for r in self.regions]
        self.active = any(self.use)
        if not self.active:
            return
        base = model.base
        bp = np.asarray(base.base_points, np.float64)
        groups = model.template.groups
        self.scale = int(fp.scale)
        self.stable = stable_points(model.template)
        self.base_points = bp
        self.candidates = np.stack([aligned(s, bp, self.stable) for s in fp.shapes])
        # the texture covers every fill region (those without a patch show the model's)
        boxes = np.asarray(
            [
                fp.boxes[fp.index(r)] if u else region_box(base, bp[np.asarray(groups[r])])
                for r, u in zip(self.regions, self.use)
            ]
        )
        self.union = np.array(
            [boxes[:, 0].min(), boxes[:, 1].min(), boxes[:, 2].max(), boxes[:, 3].max()]
        )
        ux0, uy0, ux1, uy1 = (int(v) for v in self.union)
        k = self.scale
        self.shape = ((uy1 - uy0) * k, (ux1 - ux0) * k)
        self.parts = {}
        tri_of = base.tri_index
        for r, u in zip(self.regions, self.use):
            if not u:
                continue
            j = fp.index(r)
            x0, y0, x1, y1 = (int(v) for v in fp.boxes[j])
            idx = np.asarray(groups[r], np.int64)
            patches = fp.patches[j].astype(np.float32) * np.float32(1.0 / 255.0)
            # the ring: masked base texels of the box outside the region's own triangles
            inner = np.isin(base.triangles, idx).all(axis=1)
            rows, cols = base.pixels[:, 0], base.pixels[:, 1]
            ring = (cols >= x0) & (cols < x1) & (rows >= y0) & (rows < y1) & ~inner[tri_of]
            ring_px = np.nonzero(ring)[0]
            qx = (cols[ring_px] - x0 + 0.5) * k - 0.5
            qy = (rows[ring_px] - y0 + 0.5) * k - 0.5
            from studio.core.render_video import sample_bilinear

            patch_ring = np.stack([sample_bilinear(p, qx, qy) for p in patches])
            sharp = patch_sharpness(fp.patches[j], patch_frame(base, fp.boxes[j], k), idx)
            prior = SHARPNESS_PRIOR * sharp / max(float(sharp.max()), 1e-12)
            self.parts[r] = {
                "idx": idx,
                "box": (x0, y0, x1, y1),
                "patches": patches,
                "ring_vertices": base.pixel_vertices[ring_px],
                "ring_bary": base.bary[ring_px],
                "ring_rc": base.pixels[ring_px],
                "patch_ring": patch_ring,
                "prior": prior,
            }

    def __call__(
        self,
        canvas: np.ndarray,
        canvas_points: np.ndarray,
        out_points: np.ndarray,
        on: Sequence[bool],
        delta: np.ndarray,
        model_fill: np.ndarray | None,
    ) -> FillTexture:
        """The fill texture for one frame.

        Parameters
        ----------
        canvas : (H, W, 3) uint8, the frame
        canvas_points, out_points : (n_points, 2) float64, the tracked and manipulated shapes
        on : per region of ``regions``, whether its fill weight is on anywhere
        delta : (hb, wb, 3) float32, the appearance change (added to the frame's ring)
        model_fill : (hb, wb, 3) float32, the model's own appearance, or None
        """
        import cv2

        from studio.core.render_video import sample_bilinear

        ux0, uy0, ux1, uy1 = (int(v) for v in self.union)
        k = self.scale
        if model_fill is not None:  # resize's pixel centres are the patches' convention
            crop = np.ascontiguousarray(model_fill[uy0:uy1, ux0:ux1], np.float32)
            img = cv2.resize(crop, None, fx=k, fy=k, interpolation=cv2.INTER_LINEAR)
            img = img.reshape(*self.shape, -1)
            if img.shape[-1] == 1:
                img = np.repeat(img, 3, axis=-1)
        else:
            img = np.zeros((*self.shape, 3), np.float32)
        img = np.ascontiguousarray(img, np.float32)
        target = None
        for r, u, flag in zip(self.regions, self.use, on):
            if not (u and flag):
                continue
            if target is None:
                target = aligned(np.asarray(out_points, np.float64), self.base_points, self.stable)
            part = self.parts[r]
            choice = nearest_patches(target, self.candidates, part["idx"], part["prior"])
            patch = sum(w * part["patches"][j] for j, w in choice)
            p_ring = sum(w * part["patch_ring"][j] for j, w in choice)
            # the output's ring: the frame at the tracked shape, plus the appearance change
            corners = np.asarray(canvas_points, np.float64)[part["ring_vertices"]]
            xy = np.einsum("mk,mkd->md", part["ring_bary"], corners)
            f_ring = sample_bilinear(canvas, xy[:, 0], xy[:, 1]) * np.float32(1.0 / 255.0)
            rc = part["ring_rc"]
            d = delta[rc[:, 0], rc[:, 1]]
            f_ring = f_ring + (d if d.shape[-1] == 3 else np.repeat(d, 3, axis=-1))
            g, o = ring_match(p_ring, f_ring)
            x0, y0, x1, y1 = part["box"]
            sl = (slice((y0 - uy0) * k, (y1 - uy0) * k), slice((x0 - ux0) * k, (x1 - ux0) * k))
            img[sl] = np.clip(patch * g.astype(np.float32) + o.astype(np.float32), 0.0, 1.0)
        return FillTexture(image=img, origin=np.array([ux0, uy0], np.float64), scale=float(k))
