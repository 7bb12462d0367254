"""Every command fails cleanly on hostile or ordinary bad input (issue 12): exit != 0, one error line
naming the bad thing, no traceback, nothing written outside the expected output, outputs never
overwrite inputs, and an output interrupted mid-write leaves the old file intact."""

from __future__ import annotations

import json
import logging
import os
import shutil
import socket
import subprocess
import sys
import threading
from pathlib import Path

import pytest
import torch
from drive_factory import write_tiny_dataset

from commands import main
from lirafusion.config import FusionMode, preset
from lirafusion.model.checkpoint import save_checkpoint
from lirafusion.model.detector import build_detector

REPO = Path(__file__).resolve().parents[1]

pytestmark = pytest.mark.usefixtures("one_thread")

# tests/test_app_offscreen.py's size: one offscreen renderer per process (app/offscreen.py::get_renderer).
RENDER_W, RENDER_H = 480, 320


@pytest.fixture(scope="module")
def world(tmp_path_factory):
    """A tiny dataset, a seeded tiny checkpoint and one LiDAR file, in a folder of their own."""
    d = tmp_path_factory.mktemp("hostile")
    root, drive = write_tiny_dataset(d, n_scenes=1, n_keyframes=2, scene_names=["scene-0103"])  # in mini_val
    torch.manual_seed(0)
    cfg = preset("tiny", fusion=FusionMode.LO)
    save_checkpoint(d / "ckpt" / "model", build_detector(cfg), cfg)
    shutil.copy(next((root / "samples" / "LIDAR_TOP").glob("*.pcd.bin")), d / "lidar.pcd.bin")
    return {"dir": d, "root": root, "version": drive.version, "ckpt": d / "ckpt", "lidar": d / "lidar.pcd.bin"}


def snapshot(folder: Path) -> dict[str, tuple[int, int]]:
    return {str(p.relative_to(folder)): (p.stat().st_mtime_ns, p.stat().st_size)
            for p in sorted(folder.rglob("*")) if p.is_file()}


def fails_cleanly(argv: list[str], caplog, capsys, names: str, code: int = 2) -> None:
    """`main(argv)` exits `code` with one ERROR line naming `names`, and prints no traceback."""
    caplog.clear()
    with caplog.at_level(logging.ERROR):
        rc = main([str(a) for a in argv])
    errors = [r.getMessage() for r in caplog.records if r.levelno >= logging.ERROR]
    out, err = capsys.readouterr()
    assert rc == code, (argv, rc, errors)
    assert len(errors) == 1 and names in errors[0], errors
    assert "Traceback" not in out + err and all(r.exc_info is None for r in caplog.records)


def refused_by_argparse(argv: list[str], capsys, names: str) -> None:
    with pytest.raises(SystemExit) as e:
        main([str(a) for a in argv])
    err = capsys.readouterr().err
    assert e.value.code == 2 and names in err.strip().splitlines()[-1] and "Traceback" not in err, err


def cli(*argv, env: dict | None = None, timeout: float = 60) -> subprocess.CompletedProcess:
    """main.py in a subprocess: where a native crash or a hang could take pytest down."""
    full_env = {**os.environ, "PYTHONPATH": str(REPO), **(env or {})}
    full_env = {k: v for k, v in full_env.items() if v is not None}
    return subprocess.run([sys.executable, "main.py", *map(str, argv)], check=False, cwd=REPO, env=full_env,
                          capture_output=True, text=True, timeout=timeout)


def one_error_line(r: subprocess.CompletedProcess, names: str) -> None:
    errors = [line for line in r.stderr.splitlines() if " ERROR " in line]
    assert r.returncode != 0 and len(errors) == 1 and names in errors[0], r.stderr[-2000:]
    assert "Traceback" not in r.stderr


# ----- argparse refuses impossible values (items 8, 9, 14) -----

@pytest.mark.parametrize("argv, names", [
    (["render", "--width", "0"], "--width"),
    (["render", "--height", "0"], "--height"),
    (["render", "--bev-size", "0"], "--bev-size"),
    (["render", "--score-threshold", "nan"], "--score-threshold"),
    (["serve", "--port", "70000"], "--port"),
    (["simulate", "--out", "x", "--scenes", "0"], "--scenes"),
])
def test_argparse_refuses(argv, names, capsys):
    refused_by_argparse(argv, capsys, names)


# ----- render (items 1, 10, 14) -----

@pytest.mark.parametrize("frames, names", [("-1", "'-1'"), ("5-2", "'5-2'"), ("x", "'x'"), ("9", "out of range")])
def test_render_bad_frames_write_nothing(world, tmp_path, caplog, capsys, frames, names):
    out = tmp_path / "renders"
    # tiny has no trained zoo: --random-init backs its variants, so the bad frame spec is what fails.
    fails_cleanly(["render", "--dataroot", world["root"], "--preset", "tiny", "--random-init", "--frames", frames,
                   "--out", out], caplog, capsys, names)
    assert not out.exists()


