"""nuScenes' standard sensor mounting, from the real v1.0-mini calibrated_sensor table (package data)."""

from __future__ import annotations

from functools import lru_cache
from pathlib import Path

from lirafusion.data.drive import Pose, SensorSpec
from lirafusion.data.pose_json import MAX_MOUNT_TRANSLATION_M, pose_from_json
from lirafusion.errors import DataFileError
from lirafusion.files import read_json

TABLES = Path(__file__).with_name("tables")


@lru_cache(maxsize=1)
def standard_mounts() -> dict[str, SensorSpec]:
    """One SensorSpec per channel: the first calibrated_sensor record of that channel in v1.0-mini.

    The mounts are identical across the v1.0-mini scenes for LiDAR and radar (checked when copied).
    """
    sensors = {s["token"]: s for s in read_json(TABLES / "sensor.json", "package table")}
    out: dict[str, SensorSpec] = {}
    for rec in read_json(TABLES / "calibrated_sensor.json", "package table"):
        s = sensors[rec["sensor_token"]]
        if s["channel"] not in out:
            out[s["channel"]] = SensorSpec(
                s["channel"], s["modality"], Pose(rec["translation"], rec["rotation"]), rec["camera_intrinsic"]
            )
    return out


def load_calibration_json(path: str | Path) -> SensorSpec:
    """A user's calibrated_sensor JSON record ({"translation": [...], "rotation": [w, x, y, z]}, plus
    optional "channel"/"modality") as a SensorSpec; every number checked (`pose_json`)."""
    path = Path(path)
    rec = read_json(path, "calibration file")
    if not isinstance(rec, dict) or "translation" not in rec or "rotation" not in rec:
        raise DataFileError(path, 'calibration must be a JSON object with "translation" [x, y, z] and "rotation" [w, x, y, z]')
    mount = pose_from_json(path, "calibration", rec, MAX_MOUNT_TRANSLATION_M)
    return SensorSpec(rec.get("channel", ""), rec.get("modality", ""), mount, rec.get("camera_intrinsic", []))
