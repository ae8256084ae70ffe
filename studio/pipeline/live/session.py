"""Live mode: track a face from a camera, manipulate it and re-render it, frame by frame.

(About 840 lines, most of them the loop's documentation: what the participant sees is
drawn in :mod:`.rendering`; the settings, the schedule, the log and the sources are their
own modules.)

One frame of a :class:`LiveSession`:

1. the newest frame from the source (:class:`studio.io.camera.CameraSource` captures in its
   own thread; frames the loop was too slow to take are dropped and counted; a video file
   starts playing only after the warm-up, :meth:`LiveSession.begin`),
2. the fit, started from the previous frame's fit, re-initialised from the face detector
   when tracking is lost (:class:`studio.pipeline.track.Tracker`),
3. the shape and colour appearance parameters of the fitted points, taken as the export
   takes them from a track (the shape's projection and the export's face-box projector,
   :class:`studio.pipeline.export.frame.FaceBoxProjector`, so a live frame equals the
   export's frame of the same video and settings), the manipulation with the settings in force
   at the frame's time (:class:`LiveSettings`, changed by the GUI, hotkeys or a
   :class:`Schedule`; :func:`studio.core.manipulate.manipulate_frame`),
4. the rendering through the one compositor (:class:`studio.render.compositor.Compositor`,
   moderngl or the CPU): by default the model-only face on the plain background; for the
   own face, where the experimenter chose it (``render="video"``), the camera frame's own
   pixels warped to the manipulated shape plus the model's change of appearance,
5. the hand-off to the sinks: *participant* sinks (the participant's window, a virtual
   camera) get a :class:`ParticipantFrame`, *monitor* sinks (the experimenter's window) a
   :class:`MonitorFrame`, and the session log gets one CSV row.

Blindness
---------
The participant must never see the raw camera image, not for one frame. This is structural:

* by default (``render="model"``) the participant image is drawn by the compositor onto
  the plain background colour (``canvas=None``); camera pixels are never an input of that
  drawing. The video-pixel render is the experimenter's explicit choice (a setting, a
  condition or schedule key), for the own face only: with a target (a copy or map), during
  a cross-fade to or from one, and for the neutral face, the model-only render is used,
  and a setting or schedule that asks for video pixels with a target is refused
  (:data:`~studio.pipeline.live.settings.VIDEO_REFUSED`). Each frame's mode is in the log;
* participant sinks receive only :class:`ParticipantFrame` objects, which refuse to be made
  anywhere but in this module's render path (a private token), and whose image is a
  read-only array that shares no memory with the camera frame;
* when tracking is lost, the fit or the renderer fails, or the camera drops or errors, the
  participant gets the last good rendered frame again (``held``), or, before the first good
  fit (or when the last good frame was drawn from video pixels and a copy or map is now in
  force), the model's mean face rendered at the last known pose. Nothing else is ever sent.

Warm-up
-------
:meth:`LiveSession.begin` (called by :meth:`~LiveSession.run`, or by the first
:meth:`~LiveSession.step`) makes the GL context and a compositor for every identity and
render mode the settings, conditions and schedule use, draws a frame with each at the
source's frame size, and runs the fitter once on a synthetic frame of that size, all
before the source starts: a video file then starts playing, and a camera's pre-roll (what
it captured meanwhile) is discarded, not counted as dropped. So the first frames are
neither dropped nor late by the start-up.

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

import dataclasses
import os
import threading
import time
from collections import deque
from collections.abc import Callable, Iterable, Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from studio.core.manipulate import (
    TRANSFER_MODES,
    Transfer,
)
from studio.core.model import AAM
from studio.core.threads import acquire_blas_limit, release_blas_limit
from studio.errors import StudioError, VideoError
from studio.io.camera import CapturedFrame
from studio.pipeline.live.frames import (
    _RENDERED,
    LiveSummary,
    MonitorFrame,
    ParticipantFrame,
    percentiles,
)
from studio.pipeline.live.log import SessionLog
from studio.pipeline.live.rendering import (
    FaceRenderer,
    Identity,
    video_allowed,
)
from studio.pipeline.live.schedule import Schedule, ScheduleError, default_conditions
from studio.pipeline.live.settings import (
    LiveSettings,
    LiveValues,
    VideoRenderRefused,
    _target_name,
    implied_changes,
)
from studio.pipeline.live.sources import open_source

DEFAULT_BACKGROUND = (0, 0, 0)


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
        fitter: str = "adaptive",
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
            try:
                initial = LiveValues.coerce(settings)
                if mode is not None and initial.target is None:
                    initial = initial.replace(target=next(iter(self.targets)), transfer=mode)
            except VideoRenderRefused as e:
                raise VideoRenderRefused(f"the session's start settings: {e.problem}") from None
            self.settings = LiveSettings(initial)
        if schedule is not None:
            missing = schedule.targets() - set(self.targets)
            if missing:
                raise ScheduleError(
                    f"the schedule names target model(s) {', '.join(sorted(missing))}, "
                    f"but the session has {', '.join(self.targets) or 'no target model'}",
                    schedule.path,
                )
            schedule.check_timeline(self.settings.values)  # ScheduleError: refused
            self.settings.set_schedule(schedule)
        self._check_target(self.settings.values.target)
        self._initial_values = self.settings.values
        if schedule is not None and schedule.conditions:
            self.conditions = dict(schedule.conditions)
        else:
            self.conditions = default_conditions(list(self.targets))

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

            tracker = Tracker(self.model, init_points=init_points, detector=detector, fitter=fitter)
        self.tracker = tracker
        self._init_points = None if init_points is None else np.asarray(init_points, np.float64)
        # the export's projection of a frame's appearance (the same class, so the
        # participant sees what the export of the same video makes; see _process)
        from studio.pipeline.export.frame import FaceBoxProjector

        self._project = FaceBoxProjector(self.model)

        # what the participant sees; the manipulation states of every face the session
        # may show (the copy model and the map are computed here, not mid-session)
        self.faces = FaceRenderer(
            self.model,
            self.targets,
            renderer=renderer,
            background=self.background,
            feather_px=self.feather_px,
            limit_sd=self.limit_sd,
            transfer=self._transfer_cache,
            init_points=self._init_points,
            note=self._note_once,
        )
        for key in self._identity_keys():
            self.faces.identity(key)

        _load_detector(getattr(self.tracker, "detector", None))
        self.source, self._own_source = open_source(source, pace)
        self._clock = clock
        self._fps = float(getattr(self.source, "fps", None) or 25.0)
        self._begun = False
        self.warm_up_ms = 0.0  # the fitter's warm-up (the last one)
        self._base_captured = 0  # a camera's pre-roll (captured before the session began)
        self._base_dropped = 0
        self.log = SessionLog(log_path) if log_path is not None else None

        # per-frame state (the session's thread)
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
        #: the first error that ended a :meth:`start`-ed session's thread (not a source's)
        self.failure: BaseException | None = None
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
        keys = {(None, None), self.settings.values.identity, self.settings.upcoming().identity}
        changes = [c.changes for c in self.conditions.values()]
        if self.schedule is not None:
            changes += [e.changes for e in self.schedule.timeline]
        for ch in changes:
            t = _target_name(ch.get("target"))
            if t:
                keys.add((t, ch.get("transfer", "copy")))
        return sorted(keys, key=lambda k: (k[0] or "", k[1] or ""))

    @property
    def _identities(self) -> dict[tuple[str | None, str | None], Identity]:
        return self.faces.identities

    def _draw(self, key, values: LiveValues, p, lam, q, *args) -> np.ndarray:
        """One face's image (:meth:`FaceRenderer.draw`)."""
        return self.faces.draw(key, values, p, lam, q, *args)

    def video_render_used(self) -> bool:
        """Whether the settings in force, those the next frame moves to (a slider's change
        since the session was made: :meth:`LiveSettings.upcoming`), a condition or the
        schedule use ``render="video"`` (then the video-pixel compositor is made and drawn
        at the warm-up too)."""
        changes = [{"render": self.settings.values.render}]
        changes.append({"render": self.settings.upcoming().render})
        changes += [c.changes for c in self.conditions.values()]
        if self.schedule is not None:
            changes += [e.changes for e in self.schedule.timeline]
        return any(ch.get("render") == "video" for ch in changes)

    @property
    def renderer_info(self) -> str:
        return self.faces.info

    @property
    def renderer_kind(self) -> str:
        """ "gl" or "cpu" (after a fallback)."""
        return self.faces.kind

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
        changes = implied_changes(changes)
        target = _target_name(changes.get("target", self.settings.values.target))
        self._check_target(target)
        key = (
            (target, changes.get("transfer", self.settings.values.transfer))
            if target
            else (None, None)
        )
        self.faces.identity(key)  # (made on the caller's thread, not mid-frame)
        try:
            self.settings.request(changes, d, name or "", origin="hotkey" if name else "api")
        except VideoRenderRefused as e:
            if not name:
                raise
            raise VideoRenderRefused(f"condition {name!r}: {e.problem}") from None

    def reset_reference_pose(self) -> None:
        """Take the next tracked pose as the reference the pose gain scales about."""
        self.faces.set_reference_pose(None)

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
            # Whatever fails (a frame, the log, the close) ends the thread, stops the
            # source and is reported once, as the first error; on_finished always runs.
            try:
                self.run(max_frames)
            except Exception as e:  # noqa: BLE001 - reported in the summary
                self._fail(e)
            finally:
                try:
                    self.close()
                except Exception as e:  # noqa: BLE001
                    self._fail(e)
                if on_finished is not None:
                    on_finished(self.summary())

        self._thread = threading.Thread(target=target, name="LiveSession", daemon=True)
        self._thread.start()
        return self._thread

    def _fail(self, e: BaseException) -> None:
        if self.failure is None:
            self.failure = e
            self._note_once(f"the session stopped: {type(e).__name__}: {e}")
        self._stop.set()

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

        Begins the session first (:meth:`begin`: the warm-up, then the source starts), so
        the first frames are neither dropped nor late by the start-up."""
        self.begin()
        while not self._stop.is_set() and not (cancel is not None and cancel()):
            if max_frames is not None and self.frames >= max_frames:
                break
            if self.step() is None and self.ended:
                break
        return self.summary()

    def _source_size(self) -> tuple[int, int] | None:
        w = int(getattr(self.source, "width", 0) or 0)
        h = int(getattr(self.source, "height", 0) or 0)
        return (w, h) if w > 0 and h > 0 else None

    def begin(self) -> None:
        """Warm up, then start the source (once; on the thread that runs the frames).

        When the source reports its frame size (a camera, a video file), :meth:`warm_up`
        runs at that size; then the source is started (``start()``, a video file) and a
        camera's pre-roll (frames it captured before now) is discarded and left out of the
        counts. A source that reports no size is warmed up at its first frame."""
        if self._begun:
            return
        self._begun = True
        if self._blas_threads is not None and not self._blas_held:
            acquire_blas_limit(self._blas_threads)
            self._blas_held = True
        size = self._source_size()
        if size is not None:
            self.warm_up(size)
        start = getattr(self.source, "start", None)
        if callable(start):
            start()
        if size is None and (size := self._source_size()) is not None:
            self.warm_up(size)
        if not getattr(self.source, "is_file", False):
            try:
                self.source.latest(0.0)  # the pre-roll's newest frame, if any: not ours
            except VideoError:
                pass  # the first step reports it
        self._base_captured = int(getattr(self.source, "captured", 0))
        self._base_dropped = int(getattr(self.source, "dropped", 0))

    def warm_up(self, size: tuple[int, int]) -> None:
        """Make the compositors for frames of ``size`` (width, height) and draw a frame
        with each (GL context, shaders, textures: every identity the settings, conditions
        and schedule name, in every render mode they use), and run the fitter once on a
        synthetic frame of that size; on the calling thread, which must be the one that
        runs the frames. Nothing is sent to the sinks. (The face detector is loaded when
        the session is made.)"""
        self.faces.resize(size)
        sf = self.settings.value_at(0.0)
        values = sf.values.replace(target=None, render="model")
        zeros_p = np.zeros(self.model.n_shape_modes)
        zeros_a = np.zeros(self.model.n_appearance_modes)
        pose = self.faces.default_pose()
        face = None
        # a face a slider chose since the session was made (a target no condition names)
        for key in self._identity_keys():
            if key not in self._identities:
                try:
                    self.faces.identity(key)
                except Exception as e:  # noqa: BLE001 - the frames will report it again
                    self._note_once(f"warm-up of the face {key} failed ({type(e).__name__}: {e})")
        for key in list(self._identities):
            try:
                for _ in range(2):  # (llvmpipe finishes some first-use work at the 2nd)
                    img = self._draw(key, values, zeros_p, zeros_a, pose, "model")
                if key == (None, None):
                    face = img
            except Exception as e:  # noqa: BLE001 - the frames will report it again
                self._note_once(f"warm-up of the renderer failed ({type(e).__name__}: {e})")
        if face is None:
            w, h = self.faces.size
            face = np.full((h, w, 3), 128, np.uint8)
        points = self.model.shape_instance(zeros_p, pose)
        if self.video_render_used():
            try:
                # also from a canvas whose eyes and inner mouth are narrower than the output's,
                # so the fill, cavity and teeth runs meet llvmpipe before a participant does
                for canvas_points in (points, points, _narrowed(self.model, points)):
                    self._draw(
                        (None, None),
                        values,
                        zeros_p,
                        zeros_a,
                        pose,
                        "video",
                        face,
                        canvas_points,
                        zeros_a,
                    )
            except Exception as e:  # noqa: BLE001
                self._note_once(
                    f"warm-up of the video-pixel render failed ({type(e).__name__}: {e})"
                )
        self._warm_fitter(face, points)

    def _warm_fitter(self, image: np.ndarray, points: np.ndarray) -> None:
        """Fit once from ``points`` on ``image`` (first-call costs: pyramid buffers, BLAS
        threads, OpenCV), and project the appearance. The tracker's state is untouched."""
        t = time.perf_counter()
        try:
            warm = getattr(self.tracker, "warm_up", None)
            fitter = getattr(self.tracker, "fitter", None)
            if callable(warm):
                warm(image)
            elif fitter is not None and hasattr(fitter, "fit"):
                import cv2

                grey = cv2.cvtColor(image, cv2.COLOR_RGB2GRAY)
                iters = getattr(self.tracker, "init_iterations", None)
                if iters is not None:
                    fitter.fit(grey, points, n_iterations=iters, pose_iterations=5, tol=0.01)
                fitter.fit(grey, points)
            self._project(image, points)
        except Exception as e:  # noqa: BLE001 - tracking will meet the problem and say so
            self._note_once(f"warm-up of the fitter failed ({type(e).__name__}: {e})")
        self.warm_up_ms = 1e3 * (time.perf_counter() - t)

    def step(self, timeout: float | None = None) -> MonitorFrame | None:
        """Process one frame: wait for the newest, track, manipulate, render, hand off.

        Begins the session first if :meth:`run` did not (:meth:`begin`). Returns the
        :class:`MonitorFrame`, or None when no frame came within ``timeout`` (default
        ``frame_timeout``) or the source has ended or failed (:attr:`ended`,
        :attr:`error`). The participant's last image stays as it was in that case.
        """
        if self._closed:
            raise RuntimeError("the session is closed")
        self.begin()
        try:
            frame = self._next_frame(self.frame_timeout if timeout is None else timeout)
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

    def _next_frame(self, timeout: float) -> CapturedFrame | None:
        """The source's newest frame, waiting up to ``timeout`` s in short slices that
        check :meth:`stop` (a stop is answered within 0.1 s, not at the timeout)."""
        deadline = time.perf_counter() + max(0.0, float(timeout))
        while True:
            remaining = deadline - time.perf_counter()
            frame = self.source.latest(max(0.0, min(0.1, remaining)))
            if frame is not None or remaining <= 0.1 or self._stop.is_set():
                return frame
            if getattr(self.source, "ended", False) or not getattr(self.source, "running", True):
                return None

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
        rgb = frame.rgb
        h, w = rgb.shape[:2]
        if self.faces.size != (w, h):
            self.warm_up((w, h))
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
        except Exception as e:  # noqa: BLE001 - a failing fit must not show the camera
            self._note_once(f"tracking failed ({type(e).__name__}: {e}); holding the output")
            lost = True
        fit_ms = 1e3 * (time.perf_counter() - t_fit)

        t_ren = time.perf_counter()
        image = None
        if not lost:
            try:
                # the parameters of the tracked points as the export takes them from a
                # track (FrameRenderer.render): the shape's projection and the face box's
                # appearance projection, so a live frame is the export's frame of the same
                # video (tests/pipeline/test_live_export_agree.py)
                shape_params, pose = self.model.shape.project(points)
                if self.faces.reference_pose is None:
                    self.faces.set_reference_pose(pose)
                app = self._project(rgb, points)
                image, mode = self.faces.render(sf, shape_params, app, pose, rgb, points)
                self._last_pose = pose
            except Exception as e:  # noqa: BLE001 - hold the last good frame instead
                self._note_once(f"rendering failed ({type(e).__name__}: {e}); holding the output")
                image = None
        held = image is None
        if held:
            last = self._last_good
            if last is not None and (last.render == "model" or video_allowed(sf)):
                image, mode = last.image, last.render
            else:  # never a video-pixel frame again once a copy or map is in force
                image, mode = self.faces.neutral(sf, self._last_pose), "model"
        out = ParticipantFrame(
            image,
            frame.index,
            frame.capture_ts,
            time.perf_counter(),
            held,
            _RENDERED,
            render=mode,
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
            dropped=self._dropped(),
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
            captured=int(getattr(self.source, "captured", self.frames)) - self._base_captured,
            dropped=self._dropped(),
            lost=self.lost_frames,
            held=self.held_frames,
            duration_s=dur,
            fps=(self.frames - 1) / dur if dur > 0 else 0.0,
            latency_ms=percentiles(self._lat),
            fit_ms=percentiles(self._fit),
            render_ms=percentiles(self._ren),
            renderer=self.renderer_info,
            ended=self.ended,
            error=self._error_text(),
            notes=list(self.notes),
        )

    def _error_text(self) -> str | None:
        if self.error is not None:
            return str(self.error)
        if self.failure is not None:
            return f"{type(self.failure).__name__}: {self.failure}"
        return None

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
            "video_render_used": self.video_render_used(),
            "warm_up_ms": self.warm_up_ms,
            "machine": {"platform": platform.platform(), "cpu_count": os.cpu_count()},
            "summary": dataclasses.asdict(self.summary()),
        }

    def _dropped(self) -> int:
        """Frames the source dropped since the session began (not the pre-roll)."""
        return int(getattr(self.source, "dropped", 0)) - self._base_dropped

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
                self.faces.release()
                if self._blas_held:
                    self._blas_held = False
                    release_blas_limit()

    def __enter__(self) -> LiveSession:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def _narrowed(model: AAM, points: np.ndarray, f: float = 0.4) -> np.ndarray:
    """``points`` with the eyes and the inner mouth closed to ``f`` of their height about
    their centres (a canvas against which the output's eyes and mouth are opened wider)."""
    out = np.array(points, dtype=np.float64)
    groups = getattr(model.template, "groups", None) or {}
    for g in ("mouth_inner", "right_eye", "left_eye"):
        idx = groups.get(g)
        if idx is None or len(idx) < 3:
            continue
        idx = np.asarray(idx)
        cy = out[idx, 1].mean()
        out[idx, 1] = cy + f * (out[idx, 1] - cy)
    return out
