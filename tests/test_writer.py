"""The nuScenes writer: what it writes loads in the devkit and reads back as the Drive it came from."""

from __future__ import annotations

import hashlib
import json
import re
from dataclasses import replace
from pathlib import Path
from types import SimpleNamespace

import matplotlib.pyplot as plt
import numpy as np
import pytest
from drive_factory import TRACKS, ego_pose_at, make_tiny_drive, track_velocity, write_tiny_dataset
from nuscenes.nuscenes import NuScenes
from nuscenes.utils.data_classes import LidarPointCloud, RadarPointCloud
from nuscenes.utils.map_mask import MapMask
from PIL import Image

from lirafusion.data import nuscenes_writer
from lirafusion.data.nuscenes_frames import NuScenesFrames
from lirafusion.data.nuscenes_writer import ALL_TABLES, MAP_RESOLUTION_M, make_token, plan_dataset, write_dataset
from lirafusion.data.pointfiles import RADAR_FIELD_NAMES, read_lidar_bin, read_radar_pcd
from lirafusion.data.sensors import LIDAR_CHANNEL, RADAR_CHANNELS
from lirafusion.errors import DatasetError

VERSION = "v1.0-mini"
TOKEN = re.compile(r"^[0-9a-f]{32}$")
N_KEYS = 3
ALL_STATES = list(range(-128, 128))  # keep every radar return when reading with the devkit


@pytest.fixture(scope="module")
def written(tmp_path_factory):
    # Three scenes: two share a location (and so a map), the second is rainy.
    return write_tiny_dataset(tmp_path_factory.mktemp("writer"), n_scenes=3, n_keyframes=N_KEYS, rain_scene=1)


@pytest.fixture(scope="module")
def nusc(written):
    dataroot, _ = written
    return NuScenes(version=VERSION, dataroot=str(dataroot), verbose=False)


def _sweep_index(drive):
    """(scene name, channel, timestamp) -> Sweep."""
    return {(s.name, w.channel, w.timestamp): w for s in drive.scenes for w in s.sweeps}


def _scene_name(nusc, sd):
    return nusc.get("scene", nusc.get("sample", sd["sample_token"])["scene_token"])["name"]


def _small_drive(**kw):
    kw.setdefault("n_keyframes", 2)
    return make_tiny_drive(lidar_points=60, radar_points=6, **kw)


def _hashes(root: Path) -> dict[str, str]:
    return {str(p.relative_to(root)): hashlib.sha256(p.read_bytes()).hexdigest() for p in sorted(root.rglob("*")) if p.is_file()}


# ----- the folder and its tables -----


def test_loads_with_every_table(written, nusc):
    dataroot, drive = written
    for name in ALL_TABLES:
        table = json.loads((dataroot / VERSION / f"{name}.json").read_text())
        assert isinstance(table, list) and table, name
    n_sweeps = sum(len(s.sweeps) for s in drive.scenes)
    assert len(nusc.sample_data) == len(nusc.ego_pose) == n_sweeps
    assert len(nusc.sample) == 3 * N_KEYS and len(nusc.scene) == len(nusc.log) == 3
    assert len(nusc.calibrated_sensor) == 3 * 6
    assert len(nusc.sample_annotation) == sum(len(a) for s in drive.scenes for a in s.annotations)
    assert len(nusc.instance) == 3 * len(TRACKS)
    # The vocabulary is the real one, byte for byte.
    for name in ("attribute", "category", "sensor", "visibility"):
        assert (dataroot / VERSION / f"{name}.json").read_bytes() == (nuscenes_writer.TABLES_DIR / f"{name}.json").read_bytes()
    assert not list(dataroot.glob(".*"))  # no partial folders left


def test_tokens_are_valid_and_unique(nusc):
    for name in ALL_TABLES:
        table = getattr(nusc, name)
        tokens = [r["token"] for r in table]
        assert len(set(tokens)) == len(tokens), name
        for rec in table:
            for field, value in rec.items():
                if field == "visibility_token" or (name == "visibility" and field == "token"):
                    assert value in {"1", "2", "3", "4"}
                elif field in ("token", "prev", "next") or field.endswith("_token"):
                    assert value == "" and field in ("prev", "next") or TOKEN.match(value), (name, field, value)
                elif field.endswith("_tokens"):
                    assert all(TOKEN.match(v) for v in value), (name, field)
    assert TOKEN.match(make_token("v", "scene", 3)) and make_token("a", 1) == make_token("a", "1")


