"""Face renderer speed: the moderngl renderer (with readback) next to the CPU renderer.

Usage: .venv/bin/python bench/bench_render.py [--frames 400] [--cpu-frames 40]
                                              [--sizes 640x480,512x512]

The scene is the shipped iBUG-68 template (68 points, its curated mesh) with a 120x120
texture in the base frame, drawn as a face about 250 px across that moves, turns and
changes shape every frame (new vertex positions each frame, as when tracking), over
changing video frames. For each output size it prints per-frame latency (median and p95)
and frames per second for:

- GL ``render`` (face colour + coverage read back, float32 and uint8),
- GL ``render_composited`` (feathered into the frame; without and with colour matching),
- ``set_texture`` (once per appearance change: prepare + upload),
- the CPU renderer on the same inputs (``render_face``, ``render_composited``),

and the machine it ran on (platform, CPU, cores, GL_RENDERER).
"""

from __future__ import annotations

import argparse
import os
import time

import cv2
import numpy as np
from _machine import print_machine

from studio.core import render_cpu as rc
from studio.core.template import load_template

FEATHER_PX = 6.0


def make_scene(size: tuple[int, int], n_frames: int, seed: int = 0):
    """tex, mask, tex_points, triangles, list of dst_points, list of frames."""
    w, h = size
    tpl = load_template("ibug68")
    ref = tpl.reference_points
    lo, hi = ref.min(0), ref.max(0)
    tex_pts = (ref - lo) / (hi - lo).max() * 110.0 + 5.0  # face ~110 px in a 120x120 texture
    rng = np.random.default_rng(seed)
    tex = cv2.GaussianBlur(rng.random((120, 120, 3)).astype(np.float32), (0, 0), 2.0)
    tex = np.clip(0.35 + 0.8 * (tex - 0.5) + np.array([0.25, 0.1, 0.0], np.float32), 0, 1)
    mask = rc.rasterise_triangles(tex_pts, tpl.triangles, (120, 120)) >= 0
    centre = tex_pts.mean(0)
    base = (tex_pts - centre) * (250.0 / 110.0)  # ~250 px face
    dsts = []
    for i in range(n_frames):
        t = i / 25.0
        ang = np.deg2rad(10.0 * np.sin(2 * np.pi * 0.3 * t))
        s = 1.0 + 0.05 * np.sin(2 * np.pi * 0.2 * t)
        rot = s * np.array([[np.cos(ang), -np.sin(ang)], [np.sin(ang), np.cos(ang)]])
        shift = np.array([w / 2 + 20 * np.sin(2 * np.pi * 0.1 * t), h / 2 + 10 * np.cos(t)])
        dsts.append(base @ rot.T + shift + rng.normal(0, 1.0, base.shape))
    frames = [
        cv2.GaussianBlur(rng.integers(0, 256, (h, w, 3), dtype=np.uint8), (0, 0), 3)
        for _ in range(4)
    ]
    return tex, mask, tex_pts, tpl.triangles, dsts, frames


def gl_cases(r, tex, mask, dsts, frames):
    nf = len(frames)
    return [
        ("GL render, float32 readback", lambda i: r.render(dsts[i])),
        ("GL render, uint8 readback", lambda i: r.render(dsts[i], dtype=np.uint8)),
        (
            "GL composited (feather)",
            lambda i: r.render_composited(dsts[i], frames[i % nf], FEATHER_PX),
        ),
        (
            "GL composited + colour match 'mean'",
            lambda i: r.render_composited(dsts[i], frames[i % nf], FEATHER_PX, "mean"),
        ),
        (
            "GL composited + colour match 'meanstd'",
            lambda i: r.render_composited(dsts[i], frames[i % nf], FEATHER_PX, "meanstd"),
        ),
        ("GL set_texture (per appearance change)", lambda i: r.set_texture(tex, mask)),
    ]


def cpu_cases(tex, mask, tex_pts, tri, dsts, frames, shape):
    nf = len(frames)
    prepared = rc.prepare_texture(tex, mask)  # as a caller would keep it per appearance
    return [
        ("CPU render_face", lambda i: rc.render_face(prepared, tex_pts, tri, dsts[i], shape)),
        (
            "CPU render_composited (feather)",
            lambda i: rc.render_composited(
                prepared, tex_pts, tri, dsts[i], frames[i % nf], FEATHER_PX
            ),
        ),
        (
            "CPU render_composited + 'meanstd'",
            lambda i: rc.render_composited(
                prepared, tex_pts, tri, dsts[i], frames[i % nf], FEATHER_PX, "meanstd"
            ),
        ),
    ]


def time_calls(fn, n: int) -> np.ndarray:
    """Seconds per call for n calls (after 5 warm-up calls)."""
    for i in range(5):
        fn(i)
    out = np.empty(n)
    for i in range(n):
        t = time.perf_counter()
        fn(i)
        out[i] = time.perf_counter() - t
    return out


def row(name: str, ts: np.ndarray) -> str:
    ms = ts * 1000.0
    return f"  {name:44s} {np.median(ms):7.2f} {np.quantile(ms, 0.95):7.2f} {1.0 / ts.mean():8.0f}"


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=400, help="frames per GL measurement")
    ap.add_argument("--cpu-frames", type=int, default=40, help="frames per CPU measurement")
    ap.add_argument("--sizes", default="640x480,512x512", help="output sizes WxH, comma-separated")
    args = ap.parse_args(argv)
    sizes = [tuple(int(v) for v in s.split("x")) for s in args.sizes.split(",")]

    from studio.render.gl import GLRenderer, create_context

    ctx = create_context()
    import moderngl

    print_machine(
        ("GL_RENDERER", ctx.info.get("GL_RENDERER", "?")),
        ("GL_VERSION", ctx.info.get("GL_VERSION", "?")),
        ("moderngl", moderngl.__version__),
    )
    header = f"  {'':44s} {'median':>7s} {'p95':>7s} {'fps':>8s}"

    for w, h in sizes:
        n = args.frames
        tex, mask, tex_pts, tri, dsts, frames = make_scene((w, h), n + 5)
        print(
            f"\n{w}x{h}: {len(tex_pts)} points, {len(tri)} triangles, texture "
            f"{tex.shape[1]}x{tex.shape[0]}, face ~{np.ptp(dsts[0], axis=0).mean():.0f} px, "
            f"feather {FEATHER_PX:g} px  (latency in ms per frame)"
        )
        print(header)
        r = GLRenderer(w, h, ctx=ctx)
        r.set_mesh(tex_pts, tri)
        r.set_texture(tex, mask)
        worst = 0.0
        for name, fn in gl_cases(r, tex, mask, dsts, frames):
            ts = time_calls(fn, n)
            print(row(name, ts), flush=True)
            if name.startswith("GL composited"):
                worst = max(worst, float(np.quantile(ts, 0.95)))
        r.release()
        for name, fn in cpu_cases(tex, mask, tex_pts, tri, dsts, frames, (h, w)):
            print(row(name, time_calls(fn, args.cpu_frames)), flush=True)
        print(
            f"  slowest GL composite p95 {worst * 1e3:.2f} ms = "
            f"{100 * worst / (1 / 75):.0f}% of the export budget (3x real time at 25 fps: "
            f"13.3 ms/frame), {100 * worst / 0.040:.0f}% of the live p95 budget (40 ms)"
        )
    ctx.release()
    if hasattr(os, "getloadavg"):
        print(f"\nload average at the end: {' '.join(f'{x:.2f}' for x in os.getloadavg())}")


if __name__ == "__main__":
    main()
