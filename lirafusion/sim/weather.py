"""Weather: clear or rain, and what rain does to a 905 nm LiDAR and a 77 GHz radar.

LiDAR extinction comes from first principles: a Marshall-Palmer drop size distribution
N(D) = N0 exp(-Lambda D), N0 = 8000 m^-3 mm^-1, Lambda = 4.1 R^-0.21 mm^-1 (Marshall & Palmer 1948,
J. Meteorology 5:165), and geometric-optics extinction (efficiency Q_ext = 2 for drops much larger
than the wavelength), which integrates to alpha = Q_ext * pi/4 * N0 * 2 / Lambda^3:
about 1.6 km^-1 (6.8 dB/km) at 10 mm/h, in line with measured near-infrared rain attenuation on
free-space optical links. Returns fall as exp(-2 alpha r) on the way out and back (Goodin et al. 2019,
Electronics 8(1):89, use the same two-way Beer-Lambert form).

Radar: ITU-R P.838-3 specific attenuation at 77 GHz, horizontal polarisation, interpolated in
frequency: ~0.9 dB/km at 1 mm/h, 5.6 at 10, 11.4 at 25, 33 at 100 (docs/design.md §6), fitted
here as gamma = 0.9 R^0.79 dB/km (within 5 % of those four values).
"""

from __future__ import annotations

from dataclasses import dataclass
from enum import Enum

import numpy as np

MP_N0_PER_M3_MM = 8000.0  # Marshall & Palmer 1948
MP_LAMBDA_COEF_PER_MM = 4.1  # Lambda = 4.1 R^-0.21 mm^-1
MP_LAMBDA_EXP = -0.21
Q_EXT_LARGE_DROPS = 2.0  # extinction paradox: Q_ext -> 2 for size parameter >> 1 (905 nm vs mm drops)

ITU_77GHZ_COEF_DB_PER_KM = 0.9
ITU_77GHZ_EXP = 0.79

# Rain rates drawn for a rainy scene (mm/h): log-uniform from light (2) to heavy (30) rain, the range
# the American Meteorological Society glossary calls light to heavy; nuScenes' Singapore and Boston
# rain scenes span drizzle to downpours.
RAIN_RATE_RANGE_MM_H = (2.0, 30.0)

# Spurious LiDAR returns from drops near the sensor: a drop big enough to fill the beam close to
# the window reflects enough to trigger a return. Their rate per ray grows with the number density
# of large drops (Marshall-Palmer, D > 1 mm scales ~R^0.21 exp(-Lambda)); we take ~0.1 % of rays at
# 10 mm/h (a few tens of points per 34k-ray sweep, the order seen in rain recordings such as the
# Canadian Adverse Driving Conditions set) and place them at an exponential distance (mean 2.5 m)
# from the window, where the beam is narrow enough for one drop to fill it.
SPURIOUS_RETURN_FRACTION_AT_10MMH = 1e-3
SPURIOUS_RETURN_MEAN_RANGE_M = 2.5
SPURIOUS_RETURN_MIN_RANGE_M = 0.3


class Weather(Enum):
    CLEAR = "clear"
    RAIN = "rain"


@dataclass(frozen=True)
class WeatherState:
    kind: Weather
    rain_rate_mm_h: float = 0.0

    @property
    def is_rain(self) -> bool:
        return self.kind == Weather.RAIN and self.rain_rate_mm_h > 0

    @classmethod
    def clear(cls) -> "WeatherState":
        return cls(Weather.CLEAR, 0.0)

    @classmethod
    def rain(cls, rate_mm_h: float) -> "WeatherState":
        if rate_mm_h <= 0:
            raise ValueError(f"rain rate must be positive (mm/h), got {rate_mm_h}")
        return cls(Weather.RAIN, float(rate_mm_h))


def lidar_extinction_per_m(rain_rate_mm_h: float) -> float:
    """Extinction coefficient alpha (1/m) of rain at 905 nm (module docstring)."""
    if rain_rate_mm_h <= 0:
        return 0.0
    lam = MP_LAMBDA_COEF_PER_MM * rain_rate_mm_h ** MP_LAMBDA_EXP  # 1/mm
    # Integral of (pi/4) D^2 N0 exp(-lam D) dD = (pi/4) N0 * 2 / lam^3  [mm^2 m^-3] -> x 1e-6 m^2/mm^2
    return Q_EXT_LARGE_DROPS * (np.pi / 4) * MP_N0_PER_M3_MM * 2.0 / lam**3 * 1e-6


def radar_attenuation_db_per_km(rain_rate_mm_h: float) -> float:
    if rain_rate_mm_h <= 0:
        return 0.0
    return ITU_77GHZ_COEF_DB_PER_KM * rain_rate_mm_h**ITU_77GHZ_EXP


def spurious_return_fraction(rain_rate_mm_h: float) -> float:
    """Fraction of LiDAR rays that return from a drop near the sensor."""
    if rain_rate_mm_h <= 0:
        return 0.0
    def density(r: float) -> float:  # drops with D > 1 mm per m^3, up to the constant N0
        lam = MP_LAMBDA_COEF_PER_MM * r**MP_LAMBDA_EXP
        return np.exp(-lam) / lam
    return SPURIOUS_RETURN_FRACTION_AT_10MMH * density(rain_rate_mm_h) / density(10.0)
