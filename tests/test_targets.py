"""HSMR ground truth, permutation orders, clipping and per-layer sub-indexing."""

import numpy as np
import pytest
import torch

from scalablemap.model import hsmr
from scalablemap.model.config import get_preset
from scalablemap.model.targets import build_targets, clip_vectors, layer_indices, layer_targets
from scalablemap.schema import VectorElement

torch.set_num_threads(1)
CFG = get_preset("nano")


def _on_polyline(pts, line, atol=1e-6):
    """Every point of pts lies on the polyline `line`."""
    line = np.asarray(line, float)
    for p in pts:
        best = np.inf
        for a, b in zip(line[:-1], line[1:]):
            ab = b - a
            t = np.clip((p - a) @ ab / max(ab @ ab, 1e-12), 0, 1)
            best = min(best, np.linalg.norm(p - (a + t * ab)))
        if best > atol:
            return False
    return True


# ---------------------------------------------------------------- RDP and allocation


def test_rdp_drops_collinear_and_small_noise_keeps_corners():
    line = np.array([[0, 0], [1, 0.01], [2, -0.02], [5, 0], [5, 3], [5.03, 4], [5, 6]], float)
    keep = hsmr.rdp_mask(line, 0.05)
    assert keep.tolist() == [True, False, False, True, False, False, True]
    # above the tolerance a vertex is kept
    keep = hsmr.rdp_mask(np.array([[0, 0], [1, 0.2], [2, 0]], float), 0.05)
    assert keep.tolist() == [True, True, True]


def test_rdp_closed_ring_keeps_all_corners():
    ring = np.array([[0, 0], [0, 2], [1, 2], [2, 2], [2, 0], [0, 0]], float)
    assert hsmr.rdp(ring, 0.05).tolist() == [[0, 0], [0, 2], [2, 2], [2, 0], [0, 0]]


@pytest.mark.parametrize("n", [0, 1, 3, 7, 14])
def test_allocation_sums_to_n(n):
    rng = np.random.default_rng(n)
    for _ in range(20):
        r = rng.random(rng.integers(1, 8))
        r = r / (r.sum() + 1e-5)
        k = hsmr.allocate_points(r, n)
        assert k.sum() == n and (k >= 0).all()


def test_allocation_hand_cases():
    assert hsmr.allocate_points([0.5, 0.25, 0.25], 4).tolist() == [2, 1, 1]
    # floor gives [1, 1], the remaining point goes to the larger ratio
    assert hsmr.allocate_points([0.6, 0.4], 3).tolist() == [2, 1]
    # official scoring: r until a segment's first extra point (so seg 0 wins although floor gave it 1 already),
    # then r / (k + 1): 0.5 / 3 < 0.3
    assert hsmr.allocate_points([0.5, 0.3, 0.2], 2).tolist() == [2, 0, 0]
    assert hsmr.allocate_points([0.5, 0.3, 0.2], 3).tolist() == [2, 1, 0]


# ---------------------------------------------------------------- HSMR


L_SHAPE = np.array([[0, 0], [2, 0], [4, 0], [10, 0], [10, 3], [10, 5]], float)  # RDP keeps (0,0),(10,0),(10,5)


@pytest.mark.parametrize("F", [2, 3, 4, 5, 9, 17, 25, 40])
def test_hsmr_keeps_simplified_vertices_any_density(F):
    pts, flags, closed = hsmr.hsmr_points(L_SHAPE, F, 0.05)
    assert pts.shape == (F, 2) and flags.shape == (F,) and not closed
    assert flags[0] and flags[-1]
    kept = hsmr.rdp(L_SHAPE, 0.05)
    assert len(kept) == 3
    if F >= 3:
        assert flags.sum() == 3
        for v in kept:  # every RDP vertex is among the flagged points
            assert np.min(np.linalg.norm(pts[flags] - v, axis=1)) < 1e-9
    assert _on_polyline(pts, L_SHAPE)
    # added points are spread by length: the long first segment (10 m) gets about twice the short one (5 m)
    n_first = int((pts[~flags][:, 1] < 1e-9).sum())
    assert n_first >= (F - 3) - n_first


