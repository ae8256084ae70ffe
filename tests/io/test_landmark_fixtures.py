"""Landmark files as the field's tools write them (tests/io/fixtures/landmarks, made by
make_landmark_fixtures.py): 300-VW's ``version: 1.0`` with CRLF, 300-W, a BOM with
trailing blanks, menpo's LJSON v1-3; and a training folder whose odd file is named."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from studio.core.template import load_template
from studio.errors import LandmarkFileError
from studio.io.landmarks import read_landmark_folder, read_landmarks, write_landmarks

FIX = Path(__file__).resolve().parent / "fixtures" / "landmarks"


def expected() -> np.ndarray:
    # the generator's formula, computed here independently of it
    i = np.arange(68)
    return np.stack([100.125 + 1.5 * i, 200.5 + 2.25 * (i % 17)], axis=1)


@pytest.mark.parametrize(
    "name", ["300vw.pts", "300w.pts", "bom_blanks.pts", "menpo_v1.ljson", "menpo_v2.ljson",
             "menpo_v3.ljson"],
)  # fmt: skip
def test_fixture_reads_exactly(name):
    pts = read_landmarks(FIX / name, load_template("ibug68"))
    np.testing.assert_allclose(pts, expected(), rtol=0, atol=1e-12)


def test_fixtures_are_written_as_the_tools_write_them():
    vw = (FIX / "300vw.pts").read_bytes()
    assert vw.startswith(b"version: 1.0\r\nn_points: 68\r\n{\r\n") and vw.endswith(b"}\r\n")
    assert vw.count(b"\r\n") == 72 and vw.count(b"\n") == 72
    assert (FIX / "bom_blanks.pts").read_bytes().startswith(b"\xef\xbb\xbfversion: 1  \n")
    assert not (FIX / "300w.pts").read_bytes().endswith(b"\n")


@pytest.mark.parametrize("version", ["1", "1.0", "1.00"])
def test_pts_versions_accepted(tmp_path, version):
    p = tmp_path / "a.pts"
    p.write_bytes(f"version: {version}\r\nn_points: 1\r\n{{\r\n2 3\r\n}}\r\n".encode())
    np.testing.assert_array_equal(read_landmarks(p), [[1.0, 2.0]])


@pytest.mark.parametrize("version", ["2", "1.1", "0", "one"])
def test_other_pts_versions_refused(tmp_path, version):
    p = tmp_path / "a.pts"
    p.write_text(f"version: {version}\nn_points: 1\n{{\n2 3\n}}\n")
    with pytest.raises(LandmarkFileError, match=r"a\.pts, line 1: unsupported .pts version"):
        read_landmarks(p)


def test_folder_names_the_file_with_the_odd_point_count(tmp_path):
    rng = np.random.default_rng(3)
    for k in range(5):
        (tmp_path / f"f{k}.png").write_bytes(b"")
        n = 67 if k == 3 else 68
        write_landmarks(tmp_path / f"f{k}.pts", rng.uniform(0, 99, (n, 2)))
    with pytest.raises(LandmarkFileError) as e:
        read_landmark_folder(tmp_path)
    msg = str(e.value)
    assert msg.startswith(str(tmp_path / "f3.pts") + ": has 67 points, but 4 other")
    assert "have 68" in msg and "[67, 68]" not in msg


def test_folder_with_several_odd_files_names_them(tmp_path):
    rng = np.random.default_rng(4)
    for k in range(6):
        (tmp_path / f"f{k}.png").write_bytes(b"")
        write_landmarks(tmp_path / f"f{k}.pts", rng.uniform(0, 99, (5 if k % 3 else 6, 2)))
    with pytest.raises(LandmarkFileError, match=r"f0\.pts: has 6 points, but 4 other .* have 5; "
                       r"1 more files differ too: f3\.pts"):  # fmt: skip
        read_landmark_folder(tmp_path)
