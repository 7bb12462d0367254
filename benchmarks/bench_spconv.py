"""spconv 2.3.8 against this repository's SparseEncoder: the same voxels, copied weights, CPU.

spconv is not a project dependency (docs/design.md §3); install it in a venv of its own with the
project beside it, then run from the repository root:

    python3.11 -m venv /tmp/spv
    /tmp/spv/bin/pip install torch==2.13.0 'numpy<2' spconv==2.3.8
    /tmp/spv/bin/pip install -e . --no-deps
    /tmp/spv/bin/pip install --no-deps nuscenes-devkit==1.2.0 pyquaternion safetensors tqdm threadpoolctl \
        opencv-python-headless==4.11.0.86 matplotlib ...   # what the import of the frame loader asks for
    /tmp/spv/bin/python benchmarks/bench_spconv.py [--presets lite nuscenes] [--repeats 7]

The native library (lirafusion/native) is found by its tag (source + torch version + CPU flags), so
the same torch on the same machine loads the build the project venv made.

Voxels: one `demo` frame (the simulator's nuScenes-format dataset) through the detector's own
voxelization and voxel encoder, per preset. The spconv network is built by walking our encoder's
module tree (SubMConv3d with the same indice keys, SparseConv3d with the same kernel / stride /
padding, BatchNorm1d eps 1e-3 momentum 0.01, ReLU, the same residual blocks), weights copied from
our (out, in, kz, ky, kx) into spconv's (out, kz, ky, kx, in).

spconv on CPU: only 1 thread is correct (its scatter-add races between OpenMP threads), so it runs
at torch.set_num_threads(1) and OMP_NUM_THREADS=1 (set here before torch loads, for its own
bundled libgomp). Its backward asks for a CUDA stream before taking its own CPU branch
(spconv/pytorch/ops.py indice_conv_backward: `stream = get_current_stream()`, unused on CPU); the
script shows that error, then replaces `get_current_stream` with a function returning 0 so that
spconv's own CPU backward (gather, mm, scatter_add) runs, and checks its gradients against ours.

Timing: implementations interleaved within every repeat, after warm-up; at 1 thread the CPU time
of the calling thread (`time.thread_time`) is all the work and is the number to compare on a
loaded machine; wall time is printed beside it, and process CPU time (all threads) for the
2-thread runs. Every call builds its rulebooks / indice pairs afresh (new tensor each call), as in
the detector. Prints only.
"""

from __future__ import annotations

import os

os.environ.setdefault("OMP_NUM_THREADS", "1")  # before torch / spconv load their OpenMP runtimes

import argparse  # noqa: E402
import contextlib  # noqa: E402
import io  # noqa: E402
import copy  # noqa: E402
import statistics  # noqa: E402
import sys  # noqa: E402
import time  # noqa: E402
import traceback  # noqa: E402
import warnings  # noqa: E402
from collections.abc import Callable  # noqa: E402
from pathlib import Path  # noqa: E402

import torch  # noqa: E402
import torch.nn.functional as F  # noqa: E402
from torch import nn  # noqa: E402

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from lirafusion import native  # noqa: E402
from lirafusion.config import preset  # noqa: E402
from lirafusion.model import sparse_conv as sc  # noqa: E402
from lirafusion.model.detector import build_detector  # noqa: E402
from lirafusion.model.inputs import frames_to_batch  # noqa: E402
from lirafusion.model.sparse_encoder import SparseEncoder  # noqa: E402

try:
    import spconv  # noqa: E402
    import spconv.pytorch as sp  # noqa: E402
    import spconv.pytorch.ops as sp_ops  # noqa: E402
except ImportError:
    sys.exit("spconv is not installed in this interpreter; see the module docstring for a venv with it")

WARMUP = 2
# spconv's SparseConvTensor.dense() indexes with a list (its code, not ours)
warnings.filterwarnings("ignore", message="Using a non-tuple sequence for multidimensional indexing")


