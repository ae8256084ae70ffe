"""Benchmark: end-to-end face tracking (decoding included), model building, accuracy.

1. A synthetic talking-face video (360 x 288, 500 frames, H.264) with known landmarks:
   build a 68-point model from 20 of its frames (timed), then track every frame with
   :func:`studio.pipeline.track.track_video` (decode + fit, best of 3 runs), side by side with
   (a) a plain reference implementation of the same project-out algorithm (straightforward
   numpy, everything recomputed every iteration, Python loops in the warp update) and
   (b) OpenCV's ``cv2.face.createFacemarkAAM`` trained on the same 20 frames, when this
   OpenCV's Python bindings allow training it.
2. When ../shared/data/video exists: label speaker-a.mp4 with dlib's 68-point predictor,
   build from 20 labelled frames, track all frames from the detector, and report the speed
   and the error against dlib on the frames not used for training, in % of the interocular
   distance (``--all-videos`` does every video there).

Run:  .venv/bin/python bench/bench_track.py [--frames 500] [--all-videos] [--workdir DIR]
The machine is shared: the load average is printed with the figures.
"""

from __future__ import annotations

import argparse
import importlib.util
import sys
import tempfile
import time
from pathlib import Path

import cv2
import numpy as np
from _machine import print_machine

from studio.core.builder import build_aam
from studio.core.model import level_image, scale_points, to_grey
from studio.core.pca import orthonormalise
from studio.core.synthetic import SyntheticFace
from studio.core.template import face_size, load_template
from studio.io.video import VideoReader, VideoWriter
from studio.pipeline.track import track_video

ROOT = Path(__file__).resolve().parents[1]
VIDEO_DIR = ROOT.parent / "shared" / "data" / "video"
H, W, FPS = 288, 360, 25


# ============================================================================ synthetic video


def talking_shape(face: SyntheticFace, i: int) -> np.ndarray:
    """Frame i of a talking, nodding, drifting face (mouth, smile, brows, blinks, pucker)."""
    t = i / FPS
    p = np.array(
        [
            0.5 * max(0.0, np.sin(2 * np.pi * 1.3 * t)),
            0.4 * np.sin(2 * np.pi * 0.4 * t),
            0.4 * np.sin(2 * np.pi * 0.7 * t),
            0.25 * max(0.0, np.sin(2 * np.pi * 0.2 * t)) ** 8,
            0.2 * np.sin(2 * np.pi * 0.25 * t),
        ]
    )
    scale = 144 * (1 + 0.04 * np.sin(0.9 * t))
    centre = (180 + 15 * np.sin(0.8 * t), 144 + 8 * np.cos(0.5 * t))
    return face.shape(p, scale, 4 * np.sin(0.6 * t), centre)


def synthetic_video(workdir: Path, n: int) -> tuple[Path, np.ndarray, SyntheticFace]:
    face = SyntheticFace.create(0)
    truth = np.stack([talking_shape(face, i) for i in range(n)])
    path = workdir / f"talking-{n}.mp4"
    if not path.exists():
        rng = np.random.default_rng(0)
        bg = cv2.GaussianBlur(rng.integers(20, 90, (H, W, 3)).astype(np.uint8), (0, 0), 3)
        with VideoWriter(path, FPS, W, H) as w:
            for pts in truth:
                w.write(face.render(pts, (H, W), bg))
    return path, truth, face


# ============================================================================ reference fitter


