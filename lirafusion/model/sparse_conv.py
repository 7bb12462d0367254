"""Sparse 3D convolution in plain PyTorch: submanifold and strided convs, BN, ReLU, residual block.

Why not spconv: on these CPUs spconv 2.3.8 gives wrong outputs and gradients with more than one
thread and its backward asserts CUDA (docs/design.md §3). Everything here is ordinary torch ops, so it
is autograd-correct, runs unchanged on CUDA tensors, and is checked against dense nn.Conv3d.

A *rulebook* says, for a given set of active sites and a kernel geometry, which input row every
(output site, kernel offset) reads, and which output row every (input row, kernel offset) feeds.
It is built once per coordinate set by linear voxel keys: sort the keys, and find each neighbour
key with `torch.searchsorted` (SubM) or `torch.unique` over all reachable outputs (strided).

Two ways to run a conv over a rulebook (`ConvStrategy`; benchmarks/bench_sparse_encoder.py):
- GATHER_GEMM (default): gather every output site's K neighbour rows (a zero row where the
  neighbour is inactive) into an (M, K*C_in) block and do one GEMM with the (K*C_in, C_out)
  weight, in row chunks so the block stays small. The input gradient is the same operation on
  the transposed table and the weight gradient re-gathers chunk by chunk, so nothing large is
  kept for backward and there is no scatter-add anywhere.
- PER_OFFSET: for each of the K offsets gather the rows that hit, multiply by that offset's
  weight and `index_add_` into the output (backward likewise). Only the real pairs cost flops
  (8 of 27 offsets hit at the full LiDAR resolution, ~16 deeper down), but it takes K small
  GEMMs plus scatter-adds.
Measured on the 2-core machines (120k-voxel frame): on an idle machine GATHER_GEMM is faster at
16-64 channels and in the encoder's forward (1.49 s vs 1.81 s), PER_OFFSET at 128 channels, and
the two tie for forward+backward (4.46 s vs 4.42 s); on a busy machine every op waits for the
other thread to be scheduled, and PER_OFFSET's ~100 ops per conv make it 4-8x slower.
"""

from __future__ import annotations

import enum
import math
from dataclasses import dataclass, field

import torch
import torch.nn.functional as F
from torch import nn
from torch.autograd.function import once_differentiable

from lirafusion import native

Triple = tuple[int, int, int]

# BatchNorm settings of mmdet3d's SparseEncoder: norm_cfg=dict(type='BN1d', eps=1e-3, momentum=0.01)
# (mmdet3d/models/middle_encoders/sparse_encoder.py; the LiRaFusion config keeps the default).
BN_EPS = 1e-3
BN_MOMENTUM = 0.01

# Size of the gathered (rows, K*C_in) block per GEMM chunk in GATHER_GEMM (bench --chunk-sweep,
# SubM forward+backward, 120k sites at 16 channels): idle machine 0.5 MiB 173 ms, 8 MiB 120 ms,
# 24 MiB 152 ms; busy machine 8 MiB 1296 ms, 24 MiB 524 ms, because every op there waits for the
# other thread to be scheduled, so fewer chunks win. 24 MiB takes the small idle-machine loss for
# the large busy-machine gain, and stays under glibc's 32 MiB mmap ceiling, so malloc recycles
# the buffer instead of page-faulting a fresh one on every call.
GATHER_CHUNK_BYTES = 24 * 2**20


class ConvStrategy(enum.Enum):
    """How a sparse conv turns a rulebook into output features (module docstring)."""

    GATHER_GEMM = "gather_gemm"
    PER_OFFSET = "per_offset"
    NATIVE = "native"  # lirafusion/native/sparse_ops.cpp, CPU only


def native_usable(t: torch.Tensor) -> bool:
    """The native ops run here: a CPU tensor and a built library (lirafusion.native)."""
    return t.device.type == "cpu" and native.available()


def default_strategy(features: torch.Tensor) -> ConvStrategy:
    """NATIVE on CPU when built (docs/design.md §5), else the pure-torch GATHER_GEMM (also the GPU path)."""
    return ConvStrategy.NATIVE if native_usable(features) else ConvStrategy.GATHER_GEMM


def _triple(value: int | tuple[int, ...], name: str) -> Triple:
    if isinstance(value, int):
        return (value, value, value)
    value = tuple(int(v) for v in value)
    if len(value) != 3:
        raise ValueError(f"{name} must be an int or a (z, y, x) 3-tuple, got {value}")
    return value  # type: ignore[return-value]


# --------------------------------------------------------------------------------------------
# Rulebooks


