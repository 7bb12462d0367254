"""Speed of voxelization, rulebooks, sparse conv strategies and the SECOND SparseEncoder on CPU.

Points come from a ray-cast street scene (ground, building walls, parked cars), 10 sweeps with ego
motion, the way a nuScenes LIDAR_TOP accumulation looks: surfaces, not uniform noise, which decides
how many neighbours a voxel has and how fast the voxel count shrinks per stride.

    .venv/bin/python benchmarks/bench_sparse_encoder.py                 # 2 threads, 5 interleaved repeats
    .venv/bin/python benchmarks/bench_sparse_encoder.py --quick         # 2 repeats, crossing scene only
    .venv/bin/python benchmarks/bench_sparse_encoder.py --chunk-sweep --malloc-tuning

(Run from the repository root with the package installed, or with PYTHONPATH=. .)
"""

from __future__ import annotations

import argparse
import copy
import ctypes
import math
import os
import resource
import statistics
import time
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
import torch

from lirafusion.model import sparse_conv
from lirafusion.model.sparse_conv import (
    ConvStrategy,
    SparseVoxels,
    SubMConv3d,
    Triple,
    build_strided_rulebook,
    build_submanifold_rulebook,
    native_usable,
    set_conv_strategy,
)
from lirafusion.model.sparse_encoder import SparseEncoder, second_sparse_shape
from lirafusion.model.voxelize import Voxels, voxelize

POINT_RANGE = (-51.2, -51.2, -5.0, 51.2, 51.2, 3.0)  # docs/design.md §1
NUSCENES_VOXEL = (0.1, 0.1, 0.2)
LITE_VOXEL = (0.2, 0.2, 0.4)
MAX_POINTS = 10  # CenterPoint nuScenes pts_voxel_layer max_num_points (LiRaFusion uses 15)
MAX_VOXELS = 120000  # mmdet3d test-time max_voxels for nuScenes
ENCODER_IN_CHANNELS = 9  # LiRaFusion's joint voxel features (docs/design.md §1)

# HDL-32E (docs/design.md §6): 32 beams -30.67..+10.67 deg, 1084 azimuths per 20 Hz turn.
BEAM_ELEVATIONS_DEG = torch.linspace(-30.67, 10.67, 32)
AZIMUTHS = 1084
MAX_RANGE = 100.0  # m, HDL-32E valid range
RANGE_NOISE = 0.02  # m, HDL-32E accuracy
SENSOR_HEIGHT = 1.84  # m above ground (nuScenes LIDAR_TOP mount height)
SWEEPS = 10  # keyframe + 9 sweeps (docs/design.md §1)
SWEEP_DT = 0.05  # s between 20 Hz sweeps
EGO_SPEED = 8.0  # m/s, urban driving
PITCH_JITTER_DEG = 0.5  # body pitch/roll per sweep, so rings do not repeat exactly
# Vegetation is porous: a ray entering a canopy stops after an exponential depth, or passes.
CANOPY_MEAN_DEPTH = 0.6  # m
CANOPY_PASS_PROBABILITY = 0.3


def _street_objects(gen: torch.Generator):
    """Axis-aligned boxes (cars, buildings, poles) and canopy spheres of one street."""

    def u(lo, hi, n):
        return lo + (hi - lo) * torch.rand(n, generator=gen)

    boxes = []
    n_cars = 70
    cx, cy = u(-50, 50, n_cars), torch.tensor([-6.5, -3.0, 3.0, 6.5])[torch.randint(0, 4, (n_cars,), generator=gen)]
    half_l, half_w, height = u(2.0, 2.6, n_cars), u(0.85, 1.05, n_cars), u(1.4, 2.0, n_cars)
    boxes.append(torch.stack([cx - half_l, cy - half_w, 0 * cx, cx + half_l, cy + half_w, height], 1))
    for side in (-1.0, 1.0):  # buildings of varying length and set-back along both sides
        x0 = torch.cumsum(u(8, 25, 10), 0) - 60
        length, setback = u(6, 22, 10), u(9, 16, 10)
        near = side * setback
        far = side * (setback + 12)
        boxes.append(torch.stack([x0, torch.minimum(near, far), 0 * x0, x0 + length, torch.maximum(near, far),
                                  u(4, 15, 10)], 1))
    px = u(-50, 50, 40)
    py = torch.where(torch.rand(40, generator=gen) < 0.5, -8.0, 8.0)
    boxes.append(torch.stack([px - 0.15, py - 0.15, 0 * px, px + 0.15, py + 0.15, u(3, 7, 40)], 1))
    boxes = torch.cat(boxes)
    boxes[:, [2, 5]] -= SENSOR_HEIGHT  # heights above ground -> z in the sensor frame
    n_trees = 60
    centres = torch.stack([u(-55, 55, n_trees), torch.where(torch.rand(n_trees, generator=gen) < 0.5, -1.0, 1.0)
                           * u(7.5, 10, n_trees), u(3, 6, n_trees) - SENSOR_HEIGHT], 1)
    return boxes, centres, u(1.2, 3.0, n_trees)


