"""Stimulus export: a tracked video re-rendered with the face manipulated.

For every frame of the source video: the colour appearance parameters of the frame under the
tracked shape (:meth:`AAM.project_appearance`), the manipulation
(:class:`studio.core.manipulate.ManipulationPipeline`: smoothing, delay, transfer, limits,
gains, fold guard), the manipulated appearance texture and shape synthesised by the output
model, rendered with feathered compositing into the frame (or onto a plain colour) and
written as H.264 with the source's audio carried over. Same frame count and rate as the
source. Frames where tracking failed are written unmodified and flagged.

Next to ``OUT.mp4`` the export writes

* ``OUT.json``: the settings record (every setting, the sha256 of the source video, the
  track and the model files, studio version, renderer, frame count); :func:`reproduce`
  re-runs an export from it;
* ``OUT.params.csv``: the manipulated shape, appearance and pose parameters per frame.

:func:`export_set` runs a condition matrix (e.g. gains x targets) across processes and writes
one manifest of the outputs.

Decoding, compute/render and encoding run in three threads connected by small queues
(PyAV releases the GIL while it decodes and encodes; numpy and the GL driver do while they
work), so on two cores the three stages overlap.
"""

from __future__ import annotations

import csv
import queue
import threading
import time
from pathlib import Path
from typing import Any

import numpy as np

import studio
from studio.core.manipulate import ManipulationPipeline, reference_pose
from studio.core.model import AAM
from studio.core.texture import Projector as _Projector
from studio.core.texture import Texturer as _Texturer
from studio.core.threads import limit_blas_threads
from studio.errors import Cancelled
from studio.io.atomic import atomic_path, write_json_atomic

from .inputs import (
    BackgroundVideo,
    _load_model,
    _model_record,
    _sha256,
    _track_points,
    machine_info,
)
from .record import _fmt, _params_header
from .renderers import _make_renderer
from .settings import (
    EXPORT_FORMAT,
    EXPORT_VERSION,
    Cancel,
    ExportError,
    ExportResult,
    ExportSettings,
    Progress,
)
from .stages import _END, _open_writer, _put, _Stage


def _output_reference(pipe: ManipulationPipeline) -> np.ndarray:
    """The pipeline's reference pose (source frame) in the output model's frame."""
    from studio.core.manipulate import pose_to_target_frame

    ref = pipe.state.reference_pose
    al = pipe.state.alignment
    return ref if al is None else pose_to_target_frame(ref, al)


def export_video(
    video: str | Path,
    model: AAM | str | Path,
    track: Any,
    out_path: str | Path,
    settings: Any = None,
    target_model: AAM | str | Path | None = None,
    renderer: str = "gl",
    progress: Progress | None = None,
    cancel: Cancel | None = None,
    *,
    record: bool = True,
) -> ExportResult:
    """Export a stimulus: ``video`` re-rendered with the face manipulated.

    Parameters
    ----------
    video : source video file
    model : the source person's AAM (or its model file; a file is recorded by sha256)
    track : the track of ``video`` with ``model``: a ``Track``, a track CSV path, or
        (n_frames, n_points, 2) points with NaN where tracking failed
    out_path : the output video (.mp4, .mov, .mkv)
    settings : ExportSettings, Manipulation (core or the document's) or a dict
    target_model : the model the behaviour is copied/mapped onto, when the manipulation
        names a transfer target
    renderer : "gl" (falls back to "cpu" without OpenGL, noted in the result) or "cpu"
    progress : called with (frames done, total)
    cancel : polled once per frame; True stops the export, removes the partial output and
        raises :class:`studio.errors.Cancelled`
    record : write ``OUT.json`` and ``OUT.params.csv``

    Returns
    -------
    ExportResult
    """
    # the per-frame products are small: BLAS threads would only compete with decode/encode
    with limit_blas_threads(1):
        return _export_video(
            video,
            model,
            track,
            out_path,
            settings,
            target_model,
            renderer,
            progress,
            cancel,
            record,
        )


