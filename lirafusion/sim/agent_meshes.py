"""Agent surfaces for the LiDAR caster: one triangle-mesh template per agent, in the agent's own frame.

Frame: x along the heading (the front), y to the left, z up, z = 0 on the ground; the annotated box
(w x l x h) is centred on x = y = 0 and spans z 0..h. Every template stays inside that box, because
the ground-truth box *is* the box (docs/design.md §6). Shapes are surfaces rather than boxes: vehicles
are side profiles extruded across their width (a glasshouse narrower than the body on top), people
and riders are prisms between joints. Proportions are fractions of the box, drawn per agent with a
little randomness; each constant says where its number comes from.

Normals: every closed part has outward normals (right-hand rule over the vertex order). The only open
parts are decals (licence plates, reflectors, stripes, windows drawn onto a panel): single
outward-facing quads 2 mm off their panel, whose backs a ray reaches only through that gap. Embree
does not cull back faces, so the convention matters only for the incidence cosine, which the casters
take as |cos| anyway.

Walkers and pedalling cyclists are articulated: their limbs are the last vertices of the template and
are re-posed every sweep from the distance walked or ridden (`walk_limbs`, `pedal_limbs`, tabulated
over one cycle by `LimbTable`); everything else is rigid and only moved (agents.AgentSet.meshes).
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from enum import Enum
from functools import cache

import numpy as np

from lirafusion.sim.materials import REFLECTANCE, Material
from lirafusion.sim.mesh import TriMesh


class Shape(Enum):
    """Silhouette families: agents.PARTS gives each a few boxes (radar, visibility), this module a mesh (LiDAR)."""

    CAR = "car"
    TRUCK = "truck"
    BUS = "bus"
    TRAILER = "trailer"
    CONSTRUCTION = "construction"
    CYCLE_WITH_RIDER = "cycle_with_rider"
    CYCLE = "cycle"
    PEDESTRIAN = "pedestrian"
    CONE = "cone"
    BARRIER = "barrier"


class CarBody(Enum):
    SEDAN = "sedan"
    HATCHBACK = "hatchback"
    SUV = "suv"
    VAN = "van"  # minivan / MPV
    PICKUP = "pickup"


class TwoWheeler(Enum):
    BICYCLE = "bicycle"
    MOTORCYCLE = "motorcycle"


class RigKind(Enum):
    WALK = "walk"  # a walking pedestrian: legs and arms swing with the gait phase
    PEDAL = "pedal"  # a pedalling cyclist: legs follow the cranks


@dataclass(frozen=True)
class LookSpec:
    """What a template is built from: the agent's class, box and surface, and whether it moves its limbs."""

    shape: Shape
    wlh: tuple[float, float, float]
    paint: float  # diffuse reflectance of the main surface (car paint, clothing, cone plastic...)
    material: Material  # the main surface's material
    two_wheeler: TwoWheeler | None = None  # which cycle, for the cycle shapes
    walking_speed: float = 0.0  # > 0: a walker at this cruise speed (m/s), articulated
    pedalling: bool = False  # a ridden bicycle that moves: legs articulated
    hi_vis: bool = False  # construction worker: retroreflective vest stripes
    car_body: CarBody | None = None  # a car's body type; None: drawn to fit the box (draw_car_body)


@dataclass
class WalkParams:
    """Per-walker gait parameters, (n,) each; `stack` joins walkers for one vectorized pose."""

    height: np.ndarray  # m, the box height
    stride: np.ndarray  # m walked per full gait cycle (two steps)
    hip_amp: np.ndarray  # rad, thigh swing amplitude about the hip
    fit: np.ndarray  # (n, 3) scale of the limb vertices that keeps them inside the box (1 = none needed)

    @classmethod
    def stack(cls, parts: list[WalkParams]) -> WalkParams:
        return cls(*(np.concatenate([getattr(p, f.name) for p in parts]) for f in dataclasses.fields(cls)))


@dataclass
class PedalParams:
    """Per-cyclist pedalling parameters, (n,) each (the bicycle is built at a nominal size and scaled)."""

    scale: np.ndarray  # (n, 3) box / nominal size along x, y, z
    development: np.ndarray  # m ridden per crank revolution
    fit: np.ndarray  # (n, 3) extra scale of the leg vertices that keeps them inside the box

    @classmethod
    def stack(cls, parts: list[PedalParams]) -> PedalParams:
        return cls(*(np.concatenate([getattr(p, f.name) for p in parts]) for f in dataclasses.fields(cls)))


@dataclass
class AgentTemplate:
    """An agent's mesh in its own frame; articulated templates keep their limbs in the last vertices."""

    mesh: TriMesh
    body: CarBody | None = None
    rig: RigKind | None = None
    limb_start: int = 0  # first limb vertex (rig is not None); limbs run to the end of mesh.vertices
    walk: WalkParams | None = None  # size-1 arrays
    pedal: PedalParams | None = None


# --- mesh primitives --------------------------------------------------------------------------------------

_GLASS, _TIRE, _RETRO = Material.GLASS, Material.TIRE, Material.RETROREFLECTOR
R_GLASS, R_TIRE, R_RETRO = REFLECTANCE[_GLASS], REFLECTANCE[_TIRE], REFLECTANCE[_RETRO]
DECAL_GAP_M = 0.002  # decals float this far off their panel: in front of it, never coplanar with it

# Box corners (signs along its own axes) and 12 outward triangles; faces in the order -z, +z, -y, +y, +x, -x.
_BOX_SIGNS = np.array([[-1, -1, -1], [1, -1, -1], [1, 1, -1], [-1, 1, -1],
                       [-1, -1, 1], [1, -1, 1], [1, 1, 1], [-1, 1, 1]], np.float64)
_BOX_TRIS = np.array([[0, 2, 1], [0, 3, 2], [4, 5, 6], [4, 6, 7], [0, 1, 5], [0, 5, 4],
                      [2, 3, 7], [2, 7, 6], [1, 2, 6], [1, 6, 5], [3, 0, 4], [3, 4, 7]], np.int64)


class _Builder:
    """Collects parts (vertices, triangles, per-triangle material and reflectance) into one TriMesh."""

    def __init__(self) -> None:
        self._v: list[np.ndarray] = []
        self._t: list[np.ndarray] = []
        self._m: list[np.ndarray] = []
        self._r: list[np.ndarray] = []
        self.n_vertices = 0

    def add(self, v: np.ndarray, t: np.ndarray, material, reflectance) -> None:
        v = np.asarray(v, np.float64).reshape(-1, 3)
        t = np.asarray(t, np.int64).reshape(-1, 3)
        self._v.append(v)
        self._t.append(t + self.n_vertices)
        self._m.append(np.broadcast_to(np.asarray(material, np.int16), (len(t),)))
        self._r.append(np.broadcast_to(np.asarray(reflectance, np.float64), (len(t),)))
        self.n_vertices += len(v)

    def box(self, lo, hi, material, reflectance) -> None:
        lo, hi = np.asarray(lo, np.float64), np.asarray(hi, np.float64)
        self.add((lo + hi) / 2 + _BOX_SIGNS * (hi - lo) / 2, _BOX_TRIS, material, reflectance)

    def mesh(self) -> TriMesh:
        if not self._v:
            return TriMesh.empty()
        return TriMesh(np.concatenate(self._v), np.concatenate(self._t), np.concatenate(self._m),
                       np.concatenate(self._r), 0)


def _oriented(v: np.ndarray, tris: np.ndarray, outward: np.ndarray) -> np.ndarray:
    """Triangles flipped where their right-hand normal points against `outward` (per triangle or one)."""
    a, b, c = v[tris[:, 0]], v[tris[:, 1]], v[tris[:, 2]]
    n = np.cross(b - a, c - a)
    flip = np.einsum("ij,ij->i", n, np.broadcast_to(outward, n.shape)) < 0
    out = tris.copy()
    out[flip] = out[flip][:, [0, 2, 1]]
    return out


def _decal(b: _Builder, center, axis: int, sign: float, half_u: float, half_v: float, material, reflectance) -> None:
    """A flat rectangle facing sign * e_axis (axis 0: a plate on a front/rear face, 1: a window on a side)."""
    c = np.asarray(center, np.float64)
    u_ax, v_ax = (1, 2) if axis == 0 else (0, 2)
    corners = np.repeat(c[None], 4, axis=0)
    corners[:, u_ax] += np.array([-1, 1, 1, -1]) * half_u
    corners[:, v_ax] += np.array([-1, -1, 1, 1]) * half_v
    out = np.zeros(3)
    out[axis] = sign
    b.add(corners, _oriented(corners, np.array([[0, 1, 2], [0, 2, 3]]), out), material, reflectance)


def _signed_area(p: np.ndarray) -> float:
    x, z = p[:, 0], p[:, 1]
    xn, zn = np.concatenate([x[1:], x[:1]]), np.concatenate([z[1:], z[:1]])
    return 0.5 * float(np.sum(x * zn - xn * z))


def _ear_clip(p: np.ndarray) -> np.ndarray:
    """Triangulate a simple counter-clockwise polygon (n, 2); collinear vertices are dropped, not fanned."""
    idx = list(range(len(p)))
    tris: list[tuple[int, int, int]] = []
    scale = float(np.ptp(p, axis=0).max()) ** 2
    while len(idx) > 3:
        m = len(idx)
        for k in range(m):
            i0, i1, i2 = idx[k - 1], idx[k], idx[(k + 1) % m]
            a, b, c = p[i0], p[i1], p[i2]
            cr = (b[0] - a[0]) * (c[1] - b[1]) - (b[1] - a[1]) * (c[0] - b[0])
            if abs(cr) <= 1e-12 * scale:  # collinear: no triangle, just drop the vertex
                idx.pop(k)
                break
            if cr < 0:  # reflex corner
                continue
            others = np.array([j for j in idx if j not in (i0, i1, i2)], np.int64)
            q = p[others]
            d1 = (b[0] - a[0]) * (q[:, 1] - a[1]) - (b[1] - a[1]) * (q[:, 0] - a[0])
            d2 = (c[0] - b[0]) * (q[:, 1] - b[1]) - (c[1] - b[1]) * (q[:, 0] - b[0])
            d3 = (a[0] - c[0]) * (q[:, 1] - c[1]) - (a[1] - c[1]) * (q[:, 0] - c[0])
            if np.any((d1 >= 0) & (d2 >= 0) & (d3 >= 0)):  # another vertex inside or on the ear
                continue
            tris.append((i0, i1, i2))
            idx.pop(k)
            break
        else:
            raise ValueError(f"profile polygon with {len(p)} vertices is not simple (no ear left of {m})")
    a, b, c = p[idx[0]], p[idx[1]], p[idx[2]]
    if abs((b[0] - a[0]) * (c[1] - a[1]) - (b[1] - a[1]) * (c[0] - a[0])) > 1e-12 * scale:
        tris.append(tuple(idx))
    return np.array(tris, np.int64).reshape(-1, 3)


