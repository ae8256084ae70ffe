"""Build ``resources/templates/ibug68.json`` from the curated lists in this file.

Run from the project root::

    .venv/bin/python tools/make_ibug68_template.py            # write the JSON
    .venv/bin/python tools/make_ibug68_template.py --render   # also docs/images/ibug68-mesh.png
    .venv/bin/python tools/make_ibug68_template.py --check-dlib  # re-measure the reference

The output depends only on the lists below, so running it twice gives the same bytes.

Where the numbers come from
---------------------------
``ASTRONAUT_DLIB`` are the 68 points dlib's 68-point predictor (with dlib's frontal face
detector, upsampling once) places on scikit-image's public-domain astronaut photograph
(``skimage.data.astronaut()``, Eileen Collins). ``--check-dlib`` re-runs the predictor and
reports any difference. The *reference shape* stored in the template is that landmark set
made exactly left-right symmetric (averaged with its mirror image), rotated so the eye
centres are level, and scaled to a face size (mean of bounding-box width and height) of 200
centred on (128, 128). She smiles with parted lips, so the inner-mouth triangles have a
clear positive area on the reference.

The mesh
--------
Curated by hand, region by region, starting from the best-angle triangulation of each
region polygon: the eye contours, the outer and inner lip contours, the nose outline
(inner eye corners, nostril line) and the face outline are all mesh edges, so no triangle
crosses them. Only the subject's right half (image left) and the triangles on the midline
are listed; the left half is their mirror image through ``MIRROR``, so the mesh is
symmetric. The lips are a band between the outer (48-59) and inner (60-67) contour: every lip
triangle has its corners on those two contours and on the same lip, so no triangle spans the
mouth opening. The inner mouth (inside 60-67) is triangulated, since the mouth interior and
teeth are rendered.

Every triangle has positive signed area ``(b - a) x (c - a) / 2`` in image coordinates
(x right, y down) on the reference shape, i.e. clockwise as seen on screen.

Segments (after Theobald et al. 2009): ``skin`` (everything else, lips included), ``eyes``
(inside both eye contours), ``nose`` (between the inner eye corners, the nose bridge and the
nostril line 31-35) and ``mouth`` (inside the inner lip contour).
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
OUT_JSON = ROOT / "resources" / "templates" / "ibug68.json"
OUT_PNG = ROOT / "docs" / "images" / "ibug68-mesh.png"

# dlib 19.x, shape_predictor_68_face_landmarks.dat, on skimage.data.astronaut(): 0-based pixels
ASTRONAUT_DLIB = [
    (179, 104), (180, 116), (181, 127), (182, 139), (185, 150), (191, 160), (200, 168), (209, 176),
    (220, 178), (232, 177), (243, 171), (253, 163), (260, 154), (265, 143), (268, 131), (270, 120),
    (272, 108), (186, 94), (192, 88), (200, 87), (208, 89), (216, 92), (236, 93), (244, 91),
    (252, 91), (260, 92), (265, 99), (226, 102), (225, 111), (225, 119), (225, 127), (214, 131),
    (219, 133), (224, 134), (229, 133), (234, 132), (195, 101), (200, 98), (207, 98), (212, 104),
    (206, 104), (199, 104), (237, 106), (243, 100), (250, 100), (255, 105), (250, 107), (244, 107),
    (201, 139), (209, 139), (218, 139), (224, 141), (230, 140), (238, 140), (246, 141), (238, 151),
    (229, 155), (222, 156), (216, 155), (208, 150), (204, 141), (218, 143), (223, 144), (230, 143),
    (243, 142), (229, 150), (223, 151), (217, 150),
]  # fmt: skip

# Point i of a face corresponds to point MIRROR[i] of its mirror image (300-W convention).
MIRROR = (
    list(range(16, -1, -1))  # jaw
    + list(range(26, 16, -1))  # brows
    + [27, 28, 29, 30]  # nose bridge (midline)
    + [35, 34, 33, 32, 31]  # nose base
    + [45, 44, 43, 42, 47, 46]  # right eye <-> left eye
    + [39, 38, 37, 36, 41, 40]
    + [54, 53, 52, 51, 50, 49, 48, 59, 58, 57, 56, 55]  # outer lip
    + [64, 63, 62, 61, 60, 67, 66, 65]  # inner lip
)

PARTS = [  # (group name, first index, count); names are <group>_<k>
    ("jaw", 0, 17),
    ("right_brow", 17, 5),
    ("left_brow", 22, 5),
    ("nose_bridge", 27, 4),
    ("nose_base", 31, 5),
    ("right_eye", 36, 6),
    ("left_eye", 42, 6),
    ("mouth_outer", 48, 12),
    ("mouth_inner", 60, 8),
]

# The face outline: jaw 0..16, then back over the brows (26..22, 21..17) to 0.
OUTLINE = list(range(17)) + list(range(26, 21, -1)) + list(range(21, 16, -1))

# ---------------------------------------------------------------- curated triangles
# Subject's right half (image left); each list is mirrored onto the other half.
SKIN_RIGHT = [
    # between the brow and the upper eyelid
    (0, 17, 36), (17, 18, 36), (18, 37, 36), (18, 19, 37), (19, 38, 37), (19, 20, 38),
    (20, 21, 38), (21, 39, 38),
    # glabella side (between brow, inner eye corner and the top of the nose)
    (21, 27, 39),
    # under the eye and the cheek
    (0, 36, 1), (36, 41, 1), (41, 2, 1), (41, 31, 2), (41, 40, 31), (40, 39, 31),
    (31, 48, 2), (48, 3, 2), (48, 4, 3), (48, 5, 4),
    # between the nostrils and the upper lip
    (31, 49, 48), (31, 50, 49), (31, 32, 50), (32, 33, 50), (33, 51, 50),
    # chin
    (48, 59, 5), (59, 6, 5), (59, 58, 6), (58, 7, 6), (58, 8, 7), (58, 57, 8),
    # upper lip (outer 48-51 to inner 60-62)
    (48, 49, 60), (49, 61, 60), (49, 50, 61), (50, 51, 61), (51, 62, 61),
    # lower lip (outer 48, 59-57 to inner 60, 67-66)
    (48, 60, 59), (60, 67, 59), (67, 58, 59), (67, 66, 58), (66, 57, 58),
]  # fmt: skip
SKIN_MIDLINE = [(21, 22, 27)]
EYES_RIGHT = [(36, 37, 41), (37, 40, 41), (37, 38, 40), (38, 39, 40)]
NOSE_RIGHT = [(39, 27, 28), (39, 28, 29), (39, 29, 31), (29, 30, 31), (30, 32, 31), (30, 33, 32)]
MOUTH_RIGHT = [(60, 61, 67), (61, 62, 67), (62, 66, 67)]

SEGMENTS = {  # segment name -> (right-half triangles, midline triangles)
    "skin": (SKIN_RIGHT, SKIN_MIDLINE),
    "eyes": (EYES_RIGHT, []),
    "nose": (NOSE_RIGHT, []),
    "mouth": (MOUTH_RIGHT, []),
}


# ---------------------------------------------------------------- building
def reference_points() -> np.ndarray:
    """(68, 2) float64: the symmetric reference shape (see the module docstring)."""
    p = np.asarray(ASTRONAUT_DLIB, dtype=np.float64)
    mirror = np.asarray(MIRROR)
    p = p - p.mean(0)
    # the mirror image, rotated onto the shape (orthogonal Procrustes), then the average
    m = p * [-1.0, 1.0]
    m = m[mirror]
    u, _, vt = np.linalg.svd(p.T @ m)
    p = (p + m @ (u @ vt).T) / 2
    # level the eyes
    d = p[42:48].mean(0) - p[36:42].mean(0)
    a = -np.arctan2(d[1], d[0])
    rot = np.array([[np.cos(a), -np.sin(a)], [np.sin(a), np.cos(a)]])
    p = p @ rot.T
    # now exactly symmetric about x = 0
    p = (p + (p * [-1.0, 1.0])[mirror]) / 2
    size = float((p.max(0) - p.min(0)).mean())
    p = p * (200.0 / size)
    p = p - (p.min(0) + p.max(0)) / 2 + 128.0
    p = np.round(p, 2)
    p[mirror == np.arange(68), 0] = 128.0  # midline points exactly on the axis
    return p + 0.0  # no negative zeros


def _mirror(tris: list[tuple[int, int, int]]) -> list[tuple[int, int, int]]:
    return [tuple(MIRROR[i] for i in t) for t in tris]


def _orient(tri: tuple[int, int, int], pts: np.ndarray) -> list[int]:
    a, b, c = (pts[i] for i in tri)
    area = (b[0] - a[0]) * (c[1] - a[1]) - (c[0] - a[0]) * (b[1] - a[1])
    if area == 0:
        raise SystemExit(f"triangle {tri} is degenerate on the reference shape")
    return list(tri) if area > 0 else [tri[0], tri[2], tri[1]]


def build() -> dict:
    """The template as a dict in the format of ``Template.to_dict``."""
    pts = reference_points()
    triangles: list[list[int]] = []
    segments: dict[str, list[int]] = {}
    for name, (right, mid) in SEGMENTS.items():
        tris = right + _mirror(right) + mid
        start = len(triangles)
        triangles += [_orient(t, pts) for t in tris]
        segments[name] = list(range(start, len(triangles)))
    names, groups = [], {}
    for group, first, count in PARTS:
        names += [f"{group}_{k}" for k in range(count)]
        groups[group] = list(range(first, first + count))
    return {
        "format": "studio-template",
        "version": 1,
        "name": "ibug68",
        "description": (
            "iBUG/300-W 68-point face markup (points 36-41 are the subject's right eye, image "
            "left). Hand-curated mesh over the face up to the brows, eyes and inner mouth "
            "included; segments skin, eyes, nose, mouth. Made by tools/make_ibug68_template.py."
        ),
        "point_names": names,
        "triangles": triangles,
        "segments": segments,
        "groups": groups,
        "outline": OUTLINE,
        "reference_points": pts.tolist(),
    }


def to_json_text(d: dict) -> str:
    """JSON with one triangle / point per line: readable diffs, same bytes every run."""
    rows = []
    for key, value in d.items():
        if key in ("triangles", "reference_points"):
            inner = ",\n".join("    " + json.dumps(v) for v in value)
            rows.append(f'  "{key}": [\n{inner}\n  ]')
        elif isinstance(value, dict):
            inner = ",\n".join(f"    {json.dumps(k)}: {json.dumps(v)}" for k, v in value.items())
            rows.append(f'  "{key}": {{\n{inner}\n  }}')
        else:
            rows.append(f"  {json.dumps(key)}: {json.dumps(value)}")
    return "{\n" + ",\n".join(rows) + "\n}\n"


# ---------------------------------------------------------------- picture and checks
SEGMENT_COLOURS = {  # RGB
    "skin": (255, 190, 120),
    "eyes": (90, 170, 255),
    "nose": (120, 230, 120),
    "mouth": (240, 80, 160),
}
SEGMENT_ALPHA = {"skin": 0.2, "eyes": 0.55, "nose": 0.45, "mouth": 0.6}


def render(d: dict, path: Path) -> None:
    """The mesh in segment colours over the astronaut's face (dlib points), upscaled 5x."""
    import io

    import cv2
    from PIL import Image  # scikit-image depends on Pillow
    from skimage import data

    from studio.io.atomic import write_bytes_atomic

    img = data.astronaut()
    pts = np.asarray(ASTRONAUT_DLIB, dtype=np.float64)
    x0, y0, x1, y1 = 160, 70, 290, 195
    s = 5
    crop = cv2.resize(img[y0:y1, x0:x1], None, fx=s, fy=s, interpolation=cv2.INTER_CUBIC)
    q = (pts - [x0, y0] + 0.5) * s - 0.5  # pixel centres stay pixel centres
    qi = np.round(q * 16).astype(np.int32)  # 4 fractional bits for cv2's shift=4
    tris = np.asarray(d["triangles"])
    out = crop.astype(np.float32)
    for name, idx in d["segments"].items():
        mask = np.zeros(crop.shape[:2], np.uint8)
        for t in tris[idx]:
            cv2.fillPoly(mask, [qi[t]], 255, cv2.LINE_AA, shift=4)
        a = (mask.astype(np.float32) / 255 * SEGMENT_ALPHA[name])[..., None]
        out = out * (1 - a) + np.float32(SEGMENT_COLOURS[name]) * a
    out = np.round(out).astype(np.uint8)
    for t in tris:
        cv2.polylines(out, [qi[t]], True, (255, 255, 255), 1, cv2.LINE_AA, shift=4)
    for p in qi:
        cv2.circle(out, (int(p[0]), int(p[1])), 2 * 16, (200, 0, 0), -1, cv2.LINE_AA, shift=4)
    # legend
    y = 22
    for name, col in SEGMENT_COLOURS.items():
        n = len(d["segments"][name])
        cv2.rectangle(out, (10, y - 13), (26, y + 3), col, -1)
        cv2.putText(out, f"{name} ({n})", (32, y), cv2.FONT_HERSHEY_SIMPLEX, 0.5, (255, 255, 255),
                    1, cv2.LINE_AA)  # fmt: skip
        y += 22
    # a 256-colour palette keeps the picture small in the repository (about 150 kB)
    pal = Image.fromarray(out).quantize(256, Image.Quantize.MEDIANCUT, dither=Image.Dither.NONE)
    buf = io.BytesIO()
    pal.save(buf, "PNG", optimize=True)
    write_bytes_atomic(path, buf.getvalue())