# --------------------------------------------------------------------------------------------
# The spconv twin of our encoder


class SpconvBasicBlock(sp.SparseModule):
    """mmdet3d SparseBasicBlock in spconv: conv1, bn1, relu, conv2, bn2, + identity, relu."""

    def __init__(self, channels: int, indice_key: str | None):
        super().__init__()
        self.conv1 = sp.SubMConv3d(channels, channels, 3, padding=1, bias=False, indice_key=indice_key)
        self.bn1 = nn.BatchNorm1d(channels, eps=sc.BN_EPS, momentum=sc.BN_MOMENTUM)
        self.conv2 = sp.SubMConv3d(channels, channels, 3, padding=1, bias=False, indice_key=indice_key)
        self.bn2 = nn.BatchNorm1d(channels, eps=sc.BN_EPS, momentum=sc.BN_MOMENTUM)

    def forward(self, x):
        identity = x.features
        out = self.conv1(x)
        out = out.replace_feature(F.relu(self.bn1(out.features)))
        out = self.conv2(out)
        return out.replace_feature(F.relu(self.bn2(out.features) + identity))


def _copy_weight(ours: nn.Module, theirs: nn.Module) -> None:
    """(out, in, kz, ky, kx) -> spconv's (out, kz, ky, kx, in)."""
    w = ours.weight.detach().permute(0, 2, 3, 4, 1).contiguous()
    if tuple(theirs.weight.shape) != tuple(w.shape):
        raise RuntimeError(f"spconv weight {tuple(theirs.weight.shape)} vs ours permuted {tuple(w.shape)}")
    with torch.no_grad():
        theirs.weight.copy_(w)
        if ours.bias is not None:
            theirs.bias.copy_(ours.bias.detach())


