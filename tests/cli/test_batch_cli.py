"""``studio label``, ``track-set`` and ``export-set`` end to end on generated clips, with
``--workers 2`` and with a Dask LocalCluster (``--scheduler``); killed and resumed."""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from studio.cli.main import main
from studio.io.files import file_sha256
from studio.pipeline import autolandmark
from studio.pipeline.batch import read_manifest, read_stamp
from tests.pipeline.batch_helpers import damaged_copy, write_clips

pytestmark = pytest.mark.skipif(
    not autolandmark.available(), reason="dlib 68-point predictor not installed"
)


def _set_file(d: Path, tracks: Path, out: str, gains=(0.5, 1.5)) -> Path:
    spec = {
        "format": "studio-export-set",
        "version": 1,
        "inputs": [
            {"video": "videos/a.mp4", "track": f"{tracks.name}/a.csv"},
            {"video": "videos/b.mp4", "track": f"{tracks.name}/b.csv"},
        ],
        "model": "A.npz",
        "output_dir": out,
        "renderer": "cpu",
        "conditions": {"shape_gain": list(gains)},
        "name": "{video}_g{shape_gain}",
    }
    p = d / f"{out}.json"
    p.write_text(json.dumps(spec))
    return p


@pytest.fixture(scope="module")
def e2e(tmp_path_factory):
    """label -> build -> track-set -> export-set with --workers 2."""
    d = tmp_path_factory.mktemp("batch_cli")
    write_clips(d / "videos")
    assert (
        main(["label", str(d / "videos" / "a.mp4"), "-o", str(d / "train"), "--frames", "6"]) == 0
    )
    assert len(list((d / "train").glob("*.pts"))) == 6
    assert main(["build", str(d / "train"), "-o", str(d / "A.npz")]) == 0
    args = [str(d / "videos"), "-m", str(d / "A.npz"), "-o", str(d / "tracks"), "--workers", "2"]
    assert main(["track-set", *args]) == 0
    set2 = _set_file(d, d / "tracks", "stimuli")
    assert main(["export-set", str(set2), "--workers", "2"]) == 0
    return d


def test_label_build_track_set_export_set_with_two_workers(e2e, capsys):
    d = e2e
    _, jobs = read_manifest(d / "tracks" / "track-set.manifest.json")
    assert [(j["key"], j["status"]) for j in jobs] == [("a", "ok"), ("b", "ok"), ("c", "ok")]
    # a track-set CSV is what `studio track` writes for that video
    assert main(["track", str(d / "videos" / "c.mp4"), "-m", str(d / "A.npz"),
                 "-o", str(d / "c_single.csv")]) == 0  # fmt: skip
    assert (d / "c_single.csv").read_bytes() == (d / "tracks" / "c.csv").read_bytes()
    man = json.loads((d / "stimuli" / "stimuli.manifest.json").read_text())
    names = sorted(Path(c["path"]).name for c in man["conditions"])
    assert names == ["a_g0.5.mp4", "a_g1.5.mp4", "b_g0.5.mp4", "b_g1.5.mp4"]
    assert all(c["status"] == "ok" for c in man["conditions"])
    assert man["engine"] == "dask local" and man["workers"] == 2
    # the second run makes nothing and says so
    capsys.readouterr()
    assert main(["export-set", str(d / "stimuli.json"), "--workers", "2"]) == 0
    out = capsys.readouterr().out
    assert "4 conditions: 0 made, 4 already current (skipped)" in out


def test_a_local_cluster_through_scheduler_gives_the_same_files(e2e):
    from studio.pipeline.batch.engine import local_cluster

    d = e2e
    # the cluster `--workers 2` would start (single-threaded workers, the engine's settings),
    # here started outside and reached through its address
    with local_cluster(2) as cluster:
        addr = cluster.scheduler_address
        args = [str(d / "videos"), "-m", str(d / "A.npz"), "-o", str(d / "tracks_lc")]
        assert main(["track-set", *args, "--scheduler", addr]) == 0
        set_lc = _set_file(d, d / "tracks_lc", "stimuli_lc", gains=(1.5,))
        assert main(["export-set", str(set_lc), "--scheduler", addr]) == 0
    for k in "abc":
        assert (d / "tracks_lc" / f"{k}.csv").read_bytes() == (
            d / "tracks" / f"{k}.csv"
        ).read_bytes()
    made = sorted(p.name for p in (d / "stimuli_lc").glob("*.mp4"))
    assert made == ["a_g1.5.mp4", "b_g1.5.mp4"]
    for name in made:
        assert (d / "stimuli_lc" / name).read_bytes() == (d / "stimuli" / name).read_bytes()
    _, jobs = read_manifest(d / "tracks_lc" / "track-set.manifest.json")
    assert {j["status"] for j in jobs} == {"ok"}


