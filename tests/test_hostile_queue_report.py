"""The queue and the report on bad input (issue 26), and the queue's pause and costs (issue 23 §3).

The queue file is read through the bounded opener: special files refused unread (under a memory limit in a
subprocess, so a regression cannot take the machine down), a non-UTF-8 or empty file an error naming it, a
seed range-checked. `--status` lists every run on a fresh clone and past a bad run. The report skips a bad
seed checkpoint or a damaged val_metrics.json with a warning naming it and reports the rest, and refuses a
wrong-shaped previous RESULTS.json in one line suggesting `--fresh`. `--pause` / `--resume` stop and go on
with the running runs' process groups, found through the pid files beside their locks."""

from __future__ import annotations

import json
import logging
import os
import resource
import subprocess
import sys
import time
from pathlib import Path

import pytest

from commands import main
from lirafusion.errors import DataFileError
from lirafusion.zoo import costs
from lirafusion.zoo.queue import (
    MAX_SEED,
    load_queue,
    pid_path,
    read_queue,
    run_lock,
    running_runs,
    signal_runs,
    write_pid_file,
)
from lirafusion.zoo.variants import variant_named

REPO = Path(__file__).resolve().parents[1]
MEMORY_LIMIT = 3 << 30  # the watchdog: a queue reading /dev/zero to the end would die here, not take the machine

pytestmark = pytest.mark.usefixtures("one_thread")


def _limited() -> None:
    resource.setrlimit(resource.RLIMIT_AS, (MEMORY_LIMIT, MEMORY_LIMIT))


@pytest.mark.parametrize("kind", ["device", "fifo"])
def test_a_special_queue_file_is_refused_unread_in_one_line(kind, tmp_path):
    path = Path("/dev/zero") if kind == "device" else tmp_path / "queue.fifo"
    if kind == "fifo":
        os.mkfifo(path)  # no writer: a blocking read would wait for ever
    t0 = time.monotonic()
    # A wrapper process runs the command and reports its peak RSS (its only child's, whatever ran before here).
    wrapper = ("import resource, subprocess, sys; rc = subprocess.run(sys.argv[1:]).returncode; "
               "print(resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss, rc)")
    done = subprocess.run([sys.executable, "-c", wrapper, sys.executable, "main.py", "queue", "--file", str(path),
                           "--status"], cwd=REPO, capture_output=True, text=True, timeout=120, preexec_fn=_limited)
    peak_kib, rc = map(int, done.stdout.split())
    assert rc == 2 and "Traceback" not in done.stderr
    lines = done.stderr.strip().splitlines()
    assert len(lines) == 1 and str(path) in lines[0] and "not a regular file" in lines[0]
    assert time.monotonic() - t0 < 60 and peak_kib < 500 * 1024  # issue 26: within seconds, under 500 MB


def test_bad_queue_files_name_the_file_and_the_problem(tmp_path, caplog):
    f = tmp_path / "queue.txt"
    cases = {
        b"": "lists no runs",
        b"# only comments\n\n   \n": "lists no runs",
        b"lo 1\n\xff\xfeearly 0\n": "not UTF-8",
        b"lo 12345678901234567890123456\n": f"out of range \\(0 .. {MAX_SEED}\\)",
        f"lo {MAX_SEED + 1}\n".encode(): "out of range",
        "lo ١\n".encode(): "not a non-negative integer",  # a digit, but not an ASCII one
    }
    for data, why in cases.items():
        f.write_bytes(data)
        with pytest.raises(DataFileError, match=why) as e:
            read_queue(f)
        assert str(f) in str(e.value)
    f.write_text(f"lo {MAX_SEED}\n")
    assert read_queue(f)[0].seed == MAX_SEED
    with pytest.raises(DataFileError, match="is a directory"):
        read_queue(tmp_path)
    f.write_bytes(b"")
    with caplog.at_level(logging.ERROR):  # an empty queue is an error, not "every run is done"
        assert main(["queue", "--file", str(f), "--status"]) == 2
    assert "lists no runs" in caplog.text
    with pytest.raises(SystemExit):  # flags are range-checked where they are parsed
        main(["queue", "--file", str(f), "--workers", "-1"])


