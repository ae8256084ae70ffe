"""Does the mouth's split (where the upper and lower strips meet) flicker from frame to frame?

For each clip (default: every shared clip; models and tracks from bench/realism_data.py,
cached under /tmp/realism-cache), on every tracked frame whose inner lips are open (the
strips apply; :meth:`studio.core.render_video.MouthStrips.split` returns 0.5 for a mouth
nearly closed), the split point of the middle upper/lower pair (62/66 of iBUG-68), ``62 +
f (66 - 62)``, is compared with its neighbours. A flicker is a frame whose split jumps
away from the line through its two neighbours and back: the second difference
``|s_i - (s_(i-1) + s_(i+1)) / 2|`` (px; steady motion gives ~0), of

* the split's fraction ``f`` times the opening (the split moving along the mouth by
  itself, the lips held), and
* the split point relative to the nose tip (point 30), next to the same figure for the
  tracked inner-lip points 62 and 66: a split that moves no more than the lips it lies
  between does not flicker on its own.

Where a gain opens the mouth past the frame's, the canvas between two consecutive splits
moves by the whole gap height between those frames, so a split that jumps by more than a
pixel or two beyond the lips' motion shows as teeth or tongue jumping.

Run:  .venv/bin/python bench/mouth_split_stability.py [--clips speaker-b,speaker-e]
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))

import realdata as R  # noqa: E402
import realism_data as D  # noqa: E402

UPPER, LOWER, NOSE = 62, 66, 30


def splits(clip: D.Clip) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(n,) the split's fraction ``f`` of the middle pair (NaN where the lips are closed or
    the face lost), (n,) its opening (px), (n, 68, 2) the tracked shapes as the strips see
    them (lips that cross moved together)."""
    from studio.core.render_video import RingMesh
    from studio.io.model_file import load_model
    from studio.pipeline.track_csv import read_track_csv

    model = load_model(clip.model_path)
    track = read_track_csv(clip.track_path)
    st = RingMesh(model).strips
    n = len(clip.frames)
    f = np.full(n, np.nan)
    o = np.full(n, np.nan)
    pts = np.full_like(track.points, np.nan)
    for i in range(n):
        p = track.points[i]
        if not np.all(np.isfinite(p)):
            continue
        src = st.uncross(p)
        pts[i] = src
        o[i] = float(np.linalg.norm(src[LOWER] - src[UPPER]))
        if o[i] < 4.0:  # closed: split() has no profile and returns 0.5; no split to speak of
            continue
        f[i] = float(st.split(clip.frames[i], src)[1])
    return f, o, pts


def second_difference(x: np.ndarray) -> np.ndarray:
    """(n,) ``|x_i - (x_(i-1) + x_(i+1)) / 2|`` (the norm for (n, 2) points); NaN at the ends."""
    x = np.asarray(x, np.float64)
    d = np.full(len(x), np.nan)
    r = x[1:-1] - 0.5 * (x[:-2] + x[2:])
    d[1:-1] = np.linalg.norm(r, axis=1) if r.ndim == 2 else np.abs(r)
    return d


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--clips", default=",".join(D.ALL_CLIPS))
    args = ap.parse_args()
    print(R.machine())
    for stem in args.clips.split(","):
        clip = D.Clip(stem).prepare()
        f, o, pts = splits(clip)
        along = second_difference(f) * o  # f's own jumps, in px of this frame's opening
        ok = np.isfinite(along)
        if not ok.any():
            print(f"{stem}: the lips never part: no split")
            continue
        split_pt = pts[:, UPPER] + f[:, None] * (pts[:, LOWER] - pts[:, UPPER])
        nose = pts[:, NOSE]
        rel = {
            "split": second_difference(split_pt - nose),
            "62": second_difference(pts[:, UPPER] - nose),
            "66": second_difference(pts[:, LOWER] - nose),
        }

        def q(x, ok=ok):
            x = x[ok]
            return (
                f"median {np.median(x):.2f}, 95th pct {np.percentile(x, 95):.2f}, max {x.max():.2f}"
            )

        big = np.flatnonzero(ok & (along > 2.0))
        print(f"{stem}: {int(ok.sum())} frames with open lips (and open neighbours), px:")
        print(
            f"  the split along the mouth (f's second difference x opening): {q(along)}; "
            f"frames over 2 px: {len(big)} {big[:20].tolist()}"
        )
        for k, v in rel.items():
            print(f"  {k:5s} relative to the nose tip: {q(v)}")


if __name__ == "__main__":
    main()
