"""Single vs multi-segment appearance models on real faces, with perfect shapes.

For each shared video: 20 training frames spread over the clip (dlib's landmarks as the
shapes), models built in-process with :func:`studio.core.builder.build_aam`, and every frame
exported through :func:`studio.pipeline.export.export_video` with gain 1 and the dlib
landmarks as the track ("perfect shapes": no fitting error), H.264 as a user gets it. The
export is decoded and compared with the source on the frames not used for training: PSNR
(dB) of the face (convex hull of the landmarks, eroded by 2% of the face size), the eyes
(inside 36-41 and 42-47) and the inner mouth (inside 60-67).

Configurations (``--configs``, comma-separated names, default all):

* ``single-K`` / ``single-95``: one PCA over the face, K modes / 95% of the variance;
* ``multi-K-fraction``: one PCA per segment, the same variance fraction in every segment,
  chosen so the modes add up to K (the allocation by per-segment fractions);
* ``multi-K-greedy``: K modes allocated across the segments greedily by explained variance
  (``segment_allocation="greedy"``, weighted as ``--weight`` says, or as the name's
  suffix does: ``multi-K-greedy:area``, ``:sqrt-area``, ``:variance``);
* ``multi-95``: 95% of the variance within each segment;
* suffix ``-noblend``: without the segment-border blend in the base frame.

K is ``--modes`` (default 15). ``--base-size`` sets the model's render resolution.

Run:  .venv/bin/python bench/bench_segments.py [--videos speaker-a,speaker-b,speaker-d] [--modes 15]
      [--configs single-15,multi-15-greedy] [--base-size 128]
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))

import realdata as R  # noqa: E402

DEFAULT_CONFIGS = (
    "single-{K},multi-{K}-fraction-noblend,multi-{K}-fraction,multi-{K}-greedy:variance,"
    "multi-{K}-greedy:sqrt-area,multi-{K}-greedy:area,single-95,multi-95-noblend,multi-95"
)


def fraction_for_total(C: np.ndarray, base, template, total: int) -> float:
    """The one per-segment variance fraction whose modes add up to ``total`` (bisection;
    the closest total from above when none is exact)."""
    from studio.core.pca import fit_pca, n_modes_for

    tri_seg = template.triangle_segment()[base.tri_index]
    variances = []
    for i, _ in enumerate(template.segment_names):
        idx = np.flatnonzero(tri_seg == i)
        if len(idx):
            variances.append(fit_pca(C[:, idx].reshape(len(C), -1), variance=None).variances)

    def count(f: float) -> int:
        return sum(n_modes_for(v, f, None) for v in variances)

    lo, hi = 0.0, 1.0
    for _ in range(60):
        mid = 0.5 * (lo + hi)
        if count(mid) >= total:
            hi = mid
        else:
            lo = mid
    return hi


def build(config: str, images, shapes, template, k: int, base_size: float, weight: str):
    from studio.core import builder as B

    config, _, w = config.partition(":")
    weight = w or weight
    parts = config.split("-")
    blend = "noblend" not in parts
    kw: dict = {"base_size": base_size, "person": "bench"}
    if parts[0] == "single":
        kw["segmented"] = False
        if parts[1] == "95":
            kw["appearance_variance"] = 0.95
        else:
            kw["appearance_variance"] = None
            kw["appearance_modes"] = int(parts[1])
    else:
        kw["segmented"] = True
        kw["segment_blend_px"] = None if blend else 0.0
        if parts[1] == "95":
            kw["appearance_variance"] = 0.95
        elif parts[2] == "greedy":
            kw["appearance_variance"] = None
            kw["appearance_modes"] = int(parts[1])
            kw["segment_allocation"] = "greedy"
            kw["segment_weight"] = weight
        else:  # fraction
            shape = B.build_shape_model(np.stack(shapes), size=base_size, variance=0.95)
            base = B.make_base_frame(shape.mean, template.triangles)
            C = np.stack(
                [B._sample(im, p, base, base_size, channels=3) for im, p in zip(images, shapes)]
            )
            kw["appearance_variance"] = fraction_for_total(C, base, template, int(parts[1]))
    return B.build_aam(images, shapes, template, **kw)


def measure(sp_frames, landmarks, test, out: Path) -> dict[str, float]:
    frames, _ = R.read_frames(out)
    vals: dict[str, list[float]] = {"face": [], "eyes": [], "mouth": []}
    for i in test:
        for k, m in R.region_masks(landmarks[i], frames[i].shape[:2]).items():
            vals[k].append(R.psnr(frames[i], sp_frames[i], m))
    return {k: float(np.nanmean(np.asarray(v)[np.isfinite(v)])) for k, v in vals.items()}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--videos", default="speaker-a,speaker-b,speaker-d")
    ap.add_argument("--modes", type=int, default=15)
    ap.add_argument("--configs", default=DEFAULT_CONFIGS)
    ap.add_argument("--base-size", type=float, default=128.0)
    ap.add_argument("--weight", default="variance", help="greedy weighting (see builder)")
    ap.add_argument("--renderer", default="gl", choices=("gl", "cpu"))
    ap.add_argument("--workdir", type=Path, default=R.WORKDIR)
    ap.add_argument(
        "--video-dir", type=Path, default=R.VIDEO_DIR, help="folder of the <name>.mp4 videos"
    )
    args = ap.parse_args()
    R.VIDEO_DIR = args.video_dir
    from studio.core.template import load_template
    from studio.pipeline.export import ExportSettings, export_video

    print(R.machine())
    template = load_template("ibug68")
    configs = [c.strip().format(K=args.modes) for c in args.configs.split(",") if c.strip()]
    table: dict[str, dict[str, dict]] = {}
    for stem in args.videos.split(","):
        video = R.VIDEO_DIR / f"{stem}.mp4"
        frames, _ = R.read_frames(video)
        lm = R.dlib_landmarks(frames, args.workdir / stem / "dlib.npy")
        train = R.training_frames(lm)
        found = np.isfinite(lm[:, 0, 0])
        test_mask = found.copy()
        test_mask[train] = False
        test = np.flatnonzero(test_mask)
        images = [frames[i] for i in train]
        shapes = [lm[i] for i in train]
        print(f"\n{stem}: {len(frames)} frames, {len(train)} training, {len(test)} measured")
        table[stem] = {}
        for cfg in configs:
            t0 = time.perf_counter()
            model = build(cfg, images, shapes, template, args.modes, args.base_size, args.weight)
            t_build = time.perf_counter() - t0
            out = args.workdir / stem / f"seg.{cfg}.b{args.base_size:g}.mp4"
            export_video(video, model, lm, out, ExportSettings(), renderer=args.renderer)
            r = measure(frames, lm, test, out)
            modes = {s.name: s.pca.n_modes for s in model.appearance.segments}
            r["modes"] = model.n_appearance_modes
            table[stem][cfg] = r
            alloc = ", ".join(f"{k} {v}" for k, v in modes.items())
            print(
                f"  {cfg:28s} {model.n_appearance_modes:3d} modes ({alloc}): face "
                f"{r['face']:6.2f} dB, eyes {r['eyes']:6.2f}, inner mouth {r['mouth']:6.2f}"
                f"   (build {t_build:.1f} s)"
            )
    if len(table) > 1:
        print("\nmean over the videos:")
        for cfg in configs:
            rs = [table[s][cfg] for s in table]
            print(
                f"  {cfg:28s} face {np.mean([r['face'] for r in rs]):6.2f} dB, eyes "
                f"{np.mean([r['eyes'] for r in rs]):6.2f}, inner mouth "
                f"{np.mean([r['mouth'] for r in rs]):6.2f}   (modes "
                f"{', '.join(str(r['modes']) for r in rs)})"
            )
    print(R.machine().replace("machine:", "machine at the end:"))


if __name__ == "__main__":
    main()
