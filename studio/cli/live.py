"""``studio live``: track, manipulate and re-render a face from a camera (or a video file).

Thin over :class:`studio.pipeline.live.LiveSession`::

    studio live --source 0 -m person.model.npz --shape-gain 1.3
    studio live --source clip.mp4 -m person.model.npz --schedule conditions.json \\
        --log session.csv --no-display
    studio live --source 0 -m a.model.npz --target b.model.npz --transfer map \\
        --participant-screen 1 [--virtual-camera]

``--source``: an integer is a camera index, anything else a video file played at its frame
rate as a camera would deliver it. Without ``--no-display`` the experimenter's control
window and the participant's window open (:mod:`studio.qt.live`); with it the whole loop,
rendering included, runs without a window. A summary (frames, drops, fps, latency
percentiles) is printed at the end.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path


def _colour(text: str) -> tuple[int, int, int]:
    try:
        vals = tuple(int(v) for v in text.split(","))
    except ValueError:
        raise argparse.ArgumentTypeError(f"--background: expected R,G,B, got {text!r}") from None
    if len(vals) != 3 or not all(0 <= v <= 255 for v in vals):
        raise argparse.ArgumentTypeError(f"--background: expected R,G,B in 0-255, got {text!r}")
    return vals  # type: ignore[return-value]


def add_parser(sub) -> argparse.ArgumentParser:
    p = sub.add_parser(
        "live",
        help="track and re-render a face live from a camera or a video file",
        description="Track a face live, manipulate it and show the re-rendered face to a "
        "participant (never the camera image). An integer source is a camera index, "
        "anything else a video file paced at its frame rate.",
    )
    p.add_argument("--source", required=True, help="camera index (0, 1, ...) or a video file")
    p.add_argument("-m", "--model", type=Path, required=True, help="the person's model file")
    p.add_argument("--init", type=Path, metavar="PTS", help="landmarks of the face in frame 0")
    p.add_argument("--detector", default="auto", choices=("auto", "haar", "dlib", "model"))
    p.add_argument(
        "--fitter",
        default="adaptive",
        choices=("adaptive", "paper"),
        help="the tracker's fitter, as for studio track (paper: faster, about the mean "
        "appearance, one start)",
    )
    g = p.add_argument_group("manipulation")
    g.add_argument("--shape-gain", type=float, default=1.0, help="alpha (1 as tracked)")
    g.add_argument("--appearance-gain", type=float, default=1.0, help="beta (1 as tracked)")
    g.add_argument("--pose-gain", type=float, default=1.0, help="head movement gain")
    g.add_argument("--target", type=Path, help="another person's model to carry the face onto")
    g.add_argument("--transfer", choices=("copy", "map"), help="with --target: start on it")
    g.add_argument("--schedule", type=Path, help="condition schedule (JSON), see docs/live.md")
    g.add_argument(
        "--render",
        choices=("model", "video"),
        default="model",
        help="model: the model-only face on the plain background (default, never a camera "
        "pixel); video: the camera frame's own pixels, its face warped to the manipulated "
        "shape (own face only; refused with --transfer)",
    )
    o = p.add_argument_group("output")
    o.add_argument("--no-display", action="store_true", help="run without any window")
    o.add_argument("--participant-screen", type=int, metavar="N", help="screen for the participant")
    o.add_argument("--windowed", action="store_true", help="participant window not full screen")
    o.add_argument("--quit-at-end", action="store_true", help="close the windows when it ends")
    o.add_argument(
        "--virtual-camera",
        nargs="?",
        const="",
        metavar="DEVICE",
        help="also feed a virtual camera (pyvirtualcam + v4l2loopback; optional device path)",
    )
    o.add_argument("--log", type=Path, metavar="LOG.csv", help="per-frame session log")
    o.add_argument("--max-frames", type=int, metavar="N", help="stop after N rendered frames")
    o.add_argument("--renderer", choices=("gl", "cpu"), default="gl")
    o.add_argument("--background", type=_colour, default=(0, 0, 0), metavar="R,G,B")
    o.add_argument("--no-pace", action="store_true", help="read a video file as fast as it goes")
    return p


def make_session(args: argparse.Namespace):
    """The LiveSession the arguments describe (the source is opened)."""
    from studio.errors import StudioError
    from studio.io.landmarks import read_landmarks
    from studio.io.model_file import load_model
    from studio.pipeline.live import LiveSession

    model = load_model(args.model)
    target = None
    if args.target is not None:
        target = load_model(args.target, template=model.template)
        if not target.meta.get("person"):
            target.meta["person"] = args.target.name.split(".")[0]
    elif args.transfer is not None:
        raise StudioError("--transfer needs --target (the model to carry the face onto)")
    # --render video with --transfer: refused by the session (VideoRenderRefused, a
    # StudioError: one line naming the render, the copy or map and the target)
    init = None
    if args.init is not None:
        init = read_landmarks(args.init)
    return LiveSession(
        args.source,
        model,
        settings={
            "shape_gain": args.shape_gain,
            "appearance_gain": args.appearance_gain,
            "pose_gain": args.pose_gain,
            "render": args.render,
        },
        target_model=target,
        transfer=args.transfer,
        renderer=args.renderer,
        init_points=init,
        log_path=args.log,
        schedule=args.schedule,
        background=args.background,
        pace=not args.no_pace,
        detector=args.detector,
        fitter=args.fitter,
    )


def _virtual_camera(args: argparse.Namespace, session) -> None:
    from studio.pipeline.live import VirtualCameraSink, VirtualCameraUnavailable

    try:
        sink = VirtualCameraSink(session.source.fps or 25.0, args.virtual_camera or None)
        w, h = getattr(session.source, "width", 0), getattr(session.source, "height", 0)
        if w and h:
            sink.open(w, h)
    except VirtualCameraUnavailable as e:
        print(f"studio live: virtual camera skipped: {e.problem}", file=sys.stderr)
        return
    session.participant_sinks.append(sink)
    print(f"studio live: feeding the virtual camera {sink.device_name or '(at first frame)'}")


def run(args: argparse.Namespace) -> int:
    session = make_session(args)
    if args.virtual_camera is not None:
        _virtual_camera(args, session)
    if args.no_display:
        try:
            summary = session.run(args.max_frames)
        except KeyboardInterrupt:
            summary = session.summary()
        finally:
            session.close()
    else:
        summary = _run_windows(args, session)
    print(summary.format())
    if args.log is not None:
        print(f"log: {args.log}")
    return 0


def _run_windows(args: argparse.Namespace, session):
    from PySide6.QtWidgets import QApplication

    from studio.qt.live import open_live_windows

    app = QApplication.instance() or QApplication(sys.argv[:1])
    wins = open_live_windows(
        None,
        session=session,
        participant_screen=args.participant_screen,
        fullscreen=not args.windowed,
        start=True,
        max_frames=args.max_frames,
    )
    if args.quit_at_end:
        wins.finished.connect(lambda _s: app.quit())
    wins.closed.connect(app.quit)
    app.exec()
    wins.close()
    return wins.summary or session.summary()
