"""The zoo's folders: where each variant's checkpoints live, which one backs a variant, and `publish`.

    assets/zoo/<variant>/model.safetensors + model.json   seed 0's checkpoint (config inside): the app's model
    assets/zoo/<variant>/train.log, train_config.json      how it was trained
    assets/zoo/<variant>/val_metrics.json                  its validation metrics at the end of training
    assets/zoo/<variant>/seed<k>/                          the same files for training seed k > 0

A zoo holds models of one preset (ZOO_PRESET for the committed one). Whether a folder's checkpoint counts as
its variant is `variants.variant_of` of its config, compared with the variant's at that preset: the app's
lookups here, `publish`, the report's seed pool and `detect`'s default all ask it. `python main.py eval
--checkpoint assets/zoo/<variant>` recomputes the metrics from the checkpoint and the data and reports the
largest difference to the committed ones.
"""

from __future__ import annotations

import logging
import threading
from dataclasses import dataclass
from pathlib import Path

from lirafusion.config import Preset
from lirafusion.errors import LiraFusionError
from lirafusion.eval.validation import read_history, write_history
from lirafusion.files import atomic_write_bytes
from lirafusion.model.checkpoint_files import checkpoint_paths, folder_checkpoint, read_checkpoint_meta
from lirafusion.run_files import HISTORY_FILE, RUN_CONFIG, RUN_LOG, VAL_HISTORY_FILE, VAL_METRICS_FILE
from lirafusion.zoo.variants import KNOWN_VARIANTS, ModelIdentity, Variant, variant_named, variant_of

log = logging.getLogger(__name__)

ZOO_DIR = Path(__file__).resolve().parent.parent.parent / "assets" / "zoo"
# The preset of the committed zoo's models (the app's default): the only one `publish` puts into ZOO_DIR.
ZOO_PRESET = Preset.LITE.value
SEED_PREFIX = "seed"


class NoZooCheckpoint(LiraFusionError):
    """No zoo folder holds a checkpoint for what was asked (`default_checkpoint`)."""


def display_path(path: Path) -> str:
    """A path as the user typed it from the repository root: relative to the working folder when inside it."""
    try:
        return str(Path(path).resolve().relative_to(Path.cwd().resolve()))
    except ValueError:
        return str(path)


def seed_folder(variant: Variant, zoo: Path = ZOO_DIR, seed: int = 0) -> Path:
    """Where a training seed of a variant is (or would be) committed: its folder for seed 0, `seed<k>/` in it else."""
    d = Path(zoo) / variant.name
    return d if seed == 0 else d / f"{SEED_PREFIX}{seed}"


def checkpoint_dir(variant: Variant, zoo: Path = ZOO_DIR, seed: int = 0) -> Path | None:
    """The variant's folder for a training seed when a checkpoint is committed there, else None (not trained yet).

    Seed 0 is the variant's folder itself (the model the app toggles); seed k > 0 is its subfolder
    `seed<k>/`, holding the same files, kept for the report's and the app's spread over seeds.
    """
    d = seed_folder(variant, zoo, seed)
    return d if folder_checkpoint(d) is not None else None


def seed_dirs(variant: Variant, zoo: Path = ZOO_DIR) -> dict[int, Path]:
    """seed -> checkpoint folder, for every committed seed of a variant (seed 0 first); {} if none is."""
    found = {}
    base = checkpoint_dir(variant, zoo)
    if base is not None:
        found[0] = base
    root = Path(zoo) / variant.name
    if root.is_dir():
        for d in sorted(root.iterdir()):
            tail = d.name[len(SEED_PREFIX):]
            if (d.is_dir() and d.name.startswith(SEED_PREFIX) and tail.isdigit() and int(tail) > 0
                    and folder_checkpoint(d) is not None):
                found[int(tail)] = d
    return dict(sorted(found.items()))


# ----- what a checkpoint is -----

_identities: dict[Path, tuple[int, ModelIdentity]] = {}  # JSON path -> (its mtime, what its config is)
_identities_lock = threading.Lock()


def checkpoint_identity(stem: Path) -> ModelIdentity:
    """`variant_of` of a checkpoint's config, read again when its JSON changed (the app asks per toggle).
    Raises what reading the JSON raises (LiraFusionError, OSError, ValueError)."""
    meta_path = checkpoint_paths(stem)[1]
    mtime = meta_path.stat().st_mtime_ns
    with _identities_lock:
        known = _identities.get(meta_path)
    if known is not None and known[0] == mtime:
        return known[1]
    identity = variant_of(read_checkpoint_meta(stem).config)
    with _identities_lock:
        _identities[meta_path] = (mtime, identity)
    return identity


