"""Stimulus export: H.264 out with audio, settings record, reproduce, export sets."""

from __future__ import annotations

import csv
import json
from pathlib import Path

import numpy as np
import pytest

from studio.core.builder import build_aam
from studio.core.render_cpu import prepare_texture
from studio.core.synthetic import SyntheticFace, make_training_set
from studio.errors import Cancelled
from studio.io.model_file import load_model, save_model
from studio.io.synthvideo import synth_frame, write_test_audio
from studio.io.video import VideoReader, VideoWriter, file_sha256, probe
from studio.pipeline import export as E
from studio.pipeline.track import Track, read_track_csv, write_track_csv

W, H, N, FPS = 224, 192, 16, 25
FAILED = 5  # tracking "failed" on this frame


def _frames(path: Path) -> list[np.ndarray]:
    with VideoReader(path) as r:
        return [img for _, _, img in r.frames()]


@pytest.fixture(scope="module")
def data(tmp_path_factory):
    d = tmp_path_factory.mktemp("export")
    face = SyntheticFace.create(0)
    images, shapes, _, _ = make_training_set(12, seed=1, face=face)
    a = build_aam(
        images,
        shapes,
        face.template,
        shape_modes=5,
        appearance_modes=8,
        fit_sizes=(32.0,),
        person="A",
    )
    save_model(d / "A.npz", a)
    other = SyntheticFace.create(5)
    images, shapes, _, _ = make_training_set(12, seed=2, face=other)
    b = build_aam(
        images,
        shapes,
        other.template,
        shape_modes=5,
        appearance_modes=8,
        fit_sizes=(32.0,),
        person="B",
        segmented=True,
    )
    save_model(d / "B.npz", b)
    # the source: person A talking over the synthetic test background, with a tone
    audio = write_test_audio(d / "tone.m4a", duration=N / FPS)
    pts = []
    with VideoWriter(d / "src.mp4", FPS, W, H, audio_from=audio, preset="veryfast") as w:
        for i in range(N):
            p = 0.8 * np.sin(np.arange(5) + i * 0.4)
            s = face.shape(
                p,
                scale=100.0,
                rotation_deg=2 * np.sin(i / 3),
                centre=(W / 2 + 4 * np.sin(i / 4), H / 2 + 8),
            )
            w.write(face.render(s, (H, W), background=synth_frame(i, W, H)))
            pts.append(s)
    track = np.array(pts)
    track[FAILED] = np.nan
    np.save(d / "track.npy", track)
    write_track_csv(d / "track.csv", _as_track(a, track), a)
    return d, track


def _as_track(model, points, first=0):
    ok = np.all(np.isfinite(points.reshape(len(points), -1)), axis=1)
    k = len(points)
    sp = np.full((k, model.n_shape_modes), np.nan)
    pose = np.full((k, 4), np.nan)
    for i in np.flatnonzero(ok):
        sp[i], pose[i] = model.shape.project(points[i])
    return Track(
        points=points,
        success=ok,
        residual=np.where(ok, 0.01, np.nan),
        shape_params=sp,
        pose=pose,
        appearance_params=None,
        timestamps=(first + np.arange(k)) / FPS,
        fit_ms=np.zeros(k),
        frame_index=first + np.arange(k),
    )


def _export(data, name, settings=None, **kw):
    d, _ = data
    kw.setdefault("renderer", "cpu")
    track = kw.pop("track", d / "track.csv")
    return E.export_video(d / "src.mp4", d / "A.npz", track, d / name, settings, **kw)


@pytest.fixture(scope="module")
def exported(data):
    # crf 0: lossless H.264, so a passed-through frame is the source up to the colour
    # conversion
    # the paper's gain about the mean (the default scales about the neutral face)
    s = E.ExportSettings(manipulation={"shape_gain": 2.0, "gain_reference": "mean"}, crf=0)
    return _export(data, "gain2.mp4", s)


# ---------------------------------------------------------------------------- numerics
def test_projector_matches_the_model(data):
    d, track = data
    model = load_model(d / "A.npz")
    proj = E._Projector(model)
    frames = _frames(d / "src.mp4")
    # the projector samples a crop, so its float32 sample positions round differently
    # (remap works to 1/32 px): agreement to 1e-4 sd, far below anything visible
    for i in (0, 3, 9):
        expect = model.project_appearance(frames[i], track[i])
        assert np.allclose(proj(frames[i], track[i]), expect, atol=1e-4)
    # a face big enough that the frame is shrunk first (the model's level_image path)
    big = np.kron(frames[0], np.ones((3, 3, 1), np.uint8))
    pts = (track[0] + 0.5) * 3 - 0.5
    assert np.allclose(proj(big, pts), model.project_appearance(big, pts), atol=1e-4)


