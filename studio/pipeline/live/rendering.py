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


class BoxedCompositor:
    """Model mode drawn in a box round the face only, pasted onto the plain background.

    The model-only face on a plain background is background outside the face, so it is
    drawn by a :class:`~studio.render.compositor.Compositor` the size of a box round the
    face (its bounding box plus the feather and a margin, with ``headroom`` to spare for
    the face growing and moving) instead of the whole frame, and pasted into a copy of
    the background frame: the same pixels (the mesh is only translated by whole pixels),
    a fraction of the work and of the read-back at 720p. When the face outgrows the box
    the box is made anew, larger (one slow frame, noted).

    Same ``compose`` call as the compositor's, with ``canvas=None`` (model mode only).
    """

    def __init__(
        self,
        model: AAM,
        size: tuple[int, int],
        renderer: str,
        options: Any,
        ctx: Any = None,
        headroom: float = 1.6,
    ):
        if options.mode != "model" or options.background is None:
            raise ValueError("the boxed compositor draws the model-only face on a colour")
        self.model = model
        self.size = (int(size[0]), int(size[1]))
        self.renderer = renderer
        self.options = options
        self.ctx = ctx
        self.headroom = float(headroom)
        self.margin = int(np.ceil(2 * options.feather_px)) + 4
        w, h = self.size
        self.background = np.empty((h, w, 3), np.uint8)
        self.background[:] = np.asarray(options.background, np.uint8)
        self.notes: list[str] = []
        self._inner: Any = None
        self.box: tuple[int, int] = (0, 0)
        self.name = renderer
        self.remade = 0

    def _fit_box(self, lo: np.ndarray, hi: np.ndarray) -> None:
        from studio.render.compositor import Compositor

        need = hi - lo + 2 * self.margin
        if self._inner is not None and need[0] <= self.box[0] and need[1] <= self.box[1]:
            return
        w, h = self.size
        bw = min(w, int(np.ceil(need[0] * self.headroom / 16.0)) * 16)
        bh = min(h, int(np.ceil(need[1] * self.headroom / 16.0)) * 16)
        if self._inner is not None:
            self._inner.close()
            self.remade += 1
            self.notes.append(
                f"the face outgrew its render box; made anew at {bw}x{bh} (one slow frame)"
            )
        self._inner = Compositor(self.model, (bw, bh), self.renderer, self.options, ctx=self.ctx)
        self.notes += [n for n in self._inner.notes if n not in self.notes]
        self.name = self._inner.name
        self.box = (bw, bh)

    def compose(
        self,
        canvas: np.ndarray | None,
        canvas_points: np.ndarray | None,
        out_points: np.ndarray,
        out_appearance: np.ndarray,
        canvas_appearance: np.ndarray | None = None,
        canvas_values: np.ndarray | None = None,
    ) -> np.ndarray:
        if canvas is not None:
            raise ValueError("the boxed compositor draws onto the plain background only")
        dst = np.asarray(out_points, dtype=np.float64)
        if not np.all(np.isfinite(dst)):
            raise ValueError("out_points contains NaN or inf")
        lo, hi = dst.min(0), dst.max(0)
        self._fit_box(lo, hi)
        w, h = self.size
        bw, bh = self.box
        # the box centred on the face, inside the frame, at whole pixels
        x0 = int(np.clip(np.floor((lo[0] + hi[0] - bw) / 2), 0, w - bw))
        y0 = int(np.clip(np.floor((lo[1] + hi[1] - bh) / 2), 0, h - bh))
        face = self._inner.compose(None, None, dst - np.array([x0, y0], np.float64), out_appearance)
        out = self.background.copy()
        out[y0 : y0 + bh, x0 : x0 + bw] = face
        return out

    def info(self) -> str:
        return "" if self._inner is None else self._inner.info()

    def close(self) -> None:
        if self._inner is not None:
            self._inner.close()
            self._inner = None
