"""The batch engine (studio.pipeline.batch) on generated clips: label, track sets, export
sets; serial and Dask runs byte-identical; resume; one failing job; the manifest."""

from __future__ import annotations

import json
import os
from pathlib import Path

import numpy as np
import pytest

from studio.errors import Cancelled
from studio.io.files import file_sha256
from studio.pipeline import autolandmark
from studio.pipeline.batch import (
    BatchError,
    EngineOptions,
    SlurmOptions,
    execute,
    read_manifest,
    read_stamp,
    run_jobs,
)
from studio.pipeline.batch.track_set import plan_track_jobs, read_track_manifest, track_set

from .batch_helpers import N_FRAMES, damaged_copy, true_points, write_clips

needs_predictor = pytest.mark.skipif(
    not autolandmark.available(), reason="dlib 68-point predictor not installed"
)
SERIAL = EngineOptions(workers=0)


@pytest.fixture(scope="module")
def world(tmp_path_factory):
    """Three clips, a training folder labelled from clip a, and the model built from it."""
    if not autolandmark.available():
        pytest.skip("dlib 68-point predictor not installed")
    from studio.cli.main import main
    from studio.pipeline.batch.label import label_video

    d = tmp_path_factory.mktemp("batch")
    clips = write_clips(d / "videos")
    label = label_video(clips["a"], d / "train", 6)
    assert main(["build", str(d / "train"), "-o", str(d / "A.npz")]) == 0
    return d, clips, label


@pytest.fixture(scope="module")
def cluster():
    """One cluster for the module: the engine's own LocalCluster (what ``workers=2`` starts:
    2 single-threaded worker processes, the engine's worker environment and settings)."""
    from distributed import Client

    from studio.pipeline.batch.engine import local_cluster

    with local_cluster(2) as c, Client(c) as client:
        yield client


# ---------------------------------------------------------------------------- label
@needs_predictor
def test_label_writes_diverse_frames_with_landmarks_near_the_truth(world):
    from studio.io.landmarks import read_landmark_folder

    d, clips, res = world
    assert len(res.frames) == 6 and len(set(res.frames)) == 6
    assert all(0 <= f < N_FRAMES for f in res.frames)
    assert res.labelled == res.frames and res.no_face == []
    folder = read_landmark_folder(d / "train")
    assert sorted(folder) == sorted(p.stem for p in res.images)
    for f in res.frames:
        pts = folder[f"a_{f:06d}"]
        err = np.linalg.norm(pts - true_points(0, f), axis=1).mean()
        assert err < 3.0, (f, err)  # dlib on a 60-pixel face; the truth is the renderer's
    rec = json.loads((d / "train" / "label.json").read_text())
    assert rec["frames"] == res.frames and rec["video_sha256"] == file_sha256(clips["a"])
    assert "non-commercial" in rec["licence"]


# ---------------------------------------------------------------------------- track sets
def _bytes(paths):
    return [Path(p).read_bytes() for p in paths]


@needs_predictor
def test_second_run_skips_current_jobs_and_redoes_changed_ones(world):
    d, clips, _ = world
    out = d / "ts_resume"
    videos = [clips["a"], clips["b"], clips["c"]]
    first = track_set(out, videos, d / "A.npz", engine=SERIAL)
    assert first.n_ok == 3
    mtimes = {p.name: p.stat().st_mtime_ns for p in out.glob("*.csv")}
    again = track_set(out, videos, d / "A.npz", engine=SERIAL)
    assert [e["status"] for e in again.entries] == ["skipped"] * 3
    assert {p.name: p.stat().st_mtime_ns for p in out.glob("*.csv")} == mtimes
    # a damaged output and a missing one are redone; the third stays
    good_b = (out / "b.csv").read_bytes()
    with open(out / "b.csv", "ab") as f:
        f.write(b"0")
    (out / "c.csv").unlink()
    third = track_set(out, videos, d / "A.npz", engine=SERIAL)
    assert [e["status"] for e in third.entries] == ["skipped", "ok", "ok"]
    assert (out / "b.csv").read_bytes() == good_b
    # --force redoes everything
    assert track_set(out, videos, d / "A.npz", engine=SERIAL, force=True).n_ok == 3


