"""LIDAR_TOP: a spinning 32-beam sensor like nuScenes' Velodyne HDL-32E.

One sweep is a 32 x 1084 grid of rays. The simulator casts it against triangle meshes
(`Lidar.sweep_rolling`, Embree through mesh_cast.py) as the sensor records it: each column fires at
its own time within the 50 ms rotation from the sensor's pose at that time, moving agents are where
they are when the beam passes them, and the points are expressed in the sensor frame at the sweep's
timestamp, the end of the rotation (ego-motion compensated, object motion not: docs/design.md §6
"Motion as the sensors record it"). `Lidar.sweep` casts one instant against upright boxes
(raycast.py), the reference the tests compare with. A ray returns when the power from the surface it
hits clears the detector threshold:

    P ~ rho * cos(theta)^k * exp(-2 alpha r) / r^2

rho the surface's diffuse reflectance at 905 nm (wet surfaces darker), theta the incidence angle,
alpha rain's extinction (weather.py), r the range. Intensity is Velodyne's calibrated reflectivity:
0..100 for diffuse surfaces (100 rho cos^k exp(-2 alpha r)), 101..255 for retroreflectors.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from lirafusion.data.schema import LIDAR_FILE
from lirafusion.sim.materials import Material, REFLECTANCE_TABLE, WET_FACTOR_TABLE
from lirafusion.sim.mesh import TriMesh
from lirafusion.sim.mesh_cast import OWNER_GROUND, OWNER_NONE, MeshCaster, SurfaceHits
from lirafusion.sim.raycast import STATIC_OWNER, HIT_GROUND, HIT_NONE, HIT_SELF, RayGrid, RayHits, Solids, cast_grid
from lirafusion.sim.weather import (
    SPURIOUS_RETURN_MEAN_RANGE_M,
    SPURIOUS_RETURN_MIN_RANGE_M,
    WeatherState,
    lidar_extinction_per_m,
    spurious_return_fraction,
)
from lirafusion.sim.world import GroundMap

# Velodyne HDL-32E user manual: 32 lasers from -30.67 to +10.67 deg (1.33 deg apart), 360 deg,
# valid range up to 100 m, +-2 cm typical accuracy. nuScenes spins it at 20 Hz and records 1084
# firings per laser per sweep (the real fixture sweep has exactly 32 x 1084 points).
HDL32E_ELEVATION_MIN_DEG = -30.67
HDL32E_ELEVATION_MAX_DEG = 10.67
HDL32E_LASERS = 32
NUSCENES_AZIMUTH_STEPS = 1084
HDL32E_MAX_RANGE_M = 100.0
# Returns closer than this come from the sensor's own housing (the manual's minimum is 5 cm;
# nuScenes sweeps keep ego-roof returns from ~0.3 m).
HDL32E_MIN_RANGE_M = 0.3
# The manual's "+-2 cm typical accuracy" bounds bias and noise together; the firing-to-firing noise is
# smaller: along a scan line, the real fixture sweep's ranges on the ground and on façades jitter by
# 0.4-0.5 cm (assets/sim_look, `python -m lirafusion.sim.look`; with 2 cm here the simulated jitter was
# 1.8 cm). One sigma of 0.5 cm.
HDL32E_RANGE_NOISE_M = 0.005
NUSCENES_LIDAR_HZ = 20.0
SWEEP_DURATION_S = 1.0 / NUSCENES_LIDAR_HZ
# The HDL-32E spins clockwise seen from above (its manual); a nuScenes sweep's timestamp is the end
# of its rotation (nuscenes-devkit issue 160, the maintainers' answer). Where a rotation starts is not
# published; here it starts and ends looking straight back from the car, where nothing is annotated
# that the cut could split into two halves 50 ms apart ahead of the car.
ROTATION_START_EGO_AZIMUTH_RAD = np.pi

# Detector threshold: a 10 %-reflective surface at normal incidence is detected half the time at
# the manual's 100 m maximum range. The threshold is soft: return energy fluctuates (speckle,
# sub-beam structure) by ~1.5 dB (one sigma) from firing to firing.
THRESHOLD_REFLECTANCE = 0.10
THRESHOLD_RANGE_M = 100.0
DETECTION_SPREAD_DB = 1.5
# Rough surfaces (asphalt, concrete, paint) backscatter more than a Lambertian surface at grazing
# incidence; cos^0.5 keeps ground intensity nearly flat with range, as in the real fixture sweep
# (ground intensity median ~12 at 8 m and at 25 m).
BACKSCATTER_COS_EXPONENT = 0.5
# Random missing returns on good surfaces (beam interference, absorbing patches): real sweeps show
# scattered holes of this order on walls and cars.
DROPOUT_FRACTION = 0.005
# Foliage is porous: a beam entering a crown returns from leaves some way in, so trees look like
# scattered blobs, not walls. Depth inside ~ exponential with this mean, capped at the crown's depth.
FOLIAGE_MEAN_DEPTH_M = 0.8
FOLIAGE_MAX_DEPTH_M = 2.5
# Rays cast into the agents' scene (Lidar._rays_reaching): cylinders are widened by these margins, far
# more than float32 rounding in Embree and here (~1e-5 m at these coordinates).
REACH_MARGIN_M = 0.05
REACH_MARGIN_RAD = 1e-3
REACH_MARGIN_SLOPE = 1e-3
# Rays the car's body stops are not cast into the static scene when no static triangle lies within their
# body distance plus this margin (sweep_rolling): far above float32 rounding of the origins and of Embree's
# distances at these coordinates (~1e-4 m).
SELF_CLEAR_MARGIN_M = 1e-3
INTENSITY_NOISE = 1.5  # reflectivity counts, one sigma; the sensor reports integers
RETRO_INTENSITY_MIN = 101.0

# Hit codes in LidarSweep.source beyond solid indices (Lidar.sweep) or agent indices (sweep_rolling).
SOURCE_GROUND = -1
SOURCE_SELF = -2  # the ego vehicle's own body
SOURCE_RAIN = -3
SOURCE_STATIC = -4  # sweep_rolling: static structure (Lidar.sweep gives its solid index instead)


@dataclass(frozen=True)
class LidarSpec:
    elevation_min_deg: float = HDL32E_ELEVATION_MIN_DEG
    elevation_max_deg: float = HDL32E_ELEVATION_MAX_DEG
    lasers: int = HDL32E_LASERS
    azimuth_steps: int = NUSCENES_AZIMUTH_STEPS
    max_range_m: float = HDL32E_MAX_RANGE_M
    min_range_m: float = HDL32E_MIN_RANGE_M
    range_noise_m: float = HDL32E_RANGE_NOISE_M
    dropout: float = DROPOUT_FRACTION

    def grid(self) -> RayGrid:
        el = np.radians(np.linspace(self.elevation_min_deg, self.elevation_max_deg, self.lasers))
        return RayGrid(el, self.azimuth_steps)


@dataclass
class LidarSweep:
    """One sweep's returns in the sensor frame, and where each came from."""

    points: np.ndarray  # (N, 5) float32 LIDAR_FILE columns
    source: np.ndarray  # (N,) int32: solid (Lidar.sweep) or agent (sweep_rolling) index, or a SOURCE_ code
    true_range: np.ndarray  # (N,) float32 noise-free range (for tests)
    material: np.ndarray | None = None  # (N,) int16 Material of the surface (-1 for rain)
    time: np.ndarray | None = None  # (N,) float32 s, firing time relative to the sweep's timestamp (<= 0)
    n_rays: int = 0
    info: dict = field(default_factory=dict)


