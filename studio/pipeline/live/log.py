"""The session log: one CSV row per rendered frame, and its record beside it."""

from __future__ import annotations

import csv
import math
import os
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np

from studio.pipeline.live.frames import MonitorFrame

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
    "render",
)
"""Columns of the session log: the first 14 are the frame's record and the settings in
force; ``t_s`` is the session time, ``held`` 1 when the participant got a held frame,
``fade`` the weight of the current identity during a cross-fade (1 otherwise) and ``event``
the setting changes applied at this frame, ``render`` how the participant image was drawn
("model": the model-only face on the plain background; "video": the camera frame's own
pixels warped to the manipulated shape)."""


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
                out.render,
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
