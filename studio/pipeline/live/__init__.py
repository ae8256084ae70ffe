"""Live mode: track a face from a camera, manipulate it and re-render it, frame by frame.

The package's parts (the session's loop is described in :mod:`.session`):

- :mod:`.settings`: :class:`LiveValues`, :class:`LiveSettings` (thread-safe, transitions);
- :mod:`.schedule`: :class:`Schedule`, :class:`Condition`, the default hotkey conditions;
- :mod:`.frames`: :class:`ParticipantFrame`, :class:`MonitorFrame`, :class:`LiveSummary`;
- :mod:`.log`: :class:`SessionLog` (one CSV row per frame) and :func:`read_log`;
- :mod:`.sources`: :class:`FrameSource` and how a source is opened;
- :mod:`.rendering`: drawing the participant image (``FaceRenderer``: the faces, their
  compositors by render mode, cross-fades, the neutral face);
- :mod:`.session`: :class:`LiveSession`, the loop;
- :mod:`.virtualcam`: :class:`VirtualCameraSink`.
"""

from studio.core.manipulate import ease
from studio.pipeline.live.frames import LiveSummary, MonitorFrame, ParticipantFrame, percentiles
from studio.pipeline.live.log import LOG_COLUMNS, SessionLog, read_log
from studio.pipeline.live.schedule import (
    Condition,
    Schedule,
    ScheduleEntry,
    ScheduleError,
    default_conditions,
)
from studio.pipeline.live.session import DEFAULT_BACKGROUND, LiveSession
from studio.pipeline.live.settings import (
    GAIN_KEYS,
    SETTING_KEYS,
    LiveSettings,
    LiveValues,
    SettingsFrame,
    VideoRenderRefused,
)
from studio.pipeline.live.sources import FrameSource, open_source
from studio.pipeline.live.virtualcam import VirtualCameraSink, VirtualCameraUnavailable

__all__ = [
    "DEFAULT_BACKGROUND",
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
    "VideoRenderRefused",
    "VirtualCameraSink",
    "VirtualCameraUnavailable",
    "default_conditions",
    "ease",
    "open_source",
    "percentiles",
    "read_log",
]
