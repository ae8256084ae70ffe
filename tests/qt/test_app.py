"""``studio --demo --screenshot FILE`` and the other ways to start the window."""

from __future__ import annotations

import argparse
import os
import subprocess
import sys

import numpy as np
import pytest


def read_png(path):
    import cv2

    img = cv2.imread(str(path), cv2.IMREAD_COLOR)
    assert img is not None, f"{path} is not a PNG"
    return img


def test_options_from_a_list_or_a_namespace():
    from studio.qt.app import _options, add_arguments

    o = _options(["--demo", "--screenshot", "x.png"])
    assert o.demo and o.project is None and str(o.screenshot) == "x.png"
    o = _options(["my.studio.json"])
    assert str(o.project) == "my.studio.json" and not o.demo and o.screenshot is None
    ns = add_arguments(argparse.ArgumentParser()).parse_args(["--demo"])
    assert _options(ns).demo
    assert _options(argparse.Namespace(command=None)).project is None  # a CLI namespace


def test_demo_screenshot_shows_every_panel_with_content(qapp, stub_demo, tmp_path):
    from studio.qt.app import main

    shot = tmp_path / "shot.png"
    assert main(argparse.Namespace(demo=True, screenshot=str(shot), project=None)) == 0
    img = read_png(shot)
    h, w = img.shape[:2]
    assert w >= 1000 and h >= 650
    assert img.std() > 20  # not blank
    # the labelling canvas (left) shows the frame: many distinct colours there
    left = img[100 : h - 200, 50 : w // 2]
    assert len(np.unique(left.reshape(-1, 3), axis=0)) > 1000


def test_a_project_argument_opens_it(qapp, stub_demo_dir, tmp_path):
    from studio.qt.app import main

    shot = tmp_path / "p.png"
    assert main([str(stub_demo_dir / "demo.studio.json"), "--screenshot", str(shot)]) == 0
    assert read_png(shot).std() > 20
    assert main([str(tmp_path / "missing.studio.json"), "--screenshot", str(shot)]) == 1


@pytest.mark.slow
def test_the_window_starts_in_its_own_process_offscreen(tmp_path):
    shot = tmp_path / "first-run.png"
    env = dict(os.environ, QT_QPA_PLATFORM="offscreen", XDG_STATE_HOME=str(tmp_path))
    r = subprocess.run(
        [sys.executable, "-m", "studio.qt.app", "--screenshot", str(shot)],
        capture_output=True,
        text=True,
        timeout=120,
        env=env,
    )
    assert r.returncode == 0, r.stderr
    img = read_png(shot)
    assert img.shape[1] >= 1000 and img.shape[0] >= 650 and img.std() > 5
