"""Build a person-specific AAM from labelled frames: a pure function of images and shapes."""

from __future__ import annotations

import time
from collections.abc import Callable, Sequence

import numpy as np

import studio
from studio.core.defaults import DEFAULT_SHAPE_VARIANCE
from studio.core.model import (
    AAM,
    AppearanceModel,
    FitLevel,
    SegmentAppearance,
    level_image,
    scale_points,
    to_grey,
)
from studio.core.pca import fit_pca
from studio.core.shape import build_shape_model, fit_similarity
from studio.core.template import Template, face_size
from studio.core.warp import BaseFrame, make_base_frame
from studio.errors import Cancelled, StudioError


class BuildError(StudioError):
    """The training data cannot make a model (too few frames, mismatched shapes...)."""


SEGMENT_ALLOCATIONS = ("fraction", "greedy")
SEGMENT_WEIGHTS = ("variance", "sqrt-area", "area")
DEFAULT_BLEND_FRACTION = 0.01
"""Default segment-border cross-fade, as a fraction of the base frame's face size."""


def allocate_modes(
    variances: dict[str, np.ndarray],
    n_pixels: dict[str, int],
    *,
    n_modes: int | None = None,
    variance: float | None = None,
    weight: str = "variance",
    fixed: dict[str, int] | None = None,
) -> dict[str, int]:
    """Modes per segment, taken greedily across segments by weighted explained variance.

    Each segment's modes come in its PCA's order (descending variance), so taking the
    best-scoring next mode of any segment, one at a time, is the same as taking the
    ``n_modes`` best scores overall. The score is the mode's variance times the segment's
    weight (``"variance"``: 1; ``"sqrt-area"``: ``1 / sqrt(n_pixels)``; ``"area"``:
    ``1 / n_pixels``). With ``variance`` instead of ``n_modes``, modes are taken until the
    kept (unweighted) variance reaches that fraction of the total.

    Parameters
    ----------
    variances : segment name -> (k_s,) descending PCA variances (all the segment's modes)
    n_pixels : segment name -> pixel count of the segment
    n_modes : total number of modes (including the ``fixed`` ones)
    variance : total fraction of variance to keep (when ``n_modes`` is None)
    fixed : segment name -> a count that is not allocated (``segment_modes``)
    """
    fixed = dict(fixed or {})
    names = list(variances)
    out = {k: int(min(fixed[k], len(variances[k]))) if k in fixed else 0 for k in names}
    w = {
        "variance": {k: 1.0 for k in names},
        "sqrt-area": {k: 1.0 / np.sqrt(max(n_pixels[k], 1)) for k in names},
        "area": {k: 1.0 / max(n_pixels[k], 1) for k in names},
    }[weight]
    cand = [
        (float(v) * w[k], k, j)
        for k in names
        if k not in fixed
        for j, v in enumerate(np.asarray(variances[k], dtype=np.float64))
        if v > 1e-12 * max(float(np.max(variances[k])), 1e-300)
    ]
    cand.sort(key=lambda t: (-t[0], names.index(t[1]), t[2]))
    total = float(sum(np.sum(v) for v in variances.values()))
    kept = float(sum(np.sum(variances[k][: out[k]]) for k in names))
    budget = None if n_modes is None else int(n_modes) - sum(out.values())
    for _, k, j in cand:
        if budget is not None:
            if budget <= 0:
                break
        elif variance is None or total <= 0 or kept / total >= variance - 1e-12:
            break
        out[k] += 1  # j == out[k] - 1: a segment's modes are taken in order
        kept += float(variances[k][j])
        if budget is not None:
            budget -= 1
    return out


