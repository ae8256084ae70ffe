"""1:1 crops of the mouth in the video-pixel render at several gains (issue 8, point 2).

For one shared clip (its cached model and track, bench/realism_data.py) this renders the
chosen frames exactly as ``studio export --render video --shape-gain G --appearance-gain G``
would (the export's :class:`~studio.pipeline.export.FrameRenderer`, on the CPU oracle) and
writes one PNG row per frame: the source, then the render at each gain, 1:1 crops round the
mouth (``--zoom`` enlarges them by pixel repetition for looking at, never for docs), each
tile under its heading (source, gain 1, ...) and the row labelled on the left (the clip,
the frame, and ``--label``: which code drew it). Without ``--frames`` it takes the
``--widest`` frames whose tracked inner mouth opens most.

Run it once with this checkout and once with ``PYTHONPATH=/tmp/<you>/old`` (a ``git
archive`` of the commit before) to get a before / after pair; bench/make_fill_crop.py
stacks rows into one picture.

docs/images/mouth-crop.png (rows: speaker-b frames 73 and 76, speaker-e frames 163 and
122, each before / after; before = commit fe5faf8, the upper teeth carried up with a raised
upper lip; after = 5bf6359, held to the skull, the lip uncovering more of their crown):

    PYTHONPATH=/tmp/oldfe5 .venv/bin/python bench/mouth_crop.py --clip speaker-b \
        --frames 73,76 --label "before fe5faf8" --out B   (and --clip speaker-e --frames 163,122)
    .venv/bin/python bench/mouth_crop.py ... --label after --out A   (this checkout)
    .venv/bin/python bench/make_fill_crop.py docs/images/mouth-crop.png \
        B/speaker-b.mouth.f73.png A/speaker-b.mouth.f73.png B/...f76.png A/...f76.png \
        B/speaker-e.mouth.f163.png A/speaker-e.mouth.f163.png B/...f122.png A/...f122.png

(Its version before, of the fifth session: speaker-e 163 and 122 and speaker-b 73 before and
after 7a78d66's gap reflecting the interior down to the lower teeth; in git history.)

docs/images/mouth-crop-a.png (speaker-a frame 94, speaker-d frame 165; before = 67e4e03,
the appearance change stopping at the strips' edge: the inner-lip polygon as a white
outline at gain 2 on speaker-a), the same way with ``--label "before 67e4e03"``.

Run:  .venv/bin/python bench/mouth_crop.py --clip speaker-e --out /tmp/D/crops/after \\
          [--gains 1,1.5,2] [--frames 60,61] [--widest 3] [--zoom 2] [--label after]
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import cv2
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))

import realdata as R  # noqa: E402

MOUTH = slice(48, 68)
INNER = ((61, 67), (62, 66), (63, 65))


def opening(points: np.ndarray) -> float:
    """The tracked inner mouth's opening (px): the mean of the three upper/lower pairs."""
    return float(np.mean([np.linalg.norm(points[b] - points[a]) for a, b in INNER]))


def crop(img: np.ndarray, centre: np.ndarray, size: tuple[int, int]) -> np.ndarray:
    w, h = size
    x0 = int(np.clip(round(centre[0] - w / 2), 0, img.shape[1] - w))
    y0 = int(np.clip(round(centre[1] - h / 2), 0, img.shape[0] - h))
    return img[y0 : y0 + h, x0 : x0 + w]


HEADING = 16
"""Height (px) of the white strip above the tiles with their headings."""

LABEL_WIDTH = 112
"""Width (px) of the white strip left of the tiles with the row's label."""


def _text(img: np.ndarray, text: str, org: tuple[int, int]) -> None:
    cv2.putText(img, text, org, cv2.FONT_HERSHEY_SIMPLEX, 0.4, (0, 0, 0), 1, cv2.LINE_AA)


