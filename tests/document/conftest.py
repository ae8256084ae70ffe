"""Shared fixtures for the document tests: a small template, a fake clock, a session."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from studio.core.template import Template, delaunay_template
from studio.document import Document, Track
from studio.document.events import values_equal

# a 7-point "face": two eyes, a nose, two mouth corners, chin, forehead
MEAN = np.array(
    [
        [30.0, 40.0],
        [70.0, 40.0],
        [50.0, 60.0],
        [35.0, 80.0],
        [65.0, 80.0],
        [50.0, 100.0],
        [50.0, 15.0],
    ]
)


class FakeClock:
    """Monotonic seconds under the test's control."""

    def __init__(self) -> None:
        self.t = 1000.0

    def __call__(self) -> float:
        return self.t

    def advance(self, seconds: float) -> None:
        self.t += seconds


@pytest.fixture
def template() -> Template:
    return delaunay_template(MEAN, name="seven")


@pytest.fixture
def clock() -> FakeClock:
    return FakeClock()


@pytest.fixture
def doc(template: Template, clock: FakeClock) -> Document:
    return Document(template, clock=clock)


class Recorder:
    """Collects events: ``rec.names()``, ``rec.of("landmarks_changed")``."""

    def __init__(self) -> None:
        self.events: list = []

    def __call__(self, event) -> None:
        self.events.append(event)

    def names(self) -> list[str]:
        return [e.name for e in self.events]

    def of(self, name: str) -> list[dict]:
        return [e.info for e in self.events if e.name == name]

    def clear(self) -> None:
        self.events.clear()


@pytest.fixture
def rec(doc: Document) -> Recorder:
    r = Recorder()
    doc.connect("*", r)
    return r


def make_track(n_frames: int, n_points: int, seed: int = 0, model: str = "m") -> Track:
    rng = np.random.default_rng(seed)
    points = MEAN[None, :n_points] + rng.normal(0, 2, (n_frames, n_points, 2))
    points[1] = np.nan  # a lost frame
    success = np.ones(n_frames, bool)
    success[1] = False
    return Track(
        points=points,
        success=success,
        residual=rng.random(n_frames),
        shape_params=rng.normal(0, 1, (n_frames, 4)),
        appearance_params=rng.normal(0, 1, (n_frames, 6)),
        pose=rng.normal(0, 1, (n_frames, 4)),
        model=model,
    )


def populate(doc: Document, root: Path) -> Document:
    """A session with two people, labelled frames (one partial), a model, a track and a
    non-default manipulation."""
    n = doc.n_points
    a = doc.add_clip(root / "videos" / "alice happy.mp4", "alice", 25.0, 10)
    b = doc.add_clip(root / "videos" / "bob.mp4", "bob", 30.0, 8)
    doc.set_landmarks(a.id, 0, MEAN + 1.0)
    partial = MEAN + 2.0
    partial[[2, 5]] = np.nan
    doc.set_landmarks(a.id, 7, partial)
    doc.set_landmarks(b.id, 3, MEAN - 1.5)
    doc.add_model("alice-aam", root / "models" / "alice.aam.json", "alice")
    doc.add_model("bob-aam", root / "models" / "bob.aam.json", "bob")
    doc.set_track(a.id, make_track(10, n, seed=1, model="alice-aam"))
    doc.set_manipulation(
        shape_gain=1.5,
        appearance_gain=0.25,
        pose_gain=0.0,
        limit_sd=2.5,
        joint_limit=True,
        transfer_target="bob-aam",
        transfer_mode="map",
        smoothing=(1.2, 0.05),
        delay_frames=3,
        ramp=(0.0, 2.0, 1.5),
    )
    doc.set_mode_offset("shape", 2, -1.25)
    doc.set_mode_gain("appearance", 1, 3.0)
    doc.set_current(a.id, 7)
    doc.set_current_model("alice-aam")
    doc.set_selection([1, 4])
    return doc


def session_state(doc: Document) -> dict:
    """Everything a session is (not its undo history), as comparable plain data."""
    return {
        "template": (doc.template.fingerprint(), doc.template.name),
        "clips": doc.clips,
        "landmarks": {c: dict(doc.landmarks[c]) for c in doc.clip_ids},
        "models": [(m.name, m.path, m.person) for m in doc.models.values()],
        "tracks": dict(doc.tracks),
        "manipulation": doc.manipulation,
    }


def view_state(doc: Document) -> tuple:
    return (doc.current_clip_id, doc.current_frame, doc.current_model, doc.selection)


def assert_same_session(a: Document, b: Document) -> None:
    sa, sb = session_state(a), session_state(b)
    for key in sa:
        assert values_equal(sa[key], sb[key]), key
