"""Live's model-only draw against the export's: CPU ms per frame and the bytes that differ.

Live draws the model-only face on its plain background in a box round the face
(:class:`studio.pipeline.live.rendering.BoxedCompositor`), the export in the whole frame
(:class:`studio.render.compositor.Compositor`). On a synthetic model (the test set's), a face
of about 45% of the frame's height moves by fractions of a pixel and changes appearance
every frame; each frame is drawn by both, timed (``time.process_time``, every thread of the
process, llvmpipe's included; and wall time), and compared.

Run ``.venv/bin/python bench/bench_model_only_draw.py [--frames N] [--renderer gl|cpu]``.
For a before/after, run an older studio's copy of this script with that studio first on the
path (figures of two runs in the same minutes; the machine is shared).
"""

from __future__ import annotations

import argparse
import time

import numpy as np
from _machine import print_machine

from studio.core.builder import build_aam
from studio.core.synthetic import make_training_set
from studio.pipeline.live.rendering import FaceRenderer, compose_options
from studio.render.compositor import Compositor

BACKGROUND = (128, 128, 128)
SIZES = ((1280, 720), (1920, 1080))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=60)
    ap.add_argument("--renderer", default="gl", choices=("gl", "cpu"))
    args = ap.parse_args()
    images, shapes, _, face = make_training_set(20, seed=1)
    m = build_aam(images, shapes, face.template, person="synthetic")
    rng = np.random.default_rng(0)
    base = m.base.base_points - m.base.base_points.mean(0)
    extent = float((base.max(0) - base.min(0)).max())
    rows = []
    gl = ""
    for w, h in SIZES:
        faces = FaceRenderer(m, {}, renderer=args.renderer, background=BACKGROUND, feather_px=4.0)
        faces.resize((w, h))
        live = faces.compositor(faces.identity((None, None)), "model")
        export = Compositor(m, (w, h), args.renderer, compose_options("model", 4.0, BACKGROUND))
        gl = export.info()
        scale = 0.45 * h / extent
        centre = np.array([w / 2, h / 2])
        frames = []
        for i in range(args.frames):
            drift = np.array([np.sin(i / 7.0), np.cos(i / 11.0)]) * 30.0 + rng.uniform(0, 1, 2)
            lam = rng.normal(0, 0.5, m.n_appearance_modes)
            frames.append((base * scale * (1 + 0.02 * np.sin(i / 5.0)) + centre + drift, lam))
        for dst, lam in frames[:3]:  # warm-up (llvmpipe compiles the shaders on first use)
            live.compose(None, None, dst, lam)
            export.compose(None, None, dst, lam)
        for name, comp in (("live (boxed)", live), ("export (whole frame)", export)):
            c0, t0 = time.process_time(), time.perf_counter()
            for dst, lam in frames:
                comp.compose(None, None, dst, lam)
            c1, t1 = time.process_time(), time.perf_counter()
            n = len(frames)
            rows.append((f"{w}x{h}", name, 1e3 * (c1 - c0) / n, 1e3 * (t1 - t0) / n))
        differ = frames_differ = 0
        for dst, lam in frames:
            a = live.compose(None, None, dst, lam)
            b = export.compose(None, None, dst, lam)
            d = int((a != b).any(axis=2).sum())
            differ += d
            frames_differ += d > 0
        rows.append((f"{w}x{h}", f"differing: {frames_differ}/{len(frames)} frames", differ, None))
        faces.release()
        export.close()
    print_machine(("renderer", gl))
    for size, name, cpu, wall in rows:
        if wall is None:
            print(f"{size:>10}  {name}, {cpu} pixels in all")
        else:
            print(f"{size:>10}  {name:<22} CPU {cpu:6.2f} ms/frame   wall {wall:6.2f} ms/frame")


if __name__ == "__main__":
    main()
