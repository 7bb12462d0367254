"""Benchmark of the inspection app: first page load to first detections (after the start-up warm-up),
toggle-to-new-boxes latency in a real browser (computed and cached), frame-stepping rate with cached
detections, memory with several tabs open, and (--ablation) the live ablation panel. Prints numbers;
asserts nothing.

    python benchmarks/bench_app.py [--preset lite] [--dataroot D --version V] [--tabs 4] [--step-frames 8]
                                   [--computed-toggles 3] [--cold] [--ablation]

The toggles run with the live ablation off, so a "computed" toggle really runs the model (with it on, the
current frame's other settings are computed in the background and toggles become cache hits).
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
from dataclasses import dataclass
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

CHROMIUM = "/usr/bin/chromium"
FLAGS = ["--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
         "--disable-background-networking", "--disable-component-update", "--disable-sync"]
TIMEOUT_MS = 600_000

# What the page does, on its own clock (installed in every run): every requestAnimationFrame callback (start,
# duration, and what it drew: the WebGL draw calls' mode, count and instance count, which change in the frame
# that draws new boxes), the main thread's long tasks (a frame's task ends when the canvas is read back for
# compositing, docs/design.md §4), every pointerdown, and when the text the benchmark waits for first appeared
# in the page (`want`, armed before each action; a MutationObserver, no polling).
PAGE_JS = """
(() => {
  const T = window.__trace = {frames: [], long: [], clicks: [], want: /model input:/, seen: null};
  let draws = [];
  for (const C of [window.WebGL2RenderingContext, window.WebGLRenderingContext]) {
    if (!C) continue;
    for (const [f, n, i] of [["drawArrays", 2, -1], ["drawElements", 1, -1], ["drawArraysInstanced", 2, 3],
                             ["drawElementsInstanced", 1, 4]]) {
      const orig = C.prototype[f];
      if (orig) C.prototype[f] = function (...a) { draws.push(a[0] + ":" + a[n] + ":" + (i < 0 ? 1 : a[i])); return orig.apply(this, a); };
    }
  }
  const raf = window.requestAnimationFrame.bind(window);
  window.requestAnimationFrame = (cb) => raf((t) => { const s = performance.now(); draws = []; cb(t);
    T.frames.push([s, performance.now() - s, draws.join(" ")]); });
  try { new PerformanceObserver((l) => { for (const e of l.getEntries()) T.long.push([e.startTime, e.duration]); })
          .observe({type: "longtask", buffered: true}); } catch (e) {}
  document.addEventListener("pointerdown", () => T.clicks.push(performance.now()), true);
  new MutationObserver(() => { if (T.want && T.seen === null && document.body && T.want.test(document.body.textContent))
      T.seen = performance.now(); })
    .observe(document, {subtree: true, childList: true, characterData: true});  // no documentElement yet
})();
"""


def arm(page, pattern: re.Pattern) -> float:
    """Watch for `pattern` in the page's text from now on; returns the page clock (ms)."""
    return page.evaluate("(src) => { const T = window.__trace; T.want = new RegExp(src); T.seen = null;"
                         " if (T.want.test(document.body.textContent)) throw new Error('already shown: ' + src);"
                         " return performance.now(); }", pattern.pattern)


@dataclass
class PageTimes:
    """One action on the page's clock (ms from the click, or from navigation start for the first load)."""

    text_ms: float  # the awaited text is in the page
    boxes_ms: float  # the frame that draws the new boxes is composited
    frames: int  # rAF frames from the click to that frame, both included
    frame_ms: list[int]  # their task durations (the long task around each, else the rAF callback's own time)
    by_draws: bool  # that frame was found by its draw calls (else: the first frame after the text)


