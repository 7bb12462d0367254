"""The report's radar Doppler read-out section (`readout_section`): rendered from results dicts (model and
model + read-out rows, paired deltas, the LiDAR-only label, no section without read-out numbers), the
previous JSON's shape check, and `build_report` computing it for CenterHead seeds only, from the same
forward pass, and caching it by the seed's fingerprint (a seed cached before the read-out gets it alone)."""

from __future__ import annotations

import copy
import json

import pytest
from test_report_seeds import TRAINED, _results, _section

from lirafusion.errors import DataFileError
from lirafusion.zoo import report
from lirafusion.zoo.report import READOUT, READOUT_TITLE, check_previous, render

pytestmark = pytest.mark.usefixtures("one_thread")


def _readout(nds: float, ave: float, car_aoe: float, boxes: int = 200, decided: int = 100, flipped: int = 10) -> dict:
    return {"overall": {"nd_score": nds, "mean_ap": 0.30, "tp_errors": {"vel_err": ave, "orient_err": 0.4},
                        "label_tp_errors": {"car": {"vel_err": ave - 0.1, "orient_err": car_aoe}}},
            "boxes": boxes, "decided": decided, "flipped": flipped}


def _with_readout() -> dict:
    v = copy.deepcopy(TRAINED)
    for name in ("full_cs", "lo"):  # the model's car errors (the shared fixture has the means only)
        v[name]["seeds"]["0"]["radar_on"]["overall"]["label_tp_errors"] = {"car": {"vel_err": 1.7, "orient_err": 0.8}}
    v["full_cs"]["seeds"]["0"][READOUT] = _readout(0.47, 1.00, 0.30)
    v["full_cs"]["seeds"]["1"] = {**copy.deepcopy(v["full_cs"]["seeds"]["0"]), READOUT: _readout(0.49, 1.20, 0.32, decided=120)}
    v["lo"]["seeds"]["0"][READOUT] = _readout(0.44, 1.50, 0.35)
    return v


def _rows(text: str) -> dict[str, list[str]]:
    section = _section(text, READOUT_TITLE)
    out = {}
    for line in section.splitlines():
        if line.startswith("| ") and not line.startswith("| variant"):
            cells = [c.strip() for c in line.strip("|").split("|")]
            out[cells[0]] = cells[1:]
    return out


def test_section_pairs_each_model_with_its_read_out():
    text = render(_results(_with_readout()))
    rows = _rows(text)
    assert "not in the paper" in READOUT_TITLE and "off by default" in _section(text, READOUT_TITLE)
    # Model rows: its radar-on numbers (both seeds NDS 0.43, mAVE 0.5, car AOE 0.8), no deltas.
    assert rows["full_cs"][:7] == ["LR", "43.00 ± 0.00", "31.00 ± 0.00", "0.500 ± 0.000", "1.700 ± 0.000",
                                   "0.500 ± 0.000", "0.800 ± 0.000"]
    assert rows["full_cs"][7:] == ["-"] * 5 + ["2"]
    # Read-out rows: mean ± std over the two seeds, deltas paired per seed (NDS +4 and +6 points).
    r = rows["full_cs + radar read-out"]
    assert r[:5] == ["LR", "48.00 ± 1.41", "30.00 ± 0.00", "1.100 ± 0.141", "1.000 ± 0.141"]
    assert r[7] == "+5.00 ± 1.41" and r[8] == "+0.600 ± 0.141" and r[9] == "-0.490 ± 0.014"
    assert r[10:] == ["55.0 ± 7.1", "5.0 ± 0.0", "2"]  # 100 and 120 of 200 decided; 10 of 200 turned in both
    # A LiDAR-only model with the read-out is a LiDAR + radar system, and says so.
    assert rows["lo"][0] == "LO" and rows["lo + radar read-out (LiDAR + radar)"][0] == "LR"
    assert "trans_full_cs" not in rows  # no read-out numbers: no row


def test_seeds_without_the_read_out_are_left_out_of_its_rows():
    v = _with_readout()
    v["full_cs"]["seeds"]["1"].pop(READOUT)
    rows = _rows(render(_results(v)))
    assert rows["full_cs + radar read-out"][1] == "47.00" and rows["full_cs"][-1] == "1"


