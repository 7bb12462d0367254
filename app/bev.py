"""A bird's-eye-view picture of a frame (numpy + OpenCV, no GPU): points, radar, boxes with headings.

Used by the headless `render` (the BEV PNG), the web viewer's A/B compare panel and the benchmarks.
The raster is exact and known (`BevView.to_pixels`), which is what lets the tests check that box
pixels land where the boxes are. +x (forward) points right, +y (left) points up.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from app import colormap
from app.scene_draw import HEIGHT_RANGE_M, ego_box_in_lidar
from lirafusion.data.frame import Boxes, Frame
from lirafusion.data.schema import LIDAR, RADAR
from lirafusion.geometry import bev_corners

# The paper's detection range is +-51.2 m (docs/design.md §1); the view shows all of it.
DEFAULT_EXTENT_M = 51.2
DEFAULT_SIZE_PX = 800
BOX_THICKNESS_PX = 2
RADAR_RADIUS_PX = 3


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
    """A set of boxes to draw in one colour, optionally thicker (highlights)."""

    boxes: Boxes
    color: tuple[int, int, int]
    thickness: int = BOX_THICKNESS_PX


def _splat(img: np.ndarray, pix: np.ndarray, colors: np.ndarray) -> None:
    """Write one pixel per point (vectorized); later points overwrite earlier ones."""
    h, w = img.shape[:2]
    ij = np.round(pix).astype(np.int64)
    ok = (ij[:, 0] >= 0) & (ij[:, 0] < w) & (ij[:, 1] >= 0) & (ij[:, 1] < h)
    img[ij[ok, 1], ij[ok, 0]] = colors[ok]


def draw_boxes(img: np.ndarray, view: BevView, layer: BoxLayer) -> None:
    b = layer.boxes
    if not len(b):
        return
    corners = bev_corners(b.center, b.lwh, b.yaw)  # (N, 4, 2): FL, FR, RR, RL
    pix = view.to_pixels(corners.reshape(-1, 2)).reshape(-1, 4, 2)
    polys = [np.round(p).astype(np.int32) for p in pix]
    cv2.polylines(img, polys, True, layer.color, layer.thickness, cv2.LINE_AA)
    centre = view.to_pixels(b.center[:, :2])
    front = 0.5 * (pix[:, 0] + pix[:, 1])
    for c, f in zip(np.round(centre).astype(np.int32), np.round(front).astype(np.int32)):  # boxes, not points
        cv2.line(img, tuple(int(v) for v in c), tuple(int(v) for v in f), layer.color, layer.thickness, cv2.LINE_AA)


def render_bev(
    frame: Frame, layers: list[BoxLayer], view: BevView = BevView(), show_radar: bool = True, title: str = ""
) -> np.ndarray:
    """(size, size, 3) uint8 RGB: LiDAR points by height, radar points, the ego, and the box layers."""
    img = np.full((view.size_px, view.size_px, 3), colormap.BACKGROUND_RGB, np.uint8)
    pts = frame.lidar
    order = np.argsort(LIDAR.col(pts, "z"), kind="stable")  # low points first: roofs stay on top
    pts = pts[order]
    _splat(img, view.to_pixels(LIDAR.cols(pts, "x", "y")),
           colormap.apply(LIDAR.col(pts, "z"), *HEIGHT_RANGE_M, name="viridis"))
    ego = ego_box_in_lidar(frame)
    draw_boxes(img, view, BoxLayer(ego, colormap.EGO_COLOR, 2))
    if show_radar and len(frame.radar):
        for p in np.round(view.to_pixels(RADAR.cols(frame.radar, "x", "y"))).astype(np.int32):  # <= a few hundred
            cv2.circle(img, (int(p[0]), int(p[1])), RADAR_RADIUS_PX, colormap.RADAR_COLOR, -1, cv2.LINE_AA)
    for layer in layers:
        draw_boxes(img, view, layer)
    if title:
        cv2.putText(img, title, (8, 20), cv2.FONT_HERSHEY_SIMPLEX, 0.55, (0, 0, 0), 1, cv2.LINE_AA)
    return img
