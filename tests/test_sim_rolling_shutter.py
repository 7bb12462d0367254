"""The LiDAR sweep as the HDL-32E records it: columns fire over the 50 ms rotation, the ego's motion
is compensated to the sweep's timestamp and a moving object's points carry its motion
(docs/design.md §6 "Motion as the sensors record it")."""

from __future__ import annotations

import numpy as np

from lirafusion.data.calibration import standard_mounts
from lirafusion.geometry import transform_matrix
from lirafusion.sim.lidar import SOURCE_STATIC, SWEEP_DURATION_S, Lidar
from lirafusion.sim.materials import Material
from lirafusion.sim.mesh import TriMesh, boxes_mesh
from lirafusion.sim.mesh_cast import MeshCaster
from lirafusion.sim.weather import WeatherState
from lirafusion.sim.world import GroundMap

ORIGIN = np.array([200.0, 200.0])
MOUNT = standard_mounts()["LIDAR_TOP"].mount
MOUNT_TF = transform_matrix(MOUNT.translation, MOUNT.rotation)


def _ego(xy, yaw: float = 0.0) -> np.ndarray:
    return transform_matrix([xy[0], xy[1], 0.0], [np.cos(yaw / 2), 0, 0, np.sin(yaw / 2)])


def _ground() -> GroundMap:
    return GroundMap(np.full((4000, 4000), Material.ASPHALT, np.uint8))


def _column_poses(lidar: Lidar, ego_xy_at_end: np.ndarray, ego_v: np.ndarray) -> np.ndarray:
    """Sensor-to-world per column for an ego driving straight at ego_v (heading +x)."""
    tc = lidar.column_times(MOUNT_TF)
    return np.stack([_ego(ego_xy_at_end + ego_v * t) @ MOUNT_TF for t in tc])


