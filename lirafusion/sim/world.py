"""The static world of a scene: roads rasterized into a ground-material map (and the drivable-area
mask the nuScenes map table carries), the ground's height (road camber, sidewalks at kerb height),
and the structure beside them: kerbs, street lights, signs and guard rails as solids (boxes);
façades, trees, hedges and street clutter as triangle meshes (sim/clutter.py); radar scatterers,
radar occluders and multipath reflectors; bicycle racks for parked bicycles (docs/design.md §6)."""

from __future__ import annotations

from dataclasses import dataclass, field
from itertools import pairwise

import cv2
import numpy as np

from lirafusion.data.drive import Annotation
from lirafusion.geometry import count_points_in_boxes, yaw_to_quaternion
from lirafusion.sim import clutter as cl
from lirafusion.sim.clutter import BikeRack, Clutter, GroundHeight, Placement, ScattererKind, ground_height_map
from lirafusion.sim.materials import REFLECTANCE, Material
from lirafusion.sim.mesh import TriMesh
from lirafusion.sim.raycast import STATIC_OWNER, Solids
from lirafusion.sim.roads import KERB_HEIGHT_M, LANE_WIDTH_M, Layout, Polyline, Road

__all__ = ["BikeRack", "GroundHeight", "GroundMap", "Reflectors", "ScattererKind", "SidewalkLine", "StaticScatterers",
           "World", "build_world", "clutter_in_boxes", "rack_annotations", "remove_clutter"]

# nuScenes map masks are 0.1 m per pixel (the devkit's MapMask default resolution).
MAP_RESOLUTION_M = 0.1
# Structure is built this far beyond the ends of the roads' useful part; the world's bounding box
# gets this margin so everything has positive global coordinates (the map puts (0, 0) at a corner).
WORLD_MARGIN_M = 30.0

# Lane markings: 0.15 m wide lines (MUTCD normal line width 4-6 in), dashes 3 m on / 9 m off (MUTCD 10 ft / 30 ft).
MARKING_WIDTH_M = 0.15
DASH_ON_M, DASH_OFF_M = 3.0, 9.0
# Zebra crossings: 0.5 m bars with 0.5 m gaps, 4 m long (typical; Singapore and US ladder crossings).
ZEBRA_BAR_M, ZEBRA_LENGTH_M = 0.5, 4.0
STOP_LINE_GAP_M = 1.5  # stop lines sit ~1.2-2 m before a crossing (MUTCD 4 ft minimum)
CROSSING_WAIT_FROM_KERB_M = 0.3  # crossing pedestrians wait at the kerb edge

# Structure dimensions (typical urban values, chosen by eye on nuScenes scenes).
SIDEWALK_SEGMENT_M = 6.0  # kerbs are solids in pieces this long, so curves follow the road
BUILDING_WIDTH_M = (8.0, 30.0)
BUILDING_DEPTH_M = (8.0, 20.0)
BUILDING_HEIGHT_M = (4.0, 25.0)
BUILDING_GAP_M = (0.0, 8.0)
BUILDING_SETBACK_M = (0.5, 6.0)
POLE_SPACING_M = (25.0, 40.0)  # street lights
POLE_SIZE_M = (0.25, 0.25, 8.0)
SIGN_PLATE_M = (0.05, 0.6, 0.6)  # thickness, width, height; plate bottom at 2.0 m
TREE_SPACING_M = (8.0, 20.0)
GUARD_RAIL_Z_M = (0.45, 0.8)  # a W-beam rail's face, AASHTO 27-31 in mounting height
GUARD_RAIL_POST_SPACING_M = 1.9  # W-beam posts every 6 ft 3 in

TREE_FROM_KERB_M = 0.6  # trees and street furniture stand by the kerb, walkers pass behind them

# Street clutter placement (sim/clutter.py makes the pieces). Sidewalks have a furniture zone along
# the kerb: traffic.py walks people from WALK_FROM_KERB_M = 1.25 m out, half a body (<= 0.4 m) less,
# so furniture keeps within 0.82 m of the kerb line. Behind the sidewalk lies the verge (terrain up
# to the buildings): walls, fences, hedges, bushes, shelters, racks. traffic.py may stand a row of
# barriers (and cones) 0.6-1.7 m behind the main road's sidewalk where the verge is still terrain,
# so on the main road verge clutter keeps 1.8 m back, and what must stand right behind the sidewalk
# (shelters, racks) sits on a paved apron (ground material concrete) that keeps the barriers off.
KERB_ZONE_M = 0.82
FURNITURE_GAP_M = (4.0, 12.0)  # mean gap between kerb-zone pieces, drawn per sidewalk
FURNITURE_MIX = (("bollards", 0.13), ("bin", 0.15), ("sign_post", 0.2), ("bench", 0.09), ("hydrant", 0.08),
                 ("parking_meter", 0.1), ("cabinet", 0.12), ("inline_rack", 0.06), ("bush_planter", 0.07))
BOLLARD_GROUP = (2, 6)
BOLLARD_PITCH_M = (1.2, 1.8)
MAIN_VERGE_CLEAR_M = 1.8  # behind the main road's sidewalk (barrier rows, see above)
PROPERTY_LINE_M = (0.15, 0.5)  # walls/fences/hedges behind the sidewalk elsewhere
PROPERTY_RUN_M = (6.0, 30.0)
PROPERTY_MIX = (("none", 0.35), ("wall", 0.25), ("hedge", 0.22), ("fence", 0.18))
ENTRANCE_M = (1.0, 3.0)  # gaps in walls and fences
APRON_ALONG_M = 1.3  # paved apron beyond a shelter/rack along the road (a barrier's half length)
SHELTER_P = 0.3  # per sidewalk
VERGE_RACK_P = 0.35
RACK_SLOTS = (3, 10)
INLINE_RACK_SLOTS = (2, 4)
BUSH_SPACING_M = (15.0, 40.0)  # mean, per verge
VERGE_TREE_SPACING_M = (30.0, 80.0)
CABINET_SPACING_M = (60.0, 150.0)
VERGE_DEPTH_M = 6.0  # how deep into the verge point clutter goes
CROSSING_CLEAR_M = 1.5  # clutter keeps off crossings and their waiting areas by this much
# Leaves keep 5 m over the carriageway: trucks, buses and trailers are up to ~4.5 m (street-tree
# clearance over roads is 4.5-5.2 m in practice), and 0.5 m from façades and from street lights.
LEAF_CLEARANCE_OVER_ROAD_M = 5.0
LEAF_BUILDING_GAP_M = 0.5
LEAF_POLE_GAP_M = 0.45
LEAF_KERB_STRIP_M = 0.5  # the road's leaf clearance also holds this far onto the sidewalk (mirrors, wide bodies)
TREE_TRUNK_CLEARANCE_M = 1.0  # trunks stand this far from poles and other ground clutter

