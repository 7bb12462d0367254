"""The devkit's `NuScenes`, its tables read through `lirafusion.files`: a table that is a FIFO, a
device, over its cap, not UTF-8 or truncated is refused naming that table's file (the devkit's own
`open` + `json.load` would hang, read for ever, or raise an error that names no file).

`check_tables` makes the cheap half of those checks (every table there, each a regular file within
its cap) before the devkit parses anything.
"""

from __future__ import annotations

import contextlib
import io
from pathlib import Path

from nuscenes.nuscenes import NuScenes

from lirafusion.errors import DataFileError, DatasetError
from lirafusion.files import TABLE_CAP, check_input, read_json

NUSCENES_TABLES = (
    "attribute", "calibrated_sensor", "category", "ego_pose", "instance", "log", "map",
    "sample", "sample_annotation", "sample_data", "scene", "sensor", "visibility",
)


def check_tables(dataroot: str | Path, version: str) -> Path:
    """`<dataroot>/<version>/`, holding every table as a regular file within TABLE_CAP; else
    DatasetError naming the folder (missing tables) or DataFileError naming the file."""
    folder = Path(dataroot) / version
    if not folder.is_dir():
        raise DatasetError(f"{folder}: no such folder; a nuScenes dataroot holds its tables in <dataroot>/<version>/")
    # exists(), not is_file(): a FIFO or a folder in a table's place is named as such below, not "missing".
    missing = [t for t in NUSCENES_TABLES if not (folder / f"{t}.json").exists()]
    if missing:
        raise DatasetError(f"{folder}: missing nuScenes tables {', '.join(t + '.json' for t in missing)}")
    for t in NUSCENES_TABLES:
        check_input(folder / f"{t}.json", "nuScenes table", TABLE_CAP)
    return folder


class _CheckedNuScenes(NuScenes):
    # The devkit loads every table through this method (nuscenes/nuscenes.py); the name is not mangled.
    def __load_table__(self, table_name: str):
        return read_json(Path(self.table_root) / f"{table_name}.json", "nuScenes table", cap=TABLE_CAP)


def load_nuscenes(dataroot: str | Path, version: str):
    """A devkit NuScenes of `<dataroot>/<version>/`, quiet; DataFileError naming a bad table's file,
    DatasetError naming the folder for what the devkit itself rejects."""
    folder = check_tables(dataroot, version)
    try:
        with contextlib.redirect_stdout(io.StringIO()):
            return _CheckedNuScenes(version=version, dataroot=str(dataroot), verbose=False)
    except DataFileError:
        raise
    except Exception as e:  # the devkit asserts or raises KeyError on broken tables
        raise DatasetError(f"{folder}: the nuScenes devkit cannot load these tables: {type(e).__name__}: {e}") from e
