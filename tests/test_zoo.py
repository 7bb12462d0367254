"""Zoo checkpoints: publishing a run and reproducing its committed metrics with `main.py eval --checkpoint`."""

from __future__ import annotations

import dataclasses
import json
import shlex
import shutil

import pytest
from drive_factory import write_tiny_dataset

from commands import build_parser, main
from lirafusion.config import FusionMode, GateMode, HeadKind, preset
from lirafusion.train import TrainConfig, train
from lirafusion.zoo.schedule import train_command
from lirafusion.zoo.store import checkpoint_dir, publish
from lirafusion.zoo.variants import APP_VARIANTS, BASELINES, KNOWN_VARIANTS, VARIANTS, baseline_variant, heads_for, variant_for

pytestmark = pytest.mark.usefixtures("one_thread")

# name -> (head, fusion, gate, seven classes, the paper's baseline name): the zoo's table (README "Model zoo").
TABLE = {
    "lo": ("center", "lo", "channel_specific", False, None),
    "early": ("center", "early", "channel_specific", False, None),
    "middle_cs": ("center", "middle", "channel_specific", False, None),
    "middle_cc": ("center", "middle", "channel_constant", False, None),
    "full_cs": ("center", "full", "channel_specific", False, None),
    "full_cc": ("center", "full", "channel_constant", False, None),
    "trans_lo": ("trans", "lo", "channel_specific", False, "FUTR3D-LO"),
    "trans_early": ("trans", "early", "channel_specific", False, None),
    "trans_middle_cs": ("trans", "middle", "channel_specific", False, None),
    "trans_middle_cc": ("trans", "middle", "channel_constant", False, None),
    "trans_full_cs": ("trans", "full", "channel_specific", False, None),
    "trans_full_cc": ("trans", "full", "channel_constant", False, None),
    "futr3d_lr": ("trans", "query", "channel_specific", False, "FUTR3D-LR"),
    "ezfusion_lr": ("center", "paint", "channel_specific", False, "EZFusion-LR*"),
    "trans_ezfusion_lr": ("trans", "paint", "channel_specific", False, "EZFusion-LR* (TransHead)"),
    "centerpoint_7": ("center", "lo", "channel_specific", True, "CenterPoint-7"),
}


def test_variants_cover_the_app_toggles():
    assert {v.name for v in VARIANTS} == {"lo", "early", "middle_cs", "middle_cc", "full_cs", "full_cc"}
    assert variant_for("full", "channel_constant").name == "full_cc"
    assert variant_for(FusionMode.EARLY, GateMode.CHANNEL_CONSTANT).name == "early"  # no gates in early
    assert variant_for("full", "channel_specific").name == "full_cs"  # never the extra radar-dropout model
    from lirafusion.zoo.schedule import train_command
    from lirafusion.zoo.variants import EXTRA_VARIANTS

    assert train_command(EXTRA_VARIANTS[0]).endswith("--radar-dropout 0.25 --out runs/full_cs_radar_dropout")
    assert ("--lr 0.0005 --warmup-iters 200 --epochs 10 --decay-epochs 9 --paste-epochs 9 --val-every 10 --seed 2 "
            "--out runs/lo-seed2") in train_command(VARIANTS[0], seed=2, body_epochs=9)
    with pytest.raises(ValueError):
        publish("/nonexistent", "bogus")


def test_the_zoo_table():
    got = {v.name: (v.head.value, v.fusion.value, v.gate.value, v.seven_classes, v.baseline) for v in APP_VARIANTS}
    assert got == TABLE
    assert len({v.name for v in KNOWN_VARIANTS}) == len(KNOWN_VARIANTS)
    assert [v.name for v in VARIANTS] == ["lo", "early", "middle_cs", "middle_cc", "full_cs", "full_cc"]  # committed
    assert [v.baseline for v in BASELINES] == ["FUTR3D-LO", "FUTR3D-LR", "EZFusion-LR*", "EZFusion-LR* (TransHead)",
                                                "CenterPoint-7"]
    assert all(baseline_variant(v.baseline) is v for v in BASELINES)
    with pytest.raises(ValueError, match="no baseline"):
        baseline_variant("PointPillars")


