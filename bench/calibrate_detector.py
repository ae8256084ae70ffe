"""Calibrate the face-box -> iBUG-68 shape placement used by studio.core.detect.

For frames of the videos in ../shared/data/video, label 68 points with dlib's predictor
(iBUG-300W convention), detect faces with OpenCV's Haar cascade and dlib's HOG detector,
and measure, for each detector, where the shape's centroid lies relative to the box centre
and how big the shape (face size: mean of bounding-box width and height) is, in units of
the box width. Prints the medians (the constants stored in ``detect.BOX_CALIBRATION``) and
their spread.

Run: .venv/bin/python bench/calibrate_detector.py [--step 5]
"""

from __future__ import annotations

import argparse
import importlib.util
import sys
from pathlib import Path

import numpy as np

from studio.core.detect import detect_faces
from studio.core.template import face_size
from studio.io.video import VideoReader

VIDEO_DIR = Path(__file__).resolve().parents[2] / "shared" / "data" / "video"


def predictor_path() -> Path:
    spec = importlib.util.find_spec("face_recognition_models")
    if spec is None or not spec.submodule_search_locations:
        sys.exit("face_recognition_models is not installed")
    return (
        Path(spec.submodule_search_locations[0])
        / "models"
        / "shape_predictor_68_face_landmarks.dat"
    )


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--step", type=int, default=5)
    args = ap.parse_args()
    import dlib

    pred = dlib.shape_predictor(str(predictor_path()))
    rows: dict[str, list] = {"haar": [], "dlib": []}
    for video in sorted(VIDEO_DIR.glob("*.mp4")):
        with VideoReader(video) as rd:
            for i, _, grey in rd.frames(grey=True):
                if i % args.step:
                    continue
                boxes = {m: detect_faces(grey, method=m) for m in rows}
                if not len(boxes["dlib"]):
                    continue
                x, y, w, h = boxes["dlib"][0]
                r = dlib.rectangle(int(x), int(y), int(x + w), int(y + h))
                pts = np.array([[p.x, p.y] for p in pred(grey, r).parts()], float)
                c, fs = pts.mean(0), face_size(pts)
                for m, b in boxes.items():
                    for bx, by, bw, bh in b:
                        bc = np.array([bx + bw / 2, by + bh / 2])
                        if np.linalg.norm(bc - c) < 0.3 * fs:  # the same face
                            rows[m].append([(c[0] - bc[0]) / bw, (c[1] - bc[1]) / bw, fs / bw])
                            break
    for m, r in rows.items():
        a = np.asarray(r)
        if not len(a):
            print(f"{m}: no detections")
            continue
        med = np.median(a, 0)
        iqr = np.percentile(a, 75, 0) - np.percentile(a, 25, 0)
        print(
            f"{m}: n={len(a)}  centre_dx={med[0]:+.4f}  centre_dy={med[1]:+.4f}  "
            f"size={med[2]:.4f}   (IQR {iqr[0]:.3f} {iqr[1]:.3f} {iqr[2]:.3f})"
        )


if __name__ == "__main__":
    main()
