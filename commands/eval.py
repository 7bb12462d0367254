"""`main.py eval`: nuScenes detection metrics of a results file, or of a checkpoint run over a dataset's
evaluation split.

    main.py eval --results results_nusc.json --dataroot data/nuscenes [--version v1.0-mini]
                 [--official] [--breakdowns] [--output metrics.json]
    main.py eval --checkpoint assets/zoo/full_cs [--dataroot DIR --version V] [--radar off]
                 [--radar-velocity doppler] [--official] [--breakdowns] [--output metrics.json]

Our vectorized metrics run on the GT the devkit's own loader returns; `--official` also runs the
devkit's DetectionEval and reports the largest difference; `--breakdowns` adds the distance-band
and weather tables. With `--checkpoint` the detector runs over the split first (the same code path
as training's validation), is scored over the classes it predicts (a 7-class model over its 7; the
devkit, with `--official`, always scores all 10, and both are reported) and, when the checkpoint
folder holds `val_metrics.json`, the largest difference to those committed metrics is printed.

`--radar-velocity doppler` (off by default; not in the paper) replaces each detected box's velocity by the
radar's Doppler read-out before scoring, and turns its heading where the radar says it moves backwards
(`lirafusion/model/radar_velocity.py`, docs/design.md §4 "Radar Doppler velocity read-out"). It reads the
radar, not the model: a LiDAR-only checkpoint with it is a LiDAR + radar system ("lo + radar read-out").
The metrics are then not compared with the committed ones, which are the model's own.
"""

from __future__ import annotations

import argparse
import logging
import tempfile
from pathlib import Path

from commands.args import BATCH_SIZE, THREADS, BadInput, add_dataset_args, check_output_file, resolve_dataset
from lirafusion.errors import LiraFusionError

log = logging.getLogger(__name__)

EXIT_EVAL_FAILED = 1
CHECKPOINT_DATASET = "bench"
RADAR_VELOCITY_CHOICES = ("model", "doppler")


