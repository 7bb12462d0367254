"""Headless PNG export: Open3D renders that are not blank, box pixels where the boxes project, gate
images that differ between the gate modes, the `render` command's files, and its error messages."""

from __future__ import annotations

import json

import numpy as np
import pytest
from app_fixtures import tiny_zoo
from drive_factory import write_tiny_dataset
from PIL import Image

from app import colormap
from app.bev import BevView, BoxLayer, render_bev
from app.frame_source import open_dataset
from app.gates import summary_image
from app.headless import parse_frames, parse_settings, plan_jobs, render_frames
from app.models import UntrainedVariant
from app.offscreen import (
    BoxSet,
    Camera,
    OffscreenUnavailable,
    _explain,
    box_lineset_arrays,
    chase_camera,
    probe_backends,
)
from app.prediction import ModelSettings
from lirafusion.config import FusionMode, GateMode, HeadKind

W, H = 480, 320
COLOR_TOL = 60  # L1 distance in RGB that still counts as "the box colour" (antialiasing blends edges)


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    return write_tiny_dataset(tmp_path_factory.mktemp("offscreen"), n_scenes=1, n_keyframes=2)


@pytest.fixture(scope="module")
def zoo(dataset):
    root, _ = dataset
    return tiny_zoo(root)


@pytest.fixture(scope="module")
def source(dataset, zoo):
    root, drive = dataset
    return open_dataset(root, drive.version, zoo.input_config)


@pytest.fixture(scope="module")
def frame(source):
    return source.frame(source.token(0, 1))


@pytest.fixture(scope="module")
def renderer():
    probe = probe_backends()
    if probe.backend is None:
        pytest.skip(_explain(probe.problems))
    from app.offscreen import get_renderer

    probe.require()  # applies the environment the backend needs
    return get_renderer(W, H, probe.backend)


def near_color(img: np.ndarray, uv: np.ndarray, color, radius: int = 2) -> np.ndarray:
    """(N,) bool: some pixel within `radius` of each (u, v) has `color`."""
    out = np.zeros(len(uv), bool)
    for i, (u, v) in enumerate(np.round(uv).astype(int)):
        win = img[max(v - radius, 0) : v + radius + 1, max(u - radius, 0) : u + radius + 1].reshape(-1, 3).astype(int)
        out[i] = bool(len(win)) and bool((np.abs(win - np.array(color)).sum(axis=1) < COLOR_TOL).any())
    return out


def test_3d_render_shows_boxes_where_they_project(renderer, frame):
    cam = chase_camera(frame, W, H)
    img = renderer.render(frame, [BoxSet(frame.gt.boxes, colormap.GT_COLOR)], cam)
    assert img.shape == (H, W, 3) and img.dtype == np.uint8
    assert len(np.unique(img.reshape(-1, 3), axis=0)) > 20, "the render is blank"
    pts, idx = box_lineset_arrays(frame.gt.boxes)
    mids = 0.5 * (pts[idx[:, 0]] + pts[idx[:, 1]])
    uv, depth = cam.project(mids)
    inside = (depth > 0) & (uv[:, 0] >= 3) & (uv[:, 0] < W - 3) & (uv[:, 1] >= 3) & (uv[:, 1] < H - 3)
    assert inside.sum() >= 12
    hits = near_color(img, uv[inside], colormap.GT_COLOR)
    assert hits.mean() > 0.9, f"only {hits.sum()} of {inside.sum()} box edges drawn where they project"
    # And not everywhere: the box colour is absent far from every box.
    assert (np.abs(img[:10].astype(int) - np.array(colormap.GT_COLOR)).sum(axis=2) < COLOR_TOL).sum() == 0
    # The same frame without boxes has no box-coloured pixels at those places.
    bare = renderer.render(frame, [], cam)
    assert near_color(bare, uv[inside], colormap.GT_COLOR, radius=0).mean() < 0.2


def test_camera_projection_matches_its_matrices():
    cam = Camera(eye=(0.0, -10.0, 0.0), target=(0.0, 0.0, 0.0), width=W, height=H)
    uv, depth = cam.project(np.array([[0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]]))
    np.testing.assert_allclose(uv[0], [W / 2, H / 2])
    assert uv[1, 0] > W / 2 and uv[2, 1] < H / 2  # +x to the right, +z up in the image
    np.testing.assert_allclose(depth, 10.0)


def test_bev_box_pixels(frame):
    view = BevView(extent_m=20.0, size_px=400)
    img = render_bev(frame, [BoxLayer(frame.gt.boxes, colormap.GT_COLOR)], view)
    assert len(np.unique(img.reshape(-1, 3), axis=0)) > 20
    from lirafusion.geometry import bev_corners

    corners = bev_corners(frame.gt.boxes.center, frame.gt.boxes.lwh, frame.gt.boxes.yaw).reshape(-1, 2)
    px = view.to_pixels(corners)
    ok = (px >= 2).all(axis=1) & (px < view.size_px - 2).all(axis=1)
    assert ok.sum() >= 4
    assert near_color(img, px[ok], colormap.GT_COLOR).all()
    # The LiDAR origin is the image centre and +y is up.
    np.testing.assert_allclose(view.to_pixels(np.array([[0.0, 0.0], [0.0, 10.0]])), [[200, 200], [200, 100]])


