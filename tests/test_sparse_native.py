"""The native sparse path (lirafusion/native/sparse_ops.cpp) against the pure-torch reference.

Rulebooks entry for entry, convs forward and both gradients to 1e-5 in fp32 at 1 and 2 threads,
bitwise the same at both thread counts, bf16 within the torch path's bf16 tolerance, and the
coordinate errors the torch builders raise. Sizes are chosen so the kernels' row chunks split
across threads (thousands of sites), which the small dense-reference tests do not reach.
"""

from __future__ import annotations

import os

import pytest
import torch

from lirafusion import native
from lirafusion.model.sparse_conv import (
    ConvStrategy,
    SparseConv3d,
    SparseVoxels,
    SubMConv3d,
    build_strided_rulebook,
    build_submanifold_rulebook,
    default_strategy,
    set_conv_strategy,
)
from lirafusion.model.sparse_encoder import SparseEncoder
from lirafusion.model.voxelize import _voxelize_torch, grid_shape, voxelize

pytestmark = pytest.mark.skipif(
    os.environ.get(native.BACKEND_ENV, "").lower() == "torch", reason=f"{native.BACKEND_ENV}=torch forces the torch path"
)


@pytest.fixture
def threads(request):
    before = torch.get_num_threads()
    torch.set_num_threads(request.param)
    yield request.param
    torch.set_num_threads(before)


