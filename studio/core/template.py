"""Landmark templates: point names and order, the triangulated mesh, segments and groups.

A template is what makes two landmark sets comparable: the same points in the same order.
It also carries the mesh (triangles over the points) used by the piecewise-affine warp, and
the *segments* (sets of triangles) that get separate appearance models in a multi-segment AAM.

The shipped iBUG-68 template lives in ``resources/templates/ibug68.json``. Any other point
set works too: :func:`delaunay_template` builds a template from a mean shape.
"""

from __future__ import annotations

import hashlib
import json
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from studio.errors import TemplateError

RESOURCES = Path(__file__).resolve().parents[2] / "resources"
TEMPLATE_DIR = RESOURCES / "templates"
TEMPLATE_FORMAT = "studio-template"
TEMPLATE_VERSION = 1


@dataclass(frozen=True, eq=False)
class Template:
    """A landmark template.

    Attributes
    ----------
    name : str
        Short identifier, e.g. ``"ibug68"``.
    point_names : tuple of str
        One name per point, in order.
    triangles : (n_triangles, 3) int32
        Mesh over the points (indices into the points), counter-clockwise in image
        coordinates of the mean shape is not required.
    segments : dict of str to (k,) int32
        Segment name to the indices of the triangles it covers. Every triangle belongs to
        exactly one segment. A template with no segments has one, ``"face"``.
    groups : dict of str to (k,) int32
        Named point groups (``"jaw"``, ``"left_eye"``, ...), used for drawing and for
        measures such as the interocular distance.
    outline : (k,) int32 or None
        Points forming the face outline polygon (in order), if known.
    reference_points : (n_points, 2) float64 or None
        A typical shape for this template (x then y, pixels of an arbitrary frame), on which
        the mesh was designed: every triangle has positive area there. Optional.
    """

    name: str
    point_names: tuple[str, ...]
    triangles: np.ndarray
    segments: dict[str, np.ndarray] = field(default_factory=dict)
    groups: dict[str, np.ndarray] = field(default_factory=dict)
    outline: np.ndarray | None = None
    description: str = ""
    reference_points: np.ndarray | None = None

    def __post_init__(self) -> None:
        tri = np.asarray(self.triangles, dtype=np.int32)
        n = len(self.point_names)
        if tri.ndim != 2 or tri.shape[1] != 3 or len(tri) == 0:
            raise TemplateError(
                f"template {self.name!r}: triangles must be (n, 3), got {tri.shape}"
            )
        if tri.min() < 0 or tri.max() >= n:
            raise TemplateError(f"template {self.name!r}: triangle index out of range 0..{n - 1}")
        object.__setattr__(self, "triangles", tri)
        segs = {k: np.asarray(v, dtype=np.int32) for k, v in self.segments.items()}
        if not segs:
            segs = {"face": np.arange(len(tri), dtype=np.int32)}
        owner = np.full(len(tri), -1)
        for i, (k, v) in enumerate(segs.items()):
            if len(v) and (v.min() < 0 or v.max() >= len(tri)):
                raise TemplateError(
                    f"template {self.name!r}: segment {k!r} names a missing triangle"
                )
            if np.any(owner[v] >= 0):
                raise TemplateError(
                    f"template {self.name!r}: segment {k!r} overlaps another segment"
                )
            owner[v] = i
        if np.any(owner < 0):
            missing = np.flatnonzero(owner < 0)[:5].tolist()
            raise TemplateError(f"template {self.name!r}: triangles {missing} belong to no segment")
        object.__setattr__(self, "segments", segs)
        groups = {k: np.asarray(v, dtype=np.int32) for k, v in self.groups.items()}
        for k, v in groups.items():
            if len(v) and (v.min() < 0 or v.max() >= n):
                raise TemplateError(f"template {self.name!r}: group {k!r} names a missing point")
        object.__setattr__(self, "groups", groups)
        if self.outline is not None:
            object.__setattr__(self, "outline", np.asarray(self.outline, dtype=np.int32))
        if self.reference_points is not None:
            try:
                ref = np.asarray(self.reference_points, dtype=np.float64)
            except (TypeError, ValueError):
                ref = np.full((0,), np.nan)
            if ref.shape != (n, 2) or not np.all(np.isfinite(ref)):
                raise TemplateError(
                    f"template {self.name!r}: reference_points must be ({n}, 2) finite numbers, "
                    f"got shape {ref.shape}"
                )
            object.__setattr__(self, "reference_points", ref)

    # ------------------------------------------------------------------ properties
    @property
    def n_points(self) -> int:
        return len(self.point_names)

    @property
    def segment_names(self) -> tuple[str, ...]:
        return tuple(self.segments)

    def triangle_segment(self) -> np.ndarray:
        """(n_triangles,) int32: the index (in ``segment_names``) of each triangle's segment."""
        out = np.empty(len(self.triangles), dtype=np.int32)
        for i, v in enumerate(self.segments.values()):
            out[v] = i
        return out

    def edges(self) -> np.ndarray:
        """(n_edges, 2) int32: the unique mesh edges, for drawing."""
        t = self.triangles
        e = np.concatenate([t[:, [0, 1]], t[:, [1, 2]], t[:, [2, 0]]])
        e = np.sort(e, axis=1)
        return np.unique(e, axis=0)

    def interocular(self, points: np.ndarray) -> float:
        """Distance between eye centres (groups ``left_eye`` and ``right_eye``); falls back to
        the diagonal of the bounding box when the template has no eyes."""
        pts = np.asarray(points, dtype=np.float64)
        if "left_eye" in self.groups and "right_eye" in self.groups:
            a = pts[self.groups["left_eye"]].mean(0)
            b = pts[self.groups["right_eye"]].mean(0)
            return float(np.hypot(*(a - b)))
        return face_size(pts)

    def fingerprint(self) -> str:
        """A hash of what makes shapes comparable: point count, names and mesh."""
        h = hashlib.sha256()
        h.update("\n".join(self.point_names).encode())
        h.update(self.triangles.astype("<i4").tobytes())
        return h.hexdigest()[:16]

    def check_points(self, points: np.ndarray, source: str | Path | None = None) -> np.ndarray:
        """Validate a landmark set against this template; returns it as (n, 2) float64."""
        pts = np.asarray(points, dtype=np.float64)
        if pts.ndim != 2 or pts.shape[1] != 2:
            raise TemplateError(f"landmarks must be (n, 2), got shape {pts.shape}", source)
        if len(pts) != self.n_points:
            raise TemplateError(
                f"has {len(pts)} points but template {self.name!r} has {self.n_points}", source
            )
        if not np.all(np.isfinite(pts)):
            bad = np.flatnonzero(~np.all(np.isfinite(pts), axis=1))[:5].tolist()
            raise TemplateError(f"points {bad} are not finite (NaN or inf)", source)
        return pts

    # ------------------------------------------------------------------ serialisation
    def to_dict(self) -> dict:
        return {
            "format": TEMPLATE_FORMAT,
            "version": TEMPLATE_VERSION,
            "name": self.name,
            "description": self.description,
            "point_names": list(self.point_names),
            "triangles": self.triangles.tolist(),
            "segments": {k: v.tolist() for k, v in self.segments.items()},
            "groups": {k: v.tolist() for k, v in self.groups.items()},
            "outline": None if self.outline is None else self.outline.tolist(),
            "reference_points": (
                None if self.reference_points is None else self.reference_points.tolist()
            ),
        }

    @classmethod
    def from_dict(cls, d: dict, source: str | Path | None = None) -> Template:
        if d.get("format") != TEMPLATE_FORMAT:
            raise TemplateError(f"not a studio template (format={d.get('format')!r})", source)
        if int(d.get("version", -1)) > TEMPLATE_VERSION:
            raise TemplateError(
                f"template version {d.get('version')} is newer than this studio supports "
                f"({TEMPLATE_VERSION})",
                source,
            )
        try:
            return cls(
                name=str(d["name"]),
                point_names=tuple(str(n) for n in d["point_names"]),
                triangles=np.asarray(d["triangles"], dtype=np.int32),
                segments={
                    k: np.asarray(v, dtype=np.int32) for k, v in d.get("segments", {}).items()
                },
                groups={k: np.asarray(v, dtype=np.int32) for k, v in d.get("groups", {}).items()},
                outline=None if d.get("outline") is None else np.asarray(d["outline"]),
                description=str(d.get("description", "")),
                reference_points=d.get("reference_points"),
            )
        except KeyError as e:
            raise TemplateError(f"template is missing the key {e.args[0]!r}", source) from None
        except TemplateError as e:
            raise TemplateError(e.problem, source) from None


