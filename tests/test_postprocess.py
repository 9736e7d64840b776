"""PostProcess: one element per query (the service's answer) or the top k over instances x classes (the MapTR
evaluation rule), class scores, thresholds, decay, de-normalisation, closed rings only for the closed categories
(open polylines keep their decoded points)."""

import math

import numpy as np
import pytest
import torch

from scalablemap.model.config import get_preset
from scalablemap.model.postprocess import PostProcess, decayed_threshold

CFG = get_preset("paper-r50-long")  # x in [-60, 60], y in [-15, 15]


def _logit(p):
    return math.log(p / (1 - p))


def _outputs():
    B, N, C, P = 2, 4, 3, 5
    logits = torch.full((B, N, C), _logit(0.01))
    logits[0, 0, 0] = _logit(0.9)  # divider
    logits[0, 1, 1] = _logit(0.6)  # ped crossing
    logits[0, 2, 2] = _logit(0.3)  # boundary whose ends lie within 1 m: still an open polyline
    logits[0, 2, 0] = _logit(0.2)  # the same query again with another label (OD-26)
    logits[0, 3, 2] = _logit(0.05)  # below the default threshold
    points = torch.zeros(B, N, P, 2)
    points[..., 0] = torch.linspace(0, 1, P)  # u: x from -60 to 60
    points[..., 1] = 0.5  # v: y = 0
    # query 2: a small ring (first and last within 1 m)
    ring = torch.tensor([[0.5, 0.5], [0.52, 0.5], [0.52, 0.6], [0.5, 0.6], [0.502, 0.505]])
    points[0, 2] = ring
    return {"pred_logits": logits, "pred_points": points}


def test_topk_threshold_and_sorting():
    res = PostProcess(CFG)(_outputs(), mode="topk")
    assert len(res) == 2
    r0 = res[0]
    assert [e["category"] for e in r0] == ["divider", "ped_crossing", "boundary", "divider"]
    assert [e["query_id"] for e in r0] == [0, 1, 2, 2]
    np.testing.assert_allclose([e["score"] for e in r0], [0.9, 0.6, 0.3, 0.2], rtol=1e-5)
    assert res[1] == []  # everything at 0.01 < 0.1
    # explicit threshold and max_elements
    r = PostProcess(CFG)(_outputs(), score_threshold=0.5, mode="topk")[0]
    assert [e["score"] for e in r] == pytest.approx([0.9, 0.6], rel=1e-5)
    r = PostProcess(CFG)(_outputs(), max_elements=2, score_threshold=0.0, mode="topk")[0]
    assert len(r) == 2 and r[0]["query_id"] == 0
    r = PostProcess(CFG)(_outputs(), score_threshold=0.0, mode="topk")[1]
    assert len(r) == 12  # N * C with a zero threshold, ties in input order
    assert [(e["query_id"], e["category"]) for e in r[:3]] == [(0, "divider"), (0, "ped_crossing"), (0, "boundary")]


def test_one_element_per_query_is_the_default():
    """Each query once, with its best category and score, every class's score beside it; the query that is
    also a 0.2 divider (a second element under the top-k rule) comes once, as the 0.3 boundary."""
    post = PostProcess(CFG)
    r0 = post(_outputs())[0]
    assert [(e["query_id"], e["category"]) for e in r0] == [(0, "divider"), (1, "ped_crossing"), (2, "boundary")]
    np.testing.assert_allclose([e["score"] for e in r0], [0.9, 0.6, 0.3], rtol=1e-5)
    cs = r0[2]["class_scores"]
    assert list(cs) == list(CFG.classes) and cs["boundary"] == r0[2]["score"]
    assert cs["divider"] == pytest.approx(0.2, rel=1e-5) and cs["ped_crossing"] == pytest.approx(0.01, rel=1e-4)
    assert all(e["score"] == max(e["class_scores"].values()) for e in r0)
    everything = post(_outputs(), score_threshold=0.0)
    assert [len(r) for r in everything] == [4, 4]  # N queries, not N x C elements
    assert [e["query_id"] for e in everything[1]] == [0, 1, 2, 3]  # equal scores: query order, first class
    assert {e["category"] for e in everything[1]} == {CFG.classes[0]}
    assert len(post(_outputs(), score_threshold=0.0, max_elements=2)[0]) == 2
    assert [e["query_id"] for e in post(_outputs(), score_threshold=0.5)[0]] == [0, 1]
    topk = post(_outputs(), mode="topk")[0]
    assert topk[-1]["class_scores"] == r0[2]["class_scores"]  # the top-k rule carries them too
    with pytest.raises(ValueError, match="mode must be one of"):
        post(_outputs(), mode="dedupe")


def test_denormalisation_and_closed_rings():
    r0 = PostProcess(CFG)(_outputs())[0]
    div = r0[0]["points"]
    assert div.shape == (5, 2) and div.dtype == np.float64
    np.testing.assert_allclose(div[:, 0], [-60, -30, 0, 30, 60], atol=1e-4)
    np.testing.assert_allclose(div[:, 1], 0.0, atol=1e-5)
    assert r0[0]["closed"] is False
    ped = r0[1]
    assert ped["closed"] is True and np.array_equal(ped["points"][0], ped["points"][-1])  # class rule
    ring = r0[2]
    np.testing.assert_allclose(ring["points"][2], [0.02 * 120 + 0.0, 0.1 * 30 + 0.0], atol=1e-4)


def test_open_polylines_keep_their_decoded_points():
    """A boundary (and a divider) whose first and last points lie within 1 m stays open with its last point as
    decoded; only the ped crossing (a closed category) has its ring closed."""
    out = _outputs()
    out["pred_logits"][0, 2, 0] = _logit(0.25)  # the near-ring query as a divider too
    res = PostProcess(CFG)(out, mode="topk")[0]
    expected_last = np.array([0.502 * 120 - 60, 0.505 * 30 - 15])
    for e in res:
        if e["query_id"] != 2:
            continue
        assert e["category"] in ("boundary", "divider")
        assert e["closed"] is False
        np.testing.assert_allclose(e["points"][-1], expected_last, atol=1e-4)  # not snapped to the first point
        assert not np.array_equal(e["points"][-1], e["points"][0])
    assert {e["category"] for e in res if e["query_id"] == 2} == {"boundary", "divider"}
    assert [e["closed"] for e in res] == [e["category"] == "ped_crossing" for e in res]


def test_threshold_decay_official():
    out = _outputs()
    out["pred_logits"][1, 2, 1] = _logit(0.05)
    r = PostProcess(CFG)(out, decay=True)[1]
    # 0.1 * 0.9^k first drops below 0.05 at k = 7 (0.0478): only the 0.05 element passes
    assert [(e["query_id"], e["category"]) for e in r] == [(2, "ped_crossing")]
    assert PostProcess(CFG)(out)[1] == []  # the service default: no decay, empty is valid
    # nothing above 0.01 -> keep everything
    assert decayed_threshold(torch.tensor([0.005, 0.001]), 0.1) == float("-inf")
    assert decayed_threshold(torch.tensor([0.5]), 0.1) == 0.1
