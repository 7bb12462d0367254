"""The five corner/front radars: a Continental ARS 408-21 cluster-mode model.

Per sweep each radar sees scattering centres (a few on the visible surface of each object, point
scatterers of the static world, random road clutter, and one-bounce multipath ghosts mirrored in
façades and guard rails), keeps those in its near (+-60 deg, 70 m) or far (+-9 deg, 250 m) beam,
and detects them with the radar equation and Swerling I fluctuation:

    SNR = C_beam + RCS - 40 log10(r) - pattern loss(azimuth) - 2 r gamma_rain,
    received power X = (1 + SNR) * Exp(1),  detected when X > eta = -ln(P_FA),

which gives the Swerling I law P_d = P_FA^(1 / (1 + SNR)). C_beam is set so that a 10 dBsm car is
detected half the time at the datasheet's maximum range. Detections in one range/azimuth
resolution cell merge. The written fields follow nuScenes: x, y in the sensor frame (z = 0), rcs,
vx = the radial (Doppler) velocity resolved along the sensor's x axis (the ARS 408's VrelLong under
its assumption that targets move longitudinally; vy = 0), and vx_comp, vy_comp = the ego-motion
compensated radial velocity resolved along the line of sight. Real nuScenes files behave exactly
so: in the fixture RADAR_FRONT sweep every vy is 0 and (vx_comp, vy_comp) points along the line of
sight (nuscenes-devkit issues #764, #924, #932 discuss the same observation). Either way, the
radial velocity is the projection of (vx, vy) on the line of sight, and of (vx_comp, vy_comp) once
compensated.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from enum import IntEnum

import numpy as np

from lirafusion.data.pointfiles import radar_points
from lirafusion.sim.agents import MOVING_SPEED_MPS, AgentSet, AgentStates, Role
from lirafusion.sim.raycast import Solids, segments_blocked_batch
from lirafusion.sim.weather import WeatherState, radar_attenuation_db_per_km
from lirafusion.sim.world import Reflectors, StaticScatterers

# --- Continental ARS 408-21 datasheet (technical data) ---
FAR_RANGE_M = 250.0
FAR_FOV_DEG = 9.0
NEAR_RANGE_M = 70.0
NEAR_FOV_DEG = 60.0
NEAR_RANGE_AT_60DEG_M = 20.0
MIN_RANGE_M = 0.2
RANGE_ACCURACY_FAR_M = 0.40
RANGE_ACCURACY_NEAR_M = 0.10
AZIMUTH_ACCURACY_FAR_DEG = 0.1
AZIMUTH_ACCURACY_NEAR_DEG = ((0.0, 0.3), (45.0, 1.0), (60.0, 5.0))  # (|azimuth|, accuracy)
RANGE_RESOLUTION_FAR_M = 1.79
RANGE_RESOLUTION_NEAR_M = 0.39
ANGLE_RESOLUTION_FAR_DEG = 1.6
ANGLE_RESOLUTION_NEAR_DEG = ((0.0, 3.2), (45.0, 4.5), (60.0, 12.3))
VELOCITY_ACCURACY_MPS = 0.1 / 3.6  # 0.1 km/h
# CAN signal resolutions of the cluster list (ARS 408 technical documentation, Cluster_General 0x701).
DIST_RESOLUTION_M = 0.2
VREL_RESOLUTION_MPS = 0.25
RCS_RESOLUTION_DBSM = 0.5
NUSCENES_RADAR_HZ = 13.0  # nuScenes records the radars at ~13 Hz
MAX_DETECTIONS = 125  # nuScenes radar sweeps carry at most 125 points

# Detection: a CFAR false-alarm probability typical of automotive radar design, and the reference
# target the datasheet's ranges are quoted for (a car).
P_FALSE_ALARM = 1e-6
REFERENCE_RCS_DBSM = 10.0
REFERENCE_PD = 0.5
# Far beam: the datasheet's +-9 deg FoV at 250 m on boresight; a Gaussian pattern whose two-way loss
# reaches 8.9 dB at 9 deg (range there ~150 m). Near beam: nearly flat to +-45 deg (70 m), then
# down to the datasheet's 20 m at 60 deg: 40 log10(70 / 20) = 21.8 dB.
FAR_PATTERN_LOSS_AT_EDGE_DB = 8.9
NEAR_PATTERN_LOSS_AT_45_DB = 1.5
NEAR_PATTERN_LOSS_AT_60_DB = 40.0 * np.log10(NEAR_RANGE_M / NEAR_RANGE_AT_60DEG_M)
# A scatterer seen through another vehicle is not always lost at 77 GHz: the wave bounces under the
# car body and diffracts round it (radars see the second car of a queue). Buildings block fully.
VEHICLE_OCCLUSION_LOSS_DB = 10.0
# Pedestrians' swinging limbs spread their Doppler (micro-Doppler, ~+-1 m/s about the torso).
PEDESTRIAN_DOPPLER_SPREAD_MPS = 0.4
CYCLIST_DOPPLER_SPREAD_MPS = 0.2
# Road clutter: manhole covers, joints, kerb stones and debris make a few weak detections per sweep.
CLUTTER_PER_SWEEP = 6.0
CLUTTER_RCS_DBSM = (-10.0, 4.0)
# One-bounce ghosts: only strong targets near the radar produce them above the noise.
GHOST_MAX_RANGE_M = 80.0
# The margin (m) by which ghost_targets_batch's pre-selection of (target, wall) pairs exceeds the exact test:
# the specular point's computed place along a wall is off by ~1e-10 m at most here.
GHOST_FOOT_MARGIN_M = 0.01
# Share of an object's RCS on its dominant (nearest, most normal) scattering centre; the rest is
# spread over the other visible corners and edges.
DOMINANT_SCATTERER_SHARE = 0.5
# Below this compensated radial speed a cluster counts as stationary (about twice the noise of the
# compensated velocity after VrelLong quantisation).
STATIONARY_MPS = 0.5

# ARS 408 quality signals (x_rms ...) are indices into a geometric table from 0.005 to 10 (index 0..30,
# 31 invalid): rms(i) = 0.005 * 2000^(i / 30) (ARS 408 technical documentation, Cluster_Quality 0x702).
RMS_TABLE_MIN = 0.005
RMS_TABLE_RATIO = 2000.0
RMS_TABLE_STEPS = 30


class TargetKind(IntEnum):
    OBJECT = 0  # a scattering centre on an annotated agent
    STATIC = 1  # static structure
    CLUTTER = 2  # road clutter
    GHOST = 3  # multipath image


# State-field tables: (values, probabilities) per target kind and strength. The ARS 408 classifier is
# proprietary; these are chosen so that the unfiltered proportions of a typical sweep resemble the
# real fixture RADAR_FRONT sweep (46 % invalid_state 0, 93 % ambig_state 3, 58 % pdh0 1) while
# ghosts and clutter mostly fail the standard filters (invalid_state {0}, ambig_state {3}, pdh0 {0, 1}).
_INVALID = {
    (TargetKind.OBJECT, True): ((0, 4, 9, 11, 16), (0.82, 0.03, 0.07, 0.04, 0.04)),
    (TargetKind.OBJECT, False): ((0, 1, 4, 11), (0.5, 0.2, 0.2, 0.1)),
    (TargetKind.STATIC, True): ((0, 4, 9, 11, 12, 16), (0.65, 0.05, 0.1, 0.1, 0.05, 0.05)),
    (TargetKind.STATIC, False): ((0, 1, 4, 11, 12), (0.35, 0.25, 0.2, 0.1, 0.1)),
    (TargetKind.CLUTTER, True): ((0, 1, 4, 11, 12), (0.3, 0.35, 0.15, 0.1, 0.1)),
    (TargetKind.CLUTTER, False): ((0, 1, 4, 11, 12), (0.2, 0.45, 0.15, 0.1, 0.1)),
    (TargetKind.GHOST, True): ((0, 6, 12, 14), (0.25, 0.55, 0.15, 0.05)),
    (TargetKind.GHOST, False): ((0, 6, 12, 14), (0.2, 0.6, 0.15, 0.05)),
}
_AMBIG = {
    (TargetKind.OBJECT, True): ((3, 1), (0.96, 0.04)),
    (TargetKind.OBJECT, False): ((3, 1, 0), (0.88, 0.08, 0.04)),
    (TargetKind.STATIC, True): ((3, 1, 0), (0.95, 0.03, 0.02)),
    (TargetKind.STATIC, False): ((3, 1, 0), (0.9, 0.05, 0.05)),
    (TargetKind.CLUTTER, True): ((3, 1, 0, 4), (0.6, 0.2, 0.15, 0.05)),
    (TargetKind.CLUTTER, False): ((3, 1, 0, 4), (0.55, 0.2, 0.2, 0.05)),
    (TargetKind.GHOST, True): ((3, 1, 0, 2), (0.5, 0.35, 0.1, 0.05)),
    (TargetKind.GHOST, False): ((3, 1, 0, 2), (0.45, 0.35, 0.15, 0.05)),
}
_PDH0 = {
    (TargetKind.OBJECT, True): ((1, 2, 3), (0.9, 0.06, 0.04)),
    (TargetKind.OBJECT, False): ((1, 2, 3), (0.6, 0.2, 0.2)),
    (TargetKind.STATIC, True): ((1, 2, 3), (0.75, 0.1, 0.15)),
    (TargetKind.STATIC, False): ((1, 3, 6), (0.5, 0.4, 0.1)),
    (TargetKind.CLUTTER, True): ((1, 2, 3, 5, 6), (0.35, 0.2, 0.25, 0.1, 0.1)),
    (TargetKind.CLUTTER, False): ((1, 2, 3, 5, 6), (0.3, 0.2, 0.3, 0.1, 0.1)),
    (TargetKind.GHOST, True): ((1, 3, 4, 5, 6), (0.3, 0.3, 0.2, 0.1, 0.1)),
    (TargetKind.GHOST, False): ((1, 3, 4, 5, 6), (0.25, 0.3, 0.2, 0.15, 0.1)),
}
# A margin above the detection threshold below which a detection counts as weak (dB).
WEAK_MARGIN_DB = 3.0
# Chance that the tracker has not confirmed a stationary cluster yet (dyn_prop 3) and that the
# dynamic property is unknown (4); weak returns are less often confirmed.
STATIONARY_CANDIDATE_P = (0.2, 0.45)  # (strong, weak)
DYNPROP_UNKNOWN_P = 0.03
STOPPED_P = 0.6  # a stopped vehicle reported as "stopped" (7) rather than stationary


def _beam_constant_db(max_range_m: float) -> float:
    snr_ref = np.log(P_FALSE_ALARM) / np.log(REFERENCE_PD) - 1.0  # Swerling I: Pd = Pfa^(1/(1+SNR))
    return 10 * np.log10(snr_ref) - REFERENCE_RCS_DBSM + 40 * np.log10(max_range_m)


C_FAR_DB = _beam_constant_db(FAR_RANGE_M)
C_NEAR_DB = _beam_constant_db(NEAR_RANGE_M)
DETECTION_THRESHOLD = -np.log(P_FALSE_ALARM)


def near_pattern_loss_db(az_deg: np.ndarray) -> np.ndarray:
    a = np.abs(az_deg)
    inner = NEAR_PATTERN_LOSS_AT_45_DB * (a / 45.0) ** 2
    outer = NEAR_PATTERN_LOSS_AT_45_DB + (NEAR_PATTERN_LOSS_AT_60_DB - NEAR_PATTERN_LOSS_AT_45_DB) * (a - 45.0) / 15.0
    return np.where(a <= 45.0, inner, outer)


def far_pattern_loss_db(az_deg: np.ndarray) -> np.ndarray:
    return FAR_PATTERN_LOSS_AT_EDGE_DB * (np.asarray(az_deg) / FAR_FOV_DEG) ** 2


def _interp_table(table: tuple[tuple[float, float], ...], x: np.ndarray) -> np.ndarray:
    xs, ys = zip(*table)
    return np.interp(np.abs(x), xs, ys)


def _norm2(v: np.ndarray) -> np.ndarray:
    """Lengths of 2-vectors along the last axis: sqrt(x x + y y), the operations np.linalg.norm(v, axis=-1)
    performs for two components (the same bits, tests/test_sim_radar.py), without its per-call overhead."""
    x, y = v[..., 0], v[..., 1]
    return np.sqrt(x * x + y * y)


def _bounds(group: np.ndarray, n_groups: int) -> np.ndarray:
    """(n_groups + 1,) start of each group in an array sorted by group index."""
    return np.searchsorted(group, np.arange(n_groups + 1), side="left")


def rms_index(sigma: np.ndarray) -> np.ndarray:
    """ARS 408 rms signal index of a standard deviation."""
    i = np.round(RMS_TABLE_STEPS * np.log(np.maximum(sigma, 1e-9) / RMS_TABLE_MIN) / np.log(RMS_TABLE_RATIO))
    return np.clip(i, 0, RMS_TABLE_STEPS).astype(np.int8)


_VY_RMS = rms_index(np.array([RMS_TABLE_MIN]))[0]


@dataclass
class RadarTargets:
    """Candidate scatterers of one radar sweep, world frame."""

    xyz: np.ndarray  # (S, 3)
    velocity: np.ndarray  # (S, 2) world
    rcs_dbsm: np.ndarray  # (S,)
    kind: np.ndarray  # (S,) int8 TargetKind
    owner: np.ndarray  # (S,) int32 agent index, -1 none
    doppler_spread: np.ndarray  # (S,) m/s extra Doppler noise
    stopped: np.ndarray  # (S,) bool: a vehicle that stands with its driver (dyn_prop "stopped")

    def __len__(self) -> int:
        return len(self.xyz)

    @classmethod
    def concat(cls, parts: list["RadarTargets"]) -> "RadarTargets":
        return cls(*(np.concatenate([getattr(p, f) for p in parts]) for f in
                     ("xyz", "velocity", "rcs_dbsm", "kind", "owner", "doppler_spread", "stopped")))


@dataclass
class RadarSweep:
    points: np.ndarray  # RADAR_DTYPE, sensor frame
    owner: np.ndarray  # (n,) agent index or -1
    kind: np.ndarray  # (n,) TargetKind
    true_radial: np.ndarray  # (n,) m/s: (v_target - v_sensor) . line of sight, noise free
    true_radial_comp: np.ndarray  # (n,) m/s: v_target . line of sight
    info: dict = field(default_factory=dict)


# Scattering-centre candidates on an object's box, as (x, y) fractions of (l, w): the four corners
# and four edge midpoints, with the outward normals of their faces.
_PERIM = np.array([[0.5, 0.5], [0.5, -0.5], [-0.5, -0.5], [-0.5, 0.5], [0.5, 0.0], [0.0, -0.5], [-0.5, 0.0], [0.0, 0.5]])
_PERIM_NORMALS = [((1, 0), (0, 1)), ((1, 0), (0, -1)), ((-1, 0), (0, -1)), ((-1, 0), (0, 1)),
                  ((1, 0), (1, 0)), ((0, -1), (0, -1)), ((-1, 0), (-1, 0)), ((0, 1), (0, 1))]
_PERIM_N = np.array(_PERIM_NORMALS, np.float64)  # (8, 2 faces, 2)
# Scattering centres sit at this fraction of the object's height (bumpers, wheel arches, torso).
SCATTER_HEIGHT_FRAC = 0.4


def object_targets(agents: AgentSet, st: AgentStates, radar_xy: np.ndarray, max_range: float) -> RadarTargets:
    """Scattering centres on the agents' surfaces visible from `radar_xy`."""
    return object_targets_batch(agents, [st], np.asarray(radar_xy)[None], max_range)[0]


