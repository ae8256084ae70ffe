"""Build a person-specific AAM from labelled frames: a pure function of images and shapes."""

from __future__ import annotations

import time
from collections.abc import Callable, Sequence

import numpy as np

import studio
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


def build_aam(
    images: Sequence[np.ndarray],
    shapes: Sequence[np.ndarray],
    template: Template,
    *,
    shape_variance: float | None = 0.95,
    shape_modes: int | None = None,
    appearance_variance: float | None = 0.95,
    appearance_modes: int | None = None,
    segmented: bool = False,
    segment_variance: dict[str, float] | None = None,
    segment_modes: dict[str, int] | None = None,
    base_size: float = 128.0,
    fit_sizes: Sequence[float] = (32.0, 64.0),
    fit_variance: float = 0.98,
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
    base_size : face size of the mean shape in the render base frame (pixels); sets the
        rendering resolution
    fit_sizes : face sizes of the fitter's levels, coarse to fine
    fit_variance : variance kept by the grey fitting appearance models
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
    )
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
        levels.append(FitLevel(face_size=float(fs), appearance=app))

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
            "base_size": base_size,
            "fit_sizes": list(fit_sizes),
            "fit_variance": fit_variance,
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
) -> AppearanceModel:
    n = len(data)
    if not segmented:
        segs = {"face": np.arange(base.n_pixels)}
    else:
        tri_seg = template.triangle_segment()[base.tri_index]
        segs = {name: np.flatnonzero(tri_seg == i) for i, name in enumerate(template.segment_names)}
        segs = {k: v for k, v in segs.items() if len(v)}
    out = []
    for name, idx in segs.items():
        Xs = data[:, idx].reshape(n, -1)
        var = segment_variance.get(name, variance)
        k = segment_modes.get(name, n_modes if not segmented else None)
        out.append(SegmentAppearance(name, idx, fit_pca(Xs, variance=var, n_modes=k)))
    return AppearanceModel(base=base, channels=channels, segments=out)
