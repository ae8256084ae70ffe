"""JobRunner (worker threads, GUI-thread callbacks, cancel) and StudioContext services."""

from __future__ import annotations

import threading

import numpy as np
import pytest

from studio.errors import Cancelled, VideoError


def test_a_job_reports_progress_and_its_result_on_the_gui_thread(ctx):
    gui = threading.get_ident()
    seen, got, progress = [], [], []

    def work(n, progress=None, cancel=None):
        seen.append(threading.get_ident())
        for i in range(n):
            progress(i + 1, n)
        return n * 2

    ctx.jobs.progress.connect(lambda name, d, t: progress.append((name, d, t)))
    job = ctx.jobs.start(
        "Double", work, n=3, on_done=lambda r: got.append((r, threading.get_ident()))
    )
    assert ctx.jobs.running() == ["Double"]
    assert ctx.jobs.wait_all(10)
    assert got == [(6, gui)] and seen and seen[0] != gui
    assert not job.is_running and ctx.jobs.running() == []
    assert progress[-1] == ("Double", 3, 3)


def test_cancel_calls_neither_callback_and_emits_finished(ctx):
    started = threading.Event()
    finished, called = [], []

    def slow(progress=None, cancel=None):
        started.set()
        while not cancel():
            pass
        raise Cancelled()

    ctx.jobs.finished.connect(finished.append)
    job = ctx.jobs.start("Slow", slow, on_done=called.append, on_error=called.append)
    assert started.wait(5)
    job.cancel()
    assert ctx.jobs.wait_all(10)
    assert called == [] and finished == ["Slow"] and job.cancelled


def test_a_failure_calls_on_error_and_emits_failed(ctx):
    errors, failed = [], []

    def bad(progress=None, cancel=None):
        raise VideoError("cannot be decoded", "/x/clip.mp4")

    ctx.jobs.failed.connect(lambda name, msg: failed.append((name, msg)))
    ctx.jobs.start("Bad", bad, on_error=errors.append)
    assert ctx.jobs.wait_all(10)
    assert isinstance(errors[0], VideoError)
    assert failed == [("Bad", "/x/clip.mp4: cannot be decoded")]


def test_report_error_studio_error_by_message_others_with_details(ctx):
    from studio.qt.context import error_text

    got = []
    ctx.error_reported.connect(lambda *a: got.append(a))
    ctx.report_error("Cannot open", VideoError("not a video", "/d/a.txt"))
    try:
        raise KeyError("boom")
    except KeyError as e:
        ctx.report_error("Oops", e)
    assert got[0] == ("Cannot open", "/d/a.txt: not a video", "")
    title, msg, details = got[1]
    assert "KeyError" in msg and "Traceback" in details and "boom" in details
    assert "Traceback" not in msg
    assert error_text(VideoError("x"))[1] == ""


def test_video_is_cached_per_clip_and_dropped_when_the_clip_goes(ctx, demo_clip_path):
    doc = ctx.document
    clip = doc.add_clip(demo_clip_path, n_frames=40)
    v = ctx.video(clip.id)
    assert ctx.video(clip.id) is v and v.n_frames == 40
    doc.remove_clip(clip.id)
    with pytest.raises(KeyError):
        ctx.video(clip.id)
    doc.undo()
    assert ctx.video(clip.id) is not v


def test_renderer_agrees_with_the_cpu_oracle(ctx):
    """GL when available, else the CPU renderer: the same API and (within a level) result."""
    from studio.core.render_cpu import render_composited
    from studio.qt.context import CpuRenderer

    tex = np.zeros((20, 20, 3), np.uint8)
    tex[:, :, 0] = 200
    tp = np.array([[1.0, 1], [18, 1], [18, 18], [1, 18]])
    tri = np.array([[0, 1, 2], [0, 2, 3]], np.int32)
    dst = tp * 2 + 5
    frame = np.full((60, 50, 3), 40, np.uint8)
    want = render_composited(tex, tp, tri, dst, frame, feather_px=2.0)
    for r in (ctx.renderer(50, 60), CpuRenderer(50, 60)):
        try:
            r.set_mesh(tp, tri)
            r.set_texture(tex)
            out = r.render_composited(dst, frame, feather_px=2.0)
        finally:
            r.release()
        assert out.shape == (60, 50, 3)
        assert np.abs(out.astype(int) - want).max() <= 1


def test_model_loads_the_current_model(ctx, stub_demo_dir):
    from studio.document import load_project

    doc = load_project(stub_demo_dir / "demo.studio.json")
    ctx.set_document(doc)
    assert ctx.document is doc
    m = ctx.model()
    assert m is not None and m.n_shape_modes >= 1
    assert ctx.model("astronaut") is m
    doc.set_current_model(None)
    assert ctx.model() is None
