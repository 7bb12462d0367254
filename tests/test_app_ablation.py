"""Issue 13: a toggle never waits for background work (warm-up, prefetch, the live ablation preempt at the
next layer), every zoo model is warmed at start, box-only changes send no point cloud, GT and prediction
labels never overprint, and the live ablation panel fills in every variant and switches the viewer."""

from __future__ import annotations

import threading
import time

import numpy as np
import pytest
from app_fixtures import RANDOM_INIT, ctx, server, tiny_zoo  # noqa: F401 (pytest fixtures)
from drive_factory import write_tiny_dataset

from app import inference, scene_draw
from app.ablation import (
    ABLATION_SETTINGS,
    AblationRunner,
    AblationStatus,
    RowState,
    Throttle,
    ablation_chart,
    ablation_markdown,
    ablation_settings,
    paper_numbers,
    row_label,
)
from app.context import Warmup
from app.controller import Slot
from app.frame_source import open_dataset
from app.inference import (
    InferenceKey,
    InferenceWorker,
    Preempted,
    Priority,
    check_preempted,
)
from app.metrics_panel import SceneMetricsCache
from app.prediction import ModelSettings, Prediction
from app.viewer_session import ViewerSession
from lirafusion.classes import CLASS_INDEX
from lirafusion.config import FusionMode, GateMode, HeadKind
from lirafusion.data.frame import Boxes
from lirafusion.model.timings import StageTimings
from lirafusion.paper_tables import TABLE_II, TABLE_VII, TABLE_VIII
from lirafusion.zoo.variants import APP_VARIANTS, VARIANTS

WAIT_S = 120


def stub(key: InferenceKey) -> Prediction:
    return Prediction(key.sample_token, key.settings, "stub", Boxes.empty(), None, StageTimings({"decode": 1.0}), 1, 0)


class LayeredPredictor:
    """A model run of `layers` steps, each a `check_preempted` yield point (as the zoo's layer hooks);
    keys whose token is in `held` wait for `release` before their first layer."""

    def __init__(self, layers: int = 50, layer_s: float = 0.01, held: frozenset[str] = frozenset()):
        self.layers, self.layer_s, self.held = layers, layer_s, held
        self.started: list[InferenceKey] = []
        self.finished: list[InferenceKey] = []
        self.release = threading.Event()
        self.running = threading.Event()

    def __call__(self, key: InferenceKey) -> Prediction:
        self.started.append(key)
        self.running.set()
        for _ in range(self.layers):
            check_preempted()
            if key.sample_token in self.held:
                self.release.wait(WAIT_S)
            time.sleep(self.layer_s)
        self.finished.append(key)
        return stub(key)


def test_a_request_preempts_background_work_and_the_work_resumes():
    pred = LayeredPredictor(held=frozenset({"bg0"}))
    w = InferenceWorker(pred)
    try:
        bg = [w.background(InferenceKey.of(f"bg{i}", ModelSettings()), Priority.ABLATION, owner="a") for i in range(3)]
        assert pred.running.wait(10) and pred.started[0].sample_token == "bg0"  # bg0 runs, held at its first layer
        t0 = time.monotonic()
        req = w.request("tab", InferenceKey.of("toggle", ModelSettings(False)))
        pred.release.set()  # bg0 reaches its next layer: it must give way there
        assert req.result(WAIT_S).sample_token == "toggle"
        waited = time.monotonic() - t0
        assert not any(f.done() for f in bg), "the request was answered before any background job finished"
        assert waited < pred.layers * pred.layer_s * 2, f"the request waited {waited:.2f} s: a whole background run"
        assert [f.result(WAIT_S).sample_token for f in bg] == ["bg0", "bg1", "bg2"]
        assert w.stats()["preemptions"] >= 1 and [k.sample_token for k in pred.finished] == ["toggle", "bg0", "bg1", "bg2"]
        # Priorities: warm-up before speculation before the ablation, whatever the order of submission.
        pred.started.clear()
        w.request("blocker", InferenceKey.of("x", ModelSettings()))  # occupies the worker while these queue
        futs = [w.background(InferenceKey.of(t, ModelSettings()), p, owner="b")
                for t, p in (("abl", Priority.ABLATION), ("spec", Priority.SPECULATE), ("warm", Priority.WARMUP))]
        for f in futs:
            f.result(WAIT_S)
        assert [k.sample_token for k in pred.started[-3:]] == ["warm", "spec", "abl"]
    finally:
        pred.release.set()
        w.close()


