"""Exact tests of the track CSV writer and reader (studio/pipeline/track_csv.py).

Written against the mutants of the module that the tracking tests let survive
(docs/dev/mutation.md): the exact text of every row and field format, the sidecar, the
block-wise writing and reading, the writer's state and the reader's every refusal with its
message and line. Small hand-made tracks; the expected text is formatted here from the
values, field by field, not by the module.
"""

from __future__ import annotations

import errno
import json
import math
from pathlib import Path

import numpy as np
import pytest

from studio.core.shape import similarity_from_pose
from studio.errors import FileWriteError, StudioError
from studio.pipeline import track_csv as C
from studio.pipeline.track import Track

HEADER2 = (
    "frame,timestamp,success,residual,x_0,x_1,y_0,y_1,"
    "pose_scale,pose_rotation_deg,pose_tx,pose_ty,p_0,a_0"
)


def _row(frame, ts, ok, res, pts, pose_vals, p, a) -> str:
    """One row as the format says: %.6f timestamp and residual, %.4f points, %.7f scale,
    %.5f rotation, %.4f translation, %.5f parameters, empty fields for missing values."""

    def f(fmt, v):
        return "" if v is None or not math.isfinite(v) else fmt % v

    xs = [f("%.4f", x) for x, _ in pts]
    ys = [f("%.4f", y) for _, y in pts]
    s, r, tx, ty = pose_vals
    fields = [str(frame), f"{ts:.6f}", str(int(ok)), f("%.6f", res), *xs, *ys]
    fields += [f("%.7f", s), f("%.5f", r), f("%.4f", tx), f("%.4f", ty)]
    fields += [f("%.5f", v) for v in p] + [f("%.5f", v) for v in a]
    return ",".join(fields)


POSE = (1.2345678912, 12.345678, -3.14159, 2.71828)
PTS = np.array([[1.23456, 2.5], [-3.00004, 4.99996]])


def _write_two(path: Path, **kw) -> Path:
    with C.TrackCsvWriter(path, 2, 1, 1) as w:
        w.add(0, 0.04, True, 0.5, PTS, similarity_from_pose(*POSE), np.array([0.1234567]),
              np.array([-0.5]))  # fmt: skip
        nan2 = np.full((2, 2), np.nan)
        w.add(3, 0.12, False, float("inf"), nan2, np.full(4, np.nan), np.array([np.nan]),
              np.array([np.nan]))  # fmt: skip
        w.meta = kw.get("meta", {})
        assert (w.n_rows, w.n_success) == (2, 1)
    return path


def test_the_header_and_each_rows_text(tmp_path):
    path = _write_two(tmp_path / "t.csv")
    lines = path.read_text(encoding="utf-8").split("\n")
    assert C._csv_header(2, 1, 1) == HEADER2.split(",")
    assert lines[0] == HEADER2
    nan = float("nan")
    assert lines[1] == _row(0, 0.04, True, 0.5, PTS, POSE, [0.1234567], [-0.5])
    assert lines[2] == _row(3, 0.12, False, nan, [(nan, nan)] * 2, (nan,) * 4, [nan], [nan])
    assert lines[2] == "3,0.120000,0," + "," * 10  # the residual and 10 values empty
    assert lines[3:] == [""]  # one newline at the end, nothing else


def test_the_sidecar(tmp_path, synthetic_model):
    path = tmp_path / "t.csv"
    m = synthetic_model
    with C.TrackCsvWriter(path, m.shape.n_points, 1, 0) as w:
        w.add(5, 0.2, True, 0.25, m.shape.mean, np.array([0, 0, 1, 2.0]), np.zeros(1))
        w.meta = {"video": "clip.mp4", "fps": np.float32(25.0), "sizes": (np.int64(3), 4),
                  "bad": float("nan"), 7: np.arange(2)}  # fmt: skip
        w.model = m
    side = json.loads((tmp_path / "t.csv.json").read_text(encoding="utf-8"))
    assert side == {
        "video": "clip.mp4",
        "fps": 25.0,
        "sizes": [3, 4],
        "bad": None,
        "7": [0, 1],
        "format": "studio-track",
        "version": 1,
        "csv": "t.csv",
        "model": {
            "person": "synthetic",
            "template": m.template.name,
            "template_fingerprint": m.template.fingerprint(),
            "n_points": m.shape.n_points,
            "n_shape_modes": m.n_shape_modes,
            "n_fit_appearance_modes": m.fit_levels[-1].appearance.n_modes,
            "fit_levels": [lv.face_size for lv in m.fit_levels],
        },
    }
    assert (C.TRACK_FORMAT, C.TRACK_VERSION) == ("studio-track", 1)
    back = C.read_track_csv(path)
    assert back.meta == side and back.appearance_params is None


