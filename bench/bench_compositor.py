"""Compositor speed: video mode (GL and the CPU oracle) next to model mode, per frame.

Usage: .venv/bin/python bench/bench_compositor.py [--frames 60] [--cpu-frames 8]
                                                 [--sizes 1920x1080,1280x720]
                                                 [--face 0.5]

The model is built from the synthetic training set (iBUG-68 template, its curated mesh);
the face is drawn ``--face`` of the frame height tall (0.5: about what the shared 1080p
clips show) over a camera-like textured frame, and moves, turns and changes its shape and
appearance every frame (new parameters every frame, as in an export at gain 1.5 with pose
gain). For each frame size it prints the time of ``Compositor.compose`` per frame (median
and p95, ms) and the process's CPU time per frame (all threads, llvmpipe's included; the
wall time on an idle machine is about this over the cores used) for video mode on GL and
on the CPU, and model mode on GL and on the CPU, and the machine (the load average
matters: the machine is shared).
"""

from __future__ import annotations

import argparse
import time

import cv2
import numpy as np
from _machine import gl_renderer, print_machine

from studio.core.builder import build_aam
from studio.core.synthetic import make_training_set
from studio.render.compositor import ComposeOptions, Compositor


def make_model():
    images, shapes, _, face = make_training_set(20, seed=1)
    return build_aam(images, shapes, face.template, person="bench")


def make_frames(size: tuple[int, int], n: int, seed: int = 0) -> list[np.ndarray]:
    w, h = size
    rng = np.random.default_rng(seed)
    base = cv2.GaussianBlur(rng.normal(0, 1, (h, w, 3)).astype(np.float32), (0, 0), 1.0)
    base = np.clip(128 + 40 * base / base.std(), 0, 255).astype(np.uint8)
    return [np.roll(base, (3 * i, 5 * i), axis=(0, 1)) for i in range(n)]


def make_params(model, size: tuple[int, int], face: float, n: int, seed: int = 0):
    """Per frame: tracked points, manipulated points, appearance (tracked, manipulated)."""
    w, h = size
    rng = np.random.default_rng(seed)
    ref = model.shape.mean.reshape(-1, 2)
    scale = face * h / (ref[:, 1].max() - ref[:, 1].min())
    out = []
    for i in range(n):
        p = rng.normal(0, 1, model.n_shape_modes)
        ang = 0.05 * np.sin(i / 7)
        c = np.array([w / 2 + 20 * np.sin(i / 5), h / 2 + 10 * np.cos(i / 6)])
        rot = np.array([[np.cos(ang), -np.sin(ang)], [np.sin(ang), np.cos(ang)]])

        def place(params, s=1.0, shift=(0.0, 0.0), rot=rot, c=c):
            pts = model.shape.instance(params).reshape(-1, 2)
            pts = pts - pts.mean(0)
            return (pts @ rot.T) * scale * s + c + shift

        tracked = place(p)
        manipulated = place(1.5 * p, 1.02, (4.0, 2.0))  # gain 1.5, pose gain
        lam = rng.normal(0, 1, model.n_appearance_modes)
        out.append((tracked, manipulated, lam, 1.5 * lam))
    return out


def time_it(comp: Compositor, frames, params, n: int) -> tuple[float, float, float]:
    """Median and p95 wall time per frame, and the process's CPU time per frame (all its
    threads, llvmpipe's included: on a loaded machine the wall time grows, this not)."""
    comp.compose(frames[0], *_args(params[0]))  # warm-up (shader compile, allocation)
    times = []
    c0 = time.process_time()
    for i in range(n):
        f = frames[i % len(frames)]
        t0 = time.perf_counter()
        comp.compose(f, *_args(params[i % len(params)]))
        times.append(time.perf_counter() - t0)
    cpu = (time.process_time() - c0) / n * 1000
    t = np.asarray(times) * 1000
    return float(np.median(t)), float(np.percentile(t, 95)), cpu


def _args(p):
    tracked, manipulated, lam, lam_out = p
    return tracked, manipulated, lam_out, lam


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=60)
    ap.add_argument("--cpu-frames", type=int, default=8)
    ap.add_argument("--sizes", default="1920x1080,1280x720")
    ap.add_argument("--face", type=float, default=0.5)
    args = ap.parse_args()
    print_machine(("gl", gl_renderer()))
    model = make_model()
    print(
        f"model: synthetic, {model.template.n_points} points, "
        f"{len(model.template.triangles)} triangles, base {model.base.shape[1]}x"
        f"{model.base.shape[0]}, {model.n_appearance_modes} appearance modes; "
        f"face {args.face:.2f} of the frame height; {args.frames} frames "
        f"({args.cpu_frames} on the CPU)\n"
    )
    print(
        f"{'size':>10s}  {'mode':6s} {'renderer':8s} {'median ms':>10s} {'p95 ms':>8s} "
        f"{'CPU ms':>8s}"
    )
    for spec in args.sizes.split(","):
        w, h = (int(v) for v in spec.split("x"))
        frames = make_frames((w, h), 8)
        params = make_params(model, (w, h), args.face, max(args.frames, 8))
        for mode in ("video", "model"):
            for renderer, n in (("gl", args.frames), ("cpu", args.cpu_frames)):
                opts = ComposeOptions(mode=mode)
                with Compositor(model, (w, h), renderer=renderer, options=opts) as comp:
                    if comp.name != renderer:
                        print(f"{spec:>10s}  {mode:6s} {renderer:8s} unavailable: {comp.notes}")
                        continue
                    med, p95, cpu = time_it(comp, frames, params, n)
                print(f"{spec:>10s}  {mode:6s} {renderer:8s} {med:10.1f} {p95:8.1f} {cpu:8.1f}")


if __name__ == "__main__":
    main()
