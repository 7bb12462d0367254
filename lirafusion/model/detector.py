"""The LiRaFusion detector: parts injected through the constructor (torchvision style), one factory.

Stage order (LiRaFusion `centerpoint_voxel_fusion_middle.py`, `extract_lidar_radar_feat_middle_fusion`):
voxelize -> voxel encoder -> sparse encoder -> BEV -> SECOND 2D (two scales)
[radar: pillars -> pillar feature net -> scatter -> SECOND strides [4, 2]] -> gated fusion at both
scales -> SECONDFPN -> CenterHead, or (head_kind TRANS) -> FPN -> TransHead (FUTR3D's query decoder; in the
paper's variants the radar reaches it only through the fused BEV maps, as in the official code). Per fusion
mode (the paper's ablation, then its baselines, docs/design.md §1 "Baselines"):
- lo: LiDAR points, mean voxel encoder, no radar.
- early: FUSED points (LiDAR + radar rows) through the joint voxel encoder; no radar BEV stream
  (`centerpoint_voxel_fusion.py`).
- middle: LiDAR points, mean voxel encoder; radar through the pillar stream, gated fusion.
- full: early + middle (the paper's config: the fused points feed the joint encoder and the radar
  also goes through the pillar stream).
- paint (EZFusion-LR*): radar pillars -> pillar feature net -> BEV canvas; every LiDAR point gets the
  canvas cell it falls in (5 + C columns), then lo's detector over those columns (`radar_painting.py`).
- query (FUTR3D-LR, TransHead only): lo's detector; the radar points go to the TransHead, whose queries
  read their nearest returns in every decoder layer (`radar_query_sampling.py`).
Training mode returns a dict of losses; eval mode returns one `Detections` per frame.
"""

from __future__ import annotations

import contextlib
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field

import numpy as np
import torch
from torch import nn

from lirafusion.classes import CLASSES
from lirafusion.config import DetectorConfig, FusionMode, HeadKind
from lirafusion.data.frame import Boxes
from lirafusion.data.schema import LIDAR
from lirafusion.model.backbone2d import Second2D
from lirafusion.model.center_head import CenterHead, DecodedBoxes, GroupedSeparateHeads, head_grid
from lirafusion.model.fpn import FPN
from lirafusion.model.gated_fusion import GatedFusion, GateMaps
from lirafusion.model.inputs import Batch, fused_radar_rows, stack_fused_tensors
from lirafusion.model.neck import SecondFPN
from lirafusion.model.radar_painting import RadarPointPainter
from lirafusion.model.radar_query_sampling import ModalityFusion, QueryRadarSampler, RadarPointEncoder
from lirafusion.model.radar_stream import PillarFeatureNet, RadarStream
from lirafusion.model.sparse_encoder import SparseEncoder, second_sparse_shape
from lirafusion.model.timings import StageTimings
from lirafusion.model.trans_head import TransHead
from lirafusion.model.voxel_encoders import JointVoxelEncoder, MeanVoxelEncoder, valid_point_mask
from lirafusion.model.voxelize import Voxels, grid_shape, voxelize_batch
from lirafusion.precision import AUTO, Precision, check_precision_choice

# CPU flags with native bf16 arithmetic (Linux /proc/cpuinfo names): there bf16 convs are 2-3x fp32
# (docs/design.md §5); without them bf16 is emulated and can be slower than fp32.
NATIVE_BF16_CPU_FLAGS = ("amx_bf16", "avx512_bf16")


def auto_precision(device: torch.device | str = "cpu") -> Precision:
    """bf16 where the hardware does it natively (CUDA with bf16, or a CPU with AMX / AVX512-BF16), else fp32.

    Measured on the 2-core AMX Xeon here (benchmarks/bench_detector.py, random weights): bf16 +
    channels-last cuts lite's end-to-end time by 24-33 % (the dense part ~3x), heatmap scores
    within 1e-3 of fp32.
    """
    device = torch.device(device)
    if device.type == "cuda":
        return Precision.BF16 if torch.cuda.is_bf16_supported() else Precision.FP32
    try:
        flags = set(open("/proc/cpuinfo").read().split())
    except OSError:
        return Precision.FP32
    return Precision.BF16 if flags.intersection(NATIVE_BF16_CPU_FLAGS) else Precision.FP32