def page_times(page, since_ms: float | None) -> PageTimes:
    """`since_ms` None: from navigation start (the page load); else from the first pointerdown after it.

    The boxes are drawn in the first frame after the click whose WebGL draw calls differ from the last frame's
    before it (nothing else in the scene changes on a toggle or a step); they are on screen when that frame's
    task ends: its long task's end (frames here take 50+ ms), else the following frame's start. Where the draw
    calls do not tell (the page load, or a change that keeps every count), the first frame after the text is
    taken: viser's client applies a batch at the start of a frame that three.js still renders with the old
    scene, React commits the batch's nodes and text right after, and the next frame draws them."""
    t = page.evaluate("window.__trace")
    if since_ms is None:
        origin = 0.0
    else:
        origin = next((c for c in t["clicks"] if c >= since_ms), float("nan"))
    seen = t["seen"] if t["seen"] is not None else float("nan")
    frames = sorted(t["frames"])
    longs = sorted(t["long"])

    def task_end(start: float, dur: float) -> float:
        lt = next(((a, d) for a, d in longs if a <= start + 0.5 and a + d >= start), None)
        return lt[0] + lt[1] if lt is not None else start + dur

    before = [f for f in frames if f[0] < origin and f[2]]
    changed = [f for f in frames if f[0] >= origin and f[2] and before and f[2] != before[-1][2]]
    by_draws = since_ms is not None and bool(changed) and changed[0][0] <= seen + 1000
    after = changed if by_draws else [f for f in frames if f[0] > seen]
    if after:
        s0, d0 = after[0][:2]
        end = task_end(s0, d0)
        nxt = [f for f in frames if f[0] > s0]
        if end == s0 + d0 and nxt:  # no long task seen: the next frame starts once this one is composited
            end = nxt[0][0]
    else:
        end = float("nan")
    window = [f for f in frames if origin <= f[0] <= (after[0][0] if after else seen)]
    return PageTimes(seen - origin, end - origin, len(window), [round(task_end(a, d) - a) for a, d, _ in window],
                     by_draws)


class MessageTrace:
    """Every message the server queues for a tab, by type: count and msgpack bytes (binary arrays included)."""

    def __init__(self):
        import msgspec
        from viser.infra import _infra

        self.on = False
        self.rows: list[tuple[str, int]] = []
        orig = _infra.WebsockMessageHandler.queue_message
        trace = self

        def queue_message(handler, message):
            if trace.on:
                bufs: list = []
                n = len(msgspec.msgpack.encode(message.as_serializable_dict(bufs))) + sum(b.nbytes for b in bufs)
                name = type(message).__name__
                if name == "GuiUpdateMessage":
                    name += "(" + ",".join(sorted(message.updates)) + ")"
                trace.rows.append((name, n))
            orig(handler, message)

        _infra.WebsockMessageHandler.queue_message = queue_message

    def start(self) -> None:
        self.rows, self.on = [], True

    def report(self) -> str:
        self.on = False
        by: dict[str, list[int]] = {}
        for name, n in self.rows:
            by.setdefault(name, []).append(n)
        parts = sorted(by.items(), key=lambda kv: -sum(kv[1]))
        total = sum(n for _, n in self.rows)
        return (f"{len(self.rows)} messages, {total / 1024:.1f} KiB: "
                + ", ".join(f"{k} x{len(v)} {sum(v) / 1024:.1f} KiB" for k, v in parts[:10]))


