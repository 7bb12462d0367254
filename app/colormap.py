"""Colour maps as 256-entry uint8 lookup tables (matplotlib's, sampled once) and fixed palettes."""

from __future__ import annotations

from functools import lru_cache

import matplotlib
import numpy as np


LUT_SIZE = 256

# Fixed colours of the drawing (RGB uint8), shared by the web viewer, the PNGs and the desktop window.
GT_COLOR = (40, 200, 70)  # ground truth: green
PRED_COLOR = (255, 140, 0)  # predictions: orange
PRED_B_COLOR = (60, 160, 255)  # the compare (B) setting's predictions: blue
ONLY_A_COLOR = (255, 0, 200)  # found only under setting A: magenta
ONLY_B_COLOR = (0, 230, 230)  # found only under setting B: cyan
RADAR_COLOR = (230, 30, 30)  # radar points and velocity arrows: red
LIDAR_SENSOR_COLOR = (170, 170, 170)  # LiDAR points in "sensor" colouring
EGO_COLOR = (90, 90, 110)
BACKGROUND_RGB = (255, 255, 255)
# One colour per radar sensor (tab10 order) for "sensor" colouring.
RADAR_CHANNEL_COLORS = np.array(
    [(214, 39, 40), (255, 127, 14), (148, 103, 189), (140, 86, 75), (227, 119, 194)], dtype=np.uint8
)


@lru_cache(maxsize=8)
def lut(name: str = "viridis") -> np.ndarray:
    """(256, 3) uint8 samples of a matplotlib colour map."""
    cmap = matplotlib.colormaps[name]
    return (np.asarray(cmap(np.linspace(0.0, 1.0, LUT_SIZE)))[:, :3] * 255.0 + 0.5).astype(np.uint8)


def apply(values: np.ndarray, vmin: float, vmax: float, name: str = "viridis") -> np.ndarray:
    """Values -> (..., 3) uint8 colours, linear between vmin and vmax, clipped; NaN maps to vmin."""
    v = np.asarray(values, dtype=np.float32)
    span = max(float(vmax) - float(vmin), 1e-12)
    idx = np.nan_to_num((v - vmin) / span * (LUT_SIZE - 1), nan=0.0)
    return lut(name)[np.clip(idx, 0, LUT_SIZE - 1).astype(np.int32)]
