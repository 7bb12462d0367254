"""Issue 24 in the real browser (headless Debian Chromium, Playwright, as tests/test_app_browser.py): a control
with no effect in the current setting is disabled and says why, the live ablation's tables show every
column inside the control panel at 1280 px, with their footnotes, and the top-down button puts the page's
camera above the ego looking down.

Needs `/usr/bin/chromium` and the `playwright` package (see tests/test_app_browser.py).
"""

from __future__ import annotations

import json

import pytest

# The same tiny app and 1280 x 800 Chromium context as the first browser test (its module-scoped fixtures).
from test_app_browser import TIMEOUT_MS, VIEWPORT, app, browser_context  # noqa: F401

SLACK_PX = 1.0  # sub-pixel rounding of the layout


@pytest.fixture(scope="module")
def page(app, browser_context):
    pg = browser_context.new_page()
    pg.goto(app.url)
    pg.get_by_text("model input:", exact=False).first.wait_for(timeout=TIMEOUT_MS)
    yield pg
    pg.close()


def _choose(page, label: str, option: str) -> None:
    """Pick `option` in the dropdown labelled `label`, as a user does (open it, click the option)."""
    page.get_by_label(label, exact=True).click()
    page.get_by_role("option", name=option, exact=True).click()


def test_a_control_with_no_effect_is_disabled_and_says_why(app, page):
    session = next(iter(app.sessions.values()))
    gating, radar = page.get_by_label("gating", exact=True), page.get_by_label("radar", exact=True)
    assert gating.is_enabled() and radar.is_enabled()
    _choose(page, "fusion", "lo")
    page.get_by_text("lo has no gates", exact=False).first.wait_for(timeout=TIMEOUT_MS)
    assert gating.is_disabled() and radar.is_disabled()
    assert session.panels.model.gate.hint.startswith("no effect now: lo has no gates")
    assert page.get_by_text("Their values are kept", exact=False).first.is_visible()
    _choose(page, "fusion", "early")  # radar applies again, gating still not
    page.get_by_text("early fusion stacks the points", exact=False).first.wait_for(timeout=TIMEOUT_MS)
    assert gating.is_disabled() and radar.is_enabled()
    _choose(page, "fusion", "full")
    page.get_by_text("no effect now", exact=False).first.wait_for(state="hidden", timeout=TIMEOUT_MS)
    assert gating.is_enabled() and radar.is_enabled() and session.state.model.fusion.value == "full"


def test_the_ablation_tables_show_every_column_at_1280_px(app, page):
    from app.ablation import live_by_default

    session = next(iter(app.sessions.values()))
    page.get_by_text("Ablation (live)", exact=True).click()
    live = page.get_by_label("run ablation toggles live", exact=True)
    assert live.is_checked() == live_by_default()  # off on a 2-core machine: it would compete with toggles
    if not live.is_checked():
        live.click()
    assert session.ablation.wait(TIMEOUT_MS / 1000)
    page.get_by_text("mAP present", exact=True).first.wait_for(timeout=TIMEOUT_MS)
    page.get_by_text("paper NDS", exact=True).first.scroll_into_view_if_needed()
    st = session.ablation.status()
    page.get_by_text(f"{st.frames_total}/{st.frames_total} detections", exact=False).first.wait_for(timeout=TIMEOUT_MS)
    # The metrics panel with matched boxes (the random init matches none): the frame's GT as predictions, one
    # car turned around, shown as the panel shows a frame's summary.
    from dataclasses import replace

    import numpy as np

    from app.controller import Slot
    from app.metrics_panel import frame_summary, summary_markdown

    frame, shown = session.frame, session.controller.shown(Slot.A)
    gt = frame.gt.boxes
    yaw = gt.yaw.copy()
    yaw[0] += np.pi
    boxes = replace(gt, yaw=yaw, scores=np.full(len(gt), 0.9, np.float32))
    md = summary_markdown(frame_summary(frame, replace(shown, boxes=boxes), 0.3))
    assert "| heading err |" in md
    session.panels.metrics.frame.content = md
    page.get_by_text("heading err", exact=True).first.wait_for(timeout=TIMEOUT_MS)
    # Every table of the control panel (the ablation's two, the metrics panel's): each header cell ends inside
    # the table's container, the container does not scroll sideways, and everything is inside the viewport.
    tables = page.evaluate("""() => [...document.querySelectorAll('table')].map(t => {
        const box = t.parentElement;
        return {heads: [...t.querySelectorAll('th')].map(h => [h.textContent, h.getBoundingClientRect().right]),
                right: box.getBoundingClientRect().right, scroll: box.scrollWidth, client: box.clientWidth};
    })""")
    heads = [h for t in tables for h, _ in t["heads"]]
    assert {"paper mAP", "paper NDS", "mAP present", "30-50m", "AOE rad", "heading err"} <= set(heads), heads
    for t in tables:
        assert t["scroll"] <= t["client"] + SLACK_PX, json.dumps(t)
        assert all(r <= min(t["right"], VIEWPORT["width"]) + SLACK_PX for _, r in t["heads"]), json.dumps(t)
    for note in ("counts as AP 0", "TransHead", "no radar dropout"):
        assert page.get_by_text(note, exact=False).first.is_visible(), note
    # Unticked, the finished rows stay.
    live.click()
    page.get_by_text("live updating off", exact=False).first.wait_for(timeout=TIMEOUT_MS)
    assert page.get_by_text("paper NDS", exact=True).first.is_visible()


