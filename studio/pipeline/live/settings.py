"""Live settings: the values in force, requests from any thread, smooth transitions."""

from __future__ import annotations

import dataclasses
import threading
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

from studio.core.manipulate import (
    TRANSFER_MODES,
    Manipulation,
    ease,
    finite_float,
)
from studio.errors import StudioError

if TYPE_CHECKING:
    from studio.pipeline.live.schedule import Schedule


GAIN_KEYS = ("shape_gain", "appearance_gain", "pose_gain")
SETTING_KEYS = (*GAIN_KEYS, "target", "transfer", "render", "condition")
LIVE_RENDER_MODES = ("model", "video")
"""How the participant image is drawn: ``"model"`` (the default) the model-only face on the
plain background, never a camera pixel; ``"video"`` the camera frame itself, its face warped
to the manipulated shape plus the model's change of appearance (the experimenter's explicit
choice per condition; never for a copy or map)."""

VIDEO_REFUSED = (
    "the video-pixel render ('render': 'video') is never used for a copy or map: it would "
    "show the tracked person's camera pixels; a copy or map is drawn model-only"
)


class VideoRenderRefused(StudioError, ValueError):
    """Live settings (the start settings, a setting, a condition) ask for the video-pixel
    render while the face is carried onto another person (a copy or map), which is refused
    (:data:`VIDEO_REFUSED`). The message names what asked for it and the target. A
    :class:`~studio.errors.StudioError` (the control window and the CLI show it in one
    line) and a ``ValueError`` (callers that catch refused settings as such still do)."""


def video_refused(target: str | None, transfer: str) -> VideoRenderRefused:
    """The error for ``render="video"`` with a ``transfer`` onto ``target`` (the session
    prefixes who asked: the start settings, a condition)."""
    return VideoRenderRefused(
        f"render 'video' with a {transfer} onto {target!r} is refused: {VIDEO_REFUSED}"
    )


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
    render : "model" or "video"
        How the participant image is drawn (:data:`LIVE_RENDER_MODES`); "video" only for
        the own face (:class:`VideoRenderRefused` with a target).
    condition : str
        Label of the condition in force (for the log), "" when none was named.
    """

    shape_gain: float = 1.0
    appearance_gain: float = 1.0
    pose_gain: float = 1.0
    target: str | None = None
    transfer: str = "copy"
    render: str = "model"
    condition: str = ""

    def __post_init__(self) -> None:
        s = object.__setattr__
        for k in GAIN_KEYS:
            s(self, k, finite_float(getattr(self, k), k))
        s(self, "target", _target_name(self.target))
        if self.transfer not in TRANSFER_MODES:
            raise ValueError(f"transfer must be 'copy' or 'map', got {self.transfer!r}")
        if self.render not in LIVE_RENDER_MODES:
            raise ValueError(f"render must be 'model' or 'video', got {self.render!r}")
        if self.render == "video" and self.target is not None:
            raise video_refused(self.target, self.transfer)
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


def implied_changes(changes: Mapping[str, Any]) -> dict[str, Any]:
    """``changes`` with what they imply: a change that carries the face onto a target and
    does not name the render mode renders model-only (``render="model"``)."""
    out = dict(changes)
    if "render" not in out and _target_name(out.get("target")) is not None:
        out["render"] = "model"
    return out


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


def _resolved(values: LiveValues, ch: _Change) -> tuple[LiveValues, _Change, str]:
    """``values`` after the change ``ch``: the new values, the change as applied and a note
    for the log (what :meth:`LiveSettings.advance` applies and :meth:`LiveSettings.upcoming`
    foresees)."""
    try:
        new = values.replace(**ch.changes)
    except ValueError:
        # Two requests that were each valid when made (a target, then the video-pixel
        # render, both pending): the later render request is refused, never the rule.
        kept = {k: v for k, v in ch.changes.items() if k != "render"}
        ch = dataclasses.replace(ch, changes=kept)
        new = values.replace(**kept)
        refused = " (refused render=video: a copy or map is model-only)"
    else:
        refused = ""
    if ch.condition is not None:
        new = new.replace(condition=ch.condition)
    elif ch.origin == "gui":
        new = new.replace(condition="manual")
    return new, ch, refused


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

    def upcoming(self) -> LiveValues:
        """The settings the next frame will move to: :attr:`values` with the requests not
        yet applied (a slider's, made since the last frame or before the session began)
        applied in order as :meth:`advance` will apply them (a ``render="video"`` refused
        with a copy or map left out), without applying them."""
        with self._lock:
            v = self._dest
            for ch in self._pending:
                v = _resolved(v, ch)[0]
            return v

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
        changes = implied_changes(changes)
        self._dest.replace(**changes)  # validates the values (ValueError: refused)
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
                events.append(self._apply(ch, float(ch.t)))
            pending, self._pending = self._pending, []
            for ch in pending:
                events.append(self._apply(ch, t))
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

    def _apply(self, ch: _Change, t: float) -> str:
        """Apply one change at time ``t``; returns its description for the log."""
        d = ch.transition_s
        new, ch, refused = _resolved(self._dest, ch)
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
        return _describe(ch) + refused

    def _evaluate(self, t: float, events: tuple[str, ...]) -> SettingsFrame:
        w = self._fade_weight(t)
        fade_from = self._fade_from if w < 1.0 else None
        if w >= 1.0:
            self._fade_from = None
        gains = {k: self._ramps[k].value(t) for k in GAIN_KEYS}
        values = dataclasses.replace(self._dest, **gains)
        return SettingsFrame(float(t), values, fade_from, 1.0 if fade_from is None else w, events)
