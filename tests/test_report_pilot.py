"""The report's pilot sections (issue 23): each pilot run of `schedule.PILOT_RUNS` beside the committed zoo run it
is read against, its Δ against that variant's seed std, the shape pilots' NDS curve with core-seconds per epoch,
and full_cs from scratch against its fine-tuned twin and lo. Built from tiny records written with the project's
own writers (ValidationResult, write_history, the queue's pilot.json); no training, no evaluation."""

from __future__ import annotations

import gzip
import json
import shlex
import statistics

import pytest

from lirafusion.errors import DataFileError
from lirafusion.eval.validation import ValidationResult, write_history
from lirafusion.files import atomic_write_json
from lirafusion.zoo import report, schedule
from lirafusion.zoo.queue import PILOT_PREFIX, PILOT_RECORD
from lirafusion.zoo.report import ONE_SEED_NOISE, pilot_results, render_pilot

LINES = {p.name: p for p in schedule.PILOT_RUNS}
TP = ("trans_err", "scale_err", "orient_err", "vel_err", "attr_err")


def _metrics(nds: float, m: float = 0.3, aoe: float = 0.9, ave: float = 1.2, car_ave: float = 2.0,
             rare: float = 0.04, samples: int = 480) -> dict:
    aps = {c: m for c in ("car", "truck", "pedestrian")} | {c: rare for c in report.RARE_CLASSES}
    tp = {k: 0.5 for k in TP} | {"orient_err": aoe, "vel_err": ave}
    return {"nd_score": nds, "mean_ap": m, "mean_dist_aps": aps, "tp_errors": tp,
            "label_tp_errors": {"car": {k: 0.5 for k in TP} | {"vel_err": car_ave}},
            "num_samples": samples, "num_gt": {"car": 100, "bicycle": 7}}


def _write_val(folder, epoch: int = 3, history: list[float] | None = None, **kw) -> None:
    folder.mkdir(parents=True, exist_ok=True)
    metrics = _metrics(**kw)
    ValidationResult(metrics["mean_ap"], metrics["nd_score"], metrics, 1, epoch, 280 * epoch).write(
        folder / "val_metrics.json")
    if history is not None:
        write_history(folder / "metrics.json", [ValidationResult(0.1, n, _metrics(n), 1, e, 280 * e)
                                                for e, n in enumerate(history, 1)])


def zoo_run(zoo, name: str, seed: int = 0, warm: bool = True, **kw) -> None:
    """A committed protocol run (a fine-tune records its --init-from in train_config.json, as train.py does)."""
    folder = zoo / name if seed == 0 else zoo / name / f"seed{seed}"
    _write_val(folder, **kw)
    atomic_write_json(folder / "train_config.json",
                      {"train": {"epochs": kw.get("epoch", 3), "seed": seed}, "init_from": {"source": "x"} if warm else None})


def pilot_run(pilot_dir, name: str, log: str | None = None, gz: bool = False, **kw) -> None:
    """A landed pilot, as `Queue._land_pilot` writes it: pilot.json (last), val_metrics.json, the history, a log."""
    line = LINES[name]
    folder = pilot_dir / name
    _write_val(folder, **kw)
    pretrain = line.variant == schedule.PRETRAIN_NAME
    if log is not None:
        if gz:
            (folder / "train.log.gz").write_bytes(gzip.compress(log.encode(), mtime=0))
        else:
            (folder / "train.log").write_text(log)
    atomic_write_json(folder / PILOT_RECORD, {"name": name, "variant": "lo" if pretrain else line.variant,
                                             "stage": "pretrain" if pretrain else "finetune", "seed": line.seed,
                                             "flags": shlex.split(line.flags)}, indent=2)


