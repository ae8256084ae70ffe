"""Live mode: track a face from a camera, manipulate it and re-render it, frame by frame.

One frame of a :class:`LiveSession`:

1. the newest frame from the source (:class:`studio.io.camera.CameraSource` captures in its
   own thread; frames the loop was too slow to take are dropped and counted),
2. the fit, started from the previous frame's fit, re-initialised from the face detector
   when tracking is lost (:class:`studio.pipeline.track.Tracker`),
3. the colour appearance under the fitted shape, the manipulation with the settings in force
   at the frame's time (:class:`LiveSettings`, changed by the GUI, hotkeys or a
   :class:`Schedule`; :func:`studio.core.manipulate.manipulate_frame`),
4. the rendering of the manipulated face onto a plain background (moderngl, or the CPU
   renderer),
5. the hand-off to the sinks: *participant* sinks (the participant's window, a virtual
   camera) get a :class:`ParticipantFrame`, *monitor* sinks (the experimenter's window) a
   :class:`MonitorFrame`, and the session log gets one CSV row.

Blindness
---------
The participant must never see the raw camera image, not for one frame. This is structural:

* the participant image is drawn by the face renderer onto a canvas filled with the
  background colour (``frame=None``); camera pixels are never an input of that drawing;
* participant sinks receive only :class:`ParticipantFrame` objects, which refuse to be made
  anywhere but in this module's render path (a private token), and whose image is a
  read-only array that shares no memory with the camera frame;
* when tracking is lost, the fit or the renderer fails, or the camera drops or errors, the
  participant gets the last good rendered frame again (``held``), or, before the first good
  fit, the model's mean face rendered at the last known pose. Nothing else is ever sent.

Timing
------
Every frame carries ``capture_ts`` (``time.perf_counter()`` when the capture thread published
it) and ``render_ts`` (when the participant image was complete), so the latency in the log
is measured. The session time a schedule runs on is the media time ``index / fps`` for a
video file (deterministic) and wall time since the first frame for a camera.

References
----------
B.-J. Theobald, I. Matthews, M. Mangini, J. R. Spies, T. R. Brick, J. F. Cohn and S. M.
Boker (2009). Mapping and manipulating facial expression. Language and Speech 52(2-3),
sec. 5 (the real-time system used in videoconference experiments).
"""

from __future__ import annotations

import csv
import dataclasses
import json
import math
import os
import threading
import time
from collections import deque
from collections.abc import Callable, Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Protocol

import numpy as np

from studio.core.manipulate import (
    TRANSFER_MODES,
    Manipulation,
    ManipulationState,
    Transfer,
    ease,
    finite_float,
    manipulate_frame,
    prepare,
)
from studio.core.model import AAM
from studio.core.threads import acquire_blas_limit, release_blas_limit
from studio.errors import StudioError, VideoError
from studio.io.camera import CameraSource, CapturedFrame

__all__ = [
    "GAIN_KEYS",
    "LOG_COLUMNS",
    "SETTING_KEYS",
    "Condition",
    "FrameSource",
    "LiveSession",
    "LiveSettings",
    "LiveSummary",
    "LiveValues",
    "MonitorFrame",
    "ParticipantFrame",
    "Schedule",
    "ScheduleEntry",
    "ScheduleError",
    "SessionLog",
    "SettingsFrame",
    "VirtualCameraSink",
    "VirtualCameraUnavailable",
    "default_conditions",
    "ease",
    "read_log",
]

GAIN_KEYS = ("shape_gain", "appearance_gain", "pose_gain")
SETTING_KEYS = (*GAIN_KEYS, "target", "transfer", "condition")
LOG_COLUMNS = (
    "frame",
    "capture_ts",
    "render_ts",
    "latency_ms",
    "fit_ms",
    "render_ms",
    "lost",
    "dropped_so_far",
    "shape_gain",
    "appearance_gain",
    "pose_gain",
    "target",
    "transfer",
    "condition",
    "t_s",
    "held",
    "fade",
    "event",
)
"""Columns of the session log: the first 14 are the frame's record and the settings in
force; ``t_s`` is the session time, ``held`` 1 when the participant got a held frame,
``fade`` the weight of the current identity during a cross-fade (1 otherwise) and ``event``
the setting changes applied at this frame."""

SCHEDULE_FORMAT = "studio-live-schedule"
SCHEDULE_VERSION = 1
DEFAULT_BACKGROUND = (0, 0, 0)


class ScheduleError(StudioError):
    """A condition schedule file is malformed (names the file and the entry)."""


# ============================================================================ settings


def _target_name(v: Any) -> str | None:
    if v is None or v is False:
        return None
    if not isinstance(v, str):
        raise ValueError(f"target must be a model name or null, got {v!r}")
    v = v.strip()
    return v or None


@dataclass(frozen=True)
class LiveValues:
    """The live settings at one moment.

    Attributes
    ----------
    shape_gain, appearance_gain, pose_gain : float
        Gains (1 as tracked, 0 the mean, above 1 exaggerated).
    target : str or None
        Name of the target model the face is carried onto; None for the tracked person's
        own face.
    transfer : "copy" or "map"
        How the face is carried onto the target (used only with a target).
    condition : str
        Label of the condition in force (for the log), "" when none was named.
    """

    shape_gain: float = 1.0
    appearance_gain: float = 1.0
    pose_gain: float = 1.0
    target: str | None = None
    transfer: str = "copy"
    condition: str = ""

    def __post_init__(self) -> None:
        s = object.__setattr__
        for k in GAIN_KEYS:
            s(self, k, finite_float(getattr(self, k), k))
        s(self, "target", _target_name(self.target))
        if self.transfer not in TRANSFER_MODES:
            raise ValueError(f"transfer must be 'copy' or 'map', got {self.transfer!r}")
        s(self, "condition", "" if self.condition is None else str(self.condition))

    @property
    def identity(self) -> tuple[str | None, str | None]:
        """``(target, transfer)``, or ``(None, None)`` for the own face."""
        return (self.target, self.transfer) if self.target else (None, None)

    def replace(self, **changes: Any) -> LiveValues:
        check_setting_keys(changes)
        return dataclasses.replace(self, **changes)

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    @classmethod
    def coerce(cls, value: Any) -> LiveValues:
        """From a LiveValues, a dict of settings, a manipulation (``studio.core.manipulate``
        or the document's: its gains and transfer), or None (defaults)."""
        if value is None:
            return cls()
        if isinstance(value, cls):
            return value
        if isinstance(value, LiveSettings):
            return value.values
        if isinstance(value, Mapping):
            check_setting_keys(value)
            return cls(**dict(value))
        if isinstance(value, Manipulation) or hasattr(value, "to_dict"):
            d = value.to_dict()
            return cls(
                shape_gain=d.get("shape_gain", 1.0),
                appearance_gain=d.get("appearance_gain", 1.0),
                pose_gain=d.get("pose_gain", 1.0),
                target=d.get("transfer_target"),
                transfer=d.get("transfer_mode", "copy"),
            )
        raise TypeError(f"cannot read live settings from {type(value).__name__}")


def check_setting_keys(changes: Mapping[str, Any]) -> None:
    unknown = sorted(set(changes) - set(SETTING_KEYS))
    if unknown:
        raise ValueError(
            f"unknown live setting(s) {', '.join(unknown)} (known: {', '.join(SETTING_KEYS)})"
        )


@dataclass(frozen=True)
class SettingsFrame:
    """The settings one frame is rendered with (from :meth:`LiveSettings.advance`).

    Attributes
    ----------
    t : float
        Session time of the frame (s).
    values : LiveValues
        Gains as interpolated at ``t``; the identity being faded in (or in force).
    fade_from : (target, transfer) or None
        During an identity cross-fade, the identity being faded out.
    fade : float
        Weight of ``values.identity`` in the cross-fade (1 when there is none).
    events : tuple of str
        Descriptions of the changes applied at this frame.
    """

    t: float
    values: LiveValues
    fade_from: tuple[str | None, str | None] | None = None
    fade: float = 1.0
    events: tuple[str, ...] = ()


