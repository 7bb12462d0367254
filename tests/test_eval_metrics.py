"""Our vectorized metrics give the devkit's numbers: filters, accumulate curves, AP, TP errors, NDS."""

from __future__ import annotations

import json
from dataclasses import replace

import numpy as np
import pytest
from factories import make_frame
from nuscenes.eval.common.config import config_factory
from nuscenes.eval.common.loaders import filter_eval_boxes
from nuscenes.eval.common.utils import center_distance
from nuscenes.eval.detection import constants as dk_constants
from nuscenes.eval.detection.algo import accumulate as dk_accumulate
from nuscenes.eval.detection.algo import calc_ap as dk_calc_ap
from nuscenes.eval.detection.algo import calc_tp as dk_calc_tp
from nuscenes.eval.detection.data_classes import DetectionMetrics as DkMetrics
from nuscenes.eval.detection.utils import detection_name_to_rel_attributes

from lirafusion.classes import CLASS_INDEX, CLASSES
from lirafusion.data.frame import Boxes, Frame
from lirafusion.eval.config import ATTRIBUTES, CLASS_ATTRIBUTES, TP_METRICS, DetectionConfig, EmptyClassPolicy
from lirafusion.eval.detection_metrics import accumulate, calc_ap, calc_tp, compute_metrics, evaluate
from lirafusion.eval.eval_set import BoxTable, EvalSet, PredictionSet
from lirafusion.eval.official import devkit_config, to_eval_boxes
from lirafusion.eval.synthetic import ScenarioSpec, make_scenario
from lirafusion.geometry import rotz

CFG = DetectionConfig.cvpr_2019()


def test_config_and_tables_match_the_devkit():
    assert CFG.to_devkit() == config_factory("detection_cvpr_2019").serialize()
    assert list(CFG.classes) == list(config_factory("detection_cvpr_2019").class_names)
    assert ATTRIBUTES == tuple(dk_constants.ATTRIBUTE_NAMES)
    assert TP_METRICS == tuple(dk_constants.TP_METRICS)
    assert set(CLASSES) == set(dk_constants.DETECTION_NAMES)
    for c in CLASSES:
        assert tuple(detection_name_to_rel_attributes(c)) == CLASS_ATTRIBUTES[c]


class _RackNusc:
    """Just enough of a NuScenes object for the devkit's filter_eval_boxes (samples and their racks)."""

    def __init__(self, gt):
        self.samples = {t: {"anns": []} for t in gt.samples.tokens}
        self.anns = {}
        for r in range(len(gt.racks)):
            tok = f"rack{r}"
            self.samples[gt.samples.tokens[gt.racks.sample[r]]]["anns"].append(tok)
            self.anns[tok] = {"category_name": "static_object.bicycle_rack", "translation": gt.racks.translation[r].tolist(),
                              "size": gt.racks.size[r].tolist(), "rotation": gt.racks.rotation[r].tolist()}

    def get(self, table, token):
        return self.samples[token] if table == "sample" else self.anns[token]


def _devkit_filtered(gt, pred, cfg):
    """The devkit's EvalBoxes after its own filter_eval_boxes (ego translation set as add_center_dist does)."""
    nusc = _RackNusc(gt)
    ego = gt.samples.ego_translation
    g = filter_eval_boxes(nusc, to_eval_boxes(gt.samples.tokens, gt.boxes, ego), cfg.class_range)
    index = gt.samples.index()
    remap = np.array([index[t] for t in pred.tokens])
    p = filter_eval_boxes(nusc, _pred_boxes_with_ego(pred, ego, remap), cfg.class_range)
    return g, p


def _pred_boxes_with_ego(pred, ego, remap):
    # Predictions keep the results-file sample order; their ego offsets come from their GT sample.
    eb = to_eval_boxes(pred.tokens, pred.boxes, None)
    for i, tok in enumerate(pred.tokens):
        for b in eb[tok]:
            e = ego[remap[i]]
            b.ego_translation = (b.translation[0] - e[0], b.translation[1] - e[1], b.translation[2] - e[2])
    return eb


SCENARIOS = {
    "plain": ScenarioSpec(n_samples=12, seed=1),
    "tied_scores": ScenarioSpec(n_samples=12, score_levels=7, seed=2),
    "crowded": ScenarioSpec(n_samples=6, gt_per_sample=40, fp_per_sample=40, max_range=12.0, centre_noise=1.5,
                            duplicate_prob=0.5, score_levels=5, seed=3),
    "racks": ScenarioSpec(n_samples=12, racks_per_sample=3, seed=4),
    "sloppy": ScenarioSpec(n_samples=8, centre_noise=2.5, detect_prob=0.5, seed=5),
}


