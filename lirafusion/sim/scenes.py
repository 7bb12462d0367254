"""Run the sensors over a scenario's timeline and produce a `lirafusion.data.drive.Scene`.

Sweeps come out one at a time in time order (a generator), so a caller can stream them to disk;
the keyframe annotations (with num_lidar_pts / num_radar_pts counted from the generated returns)
are complete once the generator is exhausted.
"""

from __future__ import annotations

import dataclasses
import datetime as dt
import logging
from dataclasses import dataclass, field
from typing import Iterator

import numpy as np

from lirafusion.data.calibration import standard_mounts
from lirafusion.data.drive import Annotation, Pose, Scene, SensorSpec, Sweep
from lirafusion.data.sensors import LIDAR_CHANNEL, RADAR_CHANNELS
from lirafusion.geometry import transform_matrix, yaw_to_quaternion
from lirafusion.sim.agents import AgentStates
from lirafusion.sim.lidar import NUSCENES_LIDAR_HZ, SWEEP_DURATION_S, Lidar
from lirafusion.sim.materials import Material
from lirafusion.sim.radar import (
    FAR_RANGE_M,
    NUSCENES_RADAR_HZ,
    Radar,
    RadarSweep,
    RadarTargets,
    RadarView,
    clutter_targets,
    ghost_targets_batch,
    object_targets_batch,
    sensor_velocity,
    static_targets_batch,
)
from lirafusion.sim.mesh import TriMesh, boxes_mesh
from lirafusion.sim.mesh_cast import MeshCaster
from lirafusion.sim.raycast import EGO_OWNER, Solids, segments_blocked
from lirafusion.sim.roads import KERB_HEIGHT_M
from lirafusion.sim.scenario import LOCATIONS, Scenario, build_scenario, draw_spec
from lirafusion.sim.scenario_spec import ScenarioSpec
from lirafusion.sim.world import rack_annotations

log = logging.getLogger(__name__)

KEYFRAME_HZ = 2.0  # nuScenes samples
LIDAR_SWEEPS_PER_KEYFRAME = int(round(NUSCENES_LIDAR_HZ / KEYFRAME_HZ))
# Sensor timing jitter (one sigma, microseconds): nuScenes timestamps are not perfectly periodic.
LIDAR_JITTER_US = 300.0
RADAR_JITTER_US = 2000.0
# Agents are annotated when within this range of the ego and seen by LiDAR or radar at some keyframe
# of the scene (nuScenes annotates what its annotators could see; its detection benchmark evaluates
# up to 50 m and drops boxes without points).
ANNOTATION_RANGE_M = 70.0
# Visibility probes: box centre, footprint corners and edge midpoints at mid height.
_VIS_PROBES = np.array([[0, 0], [0.5, 0.5], [0.5, -0.5], [-0.5, -0.5], [-0.5, 0.5], [0.5, 0], [-0.5, 0], [0, 0.5], [0, -0.5]])
VISIBILITY_LEVELS = (0.4, 0.6, 0.8)  # nuScenes visibility bins 0-40, 40-60, 60-80, 80-100 %
# Ego poses are evaluated this many times over a LiDAR rotation and interpolated per column (the ego's
# path is smooth on 6 ms scales: at 15 m/s and the tightest turns here, linear interpolation between
# samples is off by well under a millimetre).
EGO_POSE_SAMPLES_PER_SWEEP = 9
# The radar sweeps over this many LiDAR sweeps' time are simulated as one batch (numpy's per-call overhead
# on their tens-element arrays is most of their cost; the batch changes no byte).
RADAR_BATCH_LIDAR_SWEEPS = 4

