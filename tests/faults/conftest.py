"""Small inputs for the fault suite, made once per session: a tiny model (and the images
and landmarks it is built from), a short face video, its track CSV, a project; and a
runner for ``studio`` subcommands in a subprocess with a fault injected."""

from __future__ import annotations

import os
import subprocess
import sys
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
import pytest

H, W, FPS = 120, 150, 25
RUNNER = Path(__file__).resolve().parent / "_runner.py"
ROOT = Path(__file__).resolve().parents[2]


@dataclass
class Inputs:
    root: Path
    train: Path  # 8 labelled images (png + pts)
    model: Path
    video: Path  # 30 frames of the face
    init: Path  # landmarks of the face in frame 0 (.pts)
    track: Path  # a good track CSV of the video (with its .json sidecar)
    project: Path  # a good project (.studio.json + .studio.npz)


@pytest.fixture(scope="session")
def inputs(tmp_path_factory) -> Inputs:
    from studio.core.builder import build_aam
    from studio.core.synthetic import make_training_set
    from studio.document import Document
    from studio.document.project import save_project
    from studio.io.landmarks import write_landmarks
    from studio.io.model_file import save_model
    from studio.io.video import VideoWriter
    from studio.pipeline.track import track_video_to_csv

    root = tmp_path_factory.mktemp("faults")
    images, shapes, _, face = make_training_set(8, seed=2, image_shape=(H, W))
    train = root / "train"
    train.mkdir()
    for i, (img, pts) in enumerate(zip(images, shapes)):
        cv2.imwrite(str(train / f"f{i}.png"), cv2.cvtColor(img, cv2.COLOR_RGB2BGR))
        write_landmarks(train / f"f{i}.pts", pts)
    model = build_aam(images, shapes, face.template, base_size=48.0, fit_sizes=(24.0, 48.0))
    model_path = save_model(root / "model.npz", model)
    video = root / "face.mp4"
    with VideoWriter(video, FPS, W, H, preset="ultrafast") as out:
        for i in range(30):
            out.write(images[i % len(images)] if i % 10 else images[0])
    init = root / "init.pts"
    write_landmarks(init, shapes[0])
    track = root / "face.csv"
    track_video_to_csv(video, model, track, init_points=shapes[0], prefetch=0)
    doc = Document(face.template)
    clip = doc.add_clip(video, "synthetic", float(FPS), 30)
    doc.set_landmarks(clip.id, 0, shapes[0])
    doc.set_landmarks(clip.id, 5, shapes[5 % len(shapes)])
    doc.add_model("m", model_path, "synthetic")
    project = save_project(doc, root / "session.studio.json")
    return Inputs(root, train, model_path, video, init, track, project)


@dataclass
class Outcome:
    status: int
    stdout: str
    stderr: str

    @property
    def lines(self) -> list[str]:
        return [ln for ln in self.stderr.splitlines() if ln.strip()]


def run_studio(
    args: list[str | Path],
    *,
    fsize: int | None = None,
    sigint_at: int | None = None,
    cwd: Path | None = None,
    timeout: float = 120.0,
) -> Outcome:
    """``studio ARGS`` in a subprocess (tests/faults/_runner.py): with ``fsize`` the
    process may write no file beyond that many bytes (RLIMIT_FSIZE: writes fail with
    EFBIG, as on a full disk); with ``sigint_at`` it sends itself SIGINT at the Nth
    progress report (in the middle of the job). A hang fails the test (``timeout``)."""
    cmd = [sys.executable, str(RUNNER)]
    if fsize is not None:
        cmd += ["--fault-fsize", str(fsize)]
    if sigint_at is not None:
        cmd += ["--fault-sigint-at", str(sigint_at)]
    cmd += ["--", *map(str, args)]
    env = dict(os.environ, PYTHONDONTWRITEBYTECODE="1", QT_QPA_PLATFORM="offscreen")
    env.pop("STUDIO_DEBUG", None)
    p = subprocess.run(
        cmd, capture_output=True, text=True, timeout=timeout, env=env, cwd=cwd or ROOT
    )
    return Outcome(p.returncode, p.stdout, p.stderr)


def run_python(code: str, *, fsize: int | None = None, timeout: float = 120.0) -> Outcome:
    """Python ``code`` in a subprocess under a file-size limit (for the writers no
    subcommand calls); the code prints its one line itself."""
    pre = ""
    if fsize is not None:
        pre = f"import resource; resource.setrlimit(resource.RLIMIT_FSIZE, ({fsize}, {fsize}))\n"
    env = dict(os.environ, PYTHONDONTWRITEBYTECODE="1")
    p = subprocess.run(
        [sys.executable, "-c", pre + code],
        capture_output=True,
        text=True,
        timeout=timeout,
        env=env,
        cwd=ROOT,
    )
    return Outcome(p.returncode, p.stdout, p.stderr)


def assert_one_clean_line(out: Outcome, status: int, *words: str) -> str:
    """The process ended with ``status`` and said one line on stderr (no traceback) that
    contains each of ``words``; returns the line."""
    assert "Traceback" not in out.stderr, out.stderr
    assert out.status == status, (out.status, out.stderr)
    assert len(out.lines) == 1, out.stderr
    line = out.lines[0]
    for w in words:
        assert w in line, (w, line)
    return line


def snapshot_files(folder: Path) -> dict[str, bytes]:
    """Every file in ``folder`` (not recursive) with its bytes."""
    return {p.name: p.read_bytes() for p in sorted(folder.iterdir()) if p.is_file()}


def np_close(a, b) -> bool:
    return bool(np.allclose(a, b, equal_nan=True))
