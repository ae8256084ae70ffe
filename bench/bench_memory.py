"""Benchmark: memory while tracking a long video (issue 9: streams, not lists).

Tracks a one-hour synthetic face video (90,000 frames at 25 fps) with
:func:`studio.pipeline.track.track_video_to_csv`, what ``studio track`` runs, and prints
the process's peak resident memory (``ru_maxrss``) and its current resident memory when
10%, 50% and 100% of the frames are tracked. Acceptance: the peak at 100% is at most 1.1
times the peak at 10% (before this change the CSV was built in memory: about 11 KB a frame,
1 GB for the hour).

The video and the model are made in a child process (so their memory is not counted):
a synthetic talking face (:class:`studio.core.synthetic.SyntheticFace`) rendered for one
cycle of ``--cycle`` frames (rendering costs ~90 ms a frame), then written frame by frame,
cycle after cycle, through :class:`studio.io.video.VideoWriter` (streaming: one cycle in
memory, never the video). The model is built from 20 frames of the same face.

Run:  nice -n 10 .venv/bin/python bench/bench_memory.py [--frames 90000] [--workdir DIR]
It takes a while (about 6 ms a frame to track, plus making the video); the machine is
shared, so its load average is printed with the figures.
"""

from __future__ import annotations

import argparse
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
from _machine import print_machine

H, W, FPS = 192, 240, 25


def talking(face, i: int) -> np.ndarray:
    """Frame i of a talking, nodding, drifting face: (68, 2) landmarks."""
    t = i / FPS
    p = np.array(
        [
            0.5 * max(0.0, np.sin(2 * np.pi * 1.2 * t)),
            0.4 * np.sin(2 * np.pi * 0.4 * t),
            0.4 * np.sin(2 * np.pi * 0.2 * t),
            0.0,
            0.0,
        ]
    )
    scale = 96 * (1 + 0.04 * np.sin(2 * np.pi * 0.2 * t))
    centre = (W / 2 + 10 * np.sin(2 * np.pi * 0.2 * t), H / 2 + 5 * np.cos(2 * np.pi * 0.4 * t))
    return face.shape(p, scale, 4 * np.sin(2 * np.pi * 0.2 * t), centre)


def make_inputs(workdir: Path, n_frames: int, cycle: int) -> None:
    """Child process: the model and the video (frames of one cycle, repeated)."""
    from studio.core.builder import build_aam
    from studio.core.synthetic import make_training_set
    from studio.io.model_file import save_model
    from studio.io.video import VideoWriter

    t0 = time.perf_counter()
    images, shapes, _, face = make_training_set(20, seed=0, image_shape=(H, W))
    save_model(workdir / "model.npz", build_aam(images, shapes, face.template))
    del images
    rng = np.random.default_rng(0)
    bg = np.clip(rng.normal(60, 12, (H, W, 3)), 0, 255).astype(np.uint8)
    frames = [face.render(talking(face, i), (H, W), bg) for i in range(cycle)]
    np.save(workdir / "init.npy", talking(face, 0))
    with VideoWriter(workdir / "long.mp4", FPS, W, H, crf=23, preset="ultrafast") as out:
        for i in range(n_frames):
            out.write(frames[i % cycle])
    print(f"made the model and a {n_frames}-frame video in {time.perf_counter() - t0:.0f} s")


def rss_now_kb() -> int:
    """Current resident set size (kB), from /proc/self/statm."""
    try:
        pages = int(Path("/proc/self/statm").read_text().split()[1])
    except (OSError, ValueError, IndexError):
        return -1
    return pages * resource.getpagesize() // 1024


def peak_kb() -> int:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss  # kB on Linux


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n", 1)[0])
    ap.add_argument("--frames", type=int, default=90_000, help="video length (90000: 1 h)")
    ap.add_argument("--cycle", type=int, default=250, help="distinct frames, repeated")
    ap.add_argument("--workdir", type=Path, help="keep the video and the CSV here")
    ap.add_argument("--make", type=Path, help=argparse.SUPPRESS)  # the child process
    args = ap.parse_args()
    if args.make is not None:
        make_inputs(args.make, args.frames, args.cycle)
        return 0

    print_machine(title="bench_memory: tracking a long video, peak memory")
    tmp = None
    if args.workdir is None:
        tmp = tempfile.TemporaryDirectory(prefix="bench-memory-")
        workdir = Path(tmp.name)
    else:
        workdir = args.workdir
        workdir.mkdir(parents=True, exist_ok=True)
    video = workdir / "long.mp4"
    if not (video.exists() and (workdir / "model.npz").exists()):
        cmd = [sys.executable, __file__, "--make", str(workdir), "--frames", str(args.frames),
               "--cycle", str(args.cycle)]  # fmt: skip
        subprocess.run(cmd, check=True)

    from studio.io.model_file import load_model
    from studio.pipeline.track import track_video_to_csv

    model = load_model(workdir / "model.npz")
    init = np.load(workdir / "init.npy")
    marks = {10: None, 50: None, 100: None}
    samples: list[tuple[int, int, int]] = []  # (frames done, peak kB, current kB)
    t0 = time.perf_counter()

    def progress(done: int, total: int) -> None:
        pct = 100 * done / max(total, 1)
        if not samples or done - samples[-1][0] >= total // 100 or done == total:
            samples.append((done, peak_kb(), rss_now_kb()))
        for m in marks:
            if marks[m] is None and pct >= m:
                marks[m] = (done, peak_kb(), rss_now_kb(), time.perf_counter() - t0)

    start_peak, start_rss = peak_kb(), rss_now_kb()
    run = track_video_to_csv(video, model, workdir / "long.csv", init_points=init,
                             progress=progress)  # fmt: skip
    elapsed = time.perf_counter() - t0
    print(f"video      {video.name}: {run.meta['video_frames']} frames, {W}x{H}, {FPS} fps")
    print(f"tracked    {run.n_frames} frames ({run.n_success} found) in {elapsed:.0f} s, "
          f"{run.n_frames / elapsed:.0f} frames/s")  # fmt: skip
    size = (workdir / "long.csv").stat().st_size
    print(f"track CSV  {size / 1e6:.1f} MB on disk ({size / max(run.n_frames, 1):.0f} B a frame)")
    print(f"before     peak {start_peak / 1024:.1f} MB, resident {start_rss / 1024:.1f} MB "
          "(model loaded)")  # fmt: skip
    print()
    print(f"  {'tracked':>8s}  {'frames':>7s}  {'peak RSS':>10s}  {'RSS now':>10s}  {'time':>7s}")
    for m, v in marks.items():
        if v is None:
            print(f"  {m:7d}%  (not reached)")
            continue
        done, pk, now, t = v
        print(f"  {m:7d}%  {done:7d}  {pk / 1024:7.1f} MB  {now / 1024:7.1f} MB  {t:6.0f}s")
    print()
    ok = all(v is not None for v in marks.values())
    if ok:
        p10, p100 = marks[10][1], marks[100][1]
        ratio = p100 / p10
        grow = (marks[100][2] - marks[10][2]) * 1024 / max(marks[100][0] - marks[10][0], 1)
        print(f"peak at 100% / peak at 10% = {ratio:.3f} (target <= 1.1); resident memory "
              f"changed by {grow:+.0f} B a frame between 10% and 100%")  # fmt: skip
        print("PASS" if ratio <= 1.1 else "FAIL")
    if tmp is not None:
        tmp.cleanup()
    return 0 if ok and ratio <= 1.1 else 1


if __name__ == "__main__":
    sys.exit(main())
