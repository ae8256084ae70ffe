"""Stimulus export: a tracked video re-rendered with the face manipulated.

For every frame of the source video: the colour appearance parameters of the frame under the
tracked shape (:meth:`AAM.project_appearance`), the manipulation
(:class:`studio.core.manipulate.ManipulationPipeline`: smoothing, delay, transfer, limits,
gains, fold guard), the manipulated appearance texture and shape synthesised by the output
model, drawn by :class:`~studio.pipeline.export.frame.FrameRenderer` (the one compositor,
:mod:`studio.render.compositor`: the frame's own pixels warped to the manipulated shape by
default, or the model-only face) and written as H.264 with the source's audio carried
over. Same frame count and rate as the source. Frames where tracking failed are written
unmodified and flagged (see :mod:`.frame` for a copy or map).

Next to ``OUT.mp4`` the export writes

* ``OUT.json``: the settings record (every setting, the sha256 of the source video, the
  track and the model files, studio version, renderer, frame count; the videos are hashed
  beside the export, :class:`.stages.HashBeside`); :func:`reproduce` re-runs an export
  from it;
* ``OUT.params.csv``: the manipulated shape, appearance and pose parameters per frame.

:func:`export_set` runs a condition matrix (e.g. gains x targets) across processes and writes
one manifest of the outputs.

Decoding, compute/render and encoding run in three threads connected by small bounded
queues (PyAV releases the GIL while it decodes, converts colours and encodes; numpy, OpenCV
and the GL driver do while they work), so on two cores the three stages overlap. A stage
that fails stops the others (:mod:`.stages`): the first error is raised, the partial
output removed and an older file at the output path left as it was. The video opens while
the models load (:class:`.stages.Beside`), its opening check's decoder goes on into the
decode stage (``VideoReader(prime=True)``: the first frames are decoded once), and the
decoder runs in the decode stage's own thread (:data:`DECODE_THREADS`): FFmpeg's frame
threads cost more CPU per frame and compete for the cores with x264's and llvmpipe's.

In video mode on the source's own frames (:attr:`FrameRenderer.yuv_passthrough`) and a
source in 8-bit 4:2:0 (:attr:`studio.io.video.VideoReader.yuv_colour`: limited range,
BT.601/709 or untagged, even height), the frames stay yuv from the decoder to the encoder
and only the face's box goes through RGB (see :mod:`.frame`); the output is tagged with the
source's matrix. Otherwise frames are decoded to RGB and encoded as BT.601, as before.
"""

from __future__ import annotations

import contextlib
import csv
import json
import queue
import time
from pathlib import Path
from typing import Any

from studio.core.model import AAM
from studio.core.threads import limit_blas_threads
from studio.errors import Cancelled, StudioError
from studio.io.atomic import atomic_path
from studio.io.files import same_file

from .frame import FrameRenderer, track_reference
from .inputs import BackgroundVideo, _load_model, _track_points
from .record import params_header, params_path_of, record_path_of, settings_record
from .settings import (
    Cancel,
    ExportError,
    ExportResult,
    ExportSettings,
    ExportWriteError,
    Progress,
)
from .stages import END, Beside, HashBeside, Stages, StuckStage, _open_writer

QUEUE_FRAMES = 4
"""Frames the encode queue holds (and the decode queue at least): enough to even out the
stages' jitter; at 1080p a frame is 6 MB (RGB) or 3 MB (yuv)."""

DECODE_AHEAD_BYTES = 64 << 20
"""How far the decoder may run ahead of the renderer, in bytes of decoded frames (up to
:data:`DECODE_AHEAD_MAX` frames): at the start the renderer's first frame (llvmpipe compiles
its programs at the first draw) leaves a core idle that the decoder can use."""

DECODE_AHEAD_MAX = 16

