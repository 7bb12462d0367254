"""`main.py detect` on user point files: placement of radar by mount, JSON output, clear errors (exit 2)."""

from __future__ import annotations

import json
import logging

import numpy as np
import pytest
import torch
from test_model_detector import make_frame

from commands import main
from lirafusion.config import FusionMode, preset
from lirafusion.data.calibration import standard_mounts
from lirafusion.data.pointfiles import radar_points, write_lidar_bin, write_radar_pcd
from lirafusion.data.schema import RADAR
from lirafusion.geometry import invert_transform, transform_matrix
from lirafusion.model import detect
from lirafusion.model.checkpoint import save_checkpoint
from lirafusion.model.detector import build_detector

pytestmark = pytest.mark.usefixtures("one_thread")


def _radar_file(path, xyz, v=(2.0, 0.0)):
    pts = radar_points(len(xyz))
    pts["x"], pts["y"], pts["z"] = np.asarray(xyz, np.float32).T
    pts["vx_comp"], pts["vy_comp"] = v
    pts["rcs"] = 8.0
    pts["ambig_state"] = 3  # a valid return for RadarFilter(): invalid 0, dyn_prop 0, ambig 3, pdh0 0
    write_radar_pcd(path, pts)
    return path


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
    return d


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


def test_radar_is_placed_by_the_standard_mounts(files):
    inputs = detect.read_inputs(files / "lidar.pcd.bin", {"RADAR_FRONT": files / "front.pcd"}, {})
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
    assert inputs.radar_counts == {"RADAR_FRONT": 2}


def test_calibration_json_overrides_the_mounts(files, tmp_path):
    ident = {"translation": [0, 0, 0], "rotation": [1, 0, 0, 0]}
    (tmp_path / "id.json").write_text(json.dumps(ident))
    cal = {"RADAR_FRONT": tmp_path / "id.json", "LIDAR_TOP": tmp_path / "id.json"}
    inputs = detect.read_inputs(files / "lidar.pcd.bin", {"RADAR_FRONT": files / "front.pcd"}, cal)
    np.testing.assert_allclose(RADAR.cols(inputs.radar, "x", "y"), [[10.0, 0.0], [20.0, 3.0]], atol=1e-5)
    np.testing.assert_allclose(RADAR.cols(inputs.radar, "vx_comp", "vy_comp"), [[2.0, 0.0], [2.0, 0.0]], atol=1e-6)


def test_default_checkpoint_prefers_fusion_with_radar_and_lidar_only_without(files, tmp_path):
    for name in ("lo", "full_cs"):
        (tmp_path / name).mkdir()
        for f in ("model.safetensors", "model.json"):
            (tmp_path / name / f).write_bytes((files / "ckpt" / f).read_bytes())
    assert detect.default_checkpoint(tmp_path, with_radar=True).name == "full_cs"
    assert detect.default_checkpoint(tmp_path, with_radar=False).name == "lo"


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
