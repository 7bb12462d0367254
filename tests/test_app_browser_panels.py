"""Issue 24 in the real browser (headless Debian Chromium, Playwright, as tests/test_app_browser.py): a control
with no effect in the current setting is disabled and says why, and the live ablation's tables show every
column inside the control panel at 1280 px, with their footnotes.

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
