"""Physics of the simulated ARS 408 radars: Doppler, ego-motion compensation, rain, FoV, state fields."""

from __future__ import annotations

import numpy as np

from lirafusion.data.calibration import standard_mounts
from lirafusion.data.pointfiles import RADAR_DTYPE, RadarFilter
from lirafusion.geometry import transform_matrix, yaw_to_quaternion
from lirafusion.sim.agents import Agent, AgentSet, Role
from lirafusion.sim.radar import (
    FAR_FOV_DEG,
    FAR_RANGE_M,
    MAX_DETECTIONS,
    NEAR_FOV_DEG,
    Radar,
    RadarTargets,
    TargetKind,
    clutter_targets,
    ghost_targets,
    object_targets,
    sensor_velocity,
)
from lirafusion.sim.raycast import Solids
from lirafusion.sim.roads import straight
from lirafusion.sim.weather import WeatherState
from lirafusion.sim.world import Reflectors

EGO_XY = np.array([200.0, 200.0])


def _radar_pose(channel: str, ego_yaw: float = 0.0) -> tuple[np.ndarray, np.ndarray]:
    m = standard_mounts()[channel].mount
    ego = transform_matrix([EGO_XY[0], EGO_XY[1], 0.0], yaw_to_quaternion(ego_yaw))
    return ego @ transform_matrix(m.translation, m.rotation), m.translation[:2]


def _point_targets(xy: np.ndarray, vel: np.ndarray, rcs: float, kind: TargetKind) -> RadarTargets:
    n = len(xy)
    return RadarTargets(np.concatenate([xy, np.full((n, 1), 0.6)], axis=1), vel, np.full(n, rcs),
                        np.full(n, kind, np.int8), np.arange(n, dtype=np.int32) if kind == TargetKind.OBJECT else
                        np.full(n, -1, np.int32), np.zeros(n), np.zeros(n, bool))


def _los(points: np.ndarray) -> np.ndarray:
    u = np.stack([points["x"], points["y"]], axis=1).astype(np.float64)
    return u / np.linalg.norm(u, axis=1, keepdims=True)


def _field(rng: np.random.Generator, n: int, s2w: np.ndarray, r_max: float = 60.0) -> np.ndarray:
    """n world positions spread over the near beam of the radar at s2w."""
    r = rng.uniform(5.0, r_max, n)
    az = np.radians(rng.uniform(-50.0, 50.0, n))
    local = np.stack([r * np.cos(az), r * np.sin(az), np.zeros(n)], axis=1)
    return (local @ s2w[:3, :3].T + s2w[:3, 3])[:, :2]


def test_radial_velocity_is_the_projection_on_the_line_of_sight() -> None:
    rng = np.random.default_rng(0)
    radar = Radar()
    ego_v = np.array([8.0, 0.0])
    ego_w = 0.15  # rad/s, turning
    errs, errs_comp = [], []
    for ch in ("RADAR_FRONT", "RADAR_FRONT_LEFT", "RADAR_BACK_RIGHT"):
        s2w, mount_xy = _radar_pose(ch)
        v_sensor = sensor_velocity(ego_v, ego_w, 0.0, mount_xy)
        xy = _field(rng, 60, s2w)
        vel = rng.uniform(-12.0, 12.0, (60, 2))
        sw = radar.sweep(s2w, v_sensor, _point_targets(xy, vel, 20.0, TargetKind.OBJECT), Solids.empty(),
                         WeatherState.clear(), rng)
        p = sw.points
        assert len(p) > 20
        u = _los(p)
        rot = s2w[:2, :2]
        v_t = vel[sw.owner] @ rot  # target velocity in the sensor frame
        v_s = v_sensor @ rot
        radial = p["vx"] * u[:, 0] + p["vy"] * u[:, 1]
        radial_comp = p["vx_comp"] * u[:, 0] + p["vy_comp"] * u[:, 1]
        errs.append(radial - np.einsum("nk,nk->n", v_t - v_s, u))
        errs_comp.append(radial_comp - np.einsum("nk,nk->n", v_t, u))
        # nuScenes' convention: vy is 0 (VrelLong only) and (vx_comp, vy_comp) points along the line of sight.
        assert np.all(p["vy"] == 0)
        cross = p["vx_comp"] * u[:, 1] - p["vy_comp"] * u[:, 0]
        assert np.abs(cross).max() < 1e-4
    e, ec = np.concatenate(errs), np.concatenate(errs_comp)
    # Noise: 0.25 m/s VrelLong quantisation (/cos az), 0.03 m/s Doppler accuracy, and the azimuth
    # noise (up to a few degrees at the edge of the near beam) on a up-to-20 m/s relative velocity.
    assert np.median(np.abs(e)) < 0.15 and np.median(np.abs(ec)) < 0.15
    assert np.percentile(np.abs(e), 95) < 0.6 and np.percentile(np.abs(ec), 95) < 0.6