def test_json_clean():
    got = C._json_clean({1: (np.float64(0.5), [np.int32(2), np.inf]), "a": np.eye(2),
                         "b": -math.inf, "c": "x"})  # fmt: skip
    assert got == {"1": [0.5, [2, None]], "a": [[1.0, 0.0], [0.0, 1.0]], "b": None, "c": "x"}
    assert type(got["1"][0]) is float and type(got["1"][1][0]) is int


def test_rows_are_written_a_block_at_a_time_and_all_arrive(tmp_path):
    path = tmp_path / "t.csv"
    n = C.TrackCsvWriter.BLOCK + 3
    assert C.TrackCsvWriter.BLOCK == 256
    pts = np.zeros((1, 2))
    with C.TrackCsvWriter(path, 1, 0, 0) as w:
        for i in range(n):
            w.add(i, i / 10, i % 2 == 0, i / 100, pts + i, np.zeros(4), np.zeros(0))
            if i == C.TrackCsvWriter.BLOCK - 2:
                assert len(w._block) == C.TrackCsvWriter.BLOCK - 1  # not yet
        assert len(w._block) == 3  # the first block went to the file
        assert w._tmp.read_text(encoding="utf-8").count("\n") == 1 + C.TrackCsvWriter.BLOCK
        assert (w.n_rows, w.n_success) == (n, (n + 1) // 2)
    lines = path.read_text(encoding="utf-8").splitlines()
    assert len(lines) == 1 + n
    for i, line in enumerate(lines[1:]):
        f = line.split(",")
        assert f[:4] == [str(i), f"{i / 10:.6f}", str(int(i % 2 == 0)), f"{i / 100:.6f}"]
        assert f[4:6] == [f"{i:.4f}"] * 2


def test_frames_must_increase_and_a_closed_writer_refuses(tmp_path):
    path = tmp_path / "t.csv"
    w = C.TrackCsvWriter(path, 1, 0)
    args = (np.zeros((1, 2)), np.zeros(4), np.zeros(0))
    w.add(2, 0.0, True, 0.0, *args)
    with pytest.raises(ValueError, match="^frame 2 does not follow frame 2$"):
        w.add(2, 0.0, True, 0.0, *args)
    with pytest.raises(ValueError, match="^frame 1 does not follow frame 2$"):
        w.add(1, 0.0, True, 0.0, *args)
    w.add(3, 0.0, True, 0.0, *args)
    assert w.close() == path and w.close() == path  # a second close: nothing more
    with pytest.raises(C.TrackFileError) as e:
        w.add(4, 0.0, True, 0.0, *args)
    assert str(e.value) == f"{path}: the track writer is closed"
    assert path.read_text(encoding="utf-8").splitlines()[1:] == [
        "2,0.000000,1,0.000000,0.0000,0.0000,1.0000000,0.00000,0.0000,0.0000",
        "3,0.000000,1,0.000000,0.0000,0.0000,1.0000000,0.00000,0.0000,0.0000",
    ]


def test_a_failed_or_aborted_write_leaves_the_previous_files(tmp_path, synthetic_model):
    path = _write_two(tmp_path / "t.csv", meta={"v": 1})
    side = tmp_path / "t.csv.json"
    before = path.read_bytes(), side.read_bytes()
    # abort
    w = C.TrackCsvWriter(path, 2, 1, 1)
    w.add(0, 0.0, True, 0.0, PTS, np.zeros(4), np.zeros(1), np.zeros(1))
    w.abort()
    w.abort()  # twice: nothing more
    assert (path.read_bytes(), side.read_bytes()) == before
    with pytest.raises(C.TrackFileError, match="the track writer is closed"):
        w.add(1, 0.0, True, 0.0, PTS, np.zeros(4), np.zeros(1), np.zeros(1))
    # an error inside the with block
    with pytest.raises(RuntimeError, match="boom"), C.TrackCsvWriter(path, 2, 1, 1) as w:
        w.add(0, 0.0, True, 0.0, PTS, np.zeros(4), np.zeros(1), np.zeros(1))
        raise RuntimeError("boom")
    assert (path.read_bytes(), side.read_bytes()) == before
    # a model of another point count, found at the close
    w = C.TrackCsvWriter(path, 2, 1, 1)
    w.model = synthetic_model
    with pytest.raises(C.TrackFileError) as e:
        w.close()
    n = synthetic_model.shape.n_points
    assert str(e.value) == f"{path}: the track has 2 points but the model has {n}"
    assert (path.read_bytes(), side.read_bytes()) == before
    assert sorted(p.name for p in tmp_path.iterdir()) == ["t.csv", "t.csv.json"]


def _track(n_frames=2, m=1) -> Track:
    pts = np.arange(n_frames * 4, dtype=np.float64).reshape(n_frames, 2, 2) + 0.125
    return Track(
        points=pts,
        success=np.ones(n_frames, bool),
        residual=np.full(n_frames, 0.5),
        shape_params=np.full((n_frames, 1), 0.25),
        pose=np.tile(similarity_from_pose(*POSE), (n_frames, 1)),
        appearance_params=None if m == 0 else np.full((n_frames, m), -0.75),
        timestamps=np.arange(n_frames) / 25.0,
        fit_ms=np.ones(n_frames),
        frame_index=np.arange(n_frames) + 10,
        meta={"fps": 25.0},
    )


def test_write_track_csv_writes_the_track_and_checks_the_model(tmp_path, synthetic_model):
    path = tmp_path / "w.csv"
    assert C.write_track_csv(path, _track()) == path
    lines = path.read_text(encoding="utf-8").splitlines()
    t = _track()
    assert lines[0] == HEADER2 and len(lines) == 3
    for j in range(2):
        assert lines[1 + j] == _row(10 + j, j / 25, True, 0.5, t.points[j], POSE, [0.25], [-0.75])
    side = json.loads((tmp_path / "w.csv.json").read_text(encoding="utf-8"))
    assert side == {"fps": 25.0, "format": "studio-track", "version": 1, "csv": "w.csv"}
    with pytest.raises(C.TrackFileError) as e:
        C.write_track_csv(tmp_path / "x.csv", _track(), synthetic_model)
    n = synthetic_model.shape.n_points
    assert str(e.value) == f"{tmp_path / 'x.csv'}: the track has 2 points but the model has {n}"
    assert not (tmp_path / "x.csv").exists()
    # without appearance parameters: no a_ columns
    C.write_track_csv(path, _track(m=0))
    assert path.read_text(encoding="utf-8").splitlines()[0] == HEADER2[: -len(",a_0")]
    assert C.read_track_csv(path).appearance_params is None


def test_reading_back_every_field(tmp_path):
    path = _write_two(tmp_path / "t.csv")
    tr = C.read_track_csv(path)
    np.testing.assert_array_equal(tr.frame_index, [0, 3])
    assert tr.frame_index.dtype == np.int64 and tr.success.dtype == bool
    np.testing.assert_array_equal(tr.success, [True, False])
    np.testing.assert_array_equal(tr.timestamps, [0.04, 0.12])
    np.testing.assert_array_equal(tr.residual, [0.5, np.nan])
    np.testing.assert_array_equal(tr.points[0], [[1.2346, 2.5], [-3.0, 5.0]])
    assert np.isnan(tr.points[1]).all() and np.isnan(tr.pose[1]).all()
    np.testing.assert_array_equal(
        tr.pose[0], similarity_from_pose(1.2345679, 12.34568, -3.1416, 2.7183)
    )
    np.testing.assert_array_equal(tr.shape_params, [[0.12346], [np.nan]])
    np.testing.assert_array_equal(tr.appearance_params, [[-0.5], [np.nan]])
    assert np.isnan(tr.fit_ms).all() and tr.fit_ms.shape == (2,)
    assert tr.meta["format"] == "studio-track" and tr.meta["csv"] == "t.csv"


def test_a_row_with_some_pose_fields_empty_has_no_pose(tmp_path):
    path = tmp_path / "p.csv"
    path.write_text(HEADER2 + "\n0,0.0,1,0.5,1,2,3,4,1.0,0.0,,0.0,0.1,0.2\n", encoding="utf-8")
    tr = C.read_track_csv(path)
    assert np.isnan(tr.pose).all() and tr.points[0, 1, 1] == 4.0
    assert tr.meta == {}  # no sidecar


def test_reading_in_blocks_gives_the_same_track(tmp_path, monkeypatch):
    path = tmp_path / "b.csv"
    C.write_track_csv(path, _track(n_frames=7))
    whole = C.read_track_csv(path)
    assert C._READ_BLOCK == 4096
    for block in (1, 2, 3, 4, 6, 7):  # (4 and 6: exactly two blocks, the second short)
        monkeypatch.setattr(C, "_READ_BLOCK", block)
        part = C.read_track_csv(path)
        for name in ("points", "residual", "pose", "shape_params", "appearance_params",
                     "timestamps", "frame_index"):  # fmt: skip
            np.testing.assert_array_equal(getattr(part, name), getattr(whole, name))
    np.testing.assert_array_equal(whole.frame_index, np.arange(7) + 10)


def test_blank_lines_and_a_byte_order_mark_are_read(tmp_path):
    path = tmp_path / "bom.csv"
    body = "0,0.0,1,,1,2,3,4,1.0,0.0,0.0,0.0,0.1,\n\n , ,\n2,0.5,0,,,,,,,,,,,\n"
    path.write_bytes(b"\xef\xbb\xbf" + (HEADER2 + "\n" + body).encode("utf-8"))
    tr = C.read_track_csv(path)
    np.testing.assert_array_equal(tr.frame_index, [0, 2])
    assert np.isnan(tr.residual).all() and np.isnan(tr.appearance_params).all()


def _damaged(tmp_path, text: str) -> str:
    path = tmp_path / "d.csv"
    path.write_text(text, encoding="utf-8")
    with pytest.raises(C.TrackFileError) as e:
        C.read_track_csv(path)
    assert isinstance(e.value, StudioError) and e.value.path == path
    return str(e.value)[len(f"{path}, ") :]


OK_ROW = "0,0.0,1,0.5,1,2,3,4,1.0,0.0,0.0,0.0,0.1,0.2"


@pytest.mark.parametrize(
    ("text", "message"),
    [
        ("", "line 1: not a track CSV (the first line must start with frame,timestamp,"
             "success,residual)"),
        ("frame,timestamp,success\n", "line 1: not a track CSV (the first line must start "
                                      "with frame,timestamp,success,residual)"),
        ("frame,timestamp,success,residual,y_0\n",
         "line 1: unexpected column 5 in the header: 'y_0' where 'pose_scale' belongs"),
        ("frame,timestamp,success,residual,x_0,y_0,pose_scale\n",
         "line 1: unexpected column 8 in the header: '(end of line)' where "
         "'pose_rotation_deg' belongs"),
        (HEADER2 + ",extra\n",
         "line 1: unexpected column 15 in the header: 'extra' where '(end of line)' belongs"),
        (HEADER2 + "\n" + OK_ROW + ",9\n", "line 2: has 15 fields, the header has 14"),
        (HEADER2 + "\n" + OK_ROW + "\n,0,1" + ",0" * 11 + "\n", "line 3: empty 'frame'"),
        (HEADER2 + "\n1, ,1" + ",0" * 11 + "\n", "line 2: empty 'timestamp'"),
        (HEADER2 + "\n1,0,  " + ",0" * 11 + "\n", "line 2: empty 'success'"),
        (HEADER2 + "\n1,0,1,0,abc" + ",0" * 9 + "\n", "line 2: 'x_0' is not a number: 'abc'"),
        (HEADER2 + "\n1,0,1,0,0,0,0,0,0,0,0,0,0," + "9" * 30 + "e\n",
         "line 2: 'a_0' is not a number: '" + "9" * 20 + "'"),
        (HEADER2 + "\n1,0,1,nan" + ",0" * 10 + "\n", "line 2: 'residual' is not finite: 'nan'"),
        (HEADER2 + "\n1,0,1,0,0,-inf" + ",0" * 8 + "\n", "line 2: 'x_1' is not finite: '-inf'"),
        (HEADER2 + "\n1,0,2" + ",0" * 11 + "\n", "line 2: success must be 0 or 1, not '2'"),
        (HEADER2 + "\n1,0,0.5" + ",0" * 11 + "\n", "line 2: success must be 0 or 1, not '0.5'"),
        (HEADER2 + "\n1.5,0,1" + ",0" * 11 + "\n",
         "line 2: frame must be a whole number >= 0: '1.5'"),
        (HEADER2 + "\n-1,0,1" + ",0" * 11 + "\n",
         "line 2: frame must be a whole number >= 0: '-1'"),
        (HEADER2 + "\n" + OK_ROW + "\n\n" + OK_ROW + "\n",
         "line 4: frame 0 does not follow frame 0"),
        (HEADER2 + "\n3,0,1" + ",0" * 11 + "\n2,0,1" + ",0" * 11 + "\n",
         "line 3: frame 2 does not follow frame 3"),
    ],
)  # fmt: skip
def test_a_damaged_csv_names_the_line_and_the_problem(tmp_path, text, message):
    assert _damaged(tmp_path, text) == message


def test_frame_zero_then_one_and_success_zero_are_fine(tmp_path):
    path = tmp_path / "z.csv"
    path.write_text(HEADER2 + "\n0,0,0" + ",0" * 11 + "\n1,0,1" + ",0" * 11 + "\n")
    np.testing.assert_array_equal(C.read_track_csv(path).success, [False, True])


def test_unreadable_files(tmp_path):
    missing = tmp_path / "none.csv"
    with pytest.raises(C.TrackFileError) as e:
        C.read_track_csv(missing)
    assert str(e.value) == f"{missing}: no such track file"
    folder = tmp_path / "dir.csv"
    folder.mkdir()
    with pytest.raises(C.TrackFileError) as e:
        C.read_track_csv(folder)
    assert str(e.value).startswith(f"{folder}: cannot read the track file (")
    binary = tmp_path / "bin.csv"
    binary.write_bytes(b"frame,timestamp,success,residual\n\xff\xfe\n")
    with pytest.raises(C.TrackFileError) as e:
        C.read_track_csv(binary)
    assert str(e.value).startswith(f"{binary}: cannot read the track file ('utf-8' codec")
    huge = tmp_path / "huge.csv"
    huge.write_text(HEADER2 + "\n0,0,1," + "1" * 200_000 + "\n", encoding="utf-8")
    with pytest.raises(C.TrackFileError) as e:
        C.read_track_csv(huge)
    assert str(e.value).startswith(f"{huge}: not a track CSV (field larger than field limit")


def test_a_damaged_or_foreign_sidecar(tmp_path):
    path = _write_two(tmp_path / "t.csv")
    side = tmp_path / "t.csv.json"
    side.write_text("{not json", encoding="utf-8")
    with pytest.raises(C.TrackFileError) as e:
        C.read_track_csv(path)
    assert str(e.value).startswith(f"{side}: damaged track metadata (Expecting property name")
    for text in ('{"format": "studio-model"}', "[1, 2]", "{}"):
        side.write_text(text, encoding="utf-8")
        with pytest.raises(C.TrackFileError) as e:
            C.read_track_csv(path)
        assert str(e.value) == f"{side}: not a track metadata file"
    side.write_bytes(b"\xff\xfe")
    with pytest.raises(C.TrackFileError, match="damaged track metadata"):
        C.read_track_csv(path)


def _no_space(*args, **kwargs):
    raise OSError(errno.ENOSPC, "No space left on device")


def _check_write_error(e, path: Path) -> None:
    assert isinstance(e, FileWriteError) and e.path == path and e.errno == errno.ENOSPC
    assert str(e).startswith(f"{path}: cannot be written (No space left on device")
    assert str(e).endswith("; the previous file, if any, is unchanged")


def test_a_write_failing_at_each_stage_is_one_file_write_error(tmp_path, monkeypatch):
    path = _write_two(tmp_path / "t.csv", meta={"v": 1})
    side = tmp_path / "t.csv.json"
    before = path.read_bytes(), side.read_bytes()
    args = (PTS, np.zeros(4), np.zeros(1), np.zeros(1))
    # the temporary file cannot be opened
    with monkeypatch.context() as mp:
        mp.setattr(C, "open", _no_space, raising=False)
        with pytest.raises(FileWriteError) as e:
            C.TrackCsvWriter(path, 2, 1, 1)
    _check_write_error(e.value, path)
    # a block of rows cannot be written
    w = C.TrackCsvWriter(path, 2, 1, 1)
    w._f.write = _no_space
    for i in range(C.TrackCsvWriter.BLOCK - 1):
        w.add(i, 0.0, True, 0.0, *args)
    with pytest.raises(FileWriteError) as e:
        w.add(C.TrackCsvWriter.BLOCK, 0.0, True, 0.0, *args)
    _check_write_error(e.value, path)
    # the sidecar cannot be written
    w = C.TrackCsvWriter(path, 2, 1, 1)
    w.add(0, 0.0, True, 0.0, *args)
    with monkeypatch.context() as mp:
        mp.setattr(C, "write_json_atomic", _no_space)
        with pytest.raises(FileWriteError) as e:
            w.close()
    _check_write_error(e.value, path)
    assert (path.read_bytes(), side.read_bytes()) == before
    assert sorted(p.name for p in tmp_path.iterdir()) == ["t.csv", "t.csv.json"]


def test_a_read_failing_part_way_names_the_file(tmp_path, monkeypatch):
    path = _write_two(tmp_path / "t.csv")

    def io_error(reader, p):
        raise OSError(errno.EIO, "Input/output error")

    monkeypatch.setattr(C, "_read_rows", io_error)
    with pytest.raises(C.TrackFileError) as e:
        C.read_track_csv(path)
    assert str(e.value) == f"{path}: cannot read the track file (Input/output error)"
    assert e.value.path == path


def test_a_failure_that_is_not_a_write_error_passes_through(tmp_path, monkeypatch):
    """Only an OSError becomes a FileWriteError; anything else (a bug, or a FileWriteError
    already) reaches the caller as it is, and the temporary file goes."""
    path = tmp_path / "t.csv"
    args = (PTS, np.zeros(4), np.zeros(1), np.zeros(1))
    given = FileWriteError("cannot be written (test)", path, errno.EIO)
    for error in (ValueError("a bug"), given):

        def fail(*a, error=error):
            raise error

        monkeypatch.setattr(C, "_format_rows", fail)
        w = C.TrackCsvWriter(path, 2, 1, 1)
        w.add(0, 0.0, True, 0.0, *args)
        with pytest.raises(type(error)) as e:
            w.close()
        assert e.value is error
        assert list(tmp_path.iterdir()) == []


def test_the_model_description_takes_the_finest_fit_level():
    """``n_fit_appearance_modes`` and ``fit_levels`` of a model whose levels differ."""
    from types import SimpleNamespace as NS

    sizes = ((32.0, 3), (64.0, 5), (96.0, 7))
    levels = [NS(face_size=s, appearance=NS(n_modes=k)) for s, k in sizes]
    model = NS(
        meta={},
        template=NS(name="t", fingerprint=lambda: "f" * 8),
        shape=NS(n_points=68),
        n_shape_modes=4,
        fit_levels=levels,
    )
    assert C._model_info(model) == {
        "person": "",
        "template": "t",
        "template_fingerprint": "ffffffff",
        "n_points": 68,
        "n_shape_modes": 4,
        "n_fit_appearance_modes": 7,
        "fit_levels": [32.0, 64.0, 96.0],
    }
