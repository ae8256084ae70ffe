"""Project-out inverse compositional AAM fitting, coarse to fine.

The fitter finds the shape ``s = N(s0 + S p; q)`` whose warp of the image best matches the
appearance model, with the appearance variation (and global brightness gain and bias)
projected out of the error, so that the only per-iteration work is: warp the image onto the
base frame, subtract the mean appearance, one small matrix product, and a cheap update of
68 vertices. Everything else (template gradient, warp Jacobian, steepest-descent images,
Hessian and its inverse) is computed once per model and level.

Every step is checked against the projected-out residual it leads to (the error image at
the new parameters is the one the next iteration needs anyway): a step that raises it is
halved, up to ``backtrack`` times, and the level stops where no halving helps. The plain
algorithm takes every step, and far from its training data (a pose or expression none of
the training frames showed, shape parameters at their clamp) it can climb steadily away
from a good start: on a webcam video with a model of the first half's frames, 10 of 60
fits of the second half's frames from 5% starts went 15-55% of the face size astray, none
with the check (bench/eval_fit.py).

Two deviations more, both for the labelled frames a track must reproduce (issue 8: within
1.5% of the interocular distance of each label; speaker-b had 17 of 20, speaker-d 18):

* **The linearisation point.** The textbook algorithm takes the steepest-descent images
  from the gradient of the mean appearance ``A0``. A person's mouth and jaw look very
  different from their mean (open or closed, teeth, the jaw's shadow), and there the
  mean's gradient points the step elsewhere: the backtracking then finds no step that
  helps and the level stops short of a minimum that a plain search reaches (speaker-d's
  labelled frame 52: stopped at 1.9% off its label, residual 0.0098; Powell's method from
  the same point, same cost, goes to 0.56% and 0.0061). Every template ``A0 + sum c_i
  A_i`` gives the same projected-out cost (they differ inside the projected-out
  subspace), so each level now linearises about the appearance of its start, ``c`` the
  start's error image projected onto the modes: SD is linear in the template, so
  ``SD(c)`` and ``H(c)`` are sums of blocks precomputed with the model, and a level costs
  one P x P inverse more than the textbook's, its iterations exactly as many products
  (``linearise="appearance"``; ``"mean"`` is the textbook's).
* **A second start.** The cost has other minima where the training labels disagree with
  each other: on speaker-b dlib puts the left jaw contour sometimes on the cheek's edge,
  sometimes on the ear, and a track that takes the ear on frame 28 keeps it for 30 frames
  (the labelled frames 33 and 46 among them, 5-7% off on the jaw) although the cost is far
  lower at their labels (0.0032 against 0.0053 at frame 33). After each fit a second fit
  starts from the shape of the training frame nearest in appearance, at the fit's pose, in
  the same crop and level images; the lower residual wins (``restart``; for models with
  ``FitLevel.templates``, built since).

With both, every labelled frame of the six shared clips is within 1.5% (docs/benchmarks.md,
"Gains that do what they say"; bench/gain_diagnosis.py). They cost time: the tracker took
6.2 ms a frame on speaker-a before, 9.1 with the linearisation and 19.6 with the second
start as well (bench/bench_fit_restart.py, load average 12 on two cores); a second start
at the finest level only, or for fewer fits (``RESTART_NEAR`` 0.25), did not keep
speaker-b's labelled frames within. Not the cause, measured: the shape model holds every
label within 0.4-0.9%; a margin band of texture outside the jaw line, a third fit level,
other fit variances (0.5-0.995) and anti-aliasing filters before the fit resolution all
left speaker-b at 15-18 of 20.

Roles (menpofit): :class:`ProjectOutLevel` is the algorithm at one resolution
(``run(level_image, initial_points) -> (points, info)``), :class:`ProjectOutFitter` the
multi-resolution fitter (``fit(image, initial_points) -> FitResult``).

Notation inside the algorithm follows the paper: ``A0`` mean appearance, ``dW_dp`` the warp
Jacobian, ``SD`` steepest-descent images, ``H`` the Gauss-Newton Hessian, ``R = H^-1 SD^T``.
The parameters of the increment ``dp`` live in the combined orthonormal basis
``[similarity basis (4); shape modes (k)]`` in level base-frame pixels (paper sec. 4.2).
In the public API the shape parameters are in standard deviations and the pose is the
similarity ``q = (a, b, tx, ty)`` in image pixels.

References
----------
Matthews, I. & Baker, S. (2004). Active Appearance Models Revisited. IJCV 60(2):135-164.
Sec. 4.1 (the inverse compositional algorithm, its precomputation list, Fig. 10), eq. 34
(piecewise-affine warp Jacobian from barycentric coordinates), sec. 4.1.4 and eqs. 39-40
(composition of the warp with the inverted increment, averaged over a vertex's triangles),
sec. 4.2 (the normalising similarity transform), sec. 4.2.3 and 6.2 (project-out, with the
appearance basis augmented to cover global gain and bias).
Nocedal, J. & Wright, S. J. (2006). Numerical Optimization, 2nd ed., sec. 3.1 (backtracking
along the Gauss-Newton direction).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field

import cv2
import numpy as np

from studio.core.model import AAM, FitLevel, level_image, scale_points, to_grey
from studio.core.pca import orthonormalise
from studio.core.template import face_size
from studio.core.warp import BaseFrame

__all__ = [
    "FitResult",
    "LevelInfo",
    "ProjectOutFitter",
    "ProjectOutLevel",
    "WarpComposer",
    "extend_image",
    "steepest_descent_images",
    "warp_jacobian",
]

_F32 = np.float32

LINEARISATIONS = ("appearance", "mean")
RESTART_NEAR = 0.5
"""A fit gets its second start when its squared appearance distance (sd) to the nearest
training frame is below this share of the median squared distance from a training frame
to its nearest other one (``ProjectOutFitter.restart_limit``). Measured: at 0.5 the six
shared clips' labelled frames are all within 1.5% and 70-95% of the fits get the second
start; at 0.25 or 0.1 speaker-b is back to 17 of 20 (its track leaves the wrong jaw through
second starts on the unlabelled frames around the labelled ones)."""


# ------------------------------------------------------------------ results (plain data)


@dataclass
class LevelInfo:
    """What happened at one resolution.

    face_size : the level's face size (px in its base frame)
    iterations : iterations run
    residual : RMS of the projected-out error at the level's returned shape (grey levels
        in [0, 1])
    update_px : size (RMS over points, image pixels) of the last update (0 when the level
        stopped because no step lowered the residual)
    converged : the level stopped before its iteration limit: the update fell below the
        tolerance, or no step (halved as far as allowed) lowered the residual
    """

    face_size: float
    iterations: int
    residual: float
    update_px: float
    converged: bool


@dataclass
class FitResult:
    """The result of fitting one image.

    Attributes
    ----------
    points : (n_points, 2) float64, fitted landmarks, x then y, image pixels
    shape_params : (n_shape_modes,) float64, in standard deviations
    pose : (4,) float64, similarity q = (a, b, tx, ty) from the model frame to the image
    iterations : total iterations over all levels
    residual : RMS of the projected-out error image at the finest level (grey levels in
        [0, 1]) at the returned shape
    relative_residual : ``residual`` over the RMS contrast of the warped image (its RMS
        about its own mean): about 0.1-0.2 on a well-fitted face, near 1 where there is
        no face (the appearance model explains nothing), whatever the image's contrast
    converged : the finest level's update fell below the tolerance
    appearance_params : (n,) float64, grey appearance parameters (sd) of the finest level
    levels : per-level information, coarse to fine (of the returned start's fit)
    restarted : the result is the fit from the second start (``ProjectOutFitter.restart``);
        ``iterations`` and ``levels`` are that fit's
    """

    points: np.ndarray
    shape_params: np.ndarray
    pose: np.ndarray
    iterations: int
    residual: float
    relative_residual: float
    converged: bool
    appearance_params: np.ndarray = field(default_factory=lambda: np.zeros(0))
    levels: list[LevelInfo] = field(default_factory=list)
    restarted: bool = False


# ------------------------------------------------------------------ precomputation pieces


def extend_image(image: np.ndarray, mask: np.ndarray) -> np.ndarray:
    """Fill the pixels outside ``mask`` with the value of the nearest pixel inside it.

    Used on the mean appearance before differentiating, so the gradient at the mesh
    boundary is not dominated by the step to the (arbitrary) fill value.

    image : (h, w) float; mask : (h, w) bool -> (h, w) float32
    """
    img = np.asarray(image, dtype=_F32)
    if mask.all() or not mask.any():
        return img.copy()
    # label each masked pixel individually, then every pixel gets its nearest one's label
    _, labels = cv2.distanceTransformWithLabels(
        (~mask).astype(np.uint8), cv2.DIST_L2, 5, labelType=cv2.DIST_LABEL_PIXEL
    )
    lut = np.zeros(int(labels.max()) + 1, dtype=_F32)
    lut[labels[mask]] = img[mask]
    return lut[labels]


def warp_jacobian(base: BaseFrame, basis: np.ndarray) -> np.ndarray:
    """Warp Jacobian ``dW/dp`` at every masked base-frame pixel (paper eq. 34).

    The warp moves pixel ``x`` by ``sum_k bary_k(x) d_{v_k}`` when the mesh vertices move
    by ``d``, so ``dW/dp_j(x) = sum_k bary_k(x) basis_j[v_k]``.

    basis : (n_params, n_points, 2) vertex displacements per parameter (base-frame pixels)
    returns : (m, n_params, 2) float64
    """
    B = np.asarray(basis, dtype=np.float64)
    pv = base.pixel_vertices  # (m, 3)
    return np.einsum("mk,pmkd->mpd", base.bary, B[:, pv])


def steepest_descent_images(
    base: BaseFrame, A0: np.ndarray, basis: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Steepest-descent images ``SD = grad(A0) . dW/dp`` (before projecting out).

    A0 : (m,) mean appearance at the masked pixels. The gradient is taken by central
    differences of ``A0`` extended beyond the mask (:func:`extend_image`).
    returns : SD (m, n_params) float64 and the gradient (m, 2) float64 (d/dx, d/dy)
    """
    img = extend_image(base.to_image(np.asarray(A0, dtype=_F32)), base.mask)
    gy, gx = np.gradient(img.astype(np.float64))
    grad = np.stack([base.from_image(gx), base.from_image(gy)], 1)
    dW_dp = warp_jacobian(base, basis)
    SD = np.einsum("md,mpd->mp", grad, dW_dp)
    return SD, grad


@dataclass
class WarpComposer:
    """Vectorised composition of a piecewise-affine warp with an inverted increment.

    The new warp's vertex ``i`` is ``W(b_i - d_i; p)``: the base vertex ``b_i`` moved by the
    inverted increment (to first order ``W(x; dp)^-1`` moves it by ``-d_i``) and sent
    through the current warp (Matthews & Baker sec. 4.1.4). The current warp is piecewise
    affine, so the result depends on the triangle used; Matthews & Baker average the
    affine maps of all triangles holding the vertex (``method="average"``). That average
    is poor where a vertex's triangles map very differently: the inner-lip triangles are
    slivers in the mean shape (a closed mouth) and become large when the mouth opens, so
    their stretch dominates the average, the composed shape leaves the model, and the fit
    can drift. ``method="containing"`` (the default) evaluates the warp exactly: it uses the
    triangle that contains ``b_i - d_i`` (the one where its barycentric coordinates are
    most inside, which extrapolates sensibly off the mesh boundary). For an affine current
    warp both are the same and exact.

    For a triangle ``t`` holding vertex ``i`` at corner ``c``, the barycentric coordinates
    of ``b_i - d_i`` are ``e_c - G_t d_i`` with ``G_t`` (3, 2) the constant derivative of the
    base triangle's barycentric coordinates, so every vertex-triangle pair is one small
    batched product, without a Python loop.

    Attributes
    ----------
    triangles : (T, 3) int
    G : (T, 3, 2) float64, d bary / d base position per triangle
    average : (n_points, T) float64, row i averages over vertex i's triangles
    ring_tri, ring_corner : (n_points, D) int, each vertex's triangles (padded) and its
        corner in them; ring_valid (n_points, D) bool marks the real entries
    """

    triangles: np.ndarray
    G: np.ndarray
    average: np.ndarray
    ring_tri: np.ndarray
    ring_corner: np.ndarray
    ring_valid: np.ndarray
    base_points: np.ndarray
    method: str = "containing"

    @classmethod
    def build(
        cls, base_points: np.ndarray, triangles: np.ndarray, method: str = "containing"
    ) -> WarpComposer:
        if method not in ("containing", "average"):
            raise ValueError(f"unknown composition method {method!r}")
        b = np.asarray(base_points, dtype=np.float64)
        tri = np.asarray(triangles, dtype=np.intp)
        T, n = len(tri), len(b)
        M = np.ones((T, 3, 3))
        M[:, :2, :] = b[tri].transpose(0, 2, 1)  # columns are the vertices, homogeneous
        G = np.linalg.inv(M)[:, :, :2]
        avg = np.zeros((n, T))
        for k in range(3):
            avg[tri[:, k], np.arange(T)] = 1.0
        deg = avg.sum(1).astype(int)
        lonely = deg == 0  # points outside the mesh: use the mean of all triangles
        avg[lonely] = 1.0
        avg /= avg.sum(1, keepdims=True)
        D = max(1, int(deg.max(initial=1)))
        ring_tri = np.zeros((n, D), np.intp)
        ring_corner = np.zeros((n, D), np.intp)
        ring_valid = np.zeros((n, D), bool)
        fill = np.zeros(n, int)
        for t in range(T):
            for c in range(3):
                i = tri[t, c]
                ring_tri[i, fill[i]], ring_corner[i, fill[i]] = t, c
                ring_valid[i, fill[i]] = True
                fill[i] += 1
        return cls(tri, G, avg, ring_tri, ring_corner, ring_valid, b, method)

    def __post_init__(self) -> None:
        n, D = self.ring_tri.shape
        self._rows = np.arange(n)
        self._lonely = ~self.ring_valid.any(1)
        self._any_lonely = bool(self._lonely.any())
        # Which triangle holds b_i - d_i depends only on the direction of -d_i: each of
        # vertex i's triangles covers an angular sector at b_i. The sectors (and, at the
        # mesh boundary, the halves of the gap outside the mesh, given to the neighbouring
        # triangles so the maps extrapolate) tile the circle; record their start angles.
        two_pi = 2 * np.pi
        starts = np.full((n, D), np.inf)
        slot_of = np.zeros((n, D), np.intp)  # sector k of vertex i -> ring slot
        self._origin = np.zeros(n)
        b = self.base_points
        for i in range(n):
            arcs = []
            for slot in np.flatnonzero(self.ring_valid[i]):
                t, c = self.ring_tri[i, slot], self.ring_corner[i, slot]
                others = [self.triangles[t, (c + 1) % 3], self.triangles[t, (c + 2) % 3]]
                a = [np.arctan2(*(b[o] - b[i])[::-1]) for o in others]
                width = (a[1] - a[0]) % two_pi
                start = a[0] if width <= np.pi else a[1]
                arcs.append((start % two_pi, min(width, two_pi - width), slot))
            if not arcs:
                continue
            arcs.sort()
            k = len(arcs)
            bounds = []
            for j, (st, wd, _) in enumerate(arcs):
                prev_st, prev_wd, _ = arcs[j - 1]
                gap = (st - (prev_st + prev_wd)) % two_pi if k > 1 else two_pi - wd
                if gap > np.pi:  # overlap from rounding, not a real gap
                    gap = 0.0
                bounds.append(st - gap / 2)
            origin = bounds[0]
            self._origin[i] = origin
            starts[i, :k] = [(x - origin) % two_pi for x in bounds]
            starts[i, 0] = 0.0
            slot_of[i, :k] = [a[2] for a in arcs]
        # one sorted array for all vertices (row i offset by 8 i) so a single searchsorted
        # finds every vertex's sector
        self._offset = 8.0 * self._rows
        padded = np.where(np.isfinite(starts), starts, 7.0)  # 2 pi < 7 < 8
        self._starts_flat = (padded + self._offset[:, None]).reshape(-1)
        # per (vertex, sector) entry: the sector's ring slot as a flat (vertex, slot) index
        self._entry_flat = (self._rows[:, None] * D + slot_of).reshape(-1)
        self._G_ring = self.G[self.ring_tri]  # (n, D, 3, 2)
        self._Gx_flat = np.ascontiguousarray(self._G_ring[..., 0].reshape(n * D, 3))
        self._Gy_flat = np.ascontiguousarray(self._G_ring[..., 1].reshape(n * D, 3))
        onehot = np.zeros((n, D, 3))
        onehot[self._rows[:, None], np.arange(D)[None], self.ring_corner] = 1.0
        self._onehot = onehot
        self._ring_vertices = self.triangles[self.ring_tri]  # (n, D, 3)
        self._onehot_flat = onehot.reshape(n * D, 3)
        self._ringv_flat = self._ring_vertices.reshape(n * D, 3)

    def jacobians(self, points: np.ndarray) -> np.ndarray:
        """(n_points, 2, 2) the averaged linear part of the warp at each vertex."""
        X = points[self.triangles]  # (T, 3, 2)
        J = np.matmul(X.transpose(0, 2, 1), self.G)  # (T, 2, 2)
        return (self.average @ J.reshape(len(J), 4)).reshape(-1, 2, 2)

    def compose_inverse(self, points: np.ndarray, delta: np.ndarray) -> np.ndarray:
        """The vertices of ``W(x; p) o W(x; dp)^-1``.

        points : (n, 2) current shape (the warp's image vertices)
        delta : (n, 2) base-frame vertex displacements of the increment ``W(x; dp)``
        """
        delta = np.asarray(delta, dtype=np.float64)
        if self.method == "average":
            return points - np.einsum("nij,nj->ni", self.jacobians(points), delta)
        # the sector holding the direction of -d_i, then the barycentric coordinates of
        # b_i - d_i in that triangle: e_c - G_t d_i
        ang = np.arctan2(-delta[:, 1], -delta[:, 0])
        ang -= self._origin
        ang %= 2 * np.pi
        ang += self._offset
        e = self._entry_flat[np.searchsorted(self._starts_flat, ang, "right") - 1]
        b = self._onehot_flat[e] - self._Gx_flat[e] * delta[:, :1]
        b -= self._Gy_flat[e] * delta[:, 1:]
        corners = points[self._ringv_flat[e]]  # (n, 3, 2)
        out = np.einsum("nk,nkd->nd", b, corners)
        if self._any_lonely:
            J = self.jacobians(points)[self._lonely]
            out[self._lonely] = points[self._lonely] - np.einsum(
                "nij,nj->ni", J, delta[self._lonely]
            )
        return out

    def compose(self, points: np.ndarray, delta: np.ndarray) -> np.ndarray:
        """The vertices of ``W(x; p) o W(x; dp)`` (to first order in dp, as above)."""
        return self.compose_inverse(points, -np.asarray(delta))


# ------------------------------------------------------------------ one level


class ProjectOutLevel:
    """The project-out inverse compositional algorithm at one resolution.

    Everything constant is computed here once; :meth:`run` does the iterations.

    Attributes (paper notation)
    ---------------------------
    A0 : (m,) float32 mean grey appearance at the level's masked base-frame pixels
    basis : (4 + k, n_points, 2) the orthonormal vertex basis [similarity; shape modes]
    dW_dp : (m, 4 + k, 2) warp Jacobian
    SD : (m, 4 + k) float64 steepest-descent images, appearance projected out
    H, H_inv : (4 + k, 4 + k) Gauss-Newton Hessian and its inverse
    R : (4 + k, m) float32, ``H_inv SD^T``
    Q : (k_a + 2, m) float32 orthonormal appearance basis projected out (the model's
        modes, then ``A0`` and a constant image for gain and bias)

    ``update`` chooses the warp update: ``"containing"`` (default) composes with the
    inverted increment evaluating the current warp in the triangle that holds each moved
    vertex, ``"average"`` is Matthews & Baker's average over the vertex's triangles, and
    ``"parameters"`` composes the similarity exactly and subtracts the shape increment (the
    first-order composition menpofit uses). On synthetic faces from 5% / 5 degree starts
    they converge in 100%, 97.5% and 97.5% of 40 trials (see :class:`WarpComposer`).

    Shapes inside the iterations are flat vectors ``v`` (2n,) in level-image pixels, and
    the state is ``(p, q)``: ``p`` (k,) shape parameters in model-frame units (not sd),
    ``q`` the similarity from the model frame to the level image. Both the vertices and the
    per-pixel sampling positions of ``N(s0 + S p; q)`` are one product of the vector
    ``w = [1 + a, b, (1 + a) p, b p, tx, ty]`` with a constant matrix (a rotation of a
    linear shape is linear in ``(1 + a) * shape`` and ``b * rotated shape``).
    """

    def __init__(
        self,
        model: AAM,
        level: FitLevel,
        clamp_sd: float | None = 3.5,
        update: str = "containing",
        linearise: str = "appearance",
    ):
        if update not in ("containing", "average", "parameters"):
            raise ValueError(f"unknown warp update {update!r}")
        if linearise not in LINEARISATIONS:
            raise ValueError(f"unknown linearisation {linearise!r}")
        self.update = update
        self.face_size = float(level.face_size)
        self.clamp_sd = clamp_sd
        base = level.base
        self.base = base
        app = level.appearance
        self.app_sd = app.sd.astype(np.float64)
        shape = model.shape
        n = shape.n_points
        m = base.n_pixels
        self.n_points = n
        s0 = shape.mean.astype(np.float64)
        self.s0 = s0 - s0.mean(0)  # centred model-frame mean (n, 2)
        S = shape.components.astype(np.float64)  # (k, 2n) orthonormal
        self.S = S
        self.sd = shape.sd.astype(np.float64)
        self.k = len(S)
        self._lim = (clamp_sd if clamp_sd is not None else np.inf) * self.sd  # in model units

        # ---- the increment's orthonormal vertex basis (paper sec. 4.2, eq. 42)
        sim = shape.similarity_basis()
        self.basis = np.concatenate([sim, S]).reshape(-1, n, 2)
        self.n_params = len(self.basis)
        self._basis_flat = self.basis.reshape(self.n_params, 2 * n)

        # ---- template, its gradient, the Jacobian, steepest descent, project-out
        A0 = app.mean.reshape(-1).astype(np.float64)
        self.A0 = A0.astype(_F32)
        SD, self.grad = steepest_descent_images(base, A0, self.basis)
        self.dW_dp = warp_jacobian(base, self.basis)
        A = app.basis()
        extra = orthonormalise(np.stack([A0, np.ones_like(A0)]), against=A)
        Q = np.concatenate([A, extra]) if len(A) else extra
        self.Q = Q.astype(_F32)
        self.SD_raw = SD
        self.SD = SD - Q.T @ (Q @ SD)
        self.H = self.SD.T @ self.SD
        self.H_inv = np.linalg.inv(self.H)
        self.R = (self.H_inv @ self.SD.T).astype(_F32)  # (P, m)
        # the same for the similarity alone (first iterations from a rough start)
        SD_q = self.SD[:, :4]
        R_q = np.zeros_like(self.R)
        R_q[:4] = np.linalg.solve(SD_q.T @ SD_q, SD_q.T)
        self.R_pose = R_q
        self._A_rows = A.astype(_F32)  # the model's appearance modes only
        # ---- the linearisation about the image's own appearance (linearise="appearance"):
        # the template A0 + sum c_i A_i differs from A0 inside the appearance subspace, so
        # the projected-out error (the cost) is the same for every c; its gradient is not.
        # SD is linear in the template, SD(c) = SD + sum c_i SD_i (extend_image's nearest
        # fill is linear too), so H(c) = H + sum c_i (C_i + C_i^T) + sum c_i c_j D_ij from
        # the P x P blocks below, and R(c) = H(c)^-1 (SD^T + sum c_i SD_i^T).
        self.linearise = linearise
        k_a = self._k_lin = len(A)
        if linearise == "appearance" and k_a:
            P = self.n_params
            grads = np.empty((k_a, m, 2))
            for i, a in enumerate(A):  # the gradient as steepest_descent_images takes it
                img = extend_image(base.to_image(a.astype(_F32)), base.mask).astype(np.float64)
                gy, gx = np.gradient(img)
                grads[i, :, 0], grads[i, :, 1] = base.from_image(gx), base.from_image(gy)
            J = self.dW_dp  # (m, P, 2)
            SD_i = grads[:, :, None, 0] * J[None, :, :, 0] + grads[:, :, None, 1] * J[None, :, :, 1]
            SD_i -= np.matmul(Q.T, np.matmul(Q, SD_i))  # (k_a, m, P), projected out
            X = SD_i.transpose(1, 0, 2).reshape(m, k_a * P)
            # flat, contiguous: SD_i^T (k_a, P m); C_i = SD^T SD_i (k_a, P P); D_ij =
            # SD_i^T SD_j (k_a, k_a P P)
            self._SDT_i = SD_i.transpose(0, 2, 1).reshape(k_a, -1).astype(_F32)
            self._SDT_0 = self.SD.T.reshape(-1).astype(_F32)
            self._SDT_buf = np.empty_like(self._SDT_0)
            self._SDT_tmp = np.empty_like(self._SDT_0)
            C = (self.SD.T @ X).reshape(P, k_a, P).transpose(1, 0, 2)
            self._C = np.ascontiguousarray(C).reshape(k_a, P * P)
            D = (X.T @ X).reshape(k_a, P, k_a, P).transpose(0, 2, 1, 3)
            self._D = np.ascontiguousarray(D).reshape(k_a, k_a * P * P)

        # ---- linear maps of the state (see the class docstring)
        def rot90(rows: np.ndarray) -> np.ndarray:  # (x, y) -> (-y, x) per point
            r = rows.reshape(len(rows), -1, 2)
            return np.stack([-r[..., 1], r[..., 0]], -1).reshape(len(rows), -1)

        s0f = self.s0.reshape(1, -1)
        ex = np.tile([1.0, 0.0], n)[None]
        ey = np.tile([0.0, 1.0], n)[None]
        den = float(np.sum(self.s0**2))
        # v -> [1 + a, b, tx, ty, S v, rot90(S) v]  (least-squares similarity, closed form)
        self._M_proj = np.concatenate([s0f / den, rot90(s0f) / den, ex / n, ey / n, S, rot90(S)])
        # w -> v
        self._M_points = np.concatenate([s0f, rot90(s0f), S, rot90(S), ex, ey])
        # w -> per-pixel sampling positions (2, m): barycentric interpolation of the above
        W = np.zeros((m, n))
        rows = np.repeat(np.arange(m), 3)
        np.add.at(W, (rows, base.pixel_vertices.reshape(-1)), base.bary.reshape(-1))
        Mp = self._M_points.reshape(len(self._M_points), n, 2)
        self._M_pixels = np.einsum("mn,rnd->rdm", W, Mp).reshape(len(Mp), 2 * m).astype(_F32)
        # the warp update: composition with the inverted increment
        self.composer = WarpComposer.build(
            base.base_points,
            model.template.triangles,
            "average" if update == "average" else "containing",
        )
        # base-frame similarity increments in model-frame terms (for update="parameters")
        bp = base.base_points - base.base_points.mean(0)
        self.model_scale = float(np.sum(bp * self.s0) / den)  # base = scale * model + c
        self._sim_norm = float(np.sqrt(den)) * self.model_scale
        self._sqrt_n = float(np.sqrt(n))
        self._w = np.zeros(len(self._M_points))

        # ---- residual statistics of the training data (in-sample, from the PCA): the
        # variance the appearance model leaves out, and the appearance's own contrast
        n_train = max(2, len(model.training_shape_params))
        segs = app.segments
        left = sum(max(sg.pca.total_variance - float(sg.pca.variances.sum()), 0.0) for sg in segs)
        total = sum(sg.pca.total_variance for sg in segs)
        self.train_rms = float(np.sqrt(left * (n_train - 1) / n_train / m))
        contrast = float(np.sqrt(np.var(A0) + total * (n_train - 1) / n_train / m))
        self.train_relative = self.train_rms / max(contrast, 1e-12)

        # ---- work buffers (no allocation per iteration for the m-sized arrays)
        self._maps = np.empty((2, m), _F32)
        self._mx, self._my = self._maps[0:1], self._maps[1:2]
        self._warped = np.empty((1, m), _F32)
        self._err = np.empty(m, _F32)
        self._new_err = np.empty(m, _F32)

    # ---------------------------------------------------------------- model <-> shape
    def _state(self, v: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Project a flat shape (2n,) onto the model: ``(p, q)`` (p clamped)."""
        y = self._M_proj @ v
        ca, cb = y[0], y[1]
        q = np.array([ca - 1.0, cb, y[2], y[3]])
        k = self.k
        p = (ca * y[4 : 4 + k] + cb * y[4 + k :]) / (ca * ca + cb * cb)
        if self.clamp_sd is not None and k:
            np.minimum(p, self._lim, out=p)
            np.maximum(p, -self._lim, out=p)
        return p, q

    def _weights(self, p: np.ndarray, q: np.ndarray) -> np.ndarray:
        w, k = self._w, self.k
        ca, cb = 1.0 + q[0], q[1]
        w[0], w[1] = ca, cb
        np.multiply(p, ca, out=w[2 : 2 + k])
        np.multiply(p, cb, out=w[2 + k : 2 + 2 * k])
        w[-2], w[-1] = q[2], q[3]
        return w

    def params_from_points(self, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Project (n, 2) points onto the model: (p in model-frame units (k,), q (4,)).

        Similarity by least squares (the closed form of ``fit_similarity`` for the
        centred mean), expression by projection of the pose-normalised shape, clamped to
        +-clamp_sd standard deviations.
        """
        return self._state(np.asarray(points, dtype=np.float64).reshape(-1))

    def points_from_params(self, p: np.ndarray, q: np.ndarray) -> np.ndarray:
        """(n, 2) the shape ``N(s0 + S p; q)``."""
        return (self._weights(p, q) @ self._M_points).reshape(-1, 2)

    # ---------------------------------------------------------------- iterations
    def warp(self, image: np.ndarray, p: np.ndarray, q: np.ndarray) -> np.ndarray:
        """Sample the level image at the masked base-frame pixels for (p, q): (m,) float32.

        Equivalent to ``base.warp(image, points_from_params(p, q))`` (bilinear, border 0),
        with the per-pixel positions from one precomputed product instead of a gather.
        """
        return self._warp_w(image, self._weights(p, q))

    def _warp_w(self, image: np.ndarray, w: np.ndarray) -> np.ndarray:
        np.dot(w.astype(_F32), self._M_pixels, out=self._maps.reshape(-1))
        cv2.remap(
            image,
            self._mx,
            self._my,
            cv2.INTER_LINEAR,
            dst=self._warped,
            borderMode=cv2.BORDER_CONSTANT,
            borderValue=0.0,
        )
        return self._warped.reshape(-1)

    def run(
        self,
        image: np.ndarray,
        points: np.ndarray,
        n_iterations: int,
        tol: float = 0.0,
        pose_iterations: int = 0,
        backtrack: int | None = 3,
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray, LevelInfo]:
        """Fit the level image (float32 grey) from ``points`` (level-image coordinates).

        ``tol`` is the update size (RMS over points, level-image pixels) below which the
        iterations stop; the first ``pose_iterations`` (part of ``n_iterations``) update
        the similarity only, which keeps the expression from absorbing a misplaced start.
        ``backtrack``: a step that raises the projected-out residual is halved up to this
        many times, and the level stops at the last shape when none of them lowers it (in
        the pose-only iterations: the full iterations start; a step already below ``tol``
        is not halved, the level has converged; None: every step is taken, the plain
        algorithm). Returns (points, p in
        model-frame units, q, info); ``info.residual`` is the residual at those points and
        ``self._err`` holds their error image.

        Per iteration (paper Fig. 10): ``dp = R e`` from the error ``e = I(W(x; p)) - A0``,
        vertices of ``W(x; p) o W(x; dp)^-1``, back onto the model, then the warp
        ``I(W(x; p'))`` and error at the new parameters. The Gauss-Newton step of the
        project-out cost has no guarantee of descent: far from the training data (a pose
        or expression none of the frames showed, or parameters at their clamp) it can climb
        steadily away from a good start. The residual at the new parameters is one small
        product with the projected-out basis more than the warp the next iteration needs
        anyway, so every step is checked.
        """
        n = self.n_points
        p, q = self._state(np.asarray(points, dtype=np.float64).reshape(-1))
        w = self._weights(p, q)
        v = w @ self._M_points
        err = self._err
        if n_iterations <= 0:
            np.subtract(self._warp_w(image, w), self.A0, out=err)
            info = LevelInfo(self.face_size, 0, self.residual(err), 0.0, False)
            return v.reshape(n, 2), p, q, info
        np.subtract(self._warp_w(image, w), self.A0, out=err)
        res = self.residual(err)
        H_inv, SDT = self.linearisation(err)
        it, done, upd, converged = 0, 0, np.inf, False
        while it < n_iterations:
            it += 1
            done += 1
            if it <= pose_iterations:
                dp = (self.R_pose @ err).astype(np.float64)
            elif H_inv is None:
                dp = (self.R @ err).astype(np.float64)
            else:
                dp = H_inv @ (SDT @ err).astype(np.float64)
            if self.update == "parameters":
                p1, q1 = self._update_parameters(p, q, dp)
            else:
                delta = (dp @ self._basis_flat).reshape(n, 2)
                composed = self.composer.compose_inverse(v.reshape(n, 2), delta).reshape(-1)
                p1, q1 = self._state(composed)
            new_err = self._new_err
            np.subtract(self._warp_w(image, self._weights(p1, q1)), self.A0, out=new_err)
            res1 = self.residual(new_err)
            if backtrack is not None and res1 > res and it > pose_iterations:
                d = self._weights(p1, q1) @ self._M_points - v
                if float(np.sqrt((d @ d) / n)) < tol:  # converged: a step below the
                    converged, upd = True, 0.0  # tolerance that does not help is noise
                    break
            halvings = 0
            while backtrack is not None and res1 > res and halvings < backtrack:
                halvings += 1
                p1, q1 = 0.5 * (p + p1), 0.5 * (q + q1)
                np.subtract(self._warp_w(image, self._weights(p1, q1)), self.A0, out=new_err)
                res1 = self.residual(new_err)
            if backtrack is not None and res1 > res:
                if it <= pose_iterations:  # the pose alone is done: go on with everything
                    it = pose_iterations
                    continue
                converged = True  # no step along dp lowers the residual: a minimum
                upd = 0.0
                break
            new = self._weights(p1, q1) @ self._M_points
            d = new - v
            upd = float(np.sqrt((d @ d) / n))
            p, q, v, res = p1, q1, new, res1
            err[:] = new_err
            if upd < tol and it > pose_iterations:
                converged = True
                break
        info = LevelInfo(self.face_size, done, res, upd, converged)
        return v.reshape(n, 2), p, q, info

    def linearisation(self, err: np.ndarray) -> tuple[np.ndarray | None, np.ndarray]:
        """``(H_inv, SD^T)`` of a level's run, from the error image ``err`` at its start:
        each iteration's increment is ``dp = H_inv SD^T e``.

        ``linearise="mean"``: ``(None, R)``, the precomputed ``R = H^-1 SD^T`` of the mean
        appearance (the textbook project-out algorithm). ``"appearance"``: ``H`` and ``SD``
        of the template ``A0 + sum c_i A_i``, ``c`` the start's appearance (the projection
        of ``err`` onto the modes): ``SD^T`` is ``k_a`` scaled additions of (P, m) images
        and ``H`` a sum of P x P blocks, then one P x P inverse.
        """
        if self.linearise != "appearance" or not self._k_lin:
            return None, self.R
        P, k_a = self.n_params, self._k_lin
        c = (self._A_rows @ err).astype(np.float64)  # the start's appearance, data units
        Cc = (c @ self._C).reshape(P, P)
        H = self.H + Cc + Cc.T + (c @ (c @ self._D).reshape(k_a, P * P)).reshape(P, P)
        # a loop of scaled additions, not one (k_a, P m) product: a product that size is
        # handed to the BLAS's threads, 30 times slower on a busy machine (measured)
        SDT = self._SDT_buf
        SDT[:] = self._SDT_0
        tmp = self._SDT_tmp
        for ci, row in zip(c.astype(_F32), self._SDT_i):
            np.multiply(row, ci, out=tmp)
            SDT += tmp
        return np.linalg.inv(H), SDT.reshape(P, -1)

    def _update_parameters(
        self, p: np.ndarray, q: np.ndarray, dp: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray]:
        """``N(q) o N(dq)^-1`` exactly for the similarity, ``p - dp_s`` for the shape (the
        first-order composition of the shape warps, M&B sec. 4.1.4, and menpofit's)."""
        sc = self._sim_norm
        z_inc = complex(1.0 + dp[0] / sc, dp[1] / sc)
        t_inc = complex(dp[2], dp[3]) / (self._sqrt_n * self.model_scale)
        z_inv = 1.0 / z_inc
        t_inv = -z_inv * t_inc
        z_q = complex(1.0 + q[0], q[1])
        z = z_q * z_inv
        t = z_q * t_inv + complex(q[2], q[3])
        q = np.array([z.real - 1.0, z.imag, t.real, t.imag])
        p = p - dp[4:] / self.model_scale
        if self.clamp_sd is not None and self.k:
            np.minimum(p, self._lim, out=p)
            np.maximum(p, -self._lim, out=p)
        return p, q

    def residual(self, err: np.ndarray) -> float:
        """RMS of the error image with the appearance subspace projected out."""
        c = self.Q @ err
        e2 = float(err @ err) - float(c @ c)
        return float(np.sqrt(max(e2, 0.0) / len(err)))

    def contrast(self, err: np.ndarray) -> float:
        """RMS about its mean of the warped image ``A0 + err``."""
        w = err + self.A0
        m = len(w)
        mean = float(w.sum()) / m
        return float(np.sqrt(max(float(w @ w) / m - mean * mean, 0.0)))

    def appearance_params(self, err: np.ndarray) -> np.ndarray:
        """Grey appearance parameters (sd) of ``A0 + err``."""
        if not len(self._A_rows):
            return np.zeros(0)
        return (self._A_rows @ err).astype(np.float64) / self.app_sd


# ------------------------------------------------------------------ multi-resolution


class ProjectOutFitter:
    """Coarse-to-fine project-out inverse compositional fitter over a model's fit levels.

    Parameters
    ----------
    model : AAM
    n_iterations : iterations per level, an int for every level or one per level (coarse
        to fine); the defaults suit fitting from a rough start (a detector box)
    levels : indices into ``model.fit_levels`` to use (coarse to fine); all by default
    tol : stop a level when its update (RMS over points) is below this many of the level's
        pixels (a level's pixels are its base frame's, about the level image's)
    pose_iterations : the first iterations at the coarsest level run that update only the
        similarity (pose), so that a start from a detector box or a perturbed shape does
        not drive the expression parameters to their limits; 0 while tracking
    update : the warp update, see :class:`ProjectOutLevel`
    clamp_sd : clamp shape parameters to +-clamp_sd standard deviations (None: no clamp)
    backtrack : a step that raises the residual is halved up to this many times before a
        level stops (None: every step is taken, the plain algorithm); see
        :meth:`ProjectOutLevel.run`

    The fitter is cheap to call and not thread-safe (it keeps work buffers); make one per
    thread.
    """

    def __init__(
        self,
        model: AAM,
        n_iterations: int | Sequence[int] = 30,
        levels: Sequence[int] | None = None,
        tol: float = 0.01,
        clamp_sd: float | None = 3.5,
        pose_iterations: int = 5,
        update: str = "containing",
        backtrack: int | None = 3,
        linearise: str = "appearance",
        restart: bool = True,
    ):
        if not model.fit_levels:
            raise ValueError("the model has no fit levels")
        idx = list(range(len(model.fit_levels))) if levels is None else list(levels)
        self.model = model
        self.level_indices = idx
        self.levels = [
            ProjectOutLevel(model, model.fit_levels[i], clamp_sd, update, linearise) for i in idx
        ]
        self.restart = bool(restart)
        # the second start is tried only for an image nearer a training frame (in the
        # finest level's appearance) than the training frames are to one another
        lam = model.fit_levels[idx[-1]].templates
        self.restart_limit = np.inf
        if lam is not None and len(lam) >= 2:
            d = np.sum((lam[:, None] - lam[None]) ** 2, axis=-1)
            np.fill_diagonal(d, np.inf)
            self.restart_limit = RESTART_NEAR * float(np.median(d.min(1)))
        self.n_iterations = self._iterations(n_iterations)
        self.tol = float(tol)
        self.pose_iterations = int(pose_iterations)
        self.backtrack = None if backtrack is None else int(backtrack)
        self.shape = model.shape

    def _iterations(self, n: int | Sequence[int]) -> tuple[int, ...]:
        if isinstance(n, int | np.integer):
            return (int(n),) * len(self.levels)
        n = tuple(int(v) for v in n)
        if len(n) != len(self.levels):
            raise ValueError(f"n_iterations needs {len(self.levels)} values, got {len(n)}")
        return n

    @property
    def residual_stats(self) -> list[dict[str, float]]:
        """Per level: the face size, the training data's RMS residual and relative
        residual (in-sample estimates from the variance the appearance model leaves out;
        residuals on new frames of the same person are typically 2-4 times larger)."""
        return [
            {
                "face_size": lv.face_size,
                "train_rms": lv.train_rms,
                "train_relative": lv.train_relative,
            }
            for lv in self.levels
        ]

    def fit(
        self,
        image: np.ndarray,
        initial_points: np.ndarray,
        n_iterations: int | Sequence[int] | None = None,
        tol: float | None = None,
        pose_iterations: int | None = None,
    ) -> FitResult:
        """Fit the model to ``image`` from ``initial_points``.

        image : (h, w) grey (uint8, or float32 in [0, 1]) or (h, w, 3) uint8 RGB
        initial_points : (n_points, 2) float64, image pixels
        n_iterations, tol, pose_iterations : override the fitter's settings for this call
        """
        iters = self.n_iterations if n_iterations is None else self._iterations(n_iterations)
        tol = self.tol if tol is None else float(tol)
        n_pose = self.pose_iterations if pose_iterations is None else int(pose_iterations)
        pts = np.asarray(initial_points, dtype=np.float64)
        if pts.shape != (self.shape.n_points, 2):
            raise ValueError(f"initial_points must be ({self.shape.n_points}, 2), got {pts.shape}")
        img = np.asarray(image)
        crop, origin = _face_crop(img, pts)
        if crop is None:
            return self._failed(pts)
        images: dict[int, tuple[np.ndarray, float]] = {}
        r = self._fit_crop(crop, origin, pts, iters, tol, n_pose, images)
        # (a fit without iterations is the projection of its start: no second start)
        start = self.restart_shape(r) if self.restart and any(iters) else None
        if start is not None:
            # the same crop and level images, so the two residuals compare like with like
            r2 = self._fit_crop(crop, origin, start, iters, tol, n_pose, images)
            r2.restarted = True
            if r2.residual < r.residual:
                return r2
        return r

    def restart_shape(self, r: FitResult) -> np.ndarray | None:
        """The second start of a fit (``restart``): the shape of the training frame whose
        grey appearance at the finest level is nearest the fit's (Euclidean, in sd), at the
        fit's pose. None when the model keeps no training appearance
        (``FitLevel.templates``), the fit failed, the fit is not near any training frame
        (``restart_limit``), or the start is where the fit already is (within 0.1% of the
        face size, RMS over points). (Of the three nearest, the one
        whose start has the lowest residual did worse: speaker-b's labelled frame 33 went
        from 1.0% to 2.1% of the interocular distance.)"""
        lam = self.model.fit_levels[self.level_indices[-1]].templates
        train = self.model.training_shape_params
        ok = np.isfinite(r.residual) and len(r.appearance_params)
        if lam is None or not ok or len(lam) != len(train) or not len(lam):
            return None
        d = lam - r.appearance_params
        d2 = np.einsum("ij,ij->i", d, d)
        c = int(np.argmin(d2))
        if d2[c] >= self.restart_limit:
            return None
        start = self.shape.instance(train[c], r.pose)
        rms = float(np.sqrt(np.mean(np.sum((start - r.points) ** 2, axis=1))))
        return None if rms < 1e-3 * face_size(r.points) else start

    def _fit_crop(
        self,
        crop: np.ndarray,
        origin: np.ndarray,
        pts: np.ndarray,
        iters: tuple[int, ...],
        tol: float,
        n_pose: int,
        images: dict[int, tuple[np.ndarray, float]],
    ) -> FitResult:
        """Coarse to fine in ``crop`` (its origin in the image) from ``pts`` (image
        pixels). ``images`` caches each level's image (made on the first call)."""
        pts = pts - origin
        infos: list[LevelInfo] = []
        total = 0
        lv = self.levels[-1]
        first = next((i for i, n_it in enumerate(iters) if n_it > 0), len(iters) - 1)
        for i, (lv, n_it) in enumerate(zip(self.levels, iters)):
            if n_it == 0 and i < len(iters) - 1:  # a skipped level costs nothing
                infos.append(LevelInfo(lv.face_size, 0, float("nan"), float("nan"), False))
                continue
            if i not in images:
                images[i] = level_image(crop, face_size(pts), lv.face_size)
            small, f = images[i]
            if small.shape[0] < 2 or small.shape[1] < 2:
                return self._failed(pts + origin)
            pl = scale_points(pts, f)
            pl, p, q, info = lv.run(
                small, pl, n_it, tol, n_pose if i == first else 0, self.backtrack
            )
            info.update_px /= f
            pts = pl if f == 1.0 else (pl + 0.5) / f - 0.5
            infos.append(info)
            total += info.iterations
        # the finest level's error image and residual at the returned shape
        err = lv._err
        residual = infos[-1].residual
        pts = pts + origin
        # the level's state in image terms (the same as self.shape.project(pts), cheaper)
        shape_params = p / lv.sd if lv.k else np.zeros(0)
        pose = np.array(
            [
                (1.0 + q[0]) / f - 1.0,
                q[1] / f,
                (q[2] + 0.5) / f - 0.5 + origin[0],
                (q[3] + 0.5) / f - 0.5 + origin[1],
            ]
        )
        last = infos[-1]
        return FitResult(
            points=pts,
            shape_params=shape_params,
            pose=pose,
            iterations=total,
            residual=residual,
            relative_residual=residual / max(lv.contrast(err), 1e-12),
            converged=last.converged,
            appearance_params=lv.appearance_params(err),
            levels=infos,
        )

    def _failed(self, pts: np.ndarray) -> FitResult:
        shape_params, pose = self.shape.project(pts)
        return FitResult(pts.copy(), shape_params, pose, 0, float("inf"), float("inf"), False)


def _face_crop(image: np.ndarray, pts: np.ndarray) -> tuple[np.ndarray | None, np.ndarray]:
    """The grey float32 square around ``pts`` the fit can reach, and its origin (x, y).

    Only this region is converted and anti-aliased: a margin of a quarter of the face size
    round the shape's bounding box (a fit moves far less within one image). The region is square so
    that :func:`level_image`'s one scale factor is exact in x and y (for a w x h image it
    resizes to round(w f) x round(h f), whose two true factors differ by up to 0.5 / h f;
    at a 64 px level that is a few tenths of a pixel of systematic error across the face).
    Parts of the square beyond the image are 0, the value the warp samples outside an
    image anyway.
    """
    h, w = image.shape[:2]
    fs = face_size(pts)
    if not np.isfinite(fs) or fs <= 0:
        return None, np.zeros(2)
    lo, hi = pts.min(0), pts.max(0)
    side = int(np.ceil(float((hi - lo).max()) + 0.5 * fs + 8.0))
    x0, y0 = (np.floor((lo + hi) / 2 - side / 2)).astype(int)
    x1, y1 = x0 + side, y0 + side
    cx0, cy0, cx1, cy1 = max(x0, 0), max(y0, 0), min(x1, w), min(y1, h)
    if cx1 - cx0 < 2 or cy1 - cy0 < 2:
        return None, np.zeros(2)
    sub = image[cy0:cy1, cx0:cx1]
    if sub.ndim == 3:
        grey = to_grey(sub)
    elif sub.dtype == np.uint8:
        grey = np.multiply(sub, _F32(1.0 / 255.0), dtype=_F32)
    else:
        grey = np.ascontiguousarray(sub, dtype=_F32)
    if grey.shape != (side, side):
        full = np.zeros((side, side), _F32)
        full[cy0 - y0 : cy1 - y0, cx0 - x0 : cx1 - x0] = grey
        grey = full
    return grey, np.array([x0, y0], dtype=np.float64)
