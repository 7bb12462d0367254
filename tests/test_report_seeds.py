"""The report over training seeds (issue "a zoo worth toggling: seeds and error bars"): mean ± std cells with
the seed count, gains with their combined spread, "What the seeds say" checking the paper's orderings with
`seed_stats.separable`, the NDS chart, and `build_report` evaluating and caching every seed folder. Rendered
from synthetic results dicts; the one build runs tiny random-init checkpoints with the evaluation stubbed."""

from __future__ import annotations

import json
import logging

import matplotlib.image
import pytest

from lirafusion.zoo import report
from lirafusion.classes import CLASSES
from lirafusion.eval.breakdowns import DISTANCE_BANDS, band_name
from lirafusion.zoo.report import render, untrained_entry, write_nds_chart
from lirafusion.zoo.variants import KNOWN_VARIANTS

pytestmark = pytest.mark.usefixtures("one_thread")

TP = ("trans_err", "scale_err", "orient_err", "vel_err", "attr_err")
NEAR, FAR = band_name(*DISTANCE_BANDS[0]), band_name(*DISTANCE_BANDS[-1])
PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"


def _metrics(nds: float, m: float) -> dict:
    return {"nd_score": nds, "mean_ap": m, "mean_dist_aps": {c: m for c in CLASSES},
            "tp_errors": {k: 0.5 for k in TP}, "classes": list(CLASSES)}


def _seed(nds: float, m: float, rain: float = 0.0, far: float = 0.0, radar: bool = True) -> dict:
    """One seed's entry: every metric at nds / m, the rain subset `rain` higher, the far band `far` higher."""
    on = {"overall": _metrics(nds, m),
          "by_distance": {band_name(a, b): _metrics(nds, m) for a, b in DISTANCE_BANDS[:-1]}
          | {FAR: _metrics(nds + far, m + far)},
          "by_weather": {"clear": _metrics(nds, m), "rain": _metrics(nds + rain, m + rain)}}
    e = {"radar_on": on, "num_frames": 8, "evaluated": "2026-01-01 00:00 UTC", "threads": 1, "fingerprint": "x",
         "difference_to_committed": 0.0, "committed_other_data": None}
    if radar:
        e["radar_off"] = on
    return e


def _variant(head: str, seeds: list[dict], sensor: str = "LR") -> dict:
    """A variant entry as build_report writes it: seed 0's fields on top, every seed under `seeds`."""
    return {**seeds[0], "head": head, "sensor": sensor, "classes": list(CLASSES),
            "latency_ms": {"total": 100.0, "head": 10.0}, "latency_ms_bf16": {"total": 50.0},
            "seeds": {str(k): s for k, s in enumerate(seeds)}}


def _many(head: str, nds: list[float], maps: list[float], rain=None, far=None, sensor: str = "LR") -> dict:
    n = len(nds)
    rain, far = rain or [0.0] * n, far or [0.0] * n
    return _variant(head, [_seed(a, b, r, f, sensor == "LR") for a, b, r, f in zip(nds, maps, rain, far)], sensor)


T, C = "TransHead", "CenterHead"
TRAINED = {
    # Three seeds, one NDS point of std each.
    "trans_lo": _many(T, [0.30, 0.31, 0.29], [0.20, 0.21, 0.19], sensor="LO"),
    # Five points above trans_lo everywhere, radar gaining more in rain and far away (per seed).
    "trans_full_cs": _many(T, [0.35, 0.36, 0.34], [0.25, 0.26, 0.24], rain=[0.04, 0.05, 0.03], far=[0.06, 0.05, 0.07]),
    # Level with trans_full_cs: nothing to tell them apart.
    "trans_middle_cs": _many(T, [0.345, 0.355, 0.35], [0.245, 0.255, 0.25]),
    "trans_early": _many(T, [0.33], [0.23]),  # one seed
    "trans_full_cc": _many(T, [0.40, 0.41, 0.39], [0.30, 0.31, 0.29]),  # separably above trans_full_cs
    "lo": _many(C, [0.40], [0.30], sensor="LO"),
    "full_cs": _many(C, [0.43], [0.31]),
}


def _results(trained: dict = TRAINED) -> dict:
    return {"dataroot": "/data", "version": "v1.0-trainval", "split": "val", "latency_threads": 2,
            "head": "TransHead/CenterHead", "variants": trained,
            "not_trained": {v.name: untrained_entry(v) for v in KNOWN_VARIANTS if v.name not in trained}}