def test_every_head_fusion_gate_and_classes_choice_is_one_variant():
    reached = {}
    for head in HeadKind:
        for fusion in FusionMode:
            for gate in GateMode:
                for seven in (False, True):
                    v = variant_for(fusion, gate, head, seven)
                    assert v in APP_VARIANTS and v.fusion is fusion
                    assert v.head is head or heads_for(fusion) == (v.head,)  # query: the TransHead only
                    assert v.gate is gate or not fusion.middle_fusion
                    assert v.seven_classes == (seven and (v.head, fusion) == (HeadKind.CENTER, FusionMode.LO))
                    reached.setdefault(v.name, set()).add((head, fusion, gate, seven))
    assert set(reached) == {v.name for v in APP_VARIANTS}, "every variant is some choice"
    for v in APP_VARIANTS:  # and its own fields choose it back
        assert variant_for(v.fusion, v.gate, v.head, v.seven_classes) is v
    assert heads_for(FusionMode.QUERY) == (HeadKind.TRANS,) and heads_for("paint") == (HeadKind.CENTER, HeadKind.TRANS)
    assert variant_for("query", "channel_constant").name == "futr3d_lr"  # the CenterHead cannot read query radar
    assert variant_for("full", "channel_constant", "center", seven_classes=True).name == "full_cc"  # no 7-class full


# The one identity rule (`variant_of`), pinned on configs: (preset, fusion, gate, head, seven classes) of the config
# -> the zoo variant it is at its own preset (None: the zoo has none), and whether it is lite's variant of that name.
IDENTITY_TABLE = [
    (("lite", "lo", "channel_specific", "center", False), "lo", True),
    (("lite", "lo", "channel_constant", "center", False), "lo", True),  # no gate outside middle fusion
    (("lite", "early", "channel_constant", "center", False), "early", True),
    (("lite", "full", "channel_constant", "center", False), "full_cc", True),
    (("lite", "middle", "channel_specific", "center", False), "middle_cs", True),
    (("lite", "middle", "channel_constant", "center", False), "middle_cc", True),
    (("lite", "full", "channel_specific", "center", False), "full_cs", True),
    (("lite", "lo", "channel_specific", "trans", False), "trans_lo", True),
    (("lite", "early", "channel_constant", "trans", False), "trans_early", True),
    (("lite", "middle", "channel_constant", "trans", False), "trans_middle_cc", True),
    (("lite", "full", "channel_specific", "trans", False), "trans_full_cs", True),
    (("lite", "query", "channel_constant", "trans", False), "futr3d_lr", True),
    (("lite", "paint", "channel_specific", "center", False), "ezfusion_lr", True),
    (("lite", "paint", "channel_constant", "trans", False), "trans_ezfusion_lr", True),
    (("lite", "lo", "channel_specific", "center", True), "centerpoint_7", True),  # 7 classes
    (("lite", "full", "channel_specific", "center", True), None, False),  # 7-class fusion: no zoo variant
    (("tiny", "lo", "channel_specific", "center", False), "lo", False),  # another preset: lo at tiny, not lite's
    (("tiny", "middle", "channel_constant", "trans", False), "trans_middle_cc", False),
]


@pytest.mark.parametrize("spec, name, is_lite", IDENTITY_TABLE, ids=lambda x: "-".join(map(str, x)) if isinstance(x, tuple) else None)
def test_variant_of_is_the_one_identity_rule(spec, name, is_lite):
    from lirafusion.zoo.variants import variant_named, variant_of

    preset_name, fusion, gate, head, seven = spec
    got = variant_of(preset(preset_name, fusion, gate, seven_classes=seven, head=head))
    assert got.preset == preset_name
    assert (got.variant.name if got.variant is not None else None) == name
    if name is not None:
        assert (got == variant_named(name).identity("lite")) == is_lite
        assert got == variant_named(name).identity(preset_name)  # the variant's own config at that preset


