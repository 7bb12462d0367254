"""Benchmark of the inspection app: toggle-to-new-boxes latency in a real browser, frame-stepping rate
with cached detections, and memory with several tabs open. Prints numbers; asserts nothing.

    python benchmarks/bench_app.py [--preset lite] [--dataroot D --version V] [--tabs 4] [--step-frames 8]

Needs Debian `chromium` and the `playwright` package (docs/design.md §3). Uses the demo data by default.
"""

from __future__ import annotations

import argparse
import os
import re
import statistics
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

CHROMIUM = "/usr/bin/chromium"
FLAGS = ["--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
         "--disable-background-networking", "--disable-component-update", "--disable-sync"]
TIMEOUT_MS = 600_000


def rss_mb(pid: int) -> float:
    import psutil

    return psutil.Process(pid).memory_info().rss / 2**20


def chromium_rss_mb() -> float:
    import psutil

    total = 0
    for p in psutil.process_iter(["name", "memory_info"]):
        if p.info["name"] and "chrom" in p.info["name"] and p.info["memory_info"] is not None:
            total += p.info["memory_info"].rss
    return total / 2**20


def save_screenshots(page, session, out: Path) -> None:
    """The README's browser screenshots: the viewer, the A/B compare panel, and the gates draped in 3D."""
    out.mkdir(parents=True, exist_ok=True)
    close = page.locator(".mantine-Notification-closeButton")  # "software WebGL" notice: not part of the app
    if close.count():
        close.first.click()
    session.panels.frames.frame.value = 0
    session.controller.wait_for_predictions(600)
    page.wait_for_timeout(1500)
    page.screenshot(path=str(out / "browser_viewer.png"))
    page.get_by_text("A/B compare", exact=True).click()
    page.get_by_label("compare", exact=True).click()
    page.get_by_text("only in B", exact=False).first.wait_for(timeout=TIMEOUT_MS)
    page.get_by_text("only in B", exact=False).first.scroll_into_view_if_needed()
    page.mouse.wheel(0, 200)
    page.wait_for_timeout(1500)
    page.screenshot(path=str(out / "browser_compare.png"))
    page.get_by_label("compare", exact=True).click()
    page.get_by_text("A/B compare", exact=True).click()
    page.get_by_text("Gates", exact=True).click()
    page.get_by_label("drape on ground", exact=True).click()
    page.wait_for_timeout(2500)
    page.screenshot(path=str(out / "browser_gates.png"))
    page.get_by_label("drape on ground", exact=True).click()
    page.get_by_text("Gates", exact=True).click()
    print(f"saved browser screenshots to {out}")


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--preset", default="lite")
    ap.add_argument("--dataroot", default=None)
    ap.add_argument("--version", default=None)
    ap.add_argument("--tabs", type=int, default=4)
    ap.add_argument("--step-frames", type=int, default=8, help="keyframes to step through with cached detections")
    ap.add_argument("--toggles", type=int, default=4, help="radar toggles timed (the first computes, the rest hit the cache)")
    ap.add_argument("--screenshots", default=None, help="also save browser screenshots (viewer, A/B compare, gates) here")
    ap.add_argument("--screenshots-only", action="store_true", help="save the screenshots and skip the measurements")
    args = ap.parse_args()

    import torch
    from playwright.sync_api import sync_playwright

    from app.controller import Slot
    from app.frame_source import open_dataset
    from app.models import ModelZoo
    from app.server import InspectionApp
    from commands.app_args import APP_DATASET
    from commands.args import resolve_dataset

    torch.set_num_threads(int(os.environ.get("OMP_NUM_THREADS", "2")))
    zoo = ModelZoo(args.preset)
    source = open_dataset(*resolve_dataset(args.dataroot, args.version, APP_DATASET), zoo.input_config)
    app = InspectionApp(source, zoo, port=0)
    url = app.start()
    print(f"app {url}, preset {args.preset}, data {source.name}, {os.cpu_count()} CPUs, torch threads {torch.get_num_threads()}")
    rss0 = rss_mb(os.getpid())

    with sync_playwright() as p:
        ctx = p.chromium.launch_persistent_context(tempfile.mkdtemp(), executable_path=CHROMIUM, args=FLAGS,
                                                   headless=True, viewport={"width": 1280, "height": 800})
        page = ctx.new_page()
        t0 = time.monotonic()
        page.goto(url)
        page.get_by_text("model input:", exact=False).first.wait_for(timeout=TIMEOUT_MS)
        session = next(iter(app.sessions.values()))
        first = session.controller.shown(Slot.A)
        print(f"first page load to first detections: {time.monotonic() - t0:.2f} s "
              f"({first.model_name}, model {first.timings.total:.0f} ms)")

        if args.screenshots_only:
            save_screenshots(page, session, Path(args.screenshots or "assets/screenshots"))
            ctx.close()
            app.stop()
            return 0

        # 1. Toggle radar in the browser; time until the metrics panel shows the new model input
        #    (the panel is updated in the same step that draws the new boxes).
        lat = []
        for i in range(args.toggles):
            want_off = i % 2 == 0
            t0 = time.monotonic()
            page.get_by_label("radar", exact=True).click()
            # The metrics panel changes in the same step that draws the new boxes.
            radar_text = re.compile(r"LiDAR, 0 radar points" if want_off else r"LiDAR, [1-9][0-9]* radar points")
            page.get_by_text(radar_text).first.wait_for(timeout=TIMEOUT_MS)
            lat.append(time.monotonic() - t0)
            kind = "computed" if i == 0 else "cached"  # radar on was computed for the first page load
            print(f"toggle {i + 1} (radar {'off' if want_off else 'on'}, {kind}): {lat[-1]:.2f} s click -> new boxes "
                  f"in the browser (server side request -> drawn {session.last_draw_latency_s:.2f} s)")

        # 2. Frame stepping with cached detections: compute the detections first, then click "next".
        sc = source.scenes[session.state.scene_index]
        n = min(args.step_frames, len(sc.sample_tokens))
        t0 = time.monotonic()
        for tok in sc.sample_tokens[:n]:
            session.controller.compute(tok, session.state.model)
            source.frame(tok)
        print(f"precomputed {n} frames' detections in {time.monotonic() - t0:.1f} s")
        page.get_by_label("frame", exact=True)  # the slider exists
        session.panels.frames.frame.value = 0
        page.get_by_text(f"frame 1/{len(sc.sample_tokens)}", exact=False).first.wait_for(timeout=TIMEOUT_MS)
        t0 = time.monotonic()
        for i in range(1, n):
            page.get_by_role("button", name="next ▶").click()
            page.get_by_text(f"frame {i + 1}/{len(sc.sample_tokens)}", exact=False).first.wait_for(timeout=TIMEOUT_MS)
            session.controller.wait_for_predictions(60)
        dt = time.monotonic() - t0
        print(f"frame stepping with cached detections (browser click -> new frame text, boxes drawn): "
              f"{(n - 1) / dt:.2f} frames/s over {n - 1} steps")
        t0 = time.monotonic()
        for _ in range(n):
            session.step(+1, wrap=True)
        dt = time.monotonic() - t0
        print(f"frame stepping server side (load cached frame + draw points/boxes/labels + send): {n / dt:.1f} frames/s")

        if args.screenshots:
            save_screenshots(page, session, Path(args.screenshots))

        # 3. Memory with several tabs open.
        pages = [page]
        for _ in range(args.tabs - 1):
            pg = ctx.new_page()
            pg.goto(url)
            pg.get_by_text("model input:", exact=False).first.wait_for(timeout=TIMEOUT_MS)
            pages.append(pg)
        time.sleep(2)
        print(f"{len(pages)} tabs open ({len(app.sessions)} sessions): server RSS {rss_mb(os.getpid()):.0f} MB "
              f"(was {rss0:.0f} MB after start, before any tab), Chromium total RSS {chromium_rss_mb():.0f} MB")
        stats = app.ctx.worker.stats()
        print(f"worker: {stats['runs']} model runs, {stats['cached']} cached results, {stats['cache_bytes'] / 2**20:.1f} MB cached")
        if lat:
            print(f"toggle latency: computed {lat[0]:.2f} s, "
                  f"cached median {statistics.median(lat[1:]) if len(lat) > 1 else float('nan'):.2f} s")
        ctx.close()
    app.stop()
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
