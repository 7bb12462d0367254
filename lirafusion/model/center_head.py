"""CenterHead (CenterPoint; mmdet3d's `CenterHead` + `CenterPointBBoxCoder` as the paper's configs set them).

One heatmap per class group ("task") plus, per task, regression maps: reg (2, sub-cell offset),
height (1, box-centre z), dim (3, log l w h), rot (2, sin cos yaw), vel (2). Training targets are
CenterNet Gaussians with CenterPoint's radius rule; losses are the Gaussian focal loss on the
heatmaps and a code-weighted L1 on the regression at object centres; decoding takes the top K
peaks, thresholds the scores and runs circle NMS per task.

With `HeadConfig.dcn_heads` (the `nuscenes_center` preset) every task's heads read deformably adapted
features, as CenterPoint's `DCNSeparateHead` does (`DCNHeadInput`); the deformable convolution is
implemented here in plain torch (`deform_conv2d`, the reason at its definition).
"""

from __future__ import annotations

import contextlib
import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import torch
from torch import nn
from torch.nn import functional as F

from lirafusion.classes import CLASSES
from lirafusion.config import HeadConfig
from lirafusion.model.inputs import GtBoxes

# Regression outputs, in the order of the 10-value box code that `code_weights` weights.
HEAD_OUTPUTS: dict[str, int] = {"reg": 2, "height": 1, "dim": 3, "rot": 2, "vel": 2}
CODE_SIZE = sum(HEAD_OUTPUTS.values())
CODE_SIN = sum(n for name, n in list(HEAD_OUTPUTS.items())[:list(HEAD_OUTPUTS).index("rot")])  # rot's sin, then cos
# Gaussian focal loss exponents (CornerNet/CenterNet; mmdet `GaussianFocalLoss` defaults).
FOCAL_ALPHA = 2.0
FOCAL_GAMMA = 4.0
# mmdet3d `clamp_sigmoid`: keeps log() of the heatmap finite.
SIGMOID_CLAMP = 1e-4
# GT box columns (GtBoxes): x y z l w h yaw vx vy.
GT_X, GT_Y, GT_Z, GT_L, GT_W, GT_H, GT_YAW, GT_VX, GT_VY = range(9)
# The direction classifier (HeadConfig.direction_classifier): bin 0 holds yaws in [DIR_OFFSET, DIR_OFFSET + pi),
# bin 1 the other half turn. In the LiDAR frame traffic along and across the ego's road has yaws near
# multiples of pi/2 (global rotation augmentation moves them by at most 0.39 rad), so few objects sit on a
# boundary at pi/4 + k pi, where the classifier's decision is hardest.
DIR_OFFSET = math.pi / 4
DIR_BINS = 2


def direction_bin(yaw: torch.Tensor) -> torch.Tensor:
    """The direction classifier's target: which half turn from DIR_OFFSET the yaw lies in (0 or 1)."""
    return (torch.remainder(yaw - DIR_OFFSET, 2 * math.pi) >= math.pi).long()


def resolve_yaw(sin: torch.Tensor, cos: torch.Tensor, direction_logits: torch.Tensor) -> torch.Tensor:
    """The yaw of a regressed (sin, cos) placed in the half turn the classifier's (..., 2) logits pick, in
    (-pi, pi]: the regression decides the axis, the classifier front or back (SECOND's decode)."""
    axis = torch.remainder(torch.atan2(sin, cos) - DIR_OFFSET, math.pi)
    yaw = axis + DIR_OFFSET + math.pi * (direction_logits[..., 1] > direction_logits[..., 0]).to(axis.dtype)
    return torch.atan2(yaw.sin(), yaw.cos())


@dataclass(frozen=True)
class BevGrid:
    """The head's BEV raster in the LiDAR frame: cell (col, row) covers x0 + col*cell_x .. +cell_x."""

    x0: float
    y0: float
    cell_x: float
    cell_y: float


@dataclass
class TaskTargets:
    heatmap: torch.Tensor  # (B, classes, H, W)
    box: torch.Tensor  # (B, M, 10) box code, NaN velocity replaced by 0
    index: torch.Tensor  # (B, M) int64 flat cell y * W + x
    weight: torch.Tensor  # (B, M, 10): object mask x code weights (an unknown velocity trains toward 0)
    num_objects: torch.Tensor  # () float


@dataclass
class HeadTargets:
    """Every task's targets at once: the heatmap channels of all tasks in task order (task t's are its
    classes' channels), per-task box codes, cells and weights stacked on dim 1, counts per task."""

    heatmap: torch.Tensor  # (B, classes of all tasks, H, W)
    box: torch.Tensor  # (B, T, M, 10)
    index: torch.Tensor  # (B, T, M)
    weight: torch.Tensor  # (B, T, M, 10)
    num_objects: torch.Tensor  # (T,) float
    num_pos: torch.Tensor  # (T,) int64: heatmap peaks (target == 1) per task


@dataclass
class DecodedBoxes:
    """One frame's detections as tensors: (N, 9) x y z l w h yaw vx vy, scores, labels into CLASSES."""

    boxes: torch.Tensor
    scores: torch.Tensor
    labels: torch.Tensor


