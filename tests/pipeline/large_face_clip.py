"""A recording of the synthetic person whose face is larger than the model's base frame.

The projection of the appearance shrinks such a face to the model's size first (every HD
video is that case); where two projections shrink differently they disagree by up to about
0.1 sd. Shared by the live-export and preview-export agreement tests.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from studio.io.synthvideo import synth_frame
from studio.io.video import VideoWriter

W, H, N, FPS = 400, 360, 5, 25.0
SCALE = 260.0  # face size in the frame: twice the synthetic model's 128


def record_large_face(path: Path, face, n: int = N) -> np.ndarray:
    """Write ``n`` lossless frames of ``face`` talking over :func:`synth_frame` (the frame
    number coded along the top edge) and return the true points (n, n_points, 2)."""
    pts = []
    with VideoWriter(path, FPS, W, H, preset="ultrafast", crf=0) as wr:
        for i in range(n):
            s = face.shape(
                0.3 * np.sin(np.arange(5) + 0.5 * i),
                scale=SCALE,
                rotation_deg=3.0 * np.sin(i / 3),
                centre=(W / 2 + 4 * np.sin(i / 4), H / 2 + 6),
            )
            wr.write(face.render(s, (H, W), background=synth_frame(i, W, H)))
            pts.append(s)
    return np.array(pts)