def test_scenes_logs_samples(written, nusc):
    _, drive = written
    for scene, rec in zip(drive.scenes, nusc.scene):
        assert rec["name"] == scene.name and rec["description"] == scene.description and rec["nbr_samples"] == N_KEYS
        log = nusc.get("log", rec["log_token"])
        assert (log["vehicle"], log["date_captured"], log["location"]) == (scene.vehicle, scene.date_captured, scene.location)
        tok, stamps = rec["first_sample_token"], []
        while tok:
            s = nusc.get("sample", tok)
            assert s["scene_token"] == rec["token"]
            stamps.append(s["timestamp"])
            last, tok = tok, s["next"]
        assert last == rec["last_sample_token"] and stamps == scene.keyframe_timestamps
        assert set(nusc.get("sample", rec["first_sample_token"])["data"]) == {LIDAR_CHANNEL, *RADAR_CHANNELS}
    assert nusc.scene[1]["description"].startswith("Rain, ") and not nusc.scene[0]["description"].startswith("Rain")


def test_sample_data_records(written, nusc):
    _, drive = written
    index = _sweep_index(drive)
    pattern = re.compile(r"^(samples|sweeps)/([A-Z_]+)/(.+)__([A-Z_]+)__(\d+)(\.pcd\.bin|\.pcd)$")
    for sd in nusc.sample_data:
        m = pattern.match(sd["filename"])
        assert m, sd["filename"]
        folder, ch1, logfile, ch2, ts, suffix = m.groups()
        assert ch1 == ch2 == sd["channel"] and int(ts) == sd["timestamp"]
        assert (folder == "samples") == sd["is_key_frame"]
        assert suffix == (".pcd.bin" if sd["channel"] == LIDAR_CHANNEL else ".pcd")
        assert sd["fileformat"] == "pcd" and sd["width"] == 0 and sd["height"] == 0
        pose = nusc.get("ego_pose", sd["ego_pose_token"])
        sweep = index[(_scene_name(nusc, sd), sd["channel"], sd["timestamp"])]
        assert pose["timestamp"] == sd["timestamp"]
        np.testing.assert_array_equal(pose["translation"], sweep.ego_pose.translation)
        np.testing.assert_array_equal(pose["rotation"], sweep.ego_pose.rotation)
        cs = nusc.get("calibrated_sensor", sd["calibrated_sensor_token"])
        scene = nusc.get("scene", nusc.get("sample", sd["sample_token"])["scene_token"])
        assert logfile == nusc.get("log", scene["log_token"])["logfile"]
        assert len(cs["translation"]) == 3 and len(cs["rotation"]) == 4


def test_channel_chains_and_sample_tokens(written, nusc):
    """prev/next per channel in time order; sample_token = the next keyframe at or after, else the last sample."""
    _, drive = written
    for scene_rec, scene in zip(nusc.scene, drive.scenes):
        samples = [nusc.get("sample", scene_rec["first_sample_token"])]
        while samples[-1]["next"]:
            samples.append(nusc.get("sample", samples[-1]["next"]))
        for channel in (LIDAR_CHANNEL, *RADAR_CHANNELS):
            chain = [nusc.get("sample_data", samples[0]["data"][channel])]
            while chain[0]["prev"]:
                chain.insert(0, nusc.get("sample_data", chain[0]["prev"]))
            while chain[-1]["next"]:
                chain.append(nusc.get("sample_data", chain[-1]["next"]))
            assert len(chain) == sum(w.channel == channel for w in scene.sweeps)
            stamps = [sd["timestamp"] for sd in chain]
            assert stamps == sorted(stamps) and len(set(stamps)) == len(stamps)
            for a, b in zip(chain, chain[1:]):
                assert a["next"] == b["token"] and b["prev"] == a["token"]
            keys = [i for i, sd in enumerate(chain) if sd["is_key_frame"]]
            assert [chain[i]["token"] for i in keys] == [s["data"][channel] for s in samples]
            for i, sd in enumerate(chain):
                later = [k for k in keys if k >= i]
                want = samples[keys.index(later[0])] if later else samples[-1]
                assert sd["sample_token"] == want["token"], (channel, i)
        lidar = [w for w in scene.sweeps if w.channel == LIDAR_CHANNEL]
        assert lidar[0].keyframe == 0  # the first keyframe has no earlier LiDAR sweep


