"""The one adapter between the app's toggles and the detector: which weights back each combination.

The toggles are radar on/off, the head (`HeadKind`: CenterHead / TransHead), fusion (`FusionMode`: lo / early /
middle / full and the baselines' paint / query), gating (channel-specific / channel-constant) and, through
the baseline selector, the classes (CenterPoint-7's seven). Each combination is one separately trained model,
a zoo `Variant` (`lirafusion.zoo.variants.variant_for`); the radar toggle changes only what the detector is fed
(`radar_enabled`). A variant is backed, in order, by: the user's `--checkpoint` when its config is that
variant's (`variant_of`); the committed zoo checkpoint of this preset (`lirafusion.zoo.store.backing`); a seeded
random init where asked for
(`random_init`: tests and demos of the machinery, clearly labelled); else nothing: the variant is untrained,
the app shows no detections for it and says how to train it (docs/design.md §4 "The app"). Outputs are
always the model's own: nothing here invents boxes.

A variant may also have other committed training seeds (`lirafusion.zoo.store.seed_checkpoints`): `seed_checkpoints`
lists them for the metrics panel's seed spread (`app.seed_spread`), and `predict(..., checkpoint=...)` runs one.
Those models are loaded on first use and only the last `SEED_MODELS` are kept; the toggles' own models stay.
Which checkpoint is which variant is the zoo's knowledge (`lirafusion.zoo`); this module builds, caches and runs.
"""

from __future__ import annotations

import logging
import threading
import time
from collections import OrderedDict
from collections.abc import Collection
from dataclasses import dataclass
from enum import Enum
from pathlib import Path

import numpy as np
import torch

from app.defaults import DEFAULT_PRESET
from app.inference import check_preempted
from app.prediction import GateArrays, ModelSettings, Prediction
from lirafusion.config import DetectorConfig, InputConfig, preset
from lirafusion.data.frame import Frame
from lirafusion.errors import LiraFusionError
from lirafusion.model.checkpoint import load_checkpoint
from lirafusion.model.checkpoint_files import checkpoint_label, checkpoint_stem, read_checkpoint_config
from lirafusion.model.detector import apply_precision, build_detector
from lirafusion.model.inputs import frames_to_batch
from lirafusion.precision import check_precision_choice
from lirafusion.zoo.schedule import publish_command, train_command
from lirafusion.zoo.store import ZOO_DIR, SeedCheckpoint, backing, display_path, seed_checkpoints
from lirafusion.zoo.variants import APP_VARIANTS, KNOWN_VARIANTS, Variant, variant_of

log = logging.getLogger(__name__)

# Seed of the random-init models: fixed so that two tabs (or two runs) of one variant agree.
RANDOM_INIT_SEED = 0

# Models of other training seeds held at once (least recently used out): the seed spread evaluates one seed
# after the other, and two leave room for a second tab's evaluation interleaving with the first's.
SEED_MODELS = 2


class Weights(str, Enum):
    """What backs a variant."""

    CHECKPOINT = "checkpoint"  # trained weights: the user's --checkpoint or the committed zoo's
    RANDOM_INIT = "random init"  # seeded random weights, asked for (`ModelRunner(random_init=...)`, --random-init)
    UNTRAINED = "untrained"  # nothing: no detections; the app says how to train it


class UntrainedVariant(LiraFusionError):
    """A model was asked of a variant that has no checkpoint (and no random init was asked for)."""


@dataclass(frozen=True)
class ModelSpec:
    """Which weights back one zoo variant."""

    preset: str
    variant: Variant
    checkpoint: Path | None  # a checkpoint stem; None: random init (`random_init`) or untrained
    seed: int = RANDOM_INIT_SEED
    random_init: bool = False  # without a checkpoint: randomly initialised with `seed`, else untrained

    @property
    def weights(self) -> Weights:
        if self.checkpoint is not None:
            return Weights.CHECKPOINT
        return Weights.RANDOM_INIT if self.random_init else Weights.UNTRAINED

    @property
    def runnable(self) -> bool:
        """It has weights: a checkpoint or a random init."""
        return self.weights is not Weights.UNTRAINED

    @property
    def name(self) -> str:
        where = {Weights.RANDOM_INIT: f"random init, seed {self.seed}", Weights.UNTRAINED: "not trained"}.get(self.weights)
        return f"{self.preset}/{self.variant.name} ({where or checkpoint_label(self.checkpoint)})"


@dataclass(frozen=True)
class VariantInfo:
    """What the app says about the variant behind a setting: its name, its folder, what backs it, how to train it."""

    spec: ModelSpec
    folder: Path  # the zoo folder its checkpoint is (or would be) committed in
    train_command: str  # `lirafusion.zoo.schedule.train_command`, for this preset
    publish_command: str
    note: str = ""  # why the zoo's folder does not back it although it exists (a checkpoint of another preset)

    @property
    def variant(self) -> Variant:
        return self.spec.variant

    @property
    def trained(self) -> bool:
        return self.spec.weights is Weights.CHECKPOINT

    @property
    def untrained_text(self) -> str:
        """One line: the variant has no checkpoint, and the command that trains it."""
        where = self.note or f"no checkpoint in {display_path(self.folder)}"
        return f"zoo variant {self.variant.name} is not trained ({where}); train it with: {self.train_command}"


