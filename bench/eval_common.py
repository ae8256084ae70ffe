"""Shared pieces of the fitting and tracking evaluations (bench/eval_fit.py, eval_track.py).

Ground truth: dlib's 68-point predictor (:mod:`studio.pipeline.autolandmark`) on every frame
of the shared talking-face videos (../shared/data/video), cached under the work folder
(default /tmp/studio-eval). It is a stand-in for hand labels: its own error (a few % of the
interocular distance, with frame-to-frame jitter) is part of every figure measured against
it. The videos are third-party footage: frames, landmarks and everything derived from them
stay under the work folder and are never committed.

The studio is run through its command line (``studio build``, ``fit``, ``track``) in a
subprocess; ``--studio-src DIR`` runs another checkout of the package instead (e.g. a
``git worktree`` of an earlier commit, for before/after figures).
"""

from __future__ import annotations

import os
import subprocess
import sys
import time
from pathlib import Path

import cv2
import numpy as np

ROOT = Path(__file__).resolve().parents[1]
VIDEO_DIR = ROOT.parent / "shared" / "data" / "video"
DEFAULT_WORKDIR = Path("/tmp/studio-eval")
MENPO_PYTHON = Path("/tmp/menpo-venv/bin/python")
NEUTRAL_CWD = "/"  # where commands run (no studio/ folder to shadow --studio-src)
MENPO_HOWTO = (
    'python3 -m venv /tmp/menpo-venv && /tmp/menpo-venv/bin/pip install "scipy<1.14" '
    '"numpy<2" menpo==0.11.1 menpofit==0.7.1'
)

#: The 58-point scheme used to exercise non-iBUG templates (a Delaunay mesh): iBUG-68
#: without the eight inner-lip points (60-67) and the jaw points 1 and 15. Chosen once, as
#: a plausible coarser labelling (several 58-point schemes have no inner lips), not tuned.
DROPPED_58 = (1, 15, 60, 61, 62, 63, 64, 65, 66, 67)
KEEP_58 = tuple(i for i in range(68) if i not in DROPPED_58)


# ============================================================================ machine


def machine_info(studio_src: Path | None = None) -> str:
    """The machine (bench/_machine.py's rows: CPU, cores, load average, versions) and which
    studio the command line runs."""
    import av
    from _machine import machine_rows

    which = f"this checkout ({ROOT})" if studio_src is None else f"the package in {studio_src}"
    try:
        dirty = subprocess.run(
            ["git", "-C", str(ROOT), "status", "--porcelain", "--", "studio"],
            capture_output=True,
            text=True,
            check=False,
        ).stdout.strip()
    except OSError:
        dirty = ""
    if studio_src is None and dirty:
        which += ", with uncommitted changes in studio/"
    rows = machine_rows(("pyav", av.__version__), ("studio CLI runs", which))
    width = max(len(k) for k, _ in rows)
    return "machine\n" + "\n".join(f"  {k:{width}s}  {v}" for k, v in rows) + "\n"


def load_line() -> str:
    load = os.getloadavg() if hasattr(os, "getloadavg") else (float("nan"),) * 3
    return f"load average now {load[0]:.1f} {load[1]:.1f} {load[2]:.1f}"


# ============================================================================ videos, labels


def videos(names: list[str] | None) -> list[Path]:
    """The shared videos by stem (all when ``names`` is empty); exits when absent."""
    if not VIDEO_DIR.is_dir():
        sys.exit(f"no shared videos: {VIDEO_DIR} does not exist")
    if not names:
        return sorted(VIDEO_DIR.glob("*.mp4"))
    out = []
    for n in names:
        p = VIDEO_DIR / (n if n.endswith(".mp4") else f"{n}.mp4")
        if not p.is_file():
            sys.exit(f"no such video: {p}")
        out.append(p)
    return out


