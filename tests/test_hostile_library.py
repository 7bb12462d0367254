"""Issue 12, library side: hostile inputs fail with one clear error naming the file or field, and a crash
or a kill loses nothing (atomic writes, resumable validation, no overwritten checkpoints)."""

from __future__ import annotations

import json
import logging
import math
import os
import shutil
from pathlib import Path

import numpy as np
import pytest
import torch
from drive_factory import write_tiny_dataset
from safetensors.torch import load_file, save_file

import lirafusion.files
import lirafusion.train as train_module
from lirafusion.config import DetectorConfig, TrainConfig, preset
from lirafusion.data.calibration import load_calibration_json
from lirafusion.data.nuscenes_frames import NuScenesFrames
from lirafusion.data.pointfiles import read_lidar_bin, read_radar_pcd
from lirafusion.errors import (
    CheckpointError,
    ConfigError,
    DataFileError,
    DatasetError,
    RunFolderError,
)
from lirafusion.eval.results_json import read_results, write_results
from lirafusion.eval.validation import ValidationResult, read_history, write_history
from lirafusion.model.checkpoint import load_checkpoint, save_checkpoint
from lirafusion.model.checkpoint_files import checkpoint_paths
from lirafusion.model.detector import build_detector
from lirafusion.train import gt_database_for, load_state, train
from lirafusion.zoo.store import ZOO_DIR

pytestmark = pytest.mark.usefixtures("one_thread")

MINI = {"train_split": "mini_train", "val_split": "mini_val"}
FAST = dict(epochs=1, batch_size=2, workers=0, gt_paste=False, augment=False, **MINI)


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    root, drive = write_tiny_dataset(tmp_path_factory.mktemp("hostile"), n_scenes=2, n_keyframes=4,
                                     scene_names=["scene-0061", "scene-0103"])
    return root, drive.version


@pytest.fixture(scope="module")
def tiny_ckpt(tmp_path_factory):
    torch.manual_seed(0)
    cfg = preset("tiny", "lo")
    stem = tmp_path_factory.mktemp("ckpt") / "model"
    save_checkpoint(stem, build_detector(cfg), cfg)
    return stem, cfg


def _copy_ckpt(stem: Path, dest: Path) -> Path:
    dest.mkdir(parents=True, exist_ok=True)
    for p in checkpoint_paths(stem):
        shutil.copy(p, dest / p.name)
    return dest / stem.name


# --- item 2: train --out into a checkpoint folder ---------------------------------------------------


def test_item2_train_refuses_a_checkpoint_folder_without_state(dataset, tmp_path, caplog):
    from commands import main

    root, version = dataset
    run = tmp_path / "lo"
    shutil.copytree(ZOO_DIR / "lo", run)
    before = {p.name: p.read_bytes() for p in run.iterdir() if p.is_file()}  # seed<k>/ folders aside
    with pytest.raises(RunFolderError, match="holds a checkpoint .* --overwrite"):
        train(TrainConfig(**FAST), preset("tiny", "lo"), root, version, run)
    args = ["train", "--preset", "tiny", "--fusion", "lo", "--dataroot", str(root), "--epochs", "1", "--batch-size",
            "2", "--workers", "0", "--no-gt-paste", "--no-augment", "--train-split", "mini_train", "--val-split",
            "mini_val", "--out", str(run)]
    with caplog.at_level(logging.ERROR):
        assert main(args) == 2
    assert "--overwrite" in caplog.text
    assert {p.name: p.read_bytes() for p in run.iterdir() if p.is_file()} == before  # nothing touched
    assert main([*args, "--overwrite"]) == 0
    meta = json.loads((run / "model.json").read_text())
    assert meta["preset"] == "tiny" and meta["extra"]["val"]["epoch"] == 1


