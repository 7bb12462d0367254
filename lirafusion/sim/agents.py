"""Agents: what kinds of objects there are (nuScenes categories, sizes, radar cross sections,
coarse box shapes for radar and visibility, surface meshes for the LiDAR) and how they move (along
paths at constant speed, or standing)."""

from __future__ import annotations

import zlib
from dataclasses import dataclass
from enum import Enum

import numpy as np

# Shape (the silhouette families) lives with the meshes and is used here for the box parts.
from lirafusion.sim.agent_meshes import (
    AgentTemplate,
    LimbTable,
    LookSpec,
    PedalParams,
    RigKind,
    Shape,
    TwoWheeler,
    WalkParams,
    build_template,
)
from lirafusion.sim.materials import REFLECTANCE, Material
from lirafusion.sim.mesh import TriMesh
from lirafusion.sim.raycast import Solids
from lirafusion.sim.roads import Polyline


class Role(Enum):
    """What an agent does; decides its nuScenes attribute at each keyframe."""

    VEHICLE = "vehicle"  # moving / stopped (speed 0 with a driver)
    PARKED = "parked"  # vehicle.parked, cycle.without_rider
    CYCLE = "cycle"  # with rider
    PEDESTRIAN = "pedestrian"
    STATIC_OBJECT = "static"  # cones, barriers: no attribute


@dataclass(frozen=True)
class ClassSpec:
    category: str  # nuScenes category name
    mean_wlh: tuple[float, float, float]
    rel_std: float  # relative spread of each dimension (1 sigma)
    rcs_dbsm: tuple[float, float]  # mean and spread (log-normal in linear units)
    shape: Shape
    material: Material
    n_scatterers: int  # radar scattering centres on the visible surface


# Mean sizes (w, l, h): nuScenes train-set class means as used by mmdetection3d's nuScenes anchors
# (configs/_base_/models/hv_pointpillars_fpn_nus.py, centerpoint nus configs). Spreads: nuScenes
# publishes no per-class spread; ~10 % (vehicles) to ~15 % (people, cycles) matches the spread of
# the size histograms in the nuScenes paper's supplementary figures, read by eye.
# RCS at 77 GHz (dBsm, mean and 1 sigma, docs/design.md §6): cars ~10 (5-20), trucks/buses 20-30,
# two-wheelers -5..+5, pedestrians -10..0 (Yamada et al. 2005, "Radar cross section for pedestrian
# in 76 GHz band"; Bel Kamel et al. 2017 for vehicles), cones and barriers small.
CLASS_SPECS: dict[str, ClassSpec] = {
    "car": ClassSpec("vehicle.car", (1.95, 4.61, 1.72), 0.08, (10.0, 4.0), Shape.CAR, Material.VEHICLE_PAINT, 4),
    "truck": ClassSpec("vehicle.truck", (2.46, 6.74, 2.73), 0.15, (20.0, 4.0), Shape.TRUCK, Material.VEHICLE_PAINT, 6),
    "construction_vehicle": ClassSpec("vehicle.construction", (2.73, 6.38, 3.13), 0.15, (18.0, 4.0), Shape.CONSTRUCTION,
                                      Material.METAL, 5),
    "bus": ClassSpec("vehicle.bus.rigid", (2.94, 11.19, 3.47), 0.08, (22.0, 4.0), Shape.BUS, Material.VEHICLE_PAINT, 6),
    "trailer": ClassSpec("vehicle.trailer", (2.87, 12.01, 3.82), 0.12, (18.0, 4.0), Shape.TRAILER, Material.METAL, 5),
    "barrier": ClassSpec("movable_object.barrier", (2.49, 0.49, 0.98), 0.12, (-3.0, 4.0), Shape.BARRIER,
                         Material.CONCRETE, 2),
    "motorcycle": ClassSpec("vehicle.motorcycle", (0.76, 2.10, 1.44), 0.12, (3.0, 4.0), Shape.CYCLE_WITH_RIDER,
                            Material.VEHICLE_PAINT, 2),
    "bicycle": ClassSpec("vehicle.bicycle", (0.60, 1.68, 1.27), 0.12, (0.0, 4.0), Shape.CYCLE_WITH_RIDER,
                         Material.METAL, 2),
    "pedestrian": ClassSpec("human.pedestrian.adult", (0.66, 0.73, 1.76), 0.10, (-8.0, 3.0), Shape.PEDESTRIAN,
                            Material.CLOTHING, 1),
    "traffic_cone": ClassSpec("movable_object.trafficcone", (0.40, 0.40, 1.06), 0.15, (-15.0, 3.0), Shape.CONE,
                              Material.PLASTIC, 1),
}
# Children and construction workers are pedestrians too (other nuScenes sub-categories).
CHILD_CATEGORY = "human.pedestrian.child"
CHILD_SCALE = 0.72  # a ~1.27 m child against the 1.76 m adult mean
WORKER_CATEGORY = "human.pedestrian.construction_worker"