class TimelineTrace:
    """Chromium's own timeline (CDP Tracing, devtools.timeline) of one toggle: the renderer main thread's time
    by event (Layout, Paint, RunTask, FunctionCall, ...), self time, top events."""

    CATEGORIES = "devtools.timeline,disabled-by-default-devtools.timeline,v8.execute,blink,gpu,cc"

    def __init__(self, cdp):
        self.cdp, self.events, self.verbose = cdp, [], bool(os.environ.get("BENCH_APP_TIMELINE_VERBOSE"))
        cdp.on("Tracing.dataCollected", lambda e: self.events.extend(e["value"]))
        self.done = False
        cdp.on("Tracing.tracingComplete", lambda e: setattr(self, "done", True))

    def start(self) -> None:
        self.events, self.done = [], False
        self.cdp.send("Tracing.start", {"categories": self.CATEGORIES, "transferMode": "ReportEvents"})

    def stop(self, page) -> str:
        self.cdp.send("Tracing.end")
        for _ in range(200):
            if self.done:
                break
            page.wait_for_timeout(50)
        ev = self.events
        names = {(e.get("pid"), e.get("tid")): e["args"]["name"] for e in ev
                 if e.get("ph") == "M" and e.get("name") == "thread_name"}
        by_thread: dict[str, dict[str, float]] = {}
        for e in ev:
            if e.get("ph") != "X" or "dur" not in e:
                continue
            t = names.get((e.get("pid"), e.get("tid")), "?")
            d = by_thread.setdefault(t, {})
            d[e["name"]] = d.get(e["name"], 0.0) + e["dur"] / 1e3
        gpu = [e for e in ev if e.get("ph") == "X" and e.get("name") == "WebGL" and "dur" in e]
        reads = [e for e in ev if e.get("ph") == "X" and e.get("name") == "GLES2::ReadPixels" and "dur" in e]
        out = [f"WebGL work in the GPU process {sum(e['dur'] for e in gpu) / 1e3:.0f} ms in {len(gpu)} tasks "
               f"(max {max((e['dur'] for e in gpu), default=0) / 1e3:.0f}); the page waited on {len(reads)} canvas "
               f"read-backs {sum(e['dur'] for e in reads) / 1e3:.0f} ms"]
        for t in ("CrRendererMain", "CrGpuMain") if self.verbose else ():
            d = by_thread.get(t)
            if d:
                top = sorted(d.items(), key=lambda kv: -kv[1])[:8]
                out.append(f"{t}: " + ", ".join(f"{k} {v:.0f}" for k, v in top))
        return " | ".join(out) + " (ms, nested events overlap)"


class JsProfile:
    """The page's JavaScript CPU profile of one toggle (CDP Profiler, 200 us samples): self time by function."""

    def __init__(self, cdp):
        self.cdp = cdp
        cdp.send("Profiler.enable")
        cdp.send("Profiler.setSamplingInterval", {"interval": 200})

    def start(self) -> None:
        self.cdp.send("Profiler.start")

    def stop(self, top: int = 14) -> str:
        prof = self.cdp.send("Profiler.stop")["profile"]
        nodes = {n["id"]: n for n in prof["nodes"]}
        dts = prof.get("timeDeltas", [])
        self_ms: dict[str, float] = {}
        for sid, dt in zip(prof.get("samples", []), dts[1:] + [0]):
            cf = nodes[sid]["callFrame"]
            key = f"{cf['functionName'] or '(anon)'}@{cf['lineNumber'] + 1}:{cf['columnNumber'] + 1}" \
                if cf.get("url") else cf["functionName"] or "(anon)"
            self_ms[key] = self_ms.get(key, 0.0) + dt / 1e3
        busy = {k: v for k, v in self_ms.items() if k != "(idle)"}
        return (f"JS profile: busy {sum(busy.values()):.0f} ms (idle {self_ms.get('(idle)', 0):.0f}): "
                + ", ".join(f"{k} {v:.1f}" for k, v in sorted(busy.items(), key=lambda kv: -kv[1])[:top]))


def page_trace(page, since_ms: float) -> str:
    """The page's long tasks and rAF work after `since_ms` (page clock), from the click on."""
    t = page.evaluate("window.__trace")
    click = next((c for c in t["clicks"] if c >= since_ms), since_ms)
    frames = [(a - click, d) for a, d, _ in t["frames"] if a >= click]
    long = [(a - click, d) for a, d in t["long"] if a >= click]
    return (f"page: {len(frames)} rAF frames in the 1.5 s after the click, {sum(d for _, d in frames):.0f} ms of rAF "
            f"callbacks | long tasks {len(long)}, {sum(d for _, d in long):.0f} ms: "
            + ", ".join(f"{a:.0f}+{d:.0f}" for a, d in long))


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