def test_item2_train_split_bogus_is_one_clear_error(dataset, tmp_path, caplog):
    from commands import main

    root, version = dataset
    with pytest.raises(DatasetError, match="unknown split 'bogus'"):
        train(TrainConfig(**{**FAST, "train_split": "bogus"}), preset("tiny", "lo"), root, version, tmp_path / "a")
    with caplog.at_level(logging.ERROR):
        rc = main(["train", "--preset", "tiny", "--dataroot", str(root), "--train-split", "bogus", "--workers", "0",
                   "--no-gt-paste", "--out", str(tmp_path / "b")])
    assert rc == 2 and "unknown split 'bogus'" in caplog.text


def test_item2_pickled_state_is_refused_without_suggesting_unpickling(tmp_path):
    import pickle

    path = tmp_path / "state.pt"
    torch.save({"model": {}, "optimizer": {}, "epoch": 1, "step": 1, "x": ValueError("not a tensor")}, path)
    with pytest.raises(RunFolderError) as e:
        load_state(path)
    assert str(path) in str(e.value) and "weights_only" not in str(e.value)
    path.write_bytes(pickle.dumps(ValueError("x")))
    with pytest.raises(RunFolderError, match="not a training state"):
        load_state(path)


# --- item 3: config ranges, header shapes, non-finite weights -------------------------------------


@pytest.mark.parametrize("field, value, named", [
    (("head", "score_threshold"), math.nan, "score_threshold"),
    (("head", "post_max_size"), -1, "post_max_size"),
    (("head", "top_k"), 0, "top_k"),
    (("lidar", "stem_channels"), 200000, "stem_channels"),
    (("lidar", "voxel", "voxel_size"), [1e-4, 1e-4, 0.2], "voxel_size"),
    (("radar", "pillar", "max_voxels_test"), 10**12, "max_voxels_test"),
    (("input", "point_range"), [0, 0, 0, -1, 1, 1], "point_range"),
    (("input", "lidar_sweeps"), 0, "lidar_sweeps"),
    (("head", "code_weights"), [math.inf] * 10, "code_weights"),
    (("head", "nms_min_radius"), [1.0], "nms_min_radius"),
])
def test_item3_config_values_are_range_checked(field, value, named):
    d = preset("tiny").to_dict()
    target = d
    for k in field[:-1]:
        target = target[k]
    target[field[-1]] = value
    with pytest.raises(ConfigError, match=f"config.{field[0]}.*{named}"):
        DetectorConfig.from_dict(d)


def test_item3_voxel_grid_size_is_bounded():
    d = preset("tiny").to_dict()
    d["input"]["point_range"] = [-5000, -5000, -5, 5000, 5000, 3]
    with pytest.raises(ConfigError, match="lidar.voxel.voxel_size .* grid"):
        DetectorConfig.from_dict(d)


def test_item3_checkpoint_json_with_bad_values_is_refused_before_building(tiny_ckpt, tmp_path):
    stem = _copy_ckpt(tiny_ckpt[0], tmp_path)
    doc = json.loads(stem.with_suffix(".json").read_text())
    doc["config"]["lidar"]["stem_channels"] = 200000
    stem.with_suffix(".json").write_text(json.dumps(doc))
    with pytest.raises(DataFileError, match="stem_channels"):
        load_checkpoint(stem)


def test_item3_header_shapes_are_compared_before_allocating(tiny_ckpt, tmp_path, monkeypatch):
    stem = _copy_ckpt(tiny_ckpt[0], tmp_path)
    doc = json.loads(stem.with_suffix(".json").read_text())
    doc["config"]["head"]["head_channels"] = 32  # valid, but not these weights
    stem.with_suffix(".json").write_text(json.dumps(doc))
    built_on = []

    def spy(config):
        built_on.append(torch.empty(0).device.type)
        return build_detector(config)

    monkeypatch.setattr("lirafusion.model.checkpoint.build_detector", spy)
    with pytest.raises(CheckpointError, match=r"do not fit the config in model.json: .*head.*checkpoint shape"):
        load_checkpoint(stem)
    assert built_on == ["meta"]  # the real model was never built


