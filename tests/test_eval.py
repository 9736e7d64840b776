"""Hand-computed cases of the chamfer AP protocol, prediction file reading and `scalablemap eval`."""

from __future__ import annotations

import json
import math
import subprocess
import sys

import numpy as np
import pytest

from scalablemap.evaluation import (
    PredictionFileError,
    chamfer_distances,
    evaluate,
    greedy_tpfp,
    pair_scores,
    read_predictions,
    resample_polylines,
    voc_area_ap,
)
from scalablemap.geometry import CAMERA_ORDER, nuscenes_rig


def line(x0, y0, x1, y1):
    return [[float(x0), float(y0)], [float(x1), float(y1)]]


def el(category, points, score=None, closed=False):
    d = {"category": category, "points": points, "closed": closed}
    if score is not None:
        d["score"] = score
    return d


SQUARE = [[0.0, 0.0], [4.0, 0.0], [4.0, 4.0], [0.0, 4.0], [0.0, 0.0]]


# ------------------------------------------------------------------------------------------------ building blocks


def test_resample_is_even_by_arc_length():
    pts = resample_polylines([np.array([[0.0, 0.0], [3.0, 0.0], [3.0, 4.0]])], n=8)[0]
    step = np.linalg.norm(np.diff(pts, axis=0), axis=1)
    # total length 7, 8 points -> 7 steps of 1 m; the step across the corner is a chord, shorter than 1 m.
    np.testing.assert_allclose(pts[0], [0, 0])
    np.testing.assert_allclose(pts[-1], [3, 4])
    np.testing.assert_allclose(pts[1], [1, 0])
    np.testing.assert_allclose(pts[4], [3, 1])
    assert step.max() == pytest.approx(1.0)


def test_resample_skips_zero_length_segments():
    a = resample_polylines([np.array([[0.0, 0.0], [1.0, 0.0], [1.0, 0.0], [2.0, 0.0]])], n=5)[0]
    np.testing.assert_allclose(a, [[0, 0], [0.5, 0], [1, 0], [1.5, 0], [2, 0]])


def test_chamfer_of_parallel_lines_is_the_offset():
    a = resample_polylines([np.array(line(0, 0, 10, 0))])
    b = resample_polylines([np.array(line(0, 0.75, 10, 0.75))])
    assert chamfer_distances(a, b)[0] == pytest.approx(0.75, abs=1e-12)


def test_prefilter_collinear_gap_scores_minus_100():
    """Spec example: GT over [0, 1] m, prediction over [1.01, 2] m: CD = (0.51 + 0.505) / 2 = 0.5075 m, a TP at
    1.0 m without the gate, but flat caps keep the 2 m buffers apart, so the pair is never tested and scores -100."""
    gt = resample_polylines([np.array(line(0, 0, 1, 0))])
    pred = resample_polylines([np.array(line(1.01, 0, 2, 0))])
    assert chamfer_distances(pred, gt)[0] == pytest.approx(0.5075, abs=1e-9)
    assert pair_scores(pred, gt)[0, 0] == -100.0
    r = evaluate({"s": [el("divider", line(0, 0, 1, 0))]}, {"s": [el("divider", line(1.01, 0, 2, 0), 0.9)]})
    assert r["AP"]["divider"] == {"0.5": 0.0, "1.0": 0.0, "1.5": 0.0, "mean": 0.0}
    # Overlapping along the line: the buffers intersect, so the pair is tested.
    pred2 = resample_polylines([np.array(line(0.5, 0, 1.5, 0))])
    assert pair_scores(pred2, gt)[0, 0] == pytest.approx(-chamfer_distances(pred2, gt)[0])
    assert pair_scores(pred2, gt)[0, 0] > -0.5


def test_prefilter_lateral_reach_is_four_metres():
    gt = resample_polylines([np.array(line(0, 0, 10, 0))])
    near = resample_polylines([np.array(line(0, 3.9, 10, 3.9))])
    far = resample_polylines([np.array(line(0, 4.1, 10, 4.1))])
    assert pair_scores(near, gt)[0, 0] == pytest.approx(-3.9)
    assert pair_scores(far, gt)[0, 0] == -100.0


