"""Training throughput: frames/s and where a training step's time goes, per zoo variant, arithmetic and
thread count, on real simulator frames through the trainer's own data path and step.

    .venv/bin/python benchmarks/bench_train.py [--preset lite|tiny] [--variants lo early middle_cs ...]
        [--modes fp32 bf16] [--threads 1 2] [--steps 3] [--batch-size 4] [--dataset bench|demo]
        [--malloc retain|default] [--lite-shapes lean64 wide ...]

`--lite-shapes`: lite's cheaper dense-part shapes (lirafusion/model/lite_shapes.py) as further runs
beside each variant, labelled variant/shape (`lean64` is lite itself; `wide` the first zoo's).

Frames: the zoo's training set (`bench`, generated on first use) through `load_train_data` -- the
augmentation and GT paste of the zoo's first epoch, PointShuffle, `collate` -- built before the timed
steps (their time is the "data" column: one batch read and augmented serially in this process; the
trainer's DataLoader workers overlap it with the steps, on the same two cores). Steps: `train_step`
of lirafusion/train.py, the one the trainer runs (forward under `TrainConfig.bf16` autocast, backward,
clipping, AdamW + one-cycle), with the trainer's `retain_freed_memory` unless `--malloc default`.
The (variant, mode) runs take turns step by step, so a busy spell on a shared machine slows all alike.

Per stage: the forward stages are timed by hooks on the detector's parts (voxelize, voxel encoder,
sparse encoder, radar pillars + pillar net, the 2D backbones, fusion, neck, head, targets, loss); the
backward is split by stage by timing every autograd node (hooks) and charging it to the forward stage
that created it (its sequence number), a parameter's gradient accumulation to the part owning it.
The breakdown comes from `--profile-steps` extra steps with the hooks on (they add a few ms); frames/s
from the `--steps` steps without them. Then the projected wall time of the zoo's schedule for
`full_cs` (a zoo fine-tune, `lirafusion/zoo/schedule.py` FINETUNE_EPOCHS: epochs x frames per epoch / frames/s, plus its
validation). A benchmark: it prints numbers and asserts nothing.
"""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import os
import resource
import statistics
import sys
import time
from collections import defaultdict
from dataclasses import dataclass, field
from functools import partial
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from lirafusion.config import TrainConfig, preset  # noqa: E402
from lirafusion.model.detector import build_detector, count_parameters  # noqa: E402
from lirafusion.model.lite_shapes import LITE_SHAPE, SHAPE_NAMES, lite_shape  # noqa: E402
from lirafusion.model.predict import EVAL_BATCH_SIZE  # noqa: E402
from lirafusion.sim.datasets import ensure_dataset  # noqa: E402
from lirafusion.train import (  # noqa: E402
    DistInfo,
    collate,
    epoch_order,
    load_train_data,
    optimisation,
    retain_freed_memory,
    train_step,
)
from lirafusion.zoo.schedule import FINETUNE_EPOCHS  # noqa: E402
from lirafusion.zoo.variants import VARIANTS  # noqa: E402

WARMUP_STEPS = 1
VAL_TIMED_FRAMES = 8  # validation frames timed for the projection (EVAL_BATCH_SIZE per forward)
# Column order of the breakdown; each is a forward stage, its backward, or a step part.
FORWARD = ("voxelize", "voxel_encoder", "sparse_encoder", "radar_voxelize", "radar_pillars", "radar_backbone",
           "lidar_backbone", "fusion", "neck", "head", "targets", "loss")
SHORT = {"voxelize": "vox", "voxel_encoder": "venc", "sparse_encoder": "sparse", "radar_voxelize": "rvox",
         "radar_pillars": "rpill", "radar_backbone": "rbb", "lidar_backbone": "lbb", "fusion": "fus",
         "neck": "neck", "head": "head", "targets": "tgt", "loss": "loss", "other": "other"}


def schedule() -> TrainConfig:
    """A zoo fine-tune's length and arithmetic (the budgeted protocol, lirafusion/zoo/schedule.py): K epochs,
    fp32, validated once at the end."""
    return TrainConfig(epochs=FINETUNE_EPOCHS, bf16=False, seed=0, val_every=FINETUNE_EPOCHS)