def _section(text: str, heading: str, level: str = "## ") -> str:
    start = text.index(f"{level}{heading}")
    end = text.find(f"\n{level}", start + len(level))
    return text[start:] if end < 0 else text[start:end]


def _row(section: str, label: str) -> str:
    return next(line for line in section.splitlines() if line.startswith(f"| {label} |"))


def test_cells_are_mean_and_std_over_seeds_with_the_seed_count():
    text = render(_results())
    t1 = _section(text, "Table I:")
    assert "| Method | Sensor | NDS | mAP | Car |" in t1 and t1.splitlines()[4].endswith("| CV | Seeds |")
    assert _row(t1, "trans_full_cs").startswith("| trans_full_cs | LR | 35.00 ± 1.00 | 25.00 ± 1.00 | 25.0 ± 1.0 |")
    assert _row(t1, "trans_full_cs").endswith("| 3 |")
    assert _row(t1, "trans_early") == "| trans_early | LR | 33.00 | 23.00 | " + " | ".join(["23.0"] * 10) + " | 1 |"
    assert _row(t1, "*paper* LiRaFusion").endswith("| 26.7 |  |")  # the paper's rows have no seeds
    t4 = _section(text, "Table IV: runtime and TP errors (TransHead)")
    assert _row(t4, "trans_full_cs") == "| trans_full_cs | LR | 10.0 / 20.0 | " + " | ".join(["0.500 ± 0.000"] * 5) + " | 3 |"
    t8 = _section(text, "Table VIII: gated network design (TransHead)")
    assert _row(t8, "trans_full_cc") == "| trans_full_cc | LR | 40.00 ± 1.00 | 30.00 ± 1.00 | 3 |"
    assert _row(t8, "trans_middle_cc").startswith("| trans_middle_cc | LR | not trained")
    failure = _section(text, "Sensor failure")
    assert "| trans_full_cs | 35.00 ± 1.00 | 35.00 ± 1.00 | 25.00 ± 1.00 | 25.00 ± 1.00 | 0.500 ± 0.000 |" in failure
    # The reproduction table lists every seed's checkpoint.
    repro = _section(text, "Reproduction")
    assert all(f"| trans_full_cs | {k} | 2026-01-01" in repro for k in "012") and "| trans_early | 0 |" in repro


def test_gains_over_lidar_only_carry_the_combined_spread():
    text = render(_results())
    t5 = _section(text, "Table V: mAP by object distance from the ego (TransHead)")
    # trans_full_cs 25 ± 1 over trans_lo 20 ± 1: +5 ± (1 + 1); the far band 31 ± 0 (+11 ± 1).
    assert _row(t5, "trans_full_cs") == ("| trans_full_cs | LR | 25.00 ± 1.00 (+5.00 ± 2.00) | 25.00 ± 1.00 (+5.00 ± 2.00) "
                                         "| 31.00 ± 0.00 (+11.00 ± 1.00) | 3 |")
    assert _row(t5, "FUTR3D-LO (trans_lo)") == "| FUTR3D-LO (trans_lo) | LO | 20.00 ± 1.00 | 20.00 ± 1.00 | 20.00 ± 1.00 | 3 |"
    assert "| trans_early | LR | 23.00 (+3.00) |" in t5  # one seed: the gain without a spread
    t6 = _section(text, "Table VI: by weather (TransHead)")
    # Rain: 35 + (4, 5, 3) = 39 ± 2 over 30 ± 1.
    assert _row(t6, "trans_full_cs").startswith(
        "| trans_full_cs | LR | 35.00 ± 1.00 (+5.00 ± 2.00) | 39.00 ± 2.00 (+9.00 ± 3.00) |")
    gains = _section(text, "Gain over LiDAR-only, here and in the published numbers of the same head (TransHead)")
    assert "| trans_full_cs | +5.00 ± 2.00 | +5.00 ± 2.00 | 3 |" in gains and "| trans_early | +3.00 | +3.00 | 1 |" in gains
    center = _section(text, "Gain over LiDAR-only, here and in the published numbers of the same head (CenterHead)")
    assert "| full_cs | +3.00 | +1.00 | 1 |" in center