class ModelRunner:
    """Builds (once), caches and runs the model behind each toggle combination. Thread-safe."""

    def __init__(
        self,
        preset_name: str = DEFAULT_PRESET,
        checkpoint: str | Path | None = None,
        zoo_dir: str | Path = ZOO_DIR,
        device: str = "cpu",
        precision: str = "fp32",
        random_init: bool | Collection[str] = False,
    ):
        """`random_init`: the variants (names; True: every one) that a seeded random init backs when they have
        no checkpoint; the others are untrained there (no detections)."""
        preset(preset_name)  # validates the name with a clear error
        check_precision_choice(precision)
        known = {v.name for v in KNOWN_VARIANTS}
        if isinstance(random_init, bool):
            self.random_init = frozenset(known if random_init else ())
        else:
            self.random_init = frozenset(random_init)
            if self.random_init - known:
                raise ValueError(f"random_init: unknown zoo variants {sorted(self.random_init - known)}")
        self.preset_name = preset_name
        self.precision = precision
        self.zoo_dir = Path(zoo_dir)
        self.device = device
        self._user_checkpoint = checkpoint_stem(checkpoint) if checkpoint else None
        self._user_config: DetectorConfig | None = (
            read_checkpoint_config(self._user_checkpoint) if self._user_checkpoint is not None else None
        )
        if self._user_config is not None and variant_of(self._user_config).variant is None:
            # e.g. a 7-class fusion model: no toggle is that model, so none runs it (say so, once)
            log.warning("--checkpoint %s is %s: no zoo variant is that model, so no toggle runs it",
                        checkpoint_label(self._user_checkpoint), variant_of(self._user_config).describe())
        self._models: dict[ModelSpec, object] = {}
        self._seed_models: OrderedDict[ModelSpec, object] = OrderedDict()  # LRU, at most SEED_MODELS
        self._configs: dict[ModelSpec, DetectorConfig] = {}
        self._lock = threading.Lock()
        self.builds = 0  # how many models were built (the tests check caching)
        self.seed_loads = 0  # how many other-seed models were loaded

    # ----- which weights -----

    @property
    def input_config(self) -> InputConfig:
        """The input the viewers draw: the user's checkpoint's, else the preset's (each model's may differ)."""
        if self._user_config is not None:
            return self._user_config.input
        return preset(self.preset_name).input

    def input_for(self, settings: ModelSettings, checkpoint: Path | None = None) -> InputConfig:
        """What the frame loader must deliver to the model behind `settings` (or to the variant's `checkpoint`):
        its own sweep counts."""
        return self.config(self._spec_for(settings.canonical(), checkpoint)[0]).input

    def spec(self, settings: ModelSettings) -> ModelSpec:
        return self.variant_spec(settings.variant)

    def variant_spec(self, variant: Variant) -> ModelSpec:
        uc = self._user_config
        if uc is not None and variant_of(uc).variant == variant:
            return ModelSpec(uc.preset, variant, self._user_checkpoint)
        stem = backing(variant, self.preset_name, self.zoo_dir).checkpoint
        return ModelSpec(self.preset_name, variant, stem, random_init=stem is None and variant.name in self.random_init)

    def runnable_variants(self, variants: tuple[Variant, ...] = APP_VARIANTS) -> tuple[Variant, ...]:
        """Those of `variants` with weights (checkpoint or random init): what warm-up and the live ablation run."""
        return tuple(v for v in variants if self.variant_spec(v).runnable)

    def describe(self, settings: ModelSettings) -> VariantInfo:
        return self.describe_variant(settings.variant)

    def describe_variant(self, variant: Variant) -> VariantInfo:
        spec = self.variant_spec(variant)
        zoo = backing(spec.variant, self.preset_name, self.zoo_dir)
        note = zoo.note if spec.checkpoint is None else ""
        return VariantInfo(spec, zoo.folder, train_command(spec.variant, self.preset_name),
                           publish_command(spec.variant), note)

    # ----- other training seeds -----

    def seed_checkpoints(self, variant: Variant) -> tuple[SeedCheckpoint, ...]:
        """Every committed training seed of the variant (seed 0 first), each with what keeps it from backing the
        variant here, if anything (`lirafusion.zoo.store.seed_checkpoints`). Never raises."""
        return seed_checkpoints(variant, self.preset_name, self.zoo_dir, self.variant_spec(variant).checkpoint)

    def checkpoint_spec(self, variant: Variant, checkpoint: Path) -> ModelSpec:
        """The spec of another checkpoint (a training seed) of a variant."""
        return ModelSpec(self.preset_name, variant, checkpoint_stem(checkpoint))

    def _spec_for(self, settings: ModelSettings, checkpoint: Path | None) -> tuple[ModelSpec, bool]:
        """(Canonical settings.) (the toggles' spec, True), or (that of the variant's `checkpoint`, False) when it
        is another checkpoint."""
        spec = self.spec(settings)
        if checkpoint is None or checkpoint_stem(checkpoint) == spec.checkpoint:
            return spec, True
        return self.checkpoint_spec(settings.variant, checkpoint), False

    def seed_model(self, spec: ModelSpec):
        """The model of another checkpoint of a variant: loaded on first use (outside the runner's lock, so the
        toggles' callbacks never wait for it), the last `SEED_MODELS` kept."""
        with self._lock:
            m = self._seed_models.get(spec)
            if m is not None:
                self._seed_models.move_to_end(spec)
                return m
        t0 = time.perf_counter()
        m, cfg = load_checkpoint(spec.checkpoint, map_location=self.device)
        m = m.to(self.device).eval()
        apply_precision(m, self.precision, self.device)
        _add_yield_points(m)
        with self._lock:
            self._configs[spec] = cfg
            self._seed_models[spec] = m
            self._seed_models.move_to_end(spec)
            while len(self._seed_models) > SEED_MODELS:
                self._seed_models.popitem(last=False)
            self.seed_loads += 1
        log.info("loaded model %s in %.1f s", spec.name, time.perf_counter() - t0)
        return m

    @property
    def seed_models_held(self) -> int:
        with self._lock:
            return len(self._seed_models)

    def config(self, spec: ModelSpec) -> DetectorConfig:
        with self._lock:
            if spec not in self._configs:
                self._configs[spec] = (
                    read_checkpoint_config(spec.checkpoint) if spec.checkpoint is not None else _preset_of(spec)
                )
            return self._configs[spec]

    # ----- building and running -----

    def model(self, spec: ModelSpec):
        if not spec.runnable:
            # The viewers never ask (they show the training command instead); a caller that does learns how.
            raise UntrainedVariant(self.describe_variant(spec.variant).untrained_text)
        with self._lock:
            m = self._models.get(spec)
            if m is not None:
                return m
            t0 = time.perf_counter()
            if spec.checkpoint is not None:
                m, cfg = load_checkpoint(spec.checkpoint, map_location=self.device)
            else:
                cfg = _preset_of(spec)
                # Seeded from a private generator state so building never disturbs the caller's RNG.
                with torch.random.fork_rng():
                    torch.manual_seed(spec.seed)
                    m = build_detector(cfg)
            self._configs[spec] = cfg
            m = m.to(self.device).eval()
            apply_precision(m, self.precision, self.device)
            _add_yield_points(m)
            self._models[spec] = m
            self.builds += 1
            log.info("built model %s in %.1f s", spec.name, time.perf_counter() - t0)
            return m

    def predict(self, frame: Frame, settings: ModelSettings, checkpoint: Path | None = None) -> Prediction:
        """Run the variant behind `settings` (or its other `checkpoint`, a training seed) on one frame; the
        detector decides what radar it reads."""

        s = settings.canonical()
        spec, toggled = self._spec_for(s, checkpoint)
        model = self.model(spec) if toggled else self.seed_model(spec)
        cfg = self.config(spec)
        check_preempted()  # a background run that just built its model gives way before the forward
        batch = frames_to_batch([frame], cfg.input)
        t0 = time.perf_counter()
        with torch.inference_mode():
            det = model.detect(batch.to(self.device), radar_enabled=s.radar)[0]
        wall = (time.perf_counter() - t0) * 1e3
        return Prediction(
            sample_token=frame.sample_token,
            settings=s,
            model_name=spec.name,
            boxes=det.boxes,
            gates=_gate_arrays(det.gates),
            timings=det.timings,
            lidar_points_in=det.lidar_points,
            radar_points_in=det.radar_points,
            wall_ms=wall,
            point_range=tuple(cfg.input.point_range),
            lidar_sweeps_in=frame.num_lidar_sweeps,
            radar_sweeps_in=max(frame.num_radar_sweeps.values(), default=0) if s.radar and s.fusion.uses_radar else 0,
            lidar_sweeps_wanted=cfg.input.lidar_sweeps,
            radar_sweeps_wanted=cfg.input.radar_sweeps if s.fusion.uses_radar else 0,
        )


def _preset_of(spec: ModelSpec) -> DetectorConfig:
    """The preset's config of the spec's variant (what a random init builds; an untrained one's inputs)."""
    return spec.variant.config(spec.preset)


def _yield_point(module, args) -> None:
    check_preempted()


def _add_yield_points(model: torch.nn.Module) -> None:
    """Before every layer a low-priority run may give way to a user's request (`app.inference`): the
    worker then answers a toggle after one layer of background work, not a whole forward."""
    for m in model.modules():
        m.register_forward_pre_hook(_yield_point)


def _gate_arrays(gates) -> GateArrays | None:
    if gates is None:
        return None
    return GateArrays(
        [np.asarray(g.detach().float().cpu().numpy(), dtype=np.float32) for g in gates.lidar],
        [np.asarray(g.detach().float().cpu().numpy(), dtype=np.float32) for g in gates.radar],
    )
