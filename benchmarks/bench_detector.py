"""Detector latency per stage and end to end, per preset, head, fusion variant (the paper's four and its
baselines paint / query) and arithmetic mode.

    .venv/bin/python benchmarks/bench_detector.py [--presets lite nuscenes] [--heads center trans]
        [--variants lo early middle full paint query] [--modes fp32 bf16 bf16_cl compile bf16_cl_compile]
        [--frames 20] [--threads 2] [--checkpoint CKPT]

The baselines beside LiDAR-only and LiRaFusion, both heads, fp32 and the bf16 fast mode, kept short (a
lite frame takes ~1-3 s here, a nuscenes one 10-20 s; each model runs 2 warm-up frames first):

    .venv/bin/python benchmarks/bench_detector.py --presets lite --variants lo full paint query \
        --modes fp32 bf16_cl --frames 4
    .venv/bin/python benchmarks/bench_detector.py --presets nuscenes --variants paint query \
        --modes fp32 bf16_cl --frames 2

`query` (FUTR3D-LR) exists with the TransHead only and is skipped for the CenterHead; `nuscenes_center`
has no TransHead setting.

Frames come from the simulator's `demo` dataset (generated on first use) with each preset's own
sweep counts; without the simulator, synthetic frames (ground plane + box surfaces, sweep-sized).
Each frame runs alone (batch 1) after warm-up; the script prints medians over `--frames` frames.
"End to end" is Frame -> Detections: batching, voxelization, every stage, decoding.

Accuracy of a mode is its dense-part output against fp32 on the same frames: the largest change
of any heatmap score (sigmoid) and the relative L2 change of the regression maps (TransHead: of
any last-layer class score, and of the box codes). A mode counts
as accurate when the score change stays under ACCURATE_SCORE_DELTA. Random weights are a weak
check (docs/design.md §5): pass `--checkpoint` to measure on trained weights.
"""

from __future__ import annotations

import argparse
import os
import statistics
import sys
import time
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from lirafusion.config import DetectorConfig, FusionMode, GateMode, HeadKind, Preset, preset  # noqa: E402
from lirafusion.data.frame import Frame, GroundTruth  # noqa: E402
from lirafusion.data.schema import LIDAR, RADAR  # noqa: E402
from lirafusion.model.center_head import HEAD_OUTPUTS  # noqa: E402
from lirafusion.model.detector import LiRaFusionDetector, build_detector  # noqa: E402
from lirafusion.model.inputs import frames_to_batch  # noqa: E402
from lirafusion.model.trans_head import TransPreds  # noqa: E402
from lirafusion.precision import Precision  # noqa: E402

# A score moved by less than this is far below the 0.1 decode threshold and NMS decisions.
ACCURATE_SCORE_DELTA = 0.01
WARMUP_FRAMES = 2
MODES = {
    # name: (precision, channels_last, compile)
    "fp32": (Precision.FP32, False, False),
    "fp32_cl": (Precision.FP32, True, False),
    "fp32_nchw": (Precision.FP32, False, False),  # the dense part on NCHW maps (the layout before channels-last maps)
    "bf16": (Precision.BF16, False, False),
    "bf16_cl": (Precision.BF16, True, False),
    "compile": (Precision.FP32, False, True),
    "bf16_cl_compile": (Precision.BF16, True, True),
}
# Modes that run the reference NCHW maps (LiRaFusionDetector.nchw_maps): the before of the channels-last maps.
NCHW_MODES = ("fp32_nchw",)
# Synthetic frames, when the simulator is unavailable: about one nuScenes sweep of LiDAR returns per
# LiDAR sweep (HDL-32E: ~34k points per sweep) and ~100 radar returns per radar sweep per sensor.
SYNTH_LIDAR_POINTS_PER_SWEEP = 34_000
SYNTH_RADAR_POINTS_PER_SWEEP = 5 * 100


def synthetic_frames(cfg: DetectorConfig, n: int, seed: int = 0) -> list[Frame]:
    rng = np.random.default_rng(seed)
    frames = []
    x0, y0, _, x1, y1, _ = cfg.input.point_range
    for i in range(n):
        n_lidar = SYNTH_LIDAR_POINTS_PER_SWEEP * cfg.input.lidar_sweeps
        n_ground, n_obj = n_lidar // 2, n_lidar - n_lidar // 2
        centres = np.stack([rng.uniform(x0 + 5, x1 - 5, 40), rng.uniform(y0 + 5, y1 - 5, 40)], 1)
        ground = np.stack([rng.uniform(x0, x1, n_ground), rng.uniform(y0, y1, n_ground), np.full(n_ground, -1.8)], 1)
        which = rng.integers(0, len(centres), n_obj)
        obj = np.concatenate([centres[which] + rng.uniform(-2, 2, (n_obj, 2)), rng.uniform(-1.8, 0, (n_obj, 1))], 1)
        lidar = np.zeros((n_lidar, len(LIDAR)), np.float32)
        lidar[:, :3] = np.concatenate([ground, obj])
        lidar[:, LIDAR.index("intensity")] = rng.uniform(0, 255, n_lidar)
        lidar[:, LIDAR.index("dt")] = rng.integers(0, cfg.input.lidar_sweeps, n_lidar) * 0.05
        n_radar = SYNTH_RADAR_POINTS_PER_SWEEP * cfg.input.radar_sweeps
        radar = np.zeros((n_radar, len(RADAR)), np.float32)
        radar[:, :2] = centres[rng.integers(0, len(centres), n_radar)] + rng.normal(0, 1, (n_radar, 2))
        radar[:, RADAR.index("z")] = 1.0
        radar[:, RADAR.index("rcs")] = rng.normal(5, 5, n_radar)
        frames.append(Frame(f"synthetic{i}", "synthetic", "", 0, False, lidar, radar, np.zeros(n_radar, np.int8),
                            GroundTruth.empty(), np.eye(4), np.eye(4), cfg.input.lidar_sweeps))
    return frames


