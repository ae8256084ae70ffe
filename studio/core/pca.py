"""Principal component analysis as plain data: a mean, orthonormal components, variances."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass
class PCA:
    """A linear model ``x = mean + components.T @ w``.

    Attributes
    ----------
    mean : (d,) float64
    components : (k, d) float64, orthonormal rows
    variances : (k,) float64, the training variance along each component (eigenvalues),
        descending
    total_variance : float, the training data's total variance (sum over all components)
    """

    mean: np.ndarray
    components: np.ndarray
    variances: np.ndarray
    total_variance: float

    @property
    def n_modes(self) -> int:
        return len(self.variances)

    @property
    def sd(self) -> np.ndarray:
        """(k,) standard deviation of the training data along each component."""
        return np.sqrt(np.maximum(self.variances, 1e-300))

    @property
    def retained(self) -> float:
        """Fraction of the training variance the kept components explain."""
        return float(self.variances.sum() / self.total_variance) if self.total_variance else 1.0

    def project(self, x: np.ndarray) -> np.ndarray:
        """(d,) or (n, d) data to (k,) or (n, k) weights in data units."""
        return (np.asarray(x, dtype=np.float64) - self.mean) @ self.components.T

    def reconstruct(self, w: np.ndarray) -> np.ndarray:
        """(k,) or (n, k) weights in data units to (d,) or (n, d) data."""
        return self.mean + np.asarray(w, dtype=np.float64) @ self.components

    def project_sd(self, x: np.ndarray) -> np.ndarray:
        """Weights in units of standard deviations."""
        return self.project(x) / self.sd

    def reconstruct_sd(self, w_sd: np.ndarray) -> np.ndarray:
        return self.reconstruct(np.asarray(w_sd, dtype=np.float64) * self.sd)

    def truncated(self, n_modes: int) -> PCA:
        n = int(max(0, min(n_modes, self.n_modes)))
        return PCA(self.mean, self.components[:n], self.variances[:n], self.total_variance)


def n_modes_for(variances: np.ndarray, variance: float | None, n_modes: int | None) -> int:
    """Number of components that keep ``variance`` of the total (or exactly ``n_modes``)."""
    v = np.asarray(variances, dtype=np.float64)
    if n_modes is not None:
        return int(max(0, min(n_modes, len(v))))
    if variance is None or variance >= 1.0:
        return int(np.count_nonzero(v > 1e-12 * max(v.max(initial=0.0), 1e-300)))
    total = v.sum()
    if total <= 0:
        return 0
    cum = np.cumsum(v) / total
    return int(min(len(v), np.searchsorted(cum, variance - 1e-12) + 1))


def fit_pca(
    data: np.ndarray,
    variance: float | None = 0.95,
    n_modes: int | None = None,
    mean: np.ndarray | None = None,
) -> PCA:
    """PCA of ``data`` (n_samples, d) keeping ``variance`` of the total, or ``n_modes``.

    Uses the thin SVD of the centred data, so it is cheap when n_samples << d (the usual
    case: 20 training frames, thousands of pixels). Component signs are fixed so the
    largest-magnitude entry of each is positive, which makes models reproducible.
    """
    X = np.asarray(data, dtype=np.float64)
    if X.ndim != 2 or len(X) < 1:
        raise ValueError(f"data must be (n_samples, d), got {X.shape}")
    mu = X.mean(0) if mean is None else np.asarray(mean, dtype=np.float64)
    Xc = X - mu
    n = len(X)
    if n < 2:
        return PCA(mu, np.zeros((0, X.shape[1])), np.zeros(0), 0.0)
    _, s, vt = np.linalg.svd(Xc, full_matrices=False)
    var = s**2 / (n - 1)
    total = float(var.sum())
    k = n_modes_for(var, variance, n_modes)
    comps = vt[:k]
    # deterministic signs
    idx = np.argmax(np.abs(comps), axis=1)
    signs = np.sign(comps[np.arange(k), idx])
    signs[signs == 0] = 1
    comps = comps * signs[:, None]
    return PCA(mu, comps, var[:k], total)


def orthonormalise(basis: np.ndarray, against: np.ndarray | None = None) -> np.ndarray:
    """Orthonormal rows spanning ``basis`` minus its projection onto ``against`` (rows
    orthonormal). Rows that vanish are dropped."""
    B = np.asarray(basis, dtype=np.float64).copy()
    if against is not None and len(against):
        B -= (B @ against.T) @ against
    out = []
    for b in B:
        for o in out:
            b = b - (b @ o) * o
        nb = np.linalg.norm(b)
        if nb > 1e-10:
            out.append(b / nb)
    return np.asarray(out).reshape(len(out), B.shape[1])