def test_greedy_uses_best_gt_once_without_fallback():
    # Two predictions both closest to GT 0; the second could match GT 1 but the official rule gives no fallback.
    M = np.array([[-0.2, -0.9], [-0.3, -0.4]])
    tp = greedy_tpfp(M, np.array([0.9, 0.8]), thresholds=(0.5, 1.0))
    np.testing.assert_array_equal(tp, [[True, False], [True, False]])
    # Order is by score, not by index.
    tp = greedy_tpfp(M, np.array([0.1, 0.8]), thresholds=(0.5,))
    np.testing.assert_array_equal(tp, [[False, True]])


def test_voc_area_ap_by_hand():
    # TP, FP, TP with 2 GT: recall .5 .5 1, precision 1 .5 2/3 -> AP = .5 * 1 + .5 * 2/3.
    assert voc_area_ap(np.array([True, False, True]), 2) == pytest.approx(0.5 + 0.5 * 2 / 3)
    assert voc_area_ap(np.array([False, True]), 1) == pytest.approx(0.5)
    assert voc_area_ap(np.array([], dtype=bool), 3) == 0.0
    assert math.isnan(voc_area_ap(np.array([True]), 0))
    assert voc_area_ap(np.array([True, False, True]), 2, dtype=np.float32) == pytest.approx(5 / 6, abs=1e-6)


# ------------------------------------------------------------------------------------------------ evaluate()


def perfect_scene():
    return [
        el("divider", line(-20, 2, 20, 2)),
        el("divider", [[0, -3], [10, -3.5], [25, -5]]),
        el("ped_crossing", SQUARE, closed=True),
        el("boundary", line(-50, 8, 50, 8)),
    ]


def test_perfect_predictions_score_one():
    gts = {"a": perfect_scene(), "b": perfect_scene()[:2]}
    preds = {sid: [dict(e, score=0.5 + 0.01 * i) for i, e in enumerate(v)] for sid, v in gts.items()}
    r = evaluate(gts, preds)
    assert r["mAP"] == 1.0
    for name in ("divider", "ped_crossing", "boundary"):
        assert r["AP"][name] == {"0.5": 1.0, "1.0": 1.0, "1.5": 1.0, "mean": 1.0}
    assert r["samples"] == 2
    assert r["num_gt"] == {"divider": 4, "ped_crossing": 1, "boundary": 1}
    assert r["classes_without_gt"] == []


def test_lateral_offset_075_counts_at_1_and_15_only():
    gts = {"s": [el("divider", line(0, 0, 10, 0))]}
    preds = {"s": [el("divider", line(0, 0.75, 10, 0.75), 0.9)]}
    r = evaluate(gts, preds)
    assert r["AP"]["divider"]["0.5"] == 0.0
    assert r["AP"]["divider"]["1.0"] == 1.0
    assert r["AP"]["divider"]["1.5"] == 1.0
    assert r["AP"]["divider"]["mean"] == pytest.approx(2 / 3)
    assert r["mAP"] == pytest.approx(2 / 3)  # the only class with GT
    assert r["classes_without_gt"] == ["ped_crossing", "boundary"]
    assert math.isnan(r["AP"]["boundary"]["mean"])
    assert "no GT" in r["protocol"]


def test_duplicates_are_false_positives():
    gts = {"s": [el("divider", line(0, 0, 10, 0)), el("divider", line(0, 10, 10, 10))]}
    preds = {
        "s": [
            el("divider", line(0, 0, 10, 0), 0.9),
            el("divider", line(0, 0.1, 10, 0.1), 0.8),  # duplicate of the first: FP
            el("divider", line(0, 10, 10, 10), 0.7),
        ]
    }
    r = evaluate(gts, preds)
    # sorted TP, FP, TP over 2 GT -> AP = 0.5 * 1 + 0.5 * 2/3 at every threshold.
    for k in ("0.5", "1.0", "1.5", "mean"):
        assert r["AP"]["divider"][k] == pytest.approx(5 / 6)


def test_no_predictions_give_zero_and_missing_samples_count():
    gts = {"a": [el("divider", line(0, 0, 10, 0))], "b": [el("divider", line(0, 5, 10, 5))]}
    r = evaluate(gts, {})
    assert r["mAP"] == 0.0 and r["AP"]["divider"]["mean"] == 0.0
    r = evaluate(gts, {"a": [el("divider", line(0, 0, 10, 0), 0.9)]})  # b has none: recall 1/2
    assert r["AP"]["divider"]["mean"] == pytest.approx(0.5)


