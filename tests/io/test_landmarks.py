"""Landmark files: .pts, .ljson, .csv round trips, conventions, and every bad-file message."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from studio.core.template import Template, load_template
from studio.errors import LandmarkFileError
from studio.io import landmarks as lm
from studio.io.landmarks import (
    read_landmark_folder,
    read_landmarks,
    register_format,
    write_landmark_folder,
    write_landmarks,
)

DATA = Path(__file__).resolve().parent / "data"
# what the hand-written fixtures hold, 0-based: (1, 1) in a .pts is the top-left pixel (0, 0)
FIXTURE = np.array([[0.0, 0.0], [9.5, 19.25], [639.0, 479.0]])


@pytest.fixture(scope="module")
def ibug() -> Template:
    return load_template("ibug68")


@pytest.fixture
def points() -> np.ndarray:
    rng = np.random.default_rng(3)
    return rng.uniform(0, 720, (68, 2))


def write(tmp_path: Path, name: str, text: str) -> Path:
    p = tmp_path / name
    p.write_text(text, encoding="utf-8")
    return p


def assert_error(path: Path, line: int, problem: str, template: Template | None = None) -> None:
    with pytest.raises(LandmarkFileError) as info:
        read_landmarks(path, template)
    msg = str(info.value)
    assert path.name in msg
    assert f"line {line}:" in msg, msg
    assert problem in msg, msg
    assert info.value.line == line and info.value.path == path


# ---------------------------------------------------------------- fixtures and conventions
@pytest.mark.parametrize("name", ["three_points.pts", "three_points.ljson", "three_points.csv"])
def test_hand_written_fixtures_read_as_0_based_x_y(name):
    pts = read_landmarks(DATA / name)
    assert pts.dtype == np.float64 and pts.shape == (3, 2)
    np.testing.assert_array_equal(pts, FIXTURE)


def test_pts_writer_adds_one(tmp_path):
    p = tmp_path / "out.pts"
    write_landmarks(p, FIXTURE)
    assert p.read_text() == "version: 1\nn_points: 3\n{\n1.0 1.0\n10.5 20.25\n640.0 480.0\n}\n"


def test_ljson_writer_stores_y_then_x_in_menpo_v2_layout(tmp_path, ibug, points):
    p = tmp_path / "out.ljson"
    write_landmarks(p, FIXTURE)
    d = json.loads(p.read_text())
    assert d["version"] == 2
    assert d["landmarks"]["points"] == [[0.0, 0.0], [19.25, 9.5], [479.0, 639.0]]
    assert d["labels"] == [{"label": "all", "mask": [0, 1, 2]}]
    assert "connectivity" not in d["landmarks"]
    # with a template: its groups as labels (covering every point) and its mesh edges
    write_landmarks(p, points, ibug)
    d = json.loads(p.read_text())
    assert [x["label"] for x in d["labels"]] == list(ibug.groups)
    assert sorted(i for x in d["labels"] for i in x["mask"]) == list(range(68))
    assert d["landmarks"]["connectivity"] == ibug.edges().tolist()


def test_csv_writer_names_points_from_the_template(tmp_path, ibug, points):
    p = tmp_path / "out.csv"
    write_landmarks(p, points, ibug)
    rows = p.read_text().splitlines()
    assert rows[0] == "name,x,y"
    assert rows[1] == f"jaw_0,{float(points[0, 0])!r},{float(points[0, 1])!r}"
    assert len(rows) == 69
    write_landmarks(p, FIXTURE)
    assert p.read_text() == "name,x,y\np0,0.0,0.0\np1,9.5,19.25\np2,639.0,479.0\n"


# ---------------------------------------------------------------- round trips
@pytest.mark.parametrize("ext", [".ljson", ".csv"])
def test_round_trip_is_exact(tmp_path, ibug, points, ext):
    for template in (None, ibug):
        p = tmp_path / f"face{ext}"
        write_landmarks(p, points, template)
        back = read_landmarks(p, template)
        np.testing.assert_array_equal(back, points)
        assert back.dtype == np.float64


def test_pts_round_trip_is_exact_up_to_the_one_pixel_shift(tmp_path, ibug, points):
    p = tmp_path / "face.pts"
    write_landmarks(p, points, ibug)
    back = read_landmarks(p, ibug)
    # (x + 1) is written exactly; only the +1 / -1 can round, by at most one ulp of 720
    np.testing.assert_allclose(back, points, rtol=0, atol=2 * np.spacing(720.0))
    quarter = np.round(points * 4) / 4  # pixel fractions survive exactly
    write_landmarks(p, quarter)
    np.testing.assert_array_equal(read_landmarks(p), quarter)


def test_writes_are_atomic_and_leave_no_temporary_files(tmp_path, points):
    p = tmp_path / "face.pts"
    write_landmarks(p, points)
    before = p.read_bytes()

    def broken_writer(path, pts, template):
        path.write_text("half a file")
        raise RuntimeError("disk full")

    register_format(".broken", lm.read_pts, broken_writer)
    try:
        with pytest.raises(RuntimeError):
            write_landmarks(tmp_path / "face.broken", points)
        with pytest.raises(LandmarkFileError, match="non-finite"):
            write_landmarks(p, np.full((68, 2), np.nan))
    finally:
        del lm._FORMATS[".broken"]
    assert p.read_bytes() == before
    assert sorted(x.name for x in tmp_path.iterdir()) == ["face.pts"]


def test_writer_refuses_points_that_do_not_fit_the_template(tmp_path, ibug):
    with pytest.raises(LandmarkFileError, match=r"67 points for template 'ibug68' \(68"):
        write_landmarks(tmp_path / "a.pts", np.zeros((67, 2)), ibug)
    with pytest.raises(LandmarkFileError, match="shape"):
        write_landmarks(tmp_path / "a.pts", np.zeros((68, 3)))


# ---------------------------------------------------------------- other LJSON versions
def test_ljson_versions_1_and_3_are_read(tmp_path):
    v1 = {"version": 1, "groups": [
        {"label": "a", "landmarks": [{"point": [0.0, 0.0]}, {"point": [19.25, 9.5]}]},
        {"label": "b", "landmarks": [{"point": [479, 639]}]},
    ]}  # fmt: skip
    np.testing.assert_array_equal(read_landmarks(write(tmp_path, "v1.ljson", json.dumps(v1))),
                                  FIXTURE)  # fmt: skip
    pts3 = [[0.0, 0.0], [19.25, 9.5], [479, 639]]
    v3 = {"version": 3, "groups": {
        "two": {"landmarks": {"points": pts3[:2]}, "labels": []},
        "PTS": {"landmarks": {"points": pts3, "connectivity": []}, "labels": []},
    }}  # fmt: skip
    p = write(tmp_path, "v3.ljson", json.dumps(v3, indent=1))
    three = Template("three", ("a", "b", "c"), np.array([[0, 1, 2]]))
    np.testing.assert_array_equal(read_landmarks(p, three), FIXTURE)  # the group that fits
    np.testing.assert_array_equal(read_landmarks(p), FIXTURE[:2])  # else the first group


# ---------------------------------------------------------------- bad .pts files
GOOD_PTS = "version: 1\nn_points: 3\n{\n1 1\n10.5 20.25\n640 480\n}\n"


@pytest.mark.parametrize(
    ("text", "line", "problem"),
    [
        ("", 1, "file is empty"),
        ("\n  \n", 1, "file is empty"),
        (GOOD_PTS.replace("n_points: 3", "n_points: 4"), 7, "n_points: 4 (line 2) but 3 points"),
        (GOOD_PTS.replace("10.5 20.25\n", ""), 6, "n_points: 3 (line 2) but 2 points"),
        (GOOD_PTS.replace("10.5 20.25", "nan 20.25"), 5, "'nan' is not finite"),
        (GOOD_PTS.replace("640 480", "640 inf"), 6, "'inf' is not finite"),
        (GOOD_PTS.replace("10.5 20.25", "10.5 2O.25"), 5, "'2O.25' is not a number"),
        (GOOD_PTS.replace("10.5 20.25", "10.5 20.25 3"), 5, "got 3 values"),
        (GOOD_PTS.replace("{\n", ""), 3, "missing '{'"),
        ("version: 1\nn_points: 3\n", 2, "no '{' line"),
        (GOOD_PTS.replace("}\n", ""), 6, "without a closing '}'"),
        (GOOD_PTS.replace("n_points: 3\n", ""), 2, "missing header 'n_points: N'"),
        (GOOD_PTS.replace("version: 1\nn_points: 3\n", ""), 1, "missing header"),
        (GOOD_PTS.replace("n_points: 3", "n_points: three"), 2, "'three' is not a whole"),
        (GOOD_PTS.replace("version: 1", "version: 2"), 1, "unsupported .pts version '2'"),
        (GOOD_PTS.replace("version: 1", "points follow"), 1, "unexpected header line"),
        (GOOD_PTS + "\n1 2\n", 9, "after the closing '}'"),
        (GOOD_PTS.replace("}", "} 1"), 7, "'}' alone"),
    ],
)
def test_bad_pts_files_name_the_file_line_and_problem(tmp_path, text, line, problem):
    assert_error(write(tmp_path, "face.pts", text), line, problem)


def test_pts_with_the_wrong_point_count_for_the_template(tmp_path, ibug):
    p = write(tmp_path, "face.pts", GOOD_PTS)
    assert_error(p, 2, "has 3 points but template 'ibug68' has 68", ibug)


def test_pts_reader_accepts_crlf_bom_and_spacing(tmp_path):
    text = "\ufeffversion: 1\r\nn_points:  3\r\n{\r\n  1 1\r\n10.5\t20.25\r\n\r\n640 480\r\n}\r\n"
    p = tmp_path / "win.pts"
    p.write_bytes(text.encode("utf-8"))
    np.testing.assert_array_equal(read_landmarks(p), FIXTURE)


def test_binary_file_is_refused(tmp_path):
    p = tmp_path / "face.pts"
    p.write_bytes(b"version: 1\nn_points: 3\n\xff\xfe\x00")
    assert_error(p, 3, "not a UTF-8 text file")


# ---------------------------------------------------------------- bad .ljson files
def ljson(points_text: str, extra: str = "") -> str:
    return (
        '{\n  "version": 2,\n  "labels": [],\n  "landmarks": {\n    "points": [\n'
        + points_text
        + "\n    ]"
        + extra
        + "\n  }\n}\n"
    )


GOOD_POINTS = "      [0.0, 0.0],\n      [19.25, 9.5],\n      [479, 639]"


@pytest.mark.parametrize(
    ("text", "line", "problem"),
    [
        ("", 1, "file is empty"),
        (ljson(GOOD_POINTS.replace("0.0],", "0.0]")), 7, "not valid JSON: Expecting ','"),
        ('{"version": 2,\n "landmarks": {"points": [[1, 2],]}}', 2, "not valid JSON"),
        (ljson(GOOD_POINTS.replace("19.25", "NaN")), 7, "coordinate nan is not finite"),
        (ljson(GOOD_POINTS.replace("639", "Infinity")), 8, "coordinate inf is not finite"),
        (ljson(GOOD_POINTS.replace("19.25", '"19.25"')), 7, 'coordinate "19.25" is not a'),
        (ljson(GOOD_POINTS.replace("19.25", "null")), 7, "point 1 is missing (null)"),
        (ljson(GOOD_POINTS.replace("[479, 639]", "[479]")), 8, "point 2 should be [y, x]"),
        (ljson("").replace('"version": 2,', '"version": 2, "x": 1,'), 5, "has no points"),
        (ljson(GOOD_POINTS).replace('  "version": 2,\n', ""), 1, "missing key 'version'"),
        (ljson(GOOD_POINTS).replace('"version": 2', '"version": 9'), 2, "unsupported LJSON"),
        ('{"version": 2,\n "labels": []}\n', 1, "missing key 'landmarks' in the top level"),
        ('{"version": 2,\n "landmarks":\n  {"pts": []}}', 3, "missing key 'points' in 'landm"),
        ('{"version": 2,\n "landmarks": {\n  "points": {}}}', 3, "'points' should be a list"),
        ('{"version": 3,\n "groups": []}', 2, "'groups' should be a dict"),
        ("[1, 2]", 1, "expected a JSON object"),
    ],
)
def test_bad_ljson_files_name_the_file_line_and_problem(tmp_path, text, line, problem):
    assert_error(write(tmp_path, "face.ljson", text), line, problem)


def test_ljson_with_the_wrong_point_count_for_the_template(tmp_path, ibug):
    p = write(tmp_path, "face.ljson", ljson(GOOD_POINTS))
    assert_error(p, 5, "has 3 points but template 'ibug68' has 68", ibug)


# ---------------------------------------------------------------- bad .csv files
GOOD_CSV = "name,x,y\ncorner,0,0\nmiddle,9.5,19.25\nfar,639,479\n"


@pytest.mark.parametrize(
    ("text", "line", "problem"),
    [
        ("", 1, "file is empty"),
        (GOOD_CSV.replace("name,x,y", "x,y"), 1, "header 'name,x,y'"),
        (GOOD_CSV.replace("name,x,y\n", ""), 1, "header 'name,x,y'"),
        ("name,x,y\n", 1, "no points"),
        (GOOD_CSV.replace("9.5,19.25", "9.5;19.25"), 3, "expected 3 values"),
        (GOOD_CSV.replace("19.25", "19,25"), 3, "expected 3 values"),
        (GOOD_CSV.replace("639", "six"), 4, "'six' is not a number"),
        (GOOD_CSV.replace("19.25", "NaN"), 3, "'NaN' is not finite"),
    ],
)
def test_bad_csv_files_name_the_file_line_and_problem(tmp_path, text, line, problem):
    assert_error(write(tmp_path, "face.csv", text), line, problem)


def test_csv_with_the_wrong_point_count_for_the_template(tmp_path, ibug):
    p = write(tmp_path, "face.csv", GOOD_CSV)
    assert_error(p, 1, "has 3 points but template 'ibug68' has 68", ibug)


def test_csv_names_may_be_quoted(tmp_path):
    p = write(tmp_path, "q.csv", 'Name, X ,y\n"a, b",0,0\nc,9.5, 19.25\n"d",639,479\n')
    np.testing.assert_array_equal(read_landmarks(p), FIXTURE)


# ---------------------------------------------------------------- registry
def test_unknown_extension_and_missing_file(tmp_path):
    with pytest.raises(LandmarkFileError, match=r"unknown landmark file type '\.txt'.*\.pts"):
        read_landmarks(tmp_path / "face.txt")
    with pytest.raises(LandmarkFileError, match="unknown landmark file type"):
        write_landmarks(tmp_path / "face", FIXTURE)
    with pytest.raises(LandmarkFileError, match="no such file") as info:
        read_landmarks(tmp_path / "absent.pts")
    assert "absent.pts" in str(info.value)


def test_a_new_format_is_one_reader_and_one_writer(tmp_path):
    def read_xy(path, template):
        return np.loadtxt(path, ndmin=2)

    def write_xy(path, pts, template):
        np.savetxt(path, pts, fmt="%.17g")

    register_format("XY", read_xy, write_xy, "plain x y rows")
    try:
        assert lm.landmark_formats()[".xy"] == "plain x y rows"
        p = tmp_path / "face.XY"
        write_landmarks(p, FIXTURE)
        np.testing.assert_array_equal(read_landmarks(p), FIXTURE)
        with pytest.raises(ValueError, match="already registered"):
            register_format(".xy", read_xy, write_xy)
        # the registry still checks what a reader returns against the template
        three = Template("three", ("a", "b", "c"), np.array([[0, 1, 2]]))
        p.write_text("1 2\n3 4\n")
        with pytest.raises(LandmarkFileError, match="has 2 points but template 'three' has 3"):
            read_landmarks(p, three)
    finally:
        del lm._FORMATS[".xy"]
    assert set(lm.landmark_formats()) == {".pts", ".ljson", ".csv"}


# ---------------------------------------------------------------- folders
def test_landmark_folder_pairs_images_with_their_files(tmp_path, ibug, points):
    for name in ["frame10.png", "frame2.JPG", "frame1.jpeg", "frame3.bmp", "notes.txt"]:
        (tmp_path / name).write_bytes(b"")
    write_landmarks(tmp_path / "frame10.pts", points, ibug)
    write_landmarks(tmp_path / "frame2.ljson", points + 1, ibug)
    write_landmarks(tmp_path / "frame1.pts", points + 2, ibug)
    write_landmarks(tmp_path / "orphan.pts", points, ibug)  # no image: not a training pair
    write_landmarks(tmp_path / "frame3.csv", points, ibug)  # csv is not a folder format
    got = read_landmark_folder(tmp_path, ibug)
    assert list(got) == ["frame1", "frame2", "frame10"]  # natural order; frame3 unlabelled
    np.testing.assert_allclose(got["frame10"], points, rtol=0, atol=1e-12)
    np.testing.assert_array_equal(got["frame2"], points + 1)


def test_landmark_folder_refuses_two_files_for_one_image(tmp_path):
    (tmp_path / "a.png").write_bytes(b"")
    write_landmarks(tmp_path / "a.pts", FIXTURE)
    write_landmarks(tmp_path / "a.ljson", FIXTURE)
    with pytest.raises(LandmarkFileError, match="a.pts and a.ljson both label image 'a'"):
        read_landmark_folder(tmp_path)
    with pytest.raises(LandmarkFileError, match="not a folder"):
        read_landmark_folder(tmp_path / "a.png")


def test_landmark_folder_reports_the_bad_file(tmp_path):
    (tmp_path / "a.png").write_bytes(b"")
    bad = write(tmp_path, "a.pts", GOOD_PTS.replace("640 480", "640"))
    with pytest.raises(LandmarkFileError, match="line 6: expected two coordinates") as info:
        read_landmark_folder(tmp_path)
    assert info.value.path == bad


def test_write_landmark_folder_round_trip(tmp_path, ibug, points):
    shapes = {"f1": points, "f2": points[::-1].copy()}
    out = tmp_path / "labels"
    paths = write_landmark_folder(out, shapes, ibug, ext="ljson")
    assert [p.name for p in paths] == ["f1.ljson", "f2.ljson"]
    for stem in shapes:
        (out / f"{stem}.png").write_bytes(b"")
    got = read_landmark_folder(out, ibug)
    assert list(got) == ["f1", "f2"]
    for k in shapes:
        np.testing.assert_array_equal(got[k], shapes[k])
    with pytest.raises(LandmarkFileError, match="not a plain file name"):
        write_landmark_folder(out, {"../up": points})
