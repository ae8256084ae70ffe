"""The document: the one model-and-session object every view shares.

A :class:`Document` holds everything a session is about — the template, the clips and
people, the labelled frames, the models, the tracks, the manipulation settings — plus the
view state (current clip, frame, model and the selected points). Views read it through
properties, subscribe to its events and redraw in ``_on_<thing>_changed``; they never keep
their own copy and never mutate it except through its methods.

* Methods that change the session (``move_point``, ``set_manipulation``, ``add_clip`` ...)
  go through the undo stack and mark the document dirty.
* Methods that change the view state (``set_current_frame``, ``set_selection`` ...) are
  not undoable and do not mark the document dirty (the view state is still saved).

Arrays handed out (landmarks, tracks, per-mode gains) are read-only: state changes only
by replacing them, which is also what lets an autosave snapshot share them without copies.

Events (listeners get one :class:`~studio.document.events.Event`; its info as attributes)

==========================  ===========================================================
``template_changed``        (no info)
``clips_changed``           ``clip_id``, ``action`` ("added", "removed", "changed")
``landmarks_changed``       ``clip_id``, ``frame_index``
``labelled_frames_changed`` ``clip_id`` (a frame was added or removed)
``models_changed``          ``name``, ``action`` ("added", "removed")
``model_loaded``            ``name``
``tracks_changed``          ``clip_id``
``manipulation_changed``    ``field`` (one emission per changed field)
``current_clip_changed``    ``clip_id``
``current_frame_changed``   ``clip_id``, ``frame_index``
``current_model_changed``   ``name``
``selection_changed``       ``selection`` (tuple of point indices)
``dirty_changed``           ``dirty``
``history_changed``         (can_undo / undo_text ... may have changed)
``path_changed``            ``path``
``suggested_frames_changed`` ``clip_id``
``panel_state_changed``     ``panel`` (a panel's saved view state, e.g. the export form)
==========================  ===========================================================

The people are derived (:attr:`Document.people`): the persons named by clips and models;
``clips_changed`` and ``models_changed`` cover changes to them.
"""

from __future__ import annotations

import contextlib
import dataclasses
import os
import re
from collections.abc import Callable, Hashable, Iterable, Iterator, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from types import MappingProxyType
from typing import Any

import numpy as np

from studio.core import manipulate as core_manipulate
from studio.core.manipulate import finite_float
from studio.core.template import Template, load_template
from studio.document import commands as cmds
from studio.document.events import EventEmitter, values_equal
from studio.errors import TemplateError

ModelLoader = Callable[[Path], Any]
"""Loads a model file: ``loader(path) -> model object`` (registered by higher layers)."""

_registered_loader: ModelLoader | None = None


def register_model_loader(loader: ModelLoader | None) -> None:
    """Register the function :meth:`Document.load_model` uses when a document has none of
    its own. The model module registers itself; the document never imports it."""
    global _registered_loader
    _registered_loader = loader


def _readonly(a: Any, dtype: Any, name: str, ndim: int | None = None) -> np.ndarray:
    arr = np.array(a, dtype=dtype)  # always a copy
    if ndim is not None and arr.ndim != ndim:
        raise ValueError(f"{name} must be {ndim}-D, got shape {arr.shape}")
    arr.setflags(write=False)
    return arr


# ====================================================================== plain data
@dataclass(frozen=True)
class Clip:
    """A video of one person.

    Attributes
    ----------
    id : str
        Unique in the document; letters, digits, ``_ . -`` (used in file keys).
    path : Path
        The video file (absolute in memory; stored relative to the project file).
    person : str
        Who is in it.
    fps : float
        Frames per second, > 0.
    n_frames : int
        Frame count; 0 when unknown (frame indices are then not range-checked).
    """

    id: str
    path: Path
    person: str = ""
    fps: float = 25.0
    n_frames: int = 0

    def __post_init__(self) -> None:
        if not isinstance(self.id, str) or not _ID_RE.fullmatch(self.id):
            raise ValueError(
                f"clip id {self.id!r} must be letters, digits, '_', '.', '-' (not empty)"
            )
        object.__setattr__(self, "path", Path(os.path.abspath(os.fspath(self.path))))
        object.__setattr__(self, "person", str(self.person))
        fps = finite_float(self.fps, "fps")
        if fps <= 0:
            raise ValueError(f"fps must be > 0, got {fps}")
        object.__setattr__(self, "fps", fps)
        n = int(self.n_frames)
        if n < 0 or n != self.n_frames:
            raise ValueError(f"n_frames must be an integer >= 0, got {self.n_frames!r}")
        object.__setattr__(self, "n_frames", n)


_ID_RE = re.compile(r"[A-Za-z0-9_.\-]+")


