"""Is velocity learned? Predicted vs GT speed of matched moving objects, and an overfit check.

    python benchmarks/velocity_probe.py --checkpoint assets/zoo/full_cs [--class car] [--every 8 --frames 60]
    python benchmarks/velocity_probe.py --overfit [--fusion lo] [--steps 160]

`--checkpoint`: every `--every`-th bench val keyframe (up to `--frames`), predictions above score 0.3
matched greedily to GT of one class within 2 m (the nuScenes rule); prints, for GT moving faster than
1 m/s, the mean GT and predicted speed, the velocity error, the error a zero prediction would have, and
the cosine between GT and predicted velocity. A model that learned no velocity predicts ~0 m/s.

`--overfit`: a `lite` model trained on 4 fixed bench train keyframes (no augmentation, AdamW 1e-3),
printing every 20 steps the total loss and, at the moving objects' target cells, the mean target speed,
the mean predicted speed and the velocity error: whether the pipeline can fit velocity at all, and how
late it does next to the other box terms.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

MOVING_MPS = 1.0
MATCH_M = 2.0
MIN_SCORE = 0.3


def probe_checkpoint(args) -> None:
    from commands.args import resolve_dataset
    from lirafusion.data.nuscenes_frames import NuScenesFrames
    from lirafusion.eval.heading_errors import greedy_matches
    from lirafusion.eval.official import eval_split_for
    from lirafusion.model.checkpoint import load_checkpoint
    from lirafusion.model.checkpoint_files import checkpoint_stem
    from lirafusion.model.predict import predict

    model, config = load_checkpoint(checkpoint_stem(args.checkpoint))
    dataroot, version = resolve_dataset(None, None, "bench")
    frames = NuScenesFrames.for_inputs(dataroot, version, config.input)
    tokens = frames.sample_tokens(frames.split_scene_names(eval_split_for(version)))[:: args.every][: args.frames]
    val_frames, preds = predict(model, frames, tokens, config.input)
    gt_v, pred_v = [], []
    for f in val_frames:
        gt, p = f.gt.boxes, preds[f.sample_token]
        for g, pi in greedy_matches(gt, p, args.cls, MATCH_M, MIN_SCORE):
            if np.isfinite(gt.velocity[g, :2]).all():
                gt_v.append(gt.velocity[g, :2])
                pred_v.append(p.velocity[pi, :2])
    g, q = np.array(gt_v).reshape(-1, 2), np.array(pred_v).reshape(-1, 2)
    moving = np.linalg.norm(g, axis=1) > MOVING_MPS
    gm, qm = g[moving], q[moving]
    cos = (gm * qm).sum(1) / (np.linalg.norm(gm, axis=1) * np.linalg.norm(qm, axis=1) + 1e-9)
    print(f"{args.checkpoint}: {len(tokens)} val keyframes, {len(g)} matched {args.cls} ({int(moving.sum())} "
          f"moving > {MOVING_MPS:g} m/s)")
    print(f"  moving: GT speed {np.linalg.norm(gm, axis=1).mean():.2f} m/s, predicted {np.linalg.norm(qm, axis=1).mean():.2f} "
          f"m/s, error {np.linalg.norm(gm - qm, axis=1).mean():.2f} m/s (predicting 0: {np.linalg.norm(gm, axis=1).mean():.2f}), "
          f"cos(GT, pred) median {np.median(cos):.2f}")
    print(f"  still: predicted speed {np.linalg.norm(q[~moving], axis=1).mean():.2f} m/s")


def probe_overfit(args) -> None:
    import torch

    from commands.args import resolve_dataset
    from lirafusion.config import preset
    from lirafusion.data.nuscenes_frames import NuScenesFrames
    from lirafusion.model.center_head import CODE_SIZE, HEAD_OUTPUTS
    from lirafusion.model.detector import build_detector
    from lirafusion.model.inputs import frames_to_batch

    torch.manual_seed(0)
    cfg = preset("lite", args.fusion)
    dataroot, version = resolve_dataset(None, None, "bench")
    frames = NuScenesFrames.for_inputs(dataroot, version, cfg.input)
    tokens = frames.sample_tokens(frames.split_scene_names("train"))[5::97][:4]
    batch = frames_to_batch([frames.frame(t) for t in tokens], cfg.input, with_targets=True)
    model = build_detector(cfg).train()
    opt = torch.optim.AdamW(model.parameters(), lr=1e-3, weight_decay=0.01)
    head, seen = model.head, {}
    loss_of = head.loss

    def keep_preds(preds, gt):  # the head's outputs of this step, to read the velocity maps
        seen["preds"] = preds
        return loss_of(preds, gt)

    head.loss = keep_preds
    for step in range(1, args.steps + 1):
        losses = model(batch)
        opt.zero_grad()
        losses["total"].backward()
        torch.nn.utils.clip_grad_norm_(model.parameters(), 35.0)
        opt.step()
        if step % 20:
            continue
        preds = seen["preds"]
        bsz, _, h, w = preds[0]["heatmap"].shape
        nt = len(preds)
        tg = head.stacked_targets(batch.gt, h, w, torch.device("cpu"))
        code = torch.cat([p[k] for p in preds for k in HEAD_OUTPUTS], 1).detach().float()
        code = code.permute(0, 2, 3, 1).reshape(bsz, h * w, nt, CODE_SIZE)
        at = code[torch.arange(bsz)[:, None, None], tg.index, torch.arange(nt)[None, :, None]]
        known = tg.weight[..., 8] > 0
        target, pred = tg.box[..., 8:10][known], at[..., 8:10][known]
        mv = target.norm(dim=1) > MOVING_MPS
        print(f"step {step}: total loss {losses['total'].item():.2f}; {int(mv.sum())} moving objects: target speed "
              f"{target[mv].norm(dim=1).mean():.2f} m/s, predicted {pred[mv].norm(dim=1).mean():.2f}, "
              f"error {(target[mv] - pred[mv]).norm(dim=1).mean():.2f}", flush=True)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--checkpoint", type=Path)
    ap.add_argument("--class", dest="cls", default="car")
    ap.add_argument("--every", type=int, default=8)
    ap.add_argument("--frames", type=int, default=60)
    ap.add_argument("--overfit", action="store_true")
    ap.add_argument("--fusion", default="lo")
    ap.add_argument("--steps", type=int, default=160)
    ap.add_argument("--threads", type=int, default=1)
    args = ap.parse_args(argv)
    if (args.checkpoint is None) == (not args.overfit):
        ap.error("give --checkpoint or --overfit")
    import torch

    torch.set_num_threads(args.threads)
    probe_overfit(args) if args.overfit else probe_checkpoint(args)
    return 0


if __name__ == "__main__":
    sys.exit(main())
