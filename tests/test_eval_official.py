"""On a dataset the writer made, the devkit's DetectionEval and our metrics give the same numbers.

The tiny hand-made drive gets many extra annotations of every class (moving tracks, one-off
boxes with unknown velocity, boxes without points, boxes beyond the class ranges) and a bicycle
rack around one bicycle, so the official filters all have work.
"""

from __future__ import annotations

import argparse
import json
import math

import numpy as np
import pytest

pytest.importorskip("lirafusion.data.nuscenes_writer", reason="the nuScenes writer (issue 5, data part) is not in yet")
drive_factory = pytest.importorskip("drive_factory", reason="tests/drive_factory.py is not in yet")

from commands.eval import register  # noqa: E402
from lirafusion.classes import CLASS_INDEX  # noqa: E402
from lirafusion.data.drive import Annotation  # noqa: E402
from lirafusion.data.frame import Boxes  # noqa: E402
from lirafusion.data.nuscenes_writer import write_dataset  # noqa: E402
from lirafusion.errors import DataFileError, DatasetError  # noqa: E402
from lirafusion.eval.bike_racks import racks_from_tables  # noqa: E402
from lirafusion.eval.config import TP_METRICS, DetectionConfig  # noqa: E402
from lirafusion.eval.detection_metrics import evaluate  # noqa: E402
from lirafusion.eval.eval_set import BoxTable, EvalSet, PredictionSet  # noqa: E402
from lirafusion.eval.official import eval_split_for, gt_from_nuscenes, load_nuscenes, run_detection_eval  # noqa: E402
from lirafusion.eval.results_json import read_results, results_dict, results_from_boxes, write_results  # noqa: E402
from lirafusion.geometry import global_boxes_to_lidar, yaw_to_quaternion  # noqa: E402

VERSION = "v1.0-mini"
# (category, attributes to draw from, size w l h) for every detection class.
CATEGORIES = (
    ("vehicle.car", ("vehicle.moving", "vehicle.parked", "vehicle.stopped"), (1.9, 4.6, 1.7)),
    ("vehicle.truck", ("vehicle.moving", "vehicle.parked"), (2.5, 6.5, 2.8)),
    ("vehicle.bus.rigid", ("vehicle.moving", "vehicle.stopped"), (2.9, 11.0, 3.5)),
    ("vehicle.trailer", ("vehicle.parked",), (2.9, 12.0, 3.9)),
    ("vehicle.construction", ("vehicle.parked",), (2.8, 6.4, 3.2)),
    ("human.pedestrian.adult", ("pedestrian.moving", "pedestrian.standing"), (0.7, 0.7, 1.8)),
    ("vehicle.motorcycle", ("cycle.with_rider", "cycle.without_rider"), (0.8, 2.1, 1.5)),
    ("vehicle.bicycle", ("cycle.with_rider", "cycle.without_rider"), (0.6, 1.7, 1.3)),
    ("movable_object.trafficcone", (None,), (0.4, 0.4, 1.1)),
    ("movable_object.barrier", (None,), (2.5, 0.5, 1.0)),
)
EXTRA_TRACKS = 40
RACKED_BIKE_TRACK = 500  # a parked bicycle inside the rack of track 501
RACK_TRACK = 501


def _keyframe_ego(scene, k):
    return next(s.ego_pose for s in scene.sweeps if s.channel == "LIDAR_TOP" and s.keyframe == k)


