"""The zoo's training queue under the budgeted protocol: the run list, each run's command, and a tiny protocol end
to end (real `main.py train` processes on a tiny dataset: pretrain, a fine-tune from it, a pilot; landing; a new
machine fine-tuning from the committed pretrain; a failed source failing only its dependants)."""

from __future__ import annotations

import gzip
import json
import os
import shutil

import pytest
from drive_factory import write_tiny_dataset

from lirafusion.errors import DataFileError
from lirafusion.eval.validation import read_history
from lirafusion.model.checkpoint_files import read_checkpoint_meta
from lirafusion.zoo import queue as zoo_queue
from lirafusion.zoo import schedule, store, variants
from lirafusion.zoo.queue import _flag, load_queue, read_queue, run_lock, set_flags
from lirafusion.zoo.schedule import Stage


def test_run_list_is_read_in_order_with_each_fine_tunes_source_and_bad_lines_name_the_line(tmp_path):
    f = tmp_path / "queue.txt"
    f.write_text("# seed 1\npretrain lo 1\n\nearly 1  # from seed 1's pretrain\nfutr3d_lr 0\n"
                 "pilot vel lo-pretrain 0 --epochs 2\npilot cb full_cs 1 --class-balanced --max-steps 5\n")
    runs = read_queue(f)
    assert [(r.name, r.folder, r.variant.name, r.seed, r.stage) for r in runs] == [
        ("lo-pretrain-seed1", "lo-pretrain-seed1", "lo", 1, Stage.PRETRAIN),
        ("early-seed1", "early-seed1", "early", 1, Stage.FINETUNE),
        ("futr3d_lr", "futr3d_lr", "futr3d_lr", 0, Stage.FINETUNE),
        ("pilot-vel", "pilot/vel", "lo", 0, Stage.PRETRAIN), ("pilot-cb", "pilot/cb", "full_cs", 1, Stage.FINETUNE)]
    assert runs[1].source == runs[0].protocol and runs[0].source is None
    assert runs[2].source.name == "trans_lo" and runs[2].source.source.name == "lo-pretrain"  # FUTR3D-LR: trans_lo's
    assert runs[4].pilot.flags == ("--class-balanced", "--max-steps", "5") and runs[4].source.name == "lo-pretrain-seed1"
    for text, why in (("lo\n", "line 1"), ("nonsense 1\n", "unknown zoo variant"), ("lo x\n", "not a non-negative"),
                      ("lo 1\nlo 1\n", "listed twice"), ("study lo\n", "convergence study is over"),
                      ("pretrain early 0\n", "only lo is pretrained"), ("pilot ../x lo 0\n", "pilot name"),
                      ("pilot p lo 0 --out elsewhere\n", "--out is not its"), ("pilot p lo 0 2\n", "start with a --flag"),
                      ("pilot p lo 0\npilot p early 0\n", "listed twice")):
        f.write_text(text)
        with pytest.raises(DataFileError, match=why) as e:
            read_queue(f)
        assert str(f) in str(e.value)
    with pytest.raises(DataFileError, match="queue file does not exist"):
        read_queue(tmp_path / "missing.txt")


def test_each_run_is_its_protocol_runs_command_from_its_source_and_a_pilot_overrides_flags(tmp_path):
    f = tmp_path / "queue.txt"
    f.write_text("pretrain lo 0\npretrain lo 2\nmiddle_cs 2\npilot k4 middle_cs 2 --epochs 4 --class-balanced\n")
    queue = load_queue(f, runs_dir=tmp_path / "runs", zoo_dir=tmp_path / "zoo", pilot_dir=tmp_path / "pilot",
                       preset="tiny", workers=0)
    pre0, pre2, ft, pilot = (queue.command(r) for r in queue.runs)
    total = schedule.PRETRAIN_EPOCHS
    assert _flag(pre0, "--epochs") == str(total) and _flag(pre0, "--val-every") == "1"  # seed 0: every epoch
    assert _flag(pre2, "--val-every") == str(total) and "--init-from" not in pre2  # the others: at the end
    assert _flag(ft, "--epochs") == str(schedule.FINETUNE_EPOCHS) and _flag(ft, "--seed") == "2"
    assert _flag(ft, "--init-from") == f"{tmp_path / 'runs'}/lo-pretrain-seed2"
    assert _flag(ft, "--out") == f"{tmp_path / 'runs'}/middle_cs-seed2"
    assert _flag(pilot, "--epochs") == "4" and "--class-balanced" in pilot
    assert _flag(pilot, "--out") == f"{tmp_path / 'runs'}/pilot/k4" and pilot.count("--workers") == 1
    assert set_flags("python main.py train --epochs 3 --bf16 --out runs/x", ("--epochs", "5", "--lr", "1e-4", "--bf16")) \
        == "python main.py train --epochs 5 --bf16 --lr 1e-4 --out runs/x"


