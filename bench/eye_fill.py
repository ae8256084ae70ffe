"""How sharp an opened eye is: the video render's eye fill before and after the labelled
frames' patches (issue 8, point 2).

Where a gain opens an eye wider than the frame's (a blink half opened at gain 0.5, an open
eye widened at 1.5), the video render blends in a fill: before, the model's own eye (a PCA
of twenty frames at the base frame's resolution, soft); after, the nearest open-eyed
labelled frame's own pixels, shape-normalised at about their native resolution
(:mod:`studio.core.fill_patches`). On the exports of bench/bench_realism.py (the same
clip, track and gains; *before* from a model file without patches, which renders as the
studio did, *after* from the same model rebuilt with them) this prints, per gain, the
unseen frames whose fill weight passes 0.5 in an eye (the drawn eye's area over the
tracked eye's, through the renderer's smoothstep) and the fine-detail energy (difference of
Gaussians at 1 and 2 px of the grey image, as bench_realism's sharpness) inside those
drawn eyes, over the source's inside its open eyes (unseen frames with the tracked eye
at least as open as its median): 1 is as sharp as the frame's own open eye.

With ``--crops DIR`` it also writes 1:1 crops (source / before / after) of the eye with the
highest fill weight and of the widest drawn mouth at each gain.

Run:  .venv/bin/python bench/eye_fill.py --clip speaker-e \\
          --after /tmp/realism-cache-C --after-tag fill \\
          --before /tmp/realism-cache-C0 --before-tag before [--gains 0.5,1.5,2] [--crops DIR]
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import cv2
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))

import realdata as R  # noqa: E402
import realism_data as D  # noqa: E402
from bench_realism import dog_energy  # noqa: E402
from lip_edges import drawn_shapes  # noqa: E402

from studio.core.fill_patches import nearest_patches as fpm_nearest  # noqa: E402

EYES = ((36, 42), (42, 48))
MOUTH = slice(48, 68)


def eye_area(points: np.ndarray, eye: tuple[int, int]) -> float:
    p = points[eye[0] : eye[1]]
    x, y = p[:, 0], p[:, 1]
    return 0.5 * abs(float(np.dot(x, np.roll(y, -1)) - np.dot(y, np.roll(x, -1))))


def fill_weight(tracked: np.ndarray, drawn: np.ndarray, eye: tuple[int, int]) -> float:
    from studio.core.render_video import FILL_REGULARISER, FILL_STRETCH, smoothstep
    from studio.core.template import face_size

    eps = (FILL_REGULARISER * face_size(tracked)) ** 2
    s = (eye_area(drawn, eye) + eps) / (eye_area(tracked, eye) + eps)
    lo, hi = FILL_STRETCH
    return float(smoothstep(np.asarray((s - lo) / (hi - lo))))


def eye_mask(points: np.ndarray, eye: tuple[int, int], shape) -> np.ndarray:
    m = np.zeros(shape[:2], np.uint8)
    poly = np.round(points[eye[0] : eye[1]] * 16).astype(np.int32)
    cv2.fillPoly(m, [poly], 1, shift=4)
    return cv2.erode(m, np.ones((3, 3), np.uint8)).astype(bool)


def crop(img: np.ndarray, centre: np.ndarray, size: tuple[int, int]) -> np.ndarray:
    w, h = size
    x0 = int(np.clip(round(centre[0] - w / 2), 0, img.shape[1] - w))
    y0 = int(np.clip(round(centre[1] - h / 2), 0, img.shape[0] - h))
    return img[y0 : y0 + h, x0 : x0 + w]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--clip", default="speaker-e")
    ap.add_argument("--after", type=Path, required=True, help="the cache with the new model")
    ap.add_argument("--after-tag", required=True)
    ap.add_argument("--before", type=Path, required=True)
    ap.add_argument("--before-tag", required=True)
    ap.add_argument("--gains", default="0.5,1.5")
    ap.add_argument("--crops", type=Path, default=None)
    ap.add_argument("--min-weight", type=float, default=0.5, help="an eye counts as filled")
    args = ap.parse_args()
    from studio.io.model_file import load_model
    from studio.pipeline.track_csv import read_track_csv

    print(R.machine())
    clip = D.Clip(args.clip, workdir=args.after)
    model = load_model(clip.model_path)
    print(
        f"{clip.stem}: model {clip.model_path} (fill patches: "
        f"{None if model.fill_patches is None else model.fill_patches.scale}x)"
    )
    track = read_track_csv(clip.track_path)
    t = clip.test[np.isfinite(track.points[clip.test, 0, 0])]
    # the source's open eyes: unseen frames with the tracked eye at least its median open
    ref = []
    for eye in EYES:
        a = np.array([eye_area(track.points[i], eye) for i in t])
        opened = t[a >= np.median(a)]
        e = [
            dog_energy(clip.frames[i], eye_mask(track.points[i], eye, clip.frames[i].shape))
            for i in opened
        ]
        ref.append(float(np.mean(e)))
    print(f"source, open eyes: fine-detail energy {ref[0]:.2f} / {ref[1]:.2f} (right / left)")
    if args.crops is not None:
        args.crops.mkdir(parents=True, exist_ok=True)
    for g in (float(v) for v in args.gains.split(",")):
        name = f"{clip.stem}.video.g{g:g}.mp4"
        paths = {
            "before": args.before / clip.stem / f"exports-{args.before_tag}" / name,
            "after": args.after / clip.stem / f"exports-{args.after_tag}" / name,
        }
        if not all(p.exists() for p in paths.values()):
            print(f"gain {g:g}: no exports ({', '.join(str(p) for p in paths.values())})")
            continue
        drawn = drawn_shapes(model, paths["after"].with_suffix(".params.csv"), len(clip.frames))
        ok = t[np.isfinite(drawn[t, 0, 0])]
        w = np.array([[fill_weight(track.points[i], drawn[i], e) for e in EYES] for i in ok])
        mw = args.min_weight
        filled = [(i, k) for n, i in enumerate(ok) for k in range(2) if w[n, k] > mw]
        frames = {k: R.read_frames(p)[0] for k, p in paths.items()}
        line = (
            f"gain {g:g}: {len(filled)} eyes of {len(ok)} unseen frames filled (weight > "
            f"{mw:g}; {int((w > 0).sum())} with any fill, the most {w.max():.2f})"
        )
        if filled:
            for k in ("before", "after"):
                e = [
                    dog_energy(frames[k][i], eye_mask(drawn[i], EYES[j], clip.frames[i].shape))
                    / ref[j]
                    for i, j in filled
                ]
                line += f"; {k}: eye sharpness {np.mean(e):.3f} (median {np.median(e):.3f})"
        print(line, flush=True)
        if model.fill_patches is not None:
            # which labelled frame fills each eye, frame after frame (all frames, in order)
            from studio.core.fill_patches import PatchFill, aligned

            pf = PatchFill(model, ["right_eye", "left_eye"])
            seq = np.flatnonzero(np.isfinite(drawn[:, 0, 0]) & np.isfinite(track.points[:, 0, 0]))
            for j, eye in enumerate(EYES):
                name = ("right_eye", "left_eye")[j]
                part = pf.parts[name]
                lead, runs, prev_i, switches, pairs = [], 0, None, 0, 0
                for i in seq:
                    if fill_weight(track.points[i], drawn[i], eye) <= 0:
                        prev_i = None
                        continue
                    tgt = aligned(drawn[i], pf.base_points, pf.stable)
                    top = fpm_nearest(tgt, pf.candidates, part["idx"], part["prior"])[0][0]
                    if prev_i is not None and i == prev_i + 1:
                        pairs += 1
                        switches += int(top != lead[-1])
                    else:
                        runs += 1
                    lead.append(top)
                    prev_i = i
                print(
                    f"  {name}: {len(lead)} frames with fill in {runs} runs; the leading labelled "
                    f"frame changes {switches} times in {pairs} consecutive pairs "
                    f"({len(set(lead))} different frames)"
                )
        if args.crops is None:
            continue
        fs = R.face_size(track.points[ok[0]])
        if w.max() > 0:
            n = int(np.argmax(w.max(axis=1)))
            i, j = int(ok[n]), int(np.argmax(w[n]))
            c = drawn[i][EYES[j][0] : EYES[j][1]].mean(0)
            size = (int(0.45 * fs) // 2 * 2, int(0.25 * fs) // 2 * 2)
            tiles = [crop(clip.frames[i], c, size)] + [
                crop(frames[k][i], c, size) for k in ("before", "after")
            ]
            out = args.crops / f"{clip.stem}.eye.g{g:g}.f{i}.png"
            cv2.imwrite(str(out), cv2.cvtColor(np.concatenate(tiles, 1), cv2.COLOR_RGB2BGR))
            print(f"  eye crop: frame {i}, weight {w[n, j]:.2f} -> {out}")
        op = np.array([np.linalg.norm(drawn[i][66] - drawn[i][62]) for i in ok])
        i = int(ok[int(np.argmax(op))])
        c = drawn[i][MOUTH].mean(0)
        size = (int(0.55 * fs) // 2 * 2, int(0.45 * fs) // 2 * 2)
        tiles = [crop(clip.frames[i], c, size)] + [
            crop(frames[k][i], c, size) for k in ("before", "after")
        ]
        out = args.crops / f"{clip.stem}.mouth.g{g:g}.f{i}.png"
        cv2.imwrite(str(out), cv2.cvtColor(np.concatenate(tiles, 1), cv2.COLOR_RGB2BGR))
        print(f"  mouth crop: frame {i} (drawn opening {op.max():.1f} px) -> {out}")
        del frames
    print("\n" + R.machine().replace("machine:", "machine at the end:"))


if __name__ == "__main__":
    main()