def object_targets_batch(agents: AgentSet, states: list[AgentStates], radar_xy: np.ndarray, max_range: float
                         ) -> tuple[RadarTargets, np.ndarray]:
    """`object_targets` of several views (agents at states[v] seen from radar_xy[v]) in one pass, and each
    target's view: view by view, each view's targets in the order and with the bits `object_targets` gives
    it alone (every operation is elementwise or within one agent's row)."""
    sxy = np.stack([st.xy for st in states])  # (V, N, 2)
    near = np.stack([st.active for st in states]) & (_norm2(sxy - radar_xy[:, None]) < max_range + 15.0)
    v_row, act = np.nonzero(near)  # (view, agent) rows, view by view
    xy = sxy[v_row, act]
    yaw = np.stack([st.yaw for st in states])[v_row, act]
    wlh = np.stack([st.wlh for st in states])[v_row, act]
    c, s = np.cos(yaw), np.sin(yaw)
    rel = radar_xy[v_row] - xy
    rl = np.stack([c * rel[:, 0] + s * rel[:, 1], -s * rel[:, 0] + c * rel[:, 1]], axis=1)  # radar in box frame
    half = np.stack([wlh[:, 1], wlh[:, 0]], axis=1) / 2  # (l/2, w/2)
    pts = _PERIM[None] * (2 * half[:, None, :])  # (A, 8, 2) local
    to_radar = rl[:, None, :] - pts
    facing = (np.einsum("apk,pfk->apf", to_radar, _PERIM_N) > 0).any(axis=2)
    dist = _norm2(to_radar)
    # The nearest point of the footprint: the dominant, most normal scattering centre.
    near_local = np.clip(rl, -half, half)
    k_max = agents.n_scatterers[act]
    # Rank the facing perimeter points by distance; the nearest k-1 join the dominant centre.
    order = np.argsort(np.where(facing, dist, np.inf), axis=1)
    rank = np.argsort(order, axis=1)
    chosen = facing & (rank < (k_max - 1)[:, None])
    ai, pi = np.nonzero(chosen)
    # Per view: its dominant centres, then its other centres (a stable sort by view of all dominants, then all others).
    perm = np.argsort(np.concatenate([v_row, v_row[ai]]), kind="stable")
    local = np.concatenate([near_local, pts[ai, pi]])[perm]
    o = np.concatenate([np.arange(len(act)), ai])[perm]
    n_extra = chosen.sum(axis=1)
    dominant = np.concatenate([np.ones(len(act), bool), np.zeros(len(ai), bool)])[perm]
    world = np.stack([xy[o, 0] + c[o] * local[:, 0] - s[o] * local[:, 1],
                      xy[o, 1] + s[o] * local[:, 0] + c[o] * local[:, 1]], axis=1)
    z = np.stack([st.z_base for st in states])[v_row, act][o] + SCATTER_HEIGHT_FRAC * wlh[o, 2]
    total = agents.rcs_dbsm[act][o]
    share = np.where(dominant, DOMINANT_SCATTERER_SHARE,
                     np.where(n_extra[o] > 0, (1 - DOMINANT_SCATTERER_SHARE) / np.maximum(n_extra[o], 1), 0.0))
    share = np.where(dominant & (n_extra[o] == 0), 1.0, share)
    rcs = total + 10 * np.log10(share)
    agent_ids = act[o]
    vo = v_row[o]
    role = agents.doppler_role[agent_ids]
    spread = np.where(role == Role.PEDESTRIAN.value, PEDESTRIAN_DOPPLER_SPREAD_MPS,
                      np.where(role == Role.CYCLE.value, CYCLIST_DOPPLER_SPREAD_MPS, 0.0))
    vel = np.stack([st.velocity for st in states])[vo, agent_ids]
    speed = np.hypot(vel[:, 0], vel[:, 1])  # AgentStates.speed, elementwise
    stopped = agents.is_vehicle[agent_ids] & (speed < MOVING_SPEED_MPS)
    return RadarTargets(np.concatenate([world, z[:, None]], axis=1), vel, rcs,
                        np.full(len(o), TargetKind.OBJECT, np.int8), agent_ids.astype(np.int32), spread, stopped), vo