def labelled(tiles: list[np.ndarray], headings: list[str], label: list[str]) -> np.ndarray:
    """One row: the tiles side by side (2 px white between), each under its heading, with
    the row's label (one line per string) in a white strip on the left. (h, w, 3) uint8."""
    h = max(t.shape[0] for t in tiles)
    w = LABEL_WIDTH + sum(t.shape[1] for t in tiles) + 2 * (len(tiles) - 1)
    row = np.full((HEADING + h, w, 3), 255, np.uint8)
    x = LABEL_WIDTH
    for t, head in zip(tiles, headings):
        row[HEADING : HEADING + t.shape[0], x : x + t.shape[1]] = t
        _text(row, head, (x + 2, HEADING - 4))
        x += t.shape[1] + 2
    for k, line in enumerate(label):
        _text(row, line, (4, HEADING + 12 + 15 * k))
    return row


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--clip", default="speaker-e")
    ap.add_argument("--cache", type=Path, default=Path("/tmp/realism-cache-B"))
    ap.add_argument("--out", type=Path, required=True, help="folder for the PNG rows")
    ap.add_argument("--gains", default="1,1.5,2")
    ap.add_argument("--frames", default=None, help="frame indices, comma-separated")
    ap.add_argument("--widest", type=int, default=3)
    ap.add_argument("--zoom", type=int, default=1)
    ap.add_argument("--size", type=float, default=0.5, help="crop width, of the face size")
    ap.add_argument(
        "--label", default="", help="the row's last label line (e.g. 'before 7a78d66', 'after')"
    )
    args = ap.parse_args()
    import studio
    from studio.io.model_file import load_model
    from studio.io.video import VideoReader
    from studio.pipeline import export as E
    from studio.pipeline.track import read_track_csv

    print(R.machine())
    print(f"studio from {Path(studio.__file__).parent}")
    d = args.cache / args.clip
    model = load_model(d / f"{args.clip}.default.model.npz")
    pts = np.asarray(read_track_csv(d / f"{args.clip}.default.track.csv").points, np.float64)
    ok = np.all(np.isfinite(pts.reshape(len(pts), -1)), axis=1)
    if args.frames:
        idx = [int(v) for v in args.frames.split(",")]
    else:
        op = np.array([opening(p) if k else -1.0 for p, k in zip(pts, ok)])
        idx = sorted(int(i) for i in np.argsort(-op)[: args.widest])
    gains = [float(v) for v in args.gains.split(",")]
    ref = E.track_reference(model, pts, ok)
    args.out.mkdir(parents=True, exist_ok=True)
    with VideoReader(R.VIDEO_DIR / f"{args.clip}.mp4") as rd:
        size, rate = (rd.width, rd.height), float(rd.rate)
        frames = {i: rd.read(i) for i in idx}
    renderers = {
        g: E.FrameRenderer(
            model,
            E.ExportSettings(manipulation={"shape_gain": g, "appearance_gain": g}),
            size=size,
            renderer="cpu",
            fps=rate,
            reference=ref,
        )
        for g in gains
    }
    for i in idx:
        fs = R.face_size(pts[i])
        c = pts[i][MOUTH].mean(0)
        box = (int(args.size * fs) // 2 * 2, int(0.6 * args.size * fs) // 2 * 2)
        tiles = [crop(frames[i], c, box)]
        for g in gains:
            out = renderers[g].render(i, frames[i], pts[i])
            tiles.append(crop(np.asarray(out.image), c, box))
        if args.zoom > 1:
            tiles = [np.repeat(np.repeat(t, args.zoom, 0), args.zoom, 1) for t in tiles]
        heads = ["source"] + [f"gain {g:g}" for g in gains]
        label = [args.clip, f"frame {i}"] + ([args.label] if args.label else [])
        row = labelled(tiles, heads, label)
        path = args.out / f"{args.clip}.mouth.f{i}.png"
        cv2.imwrite(str(path), cv2.cvtColor(row, cv2.COLOR_RGB2BGR))
        print(f"frame {i}: tracked opening {opening(pts[i]):.1f} px -> {path}")
    for fr in renderers.values():
        fr.close()


if __name__ == "__main__":
    main()
