"""`main.py desktop`: the frame browser in a native Open3D window."""

from __future__ import annotations

import argparse

from commands.app_args import add_app_args, open_app
from commands.args import FRAME_INDEX, SECONDS, check_output_file
from lirafusion.errors import LiraFusionError


class NoDisplay(LiraFusionError):
    """No X or Wayland display for the window."""


def register(subparsers, common: argparse.ArgumentParser) -> None:
    p = subparsers.add_parser("desktop", parents=[common], help="the frame browser in a native Open3D window")
    add_app_args(p)
    p.add_argument("--scene", default=None, help="scene to open (default: the first)")
    p.add_argument("--frame", type=FRAME_INDEX, default=0)
    p.add_argument("--screenshot", default=None, help="save a PNG of the window once drawn (tests, docs)")
    p.add_argument("--quit-after", type=SECONDS, default=None, help="close the window after this many seconds")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    import os

    if args.screenshot is not None:
        check_output_file(args.screenshot, "--screenshot")
    source, zoo = open_app(args)
    scene = source.scene_index(args.scene) if args.scene else 0
    n_frames = len(source.scenes[scene].sample_tokens)
    if args.frame >= n_frames:
        raise ValueError(f"--frame {args.frame}: scene {source.scenes[scene].name} has {n_frames} keyframes (0..{n_frames - 1})")
    # Open3D's GUI aborts the process without a display: say so before it starts.
    if not (os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY")):
        raise NoDisplay("desktop needs a display (DISPLAY or WAYLAND_DISPLAY is unset); use `render` headless, "
                        "or run under xvfb-run")
    from app.desktop import run_desktop

    return run_desktop(source, zoo, scene=args.scene, frame=args.frame, screenshot=args.screenshot,
                       quit_after_s=args.quit_after)
