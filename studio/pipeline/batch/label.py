"""A training folder from a video without the window: diverse frames, auto-landmarked.

:func:`label_video` does what the window's *Suggest frames* and *Auto-landmark* do:

1. the face region of the clip (the union of the face detector's largest box on a few
   frames spread over it, widened by a quarter of its size), so hair, shoulders and the
   background do not decide which frames differ;
2. the diverse-frame picker (:func:`studio.pipeline.suggest.suggest_clip_frames`,
   k-means over the frames' appearance);
3. the 68-point auto-landmarker (:mod:`studio.pipeline.autolandmark`, dlib's predictor) on
   each picked frame;

and writes ``<stem>_<frame:06d>.png`` for every picked frame and ``<stem>_<frame>.pts`` (iBUG,
1-based) beside it where a face was found, plus ``label.json`` (the video, its SHA-256,
the frames, the frames without a face, the predictor's licence). ``studio build`` takes the
folder as it is; for review in the window, import the video and then this folder with
*Import Landmarks* (the file names end with the frame number, as the window's own landmark
export writes them). An image without ``.pts`` is a frame still to label by hand.

.. note:: The predictor was trained on the iBUG 300-W data set, licensed for
   non-commercial research use only; landmarks (and models and stimuli made from them)
   inherit that restriction. ``landmarks=False`` writes the frames alone.
"""

from __future__ import annotations

import re
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

from studio.errors import Cancelled, StudioError
from studio.pipeline.suggest import face_region  # the window's own face-region finder

__all__ = ["LABEL_FORMAT", "LabelResult", "face_region", "label_video"]

LABEL_FORMAT = "studio-label"


@dataclass
class LabelResult:
    """What :func:`label_video` wrote.

    Attributes
    ----------
    out_dir : the training folder
    frames : the picked frame indices, increasing
    labelled : frames written with landmarks (``.pts``)
    no_face : picked frames where the predictor found no face (image only)
    images, landmark_files : the files written
    region : (x0, y0, x1, y1) face region the picker compared, or None (whole frame)
    record : ``label.json``
    seconds : wall time
    """

    out_dir: Path
    frames: list[int]
    labelled: list[int]
    no_face: list[int]
    images: list[Path] = field(default_factory=list)
    landmark_files: list[Path] = field(default_factory=list)
    region: tuple[float, float, float, float] | None = None
    record: Path | None = None
    seconds: float = 0.0


def label_video(
    video: str | Path,
    out_dir: str | Path,
    n_frames: int = 20,
    *,
    landmarks: bool = True,
    method: str = "kmeans",
    find_face: bool = True,
    seed: int = 0,
    progress: Callable[[int, int], None] | None = None,
    cancel: Callable[[], bool] | None = None,
) -> LabelResult:
    """Pick ``n_frames`` diverse frames of ``video`` and auto-landmark them into
    ``out_dir`` (see the module docstring).

    ``progress`` gets (steps done, total): the picker's pass over the video, then one
    step per picked frame. ``cancel`` stops between frames (what was written stays, with
    ``label.json`` not yet written) and raises :class:`studio.errors.Cancelled`.

    Raises
    ------
    StudioError
        The video cannot be opened; ``landmarks`` without the predictor installed.
    """
    import cv2

    from studio.core.template import load_template
    from studio.io.atomic import write_bytes_atomic, write_json_atomic
    from studio.io.files import file_sha256
    from studio.io.landmarks import write_landmarks
    from studio.io.video import VideoReader
    from studio.pipeline import autolandmark
    from studio.pipeline.suggest import suggest_clip_frames

    t0 = time.perf_counter()
    video = Path(video)
    if landmarks and not autolandmark.available():
        raise StudioError(
            "the 68-point auto-landmarker is not installed "
            "(pip install 'stimulus-studio[autolandmark]'); --no-landmarks writes the frames "
            "alone"
        )
    if int(n_frames) < 1:
        raise StudioError(f"--frames must be 1 or more, not {n_frames}")
    out = Path(out_dir)
    region = face_region(video) if find_face else None
    with VideoReader(video) as reader:
        n_video = reader.n_frames
    # the picker's pass counts as n_video steps, then one per picked frame
    total = [n_video + int(n_frames)]

    def pick_progress(done: int, _tot: int) -> None:
        if progress is not None:
            progress(min(done, n_video), total[0])

    frames = suggest_clip_frames(
        video, int(n_frames), region=region, method=method, seed=seed,
        progress=pick_progress, cancel=cancel,
    )  # fmt: skip
    total[0] = n_video + len(frames)
    template = load_template("ibug68")
    res = LabelResult(out, list(frames), [], [], region=region)
    out.mkdir(parents=True, exist_ok=True)
    # <stem>_<frame:06d>, the names the window's landmark export writes and its import reads
    # (which takes the number before the first dot: no dots in the stem)
    name = re.sub(r"[^A-Za-z0-9_\-]+", "_", video.stem).strip("_") or "frame"
    digits = max(6, len(str(max(1, n_video - 1))))
    if cancel is not None and cancel():
        raise Cancelled()
    with VideoReader(video) as reader:
        if landmarks:
            items = autolandmark.landmark_frames(reader, frames)
        else:
            items = ((int(f), reader.read(int(f)), None) for f in frames)
        for k, (f, rgb, pts) in enumerate(items):
            stem = f"{name}_{int(f):0{digits}d}"
            ok, png = cv2.imencode(".png", cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR))
            if not ok:  # pragma: no cover - OpenCV always encodes a uint8 image
                raise StudioError("cannot encode the frame as PNG", out / f"{stem}.png")
            img_path = out / f"{stem}.png"
            write_bytes_atomic(img_path, png.tobytes())
            res.images.append(img_path)
            if landmarks:
                if pts is not None:
                    pts_path = out / f"{stem}.pts"
                    write_landmarks(pts_path, pts, template)
                    res.landmark_files.append(pts_path)
                    res.labelled.append(int(f))
                else:
                    res.no_face.append(int(f))
            if progress is not None:
                progress(n_video + k + 1, total[0])
            if cancel is not None and cancel() and k + 1 < len(frames):
                raise Cancelled()
    res.seconds = round(time.perf_counter() - t0, 3)
    record = {
        "format": LABEL_FORMAT,
        "version": 1,
        "video": str(video.resolve()),
        "video_sha256": file_sha256(video),
        "video_frames": n_video,
        "frames": res.frames,
        "labelled": res.labelled,
        "no_face": res.no_face,
        "images": [p.name for p in res.images],
        "region": None if region is None else [round(v, 2) for v in region],
        "picker": {"method": method, "seed": seed, "face_region": find_face},
        "landmarks": "dlib 68-point predictor" if landmarks else None,
        "licence": autolandmark.LICENCE_NOTE if landmarks else None,
        "seconds": res.seconds,
    }
    res.record = out / "label.json"
    write_json_atomic(res.record, record)
    return res
