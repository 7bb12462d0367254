"""How fast can the dense 2D part of a preset be on this machine? FLOPs of the part, its time, and a
single large conv's throughput (the best this CPU does on convs), to see how far a latency target
is from the arithmetic floor.

    .venv/bin/python benchmarks/bench_dense_floor.py [--presets lite nuscenes] [--threads 2] [--repeats 5]

Prints per preset (`full` variant, random weights, batch 1): GFLOP of backbones + fusion + neck +
head (torch.utils.flop_counter), the median time of that part in fp32 and in bf16 + channels_last,
the GFLOP/s reached, and the floor FLOPs / peak conv GFLOP/s.
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time
from pathlib import Path

import torch
from torch.utils.flop_counter import FlopCounterMode

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from lirafusion.config import preset  # noqa: E402
from lirafusion.model.detector import build_detector  # noqa: E402
from lirafusion.precision import Precision  # noqa: E402


def median_s(fn, repeats: int) -> float:
    fn()  # warm-up (allocations, oneDNN primitive creation)
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return statistics.median(times)


def peak_conv_gflops(repeats: int) -> dict[str, float]:
    """A 3x3 conv, 256 -> 256 channels on 128 x 128 (the paper's BEV size): ~19.3 GFLOP a call."""
    x = torch.randn(1, 256, 128, 128)
    conv = torch.nn.Conv2d(256, 256, 3, padding=1, bias=False).eval()
    flops = 2 * 256 * 256 * 9 * 128 * 128
    out = {}
    with torch.no_grad():
        out["fp32"] = flops / median_s(lambda: conv(x), repeats) / 1e9
        xc, cc = x.contiguous(memory_format=torch.channels_last), conv.to(memory_format=torch.channels_last)
        with torch.autocast("cpu", dtype=torch.bfloat16):
            out["bf16_cl"] = flops / median_s(lambda: cc(xc), repeats) / 1e9
    return out


def dense_part(name: str, repeats: int, peak: dict[str, float]) -> None:
    torch.manual_seed(0)
    model = build_detector(preset(name, "full")).eval()
    # The BEV map the sparse encoder hands over and the radar canvas, at the preset's shapes.
    enc = model.sparse_encoder
    _, h, w = enc.out_spatial_shape
    bev = torch.randn(1, enc.out_bev_channels, h, w)
    rh, rw = model.radar_stream.bev_shape
    canvas = torch.randn(1, model.radar_stream.pfn.out_channels, rh, rw)
    with torch.no_grad(), FlopCounterMode(display=False) as counter:
        model._dense(bev, canvas)
    gflop = counter.get_total_flops() / 1e9
    with torch.no_grad():
        t32 = median_s(lambda: model._dense(bev, canvas), repeats)
        model.set_precision(Precision.BF16, channels_last=True)
        bev_cl, canvas_cl = (t.contiguous(memory_format=torch.channels_last) for t in (bev, canvas))

        def bf16():
            with model._autocast():
                model._dense(bev_cl, canvas_cl)

        t16 = median_s(bf16, repeats)
    print(f"{name:9s} dense part {gflop:7.1f} GFLOP (BEV {tuple(bev.shape[1:])}, radar canvas {tuple(canvas.shape[1:])})")
    print(f"          fp32     {t32 * 1e3:8.1f} ms  ({gflop / t32:6.1f} GFLOP/s; floor at peak conv rate "
          f"{gflop / peak['fp32'] * 1e3:7.1f} ms)")
    print(f"          bf16_cl  {t16 * 1e3:8.1f} ms  ({gflop / t16:6.1f} GFLOP/s; floor at peak conv rate "
          f"{gflop / peak['bf16_cl'] * 1e3:7.1f} ms)")


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--presets", nargs="+", default=["lite", "nuscenes"])
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--repeats", type=int, default=5)
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    print(f"torch {torch.__version__}, {torch.get_num_threads()} threads")
    peak = peak_conv_gflops(args.repeats)
    print(f"peak conv (3x3, 256 ch, 128 x 128): fp32 {peak['fp32']:.0f} GFLOP/s, bf16 channels_last {peak['bf16_cl']:.0f} GFLOP/s")
    for name in args.presets:
        dense_part(name, args.repeats, peak)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
