"""Poses from a user's JSON (detect's --poses entries and --calibration records), checked before any
work: finite numbers only, a translation within range, a quaternion of norm 1 within
QUATERNION_TOLERANCE (a hand-typed one a little off is normalised; one further off is a mistake,
refused showing its norm), and timestamps within range. Python's JSON reader accepts NaN and
Infinity, and a NaN pose makes its sweep's points vanish without a word (docs/design.md §4
"Failing cleanly")."""

from __future__ import annotations

import math
from pathlib import Path

from lirafusion.data.drive import Pose
from lirafusion.errors import DataFileError

QUATERNION_TOLERANCE = 1e-3
# An ego pose lives in a map frame: nuScenes' maps span a few km, a UTM frame ~1e7 m. 1e8 m is beyond the Earth.
MAX_EGO_TRANSLATION_M = 1e8
# A sensor is mounted on the vehicle: a few metres from the ego origin.
MAX_MOUNT_TRANSLATION_M = 100.0
# Timestamps are µs since 1970 (nuScenes': ~1.5e15). Below 2^53 they are exact in float64, where
# sweep times are subtracted (lirafusion/data/sweeps.py); 2^53 µs is the year 2255.
MAX_TIMESTAMP_US = 2**53


def finite_numbers(path: Path, where: str, key: str, value, n: int, what: str) -> list[float]:
    """`value` as n finite floats, or DataFileError naming the file, the entry and the key."""
    ok = isinstance(value, list) and len(value) == n and all(
        isinstance(x, (int, float)) and not isinstance(x, bool) for x in value)
    if ok:
        try:
            out = [float(x) for x in value]  # an integer beyond float's range overflows
        except OverflowError:
            ok = False
        else:
            ok = all(math.isfinite(x) for x in out)
    if not ok:
        raise DataFileError(path, f"{where} {key!r} must be {n} finite numbers, {what}; got {_short(value)}")
    return out


def unit_quaternion(path: Path, where: str, value) -> list[float]:
    """A w x y z quaternion of norm 1 within QUATERNION_TOLERANCE, normalised (a unit one stays bit-exact)."""
    q = finite_numbers(path, where, "rotation", value, 4, "a quaternion [w, x, y, z]")
    norm = math.sqrt(sum(x * x for x in q))
    if abs(norm - 1.0) > QUATERNION_TOLERANCE:
        zero = " (not a rotation)" if norm < 1e-6 else ""
        raise DataFileError(path, f"{where} 'rotation' {q} has norm {norm:.6g}{zero}; a rotation quaternion "
                                  f"[w, x, y, z] has norm 1 (within {QUATERNION_TOLERANCE:g})")
    return q if abs(norm - 1.0) <= 1e-9 else [x / norm for x in q]


def pose_from_json(path: Path, where: str, rec: dict, max_translation_m: float) -> Pose:
    """{"translation": [x, y, z], "rotation": [w, x, y, z]} -> Pose, every number checked."""
    for key in ("translation", "rotation"):
        if key not in rec:
            raise DataFileError(path, f"{where} has no {key!r}: a pose is {{\"translation\": [x, y, z], "
                                      f"\"rotation\": [w, x, y, z]}}")
    t = finite_numbers(path, where, "translation", rec["translation"], 3, "[x, y, z] in metres")
    far = max(abs(x) for x in t)
    if far > max_translation_m:
        raise DataFileError(path, f"{where} 'translation' {t} is {far:g} m along an axis; at most {max_translation_m:g} m")
    return Pose(t, unit_quaternion(path, where, rec["rotation"]))


def timestamp_us(path: Path, where: str, value) -> int:
    """A whole number of µs in [0, MAX_TIMESTAMP_US)."""
    if not isinstance(value, int) or isinstance(value, bool):
        raise DataFileError(path, f"{where} timestamp must be a whole number of µs, got {_short(value)}")
    if not 0 <= value < MAX_TIMESTAMP_US:
        raise DataFileError(path, f"{where} timestamp {_short(value)} is out of range: µs since 1970, "
                                  f"0 <= timestamp < 2^53")
    return value


def _short(value) -> str:
    text = repr(value)
    return text if len(text) <= 80 else text[:77] + "..."
