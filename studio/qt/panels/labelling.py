"""The labelling panel: place the template's landmarks on the frames of a clip.

Layout: a header (clip, person, frame, what to do next), the canvas (the frame with the
landmarks and the mesh; zoom with the wheel, pan by dragging the background), a side column
(the template guide with the next point, the suggestions that save clicking), and the frame
strip (thumbnails of the clip, labelled and suggested frames marked; click or drag to go to
a frame).

Mouse and keys on the canvas
----------------------------
click            place the next point (highlighted in the guide, predicted as a ring)
click a point    select it (Shift: add to the selection); while points remain to be
                 placed a click places the next one even on top of a placed point
                 (closed lips: the inner lip points coincide), so select with Shift
drag a point     move it (or the whole selection); one undo step per drag
Shift-drag       select the points in a rectangle (Ctrl+Shift: add to the selection)
wheel / drag     zoom / pan; F fits the frame
Enter            place the next point at its predicted position
Delete           un-place the selected points
Left / Right     previous / next frame (Shift: 10 frames)
PageUp/PageDown  previous / next labelled or suggested frame
Ctrl+A, Esc      select all / none
A                auto-landmark this frame (dlib's 68-point predictor, when installed)
G / C            fit from / copy the nearest labelled frame
N                the next suggested frame still to label (wrapping round)
Z                zoom to the face (F: the whole frame)
Ctrl+Shift+A     select every labelled frame in the strip (Ctrl-click, Shift-click there
                 select frames): a point dragged then moves by the same amount on each
                 selected frame, one undo step (the chin point above a beard, everywhere)
R                review: step through the suggested frames worst first (see below)

*Suggest frames...* picks frames that cover the clip and (with the predictor installed)
auto-landmarks them all in one go, one undo step; *Auto-landmark suggested frames* does the
second half alone. Either way the points are a start to review and correct by dragging.

Every change goes through the document (``set_point``, ``move_points`` in a stroke,
``set_landmarks``), so it is undoable and every other view follows; the suggested frames
are the document's too (view state, saved with the project). The panel keeps only view
helpers: the thumbnails and an interim model cache.
"""

from __future__ import annotations

import re
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import pyqtgraph as pg
from PySide6.QtCore import QPointF, QRectF, QSize, Qt, QTimer, Signal
from PySide6.QtGui import QColor, QImage, QKeySequence, QPainter, QPen, QPixmap, QShortcut
from PySide6.QtWidgets import (
    QApplication,
    QCheckBox,
    QComboBox,
    QDialog,
    QDialogButtonBox,
    QFileDialog,
    QFormLayout,
    QHBoxLayout,
    QLabel,
    QLineEdit,
    QMessageBox,
    QPushButton,
    QScrollArea,
    QSizePolicy,
    QSpinBox,
    QSplitter,
    QToolButton,
    QVBoxLayout,
    QWidget,
)

from studio.document.commands import SetLandmarks
from studio.errors import LandmarkFileError, StudioError
from studio.qt.panels.style import HINT_FONT, hint_colour, readable
from studio.qt.widgets import ResultLine

# colours (RGB) used on the canvas, the guide and the strip
C_POINT = (255, 214, 10)  # placed point
C_SELECTED = (255, 59, 48)
C_NEXT = (255, 45, 185)  # the next point to place
C_MESH = (80, 200, 255, 110)
C_COMPLETE = (52, 199, 89)
C_PARTIAL = (255, 159, 10)
C_SUGGESTED = (90, 170, 255)
HIT_PX = 9.0  # a click within this many screen pixels of a point hits it


def pretty_name(name: str) -> str:
    """``"right_eye_3"`` -> ``"right eye 3"``."""
    return re.sub(r"[_\s]+", " ", name).strip()


# ====================================================================== Qt-free helpers
def training_frames(doc, person: str | None = None, clip_id: str | None = None) -> list[tuple]:
    """Complete labelled frames usable for a model: ``[(clip_id, frame, path, points)]``,
    those of ``clip_id`` when given, else of every clip of ``person`` (all clips if None)."""
    out = []
    for clip in doc.clips:
        if clip_id is not None and clip.id != clip_id:
            continue
        if clip_id is None and person is not None and clip.person != person:
            continue
        for f in doc.labelled_frames(clip.id):
            if doc.is_complete(clip.id, f):
                out.append((clip.id, f, clip.path, np.asarray(doc.get_landmarks(clip.id, f))))
    return out


def nearest_labelled(doc, clip_id: str, frame: int, complete: bool = True) -> int | None:
    """The labelled frame of ``clip_id`` nearest ``frame`` in time (not ``frame`` itself)."""
    frames = [
        f
        for f in doc.labelled_frames(clip_id)
        if f != frame and (not complete or doc.is_complete(clip_id, f))
    ]
    if not frames:
        return None
    return min(frames, key=lambda f: (abs(f - frame), f))


_TRAILING_NUMBER = re.compile(r"(\d+)$")


def landmark_file_frame(path: Path) -> int | None:
    """The frame a landmark file labels: the number its name ends with (``clip_000012.pts``
    -> 12), or None."""
    stem = path.name.split(".")[0]
    m = _TRAILING_NUMBER.search(stem)
    return int(m.group(1)) if m else None


def read_landmark_files(folder: str | Path, template) -> dict[int, np.ndarray]:
    """Landmark files of a folder (every registered format), keyed by frame number.

    Raises LandmarkFileError for a bad file, a file without a frame number in its name, or
    two files for one frame."""
    from studio.io.landmarks import landmark_formats, read_landmarks

    folder = Path(folder)
    if not folder.is_dir():
        raise LandmarkFileError("not a folder", folder)
    exts = {e.lower() for e in landmark_formats()}
    frames: dict[int, np.ndarray] = {}
    names: dict[int, str] = {}
    for p in sorted(folder.iterdir()):
        if not p.is_file() or p.suffix.lower() not in exts:
            continue
        f = landmark_file_frame(p)
        if f is None:
            raise LandmarkFileError(
                "the file name does not end with a frame number (e.g. clip_000012.pts)", p
            )
        if f in frames:
            raise LandmarkFileError(f"{names[f]} and {p.name} both label frame {f}", folder)
        frames[f] = read_landmarks(p, template)
        names[f] = p.name
    return frames


def import_landmark_files(doc, clip_id: str, folder: str | Path) -> list[int]:
    """Import a folder of landmark files into a clip as one undo step; returns the frames."""
    folder = Path(folder)
    frames = read_landmark_files(folder, doc.template)
    if not frames:
        raise LandmarkFileError("no landmark files (.pts, .ljson, .csv) in this folder", folder)
    clip = doc.clip(clip_id)
    beyond = [f for f in frames if clip.n_frames and f >= clip.n_frames]
    if beyond:
        raise LandmarkFileError(
            f"frames {sorted(beyond)[:5]} are beyond the clip's {clip.n_frames} frames", folder
        )
    doc.import_landmarks(clip_id, frames, replace=True, text=f"Import landmarks from {folder.name}")
    return sorted(frames)


def export_landmark_files(
    doc,
    clip_id: str,
    folder: str | Path,
    ext: str = ".pts",
    images: Callable[[int], np.ndarray] | None = None,
) -> list[Path]:
    """Write ``<clip>_<frame:06d><ext>`` for every labelled frame of a clip (and, with
    ``images(frame) -> RGB``, the frame as ``.png`` beside it: a labelled-image folder that
    menpo and :func:`studio.io.landmarks.read_landmark_folder` read)."""
    from studio.io.atomic import atomic_path
    from studio.io.landmarks import write_landmark_folder

    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    frames = doc.labelled_frames(clip_id)
    stems = {f"{clip_id}_{f:06d}": doc.get_landmarks(clip_id, f) for f in frames}
    written = write_landmark_folder(folder, stems, doc.template, ext=ext)
    if images is not None:
        import cv2

        for f in frames:
            png = folder / f"{clip_id}_{f:06d}.png"
            with atomic_path(png, suffix=".png") as tmp:
                if not cv2.imwrite(str(tmp), cv2.cvtColor(images(f), cv2.COLOR_RGB2BGR)):
                    raise StudioError("cannot write the image", png)
            written.append(png)
    return written


def predict_point(
    points: np.ndarray, index: int, reference: np.ndarray | None
) -> np.ndarray | None:
    """Where point ``index`` probably goes, from the placed points (finite rows of
    ``points``) and a reference shape (a labelled frame or the template's typical shape):
    the similarity that best maps the reference's placed points onto them, applied to the
    reference's point ``index``. Needs 2 placed points (1 when the reference is a frame of
    the same clip: its position is then used as is)."""
    from studio.core.shape import apply_similarity, fit_similarity

    if reference is None or not np.all(np.isfinite(reference[index])):
        return None
    placed = np.flatnonzero(np.all(np.isfinite(points), axis=1) & np.all(np.isfinite(reference), 1))
    placed = placed[placed != index]
    if len(placed) < 2:
        return None
    q = fit_similarity(reference[placed], points[placed])
    return apply_similarity(q, reference[index : index + 1])[0]


# ====================================================================== the canvas
class _Scatter(pg.ScatterPlotItem):
    """Points that leave clicks to the view (pyqtgraph's own accept clicks on a spot)."""

    def mouseClickEvent(self, ev) -> None:  # noqa: N802 - pyqtgraph API
        ev.ignore()


class _View(pg.ViewBox):
    """A ViewBox whose left button labels (through the canvas) instead of only panning."""

    def __init__(self, canvas: LandmarkCanvas):
        super().__init__(invertY=True, lockAspect=True, enableMenu=False)
        self._canvas = canvas
        self._mode: str | None = None  # "move", "select", "pan"

    def mouseClickEvent(self, ev) -> None:  # noqa: N802 - pyqtgraph API
        if ev.button() == Qt.MouseButton.LeftButton:
            ev.accept()
            # (a quick second click is a click too: labellers click fast)
            xy = self.mapSceneToView(ev.scenePos())
            self._canvas.click((xy.x(), xy.y()), ev.modifiers())
        else:
            super().mouseClickEvent(ev)

    def mouseDragEvent(self, ev, axis=None) -> None:  # noqa: N802 - pyqtgraph API
        if ev.button() != Qt.MouseButton.LeftButton:
            super().mouseDragEvent(ev, axis)
            return
        if ev.isStart():
            p = self.mapSceneToView(ev.buttonDownScenePos())
            start = (p.x(), p.y())
            if ev.modifiers() & Qt.KeyboardModifier.ShiftModifier:
                self._mode = "select"
                self._canvas.begin_rubber_band(start)
            elif self._canvas.press(start):
                self._mode = "move"
            else:
                self._mode = "pan"
        xy = self.mapSceneToView(ev.scenePos())
        if self._mode == "move":
            ev.accept()
            self._canvas.drag((xy.x(), xy.y()))
            if ev.isFinish():
                self._canvas.release()
                self._mode = None
        elif self._mode == "select":
            ev.accept()
            self._canvas.update_rubber_band((xy.x(), xy.y()))
            if ev.isFinish():
                self._canvas.end_rubber_band(ev.modifiers())
                self._mode = None
        else:
            super().mouseDragEvent(ev, axis)
            if ev.isFinish():
                self._mode = None