def test_background_results_are_cached_only_when_asked_and_owners_cancel_their_own():
    pred = LayeredPredictor(layers=1, held=frozenset({"hold"}))
    w = InferenceWorker(pred)
    try:
        first = w.background(InferenceKey.of("hold", ModelSettings()), Priority.ABLATION, owner="x")
        assert pred.running.wait(10)
        kept = w.background(InferenceKey.of("kept", ModelSettings()), Priority.ABLATION, owner="x", store=True)
        gone = w.background(InferenceKey.of("gone", ModelSettings()), Priority.ABLATION, owner="x", store=False)
        mine = w.background(InferenceKey.of("mine", ModelSettings()), Priority.ABLATION, owner="y")
        shared = [w.background(InferenceKey.of("both", ModelSettings()), Priority.ABLATION, owner=o) for o in "xy"]
        assert w.cancel_background("y") == 2
        assert mine.cancelled() and shared[1].cancelled() and not shared[0].cancelled()
        pred.release.set()
        for f in (first, kept, gone, shared[0]):
            f.result(WAIT_S)
        assert w.wait_idle(WAIT_S)
        assert w.cached(InferenceKey.of("kept", ModelSettings())) is not None
        assert w.cached(InferenceKey.of("gone", ModelSettings())) is None
        assert "mine" not in [k.sample_token for k in pred.started]
    finally:
        pred.release.set()
        w.close()


def test_throttle_defers_and_keeps_the_last_call():
    calls = []
    t = Throttle(lambda: calls.append(time.monotonic()), 0.2)
    for _ in range(20):
        t()
    assert len(calls) == 1
    time.sleep(0.5)
    assert len(calls) == 2, "the calls within the interval end in one deferred call"
    t.close()


# ----- with the tiny models -----


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    return write_tiny_dataset(tmp_path_factory.mktemp("ablation"), n_scenes=2, n_keyframes=3, rain_scene=1)


@pytest.fixture
def session(ctx, server):
    s = ViewerSession(server, ctx)
    s.panels.model.threshold.value = 0.0
    assert s.controller.wait_for_predictions(WAIT_S)
    yield s
    s.close()
    server.gui.reset()
    server.scene.reset()


def test_model_layers_are_preemption_points(ctx):
    zoo, source = ctx.zoo, ctx.source
    s = ModelSettings()
    frame = source.frame(source.token(0, 1), zoo.input_for(s))
    want = zoo.predict(frame, s)
    calls = []
    inference._thread_state.should_yield = lambda: calls.append(1) or len(calls) > 3
    try:
        with pytest.raises(Preempted):
            zoo.predict(frame, s)
    finally:
        inference._thread_state.should_yield = None
    assert len(calls) == 4, "the run gave way at the first yield point that saw a waiting request"
    again = zoo.predict(frame, s)  # an interrupted forward leaves the model as it was
    np.testing.assert_allclose(again.boxes.as_array(), want.boxes.as_array())
    np.testing.assert_allclose(again.boxes.scores, want.boxes.scores)


def test_warmup_builds_every_model_and_a_toggle_during_it_comes_first(dataset):
    root, drive = dataset
    zoo = tiny_zoo(root)
    source = open_dataset(root, drive.version, zoo.input_config)
    release = threading.Event()
    warm_started = threading.Event()

    def predict(key: InferenceKey) -> Prediction:
        if key.sample_token == source.token(0, 0) and key.settings.radar:  # a warm-up run: slow, many layers
            warm_started.set()
            for _ in range(200):
                check_preempted()
                release.wait(0.02)
        return zoo.predict(source.frame(key.sample_token, zoo.input_for(key.settings)), key.settings)

    worker = InferenceWorker(predict)
    warm = Warmup(worker, variants=zoo.runnable_variants())  # as AppContext does: the untrained have no model
    heard = []
    warm.subscribe(lambda done, total: heard.append((done, total)))
    try:
        warm.start(source.token(0, 0))
        assert warm_started.wait(WAIT_S)
        toggle = worker.request("tab", InferenceKey.of(source.token(0, 1), ModelSettings(False)))
        p = toggle.result(WAIT_S)
        assert p.radar_points_in == 0 and not warm.finished, "the toggle was answered only after the warm-up"
        release.set()
        assert warm.wait(WAIT_S) and not warm.failed
        assert zoo.builds == len(VARIANTS) == warm.total == 6
        assert heard[-1] == (6, 6) and [d for d, _ in heard] == list(range(1, 7))
        assert {s.variant.name for s in warm.settings} == {v.name for v in VARIANTS}
        assert warm.settings[0] == ModelSettings().canonical(), "the default setting is warmed first"
        for s in warm.settings:  # the first frame is ready under every variant
            assert worker.cached(InferenceKey.of(source.token(0, 0), s)) is not None
        assert worker.stats()["preemptions"] >= 1
    finally:
        release.set()
        worker.close()