def test_compensated_velocity_of_static_clutter_is_zero() -> None:
    rng = np.random.default_rng(1)
    radar = Radar()
    ego_v, ego_w = np.array([10.0, 0.0]), 0.1
    raw, comp = [], []
    for ch in ("RADAR_FRONT", "RADAR_FRONT_RIGHT", "RADAR_BACK_LEFT"):
        s2w, mount_xy = _radar_pose(ch)
        xy = _field(rng, 80, s2w)
        targets = RadarTargets.concat([_point_targets(xy, np.zeros((80, 2)), 5.0, TargetKind.STATIC),
                                       clutter_targets(s2w, rng)])
        sw = radar.sweep(s2w, sensor_velocity(ego_v, ego_w, 0.0, mount_xy), targets, Solids.empty(),
                         WeatherState.clear(), rng)
        p = sw.points
        raw.append(np.hypot(p["vx"], p["vy"]))
        comp.append(np.hypot(p["vx_comp"], p["vy_comp"]))
    raw, comp = np.concatenate(raw), np.concatenate(comp)
    assert len(comp) > 60
    assert np.median(raw) > 3.0  # the radar itself sees the world rush past
    assert np.median(comp) < 0.1 and np.percentile(comp, 95) < 0.35


def test_rain_leaves_radar_detections_nearly_unchanged() -> None:
    radar = Radar()
    s2w, mount_xy = _radar_pose("RADAR_FRONT")
    rng = np.random.default_rng(2)
    xy = _field(rng, 100, s2w, r_max=65.0)
    far = (np.stack([rng.uniform(70, 240, 40), rng.uniform(-15, 15, 40)], axis=1) * [1, 0.1]) + s2w[:2, 3]
    targets = _point_targets(np.concatenate([xy, far]), np.zeros((140, 2)), 8.0, TargetKind.STATIC)
    counts = {}
    for name, w in (("clear", WeatherState.clear()), ("rain", WeatherState.rain(25.0))):
        counts[name] = sum(len(radar.sweep(s2w, np.zeros(2), targets, Solids.empty(), w, np.random.default_rng(k)).points)
                           for k in range(10))
    assert counts["clear"] > 500
    assert abs(counts["rain"] / counts["clear"] - 1) < 0.1, counts


def test_detections_stay_in_the_field_of_view_and_the_125_limit() -> None:
    radar = Radar()
    s2w, _ = _radar_pose("RADAR_FRONT")
    rng = np.random.default_rng(3)
    r = rng.uniform(1, 300, 600)
    az = np.radians(rng.uniform(-180, 180, 600))
    xy = (np.stack([r * np.cos(az), r * np.sin(az), np.zeros(600)], axis=1) @ s2w[:3, :3].T + s2w[:3, 3])[:, :2]
    sw = radar.sweep(s2w, np.zeros(2), _point_targets(xy, np.zeros((600, 2)), 25.0, TargetKind.STATIC), Solids.empty(),
                     WeatherState.clear(), rng)
    p = sw.points
    assert p.dtype == RADAR_DTYPE
    assert 50 < len(p) <= MAX_DETECTIONS
    rr = np.hypot(p["x"], p["y"])
    a = np.degrees(np.abs(np.arctan2(p["y"], p["x"])))
    assert np.all(a <= NEAR_FOV_DEG + 6) and np.all(rr <= FAR_RANGE_M + 2)
    assert np.all((a <= FAR_FOV_DEG + 1) | (rr <= 72.0))  # beyond the near beam only the far beam sees
    assert np.all(p["z"] == 0) and np.array_equal(p["id"], np.arange(len(p)))
    assert np.all(np.diff(rr) >= -0.3)  # the cluster list is sorted by range (ids in that order)