def test_track_chains(written, nusc):
    _, drive = written
    for inst in nusc.instance:
        chain, tok = [], inst["first_annotation_token"]
        while tok:
            ann = nusc.get("sample_annotation", tok)
            assert ann["instance_token"] == inst["token"]
            chain.append(ann)
            tok = ann["next"]
        assert len(chain) == inst["nbr_annotations"] and chain[-1]["token"] == inst["last_annotation_token"]
        assert chain[0]["prev"] == ""
        for a, b in zip(chain, chain[1:]):
            assert b["prev"] == a["token"]
            assert nusc.get("sample", b["sample_token"])["timestamp"] > nusc.get("sample", a["sample_token"])["timestamp"]
    by_name = {c["name"]: c["token"] for c in nusc.category}
    for spec in TRACKS:
        insts = [i for i in nusc.instance if i["category_token"] == by_name[spec.category]]
        assert len(insts) == 3 and all(i["nbr_annotations"] == (1 if spec.keyframes else N_KEYS) for i in insts)


def test_annotations_match_drive(written, nusc):
    _, drive = written
    attr = {a["token"]: a["name"] for a in nusc.attribute}
    for scene_rec, scene in zip(nusc.scene, drive.scenes):
        tok, k = scene_rec["first_sample_token"], 0
        while tok:
            sample = nusc.get("sample", tok)
            recs = sorted((nusc.get("sample_annotation", t) for t in sample["anns"]), key=lambda r: r["translation"])
            anns = sorted(scene.annotations[k], key=lambda a: list(a.translation))
            assert len(recs) == len(anns)
            for rec, ann in zip(recs, anns):
                assert rec["category_name"] == ann.category
                np.testing.assert_array_equal(rec["translation"], ann.translation)
                np.testing.assert_array_equal(rec["size"], ann.size)
                np.testing.assert_array_equal(rec["rotation"], ann.rotation)
                assert [attr[t] for t in rec["attribute_tokens"]] == ([] if ann.attribute is None else [ann.attribute])
                assert rec["visibility_token"] == str(ann.visibility)
                assert (rec["num_lidar_pts"], rec["num_radar_pts"]) == (ann.num_lidar_pts, ann.num_radar_pts)
            tok, k = sample["next"], k + 1
    assert {r["category_name"] for r in nusc.sample_annotation} >= {"animal", "vehicle.car", "movable_object.barrier"}


def test_box_velocity_is_the_drives(nusc):
    by_cat = {c["token"]: c["name"] for c in nusc.category}
    spec_of = {t.category: t for t in TRACKS}
    n_nan = 0
    for ann in nusc.sample_annotation:
        spec = spec_of[by_cat[nusc.get("instance", ann["instance_token"])["category_token"]]]
        want = track_velocity(spec.track_id, N_KEYS)
        got = nusc.box_velocity(ann["token"])
        if np.isnan(want).all():
            assert np.isnan(got).all()
            n_nan += 1
        else:
            # The devkit turns µs stamps into seconds since 1970 (float64 ulp ~2e-7 s over 0.5 s): ~1e-6 m/s.
            np.testing.assert_allclose(got, want, atol=1e-5)
    assert n_nan == 3  # the single-annotation track of each scene


def test_devkit_interpolates_boxes_for_sweeps(written, nusc):
    """get_boxes on an intermediate sweep interpolates between its sample and the one before: the truth."""
    _, drive = written
    t0 = drive.scenes[0].keyframe_timestamps[0]
    sample = nusc.get("sample", nusc.scene[0]["first_sample_token"])
    sd = nusc.get("sample_data", nusc.get("sample_data", sample["data"][LIDAR_CHANNEL])["next"])  # 50 ms after keyframe 0
    assert not sd["is_key_frame"]
    car = next(t for t in TRACKS if t.category == "vehicle.car")
    boxes = [b for b in nusc.get_boxes(sd["token"]) if b.name == "vehicle.car"]
    t = (sd["timestamp"] - t0) * 1e-6
    want = [120.0 + car.offset_xy[0] + car.velocity_xy[0] * t, 150.0 + car.offset_xy[1] + car.velocity_xy[1] * t]
    np.testing.assert_allclose(boxes[0].center[:2], want, atol=1e-6)


