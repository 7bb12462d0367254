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
    monkeypatch.setattr(app.server, "InspectionApp", lambda source, zoo, host, port, **_: (host, port))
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
    fails_cleanly([*base, "--results", tmp_path], caplog, capsys, "is a directory, not a regular file")
    fifo = tmp_path / "fifo"
    os.mkfifo(fifo)
    fails_cleanly([*base, "--results", fifo], caplog, capsys, "is a FIFO (named pipe), not a regular file")
    fifo.unlink()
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


# ----- issue 26: no input hangs a command or eats the machine -----

# Run in a child process under a memory cap and a per-case alarm, so a regression (reading /dev/zero
# to the end, blocking on a FIFO) fails this test instead of taking down the machine or CI. Every
# case runs `main(argv)` (or a library reader) in that one process: the imports are paid once.
# RLIMIT_DATA (heap and private writable mappings: what reading /dev/zero whole would take), not
# RLIMIT_AS: torch's CUDA builds reserve large address ranges they never touch.
WATCHDOG_DATA_BYTES = 3 << 30
WATCHDOG_CASE_S = 30  # a per-case alarm: a hang, not a timing
MAX_RSS_MB = 500  # issue 26's bound for a refusal

_DRIVER = r"""
import contextlib, importlib, io, json, logging, resource, signal, sys, time
resource.setrlimit(resource.RLIMIT_DATA, (int(sys.argv[1]), int(sys.argv[1])))
cases, case_s = json.loads(sys.stdin.read()), int(sys.argv[2])
from commands import main

class Grab(logging.Handler):
    def __init__(self):
        super().__init__(logging.ERROR)
        self.lines, self.exc = [], False
    def emit(self, record):
        self.lines.append(record.getMessage())
        self.exc = self.exc or record.exc_info is not None

class Hung(BaseException):  # not an OSError: no handler may take a hang for a refusal
    pass

def alarm(*_):
    raise Hung("case hung")

def peak_mb(reset=False):
    # VmHWM: this process's peak RSS (ru_maxrss would start at the forking pytest's); writing 5 to
    # clear_refs resets it, so each case gets its own peak.
    if reset:
        try:
            with open("/proc/self/clear_refs", "w") as f:
                f.write("5")
        except OSError:
            pass
        return None
    with open("/proc/self/status") as f:
        return next(int(l.split()[1]) for l in f if l.startswith("VmHWM:")) / 1024

signal.signal(signal.SIGALRM, alarm)
root = logging.getLogger()
root.setLevel(logging.INFO)
out = {}
for name, case in cases.items():
    grab = Grab()
    root.handlers[:] = [grab]
    text = io.StringIO()
    peak_mb(reset=True)
    t0 = time.monotonic()
    signal.alarm(case_s)
    try:
        with contextlib.redirect_stdout(text), contextlib.redirect_stderr(text):
            if "argv" in case:
                rc = main(case["argv"])
            else:
                module, fn = case["call"].split(":")
                try:
                    getattr(importlib.import_module(module), fn)(*case["args"])
                    rc = 0
                except Exception as e:  # the library's refusal: one line, its type named
                    grab.lines.append(f"{type(e).__name__}: {e}")
                    rc = 2
    except BaseException as e:  # a hang, a MemoryError, an escaped exception: the case failed
        rc, grab.exc = f"raised {type(e).__name__}: {e}"[:300], True
    finally:
        signal.alarm(0)
    out[name] = {"rc": rc, "errors": grab.lines, "traceback": grab.exc or "Traceback" in text.getvalue(),
                 "s": round(time.monotonic() - t0, 2),
                 "peak_mb": peak_mb()}
print(json.dumps(out))
"""


def run_watched(cases: dict[str, dict]) -> dict:
    r = subprocess.run([sys.executable, "-c", _DRIVER, str(WATCHDOG_DATA_BYTES), str(WATCHDOG_CASE_S)], cwd=REPO,
                       env={**os.environ, "PYTHONPATH": str(REPO)}, input=json.dumps(cases), capture_output=True,
                       text=True, timeout=WATCHDOG_CASE_S * 2 + 120)
    assert r.returncode == 0, r.stderr[-3000:]
    return json.loads(r.stdout.strip().splitlines()[-1])