def _street_with_traffic(n_cars: int) -> tuple[AgentSet, Reflectors]:
    """Cars moving both ways on a straight street past a long façade 8 m left of the ego."""
    road = straight(EGO_XY - [100.0, 0.0], 0.0, 300.0)
    fwd, back = road.offset(-1.75), road.offset(1.75).reversed()
    agents = []
    for i in range(n_cars):
        path = fwd if i % 2 == 0 else back
        agents.append(Agent(i, "car", "vehicle.car", np.array([1.9, 4.6, 1.6]), Role.VEHICLE, path,
                            90.0 + 12.0 * (i // 2) + (5.0 if i % 2 else 0.0), 6.0 + i % 3, rcs_dbsm=12.0))
    wall = Reflectors(np.array([[100.0, 208.0]]), np.array([[400.0, 208.0]]), np.array([6.0]))
    return AgentSet(agents), wall


def test_ghosts_and_clutter_are_mostly_flagged_objects_mostly_kept() -> None:
    agents, wall = _street_with_traffic(12)
    radar = Radar()
    flt = RadarFilter()
    kept: dict[int, list[bool]] = {k: [] for k in TargetKind}
    rng = np.random.default_rng(4)
    for t in np.linspace(0.0, 3.0, 12):
        st = agents.states(float(t))
        for ch in ("RADAR_FRONT", "RADAR_FRONT_LEFT", "RADAR_BACK_LEFT"):
            s2w, mount_xy = _radar_pose(ch)
            obj = object_targets(agents, st, s2w[:2, 3], FAR_RANGE_M)
            targets = RadarTargets.concat([obj, clutter_targets(s2w, rng), ghost_targets(obj, wall, s2w[:2, 3])])
            sw = radar.sweep(s2w, np.array([5.0, 0.0]), targets, Solids.empty(), WeatherState.clear(), rng)
            m = flt.mask(sw.points)
            for k in TargetKind:
                kept[k].extend(m[sw.kind == k].tolist())
    assert len(kept[TargetKind.GHOST]) > 20 and len(kept[TargetKind.CLUTTER]) > 20
    assert np.mean(kept[TargetKind.OBJECT]) > 0.55
    assert np.mean(kept[TargetKind.GHOST]) < 0.15
    assert np.mean(kept[TargetKind.CLUTTER]) < 0.2
    # Not perfectly: some artefacts pass the filters, as in real data.
    assert np.mean(kept[TargetKind.GHOST] + kept[TargetKind.CLUTTER]) > 0.0


def test_ghost_is_the_mirror_image_behind_the_wall() -> None:
    agents, wall = _street_with_traffic(2)
    st = agents.states(0.0)
    radar_xy = EGO_XY + [3.4, 0.0]
    obj = object_targets(agents, st, radar_xy, FAR_RANGE_M)
    ghosts = ghost_targets(obj, wall, radar_xy)
    assert len(ghosts) > 0
    # The wall is y = 208: each ghost lies behind it at the mirrored distance, moving with the mirrored velocity.
    assert np.all(ghosts.xyz[:, 1] > 208.0)
    src = {tuple(np.round(p, 6)) for p in obj.xyz[:, 0:2] * [1, -1] + [0, 2 * 208.0]}
    assert all(tuple(np.round(g, 6)) in src for g in ghosts.xyz[:, 0:2])
    assert np.all(ghosts.rcs_dbsm <= obj.rcs_dbsm.max() - 6.0 + 1e-9)


def test_detection_falls_with_range_and_rcs() -> None:
    radar = Radar()
    s2w, _ = _radar_pose("RADAR_FRONT")

    def rate(r: float, rcs: float, az_deg: float = 0.0) -> float:
        a = np.radians(az_deg)
        xy = (s2w[:3, :3] @ [r * np.cos(a), r * np.sin(a), 0.0] + s2w[:3, 3])[None, :2]
        hits = sum(len(radar.sweep(s2w, np.zeros(2), _point_targets(xy, np.zeros((1, 2)), rcs, TargetKind.OBJECT),
                                   Solids.empty(), WeatherState.clear(), np.random.default_rng(k)).points)
                   for k in range(300))
        return hits / 300

    car_near, car_far = rate(40.0, 10.0), rate(240.0, 10.0)
    assert car_near > 0.95 and 0.3 < car_far < 0.75  # the datasheet's 250 m for a car-sized target
    # A pedestrian (-8 dBsm) off boresight is seen by the near beam only: near yes, far rarely; on
    # boresight the far beam's gain still sees it at 60 m.
    ped_near, ped_far, ped_boresight = rate(15.0, -8.0, 30.0), rate(45.0, -8.0, 30.0), rate(60.0, -8.0, 0.0)
    assert ped_near > 0.8 and ped_far < 0.3 and ped_boresight > 0.5


def test_radar_helpers_have_the_bits_of_the_numpy_calls_they_replace() -> None:
    """_norm2 and _first_of_each stand in for np.linalg.norm and np.unique in the radar's hot path (issue 25):
    they must return exactly what those return, or the frozen output would move."""
    from lirafusion.sim.radar import _first_of_each, _norm2

    rng = np.random.default_rng(0)
    for shape in ((1, 2), (7, 2), (500, 2), (150, 8, 2)):
        v = rng.normal(0.0, 100.0, shape) * rng.choice([1e-3, 1.0, 1e3], shape)
        assert np.array_equal(_norm2(v), np.linalg.norm(v, axis=-1))
    for n in (0, 1, 5, 200):
        keys = rng.integers(0, max(n // 3, 1), n) * 10**4 + rng.integers(0, 3, n)
        _, first, counts = np.unique(keys, return_index=True, return_counts=True)
        got_first, got_counts = _first_of_each(keys)
        assert np.array_equal(got_first, first) and np.array_equal(got_counts, counts)


def test_a_batch_of_sweeps_gives_each_sweep_the_bits_it_gets_alone() -> None:
    """scenes.py simulates the radar sweeps between two LiDAR sweeps as one batch (issue 25): every sweep of
    it, targets included, must be byte for byte the sweep it is alone (the simulator's output is frozen)."""
    from lirafusion.sim.radar import RadarView, ghost_targets_batch, object_targets_batch, static_targets, static_targets_batch
    from lirafusion.sim.world import StaticScatterers

    agents, wall = _street_with_traffic(14)
    rng = np.random.default_rng(7)
    n = 2500
    scat = StaticScatterers(np.concatenate([rng.uniform(150.0, 250.0, (n, 2)), rng.uniform(0.0, 3.0, (n, 1))], axis=1),
                            rng.normal(5.0, 8.0, n), np.zeros(n, np.int8))
    p0 = rng.uniform(150.0, 250.0, (6, 2))
    walls = Reflectors(np.concatenate([wall.p0, p0]), np.concatenate([wall.p1, p0 + rng.normal(0.0, 20.0, (6, 2))]),
                       np.concatenate([wall.loss_db, rng.uniform(3.0, 9.0, 6)]))
    views = [("RADAR_FRONT", 0.3, 0.0), ("RADAR_FRONT_LEFT", 0.34, 0.05), ("RADAR_BACK_LEFT", 0.41, 0.1),
             ("RADAR_BACK_RIGHT", 0.47, -0.2), ("RADAR_FRONT_RIGHT", 0.5, 0.3)]
    weather = WeatherState.rain(8.0)
    radar = Radar()

    def inputs(k: int):
        ch, t, yaw = views[k]
        s2w, mount_xy = _radar_pose(ch, yaw)
        st = agents.states(t)
        return s2w, st, sensor_velocity(np.array([6.0, 0.5]), 0.1, yaw, mount_xy), agents.solids(st)

    alone = []
    for k in range(len(views)):
        s2w, st, v, occ = inputs(k)
        r = np.random.default_rng(k)
        obj = object_targets(agents, st, s2w[:2, 3], FAR_RANGE_M)
        targets = RadarTargets.concat([obj, static_targets(scat, s2w[:2, 3], FAR_RANGE_M), clutter_targets(s2w, r),
                                       ghost_targets(obj, walls, s2w[:2, 3])])
        alone.append(radar.sweep(s2w, v, targets, occ, weather, r))
    assert sum(len(sw.points) == MAX_DETECTIONS for sw in alone) >= 1 and all(len(sw.points) for sw in alone)
    assert sum(int((sw.kind == TargetKind.GHOST).sum()) for sw in alone) > 0

    ins = [inputs(k) for k in range(len(views))]
    rngs = [np.random.default_rng(k) for k in range(len(views))]
    radar_xy = np.stack([s2w[:2, 3] for s2w, *_ in ins])
    objects, o_view = object_targets_batch(agents, [st for _, st, _, _ in ins], radar_xy, FAR_RANGE_M)
    statics, s_view = static_targets_batch(scat, radar_xy, FAR_RANGE_M)
    clutter = [clutter_targets(s2w, r) for (s2w, *_), r in zip(ins, rngs)]
    ghosts, g_view = ghost_targets_batch(objects, o_view, walls, radar_xy)
    view = np.concatenate([o_view, s_view, np.repeat(np.arange(len(views)), [len(c) for c in clutter]), g_view])
    perm = np.argsort(view, kind="stable")
    t = RadarTargets.concat([objects, statics, *clutter, ghosts])
    t = RadarTargets(t.xyz[perm], t.velocity[perm], t.rcs_dbsm[perm], t.kind[perm], t.owner[perm], t.doppler_spread[perm],
                     t.stopped[perm])
    batch = radar.sweep_batch([RadarView(s2w, v, occ, r) for (s2w, _, v, occ), r in zip(ins, rngs)], t, view[perm], weather)
    for a, b in zip(alone, batch):
        assert a.points.tobytes() == b.points.tobytes() and a.info == b.info
        for f in ("owner", "kind", "true_radial", "true_radial_comp"):
            assert getattr(a, f).tobytes() == getattr(b, f).tobytes()


def test_the_ghosts_pair_einsums_have_the_bits_of_the_table_einsums() -> None:
    """ghost_targets_batch evaluates the (target, wall) tables' two-term einsums pair by pair: the same products
    and sum per element, whatever the table's shape."""
    rng = np.random.default_rng(1)
    for t, w in ((1, 1), (7, 3), (60, 25), (200, 90)):
        q, nrm, img = rng.normal(0, 80, (t, 2)), rng.normal(0, 1, (w, 2)), rng.normal(0, 80, (t, w, 2))
        ti, wi = np.repeat(np.arange(t), w), np.tile(np.arange(w), t)
        assert np.array_equal(np.einsum("tk,wk->tw", q, nrm).ravel(), np.einsum("pk,pk->p", q[ti], nrm[wi]))
        assert np.array_equal(np.einsum("twk,wk->tw", img, nrm).ravel(),
                              np.einsum("pk,pk->p", img.reshape(-1, 2), nrm[wi]))


def test_the_ghosts_pair_preselection_drops_no_ghost(monkeypatch) -> None:
    """ghost_targets_batch leaves out (target, wall) pairs whose feet on the wall line both lie beyond one end of
    the segment: on random streets with many walls it gives exactly what every pair's full test gives."""
    import lirafusion.sim.radar as radar_mod

    rng = np.random.default_rng(11)
    agents, _ = _street_with_traffic(16)
    for trial in range(6):
        k = 40
        p0 = EGO_XY + rng.uniform(-70.0, 70.0, (k, 2))
        walls = Reflectors(p0, p0 + rng.normal(0.0, 15.0, (k, 2)) * rng.choice([0.01, 1.0, 3.0], (k, 1)),
                           rng.uniform(3.0, 9.0, k))
        radar_xy = EGO_XY + rng.normal(0.0, 3.0, (3, 2))
        states = [agents.states(0.3 * trial + 0.05 * v) for v in range(3)]
        objects, view = radar_mod.object_targets_batch(agents, states, radar_xy, FAR_RANGE_M)
        got, got_view = radar_mod.ghost_targets_batch(objects, view, walls, radar_xy)
        monkeypatch.setattr(radar_mod, "GHOST_FOOT_MARGIN_M", np.inf)  # every pair tested
        ref, ref_view = radar_mod.ghost_targets_batch(objects, view, walls, radar_xy)
        monkeypatch.undo()
        assert len(ref) > 10 and np.array_equal(got_view, ref_view)
        for f in ("xyz", "velocity", "rcs_dbsm", "kind", "owner", "doppler_spread", "stopped"):
            assert getattr(got, f).tobytes() == getattr(ref, f).tobytes()
