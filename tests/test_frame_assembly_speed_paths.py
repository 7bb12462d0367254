"""The fast frame-assembly paths (issue 13) give what the plain per-sweep code gives.

sweeps.py reads every LiDAR file into one reused buffer and moves each sweep with one 5x5 matmul;
radar sweeps are joined as bytes and converted together; radar headers in the standard layout skip
the line parser; numpy's BLAS runs on one thread inside the loader. Each is checked here against the
straightforward version, on the writer's tiny dataset and on the real fixture files.
"""

from __future__ import annotations

import logging
import threading

import numpy as np
import pytest
from conftest import REAL_LIDAR, REAL_RADAR
from drive_factory import write_tiny_dataset
from threadpoolctl import threadpool_info, threadpool_limits

from lirafusion.data import sweeps as sweeps_mod
from lirafusion.data.devkit_reference import devkit_radar
from lirafusion.data.nuscenes_frames import NuScenesFrames
from lirafusion.data.pointfiles import (
    RadarFilter,
    lidar_bin_points,
    radar_points,
    read_lidar_bin,
    read_lidar_bin_into,
    read_radar_pcd,
    write_lidar_bin,
    write_radar_pcd,
)
from lirafusion.data.schema import LIDAR, LIDAR_FILE
from lirafusion.data.sensors import LIDAR_CHANNEL, RADAR_CHANNELS
from lirafusion.data.sweeps import (
    KeyframeReference,
    SweepFile,
    assemble_lidar,
    assemble_radar,
    blas_single_thread,
    ego_return_free,
    radar_to_lidar_points,
    sweep_dt_s,
)
from lirafusion.errors import DataFileError


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    root = tmp_path_factory.mktemp("speed")
    return write_tiny_dataset(root, n_scenes=2, n_keyframes=4)


@pytest.fixture(scope="module")
def frames(dataset):
    dataroot, drive = dataset
    return NuScenesFrames(dataroot, drive.version, lidar_sweeps=9, radar_sweeps=3)


def _inputs(frames: NuScenesFrames, tok: str):
    """What NuScenesFrames hands sweeps.py for one keyframe: (keyframe path, time, older LiDAR
    SweepFiles), and the radar SweepFiles by channel."""
    sample = frames.nusc.get("sample", tok)
    ref_sd = frames.nusc.get("sample_data", sample["data"][LIDAR_CHANNEL])
    ref = KeyframeReference.at(frames._matrix("calibrated_sensor", ref_sd["calibrated_sensor_token"]),
                               frames._matrix("ego_pose", ref_sd["ego_pose_token"]))
    older = [frames._sweep_file(sd, ref) for sd in frames._chain(ref_sd, 9)[1:]]
    radar = {c: [frames._sweep_file(sd, ref) for sd in frames._chain(frames.nusc.get("sample_data", sample["data"][c]), 3)]
             for c in RADAR_CHANNELS if c in sample["data"]}
    return (frames._path(ref_sd), ref_sd["timestamp"], older), radar


def _lidar_reference(keyframe, keyframe_us, older) -> np.ndarray:
    """The plain version: one array per file, ego returns dropped, x y z moved in float64."""
    parts = []
    for i, (path, m, us) in enumerate([(keyframe, None, keyframe_us), *((s.path, s.sensor_to_ref, s.timestamp_us) for s in older)]):
        pts = read_lidar_bin(path)
        pts = pts[np.isfinite(pts).all(axis=1)]
        if i:
            pts = pts[ego_return_free(pts)]
        out = np.empty((len(pts), len(LIDAR)), np.float32)
        xyz = LIDAR_FILE.cols(pts, "x", "y", "z").astype(np.float64)
        out[:, :3] = xyz if m is None else xyz @ m[:3, :3].T + m[:3, 3]
        LIDAR.col(out, "intensity")[:] = LIDAR_FILE.col(pts, "intensity")
        LIDAR.col(out, "dt")[:] = sweep_dt_s(keyframe_us, us)
        parts.append(out)
    return np.concatenate(parts)


def _check_lidar(got: np.ndarray, want: np.ndarray) -> None:
    assert got.shape == want.shape and got.dtype == np.float32
    np.testing.assert_allclose(LIDAR.cols(got, "x", "y", "z"), LIDAR.cols(want, "x", "y", "z"), rtol=0, atol=2e-5)
    # Intensity and dt come out of the 5x5 matmul times exactly 1: bit for bit.
    np.testing.assert_array_equal(LIDAR.cols(got, "intensity", "dt"), LIDAR.cols(want, "intensity", "dt"))


