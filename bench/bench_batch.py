"""Benchmark the batch engine: 40 generated clips tracked, then 40 x 4 stimuli exported.

Makes, in a temporary folder, ``--clips`` short clips of the demo face (the astronaut
animated by the synthetic expression model, shrunk to ``--size`` pixels), a model of it
(built from the renderer's exact landmarks on 12 frames), and an export set of every clip
x 4 shape gains. Then runs ``track-set`` and ``export-set`` three ways and prints each
phase's wall time:

* ``serial``: ``--workers 0``, one job after another in this process (no Dask);
* ``--workers 2``: the engine's own LocalCluster of 2 worker processes (its start-up is
  part of the time, as on the command line);
* ``LocalCluster(2)``: a Dask cluster (:func:`studio.pipeline.batch.local_cluster`, as the
  engine starts it) started before the clock starts, used through its client (what
  ``--scheduler ADDRESS`` does).

It checks that the three runs wrote byte-identical CSVs and videos, and prints the scaling
ratio (serial time / parallel time; 2.0 is linear on 2 workers) and the per-frame costs
(the jobs' own seconds over their frames) that docs/batch.md's cluster estimate uses.

Usage: ``.venv/bin/python bench/bench_batch.py [--clips 40] [--frames 12] [--size 192]``.
"""

from __future__ import annotations

import argparse
import json
import tempfile
import time
from pathlib import Path

import cv2
import numpy as np
from _machine import load_average, print_machine

GAINS = (0.5, 1.0, 1.5, 2.0)


def make_inputs(d: Path, n_clips: int, n_frames: int, size: int) -> tuple[list[Path], Path]:
    from studio.core.builder import build_aam
    from studio.core.template import load_template
    from studio.io.model_file import save_model
    from studio.io.video import VideoWriter
    from studio.pipeline.demo import DEMO_SIZE, make_demo_clip

    n_render = max(48, n_frames * 2)
    clip = make_demo_clip(n_frames=n_render)
    f = size / DEMO_SIZE
    frames = [cv2.resize(x, (size, size), interpolation=cv2.INTER_AREA) for x in clip.frames]
    points = (clip.points + 0.5) * f - 0.5
    pick = np.linspace(0, n_render - 1, 12).round().astype(int)
    model = build_aam([frames[i] for i in pick], [points[i] for i in pick], load_template("ibug68"))
    save_model(d / "A.npz", model)
    (d / "videos").mkdir()
    videos = []
    for k in range(n_clips):
        start = (k * 5) % (n_render - n_frames)
        p = d / "videos" / f"clip{k:02d}.mp4"
        with VideoWriter(p, fps=25, width=size, height=size) as w:
            for x in frames[start : start + n_frames]:
                w.write(x)
        videos.append(p)
    return videos, d / "A.npz"


def write_set(d: Path, videos: list[Path], tracks: Path, out: str) -> Path:
    spec = {
        "format": "studio-export-set",
        "version": 1,
        "inputs": [{"video": str(v), "track": str(tracks / f"{v.stem}.csv")} for v in videos],
        "model": str(d / "A.npz"),
        "output_dir": str(d / out),
        "renderer": "cpu",
        "settings": {"preset": "veryfast"},
        "conditions": {"shape_gain": list(GAINS)},
        "name": "{video}_g{shape_gain}",
    }
    p = d / f"{out}.json"
    p.write_text(json.dumps(spec))
    return p


def run_mode(name, d, videos, model, engine=None, client=None) -> dict:
    from studio.pipeline.batch import EngineOptions
    from studio.pipeline.batch.track_set import track_set
    from studio.pipeline.export import export_set, iter_manifest

    tag = name.replace(" ", "").replace("(", "").replace(")", "").replace("-", "")
    tracks = d / f"tracks_{tag}"
    engine = engine or EngineOptions(workers=2)
    load0 = load_average()
    t0 = time.perf_counter()
    tr = track_set(tracks, videos, model, engine=engine, client=client, force=True)
    t1 = time.perf_counter()
    man = export_set(write_set(d, videos, tracks, f"stim_{tag}"), engine=engine, client=client,
                     force=True)  # fmt: skip
    t2 = time.perf_counter()
    ex = list(iter_manifest(man))
    bad = [e for e in tr.entries + ex if e["status"] != "ok"]
    if bad:
        raise SystemExit(f"{name}: {len(bad)} jobs failed, first: {bad[0].get('error')}")
    return {
        "name": name,
        "track_s": t1 - t0,
        "export_s": t2 - t1,
        "track_job_s": sum(e["seconds"] for e in tr.entries),
        "track_cpu_s": sum(e["cpu_seconds"] for e in tr.entries),
        "export_cpu_s": sum(e["cpu_seconds"] for e in ex),
        "track_frames": sum(e["n_frames"] for e in tr.entries),
        "export_job_s": sum(e["seconds"] for e in ex),
        "export_frames": sum(e["n_frames"] for e in ex),
        "n_export": len(ex),
        "workers": sorted({e["worker"] for e in tr.entries + ex}),
        "files": {Path(e["output"]).name: e["output_sha256"] for e in tr.entries + ex},
        "load": f"{load0} -> {load_average()}",
    }


