"""Benchmark the stimulus export on HD video against libx264 alone (issue 8, point 6).

For each shared clip (default ``speaker-e.mp4``, 1080p, and ``speaker-f.mp4``, 720p):

1. a model from 20 auto-labelled frames and the clip's track, made by ``studio build`` and
   ``studio track`` with every option at its default (dlib's 68 landmarks through
   :mod:`studio.pipeline.autolandmark`, as bench/realdata.py does), cached in
   ``--cache`` (``/tmp/realism-cache/<clip>/``, shared with the realism benchmark);
2. **decode alone**: every frame decoded to RGB (kept in memory for the next steps);
3. **libx264 alone**: those frames encoded by :class:`studio.io.video.VideoWriter` with the
   export's settings (crf, preset, pinned CPU flags; the RGB -> yuv420p conversion
   included, as the export must do it too);
4. **the export**: :func:`studio.pipeline.export.export_video` at shape gain 1.5 with every
   other setting at its default (``render="video"``), from the file;
5. **the stages alone**, one after the other in one thread, ms per frame: projection of the
   frame onto the appearance model, the manipulation, the compositor.

Steps 3 and 4 alternate ``--rounds`` times (each pair close in time, so the shared
machine's changing load slows both alike). Printed: fps of each (wall time, and CPU time
of all the process's threads per frame), the export's real-time factor and its speed over
libx264 alone's (the median of the rounds' ratios; targets: >= 0.8 at 1080p, >= 1.5x real
time at 720p), and the machine (the load average matters: the machine is shared).

Usage: ``.venv/bin/python bench/bench_export.py [--clips speaker-e,speaker-f]
[--renderer gl] [--cache DIR]``.
"""

from __future__ import annotations

import argparse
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


def stage_times(frames, model_path: Path, track_path: Path, renderer: str, k: int) -> dict:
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

    def to_yuv():  # what VideoWriter.write does before x264
        import av
        from av.video.reformatter import ColorRange, Colorspace

        for i in ok:
            av.VideoFrame.from_ndarray(frames[i], format="rgb24").reformat(
                format="yuv420p", dst_colorspace=Colorspace.ITU601, dst_color_range=ColorRange.MPEG
            )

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
        timed("colour RGB -> yuv420p", to_yuv)
        to_rgb()
        lams = timed("projection", lambda: [proj(frames[i], pts[i]) for i in ok])
        outs = timed("manipulation", manipulate)
        timed("compositor", compose)
        old = Projector(model)  # the whole frame shrunk, for comparison
        timed("projection (whole frame)", lambda: [old(frames[i], pts[i]) for i in ok])
    out["compositor_name"] = fr.info()
    fr.close()
    return out


def export_only(clip: str, args) -> None:
    """The export alone, wall and CPU time: runs on an older studio too (the *before*
    figures: ``PYTHONPATH=<git archive of a commit> ... --export-only``)."""
    import studio

    video = R.VIDEO_DIR / f"{clip}.mp4"
    model, track = model_and_track(clip, args.cache)
    s = E.ExportSettings(manipulation={"shape_gain": 1.5})
    c = time.process_time()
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
        f"{1e3 * c / res.n_frames:.1f} ms/frame, renderer {res.renderer}"
    )


def bench_clip(clip: str, args) -> None:
    if args.export_only:
        return export_only(clip, args)
    video = R.VIDEO_DIR / f"{clip}.mp4"
    model, track = model_and_track(clip, args.cache)
    s = E.ExportSettings(manipulation={"shape_gain": 1.5})
    with VideoReader(video) as r:
        rate, size = r.rate, (r.width, r.height)
        t, c = time.perf_counter(), time.process_time()
        frames = [img for _, _, img in r.frames()]
        t_dec, c_dec = time.perf_counter() - t, time.process_time() - c
    n = len(frames)
    fps = float(rate)
    print(f"{clip}: {size[0]}x{size[1]} @ {fps:g} fps, {n} frames; crf {s.crf}, preset {s.preset}")
    print(f"  decode alone        {n / t_dec:7.1f} fps  (CPU {1e3 * c_dec / n:6.1f} ms/frame)")
    with tempfile.TemporaryDirectory() as td:
        d = Path(td)
        st = stage_times(frames, model, track, args.renderer, min(n, args.stage_frames))
        # libx264 alone and the export in alternation, each pair close in time, so the
        # shared machine's load changes both alike
        pairs = []
        for k in range(args.rounds):
            t, c = time.perf_counter(), time.process_time()
            with VideoWriter(d / "x264.mp4", rate, *size, crf=s.crf, preset=s.preset) as wr:
                for img in frames:
                    wr.write(img)
            t_enc, c_enc = time.perf_counter() - t, time.process_time() - c
            c = time.process_time()
            res = E.export_video(
                video, model, track, d / "export.mp4", s, renderer=args.renderer, record=False
            )
            c_exp = time.process_time() - c
            pairs.append((t_enc, c_enc, res.seconds, c_exp))
            print(
                f"  round {k + 1}: libx264 alone {n / t_enc:6.1f} fps (CPU "
                f"{1e3 * c_enc / n:5.1f} ms/frame), export {res.n_frames / res.seconds:6.1f} fps "
                f"(CPU {1e3 * c_exp / res.n_frames:5.1f} ms/frame): {t_enc / res.seconds:4.2f} "
                f"of libx264 alone; load {load_average()}"
            )
        del frames
        t_enc, c_enc, t_exp, c_exp = (float(np.median(v)) for v in zip(*pairs))
        ratio = float(np.median([a / c for a, _, c, _ in pairs]))
        cpu_ratio = float(np.median([b / d_ for _, b, _, d_ in pairs]))
        print(
            f"  libx264 alone       {n / t_enc:7.1f} fps  ({n / t_enc / fps:4.2f}x real time; "
            f"CPU {1e3 * c_enc / n:6.1f} ms/frame)   [medians of {args.rounds} rounds]"
        )
        print(
            f"  export              {n / t_exp:7.1f} fps  ({n / t_exp / fps:4.2f}x real time; "
            f"CPU {1e3 * c_exp / n:6.1f} ms/frame; renderer {res.renderer})"
        )
        print(
            f"  export / libx264 alone: {ratio:4.2f} in wall time (median of the rounds' "
            f"ratios), {cpu_ratio:4.2f} in CPU time"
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
        "colour RGB -> yuv420p",
    ):
        w, c = st[k]
        print(f"    {k:26s} {1e3 * w:7.2f} {1e3 * c:7.2f}")
    print(f"    {'decode (with the colour)':26s} {1e3 * t_dec / n:7.2f} {1e3 * c_dec / n:7.2f}")
    print(f"    {'encode (with the colour)':26s} {1e3 * t_enc / n:7.2f} {1e3 * c_enc / n:7.2f}")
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
