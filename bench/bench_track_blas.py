"""Benchmark: does capping BLAS threads speed up the tracker (studio track, live)?

The tracker's per-frame products are small (the project-out step: a few hundred pixels by
the modes); OpenBLAS may still start its worker threads on them, which busy-wait after each
call, and on a loaded machine they compete with the decoder thread and with everything else.
The export and the batch engine run with one BLAS thread (:mod:`studio.core.threads`); this
measures :func:`studio.pipeline.track.track_video` (what ``studio track`` runs, the
decode-ahead thread included) with OpenBLAS as it starts and capped at one thread, the runs
interleaved, reporting wall time, process CPU time (all threads: a spinning BLAS worker
shows here) and frames per second.

Inputs: the synthetic talking face of bench/bench_track.py (360 x 288) and, when the
realism caches exist (/tmp/realism-cache-B/<clip>/, bench/realism_data.py), the first
frames of a shared clip with its cached model, started from its cached track.

Run:  .venv/bin/python bench/bench_track_blas.py [--frames 150] [--repeats 3]
      [--clips speaker-f,speaker-e] [--live] [--no-synthetic]

``--live`` also runs a live session over each clip's first frames (the real tracker, every
frame handed over) with the session's default cap of one BLAS thread and without it.
The machine is shared: the load average is printed with the figures (before and after).
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

import numpy as np
from _machine import load_average, print_machine

from studio.core.threads import blas_threads
from studio.pipeline.track import track_video

ROOT = Path(__file__).resolve().parents[1]
VIDEO_DIR = ROOT.parent / "shared" / "data" / "video"
CACHE = Path("/tmp/realism-cache-B")


def _run(video: Path, model, init: np.ndarray, n: int, cap: bool) -> tuple[float, float, int]:
    """(wall s, CPU s, frames tracked) of one track_video run over ``n`` frames."""
    import studio.pipeline.track as T

    kept = T.TRACK_BLAS_THREADS
    T.TRACK_BLAS_THREADS = 1 if cap else None  # None: track_video leaves BLAS as it is
    try:
        w0, c0 = time.perf_counter(), time.process_time()
        tr = track_video(video, model, init_points=init, stop=n)
        return time.perf_counter() - w0, time.process_time() - c0, int(np.sum(tr.success))
    finally:
        T.TRACK_BLAS_THREADS = kept


def compare(name: str, video: Path, model, init: np.ndarray, n: int, repeats: int) -> None:
    _run(video, model, init, min(n, 10), False)  # first-use costs out of the figures
    res: dict[bool, list[tuple[float, float, int]]] = {False: [], True: []}
    for r in range(repeats):
        for cap in (False, True) if r % 2 == 0 else (True, False):
            res[cap].append(_run(video, model, init, n, cap))
    print(f"\n{name}: {n} frames, {repeats} interleaved runs each")
    print(f"  {'BLAS threads':<22}{'fps (median)':>14}{'wall s':>9}{'CPU s':>9}{'CPU/wall':>10}")
    med = {}
    for cap in (False, True):
        wall = np.median([x[0] for x in res[cap]])
        cpu = np.median([x[1] for x in res[cap]])
        label = "capped at 1" if cap else f"as started ({blas_threads() or '?'})"
        med[cap] = wall
        tracked = sorted({x[2] for x in res[cap]})
        print(
            f"  {label:<22}{n / wall:>14.1f}{wall:>9.2f}{cpu:>9.2f}{cpu / wall:>10.2f}"
            f"   tracked {tracked}"
        )
    cpu = {c: np.median([x[1] for x in res[c]]) for c in res}
    print(
        f"  capped / as started: wall {med[True] / med[False]:.3f}, "
        f"CPU {cpu[True] / cpu[False]:.3f}"
    )
    for cap in (False, True):
        runs = ", ".join(f"{n / x[0]:.1f}" for x in res[cap])
        print(f"  {'capped' if cap else 'as started'} runs (frames/s): {runs}")


class _Frames:
    """Decoded frames handed to a live session in order, none dropped (a file source
    drops the frames a slow consumer misses)."""

    is_file = True

    def __init__(self, frames, fps):
        self.frames, self.fps = frames, fps
        self.height, self.width = frames[0].shape[:2]
        self.i = self.captured = self.dropped = 0
        self.ended = False

    def latest(self, timeout=None):
        from studio.io.camera import CapturedFrame

        if self.i >= len(self.frames):
            self.ended = True
            return None
        f = CapturedFrame(self.i, time.perf_counter(), self.frames[self.i])
        self.i += 1
        self.captured += 1
        return f

    def stop(self, timeout=5.0):
        return True


def compare_live(name: str, video: Path, model, init: np.ndarray, n: int, repeats: int) -> None:
    """The live session's fit time per frame (model-only render, GL or its CPU fallback)
    with its default cap of one BLAS thread and with none (``blas_threads=None``)."""
    from studio.io.video import VideoReader
    from studio.pipeline.live import LiveSession

    with VideoReader(video) as r:
        frames = [img for _, _, img in r.frames(0, n)]
        fps = float(r.rate)

    def run(cap: bool):
        s = LiveSession(_Frames(frames, fps), model, init_points=init,
                        blas_threads=1 if cap else None)  # fmt: skip
        try:
            summ = s.run()
        finally:
            s.close()
        return summ

    run(True)  # first-use costs (GL, shaders) out of the figures
    res: dict[bool, list] = {False: [], True: []}
    for r in range(repeats):
        for cap in (False, True) if r % 2 == 0 else (True, False):
            res[cap].append(run(cap))
    print(f"\nlive, {name}: {len(frames)} frames, {repeats} interleaved sessions each")
    print(f"  {'BLAS threads':<22}{'fit p50 ms':>12}{'fit p95 ms':>12}{'latency p95':>13}")
    for cap in (False, True):
        label = "capped at 1 (default)" if cap else "as started"
        f50 = np.median([x.fit_ms["p50"] for x in res[cap]])
        f95 = np.median([x.fit_ms["p95"] for x in res[cap]])
        l95 = np.median([x.latency_ms["p95"] for x in res[cap]])
        print(f"  {label:<22}{f50:>12.1f}{f95:>12.1f}{l95:>13.1f}")


def synthetic(workdir: Path, n: int):
    import bench_track

    from studio.core.builder import build_aam
    from studio.io.video import VideoReader

    video, truth, face = bench_track.synthetic_video(workdir, n)
    idx = np.linspace(0, n - 1, 20).astype(int)
    with VideoReader(video) as r:
        images = [r.read(int(i)) for i in idx]
    model = build_aam(images, truth[idx], face.template)
    return video, model, truth[0]


def cached_clip(clip: str):
    from studio.io.model_file import load_model
    from studio.pipeline.track_csv import read_track_csv

    d = CACHE / clip
    video = VIDEO_DIR / f"{clip}.mp4"
    model_file = d / f"{clip}.default.model.npz"
    track_file = d / f"{clip}.default.track.csv"
    if not (video.exists() and model_file.exists() and track_file.exists()):
        return None
    model = load_model(model_file)
    track = read_track_csv(track_file)
    return video, model, np.asarray(track.points[0], np.float64)


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--frames", type=int, default=150)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--clips", default="speaker-f", help="comma-separated cached clips")
    ap.add_argument("--live", action="store_true", help="also a live session per clip")
    ap.add_argument("--no-synthetic", action="store_true", help="only the cached clips")
    args = ap.parse_args()
    print_machine(("OpenBLAS threads at start", str(blas_threads())))
    if not args.no_synthetic:
        with tempfile.TemporaryDirectory() as tmp:
            video, model, init = synthetic(Path(tmp), max(args.frames, 20))
            compare("synthetic 360x288", video, model, init, args.frames, args.repeats)
    for clip in filter(None, args.clips.split(",")):
        got = cached_clip(clip)
        if got is None:
            print(f"\n{clip}: no cached model/track in {CACHE / clip} (bench/realism_data.py)")
            continue
        compare(clip, *got, args.frames, args.repeats)
        if args.live:
            compare_live(clip, *got, min(args.frames, 90), args.repeats)
    print(f"\nload average at the end: {load_average()}")


if __name__ == "__main__":
    main()
