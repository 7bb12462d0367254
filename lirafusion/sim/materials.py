"""Surface materials: what a LiDAR (905 nm) and a 77 GHz radar see of each kind of surface.

Reflectances are diffuse (Lambertian) albedos at 905 nm; a value above 1 marks a retroreflector,
which a Velodyne reports in its 101..255 intensity band. The numbers are typical published
spectral albedos (USGS/ASTER spectral libraries give ~0.05-0.2 for asphalt, ~0.3-0.4 for
concrete, ~0.5 for green leaves in the near infrared); they are class means, the simulator draws
per-object values around them where objects differ (car paint from black to white).
"""

from __future__ import annotations

from enum import IntEnum

import numpy as np


class Material(IntEnum):
    ASPHALT = 0
    LANE_PAINT = 1
    TERRAIN = 2  # grass / soil verge
    CONCRETE = 3  # kerbs, sidewalks, jersey barriers
    FACADE = 4
    METAL = 5  # poles, guard rails, construction machinery
    VEGETATION = 6
    VEHICLE_PAINT = 7
    TIRE = 8
    GLASS = 9
    CLOTHING = 10
    PLASTIC = 11  # cones, plastic barriers
    RETROREFLECTOR = 12  # sign faces, cone collars, barrier stripes
    FOLIAGE = 13  # leaf clumps of mesh trees, hedges and bushes: porous by their geometry (sim/clutter.py)
    WOOD = 14  # bark of mesh trunks and branches, timber benches and fences


# Diffuse reflectance at 905 nm (see the module docstring for the sources of the ranges).
REFLECTANCE: dict[Material, float] = {
    Material.ASPHALT: 0.12,
    Material.LANE_PAINT: 0.55,  # white road paint with glass beads
    Material.TERRAIN: 0.30,
    Material.CONCRETE: 0.35,
    Material.FACADE: 0.35,
    Material.METAL: 0.30,
    Material.VEGETATION: 0.50,
    Material.VEHICLE_PAINT: 0.30,  # a mean; agents draw their own
    Material.TIRE: 0.04,
    Material.GLASS: 0.08,  # mostly transmits or reflects specularly away
    Material.CLOTHING: 0.30,
    Material.PLASTIC: 0.45,
    Material.RETROREFLECTOR: 2.0,
    # Green leaves sit on the near-infrared plateau (~0.45-0.5 at 905 nm in the USGS/ASTER vegetation
    # spectra); the same value as VEGETATION, but a mesh's leaves let rays through their gaps, so the
    # random-depth trick lidar.py plays on VEGETATION boxes must not apply to them.
    Material.FOLIAGE: 0.45,
    # Bark and weathered timber: ~0.25-0.4 at 905 nm (bark is brighter in the NIR than in the visible).
    Material.WOOD: 0.30,
}

# A water film darkens a rough surface (Lekner & Dorf 1988, "Why some things are darker when wet",
# Applied Optics 27(7): internal reflection traps light in the film) and makes smooth surfaces
# specular, so less comes back to the sensor. Pavement loses the most (Filgueira et al. 2017 saw
# pavement returns fall most in rain). Factors applied to the diffuse reflectance when it rains.
WET_REFLECTANCE_FACTOR: dict[Material, float] = {
    Material.ASPHALT: 0.5,
    Material.LANE_PAINT: 0.6,
    Material.TERRAIN: 0.7,
    Material.CONCRETE: 0.6,
    Material.FACADE: 0.85,  # vertical: water runs off
    Material.METAL: 0.8,
    Material.VEGETATION: 0.85,
    Material.VEHICLE_PAINT: 0.75,
    Material.TIRE: 0.8,
    Material.GLASS: 0.8,
    Material.CLOTHING: 0.7,
    Material.PLASTIC: 0.8,
    Material.RETROREFLECTOR: 0.7,  # water on the beads spoils the retroreflection
    Material.FOLIAGE: 0.85,  # as vegetation: water beads up and runs off leaves
    Material.WOOD: 0.7,  # porous and rough like soil: a water film darkens it much
}

_N = len(Material)
REFLECTANCE_TABLE = np.array([REFLECTANCE[Material(i)] for i in range(_N)], np.float32)
WET_FACTOR_TABLE = np.array([WET_REFLECTANCE_FACTOR[Material(i)] for i in range(_N)], np.float32)
