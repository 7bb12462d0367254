"""The zoo's training queue: the run list, the convergence rule, and a tiny study + zoo run end to end
(real `main.py train` processes on a tiny dataset: study epoch by epoch, fork, final epoch, publish)."""

from __future__ import annotations

import json
import os
import shutil

import pytest
from drive_factory import write_tiny_dataset

from lirafusion.zoo import schedule, store, variants
from lirafusion.errors import DataFileError, RunFolderError
from lirafusion.eval.validation import read_history
from lirafusion.model.checkpoint_files import read_checkpoint_meta
from lirafusion.zoo.queue import (
    EPOCH_STATE,
    StudyRule,
    load_queue,
    read_queue,
    run_lock,
)


def test_run_list_is_read_in_order_and_bad_lines_name_the_line(tmp_path):
    f = tmp_path / "queue.txt"
    f.write_text("# the study\nstudy lo\n\nearly 0  # seed 0\nlo 1\ntrans_full_cs 2\n")
    runs = read_queue(f)
    assert [(r.name, r.variant.name, r.seed, r.study) for r in runs] == [
        ("study-lo", "lo", 0, True), ("early", "early", 0, False), ("lo-seed1", "lo", 1, False),
        ("trans_full_cs-seed2", "trans_full_cs", 2, False)]
    for text, why in (("lo\n", "line 1"), ("nonsense 1\n", "unknown zoo variant"), ("lo x\n", "not a non-negative"),
                      ("lo 1\nlo 1\n", "listed twice"), ("study lo\nlo 0\n", "its study run's")):
        f.write_text(text)
        with pytest.raises(DataFileError, match=why) as e:
            read_queue(f)
        assert str(f) in str(e.value)
    with pytest.raises(DataFileError, match="queue file does not exist"):
        read_queue(tmp_path / "missing.txt")


def test_a_run_is_flat_where_its_mean_gain_over_the_window_drops_under_the_threshold():
    rule = StudyRule(min_gain=0.003, window=2, min_epochs=4, max_epochs=16)
    rising = [0.10, 0.15, 0.19, 0.22, 0.24, 0.25, 0.254, 0.256, 0.257]
    # epoch 8: (0.256 - 0.25) / 2 = 0.003 is not under 0.003; epoch 9: (0.257 - 0.254) / 2 < 0.003
    assert rule.flat_epoch(rising) == 9
    assert rule.flat_epoch(rising[:8]) is None
    # one noisy dip alone does not stop the study: the window averages it out
    assert rule.flat_epoch([0.1, 0.15, 0.2, 0.25, 0.249, 0.27, 0.29]) is None
    # never before min_epochs, even if flat from the start
    assert rule.flat_epoch([0.2, 0.2, 0.2, 0.2]) == 4
    assert rule.flat_epoch([0.2, 0.2, 0.2]) is None


