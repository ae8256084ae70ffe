"""Live mode (studio.pipeline.live): settings and schedule, the blindness guarantee, the log,
pacing and drops. A generated talking-face clip stands in for the camera."""

from __future__ import annotations

import hashlib
import json
import math
import time

import numpy as np
import pytest

from studio.errors import VideoError
from studio.io.camera import CameraSource
from studio.pipeline.live import (
    LOG_COLUMNS,
    LiveSession,
    LiveSettings,
    LiveValues,
    ParticipantFrame,
    Schedule,
    ScheduleError,
    VirtualCameraSink,
    VirtualCameraUnavailable,
    ease,
    read_log,
)
from tests.pipeline.live_helpers import (
    FPS,
    H,
    ListSource,
    OracleTracker,
    W,
    resembles,
    talking_clip,
)

N = 30


@pytest.fixture(scope="module")
def clip(synthetic_set):
    face = synthetic_set[3]
    return talking_clip(face, N)


@pytest.fixture(scope="module")
def target_model():
    from studio.core.builder import build_aam
    from studio.core.synthetic import make_training_set

    images, shapes, _, face = make_training_set(12, seed=5)
    return build_aam(images, shapes, face.template, person="other")


def _session(model, frames, pts, *, lost=(), bad=(), source=None, **kw):
    kw.setdefault("renderer", "gl")
    src = source if source is not None else ListSource(frames)
    return LiveSession(src, model, tracker=OracleTracker(model, pts, lost, bad), **kw)


def _run(session, **kw):
    got = []
    session.participant_sinks.append(got.append)
    mons = []
    session.monitor_sinks.append(mons.append)
    summary = session.run(**kw)
    session.close()
    return got, mons, summary


# ============================================================================ settings


def test_ease_is_smooth_and_bounded():
    assert ease(-1) == 0.0 and ease(0) == 0.0 and ease(1) == 1.0 and ease(2) == 1.0
    assert ease(0.5) == pytest.approx(0.5)
    assert ease(0.25) == pytest.approx((1 - math.cos(math.pi / 4)) / 2)


def test_settings_transition_follows_the_curve_exactly():
    s = LiveSettings({"shape_gain": 1.0})
    s.request({"shape_gain": 2.0, "pose_gain": 0.0}, transition_s=1.0, condition="up")
    f0 = s.advance(10.0)  # takes effect at the next frame, t = 10
    assert f0.values.shape_gain == 1.0 and f0.events and "up" in f0.events[0]
    for t in (10.25, 10.5, 10.9):
        v = s.advance(t).values
        assert v.shape_gain == pytest.approx(1.0 + ease(t - 10.0))
        assert v.pose_gain == pytest.approx(1.0 - ease(t - 10.0))
        assert v.condition == "up"
    assert s.advance(11.0).values.shape_gain == 2.0
    # a change mid-transition starts from where the gain is at that moment
    s.request({"shape_gain": 0.0}, transition_s=2.0)
    s.advance(20.0)
    s.request({"shape_gain": 1.0}, transition_s=2.0)
    mid = 2.0 * (1 - ease(0.5))
    s.advance(21.0)
    assert s.advance(22.0).values.shape_gain == pytest.approx(mid + (1.0 - mid) * ease(0.5))
    assert s.values.shape_gain == 1.0  # the destination


def test_identity_change_cross_fades():
    s = LiveSettings()
    s.request({"target": "bob", "transfer": "map"}, transition_s=0.4)
    f = s.advance(1.0)
    assert f.values.identity == ("bob", "map") and f.fade_from == (None, None) and f.fade == 0
    f = s.advance(1.2)
    assert f.fade == pytest.approx(0.5) and f.fade_from == (None, None)
    f = s.advance(1.4)
    assert f.fade == 1.0 and f.fade_from is None
    s.request({"target": None}, transition_s=0.0)
    f = s.advance(2.0)
    assert f.values.identity == (None, None) and f.fade_from is None


def test_settings_validate():
    s = LiveSettings()
    with pytest.raises(ValueError, match="unknown live setting"):
        s.request({"shape_gian": 1})
    with pytest.raises(ValueError, match="transfer"):
        s.request({"transfer": "swap"})
    with pytest.raises(ValueError, match="finite"):
        s.request({"shape_gain": float("nan")})
    with pytest.raises(ValueError, match="transition_s"):
        s.request({"shape_gain": 1}, transition_s=-1)
    assert LiveValues.coerce({"target": ""}).identity == (None, None)


# ============================================================================ schedule


def test_schedule_file_formats(tmp_path):
    p = tmp_path / "s.json"
    p.write_text(
        json.dumps(
            [
                {"t": 0, "set": {"shape_gain": 1.0}, "name": "baseline"},
                {"t": 1.5, "set": {"shape_gain": 1.3}, "transition_s": 0.5, "name": "up"},
                {"t": 3, "condition": "baseline", "transition_s": 1},
            ]
        )
    )
    s = Schedule.load(p)
    assert list(s.conditions) == ["baseline", "up"]
    assert [e.t for e in s.timeline] == [0, 1.5, 3]
    assert s.timeline[2].changes == {"shape_gain": 1.0} and s.timeline[2].transition_s == 1
    assert s.timeline[2].condition == "baseline"
    again = Schedule.from_json(json.loads(json.dumps(s.to_json())))
    assert again.timeline == s.timeline and again.conditions == s.conditions

    obj = {
        "format": "studio-live-schedule",
        "version": 1,
        "conditions": {"map": {"set": {"target": "other", "transfer": "map"}, "transition_s": 1}},
        "timeline": [{"t": 2, "condition": "map"}],
    }
    s2 = Schedule.from_json(obj)
    assert s2.targets() == {"other"} and s2.timeline[0].transition_s == 1