def _log(epoch_s: list[float], start_minute: int = 10) -> str:
    lines = ["2026-12-25 03:00:00,000 INFO training lite/lo/center on 1120 frames (480 val), 3360 steps of 4 x 1, "
             "step schedule (lr 0.0005), device cpu (AMD EPYC, 2 cores), 1 torch threads"]
    for e, s in enumerate(epoch_s, 1):
        lines += [f"2026-12-25 03:{start_minute + 6 * e:02d}:00,000 INFO epoch {e} done in {s} s",
                  f"2026-12-25 03:{start_minute + 6 * e:02d}:30,000 INFO validation epoch {e}: mAP 0.1 NDS 0.2"]
    return "\n".join(lines) + "\n"


def question(p: dict, key: str) -> dict:
    return next(q for q in p["questions"] if q["key"] == key)


def pilot(p: dict, key: str, name: str) -> dict:
    return next(r for r in question(p, key)["pilots"] if r["name"] == name)


def test_nothing_landed_gives_every_row_its_queue_line(tmp_path):
    p = pilot_results(tmp_path / "zoo", tmp_path / "pilot")
    text = "\n".join(render_pilot(p))
    assert "## Pilot (issue 23's open choices)" in text and "## Fine-tuned against from scratch" in text
    for line in schedule.PILOT_RUNS:  # every pilot row names the queue line that trains it
        assert f"not landed yet: `{line.line()}` (assets/zoo_queue.txt) trains it" in text
    assert "not trained yet: `full_cs 0`" in text and "not trained yet: `lo 0`" in text
    assert "not compared yet" in text
    assert all(r["status"] == "missing" for q in p["questions"] for r in q["pilots"])
    json.dumps(p)  # RESULTS.json carries it as it is


def test_each_pilot_beside_its_reference_with_deltas(tmp_path):
    zoo, pd = tmp_path / "zoo", tmp_path / "pilot"
    zoo_run(zoo, "full_cs", nds=0.40, m=0.30, car_ave=2.0, rare=0.04)
    zoo_run(zoo, "lo-pretrain", warm=False, epoch=8, nds=0.35)
    pilot_run(pd, "k2_full_cs", epoch=2, nds=0.38, m=0.29)
    pilot_run(pd, "k4_full_cs", epoch=4, nds=0.415, m=0.31)
    pilot_run(pd, "vel1_full_cs", nds=0.41, car_ave=0.8)
    pilot_run(pd, "cbgs_full_cs", nds=0.39, rare=0.09)
    p = pilot_results(zoo, pd)
    k2 = pilot(p, "k", "k2_full_cs")
    assert k2["epochs"] == 2 and k2["delta"]["nds"] == pytest.approx(-0.02) and k2["delta"]["map"] == pytest.approx(-0.01)
    assert pilot(p, "velocity", "vel1_full_cs")["delta"]["car_mave"] == pytest.approx(-1.2)
    cbgs = pilot(p, "cbgs", "cbgs_full_cs")
    assert all(cbgs["delta"][f"ap_{c}"] == pytest.approx(0.05) for c in report.RARE_CLASSES)
    assert question(p, "k")["reference"]["values"]["nds"] == 0.40
    text = "\n".join(render_pilot(p))
    # The K table: the zoo's K=3 run first, the pilots with their epochs and Δ in points.
    assert "| `full_cs` (zoo, seed 0) | 3 | 40.00 | 30.00 | 0.900 | 1.200 |" in text
    assert "| `k2_full_cs` (pilot, 1 seed) | 2 | 38.00 (-2.00) | 29.00 (-1.00) | 0.900 (+0.000) | 1.200 (+0.000) |" in text
    assert "| car mAVE |" in text and "0.800 (-1.200)" in text
    assert "| AP bicycle | AP motorcycle | AP bus | AP construction_vehicle |" in text and "9.0 (+5.0)" in text
    # One seed of each, and no spread of full_cs yet: said so, never a claim.
    assert text.count(ONE_SEED_NOISE) == 4
    assert all(r.get("beyond_seed_std", {}).get("nds") is None for q in p["questions"] for r in q["pilots"])
    json.dumps(p)