# ----- point files -----


def test_points_read_back_exactly(written, nusc):
    dataroot, drive = written
    index = _sweep_index(drive)
    n_radar = 0
    for sd in nusc.sample_data:
        sweep = index[(_scene_name(nusc, sd), sd["channel"], sd["timestamp"])]
        path = str(dataroot / sd["filename"])
        if sd["channel"] == LIDAR_CHANNEL:
            np.testing.assert_array_equal(LidarPointCloud.from_file(path).points, sweep.points[:, :4].T)
            np.testing.assert_array_equal(read_lidar_bin(path), sweep.points)
        else:
            np.testing.assert_array_equal(read_radar_pcd(path), sweep.points)
            if n_radar < 20:  # the devkit's reader is slow (struct per field): a sample of files
                dev = RadarPointCloud.from_file(path, ALL_STATES, ALL_STATES, ALL_STATES).points
                ours = np.stack([sweep.points[f].astype(np.float64) for f in RADAR_FIELD_NAMES])
                np.testing.assert_array_equal(dev, ours)
                n_radar += 1


def test_radar_states_vary_so_filters_matter(written):
    _, drive = written
    pts = np.concatenate([w.points for w in drive.scenes[0].sweeps if w.channel != LIDAR_CHANNEL])
    for field, kept in (("invalid_state", [0]), ("ambig_state", [3]), ("dyn_prop", range(7)), ("pdh0", [0, 1])):
        share = np.isin(pts[field], list(kept)).mean()
        assert 0.3 < share < 0.99, field
    lidar = [w.points for w in drive.scenes[0].sweeps if w.channel == LIDAR_CHANNEL]
    ego = [np.sum((np.abs(p[:, 0]) < 1) & (np.abs(p[:, 1]) < 1)) for p in lidar]
    assert min(ego) > 0  # ego returns in every sweep
    ring = np.concatenate(lidar)[:, 4]
    assert ring.min() == 0 and ring.max() == 31


def test_frames_loader_reads_the_dataset(written):
    dataroot, drive = written
    frames = NuScenesFrames(dataroot, VERSION, lidar_sweeps=9, radar_sweeps=3)
    tokens = frames.scenes[0].sample_tokens
    first, last = frames.frame(tokens[0]), frames.frame(tokens[-1])
    assert first.num_lidar_sweeps == 1 and last.num_lidar_sweeps == 10
    assert first.scene_name == drive.scenes[0].name and frames.scenes[1].is_rain
    assert len(last.gt) == 3  # car, pedestrian, barrier; the animal maps to no detection class


@pytest.mark.filterwarnings("ignore::DeprecationWarning")  # raised inside the devkit's map crop (numpy 1.25+)
def test_render_sample_data(nusc, tmp_path):
    sample = nusc.get("sample", nusc.scene[0]["first_sample_token"])
    for channel in (LIDAR_CHANNEL, "RADAR_FRONT"):
        out = tmp_path / f"{channel}.png"
        nusc.render_sample_data(sample["data"][channel], out_path=str(out), verbose=False)
        plt.close("all")
        data = out.read_bytes()
        assert data[:8] == b"\x89PNG\r\n\x1a\n" and len(data) > 10_000
        assert Image.open(out).size[0] > 100


# ----- maps -----