@dataclass(frozen=True)
class _Change:
    changes: dict[str, Any]
    transition_s: float
    condition: str | None
    origin: str
    t: float | None  # None: at the next frame


@dataclass
class _GainRamp:
    # Not core's Ramp: a change with no transition (duration 0) takes effect at its own
    # time t0, where a clip's Ramp still holds from_gain at start_s. Same curve (ease).
    start: float
    end: float
    t0: float = 0.0
    duration: float = 0.0

    def value(self, t: float) -> float:
        if self.duration <= 0.0 or t >= self.t0 + self.duration:
            return self.end
        return self.start + (self.end - self.start) * ease((t - self.t0) / self.duration)


def _describe(change: _Change) -> str:
    parts = [f"{k}={'' if v is None else v}" for k, v in change.changes.items()]
    head = change.origin + (f":{change.condition}" if change.condition else "")
    tail = f" over {change.transition_s:g}s" if change.transition_s > 0 else ""
    return f"{head} {' '.join(parts)}{tail}".strip()


class LiveSettings:
    """Thread-safe live settings with smooth transitions.

    The GUI (or a hotkey, or any thread) calls :meth:`request` / :meth:`set`; the changes
    take effect at the next frame the session processes (:meth:`advance`), so every frame
    is rendered with one consistent set of settings and the log says at which frame each
    change took effect. A :class:`Schedule` adds changes at given session times.

    Gains move from their value at the change to the new value along :func:`ease` over
    ``transition_s`` seconds; a change of identity (target or transfer) cross-fades the two
    renderings over the same time. A label (``condition``) switches at the change.

    Parameters
    ----------
    initial : LiveValues, dict or None
    schedule : Schedule, optional
    """

    def __init__(self, initial: Any = None, schedule: Schedule | None = None):
        v = LiveValues.coerce(initial)
        self._lock = threading.RLock()
        self._ramps = {k: _GainRamp(getattr(v, k), getattr(v, k)) for k in GAIN_KEYS}
        self._dest = v
        self._fade_from: tuple[str | None, str | None] | None = None
        self._fade_t0 = 0.0
        self._fade_d = 0.0
        self._pending: list[_Change] = []
        self._timeline: list[_Change] = []
        self._next = 0
        self._listeners: list[Callable[[LiveValues], None]] = []
        if schedule is not None:
            self.set_schedule(schedule)

    # -- any thread -----------------------------------------------------------------------
    @property
    def values(self) -> LiveValues:
        """The settings being moved to (the end values of any transition in progress)."""
        with self._lock:
            return self._dest

    def request(
        self,
        changes: Mapping[str, Any],
        transition_s: float = 0.0,
        condition: str | None = None,
        origin: str = "api",
    ) -> None:
        """Change settings at the next frame, over ``transition_s`` seconds."""
        ch = self._make_change(changes, transition_s, condition, origin, None)
        with self._lock:
            self._pending.append(ch)

    def set(self, **changes: Any) -> None:
        """Change settings at the next frame without a transition (sliders)."""
        self.request(changes, 0.0, None, "gui")

    def set_schedule(self, schedule: Schedule) -> None:
        """Add the schedule's timeline (changes at given session times)."""
        items = [
            self._make_change(e.changes, e.transition_s, e.condition, "schedule", e.t)
            for e in schedule.timeline
        ]
        with self._lock:
            self._timeline = sorted(self._timeline[self._next :] + items, key=lambda c: c.t)
            self._next = 0

    def subscribe(self, callback: Callable[[LiveValues], None]) -> None:
        """Call ``callback(values)`` (on the session's thread) after changes take effect."""
        self._listeners.append(callback)

    def _make_change(self, changes, transition_s, condition, origin, t) -> _Change:
        changes = dict(changes)
        check_setting_keys(changes)
        if "condition" in changes:
            label = changes.pop("condition")
            condition = condition if condition is not None else label
        self._dest.replace(**changes)  # validates the values
        d = finite_float(transition_s, "transition_s")
        if d < 0:
            raise ValueError(f"transition_s must be >= 0, got {d}")
        return _Change(changes, d, condition, origin, t)

    # -- the session's thread -------------------------------------------------------------
    def value_at(self, t: float) -> SettingsFrame:
        """The settings at time ``t`` without applying anything new."""
        with self._lock:
            return self._evaluate(t, ())

    def advance(self, t: float) -> SettingsFrame:
        """Apply the scheduled changes due by ``t`` and the pending requests, and return the
        settings for a frame at session time ``t``."""
        events: list[str] = []
        with self._lock:
            while self._next < len(self._timeline) and self._timeline[self._next].t <= t:
                ch = self._timeline[self._next]
                self._next += 1
                self._apply(ch, float(ch.t))
                events.append(_describe(ch))
            pending, self._pending = self._pending, []
            for ch in pending:
                self._apply(ch, t)
                events.append(_describe(ch))
            frame = self._evaluate(t, tuple(events))
            dest = self._dest
        if events:
            for cb in list(self._listeners):
                cb(dest)
        return frame

    def _fade_weight(self, t: float) -> float:
        if self._fade_from is None or self._fade_d <= 0:
            return 1.0
        return ease((t - self._fade_t0) / self._fade_d)

    def _apply(self, ch: _Change, t: float) -> None:
        d = ch.transition_s
        new = self._dest.replace(**ch.changes)
        if ch.condition is not None:
            new = new.replace(condition=ch.condition)
        elif ch.origin == "gui":
            new = new.replace(condition="manual")
        for k in GAIN_KEYS:
            if k in ch.changes:
                r = self._ramps[k]
                self._ramps[k] = _GainRamp(r.value(t), getattr(new, k), t, d)
        if new.identity != self._dest.identity:
            if d > 0:
                # fade out whichever identity dominates now
                w = self._fade_weight(t)
                old = self._dest.identity
                if self._fade_from is not None and w < 0.5:
                    old = self._fade_from
                self._fade_from, self._fade_t0, self._fade_d = old, t, d
                if old == new.identity:
                    self._fade_from = None
            else:
                self._fade_from = None
        self._dest = new

    def _evaluate(self, t: float, events: tuple[str, ...]) -> SettingsFrame:
        w = self._fade_weight(t)
        fade_from = self._fade_from if w < 1.0 else None
        if w >= 1.0:
            self._fade_from = None
        gains = {k: self._ramps[k].value(t) for k in GAIN_KEYS}
        values = dataclasses.replace(self._dest, **gains)
        return SettingsFrame(float(t), values, fade_from, 1.0 if fade_from is None else w, events)


# ============================================================================ schedule


@dataclass(frozen=True)
class Condition:
    """A named set of settings (a hotkey, a button, a schedule entry)."""

    name: str
    changes: dict[str, Any]
    transition_s: float = 0.0


@dataclass(frozen=True)
class ScheduleEntry:
    """A change at session time ``t`` (s): ``changes`` over ``transition_s`` seconds."""

    t: float
    changes: dict[str, Any]
    transition_s: float = 0.0
    condition: str | None = None


