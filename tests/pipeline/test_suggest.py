"""Frame suggestions: spread over appearance, never the labelled ones, deterministic."""

from __future__ import annotations

import numpy as np
import pytest

from studio.pipeline.suggest import (
    frame_features,
    reduce_features,
    suggest_clip_frames,
    suggest_frames,
)


def clustered(n_clusters=4, per=30, dim=64, spread=0.05, seed=0):
    """Rows in well separated clusters; returns (X, cluster of each row)."""
    rng = np.random.default_rng(seed)
    centres = rng.normal(size=(n_clusters, dim)) * 3.0
    label = np.repeat(np.arange(n_clusters), per)
    rng.shuffle(label)
    X = centres[label] + spread * rng.normal(size=(len(label), dim))
    return X, label


@pytest.mark.parametrize("method", ["kmeans", "farthest"])
def test_one_suggestion_per_uncovered_cluster(method):
    X, label = clustered()
    labelled = np.flatnonzero(label == 0)[:2]  # cluster 0 is covered already
    rows = suggest_frames(X, 3, labelled, method=method)
    assert len(rows) == 3
    assert sorted(label[rows].tolist()) == [1, 2, 3]
    assert not set(rows.tolist()) & set(labelled.tolist())
    assert np.all(np.diff(rows) > 0)


def test_kmeans_picks_representative_frames_and_is_deterministic():
    X, label = clustered(n_clusters=3, per=40)
    assert sorted(label[suggest_frames(X, 3, seed=5)].tolist()) == [0, 1, 2]
    rows = suggest_frames(X, 3, seed=5, reduce=False)  # exact in the original space
    assert sorted(label[rows].tolist()) == [0, 1, 2]
    for r in rows:  # the frame nearest its cluster's mean
        members = np.flatnonzero(label == label[r])
        mean = X[members].mean(0)
        d = ((X[members] - mean) ** 2).sum(1)
        assert r == members[np.argmin(d)]
    assert np.array_equal(rows, suggest_frames(X, 3, seed=5, reduce=False))


def test_more_suggestions_than_frames_and_all_alike():
    X = np.ones((5, 10))
    rows = suggest_frames(X, 10, labelled=[0])
    assert sorted(rows.tolist()) == [1, 2, 3, 4]
    assert len(suggest_frames(X, 3, labelled=range(5))) == 0


def test_reduce_features_keeps_the_leading_variance():
    rng = np.random.default_rng(1)
    basis = np.linalg.qr(rng.normal(size=(50, 50)))[0][:2]
    w = rng.normal(size=(100, 2)) * [10.0, 3.0]
    Z = reduce_features(w @ basis + 1e-6 * rng.normal(size=(100, 50)), variance=0.99)
    assert Z.shape == (100, 2)
    assert np.allclose(np.abs(Z[:, 0]).std(), np.abs(w[:, 0] - w[:, 0].mean()).std(), rtol=0.2)


@pytest.fixture(scope="module")
def three_look_video(tmp_path_factory):
    """30 frames in three runs of distinct patterns (0-9 dark bar left, 10-19 right,
    20-29 a bright disc), so the three looks are three clusters."""
    import cv2

    from studio.io.video import VideoWriter

    path = tmp_path_factory.mktemp("suggest") / "looks.mp4"
    with VideoWriter(path, 25, 64, 48, preset="ultrafast") as w:
        for i in range(30):
            img = np.full((48, 64, 3), 128, np.uint8)
            jitter = i % 3
            if i < 10:
                img[:, 5 + jitter : 20 + jitter] = 20
            elif i < 20:
                img[:, 40 + jitter : 55 + jitter] = 20
            else:
                cv2.circle(img, (32, 24), 12 + jitter, (250, 250, 250), -1)
            w.write(img)
    return path


def test_frame_features_spacing_and_include(three_look_video):
    idx, X = frame_features(three_look_video, max_frames=10, size=16, include=[7])
    assert idx.tolist() == [0, 3, 6, 7, 9, 12, 15, 18, 21, 24, 27]
    assert X.shape == (11, 256)
    assert np.allclose(X.mean(1), 0, atol=1e-4) and np.allclose(X.std(1), 1, atol=1e-3)


def test_suggest_clip_frames_covers_the_looks(three_look_video):
    seen = []
    frames = suggest_clip_frames(
        three_look_video, 2, labelled_frames=[4], progress=lambda d, t: seen.append((d, t))
    )
    assert len(frames) == 2 and 4 not in frames
    assert sorted(f // 10 for f in frames) == [1, 2]  # the two looks not labelled yet
    assert seen and seen[-1][0] == seen[-1][1]


def test_cancel_stops_reading(three_look_video):
    from studio.errors import Cancelled

    with pytest.raises(Cancelled):
        frame_features(three_look_video, cancel=lambda: True)
