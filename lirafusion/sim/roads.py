"""Road geometry: polylines with arc length, road cross-sections (lanes, bike lane, parking, kerb,
sidewalk) and the three layouts a scene can have (straight, curve, intersection)."""

from __future__ import annotations

from dataclasses import dataclass
from enum import Enum

import numpy as np

# Cross-section numbers. Urban lane widths are 3.0-3.7 m (AASHTO "Green Book"; Singapore LTA
# standard 3.4-3.7 m); a parking lane ~2.4-2.6 m; a bike lane >= 1.5 m (NACTO).
LANE_WIDTH_M = 3.5
BIKE_LANE_WIDTH_M = 1.5
PARKING_LANE_WIDTH_M = 2.5
KERB_HEIGHT_M = 0.15  # a standard 6-inch kerb
# Polylines are sampled this finely so that curves look smooth to a 0.16 deg LiDAR.
PATH_STEP_M = 1.0


@dataclass
class Polyline:
    """A 2D path with cumulative arc length; headings are interpolated between segment midpoints."""

    xy: np.ndarray  # (M, 2)

    def __post_init__(self) -> None:
        self.xy = np.asarray(self.xy, dtype=np.float64).reshape(-1, 2)
        seg = np.diff(self.xy, axis=0)
        self.s = np.concatenate([[0.0], np.cumsum(np.hypot(seg[:, 0], seg[:, 1]))])
        seg_heading = np.unwrap(np.arctan2(seg[:, 1], seg[:, 0]))
        # Heading at vertices: the mean of the adjacent segments (ends take their segment's).
        h = np.empty(len(self.xy))
        h[0], h[-1] = seg_heading[0], seg_heading[-1]
        h[1:-1] = 0.5 * (seg_heading[:-1] + seg_heading[1:])
        self.heading_at_vertex = h
        self._curvature: np.ndarray | None = None

    @property
    def length(self) -> float:
        return float(self.s[-1])

    def at(self, s: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Positions (N, 2) and headings (N,) at arc lengths s (clipped to the path)."""
        s = np.clip(np.asarray(s, dtype=np.float64), 0.0, self.length)
        x = np.interp(s, self.s, self.xy[:, 0])
        y = np.interp(s, self.s, self.xy[:, 1])
        return np.stack([x, y], axis=-1), np.interp(s, self.s, self.heading_at_vertex)

    def curvature_at(self, s: np.ndarray) -> np.ndarray:
        """d heading / d s (1/m), for yaw rates."""
        if self._curvature is None:
            self._curvature = np.gradient(self.heading_at_vertex, self.s) if len(self.s) > 1 else np.zeros(1)
        return np.interp(np.clip(s, 0.0, self.length), self.s, self._curvature)

    def normals(self) -> np.ndarray:
        h = self.heading_at_vertex
        return np.stack([-np.sin(h), np.cos(h)], axis=-1)  # left-pointing

    def offset(self, d: float) -> "Polyline":
        """The parallel path d metres to the left (negative: right)."""
        return Polyline(self.xy + d * self.normals())

    def reversed(self) -> "Polyline":
        return Polyline(self.xy[::-1].copy())

    def sub(self, s0: float, s1: float, step: float = PATH_STEP_M) -> "Polyline":
        n = max(int(np.ceil(abs(s1 - s0) / step)), 1) + 1
        return Polyline(self.at(np.linspace(s0, s1, n))[0])


def straight(start: np.ndarray, heading: float, length: float, step: float = PATH_STEP_M) -> Polyline:
    s = np.linspace(0.0, length, int(np.ceil(length / step)) + 1)
    return Polyline(np.asarray(start)[None] + s[:, None] * np.array([np.cos(heading), np.sin(heading)])[None])


def straight_arc_straight(
    start: np.ndarray, heading: float, len1: float, radius: float, angle: float, len2: float, step: float = PATH_STEP_M
) -> Polyline:
    """A straight, then an arc turning by `angle` (rad, left positive) of `radius`, then a straight."""
    a = straight(start, heading, len1, step)
    p = a.xy[-1]
    side = np.sign(angle) if angle != 0 else 1.0
    centre = p + side * radius * np.array([-np.sin(heading), np.cos(heading)])
    n_arc = max(int(np.ceil(radius * abs(angle) / step)), 1)
    phis = heading - side * np.pi / 2 + np.linspace(0.0, angle, n_arc + 1)
    arc = centre[None] + radius * np.stack([np.cos(phis), np.sin(phis)], axis=-1)
    h2 = heading + angle
    b = straight(arc[-1], h2, len2, step)
    return Polyline(np.concatenate([a.xy, arc[1:], b.xy[1:]]))


@dataclass
class Road:
    """One two-way road about its centre line. Lane 0 is the innermost lane of a direction."""

    center: Polyline
    lanes_per_direction: int
    left_hand_traffic: bool  # Singapore drives on the left, Boston on the right
    bike_lane: bool
    parking: bool
    sidewalk_width: float

    @property
    def carriageway_half_width(self) -> float:
        return (self.lanes_per_direction * LANE_WIDTH_M + BIKE_LANE_WIDTH_M * self.bike_lane
                + PARKING_LANE_WIDTH_M * self.parking)

    def _travel_side(self, forward: bool) -> float:
        """+1 when traffic in this direction keeps to the left of the centre line, else -1."""
        keep_left = self.left_hand_traffic
        return 1.0 if (keep_left == forward) else -1.0

    def lateral(self, forward: bool, offset_from_centre: float) -> float:
        return self._travel_side(forward) * offset_from_centre

    def path(self, forward: bool, offset_from_centre: float) -> Polyline:
        """A path in the direction of travel at |offset| from the centre line on that direction's side."""
        line = self.center.offset(self.lateral(forward, offset_from_centre))
        return line if forward else line.reversed()

    def lane(self, forward: bool, i: int) -> Polyline:
        return self.path(forward, (i + 0.5) * LANE_WIDTH_M)

    def bike_path(self, forward: bool) -> Polyline:
        return self.path(forward, self.lanes_per_direction * LANE_WIDTH_M + 0.5 * BIKE_LANE_WIDTH_M)

    def parking_path(self, forward: bool) -> Polyline:
        return self.path(forward, self.carriageway_half_width - 0.5 * PARKING_LANE_WIDTH_M)


class LayoutKind(Enum):
    STRAIGHT = "straight"
    CURVE = "curve"
    INTERSECTION = "intersection"


@dataclass
class Layout:
    kind: LayoutKind
    main: Road
    cross: Road | None  # the crossing road of an intersection
    intersection_s: float | None  # where it crosses, as arc length on the main centre line
    ego_start_s: float  # where the ego starts on the main centre line

    @property
    def roads(self) -> list[Road]:
        return [self.main] + ([self.cross] if self.cross is not None else [])