# A training log as lirafusion/train.py writes it: 2 epochs of 10 steps (40 frames, batch 4), 2 threads.
LOG = """\
2026-01-01 10:00:00,000 INFO training lite/early/center on 40 frames (8 val), 20 steps of 4 x 1, step schedule (lr 0.0005), device cpu (Test CPU(R) @ 2GHz, 2 cores), 2 torch threads
2026-01-01 10:00:01,000 INFO step 1 epoch 1 lr 0.000168 grad_norm 1.0 total=61.8967
2026-01-01 10:01:40,000 INFO epoch 1 done in 100.0 s
2026-01-01 10:02:00,000 INFO validation epoch 1: mAP 0.0100 NDS 0.0200
2026-01-01 10:03:40,000 INFO epoch 2 done in 100.0 s
2026-01-01 10:04:00,000 INFO validation epoch 2: mAP 0.0200 NDS 0.0300
"""


def _unix(stamp: str) -> float:
    return time.mktime(time.strptime(stamp, "%Y-%m-%d %H:%M:%S"))


def test_a_training_log_is_measured_in_core_minutes_without_its_pauses(tmp_path):
    path = tmp_path / "train.log"
    path.write_text(LOG)
    pause = (_unix("2026-01-01 10:02:30"), _unix("2026-01-01 10:02:50"))  # 20 s inside epoch 2
    m = costs.measure_log(path, [pause])
    assert [(e.epoch, e.train_s, e.val_s, e.threads, e.steps) for e in m.epochs] == [
        (1, 100.0, 20.0, 2, 10), (2, 80.0, 20.0, 2, 10)]
    assert m.core_minutes == pytest.approx(((100 + 20) * 2 + (80 + 20) * 2) / 60)
    assert m.core_s_per_step == pytest.approx((20 + 16) / 2) and m.core_s_per_validation == pytest.approx(40)
    assert m.device == "cpu (Test CPU(R) @ 2GHz, 2 cores)" and m.epochs_done == 2
    # The queue's pause record: a pause not resumed yet lasts until now; a damaged line is skipped.
    rec = tmp_path / "run.pauses"
    rec.write_text('{"event": "pause", "time": 10}\n{"event": "resume", "time": 30}\nnot json\n'
                   '{"event": "pause", "time": 50}\n')
    got = costs.read_pauses(rec)
    assert got[0] == (10, 30) and got[1][0] == 50 and got[1][1] >= time.time() - 5


def _queue_with_early_seed1_at_epoch_2(tmp_path: Path, lines: str):
    """A tiny queue of `lines` whose runs/early-seed1 holds LOG (2 epochs done)."""
    runs = tmp_path / "runs"
    (runs / "early-seed1").mkdir(parents=True)
    (runs / "early-seed1" / "train.log").write_text(LOG)
    early = {"detector": variant_named("early").config("tiny").to_dict()}
    (runs / "early-seed1" / "train_config.json").write_text(json.dumps(early))
    # A run of another shape of lo (the first zoo's lite) costs what that model costs: no figure for lo here.
    (runs / "lo-pretrain").mkdir()
    (runs / "lo-pretrain" / "train.log").write_text(LOG.replace("100.0 s", "900.0 s"))
    wide = {"detector": variant_named("lo").config("lite").to_dict()}
    (runs / "lo-pretrain" / "train_config.json").write_text(json.dumps(wide))
    qf = tmp_path / "queue.txt"
    qf.write_text(lines)
    return load_queue(qf, runs_dir=runs, zoo_dir=tmp_path / "zoo", pilot_dir=tmp_path / "pilot",
                      convergence_dir=tmp_path / "convergence", preset="tiny")


