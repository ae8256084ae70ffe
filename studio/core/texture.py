"""Base-frame textures of an AAM for the renderers: projection of a frame's pixels onto the
appearance model (:class:`Projector`), the border-filled appearance texture for parameters
(:class:`Texturer`), and the linear border fill they use (:func:`fill_linear`).

Moved here from ``studio.pipeline.export`` so that the compositor (``studio.render``), the
export, live mode and the preview share one implementation.
"""

from __future__ import annotations

import math
from typing import TYPE_CHECKING

import cv2
import numpy as np

from studio.core.warp import REMAP_ROW

if TYPE_CHECKING:
    from studio.core.model import AAM

__all__ = ["Projector", "Texturer", "fill_linear"]


class Projector:
    """:meth:`AAM.project_appearance` with the per-frame work cut down: the pixels'
    vertices and barycentric weights are gathered once, and the (block-)orthonormal
    appearance basis is one matrix.

    Where a frame's ~5 ms went (1080p, speaker-e, one BLAS thread) and what is left: the
    sample positions (``w0 p[v0] + w1 p[v1] + w2 p[v2]`` per base-frame pixel) took 1.2 ms
    as numpy's fancy indexing of (n_points, 2) rows (``np.take`` is 15x faster) and
    (m, 1) x (m, 2) broadcasts, whose inner loops are two elements long (the weights are
    now stored repeated, (m, 2)); the same float64 operations in the same order, so the
    same float32 positions bit for bit (tests/core/test_projector_exact.py), in a fifth of
    the time, written straight into the remap's two-channel map (:meth:`maps`). The basis
    product is float32 (see ``__init__``). Left: in
    :class:`~studio.pipeline.export.frame.FaceBoxProjector`, the box's float conversion
    and INTER_AREA shrink (~1.5 ms; the aligned box is 1.25-1.6x the face's), the remap
    (~0.2 ms), the product (~0.2 ms).
    """

    def __init__(self, model: AAM):
        base = model.base
        tri = base.pixel_vertices
        self.v = [np.ascontiguousarray(tri[:, k]) for k in range(3)]
        self.w = [np.ascontiguousarray(base.bary[:, k : k + 1]) for k in range(3)]
        # the same for np.take of whole rows and (m, 2) products of contiguous arrays (the
        # class docstring)
        self._vi = [np.ascontiguousarray(v, dtype=np.intp) for v in self.v]
        self._w2 = [np.repeat(w, 2, axis=1) for w in self.w]
        app = model.appearance
        self.channels = app.channels
        # float32: the product reads half the bytes (the 4 MB float64 basis of a 12800-pixel
        # colour model came from memory each frame, the GL pass having evicted it: 0.40 ->
        # 0.21 ms per 1080p frame); the parameters move by ~2e-7 sd (the box's alignment
        # moves them by ~1e-3), tests/core/test_projector_exact.py
        self.mean = np.ascontiguousarray(app.mean.reshape(-1), dtype=np.float32)
        self.basis = np.ascontiguousarray(app.basis(), dtype=np.float32)
        self.sd = app.sd
        self.face_size = model.face_size

    @staticmethod
    def sample_box(points: np.ndarray, size: tuple[int, int]) -> tuple[int, int, int, int]:
        """(x0, y0, x1, y1), exclusive ends: the pixels of a (width, height) frame sampled
        for ``points`` when the face needs no shrinking (its bounding box plus the bilinear
        neighbours; the whole frame when that box is degenerate)."""
        pts = np.asarray(points, dtype=np.float64)
        w, h = int(size[0]), int(size[1])
        lo, hi = pts.min(axis=0), pts.max(axis=0)
        x0 = min(max(math.floor(lo[0]) - 2, 0), w)
        y0 = min(max(math.floor(lo[1]) - 2, 0), h)
        x1 = min(max(math.ceil(hi[0]) + 3, 0), w)
        y1 = min(max(math.ceil(hi[1]) + 3, 0), h)
        if x1 - x0 < 2 or y1 - y0 < 2:
            return 0, 0, w, h
        return x0, y0, x1, y1

    def maps(self, points: np.ndarray) -> np.ndarray:
        """The remap map of the base-frame pixels for the shape ``points`` ((n_points, 2)
        float64, in the sampled image's pixels): (rows, REMAP_ROW, 2) float32 (x, y),
        pixel ``j``'s position at flat index ``j`` (the rest 0; (1, m, 2) for m up to
        REMAP_ROW): each pixel's ``w0 p[v0] + w1 p[v1] + w2 p[v2]`` (its triangle's
        vertices and barycentric weights, float64, in that order) rounded to float32."""
        m = len(self._vi[0])
        n = -(-m // REMAP_ROW) * REMAP_ROW if m > REMAP_ROW else m
        out = np.empty((n, 2), np.float32)
        out[m:] = 0.0
        pts = np.ascontiguousarray(points, dtype=np.float64)
        (v0, v1, v2), (w0, w1, w2) = self._vi, self._w2
        acc = w0 * np.take(pts, v0, axis=0)
        acc += w1 * np.take(pts, v1, axis=0)
        acc += w2 * np.take(pts, v2, axis=0)
        out[:m] = acc  # float64 -> float32, rounded as astype rounds
        return out.reshape(-1, min(n, REMAP_ROW), 2)

    def sample(self, image: np.ndarray, points: np.ndarray) -> np.ndarray:
        """Bilinear samples of ``image`` at the base-frame pixels for ``points`` (in
        ``image``'s pixels): (m, C) or (m,) float32, as
        :func:`studio.core.warp.sample_points` of the positions gives them."""
        out = cv2.remap(
            image, self.maps(points), None, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT
        )
        m = len(self._vi[0])
        if out.ndim == 3:
            return out.reshape(-1, out.shape[2])[:m]
        return out.reshape(-1)[:m]

    def _params(self, vals: np.ndarray) -> np.ndarray:
        """(k,) float64 parameters, sd, of the (m, C) float32 samples ``vals`` (kept as
        :attr:`last_values`): the basis (float32, one BLAS sgemv) times the samples less
        the mean."""
        self.last_values = vals
        return (self.basis @ (vals.reshape(-1) - self.mean)) / self.sd

    def __call__(self, image: np.ndarray, points: np.ndarray) -> np.ndarray:

        from studio.core.model import level_image, scale_points
        from studio.core.template import face_size

        pts = np.asarray(points, dtype=np.float64)
        fs = face_size(pts)
        if self.face_size / max(fs, 1e-6) >= 0.75:  # level_image's test: no shrinking
            h, w = image.shape[:2]
            x0, y0, x1, y1 = self.sample_box(pts, (w, h))
            small = image[y0:y1, x0:x1].astype(np.float32) * np.float32(1.0 / 255.0)
            pts = pts - [x0, y0]
        else:
            img = image.astype(np.float32) * np.float32(1.0 / 255.0)
            small, f = level_image(img, fs, self.face_size)
            pts = scale_points(pts, f)
        return self._params(self.sample(small, pts))


def fill_linear(images: np.ndarray, mask: np.ndarray, rounds: int) -> np.ndarray:
    """The border fill of :func:`studio.core.render_cpu.prepare_texture` without its clip,
    applied to a stack (k, h, w, c) of base-frame images: the fill is linear, so the filled
    mean plus the filled modes is the filled texture."""
    import cv2

    out = images.copy()
    filled = mask.astype(bool).copy()
    out[:, ~filled] = 0.0
    kernel = np.ones((3, 3), np.float32)
    k, h, w, c = out.shape
    flat = out.transpose(1, 2, 0, 3).reshape(h, w, k * c)
    for _ in range(rounds):
        wgt = filled.astype(np.float32)
        num = np.stack(
            [
                cv2.filter2D(
                    np.ascontiguousarray(flat[..., j] * wgt),
                    -1,
                    kernel,
                    borderType=cv2.BORDER_CONSTANT,
                )
                for j in range(k * c)
            ],
            axis=-1,
        )
        den = cv2.filter2D(wgt, -1, kernel, borderType=cv2.BORDER_CONSTANT)
        grow = (~filled) & (den > 0.5)
        if not grow.any():
            break
        flat[grow] = num[grow] / den[grow, None]
        filled |= grow
    if not filled.all():
        flat[~filled] = flat[mask.astype(bool)].mean(0)
    return flat.reshape(h, w, k, c).transpose(2, 0, 1, 3)


class Texturer:
    """The output model's appearance texture for parameters (sd), already border-filled
    for the renderers: ``clip(A0 + sum_i A_i sd_i lambda_i)`` over the whole base frame."""

    def __init__(self, model: AAM):
        from studio.core.render_cpu import TEXTURE_PAD_PX

        app = model.appearance
        base = app.base
        c = app.channels
        k = app.n_modes
        stack = np.zeros((k + 1, *base.shape, c), np.float32)
        stack[0][base.pixels[:, 0], base.pixels[:, 1]] = app.mean
        # the synthesis modes: the basis itself, or its border-blended version for a
        # multi-segment model (AppearanceModel.synthesis_basis)
        B = app.synthesis_basis().reshape(k, base.n_pixels, c) * app.sd[:, None, None]
        stack[1:, base.pixels[:, 0], base.pixels[:, 1]] = B
        filled = fill_linear(stack, base.mask, TEXTURE_PAD_PX)
        self.mean = np.ascontiguousarray(filled[0])
        self.modes = np.ascontiguousarray(filled[1:].reshape(k, -1))
        self.shape = self.mean.shape
        self._rows, self._cols = base.pixels[:, 0], base.pixels[:, 1]

    def __call__(
        self, appearance_params: np.ndarray, detail: np.ndarray | None = None
    ) -> np.ndarray:
        """The texture for ``appearance_params`` (sd), plus ``detail`` (h, w, c) float32
        (base-frame values added before the clip, e.g. from :meth:`residual`)."""
        tex = self._unclipped(appearance_params)
        if detail is not None:
            tex += detail
        return np.clip(tex, 0.0, 1.0, out=tex)

    def _unclipped(self, appearance_params: np.ndarray) -> np.ndarray:
        lam = np.asarray(appearance_params, dtype=np.float32)
        return self.mean + (lam @ self.modes).reshape(self.shape) if len(lam) else self.mean.copy()

    def residual(
        self, values: np.ndarray, appearance_params: np.ndarray, weight: float = 1.0
    ) -> np.ndarray:
        """(h, w, c) float32: ``weight`` times what the model leaves out of ``values``
        ((m, c) base-frame samples of a frame, whose parameters are ``appearance_params``):
        the samples minus the model's synthesis, inside the mask, zero outside."""
        rec = self._unclipped(appearance_params)[self._rows, self._cols]
        out = np.zeros(self.shape, np.float32)
        v = np.asarray(values, dtype=np.float32).reshape(len(self._rows), -1)
        out[self._rows, self._cols] = (v - rec) * np.float32(weight)
        return out