def test_what_the_seeds_say_claims_only_what_the_seeds_separate():
    text = render(_results())
    seeds = _section(text, "What the seeds say")
    assert "std_a + std_b" in seeds and "not separable here (1 seed)" in seeds
    trans = _section(seeds, "TransHead", "### ")
    lines = trans.splitlines()

    def line(start: str) -> str:
        (found,) = [s for s in lines if s.startswith(f"- {start}")]
        return found

    assert line("LiRaFusion > LiDAR-only by ≥ 2 NDS points, NDS:").endswith(
        "trans_full_cs > trans_lo by ≥ 2.00 NDS points: +5.00 ± 2.00 NDS points (holds); paper, Table I: +0.95")
    assert "trans_full_cs > trans_lo: +5.00 ± 2.00 mAP points (holds) (no margin on mAP)" in line(
        "LiRaFusion > LiDAR-only by ≥ 2 NDS points, mAP:")
    assert "not separable here (difference 0.00 ≤ combined spread 1.50)" in line("full > middle, NDS:")
    assert line("full > early, NDS:").endswith("trans_full_cs > trans_early: +2.00 NDS points, not separable here "
                                               "(1 seed); paper, Table VII: +0.74")
    assert "(holds)" in line("middle > lo, NDS:")
    assert "not trained (trans_middle_cc)" in line("channel-specific > channel-constant (middle fusion), NDS:")
    reversed_ = line("channel-specific > channel-constant (full fusion; the paper's pair is middle fusion's, this one "
                     "ours only), NDS:")
    assert "-5.00 ± 2.00 NDS points, does not hold" in reversed_ and "(holds)" not in reversed_
    # mAP only where the paper's own mAP orders the pair: its early fusion has a lower mAP than FUTR3D-LO.
    assert any(s.startswith("- early > lo, NDS:") for s in lines) and not any(s.startswith("- early > lo, mAP:") for s in lines)
    assert line("radar helps more in rain, NDS:").startswith(
        "- radar helps more in rain, NDS: trans_full_cs (rain − clear) > trans_lo (rain − clear): +4.00 ± 1.00 NDS "
        "points (holds) (gain over `trans_lo`: +9.00 ± 3.00 in rain, +5.00 ± 2.00 in clear)")
    assert "trans_full_cs (far − near) > trans_lo (far − near): +6.00 ± 1.00 mAP points (holds)" in line(
        "the gain grows with range, mAP:")
    # One seed each on the CenterHead: never a claim.
    center = _section(seeds, "CenterHead", "### ")
    assert "(holds)" not in center and "does not hold" not in center
    assert "full_cs > lo by ≥ 2.00 NDS points: +3.00 NDS points, not separable here (1 seed); paper, Table II: +2.75" in center
    assert "early > lo, NDS: early > lo: not trained (early)" in center


def test_the_chart_is_a_png_and_the_report_links_it_and_the_convergence_figure(tmp_path):
    path = write_nds_chart(_results(), tmp_path / "nds_seeds.png")
    data = path.read_bytes()
    assert data.startswith(PNG_SIGNATURE)
    image = matplotlib.image.imread(path)
    assert image.ndim == 3 and image.shape[0] > 100 and image.shape[1] > 100
    text = render(_results(), chart="nds_seeds.png", convergence="convergence/curves.png")
    assert "![NDS per variant over seeds](nds_seeds.png)" in text and "paper's published NDS" in text
    conv = _section(text, "Convergence study")
    assert "![Convergence study of lo and full_cs](convergence/curves.png)" in conv
    assert "convergence study of `lo` and `full_cs`" in conv
    plain = render(_results())
    assert "## Convergence study" not in plain and "nds_seeds.png" not in plain
    # A report of one head, one seed per variant (a JSON from before seeds) draws as well.
    old = {n: {k: v for k, v in e.items() if k != "seeds"} for n, e in TRAINED.items() if e["head"] == C}
    assert write_nds_chart(_results(old), tmp_path / "old.png").read_bytes().startswith(PNG_SIGNATURE)
    assert "| full_cs | LR | 43.00 | 31.00 |" in render(_results(old))