DECODE_THREADS = 1
"""The source's decoder threads (:class:`~studio.io.video.VideoReader` ``threads``): one,
in the decode stage's thread; FFmpeg's frame threads cost more CPU per frame and compete
with x264's and llvmpipe's threads for the cores, and decoding alone is several times
faster than the export (speaker-e, 1080p: about 8 ms of CPU per frame)."""

JOIN_TIMEOUT_S = 10.0
"""How long a failed export waits for its stages to leave."""

ModelFile = str | Path | tuple[str | Path, str | None] | None
"""The file a loaded model came from: a path, or (path, sha256) (see :func:`export_video`)."""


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
    model_file: ModelFile = None,
    target_model_file: ModelFile = None,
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
    model_file, target_model_file : the files ``model`` and ``target_model`` were loaded
        from, when they are given as loaded models (AAM objects; e.g. the batch engine's
        models, loaded once per worker): a path, or ``(path, sha256)`` when the caller
        knows the file's hash (the batch engine keys its cached models by it). The record
        names them as it names a file passed as ``model``; without them a loaded model is
        recorded with no path or hash. Not with a model given as a file.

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
            (model_file, target_model_file),
        )


def _model_and_file(model, model_file: ModelFile, what: str):
    """(AAM or None, path or None, sha256 or None) of ``model`` (an AAM or a file) and the
    file it was loaded from (``model_file``, for an AAM)."""
    m, path = _load_model(model)
    if model_file is None:
        return m, path, None
    if not isinstance(model, AAM):
        raise ValueError(f"{what}_file names the file of a loaded {what}; {what} is a file")
    if isinstance(model_file, (str, Path)):
        return m, Path(model_file), None
    file, sha256 = model_file
    return m, Path(file), sha256


def _refuse_overwriting_inputs(out_path: Path, record: bool, video, model, target, track, s):
    """An :class:`ExportError` when the output (or its record's files) would replace one of
    the export's inputs: the source or background video, a model file, the track CSV. The
    export writes its output atomically, so it would read the input to the end and then
    put the stimulus in its place: the recording lost."""
    outs = [out_path]
    if record:
        outs += [record_path_of(out_path), params_path_of(out_path)]
    inputs = [("source video", video)]
    for what, f in (("model", model), ("target model", target), ("track", track)):
        if isinstance(f, (str, Path)):
            inputs.append((what, Path(f)))
    for what in ("background_video", "background_track"):
        f = getattr(s, what, None)
        if f:
            inputs.append((what.replace("_", " "), Path(f)))
    for out in outs:
        for what, f in inputs:
            if same_file(out, f):
                raise ExportError(
                    f"{out}: is the export's {what}; writing there would replace it: "
                    "choose another output name"
                )