@needs_predictor
def test_track_jobs_stream_their_rows_instead_of_holding_the_track(world, monkeypatch):
    """A corpus holds hour-long videos: a track job must write its CSV row by row (as `studio
    track` does, constant memory) and never build the whole in-memory Track."""
    import studio.pipeline.track as track_mod

    def whole_track(*args, **kwargs):
        raise AssertionError("a batch track job built the whole track in memory")

    monkeypatch.setattr(track_mod, "track_video", whole_track)
    d, clips, _ = world
    out = d / "ts_stream"
    res = track_set(out, [clips["a"]], d / "A.npz", engine=SERIAL)
    assert [e["status"] for e in res.entries] == ["ok"], res.entries
    assert (out / "a.csv").stat().st_size > 0


def test_a_changed_input_redoes_its_job(world, tmp_path):
    d, clips, _ = world
    v = tmp_path / "v"
    v.mkdir()
    for k in "ab":
        (v / f"{k}.mp4").write_bytes(clips[k].read_bytes())
    track_set(tmp_path / "out", [v], d / "A.npz", engine=SERIAL)
    (v / "b.mp4").write_bytes(clips["c"].read_bytes())  # b's video replaced
    r = track_set(tmp_path / "out", [v], d / "A.npz", engine=SERIAL)
    assert [e["status"] for e in r.entries] == ["skipped", "ok"]
    # the same videos in another folder: still current (hashes, not paths)
    v.rename(tmp_path / "moved")
    r2 = track_set(tmp_path / "out", [tmp_path / "moved"], d / "A.npz", engine=SERIAL)
    assert [e["status"] for e in r2.entries] == ["skipped", "skipped"]
    # a changed setting redoes them
    r3 = track_set(tmp_path / "out", [tmp_path / "moved"], d / "A.npz", engine=SERIAL,
                   detector="haar")  # fmt: skip
    assert [e["status"] for e in r3.entries] == ["ok", "ok"]


@needs_predictor
def test_cancel_stops_the_batch_and_the_next_run_completes_it(world, tmp_path):
    d, clips, _ = world
    videos = [clips["a"], clips["b"], clips["c"]]
    seen = []

    def cancel():
        return len(seen) > 0 and seen[-1][0] >= 1

    with pytest.raises(Cancelled):
        track_set(
            tmp_path / "out",
            videos,
            d / "A.npz",
            engine=SERIAL,
            progress=lambda i, n: seen.append((i, n)),
            cancel=cancel,
        )
    _, jobs = read_manifest(tmp_path / "out" / "track-set.manifest.json")
    assert [e["status"] for e in jobs] == ["ok", "cancelled", "cancelled"]
    r = track_set(tmp_path / "out", videos, d / "A.npz", engine=SERIAL)
    assert [e["status"] for e in r.entries] == ["skipped", "ok", "ok"]


def test_plans_refuse_what_cannot_work(tmp_path):
    clips = write_clips(tmp_path / "v", ("a",))
    (tmp_path / "w").mkdir()
    (tmp_path / "w" / "a.mkv").write_bytes(clips["a"].read_bytes())
    model = tmp_path / "M.npz"
    model.write_bytes(b"x")
    with pytest.raises(BatchError, match="a.csv; rename one"):
        plan_track_jobs(tmp_path / "o", [clips["a"], tmp_path / "w"], model)
    with pytest.raises(BatchError, match="no such video or folder"):
        plan_track_jobs(tmp_path / "o", [tmp_path / "nope.mp4"], model)
    with pytest.raises(BatchError, match="either a model"):
        plan_track_jobs(tmp_path / "o", [clips["a"]])
    with pytest.raises(BatchError, match="no such model file"):
        plan_track_jobs(tmp_path / "o", [clips["a"]], tmp_path / "none.npz")
    (tmp_path / "empty").mkdir()
    with pytest.raises(BatchError, match="holds no videos"):
        plan_track_jobs(tmp_path / "o", [tmp_path / "empty"], model)