def test_variant_of_compares_classes_as_a_set_and_trained_flags_not_at_all():
    from lirafusion.zoo.variants import EXTRA_VARIANTS, variant_named, variant_of

    cfg = preset("lite", "lo", head="trans")
    shuffled = cfg.replace(trans_head=dataclasses.replace(cfg.trans_head, classes=tuple(reversed(cfg.classes))))
    assert shuffled.classes != cfg.classes and variant_of(shuffled) == variant_of(cfg)
    assert variant_of(shuffled).variant is variant_named("trans_lo")
    # full_cs_radar_dropout differs in how it was trained, not in what it is: its models are full_cs models.
    dropout = EXTRA_VARIANTS[0]
    assert dropout.identity("lite") == variant_named("full_cs").identity("lite")
    assert variant_of(dropout.config("lite")).variant is variant_named("full_cs")
    # The identity tells what it is in one line (publish's and the report's messages).
    assert variant_of(preset("tiny", "middle", "channel_constant")).describe() == (
        "preset tiny, head center, fusion middle, gate channel_constant, 10 classes")
    assert variant_of(preset("lite", "lo", "channel_constant", seven_classes=True)).describe() == (
        "preset lite, head center, fusion lo, 7 classes")


def test_detect_default_checkpoint_goes_by_its_order_and_the_identity_rule(tmp_path, caplog):
    import logging

    from lirafusion.model.checkpoint import save_checkpoint
    from lirafusion.model.detector import build_detector
    from lirafusion.zoo.store import NoZooCheckpoint, default_checkpoint, default_order

    assert [v.name for v in default_order(True)] == ["full_cs", "middle_cs", "full_cc", "middle_cc", "early", "lo"]
    assert [v.name for v in default_order(False)] == ["lo", "early", "middle_cc", "full_cc", "middle_cs", "full_cs"]
    with pytest.raises(NoZooCheckpoint, match="no --checkpoint given and no zoo checkpoint"):
        default_checkpoint(tmp_path, with_radar=True)
    lo, cc = preset("tiny", "lo"), preset("tiny", "middle", "channel_constant")
    save_checkpoint(tmp_path / "lo" / "model", build_detector(lo), lo)
    assert default_checkpoint(tmp_path, with_radar=True) == tmp_path / "lo"  # the only one there
    save_checkpoint(tmp_path / "middle_cs" / "model", build_detector(cc), cc)  # a middle_cc model in middle_cs's place
    with caplog.at_level(logging.WARNING):
        assert default_checkpoint(tmp_path, with_radar=True) == tmp_path / "middle_cs"  # used, with a warning
    assert "gate channel_constant" in caplog.text and "not zoo variant middle_cs" in caplog.text
    assert default_checkpoint(tmp_path, with_radar=False) == tmp_path / "lo"


def test_the_app_backs_a_variant_with_the_users_checkpoint_by_variant_of(tmp_path, caplog):
    import logging

    from app.models import ModelRunner
    from lirafusion.model.checkpoint import save_checkpoint
    from lirafusion.model.detector import build_detector
    from lirafusion.zoo.variants import variant_named

    lo_cc = preset("tiny", "lo", "channel_constant")  # lo has no gate: this is an `lo` model
    save_checkpoint(tmp_path / "user" / "model", build_detector(lo_cc), lo_cc)
    runner = ModelRunner("tiny", checkpoint=tmp_path / "user", zoo_dir=tmp_path / "zoo")
    assert runner.variant_spec(variant_named("lo")).checkpoint.parent == tmp_path / "user"
    assert all(runner.variant_spec(v).checkpoint is None for v in APP_VARIANTS if v.name != "lo")
    seven_full = preset("tiny", "full", seven_classes=True)  # no zoo variant is this model
    save_checkpoint(tmp_path / "seven" / "model", build_detector(seven_full), seven_full)
    with caplog.at_level(logging.WARNING):
        runner = ModelRunner("tiny", checkpoint=tmp_path / "seven", zoo_dir=tmp_path / "zoo")
    assert ("is preset tiny, head center, fusion full, gate channel_specific, 7 classes: no zoo variant is that model"
            in caplog.text)
    assert all(runner.variant_spec(v).checkpoint is None for v in APP_VARIANTS)


