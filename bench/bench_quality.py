"""Rendering and manipulation on real talking faces: issue 3's acceptance, end to end.

For each shared video (../shared/data/video; default speaker-a and speaker-b):

1. label every frame with dlib's 68-point predictor (``studio.pipeline.autolandmark``),
   write 20 evenly spread frames (PNG + .pts) as the training set;
2. ``studio build`` (options from ``--build-args``), ``studio track`` from the detector,
   ``studio export`` with every gain at 1, at 1.5 and at 0.25 (shape and appearance gain);
3. decode each export and measure, on the frames *not* in the training set:

   * PSNR of gain 1 against the source inside the face (convex hull of the source's dlib
     landmarks, eroded by 2% of the face size), mean over frames;
   * dlib on the exports: the std of the inner-lip opening (points 62-66) over the clip,
     mean removed, relative to the source's (acceptance: 1.2-1.9 at gain 1.5, 0.05-0.5 at
     0.25), and the correlation with the source's opening;

4. ``studio export`` of speaker-a's behaviour mapped onto speaker-b's model
   (``--transfer map``) over speaker-b's own neutral frame (``--background-video``), and:
   dlib's face-recognition distance of the result to speaker-b's and to speaker-a's
   embeddings (mean over their non-training frames; acceptance: closer to b and < 0.6) and
   the correlation of the mouth opening with speaker-a's (acceptance >= 0.8).

Every step runs the ``studio`` command the user would run. Work files go to
``--workdir`` (default /tmp/studio-quality); nothing is written into the repository
(bench/make_rendering_strip.py makes the documentation strip from these outputs).

Run:  .venv/bin/python bench/bench_quality.py [--videos speaker-a,speaker-b,speaker-d]
      [--tag NAME] [--build-args "--shape-variance 0.98"] [--export-args "--detail 1"]
      (an argument that is one option alone needs "=": --build-args=--segments)
      [--map-args "--colour-match mean"] [--renderer gl]
"""

from __future__ import annotations

import argparse
import json
import shlex
import subprocess
import sys
import time
from pathlib import Path

import cv2
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))

import realdata as R  # noqa: E402

STUDIO = [sys.executable, "-m", "studio.cli.main"]
GAINS = (1.0, 1.5, 0.25)


def run(cmd: list[str], log: Path) -> float:
    """Run a studio command (its output appended to ``log``); returns the seconds it took."""
    t0 = time.perf_counter()
    with open(log, "a", encoding="utf-8") as f:
        f.write("$ " + shlex.join(cmd) + "\n")
        f.flush()
        r = subprocess.run(cmd, stdout=f, stderr=subprocess.STDOUT, check=False)
    if r.returncode != 0:
        raise SystemExit(f"command failed ({r.returncode}), see {log}: {shlex.join(cmd)}")
    return time.perf_counter() - t0


