"""The stamp a generated dataset folder carries: what the simulator wrote there (its version, preset, seed).

Part of a dataset's layout, beside its `v1.0-*` tables: training's dataset fingerprint and the report's
cache key read it, the simulator writes it (`lirafusion/sim/datasets.py`). A folder without one (the real
nuScenes) has no stamp.
"""

from __future__ import annotations

import json
from pathlib import Path

STAMP_NAME = "lirafusion_sim.json"


def read_stamp(dataroot: Path) -> dict | None:
    """The folder's stamp, None where it has none or it is unreadable."""
    try:
        return json.loads((Path(dataroot) / STAMP_NAME).read_text())
    except (OSError, json.JSONDecodeError):
        return None
