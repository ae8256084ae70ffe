"""The ``studio`` command end to end on a tiny synthetic dataset."""

from __future__ import annotations

import sys
import types

import cv2
import numpy as np
import pytest

from studio.cli.main import SUBCOMMANDS, main
from studio.core.synthetic import make_training_set
from studio.io.landmarks import read_landmarks, write_landmarks
from studio.io.model_file import load_model
from studio.io.video import VideoWriter
from studio.pipeline.track import read_track_csv

H, W = 288, 360


@pytest.fixture(scope="module")
def data(tmp_path_factory):
    """A training folder (12 labelled images), a test folder with perturbed starting
    shapes (and their truth), and a 15-frame video with its first frame's landmarks."""
    root = tmp_path_factory.mktemp("cli")
    images, shapes, _, face = make_training_set(12, seed=0, image_shape=(H, W))
    train = root / "train"
    train.mkdir()
    for i, (img, pts) in enumerate(zip(images, shapes)):
        cv2.imwrite(str(train / f"frame{i}.png"), cv2.cvtColor(img, cv2.COLOR_RGB2BGR))
        write_landmarks(train / f"frame{i}.pts", pts)
    cv2.imwrite(str(train / "unlabelled.png"), np.zeros((8, 8, 3), np.uint8))  # ignored
    timgs, tshapes, _, _ = make_training_set(3, seed=5, image_shape=(H, W), face=face)
    test = root / "test"
    test.mkdir()
    for i, (img, pts) in enumerate(zip(timgs, tshapes)):
        cv2.imwrite(
            str(test / f"t{i}.jpg"),
            cv2.cvtColor(img, cv2.COLOR_RGB2BGR),
            [cv2.IMWRITE_JPEG_QUALITY, 98],
        )
        write_landmarks(test / f"t{i}.pts", pts + [4.0, -3.0])
    vshapes = [
        face.shape([0.15 * (1 + np.sin(i / 3)), 0, 0, 0, 0], 144, i * 0.3, (175 + i, 144))
        for i in range(15)
    ]
    video = root / "clip.mp4"
    with VideoWriter(video, 25, W, H) as w:
        for pts in vshapes:
            w.write(face.render(pts, (H, W)))
    write_landmarks(root / "first.pts", vshapes[0])
    return root, train, test, tshapes, video, vshapes


def test_build_fit_track_end_to_end(data, tmp_path, capsys):
    root, train, test, tshapes, video, vshapes = data
    model_path = tmp_path / "me.model"  # no standard suffix: written to exactly this path
    # all shape variance kept: the synthetic shapes are then exactly representable
    argv = ["build", str(train), "-o", str(model_path), "--person", "Ann"]
    assert main([*argv, "--shape-variance", "1"]) == 0
    assert model_path.is_file()
    model = load_model(model_path)
    assert model.meta["person"] == "Ann" and model.template.name.startswith("ibug68")
    assert len(model.training_shape_params) == 12
    assert "12 images" in capsys.readouterr().out

    out = tmp_path / "fitted"
    assert main(["fit", "-m", str(model_path), str(test), "-o", str(out)]) == 0
    rows = (out / "fits.csv").read_text().splitlines()
    assert rows[0] == "stem,iterations,converged,residual,ms" and len(rows) == 4
    for i, truth in enumerate(tshapes):
        fitted = read_landmarks(out / f"t{i}.pts")
        assert np.linalg.norm(fitted - truth, axis=1).mean() < 0.6
        stem, its, conv, res, ms = rows[1 + i].split(",")
        assert stem == f"t{i}" and int(its) > 0 and conv in "01" and float(res) < 0.05

    csv_path = tmp_path / "clip.csv"
    code = main(
        [
            "track",
            str(video),
            "-m",
            str(model_path),
            "--init",
            str(root / "first.pts"),
            "-o",
            str(csv_path),
        ]
    )
    assert code == 0
    track = read_track_csv(csv_path)
    assert track.n_frames == 15 and track.success.all()
    err = [np.linalg.norm(track.points[i] - vshapes[i], axis=1).mean() for i in range(15)]
    assert max(err) < 1.0
    assert "tracked 15 frames" in capsys.readouterr().out


def test_build_other_point_counts_get_a_delaunay_template(data, tmp_path):
    _, train, *_ = data
    sub = tmp_path / "sub"
    sub.mkdir()
    keep = np.r_[0:17:2, 17:27:2, 27:36, 36:48, 48:60:2]  # 46 of the 68 points
    for p in sorted(train.glob("frame*.png"))[:8]:
        (sub / p.name).write_bytes(p.read_bytes())
        write_landmarks(sub / f"{p.stem}.pts", read_landmarks(p.with_suffix(".pts"))[keep])
    model_path = tmp_path / "m.npz"
    assert main(["build", str(sub), "-o", str(model_path), "--shape-variance", "0.9"]) == 0
    model = load_model(model_path)
    assert model.template.n_points == len(keep) and model.template.name == f"delaunay{len(keep)}"


