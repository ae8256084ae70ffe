"""The before/after strip of docs/images: source / gain 1 / gain 1.5 / gain 0.25 / mapped.

Reads the exports that bench_quality.py left in its work folder (two configurations, e.g.
``--before defaults-at-an-old-commit --after recommended``) and writes one small JPEG: for a
few unseen frames of the source speaker, a "before" row and an "after" row, each cell the
face cropped and downscaled. Only this downscaled strip goes into the repository (the
shared videos are third-party footage).

Run:  .venv/bin/python bench/make_rendering_strip.py --before base --after recommended
      [--before-map PATH] [--frames 95,150] [-o docs/images/rendering-before-after.jpg]
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import cv2
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))

import realdata as R  # noqa: E402

GAINS = ("1", "1.5", "0.25")
LABELS = ("source (unseen)", "gain 1", "gain 1.5", "gain 0.25", "A mapped onto B")


def crop_face(img: np.ndarray, pts: np.ndarray, size: int, margin: float = 0.12) -> np.ndarray:
    """A square crop round the landmarks (plus ``margin`` of their extent), ``size`` px."""
    lo, hi = np.nanmin(pts, 0), np.nanmax(pts, 0)
    c, s = (lo + hi) / 2, float((hi - lo).max()) * (1 + 2 * margin)
    m = np.array(
        [[size / s, 0, size / 2 - c[0] * size / s], [0, size / s, size / 2 - c[1] * size / s]]
    )
    return cv2.warpAffine(
        img, m, (size, size), flags=cv2.INTER_AREA, borderMode=cv2.BORDER_REPLICATE
    )


def band(width: int, texts: list[tuple[int, str]], height: int = 18) -> np.ndarray:
    """A white band with black text at the given x positions."""
    out = np.full((height, width, 3), 255, np.uint8)
    for x, text in texts:
        cv2.putText(
            out, text, (x + 4, height - 5), cv2.FONT_HERSHEY_SIMPLEX, 0.4, (0, 0, 0), 1, cv2.LINE_AA
        )
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--source", default="speaker-a")
    ap.add_argument("--target", default="speaker-b")
    ap.add_argument("--before", required=True, help="bench_quality tag of the 'before' row")
    ap.add_argument("--after", required=True, help="bench_quality tag of the 'after' row")
    ap.add_argument("--before-map", type=Path, help="the 'before' map export (default: by tag)")
    ap.add_argument("--frames", default="95,150")
    ap.add_argument("--cell", type=int, default=144)
    ap.add_argument("--workdir", type=Path, default=R.WORKDIR)
    ap.add_argument(
        "-o", "--output", type=Path, default=Path("docs/images/rendering-before-after.jpg")
    )
    args = ap.parse_args()
    a, b = args.source, args.target
    d = args.workdir / a
    src, _ = R.read_frames(R.VIDEO_DIR / f"{a}.mp4")
    lm = R.video_landmarks(R.VIDEO_DIR / f"{a}.mp4")
    idx = [int(v) for v in args.frames.split(",")]
    rows = []
    for tag, row_name in ((args.before, "before"), (args.after, "after")):
        outs = {g: R.read_frames(d / f"{a}.{tag}.g{g}.mp4")[0] for g in GAINS}
        mpath = (
            args.before_map
            if row_name == "before" and args.before_map is not None
            else d / f"{a}_on_{b}.{tag}.mp4"
        )
        mapped, _ = R.read_frames(mpath)
        for i in idx:
            cells = [crop_face(src[i], lm[i], args.cell)]
            cells += [crop_face(outs[g][i], lm[i], args.cell) for g in GAINS]
            found = R.dlib_landmarks([mapped[i]])[0]
            where = found if np.isfinite(found).all() else lm[i]
            cells.append(crop_face(mapped[i], where, args.cell, 0.2))
            row = np.concatenate(cells, axis=1)
            rows.append(band(row.shape[1], [(0, f"{row_name} (frame {i})")], 16))
            rows.append(row)
    img = np.concatenate(rows, axis=0)
    head = np.full((20, img.shape[1], 3), 255, np.uint8)
    for k, text in enumerate(LABELS):
        cv2.putText(
            head,
            text,
            (k * args.cell + 4, 14),
            cv2.FONT_HERSHEY_SIMPLEX,
            0.4,
            (0, 0, 0),
            1,
            cv2.LINE_AA,
        )
    img = np.concatenate([head, img], axis=0)
    args.output.parent.mkdir(parents=True, exist_ok=True)
    cv2.imwrite(
        str(args.output), cv2.cvtColor(img, cv2.COLOR_RGB2BGR), [cv2.IMWRITE_JPEG_QUALITY, 85]
    )
    print(f"wrote {args.output} ({img.shape[1]}x{img.shape[0]}), frames {idx}")


if __name__ == "__main__":
    main()
