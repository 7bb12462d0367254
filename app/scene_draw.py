"""What a frame looks like in 3D: point colours, box wireframes, labels, radar arrows, the ego vehicle.

The geometry functions are pure numpy (the offscreen renderer and the desktop viewer reuse them); the
`draw_*` functions put it into a viser scene under fixed node names, always in the LiDAR frame with
float32 positions (viser's float16 default would quantise 50 m coordinates to ~3 cm). All boxes of one
kind go into ONE `add_line_segments` node: thousands of scene nodes make the browser stutter.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from app import colormap
from app.client_state import ColorMode
from lirafusion.data.frame import Boxes, Frame
from lirafusion.data.schema import LIDAR, RADAR
from lirafusion.data.sensors import RADAR_CHANNELS
from lirafusion.geometry import BOX_EDGES, box_corners, invert_transform, transform_points, yaw_to_quaternion

# Scene node names (the tests look them up).
NODE_LIDAR = "/points/lidar"
NODE_RADAR = "/points/radar"
NODE_RADAR_VELOCITY = "/points/radar_velocity"
NODE_BOXES = "/boxes"  # + "/gt", "/pred", "/pred_b", "/only_a", "/only_b"
NODE_LABELS = "/labels"  # + "/gt/<i>", "/pred/<i>", ...
NODE_PICKED = "/picked"  # the clicked box's label (app.box_pick)
NODE_VELOCITY = "/velocity"  # + "/pred", "/pred_b": predicted velocity arrows
NODE_EGO = "/ego"
NODE_GATE_GROUND = "/gates/ground"

# Segments per box: 12 edges, one heading line (top-face centre to the front edge), the front face's
# two diagonals (an "X" that tells the front from the back at a glance).
SEGMENTS_PER_BOX = 15
# Height colouring range in the LiDAR frame (m): the ground sits ~1.8 m below the sensor on the nuScenes
# roof mount (calibrated_sensor LIDAR_TOP z = 1.84 m); +2 m covers cars and most trucks.
HEIGHT_RANGE_M = (-2.5, 2.0)
# nuScenes intensity is 0..255 but most returns are below ~100; clipping there keeps contrast.
INTENSITY_DISPLAY_MAX = 100.0
# Radar velocity arrows show where a return would be this many seconds later.
RADAR_ARROW_HORIZON_S = 1.0
RADAR_ARROW_MIN_SPEED_MPS = 0.2  # slower returns are static clutter: no arrow (mmdet3d's "moving" speed)
RADAR_ARROW_HEAD_M = 0.5
RADAR_ARROW_HEAD_ANGLE_RAD = np.deg2rad(25.0)
RADAR_POINT_SIZE_FACTOR = 4.0  # radar points are sparse: draw them larger than LiDAR points
# Labels are one scene node each, and a far pedestrian's label covers the near cars': each kind labels its
# MAX_LABELS boxes nearest the sensor (its score breaks ties), the rest are boxes only.
MAX_LABELS = 12
# Screen pixels, not metres: viser draws world-unit lines twice (an alpha-blended antialiasing skirt), a
# quarter of a frame's software-WebGL time with the demo's boxes (docs/design.md §4, "where a toggle's time
# goes"); 2 px also reads better from the default 30 m camera than 4 cm did (about 1 px there).
BOX_LINE_WIDTH_PX = 2.0
LABEL_HEIGHT_OFFSET_M = 0.3
# The nuScenes ego vehicle is a Renault Zoe: 4.084 x 1.730 x 1.562 m (manufacturer's data), its ego frame
# origin the rear axle on the ground; the rear overhang (~0.66 m) puts the body centre 1.38 m ahead.
EGO_LWH_M = (4.084, 1.730, 1.562)
EGO_CENTER_IN_EGO_M = (4.084 / 2 - 0.66, 0.0, 1.562 / 2)


# ----- pure geometry -----


def point_colors(frame: Frame, mode: ColorMode) -> np.ndarray:
    """(N, 3) uint8 colours of the frame's LiDAR points."""
    pts = frame.lidar
    if mode is ColorMode.HEIGHT:
        return colormap.apply(LIDAR.col(pts, "z"), *HEIGHT_RANGE_M, name="viridis")
    if mode is ColorMode.INTENSITY:
        return colormap.apply(LIDAR.col(pts, "intensity"), 0.0, INTENSITY_DISPLAY_MAX, name="inferno")
    if mode is ColorMode.SWEEP_TIME:
        dt = LIDAR.col(pts, "dt")
        return colormap.apply(dt, 0.0, max(float(dt.max(initial=0.0)), 1e-3), name="plasma")
    if mode is ColorMode.SENSOR:
        return np.broadcast_to(np.array(colormap.LIDAR_SENSOR_COLOR, np.uint8), (len(pts), 3)).copy()
    raise ValueError(f"unknown colour mode {mode!r}")