@dataclass(eq=False)
class Rulebook:
    """Neighbour tables of one conv geometry over one coordinate set.

    gather[m, k]: the input row that output row m reads at kernel offset k, or n_in if inactive.
    scatter[n, k]: the output row that input row n feeds at kernel offset k, or n_out if none.
    Offsets k enumerate (kz, ky, kx) row-major, the order of nn.Conv3d's weight[:, :, kz, ky, kx].
    Tables are int64 from the torch builders, int32 from the native ones; every kernel takes both.
    A SubM rulebook's scatter is its gather read backwards, made only when a torch kernel asks.
    """

    kind: str  # "subm" or "strided": a cache entry must not be reused across kinds
    kernel_size: Triple
    stride: Triple
    padding: Triple
    out_coords: torch.Tensor  # (M, 4) int64 batch, z, y, x
    out_shape: Triple
    gather: torch.Tensor  # (M, K) int64 or int32
    _scatter: torch.Tensor | None  # (N, K); None for SubM (see `scatter`)
    # SubM's centre offset maps every site to itself: PER_OFFSET and NATIVE use a plain GEMM for it.
    identity_offset: int | None = None
    _pairs: list[tuple[torch.Tensor, torch.Tensor]] | None = field(default=None, repr=False)
    _gather_i32: torch.Tensor | None = field(default=None, repr=False)
    _scatter_i32: torch.Tensor | None = field(default=None, repr=False)

    @property
    def scatter(self) -> torch.Tensor:
        if self._scatter is None:
            self._scatter = self.gather.flip(1)  # SubM: j feeds i at k exactly when i reads j at K-1-k
        return self._scatter

    def native_tables(self) -> tuple[torch.Tensor, torch.Tensor | None]:
        """int32 gather and (strided only) scatter tables for the native kernels, converted once."""
        if self._gather_i32 is None:
            self._gather_i32 = self.gather.to(torch.int32).contiguous()
            if self.kind != "subm":
                self._scatter_i32 = self.scatter.to(torch.int32).contiguous()
        return self._gather_i32, self._scatter_i32

    @property
    def n_in(self) -> int:
        return self.gather.shape[0] if self.kind == "subm" else self.scatter.shape[0]

    @property
    def n_out(self) -> int:
        return self.gather.shape[0]

    @property
    def kernel_volume(self) -> int:
        return self.gather.shape[1]

    def pairs(self) -> list[tuple[torch.Tensor, torch.Tensor]]:
        """Per offset k: (input rows, output rows) of the active pairs (built once, cached)."""
        if self._pairs is None:
            pairs = []
            for k in range(self.kernel_volume):
                out_rows = torch.nonzero(self.gather[:, k] < self.n_in).squeeze(1)
                pairs.append((self.gather[out_rows, k], out_rows))
            self._pairs = pairs
        return self._pairs

    def matches(self, kind: str, kernel_size: Triple, stride: Triple, padding: Triple) -> bool:
        return (kind, kernel_size, stride, padding) == (self.kind, self.kernel_size, self.stride, self.padding)


def _linear_keys(batch: torch.Tensor, zyx: torch.Tensor, shape: Triple) -> torch.Tensor:
    """Row-major key of (batch, z, y, x) in a (B, D, H, W) grid; zyx is (..., 3)."""
    d, h, w = shape
    return ((batch * d + zyx[..., 0]) * h + zyx[..., 1]) * w + zyx[..., 2]


def _decode_keys(keys: torch.Tensor, shape: Triple) -> torch.Tensor:
    d, h, w = shape
    x = keys % w
    rest = keys // w
    y = rest % h
    rest = rest // h
    z = rest % d
    b = rest // d
    return torch.stack([b, z, y, x], dim=1)


def _kernel_offsets(kernel_size: Triple, device: torch.device) -> torch.Tensor:
    """(K, 3) z, y, x offset indices in weight order (row-major over kz, ky, kx)."""
    axes = [torch.arange(k, device=device) for k in kernel_size]
    return torch.stack(torch.meshgrid(*axes, indexing="ij"), dim=-1).reshape(-1, 3)


def _check_in_grid(coords: torch.Tensor, spatial_shape: Triple) -> None:
    """Keys are only unique inside the grid: a site outside it would alias another one."""
    if coords.shape[0] == 0:
        return
    low, high = coords.min(0).values.tolist(), coords.max(0).values.tolist()
    if min(low) < 0 or any(h >= s for h, s in zip(high[1:], spatial_shape)):
        raise ValueError(f"sparse coords span {low}..{high} (batch, z, y, x), outside the grid {spatial_shape}")


def _check_unique(sorted_keys: torch.Tensor) -> None:
    if sorted_keys.numel() > 1 and bool((sorted_keys[1:] == sorted_keys[:-1]).any()):
        raise ValueError("sparse voxels have duplicate (batch, z, y, x) coordinates; voxelize merges points per voxel")