def street_scene(seed: int = 0) -> np.ndarray:
    """(N, 5) x y z intensity dt points: 10 ray-cast sweeps of ground, buildings, cars, poles, trees."""
    gen = torch.Generator().manual_seed(seed)
    boxes, tree_c, tree_r = _street_objects(gen)
    el = torch.deg2rad(BEAM_ELEVATIONS_DEG)
    sweeps = []
    for s in range(SWEEPS):
        origin = torch.tensor([-EGO_SPEED * SWEEP_DT * s, 0.0, 0.0])  # earlier sweeps: the car was behind
        az = torch.linspace(0, 2 * math.pi, AZIMUTHS + 1)[:-1] + torch.rand(1, generator=gen) * 2 * math.pi / AZIMUTHS
        tilt = torch.deg2rad(PITCH_JITTER_DEG * (2 * torch.rand(2, generator=gen) - 1))
        elev = el[:, None] + tilt[0] * torch.cos(az) + tilt[1] * torch.sin(az)  # (32, A) small pitch and roll
        d = torch.stack([torch.cos(elev) * torch.cos(az), torch.cos(elev) * torch.sin(az), torch.sin(elev)], -1)
        d = d.reshape(-1, 3)
        t = torch.full((len(d),), math.inf)
        down = d[:, 2] < 0
        t[down] = -SENSOR_HEIGHT / d[down, 2]
        # Slab test of every ray against every box.
        inv = 1.0 / d[:, None]
        t0 = (boxes[None, :, :3] - origin) * inv
        t1 = (boxes[None, :, 3:] - origin) * inv
        near = torch.minimum(t0, t1).amax(2)
        far = torch.maximum(t0, t1).amin(2)
        t = torch.minimum(t, torch.where((far >= near) & (near > 0), near, math.inf).amin(1))
        # Canopies: ray-sphere entry, then a random depth inside, or straight through.
        oc = origin - tree_c  # (T, 3)
        b = d @ oc.T  # (R, T)
        disc = b**2 - ((oc**2).sum(1) - tree_r**2)
        root = disc.clamp(min=0).sqrt()
        enter, leave = -b - root, -b + root
        depth = -CANOPY_MEAN_DEPTH * torch.log(torch.rand(enter.shape, generator=gen).clamp(min=1e-12))
        stops = (disc > 0) & (enter > 0) & (enter + depth < leave)
        stops &= torch.rand(enter.shape, generator=gen) > CANOPY_PASS_PROBABILITY
        t = torch.minimum(t, torch.where(stops, enter + depth, math.inf).amin(1))
        ok = torch.isfinite(t) & (t < MAX_RANGE)
        r = t[ok] + RANGE_NOISE * torch.randn(int(ok.sum()), generator=gen)
        xyz = origin + d[ok] * r[:, None]
        intensity = 255 * torch.rand(len(xyz), generator=gen)
        sweeps.append(torch.cat([xyz, intensity[:, None], torch.full((len(xyz), 1), s * SWEEP_DT)], 1))
    return torch.cat(sweeps).numpy()


def crossing_scene() -> np.ndarray:
    """Two streets crossing at the sensor (the second turned 90 degrees; occlusion between them
    ignored): a cluttered frame whose voxel count reaches nuScenes' test-time max_voxels."""
    a, b = street_scene(seed=0), street_scene(seed=1)
    b[:, [0, 1]] = np.stack([-b[:, 1], b[:, 0]], 1)
    return np.concatenate([a, b])


@dataclass
class Timing:
    best: float  # s wall; the least disturbed run, the fairest number on a shared machine
    median: float  # s wall
    cpu: float  # s of process CPU time (all threads), median: less sensitive to other load

    def __str__(self) -> str:
        return f"{self.best * 1e3:8.1f} ms (median {self.median * 1e3:8.1f}, cpu {self.cpu * 1e3:8.1f})"


