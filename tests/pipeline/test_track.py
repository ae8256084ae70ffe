"""Tracking synthetic videos with known shapes: following, losing, re-acquiring; CSV files."""

from __future__ import annotations

import json
import time

import cv2
import numpy as np
import pytest

from studio.core.builder import build_aam
from studio.core.synthetic import make_training_set
from studio.io.video import VideoWriter
from studio.pipeline.track import (
    Track,
    Tracker,
    TrackFileError,
    _shape_limit,
    read_track_csv,
    track_to_document,
    track_video,
    write_track_csv,
)

H, W, FPS = 288, 360, 25


@pytest.fixture(scope="module")
def synth():
    images, shapes, _, face = make_training_set(20, seed=0, image_shape=(H, W))
    return build_aam(images, shapes, face.template), face


@pytest.fixture(scope="module")
def background():
    rng = np.random.default_rng(0)
    return cv2.GaussianBlur(rng.integers(20, 90, (H, W, 3)).astype(np.uint8), (0, 0), 3)


def talking(face, i):
    """Frame i of a talking, nodding, drifting face: (68, 2) landmarks."""
    t = i / FPS
    p = np.array(
        [
            0.5 * max(0.0, np.sin(2 * np.pi * 1.3 * t)),
            0.4 * np.sin(2 * np.pi * 0.4 * t),
            0.4 * np.sin(2 * np.pi * 0.7 * t),
            0.0,
            0.0,
        ]
    )
    scale = 144 * (1 + 0.04 * np.sin(0.9 * t))
    centre = (180 + 15 * np.sin(0.8 * t), 144 + 8 * np.cos(0.5 * t))
    return face.shape(p, scale, 4 * np.sin(0.6 * t), centre)


def write_video(path, face, background, shapes):
    """shapes: per frame (68, 2) or None for a frame without the face."""
    with VideoWriter(path, FPS, W, H) as w:
        for pts in shapes:
            w.write(background if pts is None else face.render(pts, (H, W), background))
    return path


def errors(track, truth):
    return np.array(
        [
            np.linalg.norm(track.points[i] - t, axis=1).mean() if t is not None else np.nan
            for i, t in enumerate(truth)
        ]
    )


def test_follows_a_talking_face(synth, background, tmp_path):
    model, face = synth
    truth = [talking(face, i) for i in range(40)]
    video = write_video(tmp_path / "talk.mp4", face, background, truth)
    calls = []
    t0 = time.perf_counter()
    track = track_video(
        video, model, init_points=truth[0], progress=lambda d, t: calls.append((d, t))
    )
    wall_ms = 1e3 * (time.perf_counter() - t0)
    assert isinstance(track, Track) and track.n_frames == 40 and track.complete
    assert track.success.all()
    err = errors(track, truth)
    assert err.max() < 0.8 and err.mean() < 0.4
    np.testing.assert_array_equal(track.frame_index, np.arange(40))
    np.testing.assert_allclose(track.timestamps, np.arange(40) / FPS, atol=1e-6)
    # the stored parameters describe the stored points
    for i in (0, 17, 39):
        inst = model.shape_instance(track.shape_params[i], track.pose[i])
        np.testing.assert_allclose(inst, track.points[i], atol=1e-6)
    assert track.appearance_params.shape == (40, model.fit_levels[-1].appearance.n_modes)
    assert calls[-1] == (40, 40) and all(a[0] < b[0] for a, b in zip(calls, calls[1:]))
    assert track.meta["video_frames"] == 40 and track.meta["n_success"] == 40
    # per-frame times in ms, within the run's own wall time (exact: test_track_schedule)
    assert np.all(track.fit_ms > 0) and track.fit_ms.sum() <= wall_ms


def test_video_without_a_face(synth, background, tmp_path):
    model, face = synth
    video = write_video(tmp_path / "empty.mp4", face, background, [None] * 25)
    track = track_video(video, model)
    assert track.n_frames == 25 and track.complete
    assert not track.success.any()
    assert np.isnan(track.points).all() and np.isnan(track.shape_params).all()
    assert sum(track.meta["lost_reasons"].values()) == 25