def test_track_manifest_csv(tmp_path):
    m = tmp_path / "set.csv"
    m.write_text("video,model,init\nv/a.mp4,A.npz,\n/abs/b.mp4, B.npz ,b.pts\n")
    rows = read_track_manifest(m)
    assert rows == [
        (tmp_path / "v" / "a.mp4", tmp_path / "A.npz", None),
        (Path("/abs/b.mp4"), tmp_path / "B.npz", tmp_path / "b.pts"),
    ]
    m.write_text("video,person\na.mp4,x\n")
    with pytest.raises(BatchError, match=r"set.csv, line 1: the header must be"):
        read_track_manifest(m)
    m.write_text("video,model\na.mp4\n")
    with pytest.raises(BatchError, match=r"line 2: has 1 fields"):
        read_track_manifest(m)
    m.write_text("video,model\n,A.npz\n")
    with pytest.raises(BatchError, match=r"line 2: the video and the model"):
        read_track_manifest(m)
    with pytest.raises(BatchError, match="no such manifest"):
        read_track_manifest(tmp_path / "none.csv")


# ---------------------------------------------------------------------------- engine
def test_jobs_with_one_output_are_refused(tmp_path):
    from studio.pipeline.batch import Job

    a = Job("a", "t", "x:y", str(tmp_path / "o.csv"), str(tmp_path / "o.json"))
    b = Job("b", "t", "x:y", str(tmp_path / "o.csv"), str(tmp_path / "o2.json"))
    with pytest.raises(BatchError, match="would both write"):
        run_jobs([a, b], SERIAL, None)


def test_a_runner_that_raises_fails_its_job_only(tmp_path):
    from studio.pipeline.batch import Job

    jobs = [
        Job(
            k,
            "test",
            f"{__name__}:_runner",
            str(tmp_path / f"{k}.txt"),
            str(tmp_path / f"{k}.json"),
            params={"fail": k == "b"},
        )  # fmt: skip
        for k in "abc"
    ]
    r = run_jobs(jobs, SERIAL, tmp_path / "m.json")
    assert [e["status"] for e in r.entries] == ["ok", "failed", "ok"]
    assert r.entries[1]["error"] == "RuntimeError: job b broke"
    assert (tmp_path / "a.txt").read_text() == "a" and not (tmp_path / "b.txt").exists()
    e = execute(jobs[0])
    assert e["status"] == "skipped" and e["output_sha256"] == file_sha256(tmp_path / "a.txt")


def _runner(job, hashes, cancel):
    """A test job: writes its key into its output, or raises."""
    from studio.io.atomic import write_json_atomic, write_text_atomic

    if job.params.get("fail"):
        raise RuntimeError(f"job {job.key} broke")
    write_text_atomic(job.output, job.key)
    write_json_atomic(job.record, {"format": "test"})
    return {"written": True}


def test_engine_options_and_the_slurm_job_script():
    from studio.pipeline.batch import default_workers, make_slurm_cluster

    assert EngineOptions().describe() == {"engine": "dask local", "workers": default_workers()}
    assert EngineOptions(workers=0).serial
    assert EngineOptions(scheduler="tcp://h:8786").describe()["scheduler"] == "tcp://h:8786"
    with pytest.raises(BatchError, match="unknown cluster"):
        EngineOptions(cluster="pbs")
    with pytest.raises(BatchError, match="not both"):
        EngineOptions(cluster="slurm", scheduler="tcp://h:1")
    opts = SlurmOptions(
        jobs=50, cores=16, memory="32GB", walltime="02:00:00", queue="cpu", account="psy",
        job_extra=("--constraint=avx2",), prologue=("module load ffmpeg",),
    )  # fmt: skip
    cluster = make_slurm_cluster(opts, scale=False)
    try:
        script = cluster.job_script()
    finally:
        cluster.close()
    for line in (
        "#SBATCH -p cpu",
        "#SBATCH -A psy",
        "#SBATCH --cpus-per-task=16",
        "#SBATCH -t 02:00:00",
        "#SBATCH --constraint=avx2",
        "module load ffmpeg",
        "--nworkers 16",
        "--nthreads 1",
    ):
        assert line in script, line