def gaussian_radius(length: torch.Tensor, width: torch.Tensor, min_overlap: float) -> torch.Tensor:
    """CenterPoint's heatmap radius (cells) for boxes of (length, width) cells, vectorized.

    The three cases of CornerNet's rule, as CenterPoint / mmdet3d code them (each root is halved
    rather than divided by 2a: kept, since the published models were trained with it).
    """
    h, w = length, width
    b1 = h + w
    c1 = w * h * (1 - min_overlap) / (1 + min_overlap)
    r1 = (b1 + torch.sqrt(b1**2 - 4 * c1)) / 2
    b2 = 2 * (h + w)
    c2 = (1 - min_overlap) * w * h
    r2 = (b2 + torch.sqrt(b2**2 - 16 * c2)) / 2
    a3 = 4 * min_overlap
    b3 = -2 * min_overlap * (h + w)
    c3 = (min_overlap - 1) * w * h
    r3 = (b3 + torch.sqrt(b3**2 - 4 * a3 * c3)) / 2
    return torch.minimum(torch.minimum(r1, r2), r3)


def draw_gaussians(
    heatmap: torch.Tensor, cls: torch.Tensor, cx: torch.Tensor, cy: torch.Tensor, radius: torch.Tensor
) -> None:
    """Max-paint one Gaussian per object into (C, H, W) `heatmap`, in place, all objects at once.

    Object k gets exp(-(dx^2 + dy^2) / (2 sigma^2)) on the (2r+1)^2 cells around (cx, cy), with
    sigma = (2r + 1) / 6 (CenterNet's `gaussian2D`), values below float eps dropped.
    """
    if len(cls) == 0:
        return
    c, h, w = heatmap.shape
    r_max = int(radius.max())
    off = torch.arange(-r_max, r_max + 1, device=heatmap.device)
    dy, dx = torch.meshgrid(off, off, indexing="ij")
    dx, dy = dx.reshape(1, -1), dy.reshape(1, -1)
    r = radius[:, None]
    sigma = (2 * r + 1).to(heatmap.dtype) / 6
    val = torch.exp(-(dx**2 + dy**2).to(heatmap.dtype) / (2 * sigma**2))
    x, y = cx[:, None] + dx, cy[:, None] + dy
    ok = (dx.abs() <= r) & (dy.abs() <= r) & (x >= 0) & (x < w) & (y >= 0) & (y < h)
    ok &= val >= torch.finfo(heatmap.dtype).eps
    flat = (cls[:, None] * (h * w) + y * w + x)[ok]
    heatmap.view(-1).scatter_reduce_(0, flat, val[ok], reduce="amax", include_self=True)


def global_normalizer(count: torch.Tensor, floor: float = 0.0, eps: float = 0.0) -> torch.Tensor:
    """A loss normalizer taken over the global batch: (max(sum of `count` over DDP processes, floor) +
    eps) / world size. Each process divides its loss sum by it, so that DDP's averaged gradients equal
    one process's gradients on the whole batch (mmdet's `reduce_mean` clamps per process instead,
    which differs when a task has fewer positives than processes). One process: max(count, floor) + eps."""
    world = 1
    if torch.distributed.is_available() and torch.distributed.is_initialized():
        count = count.detach().clone()
        torch.distributed.all_reduce(count)
        world = torch.distributed.get_world_size()
    return (count.float().clamp(min=floor) + eps) / world


