"""The export names a loaded model's file in its record the first time (``model_file``).

The batch engine hands each export the worker's cached model objects; the export's record
named no file for them, and the engine re-wrote the record afterwards with the path and
hash. ``export_video(..., model_file=, target_model_file=)`` takes the file (and the hash
the caller knows) so the record is right as written.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from studio.core.synthetic import SyntheticFace
from studio.io.model_file import load_model
from studio.io.video import file_sha256
from studio.pipeline import export as E
from studio.pipeline.batch import Job
from tests.pipeline.export_inputs import save_person, talking_video

W, H, N, FPS = 96, 80, 3, 25


@pytest.fixture(scope="module")
def inputs(tmp_path_factory):
    d = tmp_path_factory.mktemp("export_model_file")
    for name, seed in (("A", 0), ("B", 5)):
        save_person(
            d / f"{name}.npz",
            SyntheticFace.create(seed),
            n_images=8,
            seed=seed + 1,
            shape_modes=3,
            appearance_modes=4,
            person=name,
        )
    pts = talking_video(
        d / "src.mp4",
        SyntheticFace.create(0),
        N,
        (W, H),
        FPS,
        amplitude=0.3,
        step=0.5,
        scale=40.0,
        n_modes=3,
    )
    np.save(d / "src.npy", pts)
    return d


def _export(d: Path, name: str, **kw):
    settings = kw.pop("settings", {})
    res = E.export_video(
        d / "src.mp4",
        kw.pop("model"),
        d / "src.npy",
        d / name,
        E.ExportSettings.from_dict({"crf": 0, **settings}),
        renderer="cpu",
        **kw,
    )
    return json.loads(res.record_path.read_text(encoding="utf-8"))


def _file(path: Path) -> dict:
    return {"path": str(path.resolve()), "sha256": file_sha256(path)}


def _named(rec: dict | None) -> dict | None:
    return None if rec is None else {"path": rec["path"], "sha256": rec["sha256"]}


def test_a_loaded_model_with_its_file_is_recorded_as_the_file_itself(inputs):
    d = inputs
    a = load_model(d / "A.npz")
    by_file = _export(d, "file.mp4", model=d / "A.npz")
    assert _named(by_file["model"]) == _file(d / "A.npz")
    loaded = _export(d, "loaded.mp4", model=a, model_file=d / "A.npz")
    assert loaded["model"] == by_file["model"]  # fingerprint, person, modes ... too
    bare = _export(d, "bare.mp4", model=a)  # no file given: none named
    assert _named(bare["model"]) == {"path": None, "sha256": None}
    # a hash the caller knows is recorded as given (the batch's cache key), not re-hashed
    told = _export(d, "told.mp4", model=a, model_file=(str(d / "A.npz"), "ab" * 32))
    assert _named(told["model"]) == {"path": str((d / "A.npz").resolve()), "sha256": "ab" * 32}


def test_the_target_models_file_too(inputs):
    d = inputs
    a, b = load_model(d / "A.npz"), load_model(d / "B.npz")
    copy = {"transfer_target": "B", "transfer_mode": "copy"}
    rec = _export(
        d,
        "copy.mp4",
        model=a,
        model_file=d / "A.npz",
        target_model=b,
        target_model_file=d / "B.npz",
        settings=copy,
    )
    assert _named(rec["model"]) == _file(d / "A.npz")
    assert _named(rec["target_model"]) == _file(d / "B.npz")
    # without a transfer the target is not used, and not recorded
    rec = _export(d, "own.mp4", model=a, target_model=b, target_model_file=d / "B.npz")
    assert rec["target_model"] is None


def test_model_file_only_with_a_loaded_model(inputs):
    with pytest.raises(ValueError, match="model_file names the file of a loaded model"):
        _export(inputs, "x.mp4", model=inputs / "A.npz", model_file=inputs / "A.npz")


def test_the_batch_jobs_record_is_right_as_the_export_writes_it(inputs, monkeypatch):
    """The batch runner's export writes the model files and their hashes into the record
    itself: the record as export_video left it is the record the job ends with."""
    from studio.pipeline.export import sets

    d = inputs
    first = {}
    real = sets.export_video

    def export_and_keep(*a, **kw):
        res = real(*a, **kw)
        first["record"] = json.loads(res.record_path.read_text(encoding="utf-8"))
        return res

    monkeypatch.setattr(sets, "export_video", export_and_keep)
    out = d / "job.mp4"
    job = Job(
        key="job",
        kind="export",
        runner="studio.pipeline.export.sets:run_export_job",
        output=str(out),
        record=str(out.with_suffix(".json")),
        inputs={
            "video": str(d / "src.mp4"),
            "model": str(d / "A.npz"),
            "track": str(d / "src.npy"),
            "target": str(d / "B.npz"),
        },
        params={"settings": {"crf": 0, "transfer_target": "B"}, "renderer": "cpu"},
    )
    hashes = {"model": file_sha256(d / "A.npz"), "target": file_sha256(d / "B.npz")}
    sets.run_export_job(job, hashes)
    rec = first["record"]
    assert _named(rec["model"]) == _file(d / "A.npz")
    assert _named(rec["target_model"]) == _file(d / "B.npz")
    assert json.loads(out.with_suffix(".json").read_text(encoding="utf-8")) == rec
