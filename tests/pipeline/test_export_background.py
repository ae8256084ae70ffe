"""Export onto another video (``background="video"``) and the frame's own detail."""

from __future__ import annotations

import argparse
import csv
from pathlib import Path

import cv2
import numpy as np
import pytest

from studio.core.manipulate import frame_alignment, pose_to_target_frame, reference_pose
from studio.core.shape import compose_similarity, invert_similarity
from studio.core.synthetic import SyntheticFace
from studio.io.model_file import load_model
from studio.io.video import VideoReader
from studio.pipeline import export as E
from tests.pipeline.export_inputs import save_person, talking_video

W, H, N, FPS = 224, 192, 12, 25
CW, CH, CN = 256, 208, 7  # the canvas video: another size, fewer frames
FAILED = 4
STILL = 3


def _frames(path: Path) -> list[np.ndarray]:
    with VideoReader(path) as r:
        return [img for _, _, img in r.frames()]


def _same(a: np.ndarray, b: np.ndarray, where: np.ndarray | None = None) -> bool:
    """Equal up to a second pass through H.264's 4:2:0 colour conversion (lossless crf 0
    otherwise): under two grey levels on average, a few at the 99th percentile (the chroma
    is subsampled again at colour edges). Neighbouring frames of the test videos differ by
    four levels or more on average."""
    d = np.abs(a.astype(int) - b.astype(int))
    d = d if where is None else d[where]
    return bool(d.mean() < 2.0 and np.percentile(d, 99) <= 8)


def _video(path, face, n, w, h, phase):
    return talking_video(
        path,
        face,
        n,
        (w, h),
        FPS,
        amplitude=0.8,
        step=0.5,
        scale=90.0,
        n_modes=5,
        phase=phase,
        rotation=3.0,
        sway=5.0,
        lift=6.0,
        first_background=7,
        preset="veryfast",
    )


@pytest.fixture(scope="module")
def data(tmp_path_factory):
    d = tmp_path_factory.mktemp("export_bg")
    fa, fb = SyntheticFace.create(0), SyntheticFace.create(5)
    for name, face, seed in (("A", fa, 1), ("B", fb, 2)):
        save_person(
            d / f"{name}.npz",
            face,
            n_images=12,
            seed=seed,
            shape_modes=5,
            appearance_modes=8,
            person=name,
        )
    src = _video(d / "src.mp4", fa, N, W, H, 0.0)
    src[FAILED] = np.nan
    np.save(d / "src.npy", src)
    canvas = _video(d / "canvas.mp4", fb, CN, CW, CH, 1.0)
    np.save(d / "canvas.npy", canvas)
    return d, src, canvas


def _settings(d, **kw):
    base = dict(
        background="video",
        background_video=str(d / "canvas.mp4"),
        background_track=str(d / "canvas.npy"),
        crf=0,
    )
    base.update(kw)
    return E.ExportSettings.from_dict(base)


def _export(d, name, settings, target=True):
    return E.export_video(
        d / "src.mp4",
        d / "A.npz",
        d / "src.npy",
        d / name,
        settings,
        target_model=d / "B.npz" if target else None,
        renderer="cpu",
    )


def _poses(res) -> dict[int, np.ndarray]:
    with open(res.params_path, newline="", encoding="utf-8") as f:
        rows = list(csv.reader(f))[1:]
    return {int(r[0]): np.array([float(v) for v in r[2:6]]) for r in rows if r[1] == "1"}


def _face_mask(model, pose, shape_params, size):
    from studio.core.render_cpu import rasterise_triangles

    pts = model.shape_instance(shape_params, pose)
    lab = rasterise_triangles(pts, model.template.triangles, (size[1], size[0]))
    k = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (9, 9))
    return cv2.dilate((lab >= 0).astype(np.uint8), k).astype(bool)


def test_still_canvas_with_pose_gain_0_puts_the_face_on_the_canvas_face(data):
    d, src, canvas = data
    s = _settings(d, background_frame=STILL, transfer_target="B", transfer_mode="map", pose_gain=0)
    res = _export(d, "still0.mp4", s)
    b = load_model(d / "B.npz")
    anchor = b.shape.project(canvas[STILL])[1]
    poses = _poses(res)
    assert len(poses) == N - 1 and FAILED not in poses and res.failed_frames == [FAILED]
    for q in poses.values():
        np.testing.assert_allclose(q, anchor, atol=1e-9)
    out = _frames(res.path)
    still = _frames(d / "canvas.mp4")[STILL]
    assert out[0].shape == (CH, CW, 3)
    # the untracked frame is the canvas; elsewhere, away from the face, too (lossless H.264
    # up to the colour conversion)
    assert _same(out[FAILED], still)
    with open(res.params_path, newline="", encoding="utf-8") as f:
        row = next(r for r in list(csv.reader(f))[1:] if r[1] == "1")
    p = np.array([float(v) for v in row[6 : 6 + b.n_shape_modes]])
    away = ~_face_mask(b, anchor, p, (CW, CH))
    assert _same(out[int(row[0])], still, away)
    rec = E.read_record(res.record_path)
    assert rec["background_video"]["frame"] == STILL
    assert rec["settings"]["background_video"] == str(d / "canvas.mp4")
    assert rec["output"]["size"] == [CW, CH]


