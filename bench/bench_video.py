"""Decode speed of studio.io.video.VideoReader next to cv2.VideoCapture, on one generated clip.

Usage: .venv/bin/python bench/bench_video.py [--frames 500] [--repeats 3]

Writes a 360x288, 25 fps H.264 clip (libx264 crf 18, preset veryfast, B-frames, keyframe
every 250 frames) with studio.io.synthvideo into a temporary folder, then prints frames per
second (best of --repeats runs) for sequential RGB and grey decoding, random access and
thumbnails, and OpenCV's decoding of the same file, with the machine it ran on.
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

import av
import cv2
import numpy as np
from _machine import print_machine

from studio.io.synthvideo import write_test_video
from studio.io.video import VideoReader


def best_fps(fn, n_expected: int, repeats: int) -> float:
    best = 0.0
    for _ in range(repeats):
        t = time.perf_counter()
        n = fn()
        dt = time.perf_counter() - t
        assert n == n_expected, (n, n_expected)
        best = max(best, n / dt)
    return best


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=500)
    ap.add_argument("--repeats", type=int, default=3)
    args = ap.parse_args()
    n = args.frames

    with tempfile.TemporaryDirectory() as tmp:
        path = write_test_video(Path(tmp) / "bench.mp4", n, 25, (360, 288))

        t = time.perf_counter()
        reader = VideoReader(path)
        open_ms = (time.perf_counter() - t) * 1000
        assert reader.n_frames == n

        def studio_rgb():
            return sum(1 for _ in reader.frames())

        def studio_grey():
            return sum(1 for _ in reader.frames(grey=True))

        def pyav_decode_only():
            with av.open(str(path)) as c:
                s = c.streams.video[0]
                s.thread_type = "AUTO"
                return sum(1 for _ in c.decode(s))

        def cv2_read(code=None):
            """Frames OpenCV decodes, each converted with ``cv2.cvtColor(code)`` if given."""

            def run():
                cap = cv2.VideoCapture(str(path))
                k = 0
                while True:
                    ok, bgr = cap.read()
                    if not ok:
                        break
                    if code is not None:
                        cv2.cvtColor(bgr, code)
                    k += 1
                cap.release()
                return k

            return run

        rng = np.random.default_rng(0)
        targets = rng.integers(0, n, 20)

        def random_reads():
            r = VideoReader(path, cache_size=4)
            for i in targets:
                r.read(int(i))
            r.close()
            return len(targets)

        def strip_steps():  # a frame strip stepping forward one frame at a time
            r = VideoReader(path)
            for i in range(200, 300):
                r.read(i)
            r.close()
            return 100

        rows = [
            ("studio VideoReader.frames()  RGB", best_fps(studio_rgb, n, args.repeats)),
            ("studio VideoReader.frames()  grey", best_fps(studio_grey, n, args.repeats)),
            ("PyAV decode only (no conversion)", best_fps(pyav_decode_only, n, args.repeats)),
            ("cv2.VideoCapture.read()      BGR", best_fps(cv2_read(), n, args.repeats)),
            (
                "cv2.VideoCapture + cvtColor  RGB",
                best_fps(cv2_read(cv2.COLOR_BGR2RGB), n, args.repeats),
            ),
            (
                "cv2.VideoCapture + cvtColor  grey",
                best_fps(cv2_read(cv2.COLOR_BGR2GRAY), n, args.repeats),
            ),
            ("studio read() random index", best_fps(random_reads, 20, args.repeats)),
            ("studio read() stepping forward", best_fps(strip_steps, 100, args.repeats)),
        ]
        t = time.perf_counter()
        reader.thumbnails(12, 96)
        thumbs_ms = (time.perf_counter() - t) * 1000
        t = time.perf_counter()
        reader.thumbnails(12, 96, exact=False)
        thumbs_key_ms = (time.perf_counter() - t) * 1000
        reader.close()

    print(f"Video decoding: {n} frames, 360x288, 25 fps H.264 (crf 18, veryfast, gop 250)")
    print_machine(
        ("PyAV / FFmpeg libavcodec", f"{av.__version__} / {av.library_versions['libavcodec']}"),
        ("OpenCV threads", str(cv2.getNumThreads())),
    )
    print(f"  {'decoder':<36} {'frames/s':>9}")
    for name, fps in rows:
        print(f"  {name:<36} {fps:9.0f}")
    print()
    print(f"  open (index pass + first 16 frames)  {open_ms:7.1f} ms")
    print(f"  thumbnails(12), exact positions      {thumbs_ms:7.1f} ms")
    print(f"  thumbnails(12, exact=False)          {thumbs_key_ms:7.1f} ms")


if __name__ == "__main__":
    main()