@pytest.mark.parametrize(
    "argv, words",
    [
        (["build", "/no/such/dir", "-o", "x.npz"], "no such folder"),
        (["fit", "-m", "/no/model.npz", ".", "-o", "out"], "no such model file"),
        (["track", "/no/video.mp4", "-m", "/no/model.npz", "-o", "t.csv"], "no such model file"),
    ],
)
def test_user_errors_print_one_line_and_exit_2(argv, words, capsys):
    assert main(argv) == 2
    err = capsys.readouterr().err
    assert err.startswith("studio: error: ") and words in err and "Traceback" not in err


def test_track_missing_video_is_a_user_error(data, tmp_path, capsys):
    _, train, *_ = data
    model_path = tmp_path / "m.npz"
    assert main(["build", str(train), "-o", str(model_path)]) == 0
    assert (
        main(
            [
                "track",
                str(tmp_path / "none.mp4"),
                "-m",
                str(model_path),
                "-o",
                str(tmp_path / "t.csv"),
            ]
        )
        == 2
    )
    assert "studio: error:" in capsys.readouterr().err


def test_empty_training_folder(tmp_path, capsys):
    assert main(["build", str(tmp_path), "-o", str(tmp_path / "m.npz")]) == 2
    assert "no labelled images" in capsys.readouterr().err


def test_bad_option_values_are_argparse_errors(capsys):
    with pytest.raises(SystemExit) as e:
        main(["build", ".", "-o", "m.npz", "--shape-variance", "2"])
    assert e.value.code == 2 and "fraction" in capsys.readouterr().err


def test_no_subcommand_opens_the_gui(monkeypatch):
    seen = {}
    fake = types.ModuleType("studio.qt.app")
    fake.main = lambda args: seen.setdefault("demo", args.demo) and 0
    monkeypatch.setitem(sys.modules, "studio.qt.app", fake)
    assert main(["--demo"]) == 0 and seen["demo"] is True
    seen.clear()
    assert main([]) == 0 and seen["demo"] is False


def test_gui_missing_prints_a_clear_message(monkeypatch, capsys):
    import importlib

    real = importlib.import_module

    def fake_import(name, *a, **k):
        if name == "studio.qt.app":
            raise ModuleNotFoundError("No module named 'studio.qt.app'", name="studio.qt.app")
        return real(name, *a, **k)

    monkeypatch.setattr(importlib, "import_module", fake_import)
    assert main([]) == 2
    assert "window is not available" in capsys.readouterr().err


def test_registry_lists_the_subcommands():
    core = [SUBCOMMANDS.index(name) for name in ("build", "fit", "track", "export")]
    assert core == sorted(core) and len(set(SUBCOMMANDS)) == len(SUBCOMMANDS)


def test_a_project_path_opens_the_window(monkeypatch, tmp_path):
    """`studio PROJECT` is `studio --project PROJECT`, not an unknown subcommand."""
    import types

    from studio.cli import main as cli_main

    seen = {}
    fake = types.SimpleNamespace(main=lambda args: seen.setdefault("project", args.project) and 0)
    monkeypatch.setattr(
        cli_main.importlib,
        "import_module",
        lambda name, _real=cli_main.importlib.import_module: (
            fake if name == "studio.qt.app" else _real(name)
        ),
    )
    project = tmp_path / "s.studio.json"
    assert cli_main.main([str(project)]) == 0
    assert seen["project"] == str(project)


# ------------------------------------------------------------------ failure paths: one line
def _labelled_copy(train, dst, change):
    """A copy of the training folder with ``change(stem, points) -> points`` applied."""
    import shutil

    dst.mkdir()
    for p in sorted(train.glob("frame*.png")):
        shutil.copy(p, dst / p.name)
        pts = change(p.stem, read_landmarks(train / f"{p.stem}.pts"))
        if pts is not None:
            write_landmarks(dst / f"{p.stem}.pts", pts)
    return dst


def _one_line(capsys, status, got, *words):
    err = [ln for ln in capsys.readouterr().err.splitlines() if ln.strip()]
    assert got == status and len(err) == 1, err
    assert err[0].startswith("studio: ") and "Traceback" not in err[0]
    for w in words:
        assert w in err[0], (w, err[0])
    return err[0]