def test_backing_and_seed_checkpoints_say_which_checkpoint_backs_a_variant_or_why_none(tmp_path):
    from lirafusion.model.checkpoint import save_checkpoint
    from lirafusion.model.detector import build_detector
    from lirafusion.zoo.store import backing, seed_checkpoints
    from lirafusion.zoo.variants import variant_named

    zoo = tmp_path / "zoo"
    lo, cc = preset("tiny", "lo"), preset("tiny", "middle", "channel_constant")
    for folder, cfg in (("lo", lo), ("lo/seed1", lo), ("lo/seed2", cc), ("lo/seed3", lo), ("middle_cs", cc)):
        save_checkpoint(zoo / folder / "model", build_detector(cfg), cfg)
    (zoo / "lo" / "seed3" / "model.json").write_text("{")
    v = variant_named("lo")
    b = backing(v, "tiny", zoo)
    assert b.checkpoint == zoo / "lo" / "model" and b.note == ""
    assert backing(v, "lite", zoo).checkpoint is None and "is a tiny checkpoint, not lite" in backing(v, "lite", zoo).note
    wrong = backing(variant_named("middle_cs"), "tiny", zoo)  # a middle_cc model in middle_cs's folder
    assert wrong.checkpoint is None and "is middle_cc (preset tiny" in wrong.note and "not middle_cs" in wrong.note
    assert backing(variant_named("early"), "tiny", zoo) == type(b)(variant_named("early"), zoo / "early", None)
    seeds = seed_checkpoints(v, "tiny", zoo, loaded=b.checkpoint)
    assert [(s.seed, s.checkpoint is not None, s.loaded) for s in seeds] == [
        (0, True, True), (1, True, False), (2, False, False), (3, False, False)]
    assert "is middle_cc" in seeds[2].problem and "DataFileError" in seeds[3].problem


def test_untrained_variants_say_how_to_train_them(tmp_path):
    from lirafusion.zoo import schedule

    assert all(checkpoint_dir(v, tmp_path) is None for v in KNOWN_VARIANTS)  # an empty zoo: nothing trained
    # The budgeted protocol's fine-tune, from the committed source a fresh clone has.
    k = schedule.FINETUNE_EPOCHS
    tail = f"--epochs {k} --decay-epochs {k - 1} --paste-epochs {k - 1} --val-every {k}"
    assert train_command(by_name("full_cs")) == (
        "python main.py train --preset lite --fusion full --gate channel_specific --schedule step --lr 0.0005 "
        f"--warmup-iters 200 {tail} --seed 0 --init-from assets/zoo/lo-pretrain --out runs/full_cs")
    assert train_command(by_name("futr3d_lr"), seed=1) == (
        "python main.py train --preset lite --head trans --fusion query --gate channel_specific --schedule step "
        f"--lr 0.0002 --warmup-iters 200 {tail} --seed 1 --init-from assets/zoo/trans_lo/seed1 --out runs/futr3d_lr-seed1")
    assert "--init-from runs/lo-pretrain-seed2 " in train_command(by_name("centerpoint_7"), "tiny", seed=2)
    # The convergence study's form: its length N, then a decayed epoch, from scratch; each head its lr.
    assert train_command(by_name("trans_full_cc"), seed=1, body_epochs=7) == (
        "python main.py train --preset lite --head trans --fusion full --gate channel_constant --schedule step "
        "--lr 0.0002 --warmup-iters 200 --epochs 8 --decay-epochs 7 --paste-epochs 7 --val-every 8 --seed 1 "
        "--out runs/trans_full_cc-seed1")
    parser = build_parser()
    for v in KNOWN_VARIANTS:  # `main.py train` takes every command as it is
        for seed in (0, 2):
            args = parser.parse_args(shlex.split(train_command(v, seed=seed))[2:])
            assert (args.head, args.fusion, args.gate, args.seven_classes, args.out, args.seed) == (
                v.head.value, v.fusion.value, v.gate.value, v.seven_classes, f"runs/{schedule.run_name(v, seed)}", seed)
            assert args.schedule == "step" and args.epochs == k and args.init_from.startswith("assets/zoo/")


def by_name(name):
    return next(v for v in KNOWN_VARIANTS if v.name == name)


def _finished_run(run, cfg):
    """The files `publish` reads of a finished run, without training one."""
    from lirafusion.eval.validation import ValidationResult, write_history
    from lirafusion.model.checkpoint import save_checkpoint
    from lirafusion.model.detector import build_detector
    from lirafusion.run_files import HISTORY_FILE, RUN_LOG

    save_checkpoint(run / "model", build_detector(cfg), cfg, extra={"val": {"epoch": 1}})
    (run / RUN_LOG).write_text("validation epoch 1\n")
    write_history(run / HISTORY_FILE, [ValidationResult(0.1, 0.2, {}, epoch=1, step=1)])
    return run


