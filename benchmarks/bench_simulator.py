"""Simulator throughput: LiDAR sweeps per second, with the radars and the writing included.

    .venv/bin/python benchmarks/bench_simulator.py [--seconds 5] [--scenes 2] [--jobs 1,2]

Prints, for scenes of the demo preset: the time to plan a scene (world + traffic), the LiDAR ray
casting alone, the whole sensor simulation (LiDAR + the five radars at 13 Hz + annotation counting),
and the end-to-end rate of `generate` (simulation, per-scene cache, nuScenes writer) for each
`--jobs` (worker processes, one scene and one core each; 1: in this process, on one thread). Rates
are given per wall second and per CPU second (this process and its workers): on a shared machine
the wall rate falls with the other jobs' load, the CPU rate less. The digest of the written files
tells runs of two trees apart (the output is meant to stay byte-identical).

Before/after (the old tree from a worktree, this script run against it):

    git worktree add /tmp/sim-before <commit>
    PYTHONPATH=/tmp/sim-before .venv/bin/python benchmarks/bench_simulator.py
"""

from __future__ import annotations

import argparse
import hashlib
import os
import tempfile
import time
from pathlib import Path

import numpy as np


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--seconds", type=float, default=5.0, help="scene length (s); 20 LiDAR sweeps per second")
    ap.add_argument("--scenes", type=int, default=2, help="demo scenes to simulate (the second is rainy)")
    ap.add_argument("--jobs", default="1,2", help="comma-separated worker counts for the end-to-end runs")
    args = ap.parse_args()
    jobs = [int(j) for j in args.jobs.split(",") if j.strip()]
    if not jobs or min(jobs) < 1:
        ap.error(f"--jobs: expected positive integers separated by commas, got {args.jobs!r}")

    import lirafusion
    from lirafusion.data.sensors import LIDAR_CHANNEL
    from lirafusion.geometry import transform_matrix, yaw_to_quaternion
    from lirafusion.sim.datasets import generate, preset_config, scene_seed, with_duration
    from threadpoolctl import threadpool_limits
    from lirafusion.sim.scenes import SceneRequest, SceneSimulator

    print(f"simulator: {Path(lirafusion.__file__).parent.parent}")

    cfg = with_duration(preset_config("demo", n_scenes=args.scenes), args.seconds)
    print(f"demo scenes: {[e.name + (' (rain)' if e.rain else '') for e in cfg.scenes]}, {args.seconds:.1f} s each")

    plan_t, cast_t, sim_t, sim_cpu, n_lidar, n_radar, n_points = [], [], [], [], 0, 0, []
    # One thread, as each worker process of `generate` runs (Open3D's OpenMP and BLAS would otherwise
    # spin a second core on this one process).
    limit = threadpool_limits(1)
    import cv2

    cv_threads = cv2.getNumThreads()
    cv2.setNumThreads(1)
    for e in cfg.scenes:
        t0 = time.perf_counter()
        sim = SceneSimulator(SceneRequest(e.name, e.rain, scene_seed(0, e.name), cfg.duration_s, e.location))
        plan_t.append(time.perf_counter() - t0)
        # Ray casting alone (agent meshes posed per sweep + Embree casts of every column from its own
        # pose), at the ego's poses of the LiDAR sweeps.
        sc = sim.scenario
        casts = 0
        t0 = time.perf_counter()
        lidar = sim.lidar
        n_cols, n_rows, r0 = lidar.grid.n_cols, lidar.grid.n_rows, lidar.self_first_row
        dirs = lidar.dirs.reshape(n_cols, n_rows, 3)[:, r0:]  # the rows the car's body does not block all round
        reach = getattr(lidar, "_rays_reaching", None)  # newer trees cast only these into the agents' scene
        for ev in sim.events:
            if ev.channel != LIDAR_CHANNEL:
                continue
            t = (ev.t_us - sim.t0_us) * 1e-6
            xy, yaw, _, _ = sc.ego_pose(t)
            s2w = transform_matrix([xy[0], xy[1], 0.0], yaw_to_quaternion(yaw)) @ sim.mount_tf[LIDAR_CHANNEL]
            mesh, _, _ = sim._agent_meshes(sc.agents.states(t), s2w)
            poses = sim._column_poses(t)
            d = np.matmul(dirs, poses[:, :3, :3].astype(np.float32).transpose(0, 2, 1))
            o = np.repeat(poses[:, :3, 3], n_rows - r0, axis=0)
            extra = () if reach is None else (reach(poses, d, mesh),)
            sim.caster.cast(o, d.reshape(-1, 3), mesh, lidar.spec.max_range_m, sim.world.ground.lookup, *extra)
            casts += 1
        cast_t.append((time.perf_counter() - t0) / casts)
        t0 = time.perf_counter()
        c0 = time.process_time()
        for sw in sim.sweeps():
            if sw.channel == LIDAR_CHANNEL:
                n_lidar += 1
                n_points.append(len(sw.points))
            else:
                n_radar += 1
        sim.annotations()
        sim_t.append(time.perf_counter() - t0)
        sim_cpu.append(time.process_time() - c0)

    limit.unregister()
    cv2.setNumThreads(cv_threads)
    total_sim = sum(sim_t)
    print(f"plan a scene (world raster, structure, traffic): {np.mean(plan_t):.2f} s")
    print(f"LiDAR ray casting alone (agent meshes + Embree + ground, rolling shutter): {1e3 * np.mean(cast_t):.1f} ms per sweep "
          f"({n_rows - r0} x {n_cols} rays)")
    cpu = sum(sim_cpu)
    print(f"sensor simulation, one process, one thread: {n_lidar} LiDAR + {n_radar} radar sweeps in {total_sim:.1f} s wall = "
          f"{n_lidar / total_sim:.1f} LiDAR sweeps/s (radar included); {cpu:.1f} s CPU = {n_lidar / cpu:.1f} sweeps per "
          f"CPU second; {np.mean(n_points):.0f} LiDAR points per sweep")

    for n_jobs in jobs:
        with tempfile.TemporaryDirectory() as tmp:
            t0 = time.perf_counter()
            c0 = _cpu_seconds()
            generate(cfg, Path(tmp) / "ds", seed=0, progress=False, jobs=n_jobs)
            wall = time.perf_counter() - t0
            cpu = _cpu_seconds() - c0
            files = sorted(p for p in (Path(tmp) / "ds").rglob("*") if p.is_file() and p.name != ".lock")
            size = sum(p.stat().st_size for p in files)
            digest = hashlib.sha256()
            for p in files:
                digest.update(p.relative_to(Path(tmp) / "ds").as_posix().encode() + hashlib.sha256(p.read_bytes()).digest())
        print(f"end to end, --jobs {n_jobs} (generate: plan + simulate + cache + nuScenes writer): {n_lidar} LiDAR sweeps in "
              f"{wall:.1f} s = {n_lidar / wall:.1f} LiDAR sweeps/s wall, {n_lidar / cpu:.1f} per CPU second; {size / 1e6:.0f} MB "
              f"written ({size / n_lidar / 1e6:.2f} MB per LiDAR sweep with its radar sweeps); files digest {digest.hexdigest()[:16]}")


def _cpu_seconds() -> float:
    """CPU time of this process and of its finished children (the worker processes)."""
    t = os.times()
    return t.user + t.system + t.children_user + t.children_system


if __name__ == "__main__":
    main()
