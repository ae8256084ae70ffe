"""Benchmark the stimulus export on HD video against libx264 alone (issue 8, point 6).

For each shared clip (default ``speaker-e.mp4``, 1080p, and ``speaker-f.mp4``, 720p):

1. a model from 20 auto-labelled frames and the clip's track, made by ``studio build`` and
   ``studio track`` with every option at its default (dlib's 68 landmarks through
   :mod:`studio.pipeline.autolandmark`, as bench/realdata.py does), cached in
   ``--cache`` (``/tmp/realism-cache/<clip>/``, shared with the realism benchmark);
2. **decode alone**: every frame decoded to RGB, and again to yuv420p planes (the
   decoder's own, no colour conversion; kept in memory for the next steps), with FFmpeg's
   frame threads; and to yuv420p with the export's decoder threads
   (``studio.pipeline.export.video.DECODE_THREADS``: one, in the decode stage's thread);
3. **libx264 alone**, two baselines, both through :class:`studio.io.video.VideoWriter`
   with the export's settings (crf, preset, pinned CPU flags):

   (a) fed the decoded RGB frames, its RGB -> yuv420p conversion included (the baseline
       of the RGB export, which had to convert every frame);
   (b) fed the decoded yuv420p planes: the encoder alone, the strict baseline now that the
       export feeds yuv (the yuv passthrough);
4. **the export**: :func:`studio.pipeline.export.export_video` at shape gain 1.5 with every
   other setting at its default (``render="video"``), from the file;
5. **the stages alone**, one after the other in one thread, ms per frame: projection of the
   frame onto the appearance model, the manipulation, the compositor, and the whole
   per-frame renderer on RGB frames and on yuv planes (the passthrough: the box
   conversions and the splice included), each renderer warmed up on two frames first
   (llvmpipe compiles a program at its first draw, which an export pays once).

Steps 3 and 4 alternate ``--rounds`` times ((a), (b), the export; each triple close in
time, so the shared machine's changing load slows them alike). Printed: fps of each (wall
time, and CPU time of all the process's threads per frame), the export's real-time factor
and its speed over each baseline (the median of the rounds' ratios; targets: >= 0.8 at
1080p, >= 1.5x real time at 720p), the CPU-time bound on the ratio to (b) (the export's CPU
per frame spread over the cores it may use, against (b)'s speed), and the machine (the
load average matters: the machine is shared).

Usage: ``.venv/bin/python bench/bench_export.py [--clips speaker-e,speaker-f]
[--renderer gl] [--cache DIR]``.
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import cv2
import numpy as np
import realdata as R
from _machine import gl_renderer, load_average, print_machine

from studio.core.threads import limit_blas_threads
from studio.io.video import VideoReader, VideoWriter
from studio.pipeline import export as E
from studio.pipeline.export import video as EV

STUDIO = [sys.executable, "-m", "studio.cli.main"]


def model_and_track(clip: str, cache: Path) -> tuple[Path, Path]:
    """The clip's default model and track, made once (as bench_realism does)."""
    d = cache / clip
    model = d / f"{clip}.default.model.npz"
    track = d / f"{clip}.default.track.csv"
    video = R.VIDEO_DIR / f"{clip}.mp4"
    if model.exists() and track.exists():
        return model, track
    d.mkdir(parents=True, exist_ok=True)
    frames, _ = R.read_frames(video)
    landmarks = R.dlib_landmarks(frames, d / "dlib.npy")
    train = d / "train"
    train.mkdir(exist_ok=True)
    from studio.io.landmarks import write_landmarks

    for i in R.training_frames(landmarks):
        name = f"{clip}_{i:04d}"
        cv2.imwrite(str(train / f"{name}.png"), cv2.cvtColor(frames[i], cv2.COLOR_RGB2BGR))
        write_landmarks(train / f"{name}.pts", landmarks[i])
    del frames
    for cmd in (
        [*STUDIO, "build", str(train), "-o", str(model), "--person", clip],
        [*STUDIO, "track", str(video), "-m", str(model), "-o", str(track)],
    ):
        subprocess.run(cmd, check=True, stdout=subprocess.DEVNULL)
    return model, track