@pytest.mark.parametrize(
    "content, message",
    [
        ('[{"t": 0, "set": {"shape_gain": 1}', "not valid JSON"),
        ('[{"set": {"shape_gain": 1}}]', "entry 1 has no 't'"),
        ('[{"t": 0, "set": {"gain": 1}}]', "entry 1: unknown live setting"),
        ('[{"t": 0, "condition": "nope"}]', "no condition named 'nope'"),
        ('[{"t": 2, "set": {}}, {"t": 1, "set": {}}]', "in order"),
        ('[{"t": -1, "set": {}}]', "t must be >= 0"),
        ('{"format": "other"}', "format"),
    ],
)
def test_schedule_errors_name_the_file_and_entry(tmp_path, content, message):
    p = tmp_path / "bad.json"
    p.write_text(content)
    with pytest.raises(ScheduleError, match=message) as e:
        Schedule.load(p)
    assert str(p) in str(e.value)


def test_schedule_with_unknown_target_is_refused(synthetic_model, clip, tmp_path):
    frames, pts = clip
    sched = Schedule.from_json([{"t": 0, "set": {"target": "nobody"}}], tmp_path / "s.json")
    with pytest.raises(ScheduleError, match="nobody"):
        _session(synthetic_model, frames, pts, schedule=sched)


def test_schedule_applies_the_right_settings_at_the_right_frames(synthetic_model, clip, tmp_path):
    frames, pts = clip
    sched = Schedule.from_json(
        [
            {"t": 0.0, "set": {"shape_gain": 1.0}, "name": "baseline"},
            {"t": 0.2, "set": {"shape_gain": 2.0, "appearance_gain": 0.5}, "name": "big"},
            {"t": 0.4, "set": {"shape_gain": 1.0}, "transition_s": 0.4, "name": "back"},
        ]
    )
    log = tmp_path / "live.csv"
    s = _session(synthetic_model, frames, pts, schedule=sched, log_path=log)
    _, mons, _ = _run(s)
    rows = read_log(log)
    assert len(rows) == N
    for r in rows:
        i = int(r["frame"])
        t = i / FPS
        assert float(r["t_s"]) == pytest.approx(t)
        if i < 5:
            want, cond, app = 1.0, "baseline", 1.0
        elif i < 10:
            want, cond, app = 2.0, "big", 0.5
        else:
            want, cond, app = 2.0 - ease((t - 0.4) / 0.4), "back", 0.5
        assert float(r["shape_gain"]) == pytest.approx(want, abs=1e-5), i
        assert float(r["appearance_gain"]) == pytest.approx(app), i
        assert r["condition"] == cond
    assert [int(r["frame"]) for r in rows if r["event"]] == [0, 5, 10]
    assert "shape_gain=2.0" in rows[5]["event"]
    # the manipulation really used those settings: frame 7 at gain 2 differs from gain 1
    assert mons[7].settings.values.shape_gain == 2.0


def test_apply_condition_takes_effect_at_the_next_frame(synthetic_model, clip, tmp_path):
    frames, pts = clip
    log = tmp_path / "hot.csv"
    s = _session(synthetic_model, frames, pts, log_path=log)
    assert list(s.conditions)[:3] == ["as tracked", "attenuated", "exaggerated"]
    s.step()
    s.apply_condition(3)  # hotkey 3
    m = s.step()
    assert m.settings.values.condition == "exaggerated" and m.settings.fade == 1.0
    s.apply_condition({"set": {"pose_gain": 0.0}, "name": "still"})
    m = s.step()
    assert m.settings.values.pose_gain == 0.0 and m.settings.values.condition == "still"
    s.apply_condition({"shape_gain": 0.25})  # plain settings
    assert s.step().settings.values.shape_gain == 0.25
    with pytest.raises(ValueError, match="no condition named"):
        s.apply_condition("nope")
    with pytest.raises(ValueError, match="no condition 12"):
        s.apply_condition(12)
    with pytest.raises(ValueError, match="no target model"):
        s.apply_condition({"target": "other"})
    s.close()
    rows = read_log(log)
    assert rows[1]["event"].startswith("hotkey:exaggerated")
    assert rows[1]["condition"] == "exaggerated"
    assert rows[1]["shape_gain"] == "1"  # the 0.5 s transition starts from 1 at that frame
    assert rows[2]["condition"] == "still" and float(rows[2]["shape_gain"]) > 1.0


# ============================================================================ blindness