def test_delta_against_the_reference_variants_seed_std(tmp_path):
    zoo, pd = tmp_path / "zoo", tmp_path / "pilot"
    seeds = [0.40, 0.41, 0.39]  # full_cs over three protocol seeds: std 0.01
    for k, nds in enumerate(seeds):
        zoo_run(zoo, "full_cs", seed=k, nds=nds, car_ave=[2.0, 2.1, 1.9][k])
    zoo_run(zoo, "full_cs", seed=3, warm=False, nds=0.10)  # not the protocol's: left out of the spread
    pilot_run(pd, "k2_full_cs", epoch=2, nds=0.385)  # |Δ| 0.015 > 0.01
    pilot_run(pd, "k4_full_cs", epoch=4, nds=0.405)  # |Δ| 0.005 <= 0.01
    pilot_run(pd, "vel1_full_cs", nds=0.40, car_ave=1.5)  # car mAVE |Δ| 0.5 > 0.1
    p = pilot_results(zoo, pd)
    spread = question(p, "k")["spread"]
    assert spread["seeds"] == [0, 1, 2] and spread["std"]["nds"] == pytest.approx(statistics.stdev(seeds))
    assert pilot(p, "k", "k2_full_cs")["beyond_seed_std"]["nds"] is True
    assert pilot(p, "k", "k4_full_cs")["beyond_seed_std"]["nds"] is False
    vel = pilot(p, "velocity", "vel1_full_cs")["beyond_seed_std"]
    assert vel == {"nds": False, "car_mave": True}
    text = "\n".join(render_pilot(p))
    assert ("- `k2_full_cs` (one seed) against `full_cs`'s seed std over 3 committed seeds (0, 1, 2): NDS |Δ| 1.50 > "
            "std 1.00: beyond the seed noise.") in text
    assert "- `k4_full_cs` (one seed) against" in text and "NDS |Δ| 0.50 ≤ std 1.00: within the seed noise" in text
    assert "car mAVE |Δ| 0.500 > std 0.100: beyond the seed noise" in text


def test_first_zoo_reference_is_not_read_against(tmp_path):
    """A committed full_cs of the first zoo (trained from scratch, no --init-from) is not the K=3 fine-tune."""
    zoo, pd = tmp_path / "zoo", tmp_path / "pilot"
    zoo_run(zoo, "full_cs", warm=False, nds=0.21)
    pilot_run(pd, "k2_full_cs", epoch=2, nds=0.38)
    p = pilot_results(zoo, pd)
    assert question(p, "k")["reference"]["status"] == "not_protocol"
    assert "delta" not in pilot(p, "k", "k2_full_cs")
    text = "\n".join(render_pilot(p))
    assert "is not the protocol's run yet (its train_config.json records no --init-from): `full_cs 0` trains it" in text
    assert "- `k2_full_cs`: no Δ (`full_cs` has no comparable record yet)." in text


def test_other_data_is_not_compared(tmp_path):
    zoo, pd = tmp_path / "zoo", tmp_path / "pilot"
    zoo_run(zoo, "full_cs", nds=0.40)
    pilot_run(pd, "cbgs_full_cs", nds=0.39, samples=81)
    p = pilot_results(zoo, pd)
    rec = pilot(p, "cbgs", "cbgs_full_cs")
    assert "delta" not in rec and rec["other_data"] == "480 samples there, 81 here"
    assert "not compared: scored on other data than `full_cs`" in "\n".join(render_pilot(p))


