"""Drawing the participant image: through the one compositor (:mod:`studio.render.compositor`).

Each way the face can be shown (:class:`Identity`: the own face, or a target by copy or map)
has one :class:`~studio.render.compositor.Compositor` per render mode it uses, all at the
source's frame size and on the session's one GL context. ``"model"`` (the default) draws
the output model's face on the plain background (``canvas=None``: no camera pixel is an
input); ``"video"`` (own face only) warps the camera frame's face to the manipulated shape
and adds the model's change of appearance.
"""

from __future__ import annotations

from dataclasses import dataclass, field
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


def compose_options(mode: str, feather_px: float, background) -> Any:
    """The compositor's options for a live render mode (``"model"`` or ``"video"``)."""
    from studio.render.compositor import ComposeOptions

    if mode == "video":
        return ComposeOptions(mode="video", feather_px=feather_px)
    return ComposeOptions(
        mode="model", feather_px=feather_px, background=tuple(int(c) for c in background)
    )


@dataclass
class Identity:
    """One way of rendering the face: the own face, or a target by copy or map, with its
    compositors by render mode (made at the warm-up, at the source's frame size)."""

    key: tuple[str | None, str | None]
    state: ManipulationState
    compositors: dict[str, Any] = field(default_factory=dict)

    def release(self) -> None:
        for c in self.compositors.values():
            c.close()
        self.compositors = {}
