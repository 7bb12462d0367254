"""The app's pure parts: the inference worker's scheduling, A/B matching, gate images, box geometry."""

from __future__ import annotations

import math
import threading

import numpy as np
import pytest

from app import gates as G
from app.client_state import GateModality, GateView
from app.compare import compare
from app.inference import InferenceKey, InferenceWorker
from app.metrics_panel import ClassRow, FrameSummary, FrameTable, LatencyRow, summary_markdown, summary_text
from app.prediction import GateArrays, ModelSettings, Prediction
from app.scene_draw import SEGMENTS_PER_BOX, box_segments, filter_boxes
from lirafusion.classes import CLASS_INDEX
from lirafusion.config import FusionMode, GateMode, HeadKind
from lirafusion.data.frame import Boxes
from lirafusion.model.timings import StageTimings


def boxes(xy, labels, scores=None):
    n = len(xy)
    c = np.concatenate([np.asarray(xy, float).reshape(n, 2), np.zeros((n, 1))], axis=1)
    return Boxes(c, np.tile([4.0, 2.0, 1.5], (n, 1)), np.zeros(n), np.zeros((n, 2)),
                 np.array([CLASS_INDEX[name] for name in labels]), None if scores is None else np.asarray(scores, float))


class GatedPredictor:
    """A predictor for scheduling tests: each call blocks until released and records its key.

    It returns empty detections: the worker's queueing, not a model, is under test here."""

    def __init__(self):
        self.calls: list[InferenceKey] = []
        self.release = threading.Semaphore(0)
        self.started = threading.Event()

    def __call__(self, key: InferenceKey) -> Prediction:
        self.calls.append(key)
        self.started.set()
        assert self.release.acquire(timeout=30)
        return stub_prediction(key)


def stub_prediction(key: InferenceKey) -> Prediction:
    return Prediction(key.sample_token, key.settings, "stub", Boxes.empty(), None, StageTimings({"decode": 1.0}), 0, 0)


def test_latest_request_per_requester_wins_and_results_are_cached():
    pred = GatedPredictor()
    w = InferenceWorker(pred)
    k0, k1, k2, k3 = (InferenceKey.of(f"t{i}", ModelSettings()) for i in range(4))
    try:
        f0 = w.request("tab-a", k0)
        assert pred.started.wait(10)  # k0 is running
        f1 = w.request("tab-a", k1)
        f2 = w.request("tab-a", k2)  # replaces k1 (never run): its Future is cancelled
        f3 = w.request("tab-b", k3)  # another requester: queued after tab-a's
        assert f1.cancelled() and not f0.cancelled()
        for _ in range(3):
            pred.release.release()
        assert [f.result(30).sample_token for f in (f0, f2, f3)] == ["t0", "t2", "t3"]
        assert w.wait_idle(30)
        assert pred.calls == [k0, k2, k3]
        # Cached: an already finished Future, no model run.
        again = w.request("tab-c", k2)
        assert again.done() and again.result() is f2.result() and len(pred.calls) == 3
        assert w.cached(k0) is not None and w.stats()["runs"] == 3
    finally:
        for _ in range(5):
            pred.release.release()
        w.close()


def test_canonical_settings_share_a_cache_entry():
    a = InferenceKey.of("t", ModelSettings(True, FusionMode.EARLY, GateMode.CHANNEL_CONSTANT))
    b = InferenceKey.of("t", ModelSettings(True, FusionMode.EARLY, GateMode.CHANNEL_SPECIFIC))
    assert a == b
    assert InferenceKey.of("t", ModelSettings(False)) != InferenceKey.of("t", ModelSettings(True))
    assert ModelSettings(True, FusionMode.LO).canonical() == ModelSettings(False, FusionMode.LO).canonical()


