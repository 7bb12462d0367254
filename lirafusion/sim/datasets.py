"""The simulator's datasets: presets (`demo`, `bench`), resumable generation and the cached demo.

Generation runs scene by scene; each finished scene is cached on disk (its points in two flat
binary files, everything else in JSON, a DONE marker last), so a killed run continues with the
first unfinished scene. Once all scenes are cached the nuScenes writer turns them into the dataset
(reading the cached points through memory maps), a stamp file records what was generated, and the
cache is removed.
"""

from __future__ import annotations

import contextlib
import ctypes
import fcntl
import json
import logging
import multiprocessing as mp
import os
import shutil
import signal
import sys
import threading
import zlib
from concurrent.futures import ProcessPoolExecutor, wait
from dataclasses import asdict, dataclass, replace
from enum import Enum
from pathlib import Path
from typing import Iterator

import cv2
import numpy as np
from threadpoolctl import threadpool_limits  # with scikit-learn, which the devkit needs
from tqdm import tqdm

from lirafusion.data.calibration import standard_mounts
from lirafusion.data.drive import Annotation, Drive, Pose, Scene, Sweep
from lirafusion.data.nuscenes_writer import write_dataset
from lirafusion.data.pointfiles import RADAR_DTYPE
from lirafusion.data.schema import LIDAR_FILE
from lirafusion.data.stamp import STAMP_NAME, read_stamp
from lirafusion.data.sensors import LIDAR_CHANNEL, RADAR_CHANNELS
from lirafusion.errors import DatasetError
from lirafusion.sim.scenes import KEYFRAME_HZ, LIDAR_SWEEPS_PER_KEYFRAME, SceneRequest, SceneSimulator

log = logging.getLogger(__name__)

PR_SET_PDEATHSIG = 1  # linux/prctl.h

# Bump when the simulator's output changes, so cached datasets are regenerated. 2: mesh agents and
# clutter cast by Embree with a rolling shutter, a quarter of bench val rainy (issue 14).
SIM_VERSION = 2
CACHE_DIR_NAME = ".sim_cache"
MAP_CACHE_NAME = "map.u8"  # a cached scene's map mask, raw uint8 rows (its shape in scene.json)
DATA_ENV = "LIRAFUSION_DATA"
DEFAULT_DATA_HOME = Path("~/.cache/lirafusion")
SCENE_SECONDS = 20.0  # nuScenes scenes are ~20 s

# demo: four real v1.0-mini scene names, one per nuScenes location (the writer draws one map per
# location, so each map is one scene's roads), both mini_val scenes among them, two of the four rainy.
# Scenes are shorter than nuScenes' 20 s so that the first use generates in well under two minutes.
DEMO_SCENES: tuple[tuple[str, bool, str], ...] = (
    ("scene-0061", False, "singapore-onenorth"),
    ("scene-0103", True, "boston-seaport"),
    ("scene-0916", False, "singapore-queenstown"),
    ("scene-1077", True, "singapore-hollandvillage"),
)
DEMO_SCENE_SECONDS = 8.0
# bench: scene names from the devkit's official train and val splits, so DetectionEval(eval_set="val")
# evaluates its val part officially. 28 train x 20 s = 1120 training keyframes, enough for a small
# detector to learn from in about an hour on two CPU cores (a few epochs); 12 val scenes = 480 frames,
# at least a quarter of them rainy (3 scenes, 120 frames): nuScenes val has 968 rainy frames of 6019
# (16 %), but at 1 in 6 this val would have 80 rainy frames from 2 scenes, too few for the weather
# table to say anything. Train rain share ~20 % (nuScenes train's).
BENCH_TRAIN_SCENES = 28
BENCH_VAL_SCENES = 12
BENCH_VAL_RAIN_FRACTION = 0.25
BENCH_TRAIN_RAIN_FRACTION = 0.2


class Preset(str, Enum):
    DEMO = "demo"
    BENCH = "bench"


@dataclass(frozen=True)
class SceneEntry:
    name: str
    rain: bool
    split: str  # the devkit split the name comes from
    location: str | None = None  # None: drawn by the scene's seed


@dataclass(frozen=True)
class SimConfig:
    preset: str
    version: str  # nuScenes version folder
    scenes: tuple[SceneEntry, ...]
    duration_s: float = SCENE_SECONDS

    def stamp(self, seed: int) -> dict:
        """What identifies a generated dataset, as it reads back from JSON (tuples become lists)."""
        return json.loads(json.dumps({"sim_version": SIM_VERSION, "seed": int(seed), "config": asdict(self)}))


