"""`main.py desktop`: the frame browser in a native Open3D window."""

from __future__ import annotations

import argparse

from commands.app_args import add_app_args, open_app
from commands.args import non_negative_int, positive_float


def register(subparsers, common: argparse.ArgumentParser) -> None:
    p = subparsers.add_parser("desktop", parents=[common], help="the frame browser in a native Open3D window")
    add_app_args(p)
    p.add_argument("--scene", default=None, help="scene to open (default: the first)")
    p.add_argument("--frame", type=non_negative_int, default=0)
    p.add_argument("--screenshot", default=None, help="save a PNG of the window once drawn (tests, docs)")
    p.add_argument("--quit-after", type=positive_float, default=None, help="close the window after this many seconds")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from app.desktop import run_desktop

    source, zoo = open_app(args)
    return run_desktop(source, zoo, scene=args.scene, frame=args.frame, screenshot=args.screenshot,
                       quit_after_s=args.quit_after)