class Speaker:
    """One shared video, its dlib landmarks, training set, model and track."""

    def __init__(self, stem: str, workdir: Path):
        self.stem = stem
        self.video = R.VIDEO_DIR / f"{stem}.mp4"
        self.dir = workdir / stem
        self.dir.mkdir(parents=True, exist_ok=True)
        self.frames, self.fps = R.read_frames(self.video)
        self.landmarks = R.dlib_landmarks(self.frames, self.dir / "dlib.npy")
        self.train = R.training_frames(self.landmarks)
        found = np.isfinite(self.landmarks[:, 0, 0])
        test = found.copy()
        test[self.train] = False
        self.test = np.flatnonzero(test)
        self.opening = R.mouth_opening(self.landmarks)
        self.log = self.dir / "commands.log"

    def write_training_set(self) -> Path:
        from studio.io.landmarks import write_landmarks

        d = self.dir / "train"
        d.mkdir(exist_ok=True)
        for i in self.train:
            name = f"{self.stem}_{i:04d}"
            cv2.imwrite(str(d / f"{name}.png"), cv2.cvtColor(self.frames[i], cv2.COLOR_RGB2BGR))
            write_landmarks(d / f"{name}.pts", self.landmarks[i])
        return d

    def model_path(self, tag: str) -> Path:
        return self.dir / f"{self.stem}.{tag}.model.npz"

    def build_and_track(self, tag: str, build_args: list[str]) -> dict:
        train = self.write_training_set()
        model = self.model_path(tag)
        track = self.dir / f"{self.stem}.{tag}.track.csv"
        t_build = run(
            [*STUDIO, "build", str(train), "-o", str(model), "--person", self.stem, *build_args],
            self.log,
        )
        t_track = run(
            [*STUDIO, "track", str(self.video), "-m", str(model), "-o", str(track)], self.log
        )
        return {"model": model, "track": track, "build_s": t_build, "track_s": t_track}

    def neutral_frame(self) -> int:
        """A training-free frame with the mouth closed and the head near its median place:
        the target's still for a map (the smallest opening among frames whose face centre
        is within 1.5 median deviations of the median centre)."""
        ok = np.isfinite(self.opening)
        c = np.nanmean(self.landmarks, axis=1)
        d = np.linalg.norm(c - np.nanmedian(c, axis=0), axis=1)
        near = ok & (d <= 1.5 * np.nanmedian(d) + 1e-9)
        cand = np.flatnonzero(near)
        return int(cand[np.argmin(self.opening[cand])])


def export(sp: Speaker, built: dict, out: Path, extra: list[str], renderer: str) -> float:
    return run(
        [
            *STUDIO,
            "export",
            str(sp.video),
            "-m",
            str(built["model"]),
            "--track",
            str(built["track"]),
            "-o",
            str(out),
            "--renderer",
            renderer,
            "-q",
            *extra,
        ],
        sp.log,
    )


def gain_args(g: float) -> list[str]:
    return ["--shape-gain", f"{g:g}", "--appearance-gain", f"{g:g}"]


def measure_gains(sp: Speaker, outputs: dict[float, Path]) -> dict:
    res: dict = {"n_test": int(len(sp.test))}
    for g, path in outputs.items():
        frames, _ = R.read_frames(path)
        lm = R.dlib_landmarks(frames, path.with_suffix(".dlib.npy"))
        op = R.mouth_opening(lm)
        t = sp.test
        r = {
            "opening_std_ratio": R.std_ratio(op[t], sp.opening[t]),
            "opening_corr": R.correlation(op[t], sp.opening[t]),
        }
        if g == 1.0:
            vals = {"face": [], "eyes": [], "mouth": []}
            for i in t:
                masks = R.region_masks(sp.landmarks[i], frames[i].shape[:2])
                for k, m in masks.items():
                    vals[k].append(R.psnr(frames[i], sp.frames[i], m))
            for k, v in vals.items():
                v = np.asarray(v)
                r[f"psnr_{k}"] = float(np.mean(v[np.isfinite(v)]))
            r["psnr_face_min"] = float(np.min(vals["face"]))
        res[f"gain {g:g}"] = r
    return res


def mean_embedding(frames, landmarks, idx) -> np.ndarray:
    return np.mean([R.embedding(frames[i], landmarks[i]) for i in idx[::3]], axis=0)


