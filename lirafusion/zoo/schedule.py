"""How the zoo's variants are trained: the zoo's step schedule, the budgeted protocol (an lo pretrain per seed,
every variant fine-tuned from it; its pilot lines), the `main.py train` / publish commands of each variant and
seed (docs/design.md §1 "Zoo schedule", "Budgeted protocol"), and every variant's recipe beside the official
config it is measured against (docs/design.md §1 "Recipes").
"""

from __future__ import annotations

import re
from dataclasses import dataclass
from enum import Enum

from lirafusion.config import (
    CODE_WEIGHTS,
    DetectorConfig,
    FusionMode,
    HeadKind,
    LrSchedule,
    Preset,
    StepSchedule,
    TrainConfig,
)
from lirafusion.data.augment import gt_paste_epochs
from lirafusion.zoo.store import SEED_PREFIX, ZOO_DIR, ZOO_PRESET, seed_folder
from lirafusion.zoo.variants import CENTER, TRANS, KNOWN_VARIANTS, Variant, variant_of

# The zoo's schedule (docs/design.md §1 "Zoo schedule" and "Budgeted protocol"). Every run: AdamW on the step
# schedule, a short warm-up, then a constant lr with GT paste, then FINAL_EPOCHS at lr / 10 without paste
# (the paper's 40-epoch shape: decay and paste fade-out at the end). The runs' lengths are the budgeted
# protocol's (PRETRAIN_EPOCHS, FINETUNE_EPOCHS below); the convergence study that came before it (lo and
# full_cs at a constant lr, epoch by epoch) left its curves and logs in CONVERGENCE_DIR.
CONVERGENCE_DIR = ZOO_DIR.parent / "convergence"
QUEUE_FILE = ZOO_DIR.parent / "zoo_queue.txt"  # the run list `main.py queue` trains (lirafusion/zoo/queue.py)
FINAL_EPOCHS = 1


@dataclass(frozen=True)
class HeadRate:
    """A head's lr and warm-up steps in the zoo's step schedule."""

    lr: float
    warmup_iters: int

    def flags(self) -> str:
        return f"--lr {self.lr} --warmup-iters {self.warmup_iters}"


# The lr and warm-up of each head: the CenterHead trains at half the one-cycle peak the first zoo used
# (1e-3 was its peak for 40 % of a run; held constant for many epochs at batch 4, half of it); the
# TransHead at the paper's 2e-4. 200 warm-up steps (of 280 an epoch) from lr / 3.
HEAD_RATE = {CENTER: HeadRate(0.0005, 200), TRANS: HeadRate(0.0002, 200)}
HEAD_LR = {head: rate.flags() for head, rate in HEAD_RATE.items()}


def zoo_schedule(head: HeadKind, body_epochs: int, seed: int = 0) -> str:
    """The `main.py train` flags of a zoo run of `head` and `seed`: `body_epochs` at the constant lr, then
    FINAL_EPOCHS decayed. Validated after the last epoch only: a validation costs 15-25 % of an epoch here."""
    total = body_epochs + FINAL_EPOCHS
    return (f"--schedule step {HEAD_LR[head]} --epochs {total} --decay-epochs {body_epochs} "
            f"--paste-epochs {body_epochs} --val-every {total} --seed {seed}")


def run_name(variant: Variant, seed: int = 0) -> str:
    """A zoo run's folder under runs/: the variant's name, with `-seed<k>` for another seed than 0."""
    return variant.name if seed == 0 else f"{variant.name}-{SEED_PREFIX}{seed}"


def train_command(variant: Variant, preset: str = "lite", seed: int = 0, body_epochs: int | None = None) -> str:
    """The command that trains a variant at a seed (on the bench data, made on first use) into runs/.

    The budgeted protocol's fine-tune of the variant and seed (`ProtocolRun.command`), at the zoo's preset
    started from its source's committed checkpoint (`assets/zoo/lo-pretrain[/seed<k>]`, trans_lo's for
    FUTR3D-LR), as a fresh clone has it; with `body_epochs`, the convergence study's schedule of that length
    from scratch; at a paper preset, the official config's (`main.py train`'s default there: no schedule
    flags)."""
    if preset in {p.value for p in PAPER_PRESETS}:
        return variant_command(variant, preset, f"--seed {seed}", run_name(variant, seed))
    if body_epochs is not None:
        return variant_command(variant, preset, zoo_schedule(variant.head, body_epochs, seed), run_name(variant, seed))
    run = protocol_run(variant, seed, Stage.FINETUNE)
    command = run.command(preset)
    # The zoo's preset starts from the committed source (a fresh clone has no runs/); others from runs/.
    return set_init_from(command, committed_run_folder(run.source)) if preset == ZOO_PRESET else command


