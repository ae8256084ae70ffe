import json
import zipfile

import numpy as np
import pytest

from studio.core.template import delaunay_template
from studio.errors import ModelFileError
from studio.io.model_file import MODEL_VERSION, load_model, read_header, save_model


def test_round_trip_is_exact(tmp_path, synthetic_segmented_model):
    m = synthetic_segmented_model
    path = tmp_path / "person.model"  # exactly the path given, no extension added
    save_model(path, m)
    assert path.exists() and not (tmp_path / "person.model.npz").exists()
    m2 = load_model(path, template=m.template)
    np.testing.assert_array_equal(m2.shape.mean, m.shape.mean)
    np.testing.assert_array_equal(m2.shape.components, m.shape.components)
    assert m2.appearance.segment_names == m.appearance.segment_names
    for a, b in zip(m.appearance.segments, m2.appearance.segments):
        np.testing.assert_array_equal(a.pca.components, b.pca.components)
        np.testing.assert_array_equal(a.pixel_index, b.pixel_index)
    np.testing.assert_array_equal(m2.base.mask, m.base.mask)
    assert len(m2.fit_levels) == len(m.fit_levels)
    np.testing.assert_array_equal(m2.fit_levels[0].appearance.mean, m.fit_levels[0].appearance.mean)
    np.testing.assert_array_equal(m2.training_shape_params, m.training_shape_params)
    assert m2.template.fingerprint() == m.template.fingerprint()
    assert m2.meta["person"] == "synthetic"


def test_file_holds_no_pickles(tmp_path, synthetic_model):
    path = save_model(tmp_path / "m.npz", synthetic_model)
    with np.load(path, allow_pickle=False) as z:
        for k in z.files:
            assert z[k].dtype != object


def _rewrite_header(src, dst, change):
    with np.load(src, allow_pickle=False) as z:
        arrays = {k: z[k] for k in z.files}
    h = json.loads(str(arrays["meta.json"]))
    change(h)
    arrays["meta.json"] = np.array(json.dumps(h))
    np.savez(dst, **arrays)


def test_newer_version_is_a_clear_error(tmp_path, synthetic_model):
    src = save_model(tmp_path / "m.npz", synthetic_model)
    dst = tmp_path / "newer.npz"
    _rewrite_header(src, dst, lambda h: h.update(version=MODEL_VERSION + 1))
    with pytest.raises(ModelFileError, match=rf"newer.npz.*version {MODEL_VERSION + 1} is newer"):
        load_model(dst)


def test_other_template_is_a_clear_error(tmp_path, synthetic_model):
    path = save_model(tmp_path / "m.npz", synthetic_model)
    other = delaunay_template(np.random.default_rng(0).uniform(0, 100, (58, 2)), name="photo58")
    with pytest.raises(ModelFileError, match=r"m.npz.*not the session's template 'photo58'"):
        load_model(path, template=other)


def test_damaged_files(tmp_path, synthetic_model):
    path = save_model(tmp_path / "m.npz", synthetic_model)
    data = path.read_bytes()
    trunc = tmp_path / "truncated.npz"
    trunc.write_bytes(data[: len(data) // 2])
    with pytest.raises(ModelFileError, match="truncated.npz"):
        load_model(trunc)
    junk = tmp_path / "junk.npz"
    junk.write_text("hello")
    with pytest.raises(ModelFileError, match="junk.npz.*not a readable model file"):
        load_model(junk)
    with pytest.raises(ModelFileError, match="no such model file"):
        load_model(tmp_path / "missing.npz")
    plain = tmp_path / "plain.npz"
    np.savez(plain, a=np.zeros(3))
    with pytest.raises(ModelFileError, match="no header"):
        read_header(plain)
    # an array removed from the archive
    gone = tmp_path / "gone.npz"
    with zipfile.ZipFile(path) as zin, zipfile.ZipFile(gone, "w") as zout:
        for item in zin.infolist():
            if item.filename != "shape.mean.npy":
                zout.writestr(item, zin.read(item.filename))
    with pytest.raises(ModelFileError, match=r"gone.npz.*missing arrays.*shape.mean"):
        load_model(gone)
    # a pickled object array is refused, not executed
    evil = tmp_path / "evil.npz"
    _rewrite_header(path, evil, lambda h: None)
    with np.load(evil, allow_pickle=False) as z:
        arrays = {k: z[k] for k in z.files}
    arrays["shape.mean"] = np.array([object()], dtype=object)
    np.savez(evil, **arrays)
    with pytest.raises(ModelFileError, match="evil.npz"):
        load_model(evil)


def _assert_same_summary(got, want, where="summary"):
    if isinstance(want, dict):
        assert isinstance(got, dict) and got.keys() == want.keys(), where
        for k in want:
            _assert_same_summary(got[k], want[k], f"{where}.{k}")
    elif isinstance(want, list) and want and isinstance(want[0], (dict, list)):
        assert isinstance(got, list) and len(got) == len(want), where
        for i, (g, w) in enumerate(zip(got, want)):
            _assert_same_summary(g, w, f"{where}[{i}]")
    elif isinstance(want, float) or (
        isinstance(want, list) and want and all(isinstance(x, float) for x in want)
    ):
        np.testing.assert_allclose(got, want, rtol=1e-9, atol=1e-9, err_msg=where)
    else:
        assert got == want, where


def test_loads_the_version_1_model_fixture():
    """A model file written by model format version 1 (tests/io/fixtures/
    make_model_v1_fixture.py) loads, and its arrays mean what they meant."""
    from tests.io.fixtures.make_model_v1_fixture import EXPECTED, MODEL, summary

    header = read_header(MODEL)
    assert header["format"] == "studio-aam" and header["version"] == 1
    model = load_model(MODEL)
    _assert_same_summary(summary(model), json.loads(EXPECTED.read_text(encoding="utf-8")))
    # and it still works as a model: its own mean appearance projects to zero parameters
    lam = model.appearance.project(model.appearance.instance(None))
    np.testing.assert_allclose(lam, 0.0, atol=1e-9)