def gaussian_focal_loss(pred: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    """Summed Gaussian focal loss of sigmoid `pred` against Gaussian `target` (positives where == 1)."""
    eps = 1e-12
    pos = target.eq(1).to(pred.dtype)
    neg = (1 - target).pow(FOCAL_GAMMA)
    pos_loss = -(pred + eps).log() * (1 - pred).pow(FOCAL_ALPHA) * pos
    neg_loss = -(1 - pred + eps).log() * pred.pow(FOCAL_ALPHA) * neg
    return (pos_loss + neg_loss).sum()


def circle_nms(centers: torch.Tensor, scores: torch.Tensor, min_dist_sq: float, max_keep: int) -> torch.Tensor:
    """Greedy NMS by BEV centre distance: a box is dropped when its squared distance to a kept,
    higher-scoring box is <= `min_dist_sq` (CenterPoint's `circle_nms`). Returns kept indices,
    best first, at most `max_keep`."""
    if len(scores) == 0:
        return torch.zeros(0, dtype=torch.long, device=scores.device)
    order = scores.argsort(descending=True)
    keep = greedy_circle_nms([centers[order]], [min_dist_sq], max_keep)[0]
    return order[torch.from_numpy(keep).to(order.device)]


def greedy_circle_nms(sorted_centers: Sequence[torch.Tensor], min_dist_sq: Sequence[float], max_keep: int) -> list[np.ndarray]:
    """Circle NMS of several independent candidate lists at once; each (n_r, 2) list is best first.
    Returns, per list, the kept positions (ascending: the greedy pass keeps best first).

    One greedy step per KEPT box for all lists together, so at most `max_keep` (83) steps whatever the
    candidate count and however many lists (a decode has tasks x frames of them), each testing the
    boxes just kept against every candidate of its list: `max_keep` x n distances per list instead of
    the n x n matrix (measured here, 1 thread, 6 lists of 300 random candidates as an untrained lite
    frame gives: 28 ms for one n x n matrix and loop per list, 5.6 ms so). It runs in numpy: per-step overhead is ~1 us there against ~10 us for the same
    tiny torch ops. The distances are the same float64 expression as a pairwise matrix, so the kept
    set is that of CenterPoint's greedy `circle_nms`. (Cluster-NMS's matrix iteration needs as many
    passes as the longest suppression chain: hundreds on an untrained model's flat heatmap.)
    """
    rows = len(sorted_centers)
    sizes = [len(c) for c in sorted_centers]
    n = max(sizes, default=0)
    if n == 0:
        return [np.zeros(0, dtype=np.int64) for _ in range(rows)]
    cx, cy = np.zeros((rows, n)), np.zeros((rows, n))
    alive = np.zeros((rows, n), dtype=bool)
    for r, cr in enumerate(sorted_centers):
        c = cr.detach().double().cpu().numpy()
        cx[r, : sizes[r]], cy[r, : sizes[r]] = c[:, 0], c[:, 1]
        alive[r, : sizes[r]] = True
    radius_sq = np.asarray(min_dist_sq, dtype=np.float64)[:, None]
    flat_x, flat_y, flat_alive = cx.ravel(), cy.ravel(), alive.ravel()
    base = np.arange(rows) * n
    picks = []
    for _ in range(max_keep):
        at = base + alive.argmax(1)  # each list's best remaining candidate; its first slot in a list with none
        has = flat_alive[at]
        if not has.any():
            break
        picks.append(at[has])
        dx = flat_x[at][:, None] - cx
        dy = flat_y[at][:, None] - cy
        # A list with none left is all False: clearing its row changes nothing.
        alive &= ~(dx * dx + dy * dy <= radius_sq)
    kept = np.zeros(rows * n, dtype=bool)
    if picks:
        kept[np.concatenate(picks)] = True
    kept = kept.reshape(rows, n)
    return [np.flatnonzero(k) for k in kept]


class GroupedSeparateHeads(nn.Module):
    """Every (task, output) conv stack of mmdet3d's `SeparateHead`s, run as grouped convolutions.

    Head g is conv3x3(in -> C_h) BN ReLU [conv3x3(C_h -> C_h) BN ReLU]... conv3x3(C_h -> out_g, bias),
    exactly as separate heads (grouped convs and BN are per channel / per group), but each layer is
    one kernel call for all heads instead of one per head: ~36 small convs per layer become one.
    The first layer of every head reads the same input, so it is a plain conv to G x C_h channels.
    The final grouped conv has max(out_g) channels per group; unused ones are sliced away.

    `first_layer` replaces that first conv with a module giving the same (B, G x C_h) output, each
    head's channels computed from its own input (`DCNHeadInput`); it initialises itself.
    """

    def __init__(self, in_channels: int, outputs: list[tuple[str, int]], head_channels: int, num_convs: int,
                 heatmap_bias: float, first_layer: nn.Module | None = None):
        super().__init__()
        if num_convs < 2:
            raise ValueError(f"head_convs must be >= 2 (hidden conv + output conv), got {num_convs}")
        self.outputs = list(outputs)
        g, hc = len(outputs), head_channels
        self.max_out = max(n for _, n in outputs)
        layers: list[nn.Module] = []
        for i in range(num_convs - 1):
            # BN keeps torch defaults: mmdet3d's CenterHead norm_cfg is a plain BN2d.
            if i == 0 and first_layer is not None:
                first: nn.Module = first_layer
            else:
                first = nn.Conv2d(in_channels if i == 0 else g * hc, g * hc, 3, padding=1, bias=False, groups=1 if i == 0 else g)
            layers += [first, nn.BatchNorm2d(g * hc), nn.ReLU(inplace=True)]
        self.hidden = nn.Sequential(*layers)
        self.final = nn.Conv2d(g * hc, g * self.max_out, 3, padding=1, bias=True, groups=g)
        # CenterPoint's SepHead init: Kaiming (fan_out) for the regression heads; the heatmap heads keep
        # torch's default (small) weights with the prior bias, so training starts at sigmoid ~ 0.1.
        for conv in [m for m in self.hidden if isinstance(m, nn.Conv2d)] + [self.final]:
            per = conv.out_channels // g
            for k, (name, _) in enumerate(outputs):
                if name != "heatmap":
                    # Initialised per head so fan_out is one head's, as for a separate conv.
                    nn.init.kaiming_normal_(conv.weight.data[k * per:(k + 1) * per], mode="fan_out", nonlinearity="relu")
        with torch.no_grad():
            bias = self.final.bias.view(g, self.max_out)
            for k, (name, _) in enumerate(outputs):
                bias[k] = heatmap_bias if name == "heatmap" else 0.0
        index = [k * self.max_out + j for k, (_, n) in enumerate(outputs) for j in range(n)]
        self.register_buffer("keep", torch.tensor(index, dtype=torch.long), persistent=False)

    @property
    def padding_parameters(self) -> int:
        """Weights of the final conv's unused (padding) output channels: not part of the model proper."""
        unused = self.final.out_channels - len(self.keep)
        return unused * (self.final.weight[0].numel() + 1)

    def forward(self, x: torch.Tensor) -> list[torch.Tensor]:
        """One tensor per output, in `outputs` order."""
        # Channels-last whatever the caller uses: measured here (2-core Xeon, torch 2.13), the grouped
        # final conv on contiguous fp32 maps is ~4x slower than on channels-last, never faster.
        x = x.contiguous(memory_format=torch.channels_last)
        if self.training or torch.is_grad_enabled():
            y = self.final(self.hidden(x))
            if len(self.keep) != y.shape[1]:  # one gather: its backward is one scatter, not one per head
                y = y.index_select(1, self.keep)
            return list(torch.split(y, [n for _, n in self.outputs], dim=1))
        # Inference: each head's channels as a view of the final conv's output, no copy (the gather of
        # the used channels cost ~20 ms per nuscenes frame here).
        y = self.final(_eval_in_place(self.hidden, x))
        return [y.narrow(1, k * self.max_out, n) for k, (_, n) in enumerate(self.outputs)]


def _eval_in_place(layers: nn.Sequential, x: torch.Tensor) -> torch.Tensor:
    """`layers(x)` without autograd, each BatchNorm (eval: running statistics) written over its input.

    Every BN here reads the fresh output of the conv before it, so overwriting it is safe, and the
    kernel is the one `F.batch_norm` runs (the result is bitwise the same; tests/test_head_speed_paths.py).
    What it saves is the allocation of the largest map of the detector: the hidden heads' (B, 36 x C_h,
    H, W), 151 MB per frame in fp32 at `nuscenes`, above glibc's 32 MiB mmap threshold, so each new one
    is page-faulted in: measured here (1 thread, fp32, together with the views below) the nuscenes head's
    forward went from 1974 to 1483 ms, lite's from 64 to 50 ms.
    """
    empty = x.new_empty(0, dtype=torch.float32)
    for layer in layers:
        if isinstance(layer, nn.BatchNorm2d) and not layer.training and layer.running_mean is not None:
            torch.ops.aten.native_batch_norm.out(x, layer.weight, layer.bias, layer.running_mean, layer.running_var,
                                                 False, 0.0, layer.eps, out=x, save_mean=empty, save_invstd=empty)
        else:
            x = layer(x)
    return x


# --- deformable convolution (CenterPoint's DCN heads) ---------------------------------------------
# Why not torchvision.ops.deform_conv2d: measured here (2-core x86_64, torch 2.13.0+cpu), torchvision
# 0.28.0, the release paired with torch 2.13.0, installs beside the project's CPU torch (`pip install
# --no-deps torchvision==0.28.0`; the only build on these machines' index is PyPI's) but does not
# import: "RuntimeError: operator torchvision::nms does not exist" (its compiled operators do not load
# against this torch build), so `torchvision.ops` is unusable. The convolution below is plain torch:
# bilinear sampling with `F.grid_sample` at the displaced kernel taps (im2col), then one matmul. It is
# autograd-correct (offsets included), runs on CUDA unchanged, and is tested against `F.conv2d` and
# hand-computed shifted samples (tests/test_model_parts.py).


def deform_conv2d(x: torch.Tensor, offset: torch.Tensor, weight: torch.Tensor, bias: torch.Tensor | None = None,
                  stride: int = 1, padding: int = 0, dilation: int = 1,
                  mask: torch.Tensor | None = None) -> torch.Tensor:
    """Deformable 2D convolution (DCN v1; modulated DCN v2 with `mask`), torchvision / mmcv semantics.

    x (B, C, H, W); weight (O, C / groups, kh, kw), the conv groups read from its shape; offset
    (B, 2 * dg * kh * kw, Ho, Wo) with dg deformable groups, channel g * 2K + 2k the row (y) and
    + 1 the column (x) displacement of tap k = i * kw + j of group g, in input cells; mask
    (B, dg * kh * kw, Ho, Wo) multiplies each sample. A tap of output (oy, ox) samples the input
    bilinearly at (oy * stride - padding + i * dilation + dy, ox * stride - padding + j * dilation + dx);
    outside the input it reads zeros (corners outside count 0), as mmcv's and torchvision's kernels do.
    Sampling runs in fp32 (a bf16 coordinate is off by up to a third of a cell on a 180-cell map);
    the matmul follows autocast.
    """
    b, c, h, w = x.shape
    o, cg, kh, kw = weight.shape
    if c % cg or o % (c // cg):
        raise ValueError(f"weight {tuple(weight.shape)} does not fit {c} input channels")
    groups, k = c // cg, kh * kw
    ho = (h + 2 * padding - dilation * (kh - 1) - 1) // stride + 1
    wo = (w + 2 * padding - dilation * (kw - 1) - 1) // stride + 1
    if offset.shape[0] != b or offset.shape[1] % (2 * k) or tuple(offset.shape[2:]) != (ho, wo):
        raise ValueError(f"offset must be (B, 2 * deform_groups * {k}, {ho}, {wo}), got {tuple(offset.shape)}")
    dg = offset.shape[1] // (2 * k)
    if c % dg:
        raise ValueError(f"{dg} deformable groups do not divide {c} input channels")
    dev = x.device
    sdt = torch.promote_types(x.dtype, torch.float32)  # bf16 / fp16 sample in fp32, fp64 stays fp64
    autocast = dev.type in ("cpu", "cuda") and torch.is_autocast_enabled(dev.type)
    with torch.autocast(dev.type, enabled=False) if autocast else contextlib.nullcontext():
        tap_y = (torch.arange(kh, device=dev) * dilation).repeat_interleave(kw).to(sdt)  # (K,)
        tap_x = (torch.arange(kw, device=dev) * dilation).repeat(kh).to(sdt)
        base_y = (torch.arange(ho, device=dev) * stride - padding).to(sdt)
        base_x = (torch.arange(wo, device=dev) * stride - padding).to(sdt)
        off = offset.to(sdt).reshape(b, dg, k, 2, ho, wo)
        py = base_y[:, None] + tap_y[:, None, None] + off[:, :, :, 0]  # (B, dg, K, Ho, Wo)
        px = base_x[None, :] + tap_x[:, None, None] + off[:, :, :, 1]
        # grid_sample's align_corners=False coordinates: input cell centre i sits at (2i + 1) / size - 1.
        grid = torch.stack([(2 * px + 1) / w - 1, (2 * py + 1) / h - 1], dim=-1).reshape(b * dg, k * ho, wo, 2)
        cols = F.grid_sample(x.to(sdt).reshape(b * dg, c // dg, h, w), grid, mode="bilinear",
                             padding_mode="zeros", align_corners=False)  # (B dg, C / dg, K Ho, Wo)
        cols = cols.reshape(b, dg, c // dg, k, ho * wo)
        if mask is not None:
            cols = cols * mask.to(sdt).reshape(b, dg, 1, k, ho * wo)
    cols = cols.reshape(b, groups, cg * k, ho * wo)  # rows in weight order: input channel, then tap
    wmat = weight.reshape(groups, o // groups, cg * k)
    if not autocast:
        cols = cols.to(torch.promote_types(wmat.dtype, x.dtype))
        wmat = wmat.to(cols.dtype)
    out = torch.matmul(wmat, cols).reshape(b, o, ho, wo)
    if bias is not None:
        out = out + bias.reshape(1, -1, 1, 1)
    return out


class DeformConv2d(nn.Module):
    """mmcv's `DCN` (`DeformConv2dPack`, DCN v1): a conv whose taps are displaced, per output cell, by
    offsets a plain conv (`conv_offset`, with bias) predicts from the same input; no bias of its own.
    The offsets start at zero (mmcv's `init_offset`), so an untrained layer is a plain grouped conv."""

    def __init__(self, in_channels: int, out_channels: int, kernel_size: int = 3, padding: int = 1,
                 groups: int = 1, deform_groups: int = 1):
        super().__init__()
        if in_channels % groups or out_channels % groups:
            raise ValueError(f"groups {groups} must divide in {in_channels} and out {out_channels} channels")
        self.padding = padding
        self.weight = nn.Parameter(torch.empty(out_channels, in_channels // groups, kernel_size, kernel_size))
        nn.init.kaiming_uniform_(self.weight, nonlinearity="relu")
        self.conv_offset = nn.Conv2d(in_channels, deform_groups * 2 * kernel_size * kernel_size, kernel_size,
                                     padding=padding, bias=True)
        nn.init.zeros_(self.conv_offset.weight)
        nn.init.zeros_(self.conv_offset.bias)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return deform_conv2d(x, self.conv_offset(x), self.weight, padding=self.padding)


class DCNHeadInput(nn.Module):
    """The first layer of every head in CenterPoint's `DCNSeparateHead` setting, for all tasks at once.

    Per task t: c_t = DCN_cls,t(x) and r_t = DCN_reg,t(x) (3x3, `dcn_groups` conv groups, no BN or
    activation after them, as mmdet3d's `feature_adapt_cls` / `feature_adapt_reg`); the heatmap
    head's first 3x3 conv reads c_t, each of its R regression heads' first conv reads r_t. The
    heatmap first convs are one grouped conv over the c_t, the regression ones one over the r_t (a
    group per task, giving its R x C_h channels): two kernel calls, no copy of r_t per head. Out:
    (B, G x C_h) with the heads ordered all heatmaps (task order), then task 0's regression heads,
    task 1's, ...; `CenterHead` orders its `GroupedSeparateHeads` outputs so.
    """

    def __init__(self, in_channels: int, tasks: int, regression_heads: int, head_channels: int, dcn_groups: int):
        super().__init__()
        if in_channels % dcn_groups:
            raise ValueError(f"dcn_groups {dcn_groups} must divide the head's shared channels {in_channels}")
        self.adapt_cls = nn.ModuleList(DeformConv2d(in_channels, in_channels, 3, 1, dcn_groups) for _ in range(tasks))
        self.adapt_reg = nn.ModuleList(DeformConv2d(in_channels, in_channels, 3, 1, dcn_groups) for _ in range(tasks))
        hc, r = head_channels, regression_heads
        self.cls_conv = nn.Conv2d(tasks * in_channels, tasks * hc, 3, padding=1, bias=False, groups=tasks)
        self.reg_conv = nn.Conv2d(tasks * in_channels, tasks * r * hc, 3, padding=1, bias=False, groups=tasks)
        # As GroupedSeparateHeads: Kaiming (fan_out, one head's) for the regression heads, torch's default
        # for the heatmap heads (their grouped-conv default equals a separate conv's: same fan_in).
        for j in range(tasks * r):
            nn.init.kaiming_normal_(self.reg_conv.weight.data[j * hc:(j + 1) * hc], mode="fan_out", nonlinearity="relu")

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        # The adapted maps take x's memory format: grouped convs on channels-last run several times faster
        # on CPU (GroupedSeparateHeads.forward), and the head's later layers then stay channels-last.
        fmt = torch.channels_last if x.is_contiguous(memory_format=torch.channels_last) else torch.contiguous_format
        cls = torch.cat([dcn(x) for dcn in self.adapt_cls], dim=1).contiguous(memory_format=fmt)
        reg = torch.cat([dcn(x) for dcn in self.adapt_reg], dim=1).contiguous(memory_format=fmt)
        return torch.cat([self.cls_conv(cls), self.reg_conv(reg)], dim=1)


class CenterHead(nn.Module):
    def __init__(self, in_channels: int, config: HeadConfig, grid: BevGrid):
        super().__init__()
        self.config = config
        self.grid = grid
        unknown = [c for t in config.tasks for c in t if c not in CLASSES]
        if unknown:
            raise ValueError(f"CenterHead tasks name unknown classes {unknown}; classes are {CLASSES}")
        if len(config.code_weights) != CODE_SIZE:
            raise ValueError(f"code_weights needs {CODE_SIZE} values ({HEAD_OUTPUTS}), got {len(config.code_weights)}")
        if len(config.nms_min_radius) != len(config.tasks):
            raise ValueError(f"nms_min_radius needs one value per task ({len(config.tasks)}), got {len(config.nms_min_radius)}")
        self.task_labels = [torch.tensor([CLASSES.index(c) for c in t], dtype=torch.long) for t in config.tasks]
        # The heatmap channels of all tasks side by side: channel -> class label and task, class -> channel
        # (-1: no task predicts it). Built from Python lists: checkpoints build models on the meta device.
        labels = [CLASSES.index(c) for t in config.tasks for c in t]
        self.num_classes = len(labels)
        self.register_buffer("class_labels", torch.tensor(labels, dtype=torch.long), persistent=False)
        self.register_buffer("channel_task", torch.tensor([t for t, task in enumerate(config.tasks) for _ in task],
                                                          dtype=torch.long), persistent=False)
        self.register_buffer("label_channel", torch.tensor([labels.index(c) if c in labels else -1 for c in range(len(CLASSES))],
                                                           dtype=torch.long), persistent=False)
        self.shared = nn.Sequential(
            nn.Conv2d(in_channels, config.share_channels, 3, padding=1, bias=False),
            nn.BatchNorm2d(config.share_channels),
            nn.ReLU(inplace=True),
        )
        self.head_outputs = [(t, name, n) for t, task in enumerate(config.tasks)
                             for name, n in {"heatmap": len(task), **HEAD_OUTPUTS}.items()]
        first = None
        if config.dcn_heads:
            # DCNHeadInput's order: every task's heatmap head, then each task's regression heads.
            self.head_outputs = sorted(self.head_outputs, key=lambda h: h[1] != "heatmap")  # stable
            first = DCNHeadInput(config.share_channels, len(config.tasks), len(HEAD_OUTPUTS), config.head_channels,
                                 config.dcn_groups)
        self.heads = GroupedSeparateHeads(config.share_channels, [(name, n) for _, name, n in self.head_outputs],
                                          config.head_channels, config.head_convs, config.heatmap_init_bias, first)
        self.register_buffer("code_weights", torch.tensor(config.code_weights, dtype=torch.float32), persistent=False)
        # A module of its own, not more groups of `heads`: every other tensor keeps the shape it has without
        # the classifier, so `train --init-from` a model without one copies the whole head and adds only this.
        self.direction_heads = (GroupedSeparateHeads(config.share_channels, [("dir", DIR_BINS)] * len(config.tasks),
                                                     config.head_channels, config.head_convs, config.heatmap_init_bias)
                                if config.direction_classifier else None)

    def forward(self, x: torch.Tensor) -> list[dict[str, torch.Tensor]]:
        outs: list[dict[str, torch.Tensor]] = [{} for _ in self.config.tasks]
        shared = self.shared(x)
        for (t, name, _), y in zip(self.head_outputs, self.heads(shared)):
            outs[t][name] = y
        if self.direction_heads is not None:
            for t, y in enumerate(self.direction_heads(shared)):
                outs[t]["dir"] = y
        return outs

    def resolve_direction_maps(self, preds: list[dict[str, torch.Tensor]]) -> list[dict[str, torch.Tensor]]:
        """Head maps whose `rot` is the unit (sin, cos) of the yaw the classifier resolved, without `dir`: maps
        that mirror and average as a model without the classifier's do (double-flip TTA). Unchanged without one."""
        if self.direction_heads is None:
            return preds
        out = []
        for p in preds:
            yaw = resolve_yaw(p["rot"][:, 0].float(), p["rot"][:, 1].float(), p["dir"].float().movedim(1, -1))
            out.append({**{k: v for k, v in p.items() if k != "dir"}, "rot": torch.stack([yaw.sin(), yaw.cos()], 1)})
        return out

    # --- training -------------------------------------------------------------------------------
    # Targets and losses run for all tasks and frames at once: the per-(task, frame) loops cost ~40 small
    # ops each (6 tasks x 4 frames), and small ops are what 2 threads on a shared 2-core machine pay for
    # most (an OpenMP region waits for the descheduled thread; benchmarks/bench_train.py).

    @torch.no_grad()
    def stacked_targets(self, gt: Sequence[GtBoxes], height: int, width: int, device: torch.device) -> HeadTargets:
        """Every task's targets in one set of tensors (`HeadTargets`); `targets` slices them per task."""
        cfg, g = self.config, self.grid
        nt, nc, m = len(self.task_labels), self.num_classes, cfg.max_objs
        bsz = len(gt)
        heat = torch.zeros((bsz, nc, height, width), device=device)
        box = torch.zeros((bsz, nt, m, CODE_SIZE), device=device)
        index = torch.zeros((bsz, nt, m), dtype=torch.long, device=device)
        weight = torch.zeros((bsz, nt, m, CODE_SIZE), device=device)
        if bsz and sum(len(f.labels) for f in gt):
            boxes = torch.cat([f.boxes.to(device) for f in gt])
            labels = torch.cat([f.labels.to(device) for f in gt])
            frame = torch.cat([torch.full((len(f.labels),), b, dtype=torch.long, device=device) for b, f in enumerate(gt)])
            channel = self.label_channel.to(device)[labels]  # -1: a class no task predicts
            task = self.channel_task.to(device)[channel.clamp(min=0)]
            cx = (boxes[:, GT_X] - g.x0) / g.cell_x
            cy = (boxes[:, GT_Y] - g.y0) / g.cell_y
            ix, iy = cx.floor().long(), cy.floor().long()
            ok = (channel >= 0) & (ix >= 0) & (ix < width) & (iy >= 0) & (iy < height)
            ok &= (boxes[:, GT_L] > 0) & (boxes[:, GT_W] > 0)
            # Rank of each box among its (frame, task)'s eligible boxes in input order: the first max_objs
            # get targets, as the per-task loop's `[: max_objs]` kept them.
            key = torch.where(ok, frame * nt + task, bsz * nt)
            rank = (F.one_hot(key, bsz * nt + 1).cumsum(0) - 1).gather(1, key[:, None])[:, 0]
            ok &= rank < m
            boxes, channel, task, frame, cx, cy, ix, iy, rank = (
                v[ok] for v in (boxes, channel, task, frame, cx, cy, ix, iy, rank))
            radius = gaussian_radius(boxes[:, GT_L] / g.cell_y, boxes[:, GT_W] / g.cell_x, cfg.gaussian_overlap)
            radius = radius.floor().long().clamp(min=cfg.min_radius)
            draw_gaussians(heat.view(bsz * nc, height, width), frame * nc + channel, ix, iy, radius)
            vel = boxes[:, [GT_VX, GT_VY]]
            code = torch.cat([
                torch.stack([cx - ix, cy - iy], 1), boxes[:, [GT_Z]], boxes[:, [GT_L, GT_W, GT_H]].log(),
                torch.stack([boxes[:, GT_YAW].sin(), boxes[:, GT_YAW].cos()], 1), torch.nan_to_num(vel, nan=0.0),
            ], 1)
            box[frame, task, rank] = code
            index[frame, task, rank] = iy * width + ix
            w = self.code_weights.to(device).expand(len(boxes), -1).clone()
            # An unknown velocity (NaN: a track's only annotation) is a target of 0 at the normal weight, as
            # the official loader trains it (docs/design.md §1 "Recipes").
            weight[frame, task, rank] = w
        num_objects = (weight[..., 0] > 0).sum((0, 2)).float()
        pos = heat.eq(1)
        per_channel = pos.sum((0, 2, 3))
        num_pos = per_channel.new_zeros(nt).index_add_(0, self.channel_task.to(device), per_channel)
        return HeadTargets(heat, box, index, weight, num_objects, num_pos)

    def targets(self, gt: Sequence[GtBoxes], height: int, width: int, device: torch.device) -> list[TaskTargets]:
        tg = self.stacked_targets(gt, height, width, device)
        out, c0 = [], 0
        for t, labels in enumerate(self.task_labels):
            c1 = c0 + len(labels)
            out.append(TaskTargets(tg.heatmap[:, c0:c1].contiguous(), tg.box[:, t].contiguous(), tg.index[:, t].contiguous(),
                                   tg.weight[:, t].contiguous(), tg.num_objects[t]))
            c0 = c1
        return out

    def loss(self, preds: list[dict[str, torch.Tensor]], gt: Sequence[GtBoxes]) -> dict[str, torch.Tensor]:
        """Per task: Gaussian focal heatmap loss / max(#peaks, 1) and weighted L1 / #objects; plus `total`."""
        bsz, _, h, w = preds[0]["heatmap"].shape
        nt = len(preds)
        tg = self.stacked_targets(gt, h, w, preds[0]["heatmap"].device)
        task_of = self.channel_task.to(tg.heatmap.device)
        # Gaussian focal loss (gaussian_focal_loss) on all tasks' heatmaps at once, in two parts: the
        # negative term over the full maps, the positive term only at the peaks (target == 1), the one
        # place its factor is non-zero. The +1e-12 inside the logs is dropped: after the 1e-4 clamp it is
        # below half an fp32 ulp of any value it is added to, so the sums are the same.
        heat = torch.cat([p["heatmap"] for p in preds], 1).float().sigmoid().clamp(SIGMOID_CLAMP, 1 - SIGMOID_CLAMP)
        with torch.no_grad():
            neg_w = (1 - tg.heatmap).pow(FOCAL_GAMMA)
            pos_at = tg.heatmap.eq(1).flatten().nonzero()[:, 0]
        per_channel = (-(1 - heat).log() * (heat * heat * neg_w)).sum((0, 2, 3))
        hp = heat.flatten()[pos_at]
        pos_ch = pos_at // (h * w) % heat.shape[1]
        per_channel = per_channel.index_add(0, pos_ch, -hp.log() * (1 - hp).pow(FOCAL_ALPHA))
        l_heat = per_channel.new_zeros(nt).index_add(0, task_of, per_channel)
        l_heat = l_heat / global_normalizer(tg.num_pos, floor=1.0)
        # Regression: one gather of every task's 10-value code at its objects' cells.
        code = torch.cat([p[k] for p in preds for k in HEAD_OUTPUTS], 1).float()  # (B, T*10, H, W)
        code = code.permute(0, 2, 3, 1).reshape(bsz, h * w, nt, CODE_SIZE)
        b_idx = torch.arange(bsz, device=code.device)[:, None, None]
        t_idx = torch.arange(nt, device=code.device)[None, :, None]
        pred_box = code[b_idx, tg.index, t_idx]  # (B, T, M, 10)
        l_box = ((pred_box - tg.box).abs() * tg.weight).sum((0, 2, 3))
        l_box = l_box / global_normalizer(tg.num_objects, eps=1e-4) * self.config.bbox_loss_weight
        losses: dict[str, torch.Tensor] = {}
        for t in range(nt):
            losses[f"task{t}.heatmap"] = l_heat[t]
            losses[f"task{t}.bbox"] = l_box[t]
        losses["total"] = l_heat.sum() + l_box.sum()
        if self.direction_heads is not None:
            # Cross-entropy of the half turn at the objects' cells, normalised as the box loss is.
            logits = torch.cat([p["dir"] for p in preds], 1).float().permute(0, 2, 3, 1).reshape(bsz, h * w, nt, DIR_BINS)
            target = direction_bin(torch.atan2(tg.box[..., CODE_SIN], tg.box[..., CODE_SIN + 1]))
            ce = F.cross_entropy(logits[b_idx, tg.index, t_idx].reshape(-1, DIR_BINS), target.reshape(-1),
                                 reduction="none").reshape(target.shape)
            l_dir = (ce * (tg.weight[..., 0] > 0)).sum((0, 2))
            l_dir = l_dir / global_normalizer(tg.num_objects, eps=1e-4) * self.config.direction_weight
            for t in range(nt):
                losses[f"task{t}.direction"] = l_dir[t]
            losses["total"] = losses["total"] + l_dir.sum()
        return losses

    # --- inference ------------------------------------------------------------------------------

    @torch.no_grad()
    def decode(self, preds: list[dict[str, torch.Tensor]]) -> list[DecodedBoxes]:
        """Top K per task and frame, score and range filter, circle NMS; one frame's boxes in task order,
        each task's best first. The per-task sigmoid, top-K and sort calls are kept on the same tensors as
        one call per (task, frame) used (their tie order is part of the result); the regression gather, box
        arithmetic, filters and the NMS run once for all tasks and frames."""
        cfg, g = self.config, self.grid
        batch, _, h, w = preds[0]["heatmap"].shape
        nt = len(preds)
        scores_t, cls_t, pix_t = [], [], []
        for p in preds:
            # Contiguous first: fp32 sigmoid of a strided view (the inference head's outputs are views) runs
            # another loop whose results differ in the last bit, and the scores' ties decide the NMS.
            heat = p["heatmap"].float().contiguous().sigmoid()
            k = min(cfg.top_k, heat.shape[1] * h * w)
            scores, flat = heat.flatten(1).topk(k, dim=1)  # (B, K)
            scores_t.append(scores)
            cls_t.append(flat // (h * w))
            pix_t.append(flat % (h * w))
        k = max(s.shape[1] for s in scores_t)  # a task with fewer cells than top_k has fewer candidates
        valid = torch.stack([(torch.arange(k, device=s.device) < s.shape[1]).expand(batch, k) for s in scores_t], 1)
        scores, cls, pix = (torch.stack([_pad_last(v, k) for v in vs], 1) for vs in (scores_t, cls_t, pix_t))  # (B, T, K)
        row, col = pix // w, pix % w
        ys, xs = row.float(), col.float()
        # The 10 regression values at the candidates only, read from each map where it lies (in inference
        # the maps are views of the head's output; concatenating them first cost ~6 ms of a lite decode).
        frame = torch.arange(batch, device=pix.device)[:, None]
        code = torch.stack([torch.cat([p[name][frame, :, row[:, t], col[:, t]] for name in HEAD_OUTPUTS], -1)
                            for t, p in enumerate(preds)], 1).float()  # (B, T, K, 10)
        reg, height, dim, rot, vel = torch.split(code, list(HEAD_OUTPUTS.values()), dim=3)
        x = g.x0 + (xs + reg[..., 0]) * g.cell_x
        y = g.y0 + (ys + reg[..., 1]) * g.cell_y
        if "dir" in preds[0]:
            logits = torch.stack([p["dir"][frame, :, row[:, t], col[:, t]] for t, p in enumerate(preds)], 1).float()
            yaw = resolve_yaw(rot[..., 0], rot[..., 1], logits)
        else:
            yaw = torch.atan2(rot[..., 0], rot[..., 1])
        boxes = torch.cat([x[..., None], y[..., None], height, dim.exp(), yaw[..., None], vel], dim=-1)
        offsets = torch.tensor([0] + [len(t) for t in self.task_labels], device=cls.device).cumsum(0)[:-1]
        labels = self.class_labels.to(cls.device)[offsets[None, :, None] + cls]
        lo = torch.tensor(cfg.post_center_range[:3], device=boxes.device)
        hi = torch.tensor(cfg.post_center_range[3:], device=boxes.device)
        centre = boxes[..., :3]
        keep = valid & (scores > cfg.score_threshold) & (centre >= lo).all(-1) & (centre <= hi).all(-1)
        # Circle NMS per (frame, task): candidates sorted by score with the same argsort call on the same
        # filtered scores as one circle_nms call per (frame, task), then one greedy pass for all.
        order = []
        for b in range(batch):
            for t in range(nt):
                cand = keep[b, t].nonzero()[:, 0]
                order.append(cand[scores[b, t][cand].argsort(descending=True)])
        kept = greedy_circle_nms([boxes[i // nt, i % nt, o, :2] for i, o in enumerate(order)],
                                 [cfg.nms_min_radius[i % nt] for i in range(len(order))], cfg.post_max_size)
        flat_boxes, flat_scores, flat_labels = boxes.reshape(batch, nt * k, -1), scores.reshape(batch, -1), labels.reshape(batch, -1)
        out = []
        for b in range(batch):
            rows = range(b * nt, (b + 1) * nt)
            sel = torch.cat([(i % nt) * k + order[i][torch.from_numpy(kept[i]).to(cls.device)] for i in rows])
            out.append(DecodedBoxes(flat_boxes[b, sel], flat_scores[b, sel], flat_labels[b, sel]))
        return out


def _pad_last(v: torch.Tensor, k: int) -> torch.Tensor:
    return v if v.shape[-1] == k else torch.cat([v, v.new_zeros((*v.shape[:-1], k - v.shape[-1]))], -1)


def head_grid(point_range: Sequence[float], voxel_size: Sequence[float], out_size_factor: int) -> BevGrid:
    return BevGrid(float(point_range[0]), float(point_range[1]),
                   float(voxel_size[0]) * out_size_factor, float(voxel_size[1]) * out_size_factor)


__all__ = [
    "CODE_SIZE",
    "HEAD_OUTPUTS",
    "BevGrid",
    "CenterHead",
    "DCNHeadInput",
    "DecodedBoxes",
    "DeformConv2d",
    "GroupedSeparateHeads",
    "HeadTargets",
    "TaskTargets",
    "circle_nms",
    "deform_conv2d",
    "direction_bin",
    "draw_gaussians",
    "gaussian_focal_loss",
    "gaussian_radius",
    "greedy_circle_nms",
    "head_grid",
    "resolve_yaw",
]