def test_gate_images_differ_between_gate_modes(zoo, frame):
    imgs = {}
    for gate in GateMode:
        p = zoo.predict(frame, ModelSettings(True, FusionMode.FULL, gate))
        assert p.gates is not None
        imgs[gate] = summary_image(p.gates)
        assert len(np.unique(imgs[gate].reshape(-1, 3), axis=0)) > 10
    a, b = imgs[GateMode.CHANNEL_SPECIFIC], imgs[GateMode.CHANNEL_CONSTANT]
    assert a.shape != b.shape or np.abs(a.astype(int) - b.astype(int)).mean() > 1.0


def test_render_command_writes_pngs_and_metrics(dataset, tmp_path, renderer):
    from commands import build_parser

    root, drive = dataset
    parser = build_parser()
    out = tmp_path / "renders"
    args = parser.parse_args([
        "render", "--dataroot", str(root), "--version", drive.version, "--preset", "tiny", "--random-init", "--frames", "1",
        "--settings", "full:channel_constant", "early:no-radar", "--out", str(out), "--width", str(W),
        "--height", str(H), "--bev-size", "300", "--score-threshold", "0.0",
    ])
    assert args.func(args) == 0
    names = sorted(p.name for p in out.iterdir())
    scene = drive.scenes[0].name
    full = f"{scene}_001_full_cc-radar"
    early = f"{scene}_001_early-no-radar"
    assert {f"{full}_3d.png", f"{full}_bev.png", f"{full}_gates.png", f"{full}_metrics.json",
            f"{early}_3d.png", f"{early}_bev.png", f"{early}_metrics.json"} == set(names), names
    for n in names:
        if n.endswith(".png"):
            img = np.asarray(Image.open(out / n).convert("RGB"))
            assert img.std() > 5, f"{n} is blank"
    rep = json.loads((out / f"{early}_metrics.json").read_text())
    assert rep["radar_points_in"] == 0 and rep["lidar_points_in"] > 0
    assert rep["num_gt"] > 0 and "timings_ms" in rep and "total" in rep["timings_ms"]
    assert rep["timings_ms"]["total"] == pytest.approx(sum(v for k, v in rep["timings_ms"].items() if k != "total"))
    assert isinstance(rep["metrics"], dict) and {"tp", "fp", "fn", "mean_ap"} <= set(rep["metrics"])


def test_bad_arguments_name_the_problem(source):
    with pytest.raises(ValueError, match="fusion must be one of"):
        parse_settings("sideways")
    with pytest.raises(ValueError, match="neither a gate mode"):
        parse_settings("full:diagonal")
    assert parse_settings("middle:channel_constant:no-radar") == ModelSettings(False, FusionMode.MIDDLE, GateMode.CHANNEL_CONSTANT)
    assert parse_settings("lo") == ModelSettings(True, FusionMode.LO)
    # The head leads, or a zoo variant's name stands for head, fusion, gate and classes.
    assert parse_settings("trans:full:channel_constant:no-radar") == ModelSettings(
        False, FusionMode.FULL, GateMode.CHANNEL_CONSTANT, HeadKind.TRANS)
    assert parse_settings("query") == ModelSettings(True, FusionMode.QUERY, head=HeadKind.TRANS)  # TransHead only
    assert parse_settings("centerpoint_7") == ModelSettings(True, FusionMode.LO, seven_classes=True)
    assert parse_settings("trans_middle_cc:no-radar").slug == "trans_middle_cc-no-radar"
    assert parse_settings("ezfusion_lr").variant.name == "ezfusion_lr"
    with pytest.raises(ValueError, match="a fusion must follow the head"):
        parse_settings("trans")
    with pytest.raises(ValueError, match="only radar / no-radar may follow"):
        parse_settings("full_cs:channel_constant")
    assert parse_frames("0,2-3", 5) == [0, 2, 3]
    with pytest.raises(ValueError, match="out of range"):
        parse_frames("7", 2)
    from lirafusion.errors import DatasetError

    with pytest.raises(DatasetError, match="no scene named"):
        source.scene_index("scene-9999")


def test_render_refuses_an_untrained_variant_with_its_training_command(dataset, zoo, source, tmp_path, caplog):
    from commands import main

    jobs = plan_jobs(source, [source.scenes[0].name], "0", [parse_settings("trans:full"), parse_settings("lo")])
    with pytest.raises(UntrainedVariant, match="trans_full_cs is not trained .* --preset tiny --head trans --fusion full"):
        render_frames(source, zoo, jobs, tmp_path / "out")
    assert not (tmp_path / "out").exists(), "nothing is written before the check"
    root, drive = dataset
    rc = main(["render", "--dataroot", str(root), "--version", drive.version, "--preset", "tiny", "--settings",
               "futr3d_lr", "full", "--out", str(tmp_path / "cli")])
    assert rc == 2 and "futr3d_lr is not trained" in caplog.text and "python main.py train --preset tiny" in caplog.text
    assert not (tmp_path / "cli").exists()


def test_missing_backend_message_names_packages():
    msg = _explain({"import": "exit 1: ImportError: libusb-1.0.so.0: cannot open shared object file"})
    assert "libusb-1.0-0" in msg
    msg = _explain({"filament": "killed by signal 6 (the process aborted)", "legacy-egl": "exit 1: create_window failed"})
    assert "mesa-vulkan-drivers" in msg and "libegl1" in msg and "libosmesa6" in msg
    with pytest.raises(OffscreenUnavailable, match="mesa-vulkan-drivers"):
        from app.offscreen import ProbeResult

        ProbeResult(None, {"filament": "killed by signal 6"}).require()