def build_aam(
    images: Sequence[np.ndarray],
    shapes: Sequence[np.ndarray],
    template: Template,
    *,
    shape_variance: float | None = DEFAULT_SHAPE_VARIANCE,
    shape_modes: int | None = None,
    appearance_variance: float | None = 0.95,
    appearance_modes: int | None = None,
    segmented: bool = False,
    segment_variance: dict[str, float] | None = None,
    segment_modes: dict[str, int] | None = None,
    segment_allocation: str = "fraction",
    segment_weight: str = "variance",
    segment_blend_px: float | None = None,
    base_size: float = 128.0,
    fit_sizes: Sequence[float] = (32.0, 64.0),
    fit_variance: float = 0.98,
    fit_templates: bool = True,
    fill_patches: bool = True,
    fill_scale: int | None = None,
    person: str = "",
    names: Sequence[str] | None = None,
    progress: Callable[[int, int], None] | None = None,
    cancel: Callable[[], bool] | None = None,
) -> AAM:
    """Build an AAM.

    Parameters
    ----------
    images : sequence of (h, w, 3) uint8 RGB (or (h, w) grey) training images
    shapes : sequence of (n_points, 2) float64 landmarks, one per image
    template : the template the shapes follow (its mesh and segments are used)
    shape_variance, shape_modes : variance fraction or mode count kept by the shape PCA
    appearance_variance, appearance_modes : the same for the colour appearance PCA
    segmented : one appearance PCA per template segment (skin, eyes, nose, mouth)
    segment_variance, segment_modes : per-segment overrides (segment name to value)
    segment_allocation : how a multi-segment model's modes are chosen:
        ``"fraction"`` -- each segment keeps ``appearance_variance`` of its own variance
        (or its ``segment_variance`` / ``segment_modes``); ``"greedy"`` -- the modes of all
        segments compete: they are taken in order of (weighted) explained variance until
        ``appearance_modes`` modes are kept, or until the kept modes explain
        ``appearance_variance`` of the whole face's variance (:func:`allocate_modes`);
        ``segment_modes`` still fixes a segment's count
    segment_weight : the greedy allocation's score of a mode: ``"variance"`` (its variance:
        the allocation that minimises the face's total squared error), ``"sqrt-area"``
        (variance over the square root of the segment's pixel count) or ``"area"``
        (variance per pixel: small regions such as the eyes and mouth count as much as the
        skin)
    segment_blend_px : cross-fade between segments in the base frame (base-frame pixels;
        see :class:`studio.core.model.AppearanceModel`); None for 1% of ``base_size``, 0
        for none
    base_size : face size of the mean shape in the render base frame (pixels); sets the
        rendering resolution
    fit_sizes : face sizes of the fitter's levels, coarse to fine
    fit_variance : variance kept by the grey fitting appearance models
    fit_templates : keep each training frame's grey appearance parameters at every fit
        level (``FitLevel.templates``), so the fitter can start a second fit from the shape
        of the training frame nearest in appearance
        (:meth:`studio.core.fitter.ProjectOutFitter.restart_shape`)
    fill_patches : keep each training frame's own eye and inner-mouth pixels,
        shape-normalised, for the video render's fill (:mod:`studio.core.fill_patches`)
    fill_scale : their texels per base texel (None: the training faces' size over
        ``base_size``, rounded, :func:`studio.core.fill_patches.default_scale`)
    """
    t_start = time.perf_counter()
    if len(images) != len(shapes):
        raise BuildError(f"{len(images)} images but {len(shapes)} shapes")
    n = len(shapes)
    if n < 2:
        raise BuildError(f"a model needs at least 2 labelled frames, got {n}")
    X = np.stack(
        [
            template.check_points(s, source=None if names is None else names[i])
            for i, s in enumerate(shapes)
        ]
    )
    total_steps = n * (1 + len(fit_sizes)) + 2
    step = 0

    def tick() -> None:
        nonlocal step
        step += 1
        if cancel is not None and cancel():
            raise Cancelled()
        if progress is not None:
            progress(step, total_steps)

    shape = build_shape_model(X, size=base_size, variance=shape_variance, n_modes=shape_modes)
    base = make_base_frame(shape.mean, template.triangles)
    tick()

    # colour appearance, render base frame
    colour = []
    for img, pts in zip(images, X):
        colour.append(_sample(img, pts, base, base_size, channels=3))
        tick()
    C = np.stack(colour)  # (n, m, 3)
    if segment_allocation not in SEGMENT_ALLOCATIONS:
        raise BuildError(
            f"segment_allocation must be one of {SEGMENT_ALLOCATIONS}, got {segment_allocation!r}"
        )
    if segment_weight not in SEGMENT_WEIGHTS:
        raise BuildError(f"segment_weight must be one of {SEGMENT_WEIGHTS}, got {segment_weight!r}")
    blend = (
        DEFAULT_BLEND_FRACTION * base_size if segment_blend_px is None else float(segment_blend_px)
    )
    if not blend >= 0:
        raise BuildError(f"segment_blend_px must be >= 0, got {segment_blend_px}")
    appearance = _appearance_model(
        C,
        base,
        template,
        channels=3,
        segmented=segmented,
        variance=appearance_variance,
        n_modes=appearance_modes,
        segment_variance=segment_variance or {},
        segment_modes=segment_modes or {},
        allocation=segment_allocation,
        weight=segment_weight,
    )
    if segmented:
        appearance.blend_px = blend
    tick()

    levels = []
    greys = [to_grey(img) for img in images]
    for fs in fit_sizes:
        lb = base.rescaled(fs / base_size)
        G = np.stack([_sample(g, pts, lb, fs, channels=1) for g, pts in zip(greys, X)])
        for _ in range(n):
            tick()
        app = _appearance_model(
            G,
            lb,
            template,
            channels=1,
            segmented=False,
            variance=fit_variance,
            n_modes=None,
            segment_variance={},
            segment_modes={},
        )
        templates = np.stack([app.project(g) for g in G]) if fit_templates else None
        levels.append(FitLevel(face_size=float(fs), appearance=app, templates=templates))

    patches = None
    if fill_patches:
        from studio.core.fill_patches import build_fill_patches

        patches = build_fill_patches(images, X, base, template, scale=fill_scale)
    shape_params = np.stack([shape.project(x)[0] for x in X])
    poses = np.stack([fit_similarity(shape.mean, x) for x in X])
    app_params = np.stack([appearance.project(c) for c in C])
    meta = {
        "person": person,
        "studio_version": studio.__version__,
        "created": time.strftime("%Y-%m-%dT%H:%M:%S%z"),
        "n_training": n,
        "training_names": list(names) if names is not None else [],
        "settings": {
            "shape_variance": shape_variance,
            "shape_modes": shape_modes,
            "appearance_variance": appearance_variance,
            "appearance_modes": appearance_modes,
            "segmented": segmented,
            "segment_variance": segment_variance,
            "segment_modes": segment_modes,
            "segment_allocation": segment_allocation,
            "segment_weight": segment_weight,
            "segment_blend_px": appearance.blend_px,
            "base_size": base_size,
            "fit_sizes": list(fit_sizes),
            "fit_variance": fit_variance,
            "fit_templates": fit_templates,
            "fill_patches": fill_patches,
            "fill_scale": None if patches is None else patches.scale,
        },
        "training_face_sizes": [face_size(x) for x in X],
    }
    model = AAM(
        template=template,
        shape=shape,
        appearance=appearance,
        fit_levels=levels,
        training_shape_params=shape_params,
        training_appearance_params=app_params,
        training_poses=poses,
        meta=meta,
        fill_patches=patches,
    )
    model.meta["build_seconds"] = round(time.perf_counter() - t_start, 3)
    return model


