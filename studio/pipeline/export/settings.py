"""Export settings, the result dataclass, the formats' names and :class:`ExportError`."""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from studio.core.manipulate import Manipulation
from studio.errors import FileWriteError, StudioError

EXPORT_FORMAT = "studio-export"
EXPORT_VERSION = 3
"""2: the ``render`` setting and the record's ``face``; records of version 1 (no ``render``)
were rendered model-only and read back as ``render="model"``. 3: the manipulation's
``limit_mode`` (and ``gain_reference``, which some version-2 records hold); a record of
version <= 2 without them was made about the mean with the training-range clamp and reads
back as ``gain_reference="mean"``, ``limit_mode="training"``
(:func:`studio.core.manipulate.settings_of_old_file`)."""
SET_FORMAT = "studio-export-set"
MANIFEST_FORMAT = "studio-export-manifest"
RENDERERS = ("gl", "cpu")
BACKGROUNDS = ("composite", "plain", "video")
RENDER_MODES = ("video", "model")

Progress = Callable[[int, int], None]
Cancel = Callable[[], bool]


class ExportError(StudioError):
    """An export cannot run: inputs that do not fit together, a changed input on reproduce,
    a malformed settings or set file."""


class ExportWriteError(ExportError, FileWriteError):
    """Writing an output failed part-way (e.g. the disk is full); the partial output was
    removed and a previous file at that path left untouched. A
    :class:`~studio.errors.FileWriteError` too: the CLI exits with status 1."""