# The ego vehicle, a Renault ZOE (nuScenes' car): 4.084 x 1.730 x 1.562 m, wheelbase 2.588 m; the ego
# frame's origin is the rear axle (nuScenes), so the body spans x -0.657 .. 3.427 m. Boxes: the lower
# body, the roof under the LiDAR (x 0.944 m, 1.84 m up), the sloping windscreen/bonnet and hatch as
# lower steps. Sized like the real fixture sweep: lasers 0-4 hit the car all round, 5-7 partly
# (there 60-85 % of returns lie beyond 2.5 m), laser 8 up clears it (~97 % beyond 2.5 m).
EGO_BODY_PARTS = (  # (x0, x1, y half, z0, z1)
    (-0.657, 2.6, 0.865, 0.15, 0.8),
    (2.6, 3.427, 0.865, 0.15, 0.65),
    (0.344, 1.544, 0.6, 0.8, 1.562),
    (1.544, 2.6, 0.75, 0.8, 1.1),
    (-0.5, 0.344, 0.75, 0.8, 1.2),
)
EGO_BODY_REFLECTANCE = 0.7  # the nuScenes cars are white
# First timestamps: nuScenes logs were recorded from 2018-05 to 2018-11; a scene starts at a random
# daytime second of one such day.
FIRST_DAY = dt.date(2018, 7, 1)
DAYS_SPAN = 120


@dataclass(frozen=True)
class SceneRequest:
    """Everything that decides one scene: its name, its weather and its seed (deterministic)."""

    name: str
    rain: bool
    seed: tuple[int, ...]
    duration_s: float = 20.0
    location: str | None = None


def _ego_body_solids(ego_xy: np.ndarray, ego_yaw: float) -> Solids:
    rows = np.array(EGO_BODY_PARTS, np.float64)
    cx = (rows[:, 0] + rows[:, 1]) / 2
    c, s = np.cos(ego_yaw), np.sin(ego_yaw)
    center = np.stack([ego_xy[0] + c * cx, ego_xy[1] + s * cx, (rows[:, 3] + rows[:, 4]) / 2], axis=1)
    half = np.stack([(rows[:, 1] - rows[:, 0]) / 2, rows[:, 2], (rows[:, 4] - rows[:, 3]) / 2], axis=1)
    n = len(rows)
    return Solids(center, half, np.full(n, ego_yaw), np.full(n, EGO_BODY_REFLECTANCE, np.float32),
                  np.full(n, Material.VEHICLE_PAINT, np.int16), np.full(n, EGO_OWNER, np.int32))


@dataclass
class _Event:
    t_us: int
    channel: str
    keyframe: int | None


@dataclass
class _KeyframeRecord:
    lidar_world: np.ndarray | None = None
    radar_world: list[np.ndarray] = field(default_factory=list)
    states: AgentStates | None = None
    ego_xy: np.ndarray | None = None
    visibility: np.ndarray | None = None


