"""plain_image: a frame of one RGB colour (the model-only render's plain background)."""

import numpy as np
import pytest

from studio.core.render_cpu import composite, plain_image


@pytest.mark.parametrize("h, w", [(1, 1), (3, 5), (720, 1280), (7, 1)])
def test_every_pixel_is_the_colour(h, w):
    out = plain_image(h, w, (10, 200, 255))
    assert out.shape == (h, w, 3) and out.dtype == np.uint8 and out.flags.c_contiguous
    assert (out[..., 0] == 10).all() and (out[..., 1] == 200).all() and (out[..., 2] == 255).all()


def test_each_call_is_a_new_writable_image():
    a = plain_image(4, 6, (1, 2, 3))
    b = plain_image(4, 6, (1, 2, 3))
    a[0, 0] = 0
    assert (b[0, 0] == [1, 2, 3]).all()


def test_composite_on_a_background_outside_the_face_is_the_colour():
    face = np.full((20, 30, 3), 0.5, np.float32)
    cov = np.zeros((20, 30), np.float32)
    cov[5:15, 10:20] = 1.0
    out = composite(None, face, cov, feather_px=0.0, background=(7, 8, 9))
    assert (out[0, 0] == [7, 8, 9]).all() and (out[19, 29] == [7, 8, 9]).all()
    assert (out[10, 15] != [7, 8, 9]).any()
