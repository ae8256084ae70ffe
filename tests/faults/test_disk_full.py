"""Disk full (a file-size limit, RLIMIT_FSIZE, in a subprocess) for every writer: one clean
line naming the file, exit status 1, the previous good file byte-identical, no temporary
file left behind."""

from __future__ import annotations

import shutil

from tests.faults.conftest import (
    assert_one_clean_line,
    run_python,
    run_studio,
    snapshot_files,
)

LIMIT = 4096  # bytes: every output below is larger


def _no_debris(folder, name):
    left = [p.name for p in folder.iterdir() if p.name.startswith(f".{name}.")]
    assert not left, left


def test_model_write(inputs, tmp_path):
    out = tmp_path / "model.npz"
    shutil.copy(inputs.model, out)
    before = out.read_bytes()
    r = run_studio(["build", inputs.train, "-o", out, "--base-size", "40"], fsize=LIMIT)
    line = assert_one_clean_line(r, 1, str(out), "cannot be written", "File too large")
    assert line.startswith("studio: error: ")
    assert out.read_bytes() == before
    _no_debris(tmp_path, "model.npz")


def test_track_csv_write(inputs, tmp_path):
    out = tmp_path / "t.csv"
    shutil.copy(inputs.track, out)
    shutil.copy(inputs.track.with_name(inputs.track.name + ".json"), tmp_path / "t.csv.json")
    before = snapshot_files(tmp_path)
    r = run_studio(
        ["track", inputs.video, "-m", inputs.model, "--init", inputs.init, "-o", out],
        fsize=LIMIT,
    )
    assert_one_clean_line(r, 1, str(out), "cannot be written")
    assert snapshot_files(tmp_path) == before  # the CSV and its sidecar
    _no_debris(tmp_path, "t.csv")


def test_landmarks_write(inputs, tmp_path):
    """``studio fit`` writes a .pts per image (and fits.csv)."""
    out = tmp_path / "fits"
    out.mkdir()
    good = b"version: 1\nn_points: 1\n{\n1 1\n}\n"
    (out / "f0.pts").write_bytes(good)
    r = run_studio(["fit", "-m", inputs.model, inputs.train, "-o", out], fsize=200)
    assert_one_clean_line(r, 1, str(out / "f0.pts"), "cannot be written")
    assert (out / "f0.pts").read_bytes() == good
    _no_debris(out, "f0.pts")


def test_project_write(inputs, tmp_path):
    for p in inputs.project.parent.glob(inputs.project.name.replace(".json", "") + "*"):
        shutil.copy(p, tmp_path / p.name)
    project = tmp_path / inputs.project.name
    before = snapshot_files(tmp_path)
    code = f"""
import sys
import numpy as np
from studio.document.project import load_project, save_project
from studio.errors import StudioError
doc = load_project({str(project)!r})
clip = doc.clips[0].id
doc.set_landmarks(clip, 9, np.random.default_rng(0).uniform(10, 90, (doc.n_points, 2)))
try:
    save_project(doc)
except StudioError as e:
    print(f"studio: error: {{e}}", file=sys.stderr)
    sys.exit(1)
"""
    # the arrays file is the first to grow: a limit below its new size
    limit = (tmp_path / project.name.replace(".json", ".npz")).stat().st_size - 1
    r = run_python(code, fsize=limit)
    assert_one_clean_line(r, 1, "session.studio", "cannot be written")
    assert snapshot_files(tmp_path) == before  # JSON, arrays and no .bak left


def test_export_video_write(inputs, tmp_path):
    """Export through the CLI: the video and its per-frame parameters CSV are written side
    by side, and whichever reaches the limit first is the file the one line names; both
    previous files stay as they were."""
    out = tmp_path / "stim.mp4"
    params = tmp_path / "stim.params.csv"
    out.write_bytes(b"previous good stimulus")
    params.write_bytes(b"previous good parameters")
    r = run_studio(
        ["export", inputs.video, "-m", inputs.model, "--track", inputs.track, "-o", out,
         "--renderer", "cpu", "--shape-gain", "1.5", "-q"],
        fsize=LIMIT,
    )  # fmt: skip
    line = assert_one_clean_line(r, 1, "cannot be written", "File too large")
    named = [p for p in (out, params) if f"{p}:" in line]
    assert len(named) == 1, line
    assert out.read_bytes() == b"previous good stimulus"
    assert params.read_bytes() == b"previous good parameters"
    _no_debris(tmp_path, "stim.mp4")
    _no_debris(tmp_path, "stim.params.csv")
