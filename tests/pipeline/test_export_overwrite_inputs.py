"""An export never writes over one of its own inputs: the output, or its record's files
(OUT.json, OUT.params.csv), naming the source video, a model file, the track or the
background video is refused in one line naming the file, and the input stays
byte-identical (the export writes atomically: it would read the recording to its end and
then put the stimulus in its place)."""

from __future__ import annotations

import hashlib
import os
import subprocess
import sys

import numpy as np
import pytest

from studio.core.synthetic import SyntheticFace
from studio.pipeline import export as E
from tests.pipeline.export_inputs import save_person, talking_video

W, H, N, FPS = 128, 112, 6, 25


@pytest.fixture(scope="module")
def data(tmp_path_factory):
    d = tmp_path_factory.mktemp("export_overwrite")
    face = SyntheticFace.create(0)
    save_person(d / "A.npz", face, n_images=8, seed=1, shape_modes=3, appearance_modes=4)
    pts = talking_video(
        d / "src.mp4", face, N, (W, H), FPS, amplitude=0.6, step=0.4, scale=55.0, n_modes=3
    )
    np.save(d / "track.npy", pts)
    return d


def _md5(p):
    return hashlib.md5(p.read_bytes()).hexdigest()


def _export(d, out, **kw):
    return E.export_video(d / "src.mp4", d / "A.npz", d / "track.npy", out, renderer="cpu", **kw)


@pytest.mark.parametrize("name, what", [("src.mp4", "source video"), ("A.npz", "model")])
def test_an_output_naming_an_input_is_refused_and_the_input_kept(data, name, what):
    before = _md5(data / name)
    with pytest.raises(E.ExportError) as ei:
        _export(data, data / name)
    msg = str(ei.value)
    assert str(data / name) in msg and what in msg and "\n" not in msg
    assert _md5(data / name) == before


def test_the_same_file_under_another_name_is_refused(data, tmp_path):
    link = tmp_path / "again.mp4"
    os.symlink(data / "src.mp4", link)
    with pytest.raises(E.ExportError, match="source video"):
        _export(data, link)


def test_a_record_file_naming_the_track_is_refused(data, tmp_path):
    """OUT.params.csv of the output 'clip.mp4' is 'clip.params.csv': a track of that name
    would be replaced by the record. Without a record nothing replaces it, so the export
    goes on (and here fails on the track's content instead, which is not a track)."""
    track = tmp_path / "clip.params.csv"
    track.write_bytes(b"not a track\n")
    with pytest.raises(E.ExportError) as ei:
        E.export_video(data / "src.mp4", data / "A.npz", track, tmp_path / "clip.mp4")
    assert "track" in str(ei.value) and str(track) in str(ei.value)
    assert track.read_bytes() == b"not a track\n"
    with pytest.raises(Exception) as ei:
        E.export_video(data / "src.mp4", data / "A.npz", track, tmp_path / "clip.mp4", record=False)
    assert "would replace" not in str(ei.value)
    assert track.read_bytes() == b"not a track\n"


def test_the_cli_says_it_in_one_line_and_exits_nonzero(data):
    before = _md5(data / "src.mp4")
    code = "import sys\nfrom studio.cli.main import main\nsys.exit(main(sys.argv[1:]))\n"
    args = ["export", str(data / "src.mp4"), "-m", str(data / "A.npz"), "--track"]
    args += [str(data / "track.npy"), "-o", str(data / "src.mp4"), "--renderer", "cpu", "-q"]
    r = subprocess.run(
        [sys.executable, "-c", code, *args], capture_output=True, text=True, timeout=120
    )
    assert r.returncode != 0 and "Traceback" not in r.stderr
    lines = [ln for ln in r.stderr.splitlines() if ln.strip()]
    assert len(lines) == 1 and str(data / "src.mp4") in lines[0], r.stderr
    assert _md5(data / "src.mp4") == before
