"""Commands with do/undo, and the undo stack (glue ``core/command.py``, napari strokes).

Every change a user makes to a :class:`~studio.document.document.Document` is a
:class:`Command` pushed on the document's :class:`UndoStack`. ``push`` runs ``do``; ``undo``
and ``redo`` run ``undo`` and ``do`` again. A command records what it replaced the first
time it runs, so ``do`` after ``undo`` restores exactly the state the user saw.

Merging. Two kinds, both ending in one undo step:

* consecutive commands with the same ``merge_key`` pushed within ``merge_window_s`` of each
  other merge (keyboard nudges of a point, wheel steps of a slider);
* everything pushed between :meth:`UndoStack.begin_stroke` and :meth:`UndoStack.end_stroke`
  is one step, however long the user pauses (a mouse drag, a slider sweep from press to
  release). Strokes nest; the outermost one counts.

A merge never reaches back past a save (the clean state), an undo or a redo.

Commands act on the document only through its underscore mutators (``doc._put_frame`` ...),
which check their input before changing anything and emit events only on a real change.
"""

from __future__ import annotations

import contextlib
import time
from collections.abc import Callable, Hashable, Iterator, Mapping
from typing import TYPE_CHECKING, Any

import numpy as np

from studio.document.events import values_equal

if TYPE_CHECKING:
    from studio.core.template import Template
    from studio.document.document import Clip, Document, Manipulation, ModelRef, Track


class Command:
    """One undoable action. Subclasses implement ``do`` and ``undo``.

    Attributes
    ----------
    text : str
        What the action is called in the Edit menu ("Move point 12").
    merge_key : hashable or None
        Consecutive commands of the same type with equal, non-None keys may merge.
    """

    text: str = ""
    merge_key: Hashable | None = None

    def do(self, doc: Document) -> None:
        raise NotImplementedError

    def undo(self, doc: Document) -> None:
        raise NotImplementedError

    def merge(self, other: Command) -> bool:
        """Absorb ``other`` (pushed and already done after ``self``); True if merged.

        The default merges nothing. After a merge ``self.undo`` must undo both.
        """
        return False

    def is_noop(self) -> bool:
        """True when doing the command changed nothing (it is then not recorded)."""
        return False

    def __repr__(self) -> str:
        return f"<{type(self).__name__} {self.text!r}>"


class MacroCommand(Command):
    """Several commands as one undo step (a stroke). Undone in reverse order."""

    def __init__(self, text: str = "", children: list[Command] | None = None):
        self.text = text
        self.children: list[Command] = list(children or [])

    def do(self, doc: Document) -> None:
        for c in self.children:
            c.do(doc)

    def undo(self, doc: Document) -> None:
        for c in reversed(self.children):
            c.undo(doc)

    def add(self, cmd: Command) -> None:
        """Append an already-done command, merging it into the last child when it can."""
        if self.children and _can_merge(self.children[-1], cmd) and self.children[-1].merge(cmd):
            if self.children[-1].is_noop():
                self.children.pop()
            return
        self.children.append(cmd)
        if not self.text:
            self.text = cmd.text

    def is_noop(self) -> bool:
        return all(c.is_noop() for c in self.children)


def _can_merge(a: Command, b: Command) -> bool:
    return type(a) is type(b) and a.merge_key is not None and a.merge_key == b.merge_key


