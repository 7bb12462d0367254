"""One-to-one matching of object queries to ground-truth boxes (DETR's Hungarian assigner, as FUTR3D sets it).

Cost of query q for box k = `cls_weight` x focal classification cost (Deformable DETR's `FocalLossCost`:
the focal loss of q's logit for k's class as a positive minus it as a negative) + `reg_weight` x the L1
distance between q's predicted box code and k's, over the code's first `reg_dims` values (FUTR3D's
`BBox3DL1Cost` on cx cy cz log-l log-w log-h sin cos: velocity is left out of the matching). The
minimum-cost matching is `scipy.optimize.linear_sum_assignment` (docs/design.md §1 "Neck and heads").
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import torch
from scipy.optimize import linear_sum_assignment

# mmdet's FocalLossCost: eps inside the logs; non-finite costs clipped as FUTR3D's assigner does.
FOCAL_COST_EPS = 1e-12
COST_CLIP = 100.0


@dataclass
class Assignment:
    """Matched pairs of one frame: query_index[i] is matched to gt_index[i] (int64, on the CPU)."""

    query_index: torch.Tensor
    gt_index: torch.Tensor

    def __len__(self) -> int:
        return len(self.query_index)


def linear_assignment(cost: torch.Tensor | np.ndarray) -> Assignment:
    """Minimum-cost matching of the rows (queries) and columns (boxes) of a (Q, K) cost matrix: min(Q, K)
    pairs, each row and column used at most once. Any shape works, 0 boxes included (no pairs)."""
    c = cost.detach().float().cpu().numpy() if isinstance(cost, torch.Tensor) else np.asarray(cost, dtype=np.float64)
    if c.ndim != 2:
        raise ValueError(f"linear_assignment needs a (queries, boxes) matrix, got shape {c.shape}")
    if c.size == 0:
        empty = torch.zeros(0, dtype=torch.long)
        return Assignment(empty, empty.clone())
    if not np.isfinite(c).all():
        raise ValueError("linear_assignment: the cost matrix holds NaN/Inf")
    rows, cols = linear_sum_assignment(c)
    return Assignment(torch.from_numpy(rows.astype(np.int64)), torch.from_numpy(cols.astype(np.int64)))


def focal_cost(logits: torch.Tensor, labels: torch.Tensor, alpha: float, gamma: float) -> torch.Tensor:
    """(..., Q, C) class logits, (K,) class channels -> (..., Q, K) focal classification cost (unweighted)."""
    p = logits.float().sigmoid()
    neg = -(1 - p + FOCAL_COST_EPS).log() * (1 - alpha) * p.pow(gamma)
    pos = -(p + FOCAL_COST_EPS).log() * alpha * (1 - p).pow(gamma)
    return (pos - neg)[..., labels]


def l1_cost(pred: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    """(..., Q, D) predicted codes, (K, D) target codes -> (..., Q, K) L1 distances."""
    return (pred.float().unsqueeze(-2) - target.float()).abs().sum(-1)


class HungarianAssigner:
    """Focal class cost + L1 box cost, minimised by the Hungarian algorithm; FUTR3D's weights by default."""

    def __init__(self, cls_weight: float = 2.0, reg_weight: float = 0.25, alpha: float = 0.25, gamma: float = 2.0,
                 reg_dims: int = 8):
        self.cls_weight, self.reg_weight = float(cls_weight), float(reg_weight)
        self.alpha, self.gamma, self.reg_dims = float(alpha), float(gamma), int(reg_dims)

    @torch.no_grad()
    def cost(self, logits: torch.Tensor, boxes: torch.Tensor, gt_labels: torch.Tensor, gt_codes: torch.Tensor) -> torch.Tensor:
        """logits (..., Q, C), boxes (..., Q, D) -> (..., Q, K) matching cost against K boxes of classes
        `gt_labels` (channels of the logits) and codes `gt_codes` (K, D)."""
        if len(gt_labels) != len(gt_codes):
            raise ValueError(f"{len(gt_labels)} box labels for {len(gt_codes)} box codes")
        labels = gt_labels.to(logits.device)
        cls = focal_cost(logits, labels, self.alpha, self.gamma)
        d = self.reg_dims
        reg = l1_cost(boxes[..., :d], gt_codes[:, :d].to(boxes.device))
        cost = self.cls_weight * cls + self.reg_weight * reg
        return torch.nan_to_num(cost, nan=COST_CLIP, posinf=COST_CLIP, neginf=-COST_CLIP)

    def assign(self, logits: torch.Tensor, boxes: torch.Tensor, gt_labels: torch.Tensor, gt_codes: torch.Tensor) -> Assignment:
        """One frame: logits (Q, C), boxes (Q, D) -> the matched (query, box) pairs."""
        return linear_assignment(self.cost(logits, boxes, gt_labels, gt_codes))

    def assign_all(self, costs: torch.Tensor | Sequence[torch.Tensor]) -> list[Assignment]:
        """Several (Q, K) cost matrices (e.g. one per decoder layer) -> one Assignment each; one copy to the CPU."""
        if isinstance(costs, torch.Tensor):
            stacked = costs.detach().float().cpu()
            return [linear_assignment(c) for c in stacked]
        return [linear_assignment(c) for c in costs]


__all__ = ["Assignment", "HungarianAssigner", "focal_cost", "l1_cost", "linear_assignment"]
