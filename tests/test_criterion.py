"""SetCriterion: perfect predictions, empty GT, gradient sanity, dynamic added-vertex targets, term names."""

import pytest
import torch

from scalablemap.model.config import get_preset
from scalablemap.model.criterion import SetCriterion, dynamic_targets
from scalablemap.model.matcher import HungarianMatcher
from scalablemap.model.targets import build_targets, layer_targets, normalize

torch.set_num_threads(1)
CFG = get_preset("nano")
N = 6
# straight-edged GT (no curve), so HSMR's added points lie exactly on the simplified edges
ROAD = [
    {"category": "divider", "points": [[-40, 0], [0, 2], [40, 2]]},
    {"category": "ped_crossing", "points": [[10, -3], [10, 3], [14, 3], [14, -3], [10, -3]], "closed": True},
    {"category": "boundary", "points": [[-50, -14], [-20, -10], [30, -12]]},
]


def _norm(t):
    return normalize(t, CFG.x_range, CFG.y_range)


def _perfect_layer(targets, P, B):
    """Queries 0..G-1 of every sample hold the GT in a non-trivial order (reversed / shifted), others noise."""
    g = torch.Generator().manual_seed(P)
    logits = torch.full((B, N, 3), -12.0)
    points = torch.rand(B, N, P, 2, generator=g)
    for b, t in enumerate(targets):
        lt = layer_targets(t, P)
        for i, label in enumerate(t["labels"].tolist()):
            logits[b, i, label] = 12.0
            o = 3 if t["closed"][i] else 1  # closed: shifted by 3; open: reversed
            points[b, i] = _norm(lt["orders"][i, o])
    return {"pred_logits": logits.requires_grad_(), "pred_points": points.requires_grad_()}


def _outputs(layers, drivable_logits=None):
    out = dict(layers[-1])
    out["aux_outputs"] = layers[:-1]
    out["drivable_logits"] = drivable_logits
    return out


def test_perfect_prediction_gives_zero_vertex_and_edge_losses():
    targets = [build_targets(ROAD, CFG), build_targets(ROAD[1:], CFG)]
    layers = [_perfect_layer(targets, P, 2) for P in CFG.points_schedule]
    total, terms = SetCriterion(CFG)(_outputs(layers), targets)
    assert len(terms) == 4 * len(CFG.points_schedule)
    for i in range(len(CFG.points_schedule)):
        for name in ("pts", "dir", "angle"):
            assert terms[f"l{i}.{name}"].item() == pytest.approx(0.0, abs=1e-4), f"l{i}.{name}"
        assert terms[f"l{i}.cls"].item() < 1e-6
    assert torch.isfinite(total)


def test_perfect_prediction_zero_for_curved_gt_in_uniform_ablation():
    # use_hsmr=False: every point is flagged, so the targets are plain fixed points, also on a curve
    cfg = CFG.replace(use_hsmr=False)
    curve = [{"category": "divider", "points": [[x, 0.01 * x * x] for x in range(-30, 31, 3)]}]
    targets = [build_targets(curve, cfg)]
    layers = [_perfect_layer(targets, P, 1) for P in cfg.points_schedule]
    _, terms = SetCriterion(cfg)(_outputs(layers), targets)
    assert max(v.item() for k, v in terms.items() if not k.endswith("cls")) < 1e-4


def test_empty_ground_truth_loss_and_backward():
    targets = [build_targets([], CFG), build_targets([], CFG)]
    layers = [_perfect_layer(targets, P, 2) for P in CFG.points_schedule]
    layers[-1]["pred_logits"] = torch.randn(2, N, 3, requires_grad=True)
    dl = torch.randn(2, 2, *CFG.bev_size, requires_grad=True)
    drivable = torch.randint(0, 2, (2, *CFG.bev_size))
    total, terms = SetCriterion(CFG)(_outputs(layers, dl), targets, drivable)
    assert torch.isfinite(total) and terms["l5.cls"].item() > 0
    assert terms["l5.pts"].item() == 0 and terms["l5.dir"].item() == 0
    total.backward()
    assert layers[-1]["pred_logits"].grad is not None and dl.grad is not None