def preset_config(preset: Preset | str, n_scenes: int | None = None, seed: int = 0) -> SimConfig:
    """The scenes of a preset; `n_scenes` shrinks (or grows) it, keeping its train/val proportions."""
    preset = Preset(preset)
    if preset == Preset.DEMO:
        entries = [SceneEntry(n, r, "mini_val" if n in ("scene-0103", "scene-0916") else "mini_train", loc)
                   for n, r, loc in DEMO_SCENES]
        if n_scenes is not None:
            entries = entries[: max(int(n_scenes), 1)]
        return SimConfig(preset.value, "v1.0-mini", tuple(entries), DEMO_SCENE_SECONDS)
    # Imported here: the devkit package pulls scikit-learn in (~3 s of CPU per process), and the demo
    # preset and the simulation workers need none of it.
    from nuscenes.utils.splits import create_splits_scenes

    splits = create_splits_scenes()
    n_train, n_val = BENCH_TRAIN_SCENES, BENCH_VAL_SCENES
    if n_scenes is not None:
        n = max(int(n_scenes), 2)
        n_val = max(1, int(round(n * BENCH_VAL_SCENES / (BENCH_TRAIN_SCENES + BENCH_VAL_SCENES))))
        n_train = max(n - n_val, 1)
    if n_train > len(splits["train"]) or n_val > len(splits["val"]):
        raise ValueError(f"bench: at most {len(splits['train'])} train and {len(splits['val'])} val scenes exist in the "
                         f"devkit's splits, asked for {n_train} and {n_val}")
    rng = np.random.default_rng([seed, 0xBE7C])
    train = sorted(rng.choice(sorted(splits["train"]), n_train, replace=False).tolist())
    val = sorted(rng.choice(sorted(splits["val"]), n_val, replace=False).tolist())
    # Rain on a fixed share of each split, spread over the list by the seed (val: at least that share).
    def rainy(names: list[str], frac: float, at_least: bool = False) -> set[str]:
        k = int(np.ceil(len(names) * frac - 1e-9)) if at_least else int(round(len(names) * frac))
        return set(rng.choice(names, k, replace=False).tolist()) if k else set()
    wet_train, wet_val = rainy(train, BENCH_TRAIN_RAIN_FRACTION), rainy(val, BENCH_VAL_RAIN_FRACTION, at_least=True)
    entries = [SceneEntry(n, n in wet_train, "train") for n in train] + [SceneEntry(n, n in wet_val, "val") for n in val]
    return SimConfig(preset.value, "v1.0-trainval", tuple(entries), SCENE_SECONDS)


def scene_seed(seed: int, name: str) -> tuple[int, ...]:
    """A scene's seed depends only on the dataset seed and its name (stable when the scene list changes)."""
    return (int(seed), zlib.crc32(name.encode("utf-8")))


# ----- per-scene cache -------------------------------------------------------------------------


def _ann_to_json(a: Annotation) -> dict:
    return {"track_id": int(a.track_id), "category": a.category, "translation": [float(v) for v in a.translation],
            "size": [float(v) for v in a.size], "rotation": [float(v) for v in a.rotation], "attribute": a.attribute,
            "visibility": int(a.visibility), "num_lidar_pts": int(a.num_lidar_pts), "num_radar_pts": int(a.num_radar_pts)}


def _ann_from_json(d: dict) -> Annotation:
    return Annotation(d["track_id"], d["category"], np.array(d["translation"]), np.array(d["size"]),
                      np.array(d["rotation"]), d["attribute"], d["visibility"], d["num_lidar_pts"], d["num_radar_pts"])