def timed_interleaved(fns: dict[str, Callable[[], object]], repeats: int) -> dict[str, Timing]:
    """Run every candidate once per round (after one warm-up round), so load swings hit all alike."""
    wall: dict[str, list[float]] = {name: [] for name in fns}
    cpu: dict[str, list[float]] = {name: [] for name in fns}
    for round_ in range(repeats + 1):
        for name, fn in fns.items():
            t, c = time.perf_counter(), time.process_time()
            fn()
            if round_:
                wall[name].append(time.perf_counter() - t)
                cpu[name].append(time.process_time() - c)
    return {name: Timing(min(wall[name]), statistics.median(wall[name]), statistics.median(cpu[name])) for name in fns}


def voxel_features(vox: Voxels) -> torch.Tensor:
    """Mean of each voxel's points, padded with zeros to 9 channels (LiRaFusion's feature count)."""
    mean = vox.points.sum(1) / vox.num_points[:, None].float()
    return torch.cat([mean, torch.zeros(len(mean), ENCODER_IN_CHANNELS - mean.shape[1])], 1)


def encoder_case(name, vox: Voxels, channels, repeats, paddings=None):
    feats = voxel_features(vox)
    grid = second_sparse_shape(vox.grid_shape)
    stem, stages, out = channels
    encoder = SparseEncoder(ENCODER_IN_CHANNELS, grid, stem, stages, out, downsample_paddings=paddings)
    print(f"\n== SparseEncoder, {name}: grid {grid}, {len(vox)} voxels, channels {stages} -> BEV "
          f"{encoder.out_bev_channels} x {encoder.out_spatial_shape[1:]}", flush=True)
    with torch.no_grad():
        x = encoder.conv_input(SparseVoxels(feats, vox.coords, grid, 1))
        counts = [len(x.features)]
        for stage in encoder.encoder_layers:
            x = stage(x)
            counts.append(len(x.features))
        counts.append(len(encoder.conv_out(x).features))
    print("   active sites per resolution:", counts)

    def forward(strategy):
        def run():
            set_conv_strategy(encoder, strategy)
            encoder.eval()
            with torch.no_grad():
                encoder(feats, vox.coords, 1)
        return run

    def train_step(strategy):
        def run():
            set_conv_strategy(encoder, strategy)
            encoder.train()
            encoder.zero_grad(set_to_none=True)
            encoder(feats, vox.coords, 1).mean().backward()
        return run

    fwd = timed_interleaved({s.value: forward(s) for s in ConvStrategy}, repeats)
    train = timed_interleaved({s.value: train_step(s) for s in ConvStrategy}, repeats)
    for s in ConvStrategy:
        print(f"   {s.value:12s} forward (eval, no_grad) {fwd[s.value]}   forward+backward (train) {train[s.value]}",
              flush=True)

    # bf16 inference (this CPU has AMX-BF16, docs/design.md §5): the whole encoder cast, BN included.
    set_conv_strategy(encoder, ConvStrategy.GATHER_GEMM)
    encoder.eval()
    with torch.no_grad():
        reference = encoder(feats, vox.coords, 1)
        half = copy.deepcopy(encoder).to(torch.bfloat16)
        feats_bf16 = feats.to(torch.bfloat16)
        got = half(feats_bf16, vox.coords, 1).float()
    err = float((got - reference).norm() / reference.norm())

    def forward_bf16():
        with torch.no_grad():
            half(feats_bf16, vox.coords, 1)

    t = timed_interleaved({"bf16": forward_bf16, "fp32": forward(ConvStrategy.GATHER_GEMM)}, repeats)
    print(f"   gather_gemm  forward bf16 {t['bf16']}   vs fp32 {t['fp32']}; relative error {err:.1e} "
          f"(random weights)", flush=True)


