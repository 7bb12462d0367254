"""The native Open3D window under Xvfb: it opens on a dataset, draws points, boxes and the panel with the
metrics, and the screenshot of the window shows them."""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from drive_factory import write_tiny_dataset
from PIL import Image

from app import colormap

REPO = Path(__file__).resolve().parent.parent
SCREEN = "1400x860x24"  # app.desktop.WINDOW_SIZE


@pytest.mark.skipif(shutil.which("xvfb-run") is None, reason="xvfb-run is not installed (apt-get install xvfb)")
def test_desktop_window_under_xvfb(tmp_path):
    root, drive = write_tiny_dataset(tmp_path, n_scenes=1, n_keyframes=2)
    shot = tmp_path / "desktop.png"
    cmd = ["xvfb-run", "-a", "-s", f"-screen 0 {SCREEN}", sys.executable, "main.py", "desktop",
           "--dataroot", str(root), "--version", drive.version, "--preset", "tiny", "--random-init", "--frame", "1",
           "--screenshot", str(shot), "--quit-after", "150"]
    env = dict(os.environ, PYTHONPATH=str(REPO) + os.pathsep + os.environ.get("PYTHONPATH", ""))
    r = subprocess.run(cmd, cwd=REPO, env=env, capture_output=True, text=True, timeout=240)
    assert r.returncode == 0, r.stderr[-3000:]
    assert shot.exists(), r.stderr[-3000:]
    img = np.asarray(Image.open(shot).convert("RGB")).astype(int)
    assert img.shape[:2] == (860, 1400)
    scene, panel = img[:, :1000], img[:, 1100:]
    assert len(np.unique(scene.reshape(-1, 3), axis=0)) > 20, "the 3D view is blank"
    assert (panel.mean(axis=2) < 80).mean() > 0.5, "the side panel (dark theme) is missing"
    assert (panel.mean(axis=2) > 180).sum() > 500, "the panel shows no text"
    gt = (np.abs(scene - np.array(colormap.GT_COLOR)).sum(axis=2) < 90).sum()
    assert gt > 30, "no ground-truth box pixels in the 3D view"
    assert "desktop screenshot" in r.stderr