def test_build_report_evaluates_and_caches_every_seed(tmp_path, monkeypatch, caplog):
    from drive_factory import write_tiny_dataset

    from lirafusion.config import preset
    from lirafusion.model.checkpoint import save_checkpoint
    from lirafusion.model.detector import build_detector

    root, drive = write_tiny_dataset(tmp_path / "data", n_scenes=2, n_keyframes=2, scene_names=["scene-0061", "scene-0103"])
    zoo = tmp_path / "zoo"
    full = preset("tiny", "full", head="trans")
    for folder, cfg in (("trans_full_cs", full), ("trans_full_cs/seed1", full), ("trans_full_cs/seed2", full),
                        ("middle_cc", preset("tiny", "middle", "channel_constant")),
                        ("early/seed1", preset("tiny", "early"))):  # a seed without seed 0: not reported
        save_checkpoint(zoo / folder / "model", build_detector(cfg), cfg)
    evaluated: list[tuple[int, bool]] = []
    latency: list[str] = []

    def fake_evaluate(model, config, frames, tokens, radar_enabled):
        evaluated.append((id(model), radar_enabled))
        m = {**_metrics(0.3 + 0.01 * len(evaluated), 0.2), "classes": list(config.classes)}
        return {"overall": m, "by_distance": {}, "by_weather": {}}

    monkeypatch.setattr(report, "evaluate_variant", fake_evaluate)
    def fake_latency(model, *args, **kwargs):
        latency.append(model.config.head_kind.value)
        return {"total": 10.0}

    monkeypatch.setattr(report, "latency_ms", fake_latency)
    with caplog.at_level(logging.WARNING):
        text, results = report.build_report(zoo, root, drive.version, chart="nds_seeds.png")
    assert "early has seeds [1] but no seed-0 checkpoint" in caplog.text and "early" in results["not_trained"]
    e = results["variants"]["trans_full_cs"]
    assert list(e["seeds"]) == ["0", "1", "2"] and e["seeds"]["2"]["folder"] == "trans_full_cs/seed2"
    assert e["radar_on"] == e["seeds"]["0"]["radar_on"] and e["fingerprint"] == e["seeds"]["0"]["fingerprint"]
    assert len({s["fingerprint"] for s in e["seeds"].values()}) == 3  # each seed's own checkpoint
    assert all("radar_off" in s and "latency_ms" not in s for s in e["seeds"].values())
    assert list(results["variants"]["middle_cc"]["seeds"]) == ["0"]
    assert len(evaluated) == 2 * 4 and sorted(latency) == ["center", "center", "trans", "trans"]  # fp32 + bf16, seed 0 only
    assert "| trans_full_cs | LR | " in text and "± " in _row(_section(text, "Table I:"), "trans_full_cs")
    assert _row(_section(text, "Table I:"), "trans_full_cs").endswith("| 3 |")
    assert "![NDS per variant over seeds](nds_seeds.png)" in text
    previous = json.loads(json.dumps(results))  # as read back from RESULTS.json
    # Unchanged: nothing is evaluated again; a changed seed 1 is, alone.
    evaluated.clear()
    _, again = report.build_report(zoo, root, drive.version, previous=previous)
    assert evaluated == [] and again["variants"]["trans_full_cs"]["seeds"] == previous["variants"]["trans_full_cs"]["seeds"]
    meta = zoo / "trans_full_cs" / "seed1" / "model.json"
    meta.write_text(meta.read_text() + " ")
    _, again = report.build_report(zoo, root, drive.version, previous=previous)
    assert len(evaluated) == 2  # seed 1 radar on and off
    assert again["variants"]["trans_full_cs"]["seeds"]["0"]["radar_on"] == previous["variants"]["trans_full_cs"]["radar_on"]
    # A JSON from before seeds: its variant entry is seed 0's.
    evaluated.clear()
    old = {**previous, "variants": {n: {k: v for k, v in x.items() if k != "seeds"} for n, x in previous["variants"].items()}}
    report.build_report(zoo, root, drive.version, previous=old)
    assert len(evaluated) == 2 * 2  # seeds 1 and 2 of trans_full_cs; both seed 0s kept


def test_report_refuses_a_chart_path_that_is_the_report(tmp_path, caplog):
    from commands import main

    with caplog.at_level(logging.ERROR):
        rc = main(["report", "--out", str(tmp_path / "R.md"), "--chart", str(tmp_path / "R.md")])
    assert rc == 2 and "--chart" in caplog.text and "is an input of this command" in caplog.text