@pytest.mark.parametrize("name", list(SCENARIOS))
def test_every_number_equals_the_devkit(name):
    gt, pred = make_scenario(SCENARIOS[name])
    es = EvalSet.build(gt, pred, CFG).filter(CFG)
    dk_gt, dk_pred = _devkit_filtered(gt, pred, CFG)

    # The filters keep the same boxes (counts per sample and class).
    for eb, table in ((dk_gt, es.gt), (dk_pred, es.pred)):
        assert len(eb.all) == len(table)
        ours = sorted(zip(np.array(es.samples.tokens)[table.sample], [CLASSES[k] for k in table.label],
                          table.translation[:, 0].round(9)))
        theirs = sorted((b.sample_token, b.detection_name, round(b.translation[0], 9)) for b in eb.all)
        assert ours == theirs

    curves = accumulate(es, CFG)
    dk_metrics = DkMetrics(config_factory("detection_cvpr_2019"))
    for ci, c in enumerate(CFG.classes):
        for ti, th in enumerate(CFG.dist_ths):
            md = dk_accumulate(dk_gt, dk_pred, c, center_distance, th)
            np.testing.assert_array_equal(curves.precision[ci, ti], md.precision)
            np.testing.assert_array_equal(curves.confidence[ci, ti], md.confidence)
            np.testing.assert_array_equal(curves.recall, md.recall)
            for k, m in enumerate(TP_METRICS):
                np.testing.assert_allclose(curves.tp_errors[ci, ti, k], getattr(md, m), rtol=0, atol=1e-9)
            ap = calc_ap(curves.precision[ci, ti], CFG.min_recall, CFG.min_precision)
            assert ap == dk_calc_ap(md, CFG.min_recall, CFG.min_precision)
            dk_metrics.add_label_ap(c, th, dk_calc_ap(md, CFG.min_recall, CFG.min_precision))
            if th == CFG.dist_th_tp:
                for k, m in enumerate(TP_METRICS):
                    ours = calc_tp(curves.tp_errors[ci, ti, k], curves.max_recall_ind(ci, ti), CFG.min_recall)
                    theirs = dk_calc_tp(md, CFG.min_recall, m)
                    assert abs(ours - theirs) <= 1e-9
                    undefined = (c == "traffic_cone" and m in ("attr_err", "vel_err", "orient_err")) or (
                        c == "barrier" and m in ("attr_err", "vel_err"))
                    dk_metrics.add_label_tp(c, m, np.nan if undefined else theirs)

    metrics = compute_metrics(es, CFG)
    assert metrics.mean_ap == dk_metrics.mean_ap
    assert abs(metrics.nd_score - dk_metrics.nd_score) <= 1e-9
    for m in TP_METRICS:
        assert abs(metrics.tp_errors[m] - dk_metrics.tp_errors[m]) <= 1e-9
    assert metrics.label_aps == {c: dict(d) for c, d in dk_metrics._label_aps.items()}
    # A class with no GT: the devkit's AP 0 and TP errors 1.
    assert metrics.num_gt["construction_vehicle"] == 0
    assert metrics.mean_dist_aps["construction_vehicle"] == 0.0
    assert metrics.label_tp_errors["construction_vehicle"]["trans_err"] == 1.0
    assert 0.01 < metrics.mean_ap < 0.95  # the scenarios are neither trivial nor hopeless
    json.dumps(metrics.to_dict(), allow_nan=False)


def test_racks_remove_bikes_from_both_sides():
    gt, pred = make_scenario(SCENARIOS["racks"])
    with_racks = EvalSet.build(gt, pred, CFG).filter(CFG)
    without = EvalSet.build(replace(gt, racks=type(gt.racks).empty()), pred, CFG).filter(CFG)
    bikes = [CLASS_INDEX["bicycle"], CLASS_INDEX["motorcycle"]]
    assert np.isin(with_racks.gt.label, bikes).sum() < np.isin(without.gt.label, bikes).sum()
    assert np.isin(with_racks.pred.label, bikes).sum() < np.isin(without.pred.label, bikes).sum()
    others = ~np.isin(without.gt.label, bikes)
    assert (~np.isin(with_racks.gt.label, bikes)).sum() == others.sum()