def test_status_measures_and_estimates_each_run_and_says_whether_it_fits_the_budget(tmp_path, monkeypatch):
    from lirafusion.zoo import schedule

    monkeypatch.setattr(schedule, "PRETRAIN_EPOCHS", 2)
    monkeypatch.setattr(schedule, "FINETUNE_EPOCHS", 4)  # the fine-tunes: 3 + 1 epochs, validated once
    runs = tmp_path / "runs"
    queue = _queue_with_early_seed1_at_epoch_2(tmp_path, "pretrain lo 1\nearly 1\nmiddle_cc 1\n")
    pre, early, middle = (queue.run_status(r) for r in queue.runs)
    # early-seed1: 2 of 4 epochs done; left: 2 epochs of 10 steps at its own 20 core-s a step, 1 validation (40 s).
    assert early.where == "2 of 4 epochs, after lo-pretrain-seed1"
    assert early.left == pytest.approx((2 * 10 * 20 + 40) / 60)
    assert early.figure.borrowed_from is None and early.figure.source == runs / "early-seed1" / "train.log"
    # middle_cc and lo have no run anywhere: the nearest measured variant's figure, said so.
    assert middle.where == "not started, after lo-pretrain-seed1" and middle.measured is None
    assert middle.figure.borrowed_from == "early" and middle.left == pytest.approx((4 * 10 * 20 + 40) / 60)
    assert pre.where == "not started" and pre.left == pytest.approx((2 * 10 * 20 + 40) / 60)
    lines = queue.status()
    assert lines[1].startswith("early-seed1") and "measured 8 core-min; est. 7 core-min left" in lines[1]
    assert "est. 14 core-min left" in lines[2]
    assert lines[3] == "total left: est. 29 core-min (0.5 core-hours) over 3 runs"
    # The budget is the whole list's: early-seed1's measured 8 core-min spent, plus the 29 left.
    assert lines[4] == "budget 20 core-hours for the whole list (spent 0.1 + left 0.5 = 0.6): fits: 19.4 core-hours to spare"
    assert any(line.startswith("  estimated for lo, middle_cc: early's 20.00 core-s/step x 10 steps/epoch") and
               "(cpu (Test CPU(R) @ 2GHz, 2 cores))" in line for line in lines)


def test_a_pilots_pauses_are_taken_out_of_its_measured_cost(tmp_path):
    # A pilot trains in runs/pilot/<name> and its pauses are recorded under its lock name, pilot-<name>.
    queue = _queue_with_early_seed1_at_epoch_2(tmp_path, "pretrain lo 1\nearly 1\npilot px early 1 --epochs 2\n")
    pilot = queue.runs[2]
    folder = tmp_path / "runs" / "pilot" / "px"
    folder.mkdir(parents=True)
    (folder / "train.log").write_text(LOG)
    plain = queue.run_status(pilot).measured.core_minutes
    locks = tmp_path / "runs" / "locks"
    locks.mkdir(exist_ok=True)
    (locks / f"{pilot.name}.pauses").write_text(  # 20 s inside epoch 2, 2 threads: 40 core-s less
        json.dumps({"event": "pause", "time": _unix("2026-01-01 10:02:30")}) + "\n"
        + json.dumps({"event": "resume", "time": _unix("2026-01-01 10:02:50")}) + "\n")
    assert pilot.name == "pilot-px"
    assert queue.run_status(pilot).measured.core_minutes == pytest.approx(plain - 40 / 60)


def test_status_says_which_runs_are_training_now(tmp_path):
    # A run in its first epoch has no finished epoch in its log yet: "training", never "not started".
    runs = tmp_path / "runs"
    queue = _queue_with_early_seed1_at_epoch_2(tmp_path, "pretrain lo 1\nearly 1\n")
    lock = run_lock(runs, "lo-pretrain-seed1")
    argv = [sys.executable, "-c", "import time\nwhile True: time.sleep(0.01)"]
    child = subprocess.Popen(argv, pass_fds=(lock,), start_new_session=True)
    try:
        write_pid_file(runs, "lo-pretrain-seed1", child.pid, argv)
        pre, early = (queue.run_status(r) for r in queue.runs)
        assert pre.where.startswith("training epoch 1 of ")
        assert early.where.startswith("2 of ")  # its lock is free: not training now
    finally:
        child.kill()
        child.wait()
        os.close(lock)


