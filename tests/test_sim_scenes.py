"""Scenes: the world and its traffic, the timeline, the annotations counted from the generated returns."""

from __future__ import annotations

import numpy as np
import pytest

from lirafusion.classes import CLASSES
from lirafusion.data.sensors import LIDAR_CHANNEL, RADAR_CHANNELS
from lirafusion.geometry import count_points_in_boxes, quaternion_yaw, transform_matrix
from lirafusion.sim.materials import Material
from lirafusion.sim.scenario import build_scenario, draw_spec
from lirafusion.sim.scenes import SceneRequest, SceneSimulator


@pytest.fixture(scope="module")
def short_scene():
    sim = SceneSimulator(SceneRequest("scene-0061", rain=False, seed=(7, 1), duration_s=1.0))
    sweeps = list(sim.sweeps())
    return sim, sweeps, sim.scene(sweeps)


def test_scenario_is_deterministic_and_seed_dependent() -> None:
    def plan(seed):
        rng = np.random.default_rng(seed)
        sc = build_scenario(draw_spec(rng, rain=False), rng)
        st = sc.agents.states(3.0)
        return sc, st

    a, sa = plan(5)
    b, sb = plan(5)
    c, _ = plan(6)
    assert len(a.agents) == len(b.agents) and np.array_equal(sa.xy, sb.xy)
    assert np.array_equal(a.world.ground.material, b.world.ground.material)
    assert len(a.agents) != len(c.agents) or not np.array_equal(a.world.solids.center, c.world.solids.center)


@pytest.mark.parametrize("seed", [0, 1, 2, 3])
def test_worlds_are_positive_drivable_and_collision_free(seed: int) -> None:
    rng = np.random.default_rng(seed)
    sc = build_scenario(draw_spec(rng, rain=False), rng)
    world = sc.world
    assert world.solids.center[:, :2].min() > 0
    # The ego drives on asphalt for the whole scene, inside the map.
    ego = np.array([sc.ego_pose(t)[0] for t in np.linspace(0, sc.spec.duration_s, 21)])
    assert np.all(ego > 100.0)
    mat = world.ground.lookup(ego)
    assert np.all((mat == Material.ASPHALT) | (mat == Material.LANE_PAINT))
    assert world.ground.drivable_mask().max() == 255
    # Moving agents never overlap each other (their footprints, at a few instants).
    from shapely.geometry import Polygon

    from lirafusion.geometry import bev_corners

    for t in (0.0, 7.0, 14.0):
        st = sc.agents.states(t)
        idx = np.flatnonzero(st.active)
        corners = bev_corners(st.center[idx], st.wlh[idx][:, [1, 0, 2]] * 0.9, st.yaw[idx])
        polys = [Polygon(c) for c in corners]
        for i in range(len(polys)):
            for j in range(i + 1, len(polys)):
                if np.linalg.norm(st.xy[idx[i]] - st.xy[idx[j]]) < 20 and polys[i].intersects(polys[j]):
                    pytest.fail(f"agents {idx[i]} ({sc.agents.agents[idx[i]].cls}) and {idx[j]} "
                                f"({sc.agents.agents[idx[j]].cls}) overlap at t={t}")


def test_all_detection_classes_and_attributes_appear() -> None:
    from nuscenes.eval.detection.utils import category_to_detection_name

    seen_cls, seen_attr = set(), set()
    for seed in range(12):
        rng = np.random.default_rng(seed)
        sc = build_scenario(draw_spec(rng, rain=False), rng)
        for i, a in enumerate(sc.agents.agents):
            seen_cls.add(category_to_detection_name(a.category))
            seen_attr.add(sc.agents.attribute(i, float(sc.agents.states(0.0).speed[i])))
    assert set(CLASSES) <= seen_cls
    assert {"vehicle.moving", "vehicle.parked", "vehicle.stopped", "pedestrian.moving", "pedestrian.standing",
            "cycle.with_rider", "cycle.without_rider", None} <= seen_attr


def test_timeline_keyframes_and_sensor_rates(short_scene) -> None:
    sim, sweeps, scene = short_scene
    lid = [s for s in sweeps if s.channel == LIDAR_CHANNEL]
    assert [s.timestamp for s in lid if s.keyframe is not None] == scene.keyframe_timestamps
    assert np.allclose(np.diff([s.timestamp for s in lid]), 50_000, atol=2_000)  # 20 Hz
    assert np.allclose(np.diff(scene.keyframe_timestamps), 500_000, atol=2_000)  # 2 Hz samples
    for ch in RADAR_CHANNELS:
        ts = np.array([s.timestamp for s in sweeps if s.channel == ch])
        assert 1e6 / np.mean(np.diff(ts)) == pytest.approx(13.0, abs=0.3)
        keys = [s.keyframe for s in sweeps if s.channel == ch and s.keyframe is not None]
        assert keys == list(range(len(scene.keyframe_timestamps)))
    # The ego rides on the road's crown (docs/design.md §6): its pose's z is the ground height under
    # it, between the kerb line's 0 and the crown's cap (nuScenes' own poses are flat, z = 0).
    assert all(0.0 <= s.ego_pose.translation[2] <= 0.1 + 1e-9 for s in sweeps)


