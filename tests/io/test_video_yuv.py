"""studio.io.video's yuv 4:2:0 API (the export's passthrough): boxes convert exactly as
whole frames do, the matrix is the one the file's tags name, the writer takes planes as
they are, and a splice leaves every byte outside the changed pixels alone."""

from __future__ import annotations

from pathlib import Path

import av
import numpy as np
import pytest
from av.video.reformatter import ColorRange

from studio.io.synthvideo import synth_frame
from studio.io.video import (
    SPLICE_MARGIN,
    VideoColour,
    VideoReader,
    VideoWriter,
    Yuv420,
    rgb_to_yuv420,
    splice_rgb,
    yuv420_to_rgb,
    yuv_colour_of,
)

BT709 = VideoColour("bt709", 1, 1)


def _random_yuv(rng, w, h, colour=None) -> Yuv420:
    colour = VideoColour() if colour is None else colour
    c = ((h + 1) // 2, (w + 1) // 2)
    return Yuv420(
        rng.integers(16, 236, (h, w), dtype=np.uint8),
        rng.integers(16, 241, c, dtype=np.uint8),
        rng.integers(16, 241, c, dtype=np.uint8),
        colour,
    )


def _textured(w, h, seed=0) -> np.ndarray:
    """A camera-like RGB frame: the synthetic frame plus pixel noise (fine chroma detail)."""
    rng = np.random.default_rng(seed)
    img = synth_frame(seed, max(w, 56), max(h, 24))[:h, :w].astype(np.int16)
    return np.clip(img + rng.integers(-40, 41, img.shape), 0, 255).astype(np.uint8)


def _lossless(path, frames, colour=None):
    with VideoWriter(path, 25, frames[0].shape[1], frames[0].shape[0], crf=0, colour=colour) as w:
        for f in frames:
            w.write(f)
    return path


# ------------------------------------------------------------------ the matrix of the tags
@pytest.mark.parametrize(
    ("space", "rng", "expected"),
    [
        (2, 0, "bt601"),  # untagged: swscale's (and so the reader's) BT.601
        (6, 1, "bt601"),
        (5, 1, "bt601"),
        (1, 1, "bt709"),
        (1, 0, "bt709"),
        (1, 2, None),  # full range: the RGB path
        (9, 1, None),  # BT.2020
    ],
)
def test_the_matrix_is_the_one_the_frame_is_tagged_with(space, rng, expected):
    f = av.VideoFrame(64, 48, "yuv420p")
    f.colorspace, f.color_range = space, rng
    c = yuv_colour_of(f)
    assert (c.matrix if c else None) == expected


def test_other_pixel_formats_and_odd_heights_take_the_rgb_path():
    assert yuv_colour_of(av.VideoFrame(64, 48, "yuv422p")) is None
    assert yuv_colour_of(av.VideoFrame(64, 48, "yuvj420p")) is None
    assert yuv_colour_of(av.VideoFrame(64, 47, "yuv420p")) is None
    assert yuv_colour_of(av.VideoFrame(63, 48, "yuv420p")) is not None


@pytest.mark.parametrize("colour", [VideoColour(), BT709], ids=["bt601", "bt709"])
def test_the_conversion_is_the_matrix_of_the_standard(colour):
    """An independent computation: R, G, B from the limited-range YCbCr equations of
    BT.601 / BT.709. swscale's fast fixed-point path is within 3 levels of them (0.8 on
    average); the other matrix is more than 10 away."""
    rng = np.random.default_rng(3)
    yuv = _random_yuv(rng, 64, 48, colour)
    up = lambda p: np.repeat(np.repeat(p, 2, 0), 2, 1)[:48, :64]  # noqa: E731
    y = (yuv.y.astype(float) - 16) * 255 / 219
    cb = (up(yuv.u).astype(float) - 128) * 255 / 224
    cr = (up(yuv.v).astype(float) - 128) * 255 / 224

    def standard(matrix):
        kr, kb = (0.299, 0.114) if matrix == "bt601" else (0.2126, 0.0722)
        r = y + 2 * (1 - kr) * cr
        b = y + 2 * (1 - kb) * cb
        g = (y - kr * r - kb * b) / (1 - kr - kb)
        return np.clip(np.round(np.stack([r, g, b], -1)), 0, 255)

    got = yuv420_to_rgb(yuv).astype(float)
    err = np.abs(got - standard(colour.matrix))
    assert err.max() <= 3.0 and err.mean() < 1.0
    other = "bt709" if colour.matrix == "bt601" else "bt601"
    assert np.abs(got - standard(other)).max() > 10.0


# ------------------------------------------------------------------ boxes = whole frames
@pytest.mark.parametrize(("w", "h"), [(160, 120), (161, 120), (97, 66)])
def test_a_box_converts_exactly_as_the_reader_converts_the_whole_frame(tmp_path, w, h):
    rgb = [_textured(w, h, s) for s in range(2)]
    path = _lossless(tmp_path / "c.mp4", rgb, BT709)
    with VideoReader(path) as r:
        assert r.yuv_colour == BT709
        whole = [img for _, _, img in r.frames()]
        planes = [img for _, _, img in r.frames(yuv=True)]
    boxes = [
        (0, 0, w, h),
        (13, 7, 61, 45),  # odd corners, odd sizes
        (10, 10, 11, 11),  # one pixel
        (w - 17, h - 9, w, h),  # the bottom right corner
        (0, 31, 40, h),  # the left edge to the bottom
        (-5, -5, 20, 20),  # clipped
    ]
    for rgb_whole, yuv in zip(whole, planes, strict=True):
        assert isinstance(yuv, Yuv420) and yuv.colour == BT709
        for box in boxes:
            x0, y0, x1, y1 = max(box[0], 0), max(box[1], 0), box[2], box[3]
            np.testing.assert_array_equal(yuv420_to_rgb(yuv, box), rgb_whole[y0:y1, x0:x1])
        # into a frame-sized buffer: only the box is written
        buf = np.full((h, w, 3), 7, np.uint8)
        yuv420_to_rgb(yuv, (13, 7, 61, 45), out=buf)
        np.testing.assert_array_equal(buf[7:45, 13:61], rgb_whole[7:45, 13:61])
        assert (buf[:7] == 7).all() and (buf[45:] == 7).all() and (buf[:, :13] == 7).all()


def _whole_frame_rgb(yuv: Yuv420) -> np.ndarray:
    """What a decoder's frame gives: PyAV's own conversion of the whole frame."""
    f = av.VideoFrame(yuv.width, yuv.height, "yuv420p")
    for p, a in zip(f.planes, (yuv.y, yuv.u, yuv.v), strict=True):
        np.frombuffer(p, np.uint8).reshape(-1, p.line_size)[: a.shape[0], : a.shape[1]] = a
    f.colorspace, f.color_range = yuv.colour.colorspace, 1
    return f.to_ndarray(format="rgb24")


@pytest.mark.parametrize(("w", "h"), [(101, 78), (100, 78), (7, 6)])
def test_boxes_of_odd_widths_convert_as_the_whole_frame(w, h):
    rng = np.random.default_rng(w)
    yuv = _random_yuv(rng, w, h, BT709)
    whole = _whole_frame_rgb(yuv)
    for _ in range(40):
        x0, x1 = np.sort(rng.integers(0, w + 1, 2))
        y0, y1 = np.sort(rng.integers(0, h + 1, 2))
        np.testing.assert_array_equal(yuv420_to_rgb(yuv, (x0, y0, x1, y1)), whole[y0:y1, x0:x1])


@pytest.mark.parametrize(("w", "h"), [(64, 48), (65, 48), (33, 20)])
@pytest.mark.parametrize("colour", [VideoColour(), BT709], ids=["bt601", "bt709"])
def test_rgb_to_yuv420_is_what_the_writer_encodes(tmp_path, w, h, colour):
    """crf 0 is lossless: the decoded planes are the writer's conversion."""
    rgb = _textured(w, h, 5)
    path = _lossless(tmp_path / "w.mp4", [rgb], colour)
    with VideoReader(path) as r:
        ((_, _, yuv),) = list(r.frames(yuv=True))
    y, u, v = rgb_to_yuv420(rgb, colour)
    np.testing.assert_array_equal(y, yuv.y[:, :w])  # an odd width is padded in the file
    np.testing.assert_array_equal(u, yuv.u)
    np.testing.assert_array_equal(v, yuv.v)


@pytest.mark.parametrize(("w", "h"), [(64, 48), (65, 48), (64, 49), (33, 21)])
def test_the_writer_reuses_its_input_frame_without_leaking_a_frame_into_the_next(tmp_path, w, h):
    """The writer converts RGB into one reused RGBA frame: each decoded frame (crf 0) is
    swscale's rgb24 conversion of its own image, padded by repeating the last column and
    row (np.pad, independently), whatever came before; a strided view converts as its copy."""
    rng = np.random.default_rng(21)
    wide = rng.integers(0, 256, (h, w + 5, 3), dtype=np.uint8)
    images = [
        _textured(w, h, 1),
        np.zeros((h, w, 3), np.uint8),  # a flat frame after a textured one
        wide[:, 2 : 2 + w],  # a view with a row stride
        _textured(w, h, 2)[:, ::-1],  # a view with a negative column stride
        np.full((h, w, 3), 255, np.uint8),
    ]
    path = _lossless(tmp_path / "s.mkv", images)
    with VideoReader(path) as r:
        back = [yuv for _, _, yuv in r.frames(yuv=True)]
    assert len(back) == len(images)
    for img, yuv in zip(images, back, strict=True):
        padded = np.pad(img, ((0, h % 2), (0, w % 2), (0, 0)), mode="edge")
        ref = av.VideoFrame.from_ndarray(np.ascontiguousarray(padded), format="rgb24").reformat(
            format="yuv420p", dst_colorspace=VideoColour().sws, dst_color_range=ColorRange.MPEG
        )
        for k, plane in enumerate((yuv.y, yuv.u, yuv.v)):
            ph, pw = plane.shape
            want = np.frombuffer(ref.planes[k], np.uint8).reshape(-1, ref.planes[k].line_size)
            np.testing.assert_array_equal(plane, want[:ph, :pw])


@pytest.mark.parametrize(("w", "h"), [(64, 48), (66, 50), (1920, 1080)])
@pytest.mark.parametrize("colour", [VideoColour(), BT709], ids=["bt601", "bt709"])
def test_rgba_input_converts_as_rgb24(w, h, colour):
    """The writer and rgb_to_yuv420 hand swscale rgba (faster): the planes are those of
    swscale's plain rgb24 input."""
    rgb = _textured(w, h, 11)
    f = av.VideoFrame.from_ndarray(rgb, format="rgb24").reformat(
        format="yuv420p", dst_colorspace=colour.sws, dst_color_range=ColorRange.MPEG
    )
    y, u, v = rgb_to_yuv420(rgb, colour)
    for k, plane in enumerate((y, u, v)):
        ph, pw = plane.shape
        ref = np.frombuffer(f.planes[k], np.uint8).reshape(-1, f.planes[k].line_size)
        np.testing.assert_array_equal(plane, ref[:ph, :pw])


# ------------------------------------------------------------------ the writer
@pytest.mark.parametrize(("w", "h"), [(64, 48), (65, 48)])
def test_the_writer_takes_planes_as_they_are(tmp_path, w, h):
    rng = np.random.default_rng(8)
    frames = [_random_yuv(rng, w, h, BT709) for _ in range(3)]
    path = tmp_path / "p.mp4"
    with VideoWriter(path, 25, w, h, crf=0, colour=BT709) as wr:
        for f in frames:
            wr.write(f)
    with av.open(str(path)) as c:
        cc = c.streams.video[0].codec_context
        assert (cc.colorspace, cc.color_range, cc.color_primaries, cc.color_trc) == (1, 1, 1, 1)
    with VideoReader(path) as r:
        assert r.width == w + w % 2  # an odd width is padded, as RGB frames are
        back = [img for _, _, img in r.frames(yuv=True)]
    for a, b in zip(frames, back, strict=True):
        np.testing.assert_array_equal(b.y[:, :w], a.y)
        np.testing.assert_array_equal(b.u, a.u)
        np.testing.assert_array_equal(b.v, a.v)
        if w % 2:
            np.testing.assert_array_equal(b.y[:, w], a.y[:, w - 1])


def test_the_writer_refuses_planes_of_another_matrix_or_size(tmp_path):
    rng = np.random.default_rng(0)
    with VideoWriter(tmp_path / "x.mp4", 25, 64, 48, crf=0) as wr:
        with pytest.raises(ValueError, match="bt709"):
            wr.write(_random_yuv(rng, 64, 48, BT709))
        with pytest.raises(ValueError, match="64x48"):
            wr.write(_random_yuv(rng, 66, 48))
        wr.write(_random_yuv(rng, 64, 48))


def test_frames_yuv_needs_a_passthrough_colour(tmp_path):
    path = _lossless(tmp_path / "c.mp4", [_textured(64, 48)])
    with VideoReader(path) as r:
        r.yuv_colour = None  # as for a full-range or 10-bit file
        with pytest.raises(ValueError, match="yuv420p"):
            r.frames(yuv=True)


# ------------------------------------------------------------------ the splice
def _blob(h, w, cx, cy, rx, ry):
    yy, xx = np.mgrid[0:h, 0:w]
    return ((xx - cx) / rx) ** 2 + ((yy - cy) / ry) ** 2 <= 1.0


@pytest.mark.parametrize(
    ("w", "h", "blob"),
    [
        (120, 90, (60, 45, 20, 15)),  # inside
        (120, 90, (3, 40, 12, 18)),  # touching the left edge
        (121, 90, (114, 84, 10, 9)),  # the bottom right corner of an odd width
        (121, 90, (57.5, 44.5, 7.3, 5.1)),  # odd extents
    ],
)
@pytest.mark.parametrize("colour", [VideoColour(), BT709], ids=["bt601", "bt709"])
def test_the_splice_writes_only_the_changed_pixels(w, h, blob, colour):
    rng = np.random.default_rng(11)
    src = _random_yuv(rng, w, h, colour)
    changed_full = _blob(h, w, *blob)
    ys, xs = np.nonzero(changed_full)
    # the box: the changed pixels plus the margin, its corner even, clipped to the frame
    x0 = max(0, xs.min() - SPLICE_MARGIN) // 2 * 2
    y0 = max(0, ys.min() - SPLICE_MARGIN) // 2 * 2
    x1 = min(w, xs.max() + 1 + SPLICE_MARGIN)
    y1 = min(h, ys.max() + 1 + SPLICE_MARGIN)
    canvas = yuv420_to_rgb(src)
    new = canvas.copy()
    new[changed_full] = rng.integers(0, 256, (len(xs), 3), dtype=np.uint8)
    out = src.copy()
    splice_rgb(out, new[y0:y1, x0:x1], (x0, y0), changed_full[y0:y1, x0:x1])
    # outside: the input bytes exactly
    np.testing.assert_array_equal(out.y[~changed_full], src.y[~changed_full])
    m = np.pad(changed_full, ((0, h % 2), (0, w % 2)))
    blocks = m.reshape(m.shape[0] // 2, 2, m.shape[1] // 2, 2).any(axis=(1, 3))
    for a, b in ((out.u, src.u), (out.v, src.v)):
        np.testing.assert_array_equal(a[~blocks], b[~blocks])
    # inside: the whole frame's conversion (as the writer would make it) exactly
    wy, wu, wv = rgb_to_yuv420(new, colour)
    np.testing.assert_array_equal(out.y[changed_full], wy[changed_full])
    np.testing.assert_array_equal(out.u[blocks], wu[blocks])
    np.testing.assert_array_equal(out.v[blocks], wv[blocks])
    assert blocks.sum() > 10 and (out.u != src.u).any()  # the check can fail


def test_the_splice_checks_its_box():
    rng = np.random.default_rng(0)
    yuv = _random_yuv(rng, 64, 48)
    rgb = np.zeros((10, 10, 3), np.uint8)
    ch = np.ones((10, 10), bool)
    with pytest.raises(ValueError, match="even"):
        splice_rgb(yuv, rgb, (3, 2), ch)
    with pytest.raises(ValueError, match="not inside"):
        splice_rgb(yuv, rgb, (60, 2), ch)
    before = yuv.copy()
    splice_rgb(yuv, rgb, (2, 2), np.zeros((10, 10), bool))
    np.testing.assert_array_equal(yuv.y, before.y)


# ------------------------------------------------------------------ the shared clips
REAL_VIDEO = Path(__file__).resolve().parents[3] / "shared" / "data" / "video"


@pytest.mark.realdata
@pytest.mark.skipif(not REAL_VIDEO.is_dir(), reason="../shared/data/video is absent")
@pytest.mark.parametrize(("clip", "matrix"), [("speaker-e", "bt601"), ("speaker-f", "bt709")])
def test_the_shared_clips_tags_and_boxes(clip, matrix):
    """speaker-e is untagged (read as BT.601), speaker-f tagged BT.709: a face-sized box at
    odd coordinates converts as the reader's whole frame does."""
    with VideoReader(REAL_VIDEO / f"{clip}.mp4") as r:
        assert r.yuv_colour is not None and r.yuv_colour.matrix == matrix
        rgb = next(r.frames(stop=1))[2]
        yuv = next(r.frames(stop=1, yuv=True))[2]
    h, w = rgb.shape[:2]
    box = (w // 3 + 1, h // 5 + 1, 2 * w // 3 + 1, 4 * h // 5 - 1)
    x0, y0, x1, y1 = box
    np.testing.assert_array_equal(yuv420_to_rgb(yuv, box), rgb[y0:y1, x0:x1])


# ------------------------------------------------------------------ RGBA and strided input
@pytest.mark.parametrize(("w", "h"), [(64, 48), (65, 47), (33, 20)])
@pytest.mark.parametrize("colour", [VideoColour(), BT709], ids=["bt601", "bt709"])
def test_rgba_and_strided_views_give_the_planes_of_the_rgb(w, h, colour):
    """rgb_to_yuv420 takes the GL readback's RGBA as it is (its fourth channel, here
    random, ignored) and views with a row stride: the planes of the plain RGB array."""
    rng = np.random.default_rng(3)
    rgb = _textured(w, h, 4)
    rgba = np.concatenate([rgb, rng.integers(0, 256, (h, w, 1), dtype=np.uint8)], axis=2)
    big = np.zeros((h + 6, w + 10, 3), np.uint8)
    big[3 : 3 + h, 5 : 5 + w] = rgb
    want = rgb_to_yuv420(rgb.copy(), colour)
    for img in (rgba, big[3 : 3 + h, 5 : 5 + w], rgba[:, :, :]):
        got = rgb_to_yuv420(img, colour)
        for a, b in zip(got, want, strict=True):
            np.testing.assert_array_equal(a, b)
    # and the writer's own rgb24 conversion, independently of rgb_to_yuv420
    f = av.VideoFrame.from_ndarray(
        np.pad(rgb, ((0, h % 2), (0, w % 2), (0, 0)), mode="edge"), format="rgb24"
    ).reformat(format="yuv420p", dst_colorspace=colour.sws, dst_color_range=ColorRange.MPEG)
    for k, plane in enumerate(rgb_to_yuv420(rgba, colour)):
        ph, pw = plane.shape
        ref = np.frombuffer(f.planes[k], np.uint8).reshape(-1, f.planes[k].line_size)
        np.testing.assert_array_equal(plane, ref[:ph, :pw])


def test_rgb_to_yuv420_refuses_other_layouts():
    with pytest.raises(ValueError, match="uint8"):
        rgb_to_yuv420(np.zeros((8, 8, 2), np.uint8))
    with pytest.raises(ValueError, match="uint8"):
        rgb_to_yuv420(np.zeros((8, 8, 3), np.float32))


@pytest.mark.parametrize(("w", "h"), [(120, 90), (121, 91)])
def test_an_rgba_splice_is_the_rgb_splice(w, h):
    """The splice of an RGBA box (random fourth channel) writes the bytes the RGB box's
    splice writes, and its chroma mask is each 2x2 block's any (computed here by numpy)."""
    rng = np.random.default_rng(5)
    src = _random_yuv(rng, w, h, BT709)
    changed = _blob(h, w, 0.55 * w, 0.5 * h, 0.3 * w, 0.25 * h)
    changed[0, :7] = True  # a row of odd length at the top edge
    changed[h - 1, w - 3 :] = True  # and at the bottom right corner
    new = yuv420_to_rgb(src)
    new[changed] = rng.integers(0, 256, (int(changed.sum()), 3), dtype=np.uint8)
    rgba = np.concatenate([new, rng.integers(0, 256, (h, w, 1), dtype=np.uint8)], axis=2)
    a, b = src.copy(), src.copy()
    splice_rgb(a, new, (0, 0), changed)
    splice_rgb(b, rgba, (0, 0), changed)
    for p, q in ((a.y, b.y), (a.u, b.u), (a.v, b.v)):
        np.testing.assert_array_equal(p, q)
    # the expected planes from numpy alone: luma where changed, chroma where any of the
    # block is, the source elsewhere
    wy, wu, wv = rgb_to_yuv420(new, BT709)
    m = np.pad(changed, ((0, h % 2), (0, w % 2)))
    blocks = m.reshape(m.shape[0] // 2, 2, m.shape[1] // 2, 2).any(axis=(1, 3))
    np.testing.assert_array_equal(a.y, np.where(changed, wy, src.y))
    np.testing.assert_array_equal(a.u, np.where(blocks, wu, src.u))
    np.testing.assert_array_equal(a.v, np.where(blocks, wv, src.v))
    assert blocks[0, 3] and blocks[-1, -1] and not blocks[0, 4]  # the edges are in the test


@pytest.mark.parametrize("colour", [VideoColour(), BT709], ids=["bt601", "bt709"])
def test_hd_boxes_convert_as_the_whole_frames_rgb24(colour):
    """yuv420_to_rgb has swscale write rgba (faster) and drops the fourth channel: on a
    random 1080p frame (swscale's SIMD widths) its boxes, returned and written into a
    buffer, are PyAV's rgb24 conversion of the whole frame."""
    rng = np.random.default_rng(21)
    # every value, the out-of-range ones a decoder may give too
    y, u, v = (rng.integers(0, 256, s, dtype=np.uint8) for s in ((1080, 1920), *[(540, 960)] * 2))
    yuv = Yuv420(y, u, v, colour)
    whole = _whole_frame_rgb(yuv)
    buf = np.zeros((1080, 1920, 3), np.uint8)
    for x0, y0, x1, y1 in ((611, 203, 1293, 1001), (0, 0, 1920, 1080), (1400, 900, 1920, 1080)):
        np.testing.assert_array_equal(yuv420_to_rgb(yuv, (x0, y0, x1, y1)), whole[y0:y1, x0:x1])
        yuv420_to_rgb(yuv, (x0, y0, x1, y1), out=buf)
        np.testing.assert_array_equal(buf[y0:y1, x0:x1], whole[y0:y1, x0:x1])