def test_status_lists_every_run_on_a_fresh_clone_and_past_a_bad_run(tmp_path, caplog):
    runs, convergence = tmp_path / "runs", tmp_path / "convergence"
    (convergence / "lo").mkdir(parents=True)
    (convergence / "lo" / "train.log").write_text(LOG)  # the committed study's log: the figure for lo
    lo = {"detector": variant_named("lo").config("tiny").to_dict()}
    (convergence / "lo" / "train_config.json").write_text(json.dumps(lo))
    qf = tmp_path / "queue.txt"
    qf.write_text("pretrain lo 0\nlo 0\nearly 0\npretrain lo 1\n")
    queue = load_queue(qf, runs_dir=runs, zoo_dir=tmp_path / "zoo", pilot_dir=tmp_path / "pilot",
                       convergence_dir=convergence, preset="tiny")
    with caplog.at_level(logging.WARNING):
        lines = queue.status()
    assert not runs.exists()  # --status writes nothing
    assert [line.split()[0] for line in lines[:4]] == ["lo-pretrain", "lo", "early", "lo-pretrain-seed1"]
    assert all("not started" in line and "core-min left" in line for line in lines[:4])
    # A damaged source is its dependants' line ("cannot tell", naming the file); the others are still told.
    (runs / "lo-pretrain").mkdir(parents=True)
    (runs / "lo-pretrain" / "model.safetensors").write_bytes(b"")
    (runs / "lo-pretrain" / "model.json").write_text("{ damaged")
    with caplog.at_level(logging.WARNING):
        lines = queue.status()
    assert "cannot tell: " in lines[1] and "model.json" in lines[1] and "cannot tell: " in lines[2]
    assert "not started" in lines[0] and "not started" in lines[3]
    assert "not estimated: lo, early" in lines[4]


def _state(pid: int) -> str:
    return Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]


def _wait_state(pid: int, want, timeout: float = 10.0) -> str:
    t0 = time.monotonic()
    while (s := _state(pid)) not in want and time.monotonic() - t0 < timeout:
        time.sleep(0.02)
    return s


def test_pause_and_resume_stop_and_continue_the_running_runs_process_groups(tmp_path, caplog, capsys):
    runs = tmp_path / "runs"
    lock = run_lock(runs, "lo-seed1")  # the queue holds a running run's lock (its child inherits it)
    argv = [sys.executable, "-c", "import time\nwhile True: time.sleep(0.01)"]
    child = subprocess.Popen(argv, pass_fds=(lock,), start_new_session=True)
    try:
        write_pid_file(runs, "lo-seed1", child.pid, argv)
        # Never signalled: a pid file whose run lock nobody holds (stale), one whose pid runs another command
        # (reused), a damaged one.
        write_pid_file(runs, "early", child.pid, argv)
        other = run_lock(runs, "full_cs")
        write_pid_file(runs, "full_cs", child.pid, [*argv, "other"])
        pid_path(runs, "broken").write_text("[")
        with caplog.at_level(logging.WARNING):
            assert [r.name for r in running_runs(runs)] == ["lo-seed1"]
        assert "broken.pid" in caplog.text
        assert main(["queue", "--pause", "--runs", str(runs)]) == 0
        assert "paused 1 run(s): lo-seed1" in capsys.readouterr().out
        assert _wait_state(child.pid, "T") == "T"  # stopped
        assert signal_runs(runs, pause=False) == ["lo-seed1"]
        assert _wait_state(child.pid, "RS") in "RS"  # running again
        record = costs.read_pauses(costs.pauses_path(runs / "locks", "lo-seed1"))
        assert len(record) == 1 and record[0][0] <= record[0][1]
        os.close(other)
    finally:
        child.kill()
        child.wait()
        os.close(lock)
    assert running_runs(runs) == []  # it ended: its pid file no longer counts
    assert main(["queue", "--resume", "--runs", str(tmp_path / "nothing")]) == 0
    assert "(none is training)" in capsys.readouterr().out


# ----- the report -----


def _zoo_with_bad_items(zoo: Path) -> None:
    from lirafusion.config import preset
    from lirafusion.model.checkpoint import save_checkpoint
    from lirafusion.model.detector import build_detector

    lo = preset("tiny", "lo")
    for folder, cfg in (("lo", lo), ("lo/seed1", preset("tiny", "lo", "channel_constant")),  # the same model
                        ("lo/seed2", preset("lite", "lo")),  # another preset: not pooled
                        ("lo/seed3", lo), ("middle_cc", preset("tiny", "middle", "channel_constant")),
                        ("early", preset("tiny", "early"))):
        save_checkpoint(zoo / folder / "model", build_detector(cfg), cfg)
    (zoo / "lo" / "seed3" / "model.json").write_text('{"format": ')  # a damaged seed
    (zoo / "middle_cc" / "val_metrics.json").write_text('{"mAP": 0.2, "NDS": 0.3, "metrics": {"num_gt": 5}}')  # damaged
    weights = zoo / "early" / "model.safetensors"
    weights.write_bytes(weights.read_bytes()[:100])  # a truncated seed 0


