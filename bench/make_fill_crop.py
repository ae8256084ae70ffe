"""The fill's picture for docs: 1:1 crops (source / before / after) stacked into one PNG.

The tiles are bench/eye_fill.py's ``--crops`` files (each a row of three 1:1 crops); this
stacks the given ones, each row on a white band with a 4 px gap, without scaling.

Run:  .venv/bin/python bench/make_fill_crop.py OUT.png ROW.png [ROW.png ...]
"""

from __future__ import annotations

import sys
from pathlib import Path

import cv2
import numpy as np


def main() -> None:
    if len(sys.argv) < 3:
        raise SystemExit(__doc__)
    out, rows = Path(sys.argv[1]), [cv2.imread(p) for p in sys.argv[2:]]
    if any(r is None for r in rows):
        raise SystemExit("a row could not be read")
    gap = 4
    width = max(r.shape[1] + 2 * gap for r in rows)
    bands = []
    for r in rows:
        band = np.full((r.shape[0] + gap, width, 3), 255, np.uint8)
        band[gap // 2 : gap // 2 + r.shape[0], gap : gap + r.shape[1]] = r
        bands.append(band)
    img = np.concatenate(bands, 0)
    cv2.imwrite(str(out), img, [cv2.IMWRITE_PNG_COMPRESSION, 9])
    print(f"{out}: {img.shape[1]} x {img.shape[0]} px")


if __name__ == "__main__":
    main()
