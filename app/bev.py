"""A bird's-eye-view picture of a frame (numpy + OpenCV, no GPU): points, radar, boxes with headings and
predicted velocities, the ego with its forward arrow, and metres (edge ticks and a scale bar).

Used by the headless `render` (the BEV PNG), the web viewer's A/B compare panel and the benchmarks.
The raster is exact and known (`BevView.to_pixels`), which is what lets the tests check that box
pixels land where the boxes are. The LiDAR frame is drawn as it is: +x right, +y up. nuScenes'
LIDAR_TOP is mounted turned by ~90 degrees, so the ego drives about up the image; the forward arrow
(`scene_draw.ego_forward`) says exactly where.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from app import colormap
from app.scene_draw import HEIGHT_RANGE_M, ego_box_in_lidar, ego_forward
from lirafusion.data.frame import Boxes, Frame
from lirafusion.data.schema import LIDAR, RADAR
from lirafusion.geometry import bev_corners

# The paper's detection range is +-51.2 m (docs/design.md §1); the view shows all of it.
DEFAULT_EXTENT_M = 51.2
DEFAULT_SIZE_PX = 800
BOX_THICKNESS_PX = 2
RADAR_RADIUS_PX = 3  # at DEFAULT_SIZE_PX, scaled with the view
# The heading tick runs from the box centre through the middle of its front face and this far beyond it,
# so it pokes out of the box and a box facing backwards reads as such even where boxes overlap.
HEADING_TICK_BEYOND_M = 1.0
VELOCITY_HORIZON_S = 1.0  # a velocity arrow shows where the box would be after this long (the 3D view's)
VELOCITY_MIN_SPEED_MPS = 0.2  # slower predictions get no arrow (the 3D view's radar-arrow threshold)
FORWARD_ARROW_M = 8.0  # the ego's forward arrow, from the ego's centre
EGO_MARKER_RADIUS_PX = 4  # a dot on the LiDAR origin
TICK_STEP_M = 10.0  # edge ticks every 10 m from the LiDAR origin
SCALE_BAR_M = 10.0
MARK_COLOR = (0, 0, 0)  # ticks, scale bar, forward arrow: black on the white background
FONT = cv2.FONT_HERSHEY_SIMPLEX


@dataclass(frozen=True)
class BevView:
    extent_m: float = DEFAULT_EXTENT_M  # half-width of the square view around the LiDAR origin
    size_px: int = DEFAULT_SIZE_PX

    @property
    def m_per_px(self) -> float:
        return 2 * self.extent_m / self.size_px

    def to_pixels(self, xy: np.ndarray) -> np.ndarray:
        """(N, 2) LiDAR-frame metres -> (N, 2) float pixel (col, row)."""
        xy = np.asarray(xy, dtype=np.float64).reshape(-1, 2)
        col = (xy[:, 0] + self.extent_m) / self.m_per_px
        row = (self.extent_m - xy[:, 1]) / self.m_per_px
        return np.stack([col, row], axis=1)


@dataclass
class BoxLayer:
    """A set of boxes to draw in one colour, optionally thicker (highlights) and with velocity arrows."""

    boxes: Boxes
    color: tuple[int, int, int]
    thickness: int = BOX_THICKNESS_PX
    velocity: bool = False  # an arrow per box along its (predicted) velocity, VELOCITY_HORIZON_S long


def _splat(img: np.ndarray, pix: np.ndarray, colors: np.ndarray) -> None:
    """Write one pixel per point (vectorized); later points overwrite earlier ones."""
    h, w = img.shape[:2]
    ij = np.round(pix).astype(np.int64)
    ok = (ij[:, 0] >= 0) & (ij[:, 0] < w) & (ij[:, 1] >= 0) & (ij[:, 1] < h)
    img[ij[ok, 1], ij[ok, 0]] = colors[ok]


def _pt(p: np.ndarray) -> tuple[int, int]:
    return int(round(float(p[0]))), int(round(float(p[1])))


def heading_tick_ends(boxes: Boxes) -> tuple[np.ndarray, np.ndarray]:
    """(N, 2), (N, 2) LiDAR-frame xy: each box's centre and the tick's end beyond its front face."""
    direction = np.stack([np.cos(boxes.yaw), np.sin(boxes.yaw)], axis=1)
    centre = boxes.center[:, :2]
    return centre, centre + direction * (boxes.lwh[:, :1] / 2 + HEADING_TICK_BEYOND_M)


def velocity_arrow_ends(boxes: Boxes, horizon_s: float = VELOCITY_HORIZON_S) -> tuple[np.ndarray, np.ndarray]:
    """Centres and arrow tips (xy) of the boxes moving faster than VELOCITY_MIN_SPEED_MPS (NaN: none)."""
    v = np.nan_to_num(boxes.velocity, nan=0.0)
    moving = np.linalg.norm(v, axis=1) >= VELOCITY_MIN_SPEED_MPS
    centre = boxes.center[moving, :2]
    return centre, centre + v[moving] * horizon_s


def draw_boxes(img: np.ndarray, view: BevView, layer: BoxLayer) -> None:
    """Outlines, a heading tick through the front face, and (optionally) velocity arrows."""
    b = layer.boxes
    if not len(b):
        return
    corners = bev_corners(b.center, b.lwh, b.yaw)  # (N, 4, 2): FL, FR, RR, RL
    pix = view.to_pixels(corners.reshape(-1, 2)).reshape(-1, 4, 2)
    polys = [np.round(p).astype(np.int32) for p in pix]
    cv2.polylines(img, polys, True, layer.color, layer.thickness, cv2.LINE_AA)
    start, end = (view.to_pixels(e) for e in heading_tick_ends(b))
    for s, e in zip(start, end):  # boxes, not points
        cv2.line(img, _pt(s), _pt(e), layer.color, layer.thickness, cv2.LINE_AA)
    if layer.velocity:
        start, tip = (view.to_pixels(e) for e in velocity_arrow_ends(b))
        for s, e in zip(start, tip):
            length = float(np.linalg.norm(e - s))
            cv2.arrowedLine(img, _pt(s), _pt(e), layer.color, layer.thickness // 2 + 1, cv2.LINE_AA,
                            tipLength=min(0.4, 8.0 / max(length, 1.0)))


def draw_ego(img: np.ndarray, view: BevView, frame: Frame) -> None:
    """The ego's body, a dot on the LiDAR origin, and an arrow along the ego's forward direction."""
    ego = ego_box_in_lidar(frame)
    draw_boxes(img, view, BoxLayer(ego, colormap.EGO_COLOR, 2))
    origin = view.to_pixels(np.zeros((1, 2)))[0]
    cv2.circle(img, _pt(origin), EGO_MARKER_RADIUS_PX, MARK_COLOR, -1, cv2.LINE_AA)
    fwd = ego_forward(frame)[:2]
    centre = ego.center[0, :2]
    s, e = view.to_pixels(np.stack([centre, centre + FORWARD_ARROW_M * fwd]))
    cv2.arrowedLine(img, _pt(s), _pt(e), MARK_COLOR, 2, cv2.LINE_AA, tipLength=0.3)
    label = view.to_pixels((centre + (FORWARD_ARROW_M + 2.0) * fwd)[None])[0]
    cv2.putText(img, "forward", (_pt(label)[0] - 24, _pt(label)[1] + 4), FONT, 0.4, MARK_COLOR, 1, cv2.LINE_AA)


def draw_metres(img: np.ndarray, view: BevView) -> None:
    """Ticks every TICK_STEP_M along the bottom and left edges, labelled in metres from the LiDAR origin
    (x along the bottom, y up the left; the unit in the bottom-left corner), and a SCALE_BAR_M scale bar in
    the bottom-right corner. Labels too near a corner are left out, so none overlaps another."""
    n = int(view.extent_m // TICK_STEP_M)
    h, w = img.shape[:2]
    margin_px = 28  # no label this near a corner: the unit, the title and the scale bar live there
    for k in range(-n, n + 1):
        v = k * TICK_STEP_M
        col, row = view.to_pixels(np.array([[v, v]]))[0]
        c, r = int(round(col)), int(round(row))
        cv2.line(img, (c, h - 1), (c, h - 8), MARK_COLOR, 1)
        cv2.line(img, (0, r), (7, r), MARK_COLOR, 1)
        if not k:
            continue
        text = f"{v:+.0f}"
        tw = cv2.getTextSize(text, FONT, 0.35, 1)[0][0]
        if margin_px <= c - tw // 2 and c + tw // 2 <= w - margin_px:
            cv2.putText(img, text, (c - tw // 2, h - 11), FONT, 0.35, MARK_COLOR, 1, cv2.LINE_AA)
        if margin_px <= r <= h - margin_px:
            cv2.putText(img, text, (10, r + 4), FONT, 0.35, MARK_COLOR, 1, cv2.LINE_AA)
    cv2.putText(img, "m", (4, h - 11), FONT, 0.4, MARK_COLOR, 1, cv2.LINE_AA)
    bar = int(round(SCALE_BAR_M / view.m_per_px))
    x1, y = w - 12, h - 30
    cv2.line(img, (x1 - bar, y), (x1, y), MARK_COLOR, 3)
    for x in (x1 - bar, x1):
        cv2.line(img, (x, y - 5), (x, y + 5), MARK_COLOR, 1)
    text = f"{SCALE_BAR_M:.0f} m"
    tw = cv2.getTextSize(text, FONT, 0.4, 1)[0][0]
    cv2.putText(img, text, (x1 - bar // 2 - tw // 2, y - 8), FONT, 0.4, MARK_COLOR, 1, cv2.LINE_AA)


def render_bev(
    frame: Frame, layers: list[BoxLayer], view: BevView = BevView(), show_radar: bool = True, title: str = "",
    metres: bool = True,
) -> np.ndarray:
    """(size, size, 3) uint8 RGB: LiDAR points by height, radar points, the ego and its forward arrow, the box
    layers, and (`metres`) edge ticks and a scale bar."""
    img = np.full((view.size_px, view.size_px, 3), colormap.BACKGROUND_RGB, np.uint8)
    pts = frame.lidar
    order = np.argsort(LIDAR.col(pts, "z"), kind="stable")  # low points first: roofs stay on top
    pts = pts[order]
    _splat(img, view.to_pixels(LIDAR.cols(pts, "x", "y")),
           colormap.apply(LIDAR.col(pts, "z"), *HEIGHT_RANGE_M, name="viridis"))
    radius = max(1, round(RADAR_RADIUS_PX * view.size_px / DEFAULT_SIZE_PX))  # small views: dots, not blobs
    if show_radar and len(frame.radar):
        for p in np.round(view.to_pixels(RADAR.cols(frame.radar, "x", "y"))).astype(np.int32):  # <= a few hundred
            cv2.circle(img, (int(p[0]), int(p[1])), radius, colormap.RADAR_COLOR, -1, cv2.LINE_AA)
    for layer in layers:
        draw_boxes(img, view, layer)
    draw_ego(img, view, frame)
    if metres:
        draw_metres(img, view)
    if title:
        cv2.putText(img, title, (8, 20), FONT, 0.55, (0, 0, 0), 1, cv2.LINE_AA)
    return img
