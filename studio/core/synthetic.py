"""Synthetic faces with known parameters: for exact tests and the bundled demo.

A canonical frontal face in iBUG-68 point order, a handful of expression modes (mouth open,
smile, brow raise, blink, pucker) as displacement fields, a procedural skin texture (or any
photograph's face region, e.g. scikit-image's public-domain astronaut) and a renderer that
draws the texture on the mesh at any shape. Everything is generated from seeds: no data
files, no third-party footage.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from studio.core.shape import apply_similarity, similarity_from_pose
from studio.core.template import Template, delaunay_template
from studio.core.warp import BaseFrame, sample_points


def face_layout() -> np.ndarray:
    """(68, 2) canonical frontal face in iBUG-68 order, centred, face size about 1.

    Image coordinates (y down). Points 36-41 are the subject's right eye (image left).
    """
    P = np.zeros((68, 2))
    # jaw 0..16: from the right temple (image left) round the chin to the left temple
    t = np.linspace(np.pi * 0.98, np.pi * 0.02, 17)
    P[0:17, 0] = 0.50 * np.cos(t)
    P[0:17, 1] = -0.10 + 0.62 * np.sin(t) * np.where(np.sin(t) > 0, 1.0, 0.3)
    P[0:17, 1] = -0.12 + 0.60 * np.sin(t)
    P[0:17, 0] *= 1.0 - 0.18 * np.clip(np.sin(t), 0, 1) ** 4
    # brows 17..21 (image left), 22..26
    bx = np.linspace(-0.40, -0.08, 5)
    P[17:22, 0] = bx
    P[17:22, 1] = -0.30 - 0.06 * np.sin(np.linspace(0.3, np.pi - 0.3, 5))
    P[22:27, 0] = -bx[::-1]
    P[22:27, 1] = P[17:22, 1][::-1]
    # nose bridge 27..30, base 31..35
    P[27:31, 0] = 0.0
    P[27:31, 1] = np.linspace(-0.20, 0.05, 4)
    P[31:36, 0] = np.linspace(-0.10, 0.10, 5)
    P[31:36, 1] = 0.10 + 0.02 * np.array([-1, 0, 0.5, 0, -1])

    # eyes 36..41 and 42..47 (outer corner, upper x2, inner corner, lower x2)
    def eye(cx: float, flip: bool) -> np.ndarray:
        xs = np.array([-0.11, -0.055, 0.02, 0.08, 0.02, -0.055])
        ys = np.array([0.0, -0.035, -0.035, 0.0, 0.03, 0.03])
        if flip:
            xs = -xs
        return np.stack([cx + xs, -0.18 + ys], 1)

    P[36:42] = eye(-0.22, False)
    # iBUG order for the subject's left eye: inner corner, upper (inner, outer), outer
    # corner, lower (outer, inner)
    P[42:48] = eye(0.22, True)[[3, 2, 1, 0, 5, 4]]
    # mouth outer 48..59 (from the right corner clockwise), inner 60..67
    a = np.linspace(np.pi, -np.pi, 13)[:-1]
    P[48:60, 0] = 0.20 * np.cos(a)
    P[48:60, 1] = 0.30 - 0.07 * np.sin(a) * np.where(np.sin(a) > 0, 1.0, 1.1)
    ai = np.linspace(np.pi, -np.pi, 9)[:-1]
    P[60:68, 0] = 0.13 * np.cos(ai)
    P[60:68, 1] = 0.30 - 0.012 * np.sin(ai)
    return P - P.mean(0)


def expression_modes() -> dict[str, np.ndarray]:
    """Named (68, 2) displacement fields, each roughly 0.1 face sizes at unit weight."""
    L = face_layout()
    z = np.zeros_like(L)
    modes = {}
    # mouth open: lower lip, inner lower lip and chin move down
    d = z.copy()
    lower = [55, 56, 57, 58, 59, 48 + 7, 65, 66, 67, 64]
    d[[56, 57, 58]] = [0, 0.12]
    d[[55, 59]] = [0, 0.09]
    d[[65, 66, 67]] = [0, 0.13]
    d[[64]] = [0, 0.02]
    d[[60]] = [0, 0.02]
    d[5:12, 1] = 0.08 * np.sin(np.linspace(0.3, np.pi - 0.3, 7))
    d[[61, 62, 63]] = [0, -0.01]
    del lower
    modes["mouth_open"] = d
    # smile: corners up and out, cheeks a little
    d = z.copy()
    d[[48, 60]] = [-0.05, -0.05]
    d[[54, 64]] = [0.05, -0.05]
    d[[49, 59, 61, 67]] += [-0.02, -0.02]
    d[[53, 55, 63, 65]] += [0.02, -0.02]
    modes["smile"] = d
    # brow raise
    d = z.copy()
    d[17:27, 1] = -0.07
    d[[37, 38, 43, 44], 1] = -0.01
    modes["brow_raise"] = d
    # blink: upper lids down onto the lower lids
    d = z.copy()
    for up, lo in ((37, 41), (38, 40), (43, 47), (44, 46)):
        d[up, 1] = (L[lo, 1] - L[up, 1]) * 0.8
    modes["blink"] = d
    # pucker: mouth narrows
    d = z.copy()
    d[48:68, 0] = -(L[48:68, 0] - L[48:68, 0].mean()) * 0.35
    modes["pucker"] = d
    return modes


def face_template() -> Template:
    """The iBUG-68 template when shipped, else a Delaunay mesh of the layout."""
    try:
        from studio.core.template import load_template

        return load_template("ibug68")
    except Exception:  # noqa: BLE001 - the shipped template is optional here
        L = face_layout()
        outline = np.r_[np.arange(17), np.arange(26, 16, -1)]
        return delaunay_template(L, name="ibug68-synthetic", outline=outline)


def procedural_texture(size: int = 256, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """A face-like texture (size, size, 3) uint8 and the layout points (68, 2) on it."""
    rng = np.random.default_rng(seed)
    L = face_layout() * (size * 0.8) + size / 2
    yy, xx = np.mgrid[0:size, 0:size].astype(np.float32)
    base = np.array([205, 160, 135], np.float32) * (0.85 + 0.15 * rng.random(3))
    shade = 1.0 - 0.25 * ((xx - size / 2) / size) - 0.1 * ((yy - size / 2) / size) ** 2
    img = base[None, None, :] * shade[..., None]
    noise = cv2.GaussianBlur(rng.normal(0, 1, (size, size)).astype(np.float32), (0, 0), 3)
    img += 18 * noise[..., None]
    img = img.clip(0, 255).astype(np.uint8)

    def poly(
        idx: list[int] | np.ndarray,
        colour: tuple[int, int, int],
        closed: bool = True,
        thick: int = -1,
    ) -> None:
        p = np.round(L[np.asarray(idx)] * 4).astype(np.int32)
        if closed and thick < 0:
            cv2.fillPoly(img, [p], colour, cv2.LINE_AA, shift=2)
        else:
            cv2.polylines(img, [p], closed, colour, thick, cv2.LINE_AA, shift=2)

    poly(list(range(17, 22)), (90, 60, 45), False, max(2, size // 40))
    poly(list(range(22, 27)), (90, 60, 45), False, max(2, size // 40))
    for eye in (range(36, 42), range(42, 48)):
        poly(list(eye), (240, 240, 235))
        c = L[list(eye)].mean(0)
        cv2.circle(
            img, tuple(np.round(c).astype(int)), max(2, size // 45), (60, 40, 30), -1, cv2.LINE_AA
        )
    poly(list(range(48, 60)), (170, 80, 80))
    poly(list(range(60, 68)), (70, 20, 25))
    poly([31, 32, 33, 34, 35], (150, 105, 90), False, max(1, size // 80))
    poly([27, 28, 29, 30], (185, 140, 118), False, max(1, size // 100))
    return img, L


@dataclass
class SyntheticFace:
    """A generative face: known shape modes, a texture, a renderer.

    ``shape(params, pose)`` gives landmarks, ``render(points, out_shape)`` an image.
    """

    texture: np.ndarray  # (h, w, 3) uint8
    texture_points: np.ndarray  # (68, 2) the layout on the texture
    template: Template
    mode_names: tuple[str, ...]
    modes: np.ndarray  # (n_modes, 68, 2) in face-size units

    @classmethod
    def create(
        cls,
        seed: int = 0,
        texture: np.ndarray | None = None,
        texture_points: np.ndarray | None = None,
        size: int = 256,
    ) -> SyntheticFace:
        if texture is None:
            texture, texture_points = procedural_texture(size, seed)
        m = expression_modes()
        return cls(
            texture=texture,
            texture_points=np.asarray(texture_points, float),
            template=face_template(),
            mode_names=tuple(m),
            modes=np.stack(list(m.values())),
        )

    def shape(
        self,
        params: np.ndarray | None = None,
        scale: float = 150.0,
        rotation_deg: float = 0.0,
        centre: tuple[float, float] = (180.0, 144.0),
    ) -> np.ndarray:
        """(68, 2) landmarks for expression ``params`` (n_modes,) at a face size ``scale``."""
        L = face_layout()
        if params is not None:
            L = L + np.tensordot(np.asarray(params, float), self.modes[: len(params)], 1)
        q = similarity_from_pose(scale, rotation_deg, *centre)
        return apply_similarity(q, L)

    def render(
        self,
        points: np.ndarray,
        out_shape: tuple[int, int],
        background: np.ndarray | int = 40,
        gain: float = 1.0,
        bias: float = 0.0,
    ) -> np.ndarray:
        """Draw the texture on the mesh at ``points``: (h, w, 3) uint8 RGB.

        A backward piecewise-affine warp: rasterise the destination mesh (one BaseFrame of
        the output image), map each covered pixel to the texture, sample bilinearly.
        """
        h, w = out_shape
        if isinstance(background, np.ndarray):
            out = background.copy()
        else:
            out = np.full((h, w, 3), background, np.uint8)
        dst = BaseFrame.build(points, self.template.triangles, (h, w))
        xy = dst.sample_coords(self.texture_points)
        vals = sample_points(self.texture.astype(np.float32), xy, cv2.BORDER_REFLECT)
        vals = np.clip(vals * gain + bias, 0, 255)
        out[dst.pixels[:, 0], dst.pixels[:, 1]] = (vals + 0.5).astype(np.uint8)
        return out


def make_training_set(
    n: int = 20,
    seed: int = 0,
    image_shape: tuple[int, int] = (288, 360),
    face: SyntheticFace | None = None,
    expression_sd: float = 0.6,
    pose_jitter: float = 0.05,
) -> tuple[list[np.ndarray], list[np.ndarray], np.ndarray, SyntheticFace]:
    """``n`` rendered frames with random expressions and small pose changes.

    Returns images, landmarks, the true expression params (n, n_modes) and the face.
    """
    rng = np.random.default_rng(seed)
    face = face or SyntheticFace.create(seed)
    h, w = image_shape
    images, shapes, params = [], [], []
    for _ in range(n):
        p = rng.normal(0, expression_sd, len(face.mode_names))
        p[0] = abs(p[0])  # mouths open, not inverted
        scale = 0.5 * min(h, w) * (1 + pose_jitter * rng.normal())
        rot = 5 * pose_jitter / 0.05 * rng.normal() * 0.5
        c = (
            w / 2 + pose_jitter * w * rng.normal() * 0.3,
            h / 2 + pose_jitter * h * rng.normal() * 0.3,
        )
        pts = face.shape(p, scale, rot, c)
        images.append(face.render(pts, (h, w)))
        shapes.append(pts)
        params.append(p)
    return images, shapes, np.asarray(params), face