def test_warmup_and_the_live_ablation_skip_untrained_variants(session, ctx):
    untrained = tuple(v.name for v in APP_VARIANTS if v.name not in RANDOM_INIT)
    assert ctx.untrained == untrained and "trans_full_cs" in untrained and "futr3d_lr" in untrained
    assert [s.variant.name for s in ctx.warmup.settings] == ["full_cs", "lo", "early", "middle_cs", "middle_cc", "full_cc"]
    assert ctx.ablation_settings == ABLATION_SETTINGS  # the six's rows only
    empty = Warmup(ctx.worker, variants=())  # nothing with weights: done at once, nobody waits
    empty.start("any")
    assert empty.finished and empty.total == 0 and empty.progress() == (0, 0)
    # A tab on an untrained variant runs the ablation of the trained ones, and the table names the rest.
    session.panels.model.head.value = "trans"
    session.on_ablation_live(True)
    try:
        st = session.ablation.status()
        assert [r.settings for r in st.rows] == list(ABLATION_SETTINGS)
        assert all(r.settings.head is HeadKind.CENTER for r in st.rows)
        session._on_ablation_change()
        md = session.panels.ablation.table.content
        assert f"Not trained, so not in the table: {', '.join(untrained)}" in md
        assert list(session.panels.ablation.choice.options) == [row_label(s) for s in ABLATION_SETTINGS]
    finally:
        session.on_ablation_live(False)
    # Every selectable variant has rows once trained: radar on and off, one row for the LiDAR-only ones.
    every = ablation_settings(APP_VARIANTS)
    lidar_only = [v for v in APP_VARIANTS if not v.fusion.uses_radar]
    assert len(every) == 2 * len(APP_VARIANTS) - len(lidar_only) and len({row_label(s) for s in every}) == len(every)


def test_warmup_status_line(session, ctx):
    session._on_warmup(3, 6)
    assert session.warm_line.content == "warming models 3/6 …" and session.warm_line.visible
    session._on_warmup(6, 6)
    assert not session.warm_line.visible


def test_box_only_changes_send_no_point_cloud(session, server):
    drawn = session.points_drawn
    session.panels.model.radar.value = False
    session.panels.model.fusion.value = "middle"
    session.panels.model.gate.value = "channel_constant"
    assert session.controller.wait_for_predictions(WAIT_S)
    session.panels.model.threshold.value = 0.5
    session.panels.model.show_labels.value = False
    session.panels.model.classes["car"].value = False
    session.panels.compare.compare.value = True
    assert session.controller.wait_for_predictions(WAIT_S)
    session.panels.gates.view.value = "one channel"
    assert session.points_drawn == drawn, "toggles that change boxes and gates only re-sent the point cloud"
    session.panels.display.point_size.value = 0.1  # a display change does redraw the points
    assert session.points_drawn == drawn + 1
    session.panels.frames.step.value = "next ▶"  # and so does a new frame
    assert session.points_drawn == drawn + 2


def _boxes(n: int, scores: bool) -> Boxes:
    c = np.array([[5.0 * i, 2.0, 0.0] for i in range(n)])
    return Boxes(c, np.tile([4.0, 2.0, 1.6], (n, 1)), np.zeros(n), np.zeros((n, 2)),
                 np.full(n, CLASS_INDEX["car"]), np.full(n, 0.84) if scores else None)


