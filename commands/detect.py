"""`main.py detect`: run a checkpoint on your own sweeps, or on one dataset sample, and write the boxes as JSON.

    python main.py detect --lidar FILE.pcd.bin|FOLDER [--lidar ...] [--radar CHANNEL=FILE.pcd|FOLDER ...]
                          [--poses poses.json] [--calibration CHANNEL=calib.json ...]
                          [--checkpoint CKPT] [--out FILE.json]
    python main.py detect --sample TOKEN [--dataroot DIR [--version V]] [--checkpoint CKPT] [--out FILE.json]
    (either with [--radar-velocity doppler])

Sweeps. Give a model the sweeps it was trained with (`config.input`: `lite` uses 5 LiDAR sweeps, the
first zoo's checkpoints 2, and 4 per radar sensor, keyframe included; fewer give one warning and lower accuracy):
repeat --lidar, or name a folder of .pcd.bin files, and repeat --radar CHANNEL=FILE per sweep (or
CHANNEL=FOLDER). The newest LiDAR sweep is the keyframe: its sensor frame is the frame the model
works in and the boxes come back in; each sensor keeps its newest sweeps up to the model's count.
A sweep's time is the "timestamp" of its --poses entry, else the number ending a nuScenes-style
name (..._<timestamp_us>.pcd.bin); several sweeps of a sensor need every time: they give the order
and dt, the keyframe's time minus the sweep's.

Poses. --poses is a JSON object mapping each file name to the ego pose when that sweep was taken,
{"translation": [x, y, z], "rotation": [w, x, y, z], "timestamp": µs} (timestamp optional), as in
nuScenes' ego_pose table; with it every sweep is motion-compensated into the keyframe's LiDAR frame
(sensor -> ego(t_sweep) -> global -> ego(t_key) -> LiDAR), by the same code as training. Without
it the ego is taken to stand still. Radar returns are filtered with the devkit's default states
plus pdh0; sensors sit at nuScenes' standard mounts unless --calibration CHANNEL=calib.json gives
that sensor's (or LIDAR_TOP's) calibrated_sensor record.

A sample. --sample TOKEN loads one sample of a nuScenes folder exactly as validation does (without
--dataroot: the simulator's demo data, generated on first use).

Without --checkpoint the best zoo variant for the inputs is used (lirafusion/model/detect.py).

Velocity. --radar-velocity doppler (off by default; not in the paper) replaces each box's velocity by the
radar's Doppler read-out and turns its heading where the radar says it moves backwards; each box written
then has "velocity_source" ("radar_doppler" or "model") and "heading_turned_by_radar" (docs/design.md §4).
It reads the radar returns, so it needs --radar files (or --sample); with a LiDAR-only checkpoint the
result is a LiDAR + radar system.
"""

from __future__ import annotations

import argparse
import json
import logging
import sys
from pathlib import Path

from commands.args import EXIT_BAD_INPUT, add_dataset_args, check_output_file, resolve_dataset
from lirafusion.data.sensors import LIDAR_CHANNEL, RADAR_CHANNELS
from lirafusion.errors import LiraFusionError
from lirafusion.files import atomic_write_text
from lirafusion.precision import PRECISION_CHOICES
from lirafusion.zoo.store import ZOO_DIR, default_checkpoint

log = logging.getLogger(__name__)

SAMPLE_DATASET = "demo"
RADAR_VELOCITY_CHOICES = ("model", "doppler")


