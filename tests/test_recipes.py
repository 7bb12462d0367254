"""Every variant's recipe: at the paper presets `main.py train` with no schedule flags trains with its official
config's numbers (written out here as the config files state them), they reach the optimizer, `--print-recipe`
names each departure and its reason, lite and tiny keep their defaults, and docs/design.md shows the tables."""

from __future__ import annotations

import shlex
from pathlib import Path

import pytest
import torch

from commands import build_parser, main
from commands.train import train_config
from lirafusion.config import LrSchedule, TrainConfig, preset
from lirafusion.train import optimisation, resolve_schedule
from lirafusion.zoo import schedule
from lirafusion.zoo.schedule import (
    ANY_PRESET_REASONS,
    OFFICIAL_RECIPES,
    OfficialConfig,
    departures,
    official_config,
    recipe_of,
    zoo_train_config,
)
from lirafusion.zoo.variants import KNOWN_VARIANTS, variant_named

DESIGN = Path(__file__).resolve().parent.parent / "docs" / "design.md"


def _cli(*flags: str):
    args = build_parser().parse_args(["train", *flags])
    det = preset(args.preset, args.fusion, args.gate, seven_classes=args.seven_classes, head=args.head)
    return resolve_schedule(train_config(args, det), det), det


def _variant_flags(name: str, preset_name: str) -> list[str]:
    v = variant_named(name)
    flags = ["--preset", preset_name, "--head", v.head.value, "--fusion", v.fusion.value, "--gate", v.gate.value]
    return flags + (["--seven-classes"] if v.seven_classes else [])


def test_centerpoint_7_at_nuscenes_center_is_its_official_config():
    # lidar_only/centerpoint_7.py: lr=1e-4, cyclic target_ratio (10, 1e-4), step_ratio_up 0.4, momentum cyclic
    # target_ratio (0.8947368421052632, 1), 20 epochs, CBGSDataset, no fade hook, max_num_points 10.
    cfg, det = _cli(*_variant_flags("centerpoint_7", "nuscenes_center"))
    assert cfg.schedule is LrSchedule.ONE_CYCLE and cfg.epochs == 20
    assert cfg.lr / cfg.div_factor == pytest.approx(1e-4) and cfg.lr == pytest.approx(1e-3)
    assert cfg.lr / cfg.div_factor / cfg.final_div_factor == pytest.approx(1e-8) and cfg.pct_start == 0.4
    assert cfg.beta1 == pytest.approx((0.9 * 0.8947368421052632, 0.9)) and cfg.beta1[0] == pytest.approx(0.805, abs=5e-4)
    assert cfg.gt_paste and cfg.paste_epochs == 20 and cfg.class_balanced  # paste every epoch: no fade
    assert det.lidar.voxel.max_points_per_voxel == 10 and (cfg.weight_decay, cfg.grad_clip) == (0.01, 35.0)
    # ... and the optimizer follows them: lr 1e-4 -> 1e-3 at 40 % -> 1e-8, beta1 0.9 -> 0.805 -> 0.9.
    model = torch.nn.Linear(2, 1)
    opt, sched = optimisation(model, cfg, total_steps=100)
    lrs, betas = [], []
    for _ in range(100):
        lrs.append(opt.param_groups[0]["lr"])
        betas.append(opt.param_groups[0]["betas"][0])
        opt.step()
        sched.step()
    assert lrs[0] == pytest.approx(1e-4) and max(lrs) == pytest.approx(1e-3, rel=1e-3) and lrs.index(max(lrs)) == 39
    assert lrs[-1] < 1e-6
    assert betas[0] == pytest.approx(0.9) and min(betas) == pytest.approx(0.8052631578947369, rel=1e-4)


def test_futr3d_lo_at_nuscenes_is_its_official_config():
    # lidar_only/futr3d-lo.py: AdamW 2e-4, step with 500 linear warm-up iterations from 1/3, step=[38] in 38
    # epochs, FadeOjectSampleHook(num_last_epochs=2), CBGSDataset, max_num_points 10, num_points=1.
    cfg, det = _cli(*_variant_flags("trans_lo", "nuscenes"))
    assert cfg.schedule is LrSchedule.STEP and cfg.epochs == 38 and cfg.lr == pytest.approx(2e-4)
    assert (cfg.step.warmup_iters, cfg.step.warmup_ratio, cfg.step.decay_epochs) == (500, pytest.approx(1 / 3), (38,))
    assert cfg.paste_epochs == 36 and cfg.class_balanced
    assert det.lidar.voxel.max_points_per_voxel == 10 and det.trans_head.cross_attention.value == "reference_point"
    assert cfg.step.factor(38 * 100 - 1, steps_per_epoch=100) == 1.0  # the last step of the run: no decay inside it