def test_predictions_without_gt_of_their_class_are_false_positives():
    gts = {"s": [el("divider", line(0, 0, 10, 0))]}
    preds = {"s": [el("boundary", line(0, 0, 10, 0), 0.99), el("divider", line(0, 0, 10, 0), 0.5)]}
    r = evaluate(gts, preds)
    assert r["AP"]["divider"]["mean"] == 1.0
    assert r["num_pred"] == {"divider": 1, "ped_crossing": 0, "boundary": 1}
    assert math.isnan(r["AP"]["boundary"]["mean"])


def test_false_positives_per_frame_count_confident_unmatched_predictions():
    gts = {"a": [el("divider", line(0, 0, 10, 0))], "b": []}
    preds = {
        "a": [
            el("divider", line(0, 0, 10, 0), 0.9),  # TP
            el("divider", line(0, 0.2, 10, 0.2), 0.8),  # duplicate: false
            el("divider", line(0, 8, 10, 8), 0.2),  # unmatched but below the confident score: not counted
            el("boundary", line(0, 3, 10, 3), 0.6),  # no boundary GT: false
        ],
        "b": [el("divider", line(0, 5, 10, 5), 0.31), el("divider", line(0, 9, 10, 9), 0.29)],  # one confident
    }
    fpf = evaluate(gts, preds)["false_per_frame"]
    assert fpf["divider"] == pytest.approx(2 / 2) and fpf["boundary"] == pytest.approx(1 / 2)
    assert fpf["ped_crossing"] == 0.0 and "0.3" in fpf["rule"] and "1.5 m" in fpf["rule"]


def test_closed_polygons():
    gts = {"s": [el("ped_crossing", SQUARE, closed=True)]}
    # Same ring without the repeated first point: closed=True appends it -> identical resampling.
    r = evaluate(gts, {"s": [el("ped_crossing", SQUARE[:-1], 0.9, closed=True)]})
    assert r["AP"]["ped_crossing"]["mean"] == 1.0
    # The open version misses the closing side x = 0: that quarter of the GT points is min(y, 4 - y) from the
    # prediction, 1 m on average, so CD ~ (0.25 + 0) / 2 = 0.125 m, plus the spacing mismatch of the resampled points
    # (12 m vs 16 m over 100 points).
    gt = resample_polylines([np.array(SQUARE)])
    open_ = resample_polylines([np.array(SQUARE[:-1])])
    assert 0.12 < chamfer_distances(open_, gt)[0] < 0.2
    # A ring shifted by 3 m along x: the vertical sides are 1-3 m apart, CD > 1.5 m -> FP everywhere.
    shifted = [[x + 3.0, y] for x, y in SQUARE]
    r = evaluate(gts, {"s": [el("ped_crossing", shifted, 0.9, closed=True)]})
    assert chamfer_distances(resample_polylines([np.array(shifted)]), gt)[0] > 1.5
    assert r["AP"]["ped_crossing"]["mean"] == 0.0


def test_gt_is_clipped_to_the_range_predictions_are_not():
    gts = {"s": [el("divider", line(50, 0, 70, 0))]}
    r = evaluate(gts, {"s": [el("divider", line(50, 0, 60, 0), 0.9)]}, x_range=(-60, 60))
    assert r["AP"]["divider"]["mean"] == 1.0
    # A prediction beyond the range is not clipped: its half past x = 60 is on average 5 m from the clipped GT,
    # so CD = (0 + 2.5) / 2 = 1.25 m: a TP at 1.5 m only.
    r = evaluate(gts, {"s": [el("divider", line(50, 0, 70, 0), 0.9)]}, x_range=(-60, 60))
    assert r["AP"]["divider"] == {"0.5": 0.0, "1.0": 0.0, "1.5": 1.0, "mean": pytest.approx(1 / 3)}
    # Closed ped crossings are clipped as polygons (the ring stays closed).
    ring = [[58, 0], [62, 0], [62, 2], [58, 2], [58, 0]]
    clipped = [[58, 0], [60, 0], [60, 2], [58, 2], [58, 0]]
    r = evaluate({"s": [el("ped_crossing", ring, closed=True)]}, {"s": [el("ped_crossing", clipped, 0.9, closed=True)]})
    assert r["AP"]["ped_crossing"]["0.5"] == 1.0