def _triangulate(p: np.ndarray, hint: np.ndarray | None = None) -> np.ndarray:
    """Ear clipping, or `hint` (a triangulation of the same family's canonical profile) when it is valid
    for p: every triangle still counter-clockwise and together exactly the polygon's area. Either way
    the result depends only on p and the hint, so a scene's meshes do not depend on build order."""
    if hint is not None and len(hint) and hint.max() < len(p):
        a, b, c = p[hint[:, 0]], p[hint[:, 1]], p[hint[:, 2]]
        areas = 0.5 * ((b[:, 0] - a[:, 0]) * (c[:, 1] - a[:, 1]) - (b[:, 1] - a[:, 1]) * (c[:, 0] - a[:, 0]))
        total = _signed_area(p)
        if np.all(areas > 1e-12 * total) and abs(areas.sum() - total) < 1e-9 * total:
            return hint
    return _ear_clip(p)


@dataclass(frozen=True)
class _CapPiece:
    corners: tuple[int, ...]  # profile vertex indices of a convex piece, counter-clockwise
    material: Material
    reflectance: float


def _loft(b: _Builder, xz: np.ndarray, y_lo, y_hi, edge_material, edge_refl, cap_material, cap_refl, *,
          hidden: tuple[int, ...] = (), pieces: list[_CapPiece] | None = None, tri_hint: np.ndarray | None = None
          ) -> None:
    """A side profile (n, 2) in (x, z) extruded across y from y_lo to y_hi (per vertex: a tumblehome).

    Edge i joins profile vertices i and i+1 and is skinned with edge_material[i] unless listed in
    `hidden` (buried inside another part). The two side caps are the profile itself, ear-clipped, or
    the given convex `pieces` (a glasshouse: windows and pillars); `tri_hint` see _triangulate."""
    xz = np.asarray(xz, np.float64)
    if _signed_area(xz) <= 0:
        raise ValueError("a loft profile must run counter-clockwise in (x, z) (front to the right, up)")
    n = len(xz)
    y_lo = np.broadcast_to(np.asarray(y_lo, np.float64), (n,))
    y_hi = np.broadcast_to(np.asarray(y_hi, np.float64), (n,))
    v = np.concatenate([np.column_stack([xz[:, 0], y_hi, xz[:, 1]]), np.column_stack([xz[:, 0], y_lo, xz[:, 1]])])
    edge_material = np.broadcast_to(np.asarray(edge_material, np.int16), (n,))
    edge_refl = np.broadcast_to(np.asarray(edge_refl, np.float64), (n,))
    keep = np.setdiff1d(np.arange(n), np.asarray(hidden, np.int64))
    i, j = keep, (keep + 1) % n
    # Vertices i, j on the high side and n+i, n+j on the low side; this order puts the normal on the
    # right of a counter-clockwise edge, i.e. outside.
    skin = np.concatenate([np.column_stack([n + i, j, n + j]), np.column_stack([n + i, i, j])])
    mats = np.concatenate([edge_material[keep], edge_material[keep]])
    refl = np.concatenate([edge_refl[keep], edge_refl[keep]])
    if pieces is None:
        ct = _triangulate(xz, tri_hint)
        cm = np.full(len(ct), int(cap_material), np.int16)
        cr = np.full(len(ct), cap_refl, np.float64)
    else:
        fans = [(np.column_stack([np.full(len(pc.corners) - 2, pc.corners[0]), pc.corners[1:-1], pc.corners[2:]]), pc)
                for pc in pieces]
        ct = np.concatenate([f for f, _ in fans])
        cm = np.concatenate([np.full(len(f), int(pc.material), np.int16) for f, pc in fans])
        cr = np.concatenate([np.full(len(f), pc.reflectance) for f, pc in fans])
    # A counter-clockwise (x, z) triangle faces -y: as is on the low side, reversed on the high side.
    caps = np.concatenate([ct[:, [0, 2, 1]], ct + n])
    b.add(v, np.concatenate([skin, caps]), np.concatenate([mats, cm, cm]), np.concatenate([refl, cr, cr]))


def _polygon(xc: float, zc: float, r: float, n: int) -> np.ndarray:
    """A regular n-gon in (x, z), counter-clockwise, with a vertex at the bottom (a wheel stands on it)."""
    ang = -np.pi / 2 + 2 * np.pi * np.arange(n) / n
    return np.column_stack([xc + r * np.cos(ang), zc + r * np.sin(ang)])


@cache
def _unit_wheel(n: int) -> tuple[np.ndarray, np.ndarray]:
    """A closed n-sided cylinder of radius 1 about the y axis, y from 0 to 1 (vertices, triangles)."""
    b = _Builder()
    _loft(b, _polygon(0.0, 0.0, 1.0, n), 0.0, 1.0, _TIRE, R_TIRE, _TIRE, R_TIRE,
          pieces=[_CapPiece(tuple(range(n)), _TIRE, R_TIRE)])
    m = b.mesh()
    return m.vertices.astype(np.float64), m.triangles.astype(np.int64)


def _wheel(b: _Builder, xc: float, zc: float, r: float, y0: float, y1: float, n: int, material=_TIRE,
           refl: float = R_TIRE) -> None:
    """A closed polygonal cylinder along y (a tyre)."""
    v, t = _unit_wheel(n)
    b.add(v * [r, y1 - y0, r] + [xc, y0, zc], t, material, refl)


def _ring(b: _Builder, xc: float, zc: float, r_out: float, r_in: float, y0: float, y1: float, n: int) -> None:
    """A closed polygonal annulus along y: a bicycle wheel is its tyre and rim, the spokes let light through."""
    o, i = _polygon(xc, zc, r_out, n), _polygon(xc, zc, r_in, n)
    v = np.concatenate([np.column_stack([q[:, 0], np.full(n, y), q[:, 1]]) for q in (o, i) for y in (y0, y1)])
    k = np.arange(n)
    kn = (k + 1) % n
    o0, o1, i0, i1 = k, n + k, 2 * n + k, 3 * n + k
    o0n, o1n, i0n, i1n = kn, n + kn, 2 * n + kn, 3 * n + kn
    cen = np.array([xc, 0.0, zc])
    groups = []
    for (a, bb, c, d), kind in (((o0, o0n, o1n, o1), "out"), ((i0, i0n, i1n, i1), "in"),
                                ((o1, o1n, i1n, i1), "+y"), ((o0, o0n, i0n, i0), "-y")):
        t = np.concatenate([np.column_stack([a, bb, c]), np.column_stack([a, c, d])])
        if kind in ("out", "in"):  # outer band faces away from the axle, inner band towards it
            radial = v[t].mean(axis=1) - cen
            radial[:, 1] = 0.0
            outward = radial if kind == "out" else -radial
        else:
            outward = np.array([0.0, 1.0 if kind == "+y" else -1.0, 0.0])
        groups.append(_oriented(v, t, outward))
    b.add(v, np.concatenate(groups), _TIRE, R_TIRE)


def _lathe(b: _Builder, zr: list[tuple[float, float]], band_material: list[Material], band_refl: list[float],
           n: int) -> None:
    """A closed solid of revolution about the z axis from (z, radius) rings; band k joins rings k, k+1."""
    zr = np.asarray(zr, np.float64)
    phi = 2 * np.pi * np.arange(n) / n
    v = np.concatenate([np.column_stack([r * np.cos(phi), r * np.sin(phi), np.full(n, z)]) for z, r in zr])
    j, jn = np.arange(n), (np.arange(n) + 1) % n
    tris, mats, refl = [], [], []
    for k in range(len(zr) - 1):
        a, bb, c, d = k * n + j, k * n + jn, (k + 1) * n + jn, (k + 1) * n + j
        tris += [np.column_stack([a, bb, c]), np.column_stack([a, c, d])]
        mats += [np.full(2 * n, int(band_material[k]), np.int16)]
        refl += [np.full(2 * n, band_refl[k])]
    top = (len(zr) - 1) * n
    fan = np.arange(1, n - 1)
    tris += [np.column_stack([np.zeros(n - 2, np.int64), fan + 1, fan]),
             np.column_stack([np.full(n - 2, top), top + fan, top + fan + 1])]
    mats += [np.full(n - 2, int(band_material[0]), np.int16), np.full(n - 2, int(band_material[-1]), np.int16)]
    refl += [np.full(n - 2, band_refl[0]), np.full(n - 2, band_refl[-1])]
    b.add(v, np.concatenate(tris), np.concatenate(mats), np.concatenate(refl))


def segment_boxes(a: np.ndarray, b: np.ndarray, half_w: np.ndarray, half_d: np.ndarray, ext_a: np.ndarray,
                  ext_b: np.ndarray) -> np.ndarray:
    """Prisms (limbs, tubes) between points a and b (..., 3), extended by ext_a / ext_b past their ends,
    half_w across (the agent's y, kept perpendicular to the limb) and half_d in the third direction.
    Returns (..., 8, 3) corners in _BOX_SIGNS order, so _BOX_TRIS gives outward triangles. Written out
    component by component: it runs for every walker every sweep."""
    d = b - a
    u = d / np.maximum(np.sqrt(np.sum(d * d, axis=-1, keepdims=True)), 1e-9)
    a2 = a - u * ext_a[..., None]
    b2 = b + u * ext_b[..., None]
    lat = -u * u[..., 1:2]  # the agent's y with its component along the limb removed
    lat[..., 1] += 1.0
    ln = np.sqrt(np.sum(lat * lat, axis=-1, keepdims=True))
    along_y = ln[..., 0] < 1e-6  # a limb along y (a handlebar): take x across instead
    if np.any(along_y):
        lat[along_y] = (1.0, 0.0, 0.0)
        ln[along_y] = 1.0
    lat = lat / ln
    ux, uy, uz = u[..., 0], u[..., 1], u[..., 2]
    lx, ly, lz = lat[..., 0], lat[..., 1], lat[..., 2]
    nrm = np.stack([uy * lz - uz * ly, uz * lx - ux * lz, ux * ly - uy * lx], axis=-1)  # (u, lat, nrm) right-handed
    W = half_w[..., None] * lat
    D = half_d[..., None] * nrm
    out = np.empty(a.shape[:-1] + (8, 3))
    for k, (sx, sy, sz) in enumerate(_BOX_SIGNS):
        out[..., k, :] = (a2 if sx < 0 else b2) + sy * W + sz * D
    return out


