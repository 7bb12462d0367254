"""Training: AdamW + one-cycle (CenterHead default) or FUTR3D's warm-up + step schedule (TransHead default),
gradient clipping, optional bf16 autocast, augmentation and GT paste, seeded and resumable, single process
or torch DDP under `torchrun` (gloo on CPU, NCCL on GPU).

    python main.py train --preset lite --fusion full --gate channel_specific --dataroot DIR --out runs/full_cs
    torchrun --nproc_per_node 2 main.py train ...   # the same command, data-parallel

A run folder holds `train.log` (loss components per step, validation metrics per epoch),
`state.pt` (resume: model, optimizer and lr-scheduler state, loadable with `torch.load(weights_only=True)`),
`metrics.json`, and at the end `model.safetensors` + `model.json` (the checkpoint the app loads).
"""

from __future__ import annotations

import contextlib
import ctypes
import dataclasses
import fcntl
import hashlib
import io
import json
import logging
import os
import pickle
import platform
import shutil
import time
import warnings
from collections.abc import Callable
from dataclasses import asdict, dataclass
from functools import partial
from pathlib import Path

import numpy as np
import torch
import torch.distributed as dist
from torch.utils.data import DataLoader, Dataset
from tqdm import tqdm

from lirafusion.config import (
    DEFAULT_SCHEDULE,
    ONE_CYCLE_LR,
    DetectorConfig,
    config_differences,
    HeadKind,
    InputConfig,
    LrSchedule,
    TrainConfig,
    step_recipe,
)
from lirafusion.data.augment import (
    AugmentConfig,
    GlobalAugment,
    class_balanced_indices,
    drop_invalid_boxes,
    gt_paste_epochs,
    shuffle_lidar,
)
from lirafusion.data.frame import Frame
from lirafusion.data.gt_database import INDEX_FILE, GTDatabase, GTPaste, GTPasteConfig, build_gt_database
from lirafusion.data.nuscenes_frames import NuScenesFrames
from lirafusion.data.sensors import LIDAR_CHANNEL, RADAR_CHANNELS
from lirafusion.data.stamp import read_stamp
from lirafusion.errors import DataFileError, DatasetError, LiraFusionError, RunFolderError
from lirafusion.eval.config import DetectionConfig
from lirafusion.eval.detection_metrics import evaluate
from lirafusion.eval.validation import ValidationResult, read_history, write_history
from lirafusion.files import STATE_CAP, atomic_write_bytes, atomic_write_json, check_input, read_json
from lirafusion.model.checkpoint import save_checkpoint
from lirafusion.model.checkpoint_files import FOLDER_STEM, folder_checkpoint
from lirafusion.model.detector import build_detector
from lirafusion.model.inputs import Batch, frames_to_batch
from lirafusion.model.predict import EVAL_BATCH_SIZE, predict
from lirafusion.run_files import HISTORY_FILE, RUN_CONFIG, RUN_LOG, STATE_FILE
from lirafusion.warm_start import WarmStart, check_source, warm_start
from lirafusion.zoo.store import ZOO_DIR
from lirafusion.zoo.variants import variant_of

log = logging.getLogger(__name__)


# ----- distributed -----------------------------------------------------------------------------


@dataclass(frozen=True)
class DistInfo:
    rank: int = 0
    world_size: int = 1
    local_rank: int = 0

    @property
    def is_main(self) -> bool:
        return self.rank == 0


def init_distributed() -> DistInfo:
    """Join the torchrun process group when launched by torchrun; a single process otherwise."""
    world = int(os.environ.get("WORLD_SIZE", "1"))
    if world <= 1:
        return DistInfo()
    if not dist.is_initialized():
        backend = "nccl" if torch.cuda.is_available() else "gloo"
        dist.init_process_group(backend)
    info = DistInfo(dist.get_rank(), dist.get_world_size(), int(os.environ.get("LOCAL_RANK", "0")))
    if torch.cuda.is_available():
        torch.cuda.set_device(info.local_rank)
    return info


def device_for(info: DistInfo) -> torch.device:
    return torch.device("cuda", info.local_rank) if torch.cuda.is_available() else torch.device("cpu")


def device_name(device: torch.device) -> str:
    """What a run trained on, for its log: the GPU's name, or the CPU's (the zoo's logs say where each ran)."""
    if device.type == "cuda":
        return f"{device} ({torch.cuda.get_device_name(device)})"
    model = platform.machine()
    try:
        with open("/proc/cpuinfo") as f:
            model = next((line.split(":", 1)[1].strip() for line in f if line.startswith("model name")), model)
    except OSError:
        pass
    return f"cpu ({model}, {os.cpu_count()} cores)"


