"""`main.py detect` on user point files and on dataset samples: multi-sweep input gives the validation
path's boxes, placement of radar by mount, the too-few-sweeps warning, JSON output, clear errors (exit 2)."""

from __future__ import annotations

import dataclasses
import json
import logging
import shutil
from pathlib import Path

import numpy as np
import pytest
import torch
from drive_factory import write_tiny_dataset
from test_model_detector import make_frame

from commands import main
from lirafusion.config import FusionMode, preset
from lirafusion.data.calibration import standard_mounts
from lirafusion.data.nuscenes_frames import NuScenesFrames
from lirafusion.data.pointfiles import radar_points, write_lidar_bin, write_radar_pcd
from lirafusion.data.schema import LIDAR, RADAR
from lirafusion.data.sensors import LIDAR_CHANNEL, RADAR_CHANNELS
from lirafusion.geometry import invert_transform, transform_matrix
from lirafusion.model import detect
from lirafusion.model.checkpoint import load_checkpoint, save_checkpoint
from lirafusion.model.checkpoint_files import read_checkpoint_config
from lirafusion.model.detector import build_detector
from lirafusion.model.predict import predict
from lirafusion.sim.datasets import generate, preset_config, with_duration
from lirafusion.zoo.store import ZOO_DIR, default_checkpoint

pytestmark = pytest.mark.usefixtures("one_thread")


def _radar_file(path, xyz, v=(2.0, 0.0)):
    pts = radar_points(len(xyz))
    pts["x"], pts["y"], pts["z"] = np.asarray(xyz, np.float32).T
    pts["vx_comp"], pts["vy_comp"] = v
    pts["rcs"] = 8.0
    pts["ambig_state"] = 3  # a valid return for RadarFilter(): invalid 0, dyn_prop 0, ambig 3, pdh0 0
    write_radar_pcd(path, pts)
    return path


# The seeded multi-sweep model and the dataset sample of the validation-path tests: 3 LiDAR sweeps and
# 2 per radar sensor, keyframe included (the tiny preset's own 1 / 1 would not exercise the sweeps).
MULTI_LIDAR_SWEEPS, MULTI_RADAR_SWEEPS = 3, 2


@pytest.fixture(scope="module")
def files(tmp_path_factory):
    d = tmp_path_factory.mktemp("detect")
    frame = make_frame(0)
    lidar = frame.lidar.copy()
    lidar[:, 4] = 7  # the file's ring column: must not reach the model as dt
    write_lidar_bin(d / "lidar.pcd.bin", lidar)
    _radar_file(d / "front.pcd", [[10.0, 0.0, 0.5], [20.0, 3.0, 0.5]])
    torch.manual_seed(0)
    cfg = preset("tiny", fusion=FusionMode.FULL)
    save_checkpoint(d / "ckpt" / "model", build_detector(cfg), cfg)
    torch.manual_seed(0)
    multi = dataclasses.replace(cfg, input=dataclasses.replace(cfg.input, lidar_sweeps=MULTI_LIDAR_SWEEPS,
                                                               radar_sweeps=MULTI_RADAR_SWEEPS))
    save_checkpoint(d / "multi" / "model", build_detector(multi), multi)
    return d


@dataclasses.dataclass
class Sample:
    """One dataset sample and its sweep files as a user would hold them: copies named as nuScenes names
    them, one folder per sensor, and an ego-pose JSON built from the dataset's tables."""

    dataroot: Path
    version: str
    token: str
    lidar: list[Path]  # newest (the keyframe) first
    radar: dict[str, list[Path]]  # per channel, its keyframe sweep first
    poses: Path