def test_a_damaged_video_fails_alone_exit_1_one_line(e2e, tmp_path, capsys):
    d = e2e
    v = tmp_path / "v"
    v.mkdir()
    shutil.copy(d / "videos" / "b.mp4", v / "b.mp4")
    damaged_copy(d / "videos" / "a.mp4", v / "broken.mp4")
    code = main(["track-set", str(v), "-m", str(d / "A.npz"), "-o", str(tmp_path / "o"),
                 "--workers", "0"])  # fmt: skip
    err = capsys.readouterr().err
    assert code == 1
    assert (tmp_path / "o" / "b.csv").read_bytes() == (d / "tracks" / "b.csv").read_bytes()
    lines = [ln for ln in err.splitlines() if ln.strip()]
    assert lines == [
        f"studio: error: broken: {v / 'broken.mp4'}: its video stream contains no frames"
    ]


def test_manifest_csv_gives_each_video_its_model(e2e, tmp_path):
    d = e2e
    m = tmp_path / "people.csv"
    m.write_text(f"video,model\n{d / 'videos' / 'a.mp4'},{d / 'A.npz'}\n"
                 f"{d / 'videos' / 'c.mp4'},{d / 'A.npz'}\n")  # fmt: skip
    assert (
        main(["track-set", "--manifest", str(m), "-o", str(tmp_path / "o"), "--workers", "0"]) == 0
    )
    for k in "ac":
        assert (tmp_path / "o" / f"{k}.csv").read_bytes() == (
            d / "tracks" / f"{k}.csv"
        ).read_bytes()
    assert not (tmp_path / "o" / "b.csv").exists()
    assert main(["track-set", str(d / "videos"), "--manifest", str(m), "-o", "x"]) == 2


def test_killed_half_way_then_resumed_redoes_only_the_missing_jobs(e2e, tmp_path):
    d = e2e
    v = tmp_path / "v"
    v.mkdir()
    for i in range(4):
        shutil.copy(d / "videos" / f"{'abc'[i % 3]}.mp4", v / f"clip{i}.mp4")
    out = tmp_path / "o"
    cmd = [sys.executable, "-m", "studio.cli.main", "track-set", str(v), "-m", str(d / "A.npz"),
           "-o", str(out), "--workers", "0", "-q"]  # fmt: skip
    proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        deadline = time.monotonic() + 120
        while time.monotonic() < deadline and proc.poll() is None:
            if read_stamp(out / "clip0.csv.json") is not None:
                break
            time.sleep(0.02)
    finally:
        os.kill(proc.pid, signal.SIGKILL)
        proc.wait()
    done = [i for i in range(4) if read_stamp(out / f"clip{i}.csv.json") is not None]
    assert 0 in done and len(done) < 4, done  # killed half-way
    # the manifest the killed run left lists every job, the unfinished ones pending
    _, jobs = read_manifest(out / "track-set.manifest.json")
    assert len(jobs) == 4 and jobs[-1]["status"] == "pending"
    before = {i: (out / f"clip{i}.csv").stat().st_mtime_ns for i in done}
    assert (
        main(["track-set", str(v), "-m", str(d / "A.npz"), "-o", str(out), "--workers", "0"]) == 0
    )
    _, jobs = read_manifest(out / "track-set.manifest.json")
    assert [j["status"] for j in jobs] == ["skipped" if i in done else "ok" for i in range(4)]
    assert {i: (out / f"clip{i}.csv").stat().st_mtime_ns for i in done} == before
    for i in range(4):
        ref = d / "tracks" / f"{'abc'[i % 3]}.csv"
        assert (out / f"clip{i}.csv").read_bytes() == ref.read_bytes()
        assert jobs[i]["output_sha256"] == file_sha256(ref)


def test_help_and_the_slurm_job_script(capsys):
    with pytest.raises(SystemExit):
        main(["label", "--help"])
    assert "NON-COMMERCIAL" in capsys.readouterr().out
    assert main(["export-set", "x.json", "--cluster", "slurm", "--slurm-cores", "4",
                 "--slurm-queue", "short", "--print-job-script"]) == 0  # fmt: skip
    script = capsys.readouterr().out
    assert "#SBATCH -p short" in script and "--nworkers 4" in script


def test_an_export_condition_with_a_missing_track_fails_alone(e2e, tmp_path, capsys):
    d = e2e
    spec = json.loads((d / "stimuli.json").read_text())
    spec["inputs"][1]["track"] = str(tmp_path / "gone.csv")
    spec["output_dir"] = str(tmp_path / "out")
    (d / "missing.json").write_text(json.dumps(spec))  # beside the inputs it names
    assert main(["export-set", str(d / "missing.json"), "--workers", "0"]) == 1
    err = [ln for ln in capsys.readouterr().err.splitlines() if ln.strip()]
    assert len(err) == 2 and all(str(tmp_path / "gone.csv") in ln for ln in err), err
    man = json.loads((tmp_path / "out" / "missing.manifest.json").read_text())
    assert [c["status"] for c in man["conditions"]] == ["ok", "ok", "failed", "failed"]
    for c in man["conditions"][:2]:
        assert Path(c["path"]).read_bytes() == (d / "stimuli" / Path(c["path"]).name).read_bytes()
