"""Zoo checkpoints: publishing a run and reproducing its committed metrics with `main.py eval --checkpoint`."""

from __future__ import annotations

import json
import shutil

import pytest
from drive_factory import write_tiny_dataset

from commands import main
from lirafusion.config import FusionMode, GateMode, preset
from lirafusion.train import TrainConfig, train
from lirafusion.zoo import VARIANTS, publish, variant_for

pytestmark = pytest.mark.usefixtures("one_thread")


def test_variants_cover_the_app_toggles():
    assert {v.name for v in VARIANTS} == {"lo", "early", "middle_cs", "middle_cc", "full_cs", "full_cc"}
    assert variant_for("full", "channel_constant").name == "full_cc"
    assert variant_for(FusionMode.EARLY, GateMode.CHANNEL_CONSTANT).name == "early"  # no gates in early
    assert variant_for("full", "channel_specific").name == "full_cs"  # never the extra radar-dropout model
    from lirafusion.zoo import EXTRA_VARIANTS, train_command

    assert train_command(EXTRA_VARIANTS[0]).endswith("--radar-dropout 0.25 --out runs/full_cs_radar_dropout")
    assert "--epochs 3 --bf16 --seed 0" in train_command(VARIANTS[0])
    with pytest.raises(ValueError):
        publish("/nonexistent", "bogus")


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
    from lirafusion.report import build_report

    text, results = build_report(tmp_path / "zoo", root, drive.version)
    assert "| middle_cc |" in text and "radar on vs off" in text
    # Named and laid out as the paper's tables, the published rows quoted beside ours.
    assert "## Table I: NDS, mAP and AP per class (CenterHead, 10 classes)" in text
    assert all(f"## Table {n}:" in text for n in ("IV", "V", "VI", "VIII"))
    assert "## Table VII:" not in text  # none of its variants is in this zoo
    assert "| *paper* CenterPoint-7 | LO | 69.41 | 61.38 |" in text and "not reachable" not in text
    on = results["variants"]["middle_cc"]["radar_on"]["overall"]
    assert on["nd_score"] == pytest.approx(committed["NDS"], abs=1e-6)
    assert results["variants"]["middle_cc"]["latency_ms"]["total"] > 0
    assert results["variants"]["middle_cc"]["latency_ms_bf16"]["total"] > 0
    assert results["variants"]["middle_cc"]["difference_to_committed"] <= 1e-6
    assert "## Reproduction" in text
    # A second report over the unchanged checkpoint keeps its accuracy numbers instead of re-running it.
    import lirafusion.report as report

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
    from lirafusion.report import _paper_comparison

    def entry(nds, m):
        return {"radar_on": {"overall": {"nd_score": nds, "mean_ap": m}}}

    variants = {"lo": entry(0.40, 0.30), "full_cs": entry(0.425, 0.31)}
    lines = "\n".join(_paper_comparison(variants))  # CenterHead: Table II, LiRaFusion over CenterPoint-7
    assert "| full_cs | +2.50 | +1.00 |" in lines and "Table II" in lines and "+2.75 NDS, +3.80 mAP" in lines
    transhead = "\n".join(_paper_comparison(variants, "TransHead"))  # Table I, over FUTR3D-LO
    assert "Table I:" in transhead and "+0.95 NDS, +0.72 mAP" in transhead
    assert _paper_comparison({"full_cs": entry(0.4, 0.3)}) == []
