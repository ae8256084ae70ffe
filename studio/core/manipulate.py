"""Manipulating facial behaviour: gains, limits, copy, map and temporal filters.

Everything here is a pure function of parameter vectors (in units of the training standard
deviation, as everywhere in the public API) plus a few small stateful filters for streams.

* **Gains** (paper eq. 4, 5): ``p' = n + alpha * (p - n)`` for shape, ``lambda' = beta *
  lambda`` for appearance; per-mode gain vectors multiply the global gain and per-mode
  offsets (sd) are added (the sliders). The shape gain scales about the *neutral* face ``n``
  (:func:`neutral_shape_params`: the mean shape with its inner lips closed, the smallest
  change of the mean in sd that closes them), not the mean itself as in the paper: the mean
  of a talking face has a half-open mouth, so about the mean a gain above 1 drives every
  closed mouth through closed, where the fold guard stops it, and a mouth movement of 1.5
  times came out 1.22-1.34 times (``gain_reference="mean"`` keeps the paper's; measured in
  docs/benchmarks.md, "Gains that do what they say"). A separate pose gain scales the head
  movement about a reference pose (log scale, rotation, translation), independently of
  expression.
* **Limits**: after the gains each mode is clamped to ``+-limit_sd`` joined with that
  interval's image under the gains (:func:`gain_limits`), so a gain is never flattened by
  the limit it was applied within (at 1.5 the old ``+-limit_sd`` after the gains clipped a
  third of a clip's frames, exactly its largest movements), and widened to hold the
  tracked value itself, so a face tracked beyond the limits is never pulled back (at gain
  1 it is kept exactly; the video render is then the frame itself) but not pushed further
  out (a copy's or map's parameters are clamped to ``+-limit_sd`` before the gains too);
  optionally the whole vector is also pulled back onto the ellipsoid that holds as much
  probability as ``+-limit_sd`` does in one dimension (a chi-square radius, widened the same
  way after the gains). That is ``limit_mode="gain"``, the default; ``limit_mode="training"``
  is the paper's bound: the parameters clamped to ``+-limit_sd`` (and the joint limit) both
  before and after the gains, tracked face included, so no mode ever leaves the training
  range whatever the gain (gain 3 is flattened where it would reach past it). A fold guard
  shrinks the shape parameters toward the neutral face until no triangle is flipped or
  collapsed and the inner lips do not cross.
* **Copy** (eq. 6): the source's deviations from *its* mean applied to the target's mean,
  ``s = s0_target + (s_source - s0_source)`` and ``A = A0_target + (A_source - A0_source)``
  (:func:`copy_model` builds the AAM that renders that).
* **Map** (eq. 7): ``p_target = R p_source`` with ``R = T^T S`` the inner products of the two
  shape bases in one frame (and the same for appearance, with the source basis images
  resampled into the target's base frame). :class:`Transfer` holds it.
* **Temporal**: a one-euro filter, a fixed delay in frames and a cosine gain ramp.

:func:`manipulate_frame` composes one frame: transfer -> clamp -> gains -> clamp -> fold
guard (and the pose gain). :class:`ManipulationPipeline` runs that over a stream with the
filter and delay state; export and live mode use it.

References
----------
B.-J. Theobald, I. Matthews, M. Mangini, J. R. Spies, T. R. Brick, J. F. Cohn and S. M.
Boker (2009). Mapping and manipulating facial expression. Language and Speech 52(2-3),
sec. 4.1 (eq. 4, 5: gains), 4.2 (eq. 6: copy), 4.3 (eq. 7: map).
G. Casiez, N. Roussel and D. Vogel (2012). 1 Euro filter: a simple speed-based low-pass
filter for noisy input in interactive systems. CHI '12.
"""

from __future__ import annotations

import dataclasses
import functools
import hashlib
import math
from collections import deque
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

import cv2
import numpy as np

from studio.core.model import AAM, AppearanceModel, SegmentAppearance
from studio.core.pca import PCA
from studio.core.render_cpu import signed_areas
from studio.core.shape import (
    ShapeModel,
    compose_similarity,
    fit_similarity,
    invert_similarity,
    similarity_matrix,
)
from studio.core.template import Template
from studio.core.warp import BaseFrame
from studio.errors import TemplateError

TRANSFER_MODES = ("copy", "map")
GAIN_REFERENCES = ("neutral", "mean")
"""What the shape gain scales about: the neutral face (:func:`neutral_shape_params`, the
default) or the model mean (the paper's eq. 4)."""
LIMIT_MODES = ("gain", "training")
"""What the limit after the gains bounds: "gain" (the default) the offsets only, the gain
being honoured (:func:`limit_after_gains`; a tracked face is never pulled back);
"training" every mode to ``+-limit_sd`` of the training data after the gains and the
tracked face clamped to it before them (the paper's "clamped to +-3 sd", and this
module's behaviour before the gain limits existed)."""

OLD_FILE_SETTINGS = {"gain_reference": "mean", "limit_mode": "training"}
"""What a manipulation saved before ``gain_reference`` and ``limit_mode`` existed was made
with (settings records of version <= 2 and project files of version <= 2 without them):
see :func:`settings_of_old_file`."""


def settings_of_old_file(d: Mapping[str, Any]) -> dict[str, Any]:
    """A manipulation dict read from a file written before ``gain_reference`` and
    ``limit_mode`` existed, with the values it was made with.

    Without ``gain_reference`` (written before the neutral face existed) both take
    :data:`OLD_FILE_SETTINGS` (the mean, the training-range clamp); with it but without
    ``limit_mode`` (written by the gain limits' first version) ``limit_mode`` takes "gain".
    Keys present are kept.
    """
    out = dict(d)
    if "gain_reference" not in out:
        for k, v in OLD_FILE_SETTINGS.items():
            out.setdefault(k, v)
    out.setdefault("limit_mode", "gain")
    return out


# ============================================================================ gains


def mode_vector(
    values: Sequence[float] | np.ndarray | None, n_modes: int, fill: float
) -> np.ndarray:
    """(n_modes,) float64: ``values`` cut or padded with ``fill`` to ``n_modes``."""
    out = np.full(int(n_modes), float(fill))
    if values is not None:
        v = np.asarray(values, dtype=np.float64).reshape(-1)
        k = min(len(v), len(out))
        out[:k] = v[:k]
    return out


def apply_gains(
    params: np.ndarray,
    gain: float = 1.0,
    mode_gains: Sequence[float] | np.ndarray | None = None,
    mode_offsets: Sequence[float] | np.ndarray | None = None,
    reference: np.ndarray | None = None,
) -> np.ndarray:
    """Exaggerate or attenuate parameters (paper eq. 4, 5) about ``reference``.

    ``params' = reference + gain * mode_gains * (params - reference) + mode_offsets``.
    ``mode_gains`` (default 1) and ``mode_offsets`` (sd, default 0) shorter than ``params``
    are padded with 1 and 0; ``reference`` (sd) defaults to the mean, 0 (the paper's form).

    params, reference : (n_modes,) float64 in sd -> (n_modes,) float64 in sd
    """
    p = np.asarray(params, dtype=np.float64)
    n = p.shape[-1]
    g = float(gain) * mode_vector(mode_gains, n, 1.0)
    off = mode_vector(mode_offsets, n, 0.0)
    if reference is None:
        return g * p + off
    r = np.asarray(reference, dtype=np.float64)
    return p + (g - 1.0) * (p - r) + off  # this form keeps gain 1 exact


