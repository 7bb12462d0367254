"""The real thing: headless Debian Chromium, driven by Playwright, opens the viewer, toggles radar, waits
for the metrics panel to show the radar-off model input, and takes a screenshot that must not be blank.

Needs `/usr/bin/chromium` (apt, installed by scripts/setup.sh) and the `playwright` package (never
`playwright install`: Playwright drives the system Chromium through `executable_path`).
"""

from __future__ import annotations

import io
import shutil
import time
from pathlib import Path

import numpy as np
import pytest
from drive_factory import write_tiny_dataset

CHROMIUM = shutil.which("chromium") or "/usr/bin/chromium"
# docs/design.md §3: what headless Chromium needs on these machines (software WebGL renders viser).
CHROMIUM_FLAGS = [
    "--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
    "--disable-background-networking", "--disable-component-update", "--disable-sync",
]
TIMEOUT_MS = 180_000  # tiny models on a shared 2-core machine, software WebGL
VIEWPORT = {"width": 1280, "height": 800}


@pytest.fixture(scope="module")
def app(tmp_path_factory):
    from app.frame_source import open_dataset
    from app_fixtures import tiny_zoo

    from app.server import InspectionApp

    root, drive = write_tiny_dataset(tmp_path_factory.mktemp("browser"), n_scenes=1, n_keyframes=2)
    zoo = tiny_zoo(root)
    a = InspectionApp(open_dataset(root, drive.version, zoo.input_config), zoo, port=0)
    a.start()
    yield a
    a.stop()


@pytest.fixture(scope="module")
def browser_context(tmp_path_factory):
    sync_api = pytest.importorskip("playwright.sync_api", reason="playwright is not installed (pip install playwright)")
    if not shutil.which(CHROMIUM) and not __import__("os").path.exists(CHROMIUM):
        pytest.skip("Debian chromium is not installed (apt-get install chromium)")
    with sync_api.sync_playwright() as p:
        ctx = p.chromium.launch_persistent_context(
            str(tmp_path_factory.mktemp("chromium-profile")), executable_path=CHROMIUM, args=CHROMIUM_FLAGS,
            headless=True, viewport=VIEWPORT,
        )
        yield ctx
        ctx.close()


def test_toggle_radar_in_the_browser(app, browser_context, tmp_path):
    from PIL import Image

    page = browser_context.new_page()
    page.goto(app.url)
    # The metrics panel appears with the first detections: radar on, radar points fed to the model.
    page.get_by_text("radar on", exact=False).first.wait_for(timeout=TIMEOUT_MS)
    page.get_by_text("model input:", exact=False).first.wait_for(timeout=TIMEOUT_MS)
    from app.controller import Slot

    session = next(iter(app.sessions.values()))
    assert session.controller.shown(Slot.A).radar_points_in > 0
    session.panels.model.threshold.value = 0.0  # random weights score ~0.1: draw every box
    t0 = time.monotonic()
    page.get_by_label("radar", exact=True).click()
    page.get_by_text("radar off (0 pts)", exact=False).first.wait_for(timeout=TIMEOUT_MS)
    latency = time.monotonic() - t0
    assert session.state.model.radar is False and session.controller.shown(Slot.A).radar_points_in == 0
    # The status line tells what changed, how many boxes are drawn, and this request's time.
    shown = session.controller.shown(Slot.A)
    drawn = len(session.visible_boxes(Slot.A))
    page.get_by_text(f"{drawn} boxes drawn", exact=False).first.wait_for(timeout=TIMEOUT_MS)
    status = session.status.content
    assert "radar OFF" in status and f"{drawn} boxes drawn" in status and " ms" in status, status
    assert ("(cached)" in status) == session.controller.was_cached(Slot.A)
    page.get_by_text("radar OFF", exact=False).first.wait_for(timeout=TIMEOUT_MS)
    # Heading ticks and predicted velocity arrows are in the page's scene: one segment set per kind, a heading
    # line and a front-face X on every box (scene_draw.SEGMENTS_PER_BOX), an arrow per box predicted to move.
    _check_boxes_and_arrows(app, session, shown)
    page.wait_for_timeout(500)  # let WebGL draw the new boxes
    png = page.screenshot(path=str(tmp_path / "viewer.png"))
    img = np.asarray(Image.open(io.BytesIO(png)).convert("RGB")).astype(np.int16)
    assert img.shape[0] >= 700 and img.shape[1] >= 1200
    # Not blank: many distinct colours, and the 3D canvas (left of the panel) shows drawn points.
    assert len(np.unique(img.reshape(-1, 3), axis=0)) > 200
    canvas = img[150:, :800]
    assert canvas.std() > 10, "the 3D view is empty"
    print(f"toggle-to-metrics latency in the browser: {latency:.2f} s")

    # Export: the screenshot button asks the browser for a render (viser get_render) and sends it back as a PNG.
    page.get_by_text("Export", exact=True).click()
    with page.expect_download(timeout=TIMEOUT_MS) as dl:
        page.get_by_role("button", name="screenshot (PNG)").click()
    shot = tmp_path / "download.png"
    dl.value.save_as(shot)
    got = np.asarray(Image.open(shot).convert("RGB")).astype(np.int16)
    assert got.shape[:2] == (720, 1280) and got.std() > 10
    with page.expect_download(timeout=TIMEOUT_MS) as dl:
        page.get_by_role("button", name="detections (nuScenes JSON)").click()
    import json

    results = json.loads(Path(dl.value.path()).read_text())
    assert set(results) == {"meta", "results"} and results["meta"]["use_radar"] is False
    page.close()


def _check_boxes_and_arrows(app, session, shown) -> None:
    from app import scene_draw
    from app.controller import Slot

    scene = app.server.get_clients()[session.client_id].scene
    boxes = session.visible_boxes(Slot.A)
    pred = session.box_node(scene_draw.NODE_BOXES, Slot.A.value)
    assert pred is not None and pred.points.shape == (scene_draw.SEGMENTS_PER_BOX * len(boxes), 2, 3)
    seg = pred.points.reshape(len(boxes), scene_draw.SEGMENTS_PER_BOX, 2, 3)
    heading = seg[:, 12]  # top-face centre -> the front edge: along the box's yaw
    direction = np.arctan2(*(heading[:, 1, :2] - heading[:, 0, :2]).T[::-1])
    np.testing.assert_allclose(np.cos(direction - boxes.yaw), 1.0, atol=1e-3)
    gt = scene.get_handle_by_name(f"{scene_draw.NODE_BOXES}/gt")
    assert gt is not None and gt.points.shape[0] % scene_draw.SEGMENTS_PER_BOX == 0
    for kind, b in ((Slot.A.value, boxes), ("gt", session.frame.gt.boxes)):
        speed = np.hypot(*np.nan_to_num(b.velocity).T)
        moving = int((speed >= scene_draw.RADAR_ARROW_MIN_SPEED_MPS).sum())
        arrows = session.box_node(scene_draw.NODE_VELOCITY, kind)
        assert (arrows.points.shape if arrows is not None else (0, 2, 3)) == (3 * moving, 2, 3), kind
        assert session.counts[kind].arrows == moving
    assert session.counts["gt"].arrows > 0, "the tiny drive's agents move: their annotated velocity is drawn"
