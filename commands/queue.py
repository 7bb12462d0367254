"""`main.py queue`: train the zoo's run list (assets/zoo_queue.txt), a few runs side by side, resumable.

    python main.py queue [--file assets/zoo_queue.txt] [--parallel 2] [--threads 1] [--commit]
    python main.py queue --status     where each run stands, its measured and estimated core-minutes, the total left
                                      and whether it fits the campaign's 20 core-hours
    python main.py queue --pause      stop the runs training now (SIGSTOP to each run's process group) ...
    python main.py queue --resume     ... and let them go on (SIGCONT): no epoch is lost

The budgeted protocol (lirafusion/zoo/queue.py): `pretrain lo <seed>` lines, `<variant> <seed>` fine-tunes
(each after the run it starts from), and `pilot <name> <variant|lo-pretrain> <seed> [train flags]` lines
(runs/pilot/<name>, recorded in assets/pilot/<name>, never published). Start it again after an
interruption: every run resumes from its last finished epoch, committed runs are skipped.
"""

from __future__ import annotations

import argparse
from pathlib import Path

from commands.args import PARALLEL, THREADS, WORKERS
from lirafusion.zoo.schedule import QUEUE_FILE


def register(subparsers, common: argparse.ArgumentParser) -> None:
    p = subparsers.add_parser("queue", parents=[common], help="train the zoo's run list (the budgeted protocol)",
                              description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--file", type=Path, default=QUEUE_FILE, help="the run list (default: %(default)s)")
    p.add_argument("--parallel", type=PARALLEL, default=2, help="runs side by side (default 2: one a core here)")
    p.add_argument("--threads", type=THREADS, default=1, help="torch threads of each run (default 1)")
    p.add_argument("--workers", type=WORKERS, default=1, help="data-loading workers of each run (default 1)")
    p.add_argument("--commit", action="store_true",
                   help="git-commit each run as it lands (zoo, lo pretrain, pilot record), path by path")
    p.add_argument("--runs", type=Path, help="run folders' parent (default: runs/ in the repository)")
    p.add_argument("--train-args", default="", help="appended to every `main.py train`, e.g. \"--dataroot DIR\"")
    what = p.add_mutually_exclusive_group()
    what.add_argument("--status", action="store_true",
                      help="print where each run stands, its measured and estimated core-minutes, the total left "
                           "against the 20 core-hour budget, and exit")
    what.add_argument("--pause", action="store_true",
                      help="stop every run training now (by the queue's pid files beside its locks) and exit")
    what.add_argument("--resume", action="store_true", help="let the paused runs go on, and exit")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from lirafusion.zoo.queue import RUNS_DIR, load_queue, signal_runs

    if args.pause or args.resume:
        names = signal_runs(args.runs or RUNS_DIR, pause=args.pause)
        verb = "paused" if args.pause else "resumed"
        print(f"{verb} {len(names)} run(s)" + (f": {', '.join(names)}" if names else " (none is training)"))
        return 0
    queue = load_queue(args.file, parallel=args.parallel, threads=args.threads, workers=args.workers,
                       commit=args.commit, runs_dir=args.runs or RUNS_DIR, extra_args=args.train_args)
    if args.status:
        for line in queue.status():
            print(line)
        return 0
    return queue.run()
