"""Baseline driver: menpofit's AAM fitters on the folders bench/eval_fit.py writes.

Runs with menpofit's own interpreter (a separate venv; menpo 0.11 needs numpy < 2):

    python3 -m venv /tmp/menpo-venv && /tmp/menpo-venv/bin/pip install "scipy<1.14" \
        "numpy<2" menpo==0.11.1 menpofit==0.7.1
    /tmp/menpo-venv/bin/python bench/baselines/menpofit_fit.py TRAIN_DIR TEST_DIR OUT_DIR

Trains a ``HolisticAAM`` on the images of TRAIN_DIR (``<stem>.png`` + ``<stem>.pts``,
grey levels, no features, as the studio's fitter uses) and fits every image of TEST_DIR
from its ``<stem>.pts`` with ``LucasKanadeAAMFitter`` and each algorithm asked for
(ProjectOutInverseCompositional ``po``, WibergInverseCompositional ``wiberg``). Writes
``OUT_DIR/<algorithm>/<stem>.pts`` (menpo's own .pts exporter: 1-based, x then y, the same
convention as its importer and the studio's) and ``OUT_DIR/menpofit.json`` (settings,
training time, milliseconds per fit).

Settings: menpofit's defaults (all shape and appearance components, scales (0.5, 1.0),
20 iterations per scale, a piecewise-affine warp over menpo's Delaunay mesh of the mean
shape) except ``diagonal`` 150 (menpofit's AAM tutorial value; None would build the model
at the training faces' own size, slower).
"""

from __future__ import annotations

import argparse
import json
import platform
import time
import warnings
from pathlib import Path

warnings.filterwarnings("ignore")  # menpo warns about its scipy fallback and old APIs

import menpo  # noqa: E402
import menpo.io as mio  # noqa: E402
import menpofit  # noqa: E402
import numpy as np  # noqa: E402
from menpo.feature import igo, no_op  # noqa: E402
from menpofit.aam import (  # noqa: E402
    HolisticAAM,
    LucasKanadeAAMFitter,
    ProjectOutInverseCompositional,
    WibergInverseCompositional,
)

ALGORITHMS = {"po": ProjectOutInverseCompositional, "wiberg": WibergInverseCompositional}
FEATURES = {"no_op": no_op, "igo": igo}


def load(folder: Path) -> list:
    """The images of ``folder`` that have a .pts beside them, grey, with group 'PTS'."""
    out = []
    for p in sorted(folder.glob("*.png")):
        if not p.with_suffix(".pts").exists():
            continue
        img = mio.import_image(p)
        if img.n_channels == 3:
            img = img.as_greyscale(mode="luminosity")
        out.append(img)
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("train_dir", type=Path)
    ap.add_argument("test_dir", type=Path)
    ap.add_argument("out_dir", type=Path)
    ap.add_argument("--algorithms", default="po,wiberg")
    ap.add_argument("--diagonal", type=float, default=150.0)
    ap.add_argument("--features", default="no_op", choices=sorted(FEATURES))
    ap.add_argument("--max-iters", type=int, default=20, help="iterations per scale")
    args = ap.parse_args()

    train = load(args.train_dir)
    test = load(args.test_dir)
    t0 = time.perf_counter()
    aam = HolisticAAM(
        train,
        group="PTS",
        holistic_features=FEATURES[args.features],
        diagonal=args.diagonal,
        scales=(0.5, 1.0),
        verbose=False,
    )
    train_s = time.perf_counter() - t0
    report = {
        "menpo": menpo.__version__,
        "menpofit": menpofit.__version__,
        "numpy": np.__version__,
        "python": platform.python_version(),
        "settings": {
            "model": "HolisticAAM",
            "features": args.features,
            "diagonal": args.diagonal,
            "scales": [0.5, 1.0],
            "max_iters_per_scale": args.max_iters,
            "n_shape": "all",
            "n_appearance": "all",
        },
        "n_train": len(train),
        "n_test": len(test),
        "train_seconds": round(train_s, 2),
        "algorithms": {},
    }
    for name in args.algorithms.split(","):
        fitter = LucasKanadeAAMFitter(aam, lk_algorithm_cls=ALGORITHMS[name])
        out = args.out_dir / name
        out.mkdir(parents=True, exist_ok=True)
        ms = {}
        for img in test:
            start = img.landmarks["PTS"]
            t1 = time.perf_counter()
            result = fitter.fit_from_shape(img, start, max_iters=args.max_iters)
            ms[img.path.stem] = 1e3 * (time.perf_counter() - t1)
            mio.export_landmark_file(
                result.final_shape, out / f"{img.path.stem}.pts", overwrite=True
            )
        report["algorithms"][name] = {"ms": ms}
        print(f"{name}: {len(test)} fits, median {np.median(list(ms.values())):.0f} ms", flush=True)
    (args.out_dir / "menpofit.json").write_text(json.dumps(report, indent=1))


if __name__ == "__main__":
    main()
