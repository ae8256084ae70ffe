"""Scenes the render tests share."""

from __future__ import annotations

import numpy as np

from studio.core.texture import Projector


def synthetic_face_scene(synthetic_set, synthetic_model, size: tuple[int, int]):
    """(model, canvas, shape, p, q, lambda): synthetic image 3 on a black (w, h) canvas,
    its labelled shape as the model fits it (``shape_instance(p, q)``) and the canvas's
    appearance parameters there."""
    w_c, h_c = size
    images, shapes, _, _ = synthetic_set
    model = synthetic_model
    canvas = np.zeros((h_c, w_c, 3), np.uint8)
    img = images[3]
    h, w = min(h_c, img.shape[0]), min(w_c, img.shape[1])
    canvas[:h, :w] = img[:h, :w]
    pts = shapes[3]
    lam = Projector(model)(canvas, pts)
    p, q = model.shape.project(pts)
    return model, canvas, model.shape_instance(p, q), p, q, lam
