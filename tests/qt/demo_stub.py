"""A small stand-in for ``studio.pipeline.demo.make_demo`` (same signature): the talking
astronaut clip, a few frames labelled with its exact landmarks, a model built from them.
No track (the tracking pipeline is not needed to test the window)."""

from __future__ import annotations

from pathlib import Path

STUB_FRAMES = 40
STUB_LABELLED = 6


def write_demo_clip(path: Path, n_frames: int = STUB_FRAMES):
    """Write the astronaut clip (H.264) to ``path``; returns the DemoClip (exact points)."""
    from studio.io.video import VideoWriter
    from studio.pipeline.demo import DEMO_SIZE, make_demo_clip

    clip = make_demo_clip(n_frames)
    path.parent.mkdir(parents=True, exist_ok=True)
    with VideoWriter(path, clip.fps, DEMO_SIZE, DEMO_SIZE, preset="ultrafast", crf=20) as w:
        for f in clip.frames:
            w.write(f)
    return clip


def make_stub_demo(directory, progress=None, force: bool = False) -> Path:
    from studio.core.builder import build_aam
    from studio.core.template import load_template
    from studio.document import Document, save_project
    from studio.io.model_file import save_model
    from studio.io.video import VideoReader
    from studio.pipeline.demo import suggest_demo_frames

    d = Path(directory)
    project = d / "demo.studio.json"
    if project.exists() and not force:
        return project
    if progress:
        progress(0, 3)
    video = d / "astronaut.mp4"
    clip = write_demo_clip(video)
    if progress:
        progress(1, 3)
    labelled = suggest_demo_frames(clip, STUB_LABELLED)
    template = load_template("ibug68")
    with VideoReader(video) as r:
        images = [r.read(i) for i in labelled]
    model = build_aam(images, [clip.points[i] for i in labelled], template, person="astronaut")
    model_path = save_model(d / "astronaut.model.npz", model)
    if progress:
        progress(2, 3)
    doc = Document(template)
    c = doc.add_clip(video, person="astronaut", fps=clip.fps, n_frames=len(clip.frames))
    doc.import_landmarks(c.id, {i: clip.points[i] for i in labelled})
    doc.add_model("astronaut", model_path, person="astronaut", loaded=model)
    doc.set_current(c.id, labelled[len(labelled) // 2])
    doc.set_current_model("astronaut")
    path = save_project(doc, project)
    if progress:
        progress(3, 3)
    return path
