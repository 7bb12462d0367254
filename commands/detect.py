"""`main.py detect`: run a checkpoint on your own point files and write the boxes as JSON.

    python main.py detect --lidar FILE.pcd.bin [--radar RADAR_FRONT=FILE.pcd ...]
                          [--checkpoint CKPT] [--calibration CHANNEL=calib.json ...] [--out FILE.json]

The LiDAR file (nuScenes `.pcd.bin`, sensor frame) defines the frame the model works in and the
boxes come back in. Each radar file (nuScenes radar PCD, sensor frame) is filtered with the
devkit's default states plus pdh0, then placed by nuScenes' standard mounting of its channel (the
real calibrated_sensor table) unless `--calibration CHANNEL=calib.json` gives that sensor's (or
LIDAR_TOP's) calibrated_sensor record. A single sweep each: dt is 0 for every point. Without
--checkpoint the best zoo variant for the inputs is used (lirafusion/model/detect.py).
"""

from __future__ import annotations

import argparse
import json
import logging
import sys
from pathlib import Path

from commands.args import EXIT_BAD_INPUT
from lirafusion.data.sensors import LIDAR_CHANNEL, RADAR_CHANNELS
from lirafusion.errors import LiraFusionError
from lirafusion.precision import PRECISION_CHOICES
from lirafusion.zoo import ZOO_DIR

log = logging.getLogger(__name__)


def register(subparsers, common: argparse.ArgumentParser) -> argparse.ArgumentParser:
    p = subparsers.add_parser(
        "detect", parents=[common], help="detect objects in your own LiDAR (+ radar) files",
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("--lidar", type=Path, required=True, help="LiDAR .pcd.bin (float32 x y z intensity ring), sensor frame")
    p.add_argument("--radar", action="append", default=[], metavar="CHANNEL=FILE.pcd",
                   help=f"a radar PCD and its channel ({', '.join(RADAR_CHANNELS)}); repeat per sensor")
    p.add_argument("--checkpoint", type=Path, help="checkpoint stem, .safetensors/.json or folder (default: the zoo's)")
    p.add_argument("--calibration", action="append", default=[], metavar="CHANNEL=calib.json",
                   help="a calibrated_sensor JSON ({translation, rotation w x y z}) overriding a channel's standard mount")
    p.add_argument("--out", type=Path, help="write the boxes here as a JSON list")
    p.add_argument("--zoo", type=Path, default=ZOO_DIR, help="model zoo folder for the default checkpoint")
    p.add_argument("--device", default="cpu", help="torch device (cpu, cuda)")
    p.add_argument("--precision", choices=PRECISION_CHOICES, default="auto",
                   help="dense-part arithmetic; auto = bf16 where the CPU/GPU has native bf16, else fp32")
    p.set_defaults(func=run)
    return p


def run(args: argparse.Namespace) -> int:
    try:
        return _run(args)
    except (LiraFusionError, ValueError) as e:
        # Bad input: one clear line, no traceback (DataFileError names the file).
        log.error("%s", e)
        return EXIT_BAD_INPUT


def _run(args: argparse.Namespace) -> int:
    import torch

    from lirafusion.model.checkpoint import load_checkpoint
    from lirafusion.model.detect import (
        UsageError, boxes_to_json, channel_files, default_checkpoint, detect_inputs, format_table, read_inputs,
    )
    from lirafusion.model.detector import apply_precision

    if str(args.device).startswith("cuda") and not torch.cuda.is_available():
        raise UsageError(f"--device {args.device}: CUDA is not available here; use --device cpu")
    radar_paths = channel_files(args.radar, "radar", RADAR_CHANNELS)
    calibrations = channel_files(args.calibration, "calibration", (LIDAR_CHANNEL, *RADAR_CHANNELS))
    if args.out is not None and not args.out.parent.is_dir():
        raise UsageError(f"--out {args.out}: folder {args.out.parent} does not exist")
    inputs = read_inputs(args.lidar, radar_paths, calibrations)
    ckpt = args.checkpoint if args.checkpoint is not None else default_checkpoint(args.zoo, bool(radar_paths))
    model, config = load_checkpoint(ckpt, map_location=args.device)
    precision = apply_precision(model, args.precision, args.device)
    log.info("checkpoint %s: preset %s, fusion %s, gate %s, %s", ckpt, config.preset, config.fusion.mode.value,
             config.fusion.gate.value, precision.value)
    if radar_paths and not config.fusion.mode.uses_radar:
        log.warning("checkpoint %s is LiDAR-only (fusion %s): the radar files are not used", ckpt, config.fusion.mode.value)
    det = detect_inputs(model, config, inputs, bool(radar_paths), args.device)
    rows = boxes_to_json(det.boxes)
    sys.stdout.write(format_table(rows) + "\n")
    log.info("%d boxes in %.0f ms (%s)", len(rows), det.timings.total, ", ".join(f"{k} {v:.0f}" for k, v in det.timings))
    if args.out is not None:
        args.out.write_text(json.dumps(rows, indent=2) + "\n")
        log.info("wrote %d boxes to %s", len(rows), args.out)
    return 0