def test_gt_and_prediction_labels_of_a_match_do_not_overprint(server):
    gt, pred = _boxes(3, False), _boxes(3, True)  # each prediction exactly on its GT box
    scene_draw.draw_boxes(server.scene, "gt", gt, (0, 200, 0), True)
    scene_draw.draw_boxes(server.scene, "pred", pred, (255, 120, 0), True)
    scene_draw.draw_boxes(server.scene, "pred_b", pred, (0, 0, 255), True)
    try:
        for i in range(3):
            g = server.scene.get_handle_by_name(f"{scene_draw.NODE_LABELS}/gt/{i}")
            p = server.scene.get_handle_by_name(f"{scene_draw.NODE_LABELS}/pred/{i}")
            b = server.scene.get_handle_by_name(f"{scene_draw.NODE_LABELS}/pred_b/{i}")
            assert g.text == "car" and p.text == "car 0.84"
            # GT text rises from above the roof, the prediction's hangs below the floor: a box height apart.
            assert g.position[2] - p.position[2] >= gt.lwh[0, 2] and g.anchor.startswith("bottom") and p.anchor.startswith("top")
            assert p.position[2] < b.position[2] < g.position[2]
            np.testing.assert_allclose(g.position[:2], p.position[:2])
    finally:
        server.scene.reset()


def test_ablation_fills_every_variant_and_a_row_switches_the_viewer(session, ctx):
    sc = ctx.source.scenes[session.state.scene_index]
    session.on_ablation_live(True)
    assert session.ablation.wait(WAIT_S * 2)
    st = session.ablation.status()
    assert st.scene == sc.name and not st.running and st.frames_done == st.frames_total == len(sc.sample_tokens) * 11
    assert [r.settings for r in st.rows] == list(ABLATION_SETTINGS) and len(ABLATION_SETTINGS) == 11
    assert all(r.state == RowState.DONE and r.metrics is not None and r.metrics.num_samples == len(sc.sample_tokens)
               for r in st.rows)
    assert [b for b, _ in st.rows[0].metrics.distance_map] == ["0-20m", "20-30m", "30-50m"]
    # The shared scene-metrics cache holds them: the panel's button for any of them is instant.
    for s in ABLATION_SETTINGS:
        assert ctx.scene_metrics.get(sc.name, s).done()
    # The tab's current frame is cached under every setting: a toggle now is a cache hit.
    for s in ABLATION_SETTINGS:
        assert ctx.worker.cached(InferenceKey.of(session.current_token(), s)) is not None
    runs = ctx.worker.runs
    session.panels.model.radar.value = False
    assert session.controller.shown(Slot.A) is not None and ctx.worker.runs == runs
    # The panel: a row per setting, the chart, a full progress bar.
    session._on_ablation_change()
    md = session.panels.ablation.table.content
    # Two narrow tables (ours beside the paper's, then by distance band): a header and 11 rows each.
    assert md.count("\n| ") == 2 * (1 + 11) and "| lo | " in md and "| full_cc −r† | " in md
    assert "| setting | mAP | NDS | paper mAP | paper NDS |" in md and "| setting | mAP present | 0-20m |" in md
    assert "counts as AP 0" in md and "TransHead" in md and "no radar dropout" in md
    assert session.panels.ablation.progress.value == pytest.approx(100.0)
    assert session.panels.ablation.chart.visible and session.panels.ablation.chart.image.shape[2] == 3
    # "Show this variant": the viewer switches to the row's setting, widgets included.
    session.on_ablation_show(row_label(ModelSettings(False, FusionMode.MIDDLE, GateMode.CHANNEL_CONSTANT)))
    assert session.state.model == ModelSettings(False, FusionMode.MIDDLE, GateMode.CHANNEL_CONSTANT)
    assert session.controller.settings(Slot.A) == session.state.model
    m = session.panels.model
    assert (m.radar.value, m.fusion.value, m.gate.value) == (False, "middle", "channel_constant")
    assert session.controller.wait_for_predictions(WAIT_S)
    assert session.controller.shown(Slot.A).model_name.startswith("tiny/middle_cc")
    # Unticked: the finished rows stay (cached), the table says live updating is off; ticked again, nothing reruns.
    session.on_ablation_live(False)
    st = session.ablation.status()
    assert st.paused and not st.running and all(r.metrics is not None for r in st.rows)
    md = ablation_markdown(st)
    assert "live updating off, 11 of 11 rows kept" in md and md.count("\n| ") == 2 * (1 + 11)
    runs = ctx.worker.runs
    session.on_ablation_live(True)
    assert session.ablation.wait(WAIT_S) and ctx.worker.runs == runs and not session.ablation.status().paused


