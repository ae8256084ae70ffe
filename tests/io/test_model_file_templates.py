"""The fit levels' training appearance (``FitLevel.templates``) in model files: written
when present, read back exactly, absent in older files (which load with None)."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from studio.core.fitter import ProjectOutFitter
from studio.errors import ModelFileError
from studio.io.model_file import load_model, read_header, save_model

FIXTURE = Path(__file__).parent / "fixtures" / "model_v1.npz"


def test_templates_round_trip_exactly(tmp_path, synthetic_model):
    m = synthetic_model
    assert all(lv.templates is not None for lv in m.fit_levels)
    path = save_model(tmp_path / "m.npz", m)
    header = read_header(path)
    for i, lv in enumerate(m.fit_levels):
        assert header["fit_levels"][i]["n_templates"] == len(lv.templates)
        assert f"level{i}.templates" in header["arrays"]
    m2 = load_model(path)
    for a, b in zip(m.fit_levels, m2.fit_levels):
        np.testing.assert_array_equal(a.templates, b.templates)
        assert b.templates.dtype == np.float64


def test_a_model_without_templates_writes_none_and_loads_none(tmp_path, synthetic_model):
    m = synthetic_model
    saved = [lv.templates for lv in m.fit_levels]
    try:
        for lv in m.fit_levels:
            lv.templates = None
        path = save_model(tmp_path / "m.npz", m)
    finally:
        for lv, t in zip(m.fit_levels, saved):
            lv.templates = t
    header = read_header(path)
    assert not any("templates" in k for k in header["arrays"])
    assert all("n_templates" not in lv for lv in header["fit_levels"])
    assert all(lv.templates is None for lv in load_model(path).fit_levels)


def test_the_old_fixture_loads_without_templates_and_fits_without_restart():
    m = load_model(FIXTURE)
    assert all(lv.templates is None for lv in m.fit_levels)
    fitter = ProjectOutFitter(m)
    start = m.shape.instance(None, np.array([0.0, 0.0, 40.0, 40.0]))
    r = fitter.fit(np.full((120, 120), 128, np.uint8), start)
    assert fitter.restart_shape(r) is None and not r.restarted


def _rewrite(src: Path, dst: Path, change) -> None:
    with np.load(src, allow_pickle=False) as z:
        arrays = {k: z[k] for k in z.files}
    h = json.loads(str(arrays["meta.json"]))
    change(h, arrays)
    arrays["meta.json"] = np.array(json.dumps(h))
    np.savez(dst, **arrays)


def test_damaged_templates_are_named(tmp_path, synthetic_model):
    src = save_model(tmp_path / "m.npz", synthetic_model)
    k = len(synthetic_model.fit_levels[1].templates)

    def wrong_count(h, a):
        h["fit_levels"][1]["n_templates"] = k + 1

    _rewrite(src, tmp_path / "count.npz", wrong_count)
    with pytest.raises(ModelFileError, match=r"count.npz.*'level1.templates' has shape"):
        load_model(tmp_path / "count.npz")

    def not_a_count(h, a):
        h["fit_levels"][0]["n_templates"] = "many"

    _rewrite(src, tmp_path / "bad.npz", not_a_count)
    with pytest.raises(ModelFileError, match=r"bad.npz.*fit_levels\[0\].n_templates"):
        load_model(tmp_path / "bad.npz")

    def nan(h, a):
        a["level0.templates"] = a["level0.templates"].copy()
        a["level0.templates"][0, 0] = np.nan

    _rewrite(src, tmp_path / "nan.npz", nan)
    with pytest.raises(ModelFileError, match=r"nan.npz.*'level0.templates' holds NaN"):
        load_model(tmp_path / "nan.npz")
