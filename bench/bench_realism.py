"""Issue 8's acceptance on the shared clips: every figure, PASS/FAIL, video and model render.

Per clip (default: every shared clip; speaker-e is 1080p, speaker-f 720p), with 20
dlib-labelled training frames and every option at its default (``studio build``, ``studio
track``; bench/realism_data.py, cached under /tmp/realism-cache), ``studio export
--render R --shape-gain G --appearance-gain G`` for R in (video, model) and G in (1, 1.5,
0.5), each decoded as a user gets it (H.264, crf 18) and measured on the frames **not** in
the training set:

* **face PSNR** at gain 1 (dB, peak 255, mean over frames) inside the face: the convex hull
  of the source's dlib landmarks, eroded by 2% of the face size. Acceptance >= 36 dB.
* **sharpness ratio**: the energy (mean square) of the fine-detail band, a difference of
  Gaussians at sigma 1 and 2 px of the grey image, inside the same face hull, of the export
  over the source's, summed over the frames. Acceptance >= 0.95 at gain 1, >= 0.85 at 0.5
  and 1.5.
* **mouth opening**: dlib's 68-point landmarker run again on the export; the std of the
  inner-lip distance 62-66 over the clip (mean removed) over the source's. Acceptance
  1.5 +- 0.25 at gain 1.5, 0.5 +- 0.15 at 0.5.
* **map** (``--map speaker-a:speaker-b``): speaker-a's behaviour mapped onto speaker-b's
  model (``--target ... --transfer map``) over speaker-b's own video
  (``--background-video``, ``--background-track``, at speaker-b's neutral frame, a test
  frame with the mouth closed and the head near its median place: speaker-b's clip is
  shorter than speaker-a's); dlib's face-recognition descriptor of every third unseen frame
  against the mean descriptor of each person's own unseen frames: distance to b <= 0.4, to
  a >= 0.6; the mouth opening's correlation with speaker-a's r >= 0.85.

The exports go to /tmp/realism-cache/<clip>/exports-<commit>/ (``<commit>`` names the
checkout's HEAD, with "+" when studio/ has uncommitted changes), so a rerun at the same
commit (or with ``--exports-tag``) reuses them. dlib's landmarks on every export are
cached next to it.

Run:  .venv/bin/python bench/bench_realism.py [--clips speaker-e,speaker-f] [--renders
      video,model] [--map speaker-a:speaker-b|none] [--fresh]
      [--studio-src DIR --exports-tag NAME] (the studio from a git archive of a commit)
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import time
from pathlib import Path

import cv2
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))

import realdata as R  # noqa: E402
import realism_data as D  # noqa: E402

GAINS = (1.0, 1.5, 0.5)
RENDERS = ("video", "model")
CRITERIA = {
    "psnr_g1": (36.0, None),
    "sharp_g1": (0.95, None),
    "sharp_g1.5": (0.85, None),
    "sharp_g0.5": (0.85, None),
    "open_g1.5": (1.25, 1.75),
    "open_g0.5": (0.35, 0.65),
}


def commit_tag() -> str:
    def git(*a):
        return subprocess.run(
            ["git", "-C", str(R.ROOT), *a], capture_output=True, text=True, check=False
        ).stdout.strip()

    head = git("rev-parse", "--short", "HEAD") or "nogit"
    dirty = git("status", "--porcelain", "--", "studio")
    return head + ("+" if dirty else "")


def grey(rgb: np.ndarray) -> np.ndarray:
    return cv2.cvtColor(rgb, cv2.COLOR_RGB2GRAY).astype(np.float32)


def dog_energy(rgb: np.ndarray, mask: np.ndarray) -> float:
    """Mean square of the difference of Gaussians (sigma 1 and 2 px) of the grey image over
    the pixels of ``mask``."""
    g = grey(rgb)
    band = cv2.GaussianBlur(g, (0, 0), 1.0) - cv2.GaussianBlur(g, (0, 0), 2.0)
    return float(np.mean(band[mask] ** 2))


def face_mask(points: np.ndarray, shape: tuple[int, int]) -> np.ndarray:
    return R.polygon_mask(points, shape, R.erosion_px(points), True)


def export_dir(clip: D.Clip, tag: str) -> Path:
    d = clip.dir / f"exports-{tag}"
    d.mkdir(parents=True, exist_ok=True)
    return d


def gain_export(clip: D.Clip, render: str, g: float, tag: str, fresh: bool) -> tuple[Path, float]:
    out = export_dir(clip, tag) / f"{clip.stem}.{render}.g{g:g}.mp4"
    extra = ["--render", render, "--shape-gain", f"{g:g}", "--appearance-gain", f"{g:g}"]
    return out, clip.export(out, extra, fresh)


def measure_clip(clip: D.Clip, render: str, tag: str, fresh: bool) -> dict:
    t = clip.test
    res: dict = {"n_test": int(len(t)), "export_s": {}}
    # how much the source's mouth moves, in interocular distances: below about 1% the
    # opening's std is dlib's jitter and its ratio says nothing about the gains
    lm = clip.landmarks[t]
    iod = np.linalg.norm(lm[:, 36:42].mean(1) - lm[:, 42:48].mean(1), axis=1)
    res["source_opening_std_iod"] = float(np.nanstd(clip.opening[t]) / np.nanmean(iod))
    src_energy = None
    for g in GAINS:
        path, secs = gain_export(clip, render, g, tag, fresh)
        res["export_s"][f"{g:g}"] = round(secs, 1)
        frames, _ = R.read_frames(path)
        if len(frames) != len(clip.frames):
            raise SystemExit(f"{path}: {len(frames)} frames, the source has {len(clip.frames)}")
        masks = {i: face_mask(clip.landmarks[i], frames[i].shape[:2]) for i in t}
        if src_energy is None:
            src_energy = sum(dog_energy(clip.frames[i], masks[i]) for i in t)
        e = sum(dog_energy(frames[i], masks[i]) for i in t)
        res[f"sharp_g{g:g}"] = e / src_energy
        if g == 1.0:
            ps = np.array([R.psnr(frames[i], clip.frames[i], masks[i]) for i in t])
            res["psnr_g1"] = float(np.mean(ps[np.isfinite(ps)]))
            res["psnr_g1_worst"] = float(np.min(ps))
        del frames
        lm = D.export_landmarks(path)
        op = R.mouth_opening(lm)
        res[f"open_g{g:g}"] = R.std_ratio(op[t], clip.opening[t])
        res[f"open_corr_g{g:g}"] = R.correlation(op[t], clip.opening[t])
        res[f"dlib_found_g{g:g}"] = int(np.sum(np.isfinite(lm[t, 0, 0])))
    return res


def mean_embedding(frames, landmarks, idx) -> np.ndarray:
    return np.mean([R.embedding(frames[i], landmarks[i]) for i in idx[::3]], axis=0)


def measure_map(a: D.Clip, b: D.Clip, render: str, tag: str, fresh: bool) -> dict:
    frame = b.neutral_frame()
    out = export_dir(a, tag) / f"{a.stem}_on_{b.stem}.{render}.mp4"
    secs = a.export(
        out,
        [
            "--render",
            render,
            "--target",
            str(b.model_path),
            "--transfer",
            "map",
            "--background-video",
            str(b.video),
            "--background-track",
            str(b.track_path),
            "--background-frame",
            str(frame),
        ],
        fresh,
    )
    frames, _ = R.read_frames(out)
    lm = D.export_landmarks(out)
    e_a = mean_embedding(a.frames, a.landmarks, a.test)
    e_b = mean_embedding(b.frames, b.landmarks, b.test)
    ok = np.flatnonzero(np.isfinite(lm[:, 0, 0]))
    t = np.intersect1d(ok, a.test)
    emb = np.stack([R.embedding(frames[i], lm[i]) for i in t[::3]])
    op = R.mouth_opening(lm)
    return {
        "background_frame": frame,
        "export_s": round(secs, 1),
        "frames_with_face": f"{len(ok)} of {len(frames)}",
        "dist_b": float(np.linalg.norm(emb - e_b, axis=1).mean()),
        "dist_b_max": float(np.linalg.norm(emb - e_b, axis=1).max()),
        "dist_a": float(np.linalg.norm(emb - e_a, axis=1).mean()),
        "dist_a_min": float(np.linalg.norm(emb - e_a, axis=1).min()),
        "a_vs_b": float(np.linalg.norm(e_a - e_b)),
        "open_corr": R.correlation(op[a.test], a.opening[a.test]),
        "open_ratio": R.std_ratio(op[a.test], a.opening[a.test]),
    }


def verdict(value: float, lo: float | None, hi: float | None) -> str:
    ok = np.isfinite(value) and (lo is None or value >= lo) and (hi is None or value <= hi)
    return "PASS" if ok else "FAIL"


def band(lo, hi) -> str:
    if hi is None:
        return f">= {lo:g}"
    return f"{(lo + hi) / 2:g} +- {(hi - lo) / 2:g}"


def report(summary: dict, renders: list[str]) -> list[str]:
    names = {
        "psnr_g1": "face PSNR at gain 1 (dB)",
        "sharp_g1": "sharpness ratio at gain 1",
        "sharp_g1.5": "sharpness ratio at gain 1.5",
        "sharp_g0.5": "sharpness ratio at gain 0.5",
        "open_g1.5": "mouth-opening std ratio at 1.5",
        "open_g0.5": "mouth-opening std ratio at 0.5",
    }
    head = f"  {'clip':10s} {'criterion':32s} {'wanted':12s}" + "".join(
        f" {r:>14s}" for r in renders
    )
    lines = [head]
    for clip, per in summary.items():
        if clip.startswith("map "):
            continue
        for key, (lo, hi) in CRITERIA.items():
            row = f"  {clip:10s} {names[key]:32s} {band(lo, hi):12s}"
            for r in renders:
                v = per.get(r, {}).get(key, float("nan"))
                row += f" {verdict(v, lo, hi)} {v:9.3f}"
            lines.append(row)
    for clip, per in summary.items():
        m = next(iter(per.values()), {})
        if not clip.startswith("map ") and m.get("source_opening_std_iod", 1.0) < 0.01:
            lines.append(
                f"  {clip:10s} (the source's mouth hardly moves: opening std "
                f"{100 * m['source_opening_std_iod']:.1f}% of the interocular distance; "
                f"its opening ratios are dlib's jitter)"
            )
    for clip, per in summary.items():
        if not clip.startswith("map "):
            continue
        for key, name, lo, hi in (
            ("dist_b", "descriptor distance to b", None, 0.4),
            ("dist_a", "descriptor distance to a", 0.6, None),
            ("open_corr", "mouth follows a's (r)", 0.85, None),
        ):
            wanted = f"<= {hi:g}" if lo is None else f">= {lo:g}"
            row = f"  {clip[4:]:10s} {name:32s} {wanted:12s}"
            for r in renders:
                v = per.get(r, {}).get(key, float("nan"))
                ok = np.isfinite(v) and (v <= hi if lo is None else v >= lo)
                row += f" {'PASS' if ok else 'FAIL'} {v:9.3f}"
            lines.append(row)
    return lines


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--clips", default=",".join(D.ALL_CLIPS))
    ap.add_argument("--renders", default=",".join(RENDERS))
    ap.add_argument("--map", default="speaker-a:speaker-b", help="SOURCE:TARGET, or none")
    ap.add_argument("--fresh", action="store_true", help="rebuild models, tracks, exports")
    ap.add_argument(
        "--exports-tag",
        default=None,
        help="reuse the exports made under this tag (default: the checkout's commit)",
    )
    ap.add_argument(
        "--studio-src",
        type=Path,
        default=None,
        help="run the studio commands from the package in DIR (e.g. a git archive of a "
        "commit: other work in this tree may be half done); needs --exports-tag",
    )
    args = ap.parse_args()
    if args.studio_src is not None and args.exports_tag is None:
        raise SystemExit("--studio-src needs --exports-tag (the exports' name)")
    D.use_studio_src(args.studio_src)
    if not R.VIDEO_DIR.is_dir():
        raise SystemExit(f"no shared videos at {R.VIDEO_DIR}")
    print(R.machine())
    tag = args.exports_tag or commit_tag()
    renders = args.renders.split(",")
    src = f" (the package from {args.studio_src})" if args.studio_src is not None else ""
    print(f"studio at {tag}{src}; exports under {D.WORKDIR}/<clip>/exports-{tag}/")
    summary: dict = {}
    clips: dict[str, D.Clip] = {}
    t0 = time.perf_counter()
    pair = [] if args.map == "none" else args.map.split(":")
    for stem in args.clips.split(","):
        clip = D.Clip(stem).prepare(fresh=args.fresh)
        clips[stem] = clip
        h, w = clip.frames[0].shape[:2]
        per = {}
        for r in renders:
            per[r] = measure_clip(clip, r, tag, args.fresh)
            m = per[r]
            print(
                f"{stem} ({w}x{h}, {m['n_test']} unseen frames) --render {r}: PSNR "
                f"{m['psnr_g1']:.2f} dB (worst {m['psnr_g1_worst']:.2f}); sharpness "
                f"{m['sharp_g1']:.3f} / {m['sharp_g1.5']:.3f} / {m['sharp_g0.5']:.3f} at "
                f"1 / 1.5 / 0.5; opening ratio {m['open_g1']:.3f} / {m['open_g1.5']:.3f} / "
                f"{m['open_g0.5']:.3f} (corr {m['open_corr_g1']:.3f} / "
                f"{m['open_corr_g1.5']:.3f} / {m['open_corr_g0.5']:.3f}); exports "
                f"{m['export_s']} s",
                flush=True,
            )
        summary[stem] = per
        if stem not in pair:
            del clip.frames  # the decoded clip is large; the map needs only its pair
            clips.pop(stem)
    if pair:
        a, b = pair
        ca = clips.get(a) or D.Clip(a).prepare()
        cb = clips.get(b) or D.Clip(b).prepare()
        per = {}
        for r in renders:
            per[r] = m = measure_map(ca, cb, r, tag, args.fresh)
            print(
                f"{a} mapped onto {b} (frame {m['background_frame']}) --render {r}: distance "
                f"to {b} {m['dist_b']:.3f} (max {m['dist_b_max']:.3f}), to {a} "
                f"{m['dist_a']:.3f} (min {m['dist_a_min']:.3f}; {a} vs {b} themselves "
                f"{m['a_vs_b']:.3f}); mouth corr with {a} {m['open_corr']:.3f} (std ratio "
                f"{m['open_ratio']:.2f}); dlib found the face in {m['frames_with_face']}",
                flush=True,
            )
        summary[f"map {a}:{b}"] = per
    path = D.WORKDIR / f"realism.{tag}.json"
    if path.exists():  # runs of the same tag on other clips add to it
        summary = {**json.loads(path.read_text(encoding="utf-8")), **summary}
    R.write_json(path, summary)
    print(f"\nissue 8 acceptance ({time.perf_counter() - t0:.0f} s; figures in {path}):")
    for line in report(summary, renders):
        print(line)
    print("\n" + R.machine().replace("machine:", "machine at the end:"))


if __name__ == "__main__":
    main()
