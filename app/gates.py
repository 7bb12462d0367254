"""The middle fusion's gates as pictures: one channel, the channel mean, a grid of the most different
channels, a colour bar, and the whole set as one summary image (the headless `render` writes it).

Gates are sigmoids, so every image uses the fixed range [0, 1]: colours mean the same across frames,
channels, modalities and the two gate modes. Gate maps are indexed (row = BEV y, column = BEV x) with
row 0 at the smallest y (the head's `BevGrid`); images are flipped so +y is up and +x right, the way the
BEV view and the 3D scene's top view show the LiDAR frame.
"""

from __future__ import annotations

import cv2
import numpy as np

from app import colormap
from app.client_state import GateModality, GateView
from app.prediction import GateArrays

GATE_RANGE = (0.0, 1.0)  # sigmoid output
GATE_COLORMAP = "viridis"
GRID_CHANNELS = 8  # channels in the "most different" grid
TILE_PX = 128  # each grid tile, pixels
PANEL_PX = 256  # the single-map panel, pixels
COLORBAR_WIDTH_PX = 60
TEXT_COLOR = (20, 20, 20)


def gate_tensor(gates: GateArrays, modality: GateModality, scale: int) -> np.ndarray:
    """(C, H, W) gates of one modality at one scale, with a clear error for a bad scale."""
    maps = gates.lidar if GateModality(modality) is GateModality.LIDAR else gates.radar
    if not 0 <= scale < len(maps):
        raise ValueError(f"gate scale {scale} out of range: this model has {len(maps)} scales")
    return maps[scale]


def is_channel_constant(g: np.ndarray) -> bool:
    return g.shape[0] == 1


def channel_mean(g: np.ndarray) -> np.ndarray:
    return g.mean(axis=0)


def most_different_channels(g: np.ndarray, k: int = GRID_CHANNELS) -> np.ndarray:
    """Indices of the k channels whose maps differ most (mean |g_c - channel mean|) from the mean map."""
    if g.shape[0] <= 1:
        return np.arange(g.shape[0])
    dev = np.abs(g - g.mean(axis=0, keepdims=True)).mean(axis=(1, 2))
    return np.argsort(-dev, kind="stable")[:k]


def colorize(m: np.ndarray, size_px: int | None = None) -> np.ndarray:
    """(H, W) gate map -> (H', W', 3) uint8, +y up, nearest-neighbour scaled so the long side is size_px."""
    img = colormap.apply(np.flipud(m), *GATE_RANGE, name=GATE_COLORMAP)
    if size_px is not None and max(m.shape) != size_px:
        s = size_px / max(m.shape)
        img = cv2.resize(img, (max(1, round(m.shape[1] * s)), max(1, round(m.shape[0] * s))), interpolation=cv2.INTER_NEAREST)
    return np.ascontiguousarray(img)


def _put_text(img: np.ndarray, text: str, org: tuple[int, int], scale: float = 0.4, color=TEXT_COLOR) -> None:
    cv2.putText(img, text, org, cv2.FONT_HERSHEY_SIMPLEX, scale, color, 1, cv2.LINE_AA)