def variant_command(variant: Variant, preset: str, schedule: str, out_name: str) -> str:
    """`main.py train` of a variant (head, fusion, gate, classes, its own flags) with `schedule`'s flags,
    into runs/<out_name>."""
    head = f" --head {variant.head.value}" if variant.head is not CENTER else ""
    classes = " --seven-classes" if variant.seven_classes else ""
    extra = f" {variant.train_args}" if variant.train_args else ""
    return (f"python main.py train --preset {preset}{head} --fusion {variant.fusion.value} --gate {variant.gate.value}"
            f"{classes} {schedule}{extra} --out runs/{out_name}")


def publish_command(variant: Variant, seed: int = 0) -> str:
    """The command that copies the finished run of `train_command` into the zoo."""
    return (f"python -c \"from lirafusion.zoo.store import publish; publish('runs/{run_name(variant, seed)}', "
            f"'{variant.name}', seed={seed})\"")


def zoo_train_config(head: HeadKind = CENTER, body_epochs: int = 1, seed: int = 0) -> TrainConfig:
    """The TrainConfig `main.py train` makes of `zoo_schedule(head, body_epochs, seed)` at `lite`
    (tests/test_recipes.py parses the flags and compares)."""
    rate, total = HEAD_RATE[head], body_epochs + FINAL_EPOCHS
    return TrainConfig(epochs=total, lr=rate.lr, schedule=LrSchedule.STEP,
                       step=StepSchedule(rate.warmup_iters, 1.0 / 3.0, (body_epochs,)), paste_epochs=body_epochs,
                       val_every=total, seed=seed)


# ----- recipes: what each variant trains with, beside the official config it is measured against -----


class OfficialConfig(str, Enum):
    """The training configs of the official LiRaFusion repository (`plugin/lirafusion/configs/`)."""

    CENTERPOINT_7 = "lidar_only/centerpoint_7.py"  # CenterPoint-7, the paper's only CenterHead config
    FUTR3D_LO = "lidar_only/futr3d-lo.py"  # FUTR3D-LO
    LIRAFUSION = "lidar_radar/lidar_radar_lirafusion_futr3d.py"  # LiRaFusion (full, channel-specific, TransHead)


# AdamW's default beta1: what a step-schedule run holds throughout (no config sets a momentum there), and what
# CenterPoint-7's cyclic momentum starts and ends at. torch's OneCycleLR cycles it 0.95 -> 0.85 -> 0.95 unless told.
ADAMW_BETA1 = 0.9
TORCH_ONE_CYCLE_BETA1 = (0.85, 0.95)
# CenterPoint-7's momentum_config: cyclic, target_ratio (0.8947368421052632, 1) of AdamW's 0.9 (0.9 -> 0.805 -> 0.9).
CENTERPOINT_7_BETA1 = (ADAMW_BETA1 * 0.8947368421052632, ADAMW_BETA1)


@dataclass(frozen=True)
class Recipe:
    """How a model is trained, item by item, in the terms the official configs state it."""

    schedule: LrSchedule
    epochs: int
    lr: float  # one-cycle: the peak; step: the base lr after warm-up
    lr_start_div: float | None  # one-cycle: the run starts at lr / this ...
    lr_end_div: float | None  # ... and ends at that start / this
    up_fraction: float | None  # one-cycle: the share of the run the lr rises
    beta1: tuple[float, float]  # AdamW beta1 at the lr peak and at the ends (step: constant)
    warmup_iters: int | None  # step: linear warm-up from lr x warmup_ratio
    warmup_ratio: float | None
    decay_epochs: tuple[int, ...] | None  # step: lr x 0.1 from these 0-based epochs on (mmcv's `step`)
    paste_off_epochs: int  # GT paste switched off for the last N epochs (the fade; all epochs: no paste)
    paste_radar: bool  # pasted objects bring their radar returns (False for a model without radar)
    class_balanced: bool  # CBGS
    max_points_per_voxel: int
    cross_attention: str | None  # the TransHead's LiDAR cross-attention (None: a CenterHead)
    velocity_weight: float  # the box code's vx / vy weight (CODE_WEIGHTS: 0.2 in every official config)
    batch_per_process: int
    weight_decay: float
    grad_clip: float
    epoch_frames: int | None = None  # samples an epoch draws from its (CBGS: resampled) order; None: all
    direction_classifier: bool = False  # a CenterHead's 2-bin direction classifier (no official config has one)
    feature_scale: tuple[float, ...] = (1.0, 1.0, 1.0, 1.0, 1.0)  # the voxel features' scale (official: raw)

    def items(self) -> tuple[tuple[str, str], ...]:
        """(item, value) in the order `--print-recipe` and the design table show them; n/a items left out."""
        one = self.schedule is LrSchedule.ONE_CYCLE
        rows = [("schedule", self.schedule.value), ("epochs", str(self.epochs)),
                ("lr", f"{self.lr:g} peak" if one else f"{self.lr:g}")]
        if one:
            rows += [("lr start / end", f"peak/{self.lr_start_div:g} -> start/{self.lr_end_div:g}"),
                     ("lr rise", f"{self.up_fraction:g} of the run")]
        else:
            rows += [("warm-up", f"{self.warmup_iters} iterations from lr x {self.warmup_ratio:.3g}"),
                     ("decay epochs", _epochs(self.decay_epochs))]
        b = self.beta1
        rows += [("beta1", f"{b[1]:.4g} -> {b[0]:.4g} -> {b[1]:.4g}" if b[0] != b[1] else f"{b[0]:g}"),
                 ("GT paste", "off" if self.paste_off_epochs >= self.epochs else
                  "every epoch" if self.paste_off_epochs == 0 else f"off for the last {self.paste_off_epochs}"),
                 ("paste radar", "yes" if self.paste_radar else "no"),
                 ("CBGS", "yes" if self.class_balanced else "no"),
                 *((("samples per epoch", str(self.epoch_frames)),) if self.epoch_frames is not None else ()),
                 ("points per voxel", str(self.max_points_per_voxel))]
        if self.cross_attention is not None:
            rows.append(("cross-attention", self.cross_attention))
        rows.append(("velocity weight", f"{self.velocity_weight:g}"))
        if self.direction_classifier:
            rows.append(("direction classifier", "yes"))
        if any(s != 1.0 for s in self.feature_scale):
            rows.append(("LiDAR feature scale", " ".join(f"{s:g}" for s in self.feature_scale)))
        rows += [("batch per process", str(self.batch_per_process)), ("weight decay", f"{self.weight_decay:g}"),
                 ("grad clip", f"{self.grad_clip:g}")]
        return tuple(rows)


