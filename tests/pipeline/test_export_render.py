"""The export on the one compositor: ``render="video"`` (the frame's own pixels, the
default) and ``"model"``; what a copy or map may show (never a pixel of the source
person's frame); the record's ``render`` and ``face``; ``--render`` on the CLI."""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import pytest

from studio.core.synthetic import SyntheticFace
from studio.io.model_file import load_model
from studio.io.video import VideoReader, VideoWriter
from studio.pipeline import export as E
from tests.pipeline.export_inputs import save_person, talking_video

W, H, N, FPS = 192, 160, 10, 25
LOST = 4  # tracking lost on this frame of the source


def _frames(path: Path) -> list[np.ndarray]:
    with VideoReader(path) as r:
        return [img for _, _, img in r.frames()]


def _pattern(seed: int) -> np.ndarray:
    """(H, W) float: a unique high-contrast pattern, random +-1 in 3 x 3 px blocks."""
    rng = np.random.default_rng(seed)
    blocks = rng.choice([-1.0, 1.0], size=(H // 3 + 1, W // 3 + 1))
    return np.kron(blocks, np.ones((3, 3)))[:H, :W]


def _highpass(grey: np.ndarray) -> np.ndarray:
    g = grey.astype(np.float64)
    return g - cv2.GaussianBlur(g, (0, 0), 2.0)


def _correlation(image: np.ndarray, pattern: np.ndarray, where=None) -> float:
    """Normalised correlation of the image's fine detail with the pattern's (over the
    pixels ``where``, default all)."""
    a = _highpass(cv2.cvtColor(image, cv2.COLOR_RGB2GRAY))
    b = _highpass(pattern)
    if where is not None:
        a, b = a[where], b[where]
    a, b = a - a.mean(), b - b.mean()
    return float((a * b).sum() / np.sqrt((a * a).sum() * (b * b).sum()))


def _video(path, face, phase, pattern=None):
    return talking_video(
        path,
        face,
        N,
        (W, H),
        FPS,
        amplitude=0.3,  # within +-3 sd
        step=0.5,
        scale=80.0,
        n_modes=5,
        phase=phase,
        rotation=3.0,
        sway=4.0,
        lift=6.0,
        first_background=3,
        pattern=pattern,  # over the face and the background alike
    )


@pytest.fixture(scope="module")
def data(tmp_path_factory):
    d = tmp_path_factory.mktemp("export_render")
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
    pattern = _pattern(7)
    src = _video(d / "src.mp4", fa, 0.0, pattern)
    src[LOST] = np.nan
    np.save(d / "src.npy", src)
    np.save(d / "canvas.npy", _video(d / "canvas.mp4", fb, 1.0))
    return d, pattern


def _export(d, name, target=None, **settings):
    settings.setdefault("crf", 0)
    return E.export_video(
        d / "src.mp4",
        d / "A.npz",
        d / "src.npy",
        d / name,
        E.ExportSettings.from_dict(settings),
        target_model=None if target is None else d / f"{target}.npz",
        renderer="cpu",
    )


def _with_canvas(d, **kw):
    return dict(
        background="video",
        background_video=str(d / "canvas.mp4"),
        background_track=str(d / "canvas.npy"),
        **kw,
    )


# ---------------------------------------------------------------------------- video mode
def test_video_mode_at_gain_1_gives_back_the_source(data):
    d, _ = data
    res = _export(d, "gain1.mp4")
    rec = E.read_record(res.record_path)
    assert rec["version"] == E.EXPORT_VERSION == 3
    assert rec["settings"]["render"] == "video" and rec["face"] == "video"
    # the source's own frames: the export passes the decoded yuv planes through (only the
    # pixels the face changes go through RGB), so at crf 0 it is the source exactly (it was
    # the source's RGB encoded again, a +-1..14 round trip, before the yuv passthrough)
    for x, y in zip(_frames(res.path), _frames(d / "src.mp4"), strict=True):
        np.testing.assert_array_equal(x, y)


def test_video_mode_keeps_the_frames_detail_where_model_mode_does_not(data):
    """The source's fine pattern inside the face survives a gain in video mode and is gone
    from the model-only face."""
    d, pattern = data
    video = _frames(_export(d, "v15.mp4", shape_gain=1.5).path)
    model = _frames(_export(d, "m15.mp4", shape_gain=1.5, render="model").path)
    src = np.load(d / "src.npy")
    a = load_model(d / "A.npz")
    from studio.core.render_cpu import rasterise_triangles

    i = 2
    face = rasterise_triangles(src[i], a.template.triangles, (H, W)) >= 0
    face = cv2.erode(face.astype(np.uint8), np.ones((9, 9), np.uint8)).astype(bool)

    assert _correlation(video[i], pattern, face) > 0.5
    assert abs(_correlation(model[i], pattern, face)) < 0.2


# ---------------------------------------------------------------------------- no leak
@pytest.mark.parametrize(
    ("name", "target", "settings", "face"),
    [
        ("map_plain.mp4", "B", dict(transfer_target="B", transfer_mode="map"), "model-only"),
        ("copy_plain.mp4", "B", dict(transfer_target="B", transfer_mode="copy"), "model-only"),
        (
            "map_canvas.mp4",
            "B",
            dict(transfer_target="B", transfer_mode="map", pose_gain=0.0),
            "video",
        ),
        (
            "copy_still.mp4",
            "B",
            dict(transfer_target="B", transfer_mode="copy", background_frame=2),
            "video",
        ),
        (
            "map_canvas_model.mp4",
            "B",
            dict(transfer_target="B", transfer_mode="map", render="model"),
            "model-only",
        ),
    ],
)
def test_no_pixel_of_the_source_reaches_a_copy_or_map(data, name, target, settings, face):
    d, pattern = data
    if "canvas" in name or "still" in name:
        settings = _with_canvas(d, **settings)
    res = _export(d, name, target, **settings)
    rec = E.read_record(res.record_path)
    assert rec["face"] == face
    out = _frames(res.path)
    assert len(out) == N and res.failed_frames == [LOST]
    corr = [abs(_correlation(img, pattern)) for img in out]
    assert max(corr) < 0.05, corr  # the lost frame included


def test_the_pattern_is_found_where_it_is(data):
    """The control of the test above: a gain export of the source shows the pattern."""
    d, pattern = data
    out = _frames(_export(d, "control.mp4", shape_gain=1.5).path)
    corr = [_correlation(img, pattern) for img in out]
    assert min(corr) > 0.5, corr


def test_a_copy_without_a_canvas_holds_its_last_frame_when_tracking_is_lost(data):
    d, _ = data
    res = _export(d, "hold.mp4", "B", transfer_target="B", transfer_mode="copy")
    out = _frames(res.path)
    assert np.array_equal(out[LOST], out[LOST - 1]) or (
        np.abs(out[LOST].astype(int) - out[LOST - 1]).mean() < 0.5
    )
    assert any("model-only" in n for n in res.notes)
    corner = out[0][1, 1].astype(int)
    assert np.abs(corner - 128).max() <= 3  # the plain background colour


def test_plain_background_is_model_only(data):
    d, _ = data
    res = _export(d, "plain.mp4", background="plain", background_colour=(10, 200, 30))
    rec = E.read_record(res.record_path)
    assert rec["face"] == "model-only" and rec["settings"]["render"] == "video"


# ---------------------------------------------------------------------------- FrameRenderer
def test_frame_renderer_is_the_export(data):
    """One FrameRenderer frame by frame over the decoded source gives the exported
    frames (before encoding: compared after one lossless encode of both). The export
    decodes to yuv planes (the passthrough), so they are given as such."""
    d, _ = data
    s = E.ExportSettings(manipulation={"shape_gain": 1.7, "pose_gain": 0.5}, crf=0)
    res = _export(d, "fr.mp4", shape_gain=1.7, pose_gain=0.5)
    a = load_model(d / "A.npz")
    pts = np.load(d / "src.npy")
    ok = np.all(np.isfinite(pts.reshape(N, -1)), axis=1)
    ref = E.track_reference(a, pts, ok)
    fr = E.FrameRenderer(a, s, size=(W, H), renderer="cpu", fps=FPS, reference=ref)
    with VideoReader(d / "src.mp4") as r:
        yuv = [img for _, _, img in r.frames(yuv=True)]
        colour = r.yuv_colour
    with VideoWriter(d / "fr_direct.mp4", FPS, W, H, preset=s.preset, crf=0, colour=colour) as wr:
        for i, img in enumerate(yuv):
            out = fr.render(i, img, pts[i] if ok[i] else None)
            assert out.tracked == ok[i]
            wr.write(out.image)
    fr.close()
    for x, y in zip(_frames(res.path), _frames(d / "fr_direct.mp4")):
        np.testing.assert_array_equal(x, y)


# ---------------------------------------------------------------------------- CLI
def test_cli_render_option(data, capsys):
    from studio.cli.main import main

    d, _ = data
    argv = [
        "export",
        str(d / "src.mp4"),
        "-m",
        str(d / "A.npz"),
        "--track",
        str(d / "src.npy"),
        "-o",
        str(d / "cli_model.mp4"),
        "--render",
        "model",
        "--renderer",
        "cpu",
        "-q",
    ]
    assert main(argv) == 0
    rec = json.loads((d / "cli_model.json").read_text())
    assert rec["settings"]["render"] == "model" and rec["face"] == "model-only"
    argv[argv.index("model")] = "photo"
    with pytest.raises(SystemExit) as e:
        main(argv)
    assert e.value.code == 2
    assert "photo" in capsys.readouterr().err


# ---------------------------------------------------------------------------- projection
def test_face_box_projector_agrees_with_the_whole_frame(data):
    """A face larger than the model's base frame is shrunk from its box, not the whole
    frame: the same appearance parameters to 2e-3 sd (the box's corner aligned with the
    area filter's grid), where an unaligned box is off by far more."""
    d, _ = data
    a = load_model(d / "A.npz")
    frame = _frames(d / "src.mp4")[1]
    pts = np.load(d / "src.npy")[1]
    big = cv2.resize(frame, None, fx=3.3, fy=3.3, interpolation=cv2.INTER_CUBIC)
    bpts = (pts + 0.5) * 3.3 - 0.5
    bpts = bpts + [37.0, 21.0]  # the face away from the frame's corner
    big = np.pad(big, ((21, 40), (37, 50), (0, 0)), mode="edge")
    want = a.project_appearance(big, bpts)
    got = E.FaceBoxProjector(a)(big, bpts)
    assert np.abs(got - want).max() < 2e-3
    unaligned = E.FaceBoxProjector(a)
    unaligned.ALIGN_SEARCH_PX = 0
    assert np.abs(unaligned(big, bpts) - want).max() > 5 * np.abs(got - want).max()


def test_face_of_says_what_the_renderer_draws(data):
    d, _ = data
    a, b = load_model(d / "A.npz"), load_model(d / "B.npz")
    canvas = _with_canvas(d)
    cases = [
        ({}, "video"),
        ({"render": "model"}, "model-only"),
        ({"background": "plain"}, "model-only"),
        ({"transfer_target": "B"}, "model-only"),
        ({"transfer_target": "B", **canvas}, "video"),
        ({"transfer_target": "B", "render": "model", **canvas}, "model-only"),
    ]
    for settings, face in cases:
        s = E.ExportSettings.from_dict(settings)
        assert E.face_of(s) == face, settings
        bg = (
            E.BackgroundVideo(d / "canvas.mp4", d / "canvas.npy", b)
            if "background_video" in settings
            else None
        )
        fr = E.FrameRenderer(
            a, s, target_model=b, size=(W, H), renderer="cpu", fps=FPS, background=bg
        )
        assert fr.face == face, settings
        fr.close()
        if bg is not None:
            bg.close()
