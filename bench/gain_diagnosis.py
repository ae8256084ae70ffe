"""Why a shape gain of 1.5 moves the mouth less than 1.5 times: each candidate with a number.

The measured figure is the std ratio of the inner-lip opening (dlib's points 62-66, mean
removed) of the export over the source's, on the frames not used for training. Between
the two sit four stages, each with its own ratio, and their product is the total:

    source (dlib on the video)          D
    -> tracked shape (the track CSV)    T     T/D: tracking shrinkage (and the shape model)
    -> manipulated shape (drawn)        M     M/T: gain, clamp, fold guard, reference
    -> dlib on the export               E     E/M: the render as dlib reads it

For each clip (default: every shared clip), with 20 dlib-labelled training frames and every
option at its default (bench/realism_data.py builds and tracks through the CLI, cached
under /tmp/realism-cache), this prints

* tracking: the std ratio and correlation of the tracked opening against dlib's on the
  unseen frames; on the labelled frames the tracked shape's mean point distance from its
  label over the interocular distance (the issue asks <= 1.5% on every one);
* the shape model: dlib's own landmarks projected onto the model (what its modes can hold)
  and onto a model keeping every mode (variance 1.0);
* the manipulation at gain 1.5 and 0.5, stage by stage: gain alone (the pose split: the
  similarity is fitted with the mouth points too), + the +-3 sd clamp (frames and modes
  clipped), + the fold guard (frames whose lips it stops), and the same with the gain
  about the clip's neutral face instead of the model mean;
* with ``--exports``: dlib on model-mode exports (``studio export --shape-gain G
  --appearance-gain G``) against the drawn shape, E/M, and the end-to-end E/D.

Run:  .venv/bin/python bench/gain_diagnosis.py [--clips speaker-a,speaker-e] [--exports]
      [--studio-src DIR] (another copy of the package for the CLI, e.g. a git archive)
      [--workdir DIR] (another cache: models and tracks made by this checkout's CLI)
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))

import realdata as R  # noqa: E402
import realism_data as D  # noqa: E402

LIPS = (62, 66)


def opening(points: np.ndarray) -> np.ndarray:
    """(n,) inner-lip distance 62-66 of (n, 68, 2) shapes."""
    p = np.asarray(points)
    return np.linalg.norm(p[:, LIPS[0]] - p[:, LIPS[1]], axis=1)


def ratio(x: np.ndarray, ref: np.ndarray, idx: np.ndarray) -> float:
    return R.std_ratio(x[idx], ref[idx])


def interocular(p: np.ndarray) -> float:
    return float(np.linalg.norm(p[36:42].mean(0) - p[42:48].mean(0)))


def manipulated_shapes(model, track, settings, reference_params=None, stage="all"):
    """(n, 68, 2) image shapes the export draws for ``settings`` (NaN where lost), and per
    frame: modes clipped by the clamp, whether the fold guard acted.

    stage: "gain" (gains only), "clamp" (+ the limits), "all" (+ the fold guard: what
    :func:`studio.core.manipulate.manipulate_frame` does).
    """
    from studio.core import manipulate as M

    st = M.prepare(model, settings)
    m = M.Manipulation.coerce(settings)
    n = len(track.points)
    out = np.full((n, 68, 2), np.nan)
    clipped = np.zeros(n, int)
    guarded = np.zeros(n, bool)
    for i in range(n):
        pts = track.points[i]
        if not np.all(np.isfinite(pts)):
            continue
        p, q = model.shape.project(pts)
        if stage == "all" and reference_params is None:
            p2, _, q2 = M.manipulate_frame(model, p, np.zeros(0), q, m, st)
            raw = M.apply_gains(M.limit_params(p, m.limit_sd), m.shape_gain)
            clipped[i] = int(np.sum(np.abs(raw) > m.limit_sd) + np.sum(np.abs(p) > m.limit_sd))
            lim = M.limit_params(raw, m.limit_sd)
            guarded[i] = not np.allclose(p2, lim)
        else:
            ref = np.zeros_like(p) if reference_params is None else reference_params
            g = ref + m.shape_gain * (M.limit_params(p, m.limit_sd) - ref)
            p2 = p * m.shape_gain if stage == "gain" else g
            if stage != "gain":
                clipped[i] = int(np.sum(np.abs(g) > m.limit_sd) + np.sum(np.abs(p) > m.limit_sd))
                p2 = M.limit_params(p2, m.limit_sd)
            if stage == "all":
                allowed = st.source_guard.problems(model.shape.instance(p))
                p3, t = M.unfold_shape_params(model.shape, p2, st.guard, allowed)
                guarded[i] = t < 1.0
                p2 = p3
            q2 = q
        out[i] = model.shape.instance(p2, q2)
    return out, clipped, guarded


def neutral_params(model, track, frames: np.ndarray) -> np.ndarray:
    """The tracked shape parameters of the clip's most closed-mouth frame among ``frames``
    (the clip's neutral, as the diagnosis defines it)."""
    op = opening(track.points)
    i = frames[np.nanargmin(op[frames])]
    return model.shape.project(track.points[i])[0]


def diagnose(clip: D.Clip, exports: bool, env: dict | None) -> dict:
    from studio.core.manipulate import Manipulation
    from studio.core.shape import build_shape_model
    from studio.io.model_file import load_model
    from studio.pipeline.track import read_track_csv

    model = load_model(clip.model_path)
    track = read_track_csv(clip.track_path)
    t = clip.test
    Dop = clip.opening
    ok = np.isfinite(track.points[:, 0, 0])
    t = t[ok[t]]
    T = opening(track.points)
    res: dict = {"clip": clip.stem, "n_test": int(len(t)), "n_modes": model.n_shape_modes}
    res["T/D"] = ratio(T, Dop, t)
    res["corr T,D"] = R.correlation(T[t], Dop[t])
    # labelled frames
    errs = []
    for i in clip.train:
        if not ok[i]:
            errs.append(np.inf)
            continue
        e = np.linalg.norm(track.points[i] - clip.landmarks[i], axis=1).mean()
        errs.append(e / interocular(clip.landmarks[i]))
    errs = np.asarray(errs)
    res["train err/IOD mean"] = float(np.mean(errs))
    res["train err/IOD max"] = float(np.max(errs))
    res["train within 1.5%"] = f"{int(np.sum(errs <= 0.015))} of {len(errs)}"
    # the same on the test frames (tracked vs dlib)
    et = np.array(
        [
            np.linalg.norm(track.points[i] - clip.landmarks[i], axis=1).mean()
            / interocular(clip.landmarks[i])
            for i in t
        ]
    )
    res["test err/IOD median"] = float(np.median(et))
    res["test err/IOD mean"] = float(np.mean(et))
    res["test err/IOD p90"] = float(np.percentile(et, 90))
    # labelled frames: the tracked opening against the label's
    tr = clip.train[ok[clip.train]]
    res["train T/D opening (mean abs diff px)"] = float(np.mean(np.abs(T[tr] - Dop[tr])))
    # shape model capacity
    rec = np.full_like(clip.landmarks, np.nan)
    for i in t:
        rec[i] = model.shape.reconstruct(clip.landmarks[i])
    res["model(D)/D"] = ratio(opening(rec), Dop, t)
    full = build_shape_model(clip.landmarks[clip.train], size=model.face_size, variance=None)
    rec_full = np.full_like(clip.landmarks, np.nan)
    for i in t:
        rec_full[i] = full.reconstruct(clip.landmarks[i])
    res["fullmodel(D)/D"] = ratio(opening(rec_full), Dop, t)
    res["n_modes full"] = full.n_modes
    # clamp: how far the tracked parameters go
    P = np.stack([model.shape.project(track.points[i])[0] for i in t])
    res["tracked |p| max per mode"] = np.round(np.abs(P).max(0), 2).tolist()
    res["frames with a mode beyond 3 sd (gain 1)"] = int(np.sum(np.any(np.abs(P) > 3, axis=1)))
    ref_n = neutral_params(model, track, t)
    for g in (1.5, 0.5):
        s = Manipulation(shape_gain=g, appearance_gain=g)
        gM, _, _ = manipulated_shapes(model, track, s, stage="gain")
        cM, cl, _ = manipulated_shapes(model, track, s, stage="clamp")
        aM, cl2, gd = manipulated_shapes(model, track, s, stage="all")
        nM, ncl, ngd = manipulated_shapes(model, track, s, reference_params=ref_n, stage="all")
        r = {
            "gain only M/T": ratio(opening(gM), T, t),
            "+clamp M/T": ratio(opening(cM), T, t),
            "frames clipped": int(np.sum(cl[t] > 0)),
            "+fold guard M/T (export today)": ratio(opening(aM), T, t),
            "frames guarded": int(np.sum(gd[t])),
            "about the neutral M/T": ratio(opening(nM), T, t),
            "about the neutral, frames clipped": int(np.sum(ncl[t] > 0)),
            "about the neutral, frames guarded": int(np.sum(ngd[t])),
            "drawn M/D": ratio(opening(aM), Dop, t),
        }
        res[f"gain {g:g}"] = r
    if exports:
        for g in (1.0, 1.5, 0.5):
            out = clip.dir / f"{clip.stem}.{clip.tag}.model.g{g:g}.mp4"
            extra = ["--shape-gain", f"{g:g}", "--appearance-gain", f"{g:g}"]
            run_export(clip, out, extra, env)
            E = R.mouth_opening(D.export_landmarks(out))
            s = Manipulation(shape_gain=g, appearance_gain=g)
            aM, _, _ = manipulated_shapes(model, track, s, stage="all")
            res.setdefault(f"gain {g:g}", {}).update(
                {
                    "E/M (render as dlib reads it)": ratio(E, opening(aM), t),
                    "E/D (end to end)": ratio(E, Dop, t),
                    "corr E,D": R.correlation(E[t], Dop[t]),
                }
            )
    return res


def run_export(clip: D.Clip, out: Path, extra: list[str], env: dict | None) -> None:
    if out.exists():
        return
    import subprocess

    cmd = [
        *D.STUDIO,
        "export",
        str(clip.video),
        "-m",
        str(clip.model_path),
        "--track",
        str(clip.track_path),
        "-o",
        str(out),
        "-q",
        *extra,
    ]
    with open(clip.log, "a", encoding="utf-8") as f:
        f.write("$ " + " ".join(cmd) + "\n")
        f.flush()
        r = subprocess.run(cmd, stdout=f, stderr=subprocess.STDOUT, env=env, cwd="/", check=False)
    if r.returncode:
        raise SystemExit(f"export failed, see {clip.log}")


def show(res: dict) -> None:
    print(f"\n{res['clip']}: {res['n_test']} unseen frames, {res['n_modes']} shape modes")
    for k, v in res.items():
        if k in ("clip", "n_test", "n_modes"):
            continue
        if isinstance(v, dict):
            print(f"  {k}:")
            for k2, v2 in v.items():
                print(f"    {k2:42s} {v2:.3f}" if isinstance(v2, float) else f"    {k2:42s} {v2}")
        else:
            print(f"  {k:44s} {v:.3f}" if isinstance(v, float) else f"  {k:44s} {v}")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--clips", default=",".join(D.ALL_CLIPS))
    ap.add_argument("--exports", action="store_true", help="also measure model-mode exports")
    ap.add_argument("--studio-src", type=Path, default=None)
    ap.add_argument("--tag", default="default")
    ap.add_argument("--build-args", default="")
    ap.add_argument(
        "--workdir",
        type=Path,
        default=D.WORKDIR,
        help="cache folder (models, tracks); dlib's landmarks are copied from the default"
        " cache when it has them",
    )
    args = ap.parse_args()
    D.use_studio_src(args.studio_src)
    env = D.ENV
    print(R.machine())
    import shlex
    import shutil

    allres = []
    for stem in args.clips.split(","):
        labels = args.workdir / stem / "dlib.npy"
        if not labels.exists() and (D.WORKDIR / stem / "dlib.npy").exists():
            labels.parent.mkdir(parents=True, exist_ok=True)
            shutil.copyfile(D.WORKDIR / stem / "dlib.npy", labels)
        clip = D.Clip(stem, workdir=args.workdir, tag=args.tag)
        clip.prepare(shlex.split(args.build_args))
        res = diagnose(clip, args.exports, env)
        show(res)
        allres.append(res)
    R.write_json(args.workdir / f"diagnosis.{args.tag}.json", {r["clip"]: r for r in allres})


if __name__ == "__main__":
    main()