def test_render_bad_settings_and_out(world, tmp_path, caplog, capsys):
    fails_cleanly(["render", "--settings", "bogus", "--out", tmp_path / "r"], caplog, capsys, "'bogus'")
    (tmp_path / "file").write_text("x")
    fails_cleanly(["render", "--dataroot", world["root"], "--out", tmp_path / "file"], caplog, capsys, "is a file")
    assert snapshot(tmp_path).keys() == {"file"}


def test_render_scene_name_from_data_stays_inside_out(world, tmp_path, caplog, capsys):
    from app.offscreen import probe_backends

    probe = probe_backends()
    if probe.backend is None:
        pytest.skip(f"no offscreen renderer: {probe.problems}")
    root = tmp_path / "data"
    shutil.copytree(world["root"], root)
    table = root / world["version"] / "scene.json"
    scenes = json.loads(table.read_text())
    scenes[0]["name"] = "../../../x/evil"
    table.write_text(json.dumps(scenes))
    out = tmp_path / "deep" / "er" / "renders"  # the name's ../../../ would land in tmp_path/x, inside the snapshot
    before = snapshot(tmp_path)
    rc = main(["render", "--dataroot", str(root), "--preset", "tiny", "--random-init", "--scenes", "../../../x/evil",
               "--settings", "lo", "--out", str(out), "--width", str(RENDER_W), "--height", str(RENDER_H),
               "--bev-size", "64"])
    assert rc == 0
    after = snapshot(tmp_path)
    new = set(after) - set(before)
    assert new and all(Path(tmp_path / n).parent == out for n in new), new
    assert all(n.split("/")[-1].startswith("_.._.._x_evil_000_lo") for n in new), new


# ----- serve (item 8) -----

@pytest.mark.parametrize("host, names", [("192.0.2.1", "cannot bind"), ("no-such-host.invalid", "cannot resolve")])
def test_serve_unbindable_host_fails_at_once(host, names, caplog, capsys):
    # On a thread with a deadline: viser alone would retry port + 1 forever on such a host.
    done = threading.Thread(target=fails_cleanly, args=(["serve", "--host", host, "--port", "8090"], caplog, capsys,
                                                        f"--host {host}: {names}"), daemon=True)
    done.start()
    done.join(30)
    assert not done.is_alive(), "serve hung"


def test_serve_says_which_port_and_warns_off_loopback(world, monkeypatch, caplog, capsys):
    import app.server

    served = []
    monkeypatch.setattr(app.server, "serve_forever", served.append)
    monkeypatch.setattr(app.server, "InspectionApp", lambda source, zoo, host, port: (host, port))
    with socket.socket() as busy:
        busy.bind(("0.0.0.0", 0))
        busy.listen()
        port = busy.getsockname()[1]
        with caplog.at_level(logging.WARNING):
            assert main(["serve", "--host", "0.0.0.0", "--port", str(port), "--dataroot", str(world["root"])]) == 0
    (host, bound), = served
    assert host == "0.0.0.0" and bound > port
    warnings = " ".join(r.getMessage() for r in caplog.records if r.levelno == logging.WARNING)
    assert f"serving on port {bound}" in warnings and "no authentication" in warnings


def test_serve_bad_version(world, caplog, capsys):
    fails_cleanly(["serve", "--dataroot", world["root"], "--version", "v9"], caplog, capsys, "v9")


# ----- desktop (item 9): validated before Open3D starts -----

def test_desktop_frame_out_of_range(world):
    r = cli("desktop", "--dataroot", world["root"], "--preset", "tiny", "--frame", "99999")
    one_error_line(r, "--frame 99999")


def test_desktop_without_display(world, tmp_path):
    r = cli("desktop", "--dataroot", world["root"], "--preset", "tiny", env={"DISPLAY": None, "WAYLAND_DISPLAY": None})
    one_error_line(r, "DISPLAY")


def test_desktop_screenshot_that_cannot_be_written(world, tmp_path, caplog, capsys):
    (tmp_path / "file").write_text("x")
    fails_cleanly(["desktop", "--dataroot", world["root"], "--screenshot", tmp_path / "file" / "s.png"],
                  caplog, capsys, "is not a folder")


# ----- simulate, eval, report: outputs checked before any work (items 7, 10, 11) -----

def test_simulate_out_under_a_file(tmp_path, caplog, capsys):
    (tmp_path / "file").write_text("x")
    fails_cleanly(["simulate", "--out", tmp_path / "file" / "x"], caplog, capsys, "is not a folder")
    assert snapshot(tmp_path).keys() == {"file"}


