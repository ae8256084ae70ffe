"""CPU face renderer: piecewise-affine texture mapping, feathered compositing, colour matching.

This module is the reference implementation (the *test oracle*) of the moderngl renderer in
:mod:`studio.render.gl`, and the fallback when no OpenGL context is available. It knows
nothing about AAMs: it takes a mesh and a texture.

Conventions (shared with the GL renderer, which must agree with them)
--------------------------------------------------------------------
Pixel centres
    Pixel ``(row i, column j)`` of an image has its centre at ``(x, y) = (j, i)``
    (0-based, pixel centres at integers), in the output frame and in the texture alike.
Coverage
    An output pixel belongs to the mesh when its centre lies inside a triangle of
    ``dst_points``. Vertex positions are first snapped to 1/256 px (``SUBPIXEL_BITS = 8``,
    what GL rasterisers use; llvmpipe reports ``GL_SUBPIXEL_BITS = 8``), then the test is
    exact (integer arithmetic). A centre exactly on an edge follows the *top-left rule* in
    image coordinates (y down): it belongs to the triangle for which the edge is a left
    edge (the triangle lies to its right) or a top edge (horizontal, triangle below). So
    triangles sharing an edge never both claim a pixel and never both miss it.
Overlaps (folded meshes)
    Where triangles overlap, the one with the lowest index wins (the GL renderer gets the
    same result with a depth test). Zero-area triangles cover nothing.
Texture sampling
    Inside triangle ``t`` the output pixel centre ``(x, y)`` maps to texture coordinates by
    the affine map that takes the triangle's ``dst_points`` to its ``tex_points`` (computed
    from the unsnapped points), and the texture is sampled bilinearly there, with texel
    centres at integers and edge texels repeated beyond the border (GL ``CLAMP_TO_EDGE``).
    Texels outside ``tex_mask`` are first filled from their neighbours inside it
    (:func:`prepare_texture`), so bilinear sampling at the mesh border does not pull in
    background.
Feathering
    The blend weight of a covered pixel is ``smoothstep(0, feather_px, d)`` where ``d`` is
    the Euclidean distance from its centre to the outer boundary of the mesh (the edges
    used by only one triangle), see :func:`face_distance`.

References
----------
B.-J. Theobald, I. Matthews, M. Mangini, J. R. Spies, T. R. Brick, J. F. Cohn and S. M.
Boker (2009). Mapping and manipulating facial expression. Language and Speech 52(2-3).
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Literal

import cv2
import numpy as np

SUBPIXEL_BITS = 8
"""Vertex positions are snapped to 1/2**SUBPIXEL_BITS px before the coverage test."""

ColourMatch = Literal["none", "mean", "meanstd"]
COLOUR_MATCH_MODES: tuple[str, ...] = ("none", "mean", "meanstd")

GAIN_LIMITS = (0.25, 4.0)
"""The std ratio used by ``colour_match="meanstd"`` is clipped to this range, so a flat band
(a blank texture, a saturated frame) cannot blow the face up."""

TEXTURE_PAD_PX = 3
"""How far outside ``tex_mask`` :func:`prepare_texture` extends the texture."""


# ---------------------------------------------------------------------------- inputs
def _as_float_image(image: np.ndarray, name: str) -> np.ndarray:
    img = np.asarray(image)
    if img.ndim != 3 or img.shape[2] != 3:
        raise ValueError(f"{name} must be (H, W, 3), got shape {img.shape}")
    if img.dtype == np.uint8:
        return img.astype(np.float32) * np.float32(1.0 / 255.0)
    return img.astype(np.float32, copy=False)


def _check_mesh(
    points: np.ndarray, triangles: np.ndarray, name: str
) -> tuple[np.ndarray, np.ndarray]:
    pts = np.asarray(points, dtype=np.float64)
    tri = np.asarray(triangles, dtype=np.int32)
    if pts.ndim != 2 or pts.shape[1] != 2:
        raise ValueError(f"{name} must be (n_points, 2), got shape {pts.shape}")
    if tri.ndim != 2 or tri.shape[1] != 3:
        raise ValueError(f"triangles must be (n_triangles, 3), got shape {tri.shape}")
    if len(tri) and (tri.min() < 0 or tri.max() >= len(pts)):
        raise ValueError(f"triangles index points outside 0..{len(pts) - 1}")
    if not np.all(np.isfinite(pts)):
        raise ValueError(f"{name} contains NaN or inf")
    return pts, tri


def prepare_texture(texture: np.ndarray, tex_mask: np.ndarray | None = None) -> np.ndarray:
    """The texture as float32 RGB in [0, 1], with texels outside ``tex_mask`` filled in.

    Each of ``TEXTURE_PAD_PX`` rounds gives every empty texel next to a filled one the mean
    of its filled 8-neighbours; texels still empty after that get the mean colour of the
    mask. Both renderers sample the result, so they agree at the mesh border too.

    Parameters
    ----------
    texture : (Hb, Wb, 3) float32 in [0, 1] or uint8 RGB
        Values outside [0, 1] (e.g. from an appearance model) are clipped.
    tex_mask : (Hb, Wb) bool or uint8, optional
        Texels inside the base mesh. None means all of them.

    Returns
    -------
    (Hb, Wb, 3) float32, C-contiguous
    """
    tex = np.clip(_as_float_image(texture, "texture"), 0.0, 1.0)
    if tex_mask is None:
        return np.ascontiguousarray(tex)
    mask = np.asarray(tex_mask)
    if mask.shape != tex.shape[:2]:
        raise ValueError(f"tex_mask shape {mask.shape} does not match texture {tex.shape[:2]}")
    filled = mask.astype(bool)
    if filled.all():
        return np.ascontiguousarray(tex)
    if not filled.any():
        return np.zeros_like(tex)
    out = tex.copy()
    out[~filled] = 0.0
    kernel = np.ones((3, 3), np.float32)
    for _ in range(TEXTURE_PAD_PX):
        w = filled.astype(np.float32)
        num = cv2.filter2D(out * w[..., None], -1, kernel, borderType=cv2.BORDER_CONSTANT)
        den = cv2.filter2D(w, -1, kernel, borderType=cv2.BORDER_CONSTANT)
        grow = (~filled) & (den > 0.5)
        if not grow.any():
            break
        out[grow] = num[grow] / den[grow, None]
        filled = filled | grow
    if not filled.all():
        out[~filled] = tex[mask.astype(bool)].mean(0, dtype=np.float64)
    return out


# ---------------------------------------------------------------------------- geometry
def signed_areas(points: np.ndarray, triangles: np.ndarray) -> np.ndarray:
    """(n_triangles,) float64: signed triangle areas, positive when the vertices run
    clockwise on screen (counter-clockwise in x-right, y-up axes)."""
    p = np.asarray(points, dtype=np.float64)
    t = np.asarray(triangles)
    a, b, c = p[t[:, 0]], p[t[:, 1]], p[t[:, 2]]
    return 0.5 * (
        (b[:, 0] - a[:, 0]) * (c[:, 1] - a[:, 1]) - (c[:, 0] - a[:, 0]) * (b[:, 1] - a[:, 1])
    )


def folded_triangles(
    points: np.ndarray,
    triangles: np.ndarray,
    reference_points: np.ndarray,
    min_area_ratio: float = 1e-3,
) -> np.ndarray:
    """Triangles that are folded over or collapsed in ``points`` relative to a reference.

    Parameters
    ----------
    points : (n_points, 2) float64
        The mesh to check, e.g. a fitted shape.
    triangles : (n_triangles, 3) int
    reference_points : (n_points, 2) float64
        An unfolded version of the same mesh, e.g. the mean shape or ``tex_points``.
    min_area_ratio : float
        A triangle counts as collapsed when its area falls below this fraction of its
        reference area, after scaling the reference to the size of ``points`` (so a
        uniformly smaller face is not flagged).

    Returns
    -------
    (n_triangles,) bool
        True where the signed area has the opposite sign to the reference, or has
        collapsed. Reference triangles of zero area are never flagged.
    """
    pts, tri = _check_mesh(points, triangles, "points")
    ref, _ = _check_mesh(reference_points, triangles, "reference_points")
    if ref.shape != pts.shape:
        raise ValueError(f"reference_points {ref.shape} and points {pts.shape} differ in shape")
    a = signed_areas(pts, tri)
    r = signed_areas(ref, tri)
    total_a = float(np.abs(a).sum())
    total_r = float(np.abs(r).sum())
    scale = total_a / total_r if total_r > 0 else 1.0
    valid = r != 0
    flipped = np.sign(a) != np.sign(r)
    collapsed = np.abs(a) < min_area_ratio * np.abs(r) * scale
    return valid & (flipped | collapsed)


def boundary_edges(triangles: np.ndarray) -> np.ndarray:
    """(n_edges, 2) int32: the mesh's outer boundary, the edges used by exactly one triangle."""
    t = np.asarray(triangles, dtype=np.int32)
    e = np.concatenate([t[:, [0, 1]], t[:, [1, 2]], t[:, [2, 0]]])
    e = np.sort(e, axis=1)
    u, counts = np.unique(e, axis=0, return_counts=True)
    return u[counts == 1].astype(np.int32)