class NaiveProjectOut:
    """The same project-out inverse compositional algorithm written plainly: nothing is
    precomputed (gradient, Jacobian, steepest-descent images, project-out basis, Hessian
    are rebuilt every iteration), the whole frame is converted and resized per level, the
    warp is ``BaseFrame.warp`` (float64), and the warp update is Matthews & Baker's
    average over each vertex's triangles with Python loops."""

    def __init__(self, model, n_iterations=(3, 5)):
        self.model = model
        self.n_iterations = n_iterations
        tri = model.template.triangles
        self.ring = [
            [t for t in range(len(tri)) if i in tri[t]] for i in range(len(model.shape.mean))
        ]

    def fit(self, image: np.ndarray, points: np.ndarray) -> np.ndarray:
        model = self.model
        shape = model.shape
        img = to_grey(image)
        pts = np.asarray(points, float)
        tri = model.template.triangles
        for level, n_it in zip(model.fit_levels, self.n_iterations):
            small, f = level_image(img, face_size(pts), level.face_size)
            pl = scale_points(pts, f)
            base = level.base
            for _ in range(n_it):
                A0 = level.appearance.mean[:, 0]
                gy, gx = np.gradient(base.to_image(A0))
                grad = np.stack([base.from_image(gx), base.from_image(gy)], 1)
                basis = np.concatenate([shape.similarity_basis(), shape.components])
                basis = basis.reshape(len(basis), -1, 2)
                dW = np.einsum("mk,pmkd->mpd", base.bary, basis[:, base.pixel_vertices])
                SD = np.einsum("md,mpd->mp", grad, dW)
                A = level.appearance.basis()
                Q = np.concatenate([A, orthonormalise(np.stack([A0, np.ones_like(A0)]), A)])
                SD = SD - Q.T @ (Q @ SD)
                H = SD.T @ SD
                e = base.warp(small, pl).astype(np.float64) - A0
                dp = np.linalg.solve(H, SD.T @ e)
                delta = np.tensordot(dp, basis, 1)
                new = np.empty_like(pl)
                for i in range(len(pl)):
                    acc = np.zeros(2)
                    for t in self.ring[i]:
                        src = np.c_[base.base_points[tri[t]], np.ones(3)]
                        aff = np.linalg.solve(src, pl[tri[t]])  # (3, 2): [x y 1] @ aff
                        acc += np.r_[base.base_points[i] - delta[i], 1.0] @ aff
                    new[i] = acc / max(len(self.ring[i]), 1)
                sp, q = shape.project(new)
                pl = shape.instance(np.clip(sp, -3.5, 3.5), q)
            pts = (pl + 0.5) / f - 0.5
        return pts


def track_naive(video: Path, model, init: np.ndarray, n: int) -> tuple[float, np.ndarray]:
    fitter = NaiveProjectOut(model)
    out = []
    pts = init
    t0 = time.perf_counter()
    with VideoReader(video) as rd:
        for _, _, grey in rd.frames(0, n, grey=True):
            pts = fitter.fit(grey, pts)
            out.append(pts)
    return n / (time.perf_counter() - t0), np.stack(out)


# ============================================================================ OpenCV's AAM


def opencv_aam(images: list[np.ndarray], shapes: list[np.ndarray], video: Path, truth, n: int):
    """Train cv2.face's AAM on the frames and track; or say why it cannot be done."""
    if not hasattr(cv2, "face") or not hasattr(cv2.face, "createFacemarkAAM"):
        return "not run: this OpenCV has no cv2.face (opencv-contrib) module"
    fm = cv2.face.createFacemarkAAM()
    missing = [a for a in ("addTrainingSample", "training") if not hasattr(fm, a)]
    if missing:
        return (
            f"not run: in OpenCV {cv2.__version__}'s Python bindings createFacemarkAAM() "
            f"returns a plain {type(fm).__name__} (methods: "
            f"{', '.join(a for a in dir(fm) if not a.startswith('_'))}); the training "
            f"methods {', '.join(missing)} are not wrapped, so the model cannot be trained "
            "on these frames from Python (only loadModel of a model trained in C++), and no "
            "pre-trained AAM ships with OpenCV"
        )
    t0 = time.perf_counter()  # pragma: no cover - not reachable with OpenCV 5.1's bindings
    for img, pts in zip(images, shapes):
        fm.addTrainingSample(cv2.cvtColor(img, cv2.COLOR_RGB2GRAY), pts.astype(np.float32))
    fm.training()
    train_s = time.perf_counter() - t0
    errs = []
    t0 = time.perf_counter()
    with VideoReader(video) as rd:
        for i, _, grey in rd.frames(0, n, grey=True):
            lo, hi = truth[i].min(0), truth[i].max(0)
            box = np.array([[*lo, *(hi - lo)]], np.int32)
            ok, lm = fm.fit(grey, box)
            if ok:
                errs.append(
                    np.linalg.norm(np.asarray(lm[0]).reshape(-1, 2) - truth[i], axis=1).mean()
                )
    fps = n / (time.perf_counter() - t0)
    return f"trained in {train_s:.1f} s; {fps:.0f} frames/s; mean error {np.mean(errs):.2f} px"