def test_term_names_and_drivable():
    targets = [build_targets(ROAD, CFG)]
    layers = [_perfect_layer(targets, P, 1) for P in CFG.points_schedule]
    dl = torch.zeros(1, 2, *CFG.bev_size)
    drivable = torch.zeros(1, *CFG.bev_size, dtype=torch.long)
    _, terms = SetCriterion(CFG)(_outputs(layers, dl), targets, drivable)
    expected = {f"l{i}.{n}" for i in range(6) for n in ("cls", "pts", "dir", "angle")} | {"drivable"}
    assert set(terms) == expected
    # focal loss at p = 0.5: class 0 target 1 (alpha .25), class 1 target 0 (.75): 0.25 * ln2 * (1/4) on average
    import math

    assert terms["drivable"].item() == pytest.approx(5.0 * 0.5 * (0.25 + 0.75) * math.log(2) * 0.25, rel=1e-4)
    _, terms = SetCriterion(CFG)(_outputs(layers, dl), targets, None)
    assert "drivable" not in terms


def test_loss_decreases_toward_gt_and_gradient_descent_works():
    targets = [build_targets(ROAD, CFG)]
    crit = SetCriterion(CFG)
    perfect = _perfect_layer(targets, 17, 1)
    gt_pts = perfect["pred_points"].detach()
    noise = 0.05 * torch.randn(gt_pts.shape, generator=torch.Generator().manual_seed(0))
    logits = perfect["pred_logits"].detach()

    def pts_loss(alpha):
        out = {"pred_logits": logits, "pred_points": (gt_pts + alpha * noise).clamp(0, 1)}
        _, terms = crit(out, targets)
        return terms["l0.pts"].item() + terms["l0.dir"].item()

    losses = [pts_loss(a) for a in (1.0, 0.5, 0.1)]
    assert losses[0] > losses[1] > losses[2]

    pts = (gt_pts + noise).clamp(0, 1).requires_grad_()
    lg = torch.zeros_like(logits).requires_grad_()
    opt = torch.optim.SGD([pts, lg], lr=0.01)
    first = None
    for _ in range(15):
        total, _ = crit({"pred_logits": lg, "pred_points": pts}, targets)
        first = total.item() if first is None else first
        opt.zero_grad()
        total.backward()
        opt.step()
    assert total.item() < 0.8 * first


def test_nan_terms_are_zeroed():
    targets = [build_targets(ROAD, CFG)]
    out = _perfect_layer(targets, 17, 1)
    out["pred_points"] = out["pred_points"].detach().clone()
    out["pred_points"][0, 0] = float("nan")
    _, terms = SetCriterion(CFG)(out, targets)
    assert all(torch.isfinite(v) for v in terms.values())


# ---------------------------------------------------------------- dynamic added-vertex target


def _seg_case():
    # control points (0,0) -> (10,0) -> (10,10), added points 1,2 on segment 0 and 4 on segment 1
    target = torch.tensor([[[0.0, 0], [10 / 3, 0], [20 / 3, 0], [10, 0], [10, 5], [10, 10]]])
    flags = torch.tensor([[True, False, False, True, False, True]])
    return target, flags