def test_shape_pilots_against_each_other_with_curve_and_core_seconds(tmp_path):
    zoo, pd, locks = tmp_path / "zoo", tmp_path / "pilot", tmp_path / "locks"
    pilot_run(pd, "shape_wide", epoch=3, nds=0.30, history=[0.10, 0.20, 0.30], log=_log([300.0, 310.0, 290.0]))
    # lean64: gzipped log (as the queue commits a large one), epoch 2 paused for 60 s (recorded beside its lock).
    pilot_run(pd, "shape_lean64", epoch=4, nds=0.33, history=[0.12, 0.22, 0.28, 0.33],
              log=_log([200.0, 260.0, 200.0, 200.0]), gz=True)
    locks.mkdir()
    import time
    from datetime import datetime
    end = time.mktime(datetime(2026, 12, 25, 3, 22).timetuple())  # epoch 2 ends 03:22:00
    (locks / f"{PILOT_PREFIX}shape_lean64.pauses").write_text(
        json.dumps({"event": "pause", "time": end - 100}) + "\n" + json.dumps({"event": "resume", "time": end - 40}) + "\n")
    p = pilot_results(zoo, pd, locks)
    wide, lean = pilot(p, "shape", "shape_wide"), pilot(p, "shape", "shape_lean64")
    assert [pt["core_s"] for pt in lean["curve"]] == pytest.approx([200.0, 200.0, 200.0, 200.0])
    assert [pt["nds"] for pt in wide["curve"]] == [0.10, 0.20, 0.30]
    assert wide["values"]["core_min"] == pytest.approx(900 / 60)  # training only: the validations not counted
    assert lean["pauses_taken_out"] is True and wide["pauses_taken_out"] is False
    assert lean["delta"]["nds"] == pytest.approx(0.03) and lean["log"].endswith("train.log.gz")
    text = "\n".join(render_pilot(p))
    assert "### The lite shape" in text
    assert "| `shape_lean64` (pilot, 1 seed) | 4 | 33.00 (+3.00) |" in text
    assert "| epoch | `shape_wide` NDS | core-s | core-min so far | `shape_lean64` NDS | core-s | core-min so far |" in text
    assert "| 1 | 10.00 | 300 | 5.0 | 12.00 | 200 | 3.3 |" in text
    assert "| 4 |  |  |  | 33.00 | 200 | 13.3 |" in text
    assert "`shape_wide`: no pause record: pauses counted" in text and "`shape_lean64`: pauses taken out" in text
    assert ONE_SEED_NOISE in text  # no lo-pretrain seeds committed
    # NDS at equal core-minutes: lean64's last epoch within wide's 900 core-s, and wide's within lean64's 800.
    pairs = {(x["budget_of"], x["run"]): x for x in question(p, "shape")["equal_cost"]}
    assert pairs["shape_wide", "shape_lean64"]["epoch"] == 4 and pairs["shape_lean64", "shape_wide"]["epoch"] == 2
    assert pairs["shape_lean64", "shape_wide"]["core_min"] == pytest.approx(610 / 60)
    assert ("- Within `shape_wide`'s 15.0 train core-min, `shape_lean64` trained 4 epochs (13.3): NDS 33.00 against "
            "`shape_wide`'s 30.00 at its end (+3.00).") in text
    assert "`shape_wide` trained 2 epochs (10.2): NDS 20.00 against `shape_lean64`'s 33.00 at its end (-13.00)." in text


def test_transhead_k_pilot_beside_the_zoo_trans_lo_with_its_curve(tmp_path):
    zoo, pd = tmp_path / "zoo", tmp_path / "pilot"
    zoo_run(zoo, "trans_lo", epoch=4, nds=0.27, m=0.24)
    pilot_run(pd, "k8_trans_lo", epoch=8, nds=0.33, m=0.30, history=[0.1, 0.15, 0.2, 0.24, 0.27, 0.29, 0.30, 0.33],
              log=_log([150.0] * 8))
    p = pilot_results(zoo, pd)
    k8 = pilot(p, "k_trans", "k8_trans_lo")
    assert k8["epochs"] == 8 and k8["delta"]["nds"] == pytest.approx(0.06) and k8["delta"]["map"] == pytest.approx(0.06)
    assert [pt["nds"] for pt in k8["curve"]] == [0.1, 0.15, 0.2, 0.24, 0.27, 0.29, 0.30, 0.33]
    text = "\n".join(render_pilot(p))
    assert "### K for the TransHead" in text and "| `trans_lo` (zoo, seed 0) | 4 | 27.00 | 24.00 |" in text
    assert "| `k8_trans_lo` (pilot, 1 seed) | 8 | 33.00 (+6.00) | 30.00 (+6.00) |" in text