def dlib_labels(video: Path, workdir: Path) -> np.ndarray:
    """dlib's 68 landmarks on every frame of ``video``: (n_frames, 68, 2), NaN where it finds
    no face. Cached in ``workdir/labels`` (keyed by the file's size and name)."""
    from studio.io.video import VideoReader
    from studio.pipeline.autolandmark import available, detect_landmarks

    cache = workdir / "labels" / f"{video.stem}-{video.stat().st_size}.dlib.npy"
    if cache.exists():
        return np.load(cache, allow_pickle=False)
    if not available():
        sys.exit("dlib's 68-point predictor is not installed (pip install .[autolandmark])")
    cache.parent.mkdir(parents=True, exist_ok=True)
    out = []
    t0 = time.perf_counter()
    with VideoReader(video) as rd:
        for _, _, rgb in rd.frames():
            found = detect_landmarks(rgb, min_size=60)
            out.append(found[0] if found else np.full((68, 2), np.nan))
    labels = np.stack(out)
    np.save(cache, labels, allow_pickle=False)
    print(
        f"  (labelled {len(labels)} frames of {video.name} with dlib in "
        f"{time.perf_counter() - t0:.0f} s -> {cache})",
        flush=True,
    )
    return labels


def read_frames(video: Path, indices) -> dict[int, np.ndarray]:
    """RGB frames by index."""
    from studio.io.video import VideoReader

    want = sorted({int(i) for i in indices})
    out = {}
    with VideoReader(video) as rd:
        for i, _, rgb in rd.frames(want[0], want[-1] + 1):
            if i in want:
                out[i] = rgb
    return out


def write_png(path: Path, rgb: np.ndarray) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    if not cv2.imwrite(str(path), cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR)):
        raise OSError(f"cannot write {path}")


def link_or_copy(src: Path, dst: Path) -> None:
    dst.parent.mkdir(parents=True, exist_ok=True)
    if dst.exists():
        dst.unlink()
    try:
        os.link(src, dst)
    except OSError:
        dst.write_bytes(src.read_bytes())


def spread(candidates: np.ndarray, k: int) -> np.ndarray:
    """``k`` entries of ``candidates`` evenly spread over it (first and last included)."""
    c = np.asarray(candidates)
    if k >= len(c):
        return c.copy()
    return c[np.linspace(0, len(c) - 1, k).round().astype(int)]


# ============================================================================ measures


def face_size(pts: np.ndarray) -> float:
    """300-W / menpo convention: mean of the bounding box's width and height."""
    wh = pts.max(0) - pts.min(0)
    return float(wh.mean())


def interocular(pts68: np.ndarray) -> float:
    """Distance between the eye centres of iBUG-68 points (36-41, 42-47)."""
    return float(np.linalg.norm(pts68[36:42].mean(0) - pts68[42:48].mean(0)))


def point_error(pred: np.ndarray, truth: np.ndarray) -> float:
    """Mean point-to-point distance (pixels); NaN when ``pred`` has no points."""
    if pred is None or not np.all(np.isfinite(pred)):
        return float("nan")
    return float(np.linalg.norm(pred - truth, axis=1).mean())


def conditions(pts68: np.ndarray) -> dict[str, np.ndarray]:
    """Per-frame measures of what makes frames hard, from iBUG-68 points (n, 68, 2).

    yaw : horizontal offset of the nose tip (30) from the midpoint of the jaw ends (0, 16)
        over the jaw width, in [-0.5, 0.5]; about 0 facing the camera
    mouth : inner-lip opening (mean of 61-67, 62-66, 63-65) over the interocular distance
    eyes : eye opening (mean height of both eyes over their widths)
    """
    p = np.asarray(pts68)
    jaw_w = p[:, 16, 0] - p[:, 0, 0]
    yaw = (p[:, 30, 0] - (p[:, 0, 0] + p[:, 16, 0]) / 2) / np.where(jaw_w == 0, np.nan, jaw_w)
    io = np.linalg.norm(p[:, 36:42].mean(1) - p[:, 42:48].mean(1), axis=1)
    mouth = np.mean(
        [np.linalg.norm(p[:, a] - p[:, b], axis=1) for a, b in ((61, 67), (62, 66), (63, 65))], 0
    ) / np.where(io == 0, np.nan, io)

    def eye(idx):
        h = (
            np.linalg.norm(p[:, idx[1]] - p[:, idx[5]], axis=1)
            + np.linalg.norm(p[:, idx[2]] - p[:, idx[4]], axis=1)
        ) / 2
        return h / np.linalg.norm(p[:, idx[0]] - p[:, idx[3]], axis=1)

    eyes = (eye(range(36, 42)) + eye(range(42, 48))) / 2
    return {"yaw": yaw, "mouth": mouth, "eyes": eyes}