def radar_colors(frame: Frame, mode: ColorMode) -> np.ndarray:
    """(M, 3) uint8: one colour per radar sensor in "sensor" mode, else the radar colour."""
    if mode is ColorMode.SENSOR:
        return colormap.RADAR_CHANNEL_COLORS[np.clip(frame.radar_channel, 0, len(RADAR_CHANNELS) - 1)]
    return np.broadcast_to(np.array(colormap.RADAR_COLOR, np.uint8), (len(frame.radar), 3)).copy()


def radar_arrows(frame: Frame, horizon_s: float = RADAR_ARROW_HORIZON_S) -> np.ndarray:
    """(M, 2, 3) float32 start/end of each radar return's compensated velocity arrow."""
    r = frame.radar
    start = RADAR.cols(r, "x", "y", "z").astype(np.float32)
    vel = np.zeros_like(start)
    vel[:, :2] = RADAR.cols(r, "vx_comp", "vy_comp")
    return np.stack([start, start + vel * horizon_s], axis=1)


def radar_arrow_segments(frame: Frame, horizon_s: float = RADAR_ARROW_HORIZON_S) -> np.ndarray:
    """(3K, 2, 3) float32 line segments of the moving returns' arrows: shaft and two head barbs each.

    Line segments, not viser's mesh arrows: a few hundred mesh arrows cost the browser seconds per frame
    in software WebGL (measured: 12 s vs 3 s per frame step with the demo data, benchmarks/bench_app.py).
    """
    return arrow_segments(radar_arrows(frame, horizon_s), RADAR_ARROW_MIN_SPEED_MPS * horizon_s)


def velocity_arrows(boxes: Boxes, horizon_s: float = RADAR_ARROW_HORIZON_S) -> np.ndarray:
    """(N, 2, 3) float32 start/end of each box's predicted velocity arrow: from its top centre to where the
    top centre would be `horizon_s` later (the radar arrows' horizon, so the two compare at a glance)."""
    start = boxes.center.astype(np.float32).copy()
    start[:, 2] += 0.5 * boxes.lwh[:, 2]
    vel = np.zeros_like(start)
    vel[:, :2] = np.nan_to_num(boxes.velocity[:, :2]) if len(boxes) else 0.0
    return np.stack([start, start + vel * horizon_s], axis=1)


def velocity_arrow_segments(boxes: Boxes, horizon_s: float = RADAR_ARROW_HORIZON_S) -> np.ndarray:
    """(3K, 2, 3) float32 arrows of the boxes predicted to move (above the radar arrows' speed floor)."""
    return arrow_segments(velocity_arrows(boxes, horizon_s), RADAR_ARROW_MIN_SPEED_MPS * horizon_s)