def _clip_box(
    points: np.ndarray, out_shape: tuple[int, int], margin: float = 0.0
) -> tuple[int, int, int, int] | None:
    """Integer pixel box (x0, y0, x1, y1), exclusive ends, holding every pixel centre within
    ``margin`` of the points' bounding box, clipped to the image; None when empty."""
    h, w = out_shape
    lo = points.min(0) - margin
    hi = points.max(0) + margin
    x0 = max(0, int(np.ceil(lo[0])))
    y0 = max(0, int(np.ceil(lo[1])))
    x1 = min(w, int(np.floor(hi[0])) + 1)
    y1 = min(h, int(np.floor(hi[1])) + 1)
    if x1 <= x0 or y1 <= y0:
        return None
    return x0, y0, x1, y1


def rasterise_triangles(
    dst_points: np.ndarray, triangles: np.ndarray, out_shape: tuple[int, int]
) -> np.ndarray:
    """Triangle index of every output pixel, by the coverage rules in the module docstring.

    Parameters
    ----------
    dst_points : (n_points, 2) float64
    triangles : (n_triangles, 3) int
    out_shape : (H, W)

    Returns
    -------
    (H, W) int32
        The index of the (lowest-numbered) triangle covering each pixel centre, -1 where none.
    """
    pts, tri = _check_mesh(dst_points, triangles, "dst_points")
    h, w = int(out_shape[0]), int(out_shape[1])
    labels = np.full((h, w), -1, dtype=np.int32)
    if len(tri) == 0:
        return labels
    one = 1 << SUBPIXEL_BITS
    # snapped vertex positions in units of 1/256 px; all products below are exact in int64
    q = np.rint(pts * one).astype(np.int64)
    # highest index first, so lower indices overwrite: the lowest-numbered triangle wins
    for t in range(len(tri) - 1, -1, -1):
        v = q[tri[t]]
        area2 = (v[1, 0] - v[0, 0]) * (v[2, 1] - v[0, 1]) - (v[2, 0] - v[0, 0]) * (
            v[1, 1] - v[0, 1]
        )
        if area2 == 0:
            continue
        if area2 < 0:  # make the interior lie on the positive side of every edge
            v = v[[0, 2, 1]]
        x0 = max(0, -(-int(v[:, 0].min()) // one))  # ceil division
        x1 = min(w - 1, int(v[:, 0].max()) // one)
        y0 = max(0, -(-int(v[:, 1].min()) // one))
        y1 = min(h - 1, int(v[:, 1].max()) // one)
        if x1 < x0 or y1 < y0:
            continue
        px = np.arange(x0, x1 + 1, dtype=np.int64)[None, :] * one
        py = np.arange(y0, y1 + 1, dtype=np.int64)[:, None] * one
        inside = np.ones((y1 - y0 + 1, x1 - x0 + 1), dtype=bool)
        for i in range(3):
            a, b = v[i], v[(i + 1) % 3]
            dx, dy = int(b[0] - a[0]), int(b[1] - a[1])
            e = dx * (py - a[1]) - dy * (px - a[0])
            top_left = dy < 0 or (dy == 0 and dx > 0)
            inside &= (e >= 0) if top_left else (e > 0)
        labels[y0 : y1 + 1, x0 : x1 + 1][inside] = t
    return labels


def triangle_affines(
    from_points: np.ndarray, to_points: np.ndarray, triangles: np.ndarray
) -> np.ndarray:
    """Per-triangle affine maps taking each triangle of ``from_points`` onto ``to_points``.

    Returns
    -------
    (n_triangles, 2, 3) float64
        ``M[t] @ [x, y, 1]`` is the image of ``(x, y)``. Zero-area triangles get zeros.
    """
    src = np.asarray(from_points, dtype=np.float64)[triangles]  # (n, 3, 2)
    dst = np.asarray(to_points, dtype=np.float64)[triangles]
    d = np.concatenate([src.transpose(0, 2, 1), np.ones((len(src), 1, 3))], axis=1)  # (n, 3, 3)
    out = np.zeros((len(src), 2, 3))
    ok = np.abs(np.linalg.det(d)) > 1e-12
    if ok.any():
        out[ok] = dst[ok].transpose(0, 2, 1) @ np.linalg.inv(d[ok])
    return out


def sample_bilinear(image: np.ndarray, x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """Bilinear samples of ``image`` at ``(x, y)`` (texel centres at integers, edge texels
    repeated outside), in float64 arithmetic.

    Parameters
    ----------
    image : (Hb, Wb, C) float32
    x, y : (n,) float64

    Returns
    -------
    (n, C) float32
    """
    hb, wb = image.shape[:2]
    x = np.clip(x, 0.0, wb - 1.0)
    y = np.clip(y, 0.0, hb - 1.0)
    x0 = np.minimum(np.floor(x).astype(np.intp), max(wb - 2, 0))
    y0 = np.minimum(np.floor(y).astype(np.intp), max(hb - 2, 0))
    x1 = np.minimum(x0 + 1, wb - 1)
    y1 = np.minimum(y0 + 1, hb - 1)
    fx = (x - x0)[:, None]
    fy = (y - y0)[:, None]
    top = image[y0, x0] * (1.0 - fx) + image[y0, x1] * fx
    bot = image[y1, x0] * (1.0 - fx) + image[y1, x1] * fx
    return (top * (1.0 - fy) + bot * fy).astype(np.float32)


# ---------------------------------------------------------------------------- rendering
def render_face(
    texture: np.ndarray,
    tex_points: np.ndarray,
    triangles: np.ndarray,
    dst_points: np.ndarray,
    out_shape: tuple[int, ...],
    tex_mask: np.ndarray | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """Warp a base-frame texture onto a mesh in the output frame (piecewise affine).

    Parameters
    ----------
    texture : (Hb, Wb, 3) float32 in [0, 1] or uint8 RGB
        The face appearance in the base frame. Pass the output of :func:`prepare_texture`
        (and no ``tex_mask``) to skip preparing it again.
    tex_points : (n_points, 2) float64
        Mesh vertices in the base frame (x, y; pixel centres at integers).
    triangles : (n_triangles, 3) int32
    dst_points : (n_points, 2) float64
        Where the vertices go in the output frame.
    out_shape : (H, W) or (H, W, 3)
    tex_mask : (Hb, Wb) bool or uint8, optional
        Texels inside the base mesh; see :func:`prepare_texture`.

    Returns
    -------
    rgb : (H, W, 3) float32 in [0, 1]
        The rendered face, zero outside the mesh.
    coverage : (H, W) float32
        1 where a pixel centre is inside the mesh, else 0.
    """
    h, w = int(out_shape[0]), int(out_shape[1])
    tex = prepare_texture(texture, tex_mask)
    src, tri = _check_mesh(tex_points, triangles, "tex_points")
    dst, _ = _check_mesh(dst_points, tri, "dst_points")
    if src.shape != dst.shape:
        raise ValueError(f"tex_points {src.shape} and dst_points {dst.shape} differ in shape")
    rgb = np.zeros((h, w, 3), np.float32)
    coverage = np.zeros((h, w), np.float32)
    labels = rasterise_triangles(dst, tri, (h, w))
    ys, xs = np.nonzero(labels >= 0)
    if len(xs) == 0:
        return rgb, coverage
    m = triangle_affines(dst, src, tri)[labels[ys, xs]]  # (n, 2, 3)
    fx = xs.astype(np.float64)
    fy = ys.astype(np.float64)
    u = m[:, 0, 0] * fx + m[:, 0, 1] * fy + m[:, 0, 2]
    v = m[:, 1, 0] * fx + m[:, 1, 1] * fy + m[:, 1, 2]
    rgb[ys, xs] = sample_bilinear(tex, u, v)
    coverage[ys, xs] = 1.0
    return rgb, coverage


def distance_to_segments(px: np.ndarray, py: np.ndarray, seg: np.ndarray) -> np.ndarray:
    """Distance from each point to the nearest of a set of line segments.

    Parameters
    ----------
    px, py : (n,) float64, point coordinates
    seg : (k, 4) float64, segments ``(ax, ay, bx, by)``

    Returns
    -------
    (n,) float64
    """
    out = np.full(len(px), np.inf)
    ax, ay, bx, by = (seg[:, i][None, :] for i in range(4))
    dx, dy = bx - ax, by - ay
    ll = dx * dx + dy * dy
    ll = np.where(ll > 0, ll, 1.0)
    step = max(1, 2_000_000 // max(1, len(seg)))  # bound the temporary arrays
    for s in range(0, len(px), step):
        x = px[s : s + step, None]
        y = py[s : s + step, None]
        t = np.clip(((x - ax) * dx + (y - ay) * dy) / ll, 0.0, 1.0)
        ex = x - (ax + t * dx)
        ey = y - (ay + t * dy)
        out[s : s + step] = np.sqrt((ex * ex + ey * ey).min(1))
    return out


def face_distance(
    dst_points: np.ndarray,
    triangles: np.ndarray,
    out_shape: tuple[int, ...],
    max_distance: float,
) -> np.ndarray:
    """Distance from each pixel centre to the outer boundary of the mesh, up to a limit.

    The boundary is every edge used by exactly one triangle (:func:`boundary_edges`),
    including edges outside the image, so a face cut off by the frame edge is feathered
    only where its own boundary is.

    Parameters
    ----------
    dst_points : (n_points, 2) float64
    triangles : (n_triangles, 3) int
    out_shape : (H, W) or (H, W, 3)
    max_distance : float
        Distances are exact up to this value; pixels farther away hold ``max_distance``.

    Returns
    -------
    (H, W) float32
        Defined inside and outside the mesh alike; combine it with the coverage.
    """
    pts, tri = _check_mesh(dst_points, triangles, "dst_points")
    h, w = int(out_shape[0]), int(out_shape[1])
    r = float(max_distance)
    out = np.full((h, w), r, dtype=np.float32)
    edges = boundary_edges(tri)
    if len(edges) == 0 or r <= 0:
        return out
    seg = np.concatenate([pts[edges[:, 0]], pts[edges[:, 1]]], axis=1)  # (k, 4)
    # each segment updates the pixels of its bounding box grown by the limit: every pixel
    # within the limit of a segment is in that segment's box
    for ax, ay, bx, by in seg:
        box = _clip_box(np.array([[ax, ay], [bx, by]]), (h, w), margin=r)
        if box is None:
            continue
        x0, y0, x1, y1 = box
        px = np.arange(x0, x1, dtype=np.float64)[None, :] - ax
        py = np.arange(y0, y1, dtype=np.float64)[:, None] - ay
        dx, dy = bx - ax, by - ay
        ll = dx * dx + dy * dy
        t = np.clip((px * dx + py * dy) / ll, 0.0, 1.0) if ll > 0 else np.zeros((1, 1))
        ex = px - t * dx
        ey = py - t * dy
        d = np.sqrt(ex * ex + ey * ey).astype(np.float32)
        np.minimum(out[y0:y1, x0:x1], d, out=out[y0:y1, x0:x1])
    return out


def feather_weight(distance: np.ndarray, feather_px: float) -> np.ndarray:
    """Blend weight ``smoothstep(0, feather_px, distance)`` (1 everywhere when feather is 0).

    Parameters
    ----------
    distance : (H, W) float32, distance to the face boundary in px
    """
    if feather_px <= 0:
        return np.ones_like(distance, dtype=np.float32)
    t = np.clip(distance / np.float32(feather_px), 0.0, 1.0).astype(np.float32)
    return t * t * (3.0 - 2.0 * t)


def default_band_px(feather_px: float) -> float:
    """Width of the colour-matching band when none is given: the feather, at least 4 px."""
    return max(float(feather_px), 4.0)


def band_statistics(face: np.ndarray, reference: np.ndarray) -> tuple[np.ndarray, ...]:
    """Per-channel mean and std of two sets of band pixels.

    Parameters
    ----------
    face, reference : (n, 3) float, values in [0, 1]

    Returns
    -------
    mean_face, std_face, mean_ref, std_ref : (3,) float64
    """
    f = np.asarray(face, dtype=np.float64)
    r = np.asarray(reference, dtype=np.float64)
    return f.mean(0), f.std(0), r.mean(0), r.std(0)


def colour_transfer(
    mode: str,
    mean_face: np.ndarray,
    std_face: np.ndarray,
    mean_ref: np.ndarray,
    std_ref: np.ndarray,
) -> tuple[np.ndarray, np.ndarray]:
    """Per-channel ``gain, offset`` so ``face * gain + offset`` has the reference's band mean
    (``"mean"``) or mean and std (``"meanstd"``); the std ratio is clipped to GAIN_LIMITS.

    Returns
    -------
    gain, offset : (3,) float64
    """
    if mode not in COLOUR_MATCH_MODES:
        raise ValueError(f"colour_match must be one of {COLOUR_MATCH_MODES}, got {mode!r}")
    mf = np.asarray(mean_face, np.float64)
    mr = np.asarray(mean_ref, np.float64)
    gain = np.ones(3)
    if mode == "none":
        return gain, np.zeros(3)
    if mode == "meanstd":
        sf = np.asarray(std_face, np.float64)
        sr = np.asarray(std_ref, np.float64)
        ratio = np.divide(sr, sf, out=np.ones(3), where=sf > 1e-6)
        gain = np.clip(ratio, *GAIN_LIMITS)
    return gain, mr - gain * mf


def plain_image(height: int, width: int, colour) -> np.ndarray:
    """(height, width, 3) uint8 filled with the RGB ``colour``. One row is filled and
    copied down: numpy's broadcast of a 3-vector over a whole frame costs ~25 ms at 1080p,
    the row copy ~0.6 ms (the same bytes)."""
    row = np.empty((int(width), 3), np.uint8)
    row[:] = np.asarray(colour, dtype=np.uint8).reshape(3)
    out = np.empty((int(height), int(width), 3), np.uint8)
    out[:] = row
    return out


def composite(
    frame: np.ndarray | None,
    face_rgb: np.ndarray,
    coverage: np.ndarray,
    feather_px: float = 4.0,
    background: Sequence[int] | None = None,
    colour_match: ColourMatch = "none",
    distance: np.ndarray | None = None,
    band_px: float | None = None,
) -> np.ndarray:
    """Blend a rendered face into a frame, or onto a plain background colour.

    Parameters
    ----------
    frame : (H, W, 3) uint8 RGB or None
        The original frame: the canvas (unless ``background`` is given) and the reference
        skin for colour matching. May be None with ``background`` and no colour matching.
    face_rgb : (H, W, 3) float32 in [0, 1]
        From :func:`render_face`.
    coverage : (H, W) float32
        From :func:`render_face`; pixels with coverage > 0.5 are the face.
    feather_px : float
        Width of the feather inside the face boundary: the face's weight rises from 0 at
        the boundary to 1 at this distance (smoothstep). 0 pastes the face hard.
    background : (r, g, b) uint8, optional
        Blend onto this plain colour instead of the frame.
    colour_match : "none", "mean" or "meanstd"
        Adjust the face's per-channel mean (and std) so that, in the band of covered pixels
        within ``band_px`` of the boundary, it matches ``frame`` in the same band. The
        adjustment applies to the whole face.
    distance : (H, W) float, optional
        Distance of each pixel centre to the face boundary (:func:`face_distance`). When
        omitted it is estimated from the coverage (distance transform minus half a pixel),
        which is within about a pixel of the exact distance.
    band_px : float, optional
        Width of the colour-matching band; :func:`default_band_px` when omitted.

    Returns
    -------
    (H, W, 3) uint8
        Pixels whose blend weight is zero (outside the face) are exactly the canvas.
    """
    face = np.asarray(face_rgb, dtype=np.float32)
    h, w = face.shape[:2]
    cov = np.asarray(coverage, dtype=np.float32)
    if cov.shape != (h, w):
        raise ValueError(f"coverage shape {cov.shape} does not match face_rgb {face.shape[:2]}")
    if colour_match not in COLOUR_MATCH_MODES:
        raise ValueError(f"colour_match must be one of {COLOUR_MATCH_MODES}, got {colour_match!r}")
    if frame is not None:
        frame = np.asarray(frame)
        if frame.shape != (h, w, 3) or frame.dtype != np.uint8:
            raise ValueError(f"frame must be ({h}, {w}, 3) uint8, got {frame.shape} {frame.dtype}")
    elif background is None:
        raise ValueError("composite needs a frame or a background colour")
    if colour_match != "none" and frame is None:
        raise ValueError("colour matching needs the original frame")
    if background is not None:
        canvas = plain_image(h, w, background)
    else:
        canvas = frame.copy()

    inside = cov > 0.5
    if not inside.any():
        return canvas
    if distance is None:
        dt = cv2.distanceTransform(inside.astype(np.uint8), cv2.DIST_L2, cv2.DIST_MASK_PRECISE)
        distance = np.maximum(dt - 0.5, 0.0)
    distance = np.asarray(distance, dtype=np.float32)
    ys, xs = np.nonzero(inside)
    d = distance[ys, xs]
    f = face[ys, xs]
    if colour_match != "none":
        band = d <= (default_band_px(feather_px) if band_px is None else band_px)
        if band.any():
            ref = frame[ys[band], xs[band]].astype(np.float32) * np.float32(1.0 / 255.0)
            gain, offset = colour_transfer(colour_match, *band_statistics(f[band], ref))
            f = np.clip(f * gain.astype(np.float32) + offset.astype(np.float32), 0.0, 1.0)
    a = feather_weight(d, feather_px)[:, None] * cov[ys, xs][:, None]
    keep = a[:, 0] > 0
    c = canvas[ys, xs].astype(np.float32) * np.float32(1.0 / 255.0)
    out = f * a + c * (1.0 - a)
    vals = np.clip(np.floor(out * 255.0 + 0.5), 0, 255).astype(np.uint8)
    canvas[ys[keep], xs[keep]] = vals[keep]
    return canvas


def render_composited(
    texture: np.ndarray,
    tex_points: np.ndarray,
    triangles: np.ndarray,
    dst_points: np.ndarray,
    frame: np.ndarray | None,
    feather_px: float = 4.0,
    colour_match: ColourMatch = "none",
    tex_mask: np.ndarray | None = None,
    background: Sequence[int] | None = None,
    out_shape: tuple[int, ...] | None = None,
    band_px: float | None = None,
) -> np.ndarray:
    """:func:`render_face` then :func:`composite` with the exact :func:`face_distance`:
    the CPU equivalent of ``GLRenderer.render_composited``.

    ``out_shape`` is needed only when ``frame`` is None. Returns (H, W, 3) uint8.
    """
    if frame is not None:
        out_shape = frame.shape
    elif out_shape is None:
        raise ValueError("render_composited needs a frame or an out_shape")
    rgb, cov = render_face(texture, tex_points, triangles, dst_points, out_shape, tex_mask)
    bw = default_band_px(feather_px) if band_px is None else band_px
    # pixels farther than the limit hold it, so it must exceed both the feather and the band
    dist = face_distance(dst_points, triangles, out_shape, max(feather_px, bw) + 1.0)
    return composite(frame, rgb, cov, feather_px, background, colour_match, dist, band_px)
