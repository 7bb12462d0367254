"""`main.py report`: the paper's tables for every zoo model of both heads (assets/RESULTS.md + .json;
lirafusion/zoo/report.py): TransHead models in Table I, CenterHead models in Table II, each head's Tables IV-VIII,
a row with its training command for every zoo variant not trained yet, and the pilot of issue 23's open
choices (assets/pilot/, each run beside the zoo run it is read against) with the from-scratch check.

    python main.py report [--zoo assets/zoo] [--dataroot DIR --version V] [--out assets/RESULTS.md] [--fresh [VARIANT ...]]
                          [--threads 1] [--latency-threads 2] [--chart assets/nds_seeds.png] [--pilot assets/pilot]

Every committed training seed of a variant is evaluated (assets/zoo/<variant>/ is seed 0, seed<k>/ the
others); the tables give mean ± std over seeds, "What the seeds say" checks the paper's orderings against
that spread, and --chart (default: nds_seeds.png beside --out) draws NDS per variant and seed beside the
published NDS. A seed whose checkpoint and dataset are unchanged since the previous report keeps its accuracy
numbers; `--fresh` recomputes every variant, `--fresh NAME ...` those named. Latency is measured anew (seed 0).
"""

from __future__ import annotations

import argparse
import logging
import os
from pathlib import Path

from commands.args import (
    THREADS,
    BadInput,
    BadOutput,
    add_dataset_args,
    check_output_file,
    resolve_dataset,
)
from lirafusion.errors import DataFileError
from lirafusion.files import atomic_write_json, atomic_write_text, read_json
from lirafusion.zoo.store import ZOO_DIR
from lirafusion.zoo.variants import KNOWN_VARIANTS

log = logging.getLogger(__name__)

REPORT_DATASET = "bench"
REPORT_FILE = ZOO_DIR.parent / "RESULTS.md"
CHART_NAME = "nds_seeds.png"
# The convergence study of lo and full_cs (made elsewhere); the report links it when it is there.
CONVERGENCE_FIGURE = ZOO_DIR.parent / "convergence" / "curves.png"


def register(subparsers, common: argparse.ArgumentParser) -> None:
    p = subparsers.add_parser("report", parents=[common], help="the paper's tables for the zoo models (assets/RESULTS.md)",
                              description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--zoo", type=Path, default=ZOO_DIR)
    add_dataset_args(p, REPORT_DATASET)
    p.add_argument("--out", type=Path, default=REPORT_FILE)
    p.add_argument("--fresh", nargs="*", metavar="VARIANT", default=None,
                   help="re-evaluate these variants (none named: all), even if unchanged")
    p.add_argument("--threads", type=THREADS, default=1,
                   help="torch threads for the accuracy runs (default 1: the zoo's validation ran with 1, and the "
                        "last digits of the metrics depend on it)")
    p.add_argument("--latency-threads", type=THREADS, default=2, help="torch threads for the latency table")
    p.add_argument("--pilot", type=Path, default=None, metavar="DIR",
                   help="the pilot's committed records (default: assets/pilot, where `main.py queue` lands them), "
                        "read into the sections \"Pilot\" and \"Fine-tuned against from scratch\"")
    p.add_argument("--chart", type=Path, default=None,
                   help=f"the NDS-over-seeds chart (PNG; default: {CHART_NAME} beside --out), linked from the report")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    import torch

    from lirafusion.zoo.queue import PILOT_DIR, RUNS_DIR
    from lirafusion.zoo.report import FRESH_HINT, build_report, check_previous, write_nds_chart

    previous_path = args.out.with_suffix(".json")
    if previous_path == args.out:
        raise BadOutput(f"--out {args.out}: the report's tables need another name than its JSON ({previous_path})")
    chart = args.chart if args.chart is not None else args.out.with_name(CHART_NAME)
    for path in (args.out, previous_path):  # before the (long) evaluation
        check_output_file(path, "--out")
    check_output_file(chart, "--chart", (args.out, previous_path))
    for name in args.fresh or ():  # a misspelt name would otherwise be ignored, after a long report
        if name not in {v.name for v in KNOWN_VARIANTS}:
            raise BadInput(f"--fresh {name}: not a zoo variant; variants are {[v.name for v in KNOWN_VARIANTS]}")
    previous = None
    if args.fresh != [] and previous_path.exists():  # checked before the (long) evaluation
        try:
            doc = read_json(previous_path, "previous report")
        except DataFileError as e:
            raise DataFileError(previous_path, e.problem + FRESH_HINT) from None
        previous = check_previous(doc, previous_path)
    dataroot, version = resolve_dataset(args.dataroot, args.version, REPORT_DATASET)
    torch.set_num_threads(args.threads)

    def link(path: Path) -> str:  # relative to the report, as Markdown resolves it
        return Path(os.path.relpath(path.resolve(), args.out.parent.resolve())).as_posix()

    convergence = link(CONVERGENCE_FIGURE) if CONVERGENCE_FIGURE.is_file() else None
    # The pilot's epoch times lose the queue's pauses where this machine's runs/locks still records them.
    text, results = build_report(args.zoo, dataroot, version, previous, tuple(args.fresh or ()), args.latency_threads,
                                 chart=link(chart), convergence=convergence,
                                 pilot_dir=PILOT_DIR if args.pilot is None else args.pilot, locks=RUNS_DIR / "locks")
    args.out.parent.mkdir(parents=True, exist_ok=True)
    # The JSON first: a crash between the writes leaves the new numbers, from which the next run rewrites the rest.
    atomic_write_json(previous_path, results, indent=2, default=lambda x: None)
    chart.parent.mkdir(parents=True, exist_ok=True)
    write_nds_chart(results, chart)
    atomic_write_text(args.out, text)
    log.info("wrote %s, %s and %s", args.out, previous_path, chart)
    return 0
