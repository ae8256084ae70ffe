"""Where the export's frame renderer spends its time on HD, stage by stage (issue 8, point 6).

For each clip (default speaker-e, 1080p, and speaker-f, 720p; model and track from
``--cache``, ``/tmp/realism-cache-B/<clip>/``), the first ``--frames`` tracked frames are
decoded to yuv420p planes, then rendered by
:meth:`studio.pipeline.export.FrameRenderer.render` exactly as the export does (shape gain
1.5, every other setting at its default), with a timer around each of its parts (the
functions are wrapped in place, so the code timed is the studio's own). Printed per part:
wall and CPU time (every thread of the process: llvmpipe's included) per frame, and the
whole renderer's, with the machine and its load average (the machine is shared: other jobs
slow every figure). To compare with an older studio in the same minutes, run it again with
``PYTHONPATH=<a git archive of that commit>``.

Usage: ``.venv/bin/python bench/profile_frame_renderer.py [--clips speaker-e,speaker-f]
[--frames 40] [--repeat 1] [--renderer gl]``.
"""

from __future__ import annotations

import argparse
import time
from collections import defaultdict
from pathlib import Path

import cv2
import numpy as np
import realdata as R
from _machine import gl_renderer, load_average, print_machine

from studio.core.threads import limit_blas_threads

TIMES: dict[str, list[float]] = defaultdict(lambda: [0.0, 0.0, 0])


def wrap(owner, name: str, label: str) -> None:
    """Replace ``owner.name`` by a timed call (nothing when the studio timed has no such
    function: an older one, run with ``PYTHONPATH=<git archive of a commit>``)."""
    fn = getattr(owner, name, None)
    if fn is None:
        return

    def timed(*a, **k):
        t, c = time.perf_counter(), time.process_time()
        try:
            return fn(*a, **k)
        finally:
            rec = TIMES[label]
            rec[0] += time.perf_counter() - t
            rec[1] += time.process_time() - c
            rec[2] += 1

    setattr(owner, name, timed)


def instrument() -> None:
    import studio.core.render_video as RV
    import studio.io.video as V
    import studio.pipeline.export.frame as F
    import studio.render.video_gl as VG
    from studio.core.manipulate import ManipulationPipeline
    from studio.render.compositor import Compositor

    wrap(F.FrameRenderer, "render", "frame renderer (all)")
    wrap(F, "yuv420_to_rgb", "  yuv -> RGB (box)")
    wrap(F.FaceBoxProjector, "__call__", "  projection")
    # inside the projection (the studio's Projector since 0f88b52; absent before)
    wrap(F.FaceBoxProjector, "sample", "    sampling (maps + remap)")
    wrap(F.FaceBoxProjector, "_params", "    basis product")
    wrap(F.FaceBoxProjector, "box", "  projector box")
    wrap(Compositor, "region_bound", "  compositor.region_bound")
    wrap(ManipulationPipeline, "step", "  manipulation")
    wrap(Compositor, "region", "  compositor.region")
    wrap(Compositor, "compose", "  compositor.compose")
    wrap(Compositor, "compose_box", "  compositor.compose_box")
    wrap(RV.RingMesh, "frame", "    mesh.frame")
    wrap(RV.FillSource, "__call__", "    appearance change and fill")
    wrap(VG.VideoGL, "draw_box", "    draw (GL or CPU pass)")
    wrap(RV, "render_video_box", "    draw (GL or CPU pass)")
    wrap(VG, "sharp_rgba", "      sharp_rgba")
    wrap(F, "_changed", "  changed mask")
    wrap(F, "_framed", "  splice box (copy)")
    wrap(F, "splice_rgb", "  splice (RGB -> yuv, write)")
    # inside the splice (studio.io.video calls its own module's function)
    wrap(V, "rgb_to_yuv420", "    RGB -> yuv (swscale)")


def profile_clip(clip: str, args) -> None:
    from studio.io.model_file import load_model
    from studio.io.video import VideoReader
    from studio.pipeline import export as E
    from studio.pipeline.track import read_track_csv

    d = args.cache / clip
    model = load_model(d / f"{clip}.default.model.npz")
    pts = np.asarray(read_track_csv(d / f"{clip}.default.track.csv").points, np.float64)
    ok = np.all(np.isfinite(pts.reshape(len(pts), -1)), axis=1)
    with VideoReader(R.VIDEO_DIR / f"{clip}.mp4") as r:
        size, rate = (r.width, r.height), float(r.rate)
        yuv = [f for _, _, f in r.frames(0, args.frames, yuv=True)]
    idx = [i for i in range(len(yuv)) if ok[i]]
    s = E.ExportSettings(manipulation={"shape_gain": 1.5})
    ref = E.track_reference(model, pts, ok)
    fr = E.FrameRenderer(model, s, size=size, renderer=args.renderer, fps=rate, reference=ref)
    # warm up (shader compilation, swscale contexts), then time
    for i in idx[:3]:
        fr.render(i, yuv[i].copy(), pts[i])
    fr.reset()
    TIMES.clear()
    with limit_blas_threads(1):
        for _ in range(args.repeat):
            fr.reset()
            work = [yuv[i].copy() for i in idx]
            for i, f in zip(idx, work):
                fr.render(i, f, pts[i])
    n = len(idx) * args.repeat
    print(
        f"{clip}: {size[0]}x{size[1]}, {len(idx)} frames x {args.repeat}, renderer {fr.info()}; "
        f"load {load_average()}"
    )
    print(f"  {'part':34s} {'wall ms':>8s} {'CPU ms':>8s}  (per frame)")
    for label, (w, c, _) in TIMES.items():
        print(f"  {label:34s} {1e3 * w / n:8.2f} {1e3 * c / n:8.2f}")
    fr.close()
    print()


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--clips", default="speaker-e,speaker-f")
    ap.add_argument("--frames", type=int, default=40)
    ap.add_argument("--renderer", default="gl", choices=("gl", "cpu"))
    ap.add_argument(
        "--repeat", type=int, default=1, help="render the frames this many times (steadier)"
    )
    ap.add_argument("--cache", type=Path, default=Path("/tmp/realism-cache-B"))
    ap.add_argument(
        "--cv-threads", type=int, default=None, help="cv2.setNumThreads (default: OpenCV's)"
    )
    args = ap.parse_args()
    if args.cv_threads is not None:
        cv2.setNumThreads(args.cv_threads)
    import studio

    print_machine(
        ("gl", gl_renderer()),
        ("studio timed", str(Path(studio.__file__).parent)),
        ("OpenCV threads", str(cv2.getNumThreads())),
    )
    instrument()
    for clip in [c.strip() for c in args.clips.split(",") if c.strip()]:
        profile_clip(clip, args)
    print(f"load average at the end: {load_average()}")


if __name__ == "__main__":
    main()
