"""Where the lips' inner edges are in an export, against the drawn shape and dlib's reading.

Issue 8 asks the mouth's opening, read by dlib's 68-point landmarker on the export, to move
1.5 times the source's at gain 1.5. When it does not, either the render does not draw the
lips where the manipulated shape puts them, or dlib reads a correct render differently
from the source. This tells the two apart on the frames not used for training, for the
three upper/lower pairs of inner-lip points (61/67, 62/66, 63/65), on the source (the
tracked shape) and on an export (the shape drawn, rebuilt from its ``.params.csv``):

* **the lip's edge found in the image** near each inner-lip point: along the line across
  the mouth through the upper and the lower inner-lip point, the strongest change of the
  grey level (Gaussian-smoothed at 1 px) within ``EDGE_WINDOW`` of the lip's thickness
  (outer to inner lip point) either side of the point; its signed offset from the point
  (px, positive into the mouth). A render that draws the lips where the shape says gives
  the export the offsets the source has about its tracked shape;
* **dlib's point** on the same line: its offset from the shape's point (px, positive into
  the mouth), on the source and on the export;
* **the same opening on the jaw alone** (``--jaw-only``): each unseen frame rendered (the
  CPU oracle, no appearance change) with the drawn opening's increase (middle pair) put on
  the lower lip and the chin only, everything above them where the source has it (so the
  upper lip and teeth are the source's own pixels), and dlib's opening on that: whether
  dlib reads a wider mouth the same when only the jaw moves;
* **the upper teeth's lower edge**, where the upper teeth show (whiteness, the least of R,
  G, B, rising into the mouth at the upper lip's edge): the strongest fall of the
  whiteness below the upper lip's edge, within the mouth, and dlib's upper point's
  distance from it on the export (near 0 when dlib takes the teeth's lower edge for the
  lip).

Run:  .venv/bin/python bench/lip_edges.py [--clip speaker-b] [--tag f92a051] [--gain 1.5]
      (the export from bench/bench_realism.py: /tmp/realism-cache/<clip>/exports-<tag>/)
"""

from __future__ import annotations

import argparse
import csv
import sys
from pathlib import Path

import cv2
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))

import realdata as R  # noqa: E402
import realism_data as D  # noqa: E402

PAIRS = ((50, 61, 67, 58), (51, 62, 66, 57), (52, 63, 65, 56))
"""(outer upper, inner upper, inner lower, outer lower) lip points, iBUG-68."""

EDGE_WINDOW = 0.6
"""The edge is looked for within this fraction of the lip's thickness of the point."""

STEP = 0.25


def drawn_shapes(model, params_csv: Path, n: int) -> np.ndarray:
    """(n, n_points, 2) the shapes an export drew (NaN where the frame was not tracked)."""
    out = np.full((n, model.template.n_points, 2), np.nan)
    k = model.n_shape_modes
    with open(params_csv, newline="", encoding="utf-8") as f:
        rows = csv.reader(f)
        next(rows)
        for row in rows:
            i, tracked = int(row[0]), row[1] == "1"
            if not tracked or i >= n:
                continue
            v = np.array([float(x) for x in row[2:]])
            out[i] = model.shape_instance(v[4 : 4 + k], v[:4])
    return out