def test_hsmr_noisy_curve_flags_near_rdp_vertices():
    x = np.linspace(0, 20, 41)
    line = np.stack([x, 0.02 * (x > 10) * (x - 10) ** 2], 1)  # straight, then a parabola
    pts, flags, _ = hsmr.hsmr_points(line, 17, 0.05)
    kept = hsmr.rdp(line, 0.05)
    assert 3 <= len(kept) <= 17
    assert flags.sum() == len(kept)
    # OD-17 (default): flagged points drift a little along the curve, within a few cm
    assert np.abs(pts[flags] - kept).max() < 0.1
    # the "simplified" variant puts them exactly on the RDP vertices
    pts2, flags2, _ = hsmr.hsmr_points(line, 17, 0.05, interpolate_on="simplified")
    np.testing.assert_allclose(pts2[flags2], kept, atol=1e-9)


def test_hsmr_two_vertex_and_many_vertex_cases():
    pts, flags, _ = hsmr.hsmr_points([[0, 0], [16, 0]], 17, 0.05)
    np.testing.assert_allclose(pts[:, 0], np.arange(17))
    assert flags.tolist() == [True] + [False] * 15 + [True]
    zig = np.stack([np.arange(30.0), (np.arange(30) % 2) * 1.0], 1)  # 30 RDP vertices > F
    pts, flags, _ = hsmr.hsmr_points(zig, 9, 0.05)
    assert flags.all() and pts.shape == (9, 2)
    seg = np.linalg.norm(np.diff(pts, axis=0), axis=1)
    assert _on_polyline(pts, zig)
    assert seg.std() < 0.5  # evenly spaced by arc length (up to the corners)


def test_hsmr_closed_ring():
    ring = np.array([[0, 0], [0, 4], [2, 4], [2, 0], [0, 0]], float)
    pts, flags, closed = hsmr.hsmr_points(ring, 17, 0.05)
    assert closed
    np.testing.assert_allclose(pts[0], pts[-1])
    assert flags.sum() == 5
    for v in ring[:-1]:
        assert np.min(np.linalg.norm(pts[flags] - v, axis=1)) < 1e-9


def test_uniform_points_all_original():
    pts, flags, closed = hsmr.uniform_points(L_SHAPE, 16)
    assert flags.all() and not closed
    np.testing.assert_allclose(np.linalg.norm(np.diff(pts, axis=0), axis=1).sum(), 15.0, atol=1e-3)


# ---------------------------------------------------------------- orders


def test_open_orders_forward_and_reversed():
    pts, flags, _ = hsmr.hsmr_points(L_SHAPE, 17, 0.05)
    orders, oflags, mask = hsmr.permutation_orders(pts, flags, False)
    assert orders.shape == (32, 17, 2) and mask.sum() == 2 and mask[:2].all()
    np.testing.assert_allclose(orders[1], pts[::-1])
    assert oflags[1].tolist() == flags[::-1].tolist()
    assert (orders[2:] == hsmr.ORDER_PAD).all() and not oflags[2:].any()


def test_closed_orders_all_starts_both_orientations():
    ring = np.array([[0, 0], [0, 4], [2, 4], [2, 0], [0, 0]], float)
    pts, flags, _ = hsmr.hsmr_points(ring, 9, 0.05)
    orders, oflags, mask = hsmr.permutation_orders(pts, flags, True)
    assert orders.shape == (16, 9, 2) and mask.all()
    np.testing.assert_allclose(orders[0], pts)
    np.testing.assert_allclose(orders[8], pts[::-1])  # reversed orientation, same start
    U = pts[:-1]
    for s in range(8):
        np.testing.assert_allclose(orders[s, :-1], np.roll(U, -s, axis=0))
        np.testing.assert_allclose(orders[8 + s, :-1], np.roll(pts[::-1][:-1], -s, axis=0))
    np.testing.assert_allclose(orders[:, 0], orders[:, -1])  # every order is a closed ring
    assert oflags[:, 0].all() and oflags[:, -1].all()  # start and closing flags forced (OD-20)
    assert len({tuple(map(tuple, o.round(6))) for o in orders}) == 16


# ---------------------------------------------------------------- build_targets and clipping