def test_dynamic_target_slides_added_points_onto_the_edge():
    target, flags = _seg_case()
    pred = torch.tensor([[[0.5, 0.3], [7.0, 1.0], [2.0, -1.0], [10.2, 0.1], [9.0, 3.0], [10, 9]]])
    out = dynamic_targets(target, flags, pred, torch.tensor([True]))
    # original vertices pinned
    torch.testing.assert_close(out[0, [0, 3, 5]], target[0, [0, 3, 5]])
    # added: projections onto the edge, sorted along it (2.0 then 7.0)
    torch.testing.assert_close(out[0, 1], torch.tensor([2.0, 0.0]), atol=1e-4, rtol=0)
    torch.testing.assert_close(out[0, 2], torch.tensor([7.0, 0.0]), atol=1e-4, rtol=0)
    torch.testing.assert_close(out[0, 4], torch.tensor([10.0, 3.0]), atol=1e-4, rtol=0)
    # not applied -> the default target
    torch.testing.assert_close(dynamic_targets(target, flags, pred, torch.tensor([False])), target)


def test_dynamic_target_falls_back_to_uniform_when_outside():
    target, flags = _seg_case()
    pred = target.clone()
    pred[0, 2] = torch.tensor([12.0, 0.5])  # t > 1: segment 0 is not free
    out = dynamic_targets(target, flags, pred, torch.tensor([True]))
    torch.testing.assert_close(out[0, 1:3], target[0, 1:3])  # uniform = 1/3, 2/3
    torch.testing.assert_close(out[0, 4], target[0, 4])


def test_legacy_inside_test_only_slides_on_x_up_y_down_segments():
    target, flags = _seg_case()  # segment 0 runs +x with constant y: never "inside" under the legacy test
    pred = target.clone()
    pred[0, 1, 0] = 2.0
    fixed = dynamic_targets(target, flags, pred, torch.tensor([True]))
    legacy = dynamic_targets(target, flags, pred, torch.tensor([True]), legacy_inside_test=True)
    assert fixed[0, 1, 0].item() == pytest.approx(2.0, abs=1e-4)
    torch.testing.assert_close(legacy[0, 1], target[0, 1])
    # a segment with x increasing and y decreasing does slide under the legacy test
    t2 = torch.tensor([[[0.0, 0], [5, -5], [10, -10]]])
    f2 = torch.tensor([[True, False, True]])
    p2 = torch.tensor([[[0.0, 0], [3.0, -3.2], [10, -10]]])
    legacy = dynamic_targets(t2, f2, p2, torch.tensor([True]), legacy_inside_test=True)
    torch.testing.assert_close(legacy[0, 1], torch.tensor([3.1, -3.1]), atol=1e-4, rtol=0)


def test_added_vertex_moving_along_edge_costs_nothing_in_pts():
    # an added vertex displaced ALONG its GT edge is not penalised (the paper's lambda_p term), off the edge it is
    t = build_targets([{"category": "divider", "points": [[-40, 0], [0, 0.5], [40, 0]]}], CFG)
    crit = SetCriterion(CFG)
    perfect = _perfect_layer([t], 17, 1)
    pts0 = perfect["pred_points"].detach()
    flags = layer_targets(t, 17)["order_flags"][0, 1]
    k = int((~flags).nonzero()[3])
    along = pts0.clone()
    along[0, 0, k] = 0.7 * pts0[0, 0, k] + 0.3 * pts0[0, 0, k + 1]  # neighbours on the same straight edge
    off = pts0.clone()
    off[0, 0, k, 1] += 0.01
    base = {"pred_logits": perfect["pred_logits"].detach()}
    _, t_along = crit({**base, "pred_points": along}, [t])
    _, t_off = crit({**base, "pred_points": off}, [t])
    assert t_along["l0.pts"].item() < 1e-4
    assert t_off["l0.pts"].item() > 0.04


def test_matcher_shared_and_batched_criterion_consistent():
    targets = [build_targets(ROAD, CFG), build_targets(ROAD[:1], CFG)]
    layers = [_perfect_layer(targets, P, 2) for P in CFG.points_schedule]
    crit = SetCriterion(CFG, HungarianMatcher(CFG))
    total, terms = crit(_outputs(layers), targets)
    assert torch.isfinite(total)
    assert total.item() == pytest.approx(sum(v.item() for v in terms.values()), rel=1e-5)
