"""Evaluation: tracking whole real talking-face videos with a 20-frame person model.

Emulates issue 2's acceptance (b) -- a 20-frame model tracks whole real talking-head
videos, head turns included, with mean error <= 3% of the interocular distance and < 2%
lost frames; a 200 s video <= 3% with < 1% lost, no drift -- on the shared videos, through
the command line:

1. dlib's 68-point predictor labels every frame (the ground truth, bench/eval_common.py);
2. 20 frames spread over the clip (``--train-from first-half``: over its first half only)
   -> TRAIN_DIR (png + .pts) -> ``studio build``;
3. ``studio track VIDEO -m MODEL -o TRACK.csv`` from the face detector (no ``--init``);
4. every frame against dlib, the training frames left out: mean / median / p95 error in %
   of the interocular distance (dlib's eye centres), % lost frames (no fit reported), %
   "off" frames (reported but > 10% off), drift (mean error over the last third of the
   video against the first), frames/s (the track's own end-to-end figure: decoding and
   fitting; and the whole command with start-up and model loading);
5. the hard frames: the tenth with the largest head turn (nose-tip offset from the jaw's
   midpoint), the widest mouth opening and the most closed eyes, against the rest.

Long video (``--long CLIP``): the clip played forwards and backwards (ping-pong) into a
temporary video of at least ``--long-seconds`` (200), tracked the same way; error per
20 s stretch shows any drift. ``--strides 2 3`` also tracks videos made of every 2nd / 3rd
frame (2 or 3 times the head speed). ``--menpofit CLIP``: menpofit's project-out fitter
as a tracker on that clip (bench/baselines/menpofit_track.py; it starts from dlib's
landmarks of the first frame, an easier start than the studio's detector).

Run:  .venv/bin/python bench/eval_track.py [--videos ...] [--long speaker-a]
          [--menpofit speaker-a] [--strides 1 2 3] [--studio-src DIR]
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))

from eval_common import (  # noqa: E402
    DEFAULT_WORKDIR,
    MENPO_HOWTO,
    MENPO_PYTHON,
    conditions,
    dlib_labels,
    load_line,
    machine_info,
    run,
    spread,
    studio_command,
    videos,
    write_png,
    write_pts,
)

OFF = 10.0  # % of the interocular distance: a reported fit this far off is wrong
BASELINE = Path(__file__).resolve().parent / "baselines" / "menpofit_track.py"


# ============================================================================ steps


def build_model(video: Path, labels: np.ndarray, args) -> tuple[Path, np.ndarray]:
    """20 frames with a dlib face, spread over the clip -> TRAIN_DIR -> studio build."""
    from studio.io.video import VideoReader

    found = np.flatnonzero(np.isfinite(labels[:, 0, 0]))
    if args.train_from == "first-half":
        found = found[found < len(labels) // 2]
    train = spread(found, args.n_train)
    base = args.workdir / "track" / video.stem
    tdir = base / "train"
    tdir.mkdir(parents=True, exist_ok=True)
    for p in tdir.iterdir():
        p.unlink()
    with VideoReader(video) as rd:
        for i in train:
            write_png(tdir / f"{video.stem}-{i:05d}.png", rd.read(int(i)))
            write_pts(tdir / f"{video.stem}-{i:05d}.pts", labels[i])
    cmd, env = studio_command(args.studio_src)
    model = base / "model.npz"
    out, _ = run([*cmd, "build", str(tdir), "-o", str(model)], env)
    print("  " + out.strip().splitlines()[0])
    return model, train


def studio_track(video: Path, model: Path, out_csv: Path, args):
    from studio.pipeline.track import read_track_csv

    cmd, env = studio_command(args.studio_src)
    _, wall = run([*cmd, "track", str(video), "-m", str(model), "-o", str(out_csv)], env)
    return read_track_csv(out_csv), wall


def evaluate(points, success, labels, exclude) -> dict:
    """Errors of per-frame ``points`` (n, 68, 2; NaN where lost) against ``labels``."""
    n = len(labels)
    io = np.linalg.norm(labels[:, 36:42].mean(1) - labels[:, 42:48].mean(1), axis=1)
    err = np.linalg.norm(points - labels, axis=2).mean(1) / io * 100
    use = np.isfinite(labels[:, 0, 0])
    use[np.asarray(exclude, int)] = False
    e = err[use]
    ok = np.isfinite(e)
    third = max(1, n // 3)
    first = err[:third][use[:third]]
    last = err[-third:][use[-third:]]
    cond = conditions(labels)
    hard = {}
    for name, v, worst in (
        ("head turn", np.abs(cond["yaw"]), "high"),
        ("mouth open", cond["mouth"], "high"),
        ("eyes closed", cond["eyes"], "low"),
    ):
        vv = np.where(use, v, np.nan)
        cut = np.nanpercentile(vv, 90 if worst == "high" else 10)
        sel = (vv >= cut) if worst == "high" else (vv <= cut)
        sel &= use
        hard[name] = (float(np.nanmean(err[sel])), float(np.nanmean(err[use & ~sel])), cut)
    return {
        "n": int(use.sum()),
        "mean": float(np.nanmean(e)),
        "median": float(np.nanmedian(e)),
        "p95": float(np.nanpercentile(e, 95)),
        "max": float(np.nanmax(e)),
        "lost": 100 * float(np.mean(~np.asarray(success, bool))),
        "off": 100 * float(np.mean(e[ok] > OFF)) if ok.any() else float("nan"),
        "first": float(np.nanmean(first)),
        "last": float(np.nanmean(last)),
        "hard": hard,
        "err": err,
    }


def row(name: str, r: dict, fps: str) -> str:
    return (
        f"| {name} | {r['n']} | {r['mean']:.2f} | {r['median']:.2f} | {r['p95']:.2f} | "
        f"{r['max']:.1f} | {r['lost']:.2f} | {r['off']:.2f} | {r['first']:.2f} / "
        f"{r['last']:.2f} | {fps} |"
    )


HEADER = (
    "| video | frames scored | mean % | median % | p95 % | max % | lost % | off % | "
    "drift: first / last third % | frames/s |\n|" + "---|" * 10
)


def hard_table(results: list[tuple[str, dict]]) -> str:
    out = [
        "| video | head turn (top 10%) | mouth open (top 10%) | eyes closed (bottom 10%) |",
        "|---|---|---|---|",
    ]
    for name, r in results:
        cells = [f"{a:.2f} (rest {b:.2f}; {k} {c:.2f})" for k, (a, b, c) in _hard_cells(r)]
        out.append(f"| {name} | " + " | ".join(cells) + " |")
    return "\n".join(out)


def _hard_cells(r):
    labels = {"head turn": "|yaw| >=", "mouth open": "opening >=", "eyes closed": "opening <="}
    return [(labels[k], v) for k, v in r["hard"].items()]


# ============================================================================ derived videos


def derived_video(video: Path, order: np.ndarray, fps: float, path: Path) -> Path:
    """A video of ``video``'s frames in ``order`` (indices) at ``fps`` (H.264, crf 18)."""
    from studio.io.video import VideoReader, VideoWriter

    if path.exists():
        return path
    with VideoReader(video) as rd:
        frames = [rgb for _, _, rgb in rd.frames()]
        w, h = rd.width, rd.height
    with VideoWriter(path, fps, w, h, crf=18, preset="veryfast") as wr:
        for i in order:
            wr.write(frames[int(i)])
    return path


