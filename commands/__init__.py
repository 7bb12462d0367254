"""The command line: `python main.py [serve|render|desktop|simulate|train|queue|eval|detect|report] ...`.

One module per subcommand, each with `register(subparsers, common)`. Building the parser imports no
torch, viser or Open3D: every heavy import happens inside a command's run function, and only here
(library modules import what they need at the top), so `main.py --help` stays fast.
"""

from __future__ import annotations

import argparse
import json
import logging
import sys

from commands import desktop, detect, eval as eval_command, queue, render, report, serve, simulate, train
from commands.args import EXIT_BAD_INPUT
from lirafusion.errors import LiraFusionError

log = logging.getLogger(__name__)

SUBCOMMANDS = (serve, render, desktop, simulate, train, queue, eval_command, report, detect)
DEFAULT_COMMAND = "serve"


def build_parser() -> argparse.ArgumentParser:
    common = argparse.ArgumentParser(add_help=False)
    common.add_argument("-v", "--verbose", action="store_true", help="debug logging")
    p = argparse.ArgumentParser(
        prog="main.py", parents=[common],
        description="lirafusion: LiDAR-radar fusion 3D detection (LiRaFusion) - inspection app, simulator, "
        "training, evaluation and detection on your own point files.",
    )
    sub = p.add_subparsers(dest="command")
    for command in SUBCOMMANDS:
        command.register(sub, common)
    return p


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    parser = build_parser()
    if not argv or argv[0].startswith("-") and argv[0] not in ("-h", "--help"):
        argv = [DEFAULT_COMMAND, *argv]
    args = parser.parse_args(argv)
    logging.basicConfig(
        level=logging.DEBUG if args.verbose else logging.INFO, format="%(asctime)s %(levelname)s %(name)s: %(message)s"
    )
    if not hasattr(args, "func"):
        parser.print_help()
        return 2
    try:
        return int(args.func(args) or 0)
    except (LiraFusionError, OSError, ValueError, RecursionError) as e:
        # Bad input (a file, a folder, a value): one line naming it, no traceback (with -v, at debug).
        log.debug("traceback of the error below", exc_info=True)
        log.error("%s", describe_error(e))
        return EXIT_BAD_INPUT


def describe_error(e: BaseException) -> str:
    """One line naming the thing that is wrong."""
    if isinstance(e, OSError) and e.filename is not None:
        return f"{e.filename}: {e.strerror or e}"
    if isinstance(e, json.JSONDecodeError):
        return f"broken JSON: {e}"
    if isinstance(e, RecursionError):
        return "a JSON file nested too deeply to read (a damaged or hostile sidecar)"
    return str(e).splitlines()[0] if str(e) else type(e).__name__