def test_bands_clip_to_abs_x():
    gts = {
        "s": [
            el("divider", line(10, 0, 50, 0)),  # spans both bands
            el("boundary", line(-45, 5, -35, 5)),  # behind the ego, 30-60 only
        ]
    }
    preds = {"s": [el("divider", line(10, 0, 50, 0), 0.9), el("boundary", line(-45, 5, -35, 5), 0.8)]}
    r = evaluate(gts, preds)
    assert r["bands"]["0-30"] == 1.0 and r["bands"]["30-60"] == 1.0
    assert r["band_AP"]["0-30"]["num_gt"] == {"divider": 1, "ped_crossing": 0, "boundary": 0}
    assert r["band_AP"]["30-60"]["num_gt"] == {"divider": 1, "ped_crossing": 0, "boundary": 1}
    # A prediction covering only the near half: perfect in 0-30, missing in 30-60.
    preds = {"s": [el("divider", line(10, 0, 30, 0), 0.9)]}
    r = evaluate({"s": gts["s"][:1]}, preds)
    assert r["bands"]["0-30"] == 1.0
    assert r["bands"]["30-60"] == 0.0
    # Nothing in a band -> NaN.
    r = evaluate({"s": [el("divider", line(-5, 0, 5, 0))]}, {})
    assert r["bands"]["0-30"] == 0.0 and math.isnan(r["bands"]["30-60"])


def test_unknown_sample_ids_are_an_error():
    with pytest.raises(ValueError, match="not in the ground truth"):
        evaluate({"a": []}, {"zz": []})


def test_invalid_elements_are_errors():
    with pytest.raises(ValueError, match="unknown category"):
        evaluate({"a": [el("lane", line(0, 0, 1, 0))]}, {})
    with pytest.raises(ValueError, match="NaN"):
        evaluate({"a": [el("divider", [[0, 0], [float("nan"), 1]])]}, {})
    # Predictions with fewer than 2 points are dropped (official behaviour).
    r = evaluate({"a": [el("divider", line(0, 0, 1, 0))]}, {"a": [el("divider", [[0, 0]], 0.5)]})
    assert r["num_pred"]["divider"] == 0


def test_many_samples_triplicated_predictions_cost_two_thirds_of_precision():
    """300 samples x 12 elements with 0.3 m noise: unique predictions score ~1 at 1.0/1.5 m; every prediction
    sent three times (same points) makes two of each three false positives, so AP falls to about a third."""
    rng = np.random.default_rng(0)
    gts, preds = {}, {}
    for i in range(300):
        g = []
        for k in range(12):
            x0, y0 = rng.uniform(-55, 45), rng.uniform(-14, 14)
            g.append(el(("divider", "ped_crossing", "boundary")[k % 3], line(x0, y0, x0 + 10, y0 + rng.normal())))
        gts[str(i)] = g
        preds[str(i)] = [
            dict(e, points=(np.asarray(e["points"]) + rng.normal(0, 0.3, (2, 2))).tolist(), score=float(rng.random()))
            for e in g
        ] * 3
    unique = evaluate(gts, {k: v[:12] for k, v in preds.items()})
    tripled = evaluate(gts, preds)
    for cls in ("divider", "ped_crossing", "boundary"):
        assert unique["AP"][cls]["1.5"] >= 0.99
        assert unique["AP"][cls]["0.5"] < unique["AP"][cls]["1.5"]  # 0.3 m noise fails some 0.5 m matches
        assert 0.30 <= tripled["AP"][cls]["1.5"] <= 0.36
    assert tripled["mAP"] == pytest.approx(unique["mAP"] / 3, abs=0.01)


# ------------------------------------------------------------------------------------------------ prediction files