def measure_map(src: Speaker, tgt: Speaker, path: Path) -> dict:
    frames, _ = R.read_frames(path)
    lm = R.dlib_landmarks(frames, path.with_suffix(".dlib.npy"))
    e_src = mean_embedding(src.frames, src.landmarks, src.test)
    e_tgt = mean_embedding(tgt.frames, tgt.landmarks, tgt.test)
    ok = np.flatnonzero(np.isfinite(lm[:, 0, 0]))
    t = np.intersect1d(ok, src.test)
    emb = np.stack([R.embedding(frames[i], lm[i]) for i in t[::3]])
    d_tgt = np.linalg.norm(emb - e_tgt, axis=1)
    d_src = np.linalg.norm(emb - e_src, axis=1)
    op = R.mouth_opening(lm)
    return {
        "frames_with_face": f"{len(ok)} of {len(frames)}",
        "dist_to_target_mean": float(d_tgt.mean()),
        "dist_to_target_max": float(d_tgt.max()),
        "dist_to_source_mean": float(d_src.mean()),
        "dist_to_source_min": float(d_src.min()),
        "source_vs_target_people": float(np.linalg.norm(e_src - e_tgt)),
        "opening_corr": R.correlation(op[src.test], src.opening[src.test]),
        "opening_std_ratio": R.std_ratio(op[src.test], src.opening[src.test]),
    }