def _user_sample(root: Path, dataroot: Path, version: str, lidar_sweeps: int, radar_sweeps: int) -> Sample:
    """A dataset's last keyframe as a user holds it: its sweep files (one more per sensor than the model
    takes) copied into one folder per sensor, and their ego poses in one JSON."""
    frames = NuScenesFrames(dataroot, version)
    nusc = frames.nusc
    token = frames.scenes[0].sample_tokens[-1]  # the last keyframe: every sensor has older sweeps
    data = nusc.get("sample", token)["data"]

    def chain(channel: str, n: int) -> list[dict]:
        out = [nusc.get("sample_data", data[channel])]
        while len(out) < n and out[-1]["prev"]:
            out.append(nusc.get("sample_data", out[-1]["prev"]))
        assert len(out) == n
        return out

    # One sweep more than the model takes per sensor: detect must keep the newest ones, as the loader does.
    sweeps = {LIDAR_CHANNEL: chain(LIDAR_CHANNEL, lidar_sweeps + 1)}
    sweeps.update({ch: chain(ch, radar_sweeps + 1) for ch in RADAR_CHANNELS})
    user = root / "user"
    copied: dict[str, list[Path]] = {}
    poses = {}
    for channel, sds in sweeps.items():
        (user / channel).mkdir(parents=True)
        copied[channel] = [Path(shutil.copy(dataroot / sd["filename"], user / channel)) for sd in sds]
        for sd in sds:
            ego = nusc.get("ego_pose", sd["ego_pose_token"])
            poses[Path(sd["filename"]).name] = {k: ego[k] for k in ("translation", "rotation", "timestamp")}
    (user / "poses.json").write_text(json.dumps(poses))
    lidar = copied.pop(LIDAR_CHANNEL)
    return Sample(dataroot, version, token, lidar, copied, user / "poses.json")


@pytest.fixture(scope="module")
def sample(tmp_path_factory):
    root = tmp_path_factory.mktemp("dataset")
    dataroot, drive = write_tiny_dataset(root, n_scenes=1, n_keyframes=3)
    return _user_sample(root, dataroot, drive.version, MULTI_LIDAR_SWEEPS, MULTI_RADAR_SWEEPS)


ZOO_FULL_CS = ZOO_DIR / "full_cs"
DEMO_TEST_SECONDS = 1.0  # one simulated demo scene of two keyframes: every sensor has the sweeps lite needs


@pytest.fixture(scope="module")
def demo_sample(tmp_path_factory):
    """The demo preset's simulator (shortened) and the committed lite zoo model's own sweep counts."""
    root = tmp_path_factory.mktemp("demo")
    cfg = with_duration(preset_config("demo", n_scenes=1), DEMO_TEST_SECONDS)
    dataroot = generate(cfg, root / "data", seed=0, progress=False)
    inputs = read_checkpoint_config(ZOO_FULL_CS).input
    return _user_sample(root, dataroot, cfg.version, inputs.lidar_sweeps, inputs.radar_sweeps)


def _validation_rows(sample: Sample, ckpt: Path) -> list[dict]:
    model, config = load_checkpoint(ckpt)
    frames = NuScenesFrames.for_inputs(sample.dataroot, sample.version, config.input)
    _, preds = predict(model, frames, [sample.token], config.input, progress=False)
    return detect.boxes_to_json(preds[sample.token])


def _assert_same_boxes(got: list[dict], want: list[dict]) -> None:
    assert len(got) == len(want) and want
    assert [r["label"] for r in got] == [r["label"] for r in want]
    for key in ("center", "size", "yaw", "velocity", "score"):
        np.testing.assert_allclose([r[key] for r in got], [r[key] for r in want], rtol=1e-6, atol=1e-6, err_msg=key)


def _detect_json(argv: list[str], out: Path) -> list[dict]:
    assert main(["detect", *argv, "--out", str(out), "--precision", "fp32"]) == 0
    return json.loads(out.read_text())


def test_sample_token_gives_the_validation_boxes(sample, files, tmp_path):
    rows = _detect_json(["--dataroot", str(sample.dataroot), "--version", sample.version, "--sample", sample.token,
                         "--checkpoint", str(files / "multi")], tmp_path / "sample.json")
    _assert_same_boxes(rows, _validation_rows(sample, files / "multi"))