def _export_video(
    video, model, track, out_path, settings, target_model, renderer, progress, cancel, record
) -> ExportResult:
    from studio.io.video import VideoReader

    t0 = time.perf_counter()
    s = ExportSettings.coerce(settings)
    m = s.manipulation
    out_path = Path(out_path)
    video = Path(video)
    src, src_path = _load_model(model)
    tgt, tgt_path = _load_model(target_model)
    assert src is not None
    if m.transfer_target is None:
        tgt, tgt_path = None, None
    elif tgt is None:
        raise ExportError(
            f"the settings carry the face onto {m.transfer_target!r}; give that model "
            f"(target_model / --target)"
        )
    notes: list[str] = []
    reader = VideoReader(video)
    bg: BackgroundVideo | None = None
    try:
        n = reader.n_frames
        rate = reader.rate
        size = (reader.width, reader.height)
        tp = _track_points(track, n, src.template.n_points)
        if not tp.ok.any():
            notes.append("tracking failed on every frame: the output is the source")
        ref = None
        if tp.ok.any():
            ref = reference_pose(
                np.stack(
                    [
                        src.shape.project(p)[1]
                        for p in tp.points[tp.ok][:: max(1, tp.ok.sum() // 200)]
                    ]
                )
            )
        pipe = ManipulationPipeline(src, m, tgt, fps=float(rate), reference=ref)
        out_model = pipe.output_model
        n_values = 4 + out_model.n_shape_modes + out_model.n_appearance_modes
        project = _Projector(src)
        texturer = _Texturer(out_model)
        if s.background == "video":
            bg = BackgroundVideo(
                s.background_video, s.background_track, out_model, s.background_frame
            )
            size = bg.size
        render = _make_renderer(renderer, out_model, size, notes)
        rows: list[list[str]] = []
        failed: list[int] = []
        stop = threading.Event()
        q_in: queue.Queue = queue.Queue(maxsize=6)
        q_out: queue.Queue = queue.Queue(maxsize=6)
        writer, x264_asm = _open_writer(
            out_path, rate, size, s, video if reader.has_audio else None, notes
        )

        def decode() -> None:
            for i, _, img in reader.frames():
                if not _put(q_in, (i, img), stop):
                    return
            _put(q_in, _END, stop)

        def encode() -> None:
            while True:
                try:
                    item = q_out.get(timeout=0.1)
                except queue.Empty:
                    if stop.is_set():
                        return
                    continue
                if item is _END:
                    return
                writer.write(item)

        dec, enc = _Stage(decode, "export-decode"), _Stage(encode, "export-encode")
        dec.start()
        enc.start()
        done = 0
        try:
            while True:
                for st in (dec, enc):
                    if st.error is not None:
                        raise st.error
                try:
                    item = q_in.get(timeout=0.1)
                except queue.Empty:
                    if not dec.is_alive() and dec.error is None and q_in.empty():
                        break
                    continue
                if item is _END:
                    break
                if cancel is not None and cancel():
                    raise Cancelled()
                i, frame = item
                canvas = frame if bg is None else bg.canvas(i)
                if tp.ok[i]:
                    pts = tp.points[i]
                    p, q = src.shape.project(pts)
                    lam = project(frame, pts)
                    o = pipe.step(i, p, lam, q)
                    if bg is not None:
                        o.pose = bg.pose(i, o.pose, _output_reference(pipe))
                        canvas = bg.moved_canvas(i, o.pose)
                    detail = None
                    if s.detail > 0:  # no transfer: the output model is the source's
                        detail = texturer.residual(project.last_values, lam, s.detail)
                    texture = texturer(o.appearance_params, detail)
                    dst = out_model.shape_instance(o.shape_params, o.pose)
                    image = render(texture, dst, canvas, s)
                    rows.append(
                        [
                            str(i),
                            "1",
                            *map(_fmt, o.pose),
                            *map(_fmt, o.shape_params),
                            *map(_fmt, o.appearance_params),
                        ]
                    )
                else:
                    image = canvas
                    failed.append(i)
                    rows.append([str(i), "0"] + [""] * n_values)
                if not _put(q_out, image, stop):
                    break
                done += 1
                if progress is not None:
                    progress(done, n)
            _put(q_out, _END, stop)
            enc.join()
            if enc.error is not None:
                raise enc.error
            if dec.error is not None:
                raise dec.error
            if done < n:
                notes.append(f"the source decoded only {done} of {n} frames")
            writer.close()
        except BaseException:
            stop.set()
            dec.join(timeout=5)
            enc.join(timeout=5)
            writer.abort()
            raise
        finally:
            render_info = render.info()
            render.close()
    finally:
        reader.close()
        if bg is not None:
            bg.close()
    seconds = time.perf_counter() - t0
    record_path = out_path.with_suffix(".json")
    params_path = out_path.with_name(out_path.stem + ".params.csv")
    result = ExportResult(
        path=out_path,
        record_path=record_path,
        params_path=params_path,
        n_frames=done,
        fps=float(rate),
        failed_frames=failed,
        renderer=render.name,
        seconds=seconds,
        notes=notes,
    )
    if record:
        header = _params_header(out_model.n_shape_modes, out_model.n_appearance_modes)
        with atomic_path(params_path) as tmp, open(tmp, "w", newline="", encoding="utf-8") as f:
            w = csv.writer(f)
            w.writerow(header)
            w.writerows(rows)
        rec = {
            "format": EXPORT_FORMAT,
            "version": EXPORT_VERSION,
            "studio_version": studio.__version__,
            "created": time.strftime("%Y-%m-%dT%H:%M:%S%z"),
            "output": {
                "path": str(out_path.resolve()),
                "sha256": _sha256(out_path),
                "codec": "h264",
                "n_frames": done,
                "fps": float(rate),
                "rate": f"{rate.numerator}/{rate.denominator}",
                "size": list(size),
                "audio": bool(reader.has_audio),
                "crf": s.crf,
                "preset": s.preset,
                "x264_asm": x264_asm,
            },
            "source": {
                "path": str(video.resolve()),
                "sha256": _sha256(video),
                "n_frames": n,
            },
            "track": {
                "path": None if tp.path is None else str(tp.path.resolve()),
                "sha256": _sha256(tp.path),
                "n_tracked": int(tp.ok.sum()),
            },
            "background_video": None
            if bg is None
            else {
                "path": str(bg.path.resolve()),
                "sha256": _sha256(bg.path),
                "track": None if bg.track_path is None else str(bg.track_path.resolve()),
                "track_sha256": _sha256(bg.track_path),
                "frame": bg.frame,
            },
            "model": _model_record(src, src_path),
            "target_model": _model_record(tgt, tgt_path),
            "renderer": render.name,
            "renderer_requested": renderer,
            "renderer_info": render_info,
            "settings": s.to_dict(),
            "frame_count": done,
            "failed_frames": failed,
            "params_csv": params_path.name,
            "seconds": round(seconds, 3),
            "machine": machine_info(),
            "notes": notes,
        }
        write_json_atomic(record_path, rec)
    return result
