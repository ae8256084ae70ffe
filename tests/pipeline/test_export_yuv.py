"""The export's yuv passthrough (issue 8, point 6): the decoded 4:2:0 planes go to the
encoder, only the face's box goes through RGB.

Outside the pixels the compositor changes, the output planes are the input planes byte for
byte; inside, they are the RGB path's frame converted by the writer's own conversion; the
compositor's region holds everything it reads and writes; odd box corners, faces over the
frame's border, odd frame widths and lost frames; the model-only face and a background
video take the RGB path; a BT.709 source comes out tagged and converted as BT.709.
"""

from __future__ import annotations

import json

import av
import numpy as np
import pytest

from studio.core.synthetic import SyntheticFace
from studio.io.model_file import load_model
from studio.io.video import (
    VideoColour,
    VideoReader,
    VideoWriter,
    Yuv420,
    rgb_to_yuv420,
    yuv420_to_rgb,
)
from studio.pipeline import export as E
from studio.render.compositor import ComposeOptions, Compositor
from tests.pipeline.export_inputs import save_person, talking_video

W, H, N, FPS = 192, 160, 8, 25
LOST = 3
BT709 = VideoColour("bt709", 1, 1)


@pytest.fixture(scope="module")
def data(tmp_path_factory):
    d = tmp_path_factory.mktemp("export_yuv")
    face = SyntheticFace.create(0)
    save_person(d / "A.npz", face, n_images=12, seed=1, shape_modes=5, appearance_modes=8)
    rng = np.random.default_rng(7)
    # fine chroma detail over face and background (a round trip through RGB shows on it)
    pattern = np.kron(rng.choice([-1.0, 1.0], (H // 2, W // 2)), np.ones((2, 2)))
    pts = talking_video(
        d / "src.mp4",
        face,
        N,
        (W, H),
        FPS,
        amplitude=0.3,
        step=0.6,
        scale=80.0,
        n_modes=5,
        rotation=3.0,
        sway=4.0,
        lift=6.0,
        pattern=pattern,
    )
    pts[LOST] = np.nan
    np.save(d / "src.npy", pts)
    return d


def _model(d):
    return load_model(d / "A.npz")


def _blocks(changed: np.ndarray) -> np.ndarray:
    """The chroma samples covering a changed pixel."""
    h, w = changed.shape
    m = np.pad(changed, ((0, h % 2), (0, w % 2)))
    return m.reshape(m.shape[0] // 2, 2, m.shape[1] // 2, 2).any(axis=(1, 3))


def _renderers(model, size, settings, renderer="cpu"):
    s = E.ExportSettings.coerce(settings)
    return (
        E.FrameRenderer(model, s, size=size, renderer=renderer, fps=FPS),
        E.FrameRenderer(model, s, size=size, renderer=renderer, fps=FPS),
    )


def _check_frame(rgb_out, yuv_in: Yuv420, yuv_out: Yuv420, rgb_in):
    """The yuv path's frame against the RGB path's: the input bytes outside the changed
    pixels, the writer's conversion of the RGB path's frame inside. Returns the number of
    changed pixels."""
    changed = (rgb_out != rgb_in).any(axis=2)
    blocks = _blocks(changed)
    np.testing.assert_array_equal(yuv_out.y[~changed], yuv_in.y[~changed])
    np.testing.assert_array_equal(yuv_out.u[~blocks], yuv_in.u[~blocks])
    np.testing.assert_array_equal(yuv_out.v[~blocks], yuv_in.v[~blocks])
    wy, wu, wv = rgb_to_yuv420(rgb_out, yuv_in.colour)
    np.testing.assert_array_equal(yuv_out.y[changed], wy[changed])
    np.testing.assert_array_equal(yuv_out.u[blocks], wu[blocks])
    np.testing.assert_array_equal(yuv_out.v[blocks], wv[blocks])
    # in RGB: inside the face within 1 level of the RGB path's frame coded by the writer
    coded = yuv420_to_rgb(Yuv420(wy, wu, wv, yuv_in.colour))
    got = yuv420_to_rgb(yuv_out)
    assert np.abs(got.astype(int) - coded)[changed].max() <= 1
    return int(changed.sum())


# ------------------------------------------------------------------ the frame renderer
@pytest.mark.parametrize("colour", [VideoColour(), BT709], ids=["bt601", "bt709"])
@pytest.mark.parametrize(
    ("shift", "width"),
    [
        (0, W),  # the face inside the frame
        (-61, W),  # its left part outside the frame (box corners clipped at 0)
        (73, W),  # over the right edge
        (0, W - 1),  # an odd frame width
        (70, W - 1),  # over the right edge of an odd width
    ],
)
def test_the_yuv_path_is_the_rgb_path_inside_and_the_source_outside(data, colour, shift, width):
    d = data
    model = _model(d)
    pts_all = np.load(d / "src.npy")
    with VideoReader(d / "src.mp4") as r:
        rgb_frames = [img for _, _, img in r.frames()]
    settings = dict(manipulation={"shape_gain": 1.6, "pose_gain": 0.7, "appearance_gain": 1.4})
    fr_rgb, fr_yuv = _renderers(model, (width, H), settings)
    n_changed = []
    try:
        for i, img in enumerate(rgb_frames):
            # the source as 4:2:0 planes in `colour`, and their RGB (what a decoder gives)
            shifted = np.ascontiguousarray(np.roll(img, shift, axis=1)[:, :width])
            yuv_in = Yuv420(*rgb_to_yuv420(shifted, colour), colour)
            rgb_in = yuv420_to_rgb(yuv_in)
            pts = None if i == LOST else pts_all[i] + [shift, 0.0]
            a = fr_rgb.render(i, rgb_in, pts)
            b = fr_yuv.render(i, yuv_in.copy(), pts)
            assert isinstance(b.image, Yuv420) and b.tracked == a.tracked == (i != LOST)
            assert b.row() == a.row()  # the same parameters
            if i == LOST:  # lost: the decoded frame, every byte
                for p in ("y", "u", "v"):
                    np.testing.assert_array_equal(getattr(b.image, p), getattr(yuv_in, p))
                continue
            n_changed.append(_check_frame(a.image, yuv_in, b.image, rgb_in))
    finally:
        fr_rgb.close()
        fr_yuv.close()
    assert min(n_changed) > 500  # the face was changed: the checks had something to check


def test_gl_yuv_path_is_its_rgb_path(data):
    """The GL compositor too (when an OpenGL context can be made)."""
    d = data
    model = _model(d)
    pts_all = np.load(d / "src.npy")
    with VideoReader(d / "src.mp4") as r:
        frames = [(rgb, yuv) for (_, _, rgb), (_, _, yuv) in zip(r.frames(), r.frames(yuv=True))]
    fr_rgb, fr_yuv = _renderers(model, (W, H), dict(manipulation={"shape_gain": 1.5}), "gl")
    try:
        if fr_rgb.renderer_name != "gl":
            pytest.skip("no OpenGL context")
        for i, (rgb, yuv) in enumerate(frames[:3]):
            a = fr_rgb.render(i, rgb, pts_all[i])
            b = fr_yuv.render(i, yuv.copy(), pts_all[i])
            assert _check_frame(a.image, yuv, b.image, rgb) > 500
    finally:
        fr_rgb.close()
        fr_yuv.close()


def test_gain_1_changes_no_byte(data):
    d = data
    model = _model(d)
    pts_all = np.load(d / "src.npy")
    fr = E.FrameRenderer(model, None, size=(W, H), renderer="cpu", fps=FPS)
    with VideoReader(d / "src.mp4") as r:
        for i, _, yuv in r.frames(yuv=True):
            out = fr.render(i, yuv.copy(), None if i == LOST else pts_all[i])
            for p in ("y", "u", "v"):
                np.testing.assert_array_equal(getattr(out.image, p), getattr(yuv, p))
    fr.close()


def test_the_region_holds_every_pixel_the_compositor_reads_and_writes(data):
    """Garbage outside Compositor.region changes nothing inside it, and the output outside
    it is the canvas."""
    d = data
    model = _model(d)
    pts_all = np.load(d / "src.npy")
    rng = np.random.default_rng(0)
    with VideoReader(d / "src.mp4") as r:
        rgb = [img for _, _, img in r.frames()]
    comp = Compositor(model, (W, H), "cpu", ComposeOptions())
    lam = np.zeros(model.n_appearance_modes)
    try:
        for i in (0, 2, 5):
            src = pts_all[i]
            # a wide-open mouth (the strips and the gap) and a moved face
            p, q = model.shape.project(src)
            p = p.copy()
            p[:3] += rng.normal(0, 1.5, 3)
            dst = model.shape_instance(p, q + [0.0, 0.0, 5.0, -4.0])
            x0, y0, x1, y1 = comp.region(src, dst)
            assert 0 <= x0 < x1 <= W and 0 <= y0 < y1 <= H
            assert (x1 - x0) * (y1 - y0) < 0.8 * W * H  # a box, not the frame
            lam_c = rng.normal(0, 0.5, model.n_appearance_modes)
            good = comp.compose(rgb[i], src, dst, lam, lam_c)
            junk = rng.integers(0, 256, rgb[i].shape, dtype=np.uint8)
            junk[y0:y1, x0:x1] = rgb[i][y0:y1, x0:x1]
            bad = comp.compose(junk, src, dst, lam, lam_c)
            np.testing.assert_array_equal(bad[y0:y1, x0:x1], good[y0:y1, x0:x1])
            outside = np.ones((H, W), bool)
            outside[y0:y1, x0:x1] = False
            np.testing.assert_array_equal(good[outside], rgb[i][outside])
            assert (good[y0:y1, x0:x1] != rgb[i][y0:y1, x0:x1]).any()
    finally:
        comp.close()


@pytest.mark.parametrize("scale", [80.0, 20.0])  # shrunk to the model, or not
def test_the_projector_reads_only_its_box(data, scale):
    d = data
    model = _model(d)
    proj = E.frame.FaceBoxProjector(model)
    rng = np.random.default_rng(1)
    with VideoReader(d / "src.mp4") as r:
        img = r.read(0)
    pts = np.load(d / "src.npy")[0]
    c = pts.mean(0)
    pts = c + (pts - c) * scale / 80.0
    x0, y0, x1, y1 = proj.box(pts, (W, H))
    assert (x1 - x0) * (y1 - y0) < W * H
    junk = rng.integers(0, 256, img.shape, dtype=np.uint8)
    junk[y0:y1, x0:x1] = img[y0:y1, x0:x1]
    np.testing.assert_array_equal(proj(junk, pts), proj(img, pts))


# ------------------------------------------------------------------ the RGB path stays
def test_model_only_and_background_videos_take_the_rgb_path(data, tmp_path):
    d = data
    model = _model(d)
    with VideoReader(d / "src.mp4") as r:
        (_, _, rgb), (_, _, yuv) = next(r.frames()), next(r.frames(yuv=True))
    pts = np.load(d / "src.npy")[0]
    for settings in (dict(render="model"), dict(background="plain")):
        fr = E.FrameRenderer(model, settings, size=(W, H), renderer="cpu", fps=FPS)
        assert not fr.yuv_passthrough
        a = fr.render(0, rgb, pts).image
        fr.reset()
        b = fr.render(0, yuv.copy(), pts).image  # converted to RGB first
        fr.close()
        assert isinstance(b, np.ndarray)
        np.testing.assert_array_equal(a, b)
    fr = E.FrameRenderer(model, None, size=(W, H), renderer="cpu", fps=FPS)
    assert fr.yuv_passthrough
    fr.close()


def _tags(path):
    with av.open(str(path)) as c:
        cc = c.streams.video[0].codec_context
        return cc.colorspace, cc.color_range, cc.color_primaries, cc.color_trc


def test_a_model_only_export_is_written_as_before(data, tmp_path):
    d = data
    res = E.export_video(
        d / "src.mp4",
        d / "A.npz",
        d / "src.npy",
        tmp_path / "m.mp4",
        E.ExportSettings(render="model", crf=0, manipulation={"shape_gain": 1.5}),
        renderer="cpu",
    )
    assert _tags(res.path) == (6, 1, 6, 6)  # BT.601 (SMPTE 170M), as the RGB path writes
    out_rec = json.loads(res.record_path.read_text())["output"]
    assert (out_rec["pixels"], out_rec["matrix"]) == ("rgb", "bt601")


# ------------------------------------------------------------------ the export
def _yuv_frames(path):
    with VideoReader(path) as r:
        return [img for _, _, img in r.frames(yuv=True)]


@pytest.mark.parametrize("colour", [None, BT709], ids=["bt601", "bt709"])
def test_the_export_passes_the_planes_through(data, tmp_path, colour):
    """A lossless export (crf 0): outside the pixels the face changes, the output planes
    are the source's; inside, the RGB path's frame as the writer converts it; a BT.709
    source comes out tagged BT.709."""
    d = data
    src = d / "src.mp4"
    if colour is not None:  # the same frames, in a BT.709 file
        with VideoReader(src) as r:
            rgb = [img for _, _, img in r.frames()]
        src = tmp_path / "src709.mp4"
        with VideoWriter(src, FPS, W, H, crf=0, preset="ultrafast", colour=colour) as wr:
            for img in rgb:
                wr.write(img)
    settings = E.ExportSettings(crf=0, manipulation={"shape_gain": 1.6, "pose_gain": 0.5})
    res = E.export_video(
        src, d / "A.npz", d / "src.npy", tmp_path / "out.mp4", settings, renderer="cpu"
    )
    assert res.failed_frames == [LOST]
    expected_tags = (6, 1, 6, 6) if colour is None else (1, 1, 1, 1)
    assert _tags(res.path) == expected_tags
    out_rec = json.loads(res.record_path.read_text())["output"]
    assert out_rec["pixels"] == "yuv passthrough"
    assert out_rec["matrix"] == ("bt601" if colour is None else "bt709")
    src_yuv = _yuv_frames(src)
    out_yuv = _yuv_frames(res.path)
    # the RGB path (the preview's): one FrameRenderer over the decoded RGB frames
    model = _model(d)
    pts_all = np.load(d / "src.npy")
    ok = np.all(np.isfinite(pts_all.reshape(N, -1)), axis=1)
    ref = E.track_reference(model, pts_all, ok)
    fr = E.FrameRenderer(model, settings, size=(W, H), renderer="cpu", fps=FPS, reference=ref)
    try:
        for i, (a, b) in enumerate(zip(src_yuv, out_yuv, strict=True)):
            rgb_in = yuv420_to_rgb(a)
            out = fr.render(i, rgb_in, pts_all[i] if ok[i] else None)
            if i == LOST:
                np.testing.assert_array_equal(b.y, a.y)
                np.testing.assert_array_equal(b.u, a.u)
                continue
            assert _check_frame(out.image, a, b, rgb_in) > 500
    finally:
        fr.close()


def test_quantised_boxes_stay_in_the_frame_and_cover_the_box():
    from studio.pipeline.export.frame import BOX_QUANTUM, _quantised

    rng = np.random.default_rng(2)
    for size in ((1920, 1080), (191, 160), (33, 21), (20, 10)):
        w, h = size
        for _ in range(200):
            x0, x1 = np.sort(rng.integers(0, w + 1, 2))
            y0, y1 = np.sort(rng.integers(0, h + 1, 2))
            if x1 == x0 or y1 == y0:
                continue
            q = _quantised((x0, y0, x1, y1), size)
            assert q[0] % 2 == 0 and q[1] % 2 == 0
            assert 0 <= q[0] <= x0 and 0 <= q[1] <= y0 and x1 <= q[2] <= w and y1 <= q[3] <= h
            for lo, hi, n in ((q[0], q[2], w), (q[1], q[3], h)):
                assert (hi - lo) % BOX_QUANTUM == 0 or (lo == 0 and hi == n) or hi == n


def test_a_full_range_source_goes_through_rgb_and_says_so(data, tmp_path):
    d = data
    with VideoReader(d / "src.mp4") as r:
        rgb = [img for _, _, img in r.frames()]
    src = tmp_path / "full.mp4"
    with av.open(str(src), "w") as c:  # a full-range file, as some webcams write
        st = c.add_stream("libx264", rate=FPS, options={"crf": "0"})
        st.width, st.height, st.pix_fmt = W, H, "yuv420p"
        st.codec_context.color_range = 2
        for i, img in enumerate(rgb):
            f = av.VideoFrame.from_ndarray(img, format="rgb24").reformat(
                format="yuv420p", dst_color_range=2
            )
            f.pts = i
            for p in st.encode(f):
                c.mux(p)
        for p in st.encode(None):
            c.mux(p)
    with VideoReader(src) as r:
        assert r.yuv_colour is None
    res = E.export_video(
        src,
        d / "A.npz",
        d / "src.npy",
        tmp_path / "out.mp4",
        E.ExportSettings(crf=0, manipulation={"shape_gain": 1.5}),
        renderer="cpu",
        record=False,
    )
    assert res.n_frames == N and any("went through RGB" in n for n in res.notes)
    assert _tags(res.path) == (6, 1, 6, 6)  # converted to BT.601 limited range, as before


def test_a_deferred_write_back_is_the_same_frame(data):
    """The export's encode stage does the write-back (defer_splice): nothing is written
    before finish(), the same bytes after it, also when the renderer has drawn the next
    frame meanwhile."""
    d = data
    model = _model(d)
    pts_all = np.load(d / "src.npy")
    with VideoReader(d / "src.mp4") as r:
        yuvs = [img for _, _, img in r.frames(yuv=True)]
    settings = dict(manipulation={"shape_gain": 1.6})
    now, later = _renderers(model, (W, H), settings)
    later.defer_splice = True
    try:
        a0 = now.render(0, yuvs[0].copy(), pts_all[0]).image
        a1 = now.render(1, yuvs[1].copy(), pts_all[1]).image
        b0 = later.render(0, yuvs[0].copy(), pts_all[0])
        b1 = later.render(1, yuvs[1].copy(), pts_all[1])
        for p in ("y", "u", "v"):  # not yet written
            np.testing.assert_array_equal(getattr(b0.image, p), getattr(yuvs[0], p))
        for a, b in ((a0, b0.finish()), (a1, b1.finish())):
            for p in ("y", "u", "v"):
                np.testing.assert_array_equal(getattr(b, p), getattr(a, p))
        assert (a0.y != yuvs[0].y).any()
        assert b0.pending is None and b0.finish() is b0.image  # once
    finally:
        now.close()
        later.close()


def test_splice_boxes_are_quantised_inside_the_converted_box_and_cover_the_change():
    from studio.pipeline.export.frame import BOX_QUANTUM, _quantised_within

    rng = np.random.default_rng(3)
    for _ in range(500):
        ox0, oy0 = 2 * rng.integers(0, 40, 2)
        ow, oh = rng.integers(1, 300, 2)
        outer = (int(ox0), int(oy0), int(ox0 + ow), int(oy0 + oh))  # odd ends too
        x0 = int(ox0 + 2 * rng.integers(0, (ow + 1) // 2))
        y0 = int(oy0 + 2 * rng.integers(0, (oh + 1) // 2))
        if x0 >= outer[2] or y0 >= outer[3]:
            continue
        x1 = int(rng.integers(x0 + 1, outer[2] + 1))
        y1 = int(rng.integers(y0 + 1, outer[3] + 1))
        q = _quantised_within((x0, y0, x1, y1), outer)
        assert q[0] % 2 == 0 and q[1] % 2 == 0
        assert outer[0] <= q[0] <= x0 and outer[1] <= q[1] <= y0  # covers the box
        assert x1 <= q[2] <= outer[2] and y1 <= q[3] <= outer[3]  # inside the outer one
        for lo, hi, end in ((q[0], q[2], outer[2]), (q[1], q[3], outer[3])):
            assert (hi - lo) % BOX_QUANTUM == 0 or hi == end


def test_the_splice_box_is_the_frame_with_the_composed_pixels_pasted_in():
    """frame._framed against copying the box and pasting: inner boxes touching each side,
    a corner, the whole box, one pixel."""
    from studio.pipeline.export.frame import _framed

    rng = np.random.default_rng(4)
    frame = rng.integers(0, 256, (90, 120, 3), dtype=np.uint8)
    box = (10, 6, 110, 80)
    inners = [(10, 6, 110, 80), (10, 6, 40, 30), (70, 50, 110, 80), (33, 6, 90, 80)]
    inners += [(10, 20, 110, 21), (50, 40, 51, 41)]
    for _ in range(20):
        ix0, ix1 = np.sort(rng.integers(box[0], box[2] + 1, 2))
        iy0, iy1 = np.sort(rng.integers(box[1], box[3] + 1, 2))
        if ix1 > ix0 and iy1 > iy0:
            inners.append((int(ix0), int(iy0), int(ix1), int(iy1)))
    for ix0, iy0, ix1, iy1 in inners:
        pixels = rng.integers(0, 256, (iy1 - iy0, ix1 - ix0, 3), dtype=np.uint8)
        want = frame[box[1] : box[3], box[0] : box[2]].copy()
        want[iy0 - box[1] : iy1 - box[1], ix0 - box[0] : ix1 - box[0]] = pixels
        got = _framed(frame, box, (ix0, iy0, ix1, iy1), pixels)
        assert not np.shares_memory(got, frame)
        np.testing.assert_array_equal(got, want)


def test_a_change_smaller_than_the_compositors_box_is_spliced_from_its_own_box(data, monkeypatch):
    """Where the frame is flat, warping it changes nothing: with only the mouth textured,
    the splice converts a box (the changed pixels' with the chroma margin, quantised)
    that does not hold the compositor's; the frame is still the RGB path's inside and the
    source outside."""
    import studio.pipeline.export.frame as F

    d = data
    model = _model(d)
    pts_all = np.load(d / "src.npy")
    with VideoReader(d / "src.mp4") as r:
        rgb_frames = [img for _, _, img in r.frames()]
    spliced, composed = [], []
    real_splice = F.splice_rgb

    def splice(yuv, rgb, origin, changed):
        spliced.append((origin, rgb.shape[:2]))
        return real_splice(yuv, rgb, origin, changed)

    monkeypatch.setattr(F, "splice_rgb", splice)
    fr_rgb, fr_yuv = _renderers(model, (W, H), dict(manipulation={"shape_gain": 1.6}))
    real_box = fr_yuv.compositor.compose_box

    def compose_box(*a):
        out = real_box(*a)
        composed.append(out[0])
        return out

    fr_yuv.compositor.compose_box = compose_box
    smaller = 0
    try:
        for i in (0, 2, 5):
            pts = pts_all[i]
            assert len(pts) == 68
            mouth = pts[48:68]  # iBUG-68
            x0, y0 = np.floor(mouth.min(0)).astype(int) - 2
            x1, y1 = np.ceil(mouth.max(0)).astype(int) + 3
            flat = np.full_like(rgb_frames[i], 120)
            flat[y0:y1, x0:x1] = rgb_frames[i][y0:y1, x0:x1]
            yuv_in = Yuv420(*rgb_to_yuv420(flat))
            rgb_in = yuv420_to_rgb(yuv_in)
            a = fr_rgb.render(i, rgb_in, pts)
            b = fr_yuv.render(i, yuv_in.copy(), pts)
            assert _check_frame(a.image, yuv_in, b.image, rgb_in) > 100
            (sx, sy), (sh, sw) = spliced[-1]
            cx0, cy0, cx1, cy1 = composed[-1]
            smaller += not (sx <= cx0 and sy <= cy0 and cx1 <= sx + sw and cy1 <= sy + sh)
    finally:
        fr_rgb.close()
        fr_yuv.close()
    assert smaller == 3  # the case this test is about did occur


def test_the_changed_mask_sees_one_level_in_any_channel():
    """frame._changed (OpenCV) against numpy: a difference of one level in one channel
    counts, in each channel, on views with a row stride as the passthrough hands them."""
    from studio.pipeline.export.frame import _changed

    rng = np.random.default_rng(2)
    big = rng.integers(0, 256, (70, 90, 3), dtype=np.uint8)
    b = big[3:63, 5:85]
    a = b.copy()
    for k in range(3):
        idx = rng.integers(0, a.shape[0] * a.shape[1], 150)
        a.reshape(-1, 3)[idx, k] ^= 1  # one level up or down
    a[0, 0] = b[0, 0] + np.array([0, 0, 1], np.uint8) * (b[0, 0, 2] < 255)
    want = (a != b).any(axis=2)
    got = _changed(a, b)
    assert got.dtype == bool and got.shape == want.shape
    np.testing.assert_array_equal(got, want)
    assert 300 < want.sum() < want.size and want[0, 0] == (b[0, 0, 2] < 255)