@dataclass
class Schedule:
    """A condition schedule: named conditions (hotkeys 1-9 in order) and a timeline.

    File format (JSON), either a plain list (the timeline)::

        [{"t": 0, "set": {"shape_gain": 1.0}, "name": "baseline"},
         {"t": 30, "set": {"shape_gain": 1.3}, "transition_s": 2, "name": "exaggerated"},
         {"t": 60, "condition": "baseline", "transition_s": 2}]

    or an object ``{"format": "studio-live-schedule", "version": 1, "conditions": {name:
    {"set": {...}, "transition_s": d}}, "timeline": [...]}``. ``set`` takes the keys of
    :data:`SETTING_KEYS` (``target``: a target model's name or null for the own face;
    ``transfer``: "copy" or "map"). A timeline entry names a condition with ``"condition"``
    (its settings) or gives its own ``"set"`` (and an optional ``"name"``, which also makes
    it a named condition).
    """

    timeline: list[ScheduleEntry] = field(default_factory=list)
    conditions: dict[str, Condition] = field(default_factory=dict)
    path: Path | None = None

    @classmethod
    def load(cls, path: str | Path) -> Schedule:
        path = Path(path)
        try:
            obj = json.loads(path.read_text(encoding="utf-8"))
        except FileNotFoundError:
            raise ScheduleError("schedule file not found", path) from None
        except (OSError, UnicodeDecodeError) as e:
            raise ScheduleError(f"cannot read the schedule ({e})", path) from None
        except json.JSONDecodeError as e:
            raise ScheduleError(f"not valid JSON ({e.msg})", path, e.lineno) from None
        return cls.from_json(obj, path)

    @classmethod
    def from_json(cls, obj: Any, path: str | Path | None = None) -> Schedule:
        where = None if path is None else Path(path)

        def fail(msg: str) -> ScheduleError:
            return ScheduleError(msg, where)

        conditions: dict[str, Condition] = {}
        if isinstance(obj, list):
            timeline_raw = obj
        elif isinstance(obj, dict):
            fmt = obj.get("format", SCHEDULE_FORMAT)
            if fmt != SCHEDULE_FORMAT:
                raise fail(f"format is {fmt!r}, expected {SCHEDULE_FORMAT!r}")
            ver = obj.get("version", SCHEDULE_VERSION)
            if not isinstance(ver, int) or ver > SCHEDULE_VERSION:
                raise fail(f"schedule version {ver!r} is newer than this studio reads")
            unknown = set(obj) - {"format", "version", "conditions", "timeline"}
            if unknown:
                raise fail(f"unknown key(s) {', '.join(sorted(unknown))}")
            raw = obj.get("conditions", {})
            if isinstance(raw, dict):
                raw = [
                    {"name": k, **(v if isinstance(v, dict) else {"set": v})}
                    for k, v in raw.items()
                ]
            if not isinstance(raw, list):
                raise fail("'conditions' must be an object or a list")
            for i, c in enumerate(raw):
                cond = _parse_condition(c, f"condition {i + 1}", fail)
                if cond.name in conditions:
                    raise fail(f"condition {cond.name!r} is defined twice")
                conditions[cond.name] = cond
            timeline_raw = obj.get("timeline", [])
            if not isinstance(timeline_raw, list):
                raise fail("'timeline' must be a list")
        else:
            raise fail("a schedule is a JSON list of entries or an object with a 'timeline'")
        timeline: list[ScheduleEntry] = []
        for i, e in enumerate(timeline_raw):
            what = f"entry {i + 1}"
            if not isinstance(e, dict):
                raise fail(f"{what} must be an object, got {type(e).__name__}")
            unknown = set(e) - {"t", "set", "transition_s", "name", "condition"}
            if unknown:
                raise fail(f"{what}: unknown key(s) {', '.join(sorted(unknown))}")
            if "t" not in e:
                raise fail(f"{what} has no 't' (seconds from the start of the session)")
            try:
                t = finite_float(e["t"], "t")
            except ValueError as ex:
                raise fail(f"{what}: {ex}") from None
            if t < 0:
                raise fail(f"{what}: t must be >= 0, got {t:g}")
            ref = e.get("condition")
            if ref is not None and "set" not in e:
                if ref not in conditions:
                    raise fail(f"{what}: no condition named {ref!r}")
                base = conditions[ref]
                trans = e.get("transition_s", base.transition_s)
                cond = _parse_condition(
                    {"name": ref, "set": base.changes, "transition_s": trans}, what, fail
                )
            else:
                name = e.get("name", ref)
                cond = _parse_condition(
                    {
                        "name": name or "",
                        "set": e.get("set"),
                        "transition_s": e.get("transition_s", 0),
                    },
                    what,
                    fail,
                    need_name=False,
                )
                if name and name not in conditions:
                    conditions[name] = cond
            timeline.append(
                ScheduleEntry(t, dict(cond.changes), cond.transition_s, cond.name or None)
            )
        if any(b.t < a.t for a, b in zip(timeline, timeline[1:])):
            raise fail("timeline entries must be in order of 't'")
        return cls(timeline, conditions, where)

    def to_json(self) -> dict[str, Any]:
        return {
            "format": SCHEDULE_FORMAT,
            "version": SCHEDULE_VERSION,
            "conditions": {
                c.name: {"set": c.changes, "transition_s": c.transition_s}
                for c in self.conditions.values()
            },
            "timeline": [
                {
                    "t": e.t,
                    "set": e.changes,
                    "transition_s": e.transition_s,
                    **({"name": e.condition} if e.condition else {}),
                }
                for e in self.timeline
            ],
        }

    def targets(self) -> set[str]:
        """Names of the target models the schedule refers to."""
        out = set()
        for ch in [
            *(c.changes for c in self.conditions.values()),
            *(e.changes for e in self.timeline),
        ]:
            t = _target_name(ch.get("target"))
            if t:
                out.add(t)
        return out


def _parse_condition(c: Any, what: str, fail, need_name: bool = True) -> Condition:
    if not isinstance(c, dict):
        raise fail(f"{what} must be an object")
    name = c.get("name", "")
    if not isinstance(name, str) or (need_name and not name.strip()):
        raise fail(f"{what}: a condition needs a name")
    changes = c.get("set")
    if not isinstance(changes, dict):
        raise fail(f"{what}: 'set' must be an object of settings")
    try:
        check_setting_keys(changes)
        LiveValues().replace(**{k: v for k, v in changes.items() if k != "condition"})
        d = finite_float(c.get("transition_s", 0) or 0, "transition_s")
    except ValueError as ex:
        raise fail(f"{what}: {ex}") from None
    if d < 0:
        raise fail(f"{what}: transition_s must be >= 0, got {d:g}")
    changes = {k: v for k, v in changes.items() if k != "condition"}
    return Condition(name.strip(), changes, d)


def default_conditions(target_names: Sequence[str] = ()) -> dict[str, Condition]:
    """Conditions for hotkeys 1-9 when no schedule names any: as tracked, attenuated,
    exaggerated, the mean face, head still; then copy and map onto each target."""
    base = {"shape_gain": 1.0, "appearance_gain": 1.0, "pose_gain": 1.0, "target": None}
    out = [
        Condition("as tracked", dict(base)),
        Condition("attenuated", {**base, "shape_gain": 0.5, "appearance_gain": 0.5}, 0.5),
        Condition("exaggerated", {**base, "shape_gain": 1.3, "appearance_gain": 1.3}, 0.5),
        Condition("mean face", {**base, "shape_gain": 0.0, "appearance_gain": 0.0}, 0.5),
        Condition("head still", {**base, "pose_gain": 0.0}, 0.5),
    ]
    for name in target_names:
        for mode in TRANSFER_MODES:
            out.append(
                Condition(f"{mode} to {name}", {**base, "target": name, "transfer": mode}, 1.0)
            )
    return {c.name: c for c in out[:9]}


# ============================================================================ outputs

_RENDERED = object()  # the token only the render path holds