def _export_video(
    video, model, track, out_path, settings, target_model, renderer, progress, cancel, record, files
) -> ExportResult:
    from studio.io.video import VideoReader

    t0 = time.perf_counter()
    s = ExportSettings.coerce(settings)
    m = s.manipulation
    out_path = Path(out_path)
    video = Path(video)
    _refuse_overwriting_inputs(out_path, record, video, model, target_model, track, s)
    # the video opens (its first frames decoded, kept for the decode stage: prime) while
    # the models load; a model's error is still the one raised when both fail
    opening = Beside(lambda: VideoReader(video, prime=True, threads=DECODE_THREADS), "export-open")
    try:
        src, src_path, src_sha = _model_and_file(model, files[0], "model")
        tgt, tgt_path, tgt_sha = _model_and_file(target_model, files[1], "target_model")
        assert src is not None
        if m.transfer_target is None:
            tgt, tgt_path, tgt_sha = None, None, None
        elif tgt is None:
            raise ExportError(
                f"the settings carry the face onto {m.transfer_target!r}; give that model "
                f"(target_model / --target)"
            )
    except BaseException:
        opening.discard(lambda r: r.close())
        raise
    notes: list[str] = []
    reader = opening.result()
    bg: BackgroundVideo | None = None
    fr: FrameRenderer | None = None
    # the record's hashes of the videos, computed beside the export (a long source's
    # hash would otherwise cost its whole read at the end)
    hashes: dict[Path, HashBeside] = {}
    try:
        if record:
            hashes[video] = HashBeside(video)
        n = reader.n_frames
        rate = reader.rate
        size = (reader.width, reader.height)
        tp = _track_points(track, n, src.template.n_points)
        if not tp.ok.any():
            notes.append("tracking failed on every frame: the output is the source")
        ref = track_reference(src, tp.points, tp.ok)
        if s.background == "video":
            out_model = tgt if tgt is not None else src
            bg = BackgroundVideo(
                s.background_video, s.background_track, out_model, s.background_frame
            )
            size = bg.size
            if record and bg.path not in hashes:
                hashes[bg.path] = HashBeside(bg.path, "export-hash-background")
        fr = FrameRenderer(
            src,
            s,
            target_model=tgt,
            size=size,
            renderer=renderer,
            fps=float(rate),
            reference=ref,
            background=bg,
        )
        notes.extend(fr.notes)
        # the frames are stored as decoded (unrotated), so the canvas's display rotation
        # goes with them
        rotation = reader.rotation if bg is None else bg.reader.rotation
        # the yuv passthrough: the source's planes from the decoder to the encoder
        colour = reader.yuv_colour if fr.yuv_passthrough else None
        if fr.yuv_passthrough and colour is None:
            notes.append(
                "the source is not 8-bit limited-range 4:2:0 of an even height: its frames "
                "went through RGB whole (slower than the yuv passthrough)"
            )
        writer, x264_asm = _open_writer(
            out_path, rate, size, s, video if reader.has_audio else None, notes, rotation, colour
        )
        params_path = params_path_of(out_path)
        try:
            with contextlib.ExitStack() as stack:
                sink = None
                if record:
                    # the parameters stream into a temporary file (memory stays flat over
                    # an hour of video) that replaces an older one only after the video
                    # and the record did: a failure leaves the older stimulus, its
                    # parameters and its record together
                    tmp_params = stack.enter_context(_atomic(params_path))
                    f = stack.enter_context(open(tmp_params, "w", newline="", encoding="utf-8"))
                    sink = csv.writer(f).writerow
                    m_out = fr.output_model
                    sink(params_header(m_out.n_shape_modes, m_out.n_appearance_modes))
                done, failed = _run_stages(
                    reader, tp, fr, writer, out_path, n, progress, cancel, sink, colour is not None
                )
                if done < n:
                    notes.append(f"the source decoded only {done} of {n} frames")
                result = ExportResult(
                    path=out_path,
                    record_path=record_path_of(out_path),
                    params_path=params_path,
                    n_frames=done,
                    fps=float(rate),
                    failed_frames=failed,
                    renderer=fr.renderer_name,
                    seconds=0.0,
                    notes=notes,
                )
                _close_writer(writer, out_path)
                if record:
                    result.seconds = time.perf_counter() - t0
                    rec = settings_record(
                        result,
                        settings=s,
                        face=fr.face,
                        rate=rate,
                        size=size,
                        audio=bool(reader.has_audio),
                        x264_asm=x264_asm,
                        video=video,
                        n_source=n,
                        track=tp,
                        background=bg,
                        model=(src, src_path, src_sha),
                        target_model=(tgt, tgt_path, tgt_sha),
                        renderer_requested=renderer,
                        renderer_info=fr.info(),
                        colour=colour,
                        sha256s={p: h.result() for p, h in hashes.items()},
                    )
                    with _atomic(result.record_path) as tmp_record:
                        tmp_record.write_text(json.dumps(rec, indent=2) + "\n", encoding="utf-8")
        except StuckStage as e:
            if "export-encode" not in e.stages:  # else it may still be inside the writer
                writer.abort()
            raise
        except BaseException:
            writer.abort()
            raise
    finally:
        for h in hashes.values():
            h.stop()  # at once: a failed or cancelled export does not wait for its hash
        if fr is not None:
            fr.close()
        reader.close()
        if bg is not None:
            bg.close()
    result.seconds = time.perf_counter() - t0
    return result