def stage_times(
    frames, yuv_frames, model_path: Path, track_path: Path, renderer: str, k: int
) -> dict:
    """ms per frame of projection, manipulation and compositing, each alone: wall and CPU
    time (of every thread of the process: the GL driver's included)."""
    from studio.core.texture import Projector
    from studio.io.model_file import load_model
    from studio.pipeline.track import read_track_csv

    model = load_model(model_path)
    pts = np.asarray(read_track_csv(track_path).points, dtype=np.float64)
    ok = np.flatnonzero(np.all(np.isfinite(pts.reshape(len(pts), -1)), axis=1))
    ok = ok[ok < len(frames)][:k]
    h, w = frames[0].shape[:2]
    s = E.ExportSettings(manipulation={"shape_gain": 1.5})
    renderer_name = renderer
    fr = E.FrameRenderer(model, s, size=(w, h), renderer=renderer, fps=25.0, reference=None)
    proj = fr.project
    out: dict = {}

    def timed(name, fn):
        t, c = time.perf_counter(), time.process_time()
        r = fn()
        out[name] = ((time.perf_counter() - t) / len(ok), (time.process_time() - c) / len(ok))
        return r

    def manipulate():
        outs = []
        for i, lam in zip(ok, lams):
            p, q = model.shape.project(pts[i])
            outs.append(fr.pipe.step(int(i), p, lam, q))
        return outs

    def compose():
        for i, lam, o in zip(ok, lams, outs):
            dst = model.shape_instance(o.shape_params, o.pose)
            fr.compositor.compose(frames[i], pts[i], dst, o.appearance_params, lam)

    def to_yuv():  # what VideoWriter.write does before x264 (its reused input frame)
        h, w = frames[ok[0]].shape[:2]
        with tempfile.TemporaryDirectory() as td:
            wr = VideoWriter(Path(td) / "c.mp4", 25, w, h)
            try:
                for i in ok:
                    wr._rgb_frame(frames[i])
            finally:
                wr.abort()

    def render_all(yuv: bool):
        """The export's whole per-frame work (FrameRenderer.render) on RGB frames or on
        yuv planes (the passthrough; copies made beforehand, as render fills them in)."""
        f = E.FrameRenderer(model, s, size=(w, h), renderer=renderer_name, fps=25.0)
        for i in ok[:2]:  # warmed up, as an export's first frames: llvmpipe compiles
            f.render(int(i), yuv_frames[i].copy() if yuv else frames[i], pts[i])  # at draws
        f.reset()
        src = [yuv_frames[i].copy() for i in ok] if yuv else [frames[i] for i in ok]
        name = "frame renderer, " + ("yuv planes" if yuv else "RGB frames")
        timed(name, lambda: [f.render(int(i), img, pts[i]) for i, img in zip(ok, src)])
        f.close()

    def to_rgb():  # what VideoReader does after the decoder
        import av

        first = frames[ok[0]]
        yuv = [av.VideoFrame.from_ndarray(first, format="rgb24").reformat(format="yuv420p")]
        t, c = time.perf_counter(), time.process_time()
        for _ in ok:
            yuv[0].to_ndarray(format="rgb24")
        out["colour yuv420p -> RGB"] = (
            (time.perf_counter() - t) / len(ok),
            (time.process_time() - c) / len(ok),
        )

    with limit_blas_threads(1):
        for i in ok[:2]:  # warmed up, as an export's first frames (llvmpipe compiles at
            fr.render(int(i), frames[i], pts[i])  # the first draws)
        fr.reset()
        timed("colour RGB -> yuv420p", to_yuv)
        to_rgb()
        lams = timed("projection", lambda: [proj(frames[i], pts[i]) for i in ok])
        outs = timed("manipulation", manipulate)
        timed("compositor", compose)
        old = Projector(model)  # the whole frame shrunk, for comparison
        timed("projection (whole frame)", lambda: [old(frames[i], pts[i]) for i in ok])
        render_all(False)
        if yuv_frames is not None:
            render_all(True)
    out["compositor_name"] = fr.info()
    fr.close()
    return out