def test_scratch_beside_fine_tuned_and_lo(tmp_path):
    zoo, pd = tmp_path / "zoo", tmp_path / "pilot"
    zoo_run(zoo, "full_cs", nds=0.42, m=0.33)
    zoo_run(zoo, "lo", nds=0.40, m=0.31)
    pilot_run(pd, "scratch_full_cs", epoch=11, nds=0.39, m=0.32)
    p = pilot_results(zoo, pd)
    s = p["scratch"]
    assert s["finetuned"]["delta"]["nds"] == pytest.approx(0.02) and s["scratch"]["delta"]["nds"] == pytest.approx(-0.01)
    assert s["ranking"]["nds"]["same_side"] is False and s["ranking"]["map"]["same_side"] is True
    text = "\n".join(render_pilot(p))
    assert "| `scratch_full_cs` (from scratch, pilot, 1 seed) | 11 | 39.00 (-1.00) | 32.00 (+1.00) |" in text
    assert "| `lo` (the control: lo continued as long, zoo seed 0) | 3 | 40.00 | 31.00 |" in text
    assert f"- NDS: fine-tuned − lo +2.00, from scratch − lo -1.00: they rank differently against lo; {ONE_SEED_NOISE}." in text
    assert "- mAP: fine-tuned − lo +2.00, from scratch − lo +1.00: they rank the same against lo" in text


def test_scratch_ranks_differently_beyond_the_seed_spread(tmp_path):
    zoo, pd = tmp_path / "zoo", tmp_path / "pilot"
    for k, (f, lo) in enumerate([(0.45, 0.40), (0.46, 0.41), (0.44, 0.39)]):  # std 0.01 each: yardstick 0.02
        zoo_run(zoo, "full_cs", seed=k, nds=f, m=0.30)
        zoo_run(zoo, "lo", seed=k, nds=lo, m=0.30)
    pilot_run(pd, "scratch_full_cs", epoch=11, nds=0.36, m=0.30)
    p = pilot_results(zoo, pd)
    r = p["scratch"]["ranking"]["nds"]
    assert r["yardstick"] == pytest.approx(0.02) and r["finetuned_beyond"] and r["scratch_beyond"]
    text = "\n".join(render_pilot(p))
    assert "**they rank differently beyond the seed spread**" in text
    assert "the seed spread std_full_cs + std_lo = 2.00" in text


def test_stale_record_is_named(tmp_path):
    zoo, pd = tmp_path / "zoo", tmp_path / "pilot"
    pilot_run(pd, "k2_full_cs", epoch=2, nds=0.38)
    rec_path = pd / "k2_full_cs" / PILOT_RECORD
    doc = json.loads(rec_path.read_text())
    atomic_write_json(rec_path, {**doc, "flags": ["--epochs", "5"]})
    text = "\n".join(render_pilot(pilot_results(zoo, pd)))
    assert "- `k2_full_cs` is stale: recorded with `--epochs 5`" in text


def test_a_pilot_folder_without_its_record_is_not_landed(tmp_path):
    """The queue writes pilot.json last: a folder without it is a landing cut short, shown as not landed."""
    pd = tmp_path / "pilot"
    _write_val(pd / "k2_full_cs", epoch=2, nds=0.38)
    assert pilot(pilot_results(tmp_path / "zoo", pd), "k", "k2_full_cs")["status"] == "missing"


@pytest.mark.parametrize("damage", ["pilot_json", "pilot_shape", "val_metrics", "metric_type", "gzip_log",
                                    "gzip_truncated", "history", "zoo_val", "zoo_config"])
