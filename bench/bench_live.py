"""Live mode speed: fps, drops and capture-to-render latency of the live loop.

Usage: .venv/bin/python bench/bench_live.py [--frames 200] [--gain 1.3]
                                            [--hd PATH] [--hd-frames 300] [--hd-only]
                                            [--webcam PATH] [--webcam-frames 375]
                                            [--screenshots DIR]

A talking-face clip is generated (the bundled demo: the astronaut photograph animated by
the studio's synthetic expression model, 384 x 384), a model is built from 12 of its frames
with their exact landmarks, and the clip is played as a camera (a paced
:class:`studio.io.camera.CameraSource` at 25 fps) into :class:`LiveSession` with shape and
appearance gain 1.3. For each configuration it prints frames, drops, fps and the latency
from capture (the capture thread publishing the frame) to render (the participant image
complete), p50 / p95 / p99, plus the fit and render (appearance projection, manipulation,
texture, draw, read-back) times:

- GL render (moderngl on EGL), the normal configuration;
- CPU render (``--renderer cpu``);
- no render: tracking and manipulation only (the participant image is the plain
  background), to show what the render costs;
- two sources at once, each with its own session, thread and GL context: both sides of a
  conversation on one machine.

With ``--webcam PATH`` (default ``../shared/data/video/webcam-c.mp4`` when it exists) the
loop also runs on that real recording: a model is built from 20 frames auto-labelled with
dlib's 68-point predictor (cached under ``~/.cache/stimulus-studio/bench``; nothing is
written into the repository). ``--screenshots DIR`` then opens the control and participant
windows on it (run under ``xvfb-run -a -s "-screen 0 1600x1000x24"``) and saves a grab of
each window mid-session.

``--hd PATH`` (default ``../shared/data/video/speaker-f.mp4``, 1280 x 720; a synthetic
720p talking face when it is absent) is issue 8's live acceptance: the clip played as a
camera at its frame rate, a model from 20 auto-labelled frames (as above), shape and
appearance gain 1.3, in model mode (the model-only face on the plain background, the
default) and in video mode (the camera's own pixels warped to the manipulated shape), both
GL: p50 / p95 / p99 capture-to-render latency, drops, and the first four frames' latency
and whether frame 0 was rendered (the warm-up runs before the source starts). Target p95
<= 30 ms, 0 drops. ``--hd-only`` runs just that.

The machine it ran on is printed first (platform, CPU, cores, load, GL_RENDERER).
"""

from __future__ import annotations

import argparse
import os
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np
from _machine import gl_renderer, print_machine

#: the tracker's fitter (--fitter), set by main
FITTER = ["adaptive"]