def test_sweep_files_with_poses_give_the_validation_boxes(sample, files, tmp_path, caplog):
    # LiDAR as a folder; radar sweeps repeated per channel, oldest first: the order comes from the timestamps.
    radar = [f"{ch}={p}" for ch, paths in sample.radar.items() for p in reversed(paths)]
    argv = ["--lidar", str(sample.lidar[0].parent), *(a for r in radar for a in ("--radar", r)),
            "--poses", str(sample.poses), "--checkpoint", str(files / "multi")]
    with caplog.at_level(logging.INFO):
        rows = _detect_json(argv, tmp_path / "files.json")
    _assert_same_boxes(rows, _validation_rows(sample, files / "multi"))
    assert "expect lower accuracy" not in caplog.text
    assert f"LiDAR: using the newest {MULTI_LIDAR_SWEEPS} of {MULTI_LIDAR_SWEEPS + 1} sweeps" in caplog.text


@pytest.mark.skipif(not (ZOO_FULL_CS / "model.safetensors").exists(), reason="the committed zoo is not checked out")
def test_zoo_model_on_demo_sweep_files_gives_the_validation_boxes(demo_sample, tmp_path, caplog):
    want = _validation_rows(demo_sample, ZOO_FULL_CS)
    assert len(want) > 3  # a trained model finds the simulated objects
    radar = [a for ch, paths in demo_sample.radar.items() for p in paths for a in ("--radar", f"{ch}={p}")]
    with caplog.at_level(logging.WARNING):
        files_rows = _detect_json(["--lidar", str(demo_sample.lidar[0].parent), *radar, "--poses",
                                   str(demo_sample.poses), "--checkpoint", str(ZOO_FULL_CS)], tmp_path / "files.json")
        sample_rows = _detect_json(["--dataroot", str(demo_sample.dataroot), "--sample", demo_sample.token,
                                    "--checkpoint", str(ZOO_FULL_CS)], tmp_path / "sample.json")
    _assert_same_boxes(files_rows, want)
    _assert_same_boxes(sample_rows, want)
    assert "expect lower accuracy" not in caplog.text


def test_sweep_files_assemble_the_loaders_points(sample, files):
    """The points themselves, not only the boxes: the same rows as the loader's frame, to the bit."""
    _, config = load_checkpoint(files / "multi")
    frame = NuScenesFrames.for_inputs(sample.dataroot, sample.version, config.input).frame(sample.token)
    poses = detect.read_poses(sample.poses)
    lidar = detect.order_sweeps(list(reversed(sample.lidar)), poses, "LiDAR")
    radar = {ch: detect.order_sweeps(paths, poses, ch) for ch, paths in sample.radar.items()}
    inputs = detect.assemble_files(lidar, radar, config.input, poses, {})
    np.testing.assert_array_equal(inputs.lidar, frame.lidar)
    np.testing.assert_array_equal(inputs.radar, frame.radar)
    assert inputs.num_lidar_sweeps == frame.num_lidar_sweeps == MULTI_LIDAR_SWEEPS
    assert inputs.num_radar_sweeps == frame.num_radar_sweeps
    assert len(np.unique(LIDAR.col(inputs.lidar, "dt"))) == MULTI_LIDAR_SWEEPS


@pytest.mark.parametrize("given", ["keyframe_only", "one_radar_sweep"])
def test_too_few_sweeps_warn_once_naming_both_counts(given, sample, files, tmp_path, caplog):
    lidar = sample.lidar[:1] if given == "keyframe_only" else sample.lidar[:MULTI_LIDAR_SWEEPS]
    argv = [a for p in lidar for a in ("--lidar", str(p))]
    argv += [a for ch, paths in sample.radar.items() for a in ("--radar", f"{ch}={paths[0]}")]
    argv += ["--poses", str(sample.poses), "--checkpoint", str(files / "multi")]
    with caplog.at_level(logging.WARNING):
        _detect_json(argv, tmp_path / "few.json")
    warnings = [r.getMessage() for r in caplog.records if r.levelno == logging.WARNING and "trained with" in r.getMessage()]
    assert len(warnings) == 1
    assert f"with {MULTI_RADAR_SWEEPS} radar sweeps per sensor but gets 1" in warnings[0]
    assert (f"with {MULTI_LIDAR_SWEEPS} LiDAR sweeps but gets 1" in warnings[0]) == (given == "keyframe_only")


