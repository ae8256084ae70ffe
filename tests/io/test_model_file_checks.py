"""The model loader's checks of the header's ``format`` and ``version`` (issue 12): a
file that is not a studio model, or whose version is not a whole number >= 1, is refused
with a ModelFileError naming the file and the problem; a newer version asks for an update.
The damaged headers are written by the test itself (plain npz, no studio writer)."""

from __future__ import annotations

import json

import numpy as np
import pytest

from studio.errors import ModelFileError, StudioError
from studio.io.model_file import load_model, read_header, save_model


@pytest.fixture(scope="module")
def saved(synthetic_model, tmp_path_factory):
    path = tmp_path_factory.mktemp("model") / "ok.npz"
    save_model(path, synthetic_model)
    with np.load(path, allow_pickle=False) as z:
        arrays = {k: z[k] for k in z.files}
    return path, arrays


def _with_header(tmp_path, arrays, name, **changes):
    header = json.loads(str(arrays["meta.json"]))
    for k, v in changes.items():
        if v is KeyError:
            header.pop(k)
        else:
            header[k] = v
    out = dict(arrays)
    out["meta.json"] = np.array(json.dumps(header))
    path = tmp_path / name
    np.savez(path, **out)
    return path


def test_the_unchanged_file_loads(saved):
    path, _ = saved
    assert read_header(path)["format"] == "studio-aam" and read_header(path)["version"] == 2
    load_model(path)


@pytest.mark.parametrize(
    "fmt",
    ["studio-track", "studio-aam2", "STUDIO-AAM", "", None, 1, ["studio-aam"], KeyError],
)
def test_another_format_is_refused(saved, tmp_path, fmt):
    path = _with_header(tmp_path, saved[1], "fmt.npz", format=fmt)
    for read in (read_header, load_model):
        with pytest.raises(ModelFileError) as e:
            read(path)
        msg = str(e.value)
        assert "fmt.npz" in msg and "not a studio model file" in msg
        assert isinstance(e.value, StudioError)


@pytest.mark.parametrize("version", [1.0, 1.5, "1", True, False, 0, -1, None, [1], KeyError])
def test_a_version_that_is_not_a_whole_number_from_1_is_refused(saved, tmp_path, version):
    path = _with_header(tmp_path, saved[1], "ver.npz", version=version)
    for read in (read_header, load_model):
        with pytest.raises(ModelFileError) as e:
            read(path)
        msg = str(e.value)
        assert "ver.npz" in msg and "damaged model header" in msg
        shown = "None" if version is KeyError else repr(version)
        assert f"version {shown}" in msg


@pytest.mark.parametrize("version", [3, 17])
def test_a_newer_version_asks_for_an_update(saved, tmp_path, version):
    path = _with_header(tmp_path, saved[1], "new.npz", version=version)
    with pytest.raises(ModelFileError) as e:
        load_model(path)
    msg = str(e.value)
    assert "new.npz" in msg and f"version {version} is newer" in msg and "update" in msg


def test_a_header_that_is_not_an_object_is_refused(saved, tmp_path):
    out = dict(saved[1])
    out["meta.json"] = np.array(json.dumps(["format", "studio-aam"]))
    np.savez(tmp_path / "list.npz", **out)
    with pytest.raises(ModelFileError, match="not a JSON object") as e:
        load_model(tmp_path / "list.npz")
    assert "list.npz" in str(e.value)


# ---------------------------------------------------------------------------- arrays
def _with_arrays(tmp_path, arrays, name, **changes):
    out = dict(arrays)
    for k, v in changes.items():
        k = k.replace("__", ".")
        if v is None:
            out.pop(k)
        else:
            out[k] = v
    path = tmp_path / name
    np.savez(path, **out)
    return path


def _damage_cases(arrays):
    mean = arrays["shape.mean"]
    var = arrays["shape.pca.variances"]
    idx = arrays["appearance.seg0.pixel_index"]
    return [
        ("missing", {"shape__mean": None}, "missing arrays ['shape.mean']"),
        ("shape", {"shape__mean": mean[:-1]}, "array 'shape.mean' has shape"),
        ("dtype", {"shape__mean": mean.astype(np.int64)}, "expected floating point"),
        (
            "nan",
            {"shape__mean": np.where(np.arange(mean.size).reshape(mean.shape) == 3, np.nan, mean)},
            "NaN",
        ),
        ("negative", {"shape__pca__variances": -var}, "negative variances"),
        (
            "index dtype",
            {"appearance__seg0__pixel_index": idx.astype(np.float64)},
            "expected integers",
        ),
        ("outside", {"appearance__seg0__pixel_index": idx + 10**7}, "points outside the mesh"),
        ("repeats", {"appearance__seg0__pixel_index": np.r_[idx[:-1], idx[:1]]}, "repeats pixels"),
    ]


@pytest.mark.parametrize("case", range(8))
def test_a_damaged_array_is_named_with_the_file(saved, tmp_path, case):
    """Each damaged array: a ModelFileError naming the file, the array and the problem
    (never a numpy error later)."""
    _, arrays = saved
    label, changes, words = _damage_cases(arrays)[case]
    path = _with_arrays(tmp_path, arrays, f"bad-{case}.npz", **changes)
    with pytest.raises(ModelFileError) as e:
        load_model(path)
    msg = str(e.value)
    assert f"bad-{case}.npz" in msg and "damaged model file" in msg, (label, msg)
    assert words in msg, (label, msg)


def test_a_pickled_header_is_refused_without_unpickling(saved, tmp_path):
    """An object array (what a pickle would carry) in place of the text header."""
    out = dict(saved[1])
    out["meta.json"] = np.array([{"format": "studio-aam"}], dtype=object)
    np.savez(tmp_path / "pickled.npz", **out)
    for read in (read_header, load_model):
        with pytest.raises(ModelFileError) as e:
            read(tmp_path / "pickled.npz")
        assert "pickled.npz" in str(e.value)
        assert "text entry" not in str(e.value)  # refused by np.load, before any unpickling