def zoo_preset(zoo: Path = ZOO_DIR) -> str | None:
    """The preset a zoo folder holds: ZOO_PRESET for the committed zoo; another folder's is that of the first
    readable seed-0 checkpoint in it (None while it has none: the first model published decides)."""
    if Path(zoo).resolve() == ZOO_DIR.resolve():
        return ZOO_PRESET
    for v in KNOWN_VARIANTS:
        stem = folder_checkpoint(Path(zoo) / v.name)
        if stem is not None:
            try:
                return checkpoint_identity(stem).preset
            except (LiraFusionError, OSError, ValueError):
                continue
    return None


def mismatch(stem: Path, variant: Variant, preset_name: str) -> str | None:
    """Why the checkpoint at `stem` cannot be `variant` at `preset_name` (None: it is). Raises what reading
    its JSON raises."""
    got = checkpoint_identity(stem)
    json_path = display_path(checkpoint_paths(stem)[1])
    if got.preset != preset_name:
        return f"{json_path} is a {got.preset} checkpoint, not {preset_name}"
    if got != variant.identity(preset_name):
        named = got.variant.name if got.variant is not None else "no zoo variant"
        return f"{json_path} is {named} ({got.describe()}), not {variant.name}"
    return None


# ----- which checkpoint backs a variant -----


@dataclass(frozen=True)
class Backing:
    """The committed checkpoint behind a variant at a preset, or why there is none."""

    variant: Variant
    folder: Path  # the variant's seed-0 folder, where its checkpoint is (or would be) committed
    checkpoint: Path | None  # its stem; None: not trained here (`note` says why when the folder has a checkpoint)
    note: str = ""


def backing(variant: Variant, preset_name: str, zoo: Path = ZOO_DIR) -> Backing:
    """The checkpoint in `zoo` that backs `variant` for a zoo of `preset_name`: its seed-0 folder's, when that
    is the variant at that preset. Never raises: an unreadable JSON is a note."""
    folder = seed_folder(variant, zoo)
    stem = folder_checkpoint(folder)
    if stem is None:
        return Backing(variant, folder, None)
    try:
        why = mismatch(stem, variant, preset_name)
    except (LiraFusionError, OSError, ValueError) as e:
        why = f"{display_path(checkpoint_paths(stem)[1])} is unreadable ({type(e).__name__}: {e})"
    if why is not None:
        log.debug("zoo checkpoint %s does not back %s at %s: %s", stem, variant.name, preset_name, why)
        return Backing(variant, folder, None, why)
    return Backing(variant, folder, stem)


@dataclass(frozen=True)
class SeedCheckpoint:
    """One committed training seed of a variant (`seed_dirs`), as a zoo of one preset can use it."""

    seed: int
    folder: Path
    checkpoint: Path | None  # its stem; None: it cannot back the variant here (`problem` says why)
    loaded: bool = False  # it is the checkpoint the caller loads for the variant (`seed_checkpoints(loaded=...)`)
    problem: str | None = None


def seed_checkpoints(variant: Variant, preset_name: str, zoo: Path = ZOO_DIR,
                     loaded: Path | None = None) -> tuple[SeedCheckpoint, ...]:
    """Every committed training seed of the variant (seed 0 first), each with what keeps it from being the
    variant at `preset_name`, if anything: an unreadable JSON half, another preset, another variant. `loaded`:
    the stem the caller runs for the variant (its seed is marked). Never raises."""
    out = []
    for seed, folder in seed_dirs(variant, zoo).items():
        stem = folder_checkpoint(folder)
        if stem is None:  # removed since
            continue
        try:
            problem = mismatch(stem, variant, preset_name)
        except (LiraFusionError, OSError, ValueError) as e:
            problem = f"{type(e).__name__}: {e}"
        ok = problem is None
        out.append(SeedCheckpoint(seed, folder, stem if ok else None, ok and stem == loaded, problem))
    return tuple(out)


# `detect`'s choice when no --checkpoint is given, the first committed of these, ordered by the zoo's bench val
# NDS, the mean over its three training seeds (assets/RESULTS.md). With radar: full_cs 0.454, middle_cs 0.453,
# full_cc 0.451, middle_cc 0.447, early 0.438, lo 0.426; the four middle and full variants are not separable
# (std 0.011-0.015 each), and full_cs, the paper's LiRaFusion, has the best mean. Without radar, lo and then
# the radar models by their mean NDS fed no radar (early 0.421, middle_cc 0.416, full_cc 0.414, middle_cs 0.412,
# full_cs 0.403).
DEFAULT_ORDER_WITH_RADAR: tuple[str, ...] = ("full_cs", "middle_cs", "full_cc", "middle_cc", "early", "lo")
DEFAULT_ORDER_LIDAR_ONLY: tuple[str, ...] = ("lo", "early", "middle_cc", "full_cc", "middle_cs", "full_cs")