def _empty_targets() -> RadarTargets:
    z = np.zeros(0)
    return RadarTargets(np.zeros((0, 3)), np.zeros((0, 2)), z, np.zeros(0, np.int8), np.zeros(0, np.int32), z.copy(),
                        np.zeros(0, bool))


def static_targets(scat: StaticScatterers, radar_xy: np.ndarray, max_range: float) -> RadarTargets:
    return static_targets_batch(scat, np.asarray(radar_xy)[None], max_range)[0]


def static_targets_batch(scat: StaticScatterers, radar_xy: np.ndarray, max_range: float) -> tuple[RadarTargets, np.ndarray]:
    """`static_targets` from each radar_xy[v] in one pass, and each target's view (view by view)."""
    vi, near = np.nonzero(_norm2(scat.xyz[None, :, :2] - radar_xy[:, None]) < max_range)
    n = len(near)
    return RadarTargets(scat.xyz[near], np.zeros((n, 2)), scat.rcs_dbsm[near], np.full(n, TargetKind.STATIC, np.int8),
                        np.full(n, -1, np.int32), np.zeros(n), np.zeros(n, bool)), vi


def clutter_targets(sensor_to_world: np.ndarray, rng: np.random.Generator) -> RadarTargets:
    """Weak stationary road clutter spread over the near beam's footprint."""
    n = int(rng.poisson(CLUTTER_PER_SWEEP))
    r = NEAR_RANGE_M * np.sqrt(rng.random(n))  # uniform over the area
    az = np.radians(NEAR_FOV_DEG) * (2 * rng.random(n) - 1)
    local = np.stack([r * np.cos(az), r * np.sin(az), np.zeros(n)], axis=1)
    xyz = local @ sensor_to_world[:3, :3].T + sensor_to_world[:3, 3]
    xyz[:, 2] = 0.0
    return RadarTargets(xyz, np.zeros((n, 2)), rng.normal(*CLUTTER_RCS_DBSM, n), np.full(n, TargetKind.CLUTTER, np.int8),
                        np.full(n, -1, np.int32), np.zeros(n), np.zeros(n, bool))