# ----- per-stage timing --------------------------------------------------------------------------


def _seq() -> int:
    """The autograd sequence number the next node will get (nodes are numbered in creation order)."""
    with torch.enable_grad():
        return torch.zeros((), requires_grad=True).mul(1).grad_fn._sequence_nr() + 1


@dataclass
class StageRecorder:
    """Exclusive forward ms per stage, the sequence-number windows of the nodes each created, and
    per-stage backward ms from hooks on every node of the loss's graph."""

    forward: dict[str, float] = field(default_factory=lambda: defaultdict(float))
    backward: dict[str, float] = field(default_factory=lambda: defaultdict(float))
    windows: list[tuple[int, int, str]] = field(default_factory=list)
    param_stage: dict[int, str] = field(default_factory=dict)
    _stack: list[list] = field(default_factory=list)
    _starts: dict[int, float] = field(default_factory=dict)
    _node_stage: dict[int, str] = field(default_factory=dict)
    enabled: bool = False

    def reset(self) -> None:
        self.forward.clear()
        self.backward.clear()
        self.windows.clear()
        self._starts.clear()
        self._node_stage.clear()

    def enter(self, name: str) -> None:
        if self.enabled:
            self._stack.append([name, time.perf_counter(), _seq(), 0.0])

    def leave(self) -> None:
        if not self.enabled or not self._stack:
            return
        name, t0, s0, inner = self._stack.pop()
        dt = time.perf_counter() - t0
        self.forward[name] += (dt - inner) * 1e3
        self.windows.append((s0, _seq(), name))
        if self._stack:
            self._stack[-1][3] += dt

    def stage_of(self, node) -> str:
        var = getattr(node, "variable", None)  # AccumulateGrad: the parameter's owner
        if var is not None:
            return self.param_stage.get(id(var), "other")
        seq = node._sequence_nr()
        inside = [(s1 - s0, name) for s0, s1, name in self.windows if s0 <= seq < s1]
        return min(inside)[1] if inside else "other"  # nested stages: the innermost

    def hook_graph(self, root: torch.Tensor) -> None:
        """Time every node the backward from `root` runs, charged to its forward stage."""
        if not self.enabled or root.grad_fn is None:
            return
        todo, seen = [root.grad_fn], set()
        while todo:
            node = todo.pop()
            if node is None or id(node) in seen:
                continue
            seen.add(id(node))
            self._node_stage[id(node)] = self.stage_of(node)
            node.register_prehook(partial(self._pre, id(node)))
            node.register_hook(partial(self._post, id(node)))
            todo.extend(n for n, _ in node.next_functions)

    def _pre(self, key, grad_outputs):
        self._starts[key] = time.perf_counter()

    def _post(self, key, grad_inputs, grad_outputs):
        t0 = self._starts.pop(key, None)
        if t0 is not None:
            self.backward[self._node_stage[key]] += (time.perf_counter() - t0) * 1e3


def instrument(model, rec: StageRecorder) -> None:
    """Hooks on the detector's parts (no change to what they compute)."""
    def wrap(obj, attr, name):
        fn = getattr(obj, attr)

        def timed(*a, **kw):
            rec.enter(name)
            try:
                out = fn(*a, **kw)
            finally:
                rec.leave()
            if attr == "loss":
                rec.hook_graph(out["total"])
            return out
        setattr(obj, attr, timed)  # an instance attribute: shadows the method for this model only

    def hooks(module, name):
        if module is None:
            return
        module.register_forward_pre_hook(lambda m, a: rec.enter(name))
        module.register_forward_hook(lambda m, a, o: rec.leave())
        for p in module.parameters():
            rec.param_stage.setdefault(id(p), name)

    wrap(model, "voxelize_lidar", "voxelize")
    hooks(model.voxel_encoder, "voxel_encoder")
    hooks(model.sparse_encoder, "sparse_encoder")
    if model.radar_stream is not None:
        wrap(model, "voxelize_radar", "radar_voxelize")
        hooks(model.radar_stream.backbone, "radar_backbone")
        for p in model.radar_stream.pfn.parameters():
            rec.param_stage[id(p)] = "radar_pillars"
        wrap(model.radar_stream, "canvas", "radar_pillars")
    hooks(model.lidar_backbone, "lidar_backbone")
    hooks(model.fusion, "fusion")
    hooks(model.neck, "neck")
    hooks(model.head, "head")
    wrap(model.head, "loss", "loss")
    for attr in ("stacked_targets", "targets"):  # the batched head's, or the per-task one's
        if hasattr(model.head, attr):
            wrap(model.head, attr, "targets")