def test_the_report_skips_each_bad_item_naming_it_and_reports_the_rest(tmp_path, monkeypatch, caplog):
    from drive_factory import write_tiny_dataset

    from lirafusion.classes import CLASSES
    from lirafusion.zoo import report

    root, drive = write_tiny_dataset(tmp_path / "data", n_scenes=2, n_keyframes=2, scene_names=["scene-0061", "scene-0103"])
    zoo = tmp_path / "zoo"
    _zoo_with_bad_items(zoo)

    def fake_evaluate(model, config, frames, tokens, radar_enabled):
        m = {"nd_score": 0.3, "mean_ap": 0.2, "mean_dist_aps": {c: 0.2 for c in CLASSES}, "classes": list(config.classes),
             "tp_errors": {k: 0.5 for k in ("trans_err", "scale_err", "orient_err", "vel_err", "attr_err")}}
        return {"overall": m, "by_distance": {}, "by_weather": {}}

    monkeypatch.setattr(report, "evaluate_variant", fake_evaluate)
    monkeypatch.setattr(report, "latency_ms", lambda *a, **k: {"total": 10.0})
    with caplog.at_level(logging.WARNING):
        text, results = report.build_report(zoo, root, drive.version)
    assert list(results["variants"]) == ["lo", "middle_cc"]
    assert list(results["variants"]["lo"]["seeds"]) == ["0", "1"]  # seed 1's gate does not count outside middle fusion
    assert "lo/seed2 is preset lite" in caplog.text and "left out of its seeds" in caplog.text
    skipped = "\n".join(results["skipped"])
    assert "lo/seed3: unreadable checkpoint" in skipped and "model.json" in skipped
    assert "middle_cc/val_metrics.json: committed metrics are damaged" in skipped
    assert results["variants"]["middle_cc"]["committed_unreadable"]
    assert "| middle_cc | 0 |" in text and "not compared (damaged val_metrics.json)" in text
    assert "early: unreadable checkpoint" in skipped and "early" not in results["variants"]
    assert results["not_trained"]["early"]["problem"].startswith("early: ")
    assert "| early | LR | not reported: early: " in text and "**Skipped**" in text
    assert all(s.split(":")[0] in caplog.text for s in results["skipped"])


@pytest.mark.parametrize("doc, why", [
    ("[1, 2]", "the document is not an object"),
    ('{"variants": []}', "variants is not an object"),
    ('{"variants": {"lo": [1]}}', "variants.lo is not an object"),
    ('{"variants": {"lo": {"seeds": {"zero": {}}}}}', "variants.lo.seeds is not an object keyed by seed numbers"),
    ('{"variants": {"lo": {"fingerprint": 3}}}', "variants.lo.fingerprint is not a str"),
    ('{"variants": {"lo": {"seeds": {"1": {"radar_on": {"overall": []}}}}}}', "variants.lo.seeds.1.radar_on is not"),
    ('{"variants": {"lo": {"radar_on": {"overall": {"nd_score": "high"}}}}}', "overall.nd_score is not a number"),
    ('{"variants": ', "not valid JSON"),
])
def test_a_wrong_shaped_previous_report_is_refused_in_one_line_suggesting_fresh(doc, why, tmp_path, caplog):
    out = tmp_path / "RESULTS.md"
    out.with_suffix(".json").write_text(doc)
    with caplog.at_level(logging.ERROR):
        rc = main(["report", "--zoo", str(tmp_path / "zoo"), "--out", str(out)])
    assert rc == 2
    errors = [r for r in caplog.records if r.levelno >= logging.ERROR]
    assert len(errors) == 1 and "\n" not in errors[0].getMessage()
    assert why in caplog.text and "RESULTS.json" in caplog.text and "--fresh" in caplog.text
