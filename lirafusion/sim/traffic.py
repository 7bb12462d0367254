"""Traffic planning: where every agent of a scene is and how it moves.

Kept apart from `scenario.py`, which lays out the road and plans the ego's drive, because placing
traffic is most of the code and depends only on the finished world and the ego's plan. Traffic is
built so that nothing collides without needing a traffic model: vehicles of a lane move together
(the same speed, or the ego's own speed profile for the ego's lane), queues at a red light stand
still, pedestrians keep to their own line on the sidewalk, and crossing pedestrians only use
crossings whose traffic is stopped.

The planner draws from the scenario's generator in a fixed order: reordering any call here changes
every generated dataset.
"""

from __future__ import annotations

import numpy as np

from lirafusion.sim.agents import (
    CHILD_CATEGORY,
    CHILD_SCALE,
    CLASS_SPECS,
    WORKER_CATEGORY,
    Agent,
    Role,
    SpeedProfile,
    draw_paint,
    draw_size,
)
from lirafusion.sim.materials import REFLECTANCE, Material
from lirafusion.sim.roads import KERB_HEIGHT_M, PARKING_LANE_WIDTH_M, Polyline, Road
from lirafusion.sim.scenario_spec import ScenarioSpec
from lirafusion.sim.world import World, stop_line_offset

# Other traffic: 0-15 m/s (the range), mean gap between vehicles of a lane (m, front to back).
LANE_SPEED_MPS = (2.0, 15.0)
LANE_GAP_M = (6.0, 45.0)
QUEUE_GAP_M = (1.5, 4.0)  # between stopped cars at a light
PARKED_GAP_M = (0.5, 12.0)
PEDESTRIAN_SPEED_MPS = (0.8, 1.8)  # walking speeds (Fruin; Knoblauch et al. 1996: 1.2-1.5 m/s typical)
CYCLIST_SPEED_MPS = (3.0, 7.0)
CONSTRUCTION_SPEED_MPS = (0.3, 1.5)
# Share of lane vehicles by class; nuScenes' annotation counts are dominated by cars, then trucks,
# buses, motorcycles, construction vehicles (nuScenes paper, Fig. 4). Densities below (lane gaps,
# parking, walkers, barrier rows) were set so that the boxes near the ego come out roughly in
# nuScenes' class proportions (cars ~40 %, people ~20 %, barriers and cones ~20 %).
LANE_CLASS_MIX = (("car", 0.74), ("truck", 0.11), ("bus", 0.05), ("motorcycle", 0.03), ("construction_vehicle", 0.02),
                  ("trailer_combo", 0.02))
TRUCK_TRAILER_GAP_M = 1.0
EGO_LENGTH_M = 4.084  # Renault Zoe, nuScenes' car
# Lateral placement on sidewalks, metres from the kerb (trees and poles stand at ~0.4-0.6 m, world.py):
# walkers keep this far from the kerb and this clear of the back edge.
WALK_FROM_KERB_M = 1.25
WALK_BACK_MARGIN_M = 0.45
PEDESTRIAN_SLOT_M = 0.85  # walkers' lateral lanes: shoulder width ~0.5 m plus clearance
PEDESTRIAN_SPACING_M = 100.0  # mean distance between walkers of one slot at density 1 (nuScenes: ~20 % of boxes are people)
PEDESTRIAN_MIN_GAP_M = 1.5
CHILD_SHARE = 0.08
CROSSING_SLOTS_M = (-1.5, -0.7, 0.7, 1.5)  # lateral lanes on a 4 m zebra crossing
CROSSING_SLOT_USE = 0.35
BARRIER_VERGE_GAP_M = 0.6  # roadside barriers stand this far behind the sidewalk
EMPTY_BAY_P = 0.2  # chance a parking bay is free, at traffic density 1
CONE_INSIDE_EDGE_M = 0.22  # work-zone cone centres, inside the closed lane's edge


