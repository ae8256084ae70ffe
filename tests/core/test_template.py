"""The shipped iBUG-68 template (mesh, segments, outline) and delaunay_template."""

from __future__ import annotations

import importlib.util
import json
from collections import Counter
from pathlib import Path

import cv2
import numpy as np
import pytest
from scipy.spatial import Delaunay

from studio.core.template import (
    TEMPLATE_DIR,
    Template,
    _signed_area,
    delaunay_template,
    load_template,
)
from studio.errors import TemplateError

ROOT = Path(__file__).resolve().parents[2]

# 300-W mirror correspondence, written out independently of the tool that builds the template
MIRROR = np.array(
    list(range(16, -1, -1))
    + list(range(26, 16, -1))
    + [27, 28, 29, 30, 35, 34, 33, 32, 31]
    + [45, 44, 43, 42, 47, 46, 39, 38, 37, 36, 41, 40]
    + [54, 53, 52, 51, 50, 49, 48, 59, 58, 57, 56, 55]
    + [64, 63, 62, 61, 60, 67, 66, 65]
)
OUTER_LIP = list(range(48, 60))
INNER_LIP = list(range(60, 68))


@pytest.fixture(scope="module")
def ibug() -> Template:
    return load_template("ibug68")


def polygon_area(pts: np.ndarray) -> float:
    x, y = pts[:, 0], pts[:, 1]
    return 0.5 * abs(float(np.dot(x, np.roll(y, -1)) - np.dot(y, np.roll(x, -1))))


def min_angles(pts: np.ndarray, tri: np.ndarray) -> np.ndarray:
    """(n_triangles,) smallest interior angle of each triangle, degrees."""
    p = pts[tri]  # (t, 3, 2)
    out = np.full(len(tri), 180.0)
    for i in range(3):
        u = p[:, (i + 1) % 3] - p[:, i]
        v = p[:, (i + 2) % 3] - p[:, i]
        c = (u * v).sum(1) / np.linalg.norm(u, axis=1) / np.linalg.norm(v, axis=1)
        out = np.minimum(out, np.degrees(np.arccos(np.clip(c, -1, 1))))
    return out


def undirected_edges(tri: np.ndarray) -> Counter:
    return Counter(
        frozenset(e) for t in tri.tolist() for e in ((t[0], t[1]), (t[1], t[2]), (t[2], t[0]))
    )


def loop_edges(loop) -> set:
    loop = list(loop)
    return {frozenset((a, b)) for a, b in zip(loop, loop[1:] + loop[:1])}


# ---------------------------------------------------------------- the shipped file
def test_ibug68_loads_with_names_groups_and_reference(ibug):
    assert ibug.name == "ibug68"
    assert ibug.n_points == 68
    assert len(set(ibug.point_names)) == 68
    names = ibug.point_names
    assert names[0] == "jaw_0" and names[16] == "jaw_16"
    assert names[17] == "right_brow_0" and names[26] == "left_brow_4"
    assert names[27] == "nose_bridge_0" and names[35] == "nose_base_4"
    assert names[36] == "right_eye_0" and names[42] == "left_eye_0"
    assert names[48] == "mouth_outer_0" and names[67] == "mouth_inner_7"
    parts = ["jaw", "right_brow", "left_brow", "nose_bridge", "nose_base", "right_eye",
             "left_eye", "mouth_outer", "mouth_inner"]  # fmt: skip
    assert list(ibug.groups) == parts
    # the named parts cover every point once, in order, and match the point names
    flat = np.concatenate([ibug.groups[g] for g in parts])
    np.testing.assert_array_equal(flat, np.arange(68))
    for g in parts:
        assert all(names[i].startswith(g + "_") for i in ibug.groups[g])
    np.testing.assert_array_equal(ibug.groups["right_eye"], np.arange(36, 42))
    np.testing.assert_array_equal(ibug.groups["left_eye"], np.arange(42, 48))
    assert ibug.reference_points.shape == (68, 2)
    assert ibug.reference_points.dtype == np.float64