def _segments(bld: _Builder, a, b, half_w, half_d, material, reflectance, ext=(0.0, 0.0)) -> None:
    a, b = np.asarray(a, np.float64).reshape(-1, 3), np.asarray(b, np.float64).reshape(-1, 3)
    m = len(a)
    hw, hd = np.broadcast_to(np.asarray(half_w, np.float64), (m,)), np.broadcast_to(np.asarray(half_d, np.float64), (m,))
    v = segment_boxes(a, b, hw, hd, np.full(m, ext[0]), np.full(m, ext[1]))
    tris = (_BOX_TRIS[None] + 8 * np.arange(m)[:, None, None]).reshape(-1, 3)
    bld.add(v.reshape(-1, 3), tris, material, reflectance)


def _limb_tris(n_limbs: int) -> np.ndarray:
    return (_BOX_TRIS[None] + 8 * np.arange(n_limbs)[:, None, None]).reshape(-1, 3)


# --- cars -------------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class CarProportions:
    """A body type's side profile and layout: x as a fraction of l (front = +0.5), z of h, widths of the
    body's half width. Estimated from the published overall dimensions (length, height, wheelbase,
    ground clearance) of common models of each type (sedan: Camry / Corolla / Civic class; hatchback:
    Golf / Fit / Yaris; SUV: RAV4 / CR-V; minivan: Odyssey / Sienna; pickup: F-150 / Tacoma / Hilux)
    and their typical side-view proportions, rounded: approximate, not any one model."""

    prior: float  # share of the car fleet before the box match (a rough guess at Boston + Singapore traffic)
    typical_lh: tuple[float, float]  # typical length and height (m) of the type, for the box match
    front_z: tuple[float, float]  # front face: bumper bottom, top of the near-vertical face
    nose: tuple[float, float]  # headlight / grille top edge (x, z)
    hood_front: tuple[float, float]
    cowl: tuple[float, float]  # windshield base = beltline height
    ws_top_x: float  # windshield header
    b_pillar_x: float
    roof_rear_x: float  # top of the rear glass
    rear_glass_base: tuple[float, float]
    c_pillar: float  # width along x of the rearmost pillar (C or D)
    deck: tuple[tuple[float, float], ...]  # trunk-deck points between the rear glass and the tail
    tail_z: float  # top of the near-vertical rear face
    rear_bottom_z: float
    sill_z: float  # lower edge of the body between the wheels (the road shows beneath it)
    overhang: tuple[float, float]  # front and rear axle from the box's ends
    wheel_r: float  # of h
    tumblehome: tuple[float, float]  # glasshouse half width at the beltline and at the roof
    bed: tuple[float, float] | None = None  # pickup: bed floor and bed rail heights


CAR_BODIES: dict[CarBody, CarProportions] = {
    # Sedan ~4.75 x 1.45 m: hood ~1.3 m long at 0.75-0.9 m, windshield ~30 deg from horizontal, cabin
    # centred a little rearwards, rear glass ~35 deg onto a ~0.8 m trunk deck at ~0.95 m; wheelbase ~0.59 l.
    CarBody.SEDAN: CarProportions(prior=0.38, typical_lh=(4.75, 1.45), front_z=(0.14, 0.38), nose=(0.485, 0.47),
        hood_front=(0.45, 0.53), cowl=(0.23, 0.62), ws_top_x=0.07, b_pillar_x=-0.05, roof_rear_x=-0.19,
        rear_glass_base=(-0.33, 0.64), c_pillar=0.05, deck=((-0.46, 0.66),), tail_z=0.6, rear_bottom_z=0.17,
        sill_z=0.18, overhang=(0.19, 0.22), wheel_r=0.215, tumblehome=(0.93, 0.74)),
    # Hatchback ~4.15 x 1.47 m: short hood, long roof, near-vertical hatch (~60 deg), short rear overhang.
    CarBody.HATCHBACK: CarProportions(prior=0.14, typical_lh=(4.15, 1.47), front_z=(0.15, 0.4), nose=(0.485, 0.48),
        hood_front=(0.45, 0.54), cowl=(0.26, 0.62), ws_top_x=0.08, b_pillar_x=-0.08, roof_rear_x=-0.4,
        rear_glass_base=(-0.465, 0.63), c_pillar=0.035, deck=(), tail_z=0.6, rear_bottom_z=0.18, sill_z=0.18,
        overhang=(0.2, 0.17), wheel_r=0.21, tumblehome=(0.93, 0.76)),
    # SUV ~4.6 x 1.70 m: tall blunt nose, windshield ~40 deg, roof to the tail, near-vertical tailgate,
    # ~0.2 m ground clearance.
    CarBody.SUV: CarProportions(prior=0.32, typical_lh=(4.6, 1.7), front_z=(0.17, 0.45), nose=(0.485, 0.54),
        hood_front=(0.45, 0.59), cowl=(0.24, 0.64), ws_top_x=0.09, b_pillar_x=-0.06, roof_rear_x=-0.43,
        rear_glass_base=(-0.475, 0.64), c_pillar=0.03, deck=(), tail_z=0.62, rear_bottom_z=0.2, sill_z=0.2,
        overhang=(0.195, 0.2), wheel_r=0.21, tumblehome=(0.93, 0.78)),
    # Minivan ~5.1 x 1.77 m: short sloping hood, long raked windshield starting low, box-like cabin.
    CarBody.VAN: CarProportions(prior=0.09, typical_lh=(5.1, 1.77), front_z=(0.15, 0.4), nose=(0.49, 0.46),
        hood_front=(0.455, 0.5), cowl=(0.35, 0.56), ws_top_x=0.13, b_pillar_x=0.06, roof_rear_x=-0.46,
        rear_glass_base=(-0.485, 0.6), c_pillar=0.03, deck=(), tail_z=0.58, rear_bottom_z=0.18, sill_z=0.16,
        overhang=(0.19, 0.21), wheel_r=0.19, tumblehome=(0.93, 0.8)),
    # Crew-cab pickup ~5.6 x 1.9 m: high long hood, cab ending near mid-length, open bed (floor ~0.85 m,
    # rails ~1.2 m), long rear overhang.
    CarBody.PICKUP: CarProportions(prior=0.07, typical_lh=(5.6, 1.9), front_z=(0.19, 0.5), nose=(0.49, 0.57),
        hood_front=(0.465, 0.62), cowl=(0.25, 0.67), ws_top_x=0.12, b_pillar_x=0.0, roof_rear_x=-0.1,
        rear_glass_base=(-0.11, 0.67), c_pillar=0.025, deck=(), tail_z=0.62, rear_bottom_z=0.22, sill_z=0.2,
        overhang=(0.17, 0.24), wheel_r=0.2, tumblehome=(0.94, 0.8), bed=(0.44, 0.62)),
}
# Box match: a body type is likelier the closer the box is to its typical size (1 sigma: 0.45 m in
# length, 0.14 m in height, about the spread within each type).
BODY_MATCH_SIGMA = (0.45, 0.14)
# Modest per-car variety, uniform +-: x positions (of l), z positions (of h), glasshouse widths.
JITTER_X, JITTER_Z, JITTER_W = 0.012, 0.02, 0.025

BODY_HALF_W = 0.93  # body width / box width: mirrors stick out ~7 % beyond the body (1.81 m body, 1.95 m box)
END_INSET_M = 0.01  # body ends this far inside the box, so plates sit in front of them and still inside
ROOF_EDGE_Z = 0.965  # windshield header and rear roof edge, below the roof's crown at the B-pillar (= h)
PILLAR_HALF_M = 0.05  # B-pillar ~0.1 m wide
ARCH_CLEARANCE_M = 0.05  # wheel-arch radius over the tyre's
TYRE_WIDTH = (0.11, 0.25)  # of w, capped in m: 195-225 mm passenger tyres
WHEEL_SIDES = 10
MIRROR_M = (0.12, 0.13)  # housing length along x, height
PLATE_HALF_M = (0.23, 0.06)  # ~0.46 x 0.12 m: between EU 520 x 110 and US 305 x 152 mm plates
REFLECTOR_HALF_M = (0.06, 0.025)  # rear red reflex reflectors, ~120 x 50 mm
TAILGATE_M = 0.06  # pickup tailgate thickness
BED_WALL_M = 0.05


def draw_car_body(l: float, h: float, rng: np.random.Generator) -> CarBody:
    """A body type for a car box: the fleet prior weighted by how well the box fits each type's size."""
    kinds = list(CAR_BODIES)
    p = np.array([CAR_BODIES[k].prior * np.exp(-0.5 * (((l - CAR_BODIES[k].typical_lh[0]) / BODY_MATCH_SIGMA[0]) ** 2
                                                        + ((h - CAR_BODIES[k].typical_lh[1]) / BODY_MATCH_SIGMA[1]) ** 2))
                  for k in kinds])
    p = p + 1e-12  # a box far from every type still gets one (the prior decides)
    return kinds[int(rng.choice(len(kinds), p=p / p.sum()))]


def _jitter(p: CarProportions, rng: np.random.Generator) -> CarProportions:
    jx = lambda: float(rng.uniform(-JITTER_X, JITTER_X))
    jz = lambda: float(rng.uniform(-JITTER_Z, JITTER_Z))
    return dataclasses.replace(
        p, nose=(p.nose[0], p.nose[1] + jz()), hood_front=(p.hood_front[0] + jx(), p.hood_front[1] + jz()),
        cowl=(p.cowl[0] + jx(), p.cowl[1] + jz()), ws_top_x=p.ws_top_x + jx(), roof_rear_x=p.roof_rear_x + jx(),
        rear_glass_base=(p.rear_glass_base[0] + 0.5 * jx(), p.rear_glass_base[1] + jz()),
        tail_z=p.tail_z + 0.5 * jz(), sill_z=p.sill_z + 0.25 * jz(),
        overhang=(p.overhang[0] + 0.5 * jx(), p.overhang[1] + 0.5 * jx()),
        tumblehome=(p.tumblehome[0], p.tumblehome[1] + float(rng.uniform(-JITTER_W, JITTER_W))))


def _arch(xc: float, zc: float, radius: float, z_cut: float, n: int = 6) -> np.ndarray:
    """Wheel-arch points over the top, rear side first (the body's lower edge runs rearwards to forwards)."""
    t0 = np.arcsin(np.clip((z_cut - zc) / radius, -1.0, 1.0))
    ang = np.linspace(np.pi - t0, t0, n)
    return np.column_stack([xc + radius * np.cos(ang), zc + radius * np.sin(ang)])


