"""The zoo's variants: one `Variant` per model the app can show, by name, and `variant_of`, the one rule
that says which variant (at which preset) a trained model is.

Three families, each a zoo folder per variant (docs/design.md §1 "Neck and heads", "Variants"):

    VARIANTS           the six committed `lite` CenterHead variants of the paper's ablation (lo, early, middle and
                       full fusion, both gate modes), trained here
    TRANS_VARIANTS     the same six with the TransHead (FUTR3D's head; `trans_lo` is the paper's FUTR3D-LO)
    BASELINE_VARIANTS  the paper's other baselines: FUTR3D-LR (radar read by the TransHead's queries),
                       EZFusion-LR* (radar BEV painted onto the LiDAR points, either head), CenterPoint-7

plus one trained for the report's sensor-failure table (EXTRA_VARIANTS). Where a variant's checkpoints live
is `lirafusion.zoo.store`; how each is trained, `lirafusion.zoo.schedule`.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass

from lirafusion.classes import CLASSES, CLASSES_7
from lirafusion.config import DetectorConfig, FusionMode, GateMode, HeadKind, preset

CS, CC = GateMode.CHANNEL_SPECIFIC, GateMode.CHANNEL_CONSTANT
# The largest training seed (`main.py train --seed`, the queue's lines): numpy, torch and the data order all take it.
MAX_SEED = 2**31 - 1
CENTER, TRANS = HeadKind.CENTER, HeadKind.TRANS


@dataclass(frozen=True)
class Variant:
    name: str
    fusion: FusionMode
    gate: GateMode  # meaningful with middle fusion only; channel-specific elsewhere
    train_args: str = ""  # on top of the zoo's schedule flags (lirafusion/zoo/schedule.py)
    head: HeadKind = CENTER
    baseline: str | None = None  # the paper's name of the method when it is one of its baselines, else None
    seven_classes: bool = False  # the 7 classes of the paper's CenterHead models (Table II), not the 10

    @property
    def is_baseline(self) -> bool:
        return self.baseline is not None

    def config(self, preset_name: str) -> DetectorConfig:
        """The variant's detector at a preset: what a run of it trains, what a random init builds."""
        return preset(preset_name, fusion=self.fusion, gate=self.gate, seven_classes=self.seven_classes, head=self.head)

    def identity(self, preset_name: str) -> ModelIdentity:
        """What a model must be to count as this variant at `preset_name`: `variant_of` of its config. Raises
        ValueError where the variant has no config (an unknown preset, a TransHead at `nuscenes_center`)."""
        return variant_of(self.config(preset_name))


# The paper's ablation rows with the CenterHead; the gate mode of `lo` and `early` is irrelevant (they have
# no gated fusion). Committed in assets/zoo/ under these names.
VARIANTS: tuple[Variant, ...] = (
    Variant("lo", FusionMode.LO, CS),
    Variant("early", FusionMode.EARLY, CS),
    Variant("middle_cs", FusionMode.MIDDLE, CS),
    Variant("middle_cc", FusionMode.MIDDLE, CC),
    Variant("full_cs", FusionMode.FULL, CS),
    Variant("full_cc", FusionMode.FULL, CC),
)

# The same rows with the TransHead: the head of the paper's main tables (I, III-IX).
TRANS_VARIANTS: tuple[Variant, ...] = (
    Variant("trans_lo", FusionMode.LO, CS, head=TRANS, baseline="FUTR3D-LO"),
    Variant("trans_early", FusionMode.EARLY, CS, head=TRANS),
    Variant("trans_middle_cs", FusionMode.MIDDLE, CS, head=TRANS),
    Variant("trans_middle_cc", FusionMode.MIDDLE, CC, head=TRANS),
    Variant("trans_full_cs", FusionMode.FULL, CS, head=TRANS),
    Variant("trans_full_cc", FusionMode.FULL, CC, head=TRANS),
)


# The paper's baselines beside LiRaFusion's own rows.
BASELINE_VARIANTS: tuple[Variant, ...] = (
    Variant("futr3d_lr", FusionMode.QUERY, CS, head=TRANS, baseline="FUTR3D-LR"),  # radar read by the queries
    Variant("ezfusion_lr", FusionMode.PAINT, CS, baseline="EZFusion-LR*"),  # radar BEV painted onto LiDAR points
    Variant("trans_ezfusion_lr", FusionMode.PAINT, CS, head=TRANS, baseline="EZFusion-LR* (TransHead)"),
    Variant("centerpoint_7", FusionMode.LO, CS, baseline="CenterPoint-7", seven_classes=True),  # Table II's LO model
)

# Every variant the app's head x fusion x gate (x classes) selectors reach: `variant_for`'s range.
APP_VARIANTS: tuple[Variant, ...] = VARIANTS + TRANS_VARIANTS + BASELINE_VARIANTS
# The paper's baselines, in the app's baseline selector's order.
BASELINES: tuple[Variant, ...] = tuple(v for v in APP_VARIANTS if v.is_baseline)