def _epochs(epochs: tuple[int, ...] | None) -> str:
    return "[" + ", ".join(map(str, epochs or ())) + "]"


def _step_recipe(epochs: int, decay: tuple[int, ...], paste_off: int, points: int, batch: int) -> Recipe:
    # The FUTR3D / LiRaFusion TransHead configs: AdamW 2e-4, wd 0.01, clip 35, mmcv `step` with 500 linear
    # warm-up iterations from lr / 3, CBGS, FadeOjectSampleHook(num_last_epochs), FUTR3DCrossAtten num_points=1.
    return Recipe(LrSchedule.STEP, epochs, 2e-4, None, None, None, (ADAMW_BETA1, ADAMW_BETA1), 500, 1.0 / 3.0, decay,
                  paste_off, False, True, points, "reference_point", CODE_WEIGHTS[8], batch, 0.01, 35.0)


# The numbers of each official config, as its file states them (docs/design.md §1 "Recipes"). Their GT paste
# (`ObjectSample`) is LiDAR points only.
OFFICIAL_RECIPES: dict[OfficialConfig, Recipe] = {
    # lr=1e-4 with the cyclic policy's target_ratio (10, 1e-4): 1e-4 -> 1e-3 over 40 % -> 1e-8; 20 epochs;
    # no fade hook (paste every epoch); CBGSDataset; max_num_points 10; 4 samples per GPU.
    OfficialConfig.CENTERPOINT_7: Recipe(LrSchedule.ONE_CYCLE, 20, 1e-3, 10.0, 1e4, 0.4, CENTERPOINT_7_BETA1, None,
                                         None, None, 0, False, True, 10, None, CODE_WEIGHTS[8], 4, 0.01, 35.0),
    # 38 epochs, step=[38] (the lr never drops inside the run), fade the last 2, max_num_points 10, 2 per GPU.
    OfficialConfig.FUTR3D_LO: _step_recipe(38, (38,), 2, 10, 2),
    # 40 epochs, step=[37] (the last 3 at lr / 10), fade the last 7, max_num_points 15, 8 per GPU.
    OfficialConfig.LIRAFUSION: _step_recipe(40, (37,), 7, 15, 8),
}

# The paper's setting of each head: the CenterHead's config is at nuscenes_center, the TransHead's at nuscenes.
PAPER_PRESET = {CENTER: Preset.NUSCENES_CENTER, TRANS: Preset.NUSCENES}
PAPER_PRESETS = frozenset(PAPER_PRESET.values())


def official_config(config: DetectorConfig) -> OfficialConfig:
    """The official config a model is measured against: its own where the repository has one (CenterPoint-7,
    FUTR3D-LO, LiRaFusion full_cs), else the nearest of the same head: every CenterHead model CenterPoint-7's
    (the only CenterHead config published), every TransHead model with radar LiRaFusion's."""
    if config.head_kind is CENTER:
        return OfficialConfig.CENTERPOINT_7
    return OfficialConfig.FUTR3D_LO if config.fusion.mode is FusionMode.LO else OfficialConfig.LIRAFUSION


