"""The limit policy in the export: written in every record; a record written before
``gain_reference`` and ``limit_mode`` existed (version <= 2) reads as the mean with the
training-range clamp and reproduces the stimulus the old manipulation made, bit for bit
(the old manipulation: ``_old_frame`` of tests/core/test_limit_mode.py, 21103bd's rule
written out); ``studio export --limit-mode``."""

from __future__ import annotations

import argparse
import json

import numpy as np
import pytest

from studio.core import manipulate as M
from studio.core.synthetic import SyntheticFace
from studio.io.video import VideoReader
from studio.pipeline import export as E
from tests.core.test_limit_mode import _old_frame
from tests.pipeline.export_inputs import save_person, talking_video

W, H, N, FPS = 128, 112, 8, 25
LOUD = dict(shape_gain=3.0, appearance_gain=3.0, shape_mode_offsets=[2.5, -2.0])


@pytest.fixture(scope="module")
def data(tmp_path_factory):
    d = tmp_path_factory.mktemp("export_limit_mode")
    face = SyntheticFace.create(0)
    save_person(d / "A.npz", face, n_images=10, seed=1, shape_modes=4, appearance_modes=6)
    pts = talking_video(
        d / "src.mp4", face, N, (W, H), FPS, amplitude=1.5, step=0.7, scale=60.0, n_modes=4
    )
    np.save(d / "track.npy", pts)
    return d


def _export(d, out, settings):
    return E.export_video(
        d / "src.mp4", d / "A.npz", d / "track.npy", out, settings, renderer="cpu"
    )


def _frames(path):
    with VideoReader(path) as r:
        return [f.copy() for _, _, f in r.frames()]


def _old_manipulate_frame(model, p, lam, q, settings, state):
    """21103bd's manipulate_frame for a face without transfer or pose gain."""
    m = M.Manipulation.coerce(settings)
    assert state.transfer is None and state.alignment is None and m.pose_gain == 1.0
    p2, lam2 = _old_frame(model, m, np.asarray(p, float), np.asarray(lam, float), state.time_s)
    return p2, lam2, np.asarray(q, float)


def test_records_hold_the_limit_policy(data, tmp_path):
    s = E.ExportSettings(manipulation=M.Manipulation(limit_mode="training", **LOUD))
    res = _export(data, tmp_path / "t.mp4", s)
    rec = E.read_record(res.record_path)
    assert rec["version"] == E.EXPORT_VERSION == 3
    m = json.loads(res.record_path.read_text())["settings"]["manipulation"]
    assert (m["limit_mode"], m["gain_reference"]) == ("training", "neutral")
    assert E.ExportSettings.from_dict(rec["settings"]).manipulation.limit_mode == "training"


def test_an_old_record_reproduces_the_old_stimulus_bit_for_bit(data, tmp_path, monkeypatch):
    d = data
    with monkeypatch.context() as mp:
        mp.setattr(M, "manipulate_frame", _old_manipulate_frame)
        old = _export(
            d, tmp_path / "old.mp4", E.ExportSettings(manipulation=M.Manipulation(**LOUD))
        )
    # the record as version 2 wrote it: no gain_reference, no limit_mode
    rec = json.loads(old.record_path.read_text())
    rec["version"] = 2
    for k in ("gain_reference", "limit_mode"):
        rec["settings"]["manipulation"].pop(k)
    rec_path = tmp_path / "old.json"
    rec_path.write_text(json.dumps(rec))
    back = E.ExportSettings.from_dict(E.read_record(rec_path)["settings"]).manipulation
    assert (back.gain_reference, back.limit_mode) == ("mean", "training")

    again = E.reproduce(rec_path, tmp_path / "again.mp4")
    assert again.params_path.read_text() == old.params_path.read_text()
    a, b = _frames(old.path), _frames(again.path)
    assert len(a) == len(b) == N
    for x, y in zip(a, b):
        np.testing.assert_array_equal(x, y)
    # what it reproduces with is written out in the new record
    m = json.loads(again.record_path.read_text())["settings"]["manipulation"]
    assert (m["gain_reference"], m["limit_mode"]) == ("mean", "training")

    # the same settings under the new defaults give another stimulus (the test can fail)
    new = _export(d, tmp_path / "new.mp4", E.ExportSettings(manipulation=M.Manipulation(**LOUD)))
    assert new.params_path.read_text() != old.params_path.read_text()
    # and a version-2 record that has gain_reference (the first gain limits) keeps it
    rec["settings"]["manipulation"]["gain_reference"] = "neutral"
    rec_path.write_text(json.dumps(rec))
    back = E.ExportSettings.from_dict(E.read_record(rec_path)["settings"]).manipulation
    assert (back.gain_reference, back.limit_mode) == ("neutral", "gain")


def test_the_limit_bounds_every_exported_mode_under_training_only(data, tmp_path):
    """Parameters CSV at gain 3: within +-3 sd under "training", beyond under "gain"."""
    worst = {}
    for mode in ("training", "gain"):
        s = E.ExportSettings(render="model", manipulation=M.Manipulation(limit_mode=mode, **LOUD))
        res = _export(data, tmp_path / f"{mode}.mp4", s)
        rows = [r.split(",") for r in res.params_path.read_text().splitlines()[1:]]
        vals = np.array([[float(v) for v in r[6:]] for r in rows])
        worst[mode] = float(np.max(np.abs(vals)))
    assert worst["training"] <= 3.0 < worst["gain"]


def test_cli_limit_mode_and_old_records(data, tmp_path):
    from studio.cli import export as cli

    ap = argparse.ArgumentParser()
    cli.add_export_arguments(ap)
    base = "v.mp4 -m A.npz --track t.csv -o o.mp4".split()
    s = cli.settings_from_args(ap.parse_args([*base, "--limit-mode", "training"]))
    assert s.manipulation.limit_mode == "training"
    s = cli.settings_from_args(ap.parse_args([*base, "--gain-reference", "mean"]))
    assert (s.manipulation.gain_reference, s.manipulation.limit_mode) == ("mean", "gain")
    assert cli.settings_from_args(ap.parse_args(base)).manipulation.limit_mode == "gain"
    with pytest.raises(SystemExit):
        ap.parse_args([*base, "--limit-mode", "paper"])
    # --settings OLD.json: the old record's policy, unless the option overrides it
    res = _export(data, tmp_path / "r.mp4", E.ExportSettings(render="model"))
    rec = json.loads(res.record_path.read_text())
    rec["version"] = 2
    for k in ("gain_reference", "limit_mode"):
        rec["settings"]["manipulation"].pop(k)
    p = tmp_path / "old.json"
    p.write_text(json.dumps(rec))
    s = cli.settings_from_args(ap.parse_args([*base, "--settings", str(p)]))
    assert (s.manipulation.gain_reference, s.manipulation.limit_mode) == ("mean", "training")
    s = cli.settings_from_args(ap.parse_args([*base, "--settings", str(p), "--limit-mode", "gain"]))
    assert (s.manipulation.gain_reference, s.manipulation.limit_mode) == ("mean", "gain")