def test_face_leaves_and_returns(synth, background, tmp_path):
    """No initial points: found by the detector, lost while away, re-acquired after."""
    model, face = synth
    truth = [talking(face, i) for i in range(45)]
    truth = [t if i < 15 else None if i < 25 else t + [-50.0, 8.0] for i, t in enumerate(truth)]
    video = write_video(tmp_path / "away.mp4", face, background, truth)
    track = track_video(video, model)
    assert track.n_frames == 45
    err = errors(track, truth)
    assert track.success[:15].all() and err[:15].max() < 1.0
    assert not track.success[15:25].any()
    back = np.flatnonzero(track.success[25:])
    assert len(back) and back[0] <= 5  # re-acquired within the detector's back-off
    assert track.success[25 + back[0] :].all()
    assert np.nanmax(err[25 + back[0] :]) < 1.0
    assert track.meta["n_reinitialised"] >= 2


def test_lost_fit_is_not_drifted_from(synth, background):
    """A frame where the face jumps away is lost; the tracker re-acquires it."""
    model, face = synth
    tracker = Tracker(model, init_points=talking(face, 0), detector="model")
    a = tracker.step(face.render(talking(face, 0), (H, W), background))
    assert a.success and not a.lost and a.reinitialised
    b = tracker.step(face.render(talking(face, 1), (H, W), background))
    assert b.success and not b.reinitialised
    # the face jumps by 100 px: tracking from the last fit fails, the detector finds it
    far = talking(face, 2) + [100.0, 0.0]
    c = tracker.step(face.render(far, (H, W), background))
    assert c.success and c.reinitialised
    assert np.linalg.norm(c.points - far, axis=1).mean() < 1.0
    d = tracker.step(background)
    assert d.lost and np.isnan(d.points).all() and d.reason


def test_truncated_video_gives_partial_track(synth, background, tmp_path):
    model, face = synth
    truth = [talking(face, i) for i in range(30)]
    video = write_video(tmp_path / "full.mp4", face, background, truth)
    data = video.read_bytes()
    cut = tmp_path / "cut.mp4"
    cut.write_bytes(data[: int(len(data) * 0.6)])
    track = track_video(cut, model, init_points=truth[0])
    assert 0 < track.n_frames < 30
    assert track.truncated and not track.complete and track.meta["problem"]
    assert track.success.all()


def test_cancel_returns_partial_track(synth, background, tmp_path):
    model, face = synth
    truth = [talking(face, i) for i in range(20)]
    video = write_video(tmp_path / "c.mp4", face, background, truth)
    seen = []

    def cancel():
        seen.append(1)
        return len(seen) > 5

    track = track_video(video, model, init_points=truth[0], cancel=cancel)
    assert track.n_frames == 5 and track.meta["cancelled"] and not track.complete


def _small_track(model, n=6, lost=(2,)):
    rng = np.random.default_rng(3)
    k, m = model.n_shape_modes, model.fit_levels[-1].appearance.n_modes
    sp = rng.normal(0, 1, (n, k))
    pose = np.array([[0.1 * rng.normal(), 0.05 * rng.normal(), 180 + i, 144 - i] for i in range(n)])
    pts = np.stack([model.shape_instance(sp[i], pose[i]) for i in range(n)])
    app = rng.normal(0, 1, (n, m))
    success = np.ones(n, bool)
    res = rng.uniform(0.005, 0.02, n)
    for i in lost:
        success[i] = False
        pts[i], sp[i], pose[i], app[i] = np.nan, np.nan, np.nan, np.nan
    res[lost[0]] = np.nan
    return Track(
        points=pts,
        success=success,
        residual=res,
        shape_params=sp,
        pose=pose,
        appearance_params=app,
        timestamps=np.arange(n) / FPS,
        fit_ms=np.ones(n),
        frame_index=np.arange(n) + 10,
        meta={"video": "x.mp4", "truncated": False},
    )