# The model-input line of the frame text and the metrics panel, radar off / on.
RADAR_OFF_TEXT = re.compile(r"radar off \(0 pts\)|LiDAR, 0 radar points")
RADAR_ON_TEXT = re.compile(r"radar sweeps? \([1-9][0-9,]* pts\)|LiDAR, [1-9][0-9]* radar points")


def ablation_phase(page, session, timeout_s: float) -> None:
    """Switch the live ablation on in the browser; time computed frame steps while it runs, and the whole run."""
    from app.controller import Slot

    page.get_by_text("Ablation (live)", exact=True).click()
    t0 = time.monotonic()
    page.get_by_label("run ablation toggles live", exact=True).click()
    n = len(session.ctx.source.scenes[session.state.scene_index].sample_tokens)
    for idx in (n - 1, n - 2):  # frames no one computed yet: each step is a model run that must preempt
        time.sleep(3)  # the ablation is running
        before = session.ctx.worker.stats()["preemptions"]
        session.panels.frames.frame.value = idx  # what a slider edit sends
        session.controller.wait_for_predictions(TIMEOUT_MS / 1000)
        shown = session.controller.shown(Slot.A)
        print(f"computed frame step during the live ablation: server side request -> drawn "
              f"{session.last_draw_latency_s:.2f} s (model run {shown.wall_ms / 1e3:.2f} s, "
              f"{session.ctx.worker.stats()['preemptions'] - before} background runs preempted)")
    done = session.ablation.wait(timeout_s)
    st = session.ablation.status()
    print(f"live ablation: {st.frames_done}/{st.frames_total} detections, {sum(r.metrics is not None for r in st.rows)}"
          f"/{len(st.rows)} rows in {time.monotonic() - t0:.1f} s{'' if done else ' (timed out)'}")
    page.get_by_text("mAP 0-20m", exact=False).first.wait_for(timeout=TIMEOUT_MS)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--preset", default="lite")
    ap.add_argument("--dataroot", default=None)
    ap.add_argument("--version", default=None)
    ap.add_argument("--tabs", type=int, default=4)
    ap.add_argument("--step-frames", type=int, default=8, help="keyframes to step through with cached detections")
    ap.add_argument("--toggles", type=int, default=4, help="radar toggles timed (the first computes, the rest hit the cache)")
    ap.add_argument("--computed-toggles", type=int, default=3,
                    help="more computed radar toggles, one on each of the next keyframes")
    ap.add_argument("--cold", action="store_true", help="open the page at once instead of after the models' warm-up")
    ap.add_argument("--ablation", action="store_true",
                    help="also switch the live ablation on in the browser, time it, and time a toggle while it runs")
    ap.add_argument("--ablation-timeout", type=float, default=1200.0)
    ap.add_argument("--screenshots", default=None, help="also save browser screenshots (viewer, A/B compare, gates) here")
    ap.add_argument("--screenshots-only", action="store_true", help="save the screenshots and skip the measurements")
    ap.add_argument("--trace", action="store_true",
                    help="per toggle: the messages sent by type and size, and the page's websocket, rAF and long-task timeline")
    args = ap.parse_args()

    import torch
    from playwright.sync_api import sync_playwright

    from app.controller import Slot
    from app.frame_source import open_dataset
    from app.models import ModelRunner
    from app.server import InspectionApp
    from commands.app_args import APP_DATASET
    from commands.args import resolve_dataset

    torch.set_num_threads(int(os.environ.get("OMP_NUM_THREADS", "2")))
    trace = MessageTrace() if args.trace else None
    zoo = ModelRunner(args.preset)
    source = open_dataset(*resolve_dataset(args.dataroot, args.version, APP_DATASET), zoo.input_config)
    app = InspectionApp(source, zoo, port=0, live_ablation=False)
    t_start = time.monotonic()
    url = app.start()
    print(f"app {url}, preset {args.preset}, data {source.name}, {os.cpu_count()} CPUs, torch threads {torch.get_num_threads()}, "
          f"load average {os.getloadavg()[0]:.1f}")
    warm = getattr(app.ctx, "warmup", None)
    if warm is not None and not args.cold:
        warm.wait(TIMEOUT_MS / 1000)
        print(f"warm-up: {warm.total} models built and run once in {time.monotonic() - t_start:.1f} s")
    rss0 = rss_mb(os.getpid())
    computed_browser, computed_server, computed_model, cached_browser, cached_server = [], [], [], [], []
    computed_page, cached_page = [], []  # click -> boxes composited, on the page's clock (s)

    with sync_playwright() as p:
        ctx = p.chromium.launch_persistent_context(tempfile.mkdtemp(), executable_path=CHROMIUM, args=FLAGS,
                                                   headless=True, viewport={"width": 1280, "height": 800})
        page = ctx.new_page()
        page.add_init_script(PAGE_JS)
        if trace is not None:
            cdp = ctx.new_cdp_session(page)
            timeline = TimelineTrace(cdp)
            js_profile = JsProfile(cdp) if os.environ.get("BENCH_APP_JS_PROFILE") else None
        if trace is not None and js_profile is not None:
            js_profile.start()
        t0 = time.monotonic()
        page.goto(url)
        page.get_by_text("model input:", exact=False).first.wait_for(timeout=TIMEOUT_MS)
        session = next(iter(app.sessions.values()))
        first = session.controller.shown(Slot.A)
        first_s = time.monotonic() - t0
        page.wait_for_timeout(500)  # the frame after the text
        first_page = page_times(page, None)
        print(f"first page load to first detections: {first_page.boxes_ms / 1e3:.2f} s to the boxes on the page's clock "
              f"(navigation start -> the text {first_page.text_ms / 1e3:.2f} s -> the next frame composited); "
              f"{first_s:.2f} s by Playwright (goto -> text seen) "
              f"({first.model_name}, model {first.timings.total:.0f} ms, {'cold' if args.cold or warm is None else 'warm'} start)")
        if trace is not None:
            t = page.evaluate("window.__trace")
            long = [(round(a), round(d)) for a, d in t["long"] if a <= first_page.boxes_ms]
            print(f"  page load: long tasks before the boxes {sum(d for _, d in long)} ms: {long}")
            if js_profile is not None:
                print(f"  load {js_profile.stop(top=20)}")

        if args.screenshots_only:
            save_screenshots(page, session, Path(args.screenshots or "assets/screenshots"))
            ctx.close()
            app.stop()
            return 0

        # 1. Toggle radar in the browser; time until the metrics panel shows the new model input
        #    (the panel is updated in the same step that draws the new boxes).
        lat = []
        radar_on = True

        def toggle_radar(label: str, computed: bool) -> None:
            nonlocal radar_on
            radar_on = not radar_on
            want = RADAR_ON_TEXT if radar_on else RADAR_OFF_TEXT
            if trace is not None:
                page.wait_for_timeout(1000)  # the page idle: the trace holds this toggle only
                trace.start()
                timeline.start()
                if js_profile is not None:
                    js_profile.start()
            since = arm(page, want)
            t0, p0 = time.monotonic(), time.perf_counter()
            page.get_by_label("radar", exact=True).click()
            # The metrics panel changes in the same step that draws the new boxes.
            page.get_by_text(want).first.wait_for(timeout=TIMEOUT_MS)
            browser_s, server_s = time.monotonic() - t0, session.last_draw_latency_s
            page.wait_for_timeout(400)  # the frame that draws the boxes
            pt = page_times(page, since)
            (computed_page if computed else cached_page).append(pt.boxes_ms / 1e3)
            click_s = session.controller.requested_at - p0  # click -> the tab's callback ran on the server
            shown = session.controller.shown(Slot.A)
            (computed_browser if computed else cached_browser).append(browser_s)
            (computed_server if computed else cached_server).append(server_s)
            if computed:
                computed_model.append(shown.wall_ms / 1e3)
            print(f"toggle {label} (radar {'on' if radar_on else 'off'}, {'computed' if computed else 'cached'}): "
                  f"{pt.boxes_ms / 1e3:.2f} s click -> new boxes on the page's clock (pointerdown -> text "
                  f"{pt.text_ms / 1e3:.2f} s; {'the frame whose draw calls changed' if pt.by_draws else 'the next frame'} "
                  f"composited; {pt.frames} frames, tasks {pt.frame_ms} ms); "
                  f"{browser_s:.2f} s by Playwright (click call -> text seen) "
                  f"(click reached the server after {click_s:.2f} s; server side request -> drawn {server_s:.2f} s"
                  + (f", model run {shown.wall_ms / 1e3:.2f} s)" if computed else ")"))
            if trace is not None:
                page.wait_for_timeout(1500)  # what follows the text (late frames, panel updates) counts too
                print(f"  server: {trace.report()}")
                print(f"  chromium timeline: {timeline.stop(page)}")
                if js_profile is not None:
                    print(f"  {js_profile.stop()}")
                print(f"  {page_trace(page, since)}")

        for i in range(args.toggles):
            toggle_radar(str(i + 1), computed=i == 0)  # radar on was computed for the first page load
            lat.append(computed_browser[-1] if i == 0 else cached_browser[-1])
        sc0 = source.scenes[session.state.scene_index]
        for j in range(1, min(args.computed_toggles, len(sc0.sample_tokens) - 1) + 1):
            session.panels.frames.frame.value = j  # the new frame's detections compute here, untimed
            page.get_by_text(f"frame {j + 1}/{len(sc0.sample_tokens)}", exact=False).first.wait_for(timeout=TIMEOUT_MS)
            session.controller.wait_for_predictions(TIMEOUT_MS / 1000)
            page.get_by_text(RADAR_ON_TEXT if radar_on else RADAR_OFF_TEXT).first.wait_for(timeout=TIMEOUT_MS)
            toggle_radar(f"on frame {j + 1}", computed=True)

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
        steps = []
        for i in range(1, n):
            want = re.compile(re.escape(f"frame {i + 1}/{len(sc.sample_tokens)}") + r"(?!\d)")
            since = arm(page, want)
            page.get_by_role("button", name="next ▶").click()
            page.get_by_text(want).first.wait_for(timeout=TIMEOUT_MS)
            session.controller.wait_for_predictions(60)
            page.wait_for_timeout(400)
            steps.append(page_times(page, since).boxes_ms / 1e3)
        dt = time.monotonic() - t0
        print(f"frame stepping with cached detections: click -> new frame drawn {statistics.median(steps):.2f} s median on "
              f"the page's clock ({steps}); {(n - 1) / dt:.2f} steps/s by Playwright over {n - 1} steps (400 ms pause each)")
        t0 = time.monotonic()
        for _ in range(n):
            session.step(+1, wrap=True)
        dt = time.monotonic() - t0
        print(f"frame stepping server side (load cached frame + draw points/boxes/labels + send): {n / dt:.1f} frames/s")

        if args.screenshots:
            save_screenshots(page, session, Path(args.screenshots))

        if args.ablation and hasattr(session, "ablation"):
            ablation_phase(page, session, args.ablation_timeout)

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
        def med(v: list[float]) -> float:
            return statistics.median(v) if v else float("nan")

        print(f"SUMMARY page clock (click -> boxes composited): first boxes {first_page.boxes_ms / 1e3:.2f} s, computed "
              f"toggle median {med(computed_page):.2f} s, cached {med(cached_page):.2f} s | Playwright (click call -> text "
              f"seen): first detections {first_s:.2f} s, computed {med(computed_browser):.2f} s, cached "
              f"{med(cached_browser):.2f} s | server: computed {med(computed_server):.2f} s (model run "
              f"{med(computed_model):.2f} s; n={len(computed_browser)}), cached {med(cached_server):.2f} s "
              f"(n={len(cached_browser)}) | load average {os.getloadavg()[0]:.1f}")
        ctx.close()
    app.stop()
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
