"""The export's reading and hand-off to the encoder alone, as it was and as it is (issue 8,
point 6): no rendering, no x264, so the few ms per frame they differ by are not lost in the
noise of a whole export on a shared machine.

For each clip, in alternating rounds, CPU (every thread of the process) and wall time of

* **before**: ``VideoReader(video)`` (the opening check decodes 16 frames and closes its
  decoder), then ``frames(yuv=True)`` from a new decoder with FFmpeg's frame threads,
  each frame's planes copied into plain arrays and, at the writer, into a new VideoFrame
  (``VideoWriter._yuv_frame`` of a :meth:`~studio.io.video.Yuv420.copy`: what the writer
  did with every Yuv420 before);
* **now**: ``VideoReader(video, prime=True, threads=DECODE_THREADS)`` (the export's), its
  opening decoder going on into ``frames(yuv=True)``, the planes in a VideoFrame the
  writer encodes as it is (``_yuv_frame`` returns it).

The frames are the same bytes both ways (checked). Printed: ms per frame of the opening,
of the decoding with the hand-off, and of both over the clip, and the machine (with the
load average: the machine is shared).

Usage: ``.venv/bin/python bench/bench_export_decode.py [--clips speaker-e,speaker-f]
[--rounds 3]``.
"""

from __future__ import annotations

import argparse
import hashlib
import tempfile
import time
from pathlib import Path

import numpy as np
import realdata as R
from _machine import load_average, print_machine

from studio.io.video import VideoReader, VideoWriter
from studio.pipeline.export import video as EV


def _run(
    video: Path, now: bool, writer: VideoWriter, check: bool = False
) -> tuple[float, float, float, float, str]:
    """(open wall, open CPU, decode+hand-off wall, CPU) in s, and with ``check`` the hash
    of the frames handed to the encoder (a pass apart: hashing costs as much as decoding)."""
    h = hashlib.sha256()
    t, c = time.perf_counter(), time.process_time()
    if now:
        r = VideoReader(video, prime=True, threads=EV.DECODE_THREADS)
    else:
        r = VideoReader(video)
    t_open, c_open = time.perf_counter() - t, time.process_time() - c
    t, c = time.perf_counter(), time.process_time()
    with r:
        for _, _, yuv in r.frames(yuv=True):
            frame = writer._yuv_frame(yuv if now else yuv.copy())
            if check:  # the bytes x264 would be given
                for k in range(3):
                    h.update(memoryview(frame.planes[k]))
    t_dec, c_dec = time.perf_counter() - t, time.process_time() - c
    return t_open, c_open, t_dec, c_dec, h.hexdigest()


def bench_clip(clip: str, rounds: int) -> None:
    video = R.VIDEO_DIR / f"{clip}.mp4"
    with VideoReader(video) as r:
        n, size, colour = r.n_frames, (r.width, r.height), r.yuv_colour
    if colour is None:
        print(f"{clip}: not 8-bit 4:2:0 limited range (the export takes the RGB path); skipped")
        return
    print(f"{clip}: {size[0]}x{size[1]}, {n} frames; the export's decoder threads: ", end="")
    print(EV.DECODE_THREADS)
    with tempfile.TemporaryDirectory() as td:
        w = VideoWriter(Path(td) / "unused.mp4", 25, *size, colour=colour)
        try:
            res: dict[bool, list] = {False: [], True: []}
            for k in range(rounds):
                for now in (False, True):
                    res[now].append(_run(video, now, w))
                b, a = res[False][-1], res[True][-1]
                print(
                    f"  round {k + 1}: CPU ms/frame (opening + decoding with the hand-off, over "
                    f"the clip) before {1e3 * (b[1] + b[3]) / n:5.2f}, now "
                    f"{1e3 * (a[1] + a[3]) / n:5.2f}; load {load_average()}"
                )
            hashes = {_run(video, now, w, check=True)[4] for now in (False, True)}
        finally:
            w.abort()
    assert len(hashes) == 1, "the frames differ"
    for now, name in ((False, "before"), (True, "now")):
        v = np.median(np.asarray([r[:4] for r in res[now]]), axis=0) * 1e3
        print(
            f"  {name:6s} opening {v[0]:6.1f} ms wall, {v[1]:6.1f} ms CPU; decoding + hand-off "
            f"{v[2] / n:5.2f} ms wall, {v[3] / n:5.2f} ms CPU per frame; in all "
            f"{(v[1] + v[3]) / n:5.2f} ms CPU per frame (medians of {rounds})"
        )
    print("  the frames handed to the encoder are the same bytes both ways")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--clips", default="speaker-e,speaker-f")
    ap.add_argument("--rounds", type=int, default=3)
    args = ap.parse_args()
    if not R.VIDEO_DIR.exists():
        raise SystemExit(f"no shared videos at {R.VIDEO_DIR}")
    import av

    print_machine(("pyav", av.__version__))
    for clip in [c.strip() for c in args.clips.split(",") if c.strip()]:
        bench_clip(clip, args.rounds)
    print(f"load average at the end: {load_average()}")


if __name__ == "__main__":
    main()
