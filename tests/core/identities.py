"""Two synthetic people who really differ, for every copy/map test.

Person A is :func:`studio.core.synthetic.make_training_set`'s face. Person B has another
mean shape (a longer, narrower face, eyes further apart, a wider and lower mouth), another
texture, and is filmed rotated by ``ROTATION_DEG`` (15 degrees) and at ``SCALE`` (0.85)
times A's size, so B's model frame differs from A's by about that rotation. The issue-12
fixtures differed by 1.6 degrees and 1% in scale, and an unaligned map passed them.

Everything is generated from seeds; the known construction (layout, rotation, scale) is
what the tests compare against, independently of the code's own Procrustes.
"""

from __future__ import annotations

import numpy as np

from studio.core.shape import apply_similarity, similarity_from_pose
from studio.core.synthetic import SyntheticFace, face_layout

ROTATION_DEG = 15.0
SCALE = 0.85


def other_layout() -> np.ndarray:
    """(68, 2) B's neutral face in face-size units (centred): not a similarity of A's."""
    L = face_layout().copy()
    L[:, 0] *= 0.9  # narrower
    L[:, 1] *= 1.1  # longer
    L[36:48, 0] *= 1.15  # eyes further apart
    L[17:27, 1] -= 0.03  # brows higher
    mouth = slice(48, 68)
    L[mouth, 0] *= 1.15  # wider mouth ...
    L[mouth, 1] += 0.04  # ... set lower
    return L - L.mean(0)


def similarity_angle_scale(src: np.ndarray, dst: np.ndarray) -> tuple[float, float]:
    """Rotation (degrees) and scale of the least-squares similarity taking ``src`` onto
    ``dst`` (both (n, 2)): the closed form in complex numbers, ``a = sum(conj(z) w) /
    sum(|z|^2)`` for centred ``z``, ``w``. A second implementation, independent of
    :func:`studio.core.shape.fit_similarity`."""
    z = (src[:, 0] - src[:, 0].mean()) + 1j * (src[:, 1] - src[:, 1].mean())
    w = (dst[:, 0] - dst[:, 0].mean()) + 1j * (dst[:, 1] - dst[:, 1].mean())
    a = np.sum(np.conj(z) * w) / np.sum(np.abs(z) ** 2)
    return float(np.degrees(np.angle(a))), float(np.abs(a))


def similarity_linear(src: np.ndarray, dst: np.ndarray) -> np.ndarray:
    """(2, 2) linear part of that similarity (rotation times scale), from the same
    closed form."""
    deg, s = similarity_angle_scale(src, dst)
    c, n = s * np.cos(np.radians(deg)), s * np.sin(np.radians(deg))
    return np.array([[c, -n], [n, c]])


def make_other_person_set(
    n: int = 20,
    seed: int = 2,
    image_shape: tuple[int, int] = (288, 360),
    expression_sd: float = 0.6,
    texture_seed: int = 7,
) -> tuple[list[np.ndarray], list[np.ndarray], np.ndarray, SyntheticFace]:
    """``n`` frames of person B: images, landmarks, true expression params, the face.

    The expression modes are A's displacement fields (so the two people can make the same
    expressions); B's rotation jitters by 1 degree about ``ROTATION_DEG``.
    """
    rng = np.random.default_rng(seed)
    face = SyntheticFace.create(texture_seed)
    L = other_layout()
    h, w = image_shape
    images, shapes, params = [], [], []
    for _ in range(n):
        p = rng.normal(0, expression_sd, len(face.mode_names))
        p[0] = abs(p[0])
        scale = 0.5 * min(h, w) * SCALE * (1 + 0.03 * rng.normal())
        rot = ROTATION_DEG + 1.0 * rng.normal()
        c = (w / 2 + 5 * rng.normal(), h / 2 + 5 * rng.normal())
        pts = apply_similarity(
            similarity_from_pose(scale, rot, *c), L + np.tensordot(p, face.modes, 1)
        )
        images.append(face.render(pts, (h, w)))
        shapes.append(pts)
        params.append(p)
    return images, shapes, np.asarray(params), face