def simulate_to_cache(entry: SceneEntry, seed: int, duration_s: float, folder: Path, progress=None) -> None:
    """Simulate one scene into `folder` (points streamed to disk); DONE is written last."""
    if folder.exists():
        shutil.rmtree(folder)  # a half-written scene from a killed run
    folder.mkdir(parents=True)
    sim = SceneSimulator(SceneRequest(entry.name, entry.rain, scene_seed(seed, entry.name), duration_s, entry.location))
    records = []
    offsets = {"lidar": 0, "radar": 0}
    with open(folder / "lidar.f32", "wb") as fl, open(folder / "radar.bin", "wb") as fr:
        for sw in sim.sweeps():
            kind = "lidar" if sw.channel == LIDAR_CHANNEL else "radar"
            pts = np.ascontiguousarray(sw.points, dtype="<f4" if kind == "lidar" else RADAR_DTYPE)
            (fl if kind == "lidar" else fr).write(pts.tobytes())
            p = sw.ego_pose
            records.append([sw.channel, int(sw.timestamp), [float(v) for v in p.translation], [float(v) for v in p.rotation],
                            -1 if sw.keyframe is None else int(sw.keyframe), offsets[kind], int(len(pts))])
            offsets[kind] += len(pts)
            if progress is not None and kind == "lidar":
                progress.update(1)
    anns = sim.annotations()
    meta = {
        "name": entry.name, "description": sim.scenario.description(), "location": sim.spec.location,
        "date_captured": sim.date_captured, "vehicle": sim.vehicle, "logfile": sim.logfile,
        "keyframe_timestamps": [int(t) for t in sim.keyframe_timestamps], "sweeps": records,
        "annotations": [[_ann_to_json(a) for a in kf] for kf in anns],
        "simulation": {"rain_rate_mm_h": sim.spec.weather.rain_rate_mm_h, "layout": sim.spec.layout.value,
                       "seed": list(scene_seed(seed, entry.name)), "split": entry.split},
    }
    # The mask as raw bytes (the writer encodes the dataset's PNG): a PNG round trip through the cache
    # cost ~0.2 s of CPU a scene.
    mask = np.ascontiguousarray(sim.map_mask(), np.uint8)
    meta["map_shape"] = [int(v) for v in mask.shape]
    (folder / MAP_CACHE_NAME).write_bytes(mask.tobytes())
    (folder / "scene.json").write_text(json.dumps(meta))
    (folder / "DONE").write_text("ok\n")


def load_cached_scene(folder: Path) -> Scene:
    """A cached scene as a drive.Scene whose sweep points are memory-mapped from the cache."""
    if not (folder / "DONE").exists():
        raise DatasetError(f"{folder}: scene cache is incomplete (no DONE marker); regenerate it")
    try:
        meta = json.loads((folder / "scene.json").read_text())
    except (OSError, json.JSONDecodeError) as e:
        raise DatasetError(f"{folder / 'scene.json'}: unreadable scene cache ({e})") from None
    lidar = _memmap(folder / "lidar.f32", np.dtype("<f4"), len(LIDAR_FILE))
    radar = _memmap(folder / "radar.bin", RADAR_DTYPE, None)
    sweeps = []
    for channel, ts, t, q, key, off, n in meta["sweeps"]:
        pts = lidar[off: off + n] if channel == LIDAR_CHANNEL else radar[off: off + n]
        sweeps.append(Sweep(channel, ts, Pose(t, q), pts, None if key < 0 else key))
    mask = _read_map(folder, meta)
    mounts = standard_mounts()
    return Scene(
        name=meta["name"], description=meta["description"], location=meta["location"],
        date_captured=meta["date_captured"], vehicle=meta["vehicle"],
        sensors=[mounts[LIDAR_CHANNEL]] + [mounts[c] for c in RADAR_CHANNELS],
        keyframe_timestamps=meta["keyframe_timestamps"], sweeps=sweeps,
        annotations=[[_ann_from_json(a) for a in kf] for kf in meta["annotations"]],
        map_mask=mask, logfile=meta["logfile"],
    )


def _read_map(folder: Path, meta: dict) -> np.ndarray:
    path = folder / MAP_CACHE_NAME
    shape = meta.get("map_shape")
    if shape is None or not path.exists():  # a scene cached by an older simulator: a PNG
        png = folder / "map.png"
        mask = cv2.imdecode(np.frombuffer(png.read_bytes(), np.uint8), cv2.IMREAD_UNCHANGED) if png.exists() else None
        if mask is None:
            raise DatasetError(f"{folder}: scene cache has no readable map mask; regenerate it")
        return mask
    raw = np.fromfile(path, np.uint8)
    if len(shape) != 2 or raw.size != int(shape[0]) * int(shape[1]):
        raise DatasetError(f"{path}: {raw.size} bytes do not make the {shape} map mask scene.json records; regenerate it")
    return raw.reshape(int(shape[0]), int(shape[1]))