# Trained beside the six for the report's sensor-failure question, not behind an app toggle: full_cs
# with a quarter of its training frames stripped of radar (`--radar-dropout 0.25`).
EXTRA_VARIANTS: tuple[Variant, ...] = (
    Variant("full_cs_radar_dropout", FusionMode.FULL, CS, "--radar-dropout 0.25"),
)
# The committed checkpoints (the report and the committed-zoo tests read each of them).
ALL_VARIANTS = VARIANTS + EXTRA_VARIANTS
# Every name the zoo knows, trained or not (`publish` accepts these).
KNOWN_VARIANTS: tuple[Variant, ...] = APP_VARIANTS + EXTRA_VARIANTS


def variant_for(fusion: FusionMode | str, gate: GateMode | str, head: HeadKind | str = CENTER,
                seven_classes: bool = False) -> Variant:
    """The one variant behind a head x fusion x gate (x classes) choice; every combination has one.

    The gate counts with middle fusion only. A fusion only one head reads (`query`: the TransHead's queries)
    takes that head, and seven classes exist only where the paper trained them (CenterPoint-7): elsewhere
    the 10-class variant. `ModelSettings.canonical` in the app is this choice.
    """
    fusion, gate, head = FusionMode(fusion), GateMode(gate), HeadKind(head)
    candidates = [v for v in APP_VARIANTS if v.fusion is fusion]
    if not candidates:
        raise ValueError(f"no zoo variant for fusion {fusion.value}")
    if not any(v.head is head for v in candidates):
        head = candidates[0].head
    same_head = [v for v in candidates if v.head is head]
    same_classes = [v for v in same_head if v.seven_classes == seven_classes] or [v for v in same_head if not v.seven_classes]
    for v in same_classes:
        if v.gate is gate or not fusion.middle_fusion:
            return v
    raise ValueError(f"no zoo variant for fusion {fusion.value} / gate {gate.value} / head {head.value}")


def heads_for(fusion: FusionMode | str) -> tuple[HeadKind, ...]:
    """The heads a fusion mode has variants with (both, except `query`: the TransHead only)."""
    fusion = FusionMode(fusion)
    return tuple(h for h in HeadKind if any(v.fusion is fusion and v.head is h for v in APP_VARIANTS))


def baseline_variant(name: str) -> Variant:
    """The variant of one of the paper's baselines, by its name in the paper (`FUTR3D-LR`)."""
    for v in BASELINES:
        if v.baseline == name:
            return v
    raise ValueError(f"no baseline {name!r}; baselines are {[v.baseline for v in BASELINES]}")


def variant_named(name: str) -> Variant:
    for v in KNOWN_VARIANTS:
        if v.name == name:
            return v
    raise ValueError(f"unknown zoo variant {name!r}; variants are {[v.name for v in KNOWN_VARIANTS]}")


# ----- which variant a trained model is -----


@dataclass(frozen=True)
class ModelIdentity:
    """What makes a trained model one zoo model: the preset it was built at, its head and fusion, its gate (with
    middle fusion only: elsewhere there is none to tell apart) and its class set (7 or 10, order aside)."""

    preset: str
    head: HeadKind
    fusion: FusionMode
    gate: GateMode | None
    classes: frozenset[str]

    @property
    def variant(self) -> Variant | None:
        """The zoo variant such models are (the plain one: `full_cs`, not `full_cs_radar_dropout`, which differs
        in how it was trained), None when the zoo has none (a 7-class fusion model, an unknown preset)."""
        return next((v for v in KNOWN_VARIANTS if not v.train_args and identity_at(v, self.preset) == self), None)

    @property
    def seven_classes(self) -> bool:
        return self.classes == _SEVEN

    def describe(self) -> str:
        n = {_SEVEN: "7 classes", _TEN: "10 classes"}.get(self.classes, f"classes {sorted(self.classes)}")
        gate = f", gate {self.gate.value}" if self.gate is not None else ""
        return f"preset {self.preset}, head {self.head.value}, fusion {self.fusion.value}{gate}, {n}"


_SEVEN, _TEN = frozenset(CLASSES_7), frozenset(CLASSES)


@functools.lru_cache(maxsize=None)
def identity_at(variant: Variant, preset_name: str) -> ModelIdentity | None:
    """`variant.identity(preset_name)`, None where the variant has no config at that preset; cached (the app
    asks on every toggle)."""
    try:
        return variant.identity(preset_name)
    except ValueError:
        return None


def variant_of(config: DetectorConfig) -> ModelIdentity:
    """The one rule for which zoo model a checkpoint's config is (docs/design.md §1 "Variants"): publish, the
    app's lookups, the report's seed pool and `detect`'s default all compare these."""
    fusion = config.fusion.mode
    return ModelIdentity(config.preset, config.head_kind, fusion, config.fusion.gate if fusion.middle_fusion else None,
                         frozenset(config.classes))
