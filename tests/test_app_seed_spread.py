"""The metrics panel's Seeds block: for the toggled variant, every committed training seed's scene mAP / NDS (the
same numbers as evaluating each checkpoint directly), their mean ± sample std and count, cached per (variant,
seed, scene, radar) so a toggle back is instant; one seed, an untrained variant and a corrupt seed file say so,
and the other seeds and the tab keep serving."""

from __future__ import annotations

import statistics
import time
from pathlib import Path

import numpy as np
import pytest
import torch
from app_fixtures import server  # noqa: F401 (a pytest fixture)
from drive_factory import write_tiny_dataset

from app.context import AppContext
from app.controller import Slot
from app.frame_source import open_dataset
from app.metrics_panel import SceneMetrics
from app.models import SEED_MODELS, ModelRunner
from app.prediction import ModelSettings
from app.seed_spread import SeedRow, SeedSpread, SeedState, seed_spread_markdown
from app.viewer_session import ViewerSession
from lirafusion.config import FusionMode, GateMode, HeadKind, preset
from lirafusion.eval.detection_metrics import evaluate
from lirafusion.model.checkpoint import load_checkpoint, save_checkpoint
from lirafusion.model.detector import build_detector
from lirafusion.model.inputs import frames_to_batch

WAIT_S = 120

FULL = ModelSettings(True, FusionMode.FULL, GateMode.CHANNEL_SPECIFIC)  # 3 seeds
EARLY = ModelSettings(True, FusionMode.EARLY)  # 3 seeds, seed 2's weights corrupt
MIDDLE_CC = ModelSettings(True, FusionMode.MIDDLE, GateMode.CHANNEL_CONSTANT)  # 1 seed
LO = ModelSettings(True, FusionMode.LO)  # 2 seeds, seed 1's JSON corrupt


def _save(zoo: Path, name: str, settings: ModelSettings, seed: int) -> Path:
    """A random-init tiny checkpoint in the zoo's layout (`lirafusion.zoo.checkpoint_dir`): seed 0 in the variant's
    folder, seed k in its `seed<k>/`."""
    cfg = preset("tiny", fusion=settings.fusion, gate=settings.gate)
    folder = zoo / name if seed == 0 else zoo / name / f"seed{seed}"
    with torch.random.fork_rng():
        torch.manual_seed(1000 + seed)
        save_checkpoint(folder / "model", build_detector(cfg), cfg)
    return folder / "model"