# ============================================================================ real video


def dlib_labels(video: Path, cache: Path) -> tuple[np.ndarray, float]:
    """dlib 68-point landmarks of every frame (NaN where no face), and dlib's speed."""
    import dlib

    from studio.core.detect import detect_faces

    spec = importlib.util.find_spec("face_recognition_models")
    model_dir = Path(spec.submodule_search_locations[0]) / "models"
    pred = dlib.shape_predictor(str(model_dir / "shape_predictor_68_face_landmarks.dat"))
    out = []
    t0 = time.perf_counter()
    with VideoReader(video) as rd:
        for _, _, grey in rd.frames(grey=True):
            boxes = detect_faces(grey, "dlib", min_size=80)
            if not len(boxes):
                out.append(np.full((68, 2), np.nan))
                continue
            x, y, w, h = boxes[0]
            r = dlib.rectangle(int(x), int(y), int(x + w), int(y + h))
            out.append(np.array([[p.x, p.y] for p in pred(grey, r).parts()], float))
    fps = len(out) / (time.perf_counter() - t0)
    labels = np.stack(out)
    np.save(cache, labels)
    return labels, fps


def real_video(video: Path, workdir: Path, repeats: int) -> None:
    labels, dlib_fps = dlib_labels(video, workdir / f"{video.stem}.dlib.npy")
    found = np.flatnonzero(np.isfinite(labels[:, 0, 0]))
    with VideoReader(video) as rd:
        n, size = rd.n_frames, f"{rd.width}x{rd.height}"
        train = found[np.linspace(0, len(found) - 1, 20).round().astype(int)]
        images = [rd.read(int(i)) for i in train]
    template = load_template("ibug68")
    t0 = time.perf_counter()
    model = build_aam(images, [labels[i] for i in train], template)
    build_s = time.perf_counter() - t0
    best = None
    for _ in range(repeats):
        tr = track_video(video, model)
        if best is None or tr.meta["seconds"] < best.meta["seconds"]:
            best = tr
    test = np.setdiff1d(found, train)
    io = np.array([template.interocular(labels[i]) for i in test])
    err = np.linalg.norm(best.points[test] - labels[test], axis=2).mean(1) / io * 100
    ok = np.isfinite(err)
    print(f"\n{video.name} ({n} frames, {size}; dlib found a face in {len(found)})")
    print(f"  model build from 20 dlib-labelled frames   {build_s:6.2f} s   ({model.summary()})")
    print(
        f"  tracking, end to end (decode + fit)         {n / best.meta['seconds']:6.0f} frames/s"
        f"   (fit alone: median {np.median(best.fit_ms):.2f} ms/frame, mean "
        f"{np.mean(best.fit_ms):.2f} with the detector's start-up; best of {repeats})"
    )
    print(
        f"  frames tracked                              {int(best.success.sum())} of {n}"
        f" (re-initialised {best.meta['n_reinitialised']} times)"
    )
    print(
        f"  error vs dlib, {ok.sum()} non-training frames    mean {err[ok].mean():.2f}%  "
        f"median {np.median(err[ok]):.2f}%  p95 {np.percentile(err[ok], 95):.2f}%  "
        f"max {err[ok].max():.2f}% of the interocular distance"
        + (f"; {int((~ok).sum())} frames lost" if (~ok).any() else "")
    )
    print(f"  (for scale: dlib detect + predict         {dlib_fps:6.0f} frames/s)")


