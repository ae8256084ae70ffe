import numpy as np
import pytest

from studio.core.builder import BuildError, build_aam
from studio.core.synthetic import make_training_set
from studio.errors import TemplateError


def test_shape_model_recovers_the_generating_modes(synthetic_set, synthetic_model):
    _, shapes, params, face = synthetic_set
    m = synthetic_model
    # 5 generating expression modes: the model keeps at most 5 (no pose leaks in)
    assert 1 <= m.n_shape_modes <= 5
    # the training shapes are reproduced to within a small fraction of a pixel
    err = [np.abs(m.shape.reconstruct(s) - s).max() for s in shapes]
    assert max(err) < 0.6
    # pose and expression are apart: modes orthogonal to the similarity basis
    np.testing.assert_allclose(m.shape.components @ m.shape.similarity_basis().T, 0, atol=1e-9)


def test_appearance_reconstructs_training_frames(synthetic_set, synthetic_model):
    images, shapes, _, _ = synthetic_set
    m = synthetic_model
    for img, pts in list(zip(images, shapes))[:5]:
        a = m.project_appearance(img, pts)
        recon = m.appearance.instance(a)
        from studio.core.model import level_image, scale_points

        f_img = img.astype(np.float32) / 255
        small, f = level_image(f_img, float((pts.max(0) - pts.min(0)).mean()), m.face_size)
        orig = m.base.warp(small, scale_points(pts, f))
        # 95% of variance kept: RMS residual well below the texture's own contrast
        assert np.sqrt(np.mean((recon - orig) ** 2)) < 0.35 * orig.std()


def test_segmented_model_has_one_pca_per_segment(synthetic_segmented_model, synthetic_set):
    m = synthetic_segmented_model
    names = m.appearance.segment_names
    # one PCA per template segment, in the template's order (iBUG-68: skin, eyes, nose,
    # mouth), each over exactly the base-frame pixels of its own triangles
    assert tuple(names) == tuple(m.template.segments) and len(names) == 4
    for s in m.appearance.segments:
        own = np.flatnonzero(np.isin(m.base.tri_index, m.template.segments[s.name]))
        np.testing.assert_array_equal(np.sort(s.pixel_index), own)
        assert s.pca.mean.shape == (len(own) * m.appearance.channels,)
    idx = np.concatenate([s.pixel_index for s in m.appearance.segments])
    assert len(idx) == m.base.n_pixels and len(np.unique(idx)) == m.base.n_pixels
    B = m.appearance.basis()
    np.testing.assert_allclose(B @ B.T, np.eye(m.n_appearance_modes), atol=1e-9)


def test_synthesize_round_trip(synthetic_model):
    m = synthetic_model
    pytest.importorskip("studio.core.render_cpu")
    p = np.zeros(m.n_shape_modes)
    p[0] = 1.0
    from studio.core.shape import similarity_from_pose

    q = similarity_from_pose(2.0, 5.0, 180.0, 150.0)
    img = m.synthesize(p, None, q, out_shape=(300, 360))
    assert img.shape == (300, 360, 3) and img.dtype == np.uint8
    pts = m.shape_instance(p, q)
    from studio.core.model import level_image, scale_points

    small, f = level_image(
        img.astype(np.float32) / 255, float((pts.max(0) - pts.min(0)).mean()), m.face_size
    )
    back = m.base.warp(small, scale_points(pts, f))
    d = np.abs(back - m.appearance.mean)
    # the mean appearance comes back: interior pixels exact to a grey level or two, only the
    # boundary ring (anti-aliased against the black background) differs
    assert np.median(d) < 2 / 255
    assert np.percentile(d, 90) < 6 / 255


def test_bad_training_data_is_refused(synthetic_set):
    images, shapes, _, face = synthetic_set
    with pytest.raises(BuildError, match="at least 2"):
        build_aam(images[:1], shapes[:1], face.template)
    with pytest.raises(BuildError, match="images but"):
        build_aam(images[:3], shapes[:2], face.template)
    bad = [s.copy() for s in shapes[:3]]
    bad[1][4] = np.nan
    with pytest.raises(TemplateError, match="not finite"):
        build_aam(images[:3], bad, face.template, names=["a.pts", "b.pts", "c.pts"])
    with pytest.raises(TemplateError, match="b.pts.*has 60 points"):
        build_aam(
            images[:3],
            [shapes[0], shapes[1][:60], shapes[2]],
            face.template,
            names=["a.pts", "b.pts", "c.pts"],
        )


def test_build_is_deterministic():
    imgs, shapes, _, face = make_training_set(6, seed=9)
    a = build_aam(imgs, shapes, face.template)
    b = build_aam(imgs, shapes, face.template)
    np.testing.assert_array_equal(a.shape.components, b.shape.components)
    np.testing.assert_array_equal(
        a.appearance.segments[0].pca.components, b.appearance.segments[0].pca.components
    )