def test_eval_bad_paths(world, tmp_path, caplog, capsys):
    results = tmp_path / "results.json"
    results.write_text('{"meta": {}, "results": {}}')
    before = snapshot(tmp_path)
    base = ["eval", "--dataroot", world["root"]]
    fails_cleanly([*base, "--results", tmp_path], caplog, capsys, "a folder, not")
    fails_cleanly([*base, "--results", results, "--output", results], caplog, capsys, "is an input")
    fails_cleanly([*base, "--results", results, "--output", tmp_path], caplog, capsys, "is a folder")
    fails_cleanly([*base, "--results", results, "--output", results / "m.json"], caplog, capsys, "is not a folder")
    assert snapshot(tmp_path) == before


def test_eval_official_leaves_no_file_in_the_working_folder(world, tmp_path, monkeypatch):
    pytest.importorskip("nuscenes")
    monkeypatch.chdir(tmp_path)
    assert main(["eval", "--checkpoint", str(world["ckpt"]), "--dataroot", str(world["root"]), "--official"]) == 0
    assert snapshot(tmp_path) == {}


def test_report_out_under_a_file(world, tmp_path, caplog, capsys):
    (tmp_path / "file").write_text("x")
    fails_cleanly(["report", "--out", tmp_path / "file" / "R.md"], caplog, capsys, "is not a folder")
    fails_cleanly(["report", "--out", tmp_path / "R.json"], caplog, capsys, "another name")
    assert snapshot(tmp_path).keys() == {"file"}


# ----- detect (items 7, 10, 11, 14) -----

def test_detect_out_never_overwrites_an_input(world, tmp_path, caplog, capsys):
    before = snapshot(world["dir"])
    base = ["detect", "--lidar", world["lidar"], "--checkpoint", world["ckpt"]]
    fails_cleanly([*base, "--out", world["lidar"]], caplog, capsys, "is an input")
    fails_cleanly([*base, "--out", tmp_path], caplog, capsys, "is a folder")
    assert snapshot(world["dir"]) == before


@pytest.mark.parametrize("write, names", [
    (lambda d: (d / "model.json").write_text("{not json"), "model.json"),
    (lambda d: (d / "model.json").mkdir(), "model.json"),
])
def test_detect_broken_checkpoint(world, tmp_path, caplog, capsys, write, names):
    ckpt = tmp_path / "ckpt"
    ckpt.mkdir()
    (ckpt / "model.safetensors").write_bytes((world["ckpt"] / "model.safetensors").read_bytes())
    write(ckpt)
    fails_cleanly(["detect", "--lidar", world["lidar"], "--checkpoint", ckpt], caplog, capsys, names)


def test_detect_bogus_device_is_named_not_the_checkpoint(world, caplog, capsys):
    fails_cleanly(["detect", "--lidar", world["lidar"], "--checkpoint", world["ckpt"], "--device", "bogus"],
                  caplog, capsys, "--device 'bogus': not a torch device")


def test_detect_deeply_nested_poses(world, tmp_path, caplog, capsys):
    poses = tmp_path / "poses.json"
    poses.write_text("[" * 200_000)
    fails_cleanly(["detect", "--lidar", world["lidar"], "--poses", poses, "--checkpoint", world["ckpt"]],
                  caplog, capsys, "nested too deeply")


def test_data_home_is_a_file(tmp_path, monkeypatch, caplog, capsys):
    home = tmp_path / "home"
    home.write_text("x")
    monkeypatch.setenv("LIRAFUSION_DATA", str(home))
    fails_cleanly(["detect", "--sample", "tok"], caplog, capsys, str(home))
    assert home.read_text() == "x"


def test_detect_empty_lidar_file_warns(world, tmp_path, caplog):
    empty = tmp_path / "empty.pcd.bin"
    empty.write_bytes(b"")
    with caplog.at_level(logging.WARNING):
        main(["detect", "--lidar", str(empty), "--checkpoint", str(world["ckpt"])])
    assert any(str(empty) in r.getMessage() for r in caplog.records if r.levelno >= logging.WARNING)


# ----- crash safety (item 7) -----

def test_interrupted_write_keeps_the_old_output(world, tmp_path, monkeypatch, caplog, capsys):
    import lirafusion.files

    out = tmp_path / "boxes.json"
    out.write_text("old boxes\n")

    def crash(src, dst):
        assert Path(src).read_bytes(), "the new content was written to the temporary file first"
        raise OSError(28, "No space left on device", str(dst))

    monkeypatch.setattr(lirafusion.files.os, "replace", crash)
    fails_cleanly(["detect", "--lidar", world["lidar"], "--checkpoint", world["ckpt"], "--out", out],
                  caplog, capsys, "No space left")
    assert out.read_text() == "old boxes\n" and snapshot(tmp_path).keys() == {"boxes.json"}
