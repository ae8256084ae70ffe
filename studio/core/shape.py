"""Shapes, Procrustes alignment, the similarity (pose) basis and the shape model.

A shape is ``s = N(s0 + S p; q)``: the mean shape ``s0`` (centred at the origin of the model
frame) plus a linear combination of orthonormal shape modes ``S`` with parameters ``p``,
placed in the image by a similarity transform ``N`` with parameters ``q = (a, b, tx, ty)``:

    x' = (1 + a) x - b y + tx
    y' = b x + (1 + a) y + ty

This keeps head pose (scale, rotation, translation) apart from expression everywhere
downstream: ``p`` never contains pose, ``q`` never contains expression.

References
----------
Matthews, I. & Baker, S. (2004). Active Appearance Models Revisited. IJCV 60(2), sec. 4.2
(the normalising similarity transform and its orthonormal 4-vector basis).
Gower, J. C. (1975). Generalized Procrustes analysis. Psychometrika 40.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from studio.core.pca import PCA, fit_pca, n_modes_for, orthonormalise

# ---------------------------------------------------------------------------- similarity


def similarity_matrix(q: np.ndarray) -> np.ndarray:
    """(3, 3) homogeneous matrix of similarity parameters ``q = (a, b, tx, ty)``."""
    a, b, tx, ty = np.asarray(q, dtype=np.float64)
    return np.array([[1 + a, -b, tx], [b, 1 + a, ty], [0.0, 0.0, 1.0]])


def matrix_to_similarity(m: np.ndarray) -> np.ndarray:
    """Inverse of :func:`similarity_matrix` (the matrix must be a similarity)."""
    return np.array([m[0, 0] - 1.0, m[1, 0], m[0, 2], m[1, 2]])


def apply_similarity(q: np.ndarray, points: np.ndarray) -> np.ndarray:
    """Apply ``q`` to (n, 2) points."""
    m = similarity_matrix(q)
    return points @ m[:2, :2].T + m[:2, 2]


def invert_similarity(q: np.ndarray) -> np.ndarray:
    return matrix_to_similarity(np.linalg.inv(similarity_matrix(q)))


def compose_similarity(q_outer: np.ndarray, q_inner: np.ndarray) -> np.ndarray:
    """Parameters of ``N(N(x; q_inner); q_outer)``."""
    return matrix_to_similarity(similarity_matrix(q_outer) @ similarity_matrix(q_inner))


def fit_similarity(src: np.ndarray, dst: np.ndarray) -> np.ndarray:
    """Least-squares similarity ``q`` mapping (n, 2) ``src`` onto ``dst`` (Umeyama, no
    reflection)."""
    src = np.asarray(src, dtype=np.float64)
    dst = np.asarray(dst, dtype=np.float64)
    ms, md = src.mean(0), dst.mean(0)
    s, d = src - ms, dst - md
    den = (s**2).sum()
    if den <= 0:
        return np.array([0.0, 0.0, *(md - ms)])
    # complex-number form: d ~ z s, z = (1 + a) + i b
    ca = ((s * d).sum()) / den
    cb = ((s[:, 0] * d[:, 1] - s[:, 1] * d[:, 0]).sum()) / den
    a, b = ca - 1.0, cb
    t = md - np.array([ca * ms[0] - cb * ms[1], cb * ms[0] + ca * ms[1]])
    return np.array([a, b, t[0], t[1]])


def pose_from_similarity(q: np.ndarray) -> dict[str, float]:
    """Human-readable pose: scale, rotation (degrees), translation."""
    a, b, tx, ty = (float(v) for v in q)
    return {
        "scale": float(np.hypot(1 + a, b)),
        "rotation_deg": float(np.degrees(np.arctan2(b, 1 + a))),
        "tx": tx,
        "ty": ty,
    }


def similarity_from_pose(scale: float, rotation_deg: float, tx: float, ty: float) -> np.ndarray:
    r = np.radians(rotation_deg)
    return np.array([scale * np.cos(r) - 1.0, scale * np.sin(r), tx, ty])


# ---------------------------------------------------------------------------- Procrustes


def procrustes_align(
    shapes: np.ndarray, max_iter: int = 100, tol: float = 1e-10
) -> tuple[np.ndarray, np.ndarray]:
    """Generalised Procrustes alignment.

    Parameters
    ----------
    shapes : (n_shapes, n_points, 2) float64

    Returns
    -------
    aligned : (n_shapes, n_points, 2) every shape similarity-aligned to the mean
    mean : (n_points, 2) the mean shape, centred, with unit Frobenius norm

    The first shape fixes the orientation of the reference, so the mean is not rotated
    arbitrarily. Each iteration aligns all shapes to the current mean and recomputes it.
    """
    X = np.asarray(shapes, dtype=np.float64)
    if X.ndim != 3 or X.shape[2] != 2:
        raise ValueError(f"shapes must be (n_shapes, n_points, 2), got {X.shape}")
    X = X - X.mean(1, keepdims=True)
    ref = X[0] / np.linalg.norm(X[0])
    mean = ref
    aligned = X
    for _ in range(max_iter):
        aligned = np.stack([apply_similarity(fit_similarity(x, mean), x) for x in X])
        new = aligned.mean(0)
        new -= new.mean(0)
        # keep the reference's orientation and unit size
        new = apply_similarity(fit_similarity(new, ref), new)
        new /= np.linalg.norm(new)
        done = np.linalg.norm(new - mean) < tol
        mean = new
        if done:
            break
    aligned = np.stack([apply_similarity(fit_similarity(x, mean), x) for x in X])
    return aligned, mean


# ---------------------------------------------------------------------------- shape model


def similarity_basis(mean: np.ndarray) -> np.ndarray:
    """(4, 2n) orthonormal basis of the similarity transforms of a centred mean shape.

    Rows: ``s0`` (scale), ``s0`` rotated by 90 degrees, unit x translation, unit y
    translation (Matthews & Baker 2004, eq. 42), each normalised.
    """
    s0 = np.asarray(mean, dtype=np.float64)
    s0 = s0 - s0.mean(0)
    n = len(s0)
    rows = np.stack(
        [
            s0.reshape(-1),
            np.stack([-s0[:, 1], s0[:, 0]], 1).reshape(-1),
            np.tile([1.0, 0.0], n),
            np.tile([0.0, 1.0], n),
        ]
    )
    return rows / np.linalg.norm(rows, axis=1, keepdims=True)


@dataclass
class ShapeModel:
    """Point distribution model in the model frame.

    Attributes
    ----------
    mean : (n_points, 2) float64, centred at the origin, scaled to the base frame's size
        (so model-frame units are base-frame pixels)
    pca : PCA over (2 n_points,) shape vectors; components orthonormal and orthogonal to
        the similarity basis
    """

    mean: np.ndarray
    pca: PCA

    @property
    def n_points(self) -> int:
        return len(self.mean)

    @property
    def n_modes(self) -> int:
        return self.pca.n_modes

    @property
    def components(self) -> np.ndarray:
        return self.pca.components

    @property
    def sd(self) -> np.ndarray:
        return self.pca.sd

    def similarity_basis(self) -> np.ndarray:
        return similarity_basis(self.mean)

    def instance(
        self,
        shape_params: np.ndarray | None = None,
        pose: np.ndarray | None = None,
    ) -> np.ndarray:
        """Shape for ``shape_params`` (k,) in sd and similarity ``pose`` q (4,): (n, 2)."""
        s = self.mean.reshape(-1).copy()
        if shape_params is not None and self.n_modes:
            p = np.asarray(shape_params, dtype=np.float64)[: self.n_modes]
            s = s + (p * self.sd[: len(p)]) @ self.components[: len(p)]
        pts = s.reshape(-1, 2)
        return pts if pose is None else apply_similarity(pose, pts)

    def project(self, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Image shape (n, 2) to ``(shape_params in sd, pose q)``; pose by least squares
        similarity, expression by projection of the pose-normalised residual."""
        pts = np.asarray(points, dtype=np.float64)
        q = fit_similarity(self.mean, pts)
        local = apply_similarity(invert_similarity(q), pts)
        p = (local.reshape(-1) - self.mean.reshape(-1)) @ self.components.T
        return p / self.sd, q

    def reconstruct(self, points: np.ndarray) -> np.ndarray:
        """The closest shape the model can represent (same pose)."""
        p, q = self.project(points)
        return self.instance(p, q)


