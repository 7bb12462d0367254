"""The report's tables for both heads (issue 15): TransHead models in Table I, CenterHead models in Table II,
each head's Tables IV-VIII, the baselines under the paper's names, untrained variants as rows with their
training command. Rendered from synthetic results dicts (no evaluation), plus one build over tiny random-init
checkpoints with the evaluation stubbed, for what `build_report` itself decides (head, TTA, not trained)."""

from __future__ import annotations

import pytest

from lirafusion.zoo import report
from lirafusion.classes import CLASSES, CLASSES_7
from lirafusion.eval.breakdowns import DISTANCE_BANDS, band_name
from lirafusion.paper_tables import TABLE_I, TABLE_II, TABLE_IV
from lirafusion.zoo.report import _paper_comparison, render, untrained_entry
from lirafusion.zoo.schedule import train_command
from lirafusion.zoo.variants import KNOWN_VARIANTS, variant_named

pytestmark = pytest.mark.usefixtures("one_thread")

TP = ("trans_err", "scale_err", "orient_err", "vel_err", "attr_err")


def _metrics(nds: float, m: float, classes) -> dict:
    return {"nd_score": nds, "mean_ap": m, "mean_dist_aps": {c: m for c in classes},
            "tp_errors": {k: 0.5 for k in TP}, "classes": list(classes)}


def _entry(head: str, nds: float, m: float, sensor: str = "LR", classes=CLASSES) -> dict:
    """A variant's entry as build_report writes it, with every metric at `nds` / `m`."""
    on = {"overall": _metrics(nds, m, classes),
          "by_distance": {band_name(a, b): _metrics(nds, m, classes) for a, b in DISTANCE_BANDS},
          "by_weather": {w: _metrics(nds, m, classes) for w in ("clear", "rain")}}
    e = {"radar_on": on, "num_frames": 8, "evaluated": "2026-01-01 00:00 UTC", "threads": 1, "head": head,
         "sensor": sensor, "classes": list(classes), "latency_ms": {"total": 100.0, "head": 10.0},
         "latency_ms_bf16": {"total": 50.0}, "difference_to_committed": 0.0, "committed_other_data": None}
    if sensor == "LR":
        e["radar_off"] = on
    return e


TRAINED = {
    "trans_lo": _entry("TransHead", 0.30, 0.20, "LO"),
    "trans_full_cs": _entry("TransHead", 0.33, 0.24),
    "futr3d_lr": _entry("TransHead", 0.31, 0.21),
    "lo": _entry("CenterHead", 0.40, 0.30, "LO"),
    "full_cs": _entry("CenterHead", 0.425, 0.31),
    "centerpoint_7": _entry("CenterHead", 0.45, 0.35, "LO", CLASSES_7),
}


def _results(trained: dict = TRAINED) -> dict:
    return {"dataroot": "/data", "version": "v1.0-trainval", "split": "val", "latency_threads": 2,
            "head": "TransHead/CenterHead", "variants": trained,
            "not_trained": {v.name: untrained_entry(v) for v in KNOWN_VARIANTS if v.name not in trained}}


def _section(text: str, heading: str) -> str:
    """The text from a '## heading' to the next '## '."""
    start = text.index(f"## {heading}")
    end = text.find("\n## ", start + 3)
    return text[start:] if end < 0 else text[start:end]


def test_each_head_gets_its_own_main_table_with_that_heads_paper_rows():
    text = render(_results())
    assert "The data is simulated" in text
    t1 = _section(text, "Table I: NDS, mAP and AP per class (TransHead, 10 classes)")
    t2 = _section(text, "Table II: NDS, mAP and AP per class (CenterHead, 10 classes)")
    assert text.index("## Table I:") < text.index("## Table II:")  # the paper's main head first
    # TransHead models and the published TransHead rows in Table I, the CenterHead ones in Table II.
    assert "| trans_full_cs | LR | 33.00 | 24.00 | 24.0 |" in t1 and "| full_cs |" not in t1
    assert "| full_cs | LR | 42.50 | 31.00 | 31.0 |" in t2 and "trans_full_cs" not in t2
    assert "| *paper* LiRaFusion | LR | 66.69 | 60.11 | 85.6 | 82.2 |" in t1
    assert "| *paper* LiRaFusion | LR | 72.16 | 65.18 | 86.8 | 79.4 |" in t2 and "66.69" not in t2
    assert "| Method | Sensor | NDS | mAP | Car | Ped | Bicycle | Bus | Barrier | TC | Truck | Trailer | Moto | CV |" in t1
    # The baselines under the paper's names, in their head's table.
    assert "| FUTR3D-LO (trans_lo) | LO | 30.00 |" in t1 and "| FUTR3D-LR (futr3d_lr) | LR | 31.00 |" in t1
    assert "| CenterPoint-7 (centerpoint_7) | LO | 45.00 | 35.00 | 35.0 | 35.0 |" in t2
    # CenterPoint-7 predicts 7 of the 10 columns; the others are '-', not 0.
    cp7 = next(line for line in t2.splitlines() if line.startswith("| CenterPoint-7 (centerpoint_7)"))
    assert cp7.count("| - ") == 3
    assert "`centerpoint_7` 7" in t2 and "Ours are without TTA." in t2 and "Ours are without TTA." not in t1