def arrow_segments(a: np.ndarray, min_length: float) -> np.ndarray:
    """(3K, 2, 3) float32 shaft and two head barbs of each (start, end) arrow in `a` at least `min_length` long
    in xy."""
    d = a[:, 1] - a[:, 0]
    length = np.linalg.norm(d[:, :2], axis=1)
    keep = length >= min_length
    a, d, length = a[keep], d[keep], length[keep]
    if not len(a):
        return np.zeros((0, 2, 3), np.float32)
    u = d / length[:, None]
    head = np.minimum(RADAR_ARROW_HEAD_M, 0.5 * length)[:, None]
    c, s = np.cos(RADAR_ARROW_HEAD_ANGLE_RAD), np.sin(RADAR_ARROW_HEAD_ANGLE_RAD)
    left = np.stack([c * u[:, 0] - s * u[:, 1], s * u[:, 0] + c * u[:, 1], np.zeros(len(u))], axis=1)
    right = np.stack([c * u[:, 0] + s * u[:, 1], -s * u[:, 0] + c * u[:, 1], np.zeros(len(u))], axis=1)
    tip = a[:, 1]
    segs = np.stack([a, np.stack([tip, tip - head * left], 1), np.stack([tip, tip - head * right], 1)], axis=1)
    return segs.reshape(-1, 2, 3).astype(np.float32)


def box_segments(boxes: Boxes) -> np.ndarray:
    """(N * SEGMENTS_PER_BOX, 2, 3) float32 line segments of box wireframes with heading marks."""
    n = len(boxes)
    if n == 0:
        return np.zeros((0, 2, 3), np.float32)
    c = box_corners(boxes.center, boxes.lwh, boxes.yaw)  # (N, 8, 3); 0-1 bottom front, 4-5 top front
    edges = c[:, BOX_EDGES]  # (N, 12, 2, 3)
    top_centre = c[:, 4:8].mean(axis=1)
    front_top_mid = 0.5 * (c[:, 4] + c[:, 5])
    heading = np.stack([top_centre, front_top_mid], axis=1)[:, None]  # (N, 1, 2, 3)
    diagonals = np.stack([np.stack([c[:, 0], c[:, 5]], 1), np.stack([c[:, 1], c[:, 4]], 1)], axis=1)
    return np.concatenate([edges, heading, diagonals], axis=1).reshape(-1, 2, 3).astype(np.float32)


def box_label_texts(boxes: Boxes) -> list[str]:
    names = boxes.label_names()
    if boxes.scores is None:
        return names
    return [f"{n} {s:.2f}" for n, s in zip(names, boxes.scores)]


# Where each kind's labels sit, so a GT box's label and its prediction's never overprint: ground truth
# above the box (text rising from its top), slot A's prediction below it (text hanging from its bottom),
# slot B's at mid-height (text running right). (height fraction of the box from its centre, metres beyond
# that, viser anchor).
LABEL_PLACEMENT: dict[str, tuple[float, float, str]] = {
    "gt": (0.5, LABEL_HEIGHT_OFFSET_M, "bottom-center"),
    "pred": (-0.5, -LABEL_HEIGHT_OFFSET_M, "top-center"),
    "pred_b": (0.0, 0.0, "center-left"),
}


def label_positions(boxes: Boxes, kind: str = "gt") -> np.ndarray:
    """(N, 3) float32 anchor points of `kind`'s labels (see LABEL_PLACEMENT): above the top centre for
    ground truth, under the bottom centre for predictions."""
    frac, offset, _ = LABEL_PLACEMENT.get(kind, LABEL_PLACEMENT["gt"])
    p = boxes.center.copy()
    p[:, 2] += frac * boxes.lwh[:, 2] + offset
    return p.astype(np.float32)


def label_anchor(kind: str) -> str:
    return LABEL_PLACEMENT.get(kind, LABEL_PLACEMENT["gt"])[2]


def ego_box_in_lidar(frame: Frame) -> Boxes:
    """The ego vehicle's body as one box in the frame's LiDAR coordinates (from its calibration)."""
    ego_to_lidar = invert_transform(frame.lidar_to_ego)
    centre = transform_points(ego_to_lidar, np.array([EGO_CENTER_IN_EGO_M]))
    yaw = np.arctan2(ego_to_lidar[1, 0], ego_to_lidar[0, 0])
    return Boxes(centre, np.array([EGO_LWH_M]), np.array([yaw]), np.zeros((1, 2)), np.zeros(1, np.int64))


# Chase view (web viewer's start camera and the PNG's 3D view), relative to the ego in the LiDAR frame.
CHASE_BACK_M = 28.0
CHASE_UP_M = 20.0
CHASE_AHEAD_M = 12.0


