"""The paper's breakdowns: metrics by distance from the ego and by weather (clear vs rain).

Distance: LiRaFusion (Song, Zhao, Skinner, ICRA 2024) reports results in the bands 0-20, 20-30
and 30-50 m. Its released code (Song-Jingyu/LiRaFusion, an mmdet3d plugin) holds no band
evaluation, and the paper's wording of the protocol was not retrievable here, so we use the
usual construction: a band keeps the GT and the predictions whose xy centre distance from the
ego (the devkit's `ego_dist`) lies in [lo, hi), after the standard filters (so a class's own
range still caps a band: pedestrians in 30-50 m are those in 30-40 m). Filtering predictions by
the same band keeps a detection just across a band edge from counting as a false positive in one
band and a miss in the other only up to the 0.5-4 m matching radius; that edge effect is inherent.
Weather: samples of scenes whose description mentions rain (`Frame.is_rain`) vs the others.

In every subset a class with no GT is left out of mAP/NDS (EmptyClassPolicy.SKIP, reported as
NaN) instead of counting as AP 0: a band or the rain subset may simply not contain, say, a
trailer, and counting it as 0 would measure the data, not the detector.
"""

from __future__ import annotations

import enum
import math
from dataclasses import dataclass
from typing import Mapping, Sequence

from lirafusion.data.frame import Boxes, Frame
from lirafusion.eval.bike_racks import RackBoxes
from lirafusion.eval.config import TP_SHORT_NAMES, DetectionConfig, EmptyClassPolicy
from lirafusion.eval.detection_metrics import DetectionMetrics, compute_metrics
from lirafusion.eval.eval_set import EvalSet, GroundTruthSet, PredictionSet, build_eval_set

# LiRaFusion's distance bands, m from the ego in xy.
DISTANCE_BANDS: tuple[tuple[float, float], ...] = ((0.0, 20.0), (20.0, 30.0), (30.0, 50.0))


class Weather(enum.Enum):
    CLEAR = "clear"
    RAIN = "rain"


def band_name(lo: float, hi: float) -> str:
    return f"{lo:g}-{hi:g}m"


def distance_breakdown(
    es: EvalSet, config: DetectionConfig, bands: Sequence[tuple[float, float]] = DISTANCE_BANDS
) -> dict[str, DetectionMetrics]:
    config = config.with_empty_classes(EmptyClassPolicy.SKIP)
    es = es.filter(config)
    for lo, hi in bands:
        if not 0 <= lo < hi:
            raise ValueError(f"distance band ({lo}, {hi}) must satisfy 0 <= lo < hi")
    return {band_name(lo, hi): compute_metrics(es.within_band(lo, hi), config) for lo, hi in bands}


def weather_breakdown(es: EvalSet, config: DetectionConfig) -> dict[str, DetectionMetrics]:
    """Metrics of the clear and the rain samples (a condition with no sample is left out)."""
    config = config.with_empty_classes(EmptyClassPolicy.SKIP)
    es = es.filter(config)
    out = {}
    for weather, mask in ((Weather.CLEAR, ~es.samples.is_rain), (Weather.RAIN, es.samples.is_rain)):
        if mask.any():
            out[weather.value] = compute_metrics(es.subset(mask), config)
    return out


@dataclass
class Breakdown:
    overall: DetectionMetrics
    by_distance: dict[str, DetectionMetrics]
    by_weather: dict[str, DetectionMetrics]

    def to_dict(self) -> dict:
        return {
            "overall": self.overall.to_dict(),
            "by_distance": {k: v.to_dict() for k, v in self.by_distance.items()},
            "by_weather": {k: v.to_dict() for k, v in self.by_weather.items()},
        }

    def table(self) -> str:
        """One line per subset: samples, GT boxes, mAP, NDS, the five TP errors, AP per class."""
        classes = list(self.overall.label_aps)
        head = ["subset", "samples", "GT", "mAP", "NDS", *TP_SHORT_NAMES.values(), *classes]
        rows = [head]
        subsets = [("overall", self.overall), *self.by_distance.items(), *self.by_weather.items()]
        fmt = lambda x: "-" if x is None or (isinstance(x, float) and math.isnan(x)) else f"{x:.3f}"  # noqa: E731
        for name, m in subsets:
            aps = m.mean_dist_aps
            rows.append([name, str(m.num_samples), str(sum(m.num_gt.values())), fmt(m.mean_ap), fmt(m.nd_score),
                         *(fmt(v) for v in m.tp_errors.values()), *(fmt(aps[c]) for c in classes)])
        widths = [max(len(r[i]) for r in rows) for i in range(len(head))]
        return "\n".join("  ".join(c.rjust(w) for c, w in zip(r, widths)) for r in rows)


def breakdowns(
    frames_or_gt: Sequence[Frame] | GroundTruthSet | EvalSet,
    predictions: Mapping[str, Boxes] | PredictionSet | None = None,
    config: DetectionConfig | None = None,
    racks: Mapping[str, RackBoxes] | None = None,
    bands: Sequence[tuple[float, float]] = DISTANCE_BANDS,
) -> Breakdown:
    """Overall metrics (the official protocol) plus the distance and weather breakdowns, every subset over
    `config`'s classes (a model's own: `DetectionConfig.for_classes(model_config.classes)`)."""
    config = config or DetectionConfig.cvpr_2019()
    if isinstance(frames_or_gt, EvalSet):
        es = frames_or_gt.filter(config)
    else:
        if predictions is None:
            raise ValueError("breakdowns: predictions are required with frames or a GroundTruthSet")
        es = build_eval_set(frames_or_gt, predictions, config, racks)
    return Breakdown(compute_metrics(es, config), distance_breakdown(es, config, bands), weather_breakdown(es, config))

