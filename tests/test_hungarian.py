"""The Hungarian assigner: the minimum-cost matching of brute force, rectangular both ways, no boxes."""

from __future__ import annotations

import itertools

import numpy as np
import pytest
import torch

from lirafusion.model.hungarian import HungarianAssigner, focal_cost, l1_cost, linear_assignment


def _brute_force(cost: np.ndarray) -> tuple[float, set[tuple[int, int]]]:
    """Minimum total cost over every one-to-one matching of min(Q, K) pairs, and its pairs."""
    q, k = cost.shape
    best, pairs = np.inf, set()
    if q >= k:
        for rows in itertools.permutations(range(q), k):
            total = cost[list(rows), list(range(k))].sum()
            if total < best:
                best, pairs = total, set(zip(rows, range(k)))
    else:
        for cols in itertools.permutations(range(k), q):
            total = cost[list(range(q)), list(cols)].sum()
            if total < best:
                best, pairs = total, set(zip(range(q), cols))
    return best, pairs


@pytest.mark.parametrize("shape", [(1, 1), (3, 3), (5, 2), (6, 4), (2, 5), (3, 6), (4, 1), (1, 4)])
def test_linear_assignment_equals_brute_force(shape):
    rng = np.random.default_rng(sum(shape))
    for _ in range(5):
        cost = rng.normal(size=shape)
        got = linear_assignment(torch.from_numpy(cost))
        best, pairs = _brute_force(cost)
        assert len(got) == min(shape)
        assert len(set(got.query_index.tolist())) == len(got) and len(set(got.gt_index.tolist())) == len(got)
        got_pairs = set(zip(got.query_index.tolist(), got.gt_index.tolist()))
        assert cost[got.query_index.numpy(), got.gt_index.numpy()].sum() == pytest.approx(best, abs=1e-5)
        assert got_pairs == pairs  # random costs: the optimum is unique
        assert got.query_index.dtype == torch.long and got.gt_index.dtype == torch.long


def test_no_boxes_gives_no_pairs_and_bad_costs_are_refused():
    assigner = HungarianAssigner()
    logits, boxes = torch.randn(7, 3), torch.randn(7, 10)
    got = assigner.assign(logits, boxes, torch.zeros(0, dtype=torch.long), torch.zeros(0, 10))
    assert len(got) == 0 and got.query_index.shape == (0,)
    assert len(linear_assignment(torch.zeros(0, 0))) == 0
    with pytest.raises(ValueError, match="NaN"):
        linear_assignment(torch.tensor([[0.0, float("nan")]]))
    with pytest.raises(ValueError, match="matrix"):
        linear_assignment(torch.zeros(3))


def test_cost_is_weighted_focal_plus_l1_without_velocity():
    torch.manual_seed(0)
    q, c, k = 6, 4, 3
    logits, boxes = torch.randn(q, c), torch.randn(q, 10)
    labels, codes = torch.tensor([0, 2, 2]), torch.randn(k, 10)
    assigner = HungarianAssigner(cls_weight=2.0, reg_weight=0.25, alpha=0.25, gamma=2.0)
    cost = assigner.cost(logits, boxes, labels, codes)
    p = logits.sigmoid()
    for i in range(q):
        for j in range(k):
            pi = p[i, labels[j]]
            focal = -torch.log(pi) * 0.25 * (1 - pi) ** 2 + torch.log(1 - pi) * 0.75 * pi ** 2
            want = 2.0 * focal + 0.25 * (boxes[i, :8] - codes[j, :8]).abs().sum()
            assert float(cost[i, j]) == pytest.approx(float(want), rel=1e-5, abs=1e-6)
    # Velocity (code columns 8, 9) is not part of the matching: NaN there changes nothing.
    codes_nan = codes.clone()
    codes_nan[:, 8:] = float("nan")
    assert torch.equal(assigner.cost(logits, boxes, labels, codes_nan), cost)
    # Batched over decoder layers: the same matrices as one call per layer.
    stacked = assigner.cost(torch.stack([logits, -logits]), torch.stack([boxes, boxes * 2]), labels, codes)
    assert torch.allclose(stacked[1], assigner.cost(-logits, boxes * 2, labels, codes))
    assert [len(a) for a in assigner.assign_all(stacked)] == [k, k]
    assert focal_cost(logits, labels, 0.25, 2.0).shape == (q, k) and l1_cost(boxes, codes).shape == (q, k)


def test_matching_prefers_the_right_query_for_each_box():
    # Query 3 predicts box 0 and query 1 box 1, each with a confident right class: they are matched.
    logits = torch.full((5, 2), -4.0)
    logits[3, 0] = logits[1, 1] = 4.0
    codes = torch.tensor([[10.0, 5.0, 0, 1, 0.5, 0.4, 0, 1, 0, 0], [-3.0, 2.0, -1, 0.2, 0.1, 0.6, 1, 0, 0, 0]])
    boxes = torch.randn(5, 10) * 5
    boxes[3], boxes[1] = codes[0] + 0.1, codes[1] - 0.1
    got = HungarianAssigner().assign(logits, boxes, torch.tensor([0, 1]), codes)
    assert dict(zip(got.gt_index.tolist(), got.query_index.tolist())) == {0: 3, 1: 1}