def test_settings_are_named_by_their_zoo_variant():
    assert ModelSettings(True, FusionMode.FULL, GateMode.CHANNEL_CONSTANT).slug == "full_cc-radar"
    assert ModelSettings(False, FusionMode.EARLY, GateMode.CHANNEL_CONSTANT).slug == "early-no-radar"
    assert ModelSettings(True, FusionMode.LO).slug == "lo-no-radar"
    assert ModelSettings(False, FusionMode.MIDDLE).label == "middle_cs, radar OFF"
    assert ModelSettings(True, FusionMode.LO).label == "lo"
    # Head and classes are part of the variant: other weights, another cache entry and file name.
    trans = ModelSettings(True, FusionMode.FULL, GateMode.CHANNEL_CONSTANT, HeadKind.TRANS)
    assert trans.slug == "trans_full_cc-radar" and InferenceKey.of("t", trans) != InferenceKey.of("t", ModelSettings(
        True, FusionMode.FULL, GateMode.CHANNEL_CONSTANT))
    assert ModelSettings(True, FusionMode.LO, seven_classes=True).label == "centerpoint_7"
    assert ModelSettings(False, FusionMode.QUERY).canonical() == ModelSettings(False, FusionMode.QUERY, head=HeadKind.TRANS)
    assert ModelSettings(False, FusionMode.PAINT, GateMode.CHANNEL_CONSTANT).label == "ezfusion_lr, radar OFF"


def test_worker_survives_a_failing_prediction():
    def bad(key):
        raise RuntimeError("corrupt frame")

    w = InferenceWorker(bad)
    try:
        fut = w.request(1, InferenceKey.of("x", ModelSettings()))
        assert isinstance(fut.exception(10), RuntimeError) and w.stats()["failures"] == 1
        with pytest.raises(RuntimeError, match="corrupt frame"):
            w.compute(InferenceKey.of("y", ModelSettings()), timeout=10)
    finally:
        w.close()


def test_worker_survives_a_failing_callback():
    w = InferenceWorker(stub_prediction)
    try:
        fut = w.request(1, InferenceKey.of("x", ModelSettings()))
        fut.add_done_callback(lambda f: 1 / 0)  # logged by concurrent.futures, the worker goes on
        assert w.compute(InferenceKey.of("y", ModelSettings()), timeout=10).sample_token == "y"
    finally:
        w.close()


def test_prefetch_runs_when_idle():
    pred = GatedPredictor()
    w = InferenceWorker(pred)
    keys = [InferenceKey.of(f"p{i}", ModelSettings()) for i in range(2)]
    try:
        w.prefetch(keys)
        for _ in range(2):
            pred.release.release()
        assert w.wait_idle(30)
        assert pred.calls == keys and all(w.cached(k) for k in keys)
    finally:
        w.close()


def test_compare_finds_one_sided_detections():
    a = boxes([[0, 0], [10, 0], [20, 0]], ["car", "car", "pedestrian"], [0.9, 0.8, 0.7])
    b = boxes([[0.5, 0], [20, 0.3], [30, 0]], ["car", "car", "pedestrian"], [0.9, 0.8, 0.7])
    r = compare(a, b)
    # (0,0) car matches (0.5,0) car; (20,0) pedestrian has no pedestrian partner within 2 m.
    assert r.only_a.tolist() == [False, True, True]
    assert r.only_b.tolist() == [False, True, True]
    assert compare(a, a).counts == (0, 0)


def test_box_segments_and_filters():
    b = boxes([[0, 0], [5, 5]], ["car", "truck"], [0.2, 0.6])
    seg = box_segments(b)
    assert seg.shape == (2 * SEGMENTS_PER_BOX, 2, 3) and seg.dtype == np.float32
    # Every segment endpoint lies on its box's surface: |local x| <= l/2, |y| <= w/2, |z| <= h/2.
    first = seg[:SEGMENTS_PER_BOX].reshape(-1, 3)
    assert np.all(np.abs(first[:, 0]) <= 2.0 + 1e-5) and np.all(np.abs(first[:, 2]) <= 0.75 + 1e-5)
    assert len(filter_boxes(b, 0.5, None)) == 1
    assert filter_boxes(b, None, frozenset({"car"})).label_names() == ["car"]
    assert len(box_segments(Boxes.empty())) == 0