def register(subparsers, common: argparse.ArgumentParser) -> None:
    p = subparsers.add_parser(
        "eval", parents=[common], help="nuScenes detection metrics (mAP, NDS, TP errors) of a results file",
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    src = p.add_mutually_exclusive_group(required=True)
    src.add_argument("--results", type=Path, help="results JSON in the nuScenes submission format")
    src.add_argument("--checkpoint", type=Path, help="a checkpoint (stem, .safetensors, or a zoo folder) to run first")
    add_dataset_args(p, f"{CHECKPOINT_DATASET} (with --checkpoint; --results needs --dataroot)")
    p.add_argument("--radar", choices=("on", "off"), default="on", help="with --checkpoint: feed the model radar or not")
    # The values of lirafusion.model.radar_velocity.RadarVelocity (not imported here: `--help` stays fast).
    p.add_argument("--radar-velocity", choices=RADAR_VELOCITY_CHOICES, default="model",
                   help="with --checkpoint: each box's velocity from the model (default, the paper's) or from the "
                        "radar's Doppler read-out, a post-process not in the paper that also turns headings the radar "
                        "says point backwards (docs/design.md §4)")
    p.add_argument("--batch-size", type=BATCH_SIZE, default=None,
                   help="with --checkpoint: frames per forward (default: the batch size validation uses)")
    p.add_argument("--threads", type=THREADS, default=None,
                   help="with --checkpoint: torch threads (default: those the committed val_metrics.json records, "
                        "else torch's default). The float sums of a GEMM depend on the thread count, so metrics "
                        "recomputed with other threads than the committed ones differ by ~1e-6; the zoo's were "
                        "computed with 1")
    p.add_argument("--tta", action="store_true",
                   help="with --checkpoint: double-flip test-time augmentation (4 forwards per frame, head maps "
                        "averaged before decoding; the paper's CenterHead results use it)")
    p.add_argument("--official", action="store_true", help="also run the devkit's DetectionEval and compare")
    p.add_argument("--breakdowns", action="store_true", help="also print metrics by distance band and by weather")
    p.add_argument("--output", type=Path, help="write the metrics (and breakdowns) as JSON to this file")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    check_radar_velocity(args)  # flags first: no file is read for a combination that cannot run
    if args.results is not None:  # a regular file within its cap (a FIFO or /dev/zero is refused unread)
        from lirafusion.errors import DataFileError
        from lirafusion.files import RESULTS_CAP, check_input

        try:
            check_input(args.results, "--results file", RESULTS_CAP)
        except DataFileError as e:
            raise BadInput(str(e)) from None
    if args.output:  # before the (long) evaluation
        check_output_file(args.output, "--output", tuple(p for p in (args.results, args.checkpoint) if p))
    try:
        out = run_checkpoint(args) if args.checkpoint is not None else run_results(args)
    except (LiraFusionError, ValueError) as e:
        log.error("%s", e)
        return EXIT_EVAL_FAILED
    if args.output:
        from lirafusion.eval.validation import strict_json
        from lirafusion.files import atomic_write_json

        args.output.parent.mkdir(parents=True, exist_ok=True)
        atomic_write_json(args.output, strict_json(out), indent=2, allow_nan=False)
        log.info("wrote metrics to %s", args.output)
    return 0


def check_radar_velocity(args: argparse.Namespace) -> None:
    """The read-out reads the frames' radar returns: it needs a checkpoint run over a dataset, with radar."""
    if args.radar_velocity != "doppler":
        return
    if args.results is not None:
        raise BadInput("--radar-velocity doppler goes with --checkpoint: a results file has no radar returns to read")
    if args.radar == "off":
        raise BadInput("--radar-velocity doppler reads the radar returns: it cannot go with --radar off")


def _print_official(out: dict, official: dict, ours: dict) -> None:
    """The devkit's headline numbers and their largest difference to `ours` (our metrics over the same classes)."""
    from lirafusion.eval.validation import max_difference

    out["official"] = official
    print(f"\nDevkit DetectionEval: mAP {official['mean_ap']:.4f}  NDS {official['nd_score']:.4f}  "
          f"(largest difference to ours: {max_difference(ours, official):.3g})")


def run_results(args: argparse.Namespace) -> dict:
    """Evaluate a results file against the dataset's evaluation split."""
    from lirafusion.eval.breakdowns import breakdowns
    from lirafusion.eval.detection_metrics import evaluate
    from lirafusion.eval.official import eval_split_for, gt_from_nuscenes, load_nuscenes, run_detection_eval
    from lirafusion.eval.results_json import read_results

    if args.dataroot is None:
        raise ValueError("--results needs --dataroot (the dataset the results are for)")
    dataroot, version = resolve_dataset(args.dataroot, args.version, CHECKPOINT_DATASET)
    split = eval_split_for(version)
    results = read_results(args.results)
    nusc = load_nuscenes(dataroot, version)
    gt = gt_from_nuscenes(nusc, split)
    log.info("evaluating %s on %s/%s (%d samples)", args.results, version, split, len(gt.samples))
    if args.breakdowns:
        report = breakdowns(gt, results.predictions)
        metrics, out = report.overall, report.to_dict()
    else:
        metrics = evaluate(gt, results.predictions)
        out = {"overall": metrics.to_dict()}
    print(metrics.table())
    if args.breakdowns:
        print("\nBreakdowns (classes without GT in a subset are left out of its means):")
        print(report.table())
    if args.official:
        _print_official(out, run_detection_eval(args.results, dataroot, version, nusc=nusc), out["overall"])
    return out


def run_checkpoint(args: argparse.Namespace) -> dict:
    """Run a checkpoint over the evaluation split and evaluate its detections."""
    import torch

    from lirafusion.data.nuscenes_frames import NuScenesFrames
    from lirafusion.eval.breakdowns import breakdowns
    from lirafusion.eval.config import DetectionConfig
    from lirafusion.eval.detection_metrics import evaluate
    from lirafusion.eval.official import eval_split_for, run_detection_eval
    from lirafusion.eval.results_json import results_from_boxes, write_results
    from lirafusion.eval.validation import ValidationResult, data_difference, max_difference
    from lirafusion.model.checkpoint import load_checkpoint
    from lirafusion.model.checkpoint_files import checkpoint_stem
    from lirafusion.model.predict import EVAL_BATCH_SIZE, predict
    from lirafusion.run_files import VAL_METRICS_FILE

    stem = checkpoint_stem(args.checkpoint)
    committed_path = stem.parent / VAL_METRICS_FILE
    committed = ValidationResult.read(committed_path) if committed_path.exists() else None
    threads = args.threads or (committed.threads if committed else None)
    if threads:
        torch.set_num_threads(int(threads))
    model, config = load_checkpoint(stem)
    dataroot, version = resolve_dataset(args.dataroot, args.version, CHECKPOINT_DATASET)
    split = eval_split_for(version)
    frames = NuScenesFrames.for_inputs(dataroot, version, config.input)
    tokens = frames.sample_tokens(frames.split_scene_names(split))
    if not tokens:
        raise ValueError(f"{dataroot}: no scene of the {split} split in {version}")
    log.info("running %s (%s/%s/%s) over %d %s frames, radar %s, %d threads", stem, config.preset,
             config.fusion.mode.value, config.fusion.gate.value, len(tokens), split, args.radar, torch.get_num_threads())
    val_frames, preds = predict(model, frames, tokens, config.input, args.batch_size or EVAL_BATCH_SIZE,
                                radar_enabled=args.radar == "on", tta=args.tta)
    readout = None
    if args.radar_velocity == "doppler":
        from lirafusion.model.radar_velocity import read_out_predictions

        preds, readout = read_out_predictions(val_frames, preds)
    scored = DetectionConfig.for_classes(config.classes)  # the classes the model predicts, as its validation
    report = breakdowns(val_frames, preds, scored)
    metrics = report.overall
    out = {"checkpoint": str(stem), "radar": args.radar, "tta": args.tta, "radar_velocity": args.radar_velocity,
           "overall": metrics.to_dict()}
    if readout is not None:
        system = "" if config.fusion.mode.uses_radar else (
            f" The model is LiDAR-only (fusion {config.fusion.mode.value}): with the read-out this is a LiDAR + "
            "radar system (lo + radar read-out).")
        out["radar_readout"] = readout.to_dict()
        print(f"Radar Doppler velocity read-out applied (post-process, not the model's output, not in the paper; "
              f"docs/design.md §4): {readout.describe()}.{system}")
    print(metrics.table())
    if args.breakdowns:
        out.update(report.to_dict())
        print("\nBreakdowns (classes without GT in a subset are left out of its means):")
        print(report.table())
    other_data = committed is not None and data_difference(out["overall"], committed.metrics)
    if other_data:
        # Like with like only: committed metrics of another dataset say nothing about this run.
        out["not_compared_to_committed"] = other_data
        print(f"\nCommitted {committed_path}: not compared, it was computed on other data: {other_data}")
    elif committed is not None and readout is not None:
        out["not_compared_to_committed"] = "read-out on"
        print(f"\nCommitted {committed_path}: not compared: read-out on (the committed metrics are the model's own)")
    elif committed is not None and args.radar == "on" and not args.tta:
        diff = max_difference(out["overall"], committed.metrics)
        out["difference_to_committed"] = diff
        print(f"\nCommitted {committed_path}: mAP {committed.mean_ap:.6f} NDS {committed.nd_score:.6f}; recomputed mAP "
              f"{metrics.mean_ap:.6f} NDS {metrics.nd_score:.6f}; largest difference {diff:.3g}")
    if args.official:
        with tempfile.TemporaryDirectory(prefix="lirafusion-eval-") as tmp:
            # The devkit reads a results file: next to --output when one is given, else a temporary one
            # (never a stray file in the working folder).
            if args.output:
                args.output.parent.mkdir(parents=True, exist_ok=True)
            results_path = (args.output or Path(tmp) / "results").with_suffix(".results_nusc.json")
            write_results(results_path, results_from_boxes(preds, val_frames))
            ours = out["overall"]
            if scored != DetectionConfig.cvpr_2019():
                log.info("the devkit's DetectionEval scores all 10 classes, this model predicts %d: reporting the "
                         "devkit's 10-class numbers beside ours over the model's classes", len(scored.classes))
                ours = out["overall_all_classes"] = evaluate(val_frames, preds).to_dict()
                print(f"\nOurs over all 10 classes (the devkit's protocol): mAP {ours['mean_ap']:.4f}  NDS {ours['nd_score']:.4f}")
            _print_official(out, run_detection_eval(results_path, dataroot, version), ours)
    return out
