"""Colour maps as 256-entry uint8 lookup tables (matplotlib's, sampled once) and fixed palettes."""

from __future__ import annotations

from functools import lru_cache

import matplotlib
import numpy as np


LUT_SIZE = 256

# Fixed colours of the drawing (RGB uint8), shared by the web viewer, the PNGs and the desktop window.
# Boxes take the Okabe-Ito palette (Okabe & Ito 2008, "Color Universal Design"), whose eight colours stay
# apart under protan, deutan and tritan colour blindness: A is the warm pair (orange, and vermillion for
# what only A found), B the cool pair (blue, and sky blue for what only B found), GT bluish green, and the
# radar reddish purple (a red would sit beside vermillion for protan and deutan eyes).
GT_COLOR = (0, 158, 115)  # ground truth: Okabe-Ito bluish green
PRED_COLOR = (230, 159, 0)  # predictions (A): Okabe-Ito orange
PRED_B_COLOR = (0, 114, 178)  # the compare (B) setting's predictions: Okabe-Ito blue
ONLY_A_COLOR = (213, 94, 0)  # found only under setting A: Okabe-Ito vermillion (drawn thicker)
ONLY_B_COLOR = (86, 180, 233)  # found only under setting B: Okabe-Ito sky blue (drawn thicker)
RADAR_COLOR = (204, 121, 167)  # radar points and their velocity arrows: Okabe-Ito reddish purple
COLOR_NAMES = {GT_COLOR: "bluish green", PRED_COLOR: "orange", PRED_B_COLOR: "blue", ONLY_A_COLOR: "vermillion",
               ONLY_B_COLOR: "sky blue", RADAR_COLOR: "reddish purple"}  # what the panels' text calls them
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
