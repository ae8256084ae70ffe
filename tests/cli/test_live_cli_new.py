"""``studio live`` prints one line when the settings ask for the video-pixel render with a
copy or map (no traceback, exit status 2)."""

from __future__ import annotations

import numpy as np

from studio.cli.main import main
from studio.io.model_file import save_model
from studio.io.video import VideoWriter
from studio.pipeline.live.settings import VIDEO_REFUSED


def test_video_pixels_with_a_transfer_is_one_line(synthetic_model, tmp_path, capsys):
    model = tmp_path / "A.model.npz"
    save_model(model, synthetic_model)
    clip = tmp_path / "clip.mp4"
    with VideoWriter(clip, 25.0, 64, 48, preset="ultrafast") as w:
        for _ in range(2):
            w.write(np.zeros((48, 64, 3), np.uint8))
    argv = ["live", "--source", str(clip), "-m", str(model), "--target", str(model)]
    argv += ["--transfer", "map", "--render", "video", "--no-display", "--renderer", "cpu"]
    status = main(argv)
    err = capsys.readouterr().err
    assert status == 2
    person = synthetic_model.meta["person"]
    assert err == (
        f"studio: error: the session's start settings: render 'video' with a map onto "
        f"{person!r} is refused: {VIDEO_REFUSED}\n"
    )