def test_read_both_formats(tmp_path):
    fc = {
        "type": "FeatureCollection",
        "sample_id": "b",
        "frame": {"name": "ego"},
        "features": [
            {
                "type": "Feature",
                "geometry": {"type": "LineString", "coordinates": [[0, 0, 0], [1, 0, 0]]},
                "properties": {"category": "divider", "score": 0.5, "query_id": 3},
            },
            {
                "type": "Feature",
                "geometry": {"type": "Polygon", "coordinates": [SQUARE]},
                "properties": {"class": "ped_crossing", "score": 0.25},
            },
        ],
        "global": {"type": "FeatureCollection", "features": []},
    }
    elems = {"sample_id": "a", "elements": [{"category": "boundary", "score": 1, "points": [[0, 0], [2, 1]]}]}
    p = tmp_path / "p.jsonl"
    p.write_text(json.dumps(elems) + "\n\n" + json.dumps(fc) + "\n")
    out = read_predictions(p)
    assert out["a"] == [{"category": "boundary", "score": 1.0, "points": [[0.0, 0.0], [2.0, 1.0]], "closed": False}]
    assert out["b"][0] == {"category": "divider", "score": 0.5, "points": [[0.0, 0.0], [1.0, 0.0]], "closed": False}
    assert out["b"][1]["closed"] is True and out["b"][1]["category"] == "ped_crossing"
    assert out["b"][1]["points"] == SQUARE


@pytest.mark.parametrize(
    "line_text, where",
    [
        ("{not json", ":2: invalid JSON"),
        ('{"elements": []}', ":2: sample_id"),
        (
            '{"sample_id": "x", "elements": [{"category": "lane", "score": 1, "points": [[0,0],[1,1]]}]}',
            ":2: elements[0].category",
        ),
        (
            '{"sample_id": "x", "elements": [{"category": "divider", "score": 1.5, "points": [[0,0],[1,1]]}]}',
            ":2: elements[0].score",
        ),
        (
            '{"sample_id": "x", "elements": [{"category": "divider", "score": 1, "points": [[0,0]]}]}',
            ":2: elements[0].points",
        ),
        (
            '{"sample_id": "x", "elements": [{"category": "divider", "score": 1, "points": [[0,0],[1,"a"]]}]}',
            ":2: elements[0].points[1]",
        ),
        (
            '{"sample_id": "x", "features": [{"geometry": {"type": "Point", "coordinates": [0,0]}, '
            '"properties": {"category": "divider", "score": 1}}]}',
            ":2: features[0].geometry.type",
        ),
        (
            '{"sample_id": "x", "features": [{"geometry": {"type": "LineString", "coordinates": [[0,0],[1,1]]}, '
            '"properties": {"score": 1}}]}',
            ":2: features[0].properties.category",
        ),
        ('{"sample_id": "x", "frame": {"name": "global"}, "features": []}', ":2: frame.name"),
        ('{"sample_id": "a", "elements": []}', ":2: sample_id: 'a' repeats line 1"),
        ("[1, 2]", ":2: expected a JSON object"),
    ],
)
def test_malformed_lines_name_file_line_and_field(tmp_path, line_text, where):
    p = tmp_path / "bad.jsonl"
    p.write_text('{"sample_id": "a", "elements": []}\n' + line_text + "\n")
    with pytest.raises(PredictionFileError) as e:
        read_predictions(p)
    assert str(p) in str(e.value)
    assert where in str(e.value)


# ------------------------------------------------------------------------------------------------ the command


def make_dataset(root, scenes: dict, dataset_json: dict | None = None):
    rig = nuscenes_rig()["cameras"]
    root.mkdir(parents=True, exist_ok=True)
    with (root / "manifest.jsonl").open("w") as f:
        for sid, vectors in scenes.items():
            f.write(
                json.dumps(
                    {
                        "sample_id": sid,
                        "images": {c: f"{sid}/{c}.jpg" for c in CAMERA_ORDER},
                        "cameras": {c: rig[c] for c in CAMERA_ORDER},
                        "vectors": vectors,
                    }
                )
                + "\n"
            )
    if dataset_json is not None:
        (root / "dataset.json").write_text(json.dumps(dataset_json))
    return root


def run_cli(argv):
    from scalablemap.cli import main

    return main(["eval", *argv])