# The model each official config trains, at its paper preset: the zoo identity (`variant_of`) it must have.
OWN_VARIANT = {OfficialConfig.CENTERPOINT_7: ("centerpoint_7", Preset.NUSCENES_CENTER),
               OfficialConfig.FUTR3D_LO: ("trans_lo", Preset.NUSCENES),
               OfficialConfig.LIRAFUSION: ("trans_full_cs", Preset.NUSCENES)}


def is_own_config(config: DetectorConfig) -> bool:
    """Whether `official_config(config)` is this very model's config rather than the nearest one."""
    name, paper_preset = OWN_VARIANT[official_config(config)]
    own = next(v for v in KNOWN_VARIANTS if v.name == name)
    return variant_of(config) == variant_of(own.config(paper_preset.value))


def official_train_fields(config: DetectorConfig) -> dict:
    """The TrainConfig fields that make a run follow its official config's schedule (`main.py train` at the
    paper presets starts from these; flags override them)."""
    r = OFFICIAL_RECIPES[official_config(config)]
    fields = {"schedule": r.schedule, "epochs": r.epochs, "lr": r.lr, "class_balanced": r.class_balanced,
              "paste_epochs": r.epochs - r.paste_off_epochs, "weight_decay": r.weight_decay, "grad_clip": r.grad_clip}
    if r.schedule is LrSchedule.ONE_CYCLE:
        fields.update(div_factor=r.lr_start_div, final_div_factor=r.lr_end_div, pct_start=r.up_fraction, beta1=r.beta1)
    else:
        fields["step"] = StepSchedule(r.warmup_iters, r.warmup_ratio, r.decay_epochs)
    return fields


def recipe_of(cfg: TrainConfig, config: DetectorConfig) -> Recipe:
    """The recipe a run trains with: `cfg` resolved (`lirafusion.train.resolve_schedule`) and its detector."""
    if cfg.schedule is None or cfg.lr is None or (cfg.schedule is LrSchedule.STEP and cfg.step is None):
        raise ValueError("recipe_of needs a resolved TrainConfig (lirafusion.train.resolve_schedule)")
    one = cfg.schedule is LrSchedule.ONE_CYCLE
    if not cfg.gt_paste:
        paste_off = cfg.epochs
    else:
        until = gt_paste_epochs(cfg.epochs) if cfg.paste_epochs is None else min(cfg.paste_epochs, cfg.epochs)
        paste_off = cfg.epochs - until
    beta1 = (cfg.beta1 or TORCH_ONE_CYCLE_BETA1) if one else (ADAMW_BETA1, ADAMW_BETA1)
    step = cfg.step
    attention = config.trans_head.cross_attention.value if config.trans_head is not None else None
    return Recipe(cfg.schedule, cfg.epochs, cfg.lr, cfg.div_factor if one else None,
                  cfg.final_div_factor if one else None, cfg.pct_start if one else None, tuple(beta1),
                  None if one else step.warmup_iters, None if one else step.warmup_ratio,
                  None if one else tuple(step.decay_epochs), paste_off,
                  cfg.paste_radar and config.fusion.mode.uses_radar and paste_off < cfg.epochs,
                  cfg.class_balanced, config.lidar.voxel.max_points_per_voxel, attention, config.velocity_weight,
                  cfg.batch_size, cfg.weight_decay, cfg.grad_clip, cfg.epoch_frames,
                  config.head is not None and config.head.direction_classifier, config.lidar.feature_scale)


@dataclass(frozen=True)
class Departure:
    """One item where a run's recipe is not its official config's, and why."""

    item: str
    official: str
    ours: str
    reason: str

    def line(self) -> str:
        return f"{self.item}: {self.ours} (official {self.official}): {self.reason}"


# Why a run at a paper preset departs from its official config where no flag asked for it.
PAPER_REASONS = {
    "batch per process": "one process per machine here (torchrun scales it); the official batch is per GPU",
    "paste radar": "a pasted object keeps its radar returns, so the fused input stays consistent "
                   "(docs/design.md §1 'Training recipe and augmentation'; --paste-lidar-only for the official)",
    "points per voxel": "the nuscenes preset is the TransHead setting's grid; the CenterHead's official one is "
                        "nuscenes_center",
    "cross-attention": "the preset's TransHead attention (docs/design.md §1 'Neck and heads')",
}
# Items whose reason holds at every preset.
ANY_PRESET_REASONS = ("batch per process", "paste radar")
# Why a run at lite / tiny departs: the preset is not the paper's.
LITE_REASON = ("the lite preset trains on a 2-core budget, not the paper's (docs/design.md §1 'Zoo schedule and "
               "the convergence study', §2)")
TINY_REASON = "the tiny preset exists for tests"