def test_maps_cover_the_ego_poses(written, nusc):
    dataroot, drive = written
    assert len(nusc.map) == 2  # two locations
    for m in nusc.map:
        assert m["category"] == "semantic_prior" and m["filename"] == f"maps/{m['token']}.png"
        logs = [nusc.get("log", t) for t in m["log_tokens"]]
        assert len({lg["location"] for lg in logs}) == 1
    shared = next(m for m in nusc.map if len(m["log_tokens"]) == 2)
    assert nusc.get("log", shared["log_tokens"][0])["location"] == drive.scenes[0].location
    for scene_rec in nusc.scene:
        mask = nusc.get("map", nusc.get("log", scene_rec["log_token"])["map_token"])["mask"]
        assert isinstance(mask, MapMask)
        sds = [sd for sd in nusc.sample_data if _scene_name(nusc, sd) == scene_rec["name"]]
        xy = np.array([nusc.get("ego_pose", sd["ego_pose_token"])["translation"][:2] for sd in sds])
        assert mask.is_on_mask(xy[:, 0], xy[:, 1]).all()
        assert not mask.is_on_mask(xy[:, 0].mean(), xy[:, 1].mean() + 40.0).any()  # off the road is not drivable
        img = mask.mask()
        assert set(np.unique(img)) == {0, 255}
        # Only as large as the poses and the margin need.
        assert img.shape[1] * MAP_RESOLUTION_M < xy[:, 0].max() + nuscenes_writer.MAP_MARGIN_M + 1
    assert max(p.stat().st_size for p in (dataroot / "maps").iterdir()) < 100_000