# ----- data -----------------------------------------------------------------------------------


# Extra random streams of a training frame: drawing from them leaves the augmentation's draws as they are.
RADAR_DROPOUT_STREAM = 0xD50
POINT_SHUFFLE_STREAM = 0x5AF


class TrainFrames(Dataset):
    """Training frames, augmented deterministically per (seed, epoch, index).

    `augment_for(epoch)` picks the augmentation of an epoch: GT paste is switched off for the last
    epochs, as LiRaFusion's schedule does (`gt_paste_epochs`). As the official training pipeline: GT
    boxes that no LiDAR and no radar point hits are dropped first (`use_valid_flag`), and the LiDAR
    rows are shuffled last (PointShuffle), each from its own random stream.
    """

    def __init__(self, frames: NuScenesFrames, tokens: list[str], augment_for, seed: int, radar_dropout: float = 0.0):
        if not 0.0 <= radar_dropout <= 1.0:
            raise ValueError(f"radar_dropout is a probability in [0, 1], got {radar_dropout}")
        self.frames = frames
        self.tokens = tokens
        self.augment_for = augment_for
        self.seed = seed
        self.radar_dropout = radar_dropout
        self.epoch = 0

    def __len__(self) -> int:
        return len(self.tokens)

    def __getitem__(self, i: int) -> Frame:
        frame = drop_invalid_boxes(self.frames.frame(self.tokens[i]))
        augment = self.augment_for(self.epoch)
        if augment is not None:
            frame = augment(frame, np.random.default_rng([self.seed, self.epoch, i]))
        # Radar failure: a frame without any radar return. Its own random stream, so the other
        # augmentation draws stay those of a run without dropout.
        if self.radar_dropout > 0:
            draw = np.random.default_rng([self.seed, self.epoch, i, RADAR_DROPOUT_STREAM]).random()
            if draw < self.radar_dropout:
                frame = frame.without_radar()
        return shuffle_lidar(frame, np.random.default_rng([self.seed, self.epoch, i, POINT_SHUFFLE_STREAM]))


def collate(frames: list[Frame], inputs: InputConfig) -> Batch:
    return frames_to_batch(frames, inputs, with_targets=True)


def epoch_order(n: int, epoch: int, seed: int, info: DistInfo, balanced: list[int] | None = None,
                limit: int | None = None) -> list[int]:
    """This process's sample indices for an epoch: a seeded permutation (its first `limit`), split by rank,
    equal lengths."""
    base = np.asarray(balanced if balanced is not None else np.arange(n))
    order = base[np.random.default_rng([seed, epoch, 7919]).permutation(len(base))][:limit]
    per = len(order) // info.world_size
    return order[info.rank * per : (info.rank + 1) * per].tolist()


# ----- the loop -------------------------------------------------------------------------------


def dataset_fingerprint(dataroot: Path, version: str) -> str:
    """A short hash naming one dataset's contents: its resolved path, its generator stamp, and the size and
    mtime of every table (two datasets in folders of the same name, or one regenerated in place, differ)."""
    root = Path(dataroot).resolve()
    tables = sorted((p.name, p.stat().st_size, p.stat().st_mtime_ns) for p in (root / version).glob("*.json"))
    doc = json.dumps([str(root), version, read_stamp(root), tables], sort_keys=True, default=str)
    return hashlib.sha256(doc.encode()).hexdigest()[:16]


def gt_database_for(frames: NuScenesFrames, tokens: list[str], split: str, cache_root: Path):
    """The GT-paste database of a training split, built once and cached (its points depend on the sweeps)."""
    key = (f"{frames.dataroot.resolve().name}-{frames.version}-{split}-{len(tokens)}f-l{frames.lidar_sweeps}"
           f"r{frames.radar_sweeps}-{dataset_fingerprint(frames.dataroot, frames.version)}")
    root = cache_root / key
    cache_root.mkdir(parents=True, exist_ok=True)
    # Runs started side by side share the database: the first builds it, the others wait for it.
    with open(cache_root / f"{key}.lock", "w") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)
        if (root / INDEX_FILE).exists():
            return GTDatabase.load(root)
        log.info("building the GT database of %d %s frames into %s", len(tokens), split, root)
        return build_gt_database((frames.frame(t) for t in tokens), root, total=len(tokens), overwrite=True)