def ping_pong(n: int, min_frames: int) -> np.ndarray:
    cycle = np.r_[np.arange(n), np.arange(n - 2, 0, -1)]
    reps = int(np.ceil(min_frames / len(cycle)))
    return np.tile(cycle, reps)[: max(min_frames, n)]


# ============================================================================ menpofit


def menpofit_track(video: Path, labels, train, args) -> None:
    py = Path(args.menpofit_python)
    if not py.exists():
        print(f"\n(menpofit tracker skipped: {py} does not exist; create it with")
        print(f" {MENPO_HOWTO})")
        return
    base = args.workdir / "track" / video.stem
    init = base / "menpofit-init.pts"
    write_pts(init, labels[0])
    prefix = base / "menpofit-track"
    run([str(py), str(BASELINE), str(base / "train"), str(video), str(init), str(prefix)])
    pts = np.load(prefix.with_suffix(".npy"), allow_pickle=False)
    rep = json.loads(prefix.with_suffix(".json").read_text())
    r = evaluate(pts, np.ones(len(pts), bool), labels, train)
    fps = f"{1e3 / np.median(rep['ms']):.0f} (fit alone, median)"
    print(
        f"\n### menpofit {rep['menpofit']} project-out tracker on {video.stem} "
        f"(iterations {rep['iters']} per scale, from dlib's first-frame landmarks; "
        "no lost-frame test, so lost is 0 by construction)"
    )
    print(HEADER)
    print(row(video.stem + " (menpofit)", r, fps))
    bad = np.flatnonzero(r["err"] > OFF)
    if len(bad):
        print(f"  first frame more than {OFF}% off: {bad[0]} ({100 * len(bad) / len(pts):.0f}%)")