def test_lirafusion_at_nuscenes_is_its_official_config():
    # lidar_radar/lidar_radar_lirafusion_futr3d.py: AdamW 2e-4, 500 warm-up iterations from 1/3, step=[37] of 40
    # epochs, FadeOjectSampleHook(num_last_epochs=7), CBGSDataset, max_num_points 15, num_points=1.
    cfg, det = _cli(*_variant_flags("trans_full_cs", "nuscenes"))
    assert cfg.schedule is LrSchedule.STEP and cfg.epochs == 40 and cfg.lr == pytest.approx(2e-4)
    assert (cfg.step.warmup_iters, cfg.step.decay_epochs) == (500, (37,)) and cfg.paste_epochs == 33
    assert cfg.class_balanced and det.lidar.voxel.max_points_per_voxel == 15
    assert det.trans_head.cross_attention.value == "reference_point"


@pytest.mark.parametrize("variant", KNOWN_VARIANTS, ids=lambda v: v.name)
def test_every_variant_at_its_paper_preset_departs_only_where_stated(variant):
    paper = schedule.PAPER_PRESET[variant.head].value
    cfg, det = _cli(*_variant_flags(variant.name, paper), *shlex.split(variant.train_args))
    found = departures(recipe_of(cfg, det), OFFICIAL_RECIPES[official_config(det)], det.preset)
    assert {d.item for d in found} <= set(ANY_PRESET_REASONS), [d.line() for d in found]
    assert recipe_of(cfg, det) == recipe_of(schedule.paper_train_config(det), det)  # the table's column is the CLI's


def test_official_configs_per_head_and_fusion():
    assert official_config(preset("nuscenes_center", "full")) is OfficialConfig.CENTERPOINT_7
    assert official_config(preset("nuscenes", "lo", head="trans")) is OfficialConfig.FUTR3D_LO
    assert official_config(preset("nuscenes", "query", head="trans")) is OfficialConfig.LIRAFUSION
    assert schedule.is_own_config(variant_named("centerpoint_7").config("nuscenes_center"))
    assert not schedule.is_own_config(variant_named("lo").config("nuscenes_center"))


def test_lite_and_tiny_keep_their_defaults():
    for p in ("lite", "tiny"):
        cfg, det = _cli("--preset", p, "--fusion", "full")
        assert cfg == resolve_schedule(TrainConfig(), det)  # one-cycle, 20 epochs, no CBGS, the 7/40 fade, torch's beta1
        cfg, det = _cli("--preset", p, "--head", "trans", "--fusion", "lo")
        assert cfg == resolve_schedule(TrainConfig(epochs=cfg.epochs, schedule=LrSchedule.STEP), det)
    assert preset("lite", "lo", head="trans").lidar.voxel.max_points_per_voxel == 10  # unchanged


@pytest.mark.parametrize("head", ["center", "trans"])
def test_the_zoo_commands_train_what_zoo_train_config_says(head):
    v = variant_named("full_cs" if head == "center" else "trans_full_cs")
    args = build_parser().parse_args(shlex.split(schedule.train_command(v, seed=2, body_epochs=5))[2:])
    cfg = train_config(args, v.config("lite"))
    want = zoo_train_config(v.head, 5, seed=2)
    assert (cfg.schedule, cfg.epochs, cfg.lr, cfg.step, cfg.paste_epochs, cfg.val_every, cfg.seed, cfg.class_balanced) == (
        want.schedule, want.epochs, want.lr, want.step, want.paste_epochs, want.val_every, want.seed, want.class_balanced)
    # At a paper preset the command carries no schedule flags: the official config is the default.
    assert "--lr" not in schedule.train_command(v, "nuscenes" if head == "trans" else "nuscenes_center")


def test_print_recipe_names_each_departure_and_exits(capsys):
    assert main(["train", "--preset", "nuscenes_center", "--fusion", "lo", "--seven-classes", "--epochs", "10",
                 "--no-class-balanced", "--print-recipe"]) == 0
    out = capsys.readouterr().out
    assert "official config: lidar_only/centerpoint_7.py (its own)" in out
    assert "epochs: 10 (official 20): set by --epochs" in out and "CBGS: no (official yes): set by --no-class-balanced" in out
    assert main(["train", "--preset", "lite", "--fusion", "full", "--print-recipe"]) == 0
    out = capsys.readouterr().out
    assert "CBGS: no (official yes): the lite preset" in out and "paste radar: yes (official no): a pasted object" in out


