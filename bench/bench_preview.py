"""The Tracking panel's preview on HD video: what one frame costs, by part.

Usage::

    QT_QPA_PLATFORM=offscreen .venv/bin/python bench/bench_preview.py [VIDEO] [--frames N]

VIDEO defaults to ``../shared/data/video/speaker-e.mp4`` (1080p). A small model is built
from 6 frames auto-landmarked by dlib's predictor (or the synthetic preview clip of the
tests when the video or the predictor is missing); the track is those points projected
per frame from the nearest labelled frame (the cost does not depend on fit quality).
Prints the milliseconds a paused redraw and a playing redraw take (both views vs. the
manipulated one), the frames a second that gives against the clip's rate, and the share of
the export's FrameRenderer in it, in both render modes.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _machine import gl_renderer, print_machine  # noqa: E402

DEFAULT = Path(__file__).resolve().parents[2] / "shared" / "data" / "video" / "speaker-e.mp4"


def session(video: Path, n_label: int = 6):
    from studio.core.builder import build_aam
    from studio.core.template import load_template
    from studio.document import Document, Track
    from studio.io.video import VideoReader
    from studio.pipeline import autolandmark

    with VideoReader(video) as r:
        n = len(r)
        idx = np.linspace(0, n - 1, n_label).astype(int)
        imgs = [r.read(int(i)) for i in idx]
        fps = r.fps
    pts = [np.asarray(autolandmark.detect_landmarks(im)[0], float).reshape(-1, 2) for im in imgs]
    model = build_aam(imgs, pts, load_template("ibug68"), base_size=128.0)
    doc = Document()
    clip = doc.add_clip(video, person="p", fps=fps, n_frames=n)
    mpath = Path("/tmp") / "bench_preview.model.npz"
    from studio.io.model_file import save_model

    save_model(mpath, model)
    doc.add_model("p", mpath, person="p", loaded=model)
    doc.set_current_model("p")
    doc.set_current_clip(clip.id)
    near = np.abs(np.arange(n)[:, None] - idx[None]).argmin(1)
    P = np.stack([pts[k] for k in near])
    proj = [model.shape.project(p) for p in P]
    doc.set_track(
        clip.id,
        Track(
            points=P,
            success=np.ones(n, bool),
            residual=np.zeros(n),
            shape_params=np.stack([p for p, _ in proj]),
            appearance_params=np.zeros((n, model.n_appearance_modes)),
            pose=np.stack([q for _, q in proj]),
            model="p",
        ),
    )
    return doc, clip


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("video", nargs="?", default=str(DEFAULT))
    ap.add_argument("--frames", type=int, default=12)
    a = ap.parse_args()
    video = Path(a.video)
    from studio.pipeline import autolandmark

    if not video.exists() or not autolandmark.available():
        print(f"needs {video} and dlib's 68-point predictor")
        return 2
    from PySide6.QtWidgets import QApplication

    app = QApplication.instance() or QApplication([])
    from studio.qt.context import StudioContext
    from studio.qt.panels.tracking import TrackingPanel

    doc, clip = session(video)
    ctx = StudioContext(doc, show_dialogs=False)
    panel = TrackingPanel(ctx)
    panel.resize(960, 800)
    panel.show()
    doc.set_manipulation(shape_gain=1.5)
    print_machine(("GL", gl_renderer()), ("video", f"{video.name} {clip.n_frames} frames"))
    print(f"\nclip {clip.fps:g} fps: {1000 / clip.fps:.0f} ms a frame to keep its rate\n")
    print("| render mode | redraw | ms a frame | frames a second | FrameRenderer ms |")
    print("|---|---|---|---|---|")
    for mode in ("video", "model"):
        doc.set_panel_state("Export", render=mode)
        for playing in (False, True):
            panel._play_timer.start(10**6) if playing else panel._play_timer.stop()
            doc.set_current_frame(10)
            panel.render_now()
            eng = panel.engine
            t_fr = [0.0]
            real = eng.render

            def timed(*args, _real=real, _t=t_fr, **kw):
                t = time.perf_counter()
                out = _real(*args, **kw)
                _t[0] += time.perf_counter() - t
                return out

            eng.render = timed
            t0 = time.perf_counter()
            for f in range(11, 11 + a.frames):
                doc.set_current_frame(f)
                panel.render_now()
                app.processEvents()
            ms = 1000 * (time.perf_counter() - t0) / a.frames
            eng.render = real
            what = "playing (manipulated view)" if playing else "paused (both views)"
            print(
                f"| {mode} | {what} | {ms:.0f} | {1000 / ms:.1f} | "
                f"{1000 * t_fr[0] / a.frames:.0f} |"
            )
    panel._play_timer.stop()
    ctx.close_videos()
    return 0


if __name__ == "__main__":
    sys.exit(main())