def perturb(points: np.ndarray, rng: np.random.Generator, translation=0.05, scale=0.05, rot=5.0):
    """The acceptance's perturbed start: the shape moved by ``translation`` of its face size
    (in a random direction), scaled by 1 +- ``scale`` and rotated by +- ``rot`` degrees
    (random signs) about its centroid."""
    fs, c = face_size(points), points.mean(0)
    ang = np.radians(rot * rng.choice([-1.0, 1.0]))
    sc = 1.0 + scale * rng.choice([-1.0, 1.0])
    d = rng.normal(size=2)
    d *= translation * fs / np.linalg.norm(d)
    R = np.array([[np.cos(ang), -np.sin(ang)], [np.sin(ang), np.cos(ang)]])
    return (points - c) @ R.T * sc + c + d


# ============================================================================ running the CLI


def studio_command(studio_src: Path | None) -> tuple[list[str], dict[str, str]]:
    """The command line that runs ``studio`` (this venv's, or the package in
    ``studio_src``) and its environment. Commands run in a neutral folder (see
    :func:`run`): ``python -m`` puts the working folder first on the path, where a
    checkout's own ``studio/`` would shadow ``studio_src``."""
    env = dict(os.environ)
    env.setdefault("QT_QPA_PLATFORM", "offscreen")
    if studio_src is not None:
        src = str(Path(studio_src).resolve())
        env["PYTHONPATH"] = src + os.pathsep + env.get("PYTHONPATH", "")
        probe = [sys.executable, "-c", "import studio; print(studio.__file__)"]
        where = subprocess.run(
            probe, capture_output=True, text=True, env=env, cwd=NEUTRAL_CWD, check=False
        ).stdout.strip()
        if not where.startswith(src):
            sys.exit(f"--studio-src {src}: the CLI would import studio from {where!r}")
        return [sys.executable, "-m", "studio.cli.main"], env
    exe = Path(sys.executable).with_name("studio")
    return ([str(exe)] if exe.exists() else [sys.executable, "-m", "studio.cli.main"]), env


def run(cmd: list[str], env: dict[str, str] | None = None, echo: bool = True) -> tuple[str, float]:
    """Run a command; returns (stdout, wall seconds); exits with its stderr on failure."""
    if echo:
        print("  $ " + " ".join(_short(c) for c in cmd), flush=True)
    t0 = time.perf_counter()
    p = subprocess.run(cmd, capture_output=True, text=True, env=env, cwd=NEUTRAL_CWD, check=False)
    dt = time.perf_counter() - t0
    if p.returncode != 0:
        sys.stderr.write(p.stdout[-3000:] + p.stderr[-3000:])
        sys.exit(f"command failed with status {p.returncode}: {' '.join(cmd)}")
    return p.stdout, dt


def _short(arg: str) -> str:
    home = str(ROOT) + "/"
    return arg[len(home) :] if arg.startswith(home) else arg


def write_pts(path: Path, pts: np.ndarray) -> None:
    from studio.io.landmarks import write_landmarks

    path.parent.mkdir(parents=True, exist_ok=True)
    write_landmarks(path, pts)


def read_pts(path: Path) -> np.ndarray:
    from studio.io.landmarks import read_landmarks

    return read_landmarks(path)
