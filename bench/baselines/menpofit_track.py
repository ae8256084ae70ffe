"""Baseline driver: menpofit's project-out AAM fitter as a frame-to-frame tracker.

Runs with menpofit's own interpreter (see bench/baselines/menpofit_fit.py for the venv):

    /tmp/menpo-venv/bin/python bench/baselines/menpofit_track.py TRAIN_DIR VIDEO INIT.pts OUT

Trains a ``HolisticAAM`` on TRAIN_DIR (the same settings as menpofit_fit.py: grey levels,
diagonal 150, scales (0.5, 1.0), all components), fits the video's first frame from
INIT.pts and every later frame from the previous frame's fit (menpofit has no detector
restart or lost-frame test of its own), with ``--iters`` iterations per scale. Writes
``OUT.npy`` (n_frames, n_points, 2) x then y, 0-based pixels, and ``OUT.json`` (ms per
fit, settings). Frames are decoded with PyAV (RGB) and made grey with menpo's luminosity
weights, as its image importer does for the training images.
"""

from __future__ import annotations

import argparse
import json
import time
import warnings
from pathlib import Path

warnings.filterwarnings("ignore")

import av  # noqa: E402
import menpo  # noqa: E402
import menpofit  # noqa: E402
import numpy as np  # noqa: E402
from menpo.image import Image  # noqa: E402
from menpo.shape import PointCloud  # noqa: E402
from menpofit.aam import LucasKanadeAAMFitter  # noqa: E402
from menpofit_fit import ALGORITHMS, FEATURES, load  # noqa: E402


def read_pts(path: Path) -> np.ndarray:
    lines = path.read_text().splitlines()
    i = next(k for k, ln in enumerate(lines) if ln.strip().startswith("{"))
    j = next(k for k, ln in enumerate(lines) if ln.strip().startswith("}"))
    xy = np.array([[float(v) for v in ln.split()] for ln in lines[i + 1 : j]])
    return xy - 1.0  # 1-based file, 0-based pixels


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("train_dir", type=Path)
    ap.add_argument("video", type=Path)
    ap.add_argument("init", type=Path)
    ap.add_argument("out", type=Path, help="output prefix (OUT.npy, OUT.json)")
    ap.add_argument("--algorithm", default="po", choices=sorted(ALGORITHMS))
    ap.add_argument("--iters", default="3,5", help="iterations per scale, coarse to fine")
    ap.add_argument("--diagonal", type=float, default=150.0)
    ap.add_argument("--features", default="no_op", choices=sorted(FEATURES))
    args = ap.parse_args()
    from menpofit.aam import HolisticAAM

    aam = HolisticAAM(
        load(args.train_dir),
        group="PTS",
        holistic_features=FEATURES[args.features],
        diagonal=args.diagonal,
        scales=(0.5, 1.0),
    )
    fitter = LucasKanadeAAMFitter(aam, lk_algorithm_cls=ALGORITHMS[args.algorithm])
    iters = [int(v) for v in args.iters.split(",")]
    shape = PointCloud(read_pts(args.init)[:, ::-1])  # menpo points are (y, x)
    out, ms = [], []
    t_all = time.perf_counter()
    with av.open(str(args.video)) as container:
        for frame in container.decode(video=0):
            rgb = frame.to_ndarray(format="rgb24")
            img = Image(np.moveaxis(rgb, 2, 0).astype(np.float64) / 255.0)
            img = img.as_greyscale(mode="luminosity")
            t0 = time.perf_counter()
            result = fitter.fit_from_shape(img, shape, max_iters=iters)
            ms.append(1e3 * (time.perf_counter() - t0))
            shape = result.final_shape
            out.append(shape.points[:, ::-1].copy())
    seconds = time.perf_counter() - t_all
    np.save(args.out.with_suffix(".npy"), np.stack(out), allow_pickle=False)
    report = {
        "menpo": menpo.__version__,
        "menpofit": menpofit.__version__,
        "algorithm": args.algorithm,
        "iters": iters,
        "diagonal": args.diagonal,
        "features": args.features,
        "n_frames": len(out),
        "ms": ms,
        "seconds_end_to_end": seconds,
    }
    args.out.with_suffix(".json").write_text(json.dumps(report))
    print(f"menpofit tracked {len(out)} frames: median {np.median(ms):.1f} ms per fit", flush=True)


if __name__ == "__main__":
    main()