def test_texturer_matches_prepare_texture(data):
    d, _ = data
    for name in ("A.npz", "B.npz"):
        model = load_model(d / name)
        tex = E._Texturer(model)
        lam = np.linspace(-0.5, 0.5, model.n_appearance_modes)
        raw = model.appearance.instance(lam)
        assert raw.min() >= 0 and raw.max() <= 1  # no clipping: fill and clip commute
        expect = prepare_texture(model.appearance_image(lam), model.base.mask)
        assert np.allclose(tex(lam), expect, atol=1e-5)
        # with clipping the face itself still matches (the fill outside it may differ)
        lam = np.linspace(-3, 3, model.n_appearance_modes)
        inside = model.base.mask
        expect = prepare_texture(model.appearance_image(lam), model.base.mask)
        assert np.allclose(tex(lam)[inside], expect[inside], atol=1e-5)


# ---------------------------------------------------------------------------- export
def test_export_is_h264_with_the_source_frames_rate_and_audio(data, exported):
    d, _ = data
    info, src = probe(exported.path), probe(d / "src.mp4")
    assert info.codec == "h264"
    assert info.n_frames == src.n_frames == N
    assert info.rate == src.rate
    assert info.has_audio
    assert exported.n_frames == N and exported.failed_frames == [FAILED]
    out, inp = _frames(exported.path), _frames(d / "src.mp4")
    # the failed frame is passed through (up to H.264), a tracked one is manipulated
    box = data[1][FAILED - 1]
    x0, y0 = np.floor(box.min(0)).astype(int)
    x1, y1 = np.ceil(box.max(0)).astype(int)

    def face_diff(i):
        return np.abs(out[i][y0:y1, x0:x1].astype(int) - inp[i][y0:y1, x0:x1]).mean()

    assert face_diff(FAILED) < 1.5
    assert face_diff(FAILED - 1) > 2 * face_diff(FAILED)
    assert face_diff(FAILED + 1) > 2 * face_diff(FAILED)


def test_settings_record_and_params(data, exported):
    d, _ = data
    rec = json.loads(exported.record_path.read_text())
    assert rec["format"] == "studio-export"
    assert rec["source"]["sha256"] == file_sha256(d / "src.mp4")
    assert rec["model"]["sha256"] == file_sha256(d / "A.npz")
    assert rec["target_model"] is None
    assert rec["frame_count"] == N and rec["failed_frames"] == [FAILED]
    assert rec["renderer"] == "cpu" and rec["studio_version"]
    s = E.ExportSettings.from_dict(rec["settings"])
    assert s.manipulation.shape_gain == 2.0 and s.background == "composite"
    with open(exported.params_path, newline="") as f:
        rows = list(csv.reader(f))
    header, body = rows[0], rows[1:]
    assert header[:6] == ["frame", "tracked", "pose_a", "pose_b", "pose_tx", "pose_ty"]
    assert len(header) == 6 + 5 + 8
    assert [int(r[0]) for r in body] == list(range(N))
    assert body[FAILED][1] == "0" and all(r[1] == "1" for i, r in enumerate(body) if i != FAILED)
    # the recorded shape parameters are the gain times the tracked ones (within +-3 sd, and
    # the limit after a gain of 2 about the mean is +-6 sd), or, where that folds the mesh,
    # the fold guard's step back toward the mean along the same line
    model = load_model(d / "A.npz")
    p, _ = model.shape.project(read_track_csv(d / "track.csv").points[0])
    assert np.abs(p).max() < 3
    got = np.array([float(v) for v in body[0][6:11]])
    c = float(got @ p / (p @ p))
    assert np.allclose(got, c * p, atol=1e-9) and 1.0 < c <= 2.0


def test_reproduce_gives_the_same_video(data, exported):
    again = E.reproduce(exported.record_path)
    assert again.path != exported.path and again.path.exists()
    a, b = _frames(exported.path), _frames(again.path)
    assert len(a) == len(b) == N
    for x, y in zip(a, b):
        assert np.array_equal(x, y)


