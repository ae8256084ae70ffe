"""SIGINT (Ctrl-C) in the middle of each long job, in a subprocess: one line ("studio:
interrupted"), exit status 130, the previous good output byte-identical, no temporary file
left behind, and no hang (the runner's timeout)."""

from __future__ import annotations

import shutil

from tests.faults.conftest import assert_one_clean_line, run_studio, snapshot_files


def test_build_interrupted(inputs, tmp_path):
    out = tmp_path / "model.npz"
    shutil.copy(inputs.model, out)
    before = snapshot_files(tmp_path)
    r = run_studio(["build", inputs.train, "-o", out, "--base-size", "40"], sigint_at=2)
    assert_one_clean_line(r, 130, "studio: interrupted")
    assert snapshot_files(tmp_path) == before


def test_track_interrupted(inputs, tmp_path):
    out = tmp_path / "t.csv"
    shutil.copy(inputs.track, out)
    shutil.copy(inputs.track.with_name(inputs.track.name + ".json"), tmp_path / "t.csv.json")
    before = snapshot_files(tmp_path)
    r = run_studio(
        ["track", inputs.video, "-m", inputs.model, "--init", inputs.init, "-o", out],
        sigint_at=2,  # after 16 of 30 frames: rows are being written
    )
    assert_one_clean_line(r, 130, "studio: interrupted")
    assert snapshot_files(tmp_path) == before  # the CSV, its sidecar, nothing else
    assert "tracked" not in r.stdout


def test_export_interrupted(inputs, tmp_path):
    out = tmp_path / "stim.mp4"
    out.write_bytes(b"previous good stimulus")
    r = run_studio(
        ["export", inputs.video, "-m", inputs.model, "--track", inputs.track, "-o", out,
         "--renderer", "cpu", "--shape-gain", "1.5"],
        sigint_at=3,
    )  # fmt: skip
    assert_one_clean_line(r, 130, "interrupted")
    assert snapshot_files(tmp_path) == {"stim.mp4": b"previous good stimulus"}