def build_shape_model(
    shapes: np.ndarray,
    size: float = 100.0,
    variance: float | None = 0.95,
    n_modes: int | None = None,
) -> ShapeModel:
    """Procrustes-align ``shapes`` (n_shapes, n_points, 2) and fit the shape PCA.

    ``size`` is the face size (mean of bounding box width and height) of the mean shape in
    the model frame, in base-frame pixels. Shape modes are made orthogonal to the
    similarity basis so they cannot express pose.
    """
    aligned, mean = procrustes_align(shapes)
    wh = mean.max(0) - mean.min(0)
    scale = size / float(wh.mean())
    mean = mean * scale
    aligned = aligned * scale
    # re-align to the scaled mean (removes residual pose exactly in the linearised sense)
    aligned = np.stack([apply_similarity(fit_similarity(x, mean), x) for x in aligned])
    X = aligned.reshape(len(aligned), -1)
    sim = similarity_basis(mean)
    Xc = X - mean.reshape(-1)
    Xc = Xc - (Xc @ sim.T) @ sim
    full = fit_pca(Xc + mean.reshape(-1), variance=None, mean=mean.reshape(-1))
    comps = orthonormalise(full.components, against=sim)
    k = len(comps)
    var = full.variances[:k]
    keep = n_modes_for(var, variance, n_modes)
    pca = PCA(mean.reshape(-1), comps[:keep], var[:keep], float(full.total_variance))
    model = ShapeModel(mean=mean, pca=pca)
    if keep and len(X) > 1:
        # "sd of the training data" literally: the spread of the training shapes' own
        # parameters as ``project`` computes them (least-squares pose, then projection)
        P = np.stack([model.project(x.reshape(-1, 2))[0] * model.sd for x in X])
        pca.variances = np.maximum(P.var(axis=0, ddof=1), 1e-12 * var[0])
        # ... and the total of the same pose-normalised shapes, so retained <= 1
        local = np.stack(
            [
                apply_similarity(
                    invert_similarity(fit_similarity(mean, x.reshape(-1, 2))), x.reshape(-1, 2)
                ).reshape(-1)
                for x in X
            ]
        )
        pca.total_variance = float(max(local.var(axis=0, ddof=1).sum(), pca.variances.sum()))
    return model
