"""Simulator throughput: LiDAR sweeps per second, with the radars and the writing included.

    .venv/bin/python benchmarks/bench_simulator.py [--seconds 5] [--scenes 2]

Prints, for scenes of the demo preset: the time to plan a scene (world + traffic), the LiDAR ray
casting alone, the whole sensor simulation (LiDAR + the five radars at 13 Hz + annotation counting),
and the end-to-end rate of `generate` (simulation, per-scene cache, nuScenes writer). Rates are
given per wall second and per CPU second of this process: on a shared machine the wall rate falls
with the other jobs' load, the CPU rate does not (the simulator is single-threaded numpy).
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

import numpy as np


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--seconds", type=float, default=5.0, help="scene length (s); 20 LiDAR sweeps per second")
    ap.add_argument("--scenes", type=int, default=2, help="demo scenes to simulate (the second is rainy)")
    args = ap.parse_args()

    from lirafusion.data.sensors import LIDAR_CHANNEL
    from lirafusion.geometry import transform_matrix, yaw_to_quaternion
    from lirafusion.sim.datasets import generate, preset_config, scene_seed, with_duration
    from threadpoolctl import threadpool_limits
    from lirafusion.sim.scenes import SceneRequest, SceneSimulator

    cfg = with_duration(preset_config("demo", n_scenes=args.scenes), args.seconds)
    print(f"demo scenes: {[e.name + (' (rain)' if e.rain else '') for e in cfg.scenes]}, {args.seconds:.1f} s each")

    plan_t, cast_t, sim_t, sim_cpu, n_lidar, n_radar, n_points = [], [], [], [], 0, 0, []
    # One thread, as each worker process of `generate` runs (Open3D's OpenMP and BLAS would otherwise
    # spin a second core on this one process).
    limit = threadpool_limits(1)
    for e in cfg.scenes:
        t0 = time.perf_counter()
        sim = SceneSimulator(SceneRequest(e.name, e.rain, scene_seed(0, e.name), cfg.duration_s, e.location))
        plan_t.append(time.perf_counter() - t0)
        # Ray casting alone (agent meshes posed per sweep + Embree casts of every column from its own
        # pose), at the ego's poses of the LiDAR sweeps.
        sc = sim.scenario
        casts = 0
        t0 = time.perf_counter()
        dirs = sim.lidar.dirs
        col = np.repeat(np.arange(sim.lidar.grid.n_cols), sim.lidar.grid.n_rows)
        for ev in sim.events:
            if ev.channel != LIDAR_CHANNEL:
                continue
            t = (ev.t_us - sim.t0_us) * 1e-6
            xy, yaw, _, _ = sc.ego_pose(t)
            s2w = transform_matrix([xy[0], xy[1], 0.0], yaw_to_quaternion(yaw)) @ sim.mount_tf[LIDAR_CHANNEL]
            mesh, _, _ = sim._agent_meshes(sc.agents.states(t), s2w)
            poses = sim._column_poses(t)
            d = np.einsum("rij,rj->ri", poses[col, :3, :3].astype(np.float32), dirs)
            sim.caster.cast(poses[col, :3, 3], d, mesh, sim.lidar.spec.max_range_m)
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
    total_sim = sum(sim_t)
    print(f"plan a scene (world raster, structure, traffic): {np.mean(plan_t):.2f} s")
    print(f"LiDAR ray casting alone (agent meshes + Embree, rolling shutter): {1e3 * np.mean(cast_t):.1f} ms per sweep (32 x 1084 rays)")
    cpu = sum(sim_cpu)
    print(f"sensor simulation, one process, one thread: {n_lidar} LiDAR + {n_radar} radar sweeps in {total_sim:.1f} s wall = "
          f"{n_lidar / total_sim:.1f} LiDAR sweeps/s (radar included); {cpu:.1f} s CPU = {n_lidar / cpu:.1f} sweeps per "
          f"CPU second; {np.mean(n_points):.0f} LiDAR points per sweep")

    with tempfile.TemporaryDirectory() as tmp:
        t0 = time.perf_counter()
        c0 = time.process_time()
        generate(cfg, Path(tmp) / "ds", seed=0, progress=False)
        wall = time.perf_counter() - t0
        cpu = time.process_time() - c0
        size = sum(p.stat().st_size for p in (Path(tmp) / "ds").rglob("*") if p.is_file())
    print(f"end to end (generate: plan + simulate + cache + nuScenes writer): {n_lidar} LiDAR sweeps in {wall:.1f} s = "
          f"{n_lidar / wall:.1f} LiDAR sweeps/s wall, {n_lidar / cpu:.1f} per CPU second; {size / 1e6:.0f} MB written ({size / n_lidar / 1e6:.2f} MB per LiDAR sweep "
          f"with its radar sweeps)")


if __name__ == "__main__":
    main()