def test_item3_nonfinite_weights_are_refused_naming_the_tensor(tiny_ckpt, tmp_path):
    stem = _copy_ckpt(tiny_ckpt[0], tmp_path)
    weights = stem.with_suffix(".safetensors")
    state = load_file(str(weights))
    name = next(k for k, v in state.items() if v.is_floating_point() and v.numel() > 1)
    state[name] = torch.full_like(state[name], math.nan)
    save_file(state, str(weights))
    with pytest.raises(CheckpointError, match=f"NaN/Inf values: {name}"):
        load_checkpoint(stem)


def test_item3_committed_zoo_still_loads():
    _, cfg = load_checkpoint(ZOO_DIR / "lo")
    assert cfg.preset == "lite"


# --- item 5: the GT database cache is keyed by content ---------------------------------------------


def test_item5_gt_database_of_two_datasets_named_alike_differ(tmp_path):
    cache = tmp_path / "cache"
    dbs = []
    for sub, seed in (("a", 0), ("b", 1)):
        root, drive = write_tiny_dataset(tmp_path / sub, n_scenes=1, n_keyframes=2, seed=seed)
        assert root.name == "nuscenes"
        frames = NuScenesFrames.for_inputs(root, drive.version, preset("tiny").input)
        tokens = frames.sample_tokens()
        dbs.append(gt_database_for(frames, tokens, "train", cache))
    assert dbs[0].root != dbs[1].root
    assert len(list(cache.glob("nuscenes-*"))) == 4  # two databases and their locks
    # The same dataset again reuses its database.
    frames = NuScenesFrames.for_inputs(tmp_path / "a" / "nuscenes", drive.version, preset("tiny").input)
    assert gt_database_for(frames, frames.sample_tokens(), "train", cache).root == dbs[0].root


# --- item 6: a kill during the final validation ----------------------------------------------------


def test_item6_resume_redoes_an_interrupted_final_validation(dataset, tmp_path, monkeypatch):
    root, version = dataset
    run = tmp_path / "run"
    cfg = TrainConfig(**{**FAST, "epochs": 2, "val_every": 100})  # only the final epoch validates
    real_validate = train_module.validate

    def killed(*a, **kw):
        raise KeyboardInterrupt("killed during validation")

    monkeypatch.setattr(train_module, "validate", killed)
    with pytest.raises(KeyboardInterrupt):
        train(cfg, preset("tiny", "lo"), root, version, run)
    assert load_state(run / "state.pt")["epoch"] == 2 and not (run / "model.json").exists()
    calls = []

    def counted(*a, **kw):
        calls.append(1)
        return real_validate(*a, **kw)

    monkeypatch.setattr(train_module, "validate", counted)
    final = train(cfg, preset("tiny", "lo"), root, version, run)
    assert len(calls) == 1 and final.epoch == 2
    assert [h.epoch for h in read_history(run / "metrics.json")] == [2]
    assert json.loads((run / "model.json").read_text())["extra"]["val"]["epoch"] == 2
    train(cfg, preset("tiny", "lo"), root, version, run)  # done: a further resume does not validate again
    assert len(calls) == 1


def test_item6_publish_refuses_a_checkpoint_whose_validation_is_not_the_last(tmp_path):
    from lirafusion.zoo import store

    run = tmp_path / "run"
    shutil.copytree(ZOO_DIR / "lo", run)
    last = _checkpoint_val_epoch(run)  # the validation the committed checkpoint ends with
    write_history(run / "metrics.json", [_result(last), _result(last + 1)])
    with pytest.raises(ValueError, match=rf"validation \(epoch {last}\) is not the run's last \({last + 1}"):
        store.publish(run, "lo", zoo=tmp_path / "zoo")
    assert not (tmp_path / "zoo").exists()


