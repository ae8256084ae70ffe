"""The tracker runs with BLAS capped at one thread (and restores the count afterwards).

bench/bench_track_blas.py measured it: on two loaded cores a capped track took about 0.72x
the wall time. These tests pin that the cap is applied while :func:`track_video` and
:func:`track_video_to_csv` fit the frames, on every OpenBLAS library loaded, and lifted
after (also when the run fails).
"""

from __future__ import annotations

import pytest

from studio.core.threads import _openblas_controls, blas_threads
from studio.io.video import VideoWriter
from studio.pipeline import track as T
from tests.pipeline.live_helpers import FPS, H, W, talking_clip

N = 3
pytestmark = pytest.mark.blas_threads  # (sets its own counts; see tests/conftest.py)


@pytest.fixture(scope="module")
def clip(synthetic_set, tmp_path_factory):
    frames, pts = talking_clip(synthetic_set[3], N)
    path = tmp_path_factory.mktemp("track_blas") / "clip.mp4"
    with VideoWriter(path, FPS, W, H, preset="ultrafast", crf=0) as w:
        for f in frames:
            w.write(f)
    return path, pts


@pytest.fixture
def two_threads():
    """OpenBLAS set to 2 threads for the test (restored after), so a cap of 1 shows; every
    library the tracker uses loaded first (scipy's comes with scipy.special)."""
    import scipy.special  # noqa: F401

    controls = _openblas_controls()
    if not controls:
        pytest.skip("no OpenBLAS library loaded")
    before = [get() for get, _ in controls]
    for _, put in controls:
        put(2)
    yield len(controls)
    for (_, put), k in zip(controls, before):
        put(k)


def _during(seen):
    """A cancel callback (polled before every frame) that notes the BLAS thread counts."""
    return lambda: seen.append(blas_threads())  # None: go on


def test_track_video_caps_blas_while_it_fits(synthetic_model, clip, two_threads):
    path, pts = clip
    assert T.TRACK_BLAS_THREADS == 1
    assert blas_threads() == [2] * two_threads
    seen: list[list[int]] = []
    tr = T.track_video(path, synthetic_model, init_points=pts[0], cancel=_during(seen))
    assert tr.success.all() and len(seen) == N
    assert seen == [[1] * two_threads] * N
    assert blas_threads() == [2] * two_threads  # restored


def test_track_video_to_csv_too_and_the_count_comes_back_after_a_failure(
    synthetic_model, clip, two_threads, tmp_path
):
    path, pts = clip
    seen: list[list[int]] = []
    T.track_video_to_csv(
        path, synthetic_model, tmp_path / "t.csv", init_points=pts[0], cancel=_during(seen)
    )
    assert seen == [[1] * two_threads] * N

    def fail():
        raise RuntimeError("stop here")

    with pytest.raises(RuntimeError, match="stop here"):
        T.track_video(path, synthetic_model, init_points=pts[0], cancel=fail)
    assert blas_threads() == [2] * two_threads


def test_a_batch_cap_around_it_is_kept(synthetic_model, clip, two_threads):
    """Nested in another holder (the batch engine's track-set job caps too): still 1
    inside, and the outer holder's cap stays when the track ends."""
    from studio.core.threads import limit_blas_threads

    path, pts = clip
    with limit_blas_threads(1):
        T.track_video(path, synthetic_model, init_points=pts[0], stop=1)
        assert blas_threads() == [1] * two_threads
    assert blas_threads() == [2] * two_threads


def test_none_leaves_blas_as_it_is(synthetic_model, clip, two_threads, monkeypatch):
    """``TRACK_BLAS_THREADS = None``: the benchmark's comparison, no cap."""
    path, pts = clip
    monkeypatch.setattr(T, "TRACK_BLAS_THREADS", None)
    seen: list[list[int]] = []
    T.track_video(path, synthetic_model, init_points=pts[0], cancel=_during(seen))
    assert seen == [[2] * two_threads] * N
