"""The paper's 7-class CenterHead setting (Table II): a model trained on the 7 moving classes is validated,
evaluated and reported over those 7, and its training pastes and balances those 7 only."""

from __future__ import annotations

import dataclasses
import json
import logging

import numpy as np
import pytest
from drive_factory import write_tiny_dataset

from commands import main
from lirafusion.classes import CLASS_INDEX, CLASSES, CLASSES_7
from lirafusion.config import preset
from lirafusion.data.augment import class_balanced_indices
from lirafusion.data.gt_database import PASTED_TOKEN_PREFIX, GTPasteConfig
from lirafusion.data.nuscenes_frames import NuScenesFrames
from lirafusion.eval.config import TP_METRICS, DetectionConfig
from lirafusion.eval.detection_metrics import evaluate
from lirafusion.eval.eval_set import PredictionSet
from lirafusion.eval.synthetic import ScenarioSpec, make_scenario
from lirafusion.eval.validation import ValidationResult, max_difference
from lirafusion.model.checkpoint import load_checkpoint
from lirafusion.model.detector import build_detector
from lirafusion.model.predict import EVAL_BATCH_SIZE, predict
from lirafusion.zoo.report import build_report
from lirafusion.run_files import HISTORY_FILE, VAL_METRICS_FILE
from lirafusion.train import TrainConfig, augmentation_schedule, load_train_data, train, validate
from lirafusion.zoo.store import checkpoint_dir, publish
from lirafusion.zoo.variants import ALL_VARIANTS

pytestmark = pytest.mark.usefixtures("one_thread")

MINI = dict(train_split="mini_train", val_split="mini_val")
# The 7 in the protocol's order (the order the means run in).
SEVEN = DetectionConfig.for_classes(CLASSES_7).classes


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    # scene-0061 is in mini_train, scene-0103 in mini_val; the tracks hold a car, a pedestrian, a bicycle
    # and a barrier (a class the 7-class model does not predict).
    root, drive = write_tiny_dataset(tmp_path_factory.mktemp("seven"), n_scenes=2, n_keyframes=4,
                                     scene_names=["scene-0061", "scene-0103"])
    return root, drive.version


def _nds(m: dict) -> float:
    """NDS by hand from a metrics dict: 5 mAP plus the five TP scores, each averaged over the scored classes."""
    errors = [np.nanmean([m["label_tp_errors"][c][k] for c in m["classes"]]) for k in TP_METRICS]
    return (5 * m["mean_ap"] + sum(max(0.0, 1 - e) for e in errors)) / 10


def test_seven_class_config_keeps_the_protocol_order_and_ten_classes_are_the_official_config():
    assert SEVEN == ("car", "truck", "bus", "trailer", "pedestrian", "motorcycle", "bicycle")
    assert DetectionConfig.for_classes(CLASSES) == DetectionConfig.cvpr_2019()
    assert list(DetectionConfig.for_classes(CLASSES).class_range) == list(DetectionConfig.cvpr_2019().class_range)
    with pytest.raises(ValueError, match="unicorn"):
        DetectionConfig.for_classes(("car", "unicorn"))
    with pytest.raises(ValueError, match="need classes"):
        DetectionConfig.for_classes(())


def test_seven_class_scoring_averages_over_the_seven_classes_only():
    gt, pred = make_scenario(ScenarioSpec(n_samples=10, absent_classes=(), seed=5))
    seven = np.isin(pred.boxes.label, [CLASS_INDEX[c] for c in CLASSES_7])
    pred = PredictionSet(pred.tokens, pred.boxes.select(seven))  # what a 7-class model predicts
    m7 = evaluate(gt, pred, DetectionConfig.for_classes(CLASSES_7)).to_dict()
    m10 = evaluate(gt, pred).to_dict()
    assert m7["classes"] == list(SEVEN) and list(m7["mean_dist_aps"]) == list(SEVEN)
    assert m7["mean_ap"] == pytest.approx(np.mean([m7["mean_dist_aps"][c] for c in SEVEN]))
    assert m7["nd_score"] == pytest.approx(_nds(m7))
    assert m7["mean_ap"] > 0.2
    # Over ten the absent three count AP 0: the same seven APs, mAP scaled by 7/10.
    assert all(m10["mean_dist_aps"][c] == m7["mean_dist_aps"][c] for c in SEVEN)
    assert m10["mean_ap"] == pytest.approx(0.7 * m7["mean_ap"])
    assert m10["nd_score"] < m7["nd_score"]