def test_ibug68_right_eye_is_image_left(ibug):
    ref = ibug.reference_points
    assert ref[36:42, 0].max() < ref[27, 0] < ref[42:48, 0].min()
    assert ref[0, 0] < ref[8, 0] < ref[16, 0]
    assert ref[17:22, 1].max() < ref[36:42, 1].min()  # brows above the eyes (y down)
    eyes = np.linalg.norm(ref[42:48].mean(0) - ref[36:42].mean(0))
    assert ibug.interocular(ref) == pytest.approx(eyes)


def test_ibug68_reference_shape_is_symmetric(ibug):
    ref = ibug.reference_points
    axis = ref[[27, 28, 29, 30, 33, 51, 57, 8], 0].mean()
    mirrored = np.c_[2 * axis - ref[:, 0], ref[:, 1]][MIRROR]
    np.testing.assert_allclose(mirrored, ref, atol=0.011)  # stored to 0.01 px


def test_ibug68_triangles_have_positive_area_and_one_orientation(ibug):
    ref = ibug.reference_points
    a = _signed_area(ref, ibug.triangles)
    assert np.all(a > 0), np.flatnonzero(a <= 0)
    assert len({tuple(sorted(t)) for t in ibug.triangles.tolist()}) == len(ibug.triangles)
    # no slivers: the smallest angle on the reference shape (the lip corners, 48-60-59)
    assert min_angles(ref, ibug.triangles).min() > 8.0


def test_ibug68_is_a_manifold_bounded_by_the_outline(ibug):
    tri = ibug.triangles
    np.testing.assert_array_equal(np.unique(tri), np.arange(68))  # every point is used
    count = undirected_edges(tri)
    assert set(count.values()) <= {1, 2}
    boundary = {e for e, c in count.items() if c == 1}
    outline = ibug.outline.tolist()
    assert outline == list(range(17)) + [26, 25, 24, 23, 22, 21, 20, 19, 18, 17]
    assert boundary == loop_edges(outline)
    # consistent orientation: each directed edge is used once, an interior one once each way
    directed = Counter((t[i], t[(i + 1) % 3]) for t in tri.tolist() for i in range(3))
    assert max(directed.values()) == 1
    # each vertex's triangles form one fan (a disc, or a half-disc on the outline)
    for v in range(68):
        around = [t for t in tri.tolist() if v in t]
        links = [tuple(sorted(set(t) - {v})) for t in around]
        seen, stack = {links[0]}, [links[0]]
        while stack:
            a = stack.pop()
            for b in links:
                if b not in seen and set(a) & set(b):
                    seen.add(b)
                    stack.append(b)
        assert len(seen) == len(links), f"point {v} is not a manifold vertex"


def test_ibug68_triangles_do_not_overlap(ibug):
    ref = ibug.reference_points
    total = float(np.abs(_signed_area(ref, ibug.triangles)).sum())
    assert total == pytest.approx(polygon_area(ref[ibug.outline]), rel=1e-12)


def test_ibug68_segments_partition_the_triangles(ibug):
    assert ibug.segment_names == ("skin", "eyes", "nose", "mouth")
    allidx = np.sort(np.concatenate(list(ibug.segments.values())))
    np.testing.assert_array_equal(allidx, np.arange(len(ibug.triangles)))
    seg = ibug.triangle_segment()
    assert np.bincount(seg).tolist() == [len(v) for v in ibug.segments.values()]


