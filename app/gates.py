"""The middle fusion's gates as pictures: one channel, the channel mean, a grid of the most different
channels, a colour bar, and the whole set as one summary image (the headless `render` writes it).

Gates are sigmoids, so every image uses the fixed range [0, 1]: colours mean the same across frames,
channels, modalities and the two gate modes. Gate maps are indexed (row = BEV y, column = BEV x) with
row 0 at the smallest y (the head's `BevGrid`); images are flipped so +y is up and +x right, the way the
BEV view and the 3D scene's top view show the LiDAR frame. Given the map's extent (`MapGeometry`, the
model's point range) and the ego's forward direction, every map carries a dot on the ego (the LiDAR
origin), a forward arrow and edge ticks every 10 m; the panel image also labels them in metres.
"""

from __future__ import annotations

import cv2
import numpy as np

from dataclasses import dataclass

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
TICK_STEP_M = 10.0
AXIS_MARGIN_PX = (30, 18)  # (left, bottom) margin of the labelled panel axes
LABEL_STEP_M = 20.0  # axis labels every 20 m (ticks every 10 m) on maps wider than LABEL_STEP_SPAN_M
LABEL_STEP_SPAN_M = 60.0  # narrower maps (the tiny preset's 25.6 m) get a label on every tick
FORWARD_ARROW_FRACTION = 0.12  # the forward arrow's length, as a fraction of the map's width
MARK_COLOR = (255, 255, 255)  # ego dot and arrow: white with a black outline, visible on every viridis colour
OUTLINE_COLOR = (0, 0, 0)


@dataclass(frozen=True)
class MapGeometry:
    """Where a gate map lies in the LiDAR frame (its cells span the model's point range) and which way the
    ego faces (`scene_draw.ego_forward`)."""

    x_range: tuple[float, float]
    y_range: tuple[float, float]
    forward: tuple[float, float] = (0.0, 1.0)

    @classmethod
    def of(cls, point_range, forward=None) -> "MapGeometry | None":
        """From a model's `point_range` (x0, y0, z0, x1, y1, z1); None when it is not known."""
        if point_range is None or len(point_range) < 6:
            return None
        fwd = (0.0, 1.0) if forward is None else (float(forward[0]), float(forward[1]))
        return cls((float(point_range[0]), float(point_range[3])), (float(point_range[1]), float(point_range[4])), fwd)

    def to_pixels(self, xy: np.ndarray, shape: tuple[int, int]) -> np.ndarray:
        """(N, 2) LiDAR-frame metres -> (N, 2) float pixel (col, row) of an (H, W) image of the map, +y up."""
        h, w = shape
        xy = np.asarray(xy, dtype=np.float64).reshape(-1, 2)
        col = (xy[:, 0] - self.x_range[0]) / (self.x_range[1] - self.x_range[0]) * w
        row = (self.y_range[1] - xy[:, 1]) / (self.y_range[1] - self.y_range[0]) * h
        return np.stack([col, row], axis=1)

    def ticks(self, axis: int, step: float = TICK_STEP_M) -> np.ndarray:
        lo, hi = (self.x_range, self.y_range)[axis]
        return np.arange(np.ceil(lo / step) * step, hi + 1e-9, step)


def _ipt(p) -> tuple[int, int]:
    return int(round(float(p[0]))), int(round(float(p[1])))