class TrafficPlanner:
    """Places every agent of a scene; `counts` tallies what was placed, for the scene description."""

    def __init__(self, spec: ScenarioSpec, world: World, rng: np.random.Generator, ego_profile: SpeedProfile,
                 ego_path: Polyline, ego_s0: float, ego_lane: int):
        self.spec, self.world, self.rng = spec, world, rng
        self.ego_profile, self.ego_path, self.ego_s0, self.ego_lane = ego_profile, ego_path, ego_s0, ego_lane
        self.agents: list[Agent] = []
        self.counts: dict[str, int] = {}
        self.zone: tuple[bool, float, float] | None = None  # work zone: (forward side, s0, s1) on the parking path
        self.layout = world.layout
        self.T = spec.duration_s

    def _count(self, key: str, n: int = 1) -> None:
        self.counts[key] = self.counts.get(key, 0) + n

    def _add(self, cls: str, role: Role, path: Polyline | None, s0: float, speed: float = 0.0, *,
             pose: tuple[float, float, float] | None = None, z_base: float = 0.0, category: str | None = None,
             scale: float = 1.0, profile: SpeedProfile | None = None, leave: bool = True, wlh: np.ndarray | None = None
             ) -> Agent:
        spec = CLASS_SPECS[cls]
        size = draw_size(spec, self.rng, scale) if wlh is None else wlh
        refl = draw_paint(self.rng) if spec.material.name == "VEHICLE_PAINT" else float(
            np.clip(self.rng.normal(REFLECTANCE[spec.material], 0.08), 0.05, 0.8))
        rcs = float(self.rng.normal(*spec.rcs_dbsm))
        a = Agent(len(self.agents), cls, category or spec.category, size, role, path, s0, speed, pose, z_base, refl, rcs,
                  leave, profile)
        self.agents.append(a)
        return a

    # --- traffic in lanes -------------------------------------------------------------------------
    def _draw_lane_class(self) -> str:
        names, probs = zip(*LANE_CLASS_MIX)
        return names[int(self.rng.choice(len(names), p=np.array(probs) / np.sum(probs)))]

    def _vehicle_train(self, kind: str) -> tuple[list[tuple[str, np.ndarray, float]], float]:
        """The agents of one lane vehicle (a truck with its trailer is two), as (class, size, distance
        from the train's front to the agent's centre), and the train's total length."""
        if kind == "trailer_combo":
            truck = draw_size(CLASS_SPECS["truck"], self.rng)
            truck[1] = min(truck[1], 6.5)  # a tractor unit
            trailer = draw_size(CLASS_SPECS["trailer"], self.rng)
            back = truck[1] + TRUCK_TRAILER_GAP_M
            return [("truck", truck, truck[1] / 2), ("trailer", trailer, back + trailer[1] / 2)], back + trailer[1]
        size = draw_size(CLASS_SPECS[kind], self.rng)
        return [(kind, size, size[1] / 2)], float(size[1])

    def _place_vehicle(self, kind: str, path: Polyline, s_front: float, role: Role, speed: float,
                       profile: SpeedProfile | None) -> float:
        """Put a lane vehicle with its front at s_front; returns the s of its rear."""
        train, length = self._vehicle_train(kind)
        for cls, size, off in train:
            self._add(cls, role, path, s_front - off, speed, wlh=size, profile=profile)
            if cls in ("truck", "bus"):
                self._count(cls)
        return s_front - length

    def _lane_flow(self, path: Polyline, speed: float, s_lo: float, s_hi: float, *, profile: SpeedProfile | None = None,
                   skip: tuple[float, float] | None = None) -> None:
        """Fill a lane from s_hi backwards to s_lo with moving traffic; `skip` keeps an s-range free."""
        gap_mean = np.mean(LANE_GAP_M) / max(self.spec.traffic_density, 0.1)
        s = s_hi - float(self.rng.uniform(0, gap_mean))
        while s > s_lo:
            if skip is not None and skip[0] - 2.0 < s < skip[1] + 6.0:
                s = skip[0] - 2.0
                continue
            kind = self._draw_lane_class()
            rear = self._place_vehicle(kind, path, s, Role.VEHICLE, speed, profile)
            s = rear - float(np.clip(self.rng.exponential(gap_mean), LANE_GAP_M[0], 4 * LANE_GAP_M[1]))

    def _queue(self, path: Polyline, s_stop: float, n: int) -> None:
        """n vehicles stopped in a queue with the first front at s_stop."""
        s = s_stop
        for _ in range(n):
            kind = self._draw_lane_class()
            rear = self._place_vehicle(kind, path, s, Role.VEHICLE, 0.0, None)
            s = rear - float(self.rng.uniform(*QUEUE_GAP_M))

    def populate(self) -> list[Agent]:
        L = self.layout
        main = L.main
        T = self.T
        inter = L.intersection_s
        cross = L.cross
        stop_back = stop_line_offset(cross) if cross is not None else 0.0
        # Vehicles appear upstream and leave downstream: fill far enough back that the flow lasts.
        for fwd in (True, False):
            for lane in range(main.lanes_per_direction):
                path = main.lane(fwd, lane)
                Lp = path.length
                # Where the stop line of this direction is, in this path's arc length.
                if inter is not None:
                    s_int = inter if fwd else Lp - inter
                    s_stop = s_int - stop_back
                if fwd and lane == self.ego_lane:
                    self._ego_lane_traffic(path)
                    continue
                if inter is not None and self.spec.ego_waits:  # red for the main road
                    self._queue(path, s_stop, int(self.rng.integers(0, 5)))
                    continue
                speed = float(self.rng.uniform(*LANE_SPEED_MPS))
                self._lane_flow(path, speed, -speed * T, Lp)
        if cross is not None:
            for fwd in (True, False):
                for lane in range(cross.lanes_per_direction):
                    path = cross.lane(fwd, lane)
                    Lp = path.length
                    s_c = Lp / 2  # the main road crosses the middle of the crossing road
                    if self.spec.ego_waits:  # green for the crossing road
                        speed = float(self.rng.uniform(*LANE_SPEED_MPS))
                        self._lane_flow(path, speed, -speed * T, Lp)
                    else:
                        self._queue(path, s_c - stop_line_offset(main), int(self.rng.integers(1, 6)))
        if self.spec.work_zone and main.parking:
            self._work_zone()
        if self.spec.roadside_barriers:
            self._roadside_barriers()
        for road in L.roads:
            for fwd in (True, False):
                if road.parking:
                    self._parked(road, fwd)
                if road.bike_lane:
                    self._cyclists(road, fwd)
        self._pedestrians()
        self._crossing_pedestrians()
        return self.agents

    def _ego_lane_traffic(self, path: Polyline) -> None:
        """Vehicles ahead of and behind the ego in its lane move with the ego's own profile."""
        prof = self.ego_profile
        ego_half = EGO_LENGTH_M / 2
        gap_mean = np.mean(LANE_GAP_M) / max(self.spec.traffic_density, 0.1)
        if not self.spec.ego_waits:  # the lane ahead is empty up to a red light
            rear = self.ego_s0 + ego_half + float(self.rng.uniform(LANE_GAP_M[0], 2 * gap_mean))
            for _ in range(int(self.rng.integers(0, 4))):
                train, length = self._vehicle_train(self._draw_lane_class())
                for cls, size, off in train:
                    self._add(cls, Role.VEHICLE, path, rear + length - off, 0.0, wlh=size, profile=prof)
                rear += length + float(np.clip(self.rng.exponential(gap_mean), LANE_GAP_M[0], 4 * LANE_GAP_M[1]))
        front = self.ego_s0 - ego_half - float(self.rng.uniform(QUEUE_GAP_M[1], gap_mean))
        for _ in range(int(self.rng.integers(0, 4))):
            rear = self._place_vehicle(self._draw_lane_class(), path, front, Role.VEHICLE, 0.0, prof)
            front = rear - float(np.clip(self.rng.exponential(gap_mean), QUEUE_GAP_M[1], 4 * LANE_GAP_M[1]))

    def _free_intervals(self, line: Polyline, road: Road | None = None, step: float = 1.0) -> list[tuple[float, float]]:
        """Arc-length intervals of `line` off every carriageway and, for a sidewalk of `road`, off the other
        roads' sidewalks too (corners), so walkers of different sidewalks never meet."""
        s = np.arange(0.0, line.length, step)
        pts, _ = line.at(s)
        m = self.world.ground.lookup(pts)
        free = (m != Material.ASPHALT) & (m != Material.LANE_PAINT)
        for other in self.layout.roads:
            if road is None or other is road:
                continue
            d = np.linalg.norm(pts[:, None, :] - other.center.xy[None, ::2, :], axis=-1).min(axis=1)
            free &= d > other.carriageway_half_width + other.sidewalk_width + 1.0
        out = []
        start = None
        for i, f in enumerate(free):
            if f and start is None:
                start = s[i]
            if (not f or i == len(free) - 1) and start is not None:
                end = s[i] if not f else s[i] + step
                if end - start > 10.0:
                    out.append((start + 1.0, end - 1.0))
                start = None
        return out

    def _parked(self, road: Road, fwd: bool) -> None:
        path = road.parking_path(fwd)
        keep_out = [k for k in [self._intersection_span(road, path)] if k is not None]
        if self.zone is not None and road is self.layout.main and self.zone[0] == fwd:
            keep_out.append((self.zone[1], self.zone[2]))
        s = float(self.rng.uniform(0, 10))
        bus_stop = self.rng.random() < 0.25
        while s < path.length:
            blocked = [k for k in keep_out if k[0] - 8.0 < s + 12.0 and s < k[1] + 8.0]
            if blocked:
                s = blocked[0][1] + 8.0
                continue
            if self.rng.random() < EMPTY_BAY_P * (2 - min(self.spec.traffic_density, 1.5)):  # empty bay
                s += float(self.rng.uniform(5.0, 15.0))
                continue
            if bus_stop and self.rng.random() < 0.1:
                a = self._add("bus", Role.VEHICLE, path, 0.0, 0.0)  # at a stop, engine on: "stopped"
                self._count("bus")
                bus_stop = False
            else:
                kind = str(self.rng.choice(["car", "car", "car", "car", "car", "car", "truck", "motorcycle", "bicycle",
                                            "trailer"]))
                a = self._add(kind, Role.PARKED, path, 0.0, 0.0)
                self._count("parked")
            a.s0 = s + a.wlh[1] / 2
            s += a.wlh[1] + float(self.rng.uniform(*PARKED_GAP_M))

    def _intersection_span(self, road: Road, path: Polyline) -> tuple[float, float] | None:
        """The arc-length span of `path` inside the other road's corridor."""
        other = [r for r in self.layout.roads if r is not road]
        if not other:
            return None
        o = other[0]
        d = np.min(np.linalg.norm(path.xy[:, None, :] - o.center.xy[None, ::2, :], axis=-1), axis=1)
        inside = d < o.carriageway_half_width + o.sidewalk_width + 2.0
        if not inside.any():
            return None
        idx = np.flatnonzero(inside)
        return float(path.s[idx[0]]), float(path.s[idx[-1]])

    def _cyclists(self, road: Road, fwd: bool) -> None:
        path = road.bike_path(fwd)
        n = int(self.rng.poisson(2.0 * self.spec.traffic_density))
        speed = float(self.rng.uniform(*CYCLIST_SPEED_MPS))  # one speed per bike lane: no overtaking
        for s0 in np.sort(self.rng.uniform(-speed * self.T, path.length, n))[::-1]:
            cls = "bicycle" if self.rng.random() < 0.8 else "motorcycle"
            self._add(cls, Role.CYCLE, path, float(s0), speed)
            self._count("cyclist")

    def _work_zone(self) -> None:
        """Cones along a lane edge, barriers at both ends, a slow construction vehicle and workers inside."""
        main = self.layout.main
        fwd = bool(self.rng.random() < 0.5)
        side_off = main.carriageway_half_width - PARKING_LANE_WIDTH_M / 2
        zone_path = main.parking_path(fwd)
        length = float(self.rng.uniform(40.0, 70.0))
        s_ego_equiv = self.ego_s0 if fwd else zone_path.length - self.ego_s0
        s0 = s_ego_equiv + float(self.rng.uniform(-40.0, 80.0)) * (1 if fwd else -1)
        s0 = float(np.clip(s0, 10.0, zone_path.length - length - 10.0))
        span = self._intersection_span(main, zone_path)
        if span is not None and s0 < span[1] and s0 + length > span[0]:
            s0 = span[1] + 10.0
        self.zone = (fwd, s0 - 3.0, s0 + length + 3.0)
        # Cones just on the traffic side of the parking lane's edge; the machine keeps inside the lane.
        cone_line = main.path(fwd, side_off - PARKING_LANE_WIDTH_M / 2 + CONE_INSIDE_EDGE_M)
        for s in np.arange(s0, s0 + length, float(self.rng.uniform(4.0, 6.0))):
            p, h = cone_line.at(np.array([s]))
            self._add("traffic_cone", Role.STATIC_OBJECT, None, 0.0, pose=(p[0, 0], p[0, 1], float(h[0])))
        for s_end in (s0 - 1.0, s0 + length + 1.0):
            p, h = zone_path.at(np.array([s_end]))
            # A barrier's long side is its width (nuScenes sizes): heading along the lane puts it across.
            self._add("barrier", Role.STATIC_OBJECT, None, 0.0, pose=(p[0, 0], p[0, 1], float(h[0])))
        moving = self.rng.random() < 0.6
        speed = float(self.rng.uniform(*CONSTRUCTION_SPEED_MPS)) if moving else 0.0
        size = draw_size(CLASS_SPECS["construction_vehicle"], self.rng)
        room = PARKING_LANE_WIDTH_M - CONE_INSIDE_EDGE_M - 0.2 - 0.1  # between the cones and the kerb
        size[0] = min(size[0], room)  # a compact machine fits the closed lane
        machine_path = main.path(fwd, side_off + (CONE_INSIDE_EDGE_M + 0.2) / 2)
        a = self._add("construction_vehicle", Role.VEHICLE if moving else Role.PARKED, machine_path, 0.0, speed,
                      leave=False, wlh=size)
        a.s0 = s0 + 4.0 + a.wlh[1] / 2
        # Keep the machine inside the zone for the whole scene.
        if a.s0 + speed * self.T + a.wlh[1] / 2 > s0 + length - 2.0:
            a.speed = max((s0 + length - 2.0 - a.wlh[1] / 2 - a.s0) / self.T, 0.0)
        # Workers stand where the machine never comes: ahead of where its front ends up, else behind it.
        ahead = (a.s0 + a.speed * self.T + a.wlh[1] / 2 + 1.5, s0 + length - 1.0)
        behind = (s0 + 1.0, a.s0 - a.wlh[1] / 2 - 1.5)
        spot = ahead if ahead[1] - ahead[0] >= 1.0 else behind
        for _ in range(int(self.rng.integers(1, 4)) if spot[1] > spot[0] else 0):
            s = float(self.rng.uniform(*spot))
            p, h = zone_path.at(np.array([s]))
            off = float(self.rng.uniform(-0.6, 0.6))
            n = np.array([-np.sin(h[0]), np.cos(h[0])])
            q = p[0] + off * n
            self._add("pedestrian", Role.PEDESTRIAN, None, 0.0, pose=(q[0], q[1], float(self.rng.uniform(-np.pi, np.pi))),
                      category=WORKER_CATEGORY)
        self._count("work_zone")

    def _roadside_barriers(self) -> None:
        """Barriers end to end on the verge just behind one sidewalk of the main road (a fenced-off site)."""
        main = self.layout.main
        side = 1.0 if self.rng.random() < 0.5 else -1.0
        offset = main.carriageway_half_width + main.sidewalk_width + BARRIER_VERGE_GAP_M
        line = main.center.offset(side * offset)
        n = int(self.rng.integers(6, 21))
        sizes = [draw_size(CLASS_SPECS["barrier"], self.rng) for _ in range(n)]
        width = np.array([w[0] for w in sizes])  # a barrier's long side is its width
        s0 = self.ego_s0 + float(self.rng.uniform(-30.0, 60.0))
        s = s0 + np.cumsum(width + 0.1) - width / 2 - 0.1  # end to end with 0.1 m gaps, whatever each one's width
        pos, head = line.at(s)
        if not np.all(self.world.ground.lookup(pos) == Material.TERRAIN):
            return  # something is built there
        for (x, y), h, size in zip(pos, head, sizes):
            self._add("barrier", Role.STATIC_OBJECT, None, 0.0, pose=(x, y, float(h) + np.pi / 2), wlh=size)
        for x, y in pos[:: max(n // 3, 1)] + side * 0.8 * np.stack([-np.sin(head), np.cos(head)], axis=1)[:: max(n // 3, 1)]:
            if self.world.ground.lookup(np.array([[x, y]]))[0] == Material.TERRAIN:
                self._add("traffic_cone", Role.STATIC_OBJECT, None, 0.0, pose=(x, y, float(self.rng.uniform(-np.pi, np.pi))))
        self._count("barriers")

    def _pedestrians(self) -> None:
        """Walkers in lateral slots of each sidewalk (one direction and one pace per slot, so nobody walks
        into anybody), standing people in the back slot of wide sidewalks."""
        T = self.T
        for sw in self.world.sidewalks:
            lo, hi = WALK_FROM_KERB_M, sw.width - WALK_BACK_MARGIN_M
            n_slots = max(1, int((hi - lo) // PEDESTRIAN_SLOT_M) + 1)
            slots = lo + PEDESTRIAN_SLOT_M * np.arange(n_slots)
            stand_slot = slots[-1] if n_slots >= 2 else None
            walk_slots = slots[:-1] if n_slots >= 2 else slots
            for lateral in walk_slots:
                base = sw.path(lateral / sw.width)
                for a_s, b_s in self._free_intervals(base, sw.road):
                    line = base.sub(a_s, b_s)
                    path = line if self.rng.random() < 0.5 else line.reversed()
                    speed = float(self.rng.uniform(*PEDESTRIAN_SPEED_MPS))
                    span = path.length + speed * T  # walkers enter at the start during the scene
                    n = int(self.rng.poisson(span / PEDESTRIAN_SPACING_M * self.spec.pedestrian_density))
                    s0 = self._spaced(self.rng.uniform(-speed * T, path.length, n), PEDESTRIAN_MIN_GAP_M)
                    for s in s0:
                        self._walker(path, float(s), speed, KERB_HEIGHT_M)
            if stand_slot is None:
                continue
            base = sw.path(stand_slot / sw.width)
            for a_s, b_s in self._free_intervals(base, sw.road):
                n = int(self.rng.poisson((b_s - a_s) / (2 * PEDESTRIAN_SPACING_M) * self.spec.pedestrian_density))
                for s in self._spaced(self.rng.uniform(a_s, b_s, n), PEDESTRIAN_MIN_GAP_M):
                    p, _ = base.at(np.array([s]))
                    self._walker(None, 0.0, 0.0, KERB_HEIGHT_M, pose=(p[0, 0], p[0, 1], float(self.rng.uniform(-np.pi, np.pi))))

    @staticmethod
    def _spaced(s: np.ndarray, gap: float) -> np.ndarray:
        """Sorted positions with neighbours closer than `gap` dropped."""
        out: list[float] = []
        for v in np.sort(s):
            if not out or v - out[-1] >= gap:
                out.append(float(v))
        return np.array(out)

    def _walker(self, path: Polyline | None, s0: float, speed: float, z_base: float,
                pose: tuple[float, float, float] | None = None) -> None:
        child = self.rng.random() < CHILD_SHARE
        self._add("pedestrian", Role.PEDESTRIAN, path, s0, speed, pose=pose, z_base=z_base,
                  category=CHILD_CATEGORY if child else None, scale=CHILD_SCALE if child else 1.0)
        self._count("peds")

    def _crossing_pedestrians(self) -> None:
        """Pedestrians on the zebra crossings whose road has a red light, one per lateral slot."""
        L = self.layout
        if L.cross is None:
            return
        for k, line in enumerate(self.world.crosswalks):
            on_main = k < 2  # crosswalk_paths lists the main road's two crossings first
            stopped_road = (on_main and self.spec.ego_waits) or (not on_main and not self.spec.ego_waits)
            if not stopped_road:
                continue
            for off in CROSSING_SLOTS_M:
                if self.rng.random() > CROSSING_SLOT_USE * min(self.spec.pedestrian_density, 1.5):
                    continue
                path = line.offset(off)
                path = path if off < 0 else path.reversed()  # keep to one side per direction
                speed = float(self.rng.uniform(*PEDESTRIAN_SPEED_MPS))
                # Some wait at the kerb (s < 0 stands at the start) and start when the scene runs.
                s0 = float(self.rng.uniform(-0.3 * speed * self.T, path.length * 0.6))
                self._add("pedestrian", Role.PEDESTRIAN, path, s0, speed, leave=False)
                self._count("crossing")
                self._count("peds")