# Parts as fractions of the annotated box: (x0, x1) along the heading, (y0, y1) across, (z0, z1) up,
# each in [-0.5, 0.5] x [-0.5, 0.5] x [0, 1], and a material. Coarse silhouettes read off vehicle
# side views: a car's body and glasshouse with the road visible beneath it between the wheels.
_W = Material.TIRE
PARTS: dict[Shape, list[tuple[tuple[float, float], tuple[float, float], tuple[float, float], Material | None]]] = {
    Shape.CAR: [((-0.5, 0.5), (-0.5, 0.5), (0.18, 0.58), None), ((-0.28, 0.2), (-0.45, 0.45), (0.58, 1.0), Material.GLASS),
                ((0.22, 0.42), (-0.48, 0.48), (0.0, 0.18), _W), ((-0.4, -0.2), (-0.48, 0.48), (0.0, 0.18), _W)],
    Shape.TRUCK: [((0.22, 0.5), (-0.5, 0.5), (0.15, 0.8), None), ((-0.5, 0.2), (-0.5, 0.5), (0.2, 1.0), None),
                  ((0.3, 0.45), (-0.48, 0.48), (0.0, 0.15), _W), ((-0.42, -0.25), (-0.48, 0.48), (0.0, 0.2), _W)],
    Shape.BUS: [((-0.5, 0.5), (-0.5, 0.5), (0.1, 1.0), None), ((0.25, 0.37), (-0.48, 0.48), (0.0, 0.1), _W),
                ((-0.35, -0.23), (-0.48, 0.48), (0.0, 0.1), _W)],
    Shape.TRAILER: [((-0.5, 0.5), (-0.5, 0.5), (0.3, 1.0), None), ((-0.45, -0.25), (-0.48, 0.48), (0.0, 0.3), _W)],
    Shape.CONSTRUCTION: [((-0.5, 0.1), (-0.5, 0.5), (0.12, 0.6), None), ((-0.15, 0.25), (-0.4, 0.4), (0.6, 1.0), Material.GLASS),
                         ((0.25, 0.5), (-0.45, 0.45), (0.05, 0.45), None), ((-0.45, 0.1), (-0.5, 0.5), (0.0, 0.12), _W)],
    Shape.CYCLE_WITH_RIDER: [((-0.5, 0.5), (-0.2, 0.2), (0.0, 0.55), None), ((-0.3, 0.1), (-0.5, 0.5), (0.5, 1.0), Material.CLOTHING)],
    Shape.CYCLE: [((-0.5, 0.5), (-0.2, 0.2), (0.0, 0.8), None)],
    Shape.PEDESTRIAN: [((-0.25, 0.25), (-0.35, 0.35), (0.0, 0.48), None), ((-0.4, 0.4), (-0.5, 0.5), (0.48, 0.86), None),
                       ((-0.2, 0.2), (-0.18, 0.18), (0.86, 1.0), None)],
    Shape.CONE: [((-0.5, 0.5), (-0.5, 0.5), (0.0, 0.05), None), ((-0.25, 0.25), (-0.25, 0.25), (0.05, 0.55), None),
                 ((-0.18, 0.18), (-0.18, 0.18), (0.55, 0.7), Material.RETROREFLECTOR),
                 ((-0.12, 0.12), (-0.12, 0.12), (0.7, 1.0), None)],
    Shape.BARRIER: [((-0.5, 0.5), (-0.5, 0.5), (0.0, 0.85), None), ((-0.5, 0.5), (-0.45, 0.45), (0.85, 1.0), Material.RETROREFLECTOR)],
}

