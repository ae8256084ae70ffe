"""Evaluation: fitting a person-specific model to new images from perturbed starts.

Emulates issue 2's acceptance (a) -- a model of one person trained on 20 hand-labelled
photos fits the others from perturbed starts (5% of face size in translation and in
scale, 5 degrees of rotation) with median error <= 1.4% of face size and <= 3% failures
(error > 8%) -- on frames of the shared talking-face videos, through the command line:

1. dlib's 68-point predictor labels every frame (the ground truth here, see
   bench/eval_common.py);
2. TRAIN_DIR: 20 frames (png + .pts); TEST_DIR: other frames (default 60) with perturbed
   starting .pts (seeded), both written under the work folder (/tmp/studio-eval);
3. ``studio build TRAIN_DIR -o MODEL`` and ``studio fit -m MODEL TEST_DIR -o OUT_DIR`` in
   a subprocess; error = mean point-to-point distance over the face size (mean of the
   ground truth's bounding-box width and height, the 300-W convention); failure: > 8%;
   ms per fit from the CLI's fits.csv (fitting alone, image reading excluded);
4. the same folders through menpofit 0.7.1 (bench/baselines/menpofit_fit.py in its own
   venv): HolisticAAM, project-out and Wiberg inverse compositional fitters.

Schemes: ``68`` (iBUG-68, the shipped template) and ``58`` (iBUG-68 less the inner lips
and two jaw points, written as 58-point .pts, so ``studio build`` makes a Delaunay
template). Splits: ``spread`` (20 training frames evenly over the clip, test frames evenly
over the rest: every test frame has training frames a few frames away) and ``halves``
(training frames from the first half of the clip, test frames from the second: poses and
expressions the model has not seen, closer to photos taken apart).

Run:  .venv/bin/python bench/eval_fit.py [--speakers speaker-a speaker-b speaker-d]
          [--schemes 68 58] [--splits spread halves] [--no-menpofit] [--studio-src DIR]
"""

from __future__ import annotations

import argparse
import csv
import json
import shutil
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))

from eval_common import (  # noqa: E402
    DEFAULT_WORKDIR,
    KEEP_58,
    MENPO_HOWTO,
    MENPO_PYTHON,
    dlib_labels,
    face_size,
    link_or_copy,
    load_line,
    machine_info,
    perturb,
    read_frames,
    read_pts,
    run,
    spread,
    studio_command,
    videos,
    write_png,
    write_pts,
)

BASELINE = Path(__file__).resolve().parent / "baselines" / "menpofit_fit.py"
FAIL = 8.0
MENPOFIT_NAMES = {"po": "menpofit project-out IC", "wiberg": "menpofit Wiberg IC"}


def split_frames(labels: np.ndarray, split: str, n_train: int, n_test: int):
    found = np.flatnonzero(np.isfinite(labels[:, 0, 0]))
    if split == "spread":
        train = spread(found, n_train)
        rest = np.setdiff1d(found, train)
    elif split == "halves":
        half = len(labels) // 2
        train = spread(found[found < half], n_train)
        rest = found[found >= half]
    else:
        raise ValueError(split)
    return train, spread(rest, n_test)


def prepare(video: Path, labels, split, scheme, args) -> tuple[Path, Path, dict]:
    """Write TRAIN_DIR and TEST_DIR (png + .pts) for one video, split and scheme."""
    rng = np.random.default_rng([args.seed, sum(map(ord, video.stem))])
    train, test = split_frames(labels, split, args.n_train, args.n_test)
    starts = {int(i): perturb(labels[i], rng) for i in test}  # 68-point perturbed starts
    keep = np.arange(68) if scheme == "68" else np.asarray(KEEP_58)
    frames_dir = args.workdir / "frames" / video.stem
    missing = [i for i in np.r_[train, test] if not (frames_dir / f"{i:05d}.png").exists()]
    if missing:
        for i, rgb in read_frames(video, missing).items():
            write_png(frames_dir / f"{i:05d}.png", rgb)
    base = args.workdir / "fit" / video.stem / split / scheme
    if base.exists():
        shutil.rmtree(base)
    for folder, idx in (("train", train), ("test", test)):
        for i in idx:
            stem = f"{video.stem}-{i:05d}"
            link_or_copy(frames_dir / f"{i:05d}.png", base / folder / f"{stem}.png")
            pts = labels[i] if folder == "train" else starts[int(i)]
            write_pts(base / folder / f"{stem}.pts", pts[keep])
    truth = {f"{video.stem}-{i:05d}": labels[i][keep] for i in test}
    start = {f"{video.stem}-{i:05d}": starts[int(i)][keep] for i in test}
    return base, truth, {"train": train, "test": test, "start": start}


def errors(out_dir: Path, truth: dict) -> np.ndarray:
    """Per test image: error in % of the ground truth's face size (inf when missing)."""
    e = []
    for stem, gt in truth.items():
        p = out_dir / f"{stem}.pts"
        if not p.exists():
            e.append(np.inf)
            continue
        e.append(100 * np.linalg.norm(read_pts(p) - gt, axis=1).mean() / face_size(gt))
    return np.asarray(e)