def test_tiny_study_picks_its_length_forks_seed_0_and_the_zoo_runs_follow(tmp_path):
    root, drive = write_tiny_dataset(tmp_path / "data", n_scenes=2, n_keyframes=4,
                                     scene_names=["scene-0061", "scene-0103"])
    queue_file = tmp_path / "queue.txt"
    queue_file.write_text("study lo\nmiddle_cc 1\n")
    zoo_dir, study_file = tmp_path / "zoo", tmp_path / "convergence" / "study.json"
    # Flat by rule at the first epoch allowed (min_gain 1 NDS a epoch): the study is 2 epochs + the final one.
    rule = StudyRule(min_gain=1.0, window=1, min_epochs=2, max_epochs=3)
    extra = (f"--dataroot {root} --version {drive.version} --batch-size 2 --no-gt-paste --no-augment "
             "--train-split mini_train --val-split mini_val")
    queue = load_queue(queue_file, runs_dir=tmp_path / "runs", zoo_dir=zoo_dir, study_file=study_file, rule=rule,
                       preset="tiny", parallel=2, workers=0, extra_args=extra)
    assert queue.run_status(queue.runs[1]).where == "waits for the convergence study"
    assert queue.run() == 0

    study = json.loads(study_file.read_text())
    assert study["body_epochs"] == 2 and study["runs"]["lo"]["epochs"] == [1, 2]
    assert study["zoo_schedule"] == schedule.zoo_schedule(variants.CENTER, 2)
    runs = tmp_path / "runs"
    assert (runs / "study-lo" / EPOCH_STATE.format(2)).exists()
    # Seed 0 of lo is the study run forked after epoch 2, finished with the decayed epoch 3.
    history = read_history(runs / "lo" / "metrics.json")
    assert [h.epoch for h in history] == [1, 2, 3]  # the study's two, then the zoo run's last
    assert [h.epoch for h in read_history(runs / "middle_cc-seed1" / "metrics.json")] == [3]  # validated once
    assert history[:2] == read_history(runs / "study-lo" / "metrics.json")[:2]
    assert "forked from" in (runs / "lo" / "train.log").read_text()
    for name, seed in (("lo", 0), ("middle_cc", 1)):
        d = store.checkpoint_dir(variants.variant_named(name), zoo_dir, seed)
        assert d is not None
        train = read_checkpoint_meta(d / "model.json").extra["train"]
        assert (train["epochs"], train["seed"], train["paste_epochs"]) == (3, seed, 2)
        assert train["step"]["decay_epochs"] == [2] and train["lr"] == 5e-4
    assert store.seed_dirs(variants.variant_named("middle_cc"), zoo_dir).keys() == {1}
    # Started again, it finds everything done and trains nothing.
    assert queue.run() == 0 and all(queue.run_status(r).where == "published" for r in queue.runs)
    lines = queue.status()  # each published run's cost measured from its log, nothing left
    assert all(" published " in line and "measured " in line and "left" not in line for line in lines[:2])
    assert lines[2].startswith("total left: est. 0 core-min")
    # On another machine (no runs/ folders), what is published is not trained again, the study included.
    shutil.rmtree(runs)
    assert all(queue.next_command(r) is None for r in queue.runs)


def test_a_run_locked_elsewhere_is_not_started_twice(tmp_path):
    first = run_lock(tmp_path, "study-lo")
    assert first is not None and run_lock(tmp_path, "study-lo") is None  # a second queue skips it
    other = run_lock(tmp_path, "lo-seed1")
    assert other is not None
    os.close(first)
    os.close(other)
    again = run_lock(tmp_path, "study-lo")
    assert again is not None
    os.close(again)


def _history(path, nds: list[float]) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps([{"epoch": e, "mAP": 0.1, "NDS": v, "metrics": {}} for e, v in enumerate(nds, 1)]))


def test_a_queue_refuses_folders_that_would_mix_runs(tmp_path):
    queue_file = tmp_path / "queue.txt"
    queue_file.write_text("study lo\nearly 1\n")
    runs, study_file = tmp_path / "runs", tmp_path / "convergence" / "study.json"
    queue = load_queue(queue_file, runs_dir=runs, zoo_dir=tmp_path / "zoo", study_file=study_file, preset="tiny",
                       extra_args=f"--dataroot {tmp_path / 'no-data'}")
    study, early = queue.runs
    # The committed curve is longer than the local study run (a fresh clone without runs/): never restart it.
    _history(study_file.parent / "lo" / "metrics.json", [0.1, 0.2, 0.25])
    _history(runs / "study-lo" / "metrics.json", [0.1])
    with pytest.raises(RunFolderError, match="the committed study .* has 3"):
        queue.next_command(study)
    assert queue.next_command(early) is None  # waits for the study
    # Decided: a folder in the fork's place that is not the fork is refused, not resumed.
    _history(runs / "study-lo" / "metrics.json", [0.1, 0.2, 0.25])
    study_file.write_text(json.dumps({"body_epochs": 3}))
    (runs / "lo").mkdir()
    with pytest.raises(RunFolderError, match="not the convergence study's fork"):
        queue.next_command(study)
    assert "--epochs 4 --decay-epochs 3 --paste-epochs 3" in queue.next_command(early)
    # The queue fails that run, says why, and goes on with the others (here the zoo run, whose `main.py
    # train` exits 2 on the missing dataset: failed too, and the queue ends).
    assert queue.run() == 1 and queue.failed == {"study-lo", "early-seed1"}
