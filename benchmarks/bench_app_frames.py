"""What a software-WebGL frame of the app's 3D scene costs by its content, and in which frame after a message
batch viser's client draws a change (docs/design.md §4, "where a toggle's time goes"). Prints numbers;
asserts nothing.

    python benchmarks/bench_app_frames.py [--dataroot D --version V] [--reps 4] [--settle 1.5] [--pokes 8]

1. Frame cost by scene content: the app's drawing functions (`app.scene_draw`) add, one step at a time, the
   ego box, a box set (the keyframe's annotated boxes and their arrows), the LiDAR points, the radar points
   and arrows of demo keyframe 0 (1 LiDAR sweep), then the LiDAR points of keyframe 1 (5 sweeps). viser
   renders on demand: every scene update opens a 250 ms window of back-to-back frames. After each step has
   settled, a hidden marker node is moved `--pokes` times, 0.9 s apart (a window each), and the step prints
   the median interval from a frame begun in a window to the next, which is a frame's whole cost (its rAF
   callback, three.js's render and the canvas read-back) while the page renders continuously.
2. Which frame draws a change: on a scene of keyframe 1's points and its boxes, `--reps` times each, a
   visibility flip of a kept box node, a new box node, a props update of the shown node's points, and of its
   points and colours. "Frame 1" is the frame that drains the batch (the first rAF after the websocket
   message reached the page); the drawn frame is the first whose WebGL draw calls differ.

Headless Chromium 1280×800 as `bench_app.py` (its flags and page instrumentation, imported).
"""

from __future__ import annotations

import argparse
import os
import statistics
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from benchmarks.bench_app import CHROMIUM, FLAGS, PAGE_JS  # noqa: E402

# viser's websocket lives in a Worker: when its messages reach the page's main thread (the batch's arrival).
WORKER_JS = """
(() => { const T = window.__trace; T.msgs = []; const W = window.Worker;
  window.Worker = function (...a) { const w = new W(...a);
    w.addEventListener("message", () => T.msgs.push(performance.now())); return w; };
  window.Worker.prototype = W.prototype; })();
"""
CHANGES = ("visibility flip", "new node", "props update (points)", "props update (points+colours)")


def task_ms(trace: dict, start: float, dur: float) -> float:
    """A frame's main-thread task: the long task around its rAF callback, else the callback itself."""
    lt = next(((a, d) for a, d in sorted(trace["long"]) if a <= start + 0.5 and a + d >= start), None)
    return lt[0] + lt[1] - start if lt is not None else dur


WINDOW_MS = 250  # viser's client renders back to back this long after a scene update
FRAME_CAP_MS = 600  # a longer gap is not a frame's cost but an idle wait (the heartbeat renders once a second)


def frame_costs(page, client, steps, settle_s: float, pokes: int) -> None:
    marker = client.scene.add_icosphere("/bench_marker", radius=0.01, visible=False)
    for name, draw in steps:
        draw()
        page.wait_for_timeout(int(settle_s * 1000))  # its nodes mounted and drawn
        t0 = page.evaluate("performance.now()")
        for k in range(pokes):
            marker.position = (0.0, 0.0, 0.001 * (k % 2))  # a scene update: a 250 ms render window
            page.wait_for_timeout(900)
        t = page.evaluate("window.__trace")
        arrivals = [m for m in t["msgs"] if m >= t0]
        starts = sorted(f[0] for f in t["frames"] if f[0] >= t0)
        # A frame begun inside a window is followed at once by the next: their gap is the frame's cost.
        gaps = [b - a for a, b in zip(starts, starts[1:])
                if b - a < FRAME_CAP_MS and any(m <= a <= m + WINDOW_MS for m in arrivals)]
        med = statistics.median(gaps) if gaps else float("nan")
        q = statistics.quantiles(gaps, n=4) if len(gaps) >= 2 else [float("nan")] * 3
        print(f"  {name:<38} {len(gaps):>3} back-to-back frames, median {med:6.1f} ms (quartiles {q[0]:.1f}–{q[2]:.1f})",
              flush=True)
    marker.remove()