def test_ibug68_eyes_and_inner_mouth_are_covered(ibug):
    ref, tri, seg = ibug.reference_points, ibug.triangles, ibug.triangle_segment()
    names = ibug.segment_names
    area = np.abs(_signed_area(ref, tri))

    def inside(idx) -> np.ndarray:
        return np.all(np.isin(tri, idx), axis=1)

    eyes = seg == names.index("eyes")
    mouth = seg == names.index("mouth")
    np.testing.assert_array_equal(eyes, inside(range(36, 42)) | inside(range(42, 48)))
    np.testing.assert_array_equal(mouth, inside(INNER_LIP))
    eye_area = polygon_area(ref[36:42]) + polygon_area(ref[42:48])
    assert area[eyes].sum() == pytest.approx(eye_area, rel=1e-12)
    assert area[mouth].sum() == pytest.approx(polygon_area(ref[INNER_LIP]), rel=1e-12)
    assert area[mouth].sum() > 0.01 * polygon_area(ref[ibug.outline])
    # the nose lies between the inner eye corners and the nostril line
    nose = tri[seg == names.index("nose")]
    assert set(np.unique(nose)) == {27, 28, 29, 30, 31, 32, 33, 34, 35, 39, 42}


def test_ibug68_lips_follow_their_contours(ibug):
    tri, seg = ibug.triangles, ibug.triangle_segment()
    edges = set(undirected_edges(tri))
    # both lip contours and both eye contours are mesh edges: no triangle crosses them
    for loop in (OUTER_LIP, INNER_LIP, range(36, 42), range(42, 48)):
        assert loop_edges(loop) <= edges
    upper_outer, lower_outer = {49, 50, 51, 52, 53}, {55, 56, 57, 58, 59}
    upper, lower = upper_outer | {61, 62, 63}, lower_outer | {65, 66, 67}
    for t, s in zip(tri.tolist(), seg):
        t = set(t)
        assert not (t & upper_outer and t & lower_outer), f"{t} spans the mouth opening"
        if t & upper and t & lower:  # only the inner mouth joins upper and lower lip
            assert ibug.segment_names[s] == "mouth", t


def test_ibug68_mesh_and_segments_are_left_right_symmetric(ibug):
    seg = ibug.triangle_segment()
    mesh = {frozenset(t): s for t, s in zip(ibug.triangles.tolist(), seg)}
    mirrored = {frozenset(MIRROR[list(t)].tolist()): s for t, s in mesh.items()}
    assert mirrored == mesh


def test_ibug68_json_is_what_the_tool_builds():
    spec = importlib.util.spec_from_file_location(
        "make_ibug68", ROOT / "tools/make_ibug68_template.py"
    )
    tool = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(tool)
    shipped = (TEMPLATE_DIR / "ibug68.json").read_text(encoding="utf-8")
    assert tool.to_json_text(tool.build()) == shipped
    assert json.loads(shipped) == tool.build()


# ---------------------------------------------------------------- Template round trip
def test_template_dict_round_trip_keeps_reference_points(ibug):
    d = json.loads(json.dumps(ibug.to_dict()))
    t = Template.from_dict(d)
    np.testing.assert_array_equal(t.reference_points, ibug.reference_points)
    np.testing.assert_array_equal(t.triangles, ibug.triangles)
    np.testing.assert_array_equal(t.outline, ibug.outline)
    assert t.fingerprint() == ibug.fingerprint()
    # reference_points is optional, and old files without the key still load
    del d["reference_points"]
    assert Template.from_dict(d).reference_points is None
    bare = Template("tri", ("a", "b", "c"), np.array([[0, 1, 2]]))
    assert bare.to_dict()["reference_points"] is None


@pytest.mark.parametrize("bad", [[[0.0, 0.0]] * 3, [[0.0, "x"]] * 4, [[0.0, float("nan")]] * 4])
def test_template_refuses_bad_reference_points(bad):
    with pytest.raises(TemplateError, match="reference_points"):
        Template("quad", ("a", "b", "c", "d"), np.array([[0, 1, 2], [0, 2, 3]]),
                 reference_points=bad)  # fmt: skip


