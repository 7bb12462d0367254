"""`main.py serve` (the default command): the inspection app in the browser."""

from __future__ import annotations

import argparse

from app.defaults import DEFAULT_HOST, DEFAULT_PORT
from commands.app_args import add_app_args, open_app
from commands.args import positive_int


def register(subparsers, common: argparse.ArgumentParser) -> None:
    p = subparsers.add_parser("serve", parents=[common], help="serve the inspection app in the browser (default)")
    p.add_argument("--host", default=DEFAULT_HOST, help=f"interface to bind (default {DEFAULT_HOST}: this machine only)")
    p.add_argument("--port", type=positive_int, default=DEFAULT_PORT)
    add_app_args(p)
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from app.server import InspectionApp, serve_forever

    source, zoo = open_app(args)
    serve_forever(InspectionApp(source, zoo, host=args.host, port=args.port))
    return 0