def test_annotations_count_the_generated_returns(short_scene) -> None:
    sim, sweeps, scene = short_scene
    sensors = {s.channel: s for s in scene.sensors}
    for k, anns in enumerate(scene.annotations):
        assert anns, "every keyframe has annotated objects"
        lid = next(s for s in sweeps if s.channel == LIDAR_CHANNEL and s.keyframe == k)
        m = sensors[LIDAR_CHANNEL].mount
        tf = transform_matrix(lid.ego_pose.translation, lid.ego_pose.rotation) @ transform_matrix(m.translation, m.rotation)
        xyz = lid.points[:, :3].astype(np.float64) @ tf[:3, :3].T + tf[:3, 3]
        center = np.array([a.translation for a in anns])
        lwh = np.array([[a.size[1], a.size[0], a.size[2]] for a in anns])
        yaw = np.array([quaternion_yaw(a.rotation) for a in anns])
        assert np.array_equal(count_points_in_boxes(xyz, center, lwh, yaw), [a.num_lidar_pts for a in anns])
        assert sum(a.num_radar_pts for a in anns) > 0
        assert all(1 <= a.visibility <= 4 for a in anns)
        ids = [a.track_id for a in anns]
        assert len(ids) == len(set(ids))
    # Seen objects near the ego get points; tracks persist across keyframes.
    first = {a.track_id for a in scene.annotations[0]}
    last = {a.track_id for a in scene.annotations[-1]}
    assert len(first & last) > 0.5 * len(first)


def test_description_marks_rain_the_nuscenes_way() -> None:
    wet = SceneSimulator(SceneRequest("scene-0103", rain=True, seed=(1,), duration_s=1.0))
    dry = SceneSimulator(SceneRequest("scene-0103", rain=False, seed=(1,), duration_s=1.0))
    assert wet.scenario.description().startswith("Rain, ")
    assert "rain" not in dry.scenario.description().lower()
    assert wet.spec.weather.rain_rate_mm_h > 0 and dry.spec.weather.rain_rate_mm_h == 0


def test_ego_poses_in_one_pass_have_the_bits_of_ego_pose() -> None:
    """The simulator evaluates the ego's poses vectorised (issue 25); each row must be `ego_pose` at that time
    bit for bit, or the frozen output would move."""
    for seed in (0, 1, 2):
        rng = np.random.default_rng(seed)
        sc = build_scenario(draw_spec(rng, rain=False), rng)
        ts = np.r_[np.linspace(-0.05, 20.05, 157), rng.uniform(0.0, 20.0, 40)]
        xy, yaw, vel, w = sc.ego_poses(ts)
        for i, t in enumerate(ts):
            xy_i, yaw_i, vel_i, w_i = sc.ego_pose(float(t))
            assert np.array_equal(xy[i], xy_i) and yaw[i] == yaw_i and np.array_equal(vel[i], vel_i) and w[i] == w_i


def test_radar_batches_change_no_sweep(monkeypatch) -> None:
    """The radar sweeps are simulated in batches spanning several LiDAR sweeps, a channel appearing more than once
    in a batch (issue 25): every sweep is byte for byte the one simulated with a batch per radar sweep."""
    import lirafusion.sim.scenes as scenes

    def radar_sweeps(batch: int) -> list[bytes]:
        monkeypatch.setattr(scenes, "RADAR_BATCH_LIDAR_SWEEPS", batch)
        sim = SceneSimulator(SceneRequest("scene-0061", rain=True, seed=(7, 1), duration_s=1.0))
        return [sw.channel.encode() + sw.points.tobytes() for sw in sim.sweeps() if sw.channel != LIDAR_CHANNEL]

    one = radar_sweeps(1)
    assert len(one) > 30 and radar_sweeps(scenes.RADAR_BATCH_LIDAR_SWEEPS) == one and radar_sweeps(9) == one


def test_agent_states_at_many_times_have_the_bits_of_each_time_alone() -> None:
    """AgentSet.states_at evaluates a radar batch's instants in one pass (issue 25): each instant's states are
    exactly those of states(t), platoons' speed profiles and agents leaving the world included."""
    rng = np.random.default_rng(4)
    agents = build_scenario(draw_spec(rng, rain=False), rng).agents
    ts = np.r_[np.linspace(-0.5, 25.0, 37), 3.0, 3.0]
    batch = agents.states_at(ts)
    assert len(agents._profiles) >= 1  # a platoon's speed profile is among them
    for t, got in zip(ts, batch):
        ref = agents.states(float(t))
        for f in ("active", "xy", "yaw", "velocity", "z_base", "wlh", "travelled"):
            assert getattr(got, f).tobytes() == getattr(ref, f).tobytes(), (t, f)
    assert not batch[0].active.all() and not batch[-2].active.all()  # some agents have left or not yet come