# ============================================================================ main


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--videos", nargs="*", default=[], help="stems (default: all shared videos)")
    ap.add_argument("--n-train", type=int, default=20)
    ap.add_argument(
        "--train-from",
        default="spread",
        choices=["spread", "first-half"],
        help="training frames spread over the whole clip, or over its first half only "
        "(the second half then shows poses and expressions the model has not seen)",
    )
    ap.add_argument("--strides", nargs="*", type=int, default=[1])
    ap.add_argument("--long", nargs="*", default=["speaker-a"], help="clips for the long test")
    ap.add_argument("--long-seconds", type=float, default=200.0)
    ap.add_argument("--menpofit", nargs="*", default=["speaker-a"], help="clips for menpofit")
    ap.add_argument("--menpofit-python", default=str(MENPO_PYTHON))
    ap.add_argument("--workdir", type=Path, default=DEFAULT_WORKDIR)
    ap.add_argument("--studio-src", type=Path, default=None, help="run this checkout's studio")
    args = ap.parse_args()
    args.workdir = args.workdir.resolve()
    args.workdir.mkdir(parents=True, exist_ok=True)
    print(machine_info(args.studio_src))
    print(f"training frames: {args.n_train}, {args.train_from}")
    print(
        "ground truth: dlib's 68-point predictor on every frame (not hand labels); error: mean\n"
        "point-to-point distance / interocular distance (dlib's eye centres); training frames\n"
        f"not scored; lost: frames the tracker reports no face for; off: reported but > {OFF}%"
    )
    from studio.io.video import probe

    results, models = [], {}
    for video in videos(args.videos):
        labels = dlib_labels(video, args.workdir)
        print(f"\n### {video.name}", flush=True)
        model, train = build_model(video, labels, args)
        models[video.stem] = (model, train, labels)
        fps_in = probe(video).fps
        for k in args.strides:
            if k == 1:
                v, lab, excl = video, labels, train
            else:
                order = np.arange(0, len(labels), k)
                v = derived_video(
                    video, order, fps_in / k, args.workdir / "track" / f"{video.stem}-x{k}.mp4"
                )
                lab = labels[order]
                excl = np.flatnonzero(np.isin(order, train))
            csv = args.workdir / "track" / video.stem / f"track-x{k}.csv"
            track, wall = studio_track(v, model, csv, args)
            r = evaluate(track.points, track.success, lab, excl)
            fps = f"{track.meta.get('fps_end_to_end')} ({len(lab) / wall:.0f} whole command)"
            name = video.stem if k == 1 else f"{video.stem}, 1 frame in {k}"
            results.append((name, r, fps, track.meta.get("lost_reasons", {})))
            print(f"  {name}: lost reasons {track.meta.get('lost_reasons', {})}", flush=True)
    if results:
        print("\n### tracking whole videos from the detector\n" + HEADER)
        for name, r, fps, _ in results:
            print(row(name, r, fps))
        print("\nmean error (% IOD) on the hard frames, against the other frames:")
        print(hard_table([(n, r) for n, r, _, _ in results]))

    for stem in args.long:
        if stem not in models:
            video = videos([stem])[0]
            labels = dlib_labels(video, args.workdir)
            models[stem] = (*build_model(video, labels, args), labels)
        model, train, labels = models[stem]
        video = videos([stem])[0]
        fps_in = probe(video).fps
        order = ping_pong(len(labels), int(np.ceil(args.long_seconds * fps_in)))
        long_path = args.workdir / "track" / f"{stem}-pingpong-{len(order)}.mp4"
        secs = len(order) / fps_in
        print(f"\n### long video: {stem} ping-pong, {len(order)} frames ({secs:.0f} s)")
        derived_video(video, order, fps_in, long_path)
        track, wall = studio_track(long_path, model, long_path.with_suffix(".csv"), args)
        lab = labels[order]
        excl = np.flatnonzero(np.isin(order, train))
        r = evaluate(track.points, track.success, lab, excl)
        fps = f"{track.meta.get('fps_end_to_end')} ({len(order) / wall:.0f} whole command)"
        print(HEADER)
        print(row(f"{stem} ping-pong {len(order) / fps_in:.0f} s", r, fps))
        seg = int(round(20 * fps_in))
        scored = np.where(np.isin(np.arange(len(order)), excl), np.nan, r["err"])
        parts = [np.nanmean(scored[s : s + seg]) for s in range(0, len(order), seg)]
        print("  mean error per 20 s: " + " ".join(f"{p:.2f}" for p in parts))
        print(f"  lost reasons {track.meta.get('lost_reasons', {})}")

    for stem in args.menpofit:
        if stem not in models:
            video = videos([stem])[0]
            labels = dlib_labels(video, args.workdir)
            models[stem] = (*build_model(video, labels, args), labels)
        _, train, labels = models[stem]
        menpofit_track(videos([stem])[0], labels, train, args)
    print(f"\n{load_line()}")


if __name__ == "__main__":
    main()