def _check_blind(got, mons, source):
    assert len(got) == len(mons) > 0
    camera = {f.index: f.rgb for f in source.handed}
    digests = {hashlib.sha1(f.tobytes()).digest() for f in camera.values()}
    for pf, m in zip(got, mons):
        assert isinstance(pf, ParticipantFrame) and m.output is pf
        assert not pf.image.flags.writeable
        raw = camera[pf.frame_index]
        assert not np.shares_memory(pf.image, raw)
        assert pf.image.shape == raw.shape
        assert not resembles(pf.image, raw), pf.frame_index
        # and no other camera frame either (a stale buffer would be as bad)
        assert hashlib.sha1(pf.image.tobytes()).digest() not in digests


def test_participant_never_sees_the_camera_when_tracking_is_lost(synthetic_model, synthetic_set):
    face = synthetic_set[3]
    no_face = {8, 9, 10, 11, 20}
    frames, pts = talking_clip(face, N, no_face)
    src = ListSource(frames)
    s = _session(synthetic_model, frames, pts, lost=no_face, source=src)
    got, mons, summary = _run(s)
    assert summary.frames == N and summary.lost == len(no_face)
    _check_blind(got, mons, src)
    for i, pf in enumerate(got):
        assert pf.held == (i in no_face)
        if pf.held:  # the last good rendering, exactly
            last_good = max(j for j in range(i) if j not in no_face)
            assert np.array_equal(pf.image, got[last_good].image)
    assert not got[12].held and not np.array_equal(got[12].image, got[7].image)


def test_before_the_first_fit_the_participant_sees_the_mean_face(synthetic_model, clip):
    frames, pts = clip
    src = ListSource(frames)
    init = pts[0]
    s = _session(synthetic_model, frames, pts, lost={0, 1, 2}, source=src, init_points=init)
    got, mons, _ = _run(s, max_frames=4)
    _check_blind(got, mons, src)
    assert [g.held for g in got] == [True, True, True, False]
    # the neutral face: the model's mean face at the initial pose, over the background
    from studio.core.render_cpu import render_composited

    m = synthetic_model
    pose = m.shape.project(init)[1]
    want = render_composited(
        m.appearance_image(np.zeros(m.n_appearance_modes)),
        m.base.base_points,
        m.template.triangles,
        m.shape_instance(np.zeros(m.n_shape_modes), pose),
        None,
        feather_px=4.0,
        tex_mask=m.base.mask,
        background=(0, 0, 0),
        out_shape=(H, W),
    )
    assert np.abs(got[0].image.astype(int) - want).max() <= 2  # GL within a level or two
    assert np.array_equal(got[0].image, got[2].image)


def test_participant_never_sees_the_camera_when_the_source_fails(synthetic_model, clip):
    frames, pts = clip
    src = ListSource(frames, fail_after=12)
    s = _session(synthetic_model, frames, pts, source=src)
    got, mons, summary = _run(s)
    assert summary.frames == 12 and summary.error and "stopped delivering" in summary.error
    assert s.ended and isinstance(s.error, VideoError)
    _check_blind(got, mons, src)


def test_participant_never_sees_the_camera_when_a_real_camera_vanishes(synthetic_model, clip):
    """The real CameraSource over a capture whose reads start failing (unplugged)."""
    frames, pts = clip

    class Vanishing:
        def __init__(self):
            self.reads = 0

        def isOpened(self):  # noqa: N802
            return True

        def get(self, prop):
            return 0.0

        def read(self):
            self.reads += 1
            if self.reads <= 10:
                time.sleep(0.01)
                return True, np.ascontiguousarray(frames[self.reads - 1][..., ::-1])
            return False, None

        def release(self):
            pass

    cam = CameraSource(5, open_capture=lambda src: Vanishing(), max_failures=3)
    handed = []
    orig = cam.latest

    def latest(timeout=None):
        f = orig(timeout)
        if f is not None:
            handed.append(f)
        return f

    cam.latest = latest
    s = _session(synthetic_model, frames, pts, source=cam)
    got, mons, summary = _run(s)
    cam.stop()
    assert summary.error and "camera 5" in summary.error
    assert 1 <= len(got) <= 10
    _check_blind(got, mons, type("S", (), {"handed": handed})())


def test_a_failed_rendering_holds_the_last_good_frame(synthetic_model, clip):
    frames, pts = clip
    src = ListSource(frames[:8])
    s = _session(synthetic_model, frames, pts, bad={4, 5}, source=src)
    got, mons, summary = _run(s)
    assert [g.held for g in got] == [False] * 4 + [True, True] + [False] * 2
    assert np.array_equal(got[4].image, got[3].image)
    assert any("rendering failed" in n for n in summary.notes)
    _check_blind(got, mons, src)


def test_participant_frames_cannot_be_made_elsewhere():
    img = np.zeros((4, 4, 3), np.uint8)
    img.flags.writeable = False
    with pytest.raises(TypeError, match="renderer"):
        ParticipantFrame(img, 0, 0.0, 0.0, False)
    with pytest.raises(TypeError):
        VirtualCameraSink.__call__(object.__new__(VirtualCameraSink), object())


def test_participant_image_is_the_face_on_the_background(synthetic_model, clip):
    frames, pts = clip
    s = _session(synthetic_model, frames, pts, background=(10, 200, 30), renderer="cpu")
    got, _, _ = _run(s, max_frames=2)
    img = got[1].image
    # far from the face: the background colour, exactly
    assert np.all(img[:15] == (10, 200, 30)) and np.all(img[:, :40] == (10, 200, 30))
    # on the face: not the background
    cx, cy = pts[1].mean(0).round().astype(int)
    assert not np.array_equal(img[cy, cx], (10, 200, 30))


