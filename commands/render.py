"""`main.py render`: chosen frames under chosen settings to PNG (Open3D offscreen) + metrics JSON."""

from __future__ import annotations

import argparse
import logging

from commands.app_args import add_app_args, open_app
from commands.args import IMAGE_PIXELS, check_output_dir, probability

log = logging.getLogger(__name__)

EXIT_NO_RENDERER = 3


def register(subparsers, common: argparse.ArgumentParser) -> None:
    p = subparsers.add_parser("render", parents=[common], help="render frames to PNG (Open3D offscreen) + metrics JSON")
    add_app_args(p)
    p.add_argument("--scenes", nargs="*", default=None, help="scene names (default: the first scene)")
    p.add_argument("--frames", default="0", help="keyframe indices: 'all', '0,5', '2-4' (default 0)")
    p.add_argument("--settings", nargs="+", default=["full:channel_specific:radar"],
                   help="[HEAD:]FUSION[:GATE][:radar|:no-radar] (head center|trans, default center; fusion "
                        "lo|early|middle|full|paint|query), or VARIANT[:radar|:no-radar] with a zoo variant's name "
                        "(trans_full_cs, futr3d_lr, centerpoint_7, ...); default full:channel_specific:radar")
    p.add_argument("--out", default="renders", help="output folder (default ./renders)")
    p.add_argument("--width", type=IMAGE_PIXELS, default=1280)
    p.add_argument("--height", type=IMAGE_PIXELS, default=720)
    p.add_argument("--bev-size", type=IMAGE_PIXELS, default=800, help="BEV image side, pixels")
    p.add_argument("--score-threshold", type=probability, default=0.3)
    p.add_argument("--no-gt", action="store_true", help="leave the ground-truth boxes out")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from app.headless import RenderOptions, parse_settings, plan_jobs, render_frames, require_trained
    from app.offscreen import OffscreenUnavailable, probe_backends

    settings = [parse_settings(s) for s in args.settings]  # bad settings fail before anything loads
    check_output_dir(args.out, "--out")
    source, zoo = open_app(args)
    require_trained(zoo, settings)  # an untrained variant: one line with its training command, exit 2
    jobs = plan_jobs(source, args.scenes or [source.scenes[0].name], args.frames, settings)
    try:
        probe_backends().require()
    except OffscreenUnavailable as e:
        log.error("%s", e)
        return EXIT_NO_RENDERER
    opts = RenderOptions(args.width, args.height, args.bev_size, args.score_threshold, not args.no_gt)
    files = render_frames(source, zoo, jobs, args.out, opts)
    print(f"wrote {len(files)} files to {args.out}")
    return 0