def _perfect(gt) -> PredictionSet:
    """A copy of every GT box the protocol keeps (boxes without points would be false positives)."""
    t = gt.boxes.select(gt.boxes.num_pts != 0)
    boxes = BoxTable(t.sample, t.translation, t.size, t.rotation, np.nan_to_num(t.velocity), t.label, t.attribute,
                     np.linspace(0.9, 0.2, len(t)), np.full(len(t), -1))
    return PredictionSet(gt.samples.tokens, boxes)


def test_perfect_and_empty_predictions():
    gt, _ = make_scenario(ScenarioSpec(n_samples=6, absent_classes=(), seed=7))
    m = evaluate(gt, _perfect(gt))
    assert m.mean_ap == pytest.approx(1.0, abs=1e-12)  # (1 - 0.1) / (1 - 0.1) up to rounding, as in the devkit
    assert m.tp_errors["trans_err"] == 0.0 and m.tp_errors["scale_err"] == 0.0 and m.tp_errors["vel_err"] == 0.0
    assert m.tp_errors["orient_err"] < 1e-12 and m.tp_errors["attr_err"] == 0.0
    assert abs(m.nd_score - 1.0) < 1e-12

    empty = PredictionSet(gt.samples.tokens, BoxTable.empty())
    m = evaluate(gt, empty)
    assert m.mean_ap == 0.0 and m.nd_score == 0.0
    assert all(v == 1.0 for v in m.tp_errors.values())


def test_empty_class_policy_skip_leaves_absent_classes_out():
    gt, pred = make_scenario(ScenarioSpec(n_samples=6, absent_classes=("bus", "trailer"), seed=8))
    devkit = evaluate(gt, pred)
    skip = evaluate(gt, pred, CFG.with_empty_classes(EmptyClassPolicy.SKIP))
    aps = devkit.mean_dist_aps
    present = [c for c in CFG.classes if c not in ("bus", "trailer")]
    assert devkit.mean_ap == pytest.approx(np.mean([aps[c] for c in CFG.classes]))
    assert skip.mean_ap == pytest.approx(np.mean([aps[c] for c in present]))
    assert np.isnan(skip.mean_dist_aps["bus"]) and np.isnan(skip.label_tp_errors["trailer"]["trans_err"])
    json.dumps(skip.to_dict(), allow_nan=False)


def test_bad_prediction_sets_are_rejected():
    gt, pred = make_scenario(ScenarioSpec(n_samples=4, seed=9))
    with pytest.raises(ValueError, match="lack 1 of 4 samples"):
        EvalSet.build(gt, PredictionSet(pred.tokens[:3], pred.boxes.select(pred.boxes.sample < 3)), CFG)
    with pytest.raises(ValueError, match="not in the ground truth"):
        EvalSet.build(gt, PredictionSet((*pred.tokens, "nope"), pred.boxes), CFG)
    crowded = BoxTable.concat([pred.boxes] * 20)
    with pytest.raises(ValueError, match="at most 500 per sample"):
        EvalSet.build(gt, PredictionSet(pred.tokens, crowded), CFG)
    with pytest.raises(ValueError, match="unknown classes"):
        DetectionConfig(class_range={"unicorn": 10})
    with pytest.raises(ValueError, match="dist_th_tp"):
        DetectionConfig(dist_th_tp=3.0)
    with pytest.raises(ValueError, match="ten classes"):
        devkit_config(DetectionConfig(class_range={"car": 50}))


def _frame(token: str, yaw: float, gt: Boxes, attrs: list[str], npts: list[int]) -> Frame:
    l2e = np.eye(4)
    l2e[:3, 3] = [0.94, 0.0, 1.84]
    e2g = np.eye(4)
    e2g[:3, :3] = rotz(yaw)
    e2g[:3, 3] = [300.0, 600.0, 0.0]
    return make_frame(gt, token=token, scene_name="scene-0103", ann_prefix="a", instance_prefix="i", attributes=attrs,
                      num_lidar_pts=npts, lidar_to_ego=l2e, ego_to_global=e2g)