def _wheels_pair(b: _Builder, xs: list[float], r: float, y_out: float, width: float, n: int = WHEEL_SIDES) -> None:
    for x in xs:
        _wheel(b, x, r, r, y_out - width, y_out, n)
        _wheel(b, x, r, r, -y_out, -y_out + width, n)


def _rear_markings(b: _Builder, x_face: float, z_plate: float, z_refl: float, y_refl: float, plate: bool = True) -> None:
    """Licence plate and two red reflex reflectors on a rear face at x_face (facing -x): retroreflective."""
    x = x_face - DECAL_GAP_M
    if plate:
        _decal(b, (x, 0.0, z_plate), 0, -1.0, *PLATE_HALF_M, _RETRO, R_RETRO)
    for s in (1.0, -1.0):
        _decal(b, (x, s * y_refl, z_refl), 0, -1.0, *REFLECTOR_HALF_M, _RETRO, R_RETRO)


@dataclass(frozen=True)
class _CarLayout:
    """A car's lower body in metres: its side profile and the numbers the other parts hang on."""

    pts: np.ndarray  # (n, 2) lower-body profile, counter-clockwise in (x, z)
    xf: float  # front and rear faces
    xr: float
    bw: float  # body half width
    axles: tuple[float, float]  # front, rear axle x
    r: float  # wheel radius
    cowl: tuple[float, float]
    rgb: tuple[float, float]  # rear glass base
    z_tail: float  # top of the rear face
    bed: tuple[float, float, float] | None  # pickup: cab back x, bed floor z, rail z


def _car_layout(p: CarProportions, w: float, l: float, h: float) -> _CarLayout:
    X, Z = (lambda f: f * l), (lambda f: f * h)
    xf, xr = l / 2 - END_INSET_M, -(l / 2 - END_INSET_M)
    # Wheels and arches: the tyre stands on the ground; the arch leaves ~5 cm over it.
    xa_f, xa_r = l / 2 - X(p.overhang[0]), -l / 2 + X(p.overhang[1])
    r = min(Z(p.wheel_r), 0.8 * X(p.overhang[0]), 0.8 * X(p.overhang[1]))
    ra = r + min(ARCH_CLEARANCE_M, 0.2 * r)
    z_sill = min(Z(p.sill_z), r + 0.5 * ra)
    cowl = (X(p.cowl[0]), Z(p.cowl[1]))
    rgb = (X(p.rear_glass_base[0]), Z(p.rear_glass_base[1]))
    # Counter-clockwise from the rear bumper's bottom, forwards along the sill and arches, up the front,
    # back over the hood, under the glasshouse (its shoulders show either side of it), over the deck
    # and down the tail.
    pts = [(xr, Z(p.rear_bottom_z)), *_arch(xa_r, r, ra, z_sill), *_arch(xa_f, r, ra, z_sill),
           (xf, Z(p.front_z[0])), (xf, Z(p.front_z[1])), (X(p.nose[0]), Z(p.nose[1])),
           (X(p.hood_front[0]), Z(p.hood_front[1])), cowl, rgb]
    bed = None
    if p.bed is not None:  # pickup: the cab's back wall, the bed floor and the tailgate
        x_cab = rgb[0] - 0.03
        z_floor, z_rail = Z(p.bed[0]), Z(p.bed[1])
        pts += [(x_cab, rgb[1]), (x_cab, z_floor), (xr + TAILGATE_M, z_floor), (xr + TAILGATE_M, z_rail), (xr, z_rail)]
        z_tail, bed = z_rail, (x_cab, z_floor, z_rail)
    else:
        pts += [(X(x), Z(z)) for x, z in p.deck]
        z_tail = Z(p.tail_z)
        pts.append((xr, z_tail))
    return _CarLayout(np.array(pts), xf, xr, BODY_HALF_W * w / 2, (xa_f, xa_r), r, cowl, rgb, z_tail, bed)


@cache
def _canonical_car_tris(body: CarBody) -> np.ndarray:
    """Ear clipping of the body type's un-jittered profile at its typical size: most cars reuse it."""
    p = CAR_BODIES[body]
    return _ear_clip(_car_layout(p, 1.9, p.typical_lh[0], p.typical_lh[1]).pts)


def _car(look: LookSpec, rng: np.random.Generator) -> AgentTemplate:
    w, l, h = look.wlh
    body = draw_car_body(l, h, rng) if look.car_body is None else look.car_body
    p = _jitter(CAR_BODIES[body], rng)
    paint, mat = look.paint, look.material
    X, Z = (lambda f: f * l), (lambda f: f * h)
    L = _car_layout(p, w, l, h)
    xf, xr, bw, r, cowl, rgb, z_tail = L.xf, L.xr, L.bw, L.r, L.cowl, L.rgb, L.z_tail
    z_belt = cowl[1]
    b = _Builder()
    _loft(b, L.pts, -bw, bw, mat, paint, mat, paint, tri_hint=_canonical_car_tris(body))
    if L.bed is not None:  # bed side walls, flush with the body sides
        x_cab, z_floor, z_rail = L.bed
        for s in (1.0, -1.0):
            y0, y1 = sorted((s * bw, s * (bw - BED_WALL_M)))
            b.box((xr + TAILGATE_M - 0.005, y0, z_floor - 0.02), (x_cab + 0.005, y1, z_rail), mat, paint)

    # Glasshouse: windshield, roof, rear glass; side windows split by the B and C pillars. Its half width
    # narrows linearly with height (tumblehome), so each side is one plane.
    yb, yr = p.tumblehome[0] * bw, p.tumblehome[1] * bw
    y_of = lambda z: yb + (yr - yb) * (z - z_belt) / (h - z_belt)
    z_low = lambda x: np.interp(x, [rgb[0], cowl[0]], [rgb[1], cowl[1]]) - 0.02  # sunk 2 cm into the body
    xb = X(p.b_pillar_x)
    ft, rt = (X(p.ws_top_x), Z(ROOF_EDGE_Z)), (X(p.roof_rear_x), Z(ROOF_EDGE_Z))
    br_x, bf_x = xb - PILLAR_HALF_M, xb + PILLAR_HALF_M
    cb_x, ct_x = rgb[0] + X(p.c_pillar), rt[0] + X(p.c_pillar)
    ct_z = float(np.interp(ct_x, [rt[0], br_x], [rt[1], h]))
    g = np.array([(rgb[0], z_low(rgb[0])), (cb_x, z_low(cb_x)), (br_x, z_low(br_x)), (bf_x, z_low(bf_x)),
                  (cowl[0], z_low(cowl[0])), ft, (bf_x, h), (br_x, h), (ct_x, ct_z), rt])
    gy = y_of(g[:, 1])
    edge_mat = [mat, mat, mat, mat, _GLASS, mat, mat, mat, mat, _GLASS]
    edge_refl = [paint if m == mat else R_GLASS for m in edge_mat]
    pieces = [_CapPiece((3, 4, 5, 6), _GLASS, R_GLASS), _CapPiece((2, 3, 6, 7), mat, paint),
              _CapPiece((1, 2, 7, 8), _GLASS, R_GLASS), _CapPiece((0, 1, 8, 9), mat, paint)]
    _loft(b, g, -gy, gy, edge_mat, edge_refl, mat, paint, hidden=(0, 1, 2, 3), pieces=pieces)

    # Door mirrors at the A-pillar's foot, reaching the box's side.
    mx1 = cowl[0] - 0.06
    for s in (1.0, -1.0):
        y_in, y_out = y_of(z_belt) - 0.03, w / 2 - 0.005
        lo, hi = (mx1 - MIRROR_M[0], min(s * y_in, s * y_out), z_belt + 0.02), (mx1, max(s * y_in, s * y_out),
                                                                                 z_belt + 0.02 + MIRROR_M[1])
        b.box(lo, hi, mat, paint)

    tw = min(TYRE_WIDTH[0] * w, TYRE_WIDTH[1])
    _wheels_pair(b, list(L.axles), r, bw - 0.015, tw)

    # Plates front and rear, two rear reflectors near the corners (all retroreflective sheeting).
    zf0, zf1 = Z(p.front_z[0]), Z(p.front_z[1])
    _decal(b, (xf + DECAL_GAP_M, 0.0, (zf0 + zf1) / 2), 0, 1.0, PLATE_HALF_M[0], min(PLATE_HALF_M[1], 0.4 * (zf1 - zf0)),
           _RETRO, R_RETRO)
    zr0 = Z(p.rear_bottom_z)
    _rear_markings(b, xr, zr0 + 0.6 * (z_tail - zr0), zr0 + 0.3 * (z_tail - zr0), bw - 0.15)
    return AgentTemplate(b.mesh(), body=body)


# --- trucks, buses, trailers, construction machines --------------------------------------------------------

TRUCK_WHEEL_R = (0.185, 0.52)  # of h, capped in m: 295/80R22.5 tyres are ~1.04 m across
DUAL_TYRE_W = 0.22  # of w: twin rear tyres ~0.55 m across
SINGLE_TYRE_W = 0.12