# ============================================================================ log, pacing, drops


def test_log_has_a_row_per_rendered_frame(synthetic_model, clip, tmp_path):
    frames, pts = clip
    skip = {3, 4, 10}
    src = ListSource(frames, skip=skip)
    log = tmp_path / "run" / "live.csv"
    s = _session(synthetic_model, frames, pts, lost={7}, source=src, log_path=log)
    fit = s.tracker.step

    def slow_fit(image):  # every fit takes at least 3 ms: fit_ms must show it, in ms
        time.sleep(0.003)
        return fit(image)

    s.tracker.step = slow_fit
    got, _, summary = _run(s)
    assert log.exists() and not log.with_name("live.csv.part").exists()
    with open(log, encoding="utf-8") as f:
        header = f.readline().strip().split(",")
    assert tuple(header) == LOG_COLUMNS
    rows = read_log(log)
    assert len(rows) == summary.frames == len(got) == N - len(skip)
    assert [int(r["frame"]) for r in rows] == [i for i in range(N) if i not in skip]
    assert summary.dropped == len(skip) and summary.captured == N
    for r, pf in zip(rows, got):
        i = int(r["frame"])
        assert int(r["dropped_so_far"]) == sum(1 for k in skip if k < i)
        assert r["lost"] == ("1" if i == 7 else "0")
        cap, ren = float(r["capture_ts"]), float(r["render_ts"])
        assert cap == pytest.approx(pf.capture_ts, abs=1e-6) and ren >= cap
        assert float(r["latency_ms"]) == pytest.approx((ren - cap) * 1e3, abs=2e-3)
        # the fit and the render happen between capture and render: both inside the
        # latency (the log rounds each to 1 us)
        fit_ms, render_ms = float(r["fit_ms"]), float(r["render_ms"])
        assert fit_ms >= 3.0 and render_ms >= 0.0
        assert fit_ms + render_ms <= float(r["latency_ms"]) + 3e-3
        assert r["shape_gain"] == "1" and r["target"] == "" and r["transfer"] == "copy"
    assert summary.latency_ms["p50"] <= summary.latency_ms["p95"] <= summary.latency_ms["p99"]


@pytest.fixture(scope="module")
def clip_file(clip, tmp_path_factory):
    from studio.io.video import VideoWriter

    frames, _ = clip
    path = tmp_path_factory.mktemp("live") / "talking.mp4"
    with VideoWriter(path, 50, W, H, crf=12) as w:
        for f in frames:
            w.write(f)
    return path


def test_pacing_and_drop_counting_with_a_paced_video(synthetic_model, clip, clip_file, tmp_path):
    """A 50 fps file paced as a camera, and a consumer slower than that: the loop always
    takes the newest frame, every skipped frame is counted, and frames never arrive early."""
    frames, pts = clip
    log = tmp_path / "paced.csv"
    opened = time.perf_counter()  # the source opens inside, and paces from its first read
    s = _session(synthetic_model, frames, pts, source=clip_file, log_path=log)
    assert s.source.is_file and s.source.fps == 50
    s.monitor_sinks.append(lambda m: time.sleep(0.05))  # 2.5 frame periods per frame
    summary = s.run()
    s.close()
    rows = read_log(log)
    idx = [int(r["frame"]) for r in rows]
    assert idx == sorted(set(idx)) and idx[-1] <= N - 1
    assert summary.captured == N
    assert summary.captured == summary.frames + summary.dropped
    assert summary.dropped > 0
    for k, r in enumerate(rows):  # dropped_so_far counts the gaps before each frame
        assert int(r["dropped_so_far"]) >= idx[k] - k
    # paced: frame i is released no earlier than i / fps after the source opened
    for r in rows:
        assert float(r["capture_ts"]) >= opened + int(r["frame"]) / 50.0


def test_file_source_runs_to_the_end(synthetic_model, clip, clip_file):
    frames, pts = clip
    s = _session(synthetic_model, frames, pts, source=str(clip_file), pace=False)
    got, _, summary = _run(s)
    assert summary.ended and summary.error is None
    assert summary.frames + summary.dropped == N


# ============================================================================ transfer, renderers


def test_target_cross_fade_blends_two_renderings(synthetic_model, target_model, clip):
    frames, pts = clip
    sched = Schedule.from_json(
        [{"t": 0.2, "set": {"target": "other", "transfer": "map"}, "transition_s": 0.4}]
    )
    s = _session(synthetic_model, frames, pts, target_model=target_model, schedule=sched)
    assert ("other", "map") in s._identities  # prepared before the session runs
    got, mons, _ = _run(s, max_frames=16)
    fades = [m.settings.fade for m in mons]
    assert fades[:5] == [1.0] * 5 and fades[5] == 0.0 and fades[10] == pytest.approx(0.5)
    assert fades[15] == 1.0 and mons[15].settings.values.target == "other"
    # at frame 10 the output is the average of the own and the target renderings
    own = s._draw(
        (None, None), mons[10].settings.values, *_params(synthetic_model, pts[10], frames[10])
    )
    tgt = s._draw(
        ("other", "map"), mons[10].settings.values, *_params(synthetic_model, pts[10], frames[10])
    )
    want = np.clip(own.astype(np.float32) * 0.5 + tgt.astype(np.float32) * 0.5 + 0.5, 0, 255)
    assert np.abs(got[10].image.astype(int) - want.astype(np.uint8)).max() <= 1
    assert not np.array_equal(own, tgt)