def test_evaluate_on_frames_and_lidar_boxes():
    labels = np.array([CLASS_INDEX[c] for c in ("car", "car", "pedestrian", "barrier", "car")])
    centers = np.array([[10, 2, 0], [-20, 5, 0], [5, -5, 0], [12, 12, 0], [70, 0, 0]], float)
    lwh = np.array([[4.5, 1.9, 1.6], [4.5, 1.9, 1.6], [0.7, 0.7, 1.8], [0.5, 2.4, 1.0], [4.5, 1.9, 1.6]])
    gt_boxes = Boxes(centers, lwh, np.array([0.1, 2.0, -1.0, 0.5, 0.0]), np.array([[5, 0], [0, 0], [1, 0], [0, 0], [0, 0]]),
                     labels)
    attrs = ["vehicle.moving", "vehicle.parked", "pedestrian.moving", "", "vehicle.parked"]
    frames = [_frame("s0", 0.3, gt_boxes, attrs, [10, 10, 5, 3, 2]), _frame("s1", -1.2, gt_boxes, attrs, [10, 0, 5, 3, 2])]
    # Predictions: the GT moved by 0.3 m, the second car missed in s0, one false positive in s1.
    pred0 = Boxes(centers[[0, 2, 3]] + [0.3, 0, 0], lwh[[0, 2, 3]], gt_boxes.yaw[[0, 2, 3]],
                  gt_boxes.velocity[[0, 2, 3]], labels[[0, 2, 3]], np.array([0.9, 0.8, 0.7]))
    pred1 = Boxes(np.r_[centers[[0, 2, 3]] + [0.3, 0, 0], [[30, -30, 0]]], lwh[[0, 2, 3, 0]], np.r_[gt_boxes.yaw[[0, 2, 3]], 0],
                  np.r_[gt_boxes.velocity[[0, 2, 3]], [[0, 0]]], labels[[0, 2, 3, 0]], np.array([0.9, 0.8, 0.7, 0.95]))
    m = evaluate(frames, {"s0": pred0, "s1": pred1})
    assert m.num_gt["car"] == 3  # the far car (70 m) is beyond the car range, s1's second car has no points
    assert m.num_pred["car"] == 3
    assert m.label_tp_errors["car"]["trans_err"] == pytest.approx(0.3)
    assert m.label_tp_errors["pedestrian"]["trans_err"] == pytest.approx(0.3)
    assert m.label_tp_errors["car"]["orient_err"] == pytest.approx(0.0, abs=1e-9)
    assert m.label_tp_errors["car"]["vel_err"] == pytest.approx(0.0, abs=1e-9)
    # Derived attributes: the moving car (5 m/s) is vehicle.moving, matching its GT.
    assert m.label_tp_errors["car"]["attr_err"] == 0.0
    # Car at every threshold: FP (0.95), TP, TP over 3 GT -> precision 0, 1/2, 2/3 at recall 0, 1/3, 2/3;
    # interpolated on the 101-point grid, clipped at 0.1 above recall 0.1: the sums worked out by hand.
    assert m.mean_dist_aps["car"] == pytest.approx((5.29 + 15.95) / 90 / 0.9)
    assert m.mean_dist_aps["pedestrian"] == pytest.approx(1.0) and m.mean_dist_aps["barrier"] == pytest.approx(1.0)


def test_matching_equals_a_sequential_walk_in_a_dense_cluster():
    """Hundreds of boxes within 10 m: long chains of conflicts for the round-based resolution."""
    from lirafusion.eval.matching import candidate_pairs, greedy_match, score_order, xy_distance

    rng = np.random.default_rng(0)
    n_gt, n_pred = 120, 200
    gxy, pxy = rng.uniform(0, 10, (n_gt, 3)), rng.uniform(0, 10, (n_pred, 3))
    gxy[1] = gxy[0]  # a tied distance
    score = np.round(rng.uniform(size=n_pred), 1)  # many tied scores
    order = score_order(score)
    rank = np.empty(n_pred, np.int64)
    rank[order] = np.arange(n_pred)
    ths = CFG.dist_ths
    matched = greedy_match(candidate_pairs(np.zeros(n_gt, np.int64), gxy, np.zeros(n_pred, np.int64), pxy, max(ths)),
                           rank, ths, n_pred, n_gt)
    for ti, th in enumerate(ths):
        taken, ref = np.zeros(n_gt, bool), np.full(n_pred, -1)
        for p in order:  # the devkit's walk, one prediction at a time
            d = xy_distance(np.repeat(pxy[p:p + 1], n_gt, 0), gxy)
            d[taken] = np.inf
            g = int(np.argmin(d))
            if d[g] < th:
                ref[p], taken[g] = g, True
        np.testing.assert_array_equal(matched[ti], ref)
