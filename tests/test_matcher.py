"""Hungarian matcher: batched == per-sample, empty GT, order invariance, optimality."""

import itertools

import numpy as np
import torch

from scalablemap.model.config import get_preset
from scalablemap.model.matcher import HungarianMatcher, order_point_cost
from scalablemap.model.targets import build_targets, normalize

torch.set_num_threads(1)
CFG = get_preset("nano")
ROAD = [
    {"category": "divider", "points": [[-40, 0], [0, 1], [40, 0]]},
    {"category": "ped_crossing", "points": [[10, -3], [10, 3], [14, 3], [14, -3], [10, -3]], "closed": True},
    {"category": "boundary", "points": [[-50, -14], [-20, -10], [0, -10.5], [30, -12]]},
    {"category": "boundary", "points": [[-50, 14], [50, 13]]},
]


def _outputs(B, N, P, seed=0):
    g = torch.Generator().manual_seed(seed)
    return {"pred_logits": torch.randn(B, N, 3, generator=g), "pred_points": torch.rand(B, N, P, 2, generator=g)}


def test_batched_equals_per_sample():
    targets = [build_targets(ROAD, CFG), build_targets([], CFG), build_targets(ROAD[1:3], CFG)]
    matcher = HungarianMatcher(CFG)
    for P in (3, 9, 17):
        out = _outputs(3, 10, P, seed=P)
        batched = matcher(out, targets)
        for b in range(3):
            single = matcher({k: v[b : b + 1] for k, v in out.items()}, [targets[b]])[0]
            for x, y in zip(batched[b], single):
                assert torch.equal(x, y)
        assert [len(r) for r, _, _ in batched] == [4, 0, 2]


def test_empty_ground_truth():
    matcher = HungarianMatcher(CFG)
    res = matcher(_outputs(2, 5, 17), [build_targets([], CFG)] * 2)
    assert len(res) == 2
    for r in res:
        assert all(x.shape == (0,) and x.dtype == torch.long for x in r)


def _norm(t):
    return normalize(t, CFG.x_range, CFG.y_range)


def test_reversed_and_shifted_gt_match_at_zero_cost():
    t = build_targets(ROAD[:2], CFG)  # an open divider and a closed crossing
    orders = _norm(t["orders"])
    div, ped = _norm(t["points"][0]), _norm(t["points"][1])
    U = ped[:-1]
    shifted = torch.cat([U.roll(-5, 0), U.roll(-5, 0)[:1]])
    rev = ped.flip(0)
    rev_shifted = torch.cat([rev[:-1].roll(-3, 0), rev[:-1].roll(-3, 0)[:1]])
    preds = torch.stack([div, div.flip(0), ped, shifted, rev, rev_shifted])  # (6, 17, 2)
    cost, order_idx = order_point_cost(preds, orders, t["order_mask"])
    gt_of = [0, 0, 1, 1, 1, 1]
    for k, g in enumerate(gt_of):
        assert cost[k, g].item() < 1e-5
        assert cost[k, 1 - g].item() > 0.1
    assert order_idx[0, 0].item() == 0 and order_idx[1, 0].item() == 1
    assert order_idx[2, 1].item() == 0 and order_idx[3, 1].item() == 5
    assert order_idx[4, 1].item() == 16  # reversed orientation, same start (F - 1)
    assert order_idx[5, 1].item() == 16 + 3


def test_matcher_finds_shifted_predictions_among_noise():
    t = build_targets(ROAD, CFG)
    out = _outputs(1, 8, 17, seed=1)
    out["pred_logits"][:] = -3.0
    ped = _norm(t["points"][1])
    U = ped.flip(0)[:-1].roll(-7, 0)
    out["pred_points"][0, 5] = torch.cat([U, U[:1]])  # reversed and shifted crossing in query 5
    out["pred_points"][0, 2] = _norm(t["points"][0]).flip(0)  # reversed divider in query 2
    pred_idx, gt_idx, order_idx = HungarianMatcher(CFG)(out, [t])[0]
    pairs = dict(zip(gt_idx.tolist(), zip(pred_idx.tolist(), order_idx.tolist())))
    assert pairs[1] == (5, 16 + 7)
    assert pairs[0] == (2, 1)


def test_assignment_is_optimal_against_brute_force():
    t = build_targets(ROAD, CFG)
    out = _outputs(1, 6, 5, seed=3)
    m = HungarianMatcher(CFG)
    pred_idx, gt_idx, _ = m(out, [t])[0]
    # brute force over the same cost
    from scalablemap.model.matcher import focal_class_cost
    from scalablemap.model.targets import layer_targets

    lt = layer_targets(t, 5)
    c_pts, _ = order_point_cost(out["pred_points"][0], _norm(lt["orders"]), lt["order_mask"])
    C = 2.0 * focal_class_cost(out["pred_logits"][0], t["labels"]) + 5.0 * c_pts  # (6, 4)
    best = min(sum(C[p, g].item() for g, p in enumerate(perm)) for perm in itertools.permutations(range(6), 4))
    got = sum(C[p, g].item() for p, g in zip(pred_idx.tolist(), gt_idx.tolist()))
    assert np.isclose(got, best, atol=1e-4)
    assert sorted(gt_idx.tolist()) == [0, 1, 2, 3]


def test_nan_predictions_do_not_crash():
    t = build_targets(ROAD, CFG)
    out = _outputs(1, 6, 17)
    out["pred_points"][0, 0] = float("nan")
    pred_idx, _, _ = HungarianMatcher(CFG)(out, [t])[0]
    assert len(pred_idx) == 4