def profile(grey: np.ndarray, p: np.ndarray, d: np.ndarray, s: np.ndarray) -> np.ndarray:
    xy = (p[None] + s[:, None] * d[None]).astype(np.float32).reshape(1, -1, 2)
    v = cv2.remap(grey, xy, None, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
    return v.reshape(-1).astype(np.float64)


def measure_frame(rgb: np.ndarray, shape: np.ndarray, dlib: np.ndarray) -> dict:
    """Per pair: the upper and lower lip edges' offsets from the shape's points, dlib's
    offsets, the upper teeth's lower edge (NaN without teeth), px, positive into the mouth."""
    grey = cv2.GaussianBlur(cv2.cvtColor(rgb, cv2.COLOR_RGB2GRAY).astype(np.float32), (0, 0), 1)
    white = cv2.GaussianBlur(rgb.min(axis=2).astype(np.float32), (0, 0), 1)
    res = {k: [] for k in ("up_edge", "lo_edge", "up_dlib", "lo_dlib", "teeth_end", "opening")}
    for o_up, u, lo, o_lo in PAIRS:
        U, L = shape[u], shape[lo]
        op = float(np.linalg.norm(L - U))
        d = (L - U) / op if op > 2.0 else np.array([0.0, 1.0])
        res["opening"].append(op)
        for key, P, O, sign in (("up", U, shape[o_up], 1.0), ("lo", L, shape[o_lo], -1.0)):
            dd = sign * d  # into the mouth
            a = EDGE_WINDOW * float(np.linalg.norm(P - O))
            s = np.arange(-a, a + STEP / 2, STEP)
            g = np.abs(np.gradient(profile(grey, P, dd, s), STEP))
            res[f"{key}_edge"].append(float(s[np.argmax(g)]))
            res[f"{key}_dlib"].append(float((dlib[{"up": u, "lo": lo}[key]] - P) @ dd))
        # the upper teeth: whiteness rising into the mouth at the upper lip's edge; their
        # lower end is the strongest fall of whiteness further down, within the mouth
        s = np.arange(0.0, max(op, 1.0), STEP)
        w = profile(white, U, d, s)
        te = np.nan
        if op > 6.0 and w.max() - w.min() > 40.0 and w[: max(2, len(w) // 3)].max() > w.min() + 30:
            gw = np.gradient(w, STEP)
            i0 = int(np.argmax(w[: max(2, len(w) // 2)]))  # the teeth's brightest, upper half
            te = float(s[i0 + int(np.argmin(gw[i0:]))])
        res["teeth_end"].append(te)
    return {k: np.asarray(v) for k, v in res.items()}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--clip", default="speaker-b")
    ap.add_argument("--tag", required=True, help="the exports' tag (exports-<tag>/)")
    ap.add_argument("--gain", type=float, default=1.5)
    ap.add_argument("--render", default="video")
    ap.add_argument(
        "--pictures",
        type=Path,
        default=None,
        help="write 3x crops of the mouth (source | export, dlib's inner-lip points green, "
        "the shape's red) of the frames where dlib reads least of the drawn opening here",
    )
    ap.add_argument("--jaw-only", action="store_true", help="also the jaw-only renders")
    args = ap.parse_args()
    from studio.io.model_file import load_model
    from studio.pipeline.track_csv import read_track_csv

    print(R.machine())
    clip = D.Clip(args.clip)
    model = load_model(clip.model_path)
    track = read_track_csv(clip.track_path)
    ex = clip.dir / f"exports-{args.tag}" / f"{clip.stem}.{args.render}.g{args.gain:g}.mp4"
    frames, lm = D.read_export(ex)
    drawn = drawn_shapes(model, ex.with_suffix(".params.csv"), len(frames))
    t = clip.test
    t = t[
        np.isfinite(track.points[t, 0, 0]) & np.isfinite(drawn[t, 0, 0]) & np.isfinite(lm[t, 0, 0])
    ]
    src = [measure_frame(clip.frames[i], track.points[i], clip.landmarks[i]) for i in t]
    exp = [measure_frame(frames[i], drawn[i], lm[i]) for i in t]

    def stack(ms, key):
        return np.stack([m[key] for m in ms])  # (n_frames, 3)

    print(
        f"{clip.stem}, {len(t)} unseen frames, export {ex.name} (px, + into the mouth; "
        "median [25th, 75th percentile] over frames and the three pairs)"
    )

    def q(x):
        x = x[np.isfinite(x)]
        return f"{np.median(x):+6.2f} [{np.percentile(x, 25):+6.2f}, {np.percentile(x, 75):+6.2f}]"

    for key, name in (
        ("up_edge", "upper lip's edge found - shape's point"),
        ("lo_edge", "lower lip's edge found - shape's point"),
        ("up_dlib", "dlib's upper point - shape's point"),
        ("lo_dlib", "dlib's lower point - shape's point"),
    ):
        print(f"  {name:42s} source {q(stack(src, key))}   export {q(stack(exp, key))}")
    te_s, te_e = stack(src, "teeth_end"), stack(exp, "teeth_end")
    ud_s, ud_e = stack(src, "up_dlib"), stack(exp, "up_dlib")
    has = np.isfinite(te_s) & np.isfinite(te_e)
    print(f"  upper teeth shown (both): {int(has.sum())} of {has.size} pair-frames")
    if has.any():
        print(
            f"  upper teeth's lower end - shape's upper point: source {q(te_s[has])}, "
            f"export {q(te_e[has])}"
        )
        dt = np.abs(te_e[has] - te_s[has])
        print(
            f"  the same frame and pair, export - source: mean abs {dt.mean():.2f} px, 90th "
            f"pct {np.percentile(dt, 90):.2f} px"
        )
        print(
            f"  dlib's upper point - the teeth's lower end: source {q(ud_s[has] - te_s[has])}, "
            f"export {q(ud_e[has] - te_e[has])}"
        )
    # the openings: shape, lip edges found, dlib (middle pair), std ratio export / source
    mid = 1
    op_s = stack(src, "opening")[:, mid]
    op_e = stack(exp, "opening")[:, mid]
    ed_s = op_s - stack(src, "up_edge")[:, mid] - stack(src, "lo_edge")[:, mid]
    ed_e = op_e - stack(exp, "up_edge")[:, mid] - stack(exp, "lo_edge")[:, mid]
    dl_s = R.mouth_opening(clip.landmarks[t])
    dl_e = R.mouth_opening(lm[t])
    print("  opening std ratio export / source (62-66):")
    print(f"    the shapes (drawn / tracked)          {R.std_ratio(op_e, op_s):.3f}")
    print(f"    the lip edges found                   {R.std_ratio(ed_e, ed_s):.3f}")
    print(f"    dlib                                  {R.std_ratio(dl_e, dl_s):.3f}")
    worst = np.argsort(dl_e / op_e)[:6]
    print("  frames where dlib reads least of the drawn opening (frame: drawn, edges, dlib px):")
    for j in worst:
        print(
            f"    {t[j]}: {op_e[j]:.1f}, {ed_e[j]:.1f}, {dl_e[j]:.1f} "
            f"(source {op_s[j]:.1f}, {ed_s[j]:.1f}, {dl_s[j]:.1f})"
        )
    drawn_ratio = R.std_ratio(op_e, dl_s)
    print(f"    the shapes drawn / dlib on the source      {drawn_ratio:.3f}")
    print("  the upper lip, px (y, down; median over the unseen frames):")
    for name, a, b in (
        (
            "inner upper lip 62 - nose 33",
            track.points[t, 62, 1] - track.points[t, 33, 1],
            drawn[t, 62, 1] - drawn[t, 33, 1],
        ),
        (
            "its thickness 62 - 51",
            track.points[t, 62, 1] - track.points[t, 51, 1],
            drawn[t, 62, 1] - drawn[t, 51, 1],
        ),
    ):
        wide = op_s > np.percentile(op_s, 75)
        print(
            f"    {name:30s} std tracked {np.std(a):.2f}, drawn {np.std(b):.2f}; on the "
            f"widest quarter: tracked {np.median(a[wide]):.2f}, drawn {np.median(b[wide]):.2f}"
        )
    if args.jaw_only:
        jaw = jaw_only_openings(clip, model, track, drawn, t)
        ok = np.isfinite(jaw)
        print(
            f"  the same openings on the jaw alone ({int(ok.sum())} frames): dlib's std ratio "
            f"{R.std_ratio(jaw[ok], dl_s[ok]):.3f} against the source's dlib (the drawn "
            f"opening {R.std_ratio(op_e[ok], dl_s[ok]):.3f}; dlib on the export "
            f"{R.std_ratio(dl_e[ok], dl_s[ok]):.3f})"
        )
    if args.pictures is not None:
        args.pictures.mkdir(parents=True, exist_ok=True)
        for j in worst[:4]:
            i = int(t[j])
            pic = mouth_pair(
                clip.frames[i], frames[i], (track.points[i], clip.landmarks[i]), (drawn[i], lm[i])
            )
            out = args.pictures / f"{clip.stem}.lips.{i}.png"
            cv2.imwrite(str(out), cv2.cvtColor(pic, cv2.COLOR_RGB2BGR))
            print(f"  {out}")


LOWER_FACE = [5, 6, 7, 8, 9, 10, 11, 55, 56, 57, 58, 59, 65, 66, 67]
"""The chin and the lower lip (iBUG-68): what the jaw moves."""


def jaw_only_openings(clip, model, track, drawn, frames) -> np.ndarray:
    """(len(frames),) dlib's opening (62-66) on renders of the source with each frame's drawn
    opening increase (62-66) put on the jaw alone (NaN where dlib finds no face)."""
    from studio.core.render_video import RingMesh, change_for, render_video
    from studio.core.texture import Texturer
    from studio.pipeline.autolandmark import detect_landmarks

    ring = RingMesh(model)
    k = model.n_appearance_modes
    delta, _ = change_for(model, Texturer(model))(np.zeros(k), np.zeros(k), False)
    out = np.full(len(frames), np.nan)
    for j, i in enumerate(frames):
        src = track.points[i]
        dst = src.copy()
        dst[LOWER_FACE] += (drawn[i][66] - drawn[i][62]) - (src[66] - src[62])
        img = render_video(clip.frames[i], ring.frame(src, dst, clip.frames[i]), delta)
        lm = detect_landmarks(img, min_size=80)
        if lm:
            out[j] = float(np.linalg.norm(lm[0][62] - lm[0][66]))
    return out


def mouth_pair(src, exp, src_pts, exp_pts, scale: int = 3) -> np.ndarray:
    """Source and export mouth crops side by side, ``scale`` times (nearest), the inner-lip
    points of the shape (red) and dlib (green) drawn on each."""
    both = np.concatenate([src_pts[0][48:68], exp_pts[0][48:68]])
    x0, y0 = np.floor(both.min(0) - 20).astype(int)
    x1, y1 = np.ceil(both.max(0) + 20).astype(int)
    x0, y0 = max(x0, 0), max(y0, 0)
    tiles = []
    for img, (shape, dl) in ((src, src_pts), (exp, exp_pts)):
        c = cv2.resize(img[y0:y1, x0:x1], None, fx=scale, fy=scale, interpolation=cv2.INTER_NEAREST)
        c = np.ascontiguousarray(c)
        for p, col in ((shape, (255, 0, 0)), (dl, (0, 255, 0))):
            for k in range(60, 68):
                x, y = (p[k] - [x0, y0] + 0.5) * scale - 0.5
                cv2.circle(c, (int(round(x)), int(round(y))), 3, col, -1)
        tiles += [c, np.full((c.shape[0], 6, 3), 255, np.uint8)]
    return np.hstack(tiles[:-1])


if __name__ == "__main__":
    main()