def departures(ours: Recipe, official: Recipe, preset_name: str,
               flag_reasons: dict[str, str] | None = None) -> list[Departure]:
    """Every item where `ours` differs from `official`, with its reason: a flag that asked for it
    (`flag_reasons`: item -> reason), else the preset's."""
    flag_reasons = flag_reasons or {}
    theirs = dict(official.items())
    out = []
    for item, value in ours.items():
        if theirs.get(item, "n/a") == value:
            continue
        if item in flag_reasons:
            reason = flag_reasons[item]
        elif item in ANY_PRESET_REASONS or preset_name in {p.value for p in PAPER_PRESETS}:
            reason = PAPER_REASONS.get(item, "differs from the official config")
        else:
            reason = TINY_REASON if preset_name == Preset.TINY.value else LITE_REASON
        out.append(Departure(item, theirs.get(item, "n/a"), value, reason))
    return out


def recipe_report(cfg: TrainConfig, config: DetectorConfig, flag_reasons: dict[str, str] | None = None) -> list[str]:
    """What `main.py train --print-recipe` prints: the run's recipe beside its official config's, then each
    departure with its reason."""
    official = official_config(config)
    ours, theirs = recipe_of(cfg, config), OFFICIAL_RECIPES[official]
    which = "its own" if is_own_config(config) else "the nearest"
    lines = [f"recipe of a {config.preset} {config.head_kind.value} {config.fusion.mode.value} model "
             f"({len(config.classes)} classes); official config: {official.value} ({which})",
             f"  {'item':<18} {'this run':<34} official"]
    theirs_items = dict(theirs.items())
    lines += [f"  {item:<18} {value:<34} {theirs_items.get(item, 'n/a')}" for item, value in ours.items()]
    found = departures(ours, theirs, config.preset, flag_reasons)
    lines.append(f"departures from the official config: {len(found) or 'none'}")
    lines += [f"  {d.line()}" for d in found]
    return lines


def paper_train_config(config: DetectorConfig) -> TrainConfig:
    """What `main.py train` at a paper preset trains a model with when no flag says otherwise."""
    return TrainConfig(**official_train_fields(config))


def _paper_departures(variant: Variant) -> list[Departure]:
    config = variant.config(PAPER_PRESET[variant.head].value)
    cfg = paper_train_config(config)  # complete: schedule, lr and (step) the step schedule are the official's
    return departures(recipe_of(cfg, config), OFFICIAL_RECIPES[official_config(config)], config.preset)


def _lite_zoo_summary(variant: Variant) -> str:
    """The lite zoo's recipe of a variant (`zoo_schedule` with the convergence study's length N)."""
    config, rate = variant.config(ZOO_PRESET), HEAD_RATE[variant.head]
    parts = [f"step, lr {rate.lr:g}, warm-up {rate.warmup_iters} from lr/3", f"N + {FINAL_EPOCHS} epochs, decay [N]",
             f"paste off the last {FINAL_EPOCHS}" + (" (with radar)" if config.fusion.mode.uses_radar else ""),
             "no CBGS", f"batch {TrainConfig.batch_size}", f"{config.lidar.voxel.max_points_per_voxel} points per voxel"]
    if config.trans_head is not None:
        parts.append(f"{config.trans_head.cross_attention.value} attention")
    if variant.train_args:
        parts.append(variant.train_args)
    return ", ".join(parts)


def official_table() -> list[str]:
    """docs/design.md §1 "Recipes": the official configs' numbers, item by item."""
    configs = list(OfficialConfig)
    rows = [dict(OFFICIAL_RECIPES[c].items()) for c in configs]
    step = dict(OFFICIAL_RECIPES[OfficialConfig.LIRAFUSION].items())
    one = [item for item in rows[0] if item not in step]  # the one-cycle's own items go after its lr
    items = list(step)
    items[items.index("lr") + 1:items.index("lr") + 1] = one
    lines = ["| item | " + " | ".join(f"`{c.value.split('/')[-1]}`" for c in configs) + " |",
             "| --- |" + " --- |" * len(configs)]
    lines += [f"| {item} | " + " | ".join(r.get(item, "n/a") for r in rows) + " |" for item in items]
    return lines


def recipe_table() -> list[str]:
    """docs/design.md §1 "Recipes": every variant's official config, what a run at its paper preset departs
    from it by (no flags), and the lite zoo's recipe (tests/test_recipes.py keeps the doc equal to this)."""
    lines = ["| variant | official config | ours at the paper preset (departures) | ours in the lite zoo |",
             "| --- | --- | --- | --- |"]
    for v in KNOWN_VARIANTS:
        config = v.config(PAPER_PRESET[v.head].value)
        official = f"`{official_config(config).value.split('/')[-1]}`" + ("" if is_own_config(config) else " (nearest)")
        paper = "; ".join(f"{d.item} {d.ours}" for d in _paper_departures(v)) or "none"
        lines.append(f"| {v.name} | {official} | {PAPER_PRESET[v.head].value}: {paper} | {_lite_zoo_summary(v)} |")
    return lines