# The GT-paste database cache (docs/design.md §1 "Training recipe and augmentation"): $LIRAFUSION_GT_CACHE,
# else beside the dataset it is cut from (`<dataroot>/lirafusion_gt_database/`, as mmdet3d keeps its
# `nuscenes_gt_database/` in the data root), else, for a dataset folder that cannot be written, the user cache.
# Never beside --out: a run writes only into its own folder.
GT_CACHE_ENV = "LIRAFUSION_GT_CACHE"
GT_CACHE_DIRNAME = "lirafusion_gt_database"
USER_GT_CACHE = Path("~/.cache/lirafusion/gt_database")


def gt_cache_root(dataroot: Path) -> Path:
    """Where the GT databases of a dataset are cached (`GT_CACHE_ENV`, the dataset folder, the user cache)."""
    if os.environ.get(GT_CACHE_ENV):
        return Path(os.environ[GT_CACHE_ENV]).expanduser()
    beside = Path(dataroot) / GT_CACHE_DIRNAME
    if os.access(beside if beside.exists() else Path(dataroot), os.W_OK | os.X_OK):
        return beside
    return USER_GT_CACHE.expanduser()


def augmentation_schedule(cfg: TrainConfig, frames: NuScenesFrames, tokens: list[str], classes: tuple[str, ...]):
    """epoch -> the augmentation callable of that epoch (or None). GT paste draws objects of the model's
    `classes` only (the database holds every class; it is shared by runs of either class set)."""
    if not cfg.augment and not cfg.gt_paste:
        return lambda epoch: None
    base = AugmentConfig() if cfg.augment else AugmentConfig.identity()
    plain = GlobalAugment(dataclasses.replace(base, gt_paste=False))
    if not cfg.gt_paste:
        return lambda epoch: plain
    db = gt_database_for(frames, tokens, cfg.train_split, gt_cache_root(frames.dataroot))
    paste = GTPaste(db, GTPasteConfig.for_classes(classes, paste_radar=cfg.paste_radar))
    pasting = GlobalAugment(dataclasses.replace(base, gt_paste=True), paste)
    paste_until = gt_paste_epochs(cfg.epochs) if cfg.paste_epochs is None else cfg.paste_epochs
    return lambda epoch: pasting if epoch < paste_until else plain


def save_state(path: Path, model, optimizer, epoch: int, step: int, scheduler=None,
               schedule: LrSchedule | None = None) -> None:
    # The torch random stream too (dropout in the TransHead): a resumed run draws what an uninterrupted one would.
    state = {"model": model.state_dict(), "optimizer": optimizer.state_dict(), "epoch": epoch, "step": step,
             "rng": torch.get_rng_state()}
    if schedule is not None:
        state["schedule"] = LrSchedule(schedule).value
    if scheduler is not None and schedule is LrSchedule.STEP:
        # The step schedule is restored on resume (the one-cycle one is replayed). A LambdaLR's state is
        # numbers only (its lambda is stored as None / an empty dict): weights_only loading accepts it.
        state["scheduler"] = scheduler.state_dict()
    buf = io.BytesIO()
    torch.save(state, buf)
    atomic_write_bytes(path, buf.getvalue())


def load_state(path: Path) -> dict:
    # weights_only: never unpickle arbitrary objects, even from our own run folders. torch's own message
    # for a refused file suggests weights_only=False, i.e. running the file's code: not ours to pass on.
    check_input(path, "training state", STATE_CAP)  # a regular file within its cap, before torch reads it
    try:
        state = torch.load(path, map_location="cpu", weights_only=True)
    except (pickle.UnpicklingError, RuntimeError, EOFError, ValueError, AttributeError) as e:
        raise RunFolderError(f"{path}: not a training state this code wrote (it holds objects other than tensors "
                             f"and numbers, or is damaged: {type(e).__name__}); remove it to start the run afresh") from None
    if not isinstance(state, dict) or not {"model", "optimizer", "epoch", "step"} <= state.keys():
        raise RunFolderError(f"{path}: not a training state this code wrote (needs model, optimizer, epoch, step)")
    return state


def check_run_folder(run_dir: Path, overwrite: bool) -> None:
    """Refuse a folder inside the committed zoo (publish is the only way in), a file, and a finished
    checkpoint (another run's result) that has no state to resume."""
    here, zoo = run_dir.resolve(), ZOO_DIR.resolve()
    if here == zoo or zoo in here.parents:
        raise RunFolderError(f"--out {run_dir}: inside the committed zoo ({zoo}); train into runs/ and publish the "
                             f"finished run (lirafusion.zoo.store.publish)")
    if run_dir.exists() and not run_dir.is_dir():
        raise RunFolderError(f"--out {run_dir}: is a file; name a folder")
    if overwrite or (run_dir / STATE_FILE).exists():
        return
    if folder_checkpoint(run_dir) is not None:
        raise RunFolderError(f"{run_dir}: holds a checkpoint (model.safetensors + model.json) and no {STATE_FILE} "
                             f"to resume; training would replace it. Choose another --out, or pass --overwrite")


