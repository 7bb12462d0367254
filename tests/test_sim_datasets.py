"""Generated datasets: deterministic to the byte, resumable, loaded and evaluated by the nuScenes devkit."""

from __future__ import annotations

import hashlib
import json
from pathlib import Path

import numpy as np
import pytest

from lirafusion.sim import datasets
from lirafusion.sim.datasets import (
    CACHE_DIR_NAME,
    STAMP_NAME,
    SimConfig,
    ensure_dataset,
    generate,
    preset_config,
    with_duration,
)

TINY_SECONDS = 1.0  # two keyframes, eleven LiDAR sweeps per scene


def _tiny_demo(n: int = 1) -> SimConfig:
    return with_duration(preset_config("demo", n_scenes=n), TINY_SECONDS)


def _hashes(root: Path) -> dict[str, str]:
    return {str(p.relative_to(root)): hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(root.rglob("*")) if p.is_file() and p.name != ".lock"}


@pytest.fixture(scope="module")
def tiny(tmp_path_factory) -> Path:
    return generate(_tiny_demo(2), tmp_path_factory.mktemp("tiny"), seed=3, progress=False)


def test_same_seed_gives_byte_identical_files(tiny: Path, tmp_path: Path) -> None:
    again = generate(_tiny_demo(2), tmp_path / "again", seed=3, progress=False)
    a, b = _hashes(tiny), _hashes(again)
    assert any(k.endswith(".pcd.bin") for k in a) and any(k.endswith(".pcd") for k in a)
    assert a == b
    other = generate(_tiny_demo(1), tmp_path / "other", seed=4, progress=False)
    c = _hashes(other)
    shared = set(a) & set(c)
    assert not any(k.endswith(".pcd.bin") for k in shared) or any(a[k] != c[k] for k in shared if k.endswith(".pcd.bin"))
    assert not (tiny / CACHE_DIR_NAME).exists() and (tiny / STAMP_NAME).exists()


def test_parallel_generation_gives_the_same_files(tiny: Path, tmp_path: Path) -> None:
    # Worker processes (spawned) simulate scenes independently; the files must not depend on it.
    parallel = generate(_tiny_demo(2), tmp_path / "parallel", seed=3, progress=False, jobs=2)
    assert _hashes(parallel) == _hashes(tiny)