# ====================================================================== landmarks
class _FrameCommand(Command):
    """Replace the landmarks of one frame; ``None`` means the frame is not labelled."""

    clip_id: str
    frame_index: int

    def __init__(self, clip_id: str, frame_index: int):
        self.clip_id = clip_id
        self.frame_index = int(frame_index)
        self._before: np.ndarray | None = None
        self._after: np.ndarray | None = None
        self._done_once = False

    def _compute_after(self, doc: Document, before: np.ndarray | None) -> np.ndarray | None:
        raise NotImplementedError

    def do(self, doc: Document) -> None:
        if not self._done_once:
            before = doc.get_landmarks(self.clip_id, self.frame_index)
            after = self._compute_after(doc, before)
            after = None if after is None else doc._check_frame_points(after)
            self._before, self._after = before, after
            self._done_once = True
        doc._put_frame(self.clip_id, self.frame_index, self._after)

    def undo(self, doc: Document) -> None:
        doc._put_frame(self.clip_id, self.frame_index, self._before)

    def merge(self, other: Command) -> bool:
        assert isinstance(other, _FrameCommand)
        self._after = other._after
        return True

    def is_noop(self) -> bool:
        return values_equal(self._before, self._after)


class SetLandmarks(_FrameCommand):
    """Set a whole frame's landmarks, or one point of it.

    Parameters
    ----------
    points : (n_points, 2) float64, or (2,) when ``point_index`` is given
        x then y; NaN marks a point not placed yet. A frame that is not labelled yet
        becomes labelled (its other points NaN when one point is set).
    """

    def __init__(self, clip_id: str, frame_index: int, points: Any, point_index: int | None = None):
        super().__init__(clip_id, frame_index)
        self.point_index = None if point_index is None else int(point_index)
        self.points = np.array(points, dtype=np.float64)
        if self.point_index is None:
            self.text = f"Set landmarks of frame {self.frame_index}"
        else:
            self.text = f"Set point {self.point_index}"

    def _compute_after(self, doc: Document, before: np.ndarray | None) -> np.ndarray:
        if self.point_index is None:
            return self.points
        doc.clip(self.clip_id)  # raises for an unknown clip before we build anything
        pts = doc._nan_frame() if before is None else before.copy()
        doc._check_point_index(self.point_index)
        if self.points.shape != (2,):
            raise ValueError(f"a point is (2,) x then y, got shape {self.points.shape}")
        pts[self.point_index] = self.points
        return pts


class MovePoint(_FrameCommand):
    """Move one or several points of a labelled frame; a drag merges into one step.

    Parameters
    ----------
    point_index : int or sequence of int
    xy : (2,) or (k, 2) float64
        The new positions (absolute, not deltas).
    """

    def __init__(self, clip_id: str, frame_index: int, point_index: Any, xy: Any):
        super().__init__(clip_id, frame_index)
        idx = np.atleast_1d(np.asarray(point_index, dtype=np.int64))
        self.point_indices = tuple(int(i) for i in idx)
        self.xy = np.array(xy, dtype=np.float64).reshape(len(self.point_indices), 2)
        self.merge_key = ("move_point", clip_id, self.frame_index, self.point_indices)
        if len(self.point_indices) == 1:
            self.text = f"Move point {self.point_indices[0]}"
        else:
            self.text = f"Move {len(self.point_indices)} points"

    def _compute_after(self, doc: Document, before: np.ndarray | None) -> np.ndarray:
        if before is None:
            raise ValueError(
                f"frame {self.frame_index} of clip {self.clip_id!r} is not labelled; "
                "add it before moving its points"
            )
        for i in self.point_indices:
            doc._check_point_index(i)
        pts = before.copy()
        pts[list(self.point_indices)] = self.xy
        return pts


class AddLabelledFrame(_FrameCommand):
    """Start labelling a frame: its points (default all NaN, nothing placed yet)."""

    def __init__(self, clip_id: str, frame_index: int, points: Any = None):
        super().__init__(clip_id, frame_index)
        self.points = None if points is None else np.array(points, dtype=np.float64)
        self.text = f"Add labelled frame {self.frame_index}"

    def _compute_after(self, doc: Document, before: np.ndarray | None) -> np.ndarray:
        if before is not None:
            raise ValueError(
                f"frame {self.frame_index} of clip {self.clip_id!r} is already labelled"
            )
        doc.clip(self.clip_id)
        return doc._nan_frame() if self.points is None else self.points