def ghost_targets(primary: RadarTargets, refl: Reflectors, radar_xy: np.ndarray) -> RadarTargets:
    """One-bounce multipath: the radar sees a target's mirror image in a vertical reflector.

    The path radar -> wall -> target has the length of the straight path to the image, and the
    image moves with the mirrored velocity. A ghost exists when radar and target are on the same
    side of the wall and the specular point lies on the wall segment.
    """
    return ghost_targets_batch(primary, np.zeros(len(primary), np.int64), refl, np.asarray(radar_xy)[None])[0]


def ghost_targets_batch(primary: RadarTargets, view: np.ndarray, refl: Reflectors, radar_xy: np.ndarray
                        ) -> tuple[RadarTargets, np.ndarray]:
    """`ghost_targets` of several views in one pass: primary targets sorted by `view`, radar_xy[v] each view's
    radar. The (target, wall) table of each view becomes a list of its pairs in the table's row-major order,
    less the pairs a conservative bound rules out; every operation on a pair is the table's own elementwise
    one (its two-term einsums are exact products and one sum, tests/test_sim_radar.py), the radar-wall
    distances are one matrix product per view on the same array as alone, so each view's ghosts keep their
    order and bits."""
    nv = len(radar_xy)
    if not len(primary) or not len(refl.p0):
        return _empty_targets(), np.zeros(0, np.int64)
    q = primary.xyz[:, :2]
    ti = np.flatnonzero(_norm2(q - radar_xy[view]) < GHOST_MAX_RANGE_M)
    mid = (refl.p0 + refl.p1) / 2
    wv, wi = np.nonzero(_norm2(mid[None] - radar_xy[:, None]) < GHOST_MAX_RANGE_M + _norm2(refl.p1 - refl.p0) / 2)
    if not len(ti) or not len(wi):
        return _empty_targets(), np.zeros(0, np.int64)
    # Each wall's line (elementwise per wall, so over all walls once).
    a_all, b_all = refl.p0, refl.p1
    seg_all = _norm2(b_all - a_all)
    tdir_all = (b_all - a_all) / np.maximum(seg_all, 1e-9)[:, None]
    nrm_all = np.stack([-tdir_all[:, 1], tdir_all[:, 0]], axis=1)
    an_all = np.einsum("wk,wk->w", a_all, nrm_all)  # the wall line's offset along its normal
    wb = _bounds(wv, nv)
    dr_w = np.concatenate([radar_xy[k] @ nrm_all[wi[wb[k]:wb[k + 1]]].T - an_all[wi[wb[k]:wb[k + 1]]]
                           for k in range(nv)])  # signed distance radar-wall, per (view, wall)
    # The pairs: each near target with each near wall of its view, target-major.
    tv = view[ti]
    n_w = wb[1:] - wb[:-1]
    count = n_w[tv]
    pt = np.repeat(np.arange(len(ti)), count)
    pw = np.arange(int(count.sum())) - np.repeat(np.cumsum(count) - count, count) + np.repeat(wb[:-1][tv], count)
    # Which pairs can make a ghost at all: a ghost needs radar -> image to cross the wall line at a fraction
    # in (0, 1), and that point's place along the wall lies between the feet of radar and target on its line
    # (the image's foot is the target's). Pairs whose two feet both lie beyond one end of the segment, by more
    # than GHOST_FOOT_MARGIN_M (far above rounding), are left out; the others get the exact test as before.
    a_t = np.einsum("wk,wk->w", a_all, tdir_all)
    foot_r = np.einsum("pk,pk->p", radar_xy[wv], tdir_all[wi]) - a_t[wi]  # per (view, wall)
    tb = _bounds(tv, nv)
    foot_q = np.concatenate([(q[ti[tb[k]:tb[k + 1]]] @ tdir_all[wi[wb[k]:wb[k + 1]]].T - a_t[wi[wb[k]:wb[k + 1]]]).ravel()
                             for k in range(nv)])  # per pair, target-major within each view
    fr = foot_r[pw]
    w = wi[pw]
    may = np.flatnonzero((np.maximum(foot_q, fr) >= -GHOST_FOOT_MARGIN_M)
                         & (np.minimum(foot_q, fr) <= seg_all[w] + GHOST_FOOT_MARGIN_M))
    pt, pw, w = pt[may], pw[may], w[may]
    nrm, a_n, dr = nrm_all[w], an_all[w], dr_w[pw]
    rxy = radar_xy[tv[pt]]
    qq = q[ti[pt]]
    dq = np.einsum("pk,pk->p", qq, nrm) - a_n  # signed distance target-wall
    same_side = (np.sign(dq) == np.sign(dr)) & (np.abs(dq) > 0.3)
    image = qq - 2 * dq[:, None] * nrm
    # Where radar -> image crosses the wall line, as a fraction along the segment.
    denom = dr - (np.einsum("pk,pk->p", image, nrm) - a_n)
    frac = dr / np.where(np.abs(denom) < 1e-9, 1e-9, denom)
    hit = rxy + frac[:, None] * (image - rxy)
    along = np.einsum("pk,pk->p", hit - a_all[w], tdir_all[w])
    ok = np.flatnonzero(same_side & (frac > 0) & (frac < 1) & (along >= 0) & (along <= seg_all[w]))
    src = ti[pt[ok]]
    w_sel = w[ok]
    n_ws = nrm_all[w_sel]
    v = primary.velocity[src]
    v_img = v - 2 * np.einsum("sk,sk->s", v, n_ws)[:, None] * n_ws
    xyz = np.concatenate([image[ok], primary.xyz[src, 2:3]], axis=1)
    rcs = primary.rcs_dbsm[src] - refl.loss_db[w_sel]
    n = len(src)
    return RadarTargets(xyz, v_img, rcs, np.full(n, TargetKind.GHOST, np.int8), np.full(n, -1, np.int32),
                        primary.doppler_spread[src], np.zeros(n, bool)), view[src]