def gain_limits(
    limit_sd: float,
    gain: float,
    mode_gains: Sequence[float] | np.ndarray | None,
    n_modes: int,
    reference: np.ndarray | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """(lo, hi), each (n_modes,): the per-mode limits after the gains.

    The interval ``[-limit_sd, limit_sd]`` joined with its image under the gain about
    ``reference`` (:func:`apply_gains` without offsets): every face within ``+-limit_sd``
    before the gains is inside it after them, so the limit after the gains bounds the
    offsets (the sliders), never the gain itself; at gain 1 it is ``+-limit_sd``.
    """
    L = float(limit_sd)
    g = float(gain) * mode_vector(mode_gains, n_modes, 1.0)
    r = np.zeros(n_modes) if reference is None else np.asarray(reference, dtype=np.float64)
    a, b = r + g * (-L - r), r + g * (L - r)
    return np.minimum(-L, np.minimum(a, b)), np.maximum(L, np.maximum(a, b))


def limit_after_gains(
    params: np.ndarray,
    limit_sd: float,
    joint_limit: bool | float,
    gain: float,
    mode_gains: Sequence[float] | np.ndarray | None = None,
    reference: np.ndarray | None = None,
    tracked: np.ndarray | None = None,
) -> np.ndarray:
    """The limits after the gains: each mode clamped to :func:`gain_limits`; with
    ``joint_limit``, the vector's length to the radius of :func:`limit_params` times
    ``max(1, |gain * mode_gain|)`` (largest over the modes).

    ``tracked`` (the parameters before the gains): the limits are widened to hold them, so
    a face tracked beyond the limits is never pulled back (at gain 1 it is kept exactly),
    only kept from being pushed further out.
    """
    p = np.asarray(params, dtype=np.float64)
    lo, hi = gain_limits(limit_sd, gain, mode_gains, len(p), reference)
    if tracked is not None:
        t = np.asarray(tracked, dtype=np.float64)
        lo, hi = np.minimum(lo, t), np.maximum(hi, t)
    p = np.clip(p, lo, hi)
    if joint_limit is False or (isinstance(joint_limit, (bool, np.bool_)) and not joint_limit):
        return p
    w = float(np.max(np.abs(float(gain) * mode_vector(mode_gains, len(p), 1.0)), initial=1.0))
    is_flag = isinstance(joint_limit, (bool, np.bool_))  # True or numpy's True: chi-square
    radius = chi2_radius(len(p), limit_sd) if is_flag else float(joint_limit)
    radius *= max(1.0, w)
    if tracked is not None:
        radius = max(radius, float(np.linalg.norm(tracked)))
    return limit_joint(p, radius)


def segment_mode_gains(appearance: AppearanceModel, gains: Mapping[str, float]) -> np.ndarray:
    """(n_modes,) per-mode appearance gains giving each named segment one gain (others 1),
    e.g. ``{"mouth": 2.0}`` for a multi-segment model."""
    out = np.ones(appearance.n_modes)
    slices = appearance.mode_slices
    for name, g in gains.items():
        if name not in slices:
            raise ValueError(f"no appearance segment {name!r} (segments: {', '.join(slices)})")
        out[slices[name]] = float(g)
    return out


def pose_to_log(pose: np.ndarray) -> np.ndarray:
    """Similarity ``q = (a, b, tx, ty)`` to ``(log scale, rotation (rad), tx, ty)``."""
    a, b, tx, ty = np.asarray(pose, dtype=np.float64)
    return np.array([math.log(max(math.hypot(1.0 + a, b), 1e-300)), math.atan2(b, 1.0 + a), tx, ty])


def pose_from_log(v: np.ndarray) -> np.ndarray:
    """Inverse of :func:`pose_to_log`."""
    ls, r, tx, ty = np.asarray(v, dtype=np.float64)
    s = math.exp(ls)
    return np.array([s * math.cos(r) - 1.0, s * math.sin(r), tx, ty])


def _wrap(angle: np.ndarray | float) -> np.ndarray | float:
    return (np.asarray(angle) + np.pi) % (2 * np.pi) - np.pi


def reference_pose(poses: np.ndarray) -> np.ndarray:
    """The median pose of a track (per component of log scale, rotation, translation).

    poses : (n_frames, 4) similarity parameters (rows of NaN are ignored) -> (4,)
    """
    P = np.asarray(poses, dtype=np.float64).reshape(-1, 4)
    P = P[np.all(np.isfinite(P), axis=1)]
    if len(P) == 0:
        raise ValueError("no finite poses to take a reference from")
    L = np.stack([pose_to_log(q) for q in P])
    # rotations relative to the first, so a track around +-180 degrees has a sane median
    L[:, 1] = L[0, 1] + _wrap(L[:, 1] - L[0, 1])
    return pose_from_log(np.median(L, axis=0))


def apply_pose_gain(
    pose: np.ndarray, reference: np.ndarray, gain: float | Sequence[float]
) -> np.ndarray:
    """Scale head movement about ``reference`` (both (4,) similarity parameters).

    ``gain`` is one number or ``(scale_gain, rotation_gain, translation_gain)``; the scale
    is interpolated in log space, the rotation as an angle and the translation linearly:
    gain 0 holds the head at the reference pose, 1 leaves it as tracked, 2 doubles every
    movement away from the reference.
    """
    g = np.broadcast_to(np.asarray(gain, dtype=np.float64).reshape(-1), (3,))
    if np.all(g == 1.0):
        return np.asarray(pose, dtype=np.float64).copy()
    x, r = pose_to_log(pose), pose_to_log(reference)
    d = x - r
    d[1] = _wrap(d[1])
    out = r + np.array([g[0], g[1], g[2], g[2]]) * d
    return pose_from_log(out)


# ============================================================================ limits


def clamp_params(params: np.ndarray, limit_sd: float | np.ndarray = 3.0) -> np.ndarray:
    """Each mode limited to ``+-limit_sd`` (one number, or (n_modes,) per mode):
    (n_modes,) -> (n_modes,)."""
    lim = np.asarray(limit_sd, dtype=np.float64)
    return np.clip(np.asarray(params, dtype=np.float64), -lim, lim)


def _gammainc_lower(a: float, x: float) -> float:
    """Regularised lower incomplete gamma P(a, x) (series; continued fraction for large x)."""
    if x <= 0:
        return 0.0
    gln = math.lgamma(a)
    if x < a + 1.0:
        term = total = 1.0 / a
        ap = a
        for _ in range(10000):
            ap += 1.0
            term *= x / ap
            total += term
            if abs(term) < abs(total) * 1e-15:
                break
        return total * math.exp(-x + a * math.log(x) - gln)
    # Lentz continued fraction for Q(a, x)
    tiny = 1e-300
    b = x + 1.0 - a
    c = 1.0 / tiny
    d = 1.0 / b
    h = d
    for i in range(1, 10000):
        an = -i * (i - a)
        b += 2.0
        d = an * d + b
        d = tiny if abs(d) < tiny else d
        c = b + an / c
        c = tiny if abs(c) < tiny else c
        d = 1.0 / d
        delta = d * c
        h *= delta
        if abs(delta - 1.0) < 1e-15:
            break
    return 1.0 - math.exp(-x + a * math.log(x) - gln) * h


def chi2_radius(n_modes: int, limit_sd: float = 3.0) -> float:
    """The Mahalanobis radius holding the probability ``+-limit_sd`` holds in one dimension.

    For ``n_modes`` independent standard-normal parameters, the ellipsoid ``|p| <= r`` with
    ``r**2`` the chi-square quantile (``n_modes`` degrees of freedom) at probability
    ``erf(limit_sd / sqrt 2)``. For one mode it is ``limit_sd`` itself; for 3 sd and ten
    modes about 5.2.

    Remembered per ``(n_modes, limit_sd)``: the bisection costs 2-5 ms, and the joint limit
    asks for the same radius on every frame (twice: shape and appearance).
    """
    return _chi2_radius(int(n_modes), float(limit_sd))


@functools.lru_cache(maxsize=256)
def _chi2_radius(n: int, limit_sd: float) -> float:
    if n <= 0:
        return float(limit_sd)
    if n == 1:
        return float(limit_sd)
    prob = math.erf(float(limit_sd) / math.sqrt(2.0))
    lo, hi = 0.0, max(4.0 * n, float(limit_sd) ** 2 * 4.0) + 100.0
    for _ in range(200):
        mid = 0.5 * (lo + hi)
        if _gammainc_lower(n / 2.0, mid / 2.0) < prob:
            lo = mid
        else:
            hi = mid
    return math.sqrt(0.5 * (lo + hi))


def limit_joint(params: np.ndarray, radius: float) -> np.ndarray:
    """Scale ``params`` (sd) back onto the sphere ``|p| = radius`` if outside it (the
    parameters are in sd, so this is the Mahalanobis ellipsoid of the training data)."""
    p = np.asarray(params, dtype=np.float64)
    r = float(np.linalg.norm(p))
    return p * (float(radius) / r) if r > radius else p.copy()


def limit_params(
    params: np.ndarray, limit_sd: float = 3.0, joint_limit: bool | float = False
) -> np.ndarray:
    """Clamp each mode to ``+-limit_sd``; with ``joint_limit`` also pull the vector into the
    ellipsoid of radius :func:`chi2_radius` (``True``) or of the given radius (a float).

    Both are applied (per mode first): shrinking toward the mean cannot break the per-mode
    limit, so the result satisfies both.
    """
    p = clamp_params(params, limit_sd)
    if joint_limit is True or (isinstance(joint_limit, (bool, np.bool_)) and joint_limit):
        p = limit_joint(p, chi2_radius(len(p), limit_sd))
    elif not isinstance(joint_limit, (bool, np.bool_)) and joint_limit:
        p = limit_joint(p, float(joint_limit))
    return p


# ---------------------------------------------------------------------------- fold guard

IBUG68_INNER_LIP_PAIRS = np.array([[61, 67], [62, 66], [63, 65]], dtype=np.int32)
"""(upper, lower) inner-lip point pairs of the iBUG-68 layout (0-based)."""


def lip_pairs_for(template: Template) -> np.ndarray:
    """(k, 2) int32 (upper, lower) inner-lip point pairs of a template.

    Taken from groups ``inner_lip_upper`` / ``inner_lip_lower`` (paired in order) when the
    template has them, else the iBUG-68 pairs for a 68-point template, else none.
    """
    g = template.groups
    for up, lo in (("inner_lip_upper", "inner_lip_lower"), ("upper_inner_lip", "lower_inner_lip")):
        if up in g and lo in g and len(g[up]) == len(g[lo]):
            return np.stack([g[up], g[lo]], 1).astype(np.int32)
    if template.n_points == 68:
        return IBUG68_INNER_LIP_PAIRS.copy()
    return np.zeros((0, 2), dtype=np.int32)


@dataclass
class FoldGuard:
    """What counts as a folded mesh for one shape model (checked in the model frame).

    Attributes
    ----------
    reference : (n_points, 2) the unfolded reference (the mean shape)
    triangles : (n_triangles, 3) int32
    checked : (n_triangles,) bool, triangles whose reference area is big enough for their
        orientation to mean something (slivers of the mean, e.g. a closed mouth, are left to
        the lip test)
    lip_pairs : (k, 2) int32, (upper, lower) inner-lip points
    lip_tolerance : float, model-frame pixels the upper inner lip may sit below the lower
        one before it counts as crossed (beyond any crossing already in the mean)
    min_area_ratio : float, a triangle smaller than this fraction of its reference area
        counts as collapsed
    """

    reference: np.ndarray
    triangles: np.ndarray
    checked: np.ndarray
    lip_pairs: np.ndarray
    lip_tolerance: float
    min_area_ratio: float = 1e-3

    _ref_area: np.ndarray = field(init=False, repr=False)
    _ref_total: float = field(init=False, repr=False)

    _lean: dict[str, Any] = field(init=False, repr=False)

    def __post_init__(self) -> None:
        self._ref_area = signed_areas(self.reference, self.triangles)
        self._ref_total = float(np.abs(self._ref_area).sum())
        # what _FoldTest takes from the guard: the same numbers, arranged for a flat shape
        r = self._ref_area
        tri = np.asarray(self.triangles).reshape(-1, 3).astype(np.intp)
        xy = np.stack([2 * tri, 2 * tri + 1], axis=2).reshape(-1, 6).T  # ax, ay, bx, ...
        self._lean = {
            "corners": np.ascontiguousarray(xy),
            "ref_sign": np.sign(r),
            "ref_collapse": self.min_area_ratio * np.abs(r),
            "tri_mask": np.asarray(self.checked, dtype=bool) & (r != 0),
            "pairs": np.asarray(self.lip_pairs).reshape(-1, 2).astype(np.intp),
        }

    @classmethod
    def for_model(
        cls, shape: ShapeModel, template: Template, min_area_ratio: float = 1e-3
    ) -> FoldGuard:
        ref = np.asarray(shape.mean, dtype=np.float64)
        tri = template.triangles
        area = np.abs(signed_areas(ref, tri))
        med = float(np.median(area)) if len(area) else 0.0
        checked = area > 1e-3 * med
        fs = float((ref.max(0) - ref.min(0)).mean())
        pairs = lip_pairs_for(template)
        base = 0.0
        if len(pairs):
            base = max(0.0, float((ref[pairs[:, 0], 1] - ref[pairs[:, 1], 1]).max()))
        return cls(ref, tri, checked, pairs, base + 0.005 * fs, min_area_ratio)

    def folded_triangles(self, points: np.ndarray) -> np.ndarray:
        """(n_triangles,) bool: flipped or collapsed relative to the reference (the test of
        :func:`studio.core.render_cpu.folded_triangles`, with the reference's areas
        precomputed), among the ``checked`` triangles."""
        a = signed_areas(points, self.triangles)
        r = self._ref_area
        scale = float(np.abs(a).sum()) / self._ref_total if self._ref_total > 0 else 1.0
        flipped = np.sign(a) != np.sign(r)
        collapsed = np.abs(a) < self.min_area_ratio * np.abs(r) * scale
        return self.checked & (r != 0) & (flipped | collapsed)

    def lips_crossed(self, points: np.ndarray) -> np.ndarray:
        """(k,) bool per lip pair: the upper inner lip below the lower one (model-frame y,
        which points down the face: the model frame keeps the training faces' upright
        orientation)."""
        p = np.asarray(points, dtype=np.float64)
        if not len(self.lip_pairs):
            return np.zeros(0, dtype=bool)
        return (p[self.lip_pairs[:, 0], 1] - p[self.lip_pairs[:, 1], 1]) > self.lip_tolerance

    def problems(self, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """``(folded_triangles, lips_crossed)`` boolean masks for a model-frame shape."""
        return self.folded_triangles(points), self.lips_crossed(points)

    def is_folded(
        self, points: np.ndarray, allowed: tuple[np.ndarray, np.ndarray] | None = None
    ) -> bool:
        """True when a triangle is flipped or collapsed or the inner lips cross, ignoring
        the problems in ``allowed`` (masks as from :meth:`problems`)."""
        tri, lips = self.problems(points)
        if allowed is not None:
            tri = tri & ~allowed[0]
            lips = lips & ~allowed[1]
        return bool(tri.any() or lips.any())


class _FoldTest:
    """``guard.is_folded(shape.instance(p), allowed)`` for many ``p`` of one shape model.

    What does not change between the calls (the mean, the modes times their sd, the
    reference's signs and collapse thresholds, the vertex indices, the masks of the
    checked and the allowed problems) is taken once, and each call does the same
    arithmetic as :meth:`ShapeModel.instance` and :meth:`FoldGuard.problems` on the same
    numbers, so the answers are the same bit for bit. The fold guard's bisection asks 21
    times per folded frame; through the public methods that cost ~90 us each (speaker-f at
    gain 1.5 folds on a quarter of its frames: ~1.9 ms per such frame).
    """

    def __init__(
        self,
        shape: ShapeModel,
        guard: FoldGuard,
        allowed: tuple[np.ndarray, np.ndarray] | None,
    ):
        self.n_modes = shape.n_modes
        # float64 as signed_areas takes it (the instance is float64 whenever there are modes)
        self.mean = np.asarray(shape.mean, dtype=np.float64).reshape(-1)
        self.sd = shape.sd
        self.components = shape.components
        lean = guard._lean
        self.corners = lean["corners"]
        self.ref_total = guard._ref_total
        self.ref_sign, self.ref_collapse = lean["ref_sign"], lean["ref_collapse"]
        tri_mask, pairs = lean["tri_mask"], lean["pairs"]
        if allowed is not None:
            tri_mask = tri_mask & ~allowed[0]
            pairs = pairs[~np.asarray(allowed[1], dtype=bool)]  # only the pairs not allowed
        self.tri_mask = tri_mask
        self.upper, self.lower = 2 * pairs[:, 0] + 1, 2 * pairs[:, 1] + 1  # their y
        self.lip_tolerance = guard.lip_tolerance

    def __call__(self, params: np.ndarray) -> bool:
        s = self.mean
        if self.n_modes:  # ShapeModel.instance
            p = params[: self.n_modes]
            s = s + (p * self.sd[: len(p)]) @ self.components[: len(p)]
        # FoldGuard.lips_crossed (count_nonzero: ndarray.any costs ~5 us in Python here)
        if len(self.upper) and np.count_nonzero(
            s.take(self.upper) - s.take(self.lower) > self.lip_tolerance
        ):
            return True
        ax, ay, bx, by, cx, cy = s.take(self.corners)  # FoldGuard.folded_triangles
        a = 0.5 * ((bx - ax) * (cy - ay) - (cx - ax) * (by - ay))
        size = np.abs(a)
        scale = float(size.sum()) / self.ref_total if self.ref_total > 0 else 1.0
        bad = (np.sign(a) != self.ref_sign) | (size < self.ref_collapse * scale)
        return bool(np.count_nonzero(bad & self.tri_mask))


def unfold_shape_params(
    shape: ShapeModel,
    shape_params: np.ndarray,
    guard: FoldGuard,
    allowed: tuple[np.ndarray, np.ndarray] | None = None,
    iterations: int = 20,
    toward: np.ndarray | None = None,
) -> tuple[np.ndarray, float]:
    """Shrink ``shape_params`` toward ``toward`` (the mean by default) until the
    model-frame shape is unfolded.

    Bisection on the factor ``t`` in [0, 1] of ``r + t * (shape_params - r)`` with ``r =
    toward`` (which must be unfolded: the mean is by construction, the neutral face of
    :func:`neutral_shape_params` is checked where it is made); returns the parameters and
    ``t`` (1.0 when nothing was folded). The result is always unfolded; it is within
    ``2**-iterations`` of the largest unfolded factor on the bisection's path.

    ``allowed`` (masks from :meth:`FoldGuard.problems`) names folds to tolerate, e.g. those
    already in the tracked face: a manipulation should not make a face worse, but a face
    that is folded as tracked is left as tracked at gain 1.
    """
    p = np.asarray(shape_params, dtype=np.float64)
    is_folded = _FoldTest(shape, guard, allowed)
    if not is_folded(p):
        return p.copy(), 1.0
    r = np.zeros_like(p) if toward is None else np.asarray(toward, dtype=np.float64)
    d = p - r
    lo, hi = 0.0, 1.0
    for _ in range(int(iterations)):
        mid = 0.5 * (lo + hi)
        if is_folded(r + mid * d):
            hi = mid
        else:
            lo = mid
    return r + lo * d, lo


def neutral_shape_params(shape: ShapeModel, template: Template) -> np.ndarray:
    """(n_modes,) sd: the neutral face the shape gain scales about.

    The mean shape with its inner lips closed: moved along the direction that closes the
    inner lips of :func:`lip_pairs_for` most per sd (the minimum-norm direction of their
    average gap, the least unlikely change of the mean) until they meet, i.e. until the
    first pair touches (upper lip at the lower one's model-frame height), or, when the
    lips overlap in the mean, until the last overlapping pair parts; then back toward the
    mean as far as the fold guard needs (:func:`unfold_shape_params`: lips that touch
    collapse the inner-mouth triangles of a mean whose mouth is open, which the guard
    counts as folded, so they stop a fraction of a pixel apart). A template without inner
    lips, or a model whose modes do not move them, has the mean (zeros) as its neutral
    face.

    Why not the mean: the mean of a talking face's training frames has a half-open mouth,
    and a gain above 1 about it sends each closed mouth through closed (where the fold
    guard stops it), so the mouth's movement grows less than the gain; about a closed
    mouth it grows by the gain. Each pair's gap is linear in the parameters, ``gap_k(p) =
    gap_k(0) + J_k p``; with ``j`` the mean of the ``J_k`` and ``d = j / |j|^2`` (one unit
    of average gap), the neutral face is ``t d`` with ``t = min_k -gap_k(0) / (J_k d)``
    over the pairs that ``d`` closes. One direction, not one constraint per pair: the
    pairs of a mean need not close together along the model's modes (closing each exactly
    can take tens of sd of unrelated modes).
    """
    k = shape.n_modes
    pairs = lip_pairs_for(template)
    out = np.zeros(k)
    if k == 0 or not len(pairs):
        return out
    mean = np.asarray(shape.mean, dtype=np.float64)
    gap0 = mean[pairs[:, 0], 1] - mean[pairs[:, 1], 1]  # upper minus lower y: < 0 open
    C = shape.components.reshape(k, -1, 2) * shape.sd[:, None, None]  # per sd
    J = C[:, pairs[:, 0], 1].T - C[:, pairs[:, 1], 1].T  # (n_pairs, k)
    j = J.mean(0)
    jj = float(j @ j)
    fs = float((mean.max(0) - mean.min(0)).mean())
    if jj <= (1e-9 * fs) ** 2:
        return out
    d = j / jj
    rate = J @ d  # each pair's gap per unit of d (1 on average)
    closing = rate > 1e-6
    if not closing.any():
        return out
    t = float(np.min(-gap0[closing] / rate[closing]))
    n, _ = unfold_shape_params(shape, t * d, FoldGuard.for_model(shape, template))
    return n


# ============================================================================ copy and map


def model_fingerprint(model: AAM) -> str:
    """A short hash of what a transfer depends on: template, shape and colour appearance."""
    h = hashlib.sha256()
    h.update(model.template.fingerprint().encode())
    for a in (model.shape.mean, model.shape.components, model.shape.sd, model.base.base_points):
        h.update(np.ascontiguousarray(a, dtype="<f8").tobytes())
    for s in model.appearance.segments:
        h.update(s.name.encode())
        h.update(np.ascontiguousarray(s.pixel_index, dtype="<i8").tobytes())
        for a in (s.pca.mean, s.pca.components, s.pca.sd):
            h.update(np.ascontiguousarray(a, dtype="<f8").tobytes())
    return h.hexdigest()[:16]


def check_same_template(source: AAM, target: AAM) -> None:
    """Raise :class:`TemplateError` unless both models are built on the same template."""
    fs, ft = source.template.fingerprint(), target.template.fingerprint()
    if fs != ft:
        raise TemplateError(
            f"cannot transfer between models on different templates: source "
            f"{source.meta.get('person', '') or 'model'!r} uses {source.template.name!r} "
            f"({source.template.n_points} points, fingerprint {fs}), target "
            f"{target.meta.get('person', '') or 'model'!r} uses {target.template.name!r} "
            f"({target.template.n_points} points, fingerprint {ft}); rebuild one of them on "
            f"the other's template"
        )


def frame_alignment(source: AAM, target: AAM) -> np.ndarray:
    """(4,) similarity taking the source's model frame onto the target's: the Procrustes
    fit of the source mean shape onto the target mean shape."""
    return fit_similarity(source.shape.mean, target.shape.mean)


def _linear(q: np.ndarray) -> np.ndarray:
    return similarity_matrix(q)[:2, :2]


def _aligned_components(source: ShapeModel, q: np.ndarray) -> tuple[np.ndarray, float]:
    """Source shape modes rotated into the target frame (still orthonormal) and the scale."""
    m = _linear(q)
    scale = float(math.sqrt(abs(np.linalg.det(m))))
    rot = m / scale if scale > 0 else np.eye(2)
    k = source.n_modes
    comps = source.components.reshape(k, -1, 2) @ rot.T
    return comps.reshape(k, -1), scale


def _same_frame(a: BaseFrame, b: BaseFrame) -> bool:
    return (
        tuple(a.shape) == tuple(b.shape)
        and a.base_points.shape == b.base_points.shape
        and np.array_equal(a.base_points, b.base_points)
        and np.array_equal(a.triangles, b.triangles)
    )


def _nearest_inside(mask: np.ndarray) -> np.ndarray:
    """(h, w) flat index of the nearest ``mask`` pixel for every pixel (itself inside)."""
    seeds = np.where(mask, 0, 255).astype(np.uint8)
    _, labels = cv2.distanceTransformWithLabels(
        seeds, cv2.DIST_L2, 5, labelType=cv2.DIST_LABEL_PIXEL
    )
    rows, cols = np.nonzero(mask)
    lut = np.zeros(int(labels.max()) + 1, dtype=np.int64)
    lut[labels[rows, cols]] = rows * mask.shape[1] + cols
    return lut[labels]


def _bilinear(image: np.ndarray, xy: np.ndarray) -> np.ndarray:
    """Sample (h, w, k) at (m, 2) float64 positions, edges clamped: (m, k) float64."""
    h, w = image.shape[:2]
    x = np.clip(xy[:, 0], 0.0, w - 1.0)
    y = np.clip(xy[:, 1], 0.0, h - 1.0)
    x0 = np.minimum(np.floor(x).astype(np.int64), w - 2 if w > 1 else 0)
    y0 = np.minimum(np.floor(y).astype(np.int64), h - 2 if h > 1 else 0)
    fx = (x - x0)[:, None]
    fy = (y - y0)[:, None]
    x1 = np.minimum(x0 + 1, w - 1)
    y1 = np.minimum(y0 + 1, h - 1)
    return (
        image[y0, x0] * (1 - fx) * (1 - fy)
        + image[y0, x1] * fx * (1 - fy)
        + image[y1, x0] * (1 - fx) * fy
        + image[y1, x1] * fx * fy
    )


def resample_appearance(appearance: AppearanceModel, base: BaseFrame) -> AppearanceModel:
    """The same appearance model (means, modes, variances, segments) expressed in another
    base frame with the same mesh, e.g. another model's.

    Each target pixel lies in a triangle; the same barycentric position in the source base
    frame is sampled bilinearly, using only the source pixels of the pixel's own segment
    (outside them the nearest segment pixel's value), so segments do not bleed into each
    other. The resampled components are no longer exactly orthonormal; the result is for
    synthesis (``instance``) and inner products, not for projection.
    """
    src = appearance.base
    if not np.array_equal(src.triangles, base.triangles):
        raise TemplateError("cannot resample an appearance model onto a different mesh")
    if _same_frame(src, base):
        return AppearanceModel(base, appearance.channels, list(appearance.segments))
    c = appearance.channels
    h, w = src.shape
    tri = base.triangles
    # target pixels in source base-frame coordinates (float64, exact barycentric)
    xy = np.einsum("mk,mkd->md", base.bary, src.base_points[tri[base.tri_index]])
    segs = []
    for s in appearance.segments:
        tris = np.unique(src.tri_index[s.pixel_index])
        tgt_idx = np.flatnonzero(np.isin(base.tri_index, tris))
        mask = np.zeros((h, w), dtype=bool)
        mask[src.pixels[s.pixel_index, 0], src.pixels[s.pixel_index, 1]] = True
        nearest = _nearest_inside(mask).reshape(-1)
        k = s.pca.n_modes
        rows = np.concatenate([s.pca.mean[None], s.pca.components])  # (1 + k, m_s * c)
        vals = (
            rows.reshape(1 + k, len(s.pixel_index), c)
            .transpose(1, 0, 2)
            .reshape(len(s.pixel_index), -1)
        )
        img = np.zeros((h * w, vals.shape[1]))
        flat = src.pixels[s.pixel_index, 0] * w + src.pixels[s.pixel_index, 1]
        img[flat] = vals
        img = img[nearest].reshape(h, w, -1)
        out = _bilinear(img, xy[tgt_idx])  # (m_t, (1 + k) * c)
        out = out.reshape(len(tgt_idx), 1 + k, c).transpose(1, 0, 2).reshape(1 + k, -1)
        pca = PCA(out[0], out[1:], s.pca.variances.copy(), s.pca.total_variance)
        segs.append(SegmentAppearance(s.name, tgt_idx, pca))
    return AppearanceModel(base, c, segs)


def copy_model(source: AAM, target: AAM) -> AAM:
    """The AAM that renders the *source's* parameters on the *target's* identity (eq. 6).

    Shape: ``s = s0_target + M (S_source p)`` with ``M`` the linear part of
    :func:`frame_alignment` (so ``s - s0_target = M (s_source - s0_source)``). Appearance:
    ``A = A0_target + resample(A_source - A0_source)`` in the target's base frame.
    The parameters keep the source's meaning and sd units, so the source's limits and gains
    apply unchanged. The returned model renders (``shape_instance``, ``appearance_image``)
    but has no fit levels: it is not for tracking.

    Its fill patches (:mod:`studio.core.fill_patches`) are the target's: a copy shows the
    target's face, and the patches are the target's labelled frames shape-normalised to
    the target's base frame and mean shape, which are the copy's own; the video render
    compares the copy's shape with the target's labelled shapes in that frame to pick one.
    """
    check_same_template(source, target)
    q = frame_alignment(source, target)
    comps, scale = _aligned_components(source.shape, q)
    tmean = target.shape.mean.reshape(-1)
    pca = PCA(
        tmean.copy(),
        comps,
        source.shape.pca.variances * scale**2,
        source.shape.pca.total_variance * scale**2,
    )
    shape = ShapeModel(mean=target.shape.mean.copy(), pca=pca)
    res = resample_appearance(source.appearance, target.base)
    tgt_mean = target.appearance.mean  # (m_t, c)
    segs = []
    for s in res.segments:
        m = tgt_mean[s.pixel_index].reshape(-1)
        segs.append(
            SegmentAppearance(
                s.name,
                s.pixel_index,
                PCA(m, s.pca.components, s.pca.variances, s.pca.total_variance),
            )
        )
    # target pixels no source segment covers keep the target's mean
    covered = np.zeros(target.base.n_pixels, dtype=bool)
    for s in segs:
        covered[s.pixel_index] = True
    if not covered.all():
        idx = np.flatnonzero(~covered)
        c = target.appearance.channels
        segs.append(
            SegmentAppearance(
                "uncovered",
                idx,
                PCA(tgt_mean[idx].reshape(-1), np.zeros((0, len(idx) * c)), np.zeros(0), 0.0),
            )
        )
    appearance = AppearanceModel(
        target.base, target.appearance.channels, segs, blend_px=source.appearance.blend_px
    )
    meta = {
        "person": target.meta.get("person", ""),
        "copy_of": model_fingerprint(source),
        "copy_onto": model_fingerprint(target),
        "source_person": source.meta.get("person", ""),
    }
    return AAM(
        template=target.template,
        shape=shape,
        appearance=appearance,
        fit_levels=[],
        training_shape_params=source.training_shape_params,
        training_appearance_params=source.training_appearance_params,
        training_poses=source.training_poses,
        meta=meta,
        fill_patches=target.fill_patches,
    )


@dataclass
class Transfer:
    """The precomputed map from a source model's parameters to a target's (eq. 7).

    Attributes
    ----------
    R_shape : (n_target_shape, n_source_shape) inner products ``T^T S`` of the target's and
        the source's shape modes, the source's rotated into the target's model frame
    R_app : (n_target_app, n_source_app) inner products of the target's colour appearance
        basis and the source's basis resampled into the target's base frame
    shape_scale : the scale of the frame alignment (source model-frame pixels to target's)
    alignment : (4,) similarity from the source's model frame to the target's
    source_shape_sd, target_shape_sd, source_app_sd, target_app_sd : (k,) training sd
    source_fingerprint, target_fingerprint : :func:`model_fingerprint` of the two models

    In raw units the map is ``p_t = scale * R_shape p_s`` and ``lambda_t = R_app lambda_s``;
    :attr:`shape_matrix` and :attr:`app_matrix` are the same in sd units.
    """

    R_shape: np.ndarray
    R_app: np.ndarray
    shape_scale: float
    alignment: np.ndarray
    source_shape_sd: np.ndarray
    target_shape_sd: np.ndarray
    source_app_sd: np.ndarray
    target_app_sd: np.ndarray
    source_fingerprint: str
    target_fingerprint: str
    shape_matrix: np.ndarray = field(init=False, repr=False)
    app_matrix: np.ndarray = field(init=False, repr=False)

    def __post_init__(self) -> None:
        self.shape_matrix = (
            self.shape_scale * self.R_shape * self.source_shape_sd[None, :]
        ) / self.target_shape_sd[:, None]
        self.app_matrix = (self.R_app * self.source_app_sd[None, :]) / self.target_app_sd[:, None]

    def apply(
        self, shape_params: np.ndarray, appearance_params: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray]:
        """Source parameters (sd) to target parameters (sd), unclamped."""
        return (
            self.shape_matrix @ np.asarray(shape_params, dtype=np.float64),
            self.app_matrix @ np.asarray(appearance_params, dtype=np.float64),
        )

    def pose_to_target(self, pose: np.ndarray) -> np.ndarray:
        """A source pose (model frame to image) as the target's (its model frame to image),
        so the target face lands where the source face was."""
        return pose_to_target_frame(pose, self.alignment)

    def matches(self, source: AAM, target: AAM) -> bool:
        return (
            model_fingerprint(source) == self.source_fingerprint
            and model_fingerprint(target) == self.target_fingerprint
        )

    def to_arrays(self) -> dict[str, np.ndarray]:
        """Plain arrays for an .npz cache (fingerprints as 0-d unicode arrays)."""
        return {
            "R_shape": self.R_shape,
            "R_app": self.R_app,
            "shape_scale": np.array(self.shape_scale),
            "alignment": self.alignment,
            "source_shape_sd": self.source_shape_sd,
            "target_shape_sd": self.target_shape_sd,
            "source_app_sd": self.source_app_sd,
            "target_app_sd": self.target_app_sd,
            "source_fingerprint": np.array(self.source_fingerprint),
            "target_fingerprint": np.array(self.target_fingerprint),
        }

    @classmethod
    def from_arrays(cls, a: Mapping[str, np.ndarray]) -> Transfer:
        return cls(
            R_shape=np.asarray(a["R_shape"], dtype=np.float64),
            R_app=np.asarray(a["R_app"], dtype=np.float64),
            shape_scale=float(a["shape_scale"]),
            alignment=np.asarray(a["alignment"], dtype=np.float64),
            source_shape_sd=np.asarray(a["source_shape_sd"], dtype=np.float64),
            target_shape_sd=np.asarray(a["target_shape_sd"], dtype=np.float64),
            source_app_sd=np.asarray(a["source_app_sd"], dtype=np.float64),
            target_app_sd=np.asarray(a["target_app_sd"], dtype=np.float64),
            source_fingerprint=str(a["source_fingerprint"]),
            target_fingerprint=str(a["target_fingerprint"]),
        )


def pose_to_target_frame(pose: np.ndarray, alignment: np.ndarray) -> np.ndarray:
    """``N(.; pose) o A^-1``: a pose of the source's model frame as one of the target's."""
    return compose_similarity(np.asarray(pose, dtype=np.float64), invert_similarity(alignment))


def build_transfer(source: AAM, target: AAM) -> Transfer:
    """Precompute the map from ``source``'s parameters to ``target``'s (paper eq. 7).

    The mean shapes are Procrustes-aligned first so both shape bases live in the target's
    model frame; the source's appearance basis images are resampled into the target's base
    frame. Computed once per pair; sign flips between the bases are handled by the inner
    products. Raises :class:`TemplateError` for models on different templates.
    """
    check_same_template(source, target)
    q = frame_alignment(source, target)
    comps, scale = _aligned_components(source.shape, q)
    R_shape = target.shape.components @ comps.T
    res = resample_appearance(source.appearance, target.base)
    R_app = target.appearance.basis() @ res.basis().T
    return Transfer(
        R_shape=R_shape,
        R_app=R_app,
        shape_scale=scale,
        alignment=q,
        source_shape_sd=source.shape.sd.copy(),
        target_shape_sd=target.shape.sd.copy(),
        source_app_sd=source.appearance.sd.copy(),
        target_app_sd=target.appearance.sd.copy(),
        source_fingerprint=model_fingerprint(source),
        target_fingerprint=model_fingerprint(target),
    )


def apply_transfer(
    transfer: Transfer, shape_params: np.ndarray, appearance_params: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """:meth:`Transfer.apply` as a function."""
    return transfer.apply(shape_params, appearance_params)


# ============================================================================ temporal


class OneEuroFilter:
    """One-euro low-pass filter over a vector of parameters (Casiez et al. 2012).

    The cutoff rises with the (filtered) speed, ``cutoff = min_cutoff + beta * |dx/dt|``,
    so slow jitter is smoothed hard and fast movement follows with little lag. Each element
    of the vector is filtered independently.
    """

    def __init__(self, min_cutoff: float = 1.0, beta: float = 0.0, d_cutoff: float = 1.0):
        if min_cutoff <= 0 or d_cutoff <= 0 or beta < 0:
            raise ValueError("one-euro filter needs min_cutoff > 0, d_cutoff > 0, beta >= 0")
        self.min_cutoff = float(min_cutoff)
        self.beta = float(beta)
        self.d_cutoff = float(d_cutoff)
        self.reset()

    def reset(self) -> None:
        self._x: np.ndarray | None = None
        self._dx: np.ndarray | None = None
        self._t: float | None = None

    @staticmethod
    def _alpha(cutoff: np.ndarray | float, dt: float) -> np.ndarray:
        tau = 1.0 / (2.0 * np.pi * np.asarray(cutoff, dtype=np.float64))
        return 1.0 / (1.0 + tau / dt)

    def __call__(self, x: np.ndarray, t: float) -> np.ndarray:
        """Filter the sample ``x`` (k,) taken at time ``t`` seconds; returns (k,)."""
        x = np.asarray(x, dtype=np.float64)
        if self._x is None or self._t is None or self._x.shape != x.shape:
            self._x, self._dx, self._t = x.copy(), np.zeros_like(x), float(t)
            return x.copy()
        dt = float(t) - self._t
        if dt <= 0:
            return self._x.copy()
        dx = (x - self._x) / dt
        a_d = self._alpha(self.d_cutoff, dt)
        self._dx = a_d * dx + (1 - a_d) * self._dx
        cutoff = self.min_cutoff + self.beta * np.abs(self._dx)
        a = self._alpha(cutoff, dt)
        self._x = a * x + (1 - a) * self._x
        self._t = float(t)
        return self._x.copy()


def one_euro(
    samples: np.ndarray,
    fps: float,
    min_cutoff: float = 1.0,
    beta: float = 0.0,
    d_cutoff: float = 1.0,
) -> np.ndarray:
    """Filter a whole (n_frames, k) series sampled at ``fps``."""
    f = OneEuroFilter(min_cutoff, beta, d_cutoff)
    X = np.asarray(samples, dtype=np.float64)
    return np.stack([f(x, i / float(fps)) for i, x in enumerate(X)]) if len(X) else X.copy()


class Delay:
    """A fixed delay of ``n_frames`` frames keyed by frame index.

    ``push(frame_index, value)`` returns the value pushed for frame ``frame_index -
    n_frames`` (or, when that frame was skipped, the latest earlier one; before any, the
    earliest value pushed: the stream starts held at its first value).
    """

    def __init__(self, n_frames: int):
        if int(n_frames) != n_frames or n_frames < 0:
            raise ValueError(f"delay must be a whole number of frames >= 0, got {n_frames!r}")
        self.n = int(n_frames)
        self._buf: deque[tuple[int, Any]] = deque()

    def reset(self) -> None:
        self._buf.clear()

    def push(self, frame_index: int, value: Any) -> Any:
        if self.n == 0:
            return value
        self._buf.append((int(frame_index), value))
        want = int(frame_index) - self.n
        # drop entries no later output can need: keep the latest one at or before ``want``
        while len(self._buf) > 1 and self._buf[1][0] <= want:
            self._buf.popleft()
        return self._buf[0][1]


@dataclass(frozen=True)
class Smoothing:
    """One-euro filter settings (Casiez et al. 2012): cutoffs in Hz, beta in 1/sd."""

    min_cutoff: float = 1.0
    beta: float = 0.0
    d_cutoff: float = 1.0

    def __post_init__(self) -> None:
        for n in ("min_cutoff", "beta", "d_cutoff"):
            object.__setattr__(self, n, finite_float(getattr(self, n), f"smoothing {n}"))
        if self.min_cutoff <= 0 or self.d_cutoff <= 0 or self.beta < 0:
            raise ValueError("smoothing needs min_cutoff > 0, d_cutoff > 0 and beta >= 0")


@dataclass(frozen=True)
class Ramp:
    """A smooth (raised-cosine, :func:`ease`) change of the gain from ``from_gain`` to
    ``to_gain`` over ``duration_s`` seconds (>= 0), starting at ``start_s`` seconds of the
    clip; constant before and after."""

    from_gain: float
    to_gain: float
    duration_s: float
    start_s: float = 0.0

    def __post_init__(self) -> None:
        for n in ("from_gain", "to_gain", "duration_s", "start_s"):
            object.__setattr__(self, n, finite_float(getattr(self, n), f"ramp {n}"))
        if self.duration_s < 0:
            raise ValueError(f"ramp duration_s must be >= 0, got {self.duration_s}")

    def value(self, t: float) -> float:
        return ramp_value(self, t)


def ease(u: float) -> float:
    """The transition curve of ramps and live gain changes: 0 at ``u <= 0``, 1 at
    ``u >= 1``, ``(1 - cos(pi u)) / 2`` between (zero slope at both ends, so a gain change
    starts and ends smoothly)."""
    if u <= 0.0:
        return 0.0
    if u >= 1.0:
        return 1.0
    return 0.5 - 0.5 * math.cos(math.pi * u)


def ramp_value(ramp: Ramp, t: float) -> float:
    """The ramp's gain at time ``t`` seconds: exactly ``from_gain`` up to ``start_s`` and
    exactly ``to_gain`` from ``start_s + duration_s`` on, :func:`ease` between."""
    t = float(t)
    if t <= ramp.start_s:
        return float(ramp.from_gain)
    if ramp.duration_s <= 0 or t >= ramp.start_s + ramp.duration_s:
        return float(ramp.to_gain)
    w = ease((t - ramp.start_s) / ramp.duration_s)
    return float(ramp.from_gain + (ramp.to_gain - ramp.from_gain) * w)


# ============================================================================ composition


def _as_setting(cls: type, value: Any) -> Any:
    if value is None or isinstance(value, cls):
        return value
    if isinstance(value, Mapping):
        return cls(**value)
    if dataclasses.is_dataclass(value):
        return cls(**dataclasses.asdict(value))
    if isinstance(value, (tuple, list)):
        return cls(*value)
    raise ValueError(f"expected {cls.__name__} settings, got {value!r}")


def _ro(a: Any) -> np.ndarray:
    arr = np.array([] if a is None else a, dtype=np.float64).reshape(-1)
    arr.flags.writeable = False
    return arr


def finite_float(value: Any, name: str) -> float:
    """``value`` as a finite float, else ``ValueError`` naming the setting ``name`` (a bool
    is not a number here: ``true`` in a settings file is a mistake, not a gain of 1)."""
    if isinstance(value, (bool, np.bool_)):
        raise ValueError(f"{name} must be a number, got {value!r}")
    try:
        v = float(value)
    except (TypeError, ValueError):
        raise ValueError(f"{name} must be a number, got {value!r}") from None
    if not math.isfinite(v):
        raise ValueError(f"{name} must be finite, got {v}")
    return v


def _mode_array(value: Any, name: str) -> np.ndarray:
    """(k,) read-only float64, without trailing neutral entries (1 for gains, 0 for
    offsets: modes beyond the list take those), so equal settings have equal arrays."""
    arr = np.array([] if value is None else value, dtype=np.float64)
    if arr.ndim > 1:
        raise ValueError(f"{name} must be 1-D, got shape {arr.shape}")
    arr = arr.reshape(-1)
    if not np.all(np.isfinite(arr)):
        raise ValueError(f"{name} must be finite")
    neutral = 1.0 if name.endswith("_gains") else 0.0
    keep = np.flatnonzero(arr != neutral)
    return _ro(arr[: keep[-1] + 1 if len(keep) else 0])


@dataclass(frozen=True, eq=False)
class Manipulation:
    """The numeric manipulation settings (field names as in ``studio.document``'s).

    Attributes
    ----------
    shape_gain, appearance_gain : float
        alpha and beta of eq. 4, 5: 1 gives the tracked face, 2 doubles every deviation
        from the reference, 0 gives the reference: the neutral face for the shape (see
        ``gain_reference``), the mean for the appearance.
    gain_reference : "neutral" or "mean"
        What the shape gain scales about: the neutral face (:func:`neutral_shape_params`,
        the mean with the inner lips closed; the default) or the model mean (the paper's
        eq. 4; settings records written before this setting existed were made about the
        mean: give "mean" to reproduce them exactly).
    limit_mode : "gain" or "training"
        What ``limit_sd`` bounds (:data:`LIMIT_MODES`): "gain" (the default) the offsets,
        the gain being honoured and a tracked face never pulled back; "training" every
        mode, tracked face included, to +-limit_sd of the training data before and after
        the gains (the paper's clamp; records and projects written before this setting
        existed read as "training" with ``gain_reference="mean"``).
    pose_gain : float
        Gain on head movement about the reference pose (:func:`apply_pose_gain`).
    shape_mode_gains, appearance_mode_gains : (k,) float64
        Per-mode gains multiplying the global gain (missing modes 1; kept without trailing
        1s).
    shape_mode_offsets, appearance_mode_offsets : (k,) float64
        Per-mode offsets in sd added after the gains (missing modes 0; kept without
        trailing 0s).
    limit_sd : float
        With ``limit_mode="gain"``, after the gains each mode is clamped to +-limit_sd
        joined with its image under the gains (:func:`gain_limits`) and with the tracked
        value (a copy's or map's parameters are clamped to +-limit_sd before the gains as
        well); with "training", to +-limit_sd before and after the gains.
    joint_limit : bool or float
        Also limit the vector's Mahalanobis length: True for :func:`chi2_radius`, a number
        for that radius in sd.
    transfer_target : str or None
        The model the behaviour is carried onto (a name or path; the model itself is handed
        to :func:`prepare` / :class:`ManipulationPipeline`).
    transfer_mode : "copy" or "map"
    smoothing : Smoothing or None
        One-euro filtering of the tracked parameters and pose.
    delay_frames : int
        Delay of the face's shape and appearance (not the pose, which must follow the head
        in the frame the face is composited into).
    ramp : Ramp or None
        Its value at the frame's time multiplies ``shape_gain`` and ``appearance_gain``.
    """

    shape_gain: float = 1.0
    appearance_gain: float = 1.0
    pose_gain: float = 1.0
    shape_mode_gains: np.ndarray = field(default_factory=lambda: _ro(None))
    shape_mode_offsets: np.ndarray = field(default_factory=lambda: _ro(None))
    appearance_mode_gains: np.ndarray = field(default_factory=lambda: _ro(None))
    appearance_mode_offsets: np.ndarray = field(default_factory=lambda: _ro(None))
    limit_sd: float = 3.0
    joint_limit: bool | float = False
    transfer_target: str | None = None
    transfer_mode: str = "copy"
    smoothing: Smoothing | None = None
    delay_frames: int = 0
    ramp: Ramp | None = None
    gain_reference: str = "neutral"
    limit_mode: str = "gain"

    ARRAY_FIELDS = (
        "shape_mode_gains",
        "shape_mode_offsets",
        "appearance_mode_gains",
        "appearance_mode_offsets",
    )

    def __post_init__(self) -> None:
        s = object.__setattr__
        for n in ("shape_gain", "appearance_gain", "pose_gain", "limit_sd"):
            s(self, n, finite_float(getattr(self, n), n))
        if self.limit_sd <= 0:
            raise ValueError(f"limit_sd must be > 0, got {self.limit_sd}")
        for n in self.ARRAY_FIELDS:
            s(self, n, _mode_array(getattr(self, n), n))
        j = self.joint_limit
        if isinstance(j, (bool, np.bool_)):
            j = bool(j)
        elif isinstance(j, (int, float, np.integer, np.floating)):
            j = float(j)
            if not (j > 0 and math.isfinite(j)):
                raise ValueError(f"joint_limit must be True, False or a radius > 0, got {j}")
        else:
            raise ValueError(f"joint_limit must be True, False or a radius > 0, got {j!r}")
        s(self, "joint_limit", j)
        if self.transfer_mode not in TRANSFER_MODES:
            raise ValueError(f"transfer_mode must be 'copy' or 'map', got {self.transfer_mode!r}")
        if self.gain_reference not in GAIN_REFERENCES:
            raise ValueError(
                f"gain_reference must be 'neutral' or 'mean', got {self.gain_reference!r}"
            )
        if self.limit_mode not in LIMIT_MODES:
            raise ValueError(f"limit_mode must be 'gain' or 'training', got {self.limit_mode!r}")
        if self.transfer_target is not None:
            s(self, "transfer_target", str(self.transfer_target))
        s(self, "smoothing", _as_setting(Smoothing, self.smoothing))
        s(self, "ramp", _as_setting(Ramp, self.ramp))
        d = self.delay_frames
        if isinstance(d, bool) or int(d) != d or int(d) < 0:
            raise ValueError(f"delay_frames must be an integer >= 0, got {d!r}")
        s(self, "delay_frames", int(d))

    @classmethod
    def field_names(cls) -> tuple[str, ...]:
        return tuple(f.name for f in dataclasses.fields(cls))

    def replace(self, **changes: Any) -> Manipulation:
        unknown = set(changes) - set(self.field_names())
        if unknown:
            raise ValueError(f"no manipulation setting {sorted(unknown)}")
        return dataclasses.replace(self, **changes)

    def __eq__(self, other: object) -> bool:
        if not isinstance(other, Manipulation):
            return NotImplemented
        return self.to_dict() == other.to_dict()

    __hash__ = None  # type: ignore[assignment]

    @property
    def is_identity(self) -> bool:
        """True when the settings leave every in-limit face as tracked (whatever the
        limit policy and the gain reference, which matter only with gains)."""
        return self == Manipulation(
            limit_sd=self.limit_sd,
            limit_mode=self.limit_mode,
            gain_reference=self.gain_reference,
        )

    def to_dict(self) -> dict[str, Any]:
        """JSON-able settings (arrays as lists, smoothing and ramp as dicts)."""
        d: dict[str, Any] = {}
        for n in self.field_names():
            v = getattr(self, n)
            if isinstance(v, np.ndarray):
                v = v.tolist()
            elif isinstance(v, (Smoothing, Ramp)):
                v = dataclasses.asdict(v)
            d[n] = v
        return d

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> Manipulation:
        """Inverse of :meth:`to_dict` (also reads the document's ``Manipulation.to_dict``);
        missing keys take their defaults, unknown keys raise ``ValueError``."""
        unknown = set(d) - set(cls.field_names())
        if unknown:
            raise ValueError(f"unknown manipulation settings {sorted(unknown)}")
        return cls(**dict(d))

    @classmethod
    def coerce(cls, settings: Any) -> Manipulation:
        """This class from itself, a dict, or any object with ``to_dict()`` (the document's
        ``Manipulation``)."""
        if settings is None:
            return cls()
        if isinstance(settings, cls):
            return settings
        if isinstance(settings, Mapping):
            return cls.from_dict(settings)
        if hasattr(settings, "to_dict"):
            return cls.from_dict(settings.to_dict())
        raise TypeError(f"cannot read manipulation settings from {type(settings).__name__}")


@dataclass
class ManipulationState:
    """What :func:`manipulate_frame` needs besides the settings, computed once per job.

    Attributes
    ----------
    output_model : the model that renders the result (the source model; the target for
        "map"; :func:`copy_model` for "copy")
    transfer : Transfer or None (map only)
    alignment : (4,) source-to-target frame similarity, or None without a transfer
    guard : FoldGuard of ``output_model``
    source_guard : FoldGuard of the source model (the folds already in the tracked face
        are tolerated in the output)
    reference_pose : (4,) pose the pose gain scales about (source frame), or None for the
        source model's median training pose
    time_s : the frame's time (for the ramp); set per frame
    shape_reference : (n_shape_modes of ``output_model``,) sd, the neutral face
        (:func:`neutral_shape_params` of ``output_model``) the shape gain scales about when
        the settings' ``gain_reference`` is "neutral"; None for the mean always
    """

    output_model: AAM
    transfer: Transfer | None
    alignment: np.ndarray | None
    guard: FoldGuard
    source_guard: FoldGuard
    reference_pose: np.ndarray | None = None
    time_s: float = 0.0
    shape_reference: np.ndarray | None = None


def prepare(
    model: AAM,
    settings: Any,
    target_model: AAM | None = None,
    reference: np.ndarray | None = None,
    transfer: Transfer | None = None,
) -> ManipulationState:
    """Precompute the per-job state: the output model, the map, the fold guard.

    ``target_model`` is required when ``settings.transfer_target`` is set (and used only
    then). A cached ``transfer`` for the same pair may be passed in.
    """
    m = Manipulation.coerce(settings)
    tr = None
    alignment = None
    out = model
    if m.transfer_target is not None:
        if target_model is None:
            raise ValueError(
                f"the settings carry the face onto {m.transfer_target!r} but no target model "
                f"was given"
            )
        check_same_template(model, target_model)
        alignment = frame_alignment(model, target_model)
        if m.transfer_mode == "map":
            tr = (
                transfer
                if transfer is not None and transfer.matches(model, target_model)
                else build_transfer(model, target_model)
            )
            out = target_model
        else:
            out = copy_model(model, target_model)
    guard = FoldGuard.for_model(out.shape, out.template)
    source_guard = guard if out is model else FoldGuard.for_model(model.shape, model.template)
    ref = None if reference is None else np.asarray(reference, dtype=np.float64)
    shape_ref = neutral_shape_params(out.shape, out.template)
    return ManipulationState(
        out, tr, alignment, guard, source_guard, ref, shape_reference=shape_ref
    )


def _ramped(m: Manipulation, t: float) -> float:
    return 1.0 if m.ramp is None else ramp_value(m.ramp, t)


def manipulate_frame(
    model: AAM,
    shape_params: np.ndarray,
    app_params: np.ndarray,
    pose: np.ndarray,
    settings: Any,
    state: ManipulationState,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Manipulate one frame's parameters; a pure function of its arguments.

    Order: pose gain (source frame, about ``state.reference_pose``) -> transfer (map:
    ``R p``; copy: parameters unchanged, the output model renders them) -> for a copy or
    map, clamp to ``+-limit_sd`` -> gains (times the ramp at ``state.time_s``; the shape's
    about ``state.shape_reference``) -> clamp to :func:`gain_limits`, widened to hold the
    tracked values (:func:`limit_after_gains`; the joint limit widened with the gain) ->
    fold guard (toward the shape reference; folds already present in the tracked face are
    tolerated, so gain 1 leaves a face as tracked, in the limits or not). With
    ``limit_mode="training"`` every clamp is :func:`limit_params` (``+-limit_sd``, and the
    joint limit) and the tracked face is clamped before the gains too.

    Parameters
    ----------
    model : the source model (whose parameters ``shape_params``, ``app_params`` are)
    shape_params : (n_shape_modes,) sd; app_params : (n_appearance_modes,) sd
    pose : (4,) similarity of the source model frame to the image
    settings : Manipulation (or the document's, or a dict)
    state : from :func:`prepare`

    Returns
    -------
    shape_params, app_params : in ``state.output_model``'s modes, sd
    pose : (4,) similarity of ``state.output_model``'s model frame to the image
    """
    m = Manipulation.coerce(settings)
    p = np.asarray(shape_params, dtype=np.float64)
    lam = np.asarray(app_params, dtype=np.float64)
    q = np.asarray(pose, dtype=np.float64)
    allowed = state.source_guard.problems(model.shape.instance(p))
    if m.pose_gain != 1.0:
        ref = state.reference_pose
        if ref is None:
            ref = reference_pose(model.training_poses)
        q = apply_pose_gain(q, ref, m.pose_gain)
    if state.transfer is not None:
        p, lam = state.transfer.apply(p, lam)
    if state.alignment is not None:
        q = pose_to_target_frame(q, state.alignment)
    k, j = m.limit_sd, m.joint_limit
    if m.limit_mode == "training":
        return _manipulate_training(m, state, p, lam, q, allowed)
    # a face tracked beyond the limits is kept as tracked: the limits stop the gains and
    # offsets from pushing it further out, they never pull it back (at gain 1 the video
    # render is then the frame itself). A copy or map's parameters are not a tracked face
    # of the output model: limited first, as before.
    tracked_p = tracked_lam = None
    if state.transfer is None and state.alignment is None:
        tracked_p, tracked_lam = p, lam
    else:
        p = limit_params(p, k, j)
        lam = limit_params(lam, k, j)
    r = _ramped(m, state.time_s)
    ref = state.shape_reference if m.gain_reference == "neutral" else None
    if ref is not None:  # within the limits itself, so the fold guard's way back is too
        ref = limit_params(ref, k, j) if len(ref) == len(p) else None
    g_shape, g_app = m.shape_gain * r, m.appearance_gain * r
    p = apply_gains(p, g_shape, m.shape_mode_gains, m.shape_mode_offsets, ref)
    lam = apply_gains(lam, g_app, m.appearance_mode_gains, m.appearance_mode_offsets)
    p = limit_after_gains(p, k, j, g_shape, m.shape_mode_gains, ref, tracked_p)
    lam = limit_after_gains(lam, k, j, g_app, m.appearance_mode_gains, None, tracked_lam)
    p, _ = unfold_shape_params(state.output_model.shape, p, state.guard, allowed, toward=ref)
    return p, lam, q


def _manipulate_training(
    m: Manipulation,
    state: ManipulationState,
    p: np.ndarray,
    lam: np.ndarray,
    q: np.ndarray,
    allowed: tuple[np.ndarray, np.ndarray],
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``limit_mode="training"``: clamp -> gains -> clamp -> fold guard, every clamp
    :func:`limit_params` (with ``gain_reference="mean"`` exactly the computation before
    the gain limits existed, so old records reproduce bit for bit)."""
    k, j = m.limit_sd, m.joint_limit
    p = limit_params(p, k, j)
    lam = limit_params(lam, k, j)
    r = _ramped(m, state.time_s)
    ref = state.shape_reference if m.gain_reference == "neutral" else None
    if ref is not None:
        ref = limit_params(ref, k, j) if len(ref) == len(p) else None
    p = apply_gains(p, m.shape_gain * r, m.shape_mode_gains, m.shape_mode_offsets, ref)
    lam = apply_gains(
        lam, m.appearance_gain * r, m.appearance_mode_gains, m.appearance_mode_offsets
    )
    p = limit_params(p, k, j)
    lam = limit_params(lam, k, j)
    if ref is None:  # shrink toward the mean as ``t * p``, as it always did
        p, _ = unfold_shape_params(state.output_model.shape, p, state.guard, allowed)
    else:
        p, _ = unfold_shape_params(state.output_model.shape, p, state.guard, allowed, toward=ref)
    return p, lam, q


@dataclass
class FrameOutput:
    """One frame out of :class:`ManipulationPipeline`: parameters of ``output_model``."""

    frame_index: int
    shape_params: np.ndarray
    appearance_params: np.ndarray
    pose: np.ndarray


class ManipulationPipeline:
    """Streaming manipulation: smoothing -> delay -> :func:`manipulate_frame`, per frame.

    Parameters
    ----------
    model : source model; target_model : for copy/map (required when the settings name one)
    settings : Manipulation (or the document's, or a dict)
    fps : frame rate (times for the filter and the ramp are ``frame_index / fps``)
    reference : (4,) reference pose for the pose gain (e.g. :func:`reference_pose` of the
        track); None uses the first frame's pose
    transfer : a cached :class:`Transfer` for the pair (optional)

    Frames where tracking failed are simply not stepped: the filter sees a longer time step
    and the delay serves the latest earlier frame.
    """

    def __init__(
        self,
        model: AAM,
        settings: Any,
        target_model: AAM | None = None,
        fps: float = 25.0,
        reference: np.ndarray | None = None,
        transfer: Transfer | None = None,
    ):
        self.model = model
        self.settings = Manipulation.coerce(settings)
        if not fps > 0:
            raise ValueError(f"fps must be > 0, got {fps}")
        self.fps = float(fps)
        self.state = prepare(model, self.settings, target_model, reference, transfer)
        self._reference_given = reference is not None
        sm = self.settings.smoothing
        self._filters = (
            None
            if sm is None
            else [OneEuroFilter(sm.min_cutoff, sm.beta, sm.d_cutoff) for _ in range(3)]
        )
        self._delay = Delay(self.settings.delay_frames)

    @property
    def output_model(self) -> AAM:
        return self.state.output_model

    def reset(self) -> None:
        if self._filters:
            for f in self._filters:
                f.reset()
        self._delay.reset()
        if not self._reference_given:
            self.state.reference_pose = None

    def _pose_units(self, q: np.ndarray) -> np.ndarray:
        # log scale, rotation (rad), translation in face sizes: one cutoff suits all four
        v = pose_to_log(q)
        v[2:] /= self._face_px
        return v

    def _pose_from_units(self, v: np.ndarray) -> np.ndarray:
        v = v.copy()
        v[2:] *= self._face_px
        return pose_from_log(v)

    def step(
        self,
        frame_index: int,
        shape_params: np.ndarray,
        appearance_params: np.ndarray,
        pose: np.ndarray,
    ) -> FrameOutput:
        """Manipulate frame ``frame_index``'s tracked parameters (sd) and pose."""
        t = frame_index / self.fps
        p = np.asarray(shape_params, dtype=np.float64)
        lam = np.asarray(appearance_params, dtype=np.float64)
        q = np.asarray(pose, dtype=np.float64)
        if self.state.reference_pose is None:
            self.state.reference_pose = q.copy()
        if self._filters is not None:
            if not hasattr(self, "_face_px"):
                self._face_px = max(
                    1e-6, math.exp(pose_to_log(self.state.reference_pose)[0]) * self.model.face_size
                )
            p = self._filters[0](p, t)
            lam = self._filters[1](lam, t)
            q = self._pose_from_units(self._filters[2](self._pose_units(q), t))
        p, lam = self._delay.push(frame_index, (p, lam))
        self.state.time_s = t
        p2, lam2, q2 = manipulate_frame(self.model, p, lam, q, self.settings, self.state)
        return FrameOutput(int(frame_index), p2, lam2, q2)