def test_reproduce_refuses_changed_inputs(data, exported, tmp_path):
    rec = json.loads(exported.record_path.read_text())
    rec["source"]["sha256"] = "0" * 64
    p = tmp_path / "changed.json"
    p.write_text(json.dumps(rec))
    with pytest.raises(E.ExportError, match="has changed"):
        E.reproduce(p)


def test_plain_background_and_transfer(data):
    d, _ = data
    s = E.ExportSettings(
        background="plain",
        background_colour=(10, 20, 30),
        manipulation={"transfer_target": "B", "transfer_mode": "map"},
    )
    res = _export(data, "mapB.mp4", s, target_model=d / "B.npz")
    rec = json.loads(res.record_path.read_text())
    assert rec["target_model"]["sha256"] == file_sha256(d / "B.npz")
    frame = _frames(res.path)[2]
    assert np.abs(frame[2, 2].astype(int) - [10, 20, 30]).max() <= 3  # a corner: background
    assert np.abs(frame[H // 2 + 8, W // 2].astype(int) - [10, 20, 30]).max() > 30  # the face
    with pytest.raises(E.ExportError, match="give that model"):
        _export(data, "x.mp4", s)


def test_cancel_leaves_no_output(data):
    d, _ = data
    calls = []

    def cancel():
        calls.append(1)
        return len(calls) > 3

    with pytest.raises(Cancelled):
        _export(data, "cancelled.mp4", None, cancel=cancel)
    assert not (d / "cancelled.mp4").exists()
    assert not (d / "cancelled.json").exists()


def test_track_must_fit_the_model(data):
    _, track = data
    with pytest.raises(E.ExportError, match="points"):
        _export(data, "bad.mp4", None, track=track[:, :60])


def test_track_objects_arrays_and_partial_tracks(data):
    """A Track whose rows start at frame 3 (and end early): the frames it lacks are passed
    through; an array track gives the same video as the CSV."""
    d, track = data
    model = load_model(d / "A.npz")
    part = _as_track(model, track[3:12], first=3)
    res = _export(data, "partial.mp4", None, track=part, record=False)
    assert res.failed_frames == [0, 1, 2, FAILED, *range(12, N)]
    a = _export(data, "from_csv.mp4", None, record=False)
    np.save(d / "csv_points.npy", read_track_csv(d / "track.csv").points)
    b = _export(data, "from_npy.mp4", None, track=d / "csv_points.npy", record=False)
    assert not a.record_path.exists()
    for x, y in zip(_frames(a.path), _frames(b.path)):
        assert np.array_equal(x, y)


@pytest.mark.gl
def test_gl_renderer_agrees_with_cpu(data, exported):
    try:
        from studio.render.gl import GLRenderer

        GLRenderer(8, 8).release()
    except Exception as e:  # noqa: BLE001
        pytest.skip(f"no OpenGL: {e}")
    res = _export(
        data,
        "gain2_gl.mp4",
        E.ExportSettings(manipulation={"shape_gain": 2.0, "gain_reference": "mean"}, crf=0),
        renderer="gl",
    )
    assert res.renderer == "gl"
    gl = _frames(res.path)
    for x, y in zip(gl, _frames(exported.path)):
        assert np.abs(x.astype(int) - y).mean() < 0.5
    # a GL export reproduces exactly too
    again = _frames(E.reproduce(res.record_path).path)
    assert all(np.array_equal(x, y) for x, y in zip(gl, again))


# ---------------------------------------------------------------------------- export sets
def test_export_set_makes_every_condition_and_a_manifest(data):
    d, _ = data
    spec = {
        "format": "studio-export-set",
        "version": 1,
        "video": "src.mp4",
        "model": "A.npz",
        "track": "track.csv",
        "output_dir": "set_out",
        "renderer": "cpu",
        "settings": {"transfer_mode": "map", "crf": 20},
        "conditions": {"shape_gain": [0.5, 1.5], "target": [None, "B.npz"]},
        "name": "{video}_{target}_sg{shape_gain}",
    }
    (d / "set.json").write_text(json.dumps(spec))
    _, conds = E.read_export_set(d / "set.json")
    assert [c.out_path.name for c in conds] == [
        "src_none_sg0.5.mp4",
        "src_B_sg0.5.mp4",
        "src_none_sg1.5.mp4",
        "src_B_sg1.5.mp4",
    ]
    seen = []
    # in this process: Dask runs of export sets (worker processes, byte-identical to this)
    # are tests/pipeline/test_batch.py's and tests/cli/test_batch_cli.py's
    manifest = E.export_set(d / "set.json", workers=0, progress=lambda i, n: seen.append((i, n)))
    assert seen[-1] == (4, 4)
    entries = list(E.iter_manifest(manifest))
    assert len(entries) == 4
    for e, c in zip(entries, conds):
        assert e["status"] == "ok", e
        assert Path(e["path"]) == c.out_path and c.out_path.exists()
        assert probe(c.out_path).n_frames == N
        assert e["sha256"] == file_sha256(c.out_path)
        rec = json.loads(Path(e["record"]).read_text())
        assert rec["settings"]["manipulation"]["shape_gain"] == c.factors["shape_gain"]
        assert (rec["target_model"] is None) == (c.target is None)


# ---------------------------------------------------------------------------- CLI
def test_cli_options_make_the_settings():
    import argparse

    from studio.cli import export as cli

    ap = argparse.ArgumentParser()
    cli.add_export_arguments(ap)
    args = ap.parse_args(
        "v.mp4 -m A.npz --track t.csv -o o.mp4 --shape-gain 1.5 --appearance-gain 0.5 "
        "--pose-gain 0 --target B.npz --transfer map --smooth 1.5,0.2 --delay 2 "
        "--ramp 0,1,2,0.5 --background plain --background-colour 1,2,3 --renderer cpu".split()
    )
    s = cli.settings_from_args(args)
    m = s.manipulation
    assert (m.shape_gain, m.appearance_gain, m.pose_gain) == (1.5, 0.5, 0.0)
    assert (m.transfer_target, m.transfer_mode, m.delay_frames) == ("B", "map", 2)
    assert (m.smoothing.min_cutoff, m.smoothing.beta) == (1.5, 0.2)
    assert (m.ramp.from_gain, m.ramp.to_gain, m.ramp.duration_s, m.ramp.start_s) == (
        0.0,
        1.0,
        2.0,
        0.5,
    )
    assert s.background == "plain" and s.background_colour == (1, 2, 3)
    args = ap.parse_args("v.mp4 -m A.npz --track t.csv -o o.mp4 --transfer map".split())
    with pytest.raises(E.ExportError, match="needs --target"):
        cli.settings_from_args(args)


def test_cli_export_runs(data, capsys):
    from studio.cli.main import main

    d, _ = data
    argv = [
        "export",
        str(d / "src.mp4"),
        "-m",
        str(d / "A.npz"),
        "--track",
        str(d / "track.npy"),
        "-o",
        str(d / "cli.mp4"),
        "--shape-gain",
        "0.5",
        "--renderer",
        "cpu",
    ]
    assert main(argv) == 0
    assert probe(d / "cli.mp4").n_frames == N
    rec = json.loads((d / "cli.json").read_text())
    assert rec["settings"]["manipulation"]["shape_gain"] == 0.5
    assert "wrote" in capsys.readouterr().out
    assert main(argv[:-4] + ["--target", str(d / "missing.npz")]) == 2
    assert "missing.npz" in capsys.readouterr().err


def test_gl_falls_back_to_cpu_with_a_note(data, monkeypatch):
    import studio.render.gl as gl

    def no_gl(*a, **k):
        raise gl.GLUnavailable("no EGL here")

    monkeypatch.setattr(gl, "GLRenderer", no_gl)
    s = E.ExportSettings(render="model")  # the model-only face is drawn by GLRenderer
    res = _export(data, "fallback.mp4", s, renderer="gl", record=False)
    assert res.renderer == "cpu"
    assert any("OpenGL unavailable" in n for n in res.notes)


@pytest.mark.parametrize("rotation", [0, 90])
def test_a_phone_videos_rotation_tag_is_carried_onto_the_stimulus(data, tmp_path, rotation):
    """A phone video stores its frames sideways with a display rotation; the stimulus keeps
    the frames as decoded, so it must carry the same tag to play upright as its source."""
    d, _ = data
    src = tmp_path / f"phone{rotation}.mp4"
    with (
        VideoReader(d / "src.mp4") as r,
        VideoWriter(src, FPS, W, H, preset="veryfast", rotation=rotation) as w,
    ):
        for _, _, img in r.frames():
            w.write(img)
    assert abs(VideoReader(src).rotation) == rotation  # the source is tagged
    out = tmp_path / f"stim{rotation}.mp4"
    E.export_video(src, d / "A.npz", d / "track.csv", out, renderer="cpu")
    with VideoReader(src) as a, VideoReader(out) as b:
        assert b.rotation == a.rotation
        assert abs(b.rotation) == rotation