def build_case(points: np.ndarray, vox: Voxels, repeats: int) -> None:
    """Voxelization and the two rulebook builders, torch and native, with coordinate checks on
    (the first rulebook over a voxel set checks; the 2-thread stall the issue tracker measured)."""
    grid = second_sparse_shape(vox.grid_shape)
    fns = {"voxelize": lambda: voxelize(torch.from_numpy(points), NUSCENES_VOXEL, POINT_RANGE, MAX_POINTS, MAX_VOXELS)}
    builders = {"torch": False, "native": True} if native_usable(vox.coords) else {"torch": False}
    for name, flag in builders.items():
        fns[f"subm {name}"] = lambda flag=flag: build_submanifold_rulebook(vox.coords, grid, (3, 3, 3), native_builder=flag)
        fns[f"down {name}"] = lambda flag=flag: build_strided_rulebook(vox.coords, grid, (3, 3, 3), (2, 2, 2), (1, 1, 1),
                                                                       native_builder=flag)
    t = timed_interleaved(fns, repeats)
    print(f"\n== {len(points)} points -> {len(vox)} voxels at 0.1 x 0.1 x 0.2 m\n   voxelize {t['voxelize']}")
    for name in builders:
        print(f"   SubM 3x3x3 rulebook, {name:6s} {t[f'subm {name}']}\n"
              f"   stride-2 3x3x3 rulebook, {name:6s} {t[f'down {name}']}", flush=True)


def tail_case(vox: Voxels, runs: int) -> None:
    """The first rulebook over fresh voxels (coordinate checks on), run after run: the 2-thread
    stalls show in the tail (p90, max), not in the median."""
    grid = second_sparse_shape(vox.grid_shape)
    builders = {"torch": False, "native": True} if native_usable(vox.coords) else {"torch": False}
    print(f"\n== first SubM rulebook with checks, {runs} runs, {torch.get_num_threads()} threads (wall ms)")
    for name, flag in builders.items():
        times = []
        for _ in range(runs):
            coords = vox.coords.clone()  # fresh tensor, as each frame brings
            t0 = time.perf_counter()
            build_submanifold_rulebook(coords, grid, (3, 3, 3), check=True, native_builder=flag)
            times.append((time.perf_counter() - t0) * 1e3)
        times.sort()
        print(f"   {name:6s} p50 {times[len(times) // 2]:7.1f}  p90 {times[int(len(times) * 0.9)]:7.1f}  "
              f"max {times[-1]:7.1f}", flush=True)


def stage_sites(vox: Voxels) -> list[tuple[torch.Tensor, Triple]]:
    """The active sites at each of the paper encoder's four resolutions."""
    grid = second_sparse_shape(vox.grid_shape)
    encoder = SparseEncoder(ENCODER_IN_CHANNELS, grid)
    x = SparseVoxels(torch.zeros(len(vox), ENCODER_IN_CHANNELS), vox.coords, grid, 1)
    out = [(x.coords, grid)]
    with torch.no_grad():
        x = encoder.conv_input(x)
        for stage in list(encoder.encoder_layers)[:-1]:
            x = stage(x)
            out.append((x.coords, x.spatial_shape))
    return out


def layer_case(vox: Voxels, repeats: int) -> None:
    """One SubM 3x3x3 conv per strategy at each stage's real site count and width."""
    print("\n== SubM 3x3x3 C->C at each stage of the paper encoder, per strategy", flush=True)
    for (coords, shape), channels in zip(stage_sites(vox), (16, 32, 64, 128)):
        rulebook = build_submanifold_rulebook(coords, shape, (3, 3, 3))
        hits = float((rulebook.gather < rulebook.n_in).sum()) / max(rulebook.n_in, 1)
        feats = torch.randn(len(coords), channels)
        convs = {s: SubMConv3d(channels, channels) for s in ConvStrategy}
        for s, conv in convs.items():
            conv.strategy = s

        def sparse(requires_grad: bool) -> SparseVoxels:
            x = SparseVoxels(feats.detach().requires_grad_(requires_grad), coords, shape, 1)
            x.indice_cache["subm_k3x3x3"] = rulebook  # time the conv, not the rulebook
            return x

        def fwd(conv):
            def run():
                with torch.no_grad():
                    conv(sparse(False))
            return run

        def fwd_bwd(conv):
            return lambda: conv(sparse(True)).features.sum().backward()

        f = timed_interleaved({s.value: fwd(c) for s, c in convs.items()}, repeats)
        fb = timed_interleaved({s.value: fwd_bwd(c) for s, c in convs.items()}, repeats)
        useful = 2 * hits * len(coords) * channels * channels / 1e9
        print(f"   {len(coords):7d} sites, C={channels:3d}, {hits:4.1f} of 27 neighbours active, {useful:5.2f} useful GFLOP")
        for s in ConvStrategy:
            print(f"      {s.value:12s} forward {f[s.value]}   forward+backward {fb[s.value]}", flush=True)


