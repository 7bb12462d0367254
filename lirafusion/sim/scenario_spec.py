"""The knobs of one scene (`ScenarioSpec`), drawn by `scenario.draw_spec` and read by `traffic.py`.

A module of its own, below both `scenario.py` and `traffic.py`, so that neither imports the other
for it (docs/design.md §4: no import circles, annotations included).
"""

from __future__ import annotations

from dataclasses import dataclass

from lirafusion.sim.roads import LayoutKind
from lirafusion.sim.weather import WeatherState

SCENE_SECONDS = 20.0


@dataclass(frozen=True)
class ScenarioSpec:
    """The knobs of one scene, drawn by `scenario.draw_spec`."""

    layout: LayoutKind
    weather: WeatherState
    location: str
    ego_waits: bool = False  # at an intersection: ego stopped at a red light (else it crosses on green)
    lanes_per_direction: int = 1
    bike_lane: bool = False
    parking: bool = True
    work_zone: bool = False
    roadside_barriers: bool = False  # a row of barriers (and cones) along the verge behind a sidewalk
    guard_rail: bool = False
    traffic_density: float = 1.0
    pedestrian_density: float = 1.0
    duration_s: float = SCENE_SECONDS