def ego_forward(frame: Frame) -> np.ndarray:
    """The ego's +x (forward) as a unit xy direction in the LiDAR frame. nuScenes' LIDAR_TOP is mounted
    turned by ~90 degrees, so this is about the LiDAR's +y."""
    fwd = frame.lidar_to_ego[:3, :3].T @ np.array([1.0, 0.0, 0.0])
    fwd[2] = 0.0
    return fwd / max(float(np.linalg.norm(fwd)), 1e-9)


def chase_view(frame: Frame) -> tuple[np.ndarray, np.ndarray]:
    """(eye, target): behind and above the ego, looking ahead."""
    fwd = ego_forward(frame)
    return -CHASE_BACK_M * fwd + np.array([0.0, 0.0, CHASE_UP_M]), CHASE_AHEAD_M * fwd


TOP_HEIGHT_M = 70.0  # the top-down camera's height: the 50 m around the ego fill the view
TOP_AHEAD_M = 10.0  # its centre, ahead of the ego: more road ahead than behind


def top_view(frame: Frame) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(eye, target, up): straight down on the ego from above, its forward up the screen."""
    fwd = ego_forward(frame)
    target = TOP_AHEAD_M * fwd + np.array([0.0, 0.0, ground_z(frame)])
    return target + np.array([0.0, 0.0, TOP_HEIGHT_M]), target, fwd


def ground_z(frame: Frame) -> float:
    """Height of the ground under the ego in the LiDAR frame: minus the sensor's mounting height."""
    return float(-frame.lidar_to_ego[2, 3])


def filter_boxes(boxes: Boxes, score_threshold: float | None, classes: frozenset[str] | None) -> Boxes:
    """Boxes above the score threshold (when they have scores) and of the chosen classes."""
    return boxes.select(filter_mask(boxes, score_threshold, classes))


def filter_mask(boxes: Boxes, score_threshold: float | None, classes: frozenset[str] | None) -> np.ndarray:
    """(N,) bool: the rows `filter_boxes` keeps."""
    keep = np.ones(len(boxes), bool)
    if score_threshold is not None and boxes.scores is not None:
        keep &= boxes.scores >= score_threshold
    if classes is not None:
        wanted = np.array([c in classes for c in boxes.classes], dtype=bool)
        keep &= wanted[boxes.labels] if len(boxes) else keep
    return keep


# ----- viser drawing -----


@dataclass
class DrawCounts:
    """What a draw call put into the scene (the tests compare these with the node contents)."""

    segments: int = 0
    labels: int = 0
    arrows: int = 0  # predicted velocity arrows


def draw_points(scene, frame: Frame, mode: ColorMode, point_size: float, show_radar: bool, show_arrows: bool) -> None:
    scene.add_point_cloud(
        NODE_LIDAR, LIDAR.cols(frame.lidar, "x", "y", "z").astype(np.float32), point_colors(frame, mode),
        point_size=point_size, precision="float32", point_shape="square", point_shading="flat",
    )
    if show_radar and len(frame.radar):
        scene.add_point_cloud(
            NODE_RADAR, RADAR.cols(frame.radar, "x", "y", "z").astype(np.float32), radar_colors(frame, mode),
            point_size=point_size * RADAR_POINT_SIZE_FACTOR, precision="float32", point_shape="diamond",
            point_shading="flat",
        )
    else:
        scene.remove_by_name(NODE_RADAR)
    arrows = radar_arrow_segments(frame) if show_radar and show_arrows else np.zeros((0, 2, 3), np.float32)
    if len(arrows):
        scene.add_line_segments(NODE_RADAR_VELOCITY, arrows, colormap.RADAR_COLOR, thickness=BOX_LINE_WIDTH_PX,
                                thickness_units="screen")
    else:
        scene.remove_by_name(NODE_RADAR_VELOCITY)


