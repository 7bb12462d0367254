"""The stamp a generated dataset folder carries: what the simulator wrote there (its version, preset, seed).

Part of a dataset's layout, beside its `v1.0-*` tables: training's dataset fingerprint and the report's
cache key read it, the simulator writes it (`lirafusion/sim/datasets.py`). A folder without one (the real
nuScenes) has no stamp.
"""

from __future__ import annotations

from pathlib import Path

from lirafusion.errors import DataFileError
from lirafusion.files import read_json

STAMP_NAME = "lirafusion_sim.json"


def read_stamp(dataroot: Path) -> dict | None:
    """The folder's stamp, None where it has none or it is unreadable (not a JSON object, not a regular file):
    a folder with a damaged stamp is then treated as one the simulator did not write."""
    try:
        stamp = read_json(Path(dataroot) / STAMP_NAME, "dataset stamp")
    except DataFileError:
        return None
    return stamp if isinstance(stamp, dict) else None