@dataclass(frozen=True)
class ModelRef:
    """A model file the session uses.

    Attributes
    ----------
    name : str
        Unique in the document.
    path : Path
        The model file (absolute in memory; stored relative to the project file).
    person : str
        Whose model it is.
    loaded : object or None
        The loaded model, filled in by :meth:`Document.load_model`; not saved, not compared.
    """

    name: str
    path: Path
    person: str = ""
    loaded: Any = field(default=None, compare=False, repr=False)

    def __post_init__(self) -> None:
        if not isinstance(self.name, str) or not self.name.strip():
            raise ValueError(f"model name must be a non-empty string, got {self.name!r}")
        object.__setattr__(self, "path", Path(os.path.abspath(os.fspath(self.path))))
        object.__setattr__(self, "person", str(self.person))


@dataclass(frozen=True, eq=False)
class Track:
    """A clip's track as the project stores it: per-frame fits of the clip by one model.
    All arrays read-only; row ``i`` is frame ``i`` of the clip (from frame 0).

    This is the document's type. A tracking run produces a
    :class:`studio.pipeline.track.Track` (rows from its first tracked frame, timing, run
    metadata, and the *grey fit-level* appearance parameters the fitter solves for);
    :func:`studio.pipeline.track.track_to_document` is the one conversion between them.

    A frame is *lost* when ``success`` is False: it has no usable fit. On construction a
    frame whose points are not all finite is made lost, and the ``shape_params``, ``pose``
    and ``appearance_params`` rows of every lost frame are set to NaN, so a lost frame never
    looks like a fit (a zero pose is a valid similarity, zero appearance the mean face).

    Attributes
    ----------
    points : (n_frames, n_points, 2) float64
        Fitted landmarks, x then y, 0-based pixels. For a lost frame NaN, or the points of
        the rejected fit where the tracker kept them (for display only).
    success : (n_frames,) bool
        Whether each frame has a plausible fit (False: lost).
    residual : (n_frames,) float64
        Final fitting error of each frame; for a lost frame, the best rejected attempt's,
        or inf / NaN when nothing was attempted.
    shape_params : (n_frames, n_shape_modes) float64
        In standard deviations; NaN for lost frames.
    appearance_params : (n_frames, n_appearance_modes) float64 or (n_frames, 0)
        The **colour** appearance parameters (sd) of the model named ``model``, as
        :meth:`studio.core.model.AAM.project_appearance` gives them under ``points``
        (what the export renders); or no columns when the track carries none (consumers
        then project them per frame). Never the tracker's grey fit-level parameters.
        NaN for lost frames.
    pose : (n_frames, 4) float64
        The similarity ``q = (a, b, tx, ty)`` of each fit (the model frame to the image);
        NaN for lost frames.
    model : str
        Name of the model that made the track.
    """

    points: np.ndarray
    success: np.ndarray
    residual: np.ndarray
    shape_params: np.ndarray
    appearance_params: np.ndarray
    pose: np.ndarray
    model: str = ""

    ARRAYS = ("points", "success", "residual", "shape_params", "appearance_params", "pose")

    def __post_init__(self) -> None:
        spec = {
            "points": (np.float64, 3),
            "success": (np.bool_, 1),
            "residual": (np.float64, 1),
            "shape_params": (np.float64, 2),
            "appearance_params": (np.float64, 2),
            "pose": (np.float64, 2),
        }
        for name, (dtype, ndim) in spec.items():
            object.__setattr__(self, name, _readonly(getattr(self, name), dtype, name, ndim))
        if self.points.shape[2] != 2:
            raise ValueError(
                f"track points must be (n_frames, n_points, 2), got {self.points.shape}"
            )
        n = len(self.points)
        for name in self.ARRAYS:
            if len(getattr(self, name)) != n:
                raise ValueError(
                    f"track {name} has {len(getattr(self, name))} frames, points has {n}"
                )
        object.__setattr__(self, "model", str(self.model))
        finite = np.all(np.isfinite(self.points), axis=(1, 2))
        lost = ~(self.success & finite)
        if lost.any():
            object.__setattr__(self, "success", _readonly(~lost, np.bool_, "success"))
            for name in ("shape_params", "appearance_params", "pose"):
                a = np.array(getattr(self, name))
                a[lost] = np.nan
                object.__setattr__(self, name, _readonly(a, np.float64, name))

    @property
    def lost(self) -> np.ndarray:
        """(n_frames,) bool: the frames without a usable fit (``~success``)."""
        return ~self.success

    @property
    def n_frames(self) -> int:
        return len(self.points)

    @property
    def n_points(self) -> int:
        return self.points.shape[1]

    def __eq__(self, other: object) -> bool:
        if not isinstance(other, Track):
            return NotImplemented
        return self.model == other.model and all(
            values_equal(getattr(self, n), getattr(other, n)) for n in self.ARRAYS
        )

    __hash__ = None  # type: ignore[assignment]


MODE_KINDS = ("shape", "appearance")


