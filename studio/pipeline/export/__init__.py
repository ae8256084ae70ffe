"""Stimulus export: a tracked video re-rendered with the face manipulated.

The package's parts, each a module:

* :mod:`.settings`: :class:`ExportSettings`, :class:`ExportResult`, :class:`ExportError`,
  the formats' names and versions;
* :mod:`.inputs`: model files, tracks as per-frame points, :class:`BackgroundVideo`, file
  hashes, :func:`machine_info`;
* :mod:`.frame`: :class:`FrameRenderer`, one output frame from a frame and its tracked
  points (the export loop and the window's preview call it);
* :mod:`.stages`: the decode/render/encode threads and queues that never wait forever;
* :mod:`.video`: :func:`export_video`, the export of one stimulus;
* :mod:`.record`: the settings record and parameters CSV, :func:`read_record`,
  :func:`reproduce`;
* :mod:`.sets`: export sets (:class:`Condition`, :func:`read_export_set`,
  :func:`export_set`, :func:`iter_manifest`).

``from studio.pipeline.export import X`` works for every public name.
"""

from __future__ import annotations

from studio.core.texture import Projector as _Projector  # the old private names
from studio.core.texture import Texturer as _Texturer
from studio.core.texture import fill_linear as _fill_linear

from .frame import (
    FACES,
    FaceBoxProjector,
    FrameRenderer,
    RenderedFrame,
    face_of,
    track_reference,
)
from .inputs import BackgroundVideo, machine_info
from .record import read_record, reproduce
from .sets import Condition, export_set, iter_manifest, read_export_set
from .settings import (
    BACKGROUNDS,
    EXPORT_FORMAT,
    EXPORT_VERSION,
    MANIFEST_FORMAT,
    RENDER_MODES,
    RENDERERS,
    SET_FORMAT,
    ExportError,
    ExportResult,
    ExportSettings,
    ExportWriteError,
)
from .stages import _open_writer
from .video import export_video

__all__ = [
    "BACKGROUNDS",
    "EXPORT_FORMAT",
    "EXPORT_VERSION",
    "MANIFEST_FORMAT",
    "FACES",
    "RENDER_MODES",
    "RENDERERS",
    "SET_FORMAT",
    "BackgroundVideo",
    "Condition",
    "ExportError",
    "ExportResult",
    "ExportSettings",
    "ExportWriteError",
    "FaceBoxProjector",
    "FrameRenderer",
    "RenderedFrame",
    "export_set",
    "export_video",
    "face_of",
    "iter_manifest",
    "machine_info",
    "read_export_set",
    "read_record",
    "reproduce",
    "track_reference",
    "_Projector",
    "_Texturer",
    "_fill_linear",
    "_open_writer",
]