def test_sweeps_without_poses_are_stacked_uncompensated_with_a_warning(sample, files, caplog):
    _, config = load_checkpoint(files / "multi")
    lidar = detect.order_sweeps(sample.lidar, None, "LiDAR")
    with caplog.at_level(logging.WARNING):
        inputs = detect.assemble_files(lidar, {}, config.input, None, {})
    assert f"no --poses: {MULTI_LIDAR_SWEEPS - 1} older sweeps are stacked without ego-motion compensation" in caplog.text
    assert inputs.num_lidar_sweeps == MULTI_LIDAR_SWEEPS
    dt = LIDAR.col(inputs.lidar, "dt")
    assert dt[0] == 0.0 and 0.0 < dt.max() < 0.5  # 20 Hz sweeps: 50 and 100 ms back


def _assemble_one(lidar, radar: dict, calibrations: dict) -> detect.DetectInputs:
    return detect.assemble_files([detect.TimedFile(lidar, None)], {ch: [detect.TimedFile(p, None)] for ch, p in radar.items()},
                                 preset("tiny").input, None, calibrations)


def test_radar_is_placed_by_the_standard_mounts(files):
    inputs = _assemble_one(files / "lidar.pcd.bin", {"RADAR_FRONT": files / "front.pcd"}, {})
    m = standard_mounts()
    mount = {ch: transform_matrix(m[ch].mount.translation, m[ch].mount.rotation) for ch in ("LIDAR_TOP", "RADAR_FRONT")}
    t = invert_transform(mount["LIDAR_TOP"]) @ mount["RADAR_FRONT"]
    want = np.array([[10.0, 0.0, 0.5, 1.0], [20.0, 3.0, 0.5, 1.0]]) @ t.T
    np.testing.assert_allclose(RADAR.cols(inputs.radar, "x", "y"), want[:, :2], atol=1e-4)
    np.testing.assert_array_equal(RADAR.col(inputs.radar, "z"), 1.0)  # radar height is not trusted
    np.testing.assert_allclose(RADAR.cols(inputs.radar, "vx_comp", "vy_comp"), (t[:3, :3] @ [2.0, 0.0, 0.0])[None, :2].repeat(2, 0), atol=1e-5)
    # nuScenes' LIDAR_TOP has +y forward: a return 10 m ahead of the front radar is ~10 m along lidar +y.
    assert inputs.radar[0, 1] > 9.0
    np.testing.assert_array_equal(inputs.lidar[:, 4], 0.0)  # dt 0 for a single sweep, not the ring
    assert inputs.num_lidar_sweeps == 1 and inputs.num_radar_sweeps["RADAR_FRONT"] == 1 and len(inputs.radar) == 2


def test_calibration_json_overrides_the_mounts(files, tmp_path):
    ident = {"translation": [0, 0, 0], "rotation": [1, 0, 0, 0]}
    (tmp_path / "id.json").write_text(json.dumps(ident))
    cal = {"RADAR_FRONT": tmp_path / "id.json", "LIDAR_TOP": tmp_path / "id.json"}
    inputs = _assemble_one(files / "lidar.pcd.bin", {"RADAR_FRONT": files / "front.pcd"}, cal)
    np.testing.assert_allclose(RADAR.cols(inputs.radar, "x", "y"), [[10.0, 0.0], [20.0, 3.0]], atol=1e-5)
    np.testing.assert_allclose(RADAR.cols(inputs.radar, "vx_comp", "vy_comp"), [[2.0, 0.0], [2.0, 0.0]], atol=1e-6)


