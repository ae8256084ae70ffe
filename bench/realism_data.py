"""Cached real-data pieces of the realism benchmark (bench_realism.py, gain_diagnosis.py).

One :class:`Clip` per shared video (../shared/data/video): its decoded frames, dlib's
68 landmarks on every frame (the independent landmarker, through
:mod:`studio.pipeline.autolandmark`), 20 evenly spread training frames, the model built
from them and the clip's track, all made by the ``studio`` command line with every option
at its default. Everything is cached under ``/tmp/realism-cache/<clip>/`` and reused: a
model or track is rebuilt only when its file is missing (or ``fresh=True``), so the
benchmarks on the shared two-core machine pay for each once. The videos are third-party
footage: nothing derived from them is written into the repository except the crop picture
the acceptance asks for.
"""

from __future__ import annotations

import os
import shlex
import subprocess
import sys
import time
from pathlib import Path

import cv2
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))

import realdata as R  # noqa: E402

WORKDIR = Path(os.environ.get("STUDIO_REALISM_CACHE", "/tmp/realism-cache"))
"""The cache (``STUDIO_REALISM_CACHE`` overrides it; a wrapper may also set this attribute
before making clips: :class:`Clip` reads it when made)."""
STUDIO = [sys.executable, "-m", "studio.cli.main"]
ALL_CLIPS = ("speaker-a", "speaker-b", "speaker-d", "speaker-e", "speaker-f", "webcam-c")
ENV: dict[str, str] | None = None
"""The environment of the ``studio`` commands (None: this one); see :func:`use_studio_src`."""


def use_studio_src(src: Path | None) -> None:
    """Run the ``studio`` commands (and this process's imports) from the package in ``src``
    (e.g. a ``git archive`` of another commit) instead of this checkout."""
    global ENV
    if src is None:
        return
    src = Path(src).resolve()
    ENV = dict(os.environ)
    ENV["PYTHONPATH"] = str(src) + os.pathsep + ENV.get("PYTHONPATH", "")
    sys.path.insert(0, str(src))


def run(cmd: list[str], log: Path) -> float:
    """Run a command (its output appended to ``log``); the seconds it took."""
    t0 = time.perf_counter()
    log.parent.mkdir(parents=True, exist_ok=True)
    with open(log, "a", encoding="utf-8") as f:
        f.write("$ " + shlex.join(cmd) + "\n")
        f.flush()
        r = subprocess.run(cmd, stdout=f, stderr=subprocess.STDOUT, env=ENV, cwd="/", check=False)
    if r.returncode != 0:
        raise SystemExit(f"command failed ({r.returncode}), see {log}: {shlex.join(cmd)}")
    return time.perf_counter() - t0


class Clip:
    """One shared video with its cached labels, training set, model and track.

    Attributes
    ----------
    frames : list of (h, w, 3) uint8 RGB, every frame
    landmarks : (n_frames, 68, 2) dlib's landmarks (NaN where it finds no face)
    train : (20,) indices of the training frames; test : the other frames with a face
    opening : (n_frames,) dlib's inner-lip opening (62-66), pixels
    """

    def __init__(self, stem: str, workdir: Path | None = None, tag: str = "default"):
        self.stem = stem
        self.tag = tag
        self.video = R.VIDEO_DIR / f"{stem}.mp4"
        if not self.video.is_file():
            raise SystemExit(f"no such video: {self.video}")
        self.dir = (WORKDIR if workdir is None else Path(workdir)) / stem
        self.dir.mkdir(parents=True, exist_ok=True)
        self.log = self.dir / "commands.log"
        self.frames, self.fps = R.read_frames(self.video)
        self.landmarks = R.dlib_landmarks(self.frames, self.dir / "dlib.npy")
        self.train = R.training_frames(self.landmarks)
        found = np.isfinite(self.landmarks[:, 0, 0])
        test = found.copy()
        test[self.train] = False
        self.test = np.flatnonzero(test)
        self.opening = R.mouth_opening(self.landmarks)

    @property
    def model_path(self) -> Path:
        return self.dir / f"{self.stem}.{self.tag}.model.npz"

    @property
    def track_path(self) -> Path:
        return self.dir / f"{self.stem}.{self.tag}.track.csv"

    def training_dir(self) -> Path:
        from studio.io.landmarks import write_landmarks

        d = self.dir / "train"
        d.mkdir(exist_ok=True)
        for i in self.train:
            name = f"{self.stem}_{i:04d}"
            png = d / f"{name}.png"
            if not png.exists():
                cv2.imwrite(str(png), cv2.cvtColor(self.frames[i], cv2.COLOR_RGB2BGR))
            write_landmarks(d / f"{name}.pts", self.landmarks[i])
        return d

    def build(self, build_args: list[str] = (), fresh: bool = False) -> float:
        """``studio build`` of the training set (cached); seconds taken (0 when cached)."""
        if self.model_path.exists() and not fresh:
            return 0.0
        train = self.training_dir()
        return run(
            [
                *STUDIO,
                "build",
                str(train),
                "-o",
                str(self.model_path),
                "--person",
                self.stem,
                *build_args,
            ],
            self.log,
        )

    def track(self, fresh: bool = False) -> float:
        """``studio track`` of the whole clip with the model (cached)."""
        if self.track_path.exists() and not fresh:
            return 0.0
        return run(
            [
                *STUDIO,
                "track",
                str(self.video),
                "-m",
                str(self.model_path),
                "-o",
                str(self.track_path),
            ],
            self.log,
        )

    def prepare(self, build_args: list[str] = (), fresh: bool = False) -> Clip:
        self.build(build_args, fresh)
        self.track(fresh)
        return self

    def export(self, out: Path, extra: list[str], fresh: bool = False) -> float:
        """``studio export`` of the clip with its model and track (cached by file)."""
        if out.exists() and not fresh:
            return 0.0
        return run(
            [
                *STUDIO,
                "export",
                str(self.video),
                "-m",
                str(self.model_path),
                "--track",
                str(self.track_path),
                "-o",
                str(out),
                "-q",
                *extra,
            ],
            self.log,
        )

    def neutral_frame(self) -> int:
        """A test frame with the mouth closed and the head near its median place."""
        ok = np.isfinite(self.opening)
        c = np.nanmean(self.landmarks, axis=1)
        d = np.linalg.norm(c - np.nanmedian(c, axis=0), axis=1)
        near = ok & (d <= 1.5 * np.nanmedian(d) + 1e-9)
        near[self.train] = False
        cand = np.flatnonzero(near)
        return int(cand[np.argmin(self.opening[cand])])


def read_export(path: Path) -> tuple[list[np.ndarray], np.ndarray]:
    """An export's frames and dlib's landmarks on them (cached next to it)."""
    frames, _ = R.read_frames(path)
    lm = R.dlib_landmarks(frames, path.with_suffix(".dlib.npy"))
    return frames, lm


def export_landmarks(path: Path) -> np.ndarray:
    """dlib's landmarks on an export, from the cache when there is one."""
    cache = path.with_suffix(".dlib.npy")
    if cache.exists() and cache.stat().st_mtime >= path.stat().st_mtime:
        return np.load(cache, allow_pickle=False)
    if cache.exists():
        cache.unlink()
    return read_export(path)[1]