def test_a_scheduler_that_is_not_there_is_a_one_line_error():
    with pytest.raises(BatchError, match="cannot reach the Dask scheduler at tcp://127.0.0.1:9"):
        run_jobs([], EngineOptions(scheduler="tcp://127.0.0.1:9", connect_timeout=1), None)


# ---------------------------------------------------------------------------- export sets
def _set(d: Path, name: str, **extra) -> Path:
    spec = {
        "format": "studio-export-set",
        "version": 1,
        "inputs": [
            {"video": "videos/a.mp4", "track": "ts_serial/a.csv"},
            {"video": "videos/b.mp4", "track": "ts_serial/b.csv"},
        ],
        "model": "A.npz",
        "output_dir": f"{name}_out",
        "renderer": "cpu",
        "conditions": {"shape_gain": [1.5]},
        **extra,
    }
    p = d / f"{name}.json"
    p.write_text(json.dumps(spec))
    return p


def test_one_set_one_render_mode(tmp_path):
    from studio.pipeline.export import ExportError, read_export_set

    spec = {
        "format": "studio-export-set",
        "version": 1,
        "video": "a.mp4",
        "model": "A.npz",
        "track": "a.csv",
        "conditions": {"render": ["video", "model"], "shape_gain": [1.0]},
    }
    p = tmp_path / "set.json"
    p.write_text(json.dumps(spec))
    with pytest.raises(ExportError, match="one render mode for all its conditions"):
        read_export_set(p)
    spec["conditions"] = {"shape_gain": [0.5, 1.0]}
    spec["settings"] = {"render": "model"}
    p.write_text(json.dumps(spec))
    _, conds = read_export_set(p)
    assert [c.settings["render"] for c in conds] == ["model", "model"]
    spec["inputs"] = [{"video": "x.mp4"}]
    p.write_text(json.dumps(spec))
    _, conds = read_export_set(p)
    assert conds[0].video == str(tmp_path / "x.mp4") and conds[0].track == str(tmp_path / "a.csv")
    spec["inputs"] = []
    p.write_text(json.dumps(spec))
    with pytest.raises(ExportError, match="'inputs' must be a non-empty list"):
        read_export_set(p)


@needs_predictor
def test_quick_resume_reads_no_file_and_trusts_size_and_time(world, tmp_path, monkeypatch):
    import studio.io.files
    from studio.pipeline.batch import jobs as J

    d, clips, _ = world
    v = tmp_path / "v"
    v.mkdir()
    for k in "ab":
        (v / f"{k}.mp4").write_bytes(clips[k].read_bytes())
    track_set(tmp_path / "out", [v], d / "A.npz", engine=SERIAL)

    def no_reading(path, *a, **k):
        raise AssertionError(f"{path} was read")

    J._HASHES.clear()
    with monkeypatch.context() as m:
        m.setattr(studio.io.files, "file_sha256", no_reading)
        r = track_set(tmp_path / "out", [v], d / "A.npz", engine=SERIAL, quick=True)
    assert [e["status"] for e in r.entries] == ["skipped", "skipped"]
    # b's content replaced with c's, size and time kept: quick misses it, a full check not
    b = v / "b.mp4"
    st = b.stat()
    data = (clips["c"].read_bytes() + b"\0" * st.st_size)[: st.st_size]  # b's size
    b.write_bytes(data)
    os.utime(b, ns=(st.st_atime_ns, st.st_mtime_ns))
    J._HASHES.clear()
    quick = track_set(tmp_path / "out", [v], d / "A.npz", engine=SERIAL, quick=True)
    assert [e["status"] for e in quick.entries] == ["skipped", "skipped"]
    full = track_set(tmp_path / "out", [v], d / "A.npz", engine=SERIAL)
    assert full.entries[0]["status"] == "skipped" and full.entries[1]["status"] != "skipped"


# ---------------------------------------------------------------------------- Dask runs
# Last in the module and together, so the module's cluster lives only while they run (an idle
# cluster costs CPU: its processes' event loops tick).