def check_dlib() -> int:
    """Re-run dlib's predictor on the astronaut; 0 if it gives ``ASTRONAUT_DLIB``."""
    import importlib.util

    import dlib
    from skimage import data

    spec = importlib.util.find_spec("face_recognition_models")
    model = Path(spec.submodule_search_locations[0]) / "models"
    pred = dlib.shape_predictor(str(model / "shape_predictor_68_face_landmarks.dat"))
    img = data.astronaut()
    rects = dlib.get_frontal_face_detector()(img, 1)
    face = max(rects, key=lambda r: r.area())
    got = [(p.x, p.y) for p in pred(img, face).parts()]
    diff = np.abs(np.asarray(got) - np.asarray(ASTRONAUT_DLIB)).max()
    print(f"dlib {dlib.__version__}: largest difference from ASTRONAUT_DLIB {diff} px")
    return 0 if diff == 0 else 1


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--render", action="store_true", help=f"also write {OUT_PNG.name}")
    ap.add_argument("--check-dlib", action="store_true", help="re-measure ASTRONAUT_DLIB")
    args = ap.parse_args(argv)
    if args.check_dlib:
        return check_dlib()
    sys.path.insert(0, str(ROOT))
    from studio.core.template import Template
    from studio.io.atomic import write_text_atomic

    d = build()
    t = Template.from_dict(d)  # validates indices and the segment partition
    write_text_atomic(OUT_JSON, to_json_text(d))
    print(f"{OUT_JSON.relative_to(ROOT)}: {t.n_points} points, {len(t.triangles)} triangles, "
          + ", ".join(f"{k} {len(v)}" for k, v in t.segments.items()))  # fmt: skip
    if args.render:
        render(d, OUT_PNG)
        print(f"{OUT_PNG.relative_to(ROOT)}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
