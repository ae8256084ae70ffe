"""The Active Appearance Model as plain data: shape model, base frame, appearance models.

``AAM`` holds
- the template it was built on,
- the shape model ``s = N(s0 + S p; q)`` (:mod:`studio.core.shape`),
- the colour appearance model ``A = A0 + sum A_i lambda_i`` in the render base frame, either
  one PCA over the whole face or one per segment (skin, eyes, nose, inner mouth; paper
  sec. 3.1.2), used for rendering and manipulation,
- grey appearance models at one or more fitting resolutions (coarse to fine), used by the
  fitter,
- the training data's parameters (for limits and for the mapping between models).

Every parameter in the public API is in units of the training standard deviation.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import TYPE_CHECKING

import cv2
import numpy as np

from studio.core.pca import PCA
from studio.core.shape import ShapeModel
from studio.core.template import Template
from studio.core.warp import BaseFrame

if TYPE_CHECKING:  # pragma: no cover
    from studio.core.fill_patches import FillPatches


@dataclass
class SegmentAppearance:
    """One segment's appearance PCA over a subset of the base frame's masked pixels.

    pixel_index : (m_s,) int, indices into the base frame's masked pixels
    pca : PCA over (m_s * channels,) vectors (pixel-major, channel-minor)
    """

    name: str
    pixel_index: np.ndarray
    pca: PCA


@dataclass
class AppearanceModel:
    """Appearance in a base frame: one or several segments, ``channels`` 1 (grey) or 3 (RGB).

    Parameters of a multi-segment model are the segments' parameters concatenated in
    segment order (``mode_slices`` says where each segment's are).

    ``blend_px`` > 0 (multi-segment models only) cross-fades the segments' deviations from
    the mean over a band of ``2 * blend_px`` base-frame pixels centred on each border
    between segments, so independently reconstructed segments meet without a step (a
    seam). It changes synthesis only (:meth:`instance`, :meth:`synthesis_basis`), never
    projection: each segment's parameters are still its own PCA's projection of its own
    pixels (:meth:`project`, :meth:`basis`). See :func:`segment_blend_weights`.
    """

    base: BaseFrame
    channels: int
    segments: list[SegmentAppearance]
    blend_px: float = 0.0

    @property
    def n_modes(self) -> int:
        return sum(s.pca.n_modes for s in self.segments)

    @property
    def segment_names(self) -> tuple[str, ...]:
        return tuple(s.name for s in self.segments)

    @property
    def mode_slices(self) -> dict[str, slice]:
        out, i = {}, 0
        for s in self.segments:
            out[s.name] = slice(i, i + s.pca.n_modes)
            i += s.pca.n_modes
        return out

    @property
    def sd(self) -> np.ndarray:
        return np.concatenate([s.pca.sd for s in self.segments]) if self.segments else np.zeros(0)

    @property
    def mean(self) -> np.ndarray:
        """(m, channels) float64 mean appearance A0."""
        return self.instance(None)

    @property
    def blended(self) -> bool:
        """True when synthesis cross-fades segment borders (see the class docstring)."""
        return self.blend_px > 0 and len(self.segments) > 1

    def instance(self, params: np.ndarray | None = None) -> np.ndarray:
        """Appearance values for ``params`` (n_modes,) in sd: (m, channels) float64."""
        m = self.base.n_pixels
        out = np.zeros((m, self.channels))
        p = None if params is None else np.asarray(params, dtype=np.float64)
        for s, sl in zip(self.segments, self.mode_slices.values()):
            if p is None or s.pca.n_modes == 0 or self.blended:
                v = s.pca.mean
            else:
                v = s.pca.reconstruct_sd(p[sl])
            out[s.pixel_index] = v.reshape(-1, self.channels)
        if self.blended and p is not None and self.n_modes:
            out += ((p * self.sd) @ self.synthesis_basis()).reshape(m, self.channels)
        return out

    def synthesis_basis(self) -> np.ndarray:
        """(n_modes, m * channels): what one unit (in data units, not sd) of each mode adds
        to :meth:`instance`. The orthonormal :meth:`basis` itself, except for a blended
        multi-segment model, whose modes are cross-faded into the neighbouring segments
        (cached; :func:`blended_basis`)."""
        if not self.blended:
            return self.basis()
        key = (float(self.blend_px), self.n_modes, id(self.segments))
        cache = getattr(self, "_synthesis_cache", None)
        if cache is None or cache[0] != key:
            cache = (key, blended_basis(self))
            object.__setattr__(self, "_synthesis_cache", cache)
        return cache[1]

    def project(self, values: np.ndarray) -> np.ndarray:
        """(m, channels) or (m,) appearance values to parameters in sd."""
        v = np.asarray(values, dtype=np.float64).reshape(self.base.n_pixels, self.channels)
        parts = [s.pca.project_sd(v[s.pixel_index].reshape(-1)) for s in self.segments]
        return np.concatenate(parts) if parts else np.zeros(0)

    def image(self, params: np.ndarray | None = None, fill: float = 0.0) -> np.ndarray:
        """The appearance as a base-frame image (h, w, channels) float32."""
        return self.base.to_image(self.instance(params).astype(np.float32), fill)

    def basis(self) -> np.ndarray:
        """(n_modes, m * channels) the orthonormal appearance basis over all masked pixels
        (block-structured for a multi-segment model: segments own disjoint pixels, so the
        combined basis is still orthonormal)."""
        m, c = self.base.n_pixels, self.channels
        out = np.zeros((self.n_modes, m * c))
        for s, sl in zip(self.segments, self.mode_slices.values()):
            cols = (s.pixel_index[:, None] * c + np.arange(c)).reshape(-1)
            out[sl.start : sl.stop, cols] = s.pca.components
        return out


def segment_blend_weights(
    base: BaseFrame, pixel_sets: list[np.ndarray], blend_px: float
) -> np.ndarray:
    """(n_segments, m) float64 cross-fade weights of the segments over the masked pixels.

    For segment ``s``, ``t_s = clip(0.5 + d_s / (2 blend_px), 0, 1)`` with ``d_s`` the
    signed distance (pixels, positive inside) to the border with the *other segments* (the
    mesh's outer edge is no border); the weights are the ``t_s`` normalised to sum to 1 at
    every pixel. So two segments meet half and half at their border and each fades out
    over ``blend_px`` pixels beyond it; a pixel farther than ``blend_px`` from every other
    segment has weight 1 for its own segment and 0 for the others. ``blend_px`` 0 gives
    each pixel to its own segment alone.
    """
    h, w = base.shape
    m = base.n_pixels
    rows, cols = base.pixels[:, 0], base.pixels[:, 1]
    r = float(blend_px)
    T = np.zeros((len(pixel_sets), m))
    for k, idx in enumerate(pixel_sets):
        if r <= 0:
            T[k, idx] = 1.0
            continue
        own = np.zeros((h, w), np.uint8)
        own[rows[idx], cols[idx]] = 1
        others = np.zeros((h, w), np.uint8)
        others[rows, cols] = 1
        others[rows[idx], cols[idx]] = 0
        if not others.any():
            T[k] = 1.0
            continue
        # distance to the nearest pixel of the other segments / of this one
        d_in = cv2.distanceTransform(1 - others, cv2.DIST_L2, cv2.DIST_MASK_PRECISE)
        d_out = cv2.distanceTransform(1 - own, cv2.DIST_L2, cv2.DIST_MASK_PRECISE)
        inside = own[rows, cols].astype(bool)
        sd = np.where(inside, d_in[rows, cols] - 0.5, -(d_out[rows, cols] - 0.5))
        T[k] = np.clip(0.5 + sd / (2.0 * r), 0.0, 1.0)
    total = T.sum(0)
    total[total <= 0] = 1.0
    return T / total


def _fill_outward(base: BaseFrame, idx: np.ndarray, values: np.ndarray, rounds: int) -> np.ndarray:
    """Extend per-pixel ``values`` (len(idx), k) of the masked pixels ``idx`` to the other
    masked pixels up to ``rounds`` pixels away: each round gives every empty pixel next to a
    filled one the mean of its filled 8-neighbours (linear in ``values``). Returns (m, k),
    zero where not reached."""
    h, w = base.shape
    rows, cols = base.pixels[:, 0], base.pixels[:, 1]
    k = values.shape[1]
    img = np.zeros((h, w, k), np.float64)
    img[rows[idx], cols[idx]] = values
    filled = np.zeros((h, w), bool)
    filled[rows[idx], cols[idx]] = True
    kernel = np.ones((3, 3), np.float64)
    for _ in range(int(rounds)):
        wgt = filled.astype(np.float64)
        den = cv2.filter2D(wgt, -1, kernel, borderType=cv2.BORDER_CONSTANT)
        grow = (~filled) & (den > 0.5) & base.mask
        if not grow.any():
            break
        num = np.stack(
            [
                cv2.filter2D(
                    np.ascontiguousarray(img[..., j]), -1, kernel, borderType=cv2.BORDER_CONSTANT
                )
                for j in range(k)
            ],
            axis=-1,
        )
        img[grow] = num[grow] / den[grow, None]
        filled |= grow
    return img[rows, cols]


def blended_basis(app: AppearanceModel) -> np.ndarray:
    """(n_modes, m * channels) synthesis modes of a multi-segment model with its borders
    cross-faded: mode ``i`` of segment ``s`` is its component extended outward from the
    segment (:func:`_fill_outward`) and weighted by ``s``'s cross-fade weight
    (:func:`segment_blend_weights`). Linear, so the texture stays ``mean + sum of modes``."""
    base, c = app.base, app.channels
    m = base.n_pixels
    r = float(app.blend_px)
    W = segment_blend_weights(base, [s.pixel_index for s in app.segments], r)
    out = np.zeros((app.n_modes, m, c))
    rounds = int(np.ceil(r)) + 1
    for k, (s, sl) in enumerate(zip(app.segments, app.mode_slices.values())):
        n = s.pca.n_modes
        if n == 0:
            continue
        comp = s.pca.components.reshape(n, len(s.pixel_index), c)
        vals = comp.transpose(1, 0, 2).reshape(len(s.pixel_index), n * c)
        ext = _fill_outward(base, s.pixel_index, vals, rounds).reshape(m, n, c)
        out[sl] = (ext * W[k][:, None, None]).transpose(1, 0, 2)
    return out.reshape(app.n_modes, m * c)


@dataclass
class FitLevel:
    """One resolution of the fitter: a grey appearance model in a scaled base frame.

    ``face_size`` is the mean face size (bounding box mean of width and height) of the mean
    shape in this level's base frame, in pixels.

    ``templates`` (n_train, n_modes) float64, or None: each training frame's grey
    appearance parameters (sd) at this level, in training order (the builder stores them);
    the fitter's second start is the shape of the training frame nearest in appearance
    (:meth:`studio.core.fitter.ProjectOutFitter.restart_shape`). None: models built before
    them, fitted without a second start.
    """

    face_size: float
    appearance: AppearanceModel
    templates: np.ndarray | None = None

    @property
    def base(self) -> BaseFrame:
        return self.appearance.base


def to_grey(image: np.ndarray) -> np.ndarray:
    """RGB uint8 (h, w, 3) or grey (h, w) to grey float32 in [0, 1]."""
    img = np.asarray(image)
    if img.ndim == 3:
        img = cv2.cvtColor(img, cv2.COLOR_RGB2GRAY)
    if img.dtype == np.uint8:
        return img.astype(np.float32) * np.float32(1.0 / 255.0)
    return img.astype(np.float32)


def level_image(
    image: np.ndarray, face_size_in_image: float, level_face_size: float
) -> tuple[np.ndarray, float]:
    """Anti-aliased image for sampling a fit level: when the face in the image is much
    larger than in the level's base frame, shrink the image first (INTER_AREA).

    Returns the (possibly) resized image and the factor ``f`` by which image coordinates
    scale: ``x_small = (x + 0.5) * f - 0.5``. The builder and the fitter both sample
    through this function, so they see the same pixels.
    """
    f = level_face_size / max(face_size_in_image, 1e-6)
    if f >= 0.75:
        return image, 1.0
    # fx = fy = f: OpenCV then maps both axes by exactly f (a dsize of rounded sizes would
    # give x and y slightly different factors on non-square images)
    small = cv2.resize(image, None, fx=f, fy=f, interpolation=cv2.INTER_AREA)
    return small, f


def scale_points(points: np.ndarray, f: float) -> np.ndarray:
    """Image coordinates to those of an image resized by ``f`` (pixel-centre convention)."""
    if f == 1.0:
        return points
    return (np.asarray(points) + 0.5) * f - 0.5


@dataclass
class AAM:
    """A person-specific Active Appearance Model.

    Attributes
    ----------
    template : Template
    shape : ShapeModel (model frame in render base-frame pixels)
    appearance : AppearanceModel, colour (channels 3), in the render base frame; float64
        values in [0, 1]
    fit_levels : list of FitLevel, coarse to fine, grey
    training_shape_params : (n_train, n_shape_modes) sd units
    training_appearance_params : (n_train, n_appearance_modes) sd units
    training_poses : (n_train, 4) similarity parameters of the training shapes
    meta : dict of JSON-able settings (person, build settings, studio version, ...)
    fill_patches : FillPatches or None
        The labelled frames' own eye and inner-mouth pixels, shape-normalised, for the
        video render's fill (:mod:`studio.core.fill_patches`); None in models built
        without them (model files of version 1).
    """

    template: Template
    shape: ShapeModel
    appearance: AppearanceModel
    fit_levels: list[FitLevel]
    training_shape_params: np.ndarray
    training_appearance_params: np.ndarray
    training_poses: np.ndarray
    meta: dict = field(default_factory=dict)
    fill_patches: FillPatches | None = None

    def __post_init__(self) -> None:
        # the segment-border blend is a build setting (meta "settings"), so a model file
        # keeps it without a field of its own
        bp = (self.meta.get("settings") or {}).get("segment_blend_px")
        if bp is not None and not self.appearance.blend_px:
            self.appearance.blend_px = float(bp)

    @property
    def base(self) -> BaseFrame:
        return self.appearance.base

    @property
    def n_shape_modes(self) -> int:
        return self.shape.n_modes

    @property
    def n_appearance_modes(self) -> int:
        return self.appearance.n_modes

    @property
    def face_size(self) -> float:
        """Face size of the mean shape in the render base frame (pixels)."""
        wh = self.shape.mean.max(0) - self.shape.mean.min(0)
        return float(wh.mean())

    @property
    def base_offset(self) -> np.ndarray:
        """(2,) base-frame position of the model frame's origin: base = model + offset."""
        return self.base.base_points[0] - self.shape.mean[0]

    def shape_instance(
        self, shape_params: np.ndarray | None = None, pose: np.ndarray | None = None
    ) -> np.ndarray:
        """(n_points, 2) image shape for shape parameters (sd) and similarity pose q."""
        return self.shape.instance(shape_params, pose)

    def appearance_image(self, appearance_params: np.ndarray | None = None) -> np.ndarray:
        """(h, w, 3) float32 render base-frame image of the appearance, in [0, 1]."""
        return np.clip(self.appearance.image(appearance_params), 0.0, 1.0)

    def project_appearance(self, image: np.ndarray, points: np.ndarray) -> np.ndarray:
        """Colour appearance parameters (sd) of ``image`` (h, w, 3) uint8 RGB under the
        shape ``points`` (n, 2)."""
        img = (
            image.astype(np.float32) * np.float32(1.0 / 255.0)
            if image.dtype == np.uint8
            else image.astype(np.float32)
        )
        fs = _face_size(points)
        small, f = level_image(img, fs, self.face_size)
        values = self.base.warp(small, scale_points(points, f))
        return self.appearance.project(values)

    def synthesize(
        self,
        shape_params: np.ndarray | None = None,
        appearance_params: np.ndarray | None = None,
        pose: np.ndarray | None = None,
        out_shape: tuple[int, int] | None = None,
        background: np.ndarray | None = None,
    ) -> np.ndarray:
        """Render the face for the given parameters into an image (h, w, 3) uint8.

        ``background`` (h, w, 3) uint8 is drawn behind the face (black when None).
        """
        from studio.core.render_cpu import render_face

        pts = self.shape_instance(shape_params, pose)
        if out_shape is None:
            out_shape = (
                background.shape[:2]
                if background is not None
                else (int(np.ceil(pts[:, 1].max() + 2)), int(np.ceil(pts[:, 0].max() + 2)))
            )
        tex = self.appearance_image(appearance_params)
        rgb, cov = render_face(
            tex,
            self.base.base_points,
            self.template.triangles,
            pts,
            out_shape,
            tex_mask=self.base.mask,
        )
        bg = (
            np.zeros((*out_shape, 3), np.float32)
            if background is None
            else background.astype(np.float32) / 255.0
        )
        c = cov[..., None]
        out = rgb * c + bg * (1.0 - c)
        return np.clip(out * 255.0 + 0.5, 0, 255).astype(np.uint8)

    def summary(self) -> str:
        segs = ", ".join(
            f"{s.name}: {s.pca.n_modes} modes ({100 * s.pca.retained:.0f}%)"
            for s in self.appearance.segments
        )
        return (
            f"AAM '{self.meta.get('person', '')}' on template {self.template.name} "
            f"({self.template.n_points} points): {self.n_shape_modes} shape modes "
            f"({100 * self.shape.pca.retained:.0f}% of variance), appearance {segs}; "
            f"{len(self.training_shape_params)} training frames; fit levels "
            f"{[round(lv.face_size) for lv in self.fit_levels]} px"
        )


def _face_size(points: np.ndarray) -> float:
    p = np.asarray(points)
    return float((p.max(0) - p.min(0)).mean())
