"""`train` as a careless user runs it (issue 26, and `--init-from`): an `--out` inside the committed zoo, a resume
of a folder trained as another model, missing validation files, a failed start; and a warm start that begins
from the source's weights and is recorded."""

from __future__ import annotations

import json
import logging
import shutil
from pathlib import Path

import pytest
import torch
from drive_factory import write_tiny_dataset

from lirafusion.config import preset
from lirafusion.errors import CheckpointError, DatasetError, RunFolderError
from lirafusion.model.checkpoint import load_checkpoint
from lirafusion.run_files import RUN_CONFIG, RUN_LOG, STATE_FILE
from lirafusion.train import TrainConfig, load_state, train
from lirafusion.zoo.store import ZOO_DIR

pytestmark = pytest.mark.usefixtures("one_thread")

MINI = dict(train_split="mini_train", val_split="mini_val")
FAST = dict(epochs=1, batch_size=2, workers=0, gt_paste=False, augment=False, val_every=100, **MINI)


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    root, drive = write_tiny_dataset(tmp_path_factory.mktemp("hostile-train"), n_scenes=2, n_keyframes=4,
                                     scene_names=["scene-0061", "scene-0103"])
    return root, drive.version


@pytest.fixture(scope="module")
def lo_run(dataset, tmp_path_factory):
    root, version = dataset
    run = tmp_path_factory.mktemp("lo") / "run"
    train(TrainConfig(**FAST), preset("tiny", "lo"), root, version, run)
    return run


def _args(root, version, out, *extra):
    return ["train", "--preset", "tiny", "--dataroot", str(root), "--version", version, "--epochs", "1",
            "--batch-size", "2", "--workers", "0", "--no-gt-paste", "--no-augment", "--train-split", "mini_train",
            "--val-split", "mini_val", "--val-every", "100", "--out", str(out), *extra]


def _one_error_line(caplog) -> str:
    errors = [r for r in caplog.records if r.levelno >= logging.ERROR]
    assert len(errors) == 1 and "Traceback" not in caplog.text
    return errors[0].getMessage()


def test_out_inside_the_committed_zoo_is_refused_and_nothing_is_made(dataset, caplog):
    from commands import main

    root, version = dataset
    for out in (ZOO_DIR / "lo", ZOO_DIR / "a-new-folder", ZOO_DIR):
        before = out.exists() and sorted(p.name for p in out.iterdir())
        assert main(_args(root, version, out, "--overwrite")) == 2
        assert "inside the committed zoo" in _one_error_line(caplog) and "publish" in caplog.text
        assert (out.exists() and sorted(p.name for p in out.iterdir())) == before
        caplog.clear()
    assert not (ZOO_DIR / "a-new-folder").exists() and not (ZOO_DIR.parent / "gt_database").exists()


def test_a_resume_as_another_model_is_refused_in_one_line_before_any_work(dataset, lo_run, tmp_path, monkeypatch,
                                                                          caplog):
    from commands import main

    root, version = dataset
    run = tmp_path / "run"
    shutil.copytree(lo_run, run)
    import lirafusion.train as train_module

    def no_work(*a, **kw):
        raise AssertionError("data was read before the resume was checked")

    monkeypatch.setattr(train_module, "load_train_data", no_work)
    for flags, asked in ((["--fusion", "full"], "fusion full, gate channel_specific"),
                         (["--fusion", "lo", "--head", "trans"], "head trans"),
                         (["--fusion", "lo", "--preset", "lite"], "preset lite")):
        assert main([*_args(root, version, run), *flags]) == 2
        line = _one_error_line(caplog)
        assert str(run) in line and "trained as preset tiny, head center, fusion lo, 10 classes" in line
        assert asked in line and "--overwrite" in line
        caplog.clear()
    monkeypatch.undo()
    # --overwrite starts afresh there: the new model's first epoch, not the old run's second.
    assert main([*_args(root, version, run), "--fusion", "full", "--overwrite"]) == 0
    assert load_state(run / STATE_FILE)["epoch"] == 1
    assert json.loads((run / RUN_CONFIG).read_text())["detector"]["fusion"]["mode"] == "full"


