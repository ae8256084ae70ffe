"""``studio build --no-fill-patches``: the model without the labelled frames' eye and
inner-mouth patches, otherwise the same model, in a smaller file; the help says what is
lost. On a tiny synthetic training folder the test writes itself."""

from __future__ import annotations

import zipfile

import cv2
import numpy as np
import pytest

from studio.cli import build as B
from studio.cli.main import main
from studio.core.builder import build_aam
from studio.core.synthetic import make_training_set
from studio.io.landmarks import write_landmarks
from studio.io.model_file import load_model

H, W = 240, 300


@pytest.fixture(scope="module")
def built(tmp_path_factory):
    """A training folder of six labelled frames built twice: with the patches (the
    default) and with ``--no-fill-patches``."""
    root = tmp_path_factory.mktemp("build_fill")
    images, shapes, _, _ = make_training_set(6, seed=3, image_shape=(H, W))
    train = root / "train"
    train.mkdir()
    for i, (img, pts) in enumerate(zip(images, shapes)):
        cv2.imwrite(str(train / f"f{i}.png"), cv2.cvtColor(img, cv2.COLOR_RGB2BGR))
        write_landmarks(train / f"f{i}.pts", pts)
    common = ["--base-size", "48", "--person", "Ann"]
    with_p, without = root / "with.npz", root / "without.npz"
    assert main(["build", str(train), "-o", str(with_p), *common]) == 0
    assert main(["build", str(train), "-o", str(without), *common, "--no-fill-patches"]) == 0
    return with_p, without, train


def _entries(path) -> dict[str, int]:
    with zipfile.ZipFile(path) as z:
        return {i.filename: i.compress_size for i in z.infolist()}


def test_the_flag_leaves_the_patches_out(built):
    with_p, without, _ = built
    a, b = load_model(with_p), load_model(without)
    assert a.fill_patches is not None and a.fill_patches.n_train == 6
    assert b.fill_patches is None
    assert a.meta["settings"]["fill_patches"] is True
    assert b.meta["settings"]["fill_patches"] is False
    # the same model otherwise
    assert np.array_equal(a.shape.mean, b.shape.mean)
    assert np.array_equal(a.shape.components, b.shape.components)
    assert np.array_equal(a.appearance.mean, b.appearance.mean)
    assert np.array_equal(a.appearance.basis(), b.appearance.basis())
    assert np.array_equal(a.training_shape_params, b.training_shape_params)


def test_the_file_is_smaller_by_the_patches(built):
    with_p, without, _ = built
    ea, eb = _entries(with_p), _entries(without)
    fill = {k for k in ea if k.startswith("fill.")}
    assert fill and not any(k.startswith("fill.") for k in eb)
    assert set(ea) - fill == set(eb)
    assert without.stat().st_size < with_p.stat().st_size
    # the difference is the patches' (less the header's few bytes naming them)
    saved = with_p.stat().st_size - without.stat().st_size
    patches = sum(ea[k] for k in fill)
    assert patches <= saved <= patches + 2000


def test_the_cli_builds_what_build_aam_builds(built):
    """``--no-fill-patches`` is ``build_aam(fill_patches=False)``: the same patches-free
    model from the frames and landmarks the command reads."""
    _, without, train = built
    stems, paths, shapes = B.labelled_images(train)
    images = [B.read_image(p) for p in paths]
    template = B.choose_template(None, shapes)
    direct = build_aam(images, shapes, template, base_size=48.0, fill_patches=False)
    b = load_model(without)
    assert direct.fill_patches is None
    assert np.array_equal(direct.shape.mean, b.shape.mean)
    assert np.array_equal(direct.appearance.mean, b.appearance.mean)
    assert np.array_equal(direct.appearance.basis(), b.appearance.basis())


def test_the_help_says_what_is_lost(capsys):
    with pytest.raises(SystemExit):
        main(["build", "--help"])
    text = " ".join(capsys.readouterr().out.split())
    assert "--no-fill-patches" in text
    assert "eye" in text and "blurred" in text and "smaller" in text