def _add_objects(drive, seed=0):
    rng = np.random.default_rng(seed)
    for si, scene in enumerate(drive.scenes):
        n_k = len(scene.keyframe_timestamps)
        ego0 = _keyframe_ego(scene, 0).translation
        for j in range(EXTRA_TRACKS):
            cat, attrs, wlh = CATEGORIES[j % len(CATEGORIES)]
            r, phi = rng.uniform(2, 60), rng.uniform(-np.pi, np.pi)
            start = ego0 + [r * np.cos(phi), r * np.sin(phi), 0.0]
            vel = rng.normal(0, 3, 2) if rng.uniform() < 0.5 else np.zeros(2)
            keys = range(n_k) if rng.uniform() < 0.8 else [int(rng.integers(n_k))]  # one-offs: NaN velocity
            yaw = rng.uniform(-np.pi, np.pi)
            attr = attrs[int(rng.integers(len(attrs)))]
            for k in keys:
                t = (scene.keyframe_timestamps[k] - scene.keyframe_timestamps[0]) * 1e-6
                scene.annotations[k].append(Annotation(
                    track_id=100 + j, category=cat, translation=start + [vel[0] * t, vel[1] * t, 1.0],
                    size=np.array(wlh) * rng.uniform(0.9, 1.1, 3), rotation=yaw_to_quaternion(yaw), attribute=attr,
                    num_lidar_pts=int(rng.integers(0, 30)) if rng.uniform() < 0.85 else 0,
                    num_radar_pts=int(rng.integers(0, 3)),
                ))
        if si == 0:  # a parked bicycle in a rack, 8 m ahead-left of the first keyframe's ego
            spot = ego0 + [6.0, 5.0, 0.6]
            for k in range(n_k):
                scene.annotations[k].append(Annotation(RACKED_BIKE_TRACK, "vehicle.bicycle", spot, [0.6, 1.7, 1.2],
                                                       yaw_to_quaternion(0.3), "cycle.without_rider", num_lidar_pts=12))
                scene.annotations[k].append(Annotation(RACK_TRACK, "static_object.bicycle_rack", spot, [2.0, 4.0, 1.5],
                                                       yaw_to_quaternion(0.3), None, num_lidar_pts=40))
    return drive


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    drive = drive_factory.make_tiny_drive(VERSION, n_scenes=2, n_keyframes=4, rain_scene=1,
                                          scene_names=["scene-0103", "scene-0916"], lidar_points=400, radar_points=8)
    root = write_dataset(_add_objects(drive), tmp_path_factory.mktemp("official") / "nuscenes", progress=False)
    nusc = load_nuscenes(root, VERSION)
    return root, nusc, gt_from_nuscenes(nusc, eval_split_for(VERSION))


def _noisy_predictions(gt, seed=1) -> PredictionSet:
    """Detections of ~80 % of the GT with centre, size, yaw and velocity noise, duplicates and false positives."""
    rng = np.random.default_rng(seed)
    t = gt.boxes
    det = np.flatnonzero(rng.uniform(size=len(t)) < 0.8)
    det = np.concatenate([det, det[rng.uniform(size=len(det)) < 0.2]])
    n = len(det)
    yaw = t.yaw[det] + rng.normal(0, 0.2, n)
    boxes = BoxTable(
        t.sample[det], t.translation[det] + rng.normal(0, 0.7, (n, 3)), t.size[det] * rng.uniform(0.8, 1.2, (n, 3)),
        yaw_to_quaternion(yaw), np.nan_to_num(t.velocity[det]) + rng.normal(0, 0.5, (n, 2)), t.label[det],
        np.where(rng.uniform(size=n) < 0.8, t.attribute[det], -1), np.round(rng.uniform(0.05, 1, n), 2), np.full(n, -1),
    )
    fp_n = 30
    fp_sample = rng.integers(0, len(gt.samples), fp_n)
    fp = BoxTable(
        fp_sample, gt.samples.ego_translation[fp_sample] + rng.uniform(-40, 40, (fp_n, 3)) * [1, 1, 0],
        np.tile([2.0, 4.5, 1.6], (fp_n, 1)), yaw_to_quaternion(rng.uniform(-3, 3, fp_n)), np.zeros((fp_n, 2)),
        rng.integers(0, 10, fp_n), np.full(fp_n, -1), np.round(rng.uniform(0.05, 1, fp_n), 2), np.full(fp_n, -1),
    )
    both = BoxTable.concat([boxes, fp])
    # Results files list samples in any order: reverse it, so file order differs from the split order.
    order = len(gt.samples) - 1 - both.sample
    return PredictionSet(tuple(reversed(gt.samples.tokens)), both.with_sample(order))


def _assert_same_metrics(ours: dict, official: dict, tp_tol: float):
    assert ours["mean_ap"] == official["mean_ap"]
    for c, d in official["label_aps"].items():
        for th, ap in d.items():
            assert ours["label_aps"][c][str(float(th))] == ap, (c, th)
    for c, d in official["label_tp_errors"].items():
        for m, v in d.items():
            o = ours["label_tp_errors"][c][m]
            if v is None or math.isnan(v):
                assert o is None, (c, m)
            else:
                assert abs(o - v) <= tp_tol, (c, m, o, v)
    for m in TP_METRICS:
        assert abs(ours["tp_errors"][m] - official["tp_errors"][m]) <= tp_tol
    assert abs(ours["nd_score"] - official["nd_score"]) <= tp_tol


