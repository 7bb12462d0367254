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

This machine's speed drifts by tens of per cent within a minute (both trees move alike), so two runs
back to back can mislead. `--ab OLD_TREE --rounds N` interleaves the sensor simulation alone in two
long-lived child processes, one per tree: per round the old tree's, then this tree's (the same
scenes, one thread, planned outside the timing), after one warm-up round; it prints each round's
rates and the median of the per-round ratios, which drift mostly cancels out of:

    .venv/bin/python benchmarks/bench_simulator.py --ab /tmp/sim-before --rounds 6

`--stages` prints instead where the sensor simulation's time goes: ms per LiDAR sweep (with its radar
sweeps) by stage, one thread, planned and Embree's static hierarchy built outside the timing. The
stages are the simulator's own functions, wrapped here for the run (the library has no timers, so a
normal run pays nothing); each stage is its own time, the stages it calls apart:

    .venv/bin/python benchmarks/bench_simulator.py --stages --seconds 5 --scenes 2

With `--unwrapped` the same loop runs with nothing wrapped: its total and its sweeps' digest (the same)
show what the wrapping costs.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--seconds", type=float, default=5.0, help="scene length (s); 20 LiDAR sweeps per second")
    ap.add_argument("--scenes", type=int, default=2, help="demo scenes to simulate (the second is rainy)")
    ap.add_argument("--jobs", default="1,2", help="comma-separated worker counts for the end-to-end runs")
    ap.add_argument("--ab", type=Path, metavar="OLD_TREE",
                    help="interleave the sensor simulation of OLD_TREE (a checkout) and this tree, --rounds times")
    ap.add_argument("--rounds", type=int, default=6, help="rounds of --ab (each: old, then this tree)")
    ap.add_argument("--stages", action="store_true",
                    help="print the sensor simulation's ms per LiDAR sweep by stage (and nothing else)")
    ap.add_argument("--unwrapped", action="store_true", help="with --stages: wrap nothing (the timers' cost)")
    ap.add_argument("--sensor-only", action="store_true", help=argparse.SUPPRESS)  # one --ab child
    args = ap.parse_args()
    jobs = [int(j) for j in args.jobs.split(",") if j.strip()]
    if not jobs or min(jobs) < 1:
        ap.error(f"--jobs: expected positive integers separated by commas, got {args.jobs!r}")
    if args.ab is not None:
        if not (args.ab / "lirafusion" / "__init__.py").is_file():
            ap.error(f"--ab: {args.ab} is not a checkout of this repository (no lirafusion/__init__.py)")
        if args.rounds < 1:
            ap.error(f"--rounds: expected a positive integer, got {args.rounds}")
        _interleave(args.ab, args.rounds, args.seconds, args.scenes)
        return
    if args.unwrapped and not args.stages:
        ap.error("--unwrapped: only with --stages")
    if args.stages:
        _stages(args.seconds, args.scenes, wrapped=not args.unwrapped)
        return
    if args.sensor_only:
        import lirafusion

        tree = str(Path(lirafusion.__file__).resolve().parent.parent)
        for _ in sys.stdin:  # one sensor simulation per line from the --ab parent
            n_lidar, wall, cpu = _sensor_simulation(args.seconds, args.scenes)
            print(json.dumps({"tree": tree, "lidar_sweeps": n_lidar, "wall_s": wall, "cpu_s": cpu}), flush=True)
        return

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


def _sensor_simulation(seconds: float, scenes: int) -> tuple[int, float, float]:
    """LiDAR sweeps, wall and CPU seconds of the sensor simulation alone (sweeps and annotations) of the demo
    scenes, one thread; only APIs that older trees have too (--ab runs it against them)."""
    import cv2
    import open3d as o3d
    from threadpoolctl import threadpool_limits

    from lirafusion.data.sensors import LIDAR_CHANNEL
    from lirafusion.sim.datasets import preset_config, scene_seed, with_duration
    from lirafusion.sim.scenes import SceneRequest, SceneSimulator

    cfg = with_duration(preset_config("demo", n_scenes=scenes), seconds)
    threadpool_limits(1)
    cv2.setNumThreads(1)
    n_lidar, wall, cpu = 0, 0.0, 0.0
    for e in cfg.scenes:
        sim = SceneSimulator(SceneRequest(e.name, e.rain, scene_seed(0, e.name), cfg.duration_s, e.location))
        # Embree builds the static scene's hierarchy on its first query: here, outside the timing, as the
        # cast-only pass before the bench's own sensor-simulation figure does.
        if sim.caster._static_scene is not None:
            sim.caster._static_scene.cast_rays(o3d.core.Tensor(np.zeros((1, 6), np.float32)), nthreads=1)
        t0, c0 = time.perf_counter(), time.process_time()
        n_lidar += sum(sw.channel == LIDAR_CHANNEL for sw in sim.sweeps())
        sim.annotations()
        wall += time.perf_counter() - t0
        cpu += time.process_time() - c0
    return n_lidar, wall, cpu