def refused_each(got: dict, expect: dict[str, str]) -> None:
    """Each case: exit != 0, exactly one error line, naming what `expect` says, no traceback."""
    bad = {n: got[n] for n, names in expect.items()
           if got[n]["rc"] in (0, None) or not isinstance(got[n]["rc"], int) or got[n]["traceback"]
           or len(got[n]["errors"]) != 1 or names not in got[n]["errors"][0]}
    assert not bad, json.dumps(bad, indent=1)


@pytest.fixture(scope="module")
def special(world, tmp_path_factory):
    """FIFOs, a socket, sparse files of GBs (no disk used), and checkpoints and a dataset holding them."""
    d = tmp_path_factory.mktemp("special")
    for name in ("pipe.pcd.bin", "pipe.pcd", "pipe.json", "pipe_ckpt_json", "pipe_ckpt_weights", "pipe_table"):
        os.mkfifo(d / name)
    with socket.socket(socket.AF_UNIX) as s:  # the socket file stays after the socket closes
        s.bind(str(d / "sock.json"))
    for name, size in (("sparse.pcd.bin", 2_000_000_000), ("sparse.json", 2 << 30), ("sparse100m.json", 100 << 20),
                       ("sparse.safetensors", 5 << 30)):
        with open(d / name, "wb") as f:
            f.truncate(size)
    ckpt = world["ckpt"]
    for kind, json_src, weights_src in (("json_fifo", d / "pipe_ckpt_json", ckpt / "model.safetensors"),
                                        ("weights_fifo", ckpt / "model.json", d / "pipe_ckpt_weights"),
                                        ("weights_zero", ckpt / "model.json", Path("/dev/zero")),
                                        ("weights_sparse", ckpt / "model.json", d / "sparse.safetensors")):
        (d / kind).mkdir()
        (d / kind / "model.json").symlink_to(json_src)
        (d / kind / "model.safetensors").symlink_to(weights_src)
    for kind, table in (("fifo_table", "sample_data"), ("truncated_table", "sample_annotation")):
        root = d / kind
        (root / world["version"]).mkdir(parents=True)
        for t in (world["root"] / world["version"]).iterdir():
            (root / world["version"] / t.name).symlink_to(t)
        target = root / world["version"] / f"{table}.json"
        target.unlink()
        if kind == "fifo_table":
            target.symlink_to(d / "pipe_table")
        else:
            text = (world["root"] / world["version"] / f"{table}.json").read_text()
            target.write_text(text[: len(text) // 2])
    return d


def test_special_and_huge_files_are_refused_unread_under_a_watchdog(world, special):
    s, lidar, ckpt = special, str(world["lidar"]), str(world["ckpt"])
    detect = ["detect", "--checkpoint", ckpt]
    sample = [*detect, "--sample", "tok", "--version", world["version"], "--dataroot"]
    cases = {
        "lidar_fifo": ([*detect, "--lidar", s / "pipe.pcd.bin"], "pipe.pcd.bin: LiDAR file is a FIFO"),
        "lidar_zero": ([*detect, "--lidar", "/dev/zero"], "/dev/zero: LiDAR file is a character device"),
        "lidar_2gb_sparse": ([*detect, "--lidar", s / "sparse.pcd.bin"],
                             "LiDAR file is 2000000000 bytes (1.9 GiB), over the cap of 335544320 bytes"),
        "radar_zero": ([*detect, "--lidar", lidar, "--radar", "RADAR_FRONT=/dev/zero"], "radar file is a character device"),
        "radar_fifo": ([*detect, "--lidar", lidar, "--radar", f"RADAR_FRONT={s / 'pipe.pcd'}"], "radar file is a FIFO"),
        "poses_zero": ([*detect, "--lidar", lidar, "--poses", "/dev/zero"], "/dev/zero: poses file is a character device"),
        "poses_fifo": ([*detect, "--lidar", lidar, "--poses", s / "pipe.json"], "pipe.json: poses file is a FIFO"),
        "poses_socket": ([*detect, "--lidar", lidar, "--poses", s / "sock.json"], "sock.json: poses file is a socket"),
        "poses_folder": ([*detect, "--lidar", lidar, "--poses", s], "poses file is a directory"),
        "poses_2gb_sparse": ([*detect, "--lidar", lidar, "--poses", s / "sparse.json"],
                             "poses file is 2147483648 bytes (2.0 GiB), over the cap of 268435456 bytes (256.0 MiB)"),
        "poses_100mb_zeros": ([*detect, "--lidar", lidar, "--poses", s / "sparse100m.json"],
                              "poses file is not a JSON object or list (starts with byte 0x00)"),
        "calibration_zero": ([*detect, "--lidar", lidar, "--calibration", "LIDAR_TOP=/dev/zero"],
                             "/dev/zero: calibration file is a character device"),
        "calibration_fifo": ([*detect, "--lidar", lidar, "--calibration", f"LIDAR_TOP={s / 'pipe.json'}"],
                             "calibration file is a FIFO"),
        "checkpoint_json_fifo": (["detect", "--lidar", lidar, "--checkpoint", s / "json_fifo"], "checkpoint JSON is a FIFO"),
        "checkpoint_weights_fifo": (["detect", "--lidar", lidar, "--checkpoint", s / "weights_fifo"],
                                    "checkpoint weights is a FIFO"),
        "checkpoint_weights_zero": (["detect", "--lidar", lidar, "--checkpoint", s / "weights_zero"],
                                    "checkpoint weights is a character device"),
        "checkpoint_weights_5gb": (["detect", "--lidar", lidar, "--checkpoint", s / "weights_sparse"],
                                   "checkpoint weights is 5368709120 bytes (5.0 GiB), over the cap"),
        "table_fifo": ([*sample, s / "fifo_table"], "sample_data.json: nuScenes table is a FIFO"),
        "table_truncated": ([*sample, s / "truncated_table"], "sample_annotation.json: nuScenes table is not valid JSON"),
    }
    readers = {  # readers no command reaches before another check (eval --results is_file()s it first)
        "results_zero": ("lirafusion.eval.results_json:read_results", "/dev/zero", "results file is a character device"),
        "results_fifo": ("lirafusion.eval.results_json:read_results", s / "pipe.json", "results file is a FIFO"),
        "results_2gb_zeros": ("lirafusion.eval.results_json:read_results", s / "sparse.json",
                              "results file is not a JSON object or list"),
        "devkit_results_fifo": ("lirafusion.eval.official:run_detection_eval", s / "pipe.json", "results file is a FIFO"),
        "gt_index_fifo": ("lirafusion.files:read_json", s / "pipe.json", "is a FIFO"),
    }
    got = run_watched({**{n: {"argv": [str(a) for a in argv]} for n, (argv, _) in cases.items()},
                       **{n: {"call": fn, "args": [str(p), *([str(world["root"]), world["version"]]
                                                             if "official" in fn else ["a JSON input"] if "files" in fn else [])]}
                          for n, (fn, p, _) in readers.items()}})
    refused_each(got, {**{n: names for n, (_, names) in cases.items()}, **{n: names for n, (_, _, names) in readers.items()}})
    # Each case's peak (an upper bound: what earlier cases imported stays resident in this one process).
    assert all(c["peak_mb"] < MAX_RSS_MB for c in got.values()), {n: c["peak_mb"] for n, c in got.items()}


# ----- issue 26: poses, calibration and results are checked before any work -----

NAN, INF = float("nan"), float("inf")
POSE = {"translation": [1.0, 2.0, 0.0], "rotation": [1.0, 0.0, 0.0, 0.0]}


@pytest.mark.parametrize("entry, names", [
    ({**POSE, "translation": [NAN, 0, 0]}, "'translation' must be 3 finite numbers"),
    ({**POSE, "translation": [10**400, 0, 0]}, "'translation' must be 3 finite numbers"),
    ({**POSE, "translation": [1e300, 0, 0]}, "is 1e+300 m along an axis; at most 1e+08 m"),
    ({**POSE, "rotation": [INF, 0, 0, 0]}, "'rotation' must be 4 finite numbers"),
    ({**POSE, "rotation": [1.1, 0, 0, 0]}, "'rotation' [1.1, 0.0, 0.0, 0.0] has norm 1.1;"),
    ({**POSE, "rotation": [0, 0, 0, 0]}, "has norm 0 (not a rotation)"),
    ({**POSE, "timestamp": -5}, "timestamp -5 is out of range"),
    ({**POSE, "timestamp": 10**30}, "is out of range: µs since 1970"),
    ({**POSE, "timestamp": 1.5e15}, "timestamp must be a whole number of µs, got 1500000000000000.0"),
])
def test_detect_poses_values_are_refused_before_work(world, tmp_path, caplog, capsys, entry, names):
    poses = tmp_path / "poses.json"
    poses.write_text(json.dumps({"lidar.pcd.bin": entry}))  # json writes NaN/Infinity; Python's reader takes them
    fails_cleanly(["detect", "--lidar", world["lidar"], "--poses", poses, "--checkpoint", world["ckpt"]],
                  caplog, capsys, names)
    assert f"{poses}: entry 'lidar.pcd.bin': " in caplog.text  # the file and the entry


def test_detect_poses_and_results_with_a_repeated_key_are_refused(world, tmp_path, caplog, capsys):
    from lirafusion.errors import DataFileError
    from lirafusion.eval.results_json import read_results

    poses = tmp_path / "poses.json"
    one = json.dumps(POSE)
    poses.write_text(f'{{"lidar.pcd.bin": {one}, "lidar.pcd.bin": {one}}}')
    fails_cleanly(["detect", "--lidar", world["lidar"], "--poses", poses, "--checkpoint", world["ckpt"]],
                  caplog, capsys, "poses.json: poses file has the key 'lidar.pcd.bin' twice")
    results = tmp_path / "results.json"
    meta = json.dumps({"use_camera": False, "use_lidar": True, "use_radar": True, "use_map": False, "use_external": False})
    results.write_text(f'{{"meta": {meta}, "results": {{"tok": [], "other": [], "tok": []}}}}')
    with pytest.raises(DataFileError, match="results.json: results file has the key 'tok' twice"):
        read_results(results)
    fails_cleanly(["eval", "--results", results, "--dataroot", world["root"]], caplog, capsys,
                  "has the key 'tok' twice", code=1)


def test_detect_poses_with_a_5000_digit_number_name_the_file(world, tmp_path, caplog, capsys):
    poses = tmp_path / "poses.json"
    poses.write_text('{"lidar.pcd.bin": {"translation": [' + "9" * 5000 + ', 0, 0], "rotation": [1, 0, 0, 0]}}')
    fails_cleanly(["detect", "--lidar", world["lidar"], "--poses", poses, "--checkpoint", world["ckpt"]],
                  caplog, capsys, f"{poses}: poses file cannot be read as JSON: Exceeds the limit")


@pytest.mark.parametrize("rec, names", [
    ({"translation": [0, 0, 0], "rotation": [0.5, 0, 0, 0]}, "'rotation' [0.5, 0.0, 0.0, 0.0] has norm 0.5;"),
    ({"translation": [0, 0, INF], "rotation": [1, 0, 0, 0]}, "'translation' must be 3 finite numbers"),
    ({"translation": [500, 0, 0], "rotation": [1, 0, 0, 0]}, "'translation' [500.0, 0.0, 0.0] is 500 m along an axis; at most 100 m"),
])
def test_detect_calibration_values_are_refused_before_work(world, tmp_path, caplog, capsys, rec, names):
    calib = tmp_path / "calib.json"
    calib.write_text(json.dumps(rec))
    fails_cleanly(["detect", "--lidar", world["lidar"], "--calibration", f"LIDAR_TOP={calib}",
                   "--checkpoint", world["ckpt"]], caplog, capsys, f"calib.json: calibration {names}")


def test_detect_sweep_times_out_of_range_are_refused(world, tmp_path, caplog, capsys):
    from conftest import REAL_RADAR

    def copy(name: str, src: Path = world["lidar"]) -> Path:
        shutil.copy(src, tmp_path / name)
        return tmp_path / name

    key, old = copy("a__LIDAR_TOP__9000000000000.pcd.bin"), copy("b__LIDAR_TOP__1000000.pcd.bin")
    base = ["detect", "--checkpoint", world["ckpt"], "--lidar", key]
    fails_cleanly([*base, "--lidar", old], caplog, capsys, "LiDAR sweeps 9e+06 s apart; the sweeps of one frame lie within 5 s")
    huge = copy("c__LIDAR_TOP__99999999999999999999.pcd.bin")
    fails_cleanly([*base, "--lidar", huge], caplog, capsys, "the timestamp 99999999999999999999 in its name is out of range")
    radar = copy("r__RADAR_FRONT__1000000.pcd", REAL_RADAR)
    fails_cleanly([*base, "--radar", f"RADAR_FRONT={radar}"], caplog, capsys,
                  "the LiDAR keyframe and RADAR_FRONT's newest sweeps 9e+06 s apart")


def test_a_frame_over_2_24_points_is_refused_from_the_file_sizes(tmp_path):
    from lirafusion.data.sweeps import SweepFile, assemble_lidar
    from lirafusion.errors import DataFileError

    files = []
    for i in range(2):  # each within its own cap, together over the frame's
        files.append(tmp_path / f"s{i}.pcd.bin")
        with open(files[-1], "wb") as f:
            f.truncate((2**23 + 1) * 20)  # sparse: nothing is read
    import numpy as np

    with pytest.raises(DataFileError, match=r"s0.pcd.bin: its 2 LiDAR sweeps hold 16777218 points together"):
        assemble_lidar(files[0], 0, [SweepFile(files[1], 0, np.eye(5))])


# ----- issue 26: every flag is range-checked where it is parsed -----

@pytest.mark.parametrize("argv, message", [
    (["train", "--out", "x", "--seed", "12345678901234567890123456"],
     "argument --seed: must be a whole number in 0 .. 2147483647, got 12345678901234567890123456"),
    (["train", "--out", "x", "--workers", "-1"], "argument --workers: must be a whole number in 0 .. 64, got -1"),
    (["train", "--out", "x", "--lr", "inf"], "argument --lr: must be a number in (0, 10], got inf"),
    (["train", "--out", "x", "--epochs", "0"], "argument --epochs: must be a whole number in 1 .. 10000, got 0"),
    (["train", "--out", "x", "--batch-size", "100000"], "argument --batch-size: must be a whole number in 1 .. 4096"),
    (["train", "--out", "x", "--decay-epochs", "3", "0"], "argument --decay-epochs: must be a whole number in 1 .. 10000, got 0"),
    (["train", "--out", "x", "--paste-epochs", "-1"], "argument --paste-epochs: must be a whole number in 0 .. 10000"),
    (["train", "--out", "x", "--warmup-iters", "1e3"], "argument --warmup-iters: expected a whole number, got '1e3'"),
    (["train", "--out", "x", "--max-steps", "0"], "argument --max-steps: must be a whole number in 1 .. 1000000000"),
    (["train", "--out", "x", "--radar-dropout", "1.5"], "argument --radar-dropout: must be a number in [0, 1], got 1.5"),
    (["train", "--out", "x", "--velocity-weight", "-1"], "argument --velocity-weight: must be a number in [0, 10], got -1"),
    (["simulate", "--out", "x", "--seed", "-1"], "argument --seed: must be a whole number in 0 .. 2147483647, got -1"),
    (["simulate", "--out", "x", "--jobs", "0"], "argument --jobs: must be a whole number in 1 .. 64, got 0"),
    (["queue", "--workers", "-1"], "argument --workers: must be a whole number in 0 .. 64, got -1"),
    (["queue", "--parallel", "1000"], "argument --parallel: must be a whole number in 1 .. 64, got 1000"),
    (["eval", "--threads", "0"], "argument --threads: must be a whole number in 1 .. 256, got 0"),
    (["report", "--latency-threads", "999"], "argument --latency-threads: must be a whole number in 1 .. 256, got 999"),
    (["render", "--width", "100000"], "argument --width: must be a whole number in 16 .. 8192, got 100000"),
    (["desktop", "--frame", "-1"], "argument --frame: must be a whole number in 0 .. 1000000, got -1"),
    (["desktop", "--quit-after", "nan"], "argument --quit-after: must be a number in (0, 604800], got nan"),
    (["serve", "--port", "0"], "argument --port: must be a whole number in 1 .. 65535, got 0"),
])
def test_flags_out_of_range_name_the_flag_the_value_and_the_range(argv, message, capsys):
    refused_by_argparse(argv, capsys, message)


# ----- issue 26: rewritten outputs keep their mode; new ones get the umask's -----

def test_atomic_writes_keep_the_mode(tmp_path):
    from lirafusion.files import atomic_write_text

    published = tmp_path / "published.json"
    published.write_text("old")
    for mode in (0o644, 0o600, 0o664):
        published.chmod(mode)
        atomic_write_text(published, "new")
        assert published.stat().st_mode & 0o777 == mode and published.read_text() == "new"
    old = os.umask(0o027)
    try:
        atomic_write_text(tmp_path / "new.json", "x")
    finally:
        os.umask(old)
    assert (tmp_path / "new.json").stat().st_mode & 0o777 == 0o640