def test_the_top_down_button_puts_the_camera_above_the_ego_looking_down(app, page):
    """The camera the page reports back (viser's camera messages: the browser's own, after it applied the
    button's view) is straight above the ego, looks down, and has the ego's forward up the screen."""
    import threading

    import numpy as np
    from scipy.spatial.transform import Rotation

    from app import scene_draw

    session = next(iter(app.sessions.values()))
    camera = app.server.get_clients()[session.client_id].camera
    eye, target, forward = scene_draw.top_view(session.frame)
    reported = threading.Event()

    def on_camera(cam) -> None:
        if np.allclose(cam.position, eye, atol=0.5):
            reported.set()

    camera.on_update(on_camera)
    page.get_by_role("button", name="top-down", exact=True).click()
    assert reported.wait(TIMEOUT_MS / 1000), f"the page never reported the top-down camera {eye}: {camera.position}"
    w, x, y, z = camera.wxyz
    r = Rotation.from_quat([x, y, z, w]).as_matrix()  # camera -> world; the camera looks along +z, y is down
    np.testing.assert_allclose(r[:, 2], (0.0, 0.0, -1.0), atol=1e-3)  # looking straight down
    np.testing.assert_allclose(-r[:, 1], forward, atol=1e-3)  # the ego's forward is up the screen
    np.testing.assert_allclose(camera.position[:2], target[:2], atol=0.5)  # above the spot just ahead of the ego
    assert camera.position[2] - scene_draw.ground_z(session.frame) > 0.9 * scene_draw.TOP_HEIGHT_M
    assert np.linalg.norm(target[:2]) <= scene_draw.TOP_AHEAD_M + 1e-6  # and the ego (the origin) in view
    page.get_by_role("button", name="chase", exact=True).click()  # back to the default view for later tests


def test_a_click_on_a_box_in_the_page_shows_its_label(app, page):
    """viser has no hover for scene nodes: a click is the nearest thing. Seen from the top-down camera, a click
    on a GT box's centre pixel (projected through the camera the page reports) labels that box."""
    import threading

    import numpy as np
    from scipy.spatial.transform import Rotation

    from app import scene_draw

    session = next(iter(app.sessions.values()))
    camera = app.server.get_clients()[session.client_id].camera
    eye, _, _ = scene_draw.top_view(session.frame)
    reported = threading.Event()
    camera.on_update(lambda cam: reported.set() if np.allclose(cam.position, eye, atol=0.5) else None)
    page.get_by_role("button", name="top-down", exact=True).click()
    assert reported.wait(TIMEOUT_MS / 1000)
    w, x, y, z = camera.wxyz
    r = Rotation.from_quat([x, y, z, w]).as_matrix()  # camera -> world (OpenCV axes: +z ahead, +y down)
    gt = session.frame.gt.boxes
    p_cam = (gt.center - camera.position) @ r  # world -> camera, row vectors
    f = camera.image_height / 2 / np.tan(camera.fov / 2)  # viser's fov is vertical
    u = f * p_cam[:, 0] / p_cam[:, 2] + camera.image_width / 2
    v = f * p_cam[:, 1] / p_cam[:, 2] + camera.image_height / 2
    on_canvas = page.evaluate("(pts) => pts.map(([x, y]) => document.elementFromPoint(x, y)?.tagName)",
                              [[float(a), float(b)] for a, b in zip(u, v)])
    free = [i for i in range(len(gt)) if on_canvas[i] == "CANVAS"]  # not under the control panel
    assert free, f"no GT box's centre on the open canvas: {list(zip(u, v, on_canvas))}"
    i = free[0]
    name = gt.classes[int(gt.labels[i])]
    page.mouse.click(float(u[i]), float(v[i]))
    page.get_by_text(f"picked: {name} (", exact=False).first.wait_for(timeout=TIMEOUT_MS)
    assert session.picked is not None and session.scene.get_handle_by_name(scene_draw.NODE_PICKED) is not None
    page.get_by_role("button", name="chase", exact=True).click()