def test_tiny_protocol_pretrains_fine_tunes_from_it_lands_each_run_and_a_new_machine_starts_from_the_commit(
        tmp_path, monkeypatch):
    monkeypatch.setattr(schedule, "PRETRAIN_EPOCHS", 2)  # 1 + the decayed last epoch
    monkeypatch.setattr(schedule, "FINETUNE_EPOCHS", 2)
    monkeypatch.setattr(zoo_queue, "LOG_GZIP_BYTES", 100)  # the pilot's log counts as big: committed gzipped
    root, drive = write_tiny_dataset(tmp_path / "data", n_scenes=2, n_keyframes=4,
                                     scene_names=["scene-0061", "scene-0103"])
    queue_file = tmp_path / "queue.txt"
    queue_file.write_text("pretrain lo 0\nmiddle_cc 0\npilot short middle_cc 0 --epochs 1 --max-steps 1\n")
    runs, zoo, pilots = tmp_path / "runs", tmp_path / "zoo", tmp_path / "pilot"
    extra = (f"--dataroot {root} --version {drive.version} --batch-size 2 --no-gt-paste --no-augment "
             "--train-split mini_train --val-split mini_val")
    kw = dict(runs_dir=runs, zoo_dir=zoo, pilot_dir=pilots, convergence_dir=tmp_path / "convergence", preset="tiny",
              parallel=2, workers=0, extra_args=extra)
    queue = load_queue(queue_file, **kw)
    assert queue.run_status(queue.runs[1]).where == "not started, after lo-pretrain"
    assert queue.run() == 0

    # The pretrain: seed 0 validated every epoch, committed beside the zoo's variants (not one of them).
    assert [h.epoch for h in read_history(runs / "lo-pretrain" / "metrics.json")] == [1, 2]
    pre = read_checkpoint_meta(zoo / "lo-pretrain" / "model.json").extra["train"]
    assert (pre["epochs"], pre["seed"], pre["init_from"]) == (2, 0, None)
    assert store.checkpoint_dir(variants.variant_named("lo"), zoo) is None
    # The fine-tune: from the pretrain's run folder, validated once, published as the variant's seed 0.
    d = store.checkpoint_dir(variants.variant_named("middle_cc"), zoo)
    train = read_checkpoint_meta(d / "model.json").extra["train"]
    assert train["init_from"] == f"{runs}/lo-pretrain" and train["epochs"] == 2
    assert [h.epoch for h in read_history(runs / "middle_cc" / "metrics.json")] == [2]
    assert "init-from" in (d / "train.log").read_text()
    # The pilot: its own folder, its record committed, never published.
    assert json.loads((pilots / "short" / "pilot.json").read_text())["flags"] == ["--epochs", "1", "--max-steps", "1"]
    assert {p.name for p in (pilots / "short").iterdir()} == {
        "pilot.json", "train_config.json", "val_metrics.json", "metrics.json", "train.log.gz"}
    assert b"validation epoch 1" in gzip.decompress((pilots / "short" / "train.log.gz").read_bytes())
    assert json.loads((pilots / "short" / "train_config.json").read_text())["train"]["max_steps"] == 1
    assert store.seed_dirs(variants.variant_named("middle_cc"), zoo).keys() == {0}
    # Started again, it finds everything landed and trains nothing.
    assert queue.run() == 0
    lines = queue.status()
    assert [line.split()[1] for line in lines[:3]] == ["committed", "published", "committed"]
    assert lines[3].startswith("total left: est. 0 core-min") and "fits" in lines[4]
    # A new machine (no runs/): nothing landed is trained again, and a fine-tune starts from the committed pretrain.
    shutil.rmtree(runs)
    queue_file.write_text(queue_file.read_text() + "early 0\n")
    queue = load_queue(queue_file, **kw)
    assert [queue.next_command(r) is None for r in queue.runs] == [True, True, True, False]
    assert _flag(queue.next_command(queue.runs[3]), "--init-from") == str(zoo / "lo-pretrain")
    assert queue.waits_on(queue.runs[3]) == (None, None)


def test_a_failed_or_missing_source_fails_only_its_dependants_saying_why(tmp_path):
    f = tmp_path / "queue.txt"
    f.write_text("early 1\npretrain lo 1\nfutr3d_lr 1\n")  # early listed before its source: it waits for it
    queue = load_queue(f, runs_dir=tmp_path / "runs", zoo_dir=tmp_path / "zoo", pilot_dir=tmp_path / "pilot",
                       preset="tiny", workers=0, extra_args=f"--dataroot {tmp_path / 'no-data'}")
    assert "cannot start: its source trans_lo-seed1 is not in this queue" in queue.run_status(queue.runs[2]).where
    assert queue.run_status(queue.runs[0]).where == "not started, after lo-pretrain-seed1"
    # The pretrain's `main.py train` exits 2 on the missing dataset: it fails, early-seed1 with it, said so.
    assert queue.run() == 1
    assert queue.failed["lo-pretrain-seed1"].startswith("exit 2")
    assert queue.failed["early-seed1"].startswith("its source lo-pretrain-seed1 failed (exit 2")
    assert "not in this queue" in queue.failed["futr3d_lr-seed1"]


def test_a_run_locked_elsewhere_is_not_started_twice(tmp_path):
    first = run_lock(tmp_path, "lo-pretrain")
    assert first is not None and run_lock(tmp_path, "lo-pretrain") is None  # a second queue skips it
    other = run_lock(tmp_path, "lo-seed1")
    assert other is not None
    os.close(first)
    os.close(other)
    again = run_lock(tmp_path, "lo-pretrain")
    assert again is not None
    os.close(again)
