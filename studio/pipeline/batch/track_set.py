"""Track many videos: one ``OUT_DIR/<video stem>.csv`` per video, on the batch engine.

Each job is :func:`studio.pipeline.track.track_video_to_csv`, the call ``studio track`` makes,
so a video's CSV is byte for byte what ``studio track VIDEO -m MODEL -o OUT.csv`` writes.
Its sidecar ``<stem>.csv.json`` holds the track's metadata plus the batch stamp (the
SHA-256 of the video, model and starting landmarks, and of the CSV) that lets a second
run skip the video.

Inputs: videos and folders of videos with one model (``-m``), or a manifest CSV with
columns ``video,model[,init]`` (one row per video; paths relative to the CSV; ``init``
an optional landmark file of the face in the first frame), for many people at once.
"""

from __future__ import annotations

import csv
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

from .engine import BatchResult, EngineOptions, run_jobs
from .jobs import BatchError, Job, cached_model

__all__ = [
    "VIDEO_EXTENSIONS",
    "plan_track_jobs",
    "read_track_manifest",
    "run_track_job",
    "track_set",
]

#: Files a folder argument contributes (case-insensitive).
VIDEO_EXTENSIONS = (".mp4", ".mov", ".mkv", ".avi", ".m4v", ".webm", ".mpg", ".mpeg", ".wmv")


def _videos_of(paths: Sequence[str | Path]) -> list[Path]:
    out: list[Path] = []
    for p in map(Path, paths):
        if p.is_dir():
            found = sorted(
                q for q in p.iterdir() if q.is_file() and q.suffix.lower() in VIDEO_EXTENSIONS
            )
            if not found:
                raise BatchError("the folder holds no videos", p)
            out.extend(found)
        elif p.is_file():
            out.append(p)
        else:
            raise BatchError("no such video or folder", p)
    return out


def read_track_manifest(path: str | Path) -> list[tuple[Path, Path, Path | None]]:
    """Rows ``(video, model, init or None)`` of a track manifest CSV (header
    ``video,model[,init]``; relative paths are relative to the CSV's folder).

    Raises
    ------
    BatchError
        Missing file, a wrong header, an empty field or a row of the wrong length (naming
        the line).
    """
    p = Path(path)
    try:
        text = p.read_text(encoding="utf-8-sig")
    except FileNotFoundError:
        raise BatchError("no such manifest", p) from None
    except (OSError, UnicodeDecodeError) as e:
        raise BatchError(f"cannot read the manifest ({e})", p) from None
    rows = [(i + 1, r) for i, r in enumerate(csv.reader(text.splitlines())) if any(r)]
    if not rows:
        raise BatchError("the manifest is empty (its first line must be video,model[,init])", p)
    header = [c.strip().lower() for c in rows[0][1]]
    if header not in (["video", "model"], ["video", "model", "init"]):
        raise BatchError(
            f"the header must be video,model or video,model,init, not {','.join(header)}", p, 1
        )
    base = p.parent
    out = []
    for line, r in rows[1:]:
        if len(r) != len(header):
            raise BatchError(f"has {len(r)} fields, the header has {len(header)}", p, line)
        r = [c.strip() for c in r]
        if not r[0] or not r[1]:
            raise BatchError("the video and the model must be given", p, line)

        def res(s: str) -> Path:
            q = Path(s).expanduser()
            return q if q.is_absolute() else base / q

        init = res(r[2]) if len(r) > 2 and r[2] else None
        out.append((res(r[0]), res(r[1]), init))
    if not out:
        raise BatchError("the manifest lists no videos", p)
    return out


