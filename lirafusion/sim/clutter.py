"""Street clutter: the irregular, unannotated structure of real streets as triangle meshes (world
frame), with the point scatterers the radar sees of it (docs/design.md §6, issue 14).

A detector trained on a world of clean boxes fires on everything real streets hold that the boxes
lack. This module builds that clutter: porous vegetation (tree crowns and hedges made of many small
randomly oriented leaf triangles inside lumpy envelopes, so rays pass through gaps and return from
inside), façades with recessed windows, doors, balconies, pilasters and shop fronts, fences,
bollards, sign posts, bus shelters, benches, bins, low walls, utility cabinets, hydrants, parking
meters and bicycle racks; and the ground's height (road camber, sidewalks at kerb height).

Every generator takes a generator `rng` and a pose and returns a `Clutter`: the mesh, the polygon
that encloses it (`footprint`), the polygon it stands on (`base`), its radar scatterers and, for
opaque masonry, the boxes that occlude the radar. Numbers are drawn from documented ranges
(domain randomization where physics or practice gives a range). `world.py` places the pieces.

Reflectances are diffuse albedos at 905 nm (materials.py); RCS values are dBsm at 77 GHz, mean and
1 sigma of a Gaussian in dB, with the reasoning next to each. Two formulas recur: a vertical metal
cylinder of radius a seen broadside over an effective length L has sigma = 2 pi a L^2 / lambda
(lambda = 3.9 mm; L ~ 0.5 m as for the street lights in world.py), and a dielectric returns the
metal value times its Fresnel power reflectance |Gamma|^2 = ((sqrt(eps) - 1) / (sqrt(eps) + 1))^2
(concrete eps ~ 5.5 -> 0.16, -8 dB; dry wood and plastics eps ~ 2-2.5 -> ~0.05, -13 dB).
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from enum import IntEnum
from itertools import pairwise

import cv2
import numpy as np

from lirafusion.sim.materials import REFLECTANCE, Material
from lirafusion.sim.mesh import TriMesh, boxes_mesh
from lirafusion.sim.raycast import STATIC_OWNER
from lirafusion.sim.roads import KERB_HEIGHT_M

class ScattererKind(IntEnum):
    """What a static radar scatterer belongs to (world.StaticScatterers.kind)."""

    POLE = 0
    SIGN = 1
    FACADE = 2
    CORNER = 3
    RAIL_POST = 4
    KERB = 5
    TRUNK = 6
    HEDGE = 7
    BUSH = 8
    FENCE_POST = 9
    BOLLARD = 10
    SHELTER = 11
    BENCH = 12
    BIN = 13
    WALL = 14
    BIKE_RACK = 15
    CABINET = 16
    HYDRANT = 17
    PARKING_METER = 18


# --- radar cross sections (dBsm at 77 GHz: mean, 1 sigma) -------------------------------------------------
# Foliage: leaves are lossy water-bearing dielectrics that scatter diffusely; at millimetre waves the
# backscatter coefficient of trees and shrubs is of order sigma0 ~ -10 dB per m^2 of illuminated
# area (Ulaby & Dobson 1989, Handbook of Radar Scattering Statistics for Terrain, trees at 35-95 GHz).
# A 2 m stretch of a ~1 m tall hedge (~2 m^2) gives -7 dBsm; a bush of ~1 m^2 -10 dBsm.
RCS_HEDGE_DBSM = (-7.0, 5.0)
RCS_BUSH_DBSM = (-10.0, 5.0)
HEDGE_SCATTERER_SPACING_M = 2.0
# Steel fence posts (a ~3 cm): 2 pi a L^2 / lambda ~ 11 dBsm broadside, less off broadside and for
# square tubes whose flat faces only return near normal incidence -> 8; timber posts -10 dB (Fresnel).
RCS_FENCE_POST_METAL_DBSM = (8.0, 4.0)
RCS_FENCE_POST_WOOD_DBSM = (-2.0, 4.0)
# Bollards: steel a ~ 7.5 cm -> ~15 dBsm broadside (cylinder formula), a little less for paint and
# domes; concrete ones -8 dB (Fresnel).
RCS_BOLLARD_STEEL_DBSM = (13.0, 4.0)
RCS_BOLLARD_CONCRETE_DBSM = (5.0, 4.0)
# Bus shelter: its steel corner posts (a ~ 4-5 cm -> ~13 dBsm each) and the glass/ground dihedrals.
RCS_SHELTER_POST_DBSM = (12.0, 4.0)
# Bench: small plates and thin legs, a few dBsm, strongly aspect dependent.
RCS_BENCH_DBSM = (3.0, 5.0)
# Litter bin: a steel cylinder a ~ 0.25 m -> ~20 dBsm broadside over 0.5 m; short, lidded and
# perforated -> 15; plastic bins -13 dB (Fresnel).
RCS_BIN_METAL_DBSM = (15.0, 4.0)
RCS_BIN_PLASTIC_DBSM = (3.0, 4.0)
# Low masonry walls: flat faces return specularly only near normal incidence; like the façades of
# world.py (2 dBsm) but lower and shorter: 0 dBsm per 3 m.
RCS_WALL_DBSM = (0.0, 5.0)
WALL_SCATTERER_SPACING_M = 3.0
# Bicycle rack hoop: two vertical 50 mm tubes (a 2.5 cm -> ~10 dBsm each) seen at varying aspect.
RCS_RACK_HOOP_DBSM = (8.0, 4.0)
# Utility cabinet: a metal box; its flat faces flash only within a fraction of a degree, but the
# box/ground dihedral and corners give ~10-20 dBsm over most aspects.
RCS_CABINET_DBSM = (15.0, 5.0)
# Hydrant: cast iron, a ~ 0.1 m -> ~16 dBsm broadside, short and knobbly -> 10.
RCS_HYDRANT_DBSM = (10.0, 4.0)
# Parking meter: a thin post (a 4 cm) and a small head.
RCS_PARKING_METER_DBSM = (5.0, 4.0)

# --- reflectance ranges at 905 nm (per object; materials.py has the class means) ---------------------
FOLIAGE_REFLECTANCE = (0.35, 0.55)  # leaves on the NIR plateau; darker, dusty evergreen leaves lower
BARK_REFLECTANCE = (0.22, 0.40)
TIMBER_REFLECTANCE = (0.25, 0.50)  # weathered to fresh wood
# Clear float glass reflects ~4 % per surface (Fresnel, n = 1.5), specularly: away from the sensor
# except near normal incidence; most of the beam goes through (interior returns are not modelled).
# As a diffuse-equivalent albedo a pane is 0.002-0.01 (dust and droplets), so it returns only within
# ~15-30 m and at near-normal incidence (lidar.py's threshold: 0.1 at 100 m).
PANE_REFLECTANCE = (0.002, 0.01)  # log-uniform
WALL_REFLECTANCE = (0.35, 0.1, 0.1, 0.7)  # façade walls: mean, sigma, clipped to [lo, hi] (world.py)
STREET_METAL_REFLECTANCE = (0.08, 0.5)  # painted steel (black/green to light grey), galvanised
CONCRETE_REFLECTANCE = (0.25, 0.45)
BRICK_REFLECTANCE = (0.18, 0.38)
PLASTIC_REFLECTANCE = (0.1, 0.6)  # bins, cabinets, awning fabric: many colours
DOOR_REFLECTANCE = (0.1, 0.45)

# --- vegetation ---------------------------------------------------------------------------------------
# Leaf area density (one-sided leaf area per crown volume) of broadleaf crowns: ~0.3-2 m^2/m^3 in
# forestry measurements; street trees are pruned and open, hedges are clipped dense. With randomly
# oriented leaves (projection factor G = 0.5) a beam through a crown of depth d is blocked with
# probability 1 - exp(-G LAD d): a 3.5 m crown at LAD 1.2 lets ~12 % of the rays through its centre
# and about a third through its fringe.
TREE_LAD_M2_M3 = (0.8, 2.0)
HEDGE_LAD_M2_M3 = (1.5, 3.0)
BUSH_LAD_M2_M3 = (1.0, 2.5)
# Leaf-clump triangles (circumradius): real leaves are 5-10 cm, but the HDL-32E's beams are 6 cm
# apart at 10 m in azimuth and 23 cm in elevation, so clumps of 0.1-0.2 m keep the porosity right.
LEAF_SIZE_M = (0.10, 0.18)
HEDGE_LEAF_SIZE_M = (0.12, 0.18)
TREE_MAX_LEAVES = 1100  # triangle budget per crown: larger clumps past it, the same leaf area
VERGE_TREE_MAX_LEAVES = 1600
HEDGE_MAX_LEAVES_PER_M = 130
# Shell weighting: foliage concentrates at the crown's periphery (light), the inside is branches.
LEAF_SHELL_WEIGHT = 0.65  # acceptance 1 - w + w q^2 at normalized envelope radius q
# Street trees (kerb side): clear trunk 2.5-3.5 m so walkers pass beneath (footway clearance ~2.4-2.5 m
# in street-tree pruning practice); trunks 0.18-0.4 m across; crowns 2.5-5 m.
TRUNK_RADIUS_M = (0.09, 0.2)
CLEAR_TRUNK_M = (2.5, 3.5)
CROWN_WIDTH_M = (2.5, 5.0)
CROWN_HEIGHT_M = (2.5, 5.0)
CROWN_LOBES = (3, 7)
BRANCHES = (3, 6)
# Verge trees (behind the sidewalk): larger and older.
VERGE_TRUNK_RADIUS_M = (0.15, 0.3)
VERGE_CLEAR_TRUNK_M = (2.5, 4.5)
VERGE_CROWN_WIDTH_M = (4.0, 7.5)
VERGE_CROWN_HEIGHT_M = (4.0, 7.0)
HEDGE_WIDTH_M = (0.6, 1.2)
HEDGE_HEIGHT_M = (0.8, 1.8)
BUSH_WIDTH_M = (0.6, 1.8)
BUSH_HEIGHT_M = (0.5, 1.5)
LEAF_MIN_HEAD_CLEARANCE_M = 2.4  # no leaf below this over a sidewalk (walkers are <= 2.2 m tall)

# --- façades ------------------------------------------------------------------------------------------
GROUND_FLOOR_SHOP_M = (3.4, 4.6)  # shop storeys are tall
GROUND_FLOOR_M = (2.9, 3.5)
STOREY_M = (2.8, 3.5)
BAY_M = (2.2, 3.6)  # window pitch of punched façades
CURTAIN_BAY_M = (1.2, 1.8)  # mullion pitch of curtain walls
WINDOW_RECESS_M = (0.1, 0.3)  # pane set back from the wall face (issue 14)
CURTAIN_RECESS_M = (0.08, 0.15)
BALCONY_DEPTH_M = (1.0, 1.5)
BALCONY_SLAB_M = (0.15, 0.22)
RAILING_HEIGHT_M = (0.95, 1.1)
BALUSTER_PITCH_M = (0.11, 0.16)
PILASTER_WIDTH_M = (0.3, 0.6)
PILASTER_DEPTH_M = (0.12, 0.35)
CORNICE_DEPTH_M = (0.15, 0.4)
AWNING_PROJECTION_M = (1.0, 2.2)
AWNING_MIN_CLEARANCE_M = 2.5  # lowest edge of an awning above the ground (walkers <= 2.2 m)
SHOP_UNIT_M = (4.0, 10.0)

# --- street furniture -----------------------------------------------------------------------------------
BOLLARD_RADIUS_M = (0.07, 0.12)
BOLLARD_HEIGHT_M = (0.8, 1.05)
SIGN_POST_HEIGHT_M = (2.6, 3.3)
SIGN_PLATE_WIDTH_M = (0.45, 0.65)
BIN_RADIUS_M = (0.2, 0.3)
BIN_HEIGHT_M = (0.8, 1.05)
BENCH_LENGTH_M = (1.5, 2.2)
BENCH_DEPTH_M = (0.42, 0.55)
BENCH_SEAT_M = (0.42, 0.48)
CABINET_SIZE_M = ((0.5, 1.2), (0.3, 0.5), (0.9, 1.6))  # width, depth, height
SHELTER_LENGTH_M = (3.0, 6.0)
SHELTER_DEPTH_M = (1.3, 1.7)
SHELTER_HEIGHT_M = (2.3, 2.6)
WALL_HEIGHT_M = (0.3, 1.2)
WALL_THICKNESS_M = (0.2, 0.35)
FENCE_HEIGHT_M = {"rail": (1.0, 1.2), "mesh": (1.2, 2.2), "picket": (0.9, 1.3)}
FENCE_POST_PITCH_M = (2.0, 2.6)
# Weld-mesh panels have ~5 mm wires at ~5 cm: ~18 % blocked per direction. Bars 0.2 m apart and
# 3.5 cm wide block the same share at a tenth of the triangles.
MESH_BAR_PITCH_M = 0.2
MESH_BAR_WIDTH_M = 0.035
# Bicycle racks: Sheffield hoops ~0.75-0.85 m tall and wide, 50 mm tube; bikes 0.75-1.0 m apart side
# by side (row racks) or ~2 m end to end along a kerb (inline racks).
RACK_HOOP_HEIGHT_M = (0.75, 0.85)
RACK_SLOT_PITCH_M = (0.75, 1.0)
RACK_INLINE_SLOT_M = (1.9, 2.2)
RACK_BIKE_LENGTH_MAX_M = 1.9
RACK_BIKE_WIDTH_MAX_M = 0.56  # inline racks (kerb zone); row racks take the pitch less 8 cm
RACK_BOX_HEIGHT_M = 1.3  # the annotated rack box holds the bikes' centres (nuScenes annotates it so)

# --- ground ---------------------------------------------------------------------------------------------
# Roads are crowned for drainage: a 1.5-2 % cross slope from the centreline down to the gutter is the
# usual design (AASHTO "Green Book" normal crown). The crown is capped so it stays well below the top
# of the kerb (0.15 m): water must still drain to the gutter at wide carriageways.
CAMBER_SLOPE = 0.02
CAMBER_CAP_M = 0.10
GROUND_HEIGHT_RESOLUTION_M = 0.5

RackLayout = str  # "row" (bikes side by side, across the kerb) or "inline" (end to end along it)


# --- the result type --------------------------------------------------------------------------------------
@dataclass
class Clutter:
    """One piece of street clutter, world frame."""

    kind: str
    mesh: TriMesh
    footprint: np.ndarray  # (K, 2) polygon enclosing every vertex of the mesh (xy)
    base: np.ndarray  # (K, 2) polygon of what stands on the ground (placement collisions)
    scatterers: np.ndarray  # (S, 5): x, y, z, rcs dBsm, ScattererKind
    occluders: np.ndarray  # (B, 9) radar occluder boxes: cx, cy, cz, hx, hy, hz, yaw, reflectance, material
    overhead: list[np.ndarray] = field(default_factory=list)  # polygons of parts over other ground (awnings)
    z_range: tuple[float, float] = (0.0, 0.0)


@dataclass
class Placement:
    """What the world keeps of a placed piece (its mesh goes into World.meshes)."""

    kind: str
    footprint: np.ndarray  # (K, 2)
    base: np.ndarray  # (K, 2)
    n_triangles: int
    z_range: tuple[float, float]
    tris: tuple[int, int] = (0, 0)  # its triangles in World.meshes
    scat: tuple[int, int] = (0, 0)  # its rows in World.scatterers
    occ: tuple[int, int] = (0, 0)  # its rows in World.occluders
    rack: int = -1  # its index in World.bike_racks, if it is a rack


@dataclass
class BikeRack:
    """A bicycle rack: the annotated box (nuScenes conventions) and the slots bicycles park in."""

    center: np.ndarray  # (3,) box centre, world
    size: np.ndarray  # (3,) w, l, h; l along `yaw`
    yaw: float
    slots: np.ndarray  # (K, 3): x, y, yaw of a parked bicycle's box centre, world
    max_wl: tuple[float, float]  # the largest bicycle (width, length) a slot takes
    base_z: float  # the ground under it

    def contains(self, xyz: np.ndarray) -> np.ndarray:
        """(N,) bool: points inside the box (closed)."""
        d = np.asarray(xyz, np.float64).reshape(-1, 3) - self.center
        c, s = np.cos(self.yaw), np.sin(self.yaw)
        lx, ly = c * d[:, 0] + s * d[:, 1], -s * d[:, 0] + c * d[:, 1]
        w, l, h = self.size
        eps = 1e-6
        return (np.abs(lx) <= l / 2 + eps) & (np.abs(ly) <= w / 2 + eps) & (np.abs(d[:, 2]) <= h / 2 + eps)


@dataclass
class GroundHeight:
    """Ground height of the world on a regular grid: z[i, j] is the height at
    (origin[0] + j * resolution, origin[1] + i * resolution) (rows along +y, unlike the map raster).
    Carriageways are crowned (0 at the kerb line, CAMBER_SLOPE up toward the middle, capped at
    CAMBER_CAP_M); everything off the carriageway is at kerb height, except the grid nodes within one
    cell diagonal of it, which stay at gutter height so the step lies under the kerb solids."""

    z: np.ndarray  # (ny, nx) float32
    resolution: float = GROUND_HEIGHT_RESOLUTION_M
    origin: tuple[float, float] = (0.0, 0.0)
    _flat: np.ndarray | None = field(default=None, init=False, repr=False, compare=False)
    _range: tuple[np.ndarray, tuple[float, float]] | None = field(default=None, init=False, repr=False, compare=False)

    def height(self, xy: np.ndarray) -> np.ndarray:
        """Bilinear height at world xy (..., 2); clamped at the grid's border."""
        xy = np.asarray(xy, np.float64)
        return self.height_xy(xy[..., 0], xy[..., 1])

    def height_xy(self, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        """`height` with x and y apart (float64 arrays of one shape): the same operations in the same
        order, so the same bits, with the node values gathered from a flat float64 copy of z (the
        float32 values convert exactly) and fewer temporaries (the ray caster calls it per sweep)."""
        ny, nx = self.z.shape
        flat = self._flat
        if flat is None or flat.size != self.z.size:
            flat = self._flat = self.z.astype(np.float64).reshape(-1)
        fx = np.subtract(x, self.origin[0], dtype=np.float64)
        fx /= self.resolution
        np.clip(fx, 0.0, nx - 1.000001, out=fx)
        fy = np.subtract(y, self.origin[1], dtype=np.float64)
        fy /= self.resolution
        np.clip(fy, 0.0, ny - 1.000001, out=fy)
        j = fx.astype(np.int64)  # fx >= 0: truncation is the floor
        k = fy.astype(np.int64)
        ax, ay = fx - j, fy - k
        k *= nx
        k += j
        bx = 1 - ax
        top = bx * flat.take(k)
        top += ax * flat.take(k + 1)
        k += nx
        bottom = bx * flat.take(k)
        bottom += ax * flat.take(k + 1)
        top *= 1 - ay
        bottom *= ay
        top += bottom
        return top

    @property
    def z_range(self) -> tuple[float, float]:
        """The lowest and highest node (the bilinear height never leaves this range); kept per z array (the
        ray caster asks every sweep, a min and max over the grid cost ~0.4 ms)."""
        cached = self._range
        if cached is None or cached[0] is not self.z:
            cached = self._range = (self.z, (float(self.z.min()), float(self.z.max())))
        return cached[1]

    def node_xy(self) -> tuple[np.ndarray, np.ndarray]:
        """World x (nx,) and y (ny,) of the grid nodes."""
        ny, nx = self.z.shape
        return self.origin[0] + self.resolution * np.arange(nx), self.origin[1] + self.resolution * np.arange(ny)


def ground_height_map(material: np.ndarray, map_resolution: float, resolution: float = GROUND_HEIGHT_RESOLUTION_M
                      ) -> GroundHeight:
    """The ground's height from a ground-material raster in nuScenes map convention (world.GroundMap)."""
    step = max(round(0.3 / map_resolution), 1)  # distances on a ~0.3 m raster: ample for a 0.5 m grid
    coarse = np.ascontiguousarray(material[::-1][::step, ::step])  # rows along +y
    cw = ((coarse == Material.ASPHALT) | (coarse == Material.LANE_PAINT)).astype(np.uint8)
    res_c = map_resolution * step
    d_in = cv2.distanceTransform(cw, cv2.DIST_L2, 5) * res_c  # to the nearest off-carriageway cell
    d_out = cv2.distanceTransform(1 - cw, cv2.DIST_L2, 5) * res_c  # to the nearest carriageway cell
    h, w = material.shape
    nx = int(np.floor((w - 1) * map_resolution / resolution)) + 1
    ny = int(np.floor((h - 1) * map_resolution / resolution)) + 1
    jj = np.minimum(np.round(np.arange(nx) * resolution / res_c).astype(np.int64), cw.shape[1] - 1)
    ii = np.minimum(np.round(np.arange(ny) * resolution / res_c).astype(np.int64), cw.shape[0] - 1)
    on = cw[np.ix_(ii, jj)].astype(bool)
    din = d_in[np.ix_(ii, jj)]
    dout = d_out[np.ix_(ii, jj)]
    camber = np.minimum(CAMBER_SLOPE * np.maximum(din - 0.5 * res_c, 0.0), CAMBER_CAP_M)
    # Off the carriageway: kerb height, but nodes so near it that a bilinear cell could span the kerb
    # line stay at gutter height (the kerb solids cover that strip).
    kerb = np.where(dout > resolution * np.sqrt(2.0) + res_c, KERB_HEIGHT_M, 0.0)
    return GroundHeight(np.where(on, camber, kerb).astype(np.float32), resolution, (0.0, 0.0))


# --- mesh building helpers --------------------------------------------------------------------------------
def _u(rng: np.random.Generator, lo_hi: tuple[float, float]) -> float:
    return float(rng.uniform(*lo_hi))


def _logu(rng: np.random.Generator, lo_hi: tuple[float, float]) -> float:
    return float(np.exp(rng.uniform(np.log(lo_hi[0]), np.log(lo_hi[1]))))


def _rot(yaw: float) -> np.ndarray:
    c, s = np.cos(yaw), np.sin(yaw)
    return np.array([[c, -s], [s, c]])


def _to_world(poly: np.ndarray, x: float, y: float, yaw: float) -> np.ndarray:
    return np.asarray(poly, np.float64).reshape(-1, 2) @ _rot(yaw).T + np.array([x, y])


def rect(x0: float, x1: float, y0: float, y1: float) -> np.ndarray:
    return np.array([[x0, y0], [x1, y0], [x1, y1], [x0, y1]], np.float64)


def disc(r: float, n: int = 12, cx: float = 0.0, cy: float = 0.0) -> np.ndarray:
    """A polygon enclosing the circle of radius r (circumscribed n-gon)."""
    a = 2 * np.pi * (np.arange(n) + 0.5) / n
    rr = r / np.cos(np.pi / n)
    return np.stack([cx + rr * np.cos(a), cy + rr * np.sin(a)], axis=1)


def strip(line: np.ndarray, d0: float, d1: float) -> np.ndarray:
    """The polygon between offsets d0 and d1 (left positive) of a polyline, ends squared off."""
    line = np.asarray(line, np.float64)
    seg = np.diff(line, axis=0)
    t = seg / np.maximum(np.linalg.norm(seg, axis=1, keepdims=True), 1e-9)
    tv = np.concatenate([t[:1], t[:-1] + t[1:], t[-1:]])
    tv /= np.maximum(np.linalg.norm(tv, axis=1, keepdims=True), 1e-9)
    nv = np.stack([-tv[:, 1], tv[:, 0]], axis=1)
    # Mitre so the offset is exact along both segments of a vertex (curves here are gentle).
    cosh = np.ones(len(line))
    cosh[1:-1] = np.maximum(np.einsum("ij,ij->i", nv[1:-1], np.stack([-t[:-1, 1], t[:-1, 0]], axis=1)), 0.5)
    nv = nv / cosh[:, None]
    return np.concatenate([line + d0 * nv, (line + d1 * nv)[::-1]])


class _Builder:
    """Collects parts in an item's own frame (x along it, y across, z up from its base)."""

    def __init__(self) -> None:
        self.boxes: list[tuple] = []
        self.verts: list[np.ndarray] = []
        self.tris: list[np.ndarray] = []
        self.mats: list[np.ndarray] = []
        self.refls: list[np.ndarray] = []
        self.scat: list[tuple] = []
        self.occ: list[tuple] = []
        self._nv = 0

    def box(self, x0, x1, y0, y1, z0, z1, mat: Material, refl: float, yaw: float = 0.0) -> None:
        self.boxes.append(((x0 + x1) / 2, (y0 + y1) / 2, (z0 + z1) / 2, abs(x1 - x0) / 2, abs(y1 - y0) / 2,
                           abs(z1 - z0) / 2, yaw, int(mat), float(refl)))

    def mesh(self, v: np.ndarray, t: np.ndarray, mat, refl) -> None:
        v = np.asarray(v, np.float64).reshape(-1, 3)
        t = np.asarray(t, np.int64).reshape(-1, 3)
        self.verts.append(v)
        self.tris.append(t + self._nv)
        self.mats.append(np.broadcast_to(np.asarray(mat, np.int16), (len(t),)))
        self.refls.append(np.broadcast_to(np.asarray(refl, np.float32), (len(t),)))
        self._nv += len(v)

    def quad(self, a, b, c, d, mat: Material, refl: float) -> None:
        self.mesh(np.array([a, b, c, d], np.float64), [[0, 1, 2], [0, 2, 3]], int(mat), refl)

    def vquads(self, x0: np.ndarray, y0: np.ndarray, x1: np.ndarray, y1: np.ndarray, z0, z1, mat: Material,
               refl: float) -> None:
        """Vertical quads (x0, y0) -> (x1, y1) from z0 to z1, vectorized."""
        x0, y0, x1, y1 = (np.atleast_1d(np.asarray(a, np.float64)) for a in (x0, y0, x1, y1))
        n = len(x0)
        z0 = np.broadcast_to(np.asarray(z0, np.float64), (n,))
        z1 = np.broadcast_to(np.asarray(z1, np.float64), (n,))
        v = np.stack([np.stack([x0, y0, z0], 1), np.stack([x1, y1, z0], 1), np.stack([x1, y1, z1], 1),
                      np.stack([x0, y0, z1], 1)], axis=1).reshape(-1, 3)
        t = (np.array([[0, 1, 2], [0, 2, 3]])[None] + 4 * np.arange(n)[:, None, None]).reshape(-1, 3)
        self.mesh(v, t, int(mat), refl)

    def prism(self, x: float, y: float, z0: float, z1: float, r: float, sides: int, mat: Material, refl: float,
              top: bool = True, phase: float = 0.0) -> None:
        """A vertical polygonal cylinder (open bottom: it stands on something)."""
        a = phase + 2 * np.pi * np.arange(sides) / sides
        ring = np.stack([x + r * np.cos(a), y + r * np.sin(a)], axis=1)
        v = np.concatenate([np.column_stack([ring, np.full(sides, z0)]), np.column_stack([ring, np.full(sides, z1)])])
        k = np.arange(sides)
        k1 = (k + 1) % sides
        t = np.concatenate([np.stack([k, k1, k1 + sides], 1), np.stack([k, k1 + sides, k + sides], 1)])
        if top:
            t = np.concatenate([t, np.stack([np.full(sides - 2, sides), sides + k[1:-1], sides + k[2:]], 1)])
        self.mesh(v, t, int(mat), refl)

    def tube(self, p0, p1, r: float, sides: int, mat: Material, refl: float) -> None:
        """An open polygonal cylinder between two points (branches, rack hoops)."""
        p0, p1 = np.asarray(p0, np.float64), np.asarray(p1, np.float64)
        w = p1 - p0
        w /= max(np.linalg.norm(w), 1e-9)
        a = np.array([1.0, 0.0, 0.0]) if abs(w[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
        u = np.cross(w, a)
        u /= np.linalg.norm(u)
        v2 = np.cross(w, u)
        ang = 2 * np.pi * np.arange(sides) / sides
        ring = r * (np.cos(ang)[:, None] * u + np.sin(ang)[:, None] * v2)
        v = np.concatenate([p0 + ring, p1 + ring])
        k = np.arange(sides)
        k1 = (k + 1) % sides
        self.mesh(v, np.concatenate([np.stack([k, k1, k1 + sides], 1), np.stack([k, k1 + sides, k + sides], 1)]),
                  int(mat), refl)

    def polygon(self, pts: np.ndarray, mat: Material, refl: float) -> None:
        """A flat convex polygon (K, 3) as a fan."""
        k = len(pts)
        self.mesh(pts, np.stack([np.zeros(k - 2, np.int64), np.arange(1, k - 1), np.arange(2, k)], 1), int(mat), refl)

    def scatter(self, x: float, y: float, z: float, rcs: float, kind: ScattererKind) -> None:
        self.scat.append((x, y, z, rcs, int(kind)))

    def occluder(self, x0, x1, y0, y1, z0, z1, mat: Material, refl: float) -> None:
        self.occ.append(((x0 + x1) / 2, (y0 + y1) / 2, (z0 + z1) / 2, abs(x1 - x0) / 2, abs(y1 - y0) / 2,
                         abs(z1 - z0) / 2, 0.0, float(refl), int(mat)))

    def finish(self, kind: str, x: float, y: float, z: float, yaw: float, footprint: np.ndarray,
               base: np.ndarray | None = None, overhead: Sequence[np.ndarray] = ()) -> Clutter:
        parts = []
        if self.boxes:
            b = np.array(self.boxes, np.float64)
            parts.append(boxes_mesh(b[:, 0:3], b[:, 3:6], b[:, 6], b[:, 7].astype(np.int16), b[:, 8], STATIC_OWNER))
        if self.verts:
            parts.append(TriMesh(np.concatenate(self.verts), np.concatenate(self.tris), np.concatenate(self.mats),
                                 np.concatenate(self.refls), STATIC_OWNER))
        mesh = TriMesh.concat(parts).posed(x, y, z, yaw)
        scat = np.array(self.scat, np.float64).reshape(-1, 5)
        if len(scat):
            scat[:, 0:2] = _to_world(scat[:, 0:2], x, y, yaw)
            scat[:, 2] += z
        occ = np.array(self.occ, np.float64).reshape(-1, 9)
        if len(occ):
            occ[:, 0:2] = _to_world(occ[:, 0:2], x, y, yaw)
            occ[:, 2] += z
            occ[:, 6] += yaw
        fp = _to_world(footprint, x, y, yaw)
        bp = fp if base is None else _to_world(base, x, y, yaw)
        zr = (float(mesh.vertices[:, 2].min()), float(mesh.vertices[:, 2].max())) if len(mesh) else (z, z)
        return Clutter(kind, mesh, fp, bp, scat, occ, [_to_world(o, x, y, yaw) for o in overhead], zr)


def _leaf_triangles(rng: np.random.Generator, centres: np.ndarray, size: np.ndarray) -> np.ndarray:
    """(N, 3, 3) small triangles around `centres`, randomly oriented (isotropic normals)."""
    n = len(centres)
    nrm = rng.normal(size=(n, 3))
    nrm /= np.maximum(np.linalg.norm(nrm, axis=1, keepdims=True), 1e-9)
    a = np.where(np.abs(nrm[:, :1]) < 0.9, np.array([[1.0, 0.0, 0.0]]), np.array([[0.0, 1.0, 0.0]]))
    u = np.cross(nrm, a)
    u /= np.linalg.norm(u, axis=1, keepdims=True)
    v = np.cross(nrm, u)
    ang = rng.uniform(0, 2 * np.pi, n)[:, None] + np.array([0.0, 2 * np.pi / 3, 4 * np.pi / 3]) \
        + rng.uniform(-0.4, 0.4, (n, 3))
    r = size[:, None] * rng.uniform(0.7, 1.0, (n, 3))
    ring = np.cos(ang)[..., None] * u[:, None, :] + np.sin(ang)[..., None] * v[:, None, :]
    return centres[:, None, :] + r[..., None] * ring


def _lobes(rng: np.random.Generator, half: np.ndarray, centre: np.ndarray, n: int) -> tuple[np.ndarray, np.ndarray]:
    """A lumpy envelope: n ellipsoid lobes (centres (n, 3), radii (n, 3)) around `centre`."""
    off = rng.uniform(-1, 1, (n, 3)) * half * np.array([0.35, 0.35, 0.3])
    off[0] = 0.0  # one lobe on the axis keeps the crown on its trunk
    radii = half * rng.uniform(0.5, 0.7, (n, 3))
    radii[0] = half * rng.uniform(0.8, 0.95, 3)  # the union spans about the nominal crown size
    return centre + off, radii


def _sample_in_lobes(rng: np.random.Generator, cen: np.ndarray, rad: np.ndarray, n: int, shell: float
                     ) -> tuple[np.ndarray, float]:
    """n points in the union of ellipsoids, denser toward the surface; and the union's volume."""
    lo = (cen - rad).min(axis=0)
    hi = (cen + rad).max(axis=0)
    vol_box = float(np.prod(hi - lo))
    out: list[np.ndarray] = []
    got, inside_count, drawn = 0, 0, 0
    while got < n and drawn < 60 * max(n, 1) + 1000:
        m = max(3 * (n - got), 256)
        p = lo + rng.random((m, 3)) * (hi - lo)
        q = np.min(np.sqrt((((p[:, None, :] - cen[None]) / rad[None]) ** 2).sum(-1)), axis=1)
        inside = q < 1.0
        inside_count += int(inside.sum())
        drawn += m
        acc = inside & (rng.random(m) < 1.0 - shell + shell * q**2)
        out.append(p[acc])
        got += int(acc.sum())
    pts = np.concatenate(out)[:n] if out else np.zeros((0, 3))
    return pts, vol_box * inside_count / max(drawn, 1)


def _envelope_volume(rng: np.random.Generator, cen: np.ndarray, rad: np.ndarray) -> float:
    lo, hi = (cen - rad).min(axis=0), (cen + rad).max(axis=0)
    p = lo + rng.random((2000, 3)) * (hi - lo)
    q = np.min(np.sqrt((((p[:, None, :] - cen[None]) / rad[None]) ** 2).sum(-1)), axis=1)
    return float(np.prod(hi - lo) * np.mean(q < 1.0))


LeafFilter = Callable[[np.ndarray], np.ndarray]  # (N, 3, 3) world triangles -> (N,) keep


def _add_leaves(b: _Builder, rng: np.random.Generator, pts: np.ndarray, size: float, refl: float,
                keep: LeafFilter | None, to_world: Callable[[np.ndarray], np.ndarray]) -> None:
    tri = _leaf_triangles(rng, pts, np.full(len(pts), size))
    if keep is not None and len(tri):
        tri = tri[keep(to_world(tri))]
    if len(tri):
        b.mesh(tri.reshape(-1, 3), np.arange(3 * len(tri)).reshape(-1, 3), int(Material.FOLIAGE), refl)


def _pose_fn(x: float, y: float, z: float, yaw: float) -> Callable[[np.ndarray], np.ndarray]:
    c, s = np.cos(yaw), np.sin(yaw)

    def f(p: np.ndarray) -> np.ndarray:
        # The same float32 roundings as TriMesh and TriMesh.posed, so a filter sees the stored vertices.
        p = np.asarray(p, np.float32).astype(np.float64)
        out = np.empty_like(p)
        out[..., 0] = c * p[..., 0] - s * p[..., 1] + x
        out[..., 1] = s * p[..., 0] + c * p[..., 1] + y
        out[..., 2] = p[..., 2] + z
        return out.astype(np.float32).astype(np.float64)

    return f


# --- vegetation ------------------------------------------------------------------------------------------
def tree(rng: np.random.Generator, xy: np.ndarray, base_z: float = KERB_HEIGHT_M, *, verge: bool = False,
         crown_width: float | None = None, crown_height: float | None = None, clear_height: float | None = None,
         keep: LeafFilter | None = None) -> Clutter:
    """A tree: a polygonal trunk with a few branches and a porous crown of leaf clumps inside a lumpy
    envelope of ellipsoid lobes. `keep` drops leaves the world has no room for (over the carriageway,
    inside buildings)."""
    trunk_r = _u(rng, VERGE_TRUNK_RADIUS_M if verge else TRUNK_RADIUS_M)
    clear = clear_height if clear_height is not None else _u(rng, VERGE_CLEAR_TRUNK_M if verge else CLEAR_TRUNK_M)
    cw = crown_width if crown_width is not None else _u(rng, VERGE_CROWN_WIDTH_M if verge else CROWN_WIDTH_M)
    ch = crown_height if crown_height is not None else _u(rng, VERGE_CROWN_HEIGHT_M if verge else CROWN_HEIGHT_M)
    half = np.array([cw / 2, cw / 2, ch / 2])
    n_lobes = int(rng.integers(CROWN_LOBES[0], CROWN_LOBES[1] + 1))
    # The lowest lobes may reach below the crown base; leaves there are pruned (clear height).
    cen, rad = _lobes(rng, half, np.array([0.0, 0.0, clear + ch / 2]), n_lobes)
    b = _Builder()
    world = _pose_fn(float(xy[0]), float(xy[1]), base_z, 0.0)
    lean = rng.normal(0, 0.03, 2) * clear
    lean *= min(1.0, 0.12 / max(float(np.hypot(*lean)), 1e-9))  # a slight lean, never over the kerb
    top = np.array([lean[0], lean[1], clear + 0.35 * ch])
    b.tube([0.0, 0.0, 0.0], top, trunk_r, 7, Material.WOOD, _u(rng, BARK_REFLECTANCE))
    b.verts[-1][:7, 2] = 0.0  # the leaning trunk's foot ring lies flat on the ground
    bark = _u(rng, BARK_REFLECTANCE)
    for _ in range(int(rng.integers(BRANCHES[0], BRANCHES[1] + 1))):
        k = int(rng.integers(0, n_lobes))
        start = (np.array([lean[0], lean[1], 0.0]) * rng.uniform(0.6, 1.0)
                 + np.array([0, 0, clear + rng.uniform(0, 0.3) * ch]))
        end = start + rng.uniform(0.6, 0.9) * (cen[k] + rng.uniform(-0.5, 0.5, 3) * rad[k] - start)
        r_b = trunk_r * rng.uniform(0.3, 0.5)
        for frac in (1.0, 0.5):  # a branch the world has no room for is cut back, or left out
            tb = _Builder()
            tb.tube(start, start + frac * (end - start), r_b, 5, Material.WOOD, bark)
            tri = tb.verts[0][tb.tris[0]]
            if keep is None or keep(world(tri)).all():
                b.mesh(tb.verts[0], tb.tris[0], int(Material.WOOD), bark)
                break
    lad = _u(rng, TREE_LAD_M2_M3) * (0.7 if verge else 1.0)
    size = _u(rng, LEAF_SIZE_M)
    vol = _envelope_volume(rng, cen, rad)
    cap = VERGE_TREE_MAX_LEAVES if verge else TREE_MAX_LEAVES
    leaf_area = 0.94 * size**2  # mean area of the clump triangles drawn by _leaf_triangles
    n = int(lad * vol / leaf_area)
    if n > cap:  # same leaf area, fewer and larger clumps
        size *= np.sqrt(n / cap)
        n = cap
    pts, _ = _sample_in_lobes(rng, cen, rad, n, LEAF_SHELL_WEIGHT)
    pts = pts[pts[:, 2] >= max(clear, LEAF_MIN_HEAD_CLEARANCE_M) + size]
    _add_leaves(b, rng, pts, size, _u(rng, FOLIAGE_REFLECTANCE), keep, world)
    b.scatter(0.0, 0.0, 0.8, float(rng.normal(0.0, 3.0)), ScattererKind.TRUNK)  # world.py RCS_TRUNK_DBSM
    reach = float(np.max(np.hypot(cen[:, 0], cen[:, 1]) + rad[:, :2].max(axis=1))) + size + 0.05
    reach = max(reach, float(np.hypot(*lean)) + trunk_r + 0.05)
    return b.finish("verge_tree" if verge else "tree", float(xy[0]), float(xy[1]), base_z, 0.0, disc(reach, 16),
                    disc(trunk_r + 0.05, 8))


def bush(rng: np.random.Generator, xy: np.ndarray, base_z: float = KERB_HEIGHT_M, *, keep: LeafFilter | None = None,
         width: float | None = None, height: float | None = None) -> Clutter:
    """A free-standing shrub: one to three dense lobes on the ground."""
    w = width if width is not None else _u(rng, BUSH_WIDTH_M)
    h = height if height is not None else _u(rng, BUSH_HEIGHT_M)
    n_lobes = int(rng.integers(1, 4))
    half = np.array([w / 2, w / 2 * rng.uniform(0.7, 1.0), h / 2])
    cen, rad = _lobes(rng, half, np.array([0.0, 0.0, h / 2]), n_lobes)
    rad[:, 2] = np.minimum(rad[:, 2], cen[:, 2])  # no lobe below the ground
    size = _u(rng, HEDGE_LEAF_SIZE_M)
    vol = _envelope_volume(rng, cen, rad)
    n = min(int(_u(rng, BUSH_LAD_M2_M3) * vol / (0.94 * size**2)), 500)
    pts, _ = _sample_in_lobes(rng, cen, rad, n, LEAF_SHELL_WEIGHT)
    pts = pts[pts[:, 2] >= size]
    b = _Builder()
    yaw = float(rng.uniform(0, 2 * np.pi))
    world = _pose_fn(float(xy[0]), float(xy[1]), base_z, yaw)
    _add_leaves(b, rng, pts, size, _u(rng, FOLIAGE_REFLECTANCE), keep, world)
    b.scatter(0.0, 0.0, h / 2, float(rng.normal(*RCS_BUSH_DBSM)), ScattererKind.BUSH)
    reach = float(np.max(np.hypot(cen[:, 0], cen[:, 1]) + rad[:, :2].max(axis=1))) + size + 0.05
    return b.finish("bush", float(xy[0]), float(xy[1]), base_z, yaw, disc(reach, 12), disc(0.6 * reach, 12))


def planter(rng: np.random.Generator, xy: np.ndarray, yaw: float, base_z: float = KERB_HEIGHT_M, *,
            max_reach: float = 0.4) -> Clutter:
    """A square concrete planter with a shrub in it; the shrub reaches at most `max_reach` from the
    centre (the footprint)."""
    r = float(rng.uniform(0.22, min(0.3, max_reach)))
    hp = float(rng.uniform(0.4, 0.7))
    b = _Builder()
    b.box(-r, r, -r, r, 0.0, hp, Material.CONCRETE, _u(rng, CONCRETE_REFLECTANCE))
    box = b.finish("planter", float(xy[0]), float(xy[1]), base_z, yaw, rect(-r - 0.01, r + 0.01, -r - 0.01, r + 0.01))
    w = float(rng.uniform(0.5, 1.0)) * 2 * max_reach / 1.3  # lobes reach ~1.1 half widths plus a leaf
    shrub = bush(rng, xy, base_z + hp, width=w, height=float(rng.uniform(0.4, 1.0)))
    d = np.linalg.norm(shrub.mesh.vertices[:, :2] - np.asarray(xy, np.float32)[None], axis=1)
    if len(d) and d.max() > max_reach:  # trimmed like a potted shrub
        tri_ok = (d[shrub.mesh.triangles] <= max_reach).all(axis=1)
        m = shrub.mesh
        shrub.mesh = TriMesh(m.vertices, m.triangles[tri_ok], m.material[tri_ok], m.reflectance[tri_ok],
                             m.owner[tri_ok])
    mesh = TriMesh.concat([box.mesh, shrub.mesh])
    rr = max(max_reach, r) + 0.01
    fp = _to_world(rect(-rr, rr, -rr, rr), float(xy[0]), float(xy[1]), yaw)
    zr = (float(mesh.vertices[:, 2].min()), float(mesh.vertices[:, 2].max()))
    return Clutter("planter", mesh, fp, box.base, np.concatenate([box.scatterers, shrub.scatterers]), box.occluders,
                   [], zr)


def _polyline_frame(line: np.ndarray) -> tuple[np.ndarray, Callable[[np.ndarray], tuple[np.ndarray, np.ndarray]]]:
    """Arc length of a polyline's vertices and a function s -> (points (N, 2), left normals (N, 2))."""
    line = np.asarray(line, np.float64)
    seg = np.diff(line, axis=0)
    s = np.concatenate([[0.0], np.cumsum(np.hypot(seg[:, 0], seg[:, 1]))])
    h = np.unwrap(np.arctan2(seg[:, 1], seg[:, 0]))
    hv = np.concatenate([h[:1], 0.5 * (h[:-1] + h[1:]), h[-1:]]) if len(h) > 1 else np.array([h[0], h[0]])

    def at(q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        q = np.clip(q, 0.0, s[-1])
        p = np.stack([np.interp(q, s, line[:, 0]), np.interp(q, s, line[:, 1])], axis=1)
        hq = np.interp(q, s, hv)
        return p, np.stack([-np.sin(hq), np.cos(hq)], axis=1)

    return s, at


def hedge(rng: np.random.Generator, line: np.ndarray, base_z: float = KERB_HEIGHT_M, *,
          width: float | None = None, height: float | None = None, keep: LeafFilter | None = None) -> Clutter:
    """A clipped hedge along a polyline: a porous strip with a lumpy top and rounded shoulders."""
    line = np.asarray(line, np.float64)
    s_v, at = _polyline_frame(line)
    length = float(s_v[-1])
    w = width if width is not None else _u(rng, HEDGE_WIDTH_M)
    h0 = height if height is not None else _u(rng, HEDGE_HEIGHT_M)
    # Height along the hedge: a few long waves (uneven clipping, gaps between plants).
    waves = [(rng.uniform(1.5, 6.0), rng.uniform(0, 2 * np.pi), rng.uniform(0.03, 0.08)) for _ in range(3)]

    def top(s: np.ndarray) -> np.ndarray:
        return h0 * (1.0 + sum(a * np.sin(2 * np.pi * s / lam + ph) for lam, ph, a in waves))

    size = _u(rng, HEDGE_LEAF_SIZE_M)
    n = int(_u(rng, HEDGE_LAD_M2_M3) * 0.85 * w * h0 * length / (0.94 * size**2))
    cap = int(HEDGE_MAX_LEAVES_PER_M * length) + 1
    if n > cap:
        size *= np.sqrt(n / cap)
        n = cap
    m = 3 * n + 64
    s = rng.uniform(0, length, m)
    y = rng.uniform(-w / 2, w / 2, m)
    ht = top(s)
    z = rng.uniform(0, 1, m) * ht
    # Boxy-rounded cross-section (a superellipse) and leaves denser toward its surface.
    q = ((np.abs(y) / (w / 2)) ** 4 + (np.abs(z - ht / 2) / (ht / 2)) ** 4) ** 0.25
    acc = (q < 1.0) & (rng.random(m) < 1.0 - LEAF_SHELL_WEIGHT + LEAF_SHELL_WEIGHT * q**2)
    s, y, z = s[acc][:n], y[acc][:n], z[acc][:n]
    z = np.maximum(z, size)
    # Leaves in a straight local frame (x = s, y), then bent onto the polyline.
    tri = _leaf_triangles(rng, np.stack([s, y, z], axis=1), np.full(len(s), size))
    yy = np.clip(tri[..., 1], -w / 2 - size, w / 2 + size)
    ss = tri[..., 0]
    p, nrm = at(ss.reshape(-1))
    world = np.empty_like(tri)
    world[..., 0] = (p[:, 0] + yy.reshape(-1) * nrm[:, 0]).reshape(ss.shape)
    world[..., 1] = (p[:, 1] + yy.reshape(-1) * nrm[:, 1]).reshape(ss.shape)
    world[..., 2] = tri[..., 2] + base_z
    world = world.astype(np.float32).astype(np.float64)  # as stored
    if keep is not None and len(world):
        world = world[keep(world)]
    b = _Builder()
    if len(world):
        b.mesh(world.reshape(-1, 3), np.arange(3 * len(world)).reshape(-1, 3), int(Material.FOLIAGE),
               _u(rng, FOLIAGE_REFLECTANCE))
    for sq in np.arange(HEDGE_SCATTERER_SPACING_M / 2, length, HEDGE_SCATTERER_SPACING_M):
        pq, _ = at(np.array([sq]))
        b.scatter(pq[0, 0], pq[0, 1], base_z + h0 / 2, float(rng.normal(*RCS_HEDGE_DBSM)), ScattererKind.HEDGE)
    margin = 0.5 * w + 1.5 * size + 0.05
    return b.finish("hedge", 0.0, 0.0, 0.0, 0.0, strip(line, -margin, margin), strip(line, -w / 2, w / 2))


# --- façades ----------------------------------------------------------------------------------------------
def _wall_with_openings(b: _Builder, x_lo: float, x_hi: float, z_lo: float, z_hi: float,
                        openings: list[tuple[float, float, float, float]], depth: float, mat: Material,
                        refl: float) -> None:
    """Wall boxes (y in [0, depth]) covering [x_lo, x_hi] x [z_lo, z_hi] less the openings
    (x0, x1, z0, z1): horizontal bands between breakpoints, vertically merged where they match."""
    zs = sorted({z_lo, z_hi, *[min(max(o[2], z_lo), z_hi) for o in openings],
                 *[min(max(o[3], z_lo), z_hi) for o in openings]})
    open_pieces: dict[tuple[float, float], float] = {}  # x-interval -> z where its box started
    prev: set[tuple[float, float]] = set()

    def flush(keys: set[tuple[float, float]], z_end: float) -> None:
        for k in keys:
            b.box(k[0], k[1], 0.0, depth, open_pieces.pop(k), z_end, mat, refl)

    for za, zb in pairwise(zs):
        if zb - za < 1e-6:
            continue
        zm = 0.5 * (za + zb)
        cuts = sorted((o[0], o[1]) for o in openings if o[2] < zm < o[3])
        pieces = []
        x = x_lo
        for x0, x1 in cuts:
            if x0 - x > 1e-6:
                pieces.append((round(x, 6), round(x0, 6)))
            x = max(x, x1)
        if x_hi - x > 1e-6:
            pieces.append((round(x, 6), round(x_hi, 6)))
        now = set(pieces)
        flush(prev - now, za)
        for k in now - prev:
            open_pieces[k] = za
        prev = now
    flush(prev, z_hi)


def facade(rng: np.random.Generator, front_xy: np.ndarray, yaw: float, width: float, depth: float, height: float,
           *, ground_z: float = KERB_HEIGHT_M, room: float = 0.5, overhang_room: float = 0.5,
           wall_reflectance: float | None = None, overhead_free: Callable[[np.ndarray], bool] | None = None
           ) -> Clutter:
    """A building with a structured street front. Frame: the front face's centre at the ground, x along
    the façade, y into the building, so the street is at y < 0. `room`: how far parts at the ground may
    stand out (pilasters); `overhang_room`: how far parts above head height may (balconies, awnings,
    cornices). `overhead_free(world polygon)` vetoes overhanging parts (e.g. into a tree crown).

    The core box's front face is glass, set back by the window recess; wall pieces (bands, piers,
    spandrels) stand in front of it, so windows are wherever no wall piece is. The original building
    box is the radar occluder."""
    W, D, H = float(width), float(depth), float(height)
    fx, fy = float(front_xy[0]), float(front_xy[1])
    style = str(rng.choice(["punched", "curtain", "blank"], p=[0.65, 0.22, 0.13]))
    wall_refl = wall_reflectance if wall_reflectance is not None else float(
        np.clip(rng.normal(WALL_REFLECTANCE[0], WALL_REFLECTANCE[1]), WALL_REFLECTANCE[2], WALL_REFLECTANCE[3]))
    pane = _logu(rng, PANE_REFLECTANCE)
    recess = _u(rng, CURTAIN_RECESS_M if style == "curtain" else WINDOW_RECESS_M)
    shop = style != "blank" and W >= 6.0 and rng.random() < 0.5
    g0 = _u(rng, GROUND_FLOOR_SHOP_M if shop else GROUND_FLOOR_M)
    g0 = min(g0, H - 0.3)
    hf = _u(rng, STOREY_M)
    n_up = max(int((H - g0 - 0.4) // hf), 0)
    z_base = ground_z  # floors count from the ground in front of the building
    b = _Builder()
    # Core: the building behind the window plane; its street face is the glass.
    core = boxes_mesh(np.array([0.0, (recess + D) / 2, H / 2]), np.array([W / 2, (D - recess) / 2, H / 2]), 0.0,
                      int(Material.FACADE), wall_refl)
    core.material[4:6] = int(Material.GLASS)  # boxes_mesh faces 4, 5: the -y face
    core.reflectance[4:6] = pane
    b.mesh(core.vertices, core.triangles, core.material, core.reflectance)
    b.occluder(-W / 2, W / 2, 0.0, D, 0.0, H, Material.FACADE, wall_refl)

    # Upper floors: a regular grid of openings; full-height piers and full-width bands overlap at
    # their crossings (coplanar faces, fewer boxes than cutting every pier per floor).
    if style == "curtain":
        bay = _u(rng, CURTAIN_BAY_M)
        n_b = max(round(W / bay), 1)
        bay = W / n_b
        mull = float(rng.uniform(0.06, 0.12))
        ww = bay - mull
        spand = float(rng.uniform(0.5, 0.9))
        sill, wh = spand, hf - spand - 0.05
        wall_mat, wall_r = (Material.METAL, _u(rng, STREET_METAL_REFLECTANCE)) if rng.random() < 0.5 else (
            Material.FACADE, wall_refl)
    else:
        bay = _u(rng, BAY_M)
        n_b = max(int(W // bay), 1)
        bay = W / n_b
        ww = bay * float(rng.uniform(0.35, 0.65)) * (0.6 if style == "blank" else 1.0)
        sill = float(rng.uniform(0.75, 1.0))
        wh = hf * float(rng.uniform(0.4, 0.6)) * (0.6 if style == "blank" else 1.0)
        wall_mat, wall_r = Material.FACADE, wall_refl
    xc = -W / 2 + (np.arange(n_b) + 0.5) * bay
    top_of_ground = z_base + g0
    if n_up:
        rows = [(top_of_ground + k * hf + sill, top_of_ground + k * hf + sill + wh) for k in range(n_up)]
        z_first, z_last = rows[0][0], rows[-1][1]
        for k in range(n_b + 1):  # piers: wall between windows, full height of the window rows
            x0 = -W / 2 if k == 0 else xc[k - 1] + ww / 2
            x1 = W / 2 if k == n_b else xc[k] - ww / 2
            if x1 - x0 > 1e-3:
                b.box(x0, x1, 0.0, recess, z_first, z_last, wall_mat, wall_r)
        bands = [(top_of_ground, rows[0][0])] + [(rows[k][1], rows[k + 1][0]) for k in range(n_up - 1)] + [(z_last, H)]
        for za, zb in bands:
            if zb - za > 1e-3:
                b.box(-W / 2, W / 2, 0.0, recess, za, zb, wall_mat, wall_r)
    else:
        b.box(-W / 2, W / 2, 0.0, recess, top_of_ground, H, wall_mat, wall_r)

    # Ground floor: a shop front (glazing between piers, a door per unit, an awning), or doors and
    # windows, or a blank wall with a roller door.
    openings: list[tuple[float, float, float, float]] = []
    awnings: list[tuple[float, float]] = []
    if shop:
        n_units = max(int(W // _u(rng, SHOP_UNIT_M)), 1)
        unit = W / n_units
        for u in range(n_units):
            u0 = -W / 2 + u * unit
            pier = float(rng.uniform(0.3, 0.6))
            g_lo, g_hi = u0 + pier, u0 + unit - pier
            z_gl = z_base + float(rng.uniform(0.2, 0.5))
            z_gh = top_of_ground - float(rng.uniform(0.4, 0.8))
            dw = float(rng.uniform(1.0, 2.0))
            dx = float(rng.uniform(g_lo, max(g_hi - dw, g_lo)))
            openings.append((dx, dx + dw, z_base, z_base + float(rng.uniform(2.2, 2.5))))
            if dx - g_lo > 0.3:
                openings.append((g_lo, dx - 0.1, z_gl, z_gh))
            if g_hi - (dx + dw) > 0.3:
                openings.append((dx + dw + 0.1, g_hi, z_gl, z_gh))
            if rng.random() < 0.15:  # shutters down: a metal panel over the whole front
                b.quad([g_lo, recess - 0.02, z_base], [g_hi, recess - 0.02, z_base], [g_hi, recess - 0.02, z_gh],
                       [g_lo, recess - 0.02, z_gh], Material.METAL, _u(rng, STREET_METAL_REFLECTANCE))
            elif rng.random() < 0.5:
                awnings.append((g_lo + 0.1, g_hi - 0.1))
    elif style == "blank":
        if rng.random() < 0.6 and W > 5.0:  # a roller door
            rw = float(rng.uniform(2.5, min(5.0, W - 1.0)))
            rx = float(rng.uniform(-W / 2 + 0.5, W / 2 - 0.5 - rw))
            rh = min(float(rng.uniform(2.5, 3.5)), g0 - 0.3)
            openings.append((rx, rx + rw, z_base, z_base + rh))
            b.quad([rx, recess - 0.02, z_base], [rx + rw, recess - 0.02, z_base], [rx + rw, recess - 0.02, z_base + rh],
                   [rx, recess - 0.02, z_base + rh], Material.METAL, _u(rng, STREET_METAL_REFLECTANCE))
    else:
        n_doors = max(int(W // float(rng.uniform(8.0, 15.0))), 1)
        door_bays = set(rng.choice(n_b, size=min(n_doors, n_b), replace=False).tolist())
        for j in range(n_b):
            if j in door_bays:
                dw = min(float(rng.uniform(1.0, 1.4)), bay - 0.3)
                openings.append((xc[j] - dw / 2, xc[j] + dw / 2, z_base, z_base + float(rng.uniform(2.1, 2.4))))
                if rng.random() < 0.7:  # a solid door; otherwise a glazed one (the core's glass)
                    mat = Material.WOOD if rng.random() < 0.5 else Material.METAL
                    y_d = recess - 0.01
                    b.quad([xc[j] - dw / 2, y_d, z_base], [xc[j] + dw / 2, y_d, z_base],
                           [xc[j] + dw / 2, y_d, z_base + 2.1], [xc[j] - dw / 2, y_d, z_base + 2.1], mat,
                           _u(rng, DOOR_REFLECTANCE))
            else:
                z0 = z_base + float(rng.uniform(0.8, 1.0))
                openings.append((xc[j] - ww / 2, xc[j] + ww / 2, z0, min(z0 + wh, top_of_ground - 0.3)))
    _wall_with_openings(b, -W / 2, W / 2, 0.0, top_of_ground, openings, recess, wall_mat if style != "curtain" else
                        Material.FACADE, wall_refl)

    protrude_ground = 0.0
    protrude_high = 0.0
    overhead: list[np.ndarray] = []

    def high_ok(poly_local: np.ndarray) -> bool:
        return overhead_free is None or overhead_free(_to_world(poly_local, fx, fy, yaw))

    # Pilasters: shallow columns at the ends and at every m-th pier.
    if style != "curtain" and rng.random() < 0.35 and room > 0.25:
        pw, pd = _u(rng, PILASTER_WIDTH_M), min(_u(rng, PILASTER_DEPTH_M), room - 0.1)
        pier_w = bay - ww
        pw = min(pw, max(pier_w - 0.1, 0.2))
        full = rng.random() < 0.6
        every = int(rng.integers(1, 3))
        xs = [-W / 2 + pw / 2, W / 2 - pw / 2] + [float(xc[k] + bay / 2) for k in range(0, n_b - 1, every)]
        for x in xs:
            b.box(x - pw / 2, x + pw / 2, -pd, 0.0, 0.0, H if full else top_of_ground, wall_mat, wall_r)
        protrude_ground = pd
    # Cornice along the top.
    if rng.random() < 0.5 and overhang_room > 0.2:
        cd = min(_u(rng, CORNICE_DEPTH_M), overhang_room - 0.05)
        ct = float(rng.uniform(0.3, 0.6))
        poly = rect(-W / 2, W / 2, -cd, 0.0)
        if high_ok(poly):
            b.box(-W / 2, W / 2, -cd, recess, H - ct, H, wall_mat, wall_r)
            protrude_high = max(protrude_high, cd)
    # Awnings over the shop fronts: fabric sloping down and out, a valance, open sides.
    for a0, a1 in awnings:
        proj = min(_u(rng, AWNING_PROJECTION_M), overhang_room - 0.1)
        z_top = top_of_ground - 0.3  # under the first balcony slab
        drop = float(rng.uniform(0.3, 0.6))
        val = float(rng.uniform(0.2, 0.3))
        if proj < 0.6 or z_top - drop - val < z_base + AWNING_MIN_CLEARANCE_M:
            continue
        poly = rect(a0, a1, -proj, 0.0)
        if not high_ok(poly):
            continue
        r_aw = _u(rng, PLASTIC_REFLECTANCE)
        b.quad([a0, 0.0, z_top], [a1, 0.0, z_top], [a1, -proj, z_top - drop], [a0, -proj, z_top - drop],
               Material.PLASTIC, r_aw)
        b.quad([a0, -proj, z_top - drop], [a1, -proj, z_top - drop], [a1, -proj, z_top - drop - val],
               [a0, -proj, z_top - drop - val], Material.PLASTIC, r_aw)
        overhead.append(poly)
        protrude_high = max(protrude_high, proj)
    # Balconies: slabs standing out 1-1.5 m with a railing (solid parapet, glass or bars).
    if style == "punched" and n_up and rng.random() < 0.45 and overhang_room > BALCONY_DEPTH_M[0] + 0.1:
        p_bay = float(rng.uniform(0.3, 0.9))
        bd = min(_u(rng, BALCONY_DEPTH_M), overhang_room - 0.1)
        th = _u(rng, BALCONY_SLAB_M)
        rail_h = _u(rng, RAILING_HEIGHT_M)
        kind = str(rng.choice(["solid", "glass", "bars"], p=[0.35, 0.25, 0.4]))
        pitch = _u(rng, BALUSTER_PITCH_M)
        rail_r = _u(rng, STREET_METAL_REFLECTANCE)
        span = min(bay * float(rng.uniform(0.75, 0.95)), bay - 0.1)
        for k in range(n_up):
            zf = top_of_ground + k * hf
            for j in range(n_b):
                if rng.random() > p_bay:
                    continue
                x0, x1 = xc[j] - span / 2, xc[j] + span / 2
                poly = rect(x0, x1, -bd, 0.0)
                if not high_ok(poly):
                    continue
                b.box(x0, x1, -bd, 0.0, zf - th, zf, Material.CONCRETE, wall_refl)
                if kind == "solid":
                    b.box(x0, x1, -bd, -bd + 0.1, zf, zf + rail_h, Material.CONCRETE, wall_refl)
                    b.box(x0, x0 + 0.1, -bd + 0.1, 0.0, zf, zf + rail_h, Material.CONCRETE, wall_refl)
                    b.box(x1 - 0.1, x1, -bd + 0.1, 0.0, zf, zf + rail_h, Material.CONCRETE, wall_refl)
                elif kind == "glass":
                    b.box(x0, x1, -bd, -bd + 0.02, zf + 0.05, zf + rail_h, Material.GLASS, pane)
                    b.box(x0, x1, -bd - 0.02, -bd + 0.04, zf + rail_h, zf + rail_h + 0.05, Material.METAL, rail_r)
                else:
                    zt = zf + rail_h
                    b.box(x0, x1, -bd, -bd + 0.05, zt - 0.05, zt, Material.METAL, rail_r)
                    b.box(x0, x0 + 0.05, -bd, 0.0, zt - 0.05, zt, Material.METAL, rail_r)
                    b.box(x1 - 0.05, x1, -bd, 0.0, zt - 0.05, zt, Material.METAL, rail_r)
                    bx = np.arange(x0 + pitch / 2, x1, pitch)
                    b.vquads(bx - 0.012, np.full(len(bx), -bd + 0.025), bx + 0.012, np.full(len(bx), -bd + 0.025),
                             zf, zt - 0.05, Material.METAL, rail_r)
                    by = np.arange(-bd + pitch, 0.0, pitch)
                    for xs_ in (x0 + 0.025, x1 - 0.025):
                        b.vquads(np.full(len(by), xs_), by - 0.012, np.full(len(by), xs_), by + 0.012, zf, zt - 0.05,
                                 Material.METAL, rail_r)
                overhead.append(poly)
                protrude_high = max(protrude_high, bd)
    fp = rect(-W / 2 - 0.01, W / 2 + 0.01, -max(protrude_ground, protrude_high) - 0.01, D + 0.01)
    base = rect(-W / 2, W / 2, -protrude_ground, D)
    return b.finish("facade", fx, fy, 0.0, yaw, fp, base, overhead)


# --- street furniture ----------------------------------------------------------------------------------------
def _metal(rng: np.random.Generator) -> float:
    return _u(rng, STREET_METAL_REFLECTANCE)


def bollard(rng: np.random.Generator, xy: np.ndarray, base_z: float = KERB_HEIGHT_M) -> Clutter:
    """A bollard: steel (some with a retroreflective band) or concrete."""
    r, h = _u(rng, BOLLARD_RADIUS_M), _u(rng, BOLLARD_HEIGHT_M)
    steel = rng.random() < 0.7
    b = _Builder()
    mat, refl = (Material.METAL, _metal(rng)) if steel else (Material.CONCRETE, _u(rng, CONCRETE_REFLECTANCE))
    b.prism(0.0, 0.0, 0.0, h - 0.04, r, 8, mat, refl, top=False)
    b.prism(0.0, 0.0, h - 0.04, h, r * 0.75, 8, mat, refl)  # a chamfered cap
    if steel and rng.random() < 0.3:
        a = 2 * np.pi * np.arange(8) / 8
        a1 = np.roll(a, -1)
        rr = r + 0.004
        b.vquads(rr * np.cos(a), rr * np.sin(a), rr * np.cos(a1), rr * np.sin(a1), h - 0.25, h - 0.15,
                 Material.RETROREFLECTOR, REFLECTANCE[Material.RETROREFLECTOR])
    b.scatter(0.0, 0.0, 0.5 * h, float(rng.normal(*(RCS_BOLLARD_STEEL_DBSM if steel else RCS_BOLLARD_CONCRETE_DBSM))),
              ScattererKind.BOLLARD)
    return b.finish("bollard", float(xy[0]), float(xy[1]), base_z, 0.0, disc(r + 0.01, 8))


def sign_post(rng: np.random.Generator, xy: np.ndarray, yaw: float, base_z: float = KERB_HEIGHT_M) -> Clutter:
    """A sign on its own post; the plate's retroreflective face looks along local -x (at traffic
    coming toward it when `yaw` is the traffic's heading), its back is bare metal."""
    h = _u(rng, SIGN_POST_HEIGHT_M)
    pw = _u(rng, SIGN_PLATE_WIDTH_M)
    shape = str(rng.choice(["rect", "round", "triangle"], p=[0.5, 0.3, 0.2]))
    b = _Builder()
    b.prism(0.0, 0.0, 0.0, h, 0.03, 6, Material.METAL, _metal(rng))
    z_top = h - 0.02
    if shape == "rect":
        ph = pw * float(rng.uniform(0.8, 1.4))
        outline = np.array([[-pw / 2, z_top - ph], [pw / 2, z_top - ph], [pw / 2, z_top], [-pw / 2, z_top]])
    elif shape == "round":
        a = 2 * np.pi * np.arange(16) / 16
        outline = np.stack([pw / 2 * np.cos(a), z_top - pw / 2 + pw / 2 * np.sin(a)], axis=1)
    else:
        outline = np.array([[-pw / 2, z_top - 0.87 * pw], [pw / 2, z_top - 0.87 * pw], [0.0, z_top]])
        if rng.random() < 0.5:  # point down (yield)
            outline = np.array([[-pw / 2, z_top], [0.0, z_top - 0.87 * pw], [pw / 2, z_top]])
    for xoff, mat, refl in ((-0.04, Material.RETROREFLECTOR, REFLECTANCE[Material.RETROREFLECTOR]),
                            (-0.035, Material.METAL, _metal(rng))):
        pts = np.stack([np.full(len(outline), xoff), outline[:, 0], outline[:, 1]], axis=1)
        b.polygon(pts, mat, refl)
    b.scatter(0.0, 0.0, z_top - pw / 2, float(rng.normal(12.0, 4.0)), ScattererKind.SIGN)  # world.py RCS_SIGN_DBSM
    fp = rect(-0.05, 0.04, -pw / 2 - 0.01, pw / 2 + 0.01)
    return b.finish("sign_post", float(xy[0]), float(xy[1]), base_z, yaw, fp)


def litter_bin(rng: np.random.Generator, xy: np.ndarray, yaw: float = 0.0, base_z: float = KERB_HEIGHT_M) -> Clutter:
    """A litter bin: a steel or plastic cylinder with a lid, or a square one (x along `yaw`)."""
    r, h = _u(rng, BIN_RADIUS_M), _u(rng, BIN_HEIGHT_M)
    metal = rng.random() < 0.6
    mat, refl = (Material.METAL, _metal(rng)) if metal else (Material.PLASTIC, _u(rng, PLASTIC_REFLECTANCE))
    b = _Builder()
    if rng.random() < 0.75:
        b.prism(0.0, 0.0, 0.0, h - 0.08, r, 10, mat, refl, top=False)
        b.prism(0.0, 0.0, h - 0.08, h, r + 0.02, 10, mat, refl)
        fp = disc(r + 0.03, 10)
    else:
        b.box(-r, r, -r * 0.8, r * 0.8, 0.0, h, mat, refl)
        fp = rect(-r - 0.01, r + 0.01, -r * 0.8 - 0.01, r * 0.8 + 0.01)
    b.scatter(0.0, 0.0, 0.5 * h, float(rng.normal(*(RCS_BIN_METAL_DBSM if metal else RCS_BIN_PLASTIC_DBSM))),
              ScattererKind.BIN)
    return b.finish("bin", float(xy[0]), float(xy[1]), base_z, yaw, fp)


def bench(rng: np.random.Generator, xy: np.ndarray, yaw: float, base_z: float = KERB_HEIGHT_M) -> Clutter:
    """A bench along local x: slatted seat (timber or metal) on legs, most with a backrest at +y;
    some are plain concrete blocks."""
    L, Dp, zs = _u(rng, BENCH_LENGTH_M), _u(rng, BENCH_DEPTH_M), _u(rng, BENCH_SEAT_M)
    b = _Builder()
    if rng.random() < 0.15:
        b.box(-L / 2, L / 2, -Dp / 2, Dp / 2, 0.0, zs, Material.CONCRETE, _u(rng, CONCRETE_REFLECTANCE))
    else:
        wood = rng.random() < 0.65
        smat, sref = (Material.WOOD, _u(rng, TIMBER_REFLECTANCE)) if wood else (Material.METAL, _metal(rng))
        fr = _metal(rng)
        n_sl = int(rng.integers(3, 5))
        gap = 0.015
        sw = (Dp - (n_sl - 1) * gap) / n_sl
        for i in range(n_sl):
            y0 = -Dp / 2 + i * (sw + gap)
            b.box(-L / 2, L / 2, y0, y0 + sw, zs - 0.035, zs, smat, sref)
        for x in np.linspace(-L / 2 + 0.15, L / 2 - 0.15, 2 if L < 1.9 else 3):
            b.box(x - 0.03, x + 0.03, -Dp / 2 + 0.03, Dp / 2 - 0.03, 0.0, zs - 0.035, Material.METAL, fr)
        if rng.random() < 0.7:
            for z0 in (zs + 0.12, zs + 0.3):
                b.box(-L / 2, L / 2, Dp / 2 - 0.04, Dp / 2, z0, z0 + 0.1, smat, sref)
            for x in np.linspace(-L / 2 + 0.15, L / 2 - 0.15, 2 if L < 1.9 else 3):
                b.box(x - 0.025, x + 0.025, Dp / 2 - 0.05, Dp / 2 - 0.04, zs, zs + 0.42, Material.METAL, fr)
    b.scatter(0.0, 0.0, 0.3, float(rng.normal(*RCS_BENCH_DBSM)), ScattererKind.BENCH)
    fp = rect(-L / 2 - 0.01, L / 2 + 0.01, -Dp / 2 - 0.01, Dp / 2 + 0.01)
    return b.finish("bench", float(xy[0]), float(xy[1]), base_z, yaw, fp)


def hydrant(rng: np.random.Generator, xy: np.ndarray, base_z: float = KERB_HEIGHT_M) -> Clutter:
    """A fire hydrant: barrel, bonnet and two side outlets (painted cast iron)."""
    r = float(rng.uniform(0.1, 0.13))
    h = float(rng.uniform(0.6, 0.8))
    refl = _metal(rng)
    b = _Builder()
    b.prism(0.0, 0.0, 0.0, h - 0.1, r, 8, Material.METAL, refl, top=False)
    b.prism(0.0, 0.0, h - 0.1, h, r * 0.7, 8, Material.METAL, refl)
    z = 0.6 * h
    b.box(-r - 0.08, r + 0.08, -0.05, 0.05, z - 0.05, z + 0.05, Material.METAL, refl)
    b.scatter(0.0, 0.0, 0.5 * h, float(rng.normal(*RCS_HYDRANT_DBSM)), ScattererKind.HYDRANT)
    yaw = float(rng.uniform(0, np.pi))
    return b.finish("hydrant", float(xy[0]), float(xy[1]), base_z, yaw, rect(-r - 0.09, r + 0.09, -r - 0.02, r + 0.02))


def parking_meter(rng: np.random.Generator, xy: np.ndarray, yaw: float, base_z: float = KERB_HEIGHT_M) -> Clutter:
    """A parking meter or pay station: a post with a head, or a cabinet-like pay station."""
    b = _Builder()
    refl = _metal(rng)
    if rng.random() < 0.6:
        hp = float(rng.uniform(1.0, 1.2))
        b.prism(0.0, 0.0, 0.0, hp, 0.04, 6, Material.METAL, refl, top=False)
        b.box(-0.12, 0.12, -0.1, 0.1, hp, hp + float(rng.uniform(0.3, 0.45)), Material.METAL, refl)
        fp = rect(-0.13, 0.13, -0.11, 0.11)
    else:
        b.box(-0.2, 0.2, -0.15, 0.15, 0.0, float(rng.uniform(1.4, 1.7)), Material.METAL, refl)
        fp = rect(-0.21, 0.21, -0.16, 0.16)
    b.scatter(0.0, 0.0, 0.8, float(rng.normal(*RCS_PARKING_METER_DBSM)), ScattererKind.PARKING_METER)
    return b.finish("parking_meter", float(xy[0]), float(xy[1]), base_z, yaw, fp)


def utility_cabinet(rng: np.random.Generator, xy: np.ndarray, yaw: float, base_z: float = KERB_HEIGHT_M) -> Clutter:
    """A street cabinet (traffic signal controller, telecom, power): a metal box on a plinth, x along
    its width."""
    (w0, w1), (d0, d1), (h0, h1) = CABINET_SIZE_M
    w, d, h = float(rng.uniform(w0, w1)), float(rng.uniform(d0, d1)), float(rng.uniform(h0, h1))
    b = _Builder()
    refl = _u(rng, (0.15, 0.6))
    b.box(-w / 2 + 0.03, w / 2 - 0.03, -d / 2 + 0.03, d / 2 - 0.03, 0.0, 0.1, Material.CONCRETE,
          _u(rng, CONCRETE_REFLECTANCE))
    b.box(-w / 2, w / 2, -d / 2, d / 2, 0.1, h, Material.METAL, refl)
    b.box(-w / 2 - 0.02, w / 2 + 0.02, -d / 2 - 0.02, d / 2 + 0.02, h, h + 0.04, Material.METAL, refl)  # drip lid
    b.scatter(0.0, -d / 2, 0.6 * h, float(rng.normal(*RCS_CABINET_DBSM)), ScattererKind.CABINET)
    fp = rect(-w / 2 - 0.03, w / 2 + 0.03, -d / 2 - 0.03, d / 2 + 0.03)
    return b.finish("cabinet", float(xy[0]), float(xy[1]), base_z, yaw, fp)


def bus_shelter(rng: np.random.Generator, xy: np.ndarray, yaw: float, base_z: float = KERB_HEIGHT_M) -> Clutter:
    """A bus shelter along local x, open toward -y (the road): glass back and end panels in steel
    frames, a roof, a bench inside, often an advertising panel at one end."""
    L, Dp, H = _u(rng, SHELTER_LENGTH_M), _u(rng, SHELTER_DEPTH_M), _u(rng, SHELTER_HEIGHT_M)
    b = _Builder()
    frame = _metal(rng)
    pane = _logu(rng, PANE_REFLECTANCE)
    n_posts = max(round(L / 1.8), 1) + 1
    xs = np.linspace(-L / 2 + 0.05, L / 2 - 0.05, n_posts)
    for x in xs:  # back posts and front posts at the ends
        b.box(x - 0.04, x + 0.04, Dp / 2 - 0.08, Dp / 2, 0.0, H - 0.1, Material.METAL, frame)
    for x in (xs[0], xs[-1]):
        b.box(x - 0.04, x + 0.04, -Dp / 2, -Dp / 2 + 0.08, 0.0, H - 0.1, Material.METAL, frame)
        b.scatter(x, -Dp / 2, 1.0, float(rng.normal(*RCS_SHELTER_POST_DBSM)), ScattererKind.SHELTER)
    b.scatter(0.0, Dp / 2, 1.0, float(rng.normal(*RCS_SHELTER_POST_DBSM)), ScattererKind.SHELTER)
    # Back glazing between the posts, a kick rail below it and a head rail above.
    b.box(-L / 2 + 0.05, L / 2 - 0.05, Dp / 2 - 0.05, Dp / 2 - 0.04, 0.15, H - 0.3, Material.GLASS, pane)
    b.box(-L / 2 + 0.05, L / 2 - 0.05, Dp / 2 - 0.08, Dp / 2, 0.05, 0.15, Material.METAL, frame)
    b.box(-L / 2 + 0.05, L / 2 - 0.05, Dp / 2 - 0.08, Dp / 2, H - 0.3, H - 0.22, Material.METAL, frame)
    ends = [xs[0], xs[-1]] if rng.random() < 0.6 else [xs[int(rng.integers(0, 2)) * (n_posts - 1)]]
    ad_end = xs[-1] if rng.random() < 0.5 else None
    for x in ends:
        if ad_end is not None and x == ad_end:  # a lit advertising panel: bright plastic, opaque
            b.box(x - 0.08, x + 0.08, -Dp / 2 + 0.1, Dp / 2 - 0.1, 0.3, 2.1, Material.PLASTIC, _u(rng, (0.4, 0.8)))
        else:
            b.box(x - 0.005, x + 0.005, -Dp / 2 + 0.2, Dp / 2 - 0.08, 0.15, H - 0.3, Material.GLASS, pane)
    # Roof: a slab slightly overhanging the frame.
    b.box(-L / 2, L / 2, -Dp / 2, Dp / 2, H - 0.1, H, Material.METAL if rng.random() < 0.6 else Material.PLASTIC,
          _u(rng, (0.2, 0.6)))
    # Bench along the back.
    bl = min(L - 0.6, 2.0)
    b.box(-bl / 2, bl / 2, Dp / 2 - 0.45, Dp / 2 - 0.1, 0.42, 0.46, Material.METAL, frame)
    for x in (-bl / 2 + 0.1, bl / 2 - 0.1):
        b.box(x - 0.02, x + 0.02, Dp / 2 - 0.4, Dp / 2 - 0.15, 0.0, 0.42, Material.METAL, frame)
    fp = rect(-L / 2 - 0.01, L / 2 + 0.01, -Dp / 2 - 0.01, Dp / 2 + 0.01)
    return b.finish("bus_shelter", float(xy[0]), float(xy[1]), base_z, yaw, fp)


def low_wall(rng: np.random.Generator, line: np.ndarray, base_z: float = KERB_HEIGHT_M, *,
             height: float | None = None) -> Clutter:
    """A low masonry wall along a polyline (garden walls, retaining walls), some with a coping."""
    line = np.asarray(line, np.float64)
    h = height if height is not None else _u(rng, WALL_HEIGHT_M)
    t = _u(rng, WALL_THICKNESS_M)
    brick = rng.random() < 0.4
    mat, refl = ((Material.FACADE, _u(rng, BRICK_REFLECTANCE)) if brick
                 else (Material.CONCRETE, _u(rng, CONCRETE_REFLECTANCE)))
    coping = rng.random() < 0.5
    b = _Builder()
    seg = np.diff(line, axis=0)
    for p, d in zip(line[:-1], seg):
        ln = float(np.hypot(*d))
        if ln < 1e-3:
            continue
        c = p + d / 2
        yw = float(np.arctan2(d[1], d[0]))
        # Boxes are built in world xy directly (yaw per segment); slight overlap closes the joints.
        b.boxes.append((c[0], c[1], h / 2, ln / 2 + t / 4, t / 2, h / 2, yw, int(mat), refl))
        b.occ.append((c[0], c[1], h / 2, ln / 2, t / 2, h / 2, yw, refl, int(mat)))
        if coping:
            b.boxes.append((c[0], c[1], h + 0.03, ln / 2 + t / 4, t / 2 + 0.03, 0.03, yw, int(mat), refl))
    s_v, at = _polyline_frame(line)
    for sq in np.arange(WALL_SCATTERER_SPACING_M / 2, s_v[-1], WALL_SCATTERER_SPACING_M):
        pq, _ = at(np.array([sq]))
        b.scatter(pq[0, 0], pq[0, 1], 0.5 * h, float(rng.normal(*RCS_WALL_DBSM)), ScattererKind.WALL)
    m = t / 2 + 0.04
    ext = _extend(line, t / 4 + 0.04)
    return b.finish("low_wall", 0.0, 0.0, base_z, 0.0, strip(ext, -m, m), strip(ext, -t / 2, t / 2))


def _extend(line: np.ndarray, d: float) -> np.ndarray:
    """The polyline lengthened by d at both ends."""
    line = np.asarray(line, np.float64).copy()
    for i, j in ((0, 1), (-1, -2)):
        v = line[i] - line[j]
        line[i] = line[i] + d * v / max(np.linalg.norm(v), 1e-9)
    return line


def fence(rng: np.random.Generator, line: np.ndarray, base_z: float = KERB_HEIGHT_M, *, kind: str | None = None
          ) -> Clutter:
    """A fence along a polyline: steel railing (posts, rails, bars), weld-mesh panels, or a timber
    picket fence. Gaps between bars and pickets let rays through."""
    line = np.asarray(line, np.float64)
    kind = kind or str(rng.choice(["rail", "mesh", "picket"], p=[0.35, 0.4, 0.25]))
    h = _u(rng, FENCE_HEIGHT_M[kind])
    wood = kind == "picket"
    mat, refl = (Material.WOOD, _u(rng, TIMBER_REFLECTANCE)) if wood else (Material.METAL, _metal(rng))
    pitch = _u(rng, FENCE_POST_PITCH_M)
    b = _Builder()
    s_v, at = _polyline_frame(line)
    length = float(s_v[-1])
    n_posts = max(int(np.ceil(length / pitch)), 1) + 1
    sp = np.linspace(0.0, length, n_posts)
    pp, nn = at(sp)
    post = 0.05 if not wood else 0.045
    yaws = np.arctan2(nn[:, 0], -nn[:, 1])  # along the line
    for (x, y), yw in zip(pp, yaws):
        b.boxes.append((x, y, (h + 0.05) / 2, post, post, (h + 0.05) / 2, yw, int(mat), refl))
        b.scatter(x, y, 0.5, float(rng.normal(*(RCS_FENCE_POST_WOOD_DBSM if wood else RCS_FENCE_POST_METAL_DBSM))),
                  ScattererKind.FENCE_POST)
    rails = {"rail": [0.1, h - 0.03], "mesh": [0.08, h - 0.03], "picket": [0.2, h - 0.25]}[kind]
    for a, bq in pairwise(sp):
        (p0, p1), _ = at(np.array([a, bq]))
        c = (p0 + p1) / 2
        d = p1 - p0
        ln = float(np.hypot(*d))
        yw = float(np.arctan2(d[1], d[0]))
        for zr in rails:
            b.boxes.append((c[0], c[1], zr, ln / 2, 0.02, 0.025, yw, int(mat), refl))
        # Infill: vertical bars (railing), bars of a weld mesh (with horizontal wires), pickets.
        if kind == "rail":
            step, bw, z0, z1 = float(rng.uniform(0.11, 0.15)), 0.025, 0.1, h - 0.03
        elif kind == "mesh":
            step, bw, z0, z1 = MESH_BAR_PITCH_M, MESH_BAR_WIDTH_M, 0.08, h - 0.03
        else:
            step, bw, z0, z1 = float(rng.uniform(0.13, 0.2)), float(rng.uniform(0.08, 0.1)), 0.05, h
        f = np.arange(step / 2, ln, step) / max(ln, 1e-9)
        if len(f):
            q = p0[None] + f[:, None] * d[None]
            u = d / max(ln, 1e-9)
            b.vquads(q[:, 0] - u[0] * bw / 2, q[:, 1] - u[1] * bw / 2, q[:, 0] + u[0] * bw / 2, q[:, 1] + u[1] * bw / 2,
                     z0, z1, mat, refl)
        if kind == "mesh":
            for zh in np.arange(z0 + MESH_BAR_PITCH_M, z1 - 0.05, MESH_BAR_PITCH_M):
                b.quad([p0[0], p0[1], zh - MESH_BAR_WIDTH_M / 2], [p1[0], p1[1], zh - MESH_BAR_WIDTH_M / 2],
                       [p1[0], p1[1], zh + MESH_BAR_WIDTH_M / 2], [p0[0], p0[1], zh + MESH_BAR_WIDTH_M / 2], mat, refl)
    m = post * 1.5 + 0.03
    ext = _extend(line, post * 1.5 + 0.02)
    return b.finish(f"fence_{kind}", 0.0, 0.0, base_z, 0.0, strip(ext, -m, m))


def bike_rack(rng: np.random.Generator, xy: np.ndarray, yaw: float, n_slots: int, *, layout: RackLayout = "row",
              base_z: float = KERB_HEIGHT_M) -> tuple[Clutter, BikeRack]:
    """A row of Sheffield hoops along local x and the slots bicycles park in: side by side, heading
    across the row ("row"), or end to end along it ("inline", for narrow kerb zones: the hoops stand
    on the -y side of the bikes). Returns the hoops' mesh and the annotated rack box."""
    hh = _u(rng, RACK_HOOP_HEIGHT_M)
    refl = _metal(rng)
    tube_r = 0.025
    b = _Builder()
    if layout == "row":
        d = _u(rng, RACK_SLOT_PITCH_M)
        length = n_slots * d
        xs = (np.arange(n_slots) - (n_slots - 1) / 2) * d
        slots = np.stack([xs, np.zeros(n_slots), np.full(n_slots, np.pi / 2)], axis=1)
        slots[:, 2] += np.where(rng.random(n_slots) < 0.5, 0.0, np.pi)  # front wheel in or out
        hoop_x = xs[:-1:2] + d / 2 if n_slots > 1 else xs
        hw = float(rng.uniform(0.6, 0.8)) / 2
        for x in hoop_x:  # hoop in the y-z plane: two legs and a top bar
            b.tube([x, -hw, 0.0], [x, -hw, hh], tube_r, 6, Material.METAL, refl)
            b.tube([x, hw, 0.0], [x, hw, hh], tube_r, 6, Material.METAL, refl)
            b.tube([x, -hw, hh], [x, hw, hh], tube_r, 6, Material.METAL, refl)
            b.scatter(x, 0.0, 0.5 * hh, float(rng.normal(*RCS_RACK_HOOP_DBSM)), ScattererKind.BIKE_RACK)
        max_wl = (d - 0.08, RACK_BIKE_LENGTH_MAX_M)
        box_w = RACK_BIKE_LENGTH_MAX_M + 0.1
        box_c = 0.0
    else:
        d = _u(rng, RACK_INLINE_SLOT_M)
        length = n_slots * d
        xs = (np.arange(n_slots) - (n_slots - 1) / 2) * d
        wb = RACK_BIKE_WIDTH_MAX_M
        y_hoop = -(wb / 2 + 0.03)
        slots = np.stack([xs, np.zeros(n_slots), np.where(rng.random(n_slots) < 0.5, 0.0, np.pi)], axis=1)
        hw = float(rng.uniform(0.35, 0.45))
        for x in xs:  # hoop in the x-z plane beside each bike
            b.tube([x - hw, y_hoop, 0.0], [x - hw, y_hoop, hh], tube_r, 6, Material.METAL, refl)
            b.tube([x + hw, y_hoop, 0.0], [x + hw, y_hoop, hh], tube_r, 6, Material.METAL, refl)
            b.tube([x - hw, y_hoop, hh], [x + hw, y_hoop, hh], tube_r, 6, Material.METAL, refl)
            b.scatter(x, y_hoop, 0.5 * hh, float(rng.normal(*RCS_RACK_HOOP_DBSM)), ScattererKind.BIKE_RACK)
        max_wl = (wb, min(d - 0.15, RACK_BIKE_LENGTH_MAX_M))
        y_lo, y_hi = y_hoop - tube_r - 0.03, wb / 2 + 0.03
        box_w = y_hi - y_lo
        box_c = (y_lo + y_hi) / 2
    x0, x1 = -length / 2 - 0.05, length / 2 + 0.05
    fp = rect(x0, x1, box_c - box_w / 2, box_c + box_w / 2)
    item = b.finish("bike_rack", float(xy[0]), float(xy[1]), base_z, yaw, fp)
    c, s = np.cos(yaw), np.sin(yaw)
    centre_xy = np.array([xy[0] - s * box_c, xy[1] + c * box_c])
    world_slots = slots.copy()
    world_slots[:, 0:2] = _to_world(slots[:, 0:2], float(xy[0]), float(xy[1]), yaw)
    world_slots[:, 2] = (slots[:, 2] + yaw + np.pi) % (2 * np.pi) - np.pi
    rack = BikeRack(np.array([centre_xy[0], centre_xy[1], base_z + RACK_BOX_HEIGHT_M / 2]),
                    np.array([box_w, x1 - x0, RACK_BOX_HEIGHT_M]), float(yaw), world_slots, max_wl, float(base_z))
    return item, rack
