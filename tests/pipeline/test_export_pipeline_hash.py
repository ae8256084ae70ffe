"""The settings record's hashes of the source (and background) video are computed beside
the export (:class:`studio.pipeline.export.stages.HashBeside`), not after it: the record is
the same, a hash that cannot be read is still one line naming the file, and a failed or
cancelled export leaves no hashing thread behind."""

from __future__ import annotations

import builtins
import hashlib
import json
import threading

import numpy as np
import pytest

import studio.io.files as F
import studio.pipeline.export.stages as ST
from studio.core.synthetic import SyntheticFace
from studio.errors import Cancelled, StudioError
from studio.pipeline import export as E
from studio.pipeline.export.stages import HashBeside
from tests.pipeline.export_inputs import save_person, talking_video

W, H, N, FPS = 160, 128, 12, 25


@pytest.fixture(scope="module")
def data(tmp_path_factory):
    d = tmp_path_factory.mktemp("export_hash")
    face = SyntheticFace.create(0)
    save_person(d / "A.npz", face, n_images=10, seed=1, shape_modes=4, appearance_modes=6)
    pts = talking_video(
        d / "src.mp4", face, N, (W, H), FPS, amplitude=0.8, step=0.4, scale=70.0, n_modes=4
    )
    np.save(d / "track.npy", pts)
    return d


def _export(d, out, **kw):
    s = E.ExportSettings(manipulation={"shape_gain": 1.5})
    return E.export_video(d / "src.mp4", d / "A.npz", d / "track.npy", out, s, renderer="cpu", **kw)


def _sha(path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


class _Gated:
    """A file whose reads wait for ``gate`` (the hash cannot end before it is set)."""

    def __init__(self, f, gate: threading.Event):
        self.f, self.gate = f, gate

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.f.close()

    def read(self, n):
        self.gate.wait(10)
        return self.f.read(n)


def test_the_record_holds_the_source_hash_computed_beside_the_export(data, monkeypatch):
    """The source's hash is still being read while the frames render (its reads wait for
    the last frame): it runs beside the export; the record holds the file's hash."""
    seen: list[set[str]] = []
    gate = threading.Event()
    real_open = builtins.open

    def progress(done, total):
        seen.append({t.name for t in threading.enumerate()})
        if done == total:
            gate.set()

    monkeypatch.setattr(ST, "HASH_BLOCK", 1024)  # several blocks for the small test video
    monkeypatch.setattr(F, "open", lambda p, mode: _Gated(real_open(p, mode), gate), raising=False)
    before = set(threading.enumerate())
    res = _export(data, data / "out.mp4", progress=progress)
    rec = json.loads(res.record_path.read_text(encoding="utf-8"))
    assert rec["source"]["sha256"] == _sha(data / "src.mp4")
    assert rec["output"]["sha256"] == _sha(data / "out.mp4")
    assert rec["track"]["sha256"] == _sha(data / "track.npy")
    assert rec["model"]["sha256"] == _sha(data / "A.npz")
    assert len(seen) == N and all("export-hash" in names for names in seen)
    assert [t for t in threading.enumerate() if t not in before and t.is_alive()] == []


def test_the_hash_runs_in_its_own_thread(tmp_path, monkeypatch):
    """HashBeside hashes in a thread named as given, block by block, as hashlib does whole."""
    path = tmp_path / "big.bin"
    path.write_bytes(np.random.default_rng(0).integers(0, 256, 50_000, dtype=np.uint8).tobytes())
    monkeypatch.setattr(ST, "HASH_BLOCK", 4096)
    names = []
    real_open = builtins.open

    def watched(p, *a, **kw):
        names.append(threading.current_thread().name)
        return real_open(p, *a, **kw)

    monkeypatch.setattr(F, "open", watched, raising=False)
    h = HashBeside(path, "hash-me")
    assert h.result() == _sha(path)
    assert names == ["hash-me"]


def test_a_stopped_hash_leaves_within_a_block(tmp_path, monkeypatch):
    path = tmp_path / "big.bin"
    path.write_bytes(bytes(200_000))
    monkeypatch.setattr(ST, "HASH_BLOCK", 1000)
    reads = []
    gate = threading.Event()
    real_open = builtins.open

    class Slow:
        def __init__(self, f):
            self.f = f

        def __enter__(self):
            return self

        def __exit__(self, *exc):
            self.f.close()

        def read(self, n):
            reads.append(n)
            gate.wait(5)  # the first block waits until the test has stopped the hash
            return self.f.read(n)

    monkeypatch.setattr(F, "open", lambda p, mode: Slow(real_open(p, mode)), raising=False)
    h = HashBeside(path, "hash-stop")
    h._stop.set()
    gate.set()
    h.stop()
    assert not h._beside._thread.is_alive()
    assert len(reads) == 1  # the stop is seen after the first block, not 200 blocks later


def test_an_unreadable_source_is_one_line_naming_it(data, monkeypatch):
    """The hash's read fails: the error is file_sha256's (one line, the file named), raised
    where the record is written, as before; no thread is left."""
    src = data / "src.mp4"
    real_open = builtins.open

    def refusing(p, mode="r", *a, **kw):
        if str(p) == str(src) and threading.current_thread().name.startswith("export-hash"):
            raise PermissionError(13, "Permission denied")
        return real_open(p, mode, *a, **kw)

    monkeypatch.setattr(F, "open", refusing, raising=False)
    before = set(threading.enumerate())
    with pytest.raises(StudioError) as e:
        _export(data, data / "refused.mp4")
    msg = str(e.value)
    assert "\n" not in msg and str(src) in msg and "cannot be read (Permission denied)" in msg
    assert not (data / "refused.json").exists()
    assert [t for t in threading.enumerate() if t not in before and t.is_alive()] == []


def test_a_cancelled_export_stops_its_hash(data, monkeypatch):
    monkeypatch.setattr(ST, "HASH_BLOCK", 64)
    before = set(threading.enumerate())
    with pytest.raises(Cancelled):
        _export(data, data / "cancelled.mp4", cancel=lambda: True)
    assert [t for t in threading.enumerate() if t not in before and t.is_alive()] == []
    assert not (data / "cancelled.mp4").exists()