class ThreadCPU:
    """CPU time of each of this process's threads over a span (Linux: sampled from
    ``/proc/self/task`` every ``interval`` s, so a thread that ends between two samples
    loses at most that much), grouped by name: the export's stages by their Python
    names, FFmpeg's and llvmpipe's threads by theirs (``av:h264:df0``, ``llvmpipe-0``),
    and the unnamed native ones (x264's frame and lookahead threads) as ``unnamed``."""

    def __init__(self, interval: float = 0.2) -> None:
        import threading

        self._ticks: dict[int, tuple[str, int]] = {}
        self._first: dict[int, int] = {}
        self._stop = threading.Event()
        self._names: dict[int, str] = {}
        self._interval = interval
        self._hz = os.sysconf("SC_CLK_TCK")
        self._sample()
        self._first = {tid: t for tid, (_, t) in self._ticks.items()}
        self._thread = threading.Thread(target=self._run, name="bench-sampler", daemon=True)

    def _sample(self) -> None:
        import threading

        for t in threading.enumerate():
            if t.native_id is not None:
                self._names[t.native_id] = t.name
        for tid in os.listdir("/proc/self/task"):
            try:
                with open(f"/proc/self/task/{tid}/stat") as f:
                    stat = f.read()
                with open(f"/proc/self/task/{tid}/comm") as f:
                    comm = f.read().strip()
            except OSError:
                continue
            rest = stat[stat.rindex(")") + 2 :].split()
            self._ticks[int(tid)] = (comm, int(rest[11]) + int(rest[12]))

    def _run(self) -> None:
        while not self._stop.wait(self._interval):
            self._sample()

    def __enter__(self) -> ThreadCPU:
        self._thread.start()
        return self

    def __exit__(self, *exc) -> None:
        self._stop.set()
        self._thread.join()
        self._sample()

    def groups(self) -> dict[str, float]:
        """CPU seconds per group, largest first (the sampler's own left out)."""
        out: dict[str, float] = {}
        for tid, (comm, ticks) in self._ticks.items():
            name = self._names.get(tid, comm)
            if name == "bench-sampler":
                continue
            if name == "python" or name.startswith("python:"):
                name = "unnamed"
            name = name.rstrip("0123456789") + ("*" if name[-1:].isdigit() else "")
            out[name] = out.get(name, 0.0) + (ticks - self._first.get(tid, 0)) / self._hz
        return dict(sorted(out.items(), key=lambda kv: -kv[1]))


def export_only(clip: str, args) -> None:
    """The export alone, wall and CPU time: runs on an older studio too (the *before*
    figures: ``PYTHONPATH=<git archive of a commit> ... --export-only``). With
    ``--by-thread``, the CPU of each group of threads too (Linux)."""
    import contextlib

    import studio

    video = R.VIDEO_DIR / f"{clip}.mp4"
    model, track = model_and_track(clip, args.cache)
    s = E.ExportSettings(manipulation={"shape_gain": 1.5})
    with VideoReader(video) as r:
        size = (r.width, r.height)
    from studio.io.model_file import load_model

    # the imports and the GL driver's first start, which a bench_clip run has behind it
    E.FrameRenderer(load_model(model), s, size=size, renderer=args.renderer, fps=25.0).close()
    sampler = ThreadCPU() if args.by_thread else contextlib.nullcontext()
    c = time.process_time()
    with sampler:
        res = E.export_video(
            video,
            model,
            track,
            Path(tempfile.gettempdir()) / f"bench-export-{clip}.mp4",
            s,
            renderer=args.renderer,
            record=False,
        )
    c = time.process_time() - c
    print(
        f"{clip} (studio from {Path(studio.__file__).parent}): export "
        f"{res.n_frames / res.seconds:.1f} fps ({res.speed:.2f}x real time), CPU "
        f"{1e3 * c / res.n_frames:.1f} ms/frame, renderer {res.renderer}; load {load_average()}"
    )
    if args.by_thread:
        parts = ", ".join(
            f"{k} {1e3 * v / res.n_frames:.1f}" for k, v in sampler.groups().items() if v > 0
        )
        print(f"  CPU ms/frame by thread: {parts}")


def _per_frame(t: float, n: int) -> str:
    return f"{1e3 * t / n:6.1f}"