class PartTimer:
    def __init__(self):
        self.ms: dict[str, float] = defaultdict(float)

    @contextlib.contextmanager
    def __call__(self, stage: str):
        t0 = time.perf_counter()
        yield
        self.ms[stage] += (time.perf_counter() - t0) * 1e3


# ----- runs ----------------------------------------------------------------------------------------


@dataclass
class Run:
    variant: str  # the row label: the variant, /shape for a lite shape other than lite's own
    mode: str
    model: torch.nn.Module
    optimizer: object
    scheduler: object
    cfg: TrainConfig
    rec: StageRecorder
    steps_ms: list[float] = field(default_factory=list)
    cpu_ms: list[float] = field(default_factory=list)  # process CPU time: robust to other processes' load
    profiles: list[tuple[dict, dict, dict, float]] = field(default_factory=list)
    step: int = 0

    def run(self, batch, profile: bool) -> None:
        self.model.train()
        parts = PartTimer()
        self.rec.reset()
        self.rec.enabled = profile
        t0, c0 = time.perf_counter(), time.process_time()
        train_step(self.model, self.model, batch, self.optimizer, self.scheduler, self.cfg, torch.device("cpu"),
                   self.step, timer=parts)
        dt, cpu = (time.perf_counter() - t0) * 1e3, (time.process_time() - c0) * 1e3
        self.rec.enabled = False
        self.step += 1
        if profile:
            self.profiles.append((dict(self.rec.forward), dict(self.rec.backward), dict(parts.ms), dt))
        else:
            self.steps_ms.append(dt)
            self.cpu_ms.append(cpu)


def run_label(variant, shape: str) -> str:
    return variant.name if shape == LITE_SHAPE.value else f"{variant.name}/{shape}"


def build_run(variant, mode: str, args, base: TrainConfig, total_steps: int, shape: str = LITE_SHAPE.value) -> Run:
    det = preset(args.preset, variant.fusion, variant.gate)
    if args.preset == "lite":
        det = lite_shape(det, shape)
    cfg = dataclasses.replace(base, bf16=mode == "bf16", batch_size=args.batch_size)
    torch.manual_seed(cfg.seed)
    model = build_detector(det)
    optimizer, scheduler = optimisation(model, cfg, total_steps)
    rec = StageRecorder()
    instrument(model, rec)
    return Run(run_label(variant, shape), mode, model, optimizer, scheduler, cfg, rec)


def median_dict(ds: list[dict]) -> dict[str, float]:
    keys = {k for d in ds for k in d}
    return {k: statistics.median(d.get(k, 0.0) for d in ds) for k in keys}


def time_validation(variant, args, data, n: int) -> float:
    """ms per validation frame (the trainer validates its fp32 model with `predict`'s batches)."""
    det = preset(args.preset, variant.fusion, variant.gate)
    torch.manual_seed(0)
    model = build_detector(det).eval()
    from lirafusion.model.inputs import frames_to_batch

    tokens = (data.val_tokens or data.train_tokens)[: n + EVAL_BATCH_SIZE]
    chunks = [tokens[i:i + EVAL_BATCH_SIZE] for i in range(0, len(tokens), EVAL_BATCH_SIZE)]
    times = []
    for j, chunk in enumerate(chunks):
        t0 = time.perf_counter()
        model.detect(frames_to_batch([data.frames.frame(t) for t in chunk], det.input))
        if j:  # the first forward is warm-up
            times.append((time.perf_counter() - t0) * 1e3 / len(chunk))
    return statistics.median(times)


