"""Each model of the app reads frames assembled with its own sweep counts: a `--checkpoint` of one input
config must not starve the zoo models of another (issue 12)."""

from __future__ import annotations

import dataclasses

import pytest
from drive_factory import write_tiny_dataset

from app.context import AppContext
from app.frame_source import open_dataset
from app.inference import InferenceKey
from app.models import ModelRunner
from app.prediction import ModelSettings
from lirafusion.config import FusionMode, GateMode, preset
from lirafusion.data.nuscenes_frames import NuScenesFrames
from lirafusion.model.checkpoint import save_checkpoint
from lirafusion.model.detector import build_detector

WAIT_S = 120

USER = ModelSettings(True, FusionMode.LO)  # backed by --checkpoint: tiny, 1 LiDAR / 1 radar sweep
ZOO = ModelSettings(True, FusionMode.FULL, GateMode.CHANNEL_SPECIFIC)  # backed by the zoo: 2 / 3 sweeps


@pytest.fixture(scope="module")
def setup(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("inputs")
    root, drive = write_tiny_dataset(tmp, n_scenes=1, n_keyframes=4)
    user_cfg = preset("tiny", fusion=FusionMode.LO)
    save_checkpoint(tmp / "user" / "model", build_detector(user_cfg), user_cfg)
    zoo_cfg = preset("tiny", fusion=FusionMode.FULL, gate=GateMode.CHANNEL_SPECIFIC)
    zoo_cfg = dataclasses.replace(zoo_cfg, input=dataclasses.replace(zoo_cfg.input, lidar_sweeps=2, radar_sweeps=3))
    save_checkpoint(tmp / "zoo" / "full_cs" / "model", build_detector(zoo_cfg), zoo_cfg)  # lirafusion/zoo.py's layout
    zoo = ModelRunner("tiny", checkpoint=tmp / "user" / "model", zoo_dir=tmp / "zoo")
    ctx = AppContext.create(open_dataset(root, drive.version, zoo.input_config), zoo)
    yield root, drive, ctx, user_cfg, zoo_cfg
    ctx.close()


def test_each_model_reads_its_own_sweeps(setup):
    root, drive, ctx, user_cfg, zoo_cfg = setup
    zoo, source = ctx.zoo, ctx.source
    assert zoo.spec(USER).checkpoint.parent.name == "user" and zoo.spec(ZOO).checkpoint.parent.name == "full_cs"
    assert zoo.input_for(ZOO) == zoo_cfg.input and zoo.input_for(USER) == user_cfg.input
    token = source.token(0, 3)  # late in the scene: earlier sweeps exist
    p_zoo = ctx.worker.compute(InferenceKey.of(token, ZOO), WAIT_S)
    p_user = ctx.worker.compute(InferenceKey.of(token, USER), WAIT_S)

    own = NuScenesFrames.for_inputs(root, drive.version, zoo_cfg.input).frame(token)
    single = NuScenesFrames.for_inputs(root, drive.version, user_cfg.input).frame(token)
    assert len(own.lidar) > len(single.lidar) and len(own.radar) > len(single.radar)
    want_zoo = zoo.predict(own, ZOO)
    assert (p_zoo.lidar_points_in, p_zoo.radar_points_in) == (want_zoo.lidar_points_in, want_zoo.radar_points_in)
    assert p_zoo.lidar_points_in > zoo.predict(single, ZOO).lidar_points_in, "the zoo model was fed a 1-sweep frame"
    want_user = zoo.predict(single, USER)
    assert (p_user.lidar_points_in, p_user.radar_points_in) == (want_user.lidar_points_in, want_user.radar_points_in)

    # The viewers draw the default (checkpoint's) frame; the zoo's config got one loader of its own.
    assert len(source.frame(token).lidar) == len(single.lidar)
    assert source.input_configs == [(2, 3)]
    assert source.cached(token, zoo_cfg.input)


def test_frame_text_says_what_the_model_read(setup):
    """The viewer draws the 1-sweep frame; its text says the zoo model read 2 LiDAR / 3 radar sweeps."""
    import viser

    from app.controller import Slot
    from app.viewer_session import ViewerSession

    ctx = setup[2]
    server = viser.ViserServer(host="127.0.0.1", port=0, verbose=False)
    try:
        s = ViewerSession(server, ctx)
        assert s.state.model == ZOO
        s.panels.frames.frame.value = 3  # late in the scene: every asked sweep exists
        assert s.controller.wait_for_predictions(WAIT_S)
        p = s.controller.shown(Slot.A)
        text = s.panels.frames.info.content
        assert "shown: " in text and "(1 sweep)" in text  # the drawn frame: the display config's one sweep
        want = (f"model input: 2 LiDAR sweeps ({p.lidar_points_in:,} pts), "
                f"3 radar sweeps ({p.radar_points_in:,} pts)")
        assert want in text and want in s.panels.metrics.frame.content
        s.panels.frames.frame.value = 0  # the scene's first keyframe has no earlier sweeps
        assert s.controller.wait_for_predictions(WAIT_S)
        assert "model input: 1 of 2 LiDAR sweeps" in s.panels.frames.info.content
        s.panels.model.radar.value = False
        assert s.controller.wait_for_predictions(WAIT_S)
        assert "radar off (0 pts)" in s.panels.frames.info.content
        s.close()
    finally:
        server.stop()