class RemoveLabelledFrame(_FrameCommand):
    """Remove a labelled frame (its landmarks come back on undo)."""

    def __init__(self, clip_id: str, frame_index: int):
        super().__init__(clip_id, frame_index)
        self.text = f"Remove labelled frame {self.frame_index}"

    def _compute_after(self, doc: Document, before: np.ndarray | None) -> None:
        if before is None:
            raise ValueError(f"frame {self.frame_index} of clip {self.clip_id!r} is not labelled")
        return None


class ImportLandmarks(Command):
    """Set many frames of one clip at once (an imported landmark file, an auto-landmarker).

    Parameters
    ----------
    frames : mapping of frame index to (n_points, 2) float64
    replace : bool
        When False, frames that are already labelled are left as they are.
    """

    def __init__(
        self,
        clip_id: str,
        frames: Mapping[int, Any],
        replace: bool = True,
        text: str | None = None,
    ):
        self.clip_id = clip_id
        self.frames = {int(k): np.array(v, dtype=np.float64) for k, v in frames.items()}
        self.replace = bool(replace)
        self.text = text or f"Import landmarks ({len(self.frames)} frames)"
        self._before: dict[int, np.ndarray | None] = {}
        self._after: dict[int, np.ndarray] = {}
        self._done_once = False

    def do(self, doc: Document) -> None:
        if not self._done_once:
            doc.clip(self.clip_id)
            after: dict[int, np.ndarray] = {}
            before: dict[int, np.ndarray | None] = {}
            for f in sorted(self.frames):
                old = doc.get_landmarks(self.clip_id, f)
                if old is not None and not self.replace:
                    continue
                doc._check_frame_index(self.clip_id, f)
                after[f] = doc._check_frame_points(self.frames[f], f"frame {f}")
                before[f] = old
            self._before, self._after, self._done_once = before, after, True
        for f, pts in self._after.items():
            doc._put_frame(self.clip_id, f, pts)

    def undo(self, doc: Document) -> None:
        for f, pts in self._before.items():
            doc._put_frame(self.clip_id, f, pts)

    def is_noop(self) -> bool:
        return all(values_equal(self._before[f], self._after[f]) for f in self._after)


# ====================================================================== clips
class AddClip(Command):
    """Add a clip (at the end, or at ``position``)."""

    def __init__(self, clip: Clip, position: int | None = None):
        self.clip = clip
        self.position = position
        self.text = f"Add clip {clip.id}"

    def do(self, doc: Document) -> None:
        doc._insert_clip(self.clip, self.position)

    def undo(self, doc: Document) -> None:
        doc._delete_clip(self.clip.id)


class RemoveClip(Command):
    """Remove a clip with its labelled frames and its track (all restored on undo)."""

    def __init__(self, clip_id: str):
        self.clip_id = clip_id
        self.text = f"Remove clip {clip_id}"
        self._saved: tuple | None = None

    def do(self, doc: Document) -> None:
        self._saved = doc._delete_clip(self.clip_id)

    def undo(self, doc: Document) -> None:
        assert self._saved is not None
        clip, position, frames, track = self._saved
        doc._insert_clip(clip, position, frames, track)


class UpdateClip(Command):
    """Change a clip's path, person, fps or frame count (its id stays)."""

    def __init__(self, clip_id: str, **fields: Any):
        self.clip_id = clip_id
        self.fields = fields
        self.text = f"Edit clip {clip_id}"
        self._before: Clip | None = None
        self._after: Clip | None = None

    def do(self, doc: Document) -> None:
        if self._before is None:
            self._before = doc.clip(self.clip_id)
            self._after = doc._updated_clip(self._before, **self.fields)
        doc._replace_clip(self._after)

    def undo(self, doc: Document) -> None:
        doc._replace_clip(self._before)

    def is_noop(self) -> bool:
        return self._before == self._after