def draw_boxes(scene, kind: str, boxes: Boxes, color: tuple[int, int, int], labels: bool,
               node: str | None = None, visible: bool = True) -> DrawCounts:
    """One line-segment node for all `boxes` (`node`, by default `/boxes/<kind>`) and one label per box
    (`/labels/<kind>/i`, see `draw_labels`)."""
    node = node or f"{NODE_BOXES}/{kind}"
    if labels:
        n_labels = draw_labels(scene, kind, boxes)
    else:
        scene.remove_by_name(f"{NODE_LABELS}/{kind}")
        n_labels = 0
    if len(boxes) == 0:
        scene.remove_by_name(node)
        return DrawCounts()
    seg = box_segments(boxes)
    scene.add_line_segments(node, seg, color, thickness=BOX_LINE_WIDTH_PX, thickness_units="screen", visible=visible)
    return DrawCounts(len(seg), n_labels)


def draw_labels(scene, kind: str, boxes: Boxes) -> int:
    """`kind`'s labels (`/labels/<kind>/i`) for its MAX_LABELS boxes nearest the sensor; none for no boxes."""
    label_root = f"{NODE_LABELS}/{kind}"
    scene.remove_by_name(label_root)
    if len(boxes) == 0:
        return 0
    order = label_order(boxes)[:MAX_LABELS]
    texts = box_label_texts(boxes)
    pos = label_positions(boxes, kind)
    anchor = label_anchor(kind)
    scene.add_frame(label_root, show_axes=False)
    for j, i in enumerate(order):
        scene.add_label(f"{label_root}/{j}", texts[i], position=tuple(pos[i]), anchor=anchor,
                        font_screen_scale=0.8)
    return len(order)


def label_order(boxes: Boxes) -> np.ndarray:
    """Box indices nearest the sensor first (xy distance); among equals, the higher score first."""
    dist = np.round(np.hypot(boxes.center[:, 0], boxes.center[:, 1]), 1)
    score = boxes.scores if boxes.scores is not None else np.zeros(len(boxes))
    return np.lexsort((-score, dist))


def draw_velocities(scene, kind: str, boxes: Boxes, color: tuple[int, int, int], node: str | None = None,
                    visible: bool = True) -> int:
    """The boxes' predicted velocity arrows as one line-segment node (`node`, by default `/velocity/<kind>`);
    the arrows drawn."""
    node = node or f"{NODE_VELOCITY}/{kind}"
    seg = velocity_arrow_segments(boxes)
    if not len(seg):
        scene.remove_by_name(node)
        return 0
    scene.add_line_segments(node, seg, color, thickness=BOX_LINE_WIDTH_PX, thickness_units="screen", visible=visible)
    return len(seg) // 3


def clear_boxes(scene, kind: str) -> None:
    scene.remove_by_name(f"{NODE_BOXES}/{kind}")
    scene.remove_by_name(f"{NODE_LABELS}/{kind}")
    scene.remove_by_name(f"{NODE_VELOCITY}/{kind}")


def draw_ego(scene, frame: Frame) -> None:
    ego = ego_box_in_lidar(frame)
    scene.add_box(
        NODE_EGO, color=colormap.EGO_COLOR, dimensions=tuple(float(v) for v in ego.lwh[0]),
        wxyz=tuple(float(v) for v in yaw_to_quaternion(ego.yaw[0])), position=tuple(float(v) for v in ego.center[0]),
        opacity=0.35,
    )


def legend_html() -> str:
    """The legend: a coloured swatch and a name per drawn element."""

    def sw(rgb, text):
        return (f'<span style="display:inline-block;width:12px;height:12px;margin-right:4px;'
                f'background:rgb{tuple(rgb)};vertical-align:middle"></span>{text}')

    items = [
        sw(colormap.GT_COLOR, "ground truth"), sw(colormap.PRED_COLOR, "prediction (A)"),
        sw(colormap.PRED_B_COLOR, "prediction (B, compare)"), sw(colormap.ONLY_A_COLOR, "found only by A"),
        sw(colormap.ONLY_B_COLOR, "found only by B"), sw(colormap.RADAR_COLOR, "radar + velocity (1 s)"),
        sw(colormap.EGO_COLOR, "ego vehicle"),
    ]
    return ('<div style="font-size:12px;line-height:1.6">' + "<br>".join(items)
            + "<br>box X marks the front face; the top line points along the heading; an arrow from a "
            "prediction's top is its predicted velocity (1 s), beside the radar's</div>")
