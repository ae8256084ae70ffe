"""dlib's face detector kept in the user cache (studio.core.detect._cached_dlib_detector):
the same detector as dlib's own, read back instead of decoded in every process."""

from __future__ import annotations

import numpy as np
import pytest

from studio.core import detect

dlib = pytest.importorskip("dlib")


@pytest.fixture(scope="module")
def face():
    """A grey image with one real face (scikit-image's public-domain astronaut)."""
    import cv2
    from skimage.data import astronaut

    return cv2.cvtColor(astronaut(), cv2.COLOR_RGB2GRAY)


@pytest.fixture(scope="module")
def decoded():
    """dlib's own detector, decoded once for the module (about a second of CPU time)."""
    return dlib.get_frontal_face_detector()


@pytest.fixture
def decoding(decoded, monkeypatch):
    """``dlib.get_frontal_face_detector`` hands out the module's decoded detector; returns
    the number of calls so far."""
    calls = []
    monkeypatch.setattr(dlib, "get_frontal_face_detector", lambda: calls.append(1) or decoded)
    return calls


def _detections(det, grey):
    rects, scores, kinds = det.run(grey, 1, -0.5)
    return [(r.left(), r.top(), r.right(), r.bottom()) for r in rects], list(scores), list(kinds)


def test_the_cached_detector_is_dlibs_and_is_read_back_without_decoding(
    tmp_path, face, decoded, decoding
):
    path = tmp_path / "cache" / "frontal.svm"
    first = detect._cached_dlib_detector(dlib, path)
    assert first is decoded and len(decoding) == 1
    assert path.is_file() and list(path.parent.iterdir()) == [path]  # no temporary left
    reference = _detections(decoded, face)
    assert len(reference[0]) >= 1  # the astronaut's face
    again = detect._cached_dlib_detector(dlib, path)
    assert len(decoding) == 1 and again is not decoded  # read from the file
    assert _detections(again, face) == reference


def test_a_damaged_cache_file_is_written_again(tmp_path, face, decoded, decoding):
    path = tmp_path / "frontal.svm"
    path.write_bytes(b"not a detector" * 10)
    assert detect._cached_dlib_detector(dlib, path) is decoded and len(decoding) == 1
    reference = _detections(decoded, face)
    assert _detections(dlib.fhog_object_detector(str(path)), face) == reference


def test_without_a_writable_cache_the_detector_still_works(tmp_path, decoded, decoding):
    blocker = tmp_path / "file"
    blocker.write_text("x")  # the cache folder would have to be inside a file
    det = detect._cached_dlib_detector(dlib, blocker / "sub" / "frontal.svm")
    assert det is decoded and len(decoding) == 1
    assert sorted(p.name for p in tmp_path.iterdir()) == ["file"]


def test_the_cache_is_in_the_user_cache_and_named_by_dlibs_version(tmp_path, monkeypatch):
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path))
    path = detect._dlib_cache_path(dlib)
    assert path == tmp_path / "stimulus-studio" / f"dlib-{dlib.__version__}-frontal-face.svm"
    monkeypatch.delenv("XDG_CACHE_HOME")
    home = detect._dlib_cache_path(dlib)
    assert home.parent.parent.name == ".cache" and home.name == path.name


def test_detect_faces_finds_the_face_with_the_cached_detector(face):
    boxes = detect.detect_faces(np.stack([face] * 3, axis=-1), method="dlib")
    assert len(boxes) >= 1