@dataclass(frozen=True, eq=False)
class ParticipantFrame:
    """What the participant sees: an image drawn by the face renderer, nothing else.

    Only this module's render path can make one (a private token is checked), so a sink
    that takes ParticipantFrames cannot be handed the camera image.

    Attributes
    ----------
    image : (H, W, 3) uint8, read-only
    frame_index : int
        The source frame this output belongs to (processed at the same step).
    capture_ts, render_ts : float
        ``time.perf_counter()`` at capture of that frame and when this image was complete.
    held : bool
        True when this is the last good rendering again (or the neutral face) because
        tracking was lost or the frame could not be rendered.
    """

    image: np.ndarray
    frame_index: int
    capture_ts: float
    render_ts: float
    held: bool
    _origin: object = field(default=None, repr=False, compare=False)

    def __post_init__(self) -> None:
        if self._origin is not _RENDERED:
            raise TypeError("a ParticipantFrame is made only by the live session's renderer")
        if self.image.flags.writeable:
            raise TypeError("a ParticipantFrame's image must be read-only")

    @property
    def latency_ms(self) -> float:
        return 1e3 * (self.render_ts - self.capture_ts)


@dataclass(frozen=True, eq=False)
class MonitorFrame:
    """What the experimenter sees about one frame (the camera image included).

    Attributes
    ----------
    frame_index, capture_ts, render_ts : as in :class:`ParticipantFrame`
    camera : (H, W, 3) uint8, the raw camera frame (never for the participant)
    points : (n_points, 2) float64 or None, the fitted landmarks (None when lost)
    lost : bool
    output : ParticipantFrame, what the participant got for this frame
    settings : SettingsFrame
    fit_ms, render_ms, latency_ms : float
    fps : float, rendered frames per second over the last second or so
    dropped : int, frames the source dropped so far
    """

    frame_index: int
    capture_ts: float
    render_ts: float
    camera: np.ndarray
    points: np.ndarray | None
    lost: bool
    output: ParticipantFrame
    settings: SettingsFrame
    fit_ms: float
    render_ms: float
    latency_ms: float
    fps: float
    dropped: int


@dataclass
class LiveSummary:
    """Figures of a session (or of the session so far)."""

    frames: int = 0
    captured: int = 0
    dropped: int = 0
    lost: int = 0
    held: int = 0
    duration_s: float = 0.0
    fps: float = 0.0
    latency_ms: dict[str, float] = field(default_factory=dict)  # p50, p95, p99, max
    fit_ms: dict[str, float] = field(default_factory=dict)
    render_ms: dict[str, float] = field(default_factory=dict)
    renderer: str = ""
    ended: bool = False
    error: str | None = None
    notes: list[str] = field(default_factory=list)

    def format(self) -> str:
        def pct(d: dict[str, float]) -> str:
            if not d:
                return "n/a"
            return " / ".join(f"{d[k]:.1f}" for k in ("p50", "p95", "p99")) + " ms"

        lines = [
            f"frames rendered: {self.frames} (captured {self.captured}, dropped {self.dropped}, "
            f"tracking lost {self.lost})",
            f"fps: {self.fps:.1f} over {self.duration_s:.1f} s; renderer: {self.renderer}",
            f"capture-to-render latency p50 / p95 / p99: {pct(self.latency_ms)}",
            f"fit p50 / p95 / p99: {pct(self.fit_ms)}; render: {pct(self.render_ms)}",
        ]
        if self.error:
            lines.append(f"source error: {self.error}")
        lines += [f"note: {n}" for n in self.notes]
        return "\n".join(lines)


def percentiles(values: Iterable[float]) -> dict[str, float]:
    """``{"p50", "p95", "p99", "max", "mean"}`` of ``values`` (empty dict when empty)."""
    a = np.asarray(list(values), dtype=np.float64)
    if a.size == 0:
        return {}
    p = np.percentile(a, [50, 95, 99])
    return {"p50": p[0], "p95": p[1], "p99": p[2], "max": float(a.max()), "mean": float(a.mean())}


# ============================================================================ log


def _fmt(v: float, digits: int = 6) -> str:
    return f"{v:.{digits}f}" if math.isfinite(v) else ""


class SessionLog:
    """The session log: one CSV row per rendered frame (:data:`LOG_COLUMNS`).

    Rows are written as they come (flushed about once a second) to ``PATH.part`` beside
    the log; :meth:`close` moves it to ``PATH`` atomically, so a finished log is complete
    and an interrupted session leaves its rows in the ``.part`` file.
    """

    def __init__(self, path: str | Path, flush_every: int = 25):
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self.part = self.path.with_name(self.path.name + ".part")
        self._f = open(self.part, "w", newline="", encoding="utf-8")  # noqa: SIM115
        self._w = csv.writer(self._f)
        self._w.writerow(LOG_COLUMNS)
        self._n = 0
        self._flush_every = max(1, int(flush_every))
        self.rows = 0

    def write(self, mon: MonitorFrame) -> None:
        v = mon.settings.values
        out = mon.output
        self._w.writerow(
            [
                mon.frame_index,
                _fmt(mon.capture_ts),
                _fmt(mon.render_ts),
                _fmt(mon.latency_ms, 3),
                _fmt(mon.fit_ms, 3),
                _fmt(mon.render_ms, 3),
                int(mon.lost),
                mon.dropped,
                f"{v.shape_gain:.6g}",
                f"{v.appearance_gain:.6g}",
                f"{v.pose_gain:.6g}",
                v.target or "",
                v.transfer,
                v.condition,
                _fmt(mon.settings.t, 4),
                int(out.held),
                f"{mon.settings.fade:.4f}",
                "; ".join(mon.settings.events),
            ]
        )
        self.rows += 1
        self._n += 1
        if self._n >= self._flush_every:
            self._f.flush()
            self._n = 0

    @property
    def record_path(self) -> Path:
        """The session record beside the log: ``PATH.json``."""
        return self.path.with_name(self.path.name + ".json")

    def close(self, record: Mapping[str, Any] | None = None) -> None:
        """Finish the log; with ``record``, also write it (JSON) to :attr:`record_path`."""
        if self._f.closed:
            return
        self._f.flush()
        os.fsync(self._f.fileno())
        self._f.close()
        os.replace(self.part, self.path)
        if record is not None:
            from studio.io.atomic import write_json_atomic

            write_json_atomic(self.record_path, _jsonable(dict(record)))


