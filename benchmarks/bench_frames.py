"""Frame assembly time, lirafusion's loader vs the devkit-only path, on the same data.

A 10-sweep LiDAR (keyframe + 9) + 5 radars x 4 sweeps frame with its boxes.

    .venv/bin/python benchmarks/bench_frames.py [--dataroot DIR --version V] [--frames 20] [--threads 1 2]

Without --dataroot it uses the simulator's demo dataset (generated on first use). Each --threads value
sets torch's threads and numpy's BLAS threads for both paths, and prints one block (default 1 and 2).
The loader limits BLAS to its own thread inside a frame either way (sweeps.blas_single_thread).

Besides wall and process CPU time (all threads), it prints the main thread's CPU time: a process CPU
time above the main thread's is other threads' work, here BLAS workers busy-waiting. That is measured
on a loader-only pass too, after the interleaved one, so the devkit's BLAS calls cannot leave a
spinning worker behind in the loader's numbers.
"""

from __future__ import annotations

import argparse
import statistics
import time

import torch
from threadpoolctl import threadpool_limits

from lirafusion.data.devkit_reference import devkit_boxes, devkit_lidar, devkit_radar
from lirafusion.data.nuscenes_frames import NuScenesFrames
from lirafusion.data.pointfiles import RadarFilter

# OpenBLAS workers busy-wait ~0.1 s after a call before they sleep; wait that out between passes.
_SPIN_SETTLE_S = 0.5


def _timed(fn, tok) -> tuple[float, float, float]:
    t0, c0, m0 = time.perf_counter(), time.process_time(), time.thread_time()
    fn(tok)
    return time.perf_counter() - t0, time.process_time() - c0, time.thread_time() - m0


def _ms(v: list[float]) -> float:
    return statistics.median(v) * 1e3


def run(threads: int, frames: NuScenesFrames, tokens: list[str]) -> dict[str, float]:
    filt = RadarFilter()

    def ours(tok):
        return frames.frame(tok)

    def devkit(tok):
        nusc = frames.nusc
        return devkit_lidar(nusc, tok, 10), devkit_radar(nusc, tok, 4, filt), devkit_boxes(nusc, tok)

    torch.set_num_threads(threads)
    with threadpool_limits(limits=threads, user_api="blas"):
        for fn in (ours, devkit):  # warm the page cache and the transform caches alike
            fn(tokens[0])
        # Interleaved, and in CPU time as well as wall time: these shared machines are noisy.
        res: dict[str, list[tuple[float, float, float]]] = {"lirafusion": [], "devkit": []}
        for tok in tokens:
            for name, fn in (("lirafusion", ours), ("devkit", devkit)):
                res[name].append(_timed(fn, tok))
        time.sleep(_SPIN_SETTLE_S)
        alone = [_timed(ours, tok) for tok in tokens]
    out = {}
    for name, v in (*res.items(), ("lirafusion alone", alone)):
        wall, cpu, main = zip(*v)
        out[name] = _ms(wall)
        print(f"{name:>17}: {_ms(wall):7.1f} ms wall, {_ms(cpu):7.1f} ms CPU, {_ms(main):7.1f} ms main-thread CPU "
              f"per frame (medians)")
    ratio = out["devkit"] / out["lirafusion"]
    print(f"  {threads} thread(s): speed-up {ratio:.2f}x wall (interleaved medians)")
    return out


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--dataroot")
    p.add_argument("--version", default="v1.0-mini")
    p.add_argument("--frames", type=int, default=20)
    p.add_argument("--threads", type=int, nargs="+", default=[1, 2],
                   help="torch and BLAS thread counts to run with, one block each (default: 1 2)")
    args = p.parse_args()
    if args.dataroot is None:
        from lirafusion.sim.datasets import ensure_dataset

        dataroot, version = ensure_dataset("demo")
    else:
        dataroot, version = args.dataroot, args.version
    frames = NuScenesFrames(dataroot, version, lidar_sweeps=9, radar_sweeps=3)
    # Keyframes with a full 10-sweep history (skip each scene's first two).
    tokens = [t for s in frames.scenes for t in s.sample_tokens[2:]][: args.frames]
    f = frames.frame(tokens[0])
    print(f"data: {dataroot} ({version}), {len(tokens)} frames, e.g. {len(f.lidar)} LiDAR points from "
          f"{f.num_lidar_sweeps} sweeps, {len(f.radar)} radar points, {len(f.gt)} boxes")
    summary = {n: run(n, frames, tokens) for n in args.threads}
    for n, r in summary.items():
        print(f"threads={n}: lirafusion {r['lirafusion']:.1f} ms, devkit {r['devkit']:.1f} ms, "
              f"{r['devkit'] / r['lirafusion']:.2f}x")


if __name__ == "__main__":
    main()