def test_publish_takes_the_new_names_and_only_their_own_runs(tmp_path):
    run = _finished_run(tmp_path / "run", preset("tiny", "lo"))
    with pytest.raises(ValueError, match="head center, fusion lo, 10 classes, zoo variant trans_lo is preset tiny, head trans"):
        publish(run, "trans_lo", zoo=tmp_path / "zoo")
    with pytest.raises(ValueError, match="7 classes"):
        publish(run, "centerpoint_7", zoo=tmp_path / "zoo")
    with pytest.raises(FileNotFoundError, match="not a finished run"):  # a known name: the run is what is missing
        publish(tmp_path / "nothing", "futr3d_lr", zoo=tmp_path / "zoo")
    seven = _finished_run(tmp_path / "run7", preset("tiny", "lo", seven_classes=True))
    assert checkpoint_dir(by_name("centerpoint_7"), publish(seven, "centerpoint_7", zoo=tmp_path / "zoo").parent)
    assert checkpoint_dir(by_name("lo"), publish(run, "lo", zoo=tmp_path / "zoo").parent)
    assert checkpoint_dir(by_name("trans_lo"), tmp_path / "zoo") is None
    # The zoo now holds tiny models: a model of another preset is refused, whatever its variant.
    other = _finished_run(tmp_path / "run_lite", preset("lite", "lo"))
    with pytest.raises(ValueError, match="the run is a lite model; the zoo .* holds tiny models"):
        publish(other, "lo", zoo=tmp_path / "zoo", seed=1)
    assert not (tmp_path / "zoo" / "lo" / "seed1").exists()


def test_publish_refuses_a_model_whose_preset_is_not_the_committed_zoos(tmp_path, monkeypatch):
    from lirafusion.zoo import store

    monkeypatch.setattr(store, "ZOO_DIR", tmp_path / "zoo")  # stands in for assets/zoo: its preset is ZOO_PRESET
    assert store.zoo_preset(tmp_path / "zoo") == store.ZOO_PRESET == "lite"
    run = _finished_run(tmp_path / "run", preset("tiny", "lo"))
    with pytest.raises(ValueError, match="the run is a tiny model; the zoo .* holds lite models"):
        publish(run, "lo", zoo=tmp_path / "zoo", seed=1)
    assert not (tmp_path / "zoo").exists()