def _params(model, points, frame):
    p, q = model.shape.project(points)
    return p, model.project_appearance(frame, points), q


def test_copy_transfer_from_the_constructor(synthetic_model, target_model, clip):
    frames, pts = clip
    s = _session(synthetic_model, frames, pts, target_model=target_model, transfer="copy")
    assert s.settings.values.identity == ("other", "copy")
    assert "copy to other" in s.conditions and "map to other" in s.conditions
    got, mons, _ = _run(s, max_frames=3)
    assert mons[2].settings.values.target == "other"
    with pytest.raises(ValueError, match="needs a target"):
        LiveSession(ListSource(frames), synthetic_model, transfer="map", tracker=object())


@pytest.mark.gl
def test_gl_and_cpu_renderings_agree(synthetic_model, clip):
    frames, pts = clip
    outs = {}
    for r in ("gl", "cpu"):
        s = _session(synthetic_model, frames, pts, renderer=r)
        got, _, _ = _run(s, max_frames=3)
        if r == "gl" and not s.renderer_info.startswith("gl"):
            pytest.skip("no OpenGL context here")
        outs[r] = got[2].image.astype(int)
    assert np.abs(outs["gl"] - outs["cpu"]).max() <= 2


def test_threaded_start_and_stop(synthetic_model, clip):
    frames, pts = clip
    s = _session(synthetic_model, frames, pts)
    done = []
    s.start(on_finished=done.append)
    assert s.join(30.0)
    assert done and done[0].frames == N and s._closed


def test_virtual_camera_is_skipped_cleanly_without_pyvirtualcam():
    try:
        import pyvirtualcam  # noqa: F401
    except ImportError:
        with pytest.raises(VirtualCameraUnavailable, match="pyvirtualcam") as e:
            VirtualCameraSink()
        assert "docs/live.md" in str(e.value)
    else:  # pragma: no cover - a machine with pyvirtualcam
        with pytest.raises(VirtualCameraUnavailable, match="device"):
            VirtualCameraSink(device="/dev/does-not-exist")


# ======================================================================== real tracker, CLI


def test_real_tracker_loses_faceless_frames_and_recovers(synthetic_model, synthetic_set):
    face = synthetic_set[3]
    no_face = {8, 9, 10, 20}
    frames, pts = talking_clip(face, 24, no_face)
    src = ListSource(frames)
    s = LiveSession(src, synthetic_model, init_points=pts[0], detector="model", renderer="gl")
    got, mons, summary = _run(s)
    lost = {m.frame_index for m in mons if m.lost}
    assert no_face <= lost
    # the tracker may wait a frame or two before it runs the detector again after a
    # faceless stretch; after that the face is re-acquired
    assert lost - no_face <= {11, 12, 21, 22}
    for m in mons:
        if not m.lost:  # re-acquired after the face came back
            assert np.abs(m.points - pts[m.frame_index]).max() < 3.0
    _check_blind(got, mons, src)


def test_cli_live_without_display(synthetic_model, clip, clip_file, tmp_path, capsys):
    from studio.cli.main import main
    from studio.io.landmarks import write_landmarks
    from studio.io.model_file import save_model

    frames, pts = clip
    model_path = save_model(tmp_path / "person.model.npz", synthetic_model)
    init = tmp_path / "frame0.pts"
    write_landmarks(init, pts[0])
    log = tmp_path / "cli.csv"
    argv = ["live", "--source", str(clip_file), "-m", str(model_path), "--init", str(init)]
    argv += ["--no-display", "--log", str(log), "--max-frames", "10", "--shape-gain", "1.3"]
    argv += ["--detector", "model", "--virtual-camera"]
    assert main(argv) == 0
    out, err = capsys.readouterr()
    assert "latency p50 / p95 / p99" in out
    n = int(out.split("frames rendered: ")[1].split()[0])
    rows = read_log(log)
    assert 1 <= n <= 10 and len(rows) == n  # (a paced 50 fps file may drop some)
    assert {r["shape_gain"] for r in rows} == {"1.3"} and rows[0]["lost"] == "0"
    try:
        import pyvirtualcam  # noqa: F401
    except ImportError:
        assert "virtual camera skipped" in err and "pyvirtualcam" in err
    assert (
        main(
            [
                "live",
                "--source",
                str(clip_file),
                "-m",
                str(model_path),
                "--no-display",
                "--transfer",
                "map",
            ]
        )
        == 2
    )
    assert "--transfer needs --target" in capsys.readouterr().err