def test_still_canvas_follows_the_source_head(data):
    d, src, canvas = data
    s = _settings(d, background_frame=STILL, transfer_target="B", transfer_mode="map")
    res = _export(d, "still1.mp4", s)
    a, b = load_model(d / "A.npz"), load_model(d / "B.npz")
    ok = np.all(np.isfinite(src.reshape(N, -1)), axis=1)
    ref = reference_pose(np.stack([a.shape.project(p)[1] for p in src[ok]]))
    al = frame_alignment(a, b)
    ref_t = pose_to_target_frame(ref, al)
    anchor = b.shape.project(canvas[STILL])[1]
    for i, q in _poses(res).items():
        q_t = pose_to_target_frame(a.shape.project(src[i])[1], al)
        want = compose_similarity(anchor, compose_similarity(invert_similarity(ref_t), q_t))
        np.testing.assert_allclose(q, want, atol=1e-9)


def test_moved_canvas_is_a_rigid_move_of_the_canvas(data):
    d, _, canvas = data
    b = load_model(d / "B.npz")
    bg = E.BackgroundVideo(d / "canvas.mp4", d / "canvas.npy", b, STILL)
    try:
        anchor = bg.anchor(0)
        still = bg.canvas(0)
        assert bg.moved_canvas(0, anchor) is still
        # the face moved by whole pixels: the canvas moves with it, exactly
        shifted = compose_similarity(np.array([0.0, 0.0, 5.0, -3.0]), anchor)
        moved = bg.moved_canvas(0, shifted)
        np.testing.assert_array_equal(moved[10:-10, 10:-10], still[13:-7, 5:-15])
        assert bg.size == (CW, CH)
        # the canvas face's points move with it (the video path warps from them)
        np.testing.assert_array_equal(bg.points(0), canvas[STILL])
        np.testing.assert_array_equal(bg.moved_points(0, anchor), bg.points(0))
        np.testing.assert_allclose(bg.moved_points(0, shifted), canvas[STILL] + [5.0, -3.0])
    finally:
        bg.close()


def test_canvas_sequence_loops_with_the_canvas_pose(data):
    d, src, canvas = data
    s = _settings(d, pose_gain=0.0)  # no transfer: A's face on B's video, sequence
    res = _export(d, "seq.mp4", s, target=False)
    a = load_model(d / "A.npz")
    for i, q in _poses(res).items():
        np.testing.assert_allclose(q, a.shape.project(canvas[i % CN])[1], atol=1e-9)
    out = _frames(res.path)
    frames = _frames(d / "canvas.mp4")
    assert len(out) == N
    assert _same(out[FAILED], frames[FAILED % CN])


def test_canvas_gaps_take_the_nearest_tracked_pose(data):
    d, _, canvas = data
    b = load_model(d / "B.npz")
    gappy = canvas.copy()
    gappy[[0, 2, 3]] = np.nan  # 0 -> 1; 2 -> 1 (a tie takes the earlier); 3 -> 4
    np.save(d / "canvas_gaps.npy", gappy)
    bg = E.BackgroundVideo(d / "canvas.mp4", d / "canvas_gaps.npy", b)
    try:
        for i, j in ((0, 1), (1, 1), (2, 1), (3, 4), (CN + 3, 4), (CN + 5, 5)):
            np.testing.assert_array_equal(bg.anchor(i), b.shape.project(canvas[j])[1])
    finally:
        bg.close()


def test_background_video_refusals(data):
    d, _, canvas = data
    with pytest.raises(ValueError, match="needs background_video"):
        E.ExportSettings(background="video")
    with pytest.raises(ValueError, match="background_frame"):
        _settings(d, background_frame=-1)
    with pytest.raises(E.ExportError, match="outside the video"):
        _export(d, "bad.mp4", _settings(d, background_frame=CN + 3), target=False)
    bad = canvas.copy()
    bad[2] = np.nan
    np.save(d / "canvas_bad.npy", bad)
    s = _settings(d, background_frame=2, background_track=str(d / "canvas_bad.npy"))
    with pytest.raises(E.ExportError, match="no face in frame 2"):
        _export(d, "bad.mp4", s, target=False)


def test_reproduce_checks_the_background(data, tmp_path):
    d, _, _ = data
    s = _settings(d, background_frame=STILL, transfer_target="B", transfer_mode="map")
    res = _export(d, "rep.mp4", s)
    again = E.reproduce(res.record_path, tmp_path / "again.mp4")
    for x, y in zip(_frames(res.path), _frames(again.path)):
        np.testing.assert_array_equal(x, y)


