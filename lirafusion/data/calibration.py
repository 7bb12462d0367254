"""nuScenes' standard sensor mounting, from the real v1.0-mini calibrated_sensor table (package data)."""

from __future__ import annotations

import json
import math
from functools import lru_cache
from pathlib import Path

from lirafusion.data.drive import Pose, SensorSpec
from lirafusion.errors import DataFileError
from lirafusion.files import read_json

TABLES = Path(__file__).with_name("tables")


@lru_cache(maxsize=1)
def standard_mounts() -> dict[str, SensorSpec]:
    """One SensorSpec per channel: the first calibrated_sensor record of that channel in v1.0-mini.

    The mounts are identical across the v1.0-mini scenes for LiDAR and radar (checked when copied).
    """
    sensors = {s["token"]: s for s in json.loads((TABLES / "sensor.json").read_text())}
    out: dict[str, SensorSpec] = {}
    for rec in json.loads((TABLES / "calibrated_sensor.json").read_text()):
        s = sensors[rec["sensor_token"]]
        if s["channel"] not in out:
            out[s["channel"]] = SensorSpec(
                s["channel"], s["modality"], Pose(rec["translation"], rec["rotation"]), rec["camera_intrinsic"]
            )
    return out


def load_calibration_json(path: str | Path) -> SensorSpec:
    """A user's calibrated_sensor JSON record ({"translation": [...], "rotation": [w, x, y, z]}, plus
    optional "channel"/"modality") as a SensorSpec."""
    path = Path(path)
    rec = read_json(path, "calibration file")
    if not isinstance(rec, dict) or "translation" not in rec or "rotation" not in rec:
        raise DataFileError(path, 'calibration must be a JSON object with "translation" [x, y, z] and "rotation" [w, x, y, z]')
    translation = _numbers(path, rec, "translation", 3, "[x, y, z] in metres")
    rotation = _numbers(path, rec, "rotation", 4, "a quaternion [w, x, y, z]")
    norm = math.sqrt(sum(q * q for q in rotation))
    if norm < 1e-6:  # a zero quaternion would send every point to NaN
        raise DataFileError(path, f'calibration "rotation" {rotation} is not a rotation (quaternion of norm 0)')
    if abs(norm - 1.0) > 1e-9:  # a hand-written quaternion: make it a rotation (unit ones stay bit-exact)
        rotation = [q / norm for q in rotation]
    return SensorSpec(rec.get("channel", ""), rec.get("modality", ""), Pose(translation, rotation),
                      rec.get("camera_intrinsic", []))


def _numbers(path: Path, rec: dict, key: str, n: int, what: str) -> list[float]:
    v = rec[key]
    if (not isinstance(v, list) or len(v) != n
            or not all(isinstance(x, (int, float)) and not isinstance(x, bool) and math.isfinite(x) for x in v)):
        raise DataFileError(path, f"calibration {key!r} must be {n} finite numbers, {what}; got {v!r}")
    return [float(x) for x in v]
