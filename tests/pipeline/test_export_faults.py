"""The export never hangs and fails in one line: a failing writer, decoder or renderer
stops every stage (watchdog: the export runs in a thread that must end), the first error
is the one raised, the partial output is removed and an older output file is left
byte-identical; a full disk through ``studio export`` exits 1 with one line; settings
records are checked when read back."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import threading
from pathlib import Path

import numpy as np
import pytest

from studio.core.synthetic import SyntheticFace
from studio.errors import VideoError
from studio.io.video import VideoReader, VideoWriter
from studio.pipeline import export as E
from tests.pipeline.export_inputs import save_person, talking_video

W, H, N, FPS = 160, 128, 14, 25
WATCHDOG_S = 60.0  # far longer than the export takes; only a hang gets near it
OLD = b"an older stimulus that must survive\n" * 50


@pytest.fixture(scope="module")
def data(tmp_path_factory):
    d = tmp_path_factory.mktemp("export_faults")
    face = SyntheticFace.create(0)
    save_person(d / "A.npz", face, n_images=10, seed=1, shape_modes=4, appearance_modes=6)
    pts = talking_video(
        d / "src.mp4", face, N, (W, H), FPS, amplitude=0.8, step=0.4, scale=70.0, n_modes=4
    )
    np.save(d / "track.npy", pts)
    return d


def _run_watched(fn):
    """Run ``fn`` in a thread; fail the test if it is still running after the watchdog's
    time (a hang). Returns the exception it raised (or None)."""
    box: dict = {}

    def run():
        try:
            box["result"] = fn()
        except BaseException as e:  # noqa: BLE001 - handed to the test
            box["error"] = e

    t = threading.Thread(target=run, daemon=True)
    t.start()
    t.join(WATCHDOG_S)
    assert not t.is_alive(), "the export hung"
    return box.get("error")


def _export(d, out, settings=None, **kw):
    return E.export_video(
        d / "src.mp4", d / "A.npz", d / "track.npy", out, settings, renderer="cpu", **kw
    )


def _old_output(d, name):
    out = d / name
    out.write_bytes(OLD)
    return out


def _leftovers(d, name):
    stem = Path(name).stem
    return sorted(p.name for p in d.iterdir() if p.name.startswith(f".{stem}") or ".tmp" in p.name)


def test_failing_writer_stops_every_stage(data, monkeypatch):
    d = data
    out = _old_output(d, "writer.mp4")
    real = VideoWriter.write
    calls = []

    def write(self, image):
        calls.append(1)
        if len(calls) == 3:  # the queues are full by now: the render stage waits on one
            raise VideoError("writing failed (File too large)", self.path)
        real(self, image)

    monkeypatch.setattr(VideoWriter, "write", write)
    before = set(threading.enumerate())
    err = _run_watched(lambda: _export(d, out))
    assert isinstance(err, E.ExportWriteError), err
    assert str(out) in str(err) and "File too large" in str(err)
    assert out.read_bytes() == OLD  # the older output is untouched
    assert not (d / "writer.json").exists() and not (d / "writer.params.csv").exists()
    assert _leftovers(d, "writer.mp4") == []
    assert len(calls) == 3  # nothing was written after the failure
    # the stages have ended: no thread started during the export is alive (threads of
    # earlier tests in this worker may end meanwhile, so the count alone could drop)
    assert [t for t in threading.enumerate() if t not in before] == []


def test_failing_decoder_stops_every_stage(data, monkeypatch):
    d = data
    out = _old_output(d, "decoder.mp4")
    real = VideoReader.frames

    def frames(self, *a, **k):
        for item in real(self, *a, **k):
            if item[0] == 5:
                raise VideoError("the decoder rejected frame 5", self.path)
            yield item

    monkeypatch.setattr(VideoReader, "frames", frames)
    err = _run_watched(lambda: _export(d, out))
    assert isinstance(err, VideoError) and "frame 5" in str(err), err
    assert out.read_bytes() == OLD
    assert _leftovers(d, "decoder.mp4") == []


def test_failing_renderer_stops_every_stage(data, monkeypatch):
    d = data
    out = _old_output(d, "renderer.mp4")
    real = E.FrameRenderer.render

    def render(self, i, frame, points):
        if i == 6:
            raise RuntimeError("the renderer broke on frame 6")
        return real(self, i, frame, points)

    monkeypatch.setattr(E.FrameRenderer, "render", render)
    err = _run_watched(lambda: _export(d, out))
    assert isinstance(err, RuntimeError) and "frame 6" in str(err), err
    assert out.read_bytes() == OLD
    assert _leftovers(d, "renderer.mp4") == []


def test_the_first_error_is_the_one_raised(data, monkeypatch):
    """The writer fails first; the renderer then fails too (it would, on a stopped export):
    the writer's error is reported."""
    d = data
    out = d / "first.mp4"
    failed = threading.Event()

    def write(self, image):
        failed.set()
        raise VideoError("writing failed (No space left on device)", self.path)

    real = E.FrameRenderer.render

    def render(self, i, frame, points):
        if failed.is_set():
            failed.wait()
            raise RuntimeError("a later error")
        return real(self, i, frame, points)

    monkeypatch.setattr(VideoWriter, "write", write)
    monkeypatch.setattr(E.FrameRenderer, "render", render)
    err = _run_watched(lambda: _export(d, out))
    assert isinstance(err, E.ExportWriteError) and "No space left" in str(err), err
    assert not out.exists()