def annotate_map(img: np.ndarray, geometry: MapGeometry | None) -> np.ndarray:
    """Draw the ego dot, the forward arrow and edge ticks on a colourized map (in place; returned)."""
    if geometry is None:
        return img
    h, w = img.shape[:2]
    for x in geometry.ticks(0):
        c = _ipt(geometry.to_pixels([[x, 0.0]], (h, w))[0])[0]
        cv2.line(img, (c, h - 1), (c, h - 1 - max(3, h // 40)), OUTLINE_COLOR, 1)
    for y in geometry.ticks(1):
        r = _ipt(geometry.to_pixels([[0.0, y]], (h, w))[0])[1]
        cv2.line(img, (0, r), (max(3, w // 40), r), OUTLINE_COLOR, 1)
    origin = geometry.to_pixels(np.zeros((1, 2)), (h, w))[0]
    span = FORWARD_ARROW_FRACTION * (geometry.x_range[1] - geometry.x_range[0])
    tip = geometry.to_pixels(np.array([geometry.forward]) * span, (h, w))[0]
    thick = 1 if w < 200 else 2
    cv2.arrowedLine(img, _ipt(origin), _ipt(tip), OUTLINE_COLOR, thick + 2, cv2.LINE_AA, tipLength=0.35)
    cv2.arrowedLine(img, _ipt(origin), _ipt(tip), MARK_COLOR, thick, cv2.LINE_AA, tipLength=0.35)
    radius = max(2, w // 64)
    cv2.circle(img, _ipt(origin), radius + 1, OUTLINE_COLOR, -1, cv2.LINE_AA)
    cv2.circle(img, _ipt(origin), radius, MARK_COLOR, -1, cv2.LINE_AA)
    return img


def with_axes(img: np.ndarray, geometry: MapGeometry | None) -> np.ndarray:
    """The map with a white margin left and below holding its x / y axes, labelled in metres."""
    if geometry is None:
        return img
    left, bottom = AXIS_MARGIN_PX
    h, w = img.shape[:2]
    out = np.full((h + bottom, w + left, 3), 255, np.uint8)
    out[:h, left:] = img
    span = max(geometry.x_range[1] - geometry.x_range[0], geometry.y_range[1] - geometry.y_range[0])
    step = LABEL_STEP_M if span > LABEL_STEP_SPAN_M else TICK_STEP_M
    for x in geometry.ticks(0, step):
        c = left + _ipt(geometry.to_pixels([[x, 0.0]], (h, w))[0])[0]
        cv2.line(out, (c, h), (c, h + 4), TEXT_COLOR, 1)
        text = f"{x + 0.0:.0f}"  # + 0.0: no "-0"
        tw = cv2.getTextSize(text, cv2.FONT_HERSHEY_SIMPLEX, 0.33, 1)[0][0]
        _put_text(out, text, (min(max(c - tw // 2, left), w + left - tw), h + 14), 0.33)
    for y in geometry.ticks(1, step):
        r = _ipt(geometry.to_pixels([[0.0, y]], (h, w))[0])[1]
        cv2.line(out, (left - 4, r), (left, r), TEXT_COLOR, 1)
        _put_text(out, f"{y + 0.0:.0f}", (1, min(max(r + 4, 9), h - 1)), 0.33)
    _put_text(out, "m", (3, h + 14), 0.33)
    return out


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


def _text_width(text: str, scale: float) -> int:
    return cv2.getTextSize(text, cv2.FONT_HERSHEY_SIMPLEX, scale, 1)[0][0]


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


def grid_image(g: np.ndarray, k: int = GRID_CHANNELS, tile_px: int = TILE_PX, cols: int = 4,
               geometry: MapGeometry | None = None) -> np.ndarray:
    """The channel mean then the k most different channels as labelled tiles (one tile when C = 1), each with
    the ego, its forward arrow and 10 m ticks when the geometry is known."""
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
    width = max(cols * tile_px, _text_width(names[0], 0.38) + 6)  # a single tile's label is wider than it
    out = np.full((rows * (tile_px + label_h), width, 3), 255, np.uint8)
    for i, (m, name) in enumerate(zip(tiles, names)):
        r, c = divmod(i, cols)
        y0, x0 = r * (tile_px + label_h), c * tile_px
        t = annotate_map(colorize(m, tile_px), geometry)
        out[y0 + label_h : y0 + label_h + t.shape[0], x0 : x0 + t.shape[1]] = t
        _put_text(out, name, (x0 + 3, y0 + 12), 0.38)
    return out


def panel_image(gates: GateArrays, modality: GateModality, scale: int, view: GateView, channel: int,
                geometry: MapGeometry | None = None) -> tuple[np.ndarray, str]:
    """The web viewer's gate panel for one modality and scale, with its colour bar and a caption; with the
    geometry, the ego, its forward arrow and axes in metres."""
    g = gate_tensor(gates, modality, scale)
    view = GateView(view)
    mod = GateModality(modality).value

    def single(m: np.ndarray) -> np.ndarray:
        return with_axes(annotate_map(colorize(m, PANEL_PX), geometry), geometry)

    if is_channel_constant(g):
        img = single(g[0])
        caption = f"{mod} gate, scale {scale}: one map (channel-constant), {g.shape[1]}x{g.shape[2]}"
    elif view is GateView.MEAN:
        img = single(channel_mean(g))
        caption = f"{mod} gate, scale {scale}: mean of {g.shape[0]} channels"
    elif view is GateView.CHANNEL:
        c = int(np.clip(channel, 0, g.shape[0] - 1))
        img = single(g[c])
        caption = f"{mod} gate, scale {scale}: channel {c} of {g.shape[0]}"
    else:
        img = grid_image(g, tile_px=PANEL_PX // 2, cols=3, geometry=geometry)
        caption = f"{mod} gate, scale {scale}: mean and the {min(GRID_CHANNELS, g.shape[0])} most different channels"
    if geometry is not None:
        grid = view is GateView.GRID and not is_channel_constant(g)
        caption += f"; white dot: the ego, arrow: forward, {'ticks every 10 m' if grid else 'axes in m'}"
    return with_colorbar(img), caption


def summary_image(gates: GateArrays, tile_px: int = TILE_PX, geometry: MapGeometry | None = None) -> np.ndarray:
    """Every modality and scale: each row a labelled `grid_image`, one shared colour bar (for PNG export); with
    the geometry, a first line saying what the marks on every tile are."""
    grids, heads = [], []
    for modality in (GateModality.LIDAR, GateModality.RADAR):
        for s in range(gates.num_scales):
            g = gate_tensor(gates, modality, s)
            grids.append(grid_image(g, tile_px=tile_px, cols=1 + GRID_CHANNELS if g.shape[0] > 1 else 1,
                                    geometry=geometry))
            heads.append(f"{modality.value} gates, scale {s}: {g.shape[0]} x {g.shape[1]} x {g.shape[2]}")
    notes = []
    if geometry is not None:
        (x0, x1), (y0, y1) = geometry.x_range, geometry.y_range
        notes = [f"each tile: x {x0:.1f}..{x1:.1f} m (right), y {y0:.1f}..{y1:.1f} m (up);",
                 "white dot: the ego, arrow: forward, ticks every 10 m"]
    # As wide as the widest grid or line of text (a channel-constant model's grids are one tile wide).
    width = max([g.shape[1] for g in grids] + [_text_width(t, 0.45) + 6 for t in heads]
                + [_text_width(t, 0.4) + 6 for t in notes])
    rows = []
    for text in notes:
        note = np.full((18, width, 3), 255, np.uint8)
        _put_text(note, text, (3, 13), 0.4)
        rows.append(note)
    for grid, text in zip(grids, heads):
        head = np.full((20, width, 3), 255, np.uint8)
        _put_text(head, text, (3, 15), 0.45)
        rows.append(head)
        rows.append(grid)
    rows = [np.pad(r, ((0, 0), (0, width - r.shape[1]), (0, 0)), constant_values=255) for r in rows]
    return with_colorbar(np.concatenate(rows, axis=0))


def ground_image(gates: GateArrays, modality: GateModality, scale: int) -> np.ndarray:
    """The channel mean (or single map) as an RGB image to drape on the ground plane, +y up."""
    g = gate_tensor(gates, modality, scale)
    return colorize(g[0] if is_channel_constant(g) else channel_mean(g))
