"""Seeded fuzzing of every reader: byte flips, truncation at every tenth of the file,
wrong shapes, NaN/inf. Each damaged file either reads as a sane result or raises the
reader's own StudioError naming the file; nothing else (no numpy, zlib or KeyError
traceback, no hang), and an inconsistent model is refused at load."""

from __future__ import annotations

import io
import json
import zipfile
from pathlib import Path

import numpy as np
import pytest

from studio.document.project import load_project
from studio.errors import LandmarkFileError, ModelFileError, ProjectFileError
from studio.io.landmarks import read_landmarks
from studio.io.model_file import load_model
from studio.pipeline.track import TrackFileError, read_track_csv

FIX = Path(__file__).resolve().parents[1] / "io" / "fixtures" / "landmarks"


def damaged(data: bytes, seed: int, n_flips: int) -> list[tuple[str, bytes]]:
    """Truncations at every tenth of the file, then ``n_flips`` variants with 1-3 bytes
    XOR-ed with a random non-zero value (seeded)."""
    out = [(f"cut at {k}/10", data[: k * len(data) // 10]) for k in range(10)]
    rng = np.random.default_rng(seed)
    for i in range(n_flips):
        b = bytearray(data)
        for pos in rng.integers(0, len(b), rng.integers(1, 4)):
            b[pos] ^= int(rng.integers(1, 256))
        out.append((f"flip {i}", bytes(b)))
    return out


def check(path: Path, error: type, read, sane) -> str:
    """Read ``path``: either ``sane(result)`` holds, or ``error`` names the file."""
    try:
        result = read(path)
    except error as e:
        assert str(e).startswith(str(path)), str(e)
        assert "\n" not in str(e)
        return "refused"
    assert sane(result), path
    return "read"


def _sane_points(n):
    return lambda p: p.shape == (n, 2) and np.all(np.isfinite(p))


# ----------------------------------------------------------------------------- landmarks
@pytest.mark.parametrize("name", ["300vw.pts", "menpo_v2.ljson", "menpo_v1.ljson"])
def test_fuzzed_landmark_files(tmp_path, name):
    good = (FIX / name).read_bytes()
    seen = set()
    for _label, data in damaged(good, seed=len(name), n_flips=80):
        p = tmp_path / f"v{Path(name).suffix}"
        p.write_bytes(data)
        seen.add(check(p, LandmarkFileError, read_landmarks, lambda a: a.ndim == 2
                       and a.shape[1] == 2 and np.all(np.isfinite(a))))  # fmt: skip
    assert "refused" in seen  # (a flip inside a number's digits may still read)


@pytest.mark.parametrize(
    "name, old, new",
    [
        ("a.pts", "101.125", "nan"),
        ("a.pts", "101.125", "inf"),
        ("a.pts", "101.125", "1e999"),
        ("a.ljson", "201.5", "NaN"),
        ("a.ljson", "201.5", "Infinity"),
        ("a.ljson", "201.5", "-1e400"),
    ],
)
def test_non_finite_coordinates_are_refused(tmp_path, name, old, new):
    src = FIX / ("300vw.pts" if name.endswith(".pts") else "menpo_v2.ljson")
    text = src.read_text(encoding="utf-8")
    if name.endswith(".ljson"):
        old = json.dumps(json.loads(text)["landmarks"]["points"][0][0])
    assert old in text
    p = tmp_path / name
    p.write_text(text.replace(old, new, 1), encoding="utf-8")
    with pytest.raises(LandmarkFileError, match="not finite|not a number") as e:
        read_landmarks(p)
    assert str(e.value).startswith(str(p))


# ----------------------------------------------------------------------------- track CSV
def test_fuzzed_track_csv(inputs, tmp_path):
    good = inputs.track.read_bytes()
    side = inputs.track.with_name(inputs.track.name + ".json").read_bytes()
    n = read_track_csv(inputs.track).n_points
    seen = set()
    for _label, data in damaged(good, seed=5, n_flips=60):
        p = tmp_path / "t.csv"
        p.write_bytes(data)
        (tmp_path / "t.csv.json").write_bytes(side)
        seen.add(check(p, TrackFileError, read_track_csv,
                       lambda t: t.n_points == n and len(t.frame_index) == t.n_frames))  # fmt: skip
    assert seen == {"read", "refused"}


def test_fuzzed_track_sidecar(inputs, tmp_path):
    good = inputs.track.read_bytes()
    side = inputs.track.with_name(inputs.track.name + ".json").read_bytes()
    for _label, data in damaged(side, seed=6, n_flips=30):
        p = tmp_path / "t.csv"
        p.write_bytes(good)
        (tmp_path / "t.csv.json").write_bytes(data)
        try:
            t = read_track_csv(p)
        except TrackFileError as e:
            assert str(e).startswith(str(p)), str(e)  # the sidecar's name starts with it
            continue
        assert isinstance(t.meta, dict)


@pytest.mark.parametrize("token", ["nan", "inf", "-inf", "NaN"])
def test_non_finite_track_fields_are_refused(inputs, tmp_path, token):
    lines = inputs.track.read_text(encoding="utf-8").splitlines()
    fields = lines[3].split(",")
    fields[4] = token  # x_0 of the third frame
    lines[3] = ",".join(fields)
    p = tmp_path / "t.csv"
    p.write_text("\n".join(lines) + "\n", encoding="utf-8")
    with pytest.raises(TrackFileError, match=r"t\.csv, line 4: 'x_0' is not finite"):
        read_track_csv(p)


# ----------------------------------------------------------------------------- models
def _sane_model(m):
    # the arrays agree: synthesis and projection run without a numpy error
    app = m.appearance
    lam = app.project(app.instance(np.ones(app.n_modes)))
    pts = m.shape_instance(np.ones(m.n_shape_modes))
    return lam.shape == (app.n_modes,) and pts.shape == (m.template.n_points, 2)


def test_fuzzed_model_file(inputs, tmp_path):
    good = inputs.model.read_bytes()
    outcomes = []
    for _label, data in damaged(good, seed=7, n_flips=40):
        p = tmp_path / "m.npz"
        p.write_bytes(data)
        outcomes.append(check(p, ModelFileError, load_model, _sane_model))
    assert "refused" in outcomes and outcomes[:10] == ["refused"] * 10  # every cut


def _arrays(path: Path) -> dict[str, np.ndarray]:
    with np.load(path, allow_pickle=False) as z:
        return {k: z[k] for k in z.files}


def _write_npz(path: Path, arrays: dict, compressed: bool = True) -> None:
    (np.savez_compressed if compressed else np.savez)(path, **arrays)


def test_fuzzed_uncompressed_model_file(inputs, tmp_path):
    """Stored (not deflated) members: flips reach the .npy headers and the numbers; the CRC
    check catches them."""
    src = tmp_path / "stored.npz"
    _write_npz(src, _arrays(inputs.model), compressed=False)
    good = src.read_bytes()
    outcomes = []
    for _label, data in damaged(good, seed=8, n_flips=40):
        p = tmp_path / "m.npz"
        p.write_bytes(data)
        outcomes.append(check(p, ModelFileError, load_model, _sane_model))
    assert outcomes.count("refused") >= 45


def _mutations(A: dict, header: dict):
    """(label, arrays, expected words in the message) of inconsistent models."""
    comp = "appearance.seg0.components"
    yield "one mode fewer", {comp: A[comp][:-1]}, ["appearance.seg0.components", "shape"]
    yield "shape one mode fewer", {"shape.pca.variances": A["shape.pca.variances"][:-1]}, [
        "shape.pca.variances"]  # fmt: skip
    yield "int mean", {"shape.mean": A["shape.mean"].astype(np.int64)}, ["dtype"]
    bad = A["shape.pca.components"].copy()
    bad[0, 3] = np.nan
    yield "NaN", {"shape.pca.components": bad}, ["NaN or infinite"]
    bad = A["appearance.seg0.variances"].copy()
    bad[1] = np.inf
    yield "inf", {"appearance.seg0.variances": bad}, ["NaN or infinite"]
    bad = A["appearance.seg0.pixel_index"].copy()
    bad[-1] = 10**7
    yield "pixel outside", {"appearance.seg0.pixel_index": bad}, ["outside the mesh"]
    yield "pixels missing", {"appearance.seg0.pixel_index": A["appearance.seg0.pixel_index"][1:],
                             "appearance.seg0.mean": A["appearance.seg0.mean"][3:],
                             comp: A[comp][:, 3:]}, ["cover"]  # fmt: skip
    yield "points", {"shape.mean": A["shape.mean"][:-1]}, ["shape.mean"]
    ap = "training.appearance_params"
    yield "training columns", {ap: A[ap][:, :-1]}, [ap]
    yield "level grey/colour", {"level0.seg0.mean": np.tile(A["level0.seg0.mean"], 3)}, [
        "level0.seg0.mean"]  # fmt: skip
    h = json.loads(json.dumps(header))
    h["appearance"]["segments"][0]["n_modes"] += 1
    yield "header modes", {"meta.json": np.array(json.dumps(h))}, ["components"]
    h = json.loads(json.dumps(header))
    h["appearance"]["base_shape"] = [10**6, 10**6]
    yield "huge base", {"meta.json": np.array(json.dumps(h))}, ["base_shape"]
    h = json.loads(json.dumps(header))
    h["fit_levels"] = "none"
    yield "header type", {"meta.json": np.array(json.dumps(h))}, ["fit_levels"]
    h = json.loads(json.dumps(header))
    h["shape"]["total_variance"] = float("nan")
    yield "NaN header", {"meta.json": np.array(json.dumps(h))}, ["total_variance"]


def test_inconsistent_models_are_refused_at_load(inputs, tmp_path):
    A = _arrays(inputs.model)
    header = json.loads(str(A["meta.json"]))
    labels = []
    for label, change, words in _mutations(A, header):
        p = tmp_path / "bad.npz"
        _write_npz(p, {**A, **change})
        with pytest.raises(ModelFileError) as e:
            load_model(p)
        msg = str(e.value)
        assert msg.startswith(str(p)), (label, msg)
        for w in words:
            assert w in msg, (label, msg)
        labels.append(label)
    assert len(labels) == 14


def test_archive_errors_name_the_file(inputs, tmp_path):
    good = inputs.model.read_bytes()
    # a member's deflate stream damaged in its middle, its CRC left as it was
    with zipfile.ZipFile(io.BytesIO(good)) as zf:
        info = max(zf.infolist(), key=lambda i: i.compress_size)
    h = info.header_offset  # the local header's own name and extra lengths
    start = (
        h
        + 30
        + int.from_bytes(good[h + 26 : h + 28], "little")
        + int.from_bytes(good[h + 28 : h + 30], "little")
    )
    for k, what in ((info.compress_size // 2, "zlib or CRC"), (4, "deflate header")):
        b = bytearray(good)
        for j in range(8):
            b[start + k + j] ^= 0x5A
        p = tmp_path / "bad.npz"
        p.write_bytes(bytes(b))
        with pytest.raises(ModelFileError, match=r"bad\.npz: damaged archive") as e:
            load_model(p)
        assert info.filename in str(e.value), what
    p = tmp_path / "cut.npz"
    p.write_bytes(good[: len(good) // 2])
    with pytest.raises(ModelFileError, match=r"cut\.npz: damaged model file: the archive is "
                       "truncated"):  # fmt: skip
        load_model(p)


# ----------------------------------------------------------------------------- projects
def test_fuzzed_project_files(inputs, tmp_path):
    j_good = inputs.project.read_bytes()
    npz = inputs.project.with_name(inputs.project.name.replace(".json", ".npz"))
    n_good = npz.read_bytes()
    outcomes = []
    for which, good in (("json", j_good), ("npz", n_good)):
        for _label, data in damaged(good, seed=9 if which == "json" else 10, n_flips=40):
            j, n = tmp_path / "s.studio.json", tmp_path / "s.studio.npz"
            j.write_bytes(data if which == "json" else j_good)
            n.write_bytes(data if which == "npz" else n_good)
            try:
                doc = load_project(j)
            except ProjectFileError as e:
                assert str(e).startswith((str(j), str(n))), str(e)
                outcomes.append("refused")
                continue
            assert doc.n_points == 68 and len(doc.clips) <= 1
            outcomes.append("read")
    assert outcomes.count("refused") >= 50 and "read" in outcomes


def test_project_arrays_with_inf_or_wrong_shape(inputs, tmp_path):
    from studio.document.project import _npz_bytes, _sha256

    npz = inputs.project.with_name(inputs.project.name.replace(".json", ".npz"))
    A = _arrays(npz)
    meta = json.loads(inputs.project.read_text(encoding="utf-8"))
    cases = []
    bad = A["clip0.points"].copy()
    bad[0, 3, 1] = np.inf
    cases.append(({"clip0.points": bad}, "contains inf"))
    cases.append(({"clip0.points": A["clip0.points"][:, :-1]}, "has shape"))
    frames = A["clip0.frames"].astype(np.float32) + 0.5
    cases.append(({"clip0.frames": frames}, "'clip0.frames' must be whole numbers"))
    for change, words in cases:
        data = _npz_bytes({**A, **change})
        m = dict(meta, arrays=dict(meta["arrays"], sha256=_sha256(data), size=len(data)))
        j, n = tmp_path / "s.studio.json", tmp_path / "s.studio.npz"
        j.write_text(json.dumps(m), encoding="utf-8")
        n.write_bytes(data)
        with pytest.raises(ProjectFileError, match=words) as e:
            load_project(j)
        assert str(e.value).startswith((str(j), str(n)))