def change_frames(page, client, frame, reps: int) -> None:
    from app import colormap, scene_draw

    sc = client.scene
    rng = np.random.default_rng(0)
    boxes = frame.gt.boxes
    serial = [0]

    def add(b, visible=True):
        serial[0] += 1
        return sc.add_line_segments(f"{scene_draw.NODE_BOXES}/probe~{serial[0]}", scene_draw.box_segments(b),
                                    colormap.PRED_COLOR, thickness=scene_draw.BOX_LINE_WIDTH_PX,
                                    thickness_units="screen", visible=visible)

    def subset(n):
        return boxes.select(np.arange(len(boxes)) < n)

    def fresh_count():  # neither node's: the change shows in the draw calls, and so does the next flip
        return next(n for n in range(len(boxes), 0, -1) if n not in (state["n_shown"], state["n_hidden"]))

    state = {"n_shown": len(boxes), "n_hidden": len(boxes) - 1}
    with client.atomic():
        state["shown"], state["hidden"] = add(subset(state["n_shown"])), add(subset(state["n_hidden"]), visible=False)
    page.wait_for_timeout(3000)
    rows: dict[str, list] = {c: [] for c in CHANGES}
    for _ in range(reps):
        for kind in CHANGES:
            page.wait_for_timeout(1300 + int(rng.integers(0, 400)))  # off the 1 s heartbeat's phase
            t0 = page.evaluate("performance.now()")
            with client.atomic():
                if kind == "visibility flip":
                    state["hidden"].visible, state["shown"].visible = True, False
                    state["shown"], state["hidden"] = state["hidden"], state["shown"]
                    state["n_shown"], state["n_hidden"] = state["n_hidden"], state["n_shown"]
                elif kind == "new node":
                    state["shown"].remove()
                    state["n_shown"] = fresh_count()
                    state["shown"] = add(subset(state["n_shown"]))
                else:
                    state["n_shown"] = fresh_count()
                    segs = scene_draw.box_segments(subset(state["n_shown"]))
                    state["shown"].points = segs
                    if kind.endswith("colours)"):
                        state["shown"].colors = rng.integers(0, 255, segs.shape, dtype=np.uint8)
            page.wait_for_timeout(1500)
            t = page.evaluate("window.__trace")
            arrival = next((m for m in t["msgs"] if m >= t0), None)
            frames = sorted(t["frames"])
            before = [f for f in frames if arrival is not None and f[0] < arrival and f[2]]
            after = [f for f in frames if arrival is not None and f[0] >= arrival]
            idx = next((i + 1 for i, f in enumerate(after) if f[2] and before and f[2] != before[-1][2]), None)
            end = (after[idx - 1][0] + task_ms(t, *after[idx - 1][:2]) - arrival) if idx else float("nan")
            rows[kind].append((idx, end))
    for kind, r in rows.items():
        ends = [e for _, e in r if e == e]
        print(f"  {kind:<32} drawn in frame {[i for i, _ in r]} after the batch arrived; arrival -> that frame's "
              f"task end median {statistics.median(ends) if ends else float('nan'):.0f} ms", flush=True)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--dataroot", default=None)
    ap.add_argument("--version", default=None)
    ap.add_argument("--reps", type=int, default=4, help="tries of each change in part 2")
    ap.add_argument("--settle", type=float, default=1.5, help="seconds each step of part 1 settles before it is timed")
    ap.add_argument("--pokes", type=int, default=8, help="render windows timed per step of part 1")
    args = ap.parse_args()

    import viser
    from playwright.sync_api import sync_playwright

    from app import colormap, scene_draw
    from app.client_state import ClientState
    from app.frame_source import open_dataset
    from app.models import ModelRunner
    from commands.app_args import APP_DATASET
    from commands.args import resolve_dataset

    source = open_dataset(*resolve_dataset(args.dataroot, args.version, APP_DATASET), ModelRunner("lite").input_config)
    f0, f1 = (source.frame(source.token(0, i)) for i in (0, 1))
    st = ClientState()
    server = viser.ViserServer(host="127.0.0.1", port=0, verbose=False)
    clients = []
    server.on_client_connect(lambda c: clients.append(c))
    print(f"data {source.name}: keyframe 0 {len(f0.lidar):,} LiDAR / {len(f0.radar):,} radar points, "
          f"{len(f0.gt)} boxes; keyframe 1 {len(f1.lidar):,} LiDAR points; {os.cpu_count()} CPUs, "
          f"load average {os.getloadavg()[0]:.2f}", flush=True)
    with sync_playwright() as p:
        ctx = p.chromium.launch_persistent_context(tempfile.mkdtemp(), executable_path=CHROMIUM, args=FLAGS,
                                                   headless=True, viewport={"width": 1280, "height": 800})
        page = ctx.new_page()
        page.add_init_script(PAGE_JS)
        page.add_init_script(WORKER_JS)
        page.goto(f"http://127.0.0.1:{server.get_port()}/")
        while not clients:
            time.sleep(0.05)
        c = clients[0]
        c.scene.set_up_direction("+z")
        c.scene.configure_environment_map(None)  # as the app: no image-based lighting
        c.scene.configure_default_lights(True, cast_shadow=False)
        c.camera.position, c.camera.look_at = (-28.0, 0.0, 20.0), (12.0, 0.0, 0.0)
        page.wait_for_timeout(4000)

        def boxes():
            scene_draw.draw_boxes(c.scene, "gt", f0.gt.boxes, colormap.GT_COLOR, False)
            scene_draw.draw_velocities(c.scene, "gt", f0.gt.boxes, colormap.GT_COLOR)

        steps = [
            ("empty scene", lambda: None),
            ("+ ego box", lambda: scene_draw.draw_ego(c.scene, f0)),
            (f"+ {len(f0.gt)} boxes and arrows", boxes),
            (f"+ {len(f0.lidar):,} LiDAR points (keyframe 0)",
             lambda: scene_draw.draw_points(c.scene, f0, st.color_mode, st.point_size, False, False)),
            ("+ radar points and arrows",
             lambda: scene_draw.draw_points(c.scene, f0, st.color_mode, st.point_size, True, True)),
            (f"LiDAR of keyframe 1 ({len(f1.lidar):,} points)",
             lambda: scene_draw.draw_points(c.scene, f1, st.color_mode, st.point_size, True, True)),
        ]
        print("1. frame cost by scene content (each step adds to the last):", flush=True)
        frame_costs(page, c, steps, args.settle, args.pokes)
        print(f"2. which frame draws a change ({len(f1.lidar):,} points, {len(f1.gt)} boxes, {args.reps} tries each):",
              flush=True)
        c.scene.remove_by_name(f"{scene_draw.NODE_BOXES}/gt")
        change_frames(page, c, f1, args.reps)
        print(f"load average {os.getloadavg()[0]:.2f}")
        ctx.close()
    server.stop()
    return 0


if __name__ == "__main__":
    sys.exit(main())