def test_seven_class_model_validates_and_evaluates_over_its_seven_classes(dataset, tmp_path, capsys, caplog):
    root, version = dataset
    cfg = TrainConfig(epochs=4, batch_size=2, lr=3e-3, workers=0, gt_paste=False, augment=False, val_every=100, **MINI)
    det = preset("tiny", "lo", seven_classes=True)  # CenterPoint-7: the zoo's one 7-class variant
    # A few steps leave every heatmap score under the default 0.1: keep the low ones, so that there are
    # detections to score (and the devkit, which rejects a results file without boxes, has some).
    det = det.replace(head=dataclasses.replace(det.head, score_threshold=0.01))
    final = train(cfg, det, root, version, tmp_path / "run")
    m = final.metrics
    assert sum(m["num_pred"].values()) > 0 and final.nd_score > 0
    assert final.classes == SEVEN and m["classes"] == list(SEVEN) and set(m["mean_dist_aps"]) == set(CLASSES_7)
    assert final.mean_ap == pytest.approx(np.mean([m["mean_dist_aps"][c] for c in SEVEN]))
    assert final.nd_score == pytest.approx(_nds(m))
    # The JSON the run writes says which classes were scored.
    assert json.loads((tmp_path / "run" / HISTORY_FILE).read_text())[-1]["metrics"]["classes"] == list(SEVEN)

    # The same detections over all ten: identical per-class APs, mAP 7/10 of the 7-class one.
    model, config = load_checkpoint(tmp_path / "run" / "model")
    frames = NuScenesFrames.for_inputs(root, version, config.input)
    tokens = frames.sample_tokens(frames.split_scene_names("mini_val"))
    val_frames, preds = predict(model, frames, tokens, config.input, EVAL_BATCH_SIZE)
    m10 = evaluate(val_frames, preds).to_dict()
    assert all(m10["mean_dist_aps"][c] == m["mean_dist_aps"][c] for c in SEVEN)
    assert m10["mean_ap"] == pytest.approx(0.7 * final.mean_ap)
    assert m10["nd_score"] < final.nd_score  # the absent three add TP errors of 1
    with pytest.raises(ValueError, match="different classes"):
        max_difference(m10, m)

    # Published, its val_metrics.json names the 7; `eval --checkpoint` scores the same 7 and `--official` adds
    # the devkit's 10-class numbers and ours over 10.
    folder = publish(tmp_path / "run", "centerpoint_7", zoo=tmp_path / "zoo")
    assert ValidationResult.read(folder / VAL_METRICS_FILE).metrics["classes"] == list(SEVEN)
    out = tmp_path / "m.json"
    with caplog.at_level(logging.INFO, logger="commands.eval"):
        rc = main(["eval", "--checkpoint", str(folder), "--dataroot", str(root), "--version", version,
                   "--official", "--breakdowns", "--output", str(out)])
    assert rc == 0
    res = json.loads(out.read_text())
    assert res["overall"]["classes"] == list(SEVEN) and res["difference_to_committed"] <= 1e-6
    assert all(res["by_distance"][b]["classes"] == list(SEVEN) for b in res["by_distance"])
    assert all(res["by_weather"][w]["classes"] == list(SEVEN) for w in res["by_weather"])
    assert res["overall_all_classes"]["classes"] == list(DetectionConfig.cvpr_2019().classes)
    assert res["overall_all_classes"]["mean_ap"] == pytest.approx(m10["mean_ap"])
    assert set(res["official"]["label_aps"]) == set(CLASSES)
    # The devkit's APs are ours over ten (its TP errors differ by ~1e-3 here: it takes GT yaw and velocity
    # from its own tables, ours come from the frames the model ran on).
    ours10, official = res["overall_all_classes"], res["official"]
    assert ours10["mean_ap"] == official["mean_ap"] and ours10["nd_score"] == pytest.approx(official["nd_score"], abs=1e-3)
    assert all(ours10["mean_dist_aps"][c] == official["mean_dist_aps"][c] for c in CLASSES)
    assert "devkit's DetectionEval scores all 10 classes, this model predicts 7" in caplog.text
    assert "Scored over 7 of 10 classes" in capsys.readouterr().out

    # The report lays a 7-class zoo out as the paper's Table II, with the published CenterHead rows.
    text, results = build_report(tmp_path / "zoo", root, version)
    entry = results["variants"]["centerpoint_7"]
    assert entry["classes"] == list(det.classes) and entry["radar_on"]["overall"]["classes"] == list(SEVEN)
    assert entry["radar_on"]["overall"]["mean_ap"] == pytest.approx(final.mean_ap, abs=1e-6)
    assert "## Table II: NDS, mAP and AP per class (CenterHead, 7 classes)" in text
    assert "| Method | Sensor | NDS | mAP | Car | Ped | Bicycle | Bus | Truck | Trailer | Moto |" in text
    assert "| *paper* CenterPoint-7 | LO | 69.41 | 61.38 | 86.0 |" in text
    assert "| CenterPoint-7 (centerpoint_7) | LO |" in text and entry["head"] == "CenterHead"