def acceptance(summary: dict) -> list[str]:
    """PASS/FAIL lines for the criteria: (1) face PSNR >= 25 dB at gain 1; (2) opening std
    ratio 1.2-1.9 at gain 1.5 and 0.05-0.5 at 0.25; (3) the map is nearer the target than
    the source and under 0.6, with the opening correlated >= 0.8."""

    def verdict(ok: bool) -> str:
        return "PASS" if ok else "FAIL"

    out = []
    for name, m in summary.items():
        if "gain 1" in m:
            p = m["gain 1"]["psnr_face"]
            r15 = m["gain 1.5"]["opening_std_ratio"]
            r025 = m["gain 0.25"]["opening_std_ratio"]
            out.append(f"{name}: (1) {verdict(p >= 25)} {p:.2f} dB")
            out.append(f"{name}: (2) gain 1.5 {verdict(1.2 <= r15 <= 1.9)} {r15:.2f}")
            out.append(f"{name}: (2) gain 0.25 {verdict(0.05 <= r025 <= 0.5)} {r025:.2f}")
        else:
            d_t, d_s = m["dist_to_target_mean"], m["dist_to_source_mean"]
            c = m["opening_corr"]
            ok = d_t < d_s and d_t < 0.6 and c >= 0.8
            out.append(
                f"{name}: (3) {verdict(ok)} distance to target {d_t:.3f}, to source "
                f"{d_s:.3f}, opening corr {c:.3f}"
            )
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--videos", default="speaker-a,speaker-b,speaker-d")
    ap.add_argument("--map", default="speaker-a:speaker-b", help="SOURCE:TARGET, or none")
    ap.add_argument("--build-args", default="", help="extra options for studio build")
    ap.add_argument("--export-args", default="", help="extra options for the gain exports")
    ap.add_argument("--map-args", default="", help="extra options for the map export")
    ap.add_argument("--renderer", default="gl", choices=("gl", "cpu"))
    ap.add_argument("--tag", default="default", help="name of this configuration's files")
    ap.add_argument("--workdir", type=Path, default=R.WORKDIR)
    ap.add_argument(
        "--video-dir", type=Path, default=R.VIDEO_DIR, help="folder of the <name>.mp4 videos"
    )
    args = ap.parse_args()
    R.VIDEO_DIR = args.video_dir
    if not R.VIDEO_DIR.is_dir():
        raise SystemExit(f"no videos at {R.VIDEO_DIR}")
    print(R.machine())
    build_args = shlex.split(args.build_args)
    export_args = shlex.split(args.export_args)
    print(
        f"configuration {args.tag!r}: studio build [{args.build_args}]; gain exports "
        f"[{args.export_args}]; map export [{args.map_args}]"
    )
    speakers: dict[str, Speaker] = {}
    built: dict[str, dict] = {}
    outputs: dict[str, dict[float, Path]] = {}
    summary: dict = {}
    for stem in args.videos.split(","):
        sp = Speaker(stem, args.workdir)
        speakers[stem] = sp
        b = sp.build_and_track(args.tag, build_args)
        built[stem] = b
        outs = {}
        t_exp = []
        for g in GAINS:
            out = sp.dir / f"{stem}.{args.tag}.g{g:g}.mp4"
            t_exp.append(export(sp, b, out, gain_args(g) + export_args, args.renderer))
            outs[g] = out
        outputs[stem] = outs
        m = measure_gains(sp, outs)
        rec = json.loads(outs[1.0].with_suffix(".json").read_text())
        m["model"] = rec["model"]["n_appearance_modes"]
        summary[stem] = m
        g1 = m["gain 1"]
        print(
            f"\n{stem}: {len(sp.frames)} frames, {len(sp.train)} training, {m['n_test']} unseen "
            f"measured; build {b['build_s']:.1f} s, track {b['track_s']:.1f} s, export "
            f"{np.mean(t_exp):.1f} s each ({rec['renderer']}); {m['model']} appearance modes"
        )
        print(
            f"  (1) gain 1, unseen frames: PSNR face {g1['psnr_face']:.2f} dB (worst frame "
            f"{g1['psnr_face_min']:.2f}), eyes {g1['psnr_eyes']:.2f}, inner mouth "
            f"{g1['psnr_mouth']:.2f}; mouth opening std ratio {g1['opening_std_ratio']:.2f}, "
            f"corr {g1['opening_corr']:.3f}"
        )
        for g in GAINS[1:]:
            r = m[f"gain {g:g}"]
            print(
                f"  (2) gain {g:g}: mouth opening std ratio {r['opening_std_ratio']:.2f}, "
                f"corr with source {r['opening_corr']:.3f}"
            )
    pair = args.map.split(":") if args.map != "none" else []
    if pair and not all(p in speakers for p in pair):
        print(f"\n(3) skipped: --map {args.map} names a video not in --videos")
        pair = []
    if pair:
        a, b = pair
        sa, sb = speakers[a], speakers[b]
        frame = sb.neutral_frame()
        out = sa.dir / f"{a}_on_{b}.{args.tag}.mp4"
        t = run(
            [
                *STUDIO,
                "export",
                str(sa.video),
                "-m",
                str(built[a]["model"]),
                "--track",
                str(built[a]["track"]),
                "--target",
                str(built[b]["model"]),
                "--transfer",
                "map",
                "--background-video",
                str(sb.video),
                "--background-track",
                str(built[b]["track"]),
                "--background-frame",
                str(frame),
                "-o",
                str(out),
                "--renderer",
                args.renderer,
                "-q",
                *shlex.split(args.map_args),
            ],
            sa.log,
        )
        mm = measure_map(sa, sb, out)
        mm["background_frame"] = frame
        summary[f"{a}_on_{b}"] = mm
        print(
            f"\n(3) {a} mapped onto {b}'s model over {b}'s frame {frame} (export {t:.1f} s): "
            f"face-recognition distance to {b} {mm['dist_to_target_mean']:.3f} (max "
            f"{mm['dist_to_target_max']:.3f}), to {a} {mm['dist_to_source_mean']:.3f} (min "
            f"{mm['dist_to_source_min']:.3f}); {a} vs {b} themselves "
            f"{mm['source_vs_target_people']:.3f}; mouth opening corr with {a} "
            f"{mm['opening_corr']:.3f} (std ratio {mm['opening_std_ratio']:.2f}); dlib found "
            f"the face in {mm['frames_with_face']} frames"
        )
        outputs[f"{a}_on_{b}"] = {1.0: out}
    path = args.workdir / f"summary.{args.tag}.json"
    if path.exists():  # runs of the same tag on other videos add to it
        summary = {**json.loads(path.read_text(encoding="utf-8")), **summary}
    R.write_json(path, summary)
    print("\nacceptance (issue 3):")
    for line in acceptance(summary):
        print(f"  {line}")
    print(f"\nsummary: {args.workdir / f'summary.{args.tag}.json'}")
    print(R.machine().replace("machine:", "machine at the end:"))


if __name__ == "__main__":
    main()
