"""Benchmark the stimulus export: 512x512 at 25 fps, GL vs CPU renderer.

Makes a synthetic source clip (a talking synthetic face over the synthetic test background,
with a tone), its model and an exact track in a temporary folder, then times

* each stage alone per frame: decode, compute (projection + manipulation + texture),
  render (GL and CPU), encode;
* the whole threaded export with each renderer, as multiples of real time.

Usage: ``.venv/bin/python bench/bench_export.py [--frames 250] [--size 512]
[--preset veryfast] [--renderers gl,cpu]``. The target is at least 3x real time on 2 cores.
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

import numpy as np
from _machine import load_average, print_machine

from studio.core.builder import build_aam
from studio.core.synthetic import SyntheticFace, make_training_set
from studio.core.threads import limit_blas_threads
from studio.io.model_file import save_model
from studio.io.synthvideo import synth_frame, write_test_audio
from studio.io.video import VideoReader, VideoWriter
from studio.pipeline import export as E


def make_source(d: Path, n: int, size: int, fps: int = 25) -> tuple[Path, Path, Path]:
    face = SyntheticFace.create(0)
    images, shapes, _, _ = make_training_set(20, seed=1, face=face)
    model = build_aam(images, shapes, face.template, shape_modes=5, person="bench")
    save_model(d / "model.npz", model)
    audio = write_test_audio(d / "tone.m4a", duration=n / fps)
    pts = []
    face_px = min(0.45 * size, 180.0)  # the synthetic renderer's remap limit caps the size
    with VideoWriter(d / "src.mp4", fps, size, size, audio_from=audio, preset="veryfast") as w:
        for i in range(n):
            p = 0.9 * np.sin(np.arange(5) * 1.3 + i * 0.35)
            s = face.shape(
                p,
                scale=face_px,
                rotation_deg=4 * np.sin(i / 9),
                centre=(size / 2 + 10 * np.sin(i / 13), size / 2 + 6 * np.cos(i / 11)),
            )
            w.write(face.render(s, (size, size), background=synth_frame(i % 4096, size, size)))
            pts.append(s)
    np.save(d / "track.npy", np.asarray(pts))
    return d / "src.mp4", d / "model.npz", d / "track.npy"


def stage_times(src: Path, model_path: Path, track_path: Path, preset: str, renderers) -> dict:
    from studio.core.manipulate import ManipulationPipeline
    from studio.io.model_file import load_model

    model = load_model(model_path)
    track = np.load(track_path)
    out = {}
    with limit_blas_threads(1):
        t = time.perf_counter()
        with VideoReader(src) as r:
            frames = [img for _, _, img in r.frames()]
        n = len(frames)
        out["decode"] = (time.perf_counter() - t) / n
        proj, tex = E._Projector(model), E._Texturer(model)
        pipe = ManipulationPipeline(model, {"shape_gain": 1.5}, fps=25)
        textures, dsts = [], []
        t = time.perf_counter()
        for i, f in enumerate(frames):
            p, q = model.shape.project(track[i])
            o = pipe.step(i, p, proj(f, track[i]), q)
            textures.append(tex(o.appearance_params))
            dsts.append(model.shape_instance(o.shape_params, o.pose))
        out["compute"] = (time.perf_counter() - t) / n
        s = E.ExportSettings()
        h, w = frames[0].shape[:2]
        rendered = frames
        for name in renderers:
            notes: list[str] = []
            r = E._make_renderer(name, model, (w, h), notes)
            if r.name != name:
                out[f"render_{name}"] = None
                continue
            k = min(n, 100)
            t = time.perf_counter()
            rendered = [r(textures[i], dsts[i], frames[i], s) for i in range(k)]
            out[f"render_{name}"] = (time.perf_counter() - t) / k
            r.close()
        with tempfile.TemporaryDirectory() as d:
            t = time.perf_counter()
            wr, _ = E._open_writer(
                Path(d) / "enc.mp4", 25, (w, h), s.replace(preset=preset), None, []
            )
            with wr:
                for i in range(n):
                    wr.write(rendered[i % len(rendered)])
            out["encode"] = (time.perf_counter() - t) / n
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=250)
    ap.add_argument("--size", type=int, default=512)
    ap.add_argument("--preset", default=E.ExportSettings().preset)
    ap.add_argument("--renderers", default="gl,cpu")
    args = ap.parse_args()
    renderers = [r.strip() for r in args.renderers.split(",") if r.strip()]
    import av

    print_machine(("pyav", av.__version__), ("x264 CPU flags", E.x264_asm_flags()))
    with tempfile.TemporaryDirectory() as td:
        d = Path(td)
        t = time.perf_counter()
        src, model, track = make_source(d, args.frames, args.size)
        print(
            f"source: {args.frames} frames {args.size}x{args.size} @25 fps "
            f"(made in {time.perf_counter() - t:.1f} s)"
        )
        st = stage_times(src, model, track, args.preset, renderers)
        print("per-frame stage times, each alone (ms):")
        for k, v in st.items():
            print(f"  {k:12s} {'n/a' if v is None else f'{1e3 * v:7.2f}'}")
        for name in renderers:
            s = E.ExportSettings(manipulation={"shape_gain": 1.5}, preset=args.preset)
            res = E.export_video(src, model, track, d / f"out_{name}.mp4", s, renderer=name)
            print(
                f"export renderer={name:3s} (used {res.renderer}) preset={args.preset}: "
                f"{res.seconds:6.2f} s for {res.n_frames / res.fps:.1f} s of video = "
                f"{res.speed:4.2f}x real time ({res.n_frames / res.seconds:5.1f} fps)"
                + (f"  notes: {res.notes}" if res.notes else "")
            )
    print(
        f"load average at the end: {load_average()} (other jobs on the 2 cores slow every figure)"
    )


if __name__ == "__main__":
    main()