def test_the_baselines_paper_rows_print_the_published_values():
    text = render(_results())
    t1 = _section(text, "Table I:")
    t2 = _section(text, "Table II:")
    t4 = _section(text, "Table IV: runtime and TP errors (TransHead)")
    assert ("| *paper* FUTR3D-LR | LR | 65.37 | 58.08 | 83.8 | 81.2 | 49.8 | 65.4 | 60.4 | 60.6 | 51.0 | 41.0 | 65.1 "
            "| 22.6 |") in t1
    assert ("| *paper* EZFusion-LR* | LR | 65.77 | 59.24 | 84.6 | 81.7 | 47.3 | 69.1 | 62.0 | 65.7 | 52.2 | 39.7 "
            "| 66.9 | 23.3 |") in t1
    # Table II has no barrier, traffic cone or construction vehicle: '-' under ours.
    assert "| *paper* EZFusion-LR* | LR | 69.85 | 61.85 | 86.0 | 79.1 | 43.6 | 70.3 | - | - | 57.4 | 35.6 | 60.8 | - |" in t2
    assert "| *paper* FUTR3D-LR | LR | 5.6 (RTX A6000) | 0.347 | 0.267 | 0.308 | 0.256 | 0.189 |" in t4
    assert "| *paper* EZFusion-LR* | LR | 5.9 (RTX A6000) | 0.342 | 0.266 | 0.315 | 0.267 | 0.196 |" in t4
    assert [r.method for r in TABLE_I.rows] == ["FUTR3D-LO", "FUTR3D-LR", "EZFusion-LR*", "LiRaFusion"]
    assert [r.method for r in TABLE_II.rows] == ["CenterPoint-7", "EZFusion-LR*", "LiRaFusion"]
    assert [r.method for r in TABLE_IV.rows] == ["FUTR3D-LO", "FUTR3D-LR", "EZFusion-LR*", "LiRaFusion"]


def test_tables_iv_to_viii_exist_for_both_heads_against_the_transhead_rows():
    text = render(_results())
    for head in ("TransHead", "CenterHead"):
        for n in ("IV", "V", "VI", "VII", "VIII"):
            # Exactly one such table per head, quoting the paper's TransHead rows for either.
            (section,) = [s for s in text.split("\n## ") if s.startswith(f"Table {n}:") and s.splitlines()[0].endswith(f"({head})")]
            note = section.split(f"*paper*: Table {n}, ")[1].splitlines()[0]
            assert "TransHead" in note and "*paper* CenterPoint-7" not in section, (n, head)
    assert "TransHead rows" in text.split("## Table II:")[0].splitlines()[-2]  # the CenterHead note before Table II
    # Gains over each head's own LiDAR-only model.
    tv_trans = _section(text, "Table V: mAP by object distance from the ego (TransHead)")
    tv_center = _section(text, "Table V: mAP by object distance from the ego (CenterHead)")
    assert "| trans_full_cs | LR | 24.00 (+4.00) |" in tv_trans and "`trans_lo`" in tv_trans
    assert "| full_cs | LR | 31.00 (+1.00) |" in tv_center
    assert "| *paper* LiRaFusion | LR | 74.14 (+0.28) |" in tv_trans and "| *paper* LiRaFusion | LR | 74.14 (+0.28) |" in tv_center
    # A 7-class model gets no gain over a 10-class one.
    assert "| CenterPoint-7 (centerpoint_7) | LO | 35.00 |" in tv_center
    t7 = _section(text, "Table VII: ablation of the fusion modules (TransHead)")
    assert "| FUTR3D-LO (trans_lo) | LO | 30.00 | 20.00 | 0.500 | 20.0 |" in t7
    assert "| *paper* LiRaFusion-middle | LR | 66.59 | 59.45 | 0.241 | 85.3 |" in t7


def test_untrained_variants_are_rows_with_their_command_never_numbers():
    text = render(_results())
    t1 = _section(text, "Table I:")
    t2 = _section(text, "Table II:")
    for name in ("trans_early", "trans_middle_cc", "trans_ezfusion_lr"):
        assert f"not trained (command: `{train_command(variant_named(name))}`)" in t1, name
    assert f"| EZFusion-LR* (trans_ezfusion_lr) | LR | not trained (command: `{train_command(variant_named('trans_ezfusion_lr'))}`)" in t1
    assert f"| early | LR | not trained (command: `{train_command(variant_named('early'))}`) |" in t2
    assert "| EZFusion-LR* (ezfusion_lr) | LR | not trained" in t2
    assert "--head trans" not in t2 and "trans_early" not in t2
    # The other tables point to the main table's command; the ablations list their untrained rows too.
    t8 = _section(text, "Table VIII: gated network design (TransHead)")
    assert "| trans_middle_cc | LR | not trained (command: see Table I) |  |" in t8
    assert "| middle_cc | LR | not trained (command: see Table II) |  |" in _section(text, "Table VIII: gated network design (CenterHead)")
    # Untrained models have no rows in the measured-only sections.
    assert "trans_early" not in _section(text, "Latency per frame") and "trans_early" not in _section(text, "Sensor failure")