@dataclass(frozen=True, eq=False)
class Manipulation(core_manipulate.Manipulation):
    """How the tracked parameters are changed before rendering: the core's
    :class:`studio.core.manipulate.Manipulation` (the same fields, values, validation and
    ``to_dict`` / ``from_dict``, so the export and live mode read it as it is) plus the
    editing helpers the document and its views use. Immutable; change it with
    :meth:`replace` (or ``doc.set_manipulation(...)``).

    Attributes
    ----------
    shape_gain, appearance_gain, pose_gain : float
        Global gains (alpha, beta and the pose gain): 1 leaves the face as tracked, 2
        doubles every deviation from the reference, 0 gives the reference: for the shape
        the neutral face (the mean with the lips closed) where ``gain_reference`` is
        "neutral" (the default), the mean where it is "mean"; the mean for the appearance;
        the reference pose for the pose.
    gain_reference : "neutral" or "mean"
        What the shape gain scales about (see the core's class).
    shape_mode_gains, appearance_mode_gains : (k,) float64
        Per-mode gains multiplying mode ``i`` on top of the global gain; modes beyond
        ``k`` have gain 1 (so the default, empty, changes nothing). Kept without trailing 1s.
    shape_mode_offsets, appearance_mode_offsets : (k,) float64
        Per-mode offsets in standard deviations added to mode ``i`` (the sliders);
        modes beyond ``k`` have offset 0. Kept without trailing 0s.
    limit_sd : float
        The limit in standard deviations (> 0); what it bounds is ``limit_mode``'s.
    limit_mode : "gain" or "training"
        "gain" (the default): the limit bounds the offsets, the gain is honoured and a
        tracked face is never pulled back; "training": every mode is kept within
        +-limit_sd of the training data before and after the gains (the paper's clamp).
    joint_limit : bool or float
        Also limit the parameter vector's Mahalanobis length: True for the chi-square
        radius matching ``limit_sd``, a number for that radius in sd.
    transfer_target : str or None
        Name of the model whose identity the expression is copied/mapped onto.
    transfer_mode : "copy" or "map"
        Copy (mean substitution) or map (basis-alignment transfer).
    smoothing : Smoothing or None
        One-euro smoothing of the parameters over time; None for none.
    delay_frames : int
        Delay the manipulated parameters by this many frames (>= 0).
    ramp : Ramp or None
        Multiplies the shape and appearance gains: a raised cosine from ``from_gain`` to
        ``to_gain`` over ``duration_s`` seconds from ``start_s`` (default 0, the clip's
        start); None for a constant gain.
    """

    def changed_fields(self, other: core_manipulate.Manipulation) -> list[str]:
        """The names of the fields whose values differ from ``other``'s, in field order."""
        return [
            n
            for n in self.field_names()
            if not values_equal(a := getattr(self, n), b := getattr(other, n))
            or type(a) is not type(b)  # joint_limit True is not a radius of 1.0
        ]

    def __eq__(self, other: object) -> bool:
        if not isinstance(other, core_manipulate.Manipulation):
            return NotImplemented
        return not self.changed_fields(other)

    __hash__ = None  # type: ignore[assignment]

    # ------------------------------------------------------------------ per-mode helpers
    def mode_gains(self, kind: str, n_modes: int) -> np.ndarray:
        """(n_modes,) float64: the per-mode gains of ``kind`` ("shape" or "appearance"),
        padded with 1 (or cut) to ``n_modes``; the global gain is not included."""
        return _fit(getattr(self, f"{_kind(kind)}_mode_gains"), n_modes, 1.0)

    def mode_offsets(self, kind: str, n_modes: int) -> np.ndarray:
        """(n_modes,) float64: the per-mode offsets (sd) of ``kind``, padded with 0."""
        return _fit(getattr(self, f"{_kind(kind)}_mode_offsets"), n_modes, 0.0)

    def with_mode_value(self, kind: str, which: str, mode: int, value: float) -> Manipulation:
        """A copy with mode ``mode``'s gain (``which="gains"``) or offset (``"offsets"``) set;
        the array grows as needed (with the neutral 1 or 0)."""
        if which not in ("gains", "offsets"):
            raise ValueError(f"which must be 'gains' or 'offsets', got {which!r}")
        mode = int(mode)
        if mode < 0:
            raise ValueError(f"mode must be >= 0, got {mode}")
        name = f"{_kind(kind)}_mode_{which}"
        cur = getattr(self, name)
        arr = _fit(cur, max(len(cur), mode + 1), 1.0 if which == "gains" else 0.0)
        arr[mode] = finite_float(value, name)
        return self.replace(**{name: arr})


def _kind(kind: str) -> str:
    if kind not in MODE_KINDS:
        raise ValueError(f"kind must be 'shape' or 'appearance', got {kind!r}")
    return kind


def _fit(a: np.ndarray, n: int, fill: float) -> np.ndarray:
    out = np.full(int(n), fill, dtype=np.float64)
    k = min(len(a), int(n))
    out[:k] = a[:k]
    return out


# ====================================================================== read-only views
class _LandmarksView(Mapping[str, Mapping[int, np.ndarray]]):
    """``doc.landmarks[clip_id][frame_index] -> (n_points, 2)``, read-only and live."""

    def __init__(self, store: dict[str, dict[int, np.ndarray]]):
        self._store = store

    def __getitem__(self, clip_id: str) -> Mapping[int, np.ndarray]:
        return MappingProxyType(self._store[clip_id])

    def __iter__(self) -> Iterator[str]:
        return iter(self._store)

    def __len__(self) -> int:
        return len(self._store)

    def __repr__(self) -> str:
        return (
            "landmarks{"
            + ", ".join(f"{k!r}: {len(v)} frames" for k, v in self._store.items())
            + "}"
        )