def test_eval_reproduces_published_metrics(tmp_path, monkeypatch):
    root, drive = write_tiny_dataset(tmp_path / "data", n_scenes=2, n_keyframes=4, scene_names=["scene-0061", "scene-0103"])
    cfg = TrainConfig(epochs=2, batch_size=2, workers=0, gt_paste=False, augment=False, val_every=100,
                      train_split="mini_train", val_split="mini_val")
    train(cfg, preset("tiny", "middle", "channel_constant"), root, drive.version, tmp_path / "run")
    folder = publish(tmp_path / "run", "middle_cc", zoo=tmp_path / "zoo")
    out = tmp_path / "m.json"
    rc = main(["eval", "--checkpoint", str(folder), "--dataroot", str(root), "--version", drive.version,
               "--output", str(out)])
    assert rc == 0
    res = json.loads(out.read_text())
    assert res["difference_to_committed"] <= 1e-6
    committed = json.loads((folder / "val_metrics.json").read_text())
    assert res["overall"]["nd_score"] == pytest.approx(committed["NDS"], abs=1e-6)
    # Radar off runs the same checkpoint without radar input (no comparison to the radar-on numbers).
    assert main(["eval", "--checkpoint", str(folder), "--dataroot", str(root), "--version", drive.version,
                 "--radar", "off", "--output", str(out)]) == 0
    assert json.loads(out.read_text())["radar"] == "off"
    # Committed metrics of other data (here: one GT box more) are not compared: like with like only.
    other = tmp_path / "zoo_other" / "middle_cc"
    shutil.copytree(folder, other)
    doc = json.loads((other / "val_metrics.json").read_text())
    doc["metrics"]["num_gt"]["car"] += 1
    (other / "val_metrics.json").write_text(json.dumps(doc))
    assert main(["eval", "--checkpoint", str(other), "--dataroot", str(root), "--version", drive.version,
                 "--output", str(out)]) == 0
    res_other = json.loads(out.read_text())
    assert "difference_to_committed" not in res_other and "car" in res_other["not_compared_to_committed"]
    # Double-flip TTA is an eval option; it is not compared with the plain committed metrics.
    assert main(["eval", "--checkpoint", str(folder), "--dataroot", str(root), "--version", drive.version,
                 "--tta", "--output", str(out)]) == 0
    tta = json.loads(out.read_text())
    assert tta["tta"] is True and "difference_to_committed" not in tta and 0 <= tta["overall"]["nd_score"] <= 1
    # The report renders the paper's tables from the same checkpoint.
    from lirafusion.zoo.report import build_report

    text, results = build_report(tmp_path / "zoo", root, drive.version)
    assert "| middle_cc |" in text and "radar on vs off" in text
    # Named and laid out as the paper's tables, the published rows quoted beside ours.
    assert "## Table II: NDS, mAP and AP per class (CenterHead, 10 classes)" in text
    assert all(f"## Table {n}: " in text and f"({head})" in text for n in ("IV", "V", "VI", "VII", "VIII")
               for head in ("TransHead", "CenterHead"))
    # The zoo's other variants are rows saying how to train them, never numbers.
    assert f"| early | LR | not trained (command: `{train_command(by_name('early'))}`) |" in text
    assert "| FUTR3D-LO (trans_lo) | LO | not trained (command: see Table I) |" in text
    assert results["variants"]["middle_cc"]["head"] == "CenterHead" and "middle_cc" not in results["not_trained"]
    assert "| *paper* CenterPoint-7 | LO | 69.41 | 61.38 |" in text and "not reachable" not in text
    on = results["variants"]["middle_cc"]["radar_on"]["overall"]
    assert on["nd_score"] == pytest.approx(committed["NDS"], abs=1e-6)
    assert results["variants"]["middle_cc"]["latency_ms"]["total"] > 0
    assert results["variants"]["middle_cc"]["latency_ms_bf16"]["total"] > 0
    assert results["variants"]["middle_cc"]["difference_to_committed"] <= 1e-6
    assert "## Reproduction" in text
    # A second report over the unchanged checkpoint keeps its accuracy numbers instead of re-running it.
    import lirafusion.zoo.report as report

    monkeypatch.setattr(report, "evaluate_variant", lambda *a, **k: pytest.fail("unchanged variant re-evaluated"))
    _, again = build_report(tmp_path / "zoo", root, drive.version, previous=results)
    assert again["variants"]["middle_cc"]["radar_on"] == results["variants"]["middle_cc"]["radar_on"]
    assert again["variants"]["middle_cc"]["threads"] == results["variants"]["middle_cc"]["threads"] == 1
    # A variant named to refresh is evaluated anew, and so is a changed checkpoint.
    with pytest.raises(pytest.fail.Exception, match="re-evaluated"):
        build_report(tmp_path / "zoo", root, drive.version, previous=results, refresh=("middle_cc",))
    (folder / "model.json").write_text((folder / "model.json").read_text() + " ")
    with pytest.raises(pytest.fail.Exception, match="re-evaluated"):
        build_report(tmp_path / "zoo", root, drive.version, previous=results)


def test_report_compares_gains_over_lidar_only_with_the_published_ones_of_the_same_head():
    from lirafusion.zoo.report import _paper_comparison

    def entry(nds, m):
        return {"radar_on": {"overall": {"nd_score": nds, "mean_ap": m}}}

    variants = {"lo": entry(0.40, 0.30), "full_cs": entry(0.425, 0.31)}
    lines = "\n".join(_paper_comparison(variants, "CenterHead"))  # Table II, LiRaFusion over CenterPoint-7
    assert "| full_cs | +2.50 | +1.00 |" in lines and "Table II" in lines and "+2.75 NDS, +3.80 mAP" in lines
    trans = {"trans_lo": entry(0.40, 0.30), "trans_full_cs": entry(0.425, 0.31)}
    transhead = "\n".join(_paper_comparison(trans, "TransHead"))  # Table I, over FUTR3D-LO (trans_lo)
    assert "Table I:" in transhead and "+0.95 NDS, +0.72 mAP" in transhead and "| trans_full_cs | +2.50 |" in transhead
    assert _paper_comparison({"full_cs": entry(0.4, 0.3)}, "CenterHead") == []
    assert _paper_comparison(variants, "TransHead") == []  # its LiDAR-only model is trans_lo
