"""Track CSV and model files: random contents and frame rates survive a round trip."""

from __future__ import annotations

from fractions import Fraction

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from studio.io.model_file import load_model, save_model
from studio.pipeline.track import Track, read_track_csv, write_track_csv

rates = st.sampled_from(
    [Fraction(24000, 1001), Fraction(24), Fraction(25), Fraction(30000, 1001), Fraction(30)]
    + [Fraction(50), Fraction(60000, 1001), Fraction(60), Fraction(15, 2), Fraction(120)]
)


def _track(model, rng, n, fps, start):
    k, m = model.n_shape_modes, model.fit_levels[-1].appearance.n_modes
    sp = rng.normal(0, 2, (n, k))
    pose = np.column_stack(
        [
            rng.normal(0, 0.3, n),
            rng.normal(0, 0.3, n),
            rng.uniform(0, 1920, n),
            rng.uniform(0, 1080, n),
        ]
    )
    pts = np.stack([model.shape_instance(sp[i], pose[i]) for i in range(n)])
    success = rng.random(n) > 0.3
    res = rng.uniform(1e-4, 0.5, n)
    app = rng.normal(0, 1, (n, m))
    for i in np.flatnonzero(~success):
        pts[i], sp[i], pose[i], app[i] = np.nan, np.nan, np.nan, np.nan
        if rng.random() < 0.5:
            res[i] = np.nan  # nothing attempted
    idx = np.arange(n) + start
    return Track(
        points=pts,
        success=success,
        residual=res,
        shape_params=sp,
        pose=pose,
        appearance_params=app,
        timestamps=np.array([float(Fraction(int(i)) / fps) for i in idx]),
        fit_ms=rng.uniform(0.1, 40, n),
        frame_index=idx,
        meta={"video": "clip.mp4", "fps": float(fps), "truncated": False},
    )


@settings(max_examples=25)
@given(st.integers(0, 2**31 - 1), st.integers(1, 12), rates, st.integers(0, 100_000))
def test_track_csv_round_trip(synthetic_model, tmp_path_factory, seed, n, fps, start):
    model = synthetic_model
    track = _track(model, np.random.default_rng(seed), n, fps, start)
    path = write_track_csv(tmp_path_factory.mktemp("csv") / "t.csv", track, model)
    back = read_track_csv(path)
    np.testing.assert_array_equal(back.frame_index, track.frame_index)
    np.testing.assert_array_equal(back.success, track.success)
    np.testing.assert_allclose(back.timestamps, track.timestamps, rtol=0, atol=6e-7)
    np.testing.assert_allclose(back.points, track.points, atol=1e-4, equal_nan=True)
    np.testing.assert_allclose(back.pose, track.pose, atol=1e-4, equal_nan=True)
    np.testing.assert_allclose(back.shape_params, track.shape_params, atol=1e-5, equal_nan=True)
    np.testing.assert_allclose(back.residual, track.residual, atol=1e-6, equal_nan=True)
    assert back.meta["fps"] == pytest.approx(float(fps))
    # the file's timestamp column is frame / fps at the file's own rate
    rows = path.read_text().splitlines()[1:]
    assert [r.split(",")[1] for r in rows] == [
        f"{float(Fraction(int(i)) / fps):.6f}" for i in track.frame_index
    ]


json_values = st.recursive(
    st.none()
    | st.booleans()
    | st.integers(-(10**6), 10**6)
    | st.text(max_size=8)
    | st.floats(allow_nan=False, allow_infinity=False, width=64),
    lambda inner: (
        st.lists(inner, max_size=3) | st.dictionaries(st.text(max_size=6), inner, max_size=3)
    ),
    max_leaves=8,
)


@settings(max_examples=6)  # a save and a load: about a second each
@given(
    st.integers(0, 2**31 - 1),
    st.dictionaries(st.text(min_size=1, max_size=8), json_values, max_size=4),
)
def test_model_round_trip_with_random_contents(synthetic_model, tmp_path_factory, seed, meta):
    """Random (valid) variances, training parameters and metadata come back bit for bit."""
    import dataclasses

    m = synthetic_model
    rng = np.random.default_rng(seed)
    pca = dataclasses.replace(
        m.shape.pca, variances=np.sort(rng.uniform(0.1, 50, m.n_shape_modes))[::-1].copy()
    )
    shape = dataclasses.replace(m.shape, pca=pca)
    model = dataclasses.replace(
        m,
        shape=shape,
        training_shape_params=rng.normal(0, 1, m.training_shape_params.shape),
        training_poses=rng.normal(0, 10, m.training_poses.shape),
        meta={**m.meta, "extra": meta},
    )
    path = save_model(tmp_path_factory.mktemp("model") / "m.npz", model)
    back = load_model(path)
    assert np.array_equal(back.shape.pca.variances, model.shape.pca.variances)
    assert np.array_equal(back.shape.mean, model.shape.mean)
    assert np.array_equal(back.shape.components, model.shape.components)
    assert np.array_equal(back.training_shape_params, model.training_shape_params)
    assert np.array_equal(back.training_poses, model.training_poses)
    assert np.array_equal(back.appearance.mean, model.appearance.mean)
    assert back.meta["extra"] == meta