def test_csv_round_trip(synth, tmp_path):
    model, _ = synth
    track = _small_track(model)
    path = write_track_csv(tmp_path / "t.csv", track, model)
    header = path.read_text().splitlines()[0].split(",")
    n, k = model.shape.n_points, model.n_shape_modes
    assert header[:6] == ["frame", "timestamp", "success", "residual", "x_0", "x_1"]
    assert header[4 + n] == "y_0" and header[4 + 2 * n : 8 + 2 * n] == [
        "pose_scale",
        "pose_rotation_deg",
        "pose_tx",
        "pose_ty",
    ]
    assert header[8 + 2 * n] == "p_0" and header[8 + 2 * n + k] == "a_0"
    back = read_track_csv(path)
    np.testing.assert_array_equal(back.success, track.success)
    np.testing.assert_array_equal(back.frame_index, track.frame_index)
    np.testing.assert_allclose(back.points, track.points, atol=1e-4, equal_nan=True)
    np.testing.assert_allclose(back.pose, track.pose, atol=1e-5, equal_nan=True)
    np.testing.assert_allclose(back.shape_params, track.shape_params, atol=1e-5, equal_nan=True)
    np.testing.assert_allclose(
        back.appearance_params, track.appearance_params, atol=1e-5, equal_nan=True
    )
    np.testing.assert_allclose(back.residual, track.residual, atol=1e-6, equal_nan=True)
    np.testing.assert_allclose(back.timestamps, track.timestamps, atol=1e-6)
    assert back.meta["video"] == "x.mp4" and back.meta["model"]["n_points"] == 68
    # the lost frame's fields are empty
    row = path.read_text().splitlines()[3].split(",")
    assert row[2] == "0" and row[3] == "" and row[4] == ""
    side = json.loads((tmp_path / "t.csv.json").read_text())
    assert side["format"] == "studio-track"


def test_csv_from_a_real_track_round_trips(synth, background, tmp_path):
    model, face = synth
    truth = [talking(face, i) for i in range(8)] + [None] * 2
    video = write_video(tmp_path / "r.mp4", face, background, truth)
    track = track_video(video, model, init_points=truth[0])
    back = read_track_csv(write_track_csv(tmp_path / "r.csv", track, model))
    np.testing.assert_allclose(back.points, track.points, atol=1e-4, equal_nan=True)
    np.testing.assert_array_equal(back.success, track.success)
    assert back.meta["fps"] == pytest.approx(FPS)


def _set_field(row, i, value):
    f = row.split(",")
    f[i] = value
    return ",".join(f)


@pytest.mark.parametrize(
    "edit, line, words",
    [
        (lambda L: ["frame,time,ok"] + L[1:], 1, "not a track CSV"),
        (lambda L: [L[0].replace("x_1,", "x_one,")] + L[1:], 1, "x_one"),
        (lambda L: L[:2] + [L[2] + ",7"] + L[3:], 3, "fields"),
        (lambda L: L[:3] + [_set_field(L[3], 5, "abc")] + L[4:], 4, "not a number"),
        (lambda L: L[:2] + [_set_field(L[2], 2, "3")] + L[3:], 3, "success"),
        (lambda L: L[:2] + [_set_field(L[2], 0, "")] + L[3:], 3, "empty"),
        (lambda L: L[:1] + [L[2], L[1]] + L[3:], 3, "does not follow"),
    ],
)
def test_damaged_csv_names_file_and_line(synth, tmp_path, edit, line, words):
    model, _ = synth
    path = write_track_csv(tmp_path / "d.csv", _small_track(model, lost=(4,)), model)
    lines = path.read_text().splitlines()
    path.write_text("\n".join(edit(lines)) + "\n")
    with pytest.raises(TrackFileError) as e:
        read_track_csv(path)
    assert e.value.path == path and e.value.line == line
    assert words in str(e.value) and str(path) in str(e.value)


def test_missing_csv(tmp_path):
    with pytest.raises(TrackFileError, match="no such track file"):
        read_track_csv(tmp_path / "nope.csv")


def test_track_to_document(synth):
    model, _ = synth
    track = _small_track(model)
    doc = track_to_document(track, "me")
    # rows by video frame: the run started at frame 10, so rows 0-9 are lost
    first = int(track.frame_index[0])
    assert first == 10 and doc.model == "me" and doc.n_frames == first + track.n_frames
    assert doc.lost[:first].all() and np.isinf(doc.residual[:first]).all()
    assert doc.appearance_params.shape == (doc.n_frames, 0)  # the grey ones are dropped
    assert np.isinf(doc.residual[first + 2]) and not doc.success[first + 2]
    assert np.isnan(doc.pose[first + 2]).all() and np.isnan(doc.shape_params[first + 2]).all()
    np.testing.assert_allclose(doc.points[first:], track.points)
    np.testing.assert_allclose(doc.shape_params[first], track.shape_params[0])
    np.testing.assert_allclose(doc.residual[first], track.residual[0])