def test_session_record_beside_the_log(synthetic_model, clip, tmp_path):
    frames, pts = clip
    log = tmp_path / "rec.csv"
    sched = Schedule.from_json([{"t": 0.1, "set": {"shape_gain": 1.2}, "name": "up"}])
    s = _session(synthetic_model, frames, pts, log_path=log, schedule=sched, lost={3})
    _run(s, max_frames=5)
    rec = json.loads((tmp_path / "rec.csv.json").read_text())
    assert rec["format"] == "studio-live-session" and rec["model"]["person"] == "synthetic"
    assert rec["summary"]["frames"] == 5 and rec["summary"]["lost"] == 1
    assert rec["schedule"]["timeline"][0]["set"] == {"shape_gain": 1.2}
    assert rec["initial_settings"]["shape_gain"] == 1.0 and "up" in rec["conditions"]
    assert rec["initial_settings"]["render"] == "model" and rec["video_render_used"] is False


@pytest.mark.blas_threads
def test_blas_threads_are_capped_while_the_session_runs(synthetic_model, clip):
    from studio.core.threads import blas_threads

    before = blas_threads()
    if not before:
        pytest.skip("no OpenBLAS library loaded")
    frames, pts = clip
    s = _session(synthetic_model, frames[:3], pts)
    during = []
    s.monitor_sinks.append(lambda m: during.append(blas_threads()))
    _run(s)
    assert during and all(d == [1] * len(before) for d in during)
    assert blas_threads() == before


# ============================================================================ render modes, warm-up


