"""The mouth strips' four profiles of one frame (the split, the upper teeth, the crown,
the interior) share one sampling of the canvas (studio.core.render_video.MouthStrips)."""

from __future__ import annotations

import cv2
import numpy as np

from studio.core import render_video as rv


def test_one_frames_profiles_share_their_samples_and_give_the_same_strips(
    synthetic_model, monkeypatch
):
    model = synthetic_model
    mesh = rv.RingMesh(model)
    strips = mesh.strips
    assert strips is not None
    rng = np.random.default_rng(8)
    src = model.base.base_points * 3.0 + [40.0, 30.0]
    # an open mouth: the lower inner lip moved down, teeth-like rows and a dark cavity
    dst = src.copy()
    dst[strips.lower] += [0.0, 12.0]
    src[strips.lower] += [0.0, 9.0]
    h, w = 520, 480
    canvas = np.clip(rng.normal(120, 30, (h, w, 3)), 0, 255).astype(np.uint8)
    up, low = src[strips.upper].mean(0), src[strips.lower].mean(0)
    y0, y1 = int(up[1]), int(low[1])
    canvas[y0 : y0 + (y1 - y0) // 3, int(up[0]) - 20 : int(up[0]) + 20] = 235
    canvas[y0 + (y1 - y0) // 3 : y1, int(up[0]) - 20 : int(up[0]) + 20] = 25
    calls = []
    real = cv2.remap

    def remap(*a, **k):
        calls.append(1)
        return real(*a, **k)

    monkeypatch.setattr(cv2, "remap", remap)
    shared = strips.vertices(src, dst, mesh.base_points, canvas)
    n_shared = len(calls)
    alone = strips._vertices(src, dst, mesh.base_points, canvas)  # no sharing
    n_alone = len(calls) - n_shared
    # the profiles (split, upper teeth, crown, interior: 4 alone) share one sampling; the
    # crown's row is its own (along the mouth at 1 px), once either way
    assert n_shared == 2 and n_alone == 5
    for a, b in zip(shared, alone):
        np.testing.assert_array_equal(a, b)
    assert strips._memo is None and not strips._memo_on  # nothing kept past the frame
    # and a later frame with the same arrays changed in place reads the new pixels
    before = strips.split(canvas, src)
    canvas[y0:y1] = 255 - canvas[y0:y1]
    assert not np.array_equal(strips.split(canvas, src), before)