class LandmarkCanvas(pg.GraphicsView):
    """The frame with its landmarks; a view of the panel's document (no state of its own
    beyond the drag in progress and the point under the mouse)."""

    def __init__(self, panel: LabellingPanel):
        super().__init__(background=(30, 30, 34))
        self.panel = panel
        self.doc = panel.doc
        self.view = _View(self)
        self.setCentralItem(self.view)
        self.image = pg.ImageItem(axisOrder="row-major")
        self.view.addItem(self.image)
        self.mesh = pg.PlotCurveItem(pen=pg.mkPen(C_MESH, width=1), connect="pairs", antialias=True)
        self.view.addItem(self.mesh)
        self.points = _Scatter(pxMode=True, antialias=True, hoverable=False)
        self.view.addItem(self.points)
        self.ghost = _Scatter(
            pxMode=True,
            antialias=True,
            size=16,
            symbol="o",
            pen=pg.mkPen(C_NEXT, width=2),
            brush=pg.mkBrush(0, 0, 0, 0),
        )
        self.view.addItem(self.ghost)
        self.label = pg.TextItem(
            "", color=(255, 255, 255), fill=pg.mkBrush(0, 0, 0, 170), anchor=(0, 1.2)
        )
        self.label.setZValue(10)
        self.view.addItem(self.label)
        self.message = pg.TextItem("", color=(230, 230, 230), anchor=(0.5, 0.5))
        self.view.addItem(self.message)
        # review mode: a line from each point's label to the interim model's fit
        self.review_lines = pg.PlotCurveItem(
            pen=pg.mkPen((255, 149, 0), width=2), connect="pairs", antialias=True
        )
        self.view.addItem(self.review_lines)
        self.review_fit = _Scatter(
            pxMode=True, antialias=True, size=7, symbol="o",
            pen=pg.mkPen((255, 149, 0), width=1.5), brush=pg.mkBrush(0, 0, 0, 0),
        )  # fmt: skip
        self.view.addItem(self.review_fit)
        self.band = pg.QtWidgets.QGraphicsRectItem()
        self.band.setPen(pg.mkPen((255, 255, 255), width=1, style=Qt.PenStyle.DashLine))
        self.band.setBrush(pg.mkBrush(255, 255, 255, 30))
        self.band.setVisible(False)
        self.view.addItem(self.band)
        for item in (
            self.image, self.mesh, self.points, self.ghost, self.label, self.message,
            self.review_lines, self.review_fit,
        ):  # fmt: skip
            item.setAcceptedMouseButtons(Qt.MouseButton.NoButton)  # the view handles clicks
        self.show_mesh = True
        self.show_names = False
        self.hover: int | None = None
        self._drag: dict[str, Any] | None = None
        self._band_start: tuple[float, float] | None = None
        self._image_size: tuple[int, int] | None = None
        self.scene().sigMouseMoved.connect(self._on_mouse_moved)
        self._names: list[pg.TextItem] = []
        self.setMinimumSize(320, 240)

    def mouseDoubleClickEvent(self, ev) -> None:  # noqa: N802
        # Qt turns a quick second click into a double click, which pyqtgraph's ViewBox
        # swallows; labellers click fast, so it is a press like any other.
        self.mousePressEvent(ev)

    # ------------------------------------------------------------------ state
    def current(self) -> tuple[str | None, int]:
        return self.doc.current_clip_id, self.doc.current_frame

    def frame_points(self) -> np.ndarray | None:
        cid, f = self.current()
        if cid is None:
            return None
        return self.doc.get_landmarks(cid, f)

    # ------------------------------------------------------------------ drawing
    def set_image(self, rgb: np.ndarray | None, message: str = "") -> None:
        if rgb is None:
            self.image.clear()
            self._image_size = None
        else:
            h, w = rgb.shape[:2]
            self.image.setImage(rgb, autoLevels=False)
            self.image.setLevels(None)  # (uint8 RGB as it is: no rescale of an HD frame)
            self.image.setRect(QRectF(-0.5, -0.5, w, h))  # pixel centres at integers
            if self._image_size != (w, h):
                self._image_size = (w, h)
                self.fit()
        self.message.setText(message)
        if message:
            r = self.view.viewRect()
            self.message.setPos(r.center())

    def fit(self) -> None:
        if self._image_size is not None:
            w, h = self._image_size
            self.view.setRange(QRectF(-0.5, -0.5, w, h), padding=0.02)

    def is_whole_frame(self) -> bool:
        """Whether the view shows (nearly) the whole frame, i.e. is not zoomed in."""
        if self._image_size is None:
            return True
        w, h = self._image_size
        r = self.view.viewRect()
        return r.width() >= 0.95 * w and r.height() >= 0.95 * h

    def redraw(self) -> None:
        pts = self.frame_points()
        tmpl = self.doc.template
        sel = set(self.doc.selection)
        if pts is None:
            self.points.clear()
            self.mesh.setData([], [])
        else:
            placed = np.flatnonzero(np.all(np.isfinite(pts), axis=1))
            spots = []
            for i in placed:
                s = i in sel
                hov = i == self.hover
                spots.append(
                    {
                        "pos": (pts[i, 0], pts[i, 1]),
                        "size": 11 if (s or hov) else 8,
                        "brush": pg.mkBrush(C_SELECTED if s else C_POINT),
                        "pen": pg.mkPen((255, 255, 255) if hov else (0, 0, 0), width=1.5),
                        "data": int(i),
                    }
                )
            self.points.setData(spots)
            if self.show_mesh:
                e = tmpl.edges()
                ok = np.all(np.isfinite(pts[e[:, 0]]), 1) & np.all(np.isfinite(pts[e[:, 1]]), 1)
                seg = pts[e[ok]].reshape(-1, 2)
                self.mesh.setData(seg[:, 0], seg[:, 1], connect="pairs")
            else:
                self.mesh.setData([], [])
        self._draw_names(pts)
        self._draw_next(pts)
        self._draw_review(pts)
        self._draw_hover(pts)

    def _draw_names(self, pts: np.ndarray | None) -> None:
        for t in self._names:
            self.view.removeItem(t)
        self._names = []
        if not self.show_names or pts is None:
            return
        names = self.doc.template.point_names
        for i in np.flatnonzero(np.all(np.isfinite(pts), axis=1)):
            t = pg.TextItem(str(i), color=(255, 255, 255, 200), anchor=(-0.2, 0.5))
            t.setAcceptedMouseButtons(Qt.MouseButton.NoButton)
            t.setPos(pts[i, 0], pts[i, 1])
            t.setToolTip(pretty_name(names[i]))
            self.view.addItem(t)
            self._names.append(t)

    def _draw_next(self, pts: np.ndarray | None) -> None:
        nxt = self.panel.next_point()
        guess = self.panel.predicted_next()
        if nxt is None or guess is None:
            self.ghost.clear()
        else:
            self.ghost.setData([guess[0]], [guess[1]])

    def _draw_review(self, pts: np.ndarray | None) -> None:
        rev = self.panel.review_of_frame()
        if pts is None or rev is None:
            self.review_lines.setData([], [])
            self.review_fit.clear()
            return
        err = np.linalg.norm(pts - rev.fitted, axis=1)
        show = np.isfinite(err) & (err >= REVIEW_MIN_PX)
        seg = np.stack([pts[show], rev.fitted[show]], 1).reshape(-1, 2)
        self.review_lines.setData(seg[:, 0], seg[:, 1], connect="pairs")
        self.review_fit.setData(rev.fitted[show, 0], rev.fitted[show, 1])

    def _draw_hover(self, pts: np.ndarray | None) -> None:
        i = self.hover
        if pts is None or i is None or not np.all(np.isfinite(pts[i])):
            self.label.setText("")
            self.label.setVisible(False)  # (its dark fill would show as a small box)
            return
        rev = self.panel.review_of_frame()
        off = ""
        if rev is not None and np.all(np.isfinite(rev.fitted[i])):
            off = f"  \u00b7 {np.linalg.norm(pts[i] - rev.fitted[i]):.1f} px off the fit"
        self.label.setText(f"{i}  {pretty_name(self.doc.template.point_names[i])}{off}")
        self.label.setPos(pts[i, 0], pts[i, 1])
        self.label.setVisible(True)

    # ------------------------------------------------------------------ hit testing
    def point_at(self, xy: tuple[float, float]) -> int | None:
        """The placed point within HIT_PX screen pixels of view position ``xy``."""
        pts = self.frame_points()
        if pts is None:
            return None
        pw, ph = self.view.viewPixelSize()
        pw, ph = max(pw, 1e-9), max(ph, 1e-9)
        d = np.hypot((pts[:, 0] - xy[0]) / pw, (pts[:, 1] - xy[1]) / ph)
        d[~np.isfinite(d)] = np.inf
        i = int(np.argmin(d)) if len(d) else -1
        return i if i >= 0 and d[i] <= HIT_PX else None

    def _on_mouse_moved(self, scene_pos: QPointF) -> None:
        if self._drag is not None:
            return
        p = self.view.mapSceneToView(scene_pos)
        i = self.point_at((p.x(), p.y()))
        if i != self.hover:
            self.hover = i
            self.viewport().setCursor(
                Qt.CursorShape.PointingHandCursor if i is not None else Qt.CursorShape.CrossCursor
            )
            self.redraw()

    # ------------------------------------------------------------------ interaction
    def click(self, xy: tuple[float, float], modifiers=Qt.KeyboardModifier.NoModifier) -> None:
        """A left click at view position ``xy``: place the next point there; on a placed
        point when every point is placed (or with Shift), select that point instead.

        (While placing, a click on a placed point places the next one on top of it: the
        iBUG inner lip points of a closed mouth coincide, and must be placeable.)"""
        cid, f = self.current()
        if cid is None:
            return
        hit = self.point_at(xy)
        shift = bool(modifiers & Qt.KeyboardModifier.ShiftModifier)
        if hit is not None and (shift or self.panel.next_point() is None):
            sel = set(self.doc.selection)
            if shift:
                sel ^= {hit}
            else:
                sel = {hit}
            self.doc.set_selection(sel)
            return
        if not self.panel.place_next(xy) and not shift:
            self.doc.clear_selection()

    def press(self, xy: tuple[float, float]) -> bool:
        """Start dragging the point at ``xy`` (and the selection, if it is selected);
        False when there is no point there."""
        cid, f = self.current()
        hit = self.point_at(xy)
        if cid is None or hit is None:
            return False
        pts = self.frame_points()
        sel = self.doc.selection
        idx = list(sel) if hit in sel and len(sel) > 1 else [hit]
        if hit not in sel:
            self.doc.set_selection([hit])
        # the same points of the other frames selected in the strip move by the same
        # amount (where they are placed): one point shifted on every suggested frame
        starts = {f: np.array(pts[idx], float)}
        for g in self.panel.selected_frames():
            other = self.doc.get_landmarks(cid, g)
            if g != f and other is not None and np.all(np.isfinite(other[idx])):
                starts[g] = np.array(other[idx], float)
        what = f"point {hit}" if len(idx) == 1 else f"{len(idx)} points"
        text = f"Move {what}" + (f" on {len(starts)} frames" if len(starts) > 1 else "")
        self._drag = {
            "clip": cid,
            "frame": f,
            "idx": idx,
            "start": starts[f],
            "starts": starts,
            "origin": np.array(xy, float),
        }
        self.doc.begin_stroke(text)
        return True

    def drag(self, xy: tuple[float, float]) -> None:
        d = self._drag
        if d is None:
            return
        delta = np.array(xy, float) - d["origin"]
        with self.doc.batch():  # (the views redraw once per mouse move)
            for f, start in d["starts"].items():
                new = start + delta
                if len(d["idx"]) == 1:
                    self.doc.move_point(d["clip"], f, d["idx"][0], new[0])
                else:
                    self.doc.move_points(d["clip"], f, d["idx"], new)

    def release(self) -> None:
        if self._drag is not None:
            several = len(self._drag["starts"]) > 1
            self._drag = None
            self.doc.end_stroke()
            if several:  # a frame selection is for one drag: the next one is this frame's
                n = len(self.panel.selected_frames())
                self.panel.select_frames([])
                self.panel.ctx.status(
                    f"Moved the point on {n} frames (Ctrl+Z undoes it); the frame selection ended"
                )

    def begin_rubber_band(self, xy: tuple[float, float]) -> None:
        self._band_start = xy
        self.band.setRect(QRectF(xy[0], xy[1], 0, 0))
        self.band.setVisible(True)

    def update_rubber_band(self, xy: tuple[float, float]) -> None:
        if self._band_start is None:
            return
        x0, y0 = self._band_start
        self.band.setRect(QRectF(QPointF(x0, y0), QPointF(*xy)).normalized())

    def end_rubber_band(self, modifiers=Qt.KeyboardModifier.NoModifier) -> None:
        r = self.band.rect()
        self.band.setVisible(False)
        self._band_start = None
        pts = self.frame_points()
        if pts is None:
            return
        inside = [
            int(i)
            for i in np.flatnonzero(np.all(np.isfinite(pts), 1))
            if r.contains(QPointF(pts[i, 0], pts[i, 1]))
        ]
        keep = modifiers & Qt.KeyboardModifier.ControlModifier  # Ctrl+Shift adds
        self.doc.set_selection((set(self.doc.selection) if keep else set()) | set(inside))