@pytest.mark.parametrize("precision", ["fp32", "auto"])
def test_detect_writes_json_boxes_and_prints_a_table(precision, files, tmp_path, capsys):
    out = tmp_path / "boxes.json"
    rc = main(["detect", "--lidar", str(files / "lidar.pcd.bin"), "--radar", f"RADAR_FRONT={files / 'front.pcd'}",
               "--checkpoint", str(files / "ckpt"), "--out", str(out), "--precision", precision])
    assert rc == 0
    rows = json.loads(out.read_text())
    assert isinstance(rows, list) and rows  # an untrained head sits at the 0.1 prior: some boxes pass
    for r in rows:
        assert set(r) == {"center", "size", "yaw", "velocity", "label", "score"}
        assert len(r["center"]) == 3 and len(r["size"]) == 3 and len(r["velocity"]) == 2
        assert r["label"] in preset("tiny").classes and 0.0 <= r["score"] <= 1.0
    assert [r["score"] for r in rows] == sorted((r["score"] for r in rows), reverse=True)
    table = capsys.readouterr().out
    assert "label" in table and rows[0]["label"] in table


def test_default_checkpoint_prefers_fusion_with_radar_and_lidar_only_without(files, tmp_path):
    for name in ("lo", "full_cs"):
        (tmp_path / name).mkdir()
        for f in ("model.safetensors", "model.json"):
            (tmp_path / name / f).write_bytes((files / "ckpt" / f).read_bytes())
    assert default_checkpoint(tmp_path, with_radar=True).name == "full_cs"
    assert default_checkpoint(tmp_path, with_radar=False).name == "lo"


@pytest.mark.parametrize("case", ["missing_lidar", "bad_channel", "bad_pair", "corrupt_radar", "corrupt_lidar",
                                  "no_zoo", "bad_checkpoint", "bad_calibration", "twice"])
def test_bad_arguments_give_a_clear_error_and_exit_2(case, files, tmp_path, caplog):
    lidar, front, ckpt = files / "lidar.pcd.bin", files / "front.pcd", files / "ckpt"
    (tmp_path / "corrupt.pcd").write_bytes(b"# .PCD v0.7\nVERSION 0.7\nFIELDS x y\n")
    (tmp_path / "corrupt.pcd.bin").write_bytes(b"\x00" * 7)
    (tmp_path / "cal.json").write_text('{"translation": [0, 0]}')
    argv, expect = {
        "missing_lidar": (["--lidar", str(tmp_path / "nope.pcd.bin")], "nope.pcd.bin: LiDAR file does not exist"),
        "bad_channel": (["--lidar", str(lidar), "--radar", f"RADAR_TOP={front}"], "unknown channel 'RADAR_TOP'"),
        "bad_pair": (["--lidar", str(lidar), "--radar", str(front)], "expected CHANNEL=FILE"),
        "corrupt_radar": (["--lidar", str(lidar), "--radar", f"RADAR_FRONT={tmp_path / 'corrupt.pcd'}"], "corrupt.pcd"),
        "corrupt_lidar": (["--lidar", str(tmp_path / "corrupt.pcd.bin")], "not a multiple of 20"),
        "no_zoo": (["--lidar", str(lidar), "--zoo", str(tmp_path / "empty")], "no zoo checkpoint"),
        "bad_checkpoint": (["--lidar", str(lidar), "--checkpoint", str(tmp_path / "none")], "checkpoint JSON does not exist"),
        "bad_calibration": (["--lidar", str(lidar), "--radar", f"RADAR_FRONT={front}", "--calibration",
                             f"RADAR_FRONT={tmp_path / 'cal.json'}"], "cal.json"),
        "twice": (["--lidar", str(lidar), "--radar", f"RADAR_FRONT={front}", "--radar", f"RADAR_FRONT={front}"], "given twice"),
    }[case]
    if "--checkpoint" not in argv and case != "no_zoo":
        argv += ["--checkpoint", str(ckpt)]
    with caplog.at_level(logging.ERROR):
        rc = main(["detect", *argv])
    assert rc == 2
    assert expect in caplog.text
    assert "Traceback" not in caplog.text


