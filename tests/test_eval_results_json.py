"""The submission format: written from LiDAR-frame boxes, read back by us and by the devkit, bad files named."""

from __future__ import annotations

import json
import logging

import numpy as np
import pytest
from nuscenes.eval.common.loaders import load_prediction
from nuscenes.eval.detection.data_classes import DetectionBox

from lirafusion.classes import CLASS_INDEX, CLASSES
from lirafusion.data.frame import Boxes
from lirafusion.errors import DataFileError
from lirafusion.eval.config import ATTRIBUTE_INDEX
from lirafusion.eval.eval_set import BoxTable, PredictionSet, default_attributes
from lirafusion.eval.official import to_eval_boxes
from lirafusion.eval.results_json import Modality, read_results, results_dict, results_from_boxes, write_results
from lirafusion.eval.synthetic import ScenarioSpec, make_scenario
from lirafusion.geometry import quaternion_to_matrix, quaternion_yaw, rotz, transform_points


def _lidar_to_global(yaw: float, t=(400.0, 900.0, 1.8), tilt: float = 0.01) -> np.ndarray:
    m = np.eye(4)
    c, s = np.cos(tilt), np.sin(tilt)
    m[:3, :3] = rotz(yaw) @ np.array([[1, 0, 0], [0, c, -s], [0, s, c]])
    m[:3, 3] = t
    return m


def test_results_from_lidar_boxes_are_global_and_official(tmp_path):
    l2g = {"a": _lidar_to_global(0.7), "b": _lidar_to_global(-2.0), "c": _lidar_to_global(0.0)}
    names = ["car", "bus", "pedestrian", "bicycle", "barrier", "traffic_cone", "car", "pedestrian"]
    speeds = [1.0, 0.1, 0.0, 3.0, 0.0, 0.0, 0.15, 1.5]
    n = len(names)
    yaw = np.linspace(-3, 3, n)
    boxes = Boxes(
        np.column_stack([np.arange(n) * 3.0, np.ones(n), np.zeros(n)]), np.tile([4.0, 2.0, 1.5], (n, 1)), yaw,
        np.column_stack([speeds, np.zeros(n)]), np.array([CLASS_INDEX[c] for c in names]),
        np.array([0.9, 0.8, 0.7, 0.6, 0.5, 0.4, 1.0, 0.05]),
    )
    res = results_from_boxes({"a": boxes, "b": Boxes.empty(), "c": boxes.select(np.arange(n) < 2)}, l2g,
                             Modality(use_radar=True))
    assert res["meta"] == {"use_camera": False, "use_lidar": True, "use_radar": True, "use_map": False,
                           "use_external": False}
    assert list(res["results"]) == ["a", "b", "c"] and res["results"]["b"] == []
    a = res["results"]["a"]
    assert [e["detection_score"] for e in a] == boxes.scores.tolist()  # the model's order, kept
    assert all(type(e["detection_score"]) is float for e in a)
    by_name = {}
    for e in a:
        by_name.setdefault(e["detection_name"], []).append(e)
    # The mmdet3d attribute rule: moving above 0.2 m/s.
    assert [e["attribute_name"] for e in by_name["car"]] == ["vehicle.moving", "vehicle.parked"]  # 1.0, 0.15 m/s
    assert by_name["bus"][0]["attribute_name"] == "vehicle.stopped"
    assert [e["attribute_name"] for e in by_name["pedestrian"]] == ["pedestrian.standing", "pedestrian.moving"]  # 0, 1.5
    assert by_name["bicycle"][0]["attribute_name"] == "cycle.with_rider"
    assert by_name["barrier"][0]["attribute_name"] == "" and by_name["traffic_cone"][0]["attribute_name"] == ""
    # Geometry: global centre, w l h, rotation whose yaw is the LiDAR yaw turned by the pose, velocity rotated.
    i = 3
    e = a[i]
    np.testing.assert_allclose(e["translation"], transform_points(l2g["a"], boxes.center[i:i + 1])[0], atol=1e-9)
    assert e["size"] == [2.0, 4.0, 1.5]
    heading = l2g["a"][:3, :3] @ [np.cos(yaw[i]), np.sin(yaw[i]), 0]
    assert quaternion_yaw(np.array(e["rotation"])) == pytest.approx(np.arctan2(heading[1], heading[0]))
    np.testing.assert_allclose(quaternion_to_matrix(np.array(e["rotation"]))[:, 0], heading, atol=1e-12)
    np.testing.assert_allclose(e["velocity"], (l2g["a"][:3, :3] @ [speeds[i], 0, 0])[:2], atol=1e-12)

    path = write_results(tmp_path / "r.json", res)
    back = read_results(path)
    assert back.meta == res["meta"] and back.predictions.tokens == ("a", "b", "c")
    # The devkit reads the same file into the same boxes.
    dk, meta = load_prediction(str(path), 500, DetectionBox)
    ours = to_eval_boxes(back.predictions.tokens, back.predictions.boxes)
    assert dk == ours and meta == res["meta"]


def test_round_trip_keeps_every_value(tmp_path):
    _, pred = make_scenario(ScenarioSpec(n_samples=5, seed=11))
    path = write_results(tmp_path / "r.json", results_dict(pred))
    back = read_results(path).predictions
    assert back.tokens == pred.tokens
    # Same boxes in the same order; stored floats survive JSON exactly.
    for name in ("sample", "translation", "size", "rotation", "velocity", "label", "attribute", "score"):
        np.testing.assert_array_equal(getattr(pred.boxes, name), getattr(back.boxes, name))
    # yaw is recomputed from the quaternion (arctan2): numpy's SIMD and scalar loops, picked by the arrays'
    # alignment, may differ in the last bit, so equal inputs give yaw equal to within an ulp or two.
    np.testing.assert_allclose(pred.boxes.yaw, back.boxes.yaw, rtol=0, atol=4 * np.finfo(float).eps)