class Lidar:
    def __init__(self, spec: LidarSpec = LidarSpec()):
        self.spec = spec
        self.grid = spec.grid()
        self.dirs = self.grid.directions()
        self.ring = np.tile(np.arange(self.grid.n_rows, dtype=np.float32), self.grid.n_cols)  # rays in firing order
        self.p_threshold = THRESHOLD_REFLECTANCE / THRESHOLD_RANGE_M**2
        self.self_hits: RayHits | None = None
        self.self_first_row = 0
        self.self_reflectance = 0.0
        self._tilt: tuple[np.ndarray, np.ndarray, float] | None = None  # Lidar._column_geometry's cache
        self._self_live_t: np.ndarray | None = None  # the body's distance per cast ray (rows from r0), inf: none
        self._self_live = np.zeros(0, np.int64)  # the cast rays the body stops

    def mount_on(self, body: Solids, sensor_to_vehicle: np.ndarray, reflectance: float) -> None:
        """Fix the sensor on a vehicle whose body (solids in the vehicle frame) some rays always hit.

        The body does not move in the sensor frame, so it is cast once; rows blocked by it all round
        are then skipped for the world's solids.
        """
        hits = cast_grid(sensor_to_vehicle[:3, 3], sensor_to_vehicle[:3, :3], self.grid, self.dirs, body,
                         self.spec.max_range_m, ground_z=-1e9)
        hit = hits.solid >= 0
        hits.solid[hit] = HIT_SELF
        self.self_hits = hits
        blocked_rows = hit.reshape(self.grid.n_cols, self.grid.n_rows).all(axis=0)
        self.self_first_row = int(np.argmin(blocked_rows)) if not blocked_rows.all() else self.grid.n_rows
        self.self_reflectance = float(reflectance)
        live_t = hits.t.reshape(self.grid.n_cols, self.grid.n_rows)[:, self.self_first_row:].reshape(-1)
        self._self_live_t = np.ascontiguousarray(live_t, np.float32)
        self._self_live = np.flatnonzero(np.isfinite(self._self_live_t))

    def cast(self, sensor_to_world: np.ndarray, solids: Solids) -> RayHits:
        return cast_grid(sensor_to_world[:3, 3], sensor_to_world[:3, :3], self.grid, self.dirs, solids,
                         self.spec.max_range_m, first_row=self.self_first_row, prior=self.self_hits)

    def sweep(self, sensor_to_world: np.ndarray, solids: Solids, ground: GroundMap, weather: WeatherState,
              rng: np.random.Generator) -> LidarSweep:
        """One instantaneous sweep against upright boxes (the reference path)."""
        hits = self.cast(sensor_to_world, solids)
        surf = self._box_surfaces(hits, sensor_to_world, solids, ground)
        return self.returns(surf, None, self.dirs, weather, rng)

    def _box_surfaces(self, hits: RayHits, sensor_to_world: np.ndarray, solids: Solids, ground: GroundMap) -> SurfaceHits:
        n = len(hits.t)
        material = np.full(n, Material.VEHICLE_PAINT, np.int16)
        refl = np.full(n, self.self_reflectance, np.float32)
        on_ground = hits.solid == HIT_GROUND
        if on_ground.any():
            xyz_w = sensor_to_world[:3, 3][None] + hits.t[on_ground, None] * (self.dirs[on_ground] @ sensor_to_world[:3, :3].T)
            gm = ground.lookup(xyz_w[:, :2]).astype(np.int16)
            material[on_ground] = gm
            refl[on_ground] = REFLECTANCE_TABLE[gm]
        on_solid = hits.solid >= 0
        material[on_solid] = solids.material[hits.solid[on_solid]]
        refl[on_solid] = solids.reflectance[hits.solid[on_solid]]
        owner = np.where(on_ground, SOURCE_GROUND, np.where(hits.solid == HIT_SELF, SOURCE_SELF, hits.solid)).astype(np.int32)
        owner[hits.solid == HIT_NONE] = OWNER_NONE
        return SurfaceHits(hits.t, material, refl, hits.cos_incidence, owner)

    # --- the rolling-shutter mesh path ------------------------------------------------------------

    def column_times(self, sensor_to_ego: np.ndarray) -> np.ndarray:
        """(n_cols,) firing time of each azimuth column relative to the sweep's timestamp, in (-T, 0]."""
        rear = sensor_to_ego[:3, :3].T @ np.array([np.cos(ROTATION_START_EGO_AZIMUTH_RAD),
                                                    np.sin(ROTATION_START_EGO_AZIMUTH_RAD), 0.0])
        az_start = np.arctan2(rear[1], rear[0])
        az = 2 * np.pi * np.arange(self.grid.n_cols) / self.grid.n_cols
        frac = ((az_start - az) % (2 * np.pi)) / (2 * np.pi)  # clockwise: azimuth decreases with time
        return (frac - 1.0) * SWEEP_DURATION_S

    def azimuth_times(self, sensor_to_world_end: np.ndarray, sensor_to_ego: np.ndarray, xy_world: np.ndarray) -> np.ndarray:
        """(N,) time (relative to the sweep's timestamp) at which the beam passes world points xy."""
        rear = sensor_to_ego[:3, :3].T @ np.array([np.cos(ROTATION_START_EGO_AZIMUTH_RAD),
                                                    np.sin(ROTATION_START_EGO_AZIMUTH_RAD), 0.0])
        az_start = np.arctan2(rear[1], rear[0])
        d = np.c_[xy_world - sensor_to_world_end[:2, 3], np.zeros(len(xy_world))] @ sensor_to_world_end[:3, :3]
        frac = ((az_start - np.arctan2(d[:, 1], d[:, 0])) % (2 * np.pi)) / (2 * np.pi)
        return (frac - 1.0) * SWEEP_DURATION_S

    def sweep_rolling(self, caster: MeshCaster, column_poses: np.ndarray, sensor_to_world_end: np.ndarray,
                      dynamic: TriMesh, agent_velocity: np.ndarray, agent_time: np.ndarray, column_time: np.ndarray,
                      ground: GroundMap, weather: WeatherState, rng: np.random.Generator) -> LidarSweep:
        """One sweep as the sensor records it.

        column_poses (n_cols, 4, 4): sensor-to-world at each column's firing time; sensor_to_world_end:
        at the sweep's timestamp (the frame the points come out in); `dynamic`: the agents' meshes, agent
        k posed at its position at `agent_time[k]` (s, relative to the timestamp), moving at
        `agent_velocity[k]` (world xyz, m/s), so a point fired at time t on agent k is moved by
        v_k (t - agent_time[k]); column_time (n_cols,) from column_times().
        """
        g = self.grid
        n_rows, n_cols = g.n_rows, g.n_cols
        r0 = self.self_first_row  # rows below are the car's own body all round: not cast
        dirs_grid = self.dirs.reshape(n_cols, n_rows, 3)
        rot = column_poses[:, :3, :3].astype(np.float32)
        # Per column one rotation: a batched (n_cols, rows, 3) @ (n_cols, 3, 3) product.
        dirs_w = np.matmul(dirs_grid[:, r0:], rot.transpose(0, 2, 1)).reshape(-1, 3)
        orig_w = np.repeat(column_poses[:, :3, 3].astype(np.float32), n_rows - r0, axis=0)  # the caster casts float32
        dyn_rays = self._rays_reaching(column_poses, dirs_w.reshape(n_cols, n_rows - r0, 3), dynamic)
        static_rays, cap = self._static_rays(caster, column_poses)
        hits_live = caster.cast(orig_w, dirs_w, dynamic, self.spec.max_range_m, ground.lookup, dyn_rays,
                                static_rays=static_rays, t_cap=cap)
        n = len(self.dirs)
        o = hits_live.owner  # the caster's codes as LidarSweep.source codes (rows below r0 stay OWNER_NONE)
        hits_live.owner = np.where(o == OWNER_GROUND, SOURCE_GROUND, np.where(o == STATIC_OWNER, SOURCE_STATIC, o))
        surf = SurfaceHits(np.full((n_cols, n_rows), np.inf, np.float32), np.zeros((n_cols, n_rows), np.int16),
                           np.zeros((n_cols, n_rows), np.float32), np.zeros((n_cols, n_rows), np.float32),
                           np.full((n_cols, n_rows), OWNER_NONE, np.int32))
        for f in ("t", "material", "reflectance", "cos_incidence", "owner"):
            a = getattr(surf, f)
            a[:, r0:] = getattr(hits_live, f).reshape(n_cols, n_rows - r0)
            setattr(surf, f, a.reshape(-1))
        # Boolean masks over every ray become index arrays once: the same elements, several times faster.
        if self.self_hits is not None:  # the sensor's own car, fixed in the sensor frame
            own = np.flatnonzero(self.self_hits.t < surf.t)
            surf.t[own] = self.self_hits.t[own]
            surf.cos_incidence[own] = self.self_hits.cos_incidence[own]
            surf.material[own] = Material.VEHICLE_PAINT
            surf.reflectance[own] = self.self_reflectance
            surf.owner[own] = SOURCE_SELF
        # Into the sensor frame at the sweep's timestamp: origins and directions per column.
        end_inv = np.linalg.inv(sensor_to_world_end)
        rel = end_inv[None] @ column_poses  # (n_cols, 4, 4) sensor(t_col) -> sensor(t_end)
        dirs_out = np.matmul(dirs_grid, rel[:, :3, :3].astype(np.float32).transpose(0, 2, 1)).reshape(-1, 3)
        orig_out = np.repeat(rel[:, :3, 3].astype(np.float32), n_rows, axis=0)
        ray_time = np.repeat(column_time.astype(np.float32), n_rows)
        motion = None
        on_agent = np.flatnonzero(surf.owner >= 0)
        if len(on_agent):
            k = surf.owner[on_agent]
            v_out = agent_velocity[k] @ end_inv[:3, :3].T
            motion = np.zeros((n, 3), np.float32)
            motion[on_agent] = v_out * (ray_time[on_agent] - agent_time[k])[:, None]
        sw = self.returns(surf, orig_out, dirs_out, weather, rng, motion=motion, ray_time=ray_time)
        return sw

    def _static_rays(self, caster: MeshCaster, column_poses: np.ndarray) -> tuple[np.ndarray | None, np.ndarray | None]:
        """The cast rays (rows from r0, column-major) to cast into the static scene (None: all), and the car
        body's distance per ray (None: no body), which overrides any surface not strictly nearer.

        A ray the body stops at distance b needs no static cast when no static triangle is nearer than b from
        its origin: its static hit would lie beyond b, so the body is what it returns either way (and with
        the static hit missing, what the agents' scene or the ground give is overridden by the body as
        well, or is nearer than b and the same as with it). The check is one closest-point query from the
        columns' centroid, less their spread (docs/design.md §6 "What the simulator saves")."""
        if self._self_live_t is None:
            return None, None
        cap = self._self_live_t
        if not len(self._self_live):
            return None, cap
        clear = caster.static_clearance(column_poses[:, :3, 3])
        skip = self._self_live[cap[self._self_live] + SELF_CLEAR_MARGIN_M < clear]
        if not len(skip):
            return None, cap
        cast = np.ones(len(cap), bool)
        cast[skip] = False
        return np.flatnonzero(cast), cap

    def _rays_reaching(self, column_poses: np.ndarray, dirs_w: np.ndarray, mesh: TriMesh) -> np.ndarray:
        """Indices (column-major over dirs_w (n_cols, rows, 3), world directions) of the rays that can hit
        `mesh` within range: those whose column and row reach an owner's bounding cylinder (issue 25).

        Conservative, so casting only these gives the same hits as casting all: a column is kept when its
        azimuth is within the angle the cylinder (widened by how far the sensor moves over the sweep)
        subtends from the sweep's mean origin, a row when its slope, from the column's own origin, meets
        the cylinder's height range somewhere over the cylinder's horizontal extent. Hits beyond the range
        are dropped whatever they are, so cylinders out of range need no rays.
        """
        n_cols, n_live = dirs_w.shape[:2]
        owners, center, radius, z_range = mesh.owner_cylinders()
        none = np.zeros(0, np.int64)
        if not len(owners):
            return none
        orig = column_poses[:, :3, 3]
        # Any reference point will do with its own spread; x and y apart and contiguous (strided (n, 2) rows
        # cost ~4x more here).
        dx, dy = column_poses[:, 0, 3].copy(), column_poses[:, 1, 3].copy()
        o_ref = np.array([dx.mean(), dy.mean()])
        dx -= o_ref[0]
        dy -= o_ref[1]
        spread = float(np.sqrt((dx * dx + dy * dy).max()))
        radius = radius + REACH_MARGIN_M
        v = center - o_ref
        dist = np.hypot(v[:, 0], v[:, 1])
        near = np.flatnonzero(dist - radius - spread <= self.spec.max_range_m)
        if not len(near):
            return none
        center, radius, v, dist = center[near], radius[near], v[near], dist[near]
        z_lo, z_hi = z_range[near, 0] - REACH_MARGIN_M, z_range[near, 1] + REACH_MARGIN_M
        q, sign, slope, dev = self._column_geometry(column_poses, dirs_w)
        wide = radius + spread
        half = np.arcsin(np.minimum(wide / np.maximum(dist, 1e-9), 1.0)) + dev + REACH_MARGIN_RAD
        phi = sign * np.arctan2(v[:, 1], v[:, 0])
        # Column ranges [lo, hi) per agent over the increasing column azimuths q (spanning about one turn).
        shift = 2 * np.pi * np.arange(-2, 3)
        lo = np.searchsorted(q, (phi - half)[:, None] + shift, side="left")
        hi = np.searchsorted(q, (phi + half)[:, None] + shift, side="right")
        everywhere = dist <= wide  # the cylinder reaches the sensor's path: every column
        lo[everywhere], hi[everywhere] = 0, 0
        lo[everywhere, 0], hi[everywhere, 0] = 0, n_cols
        count = np.maximum(hi - lo, 0).reshape(-1)
        total = int(count.sum())
        if not total:
            return none
        a = np.repeat(np.repeat(np.arange(len(near)), len(shift)), count)
        c = np.arange(total) - np.repeat(np.cumsum(count) - count, count) + np.repeat(lo.reshape(-1), count)
        # Rows: slopes from the column's origin through the cylinder's (distance, height) rectangle.
        d_c = np.hypot(center[a, 0] - orig[c, 0], center[a, 1] - orig[c, 1])
        s_lo, s_hi = np.maximum(d_c - radius[a], 0.0), d_c + radius[a]
        dz_lo, dz_hi = z_lo[a] - orig[c, 2], z_hi[a] - orig[c, 2]
        with np.errstate(divide="ignore", invalid="ignore"):
            k_min = np.minimum(dz_lo / s_hi, np.where(s_lo > 0, dz_lo / s_lo, np.where(dz_lo > 0, np.inf, -np.inf)))
            k_max = np.maximum(dz_hi / s_hi, np.where(s_lo > 0, dz_hi / s_lo, np.where(dz_hi < 0, -np.inf, np.inf)))
        k = slope[c]
        ok = (k >= k_min[:, None] - REACH_MARGIN_SLOPE) & (k <= k_max[:, None] + REACH_MARGIN_SLOPE)
        hit = np.zeros(n_cols * n_live, bool)
        flat = np.flatnonzero(ok)  # ok is C-ordered (pairs, rows): pair flat // n_live, row flat % n_live
        hit[c[flat // n_live] * n_live + flat % n_live] = True
        return np.flatnonzero(hit)

    def _column_geometry(self, column_poses: np.ndarray, dirs_w: np.ndarray) -> tuple[np.ndarray, float, np.ndarray, float]:
        """Per column its azimuth (a reference row's, unwrapped and made increasing by `sign`), per ray its
        slope dz / |dxy|, and the largest azimuth difference between a column's rays and its reference row.
        Slopes and differences do not change under rotations about the vertical, so they are computed once
        per tilt of the columns' frames (the third rows of their rotations; the ego turns only about z)."""
        ref = dirs_w.shape[1] // 2
        psi = np.unwrap(np.arctan2(dirs_w[:, ref, 1].astype(np.float64), dirs_w[:, ref, 0]))
        sign = 1.0 if psi[-1] >= psi[0] else -1.0
        q = sign * psi
        if not (np.diff(q) > 0).all():  # not one monotonic turn: treat every column as reachable
            q = np.linspace(-4 * np.pi, 4 * np.pi, len(psi))
        key = column_poses[:, 2, :3]
        cached = self._tilt
        if cached is None or cached[0].shape != key.shape or not np.array_equal(cached[0], key):
            d = dirs_w.astype(np.float64)
            az = np.arctan2(d[..., 1], d[..., 0])
            dev = float(np.abs((az - az[:, ref, None] + np.pi) % (2 * np.pi) - np.pi).max())
            slope = d[..., 2] / np.maximum(np.hypot(d[..., 0], d[..., 1]), 1e-12)
            cached = self._tilt = (key.copy(), slope, dev)
        return q, sign, cached[1], cached[2]

    # --- what comes back ---------------------------------------------------------------------------

    def returns(self, surf: SurfaceHits, origins: np.ndarray | None, dirs: np.ndarray, weather: WeatherState,
                rng: np.random.Generator, motion: np.ndarray | None = None, ray_time: np.ndarray | None = None
                ) -> LidarSweep:
        """Detection, noise, foliage depth and rain over the nearest surfaces of every ray. Points are
        origins[ray] + range * dirs[ray] (+ motion[ray]) in the output frame (origins None: 0)."""
        spec = self.spec
        n = len(surf.t)
        hit = surf.owner != OWNER_NONE
        idx = np.flatnonzero(hit)
        # Random numbers per hit ray (detection, dropout, range and intensity noise).
        m = len(idx)
        u_detect = rng.standard_normal(m, dtype=np.float32)
        u_drop = rng.random(m, dtype=np.float32)
        noise = rng.standard_normal((2, m), dtype=np.float32)
        # 1-D gathers with take: the same values as fancy indexing, faster on these ~30k-element arrays.
        t = surf.t.take(idx)
        mat = surf.material.take(idx)
        refl = surf.reflectance.take(idx)
        if weather.is_rain:
            refl = refl * WET_FACTOR_TABLE[mat]
        retro = mat == Material.RETROREFLECTOR
        cos_term = np.maximum(surf.cos_incidence.take(idx), 1e-3) ** BACKSCATTER_COS_EXPONENT
        alpha = lidar_extinction_per_m(weather.rain_rate_mm_h) if weather.is_rain else 0.0
        echo = refl * cos_term  # apparent reflectance (times 1 without rain: the same bits)
        if alpha > 0:
            echo = echo * np.exp(-2.0 * alpha * t)
        snr_db = 10.0 * np.log10(np.maximum(echo / np.maximum(t, 1e-3) ** 2, 1e-30) / self.p_threshold)
        keep = (snr_db + DETECTION_SPREAD_DB * u_detect > 0) & (u_drop >= spec.dropout)
        keep &= (t >= spec.min_range_m) & (t <= spec.max_range_m)
        # Masks become index arrays once: the same elements as boolean indexing, several times faster.
        keep = np.flatnonzero(keep)

        # Foliage boxes: returns from inside the crown (porous vegetation meshes need no such depth).
        leaf = np.flatnonzero(mat == Material.VEGETATION)
        if len(leaf):
            t = t.copy()
            t[leaf] += np.minimum(rng.exponential(FOLIAGE_MEAN_DEPTH_M, len(leaf)), FOLIAGE_MAX_DEPTH_M).astype(np.float32)
        ray = idx.take(keep)
        rng_true = t.take(keep)
        source = surf.owner.take(ray).astype(np.int32)
        material = mat.take(keep).astype(np.int16)
        echo_kept = echo.take(keep)
        intensity = np.where(
            retro.take(keep),
            np.clip(RETRO_INTENSITY_MIN + 77.0 * echo_kept, RETRO_INTENSITY_MIN, 255.0),
            np.clip(100.0 * echo_kept, 0.0, 100.0),
        ) + INTENSITY_NOISE * noise[1].take(keep)
        measured = rng_true + spec.range_noise_m * noise[0].take(keep)

        # Rain: spurious returns from drops near the window replace the ray's return (or fill an empty ray).
        n_spur = 0
        if weather.is_rain:
            frac = spurious_return_fraction(weather.rain_rate_mm_h)
            rain_ray = np.sort(rng.choice(n, size=int(rng.binomial(n, frac)), replace=False))
            u_glint = rng.random(len(rain_ray))
            d = SPURIOUS_RETURN_MIN_RANGE_M + rng.exponential(SPURIOUS_RETURN_MEAN_RANGE_M, len(rain_ray)).astype(np.float32)
            d_hit = np.where(hit[rain_ray], surf.t[rain_ray], np.inf)
            near_drop = d < d_hit
            rain_ray, d, u_glint = rain_ray[near_drop], d[near_drop], u_glint[near_drop]
            if len(rain_ray):
                n_spur = len(rain_ray)
                replaced = np.zeros(n, bool)
                replaced[rain_ray] = True
                kept = np.flatnonzero(~replaced[ray])
                ray = np.concatenate([ray[kept], rain_ray])
                rng_true = np.concatenate([rng_true[kept], d])
                measured = np.concatenate([measured[kept], d])
                source = np.concatenate([source[kept], np.full(len(rain_ray), SOURCE_RAIN, np.int32)])
                material = np.concatenate([material[kept], np.full(len(rain_ray), -1, np.int16)])
                # A drop's glint is weak: a few reflectivity counts.
                intensity = np.concatenate([intensity[kept], 1.0 + 4.0 * u_glint])

        # Points come in ray order, column by column in azimuth (the sensor writes them column by column;
        # its rotation starts behind the car, `column_times`): rays are indexed that way, so only the
        # rain returns appended above need sorting in.
        if n_spur:
            order = np.argsort(ray, kind="stable")
            ray, rng_true, measured, source, intensity, material = (
                a[order] for a in (ray, rng_true, measured, source, intensity, material))
        # xyz in a contiguous float32 buffer, the same operations in the same order as into the point
        # rows (strided writes and three row gathers cost ~3 ms a sweep); a rain return does not move.
        xyz = (measured[:, None] * dirs.take(ray, axis=0)).astype(np.float32, copy=False)
        if origins is not None:
            xyz += origins.take(ray, axis=0)
        if motion is not None:
            moved = motion.take(ray, axis=0)
            if n_spur:
                moved[source == SOURCE_RAIN] = 0.0
            xyz += moved
        pts = np.empty((len(ray), len(LIDAR_FILE)), np.float32)
        pts[:, 0:3] = xyz
        pts[:, LIDAR_FILE.index("intensity")] = np.clip(np.round(intensity), 0.0, 255.0)
        pts[:, LIDAR_FILE.index("ring")] = self.ring[ray]
        return LidarSweep(pts, source, rng_true.astype(np.float32), n_rays=n, info={"spurious": n_spur}, material=material,
                          time=None if ray_time is None else ray_time[ray])