def sources_digest() -> str:
    """SHA-256 of the studio's Python sources: the worker processes import them when they
    start, so a change during the run (others committing) can make the runs differ."""
    import hashlib

    from _machine import ROOT

    h = hashlib.sha256()
    for p in sorted((ROOT / "studio").rglob("*.py")):
        h.update(p.read_bytes())
    return h.hexdigest()[:12]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--clips", type=int, default=40)
    ap.add_argument("--frames", type=int, default=12)
    ap.add_argument("--size", type=int, default=192)
    ap.add_argument("--keep", type=Path, help="work in this (new) folder and keep it")
    args = ap.parse_args()

    from distributed import Client

    from studio.pipeline.batch import EngineOptions, local_cluster

    print_machine(("dask", __import__("distributed").__version__))
    with tempfile.TemporaryDirectory(prefix="bench_batch_") as tmp:
        d = Path(tmp) if args.keep is None else args.keep
        d.mkdir(parents=True, exist_ok=True)
        t = time.perf_counter()
        videos, model = make_inputs(d, args.clips, args.frames, args.size)
        print(
            f"inputs: {args.clips} clips x {args.frames} frames at {args.size}x{args.size}, "
            f"{len(GAINS)} conditions each ({args.clips * len(GAINS)} stimuli); made in "
            f"{time.perf_counter() - t:.1f} s\n"
        )
        digest0 = sources_digest()
        runs = [run_mode("serial", d, videos, model, engine=EngineOptions(workers=0))]
        runs.append(run_mode("--workers 2", d, videos, model, engine=EngineOptions(workers=2)))
        with local_cluster(2) as cluster, Client(cluster) as client:
            runs.append(run_mode("LocalCluster(2)", d, videos, model, client=client))
    ser = runs[0]
    print(f"{'run':18s} {'track-set s':>12s} {'export-set s':>13s} {'total s':>8s} "
          f"{'scaling':>8s} {'cores got':>9s}  workers / load average before -> after")  # fmt: skip
    for r in runs:
        total = r["track_s"] + r["export_s"]
        ratio = (ser["track_s"] + ser["export_s"]) / total
        got = (r["track_cpu_s"] + r["export_cpu_s"]) / total  # the jobs' CPU time per second
        print(
            f"{r['name']:18s} {r['track_s']:12.1f} {r['export_s']:13.1f} {total:8.1f} "
            f"{ratio:7.2f}x {got:9.2f}  {len(r['workers'])} worker(s) / {r['load']}"
        )
    print("(cores got: the jobs' CPU seconds per wall second; on an idle machine serial gets")
    print(" up to 1 plus its decode/encode threads, 2 workers up to 2)")
    print()
    for r in runs[1:]:
        print(
            f"scaling {r['name']}: track-set {ser['track_s'] / r['track_s']:.2f}x, "
            f"export-set {ser['export_s'] / r['export_s']:.2f}x (2.00x = linear in 2 workers)"
        )
    digest1 = sources_digest()
    if digest1 != digest0:
        print(f"note: the studio's sources changed during the run ({digest0} -> {digest1})")
    same = all(r["files"] == ser["files"] for r in runs[1:])
    for r in runs[1:]:
        diff = sorted(k for k in ser["files"] if r["files"].get(k) != ser["files"][k])
        if diff:
            print(f"differ in {r['name']}: {len(diff)} files, e.g. {', '.join(diff[:6])}")
    print(f"byte-identical outputs in all three runs: {same} ({len(ser['files'])} files)")
    for r in runs:
        tf = r["track_job_s"] / r["track_frames"] * 1000
        ef = r["export_job_s"] / r["export_frames"] * 1000
        tc = r["track_cpu_s"] / r["track_frames"] * 1000
        ec = r["export_cpu_s"] / r["export_frames"] * 1000
        print(
            f"per-frame cost, {r['name']} ({args.size}x{args.size}; job wall / process CPU "
            f"time): tracking {tf:.1f} / {tc:.1f} ms ({r['track_frames']} frames), export "
            f"{ef:.1f} / {ec:.1f} ms ({r['export_frames']} frames, cpu renderer)"
        )
    if not same:
        raise SystemExit("outputs differ between the runs")


if __name__ == "__main__":
    main()