# ====================================================================== tracks, models
class SetTrack(Command):
    """Set (or with ``None`` remove) the track of a clip."""

    def __init__(self, clip_id: str, track: Track | None, text: str | None = None):
        self.clip_id = clip_id
        self.track = track
        self.text = text or (
            f"Track clip {clip_id}" if track is not None else f"Remove track of {clip_id}"
        )
        self._before: Track | None = None
        self._done_once = False

    def do(self, doc: Document) -> None:
        if not self._done_once:
            doc.clip(self.clip_id)
            self._before = doc.tracks.get(self.clip_id)
            self._done_once = True
        doc._put_track(self.clip_id, self.track)

    def undo(self, doc: Document) -> None:
        doc._put_track(self.clip_id, self._before)

    def is_noop(self) -> bool:
        return values_equal(self._before, self.track)


class AddModel(Command):
    """Add a model reference; with ``replace=True`` an existing one of that name is replaced."""

    def __init__(self, ref: ModelRef, replace: bool = False):
        self.ref = ref
        self.replace = replace
        self.text = f"Add model {ref.name}"
        self._before: tuple | None = None
        self._done_once = False

    def do(self, doc: Document) -> None:
        if not self._done_once:
            if self.ref.name in doc.models and not self.replace:
                raise ValueError(f"there is already a model named {self.ref.name!r}")
            self._done_once = True
        self._before = doc._delete_model(self.ref.name) if self.ref.name in doc.models else None
        position = None if self._before is None else self._before[1]
        doc._insert_model(self.ref, position)

    def undo(self, doc: Document) -> None:
        doc._delete_model(self.ref.name)
        if self._before is not None:
            doc._insert_model(*self._before)


class RemoveModel(Command):
    """Remove a model reference (the file on disk is not touched)."""

    def __init__(self, name: str):
        self.name = name
        self.text = f"Remove model {name}"
        self._saved: tuple | None = None

    def do(self, doc: Document) -> None:
        if self.name not in doc.models:
            raise KeyError(f"no model named {self.name!r}")
        self._saved = doc._delete_model(self.name)

    def undo(self, doc: Document) -> None:
        assert self._saved is not None
        doc._insert_model(*self._saved)


# ====================================================================== manipulation, template
class SetManipulation(Command):
    """Change manipulation settings: ``SetManipulation("shape_gain", 1.5)`` or, for several
    fields at once, ``SetManipulation.fields(shape_gain=1.5, appearance_gain=0.5)``.

    Consecutive changes of the same field(s) merge (a slider sweep). ``merge_key`` can be
    given to merge more narrowly, e.g. per mode for the per-mode sliders.
    """

    def __init__(self, field: str, value: Any, merge_key: Hashable | None = None):
        self._init({field: value}, merge_key)

    @classmethod
    def fields(cls, merge_key: Hashable | None = None, **changes: Any) -> SetManipulation:
        self = cls.__new__(cls)
        self._init(changes, merge_key)
        return self

    def _init(self, changes: dict[str, Any], merge_key: Hashable | None) -> None:
        if not changes:
            raise ValueError("SetManipulation needs at least one field")
        self.changes = dict(changes)
        names = tuple(sorted(self.changes))
        self.merge_key = merge_key if merge_key is not None else ("manipulation", names)
        self.text = "Change " + ", ".join(n.replace("_", " ") for n in names)
        self._before: Manipulation | None = None
        self._after: Manipulation | None = None

    def do(self, doc: Document) -> None:
        if self._before is None:
            self._before = doc.manipulation
            self._after = doc.manipulation.replace(**self.changes)
        doc._put_manipulation(self._after)

    def undo(self, doc: Document) -> None:
        doc._put_manipulation(self._before)

    def merge(self, other: Command) -> bool:
        assert isinstance(other, SetManipulation)
        self._after = other._after
        return True

    def is_noop(self) -> bool:
        return self._before == self._after