# --- item 7: atomic writes -------------------------------------------------------------------------


@pytest.fixture
def crash_after_temp(monkeypatch):
    """os.replace raises once the temporary file is written, as a crash before the rename would."""

    def crash(src, dst):
        assert Path(src).exists()
        raise OSError("crash before replace")

    monkeypatch.setattr(lirafusion.files.os, "replace", crash)


def _checkpoint_val_epoch(run: Path) -> int:
    """The epoch of the validation a run's checkpoint records (the zoo's models differ in length)."""
    return json.loads((run / "model.json").read_text())["extra"]["val"]["epoch"]


def _result(epoch: int) -> ValidationResult:
    return ValidationResult(0.5, 0.6, {"mean_dist_aps": {"car": 0.5}}, 1, epoch, 10)


def test_item7_writers_leave_the_old_file_on_a_crash(tiny_ckpt, tmp_path, request):
    stem = _copy_ckpt(tiny_ckpt[0], tmp_path / "ckpt")
    results = {"meta": {}, "results": {"t": []}}
    write_results(tmp_path / "results.json", results)
    _result(1).write(tmp_path / "val.json")
    write_history(tmp_path / "hist.json", [_result(1)])
    model = build_detector(tiny_ckpt[1])
    opt = torch.optim.SGD(model.parameters(), lr=0.1)
    train_module.save_state(tmp_path / "state.pt", model, opt, 1, 1)
    files = [stem.with_suffix(".json"), stem.with_suffix(".safetensors"), tmp_path / "results.json",
             tmp_path / "val.json", tmp_path / "hist.json", tmp_path / "state.pt"]
    before = {p: p.read_bytes() for p in files}
    request.getfixturevalue("crash_after_temp")
    for write in (lambda: save_checkpoint(stem, model, tiny_ckpt[1], {"new": 1}),
                  lambda: write_results(tmp_path / "results.json", {"meta": {}, "results": {"u": []}}),
                  lambda: _result(2).write(tmp_path / "val.json"),
                  lambda: write_history(tmp_path / "hist.json", [_result(1), _result(2)]),
                  lambda: train_module.save_state(tmp_path / "state.pt", model, opt, 2, 2)):
        with pytest.raises(OSError, match="crash before replace"):
            write()
    assert {p: p.read_bytes() for p in files} == before
    leftovers = [p.name for p in tmp_path.rglob(".*")]
    assert leftovers == [], leftovers  # no temporary files left behind


def test_item7_checkpoint_pair_is_replaced_together(tiny_ckpt, tmp_path, monkeypatch):
    import lirafusion.model.checkpoint as checkpoint_module

    stem = _copy_ckpt(tiny_ckpt[0], tmp_path)
    before = {p: p.read_bytes() for p in checkpoint_paths(stem)}

    def json_half_fails(path, text):  # the new weights are written by now, under a temporary name
        assert (tmp_path / ".model.safetensors.new").exists()
        raise OSError("crash writing the JSON half")

    monkeypatch.setattr(checkpoint_module, "atomic_write_text", json_half_fails)
    with pytest.raises(OSError, match="JSON half"):
        save_checkpoint(stem, build_detector(tiny_ckpt[1]), tiny_ckpt[1], {"new": 1})
    assert {p: p.read_bytes() for p in checkpoint_paths(stem)} == before  # old weights with the old JSON
    assert not list(tmp_path.glob(".*"))


def test_item7_zoo_publish_copies_atomically(tmp_path, request):
    from lirafusion.zoo import store

    run = tmp_path / "run"
    shutil.copytree(ZOO_DIR / "lo", run)
    last = _checkpoint_val_epoch(run)
    write_history(run / "metrics.json", [_result(last)])
    out = store.publish(run, "lo", zoo=tmp_path / "zoo")
    before = {p.name: p.read_bytes() for p in out.iterdir()}
    write_history(run / "metrics.json", [_result(last - 1), _result(last)])
    request.getfixturevalue("crash_after_temp")
    with pytest.raises(OSError, match="crash before replace"):
        store.publish(run, "lo", zoo=tmp_path / "zoo")
    assert {p.name: p.read_bytes() for p in out.iterdir()} == before