def chunk_sweep(vox: Voxels, repeats: int) -> None:
    print("\n== GATHER_GEMM chunk size, SubM forward+backward at stage 1 (C=16) and stage 3 (C=64)", flush=True)
    default = sparse_conv.GATHER_CHUNK_BYTES
    sites = stage_sites(vox)
    for stage, channels in ((0, 16), (2, 64)):
        coords, shape = sites[stage]
        conv = SubMConv3d(channels, channels)
        feats = torch.randn(len(coords), channels)
        cache = SparseVoxels(feats, coords, shape, 1).indice_cache
        cache["subm_k3x3x3"] = build_submanifold_rulebook(coords, shape, (3, 3, 3))

        def run(mib):
            def go():
                sparse_conv.GATHER_CHUNK_BYTES = int(mib * 2**20)
                conv(SparseVoxels(feats.detach().requires_grad_(), coords, shape, 1, cache)).features.sum().backward()
            return go

        t = timed_interleaved({f"{mib} MiB": run(mib) for mib in (0.5, 2, 8, 24)}, repeats)
        for name, timing in t.items():
            print(f"   C={channels:3d} {len(coords):7d} sites, chunk {name:>8s}: {timing}", flush=True)
    sparse_conv.GATHER_CHUNK_BYTES = default


def tune_malloc() -> None:
    """Keep freed memory in the process (glibc): fresh large tensors otherwise page-fault on every use."""
    libc = ctypes.CDLL("libc.so.6")
    m_trim_threshold, m_mmap_threshold = -1, -3  # <malloc.h>
    libc.mallopt(m_mmap_threshold, 2**30)
    libc.mallopt(m_trim_threshold, 2**31 - 1)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--quick", action="store_true", help="2 repeats, no chunk sweep, no single-street case")
    parser.add_argument("--chunk-sweep", action="store_true", help="also time GATHER_GEMM chunk sizes")
    parser.add_argument("--encoders-only", action="store_true", help="skip the rulebook and per-layer timings")
    parser.add_argument("--tail", type=int, default=0, metavar="RUNS",
                        help="only time the first checked SubM rulebook RUNS times (p50 / p90 / max)")
    parser.add_argument("--malloc-tuning", action="store_true",
                        help="raise glibc's mmap/trim thresholds first (a process-wide setting; measures page-fault cost)")
    args = parser.parse_args()
    if args.malloc_tuning:
        tune_malloc()
    repeats = 2 if args.quick else args.repeats
    torch.set_num_threads(args.threads)
    torch.manual_seed(0)
    print(f"torch {torch.__version__}, {torch.get_num_threads()} threads; wall best, wall median and CPU-time median "
          f"of {repeats} interleaved runs; "
          f"malloc tuning {'on' if args.malloc_tuning else 'off'}; load average {os.getloadavg()[0]:.1f}", flush=True)

    crossing = crossing_scene()
    vox = voxelize(torch.from_numpy(crossing), NUSCENES_VOXEL, POINT_RANGE, MAX_POINTS, MAX_VOXELS)
    if args.tail:
        tail_case(vox, args.tail)
        return
    if not args.encoders_only:
        build_case(crossing, vox, repeats)
        layer_case(vox, repeats)
    if args.chunk_sweep:
        chunk_sweep(vox, repeats)
    paper = (16, (16, 32, 64, 128), 128)
    if not args.quick:
        street = voxelize(torch.from_numpy(street_scene(seed=0)), NUSCENES_VOXEL, POINT_RANGE, MAX_POINTS, MAX_VOXELS)
        encoder_case("nuscenes preset (paper), one street", street, paper, repeats)
    encoder_case("nuscenes preset (paper), crossing", vox, paper, repeats)
    lite = voxelize(torch.from_numpy(crossing), LITE_VOXEL, POINT_RANGE, MAX_POINTS, MAX_VOXELS)
    # 21 z layers collapse to nothing with the paper's z padding 0 in the last downsample: pad z there too.
    encoder_case("lite-like 0.2 x 0.2 x 0.4 m, crossing, channels halved", lite, (8, (8, 16, 32, 64), 64), repeats,
                 paddings=((1, 1, 1),) * 3)
    print(f"\npeak RSS {resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 2**20:.2f} GiB; "
          f"load average {os.getloadavg()[0]:.1f}")


if __name__ == "__main__":
    main()