class SetTemplate(Command):
    """Change the template. Refused while landmarks or tracks of another point count exist."""

    def __init__(self, template: Template):
        self.template = template
        self.text = f"Use template {template.name}"
        self._before: Template | None = None

    def do(self, doc: Document) -> None:
        if self._before is None:
            self._before = doc.template
        doc._put_template(self.template)

    def undo(self, doc: Document) -> None:
        doc._put_template(self._before)

    def is_noop(self) -> bool:
        return self._before is self.template


# ====================================================================== the stack
class UndoStack:
    """The history of one document.

    Parameters
    ----------
    target : Document
        What commands act on; its ``batch()`` wraps every change so listeners hear each
        distinct event once, after the stack is consistent.
    on_change : callable, optional
        Called (inside the batch) after every change of the stack or of the state.
    merge_window_s : float
        Consecutive same-key commands merge when pushed within this many seconds of the
        previous one. ``0`` turns time-based merging off (strokes still merge).
    clock : callable
        Seconds, monotonic; injectable for tests.
    limit : int or None
        Keep at most this many undo steps.
    """

    def __init__(
        self,
        target: Any,
        *,
        on_change: Callable[[], None] | None = None,
        merge_window_s: float = 1.0,
        clock: Callable[[], float] = time.monotonic,
        limit: int | None = 1000,
    ):
        self._target = target
        self._on_change = on_change
        self.merge_window_s = float(merge_window_s)
        self._clock = clock
        self.limit = limit
        self._commands: list[Command] = []
        self._index = 0  # number of applied commands
        self._clean: int | None = 0  # index at which the state equals the saved one
        self._sealed = True  # the top command may not absorb the next push
        self._last_push = -float("inf")
        self._stroke: MacroCommand | None = None
        self._stroke_depth = 0
        self._stroke_text: str | None = None

    # ------------------------------------------------------------------ queries
    @property
    def can_undo(self) -> bool:
        return self._index > 0

    @property
    def can_redo(self) -> bool:
        return self._index < len(self._commands)

    @property
    def undo_text(self) -> str:
        """Text of the step ``undo`` would undo; "" when there is none."""
        return self._commands[self._index - 1].text if self._index > 0 else ""

    @property
    def redo_text(self) -> str:
        return self._commands[self._index].text if self.can_redo else ""

    @property
    def index(self) -> int:
        """How many steps are applied (0 = the state the stack started from)."""
        return self._index

    def __len__(self) -> int:
        return len(self._commands)

    @property
    def commands(self) -> tuple[Command, ...]:
        return tuple(self._commands)

    @property
    def is_clean(self) -> bool:
        return self._clean is not None and self._clean == self._index

    @property
    def in_stroke(self) -> bool:
        return self._stroke_depth > 0

    # ------------------------------------------------------------------ clean state
    def set_clean(self) -> None:
        """Mark the current state as saved. Later merges never reach into it; an open
        stroke is closed (what follows it is a new step)."""
        with self._target.batch():
            self._end_stroke_now()
            self._clean = self._index
            self._sealed = True
            self._changed()

    def set_unclean(self) -> None:
        """Mark the document as never saved in any reachable state (e.g. recovered)."""
        with self._target.batch():
            self._clean = None
            self._changed()

    def clear(self) -> None:
        """Forget the history (the current state stays and becomes clean)."""
        with self._target.batch():
            self._end_stroke_now()
            self._commands.clear()
            self._index = 0
            self._clean = 0
            self._sealed = True
            self._changed()

    def seal(self) -> None:
        """The next push starts a new undo step even if it could merge."""
        self._sealed = True

    # ------------------------------------------------------------------ push / undo / redo
    def push(self, cmd: Command) -> None:
        """Do ``cmd`` and record it (merged into the previous step when it may).

        If ``do`` raises, nothing is recorded (commands check before they change state).
        A command that changed nothing is not recorded.
        """
        with self._target.batch():
            cmd.do(self._target)
            now = self._clock()
            if self._stroke_depth:
                self._push_in_stroke(cmd)
            elif not cmd.is_noop() or self._may_merge(cmd, now):
                self._push_step(cmd, now)
            self._last_push = now
            self._changed()

    def _may_merge(self, cmd: Command, now: float) -> bool:
        if self._sealed or self._index == 0 or self._index != len(self._commands):
            return False
        if self.merge_window_s <= 0 or now - self._last_push > self.merge_window_s:
            return False
        return _can_merge(self._commands[self._index - 1], cmd)

    def _push_step(self, cmd: Command, now: float) -> None:
        if self._may_merge(cmd, now):
            top = self._commands[self._index - 1]
            if top.merge(cmd):
                if top.is_noop():  # e.g. a slider swept back to where it started
                    self._commands.pop()
                    self._index -= 1
                    self._sealed = True
                return
        self._record(cmd)
        self._sealed = False

    def _record(self, cmd: Command) -> None:
        del self._commands[self._index :]
        if self._clean is not None and self._clean > self._index:
            self._clean = None  # the saved state was in the discarded redo branch
        self._commands.append(cmd)
        self._index += 1
        if self.limit is not None and len(self._commands) > self.limit:
            drop = len(self._commands) - self.limit
            del self._commands[:drop]
            self._index -= drop
            if self._clean is not None:
                self._clean = self._clean - drop if self._clean >= drop else None

    def undo(self) -> None:
        """Undo the last step (an open stroke is closed first)."""
        with self._target.batch():
            self._end_stroke_now()
            if self._index == 0:
                return
            self._index -= 1
            self._commands[self._index].undo(self._target)
            self._sealed = True
            self._changed()

    def redo(self) -> None:
        with self._target.batch():
            self._end_stroke_now()
            if not self.can_redo:
                return
            self._commands[self._index].do(self._target)
            self._index += 1
            self._sealed = True
            self._changed()

    # ------------------------------------------------------------------ strokes
    def begin_stroke(self, text: str | None = None) -> None:
        """Start a stroke: every push until the matching :meth:`end_stroke` is one undo
        step (named ``text``, or after its first command). Strokes nest."""
        self._stroke_depth += 1
        if self._stroke_depth == 1:
            self._stroke = None
            self._stroke_text = text

    def end_stroke(self) -> None:
        """End the stroke begun by the matching :meth:`begin_stroke`.

        Does nothing when no stroke is open: an undo, redo, save or clear in the middle of
        a drag closes the stroke early, and the mouse release that follows must not fail.
        """
        if self._stroke_depth == 0:
            return
        self._stroke_depth -= 1
        if self._stroke_depth == 0:
            with self._target.batch():
                self._close_stroke()
                self._changed()

    @contextlib.contextmanager
    def stroke(self, text: str | None = None) -> Iterator[None]:
        """``with stack.stroke("Drag point 12"): ...`` — begin_stroke/end_stroke."""
        self.begin_stroke(text)
        try:
            yield
        finally:
            self.end_stroke()

    def _push_in_stroke(self, cmd: Command) -> None:
        if self._stroke is None:
            if cmd.is_noop():
                return
            self._stroke = MacroCommand(self._stroke_text or "")
            self._stroke.add(cmd)
            self._record(self._stroke)
            self._sealed = True
        else:
            self._stroke.add(cmd)

    def _close_stroke(self) -> None:
        macro, self._stroke = self._stroke, None
        if macro is None:
            return
        assert self._commands[self._index - 1] is macro
        if macro.is_noop():
            self._commands.pop(self._index - 1)
            self._index -= 1
        elif len(macro.children) == 1 and self._stroke_text is None:
            self._commands[self._index - 1] = macro.children[0]
        self._sealed = True

    def _end_stroke_now(self) -> None:
        if self._stroke_depth:
            self._stroke_depth = 0
            self._close_stroke()

    def _changed(self) -> None:
        if self._on_change is not None:
            self._on_change()