def check_resume(run_dir: Path, detector_config: DetectorConfig) -> dict:
    """The run config of a folder about to be resumed; refused in one line when it was trained as another
    model than `detector_config` (its weights would not load), naming both and the flag that starts afresh."""
    path = run_dir / RUN_CONFIG
    if not path.is_file():
        return {}
    doc = read_json(path, "run config")
    try:
        trained = DetectorConfig.from_dict(doc["detector"])
    except (KeyError, TypeError, ValueError, LiraFusionError) as e:
        raise DataFileError(path, f"no usable detector config to resume against ({e}); pass --overwrite to start "
                                  f"afresh") from None
    if trained.to_dict() == detector_config.to_dict():
        return doc
    was, asked = variant_of(trained).describe(), variant_of(detector_config).describe()
    if was == asked:  # the same variant, other numbers (the preset changed since): name the first field
        diff = config_differences(trained, detector_config)
        more = f" and {len(diff) - 1} more" if len(diff) > 1 else ""
        was, asked = f"{was} with {diff[0].replace(' != ', ' (this run: ')}){more}", "the current numbers"
    raise RunFolderError(f"{run_dir}: trained as {was}; this run asks for {asked}. Resume it with its own flags, "
                         f"or pass --overwrite to start afresh there (or choose another --out)")


def _file_logger(run_dir: Path) -> logging.Handler:
    h = logging.FileHandler(run_dir / RUN_LOG)
    h.setLevel(logging.INFO)
    h.setFormatter(logging.Formatter("%(asctime)s %(levelname)s %(message)s"))
    root = logging.getLogger("lirafusion")
    root.addHandler(h)
    if root.getEffectiveLevel() > logging.INFO:  # the log file records every step whatever the console shows
        root.setLevel(logging.INFO)
    return h


@dataclass
class TrainData:
    """What a run trains and validates on."""

    frames: NuScenesFrames
    train_tokens: list[str]
    val_tokens: list[str]
    dataset: TrainFrames
    balanced: list[int] | None  # class-balanced sample indices (CBGS), or None for the plain order


def split_tokens(frames: NuScenesFrames, split: str, dataroot, version: str) -> list[str]:
    try:
        tokens = frames.sample_tokens(frames.split_scene_names(split)) if split else frames.sample_tokens()
    except ValueError as e:  # an unknown split name
        raise DatasetError(f"{dataroot}: {e}") from None
    if not tokens:
        raise DatasetError(f"{dataroot}: no scene of split {split!r} in {version}")
    return tokens


def sample_files(frames: NuScenesFrames, token: str) -> list[Path]:
    """The point files a frame is read from: the LiDAR keyframe and its sweeps, each radar's keyframe and
    sweeps, as many as the loader's sweep counts take (fewer at a scene's start)."""
    nusc, sample = frames.nusc, frames.nusc.get("sample", token)
    out = []
    for channel, before in ((LIDAR_CHANNEL, frames.lidar_sweeps), *((c, frames.radar_sweeps) for c in RADAR_CHANNELS)):
        if channel not in sample["data"]:
            continue
        sd = nusc.get("sample_data", sample["data"][channel])
        out.append(frames.dataroot / sd["filename"])
        for _ in range(before):
            if not sd["prev"]:
                break
            sd = nusc.get("sample_data", sd["prev"])
            out.append(frames.dataroot / sd["filename"])
    return out


def check_split_files(frames: NuScenesFrames, tokens: list[str], split: str) -> None:
    """Refuse a split whose frames miss point files, naming the first and the count: checked before the first
    epoch, so a missing validation file does not end a run after an epoch of training."""
    missing = [f for t in tokens for f in sample_files(frames, t) if not f.is_file()]
    if missing:
        raise DatasetError(f"{frames.dataroot}: {len(missing)} point file(s) of the {split!r} split are missing or "
                           f"not regular files, e.g. {missing[0]}")