ROOT = Path(__file__).resolve().parents[1]
WEBCAM = ROOT.parent / "shared" / "data" / "video" / "webcam-c.mp4"
HD = ROOT.parent / "shared" / "data" / "video" / "speaker-f.mp4"
CACHE = (
    Path(os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache") / "stimulus-studio" / "bench"
)


# ---------------------------------------------------------------------------- material


def demo_material(n_frames: int, directory: Path):
    """The talking astronaut clip (mp4, 25 fps), its model and frame-0 landmarks."""
    from studio.core.builder import build_aam
    from studio.core.template import load_template
    from studio.io.video import VideoWriter
    from studio.pipeline.demo import DEMO_SIZE, make_demo_clip, suggest_demo_frames

    t = time.perf_counter()
    template = load_template("ibug68")
    clip = make_demo_clip(n_frames, template=template)
    path = directory / "talking.mp4"
    with VideoWriter(path, fps=clip.fps, width=DEMO_SIZE, height=DEMO_SIZE) as w:
        for f in clip.frames:
            w.write(f)
    chosen = suggest_demo_frames(clip, 12)
    model = build_aam(
        [clip.frames[i] for i in chosen],
        [clip.points[i] for i in chosen],
        template,
        person="astronaut",
    )
    print(
        f"material: {n_frames} frames {DEMO_SIZE}x{DEMO_SIZE} at {clip.fps} fps, model from "
        f"12 frames ({model.n_shape_modes} shape, {model.n_appearance_modes} appearance modes); "
        f"{time.perf_counter() - t:.1f} s to make\n"
    )
    return path, model, clip.points[0]


def webcam_model(path: Path, n_label: int = 20):
    """A model of the person in ``path`` from ``n_label`` frames auto-labelled by dlib."""
    from studio.core.builder import build_aam
    from studio.core.template import load_template
    from studio.io.model_file import load_model, save_model
    from studio.io.video import VideoReader, file_sha256
    from studio.pipeline import autolandmark
    from studio.pipeline.suggest import suggest_clip_frames

    CACHE.mkdir(parents=True, exist_ok=True)
    key = file_sha256(path)[:12]
    cached = CACHE / f"{path.stem}-{key}.model.npz"
    init_file = CACHE / f"{path.stem}-{key}.frame0.npy"
    if cached.exists() and init_file.exists():
        return load_model(cached), np.load(init_file, allow_pickle=False)
    if not autolandmark.available():
        raise SystemExit("the webcam run needs dlib and face-recognition-models (autolandmark)")
    t = time.perf_counter()
    template = load_template("ibug68")
    frames = suggest_clip_frames(path, n_label)
    images, shapes = [], []
    with VideoReader(path) as r:
        for i in sorted(frames):
            img = r.read(i)
            found = autolandmark.detect_landmarks(img)
            if found:
                images.append(img)
                shapes.append(found[0])
        first = autolandmark.detect_landmarks(r.read(0))
    model = build_aam(images, shapes, template, person=path.stem)
    save_model(cached, model)
    init = first[0] if first else shapes[0]
    np.save(init_file, init, allow_pickle=False)
    print(
        f"webcam model: {len(images)} of {len(frames)} suggested frames auto-labelled, "
        f"{model.n_shape_modes} shape / {model.n_appearance_modes} appearance modes, "
        f"{time.perf_counter() - t:.1f} s (cached at {cached})"
    )
    return model, init


# ---------------------------------------------------------------------------- runs


def _settings(gain: float) -> dict:
    return {"shape_gain": gain, "appearance_gain": gain}


def no_render_session_class():
    from studio.pipeline.live import LiveSession
    from studio.pipeline.live.rendering import FaceRenderer

    class TrackOnlyFaces(FaceRenderer):
        """Manipulates; the participant image is the plain background."""

        def draw(self, key, values, p, lam, q, *rest):
            self.manipulate(self.identity(key), values, p, lam, q)
            w, h = self.size
            img = np.empty((h, w, 3), np.uint8)
            img[:] = np.asarray(self.background, np.uint8)
            return img

    class TrackOnly(LiveSession):
        """Tracks and manipulates; the participant image is the plain background."""

        def __init__(self, *args, **kwargs):
            super().__init__(*args, **kwargs)
            self.faces.__class__ = TrackOnlyFaces

    return TrackOnly


def row(label: str, s) -> str:
    def p(d, k):
        return f"{d[k]:6.1f}" if d else "   n/a"

    lat, fit, ren = s.latency_ms, s.fit_ms, s.render_ms
    return (
        f"{label:24s} {s.frames:5d} {s.dropped:5d} {s.lost:4d} {s.fps:6.1f}  "
        f"{p(lat, 'p50')} {p(lat, 'p95')} {p(lat, 'p99')}   {p(fit, 'p50')} {p(fit, 'p95')}   "
        f"{p(ren, 'p50')} {p(ren, 'p95')}"
    )


HEADER = (
    f"{'configuration':24s} {'frames':>5s} {'drops':>5s} {'lost':>4s} {'fps':>6s}  "
    f"{'lat p50':>6s} {'p95':>6s} {'p99':>6s}   {'fit p50':>6s} {'p95':>6s}   "
    f"{'ren p50':>6s} {'p95':>6s}   (ms)"
)


def run_one(path, model, init, gain, renderer="gl", cls=None, max_frames=None):
    from studio.pipeline.live import LiveSession

    cls = cls or LiveSession
    s = cls(str(path), model, settings=_settings(gain), renderer=renderer, init_points=init)
    try:
        return s.run(max_frames)
    finally:
        s.close()


def run_modes(path, model, init, gain, max_frames=None):
    """Model mode and video mode on ``path`` (GL); per mode the summary, the (frame
    index, latency, fit, render ms) of every rendered frame and the fitter's warm-up."""
    from studio.pipeline.live import LiveSession

    out = []
    for mode in ("model", "video"):
        seen: list[tuple[int, float]] = []
        s = LiveSession(
            str(path),
            model,
            settings={**_settings(gain), "render": mode},
            renderer="gl",
            init_points=init,
            fitter=FITTER[0],
            monitor_sinks=[
                lambda m, seen=seen: seen.append(
                    (m.frame_index, m.latency_ms, m.fit_ms, m.render_ms)
                )
            ],
        )
        cpu0, wall0 = time.process_time(), time.perf_counter()
        try:
            summary = s.run(max_frames)
        finally:
            s.close()
        cpu = (time.process_time() - cpu0) / max(1, summary.captured)
        share = (time.process_time() - cpu0) / max(1e-9, time.perf_counter() - wall0)
        out.append((mode, summary, seen, s.warm_up_ms, cpu, share))
    return out


def hd_table(label: str, runs) -> None:
    print(f"{label}, paced as a camera, gain 1.3 (target: p95 <= 30 ms, 0 drops)")
    table([(f"{r[0]} mode (GL)", r[1]) for r in runs])
    for mode, _s, seen, warm, cpu, share in runs:
        first = ", ".join(f"{i}: {ms:.0f} ({f:.0f}+{r:.0f})" for i, ms, f, r in seen[:4])
        f0 = "rendered" if seen and seen[0][0] == 0 else "NOT rendered"
        print(
            f"{mode} mode: frame 0 {f0}; first frames (index: latency (fit+render) ms) {first}; "
            f"fitter warm-up {warm:.0f} ms; process CPU {1e3 * cpu:.0f} ms per captured frame "
            f"(decode, fit, render, all threads), {share:.2f} cores on average"
        )
    print()


def synthetic_hd(directory: Path, n_frames: int = 250):
    """A synthetic 1280 x 720 talking face (the studio's synthetic face over a moving
    background), its model from 12 frames with exact landmarks, and frame 0's landmarks."""
    from studio.core.builder import build_aam
    from studio.core.synthetic import make_training_set
    from studio.io.synthvideo import synth_frame
    from studio.io.video import VideoWriter

    w, h, fps = 1280, 720, 25.0
    _, _, _, face = make_training_set(2, seed=1)
    k = len(face.mode_names)
    frames, pts = [], []
    for i in range(n_frames):
        t = i / fps
        p = np.zeros(k)
        p[0] = 0.5 * max(0.0, np.sin(2 * np.pi * 3.0 * t))
        p[1] = 0.4 * np.sin(2 * np.pi * 0.5 * t)
        centre = (w / 2 + 20 * np.sin(2 * np.pi * 0.3 * t), h / 2 + 8 * np.sin(2 * np.pi * 0.2 * t))
        pt = face.shape(p, 0.45 * h, 2.0 * np.sin(2 * np.pi * 0.25 * t), centre)
        frames.append(face.render(pt, (h, w), background=synth_frame(i, w, h)))
        pts.append(pt)
    path = directory / "synthetic-720p.mp4"
    with VideoWriter(path, fps=fps, width=w, height=h) as wr:
        for f in frames:
            wr.write(f)
    idx = np.linspace(0, n_frames - 1, 12).astype(int)
    model = build_aam([frames[i] for i in idx], [pts[i] for i in idx], face.template)
    return path, model, pts[0]


def run_two(paths, model, init, gain):
    from studio.pipeline.live import LiveSession

    sessions = [
        LiveSession(str(p), model, settings=_settings(gain), renderer="gl", init_points=init)
        for p in paths
    ]
    results: list = [None, None]
    done = threading.Barrier(3)

    def finished(i):
        def cb(summary):
            results[i] = summary
            done.wait()

        return cb

    for i, s in enumerate(sessions):
        s.start(on_finished=finished(i))
    done.wait()
    return results


def table(runs: list[tuple[str, object]]) -> None:
    print(HEADER)
    for label, s in runs:
        print(row(label, s))
        for n in s.notes:
            print(f"{'':24s} note: {n}")
    print()


# ---------------------------------------------------------------------------- screenshots


def screenshots(path: Path, model, init, gain: float, out_dir: Path, after_frames: int) -> None:
    """Open the live windows on ``path``, grab both windows mid-session, save PNGs."""
    from PySide6.QtCore import QTimer
    from PySide6.QtWidgets import QApplication

    from studio.pipeline.live import LiveSession, Schedule
    from studio.qt.live import open_live_windows

    out_dir.mkdir(parents=True, exist_ok=True)
    app = QApplication.instance() or QApplication(sys.argv[:1])
    sched = Schedule.from_json(
        [
            {"t": 0, "set": {"shape_gain": 1.0, "appearance_gain": 1.0}, "name": "as tracked"},
            {"t": 3, "set": _settings(gain), "transition_s": 1.0, "name": f"exaggerated x{gain:g}"},
            {
                "t": 12,
                "set": {"shape_gain": 0.5, "appearance_gain": 0.5},
                "transition_s": 1.0,
                "name": "attenuated x0.5",
            },
        ]
    )
    session = LiveSession(str(path), model, renderer="gl", init_points=init, schedule=sched)
    wins = open_live_windows(None, session=session, participant_screen=0, fullscreen=True)
    wins.control.resize(1180, 720)
    wins.control.move(20, 20)
    shots = {"control": None, "participant": None}

    def grab():
        if session.frames < after_frames:
            QTimer.singleShot(100, grab)
            return
        wins.control.raise_()
        for name, w in (("control", wins.control), ("participant", wins.participant)):
            f = out_dir / f"live-{name}.png"
            w.grab().save(str(f))
            shots[name] = f
        os.system(f"import -window root {out_dir / 'live-screen.png'} 2>/dev/null")
        print(
            f"screenshots at frame {session.frames}: " + ", ".join(str(v) for v in shots.values())
        )
        wins.close()
        print("the same session, with both windows open (Xvfb):")
        table([("webcam GL + windows", session.summary())])
        app.quit()

    QTimer.singleShot(500, grab)
    app.exec()


# ---------------------------------------------------------------------------- main


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--frames", type=int, default=200, help="length of the generated clip")
    ap.add_argument("--gain", type=float, default=1.3)
    ap.add_argument("--webcam", type=Path, default=WEBCAM if WEBCAM.exists() else None)
    ap.add_argument("--webcam-frames", type=int, default=375, help="frames of it to run")
    ap.add_argument("--screenshots", type=Path, metavar="DIR")
    ap.add_argument("--screenshot-frame", type=int, default=150)
    ap.add_argument("--skip-synthetic", action="store_true")
    ap.add_argument("--hd", type=Path, default=HD if HD.exists() else None)
    ap.add_argument("--hd-frames", type=int, default=300, help="frames of it to run")
    ap.add_argument("--hd-only", action="store_true", help="run only the 720p comparison")
    ap.add_argument(
        "--fitter", default="adaptive", choices=("adaptive", "paper"), help="the tracker's fitter"
    )
    args = ap.parse_args()
    FITTER[0] = args.fitter
    print(f"fitter: {args.fitter}")

    print_machine(("GL_RENDERER", gl_renderer()))
    if args.hd is not None and args.hd.exists():
        from studio.io.video import probe

        model, init = webcam_model(args.hd)
        info = probe(args.hd)
        label = f"{args.hd.name}: {info.width}x{info.height} at {info.fps:g} fps"
        hd_table(label, run_modes(args.hd, model, init, args.gain, args.hd_frames))
    else:
        with tempfile.TemporaryDirectory() as tmp:
            path, model, init = synthetic_hd(Path(tmp))
            label = "synthetic 1280x720 talking face at 25 fps (no shared video here)"
            hd_table(label, run_modes(path, model, init, args.gain, args.hd_frames))
    if args.hd_only:
        return 0
    if not args.skip_synthetic:
        with tempfile.TemporaryDirectory() as tmp:
            tmp = Path(tmp)
            path, model, init = demo_material(args.frames, tmp)
            second = tmp / "talking-2.mp4"
            second.write_bytes(path.read_bytes())
            runs = [("GL render", run_one(path, model, init, args.gain, "gl"))]
            runs.append(("CPU render", run_one(path, model, init, args.gain, "cpu")))
            runs.append(
                (
                    "no render (track only)",
                    run_one(path, model, init, args.gain, "gl", no_render_session_class()),
                )
            )
            a, b = run_two([path, second], model, init, args.gain)
            runs += [("two sources: A (GL)", a), ("two sources: B (GL)", b)]
            print(f"generated talking-face clip, paced at 25 fps, gain {args.gain:g}")
            table(runs)
    if args.webcam is not None:
        if not args.webcam.exists():
            print(f"no {args.webcam}; skipping the webcam run")
            return 0
        model, init = webcam_model(args.webcam)
        from studio.io.video import probe

        info = probe(args.webcam)
        print(f"webcam clip {args.webcam.name}: {info.width}x{info.height} at {info.fps:g} fps")
        runs = [
            (
                "webcam GL render",
                run_one(args.webcam, model, init, args.gain, "gl", max_frames=args.webcam_frames),
            )
        ]
        table(runs)
        if args.screenshots is not None:
            screenshots(
                args.webcam, model, init, args.gain, args.screenshots, args.screenshot_frame
            )
    return 0


if __name__ == "__main__":
    sys.exit(main())