def _jsonable(obj: Any) -> Any:
    if isinstance(obj, Mapping):
        return {str(k): _jsonable(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_jsonable(v) for v in obj]
    if isinstance(obj, np.ndarray):
        return _jsonable(obj.tolist())
    if isinstance(obj, np.generic):
        return _jsonable(obj.item())
    if isinstance(obj, float) and not math.isfinite(obj):
        return None
    if isinstance(obj, (str, int, float, bool)) or obj is None:
        return obj
    return str(obj)


def read_log(path: str | Path) -> list[dict[str, str]]:
    """The rows of a session log as dicts (strings, as written)."""
    with open(path, newline="", encoding="utf-8") as f:
        return list(csv.DictReader(f))


# ============================================================================ rendering


def project_appearance_cropped(model: AAM, rgb: np.ndarray, points: np.ndarray) -> np.ndarray:
    """:meth:`AAM.project_appearance` on the part of the frame round the face only.

    The model samples only inside the face, so a crop with a margin (a quarter of the face
    size, at least 8 px) gives the same parameters up to the resampling of the crop (when
    the face is larger than the model's base frame the image is shrunk first, and the
    shrink factor of a crop rounds slightly differently); on a 1280 x 720 camera frame it
    saves most of the work. rgb : (H, W, 3) uint8; points : (n_points, 2) -> (n_modes,)
    """
    pts = np.asarray(points, dtype=np.float64)
    h, w = rgb.shape[:2]
    lo, hi = pts.min(0), pts.max(0)
    margin = max(8.0, 0.25 * float((hi - lo).mean()))
    x0, y0 = (max(0, int(np.floor(v - margin))) for v in lo)
    x1 = min(w, int(np.ceil(hi[0] + margin)) + 1)
    y1 = min(h, int(np.ceil(hi[1] + margin)) + 1)
    if x1 - x0 < 2 or y1 - y0 < 2:
        return model.project_appearance(rgb, pts)
    crop = np.ascontiguousarray(rgb[y0:y1, x0:x1])
    return model.project_appearance(crop, pts - np.array([x0, y0], dtype=np.float64))


class _Renderer:
    """Draws one output model's face onto a plain canvas: GL or CPU, same call."""

    def __init__(self, kind: str, model: AAM, size: tuple[int, int], ctx: Any = None):
        self.kind = kind
        self.model = model
        self.width, self.height = size
        self.base_points = model.base.base_points
        self.triangles = model.template.triangles
        self.mask = model.base.mask
        self._gl = None
        if kind == "gl":
            from studio.render.gl import GLRenderer

            self._gl = GLRenderer(self.width, self.height, ctx=ctx)
            self._gl.set_mesh(self.base_points, self.triangles)

    def draw(
        self, dst_points: np.ndarray, texture: np.ndarray, feather_px: float, background
    ) -> np.ndarray:
        """(H, W, 3) uint8, a new array: the face over the background colour."""
        if self._gl is not None:
            self._gl.set_texture(texture, self.mask)
            return self._gl.render_composited(
                dst_points, None, feather_px=feather_px, background=background
            )
        from studio.core.render_cpu import render_composited

        return render_composited(
            texture,
            self.base_points,
            self.triangles,
            dst_points,
            None,
            feather_px=feather_px,
            tex_mask=self.mask,
            background=background,
            out_shape=(self.height, self.width),
        )

    def release(self) -> None:
        if self._gl is not None:
            self._gl.release()
            self._gl = None


@dataclass
class _Identity:
    """One way of rendering the face: the own face, or a target by copy or map."""

    key: tuple[str | None, str | None]
    state: ManipulationState
    renderer: _Renderer | None = None


# ============================================================================ sources


class FrameSource(Protocol):
    """What a live session reads frames from (:class:`CameraSource` is one)."""

    fps: float | None

    def latest(self, timeout: float | None = None) -> CapturedFrame | None: ...

    @property
    def dropped(self) -> int: ...

    @property
    def captured(self) -> int: ...

    @property
    def ended(self) -> bool: ...

    def stop(self, timeout: float = 5.0) -> bool: ...


def open_source(source: Any, pace: bool = True) -> tuple[FrameSource, bool]:
    """A frame source for ``source`` (camera index, digit string, file path, or an object
    with :class:`FrameSource`'s methods) and whether the session owns (stops) it."""
    if isinstance(source, (int, str, Path)) and not isinstance(source, bool):
        return CameraSource(source, pace=pace), True
    if hasattr(source, "latest"):
        return source, False
    raise TypeError(
        f"a live source is a camera index, a video file or a frame source, not {source!r}"
    )


# ============================================================================ the session


def _load_detector(method: Any) -> None:
    """Load the face detector now (dlib's takes a quarter of a second on first use) rather
    than at the first lost frame, mid-session."""
    if isinstance(method, str) and method != "model":
        try:
            from studio.core.detect import detect_faces

            detect_faces(np.zeros((32, 32), np.uint8), method=method)  # type: ignore[arg-type]
        except Exception:  # noqa: BLE001 - tracking will meet the same problem and say so
            pass


def _load(model: AAM | str | Path) -> AAM:
    if isinstance(model, AAM):
        return model
    from studio.io.model_file import load_model

    return load_model(model)


def _as_targets(target_model: Any) -> dict[str, AAM]:
    if target_model is None:
        return {}
    if isinstance(target_model, Mapping):
        return {str(k): _load(v) for k, v in target_model.items()}
    m = _load(target_model)
    name = str(m.meta.get("person") or "").strip() or "target"
    if isinstance(target_model, (str, Path)) and not m.meta.get("person"):
        name = Path(target_model).stem
    return {name: m}


class LiveSession:
    """Track, manipulate and re-render a face live; see the module docstring.

    Parameters
    ----------
    source : int, str, Path or FrameSource
        A camera index (or a string of digits), a video file paced at its frame rate, or
        any object with :class:`FrameSource`'s methods (tests).
    model : AAM or path
        The tracked person's model.
    settings : LiveSettings, LiveValues, dict or None
        The initial settings (a LiveSettings is used as is, so a GUI can share it).
    target_model : AAM, path, or {name: AAM}, optional
        Model(s) the face can be carried onto; a single model is named by its ``person``
        (or file name), and with ``transfer`` given the session starts on it.
    transfer : "copy", "map" or a Transfer, optional
        Carry the face onto the target from the start (a Transfer is a precomputed map).
    renderer : "gl" or "cpu"
        "gl" falls back to the CPU (with a note) when no OpenGL context can be made.
    init_points : (n_points, 2), optional
        Landmarks of the face in the first frame (else the detector finds it).
    log_path : path, optional
        Session log (CSV, :data:`LOG_COLUMNS`).
    schedule : Schedule or path, optional
        Condition schedule; its named conditions are the hotkeys.
    clock : "auto", "media" or "wall"
        Session time of a frame: ``index / fps`` ("media", the default for files) or seconds
        since the first frame's capture ("wall", the default for cameras).
    background : (r, g, b)
        The participant image's background colour.
    feather_px : float
        Feathering of the face's edge into the background.
    pace : bool
        For a video file source: play it at its frame rate (as a camera would).
    frame_timeout : float
        Seconds :meth:`step` waits for a frame.
    detector : str
        Face detection method for (re-)initialising ("auto", "haar", "dlib", "model").
    blas_threads : int or None
        Cap on BLAS threads (process-wide) while the session runs; None leaves them.
    tracker : object, optional
        A tracker with ``step(image)`` (default :class:`studio.pipeline.track.Tracker`).
    participant_sinks, monitor_sinks : callables, optional
        Called with each :class:`ParticipantFrame` / :class:`MonitorFrame`.

    Threading: :meth:`step` and :meth:`run` must be called from one thread (the GL context
    is made in, and bound to, the thread of the first frame); :meth:`start` runs
    :meth:`run` in a new thread. :meth:`apply_condition`, the settings and :meth:`stop`
    may be called from any thread.
    """

    def __init__(
        self,
        source: Any,
        model: AAM | str | Path,
        settings: Any = None,
        target_model: Any = None,
        transfer: str | Transfer | None = None,
        renderer: str = "gl",
        init_points: np.ndarray | None = None,
        log_path: str | Path | None = None,
        schedule: Schedule | str | Path | None = None,
        *,
        clock: str = "auto",
        background: Sequence[int] = DEFAULT_BACKGROUND,
        feather_px: float = 4.0,
        limit_sd: float = 3.0,
        pace: bool = True,
        frame_timeout: float = 2.0,
        detector: str = "auto",
        blas_threads: int | None = 1,
        tracker: Any = None,
        participant_sinks: Iterable[Callable[[ParticipantFrame], None]] = (),
        monitor_sinks: Iterable[Callable[[MonitorFrame], None]] = (),
    ):
        if renderer not in ("gl", "cpu"):
            raise ValueError(f"renderer must be 'gl' or 'cpu', got {renderer!r}")
        if clock not in ("auto", "media", "wall"):
            raise ValueError(f"clock must be 'auto', 'media' or 'wall', got {clock!r}")
        self.model = _load(model)
        self.targets = _as_targets(target_model)
        for name, m in self.targets.items():
            from studio.core.manipulate import check_same_template

            try:
                check_same_template(self.model, m)
            except StudioError as e:
                raise StudioError(f"target model {name!r}: {e.problem}") from None
        self._transfer_cache: Transfer | None = transfer if isinstance(transfer, Transfer) else None
        mode = "map" if isinstance(transfer, Transfer) else transfer
        if mode is not None and mode not in TRANSFER_MODES:
            raise ValueError(f"transfer must be 'copy' or 'map', got {transfer!r}")
        if mode is not None and not self.targets:
            raise ValueError("a transfer needs a target model")

        if isinstance(schedule, (str, Path)):
            schedule = Schedule.load(schedule)
        self.schedule: Schedule | None = schedule
        if isinstance(settings, LiveSettings):
            self.settings = settings
        else:
            initial = LiveValues.coerce(settings)
            if mode is not None and initial.target is None:
                initial = initial.replace(target=next(iter(self.targets)), transfer=mode)
            self.settings = LiveSettings(initial)
        if schedule is not None:
            missing = schedule.targets() - set(self.targets)
            if missing:
                raise ScheduleError(
                    f"the schedule names target model(s) {', '.join(sorted(missing))}, "
                    f"but the session has {', '.join(self.targets) or 'no target model'}",
                    schedule.path,
                )
            self.settings.set_schedule(schedule)
        self._check_target(self.settings.values.target)
        self._initial_values = self.settings.values
        if schedule is not None and schedule.conditions:
            self.conditions = dict(schedule.conditions)
        else:
            self.conditions = default_conditions(list(self.targets))

        self.renderer_kind = renderer
        self.background = tuple(int(c) for c in background)
        self.feather_px = float(feather_px)
        self.limit_sd = float(limit_sd)
        self.frame_timeout = float(frame_timeout)
        self.participant_sinks: list[Callable[[ParticipantFrame], None]] = list(participant_sinks)
        self.monitor_sinks: list[Callable[[MonitorFrame], None]] = list(monitor_sinks)
        self.notes: list[str] = []
        #: the last setting changes applied, as (frame index, session time, description)
        self.recent_events: deque[tuple[int, float, str]] = deque(maxlen=20)

        if tracker is None:
            from studio.pipeline.track import Tracker

            tracker = Tracker(self.model, init_points=init_points, detector=detector)
        self.tracker = tracker
        self._init_points = None if init_points is None else np.asarray(init_points, np.float64)

        # the manipulation states of every identity the session may show (the copy model
        # and the map are computed here, not mid-session)
        self._reference_pose: np.ndarray | None = None
        self._identity_lock = threading.Lock()
        self._identities: dict[tuple[str | None, str | None], _Identity] = {}
        for key in self._identity_keys():
            self._identity(key)

        _load_detector(getattr(self.tracker, "detector", None))
        self.source, self._own_source = open_source(source, pace)
        self._clock = clock
        self._fps = float(getattr(self.source, "fps", None) or 25.0)
        self.log = SessionLog(log_path) if log_path is not None else None

        # per-frame state (the session's thread)
        self._gl_ctx = None
        self._size: tuple[int, int] | None = None
        self._last_good: ParticipantFrame | None = None
        self._last_pose: np.ndarray | None = None
        self._t0: float | None = None
        self._render_times: deque[float] = deque(maxlen=30)
        self._lat: list[float] = []
        self._fit: list[float] = []
        self._ren: list[float] = []
        self._first_render: float | None = None
        self._last_render: float | None = None
        self.frames = 0
        self.lost_frames = 0
        self.held_frames = 0
        self.error: VideoError | None = None
        self.ended = False
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._closed = False
        self._lock = threading.Lock()
        self._blas_threads = blas_threads
        self._blas_held = False

    # ---------------------------------------------------------------- identities
    def _check_target(self, target: str | None) -> None:
        if target is not None and target not in self.targets:
            have = ", ".join(self.targets) or "none"
            raise ValueError(f"no target model named {target!r} (target models: {have})")

    def _identity_keys(self) -> list[tuple[str | None, str | None]]:
        keys = {(None, None), self.settings.values.identity}
        changes = [c.changes for c in self.conditions.values()]
        if self.schedule is not None:
            changes += [e.changes for e in self.schedule.timeline]
        for ch in changes:
            t = _target_name(ch.get("target"))
            if t:
                keys.add((t, ch.get("transfer", "copy")))
        return sorted(keys, key=lambda k: (k[0] or "", k[1] or ""))

    def _identity(self, key: tuple[str | None, str | None]) -> _Identity:
        ident = self._identities.get(key)
        if ident is not None:
            return ident
        with self._identity_lock:  # the GUI thread may prepare one while frames run
            return self._make_identity(key)

    def _make_identity(self, key: tuple[str | None, str | None]) -> _Identity:
        ident = self._identities.get(key)
        if ident is None:
            target, mode = key
            if target is None:
                state = prepare(self.model, Manipulation(limit_sd=self.limit_sd))
            else:
                self._check_target(target)
                m = Manipulation(limit_sd=self.limit_sd, transfer_target=target, transfer_mode=mode)
                state = prepare(self.model, m, self.targets[target], transfer=self._transfer_cache)
                if mode == "map" and self._transfer_cache is None:
                    self._transfer_cache = state.transfer
            state.reference_pose = self._reference_pose
            ident = _Identity(key, state)
            self._identities = {**self._identities, key: ident}  # readers see old or new
        return ident

    def _renderer_for(self, ident: _Identity) -> _Renderer:
        if ident.renderer is None:
            kind = self.renderer_kind
            if kind == "gl" and self._gl_ctx is None:
                from studio.render.gl import GLUnavailable, create_context

                try:
                    self._gl_ctx = create_context()
                except GLUnavailable as e:
                    self.notes.append(f"OpenGL unavailable ({e}); rendering on the CPU")
                    self.renderer_kind = kind = "cpu"
            assert self._size is not None
            ident.renderer = _Renderer(kind, ident.state.output_model, self._size, self._gl_ctx)
        return ident.renderer

    @property
    def renderer_info(self) -> str:
        if self.renderer_kind == "gl" and self._gl_ctx is not None:
            return "gl: " + str(self._gl_ctx.info.get("GL_RENDERER", "unknown"))
        return self.renderer_kind

    # ---------------------------------------------------------------- control (any thread)
    def apply_condition(
        self, condition: str | int | Mapping[str, Any], transition_s: float | None = None
    ) -> None:
        """Switch to a named condition (or the n-th, 1-based, as hotkeys 1-9 do), or to a
        dict of settings (``{"set": {...}, "transition_s": d}`` or the settings themselves).
        Takes effect at the next frame; logged."""
        if isinstance(condition, int) and not isinstance(condition, bool):
            names = list(self.conditions)
            if not 1 <= condition <= len(names):
                raise ValueError(f"there is no condition {condition} (conditions 1-{len(names)})")
            condition = names[condition - 1]
        if isinstance(condition, str):
            if condition not in self.conditions:
                raise ValueError(
                    f"no condition named {condition!r} (conditions: {', '.join(self.conditions)})"
                )
            c = self.conditions[condition]
            changes, d, name = c.changes, c.transition_s, c.name
        elif isinstance(condition, Mapping):
            if "set" in condition:
                changes = dict(condition["set"])
                d = float(condition.get("transition_s", 0.0))
                name = condition.get("name") or condition.get("condition")
            else:
                changes = {k: v for k, v in condition.items() if k != "transition_s"}
                d = float(condition.get("transition_s", 0.0))
                name = changes.pop("condition", None)
        else:
            raise TypeError(f"a condition is a name, a number or a dict, not {condition!r}")
        if transition_s is not None:
            d = float(transition_s)
        target = _target_name(changes.get("target", self.settings.values.target))
        self._check_target(target)
        key = (
            (target, changes.get("transfer", self.settings.values.transfer))
            if target
            else (None, None)
        )
        if key not in self._identities:
            self._identity(key)  # (computed on the caller's thread, not mid-frame)
        self.settings.request(changes, d, name or "", origin="hotkey" if name else "api")

    def reset_reference_pose(self) -> None:
        """Take the next tracked pose as the reference the pose gain scales about."""
        self._reference_pose = None
        for ident in self._identities.values():
            ident.state.reference_pose = None

    def stop(self) -> None:
        """Ask :meth:`run` to finish after the current frame (any thread)."""
        self._stop.set()

    @property
    def running(self) -> bool:
        """A :meth:`start`-ed session thread is still running."""
        return self._thread is not None and self._thread.is_alive()

    @property
    def started(self) -> bool:
        """:meth:`start` was called (the thread then closes the session when it ends)."""
        return self._thread is not None

    # ---------------------------------------------------------------- the loop
    def start(
        self,
        max_frames: int | None = None,
        on_finished: Callable[[LiveSummary], None] | None = None,
    ) -> threading.Thread:
        """Run :meth:`run` in a new thread (closed at the end); returns the thread."""
        if self._thread is not None:
            raise RuntimeError("the session was already started")

        def target() -> None:
            summary = None
            try:
                summary = self.run(max_frames)
            finally:
                self.close()
                if on_finished is not None:
                    on_finished(summary if summary is not None else self.summary())

        self._thread = threading.Thread(target=target, name="LiveSession", daemon=True)
        self._thread.start()
        return self._thread

    def join(self, timeout: float | None = None) -> bool:
        if self._thread is not None:
            self._thread.join(timeout)
            return not self._thread.is_alive()
        return True

    def run(
        self, max_frames: int | None = None, cancel: Callable[[], bool] | None = None
    ) -> LiveSummary:
        """Process frames until the source ends or fails, :meth:`stop`, ``cancel()`` or
        ``max_frames`` rendered frames. Returns the summary (the session is not closed).

        When the source reports its frame size, the renderers are made and run once first
        (:meth:`warm_up`), so the first frames are not late by the GL start-up."""
        if self.frames == 0:
            w, h = (
                int(getattr(self.source, "width", 0) or 0),
                int(getattr(self.source, "height", 0) or 0),
            )
            if w > 0 and h > 0:
                self.warm_up((w, h))
        while not self._stop.is_set() and not (cancel is not None and cancel()):
            if max_frames is not None and self.frames >= max_frames:
                break
            if self.step() is None and self.ended:
                break
        return self.summary()

    def warm_up(self, size: tuple[int, int]) -> None:
        """Make the renderers for frames of ``size`` (width, height) and draw each face
        once (GL context, shaders, textures), on the calling thread, which must be the one
        that runs the frames. Nothing is sent to the sinks. (The face detector is loaded
        when the session is made.)"""
        if self._size != tuple(size):
            self._release_renderers()
            self._size = (int(size[0]), int(size[1]))
        sf = self.settings.value_at(0.0)
        zeros_p = np.zeros(self.model.n_shape_modes)
        zeros_a = np.zeros(self.model.n_appearance_modes)
        pose = self._default_pose()
        for key in list(self._identities):
            try:
                self._draw(key, sf.values, zeros_p, zeros_a, pose)
            except Exception as e:  # noqa: BLE001 - the frames will report it again
                self._note_once(f"warm-up of the renderer failed ({type(e).__name__}: {e})")

    def step(self, timeout: float | None = None) -> MonitorFrame | None:
        """Process one frame: wait for the newest, track, manipulate, render, hand off.

        Returns the :class:`MonitorFrame`, or None when no frame came within ``timeout``
        (default ``frame_timeout``) or the source has ended or failed (:attr:`ended`,
        :attr:`error`). The participant's last image stays as it was in that case.
        """
        if self._closed:
            raise RuntimeError("the session is closed")
        try:
            frame = self.source.latest(self.frame_timeout if timeout is None else timeout)
        except VideoError as e:
            self.error = e
            self.ended = True
            self.notes.append(f"the source failed: {e}")
            return None
        if frame is None:
            if getattr(self.source, "ended", False) or not getattr(self.source, "running", True):
                self.ended = True
            return None
        return self._process(frame)

    def _time(self, frame: CapturedFrame) -> float:
        clock = self._clock
        if clock == "auto":
            clock = "media" if getattr(self.source, "is_file", False) else "wall"
        if clock == "media":
            return frame.index / self._fps
        if self._t0 is None:
            self._t0 = frame.capture_ts
        return frame.capture_ts - self._t0

    def _process(self, frame: CapturedFrame) -> MonitorFrame:
        if self._blas_threads is not None and not self._blas_held:
            acquire_blas_limit(self._blas_threads)
            self._blas_held = True
        rgb = frame.rgb
        h, w = rgb.shape[:2]
        if self._size != (w, h):
            self._release_renderers()
            self._size = (w, h)
        sf = self.settings.advance(self._time(frame))
        for e in sf.events:
            self.recent_events.append((frame.index, sf.t, e))

        t_fit = time.perf_counter()
        points = None
        lost = True
        try:
            tr = self.tracker.step(rgb)
            lost = bool(tr.lost)
            if not lost:
                points = np.asarray(tr.points, dtype=np.float64)
                shape_params = np.asarray(tr.shape_params, dtype=np.float64)
                pose = np.asarray(tr.pose, dtype=np.float64)
        except Exception as e:  # noqa: BLE001 - a failing fit must not show the camera
            self._note_once(f"tracking failed ({type(e).__name__}: {e}); holding the output")
            lost = True
        fit_ms = 1e3 * (time.perf_counter() - t_fit)

        t_ren = time.perf_counter()
        image = None
        if not lost:
            try:
                if self._reference_pose is None:
                    self._reference_pose = pose.copy()
                    for ident in self._identities.values():
                        ident.state.reference_pose = pose.copy()
                app = project_appearance_cropped(self.model, rgb, points)
                image = self._render(sf, shape_params, app, pose)
                self._last_pose = pose
            except Exception as e:  # noqa: BLE001 - hold the last good frame instead
                self._note_once(f"rendering failed ({type(e).__name__}: {e}); holding the output")
                image = None
        held = image is None
        if held:
            if self._last_good is not None:
                image = self._last_good.image
            else:
                image = self._neutral(sf)
        out = ParticipantFrame(
            image, frame.index, frame.capture_ts, time.perf_counter(), held, _RENDERED
        )
        if not held:
            self._last_good = out
        render_ms = 1e3 * (out.render_ts - t_ren)
        for sink in list(self.participant_sinks):
            self._call(sink, out)

        self.frames += 1
        self.lost_frames += int(lost)
        self.held_frames += int(held)
        self._render_times.append(out.render_ts)
        if self._first_render is None:
            self._first_render = out.render_ts
        self._last_render = out.render_ts
        latency = out.latency_ms
        self._lat.append(latency)
        self._fit.append(fit_ms)
        self._ren.append(render_ms)
        mon = MonitorFrame(
            frame_index=frame.index,
            capture_ts=frame.capture_ts,
            render_ts=out.render_ts,
            camera=rgb,
            points=points,
            lost=lost,
            output=out,
            settings=sf,
            fit_ms=fit_ms,
            render_ms=render_ms,
            latency_ms=latency,
            fps=self.recent_fps(),
            dropped=int(self.source.dropped),
        )
        if self.log is not None:
            self.log.write(mon)
        for sink in list(self.monitor_sinks):
            self._call(sink, mon)
        return mon

    def _call(self, sink: Callable, item: Any) -> None:
        try:
            sink(item)
        except Exception as e:  # noqa: BLE001 - a broken display must not stop the session
            self._note_once(f"a sink failed ({type(e).__name__}: {e})")

    def _note_once(self, text: str) -> None:
        if text not in self.notes:
            self.notes.append(text)

    def _manipulate(self, ident: _Identity, values: LiveValues, p, lam, q):
        m = Manipulation(
            shape_gain=values.shape_gain,
            appearance_gain=values.appearance_gain,
            pose_gain=values.pose_gain,
            limit_sd=self.limit_sd,
            transfer_target=ident.key[0],
            transfer_mode=ident.key[1] or "copy",
        )
        return manipulate_frame(self.model, p, lam, q, m, ident.state)

    def _draw(self, key, values: LiveValues, p, lam, q) -> np.ndarray:
        ident = self._identity(key)
        p2, lam2, q2 = self._manipulate(ident, values, p, lam, q)
        out_model = ident.state.output_model
        dst = out_model.shape_instance(p2, q2)
        tex = out_model.appearance_image(lam2)
        return self._renderer_for(ident).draw(dst, tex, self.feather_px, self.background)

    def _render(self, sf: SettingsFrame, p, lam, q) -> np.ndarray:
        """The participant image: the face over the background (never the camera)."""
        img = self._draw(sf.values.identity, sf.values, p, lam, q)
        if sf.fade_from is not None and sf.fade < 1.0:
            other = self._draw(sf.fade_from, sf.values, p, lam, q)
            blend = other.astype(np.float32) * (1.0 - sf.fade) + img.astype(np.float32) * sf.fade
            img = np.clip(blend + 0.5, 0, 255).astype(np.uint8)
        img.flags.writeable = False
        return img

    def _neutral(self, sf: SettingsFrame) -> np.ndarray:
        """The mean face at the last known pose (or the initial / a centred pose)."""
        pose = self._last_pose
        if pose is None:
            pose = self._default_pose()
        zeros_p = np.zeros(self.model.n_shape_modes)
        zeros_a = np.zeros(self.model.n_appearance_modes)
        try:
            return self._render(sf, zeros_p, zeros_a, pose)
        except Exception as e:  # noqa: BLE001 - even then: a blank canvas, not the camera
            self._note_once(f"neutral rendering failed ({type(e).__name__}: {e})")
            assert self._size is not None
            img = np.empty((self._size[1], self._size[0], 3), np.uint8)
            img[:] = np.asarray(self.background, np.uint8)
            img.flags.writeable = False
            return img

    def _default_pose(self) -> np.ndarray:
        if self._init_points is not None:
            return self.model.shape.project(self._init_points)[1]
        assert self._size is not None
        w, h = self._size
        mean = self.model.shape.mean
        c = mean - mean.mean(0)
        size = float((c.max(0) - c.min(0)).mean())
        pts = c * (0.45 * min(w, h) / max(size, 1e-6)) + np.array([(w - 1) / 2, (h - 1) / 2])
        return self.model.shape.project(pts)[1]

    def recent_fps(self) -> float:
        """Rendered frames per second over the last 30 frames."""
        r = self._render_times
        if len(r) < 2 or r[-1] <= r[0]:
            return 0.0
        return (len(r) - 1) / (r[-1] - r[0])

    # ---------------------------------------------------------------- results
    def summary(self) -> LiveSummary:
        dur = 0.0
        if self._first_render is not None and self._last_render is not None:
            dur = self._last_render - self._first_render
        return LiveSummary(
            frames=self.frames,
            captured=int(getattr(self.source, "captured", self.frames)),
            dropped=int(getattr(self.source, "dropped", 0)),
            lost=self.lost_frames,
            held=self.held_frames,
            duration_s=dur,
            fps=(self.frames - 1) / dur if dur > 0 else 0.0,
            latency_ms=percentiles(self._lat),
            fit_ms=percentiles(self._fit),
            render_ms=percentiles(self._ren),
            renderer=self.renderer_info,
            ended=self.ended,
            error=None if self.error is None else str(self.error),
            notes=list(self.notes),
        )

    def record(self) -> dict[str, Any]:
        """What the session was, for the record beside the log (``LOG.csv.json``): the
        source, the models, the initial settings, conditions and schedule, the renderer,
        the summary."""
        import platform

        import studio

        def model_info(m: AAM) -> dict[str, Any]:
            return {
                "person": m.meta.get("person", ""),
                "template": m.template.name,
                "n_shape_modes": m.n_shape_modes,
                "n_appearance_modes": m.n_appearance_modes,
            }

        src = self.source
        return {
            "format": "studio-live-session",
            "version": 1,
            "studio_version": studio.__version__,
            "finished": time.strftime("%Y-%m-%dT%H:%M:%S%z"),
            "source": str(getattr(src, "source", type(src).__name__)),
            "source_fps": getattr(src, "fps", None),
            "clock": self._clock,
            "model": model_info(self.model),
            "targets": {k: model_info(m) for k, m in self.targets.items()},
            "initial_settings": self._initial_values.to_dict(),
            "conditions": {
                c.name: {"set": c.changes, "transition_s": c.transition_s}
                for c in self.conditions.values()
            },
            "schedule": None if self.schedule is None else self.schedule.to_json(),
            "background": list(self.background),
            "feather_px": self.feather_px,
            "limit_sd": self.limit_sd,
            "renderer": self.renderer_info,
            "machine": {"platform": platform.platform(), "cpu_count": os.cpu_count()},
            "summary": dataclasses.asdict(self.summary()),
        }

    def _release_renderers(self) -> None:
        for ident in self._identities.values():
            if ident.renderer is not None:
                ident.renderer.release()
                ident.renderer = None

    def close(self) -> None:
        """Stop the source (if the session opened it), finish the log, free the renderer.
        Call from the thread that ran the frames (GL objects belong to it)."""
        with self._lock:
            if self._closed:
                return
            self._closed = True
        self._stop.set()
        try:
            if self._own_source:
                self.source.stop()
        finally:
            try:
                if self.log is not None:
                    self.log.close(self.record())
            finally:
                self._release_renderers()
                if self._gl_ctx is not None:
                    self._gl_ctx.release()
                    self._gl_ctx = None
                if self._blas_held:
                    self._blas_held = False
                    release_blas_limit()

    def __enter__(self) -> LiveSession:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


# ============================================================================ virtual camera


class VirtualCameraUnavailable(StudioError):
    """pyvirtualcam is not installed, or no v4l2loopback device can be opened."""


class VirtualCameraSink:
    """A participant sink that feeds a virtual camera (pyvirtualcam on v4l2loopback), so a
    videoconference program can carry the manipulated face.

    Raises :class:`VirtualCameraUnavailable` with what to do when pyvirtualcam or the
    device is missing. The camera opens at the first frame (its size).
    """

    def __init__(self, fps: float = 25.0, device: str | None = None):
        try:
            import pyvirtualcam  # noqa: F401
        except ImportError:
            raise VirtualCameraUnavailable(
                "the virtual camera needs pyvirtualcam (pip install 'stimulus-studio[virtualcam]') "
                "and a v4l2loopback device (sudo modprobe v4l2loopback exclusive_caps=1); "
                "see docs/live.md"
            ) from None
        self.fps = float(fps)
        self.device = device
        self._cam = None
        self.failed = False
        if device is not None and not Path(device).exists():
            raise VirtualCameraUnavailable(f"no virtual camera device {device} (load v4l2loopback)")

    def open(self, width: int, height: int) -> None:
        """Open the virtual camera for frames of this size (done at the first frame
        otherwise). Raises VirtualCameraUnavailable."""
        import pyvirtualcam

        try:
            self._cam = pyvirtualcam.Camera(
                width, height, self.fps, device=self.device, fmt=pyvirtualcam.PixelFormat.RGB
            )
        except Exception as e:  # noqa: BLE001 - pyvirtualcam raises RuntimeError and others
            self.failed = True
            raise VirtualCameraUnavailable(
                f"cannot open a virtual camera ({e}); is v4l2loopback loaded? see docs/live.md"
            ) from None

    def __call__(self, frame: ParticipantFrame) -> None:
        if not isinstance(frame, ParticipantFrame):
            raise TypeError("the virtual camera takes only ParticipantFrames")
        if self.failed:
            return
        h, w = frame.image.shape[:2]
        if self._cam is None:
            self.open(w, h)
        self._cam.send(np.ascontiguousarray(frame.image))

    @property
    def device_name(self) -> str:
        return "" if self._cam is None else str(self._cam.device)

    def close(self) -> None:
        if self._cam is not None:
            self._cam.close()
            self._cam = None
