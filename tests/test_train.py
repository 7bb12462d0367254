"""Training on `tiny`: the loss falls, runs resume, and DDP (2 gloo processes) gives single-process gradients."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest
import torch
import torch.multiprocessing as mp
from drive_factory import write_tiny_dataset

from lirafusion.config import preset
from lirafusion.data.nuscenes_frames import NuScenesFrames
from lirafusion.model.detector import build_detector
from lirafusion.model.inputs import frames_to_batch
from lirafusion.train import GT_CACHE_DIRNAME, TrainConfig, load_state, train

pytestmark = pytest.mark.usefixtures("one_thread")

MINI = dict(train_split="mini_train", val_split="mini_val")


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    # scene-0061 is in mini_train, scene-0103 in mini_val.
    root, drive = write_tiny_dataset(tmp_path_factory.mktemp("train"), n_scenes=2, n_keyframes=4,
                                     scene_names=["scene-0061", "scene-0103"])
    return root, drive.version


def _losses(run_dir: Path) -> list[float]:
    out = []
    for line in (run_dir / "train.log").read_text().splitlines():
        if " step " in line and "total=" in line:
            out.append(float(line.split("total=")[1].split()[0]))
    return out


def test_tiny_training_loss_falls_and_checkpoint_is_written(dataset, tmp_path):
    root, version = dataset
    cfg = TrainConfig(epochs=12, batch_size=2, lr=3e-3, workers=0, gt_paste=False, augment=False, val_every=100,
                      **MINI)
    final = train(cfg, preset("tiny", "full"), root, version, tmp_path / "run")
    losses = _losses(tmp_path / "run")
    assert len(losses) == 24 and all(math.isfinite(x) for x in losses)
    assert sum(losses[-5:]) / 5 < 0.5 * sum(losses[:5]) / 5, losses
    assert final.epoch == 12 and 0 <= final.nd_score <= 1 and final.threads == 1
    assert {"mAP", "NDS", "metrics"} <= set(final.to_json())
    assert (tmp_path / "run" / "model.safetensors").exists() and (tmp_path / "run" / "model.json").exists()
    hist = json.loads((tmp_path / "run" / "metrics.json").read_text())
    assert [h["epoch"] for h in hist] == [12]  # validated once, at the end


def test_resume_continues_where_it_stopped(dataset, tmp_path):
    root, version = dataset
    det = preset("tiny", "lo")
    cfg = TrainConfig(epochs=2, batch_size=2, workers=0, gt_paste=False, augment=False, val_every=100, **MINI)
    train(cfg, det, root, version, tmp_path / "run")
    s1 = load_state(tmp_path / "run" / "state.pt")
    assert s1["epoch"] == 2 and s1["step"] == 4
    cfg.epochs = 3
    train(cfg, det, root, version, tmp_path / "run")  # resumes: only the third epoch runs
    s2 = load_state(tmp_path / "run" / "state.pt")
    assert s2["epoch"] == 3 and s2["step"] == 6
    assert len(_losses(tmp_path / "run")) == 6


def _freeze_bn(model: torch.nn.Module) -> None:
    # BatchNorm statistics are per process under DDP (no SyncBN on CPU); freeze them so that the
    # comparison isolates DDP's gradient averaging.
    for m in model.modules():
        if isinstance(m, torch.nn.modules.batchnorm._BatchNorm):
            m.eval()


def _grads(model) -> dict[str, torch.Tensor]:
    return {n: p.grad.detach().clone() for n, p in model.named_parameters() if p.grad is not None}


def _ddp_worker(rank: int, world: int, init_file: str, root: str, version: str, out: str) -> None:
    import torch.distributed as dist

    torch.set_num_threads(1)
    dist.init_process_group("gloo", init_method=f"file://{init_file}", rank=rank, world_size=world)
    cfg = preset("tiny", "full")
    torch.manual_seed(0)
    model = build_detector(cfg)
    model.train()
    _freeze_bn(model)
    ddp = torch.nn.parallel.DistributedDataParallel(model)
    frames = NuScenesFrames.for_inputs(root, version, cfg.input)
    tokens = frames.sample_tokens()[:4]
    mine = [frames.frame(t) for t in tokens[rank * 2 : rank * 2 + 2]]
    ddp(frames_to_batch(mine, cfg.input, with_targets=True))["total"].backward()
    if rank == 0:
        torch.save(_grads(model), out)
    dist.destroy_process_group()


def test_ddp_gradients_equal_single_process(dataset, tmp_path):
    root, version = dataset
    out = tmp_path / "grads.pt"
    mp.spawn(_ddp_worker, args=(2, str(tmp_path / "init"), str(root), version, str(out)), nprocs=2, join=True)
    ddp_grads = torch.load(out, weights_only=True)

    cfg = preset("tiny", "full")
    torch.manual_seed(0)
    model = build_detector(cfg)
    model.train()
    _freeze_bn(model)
    frames = NuScenesFrames.for_inputs(root, version, cfg.input)
    batch = [frames.frame(t) for t in frames.sample_tokens()[:4]]
    model(frames_to_batch(batch, cfg.input, with_targets=True))["total"].backward()
    single = _grads(model)
    assert set(single) == set(ddp_grads) and len(single) > 20
    for name, g in single.items():
        rel = ((ddp_grads[name] - g).abs().max() / g.abs().max().clamp(min=1e-12)).item()
        assert rel < 1e-4, f"{name}: DDP gradient differs from single-process by {rel:.2e} (relative to its max)"


def test_training_with_gt_paste_and_augmentation(dataset, tmp_path):
    root, version = dataset
    cfg = TrainConfig(epochs=3, batch_size=2, workers=1, gt_paste=True, augment=True, val_every=100, **MINI)
    train(cfg, preset("tiny", "full"), root, version, tmp_path / "run")
    losses = _losses(tmp_path / "run")
    assert len(losses) == 6 and all(math.isfinite(x) for x in losses)
    # The database is cached beside the dataset (docs/design.md §1), never beside --out.
    assert sorted(p.name for p in tmp_path.iterdir()) == ["run"]
    dbs = [p for p in (Path(root) / GT_CACHE_DIRNAME).iterdir() if p.is_dir()]  # beside them: their lock files
    assert len(dbs) == 1 and (dbs[0] / "gt_database.json").exists()
    # A second run reuses the cached database instead of rebuilding it.
    mtime = (dbs[0] / "gt_database.json").stat().st_mtime
    train(TrainConfig(epochs=1, batch_size=2, workers=0, val_every=100, **MINI), preset("tiny", "full"), root, version,
          tmp_path / "run2")
    assert (dbs[0] / "gt_database.json").stat().st_mtime == mtime


def test_train_command_line(dataset, tmp_path, capsys):
    from commands import main

    root, version = dataset
    args = ["train", "--preset", "tiny", "--fusion", "middle", "--gate", "channel_constant", "--dataroot", str(root),
            "--epochs", "1", "--batch-size", "2", "--workers", "0", "--no-gt-paste", "--no-augment",
            "--train-split", "mini_train", "--val-split", "mini_val", "--out", str(tmp_path / "run")]
    assert main(args) == 0
    meta = json.loads((tmp_path / "run" / "model.json").read_text())
    assert (meta["preset"], meta["fusion"], meta["gate"]) == ("tiny", "middle", "channel_constant")
    assert meta["extra"]["train"]["epochs"] == 1 and "NDS" in meta["extra"]["val"]
    for bad, why in ((["--epochs", "0"], "--epochs: must be a whole number in 1 .."), (["--lr", "-1"], "--lr: must be a number in (0"),
                     (["--workers", "x"], "whole number"), (["--seed", "9" * 26], "--seed: must be a whole number in 0 .."),
                     (["--beta1", "0.9", "1.5"], "--beta1: must be a number in [0"),
                     (["--radar-dropout", "2"], "--radar-dropout: must be a number in [0, 1]"),
                     (["--fusion", "late"], "invalid choice")):
        with pytest.raises(SystemExit):
            main(["train", "--out", str(tmp_path / "bad"), *bad])
        assert why in capsys.readouterr().err


def test_radar_dropout_removes_whole_frames_of_radar_and_nothing_else(dataset):
    from lirafusion.train import TrainFrames

    root, version = dataset
    frames = NuScenesFrames.for_inputs(root, version, preset("tiny", "full").input)
    tokens = frames.sample_tokens()
    plain = TrainFrames(frames, tokens, lambda epoch: None, seed=0)
    never, always = (TrainFrames(frames, tokens, lambda epoch: None, seed=0, radar_dropout=p) for p in (0.0, 1.0))
    half = TrainFrames(frames, tokens, lambda epoch: None, seed=0, radar_dropout=0.5)
    dropped = 0
    for i in range(len(tokens)):
        ref = plain[i]
        assert len(ref.radar) > 0
        assert np.array_equal(never[i].radar, ref.radar)
        assert len(always[i].radar) == 0 and np.array_equal(always[i].lidar, ref.lidar)
        h = half[i]
        assert len(h.radar) in (0, len(ref.radar))
        dropped += len(h.radar) == 0
        assert np.array_equal(half[i].radar, h.radar)  # deterministic per (seed, epoch, index)
    assert 0 < dropped < len(tokens)
    with pytest.raises(ValueError, match="probability"):
        TrainFrames(frames, tokens, lambda epoch: None, seed=0, radar_dropout=1.5)


def test_gt_paste_fade_is_the_papers_fraction_of_any_schedule():
    from lirafusion.data.augment import PAPER_GT_PASTE_FADE_FRACTION, gt_paste_epochs

    assert PAPER_GT_PASTE_FADE_FRACTION == 7 / 40
    assert gt_paste_epochs(40) == 33  # LiRaFusion's own schedule: paste off for the last 7 of 40
    assert gt_paste_epochs(20) == 16 and gt_paste_epochs(3) == 2 and gt_paste_epochs(1) == 1
    with pytest.raises(ValueError):
        gt_paste_epochs(0)


def test_training_frames_drop_invalid_boxes_and_shuffle_lidar_deterministically():
    from factories import make_frame

    from lirafusion.data.frame import Boxes
    from lirafusion.train import TrainFrames

    boxes = Boxes(np.array([[5.0, 0, 0], [-5.0, 3, 0], [0, -6, 0]]), np.tile([4.0, 2, 1.5], (3, 1)), np.zeros(3),
                  np.zeros((3, 2)), np.zeros(3, np.int64))
    frame = make_frame(boxes, points_per_box=50, n_ground=200, n_radar=6, num_lidar_pts=[50, 0, 0])
    frame.gt.num_radar_pts[:] = [0, 2, 0]  # box 1: radar only, still valid; box 2: no point at all

    class OneFrame:
        def frame(self, token):
            return frame

    ds = TrainFrames(OneFrame(), ["tok"], lambda epoch: None, seed=0)
    f = ds[0]
    # valid_flag: the box no LiDAR or radar point hits is not trained on.
    assert len(f.gt) == 2 and f.gt.tokens == [frame.gt.tokens[0], frame.gt.tokens[1]]
    # PointShuffle: the same LiDAR points in another order, the same every time; radar untouched.
    assert not np.array_equal(f.lidar, frame.lidar)
    assert np.array_equal(f.lidar[np.lexsort(f.lidar.T)], frame.lidar[np.lexsort(frame.lidar.T)])
    assert np.array_equal(ds[0].lidar, f.lidar) and np.array_equal(f.radar, frame.radar)


def test_a_step_run_resumed_with_a_new_decay_trains_its_next_step_at_the_new_lr(tmp_path):
    # The zoo's convergence study decided where the lr drops only after the fact (its curves: assets/convergence/).
    from lirafusion.config import LrSchedule, StepSchedule
    from lirafusion.train import optimisation, resume, save_state

    model = torch.nn.Linear(2, 1)
    open_ended = TrainConfig(epochs=4, lr=1e-3, schedule=LrSchedule.STEP, step=StepSchedule(0, 1.0 / 3.0, (1000,)))
    optimizer, scheduler = optimisation(model, open_ended, total_steps=8, steps_per_epoch=2)
    for _ in range(4):  # two epochs of two steps
        optimizer.step()
        scheduler.step()
    assert optimizer.param_groups[0]["lr"] == pytest.approx(1e-3)
    save_state(tmp_path / "state.pt", model, optimizer, 2, 4, scheduler, LrSchedule.STEP)
    decayed = TrainConfig(epochs=3, lr=1e-3, schedule=LrSchedule.STEP, step=StepSchedule(0, 1.0 / 3.0, (2,)))
    model2 = torch.nn.Linear(2, 1)
    optimizer2, scheduler2 = optimisation(model2, decayed, total_steps=6, steps_per_epoch=2)
    assert resume(tmp_path / "state.pt", model2, optimizer2, scheduler2, 6, LrSchedule.STEP) == (2, 4)
    assert optimizer2.param_groups[0]["lr"] == pytest.approx(1e-4)  # epoch 2's first step: decayed
    assert scheduler2.get_last_lr() == [pytest.approx(1e-4)]
