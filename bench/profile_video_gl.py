"""Where the export's GL video pass (:meth:`studio.render.video_gl.VideoGL.draw_box`) spends
its CPU on HD frames, part by part (issue 8, point 6).

For each clip (default speaker-e, 1080p, and speaker-f, 720p; model and track from
``--cache``), the first ``--frames`` tracked frames go through the export's frame renderer
(shape gain 1.5, ``--appearance-gain`` too if given, every other setting at its default)
and the GL pass's inputs are kept. They are drawn again by a fresh pass, first as
``draw_box`` (CPU and wall per frame, every thread of the process: llvmpipe's included),
then step by step with a ``glFinish`` after each part, to say what each costs: the
region's RGBA and detail layer (``sharp_rgba``), the two uploads, the vertices, the
appearance change and fill textures, each draw (with its program's terms and its pixels,
from an occlusion query: CPU ns per pixel; kinds 0 face, 1 mouth strips, 2 the mouth's
gap, 3 ring), the readback and its RGB conversion. The steps
are the ones ``draw_box`` takes (its own objects and programs, and their output is checked
to be ``draw_box``'s bytes); finishing after each part costs a little, so their sum is a
little more than ``draw_box``.

The machine is shared: the load average is printed with the figures; compare only figures
taken in the same minutes (for an older studio: ``PYTHONPATH=<git archive of a commit>``;
one without ``VideoGL.last_draws`` gets the ``draw_box`` figure only).
llvmpipe reads ``LP_NUM_THREADS`` when its context is made: set it in the environment to
compare thread counts.

Usage: ``.venv/bin/python bench/profile_video_gl.py [--clips speaker-e,speaker-f]
[--frames 24] [--reps 3] [--appearance-gain 1.5]``.
"""

from __future__ import annotations

import argparse
import os
import time
from collections import defaultdict
from pathlib import Path

import cv2
import numpy as np
import realdata as R
from _machine import gl_renderer, load_average, print_machine


def capture(clip: str, args):
    """(FrameRenderer settings, [(canvas, mesh, delta, fill), ...]) for the clip's frames."""
    import studio.render.video_gl as VG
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
    m = {"shape_gain": 1.5}
    if args.appearance_gain is not None:
        m["appearance_gain"] = args.appearance_gain
    s = E.ExportSettings(manipulation=m)
    ref = E.track_reference(model, pts, ok)
    kept = []
    draw_box = VG.VideoGL.draw_box

    def keep(self, canvas, mesh, delta, fill=None):
        kept.append((canvas.copy(), mesh, np.array(delta), fill))
        return draw_box(self, canvas, mesh, delta, fill)

    VG.VideoGL.draw_box = keep
    try:
        fr = E.FrameRenderer(model, s, size=size, renderer="gl", fps=rate, reference=ref)
        for i in range(len(yuv)):
            if ok[i]:
                fr.render(i, yuv[i], pts[i])
        fr.close()
    finally:
        VG.VideoGL.draw_box = draw_box
    return (model, s, size, rate, ref), kept


def stepped(vg, canvas, mesh, delta, fill, times, pixels):
    """draw_box's steps, each timed with a glFinish after it; returns its (box, pixels)."""
    from studio.render.gl import _set
    from studio.render.video_gl import sharp_rgba

    mgl, ctx = vg._mgl, vg.ctx
    h, w = canvas.shape[:2]

    def part(label, fn):
        t, c = time.perf_counter(), time.process_time()
        out = fn()
        ctx.finish()
        rec = times[label]
        rec[0] += time.perf_counter() - t
        rec[1] += time.process_time() - c
        return out

    x0, y0, x1, y1 = mesh.box((w, h))
    sx0, sy0, sx1, sy1 = mesh.source_box((w, h))
    ux0, uy0, ux1, uy1 = min(x0, sx0), min(y0, sy0), max(x1, sx1), max(y1, sy1)
    view = (ux0, uy0, ux1 - ux0, uy1 - uy0)
    region = part("sharp_rgba (region RGBA + detail)", lambda: sharp_rgba(canvas[uy0:uy1, ux0:ux1]))
    part("upload: sampled texture", lambda: vg.canvas_tex.write(region, viewport=view))
    part("upload: colour target", lambda: vg.target_tex.write(region, viewport=view))

    def vertices():
        v = np.empty((len(mesh.dst), 3, 9), np.float32)
        v[..., 0:2], v[..., 2:4], v[..., 4:6], v[..., 6:9] = (
            mesh.dst,
            mesh.src,
            mesh.base,
            mesh.weight,
        )
        vg.vbo.write(np.ascontiguousarray(v[::-1]))

    part("vertices", vertices)
    # the draws draw_box chooses (it records them): its choice, timed here draw by draw
    vg.draw_box(canvas, mesh, delta, fill)
    draws = list(vg.last_draws)

    def textures():
        if any(k[0] for k, _, _ in draws):
            vg.delta_tex.write(np.ascontiguousarray(delta, np.float32))
        if fill is not None and any(k[1] for k, _, _ in draws):
            vg.fill_tex.write(np.ascontiguousarray(fill.image, np.float32).tobytes())

    part("appearance change / fill textures", textures)
    vg.canvas_tex.write(region, viewport=view)  # draw_box above drew into the target
    vg.target_tex.write(region, viewport=view)
    ctx.finish()
    vg.canvas_tex.use(location=0)
    vg.delta_tex.use(location=1)
    vg.fill_tex.use(location=2)
    vg.fbo.use()
    vg.fbo.viewport = (0, 0, w, h)
    q = ctx.query(samples=True)
    for key, a, b in draws:
        prog, vao = vg._program(key)
        if key[1]:
            _set(prog, "u_fill_origin", tuple(float(v) for v in fill.origin))
            _set(prog, "u_fill_scale", float(fill.scale))
        _set(prog, "u_cavity", tuple(float(c) for c in mesh.cavity))
        _set(prog, "u_frame_size", (float(w), float(h)))
        kinds = sorted({int(k) for k in np.asarray(vg.mesh.kind)[::-1][a:b]})
        terms = "+".join(n for n, on in zip(("change", "fill", "cavity"), key) if on) or "plain"
        label = f"draw {terms} (kinds {','.join(map(str, kinds))})"
        with q:
            part(
                label,
                lambda v=vao, a=a, b=b: v.render(mgl.TRIANGLES, vertices=3 * (b - a), first=3 * a),
            )
        pixels[label] += q.samples
    data = part(
        "readback",
        lambda: vg.fbo.read(viewport=(x0, y0, x1 - x0, y1 - y0), components=4, alignment=1),
    )
    rgba = np.frombuffer(data, np.uint8).reshape(y1 - y0, x1 - x0, 4)
    rgb = part("RGBA -> RGB", lambda: cv2.cvtColor(rgba, cv2.COLOR_RGBA2RGB))
    return (x0, y0, x1, y1), rgb