def apply_precision(model: "LiRaFusionDetector", choice: str, device: torch.device | str = "cpu") -> Precision:
    """Put a model in the inference mode a command line asked for (PRECISION_CHOICES): bf16 always with
    channels-last (the fast mode bench_detector.py measures), `auto` by auto_precision(device)."""
    check_precision_choice(choice)
    precision = auto_precision(device) if choice == AUTO else Precision(choice)
    model.set_precision(precision, channels_last=precision is Precision.BF16)
    return precision


@dataclass
class Detections:
    """One frame's detections in its LiDAR frame, the fusion gates (middle/full), stage timings (ms) and
    how many points the model was fed (radar 0 when it was switched off or the model reads none)."""

    boxes: Boxes
    gates: GateMaps | None
    timings: StageTimings = field(default_factory=StageTimings)
    lidar_points: int = 0
    radar_points: int = 0


class _Timer:
    """Wall-clock ms per named stage; synchronizes CUDA so GPU stages are timed, not just launched."""

    def __init__(self, device: torch.device, enabled: bool):
        self.device, self.enabled = device, enabled
        self.ms: dict[str, float] = {}

    @contextlib.contextmanager
    def __call__(self, stage: str) -> Iterator[None]:
        if not self.enabled:
            yield
            return
        if self.device.type == "cuda":
            torch.cuda.synchronize(self.device)
        t0 = time.perf_counter()
        yield
        if self.device.type == "cuda":
            torch.cuda.synchronize(self.device)
        self.ms[stage] = self.ms.get(stage, 0.0) + (time.perf_counter() - t0) * 1e3