def to_spconv(m: nn.Module) -> nn.Module:
    """The spconv module equivalent to one of ours, weights and BN state copied."""
    if isinstance(m, sc.SparseSequential):
        return sp.SparseSequential(*[to_spconv(c) for c in m])
    if isinstance(m, sc.SubMConv3d):
        out = sp.SubMConv3d(m.in_channels, m.out_channels, m.kernel_size, stride=1,
                            padding=tuple(k // 2 for k in m.kernel_size), bias=m.bias is not None,
                            indice_key=m.indice_key)
        _copy_weight(m, out)
        return out
    if isinstance(m, sc.SparseConv3d):
        out = sp.SparseConv3d(m.in_channels, m.out_channels, m.kernel_size, stride=m.stride, padding=m.padding,
                              bias=m.bias is not None)
        _copy_weight(m, out)
        return out
    if isinstance(m, sc.SparseBatchNorm):
        return copy.deepcopy(m.bn)
    if isinstance(m, sc.SparseReLU):
        return nn.ReLU()
    if isinstance(m, sc.SparseBasicBlock):
        out = SpconvBasicBlock(m.conv1.in_channels, m.conv1.indice_key)
        _copy_weight(m.conv1, out.conv1)
        _copy_weight(m.conv2, out.conv2)
        out.bn1.load_state_dict(m.bn1.bn.state_dict())
        out.bn2.load_state_dict(m.bn2.bn.state_dict())
        return out
    raise TypeError(f"no spconv twin for {type(m).__name__}")


class SpconvEncoder(nn.Module):
    """conv_input, encoder_layers, conv_out of our SparseEncoder, in spconv, -> the same BEV view."""

    def __init__(self, ours: SparseEncoder):
        super().__init__()
        self.grid_shape = list(ours.grid_shape)
        self.conv_input = to_spconv(ours.conv_input)
        self.encoder_layers = to_spconv(ours.encoder_layers)
        self.conv_out = to_spconv(ours.conv_out)

    def forward(self, features: torch.Tensor, coords_i32: torch.Tensor, batch_size: int) -> torch.Tensor:
        x = sp.SparseConvTensor(features, coords_i32, self.grid_shape, batch_size)
        x = self.conv_out(self.encoder_layers(self.conv_input(x)))
        dense = x.dense()  # (B, C, D, H, W)
        b, c, d, h, w = dense.shape
        return dense.view(b, c * d, h, w)


def randomize_bn(module: nn.Module, gen: torch.Generator) -> None:
    """Non-trivial BN affine and running statistics, so an eval-mode comparison tests them too."""
    for bn in module.modules():
        if isinstance(bn, nn.BatchNorm1d):
            c = bn.num_features
            with torch.no_grad():
                bn.weight.copy_(0.5 + torch.rand(c, generator=gen))
                bn.bias.copy_(0.2 * torch.randn(c, generator=gen))
                bn.running_mean.copy_(0.1 * torch.randn(c, generator=gen))
                bn.running_var.copy_(0.5 + torch.rand(c, generator=gen))


# --------------------------------------------------------------------------------------------
# Voxels


def demo_voxels(preset_name: str):
    """(features, coords int64, model) of one demo frame through the detector's voxelization."""
    from lirafusion.data.nuscenes_frames import NuScenesFrames
    from lirafusion.sim.datasets import ensure_dataset

    cfg = preset(preset_name)
    root, version = ensure_dataset("demo", progress=False)
    loader = NuScenesFrames.for_inputs(root, version, cfg.input)
    tokens = loader.sample_tokens()
    frame = loader.frame(tokens[len(tokens) // 4])  # bench_detector.py's choice: past the scene starts
    torch.manual_seed(0)
    model = build_detector(cfg).eval()
    batch = frames_to_batch([frame], cfg.input)
    with torch.no_grad():
        vox = model.voxelize_lidar(model.lidar_points(batch))
        feats = model.lidar_features(vox).float()
    return feats.contiguous(), vox.coords.long().contiguous(), model, frame.token if hasattr(frame, "token") else ""


# --------------------------------------------------------------------------------------------
# Comparison


def rel_max(ref: torch.Tensor, got: torch.Tensor) -> float:
    """max |ref - got| / max |ref|."""
    return float((ref - got).abs().max() / ref.abs().max().clamp(min=1e-30))


def rel_l2(ref: torch.Tensor, got: torch.Tensor) -> float:
    return float((ref - got).norm() / ref.norm().clamp(min=1e-30))


def spconv_backward_patch() -> str | None:
    """Try spconv's CPU backward once; if it asks for CUDA, patch the stream query. Returns the error."""
    torch.manual_seed(1)
    coords = torch.unique(torch.randint(0, 12, (600, 3)), dim=0)
    idx = torch.cat([torch.zeros(len(coords), 1, dtype=torch.long), coords], 1).int()
    f = torch.randn(len(idx), 4, requires_grad=True)
    net = sp.SparseSequential(sp.SubMConv3d(4, 4, 3, bias=False, indice_key="t"))
    y = net(sp.SparseConvTensor(f, idx, [12, 12, 12], 1))
    try:
        with contextlib.redirect_stderr(io.StringIO()), contextlib.redirect_stdout(io.StringIO()):  # its debug dump
            y.features.sum().backward()
        return None
    except Exception as e:  # noqa: BLE001 -- report whatever spconv raises
        err = f"{type(e).__name__}: {e}".strip()
        where = [fr for fr in traceback.extract_tb(e.__traceback__) if "spconv" in fr.filename]
        if where:
            fr = where[-1]
            err += f" (at {Path(fr.filename).parent.name}/{Path(fr.filename).name}:{fr.lineno} `{fr.line}`)"
    if not torch.cuda.is_available():
        sp_ops.get_current_stream = lambda: 0  # only the CUDA branch uses the stream
    return err


def _train_grads(model: nn.Module, feats: torch.Tensor, run, cot: torch.Tensor, backward: bool, weight_to_ours):
    """Training-mode BEV, and (backward) the gradients of the voxel features, conv weights (in our
    layout) and BN weights, of a copy of `model`, so the timed models' BN running stats stay put."""
    m = copy.deepcopy(model).train()
    f = feats.clone().requires_grad_(True)
    bev = run(m, f)
    if not backward:
        return bev.detach(), None, None, None
    (bev * cot.to(bev.dtype)).sum().backward()
    convs = [weight_to_ours(c.weight.grad) for c in m.modules()
             if isinstance(c, (sc._SparseConvBase, sp.conv.SparseConvolution))]
    bns = [b.weight.grad for b in m.modules() if isinstance(b, nn.BatchNorm1d)]
    return bev.detach(), f.grad, convs, bns


def _fmt(pairs: list[tuple[torch.Tensor, torch.Tensor]]) -> str:
    """The worst max relative error over (reference, other) pairs."""
    return f"{max(rel_max(x.double(), y.double()) for x, y in pairs):.2e}"


def check_agreement(ours: SparseEncoder, theirs: SpconvEncoder, feats: torch.Tensor, coords: torch.Tensor,
                    cot: torch.Tensor, backward_ok: bool) -> None:
    """fp32 ours (native) and spconv against each other and against an fp64 reference (ours through
    the pure-torch GATHER_GEMM path in float64); then spconv and ours both in float64, where rounding
    is out of the way (an fp32 activation that lands on the other side of a ReLU kink flips one
    gradient entry, which shows as a ~1e-3 max relative gradient error and nothing else)."""
    torch.set_num_threads(1)
    c32 = coords.int().contiguous()
    ident = lambda g: g  # noqa: E731
    from_sp = lambda g: g.permute(0, 4, 1, 2, 3)  # noqa: E731 -- spconv (out, kz, ky, kx, in) -> ours
    ref = copy.deepcopy(ours).double()
    sc.set_conv_strategy(ref, sc.ConvStrategy.GATHER_GEMM)
    ours64 = copy.deepcopy(ours).double()  # native strategy, float64
    theirs64 = copy.deepcopy(theirs).double()
    models = {
        "ours": (ours, feats, coords, ident),
        "spconv": (theirs, feats, c32, from_sp),
        "ref64": (ref, feats.double(), coords, ident),
        "ours64": (ours64, feats.double(), coords, ident),
        "spconv64": (theirs64, feats.double(), c32, from_sp),
    }
    ev, tr = {}, {}
    for k, (m, f, c, to_ours) in models.items():
        m.eval()
        with torch.no_grad():
            ev[k] = m(f, c, 1)
        tr[k] = _train_grads(m, f, lambda mm, ff, c=c: mm(ff, c, 1), cot, backward_ok, to_ours)
    print(f"  BEV {tuple(ev['ours'].shape)}, nonzero cells ours {int((ev['ours'] != 0).any(1).sum())} "
          f"spconv {int((ev['spconv'] != 0).any(1).sum())}")
    rows = [("eval BEV", lambda d, k: [(d["ev"][k[0]], d["ev"][k[1]])]),
            ("train BEV (batch stats)", lambda d, k: [(d["tr"][k[0]][0], d["tr"][k[1]][0])])]
    if backward_ok:
        rows += [("grad voxel features", lambda d, k: [(d["tr"][k[0]][1], d["tr"][k[1]][1])]),
                 ("grad conv weights (worst layer)", lambda d, k: list(zip(d["tr"][k[0]][2], d["tr"][k[1]][2]))),
                 ("grad BN weights (worst layer)", lambda d, k: list(zip(d["tr"][k[0]][3], d["tr"][k[1]][3])))]
    d = {"ev": ev, "tr": tr}
    print(f"  {'max rel err':32s} {'spconv vs ours':>15s} {'ours vs fp64':>13s} {'spconv vs fp64':>15s} {'fp64: spconv vs ours':>21s}")
    for name, get in rows:
        print(f"  {name:32s} {_fmt(get(d, ('ours', 'spconv'))):>15s} {_fmt(get(d, ('ref64', 'ours'))):>13s} "
              f"{_fmt(get(d, ('ref64', 'spconv'))):>15s} {_fmt(get(d, ('ours64', 'spconv64'))):>21s}")
    if backward_ok:
        g, h = tr["ours"][1], tr["spconv"][1]
        print(f"  (fp32 grad voxel features rel L2: spconv vs ours {rel_l2(g, h):.2e}; "
              f"fp64 ours vs reference path {_fmt([(tr['ref64'][1], tr['ours64'][1])])})")
    else:
        print("  gradients: spconv backward did not run")


# --------------------------------------------------------------------------------------------
# Timing


class Case:
    def __init__(self, name: str, threads: int, fn: Callable[[], None], prep: Callable[[], None] | None = None):
        self.name, self.threads, self.fn, self.prep = name, threads, fn, prep
        self.wall: list[float] = []
        self.thread: list[float] = []
        self.proc: list[float] = []

    def run(self, record: bool) -> None:
        torch.set_num_threads(self.threads)
        if self.prep is not None:
            self.prep()
        w0, t0, p0 = time.perf_counter(), time.thread_time(), time.process_time()
        self.fn()
        w1, t1, p1 = time.perf_counter(), time.thread_time(), time.process_time()
        if record:
            self.wall.append(w1 - w0)
            self.thread.append(t1 - t0)
            self.proc.append(p1 - p0)


def make_cases(ours: SparseEncoder, theirs: SpconvEncoder, feats: torch.Tensor, coords: torch.Tensor,
               cot: torch.Tensor, backward_ok: bool) -> list[Case]:
    c32 = coords.int().contiguous()
    # The detector's voxel features carry a gradient (JointVoxelEncoder's radar projection), so
    # training computes the first conv's input gradient too: both implementations do it here.
    ft = feats.clone().requires_grad_(True)

    def zero(m: nn.Module, train: bool):
        def prep():
            m.train(train)
            m.zero_grad(set_to_none=True)
            ft.grad = None
        return prep

    def fwd_ours():
        with torch.no_grad():
            ours(feats, coords, 1)

    def fwd_sp():
        with torch.no_grad():
            theirs(feats, c32, 1)

    def train_fwd_ours():
        ours(ft, coords, 1)

    def train_fwd_sp():
        theirs(ft, c32, 1)

    def step_ours():
        (ours(ft, coords, 1) * cot).sum().backward()

    def step_sp():
        (theirs(ft, c32, 1) * cot).sum().backward()

    cases = [
        Case("spconv fwd  (eval, no_grad)", 1, fwd_sp, zero(theirs, False)),
        Case("ours   fwd  (eval, no_grad)", 1, fwd_ours, zero(ours, False)),
        Case("ours   fwd  (eval, no_grad)", 2, fwd_ours, zero(ours, False)),
        Case("spconv train fwd only", 1, train_fwd_sp, zero(theirs, True)),
        Case("ours   train fwd only", 1, train_fwd_ours, zero(ours, True)),
    ]
    if backward_ok:
        cases.append(Case("spconv train fwd+bwd", 1, step_sp, zero(theirs, True)))
    cases += [
        Case("ours   train fwd+bwd", 1, step_ours, zero(ours, True)),
        Case("ours   train fwd+bwd", 2, step_ours, zero(ours, True)),
    ]
    return cases


def ms(xs: list[float]) -> str:
    return f"{1000 * statistics.median(xs):8.1f} {1000 * min(xs):8.1f}"


def report(cases: list[Case]) -> None:
    print(f"  {'case':30s} {'thr':>3s} | {'thread CPU ms':>17s} | {'wall ms':>17s} | {'proc CPU':>8s} | vs spconv")
    print(f"  {'':30s} {'':3s} | {'median':>8s} {'min':>8s} | {'median':>8s} {'min':>8s} | {'median':>8s} | (thread CPU med; 2 thr: wall)")
    ref = {}
    for c in cases:
        if c.name.startswith("spconv"):
            ref[c.name.split(None, 1)[1]] = (statistics.median(c.thread), statistics.median(c.wall))
    for c in cases:
        key = c.name.split(None, 1)[1]
        note = ""
        if not c.name.startswith("spconv") and key in ref:
            mine = statistics.median(c.thread) if c.threads == 1 else statistics.median(c.wall)
            theirs = ref[key][0] if c.threads == 1 else ref[key][1]
            note = f"spconv/ours {theirs / mine:4.2f}x"
        tcpu = ms(c.thread) if c.threads == 1 else f"{'-':>8s} {'-':>8s}"
        print(f"  {c.name:30s} {c.threads:3d} | {tcpu} | {ms(c.wall)} | {1000 * statistics.median(c.proc):8.1f} | {note}")
        if c.threads == 1 and statistics.median(c.proc) > 1.15 * statistics.median(c.thread):
            print(f"    ! process CPU exceeds thread CPU by {statistics.median(c.proc) / statistics.median(c.thread):.2f}x: other threads worked")


def bench_preset(name: str, repeats: int, backward_ok: bool) -> None:
    feats, coords, model, _ = demo_voxels(name)
    ours: SparseEncoder = model.sparse_encoder
    gen = torch.Generator().manual_seed(0)
    randomize_bn(ours, gen)
    theirs = SpconvEncoder(ours)
    with torch.no_grad():
        bev_shape = ours.eval()(feats, coords, 1).shape
    cot = torch.randn(bev_shape, generator=gen)
    print(f"\n=== {name}: {feats.shape[0]} voxels x {feats.shape[1]} features, grid {ours.grid_shape}, "
          f"layer shapes {ours.layer_shapes}, {sum(isinstance(m, sc.SparseBasicBlock) for m in ours.modules())} residual blocks, "
          f"our conv strategy {sc.default_strategy(feats).value}, load avg {os.getloadavg()}")
    print("agreement at 1 thread (max rel err = max|ref - x| / max|ref|):")
    check_agreement(ours, theirs, feats, coords, cot, backward_ok)
    cases = make_cases(ours, theirs, feats, coords, cot, backward_ok)
    for _ in range(WARMUP):
        for c in cases:
            c.run(record=False)
    for r in range(repeats):
        order = cases if r % 2 == 0 else cases[::-1]  # alternate the order: no case always follows another
        for c in order:
            c.run(record=True)
    print(f"timings, {repeats} interleaved repeats after {WARMUP} warm-up (load avg after: {os.getloadavg()}):")
    report(cases)


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--presets", nargs="+", default=["lite", "nuscenes"])
    p.add_argument("--repeats", type=int, default=7)
    args = p.parse_args()
    torch.set_num_threads(1)
    print(f"torch {torch.__version__}, spconv {spconv.__version__}, native available {native.available()}, "
          f"cores {os.cpu_count()}, OMP_NUM_THREADS={os.environ.get('OMP_NUM_THREADS')}, load avg {os.getloadavg()}")
    err = spconv_backward_patch()
    backward_ok = True
    if err is not None:
        print(f"spconv backward on CPU, as shipped: {err}")
        again = spconv_backward_patch()
        if again is None:
            print("  -> patched spconv.pytorch.ops.get_current_stream to return 0 (no CUDA): its CPU backward branch runs")
        else:
            backward_ok = False
            print(f"  -> still fails after the patch ({again}); spconv timed in train-mode forward only")
    else:
        print("spconv backward on CPU runs as shipped")
    for name in args.presets:
        bench_preset(name, args.repeats, backward_ok)


if __name__ == "__main__":
    main()