def test_a_writer_that_fails_on_close_keeps_the_old_output(data, monkeypatch):
    """The older stimulus, its parameters and its record stay together."""
    d = data
    out = _old_output(d, "close.mp4")
    (d / "close.params.csv").write_bytes(OLD + b"params")
    (d / "close.json").write_bytes(OLD + b"record")

    def close(self):
        self.abort()
        raise VideoError("writing failed (File too large)", self.path)

    monkeypatch.setattr(VideoWriter, "close", close)
    err = _run_watched(lambda: _export(d, out))
    assert isinstance(err, E.ExportWriteError) and isinstance(err, OSError), err
    assert out.read_bytes() == OLD
    assert (d / "close.params.csv").read_bytes() == OLD + b"params"
    assert (d / "close.json").read_bytes() == OLD + b"record"
    assert _leftovers(d, "close.mp4") == [] and _leftovers(d, "close.params.csv") == []


# ---------------------------------------------------------------------------- disk full
def _cli(args, limit_bytes, cwd):
    code = (
        "import resource, sys\n"
        f"resource.setrlimit(resource.RLIMIT_FSIZE, ({limit_bytes}, {limit_bytes}))\n"
        "from studio.cli.main import main\n"
        "sys.exit(main(sys.argv[1:]))\n"
    )
    env = dict(os.environ, QT_QPA_PLATFORM="offscreen")
    return subprocess.run(
        [sys.executable, "-c", code, *args],
        capture_output=True,
        text=True,
        timeout=WATCHDOG_S * 2,
        cwd=cwd,
        env=env,
    )


def test_disk_full_through_the_cli_is_one_line_and_exit_1(data):
    d = data
    out = _old_output(d, "full.mp4")
    args = [
        "export",
        str(d / "src.mp4"),
        "-m",
        str(d / "A.npz"),
        "--track",
        str(d / "track.npy"),
        "-o",
        str(out),
        "--renderer",
        "cpu",
        "--crf",
        "0",
        "-q",
    ]
    r = _cli(args, 20_000, d)  # far less than the lossless video needs
    assert r.returncode == 1, (r.returncode, r.stderr)
    assert "Traceback" not in r.stderr
    lines = [ln for ln in r.stderr.splitlines() if ln.strip()]
    assert len(lines) == 1, r.stderr
    assert str(out) in lines[0] and "large" in lines[0]
    assert out.read_bytes() == OLD
    assert _leftovers(d, "full.mp4") == []


# ---------------------------------------------------------------------------- records
def _good_record(data, tmp_path):
    res = _export(data, tmp_path / "good.mp4", E.ExportSettings(render="model"))
    return res, json.loads(res.record_path.read_text())


@pytest.fixture(scope="module")
def record(data, tmp_path_factory):
    t = tmp_path_factory.mktemp("records")
    return _good_record(data, t)


@pytest.mark.parametrize(
    ("change", "message"),
    [
        (lambda r: r.pop("source"), "'source' is missing"),
        (lambda r: r.update(source=[1, 2]), "'source' must be an object"),
        (lambda r: r["model"].update(path=3), "model.path must be a string"),
        (lambda r: r.pop("settings"), "'settings' is missing"),
        (lambda r: r.update(settings="fast"), "'settings' must be an object"),
        (lambda r: r["settings"].update(render="photo"), "render must be"),
        (lambda r: r["settings"].update(crf="high"), "settings are not valid"),
        (lambda r: r.update(version="2"), "'version' must be an integer"),
        (lambda r: r.update(renderer="vulkan"), "'renderer' must be"),
        (lambda r: r.update(failed_frames=["x"]), "'failed_frames'"),
        (lambda r: r["output"].pop("path"), "output.path is missing"),
        (lambda r: r.update(background_video={"track": None}), "background_video.path"),
    ],
)
def test_damaged_records_name_the_file(record, tmp_path, change, message):
    _, rec = record
    rec = json.loads(json.dumps(rec))
    change(rec)
    p = tmp_path / "damaged.json"
    p.write_text(json.dumps(rec))
    with pytest.raises(E.ExportError, match=message) as e:
        E.read_record(p)
    assert str(p) in str(e.value)
    with pytest.raises(E.ExportError):
        E.reproduce(p)