# ----- the budgeted protocol: LiDAR first, then fine-tune (docs/design.md §1 "Budgeted protocol") -----
# lo is pretrained per seed for a fixed budget ending annealed; every other variant starts from its seed's
# lo state (`train --init-from`, lirafusion/warm_start.py) and trains FINETUNE_EPOCHS, ending annealed; lo
# itself is continued for the same FINETUNE_EPOCHS from the same state (the control), so every variant of a
# table has the same steps, data order and seed. FUTR3D-LR starts from trans_lo's fine-tuned run.
#
# The pilot (PILOT_RUNS, docs/design.md §1 "Budgeted protocol") settles both, with the annealing's form: the
# zoo schedule's decayed last epoch. Change them only with the pilot's numbers, written beside them.
# 12: lean64's run for the core-minutes of the first zoo's lite's 8 epochs (1.43x cheaper an epoch side by
# side); annealed, val NDS 0.399 against 0.388, and its last, decayed epoch added +1.8 NDS (0.381 -> 0.399).
PRETRAIN_EPOCHS = 12
# 4: full_cs fine-tuned 2 / 3 / 4 epochs reached val NDS 0.409 / 0.430 / 0.450 (mAP 0.444 / 0.473 / 0.499),
# still +2 NDS an epoch at 4, and the list at K = 4 fits the 20 core-hours (`main.py queue --status`).
FINETUNE_EPOCHS = 4
PRETRAIN_NAME = "lo-pretrain"


class Stage(str, Enum):
    PRETRAIN = "pretrain"  # lo from scratch, PRETRAIN_EPOCHS
    FINETUNE = "finetune"  # a variant (lo included: the control) from a source run, FINETUNE_EPOCHS


@dataclass(frozen=True)
class ProtocolRun:
    """One run of the budgeted protocol: its variant, seed and stage, and the run it starts from."""

    variant: Variant
    seed: int
    stage: Stage
    source: "ProtocolRun | None" = None  # FINETUNE: the run whose weights it starts from

    @property
    def name(self) -> str:
        """Its folder under runs/: `lo-pretrain[-seed<k>]`, or the variant's zoo run name."""
        if self.stage is Stage.PRETRAIN:
            return PRETRAIN_NAME if self.seed == 0 else f"{PRETRAIN_NAME}-{SEED_PREFIX}{self.seed}"
        return run_name(self.variant, self.seed)

    @property
    def epochs(self) -> int:
        return PRETRAIN_EPOCHS if self.stage is Stage.PRETRAIN else FINETUNE_EPOCHS

    def command(self, preset: str = ZOO_PRESET) -> str:
        """Its `main.py train`: the zoo's step schedule over its epochs, the last decayed and without paste."""
        body = self.epochs - FINAL_EPOCHS
        flags = zoo_schedule(self.variant.head, body, self.seed)
        if self.source is not None:
            flags += f" --init-from runs/{self.source.name}"
        return variant_command(self.variant, preset, flags, self.name)


# The fine-tunes' order (issue 23 §3): seed 0 of the six CenterHead variants the app toggles, the TransHead
# pair, the three baselines, seeds 1 and 2 of the six, seed 1 of the TransHead pair, then full_cs with radar
# dropout (the report's sensor-failure rows; its first-zoo checkpoint was trained on simulator v1). Seed 0's
# full_cs comes first: the K pilot's runs (PILOT_RUNS) are read against it, before the other five train with that K.
_SIX = ("lo", "early", "middle_cs", "middle_cc", "full_cs", "full_cc")
_TRANS_PAIR = ("trans_lo", "trans_full_cs")
PROTOCOL_ORDER: tuple[tuple[str, int], ...] = (
    ("full_cs", 0), *((v, 0) for v in _SIX if v != "full_cs"), *((v, 0) for v in _TRANS_PAIR), ("futr3d_lr", 0),
    ("ezfusion_lr", 0),
    ("centerpoint_7", 0), *((v, s) for s in (1, 2) for v in _SIX), *((v, 1) for v in _TRANS_PAIR),
    ("full_cs_radar_dropout", 0),
)
# FUTR3D-LR reads radar through the TransHead's queries: it starts from trans_lo (issue 23 §2), not from lo.
FINETUNE_SOURCE = {"futr3d_lr": "trans_lo"}