def profile_clip(clip: str, args) -> None:
    from studio.pipeline import export as E

    (model, s, size, rate, ref), kept = capture(clip, args)
    fr = E.FrameRenderer(model, s, size=size, renderer="gl", fps=rate, reference=ref)
    vg = fr.compositor._impl
    for f in kept[:3]:  # warm up (llvmpipe's JIT at the first draws)
        vg.draw_box(*f)
    n = args.reps * len(kept)
    t, c = time.perf_counter(), time.process_time()
    for _ in range(args.reps):
        for f in kept:
            vg.draw_box(*f)
    wall, cpu = (time.perf_counter() - t) / n, (time.process_time() - c) / n
    print(f"{clip}: {size[0]}x{size[1]}, {len(kept)} frames x {args.reps}; load {load_average()}")
    print(f"  draw_box: {1e3 * cpu:.2f} ms CPU, {1e3 * wall:.2f} ms wall per frame")
    if not hasattr(vg, "last_draws"):  # an older studio: its parts are not timed
        fr.close()
        print()
        return
    times: dict[str, list[float]] = defaultdict(lambda: [0.0, 0.0])
    pixels: dict[str, int] = defaultdict(int)
    for _ in range(args.reps):
        for f in kept:
            box, rgb = stepped(vg, *f, times, pixels)
            expect = vg.draw_box(*f)
            assert box == expect[0] and np.array_equal(rgb, expect[1]), "steps != draw_box"
    print(f"  {'part (glFinish after each)':44s} {'wall ms':>8s} {'CPU ms':>8s} {'px':>8s} ns/px")
    total = [0.0, 0.0]
    for label, (w, c) in times.items():
        px = pixels.get(label, 0) / n
        per = f"{1e9 * c / n / px:6.1f}" if px else ""
        print(f"  {label:44s} {1e3 * w / n:8.2f} {1e3 * c / n:8.2f} {px:8.0f} {per}")
        total[0] += w
        total[1] += c
    print(f"  {'sum of the parts':44s} {1e3 * total[0] / n:8.2f} {1e3 * total[1] / n:8.2f}")
    fr.close()
    print()


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--clips", default="speaker-e,speaker-f")
    ap.add_argument("--frames", type=int, default=24)
    ap.add_argument("--reps", type=int, default=3)
    ap.add_argument("--appearance-gain", type=float, default=None)
    ap.add_argument("--cache", type=Path, default=Path("/tmp/realism-cache-B"))
    args = ap.parse_args()
    import studio
    from studio.core.threads import limit_blas_threads

    print_machine(
        ("gl", gl_renderer()),
        ("studio timed", str(Path(studio.__file__).parent)),
        ("LP_NUM_THREADS", os.environ.get("LP_NUM_THREADS", "(llvmpipe's default)")),
        ("OpenCV threads", str(cv2.getNumThreads())),
    )
    with limit_blas_threads(1):
        for clip in [c.strip() for c in args.clips.split(",") if c.strip()]:
            profile_clip(clip, args)
    print(f"load average at the end: {load_average()}")


if __name__ == "__main__":
    main()
