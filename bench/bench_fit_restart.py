"""Benchmark: the tracker's per-frame cost with the fitter's linearisation and second start.

Tracks the same decoded frames (grey, in memory, so decoding is not timed) with
:class:`studio.pipeline.track.Tracker` three ways, each the best of ``--repeat`` runs:

* ``before``: ``linearise="mean"``, no second start (the textbook project-out algorithm,
  the fitter before issue 8 point 7),
* ``appearance``: each level linearised about its start's appearance, no second start,
* ``now``: that and the second start from the training frame nearest in appearance (the
  defaults).

Also the fitter's construction time (precomputation) for the first and the last.

Run:  .venv/bin/python bench/bench_fit_restart.py [--video V --model M] [--frames 200]
Default: speaker-a.mp4 and its model in /tmp/realism-cache-B (bench/gain_diagnosis.py
--workdir /tmp/realism-cache-B builds it). The machine is shared: the load average is
printed with the figures.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import cv2
from _machine import print_machine

sys.path.insert(0, str(Path(__file__).resolve().parent))

from studio.core.fitter import ProjectOutFitter  # noqa: E402
from studio.io.model_file import load_model  # noqa: E402
from studio.io.video import VideoReader  # noqa: E402
from studio.pipeline.track import Tracker  # noqa: E402

VIDEO = Path(__file__).resolve().parents[2] / "shared" / "data" / "video" / "speaker-a.mp4"
MODEL = Path("/tmp/realism-cache-B/speaker-a/speaker-a.default.model.npz")
CONFIGS = {
    "before": dict(linearise="mean", restart=False),
    "appearance": dict(linearise="appearance", restart=False),
    "now": dict(linearise="appearance", restart=True),
}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--video", type=Path, default=VIDEO)
    ap.add_argument("--model", type=Path, default=MODEL)
    ap.add_argument("--frames", type=int, default=200)
    ap.add_argument("--repeat", type=int, default=3)
    args = ap.parse_args()
    print_machine()
    model = load_model(args.model)
    frames = []
    with VideoReader(args.video) as rd:
        for _, _, img in rd.frames():
            frames.append(cv2.cvtColor(img, cv2.COLOR_RGB2GRAY))
            if len(frames) >= args.frames:
                break
    print(f"{args.video.name}: {len(frames)} frames {frames[0].shape[1]}x{frames[0].shape[0]}")
    print(f"model: {model.summary()}")
    for name, opts in CONFIGS.items():
        t0 = time.perf_counter()
        ProjectOutFitter(model, n_iterations=(3, 5), pose_iterations=0, tol=0.05, **opts)
        init = time.perf_counter() - t0
        best = float("inf")
        restarted = (0, 0)
        for _ in range(args.repeat):
            tr = Tracker(model)
            tr.fitter = ProjectOutFitter(
                model, n_iterations=(3, 5), pose_iterations=0, tol=0.05, **opts
            )
            tr.step(frames[0])  # the detection, not timed
            fits, starts = [], []
            fit, rs = tr.fitter.fit, tr.fitter.restart_shape
            tr.fitter.fit = lambda *a, _f=fit, _out=fits, **k: _out.append(_f(*a, **k)) or _out[-1]
            tr.fitter.restart_shape = lambda r, _f=rs, _out=starts: _out.append(_f(r)) or _out[-1]
            t0 = time.perf_counter()
            for g in frames[1:]:
                tr.step(g)
            best = min(best, time.perf_counter() - t0)
            restarted = (sum(s is not None for s in starts), sum(r.restarted for r in fits))
        ms = 1000 * best / (len(frames) - 1)
        print(
            f"  {name:11s} {ms:6.2f} ms/frame ({1000 / ms:6.1f} frames/s), fitter made in"
            f" {1000 * init:6.1f} ms"
            + (
                f"; of {len(fits)} fits {restarted[0]} had a second start, {restarted[1]} kept it"
                if opts["restart"]
                else ""
            )
        )


if __name__ == "__main__":
    main()