def gate_arrays(channels: int) -> GateArrays:
    rng = np.random.default_rng(0)
    return GateArrays([rng.random((channels, 16, 16), dtype=np.float32), rng.random((2 * channels, 8, 8), dtype=np.float32)],
                      [rng.random((channels, 16, 16), dtype=np.float32), rng.random((2 * channels, 8, 8), dtype=np.float32)])


def test_gate_images():
    g = gate_arrays(6)
    t = G.gate_tensor(g, GateModality.LIDAR, 0)
    t[2] = 1.0  # channel 2 is the most different from the mean
    assert G.most_different_channels(t, 3)[0] == 2
    img = G.colorize(np.eye(4, dtype=np.float32), 8)
    assert img.shape == (8, 8, 3)
    # +y up: row 0 of the map (smallest y) is the image's bottom row.
    m = np.zeros((4, 4), np.float32)
    m[0] = 1.0
    up = G.colorize(m)
    assert (up[-1] == G.colormap.apply(np.array(1.0), 0, 1)).all() and (up[0] == G.colormap.apply(np.array(0.0), 0, 1)).all()
    for view in GateView:
        panel, caption = G.panel_image(g, GateModality.RADAR, 1, view, 4)
        assert panel.ndim == 3 and panel.shape[1] > G.PANEL_PX // 2 and caption.startswith("radar gate, scale 1")
    cc = GateArrays([np.full((1, 16, 16), 0.2, np.float32)], [np.full((1, 16, 16), 0.8, np.float32)])
    _, caption = G.panel_image(cc, GateModality.LIDAR, 0, GateView.GRID, 0)
    assert "channel-constant" in caption
    bar = G.colorbar(100)
    assert bar.shape[0] == 100 and not (bar[0, 0] == bar[-1, 0]).all()
    with pytest.raises(ValueError, match="scale 5 out of range"):
        G.gate_tensor(g, GateModality.LIDAR, 5)
    assert G.summary_image(g).shape[0] > G.summary_image(cc).shape[0]


def test_metrics_rows_render_as_markdown_and_text():
    nan = math.nan
    table = FrameTable(2.0, 0.3, (ClassRow("car", 2, 1, 0, 0.5, 0.21, 0.4, 3.0), ClassRow("pedestrian", 0, 3, 1, nan, nan, nan)),
                       ClassRow("all", 2, 4, 1, 0.25, 0.21, 0.4, 3.0))
    s = FrameSummary("tiny/full_cs (random init, seed 0)", "full_cs, radar OFF", table, None,
                     (LatencyRow("voxelize", 1.26), LatencyRow("decode", 2.0)), 3.26, 1000, 0)
    md = summary_markdown(s)
    assert "| class | TP | FP | FN | AP | ATE m | AOE rad | AVE m/s |" in md
    assert "| car | 2 | 1 | 0 | 0.500 | 0.21 | 3.00 | 0.40 |" in md and "| pedestrian | 0 | 3 | 1 | – |" in md
    assert "| voxelize | 1.3 |" in md and "| **total** | **3.3** |" in md
    assert md.endswith("model input: 1000 LiDAR, 0 radar points")
    text = summary_text(s)
    assert "TP 2  FP 4  FN 1" in text and "frame AP 0.250" in text and "voxelize: 1.3" in text
    assert "AOE 3.00 rad" in text and "no matched boxes" in text
    assert "|" not in text and "*" not in text and text.endswith("model input: 1000 LiDAR, 0 radar points")
    failed = summary_markdown(FrameSummary("m", "lo", None, "per-frame metrics failed: boom", (), 0.0, 1, 0))
    assert "per-frame metrics failed: boom" in failed