@needs_predictor
def test_track_set_serial_and_dask_are_byte_identical_and_as_studio_track(world, cluster):
    from studio.io.model_file import load_model
    from studio.pipeline.track import track_video, write_track_csv

    d, clips, _ = world
    videos = [clips["a"], clips["b"], clips["c"]]
    serial = track_set(d / "ts_serial", videos, d / "A.npz", engine=SERIAL)
    par = track_set(d / "ts_dask", [d / "videos"], d / "A.npz", client=cluster)
    assert [e["status"] for e in serial.entries] == ["ok"] * 3
    assert [e["status"] for e in par.entries] == ["ok"] * 3
    names = [f"{k}.csv" for k in "abc"]
    assert _bytes(d / "ts_serial" / n for n in names) == _bytes(d / "ts_dask" / n for n in names)
    # what `studio track` computes: the same two pipeline calls in this process
    ref = write_track_csv(d / "ref_b.csv", track_video(clips["b"], load_model(d / "A.npz")))
    assert ref.read_bytes() == (d / "ts_dask" / "b.csv").read_bytes()
    # the manifest: every job with status, time, worker and the output's hash
    head, jobs = read_manifest(d / "ts_dask" / "track-set.manifest.json")
    assert head["finished"] is True and head["counts"] == {"ok": 3}
    workers = set()
    for e, n in zip(jobs, names):
        assert Path(e["output"]) == d / "ts_dask" / n
        assert e["output_sha256"] == file_sha256(d / "ts_dask" / n)
        assert e["seconds"] > 0 and e["worker"]
        assert read_stamp(e["record"])["output_sha256"] == e["output_sha256"]
        workers.add(e["worker"])
    assert not any("pid" in w for w in workers)  # ran in the Dask workers


@needs_predictor
def test_a_damaged_video_fails_alone_with_its_message(world, cluster, tmp_path):
    d, clips, _ = world
    bad = damaged_copy(clips["a"], tmp_path / "bad.mp4")
    junk = tmp_path / "junk.mp4"
    junk.write_bytes(b"this is not a video " * 20)
    r = track_set(tmp_path / "out", [bad, clips["b"], junk], d / "A.npz", client=cluster)
    st = {e["key"]: e for e in r.entries}
    assert st["b"]["status"] == "ok" and (tmp_path / "out" / "b.csv").exists()
    for key, path in (("bad", bad), ("junk", junk)):
        assert st[key]["status"] == "failed"
        assert str(path) in st[key]["error"]
        assert "Traceback" not in st[key]["error"]
    head, _ = read_manifest(tmp_path / "out" / "track-set.manifest.json")
    assert head["counts"] == {"ok": 1, "failed": 2}
    # the failed jobs are not stamped: a second run tries them again
    r2 = track_set(tmp_path / "out", [bad, clips["b"], junk], d / "A.npz", engine=SERIAL)
    assert [e["status"] for e in r2.entries] == ["failed", "skipped", "failed"]


@needs_predictor
def test_models_are_loaded_once_per_worker(world, cluster, tmp_path):
    """4 jobs of one model on the module's 2 workers: every worker that ran jobs loaded the
    model exactly once (one of them ran at least two: the cache was hit)."""
    from studio.pipeline.batch.jobs import model_loads

    d, clips, _ = world
    v = tmp_path / "v"
    v.mkdir()
    for i in range(4):
        (v / f"clip{i}.mp4").write_bytes(clips["abc"[i % 3]].read_bytes())
    model = tmp_path / "M.npz"  # a path no worker has loaded yet
    model.write_bytes((d / "A.npz").read_bytes())
    before = cluster.run(model_loads)
    r = track_set(tmp_path / "out", [v], model, client=cluster)
    assert r.n_ok == 4
    after = cluster.run(model_loads)
    names = {a: w["name"] for a, w in cluster.scheduler_info()["workers"].items()}
    jobs = {a: sum(e["worker"].endswith(f"/{n}") for e in r.entries) for a, n in names.items()}
    assert sum(jobs.values()) == 4 and max(jobs.values()) >= 2, jobs
    assert {a: after[a] - before[a] for a in after} == {a: int(k > 0) for a, k in jobs.items()}


