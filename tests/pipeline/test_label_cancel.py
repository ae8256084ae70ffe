"""`studio label` (label_video) stops between frames when cancelled: what was written stays,
label.json is not written, and a cancel before the first frame writes nothing."""

from __future__ import annotations

import numpy as np
import pytest

from studio.errors import Cancelled
from studio.io.video import VideoWriter
from studio.pipeline.batch.label import label_video


@pytest.fixture(scope="module")
def clip(tmp_path_factory):
    path = tmp_path_factory.mktemp("label") / "clip.mp4"
    rng = np.random.default_rng(3)
    with VideoWriter(path, 25, 64, 48, crf=18, preset="ultrafast") as w:
        for k in range(24):  # frames that differ, so the picker has something to pick
            img = np.full((48, 64, 3), 10 * k, np.uint8)
            img[8:40, 8 + k : 24 + k] = rng.integers(0, 255, (32, 16, 3), dtype=np.uint8)
            w.write(img)
    return path


def run(clip, out, stop_after):
    """label_video with a cancel flag that turns true once ``stop_after`` PNGs exist."""

    def cancel():
        return out.is_dir() and len(list(out.glob("*.png"))) >= stop_after

    return label_video(clip, out, 5, landmarks=False, find_face=False, cancel=cancel)


def test_cancel_between_frames_keeps_what_was_written(clip, tmp_path):
    out = tmp_path / "train"
    with pytest.raises(Cancelled):
        run(clip, out, 2)
    assert len(list(out.glob("*.png"))) == 2 and not (out / "label.json").exists()


def test_a_cancel_before_the_first_frame_writes_no_frame(clip, tmp_path):
    out = tmp_path / "train"
    out.mkdir()
    with pytest.raises(Cancelled):
        run(clip, out, 0)
    assert list(out.iterdir()) == []


def test_without_a_cancel_every_picked_frame_is_written(clip, tmp_path):
    out = tmp_path / "train"
    res = run(clip, out, 99)
    assert len(res.images) == 5 == len(list(out.glob("*.png")))
    assert (out / "label.json").is_file() and res.labelled == [] and res.no_face == []