def test_prefetching_iterator_passes_items_errors_and_stops():
    from studio.pipeline.track import _prefetched

    it = _prefetched(iter([(i, 0.0, None) for i in range(50)]), 4)
    assert [x[0] for x in it] == list(range(50))
    it.close()

    def broken():
        yield (0, 0.0, None)
        raise ValueError("boom")

    it = _prefetched(broken(), 2)
    assert next(it)[0] == 0
    with pytest.raises(ValueError, match="boom"):
        next(it)
    it.close()

    def endless():
        i = 0
        while True:
            yield (i, 0.0, None)
            i += 1

    it = _prefetched(endless(), 3)
    next(it)
    it.close()  # returns: the thread stopped
    assert not it._thread.is_alive()


def test_shape_limit_is_the_prediction_bound_of_a_new_shape():
    """A new draw's squared Mahalanobis length under a mean and covariance estimated from
    n draws exceeds the limit with the stated probability (Monte Carlo), far above the
    chi-square quantile for few draws, and tends to it for many."""
    from scipy.stats import chi2

    rng = np.random.default_rng(0)
    k, n, trials = 5, 20, 20000
    X = rng.normal(size=(trials, n, k))
    mean = X.mean(1)
    C = np.einsum("tni,tnj->tij", X - mean[:, None], X - mean[:, None]) / (n - 1)
    d = rng.normal(size=(trials, k)) - mean
    t2 = np.einsum("ti,ti->t", d, np.linalg.solve(C, d[..., None])[..., 0])
    for prob in (0.9, 0.99):
        assert np.mean(t2 > _shape_limit(k, n, prob)) == pytest.approx(1 - prob, abs=0.005)
    assert _shape_limit(5, 20) > 2.5 * chi2.ppf(0.9999, 5)
    assert _shape_limit(5, 5000) == pytest.approx(chi2.ppf(0.9999, 5), rel=0.02)
    assert _shape_limit(5, 5) == np.inf and _shape_limit(0, 20) == np.inf


def test_a_shape_beyond_the_chi_square_point_is_tracked(synth, background):
    """Shape parameters at 3 sd in every mode (the model's clamp is 3.5): a legitimate
    new frame for a 20-frame model, though beyond chi-square's 99.99% point."""
    from scipy.stats import chi2

    model, face = synth
    k = model.n_shape_modes
    sp = 3.0 * np.resize([1.0, -1.0], k)
    pts = model.shape_instance(sp, model.training_poses[0])
    img = face.render(pts, (H, W), background)
    tracker = Tracker(model, init_points=pts)
    for _ in range(3):
        st = tracker.step(img)
        assert st.success, st.reason
        assert np.linalg.norm(st.points - pts, axis=1).mean() < 1.5
    assert np.sum(st.shape_params**2) > chi2.ppf(0.9999, k)


# ------------------------------------------------------------------ frame counts, streaming
def _write_edit_list_video(path, face, background, shapes, hidden=2):
    """An MP4 whose first ``hidden`` frames an edit list hides (pts < 0): the header counts
    every sample, fewer frames decode (how phone and web videos over-promise)."""
    from fractions import Fraction

    import av

    with av.open(str(path), "w") as c:
        s = c.add_stream("libx264", rate=FPS, options={"preset": "veryfast", "crf": "18"})
        s.width, s.height, s.pix_fmt = W, H, "yuv420p"
        tb = Fraction(1, FPS)
        s.codec_context.time_base = tb
        for i, pts in enumerate(shapes):
            f = av.VideoFrame.from_ndarray(face.render(pts, (H, W), background), format="rgb24")
            f.pts, f.time_base = i - hidden, tb
            for p in s.encode(f):
                c.mux(p)
        for p in s.encode(None):
            c.mux(p)
    with av.open(str(path)) as c:
        return c.streams.video[0].frames, sum(1 for _ in c.decode(video=0))