def test_cli_predictions_json_and_table(tmp_path, capsys):
    data = make_dataset(tmp_path / "ds", {"a": [el("divider", line(0, 0, 10, 0))], "b": perfect_scene()})
    preds = tmp_path / "p.jsonl"
    lines = [
        {"sample_id": "a", "elements": [el("divider", line(0, 0.75, 10, 0.75), 0.9)]},
        {"sample_id": "b", "elements": []},  # predicted, with nothing found
    ]
    preds.write_text("".join(json.dumps(x) + "\n" for x in lines))
    out = tmp_path / "m.json"
    assert run_cli(["--data", str(data), "--predictions", str(preds), "--json", str(out)]) == 0
    m = json.loads(out.read_text())
    assert set(m) >= {"mAP", "AP", "bands", "samples"}
    assert m["samples_without_predictions"] == 0 and m["scores"] == "fractions in [0, 1]"
    assert m["samples"] == 2
    assert set(m["AP"]) == {"divider", "ped_crossing", "boundary"}
    assert set(m["AP"]["divider"]) == {"0.5", "1.0", "1.5", "mean"}
    assert set(m["bands"]) == {"0-30", "30-60"}
    for cls in m["AP"].values():
        assert all(0.0 <= v <= 1.0 for v in cls.values())
    # 3 divider GT (1 in a, 2 in b), one TP at 1.0 m -> recall 1/3 at precision 1.
    assert m["AP"]["divider"]["0.5"] == 0.0 and m["AP"]["divider"]["1.0"] == pytest.approx(1 / 3)
    assert m["range_source"] == "default (long range)"
    text = capsys.readouterr().out
    assert "mAP" in text and "ego" in text and "divider" in text and "fractions, 0 to 1" in text
    row = next(t for t in text.splitlines() if t.startswith("divider"))
    assert row.split()[1:4] == ["0.0000", f"{1 / 3:.4f}", f"{m['AP']['divider']['1.5']:.4f}"]  # fractions, not %


def test_cli_range_from_dataset_json_and_nan_as_null(tmp_path):
    data = make_dataset(
        tmp_path / "ds", {"a": [el("divider", line(20, 0, 40, 0))]}, {"x_range": [-30, 30], "y_range": [-15, 15]}
    )
    preds = tmp_path / "p.jsonl"
    preds.write_text(json.dumps({"sample_id": "a", "elements": [el("divider", line(20, 0, 30, 0), 0.9)]}) + "\n")
    out = tmp_path / "m.json"
    assert run_cli(["--data", str(data), "--predictions", str(preds), "--json", str(out)]) == 0
    m = json.loads(out.read_text())
    assert m["x_range"] == [-30.0, 30.0] and m["range_source"] == "dataset.json"
    assert m["AP"]["divider"]["mean"] == 1.0  # GT clipped to x <= 30
    assert m["AP"]["boundary"]["mean"] is None and m["bands"]["30-60"] is None
    # --range overrides dataset.json: unclipped GT [20, 40] vs prediction [20, 30]: CD = 1.25 m.
    assert run_cli(["--data", str(data), "--predictions", str(preds), "--json", str(out), "--range", "long"]) == 0
    assert json.loads(out.read_text())["AP"]["divider"] == {
        "0.5": 0.0,
        "1.0": 0.0,
        "1.5": 1.0,
        "mean": pytest.approx(1 / 3),
    }


def test_cli_errors(tmp_path, capsys):
    data = make_dataset(tmp_path / "ds", {"a": []})
    preds = tmp_path / "p.jsonl"
    preds.write_text(json.dumps({"sample_id": "nope", "elements": []}) + "\n")
    assert run_cli(["--data", str(data), "--predictions", str(preds)]) == 2
    assert "not in" in capsys.readouterr().err
    preds.write_text('{"sample_id": "a", "elements": [{"category": "divider"}]}\n')
    assert run_cli(["--data", str(data), "--predictions", str(preds)]) == 2
    assert f"{preds}:1: elements[0].score" in capsys.readouterr().err
    assert run_cli(["--data", str(tmp_path / "missing"), "--predictions", str(preds)]) == 2


def test_eval_module_does_not_import_torch():
    code = "import sys, scalablemap.evaluation.cli, scalablemap.evaluation; print('torch' in sys.modules)"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "False"