def surface_coords(n_per_batch: int, shape, batch: int = 2, seed: int = 0) -> torch.Tensor:
    """Sites on a few noisy planes (ground, walls), like LiDAR voxels: many active neighbours."""
    gen = torch.Generator().manual_seed(seed)
    d, h, w = shape
    out = []
    for b in range(batch):
        y = torch.randint(0, h, (n_per_batch * 2,), generator=gen)
        x = torch.randint(0, w, (n_per_batch * 2,), generator=gen)
        z = (d // 3 + (torch.rand(n_per_batch * 2, generator=gen) * 2).long()).clamp(0, d - 1)
        wall = torch.rand(n_per_batch * 2, generator=gen) < 0.3
        z = torch.where(wall, torch.randint(0, d, (n_per_batch * 2,), generator=gen), z)
        x = torch.where(wall, torch.full_like(x, w // 2), x)
        c = torch.stack([torch.full_like(z, b), z, y, x], 1)
        out.append(torch.unique(c, dim=0)[:n_per_batch])
    coords = torch.cat(out)
    return coords[torch.randperm(coords.shape[0], generator=gen)]  # voxelize's order is not sorted


SHAPE = (41, 96, 96)


def assert_close_to_scale(got: torch.Tensor, want: torch.Tensor, tol: float = 1e-5) -> None:
    """|got - want| <= tol * max|want| everywhere: sums over thousands of rows in another order
    differ by fp32 rounding of the sum's size, not of each (possibly cancelled) element."""
    err = float((got - want).abs().max()) if want.numel() else 0.0
    scale = float(want.abs().max()) if want.numel() else 0.0
    assert err <= tol * max(scale, 1e-12), f"max error {err:.3g} > {tol} x max |want| {scale:.3g}"


def test_the_library_is_built_and_is_the_cpu_default():
    assert native.available(), f"run `python -m lirafusion.native build` ({native.library_path()})"
    assert default_strategy(torch.zeros(1, 1)) is ConvStrategy.NATIVE


@pytest.mark.parametrize("kernel", [(3, 3, 3), (3, 1, 3), (5, 5, 5)])
def test_subm_rulebook_equals_the_torch_builder(kernel):
    coords = surface_coords(3000, SHAPE)
    ref = build_submanifold_rulebook(coords, SHAPE, kernel, native_builder=False)
    got = build_submanifold_rulebook(coords, SHAPE, kernel, native_builder=True)
    assert got.gather.dtype == torch.int32
    assert torch.equal(got.gather.long(), ref.gather)
    assert torch.equal(got.scatter.long(), ref.scatter)
    assert got.identity_offset == ref.identity_offset


@pytest.mark.parametrize("kernel,stride,padding", [
    ((3, 3, 3), (2, 2, 2), (1, 1, 1)), ((3, 3, 3), (2, 2, 2), (0, 1, 1)), ((3, 1, 1), (2, 1, 1), (0, 0, 0)),
    ((3, 3, 3), (1, 1, 1), (1, 1, 1)), ((2, 2, 2), (2, 2, 2), (0, 0, 0)),
])
def test_strided_rulebook_equals_the_torch_builder(kernel, stride, padding):
    coords = surface_coords(3000, SHAPE, seed=1)
    ref = build_strided_rulebook(coords, SHAPE, kernel, stride, padding, native_builder=False)
    got = build_strided_rulebook(coords, SHAPE, kernel, stride, padding, native_builder=True)
    assert torch.equal(got.out_coords, ref.out_coords)
    assert got.out_shape == ref.out_shape
    assert torch.equal(got.gather.long(), ref.gather)
    assert torch.equal(got.scatter.long(), ref.scatter)


def test_native_builders_raise_the_torch_builders_errors():
    dup = torch.tensor([[0, 1, 1, 1], [0, 2, 2, 2], [0, 1, 1, 1]])
    outside = torch.tensor([[0, 1, 1, 1], [0, 1, 96, 1]])
    for build in (lambda c: build_submanifold_rulebook(c, SHAPE, (3, 3, 3), native_builder=True),
                  lambda c: build_strided_rulebook(c, SHAPE, (3, 3, 3), (2, 2, 2), (1, 1, 1), native_builder=True)):
        with pytest.raises(ValueError, match="duplicate"):
            build(dup)
        with pytest.raises(ValueError, match="outside the grid"):
            build(outside)


def _run(conv, coords, features, strategy, autocast=False):
    set_conv_strategy(conv, strategy)
    conv.zero_grad()
    x = SparseVoxels(features.clone().requires_grad_(), coords, SHAPE, 2)
    with torch.autocast("cpu", dtype=torch.bfloat16, enabled=autocast):
        out = conv(x)
    # Exactly representable in bf16, so a bf16 run sees the same output gradient.
    grad = torch.linspace(-1, 1, out.features.numel()).view_as(out.features).bfloat16().float()
    (out.features.float() * grad).sum().backward()
    return out, x.features.grad, conv.weight.grad.clone()


def _convs():
    torch.manual_seed(0)
    return {"subm": SubMConv3d(16, 32, 3), "strided": SparseConv3d(16, 32, 3, 2, 1), "conv_out": SparseConv3d(16, 32, (3, 1, 1), (2, 1, 1))}


@pytest.mark.parametrize("threads", [1, 2], indirect=True)
@pytest.mark.parametrize("which", ["subm", "strided", "conv_out"])
def test_native_conv_equals_gather_gemm_forward_and_gradients(threads, which):
    coords = surface_coords(6000, SHAPE, seed=2)
    features = torch.randn(coords.shape[0], 16, generator=torch.Generator().manual_seed(3))
    conv = _convs()[which]
    ref_out, ref_gx, ref_gw = _run(conv, coords, features, ConvStrategy.GATHER_GEMM)
    out, gx, gw = _run(conv, coords, features, ConvStrategy.NATIVE)
    assert torch.equal(out.coords, ref_out.coords)
    assert_close_to_scale(out.features, ref_out.features)
    assert_close_to_scale(gx, ref_gx)
    assert_close_to_scale(gw, ref_gw)


def test_native_conv_is_deterministic_and_its_forward_independent_of_threads():
    """Forward and input gradient: the same bits at 1 and 2 threads (fixed row chunks, one writer per
    row). The weight gradient: the same bits run to run, but MKL's GEMM sums the long row dimension
    differently with and without a thread team, so across thread counts it agrees to rounding."""
    coords = surface_coords(6000, SHAPE, seed=4)
    features = torch.randn(coords.shape[0], 16, generator=torch.Generator().manual_seed(5))
    before = torch.get_num_threads()
    results = {}
    try:
        for n in (1, 2, 2):
            torch.set_num_threads(n)
            results.setdefault(n, []).append([_run(c, coords, features, ConvStrategy.NATIVE) for c in _convs().values()])
    finally:
        torch.set_num_threads(before)
    for (o1, gx1, gw1), (o2, gx2, gw2), (o3, gx3, gw3) in zip(results[1][0], *results[2]):
        assert torch.equal(o1.features, o2.features) and torch.equal(gx1, gx2)
        assert torch.equal(o2.features, o3.features) and torch.equal(gx2, gx3) and torch.equal(gw2, gw3)
        assert_close_to_scale(gw1, gw2)


def _encoder_and_input(dtype=torch.float32):
    torch.manual_seed(6)
    encoder = SparseEncoder(5, SHAPE, 16, (16, 32, 64, 64), 64, blocks_per_stage=1).to(dtype)
    coords = surface_coords(5000, SHAPE, seed=7)
    features = torch.randn(coords.shape[0], 5, generator=torch.Generator().manual_seed(8)).to(dtype)
    return encoder, features, coords


@pytest.mark.parametrize("threads", [1, 2], indirect=True)
def test_sparse_encoder_native_equals_torch_in_training(threads):
    # float64: in fp32, a rounding-level difference flips the odd ReLU input that sits within 1e-6
    # of zero, and training-mode BN spreads that one changed gradient over every earlier layer
    # (measured: fp32 against float64 itself differs by 3e-3 in the stem's weight gradient).
    encoder, features, coords = _encoder_and_input(torch.float64)
    grads = {}
    for strategy in (ConvStrategy.GATHER_GEMM, ConvStrategy.NATIVE):
        set_conv_strategy(encoder, strategy)
        encoder.zero_grad()
        x = features.clone().requires_grad_()
        bev = encoder(x, coords, 2)
        (bev * torch.linspace(-1, 1, bev.numel(), dtype=bev.dtype).view_as(bev)).sum().backward()
        grads[strategy] = (bev.detach(), x.grad, [p.grad.clone() for p in encoder.parameters()])
    (b0, x0, p0), (b1, x1, p1) = grads[ConvStrategy.GATHER_GEMM], grads[ConvStrategy.NATIVE]
    assert_close_to_scale(b1, b0, 1e-10)
    assert_close_to_scale(x1, x0, 1e-10)
    for g1, g0 in zip(p1, p0):
        assert_close_to_scale(g1, g0, 1e-10)


@pytest.mark.parametrize("which", ["subm", "strided"])
def test_bf16_conv_is_the_fp32_conv_of_the_rounded_inputs(which):
    """bf16 GEMMs, fp32 sums: the output is the exact result rounded once more to bf16 per offset,
    and the weight gradient (summed and returned in fp32) is exact up to fp32 rounding."""
    coords = surface_coords(6000, SHAPE, seed=9)
    features = torch.randn(coords.shape[0], 16, generator=torch.Generator().manual_seed(10)).bfloat16().float()
    conv = _convs()[which]
    with torch.no_grad():
        conv.weight.copy_(conv.weight.bfloat16().float())
    ref_out, ref_gx, ref_gw = _run(conv, coords, features, ConvStrategy.GATHER_GEMM)
    out, gx, gw = _run(conv, coords, features, ConvStrategy.NATIVE, autocast=True)
    assert out.features.dtype == torch.bfloat16 and gw.dtype == torch.float32
    assert_close_to_scale(out.features.float(), ref_out.features, 2e-2)
    assert_close_to_scale(gx, ref_gx, 2e-2)
    assert_close_to_scale(gw, ref_gw, 1e-5)


def test_bf16_inference_within_the_torch_paths_tolerance():
    encoder, features, coords = _encoder_and_input()
    encoder.eval()
    with torch.no_grad():
        set_conv_strategy(encoder, ConvStrategy.GATHER_GEMM)
        want = encoder(features, coords, 2)
        bf16 = encoder.to(torch.bfloat16)
        torch_bf16 = bf16(features.bfloat16(), coords, 2).float()
        set_conv_strategy(bf16, ConvStrategy.NATIVE)
        got = bf16(features.bfloat16(), coords, 2)
    assert got.dtype == torch.bfloat16
    err_native = float((got.float() - want).norm() / want.norm())
    err_torch = float((torch_bf16 - want).norm() / want.norm())
    assert err_native < 3e-2 and err_native < 2 * err_torch + 1e-3


def test_autocast_training_runs_the_sparse_gemms_in_bf16():
    encoder, features, coords = _encoder_and_input()
    set_conv_strategy(encoder, ConvStrategy.NATIVE)
    with torch.autocast("cpu", dtype=torch.bfloat16):
        bev = encoder(features, coords, 2)
    assert bev.dtype == torch.bfloat16
    bev.float().sum().backward()
    got = torch.cat([p.grad.flatten() for p in encoder.parameters()])
    assert got.dtype == torch.float32 and bool(torch.isfinite(got).all())
    ref = _encoder_and_input()[0]
    set_conv_strategy(ref, ConvStrategy.NATIVE)
    ref(features, coords, 2).sum().backward()
    want = torch.cat([p.grad.flatten() for p in ref.parameters()])
    # Gradients through training-mode BN cancel heavily, so bf16 moves them by ~20 %; the direction holds.
    assert float(torch.nn.functional.cosine_similarity(got, want, dim=0)) > 0.95


@pytest.mark.parametrize("caps", [(10, 120000), (3, 400), (1, 50)])
@pytest.mark.parametrize("with_radar", [False, True])
def test_native_voxelize_equals_the_torch_reference(caps, with_radar):
    gen = torch.Generator().manual_seed(11)
    # Clustered points (many per voxel, so the point cap bites), some outside the range, a NaN row.
    centres = torch.rand(300, 3, generator=gen) * torch.tensor([40.0, 40.0, 4.0]) - torch.tensor([20.0, 20.0, 3.0])
    points = torch.cat([centres[torch.randint(0, 300, (20000,), generator=gen)]
                        + 0.15 * torch.randn(20000, 3, generator=gen), torch.rand(20000, 2, generator=gen)], 1)
    points[7, 0] = float("nan")
    radar = (torch.rand(20000, generator=gen) < 0.05) if with_radar else None
    size, prange = (0.2, 0.2, 0.4), (-51.2, -51.2, -5.0, 51.2, 51.2, 3.0)
    got = voxelize(points, size, prange, *caps, batch_index=1, radar=radar)
    want = _voxelize_torch(points, size, prange, grid_shape(size, prange), *caps, 1, radar)
    for field in ("points", "num_points", "coords"):
        assert torch.equal(getattr(got, field), getattr(want, field)), field
    assert (got.dropped_lidar_points, got.dropped_radar_points, got.dropped_voxels) == (
        want.dropped_lidar_points, want.dropped_radar_points, want.dropped_voxels)