# ====================================================================== the document
class Document(EventEmitter):
    """The session every view shares. See the module docstring for the events.

    Parameters
    ----------
    template : Template, optional
        The landmark template; default the shipped ``ibug68`` (a ``TemplateError`` if it
        is not there).
    model_loader : callable, optional
        ``loader(path) -> model``; default the one given to :func:`register_model_loader`.
    merge_window_s, clock
        Passed to the :class:`~studio.document.commands.UndoStack`.
    """

    EVENTS = (
        "template_changed",
        "clips_changed",
        "landmarks_changed",
        "labelled_frames_changed",
        "models_changed",
        "model_loaded",
        "tracks_changed",
        "manipulation_changed",
        "current_clip_changed",
        "current_frame_changed",
        "current_model_changed",
        "selection_changed",
        "dirty_changed",
        "history_changed",
        "path_changed",
        "suggested_frames_changed",
        "panel_state_changed",
    )

    def __init__(
        self,
        template: Template | None = None,
        *,
        model_loader: ModelLoader | None = None,
        merge_window_s: float = 1.0,
        clock: Callable[[], float] | None = None,
    ):
        super().__init__()
        if template is None:
            template = load_template("ibug68")
        if not isinstance(template, Template):
            raise TypeError(f"template must be a Template, got {type(template).__name__}")
        self._template = template
        self._clips: dict[str, Clip] = {}
        self._landmarks: dict[str, dict[int, np.ndarray]] = {}
        self._models: dict[str, ModelRef] = {}
        self._tracks: dict[str, Track] = {}
        self._manipulation = Manipulation()
        self._current_clip: str | None = None
        self._current_frame = 0
        self._current_model: str | None = None
        self._selection: tuple[int, ...] = ()
        self._suggested: dict[str, tuple[int, ...]] = {}
        self._panel_state: dict[str, dict[str, Any]] = {}
        self._path: Path | None = None
        self._revision = 0
        self._model_loader = model_loader
        kw: dict[str, Any] = {"merge_window_s": merge_window_s}
        if clock is not None:
            kw["clock"] = clock
        self._was_dirty = False
        self.undo_stack = cmds.UndoStack(self, on_change=self._stack_changed, **kw)

    def __repr__(self) -> str:
        n_lab = sum(len(v) for v in self._landmarks.values())
        return (
            f"<Document {self._path or 'untitled'}: template {self._template.name}, "
            f"{len(self._clips)} clips, {n_lab} labelled frames, {len(self._models)} models, "
            f"{len(self._tracks)} tracks{', dirty' if self.dirty else ''}>"
        )

    # ================================================================== reading
    @property
    def template(self) -> Template:
        return self._template

    @property
    def n_points(self) -> int:
        return self._template.n_points

    @property
    def clips(self) -> tuple[Clip, ...]:
        """All clips, in order."""
        return tuple(self._clips.values())

    @property
    def clip_ids(self) -> tuple[str, ...]:
        return tuple(self._clips)

    def clip(self, clip_id: str) -> Clip:
        """The clip ``clip_id`` (``KeyError`` naming it if there is none)."""
        try:
            return self._clips[clip_id]
        except KeyError:
            raise KeyError(f"no clip {clip_id!r}") from None

    @property
    def people(self) -> tuple[str, ...]:
        """Persons named by clips, then by models, in order of first appearance; no blanks."""
        seen: dict[str, None] = {}
        for p in [c.person for c in self._clips.values()] + [
            m.person for m in self._models.values()
        ]:
            if p:
                seen.setdefault(p, None)
        return tuple(seen)

    def clips_of(self, person: str) -> tuple[Clip, ...]:
        return tuple(c for c in self._clips.values() if c.person == person)

    @property
    def landmarks(self) -> Mapping[str, Mapping[int, np.ndarray]]:
        """``landmarks[clip_id][frame_index] -> (n_points, 2) float64`` (read-only; NaN for
        points not placed yet). Every clip has an entry, possibly empty."""
        return _LandmarksView(self._landmarks)

    def get_landmarks(self, clip_id: str, frame_index: int) -> np.ndarray | None:
        """(n_points, 2) float64 read-only, or None if the frame is not labelled."""
        self.clip(clip_id)
        return self._landmarks[clip_id].get(int(frame_index))

    def labelled_frames(self, clip_id: str) -> tuple[int, ...]:
        """Sorted indices of the labelled frames of ``clip_id``."""
        self.clip(clip_id)
        return tuple(sorted(self._landmarks[clip_id]))

    def is_labelled(self, clip_id: str, frame_index: int) -> bool:
        return self.get_landmarks(clip_id, frame_index) is not None

    def is_complete(self, clip_id: str, frame_index: int) -> bool:
        """True when the frame is labelled and every point is placed (no NaN)."""
        pts = self.get_landmarks(clip_id, frame_index)
        return pts is not None and bool(np.all(np.isfinite(pts)))

    @property
    def models(self) -> Mapping[str, ModelRef]:
        """Model name to :class:`ModelRef` (read-only mapping, in order)."""
        return MappingProxyType(self._models)

    @property
    def tracks(self) -> Mapping[str, Track]:
        """Clip id to :class:`Track` (read-only mapping)."""
        return MappingProxyType(self._tracks)

    @property
    def manipulation(self) -> Manipulation:
        return self._manipulation

    # view state
    @property
    def current_clip_id(self) -> str | None:
        return self._current_clip

    @property
    def current_clip(self) -> Clip | None:
        return None if self._current_clip is None else self._clips[self._current_clip]

    @property
    def current_frame(self) -> int:
        return self._current_frame

    @property
    def current_model(self) -> str | None:
        return self._current_model

    @property
    def selection(self) -> tuple[int, ...]:
        """Selected point indices, sorted, unique."""
        return self._selection

    # session
    @property
    def path(self) -> Path | None:
        """The project file (``NAME.studio.json``) this document was loaded from or saved
        to; None while untitled."""
        return self._path

    @property
    def dirty(self) -> bool:
        """True when the session differs from its saved project file."""
        return not self.undo_stack.is_clean

    @property
    def revision(self) -> int:
        """Increases on every change of the session or of its saved state (each push, undo,
        redo, save); not on view-state changes. The autosaver compares it."""
        return self._revision

    def missing_files(self) -> list[Path]:
        """Video and model files the session names that do not exist (e.g. a moved disk)."""
        paths = [c.path for c in self._clips.values()] + [m.path for m in self._models.values()]
        return [p for p in paths if not p.exists()]

    # ================================================================== editing (undoable)
    def push(self, command: cmds.Command) -> None:
        """Do ``command`` through the undo stack (every method below ends up here)."""
        self.undo_stack.push(command)

    def undo(self) -> None:
        self.undo_stack.undo()

    def redo(self) -> None:
        self.undo_stack.redo()

    def begin_stroke(self, text: str | None = None) -> None:
        """Everything pushed until :meth:`end_stroke` is one undo step (a drag, a sweep)."""
        self.undo_stack.begin_stroke(text)

    def end_stroke(self) -> None:
        self.undo_stack.end_stroke()

    def stroke(self, text: str | None = None) -> contextlib.AbstractContextManager[None]:
        return self.undo_stack.stroke(text)

    # clips
    def add_clip(
        self,
        path: str | os.PathLike,
        person: str = "",
        fps: float = 25.0,
        n_frames: int = 0,
        clip_id: str | None = None,
    ) -> Clip:
        """Add a clip; its id defaults to a unique one made from the file name."""
        if clip_id is None:
            clip_id = self._unique_clip_id(Path(path).stem)
        elif clip_id in self._clips:
            raise ValueError(f"there is already a clip {clip_id!r}")
        clip = Clip(clip_id, Path(path), person, fps, n_frames)
        self.push(cmds.AddClip(clip))
        return clip

    def remove_clip(self, clip_id: str) -> None:
        """Remove a clip with its labelled frames and track (undo brings them back)."""
        self.clip(clip_id)
        self.push(cmds.RemoveClip(clip_id))

    def update_clip(self, clip_id: str, **fields: Any) -> None:
        """Change ``path``, ``person``, ``fps`` or ``n_frames`` of a clip."""
        self._updated_clip(self.clip(clip_id), **fields)  # check before pushing
        self.push(cmds.UpdateClip(clip_id, **fields))

    # landmarks
    def add_labelled_frame(self, clip_id: str, frame_index: int, points: Any = None) -> None:
        """Start labelling a frame, with ``points`` (n_points, 2) or all NaN."""
        self.push(cmds.AddLabelledFrame(clip_id, frame_index, points))

    def remove_labelled_frame(self, clip_id: str, frame_index: int) -> None:
        self.push(cmds.RemoveLabelledFrame(clip_id, frame_index))

    def set_landmarks(self, clip_id: str, frame_index: int, points: Any) -> None:
        """Set a whole frame (labelling it if it is not yet). ``points`` (n_points, 2)."""
        self.push(cmds.SetLandmarks(clip_id, frame_index, points))

    def set_point(self, clip_id: str, frame_index: int, point_index: int, xy: Any) -> None:
        """Place (or with NaN, un-place) one point; one undo step per call."""
        self.push(cmds.SetLandmarks(clip_id, frame_index, xy, point_index=point_index))

    def move_point(self, clip_id: str, frame_index: int, point_index: int, xy: Any) -> None:
        """Move one point of a labelled frame to ``xy`` (2,); consecutive moves of the same
        point merge (within the merge window, or always inside a stroke)."""
        self.push(cmds.MovePoint(clip_id, frame_index, point_index, xy))

    def move_points(
        self, clip_id: str, frame_index: int, point_indices: Iterable[int], xy: Any
    ) -> None:
        """Move several points (a dragged selection) to ``xy`` (k, 2)."""
        self.push(cmds.MovePoint(clip_id, frame_index, list(point_indices), xy))

    def import_landmarks(
        self,
        clip_id: str,
        frames: Mapping[int, Any],
        replace: bool = True,
        text: str | None = None,
    ) -> None:
        """Set many frames at once as one undo step (``replace=False`` keeps labelled ones)."""
        self.push(cmds.ImportLandmarks(clip_id, frames, replace, text))

    # tracks and models
    def set_track(self, clip_id: str, track: Track | None) -> None:
        self.push(cmds.SetTrack(clip_id, track))

    def add_model(
        self,
        name: str,
        path: str | os.PathLike,
        person: str = "",
        loaded: Any = None,
        replace: bool = False,
    ) -> ModelRef:
        ref = ModelRef(name, Path(path), person, loaded)
        self.push(cmds.AddModel(ref, replace=replace))
        return ref

    def remove_model(self, name: str) -> None:
        self.push(cmds.RemoveModel(name))

    # manipulation
    def set_manipulation(self, merge_key: Hashable | None = None, **fields: Any) -> None:
        """Change manipulation settings, e.g. ``doc.set_manipulation(shape_gain=1.5)``.

        Consecutive changes of the same fields merge into one undo step.
        """
        self._manipulation.replace(**fields)  # check before pushing
        self.push(cmds.SetManipulation.fields(merge_key=merge_key, **fields))

    def set_mode_gain(self, kind: str, mode: int, value: float) -> None:
        """Per-mode gain of mode ``mode`` of ``kind`` ("shape" / "appearance")."""
        self._set_mode_value(kind, "gains", mode, value)

    def set_mode_offset(self, kind: str, mode: int, value: float) -> None:
        """Per-mode offset (sd) of mode ``mode`` of ``kind``: what a mode slider sets."""
        self._set_mode_value(kind, "offsets", mode, value)

    def _set_mode_value(self, kind: str, which: str, mode: int, value: float) -> None:
        new = self._manipulation.with_mode_value(kind, which, mode, value)
        name = f"{kind}_mode_{which}"
        self.push(
            cmds.SetManipulation(name, getattr(new, name), merge_key=("mode", kind, which, mode))
        )

    def reset_manipulation(self) -> None:
        """Back to the defaults (one undo step)."""
        default = Manipulation()
        changed = self._manipulation.changed_fields(default)
        if changed:
            self.push(
                cmds.SetManipulation.fields(
                    merge_key=("reset",), **{n: getattr(default, n) for n in changed}
                )
            )

    def set_template(self, template: Template) -> None:
        """Use another template (refused while there are landmarks or tracks whose point
        count differs from it)."""
        self._check_template_change(template)
        self.push(cmds.SetTemplate(template))

    # ================================================================== view state (not undoable)
    def set_current_clip(self, clip_id: str | None) -> None:
        """Show clip ``clip_id`` (or none); the current frame is kept within the clip."""
        self.set_current(clip_id, self._current_frame)

    def set_current_frame(self, frame_index: int) -> None:
        """Go to ``frame_index`` of the current clip (clamped to the clip's frames)."""
        self.set_current(self._current_clip, frame_index)

    def set_current(self, clip_id: str | None, frame_index: int) -> None:
        """Change clip and frame together. ``current_clip_changed`` fires if the clip
        changed, ``current_frame_changed`` if the clip or the frame did (once each)."""
        clip = None if clip_id is None else self.clip(clip_id)
        f = max(0, int(frame_index))
        if clip is not None and clip.n_frames > 0:
            f = min(f, clip.n_frames - 1)
        clip_changed = clip_id != self._current_clip
        frame_changed = clip_changed or f != self._current_frame
        self._current_clip, self._current_frame = clip_id, f
        with self.batch():
            if clip_changed:
                self.emit("current_clip_changed", clip_id=clip_id)
            if frame_changed:
                self.emit("current_frame_changed", clip_id=clip_id, frame_index=f)

    def set_current_model(self, name: str | None) -> None:
        if name is not None and name not in self._models:
            raise KeyError(f"no model named {name!r}")
        if name != self._current_model:
            self._current_model = name
            self.emit("current_model_changed", name=name)

    def set_selection(self, point_indices: Iterable[int]) -> None:
        """Select points (indices into the template's points)."""
        sel = tuple(sorted({int(i) for i in point_indices}))
        for i in sel:
            self._check_point_index(i)
        if sel != self._selection:
            self._selection = sel
            self.emit("selection_changed", selection=sel)

    def suggested_frames(self, clip_id: str) -> tuple[int, ...]:
        """The frames of a clip suggested for labelling (increasing); () when none."""
        return self._suggested.get(clip_id, ())

    def set_suggested_frames(self, clip_id: str, frames: Iterable[int]) -> None:
        """Set the frames of a clip suggested for labelling (view state: not undoable,
        does not mark the document dirty; saved with the project)."""
        fs = tuple(sorted({int(f) for f in frames}))
        for f in fs:
            self._check_frame_index(clip_id, f)
        if fs == self._suggested.get(clip_id, ()):
            return
        if fs:
            self._suggested[clip_id] = fs
        else:
            del self._suggested[clip_id]
        self.emit("suggested_frames_changed", clip_id=clip_id)

    def clear_selection(self) -> None:
        self.set_selection(())

    def panel_state(self, panel: str) -> dict[str, Any]:
        """What panel ``panel`` keeps of how it was left (a labelling zoom, the last
        export's record): view state, saved with the project and restored on opening. A
        copy; plain JSON values."""
        return dict(self._panel_state.get(panel, {}))

    def panel_states(self) -> dict[str, dict[str, Any]]:
        """Every panel's state (for the project file)."""
        return {k: dict(v) for k, v in self._panel_state.items() if v}

    def set_panel_state(self, panel: str, **values: Any) -> None:
        """Update panel ``panel``'s state with ``values`` (JSON values; None removes a key).
        Not undoable, not dirty; ``panel_state_changed`` on a real change (the preview
        follows the export form's render choice through it)."""
        import json

        cur = dict(self._panel_state.get(panel, {}))
        for k, v in values.items():
            if v is None:
                cur.pop(k, None)
            else:
                json.dumps(v)  # TypeError now, not when the project is saved
                cur[k] = v
        if cur == self._panel_state.get(panel, {}):
            return
        if cur:
            self._panel_state[panel] = cur
        else:
            self._panel_state.pop(panel, None)
        self.emit("panel_state_changed", panel=panel)

    def _clamp_current_frame(self) -> None:
        self.set_current(self._current_clip, self._current_frame)

    # ================================================================== models
    def set_model_loader(self, loader: ModelLoader | None) -> None:
        self._model_loader = loader

    def load_model(self, name: str, reload: bool = False) -> Any:
        """The loaded model ``name``, loading it with the model loader the first time.

        Not an edit: nothing is marked dirty; ``model_loaded`` is emitted after a load.
        """
        try:
            ref = self._models[name]
        except KeyError:
            raise KeyError(f"no model named {name!r}") from None
        if ref.loaded is not None and not reload:
            return ref.loaded
        loader = self._model_loader or _registered_loader
        if loader is None:
            raise RuntimeError("no model loader registered (studio.document.register_model_loader)")
        obj = loader(ref.path)
        object.__setattr__(ref, "loaded", obj)
        self.emit("model_loaded", name=name)
        return obj

    # ================================================================== internals used by commands
    # Each checks its input before changing anything and emits only on a real change.
    def _nan_frame(self) -> np.ndarray:
        return np.full((self.n_points, 2), np.nan)

    def _check_point_index(self, i: int) -> None:
        if not 0 <= int(i) < self.n_points:
            raise IndexError(
                f"point {i} out of range: template {self._template.name!r} has {self.n_points}"
            )

    def _check_frame_index(self, clip_id: str, frame_index: int) -> None:
        clip = self.clip(clip_id)
        if frame_index < 0 or (clip.n_frames > 0 and frame_index >= clip.n_frames):
            raise IndexError(
                f"frame {frame_index} out of range: clip {clip_id!r} has {clip.n_frames} frames"
            )

    def _check_frame_points(self, points: Any, what: str = "landmarks") -> np.ndarray:
        """(n_points, 2) float64 read-only copy; NaN allowed (not placed), inf not."""
        pts = np.array(points, dtype=np.float64)
        if pts.shape != (self.n_points, 2):
            raise TemplateError(
                f"{what}: shape {pts.shape}, but template {self._template.name!r} needs "
                f"({self.n_points}, 2)"
            )
        if np.any(np.isinf(pts)):
            raise TemplateError(f"{what}: points must be finite or NaN (not placed), found inf")
        pts.setflags(write=False)
        return pts

    def _put_frame(self, clip_id: str, frame_index: int, points: np.ndarray | None) -> None:
        self._check_frame_index(clip_id, frame_index)
        frames = self._landmarks[clip_id]
        old = frames.get(frame_index)
        if values_equal(old, points):
            return
        if points is None:
            del frames[frame_index]
        else:
            frames[frame_index] = self._check_frame_points(points)
        self.emit("landmarks_changed", clip_id=clip_id, frame_index=frame_index)
        if (old is None) != (points is None):
            self.emit("labelled_frames_changed", clip_id=clip_id)

    def _insert_clip(
        self,
        clip: Clip,
        position: int | None = None,
        frames: Mapping[int, np.ndarray] | None = None,
        track: Track | None = None,
    ) -> None:
        if clip.id in self._clips:
            raise ValueError(f"there is already a clip {clip.id!r}")
        frames = {int(k): self._check_frame_points(v) for k, v in (frames or {}).items()}
        if track is not None:
            self._check_track(track)
        items = list(self._clips.items())
        pos = len(items) if position is None else max(0, min(int(position), len(items)))
        items.insert(pos, (clip.id, clip))
        self._clips = dict(items)
        self._landmarks[clip.id] = frames
        self.emit("clips_changed", clip_id=clip.id, action="added")
        for f in sorted(frames):
            self.emit("landmarks_changed", clip_id=clip.id, frame_index=f)
        if frames:
            self.emit("labelled_frames_changed", clip_id=clip.id)
        if track is not None:
            self._tracks[clip.id] = track
            self.emit("tracks_changed", clip_id=clip.id)

    def _delete_clip(self, clip_id: str) -> tuple:
        clip = self.clip(clip_id)
        position = list(self._clips).index(clip_id)
        frames = self._landmarks.pop(clip_id)
        track = self._tracks.pop(clip_id, None)
        self._suggested.pop(clip_id, None)
        del self._clips[clip_id]
        self.emit("clips_changed", clip_id=clip_id, action="removed")
        for f in sorted(frames):
            self.emit("landmarks_changed", clip_id=clip_id, frame_index=f)
        if frames:
            self.emit("labelled_frames_changed", clip_id=clip_id)
        if track is not None:
            self.emit("tracks_changed", clip_id=clip_id)
        if self._current_clip == clip_id:
            self.set_current_clip(None)
        return clip, position, frames, track

    def _updated_clip(self, clip: Clip, **fields: Any) -> Clip:
        allowed = {"path", "person", "fps", "n_frames"}
        bad = set(fields) - allowed
        if bad:
            raise ValueError(f"cannot change {sorted(bad)} of a clip (only {sorted(allowed)})")
        new = dataclasses.replace(clip, **fields)
        if new.n_frames > 0:
            labelled = self._landmarks.get(clip.id, {})
            beyond = [f for f in labelled if f >= new.n_frames]
            if beyond:
                raise ValueError(
                    f"clip {clip.id!r} has labelled frames {sorted(beyond)[:5]} beyond "
                    f"n_frames={new.n_frames}"
                )
        return new

    def _replace_clip(self, clip: Clip) -> None:
        old = self.clip(clip.id)
        if old == clip:
            return
        self._clips[clip.id] = clip
        self.emit("clips_changed", clip_id=clip.id, action="changed")
        if self._current_clip == clip.id:
            self._clamp_current_frame()

    def _check_track(self, track: Track) -> None:
        if not isinstance(track, Track):
            raise TypeError(f"expected a Track, got {type(track).__name__}")
        if track.n_points != self.n_points:
            raise TemplateError(
                f"the track has {track.n_points} points but template "
                f"{self._template.name!r} has {self.n_points}"
            )

    def _put_track(self, clip_id: str, track: Track | None) -> None:
        self.clip(clip_id)
        if track is not None:
            self._check_track(track)
        old = self._tracks.get(clip_id)
        if values_equal(old, track):
            return
        if track is None:
            del self._tracks[clip_id]
        else:
            self._tracks[clip_id] = track
        self.emit("tracks_changed", clip_id=clip_id)

    def _insert_model(self, ref: ModelRef, position: int | None = None) -> None:
        if ref.name in self._models:
            raise ValueError(f"there is already a model named {ref.name!r}")
        items = list(self._models.items())
        pos = len(items) if position is None else max(0, min(int(position), len(items)))
        items.insert(pos, (ref.name, ref))
        self._models = dict(items)
        self.emit("models_changed", name=ref.name, action="added")

    def _delete_model(self, name: str) -> tuple[ModelRef, int]:
        ref = self._models[name]
        position = list(self._models).index(name)
        del self._models[name]
        self.emit("models_changed", name=name, action="removed")
        if self._current_model == name:
            self.set_current_model(None)
        return ref, position

    def _put_manipulation(self, m: Manipulation) -> None:
        changed = self._manipulation.changed_fields(m)
        self._manipulation = m
        for n in changed:
            self.emit("manipulation_changed", field=n)

    def _check_template_change(self, template: Template) -> None:
        if not isinstance(template, Template):
            raise TypeError(f"template must be a Template, got {type(template).__name__}")
        if template.n_points == self.n_points:
            return
        if any(self._landmarks.values()) or self._tracks:
            raise TemplateError(
                f"template {template.name!r} has {template.n_points} points but the session's "
                f"landmarks and tracks have {self.n_points}; remove them first"
            )

    def _put_template(self, template: Template) -> None:
        if template is self._template:
            return
        self._check_template_change(template)
        self._template = template
        self.emit("template_changed")
        if self._selection and max(self._selection) >= template.n_points:
            self._selection = ()
            self.emit("selection_changed", selection=())

    def _unique_clip_id(self, stem: str) -> str:
        base = re.sub(r"[^A-Za-z0-9_.\-]+", "_", stem).strip("_") or "clip"
        cid, k = base, 2
        while cid in self._clips:
            cid, k = f"{base}-{k}", k + 1
        return cid

    def _set_path(self, path: Path | None) -> None:
        if path != self._path:
            self._path = path
            self.emit("path_changed", path=path)

    def _stack_changed(self) -> None:
        self._revision += 1
        dirty = self.dirty
        if dirty != self._was_dirty:
            self._was_dirty = dirty
            self.emit("dirty_changed", dirty=dirty)
        self.emit("history_changed")