def test_build_targets_shapes_and_clipping():
    vecs = [
        {"category": "divider", "points": [[-80, 0], [80, 0]]},  # clipped at x = +-60
        {"category": "boundary", "points": [[0, 10], [0, 20], [5, 20], [5, 10]]},  # leaves and re-enters
        {"category": "ped_crossing", "points": [[55, -2], [55, 2], [65, 2], [65, -2], [55, -2]], "closed": True},
        VectorElement(category="boundary", points=[(0, 0), (0, 5), (5, 5), (5, 0), (0, 0)], closed=True),
        {"category": "divider", "points": [[100, 0], [110, 0]]},  # fully outside: dropped
    ]
    t = build_targets(vecs, CFG)
    G, F = 5, CFG.num_points
    assert t["labels"].tolist() == [0, 2, 2, 1, 2]
    assert t["points"].shape == (G, F, 2) and t["points"].dtype == torch.float32
    assert t["flags"].shape == (G, F) and t["orders"].shape == (G, 2 * (F - 1), F, 2)
    assert t["order_mask"].shape == (G, 2 * (F - 1)) and t["order_flags"].shape == (G, 2 * (F - 1), F)
    assert t["closed"].tolist() == [False, False, False, True, True]
    p = t["points"]
    assert (p[..., 0].abs() <= 60 + 1e-4).all() and (p[..., 1].abs() <= 15 + 1e-4).all()
    assert sorted([p[0, 0, 0].item(), p[0, -1, 0].item()]) == pytest.approx([-60, 60])
    ped = p[3]
    torch.testing.assert_close(ped[0], ped[-1])
    assert ped[:, 0].max().item() == pytest.approx(60.0) and ped[:, 0].min().item() == pytest.approx(55.0)
    assert t["order_mask"][:3].sum(1).tolist() == [2, 2, 2]
    assert t["order_mask"][3:].all()


def test_clip_ped_crossing_is_clockwise_closed_polygon():
    ccw = [[0, 0], [4, 0], [4, 3], [0, 3], [0, 0]]
    ((label, ring, closed),) = clip_vectors(
        [{"category": "ped_crossing", "points": ccw, "closed": True}], CFG.x_range, CFG.y_range, CFG.classes
    )
    assert label == 1 and closed
    x, y = ring[:, 0], ring[:, 1]
    signed_area = 0.5 * np.sum(x[:-1] * y[1:] - x[1:] * y[:-1])
    assert signed_area < 0  # clockwise


def test_build_targets_empty_and_errors():
    t = build_targets([], CFG)
    assert t["labels"].shape == (0,) and t["orders"].shape == (0, 32, 17, 2)
    with pytest.raises(ValueError):
        build_targets([{"category": "lane", "points": [[0, 0], [1, 0]]}], CFG)


def test_build_targets_without_hsmr_flags_all():
    t = build_targets([{"category": "divider", "points": [[0, 0], [10, 0], [10, 5]]}], CFG.replace(use_hsmr=False))
    assert t["flags"].all()


def test_layer_indices_official_and_general():
    assert layer_indices(3, 17).tolist() == [0, 8, 16]
    assert layer_indices(5, 17).tolist() == [0, 4, 8, 12, 16]
    assert layer_indices(9, 17).tolist() == list(range(0, 17, 2))
    assert layer_indices(17, 17).tolist() == list(range(17))
    assert layer_indices(7, 25).tolist() == list(range(0, 25, 4))
    with pytest.raises(ValueError):
        layer_indices(18, 17)


def test_layer_targets_subindex():
    t = build_targets([{"category": "divider", "points": [[0, 0], [10, 0], [10, 5]]}], CFG)
    lt = layer_targets(t, 5)
    assert lt["orders"].shape == (1, 32, 5, 2)
    torch.testing.assert_close(lt["orders"][0, 0], t["points"][0, [0, 4, 8, 12, 16]])
    assert lt["num_flags"][0, 0].item() == 3


def test_clip_boundary_ring_crossing_the_edge_becomes_one_open_line():
    ring = [[50, -5], [70, -5], [70, 5], [50, 5], [50, -5]]  # starts inside, crosses x = 60 twice
    out = clip_vectors(
        [{"category": "boundary", "points": ring, "closed": True}], CFG.x_range, CFG.y_range, CFG.classes
    )
    assert len(out) == 1
    _, line, closed = out[0]
    assert not closed
    assert sorted(map(tuple, line[[0, -1]].round(6).tolist())) == [(60.0, -5.0), (60.0, 5.0)]
    assert np.isclose(np.linalg.norm(np.diff(line, axis=0), axis=1).sum(), 30.0)


def test_clip_ped_crossing_split_into_two_polygons():
    # a U-shaped crossing whose base lies outside the range: two closed instances inside
    u = [[55, -4], [65, -4], [65, 4], [55, 4], [55, 2], [62, 2], [62, -2], [55, -2], [55, -4]]
    out = clip_vectors(
        [{"category": "ped_crossing", "points": u, "closed": True}], CFG.x_range, CFG.y_range, CFG.classes
    )
    assert len(out) == 2 and all(c for _, _, c in out)
    for _, ring, _ in out:
        assert ring[:, 0].max() <= 60 + 1e-9
        np.testing.assert_allclose(ring[0], ring[-1])
