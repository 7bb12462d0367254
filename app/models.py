"""The one adapter between the app's toggles and the detector: which weights back each combination.

The toggles are radar on/off, fusion (`FusionMode`: lo / early / middle / full) and gating (channel-specific
/ channel-constant). Each (fusion, gate) pair is a separately trained model of the paper's ablation, a zoo
`Variant`; the radar toggle changes only what the detector is fed (`radar_enabled`). A variant is backed,
in order, by: the user's `--checkpoint` when its config has that fusion and gate; the committed zoo
checkpoint (`lirafusion.zoo`); else a randomly initialised model of the preset (seeded, so every process
shows the same boxes), clearly labelled "random init". Outputs are always the model's own: nothing here
invents boxes.
"""

from __future__ import annotations

import logging
import threading
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from app.defaults import DEFAULT_PRESET
from app.inference import check_preempted
from app.prediction import GateArrays, ModelSettings, Prediction
from lirafusion import zoo as model_zoo
from lirafusion.config import DetectorConfig, InputConfig, preset
from lirafusion.data.frame import Frame
from lirafusion.model.checkpoint import load_checkpoint
from lirafusion.model.checkpoint_files import (
    checkpoint_label,
    checkpoint_stem,
    folder_checkpoint,
    read_checkpoint_config,
    read_checkpoint_meta,
)
from lirafusion.model.detector import apply_precision, build_detector
from lirafusion.model.inputs import frames_to_batch
from lirafusion.precision import check_precision_choice
from lirafusion.zoo import Variant

log = logging.getLogger(__name__)

# Seed of the random-init models: fixed so that two tabs (or two runs) of one variant agree.
RANDOM_INIT_SEED = 0


@dataclass(frozen=True)
class ModelSpec:
    """Which weights back one zoo variant."""

    preset: str
    variant: Variant
    checkpoint: Path | None  # a checkpoint stem; None: randomly initialised with `seed`
    seed: int = RANDOM_INIT_SEED

    @property
    def name(self) -> str:
        where = f"random init, seed {self.seed}" if self.checkpoint is None else checkpoint_label(self.checkpoint)
        return f"{self.preset}/{self.variant.name} ({where})"


class ModelZoo:
    """Builds (once) and runs the model behind each toggle combination. Thread-safe."""

    def __init__(
        self,
        preset_name: str = DEFAULT_PRESET,
        checkpoint: str | Path | None = None,
        zoo_dir: str | Path = model_zoo.ZOO_DIR,
        device: str = "cpu",
        precision: str = "fp32",
    ):
        preset(preset_name)  # validates the name with a clear error
        check_precision_choice(precision)
        self.preset_name = preset_name
        self.precision = precision
        self.zoo_dir = Path(zoo_dir)
        self.device = device
        self._user_checkpoint = checkpoint_stem(checkpoint) if checkpoint else None
        self._user_config: DetectorConfig | None = (
            read_checkpoint_config(self._user_checkpoint) if self._user_checkpoint is not None else None
        )
        self._models: dict[ModelSpec, object] = {}
        self._configs: dict[ModelSpec, DetectorConfig] = {}
        self._zoo_presets: dict[Path, str] = {}
        self._lock = threading.Lock()
        self.builds = 0  # how many models were built (the tests check caching)

    # ----- which weights -----

    @property
    def input_config(self) -> InputConfig:
        """The input the viewers draw: the user's checkpoint's, else the preset's (each model's may differ)."""
        if self._user_config is not None:
            return self._user_config.input
        return preset(self.preset_name).input

    def input_for(self, settings: ModelSettings) -> InputConfig:
        """What the frame loader must deliver to the model behind `settings`: its own sweep counts."""
        return self.config(self.spec(settings.canonical())).input

    def spec(self, settings: ModelSettings) -> ModelSpec:
        variant = settings.variant
        uc = self._user_config
        if uc is not None and model_zoo.variant_for(uc.fusion.mode, uc.fusion.gate) == variant:
            return ModelSpec(uc.preset, variant, self._user_checkpoint)
        return ModelSpec(self.preset_name, variant, self._zoo_checkpoint(variant))

    def _zoo_checkpoint(self, variant: Variant) -> Path | None:
        """The committed zoo checkpoint of this variant when it exists and is of this zoo's preset."""
        folder = model_zoo.checkpoint_dir(variant, self.zoo_dir)
        stem = folder_checkpoint(folder) if folder is not None else None
        if stem is None:
            return None
        with self._lock:
            if stem not in self._zoo_presets:
                self._zoo_presets[stem] = read_checkpoint_meta(stem).preset
        if self._zoo_presets[stem] != self.preset_name:
            log.debug("zoo checkpoint %s is preset %s, not %s: using random init", stem, self._zoo_presets[stem], self.preset_name)
            return None
        return stem

    def config(self, spec: ModelSpec) -> DetectorConfig:
        with self._lock:
            if spec not in self._configs:
                self._configs[spec] = (
                    read_checkpoint_config(spec.checkpoint) if spec.checkpoint is not None
                    else preset(spec.preset, fusion=spec.variant.fusion, gate=spec.variant.gate)
                )
            return self._configs[spec]

    # ----- building and running -----

    def model(self, spec: ModelSpec):
        with self._lock:
            m = self._models.get(spec)
            if m is not None:
                return m
            t0 = time.perf_counter()
            if spec.checkpoint is not None:
                m, cfg = load_checkpoint(spec.checkpoint, map_location=self.device)
            else:

                cfg = preset(spec.preset, fusion=spec.variant.fusion, gate=spec.variant.gate)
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

    def predict(self, frame: Frame, settings: ModelSettings) -> Prediction:
        """Run the variant behind `settings` on one frame; the detector decides what radar it reads."""

        s = settings.canonical()
        spec = self.spec(s)
        model = self.model(spec)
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