def test_our_metrics_equal_detection_eval(dataset, tmp_path):
    root, nusc, gt = dataset
    assert len(gt.samples) == 8 and gt.samples.is_rain.tolist() == [False] * 4 + [True] * 4
    pred = _noisy_predictions(gt)
    path = write_results(tmp_path / "results.json", results_dict(pred))
    official = run_detection_eval(path, root, VERSION, nusc=nusc, output_dir=tmp_path / "devkit")
    assert (tmp_path / "devkit" / "metrics_summary.json").is_file()
    ours = evaluate(gt, read_results(path).predictions)
    _assert_same_metrics(ours.to_dict(), official, tp_tol=1e-9)
    assert 0.2 < official["mean_ap"] < 0.95


def test_racks_come_from_the_tables(dataset):
    root, _, gt = dataset
    racks = racks_from_tables(root, VERSION)
    assert sum(len(r) for r in racks.values()) == len(gt.racks) > 0
    pred = _noisy_predictions(gt)
    cfg = DetectionConfig.cvpr_2019()
    es = EvalSet.build(gt, pred, cfg)
    racked = es.filter(cfg).gt
    unracked = EvalSet(es.samples, es.gt, es.pred, type(es.racks).empty()).filter(cfg).gt
    bike = CLASS_INDEX["bicycle"]
    assert (unracked.label == bike).sum() - (racked.label == bike).sum() == len(gt.racks)  # the bike, every keyframe


def test_frames_path_equals_detection_eval(dataset, tmp_path):
    frames_mod = pytest.importorskip("lirafusion.data.nuscenes_frames")
    root, nusc, gt = dataset
    loader = frames_mod.NuScenesFrames(root, VERSION, lidar_sweeps=0, radar_sweeps=0)
    frames = [loader.frame(t) for t in gt.samples.tokens]
    pred = _noisy_predictions(gt, seed=2)
    boxes = {}
    for i, tok in enumerate(pred.tokens):
        t = pred.boxes.select(pred.boxes.sample == i)
        c, lwh, yaw, vel = global_boxes_to_lidar(t.translation, t.size, t.rotation, np.c_[t.velocity, np.zeros(len(t))],
                                                 frames[gt.samples.tokens.index(tok)].lidar_to_global)
        boxes[tok] = Boxes(c, lwh, yaw, vel, t.label, t.score)
    path = write_results(tmp_path / "from_frames.json", results_from_boxes(boxes, frames))
    official = run_detection_eval(path, root, VERSION, nusc=nusc)
    ours = evaluate(frames, boxes, racks=racks_from_tables(root, VERSION))
    # Frames hold upright LiDAR-frame boxes: the GT's rotation and velocity make a round trip through
    # the (slightly tilted) LiDAR frame, so TP errors agree to ~1e-3 (measured: 9e-4 at most), not to rounding.
    _assert_same_metrics(ours.to_dict(), official, tp_tol=5e-3)


def test_cli_prints_the_table_and_agrees(dataset, tmp_path, capsys):
    root, _, gt = dataset
    path = write_results(tmp_path / "r.json", results_dict(_noisy_predictions(gt, seed=3)))
    parser = argparse.ArgumentParser()
    register(parser.add_subparsers(dest="command"), argparse.ArgumentParser(add_help=False))
    out = tmp_path / "metrics.json"
    args = parser.parse_args(["eval", "--results", str(path), "--dataroot", str(root), "--version", VERSION,
                              "--official", "--breakdowns", "--output", str(out)])
    assert args.func(args) == 0
    text = capsys.readouterr().out
    assert "mAP:" in text and "NDS:" in text and "Per-class results" in text and "20-30m" in text
    diff = float(text.split("largest difference to ours: ")[1].split(")")[0])
    assert diff <= 1e-9
    saved = json.loads(out.read_text())
    assert set(saved) == {"overall", "by_distance", "by_weather", "official"}

    bad = parser.parse_args(["eval", "--results", str(path), "--dataroot", str(root), "--version", "v1.0-nope"])
    assert bad.func(bad) == 1


def test_errors_name_the_problem(tmp_path, dataset):
    root, nusc, gt = dataset
    with pytest.raises(ValueError, match="no evaluation split"):
        eval_split_for("v2")
    with pytest.raises(DatasetError, match="no such folder"):
        load_nuscenes(tmp_path, VERSION)
    with pytest.raises(DataFileError, match="results file does not exist"):
        run_detection_eval(tmp_path / "none.json", root, VERSION, nusc=nusc)
    half = PredictionSet(gt.samples.tokens[:3], BoxTable.empty())
    path = write_results(tmp_path / "half.json", results_dict(half))
    with pytest.raises(DatasetError, match="rejected the results"):
        run_detection_eval(path, root, VERSION, nusc=nusc)