def _truck(look: LookSpec, rng: np.random.Generator) -> AgentTemplate:
    """A box truck: cab-over cab (sloped windscreen) in front, a gap, the cargo box on a frame behind."""
    w, l, h = look.wlh
    paint, mat = look.paint, look.material
    b = _Builder()
    xf, xr = l / 2 - END_INSET_M, -(l / 2 - END_INSET_M)
    r = min(TRUCK_WHEEL_R[0] * h, TRUCK_WHEEL_R[1], 0.12 * l)
    ra = r + 0.06
    # Cab ~2 m long (0.3 l of a 6.7 m truck), roof ~0.86 h (a box body stands taller than the cab).
    x_cab_rear = l / 2 - float(rng.uniform(0.28, 0.32)) * l
    xa_f = l / 2 - 0.17 * l  # front axle under the cab, ~1.15 m overhang
    z_cab_bot, z_cab_top = 0.2 * h, float(rng.uniform(0.82, 0.9)) * h
    prof = [(x_cab_rear, z_cab_bot), *_arch(xa_f, r, ra, z_cab_bot), (xf - 0.02 * l, 0.12 * h), (xf, 0.12 * h),
            (xf, 0.45 * h), (xf - 0.01 * l, 0.47 * h), (xf - 0.04 * l, z_cab_top - 0.04 * h),
            (xf - 0.05 * l, z_cab_top), (x_cab_rear, z_cab_top)]
    n = len(prof)
    em = [mat] * n
    em[n - 4] = _GLASS  # the windscreen: from its base up to the roof's front edge
    bw_cab = 0.47 * w
    _loft(b, np.array(prof), -bw_cab, bw_cab, em, [R_GLASS if m == _GLASS else paint for m in em], mat, paint)
    for s in (1.0, -1.0):  # door windows
        _decal(b, ((x_cab_rear + xf - 0.05 * l) / 2 + 0.03 * l, s * (bw_cab + DECAL_GAP_M), 0.68 * h), 1, s,
               0.08 * l, 0.12 * h, _GLASS, R_GLASS)
    # Cargo box (often white or aluminium: its own paint), floor ~1 m, over the frame rails (~0.86 m apart).
    gap = 0.15
    z_floor = max(0.36 * h, 2 * r + 0.06)
    box_refl = float(np.clip(np.exp(rng.normal(np.log(0.45), 0.5)), 0.05, 0.85))
    b.box((xr, -0.495 * w, z_floor), (x_cab_rear - gap, 0.495 * w, h), Material.VEHICLE_PAINT, box_refl)
    b.box((xr + 0.07 * l, -0.18 * w, 0.2 * h), (x_cab_rear + 0.05, 0.18 * w, z_floor + 0.02), Material.METAL,
          REFLECTANCE[Material.METAL])
    # Rear underrun guard at ~0.5 m (EU limit 0.55 m), plates and reflectors.
    b.box((xr + 0.02, -0.45 * w, 0.16 * h), (xr + 0.1, 0.45 * w, 0.16 * h + 0.1), Material.METAL,
          REFLECTANCE[Material.METAL])
    _rear_markings(b, xr, z_floor + 0.2, z_floor + 0.2, 0.44 * w)
    _decal(b, (xf + DECAL_GAP_M, 0.0, 0.3 * h), 0, 1.0, *PLATE_HALF_M, _RETRO, R_RETRO)
    xa_r = -l / 2 + 0.25 * l
    y_out = 0.495 * w - 0.02
    _wheels_pair(b, [xa_f], r, min(bw_cab, y_out) - 0.01, SINGLE_TYRE_W * w)
    _wheels_pair(b, [xa_r], r, y_out, DUAL_TYRE_W * w)
    return AgentTemplate(b.mesh())


def _bus(look: LookSpec, rng: np.random.Generator) -> AgentTemplate:
    """A rigid city bus: long low-floor body, near-vertical rounded front with a big windscreen, a band of
    side windows, wheels under arches (12 m bus: ~2.7 m front and ~3.3 m rear overhang)."""
    w, l, h = look.wlh
    paint, mat = look.paint, look.material
    b = _Builder()
    xf, xr = l / 2 - END_INSET_M, -(l / 2 - END_INSET_M)
    r = min(0.145 * h, 0.52)  # 275/70R22.5: ~0.95 m across
    ra = r + 0.06
    z_bot = 0.1 * h  # ~0.35 m floor skirt of a low-floor bus
    xa_f, xa_r = l / 2 - 0.23 * l, -l / 2 + 0.275 * l
    prof = [(xr, z_bot), *_arch(xa_r, r, ra, z_bot), *_arch(xa_f, r, ra, z_bot), (xf, z_bot), (xf, 0.3 * h),
            (xf - 0.004 * l, 0.34 * h), (xf - 0.012 * l, 0.92 * h), (xf - 0.03 * l, h), (xr + 0.01 * l, h),
            (xr, 0.96 * h)]
    n = len(prof)
    em = [mat] * n
    em[n - 5] = _GLASS  # windscreen
    bw = 0.495 * w
    _loft(b, np.array(prof), -bw, bw, em, [R_GLASS if m == _GLASS else paint for m in em], mat, paint)
    # Side windows: four panes per side between pillars, from above the front door to the rear.
    x0, x1 = xf - 0.1 * l, xr + 0.05 * l
    edges = np.linspace(x1, x0, 5)
    for s in (1.0, -1.0):
        for k in range(4):
            _decal(b, ((edges[k] + edges[k + 1]) / 2, s * (bw + DECAL_GAP_M), 0.66 * h), 1, s,
                   (edges[k + 1] - edges[k]) / 2 - 0.05, 0.22 * h, _GLASS, R_GLASS)
    _decal(b, (xr - DECAL_GAP_M, 0.0, 0.76 * h), 0, -1.0, 0.38 * w, 0.14 * h, _GLASS, R_GLASS)  # rear window
    _rear_markings(b, xr, 0.22 * h, 0.16 * h, bw - 0.2)
    _decal(b, (xf + DECAL_GAP_M, 0.0, 0.2 * h), 0, 1.0, *PLATE_HALF_M, _RETRO, R_RETRO)
    _wheels_pair(b, [xa_f], r, bw - 0.03, SINGLE_TYRE_W * w)
    _wheels_pair(b, [xa_r], r, bw - 0.03, DUAL_TYRE_W * w)
    return AgentTemplate(b.mesh())


def _trailer(look: LookSpec, rng: np.random.Generator) -> AgentTemplate:
    """A box trailer: the box on a tandem axle at the rear, landing legs, and a low drawbar to the hitch."""
    w, l, h = look.wlh
    paint, mat = look.paint, look.material
    b = _Builder()
    xf, xr = l / 2 - END_INSET_M, -(l / 2 - END_INSET_M)
    r = min(0.13 * h, 0.52)
    d_bar = min(1.4, 0.12 * l)  # drawbar length
    z_deck = max(0.3 * h, 2 * r + 0.1)  # semitrailer decks stand ~1.2 m high
    b.box((xr, -0.495 * w, z_deck), (xf - d_bar, 0.495 * w, h), mat, paint)
    z_eye = min(0.85, 0.8 * z_deck)  # hitch eye ~0.8-0.9 m above the road
    _segments(b, [(xf - d_bar - 0.3, 0.0, z_deck - 0.06)], [(xf - 0.06, 0.0, z_eye)], 0.1, 0.06, Material.METAL,
              REFLECTANCE[Material.METAL])
    for s in (1.0, -1.0):  # landing legs, raised ~0.3 m off the road while coupled
        b.box((xf - d_bar - 1.2, s * 0.3 * w - 0.06, 0.3), (xf - d_bar - 1.05, s * 0.3 * w + 0.06, z_deck),
              Material.METAL, REFLECTANCE[Material.METAL])
    # Tandem axle ~1.3 m apart, the rear one ~0.13 l from the tail (12 m trailer: ~1.6 m).
    xa = [-l / 2 + 0.14 * l, -l / 2 + 0.14 * l + min(1.31, 0.11 * l)]
    _wheels_pair(b, xa, r, 0.495 * w - 0.02, DUAL_TYRE_W * w)
    b.box((xr + 0.02, -0.45 * w, 0.45), (xr + 0.1, 0.45 * w, 0.55), Material.METAL, REFLECTANCE[Material.METAL])
    _rear_markings(b, xr, z_deck + 0.25, z_deck + 0.15, 0.44 * w)
    return AgentTemplate(b.mesh())


def _construction(look: LookSpec, rng: np.random.Generator) -> AgentTemplate:
    """A wheel loader: engine body at the rear, glass cab in the middle, boom arms down to a bucket in
    front, four large wheels (20.5R25-class tyres, ~1.5 m across)."""
    w, l, h = look.wlh
    paint, mat = look.paint, look.material
    b = _Builder()
    xf, xr = l / 2 - END_INSET_M, -(l / 2 - END_INSET_M)
    X = lambda f: f * l
    r = min(0.21 * h, 0.75, 0.14 * l)
    b.box((xr, -0.4 * w, max(0.24 * h, 0.9 * r)), (X(-0.06), 0.4 * w, 0.56 * h), mat, paint)  # engine + counterweight
    b.box((X(-0.08), -0.16 * w, 0.22 * h), (X(0.30), 0.16 * w, 0.40 * h), mat, paint)  # front frame
    cab_m, cab_r = np.full(12, int(_GLASS)), np.full(12, R_GLASS)
    cab_m[2:4], cab_r[2:4] = int(mat), paint  # the cab roof (the +z face) is metal, its sides glass
    b.box((X(-0.16), -0.3 * w, 0.55 * h), (X(0.06), 0.3 * w, h), cab_m, cab_r)
    lift = float(rng.uniform(0.0, 0.12))  # boom carried a little higher or lower
    _segments(b, [(X(0.0), 0.22 * w, 0.62 * h), (X(0.0), -0.22 * w, 0.62 * h)],
              [(X(0.40), 0.22 * w, (0.22 + lift) * h), (X(0.40), -0.22 * w, (0.22 + lift) * h)], 0.04 * w, 0.04 * h,
              mat, paint)
    z0 = (0.03 + lift) * h
    bucket = np.array([(X(0.37), z0), (xf, z0), (xf, z0 + 0.08 * h), (X(0.45), z0 + 0.3 * h), (X(0.37), z0 + 0.28 * h)])
    _loft(b, bucket, -0.49 * w, 0.49 * w, Material.METAL, REFLECTANCE[Material.METAL], Material.METAL,
          REFLECTANCE[Material.METAL])
    _wheels_pair(b, [X(0.18), X(-0.30)], r, 0.5 * w - 0.005, 0.2 * w)
    _rear_markings(b, xr, 0.45 * h, 0.40 * h, 0.3 * w)
    return AgentTemplate(b.mesh())


# --- cycles and riders ------------------------------------------------------------------------------------

# Bicycle, nominal (m): 700c wheels (r 0.34) 1.02 m apart, bottom bracket 0.28 m high and 0.43 m ahead
# of the rear axle, 73 deg seat tube, saddle 0.66 m from the bottom bracket, ~74 deg head angle, flat
# bar 0.56 m wide at 1.02 m: a common city/hybrid geometry.
BIKE = {"rear_axle": (-0.51, 0.34), "front_axle": (0.51, 0.34), "bb": (-0.08, 0.28), "saddle": (-0.273, 0.91),
            "seat_cluster": (-0.255, 0.85), "head_top": (0.367, 0.88), "head_bottom": (0.409, 0.72), "bar": (0.33, 1.02)}
