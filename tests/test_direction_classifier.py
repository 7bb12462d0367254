"""The CenterHead's optional 2-bin direction classifier (HeadConfig.direction_classifier): its bins and decode
rule, its loss beside the others, a warm start from a model without it, TTA, the config and the train flag."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest
import torch
from test_model_detector import make_frame

from commands import main
from lirafusion.config import DetectorConfig, FusionMode, preset
from lirafusion.model.center_head import DIR_OFFSET, direction_bin, resolve_yaw
from lirafusion.model.checkpoint import save_checkpoint
from lirafusion.model.detector import build_detector
from lirafusion.model.inputs import frames_to_batch
from lirafusion.model.tta import Flip, detect_tta
from lirafusion.warm_start import warm_start

pytestmark = pytest.mark.usefixtures("one_thread")


def with_classifier(cfg: DetectorConfig) -> DetectorConfig:
    return cfg.replace(head=dataclasses.replace(cfg.head, direction_classifier=True))


def turn(a: torch.Tensor) -> torch.Tensor:
    """An angle difference wrapped to [-pi, pi)."""
    return torch.remainder(a + math.pi, 2 * math.pi) - math.pi


def logits_for(bins: torch.Tensor) -> torch.Tensor:
    return torch.stack([(bins == 0).float(), (bins == 1).float()], -1)


def test_the_bins_split_the_turn_at_the_offset_and_the_decode_keeps_the_chosen_half():
    yaw = torch.linspace(-math.pi + 1e-3, math.pi, 721, dtype=torch.float64)
    bins = direction_bin(yaw)
    # Bin 0 is the half turn starting at DIR_OFFSET.
    in_first = torch.remainder(yaw - DIR_OFFSET, 2 * math.pi) < math.pi
    assert torch.equal(bins == 0, in_first) and bins.unique().tolist() == [0, 1]
    # The regression right or flipped by pi: the classifier's bin gives the yaw back either way.
    for regressed in (yaw, yaw + math.pi):
        got = resolve_yaw(regressed.sin(), regressed.cos(), logits_for(bins))
        assert float(turn(got - yaw).abs().max()) < 1e-9
        assert float(got.min()) > -math.pi - 1e-12 and float(got.max()) <= math.pi + 1e-12
    # The other bin turns it round.
    got = resolve_yaw(yaw.sin(), yaw.cos(), logits_for(1 - bins))
    assert float((turn(got - yaw).abs() - math.pi).abs().max()) < 1e-9


@pytest.fixture(scope="module")
def batch():
    return frames_to_batch([make_frame(0), make_frame(1)], preset("tiny").input, with_targets=True)


def test_its_loss_adds_to_the_others_and_trains_only_its_heads(batch):
    torch.manual_seed(0)
    plain_cfg = preset("tiny", fusion=FusionMode.LO)
    cfg = with_classifier(plain_cfg)
    plain, model = build_detector(plain_cfg).train(), build_detector(cfg).train()
    missing, unexpected = model.load_state_dict(plain.state_dict(), strict=False)
    assert missing and all(k.startswith("head.direction_heads.") for k in missing) and not unexpected
    torch.manual_seed(1)
    a = plain(batch)
    torch.manual_seed(1)
    b = model(batch)
    direction = [k for k in b if k.endswith(".direction")]
    assert len(direction) == len(cfg.head.tasks)
    assert float(b["task0.direction"].detach()) > 0  # the scene's cars (a task without objects has 0)
    for k in a:  # every loss a model without it has is the same
        if k != "total":
            torch.testing.assert_close(a[k], b[k], rtol=0, atol=0)
    torch.testing.assert_close(b["total"], a["total"] + sum(b[k] for k in direction))
    # Weighted: the classifier's weight scales its terms only.
    heavier = build_detector(cfg.replace(head=dataclasses.replace(cfg.head, direction_weight=0.4))).train()
    heavier.load_state_dict(model.state_dict())
    torch.manual_seed(1)
    c = heavier(batch)
    torch.testing.assert_close(c[direction[0]], 2 * b[direction[0]])
    c["total"].backward()
    assert all(p.grad is not None for p in heavier.head.direction_heads.parameters())


def test_decode_takes_the_half_turn_from_the_classifier(batch):
    torch.manual_seed(0)
    cfg = with_classifier(preset("tiny", fusion=FusionMode.LO))
    model = build_detector(cfg).eval()
    final = model.head.direction_heads.final
    dets = {}
    for name, bias in (("bin0", (3.0, -3.0)), ("bin1", (-3.0, 3.0))):
        with torch.no_grad():  # the logits made constant: every box decodes into the one half turn
            final.weight.zero_()
            final.bias.copy_(torch.tensor(bias).repeat(len(cfg.head.tasks)))
        dets[name] = model.detect(batch)[0].boxes
    a, b = dets["bin0"], dets["bin1"]
    assert len(a) > 0 and len(a) == len(b)
    np.testing.assert_array_equal(a.scores, b.scores)
    np.testing.assert_array_equal(a.center, b.center)
    assert (direction_bin(torch.from_numpy(a.yaw)) == 0).all() and (direction_bin(torch.from_numpy(b.yaw)) == 1).all()
    np.testing.assert_allclose(turn(torch.from_numpy(a.yaw - b.yaw)).abs().numpy(), math.pi, atol=1e-5)


def test_tta_resolves_each_run_before_mirroring(batch):
    torch.manual_seed(0)
    model = build_detector(with_classifier(preset("tiny", fusion=FusionMode.LO))).eval()
    plain = model.detect(batch)
    same = detect_tta(model, batch, flips=(Flip(),))  # one unmirrored run: the plain decode's boxes
    for p, s in zip(plain, same):
        np.testing.assert_array_equal(p.boxes.scores, s.boxes.scores)
        np.testing.assert_allclose(turn(torch.from_numpy(p.boxes.yaw - s.boxes.yaw)).abs().numpy(), 0, atol=1e-5)
    assert len(detect_tta(model, batch)[0].boxes) > 0


def test_a_warm_start_from_a_model_without_it_adds_only_its_heads(tmp_path):
    torch.manual_seed(0)
    lo_cfg = preset("tiny", fusion=FusionMode.LO)
    save_checkpoint(tmp_path / "model", build_detector(lo_cfg), lo_cfg)
    cfg = with_classifier(lo_cfg)
    ws = warm_start(build_detector(cfg), cfg, tmp_path)
    new = [n.split()[0] for n in ws.new]
    assert new and all(n.startswith("head.direction_heads.") for n in new)
    assert not ws.padded and not ws.unused


def test_the_config_keeps_it_and_an_older_config_loads_without_it():
    cfg = with_classifier(preset("tiny"))
    assert DetectorConfig.from_dict(cfg.to_dict()) == cfg
    old = preset("tiny").to_dict()
    for key in ("direction_classifier", "direction_weight"):
        del old["head"][key]
    assert DetectorConfig.from_dict(old).head.direction_classifier is False
    with pytest.raises(ValueError, match="direction_weight"):
        dataclasses.replace(cfg.head, direction_weight=-1.0)


def test_the_train_flag_reaches_the_recipe_and_refuses_a_trans_head(capsys, caplog):
    assert main(["train", "--preset", "lite", "--fusion", "lo", "--direction-classifier", "--print-recipe"]) == 0
    assert "direction classifier: yes (official n/a): set by --direction-classifier" in capsys.readouterr().out
    assert main(["train", "--preset", "lite", "--head", "trans", "--direction-classifier", "--print-recipe"]) == 2
    assert "--direction-classifier is a CenterHead option" in caplog.text
