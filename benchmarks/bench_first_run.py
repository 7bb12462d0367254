"""The first run: `python main.py` on a fresh data folder, timed from the process start to the page answering
(HTTP 200) and to the first boxes in headless Chromium (the frame text's "model input:" line). Prints
numbers; asserts nothing.

    python benchmarks/bench_first_run.py [--data /tmp/fresh-data] [--port 8097]

The data folder is emptied first ($LIRAFUSION_DATA points there), so the demo is generated as on a fresh
clone. Needs Debian `chromium` and the `playwright` package (docs/design.md §3).
"""

from __future__ import annotations

import argparse
import os
import re
import shutil
import subprocess
import sys
import tempfile
import time
import urllib.request
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
CHROMIUM = "/usr/bin/chromium"
FLAGS = ["--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
         "--disable-background-networking", "--disable-component-update", "--disable-sync"]


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--data", default=None, help="the fresh data folder (default: a new temporary one)")
    ap.add_argument("--port", type=int, default=8097)
    ap.add_argument("--timeout", type=float, default=600.0)
    ap.add_argument("--tree", default=str(ROOT), help="the checkout whose main.py runs (a worktree: the before)")
    args = ap.parse_args()
    data = Path(args.data or tempfile.mkdtemp(prefix="lirafusion-fresh-"))
    shutil.rmtree(data, ignore_errors=True)
    env = dict(os.environ, LIRAFUSION_DATA=str(data))
    url = f"http://127.0.0.1:{args.port}"
    print(f"fresh data folder {data}, load average {os.getloadavg()[0]:.1f}")
    t0 = time.monotonic()
    proc = subprocess.Popen([sys.executable, str(Path(args.tree) / "main.py"), "--port", str(args.port)], cwd=args.tree, env=env,
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        while True:
            try:
                with urllib.request.urlopen(url, timeout=2) as r:
                    if r.status == 200:
                        break
            except OSError:
                pass
            if proc.poll() is not None or time.monotonic() - t0 > args.timeout:
                print(f"main.py exited ({proc.returncode}) or timed out before the page answered")
                return 1
            time.sleep(0.1)
        page_s = time.monotonic() - t0
        print(f"page answering {page_s:.1f} s after `python main.py`")
        from playwright.sync_api import sync_playwright

        with sync_playwright() as p:
            ctx = p.chromium.launch_persistent_context(tempfile.mkdtemp(), executable_path=CHROMIUM, args=FLAGS,
                                                       headless=True, viewport={"width": 1280, "height": 800})
            page = ctx.new_page()
            page.goto(url)
            t_page = time.monotonic()
            page.get_by_text(re.compile("first run|model input:")).first.wait_for(timeout=args.timeout * 1000)
            print(f"progress (or the viewer) shown in the page {time.monotonic() - t0:.1f} s after start "
                  f"({time.monotonic() - t_page:.1f} s after opening it)")
            page.get_by_text("model input:", exact=False).first.wait_for(timeout=args.timeout * 1000)
            print(f"first boxes {time.monotonic() - t0:.1f} s after `python main.py` (load average {os.getloadavg()[0]:.1f})")
            ctx.close()
    finally:
        proc.terminate()
        proc.wait(30)
        shutil.rmtree(data, ignore_errors=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
