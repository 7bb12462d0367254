"""The TransHead's two LiDAR cross-attentions (`CrossAttention`: the paper's reference-point read, Deformable
DETR's multi-scale deformable attention) side by side on a preset: training speed, then a short overfit.

    .venv/bin/python benchmarks/bench_trans_attention.py [--preset lite|tiny|nuscenes] [--threads 1]
        [--repeats 7] [--batch-size 4] [--boxes 30] [--overfit-preset lite] [--overfit-frames 2]
        [--overfit-steps 100] [--overfit-threads 2] [--seed 0]

Speed: the FPN + TransHead of `preset(..., head="trans")` (full fusion) on random maps of the preset's fused
BEV shapes, `--batch-size` frames of `--boxes` random boxes each: forward, loss and backward, timed per
kind; the kinds take turns repeat by repeat, so a busy spell on a shared machine slows both alike. Min and
median of `--repeats` after one warm-up. Everything else about the two heads is the preset's.

Overfit: the whole detector of `--overfit-preset` (full fusion, TransHead) on `--overfit-frames` keyframes
of one simulated `demo` scene (generated into a temporary folder), all of them one batch at every step,
as tests/test_model_overfit.py trains (AdamW without weight decay, lr 1e-3, BN momentum 0.1, grad-norm
clip 35), the same seed and frames for both kinds: the loss every 10 steps, and at the end how many
ground-truth boxes have a same-class detection within 1 m scoring over 0.3. A benchmark: it prints
numbers and asserts nothing.
"""

from __future__ import annotations

import argparse
import dataclasses
import logging
import statistics
import sys
import time
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from lirafusion.classes import CLASSES  # noqa: E402
from lirafusion.config import CrossAttention, DetectorConfig, FusionMode, HeadKind, preset  # noqa: E402
from lirafusion.model.detector import build_detector  # noqa: E402
from lirafusion.model.inputs import GtBoxes, frames_to_batch  # noqa: E402

log = logging.getLogger("bench_trans_attention")
OVERFIT_LR = 1e-3  # tests/test_trans_head.py's TransHead overfit
OVERFIT_BN_MOMENTUM = 0.1
CLIP = 35.0
MATCH_M, MATCH_SCORE = 1.0, 0.3


def with_attention(cfg: DetectorConfig, kind: CrossAttention) -> DetectorConfig:
    """The preset's TransHead with cross-attention `kind`: the deformable one keeps the preset's points
    (Deformable DETR's 4 where the preset reads 1), the reference-point one reads 1."""
    t = cfg.trans_head
    assert t is not None
    points = 1 if kind is CrossAttention.REFERENCE_POINT else (t.num_points if t.num_points > 1 else 4)
    return cfg.replace(trans_head=dataclasses.replace(t, cross_attention=kind, num_points=points))


def neck_inputs(cfg: DetectorConfig, batch: int, gen: torch.Generator) -> list[torch.Tensor]:
    """Random maps of the fused backbone's two scales for this config (channels and sizes as built)."""
    model = build_detector(cfg)
    h, w = model.sparse_encoder.out_spatial_shape[1:]
    maps = []
    for c, s in zip(model.neck.in_channels, cfg.lidar.backbone_strides):
        h, w = (h + s - 1) // s, (w + s - 1) // s  # 3x3 conv, padding 1 (detector._scale_sizes)
        maps.append(torch.randn(batch, c, h, w, generator=gen))
    return maps


def random_gt(cfg: DetectorConfig, frames: int, boxes: int, gen: torch.Generator) -> list[GtBoxes]:
    x0, y0, _, x1, y1, _ = cfg.input.point_range
    out = []
    for _ in range(frames):
        u = torch.rand(boxes, 9, generator=gen)
        b = torch.stack([x0 + 0.05 * (x1 - x0) + u[:, 0] * 0.9 * (x1 - x0), y0 + 0.05 * (y1 - y0) + u[:, 1] * 0.9 * (y1 - y0),
                         -1 + u[:, 2], 1 + 4 * u[:, 3], 0.6 + 1.6 * u[:, 4], 1 + u[:, 5], (u[:, 6] - 0.5) * 6.28,
                         (u[:, 7] - 0.5) * 10, (u[:, 8] - 0.5) * 10], 1)
        out.append(GtBoxes(b, torch.randint(0, len(CLASSES), (boxes,), generator=gen)))
    return out


def speed(args: argparse.Namespace) -> None:
    gen = torch.Generator().manual_seed(0)
    base = preset(args.preset, fusion=FusionMode.FULL, head=HeadKind.TRANS)
    maps = neck_inputs(base, args.batch_size, gen)
    gt = random_gt(base, args.batch_size, args.boxes, gen)
    parts = {}
    for kind in CrossAttention:
        torch.manual_seed(0)
        model = build_detector(with_attention(base, kind)).train()
        parts[kind] = (model.neck, model.head)
        t = model.head.config
        params = sum(p.numel() for m in parts[kind] for p in m.parameters())
        print(f"{kind.value}: {t.fpn_channels} ch, {t.num_queries} queries x {t.decoder_layers} layers, {t.num_heads} heads, "
              f"{t.num_points} point(s); FPN + head {params / 1e6:.3f} M parameters")
    print(f"maps {[tuple(m.shape) for m in maps]}, {args.boxes} boxes a frame, {torch.get_num_threads()} thread(s)")
    times: dict[CrossAttention, list[float]] = {k: [] for k in CrossAttention}
    for rep in range(args.repeats + 1):
        for kind, (neck, head) in parts.items():
            neck.zero_grad(set_to_none=True)
            head.zero_grad(set_to_none=True)
            t0 = time.perf_counter()
            loss = head.loss(head(neck(maps)), gt)["total"]
            loss.backward()
            dt = time.perf_counter() - t0
            if rep:  # the first is the warm-up
                times[kind].append(dt)
    for kind, ts in times.items():
        print(f"speed {args.preset} {kind.value:16s} FPN + head forward + loss + backward: min {min(ts) * 1e3:7.1f} ms, "
              f"median {statistics.median(ts) * 1e3:7.1f} ms over {len(ts)}")