BIKE_WHEEL = (0.34, 0.045, 0.035)  # radius, tyre + rim depth, tyre width
BIKE_GRIP_Y = 0.28
CRANK_M = 0.17  # the usual 170 mm cranks
# ~70 rpm at ~18 km/h (5 m/s): ~4.3 m ridden per crank revolution (a middle gear on a 2.1 m wheel).
DEVELOPMENT_M = 4.3
# Motorcycle, nominal (m): 17" wheels (r 0.31), 1.44 m wheelbase, seat ~0.85 m, bars 0.68 m wide.
MOTO = {"rear_axle": (-0.72, 0.31), "front_axle": (0.72, 0.31), "bar": (0.52, 1.02), "peg": (-0.10, 0.40)}
MOTO_BODY = ((-0.32, 0.30), (0.30, 0.30), (0.50, 0.58), (0.50, 0.88), (0.12, 0.93), (-0.12, 0.82), (-0.60, 0.86),
             (-0.80, 0.84), (-0.80, 0.74), (-0.40, 0.60))  # engine, tank, seat, tail in side view
MOTO_GRIP_Y = 0.34
# Riders: segment lengths of a ~1.75 m adult (Drillis & Contini proportions: thigh 0.245 H, shank
# 0.246 H, hip to shoulder ~0.29 H); torso lean from the vertical: ~35 deg on a city bicycle, ~45 deg
# on a motorcycle (sportier, arms to lower bars).
RIDER = {"thigh": 0.43, "shank": 0.43, "torso": 0.50, "hip_y": 0.095, "shoulder_y": 0.19, "ankle_up": 0.07}
RIDER_LEAN = {TwoWheeler.BICYCLE: np.radians(35.0), TwoWheeler.MOTORCYCLE: np.radians(45.0)}
RIDER_SIZE = {"thigh": (0.06, 0.07), "shank": (0.045, 0.052), "torso": (0.17, 0.10), "arm": (0.04, 0.042),
                  "head": (0.10, 0.08, 0.12)}  # half widths (y, other) and the head's half box


def _knee(hip: np.ndarray, ankle: np.ndarray, l1: float, l2: float) -> np.ndarray:
    """Two-link leg in the (x, z) plane: the knee, bent forwards (+x). hip, ankle: (..., 2)."""
    dx, dz = ankle[..., 0] - hip[..., 0], ankle[..., 1] - hip[..., 1]
    dist = np.clip(np.sqrt(dx * dx + dz * dz), abs(l1 - l2) + 1e-6, 0.999 * (l1 + l2))
    a = np.arccos(np.clip((l1 ** 2 + dist ** 2 - l2 ** 2) / (2 * l1 * dist), -1.0, 1.0))
    base = np.arctan2(dz, dx)
    out = np.empty(np.broadcast_shapes(np.shape(hip), np.shape(ankle)))
    out[..., 0] = hip[..., 0] + l1 * np.cos(base + a)
    out[..., 1] = hip[..., 1] + l1 * np.sin(base + a)
    return out


def _xyz(xz: np.ndarray, y) -> np.ndarray:
    """(..., 2) points in the (x, z) plane at lateral position(s) y, as (..., 3)."""
    xz = np.asarray(xz, np.float64)
    out = np.empty(xz.shape[:-1] + (3,))
    out[..., 0], out[..., 1], out[..., 2] = xz[..., 0], y, xz[..., 1]
    return out


_PEDAL_HIP = np.array(BIKE["saddle"]) + [0.0, 0.08]  # the hip joint sits ~8 cm above the saddle top
_LEG_Y = np.array([RIDER["hip_y"], -RIDER["hip_y"]])  # left, right
_CRANK_PHASE = np.array([0.0, np.pi])  # the right pedal half a turn after the left


