"""The piecewise-affine warp between the model's base frame and an image.

The base frame is a small image in which the mean shape ``s0`` sits at fixed pixel positions
(``base_points``). Every base-frame pixel inside the mesh is precomputed once: which triangle
it lies in and its barycentric coordinates there. Warping an image onto the base frame for a
shape ``s`` is then one gather-and-sum per pixel (its position in the image is the same
barycentric combination of ``s``'s triangle vertices) and one ``cv2.remap``: no per-pixel
Python, no per-frame triangle search.

References
----------
Matthews, I. & Baker, S. (2004). Active Appearance Models Revisited. IJCV 60(2), sec. 4.1.1
(piecewise affine warps) and 4.1.2 (their Jacobian).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import cv2
import numpy as np

REMAP_ROW = 1024
"""cv2.remap's maps must stay under 32767 columns: scattered samples are laid out in rows."""


def sample_points(
    image: np.ndarray,
    xy: np.ndarray,
    border_mode: int = cv2.BORDER_CONSTANT,
    border_value: float = 0.0,
) -> np.ndarray:
    """Bilinear samples of ``image`` at (m, 2) float32 positions ``xy``: (m,) or (m, C).

    One ``cv2.remap`` over the positions laid out in rows of ``REMAP_ROW`` (a (1, m) map
    fails once m reaches 32767, i.e. for faces above about 200 px).
    """
    m = len(xy)
    if m <= REMAP_ROW:
        mx = np.ascontiguousarray(xy[:, 0], dtype=np.float32).reshape(1, -1)
        my = np.ascontiguousarray(xy[:, 1], dtype=np.float32).reshape(1, -1)
    else:
        rows = -(-m // REMAP_ROW)
        grid = np.zeros((rows * REMAP_ROW, 2), np.float32)
        grid[:m] = xy
        mx = grid[:, 0].reshape(rows, REMAP_ROW)
        my = grid[:, 1].reshape(rows, REMAP_ROW)
    out = cv2.remap(
        image, mx, my, cv2.INTER_LINEAR, borderMode=border_mode, borderValue=border_value
    )
    if out.ndim == 3:
        return out.reshape(-1, out.shape[2])[:m]
    return out.reshape(-1)[:m]


def barycentric(points: np.ndarray, tri_vertices: np.ndarray) -> np.ndarray:
    """Barycentric coordinates of (m, 2) ``points`` in one triangle (3, 2): (m, 3)."""
    a, b, c = tri_vertices
    v0, v1 = b - a, c - a
    d = v0[0] * v1[1] - v1[0] * v0[1]
    r = points - a
    l1 = (r[:, 0] * v1[1] - v1[0] * r[:, 1]) / d
    l2 = (v0[0] * r[:, 1] - r[:, 0] * v0[1]) / d
    return np.stack([1.0 - l1 - l2, l1, l2], axis=1)


@dataclass
class BaseFrame:
    """The base frame: mesh at ``base_points`` in an image of ``shape``.

    Attributes
    ----------
    base_points : (n_points, 2) float64, x then y, base-frame pixels
    triangles : (n_triangles, 3) int32
    shape : (height, width)
    mask : (height, width) bool, pixels whose centre lies in the mesh
    pixels : (m, 2) int, (row, col) of the masked pixels, row-major order
    tri_index : (m,) int32, triangle of each masked pixel
    bary : (m, 3) float64, barycentric coordinates of each masked pixel in its triangle
    """

    base_points: np.ndarray
    triangles: np.ndarray
    shape: tuple[int, int]
    mask: np.ndarray = field(repr=False)
    pixels: np.ndarray = field(repr=False)
    tri_index: np.ndarray = field(repr=False)
    bary: np.ndarray = field(repr=False)

    @classmethod
    def build(
        cls, base_points: np.ndarray, triangles: np.ndarray, shape: tuple[int, int]
    ) -> BaseFrame:
        pts = np.asarray(base_points, dtype=np.float64)
        tri = np.asarray(triangles, dtype=np.int32)
        h, w = int(shape[0]), int(shape[1])
        owner = np.full((h, w), -1, dtype=np.int32)
        bary_img = np.zeros((h, w, 3), dtype=np.float64)
        eps = 1e-9
        for t, (i, j, k) in enumerate(tri):
            v = pts[[i, j, k]]
            lo = np.maximum(np.floor(v.min(0)).astype(int), 0)
            hi = np.minimum(np.ceil(v.max(0)).astype(int), [w - 1, h - 1])
            if np.any(hi < lo):
                continue
            xs, ys = np.meshgrid(np.arange(lo[0], hi[0] + 1), np.arange(lo[1], hi[1] + 1))
            P = np.stack([xs.ravel(), ys.ravel()], 1).astype(np.float64)
            bc = barycentric(P, v)
            inside = np.all(bc >= -eps, axis=1)
            free = owner[P[inside, 1].astype(int), P[inside, 0].astype(int)] < 0
            sel = P[inside][free].astype(int)
            owner[sel[:, 1], sel[:, 0]] = t
            bary_img[sel[:, 1], sel[:, 0]] = bc[inside][free]
        mask = owner >= 0
        rows, cols = np.nonzero(mask)
        return cls(
            base_points=pts,
            triangles=tri,
            shape=(h, w),
            mask=mask,
            pixels=np.stack([rows, cols], 1),
            tri_index=owner[rows, cols],
            bary=bary_img[rows, cols],
        )

    @property
    def n_pixels(self) -> int:
        return len(self.tri_index)

    @property
    def pixel_vertices(self) -> np.ndarray:
        """(m, 3) int32: the vertex indices of each masked pixel's triangle."""
        return self.triangles[self.tri_index]

    def sample_coords(self, points: np.ndarray) -> np.ndarray:
        """Where each masked base-frame pixel lands in an image whose shape is ``points``.

        points : (n_points, 2) float64 -> (m, 2) float32 image coordinates (x, y).
        """
        P = np.asarray(points, dtype=np.float64)[self.pixel_vertices]  # (m, 3, 2)
        return np.einsum("mk,mkd->md", self.bary, P).astype(np.float32)

    def warp(self, image: np.ndarray, points: np.ndarray, border_value: float = 0.0) -> np.ndarray:
        """Sample ``image`` at the base-frame pixels for the shape ``points``.

        Returns (m,) for a grey image or (m, C) for a colour image, in the image's dtype
        converted to float32, bilinear, border pixels constant.
        """
        xy = self.sample_coords(points)
        img = image if image.dtype == np.float32 else image.astype(np.float32)
        return sample_points(img, xy, border_value=border_value)

    def to_image(self, values: np.ndarray, fill: float = 0.0) -> np.ndarray:
        """(m,) or (m, C) masked-pixel values to a (h, w) or (h, w, C) base-frame image."""
        v = np.asarray(values)
        if v.ndim == 1:
            out = np.full(self.shape, fill, dtype=v.dtype)
        else:
            out = np.full((*self.shape, v.shape[1]), fill, dtype=v.dtype)
        out[self.pixels[:, 0], self.pixels[:, 1]] = v
        return out

    def from_image(self, image: np.ndarray) -> np.ndarray:
        """A base-frame image to its (m,) or (m, C) masked-pixel values."""
        return np.asarray(image)[self.pixels[:, 0], self.pixels[:, 1]]

    def rescaled(self, factor: float) -> BaseFrame:
        """The same mesh in a base frame ``factor`` times the size (for coarse levels)."""
        h, w = self.shape
        shape = (max(2, int(round(h * factor))), max(2, int(round(w * factor))))
        # pixel centres: x' + 0.5 = (x + 0.5) * factor
        pts = (self.base_points + 0.5) * factor - 0.5
        return BaseFrame.build(pts, self.triangles, shape)


def make_base_frame(mean: np.ndarray, triangles: np.ndarray, margin: float = 2.0) -> BaseFrame:
    """Place a centred model-frame mean shape into a base frame with ``margin`` pixels."""
    m = np.asarray(mean, dtype=np.float64)
    lo = m.min(0)
    pts = m - lo + margin
    w = int(np.ceil(pts[:, 0].max() + margin)) + 1
    h = int(np.ceil(pts[:, 1].max() + margin)) + 1
    return BaseFrame.build(pts, triangles, (h, w))