def test_cli_checkpoint_runs_the_model(tmp_path, capsys):
    """--checkpoint runs the model over the dataset; its saved predictions scored with --predictions give the
    same metrics (one scoring path), and the model's own config supplies the range."""
    torch = pytest.importorskip("torch")
    from synth_util import make_synth

    from scalablemap.model.checkpoint import save_checkpoint
    from scalablemap.model.config import get_preset
    from scalablemap.model.network import build_model

    data = tmp_path / "data"
    make_synth(data, 2, 8)
    cfg = get_preset("nano").replace(
        name="tiny-eval",
        image_size=(64, 128),
        crop_top=16,
        bev_size=(16, 8),
        embed_dims=32,
        ffn_dims=64,
        mlp_topview=16,
        num_instances=6,
        backbone_width=8,
    )
    torch.manual_seed(0)
    model = build_model(cfg)[0]
    ckpt = tmp_path / "tiny.safetensors"
    save_checkpoint(ckpt, model, cfg)
    saved = tmp_path / "preds.jsonl"
    out_a = tmp_path / "a.json"
    assert (
        run_cli(
            [
                "--data",
                str(data),
                "--checkpoint",
                str(ckpt),
                "--score-threshold",
                "0.0",
                "--save-predictions",
                str(saved),
                "--json",
                str(out_a),
            ]
        )
        == 0
    )
    a = json.loads(out_a.read_text())
    assert a["samples"] == 2 and 0.0 <= a["mAP"] <= 1.0
    lines = [json.loads(x) for x in saved.read_text().splitlines()]
    assert len(lines) == 2 and all(len(x["elements"]) > 0 for x in lines)  # threshold 0: every top-k element
    for x in lines:
        for e in x["elements"]:
            pts = np.asarray(e["points"])
            assert pts.shape == (cfg.num_points, 2)
            assert (np.abs(pts[:, 0]) <= 60.0 + 1e-6).all() and (np.abs(pts[:, 1]) <= 15.0 + 1e-6).all()
    out_b = tmp_path / "b.json"
    assert run_cli(["--data", str(data), "--predictions", str(saved), "--json", str(out_b)]) == 0
    b = json.loads(out_b.read_text())
    assert b["mAP"] == pytest.approx(a["mAP"], abs=1e-12)
    assert b["AP"] == a["AP"] and b["bands"] == a["bands"]
    assert "mAP" in capsys.readouterr().out
    assert a["elements"] == "top k over query x class (the MapTR evaluation protocol)"
    assert b["elements"] == "as given (--predictions)"
    # --per-query scores the service's answer: each query once, with its best category
    saved_q, out_q = tmp_path / "per-query.jsonl", tmp_path / "q.json"
    args = ["--data", str(data), "--checkpoint", str(ckpt), "--score-threshold", "0.0", "--per-query"]
    assert run_cli([*args, "--save-predictions", str(saved_q), "--json", str(out_q)]) == 0
    q = json.loads(out_q.read_text())
    assert q["elements"] == "one per query, its best category (the service's answer)" and 0.0 <= q["mAP"] <= 1.0
    assert "elements: one per query" in capsys.readouterr().out
    for x, topk in zip((json.loads(x) for x in saved_q.read_text().splitlines()), lines):
        queries = [e["query_id"] for e in x["elements"]]
        assert sorted(queries) == list(range(cfg.num_instances))  # threshold 0: every query, once
        best = {e["query_id"]: e["score"] for e in topk["elements"][::-1]}  # the first (best) of each query wins
        assert {e["query_id"]: e["score"] for e in x["elements"]} == pytest.approx(best)
    assert len(lines[0]["elements"]) > cfg.num_instances  # the top-k rule scores some queries twice
    assert run_cli(["--data", str(data), "--predictions", str(saved), "--per-query"]) == 2
    assert "--per-query" in capsys.readouterr().err


# ------------------------------------------------------------------------------------------------ label folders


def _label_document(sid, elements, georeference=None):
    """A sample file as `scalablemap label` writes it: the service's profile, no trailing newline."""
    from scalablemap.formats.geojson import dumps, feature_collection

    els = [{**e, "query_id": i} for i, e in enumerate(elements)]
    doc = feature_collection(els, model_info={"preset": "nano"}, sample_id=sid, georeference=georeference)
    return dumps(doc)


def _label_folder(root, docs: dict):
    root.mkdir(parents=True)
    with (root / "index.jsonl").open("w") as index:
        for sid, body in docs.items():
            (root / f"{sid}.geojson").write_bytes(body)
            index.write(json.dumps({"sample_id": sid, "file": f"{sid}.geojson", "status": "ok"}) + "\n")
    return root