def test_missing_validation_files_are_found_before_the_first_epoch_and_leave_no_folder(tmp_path, caplog):
    from commands import main
    from lirafusion.data.nuscenes_frames import NuScenesFrames
    from lirafusion.train import sample_files

    root, drive = write_tiny_dataset(tmp_path / "data", n_scenes=2, n_keyframes=4,
                                     scene_names=["scene-0061", "scene-0103"])
    frames = NuScenesFrames.for_inputs(root, drive.version, preset("tiny").input)
    val = frames.sample_tokens(frames.split_scene_names("mini_val"))
    gone = sample_files(frames, val[-1])[0]
    gone.unlink()
    run = tmp_path / "runs" / "run"
    assert main(_args(root, drive.version, run)) == 2
    line = _one_error_line(caplog)
    assert "'mini_val' split" in line and str(gone) in line
    assert not run.exists()  # a failed start leaves no run folder
    with pytest.raises(DatasetError, match="mini_val"):  # the library says the same, before any training step
        train(TrainConfig(**FAST), preset("tiny", "lo"), root, drive.version, run)
    assert not run.exists() and not (tmp_path / "runs" / "gt_database").exists()


def test_init_from_starts_a_fresh_run_from_the_sources_weights_and_records_it(dataset, lo_run, tmp_path):
    root, version = dataset
    source = load_checkpoint(lo_run / "model")[0].state_dict()
    run = tmp_path / "early"
    # An lr so small that one step leaves every parameter where the warm start put it.
    cfg = TrainConfig(**{**FAST, "max_steps": 1, "lr": 1e-12, "init_from": str(lo_run)})
    train(cfg, preset("tiny", "early"), root, version, run)
    model = load_checkpoint(run / "model")[0]
    params = dict(model.named_parameters())
    recorded = json.loads((run / RUN_CONFIG).read_text())["init_from"]
    assert recorded["source"].startswith(str(lo_run)) and recorded["copied"] > 20 and recorded["padded"]
    (padded,) = [p.split()[0] for p in recorded["padded"]]  # the first sparse conv gains the radar columns
    k = source[padded].shape[1]
    torch.testing.assert_close(params[padded][:, :k], source[padded], atol=1e-9, rtol=0)
    assert params[padded][:, k:].abs().max() < 1e-9
    copied = [n for n, p in params.items() if n in source and source[n].shape == p.shape]
    assert len(copied) > 20
    for name in copied:
        torch.testing.assert_close(params[name], source[name], atol=1e-9, rtol=0)
    log = (run / RUN_LOG).read_text()
    assert f"init-from {lo_run}" in log and "zero-padded" in log
    # Resumed, the state holds the weights: the warm start is not applied again, and stays recorded.
    cfg.epochs, cfg.max_steps = 2, None
    train(cfg, preset("tiny", "early"), root, version, run)
    assert "is not applied" in (run / RUN_LOG).read_text()
    assert json.loads((run / RUN_CONFIG).read_text())["init_from"] == recorded


def test_init_from_a_missing_or_other_preset_source_is_refused_before_any_work(dataset, lo_run, tmp_path,
                                                                                monkeypatch):
    import lirafusion.train as train_module

    def no_work(*a, **kw):
        raise AssertionError("data was read before the source was checked")

    monkeypatch.setattr(train_module, "load_train_data", no_work)
    root, version = dataset
    cfg = TrainConfig(**{**FAST, "init_from": str(tmp_path / "nothing")})
    with pytest.raises(RunFolderError, match="--init-from .*nothing: no such run folder"):
        train(cfg, preset("tiny", "early"), root, version, tmp_path / "run")
    cfg = TrainConfig(**{**FAST, "init_from": str(lo_run)})
    with pytest.raises(CheckpointError, match="trained at preset tiny, this run is lite"):
        train(cfg, preset("lite", "early"), root, version, tmp_path / "run")
    assert not (tmp_path / "run").exists()