def _sample(
    image: np.ndarray, pts: np.ndarray, base: BaseFrame, size: float, channels: int
) -> np.ndarray:
    img = np.asarray(image)
    if channels == 3:
        if img.ndim == 2:
            img = np.repeat(img[..., None], 3, axis=2)
        img = img.astype(np.float32) / 255.0 if img.dtype == np.uint8 else img.astype(np.float32)
    small, f = level_image(img, face_size(pts), size)
    v = base.warp(small, scale_points(pts, f))
    return v.reshape(base.n_pixels, channels)


def _appearance_model(
    data: np.ndarray,
    base: BaseFrame,
    template: Template,
    *,
    channels: int,
    segmented: bool,
    variance: float | None,
    n_modes: int | None,
    segment_variance: dict[str, float],
    segment_modes: dict[str, int],
    allocation: str = "fraction",
    weight: str = "variance",
) -> AppearanceModel:
    n = len(data)
    if not segmented:
        segs = {"face": np.arange(base.n_pixels)}
    else:
        tri_seg = template.triangle_segment()[base.tri_index]
        segs = {name: np.flatnonzero(tri_seg == i) for i, name in enumerate(template.segment_names)}
        segs = {k: v for k, v in segs.items() if len(v)}
    out = []
    if segmented and allocation == "greedy":
        full = {
            name: fit_pca(data[:, idx].reshape(n, -1), variance=None) for name, idx in segs.items()
        }
        counts = allocate_modes(
            {k: p.variances for k, p in full.items()},
            {k: len(v) for k, v in segs.items()},
            n_modes=n_modes,
            variance=variance if n_modes is None else None,
            weight=weight,
            fixed=segment_modes,
        )
        for name, idx in segs.items():
            out.append(SegmentAppearance(name, idx, full[name].truncated(counts[name])))
        return AppearanceModel(base=base, channels=channels, segments=out)
    for name, idx in segs.items():
        Xs = data[:, idx].reshape(n, -1)
        var = segment_variance.get(name, variance)
        k = segment_modes.get(name, n_modes if not segmented else None)
        out.append(SegmentAppearance(name, idx, fit_pca(Xs, variance=var, n_modes=k)))
    return AppearanceModel(base=base, channels=channels, segments=out)
