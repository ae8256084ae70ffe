"""Drawing the participant image."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from studio.core.manipulate import (
    ManipulationState,
)
from studio.core.model import AAM


def project_appearance_cropped(model: AAM, rgb: np.ndarray, points: np.ndarray) -> np.ndarray:
    """:meth:`AAM.project_appearance` on the part of the frame round the face only.

    The model samples only inside the face, so a crop with a margin (a quarter of the face
    size, at least 8 px) gives the same parameters up to the resampling of the crop (when
    the face is larger than the model's base frame the image is shrunk first, and the
    shrink factor of a crop rounds slightly differently); on a 1280 x 720 camera frame it
    saves most of the work. rgb : (H, W, 3) uint8; points : (n_points, 2) -> (n_modes,)
    """
    pts = np.asarray(points, dtype=np.float64)
    h, w = rgb.shape[:2]
    lo, hi = pts.min(0), pts.max(0)
    margin = max(8.0, 0.25 * float((hi - lo).mean()))
    x0, y0 = (max(0, int(np.floor(v - margin))) for v in lo)
    x1 = min(w, int(np.ceil(hi[0] + margin)) + 1)
    y1 = min(h, int(np.ceil(hi[1] + margin)) + 1)
    if x1 - x0 < 2 or y1 - y0 < 2:
        return model.project_appearance(rgb, pts)
    crop = np.ascontiguousarray(rgb[y0:y1, x0:x1])
    return model.project_appearance(crop, pts - np.array([x0, y0], dtype=np.float64))


class _Renderer:
    """Draws one output model's face onto a plain canvas: GL or CPU, same call."""

    def __init__(self, kind: str, model: AAM, size: tuple[int, int], ctx: Any = None):
        self.kind = kind
        self.model = model
        self.width, self.height = size
        self.base_points = model.base.base_points
        self.triangles = model.template.triangles
        self.mask = model.base.mask
        self._gl = None
        if kind == "gl":
            from studio.render.gl import GLRenderer

            self._gl = GLRenderer(self.width, self.height, ctx=ctx)
            self._gl.set_mesh(self.base_points, self.triangles)

    def draw(
        self, dst_points: np.ndarray, texture: np.ndarray, feather_px: float, background
    ) -> np.ndarray:
        """(H, W, 3) uint8, a new array: the face over the background colour."""
        if self._gl is not None:
            self._gl.set_texture(texture, self.mask)
            return self._gl.render_composited(
                dst_points, None, feather_px=feather_px, background=background
            )
        from studio.core.render_cpu import render_composited

        return render_composited(
            texture,
            self.base_points,
            self.triangles,
            dst_points,
            None,
            feather_px=feather_px,
            tex_mask=self.mask,
            background=background,
            out_shape=(self.height, self.width),
        )

    def release(self) -> None:
        if self._gl is not None:
            self._gl.release()
            self._gl = None


@dataclass
class _Identity:
    """One way of rendering the face: the own face, or a target by copy or map."""

    key: tuple[str | None, str | None]
    state: ManipulationState
    renderer: _Renderer | None = None