FOUR = {
    "s0": [el("divider", line(0, 0, 10, 0))],
    "s1": [el("boundary", line(-20, 5, 20, 5))],
    "s2": [el("divider", line(5, -3, 25, -3))],
    "s3": [el("boundary", line(-30, -8, 10, -8))],
}


def _perfect(sid):
    return [{**e, "score": 0.9} for e in FOUR[sid]]


@pytest.mark.parametrize("frame", ["ego", "wgs84"])
def test_eval_reads_a_label_folder_and_concatenated_files(tmp_path, capsys, frame):
    georef = None
    if frame == "wgs84":
        pytest.importorskip("pyproj")
        from scalablemap.geo import georeference

        pose = {"translation": [600.0, 1600.0, 0.0], "rotation": [0.7071068, 0.0, 0.0, 0.7071068]}
        georef = georeference(pose, location="boston-seaport")
    data = make_dataset(tmp_path / "ds", FOUR)
    labels = _label_folder(tmp_path / "labels", {sid: _label_document(sid, _perfect(sid), georef) for sid in FOUR})
    assert not (labels / "s0.geojson").read_bytes().endswith(b"\n")
    out = tmp_path / "m.json"
    assert run_cli(["--data", str(data), "--predictions", str(labels), "--json", str(out)]) == 0
    m = json.loads(out.read_text())
    assert m["samples"] == 4 and m["mAP"] == pytest.approx(1.0)  # WGS 84 files come back to ego metres
    # the same files concatenated (`cat labels/*.geojson > all.geojson`): no newline between the documents
    cat = tmp_path / "all.geojson"
    cat.write_bytes(b"".join((labels / f"{sid}.geojson").read_bytes() for sid in FOUR))
    assert run_cli(["--data", str(data), "--predictions", str(cat), "--json", str(out)]) == 0
    assert json.loads(out.read_text())["mAP"] == pytest.approx(1.0)
    capsys.readouterr()


def test_missing_predictions_are_an_error_unless_allowed(tmp_path, capsys):
    data = make_dataset(tmp_path / "ds", FOUR)
    labels = _label_folder(tmp_path / "labels", {"s1": _label_document("s1", _perfect("s1"))})
    (labels / "failures.jsonl").write_text("".join(json.dumps({"sample_id": s}) + "\n" for s in ("s0", "s2")))
    assert run_cli(["--data", str(data), "--predictions", str(labels)]) == 2
    err = capsys.readouterr().err
    assert "3 of the 4 samples" in err and "1 have one" in err and "--allow-missing" in err and "Traceback" not in err
    assert "failures.jsonl records 2 failed samples" in err
    out = tmp_path / "m.json"
    assert run_cli(["--data", str(data), "--predictions", str(labels), "--allow-missing", "--json", str(out)]) == 0
    cap = capsys.readouterr()
    assert "3 of 4 samples have no prediction" in cap.err
    assert "1 samples scored; 3 of the dataset's 4 had no prediction" in cap.out
    m = json.loads(out.read_text())
    # only s1 is scored (its boundary found): the missing samples' dividers are not counted as misses
    assert m["samples"] == 1 and m["samples_without_predictions"] == 3
    assert m["AP"]["boundary"]["mean"] == pytest.approx(1.0) and m["num_gt"]["divider"] == 0
    empty = _label_folder(tmp_path / "none", {})
    assert run_cli(["--data", str(data), "--predictions", str(empty), "--allow-missing"]) == 2
    assert "no labelled samples" in capsys.readouterr().err


def test_label_folder_with_a_broken_file_names_it(tmp_path, capsys):
    data = make_dataset(tmp_path / "ds", FOUR)
    docs = {sid: _label_document(sid, _perfect(sid)) for sid in FOUR}
    docs["s2"] = b'{"type": "FeatureCollection", "features": [{"type": "Feature"'
    labels = _label_folder(tmp_path / "labels", docs)
    assert run_cli(["--data", str(data), "--predictions", str(labels)]) == 2
    err = capsys.readouterr().err
    assert str(labels / "s2.geojson") in err and "Traceback" not in err
    assert run_cli(["--data", str(data), "--predictions", str(tmp_path / "nope")]) == 2
    assert "--predictions" in capsys.readouterr().err
