"""``studio export``: stimulus export from the command line.

Thin over :mod:`studio.pipeline.export`; registered in :mod:`studio.cli.main` through
:func:`register` (``studio export-set`` is :mod:`studio.cli.export_set`)::

    studio export clip.mp4 -m person.model.npz --track clip.track.csv -o stim.mp4 \\
        --shape-gain 1.5 --appearance-gain 1.5 [--pose-gain 0.5] \\
        [--target other.model.npz --transfer copy|map] [--smooth 1.0,0.01] [--delay 3] \\
        [--render video|model] [--renderer gl|cpu] [--background composite|plain]
        [--background-video TARGET.mp4 --background-track TARGET.track.csv
         [--background-frame N]]
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Any


def _floats(text: str, n: int | tuple[int, ...], what: str) -> list[float]:
    counts = (n,) if isinstance(n, int) else n
    try:
        vals = [float(v) for v in text.split(",")]
    except ValueError:
        raise argparse.ArgumentTypeError(f"{what}: expected numbers, got {text!r}") from None
    if len(vals) not in counts:
        want = " or ".join(str(c) for c in counts)
        raise argparse.ArgumentTypeError(f"{what}: expected {want} comma-separated numbers")
    return vals


def _smooth(text: str) -> list[float]:
    return _floats(text, (1, 2, 3), "--smooth MIN_CUTOFF[,BETA[,D_CUTOFF]]")


def _ramp(text: str) -> list[float]:
    return _floats(text, (3, 4), "--ramp FROM,TO,DURATION[,START]")


def _colour(text: str) -> list[int]:
    return [int(v) for v in _floats(text, 3, "--background-colour R,G,B")]


def add_export_arguments(p: argparse.ArgumentParser) -> None:
    """The arguments of ``studio export``."""
    p.add_argument("video", type=Path, help="the source video")
    p.add_argument("-m", "--model", type=Path, required=True, help="the person's model file")
    p.add_argument("--track", type=Path, required=True, help="the track of the video (CSV)")
    p.add_argument("-o", "--output", type=Path, required=True, help="the stimulus (.mp4)")
    g = p.add_argument_group("manipulation")
    g.add_argument(
        "--settings",
        type=Path,
        help="a JSON file of settings (a settings record's "
        "'settings', or manipulation fields); the options below override it",
    )
    g.add_argument(
        "--shape-gain",
        type=float,
        help="alpha: 0 the neutral face (the mean with the lips closed), 1 as tracked, 2 doubled",
    )
    g.add_argument(
        "--gain-reference",
        choices=("neutral", "mean"),
        help="what the shape gain scales about: the neutral face (default) or the mean (the "
        "paper's)",
    )
    g.add_argument("--appearance-gain", type=float, help="beta, the same for appearance")
    g.add_argument("--pose-gain", type=float, help="head movement about the median pose")
    g.add_argument("--limit-sd", type=float, help="clamp each mode to +-this many sd (3)")
    g.add_argument(
        "--limit-mode",
        choices=("gain", "training"),
        help="what the limit bounds: 'gain' (default) the offsets, the gain honoured and a "
        "tracked face never pulled back; 'training' every mode within +-limit-sd of the "
        "training data before and after the gains (the paper's clamp)",
    )
    g.add_argument(
        "--joint-limit",
        action="store_true",
        default=None,
        help="also limit the parameter vector's Mahalanobis length",
    )
    g.add_argument("--target", type=Path, help="carry the behaviour onto this person's model")
    g.add_argument(
        "--transfer",
        choices=("copy", "map"),
        help="copy (mean substitution) or map (basis alignment); default copy",
    )
    g.add_argument(
        "--smooth",
        type=_smooth,
        metavar="MIN_CUTOFF,BETA",
        help="one-euro smoothing of the tracked parameters",
    )
    g.add_argument("--delay", type=int, metavar="N", help="delay the face by N frames")
    g.add_argument(
        "--ramp",
        type=_ramp,
        metavar="FROM,TO,DURATION[,START]",
        help="ramp the gains from FROM to TO over DURATION s from START s",
    )
    r = p.add_argument_group("rendering")
    r.add_argument(
        "--render",
        choices=("video", "model"),
        help="video (default): the frame's own pixels warped to the manipulated face, plus "
        "the appearance change the model predicts; model: the paper's model-only face. A "
        "copy or map without --background-video is always model-only",
    )
    r.add_argument("--renderer", choices=("gl", "cpu"), default="gl")
    r.add_argument("--background", choices=("composite", "plain", "video"))
    r.add_argument("--background-colour", type=_colour, metavar="R,G,B")
    r.add_argument(
        "--background-video",
        type=Path,
        metavar="VIDEO",
        help="draw the face into this video's frames (e.g. the target person's own video "
        "for --target); needs --background-track; implies --background video",
    )
    r.add_argument(
        "--background-track",
        type=Path,
        metavar="TRACK.csv",
        help="the track of --background-video (where the face sits in it)",
    )
    r.add_argument(
        "--background-frame",
        type=int,
        metavar="N",
        help="use frame N of --background-video as a still (the face's pose follows the "
        "source's head movement from there); without it the video runs in sequence",
    )
    r.add_argument("--feather", type=float, metavar="PX", help="feathered edge width (px)")
    r.add_argument("--colour-match", choices=("none", "mean", "meanstd"))
    r.add_argument(
        "--detail",
        type=float,
        metavar="W",
        help="carry this much (0..1) of each frame's own detail, what the model cannot "
        "represent, onto the manipulated face (0: the model alone; not with --target)",
    )
    r.add_argument("--crf", type=int, help="H.264 quality (18)")
    r.add_argument("--preset", help="x264 speed preset")
    p.add_argument("-q", "--quiet", action="store_true", help="no progress output")


def settings_from_args(args: argparse.Namespace) -> Any:
    """The :class:`~studio.pipeline.export.ExportSettings` the options describe."""
    from studio.pipeline.export import ExportError, ExportSettings, read_record

    base: dict[str, Any] = {}
    if args.settings is not None:
        try:
            base = json.loads(Path(args.settings).read_text(encoding="utf-8"))
        except FileNotFoundError:
            raise ExportError("no such settings file", args.settings) from None
        except json.JSONDecodeError as e:
            raise ExportError(f"not valid JSON: {e.msg}", args.settings, e.lineno) from None
        if isinstance(base, dict) and "format" in base and "settings" in base:
            # a whole settings record: checked, and a version-1 record is model-only
            base = read_record(args.settings)["settings"]
    if not isinstance(base, dict):
        raise ExportError("the settings file must hold a JSON object", args.settings)
    try:
        s = ExportSettings.from_dict(base)
    except (TypeError, ValueError, AttributeError) as e:
        raise ExportError(f"bad settings: {e}", args.settings) from None
    m: dict[str, Any] = {}
    for opt, name in (
        ("shape_gain", "shape_gain"),
        ("appearance_gain", "appearance_gain"),
        ("pose_gain", "pose_gain"),
        ("limit_sd", "limit_sd"),
        ("limit_mode", "limit_mode"),
        ("gain_reference", "gain_reference"),
        ("joint_limit", "joint_limit"),
        ("delay", "delay_frames"),
        ("transfer", "transfer_mode"),
    ):
        v = getattr(args, opt)
        if v is not None:
            m[name] = v
    if args.smooth is not None:
        keys = ("min_cutoff", "beta", "d_cutoff")
        m["smoothing"] = dict(zip(keys, args.smooth))
    if args.ramp is not None:
        keys = ("from_gain", "to_gain", "duration_s", "start_s")
        m["ramp"] = dict(zip(keys, args.ramp))
    if args.target is not None:
        m["transfer_target"] = Path(args.target).stem
    elif args.transfer is not None:
        raise ExportError("--transfer needs --target (the model to carry the face onto)")
    r: dict[str, Any] = {}
    if args.background_video is not None:
        if args.background_track is None:
            raise ExportError("--background-video needs --background-track (its track CSV)")
        r["background"] = "video"
        r["background_video"] = str(Path(args.background_video).resolve())
        r["background_track"] = str(Path(args.background_track).resolve())
    elif args.background_track is not None or args.background_frame is not None:
        raise ExportError("--background-track and --background-frame need --background-video")
    for opt, name in (
        ("render", "render"),
        ("background_frame", "background_frame"),
        ("background", "background"),
        ("background_colour", "background_colour"),
        ("feather", "feather_px"),
        ("colour_match", "colour_match"),
        ("detail", "detail"),
        ("crf", "crf"),
        ("preset", "preset"),
    ):
        v = getattr(args, opt)
        if v is not None:
            r[name] = v
    try:
        return s.replace(**r, **m)
    except (TypeError, ValueError) as e:
        raise ExportError(f"bad settings: {e}") from None


def run_export(args: argparse.Namespace) -> int:
    """Run ``studio export``; returns the exit status (1 when writing an output failed,
    e.g. a full disk: one line naming the file; an older file there is left as it was)."""
    from studio.cli.progress import ProgressLine
    from studio.pipeline.export import ExportWriteError, export_video

    settings = settings_from_args(args)
    bar = ProgressLine("export", "frames")
    bar.enabled = bar.enabled and not args.quiet
    try:
        res = export_video(
            args.video,
            args.model,
            args.track,
            args.output,
            settings,
            target_model=args.target,
            renderer=args.renderer,
            progress=bar,
        )
    except ExportWriteError as e:
        bar.close()
        print(f"studio: error: {e}", file=sys.stderr)
        return 1
    finally:
        bar.close()
    if not args.quiet:
        print(
            f"wrote {res.path} ({res.n_frames} frames at {res.fps:g} fps, {res.renderer} "
            f"renderer, {res.speed:.1f}x real time); settings {res.record_path.name}, "
            f"parameters {res.params_path.name}"
        )
        if res.failed_frames:
            k = len(res.failed_frames)
            print(
                f"{k} frame(s) without a track were passed through unmodified: "
                f"{res.failed_frames[:10]}{' ...' if k > 10 else ''}"
            )
        for note in res.notes:
            print(f"note: {note}")
    return 0


def register(subparsers: Any) -> None:
    """Add ``export`` to a ``studio`` argparse subparsers object."""
    p = subparsers.add_parser(
        "export", help="export a stimulus video", description=run_export.__doc__
    )
    add_export_arguments(p)
    p.set_defaults(func=run_export)
