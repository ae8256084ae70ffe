"""The fitter's stopping rule, per level (issue 12): a level stops at the first iteration
whose update (RMS over the points of the shape's change, in the level's pixels) is below
``tol``, and reports that last update's size.

The expected stopping iteration is found from the outside: fits with 1, 2, 3, ...
iterations and no tolerance give the shapes after each iteration, and their differences
are the updates (no use of the fitter's own bookkeeping). The level's image is the image
itself (the face is near the level's size, so ``level_image`` does not resize: level pixels
are image pixels).
"""

from __future__ import annotations

import numpy as np
import pytest

from studio.core.builder import build_aam
from studio.core.fitter import ProjectOutFitter
from studio.core.synthetic import make_training_set

SHAPE = (320, 320)
N_MAX = 25


@pytest.fixture(scope="module")
def one_level():
    images, shapes, _, face = make_training_set(20, seed=0, image_shape=SHAPE)
    model = build_aam(images, shapes, face.template, fit_sizes=(140.0,))
    test_images, test_shapes, _, _ = make_training_set(3, seed=11, image_shape=SHAPE, face=face)
    return model, test_images, test_shapes


def _start(shape, seed):
    rng = np.random.default_rng(seed)
    c = shape.mean(0)
    a = np.radians(4.0)
    rot = np.array([[np.cos(a), -np.sin(a)], [np.sin(a), np.cos(a)]])
    return (shape - c) @ rot.T * 1.04 + c + rng.normal(0, 1.0, 2) + [3.0, -2.0]


def _trajectory(fitter, image, start):
    """Shapes after 0, 1, ..., N_MAX iterations (tol 0: every iteration runs)."""
    out = [start]
    for k in range(1, N_MAX + 1):
        out.append(fitter.fit(image, start, n_iterations=k, tol=0.0, pose_iterations=0).points)
    return out


def _rms(d):
    return float(np.sqrt((d**2).sum(1).mean()))


def test_single_level_fits_in_image_pixels(one_level):
    model, images, shapes = one_level
    fitter = ProjectOutFitter(model, pose_iterations=0)
    assert len(fitter.levels) == 1
    # the face is close to the level's size: no resize, so level pixels are image pixels
    size = float((shapes[0].max(0) - shapes[0].min(0)).mean())
    assert 0.75 * size <= fitter.levels[0].face_size


@pytest.mark.parametrize("case", [0, 1, 2])
def test_a_level_stops_at_the_first_update_below_tol(one_level, case):
    model, images, shapes = one_level
    fitter = ProjectOutFitter(model, pose_iterations=0)
    start = _start(shapes[case], case)
    traj = _trajectory(fitter, images[case], start)
    updates = [_rms(b - a) for a, b in zip(traj, traj[1:])]
    # a tolerance between two updates of the converging run, so the rule is visible
    big = [u for u in updates if u > 0]
    assert len(big) >= 3 and big[0] > 10 * big[-1]
    for tol in (0.5 * (big[1] + big[2]), 0.3 * big[1] + 0.7 * big[2], big[2] * 1.0001):
        expect = next(k for k, u in enumerate(updates, 1) if u < tol)
        r = fitter.fit(images[case], start, n_iterations=N_MAX, tol=tol, pose_iterations=0)
        info = r.levels[-1]
        assert info.iterations == expect == r.iterations
        assert info.converged and r.converged
        np.testing.assert_allclose(r.points, traj[expect], atol=1e-9)
        # the reported update is the last one's size, in image pixels
        assert info.update_px == pytest.approx(updates[expect - 1], rel=1e-9, abs=1e-12)


def test_a_level_that_runs_out_of_iterations_has_not_converged(one_level):
    model, images, shapes = one_level
    fitter = ProjectOutFitter(model, pose_iterations=0)
    start = _start(shapes[0], 0)
    traj = _trajectory(fitter, images[0], start)[:4]
    r = fitter.fit(images[0], start, n_iterations=3, tol=1e-9, pose_iterations=0)
    assert r.iterations == 3 and not r.converged and not r.levels[-1].converged
    np.testing.assert_allclose(r.points, traj[3], atol=1e-9)
    assert r.levels[-1].update_px == pytest.approx(_rms(traj[3] - traj[2]), rel=1e-9)