REVIEW_SHAPE_VARIANCE = 0.9
"""Shape variance of the review's interim models: fewer modes than a real model, so one
frame's mistake among the training frames is less of a mode the fit can follow."""
REVIEW_MIN_PX = 1.5
"""Review mode draws the label-to-fit line of points at least this far off the fit."""


# ====================================================================== the template guide
class TemplateGuide(QWidget):
    """The template's typical shape with the next point to place highlighted; click a point
    to make it the one the next click places."""

    point_clicked = Signal(int)

    def __init__(self, panel: LabellingPanel):
        super().__init__()
        self.panel = panel
        self.setMinimumSize(150, 150)
        self.setSizePolicy(QSizePolicy.Policy.Preferred, QSizePolicy.Policy.Preferred)
        self.setMouseTracking(True)
        self.setToolTip("The template. Click a point to place (or re-place) that point next.")

    def sizeHint(self) -> QSize:  # noqa: N802
        return QSize(220, 230)

    def hasHeightForWidth(self) -> bool:  # noqa: N802
        return True

    def heightForWidth(self, w: int) -> int:  # noqa: N802
        ref = self.panel.doc.template.reference_points
        if ref is None:
            return 150
        span = ref.max(0) - ref.min(0)
        return int(min(1.2 * w, max(120, (w - 24) * span[1] / max(span[0], 1e-6) + 24)))

    def _layout(self) -> tuple[np.ndarray, float] | None:
        ref = self.panel.doc.template.reference_points
        if ref is None:
            return None
        lo, hi = ref.min(0), ref.max(0)
        span = max(hi - lo)
        m = 12
        s = min((self.width() - 2 * m) / span, (self.height() - 2 * m) / span)
        off = np.array([self.width(), self.height()]) / 2 - (lo + hi) / 2 * s
        return ref * s + off, s

    def paintEvent(self, _ev) -> None:  # noqa: N802
        p = QPainter(self)
        p.setRenderHint(QPainter.RenderHint.Antialiasing)
        p.fillRect(self.rect(), QColor(38, 38, 42))
        lay = self._layout()
        doc = self.panel.doc
        if lay is None:
            p.setPen(QColor(200, 200, 200))
            p.drawText(self.rect(), Qt.AlignmentFlag.AlignCenter, "(no typical shape)")
            return
        xy, _ = lay
        p.setPen(QPen(QColor(90, 140, 170), 1))
        for a, b in doc.template.edges():
            p.drawLine(QPointF(*xy[a]), QPointF(*xy[b]))
        pts = self.panel.canvas.frame_points()
        placed = np.zeros(doc.n_points, bool) if pts is None else np.all(np.isfinite(pts), axis=1)
        nxt = self.panel.next_point()
        sel = set(doc.selection)
        for i, (x, y) in enumerate(xy):
            if i == nxt:
                continue
            c = (
                QColor(*C_SELECTED)
                if i in sel
                else QColor(*C_COMPLETE)
                if placed[i]
                else QColor(150, 150, 150)
            )
            p.setPen(Qt.PenStyle.NoPen)
            p.setBrush(c)
            p.drawEllipse(QPointF(x, y), 2.6, 2.6)
        if nxt is not None:
            p.setPen(QPen(QColor(*C_NEXT), 2))
            p.setBrush(QColor(*C_NEXT))
            p.drawEllipse(QPointF(*xy[nxt]), 4.5, 4.5)
            p.setBrush(Qt.BrushStyle.NoBrush)
            p.drawEllipse(QPointF(*xy[nxt]), 9, 9)

    def _nearest(self, ev) -> tuple[int, float] | None:
        """The guide point nearest the mouse and its distance in pixels (None: no layout)."""
        lay = self._layout()
        if lay is None:
            return None
        xy, _ = lay
        d = np.hypot(*(xy - [ev.position().x(), ev.position().y()]).T)
        i = int(np.argmin(d))
        return i, float(d[i])

    def mousePressEvent(self, ev) -> None:  # noqa: N802
        hit = self._nearest(ev)
        if hit is not None and hit[1] < 10:
            self.point_clicked.emit(hit[0])

    def mouseMoveEvent(self, ev) -> None:  # noqa: N802
        hit = self._nearest(ev)
        if hit is None:
            return
        i, d = hit
        names = self.panel.doc.template.point_names
        self.setToolTip(
            f"{i}  {pretty_name(names[i])}" if d < 10 else "Click a point to place it next."
        )


# ====================================================================== the frame strip
class FrameStrip(QWidget):
    """Thumbnails of a clip with the labelled and suggested frames marked. Click or drag
    to go to a frame."""

    THUMB_H = 60
    MARK_H = 20

    def __init__(self, panel: LabellingPanel):
        super().__init__()
        self.panel = panel
        self.thumbs: list[tuple[int, QPixmap]] = []
        self.setFixedHeight(self.THUMB_H + self.MARK_H + 6)
        self.setMouseTracking(True)
        # no keyboard focus: a click on the strip leaves the keys (R, A, N, Z ...) with the
        # canvas (in the HD trial R did nothing after a click on the strip)
        self.setFocusPolicy(Qt.FocusPolicy.NoFocus)
        self.setToolTip(
            "Click or drag to go to a frame. Green: labelled; orange: partly "
            "labelled; blue: suggested. Ctrl-click: select frames, Shift-click: a range; "
            "a point dragged then moves on every selected frame."
        )

    def n_frames(self) -> int:
        clip = self.panel.doc.current_clip
        return 0 if clip is None else max(clip.n_frames, 1)

    def frame_at(self, x: float) -> int:
        n = self.n_frames()
        if n <= 1:
            return 0
        return int(round(min(max(x / max(self.width() - 1, 1), 0.0), 1.0) * (n - 1)))

    def x_of(self, frame: int) -> float:
        n = self.n_frames()
        return 0.0 if n <= 1 else frame / (n - 1) * (self.width() - 1)

    def set_thumbnails(self, indices: np.ndarray, images: np.ndarray) -> None:
        self.thumbs = []
        for i, img in zip(indices, images):
            img = np.ascontiguousarray(img)
            h, w = img.shape[:2]
            q = QImage(img.data, w, h, 3 * w, QImage.Format.Format_RGB888).copy()
            self.thumbs.append((int(i), QPixmap.fromImage(q)))
        self.update()

    def paintEvent(self, _ev) -> None:  # noqa: N802
        p = QPainter(self)
        p.fillRect(self.rect(), QColor(28, 28, 30))
        doc = self.panel.doc
        cid = doc.current_clip_id
        if cid is None:
            return
        n = self.n_frames()
        w = self.width()
        if self.thumbs:
            tw0, th0 = self.thumbs[0][1].width(), self.thumbs[0][1].height()
            th = self.THUMB_H
            tw = max(8, int(round(tw0 * th / max(th0, 1))))
            cells = max(1, int(round(w / tw)))
            cw = w / cells
            for c in range(cells):
                f = (c + 0.5) / cells * (n - 1)
                k = min(range(len(self.thumbs)), key=lambda j: abs(self.thumbs[j][0] - f))
                sw = min(tw0, tw0 * cw / tw)  # crop the sides rather than stretch
                p.drawPixmap(
                    QRectF(c * cw, 2, cw - 1, th),
                    self.thumbs[k][1],
                    QRectF((tw0 - sw) / 2, 0, sw, th0),
                )
        y0 = self.THUMB_H + 4
        p.fillRect(QRectF(0, y0, w, self.MARK_H), QColor(45, 45, 50))
        for f in self.panel.suggested():
            x = self.x_of(f)
            p.fillRect(QRectF(x - 2, y0 + 1, 5, self.MARK_H - 2), QColor(*C_SUGGESTED))
        for f in doc.labelled_frames(cid):
            x = self.x_of(f)
            c = C_COMPLETE if doc.is_complete(cid, f) else C_PARTIAL
            p.fillRect(QRectF(x - 2, y0 + 4, 5, self.MARK_H - 8), QColor(*c))
        sel = self.panel.selected_frames()
        if len(sel) > 1:  # the frames a drag moves points on: a yellow bar above each
            for f in sel:
                x = self.x_of(f)
                p.fillRect(QRectF(x - 2, y0 - 4, 5, 4), QColor(255, 214, 10))
        x = self.x_of(doc.current_frame)
        p.setPen(QPen(QColor(255, 59, 48), 2))
        p.drawLine(QPointF(x, 0), QPointF(x, self.height()))

    def mousePressEvent(self, ev) -> None:  # noqa: N802
        if ev.button() == Qt.MouseButton.LeftButton:
            f = self.frame_at(ev.position().x())
            mods = ev.modifiers()
            if mods & Qt.KeyboardModifier.ControlModifier:
                self.panel.toggle_frame_selected(f)
            elif mods & Qt.KeyboardModifier.ShiftModifier:
                self.panel.select_frame_range(self.panel.doc.current_frame, f)
            else:
                self.panel.select_frames([])
            self.panel.go_to(f)
            self.panel.focus_canvas()

    def mouseMoveEvent(self, ev) -> None:  # noqa: N802
        f = self.frame_at(ev.position().x())
        self.setToolTip(f"frame {f}")
        if ev.buttons() & Qt.MouseButton.LeftButton and not ev.modifiers():
            self.panel.go_to(f)


# ====================================================================== suggest dialog
class SuggestDialog(QDialog):
    """How many frames to suggest, how, and whether to auto-landmark them straight away."""

    def __init__(self, parent, n_default: int, has_labels: bool, can_auto: bool = False):
        super().__init__(parent)
        self.setWindowTitle("Suggest frames to label")
        form = QFormLayout(self)
        intro = QLabel(
            "Picks frames that differ in appearance (mouth shapes, blinks, head turns), "
            "so a few labelled frames cover the clip. Frames already labelled count as "
            "covered."
        )
        intro.setWordWrap(True)
        form.addRow(intro)
        self.n = QSpinBox()
        self.n.setRange(1, 200)
        self.n.setValue(n_default)
        form.addRow("Number of frames:", self.n)
        self.method = QComboBox()
        self.method.addItem("Representative (k-means)", "kmeans")
        self.method.addItem("Most different first (farthest point)", "farthest")
        form.addRow("Method:", self.method)
        self.face = QCheckBox("Compare the face region only")
        self.face.setChecked(True)
        self.face.setToolTip(
            "Where the labelled points are; before any frame is labelled, where the face "
            "detector finds the face"
            if not has_labels
            else "Where the labelled points are"
        )
        form.addRow(self.face)
        self.auto = QCheckBox("Then auto-landmark them (68 points, to review)")
        self.auto.setVisible(can_auto)
        self.auto.setChecked(can_auto)  # (unchecked, and hidden, without the predictor)
        self.auto.setToolTip(
            "Place the 68 points on every suggested frame that is not labelled yet, as one "
            "undo step; review and correct them afterwards"
        )
        form.addRow(self.auto)
        bb = QDialogButtonBox(
            QDialogButtonBox.StandardButton.Ok | QDialogButtonBox.StandardButton.Cancel
        )
        bb.accepted.connect(self.accept)
        bb.rejected.connect(self.reject)
        form.addRow(bb)