# ---------------------------------------------------------------------------- detail
def test_residual_gives_back_the_samples(data):
    d, src, _ = data
    a = load_model(d / "A.npz")
    proj, tex = E._Projector(a), E._Texturer(a)
    frame = _frames(d / "src.mp4")[0]
    lam = proj(frame, src[0])
    vals = proj.last_values
    t = tex(lam, tex.residual(vals, lam))
    rows, cols = a.base.pixels[:, 0], a.base.pixels[:, 1]
    np.testing.assert_allclose(t[rows, cols], np.clip(vals, 0, 1), atol=2e-6)
    half = tex(lam, tex.residual(vals, lam, 0.5))
    np.testing.assert_allclose(
        half[rows, cols], np.clip(0.5 * (vals + tex(lam)[rows, cols]), 0, 1), atol=2e-6
    )


def test_detail_brings_the_frame_back_at_gain_1(data, tmp_path):
    d, _, _ = data
    # a face the model cannot represent: person A's shapes with another person's texture
    src = _video(tmp_path / "other.mp4", SyntheticFace.create(7), 6, W, H, 0.3)
    np.save(tmp_path / "other.npy", src)
    a = load_model(d / "A.npz")
    frames = _frames(tmp_path / "other.mp4")
    from studio.core.render_cpu import rasterise_triangles

    errs = {}
    for w in (0.0, 1.0):
        s = E.ExportSettings(detail=w, crf=0, render="model")  # detail: model-only
        res = E.export_video(
            tmp_path / "other.mp4",
            a,
            tmp_path / "other.npy",
            tmp_path / f"detail{w:g}.mp4",
            s,
            renderer="cpu",
            record=True,
        )
        out = _frames(res.path)
        e = []
        for i in range(len(frames)):
            inside = rasterise_triangles(src[i], a.template.triangles, (H, W)) >= 0
            inside = cv2.erode(inside.astype(np.uint8), np.ones((7, 7), np.uint8)).astype(bool)
            e.append(np.abs(out[i].astype(float) - frames[i])[inside].mean())
        errs[w] = float(np.mean(e))
        assert E.read_record(res.record_path)["settings"]["detail"] == w
    assert errs[1.0] < 0.5 * errs[0.0]
    with pytest.raises(ValueError, match="detail"):
        E.ExportSettings(detail=1.0, manipulation={"transfer_target": "B"})
    with pytest.raises(ValueError, match="detail"):
        E.ExportSettings(detail=1.5)


def test_cli_background_and_detail_options():
    from studio.cli import export as cli

    ap = argparse.ArgumentParser()
    cli.add_export_arguments(ap)
    args = ap.parse_args(
        "v.mp4 -m A.npz --track t.csv -o o.mp4 --target B.npz --transfer map "
        "--background-video b.mp4 --background-track b.csv --background-frame 7".split()
    )
    s = cli.settings_from_args(args)
    assert s.background == "video" and s.background_frame == 7
    assert s.background_video == str(Path("b.mp4").resolve())
    assert s.background_track == str(Path("b.csv").resolve())
    args = ap.parse_args("v.mp4 -m A.npz --track t.csv -o o.mp4 --detail 0.5".split())
    assert cli.settings_from_args(args).detail == 0.5
    for bad in ("--background-frame 3", "--background-video b.mp4"):
        args = ap.parse_args(f"v.mp4 -m A.npz --track t.csv -o o.mp4 {bad}".split())
        with pytest.raises(E.ExportError, match="background"):
            cli.settings_from_args(args)


@pytest.mark.parametrize(("cache", "n_decoded"), [(32, 2 * CN), (4, 2 * CN + 2)])
def test_a_canvas_sequence_is_decoded_once_and_as_read_by_index(
    data, monkeypatch, cache, n_decoded
):
    """The sequence's frames come from the opening check's decoder, then in order (a canvas
    frame is decoded once per loop, not twice as the check's and the reader's by index); a
    canvas the reader's cache holds is looped from it (its second loop decoded by index,
    then no more). Every frame equals VideoReader.read's, also out of order."""
    import studio.io.video as V
    import studio.pipeline.export.inputs as I
    from studio.pipeline.export.inputs import BackgroundVideo

    d, _, _ = data
    with VideoReader(d / "canvas.mp4") as r:
        want = [r.read(k) for k in range(CN)]
    decoded = []
    real = V.VideoReader._decoded

    def counted(self, container, stream):
        for f in real(self, container, stream):
            decoded.append(f.pts)
            yield f

    monkeypatch.setattr(V.VideoReader, "_decoded", counted)
    monkeypatch.setattr(I, "BACKGROUND_CACHE_FRAMES", cache)
    bg = BackgroundVideo(d / "canvas.mp4", d / "canvas.npy", load_model(d / "B.npz"))
    try:
        for i in range(2 * CN + 2):  # loops twice over the canvas
            for _ in range(2):  # a frame asks for its canvas more than once
                np.testing.assert_array_equal(bg.canvas(i), want[i % CN])
        assert len(decoded) == n_decoded
        for j in (5, 2, 6, 0):  # out of order
            np.testing.assert_array_equal(bg.canvas(j), want[j])
    finally:
        bg.close()
    assert bg._seq is None