class LiRaFusionDetector(nn.Module):
    def __init__(
        self,
        config: DetectorConfig,
        voxel_encoder: nn.Module,
        sparse_encoder: SparseEncoder,
        lidar_backbone: Second2D,
        neck: SecondFPN | FPN,
        head: CenterHead | TransHead,
        radar_stream: RadarStream | None = None,
        fusion: GatedFusion | None = None,
        painter: RadarPointPainter | None = None,
    ):
        super().__init__()
        mode = config.fusion.mode
        if mode.middle_fusion and (radar_stream is None or fusion is None):
            raise ValueError(f"fusion mode {mode.value!r} needs a radar stream and a gated fusion module")
        if not mode.middle_fusion and (radar_stream is not None or fusion is not None):
            raise ValueError(f"fusion mode {mode.value!r} has no radar BEV stream; do not pass radar_stream / fusion")
        if (painter is not None) != (mode is FusionMode.PAINT):
            raise ValueError(f"fusion mode {mode.value!r}: a radar point painter is what 'paint' has and nothing else does "
                             f"(got {'one' if painter is not None else 'none'})")
        reads_radar = bool(getattr(head, "reads_radar", False))
        if reads_radar != (mode is FusionMode.QUERY):
            raise ValueError(f"fusion mode {mode.value!r}: a head that reads radar points is what 'query' has and nothing "
                             f"else does (got a {type(head).__name__} that {'does' if reads_radar else 'does not'})")
        self.config = config
        self.voxel_encoder = voxel_encoder
        self.sparse_encoder = sparse_encoder
        self.lidar_backbone = lidar_backbone
        self.radar_stream = radar_stream
        self.fusion = fusion
        self.painter = painter
        self.neck = neck
        self.head = head
        self.precision = Precision.FP32
        self._channels_last = False
        self.nchw_maps = False  # True: the dense part on NCHW maps (the reference layout; see forward)
        self._dense_fn: Callable | None = None  # torch.compile'd `_dense`, when asked for

    @property
    def fusion_mode(self) -> FusionMode:
        return self.config.fusion.mode

    # --- runtime options ----------------------------------------------------------------------

    def set_precision(self, precision: Precision | str, channels_last: bool = False) -> "LiRaFusionDetector":
        """Inference arithmetic (`Precision`) and the memory format of the dense part's weights (its maps
        are channels-last either way: `forward`)."""
        self.precision = Precision(precision)
        fmt = torch.channels_last if channels_last else torch.contiguous_format
        for part in (self.lidar_backbone, self.radar_stream, self.fusion, self.neck, self.head):
            if part is not None:
                part.to(memory_format=fmt)
        self._channels_last = channels_last
        return self

    def compile_dense(self, **compile_kwargs) -> "LiRaFusionDetector":
        """torch.compile the dense 2D part (costs tens of seconds once; per-stage timings become one 'dense')."""
        self._dense_fn = torch.compile(self._dense, **compile_kwargs)
        return self

    def lidar_features(self, vox: Voxels) -> torch.Tensor:
        """Voxel features for the sparse encoder. In BF16 inference they are bf16, so the sparse convs
        gather and multiply bf16 rows (half the bytes moved, AMX GEMMs); training's autocast leaves the
        sparse GEMMs in fp32 (they write into preallocated outputs). benchmarks/bench_detector.py checks
        the accuracy against fp32 on trained weights."""
        feats = self.voxel_encoder(vox.points, vox.num_points)
        if self.precision is Precision.BF16 and not self.training:
            feats = feats.to(torch.bfloat16)
        return feats

    def _autocast(self) -> contextlib.AbstractContextManager:
        if self.precision is Precision.BF16 and not self.training:
            return torch.autocast(device_type=self.device.type, dtype=torch.bfloat16)
        return contextlib.nullcontext()

    @property
    def device(self) -> torch.device:
        return next(self.parameters()).device

    # --- stages -------------------------------------------------------------------------------

    def lidar_points(self, batch: Batch) -> list[torch.Tensor]:
        """What the LiDAR voxelization sees: FUSED points in early/full, painted LIDAR points (5 + C columns:
        the radar canvas cell under each point) in paint, LIDAR points otherwise."""
        if self.fusion_mode.early_fusion:
            return [stack_fused_tensors(l, r) for l, r in zip(batch.lidar, batch.radar)]
        if self.painter is not None:
            return self.painter.paint(list(batch.lidar), self.paint_canvas(batch))
        return list(batch.lidar)

    def voxelize_paint_radar(self, radar: list[torch.Tensor]) -> Voxels | None:
        """EZFusion-LR*'s radar pillars (config.paint), or None when no frame of the batch has a radar point."""
        assert self.config.paint is not None
        return self._radar_pillars(radar, self.config.paint.pillar, "radar painting pillars")

    def paint_canvas(self, batch: Batch) -> torch.Tensor:
        """(B, C, H, W) EZFusion-LR* radar canvas: pillar features on the painting grid, zeros without radar."""
        assert self.painter is not None
        return self.painter.canvas(self.voxelize_paint_radar(batch.radar), batch.batch_size, batch.lidar[0])

    def voxelize_lidar(self, points: list[torch.Tensor]) -> Voxels:
        """The sparse encoder's voxels; in early/full the stacked radar rows keep their slots and their
        voxels against the caps (model/voxelize.py), which the official code lets LiDAR take."""
        v, r = self.config.lidar.voxel, self.config.input.point_range
        if self.painter is not None:
            return self._voxelize_painted(points)
        radar = [fused_radar_rows(p) for p in points] if self.fusion_mode.early_fusion else None
        return voxelize_batch(points, v.voxel_size, r, v.max_points_per_voxel, v.max_voxels(self.training),
                              radar=radar, what="LiDAR voxels")

    def _voxelize_painted(self, points: list[torch.Tensor]) -> Voxels:
        """Voxels of painted points that keep the gradient to the painter.

        Voxelization copies values without autograd (the native op; mmdet3d's detectors voxelize under no_grad,
        so the official EZFusion-LR* code never trains its radar pillar net: docs/design.md §1 "Baselines"). The same voxels come from
        voxelizing x, y, z and each row's index (voxel assignment and the caps read x, y, z and the row
        order only); the painted rows are then gathered by index, differentiably (docs/design.md §1 "Baselines")."""
        v, r = self.config.lidar.voxel, self.config.input.point_range
        if max(len(p) for p in points) >= 2**24:
            raise ValueError(f"painted frames of {max(len(p) for p in points)} points: row indices ride in a float32 "
                             "column, exact below 2^24")
        keyed = [torch.cat([p[:, :3].detach(), torch.arange(len(p), device=p.device, dtype=p.dtype)[:, None]], 1)
                 for p in points]
        vox = voxelize_batch(keyed, v.voxel_size, r, v.max_points_per_voxel, v.max_voxels(self.training),
                             what="LiDAR voxels")
        offsets = torch.tensor([0] + [len(p) for p in points[:-1]], device=vox.coords.device).cumsum(0)
        rows = vox.points[..., 3].long() + offsets[vox.coords[:, 0]][:, None]
        valid = valid_point_mask(vox.num_points, vox.points.shape[1])
        flat = torch.cat([*points, points[0].new_zeros((1, points[0].shape[1]))])  # the last row: voxelize's zero padding
        gathered = flat[torch.where(valid, rows, len(flat) - 1)]
        return Voxels(gathered, vox.num_points, vox.coords, vox.grid_shape, vox.dropped_lidar_points,
                      vox.dropped_radar_points, vox.dropped_voxels)

    def voxelize_radar(self, radar: list[torch.Tensor]) -> Voxels | None:
        """Radar pillars, or None when no frame of the batch has a radar point."""
        return self._radar_pillars(radar, self.config.radar.pillar, "radar pillars")

    def _radar_pillars(self, radar: list[torch.Tensor], v, what: str) -> Voxels | None:
        if sum(len(p) for p in radar) == 0:
            return None
        r = self.config.input.point_range
        # Every row is radar, so what the caps drop is counted (and logged) as radar.
        rows = [torch.ones(len(p), dtype=torch.bool, device=p.device) for p in radar]
        return voxelize_batch(radar, v.voxel_size, r, v.max_points_per_voxel, v.max_voxels(self.training),
                              radar=rows, what=what)

    def radar_canvas(self, pillars: Voxels | None, batch_size: int, like: torch.Tensor) -> torch.Tensor:
        assert self.radar_stream is not None
        if pillars is None:
            # Radar off or no returns: the pillar stream's input is an empty canvas (zero features).
            h, w = self.radar_stream.bev_shape
            canvas = like.new_zeros((batch_size, self.radar_stream.pfn.out_channels, h, w))
            if self.training:
                # Zero-valued use of the pillar net's weights: every parameter stays in the graph, so
                # DDP without find_unused_parameters accepts a batch without radar returns.
                canvas = canvas + 0.0 * sum(p.sum() for p in self.radar_stream.pfn.parameters())
            return canvas
        return self.radar_stream.canvas(pillars.points, pillars.num_points, pillars.coords, batch_size)

    def head_radar(self, batch: Batch) -> list[torch.Tensor] | None:
        """The radar points the head reads (query: the batch's, zero-length per frame when off), else None."""
        return list(batch.radar) if self.fusion_mode is FusionMode.QUERY else None

    def _head(self, x, radar: list[torch.Tensor] | None):
        return self.head(x) if radar is None else self.head(x, radar)

    def _dense(self, bev: torch.Tensor, radar_canvas: torch.Tensor | None, radar: list[torch.Tensor] | None = None):
        """The dense 2D part: backbones, fusion, neck, head (with the radar points in query).
        One function so torch.compile can take it whole."""
        lidar_maps = self.lidar_backbone(bev)
        gates = None
        if self.fusion is not None:
            assert self.radar_stream is not None and radar_canvas is not None
            maps, gates = self.fusion(lidar_maps, self.radar_stream.backbone(radar_canvas))
        else:
            maps = lidar_maps
        return self._head(self.neck(maps), radar), gates

    def forward(self, batch: Batch, radar_enabled: bool = True):
        if self.training and batch.gt is None:
            raise ValueError("training forward needs batch.gt (frames_to_batch(..., with_targets=True))")
        # The one place "radar off" is decided: a model without radar input, or radar switched off,
        # sees every frame with zero radar points.
        if not radar_enabled or not self.fusion_mode.uses_radar:
            batch = batch.without_radar()
        bsz = batch.batch_size
        timer = _Timer(self.device, enabled=not self.training)
        if self.painter is not None:
            with timer("radar_paint"):
                points = self.lidar_points(batch)
            with timer("voxelize"):
                vox = self.voxelize_lidar(points)
        else:
            with timer("voxelize"):
                vox = self.voxelize_lidar(self.lidar_points(batch))
        with timer("voxel_encoder"):
            feats = self.lidar_features(vox)
        with timer("sparse_encoder"):
            bev = self.sparse_encoder(feats, vox.coords, bsz)
        canvas = None
        if self.radar_stream is not None:
            with timer("radar_pillars"):
                canvas = self.radar_canvas(self.voxelize_radar(batch.radar), bsz, bev)
        # The dense part reads channels-last maps, in training and inference: to_bev and scatter_to_bev
        # write them so at no copy, and every conv of lite ran as fast or faster on them here
        # (docs/design.md §5, "Channels-last maps"). `nchw_maps` is the previous layout, the reference the
        # tests compare against (tests/test_train_step.py). Only the arithmetic's order differs.
        fmt = torch.contiguous_format if self.nchw_maps else torch.channels_last
        bev = bev.contiguous(memory_format=fmt)
        canvas = None if canvas is None else canvas.contiguous(memory_format=fmt)
        radar = self.head_radar(batch)
        with self._autocast():
            if self._dense_fn is not None and not self.training:
                with timer("dense"):
                    preds, gates = self._dense_fn(bev, canvas, radar)
            elif self.training:
                preds, gates = self._dense(bev, canvas, radar)
            else:
                preds, gates = self._timed_dense(timer, bev, canvas, radar)
        if self.training:
            return self.head.loss(preds, batch.gt)
        with timer("decode"):
            decoded = self.head.decode(preds)
        timings = StageTimings(dict(timer.ms))
        return [Detections(decoded_to_boxes(d), None if gates is None else gates.frame(i), timings,
                           len(batch.lidar[i]), len(batch.radar[i]))
                for i, d in enumerate(decoded)]

    def _timed_dense(self, timer: _Timer, bev: torch.Tensor, canvas: torch.Tensor | None,
                     radar: list[torch.Tensor] | None = None):
        """`_dense` with a timing per stage (eager inference)."""
        with timer("lidar_backbone"):
            maps = self.lidar_backbone(bev)
        gates = None
        if self.fusion is not None:
            assert self.radar_stream is not None and canvas is not None
            with timer("radar_backbone"):
                radar_maps = self.radar_stream.backbone(canvas)
            with timer("fusion"):
                maps, gates = self.fusion(maps, radar_maps)
        with timer("neck"):
            x = self.neck(maps)
        with timer("head"):
            preds = self._head(x, radar)
        return preds, gates

    @torch.no_grad()
    def detect(self, batch: Batch, radar_enabled: bool = True) -> list[Detections]:
        """Inference on a batch whatever the module's mode was (restores it)."""
        was = self.training
        self.eval()
        try:
            return self(batch, radar_enabled=radar_enabled)
        finally:
            self.train(was)