class SceneSimulator:
    """Simulates one scene. Iterate `sweeps()`, then call `scene(sweeps)` (or `annotations()`)."""

    def __init__(self, request: SceneRequest):
        self.request = request
        ss = np.random.SeedSequence(list(request.seed))
        plan_ss, lidar_ss, radar_ss, time_ss = ss.spawn(4)
        rng_plan = np.random.default_rng(plan_ss)
        self.spec: ScenarioSpec = draw_spec(rng_plan, request.rain, request.location, request.duration_s)
        self.scenario: Scenario = build_scenario(self.spec, rng_plan)
        self.rng_lidar = np.random.default_rng(lidar_ss)
        self.rng_radar = {c: np.random.default_rng(s) for c, s in zip(RADAR_CHANNELS, radar_ss.spawn(len(RADAR_CHANNELS)))}
        self.rng_time = np.random.default_rng(time_ss)
        mounts = standard_mounts()
        self.sensors: list[SensorSpec] = [mounts[LIDAR_CHANNEL]] + [mounts[c] for c in RADAR_CHANNELS]
        self.mount_tf = {s.channel: transform_matrix(s.mount.translation, s.mount.rotation) for s in self.sensors}
        self.lidar = Lidar()
        self.lidar.mount_on(_ego_body_solids(np.zeros(2), 0.0), self.mount_tf[LIDAR_CHANNEL], EGO_BODY_REFLECTANCE)
        self.radar = Radar()
        self.world = self.scenario.world
        self._static_occluders = self.world.occluders  # buildings and walls as boxes (radar occlusion)
        gh = self.world.ground_height
        self.caster = MeshCaster(self._static_mesh(), ground_height=gh)
        self._column_time = self.lidar.column_times(self.mount_tf[LIDAR_CHANNEL])
        self._plan_time()
        self._kf = [_KeyframeRecord() for _ in self.keyframe_timestamps]
        self._done = False

    # --- timeline ---------------------------------------------------------------------------------
    def _plan_time(self) -> None:
        loc = self.spec.location
        _, vehicle, tz = LOCATIONS[loc]
        day = FIRST_DAY + dt.timedelta(days=int(self.rng_time.integers(0, DAYS_SPAN)))
        local_secs = int(self.rng_time.integers(8 * 3600, 18 * 3600))
        offset_h = int(tz[:3])
        start_utc = dt.datetime(day.year, day.month, day.day, tzinfo=dt.timezone.utc) + dt.timedelta(
            seconds=local_secs - offset_h * 3600)
        self.t0_us = int(start_utc.timestamp()) * 1_000_000 + int(self.rng_time.integers(0, 1_000_000))
        local = start_utc + dt.timedelta(hours=offset_h)
        self.date_captured = local.strftime("%Y-%m-%d")
        self.vehicle = vehicle
        self.logfile = f"{vehicle}-{local.strftime('%Y-%m-%d-%H-%M-%S')}{tz}"
        n_kf = int(round(self.spec.duration_s * KEYFRAME_HZ))
        n_lidar = LIDAR_SWEEPS_PER_KEYFRAME * (n_kf - 1) + 1
        period = 1e6 / NUSCENES_LIDAR_HZ
        jit = np.round(self.rng_time.normal(0, LIDAR_JITTER_US, n_lidar)).astype(np.int64)
        lidar_t = self.t0_us + np.round(np.arange(n_lidar) * period).astype(np.int64) + jit
        lidar_t[0] = self.t0_us
        self.keyframe_timestamps = [int(t) for t in lidar_t[::LIDAR_SWEEPS_PER_KEYFRAME]]
        events = [_Event(int(t), LIDAR_CHANNEL, k // LIDAR_SWEEPS_PER_KEYFRAME if k % LIDAR_SWEEPS_PER_KEYFRAME == 0 else None)
                  for k, t in enumerate(lidar_t)]
        kf = np.array(self.keyframe_timestamps)
        r_period = 1e6 / NUSCENES_RADAR_HZ
        for c in RADAR_CHANNELS:
            phase = float(self.rng_time.uniform(0, r_period))
            n = int(np.ceil((lidar_t[-1] - self.t0_us + r_period) / r_period)) + 1
            t = self.t0_us - r_period + phase + np.arange(n) * r_period
            t = np.round(t + self.rng_time.normal(0, RADAR_JITTER_US, n)).astype(np.int64)
            t = t[t <= lidar_t[-1] + r_period / 2]
            nearest = np.abs(t[:, None] - kf[None]).argmin(axis=0)  # each keyframe's radar sweep
            key_of = {int(i): k for k, i in enumerate(nearest)}
            events += [_Event(int(ti), c, key_of.get(i)) for i, ti in enumerate(t)]
        order = sorted(range(len(events)), key=lambda i: (events[i].t_us, events[i].channel))
        self.events = [events[i] for i in order]

    # --- simulation -------------------------------------------------------------------------------
    def _t(self, t_us: int) -> float:
        return (t_us - self.t0_us) * 1e-6

    def _static_mesh(self) -> TriMesh:
        """What the LiDAR sees of the static world: its boxes and its meshes (clutter, vegetation)."""
        ws = self.world.solids
        parts = [boxes_mesh(ws.center, ws.half, ws.yaw, ws.material, ws.reflectance)]
        return TriMesh.concat(parts + [self.world.meshes])

    def _ground_z(self, xy: np.ndarray) -> np.ndarray:
        """The ground's height at world xy (N, 2): the road's crown (docs/design.md §6)."""
        gh = self.world.ground_height
        return np.zeros(len(xy)) if gh is None else gh.height(xy)

    def _on_ground_all(self, states: list[AgentStates]) -> list[AgentStates]:
        """Agents on the carriageway (z_base 0) stand on its crown, those on sidewalks are at kerb height already;
        for several instants, the ground's height looked up once (elementwise: each instant's bits as alone)."""
        if self.world.ground_height is None:
            return states
        roads = [st.z_base < 0.5 * KERB_HEIGHT_M for st in states]
        if not any(r.any() for r in roads):
            return states
        z = self._ground_z(np.concatenate([st.xy[r] for st, r in zip(states, roads)]))
        at = 0
        for st, r in zip(states, roads):
            k = int(np.count_nonzero(r))
            if k:
                st.z_base = st.z_base.copy()
                st.z_base[r] += z[at:at + k]
                at += k
        return states

    def _column_poses(self, t: float) -> np.ndarray:
        """(n_cols, 4, 4) LIDAR_TOP-to-world at each column's firing time of the sweep ending at t."""
        ts = t + np.linspace(-SWEEP_DURATION_S, 0.0, EGO_POSE_SAMPLES_PER_SWEEP)
        xy, yaw, _, _ = self.scenario.ego_poses(ts)
        yaw = np.unwrap(yaw)
        z = self._ground_z(xy)
        tc = t + self._column_time
        cx, cy, cyaw = np.interp(tc, ts, xy[:, 0]), np.interp(tc, ts, xy[:, 1]), np.interp(tc, ts, yaw)
        cz = np.interp(tc, ts, z)
        ego = np.zeros((len(tc), 4, 4))
        c, s = np.cos(cyaw), np.sin(cyaw)
        ego[:, 0, 0], ego[:, 0, 1], ego[:, 1, 0], ego[:, 1, 1] = c, -s, s, c
        ego[:, 2, 2] = ego[:, 3, 3] = 1.0
        ego[:, 0, 3], ego[:, 1, 3], ego[:, 2, 3] = cx, cy, cz
        return ego @ self.mount_tf[LIDAR_CHANNEL]

    def _agent_meshes(self, st: AgentStates, s2w: np.ndarray) -> tuple[TriMesh, np.ndarray, np.ndarray]:
        """The agents' meshes, each where it is when the beam passes it; its time and velocity."""
        agents = self.scenario.agents
        t_pass = self.lidar.azimuth_times(s2w, self.mount_tf[LIDAR_CHANNEL], st.xy) if len(st.xy) else np.zeros(0)
        moved = dataclasses.replace(st, xy=st.xy + st.velocity * t_pass[:, None])
        if getattr(moved, "travelled", None) is not None:  # the gait phase at the same instant
            moved.travelled = moved.travelled + st.speed * t_pass
        mesh = agents.meshes(moved)
        vel = np.concatenate([st.velocity, np.zeros((len(st.xy), 1))], axis=1)
        return mesh, vel, t_pass

    def sweeps(self) -> Iterator[Sweep]:
        sc = self.scenario
        agents = sc.agents
        times = [self._t(ev.t_us) for ev in self.events]
        # Every event's ego pose in one vectorised pass (the same bits as sc.ego_pose(t) one by one).
        ego_xys, ego_yaws, ego_vs, ego_ws = sc.ego_poses(np.array(times))
        ego_zs = self._ground_z(ego_xys)  # elementwise too

        def pose_of(i: int) -> tuple[Pose, np.ndarray]:
            ego_xy, ego_yaw, ego_z = ego_xys[i], float(ego_yaws[i]), float(ego_zs[i])
            ego_tf = transform_matrix([ego_xy[0], ego_xy[1], ego_z], yaw_to_quaternion(ego_yaw))
            return Pose([ego_xy[0], ego_xy[1], ego_z], yaw_to_quaternion(ego_yaw)), ego_tf @ self.mount_tf[self.events[i].channel]

        radar_ready: dict[int, RadarSweep] = {}
        posed: dict[int, tuple[Pose, np.ndarray]] = {}  # the radar batch's poses, kept for their sweeps
        # Every LiDAR sweep's agent states in one pass (AgentSet.states_at and _on_ground_all are elementwise:
        # each instant gets the bits it gets alone).
        lidar_at = [i for i, ev in enumerate(self.events) if ev.channel == LIDAR_CHANNEL]
        lidar_states = dict(zip(lidar_at, self._on_ground_all(agents.states_at(np.array([times[i] for i in lidar_at])))))
        for i, ev in enumerate(self.events):
            t = times[i]
            pose, s2w = posed.pop(i) if i in posed else pose_of(i)
            if ev.channel == LIDAR_CHANNEL:
                ego_xy = ego_xys[i]
                st = lidar_states.pop(i)
                mesh, vel, t_pass = self._agent_meshes(st, s2w)
                sw = self.lidar.sweep_rolling(self.caster, self._column_poses(t), s2w, mesh, vel, t_pass,
                                              self._column_time, self.world.ground, self.spec.weather, self.rng_lidar)
                pts = sw.points
                if ev.keyframe is not None:
                    rec = self._kf[ev.keyframe]
                    rec.lidar_world = pts[:, :3].astype(np.float64) @ s2w[:3, :3].T + s2w[:3, 3]
                    rec.states, rec.ego_xy = st, ego_xy
                    solids = Solids.concat([self.world.solids, self.world.occluders, agents.solids(st)])
                    rec.visibility = self._visibility(st, s2w[:3, 3], solids)
            else:
                if i not in radar_ready:
                    # The radar sweeps of the next RADAR_BATCH_LIDAR_SWEEPS LiDAR sweeps' time in one batch
                    # (each draws from its own channel's stream, in event order), yielded one by one as before.
                    batch, lidar_seen = [], 0
                    for j in range(i, len(self.events)):
                        if self.events[j].channel == LIDAR_CHANNEL:
                            lidar_seen += 1
                            if lidar_seen == RADAR_BATCH_LIDAR_SWEEPS:
                                break
                        else:
                            batch.append(j)
                    posed.update((j, pose_of(j)) for j in batch[1:])
                    states = self._on_ground_all(agents.states_at(np.array([times[j] for j in batch])))
                    poses = [(self.events[j].channel, s2w if j == i else posed[j][1], ego_vs[j], float(ego_ws[j]),
                              float(ego_yaws[j]), st_j) for j, st_j in zip(batch, states)]
                    radar_ready.update(zip(batch, self._radar_sweeps(poses)))
                pts = radar_ready.pop(i).points
                if ev.keyframe is not None:
                    xyz = np.stack([pts["x"], pts["y"], pts["z"]], axis=1).astype(np.float64)
                    self._kf[ev.keyframe].radar_world.append(xyz @ s2w[:3, :3].T + s2w[:3, 3])
            yield Sweep(ev.channel, ev.t_us, pose, pts, ev.keyframe)
        self._done = True

    def _radar_sweeps(self, poses: list[tuple[str, np.ndarray, np.ndarray, float, float, AgentStates]]) -> list[RadarSweep]:
        """Radar sweeps in time order, (channel, sensor-to-world, ego velocity, yaw rate, yaw, agent states) each,
        in one batch: the targets of all of them in one pass per kind, then `Radar.sweep_batch`. Each sweep's
        random numbers come from its channel's stream in the order they did alone, sweep by sweep: its road
        clutter, then its detection draws (whose count is its number of targets). Each sweep is bit for bit
        the one it would be alone."""
        agents = self.scenario.agents
        s2ws = [p[1] for p in poses]
        radar_xy = np.stack([s2w[:2, 3] for s2w in s2ws])
        objects, o_view = object_targets_batch(agents, [p[5] for p in poses], radar_xy, FAR_RANGE_M)
        statics, s_view = static_targets_batch(self.world.scatterers, radar_xy, FAR_RANGE_M)
        ghosts, g_view = ghost_targets_batch(objects, o_view, self.world.reflectors, radar_xy)
        nv = len(poses)
        n_fixed = sum(np.bincount(v, minlength=nv) for v in (o_view, s_view, g_view))
        clutter, draws = [], []
        for k, (p, s2w) in enumerate(zip(poses, s2ws)):
            rng = self.rng_radar[p[0]]
            clutter.append(clutter_targets(s2w, rng))
            draws.append(Radar.draws(rng, int(n_fixed[k]) + len(clutter[-1])))
        c_view = np.repeat(np.arange(len(poses)), [len(c) for c in clutter])
        # Each sweep's targets as it would concatenate them: objects, static, clutter, ghosts (a stable sort by view).
        view = np.concatenate([o_view, s_view, c_view, g_view])
        perm = np.argsort(view, kind="stable")
        targets = RadarTargets.concat([objects, statics, *clutter, ghosts])
        targets = RadarTargets(*(getattr(targets, f.name)[perm] for f in dataclasses.fields(RadarTargets)))
        views = [RadarView(s2w, sensor_velocity(ego_v, ego_w, ego_yaw, self.mount_tf[ch][:2, 3]),
                           Solids.concat([self._static_occluders, _agent_boxes(st)]), self.rng_radar[ch])
                 for ch, s2w, ego_v, ego_w, ego_yaw, st in poses]
        return self.radar.sweep_batch(views, targets, view[perm], self.spec.weather, draws)

    def _visibility(self, st: AgentStates, origin: np.ndarray, solids: Solids) -> np.ndarray:
        """Fraction of probe points on each agent box that the LiDAR can see (nuScenes visibility is
        camera-based; the LiDAR's viewpoint on the roof is a close stand-in)."""
        n = len(st.xy)
        vis = np.zeros(n)
        cand = np.flatnonzero(st.active & (np.linalg.norm(st.xy - origin[:2], axis=1) < ANNOTATION_RANGE_M + 10))
        if not len(cand):
            return vis
        c, s = np.cos(st.yaw[cand]), np.sin(st.yaw[cand])
        lw = np.stack([st.wlh[cand, 1], st.wlh[cand, 0]], axis=1)
        local = _VIS_PROBES[None] * lw[:, None, :] * 0.98
        px = st.xy[cand, None, 0] + c[:, None] * local[..., 0] - s[:, None] * local[..., 1]
        py = st.xy[cand, None, 1] + s[:, None] * local[..., 0] + c[:, None] * local[..., 1]
        pz = np.broadcast_to((st.z_base[cand] + st.wlh[cand, 2] / 2)[:, None], px.shape)
        pts = np.stack([px, py, pz], axis=-1).reshape(-1, 3)
        owner = np.repeat(cand, len(_VIS_PROBES)).astype(np.int32)
        blocked = segments_blocked(origin, pts, solids, owner)
        vis[cand] = (blocked < 0).reshape(len(cand), -1).mean(axis=1)
        return vis

    # --- annotations ------------------------------------------------------------------------------
    def annotations(self) -> list[list[Annotation]]:
        if not self._done:
            raise RuntimeError("annotations() needs the sweeps() generator to have run to the end")
        agents = self.scenario.agents
        n = len(agents)
        per_kf = []
        seen = np.zeros(n, bool)
        for rec in self._kf:
            st = rec.states
            near = st.active & (np.linalg.norm(st.xy - rec.ego_xy, axis=1) < ANNOTATION_RANGE_M)
            idx = np.flatnonzero(near)
            center, lwh, yaw = st.center[idx], st.wlh[idx][:, [1, 0, 2]], st.yaw[idx]
            n_lidar = count_in_boxes(rec.lidar_world, center, lwh, yaw)
            radar = np.concatenate(rec.radar_world) if rec.radar_world else np.zeros((0, 3))
            n_radar = count_in_boxes(radar, center, lwh, yaw)
            seen[idx[(n_lidar + n_radar) > 0]] = True
            per_kf.append((idx, center, yaw, n_lidar, n_radar))
        out: list[list[Annotation]] = []
        # Bicycle racks are annotated (static_object.bicycle_rack) so that the evaluation's rack filter
        # drops the bicycles parked in them, as nuScenes does; their track ids follow the agents'.
        rack_base = 1 + max((a.track_id for a in agents.agents), default=0)
        for rec, (idx, center, yaw, n_lidar, n_radar) in zip(self._kf, per_kf):
            radar = np.concatenate(rec.radar_world) if rec.radar_world else np.zeros((0, 3))
            anns = rack_annotations(self.world, rack_base, ego_xy=rec.ego_xy, max_range=ANNOTATION_RANGE_M,
                                    lidar_world=rec.lidar_world, radar_world=radar)
            st = rec.states
            for j, i in enumerate(idx):
                if not seen[i]:
                    continue
                a = agents.agents[i]
                v = float(rec.visibility[i])
                level = 1 + int(np.searchsorted(VISIBILITY_LEVELS, v, side="right"))
                anns.append(Annotation(
                    track_id=a.track_id, category=a.category, translation=center[j].copy(), size=st.wlh[i].copy(),
                    rotation=yaw_to_quaternion(float(yaw[j])), attribute=agents.attribute(i, float(st.speed[i])),
                    visibility=level, num_lidar_pts=int(n_lidar[j]), num_radar_pts=int(n_radar[j]),
                ))
            out.append(anns)
        return out

    def map_mask(self) -> np.ndarray:
        return self.world.ground.drivable_mask()

    def scene(self, sweeps: list[Sweep]) -> Scene:
        return Scene(
            name=self.request.name, description=self.scenario.description(), location=self.spec.location,
            date_captured=self.date_captured, vehicle=self.vehicle, sensors=self.sensors,
            keyframe_timestamps=list(self.keyframe_timestamps), sweeps=sweeps, annotations=self.annotations(),
            map_mask=self.map_mask(), logfile=self.logfile,
        )


def count_in_boxes(xyz: np.ndarray, center: np.ndarray, lwh: np.ndarray, yaw: np.ndarray) -> np.ndarray:
    """(B,) points inside each upright box, the same test as geometry.count_points_in_boxes, but the
    points are sorted by x once so each box only looks at the slice within its bounding radius."""
    n_box = len(center)
    out = np.zeros(n_box, np.int64)
    if n_box == 0 or len(xyz) == 0:
        return out
    order = np.argsort(xyz[:, 0], kind="stable")
    pts = xyz[order]
    xs = pts[:, 0]
    radius = 0.5 * np.hypot(lwh[:, 0], lwh[:, 1])
    lo = np.searchsorted(xs, center[:, 0] - radius, side="left")
    hi = np.searchsorted(xs, center[:, 0] + radius, side="right")
    for b in np.flatnonzero(hi > lo):
        d = pts[lo[b]:hi[b]] - center[b]
        c, s = np.cos(yaw[b]), np.sin(yaw[b])
        inside = (np.abs(c * d[:, 0] + s * d[:, 1]) <= lwh[b, 0] / 2) & (np.abs(-s * d[:, 0] + c * d[:, 1]) <= lwh[b, 1] / 2)
        out[b] = int((inside & (np.abs(d[:, 2]) <= lwh[b, 2] / 2)).sum())
    return out


def _agent_boxes(st: AgentStates) -> Solids:
    """One full box per active agent (radar occluders)."""
    idx = np.flatnonzero(st.active)
    n = len(idx)
    center = st.center[idx]
    half = st.wlh[idx][:, [1, 0, 2]] / 2
    return Solids(center, half, st.yaw[idx], np.zeros(n, np.float32), np.zeros(n, np.int16), idx.astype(np.int32))


def simulate_scene(request: SceneRequest) -> Scene:
    """Simulate a whole scene in memory (small scenes, tests)."""
    sim = SceneSimulator(request)
    sweeps = list(sim.sweeps())
    return sim.scene(sweeps)