def main() -> int:
    names = [v.name for v in VARIANTS]
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--preset", choices=["lite", "tiny"], default="lite")
    ap.add_argument("--variants", nargs="+", choices=names, default=names)
    ap.add_argument("--modes", nargs="+", choices=["fp32", "bf16"], default=["fp32", "bf16"])
    ap.add_argument("--threads", nargs="+", type=int, default=[1, 2])
    ap.add_argument("--steps", type=int, default=3, help="timed steps per run (after warm-up)")
    ap.add_argument("--profile-steps", type=int, default=1, help="extra steps with per-stage hooks")
    ap.add_argument("--batch-size", type=int, default=TrainConfig.batch_size)
    ap.add_argument("--dataset", choices=["bench", "demo"], default="bench")
    ap.add_argument("--malloc", choices=["retain", "default"], default="retain",
                    help="retain: the trainer's retain_freed_memory(); default: glibc's own thresholds")
    ap.add_argument("--no-validation", action="store_true", help="skip timing validation for the projection")
    ap.add_argument("--lite-shapes", nargs="+", choices=SHAPE_NAMES, default=[LITE_SHAPE.value],
                    help="lite's dense-part shapes to time beside each variant (lirafusion/model/lite_shapes.py)")
    args = ap.parse_args()
    base = schedule()
    retained = retain_freed_memory() if args.malloc == "retain" else False
    with open("/proc/cpuinfo") as f:
        cpu = next((ln.split(":", 1)[1].strip() for ln in f if ln.startswith("model name")), "?")
    print(f"torch {torch.__version__}, {cpu}, {os.cpu_count()} CPUs, load average {os.getloadavg()[0]:.1f}; "
          f"malloc: {'freed memory retained' if retained else 'glibc defaults'}; zoo fine-tune: {FINETUNE_EPOCHS} epochs")

    root, version = ensure_dataset(args.dataset, progress=False)
    split = {"bench": ("train", "val"), "demo": ("", "")}[args.dataset]
    base = dataclasses.replace(base, train_split=split[0], val_split=split[1], workers=0)
    det0 = preset(args.preset, VARIANTS[0].fusion, VARIANTS[0].gate)
    t0 = time.perf_counter()
    data = load_train_data(base, det0, root, version)  # the GT database: the dataset's cache (lirafusion.train.gt_cache_root)
    print(f"dataset {args.dataset} ({root}): {len(data.train_tokens)} training frames, {len(data.val_tokens)} "
          f"validation frames; data set-up (GT database on first use) {time.perf_counter() - t0:.1f} s")

    n_batches = WARMUP_STEPS + args.steps + args.profile_steps
    order = epoch_order(len(data.dataset), 0, base.seed, DistInfo(), data.balanced)
    data.dataset.epoch = 0
    batches, data_ms, read_ms = [], [], []
    for b in range(n_batches):
        idx = order[b * args.batch_size:(b + 1) * args.batch_size]
        t0 = time.perf_counter()
        for i in idx:
            data.frames.frame(data.train_tokens[i])
        t1 = time.perf_counter()
        batches.append(collate([data.dataset[i] for i in idx], det0.input))
        t2 = time.perf_counter()
        read_ms.append((t1 - t0) * 1e3)
        data_ms.append((t2 - t1) * 1e3)
    d_med, r_med = statistics.median(data_ms), statistics.median(read_ms)
    print(f"data per batch of {args.batch_size} (serial, this process): {d_med:.0f} ms "
          f"(reading the frames alone {r_med:.0f} ms; augmentation + GT paste + shuffle + collate the rest)")

    results = {}
    variants = [v for v in VARIANTS if v.name in args.variants]
    steps_per_epoch = len(data.train_tokens) // args.batch_size
    for threads in args.threads:
        torch.set_num_threads(threads)
        runs = [build_run(v, m, args, base, steps_per_epoch * base.epochs, shape)
                for v in variants for shape in args.lite_shapes for m in args.modes]
        params = {r.variant: count_parameters(r.model) for r in runs}
        for s, batch in enumerate(batches):
            for r in runs:
                r.run(batch, profile=s >= WARMUP_STEPS + args.steps)
                if s < WARMUP_STEPS:
                    r.steps_ms.clear()
                    r.cpu_ms.clear()
        load = os.getloadavg()[0]
        print(f"\n== {args.preset}, {threads} thread(s), batch {args.batch_size}, load average {load:.1f}; "
              f"ms per step (medians; step = wall, cpu = process CPU time), forward stages | backward by stage | clip, optimizer")
        cols = [c for c in FORWARD if any(c in p[0] for r in runs for p in r.profiles)]
        head = f"{'variant':<16}{'mode':<5}{'fr/s':>6}{'step':>7}{'cpu':>7} |" + "".join(f"{SHORT[c]:>7}" for c in cols) \
            + " |" + "".join(f"{SHORT[c]:>7}" for c in cols + ["other"]) + " |" + f"{'clip':>6}{'opt':>6}"
        print(head)
        for r in runs:
            step = statistics.median(r.steps_ms)
            fwd = median_dict([p[0] for p in r.profiles])
            bwd = median_dict([p[1] for p in r.profiles])
            parts = median_dict([p[2] for p in r.profiles])
            # Backward time in no node (the engine, zero_grad) and forward time outside the stages (glue).
            bwd["other"] = max(parts.get("backward", 0.0) - sum(bwd.values()), 0.0)
            fps = args.batch_size / step * 1e3
            results[(threads, r.variant, r.mode)] = (fps, step, fwd, bwd, parts)
            print(f"{r.variant:<16}{r.mode:<5}{fps:>6.2f}{step:>7.0f}{statistics.median(r.cpu_ms):>7.0f} |"
                  + "".join(f"{fwd.get(c, 0.0):>7.0f}" for c in cols) + " |"
                  + "".join(f"{bwd.get(c, 0.0):>7.0f}" for c in cols + ["other"]) + " |"
                  + f"{parts.get('clip', 0.0):>6.0f}{parts.get('optimizer', 0.0):>6.0f}")
        ratio = [statistics.median(p[3] for p in r.profiles) / statistics.median(r.steps_ms) for r in runs]
        print(f"(hooked steps / plain steps: median {statistics.median(ratio):.2f}; backward 'other' = backward time in "
              f"no node: the autograd engine, zero_grad)")
        del runs
    print(f"\n== frames/s (wall; batch {args.batch_size}, {args.preset})")
    print(f"{'variant':<16}{'params':>10}" + "".join(f"{m + ' ' + str(t) + 't':>12}" for t in args.threads for m in args.modes))
    for label in [run_label(v, shape) for v in variants for shape in args.lite_shapes]:
        print(f"{label:<16}{params[label]:>10,}"
              + "".join(f"{results[(t, label, m)][0]:>12.2f}" for t in args.threads for m in args.modes))
    print(f"\npeak RSS {resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024:.0f} MB")

    # A zoo fine-tune of full_cs (the budgeted protocol's K epochs, fp32), at each thread count measured.
    target = next(v for v in VARIANTS if v.name == "full_cs")
    mode = "bf16" if base.bf16 else "fp32"
    val_frames = len(data.val_tokens) if base.val_split else 0
    validations = sum(1 for e in range(1, base.epochs + 1) if e % base.val_every == 0 or e == base.epochs)
    print(f"\n== projected wall time of a zoo fine-tune of full_cs ({base.epochs} epochs x "
          f"{steps_per_epoch * args.batch_size} frames, {mode}; {validations} validation(s) of {val_frames} frames)")
    for threads in args.threads:
        for m in args.modes:
            key = (threads, target.name, m)
            if key not in results:
                continue
            torch.set_num_threads(threads)
            val_ms = 0.0 if args.no_validation or not val_frames else time_validation(target, args, data, VAL_TIMED_FRAMES)
            fps, step = results[key][:2]
            train_s = steps_per_epoch * base.epochs * step / 1e3
            data_s = steps_per_epoch * base.epochs * d_med / 1e3
            val_s = validations * val_frames * val_ms / 1e3
            note = " (the schedule's mode)" if m == mode else ""
            print(f"{threads} thread(s) {m}{note}: steps {train_s / 60:.1f} min + validation (fp32, {val_ms:.0f} ms per "
                  f"frame on random weights) {val_s / 60:.1f} min "
                  f"= {(train_s + val_s) / 60:.1f} min; with the data loading not overlapped "
                  f"{(train_s + val_s + data_s) / 60:.1f} min")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