@dataclass(frozen=True, eq=False)
class ExportSettings:
    """Everything besides the inputs that decides an exported stimulus.

    Attributes
    ----------
    manipulation : studio.core.manipulate.Manipulation
    render : "video" (the default: the frame's own pixels warped to the manipulated shape
        plus the appearance change the model predicts, :mod:`studio.render.compositor`) or
        "model" (the paper's model-only face). A copy or map without a background video is
        always drawn model-only on the plain background colour (no pixel of the source
        person's frame reaches it); the record's ``face`` says which was drawn
    background : "composite" (the face feathered into the source frame), "plain" (the
        face on ``background_colour``) or "video" (the face feathered into frames of
        ``background_video``, e.g. the target person's own video for a map or copy: see
        :class:`BackgroundVideo`)
    background_colour : (r, g, b) uint8 for the plain background
    background_video, background_track : the canvas video for ``background="video"`` and
        its track (a track CSV or ``.npy`` of points, with the output model's template): where
        the face sits in each canvas frame
    background_frame : one frame of ``background_video`` as a still canvas, the face's pose
        following the source's head movement from that frame's pose (see
        :class:`BackgroundVideo`); None runs the canvas video in sequence (looping) with the
        face at the canvas's own tracked pose
    feather_px : width of the feathered edge of the face, pixels
    colour_match : "none", "mean" or "meanstd" (see :func:`studio.core.render_cpu.composite`)
    detail : 0..1, how much of each frame's own detail, the part of its appearance the
        model cannot represent (the projection residual in the base frame: skin texture,
        the teeth and eyes of that frame), is carried onto the manipulated face. 0 (the
        default) renders the face from the model alone, as the paper does; 1 adds the whole
        residual, warped with the manipulated shape, so gain 1 gives back the frame (to
        resampling) and gains change only what the model represents. Not with a transfer
        onto another person (it would carry the source's identity)
    crf, preset : libx264 quality and speed
    """

    manipulation: Manipulation = field(default_factory=Manipulation)
    render: str = "video"
    background: str = "composite"
    background_colour: tuple[int, int, int] = (128, 128, 128)
    background_video: str | None = None
    background_track: str | None = None
    background_frame: int | None = None
    feather_px: float = 4.0
    colour_match: str = "none"
    detail: float = 0.0
    crf: int = 18
    preset: str = "veryfast"

    def __post_init__(self) -> None:
        s = object.__setattr__
        s(self, "manipulation", Manipulation.coerce(self.manipulation))
        if self.render not in RENDER_MODES:
            raise ValueError(f"render must be 'video' or 'model', got {self.render!r}")
        if self.background not in BACKGROUNDS:
            raise ValueError(
                f"background must be 'composite', 'plain' or 'video', got {self.background!r}"
            )
        for name in ("background_video", "background_track"):
            v = getattr(self, name)
            s(self, name, None if v is None else str(v))
        if self.background == "video" and (
            self.background_video is None or self.background_track is None
        ):
            raise ValueError("background 'video' needs background_video and background_track")
        f = self.background_frame
        if f is not None:
            if isinstance(f, bool) or int(f) != f or int(f) < 0:
                raise ValueError(f"background_frame must be a frame index >= 0, got {f!r}")
            s(self, "background_frame", int(f))
        col = tuple(int(c) for c in self.background_colour)
        if len(col) != 3 or not all(0 <= c <= 255 for c in col):
            raise ValueError(f"background_colour must be three values 0..255, got {col}")
        s(self, "background_colour", col)
        s(self, "feather_px", float(self.feather_px))
        if not self.feather_px >= 0:
            raise ValueError(f"feather_px must be >= 0, got {self.feather_px}")
        if self.colour_match not in ("none", "mean", "meanstd"):
            raise ValueError(f"colour_match must be none, mean or meanstd: {self.colour_match!r}")
        s(self, "detail", float(self.detail))
        if not (0.0 <= self.detail <= 1.0):
            raise ValueError(f"detail must be in [0, 1], got {self.detail}")
        if self.detail > 0 and self.manipulation.transfer_target is not None:
            raise ValueError(
                "detail carries the source person's own appearance into the output; it "
                "cannot be used with a transfer onto another model (set detail 0)"
            )
        s(self, "crf", int(self.crf))

    def replace(self, **changes: Any) -> ExportSettings:
        """A copy with ``changes``; manipulation fields may be given directly."""
        own = {f.name for f in dataclasses.fields(self)}
        mine = {k: v for k, v in changes.items() if k in own}
        manip = {k: v for k, v in changes.items() if k not in own}
        if manip:
            mine["manipulation"] = mine.get("manipulation", self.manipulation).replace(**manip)
        return dataclasses.replace(self, **mine)

    def to_dict(self) -> dict[str, Any]:
        return {
            "manipulation": self.manipulation.to_dict(),
            "render": self.render,
            "background": self.background,
            "background_colour": list(self.background_colour),
            "background_video": self.background_video,
            "background_track": self.background_track,
            "background_frame": self.background_frame,
            "feather_px": self.feather_px,
            "colour_match": self.colour_match,
            "detail": self.detail,
            "crf": self.crf,
            "preset": self.preset,
        }

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> ExportSettings:
        """From :meth:`to_dict`, or a flat dict mixing export and manipulation fields."""
        own = {f.name for f in dataclasses.fields(cls)}
        kw = {k: v for k, v in d.items() if k in own}
        rest = {k: v for k, v in d.items() if k not in own}
        m = Manipulation.coerce(kw.pop("manipulation", None))
        if rest:
            m = m.replace(**rest)
        return cls(manipulation=m, **kw)

    @classmethod
    def coerce(cls, settings: Any) -> ExportSettings:
        if settings is None:
            return cls()
        if isinstance(settings, cls):
            return settings
        if isinstance(settings, Mapping):
            return cls.from_dict(settings)
        return cls(manipulation=Manipulation.coerce(settings))


@dataclass
class ExportResult:
    """What an export produced.

    Attributes
    ----------
    path, record_path, params_path : the video, ``OUT.json`` and ``OUT.params.csv``
    n_frames : frames written (the source's frame count)
    fps : frame rate (the source's)
    failed_frames : indices of frames passed through unmodified (tracking failed)
    renderer : the renderer actually used ("gl" or "cpu")
    seconds : wall time of the export
    """

    path: Path
    record_path: Path
    params_path: Path
    n_frames: int
    fps: float
    failed_frames: list[int]
    renderer: str
    seconds: float
    notes: list[str] = field(default_factory=list)

    @property
    def speed(self) -> float:
        """Exported video seconds per wall-clock second (3 means three times real time)."""
        return (self.n_frames / self.fps) / self.seconds if self.seconds > 0 else math.inf