def protocol_runs(order: tuple[tuple[str, int], ...] = PROTOCOL_ORDER) -> list[ProtocolRun]:
    """Every run of the protocol in training order: each seed's lo pretrain just before its first fine-tune,
    every fine-tune after the run it starts from."""
    by_name = {v.name: v for v in KNOWN_VARIANTS}
    runs: list[ProtocolRun] = []
    done: dict[tuple[str, int], ProtocolRun] = {}
    for name, seed in order:
        source_name = FINETUNE_SOURCE.get(name)
        if source_name is None:
            source = done.get((PRETRAIN_NAME, seed))
            if source is None:
                source = done[(PRETRAIN_NAME, seed)] = ProtocolRun(by_name["lo"], seed, Stage.PRETRAIN)
                runs.append(source)
        else:
            if (source_name, seed) not in done:
                raise ValueError(f"protocol order: {name} seed {seed} starts from {source_name} seed {seed}, "
                                 f"which must come before it")
            source = done[(source_name, seed)]
        run = done[(name, seed)] = ProtocolRun(by_name[name], seed, Stage.FINETUNE, source)
        runs.append(run)
    return runs


@dataclass(frozen=True)
class PilotLine:
    """A `pilot` line of the queue: a protocol run trained with other flags into runs/pilot/<name>."""

    name: str
    variant: str  # a variant, or `lo-pretrain`: seed `seed`'s lo pretrain
    seed: int
    flags: str
    after: str  # the protocol run (`ProtocolRun.name`) it is queued right after

    def line(self) -> str:
        return f"pilot {self.name} {self.variant} {self.seed} {self.flags}"


_SCRATCH_EPOCHS = PRETRAIN_EPOCHS + FINETUNE_EPOCHS
def protocol_run(variant: Variant, seed: int, stage: Stage) -> ProtocolRun:
    """The protocol's run of a variant, seed and stage, with its source chain: a fine-tune starts from its seed's
    lo pretrain, FUTR3D-LR from trans_lo's fine-tune (`FINETUNE_SOURCE`)."""
    by_name = {v.name: v for v in KNOWN_VARIANTS}
    if stage is Stage.PRETRAIN:
        if variant.name != "lo":
            raise ValueError(f"only lo is pretrained, not {variant.name}")
        return ProtocolRun(variant, seed, Stage.PRETRAIN)
    source_name = FINETUNE_SOURCE.get(variant.name)
    source = (protocol_run(by_name["lo"], seed, Stage.PRETRAIN) if source_name is None
              else protocol_run(by_name[source_name], seed, Stage.FINETUNE))
    return ProtocolRun(variant, seed, Stage.FINETUNE, source)


def committed_run_folder(run: "ProtocolRun") -> str:
    """Where a protocol run is committed, as the commands spell it (relative to the repository): the zoo's seed
    folder of a fine-tune, `assets/zoo/lo-pretrain[/seed<k>]` of a pretrain."""
    if run.stage is Stage.PRETRAIN:
        folder = ZOO_DIR / PRETRAIN_NAME
        folder = folder if run.seed == 0 else folder / f"{SEED_PREFIX}{run.seed}"
    else:
        folder = seed_folder(run.variant, ZOO_DIR, run.seed)
    return str(folder.relative_to(ZOO_DIR.parent.parent))


def set_init_from(command: str, source: str) -> str:
    """`command` starting from `source` (its `--init-from` replaced)."""
    head, flag, tail = command.partition(" --init-from ")
    return f"{head}{flag}{source} {tail.split(' ', 1)[1]}" if flag else command