def test_ablation_follows_the_scene_and_yields_to_toggles(ctx):
    calls = []
    runner = AblationRunner(ctx.worker, SceneMetricsCache(), ctx.source.frame, lambda: calls.append(1))
    try:
        a, b = ctx.source.scenes[0], ctx.source.scenes[1]
        early = ModelSettings(True, FusionMode.EARLY).canonical()
        runner.start(a.name, a.sample_tokens, early, a.sample_tokens[0])
        rows = {r.settings: r.state for r in runner.status().rows}
        assert rows[early] in (RowState.RUNNING, RowState.DONE), "the tab's own setting is evaluated first"
        assert sum(s != RowState.QUEUED for s in rows.values()) == 1, "one setting at a time"
        old = runner._owner
        runner.start(b.name, b.sample_tokens)  # the user moved on: scene a's queued work is cancelled
        assert ctx.worker.queued_background(old) == 0
        assert runner.wait(WAIT_S * 2)
        st = runner.status()
        assert st.scene == b.name and all(r.state == RowState.DONE for r in st.rows) and calls
    finally:
        runner.stop()


def test_paper_numbers_come_from_the_paper_tables():
    full = paper_numbers(ModelSettings(True, FusionMode.FULL, GateMode.CHANNEL_SPECIFIC))
    assert full.table == "VII" and full.mean_ap == pytest.approx(TABLE_VII.row("LiRaFusion").values["mAP"] / 100)
    cc = paper_numbers(ModelSettings(True, FusionMode.MIDDLE, GateMode.CHANNEL_CONSTANT))
    assert cc.nds == pytest.approx(TABLE_VIII.row("LiRaFusion-middle (channel-constant)").values["NDS"] / 100)
    assert paper_numbers(ModelSettings(True, FusionMode.LO)).method == "FUTR3D-LO"
    assert paper_numbers(ModelSettings(False, FusionMode.FULL)) is None  # the paper has no radar-off runs
    assert paper_numbers(ModelSettings(True, FusionMode.FULL, GateMode.CHANNEL_CONSTANT)) is None
    trans = paper_numbers(ModelSettings(True, FusionMode.FULL, head=HeadKind.TRANS))  # the paper's own head
    assert trans.table == "VII" and trans.method == "LiRaFusion"
    cp7 = paper_numbers(ModelSettings(True, FusionMode.LO, seven_classes=True))
    assert cp7.table == "II" and cp7.nds == pytest.approx(TABLE_II.row("CenterPoint-7").values["NDS"] / 100)
    assert paper_numbers(ModelSettings(True, FusionMode.QUERY, head=HeadKind.TRANS)) is None  # not quoted
    empty = AblationStatus("s", (), 0, 0, True)
    assert ablation_chart(empty).shape[1:] == (560, 3) and "scene s" in ablation_markdown(empty)


def test_the_chart_scales_to_the_data_and_gives_the_paper_its_own_axis():
    from app.ablation import AblationRow, RowState, nice_max
    from app.metrics_panel import SceneMetrics

    assert [nice_max(v) for v in (0.13, 0.2, 0.667, 0.03, 0.0)] == [0.2, 0.2, 1.0, 0.05, 1.0]
    full = ModelSettings(True, FusionMode.FULL, GateMode.CHANNEL_SPECIFIC).canonical()
    m = SceneMetrics(0.05, 0.10, 3, "")
    st = AblationStatus("s", (AblationRow(full, RowState.DONE, m, None, paper_numbers(full), 3),), 3, 3, False)
    img = ablation_chart(st).astype(int)[30:]  # below the legend
    blue = (np.abs(img - np.array([0, 114, 178])).sum(axis=2) < 30).any(axis=0).nonzero()[0]
    # Two blue (mAP) bars: ours on an axis ending at 0.2 (0.05 a quarter of it), the paper's on 0..1.
    runs = np.split(blue, np.flatnonzero(np.diff(blue) > 1) + 1)
    assert len(runs) == 2
    ours, paper = (len(r) for r in runs)
    assert ours > 0.2 * paper  # 0.05 on a 0..1 axis would be a twelfth of the paper's 0.601 bar
