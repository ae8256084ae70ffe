"""CPU time of :meth:`studio.core.manipulate.ManipulationPipeline.step` per frame, on every
cached clip's track at several settings, and whether two studios' outputs are the same.

For each clip (model and track from ``--cache``, ``/tmp/realism-cache-B/<clip>/``, as
bench/realism_data.py builds them) every tracked frame's shape parameters and pose
(projected as the export does; appearance zero) are stepped through the pipeline at each
setting of :data:`SETTINGS` (BLAS capped at one thread, as the export and live mode run
it). Printed per clip: the frames, the fraction the fold guard shrinks at gain 1.5, and
the CPU ms per step (process_time) at each setting, with the machine and its load. The
outputs can be saved (``--save out.npz``) and compared with another run's (``--compare``),
exactly: to check that a faster studio manipulates bit for bit as an older one, run the
older with ``PYTHONPATH=<a git archive of that commit>`` and ``--save``, then this one
with ``--compare``.

Usage: ``.venv/bin/python bench/manipulation_step.py [--clips speaker-e,speaker-f]
[--save FILE | --compare FILE]``.
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import numpy as np
from _machine import load_average, print_machine

SETTINGS = (
    {"shape_gain": 1.5},
    {"shape_gain": 2.0},
    {"shape_gain": 3.0},
    {"shape_gain": 0.5},
    {"shape_gain": 2.0, "limit_mode": "training", "gain_reference": "mean"},
    {"shape_gain": 2.0, "joint_limit": True},
)
CLIPS = "speaker-a,speaker-b,speaker-d,speaker-e,speaker-f,webcam-c"


def label(s: dict) -> str:
    return ",".join(f"{k}={v}" for k, v in s.items())


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--clips", default=CLIPS)
    ap.add_argument("--cache", type=Path, default=Path("/tmp/realism-cache-B"))
    ap.add_argument("--save", type=Path, help="write every output to this .npz")
    ap.add_argument("--compare", type=Path, help="compare every output with this .npz")
    args = ap.parse_args()
    import studio
    import studio.core.manipulate as M
    from studio.core.threads import limit_blas_threads
    from studio.io.model_file import load_model
    from studio.pipeline import export as E
    from studio.pipeline.track import read_track_csv

    print_machine(("studio timed", str(Path(studio.__file__).parent)))
    print("settings: " + "; ".join(f"[{i}] {label(s)}" for i, s in enumerate(SETTINGS)))
    out: dict[str, np.ndarray] = {}
    with limit_blas_threads(1):
        for clip in [c.strip() for c in args.clips.split(",") if c.strip()]:
            d = args.cache / clip
            model = load_model(d / f"{clip}.default.model.npz")
            pts = np.asarray(read_track_csv(d / f"{clip}.default.track.csv").points, np.float64)
            ok = np.all(np.isfinite(pts.reshape(len(pts), -1)), axis=1)
            ref = E.track_reference(model, pts, ok)
            lam = np.zeros(model.appearance.n_modes)
            P = [(i, *model.shape.project(pts[i])) for i in np.flatnonzero(ok)]
            # how often the fold guard bisects at gain 1.5 (the export's default figure)
            st = M.prepare(model, SETTINGS[0])
            shrunk = 0
            for _, p, _q in P:
                allowed = st.guard.problems(model.shape.instance(p))
                g = M.apply_gains(p, 1.5, None, None, st.shape_reference)
                g = M.limit_after_gains(g, 3.0, False, 1.5, None, st.shape_reference, p)
                shrunk += st.guard.is_folded(model.shape.instance(g), allowed)
            ms = []
            for k, s in enumerate(SETTINGS):
                pipe = M.ManipulationPipeline(model, s, fps=25, reference=ref)
                c = time.process_time()
                res = [pipe.step(i, p, lam, q) for i, p, q in P]
                ms.append(1e3 * (time.process_time() - c) / len(P))
                out[f"{clip}-{k}-p"] = np.stack([r.shape_params for r in res])
                out[f"{clip}-{k}-q"] = np.stack([r.pose for r in res])
            print(
                f"{clip}: {len(P)} frames, {model.shape.n_modes} shape modes, guard shrinks "
                f"{shrunk / len(P):.0%} at gain 1.5; CPU ms per step: "
                + " ".join(f"[{k}] {v:.3f}" for k, v in enumerate(ms)),
                flush=True,
            )
    if args.save:
        np.savez(args.save, **out)
    if args.compare:
        with np.load(args.compare) as old:
            keys = sorted(set(old.files) & set(out))
            same = [k for k in keys if np.array_equal(old[k], out[k])]
            n = sum(len(out[k]) for k in keys if k.endswith("-p"))
            print(f"outputs the same bit for bit: {len(same)} of {len(keys)} arrays ({n} frames)")
            for k in sorted(set(keys) - set(same)):
                print(f"  differs: {k} (max {np.abs(old[k] - out[k]).max():.3g})")
    print(f"load average at the end: {load_average()}")


if __name__ == "__main__":
    main()