@dataclass(frozen=True)
class RadarSpec:
    max_detections: int = MAX_DETECTIONS


def _state_table(table: dict) -> tuple[np.ndarray, np.ndarray]:
    """A (kind, strong) -> (values, probabilities) table as padded cdf and value matrices (row = 2 kind + strong)."""
    width = max(len(v) for v, _ in table.values())
    cdf = np.ones((2 * len(TargetKind), width))
    vals = np.zeros((2 * len(TargetKind), width), np.int8)
    for (k, st), (v, p) in table.items():
        row = 2 * int(k) + int(st)
        cdf[row, : len(p)] = np.cumsum(p) / np.sum(p)
        vals[row, : len(v)] = v
        vals[row, len(v):] = v[-1]
    return cdf, vals


def _choose(table: tuple[np.ndarray, np.ndarray], row: np.ndarray, u: np.ndarray) -> np.ndarray:
    """Draw a state value per detection from its (kind, strength) row (2 kind + strong) with uniforms u."""
    cdf, vals = table
    col = np.minimum((u[:, None] >= cdf[row]).sum(axis=1), vals.shape[1] - 1)
    return vals[row, col]


_INVALID_T, _AMBIG_T, _PDH0_T = (_state_table(t) for t in (_INVALID, _AMBIG, _PDH0))