def _checker(shape) -> np.ndarray:
    """A unique high-contrast pattern: a checkerboard of 2 px squares, +1 / -1."""
    y, x = np.mgrid[: shape[0], : shape[1]]
    return ((x // 2 + y // 2) % 2 * 2 - 1).astype(np.float64)


@pytest.fixture(scope="module")
def patterned(clip):
    """The talking clip with the checkerboard stamped (+-60 grey levels) over each face's
    box, so any camera pixel of the face that reaches the participant carries it."""
    frames, pts = clip
    chk = _checker(frames[0].shape[:2])
    out = []
    for f, p in zip(frames, pts):
        g = f.astype(np.float64)
        (x0, y0), (x1, y1) = np.floor(p.min(0)).astype(int), np.ceil(p.max(0)).astype(int)
        g[y0 : y1 + 1, x0 : x1 + 1] += 60.0 * chk[y0 : y1 + 1, x0 : x1 + 1, None]
        out.append(np.clip(g, 0, 255).astype(np.uint8))
    return out, pts, chk


def _pattern_r(image, points, chk) -> float:
    """Correlation of the image's grey level with the checkerboard inside the face's box
    (an independent measure: a plain Pearson r over the box's pixels)."""
    g = image.astype(np.float64).mean(2)
    (x0, y0), (x1, y1) = np.floor(points.min(0)).astype(int), np.ceil(points.max(0)).astype(int)
    a = g[y0 : y1 + 1, x0 : x1 + 1].ravel()
    b = chk[y0 : y1 + 1, x0 : x1 + 1].ravel()
    a = a - a.mean()
    return float(a @ b / (np.linalg.norm(a) * np.linalg.norm(b) + 1e-12))


VIDEO_THEN_COPY_THEN_MAP = [
    {"t": 0.0, "set": {"render": "video"}, "name": "own video pixels"},
    {"t": 0.4, "set": {"target": "other", "transfer": "copy"}, "name": "copy"},
    {"t": 0.8, "set": {"target": "other", "transfer": "map"}, "name": "map"},
]


def test_copy_and_map_never_show_a_pixel_of_the_source_frame(
    synthetic_model, target_model, patterned, tmp_path
):
    frames, pts, chk = patterned
    log = tmp_path / "modes.csv"
    sched = Schedule.from_json(VIDEO_THEN_COPY_THEN_MAP)
    s = _session(
        synthetic_model, frames, pts, target_model=target_model, schedule=sched, log_path=log
    )
    got, mons, _ = _run(s)
    assert len(got) == N
    r = np.array([_pattern_r(g.image, pts[g.frame_index], chk) for g in got])
    own = [i for i, m in enumerate(mons) if m.settings.values.target is None]
    carried = [i for i, m in enumerate(mons) if m.settings.values.target == "other"]
    assert own == list(range(10)) and carried == list(range(10, N))
    # the positive control: the own face in video pixels carries the camera's pattern ...
    assert r[own].min() > 0.5, r[own]
    # ... a copy or map carries none of it, not even at the switch
    assert np.abs(r[carried]).max() < 0.05, r[carried]
    # and the log says so, frame by frame
    rows = read_log(log)
    assert [row["render"] for row in rows] == ["video"] * 10 + ["model"] * (N - 10)
    assert [g.render for g in got] == [row["render"] for row in rows]


def test_lost_tracking_holds_the_last_composited_frame(synthetic_model, target_model, patterned):
    frames, pts, chk = patterned
    sched = Schedule.from_json(VIDEO_THEN_COPY_THEN_MAP)
    # lost at 5-7 (video pixels, own face), at 9-12 (across the switch to the copy) and
    # at 15-16 (copy)
    lost = {5, 6, 7, 9, 10, 11, 12, 15, 16}
    s = _session(synthetic_model, frames, pts, target_model=target_model, schedule=sched, lost=lost)
    got, mons, summary = _run(s, max_frames=20)
    assert summary.held == len(lost)
    for i in (5, 6, 7):  # the last good composited frame again, video pixels and all
        assert got[i].held and got[i].image is got[4].image and got[i].render == "video"
    assert got[9].held and got[9].image is got[8].image  # still the own face's condition
    # the copy is in force from frame 10: the last good frame was video pixels, so the
    # participant gets the model-only neutral face instead, never that frame
    for i in (10, 11, 12):
        assert got[i].held and got[i].render == "model"
        assert abs(_pattern_r(got[i].image, pts[i], chk)) < 0.05
        assert not np.array_equal(got[i].image, got[8].image)
    assert not got[13].held
    for i in (15, 16):  # a copy frame held: the last good copy frame
        assert got[i].image is got[14].image and got[i].render == "model"


def test_video_pixels_with_a_target_are_refused(synthetic_model, target_model, patterned):
    frames, pts, _ = patterned
    msg = "never used for a copy or map"
    with pytest.raises(ScheduleError, match=msg) as e:
        Schedule.from_json(
            {"conditions": {"bad": {"set": {"target": "other", "render": "video"}}}},
            "conds.json",
        )
    assert "conds.json" in str(e.value) and "condition 1" in str(e.value)
    with pytest.raises(ScheduleError, match=msg) as e:
        Schedule.from_json(
            [
                {"t": 0, "set": {"target": "other", "transfer": "map"}},
                {"t": 1, "set": {"render": "video"}},
            ]
        )
    assert "entry 2" in str(e.value) and "'other' is in force" in str(e.value)
    # a change to a target implies the model-only render: video, then a copy, is fine
    ok = Schedule.from_json(VIDEO_THEN_COPY_THEN_MAP)
    assert ok.timeline[1].changes == {"target": "other", "transfer": "copy"}
    # the session checks the timeline from its own initial settings
    with pytest.raises(ScheduleError, match=msg):
        _session(
            synthetic_model,
            frames,
            pts,
            target_model=target_model,
            transfer="copy",
            schedule=Schedule.from_json([{"t": 1, "set": {"render": "video"}}]),
        )
    # at set time
    s = _session(synthetic_model, frames, pts, target_model=target_model, transfer="copy")
    with pytest.raises(ValueError, match=msg):
        s.settings.set(render="video")
    with pytest.raises(ValueError, match=msg):
        s.apply_condition({"render": "video"})
    with pytest.raises(ValueError, match=msg):
        LiveValues(target="other", render="video")
    with pytest.raises(ValueError, match="render must be"):
        LiveValues(render="camera")
    s.close()
    # two requests each valid when made (a target, then video pixels): the second is
    # refused when it would apply, and the log says so
    s = _session(synthetic_model, frames, pts, target_model=target_model)
    s.settings.set(target="other", transfer="copy")
    s.settings.set(render="video")
    got, mons, _ = _run(s, max_frames=3)
    assert all(g.render == "model" for g in got)
    assert mons[0].settings.values.render == "model"
    assert any("refused render=video" in e for e in mons[0].settings.events)


def test_render_mode_switches_on_the_own_face(synthetic_model, patterned, tmp_path):
    frames, pts, chk = patterned
    log = tmp_path / "switch.csv"
    s = _session(synthetic_model, frames, pts, log_path=log)
    s.settings.set(render="video")
    got, mons, _ = _run(s, max_frames=12, cancel=None)
    assert {g.render for g in got} == {"video"}
    rows = read_log(log)
    assert rows[0]["render"] == "video" and "render=video" in rows[0]["event"]
    # at gain 1 the video-pixel render is the camera frame up to the warp's resampling
    d = np.abs(got[5].image.astype(int) - frames[5].astype(int))
    assert np.median(d) <= 2


class _SlowWarmTracker(OracleTracker):
    """An oracle tracker whose warm-up takes 0.3 s (a stand-in for a slow first fit)."""

    def __init__(self, *a, **kw):
        super().__init__(*a, **kw)
        self.warmed_at: float | None = None

    def warm_up(self, image):
        time.sleep(0.3)
        self.warmed_at = time.perf_counter()


def test_warm_up_before_the_source_starts_no_frame_dropped(
    synthetic_model, target_model, clip, tmp_path
):
    """A paced video file: the session is made, left waiting (as a GUI would), warmed up
    slowly; then every frame is rendered, the first ones included, and none is dropped.
    (Before: the file started playing when the session was made, so those waits dropped
    the first frames.)"""
    from studio.io.video import VideoWriter

    frames, pts = clip
    n = 12  # at 5 fps: 200 ms a frame, ample on a loaded machine
    path = tmp_path / "paced5.mp4"
    with VideoWriter(path, 5, W, H, crf=12) as w:
        for f in frames[:n]:
            w.write(f)
    sched = Schedule.from_json(
        [
            {"t": 0.0, "set": {"render": "video"}, "name": "video"},
            {"t": 1.0, "set": {"target": "other", "transfer": "map"}, "name": "map"},
        ]
    )
    tracker = _SlowWarmTracker(synthetic_model, pts)
    s = LiveSession(
        str(path), synthetic_model, target_model=target_model, schedule=sched, tracker=tracker
    )
    assert s.source.width == W and s.source.height == H and s.source.captured == 0
    time.sleep(0.5)  # two and a half frame periods
    assert s.source.captured == 0  # not started yet
    made = {}
    start = s.source.start

    def start_after_warm_up():  # what was made when the file starts playing
        made.update({k: sorted(i.compositors) for k, i in s._identities.items()})
        start()

    s.source.start = start_after_warm_up
    got, _, summary = _run(s)
    assert [g.frame_index for g in got] == list(range(n))
    assert summary.frames == summary.captured == n and summary.dropped == 0
    assert tracker.seen == list(range(n))  # the warm-up did not go through the tracker
    assert got[0].capture_ts > tracker.warmed_at  # the file started after the warm-up
    # every identity and render mode the schedule uses was drawn before frame 0
    assert made[(None, None)] == ["model", "video"] and made[("other", "map")] == ["model"]


def test_camera_pre_roll_is_not_counted(synthetic_model, clip):
    """A camera captures from when it is opened; what it captured before the session
    began is discarded, not counted as dropped."""
    frames, pts = clip

    class Camera(ListSource):
        is_file = False
        width, height = W, H

    src = Camera(frames, skip={0, 1, 2})  # three frames captured and replaced before
    src.latest = _preroll(src, 4)
    s = _session(synthetic_model, frames, pts, source=src)
    got, _, summary = _run(s, max_frames=5)
    assert got[0].frame_index == 4  # 3 was the pre-roll's newest frame, discarded
    assert summary.captured == 5 and summary.dropped == 0 and summary.frames == 5


def _preroll(src, k):
    """Wrap ``src.latest``: the first call (the session's pre-roll discard) finds the
    camera has captured ``k`` frames (the last one pending)."""
    orig = src.latest
    state = {"first": True}

    def latest(timeout=None):
        if state["first"]:
            state["first"] = False
            while src.i < k - 1:
                src.i += 1
                src.captured += 1
                src.dropped += 1
            return orig(timeout)
        return orig(timeout)

    return latest


def test_a_failing_stage_stops_the_session_and_is_reported_once(synthetic_model, clip, tmp_path):
    """The log's disk fills up mid-session: the session's thread ends, the source is
    stopped, on_finished still runs and the summary names that first error."""
    frames, pts = clip
    src = ListSource(frames)
    s = _session(synthetic_model, frames, pts, source=src, log_path=tmp_path / "full.csv")
    s._own_source = True  # stop it as the session's own camera would be stopped
    write = s.log.write

    def full_after_3(mon):
        if s.log.rows >= 3:
            raise OSError(28, "No space left on device")
        write(mon)

    s.log.write = full_after_3
    done = []
    s.start(on_finished=done.append)
    assert s.join(10.0)
    assert len(done) == 1 and src.stopped
    summary = done[0]
    assert summary.frames == 4 and "No space left on device" in summary.error
    assert sum("the session stopped" in n for n in s.notes) == 1


def test_stop_is_answered_without_waiting_for_the_frame_timeout(synthetic_model, clip):
    """A camera that delivers nothing: stop() ends the loop at once, not after the
    frame timeout (counts of the source's waits, not times)."""
    frames, pts = clip

    class Silent(ListSource):
        running = True

        def latest(self, timeout=None):
            self.waits = getattr(self, "waits", 0) + 1
            time.sleep(min(timeout or 0.0, 0.1))
            return None

    src = Silent(frames)
    s = _session(synthetic_model, frames, pts, source=src, frame_timeout=3600.0)
    s.start()
    time.sleep(0.3)
    s.stop()
    assert s.join(5.0)  # (an unsliced wait would have held it for the hour)
    assert 2 <= src.waits and s.frames == 0


@pytest.mark.parametrize("renderer", ["cpu", pytest.param("gl", marks=pytest.mark.gl)])
def test_the_boxed_model_render_equals_the_whole_frame_render(synthetic_model, clip, renderer):
    """The model-only face drawn in a box round the face and pasted onto the background
    is the whole-frame compositor's image byte for byte: faces in the middle, at the frame's edges
    (partly outside), and one that outgrows the box."""
    from studio.pipeline.live.rendering import BoxedCompositor, compose_options
    from studio.render.compositor import Compositor

    _, pts = clip
    m = synthetic_model
    opts = compose_options("model", 4.0, (10, 20, 30))
    full = Compositor(m, (W, H), renderer, opts)
    boxed = BoxedCompositor(m, (W, H), renderer, opts, headroom=1.2)
    if renderer == "gl" and full.name != "gl":
        pytest.skip("no OpenGL context here")
    rng = np.random.default_rng(3)
    p, q = m.shape.project(pts[0])
    c = pts[0].mean(0)
    cases = [pts[0], pts[0] + [-c[0] + 10, 0], pts[0] + [W - c[0] - 5, H - c[1] - 8]]
    cases.append((pts[0] - c) * 1.5 + c)  # grows past the box (headroom 1.2)
    for k, dst in enumerate(cases):
        lam = rng.normal(0, 0.5, m.n_appearance_modes)
        a = full.compose(None, None, dst, lam).astype(int)
        b = boxed.compose(None, None, dst, lam).astype(int)
        assert b.shape == (H, W, 3)
        # exact: both draw the face in its own box's coordinates (studio.render.gl)
        assert np.array_equal(a, b), (k, np.abs(a - b).max())
        assert (a != [10, 20, 30]).any(axis=2).sum() > 500  # a face was drawn
    assert boxed.remade == 1 and "outgrew" in boxed.notes[-1]
    assert boxed.box[0] * boxed.box[1] < W * H
    full.close()
    boxed.close()