def _sweep(lidar: Lidar, caster: MeshCaster, dynamic: TriMesh, ego_v: np.ndarray, agent_v: np.ndarray,
           agent_xy: np.ndarray, seed: int = 0):
    s2w = _ego(ORIGIN) @ MOUNT_TF
    t_pass = lidar.azimuth_times(s2w, MOUNT_TF, agent_xy)
    posed = dynamic
    if len(agent_xy):  # agent k where it is when the beam passes it
        posed = TriMesh(dynamic.vertices + np.repeat(np.c_[agent_v * t_pass[:, None], np.zeros(len(agent_xy))],
                                                     len(dynamic.vertices) // len(agent_xy), axis=0),
                        dynamic.triangles, dynamic.material, dynamic.reflectance, dynamic.owner)
    vel3 = np.c_[agent_v, np.zeros(len(agent_v))]
    sw = lidar.sweep_rolling(caster, _column_poses(lidar, ORIGIN, ego_v), s2w, posed, vel3, t_pass,
                             lidar.column_times(MOUNT_TF), _ground(), WeatherState.clear(), np.random.default_rng(seed))
    world = sw.points[:, :3].astype(np.float64) @ s2w[:3, :3].T + s2w[:3, 3]
    return sw, world, t_pass


def test_column_times_span_one_rotation_starting_behind_the_car() -> None:
    lidar = Lidar()
    tc = lidar.column_times(MOUNT_TF)
    assert tc.min() > -SWEEP_DURATION_S - 1e-9 and tc.max() <= 0.0
    assert tc.max() - tc.min() > 0.99 * SWEEP_DURATION_S
    # The first column to fire looks backwards (ego -x), the last one just before it again.
    first = lidar.dirs.reshape(lidar.grid.n_cols, lidar.grid.n_rows, 3)[np.argmin(tc), 0] @ MOUNT_TF[:3, :3].T
    assert first[0] < -0.99 * np.hypot(first[0], first[1])
    # Clockwise seen from above, starting behind: left (+y) a quarter rotation in, ahead (+x) half, right
    # three quarters (points 100 m out, so the sensor's 0.94 m offset from the ego origin is negligible).
    az = lidar.azimuth_times(_ego(ORIGIN) @ MOUNT_TF, MOUNT_TF, ORIGIN + np.array([[0.0, 100.0], [100.0, 0.0], [0.0, -100.0]]))
    np.testing.assert_allclose(az, np.array([-0.75, -0.5, -0.25]) * SWEEP_DURATION_S, atol=2e-4)


def test_ego_motion_is_compensated_to_the_sweep_timestamp() -> None:
    """A wall ahead and a wall to the side, the ego at 15 m/s: every wall point lands on its wall in the
    sensor frame at the timestamp, although columns fired up to 0.75 m back along the road."""
    walls = boxes_mesh(np.array([[ORIGIN[0] + 30.0, ORIGIN[1], 5.0], [ORIGIN[0], ORIGIN[1] + 12.0, 5.0]]),
                       np.array([[0.5, 40.0, 5.0], [40.0, 0.5, 5.0]]), np.zeros(2), Material.FACADE, 0.35)
    lidar = Lidar()
    sw, world, _ = _sweep(lidar, MeshCaster(walls), TriMesh.empty(), np.array([15.0, 0.0]), np.zeros((0, 2)),
                          np.zeros((0, 2)))
    on = sw.source == SOURCE_STATIC
    front = on & (world[:, 0] > ORIGIN[0] + 25) & (world[:, 1] < ORIGIN[1] + 10)
    side = on & (world[:, 1] > ORIGIN[1] + 8) & (world[:, 0] < ORIGIN[0] + 25)
    assert front.sum() > 100 and side.sum() > 100
    # Wall faces at x = +29.5 and y = +11.5; noise 2 cm (1 sigma) plus float32.
    assert np.abs(world[front, 0] - (ORIGIN[0] + 29.5)).max() < 0.12
    assert np.abs(world[side, 1] - (ORIGIN[1] + 11.5)).max() < 0.12
    # Ray origins (the sensor when each column fired) spread over the ego's 0.75 m of travel.
    assert np.ptp(sw.time) > 0.99 * SWEEP_DURATION_S


def test_points_on_a_moving_car_carry_its_motion() -> None:
    """A car 10 m to the left drives along +x at 20 m/s. Its points sit where the car was when the beam
    passed it (a quarter rotation in, ~37 ms before the timestamp: ~0.75 m behind its timestamp position), and
    within the car the later points are further along (the smear of real sweeps)."""
    lidar = Lidar()
    xy = ORIGIN + np.array([[0.0, 10.0]])
    car = boxes_mesh(np.c_[xy, [0.9]], np.array([[2.3, 0.95, 0.75]]), 0.0, Material.VEHICLE_PAINT, 0.5, owner=0)
    caster = MeshCaster(TriMesh.empty())
    still, w_still, _ = _sweep(lidar, caster, car, np.zeros(2), np.zeros((1, 2)), xy)
    moving, w_moving, t_pass = _sweep(lidar, caster, car, np.zeros(2), np.array([[20.0, 0.0]]), xy)
    on_still, on_moving = still.source == 0, moving.source == 0
    assert on_still.sum() > 50 and on_moving.sum() > 50
    shift = w_moving[on_moving, 0].mean() - w_still[on_still, 0].mean()
    expected = 20.0 * moving.time[on_moving].mean()
    assert expected < -0.6  # the left side fires a quarter rotation in: ~37 ms before the timestamp
    assert abs(shift - expected) < 0.05
    # Each point's own time: regress x (relative to the car's frame at its pass time) on the point time.
    t = moving.time[on_moving].astype(np.float64)
    assert np.ptp(t) > 1e-3
    local = w_moving[on_moving, 0] - 20.0 * t
    np.testing.assert_array_less(np.abs(local - xy[0, 0]), 2.3 + 0.1)  # on the car's length once motion is removed


def test_skipping_the_rays_the_body_stops_changes_no_point() -> None:
    """sweep_rolling does not cast the rays the car's body stops into the static scene when no static
    triangle is nearer than the body (issue 25); the points must be those of casting every ray, both in an
    open street (the skip happens) and with a branch over the bonnet (the check holds it back)."""
    from lirafusion.sim.scenes import EGO_BODY_REFLECTANCE, _ego_body_solids

    walls = boxes_mesh(np.array([[ORIGIN[0] + 30.0, ORIGIN[1], 5.0], [ORIGIN[0], ORIGIN[1] + 12.0, 5.0]]),
                       np.array([[0.5, 40.0, 5.0], [40.0, 0.5, 5.0]]), np.zeros(2), Material.FACADE, 0.35)
    # A branch hanging just over the windscreen: rays that would reach the body there meet it first.
    branch = boxes_mesh(np.array([[ORIGIN[0] + 2.0, ORIGIN[1], 1.3]]), np.array([[0.3, 0.4, 0.05]]), np.zeros(1),
                        Material.WOOD, 0.3)
    car = boxes_mesh(np.array([[ORIGIN[0] + 8.0, ORIGIN[1] - 3.0, 0.8]]), np.array([[2.0, 0.9, 0.8]]), np.zeros(1),
                     Material.VEHICLE_PAINT, 0.5, owner=0)
    skipped = []
    for static in (walls, TriMesh.concat([walls, branch])):
        caster = MeshCaster(static)
        lidar = Lidar()
        lidar.mount_on(_ego_body_solids(np.zeros(2), 0.0), MOUNT_TF, EGO_BODY_REFLECTANCE)
        poses = _column_poses(lidar, ORIGIN, np.array([10.0, 0.0]))
        rays, _ = lidar._static_rays(caster, poses)
        skipped.append(0 if rays is None else len(lidar._self_live_t) - len(rays))
        args = (np.array([[0.0, 0.0]]), np.array([[ORIGIN[0] + 8.0, ORIGIN[1] - 3.0]]))  # agent 0 parked
        a, _, _ = _sweep(lidar, caster, car, np.array([10.0, 0.0]), *args)
        lidar._static_rays = lambda caster, poses: (None, None)  # every ray into the static scene
        b, _, _ = _sweep(lidar, caster, car, np.array([10.0, 0.0]), *args)
        assert np.array_equal(a.points, b.points) and np.array_equal(a.source, b.source)
    assert skipped[0] > 1000 and skipped[1] < skipped[0]