class _StageTimer:
    """Wraps functions so that each call adds its own time (less that of the wrapped calls inside it) to
    its stage; `unwrap` puts the originals back."""

    def __init__(self) -> None:
        self.ms: dict[str, float] = {}
        self.on = False  # timing only while on (not while a scene is planned)
        self._stack: list[list] = []  # [stage, time of wrapped calls inside]
        self._undo: list[tuple[object, str, object]] = []

    def wrap(self, owner: object, name: str, stage) -> None:
        """Time `owner.name` under `stage`: a name, or f(args, enclosing stage) -> name. Missing: skipped
        (an older tree run through PYTHONPATH may lack a function)."""
        orig = owner.__dict__.get(name) if isinstance(owner, type) else getattr(owner, name, None)
        if orig is None:
            return
        is_static = isinstance(orig, staticmethod)
        fn = orig.__func__ if is_static else orig
        timer = self

        def timed(*args, **kwargs):
            if not timer.on:
                return fn(*args, **kwargs)
            label = stage if isinstance(stage, str) else stage(args, timer._stack[-1][0] if timer._stack else "")
            frame = [label, 0.0]
            timer._stack.append(frame)
            t0 = time.perf_counter()
            try:
                return fn(*args, **kwargs)
            finally:
                dt = time.perf_counter() - t0
                timer._stack.pop()
                timer.ms[label] = timer.ms.get(label, 0.0) + 1e3 * (dt - frame[1])
                if timer._stack:
                    timer._stack[-1][1] += dt

        setattr(owner, name, staticmethod(timed) if is_static else timed)
        self._undo.append((owner, name, orig))

    def unwrap(self) -> None:
        for owner, name, orig in reversed(self._undo):
            setattr(owner, name, orig)
        self._undo.clear()


def _stages(seconds: float, scenes: int, wrapped: bool = True) -> None:
    """The sensor simulation (sweeps and annotations) of the demo scenes, one thread, by stage."""
    import cv2
    import open3d as o3d
    from threadpoolctl import threadpool_limits

    import lirafusion
    from lirafusion.data.sensors import LIDAR_CHANNEL
    from lirafusion.sim import agents, lidar, mesh_cast, radar, scenes as scenes_mod, world
    from lirafusion.sim.datasets import preset_config, scene_seed, with_duration

    cfg = with_duration(preset_config("demo", n_scenes=scenes), seconds)
    threadpool_limits(1)
    cv2.setNumThreads(1)
    print(f"simulator: {Path(lirafusion.__file__).parent.parent}")
    print(f"sensor simulation by stage, one thread, {scenes} demo scenes of {seconds:.1f} s")
    timer = _StageTimer()
    if not wrapped:
        timer.wrap = lambda *a: None
    sim_cls, caster, lid, rad = scenes_mod.SceneSimulator, mesh_cast.MeshCaster, lidar.Lidar, radar.Radar
    timer.wrap(o3d.t.geometry.RaycastingScene, "cast_rays",
               lambda a, up: {"static hits: keeping the nearer": "Embree, static scene",
                              "agents' hits: keeping the nearer": "Embree, agents' scene (its hierarchy built on the "
                                                                   "first query) and cast"}.get(up, "Embree, other casts"))
    # _cast_one(self, scene, rays, dirs, t_best, tri_best, cos, from_static, is_static, ...)
    timer.wrap(caster, "_cast_one", lambda a, up: "static hits: keeping the nearer" if a[8] else "agents' hits: keeping the nearer")
    stages = (  # (owner, function, stage): each function's own time goes to its stage
        (mesh_cast, "_scene", "agents' scene: triangles handed to Embree"),
        (caster, "_on_height_field", "height field (fixed-point steps)"),
        (caster, "static_clearance", "body rays' closest-point query"),
        (caster, "cast", "the caster's bookkeeping (ground plane, materials, range)"),
        (world.GroundMap, "lookup", "ground material lookup"),
        (lid, "_rays_reaching", "rays reaching the agents"),
        (lid, "_static_rays", "body rays left out of the static cast"),
        (lid, "returns", "returns() (detection, noise, rain, points)"),
        (lid, "sweep_rolling", "LiDAR sweep's own bookkeeping (rays, frames, motion)"),
        (sim_cls, "_agent_meshes", "agent meshes posed per sweep"),
        (sim_cls, "_column_poses", "column poses (rolling shutter)"),
        (agents.AgentSet, "states_at", "agent states"),
        (sim_cls, "_on_ground_all", "agent states"),
        (scenes_mod, "object_targets_batch", "radar: object targets"),
        (scenes_mod, "static_targets_batch", "radar: static targets"),
        (scenes_mod, "ghost_targets_batch", "radar: ghost targets"),
        (scenes_mod, "clutter_targets", "radar: road clutter"),
        (rad, "draws", "radar: random draws"),
        (radar, "segments_blocked_batch", "radar: occlusion pairs"),
        (rad, "sweep_batch", "radar: detection, cells, points"),
        (sim_cls, "_radar_sweeps", "radar: views and target lists"),
        (sim_cls, "_visibility", "keyframes: visibility probes"),
        (sim_cls, "annotations", "annotations"),
    )
    for owner, name, label in stages:
        timer.wrap(owner, name, label)
    total, n_lidar, n_radar = 0.0, 0, 0
    digest = hashlib.sha256()
    try:
        for e in cfg.scenes:
            sim = sim_cls(scenes_mod.SceneRequest(e.name, e.rain, scene_seed(0, e.name), cfg.duration_s, e.location))
            if sim.caster._static_scene is not None:  # Embree builds the static hierarchy on its first query
                sim.caster._static_scene.cast_rays(o3d.core.Tensor(np.zeros((1, 6), np.float32)), nthreads=1)
            timer.on = True
            it = sim.sweeps()
            while True:
                t0 = time.perf_counter()
                sw = next(it, None)
                total += time.perf_counter() - t0
                if sw is None:
                    break
                n_lidar += sw.channel == LIDAR_CHANNEL
                n_radar += sw.channel != LIDAR_CHANNEL
                digest.update(np.ascontiguousarray(sw.points).tobytes())
            t0 = time.perf_counter()
            sim.annotations()
            total += time.perf_counter() - t0
            timer.on = False
    finally:
        timer.unwrap()
    per = 1e3 / n_lidar
    rest = 1e3 * total - sum(timer.ms.values())
    rows = sorted(timer.ms.items(), key=lambda kv: -kv[1]) + [("the rest (the sweeps() loop: poses, keyframe records)", rest)]
    print(f"{n_lidar} LiDAR + {n_radar} radar sweeps in {total:.2f} s: {total * per:.1f} ms per LiDAR sweep in all "
          f"({n_lidar / total:.1f} sweeps/s); sweeps digest {digest.hexdigest()[:16]}")
    print("| stage | ms per LiDAR sweep | share |")
    print("| --- | --- | --- |")
    for label, ms in rows:
        print(f"| {label} | {ms / n_lidar:.2f} | {100 * ms / (1e3 * total):.1f} % |")