# ---------------------------------------------------------------- delaunay_template
def face58(seed: int, dent: float = 0.85) -> tuple[np.ndarray, np.ndarray]:
    """58 points: a 20-point outline with a concave notch at the top (between the brows)
    and 38 interior points, jittered but kept apart. Returns points and the outline."""
    rng = np.random.default_rng(seed)
    t = np.linspace(0, 2 * np.pi, 21)[:-1]
    r = 1 + 0.04 * rng.normal(size=20)
    r[5] *= dent  # t = pi/2: the top of the face in image coordinates (y down)
    ring = np.stack([0.8 * r * np.cos(t), -r * np.sin(t)], 1)
    poly = ring.astype(np.float32)
    inner: list[np.ndarray] = []
    while len(inner) < 38:
        p = rng.uniform(-0.9, 0.9, 2)
        if cv2.pointPolygonTest(poly, (float(p[0]), float(p[1])), True) > 0.08 and all(
            np.hypot(*(p - q)) > 0.1 for q in inner
        ):
            inner.append(p)
    return np.vstack([ring, inner]) * 100 + 150, np.arange(20)


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_delaunay_template_meshes_a_58_point_face_inside_its_outline(seed):
    pts, outline = face58(seed)
    t = delaunay_template(pts, name="face58", outline=outline)
    assert t.n_points == 58 and t.point_names[0] == "p0"
    np.testing.assert_array_equal(t.reference_points, pts)
    a = _signed_area(pts, t.triangles)
    assert np.all(np.abs(a) > 1e-6)
    np.testing.assert_array_equal(np.unique(t.triangles), np.arange(58))
    # covers exactly the outline polygon (notch included), so nothing pokes out of it
    assert np.abs(a).sum() == pytest.approx(polygon_area(pts[outline]), rel=1e-9)
    count = undirected_edges(t.triangles)
    assert {e for e, c in count.items() if c == 1} == loop_edges(outline)
    assert set(count.values()) <= {1, 2}
    assert list(t.segments) == ["face"] and len(t.segments["face"]) == len(t.triangles)


def test_delaunay_template_without_outline_covers_the_convex_hull():
    pts, _ = face58(3)
    t = delaunay_template(pts)
    hull = cv2.convexHull(pts.astype(np.float32)).reshape(-1, 2).astype(np.float64)
    area = np.abs(_signed_area(pts, t.triangles)).sum()
    assert area == pytest.approx(polygon_area(hull), rel=1e-5)  # hull in float32


@pytest.mark.parametrize("seed", [0, 1, 2, 3])
@pytest.mark.parametrize("dent", [0.45, 0.3])
def test_delaunay_template_respects_a_deeply_concave_outline(seed, dent):
    pts, outline = face58(seed, dent=dent)
    # outline edges that plain Delaunay does not have (so the centroid filter alone fails)
    missing = loop_edges(outline) - set(undirected_edges(Delaunay(pts).simplices))
    t = delaunay_template(pts, outline=outline)
    a = _signed_area(pts, t.triangles)
    assert np.all(a > 0)  # one orientation throughout
    assert np.abs(a).sum() == pytest.approx(polygon_area(pts[outline]), rel=1e-9)
    count = undirected_edges(t.triangles)
    assert {e for e, c in count.items() if c == 1} == loop_edges(outline)
    assert set(count.values()) <= {1, 2}
    np.testing.assert_array_equal(np.unique(t.triangles), np.arange(58))
    if seed == 0 and dent == 0.45:
        # the case that needs the constraint: plain Delaunay cuts across the notch
        assert missing


def test_delaunay_template_refuses_an_outline_through_a_point():
    # a square outline 0-1-2-3 with point 4 on the middle of edge 0-1
    pts = np.array([[0, 0], [2, 0], [2, 2], [0, 2], [1, 0], [1, 1]], float)
    with pytest.raises(TemplateError, match="point 4 lies on the outline edge 0-1"):
        delaunay_template(pts, outline=np.array([0, 1, 2, 3]))


def test_delaunay_template_refuses_a_self_crossing_outline():
    pts = np.array([[0, 0], [2, 0], [0, 2], [2, 2], [1, 0.5]], float)  # a bow tie 0-1-2-3
    with pytest.raises(TemplateError, match="cross each other"):
        delaunay_template(pts, outline=np.array([0, 1, 2, 3]))


def test_delaunay_template_refuses_too_few_points():
    with pytest.raises(TemplateError, match="at least 3"):
        delaunay_template(np.zeros((2, 2)))