def load_template(name_or_path: str | Path) -> Template:
    """Load a shipped template by name (``"ibug68"``) or a template JSON file by path."""
    p = Path(name_or_path)
    if not p.suffix and not p.exists():
        p = TEMPLATE_DIR / f"{name_or_path}.json"
    try:
        text = p.read_text(encoding="utf-8")
    except FileNotFoundError:
        shipped = sorted(f.stem for f in TEMPLATE_DIR.glob("*.json"))
        raise TemplateError(f"no such template (shipped: {', '.join(shipped)})", p) from None
    try:
        d = json.loads(text)
    except json.JSONDecodeError as e:
        raise TemplateError(f"not valid JSON: {e.msg}", p, e.lineno) from None
    return Template.from_dict(d, p)


def face_size(points: np.ndarray) -> float:
    """Face size as in the 300-W/menpo convention: mean of bounding-box width and height."""
    pts = np.asarray(points, dtype=np.float64)
    wh = pts.max(0) - pts.min(0)
    return float(wh.mean())


def delaunay_template(
    mean_points: np.ndarray,
    name: str = "custom",
    outline: np.ndarray | None = None,
    point_names: tuple[str, ...] | None = None,
) -> Template:
    """A template for any point set: a Delaunay triangulation of the mean shape.

    Parameters
    ----------
    mean_points : (n_points, 2) float64
    outline : (k,) int, optional
        Points forming the face outline polygon, in order; triangles whose centroid lies
        outside it are removed.
    """
    import cv2

    pts = np.asarray(mean_points, dtype=np.float64)
    n = len(pts)
    if n < 3:
        raise TemplateError(f"a mesh needs at least 3 points, got {n}")
    tri = _delaunay(pts)
    if outline is not None:
        ring = np.asarray(outline)
        tri = _constrain(pts, tri, [(int(a), int(b)) for a, b in zip(ring, np.roll(ring, -1))])
        # every outline edge is now a mesh edge, so each triangle lies wholly inside or
        # wholly outside the outline and its centroid tells which
        poly = pts[ring].astype(np.float32)
        cent = pts[tri].mean(1)
        keep = [cv2.pointPolygonTest(poly, (float(c[0]), float(c[1])), False) >= 0 for c in cent]
        tri = tri[np.asarray(keep, dtype=bool)]
    # drop degenerate slivers (zero area)
    a = _signed_area(pts, tri)
    tri = tri[np.abs(a) > 1e-9 * max(1.0, face_size(pts)) ** 2]
    names = point_names or tuple(f"p{i}" for i in range(n))
    return Template(
        name=name,
        point_names=names,
        triangles=tri,
        outline=outline,
        description=f"Delaunay mesh over {n} points",
        reference_points=pts,
    )