def test_no_read_out_numbers_no_section():
    assert READOUT_TITLE not in render(_results())


@pytest.mark.parametrize("bad, where", [
    ([], f"variants.full_cs.seeds.0.{READOUT}"),
    ({"boxes": 1, "decided": 1, "flipped": 0}, f"variants.full_cs.seeds.0.{READOUT}"),
    ({**_readout(0.4, 1.0, 0.3), "decided": "many"}, f"variants.full_cs.seeds.0.{READOUT}.decided"),
])
def test_previous_json_with_a_damaged_read_out_is_refused(bad, where, tmp_path):
    doc = _results(_with_readout())
    doc["variants"]["full_cs"]["seeds"]["0"][READOUT] = bad
    with pytest.raises(DataFileError, match=f"{where} is not"):
        check_previous(doc, tmp_path / "RESULTS.json")
    check_previous(_results(_with_readout()), tmp_path / "RESULTS.json")  # the good one passes


def test_build_report_reads_out_center_head_seeds_once_and_caches_it(tmp_path, monkeypatch):
    from drive_factory import write_tiny_dataset

    from lirafusion.config import preset
    from lirafusion.model.checkpoint import save_checkpoint
    from lirafusion.model.detector import build_detector

    root, drive = write_tiny_dataset(tmp_path / "data", n_scenes=2, n_keyframes=2, scene_names=["scene-0061", "scene-0103"])
    zoo = tmp_path / "zoo"
    for name, cfg in (("lo", preset("tiny", "lo")), ("trans_full_cs", preset("tiny", "full", head="trans"))):
        save_checkpoint(zoo / name / "model", build_detector(cfg), cfg)
    forwards: list[tuple[str, bool]] = []
    real_predict = report.predict

    def counting_predict(model, *args, radar_enabled=True, **kw):
        forwards.append((model.config.head_kind.value, radar_enabled))
        return real_predict(model, *args, radar_enabled=radar_enabled, **kw)

    monkeypatch.setattr(report, "predict", counting_predict)
    monkeypatch.setattr(report, "latency_ms", lambda *a, **k: {"total": 10.0})
    text, results = report.build_report(zoo, root, drive.version)
    lo = results["variants"]["lo"]["seeds"]["0"]
    assert READOUT in lo and READOUT not in lo["radar_on"]  # moved out of the radar-on metrics
    assert lo[READOUT]["boxes"] > 0 and lo[READOUT]["overall"]["mean_ap"] == lo["radar_on"]["overall"]["mean_ap"]
    assert READOUT not in results["variants"]["trans_full_cs"]["seeds"]["0"]  # TransHead: not read out
    # One forward for lo (LiDAR-only: no radar-off run), two for trans_full_cs: the read-out needs none of its own.
    assert sorted(forwards) == [("center", True), ("trans", False), ("trans", True)]
    assert "| lo + radar read-out (LiDAR + radar) | LR |" in _section(text, READOUT_TITLE)
    previous = json.loads(json.dumps(results))
    forwards.clear()
    _, again = report.build_report(zoo, root, drive.version, previous=previous)
    assert forwards == [] and again["variants"]["lo"]["seeds"]["0"][READOUT] == previous["variants"]["lo"]["seeds"]["0"][READOUT]
    # A report written before the read-out: the seed keeps its numbers and gets the read-out alone.
    for e in (previous["variants"]["lo"], previous["variants"]["lo"]["seeds"]["0"]):
        e.pop(READOUT)
    _, again = report.build_report(zoo, root, drive.version, previous=previous)
    assert forwards == [("center", True)]
    got = again["variants"]["lo"]["seeds"]["0"]
    assert got["radar_on"] == previous["variants"]["lo"]["seeds"]["0"]["radar_on"]
    assert _timeless(got[READOUT]) == _timeless(lo[READOUT])  # the same numbers, computed anew


def _timeless(r: dict) -> dict:
    return {**r, "overall": {k: v for k, v in r["overall"].items() if k != "eval_time"}}
