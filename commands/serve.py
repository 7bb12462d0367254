"""`main.py serve` (the default command): the inspection app in the browser."""

from __future__ import annotations

import argparse
import logging

from app.defaults import DEFAULT_HOST, DEFAULT_PORT
from commands.app_args import add_app_args, open_app_deferred
from commands.args import port_number

log = logging.getLogger(__name__)


def register(subparsers, common: argparse.ArgumentParser) -> None:
    p = subparsers.add_parser("serve", parents=[common], help="serve the inspection app in the browser (default)")
    p.add_argument("--host", default=DEFAULT_HOST, help=f"interface to bind (default {DEFAULT_HOST}: this machine only)")
    p.add_argument("--port", type=port_number, default=DEFAULT_PORT)
    add_app_args(p)
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from app.server import InspectionApp, check_bind, is_loopback, serve_forever

    # Before anything loads: viser itself would retry forever on an address it cannot bind.
    port = check_bind(args.host, args.port)
    if port != args.port:
        log.warning("port %d is taken or not allowed here: serving on port %d instead", args.port, port)
    if not is_loopback(args.host):
        log.warning("--host %s is reachable from other machines, and the app has no authentication: "
                    "anyone who can reach port %d can use it", args.host, port)
    # The page answers at once; the data (on the first run, the demo's generation) is opened behind it.
    zoo, load, loading = open_app_deferred(args)
    serve_forever(InspectionApp(None, zoo, host=args.host, port=port, load=load, loading=loading))
    return 0