def test_missing_required_argument_is_an_argparse_error():
    with pytest.raises(SystemExit) as e:
        main(["detect"])
    assert e.value.code == 2


@pytest.mark.parametrize("case", ["missing_sweep", "missing_radar_sweep", "name_without_timestamp", "pose_timestamp_not_integer",
                                  "same_timestamp", "no_pose_for_a_sweep", "unknown_sample", "sample_with_radar_files",
                                  "dataroot_with_files"])
def test_bad_sweep_inputs_name_the_file_or_token_and_exit_2(case, sample, files, tmp_path, caplog):
    key, older = sample.lidar[0], sample.lidar[1]
    poses = json.loads(sample.poses.read_text())
    (tmp_path / "bad_stamp.json").write_text(json.dumps({**poses, older.name: {**poses[older.name], "timestamp": "yesterday"}}))
    (tmp_path / "no_older.json").write_text(json.dumps({k: v for k, v in poses.items() if k != older.name}))
    shutil.copy(older, tmp_path / "older.pcd.bin")
    shutil.copy(older, tmp_path / "a__LIDAR_TOP__5.pcd.bin")
    shutil.copy(key, tmp_path / "b__LIDAR_TOP__5.pcd.bin")
    front = sample.radar["RADAR_FRONT"][0]
    dataset = ["--dataroot", str(sample.dataroot), "--version", sample.version]
    argv, expect = {
        "missing_sweep": (["--lidar", str(key), "--lidar", str(tmp_path / "x__LIDAR_TOP__1.pcd.bin")],
                          "x__LIDAR_TOP__1.pcd.bin: LiDAR file does not exist"),
        "missing_radar_sweep": (["--lidar", str(key), "--radar", f"RADAR_FRONT={front}", "--radar",
                                 f"RADAR_FRONT={tmp_path / 'gone.pcd'}"], "gone.pcd: radar file does not exist"),
        "name_without_timestamp": (["--lidar", str(key), "--lidar", str(tmp_path / "older.pcd.bin")],
                                   "older.pcd.bin: no timestamp"),
        "pose_timestamp_not_integer": (["--lidar", str(key), "--lidar", str(older), "--poses", str(tmp_path / "bad_stamp.json")],
                                       f"bad_stamp.json: entry '{older.name}': timestamp must be a whole number of µs, got 'yesterday'"),
        "same_timestamp": (["--lidar", str(tmp_path / "a__LIDAR_TOP__5.pcd.bin"), "--lidar", str(tmp_path / "b__LIDAR_TOP__5.pcd.bin")],
                           "the same timestamp 5"),
        "no_pose_for_a_sweep": (["--lidar", str(key), "--lidar", str(older), "--poses", str(tmp_path / "no_older.json")],
                                f"no entry for {older.name}"),
        "unknown_sample": ([*dataset, "--sample", "deadbeef"], "unknown sample token 'deadbeef'"),
        "sample_with_radar_files": ([*dataset, "--sample", sample.token, "--radar", f"RADAR_FRONT={front}"],
                                    "--sample takes its sweeps, poses and mounts from the dataset"),
        "dataroot_with_files": (["--lidar", str(key), *dataset], "--dataroot/--version go with --sample"),
    }[case]
    with caplog.at_level(logging.ERROR):
        rc = main(["detect", *argv, "--checkpoint", str(files / "multi")])
    assert rc == 2
    errors = [r.getMessage() for r in caplog.records if r.levelno >= logging.ERROR]
    assert len(errors) == 1 and expect in errors[0], errors
    assert "Traceback" not in caplog.text