def _memmap(path: Path, dtype: np.dtype, width: int | None) -> np.ndarray:
    size = path.stat().st_size
    if size == 0:
        return np.zeros((0, width) if width else 0, dtype=dtype)
    item = dtype.itemsize * (width or 1)
    if size % item:
        raise DatasetError(f"{path}: {size} bytes is not a whole number of {item}-byte points; the cache is corrupt")
    shape = (size // item, width) if width else (size // item,)
    return np.memmap(path, dtype=dtype, mode="r", shape=shape)


# ----- generation -------------------------------------------------------------------------------


@contextlib.contextmanager
def _locked(folder: Path) -> Iterator[None]:
    """One generator per folder at a time (the app and a test may both ask for the demo)."""
    folder.mkdir(parents=True, exist_ok=True)
    with open(folder / ".lock", "w") as fh:
        fcntl.flock(fh, fcntl.LOCK_EX)
        try:
            yield
        finally:
            fcntl.flock(fh, fcntl.LOCK_UN)


def generate(preset: Preset | str | SimConfig, out_dir: str | Path, seed: int = 0, *, n_scenes: int | None = None,
             progress: bool = True, keep_cache: bool = False, jobs: int = 1) -> Path:
    """Generate a preset's dataset under `out_dir` (the dataroot); returns it.

    Deterministic in (preset, seed), whatever `jobs` (scenes are independent: each has its own seed).
    Resumable: scenes already cached under `out_dir/.sim_cache` are not simulated again. A folder
    already holding this exact dataset (same stamp) is left as is.
    """
    cfg = preset if isinstance(preset, SimConfig) else preset_config(preset, n_scenes, seed)
    root = Path(out_dir).expanduser()
    stamp = cfg.stamp(seed)
    with _locked(root):
        if read_stamp(root) == stamp and (root / cfg.version).is_dir():
            log.info("%s already holds the %s dataset (seed %d); nothing to do", root, cfg.preset, seed)
            return root
        cache = root / CACHE_DIR_NAME
        _clear_old_dataset(root, cfg.version)
        if cache.exists() and _read_json(cache / "config.json") != stamp:
            shutil.rmtree(cache)  # cached scenes of other settings cannot be reused
        cache.mkdir(parents=True, exist_ok=True)
        (cache / "config.json").write_text(json.dumps(stamp))
        todo = [e for e in cfg.scenes if not (cache / e.name / "DONE").exists()]
        if len(todo) < len(cfg.scenes):
            log.info("resuming: %d of %d scenes already cached in %s", len(cfg.scenes) - len(todo), len(cfg.scenes), cache)
        per_scene = _lidar_sweeps_per_scene(cfg.duration_s)
        with tqdm(total=per_scene * len(todo), desc=f"simulating {cfg.preset}", unit="sweep", disable=not progress) as bar:
            if jobs <= 1 or len(todo) <= 1:
                # One job, one core: unlimited, OpenBLAS and OpenMP would spin the second core on the
                # simulator's small matrix products for no gain (half the CPU time went there).
                with _single_threaded():
                    for e in todo:
                        bar.set_postfix_str(f"{e.name}{' (rain)' if e.rain else ''}")
                        simulate_to_cache(e, seed, cfg.duration_s, cache / e.name, bar)
            else:
                _simulate_parallel(todo, seed, cfg.duration_s, cache, min(int(jobs), len(todo)), bar, per_scene)
        with _single_threaded():
            scenes = [load_cached_scene(cache / e.name) for e in cfg.scenes]
            write_dataset(Drive(cfg.version, scenes), root, progress=progress, overwrite=True)
        del scenes  # release the memory maps before the cache goes
        (root / STAMP_NAME).write_text(json.dumps(stamp, indent=1))
        if not keep_cache:
            shutil.rmtree(cache)
    log.info("generated %s (%s, %d scenes, seed %d) in %s", cfg.preset, cfg.version, len(cfg.scenes), seed, root)
    return root


def _simulate_scene_job(entry: SceneEntry, seed: int, duration_s: float, folder: str) -> str:
    # One thread per worker process: the workers already use every core between them.
    with _single_threaded():
        simulate_to_cache(entry, seed, duration_s, Path(folder))
    return entry.name


@contextlib.contextmanager
def _single_threaded() -> Iterator[None]:
    """BLAS, OpenMP and OpenCV on one thread (Embree's casts are given their thread count per call)."""
    cv_threads = cv2.getNumThreads()
    cv2.setNumThreads(1)
    try:
        with threadpool_limits(1):
            yield
    finally:
        cv2.setNumThreads(cv_threads)


def _die_with_parent() -> None:
    """Worker initializer: the kernel sends this worker SIGTERM when its parent dies (Linux prctl
    PR_SET_PDEATHSIG), so a killed `simulate --jobs N` leaves no orphaned simulations running."""
    if sys.platform.startswith("linux"):
        ctypes.CDLL(None, use_errno=True).prctl(PR_SET_PDEATHSIG, signal.SIGTERM)


def _simulate_parallel(todo: list[SceneEntry], seed: int, duration_s: float, cache: Path, jobs: int, bar,
                       per_scene: int) -> None:
    """Scenes on `jobs` cores, one thread each: `jobs - 1` worker processes and this process, which has
    the simulator imported already (a spawned worker spends ~1 s importing before its first scene).
    Each takes the next scene from one queue as it finishes one. A failing scene stops the run: no
    further scene starts (the ones already cached stay cached for the next, resumed, run)."""
    queue = list(todo)
    lock = threading.Lock()
    free = threading.Semaphore(jobs - 1)  # idle worker processes
    errors: list[BaseException] = []
    futures: dict = {}

    def take() -> SceneEntry | None:
        with lock:
            return queue.pop(0) if queue and not errors else None

    def finished(f) -> None:  # on the pool's thread
        if not f.cancelled():
            err = f.exception()
            if err is not None:
                with lock:
                    errors.append(err)
            else:
                bar.update(per_scene)
                bar.set_postfix_str(f"{futures[f].name} done")
        free.release()

    def feed(pool: ProcessPoolExecutor) -> None:  # on a thread of its own: a scene to each idle worker
        while True:
            free.acquire()
            e = take()
            if e is None:
                free.release()
                return
            f = pool.submit(_simulate_scene_job, e, seed, duration_s, str(cache / e.name))
            with lock:
                futures[f] = e
            f.add_done_callback(finished)

    with ProcessPoolExecutor(jobs - 1, mp_context=mp.get_context("spawn"), initializer=_die_with_parent) as pool:
        feeder = threading.Thread(target=feed, args=(pool,), name="simulate-feeder", daemon=True)
        feeder.start()
        try:
            with _single_threaded():
                while (e := take()) is not None:
                    bar.set_postfix_str(f"{e.name}{' (rain)' if e.rain else ''}")
                    simulate_to_cache(e, seed, duration_s, cache / e.name, bar)
        except BaseException as err:
            with lock:
                errors.append(err)
                queue.clear()
            raise
        finally:
            feeder.join()
            wait(list(futures))
        if errors:
            raise errors[0]  # a worker's error; the scenes finished so far stay cached


def _lidar_sweeps_per_scene(duration_s: float) -> int:
    return LIDAR_SWEEPS_PER_KEYFRAME * (int(round(duration_s * KEYFRAME_HZ)) - 1) + 1


def _read_json(path: Path) -> dict | None:
    try:
        return json.loads(path.read_text())
    except (OSError, json.JSONDecodeError):
        return None


def _clear_old_dataset(root: Path, version: str) -> None:
    """Remove a dataset this simulator wrote here before (recognized by its stamp or its cache)."""
    ours = read_stamp(root) is not None or (root / CACHE_DIR_NAME / "config.json").exists()
    existing = [p for p in root.glob("v1.0-*") if p.is_dir()]
    if not ours:
        if existing:
            raise DatasetError(f"{root}: holds a nuScenes dataset ({existing[0].name}) that the simulator did not write "
                               f"(no {STAMP_NAME}); choose another folder")
        return
    for name in ("samples", "sweeps", "maps"):
        if (root / name).is_dir():
            shutil.rmtree(root / name)
    for p in existing:
        shutil.rmtree(p)
    (root / STAMP_NAME).unlink(missing_ok=True)


def data_home() -> Path:
    return Path(os.environ.get(DATA_ENV) or DEFAULT_DATA_HOME).expanduser()


def ensure_dataset(name: str = "demo", *, seed: int = 0, progress: bool = True) -> tuple[Path, str]:
    """The dataroot and version of a preset's dataset in the data home, generated on first use.

    The data home is $LIRAFUSION_DATA or ~/.cache/lirafusion; a stamp (simulator version, seed,
    scene list) decides whether a cached dataset is current.
    """
    cfg = preset_config(name, seed=seed)
    root = data_home() / f"{cfg.preset}-seed{seed}" if seed else data_home() / cfg.preset
    stamp = cfg.stamp(seed)
    if read_stamp(root) != stamp or not (root / cfg.version).is_dir():
        log.info("generating the %s dataset into %s (first use)", cfg.preset, root)
        generate(cfg, root, seed, progress=progress)
    return root, cfg.version


def with_duration(cfg: SimConfig, duration_s: float) -> SimConfig:
    """The same scenes, shorter or longer (tests use second-long scenes)."""
    return replace(cfg, duration_s=float(duration_s))