# ============================================================================ main


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--frames", type=int, default=500)
    ap.add_argument(
        "--naive-frames",
        type=int,
        default=100,
        help="frames the reference implementation tracks (it is slow)",
    )
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--all-videos", action="store_true")
    ap.add_argument("--workdir", type=Path, default=None)
    args = ap.parse_args()
    workdir = args.workdir or Path(tempfile.gettempdir()) / "studio-bench-track"
    workdir.mkdir(parents=True, exist_ok=True)
    import av

    print_machine(("pyav", av.__version__))

    n = args.frames
    video, truth, face = synthetic_video(workdir, n)
    train = np.linspace(0, n - 1, 20).round().astype(int)
    with VideoReader(video) as rd:
        images = [rd.read(int(i)) for i in train]
    shapes = [truth[i] for i in train]
    builds = []
    for _ in range(args.repeats):
        t0 = time.perf_counter()
        model = build_aam(images, shapes, face.template)
        builds.append(time.perf_counter() - t0)
    decode = []
    for _ in range(args.repeats):
        t0 = time.perf_counter()
        with VideoReader(video) as rd:
            k = sum(1 for _ in rd.frames(grey=True))
        decode.append(k / (time.perf_counter() - t0))
    # the paper's fitter first, then the default (whose track the comparisons below use)
    by_fitter = {}
    for name in ("paper", "adaptive"):
        tracks = [
            track_video(video, model, init_points=truth[0], fitter=name)
            for _ in range(args.repeats)
        ]
        by_fitter[name] = (min(tracks, key=lambda t: t.meta["seconds"]), tracks)
    best, tracks = by_fitter["adaptive"]
    err = np.linalg.norm(best.points - truth, axis=2).mean(1)
    runs = ", ".join(f"{n / t.meta['seconds']:.0f}" for t in tracks)
    # what the model can represent at best (its shape modes keep 95% of the variance)
    floor = np.array([np.linalg.norm(model.shape.reconstruct(t) - t, axis=1).mean() for t in truth])

    print(f"\nsynthetic talking face: {n} frames, {W}x{H}, H.264; 68-point model from 20 frames")
    print(f"  model: {model.summary()}")
    print(
        f"  model build from 20 frames            {min(builds):6.2f} s (best of {args.repeats}; "
        f"target < 2 s)"
    )
    print(f"  decoding alone (grey)                 {max(decode):6.0f} frames/s")
    print(
        f"  studio tracking (adaptive), e2e       {n / best.meta['seconds']:6.0f} frames/s "
        f"(decode + fit; best of {args.repeats}: "
        f"{runs})"
    )
    print(
        f"    fit alone                           {np.median(best.fit_ms):6.3f} ms/frame median "
        f"({1e3 / np.median(best.fit_ms):.0f} frames/s), mean {np.mean(best.fit_ms):.3f} ms "
        f"(with {best.meta['n_reinitialised']} detector restarts); 3 coarse + 5 fine iterations"
    )
    pb = by_fitter["paper"][0]
    perr = np.linalg.norm(pb.points - truth, axis=2).mean(1)
    print(
        f"  --fitter paper (as published)         {n / pb.meta['seconds']:6.0f} frames/s end to "
        f"end; fit {np.median(pb.fit_ms):.3f} ms/frame median "
        f"({1e3 / np.median(pb.fit_ms):.0f} frames/s); mean {np.nanmean(perr):.3f} px, max "
        f"{np.nanmax(perr):.3f} px"
    )
    print(
        f"    accuracy                            mean {np.nanmean(err):.3f} px, p95 "
        f"{np.nanpercentile(err, 95):.3f} px, max {np.nanmax(err):.3f} px; "
        f"{int(best.success.sum())}/{n} frames tracked"
    )
    print(
        f"    (the model's own floor: its closest shapes are {floor.mean():.3f} px mean, "
        f"{floor.max():.3f} px max from the truth)"
    )

    m = min(args.naive_frames, n)
    naive_fps, naive_pts = track_naive(video, model, truth[0], m)
    nerr = np.linalg.norm(naive_pts - truth[:m], axis=2).mean(1)
    ours = np.linalg.norm(best.points[:m] - truth[:m], axis=2).mean(1)
    print(
        f"  (a) plain reference implementation    {naive_fps:6.1f} frames/s end to end on the "
        f"first {m} frames; mean error {nerr.mean():.3f} px (studio on the same frames "
        f"{ours.mean():.3f} px)"
    )
    print(f"  (b) OpenCV FacemarkAAM                {opencv_aam(images, shapes, video, truth, m)}")

    if VIDEO_DIR.is_dir():
        videos = (
            sorted(VIDEO_DIR.glob("*.mp4")) if args.all_videos else [VIDEO_DIR / "speaker-a.mp4"]
        )
        for v in videos:
            if v.exists():
                real_video(v, workdir, args.repeats)
    else:
        print(f"\n(no real videos: {VIDEO_DIR} does not exist)")
    sys.stdout.flush()


if __name__ == "__main__":
    main()