@needs_predictor
def test_export_set_many_videos_serial_and_dask_identical_then_resumed(world, cluster):
    from studio.pipeline.export import export_set, iter_manifest, read_export_set, reproduce

    d, clips, _ = world
    if not (d / "ts_serial" / "b.csv").exists():
        track_set(d / "ts_serial", [clips["a"], clips["b"]], d / "A.npz", engine=SERIAL)
    _, conds = read_export_set(_set(d, "s1", conditions={"shape_gain": [0.5, 1.5]}))
    assert [c.out_path.name for c in conds] == [
        "a_shape_gain0.5.mp4",
        "a_shape_gain1.5.mp4",
        "b_shape_gain0.5.mp4",
        "b_shape_gain1.5.mp4",
    ]
    assert [Path(c.video).name for c in conds] == ["a.mp4", "a.mp4", "b.mp4", "b.mp4"]
    seen = []
    m1 = export_set(_set(d, "s1"), workers=0, progress=lambda i, n: seen.append((i, n)))
    assert seen[0] == (0, 2) and seen[-1] == (2, 2)
    m2 = export_set(_set(d, "s2"), client=cluster)
    e1, e2 = list(iter_manifest(m1)), list(iter_manifest(m2))
    assert [e["status"] for e in e1 + e2] == ["ok"] * 4
    for a, b in zip(e1, e2):
        assert Path(a["path"]).read_bytes() == Path(b["path"]).read_bytes()
        assert a["sha256"] == b["sha256"] == file_sha256(b["path"]) == b["output_sha256"]
    assert not any("pid" in e["worker"] for e in e2)
    # the record names the model file (loaded once per worker) so reproduce works
    rec = json.loads(Path(e2[1]["record"]).read_text())
    assert rec["model"]["sha256"] == file_sha256(d / "A.npz")
    assert rec["model"]["path"] == str((d / "A.npz").resolve())
    again = reproduce(e2[1]["record"], d / "again.mp4", renderer="cpu")
    assert again.path.read_bytes() == Path(e2[1]["path"]).read_bytes()
    # resume: one stimulus deleted, one condition added; only the missing ones are made
    Path(e2[0]["path"]).unlink()
    m3 = export_set(_set(d, "s2", conditions={"shape_gain": [1.5, 2.0]}), workers=0)
    st = [(Path(e["path"]).name, e["status"]) for e in iter_manifest(m3)]
    assert st == [
        ("a_shape_gain1.5.mp4", "ok"),
        ("a_shape_gain2.mp4", "ok"),
        ("b_shape_gain1.5.mp4", "skipped"),
        ("b_shape_gain2.mp4", "ok"),
    ]
    assert Path(e2[0]["path"]).read_bytes() == Path(e1[0]["path"]).read_bytes()


def test_env_is_single_threaded_in_workers(cluster):
    """Dask's nanny gives each worker process one BLAS/OpenMP thread (the engine relies on
    it: N single-threaded processes, not N processes each as wide as the machine)."""
    env = cluster.run(lambda: os.environ.get("OMP_NUM_THREADS"))
    assert set(env.values()) == {"1"}


@needs_predictor
def test_cancel_on_dask_stops_the_rest_and_the_next_run_finishes_it(world, cluster, tmp_path):
    d, clips, _ = world
    v = tmp_path / "v"
    v.mkdir()
    for i in range(6):
        (v / f"clip{i}.mp4").write_bytes(clips["abc"[i % 3]].read_bytes())
    seen = []
    with pytest.raises(Cancelled):
        track_set(
            tmp_path / "out",
            [v],
            d / "A.npz",
            client=cluster,
            progress=lambda i, n: seen.append(i),
            cancel=lambda: bool(seen) and seen[-1] >= 1,
        )
    head, jobs = read_manifest(tmp_path / "out" / "track-set.manifest.json")
    status = [e["status"] for e in jobs]
    assert head["finished"] is True and set(status) <= {"ok", "cancelled"}
    assert 1 <= status.count("ok") < 6, status
    r = track_set(tmp_path / "out", [v], d / "A.npz", engine=SERIAL)
    for before, e in zip(status, r.entries):
        # a job that was running when the batch was cancelled may still have finished
        assert e["status"] == "skipped" if before == "ok" else e["status"] in ("ok", "skipped")
    assert r.count("ok") >= 1 and len(list((tmp_path / "out").glob("*.csv"))) == 6