def load_train_data(cfg: TrainConfig, detector_config: DetectorConfig, dataroot, version: str) -> TrainData:
    frames = NuScenesFrames.for_inputs(dataroot, version, detector_config.input)
    train_tokens = split_tokens(frames, cfg.train_split, dataroot, version)
    val_tokens = split_tokens(frames, cfg.val_split, dataroot, version) if cfg.val_split else []
    check_split_files(frames, val_tokens, cfg.val_split)  # the first validation comes after an epoch
    classes = detector_config.classes
    dataset = TrainFrames(frames, train_tokens, augmentation_schedule(cfg, frames, train_tokens, classes),
                          cfg.seed, cfg.radar_dropout)
    balanced = None
    if cfg.class_balanced:
        labels = [frames.frame(t).gt.boxes.labels for t in train_tokens]
        balanced = class_balanced_indices(labels, np.random.default_rng(cfg.seed), classes)
    return TrainData(frames, train_tokens, val_tokens, dataset, balanced)


def default_schedule(head_kind: HeadKind) -> LrSchedule:
    """The schedule a head trains with unless told otherwise: one-cycle for the CenterHead (the zoo's),
    FUTR3D's warm-up + step for the TransHead (the paper's TransHead recipe)."""
    return DEFAULT_SCHEDULE[HeadKind(head_kind)]


def resolve_schedule(cfg: TrainConfig, detector_config: DetectorConfig | None) -> TrainConfig:
    """A copy of `cfg` with `schedule`, `lr` and (step) `step` filled from the head's and preset's defaults
    (`DEFAULT_SCHEDULE`, `ONE_CYCLE_LR`, `STEP_RECIPES`); values already set are kept."""
    kind = detector_config.head_kind if detector_config is not None else HeadKind.CENTER
    schedule = LrSchedule(cfg.schedule) if cfg.schedule is not None else default_schedule(kind)
    lr, step = cfg.lr, cfg.step
    if schedule is LrSchedule.STEP:
        recipe = step_recipe(detector_config.preset if detector_config is not None else "nuscenes")
        lr = recipe.lr if lr is None else lr
        step = recipe.schedule if step is None else step
    elif lr is None:
        lr = ONE_CYCLE_LR
    return dataclasses.replace(cfg, schedule=schedule, lr=lr, step=step)


