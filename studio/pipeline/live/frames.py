"""What a live frame hands to its sinks: the participant frame, the monitor frame, the summary."""

from __future__ import annotations

from collections.abc import Iterable
from dataclasses import dataclass, field

import numpy as np

from studio.pipeline.live.settings import SettingsFrame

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
    render : "model" or "video"
        How the image was drawn: the model-only face on the plain background, or the
        camera frame's own pixels warped to the manipulated shape (own face only).
    """

    image: np.ndarray
    frame_index: int
    capture_ts: float
    render_ts: float
    held: bool
    _origin: object = field(default=None, repr=False, compare=False)
    render: str = "model"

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