# Vehicle paint at 905 nm ranges from black (~0.05) to white (~0.8); a log-normal around 0.25 gives
# the mix of dark, grey/silver and white cars on the road.
PAINT_LOG_MEAN, PAINT_LOG_STD = np.log(0.25), 0.7
PAINT_RANGE = (0.03, 0.85)
# Path bank stride (m): larger than any path, so banked arc lengths of different paths never overlap.
_BANK_STRIDE = 1e6
# Below this speed a vehicle or person counts as standing still (nuScenes attributes, m/s).
MOVING_SPEED_MPS = 0.3


@dataclass
class SpeedProfile:
    """Distance travelled along a path over time, sampled densely from t = 0."""

    t: np.ndarray  # (K,) s, ascending from 0
    s: np.ndarray  # (K,) m, s[0] = 0
    v: np.ndarray  # (K,) m/s

    PROFILE_DT = 0.01  # s; fine enough that interpolated speeds are smooth at 20 Hz

    @classmethod
    def from_speeds(cls, t: np.ndarray, v: np.ndarray) -> "SpeedProfile":
        v = np.maximum(np.asarray(v, np.float64), 0.0)
        s = np.concatenate([[0.0], np.cumsum(0.5 * (v[1:] + v[:-1]) * np.diff(t))])
        return cls(np.asarray(t, np.float64), s, v)

    @classmethod
    def cruise(cls, speed: float, duration: float) -> "SpeedProfile":
        t = np.arange(0.0, duration + 1.0, cls.PROFILE_DT)
        return cls.from_speeds(t, np.full_like(t, speed))

    @classmethod
    def stop_within(cls, v0: float, distance: float, duration: float) -> "SpeedProfile":
        """Brake at constant deceleration from v0 to stand still after `distance` metres."""
        t = np.arange(0.0, duration + 1.0, cls.PROFILE_DT)
        decel = v0**2 / (2 * max(distance, 1e-3))
        return cls.from_speeds(t, v0 - decel * t)

    @classmethod
    def start_after(cls, t_go: float, accel: float, v_max: float, duration: float) -> "SpeedProfile":
        """Stand until t_go, then accelerate to v_max."""
        t = np.arange(0.0, duration + 1.0, cls.PROFILE_DT)
        return cls.from_speeds(t, np.clip(accel * (t - t_go), 0.0, v_max))

    def at(self, t: float | np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        return np.interp(t, self.t, self.s), np.interp(t, self.t, self.v)

    @property
    def distance(self) -> float:
        return float(self.s[-1])


@dataclass
class Agent:
    track_id: int
    cls: str  # detection class name (CLASS_SPECS key)
    category: str  # nuScenes category
    wlh: np.ndarray  # (3,)
    role: Role
    path: Polyline | None  # None: stands at `pose`
    s0: float  # arc length on the path at t = 0
    speed: float  # m/s along the path (0: stopped / standing)
    pose: tuple[float, float, float] | None = None  # x, y, yaw of a path-less agent
    z_base: float = 0.0  # ground height under it (sidewalks are a kerb higher)
    reflectance: float = 0.3
    rcs_dbsm: float = 0.0
    leave_at_end: bool = True  # vanish when the path ends (traffic leaving the world), else stop there
    profile: SpeedProfile | None = None  # s(t) = s0 + profile.s(t) instead of s0 + speed * t


@dataclass
class AgentStates:
    """All agents at one instant, world frame. Inactive agents are not in the world at that time."""

    active: np.ndarray  # (N,) bool
    xy: np.ndarray  # (N, 2)
    yaw: np.ndarray  # (N,)
    velocity: np.ndarray  # (N, 2)
    z_base: np.ndarray  # (N,)
    wlh: np.ndarray  # (N, 3)
    travelled: np.ndarray | None = None  # (N,) m moved along the path since t = 0 (gait phase); None: all 0

    @property
    def center(self) -> np.ndarray:
        return np.concatenate([self.xy, (self.z_base + self.wlh[:, 2] / 2)[:, None]], axis=1)

    @property
    def speed(self) -> np.ndarray:
        return np.hypot(self.velocity[:, 0], self.velocity[:, 1])


class AgentSet:
    """The agents of a scene with their precomputed part layouts, evaluated at any time t."""

    def __init__(self, agents: list[Agent]):
        self.agents = agents
        n = len(agents)
        self.wlh = np.array([a.wlh for a in agents], np.float64).reshape(n, 3)
        self.z_base = np.array([a.z_base for a in agents], np.float64)
        self.rcs_dbsm = np.array([a.rcs_dbsm for a in agents], np.float64)
        self.n_scatterers = np.array([CLASS_SPECS[a.cls].n_scatterers for a in agents], np.int64)
        self._s0 = np.array([a.s0 for a in agents], np.float64)
        self._speed = np.array([a.speed for a in agents], np.float64)
        self._leave = np.array([a.leave_at_end for a in agents], bool)
        self._fixed = np.array([a.pose if a.pose is not None else (0.0, 0.0, 0.0) for a in agents], np.float64).reshape(n, 3)
        self.doppler_role = np.array([a.role.value for a in agents])
        self.is_vehicle = np.array([a.role == Role.VEHICLE for a in agents], bool)
        self._bank_paths(agents)
        self._build_parts()
        self._build_meshes()

    def _bank_paths(self, agents: list[Agent]) -> None:
        """Concatenate all paths into one bank so a single np.interp moves every agent: path k's arc
        lengths are shifted by k * _BANK_STRIDE, and queries are clipped to their own path."""
        paths: list[Polyline] = []
        index: dict[int, int] = {}
        of = np.full(len(agents), -1, np.int64)
        for i, a in enumerate(agents):
            if a.path is not None:
                if id(a.path) not in index:
                    index[id(a.path)] = len(paths)
                    paths.append(a.path)
                of[i] = index[id(a.path)]
        self._on_path = np.flatnonzero(of >= 0)
        self._path_k = of[self._on_path]
        if paths:
            self._bank_s = np.concatenate([p.s + k * _BANK_STRIDE for k, p in enumerate(paths)])
            self._bank_x = np.concatenate([p.xy[:, 0] for p in paths])
            self._bank_y = np.concatenate([p.xy[:, 1] for p in paths])
            self._bank_h = np.concatenate([p.heading_at_vertex for p in paths])
            self._path_len = np.array([p.length for p in paths])[self._path_k]
        # Agents sharing a speed profile (a platoon) are evaluated once per profile.
        profs: list[SpeedProfile] = []
        pidx: dict[int, int] = {}
        self._prof_of = np.full(len(agents), -1, np.int64)
        for i, a in enumerate(agents):
            if a.profile is not None:
                if id(a.profile) not in pidx:
                    pidx[id(a.profile)] = len(profs)
                    profs.append(a.profile)
                self._prof_of[i] = pidx[id(a.profile)]
        self._profiles = profs

    def __len__(self) -> int:
        return len(self.agents)

    def _build_parts(self) -> None:
        rows = []
        for i, a in enumerate(self.agents):
            spec = CLASS_SPECS[a.cls]
            shape = spec.shape
            if a.role == Role.PARKED and shape == Shape.CYCLE_WITH_RIDER:
                shape = Shape.CYCLE  # no rider on a parked cycle
            for (x0, x1), (y0, y1), (z0, z1), mat in PARTS[shape]:
                m = spec.material if mat is None else mat
                refl = a.reflectance if mat is None else REFLECTANCE[m]
                rows.append((i, (x0 + x1) / 2, (y0 + y1) / 2, (z0 + z1) / 2, (x1 - x0) / 2, (y1 - y0) / 2, (z1 - z0) / 2,
                             refl, int(m)))
        a = np.array(rows, np.float64).reshape(-1, 9)
        self._part_agent = a[:, 0].astype(np.int64)
        self._part_frac = a[:, 1:7]
        self._part_refl = a[:, 7].astype(np.float32)
        self._part_mat = a[:, 8].astype(np.int16)

    def states(self, t: float) -> AgentStates:
        return self.states_at(np.array([t], np.float64))[0]

    def states_at(self, ts: np.ndarray) -> list[AgentStates]:
        """`states` at each of the times ts (M,) in one pass: every quantity is elementwise over (time, agent)
        (np.interp included), so each time's states have the bits `states` gives alone."""
        ts = np.asarray(ts, np.float64)
        m, n = len(ts), len(self.agents)
        xy = np.repeat(self._fixed[None, :, :2], m, axis=0)
        yaw = np.repeat(self._fixed[None, :, 2], m, axis=0)
        vel = np.zeros((m, n, 2))
        active = np.ones((m, n), bool)
        travelled = self._speed[None] * ts[:, None]
        speed = np.repeat(self._speed[None], m, axis=0)
        for k, prof in enumerate(self._profiles):
            sel = self._prof_of == k
            s_k, v_k = prof.at(ts)
            travelled[:, sel], speed[:, sel] = s_k[:, None], v_k[:, None]
        idx = self._on_path
        if len(idx):
            s = self._s0[idx] + travelled[:, idx]
            inside = (s >= 0.0) & (s <= self._path_len)
            q = np.clip(s, 0.0, self._path_len) + self._path_k * _BANK_STRIDE
            head = np.interp(q, self._bank_s, self._bank_h)
            xy[:, idx, 0] = np.interp(q, self._bank_s, self._bank_x)
            xy[:, idx, 1] = np.interp(q, self._bank_s, self._bank_y)
            yaw[:, idx] = head
            v = np.where(inside, speed[:, idx], 0.0)
            vel[:, idx, 0] = v * np.cos(head)
            vel[:, idx, 1] = v * np.sin(head)
            active[:, idx] = inside | ~self._leave[idx]
        return [AgentStates(active[i], xy[i], yaw[i], vel[i], self.z_base.copy(), self.wlh.copy(), travelled[i])
                for i in range(m)]

    def solids(self, st: AgentStates) -> Solids:
        """The agents' parts as world solids (inactive agents left out)."""
        keep = st.active[self._part_agent]
        ag = self._part_agent[keep]
        f = self._part_frac[keep]
        lwh = st.wlh[ag][:, [1, 0, 2]]
        yaw = st.yaw[ag]
        c, s = np.cos(yaw), np.sin(yaw)
        lx, ly = f[:, 0] * lwh[:, 0], f[:, 1] * lwh[:, 1]
        center = np.stack([st.xy[ag, 0] + c * lx - s * ly, st.xy[ag, 1] + s * lx + c * ly,
                           st.z_base[ag] + f[:, 2] * lwh[:, 2]], axis=1)
        half = f[:, 3:6] * lwh
        return Solids(center, half, yaw, self._part_refl[keep], self._part_mat[keep], ag.astype(np.int32))

    def _look(self, a: Agent) -> LookSpec:
        spec = CLASS_SPECS[a.cls]
        shape = spec.shape
        if a.role == Role.PARKED and shape == Shape.CYCLE_WITH_RIDER:
            shape = Shape.CYCLE
        moves = a.path is not None and (a.speed > 0 or a.profile is not None)
        cruise = a.speed if a.profile is None else float(np.max(a.profile.v, initial=0.0))
        return LookSpec(shape, tuple(float(x) for x in a.wlh), float(a.reflectance), spec.material,
                        two_wheeler=_TWO_WHEELERS.get(a.cls),
                        walking_speed=cruise if shape == Shape.PEDESTRIAN and moves else 0.0,
                        pedalling=shape == Shape.CYCLE_WITH_RIDER and moves, hi_vis=a.category == WORKER_CATEGORY)

    def _build_meshes(self) -> None:
        """One template per agent (docs/design.md §6), concatenated so `meshes` poses all rigid vertices
        in one shot; walkers' and pedallers' limb vertices are re-posed per call."""
        temps = [build_template(self._look(a), template_rng(a)) for a in self.agents]
        self.templates: list[AgentTemplate] = temps
        n = len(temps)
        nv = np.array([len(t.mesh.vertices) for t in temps], np.int64)
        nt = np.array([len(t.mesh) for t in temps], np.int64)
        self._vert_off = np.concatenate([[0], np.cumsum(nv)])
        self._nv = nv
        self._vert_agent = np.repeat(np.arange(n), nv)
        self._tri_agent = np.repeat(np.arange(n, dtype=np.int32), nt)
        if n:
            self._local = np.concatenate([t.mesh.vertices.astype(np.float64) for t in temps])
            self._tris = np.concatenate([t.mesh.triangles + o for t, o in zip(temps, self._vert_off)]).astype(np.int32)
            self._tri_mat = np.concatenate([t.mesh.material for t in temps])
            self._tri_refl = np.concatenate([t.mesh.reflectance for t in temps])
        else:
            self._local, self._tris = np.zeros((0, 3)), np.zeros((0, 3), np.int32)
            self._tri_mat, self._tri_refl = np.zeros(0, np.int16), np.zeros(0, np.float32)
        self._selections: dict[bytes, tuple] = {}  # active mask -> what `meshes` keeps (see _selection)
        # Articulated agents per kind: their indices, their limb vertices' slots, their pose table.
        self._rigs: list[tuple[RigKind, np.ndarray, np.ndarray, LimbTable]] = []
        for kind in RigKind:
            idx = np.array([i for i, t in enumerate(temps) if t.rig == kind], np.int64)
            if not len(idx):
                continue
            slots = np.stack([self._vert_off[i] + np.arange(temps[i].limb_start, nv[i]) for i in idx])
            table = (LimbTable.walkers(WalkParams.stack([temps[i].walk for i in idx])) if kind == RigKind.WALK
                     else LimbTable.pedallers(PedalParams.stack([temps[i].pedal for i in idx])))
            self._rigs.append((kind, idx, slots, table))

    def meshes(self, st: AgentStates) -> TriMesh:
        """The active agents' surfaces in the world frame (owner = agent index), posed at st.xy, st.yaw,
        st.z_base; walkers' and pedallers' limbs at the gait phase of st.travelled."""
        n = len(self.agents)
        if n == 0:
            return TriMesh.empty()
        local = self._local
        travelled = st.travelled if st.travelled is not None else np.zeros(n)
        for _, idx, slots, table in self._rigs:
            # Only limb slots change, so the rigid vertices stay as built.
            local[slots] = table.pose(travelled[idx], st.speed[idx] > MOVING_SPEED_MPS)
        vidx, ag, tris, mat, refl, owner, blocks = self._selection(st.active)
        loc = local if vidx is None else local.take(vidx, axis=0)  # take: several times faster than [] here
        # One rotation and shift for every vertex: each vertex carries its agent's cos, sin and position.
        cv, sv = np.cos(st.yaw).take(ag), np.sin(st.yaw).take(ag)
        x, y = loc[:, 0], loc[:, 1]
        v = np.empty((len(loc), 3), np.float32)
        v[:, 0] = cv * x - sv * y + st.xy[:, 0].take(ag)
        v[:, 1] = sv * x + cv * y + st.xy[:, 1].take(ag)
        v[:, 2] = loc[:, 2] + st.z_base.take(ag)
        return TriMesh(v, tris, mat, refl, owner, vertex_blocks=blocks)

    def _selection(self, active: np.ndarray) -> tuple:
        """The active agents' vertex indices (None: all), their vertices' agents, re-indexed triangles,
        materials, reflectances, owners and vertex blocks. The active set changes only when an agent enters or leaves,
        so the last few are kept (read-only: meshes share them)."""
        key = np.asarray(active, bool).tobytes()
        hit = self._selections.get(key)
        if hit is not None:
            return hit
        # The active agents' vertex blocks for TriMesh.vertex_blocks (agents without vertices have none).
        owners = np.flatnonzero(active & (self._nv > 0))
        nv = self._nv[owners]
        blocks = (owners.astype(np.int32), np.cumsum(nv) - nv, np.repeat(np.arange(len(owners)), nv))
        if active.all():
            sel = (None, self._vert_agent, self._tris, self._tri_mat, self._tri_refl, self._tri_agent)
        else:
            # Inactive agents' vertex blocks go; later blocks shift down by what went before them.
            keep_t = np.flatnonzero(active[self._tri_agent])
            new_off = np.concatenate([[0], np.cumsum(np.where(active, self._nv, 0))])
            shift = (self._vert_off[:-1] - new_off[:-1]).astype(np.int32)
            ta = self._tri_agent[keep_t]
            vidx = np.flatnonzero(active[self._vert_agent])
            sel = (vidx, self._vert_agent[vidx], self._tris[keep_t] - shift[ta][:, None], self._tri_mat[keep_t],
                   self._tri_refl[keep_t], ta)
        sel = sel + (blocks,)
        for a in sel[:-1] + blocks:
            if a is not None:
                a.flags.writeable = False
        if len(self._selections) >= 8:
            self._selections.clear()
        self._selections[key] = sel
        return sel

    def attribute(self, i: int, speed: float) -> str | None:
        a = self.agents[i]
        moving = speed > MOVING_SPEED_MPS
        if a.role == Role.PEDESTRIAN:
            return "pedestrian.moving" if moving else "pedestrian.standing"
        if a.role == Role.CYCLE:
            return "cycle.with_rider"
        if a.role == Role.PARKED:
            return "cycle.without_rider" if a.cls in ("bicycle", "motorcycle") else "vehicle.parked"
        if a.role == Role.VEHICLE:
            if a.cls in ("bicycle", "motorcycle"):
                return "cycle.with_rider"
            return "vehicle.moving" if moving else "vehicle.stopped"
        return None


def draw_size(spec: ClassSpec, rng: np.random.Generator, scale: float = 1.0) -> np.ndarray:
    """A size (w, l, h) around the class mean, never below 40 % of it."""
    mean = np.array(spec.mean_wlh) * scale
    return np.maximum(mean * (1.0 + spec.rel_std * rng.standard_normal(3)), 0.4 * mean)


def draw_paint(rng: np.random.Generator) -> float:
    return float(np.clip(np.exp(rng.normal(PAINT_LOG_MEAN, PAINT_LOG_STD)), *PAINT_RANGE))


_TWO_WHEELERS = {"bicycle": TwoWheeler.BICYCLE, "motorcycle": TwoWheeler.MOTORCYCLE}


def template_rng(a: Agent) -> np.random.Generator:
    """The generator an agent's mesh template is drawn from (body type, proportions): seeded by its track
    id, class and box (mm), so a scene's meshes are the same every time it is built from the same seed,
    and the same track id in another scene (another box) does not get the same car."""
    box_mm = [round(float(x) * 1000) & 0xFFFFFFFF for x in a.wlh]
    return np.random.default_rng([int(a.track_id) & 0xFFFFFFFF, zlib.crc32(a.cls.encode()), *box_mm])