def test_ten_class_model_is_scored_as_before(dataset):
    root, version = dataset
    det = preset("tiny", "lo")
    model = build_detector(det)
    model.eval()
    frames = NuScenesFrames.for_inputs(root, version, det.input)
    tokens = frames.sample_tokens(frames.split_scene_names("mini_val"))
    result = validate(model, frames, tokens, det)
    val_frames, preds = predict(model, frames, tokens, det.input, EVAL_BATCH_SIZE)
    official_protocol = evaluate(val_frames, preds, DetectionConfig.cvpr_2019()).to_dict()
    for key in ("label_aps", "mean_dist_aps", "mean_ap", "label_tp_errors", "tp_errors", "nd_score", "num_gt",
                "num_pred", "cfg", "classes"):
        assert result.metrics[key] == official_protocol[key], key
    assert result.classes == tuple(DetectionConfig.cvpr_2019().classes)


def test_committed_zoo_results_score_all_ten_classes():
    for variant in ALL_VARIANTS:
        val = ValidationResult.read(checkpoint_dir(variant) / "val_metrics.json")
        assert val.classes == DetectionConfig.cvpr_2019().classes, variant.name


def test_cbgs_balances_the_models_classes_only(dataset, tmp_path):
    car, ped, barrier, cone = (CLASS_INDEX[c] for c in ("car", "pedestrian", "barrier", "traffic_cone"))
    labels = ([np.array([car, car])] * 40 + [np.array([ped, barrier])] * 10 + [np.array([barrier])] * 20
              + [np.array([cone])] * 10)
    outside = set(range(50, 80))  # frames holding only classes a 7-class model does not predict
    seven = class_balanced_indices(labels, np.random.default_rng(0), CLASSES_7)
    # D = 50 (frame, class) pairs over C = 7: int(50 / 7) = 7 draws for each of the two classes present.
    assert len(seven) == 14 and not outside & set(seven)
    ten = class_balanced_indices(labels, np.random.default_rng(0))
    assert outside & set(ten) and ten == class_balanced_indices(labels, np.random.default_rng(0), CLASSES)
    with pytest.raises(ValueError, match="unicorn"):
        class_balanced_indices(labels, np.random.default_rng(0), ("unicorn",))

    # Training draws CBGS over the model's classes.
    root, version = dataset
    cfg = TrainConfig(epochs=1, batch_size=2, workers=0, gt_paste=False, augment=False, class_balanced=True, **MINI)
    det = preset("tiny", "full", seven_classes=True)
    data = load_train_data(cfg, det, root, version)
    train_labels = [data.frames.frame(t).gt.boxes.labels for t in data.train_tokens]
    assert any((lab == barrier).any() for lab in train_labels)
    assert data.balanced == class_balanced_indices(train_labels, np.random.default_rng(cfg.seed), CLASSES_7)


def test_gt_paste_never_pastes_a_class_the_model_does_not_predict(dataset, tmp_path):
    root, version = dataset
    assert GTPasteConfig.for_classes(CLASSES) == GTPasteConfig()
    with pytest.raises(ValueError, match="unicorn"):
        GTPasteConfig.for_classes(("unicorn",))
    frames = NuScenesFrames.for_inputs(root, version, preset("tiny", "full").input)
    tokens = frames.sample_tokens(frames.split_scene_names("mini_train"))
    cfg = TrainConfig(epochs=1, batch_size=2, workers=0, gt_paste=True, augment=False, **MINI)

    def pasted_labels(classes) -> set[str]:
        paste = augmentation_schedule(cfg, frames, tokens, classes)(0).paste
        assert set(paste.config.sample_groups) == set(classes)
        seen = set()
        for seed in range(10):
            for t in tokens:
                out = paste(frames.frame(t), np.random.default_rng(seed))
                new = [i for i, tok in enumerate(out.gt.tokens) if tok.startswith(PASTED_TOKEN_PREFIX)]
                seen |= {CLASSES[label] for label in out.gt.boxes.labels[new]}
        return seen

    ten = pasted_labels(CLASSES)
    assert "barrier" in ten  # the database holds barriers, and a 10-class model gets them pasted
    seven = pasted_labels(CLASSES_7)
    assert seven and seven <= set(CLASSES_7)
