"""Stand-ins for a camera and a tracker in the live-mode tests (no real footage).

The "talking face" is the synthetic face (:mod:`studio.core.synthetic`) animated with
speech-like expression weights, drawn over :func:`studio.io.synthvideo.synth_frame` (a busy,
moving background with the frame number coded along the top edge), so every camera frame
differs strongly from the participant image (the face on a plain background) and its index
can be read back from its pixels.
"""

from __future__ import annotations

import time
from types import SimpleNamespace

import numpy as np

from studio.errors import VideoError
from studio.io.camera import CapturedFrame
from studio.io.synthvideo import read_frame_code, synth_frame

W, H = 360, 288
FPS = 25.0


def talking_points(face, n: int) -> np.ndarray:
    """(n, 68, 2) landmarks of a face talking and moving a little."""
    t = np.arange(n) / FPS
    k = len(face.mode_names)
    out = []
    for ti in t:
        p = np.zeros(k)
        p[0] = 0.5 * max(0.0, np.sin(2 * np.pi * 3.0 * ti))  # mouth open
        p[1] = 0.4 * np.sin(2 * np.pi * 0.5 * ti)  # smile
        p[2] = 0.3 * max(0.0, np.sin(2 * np.pi * 0.7 * ti + 1.0))  # brows
        centre = (
            W / 2 + 4 * np.sin(2 * np.pi * 0.3 * ti),
            H / 2 + 2 * np.sin(2 * np.pi * 0.2 * ti),
        )
        out.append(face.shape(p, 0.5 * H, 2.0 * np.sin(2 * np.pi * 0.25 * ti), centre))
    return np.stack(out)


def talking_clip(face, n: int, no_face: set[int] = frozenset()) -> tuple[list, np.ndarray]:
    """``n`` RGB frames (the face over a busy background; frames in ``no_face`` show the
    background only) and the true landmarks (n, 68, 2)."""
    pts = talking_points(face, n)
    frames = []
    for i in range(n):
        bg = synth_frame(i, W, H)
        frames.append(bg.copy() if i in no_face else face.render(pts[i], (H, W), background=bg))
    return frames, pts


class ListSource:
    """A deterministic frame source: hands out ``frames`` in order.

    ``skip`` are indices dropped as a camera drops them for a slow consumer (counted in
    ``dropped``); after ``fail_after`` frames every read raises VideoError, as a camera
    that was unplugged.
    """

    is_file = True

    def __init__(self, frames, fps=FPS, skip=(), fail_after=None):
        self.frames = list(frames)
        self.fps = fps
        self.skip = set(skip)
        self.fail_after = fail_after
        self.i = 0
        self.captured = 0
        self.dropped = 0
        self.consumed = 0
        self.ended = False
        self.stopped = False
        self.handed: list[CapturedFrame] = []

    def latest(self, timeout=None):
        if self.fail_after is not None and self.consumed >= self.fail_after:
            raise VideoError("camera 9: stopped delivering frames (test)")
        while self.i < len(self.frames) and self.i in self.skip:
            self.i += 1
            self.captured += 1
            self.dropped += 1
        if self.i >= len(self.frames):
            self.ended = True
            return None
        f = CapturedFrame(self.i, time.perf_counter(), self.frames[self.i])
        self.i += 1
        self.captured += 1
        self.consumed += 1
        self.handed.append(f)
        return f

    def stop(self, timeout=5.0):
        self.stopped = True
        return True


class OracleTracker:
    """Reads the frame number from the pixels and returns the true landmarks; a frame in
    ``lost`` (or showing no face) is reported lost. ``bad`` frames get NaN landmarks (a fit
    that blew up) to exercise the renderer-failure path."""

    def __init__(self, model, points, lost=(), bad=()):
        self.model = model
        self.points = points
        self.lost = set(lost)
        self.bad = set(bad)
        self.seen: list[int] = []

    def step(self, image):
        i = read_frame_code(image)
        self.seen.append(i)
        if i in self.lost:
            return SimpleNamespace(points=None, shape_params=None, pose=None, lost=True)
        pts = self.points[i]
        if i in self.bad:
            pts = np.full_like(pts, np.nan)
            return SimpleNamespace(
                points=pts,
                shape_params=np.zeros(self.model.n_shape_modes),
                pose=np.array([np.nan, 0, 0, 0]),
                lost=False,
            )
        p, q = self.model.shape.project(pts)
        return SimpleNamespace(points=pts, shape_params=p, pose=q, lost=False)


def resembles(a: np.ndarray, b: np.ndarray) -> bool:
    """True when ``a`` closely matches ``b``: mean absolute difference under 12 grey
    levels, or more than a quarter of the pixels within 2 levels in every channel."""
    d = np.abs(a.astype(np.int16) - b.astype(np.int16))
    return bool(d.mean() < 12.0 or (d.max(axis=2) <= 2).mean() > 0.25)