# Radar cross sections of static structure at 77 GHz (dBsm). A metal pole is a cylinder,
# sigma = 2 pi a L^2 / lambda broadside (a = 0.125 m, effective illuminated length ~0.5 m,
# lambda 3.9 mm -> ~17 dBsm); building corners act as dihedrals; façades, kerbs and trunks
# are weak diffuse scatterers. Spreads model the aspect dependence (dB, 1 sigma).
RCS_POLE_DBSM = (15.0, 3.0)
RCS_SIGN_DBSM = (12.0, 4.0)
RCS_FACADE_DBSM = (2.0, 5.0)
RCS_BUILDING_CORNER_DBSM = (15.0, 4.0)
RCS_RAIL_POST_DBSM = (3.0, 3.0)
RCS_KERB_DBSM = (-8.0, 3.0)
RCS_TRUNK_DBSM = (0.0, 3.0)
FACADE_SCATTERER_SPACING_M = 3.0
KERB_SCATTERER_SPACING_M = 4.0
# One-bounce multipath loss (dB) off a vertical reflector at 77 GHz: metal reflects almost fully,
# concrete/glass façades return roughly a quarter of the power (Fresnel coefficients at grazing incidence).
MULTIPATH_LOSS_METAL_DB = 3.0
MULTIPATH_LOSS_FACADE_DB = 6.0


@dataclass
class StaticScatterers:
    """Point scatterers of the static world, what the radar sees of it."""

    xyz: np.ndarray  # (N, 3)
    rcs_dbsm: np.ndarray  # (N,)
    kind: np.ndarray  # (N,) int8 ScattererKind


@dataclass
class Reflectors:
    """Vertical planes (as 2D segments) that make one-bounce radar multipath ghosts."""

    p0: np.ndarray  # (K, 2)
    p1: np.ndarray  # (K, 2)
    loss_db: np.ndarray  # (K,)


_DRIVABLE_LUT = np.zeros(256, np.uint8)
_DRIVABLE_LUT[[Material.ASPHALT, Material.LANE_PAINT]] = 255