def bench_clip(clip: str, args) -> None:
    if args.export_only:
        return export_only(clip, args)
    video = R.VIDEO_DIR / f"{clip}.mp4"
    model, track = model_and_track(clip, args.cache)
    s = E.ExportSettings(manipulation={"shape_gain": 1.5})
    with VideoReader(video) as r:
        rate, size, colour = r.rate, (r.width, r.height), r.yuv_colour
        t, c = time.perf_counter(), time.process_time()
        frames = [img for _, _, img in r.frames()]
        t_dec, c_dec = time.perf_counter() - t, time.process_time() - c
        yuv_frames = None
        if colour is not None:
            t, c = time.perf_counter(), time.process_time()
            yuv_frames = [img for _, _, img in r.frames(yuv=True)]
            t_dy, c_dy = time.perf_counter() - t, time.process_time() - c
    threads = getattr(EV, "DECODE_THREADS", None)  # None: a studio from before it
    if colour is not None and threads is not None:
        with VideoReader(video, threads=threads) as r:
            t, c = time.perf_counter(), time.process_time()
            n_e = sum(1 for _ in r.frames(yuv=True))
            t_de, c_de = time.perf_counter() - t, time.process_time() - c
    n = len(frames)
    fps = float(rate)
    print(
        f"{clip}: {size[0]}x{size[1]} @ {fps:g} fps, {n} frames; crf {s.crf}, preset "
        f"{s.preset}; yuv passthrough: "
        + (f"yes ({colour.matrix})" if colour is not None else "no (the RGB path)")
    )
    print(f"  decode alone, RGB   {n / t_dec:7.1f} fps  (CPU {_per_frame(c_dec, n)} ms/frame)")
    if yuv_frames is not None:
        print(f"  decode alone, yuv   {n / t_dy:7.1f} fps  (CPU {_per_frame(c_dy, n)} ms/frame)")
        if threads is not None:
            print(
                f"  decode alone, yuv, the export's {threads} decoder thread(s) "
                f"{n_e / t_de:7.1f} fps  (CPU {_per_frame(c_de, n_e)} ms/frame)"
            )
    with tempfile.TemporaryDirectory() as td:
        d = Path(td)
        st = stage_times(frames, yuv_frames, model, track, args.renderer, min(n, args.stage_frames))

        def x264(images, col):
            t, c = time.perf_counter(), time.process_time()
            with VideoWriter(
                d / "x264.mp4", rate, *size, crf=s.crf, preset=s.preset, colour=col
            ) as wr:
                for img in images:
                    wr.write(img)
            return time.perf_counter() - t, time.process_time() - c

        # (a), (b) and the export in alternation, close in time, so the shared machine's
        # load changes them alike
        rounds = []
        for k in range(args.rounds):
            t_a, c_a = x264(frames, None)
            t_b, c_b = x264(yuv_frames, colour) if yuv_frames is not None else (np.nan, np.nan)
            c = time.process_time()
            res = E.export_video(
                video, model, track, d / "export.mp4", s, renderer=args.renderer, record=False
            )
            c_exp = time.process_time() - c
            rounds.append((t_a, c_a, t_b, c_b, res.seconds, c_exp))
            print(
                f"  round {k + 1}: (a) {n / t_a:6.1f} fps, (b) {n / t_b:6.1f} fps, export "
                f"{res.n_frames / res.seconds:6.1f} fps (CPU ms/frame {_per_frame(c_a, n)}, "
                f"{_per_frame(c_b, n)}, {_per_frame(c_exp, n)}): {t_a / res.seconds:4.2f} of "
                f"(a), {t_b / res.seconds:4.2f} of (b); load {load_average()}"
            )
        del frames, yuv_frames
        t_a, c_a, t_b, c_b, t_exp, c_exp = (float(np.median(v)) for v in zip(*rounds))
        ratio_a = float(np.median([r[0] / r[4] for r in rounds]))
        ratio_b = float(np.median([r[2] / r[4] for r in rounds]))
        cpu_a = float(np.median([r[1] / r[5] for r in rounds]))
        cpu_b = float(np.median([r[3] / r[5] for r in rounds]))
        print(f"  [medians of {args.rounds} rounds]")
        print(
            f"  (a) libx264 alone, fed RGB  {n / t_a:7.1f} fps  ({n / t_a / fps:4.2f}x real "
            f"time; CPU {_per_frame(c_a, n)} ms/frame, the RGB -> yuv420p conversion included)"
        )
        print(
            f"  (b) libx264 alone, fed yuv  {n / t_b:7.1f} fps  ({n / t_b / fps:4.2f}x real "
            f"time; CPU {_per_frame(c_b, n)} ms/frame, the encoder alone)"
        )
        print(
            f"  export                      {n / t_exp:7.1f} fps  ({n / t_exp / fps:4.2f}x real "
            f"time; CPU {_per_frame(c_exp, n)} ms/frame; renderer {res.renderer})"
        )
        print(
            f"  export / (a): {ratio_a:4.2f} in wall time (median of the rounds' ratios), "
            f"{cpu_a:4.2f} in CPU time"
        )
        print(f"  export / (b): {ratio_b:4.2f} in wall time, {cpu_b:4.2f} in CPU time")
        n_cores = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else 2
        if np.isfinite(c_b):
            # the CPU arithmetic against (b): the export does x264's work plus its own on
            # the same cores, so it cannot be faster than its CPU per frame spread over
            # every core it may use
            ms_exp, ms_b = 1e3 * c_exp / n, 1e3 * c_b / n
            busy_b = c_b / t_b  # cores (b) kept busy
            best = n_cores * 1e3 / ms_exp
            print(
                f"  CPU arithmetic against (b): the export takes {ms_exp:.1f} ms of CPU per "
                f"frame, x264's {ms_b:.1f} plus {ms_exp - ms_b:.1f} of its own (decode, "
                f"projection, manipulation, compositor, box conversions, splice). On "
                f"{n_cores} cores it cannot exceed {n_cores} x 1000 / {ms_exp:.1f} = "
                f"{best:.1f} fps. (b) kept {busy_b:.2f} cores busy ({n / t_b:.1f} fps), so "
                f"the export reaches at most {best / (n / t_b):.2f} of (b) "
                f"({n_cores} / {busy_b:.2f} x {ms_b:.1f} / {ms_exp:.1f}); if (b) kept all "
                f"{n_cores} busy, at most {ms_b / ms_exp:.2f}. 0.8 of (b) needs <= "
                f"{n_cores * ms_b / (0.8 * busy_b):.1f} ms of CPU per frame in all, i.e. "
                f"<= {n_cores * ms_b / (0.8 * busy_b) - ms_b:.1f} ms besides x264 "
                "(meaningful on a quiet machine, where (b) is not starved of cores)"
            )
        if res.n_frames != n:
            print(f"  (the export wrote {res.n_frames} frames)")
    print("  stages alone, one after the other (ms per frame: wall, CPU):")
    for k in (
        "colour yuv420p -> RGB",
        "projection",
        "projection (whole frame)",
        "manipulation",
        "compositor",
        "frame renderer, RGB frames",
        "frame renderer, yuv planes",
        "colour RGB -> yuv420p",
    ):
        if k not in st:
            continue
        w, c = st[k]
        print(f"    {k:26s} {1e3 * w:7.2f} {1e3 * c:7.2f}")
    print(f"    {'decode (with the colour)':26s} {1e3 * t_dec / n:7.2f} {1e3 * c_dec / n:7.2f}")
    print(f"    {'(a) encode with the colour':26s} {1e3 * t_a / n:7.2f} {1e3 * c_a / n:7.2f}")
    print(f"    {'(b) encode alone':26s} {1e3 * t_b / n:7.2f} {1e3 * c_b / n:7.2f}")
    print(f"    compositor: {st['compositor_name']}")
    if res.notes:
        print(f"  notes: {res.notes}")
    print()


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--clips", default="speaker-e,speaker-f")
    ap.add_argument("--renderer", default="gl", choices=("gl", "cpu"))
    ap.add_argument("--stage-frames", type=int, default=40)
    ap.add_argument("--rounds", type=int, default=3, help="libx264/export pairs")
    ap.add_argument("--export-only", action="store_true", help="time the export alone")
    ap.add_argument(
        "--by-thread", action="store_true", help="with --export-only: CPU per thread group"
    )
    ap.add_argument("--cache", type=Path, default=Path("/tmp/realism-cache"))
    args = ap.parse_args()
    if not R.VIDEO_DIR.exists():
        raise SystemExit(f"no shared videos at {R.VIDEO_DIR}")
    import av

    print_machine(("pyav", av.__version__), ("gl", gl_renderer()))
    for clip in [c.strip() for c in args.clips.split(",") if c.strip()]:
        bench_clip(clip, args)
    print(f"load average at the end: {load_average()} (other jobs on the cores slow every figure)")


if __name__ == "__main__":
    main()
