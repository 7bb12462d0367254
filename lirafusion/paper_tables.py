"""The published numbers the report quotes, copied from the paper's tables.

Source: Song, Zhao, Skinner, "LiRaFusion: Deep Adaptive LiDAR-Radar Fusion for 3D Object Detection",
ICRA 2024, nuScenes val; table numbers in the paper's caption order. NDS, mAP and AP in %, TP errors
in the devkit's units (m, 1 − IoU, rad, m/s, 1), runtime in frames per second on an RTX A6000.
"TransHead" is the FUTR3D head, "CenterHead" CenterPoint's. Only the rows the report compares with
are here: each table's LiDAR-only baseline, the baselines the zoo re-implements (FUTR3D-LR and
EZFusion-LR* in Tables I, II and IV; docs/design.md §1 "Baselines") and LiRaFusion (all rows for the
ablations). Table II's "EZFusion-LR (reported)" row, quoted from EZFusion's own paper with mAP only, is left out.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Mapping

PAPER = "Song, Zhao, Skinner, LiRaFusion (ICRA 2024)"

# The per-class columns of Tables I and II, in the paper's order and with its abbreviations; Table II
# has the same order without barrier, traffic cone and construction vehicle.
PAPER_CLASS_COLUMNS: tuple[tuple[str, str], ...] = (
    ("car", "Car"), ("pedestrian", "Ped"), ("bicycle", "Bicycle"), ("bus", "Bus"), ("barrier", "Barrier"),
    ("traffic_cone", "TC"), ("truck", "Truck"), ("trailer", "Trailer"), ("motorcycle", "Moto"),
    ("construction_vehicle", "CV"),
)


@dataclass(frozen=True)
class PaperRow:
    method: str
    sensor: str  # LO: LiDAR only, LR: LiDAR + radar
    values: Mapping[str, float]  # column -> published value; per-class AP under the nuScenes class name


@dataclass(frozen=True)
class PaperTable:
    number: str  # roman numeral, caption order
    caption: str
    head: str  # "TransHead" or "CenterHead"
    rows: tuple[PaperRow, ...]

    def row(self, method: str) -> PaperRow:
        for r in self.rows:
            if r.method == method:
                return r
        raise KeyError(f"Table {self.number} has no row {method!r}; it has {[r.method for r in self.rows]}")


TABLE_I = PaperTable("I", "TransHead, nuScenes val, 10 classes (no TTA, no ensemble)", "TransHead", (
    PaperRow("FUTR3D-LO", "LO", {
        "NDS": 65.74, "mAP": 59.39, "car": 84.3, "pedestrian": 81.4, "bicycle": 49.0, "bus": 65.4, "barrier": 62.4,
        "traffic_cone": 64.2, "truck": 53.5, "trailer": 41.8, "motorcycle": 66.4, "construction_vehicle": 25.5}),
    PaperRow("FUTR3D-LR", "LR", {
        "NDS": 65.37, "mAP": 58.08, "car": 83.8, "pedestrian": 81.2, "bicycle": 49.8, "bus": 65.4, "barrier": 60.4,
        "traffic_cone": 60.6, "truck": 51.0, "trailer": 41.0, "motorcycle": 65.1, "construction_vehicle": 22.6}),
    PaperRow("EZFusion-LR*", "LR", {
        "NDS": 65.77, "mAP": 59.24, "car": 84.6, "pedestrian": 81.7, "bicycle": 47.3, "bus": 69.1, "barrier": 62.0,
        "traffic_cone": 65.7, "truck": 52.2, "trailer": 39.7, "motorcycle": 66.9, "construction_vehicle": 23.3}),
    PaperRow("LiRaFusion", "LR", {
        "NDS": 66.69, "mAP": 60.11, "car": 85.6, "pedestrian": 82.2, "bicycle": 46.9, "bus": 69.6, "barrier": 61.2,
        "traffic_cone": 66.0, "truck": 54.0, "trailer": 40.7, "motorcycle": 68.1, "construction_vehicle": 26.7}),
))

TABLE_II = PaperTable("II", "CenterHead, nuScenes val, 7 moving classes, with TTA", "CenterHead", (
    PaperRow("CenterPoint-7", "LO", {
        "NDS": 69.41, "mAP": 61.38, "car": 86.0, "pedestrian": 79.1, "bicycle": 40.3, "bus": 68.7, "truck": 57.7,
        "trailer": 37.1, "motorcycle": 60.7}),
    PaperRow("EZFusion-LR*", "LR", {
        "NDS": 69.85, "mAP": 61.85, "car": 86.0, "pedestrian": 79.1, "bicycle": 43.6, "bus": 70.3, "truck": 57.4,
        "trailer": 35.6, "motorcycle": 60.8}),
    PaperRow("LiRaFusion", "LR", {
        "NDS": 72.16, "mAP": 65.18, "car": 86.8, "pedestrian": 79.4, "bicycle": 54.8, "bus": 70.4, "truck": 57.5,
        "trailer": 38.7, "motorcycle": 68.7}),
))

TABLE_IV = PaperTable("IV", "runtime (RTX A6000) and TP errors, TransHead, 10 classes", "TransHead", (
    PaperRow("FUTR3D-LO", "LO", {"FPS": 6.0, "mATE": 0.342, "mASE": 0.265, "mAOE": 0.321, "mAVE": 0.276, "mAAE": 0.193}),
    PaperRow("FUTR3D-LR", "LR", {"FPS": 5.6, "mATE": 0.347, "mASE": 0.267, "mAOE": 0.308, "mAVE": 0.256, "mAAE": 0.189}),
    PaperRow("EZFusion-LR*", "LR", {"FPS": 5.9, "mATE": 0.342, "mASE": 0.266, "mAOE": 0.315, "mAVE": 0.267, "mAAE": 0.196}),
    PaperRow("LiRaFusion", "LR", {"FPS": 5.5, "mATE": 0.346, "mASE": 0.267, "mAOE": 0.298, "mAVE": 0.240, "mAAE": 0.186}),
))

TABLE_V = PaperTable("V", "mAP by object distance, TransHead", "TransHead", (
    PaperRow("FUTR3D-LO", "LO", {"[0,20] m": 73.86, "[20,30] m": 55.2, "[30,50] m": 29.93}),
    PaperRow("LiRaFusion", "LR", {"[0,20] m": 74.14, "[20,30] m": 55.88, "[30,50] m": 31.73}),
))

TABLE_VI = PaperTable("VI", "by weather (scene descriptions; 968 rainy of 6019 val frames), TransHead", "TransHead", (
    PaperRow("FUTR3D-LO", "LO", {"NDS sunny": 65.55, "NDS rainy": 65.39, "mAP sunny": 59.28, "mAP rainy": 57.32}),
    PaperRow("LiRaFusion", "LR", {"NDS sunny": 66.42, "NDS rainy": 67.15, "mAP sunny": 59.93, "mAP rainy": 59.35}),
))

TABLE_VII = PaperTable("VII", "ablation of the fusion modules, TransHead", "TransHead", (
    PaperRow("FUTR3D-LO", "LO", {"NDS": 65.74, "mAP": 59.39, "mAVE": 0.276, "car": 84.3}),
    PaperRow("LiRaFusion-early", "LR", {"NDS": 65.95, "mAP": 59.11, "mAVE": 0.263, "car": 85.4}),
    PaperRow("LiRaFusion-middle", "LR", {"NDS": 66.59, "mAP": 59.45, "mAVE": 0.241, "car": 85.3}),
    PaperRow("LiRaFusion", "LR", {"NDS": 66.69, "mAP": 60.11, "mAVE": 0.240, "car": 85.6}),
))

TABLE_VIII = PaperTable("VIII", "gated network design (middle fusion only), TransHead", "TransHead", (
    PaperRow("LiRaFusion-middle (channel-constant)", "LR", {"NDS": 66.01, "mAP": 58.84}),
    PaperRow("LiRaFusion-middle (channel-specific)", "LR", {"NDS": 66.59, "mAP": 59.45}),
))

# The main table per head: gains are compared with the published row of the same head.
MAIN_TABLE_BY_HEAD: dict[str, PaperTable] = {"TransHead": TABLE_I, "CenterHead": TABLE_II}
# The LiDAR-only baseline each main table measures LiRaFusion's gain against.
BASELINE_OF: dict[str, str] = {"I": "FUTR3D-LO", "II": "CenterPoint-7"}