def test_given_map_mask_is_used(tmp_path):
    drive = _small_drive()
    xy = np.array([w.ego_pose.translation[:2] for w in drive.scenes[0].sweeps])
    h, w = int(xy[:, 1].max() / MAP_RESOLUTION_M) + 50, int(xy[:, 0].max() / MAP_RESOLUTION_M) + 50
    drive.scenes[0].map_mask = np.ones((h, w), dtype=bool)
    root = write_dataset(drive, tmp_path / "given", progress=False)
    png = np.array(Image.open(next((root / "maps").iterdir())))
    assert png.shape == (h, w) and np.all(png == 255)

    drive.scenes[0].map_mask = np.ones((h // 2, w), dtype=np.uint8)
    with pytest.raises(ValueError, match=r"scene 'scene-0061': ego pose at global .* outside the singapore-onenorth map"):
        plan_dataset(drive)


def test_uint8_masks_take_the_table_path_with_the_same_bytes():
    """_scene_mask maps uint8 masks through a lookup table (issue 25): the same bytes as the np.where path,
    for every value and for a strided view."""
    rng = np.random.default_rng(0)
    m = rng.integers(0, 256, (37, 53), dtype=np.uint8)
    m[:, :5] = 0
    for mask in (m, m[::2, 1::3]):
        scene = SimpleNamespace(name="s", map_mask=mask)
        got = nuscenes_writer._scene_mask(scene)
        assert got.dtype == np.uint8 and got.flags.c_contiguous
        assert got.tobytes() == np.where(mask != 0, 255, 0).astype(np.uint8).tobytes()


def test_ego_must_be_at_positive_coordinates(tmp_path):
    drive = _small_drive()
    for w in drive.scenes[0].sweeps:
        w.ego_pose.translation = w.ego_pose.translation - np.array([200.0, 0.0, 0.0])
    with pytest.raises(ValueError, match=r"scene 'scene-0061': ego poses must have positive global x and y"):
        write_dataset(drive, tmp_path / "neg", progress=False)
    assert not (tmp_path / "neg").exists()


# ----- determinism and atomicity -----


def test_same_drive_same_bytes(tmp_path):
    a = write_dataset(_small_drive(n_scenes=2), tmp_path / "a", progress=False)
    b = write_dataset(_small_drive(n_scenes=2), tmp_path / "b", progress=False)
    ha, hb = _hashes(a), _hashes(b)
    assert ha == hb and len(ha) > 13
    c = write_dataset(_small_drive(n_scenes=2, seed=1), tmp_path / "c", progress=False)
    assert _hashes(c) != ha


def test_crash_leaves_no_table_folder(tmp_path, monkeypatch):
    drive = _small_drive()
    calls = []

    def failing(path, points):
        calls.append(path)
        if len(calls) == 5:
            raise OSError("disk full")

    monkeypatch.setattr(nuscenes_writer, "write_radar_pcd", failing)
    with pytest.raises(OSError, match="disk full"):
        write_dataset(drive, tmp_path / "crash", progress=False)
    assert not (tmp_path / "crash" / VERSION).exists()
    monkeypatch.undo()
    root = write_dataset(drive, tmp_path / "crash", progress=False)
    NuScenes(version=VERSION, dataroot=str(root), verbose=False)


def test_existing_dataset_needs_overwrite(tmp_path):
    drive = _small_drive()
    root = write_dataset(drive, tmp_path / "d", progress=False)
    with pytest.raises(DatasetError, match="already exists"):
        write_dataset(drive, root, progress=False)
    drive.scenes[0].description = "Night, replaced"
    write_dataset(drive, root, progress=False, overwrite=True)
    nusc = NuScenes(version=VERSION, dataroot=str(root), verbose=False)
    assert nusc.scene[0]["description"] == "Night, replaced"
    assert not list(root.glob(".*"))


# ----- bad drives -----


def _lidar(scene):
    return [w for w in scene.sweeps if w.channel == LIDAR_CHANNEL]


def _radar_front(scene):
    return sorted((w for w in scene.sweeps if w.channel == "RADAR_FRONT"), key=lambda w: w.timestamp)


def test_missing_keyframe_sweep(tmp_path):
    drive = _small_drive()
    _lidar(drive.scenes[0])[10].keyframe = None
    with pytest.raises(ValueError, match=r"scene 'scene-0061' channel LIDAR_TOP: keyframe 1 has no sweep"):
        write_dataset(drive, tmp_path / "bad", progress=False)
    assert not (tmp_path / "bad").exists()  # checked before anything is written


def test_bad_keyframes(tmp_path):
    drive = _small_drive()
    radar = _radar_front(drive.scenes[0])
    extra = next(w for w in radar if w.keyframe is None)
    extra.keyframe = 0
    with pytest.raises(ValueError, match=r"channel RADAR_FRONT: keyframe 0 has 2 sweeps"):
        plan_dataset(drive)

    drive = _small_drive()
    next(w for w in _radar_front(drive.scenes[0]) if w.keyframe == 1).keyframe = None
    with pytest.raises(ValueError, match=r"channel RADAR_FRONT: keyframe 1 has no sweep"):
        plan_dataset(drive)

    drive = _small_drive()
    _lidar(drive.scenes[0])[3].keyframe = 7
    with pytest.raises(ValueError, match=r"LIDAR_TOP: sweep keyframe index 7 is outside 0..1"):
        plan_dataset(drive)

    drive = _small_drive()
    drive.scenes[0].keyframe_timestamps[1] += 1
    with pytest.raises(ValueError, match=r"LIDAR_TOP: keyframe 1 sweep is at \d+ µs but keyframe_timestamps\[1\]"):
        plan_dataset(drive)

    drive = _small_drive()
    drive.scenes[0].sweeps.append(replace(_lidar(drive.scenes[0])[4], keyframe=None))
    with pytest.raises(ValueError, match="share the timestamp"):
        plan_dataset(drive)


def test_unknown_names(tmp_path):
    drive = _small_drive()
    drive.scenes[0].annotations[1][0].category = "vehicle.spaceship"
    with pytest.raises(ValueError, match=r"scene 'scene-0061' keyframe 1 track \d+: unknown category 'vehicle.spaceship'"):
        write_dataset(drive, tmp_path / "cat", progress=False)
    assert not (tmp_path / "cat").exists()

    drive = _small_drive()
    drive.scenes[0].annotations[0][0].attribute = "vehicle.flying"
    with pytest.raises(ValueError, match=r"unknown attribute 'vehicle.flying'"):
        plan_dataset(drive)

    drive = _small_drive()
    drive.scenes[0].annotations[0][0].visibility = 7
    with pytest.raises(ValueError, match=r"visibility 7 is not a nuScenes level"):
        plan_dataset(drive)

    drive = _small_drive()
    drive.scenes[0].sensors[1] = replace(drive.scenes[0].sensors[1], channel="RADAR_TOP")
    with pytest.raises(ValueError, match=r"unknown sensor channel 'RADAR_TOP'"):
        plan_dataset(drive)

    drive = _small_drive(n_scenes=2, scene_names=["scene-0061", "scene-0061"])
    with pytest.raises(ValueError, match="scene names must be unique"):
        plan_dataset(drive)


def test_ego_path_helper_is_the_factory_truth():
    # The factory's ego starts where it says and moves at its speed: the other tests lean on it.
    a, b = ego_pose_at(0.0), ego_pose_at(1.0)
    np.testing.assert_allclose(a.translation[:2], (120.0, 150.0))
    assert abs(np.linalg.norm(b.translation - a.translation) - 5.0) < 0.01