def plan_track_jobs(
    out_dir: str | Path,
    videos: Sequence[str | Path] = (),
    model: str | Path | None = None,
    *,
    manifest_csv: str | Path | None = None,
    detector: str = "auto",
) -> list[Job]:
    """The track jobs of a set: ``videos`` (files or folders of videos) with ``model``, or
    the rows of ``manifest_csv``; each writes ``out_dir/<video stem>.csv``.

    Raises
    ------
    BatchError
        Nothing to track, both or neither of ``model`` and ``manifest_csv``, a missing
        video or model, two videos with the same stem.
    """
    if (model is None) == (manifest_csv is None):
        raise BatchError("give either a model (-m) or a manifest CSV (--manifest), not both")
    if manifest_csv is not None:
        if videos:
            raise BatchError("with --manifest the videos come from the manifest; give none")
        rows = read_track_manifest(manifest_csv)
    else:
        if not videos:
            raise BatchError("no videos to track")
        rows = [(v, Path(model), None) for v in _videos_of(videos)]
    out = Path(out_dir)
    jobs: list[Job] = []
    seen: dict[str, Path] = {}
    for video, mdl, ini in rows:
        for what, f in (("video", video), ("model", mdl), ("starting landmarks", ini)):
            if f is not None and not f.is_file():
                raise BatchError(f"no such {what} file", f)
        stem = video.stem
        if stem in seen:
            raise BatchError(
                f"{seen[stem]} and {video} would both be tracked into {stem}.csv; rename one",
                video,
            )
        seen[stem] = video
        csv_path = out / f"{stem}.csv"
        jobs.append(
            Job(
                key=stem,
                kind="track",
                runner="studio.pipeline.batch.track_set:run_track_job",
                output=str(csv_path),
                record=str(csv_path.with_name(csv_path.name + ".json")),
                inputs={
                    "video": str(video.resolve()),
                    "model": str(mdl.resolve()),
                    "init": None if ini is None else str(ini.resolve()),
                },
                params={"detector": detector},
            )
        )
    return jobs


def run_track_job(job: Job, hashes: dict[str, str | None], cancel=None) -> dict[str, Any]:
    """One video (in a worker): track it and write its CSV and sidecar (atomically)."""
    from studio.core.threads import limit_blas_threads
    from studio.io.landmarks import read_landmarks
    from studio.pipeline.track import track_video_to_csv

    model = cached_model(job.inputs["model"], hashes.get("model"))
    ini = job.inputs.get("init")
    init = None if ini is None else read_landmarks(ini, model.template)
    # one BLAS thread: the products are small, the worker processes use the cores, and a
    # serial and a parallel run then compute exactly the same numbers. The rows stream to a
    # temporary file (constant memory, however long the video), as `studio track` writes
    # them; a cancelled run raises Cancelled and leaves the previous CSV as it was.
    with limit_blas_threads(1):
        track = track_video_to_csv(
            job.inputs["video"],
            model,
            job.output,
            init_points=init,
            cancel=cancel,
            detector=job.params.get("detector", "auto"),
        )
    extra: dict[str, Any] = {
        "n_frames": track.n_frames,
        "n_found": int(track.n_success),
        "fps_end_to_end": track.meta.get("fps_end_to_end"),
    }
    if track.truncated:
        extra.update(
            status="failed",
            error=f"{job.inputs['video']}: {track.meta.get('problem')}; the track is partial",
        )
    return extra


def track_set(
    out_dir: str | Path,
    videos: Sequence[str | Path] = (),
    model: str | Path | None = None,
    *,
    manifest_csv: str | Path | None = None,
    detector: str = "auto",
    engine: EngineOptions | None = None,
    progress: Callable[[int, int], None] | None = None,
    cancel: Callable[[], bool] | None = None,
    force: bool = False,
    quick: bool = False,
    client: Any = None,
) -> BatchResult:
    """Track every video of a set (see :func:`plan_track_jobs`) on ``engine`` and write
    ``out_dir/track-set.manifest.json``. See :func:`studio.pipeline.batch.run_jobs` for
    ``progress``, ``cancel``, ``force``, ``quick`` and ``client``."""
    jobs = plan_track_jobs(out_dir, videos, model, manifest_csv=manifest_csv, detector=detector)
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    return run_jobs(
        jobs,
        engine,
        out / "track-set.manifest.json",
        progress,
        cancel,
        force=force,
        quick=quick,
        header={"kind": "track-set"},
        client=client,
    )