def studio_fit(base: Path, args) -> dict:
    cmd, env = studio_command(args.studio_src)
    model = base / "model.npz"
    out = base / "out-studio"
    build_out, build_s = run([*cmd, "build", str(base / "train"), "-o", str(model)], env)
    _, fit_s = run([*cmd, "fit", "-m", str(model), str(base / "test"), "-o", str(out)], env)
    with open(out / "fits.csv", encoding="utf-8") as f:
        ms = [float(r["ms"]) for r in csv.DictReader(f)]
    summary = build_out.strip().splitlines()[0] if build_out.strip() else ""
    return {"out": out, "ms": np.asarray(ms), "build_s": build_s, "summary": summary}


def menpofit_fit(base: Path, args) -> dict | None:
    if args.no_menpofit:
        return None
    py = Path(args.menpofit_python)
    if not py.exists():
        print(
            f"  (menpofit baseline skipped: {py} does not exist; create it with\n   {MENPO_HOWTO})"
        )
        return None
    out = base / "out-menpofit"
    cmd = [str(py), str(BASELINE), str(base / "train"), str(base / "test"), str(out)]
    cmd += ["--algorithms", args.menpofit_algorithms]
    run(cmd)
    return json.loads((out / "menpofit.json").read_text())


def summarise(name: str, e: np.ndarray, ms) -> list:
    fin = e[np.isfinite(e)]
    return [
        name,
        f"{np.median(e):.2f}",
        f"{fin.mean():.2f}" if len(fin) else "-",
        f"{100 * np.mean(e > FAIL):.1f}",
        f"{np.median(ms):.1f}",
        f"{np.percentile(e, 90):.2f}",
        f"{e.max():.1f}",
    ]


HEADER = ["method", "median %", "mean %", "fail %", "ms/fit", "p90 %", "max %"]
WIDTHS = [34, 8, 7, 7, 7, 6, 6]


def table(rows: list[list]) -> str:
    line = "| " + " | ".join(HEADER) + " |\n|" + "|".join("---" for _ in HEADER) + "|\n"
    return line + "".join("| " + " | ".join(str(c) for c in r) + " |\n" for r in rows)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument(
        "--speakers", nargs="*", default=["speaker-a", "speaker-b", "speaker-d", "webcam-c"]
    )
    ap.add_argument("--schemes", nargs="*", default=["68", "58"], choices=["68", "58"])
    ap.add_argument(
        "--splits", nargs="*", default=["spread", "halves"], choices=["spread", "halves"]
    )
    ap.add_argument("--n-train", type=int, default=20)
    ap.add_argument("--n-test", type=int, default=60)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--workdir", type=Path, default=DEFAULT_WORKDIR)
    ap.add_argument("--studio-src", type=Path, default=None, help="run this checkout's studio")
    ap.add_argument("--no-menpofit", action="store_true")
    ap.add_argument("--menpofit-python", default=str(MENPO_PYTHON))
    ap.add_argument("--menpofit-algorithms", default="po,wiberg")
    args = ap.parse_args()
    args.workdir = args.workdir.resolve()
    args.workdir.mkdir(parents=True, exist_ok=True)
    print(machine_info(args.studio_src))
    print(
        "ground truth: dlib's 68-point predictor (face-recognition-models), not hand labels;\n"
        f"starts: 5% of face size translation and scale, 5 degrees rotation (seed {args.seed});"
        f"\nerror: mean point-to-point distance / face size (mean bbox w, h); failure > {FAIL}%"
    )
    pooled: dict[tuple, dict[str, list]] = {}
    for video in videos(args.speakers):
        labels = dlib_labels(video, args.workdir)
        for split in args.splits:
            for scheme in args.schemes:
                base, truth, info = prepare(video, labels, split, scheme, args)
                start_e = np.array(
                    [
                        100 * np.linalg.norm(info["start"][s] - g, axis=1).mean() / face_size(g)
                        for s, g in truth.items()
                    ]
                )
                print(
                    f"\n### {video.stem}, {scheme} points, split '{split}': "
                    f"{len(info['train'])} training frames, {len(truth)} test frames "
                    f"(start error median {np.median(start_e):.2f}%)",
                    flush=True,
                )
                res = studio_fit(base, args)
                print(f"  model: {res['summary']}")
                rows = []
                key = (scheme, split)
                pool = pooled.setdefault(key, {})
                e = errors(res["out"], truth)
                rows.append(summarise("studio fit (project-out IC)", e, res["ms"]))
                pool.setdefault("studio fit (project-out IC)", []).append((e, res["ms"]))
                mf = menpofit_fit(base, args)
                if mf is not None:
                    for alg, d in mf["algorithms"].items():
                        name = {"po": "menpofit project-out IC", "wiberg": "menpofit Wiberg IC"}[
                            alg
                        ]
                        e = errors(base / "out-menpofit" / alg, truth)
                        ms = np.asarray(list(d["ms"].values()))
                        rows.append(summarise(name, e, ms))
                        pool.setdefault(name, []).append((e, ms))
                    print(
                        f"  menpofit {mf['menpofit']} (menpo {mf['menpo']}): trained in "
                        f"{mf['train_seconds']} s; {mf['settings']}"
                    )
                print(table(rows), end="", flush=True)
    print(f"\n### pooled over {', '.join(v.stem for v in videos(args.speakers))}")
    for (scheme, split), methods in pooled.items():
        rows = []
        for name, parts in methods.items():
            e = np.concatenate([p[0] for p in parts])
            ms = np.concatenate([p[1] for p in parts])
            rows.append(summarise(name, e, ms))
        print(f"\n{scheme} points, split '{split}' ({len(e)} fits per method)")
        print(table(rows), end="")
    print(f"\n{load_line()}")


if __name__ == "__main__":
    main()
