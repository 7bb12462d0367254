"""`python -m lirafusion.native build [--verbose]`: compile the native sparse ops for this machine."""

from __future__ import annotations

import argparse
import logging
import sys
import time

from lirafusion.native import library_path
from lirafusion.native.build import build


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m lirafusion.native", description=__doc__)
    p.add_argument("action", choices=["build", "path"], help="build: compile unless built; path: print the library path")
    p.add_argument("--verbose", action="store_true", help="show the compiler's output")
    args = p.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(name)s: %(message)s")
    if args.action == "path":
        sys.stdout.write(f"{library_path()}\n")
        return 0
    t0 = time.perf_counter()
    path = build(verbose=args.verbose)
    logging.getLogger("lirafusion.native").info("native sparse ops ready: %s (%.1f s)", path, time.perf_counter() - t0)
    return 0


if __name__ == "__main__":
    sys.exit(main())