def default_order(with_radar: bool) -> tuple[Variant, ...]:
    return tuple(variant_named(n) for n in (DEFAULT_ORDER_WITH_RADAR if with_radar else DEFAULT_ORDER_LIDAR_ONLY))


def default_checkpoint(zoo: Path = ZOO_DIR, with_radar: bool = True) -> Path:
    """The first variant folder of `default_order` holding a checkpoint, or NoZooCheckpoint saying how to get one.
    A folder whose model is not the variant it is named for is still used (the user put it there), with a warning."""
    order = default_order(with_radar)
    for v in order:
        d = checkpoint_dir(v, zoo)
        if d is None:
            continue
        try:
            got = checkpoint_identity(folder_checkpoint(d))
            want = v.identity(got.preset)
        except (LiraFusionError, OSError, ValueError):
            return d  # loading it says what is wrong, naming the file
        if got != want:
            log.warning("%s holds %s, not zoo variant %s; using it", display_path(d), got.describe(), v.name)
        return d
    raise NoZooCheckpoint(
        f"no --checkpoint given and no zoo checkpoint in {zoo} (looked for {', '.join(v.name for v in order)}); pass "
        "--checkpoint <stem | .safetensors | folder> or train one (python main.py train ...)"
    )


# ----- publishing a run -----


def publish(run_dir: str | Path, name: str, zoo: Path = ZOO_DIR, seed: int = 0, folder: Path | None = None) -> Path:
    """Copy a finished run's checkpoint, log, config and final validation metrics into the zoo: the variant's
    folder for seed 0, its `seed<k>/` subfolder for another seed (`checkpoint_dir`), or `folder` (the queue's
    lo pretrain: a run the app never toggles, kept so a new machine can fine-tune from it). Refused: a run that
    is not the variant (`variant_of`), or not of the zoo's preset (`zoo_preset`)."""
    run_dir = Path(run_dir)
    variant = variant_named(name)  # a known name, else a clear error
    weights, meta = checkpoint_paths(run_dir)
    needed = (weights, meta, run_dir / RUN_LOG, run_dir / HISTORY_FILE)
    missing = [p.name for p in needed if not p.exists()]
    if missing:
        raise FileNotFoundError(f"{run_dir}: not a finished run, missing {', '.join(missing)}")
    history = read_history(run_dir / HISTORY_FILE)
    if not history:
        raise ValueError(f"{run_dir / HISTORY_FILE}: the run was never validated")
    checkpoint_meta = read_checkpoint_meta(meta)
    # The checkpoint records the validation it ended with; an older last entry means that one never finished.
    val_epoch = checkpoint_meta.extra.get("val", {}).get("epoch")
    if val_epoch != history[-1].epoch:
        raise ValueError(f"{meta}: the checkpoint's validation (epoch {val_epoch}) is not the run's last "
                         f"({history[-1].epoch} in {HISTORY_FILE}); resume the run to finish it")
    got = variant_of(checkpoint_meta.config)
    held = zoo_preset(zoo)
    if held is not None and got.preset != held:
        raise ValueError(f"{meta}: the run is a {got.preset} model; the zoo {zoo} holds {held} models")
    want = variant.identity(got.preset)
    if got != want:
        raise ValueError(f"{meta}: the run is {got.describe()}, zoo variant {name} is {want.describe()}")
    trained_seed = checkpoint_meta.extra.get("train", {}).get("seed")
    if trained_seed is not None and trained_seed != seed:
        raise ValueError(f"{meta}: the run was trained with seed {trained_seed}, not {seed}")
    out = seed_folder(variant, zoo, seed) if folder is None else Path(folder)
    out.mkdir(parents=True, exist_ok=True)
    for p in (weights, meta, run_dir / RUN_LOG, run_dir / RUN_CONFIG):
        if p.exists():  # atomic copies: an interrupted publish leaves the old variant readable
            atomic_write_bytes(out / p.name, p.read_bytes())
    history[-1].write(out / VAL_METRICS_FILE)
    write_history(out / VAL_HISTORY_FILE, history)
    log.info("published %s as zoo variant %s", run_dir, out)
    return out