@pytest.fixture(scope="module")
def setup(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("seeds")
    root, drive = write_tiny_dataset(tmp, n_scenes=1, n_keyframes=3)
    zoo_dir = tmp / "zoo"
    stems = {"full_cs": [_save(zoo_dir, "full_cs", FULL, k) for k in range(3)],
             "early": [_save(zoo_dir, "early", EARLY, k) for k in range(3)],
             "middle_cc": [_save(zoo_dir, "middle_cc", MIDDLE_CC, 0)],
             "lo": [_save(zoo_dir, "lo", LO, k) for k in range(2)]}
    stems["early"][2].with_suffix(".safetensors").write_bytes(b"not a safetensors file")
    stems["lo"][1].with_suffix(".json").write_text("{ truncated")
    zoo = ModelRunner("tiny", zoo_dir=zoo_dir)  # no random init: every other variant is untrained
    ctx = AppContext.create(open_dataset(root, drive.version, zoo.input_config), zoo)
    yield root, drive, ctx, stems
    ctx.close()


@pytest.fixture
def session(setup, server):
    s = ViewerSession(server, setup[2])
    yield s
    s.close()
    server.gui.reset()
    server.scene.reset()


def direct(root, drive, stem: Path, tokens, radar: bool = True) -> tuple[float, float]:
    """(mAP, NDS) of a checkpoint over the frames, evaluated without the app."""
    model, cfg = load_checkpoint(stem)
    source = open_dataset(root, drive.version, cfg.input)
    frames = [source.frame(t) for t in tokens]
    with torch.inference_mode():
        preds = {f.sample_token: model.detect(frames_to_batch([f], cfg.input), radar_enabled=radar)[0].boxes
                 for f in frames}
    m = evaluate(frames, preds)
    return float(m.mean_ap), float(m.nd_score)


def settle(session) -> SeedSpread:
    """Wait for every seed, then for the (throttled) block to show the runner's final state."""
    assert session.seeds.wait(WAIT_S)
    st = session.seeds.status()
    want = seed_spread_markdown(st)
    for _ in range(200):
        if session.panels.metrics.seeds.content == want:
            return st
        time.sleep(0.05)
    raise AssertionError(f"the Seeds block never showed the final state:\n{session.panels.metrics.seeds.content}")


def test_three_seeds_match_evaluating_each_checkpoint_directly(setup, session):
    root, drive, ctx, stems = setup
    sc = ctx.source.scenes[0]
    assert session.state.model == FULL
    st = settle(session)
    assert [r.seed for r in st.rows] == [0, 1, 2] and all(r.state == SeedState.DONE for r in st.rows)
    assert [r.loaded for r in st.rows] == [True, False, False]
    want = [direct(root, drive, stem, sc.sample_tokens) for stem in stems["full_cs"]]
    got = [(r.metrics.mean_ap, r.metrics.nds) for r in st.rows]
    np.testing.assert_allclose(got, want, rtol=0, atol=1e-12)
    assert len({w for w in want}) == 3, "three different models (else the check is weak)"
    maps, ndss = [w[0] for w in want], [w[1] for w in want]
    assert st.mean_ap.mean == pytest.approx(statistics.fmean(maps)) and st.mean_ap.std == pytest.approx(statistics.stdev(maps))
    assert st.nds.mean == pytest.approx(statistics.fmean(ndss)) and st.nds.std == pytest.approx(statistics.stdev(ndss))
    assert st.mean_ap.n == st.nds.n == 3
    md = session.panels.metrics.seeds.content
    assert md.startswith(f"**Seeds** · full_cs, radar on · scene {sc.name} · 3 keyframes")
    for r, (m, n) in zip(st.rows, want):
        assert f"| {r.seed}{' (loaded)' if r.loaded else ''} | {m:.3f} | {n:.3f} |" in md
    assert (f"**3 seeds**: mAP {statistics.fmean(maps):.3f} ± {statistics.stdev(maps):.3f}, "
            f"NDS {statistics.fmean(ndss):.3f} ± {statistics.stdev(ndss):.3f} (mean ± sample std)") in md
    # Seed 0 is the loaded model: its entry is the panel's own scene mAP/NDS, which the scene line now shows.
    own = ctx.scene_metrics.get(sc.name, FULL)
    assert own.done() and own.result() is st.rows[0].metrics
    assert f"mAP **{want[0][0]:.3f}**" in session.panels.metrics.scene.content
    # The other seeds' models were loaded lazily and only the last few are held.
    assert ctx.zoo.seed_loads >= 2 and ctx.zoo.seed_models_held <= SEED_MODELS
    # The tab kept serving its own detections all along.
    assert session.controller.wait_for_predictions(WAIT_S)
    assert session.controller.shown(Slot.A).model_name == "tiny/full_cs (full_cs)"


def test_results_are_cached_per_radar_setting_and_a_toggle_back_is_instant(setup, session):
    root, drive, ctx, stems = setup
    sc = ctx.source.scenes[0]
    on = settle(session)
    session.panels.model.radar.value = False  # radar off: other numbers, evaluated anew
    off = settle(session)
    assert off.settings == ModelSettings(False, FusionMode.FULL) and "radar OFF" in session.panels.metrics.seeds.content
    np.testing.assert_allclose([(r.metrics.mean_ap, r.metrics.nds) for r in off.rows],
                               [direct(root, drive, s, sc.sample_tokens, radar=False) for s in stems["full_cs"]],
                               rtol=0, atol=1e-12)
    runs = ctx.worker.runs
    session.panels.model.radar.value = True  # back: every seed's result is there at once, no model runs
    st = session.seeds.status()
    assert not st.computing and [r.metrics for r in st.rows] == [r.metrics for r in on.rows]
    assert "computing" not in session.panels.metrics.seeds.content and "**3 seeds**" in session.panels.metrics.seeds.content
    assert ctx.worker.runs == runs


def test_one_seed_says_its_spread_is_unknown_and_computes_nothing(setup, session):
    ctx = setup[2]
    settle(session)
    assert session.controller.wait_for_predictions(WAIT_S)
    runs = ctx.worker.runs
    session.panels.model.fusion.value = "middle"
    session.panels.model.gate.value = "channel_constant"
    assert session.state.model == MIDDLE_CC
    st = settle(session)
    assert len(st.rows) == 1 and st.rows[0].loaded and st.rows[0].state == SeedState.ALONE and not st.computing
    md = session.panels.metrics.seeds.content
    assert "1 seed: spread unknown" in md and "python main.py queue" in md
    # No background scene evaluation for a lone seed (the scene line's button still computes its metrics).
    assert ctx.worker.queued_background() == 0 and ctx.worker.runs - runs <= 1


def test_an_untrained_variant_says_so_and_computes_nothing(setup, session):
    ctx = setup[2]
    settle(session)
    session.panels.model.head.value = "trans"  # trans_full_cs: no folder in this zoo
    assert session.state.model.head is HeadKind.TRANS
    st = session.seeds.status()
    assert st.rows == () and not st.computing
    md = session.panels.metrics.seeds.content
    assert "variant `trans_full_cs` is not trained" in md and "trans_full_cs" in md and "no seeds" in md
    # Nothing queued for it, and no scene evaluation of it (the previous setting's prefetch may still run).
    scene = ctx.source.scenes[session.state.scene_index].name
    assert ctx.worker.queued_background() == 0 and ctx.scene_metrics.get(scene, session.state.model) is None


def test_a_corrupt_seed_file_is_named_and_the_other_seeds_still_show(setup, session):
    root, drive, ctx, stems = setup
    tokens = ctx.source.scenes[0].sample_tokens
    session.panels.model.fusion.value = "early"
    st = settle(session)
    assert [r.state for r in st.rows] == [SeedState.DONE, SeedState.DONE, SeedState.FAILED]
    bad = stems["early"][2].with_suffix(".safetensors")
    assert str(bad) in st.rows[2].error and "safetensors" in st.rows[2].error
    want = [direct(root, drive, s, tokens) for s in stems["early"][:2]]
    np.testing.assert_allclose([(r.metrics.mean_ap, r.metrics.nds) for r in st.rows[:2]], want, rtol=0, atol=1e-12)
    md = session.panels.metrics.seeds.content
    assert "| 2 | failed | – |" in md and f"⚠ seed 2 failed: DataFileError: {bad}" in md
    maps = [w[0] for w in want]
    assert f"**2 of 3 seeds (seed 2 failed)**: mAP {statistics.fmean(maps):.3f} ± {statistics.stdev(maps):.3f}" in md
    # The tab goes on: its own (seed 0) detections, no error in the status line.
    assert session.controller.wait_for_predictions(WAIT_S) and "failed" not in session.status.content
    # A seed whose JSON half is unreadable never runs: its row names the file.
    session.panels.model.fusion.value = "lo"
    st = settle(session)
    assert [r.state for r in st.rows] == [SeedState.ALONE, SeedState.FAILED]
    assert str(stems["lo"][1].with_suffix(".json")) in st.rows[1].error
    assert session.panels.metrics.seeds.content.endswith("0 of 2 seeds evaluated: spread unknown")


def test_the_block_shows_progress_and_the_spread_of_what_is_in():
    m = [SceneMetrics(0.2, 0.3, 3, ""), SceneMetrics(0.4, 0.5, 3, "")]
    rows = (SeedRow(0, Path("z/full_cs"), True, SeedState.DONE, m[0], frames_done=3),
            SeedRow(1, Path("z/full_cs/seed1"), False, SeedState.DONE, m[1], frames_done=3),
            SeedRow(2, Path("z/full_cs/seed2"), False, SeedState.RUNNING, frames_done=2))
    zoo = ModelRunner("tiny", zoo_dir=Path("no-zoo"))
    st = SeedSpread("scene-0061", FULL, zoo.describe(FULL), rows, 3)
    md = seed_spread_markdown(st)
    assert "| 2 | computing 2/3 … |  |" in md and "once every seed is evaluated (2/3 so far)" in md
    done = SeedSpread("scene-0061", FULL, zoo.describe(FULL), rows[:2], 3)
    assert "**2 seeds**: mAP 0.300 ± 0.141, NDS 0.400 ± 0.141 (mean ± sample std)" in seed_spread_markdown(done)
    assert done.mean_ap.std == pytest.approx(np.std([0.2, 0.4], ddof=1))
    assert SeedSpread("scene-0061", FULL, zoo.describe(FULL), rows[:1], 3).mean_ap.std is None
