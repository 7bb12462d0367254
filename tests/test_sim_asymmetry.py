"""What the LiDAR sees of the agents' shapes (issue 14): a car's front and back give different point
patterns, a walker's legs move between sweeps (docs/design.md §6 "Front and back")."""

from __future__ import annotations

import numpy as np

from lirafusion.data.calibration import standard_mounts
from lirafusion.geometry import transform_matrix
from lirafusion.sim.agent_meshes import CarBody, LookSpec, Shape, build_template
from lirafusion.sim.agents import Agent, AgentSet, Role
from lirafusion.sim.lidar import Lidar
from lirafusion.sim.materials import Material
from lirafusion.sim.mesh import TriMesh
from lirafusion.sim.mesh_cast import MeshCaster
from lirafusion.sim.roads import Polyline
from lirafusion.sim.weather import WeatherState
from lirafusion.sim.world import GroundMap

ORIGIN = np.array([200.0, 200.0])
MOUNT = standard_mounts()["LIDAR_TOP"].mount
MOUNT_TF = transform_matrix(MOUNT.translation, MOUNT.rotation)
S2W = transform_matrix([ORIGIN[0], ORIGIN[1], 0.0], [1.0, 0, 0, 0]) @ MOUNT_TF
CAR_WLH = (1.95, 4.61, 1.72)


def _ground() -> GroundMap:
    return GroundMap(np.full((4000, 4000), Material.ASPHALT, np.uint8))


def _sweep(mesh: TriMesh, seed: int = 0):
    """A still ego at ORIGIN, still agents: one sweep; points in the world frame."""
    lidar = Lidar()
    n_cols = lidar.grid.n_cols
    poses = np.repeat(S2W[None], n_cols, axis=0)
    n_agents = int(mesh.owner.max()) + 1 if len(mesh) else 1
    sw = lidar.sweep_rolling(MeshCaster(TriMesh.empty()), poses, S2W, mesh, np.zeros((n_agents, 3)), np.zeros(n_agents),
                             lidar.column_times(MOUNT_TF), _ground(), WeatherState.clear(), np.random.default_rng(seed))
    world = sw.points[:, :3].astype(np.float64) @ S2W[:3, :3].T + S2W[:3, 3]
    return sw, world


def _car_seen(yaw: float, body: CarBody, gap: float = 9.0):
    """A car `gap` m ahead, turned by yaw (0: its back towards the sensor, pi: its front)."""
    t = build_template(LookSpec(Shape.CAR, CAR_WLH, 0.5, Material.VEHICLE_PAINT, car_body=body), np.random.default_rng(3))
    centre = ORIGIN + np.array([gap + CAR_WLH[1] / 2, 0.0])
    mesh = t.mesh.with_owner(0).posed(centre[0], centre[1], 0.0, yaw)
    sw, world = _sweep(mesh)
    on = sw.source == 0
    # Distance from the car's near end (the face towards the sensor), and height.
    near_x = centre[0] - CAR_WLH[1] / 2
    return world[on, 0] - near_x, world[on, 2], sw.points[on, 3]


def _first_tall(d: np.ndarray, z: np.ndarray, frac: float = 0.85) -> float:
    """How far from the near end the car first reaches frac of its height (the glasshouse's start)."""
    tall = z > frac * CAR_WLH[2]
    return float(d[tall].min()) if tall.any() else np.inf


def test_a_car_seen_from_front_and_back_gives_different_patterns() -> None:
    for body in CarBody:
        d_back, z_back, _ = _car_seen(0.0, body)  # heading +x: its back faces the sensor
        d_front, z_front, _ = _car_seen(np.pi, body)
        assert len(d_back) > 200 and len(d_front) > 200
        # Height profile over the first metre of the near end: bumper + hood (~1.0 m) vs trunk, hatch,
        # tailgate or the pickup's open bed.
        near_f, near_b = np.percentile(z_front[d_front < 1.0], 90), np.percentile(z_back[d_back < 1.0], 90)
        assert abs(near_f - near_b) > 0.15, (body, near_f, near_b)
        if body is CarBody.PICKUP:
            continue  # its open bed is lower than its hood: the asymmetry is there, the other way round
        # The hood is long and low, the cabin set back: from the front the roof line starts later.
        assert _first_tall(d_front, z_front) > _first_tall(d_back, z_back) + 0.3, body
        assert near_f < near_b, body


def test_a_walkers_legs_move_between_sweeps() -> None:
    """A pedestrian walking across 6 m ahead and one standing: over ten sweeps (half a second, a third
    of a stride) the spread of the walker's shin and foot points along its walking direction, in its
    own frame (its motion removed), opens and closes as the legs swing; the standing one's stays."""
    path = Polyline(np.array([[ORIGIN[0] + 6.0, ORIGIN[1] - 10.0], [ORIGIN[0] + 6.0, ORIGIN[1] + 10.0]]))
    walker = Agent(1, "pedestrian", "human.pedestrian.adult", np.array([0.66, 0.73, 1.76]), Role.PEDESTRIAN, path,
                   10.0, 1.35, reflectance=0.4)
    standing = Agent(2, "pedestrian", "human.pedestrian.adult", np.array([0.66, 0.73, 1.76]), Role.PEDESTRIAN, None,
                     0.0, 0.0, pose=(ORIGIN[0] + 6.0, ORIGIN[1] - 3.0, np.pi / 2), reflectance=0.4)
    agents = AgentSet([walker, standing])
    spread = {0: [], 1: []}
    for t in np.arange(10) * 0.05:
        st = agents.states(float(t))
        sw, world = _sweep(agents.meshes(st), seed=int(t * 100))
        for k in (0, 1):
            on = sw.source == k
            c, s = np.cos(st.yaw[k]), np.sin(st.yaw[k])
            d = world[on, :2] - st.xy[k]
            local_x = c * d[:, 0] + s * d[:, 1]  # along the walking direction
            low = world[on, 2] < 0.6  # shins and feet
            assert low.sum() > 5
            spread[k].append(float(np.std(local_x[low])))
    assert np.ptp(spread[0]) > 0.04, spread[0]
    assert np.ptp(spread[1]) < 0.02, spread[1]