def decoded_to_boxes(d: DecodedBoxes) -> Boxes:
    arr = d.boxes.detach().float().cpu().numpy().astype(np.float64)
    return Boxes.from_array(arr, d.labels.cpu().numpy(), d.scores.detach().float().cpu().numpy(), classes=CLASSES)


def lidar_sparse_shape(config: DetectorConfig) -> tuple[int, int, int]:
    return second_sparse_shape(grid_shape(config.lidar.voxel.voxel_size, config.input.point_range))


def build_detector(config: DetectorConfig) -> LiRaFusionDetector:
    """Compose the detector a config describes (ValueError for a fusion mode the head cannot serve)."""
    config.check_fusion_head()
    lc, rc, mode = config.lidar, config.radar, config.fusion.mode
    painter = None
    voxel_encoder: nn.Module
    raw = all(s == 1.0 for s in lc.feature_scale)
    scale = None if raw else lc.feature_scale
    if mode is FusionMode.PAINT:
        if not raw:
            raise ValueError("lidar.feature_scale is for the mean and joint voxel encoders; EZFusion-LR*'s painted "
                             "columns keep the raw scale")
        # EZFusion-LR*: the mean voxel encoder over the painted columns (5 LiDAR + the radar canvas's C).
        pc = config.paint
        assert pc is not None  # DetectorConfig checks it
        pfn_paint = PillarFeatureNet(pc.pillar.voxel_size, config.input.point_range, pc.pfn_channels)
        painter = RadarPointPainter(pfn_paint, pc.pillar.voxel_size, config.input.point_range)
        voxel_encoder = MeanVoxelEncoder(painter.out_channels)
    else:
        voxel_encoder = JointVoxelEncoder(scale) if mode.early_fusion else MeanVoxelEncoder(len(LIDAR), scale)
    sparse = SparseEncoder(
        voxel_encoder.out_channels, lidar_sparse_shape(config), lc.stem_channels, lc.stage_channels,
        lc.sparse_out_channels, lc.blocks_per_stage,
    )
    lidar_backbone = Second2D(sparse.out_bev_channels, lc.backbone_out, lc.backbone_layers, lc.backbone_strides)
    radar_stream = fusion = None
    neck_in: tuple[int, ...] = lidar_backbone.out_channels
    if mode.middle_fusion:
        d, h, w = grid_shape(rc.pillar.voxel_size, config.input.point_range)
        if d != 1:
            raise ValueError(f"radar pillars must span the whole z range in one cell: pillar z size {rc.pillar.voxel_size[2]} gives {d} cells")
        pfn = PillarFeatureNet(rc.pillar.voxel_size, config.input.point_range, rc.pfn_channels)
        radar_backbone = Second2D(pfn.out_channels, rc.backbone_out, rc.backbone_layers, rc.backbone_strides)
        radar_stream = RadarStream(pfn, radar_backbone, (h, w))
        lidar_scales = _scale_sizes(sparse.out_spatial_shape[1:], lc.backbone_strides)
        radar_scales = _scale_sizes((h, w), rc.backbone_strides)
        if lidar_scales != radar_scales:
            raise ValueError(f"radar maps {radar_scales} do not align with LiDAR maps {lidar_scales}; "
                             "change the pillar size or radar backbone strides")
        fusion = GatedFusion(lidar_backbone.out_channels, radar_backbone.out_channels, config.fusion.gate)
        neck_in = fusion.out_channels
    neck: SecondFPN | FPN
    head: CenterHead | TransHead
    if config.head_kind is HeadKind.TRANS:
        # FPN over the two (fused) scales -> TransHead; every level spans the whole point range.
        tc = config.trans_head
        assert tc is not None  # DetectorConfig checks it
        neck = FPN(neck_in, tc.fpn_channels, tc.fpn_levels)
        radar_kw = {}
        if mode is FusionMode.QUERY:
            # FUTR3D-LR: one point encoder for the batch's radar, a sampler and a fusion MLP per decoder layer.
            qc = config.query_radar
            assert qc is not None  # DetectorConfig checks it
            radar_kw = {
                "radar_encoder": RadarPointEncoder(qc.point_channels),
                "radar_samplers": [QueryRadarSampler(tc.fpn_channels, qc.point_channels, qc.top_k)
                                   for _ in range(tc.decoder_layers)],
                "modality_fusions": [ModalityFusion(tc.fpn_channels, qc.point_channels)
                                     for _ in range(tc.decoder_layers)],
            }
        head = TransHead(tc, config.input.point_range, **radar_kw)
    else:
        assert config.neck is not None and config.head is not None  # DetectorConfig checks it
        neck = SecondFPN(neck_in, config.neck.out_channels, config.neck.upsample_strides)
        out_size_factor = _head_stride(config, sparse)
        head = CenterHead(neck.out_channels, config.head, head_grid(config.input.point_range, lc.voxel.voxel_size, out_size_factor))
    return LiRaFusionDetector(config, voxel_encoder, sparse, lidar_backbone, neck, head, radar_stream, fusion, painter)


def _scale_sizes(hw: tuple[int, int], strides: tuple[int, ...]) -> list[tuple[int, int]]:
    out, (h, w) = [], hw
    for s in strides:
        h, w = (h + s - 1) // s, (w + s - 1) // s  # 3x3 conv, padding 1: ceil(n / s)
        out.append((h, w))
    return out


def _head_stride(config: DetectorConfig, sparse: SparseEncoder) -> int:
    """LiDAR voxels per head cell: sparse encoder x-stride x the first backbone stride / the first neck upsampling."""
    sparse_stride = sparse.grid_shape[2] // sparse.out_spatial_shape[2]
    first = config.lidar.backbone_strides[0]
    assert config.neck is not None
    up = config.neck.upsample_strides[0]
    if (sparse_stride * first) % up:
        raise ValueError(f"neck upsampling {up} does not divide the first map's stride {sparse_stride * first}")
    return sparse_stride * first // up


def count_parameters(model: nn.Module) -> int:
    """Learned parameters, without the grouped head's padding channels (equal to separate heads' count)."""
    padding = sum(m.padding_parameters for m in model.modules() if isinstance(m, GroupedSeparateHeads))
    return sum(p.numel() for p in model.parameters()) - padding