# --- item 12: calibration values ------------------------------------------------------------------


@pytest.mark.parametrize("rec, named", [
    ({"translation": [0, 0, 0], "rotation": [0, 0, 0, 0]}, "norm 0"),
    ({"translation": [0, math.nan, 0], "rotation": [1, 0, 0, 0]}, "'translation' must be 3 finite numbers"),
    ({"translation": 5, "rotation": [1, 0, 0, 0]}, "'translation' must be 3 finite numbers"),
    ({"translation": [0, 0, 0], "rotation": [1, 0, "x", 0]}, "'rotation' must be 4 finite numbers"),
    ({"translation": [0, 0, 0], "rotation": [1, 0, 0]}, "'rotation' must be 4 finite numbers"),
])
def test_item12_calibration_values_are_checked(tmp_path, rec, named):
    path = tmp_path / "calib.json"
    path.write_text(json.dumps(rec))  # json writes NaN as NaN, which Python's reader accepts
    with pytest.raises(DataFileError, match=f"calib.json: calibration .*{named}"):
        load_calibration_json(path)


def test_item12_calibration_quaternion_is_normalised_only_when_nearly_unit(tmp_path):
    path = tmp_path / "calib.json"
    path.write_text(json.dumps({"translation": [1, 2, 3], "rotation": [1.0005, 0, 0, 0]}))
    assert load_calibration_json(path).mount.rotation.tolist() == [1, 0, 0, 0]
    path.write_text(json.dumps({"translation": [1, 2, 3], "rotation": [2, 0, 0, 0]}))  # issue 26: a typo, not a rotation
    with pytest.raises(DataFileError, match=r"'rotation' \[2.0, 0.0, 0.0, 0.0\] has norm 2;"):
        load_calibration_json(path)


# --- item 13: messages that say what is wrong ------------------------------------------------------


def test_item13_lidar_directory_and_pipe(tmp_path):
    d = tmp_path / "dir.pcd.bin"
    d.mkdir()
    with pytest.raises(DataFileError, match="is a directory"):
        read_lidar_bin(d)
    with pytest.raises(DataFileError, match="is a directory"):
        read_radar_pcd(d)
    fifo = tmp_path / "pipe.pcd.bin"
    os.mkfifo(fifo)
    with pytest.raises(DataFileError, match="not a regular file"):
        read_lidar_bin(fifo)
    with pytest.raises(DataFileError, match="not a regular file"):
        read_radar_pcd(fifo)


def test_item13_unreadable_safetensors_is_not_reported_missing(tiny_ckpt, tmp_path):
    stem = _copy_ckpt(tiny_ckpt[0], tmp_path)
    weights = stem.with_suffix(".safetensors")
    weights.unlink()
    weights.mkdir()  # exists, but cannot be read (permissions do not stop root)
    with pytest.raises(DataFileError) as e:
        load_checkpoint(stem)
    assert "does not exist" not in str(e.value) and "not a regular file" in str(e.value)


def test_item13_results_without_samples_and_with_empty_samples(tmp_path):
    path = tmp_path / "r.json"
    meta = {"use_camera": False, "use_lidar": True, "use_radar": True, "use_map": False, "use_external": False}
    path.write_text(json.dumps({"meta": meta, "results": {}}))
    with pytest.raises(DataFileError, match='"results" holds no sample'):
        read_results(path)
    path.write_text(json.dumps({"meta": meta, "results": {"a": [], "b": []}}))
    got = read_results(path)
    assert got.predictions.tokens == ("a", "b") and len(got.predictions.boxes) == 0
    assert np.asarray(got.predictions.boxes.translation).shape == (0, 3)
