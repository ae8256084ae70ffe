"""Condition schedules: named conditions (the hotkeys) and a timeline of changes."""

from __future__ import annotations

import json
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from studio.core.manipulate import (
    TRANSFER_MODES,
    finite_float,
)
from studio.errors import StudioError
from studio.pipeline.live.settings import (
    LiveValues,
    _target_name,
    check_setting_keys,
    implied_changes,
)

SCHEDULE_FORMAT = "studio-live-schedule"
SCHEDULE_VERSION = 1


class ScheduleError(StudioError):
    """A condition schedule file is malformed (names the file and the entry)."""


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
    ``transfer``: "copy" or "map"; ``render``: "model", the default, the model-only face on
    the plain background, or "video", the camera frame's own pixels warped to the
    manipulated shape, for the own face only: a condition or entry that sets it with a
    target, or while a target is in force, is refused). A timeline entry names a condition
    with ``"condition"`` (its settings) or gives its own ``"set"`` (and an optional
    ``"name"``, which also makes it a named condition).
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
        out = cls(timeline, conditions, where)
        out.check_timeline(LiveValues())
        return out

    def check_timeline(self, initial: LiveValues) -> None:
        """Play the timeline's settings from ``initial`` and raise :class:`ScheduleError`
        at the first entry that would be refused (the video-pixel render while the face is
        carried onto a target). A change to a target implies ``render="model"``."""
        state = initial
        for i, e in enumerate(self.timeline):
            try:
                state = state.replace(**implied_changes(e.changes))
            except ValueError as ex:
                since = "" if e.changes.get("target") else f" (target {state.target!r} is in force)"
                raise ScheduleError(
                    f"entry {i + 1} at t={e.t:g}s{since}: {ex}", self.path
                ) from None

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