@pytest.mark.parametrize(
    "change, words",
    [
        (lambda s, p: p if s == "frame0" else None, ["only one labelled image (frame0.png)"]),
        (lambda s, p: p[:-1] if s == "frame3" else p, ["frame3.pts: has 67 points, but 11"]),
        (lambda s, p: np.full_like(p, 7.0) if s == "frame2" else p, ["frame2.pts", "one place"]),
        (lambda s, p: p + 1000 if s == "frame5" else p, ["frame5.pts", "outside the image"]),
    ],
)
def test_build_bad_training_data_names_the_file(data, tmp_path, capsys, change, words):
    _, train, *_ = data
    folder = _labelled_copy(train, tmp_path / "t", change)
    status = main(["build", str(folder), "-o", str(tmp_path / "m.npz")])
    _one_line(capsys, 2, status, *words)
    assert not (tmp_path / "m.npz").exists()


def test_outputs_in_the_way_are_one_line_with_status_1(data, tmp_path, capsys):
    root, train, test, tshapes, video, vshapes = data
    (tmp_path / "folder.npz").mkdir()
    (tmp_path / "afile").write_text("x")
    status = main(["build", str(train), "-o", str(tmp_path / "folder.npz"), "--base-size", "48"])
    _one_line(capsys, 1, status, "folder.npz: cannot be written", "folder")
    capsys.readouterr()
    model = tmp_path / "m.npz"
    assert main(["build", str(train), "-o", str(model), "--base-size", "48"]) == 0
    capsys.readouterr()
    status = main(["track", str(video), "-m", str(model), "-o", str(tmp_path / "afile" / "t.csv")])
    _one_line(capsys, 1, status, "afile/t.csv: cannot be written")
    status = main(["fit", "-m", str(model), str(test), "-o", str(tmp_path / "afile")])
    _one_line(capsys, 2, status, "afile: is a file, not a folder")


def test_main_turns_every_failure_into_one_line(monkeypatch, capsys):
    import errno

    from studio.cli import main as cli_main
    from studio.errors import FileWriteError

    def fake(exc):
        def run(args):
            raise exc

        return run

    cases = [
        (OSError(errno.ENOSPC, "No space left on device", "/data/out.csv"), 1,
         "/data/out.csv: No space left on device"),
        (FileWriteError("cannot be written (x)", "/d/m.npz", errno.EFBIG), 1, "/d/m.npz"),
        (KeyboardInterrupt(), 130, "studio: interrupted"),
        (MemoryError(), 1, "out of memory"),
        (ZeroDivisionError("division by zero"), 1, "internal error (ZeroDivisionError"),
    ]  # fmt: skip
    real = cli_main._main
    for exc, status, words in cases:
        monkeypatch.setattr(cli_main, "_main", lambda argv, e=exc: fake(e)(argv))
        _one_line(capsys, status, cli_main.main(["track"]), words)
    monkeypatch.setattr(cli_main, "_main", real)


def test_track_header_over_promising_is_a_note_not_a_failure(data, tmp_path, capsys):
    """An MP4 whose edit list hides its first 2 frames: the header counts 17, 15 decode."""
    from fractions import Fraction

    import av

    root, train, test, tshapes, video, vshapes = data
    with av.open(str(video)) as src:
        frames = [f.to_ndarray(format="rgb24") for f in src.decode(video=0)]
    phone = tmp_path / "phone.mp4"
    with av.open(str(phone), "w") as c:
        s = c.add_stream("libx264", rate=25, options={"preset": "veryfast"})
        s.width, s.height, s.pix_fmt = W, H, "yuv420p"
        s.codec_context.time_base = Fraction(1, 25)
        for i, img in enumerate([frames[0], frames[0], *frames]):
            f = av.VideoFrame.from_ndarray(img, format="rgb24")
            f.pts, f.time_base = i - 2, Fraction(1, 25)
            for p in s.encode(f):
                c.mux(p)
        for p in s.encode(None):
            c.mux(p)
    model = tmp_path / "m.npz"
    assert main(["build", str(train), "-o", str(model), "--base-size", "48"]) == 0
    capsys.readouterr()
    out = tmp_path / "t.csv"
    argv = ["track", str(phone), "-m", str(model), "--init", str(root / "first.pts"), "-o"]
    assert main([*argv, str(out)]) == 0
    cap = capsys.readouterr()
    assert "tracked 15 frames" in cap.out
    assert cap.err.strip() == (
        f"studio: note: {phone}: the header promises 17 frames; the file holds 15 (2 more are "
        "hidden by its edit list)"
    )
    assert read_track_csv(out).n_frames == 15