def demo_frames(cfg: DetectorConfig, n: int) -> list[Frame] | None:
    try:
        from lirafusion.data.nuscenes_frames import NuScenesFrames
        from lirafusion.sim.datasets import ensure_dataset
    except ImportError:
        return None
    root, version = ensure_dataset("demo", progress=False)
    loader = NuScenesFrames.for_inputs(root, version, cfg.input)
    tokens = loader.sample_tokens()
    # Skip each scene's first frames (fewer sweeps exist there): take from the middle of the list.
    start = max(0, min(len(tokens) - n, len(tokens) // 4))
    return [loader.frame(t) for t in tokens[start:start + n]]


def _dense_outputs(model: LiRaFusionDetector, frame: Frame):
    """The head's raw outputs for one frame (for the accuracy comparison): CenterHead maps per task as
    (scores, regression) pairs, or the TransHead's last-layer (class scores, box codes)."""
    batch = frames_to_batch([frame], model.config.input)
    if not model.fusion_mode.uses_radar:
        batch = batch.without_radar()
    with torch.no_grad():
        vox = model.voxelize_lidar(model.lidar_points(batch))  # paint: the painted points
        bev = model.sparse_encoder(model.lidar_features(vox), vox.coords, 1)
        canvas = model.radar_canvas(model.voxelize_radar(batch.radar), 1, bev) if model.radar_stream is not None else None
        fmt = torch.contiguous_format if model.nchw_maps else torch.channels_last  # as the forward does
        bev = bev.contiguous(memory_format=fmt)
        canvas = None if canvas is None else canvas.contiguous(memory_format=fmt)
        with model._autocast():
            fn = model._dense_fn or model._dense
            preds, _ = fn(bev, canvas, model.head_radar(batch))
    if isinstance(preds, TransPreds):
        return [(preds.logits[-1].float().sigmoid(), preds.codes[-1].float())]
    return [(p["heatmap"].float().sigmoid(), torch.cat([p[k].float() for k in HEAD_OUTPUTS], 1)) for p in preds]


def accuracy(ref: list[list[tuple]], got: list[list[tuple]]) -> tuple[float, float]:
    """(largest score change, largest relative L2 change of the regression outputs) over frames and tasks."""
    score_delta, rel = 0.0, []
    for r_frame, g_frame in zip(ref, got):
        for (r_score, r_reg), (g_score, g_reg) in zip(r_frame, g_frame):
            score_delta = max(score_delta, float((r_score - g_score).abs().max()))
            rel.append(float((r_reg - g_reg).norm() / r_reg.norm().clamp(min=1e-12)))
    return score_delta, max(rel)


def time_models(models: dict[str, LiRaFusionDetector], frames: list[Frame]) -> dict[str, tuple[dict[str, float], float]]:
    """Per mode: (median ms per stage, median ms end to end). Modes take turns frame by frame, so a
    busy spell on a shared machine slows every mode alike instead of whichever ran during it."""
    stage: dict[str, dict[str, list[float]]] = {m: {} for m in models}
    e2e: dict[str, list[float]] = {m: [] for m in models}
    for i, f in enumerate(frames):
        for name, model in models.items():
            t0 = time.perf_counter()
            det = model.detect(frames_to_batch([f], model.config.input))[0]
            dt = (time.perf_counter() - t0) * 1e3
            if i < WARMUP_FRAMES:
                continue
            e2e[name].append(dt)
            for k, v in det.timings.to_dict().items():
                stage[name].setdefault(k, []).append(v)
    return {m: ({k: statistics.median(v) for k, v in stage[m].items()}, statistics.median(e2e[m])) for m in models}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--presets", nargs="+", default=["lite", "nuscenes"])
    ap.add_argument("--heads", nargs="+", default=[k.value for k in HeadKind], choices=[k.value for k in HeadKind])
    ap.add_argument("--variants", nargs="+", default=[m.value for m in FusionMode], choices=[m.value for m in FusionMode])
    ap.add_argument("--gate", default=GateMode.CHANNEL_SPECIFIC.value)
    ap.add_argument("--modes", nargs="+", default=["fp32", "bf16", "bf16_cl", "bf16_cl_compile"], choices=list(MODES))
    ap.add_argument("--frames", type=int, default=20, help="timed frames (after warm-up)")
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--synthetic", action="store_true", help="synthetic frames even if the simulator exists")
    ap.add_argument("--checkpoint", type=Path, help="trained weights for the accuracy check (its preset/variant only)")
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    print(f"torch {torch.__version__}, {torch.get_num_threads()} threads, CPU bf16 support: "
          f"{torch.backends.mkldnn.is_available() and torch.ops.mkldnn._is_mkldnn_bf16_supported()}")

    summary = []
    for preset_name in args.presets:
        base = preset(preset_name)
        n = args.frames + WARMUP_FRAMES
        frames = None if args.synthetic else demo_frames(base, n)
        source = "demo" if frames else "synthetic"
        frames = frames or synthetic_frames(base, n)
        print(f"\n== preset {preset_name}: {len(frames)} {source} frames, LiDAR {int(np.median([len(f.lidar) for f in frames]))} "
              f"points, radar {int(np.median([len(f.radar) for f in frames]))} points (medians)")
        runs = [(h, v) for h in args.heads for v in args.variants
                if not (FusionMode(v).needs_trans_head and h != HeadKind.TRANS.value)
                and not (h == HeadKind.TRANS.value and preset_name == Preset.NUSCENES_CENTER.value)]
        for head, variant in runs:
            if args.checkpoint is not None:
                from lirafusion.model.checkpoint import load_checkpoint

                ref_model, cfg = load_checkpoint(args.checkpoint)
                if cfg.preset != preset_name or cfg.fusion.mode.value != variant or cfg.head_kind.value != head:
                    continue
                state = ref_model.state_dict()
            else:
                cfg = preset(preset_name, fusion=variant, gate=args.gate, head=head)
                torch.manual_seed(0)
                state = build_detector(cfg).state_dict()
            reference = build_detector(cfg).eval()
            reference.load_state_dict(state)
            ref_outputs = [_dense_outputs(reference, f) for f in frames[:3]]
            models, compile_s = {}, {}
            for mode in args.modes:
                precision, channels_last, compiled = MODES[mode]
                model = build_detector(cfg).eval()
                model.load_state_dict(state)
                model.set_precision(precision, channels_last=channels_last)
                model.nchw_maps = mode in NCHW_MODES
                compile_s[mode] = 0.0
                if compiled:
                    model.compile_dense()
                    t0 = time.perf_counter()
                    model.detect(frames_to_batch([frames[0]], cfg.input))  # compiles
                    compile_s[mode] = time.perf_counter() - t0
                models[mode] = model
            timed = time_models(models, frames)
            rows = []
            for mode, model in models.items():
                delta, rel = accuracy(ref_outputs, [_dense_outputs(model, f) for f in frames[:3]])
                rows.append((mode, timed[mode][1], timed[mode][0], delta, rel, compile_s[mode]))
            # Shared machines: the load average says how much of the 2 cores this run really had.
            print(f"\n-- {preset_name} / {head} / {variant}" + (f" / {args.gate}" if FusionMode(variant).middle_fusion else "")
                  + f"   (load average {os.getloadavg()[0]:.1f})")
            names = list(dict.fromkeys(k for r in rows for k in r[2] if k != "total"))
            print(f"{'mode':<16}{'e2e ms':>8}  " + "".join(f"{k[:12]:>13}" for k in names) + f"{'score d':>9}{'rel L2':>9}{'compile s':>10}")
            for mode, e2e, stages, delta, rel, cs in rows:
                print(f"{mode:<16}{e2e:>8.1f}  " + "".join(f"{stages.get(k, float('nan')):>13.1f}" for k in names)
                      + f"{delta:>9.4f}{rel:>9.4f}{cs:>10.1f}")
            accurate = [r for r in rows if r[0] == "fp32" or r[3] < ACCURATE_SCORE_DELTA]
            best = min(accurate, key=lambda r: r[1])
            fp32 = next((r[1] for r in rows if r[0] == "fp32"), float("nan"))
            print(f"fastest accurate mode: {best[0]} ({best[1]:.1f} ms end to end; fp32 {fp32:.1f} ms)")
            summary.append((preset_name, head, variant, fp32, best[0], best[1], os.getloadavg()[0]))
    print(f"\n== summary: median end-to-end ms per frame, {args.threads} threads")
    print(f"{'preset':<10}{'head':<8}{'variant':<9}{'fp32':>9}  {'fastest accurate':<18}{'ms':>8}{'load':>7}")
    for p, h, v, f, m, b, load in summary:
        print(f"{p:<10}{h:<8}{v:<9}{f:>9.1f}  {m:<18}{b:>8.1f}{load:>7.1f}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