def _native_error(e: RuntimeError, coords: torch.Tensor, spatial_shape: Triple) -> Exception:
    """The native builders' coordinate errors as the ValueErrors the torch builders raise."""
    text = str(e)
    if "lirafusion:duplicate" in text:
        return ValueError("sparse voxels have duplicate (batch, z, y, x) coordinates; voxelize merges points per voxel")
    if "lirafusion:outside" in text:
        try:
            _check_in_grid(coords, spatial_shape)
        except ValueError as err:
            return err
    return e


def _use_native(coords: torch.Tensor, native_builder: bool | None) -> bool:
    if native_builder is None:
        return native_usable(coords)
    if native_builder:
        native.require()
    return native_builder


def build_submanifold_rulebook(coords: torch.Tensor, spatial_shape: Triple, kernel_size: Triple,
                               check: bool = True, native_builder: bool | None = None) -> Rulebook:
    """Rulebook of a stride-1 submanifold conv: outputs are exactly the input sites (`check`: see
    build_strided_rulebook; duplicates are found here at no extra cost, the keys are sorted anyway).

    `native_builder`: None builds natively on CPU when the library is built (int32 tables, the same
    entries; tests/test_sparse_native.py), True / False force one builder."""
    if any(k % 2 == 0 for k in kernel_size):
        raise ValueError(f"submanifold conv needs odd kernel sizes, got {kernel_size}")
    padding = tuple(k // 2 for k in kernel_size)
    if _use_native(coords, native_builder):
        try:
            gather = torch.ops.lirafusion.subm_rulebook(coords, list(spatial_shape), list(kernel_size), check)
        except RuntimeError as e:
            raise _native_error(e, coords, spatial_shape) from None
        return Rulebook("subm", kernel_size, (1, 1, 1), padding, coords, spatial_shape, gather, None,
                        identity_offset=math.prod(kernel_size) // 2)
    n = coords.shape[0]
    device = coords.device
    radius = torch.tensor([k // 2 for k in kernel_size], device=device)
    kvol = math.prod(kernel_size)
    centre = kvol // 2
    gather = torch.full((n, kvol), n, dtype=torch.int64, device=device)
    if check:
        _check_in_grid(coords, spatial_shape)
    if n > 0:
        # Keys in a grid padded by the kernel radius: a neighbour is then key + a constant per
        # offset and never wraps into another row, so no bounds test is needed (a neighbour outside
        # the real grid simply is no active site).
        padded = tuple(s + 2 * r for s, r in zip(spatial_shape, padding))
        sorted_keys, order = torch.sort(_linear_keys(coords[:, 0], coords[:, 1:] + radius, padded))
        _check_unique(sorted_keys)
        offsets = _kernel_offsets(kernel_size, device) - radius
        delta = _linear_keys(torch.zeros_like(offsets[:, 0]), offsets, padded)  # (K,), ascending
        # Search only the offsets before the centre: site i sees j at offset k exactly when j sees
        # i at the mirrored offset K-1-k (odd, centred kernel), so the other half is a transpose.
        # Offsets that differ only in x are consecutive keys, so one binary search per (dz, dy) row
        # finds them all: searchsorted(q) counts the keys below q, and the index of key q + j (if
        # present) is that count plus how many of q .. q + j - 1 are present. 5 searches of N keys
        # instead of one of 13 N for a 3x3x3 kernel (a 15k-voxel lite frame: 18.9 -> 11.8 ms, 1 thread,
        # loaded machine; the same table).
        kx = kernel_size[2]
        rows_of, k_of, at_of = [], [], []
        for row in range(centre // kx + 1):
            n_dx = kx if row < centre // kx else centre % kx  # the centre row: only the offsets before it
            first = sorted_keys + delta[row * kx]
            at = torch.searchsorted(sorted_keys, first)
            for j in range(n_dx):
                cand = at.clamp(max=n - 1)
                hit = sorted_keys[cand] == first + j
                rows = torch.nonzero(hit).squeeze(1)
                rows_of.append(rows)
                k_of.append(torch.full_like(rows, row * kx + j))
                at_of.append(cand[rows])
                at = at + hit
        hit_k = torch.cat(k_of)
        site, neighbour = order[torch.cat(rows_of)], order[torch.cat(at_of)]
        gather[site, hit_k] = neighbour
        gather[neighbour, kvol - 1 - hit_k] = site
        gather[:, centre] = torch.arange(n, device=device)
    # The transposed table (which output each input feeds at offset k) is the same table read
    # backwards: Rulebook.scatter makes it when a kernel needs it.
    return Rulebook("subm", kernel_size, (1, 1, 1), padding, coords, spatial_shape, gather, None,
                    identity_offset=centre)


def conv_output_shape(spatial_shape: Triple, kernel_size: Triple, stride: Triple, padding: Triple) -> Triple:
    """nn.Conv3d's output size per axis: floor((size + 2 pad - kernel) / stride) + 1."""
    out = tuple((s + 2 * p - k) // st + 1 for s, k, st, p in zip(spatial_shape, kernel_size, stride, padding))
    if any(o <= 0 for o in out):
        raise ValueError(
            f"conv kernel {kernel_size} stride {stride} padding {padding} leaves no output of grid {spatial_shape}"
        )
    return out  # type: ignore[return-value]


def build_strided_rulebook(
    coords: torch.Tensor, spatial_shape: Triple, kernel_size: Triple, stride: Triple, padding: Triple,
    check: bool = True, native_builder: bool | None = None,
) -> Rulebook:
    """Rulebook of a regular sparse conv: the outputs are every site any active input reaches.

    `check=False` skips validating the coordinates (inside the grid, no duplicates) for coordinates
    known to be valid: those a conv produced, or those a rulebook was already built over.

    Dense conv reads input i = p * stride - padding + k for output p and offset k, so input i feeds
    output p = (i + padding - k) / stride wherever that is a whole number inside the output grid
    (spconv's SparseConv3d semantics; dense output is exactly zero at every other site).
    `native_builder`: as in build_submanifold_rulebook (outputs in the same sorted-key order).
    """
    device = coords.device
    out_shape = conv_output_shape(spatial_shape, kernel_size, stride, padding)
    kvol = math.prod(kernel_size)
    n = coords.shape[0]
    if _use_native(coords, native_builder) and n > 0:
        try:
            out_coords, gather, scatter = torch.ops.lirafusion.strided_rulebook(
                coords, list(spatial_shape), list(kernel_size), list(stride), list(padding), list(out_shape), check)
        except RuntimeError as e:
            raise _native_error(e, coords, spatial_shape) from None
        return Rulebook("strided", kernel_size, stride, padding, out_coords, out_shape, gather, scatter)
    if n == 0:
        return Rulebook("strided", kernel_size, stride, padding, coords.new_zeros((0, 4)), out_shape,
                        coords.new_zeros((0, kvol)), coords.new_zeros((0, kvol)))
    if check:
        _check_in_grid(coords, spatial_shape)
        _check_unique(torch.sort(_linear_keys(coords[:, 0], coords[:, 1:], spatial_shape))[0])
    # Per axis first ((N, k) each): which kernel positions reach an output, and its index there. The
    # validity is combined by broadcasting into (N, kz, ky, kx) booleans; output keys are computed
    # only for the valid pairs (~3.4 of 27 per input at stride 2), not for all N x 27 (the first
    # downsampling of a 15k-voxel lite frame: 13.7 -> 11.7 ms, 1 thread, loaded machine; same table).
    valid = None
    axis_out = []
    for axis in range(3):
        numer = coords[:, 1 + axis, None] + padding[axis] - torch.arange(kernel_size[axis], device=device)  # p * stride
        ok = (numer >= 0) & (numer % stride[axis] == 0) & (numer < out_shape[axis] * stride[axis])
        shape = [n, 1, 1, 1]
        shape[1 + axis] = kernel_size[axis]
        valid = ok.view(shape) if valid is None else valid & ok.view(shape)
        axis_out.append((numer // stride[axis]).reshape(-1))  # (N * k), row-major over (input, position)
    in_rows, k_idx = torch.nonzero(valid.reshape(n, kvol), as_tuple=True)
    kz, ky, kx = kernel_size
    pos = (k_idx // (ky * kx), (k_idx // kx) % ky, k_idx % kx)
    key = coords[in_rows, 0]
    for axis in range(3):
        key = key * out_shape[axis] + axis_out[axis][in_rows * kernel_size[axis] + pos[axis]]
    out_keys, out_rows = torch.unique(key, return_inverse=True)
    m = out_keys.shape[0]
    scatter = torch.full((n, kvol), m, dtype=torch.int64, device=device)
    scatter[in_rows, k_idx] = out_rows
    gather = torch.full((m, kvol), n, dtype=torch.int64, device=device)
    gather[out_rows, k_idx] = in_rows
    return Rulebook("strided", kernel_size, stride, padding, _decode_keys(out_keys, out_shape), out_shape,
                    gather, scatter)


# --------------------------------------------------------------------------------------------
# The sparse tensor


@dataclass(eq=False)
class SparseVoxels:
    """A batch of sparse voxels: one feature row per active (batch, z, y, x) site.

    `indice_cache` holds the rulebooks already built over these coordinates (keyed by indice_key);
    `replace` shares it, because the coordinates are the same, and a strided conv starts a new one.
    """

    features: torch.Tensor  # (N, C) float
    coords: torch.Tensor  # (N, 4) int64: batch, z, y, x
    spatial_shape: Triple  # (D, H, W)
    batch_size: int
    indice_cache: dict[str, Rulebook] = field(default_factory=dict, repr=False)
    # True once the coordinates are known to be unique and inside the grid (a conv made them, or a
    # rulebook builder checked them): later rulebooks skip the check.
    coords_checked: bool = field(default=False, repr=False)

    def __post_init__(self) -> None:
        if self.features.dim() != 2:
            raise ValueError(f"sparse features must be (N, C), got shape {tuple(self.features.shape)}")
        if self.coords.dim() != 2 or self.coords.shape[1] != 4:
            raise ValueError(f"sparse coords must be (N, 4) batch, z, y, x, got shape {tuple(self.coords.shape)}")
        if self.coords.shape[0] != self.features.shape[0]:
            raise ValueError(f"{self.features.shape[0]} feature rows but {self.coords.shape[0]} coordinate rows")
        if self.coords.dtype != torch.int64:
            self.coords = self.coords.long()
        self.spatial_shape = _triple(self.spatial_shape, "spatial_shape")

    def replace(self, features: torch.Tensor) -> SparseVoxels:
        """The same sites (and rulebook cache) with new features."""
        return SparseVoxels(features, self.coords, self.spatial_shape, self.batch_size, self.indice_cache,
                            self.coords_checked)

    def dense(self) -> torch.Tensor:
        """(B, C, D, H, W), zeros at inactive sites."""
        out = self.features.new_zeros((self.batch_size, self.features.shape[1], *self.spatial_shape))
        b, z, y, x = self.coords.unbind(1)
        out[b, :, z, y, x] = self.features  # advanced indices around a slice: rows land as (N, C)
        return out


def to_bev(x: SparseVoxels) -> torch.Tensor:
    """Stack z into channels: (B, C*D, H, W) with BEV channel c*D + d (mmdet3d SparseEncoder's view).

    The map comes out channels-last (its memory is (B, H, W, C, D)), scattered there directly: the 2D
    convs after it run faster on channels-last maps here (docs/design.md §5, "Channels-last maps"), and
    the same values in NCHW would cost a copy first. Values and shape are those of `dense()` viewed."""
    c, (d, h, w) = x.features.shape[1], x.spatial_shape
    out = x.features.new_zeros((x.batch_size, h, w, c, d))
    b, z, y, x_ = x.coords.unbind(1)
    out[b, y, x_, :, z] = x.features  # advanced indices around a slice: rows land as (N, C)
    return out.view(x.batch_size, h, w, c * d).permute(0, 3, 1, 2)


# --------------------------------------------------------------------------------------------
# Conv kernels over a rulebook


def _chunks(rows: int, kvol: int, channels: int, element_size: int):
    step = max(1, GATHER_CHUNK_BYTES // max(1, kvol * channels * element_size))
    for start in range(0, rows, step):
        yield start, min(start + step, rows)


def _gather_buffer(features: torch.Tensor, rows: int, kvol: int) -> tuple[torch.Tensor, torch.Tensor]:
    """features with a zero row appended (what inactive neighbours read), and one reusable gather
    buffer: a fresh large tensor per chunk costs page faults that measured 2-3x the gather itself."""
    channels = features.shape[1]
    padded = torch.cat([features, features.new_zeros((1, channels))])
    step = max(1, GATHER_CHUNK_BYTES // max(1, kvol * channels * features.element_size()))
    return padded, features.new_empty((min(step, rows) * kvol, channels))


def _gather_gemm(features: torch.Tensor, table: torch.Tensor, weight_mat: torch.Tensor) -> torch.Tensor:
    """out[m] = concat_k(features[table[m, k]]) @ weight_mat, with table == len(features) reading zeros."""
    rows, kvol = table.shape
    channels = features.shape[1]
    padded, buffer = _gather_buffer(features, rows, kvol)
    out = features.new_empty((rows, weight_mat.shape[1]))
    for start, stop in _chunks(rows, kvol, channels, features.element_size()):
        cols = torch.index_select(padded, 0, table[start:stop].reshape(-1), out=buffer[: (stop - start) * kvol])
        torch.mm(cols.view(stop - start, kvol * channels), weight_mat, out=out[start:stop])
    return out


class _GatherGemmConv(torch.autograd.Function):
    """Sparse conv as gather + GEMM; backward re-gathers instead of keeping the gathered blocks."""

    @staticmethod
    def forward(ctx, features, weight_mat, gather, scatter):  # type: ignore[override]
        ctx.save_for_backward(features, weight_mat, gather, scatter)
        return _gather_gemm(features, gather, weight_mat)

    @staticmethod
    @once_differentiable
    def backward(ctx, grad_out):  # type: ignore[override]
        features, weight_mat, gather, scatter = ctx.saved_tensors
        kvol = gather.shape[1]
        c_in, c_out = features.shape[1], weight_mat.shape[1]
        grad_out = grad_out.contiguous()
        grad_features = grad_weight = None
        if ctx.needs_input_grad[0]:
            # d features[n] = sum_k grad_out[scatter[n, k]] @ W_k^T: the same kernel on the transposed table.
            weight_t = weight_mat.view(kvol, c_in, c_out).transpose(1, 2).reshape(kvol * c_out, c_in)
            grad_features = _gather_gemm(grad_out, scatter, weight_t)
        if ctx.needs_input_grad[1]:
            grad_weight = torch.zeros_like(weight_mat)
            rows = gather.shape[0]
            padded, buffer = _gather_buffer(features, rows, kvol)
            for start, stop in _chunks(rows, kvol, c_in, features.element_size()):
                cols = torch.index_select(padded, 0, gather[start:stop].reshape(-1), out=buffer[: (stop - start) * kvol])
                grad_weight.addmm_(cols.view(stop - start, kvol * c_in).t(), grad_out[start:stop])
        return grad_features, grad_weight, None, None


class _NativeConv(torch.autograd.Function):
    """Sparse conv through the native kernels (lirafusion/native/sparse_ops.cpp): only active pairs
    are multiplied, chunk by chunk in cache. Weights enter as (K, C_in, C_out) in their own dtype and
    are cast to the compute dtype here, so the weight gradient comes back summed in fp32."""

    @staticmethod
    def forward(ctx, features, weight, rulebook, dtype):  # type: ignore[override]
        x = features.to(dtype).contiguous()
        w = weight.to(dtype).contiguous()
        gather, _ = rulebook.native_tables()
        identity = -1 if rulebook.identity_offset is None else rulebook.identity_offset
        ctx.save_for_backward(x, w)
        ctx.rulebook, ctx.identity = rulebook, identity
        ctx.dtypes = (features.dtype, weight.dtype)
        return torch.ops.lirafusion.sparse_conv(x, w, gather, identity)

    @staticmethod
    @once_differentiable
    def backward(ctx, grad_out):  # type: ignore[override]
        x, w = ctx.saved_tensors
        rulebook, identity = ctx.rulebook, ctx.identity
        gather, scatter = rulebook.native_tables()
        grad_out = grad_out.to(x.dtype).contiguous()
        grad_x = grad_w = None
        if ctx.needs_input_grad[0]:
            if rulebook.kind == "subm":
                # scatter[n, j] = gather[n, K-1-j]: the same table with the offsets' weights mirrored.
                grad_x = torch.ops.lirafusion.sparse_conv(grad_out, w.flip(0).transpose(1, 2).contiguous(), gather, identity)
            else:
                grad_x = torch.ops.lirafusion.sparse_conv(grad_out, w.transpose(1, 2).contiguous(), scatter, -1)
            grad_x = grad_x.to(ctx.dtypes[0])
        if ctx.needs_input_grad[1]:
            grad_w = torch.ops.lirafusion.sparse_conv_weight_grad(x, grad_out, gather, identity).to(ctx.dtypes[1])
        return grad_x, grad_w, None, None


class _PerOffsetConv(torch.autograd.Function):
    """Sparse conv offset by offset: gather the hitting rows, GEMM with W_k, index_add_ into the output.

    Backward runs the same loop the other way (gather grad_out rows, GEMM with W_k^T, index_add_
    into the input gradient) and re-gathers inputs for the weight gradient, so like GATHER_GEMM it
    keeps nothing but its inputs; plain autograd would also keep one zero-filled (N, C_in) gradient
    per offset, and on these machines those fresh allocations cost more than the arithmetic.
    """

    @staticmethod
    def forward(ctx, features, weight_mat, rulebook):  # type: ignore[override]
        ctx.save_for_backward(features, weight_mat)
        ctx.rulebook = rulebook
        kvol, c_in = rulebook.kernel_volume, features.shape[1]
        weights = weight_mat.view(kvol, c_in, weight_mat.shape[1])
        centre = rulebook.identity_offset
        if centre is not None:
            out = features @ weights[centre]
        else:
            out = features.new_zeros((rulebook.n_out, weight_mat.shape[1]))
        for k, (in_rows, out_rows) in enumerate(rulebook.pairs()):
            if k != centre and in_rows.numel() > 0:
                out.index_add_(0, out_rows, features.index_select(0, in_rows) @ weights[k])
        return out

    @staticmethod
    @once_differentiable
    def backward(ctx, grad_out):  # type: ignore[override]
        features, weight_mat = ctx.saved_tensors
        rulebook = ctx.rulebook
        kvol, c_in, c_out = rulebook.kernel_volume, features.shape[1], weight_mat.shape[1]
        weights = weight_mat.view(kvol, c_in, c_out)
        grad_out = grad_out.contiguous()
        need_x, need_w = ctx.needs_input_grad[0], ctx.needs_input_grad[1]
        centre = rulebook.identity_offset
        grad_x = grad_w = None
        if need_x:
            grad_x = grad_out @ weights[centre].t() if centre is not None else features.new_zeros(features.shape)
        if need_w:
            grad_w = torch.zeros_like(weights)
            if centre is not None:
                torch.mm(features.t(), grad_out, out=grad_w[centre])
        for k, (in_rows, out_rows) in enumerate(rulebook.pairs()):
            if k == centre or in_rows.numel() == 0:
                continue
            g = grad_out.index_select(0, out_rows)
            if need_x:
                grad_x.index_add_(0, in_rows, g @ weights[k].t())
            if need_w:
                torch.mm(features.index_select(0, in_rows).t(), g, out=grad_w[k])
        return grad_x, (grad_w.view(kvol * c_in, c_out) if need_w else None), None


# --------------------------------------------------------------------------------------------
# Modules


class _SparseConvBase(nn.Module):
    """Weights stored like nn.Conv3d, (out, in, kz, ky, kx), so they copy into a dense conv as they are."""

    def __init__(self, in_channels: int, out_channels: int, kernel_size: Triple, bias: bool):
        super().__init__()
        if in_channels <= 0 or out_channels <= 0:
            raise ValueError(f"channels must be positive, got in={in_channels} out={out_channels}")
        self.in_channels = in_channels
        self.out_channels = out_channels
        self.kernel_size = kernel_size
        self.weight = nn.Parameter(torch.empty(out_channels, in_channels, *kernel_size))
        self.bias = nn.Parameter(torch.empty(out_channels)) if bias else None
        self.strategy: ConvStrategy | None = None  # None: default_strategy of the input
        self.reset_parameters()

    def reset_parameters(self) -> None:
        # nn.Conv3d's default initialisation, so a sparse layer starts like its dense twin.
        nn.init.kaiming_uniform_(self.weight, a=math.sqrt(5))
        if self.bias is not None:
            fan_in = self.in_channels * math.prod(self.kernel_size)
            bound = 1 / math.sqrt(fan_in)
            nn.init.uniform_(self.bias, -bound, bound)

    def _run(self, x: SparseVoxels, rulebook: Rulebook) -> torch.Tensor:
        if x.features.shape[1] != self.in_channels:
            raise ValueError(f"{type(self).__name__} expects {self.in_channels} input channels, got {x.features.shape[1]}")
        kvol = rulebook.kernel_volume
        strategy = self.strategy or default_strategy(x.features)
        if strategy is ConvStrategy.NATIVE:
            native.require()
            # (out, in, kz, ky, kx) -> (K, in, out). Under autocast the sparse GEMMs run in its dtype
            # too (bf16 training), as autocast runs the dense convs.
            dtype = torch.get_autocast_dtype("cpu") if torch.is_autocast_enabled("cpu") else x.features.dtype
            weight = self.weight.permute(2, 3, 4, 1, 0).reshape(kvol, self.in_channels, self.out_channels)
            out = _NativeConv.apply(x.features, weight, rulebook, dtype)
            return out + self.bias if self.bias is not None else out
        # (out, in, kz, ky, kx) -> (K*in, out), row k*in + c, matching the gathered column order.
        weight_mat = self.weight.permute(2, 3, 4, 1, 0).reshape(kvol * self.in_channels, self.out_channels)
        weight_mat = weight_mat.to(x.features.dtype)  # lets a caller run the features in bf16
        if strategy is ConvStrategy.GATHER_GEMM:
            out = _GatherGemmConv.apply(x.features.contiguous(), weight_mat, rulebook.gather, rulebook.scatter)
        else:
            out = _PerOffsetConv.apply(x.features.contiguous(), weight_mat, rulebook)
        if self.bias is not None:
            out = out + self.bias
        return out

    def _cached(self, x: SparseVoxels, key: str, kind: str, stride: Triple, padding: Triple, build) -> Rulebook:
        rulebook = x.indice_cache.get(key)
        if rulebook is None:
            rulebook = build(not x.coords_checked)
            x.indice_cache[key] = rulebook
            x.coords_checked = True
        elif not rulebook.matches(kind, self.kernel_size, stride, padding):
            raise ValueError(
                f"indice_key {key!r} is already used by a {rulebook.kind} conv with kernel {rulebook.kernel_size} "
                f"stride {rulebook.stride} padding {rulebook.padding} on these voxels; give this layer its own key"
            )
        return rulebook


class SubMConv3d(_SparseConvBase):
    """Submanifold conv (stride 1): outputs only at the active input sites, inactive neighbours read zero.

    Layers with the same indice_key over the same voxels share one rulebook; without a key the
    rulebook is still cached per kernel size on the voxels, since it depends on nothing else.
    """

    def __init__(self, in_channels: int, out_channels: int, kernel_size: int | tuple[int, ...] = 3,
                 bias: bool = False, indice_key: str | None = None):
        super().__init__(in_channels, out_channels, _triple(kernel_size, "kernel_size"), bias)
        if any(k % 2 == 0 for k in self.kernel_size):
            raise ValueError(f"SubMConv3d needs odd kernel sizes, got {self.kernel_size}")
        self.indice_key = indice_key

    def forward(self, x: SparseVoxels) -> SparseVoxels:
        key = self.indice_key or "subm_k{}x{}x{}".format(*self.kernel_size)
        centre = tuple(k // 2 for k in self.kernel_size)
        rulebook = self._cached(x, key, "subm", (1, 1, 1), centre,
                                lambda check: build_submanifold_rulebook(x.coords, x.spatial_shape, self.kernel_size, check))
        return x.replace(self._run(x, rulebook))

    def extra_repr(self) -> str:
        return f"{self.in_channels}, {self.out_channels}, kernel_size={self.kernel_size}, indice_key={self.indice_key}"


class SparseConv3d(_SparseConvBase):
    """Regular (usually strided) sparse conv: output at every site any active input reaches."""

    def __init__(self, in_channels: int, out_channels: int, kernel_size: int | tuple[int, ...],
                 stride: int | tuple[int, ...] = 1, padding: int | tuple[int, ...] = 0, bias: bool = False):
        super().__init__(in_channels, out_channels, _triple(kernel_size, "kernel_size"), bias)
        self.stride = _triple(stride, "stride")
        self.padding = _triple(padding, "padding")
        if any(s <= 0 for s in self.stride) or any(p < 0 for p in self.padding):
            raise ValueError(f"stride must be positive and padding non-negative, got {self.stride}, {self.padding}")

    def forward(self, x: SparseVoxels) -> SparseVoxels:
        key = "conv_k{}x{}x{}_s{}x{}x{}_p{}x{}x{}".format(*self.kernel_size, *self.stride, *self.padding)
        rulebook = self._cached(
            x, key, "strided", self.stride, self.padding,
            lambda check: build_strided_rulebook(x.coords, x.spatial_shape, self.kernel_size, self.stride,
                                                 self.padding, check),
        )
        return SparseVoxels(self._run(x, rulebook), rulebook.out_coords, rulebook.out_shape, x.batch_size,
                            coords_checked=True)

    def extra_repr(self) -> str:
        return (f"{self.in_channels}, {self.out_channels}, kernel_size={self.kernel_size}, "
                f"stride={self.stride}, padding={self.padding}")


class SparseBatchNorm(nn.Module):
    """BatchNorm1d over the active sites' features (inactive sites do not enter the statistics).

    Wraps rather than subclasses nn.BatchNorm1d so that nn.SyncBatchNorm.convert_sync_batchnorm
    swaps only the inner layer, which sees a plain (N, C) tensor.
    """

    def __init__(self, num_features: int, eps: float = BN_EPS, momentum: float = BN_MOMENTUM):
        super().__init__()
        self.bn = nn.BatchNorm1d(num_features, eps=eps, momentum=momentum)

    def forward(self, x: SparseVoxels) -> SparseVoxels:
        if x.features.shape[0] == 0:  # BatchNorm1d refuses an empty batch in training mode
            return x
        return x.replace(self.bn(x.features))


class SparseReLU(nn.Module):
    def forward(self, x: SparseVoxels) -> SparseVoxels:
        return x.replace(F.relu(x.features))


class SparseSequential(nn.Sequential):
    """nn.Sequential over modules that take and return SparseVoxels."""


class SparseBasicBlock(nn.Module):
    """Residual block: SubM-BN-ReLU-SubM-BN, plus the identity, then ReLU.

    Layer order of mmdet3d's SparseBasicBlock (mmdet3d/ops/sparse_block.py: conv1, norm1, relu,
    conv2, norm2, `out.features += identity`, relu), 3x3x3 SubM convs without bias.
    """

    def __init__(self, channels: int, indice_key: str | None = None):
        super().__init__()
        self.conv1 = SubMConv3d(channels, channels, 3, bias=False, indice_key=indice_key)
        self.bn1 = SparseBatchNorm(channels)
        self.conv2 = SubMConv3d(channels, channels, 3, bias=False, indice_key=indice_key)
        self.bn2 = SparseBatchNorm(channels)

    def forward(self, x: SparseVoxels) -> SparseVoxels:
        out = self.bn1(self.conv1(x))
        out = out.replace(F.relu(out.features))
        out = self.bn2(self.conv2(out))
        return out.replace(F.relu(out.features + x.features))


def set_conv_strategy(module: nn.Module, strategy: ConvStrategy) -> None:
    """Switch every sparse conv inside `module` to `strategy` (benchmarks, debugging)."""
    for layer in module.modules():
        if isinstance(layer, _SparseConvBase):
            layer.strategy = strategy
