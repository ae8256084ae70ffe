"""The two face renderers the export draws with (moderngl or the CPU oracle), behind one
call ``render(texture, dst, frame, settings) -> frame``."""

from __future__ import annotations

import numpy as np

from studio.core.model import AAM

from .settings import RENDERERS, ExportSettings


class _CPURender:
    name = "cpu"

    def __init__(self, model: AAM, size: tuple[int, int]):
        self.base = model.base
        self.triangles = model.template.triangles
        self.size = size

    def __call__(self, texture, dst, frame, s: ExportSettings) -> np.ndarray:
        from studio.core.render_cpu import render_composited

        plain = s.background == "plain"
        return render_composited(
            texture,
            self.base.base_points,
            self.triangles,
            dst,
            frame,
            feather_px=s.feather_px,
            colour_match=s.colour_match,
            tex_mask=None,  # the texture comes border-filled (_Texturer)
            background=s.background_colour if plain else None,
        )

    def close(self) -> None:
        pass

    def info(self) -> str:
        return "studio.core.render_cpu"


class _GLRender:
    name = "gl"

    def __init__(self, model: AAM, size: tuple[int, int]):
        from studio.render.gl import GLRenderer

        w, h = size
        self.r = GLRenderer(w, h)
        self.r.set_mesh(model.base.base_points, model.template.triangles)

    def __call__(self, texture, dst, frame, s: ExportSettings) -> np.ndarray:
        self.r.set_texture(texture)  # border-filled already (_Texturer)
        plain = s.background == "plain"
        return self.r.render_composited(
            dst,
            frame,
            feather_px=s.feather_px,
            colour_match=s.colour_match,
            background=s.background_colour if plain else None,
        )

    def close(self) -> None:
        self.r.release()

    def info(self) -> str:
        return self.r.gl_renderer


def _make_renderer(name: str, model: AAM, size: tuple[int, int], notes: list[str]):
    if name not in RENDERERS:
        raise ValueError(f"renderer must be 'gl' or 'cpu', got {name!r}")
    if name == "gl":
        from studio.render.gl import GLUnavailable

        try:
            return _GLRender(model, size)
        except GLUnavailable as e:
            notes.append(f"OpenGL unavailable ({e}); rendered on the CPU")
    return _CPURender(model, size)