def _first_of_each(keys: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """For each distinct key in ascending order, the index of its first occurrence and its count: what
    np.unique(keys, return_index=True, return_counts=True) returns after the keys (its stable sort, its
    run boundaries), without its per-call overhead."""
    perm = np.argsort(keys, kind="stable")
    sk = keys[perm]
    new_run = np.empty(len(sk), bool)
    new_run[:1] = True
    np.not_equal(sk[1:], sk[:-1], out=new_run[1:])
    start = np.flatnonzero(new_run)
    counts = np.empty(len(start), np.int64)
    np.subtract(start[1:], start[:-1], out=counts[:-1])
    counts[-1:] = len(sk) - start[-1:]
    return perm[start], counts


@dataclass
class RadarView:
    """One radar sweep's inputs beside its targets: where the sensor is, how it moves, what may hide a target,
    and its channel's random stream."""

    sensor_to_world: np.ndarray  # (4, 4)
    sensor_velocity_world: np.ndarray  # (2,)
    occluders: Solids
    rng: np.random.Generator


class Radar:
    """One ARS 408-21 at a mount; `sweep` turns candidate targets into a nuScenes radar point array."""

    def __init__(self, spec: RadarSpec = RadarSpec()):
        self.spec = spec

    def sweep(self, sensor_to_world: np.ndarray, sensor_velocity_world: np.ndarray, targets: RadarTargets,
              occluders: Solids, weather: WeatherState, rng: np.random.Generator) -> RadarSweep:
        return self.sweep_batch([RadarView(sensor_to_world, sensor_velocity_world, occluders, rng)], targets,
                                np.zeros(len(targets), np.int64), weather)[0]

    @staticmethod
    def draws(rng: np.random.Generator, n_targets: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """A sweep's random numbers, drawn up front and fixed in number per target (determinism independent of
        culling): uniforms (n, 8), normals (n, 4), exponentials (n,)."""
        return rng.random((n_targets, 8)), rng.standard_normal((n_targets, 4)), rng.exponential(1.0, n_targets)

    def sweep_batch(self, views: list[RadarView], targets: RadarTargets, view: np.ndarray, weather: WeatherState,
                    draws: list[tuple[np.ndarray, np.ndarray, np.ndarray]] | None = None) -> list[RadarSweep]:
        """Several radar sweeps in one set of numpy passes (the per-call overhead of tens-element arrays is
        most of a sweep's cost, docs/design.md section 6 "What the simulator saves"). Each sweep gets exactly
        the bits `sweep` gave it alone: its own random draws in the same order, the same elementwise
        operations on each element, its matrix products on the same arrays, and the sorts and cell merges
        kept within it (the view index leads every key). `targets` are those of all views, sorted by `view`
        (each view's in the order `sweep` would get them). `draws`: each view's `Radar.draws`, taken by the
        caller where a channel serves several views of the batch; None: drawn here from each view's rng, view
        by view (then no rng may serve two views)."""
        nv = len(views)
        bt = _bounds(view, nv)
        if draws is None:
            draws = [self.draws(v.rng, int(bt[k + 1] - bt[k])) for k, v in enumerate(views)]
        # The sensor frame: one matrix product per view on that view's own array (BLAS's bits depend on it).
        rel = [(targets.xyz[bt[k]:bt[k + 1]] - v.sensor_to_world[:3, 3]) @ v.sensor_to_world[:3, :3]
               for k, v in enumerate(views)]
        u, g, expo = (np.concatenate([dr[i] for dr in draws]) for i in range(3))
        rel = np.concatenate(rel)

        r = np.hypot(rel[:, 0], rel[:, 1])
        az = np.degrees(np.arctan2(rel[:, 1], rel[:, 0]))
        in_near = (np.abs(az) <= NEAR_FOV_DEG) & (r <= NEAR_RANGE_M)
        in_far = (np.abs(az) <= FAR_FOV_DEG) & (r <= FAR_RANGE_M)
        cand = np.flatnonzero((in_near | in_far) & (r >= MIN_RANGE_M))

        rain_db = 2.0 * r[cand] / 1000.0 * radar_attenuation_db_per_km(weather.rain_rate_mm_h) if weather.is_rain else 0.0
        path_db = 40.0 * np.log10(np.maximum(r[cand], 0.5))
        snr_near = np.where(in_near[cand], C_NEAR_DB + targets.rcs_dbsm[cand] - path_db - near_pattern_loss_db(az[cand]), -np.inf)
        snr_far = np.where(in_far[cand], C_FAR_DB + targets.rcs_dbsm[cand] - path_db - far_pattern_loss_db(az[cand]), -np.inf)
        far_beam = snr_far > snr_near
        snr_db = np.maximum(snr_near, snr_far) - rain_db

        # Occlusion (ghosts travel via the wall; their blocking is not modelled). Targets below 0 dB SNR
        # are detected with P_d < 1e-3 (Swerling I) and occlusion only lowers it: they skip the test.
        real = (targets.kind[cand] != TargetKind.GHOST) & (snr_db > 0.0)
        if real.any():
            ci = cand[real]
            occ = [v.occluders for v in views]
            blocker = segments_blocked_batch(np.stack([v.sensor_to_world[:3, 3] for v in views]), targets.xyz[ci], view[ci],
                                             occ, targets.owner[ci])
            loss = np.zeros(len(ci))
            hit = np.flatnonzero(blocker >= 0)
            if len(hit):
                # The blocker's owner, in its view's occluders (all views' owners end to end).
                base = np.cumsum([len(o) for o in occ]) - [len(o) for o in occ]
                by_agent = np.concatenate([o.owner for o in occ])[base[view[ci[hit]]] + blocker[hit]] >= 0
                loss[hit[by_agent]] = VEHICLE_OCCLUSION_LOSS_DB
                loss[hit[~by_agent]] = np.inf
            snr_db[real] -= loss  # x - 0.0 is x: targets nothing blocks keep their SNR

        snr = 10.0 ** (snr_db / 10.0)
        power = (1.0 + snr) * expo[cand]  # Swerling I: signal + noise power is exponential about 1 + SNR
        det = power > DETECTION_THRESHOLD
        d = cand[det]
        far_beam, power, snr = far_beam[det], power[det], snr[det]
        margin_db = 10 * np.log10(power / DETECTION_THRESHOLD)

        # Resolution cells: one cluster per beam/range/azimuth cell (the strongest).
        res_r = np.where(far_beam, RANGE_RESOLUTION_FAR_M, RANGE_RESOLUTION_NEAR_M)
        res_a = np.where(far_beam, ANGLE_RESOLUTION_FAR_DEG, _interp_table(ANGLE_RESOLUTION_NEAR_DEG, az[d]))
        # One int64 key per cell: view (< 1e6), beam, range bin (< 1e5), azimuth bin (|bin| < 1e4, shifted positive).
        cell = (view[d] * 10**11 + far_beam.astype(np.int64) * 10**9 + np.floor(r[d] / res_r).astype(np.int64) * 10**4
                + np.floor(az[d] / res_a).astype(np.int64) + 5000)
        order = np.argsort(-power, kind="stable")
        first, counts = _first_of_each(cell[order])
        keep = order[first]
        merged = np.zeros(len(d), bool)
        merged[keep] = counts > 1
        # The strongest first within each view (two stable sorts: by power, then by view), at most
        # max_detections a view.
        keep = keep[np.argsort(-power[keep], kind="stable")]
        keep = keep[np.argsort(view[d[keep]], kind="stable")]
        vk = view[d[keep]]
        keep = keep[np.arange(len(keep)) - np.searchsorted(vk, vk, side="left") < self.spec.max_detections]
        d, far_beam, power, margin_db, merged, snr = (a[keep] for a in (d, far_beam, power, margin_db, merged, snr))
        vd = view[d]
        b = _bounds(vd, nv)

        # Measurement noise.
        sig_r = np.where(far_beam, RANGE_ACCURACY_FAR_M, RANGE_ACCURACY_NEAR_M)
        sig_a = np.where(far_beam, AZIMUTH_ACCURACY_FAR_DEG, _interp_table(AZIMUTH_ACCURACY_NEAR_DEG, az[d]))
        r_m = np.maximum(r[d] + sig_r * g[d, 0], MIN_RANGE_M)
        az_m = np.radians(az[d] + sig_a * g[d, 1])
        x = np.round(r_m * np.cos(az_m) / DIST_RESOLUTION_M) * DIST_RESOLUTION_M
        y = np.round(r_m * np.sin(az_m) / DIST_RESOLUTION_M) * DIST_RESOLUTION_M
        # Velocities are resolved along the reported position's line of sight (as in real nuScenes files:
        # (vx_comp, vy_comp) is parallel to (x, y) exactly).
        norm = np.maximum(np.hypot(x, y), 1e-6)
        ux, uy = np.where(norm > 1e-5, x / norm, np.cos(az_m)), np.where(norm > 1e-5, y / norm, np.sin(az_m))

        # Doppler: radial velocity of the target relative to the moving sensor (sensor frame: one matrix
        # product per view on its own detections, as alone).
        v_t, v_s = [], []
        for k, v in enumerate(views):
            rot = v.sensor_to_world[:3, :3]
            dk = d[b[k]:b[k + 1]]
            v_t.append(np.concatenate([targets.velocity[dk], np.zeros((len(dk), 1))], axis=1) @ rot)
            v_s.append(np.append(v.sensor_velocity_world[:2], 0.0) @ rot)
        v_t = np.concatenate(v_t)
        v_s = np.stack(v_s)[vd]  # (n, 3): each detection's sensor velocity
        u_true = rel[d, :2] / np.maximum(r[d], 1e-6)[:, None]
        vr_true = np.einsum("nk,nk->n", v_t[:, :2] - v_s[:, :2], u_true)
        vr_comp_true = np.einsum("nk,nk->n", v_t[:, :2], u_true)
        sig_v = np.hypot(VELOCITY_ACCURACY_MPS, targets.doppler_spread[d])
        vr = vr_true + sig_v * g[d, 2]
        cos_a = np.maximum(ux, 0.2)  # VrelLong = v_r / cos(azimuth), bounded at the FoV edge
        vx = np.round(vr / cos_a / VREL_RESOLUTION_MPS) * VREL_RESOLUTION_MPS
        vr_reported = vx * cos_a
        vr_comp = vr_reported + (v_s[:, 0] * ux + v_s[:, 1] * uy)
        rcs_est = targets.rcs_dbsm[d] + 10 * np.log10(np.maximum(power - 1.0, 1e-3) / np.maximum(snr, 1e-12))

        kind = targets.kind[d]
        strong = margin_db >= WEAK_MARGIN_DB
        pts = radar_points(len(d))
        pts["x"], pts["y"], pts["z"] = x, y, 0.0
        pts["rcs"] = np.round(rcs_est / RCS_RESOLUTION_DBSM) * RCS_RESOLUTION_DBSM
        pts["vx"], pts["vy"] = vx, 0.0
        pts["vx_comp"], pts["vy_comp"] = vr_comp * ux, vr_comp * uy
        pts["is_quality_valid"] = 1
        row = 2 * kind.astype(np.int64) + strong.astype(np.int64)
        pts["invalid_state"] = _choose(_INVALID_T, row, u[d, 0])
        pts["ambig_state"] = _choose(_AMBIG_T, row, u[d, 1])
        pts["pdh0"] = _choose(_PDH0_T, row, u[d, 2])
        # Merged cells are often flagged as multi-target (0x10) when otherwise valid.
        multi = merged & (pts["invalid_state"] == 0) & (u[d, 3] < 0.3)
        pts["invalid_state"][multi] = 16
        pts["dyn_prop"] = self._dyn_prop(vr_comp, targets, d, strong, u[d, 4], u[d, 5])
        sx = np.hypot(sig_r * ux, r_m * np.radians(sig_a) * uy)
        sy = np.hypot(sig_r * uy, r_m * np.radians(sig_a) * ux)
        sv = np.hypot(sig_v, VREL_RESOLUTION_MPS / np.sqrt(12)) / cos_a
        pts["x_rms"], pts["y_rms"], pts["vx_rms"] = rms_index(np.stack([sx, sy, sv]))  # elementwise: one call
        pts["vy_rms"] = _VY_RMS  # vy is never measured: the table's floor

        # Cluster list order: by range, ids 0..n-1, within each view.
        owner = targets.owner[d]
        n_cand = np.bincount(view[cand], minlength=nv)
        n_det = np.bincount(view[cand[det]], minlength=nv)
        out = []
        for k in range(nv):
            sl = slice(b[k], b[k + 1])
            order = np.argsort(r_m[sl], kind="stable")
            pk = pts[sl][order]
            pk["id"] = np.arange(len(pk), dtype=np.int16)
            out.append(RadarSweep(pk, owner[sl][order], kind[sl][order], vr_true[sl][order], vr_comp_true[sl][order],
                                  {"candidates": int(n_cand[k]), "detected": int(n_det[k])}))
        return out

    @staticmethod
    def _dyn_prop(vr_comp: np.ndarray, targets: RadarTargets, d: np.ndarray, strong: np.ndarray, u1: np.ndarray,
                  u2: np.ndarray) -> np.ndarray:
        """ARS 408 dynamic property: 0 moving, 1 stationary, 2 oncoming, 3 stationary candidate,
        4 unknown, 5 crossing stationary, 6 crossing moving, 7 stopped."""
        still = np.abs(vr_comp) < STATIONARY_MPS
        v = targets.velocity[d]
        speed = np.hypot(v[:, 0], v[:, 1])
        out = np.where(vr_comp >= 0, 0, 2).astype(np.int8)
        # Crossing: the target moves but mostly across the line of sight.
        crossing = (speed > 1.0) & (np.abs(vr_comp) < 0.5 * speed)
        out[~still & crossing] = 6
        cand_p = np.where(strong, STATIONARY_CANDIDATE_P[0], STATIONARY_CANDIDATE_P[1])
        st = np.where(u1 < cand_p, 3, 1).astype(np.int8)
        st[crossing] = 5
        st[targets.stopped[d] & (u1 < STOPPED_P)] = 7
        out[still] = st[still]
        out[u2 < DYNPROP_UNKNOWN_P] = 4
        return out


def sensor_velocity(ego_velocity_world: np.ndarray, ego_yaw_rate: float, ego_yaw: float, mount_xy: np.ndarray) -> np.ndarray:
    """World velocity of a sensor mounted at `mount_xy` (ego frame): v_ego + omega x r."""
    c, s = np.cos(ego_yaw), np.sin(ego_yaw)
    r = np.array([c * mount_xy[0] - s * mount_xy[1], s * mount_xy[0] + c * mount_xy[1]])
    return np.asarray(ego_velocity_world[:2]) + ego_yaw_rate * np.array([-r[1], r[0]])