@pytest.mark.parametrize("head", ["center", "trans"])
def test_velocity_weight_reaches_the_box_loss_and_the_recipe(head, capsys):
    base = preset("lite", "full", head=head)
    config = base.with_velocity_weight(1.0)
    def weights(c):
        return (c.trans_head if head == "trans" else c.head).code_weights
    assert base.velocity_weight == 0.2 and config.velocity_weight == 1.0
    assert weights(config)[8:] == (1.0, 1.0) and weights(config)[:8] == weights(base)[:8]
    assert main(["train", "--preset", "lite", "--head", head, "--fusion", "full", "--velocity-weight", "1",
                 "--print-recipe"]) == 0
    assert "velocity weight: 1 (official 0.2): set by --velocity-weight" in capsys.readouterr().out


def test_train_without_out_is_one_line(caplog):
    assert main(["train", "--preset", "tiny"]) == 2
    assert "--out is required" in caplog.text


def test_design_doc_shows_the_tables():
    text = DESIGN.read_text()
    for line in schedule.official_table() + schedule.recipe_table():
        assert line in text, f"docs/design.md lacks (regenerate from lirafusion/zoo/schedule.py): {line}"


def test_an_unknown_gt_velocity_trains_toward_zero_at_the_normal_weight():
    # The official loader sets NaN velocities to 0 and trains them; so do both heads' targets.
    from lirafusion.model.center_head import CenterHead
    from lirafusion.model.detector import build_detector
    from lirafusion.model.inputs import GtBoxes

    box = torch.tensor([[2.0, -3.0, -1.0, 4.0, 1.8, 1.5, 0.3, float("nan"), float("nan")]])
    gt = GtBoxes(box, torch.tensor([0]))
    center = build_detector(preset("tiny", "lo"))
    head = next(m for m in center.modules() if isinstance(m, CenterHead))
    (t, *_) = head.targets([gt], 16, 16, torch.device("cpu"))
    assert t.num_objects == 1 and (t.box[0, 0, -2:] == 0).all()
    torch.testing.assert_close(t.weight[0, 0], head.code_weights)
    trans = build_detector(preset("tiny", "lo", head="trans")).head
    tt = trans.targets(gt, torch.device("cpu"))
    assert (tt.codes[0, 8:] == 0).all() and torch.equal(tt.weights[0], trans.code_weights)


def test_the_budgeted_protocol_runs_every_fine_tune_after_its_source():
    runs = schedule.protocol_runs()
    finetunes = [(r.variant.name, r.seed) for r in runs if r.stage is schedule.Stage.FINETUNE]
    assert finetunes == list(schedule.PROTOCOL_ORDER)
    assert [r.seed for r in runs if r.stage is schedule.Stage.PRETRAIN] == [0, 1, 2]
    seen = set()
    parser = build_parser()
    for r in runs:
        args = parser.parse_args(shlex.split(r.command())[2:])
        assert args.out == f"runs/{r.name}" and args.epochs == r.epochs and args.seed == r.seed
        assert args.decay_epochs == [r.epochs - schedule.FINAL_EPOCHS]  # ends annealed
        if r.stage is schedule.Stage.PRETRAIN:
            assert r.variant.name == "lo" and args.init_from is None
        else:
            assert r.source.name in seen and args.init_from == f"runs/{r.source.name}"
            assert r.source.seed == r.seed  # the same seed: the same data order as its source and the control
            want = "trans_lo" if r.variant.name == "futr3d_lr" else schedule.PRETRAIN_NAME
            assert r.source.name == (want if r.seed == 0 else f"{want}-seed{r.seed}")
        seen.add(r.name)
    # The control: lo continued from its pretrain exactly as every other variant is fine-tuned.
    lo0, early0 = (next(r for r in runs if (r.variant.name, r.seed, r.stage) == (n, 0, schedule.Stage.FINETUNE))
                   for n in ("lo", "early"))
    assert lo0.command().replace("--fusion lo", "--fusion early").replace("--out runs/lo", "--out runs/early") == (
        early0.command())


def test_the_committed_queue_is_the_protocols():
    assert schedule.QUEUE_FILE.read_text() == schedule.protocol_queue_text()