def test_writer_keeps_the_best_500_per_sample(tmp_path, caplog):
    n = 620
    boxes = BoxTable(np.zeros(n), np.ones((n, 3)), np.ones((n, 3)), np.tile([1.0, 0, 0, 0], (n, 1)), np.zeros((n, 2)),
                     np.zeros(n), np.zeros(n), np.random.default_rng(0).permutation(n) / n, np.full(n, -1))
    with caplog.at_level(logging.WARNING):
        res = results_dict(PredictionSet(("t",), boxes))
    assert len(res["results"]["t"]) == 500 and "dropped 120" in caplog.text
    assert min(e["detection_score"] for e in res["results"]["t"]) == pytest.approx(120 / n)
    res["results"]["t"] += res["results"]["t"][:1]
    path = write_results(tmp_path / "too_many.json", res)
    with pytest.raises(DataFileError, match=r"too_many.json: results\['t'\] has 501 boxes; at most 500"):
        read_results(path)


def _one_box(token="t0", **over):
    e = {"sample_token": token, "translation": [1.0, 2.0, 3.0], "size": [2.0, 4.0, 1.5], "rotation": [1.0, 0, 0, 0],
         "velocity": [0.0, 0.0], "detection_name": "car", "detection_score": 0.5, "attribute_name": "vehicle.parked"}
    e.update(over)
    return e


@pytest.mark.parametrize("entry, message", [
    (_one_box(size=[2.0, 0.0, 1.5]), r"results\['t0'\]\[1\] 'size' must be positive"),
    (_one_box(detection_name="unicorn"), r"results\['t0'\]\[1\] unknown detection_name 'unicorn'"),
    (_one_box(detection_score=float("nan")), r"results\['t0'\]\[1\] 'detection_score' must be a finite number"),
    (_one_box(detection_score="high"), r"results\['t0'\]\[1\] 'detection_score' must be a finite number"),
    (_one_box(attribute_name="vehicle.flying"), r"unknown attribute_name 'vehicle.flying'"),
    (_one_box(token="t9"), r"has sample_token 't9' under the key 't0'"),
    (_one_box(translation=[1.0, 2.0]), r"'translation' must be a list of 3 numbers"),
    (_one_box(rotation=[0.0, 0.0, 0.0, 0.0]), r"'rotation' is not a quaternion"),
    ({k: v for k, v in _one_box().items() if k != "velocity"}, r"lacks the fields \['velocity'\]"),
])
def test_bad_entries_are_named(tmp_path, entry, message):
    path = tmp_path / "bad.json"
    path.write_text(json.dumps({"meta": Modality().to_meta(), "results": {"t1": [_one_box("t1")],
                                                                          "t0": [_one_box(), entry]}}))
    with pytest.raises(DataFileError, match=message) as e:
        read_results(path)
    assert str(path) in str(e.value)


def test_bad_files_are_named(tmp_path):
    with pytest.raises(DataFileError, match="does not exist"):
        read_results(tmp_path / "missing.json")
    (tmp_path / "x.json").write_text("{not json")
    with pytest.raises(DataFileError, match="not valid JSON"):
        read_results(tmp_path / "x.json")
    (tmp_path / "y.json").write_text(json.dumps({"results": {}}))
    with pytest.raises(DataFileError, match='"meta" and "results"'):
        read_results(tmp_path / "y.json")
    (tmp_path / "z.json").write_text(json.dumps({"meta": {"use_lidar": True}, "results": {}}))
    with pytest.raises(DataFileError, match='"meta" lacks'):
        read_results(tmp_path / "z.json")
    (tmp_path / "w.json").write_text(json.dumps({"meta": Modality().to_meta(), "results": {"t": {}}}))
    with pytest.raises(DataFileError, match=r"results\['t'\] must be a list"):
        read_results(tmp_path / "w.json")


def test_default_attributes_cover_every_class():
    labels = np.arange(len(CLASSES))
    fast = default_attributes(labels, np.tile([3.0, 4.0], (len(CLASSES), 1)))
    still = default_attributes(labels, np.zeros((len(CLASSES), 2)))
    unknown = default_attributes(labels, np.full((len(CLASSES), 2), np.nan))  # NaN speed: treated as still
    expect_fast = {"car": "vehicle.moving", "truck": "vehicle.moving", "construction_vehicle": "vehicle.moving",
                   "bus": "vehicle.moving", "trailer": "vehicle.moving", "barrier": "", "motorcycle": "cycle.with_rider",
                   "bicycle": "cycle.with_rider", "pedestrian": "pedestrian.moving", "traffic_cone": ""}
    expect_still = {"car": "vehicle.parked", "truck": "vehicle.parked", "construction_vehicle": "vehicle.parked",
                    "bus": "vehicle.stopped", "trailer": "vehicle.parked", "barrier": "",
                    "motorcycle": "cycle.without_rider", "bicycle": "cycle.without_rider",
                    "pedestrian": "pedestrian.standing", "traffic_cone": ""}
    assert fast.tolist() == [ATTRIBUTE_INDEX[expect_fast[c]] for c in CLASSES]
    assert still.tolist() == [ATTRIBUTE_INDEX[expect_still[c]] for c in CLASSES]
    assert unknown.tolist() == still.tolist()
