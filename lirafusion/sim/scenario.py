"""What happens in a scene: the road layout, the weather, the ego's drive and every agent's path.

A scenario is drawn from a seeded generator and is deterministic given it. This module lays out the
roads and plans the ego's drive; `traffic.py` places the other agents on the finished world.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from lirafusion.sim.agents import CLASS_SPECS, Agent, AgentSet, Role, SpeedProfile, draw_size
from lirafusion.sim.roads import Layout, LayoutKind, Polyline, Road, straight, straight_arc_straight
from lirafusion.sim.scenario_spec import SCENE_SECONDS, ScenarioSpec
from lirafusion.sim.traffic import TrafficPlanner
from lirafusion.sim.weather import RAIN_RATE_RANGE_MM_H, WeatherState
from lirafusion.sim.world import World, build_world, clutter_in_boxes, remove_clutter, stop_line_offset, world_bounds

# Locations as nuScenes names them, with their traffic side and the vehicle that recorded there.
LOCATIONS: dict[str, tuple[bool, str, str]] = {  # name: (left-hand traffic, vehicle, UTC offset)
    "boston-seaport": (False, "n008", "-0400"),
    "singapore-onenorth": (True, "n015", "+0800"),
    "singapore-queenstown": (True, "n015", "+0800"),
    "singapore-hollandvillage": (True, "n015", "+0800"),
}

# Ego speeds: nuScenes drives are urban, mostly 15-45 km/h.
EGO_SPEED_MPS = (4.0, 12.0)
EGO_BRAKE_MPS2 = (1.0, 2.0)  # comfortable braking to a stop line
EGO_ACCEL_MPS2 = (0.8, 1.5)
EGO_FRONT_M = 3.427  # the Renault ZOE's front bumper ahead of its rear axle (the ego frame origin)
# Extent of the main road beyond the ego's drive, so traffic and structure exist around it all along.
ROAD_MARGIN_M = 110.0
# Bicycle racks (world.bike_racks): the share of a rack's slots taken, drawn per rack. nuScenes
# annotates bicycles in racks as bicycles without rider and the rack as static_object.bicycle_rack;
# the detection benchmark then drops the bicycles inside it (lirafusion/eval/bike_racks.py).
RACK_OCCUPANCY = (0.3, 1.0)


@dataclass
class Scenario:
    spec: ScenarioSpec
    world: World
    ego_path: Polyline
    ego_profile: SpeedProfile
    ego_s0: float
    agents: AgentSet
    features: list[str] = field(default_factory=list)

    def ego_pose(self, t: float) -> tuple[np.ndarray, float, np.ndarray, float]:
        """Ego (xy, yaw, velocity xy, yaw rate) at time t."""
        ds, v = self.ego_profile.at(t)
        s = self.ego_s0 + float(ds)
        xy, h = self.ego_path.at(np.array([s]))
        yaw = float(h[0])
        vel = float(v) * np.array([np.cos(yaw), np.sin(yaw)])
        return xy[0], yaw, vel, float(self.ego_path.curvature_at(np.array([s]))[0] * v)

    def ego_poses(self, t: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """`ego_pose` at many times t (N,) in one pass: xy (N, 2), yaw (N,), velocity xy (N, 2), yaw rate
        (N,). Every step is elementwise (np.interp, cos, sin, products), so each row has the bits of
        `ego_pose` at that time."""
        ds, v = self.ego_profile.at(np.asarray(t, np.float64))
        s = self.ego_s0 + ds
        xy, yaw = self.ego_path.at(s)
        vel = v[:, None] * np.stack([np.cos(yaw), np.sin(yaw)], axis=1)
        return xy, yaw, vel, self.ego_path.curvature_at(s) * v

    def description(self) -> str:
        """nuScenes style: comma-separated notes, "Rain" first when it rains."""
        notes = (["Rain"] if self.spec.weather.is_rain else []) + self.features
        return ", ".join(notes)


def draw_spec(rng: np.random.Generator, rain: bool, location: str | None = None, duration_s: float = SCENE_SECONDS
              ) -> ScenarioSpec:
    kinds = (LayoutKind.STRAIGHT, LayoutKind.CURVE, LayoutKind.INTERSECTION)
    layout = kinds[int(rng.choice(3, p=[0.3, 0.3, 0.4]))]
    loc = location or str(rng.choice(list(LOCATIONS)))
    weather = (WeatherState.rain(float(np.exp(rng.uniform(*np.log(RAIN_RATE_RANGE_MM_H))))) if rain
               else WeatherState.clear())
    lanes = int(rng.choice([1, 2], p=[0.6, 0.4]))
    return ScenarioSpec(
        layout=layout, weather=weather, location=loc,
        ego_waits=bool(layout == LayoutKind.INTERSECTION and rng.random() < 0.5),
        lanes_per_direction=lanes, bike_lane=bool(rng.random() < 0.35), parking=bool(rng.random() < 0.6),
        work_zone=bool(rng.random() < 0.5), roadside_barriers=bool(rng.random() < 0.5), guard_rail=bool(layout == LayoutKind.CURVE and rng.random() < 0.5),
        traffic_density=float(rng.uniform(0.6, 1.6)), pedestrian_density=float(rng.uniform(0.3, 1.8)),
        duration_s=duration_s,
    )


def _ego_motion(spec: ScenarioSpec, rng: np.random.Generator, stop_distance: float | None) -> SpeedProfile:
    t_end = spec.duration_s
    if stop_distance is not None:  # approach a red light and wait
        v0 = float(rng.uniform(5.0, 9.0))
        return SpeedProfile.stop_within(v0, max(stop_distance, v0**2 / (2 * EGO_BRAKE_MPS2[1])), t_end)
    r = rng.random()
    if r < 0.15:  # pull away from standing
        return SpeedProfile.start_after(float(rng.uniform(0.0, 6.0)), float(rng.uniform(*EGO_ACCEL_MPS2)),
                                        float(rng.uniform(*EGO_SPEED_MPS)), t_end)
    return SpeedProfile.cruise(float(rng.uniform(*EGO_SPEED_MPS)), t_end)


def build_scenario(spec: ScenarioSpec, rng: np.random.Generator, origin: np.ndarray | None = None) -> Scenario:
    left_hand = LOCATIONS[spec.location][0]
    # Plan the ego's drive first: it decides how long the main road must be.
    stop_ahead = float(rng.uniform(25.0, 45.0)) if spec.ego_waits else None
    profile = _ego_motion(spec, rng, stop_ahead)
    drive = profile.distance
    heading = float(rng.uniform(-np.pi, np.pi))
    start = np.asarray(origin if origin is not None else rng.uniform(150.0, 400.0, 2), np.float64)
    back = ROAD_MARGIN_M
    total = back + drive + ROAD_MARGIN_M
    road_start = start - back * np.array([np.cos(heading), np.sin(heading)])
    if spec.layout == LayoutKind.CURVE:
        radius = float(rng.uniform(60.0, 220.0))
        angle = float(rng.uniform(0.5, 1.2)) * (1 if rng.random() < 0.5 else -1)
        len1 = back + float(rng.uniform(0.0, max(drive * 0.5, 1.0)))
        arc = radius * abs(angle)
        centre = straight_arc_straight(road_start, heading, len1, radius, angle, max(total - len1 - arc, 20.0))
    else:
        centre = straight(road_start, heading, total)
    main = Road(centre, spec.lanes_per_direction, left_hand, spec.bike_lane, spec.parking,
                float(rng.uniform(2.5, 4.5)))
    cross = None
    inter_s = None
    if spec.layout == LayoutKind.INTERSECTION:
        cross_lanes, cross_parking = int(rng.choice([1, 2])), bool(rng.random() < 0.4)
        cross_sw = float(rng.uniform(2.5, 4.0))
        probe = Road(centre, cross_lanes, left_hand, False, cross_parking, cross_sw)  # its cross-section only
        # The crossing lies ahead: the ego's front stops at its stop line, or it drives across.
        if spec.ego_waits:
            inter_s = back + drive + EGO_FRONT_M + stop_line_offset(probe)
        else:
            inter_s = back + float(rng.uniform(20.0, max(drive, 25.0)))
        p, h = centre.at(np.array([inter_s]))
        n = np.array([-np.sin(h[0]), np.cos(h[0])])
        cross_len = 2 * ROAD_MARGIN_M + 40.0
        cross_c = straight(p[0] - n * cross_len / 2, float(h[0]) + np.pi / 2, cross_len)
        cross = Road(cross_c, cross_lanes, left_hand, False, cross_parking, cross_sw)
    layout = Layout(spec.layout, main, cross, inter_s, back)
    layout = _shift_positive(layout)
    rail_side = (1 if rng.random() < 0.5 else -1) if spec.guard_rail else 0
    # The world draws from a generator of its own: how many numbers its clutter takes must not move
    # the traffic drawn after it.
    world = build_world(layout, np.random.default_rng(int(rng.integers(0, 2**63))), guard_rail_side=rail_side)
    ego_lane = int(rng.integers(0, spec.lanes_per_direction))
    ego_path = layout.main.lane(True, ego_lane)
    planner = TrafficPlanner(spec, world, rng, profile, ego_path, back, ego_lane)
    agents = planner.populate()
    _clear_clutter_under_standing_agents(world, agents)
    _park_bicycles_in_racks(world, planner, rng)
    features = _features(spec, world, planner)
    return Scenario(spec, world, ego_path, profile, back, AgentSet(agents), features)


def _clear_clutter_under_standing_agents(world: World, agents: list[Agent]) -> None:
    """Remove the clutter pieces a standing agent's box would cut into. Vehicles drawn wider than the
    parking lane (trailers, buses at a stop) overhang the kerb zone where the furniture stands; the
    furniture gives way, the annotated agent stays."""
    rows = []
    for a in agents:
        if a.speed != 0.0 or a.profile is not None:
            continue
        if a.pose is not None:
            x, y, yaw = a.pose
        else:
            p, h = a.path.at(np.array([a.s0]))
            x, y, yaw = float(p[0, 0]), float(p[0, 1]), float(h[0])
        w, l, h_ = a.wlh
        rows.append((x, y, a.z_base + h_ / 2, l, w, h_, yaw))
    if rows:
        r = np.array(rows)
        remove_clutter(world, clutter_in_boxes(world, r[:, 0:3], r[:, 3:6], r[:, 6]))


def _park_bicycles_in_racks(world: World, planner: TrafficPlanner, rng: np.random.Generator) -> None:
    """Parked bicycles (no rider) in the world's bicycle racks, each no larger than its slot. Drawn
    after the traffic, so racks do not change where the rest of the traffic goes."""
    spec = CLASS_SPECS["bicycle"]
    for rack in world.bike_racks:
        share = float(rng.uniform(*RACK_OCCUPANCY))
        for x, y, yaw in rack.slots:
            if rng.random() > share:
                continue
            size = draw_size(spec, rng)
            size[0] = min(size[0], rack.max_wl[0])
            size[1] = min(size[1], rack.max_wl[1])
            # The planner's own constructor, so the bicycle gets its reflectance and RCS as any other agent.
            planner._add("bicycle", Role.PARKED, None, 0.0, pose=(float(x), float(y), float(yaw)), z_base=rack.base_z,
                         wlh=size)
            planner._count("rack_bicycles")


def _shift_positive(layout: Layout) -> Layout:
    """Translate the layout so that its whole world has positive coordinates."""
    lo, _ = world_bounds(layout)
    shift = np.maximum(-lo + 1.0, 0.0)
    if not shift.any():
        return layout

    def mv(r: Road | None) -> Road | None:
        if r is None:
            return None
        return Road(Polyline(r.center.xy + shift), r.lanes_per_direction, r.left_hand_traffic, r.bike_lane, r.parking,
                    r.sidewalk_width)

    return Layout(layout.kind, mv(layout.main), mv(layout.cross), layout.intersection_s, layout.ego_start_s)


def _features(spec: ScenarioSpec, world: World, planner: TrafficPlanner) -> list[str]:
    out = []
    if spec.layout == LayoutKind.INTERSECTION:
        out.append("wait at intersection" if spec.ego_waits else "cross intersection")
    elif spec.layout == LayoutKind.CURVE:
        out.append("curve")
    else:
        out.append("straight road")
    counts = planner.counts
    if counts.get("parked", 0):
        out.append("parked cars")
    if counts.get("peds", 0) >= 8:
        out.append("many peds")
    elif counts.get("peds", 0):
        out.append("peds on sidewalk")
    if counts.get("crossing", 0):
        out.append("peds crossing crosswalk")
    if counts.get("bus", 0):
        out.append("bus")
    if counts.get("truck", 0):
        out.append("truck")
    if counts.get("cyclist", 0):
        out.append("cyclist")
    if counts.get("work_zone", 0):
        out.append("construction zone")
    if counts.get("barriers", 0):
        out.append("barriers")
    if "guard rail" in world.features:
        out.append("guard rail")
    return out