def register(subparsers, common: argparse.ArgumentParser) -> argparse.ArgumentParser:
    p = subparsers.add_parser(
        "detect", parents=[common], help="detect objects in your own LiDAR (+ radar) sweeps or one dataset sample",
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    source = p.add_mutually_exclusive_group(required=True)
    source.add_argument("--lidar", type=Path, action="append", metavar="FILE.pcd.bin|FOLDER",
                        help="a LiDAR .pcd.bin (float32 x y z intensity ring, sensor frame) or a folder of them; "
                             "repeat per sweep, the newest is the keyframe")
    source.add_argument("--sample", metavar="TOKEN", help="a sample token of --dataroot, loaded as validation loads it")
    p.add_argument("--radar", action="append", default=[], metavar="CHANNEL=FILE.pcd",
                   help=f"a radar PCD (or a folder of them) and its channel ({', '.join(RADAR_CHANNELS)}); "
                        "repeat per sweep and sensor")
    p.add_argument("--poses", type=Path, metavar="POSES.json",
                   help='ego pose per file name: {"FILE": {"translation": [x, y, z], "rotation": [w, x, y, z], '
                        '"timestamp": us}}; motion-compensates the older sweeps')
    p.add_argument("--calibration", action="append", default=[], metavar="CHANNEL=calib.json",
                   help="a calibrated_sensor JSON ({translation, rotation w x y z}) overriding a channel's standard mount")
    add_dataset_args(p, SAMPLE_DATASET)
    p.add_argument("--checkpoint", type=Path, help="checkpoint stem, .safetensors/.json or folder (default: the zoo's)")
    p.add_argument("--out", type=Path, help="write the boxes here as a JSON list")
    p.add_argument("--zoo", type=Path, default=ZOO_DIR, help="model zoo folder for the default checkpoint")
    p.add_argument("--device", default="cpu", help="torch device (cpu, cuda)")
    p.add_argument("--precision", choices=PRECISION_CHOICES, default="auto",
                   help="dense-part arithmetic; auto = bf16 where the CPU/GPU has native bf16, else fp32")
    # The values of lirafusion.model.radar_velocity.RadarVelocity (not imported here: `--help` stays fast).
    p.add_argument("--radar-velocity", choices=RADAR_VELOCITY_CHOICES, default="model",
                   help="each box's velocity from the model (default) or from the radar's Doppler read-out, a "
                        "post-process not in the paper that needs radar returns (docs/design.md §4)")
    p.set_defaults(func=run)
    return p


def run(args: argparse.Namespace) -> int:
    try:
        return _run(args)
    except (LiraFusionError, ValueError) as e:
        # Bad input: one clear line, no traceback (DataFileError names the file, DatasetError the token).
        log.error("%s", e)
        return EXIT_BAD_INPUT


def _check_device(name: str) -> None:
    import torch

    from lirafusion.data.user_sweeps import UsageError

    try:
        device = torch.device(name)
    except (RuntimeError, ValueError):
        raise UsageError(f"--device {name!r}: not a torch device (cpu, cuda, cuda:1)") from None
    if device.type == "cuda" and not torch.cuda.is_available():
        raise UsageError(f"--device {name}: CUDA is not available here; use --device cpu")


def _run(args: argparse.Namespace) -> int:
    # Every input is checked before torch and the devkit are imported (~400 MB, seconds): a bad file
    # is refused at once (lirafusion/data/user_sweeps.py).
    from lirafusion.data.user_sweeps import (
        LIDAR_SUFFIX, UsageError, channel_files, check_files, expand_files, order_sweeps, radar_files, read_poses,
    )
    from lirafusion.files import WEIGHTS_CAP, check_input
    from lirafusion.model.checkpoint_files import checkpoint_paths, read_checkpoint_meta

    if args.out is not None:
        if not args.out.parent.is_dir():
            raise UsageError(f"--out {args.out}: folder {args.out.parent} does not exist")
        inputs = [*(args.lidar or ()), args.poses, args.checkpoint,
                  *(v.split("=", 1)[-1] for v in (*args.radar, *args.calibration))]
        check_output_file(args.out, "--out", tuple(Path(p) for p in inputs if p is not None))
    # Check every input before the model loads, so a bad one fails at once.
    if args.sample is not None:
        if args.radar or args.poses or args.calibration:
            raise UsageError("--sample takes its sweeps, poses and mounts from the dataset; "
                             "--radar, --poses and --calibration go with --lidar")
        if args.dataroot is None:
            _check_device(args.device)  # before resolve_dataset generates the demo data
        dataroot, version = resolve_dataset(args.dataroot, args.version, SAMPLE_DATASET)
        # The tables before torch and the model: a bad one is refused without them (~300 MB).
        from lirafusion.data.nuscenes_tables import load_nuscenes

        nusc = load_nuscenes(dataroot, version)
        with_radar = True
    else:
        if args.dataroot is not None or args.version is not None:
            raise UsageError("--dataroot/--version go with --sample; --lidar reads your own files")
        if args.radar_velocity == "doppler" and not args.radar:
            raise UsageError("--radar-velocity doppler reads the radar returns: give --radar CHANNEL=FILE sweeps "
                             "(or use --sample)")
        poses = read_poses(args.poses) if args.poses is not None else None
        lidar = order_sweeps(expand_files(args.lidar, LIDAR_SUFFIX, "LiDAR"), poses, "LiDAR")
        radar = {ch: order_sweeps(files, poses, ch) for ch, files in radar_files(args.radar).items()}
        calibrations = channel_files(args.calibration, "calibration", (LIDAR_CHANNEL, *RADAR_CHANNELS))
        with_radar = bool(radar)
        check_files(lidar, radar, poses, calibrations)
    ckpt = args.checkpoint if args.checkpoint is not None else default_checkpoint(args.zoo, with_radar)
    read_checkpoint_meta(ckpt)
    check_input(checkpoint_paths(ckpt)[0], "checkpoint weights", WEIGHTS_CAP)

    _check_device(args.device)

    from lirafusion.model.checkpoint import load_checkpoint
    from lirafusion.model.detect import (
        assemble_files, boxes_to_json, detect_inputs, fewer_sweeps_warning, format_table, radar_velocity_boxes,
        sample_inputs,
    )
    from lirafusion.model.radar_velocity import RadarVelocity
    from lirafusion.model.detector import apply_precision

    model, config = load_checkpoint(ckpt, map_location=args.device)
    precision = apply_precision(model, args.precision, args.device)
    log.info("checkpoint %s: preset %s, fusion %s, gate %s, %s; trained with %d LiDAR and %d radar sweeps", ckpt,
             config.preset, config.fusion.mode.value, config.fusion.gate.value, precision.value,
             config.input.lidar_sweeps, config.input.radar_sweeps)
    if args.sample is not None:
        inputs = sample_inputs(dataroot, version, args.sample, config.input, nusc)
    else:
        inputs = assemble_files(lidar, radar, config.input, poses, calibrations)
        if radar and not config.fusion.mode.uses_radar and args.radar_velocity != "doppler":
            log.warning("checkpoint %s is LiDAR-only (fusion %s): the radar files are not used", ckpt, config.fusion.mode.value)
    shortfall = fewer_sweeps_warning(config.input, inputs, config.fusion.mode.uses_radar)
    if shortfall:
        log.warning("checkpoint %s: %s", ckpt, shortfall)
    det = detect_inputs(model, config, inputs, with_radar, args.device)
    boxes, readout = radar_velocity_boxes(det.boxes, inputs, RadarVelocity(args.radar_velocity))
    if readout is not None:
        lo = "" if config.fusion.mode.uses_radar else (
            f"; the model is LiDAR-only (fusion {config.fusion.mode.value}), with the read-out a LiDAR + radar system")
        log.info("radar Doppler velocity read-out applied (post-process, not in the paper): %s%s",
                 readout.count().describe(), lo)
        if not len(inputs.radar):
            log.warning("--radar-velocity doppler: the frame has no radar returns; every box keeps the model's velocity")
    rows = boxes_to_json(boxes, readout)
    sys.stdout.write(format_table(rows) + "\n")
    log.info("%d boxes in %.0f ms (%s)", len(rows), det.timings.total, ", ".join(f"{k} {v:.0f}" for k, v in det.timings))
    if args.out is not None:
        atomic_write_text(args.out, json.dumps(rows, indent=2) + "\n")
        log.info("wrote %d boxes to %s", len(rows), args.out)
    return 0