def test_devkit_loads_renders_and_gives_box_velocities(tiny: Path, tmp_path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    from nuscenes.nuscenes import NuScenes

    nusc = NuScenes("v1.0-mini", dataroot=str(tiny), verbose=False)
    assert [s["name"] for s in nusc.scene] == ["scene-0061", "scene-0103"]
    assert nusc.scene[1]["description"].startswith("Rain, ")  # scene-0103 is a rainy demo scene
    sample = nusc.sample[0]
    for ch, out in (("LIDAR_TOP", "lidar.png"), ("RADAR_FRONT", "radar.png")):
        nusc.render_sample_data(sample["data"][ch], out_path=str(tmp_path / out), verbose=False)
        assert (tmp_path / out).stat().st_size > 10_000
    # box_velocity (from the annotations' positions and timestamps) recovers the simulated speeds.
    vels = [nusc.box_velocity(a) for a in sample["anns"]]
    moving = [v for v, a in zip(vels, sample["anns"])
              if np.isfinite(v).all() and "vehicle.moving" in [nusc.get("attribute", t)["name"]
                                                              for t in nusc.get("sample_annotation", a)["attribute_tokens"]]]
    assert moving, "the first keyframe has moving vehicles with a next annotation"
    speeds = np.linalg.norm(np.array(moving)[:, :2], axis=1)
    assert np.all((speeds > 0.3) & (speeds < 16.0))


def test_box_velocity_matches_the_simulated_agents(tmp_path: Path) -> None:
    from nuscenes.nuscenes import NuScenes

    from lirafusion.data.drive import Drive
    from lirafusion.data.nuscenes_writer import write_dataset
    from lirafusion.sim.scenes import SceneRequest, SceneSimulator

    sim = SceneSimulator(SceneRequest("scene-0061", rain=False, seed=(11,), duration_s=1.5))
    scene = sim.scene(list(sim.sweeps()))
    write_dataset(Drive("v1.0-mini", [scene]), tmp_path, progress=False)
    nusc = NuScenes("v1.0-mini", dataroot=str(tmp_path), verbose=False)
    sample = nusc.get("sample", nusc.scene[0]["first_sample_token"])
    sample = nusc.get("sample", sample["next"])  # a middle keyframe: velocities from both neighbours
    st = sim.scenario.agents.states((sample["timestamp"] - sim.t0_us) * 1e-6)
    errs = []
    for tok in sample["anns"]:
        ann = nusc.get("sample_annotation", tok)
        v = nusc.box_velocity(tok)[:2]
        i = int(np.argmin(np.linalg.norm(st.center - np.array(ann["translation"]), axis=1)))
        errs.append(np.linalg.norm(v - st.velocity[i]))
    errs = np.array(errs)
    assert len(errs) > 10
    assert np.median(errs) < 0.05 and np.percentile(errs, 90) < 0.3


def test_generation_resumes_after_a_crash(tiny: Path, tmp_path: Path, monkeypatch) -> None:
    cfg = _tiny_demo(2)
    real = datasets.simulate_to_cache
    calls: list[str] = []

    def crash_on_second(entry, *args, **kw):
        calls.append(entry.name)
        if len(calls) == 2:
            raise KeyboardInterrupt("killed")
        return real(entry, *args, **kw)

    monkeypatch.setattr(datasets, "simulate_to_cache", crash_on_second)
    with pytest.raises(KeyboardInterrupt):
        generate(cfg, tmp_path / "ds", seed=3, progress=False)
    assert (tmp_path / "ds" / CACHE_DIR_NAME / cfg.scenes[0].name / "DONE").exists()
    calls.clear()
    monkeypatch.setattr(datasets, "simulate_to_cache", lambda e, *a, **k: (calls.append(e.name), real(e, *a, **k)))
    root = generate(cfg, tmp_path / "ds", seed=3, progress=False)
    assert calls == [cfg.scenes[1].name]  # only the unfinished scene was simulated again
    assert _hashes(root) == _hashes(tiny)  # the same files as an uninterrupted run
    # A finished dataset is not generated again.
    calls.clear()
    generate(cfg, root, seed=3, progress=False)
    assert calls == []


def test_official_detection_eval_runs_on_the_bench_val_split(tmp_path: Path) -> None:
    from nuscenes.eval.common.config import config_factory
    from nuscenes.eval.detection.evaluate import DetectionEval
    from nuscenes.eval.detection.utils import category_to_detection_name
    from nuscenes.nuscenes import NuScenes
    from nuscenes.utils.splits import create_splits_scenes

    cfg = with_duration(preset_config("bench", n_scenes=2, seed=0), TINY_SECONDS)
    assert cfg.version == "v1.0-trainval"
    splits = create_splits_scenes()
    assert [e.split for e in cfg.scenes] == ["train", "val"]
    assert cfg.scenes[0].name in splits["train"] and cfg.scenes[1].name in splits["val"]
    root = generate(cfg, tmp_path / "bench", seed=0, progress=False)
    nusc = NuScenes("v1.0-trainval", dataroot=str(root), verbose=False)
    # Predictions = the ground truth: the official evaluation must score them (near) perfectly.
    results = {}
    val_scene = next(s for s in nusc.scene if s["name"] in splits["val"])
    tok = val_scene["first_sample_token"]
    while tok:
        sample = nusc.get("sample", tok)
        boxes = []
        for a in sample["anns"]:
            ann = nusc.get("sample_annotation", a)
            name = category_to_detection_name(ann["category_name"])
            if name is None or ann["num_lidar_pts"] + ann["num_radar_pts"] == 0:
                continue  # the evaluation drops ground truth without points
            attrs = [nusc.get("attribute", t)["name"] for t in ann["attribute_tokens"]]
            v = nusc.box_velocity(a)[:2]
            boxes.append({"sample_token": tok, "translation": ann["translation"], "size": ann["size"],
                          "rotation": ann["rotation"], "velocity": [float(x) if np.isfinite(x) else 0.0 for x in v],
                          "detection_name": name, "detection_score": 1.0,
                          "attribute_name": attrs[0] if attrs else ""})
        results[tok] = boxes
        tok = sample["next"]
    res_path = tmp_path / "results.json"
    res_path.write_text(json.dumps({"meta": {"use_camera": False, "use_lidar": True, "use_radar": True,
                                             "use_map": False, "use_external": False}, "results": results}))
    ev = DetectionEval(nusc, config_factory("detection_cvpr_2019"), str(res_path), eval_set="val",
                       output_dir=str(tmp_path / "eval"), verbose=False)
    metrics, _ = ev.evaluate()
    summary = metrics.serialize()
    present = {b.detection_name for b in ev.gt_boxes.all}  # classes left after the range / point filters
    assert "car" in present, summary["mean_dist_aps"]
    assert all(summary["mean_dist_aps"][c] > 0.95 for c in present), summary["mean_dist_aps"]


def test_presets_follow_the_devkit_splits_and_rain_shares() -> None:
    from nuscenes.utils.splits import create_splits_scenes

    splits = create_splits_scenes()
    bench = preset_config("bench")
    train = [e for e in bench.scenes if e.split == "train"]
    val = [e for e in bench.scenes if e.split == "val"]
    assert all(e.name in splits["train"] for e in train) and all(e.name in splits["val"] for e in val)
    assert sum(e.rain for e in val) / len(val) >= 0.25  # enough rainy val frames for the weather table
    assert 0.1 < sum(e.rain for e in train) / len(train) < 0.3
    assert preset_config("bench", seed=0) == preset_config("bench", seed=0)
    assert preset_config("bench", seed=1) != preset_config("bench", seed=0)
    demo = preset_config("demo")
    assert demo.version == "v1.0-mini" and any(e.rain for e in demo.scenes)
    assert all(e.name in splits["mini_train"] + splits["mini_val"] for e in demo.scenes)
    assert len({e.location for e in demo.scenes}) == len(demo.scenes)  # one map per scene
    with pytest.raises(ValueError, match="at most"):
        preset_config("bench", n_scenes=5000)


def test_ensure_dataset_generates_once_into_the_data_home(tmp_path: Path, monkeypatch) -> None:
    monkeypatch.setenv(datasets.DATA_ENV, str(tmp_path))
    monkeypatch.setattr(datasets, "preset_config", lambda name, n_scenes=None, seed=0: _tiny_demo(1))
    root, version = ensure_dataset("demo", progress=False)
    assert version == "v1.0-mini" and root == tmp_path / "demo" and (root / "v1.0-mini" / "scene.json").exists()
    stamp = (root / STAMP_NAME).read_text()
    calls = []
    monkeypatch.setattr(datasets, "generate", lambda *a, **k: calls.append(a))
    assert ensure_dataset("demo", progress=False) == (root, version)
    assert calls == [] and (root / STAMP_NAME).read_text() == stamp


def test_foreign_dataset_folder_is_refused(tmp_path: Path) -> None:
    (tmp_path / "v1.0-mini").mkdir()
    with pytest.raises(Exception, match="did not write"):
        generate(_tiny_demo(1), tmp_path, seed=0, progress=False)


def test_cli_registers_simulate(tmp_path: Path, monkeypatch) -> None:
    from commands import build_parser

    parser = build_parser()
    args = parser.parse_args(["simulate", "--preset", "bench", "--out", str(tmp_path), "--seed", "5", "--scenes", "10", "-v"])
    assert (args.preset, args.seed, args.scenes, args.verbose) == ("bench", 5, 10, True)
    seen = {}
    monkeypatch.setattr(datasets, "generate", lambda cfg, out, seed, **kw: seen.update(cfg=cfg, out=out, seed=seed) or Path(out))
    assert args.func(args) == 0
    assert seen["seed"] == 5 and len(seen["cfg"].scenes) == 10 and seen["cfg"].version == "v1.0-trainval"
    for bad in (["--preset", "nope"], ["--jobs", "0"], ["--jobs", "two"]):
        with pytest.raises(SystemExit):
            parser.parse_args(["simulate", *bad, "--out", str(tmp_path)])


_ORPHAN_SCRIPT = """
import os, sys, time
import multiprocessing as mp
from concurrent.futures import ProcessPoolExecutor
from lirafusion.sim.datasets import _die_with_parent

if __name__ == "__main__":
    pool = ProcessPoolExecutor(1, mp_context=mp.get_context("spawn"), initializer=_die_with_parent)
    print(pool.submit(os.getpid).result(), flush=True)
    pool.submit(time.sleep, 120)
    time.sleep(120)
"""


def test_killed_parallel_simulation_leaves_no_orphaned_worker(tmp_path: Path) -> None:
    import os
    import signal
    import subprocess
    import sys
    import time

    script = tmp_path / "parent.py"
    script.write_text(_ORPHAN_SCRIPT)
    parent = subprocess.Popen([sys.executable, str(script)], stdout=subprocess.PIPE, text=True)
    try:
        worker = int(parent.stdout.readline())
        os.kill(parent.pid, signal.SIGKILL)  # as a user's kill -9 or an OOM kill: no cleanup runs
        parent.wait(10)
        deadline = time.monotonic() + 20
        while time.monotonic() < deadline:
            try:
                os.kill(worker, 0)
            except ProcessLookupError:
                return
            time.sleep(0.1)
        os.kill(worker, signal.SIGKILL)
        pytest.fail(f"worker {worker} outlived its killed parent")
    finally:
        parent.kill()
