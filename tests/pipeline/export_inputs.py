"""Inputs for the export tests: a synthetic person's model and a video of them talking.

One writer of the generated talking-face video and one builder of a person's model, so the
export test modules differ only in the numbers they choose (size, length, how far the face
moves), not in how the clip is made.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from studio.core.builder import build_aam
from studio.core.synthetic import SyntheticFace, make_training_set
from studio.io.model_file import save_model
from studio.io.synthvideo import synth_frame
from studio.io.video import VideoWriter


def save_person(
    path: Path,
    face: SyntheticFace,
    *,
    n_images: int,
    seed: int,
    shape_modes: int,
    appearance_modes: int,
    **build: object,
) -> None:
    """Build the AAM of ``face`` from ``n_images`` generated training images and save it."""
    images, shapes, _, _ = make_training_set(n_images, seed=seed, face=face)
    model = build_aam(
        images,
        shapes,
        face.template,
        shape_modes=shape_modes,
        appearance_modes=appearance_modes,
        fit_sizes=(32.0,),
        **build,
    )
    save_model(path, model)


def talking_video(
    path: Path,
    face: SyntheticFace,
    n: int,
    size: tuple[int, int],
    fps: float,
    *,
    amplitude: float,
    step: float,
    scale: float,
    n_modes: int,
    phase: float = 0.0,
    rotation: float = 0.0,
    sway: float = 0.0,
    lift: float = 4.0,
    first_background: int = 0,
    preset: str = "ultrafast",
    pattern: np.ndarray | None = None,
) -> np.ndarray:
    """Write ``n`` frames of ``face`` talking over :func:`synth_frame` backgrounds (lossless
    H.264) and return its true shapes, (n, n_points, 2).

    Frame i: expression ``amplitude * sin(arange(n_modes) + i * step + phase)``, rotation
    ``rotation * sin(i / 3 + phase)`` degrees, centre ``(w/2 + sway * sin(i / 4), h/2 + lift)``;
    ``pattern`` (h, w), when given, is added at 50 grey levels over face and background alike.
    """
    w, h = size
    pts = []
    with VideoWriter(path, fps, w, h, preset=preset, crf=0) as wr:
        for i in range(n):
            s = face.shape(
                amplitude * np.sin(np.arange(n_modes) + i * step + phase),
                scale=scale,
                rotation_deg=rotation * np.sin(i / 3 + phase),
                centre=(w / 2 + sway * np.sin(i / 4), h / 2 + lift),
            )
            img = face.render(s, (h, w), background=synth_frame(i + first_background, w, h))
            if pattern is not None:
                img = np.clip(img + 50.0 * pattern[..., None], 0, 255).astype(np.uint8)
            wr.write(img)
            pts.append(s)
    return np.array(pts)
