"""Small generated clips of a talking face for the batch tests (pipeline and CLI).

The studio's demo face (scikit-image's public-domain astronaut animated by the synthetic
expression model, :func:`studio.pipeline.demo.make_demo_clip`) rendered once, shrunk to
SIZE pixels and cut into clips of N_FRAMES frames; the exact landmarks of every frame are
known (scaled with the frames)."""

from __future__ import annotations

import functools
from pathlib import Path

import cv2
import numpy as np

SIZE = 192
N_FRAMES = 16
FPS = 25


@functools.lru_cache(maxsize=1)
def _rendered(n: int) -> tuple[tuple[np.ndarray, ...], np.ndarray]:
    from studio.pipeline.demo import DEMO_SIZE, make_demo_clip

    clip = make_demo_clip(n_frames=n)
    f = SIZE / DEMO_SIZE
    frames = tuple(cv2.resize(x, (SIZE, SIZE), interpolation=cv2.INTER_AREA) for x in clip.frames)
    points = (clip.points + 0.5) * f - 0.5
    return frames, points


def write_clips(folder: Path, names: tuple[str, ...] = ("a", "b", "c")) -> dict[str, Path]:
    """Clips ``<name>.mp4`` of N_FRAMES frames, clip k starting at frame k * N_FRAMES // 2
    of one rendering (neighbouring clips overlap by half). Returns name -> path."""
    from studio.io.video import VideoWriter

    frames, _ = _rendered(N_FRAMES * (len(names) + 1) // 2 + N_FRAMES)
    folder.mkdir(parents=True, exist_ok=True)
    out = {}
    for k, name in enumerate(names):
        start = k * N_FRAMES // 2
        path = folder / f"{name}.mp4"
        with VideoWriter(path, fps=FPS, width=SIZE, height=SIZE) as w:
            for x in frames[start : start + N_FRAMES]:
                w.write(x)
        out[name] = path
    return out


def true_points(clip_index: int, frame: int, n_clips: int = 3) -> np.ndarray:
    """The exact (68, 2) landmarks of ``frame`` of clip ``clip_index`` of :func:`write_clips`."""
    _, points = _rendered(N_FRAMES * (n_clips + 1) // 2 + N_FRAMES)
    return points[clip_index * N_FRAMES // 2 + frame]


def damaged_copy(src: Path, dst: Path) -> Path:
    """``src`` cut to its first third: the container's index is lost, so the file cannot be
    opened as a video (the reader names it)."""
    data = src.read_bytes()
    dst.write_bytes(data[: len(data) // 3])
    return dst