def test_lidar_equals_per_sweep_reference(frames):
    for tok in frames.sample_tokens():
        (key, key_us, older), _ = _inputs(frames, tok)
        got = assemble_lidar(key, key_us, older)
        _check_lidar(got.points, _lidar_reference(key, key_us, older))
        assert got.num_sweeps == 1 + len(older) and got.num_nonfinite == 0
        if older:  # the writer's sweeps carry ego returns, so the row selection is exercised
            assert len(got.points) < sum(lidar_bin_points(p) for p in (key, *(s.path for s in older)))


def test_lidar_buffer_reuse_across_sizes_and_threads(frames):
    """The read buffer is kept per thread and grows: a big frame, a small one, a big one again, and
    frames assembled on two threads at once, each give its own reference points."""
    tokens = frames.sample_tokens()
    cases = [_inputs(frames, t)[0] for t in tokens]
    want = [_lidar_reference(*c) for c in cases]
    order = sorted(range(len(cases)), key=lambda i: -len(cases[i][2]))  # most sweeps first
    for i in [order[0], order[-1], order[0], *order]:
        _check_lidar(assemble_lidar(*cases[i]).points, want[i])

    results: dict[int, list[np.ndarray]] = {0: [], 1: []}

    def work(k: int) -> None:
        for i in (order if k == 0 else order[::-1]) * 3:
            results[k].append((i, assemble_lidar(*cases[i]).points))

    threads = [threading.Thread(target=work, args=(k,)) for k in (0, 1)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    for k in (0, 1):
        assert len(results[k]) == 3 * len(order)
        for i, pts in results[k]:
            _check_lidar(pts, want[i])


def test_radar_equals_per_sweep_path_bit_for_bit(frames):
    """The batched radar path against radar_to_lidar_points applied sweep by sweep, for each filter."""
    for filt in (RadarFilter(), RadarFilter.devkit_default(), RadarFilter.none()):
        for tok in frames.sample_tokens():
            _, radar = _inputs(frames, tok)
            got = assemble_radar(radar, filt)
            parts, channels = [], []
            for ci, channel in enumerate(RADAR_CHANNELS):
                chain = radar.get(channel, [])
                for s in chain:
                    pts = radar_to_lidar_points(read_radar_pcd(s.path), s.sensor_to_ref,
                                                sweep_dt_s(chain[0].timestamp_us, s.timestamp_us), filt)
                    parts.append(pts)
                    channels.append(np.full(len(pts), ci, np.int8))
            np.testing.assert_array_equal(got.points, np.concatenate(parts))
            np.testing.assert_array_equal(got.channel, np.concatenate(channels))
            assert got.points.dtype == np.float32 and got.channel.dtype == np.int8
            assert got.num_sweeps == {c: len(radar.get(c, [])) for c in RADAR_CHANNELS}


def test_radar_equals_devkit_for_every_filter(frames):
    """test_frames checks the default filter against the devkit; the batched filter must agree for
    the devkit's own defaults and for no filtering too."""
    for filt in (RadarFilter.devkit_default(), RadarFilter.none()):
        loose = NuScenesFrames(frames.dataroot, frames.version, lidar_sweeps=9, radar_sweeps=3, radar_filter=filt)
        for tok in frames.sample_tokens():
            dev = devkit_radar(frames.nusc, tok, 4, filt)
            np.testing.assert_allclose(loose.frame(tok).radar, dev, atol=1e-5)


def test_no_radar_sweeps_and_empty_sweeps(tmp_path):
    assert len(assemble_radar({}, RadarFilter()).points) == 0
    empty = tmp_path / "empty.pcd"
    write_radar_pcd(empty, radar_points(0))
    real = SweepFile(REAL_RADAR, 10, np.eye(4))
    got = assemble_radar({"RADAR_FRONT": [real, SweepFile(empty, 0, np.eye(4))], "RADAR_BACK_LEFT": [SweepFile(empty, 5, np.eye(4))]},
                         RadarFilter.none())
    want = radar_to_lidar_points(read_radar_pcd(REAL_RADAR), np.eye(4), 0.0, RadarFilter.none())
    np.testing.assert_array_equal(got.points, want)
    assert np.all(got.channel == RADAR_CHANNELS.index("RADAR_FRONT"))
    assert got.num_sweeps["RADAR_FRONT"] == 2 and got.num_sweeps["RADAR_BACK_LEFT"] == 1


def _copy_dataset(dataset, tmp_path):
    import shutil

    dataroot, drive = dataset
    dst = tmp_path / "copy"
    shutil.copytree(dataroot, dst)
    return NuScenesFrames(dst, drive.version, lidar_sweeps=9, radar_sweeps=3)


def test_nonfinite_keyframe_and_radar_points_dropped_per_file(dataset, tmp_path, caplog):
    frames = _copy_dataset(dataset, tmp_path)
    tok = frames.scenes[0].sample_tokens[-1]
    sample = frames.nusc.get("sample", tok)
    key_path = frames.dataroot / frames.nusc.get("sample_data", sample["data"][LIDAR_CHANNEL])["filename"]
    before = frames.frame(tok)
    pts = read_lidar_bin(key_path)
    pts[[1, 4], 2] = np.nan
    pts[7, 4] = np.inf  # the ring column is dropped from the output but the row is still bad
    write_lidar_bin(key_path, pts)
    radar_sd = frames.nusc.get("sample_data", sample["data"]["RADAR_FRONT"])
    radar_path = frames.dataroot / radar_sd["filename"]
    raw = read_radar_pcd(radar_path)
    kept = RadarFilter().mask(raw)
    assert kept.sum() >= 2, "the fixture's keyframe radar sweep needs returns the filter keeps"
    raw["x"][np.flatnonzero(kept)[0]] = np.nan
    write_radar_pcd(radar_path, raw)
    with caplog.at_level(logging.WARNING):
        after = frames.frame(tok)
    assert after.num_nonfinite_dropped == 4
    assert len(after.lidar) == len(before.lidar) - 3 and len(after.radar) == len(before.radar) - 1
    assert np.isfinite(after.lidar).all() and np.isfinite(after.radar).all()
    assert f"{key_path.name}: dropped 3 of {len(pts)} LiDAR" in caplog.text
    assert f"{radar_path.name}: dropped 1 of" in caplog.text
    # The other rows are untouched: the keyframe's rows are the file's finite rows, in order.
    key = LIDAR.col(after.lidar, "dt") == 0
    np.testing.assert_array_equal(after.lidar[key][:, :4], np.delete(pts, [1, 4, 7], axis=0)[:, :4])
    np.testing.assert_array_equal(after.lidar[~key], before.lidar[LIDAR.col(before.lidar, "dt") != 0])


def test_read_lidar_bin_into_checks_the_buffer_and_the_size(tmp_path):
    n = lidar_bin_points(REAL_LIDAR)
    buf = np.empty((n, 5), "<f4")
    read_lidar_bin_into(REAL_LIDAR, buf)
    np.testing.assert_array_equal(buf, read_lidar_bin(REAL_LIDAR))
    with pytest.raises(ValueError, match="C-contiguous"):
        read_lidar_bin_into(REAL_LIDAR, np.empty((n, 5), np.float64))
    f = tmp_path / "a.pcd.bin"
    write_lidar_bin(f, read_lidar_bin(REAL_LIDAR)[:100])
    with pytest.raises(DataFileError, match=r"a\.pcd\.bin: LiDAR file changed while being read \(4000 bytes, read 2000\)"):
        read_lidar_bin_into(f, np.empty((200, 5), "<f4"))  # sized for more than the file holds
    with pytest.raises(DataFileError, match=r"changed while being read \(1000 bytes, read more\)"):
        read_lidar_bin_into(f, np.empty((50, 5), "<f4"))  # the file grew since it was sized
    assert len(read_lidar_bin(tmp_path / "a.pcd.bin")) == 100
    (tmp_path / "empty.pcd.bin").write_bytes(b"")
    assert read_lidar_bin(tmp_path / "empty.pcd.bin").shape == (0, 5)


@pytest.mark.parametrize("edit", [
    lambda h: h.replace(b"VERSION 0.7\n", b"VERSION 0.7\n# a comment\n"),
    lambda h: h.replace(b"\n", b"\r\n"),
    lambda h: h.replace(b"VIEWPOINT 0 0 0 1 0 0 0\n", b""),
    lambda h: h.replace(b"WIDTH 125\nHEIGHT 1\n", b"HEIGHT 1\nWIDTH 125\n"),
], ids=["comment", "crlf", "no-viewpoint", "reordered"])
def test_radar_header_fast_path_and_parser_agree(tmp_path, edit):
    """Headers off the standard layout go through the line parser and give the same points."""
    raw = REAL_RADAR.read_bytes()
    cut = raw.index(b"DATA binary\n") + len(b"DATA binary\n")
    header = edit(raw[:cut])
    assert header != raw[:cut]
    f = tmp_path / "edited.pcd"
    f.write_bytes(header + raw[cut:])
    assert read_radar_pcd(f).tobytes() == read_radar_pcd(REAL_RADAR).tobytes()


def test_radar_header_fast_path_still_checks_counts(tmp_path):
    raw = REAL_RADAR.read_bytes()
    f = tmp_path / "bad.pcd"
    f.write_bytes(raw.replace(b"POINTS 125", b"POINTS 124"))
    with pytest.raises(DataFileError, match="POINTS 124 but WIDTH x HEIGHT = 125"):
        read_radar_pcd(f)
    f.write_bytes(raw.replace(b"HEIGHT 1\n", b"HEIGHT 2\n"))
    with pytest.raises(DataFileError, match="HEIGHT is 2"):
        read_radar_pcd(f)


def _numpy_blas_threads() -> int:
    """Threads of the BLAS numpy itself calls (other packages bundle their own, e.g. opencv a
    single-threaded OpenBLAS 0.3.3; the limit covers them all, these tests look at numpy's)."""
    libs = [i for i in threadpool_info() if i["user_api"] == "blas" and "numpy" in i["filepath"]]
    if len(libs) != 1:
        pytest.skip(f"numpy's BLAS not found by threadpoolctl: {[i['filepath'] for i in threadpool_info()]}")
    return libs[0]["num_threads"]


@pytest.fixture
def two_blas_threads():
    with threadpool_limits(limits=2, user_api="blas"):
        if _numpy_blas_threads() != 2:
            pytest.skip("numpy's BLAS cannot be set to 2 threads here")
        yield


def test_loader_runs_blas_on_one_thread_and_restores_it(frames, monkeypatch, two_blas_threads):
    seen: list[int] = []
    real = sweeps_mod.read_lidar_bin_into

    def spy(path, out):
        seen.append(_numpy_blas_threads())
        return real(path, out)

    monkeypatch.setattr(sweeps_mod, "read_lidar_bin_into", spy)
    frames.frame(frames.sample_tokens()[-1])
    assert seen and set(seen) == {1}, seen
    assert _numpy_blas_threads() == 2, "the limit is lifted after the frame"
    (key, key_us, older), _ = _inputs(frames, frames.sample_tokens()[-1])
    seen.clear()
    assemble_lidar(key, key_us, older)  # main.py detect calls this directly
    assert seen and set(seen) == {1}
    assert _numpy_blas_threads() == 2


def test_blas_limit_nests(two_blas_threads):
    with blas_single_thread:
        with blas_single_thread:
            assert _numpy_blas_threads() == 1
        assert _numpy_blas_threads() == 1, "an inner exit keeps the outer limit"
    assert _numpy_blas_threads() == 2


def test_blas_limit_is_shared_by_overlapping_threads():
    """The first thread in sets the limit, the last out restores it, whichever thread that is. (A
    recording controller stands in for threadpoolctl's: OpenBLAS 0.3.23 ignores a thread count set
    from a non-main thread once the main thread has set one, so real counts are only checked from
    the main thread, above.)"""
    calls: list[str] = []

    class Limiter:
        def restore_original_limits(self):
            calls.append("restore")

    class Controller:
        def limit(self, *, limits, user_api):
            calls.append(f"limit {user_api}={limits}")
            return Limiter()

    limit = sweeps_mod._BlasSingleThread()
    limit._controller = Controller()
    inside, leave_first = threading.Event(), threading.Event()

    def first():
        with limit:
            inside.set()
            leave_first.wait(5)

    t = threading.Thread(target=first)
    t.start()
    assert inside.wait(5)
    with limit:
        leave_first.set()
        t.join(5)
        assert not t.is_alive()
        assert calls == ["limit blas=1"], "the first thread's exit must not lift the second's limit"
    assert calls == ["limit blas=1", "restore"]