def optimisation(model, cfg: TrainConfig, total_steps: int, steps_per_epoch: int | None = None):
    """AdamW and the lr schedule: one-cycle over `total_steps`, or (step) FUTR3D's linear warm-up and
    per-epoch decay, which needs `steps_per_epoch` (default: total_steps / epochs)."""
    if cfg.schedule is None or cfg.lr is None or (cfg.schedule is LrSchedule.STEP and cfg.step is None):
        cfg = resolve_schedule(cfg, getattr(model, "config", None))
    optimizer = torch.optim.AdamW(model.parameters(), lr=cfg.lr, weight_decay=cfg.weight_decay)
    if cfg.schedule is LrSchedule.STEP:
        assert cfg.step is not None
        per_epoch = steps_per_epoch if steps_per_epoch is not None else max(1, total_steps // max(cfg.epochs, 1))
        scheduler = torch.optim.lr_scheduler.LambdaLR(optimizer, partial(cfg.step.factor, steps_per_epoch=per_epoch))
        return optimizer, scheduler
    momentum = {} if cfg.beta1 is None else {"base_momentum": cfg.beta1[0], "max_momentum": cfg.beta1[1]}
    scheduler = torch.optim.lr_scheduler.OneCycleLR(
        optimizer, max_lr=cfg.lr, total_steps=max(total_steps, 2), pct_start=cfg.pct_start,
        div_factor=cfg.div_factor, final_div_factor=cfg.final_div_factor, **momentum,
    )
    return optimizer, scheduler


def resume(state_path: Path, model, optimizer, scheduler, total_steps: int,
           schedule: LrSchedule = LrSchedule.ONE_CYCLE) -> tuple[int, int]:
    """(epoch, step) to start from: a run folder's saved state, else (0, 0).

    The step schedule is restored from the state (its lr is a function of the step alone, so the run
    continues on the curve it was on); the one-cycle schedule is replayed to the step reached, because it
    spans the whole run and a resumed run may have been given more epochs. A state written under the other
    schedule is refused.
    """
    if not state_path.exists():
        return 0, 0
    state = load_state(state_path)
    saved = state.get("schedule")
    if saved is not None and saved != LrSchedule(schedule).value:
        raise RunFolderError(f"{state_path}: the run was trained with the {saved} lr schedule, this one asks for "
                             f"{LrSchedule(schedule).value}; resume with --schedule {saved}, or start another --out")
    model.load_state_dict(state["model"])
    optimizer.load_state_dict(state["optimizer"])
    epoch, step = int(state["epoch"]), int(state["step"])
    if "rng" in state:  # states written before it was kept have none
        torch.set_rng_state(state["rng"])
    if schedule is LrSchedule.STEP and "scheduler" in state:
        base_lrs = list(scheduler.base_lrs)  # this run's --lr, not the one the state was trained with
        scheduler.load_state_dict(state["scheduler"])
        scheduler.base_lrs = base_lrs
        # The next step's lr from this run's schedule: a run resumed with other decay epochs (the zoo's
        # convergence study decides them late) trains its next step as a fresh run of that schedule would.
        for group, base, factor in zip(optimizer.param_groups, scheduler.base_lrs, scheduler.lr_lambdas):
            group["lr"] = base * factor(scheduler.last_epoch)
        scheduler._last_lr = [group["lr"] for group in optimizer.param_groups]
    else:
        # The schedule follows this run's config (a resumed run may have been given more epochs):
        # replay it up to the step reached instead of restoring the old one.
        with warnings.catch_warnings():  # replaying without optimizer steps is the point here
            warnings.simplefilter("ignore", UserWarning)
            for _ in range(min(step, total_steps)):
                scheduler.step()
    log.info("resumed from %s at epoch %d, step %d", state_path, epoch, step)
    return epoch, step


# glibc's mallopt parameters (malloc.h).
M_TRIM_THRESHOLD, M_MMAP_THRESHOLD = -1, -3
RETAINED_ALLOCATION_LIMIT = 1 << 30  # bytes: larger blocks still get their own mmap


def retain_freed_memory() -> bool:
    """Keep freed memory in the process for reuse instead of unmapping it (glibc only; True if applied).

    glibc gives every allocation above its mmap threshold (at most 32 MiB by default) its own mmap and
    unmaps it on free, so each large tensor of a training step -- the grouped head's hidden maps are
    (B, 36 x 16, 64, 64) fp32 = 38 MB in `lite`, 151 MB per frame in `nuscenes` -- is page-faulted in
    afresh: measured here (2 threads, shared machine), allocating and filling a 151 MB tensor took
    240-310 ms against 37 ms with the threshold raised, a training-mode BatchNorm of it 340-400 ms
    against 215 ms, and the lite head's forward + loss + backward 1.8 s against 1.3 s (median of 3
    interleaved runs). Process-wide: training calls it once; peak RSS is what the step needs anyway.
    """
    try:
        mallopt = ctypes.CDLL("libc.so.6").mallopt
    except (OSError, AttributeError):
        return False
    mallopt.argtypes = [ctypes.c_int, ctypes.c_int]
    ok = mallopt(M_MMAP_THRESHOLD, RETAINED_ALLOCATION_LIMIT) == 1
    ok = ok and mallopt(M_TRIM_THRESHOLD, 2**31 - 1) == 1
    if not ok:
        log.info("mallopt refused the allocation thresholds; large tensors stay mmap-backed")
    return ok


StageTimer = Callable[[str], contextlib.AbstractContextManager]


def _untimed(stage: str) -> contextlib.AbstractContextManager:
    return contextlib.nullcontext()


def train_step(ddp, model, batch: Batch, optimizer, scheduler, cfg: TrainConfig, device, step: int,
               timer: StageTimer = _untimed) -> tuple[dict[str, torch.Tensor], torch.Tensor]:
    """One optimizer step on a batch -> (losses, gradient norm before clipping). `ddp` runs the forward
    (the DDP wrapper, or the model itself), `model` owns the parameters. `timer(stage)` wraps the
    step's parts (to_device, forward, backward, clip, optimizer) for benchmarks/bench_train.py."""
    with timer("to_device"):
        batch = batch.to(device)
    with timer("forward"), torch.autocast(device.type, dtype=torch.bfloat16, enabled=cfg.bf16):
        losses = ddp(batch)
    loss = losses["total"]
    if not torch.isfinite(loss):
        raise FloatingPointError(f"loss is {loss.item()} at step {step}: {({k: float(v.detach()) for k, v in losses.items()})}")
    with timer("backward"):
        optimizer.zero_grad(set_to_none=True)
        loss.backward()
    with timer("clip"):
        grad_norm = torch.nn.utils.clip_grad_norm_(model.parameters(), cfg.grad_clip)
    with timer("optimizer"):
        optimizer.step()
        scheduler.step()
    return losses, grad_norm


def train_epoch(ddp, model, loader, optimizer, scheduler, cfg: TrainConfig, device, info: DistInfo, epoch: int,
                step: int, total_steps: int) -> int:
    """One epoch of optimizer steps (stopping at `total_steps`); returns the step reached."""
    model.train()
    bar = tqdm(loader, desc=f"epoch {epoch + 1}/{cfg.epochs}", disable=not info.is_main, leave=False)
    for batch in bar:
        losses, grad_norm = train_step(ddp, model, batch, optimizer, scheduler, cfg, device, step)
        step += 1
        if info.is_main and step % cfg.log_every == 0:
            parts = " ".join(f"{k}={v.item():.4f}" for k, v in losses.items())
            log.info("step %d epoch %d lr %.3g grad_norm %.3f %s", step, epoch + 1,
                     scheduler.get_last_lr()[0], float(grad_norm), parts)
            bar.set_postfix(loss=f"{losses['total'].item():.3f}")
        if step >= total_steps:
            break
    return step


def train(
    cfg: TrainConfig,
    detector_config: DetectorConfig,
    dataroot: str | Path,
    version: str,
    run_dir: str | Path,
    overwrite: bool = False,
) -> ValidationResult | None:
    """Train (or resume) a detector; returns the last validation result (None without a validation split).

    Refused before any work: an `run_dir` inside the committed zoo, a folder holding a checkpoint but no
    resumable state (unless `overwrite`), and a resume of a folder trained as another model. `overwrite`
    starts afresh in a folder that holds a run. A fresh run with `cfg.init_from` starts from that run's or
    checkpoint's weights (`lirafusion.warm_start`). A start that fails before the first step removes the
    run folder it created.
    """
    run_dir = Path(run_dir)
    detector_config.check_fusion_head()  # before any data is read or a GT database built
    cfg = resolve_schedule(cfg, detector_config)
    check_run_folder(run_dir, overwrite)
    state_path = run_dir / STATE_FILE
    resuming = state_path.exists() and not overwrite
    previous = check_resume(run_dir, detector_config) if resuming else {}
    if cfg.init_from is not None and not resuming:
        if not Path(cfg.init_from).exists():
            raise RunFolderError(f"--init-from {cfg.init_from}: no such run folder or checkpoint")
        check_source(cfg.init_from, detector_config)  # its preset, from its config: before any work
    info = init_distributed()
    device = device_for(info)
    created = not run_dir.exists()
    started = False
    run_dir.mkdir(parents=True, exist_ok=True)
    handler = _file_logger(run_dir) if info.is_main else None
    retain_freed_memory()
    torch.manual_seed(cfg.seed)
    try:
        data = load_train_data(cfg, detector_config, dataroot, version)
        model = build_detector(detector_config).to(device)
        # A resumed run's weights come from its state; its warm start is the one its first start recorded.
        warm: dict | None = previous.get("init_from")
        if cfg.init_from is not None and not resuming:
            start: WarmStart = warm_start(model, detector_config, cfg.init_from)
            warm = start.to_json()
        elif cfg.init_from is not None and info.is_main:
            log.info("resuming %s: --init-from %s is not applied (the state holds the weights)", run_dir, cfg.init_from)
        first = epoch_order(len(data.dataset), 0, cfg.seed, info, data.balanced, cfg.epoch_frames)
        steps_per_epoch = len(first) // cfg.batch_size
        if steps_per_epoch == 0:
            raise ValueError(f"{len(data.train_tokens)} training frames over {info.world_size} processes give no "
                             f"full batch of {cfg.batch_size}")
        total_steps = steps_per_epoch * cfg.epochs
        if cfg.max_steps is not None:
            total_steps = min(total_steps, cfg.max_steps)
        optimizer, scheduler = optimisation(model, cfg, total_steps, steps_per_epoch)
        if cfg.schedule is LrSchedule.STEP and info.is_main:
            assert cfg.step is not None
            # A decay at the run's length is none (FUTR3D-LO's step=[38] of 38 epochs); past it, a mistake.
            late = [e for e in cfg.step.decay_epochs if e > cfg.epochs]
            if late:
                log.warning("step schedule: decay epochs %s are not reached in %d epochs (lr never drops there)",
                            late, cfg.epochs)
        if resuming:
            start_epoch, step = resume(state_path, model, optimizer, scheduler, total_steps, cfg.schedule)
        else:
            start_epoch, step = 0, 0
            if info.is_main:  # --overwrite: the folder's old run goes now that this one can start
                state_path.unlink(missing_ok=True)
                (run_dir / HISTORY_FILE).unlink(missing_ok=True)
        ddp = model
        if info.world_size > 1:
            ddp = torch.nn.parallel.DistributedDataParallel(model, device_ids=[info.local_rank] if device.type == "cuda" else None)
        if info.is_main:
            atomic_write_json(run_dir / RUN_CONFIG,
                {"train": asdict(cfg), "detector": detector_config.to_dict(), "dataroot": str(dataroot),
                 "version": version, "world_size": info.world_size, "device": str(device),
                 "train_frames": len(data.train_tokens), "val_frames": len(data.val_tokens), "init_from": warm},
                indent=2)
            log.info("training %s/%s/%s on %d frames (%d val), %d steps of %d x %d, %s schedule (lr %.3g), device %s, "
                     "%d torch threads", detector_config.preset, detector_config.fusion.mode.value,
                     detector_config.head_kind.value, len(data.train_tokens), len(data.val_tokens), total_steps,
                     cfg.batch_size, info.world_size, cfg.schedule.value, cfg.lr, device_name(device),
                     torch.get_num_threads())
        history_path = run_dir / HISTORY_FILE
        history = read_history(history_path) if history_path.exists() else []

        def due(epoch: int) -> bool:  # whether the epoch that ends at `epoch` (1-based) and `step` validates
            return bool(data.val_tokens) and (epoch % cfg.val_every == 0 or epoch == cfg.epochs or step >= total_steps)

        def validate_epoch(epoch: int) -> None:
            result = validate(model, data.frames, data.val_tokens, detector_config).at(epoch, step)
            history.append(result)
            write_history(history_path, history)
            log.info("validation epoch %d: mAP %.4f NDS %.4f", epoch, result.mean_ap, result.nd_score)

        # The state is saved before validating: a run killed during a validation redoes it on resume.
        if info.is_main and start_epoch > 0 and due(start_epoch) and not any(h.epoch == start_epoch for h in history):
            log.info("epoch %d was not validated (interrupted): validating it now", start_epoch)
            validate_epoch(start_epoch)
        collate_fn = partial(collate, inputs=detector_config.input)
        started = True
        for epoch in range(start_epoch, cfg.epochs):
            if step >= total_steps:
                break
            data.dataset.epoch = epoch
            order = epoch_order(len(data.dataset), epoch, cfg.seed, info, data.balanced, cfg.epoch_frames)
            loader = DataLoader(torch.utils.data.Subset(data.dataset, order), batch_size=cfg.batch_size, shuffle=False,
                                num_workers=cfg.workers, collate_fn=collate_fn, drop_last=True,
                                persistent_workers=False)
            t0 = time.perf_counter()
            step = train_epoch(ddp, model, loader, optimizer, scheduler, cfg, device, info, epoch, step, total_steps)
            if info.is_main:
                log.info("epoch %d done in %.1f s", epoch + 1, time.perf_counter() - t0)
                # Resumable per epoch: a killed run repeats at most the epoch it was in.
                save_state(state_path, model, optimizer, epoch + 1, step, scheduler, cfg.schedule)
                if due(epoch + 1):
                    validate_epoch(epoch + 1)
            if info.world_size > 1:
                dist.barrier()
        final = history[-1] if history else None
        if info.is_main:
            save_checkpoint(run_dir / FOLDER_STEM, model, detector_config,
                            {"train": asdict(cfg), "steps": step, "val": final.to_json() if final else {},
                             "dataroot": str(dataroot), "version": version, "world_size": info.world_size,
                             "device": str(device), "init_from": warm})
        return final
    finally:
        if handler is not None:
            logging.getLogger("lirafusion").removeHandler(handler)
            handler.close()
        if created and not started and info.is_main:  # a failed start leaves nothing behind
            shutil.rmtree(run_dir, ignore_errors=True)


def validate(model, frames: NuScenesFrames, tokens: list[str], config: DetectorConfig,
             batch_size: int = EVAL_BATCH_SIZE) -> ValidationResult:
    """Validation metrics of a model over `tokens`, scored over the classes it predicts (`config.classes`);
    `main.py eval --checkpoint` recomputes them the same way."""
    val_frames, preds = predict(model, frames, tokens, config.input, batch_size)
    m = evaluate(val_frames, preds, DetectionConfig.for_classes(config.classes)).to_dict()
    # The thread count is part of the result: GEMM sums (and so the last digits) depend on it.
    return ValidationResult(m["mean_ap"], m["nd_score"], m, torch.get_num_threads())
