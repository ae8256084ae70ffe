"""Does the mouth's split (where the upper and lower strips meet) flicker from frame to frame?

For each clip (default: every shared clip; models and tracks from bench/realism_data.py,
cached under /tmp/realism-cache), on every tracked frame whose inner lips are open (the
strips apply; :meth:`studio.core.render_video.MouthStrips.split` returns 0.5 for a mouth
nearly closed), the split's distance below the upper inner lip in canvas pixels,
``f * opening``, is compared with its neighbours. A flicker is a frame whose split jumps
away from the line through its two neighbours and back: the second difference
``|s_i - (s_(i-1) + s_(i+1)) / 2|`` (steady motion of the lips gives ~0). It is printed
in pixels and in units of the opening, next to the same figure for the opening itself
(how much the lips jitter). Where a gain opens the mouth past the frame's, the canvas
between two consecutive splits moves by the whole gap height between those frames, so a
split that jumps by more than a pixel or two shows as teeth or tongue jumping.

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


def splits(clip: D.Clip) -> tuple[np.ndarray, np.ndarray]:
    """(n,) the split below the upper inner lip (canvas px, NaN where the lips are closed
    or the face lost) and (n,) the mean opening (px)."""
    from studio.core.render_video import RingMesh
    from studio.io.model_file import load_model
    from studio.pipeline.track_csv import read_track_csv

    model = load_model(clip.model_path)
    track = read_track_csv(clip.track_path)
    st = RingMesh(model).strips
    n = len(clip.frames)
    s = np.full(n, np.nan)
    o = np.full(n, np.nan)
    for i in range(n):
        p = track.points[i]
        if not np.all(np.isfinite(p)):
            continue
        src = st.uncross(p)
        op = np.maximum(st._opening(src, st.sign), 0.0)
        o[i] = op.mean()
        if st._profile(clip.frames[i], src) is None:  # closed: no split to speak of
            continue
        f = st.split(clip.frames[i], src)
        s[i] = float((f * op).mean())
    return s, o


def second_difference(x: np.ndarray) -> np.ndarray:
    d = np.full(len(x), np.nan)
    d[1:-1] = np.abs(x[1:-1] - 0.5 * (x[:-2] + x[2:]))
    return d


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--clips", default=",".join(D.ALL_CLIPS))
    args = ap.parse_args()
    print(R.machine())
    for stem in args.clips.split(","):
        clip = D.Clip(stem).prepare()
        s, o = splits(clip)
        ds = second_difference(s)
        do = second_difference(o)
        ok = np.isfinite(ds)
        if not ok.any():
            print(f"{stem}: the lips never part: no split")
            continue
        rel = ds[ok] / np.maximum(o[ok], 1e-9)
        big = np.flatnonzero(ok & (ds > 2.0))
        print(
            f"{stem}: {int(ok.sum())} frames with open lips (and open neighbours); split's "
            f"second difference median {np.median(ds[ok]):.2f} px, 95th pct "
            f"{np.percentile(ds[ok], 95):.2f} px, max {np.max(ds[ok]):.2f} px "
            f"({100 * np.percentile(rel, 95):.1f}% / {100 * rel.max():.1f}% of the opening); "
            f"the opening's own: median {np.nanmedian(do[ok]):.2f}, 95th pct "
            f"{np.nanpercentile(do[ok], 95):.2f} px; frames jumping > 2 px: {len(big)} "
            f"{big[:20].tolist()}"
        )
        np.save(D.WORKDIR / stem / "split.npy", np.stack([s, o]))


if __name__ == "__main__":
    main()