def test_a_version_1_record_reads_as_model_only_and_reproduces(data, record, tmp_path):
    """A record written before the render setting existed (version 1: no 'render' in the
    settings, no 'face') was rendered model-only, and reproduces so."""
    res, rec = record
    old = json.loads(json.dumps(rec))
    old["version"] = 1
    for key in ("render", "face"):
        old.pop(key)
    old["settings"].pop("render")
    p = tmp_path / "v1.json"
    p.write_text(json.dumps(old))
    back = E.read_record(p)
    assert back["settings"]["render"] == "model" and back["face"] == "model-only"
    again = E.reproduce(p, tmp_path / "v1.mp4")
    with VideoReader(res.path) as a, VideoReader(again.path) as b:
        for (_, _, x), (_, _, y) in zip(a.frames(), b.frames()):
            np.testing.assert_array_equal(x, y)
    assert E.read_record(again.record_path)["settings"]["render"] == "model"
    # studio export --settings OLD.json: model-only too; a settings file without 'render'
    # (not a record) takes the default
    import argparse

    from studio.cli import export as cli

    ap = argparse.ArgumentParser()
    cli.add_export_arguments(ap)
    base = "v.mp4 -m A.npz --track t.csv -o o.mp4 --settings".split()
    assert cli.settings_from_args(ap.parse_args([*base, str(p)])).render == "model"
    plain = tmp_path / "plain.json"
    plain.write_text(json.dumps({"shape_gain": 1.5}))
    s = cli.settings_from_args(ap.parse_args([*base, str(plain)]))
    assert s.render == "video" and s.manipulation.shape_gain == 1.5
    plain.write_text("[1, 2]")
    with pytest.raises(E.ExportError, match="JSON object"):
        cli.settings_from_args(ap.parse_args([*base, str(plain)]))


def test_sigint_stops_the_export_in_one_line(data):
    """Ctrl-C during an export (each frame slowed to 0.3 s so it is surely running): exit
    130 at once, one line, the older output untouched, nothing left behind."""
    import signal
    import time

    d = data
    out = _old_output(d, "sigint.mp4")
    started = d / "sigint.started"
    code = (
        "import pathlib, sys, time\n"
        "from studio.pipeline import export as E\n"
        "real = E.FrameRenderer.render\n"
        "def slow(self, *a):\n"
        f"    pathlib.Path({str(started)!r}).touch()\n"
        "    time.sleep(0.3)\n"
        "    return real(self, *a)\n"
        "E.FrameRenderer.render = slow\n"
        "from studio.cli.main import main\n"
        "sys.exit(main(sys.argv[1:]))\n"
    )
    args = ["export", str(d / "src.mp4"), "-m", str(d / "A.npz"), "--track"]
    args += [str(d / "track.npy"), "-o", str(out), "--renderer", "cpu", "-q"]
    p = subprocess.Popen(
        [sys.executable, "-c", code, *args],
        stderr=subprocess.PIPE,
        text=True,
        env=dict(os.environ, QT_QPA_PLATFORM="offscreen"),
        preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL),
    )
    t0 = time.monotonic()
    while not started.exists() and p.poll() is None and time.monotonic() - t0 < WATCHDOG_S:
        time.sleep(0.05)  # until the first frame is being rendered
    assert p.poll() is None, "the export ended before it was interrupted"
    p.send_signal(signal.SIGINT)
    err = p.communicate(timeout=WATCHDOG_S)[1]
    assert p.returncode == 130, err
    lines = [ln for ln in err.splitlines() if ln.strip()]
    assert lines == ["studio: interrupted"], err
    assert out.read_bytes() == OLD
    assert _leftovers(d, "sigint.mp4") == []
    assert not (d / "sigint.json").exists() and not (d / "sigint.params.csv").exists()


def test_cancel_works_while_the_writer_is_stuck(data, monkeypatch):
    """A write that blocks (a hung network disk) fills the queues; cancelling still ends
    the export at once, saying which stage did not end, instead of waiting for it."""
    import time

    from studio.pipeline.export import video as V

    d = data
    out = _old_output(d, "stuck.mp4")
    release, inside = threading.Event(), threading.Event()
    calls = []

    def write(self, image):
        calls.append(1)
        if len(calls) == 2:
            inside.set()
            release.wait(30)  # stuck until the test lets it go
            inside.clear()

    monkeypatch.setattr(VideoWriter, "write", write)
    monkeypatch.setattr(V, "JOIN_TIMEOUT_S", 0.3)
    t0 = []

    def cancel():  # cancelled once the render stage has been waiting a while
        if len(calls) >= 2 and not t0:
            t0.append(time.monotonic())
        return bool(t0) and time.monotonic() - t0[0] > 0.5

    try:
        err = _run_watched(lambda: _export(d, out, cancel=cancel))
        still_stuck = inside.is_set()  # the export ended while the write had not
    finally:
        release.set()
    assert still_stuck
    assert isinstance(err, E.ExportError) and "cancelled" in str(err), err
    assert "export-encode" in str(err) and str(out) in str(err)
    assert out.read_bytes() == OLD