def test_an_old_report_json_renders_its_centerhead_models_as_before():
    # Entries without `head` and no `not_trained`: an earlier report's JSON (every model a CenterHead then).
    old = {n: {k: v for k, v in e.items() if k != "head"} for n, e in TRAINED.items() if e["head"] == "CenterHead"}
    text = render({**_results(old), "head": "CenterHead", "not_trained": None})
    assert "## Table II: NDS, mAP and AP per class (CenterHead, 10 classes)" in text
    assert "TransHead" not in _section(text, "Table II:").splitlines()[0] and "## Table I:" not in text
    assert "not trained (command" not in text


def test_gain_sections_compare_each_head_with_its_own_published_gain():
    variants = {"lo": _entry("CenterHead", 0.40, 0.30, "LO"), "full_cs": _entry("CenterHead", 0.425, 0.31)}
    lines = "\n".join(_paper_comparison(variants, "CenterHead"))
    assert "| full_cs | +2.50 | +1.00 |" in lines and "Table II" in lines and "+2.75 NDS, +3.80 mAP" in lines
    trans = {"trans_lo": _entry("TransHead", 0.30, 0.20, "LO"), "futr3d_lr": _entry("TransHead", 0.31, 0.21)}
    lines = "\n".join(_paper_comparison(trans, "TransHead"))
    assert "Table I:" in lines and "+0.95 NDS, +0.72 mAP" in lines and "| FUTR3D-LR (futr3d_lr) | +1.00 | +1.00 |" in lines
    assert _paper_comparison(variants, "TransHead") == []  # no trans_lo: nothing to compare with
    with_cp7 = {**variants, "centerpoint_7": _entry("CenterHead", 0.45, 0.35, "LO", CLASSES_7)}
    lines = "\n".join(_paper_comparison(with_cp7, "CenterHead"))
    assert "centerpoint_7 |" not in lines and "Not compared: `centerpoint_7`" in lines
    text = render(_results())
    assert "(TransHead)\n" in text and "## Gain over LiDAR-only, here and in the published numbers of the same head (TransHead)" in text
    assert "## Gain over LiDAR-only, here and in the published numbers of the same head (CenterHead)" in text


def test_build_report_takes_each_models_head_from_its_config_and_lists_the_untrained(tmp_path, monkeypatch):
    from drive_factory import write_tiny_dataset

    from lirafusion.config import preset
    from lirafusion.model.checkpoint import save_checkpoint
    from lirafusion.model.detector import build_detector

    root, drive = write_tiny_dataset(tmp_path / "data", n_scenes=2, n_keyframes=2, scene_names=["scene-0061", "scene-0103"])
    for name, cfg in (("trans_full_cs", preset("tiny", "full", head="trans")), ("middle_cc", preset("tiny", "middle", "channel_constant"))):
        save_checkpoint(tmp_path / "zoo" / name / "model", build_detector(cfg), cfg)
    asked: list[tuple[str, bool]] = []

    class _Stub:
        def __init__(self, classes):
            self.classes = classes

        def to_dict(self):
            m = _metrics(0.3, 0.2, self.classes)
            return {"overall": m, "by_distance": {}, "by_weather": {}}

    def fake_predict(model, frames, tokens, inputs, batch_size, radar_enabled=True, progress=True, tta=False):
        asked.append((model.config.head_kind.value, tta))
        return [], {}

    monkeypatch.setattr(report, "predict", fake_predict)
    monkeypatch.setattr(report, "breakdowns", lambda frames, preds, config: _Stub(config.classes))
    monkeypatch.setattr(report, "latency_ms", lambda *a, **k: {"total": 10.0})
    text, results = report.build_report(tmp_path / "zoo", root, drive.version)
    assert results["variants"]["trans_full_cs"]["head"] == "TransHead"
    assert results["variants"]["middle_cc"]["head"] == "CenterHead"
    assert results["head"] == "TransHead/CenterHead"
    assert ("trans", False) in asked and ("center", False) in asked and not any(tta for _, tta in asked)  # never TTA
    assert set(results["not_trained"]) == {v.name for v in KNOWN_VARIANTS} - {"trans_full_cs", "middle_cc"}
    assert results["not_trained"]["futr3d_lr"] == {"head": "TransHead", "sensor": "LR",
                                                   "command": train_command(variant_named("futr3d_lr"))}
    assert "| trans_full_cs | LR | 30.00 | 20.00 |" in _section(text, "Table I:")
    assert "| middle_cc | LR | 30.00 | 20.00 |" in _section(text, "Table II:")


def test_report_refuses_a_misspelt_fresh_name_before_evaluating(tmp_path, caplog):
    import logging

    from commands import main

    with caplog.at_level(logging.ERROR):
        rc = main(["report", "--out", str(tmp_path / "R.md"), "--fresh", "trans_ful_cs"])
    assert rc == 2 and "--fresh trans_ful_cs: not a zoo variant" in caplog.text
    assert not (tmp_path / "R.md").exists()
