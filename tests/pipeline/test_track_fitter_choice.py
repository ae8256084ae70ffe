"""The tracker's fitter choice: "adaptive" (default) and "paper" (Matthews & Baker as
published), reaching the fitter, the CLI and the track's metadata; both follow a face."""

from __future__ import annotations

import json

import numpy as np
import pytest

from studio.core.builder import build_aam
from studio.core.synthetic import make_training_set
from studio.io.model_file import save_model
from studio.pipeline.track import FITTERS, Tracker, read_track_csv, track_video
from tests.pipeline.test_track import H, W, errors, talking, write_video


@pytest.fixture(scope="module")
def world(tmp_path_factory):
    import cv2

    images, shapes, _, face = make_training_set(16, seed=1, image_shape=(H, W))
    model = build_aam(images, shapes, face.template)
    rng = np.random.default_rng(0)
    bg = cv2.GaussianBlur(rng.integers(20, 90, (H, W, 3)).astype(np.uint8), (0, 0), 3)
    d = tmp_path_factory.mktemp("fitter")
    truth = [talking(face, i) for i in range(12)]
    video = write_video(d / "talk.mp4", face, bg, truth)
    path = d / "m.model.npz"
    save_model(path, model)
    return model, truth, video, path


def test_the_choices_reach_the_fitter(world):
    model = world[0]
    assert FITTERS["paper"] == {"linearise": "mean", "restart": False}
    assert FITTERS["adaptive"] == {"linearise": "appearance", "restart": True}
    for name, opts in FITTERS.items():
        f = Tracker(model, fitter=name).fitter
        assert [lv.linearise for lv in f.levels] == [opts["linearise"]] * len(f.levels)
        assert f.restart is opts["restart"]
    assert Tracker(model).fitter_name == "adaptive"
    with pytest.raises(ValueError, match="fitter must be one of adaptive, paper"):
        Tracker(model, fitter="textbook")


@pytest.mark.parametrize("fitter", ["adaptive", "paper"])
def test_both_follow_the_face_and_say_which_they_were(world, fitter):
    model, truth, video, _ = world
    track = track_video(video, model, init_points=truth[0], fitter=fitter)
    assert track.success.all()
    assert errors(track, truth).max() < 0.8
    assert track.meta["settings"]["fitter"] == fitter


def test_the_cli_option(world, tmp_path):
    from studio.cli.main import main

    model, truth, video, path = world
    out = tmp_path / "t.csv"
    assert main(["track", str(video), "-m", str(path), "-o", str(out), "--fitter", "paper"]) == 0
    meta = json.loads((tmp_path / "t.csv.json").read_text())
    assert meta["settings"]["fitter"] == "paper"
    assert read_track_csv(out).n_frames == len(truth)
    out2 = tmp_path / "t2.csv"
    assert main(["track", str(video), "-m", str(path), "-o", str(out2)]) == 0
    assert json.loads((tmp_path / "t2.csv.json").read_text())["settings"]["fitter"] == "adaptive"


@pytest.mark.parametrize("fitter", ["adaptive", "paper"])
def test_a_live_session_tracks_with_the_chosen_fitter(world, fitter):
    from studio.pipeline.live import LiveSession

    model, truth, video, _ = world
    s = LiveSession(str(video), model, renderer="cpu", init_points=truth[0], fitter=fitter)
    try:
        assert s.tracker.fitter_name == fitter
        assert s.tracker.fitter.restart is FITTERS[fitter]["restart"]
    finally:
        s.close()