def demo_frames(cfg: DetectorConfig, count: int, tmp: Path):
    """`count` keyframes of one demo scene, simulated long enough for them (2 keyframes a second)."""
    from lirafusion.data.nuscenes_frames import NuScenesFrames
    from lirafusion.sim.datasets import generate, preset_config, with_duration

    seconds = 1.0 + 0.5 * count  # the first keyframes lack the preset's sweeps: skip them
    sim = with_duration(preset_config("demo", n_scenes=1), seconds)
    root = generate(sim, tmp / "data", seed=0, progress=False)
    loader = NuScenesFrames.for_inputs(root, sim.version, cfg.input)
    tokens = loader.sample_tokens()
    return [loader.frame(t) for t in tokens[-count:]]


def overfit(args: argparse.Namespace) -> None:
    import tempfile

    torch.set_num_threads(args.overfit_threads)
    base = preset(args.overfit_preset, fusion=FusionMode.FULL, head=HeadKind.TRANS)
    with tempfile.TemporaryDirectory() as tmp:
        frames = demo_frames(base, args.overfit_frames, Path(tmp))
    batch = frames_to_batch(frames, base.input, with_targets=True)
    assert batch.gt is not None
    n_boxes = sum(len(g.labels) for g in batch.gt)
    print(f"overfit {args.overfit_preset}: {len(frames)} frames, {n_boxes} boxes, one batch, {args.overfit_steps} steps, "
          f"lr {OVERFIT_LR}, {torch.get_num_threads()} thread(s)")
    for kind in CrossAttention:
        torch.manual_seed(args.seed)
        model = build_detector(with_attention(base, kind))
        for m in model.modules():
            if isinstance(m, torch.nn.modules.batchnorm._BatchNorm):
                m.momentum = OVERFIT_BN_MOMENTUM
        opt = torch.optim.AdamW(model.parameters(), lr=OVERFIT_LR, weight_decay=0.0)
        curve = []
        t0 = time.perf_counter()
        for step in range(1, args.overfit_steps + 1):
            model.train()
            loss = model(batch)["total"]
            opt.zero_grad()
            loss.backward()
            torch.nn.utils.clip_grad_norm_(model.parameters(), CLIP)
            opt.step()
            curve.append(float(loss.detach()))
            if step % 10 == 0:
                log.info("%s step %d loss %.3f", kind.value, step, curve[-1])
        per_step = (time.perf_counter() - t0) / args.overfit_steps
        model.eval()
        with torch.no_grad():
            dets = model.detect(batch)
        found = 0
        for frame_dets, gt in zip(dets, batch.gt):
            boxes, labels, d_boxes = gt.boxes.numpy(), gt.labels.numpy(), frame_dets.boxes
            for box, label in zip(boxes, labels):
                d = np.linalg.norm(d_boxes.center[:, :2] - box[:2], axis=1)
                ok = (d_boxes.labels == label) & (d <= MATCH_M) & (d_boxes.scores > MATCH_SCORE)
                found += bool(ok.any())
        marks = ", ".join(f"{i}: {curve[i - 1]:.2f}" for i in [1, *range(10, args.overfit_steps + 1, 10)])
        print(f"overfit {args.overfit_preset} {kind.value:16s} loss at step {marks}; min {min(curve):.2f}; "
              f"{per_step:.2f} s a step; {found}/{n_boxes} boxes found (same class within {MATCH_M} m, "
              f"score > {MATCH_SCORE})")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--preset", choices=["lite", "tiny", "nuscenes"], default="lite")
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--repeats", type=int, default=7)
    ap.add_argument("--batch-size", type=int, default=4)
    ap.add_argument("--boxes", type=int, default=30)
    ap.add_argument("--overfit-steps", type=int, default=100, help="0: no overfit")
    ap.add_argument("--overfit-preset", choices=["lite", "tiny"], default="lite")
    ap.add_argument("--overfit-frames", type=int, default=2)
    ap.add_argument("--overfit-threads", type=int, default=2)
    ap.add_argument("--seed", type=int, default=0, help="the overfit's initial weights (the same for both kinds)")
    ap.add_argument("--no-speed", action="store_true")
    args = ap.parse_args()
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s %(message)s")
    torch.set_num_threads(args.threads)
    if not args.no_speed:
        speed(args)
    if args.overfit_steps:
        overfit(args)


if __name__ == "__main__":
    main()