# The pilot (issue 23 §2): short runs that settle the open choices, each queued right after the run it is
# read against; docs/design.md §1 "Budgeted protocol" has the readings. Seed 0's pretrain validates every
# epoch: its curve is the pretrain budget's own evidence.
PILOT_RUNS: tuple[PilotLine, ...] = (
    # The shape: the first zoo's lite (`wide`) pretrained 8 epochs against lean64 for the same core-minutes
    # (8 x 784 / 507 ms a step = 12.4 epochs, docs/design.md §5). lean64 won, so its run is `pretrain lo 0`.
    PilotLine("shape_wide", PRETRAIN_NAME, 0,
              "--lite-shape wide --epochs 8 --decay-epochs 7 --paste-epochs 7 --val-every 1", PRETRAIN_NAME),
    PilotLine("shape_lean64", PRETRAIN_NAME, 0,
              "--lite-shape lean64 --epochs 12 --decay-epochs 11 --paste-epochs 11 --val-every 1", PRETRAIN_NAME),
    # K: full_cs fine-tuned 2, 3 and 4 epochs (the 4-epoch run is the zoo's full_cs seed 0: K = 4 won).
    PilotLine("k2_full_cs", "full_cs", 0, "--epochs 2 --decay-epochs 1 --paste-epochs 1", PRETRAIN_NAME),
    PilotLine("k3_full_cs", "full_cs", 0, "--epochs 3 --decay-epochs 2 --paste-epochs 2", PRETRAIN_NAME),
    PilotLine("k4_full_cs", "full_cs", 0, "--epochs 4 --decay-epochs 3 --paste-epochs 3", PRETRAIN_NAME),
    # The velocity code weight: the paper's 0.2 against 1.0 (velocity is learnable but learned last:
    # benchmarks/velocity_probe.py), full_cs at the zoo's K.
    PilotLine("vel1_full_cs", "full_cs", 0, "--velocity-weight 1.0", "full_cs"),
    # CBGS at a plain epoch's cost: each epoch the first 1120 (bench's training frames) of the resampled list.
    PilotLine("cbgs_full_cs", "full_cs", 0, "--class-balanced --epoch-frames 1120", "full_cs"),
    # K for the TransHead: its head (queries, decoder) starts new, not from lo's, and trans_lo's 4-epoch loss
    # still fell 8 % in its last epoch (val NDS 0.272 against CenterHead lo's 0.427): 8 epochs, validated each.
    PilotLine("k8_trans_lo", "trans_lo", 0, "--epochs 8 --decay-epochs 7 --paste-epochs 7 --val-every 1",
              "trans_full_cs"),
    # The direction classifier (a CenterHead option, not the paper's): car AOE is 0.83 rad for lo and 0.79 for
    # full_cs at seed 0, most of it front/back flips of the sin/cos regression. lo's control with the classifier
    # added, read against the zoo's lo seed 0: what a 2-bin classifier buys in AOE, NDS and cost.
    PilotLine("dir_lo", "lo", 0, "--direction-classifier", "centerpoint_7"),
    # The input scale: raw, dt is 0.2 % of the voxel features and moving objects are predicted far too slow;
    # lo's control with every column brought to order 1 (the stem rescaled at the warm start), against lo seed 0.
    PilotLine("o1_lo", "lo", 0, "--lidar-feature-scale o1", "centerpoint_7"),
    # The check (issue 23 §2): full_cs from scratch for the pretrain's and the fine-tune's epochs together,
    # beside its fine-tuned twin in assets/RESULTS.md; after the seeds the must-show needs, and before the
    # TransHead seed and the dropout run: its 16 epochs are the longest run, and the two parallel slots end
    # together only when it starts early (~17 min of wall sooner than last, by the queue's step estimates).
    PilotLine("scratch_full_cs", PRETRAIN_NAME, 0,
              f"--fusion full --epochs {_SCRATCH_EPOCHS} --decay-epochs {_SCRATCH_EPOCHS - 1} "
              f"--paste-epochs {_SCRATCH_EPOCHS - 1}", "full_cc-seed2"),
)


def protocol_queue_text(runs: list[ProtocolRun] | None = None) -> str:
    """assets/zoo_queue.txt for the protocol: `pretrain lo <seed>` and `<variant> <seed>` (a fine-tune from
    the run `protocol_runs` names), in training order."""
    runs = protocol_runs() if runs is None else runs
    lines = [
        "# The zoo's training queue under the budgeted protocol (docs/design.md §1 \"Budgeted protocol\";",
        "# written by lirafusion/zoo/schedule.py `protocol_queue_text`): `python main.py queue --commit`.",
        "#",
        f"#   pretrain lo <seed>   lo from scratch, {PRETRAIN_EPOCHS} epochs ending annealed (PRETRAIN_EPOCHS)",
        f"#   <variant> <seed>     {FINETUNE_EPOCHS} epochs (FINETUNE_EPOCHS) from the seed's lo pretrain "
        "(FUTR3D-LR: from trans_lo),",
        "#                        ending annealed; `lo <seed>` is the control (lo continued as long)",
        "# The pilot lines (PILOT_RUNS) settle the lengths and the open choices (issue 23 §2).",
    ]
    pilots_after: dict[str, list[PilotLine]] = {}
    for p in PILOT_RUNS:
        pilots_after.setdefault(p.after, []).append(p)
    missing = sorted(set(pilots_after) - {r.name for r in runs})
    if missing:
        raise ValueError(f"PILOT_RUNS: queued after {', '.join(missing)}, which the protocol does not run")
    groups = {0: "Seed 0: the six CenterHead variants the app toggles, the TransHead pair, the baselines",
              1: "Seeds 1 and 2 of the six, seed 1 of the TransHead pair"}
    for run in runs:
        if run.stage is Stage.PRETRAIN and run.seed in groups:
            lines += ["", f"# {groups[run.seed]}"]
        lines.append(f"pretrain lo {run.seed}" if run.stage is Stage.PRETRAIN else f"{run.variant.name} {run.seed}")
        pilots = [p.line() for p in pilots_after.get(run.name, ())]
        if pilots:
            lines += ["# pilot lines (PILOT_RUNS; docs/design.md §1 \"Budgeted protocol\")", *pilots, ""]
    return re.sub(r"\n{3,}", "\n\n", "\n".join(lines)).rstrip("\n") + "\n"