def _interleave(old_tree: Path, rounds: int, seconds: float, scenes: int) -> None:
    """Alternate the old tree and this one, each in its own long-lived child process (imports and warm-up
    paid once), so each round's ratio sees the same drift of the machine's speed."""
    this_tree = Path(__file__).resolve().parent.parent
    trees = {"old": old_tree.resolve(), "this": this_tree}
    print(f"sensor simulation, one thread, {scenes} demo scenes of {seconds:.1f} s; old: {trees['old']}, this: {this_tree}")
    children = {}
    for name, tree in trees.items():
        env = dict(os.environ, PYTHONPATH=str(tree))
        children[name] = subprocess.Popen([sys.executable, str(Path(__file__).resolve()), "--sensor-only", "--seconds",
                                           str(seconds), "--scenes", str(scenes)], env=env, cwd=tree, text=True,
                                          stdin=subprocess.PIPE, stdout=subprocess.PIPE)
    rates: dict[str, list[float]] = {"old": [], "this": []}
    try:
        for r in range(rounds + 1):  # round 0 warms both up (first imports, caches) and is not counted
            for name, tree in trees.items():
                child = children[name]
                child.stdin.write("run\n")
                child.stdin.flush()
                res = json.loads(child.stdout.readline())
                if Path(res["tree"]) != tree:
                    raise SystemExit(f"--ab: the child for {tree} imported lirafusion from {res['tree']}")
                if r:
                    rates[name].append(res["lidar_sweeps"] / res["wall_s"])
            if r:
                print(f"round {r}: old {rates['old'][-1]:.1f}, this {rates['this'][-1]:.1f} LiDAR sweeps/s "
                      f"(x{rates['this'][-1] / rates['old'][-1]:.3f})")
    finally:
        for child in children.values():
            child.stdin.close()
            child.wait()
    ratio = np.median(np.array(rates["this"]) / np.array(rates["old"]))
    print(f"median: old {np.median(rates['old']):.1f}, this {np.median(rates['this']):.1f} LiDAR sweeps/s; "
          f"median per-round ratio x{ratio:.3f} ({1e3 / np.median(rates['old']):.1f} -> {1e3 / np.median(rates['this']):.1f} ms a sweep)")
    # Other work only ever slows a run down, so each tree's best round is its least disturbed one.
    best_old, best_this = max(rates["old"]), max(rates["this"])
    print(f"best round: old {best_old:.1f}, this {best_this:.1f} LiDAR sweeps/s (x{best_this / best_old:.3f}; "
          f"{1e3 / best_old:.1f} -> {1e3 / best_this:.1f} ms a sweep)")


def _cpu_seconds() -> float:
    """CPU time of this process and of its finished children (the worker processes)."""
    t = os.times()
    return t.user + t.system + t.children_user + t.children_system


if __name__ == "__main__":
    main()
