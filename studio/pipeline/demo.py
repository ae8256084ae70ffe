"""The bundled demo: a talking astronaut made by the studio itself.

Material: scikit-image's public-domain ``astronaut()`` photograph (Eileen Collins, NASA) and
its 68 landmarks (``resources/demo/astronaut.pts``). The studio's own synthetic expression
model (:mod:`studio.core.synthetic`) animates the face (speech-like mouth opening, smiles,
brow raises, blinks, small head movements); each frame is rendered with the CPU renderer,
so the exact landmarks of every frame are known. No third-party footage is involved.

``make_demo(directory)`` writes the clip, labels a few diverse frames, builds the model,
tracks the clip and saves a session (project file) that the studio opens with ``--demo``.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from studio.core.render_cpu import prepare_texture, render_composited
from studio.core.shape import apply_similarity, similarity_from_pose
from studio.core.synthetic import expression_modes
from studio.core.template import RESOURCES, Template, face_size, load_template

DEMO_FPS = 25
DEMO_SIZE = 384
DEMO_FRAMES = 150
CROP = (96, 0, 352, 256)  # x0, y0, x1, y1 of the astronaut photograph around the face


@dataclass
class DemoClip:
    frames: list[np.ndarray]  # (H, W, 3) uint8 RGB
    points: np.ndarray  # (n_frames, 68, 2) exact landmarks
    expression: np.ndarray  # (n_frames, n_modes) generating weights
    mode_names: tuple[str, ...]
    fps: int


def astronaut() -> tuple[np.ndarray, np.ndarray]:
    """The cropped, upscaled astronaut photograph (DEMO_SIZE square) and its landmarks."""
    import cv2
    import skimage.data

    from studio.io.landmarks import read_landmarks

    img = skimage.data.astronaut()
    pts = read_landmarks(RESOURCES / "demo" / "astronaut.pts")
    x0, y0, x1, y1 = CROP
    crop = img[y0:y1, x0:x1]
    f = DEMO_SIZE / (x1 - x0)
    big = cv2.resize(crop, (DEMO_SIZE, DEMO_SIZE), interpolation=cv2.INTER_CUBIC)
    pts = (pts - [x0, y0] + 0.5) * f - 0.5
    return big, pts


def expression_track(n_frames: int, fps: int, seed: int = 7) -> np.ndarray:
    """Speech-like expression weights (n_frames, n_modes): syllabic mouth opening at about
    4 Hz, slow smiles and brow raises, an occasional blink."""
    rng = np.random.default_rng(seed)
    t = np.arange(n_frames) / fps
    names = tuple(expression_modes())
    W = np.zeros((n_frames, len(names)))
    syll = np.clip(np.sin(2 * np.pi * 3.7 * t + 0.6 * np.sin(2 * np.pi * 0.45 * t)), 0, None)
    envelope = 0.55 + 0.45 * np.sin(2 * np.pi * 0.23 * t + 1.0)
    W[:, names.index("mouth_open")] = 0.9 * syll * envelope
    W[:, names.index("smile")] = 0.6 * np.clip(np.sin(2 * np.pi * 0.17 * t - 0.5), -0.3, None)
    W[:, names.index("brow_raise")] = (
        0.8 * np.clip(np.sin(2 * np.pi * 0.29 * t + 2.0), 0, None) ** 2
    )
    W[:, names.index("pucker")] = 0.4 * np.clip(np.sin(2 * np.pi * 0.41 * t + 0.3), 0, None) ** 3
    blink = np.zeros(n_frames)
    for start in rng.choice(
        np.arange(10, max(11, n_frames - 6)), size=max(1, n_frames // 60), replace=False
    ):
        blink[start : start + 4] = [0.5, 1.0, 1.0, 0.5][: len(blink[start : start + 4])]
    W[:, names.index("blink")] = blink
    return W


def make_demo_clip(
    n_frames: int = DEMO_FRAMES, fps: int = DEMO_FPS, template: Template | None = None
) -> DemoClip:
    """Render the animated astronaut clip with exact landmarks."""
    template = template or load_template("ibug68")
    photo, neutral = astronaut()
    modes = np.stack(list(expression_modes().values()))  # (k, 68, 2), face-size units
    W = expression_track(n_frames, fps)
    size = face_size(neutral)
    centre = neutral.mean(0)
    tex = prepare_texture(photo)
    t = np.arange(n_frames) / fps
    frames, points = [], []
    for i in range(n_frames):
        local = neutral - centre + size * np.tensordot(W[i], modes, 1)
        q = similarity_from_pose(
            1.0 + 0.03 * np.sin(2 * np.pi * 0.13 * t[i]),
            4.0 * np.sin(2 * np.pi * 0.21 * t[i]),
            centre[0] + 6.0 * np.sin(2 * np.pi * 0.11 * t[i]),
            centre[1] + 3.0 * np.sin(2 * np.pi * 0.19 * t[i] + 1.0),
        )
        pts = apply_similarity(q, local)
        frame = render_composited(tex, neutral, template.triangles, pts, photo, feather_px=3.0)
        frames.append(frame)
        points.append(pts)
    return DemoClip(frames, np.stack(points), W, tuple(expression_modes()), fps)


def suggest_demo_frames(clip: DemoClip, n: int) -> list[int]:
    """Diverse frames by farthest-point sampling in expression space."""
    X = clip.expression
    chosen = [int(np.argmin(np.abs(X).sum(1)))]
    d = np.linalg.norm(X - X[chosen[0]], axis=1)
    while len(chosen) < n:
        j = int(np.argmax(d))
        chosen.append(j)
        d = np.minimum(d, np.linalg.norm(X - X[j], axis=1))
    return sorted(chosen)


def default_demo_dir() -> Path:
    import os

    base = os.environ.get("XDG_CACHE_HOME") or str(Path.home() / ".cache")
    return Path(base) / "stimulus-studio" / "demo"


ProgressFn = Callable[[int, int], None]


DEMO_VERSION = 1
N_LABELLED = 12


def make_demo(
    directory: str | Path | None = None, progress: ProgressFn | None = None, force: bool = False
) -> Path:
    """Write the demo session into ``directory`` (default: the user cache) and return the
    project path. Reuses a complete earlier demo of the same version unless ``force``.

    The session holds: the clip ``astronaut.mp4``; ``N_LABELLED`` diverse frames labelled
    (with the clip's exact landmarks, as a careful labeller would have placed them); the
    astronaut's model built from those frames; a second identity's model (the studio's
    procedural synthetic face) as a transfer target; the clip tracked by the model; and an
    exaggeration (shape gain 1.4) ready to preview.
    """
    import json

    from studio.core.builder import build_aam
    from studio.core.synthetic import make_training_set
    from studio.document import Document
    from studio.document.project import load_project, save_project
    from studio.io.atomic import write_json_atomic
    from studio.io.model_file import load_model, save_model
    from studio.io.video import VideoReader, VideoWriter
    from studio.pipeline.track import track_to_document, track_video

    d = Path(directory) if directory is not None else default_demo_dir()
    project = d / "demo.studio.json"
    stamp = d / "demo-version.json"
    if not force and project.exists() and stamp.exists():
        try:
            if json.loads(stamp.read_text()).get("version") == DEMO_VERSION:
                load_project(project)  # still readable?
                return project
        except Exception:  # noqa: BLE001 - any problem: regenerate
            pass
    d.mkdir(parents=True, exist_ok=True)
    steps = 6

    def tick(i: int) -> None:
        if progress is not None:
            progress(i, steps)

    tick(0)
    template = load_template("ibug68")
    clip = make_demo_clip(template=template)
    video = d / "astronaut.mp4"
    with VideoWriter(video, fps=clip.fps, width=DEMO_SIZE, height=DEMO_SIZE) as w:
        for f in clip.frames:
            w.write(f)
    tick(1)

    labelled = suggest_demo_frames(clip, N_LABELLED)
    with VideoReader(video) as reader:
        images = [reader.read(i) for i in labelled]
    model = build_aam(
        images,
        [clip.points[i] for i in labelled],
        template,
        person="astronaut",
        names=[f"astronaut.mp4#{i}" for i in labelled],
    )
    model_path = save_model(d / "astronaut.model.npz", model)
    tick(2)

    imgs_b, shapes_b, _, face_b = make_training_set(20, seed=3, image_shape=(DEMO_SIZE, DEMO_SIZE))
    model_b = build_aam(imgs_b, shapes_b, template, person="synthetic")
    model_b_path = save_model(d / "synthetic.model.npz", model_b)
    tick(3)

    track = track_video(video, model, init_points=clip.points[0])
    tick(4)

    doc = Document(template, model_loader=load_model)
    c = doc.add_clip(video, person="astronaut", fps=clip.fps, n_frames=len(clip.frames))
    doc.import_landmarks(c.id, {i: clip.points[i] for i in labelled})
    doc.add_model("astronaut", model_path, person="astronaut", loaded=model)
    doc.add_model("synthetic", model_b_path, person="synthetic", loaded=model_b)
    doc.set_track(c.id, track_to_document(track, "astronaut"))
    doc.set_manipulation(shape_gain=1.4)
    doc.set_current(c.id, labelled[len(labelled) // 2])
    doc.set_current_model("astronaut")
    path = save_project(doc, project)
    write_json_atomic(stamp, {"version": DEMO_VERSION})
    tick(6)
    return path