def _signed_area(pts: np.ndarray, tri: np.ndarray) -> np.ndarray:
    a, b, c = pts[tri[:, 0]], pts[tri[:, 1]], pts[tri[:, 2]]
    return 0.5 * (
        (b[:, 0] - a[:, 0]) * (c[:, 1] - a[:, 1]) - (c[:, 0] - a[:, 0]) * (b[:, 1] - a[:, 1])
    )


def _cross(o: np.ndarray, a: np.ndarray, b: np.ndarray) -> float:
    return float((a[0] - o[0]) * (b[1] - o[1]) - (a[1] - o[1]) * (b[0] - o[0]))


def _crosses(pts: np.ndarray, u: int, v: int, a: int, b: int) -> bool:
    """Whether segments u-v and a-b cross at a point inside both (shared ends excluded)."""
    if len({u, v, a, b}) < 4:
        return False
    P = pts
    d1, d2 = _cross(P[a], P[b], P[u]), _cross(P[a], P[b], P[v])
    d3, d4 = _cross(P[u], P[v], P[a]), _cross(P[u], P[v], P[b])
    return d1 * d2 < 0 and d3 * d4 < 0


def _constrain(pts: np.ndarray, tri: np.ndarray, edges: list[tuple[int, int]]) -> np.ndarray:
    """Make every edge of ``edges`` an edge of the triangulation by flipping the edges that
    cross it (Sloan 1993: a constrained triangulation without new points).

    Raises :class:`TemplateError` when a point lies on a constraint edge, or when two
    constraint edges cross, since no triangulation of the points can then contain both.
    """
    tris = [tuple(int(i) for i in t) for t in tri]
    span = face_size(pts) or 1.0
    for k, (a, b) in enumerate(edges):
        for c, d in edges[:k]:
            if _crosses(pts, a, b, c, d):
                raise TemplateError(f"outline edges {c}-{d} and {a}-{b} cross each other")
        ab = pts[b] - pts[a]
        length = float(np.hypot(*ab)) or 1.0
        for i in range(len(pts)):
            if i in (a, b):
                continue
            t = float(np.dot(pts[i] - pts[a], ab)) / length**2
            if 0 < t < 1 and abs(_cross(pts[a], pts[b], pts[i])) / length < 1e-9 * span:
                raise TemplateError(f"point {i} lies on the outline edge {a}-{b}")

    def edge_map() -> dict[tuple[int, int], list[int]]:
        m: dict[tuple[int, int], list[int]] = {}
        for n, t in enumerate(tris):
            for e in ((t[0], t[1]), (t[1], t[2]), (t[2], t[0])):
                m.setdefault((min(e), max(e)), []).append(n)
        return m

    for a, b in edges:
        m = edge_map()
        if (min(a, b), max(a, b)) in m:
            continue
        queue = [e for e in m if _crosses(pts, e[0], e[1], a, b)]
        stall = 0
        while queue:
            if stall > len(queue) + 1:  # pragma: no cover - Sloan's flips always progress
                raise TemplateError(f"the outline edge {a}-{b} could not be inserted")
            u, v = queue.pop(0)
            m = edge_map()
            t1, t2 = (tris[n] for n in m[(u, v)])
            w1 = next(i for i in t1 if i not in (u, v))
            w2 = next(i for i in t2 if i not in (u, v))
            # the quadrilateral u-w1-v-w2 is strictly convex when the diagonals cross
            if not _crosses(pts, u, v, w1, w2):
                queue.append((u, v))
                stall += 1
                continue
            stall = 0
            for n in sorted(m[(u, v)], reverse=True):
                del tris[n]
            for t in ((w1, w2, u), (w2, w1, v)):
                # keep the orientation of the triangulation (counter-clockwise from Qhull)
                if _cross(pts[t[0]], pts[t[1]], pts[t[2]]) < 0:
                    t = (t[1], t[0], t[2])
                tris.append(t)
            if _crosses(pts, w1, w2, a, b):
                queue.append((min(w1, w2), max(w1, w2)))
    return np.asarray(tris, dtype=np.int32)


def _delaunay(pts: np.ndarray) -> np.ndarray:
    """Delaunay triangulation returning point indices, covering the whole convex hull.

    (OpenCV's Subdiv2D was used first; it drops hull triangles next to its virtual outer
    vertices, so scipy's Qhull-based triangulation is used instead.)
    """
    from scipy.spatial import Delaunay, QhullError

    try:
        tri = Delaunay(np.asarray(pts, dtype=np.float64)).simplices
    except (QhullError, ValueError) as e:
        raise TemplateError(f"Delaunay triangulation failed (collinear points?): {e}") from None
    if len(tri) == 0:
        raise TemplateError("Delaunay triangulation produced no triangles (collinear points?)")
    return np.asarray(tri, dtype=np.int32)
