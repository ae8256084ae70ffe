"""docs/images/realism-crop.png: a 1:1 crop (no scaling) of speaker-e's 1080p frames.

Columns: the source frame, the model-only render (``--render model``), the video-pixel
render (``--render video``, the default). Rows: a frame not used for training at gain 1;
the same frame at gain 1.5; the unseen frame with the widest mouth at gain 1.5, opened
past anything the source shows (``--shape-gain G --appearance-gain G``, every other
option at its default). Each tile is the same box of the frame (the lower two thirds of
the face with the jaw line, where seams, skin texture and teeth show), copied pixel for
pixel; a label strip above each row is the only thing added.

The exports are bench/bench_realism.py's (run it first); this script only reads them.

Run:  .venv/bin/python bench/make_realism_crop.py [--clip speaker-e] [--tag COMMIT]
      [--model-tag COMMIT]
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import cv2
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))

import realdata as R  # noqa: E402
import realism_data as D  # noqa: E402
from bench_realism import commit_tag  # noqa: E402

OUT = R.ROOT / "docs" / "images" / "realism-crop.png"


def frame_at(video: Path, index: int) -> np.ndarray:
    from studio.io.video import VideoReader

    with VideoReader(video) as rd:
        for i, _, rgb in rd.frames(index, index + 1):
            if i == index:
                return rgb
    raise SystemExit(f"{video}: no frame {index}")


def crop_box(points: np.ndarray, shape: tuple[int, int]) -> tuple[int, int, int, int]:
    """(x0, y0, x1, y1): the face's width plus 8% each side, from the eyes' line to 8% of
    the face height below the chin."""
    lo, hi = points.min(0), points.max(0)
    w, h = hi - lo
    x0 = int(lo[0] - 0.08 * w)
    x1 = int(hi[0] + 0.08 * w)
    y0 = int(points[36:48, 1].mean())
    y1 = int(hi[1] + 0.08 * h)
    H, W = shape
    return max(0, x0), max(0, y0), min(W, x1), min(H, y1)


def label(tile_w: int, text: str) -> np.ndarray:
    strip = np.full((28, tile_w, 3), 255, np.uint8)
    cv2.putText(strip, text, (6, 20), cv2.FONT_HERSHEY_SIMPLEX, 0.6, (0, 0, 0), 1, cv2.LINE_AA)
    return strip


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--clip", default="speaker-e")
    ap.add_argument("--tag", default=None, help="the exports' commit tag (default: HEAD's)")
    ap.add_argument(
        "--model-tag",
        default=None,
        help="the model-mode exports' tag, when they were made at another commit (default: "
        "--tag; the model render is not changed by video-mode work)",
    )
    ap.add_argument("--frame", type=int, default=None, help="the first two rows' frame")
    ap.add_argument("-o", "--output", type=Path, default=OUT)
    args = ap.parse_args()
    tag = args.tag or commit_tag()
    clip = D.Clip(args.clip)
    ex = clip.dir / f"exports-{tag}"
    dirs = {"video": ex, "model": clip.dir / f"exports-{args.model_tag or tag}"}
    paths = {
        (r, g): dirs[r] / f"{clip.stem}.{r}.g{g:g}.mp4"
        for r in ("model", "video")
        for g in (1.0, 1.5)
    }
    missing = [str(p) for p in paths.values() if not p.exists()]
    if missing:
        raise SystemExit("run bench/bench_realism.py first; missing " + ", ".join(missing))
    op = clip.opening
    t = clip.test
    # a typical open mouth (the unseen frame at the 75th percentile of the opening) and the
    # widest
    x = args.frame if args.frame is not None else int(t[np.argsort(op[t])[int(0.75 * len(t))]])
    y = int(t[np.nanargmax(op[t])])
    bx0, by0, bx1, by1 = crop_box(clip.landmarks[x], clip.frames[0].shape[:2])
    # one box for every tile: the union of both frames' boxes
    b2 = crop_box(clip.landmarks[y], clip.frames[0].shape[:2])
    bx0, by0 = min(bx0, b2[0]), min(by0, b2[1])
    bx1, by1 = max(bx1, b2[2]), max(by1, b2[3])
    rows = []
    for idx, g, what in (
        (x, 1.0, f"frame {x}, gain 1"),
        (x, 1.5, f"frame {x}, gain 1.5"),
        (y, 1.5, f"frame {y} (widest mouth), gain 1.5"),
    ):
        tiles = [
            ("source", clip.frames[idx]),
            ("--render model", frame_at(paths[("model", g)], idx)),
            ("--render video", frame_at(paths[("video", g)], idx)),
        ]
        crops = []
        for name, img in tiles:
            c = img[by0:by1, bx0:bx1]
            crops.append(np.vstack([label(c.shape[1], f"{name}: {what}"), c]))
        gap = np.full((crops[0].shape[0], 4, 3), 255, np.uint8)
        rows.append(np.hstack([crops[0], gap, crops[1], gap, crops[2]]))
    sheet = np.vstack([np.vstack([r, np.full((4, r.shape[1], 3), 255, np.uint8)]) for r in rows])
    args.output.parent.mkdir(parents=True, exist_ok=True)
    bgr = cv2.cvtColor(sheet, cv2.COLOR_RGB2BGR)
    if not cv2.imwrite(str(args.output), bgr, [cv2.IMWRITE_PNG_COMPRESSION, 9]):
        raise SystemExit(f"cannot write {args.output}")
    print(
        f"{args.output}: {sheet.shape[1]}x{sheet.shape[0]}, tiles {bx1 - bx0}x{by1 - by0} px "
        f"at 1:1 from ({bx0}, {by0}) of {clip.stem}'s {clip.frames[0].shape[1]}x"
        f"{clip.frames[0].shape[0]} frames {x} and {y}; exports {ex} (model mode: "
        f"{dirs['model']})"
    )


if __name__ == "__main__":
    main()