def colorbar(height_px: int, width_px: int = COLORBAR_WIDTH_PX) -> np.ndarray:
    """A vertical colour bar over GATE_RANGE (top = 1) with tick labels, white background."""
    img = np.full((height_px, width_px, 3), 255, np.uint8)
    bar_w = max(8, width_px // 3)
    v = np.linspace(GATE_RANGE[1], GATE_RANGE[0], height_px)[:, None]
    img[:, :bar_w] = colormap.apply(np.repeat(v, bar_w, axis=1), *GATE_RANGE, name=GATE_COLORMAP)
    for frac in (0.0, 0.25, 0.5, 0.75, 1.0):
        y = int(round((1 - frac) * (height_px - 1)))
        img[y, bar_w : bar_w + 4] = TEXT_COLOR
        _put_text(img, f"{frac:.2f}", (bar_w + 6, min(max(y + 4, 10), height_px - 2)), 0.35)
    return img


def with_colorbar(img: np.ndarray) -> np.ndarray:
    return np.concatenate([img, colorbar(img.shape[0])], axis=1)


def grid_image(g: np.ndarray, k: int = GRID_CHANNELS, tile_px: int = TILE_PX, cols: int = 4) -> np.ndarray:
    """The channel mean then the k most different channels as labelled tiles (one tile when C = 1)."""
    tiles, names = [], []
    if is_channel_constant(g):
        tiles.append(g[0])
        names.append("single gate (channel-constant)")
    else:
        tiles.append(channel_mean(g))
        names.append("channel mean")
        for c in most_different_channels(g, k):
            tiles.append(g[c])
            names.append(f"channel {int(c)}")
    cols = min(cols, len(tiles))
    rows = (len(tiles) + cols - 1) // cols
    label_h = 16
    out = np.full((rows * (tile_px + label_h), cols * tile_px, 3), 255, np.uint8)
    for i, (m, name) in enumerate(zip(tiles, names)):
        r, c = divmod(i, cols)
        y0, x0 = r * (tile_px + label_h), c * tile_px
        t = colorize(m, tile_px)
        out[y0 + label_h : y0 + label_h + t.shape[0], x0 : x0 + t.shape[1]] = t
        _put_text(out, name, (x0 + 3, y0 + 12), 0.38)
    return out


def panel_image(gates: GateArrays, modality: GateModality, scale: int, view: GateView, channel: int) -> tuple[np.ndarray, str]:
    """The web viewer's gate panel for one modality and scale, with its colour bar, and a caption."""
    g = gate_tensor(gates, modality, scale)
    view = GateView(view)
    mod = GateModality(modality).value
    if is_channel_constant(g):
        img = colorize(g[0], PANEL_PX)
        caption = f"{mod} gate, scale {scale}: one map (channel-constant), {g.shape[1]}x{g.shape[2]}"
    elif view is GateView.MEAN:
        img = colorize(channel_mean(g), PANEL_PX)
        caption = f"{mod} gate, scale {scale}: mean of {g.shape[0]} channels"
    elif view is GateView.CHANNEL:
        c = int(np.clip(channel, 0, g.shape[0] - 1))
        img = colorize(g[c], PANEL_PX)
        caption = f"{mod} gate, scale {scale}: channel {c} of {g.shape[0]}"
    else:
        img = grid_image(g, tile_px=PANEL_PX // 2, cols=3)
        caption = f"{mod} gate, scale {scale}: mean and the {min(GRID_CHANNELS, g.shape[0])} most different channels"
    return with_colorbar(img), caption


def summary_image(gates: GateArrays, tile_px: int = TILE_PX) -> np.ndarray:
    """Every modality and scale: each row a labelled `grid_image`, one shared colour bar (for PNG export)."""
    rows = []
    for modality in (GateModality.LIDAR, GateModality.RADAR):
        for s in range(gates.num_scales):
            g = gate_tensor(gates, modality, s)
            grid = grid_image(g, tile_px=tile_px, cols=1 + GRID_CHANNELS if g.shape[0] > 1 else 1)
            head = np.full((20, grid.shape[1], 3), 255, np.uint8)
            _put_text(head, f"{modality.value} gates, scale {s}: {g.shape[0]} x {g.shape[1]} x {g.shape[2]}", (3, 15), 0.45)
            rows.append(np.concatenate([head, grid], axis=0))
    width = max(r.shape[1] for r in rows)
    rows = [np.pad(r, ((0, 0), (0, width - r.shape[1]), (0, 0)), constant_values=255) for r in rows]
    return with_colorbar(np.concatenate(rows, axis=0))


def ground_image(gates: GateArrays, modality: GateModality, scale: int) -> np.ndarray:
    """The channel mean (or single map) as an RGB image to drape on the ground plane, +y up."""
    g = gate_tensor(gates, modality, scale)
    return colorize(g[0] if is_channel_constant(g) else channel_mean(g))
