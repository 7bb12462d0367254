"""The committed zoo (assets/zoo): every app toggle is backed by its trained checkpoint, which loads and runs.

These are the files the app serves by default; the metrics they were published with are reproduced
by `python main.py eval --checkpoint assets/zoo/<variant>` on the bench data (too large for CI; the
report's "Reproduction" table records it), here only their consistency is checked.
"""

from __future__ import annotations

import json

import numpy as np
import pytest
from drive_factory import write_tiny_dataset

from app.frame_source import open_dataset
from app.models import ModelRunner
from app.prediction import ModelSettings
from lirafusion.zoo import schedule
from lirafusion.config import FusionMode, GateMode
from lirafusion.zoo.store import ZOO_DIR, checkpoint_dir, seed_dirs
from lirafusion.zoo.variants import ALL_VARIANTS, VARIANTS, variant_for

pytestmark = pytest.mark.usefixtures("one_thread")


@pytest.mark.parametrize("variant", ALL_VARIANTS, ids=lambda v: v.name)
def test_every_variant_is_committed_with_its_training_record(variant):
    d = checkpoint_dir(variant)
    assert d is not None, f"{ZOO_DIR / variant.name}: no committed checkpoint"
    meta = json.loads((d / "model.json").read_text())
    val = json.loads((d / "val_metrics.json").read_text())
    assert (meta["preset"], meta["fusion"]) == ("lite", variant.fusion.value)
    if variant.fusion.middle_fusion:
        assert meta["gate"] == variant.gate.value
    assert np.isfinite(val["mAP"]) and np.isfinite(val["NDS"]) and 0 <= val["NDS"] <= 1
    assert meta["extra"]["val"]["NDS"] == val["NDS"]  # the checkpoint and its metrics are one run
    assert "validation epoch" in (d / "train.log").read_text()
    train = json.loads((d / "train_config.json").read_text())["train"]
    assert _trained_on_a_zoo_schedule(train, seed=0)
    for seed, folder in seed_dirs(variant).items():  # further seeds: the same schedule, their own seed
        other = json.loads((folder / "train_config.json").read_text())["train"]
        assert _trained_on_a_zoo_schedule(other, seed) and json.loads((folder / "model.json").read_text())["fusion"] == meta["fusion"]
    # The six were trained before the option existed (no key: no dropout).
    assert train.get("radar_dropout", 0.0) == (0.25 if "--radar-dropout 0.25" in variant.train_args else 0.0)


def _trained_on_a_zoo_schedule(train: dict, seed: int) -> bool:
    """The first zoo's one schedule (3 epochs, bf16, seed 0), or the budgeted protocol's fine-tune
    (lirafusion/zoo/schedule.py: K epochs from a source, the last decayed and without paste)."""
    if (train["epochs"], train["bf16"], train["seed"], seed) == (3, True, 0, 0):
        return True
    k = schedule.FINETUNE_EPOCHS
    return (train["seed"] == seed and train["schedule"] == "step" and train.get("init_from") is not None
            and (train["epochs"], train["paste_epochs"], train["step"]["decay_epochs"]) == (k, k - 1, [k - 1]))


def test_app_loads_the_committed_variant_behind_every_toggle(tmp_path):
    zoo = ModelRunner("lite")
    root, drive = write_tiny_dataset(tmp_path, n_keyframes=1)
    frames = open_dataset(root, drive.version, zoo.input_config)
    frame = frames.frame(frames.token(0, 0))
    seen = set()
    # The committed variants' toggles (the baselines' paint / query modes are not trained yet).
    for fusion in dict.fromkeys(v.fusion for v in VARIANTS):
        for gate in GateMode:
            for radar in (True, False):
                settings = ModelSettings(radar, fusion, gate)
                spec = zoo.spec(settings)
                want = variant_for(fusion, gate).name
                assert spec.checkpoint is not None and spec.checkpoint.parent.name == want, spec.name
                if (want, settings.canonical().radar) in seen:
                    continue
                seen.add((want, settings.canonical().radar))
                pred = zoo.predict(frame, settings)
                assert pred.model_name.endswith(f"({want})")
                assert len(pred.boxes) == len(pred.boxes.scores)
                if not settings.canonical().radar:
                    assert pred.radar_points_in == 0
                if fusion.middle_fusion:
                    assert pred.gates is not None
    assert zoo.builds == len(VARIANTS)


def test_app_bf16_precision_keeps_the_trained_detections(tmp_path):
    root, drive = write_tiny_dataset(tmp_path, n_keyframes=1)
    fp32, bf16 = ModelRunner("lite"), ModelRunner("lite", precision="bf16")
    frames = open_dataset(root, drive.version, fp32.input_config)
    frame = frames.frame(frames.token(0, 0))
    settings = ModelSettings(True, FusionMode.FULL, GateMode.CHANNEL_SPECIFIC)
    a, b = fp32.predict(frame, settings), bf16.predict(frame, settings)
    assert len(a.boxes) > 0
    top_a, top_b = np.sort(a.boxes.scores)[::-1][:5], np.sort(b.boxes.scores)[::-1][:5]
    assert np.abs(top_a - top_b).max() < 0.05
    with pytest.raises(ValueError, match="precision"):
        ModelRunner("lite", precision="fp16")