def _pedal_joints(crank: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Nominal hip, knee, ankle (n, 2, 3) of both legs at crank angles (n,) (left foot at `crank`)."""
    ang = crank[:, None] + _CRANK_PHASE[None]
    ankle = np.empty(ang.shape + (2,))
    ankle[..., 0] = BIKE["bb"][0] + CRANK_M * np.cos(ang)
    ankle[..., 1] = BIKE["bb"][1] + CRANK_M * np.sin(ang) + RIDER["ankle_up"]
    knee = _knee(_PEDAL_HIP, ankle, RIDER["thigh"], RIDER["shank"])
    return _xyz(np.broadcast_to(_PEDAL_HIP, ankle.shape), _LEG_Y), _xyz(knee, _LEG_Y), _xyz(ankle, _LEG_Y)


def _leg_vertices(hip: np.ndarray, knee: np.ndarray, ankle: np.ndarray, scale: np.ndarray) -> np.ndarray:
    """(n, 4 limbs * 8, 3) leg prisms (left thigh, left shank, right thigh, right shank) from nominal joints
    scaled per agent (n, 3)."""
    s = scale[:, None, :]
    hip, knee, ankle = hip * s, knee * s, ankle * s
    a = np.stack([hip[:, 0], knee[:, 0], hip[:, 1], knee[:, 1]], axis=1)
    b = np.stack([knee[:, 0], ankle[:, 0], knee[:, 1], ankle[:, 1]], axis=1)
    t = np.minimum(scale[:, 0], scale[:, 2])[:, None]
    hw = np.array([RIDER_SIZE["thigh"][0], RIDER_SIZE["shank"][0]] * 2)[None] * scale[:, 1:2]
    hd = np.array([RIDER_SIZE["thigh"][1], RIDER_SIZE["shank"][1]] * 2)[None] * t
    ext = np.array([0.04, 0.02, 0.04, 0.02])[None] * t
    return segment_boxes(a, b, hw, hd, ext, ext).reshape(len(scale), 32, 3)


def pedal_limbs(p: PedalParams, travelled: np.ndarray) -> np.ndarray:
    """The legs of pedalling cyclists, (n, 32, 3) in their agent frames: the cranks turn once per
    `development` metres ridden, so a stopped cyclist's legs stand still."""
    crank = 2 * np.pi * np.asarray(travelled, np.float64) / p.development
    hip, knee, ankle = _pedal_joints(crank)
    return _leg_vertices(hip, knee, ankle, p.scale) * p.fit[:, None, :]


def _rider(b: _Builder, kind: TwoWheeler, s: np.ndarray, clothing: float, helmet: float, legs: bool) -> None:
    """A rider at nominal size scaled by s: torso leaning to the bars, head, arms to the grips, and
    (legs=True) rigid legs: motorcyclists' feet on the pegs, a non-pedalling cyclist's cranks level."""
    lean = RIDER_LEAN[kind]
    if kind == TwoWheeler.BICYCLE:
        hip = np.array(BIKE["saddle"]) + [0.0, 0.08]
        grip = (BIKE["bar"][0] - 0.02, BIKE_GRIP_Y - 0.02, BIKE["bar"][1])
    else:
        hip = np.array((-0.30, 0.96))  # on the seat, ~0.1 m above it
        grip = (MOTO["bar"][0] - 0.04, MOTO_GRIP_Y - 0.02, MOTO["bar"][1])
    t = min(s[0], s[2])
    axis = np.array([np.sin(lean), np.cos(lean)])
    shoulder = hip + RIDER["torso"] * axis
    neck = hip + (RIDER["torso"] + 0.06) * axis
    hw, hd = RIDER_SIZE["torso"]
    _segments(b, _xyz(hip, 0.0) * s, _xyz(neck, 0.0) * s, hw * s[1], hd * t, Material.CLOTHING, clothing)
    hx, hy, hz = RIDER_SIZE["head"]
    hc = (neck + [0.05, 0.13]) * s[[0, 2]]
    b.box((hc[0] - hx * t, -hy * s[1], hc[1] - hz * s[2]), (hc[0] + hx * t, hy * s[1], hc[1] + hz * s[2]),
          Material.PLASTIC if kind == TwoWheeler.MOTORCYCLE else Material.CLOTHING, helmet)
    sh = np.array([_xyz(shoulder, y) for y in (RIDER["shoulder_y"], -RIDER["shoulder_y"])]) * s
    gr = np.array([(grip[0], grip[1], grip[2]), (grip[0], -grip[1], grip[2])]) * s
    _segments(b, sh, gr, RIDER_SIZE["arm"][0] * s[1], RIDER_SIZE["arm"][1] * t, Material.CLOTHING, clothing,
              ext=(0.03 * t, 0.0))
    if not legs:
        return
    if kind == TwoWheeler.BICYCLE:
        h3, k3, a3 = _pedal_joints(np.zeros(1))
        v = _leg_vertices(h3, k3, a3, s[None])[0]
    else:
        y = np.array([0.22, -0.22])  # knees around the tank
        hips = np.broadcast_to(hip, (1, 2, 2))
        ankle = np.broadcast_to(np.array(MOTO["peg"]) + [0.0, RIDER["ankle_up"]], (1, 2, 2))
        v = _leg_vertices(_xyz(hips, y), _xyz(_knee(hips, ankle, RIDER["thigh"], RIDER["shank"]), y), _xyz(ankle, y),
                          s[None])[0]
    b.add(v, _limb_tris(4), Material.CLOTHING, clothing)


def _bicycle_frame(b: _Builder, s: np.ndarray, r_eff: float, refl: float, mat: Material) -> None:
    J = {k: _xyz(np.array(v), 0.0) * s for k, v in BIKE.items()}
    for k in ("rear_axle", "front_axle"):
        J[k][2] = r_eff
    t = min(s[0], s[2])
    tubes = [("bb", "saddle", 0.018, 0.018), ("seat_cluster", "head_top", 0.015, 0.016),
             ("bb", "head_bottom", 0.02, 0.02), ("bb", "rear_axle", 0.07, 0.012),
             ("seat_cluster", "rear_axle", 0.06, 0.01), ("front_axle", "bar", 0.055, 0.015)]
    _segments(b, [J[a] for a, *_ in tubes], [J[c] for _, c, *_ in tubes], [hw * s[1] for *_, hw, _ in tubes],
              [hd * t for *_, hd in tubes], mat, refl)
    bar = J["bar"]
    _segments(b, [bar * [1, 0, 1] + [0, -BIKE_GRIP_Y * s[1], 0]], [bar * [1, 0, 1] + [0, BIKE_GRIP_Y * s[1], 0]],
              0.013 * t, 0.013 * t, mat, refl)


def _moto_frame(b: _Builder, s: np.ndarray, r_eff: float, refl: float, mat: Material) -> None:
    t = min(s[0], s[2])
    _loft(b, np.array(MOTO_BODY) * s[[0, 2]], -0.2 * s[1], 0.2 * s[1], mat, refl, mat, refl)
    fa = np.array([MOTO["front_axle"][0] * s[0], 0.0, r_eff])
    ra = np.array([MOTO["rear_axle"][0] * s[0], 0.0, r_eff])
    bar = _xyz(np.array(MOTO["bar"]), 0.0) * s
    metal = REFLECTANCE[Material.METAL]
    _segments(b, [fa, _xyz(np.array((-0.1, 0.4)), 0.0) * s], [bar, ra], [0.1 * s[1], 0.08 * s[1]],
              [0.03 * t, 0.03 * t], Material.METAL, metal)  # fork, swing arm
    _segments(b, [bar + [0, -MOTO_GRIP_Y * s[1], 0]], [bar + [0, MOTO_GRIP_Y * s[1], 0]], 0.015 * t, 0.015 * t,
              Material.METAL, metal)
    # Plate on a bracket under the tail (closed: it hangs in the open), retroreflective.
    b.box(np.array((-0.84 * s[0], -0.09 * s[1], 0.62 * s[2])), np.array((-0.80 * s[0], 0.09 * s[1], 0.74 * s[2])),
          _RETRO, R_RETRO)


@cache
def _cycle_nominal_extent(kind: TwoWheeler, rider: bool) -> tuple[float, float, float]:
    """Half length, half width and height of the nominal cycle (with its rider's legs anywhere on the
    crank circle), which the agent's box then scales."""
    b = _Builder()
    one = np.ones(3)
    (_bicycle_frame if kind == TwoWheeler.BICYCLE else _moto_frame)(b, one, _CYCLE_R[kind], 0.3, Material.METAL)
    _cycle_wheels(b, kind, one, _CYCLE_R[kind])
    v = [b.mesh().vertices.astype(np.float64)]
    if rider:
        rb = _Builder()
        _rider(rb, kind, one, 0.3, 0.3, legs=True)
        v.append(rb.mesh().vertices.astype(np.float64))
        if kind == TwoWheeler.BICYCLE:
            hip, knee, ankle = _pedal_joints(np.linspace(0, 2 * np.pi, 24, endpoint=False))
            v.append(_leg_vertices(hip, knee, ankle, np.ones((24, 3))).reshape(-1, 3))
    v = np.concatenate(v)
    return float(np.abs(v[:, 0]).max()), float(np.abs(v[:, 1]).max()), float(v[:, 2].max())


_CYCLE_R = {TwoWheeler.BICYCLE: BIKE_WHEEL[0], TwoWheeler.MOTORCYCLE: 0.31}


def _cycle_wheels(b: _Builder, kind: TwoWheeler, s: np.ndarray, r_eff: float) -> None:
    axles = BIKE if kind == TwoWheeler.BICYCLE else MOTO
    for key in ("rear_axle", "front_axle"):
        x = axles[key][0] * s[0]
        if kind == TwoWheeler.BICYCLE:
            hw = BIKE_WHEEL[2] / 2 * s[1]
            _ring(b, x, r_eff, r_eff, r_eff - BIKE_WHEEL[1] * r_eff / BIKE_WHEEL[0], -hw, hw, 8)
        else:
            _wheel(b, x, r_eff, r_eff, -0.07 * s[1], 0.07 * s[1], WHEEL_SIDES)


def _cycle(look: LookSpec, rng: np.random.Generator) -> AgentTemplate:
    """A bicycle or motorcycle, with its rider unless parked. Built at a nominal size and scaled to the
    box; wheels stay round (the smaller of the x and z scales) and stand on the ground."""
    kind = look.two_wheeler if look.two_wheeler is not None else TwoWheeler.BICYCLE
    rider = look.shape == Shape.CYCLE_WITH_RIDER
    w, l, h = look.wlh
    ex, ey, ez = _cycle_nominal_extent(kind, rider)
    sx, sy = l / 2 / ex, w / 2 / ey
    sz = h / ez if rider else min(h / ez, sx)  # a riderless bike keeps its height: the box top stays empty
    s = np.array([sx, sy, sz])
    r_eff = _CYCLE_R[kind] * min(sx, sz)
    b = _Builder()
    (_bicycle_frame if kind == TwoWheeler.BICYCLE else _moto_frame)(b, s, r_eff, look.paint, look.material)
    _cycle_wheels(b, kind, s, r_eff)
    if not rider:
        return AgentTemplate(b.mesh())
    clothing = float(np.clip(rng.normal(REFLECTANCE[Material.CLOTHING], 0.08), 0.05, 0.8))
    helmet = float(rng.uniform(0.1, 0.6))
    pedal = look.pedalling and kind == TwoWheeler.BICYCLE
    _rider(b, kind, s, clothing, helmet, legs=not pedal)
    if not pedal:
        return AgentTemplate(b.mesh())
    params = PedalParams(s[None], np.array([DEVELOPMENT_M]), np.ones((1, 3)))
    start = b.n_vertices
    b.add(pedal_limbs(params, np.zeros(1))[0], _limb_tris(4), Material.CLOTHING, clothing)
    return AgentTemplate(b.mesh(), rig=RigKind.PEDAL, limb_start=start, pedal=params)


# --- pedestrians ------------------------------------------------------------------------------------------

# Body proportions as fractions of standing height H (Drillis & Contini segment proportions): hip joint
# (greater trochanter) 0.530, thigh 0.245, shank 0.246, ankle 0.039 (0.530 - 0.245 - 0.246), shoulder
# joint ~0.80 (acromion 0.818), shoulder half breadth ~0.12 (biacromial 0.259), hip joints +-0.05,
# shoulder to the middle of the hand ~0.39 (upper arm 0.186 + forearm 0.146 + half the hand 0.054),
# foot 0.152 long with the ankle ~1/4 from the heel.
HIP_Z, THIGH, SHANK, ANKLE_Z = 0.530, 0.245, 0.246, 0.039
SHOULDER_Z, SHOULDER_Y, HIP_Y, ARM = 0.80, 0.12, 0.05, 0.39
FOOT_FWD, FOOT_BACK = 0.11, 0.035
TORSO_Z = (0.49, 0.87)  # hips to the base of the neck
TORSO_HALF = (0.06, 0.095)  # half depth ~0.105 m, half breadth ~0.17 m for 1.76 m
HEAD = (0.01, 0.055, 0.045, 0.865)  # x offset, half depth, half breadth, chin (top = H)
# Limb prisms (half width across, half depth, extension past the first / second joint), of H.
LIMBS = {"thigh": (0.034, 0.040, 0.04, 0.02), "shank": (0.026, 0.030, 0.02, 0.012), "foot": (0.026, 0.018, 0.0, 0.0),
         "arm": (0.022, 0.024, 0.02, 0.0)}
_LIMB_ORDER = ("thigh", "shank", "foot", "thigh", "shank", "foot", "arm", "arm")
_LIMB_DIMS = np.array([LIMBS[name] for name in _LIMB_ORDER])  # (8, 4)
_SIDE, _SIDE_PHASE = np.array([1.0, -1.0]), np.array([0.0, np.pi])  # left, right leg: half a cycle apart
# Gait (normal walking; typical gait-lab values): ~1.9 steps/s at 1.35 m/s, so a stride (two steps) of
# ~1.42 m ~ 0.81 H; step length grows with speed roughly as v^0.65 (~1.7 steps/s at 1.0 m/s, ~2.05 at
# 1.8 m/s). Thigh swing from the step: sin(amp) = step / 2 / leg length, ~+-24 deg at 1.35 m/s. The knee
# is ~5 deg bent in stance and peaks at ~60 deg in early swing, just after the thigh passes the vertical
# (~73 % of the cycle); arms swing opposite to the same-side leg at ~0.8 of the thigh's amplitude with a
# few degrees of abduction.
# A full stride with the feet spans ~1 m, but the class-mean box is 0.73 m long and the limbs must stay
# inside it: the swing is cut to the largest that fits, down to AMP_FLOOR of it, and what still sticks
# out is squeezed along x (WalkParams.fit).
STRIDE_PER_H, STRIDE_REF_SPEED, STRIDE_SPEED_EXP = 0.807, 1.35, 0.65
MAX_HIP_AMP = np.radians(28.0)
KNEE_STANCE, KNEE_SWING, KNEE_LEAD = np.radians(5.0), np.radians(55.0), -0.3  # peak ~0.05 cycle after the thigh passes vertical
ARM_SWING_RATIO, ARM_ABDUCTION = 0.8, np.radians(4.0)
AMP_FLOOR = 0.7
BOX_MARGIN_M = 0.004  # articulated limbs keep this far inside the box


def walk_limbs(p: WalkParams, travelled: np.ndarray, moving: np.ndarray) -> np.ndarray:
    """Limb prisms of n walkers, (n, 64, 3) in their agent frames: thigh, shank, foot of the left then the
    right leg, then the left and right arm. Gait phase = distance walked / stride; walkers that are not
    moving stand (legs straight, arms down)."""
    H = np.asarray(p.height, np.float64)
    n = len(H)
    on = np.asarray(moving, np.float64)[:, None]
    Hc = H[:, None]
    w = (2 * np.pi * np.asarray(travelled, np.float64) / p.stride)[:, None] + _SIDE_PHASE  # (n, 2): left, right
    amp = p.hip_amp[:, None] * on
    th = amp * np.sin(w)
    sh_th = th - on * (KNEE_STANCE + KNEE_SWING * np.maximum(0.0, np.cos(w + KNEE_LEAD)) ** 2)  # the shank's angle
    al = -ARM_SWING_RATIO * amp * np.sin(w)
    # Joints written straight into the segment ends, a / b: (n, 8, 3) in _LIMB_ORDER (legs side-major).
    a, b = np.zeros((n, 8, 3)), np.zeros((n, 8, 3))
    A, B = a[:, :6].reshape(n, 2, 3, 3), b[:, :6].reshape(n, 2, 3, 3)  # (walker, side, limb, xyz) views
    hy, hz = _SIDE * HIP_Y * Hc, HIP_Z * Hc
    kx, kz = THIGH * Hc * np.sin(th), hz - THIGH * Hc * np.cos(th)  # knee
    ax, az = kx + SHANK * Hc * np.sin(sh_th), kz - SHANK * Hc * np.cos(sh_th)  # ankle
    A[..., :, 1] = hy[..., None]
    B[..., :, 1] = hy[..., None]
    A[..., 0, 2] = hz
    B[..., 0, 0], B[..., 0, 2] = kx, kz
    A[..., 1, 0], A[..., 1, 2] = kx, kz
    B[..., 1, 0], B[..., 1, 2] = ax, az
    A[..., 2, 0], A[..., 2, 2] = ax - FOOT_BACK * Hc, az - 0.012 * Hc  # the foot, level, under the ankle
    B[..., 2, 0], B[..., 2, 2] = ax + FOOT_FWD * Hc, az - 0.012 * Hc
    ca = np.cos(ARM_ABDUCTION)
    a[:, 6:, 1], a[:, 6:, 2] = _SIDE * SHOULDER_Y * Hc, SHOULDER_Z * Hc
    b[:, 6:, 0] = ARM * Hc * np.sin(al) * ca
    b[:, 6:, 1] = _SIDE * (SHOULDER_Y * Hc + ARM * Hc * np.sin(ARM_ABDUCTION))
    b[:, 6:, 2] = SHOULDER_Z * Hc - ARM * Hc * np.cos(al) * ca
    d = _LIMB_DIMS[None] * H[:, None, None]
    v = segment_boxes(a, b, d[..., 0], d[..., 1], d[..., 2], d[..., 3]).reshape(n, 64, 3)
    return v * p.fit[:, None, :]


def _walk_bounds(p: WalkParams) -> np.ndarray:
    """Largest |x|, |y| and z of the limbs standing and over a whole gait cycle (sampled), (n, 3)."""
    phases = np.linspace(0.0, 1.0, 17)[:-1]
    k = len(phases) + 1
    n = len(p.height)
    rep = WalkParams(np.repeat(p.height, k), np.repeat(p.stride, k), np.repeat(p.hip_amp, k), np.repeat(p.fit, k, axis=0))
    moving = np.tile(np.r_[np.ones(len(phases), bool), False], n)
    v = walk_limbs(rep, np.tile(np.r_[phases, 0.0], n) * rep.stride, moving).reshape(n, -1, 3)
    return np.stack([np.abs(v[..., 0]).max(1), np.abs(v[..., 1]).max(1), v[..., 2].max(1)], axis=1)


def _pedestrian(look: LookSpec, rng: np.random.Generator) -> AgentTemplate:
    """Torso, head, and limb prisms; a walker's limbs are re-posed per sweep (walk_limbs)."""
    w, l, h = look.wlh
    H = h
    b = _Builder()
    # Rigid parts shrink only if the box is too small for them (boxes are drawn down to 40 % of the mean).
    fx = min(1.0, (l / 2 - BOX_MARGIN_M) / (max(TORSO_HALF[0], HEAD[0] + HEAD[1]) * H))
    fy = min(1.0, (w / 2 - BOX_MARGIN_M) / (TORSO_HALF[1] * H))
    b.box((-TORSO_HALF[0] * H * fx, -TORSO_HALF[1] * H * fy, TORSO_Z[0] * H),
          (TORSO_HALF[0] * H * fx, TORSO_HALF[1] * H * fy, TORSO_Z[1] * H), look.material, look.paint)
    hx, hd, hb, hz = HEAD
    head_refl = float(rng.uniform(0.25, 0.55))  # hair and skin at 905 nm, dark to fair
    b.box(((hx - hd) * H * fx, -hb * H * fy, hz * H), ((hx + hd) * H * fx, hb * H * fy, H), Material.CLOTHING,
          head_refl)
    if look.hi_vis:  # retroreflective vest stripes front and back at chest height
        for s in (1.0, -1.0):
            _decal(b, (s * (TORSO_HALF[0] * H * fx + DECAL_GAP_M), 0.0, 0.72 * H), 0, s, 0.9 * TORSO_HALF[1] * H * fy,
                   0.02 * H, _RETRO, R_RETRO)
    speed = look.walking_speed
    stride = STRIDE_PER_H * H * (max(speed, 0.3) / STRIDE_REF_SPEED) ** STRIDE_SPEED_EXP
    leg = (THIGH + SHANK) * H
    amp0 = min(MAX_HIP_AMP, float(np.arcsin(min(1.0, stride / 4 / leg))))
    p = WalkParams(np.array([H]), np.array([stride]), np.array([amp0]), np.ones((1, 3)))
    half = np.array([l / 2 - BOX_MARGIN_M, w / 2 - BOX_MARGIN_M, h])
    if speed > 0:
        f = np.linspace(1.0, AMP_FLOOR, 7)  # see AMP_FLOOR
        cand = WalkParams(np.full(len(f), H), np.full(len(f), stride), amp0 * f, np.ones((len(f), 3)))
        fits = np.all(_walk_bounds(cand) <= half, axis=1)
        p.hip_amp = np.array([amp0 * (f[int(np.argmax(fits))] if fits.any() else AMP_FLOOR)])
    else:
        p.hip_amp = np.zeros(1)
    bound = _walk_bounds(p)[0]
    # Whatever still sticks out (a very small box even standing) is squeezed into it.
    p.fit = np.minimum(1.0, half / np.maximum(bound, 1e-9))[None]
    start = b.n_vertices
    b.add(walk_limbs(p, np.zeros(1), np.zeros(1, bool))[0], _limb_tris(8), look.material, look.paint)
    if speed > 0:
        return AgentTemplate(b.mesh(), rig=RigKind.WALK, limb_start=start, walk=p)
    return AgentTemplate(b.mesh())


# --- pose tables -------------------------------------------------------------------------------------------

LIMB_TABLE_STEPS = 64  # poses per gait / crank cycle: the lerp stays within ~1 mm of the exact pose


@dataclass
class LimbTable:
    """Limb poses of n articulated agents precomputed over one cycle, interpolated linearly in phase:
    a sweep then costs a gather and a lerp instead of the joint kinematics."""

    poses: np.ndarray  # (n, K, V, 3) limb vertices at phase k / K of the cycle
    rest: np.ndarray  # (n, V, 3) limbs of a walker that is not moving: standing
    period: np.ndarray  # (n,) m travelled per cycle: the stride, or the development of a crank turn
    stand_when_still: bool  # walkers stand still when they stop; a stopped cyclist's cranks just stay put

    @classmethod
    def walkers(cls, p: WalkParams, steps: int = LIMB_TABLE_STEPS) -> LimbTable:
        n = len(p.height)
        rep = WalkParams(np.repeat(p.height, steps), np.repeat(p.stride, steps), np.repeat(p.hip_amp, steps),
                         np.repeat(p.fit, steps, axis=0))
        phase = np.tile(np.arange(steps) / steps, n)
        poses = walk_limbs(rep, phase * rep.stride, np.ones(n * steps, bool)).reshape(n, steps, -1, 3)
        rest = walk_limbs(p, np.zeros(n), np.zeros(n, bool))
        return cls(poses, rest, np.asarray(p.stride, np.float64), True)

    @classmethod
    def pedallers(cls, p: PedalParams, steps: int = LIMB_TABLE_STEPS) -> LimbTable:
        n = len(p.development)
        rep = PedalParams(np.repeat(p.scale, steps, axis=0), np.repeat(p.development, steps), np.repeat(p.fit, steps, axis=0))
        phase = np.tile(np.arange(steps) / steps, n)
        poses = pedal_limbs(rep, phase * rep.development).reshape(n, steps, -1, 3)
        return cls(poses, poses[:, 0], np.asarray(p.development, np.float64), False)

    def pose(self, travelled: np.ndarray, moving: np.ndarray) -> np.ndarray:
        """(n, V, 3) limb vertices after `travelled` metres; `moving` (n,) bool decides walkers' rest pose."""
        n, k = self.poses.shape[:2]
        u = np.asarray(travelled, np.float64) / self.period * k
        u = u - np.floor(u / k) * k  # phase in table steps, [0, k)
        k0 = np.minimum(u.astype(np.int64), k - 1)
        f = (u - k0)[:, None, None]
        rows = np.arange(n)
        out = self.poses[rows, k0] * (1.0 - f) + self.poses[rows, (k0 + 1) % k] * f
        if self.stand_when_still:
            still = ~np.asarray(moving, bool)
            out[still] = self.rest[still]
        return out


# --- street furniture -------------------------------------------------------------------------------------

# Cone: a square rubber base ~4 % of the height, a 10-sided frustum tapering to ~12 % of the base width,
# and a retroreflective collar band at 55-72 % of the height (as on 70-100 cm road cones).
CONE_SIDES = 10


def _cone(look: LookSpec, rng: np.random.Generator) -> AgentTemplate:
    w, l, h = look.wlh
    b = _Builder()
    m = min(w, l)
    b.box((-l / 2 + 0.002, -w / 2 + 0.002, 0.0), (l / 2 - 0.002, w / 2 - 0.002, 0.04 * h), look.material, look.paint)
    r0, r1 = 0.34 * m, 0.06 * m
    rad = lambda z: r0 + (r1 - r0) * (z - 0.035) / (1 - 0.035)
    zs = [0.035, 0.55, 0.72, 1.0]
    _lathe(b, [(z * h, rad(z)) for z in zs], [look.material, _RETRO, look.material], [look.paint, R_RETRO, look.paint],
           CONE_SIDES)
    return AgentTemplate(b.mesh())


def _barrier(look: LookSpec, rng: np.random.Generator) -> AgentTemplate:
    """As agents.PARTS: a block to 85 % of the height and a retroreflective top strip."""
    w, l, h = look.wlh
    b = _Builder()
    b.box((-l / 2, -w / 2, 0.0), (l / 2, w / 2, 0.85 * h), look.material, look.paint)
    b.box((-l / 2, -0.45 * w, 0.85 * h), (l / 2, 0.45 * w, h), _RETRO, R_RETRO)
    return AgentTemplate(b.mesh())


_BUILDERS = {Shape.CAR: _car, Shape.TRUCK: _truck, Shape.BUS: _bus, Shape.TRAILER: _trailer,
             Shape.CONSTRUCTION: _construction, Shape.CYCLE_WITH_RIDER: _cycle, Shape.CYCLE: _cycle,
             Shape.PEDESTRIAN: _pedestrian, Shape.CONE: _cone, Shape.BARRIER: _barrier}


def build_template(look: LookSpec, rng: np.random.Generator) -> AgentTemplate:
    """The agent's mesh template. Rigid templates that would leave the box (only for boxes far from
    their class's size) are scaled into it about the box centre; articulated limbs fit themselves."""
    if look.shape not in _BUILDERS:
        raise ValueError(f"no mesh template for shape {look.shape}")
    w, l, h = (float(x) for x in look.wlh)
    if min(w, l, h) <= 0:
        raise ValueError(f"box size must be positive, got wlh={look.wlh}")
    t = _BUILDERS[look.shape](dataclasses.replace(look, wlh=(w, l, h)), rng)
    end = t.limb_start if t.rig is not None else len(t.mesh.vertices)
    v = t.mesh.vertices[:end].astype(np.float64)
    if len(v):
        ext = np.array([np.abs(v[:, 0]).max(), np.abs(v[:, 1]).max(), v[:, 2].max()])
        f = np.minimum(1.0, np.array([l / 2, w / 2, h]) / np.maximum(ext, 1e-9))
        if np.any(f < 1.0):
            t.mesh.vertices[:end] = (v * f).astype(np.float32)
    return t