# ====================================================================== jobs (worker side)
def _thumbnail_job(path, n, progress=None, cancel=None):
    from studio.io.video import VideoReader

    with VideoReader(path) as v:
        return v.thumbnails(n, size=160)


def _read_frame(path, frame):
    from studio.io.video import VideoReader

    with VideoReader(path) as v:
        return v.read(frame)


def _autolandmark_job(image, progress=None, cancel=None):
    from studio.pipeline.autolandmark import detect_landmarks

    return detect_landmarks(image)


def autolandmark_frames(path, frames, progress=None, cancel=None):
    """Auto-landmark ``frames`` of the video at ``path`` (a worker-thread job).

    Returns ``(found, no_face, stopped)``: ``found`` {frame: (68, 2) points of the largest
    face}, ``no_face`` the frames where no face was found, ``stopped`` True when ``cancel``
    ended the run early (what was found by then is kept, not thrown away)."""
    from studio.io.video import VideoReader
    from studio.pipeline.autolandmark import landmark_frames

    frames = [int(f) for f in frames]
    found: dict[int, np.ndarray] = {}
    no_face: list[int] = []
    if cancel is not None and cancel():
        return found, no_face, True
    with VideoReader(path) as video:
        for k, (f, _rgb, pts) in enumerate(landmark_frames(video, frames)):
            if pts is not None:
                found[f] = pts
            else:
                no_face.append(f)
            if progress is not None:
                progress(k + 1, len(frames))
            if cancel is not None and cancel() and k + 1 < len(frames):
                return found, no_face, True
    return found, no_face, False


def _suggest_job(path, n, labelled_frames, region, find_face, method, progress=None, cancel=None):
    """Suggest frames; with ``find_face`` and no ``region``, compare only the face region
    the face detector finds (so hair, shoulders and background do not count)."""
    from studio.pipeline.suggest import face_region, suggest_clip_frames

    if region is None and find_face:
        region = face_region(path)
    return suggest_clip_frames(
        path,
        n,
        labelled_frames,
        region=region,
        method=method,
        progress=progress,
        cancel=cancel,
    )


def _fit_job(items, template, image, init, cache, key, base_size=96.0, progress=None, cancel=None):
    """Build (or reuse) the interim model from ``items`` and fit it to ``image``."""
    from studio.core.builder import build_aam
    from studio.core.fitter import ProjectOutFitter

    model = cache.get(key)
    if model is None:
        images, shapes, readers = [], [], {}
        from studio.io.video import VideoReader

        try:
            for k, (_cid, f, path, pts) in enumerate(items):
                if cancel is not None and cancel():
                    from studio.errors import Cancelled

                    raise Cancelled()
                r = readers.get(path) or readers.setdefault(path, VideoReader(path))
                images.append(r.read(f))
                shapes.append(pts)
                if progress is not None:
                    progress(k + 1, 2 * len(items))
        finally:
            for r in readers.values():
                r.close()
        model = build_aam(
            images,
            shapes,
            template,
            shape_variance=0.98,
            appearance_variance=0.98,
            base_size=base_size,
            fit_sizes=(32.0, 64.0),
            cancel=cancel,
        )
    fit = ProjectOutFitter(model).fit(image, init)
    return model, fit


@dataclass(frozen=True)
class FrameReview:
    """One labelled frame against an interim model's fit.

    frame : frame index
    fitted : (n_points, 2) float64, where the interim model's fit puts each point
    error : (n_points,) float64, pixels between the label and the fit (at review time)
    """

    frame: int
    fitted: np.ndarray
    error: np.ndarray

    @property
    def worst(self) -> int:
        return int(np.nanargmax(self.error))