def test_a_header_over_promising_frames_is_a_note_and_no_frame_is_dropped(
    synth, background, tmp_path
):
    from studio.pipeline.track import track_video_to_csv

    model, face = synth
    truth = [talking(face, i) for i in range(24)]
    video = tmp_path / "phone.mp4"
    header, decoded = _write_edit_list_video(video, face, background, truth)
    assert (header, decoded) == (24, 22)  # PyAV's own count is the reference
    track = track_video(video, model, init_points=truth[2])
    assert track.n_frames == 22 and list(track.frame_index) == list(range(22))
    assert not track.truncated and track.complete and track.meta["problem"] is None
    assert track.meta["header_frames"] == 24 and track.meta["decoded_frames"] == 22
    assert "promises 24 frames; the file holds 22" in track.meta["video_note"]
    assert errors(track, truth[2:]).max() < 1.0
    run = track_video_to_csv(video, model, tmp_path / "p.csv", init_points=truth[2])
    assert run.n_frames == 22 and run.complete and run.meta["video_note"]
    back = read_track_csv(tmp_path / "p.csv")
    assert back.n_frames == 22 and back.meta["video_note"] == track.meta["video_note"]


def test_streamed_csv_is_the_csv_of_the_track(synth, background, tmp_path):
    from studio.pipeline.track import track_video_to_csv

    model, face = synth
    truth = [talking(face, i) for i in range(12)]
    truth[5] = None  # a lost frame: empty fields
    video = write_video(tmp_path / "s.mp4", face, background, truth)
    track = track_video(video, model, init_points=truth[0], prefetch=0)
    write_track_csv(tmp_path / "whole.csv", track, model)
    run = track_video_to_csv(video, model, tmp_path / "stream.csv", init_points=truth[0])
    assert (tmp_path / "stream.csv").read_bytes() == (tmp_path / "whole.csv").read_bytes()
    assert run.n_frames == 12 and run.n_success == int(track.success.sum()) == 11
    side = json.loads((tmp_path / "stream.csv.json").read_text())
    assert side["csv"] == "stream.csv" and side["model"]["n_points"] == 68


def test_streamed_csv_cancelled_or_failing_leaves_the_previous_file(synth, background, tmp_path):
    from studio.errors import Cancelled
    from studio.pipeline.track import track_video_to_csv

    model, face = synth
    truth = [talking(face, i) for i in range(10)]
    video = write_video(tmp_path / "c.mp4", face, background, truth)
    out = tmp_path / "t.csv"
    out.write_bytes(b"previous,good\n")
    (tmp_path / "t.csv.json").write_bytes(b'{"previous": 1}')
    calls = []
    with pytest.raises(Cancelled):
        track_video_to_csv(video, model, out, init_points=truth[0],
                           cancel=lambda: calls.append(1) or len(calls) > 4)  # fmt: skip

    def boom(done, total):
        raise RuntimeError("progress display failed")

    with pytest.raises(RuntimeError):
        track_video_to_csv(video, model, out, init_points=truth[0], progress=boom)
    assert out.read_bytes() == b"previous,good\n"
    assert (tmp_path / "t.csv.json").read_bytes() == b'{"previous": 1}'
    assert sorted(p.name for p in tmp_path.iterdir()) == ["c.mp4", "t.csv", "t.csv.json"]


def test_rows_grow_past_the_expected_count(synth):
    from studio.pipeline.track import TrackStep, _Rows

    model, _ = synth
    n, k = model.shape.n_points, model.n_shape_modes
    rows = _Rows(n, k, 0)
    rows.reserve(2)  # fewer than will come: the count is the decoder's, not the estimate
    for i in range(37):
        st = TrackStep(np.full((n, 2), float(i)), True, 0.01, 0.1, np.full(k, i / 10),
                       np.array([0.0, 0.0, i, i]), np.zeros(0), 1.0)  # fmt: skip
        rows.add(i, i / FPS, st)
    t = rows.track({"x": 1}, appearance=False)
    assert t.n_frames == 37 and list(t.frame_index) == list(range(37))
    assert np.array_equal(t.points[:, 0, 0], np.arange(37.0)) and t.appearance_params is None


def test_csv_reader_streams_in_blocks(synth, tmp_path, monkeypatch):
    """Rows are parsed block by block (not as a list of every line): across block
    boundaries the track reads back exactly as the one-block read does."""
    from studio.pipeline import track_csv

    model, _ = synth
    path = write_track_csv(tmp_path / "b.csv", _small_track(model, n=23, lost=(4, 16)), model)
    whole = read_track_csv(path)
    monkeypatch.setattr(track_csv, "_READ_BLOCK", 5)
    parts = read_track_csv(path)
    for name in ("points", "success", "residual", "shape_params", "pose", "timestamps"):
        np.testing.assert_array_equal(getattr(parts, name), getattr(whole, name))
    assert parts.n_frames == 23 and list(parts.frame_index) == list(range(10, 33))