@dataclass
class GroundMap:
    """Ground material raster in nuScenes' map convention: pixel (row H-1, col 0) at global (0, 0)."""

    material: np.ndarray  # (H, W) uint8 Material
    resolution: float = MAP_RESOLUTION_M

    def pixel(self, xy: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        h, w = self.material.shape
        col = np.clip((xy[..., 0] / self.resolution).astype(np.int64), 0, w - 1)
        row = np.clip(h - 1 - (xy[..., 1] / self.resolution).astype(np.int64), 0, h - 1)
        return row, col

    def lookup(self, xy: np.ndarray) -> np.ndarray:
        row, col = self.pixel(xy)
        return self.material[row, col]

    def drivable_mask(self) -> np.ndarray:
        """uint8 mask, 255 on the carriageway (asphalt and its markings), 0 elsewhere."""
        # A 256-entry table lookup: one pass over the raster (np.where over it took ~0.6 s a scene).
        return cv2.LUT(np.ascontiguousarray(self.material, np.uint8), _DRIVABLE_LUT)


@dataclass
class SidewalkLine:
    """One sidewalk: the strip between the kerb (offset `inner` from the road's centre line, on `side`)
    and `inner + width`."""

    road: Road
    side: float  # +1 left of the centre line, -1 right
    inner: float
    width: float

    def path(self, frac: float) -> Polyline:
        """A walking line, frac 0 at the kerb and 1 at the back of the sidewalk, along the road's direction."""
        return self.road.center.offset(self.side * (self.inner + frac * self.width))


@dataclass
class World:
    """The static world. What each sensor sees of it:

    - LiDAR: the ground (its material map `ground`, its height `ground_height`), `solids` (kerb slabs,
      street lights, sign plates, guard rails: boxes) and `meshes` (façades, vegetation, clutter: static
      triangles, world frame, owner STATIC_OWNER). The two never overlap: a box a mesh replaces (a
      building) is not among the solids. Leaves are Material.FOLIAGE: porous by their geometry.
    - radar: `scatterers` (point scatterers, incl. the clutter's), `occluders` (buildings and low walls
      as boxes: what blocks the radar and the visibility probes), `reflectors` (multipath).
    - annotations: `bike_racks` (static_object.bicycle_rack boxes; scenario.py parks bicycles in them).
    """

    layout: Layout
    ground: GroundMap
    solids: Solids
    scatterers: StaticScatterers
    reflectors: Reflectors
    sidewalks: list[SidewalkLine] = field(default_factory=list)
    crosswalks: list[Polyline] = field(default_factory=list)  # across the road, kerb to kerb
    features: set[str] = field(default_factory=set)  # for the scene description
    meshes: TriMesh = field(default_factory=TriMesh.empty)
    occluders: Solids = field(default_factory=Solids.empty)
    bike_racks: list[BikeRack] = field(default_factory=list)
    ground_height: GroundHeight | None = None
    placed: list[Placement] = field(default_factory=list)  # every clutter piece: kind, footprint, base


class _SolidList:
    """Collects boxes, then packs them into Solids."""

    def __init__(self) -> None:
        self.rows: list[tuple] = []

    def add(self, cx, cy, cz, hx, hy, hz, yaw, material: Material, reflectance: float | None = None) -> None:
        refl = REFLECTANCE[material] if reflectance is None else reflectance
        self.rows.append((cx, cy, cz, hx, hy, hz, yaw, refl, int(material)))

    def pack(self) -> Solids:
        if not self.rows:
            return Solids.empty()
        a = np.array(self.rows, dtype=np.float64)
        return Solids(a[:, 0:3].copy(), a[:, 3:6].copy(), a[:, 6].copy(), a[:, 7].astype(np.float32),
                      a[:, 8].astype(np.int16), np.full(len(a), STATIC_OWNER, np.int32))


def _px(gm_shape: tuple[int, int], xy: np.ndarray, res: float, shift: int = 2) -> np.ndarray:
    """World xy -> cv2 fixed-point pixel coordinates (col, row) with `shift` fractional bits."""
    h = gm_shape[0]
    col = xy[:, 0] / res
    row = (h - 1) - xy[:, 1] / res
    return np.round(np.stack([col, row], axis=-1) * (1 << shift)).astype(np.int32)


def _strip_polygon(line: Polyline, d0: float, d1: float) -> np.ndarray:
    """The polygon between two offsets of a polyline (left positive)."""
    return np.concatenate([line.offset(d0).xy, line.offset(d1).xy[::-1]])


def _draw_polygon(img: np.ndarray, poly: np.ndarray, value: int, res: float) -> None:
    cv2.fillPoly(img, [_px(img.shape, poly, res)], int(value), lineType=cv2.LINE_8, shift=2)


def _draw_line(img: np.ndarray, line: np.ndarray, value: int, width_m: float, res: float) -> None:
    thick = max(int(round(width_m / res)), 1)
    cv2.polylines(img, [_px(img.shape, line, res)], False, int(value), thickness=thick, lineType=cv2.LINE_8, shift=2)


def _dashes(line: Polyline, on: float, off: float) -> list[np.ndarray]:
    out = []
    s = 0.0
    while s < line.length:
        seg = line.sub(s, min(s + on, line.length), step=0.5).xy
        out.append(seg)
        s += on + off
    return out


def world_bounds(layout: Layout) -> tuple[np.ndarray, np.ndarray]:
    pts = np.concatenate([r.center.xy for r in layout.roads])
    reach = max(r.carriageway_half_width + r.sidewalk_width for r in layout.roads) + BUILDING_SETBACK_M[1] + BUILDING_DEPTH_M[1]
    return pts.min(axis=0) - reach - WORLD_MARGIN_M, pts.max(axis=0) + reach + WORLD_MARGIN_M


def rasterize_ground(layout: Layout, rng: np.random.Generator) -> GroundMap:
    """Ground materials: terrain everywhere, sidewalks concrete, carriageways asphalt with markings."""
    _, hi = world_bounds(layout)
    res = MAP_RESOLUTION_M
    w, h = int(np.ceil(hi[0] / res)) + 1, int(np.ceil(hi[1] / res)) + 1
    img = np.full((h, w), int(Material.TERRAIN), np.uint8)
    for road in layout.roads:
        hw = road.carriageway_half_width
        _draw_polygon(img, _strip_polygon(road.center, -hw - road.sidewalk_width, hw + road.sidewalk_width),
                      Material.CONCRETE, res)
    for road in layout.roads:
        hw = road.carriageway_half_width
        _draw_polygon(img, _strip_polygon(road.center, -hw, hw), Material.ASPHALT, res)
    for k, road in enumerate(layout.roads):
        other = [r for j, r in enumerate(layout.roads) if j != k]
        lines: list[np.ndarray] = []
        n = road.lanes_per_direction
        lines.append(road.center.xy)  # centre line: solid
        for sgn in (-1.0, 1.0):
            lines.append(road.center.offset(sgn * n * LANE_WIDTH_M).xy)  # edge of the travel lanes
            for i in range(1, n):
                lines.extend(_dashes(road.center.offset(sgn * i * LANE_WIDTH_M), DASH_ON_M, DASH_OFF_M))
        for ln in lines:
            _draw_line(img, ln, Material.LANE_PAINT, MARKING_WIDTH_M, res)
        # Markings stop at the crossing road: repaint its carriageway.
        for r in other:
            hw = r.carriageway_half_width
            _draw_polygon(img, _strip_polygon(r.center, -hw, hw), Material.ASPHALT, res)
    if layout.cross is not None and layout.intersection_s is not None:
        for crossing in _zebra_lines(layout):
            for bar in crossing:
                _draw_polygon(img, bar, Material.LANE_PAINT, res)
    return GroundMap(img, res)


def crossing_offset(other: Road) -> float:
    """Distance from an intersection's centre to the middle of the zebra crossing on a road meeting `other`."""
    return other.carriageway_half_width + 0.5 * other.sidewalk_width + ZEBRA_LENGTH_M / 2 + 1.0


def stop_line_offset(other: Road) -> float:
    """Distance from an intersection's centre to the stop line before the crossing (STOP_LINE_GAP_M short of it)."""
    return crossing_offset(other) + ZEBRA_LENGTH_M / 2 + STOP_LINE_GAP_M


def _zebra_lines(layout: Layout) -> list[list[np.ndarray]]:
    """Zebra bars of the four crossings of an intersection, as polygons."""
    out = []
    for road, other in ((layout.main, layout.cross), (layout.cross, layout.main)):
        s_c = _crossing_s(road, other)
        for sgn in (-1.0, 1.0):
            s_mid = s_c + sgn * crossing_offset(other)
            hw = road.carriageway_half_width
            bars = []
            d = -hw + ZEBRA_BAR_M / 2
            while d < hw - ZEBRA_BAR_M / 2:
                seg = road.center.sub(s_mid - ZEBRA_LENGTH_M / 2, s_mid + ZEBRA_LENGTH_M / 2, step=0.5)
                bars.append(_strip_polygon(seg, d - ZEBRA_BAR_M / 2, d + ZEBRA_BAR_M / 2))
                d += 2 * ZEBRA_BAR_M
            out.append(bars)
    return out


def _crossing_s(road: Road, other: Road) -> float:
    """Arc length on `road` closest to `other`'s centre line."""
    d = np.linalg.norm(road.center.xy[:, None, :] - other.center.xy[None, ::4, :], axis=-1).min(axis=1)
    return float(road.center.s[np.argmin(d)])


def crosswalk_paths(layout: Layout) -> list[Polyline]:
    """Walking lines across the carriageways at the intersection's zebra crossings."""
    if layout.cross is None:
        return []
    out = []
    for road, other in ((layout.main, layout.cross), (layout.cross, layout.main)):
        s_c = _crossing_s(road, other)
        for sgn in (-1.0, 1.0):
            s_mid = s_c + sgn * crossing_offset(other)
            p, h = road.center.at(np.array([s_mid]))
            n = np.array([-np.sin(h[0]), np.cos(h[0])])
            reach = road.carriageway_half_width + CROSSING_WAIT_FROM_KERB_M
            out.append(Polyline(np.linspace(p[0] - reach * n, p[0] + reach * n, 30)))
    return out




class _Occupancy:
    """What stands where, on the ground map's raster: bit flags per pixel, so clutter is placed only
    on free ground of the right kind (never on a carriageway, never inside another piece)."""

    GROUND = 1  # something stands here (trunks, poles, furniture, walls, building cores)
    CANOPY = 2  # under a tree crown
    OVERHEAD = 4  # under a balcony, awning or shelter roof
    BUILDING = 8  # a building core
    NEAR_BUILDING = 16  # within LEAF_BUILDING_GAP_M of a building core
    POLE = 32  # within LEAF_POLE_GAP_M of a street light
    KERB_STRIP = 64  # the sidewalk's first LEAF_KERB_STRIP_M: wide parked trucks and buses overhang it

    def __init__(self, ground: GroundMap):
        self.ground = ground
        self.bits = np.zeros(ground.material.shape, np.uint8)

    def _window(self, poly: np.ndarray) -> tuple[slice, slice, np.ndarray] | None:
        h, w = self.bits.shape
        px = _px((h, w), np.asarray(poly, np.float64), self.ground.resolution, shift=0).astype(np.int64)
        c0, r0 = px.min(axis=0) - 1
        c1, r1 = px.max(axis=0) + 2
        if c0 < 0 or r0 < 0 or c1 > w or r1 > h:
            return None
        mask = np.zeros((r1 - r0, c1 - c0), np.uint8)
        local = _px((h, w), np.asarray(poly, np.float64), self.ground.resolution) - np.array([c0, r0]) * 4
        cv2.fillPoly(mask, [local.astype(np.int32)], 1, lineType=cv2.LINE_8, shift=2)
        return slice(r0, r1), slice(c0, c1), mask.astype(bool)

    def free(self, poly: np.ndarray, bits: int, allowed: tuple[Material, ...] | None = None,
             road_ok: bool = False) -> bool:
        """No pixel of the polygon carries `bits` or (unless `road_ok`) lies on a carriageway; with
        `allowed`, every pixel's ground material is one of them. Off the map counts as taken."""
        win = self._window(poly)
        if win is None:
            return False
        rs, cs, m = win
        if (self.bits[rs, cs][m] & bits).any():
            return False
        mat = self.ground.material[rs, cs][m]
        if allowed is not None:
            return bool(np.isin(mat, [int(a) for a in allowed]).all())
        return road_ok or not bool(((mat == Material.ASPHALT) | (mat == Material.LANE_PAINT)).any())

    def mark(self, poly: np.ndarray, bit: int) -> None:
        win = self._window(poly)
        if win is not None:
            rs, cs, m = win
            self.bits[rs, cs][m] |= np.uint8(bit)

    def pave(self, poly: np.ndarray) -> None:
        """Terrain under the polygon becomes concrete (an apron)."""
        win = self._window(poly)
        if win is not None:
            rs, cs, m = win
            view = self.ground.material[rs, cs]
            view[m & (view == Material.TERRAIN)] = int(Material.CONCRETE)

    def at(self, xy: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(bits, ground material) at world points (..., 2)."""
        row, col = self.ground.pixel(xy)
        return self.bits[row, col], self.ground.material[row, col]

    def leaf_filter(self, avoid: int, terrain_only: bool = False) -> cl.LeafFilter:
        """Keep leaves (N, 3, 3) none of whose corners lie over `avoid` bits, or over a carriageway below
        LEAF_CLEARANCE_OVER_ROAD_M (or, with `terrain_only`, off the verge)."""

        def keep(tri: np.ndarray) -> np.ndarray:
            bits, mat = self.at(tri[..., :2])
            bad = (bits & avoid) != 0
            road = (mat == Material.ASPHALT) | (mat == Material.LANE_PAINT) | ((bits & self.KERB_STRIP) != 0)
            bad |= road & (tri[..., 2] < LEAF_CLEARANCE_OVER_ROAD_M)
            if terrain_only:
                bad |= mat != Material.TERRAIN
            return ~bad.any(axis=1)

        return keep


@dataclass
class _Side:
    """One side of a road: kerb line at `hw` from the centre line, sidewalk strip `sw` wide behind it."""

    k: int
    road: Road
    side: float
    rail: bool

    @property
    def hw(self) -> float:
        return self.road.carriageway_half_width

    @property
    def sw(self) -> float:
        return self.road.sidewalk_width

    def at(self, s: float, e: float) -> tuple[np.ndarray, float]:
        """The point e metres out from the kerb line (negative: onto the road) at arc length s, and
        the road's heading there."""
        p, h = self.road.center.at(np.array([s]))
        nl = np.array([-np.sin(h[0]), np.cos(h[0])])
        return p[0] + self.side * (self.hw + e) * nl, float(h[0])

    def yaw_out(self, h: float) -> float:
        """Yaw whose local +y points away from the road (local x along the road)."""
        return h if self.side > 0 else h + np.pi

    def line(self, s0: float, s1: float, e: float, step: float = 1.0) -> np.ndarray:
        """The polyline e metres out from the kerb line from s0 to s1."""
        n = max(int(np.ceil(abs(s1 - s0) / step)), 1) + 1
        p, h = self.road.center.at(np.linspace(s0, s1, n))
        return p + self.side * (self.hw + e) * np.stack([-np.sin(h), np.cos(h)], axis=1)

    def traffic_yaw(self, h: float) -> float:
        """Heading of the traffic in the lanes next to this side (Road._travel_side's rule)."""
        forward = (self.side > 0) == self.road.left_hand_traffic
        return h if forward else h + np.pi


@dataclass
class _Lot:
    side: _Side
    centre: np.ndarray
    heading: float
    width: float
    depth: float
    height: float
    setback: float
    reflectance: float


class _WorldBuilder:
    """Collects the world's parts; the placement steps of build_world are its methods."""

    def __init__(self, layout: Layout, ground: GroundMap, rng: np.random.Generator):
        self.layout, self.ground, self.rng = layout, ground, rng
        self.occ = _Occupancy(ground)
        self.solids = _SolidList()
        self.scat: list[tuple[float, float, float, float, int]] = []
        self.refl: list[tuple[float, float, float, float, float]] = []
        self.occluder_rows: list[np.ndarray] = []
        self.items: list[Clutter] = []
        self.item_rows: list[tuple[int, int, int, int]] = []  # per item: its scatterer and occluder rows
        self.item_rack: dict[int, int] = {}  # item index -> rack index
        self.racks: list[BikeRack] = []
        self.features: set[str] = set()

    def rcs(self, spec: tuple[float, float]) -> float:
        return float(self.rng.normal(spec[0], spec[1]))

    def child(self) -> np.random.Generator:
        """A generator of its own for one piece's details, so the count of draws a piece makes does not
        shift the world's stream."""
        return np.random.default_rng(int(self.rng.integers(0, 2**63)))

    def clear_of_crossings(self, k: int, poly: np.ndarray) -> bool:
        """Off the other roads' corridors, their zebra crossings and the waiting areas at them."""
        for j, r in enumerate(self.layout.roads):
            if j == k:
                continue
            reach = crossing_offset(r) + ZEBRA_LENGTH_M / 2 + CROSSING_CLEAR_M
            d = np.linalg.norm(poly[:, None, :] - r.center.xy[None, :, :], axis=-1).min()
            if d < reach:
                return False
        return True

    def add(self, item: Clutter, ground_bits: int = _Occupancy.GROUND) -> None:
        self.items.append(item)
        if ground_bits:
            self.occ.mark(item.base, ground_bits)
        for poly in item.overhead:
            self.occ.mark(poly, _Occupancy.OVERHEAD)
        s0, o0 = len(self.scat), sum(len(o) for o in self.occluder_rows)
        if len(item.scatterers):
            self.scat.extend(map(tuple, item.scatterers))
        if len(item.occluders):
            self.occluder_rows.append(item.occluders)
        self.item_rows.append((s0, len(self.scat), o0, o0 + len(item.occluders)))

    def add_rack(self, rack: BikeRack) -> None:
        """The rack of the item added last."""
        self.item_rack[len(self.items) - 1] = len(self.racks)
        self.racks.append(rack)

    # --- structure along the kerb (boxes), as before the meshes -----------------------------------
    def kerbs_lights_rails(self, sd: _Side, guard_rail: bool) -> None:
        line, hw, sw, side, k = sd.road.center, sd.hw, sd.sw, sd.side, sd.k
        self.occ.mark(cl.strip(sd.line(0.0, line.length, LEAF_KERB_STRIP_M / 2), -LEAF_KERB_STRIP_M / 2 - 0.05,
                               LEAF_KERB_STRIP_M / 2 + 0.05), _Occupancy.KERB_STRIP)
        n_seg = int(np.ceil(line.length / SIDEWALK_SEGMENT_M))
        s_mid = (np.arange(n_seg) + 0.5) * line.length / n_seg
        p, h = line.at(s_mid)
        nrm = np.stack([-np.sin(h), np.cos(h)], axis=-1)
        centre = p + side * (hw + sw / 2) * nrm[:, :]
        own = np.array([0 if _on_other_carriageway(self.ground, c) else 1 for c in centre])  # intersections cut kerbs
        for i in np.flatnonzero(own):
            if guard_rail:
                continue
            self.solids.add(centre[i, 0], centre[i, 1], KERB_HEIGHT_M / 2, line.length / n_seg / 2 + 0.05, sw / 2,
                            KERB_HEIGHT_M / 2, h[i], Material.CONCRETE)
        for i in np.flatnonzero(own):
            for f in np.arange(0.0, line.length / n_seg, KERB_SCATTERER_SPACING_M):
                q, _ = line.at(np.array([s_mid[i] - line.length / n_seg / 2 + f]))
                hq = h[i]
                qq = q[0] + side * hw * np.array([-np.sin(hq), np.cos(hq)])
                self.scat.append((qq[0], qq[1], KERB_HEIGHT_M, self.rcs(RCS_KERB_DBSM), ScattererKind.KERB))
        if guard_rail:
            self.features.add("guard rail")
            _guard_rail(line, hw + 0.5, side, self.ground, self.solids, self.scat, self.refl, self.rng)
            rail = line.offset(side * (hw + 0.5)).xy
            self.occ.mark(cl.strip(rail, -0.3, 0.3), _Occupancy.GROUND)
            return
        # Street lights along the kerb.
        rng = self.rng
        s = float(rng.uniform(0, POLE_SPACING_M[0]))
        while s < line.length:
            q, hq = line.at(np.array([s]))
            nq = np.array([-np.sin(hq[0]), np.cos(hq[0])])
            c = q[0] + side * (hw + 0.4) * nq
            if not _on_other_carriageway(self.ground, c) and not _near_other_road(self.layout, k, c):
                self.solids.add(c[0], c[1], POLE_SIZE_M[2] / 2 + KERB_HEIGHT_M, POLE_SIZE_M[0] / 2, POLE_SIZE_M[1] / 2,
                                POLE_SIZE_M[2] / 2, hq[0], Material.METAL)
                self.scat.append((c[0], c[1], 0.6, self.rcs(RCS_POLE_DBSM), ScattererKind.POLE))
                self.occ.mark(cl.disc(0.2, 8, c[0], c[1]), _Occupancy.GROUND)
                self.occ.mark(cl.disc(LEAF_POLE_GAP_M, 8, c[0], c[1]), _Occupancy.POLE)
                if rng.random() < 0.3:  # a sign plate on some poles, facing the traffic
                    zc = 2.0 + SIGN_PLATE_M[2] / 2
                    self.solids.add(c[0], c[1], zc, SIGN_PLATE_M[0] / 2, SIGN_PLATE_M[1] / 2, SIGN_PLATE_M[2] / 2,
                                    hq[0], Material.RETROREFLECTOR)
                    self.scat.append((c[0], c[1], zc, self.rcs(RCS_SIGN_DBSM), ScattererKind.SIGN))
            s += float(rng.uniform(*POLE_SPACING_M))

    # --- trees by the kerb ---------------------------------------------------------------------
    def kerb_trees(self, sd: _Side) -> None:
        rng, line = self.rng, sd.road.center
        keep = self.occ.leaf_filter(_Occupancy.NEAR_BUILDING | _Occupancy.POLE)
        s = float(rng.uniform(0, TREE_SPACING_M[1]))
        while s < line.length:
            c, _ = sd.at(s, TREE_FROM_KERB_M)
            s += float(rng.uniform(*TREE_SPACING_M))
            if _on_other_carriageway(self.ground, c) or _near_other_road(self.layout, sd.k, c):
                continue
            clearance = cl.disc(TREE_TRUNK_CLEARANCE_M, 10, c[0], c[1])
            if not self.occ.free(clearance, _Occupancy.GROUND | _Occupancy.BUILDING, road_ok=True):
                continue
            item = cl.tree(self.child(), c, KERB_HEIGHT_M, keep=keep)
            self.add(item)
            self.occ.mark(item.footprint, _Occupancy.CANOPY)
            self.features.add("trees")

    # --- buildings --------------------------------------------------------------------------------
    def buildings(self, sd: _Side) -> list[_Lot]:
        """Building footprints along a side (the façade meshes come once the trees stand)."""
        rng, line, side, inner = self.rng, sd.road.center, sd.side, sd.hw + sd.sw
        lots: list[_Lot] = []
        s = float(rng.uniform(0, 10))
        while s < line.length:
            width = float(rng.uniform(*BUILDING_WIDTH_M))
            depth = float(rng.uniform(*BUILDING_DEPTH_M))
            height = float(np.exp(rng.uniform(np.log(BUILDING_HEIGHT_M[0]), np.log(BUILDING_HEIGHT_M[1]))))
            setback = float(rng.uniform(*BUILDING_SETBACK_M))
            sc = s + width / 2
            if sc > line.length:
                break
            q, hq = line.at(np.array([sc]))
            h = float(hq[0])
            t = np.array([np.cos(h), np.sin(h)])
            n = np.array([-np.sin(h), np.cos(h)]) * side
            c = q[0] + (inner + setback + depth / 2) * n
            # The whole footprint, and the strip in front of it where pilasters may stand, on free terrain
            # (buildings on the inside of a curve would otherwise overlap).
            lot = np.array([c + a * width / 2 * t + b * (depth / 2 + (0.45 if b < 0 else 0.0)) * n
                            for a, b in ((-1, -1), (1, -1), (1, 1), (-1, 1))])
            if self.occ.free(lot, _Occupancy.GROUND | _Occupancy.BUILDING, (Material.TERRAIN,)):
                refl = float(np.clip(rng.normal(REFLECTANCE[Material.FACADE], 0.1), 0.1, 0.7))
                front0 = c - width / 2 * t - depth / 2 * n
                front1 = c + width / 2 * t - depth / 2 * n
                self.refl.append((front0[0], front0[1], front1[0], front1[1], MULTIPATH_LOSS_FACADE_DB))
                for f in np.arange(FACADE_SCATTERER_SPACING_M / 2, width, FACADE_SCATTERER_SPACING_M):
                    p = front0 + f * t
                    self.scat.append((p[0], p[1], 1.0, float(rng.normal(*RCS_FACADE_DBSM)), ScattererKind.FACADE))
                for p in (front0, front1):
                    self.scat.append((p[0], p[1], 1.0, float(rng.normal(*RCS_BUILDING_CORNER_DBSM)),
                                      ScattererKind.CORNER))
                # Mark the footprint as built so later buildings (inside of curves) do not overlap it.
                poly = np.array([c + a * width / 2 * t + b * depth / 2 * n
                                 for a, b in ((-1, -1), (1, -1), (1, 1), (-1, 1))])
                _draw_polygon(self.ground.material, poly, Material.FACADE, self.ground.resolution)
                self.occ.mark(poly, _Occupancy.BUILDING | _Occupancy.GROUND)
                g = LEAF_BUILDING_GAP_M
                grown = np.array([c + a * (width / 2 + g) * t + b * (depth / 2 + g) * n
                                  for a, b in ((-1, -1), (1, -1), (1, 1), (-1, 1))])
                self.occ.mark(grown, _Occupancy.NEAR_BUILDING)
                lots.append(_Lot(sd, c, h, width, depth, height, setback, refl))
            s += width + float(rng.uniform(*BUILDING_GAP_M))
        return lots

    def facade(self, lot: _Lot) -> None:
        sd = lot.side
        n = np.array([-np.sin(lot.heading), np.cos(lot.heading)]) * sd.side
        front = lot.centre - lot.depth / 2 * n
        yaw = sd.yaw_out(lot.heading)  # local +y into the building
        # Parts above head height may reach over the back of the sidewalk, clear of the kerb zone.
        overhang = lot.setback + max(sd.sw - 1.6, 0.0) - 0.05
        occ = self.occ
        item = cl.facade(self.child(), front, yaw, lot.width, lot.depth, lot.height, room=lot.setback - 0.1,
                         overhang_room=overhang, wall_reflectance=lot.reflectance,
                         overhead_free=lambda poly: occ.free(poly, _Occupancy.CANOPY))
        self.add(item)

    # --- street furniture in the kerb zone -------------------------------------------------------------
    def kerb_furniture(self, sd: _Side) -> None:
        rng, line = self.rng, sd.road.center
        names, probs = zip(*FURNITURE_MIX)
        probs = np.array(probs) * np.array([0.0 if (n == "parking_meter" and not sd.road.parking) else 1.0
                                            for n in names])
        probs = probs / probs.sum()
        gap = float(rng.uniform(*FURNITURE_GAP_M))
        s = float(rng.uniform(0, gap))
        while s < line.length:
            kind = names[int(rng.choice(len(names), p=probs))]
            placed_len = self._kerb_piece(sd, kind, s)
            s += placed_len + float(rng.exponential(gap)) + 1.0

    def _try(self, sd: _Side, item: Clutter, allowed: tuple[Material, ...], tall: bool = False,
             extra_bits: int = 0) -> bool:
        bits = _Occupancy.GROUND | _Occupancy.POLE | extra_bits
        if not self.occ.free(item.base, bits, allowed):
            return False
        above = _Occupancy.CANOPY | _Occupancy.OVERHEAD if tall else 0
        if not self.occ.free(item.footprint, _Occupancy.GROUND | above | extra_bits, None):
            return False
        if not self.clear_of_crossings(sd.k, item.footprint):
            return False
        v = item.mesh.vertices
        mat = self.ground.lookup(v[:, :2].astype(np.float64))
        if ((v[:, 2] < LEAF_CLEARANCE_OVER_ROAD_M) & ((mat == Material.ASPHALT) | (mat == Material.LANE_PAINT))).any():
            return False  # a corner pokes over the kerb line at the raster's resolution
        self.add(item)
        return True

    def _kerb_piece(self, sd: _Side, kind: str, s: float) -> float:
        """Place one kerb-zone piece at arc length s; returns the length along the road it took."""
        sidewalk = (Material.CONCRETE,)
        if kind == "bollards":
            n = int(self.rng.integers(BOLLARD_GROUP[0], BOLLARD_GROUP[1] + 1))
            pitch = float(self.rng.uniform(*BOLLARD_PITCH_M))
            for i in range(n):
                c, _ = sd.at(s + i * pitch, 0.35)
                self._try(sd, cl.bollard(self.child(), c), sidewalk)
            self.features.add("bollards")
            return n * pitch
        if kind == "bin":
            c, h = sd.at(s, 0.48)
            self._try(sd, cl.litter_bin(self.child(), c, h), sidewalk)
            return 0.6
        if kind == "sign_post":
            c, h = sd.at(s, 0.48)
            self._try(sd, cl.sign_post(self.child(), c, sd.traffic_yaw(h)), sidewalk, tall=True)
            return 0.8
        if kind == "bench":
            gen = self.child()
            c, h = sd.at(s, 0.15 + cl.BENCH_DEPTH_M[1] / 2)
            yaw = sd.yaw_out(h) + (np.pi if gen.random() < 0.4 else 0.0)
            self._try(sd, cl.bench(gen, c, yaw), sidewalk)
            return 2.2
        if kind == "hydrant":
            c, _ = sd.at(s, 0.42)
            self._try(sd, cl.hydrant(self.child(), c), sidewalk)
            return 0.5
        if kind == "parking_meter":
            c, h = sd.at(s, 0.35)
            self._try(sd, cl.parking_meter(self.child(), c, sd.yaw_out(h)), sidewalk)
            return 0.5
        if kind == "cabinet":
            c, h = sd.at(s, 0.18 + cl.CABINET_SIZE_M[1][1] / 2)
            self._try(sd, cl.utility_cabinet(self.child(), c, sd.yaw_out(h)), sidewalk)
            return 1.3
        if kind == "inline_rack":
            n = int(self.rng.integers(INLINE_RACK_SLOTS[0], INLINE_RACK_SLOTS[1] + 1))
            gen = self.child()
            # The rack's box starts 12 cm from the kerb line; its hoops on the kerb side.
            c, h = sd.at(s + n * 1.05, 0.12 + cl.RACK_BIKE_WIDTH_MAX_M / 2 + 0.03 + 0.025 + 0.03)
            item, rack = cl.bike_rack(gen, c, sd.yaw_out(h), n, layout="inline")
            if self._try(sd, item, sidewalk):
                self.add_rack(rack)
                self.features.add("bicycle rack")
            return n * 2.2
        if kind == "bush_planter":  # a planter box with a shrub in it, common on wide pavements
            c, h = sd.at(s, 0.5)
            self._try(sd, cl.planter(self.child(), c, sd.yaw_out(h), max_reach=KERB_ZONE_M - 0.5), sidewalk)
            return 1.0
        raise ValueError(kind)

    # --- the verge behind the sidewalk ----------------------------------------------------------------
    def verge_offset(self, sd: _Side) -> float:
        """How far behind the sidewalk verge clutter starts."""
        return MAIN_VERGE_CLEAR_M if sd.k == 0 else 0.0

    def property_lines(self, sd: _Side) -> None:
        """Walls, fences and hedges along the back of the verge strip, in runs with entrances."""
        rng, L = self.rng, sd.road.center.length
        names, probs = zip(*PROPERTY_MIX)
        s = float(rng.uniform(0, 10))
        while s < L:
            run = float(rng.uniform(*PROPERTY_RUN_M))
            kind = names[int(rng.choice(len(names), p=probs))]
            if sd.rail and kind != "hedge":
                kind = "none"
            g = self.verge_offset(sd) + float(rng.uniform(*PROPERTY_LINE_M))
            if kind != "none":
                self._property_run(sd, kind, s, min(s + run, L), sd.sw + g)
            s += run + float(rng.uniform(*ENTRANCE_M))

    def _property_run(self, sd: _Side, kind: str, s0: float, s1: float, e: float) -> None:
        gen = self.child()
        half = {"wall": 0.25, "fence": 0.15, "hedge": 0.75}[kind]
        e_c = e + half  # the piece's centre line, so it starts at e
        piece = 2.0
        edges = np.arange(s0, s1, piece).tolist() + [s1]
        ok = []
        for a, b in pairwise(edges):
            poly = cl.strip(sd.line(a, b, e_c, step=1.0), -half - 0.05, half + 0.05)
            ok.append(self.occ.free(poly, _Occupancy.GROUND | _Occupancy.BUILDING, (Material.TERRAIN,))
                      and self.clear_of_crossings(sd.k, poly))
        i = 0
        while i < len(ok):
            if not ok[i]:
                i += 1
                continue
            j = i
            while j + 1 < len(ok) and ok[j + 1]:
                j += 1
            a, b = edges[i], edges[j + 1]
            if b - a >= 1.5:
                line = sd.line(a, b, e_c, step=1.0)
                if kind == "wall":
                    item = cl.low_wall(gen, line)
                elif kind == "fence":
                    item = cl.fence(gen, line)
                else:
                    keep = self.occ.leaf_filter(_Occupancy.BUILDING | _Occupancy.GROUND, terrain_only=True)
                    item = cl.hedge(gen, line, width=float(gen.uniform(0.6, 2 * half)), keep=keep)
                self.add(item)
                self.features.add({"wall": "low walls", "fence": "fences", "hedge": "hedges"}[kind])
            i = j + 1

    def apron(self, sd: _Side, s0: float, s1: float, e1: float) -> None:
        """Pave the verge from the sidewalk's back out to e1 (from the kerb line), APRON_ALONG_M beyond
        s0 and s1 along the road: traffic.py then keeps its barrier rows and cones off it."""
        half = (e1 - sd.sw) / 2
        self.occ.pave(cl.strip(sd.line(s0 - APRON_ALONG_M, s1 + APRON_ALONG_M, sd.sw + half), -half, half))

    def verge_points(self, sd: _Side) -> None:
        """Shelters, racks, bushes, verge trees and cabinets on the verge."""
        rng, L = self.rng, sd.road.center.length
        verge = (Material.TERRAIN,)
        if not sd.rail and rng.random() < SHELTER_P:
            gen = self.child()
            for _ in range(6):
                s = float(rng.uniform(15.0, max(L - 15.0, 16.0)))
                c, h = sd.at(s, sd.sw + 0.25 + cl.SHELTER_DEPTH_M[1] / 2)
                item = cl.bus_shelter(gen, c, sd.yaw_out(h))
                if self._try(sd, item, verge, tall=True):
                    self.occ.mark(item.footprint, _Occupancy.OVERHEAD)
                    half = cl.SHELTER_LENGTH_M[1] / 2
                    self.apron(sd, s - half, s + half, sd.sw + 0.25 + cl.SHELTER_DEPTH_M[1] + 0.1)
                    self.features.add("bus shelter")
                    break
        if not sd.rail and rng.random() < VERGE_RACK_P:
            gen = self.child()
            n = int(rng.integers(RACK_SLOTS[0], RACK_SLOTS[1] + 1))
            for _ in range(6):
                s = float(rng.uniform(10.0, max(L - 10.0, 11.0)))
                depth = cl.RACK_BIKE_LENGTH_MAX_M + 0.1
                c, h = sd.at(s, sd.sw + 0.25 + depth / 2)
                item, rack = cl.bike_rack(gen, c, h, n, layout="row")
                if self._try(sd, item, verge):
                    self.add_rack(rack)
                    half = rack.size[1] / 2
                    self.apron(sd, s - half, s + half, sd.sw + 0.25 + depth + 0.1)
                    self.features.add("bicycle rack")
                    break
        back = sd.sw + self.verge_offset(sd)
        for spacing, kind in ((BUSH_SPACING_M, "bush"), (VERGE_TREE_SPACING_M, "verge_tree"),
                              (CABINET_SPACING_M, "cabinet")):
            n = int(rng.poisson(L / float(rng.uniform(*spacing))))
            if sd.rail and kind == "cabinet":
                continue
            for s in rng.uniform(0, L, n):
                gen = self.child()
                if kind == "bush":
                    c, _ = sd.at(float(s), back + float(rng.uniform(0.9, VERGE_DEPTH_M)))
                    keep = self.occ.leaf_filter(_Occupancy.BUILDING | _Occupancy.GROUND, terrain_only=True)
                    item = cl.bush(gen, c, keep=keep)
                    if self.occ.free(item.footprint, _Occupancy.GROUND | _Occupancy.BUILDING, verge):
                        self._try(sd, item, verge)
                elif kind == "verge_tree":
                    c, _ = sd.at(float(s), back + float(rng.uniform(1.2, VERGE_DEPTH_M)))
                    if not self.occ.free(cl.disc(1.5, 10, c[0], c[1]), _Occupancy.GROUND | _Occupancy.BUILDING, verge):
                        continue
                    if not self.clear_of_crossings(sd.k, cl.disc(1.5, 10, c[0], c[1])):
                        continue
                    keep = self.occ.leaf_filter(_Occupancy.NEAR_BUILDING | _Occupancy.POLE | _Occupancy.OVERHEAD)
                    item = cl.tree(gen, c, KERB_HEIGHT_M, verge=True, keep=keep)
                    self.add(item)
                    self.occ.mark(item.footprint, _Occupancy.CANOPY)
                    self.features.add("trees")
                else:
                    c, h = sd.at(float(s), back + float(rng.uniform(0.5, 2.5)))
                    self._try(sd, cl.utility_cabinet(gen, c, sd.yaw_out(h)), verge)

    def world(self, layout: Layout, sidewalks: list[SidewalkLine]) -> World:
        world_solids = self.solids.pack()
        if self.scat:
            a = np.array(self.scat, dtype=np.float64)
            scatterers = StaticScatterers(a[:, 0:3].copy(), a[:, 3].copy(), a[:, 4].astype(np.int8))
        else:
            scatterers = StaticScatterers(np.zeros((0, 3)), np.zeros(0), np.zeros(0, np.int8))
        if self.refl:
            r = np.array(self.refl, dtype=np.float64)
            reflectors = Reflectors(r[:, 0:2].copy(), r[:, 2:4].copy(), r[:, 4].copy())
        else:
            reflectors = Reflectors(np.zeros((0, 2)), np.zeros((0, 2)), np.zeros(0))
        if self.occluder_rows:
            o = np.concatenate(self.occluder_rows)
            occluders = Solids(o[:, 0:3].copy(), o[:, 3:6].copy(), o[:, 6].copy(), o[:, 7].astype(np.float32),
                               o[:, 8].astype(np.int16), np.full(len(o), STATIC_OWNER, np.int32))
        else:
            occluders = Solids.empty()
        if layout.cross is not None:
            self.features.add("intersection")
        meshes = TriMesh.concat([it.mesh for it in self.items])
        ends = np.cumsum([len(it.mesh) for it in self.items], dtype=np.int64)
        placed = [Placement(it.kind, it.footprint, it.base, len(it.mesh), it.z_range, (int(e) - len(it.mesh), int(e)),
                            (r[0], r[1]), (r[2], r[3]), self.item_rack.get(i, -1))
                  for i, (it, e, r) in enumerate(zip(self.items, ends, self.item_rows))]
        return World(layout, self.ground, world_solids, scatterers, reflectors, sidewalks, crosswalk_paths(layout),
                     self.features, meshes, occluders, self.racks,
                     ground_height_map(self.ground.material, self.ground.resolution), placed)


def build_world(layout: Layout, rng: np.random.Generator, *, buildings: bool = True, trees: bool = True,
                guard_rail_side: int = 0, clutter: bool = True) -> World:
    """Build the static world around a layout. `guard_rail_side` +1/-1 puts a guard rail instead of a
    sidewalk's buildings on the left/right of the main road (0: none); `clutter` False leaves out the
    street furniture and verge pieces (façades and trees follow `buildings` and `trees`).

    Order matters for placement (each step sees what the earlier ones placed): kerbs, street lights
    and building footprints; trees by the kerb (their crowns avoid the buildings and lights); façade
    meshes (balconies and awnings avoid the crowns); kerb-zone furniture; the verge."""
    ground = rasterize_ground(layout, rng)
    wb = _WorldBuilder(layout, ground, rng)
    sidewalks: list[SidewalkLine] = []
    sides: list[_Side] = []
    lots: list[_Lot] = []
    for k, road in enumerate(layout.roads):
        for side in (1.0, -1.0):
            rail = k == 0 and guard_rail_side != 0 and side == guard_rail_side
            sd = _Side(k, road, side, rail)
            sides.append(sd)
            wb.kerbs_lights_rails(sd, rail)
            if rail:
                continue
            sidewalks.append(SidewalkLine(road, side, sd.hw, sd.sw))
            if buildings:
                lots += wb.buildings(sd)
    if trees:
        for sd in sides:
            if not sd.rail:
                wb.kerb_trees(sd)
    for lot in lots:
        wb.facade(lot)
    if clutter:
        for sd in sides:
            if not sd.rail:
                wb.kerb_furniture(sd)
        for sd in sides:
            wb.property_lines(sd)
            wb.verge_points(sd)
    return wb.world(layout, sidewalks)


def clutter_in_boxes(world: World, center: np.ndarray, lwh: np.ndarray, yaw: np.ndarray, margin: float = 0.05
                     ) -> np.ndarray:
    """(len(world.placed),) bool: pieces with a vertex inside any of the upright boxes (centre (B, 3),
    size l w h (B, 3), yaw (B,)) shrunk by `margin`."""
    out = np.zeros(len(world.placed), bool)
    center = np.asarray(center, np.float64).reshape(-1, 3)
    lwh = np.asarray(lwh, np.float64).reshape(-1, 3)
    yaw = np.asarray(yaw, np.float64).reshape(-1)
    if not len(center) or not world.placed:
        return out
    lo = np.array([p.footprint.min(axis=0) for p in world.placed])
    hi = np.array([p.footprint.max(axis=0) for p in world.placed])
    reach = 0.5 * np.hypot(lwh[:, 0], lwh[:, 1])
    m = world.meshes
    for b in range(len(center)):
        near = np.flatnonzero((lo[:, 0] < center[b, 0] + reach[b]) & (hi[:, 0] > center[b, 0] - reach[b])
                              & (lo[:, 1] < center[b, 1] + reach[b]) & (hi[:, 1] > center[b, 1] - reach[b]) & ~out)
        c, s = np.cos(yaw[b]), np.sin(yaw[b])
        half = lwh[b] / 2 - margin
        for i in near:
            t0, t1 = world.placed[i].tris
            d = m.vertices[m.triangles[t0:t1]].reshape(-1, 3).astype(np.float64) - center[b]
            lx, ly = c * d[:, 0] + s * d[:, 1], -s * d[:, 0] + c * d[:, 1]
            out[i] = bool(((np.abs(lx) < half[0]) & (np.abs(ly) < half[1]) & (np.abs(d[:, 2]) < half[2])).any())
    return out


def remove_clutter(world: World, drop: np.ndarray) -> None:
    """Take the placed pieces flagged in `drop` out of the world: their triangles, scatterers,
    occluder boxes and bicycle racks (in place; the other pieces' ranges are renumbered)."""
    drop = np.asarray(drop, bool)
    if not drop.any():
        return
    m = world.meshes
    keep_t = np.ones(len(m), bool)
    keep_s = np.ones(len(world.scatterers.rcs_dbsm), bool)
    keep_o = np.ones(len(world.occluders), bool)
    keep_r = np.ones(len(world.bike_racks), bool)
    for p, d in zip(world.placed, drop):
        if d:
            keep_t[p.tris[0]:p.tris[1]] = False
            keep_s[p.scat[0]:p.scat[1]] = False
            keep_o[p.occ[0]:p.occ[1]] = False
            if p.rack >= 0:
                keep_r[p.rack] = False
    tri = m.triangles[keep_t]
    used = np.unique(tri)
    remap = np.full(len(m.vertices), -1, np.int64)
    remap[used] = np.arange(len(used))
    world.meshes = TriMesh(m.vertices[used], remap[tri], m.material[keep_t], m.reflectance[keep_t], m.owner[keep_t])
    sc = world.scatterers
    world.scatterers = StaticScatterers(sc.xyz[keep_s], sc.rcs_dbsm[keep_s], sc.kind[keep_s])
    world.occluders = world.occluders.select(keep_o)
    world.bike_racks = [r for r, k in zip(world.bike_racks, keep_r) if k]
    new_t, new_s, new_o = (np.concatenate([[0], np.cumsum(k)]) for k in (keep_t, keep_s, keep_o))
    new_r = np.cumsum(keep_r) - 1
    placed = []
    for p, d in zip(world.placed, drop):
        if d:
            continue
        p.tris = (int(new_t[p.tris[0]]), int(new_t[p.tris[1]]))
        p.scat = (int(new_s[p.scat[0]]), int(new_s[p.scat[1]]))
        p.occ = (int(new_o[p.occ[0]]), int(new_o[p.occ[1]]))
        p.rack = int(new_r[p.rack]) if p.rack >= 0 else -1
        placed.append(p)
    world.placed = placed


def _on_other_carriageway(ground: GroundMap, xy: np.ndarray) -> bool:
    m = ground.lookup(np.asarray(xy).reshape(1, 2))[0]
    return m in (Material.ASPHALT, Material.LANE_PAINT)


def _near_other_road(layout: Layout, k: int, xy: np.ndarray) -> bool:
    """Inside another road's corridor (its sidewalks included): keeps poles out of intersections."""
    for j, r in enumerate(layout.roads):
        if j == k:
            continue
        d = np.min(np.linalg.norm(r.center.xy - xy, axis=1))
        if d < r.carriageway_half_width + r.sidewalk_width + 0.5:
            return True
    return False


def _guard_rail(line: Polyline, offset: float, side: float, ground: GroundMap, solids: _SolidList,
                scat: list, refl: list, rng: np.random.Generator) -> None:
    z0, z1 = GUARD_RAIL_Z_M
    n_seg = int(np.ceil(line.length / SIDEWALK_SEGMENT_M))
    edges = line.offset(side * offset).at(np.linspace(0, line.length, n_seg + 1))[0]
    for a, b in zip(edges[:-1], edges[1:]):
        c = (a + b) / 2
        d = b - a
        ln = float(np.hypot(*d))
        solids.add(c[0], c[1], (z0 + z1) / 2, ln / 2 + 0.02, 0.05, (z1 - z0) / 2, float(np.arctan2(d[1], d[0])),
                   Material.METAL, 0.45)
        refl.append((a[0], a[1], b[0], b[1], MULTIPATH_LOSS_METAL_DB))
    rail = line.offset(side * offset)
    for s in np.arange(0.0, rail.length, GUARD_RAIL_POST_SPACING_M):
        q, _ = rail.at(np.array([s]))
        scat.append((q[0, 0], q[0, 1], 0.6, float(rng.normal(*RCS_RAIL_POST_DBSM)), ScattererKind.RAIL_POST))


# --- rack annotations ---------------------------------------------------------------------------------------
RACK_CATEGORY = "static_object.bicycle_rack"  # as lirafusion.eval.bike_racks.RACK_CATEGORY


def rack_annotations(world: World, track_id_base: int, *, ego_xy: np.ndarray | None = None,
                     max_range: float | None = None, lidar_world: np.ndarray | None = None,
                     radar_world: np.ndarray | None = None, visibility: int = 4) -> list[Annotation]:
    """One keyframe's `static_object.bicycle_rack` annotations (no attribute, as in nuScenes): rack k
    gets track id `track_id_base + k` at every keyframe, so it is one instance over the scene. Racks
    farther than `max_range` from `ego_xy` are left out; num_lidar_pts / num_radar_pts are counted
    from the keyframe's returns (world frame) when given."""
    out = []
    for k, rack in enumerate(world.bike_racks):
        if ego_xy is not None and max_range is not None and np.hypot(*(rack.center[:2] - ego_xy[:2])) > max_range:
            continue
        counts = []
        for pts in (lidar_world, radar_world):
            if pts is None or not len(pts):
                counts.append(0)
                continue
            lwh = np.array([[rack.size[1], rack.size[0], rack.size[2]]])
            counts.append(int(count_points_in_boxes(np.asarray(pts, np.float64)[:, :3], rack.center[None], lwh,
                                                    np.array([rack.yaw]))[0]))
        out.append(Annotation(track_id=track_id_base + k, category=RACK_CATEGORY, translation=rack.center.copy(),
                              size=rack.size.copy(), rotation=yaw_to_quaternion(rack.yaw), attribute=None,
                              visibility=int(visibility), num_lidar_pts=counts[0], num_radar_pts=counts[1]))
    return out