@contextlib.contextmanager
def _atomic(path: Path):
    """:func:`studio.io.atomic.atomic_path` whose write errors are :class:`ExportWriteError`."""
    try:
        with atomic_path(path) as tmp:
            yield tmp
    except ExportWriteError:
        raise
    except OSError as e:
        raise ExportWriteError(_problem(e), path) from None


def _close_writer(writer, out_path: Path) -> None:
    try:
        writer.close()
    except (StudioError, OSError) as e:
        raise ExportWriteError(_problem(e), out_path) from None


def _problem(e: BaseException) -> str:
    if isinstance(e, StudioError):
        return e.problem
    if isinstance(e, OSError):
        return f"cannot be written ({e.strerror or e})"
    return str(e)


def _run_stages(
    reader, tp, fr: FrameRenderer, writer, out_path, n, progress, cancel, sink, yuv=False
):
    """Decode (a thread) -> render (this thread: it owns the GL context) -> encode (a
    thread), over bounded queues; any stage failing stops all three (see
    :mod:`.stages`) and the first error is raised. Returns (frames done, failed frame
    indices); each frame's params CSV row goes to ``sink`` (when not None). ``yuv``: the
    frames go as :class:`~studio.io.video.Yuv420` planes (the passthrough), else RGB."""
    stages = Stages()
    frame_bytes = reader.width * reader.height * (3 if not yuv else 1.5)
    ahead = int(min(DECODE_AHEAD_MAX, max(QUEUE_FRAMES, DECODE_AHEAD_BYTES // frame_bytes)))
    q_in: queue.Queue = queue.Queue(maxsize=ahead)
    q_out: queue.Queue = queue.Queue(maxsize=QUEUE_FRAMES)
    failed: list[int] = []
    n_values = fr.n_values

    def decode() -> None:
        for i, _, img in reader.frames(yuv=yuv):
            stages.put(q_in, (i, img))
        stages.put(q_in, END)

    def encode() -> None:
        while True:
            item = stages.get(q_out)
            if item is END:
                return
            image = item.finish()  # the passthrough's write-back, off the render thread
            try:
                writer.write(image)
            except (StudioError, OSError) as e:
                raise ExportWriteError(_problem(e), out_path) from None

    done = 0
    fr.defer_splice = yuv
    try:
        stages.start(decode, "export-decode")
        enc = stages.start(encode, "export-encode")
        while True:
            item = stages.get(q_in, cancel)
            if item is END:
                break
            i, frame = item
            ok = i < len(tp.ok) and bool(tp.ok[i])
            out = fr.render(i, frame, tp.points[i] if ok else None)
            if not out.tracked:
                failed.append(i)
            if sink is not None:
                sink(out.row() if out.tracked else out.row() + [""] * n_values)
            stages.put(q_out, out, cancel)
            done += 1
            if progress is not None:
                progress(done, n)
        stages.put(q_out, END, cancel)
        stages.wait(enc, cancel)
        stages.check()
    except BaseException as e:
        stages.fail(e)
        stuck = stages.join(JOIN_TIMEOUT_S)
        if stuck:  # a stage blocked inside a C call: say so rather than wait forever
            names = ", ".join(t.name for t in stuck)
            first = stages.error if stages.error is not None else e
            why = "cancelled" if isinstance(first, Cancelled) else f"stopped ({first})"
            err = StuckStage(
                f"the export was {why} but its stage(s) {names} did not end within "
                f"{JOIN_TIMEOUT_S:g} s; its temporary file may remain beside the output",
                out_path,
            )
            err.stages = [t.name for t in stuck]
            raise err from first
        raise (stages.error if stages.error is not None else e) from None
    return done, failed