def test_a_damaged_record_is_an_error_naming_its_file(tmp_path, damage):
    zoo, pd = tmp_path / "zoo", tmp_path / "pilot"
    zoo_run(zoo, "full_cs", nds=0.40)
    pilot_run(pd, "shape_wide", epoch=3, nds=0.30, history=[0.1, 0.2, 0.3], log=_log([1.0]), gz=True)
    pilot_run(pd, "k2_full_cs", epoch=2, nds=0.38)
    bad, content = {
        "pilot_json": (pd / "k2_full_cs" / PILOT_RECORD, "{not json"),
        "pilot_shape": (pd / "k2_full_cs" / PILOT_RECORD, json.dumps({"name": "k2_full_cs", "seed": "0"})),
        "val_metrics": (pd / "k2_full_cs" / "val_metrics.json", json.dumps({"NDS": 0.3})),
        "metric_type": (pd / "k2_full_cs" / "val_metrics.json",
                        json.dumps({"mAP": 0.1, "NDS": 0.3, "metrics": {"nd_score": "high"}})),
        "gzip_log": (pd / "shape_wide" / "train.log.gz", "not gzip"),
        "gzip_truncated": (pd / "shape_wide" / "train.log.gz", gzip.compress(_log([1.0] * 50).encode())[:200]),
        "history": (pd / "shape_wide" / "metrics.json", json.dumps([{"epoch": 1}])),
        "zoo_val": (zoo / "full_cs" / "val_metrics.json", "[1, 2"),
        "zoo_config": (zoo / "full_cs" / "train_config.json", json.dumps([1])),
    }[damage]
    bad.write_bytes(content if isinstance(content, bytes) else content.encode())
    with pytest.raises(DataFileError) as e:
        pilot_results(zoo, pd)
    assert e.value.path == bad and str(bad) in str(e.value)


def test_build_report_reads_the_pilot_before_evaluating(tmp_path, monkeypatch):
    """A damaged pilot record stops the report before its long evaluation, naming the file."""
    pd = tmp_path / "pilot"
    pilot_run(pd, "k2_full_cs", epoch=2, nds=0.38)
    (pd / "k2_full_cs" / "val_metrics.json").write_text("{")

    def no_evaluation(*a, **k):
        raise AssertionError("evaluated before the pilot records were read")

    monkeypatch.setattr(report, "evaluate_variant", no_evaluation)
    with pytest.raises(DataFileError, match="k2_full_cs/val_metrics.json"):
        report.build_report(tmp_path / "zoo", tmp_path / "data", "v1.0-mini", pilot_dir=pd)


def test_render_includes_the_pilot_sections_from_results(tmp_path):
    """`render` draws the sections from RESULTS.json's `pilot` alone (after a JSON round trip)."""
    zoo, pd = tmp_path / "zoo", tmp_path / "pilot"
    zoo_run(zoo, "full_cs", nds=0.40)
    pilot_run(pd, "vel1_full_cs", nds=0.41, car_ave=0.8)
    p = json.loads(json.dumps(pilot_results(zoo, pd)))
    assert render_pilot(p) == render_pilot(pilot_results(zoo, pd))
    from test_report_seeds import TRAINED  # a results dict as build_report writes it
    text = report.render({"version": "v", "split": "val", "variants": TRAINED, "not_trained": {}, "pilot": p})
    assert text.index("## What the seeds say") < text.index("## Pilot (issue 23's open choices)")
    assert "| `vel1_full_cs` (pilot, 1 seed) | 3 | 41.00 (+1.00) |" in text


def test_every_pilot_line_has_a_table():
    """A pilot added to (or renamed in) PILOT_RUNS must get a row: no line silently left out of the report."""
    shown = {n for q in report.PILOT_QUESTIONS for n in q.pilots} | {report.SCRATCH_PILOT}
    assert shown == set(LINES)
    runs = {r.name for r in schedule.protocol_runs()}
    assert all(q.reference in runs | {None} and q.spread_of in runs for q in report.PILOT_QUESTIONS)