def review_frames_job(items, frames, template, folds=4, progress=None, cancel=None):
    """Worker-thread job: each labelled frame of ``frames`` against the fit of an interim
    model that did not see it, worst first.

    ``items`` are the training frames (``training_frames``); they are split into up to
    ``folds`` groups and one small model is built without each group (a model trained on
    a frame reproduces that frame's mistakes), which fits the frames of that group starting
    from their labels. Returns ``[FrameReview]`` sorted by the largest point error,
    largest first. Raises :class:`studio.errors.Cancelled` when ``cancel()``."""
    from studio.core.builder import build_aam
    from studio.core.fitter import ProjectOutFitter
    from studio.errors import Cancelled
    from studio.io.video import VideoReader

    want = {(c, int(f)) for c, f in frames}
    if len(items) < 4:
        raise StudioError("label 4 or more frames completely before reviewing them")
    images: list[np.ndarray] = []
    readers: dict = {}
    try:
        for k, (_cid, f, path, _pts) in enumerate(items):
            if cancel is not None and cancel():
                raise Cancelled()
            r = readers.get(path) or readers.setdefault(path, VideoReader(path))
            images.append(r.read(f))
            if progress is not None:
                progress(k + 1, 3 * len(items))
    finally:
        for r in readers.values():
            r.close()
    n = len(items)
    k = max(2, min(int(folds), n // 2))
    group = np.arange(n) % k
    out: list[FrameReview] = []
    done = 0
    for g in range(k):
        test = [i for i in range(n) if group[i] == g and (items[i][0], items[i][1]) in want]
        if not test:
            continue
        train = [i for i in range(n) if group[i] != g]
        model = build_aam(
            [images[i] for i in train],
            [items[i][3] for i in train],
            template,
            shape_variance=REVIEW_SHAPE_VARIANCE,
            appearance_variance=0.95,
            base_size=80.0,
            fit_sizes=(32.0, 64.0),
            cancel=cancel,
        )
        fitter = ProjectOutFitter(model)
        for i in test:
            if cancel is not None and cancel():
                raise Cancelled()
            label = np.asarray(items[i][3], float)
            fit = fitter.fit(images[i], label)
            err = np.linalg.norm(np.asarray(fit.points) - label, axis=1)
            out.append(FrameReview(int(items[i][1]), np.array(fit.points, float), err))
            done += 1
            if progress is not None:
                progress(n + 2 * n * done // max(1, len(want)), 3 * n)
    out.sort(key=lambda r: -float(np.nanmax(r.error)) if np.isfinite(r.error).any() else 0.0)
    return out


# ====================================================================== the panel
class LabellingPanel(QWidget):
    """Label the frames of a clip (see the module docstring)."""

    title = "Labelling"
    dock_area = "centre"
    shortcut = "Ctrl+1"

    def __init__(self, ctx, parent: QWidget | None = None):
        super().__init__(parent)
        self.ctx = ctx
        self.doc = ctx.document
        self._active: int | None = None  # a point chosen in the guide to place next
        self._interim: dict[Any, Any] = {}  # interim models for "fit from nearest"
        self._thumb_job = None
        self._busy: set[str] = set()
        self._follow_face = False  # zoomed to the face: stay on it from frame to frame
        self._frames: set[int] = set()  # frames selected in the strip (a view helper)
        self.review: list[FrameReview] | None = None  # review mode: frames, worst first
        self._review_clip: str | None = None
        saved = self.doc.panel_state(self.title)  # how the session left the view
        self._build_ui()
        self.canvas.view.sigRangeChangedManually.connect(self._on_manual_zoom)
        for name in (
            "template_changed",
            "clips_changed",
            "landmarks_changed",
            "labelled_frames_changed",
            "current_clip_changed",
            "current_frame_changed",
            "selection_changed",
            "suggested_frames_changed",
            "models_changed",
        ):
            self.doc.connect(name, getattr(self, f"_on_{name}"))
        self._reload_clips()
        self._on_current_clip_changed(None)
        self._restore_zoom(saved)

    # ------------------------------------------------------------------ the saved zoom
    def _restore_zoom(self, saved: dict) -> None:
        """Zoom as the session was left (saved with the project): on the face (following
        it) or on the saved region of the same clip."""
        cid = self.doc.current_clip_id
        if cid is None or saved.get("clip") != cid or self.canvas._image_size is None:
            return
        if saved.get("follow_face"):
            self.zoom_to_face()
            return
        r = saved.get("rect")
        if isinstance(r, list) and len(r) == 4 and all(isinstance(v, int | float) for v in r):
            x, y, w, h = (float(v) for v in r)
            if w > 0 and h > 0:
                self.canvas.view.setRange(QRectF(x, y, w, h), padding=0)

    def _remember_zoom(self, *_args) -> None:
        """Keep the zoom the user chose (a wheel, a pan, Z, F) in the document's view
        state, so it is saved with the project."""
        cid = self.doc.current_clip_id
        if cid is None or self.canvas._image_size is None:
            return
        r = self.canvas.view.targetRect()
        self.doc.set_panel_state(
            self.title,
            clip=cid,
            follow_face=bool(self._follow_face),
            rect=[round(r.x(), 2), round(r.y(), 2), round(r.width(), 2), round(r.height(), 2)],
        )

    # ------------------------------------------------------------------ UI
    def _build_ui(self) -> None:
        outer = QVBoxLayout(self)
        outer.setContentsMargins(4, 4, 4, 4)
        outer.setSpacing(4)

        head = QHBoxLayout()
        head.addWidget(QLabel("Clip:"))
        self.clip_box = QComboBox()
        self.clip_box.setMinimumContentsLength(14)
        self.clip_box.setToolTip("The clip being labelled")
        self.clip_box.currentIndexChanged.connect(self._clip_box_changed)
        head.addWidget(self.clip_box)
        head.addWidget(QLabel("Person:"))
        self.person = QLineEdit()
        self.person.setPlaceholderText("who is in the clip")
        self.person.setMaximumWidth(150)
        self.person.editingFinished.connect(self._person_edited)
        head.addWidget(self.person)
        head.addSpacing(10)
        self.prev_btn = QToolButton(text="\u25c0")
        self.prev_btn.setToolTip("Previous frame (Left)")
        self.prev_btn.clicked.connect(lambda: self.step(-1))
        head.addWidget(self.prev_btn)
        head.addWidget(QLabel("Frame"))
        self.frame_spin = QSpinBox()
        self.frame_spin.setKeyboardTracking(False)
        self.frame_spin.valueChanged.connect(self._frame_spin_changed)
        head.addWidget(self.frame_spin)
        self.n_label = QLabel("/ 0")
        head.addWidget(self.n_label)
        self.next_btn = QToolButton(text="\u25b6")
        self.next_btn.setToolTip("Next frame (Right)")
        self.next_btn.clicked.connect(lambda: self.step(1))
        head.addWidget(self.next_btn)
        head.addSpacing(10)
        self.state_label = QLabel("")
        self.state_label.setTextFormat(Qt.TextFormat.RichText)
        head.addWidget(self.state_label, 1)
        outer.addLayout(head)

        split = QSplitter(Qt.Orientation.Horizontal)
        self.canvas = LandmarkCanvas(self)
        split.addWidget(self.canvas)
        side = QWidget()
        sv = QVBoxLayout(side)
        sv.setContentsMargins(4, 0, 0, 0)
        self.next_label = QLabel("")
        self.next_label.setWordWrap(True)
        self.next_label.setTextFormat(Qt.TextFormat.RichText)
        self.next_label.setAlignment(Qt.AlignmentFlag.AlignLeft | Qt.AlignmentFlag.AlignTop)
        # a fixed height: the buttons below must not move when the hint grows a line
        # (a click aimed at a button would land on its neighbour)
        self.next_label.setFixedHeight(4 * self.next_label.fontMetrics().lineSpacing() + 4)
        sv.addWidget(self.next_label)
        self.guide = TemplateGuide(self)
        self.guide.point_clicked.connect(self.set_active_point)
        # a fixed height: it was the column's one stretchable widget, and shrank as the
        # review and result lines below it appeared, moving every button (HD trial)
        self.guide.setFixedHeight(200)
        sv.addWidget(self.guide)

        sv.addWidget(_heading("Start from a suggestion"))
        self.auto_btn = QPushButton("Auto-landmark (68 points)")
        self.auto_btn.setToolTip(
            "Find the face and place the 68 iBUG points with dlib's predictor, then "
            "correct them. Key: A"
        )
        self.auto_btn.clicked.connect(self.auto_landmark)
        sv.addWidget(self.auto_btn)
        self.auto_all_btn = QPushButton("Auto-landmark suggested frames")
        self.auto_all_btn.setToolTip(
            "Place the 68 points on every suggested frame not labelled yet, in one go "
            "(one undo step); then review them with N / PageDown and drag to correct"
        )
        self.auto_all_btn.clicked.connect(lambda: self.auto_landmark_suggested())
        keep = self.auto_all_btn.sizePolicy()
        keep.setRetainSizeWhenHidden(True)  # hidden, it keeps its place: nothing moves
        self.auto_all_btn.setSizePolicy(keep)
        sv.addWidget(self.auto_all_btn)
        self.licence = QLabel("")
        self.licence.setWordWrap(True)
        self.licence.setStyleSheet(f"color: {hint_colour()}; {HINT_FONT}")
        sv.addWidget(self.licence)
        self.fit_btn = QPushButton("Fit from nearest labelled frame")
        self.fit_btn.setToolTip(
            "Build a quick model from the labelled frames and fit it to this frame, starting "
            "from the nearest labelled frame's points (needs 3 other frames labelled "
            "completely). Key: G"
        )
        self.fit_btn.clicked.connect(self.fit_from_nearest)
        sv.addWidget(self.fit_btn)
        self.copy_btn = QPushButton("Copy nearest labelled frame")
        self.copy_btn.setToolTip("Start from the points of the nearest labelled frame. Key: C")
        self.copy_btn.clicked.connect(self.copy_nearest)
        sv.addWidget(self.copy_btn)

        sv.addWidget(_heading("Frames"))
        row = QHBoxLayout()
        self.suggest_btn = QPushButton("Suggest frames\u2026")
        self.suggest_btn.setToolTip("Suggest frames that together cover the clip's appearance")
        self.suggest_btn.clicked.connect(self.suggest_dialog)
        row.addWidget(self.suggest_btn)
        self.clear_btn = QPushButton("Remove labels")
        self.clear_btn.setToolTip("Remove this frame's landmarks (undoable)")
        self.clear_btn.clicked.connect(self.remove_labels)
        row.addWidget(self.clear_btn)
        sv.addLayout(row)
        row = QHBoxLayout()
        self.prev_lab = QPushButton("\u21e4 Previous")
        self.prev_lab.setToolTip("Previous labelled or suggested frame (PageUp)")
        self.prev_lab.clicked.connect(lambda: self.jump(-1))
        self.next_lab = QPushButton("Next \u21e5")
        self.next_lab.setToolTip("Next labelled or suggested frame (PageDown)")
        self.next_lab.clicked.connect(lambda: self.jump(1))
        row.addWidget(self.prev_lab)
        row.addWidget(self.next_lab)
        sv.addLayout(row)
        self.count_label = QLabel("")
        self.count_label.setWordWrap(True)
        self.count_label.setTextFormat(Qt.TextFormat.RichText)
        self.count_label.setAlignment(Qt.AlignmentFlag.AlignLeft | Qt.AlignmentFlag.AlignTop)
        # a fixed height, as the hint's: the review button below must not move
        self.count_label.setFixedHeight(4 * self.count_label.fontMetrics().lineSpacing() + 4)
        sv.addWidget(self.count_label)
        row = QHBoxLayout()
        self.review_btn = QPushButton("Review worst first")
        self.review_btn.setToolTip(
            "Fit an interim model (one that did not see the frame) to each labelled "
            "suggested frame and step through them worst first, each point's line to "
            "where the model puts it. Key: R (Shift+R back)"
        )
        self.review_btn.clicked.connect(self.review_next)
        self.end_review_btn = QToolButton(text="End review")
        self.end_review_btn.clicked.connect(self.end_review)
        self.end_review_btn.setVisible(False)
        row.addWidget(self.review_btn, 1)
        row.addWidget(self.end_review_btn)
        sv.addLayout(row)
        self.review_label = QLabel("")
        self.review_label.setWordWrap(True)
        self.review_label.setTextFormat(Qt.TextFormat.RichText)
        self.review_label.setVisible(False)
        sv.addWidget(self.review_label)
        self.frames_label = QLabel("")
        self.frames_label.setWordWrap(True)
        self.frames_label.setTextFormat(Qt.TextFormat.RichText)
        self.frames_label.setStyleSheet(f"color: {readable((255, 214, 10))};")
        self.frames_label.setVisible(False)
        sv.addWidget(self.frames_label)
        self.result_line = ResultLine()  # the last suggestion / auto-landmark batch
        sv.addWidget(self.result_line)
        row = QHBoxLayout()
        self.mesh_box = QCheckBox("Mesh")
        self.mesh_box.setChecked(True)
        self.mesh_box.toggled.connect(self._toggle_mesh)
        self.names_box = QCheckBox("Numbers")
        self.names_box.toggled.connect(self._toggle_names)
        row.addWidget(self.mesh_box)
        row.addWidget(self.names_box)
        row.addStretch(1)
        self.face_btn = QToolButton(text="Face")
        self.face_btn.setToolTip("Zoom to the face (Z)")
        self.face_btn.clicked.connect(self.zoom_to_face)
        row.addWidget(self.face_btn)
        self.frame_btn = QToolButton(text="Frame")
        self.frame_btn.setToolTip("Show the whole frame (F)")
        self.frame_btn.clicked.connect(self.show_whole_frame)
        row.addWidget(self.frame_btn)
        sv.addLayout(row)
        hint = QLabel(
            "Click: place next point \u00b7 drag a point: move \u00b7 Shift-drag: select "
            "\u00b7 Enter: accept the ring \u00b7 Del: un-place \u00b7 wheel: zoom "
            "\u00b7 Z / F: face / whole frame \u00b7 A: auto-landmark "
            "\u00b7 G / C: fit / copy nearest \u00b7 N: next to label \u00b7 R: review "
            "\u00b7 \u2190 \u2192 PgUp PgDn: frames"
        )
        hint.setWordWrap(True)
        hint.setStyleSheet(f"color: {hint_colour()}; {HINT_FONT}")
        sv.addWidget(hint)
        sv.addStretch(1)
        # one width: the guide's height follows the column's width, and a column that
        # grew with its longest line moved every button below the guide (HD trial)
        side.setFixedWidth(270)
        for b in side.findChildren(QPushButton) + side.findChildren(QToolButton):
            # the keys (A, N, Z, Enter ...) work on the canvas: a click on a button of the
            # side column leaves the keyboard there
            b.clicked.connect(lambda _c=False: self.canvas.setFocus())
        # in a scroll area: taller than the panel, the column scrolls instead of squeezing
        # its widgets (which moved the buttons when a result line appeared)
        column = QScrollArea()
        column.setWidget(side)
        column.setWidgetResizable(True)
        column.setFrameShape(QScrollArea.Shape.NoFrame)
        column.setHorizontalScrollBarPolicy(Qt.ScrollBarPolicy.ScrollBarAlwaysOff)
        column.setFixedWidth(270 + column.verticalScrollBar().sizeHint().width())
        self.side_column = column
        split.addWidget(column)
        split.setStretchFactor(0, 1)
        split.setStretchFactor(1, 0)
        split.setCollapsible(0, False)
        outer.addWidget(split, 1)

        self.strip = FrameStrip(self)
        outer.addWidget(self.strip)

        def key(seq, fn, on=None):
            # frame keys work anywhere in the panel (a line edit or spin box keeps the keys
            # it edits with); point keys only on the canvas, so Enter in the frame box
            # commits the number instead of placing a point
            sc = QShortcut(QKeySequence(seq), on or self)
            sc.setContext(
                Qt.ShortcutContext.WidgetShortcut
                if on is not None
                else Qt.ShortcutContext.WidgetWithChildrenShortcut
            )
            sc.activated.connect(fn)
            return sc

        key(Qt.Key.Key_Left, lambda: self.step(-1))
        key(Qt.Key.Key_Right, lambda: self.step(1))
        key("Shift+Left", lambda: self.step(-10))
        key("Shift+Right", lambda: self.step(10))
        key(Qt.Key.Key_PageUp, lambda: self.jump(-1))
        key(Qt.Key.Key_PageDown, lambda: self.jump(1))
        key(Qt.Key.Key_Home, lambda: self.go_to(0))
        key(Qt.Key.Key_End, lambda: self.go_to(10**9))
        c = self.canvas
        c.setFocusPolicy(Qt.FocusPolicy.StrongFocus)
        key(Qt.Key.Key_Delete, self.unplace_selected, c)
        key(Qt.Key.Key_Backspace, self.unplace_selected, c)
        key(Qt.Key.Key_Return, self.accept_prediction, c)
        key(Qt.Key.Key_Enter, self.accept_prediction, c)
        key("Ctrl+A", self._select_all, c)
        key("Ctrl+Shift+A", self.select_labelled_frames)
        key(Qt.Key.Key_R, self.review_next, c)
        key("Shift+R", lambda: self.review_next(-1), c)
        key(Qt.Key.Key_Escape, self._escape, c)
        key(Qt.Key.Key_F, self.show_whole_frame, c)
        key(Qt.Key.Key_Z, self.zoom_to_face, c)
        key(Qt.Key.Key_A, self.auto_landmark, c)
        key(Qt.Key.Key_G, self.fit_from_nearest, c)
        key(Qt.Key.Key_C, self.copy_nearest, c)
        key(Qt.Key.Key_N, self.next_to_label, c)

    # ------------------------------------------------------------------ reading the document
    def suggested(self, clip_id: str | None = None) -> list[int]:
        """The suggested frames of ``clip_id`` (default the current clip)."""
        cid = clip_id or self.doc.current_clip_id
        return [] if cid is None else list(self.doc.suggested_frames(cid))

    def set_suggested(self, clip_id: str, frames: list[int]) -> None:
        self.doc.set_suggested_frames(clip_id, frames)

    def next_point(self) -> int | None:
        """The point the next click places: the one chosen in the guide, else the first
        point of the frame not placed yet (None when every point is placed)."""
        if self.doc.current_clip_id is None:
            return None
        if self._active is not None:
            return self._active
        pts = self.canvas.frame_points()
        if pts is None:
            return 0
        missing = np.flatnonzero(~np.all(np.isfinite(pts), axis=1))
        return int(missing[0]) if len(missing) else None

    def predicted_next(self) -> np.ndarray | None:
        """Where the next point probably goes (see :func:`predict_point`)."""
        cid, f = self.doc.current_clip_id, self.doc.current_frame
        nxt = self.next_point()
        if cid is None or nxt is None:
            return None
        pts = self.canvas.frame_points()
        if pts is None:
            pts = np.full((self.doc.n_points, 2), np.nan)
        near = nearest_labelled(self.doc, cid, f, complete=False)
        if near is not None:
            ref = np.asarray(self.doc.get_landmarks(cid, near))
            guess = predict_point(pts, nxt, ref)
            if (
                guess is None
                and np.all(np.isfinite(ref[nxt]))
                and (np.isfinite(pts).all(1).sum() < 2)
            ):
                guess = ref[nxt].copy()  # same clip: its position is a good first guess
            if guess is not None:
                return guess
        return predict_point(pts, nxt, self.doc.template.reference_points)

    # ------------------------------------------------------------------ review mode
    def review_frames(self) -> list[int]:
        """What a review covers: the clip's suggested frames that are labelled completely,
        else every completely labelled frame of the clip."""
        cid = self.doc.current_clip_id
        if cid is None:
            return []
        sug = [f for f in self.suggested() if self.doc.is_complete(cid, f)]
        return sug or [f for f in self.doc.labelled_frames(cid) if self.doc.is_complete(cid, f)]

    def start_review(self):
        """Fit interim models to the frames to review (a job); review mode starts on the
        worst frame when it is done. Returns the Job (None when there is too little)."""
        cid = self.doc.current_clip_id
        if cid is None or "review" in self._busy:
            return None
        frames = self.review_frames()
        clip = self.doc.clip(cid)
        items = training_frames(self.doc, person=clip.person or None)
        if len(items) < 4 or not frames:
            self.ctx.status("Label 4 or more frames completely first; then review them")
            return None
        self._busy.add("review")
        self._update_actions()

        def done(result):
            if self.doc.current_clip_id != cid:
                return
            self.review, self._review_clip = list(result), cid
            worst = result[0] if result else None
            msg = f"Reviewing {len(result)} frames, worst first"
            if worst is not None:
                msg += (
                    f": frame {worst.frame}, point {worst.worst} "
                    f"{float(np.nanmax(worst.error)):.1f} px off the interim model's fit"
                )
                self.go_to(worst.frame)
                if not self._follow_face:  # the lines are a few pixels: see them
                    self.zoom_to_face()
            self.result_line.show_result(msg + ". R: next, Shift+R: back.")
            self._update_review()
            self.focus_canvas()

        def ended(_job):
            self._busy.discard("review")
            self._update_actions()

        return self.ctx.jobs.start(
            "Review labelled frames",
            review_frames_job,
            items=items,
            frames=[(cid, f) for f in frames],
            template=self.doc.template,
            on_done=done,
            on_error=lambda e: self.ctx.report_error("The review could not be made", e),
            on_end=ended,
        )

    def review_of_frame(self, frame: int | None = None) -> FrameReview | None:
        """The review of the current frame (or ``frame``), None outside review mode."""
        if self.review is None or self._review_clip != self.doc.current_clip_id:
            return None
        f = self.doc.current_frame if frame is None else int(frame)
        return next((r for r in self.review if r.frame == f), None)

    def review_next(self, step: int = 1) -> None:
        """In review mode, to the next (``step`` 1) or previous (-1) frame of the order
        (worst first); outside it, start the review."""
        if self.review is None or self._review_clip != self.doc.current_clip_id:
            self.start_review()
            return
        order = [r.frame for r in self.review]
        if not order:
            return
        f = self.doc.current_frame
        k = order.index(f) + step if f in order else (0 if step > 0 else len(order) - 1)
        if not 0 <= k < len(order):
            self.ctx.status("The end of the review: R starts at the worst frame again")
            k %= len(order)
        self.go_to(order[k])

    def end_review(self) -> None:
        self.review, self._review_clip = None, None
        self._update_review()
        self.canvas.redraw()

    def _update_review(self) -> None:
        on = self.review is not None and self._review_clip == self.doc.current_clip_id
        self.end_review_btn.setVisible(on)
        self.review_btn.setText("Next worst (R)" if on else "Review worst first")
        rev = self.review_of_frame() if on else None
        if not on:
            self.review_label.setVisible(False)
            return
        order = [r.frame for r in self.review]
        if rev is None:
            text = f"Review of {len(order)} frames: R goes to the worst"
        else:
            pts = self.doc.get_landmarks(self.doc.current_clip_id, rev.frame)
            err = np.linalg.norm(np.asarray(pts) - rev.fitted, axis=1)
            i = int(np.nanargmax(err))
            name = pretty_name(self.doc.template.point_names[i])
            text = (
                f"Review {order.index(rev.frame) + 1} of {len(order)}: worst point "
                f"<b>{i} \u00b7 {name}</b>, {err[i]:.1f} px off the fit (orange lines: "
                f"label to fit); mean {np.nanmean(err):.1f} px"
            )
        self.review_label.setText(text)
        self.review_label.setVisible(True)

    # ------------------------------------------------------------------ frames selected
    def selected_frames(self) -> list[int]:
        """The frames selected in the strip (with the current one, when any are): a point
        dragged on the canvas moves by the same amount on each of them, one undo step."""
        if not self._frames:
            return []
        return sorted(self._frames | {self.doc.current_frame})

    def select_frames(self, frames) -> None:
        """Select these frames of the current clip in the strip (``[]``: none)."""
        clip = self.doc.current_clip
        n = clip.n_frames if clip is not None else 0
        self._frames = {int(f) for f in frames if 0 <= int(f) and (not n or int(f) < n)}
        self.strip.update()
        self._update_frame_selection_label()

    def toggle_frame_selected(self, frame: int) -> None:
        cur = set(self.selected_frames()) or {self.doc.current_frame}
        cur ^= {int(frame)}
        self.select_frames(cur)

    def select_frame_range(self, a: int, b: int) -> None:
        lo, hi = sorted((int(a), int(b)))
        self.select_frames(set(self._frames) | set(range(lo, hi + 1)))

    def select_labelled_frames(self) -> None:
        """Select every labelled frame of the clip (Ctrl+Shift+A): to shift a point on all
        of them at once (e.g. the auto-landmarker's chin above a beard)."""
        cid = self.doc.current_clip_id
        if cid is not None:
            self.select_frames(self.doc.labelled_frames(cid))
            n = len(self.selected_frames())
            self.ctx.status(
                f"{n} frames selected: a point dragged now moves on all of them (one undo "
                "step); a click in the strip ends it"
            )

    def _update_frame_selection_label(self) -> None:
        n = len(self.selected_frames())
        self.frames_label.setText(
            f"<b>{n} frames selected</b>: a drag moves the point on each (click the strip to end)"
            if n > 1
            else ""
        )
        self.frames_label.setVisible(n > 1)

    # ------------------------------------------------------------------ actions
    def go_to(self, frame: int) -> None:
        if self.doc.current_clip_id is not None:
            self.doc.set_current_frame(int(frame))

    def step(self, delta: int) -> None:
        self.go_to(max(0, self.doc.current_frame + int(delta)))

    def to_label(self) -> list[int]:
        """The suggested frames of the current clip not completely labelled yet."""
        cid = self.doc.current_clip_id
        if cid is None:
            return []
        return [f for f in self.suggested() if not self.doc.is_complete(cid, f)]

    def next_to_label(self) -> None:
        """To the next suggested frame still to label (after the current one, wrapping
        round); says so when there is none."""
        todo = self.to_label()
        if not todo:
            if self.doc.current_clip_id is not None:
                self.ctx.status(
                    "Every suggested frame is labelled"
                    if self.suggested()
                    else "No suggested frames: Suggest frames\u2026 picks some"
                )
            return
        f = self.doc.current_frame
        later = [t for t in todo if t > f]
        self.go_to(later[0] if later else todo[0])

    def zoom_to_face(self) -> None:
        """Zoom the canvas to the face: this frame's points, else the nearest labelled
        frame's, else the clip's labelled region; the whole frame when there are none."""
        cid, f = self.doc.current_clip_id, self.doc.current_frame
        if cid is None:
            return
        pts = self.doc.get_landmarks(cid, f)
        if pts is None or np.isfinite(pts).all(1).sum() < 2:
            near = nearest_labelled(self.doc, cid, f, complete=False)
            pts = None if near is None else self.doc.get_landmarks(cid, near)
        region = None
        if pts is not None:
            p = np.asarray(pts)
            p = p[np.isfinite(p).all(1)]
            if len(p) >= 2:
                lo, hi = p.min(0), p.max(0)
                m = 0.3 * float((hi - lo).max())  # room for the next frame's head motion
                region = (lo[0] - m, lo[1] - m, hi[0] + m, hi[1] + m)
        if region is None:
            region = self.face_region(cid)
        if region is None:
            self.canvas.fit()
            return
        x0, y0, x1, y1 = region
        self._follow_face = True
        self.canvas.view.setRange(QRectF(x0, y0, x1 - x0, y1 - y0), padding=0)
        self._remember_zoom()

    def show_whole_frame(self) -> None:
        """Show the whole frame (and stop following the face)."""
        self._follow_face = False
        self.canvas.fit()
        self._remember_zoom()

    def focus_canvas(self) -> None:
        """Give the keyboard to the canvas (when the panel is shown and no dialog is
        open), so the frame and point keys work without a click on the image."""
        if not self.isVisible() or QApplication.activeModalWidget() is not None:
            return
        win = self.window()
        if QApplication.activeWindow() is None and win is not None:
            win.activateWindow()
        self.canvas.setFocus(Qt.FocusReason.OtherFocusReason)

    def _on_manual_zoom(self, *_args) -> None:
        self._follow_face = False  # the wheel or a pan: the user's view now
        self._remember_zoom()

    def jump(self, direction: int) -> None:
        """To the previous (-1) / next (+1) labelled or suggested frame."""
        cid = self.doc.current_clip_id
        if cid is None:
            return
        marks = sorted(set(self.doc.labelled_frames(cid)) | set(self.suggested()))
        f = self.doc.current_frame
        cand = [m for m in marks if (m > f if direction > 0 else m < f)]
        if cand:
            self.go_to(cand[0] if direction > 0 else cand[-1])

    def set_active_point(self, index: int | None) -> None:
        self._active = index
        self._refresh_points()

    def place_next(self, xy) -> bool:
        """Place the next point at ``xy``; False when every point is placed already."""
        cid, f = self.doc.current_clip_id, self.doc.current_frame
        nxt = self.next_point()
        if cid is None or nxt is None:
            return False
        self._active = None
        self.doc.set_point(cid, f, nxt, np.asarray(xy, float))
        return True

    def accept_prediction(self) -> None:
        g = self.predicted_next()
        if g is not None:
            self.place_next(g)

    def unplace_selected(self) -> None:
        cid, f = self.doc.current_clip_id, self.doc.current_frame
        pts = self.canvas.frame_points()
        sel = self.doc.selection
        if cid is None or pts is None or not sel:
            return
        new = np.array(pts)
        new[list(sel)] = np.nan
        cmd = SetLandmarks(cid, f, new)
        cmd.text = f"Remove point {sel[0]}" if len(sel) == 1 else f"Remove {len(sel)} points"
        self.doc.clear_selection()
        self.doc.push(cmd)

    def _escape(self) -> None:
        """Esc: no points and no frames selected."""
        self.doc.clear_selection()
        self.select_frames([])

    def _select_all(self) -> None:
        pts = self.canvas.frame_points()
        if pts is not None:
            self.doc.set_selection(np.flatnonzero(np.all(np.isfinite(pts), 1)).tolist())

    def remove_labels(self) -> None:
        cid, f = self.doc.current_clip_id, self.doc.current_frame
        if cid is not None and self.doc.is_labelled(cid, f):
            self.doc.clear_selection()
            self.doc.remove_labelled_frame(cid, f)
            self.ctx.status(f"Removed the labels of frame {f} (Edit > Undo brings them back)")

    def _set_suggestion(self, cid: str, f: int, points: np.ndarray, text: str) -> None:
        cmd = SetLandmarks(cid, f, points)
        cmd.text = text
        self.doc.push(cmd)

    def copy_nearest(self) -> None:
        cid, f = self.doc.current_clip_id, self.doc.current_frame
        if cid is None:
            return
        near = nearest_labelled(self.doc, cid, f, complete=False)
        if near is None:
            self.ctx.status("No labelled frame to copy from yet")
            return
        self._set_suggestion(
            cid, f, self.doc.get_landmarks(cid, near), f"Copy landmarks from frame {near}"
        )
        self.ctx.status(f"Copied the points of frame {near}; drag them into place")

    def current_image(self) -> np.ndarray | None:
        cid = self.doc.current_clip_id
        if cid is None:
            return None
        return self.ctx.video(cid).read(self.doc.current_frame)

    def auto_landmark(self) -> None:
        from studio.pipeline import autolandmark

        cid, f = self.doc.current_clip_id, self.doc.current_frame
        if cid is None or "auto" in self._busy:
            return
        if not (autolandmark.available() and autolandmark.suits_template(self.doc.template)):
            self.ctx.status("Auto-landmarking needs dlib and the iBUG-68 template")
            return
        try:
            image = self.current_image()
        except StudioError as e:
            self.ctx.report_error("Cannot read the frame", e)
            return
        self._busy.add("auto")
        self._update_actions()

        def done(faces):
            if not faces:
                self.ctx.status(f"No face found in frame {f}; place the points by hand")
                return
            self._set_suggestion(cid, f, faces[0], f"Auto-landmark frame {f}")
            self.ctx.status(
                f"Placed 68 points on frame {f}: drag any that are off (Z zooms to the "
                "face); N goes to the next frame to label. " + autolandmark.LICENCE_NOTE,
                15000,
            )

        def ended(_job):
            self._busy.discard("auto")
            self._update_actions()

        self.ctx.jobs.start(
            "Auto-landmark",
            _autolandmark_job,
            image=image,
            on_done=done,
            on_error=lambda exc: self.ctx.report_error("Auto-landmarking failed", exc),
            on_end=ended,
        )

    def fit_from_nearest(self) -> None:
        cid, f = self.doc.current_clip_id, self.doc.current_frame
        if cid is None or "fit" in self._busy:
            return
        clip = self.doc.clip(cid)
        items = [
            it for it in training_frames(self.doc, person=clip.person or None) if it[:2] != (cid, f)
        ]
        if len(items) < 3:
            self.ctx.status("Label 3 frames completely first; then the fit can suggest the rest")
            return
        near = nearest_labelled(self.doc, cid, f)
        if near is None:
            self.ctx.status("No completely labelled frame in this clip to start from")
            return
        try:
            image = self.current_image()
        except StudioError as e:
            self.ctx.report_error("Cannot read the frame", e)
            return
        init = np.asarray(self.doc.get_landmarks(cid, near))
        key = (
            self.doc.template.fingerprint(),
            tuple((c, fr, hash(p.tobytes())) for c, fr, _, p in items),
        )
        self._busy.add("fit")
        self._update_actions()

        def done(result):
            model, fit = result
            self._interim = {key: model}
            if not np.all(np.isfinite(fit.points)):
                self.ctx.status("The fit failed; place the points by hand or copy them")
                return
            self._set_suggestion(cid, f, fit.points, f"Fit frame {f} from frame {near}")
            quality = "" if fit.converged else " (not converged: check it carefully)"
            self.ctx.status(f"Fitted frame {f} from frame {near}{quality}; correct as needed")

        def ended(_job):
            self._busy.discard("fit")
            self._update_actions()

        self.ctx.jobs.start(
            "Fit from nearest labelled frame",
            _fit_job,
            items=items,
            template=self.doc.template,
            image=image,
            init=init,
            cache=dict(self._interim),
            key=key,
            on_done=done,
            on_error=lambda e: self.ctx.report_error(
                "Fitting from the nearest labelled frame failed", e
            ),
            on_end=ended,
        )

    def can_auto_landmark(self) -> bool:
        """Whether the 68-point predictor is installed and fits the template."""
        from studio.pipeline import autolandmark

        return autolandmark.suits_template(self.doc.template) and autolandmark.available()

    def suggest_dialog(self) -> None:
        cid = self.doc.current_clip_id
        if cid is None:
            return
        labelled = self.doc.labelled_frames(cid)
        dlg = SuggestDialog(
            self, max(3, 20 - len(labelled)), bool(labelled), self.can_auto_landmark()
        )
        if dlg.exec() != QDialog.DialogCode.Accepted:
            return
        self.suggest_frames(
            dlg.n.value(),
            dlg.method.currentData(),
            dlg.face.isChecked(),
            then_auto=dlg.auto.isChecked() and self.can_auto_landmark(),
        )

    def face_region(self, clip_id: str) -> tuple[float, float, float, float] | None:
        """Bounding box of every labelled point of a clip, with a margin."""
        pts = [
            np.asarray(self.doc.get_landmarks(clip_id, f))
            for f in self.doc.labelled_frames(clip_id)
        ]
        if not pts:
            return None
        allp = np.vstack(pts)
        allp = allp[np.all(np.isfinite(allp), 1)]
        if len(allp) < 2:
            return None
        lo, hi = allp.min(0), allp.max(0)
        m = 0.15 * (hi - lo).max()
        return (lo[0] - m, lo[1] - m, hi[0] + m, hi[1] + m)

    def suggest_frames(
        self, n: int, method: str = "kmeans", face_only: bool = True, then_auto: bool = False
    ):
        """Start the suggestion job; returns the Job (its result lands in the strip).

        ``face_only`` compares the face region only: where the labelled points are, or
        before any frame is labelled, where the face detector finds the face. With
        ``then_auto`` the suggested frames are auto-landmarked when the job is done."""
        cid = self.doc.current_clip_id
        if cid is None:
            return None
        labelled = self.doc.labelled_frames(cid)
        region = self.face_region(cid) if face_only else None

        def done(frames):
            if cid not in self.doc.clip_ids:
                return  # the clip was removed meanwhile
            n_frames = self.doc.clip(cid).n_frames
            frames = [f for f in frames if not n_frames or f < n_frames]
            self.set_suggested(cid, frames)
            todo = [fr for fr in frames if not self.doc.is_labelled(cid, fr)]
            if todo and self.doc.current_clip_id == cid:
                self.go_to(todo[0])
            self.result_line.show_result(
                f"Suggested {len(frames)} frames ({len(todo)} to label), blue in the strip."
            )
            if then_auto and todo and self.can_auto_landmark():
                self.auto_landmark_suggested(cid)
                return
            self.ctx.status(
                f"Suggested {len(frames)} frames (blue in the strip). "
                + (
                    "Auto-landmark suggested frames places their points in one go; "
                    if self.can_auto_landmark()
                    else ""
                )
                + "N goes to the next one to label.",
                15000,
            )

        return self.ctx.jobs.start(
            "Suggest frames",
            _suggest_job,
            path=self.doc.clip(cid).path,
            n=int(n),
            labelled_frames=labelled,
            region=region,
            find_face=face_only and region is None,
            method=method,
            on_done=done,
            on_error=lambda e: self.ctx.report_error("Suggesting frames failed", e),
        )

    def auto_landmark_suggested(self, clip_id: str | None = None):
        """Auto-landmark every suggested frame of the clip that is not labelled yet, on a
        worker thread (progress in the status bar; Cancel keeps the frames done so far),
        as one undo step. Returns the Job, or None when there is nothing to do."""
        cid = clip_id or self.doc.current_clip_id
        if cid is None or "auto" in self._busy:
            return None
        if not self.can_auto_landmark():
            self.ctx.status("Auto-landmarking needs dlib and the iBUG-68 template")
            return None
        frames = [f for f in self.suggested(cid) if not self.doc.is_labelled(cid, f)]
        if not frames:
            self.ctx.status("Every suggested frame is labelled already")
            return None
        self._busy.add("auto")
        self._update_actions()

        def apply(result):
            found, no_face, stopped = result
            # frames labelled by hand meanwhile are kept (replace=False)
            if found:
                n = len(found)
                self.doc.import_landmarks(
                    cid,
                    found,
                    replace=False,
                    text=f"Auto-landmark {n} suggested frame{'s' if n != 1 else ''}",
                )
            msg = f"Placed 68 points on {len(found)} of {len(frames)} suggested frames"
            if stopped:
                msg += " (cancelled: the rest are still to do)"
            if no_face:
                shown = ", ".join(str(f) for f in no_face[:6])
                msg += (
                    f"; no face found in frame{'s' if len(no_face) != 1 else ''} {shown}"
                    + ("\u2026" if len(no_face) > 6 else "")
                    + " (label by hand, or G fits from the labelled frames)"
                )
            msg += ". Review each (PageDown) and drag the points that are off."
            self.ctx.status(msg, 30000)
            self.result_line.show_result(msg, ok=not stopped)
            if self.doc.current_clip_id == cid and found:
                if self.doc.current_frame not in found and not self.doc.is_labelled(
                    cid, self.doc.current_frame
                ):
                    self.go_to(min(found))
                if self.canvas.is_whole_frame():
                    self.zoom_to_face()

        def ended(job):
            self._busy.discard("auto")
            if job.cancel_requested and job.result is not None:
                apply(job.result)  # stopped early: keep the frames done
            elif job.cancel_requested:
                self.ctx.status("Auto-landmarking cancelled")
            self._update_actions()
            # the review starts now (PageDown, N, drags): the keys go to the canvas, not to
            # the button that was disabled meanwhile or the status bar's Cancel
            self.focus_canvas()

        return self.ctx.jobs.start(
            "Auto-landmark suggested frames",
            autolandmark_frames,
            path=self.doc.clip(cid).path,
            frames=frames,
            on_done=apply,
            on_error=lambda exc: self.ctx.report_error("Auto-landmarking failed", exc),
            on_end=ended,
        )

    # import / export (the File menu calls these)
    def import_landmarks_dialog(self) -> None:
        cid = self.doc.current_clip_id
        if cid is None:
            self.ctx.status("Import a video first: landmarks belong to a clip's frames")
            return
        folder = QFileDialog.getExistingDirectory(
            self, f"Import landmarks into clip {cid} (a folder of .pts / .ljson files)"
        )
        if folder:
            try:
                frames = import_landmark_files(self.doc, cid, folder)
            except StudioError as e:
                self.ctx.report_error("Cannot import the landmarks", e)
                return
            self.ctx.status(f"Imported {len(frames)} labelled frames into {cid}")

    def export_landmarks_dialog(self) -> None:
        cid = self.doc.current_clip_id
        if cid is None or not self.doc.labelled_frames(cid):
            self.ctx.status("No labelled frames to export in this clip")
            return
        folder = QFileDialog.getExistingDirectory(self, f"Export the landmarks of clip {cid}")
        if not folder:
            return
        fmt, ok = _choose(self, "Export landmarks", "Format:", ["iBUG .pts", "menpo .ljson"])
        if not ok:
            return
        ext = ".pts" if fmt.endswith(".pts") else ".ljson"
        with_images = (
            QMessageBox.question(
                self,
                "Export landmarks",
                "Also write each labelled frame as a .png beside its landmark file?\n"
                "(menpo and other tools read such labelled-image folders)",
            )
            == QMessageBox.StandardButton.Yes
        )
        path = self.doc.clip(cid).path
        try:
            written = export_landmark_files(
                self.doc,
                cid,
                folder,
                ext,
                (lambda f: _read_frame(path, f)) if with_images else None,
            )
        except StudioError as e:
            self.ctx.report_error("Cannot export the landmarks", e)
            return
        self.ctx.status(f"Wrote {len(written)} files to {folder}")

    # ------------------------------------------------------------------ widget -> document
    def _clip_box_changed(self, index: int) -> None:
        cid = self.clip_box.itemData(index)
        if cid is not None and cid != self.doc.current_clip_id:
            self.doc.set_current_clip(cid)

    def _person_edited(self) -> None:
        cid = self.doc.current_clip_id
        if cid is None:
            return
        text = self.person.text().strip()
        if text != self.doc.clip(cid).person:
            self.doc.update_clip(cid, person=text)

    def _frame_spin_changed(self, value: int) -> None:
        if self.doc.current_clip_id is not None and value != self.doc.current_frame:
            self.doc.set_current_frame(value)

    def _toggle_mesh(self, on: bool) -> None:
        self.canvas.show_mesh = on
        self.canvas.redraw()

    def _toggle_names(self, on: bool) -> None:
        self.canvas.show_names = on
        self.canvas.redraw()

    # ------------------------------------------------------------------ document -> widget
    def _reload_clips(self) -> None:
        self.clip_box.blockSignals(True)
        self.clip_box.clear()
        for c in self.doc.clips:
            self.clip_box.addItem(f"{c.id}" + (f"  ({c.person})" if c.person else ""), c.id)
        i = self.clip_box.findData(self.doc.current_clip_id)
        self.clip_box.setCurrentIndex(i)
        self.clip_box.blockSignals(False)

    def _on_template_changed(self, _ev) -> None:
        self._active = None
        self._interim.clear()
        self._refresh_points()
        self._update_actions()

    def _on_clips_changed(self, ev) -> None:
        self._reload_clips()
        if ev.clip_id == self.doc.current_clip_id:
            self._update_header()
            if ev.action == "changed":
                self._load_image()
                self._start_thumbnails()

    def _on_landmarks_changed(self, ev) -> None:
        if ev.clip_id == self.doc.current_clip_id:
            if ev.frame_index == self.doc.current_frame:
                self._refresh_points()
                if self.review is not None:
                    self._update_review()
            self.strip.update()
            self._update_state()
            self._update_actions()

    def _on_labelled_frames_changed(self, ev) -> None:
        if ev.clip_id == self.doc.current_clip_id:
            self.strip.update()
            self._update_state()
            self._update_actions()
            self._update_next_label()

    def _on_current_clip_changed(self, _ev) -> None:
        self._reload_clips()
        self._active = None
        self._frames = set()
        if hasattr(self, "frames_label"):
            self._update_frame_selection_label()
        self._update_header()
        self.strip.thumbs = []
        self._start_thumbnails()
        self._on_current_frame_changed(None)

    def _on_current_frame_changed(self, _ev) -> None:
        self._active = None
        if _ev is not None and self.canvas._drag is None and self.doc.selection:
            # a selection belongs to the frame it was made on: kept, the last dragged
            # point showed red on every other frame (and Delete would un-place it there)
            self.doc.clear_selection()
        self.frame_spin.blockSignals(True)
        self.frame_spin.setValue(self.doc.current_frame)
        self.frame_spin.blockSignals(False)
        self._load_image()
        if self._follow_face:
            self.zoom_to_face()
        self._update_actions()
        self._refresh_points()
        self.strip.update()
        self._update_state()
        self._update_review()

    def _on_selection_changed(self, _ev) -> None:
        self._refresh_points()

    def _on_models_changed(self, _ev) -> None:
        self._update_state()  # (the next step it suggests)

    def _on_suggested_frames_changed(self, ev) -> None:
        if ev.clip_id == self.doc.current_clip_id:
            self.strip.update()
            self._update_state()
            self._update_actions()
            self._update_next_label()

    # ------------------------------------------------------------------ redraw helpers
    def _update_header(self) -> None:
        clip = self.doc.current_clip
        has = clip is not None
        for w in (self.person, self.frame_spin, self.prev_btn, self.next_btn, self.suggest_btn):
            w.setEnabled(has)
        self.person.blockSignals(True)
        self.person.setText(clip.person if has else "")
        self.person.blockSignals(False)
        n = clip.n_frames if has else 0
        self.frame_spin.blockSignals(True)
        self.frame_spin.setRange(0, max(0, n - 1) if n else 10**9)
        self.frame_spin.setValue(self.doc.current_frame)
        self.frame_spin.blockSignals(False)
        # "of N", as the status bar says it: frames 0 to N-1 (the CLI's and the CSV's
        # 0-based frame numbers)
        self.n_label.setText(f"of {n}" if n else "")
        self.n_label.setToolTip(f"frames 0 to {n - 1}" if n else "")

    def _load_image(self) -> None:
        cid = self.doc.current_clip_id
        if cid is None:
            self.canvas.set_image(None, "Import a video (File > Import Video\u2026) to start")
            return
        try:
            img = self.current_image()
        except (StudioError, IndexError, OSError) as e:
            self.canvas.set_image(None, f"Cannot show this frame:\n{e}")
            return
        self.canvas.set_image(img)

    def _refresh_points(self) -> None:
        self.canvas.redraw()
        self.guide.update()
        self._update_next_label()

    def _update_next_label(self) -> None:
        nxt = self.next_point()
        cid = self.doc.current_clip_id
        if cid is None:
            self.next_label.setText("")
            return
        if nxt is None:
            more = (
                " N: the next frame to label." if self.to_label() else " PageDown: the next frame."
            )
            self.next_label.setText(
                f"<b>All points placed.</b><br><span style='color:{hint_colour()}'>Drag any point "
                f"that is off (Z zooms to the face).{more}</span>"
            )
            return
        name = pretty_name(self.doc.template.point_names[nxt])
        col = readable(C_NEXT)
        grey = hint_colour()
        if not self.doc.labelled_frames(cid) and not self.suggested():
            auto = " and places their points" if self.can_auto_landmark() else ""
            self.next_label.setText(
                f"<b>Start:</b> <i>Suggest frames\u2026</i> (below) picks the frames to "
                f"label{auto}.<br><span style='color:{grey}'>Or click to place point "
                f"<b style='color:{col}'>{nxt} \u00b7 {name}</b>.</span>"
            )
            return
        how = "Click (or Enter for the ring)" if self.predicted_next() is not None else "Click"
        tip = ""
        if not self.doc.is_labelled(cid, self.doc.current_frame):
            auto = self.auto_btn.isEnabled() and self.auto_btn.isVisible()
            fit = self.fit_btn.isEnabled()
            if auto and fit:
                tip = "<br>Or place them all: <i>Auto-landmark</i> (A) or <i>Fit</i> (G)."
            elif fit:
                tip = "<br>Or let <i>Fit from nearest labelled frame</i> (G) place them all."
            elif auto:
                tip = "<br>Or let <i>Auto-landmark</i> (A) place them all."
        self.next_label.setText(
            f"Next point: <b style='color:{col}'>{nxt} \u00b7 {name}</b><br>"
            f"<span style='color:{grey}'>{how} to place it.{tip}</span>"
        )

    def _update_state(self) -> None:
        cid = self.doc.current_clip_id
        if cid is None:
            self.state_label.setText("")
            self.count_label.setText("")
            return
        f = self.doc.current_frame
        pts = self.doc.get_landmarks(cid, f)
        n = self.doc.n_points
        if pts is None:
            hint = "suggested: " if f in self.suggested() else ""
            state = f"<span style='color:{hint_colour()}'>{hint}not labelled</span>"
        else:
            k = int(np.all(np.isfinite(pts), 1).sum())
            col = readable(C_COMPLETE if k == n else C_PARTIAL)
            state = f"<span style='color:{col}'>labelled {k}/{n} points</span>"
        self.state_label.setText(state)
        lab = self.doc.labelled_frames(cid)
        complete = sum(self.doc.is_complete(cid, x) for x in lab)
        todo = self.to_label()
        text = f"{complete} frame{'s' if complete != 1 else ''} labelled" + (
            f", {len(lab) - complete} partly" if len(lab) > complete else ""
        )
        if todo:
            text += f"; {len(todo)} suggested still to do (N goes to the next)"
        person = self.doc.clip(cid).person
        has_model = any(m.person == person for m in self.doc.models.values())
        if complete < 3:
            text += ". A model needs 3 or more (15-30 is typical)."
        elif not todo and has_model:
            text += (
                ". <b>Next:</b> <i>Track clip</i> in the Tracking panel (after changing "
                "labels, build the model again)."
            )
        elif not todo:
            text += ". <b>Next:</b> <i>Build model</i> in the Model panel."
        self.count_label.setText(text)

    def _update_actions(self) -> None:
        from studio.pipeline import autolandmark

        cid, f = self.doc.current_clip_id, self.doc.current_frame
        has = cid is not None
        suits = autolandmark.suits_template(self.doc.template)
        avail = suits and autolandmark.available()
        self.auto_btn.setVisible(suits)
        self.licence.setVisible(suits)
        self.auto_btn.setEnabled(has and avail and "auto" not in self._busy)
        n_todo = len([x for x in self.suggested() if not self.doc.is_labelled(cid, x)])
        self.auto_all_btn.setVisible(suits and bool(self.suggested()))
        self.auto_all_btn.setEnabled(has and avail and n_todo > 0 and "auto" not in self._busy)
        self.auto_all_btn.setText(
            f"Auto-landmark {n_todo} suggested frame{'s' if n_todo != 1 else ''}"
            if n_todo
            else "Auto-landmark suggested frames"
        )
        self.licence.setText(
            autolandmark.LICENCE_NOTE
            if avail
            else "Install dlib-bin and face-recognition-models for the 68-point predictor."
        )
        n_train = 0
        if has:
            clip = self.doc.clip(cid)
            n_train = len(
                [
                    it
                    for it in training_frames(self.doc, person=clip.person or None)
                    if it[:2] != (cid, f)
                ]
            )
        near = nearest_labelled(self.doc, cid, f) if has else None
        self.fit_btn.setEnabled(
            has and n_train >= 3 and near is not None and "fit" not in self._busy
        )
        # (short: the side column is narrow; the count is of the *other* complete frames)
        self.fit_btn.setText(
            "Fit from nearest labelled frame"
            if n_train >= 3 or not has
            else f"Fit from nearest ({n_train} of 3 frames)"
        )
        self.copy_btn.setEnabled(
            has and nearest_labelled(self.doc, cid, f, complete=False) is not None
        )
        self.clear_btn.setEnabled(has and self.doc.is_labelled(cid, f))
        self.review_btn.setEnabled(has and "review" not in self._busy and n_train >= 3)
        start = has and not self.doc.labelled_frames(cid) and not self.suggested()
        self.suggest_btn.setStyleSheet(
            "QPushButton { font-weight: bold; border: 2px solid #3a8ee6; border-radius: 3px;"
            " padding: 3px; }"
            if start
            else ""
        )
        self.prev_lab.setEnabled(has)
        self.next_lab.setEnabled(has)

    def _start_thumbnails(self) -> None:
        cid = self.doc.current_clip_id
        if cid is None:
            return
        path = self.doc.clip(cid).path

        def done(result):
            if self.doc.current_clip_id == cid:
                self.strip.set_thumbnails(*result)

        self._thumb_job = self.ctx.jobs.start(
            "Thumbnails",
            _thumbnail_job,
            path=path,
            n=48,
            on_done=done,
            on_error=lambda e: self.ctx.status(f"No thumbnails for {cid}: {e}"),
        )

    def showEvent(self, ev) -> None:  # noqa: N802
        super().showEvent(ev)
        QTimer.singleShot(0, self._reframe)

    def _reframe(self) -> None:
        """Frame the canvas again once it has its size: the zoom the session was left
        with (face, a region), else the whole frame."""
        saved = self.doc.panel_state(self.title)
        if saved.get("clip") == self.doc.current_clip_id and (
            saved.get("follow_face") or saved.get("rect")
        ):
            self._restore_zoom(saved)
        else:
            self.canvas.fit()


def _heading(text: str) -> QLabel:
    lab = QLabel(text)
    lab.setStyleSheet("font-weight: bold; margin-top: 6px;")
    return lab


def _choose(parent, title, label, items) -> tuple[str, bool]:
    from PySide6.QtWidgets import QInputDialog

    return QInputDialog.getItem(parent, title, label, items, 0, False)


__all__ = [
    "FrameStrip",
    "LabellingPanel",
    "LandmarkCanvas",
    "TemplateGuide",
    "export_landmark_files",
    "import_landmark_files",
    "landmark_file_frame",
    "nearest_labelled",
    "predict_point",
    "pretty_name",
    "read_landmark_files",
    "training_frames",
]
