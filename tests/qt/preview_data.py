"""Small generated clips, synthetic models and tracks for the preview/parameters/export panel
tests (tests/qt/test_tracking_panel.py, test_parameters_panel.py, test_export_panel.py).

Everything is made from known parameters: a clip of the synthetic face moving its mouth and
brows, written as H.264; a model built from the exact landmarks of some of its frames; a
track holding the exact landmarks of every frame (one of them marked lost), with the
parameters projected as the tracker and the export do.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

IMAGE_SHAPE = (144, 176)  # h, w (even, for H.264)
N_FRAMES = 12
FPS = 25
LOST_FRAME = 7


@dataclass
class PreviewData:
    clip_path: Path
    model_path: Path
    target_path: Path
    model: object
    target: object
    points: np.ndarray  # (N_FRAMES, 68, 2) exact landmarks
    frames: list  # the rendered frames before encoding


def _clip_shapes(face, n: int) -> np.ndarray:
    h, w = IMAGE_SHAPE
    t = np.arange(n) / FPS
    k = len(face.mode_names)
    shapes = []
    for i in range(n):
        p = np.zeros(k)
        p[0] = 0.5 + 0.45 * np.sin(2 * np.pi * 2.0 * t[i])  # mouth opening
        p[1 % k] = 0.4 * np.sin(2 * np.pi * 1.3 * t[i])
        p[2 % k] = 0.3 * np.cos(2 * np.pi * 0.9 * t[i])
        shapes.append(face.shape(p, 0.5 * min(h, w), 2.0 * np.sin(t[i] * 3), (w / 2, h / 2)))
    return np.stack(shapes)


def make_preview_data(directory: Path, n_frames: int = N_FRAMES) -> PreviewData:
    from studio.core.builder import build_aam
    from studio.core.synthetic import SyntheticFace, make_training_set
    from studio.io.model_file import save_model
    from studio.io.video import VideoWriter

    directory = Path(directory)
    face = SyntheticFace.create(seed=1)
    pts = _clip_shapes(face, n_frames)
    frames = [face.render(p, IMAGE_SHAPE) for p in pts]
    clip_path = directory / "clip.mp4"
    h, w = IMAGE_SHAPE
    with VideoWriter(clip_path, FPS, w, h, crf=12, preset="ultrafast") as out:
        for f in frames:
            out.write(f)
    # the model: the clip's frames plus a few random expressions of the same face
    imgs, shps, _, _ = make_training_set(10, seed=3, image_shape=IMAGE_SHAPE, face=face)
    model = build_aam(
        frames[:N_FRAMES:2] + imgs, list(pts[:N_FRAMES:2]) + shps, face.template, person="A"
    )
    face_b = SyntheticFace.create(seed=5)
    imgs_b, shps_b, _, _ = make_training_set(12, seed=4, image_shape=IMAGE_SHAPE, face=face_b)
    target = build_aam(imgs_b, shps_b, face_b.template, person="B")
    model_path = save_model(directory / "A.npz", model)
    target_path = save_model(directory / "B.npz", target)
    return PreviewData(clip_path, model_path, target_path, model, target, pts, frames)


def make_track(data: PreviewData, lost: int | None = LOST_FRAME):
    """The document's Track of the clip: exact points; frame ``lost`` marked lost."""
    from studio.document import Track
    from studio.io.video import VideoReader

    model = data.model
    n = len(data.points)
    P, Q, L = [], [], []
    with VideoReader(data.clip_path) as video:
        decoded = [img for _, _, img in video.frames()]
    for pts, frame in zip(data.points, decoded):
        p, q = model.shape.project(pts)
        P.append(p)
        Q.append(q)
        L.append(model.project_appearance(frame, pts))
    success = np.ones(n, bool)
    residual = 0.01 + 0.002 * np.arange(n)
    if lost is not None:
        success[lost] = False
        residual[lost] = np.inf
    return Track(
        points=data.points,
        success=success,
        residual=residual,
        shape_params=np.stack(P),
        appearance_params=np.stack(L),
        pose=np.stack(Q),
        model="A",
    )


def setup_document(doc, data: PreviewData, track=True, lost: int | None = LOST_FRAME) -> None:
    """Add the clip and the two models to ``doc``, choose them, and set the track."""
    n = len(data.points)
    clip = doc.add_clip(data.clip_path, person="A", fps=FPS, n_frames=n, clip_id="clip")
    doc.add_model("A", data.model_path, person="A", loaded=data.model)
    doc.add_model("B", data.target_path, person="B", loaded=data.target)
    doc.set_current_model("A")
    doc.set_current_clip(clip.id)
    if track:
        doc.set_track(clip.id, make_track(data, lost))
    doc.undo_stack.clear()


# ---------------------------------------------------------------------------- fixtures
# tests/qt/conftest.py declares the fixtures over these two (a session-scoped
# ``preview_data`` and a per-test ``panel_ctx``).


def studio_context(data: PreviewData):
    """Generator for a fixture: a StudioContext (no dialogs; reported errors collected in
    ``ctx.errors``) over a document holding the clip, models A and B and the clip's track
    (frame LOST_FRAME lost); running jobs are cancelled and awaited afterwards."""
    from studio.qt.context import StudioContext

    ctx = StudioContext(show_dialogs=False)
    ctx.errors = []
    ctx.error_reported.connect(lambda title, msg, details: ctx.errors.append((title, msg)))
    setup_document(ctx.document, data)
    yield ctx
    ctx.jobs.cancel_all()
    ctx.jobs.wait_all(30)
    ctx.close_videos()


def session_main_window(data: PreviewData, folder: Path, settings_name: str = "s.ini"):
    """A MainWindow (not shown) over a clean session holding the clip, models A and B and
    the clip's track, its settings and autosave folder under ``folder``."""
    from PySide6.QtCore import QSettings

    from studio.document import Document
    from studio.qt.context import StudioContext
    from studio.qt.main_window import MainWindow

    doc = Document()
    setup_document(doc, data)
    doc.undo_stack.set_clean()
    ctx = StudioContext(doc, show_dialogs=False)
    settings = QSettings(str(folder / settings_name), QSettings.Format.IniFormat)
    return MainWindow(ctx, autosave_dir=folder / "autosave", settings=settings)


def close_main_window(w) -> None:
    """Close a :func:`session_main_window` without its questions (unsaved changes are
    discarded), wait for its jobs and close its videos."""
    from PySide6.QtWidgets import QMessageBox

    w.ask = lambda *a, **k: QMessageBox.StandardButton.Discard
    w.close()
    w.ctx.jobs.wait_all(30.0)
    w.ctx.close_videos()
    w.deleteLater()
