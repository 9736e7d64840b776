"""Pictures: BEV orientation (forward up, left left), colours, GT side by side, camera projection with near-plane
clipping, the nuScenes display layout, render_bev_png and `scalablemap render`."""

from __future__ import annotations

import io
import json
import subprocess
import sys

import numpy as np
import pytest
from PIL import Image

from scalablemap.cli import main as cli_main
from scalablemap.client import MapPrediction
from scalablemap.client._manifest import find_sample, resolve_image_paths
from scalablemap.client.render import (
    COLOURS,
    auto_ranges,
    project_polyline,
    render_bev,
    render_bev_png,
    render_cameras,
    render_figure,
)
from scalablemap.client.testing import fake_prediction, write_synthetic_manifest
from scalablemap.geometry import nuscenes_rig


def _size(path) -> tuple[int, int]:
    with Image.open(path) as im:
        return im.size


def _doc(elements, **extra):
    feats = []
    for cat, pts, closed in elements:
        geom = {"type": "Polygon", "coordinates": [pts]} if closed else {"type": "LineString", "coordinates": pts}
        feats.append({"type": "Feature", "geometry": geom, "properties": {"category": cat, "score": 0.9}})
    return {"type": "FeatureCollection", "features": feats, **extra}


def _mask(img: Image.Image, colour, tol=30) -> np.ndarray:
    a = np.asarray(img.convert("RGB")).astype(int)
    return np.abs(a - np.array(colour)).sum(-1) < tol


def _panel_box(img: Image.Image):
    """Bounding box of the plot: where the light grid lines are (rows/cols with many grid pixels)."""
    grid = _mask(img, (222, 222, 222), tol=8)
    rows = np.where(grid.sum(1) > 20)[0]
    cols = np.where(grid.sum(0) > 20)[0]
    return rows.min(), rows.max(), cols.min(), cols.max()


def test_forward_is_up_and_left_is_left():
    # a divider far ahead on the left, a boundary behind on the right
    doc = _doc([("divider", [[20, 10], [25, 10]], False), ("boundary", [[-25, -10], [-20, -10]], False)])
    img = render_bev(doc, x_range=(-30, 30), y_range=(-15, 15), size=300)
    red, green = _mask(img, COLOURS["divider"]), _mask(img, COLOURS["boundary"])
    r0, r1, c0, c1 = _panel_box(img)
    ry, rx = np.nonzero(red[r0:r1, c0:c1])
    gy, gx = np.nonzero(green[r0:r1, c0:c1])
    h, w = r1 - r0, c1 - c0
    assert ry.mean() < h / 3 and rx.mean() < w / 3  # ahead -> top, left -> left
    assert gy.mean() > 2 * h / 3 and gx.mean() > 2 * w / 3  # behind -> bottom, right -> right
    # metric: x = 20..25 m of a 60 m range, 300 px tall -> rows 25..50 of the plot
    assert ry.min() == pytest.approx(25, abs=4) and ry.max() == pytest.approx(50, abs=4)


def test_colours_ego_car_grid_and_title():
    doc = fake_prediction("s1")
    img = render_bev(doc, size=400)
    for cat in ("divider", "ped_crossing", "boundary"):
        assert _mask(img, COLOURS[cat]).sum() > 50, cat
    assert _mask(img, (90, 90, 90), tol=5).sum() > 10  # the ego car
    assert _mask(img, (250, 200, 0), tol=10).sum() > 2  # its nose
    assert img.height > 400 and img.width < img.height  # 120 m x 30 m, true aspect


def test_ground_truth_side_by_side_and_score_filter(tmp_path):
    m = write_synthetic_manifest(tmp_path, 1)
    s = find_sample(m, line_no=1)
    single = render_bev(fake_prediction(s.sample_id), size=300)
    both = render_bev(fake_prediction(s.sample_id), ground_truth=s, size=300)
    assert both.width > 1.8 * single.width  # (the narrower single panel wraps its header onto more lines)
    doc = _doc([("divider", [[0, 0], [10, 0]], False)])  # score 0.9
    legend_only = _mask(render_bev(_doc([]), size=200), COLOURS["divider"]).sum()
    hidden = _mask(render_bev(doc, score_threshold=0.95, size=200), COLOURS["divider"]).sum()
    shown = _mask(render_bev(doc, score_threshold=0.5, size=200), COLOURS["divider"]).sum()
    assert hidden == legend_only and shown > legend_only + 20


@pytest.mark.parametrize(
    "points, expected",
    [
        ([[1, 1], [-2, 3]], ((-30, 30), (-15, 15))),
        ([[55, 1], [-2, 3]], ((-60, 60), (-15, 15))),
        ([[75, 1], [-2, 23]], ((-80, 80), (-30, 30))),
        ([], ((-30, 30), (-15, 15))),
    ],
)
def test_auto_ranges(points, expected):
    els = [("divider", np.asarray(points, float).reshape(-1, 2), False, 1.0)] if points else []
    assert auto_ranges([els]) == expected


def test_model_ranges_are_used():
    doc = _doc([("divider", [[0, 0], [1, 0]], False)], model={"x_range": [-60, 60], "y_range": [-15, 15]})
    tall = render_bev(doc, size=240)
    short = render_bev(_doc([("divider", [[0, 0], [1, 0]], False)]), size=240)
    # same plot height: 120 m -> 2 px/m -> 60 px wide; auto 60 m -> 4 px/m -> 120 px wide
    assert short.width - tall.width == 60


def test_render_bev_png_is_stable_api():
    png = render_bev_png(fake_prediction("x"))
    assert png[:8] == b"\x89PNG\r\n\x1a\n"
    assert Image.open(io.BytesIO(png)).size == render_bev(fake_prediction("x")).size
    assert render_bev_png(fake_prediction("x"), size=200) != png


# --- projection ----------------------------------------------------------------------------------------------------
RIG = nuscenes_rig()
FRONT = RIG["cameras"]["CAM_FRONT"]


def test_projection_matches_reference_pixel():
    (piece,) = project_polyline(
        np.array([[10.0, 0.0], [10.0, 0.001]]), FRONT["intrinsics"], FRONT["sensor2ego"], (1600, 900)
    )
    assert tuple(piece[0]) == pytest.approx((825.70, 714.71), abs=0.05)


def test_points_behind_the_camera_are_never_drawn():
    # entirely behind CAM_FRONT (x < 1.7 m, the camera's position): nothing
    assert (
        project_polyline(np.array([[-20.0, -3.0], [0.0, 3.0]]), FRONT["intrinsics"], FRONT["sensor2ego"], (1600, 900))
        == []
    )
    # crossing the camera plane: only the part in front, every pixel inside the image
    segs = project_polyline(
        np.array([[-30.0, 0.5], [30.0, 0.5]]), FRONT["intrinsics"], FRONT["sensor2ego"], (1600, 900)
    )
    assert segs
    pts = np.concatenate(segs)
    assert np.isfinite(pts).all()
    assert (pts[:, 0] >= -1e-6).all() and (pts[:, 0] <= 1600 + 1e-6).all()
    assert (pts[:, 1] >= -1e-6).all() and (pts[:, 1] <= 900 + 1e-6).all()
    # a mirrored point behind (x = -10) would land in the image without the clip: check we do not draw it
    behind = project_polyline(
        np.array([[-10.0, 0.0], [-10.5, 0.0]]), FRONT["intrinsics"], FRONT["sensor2ego"], (1600, 900)
    )
    assert behind == []


def test_render_cameras_layout_and_overlay(tmp_path):
    m = write_synthetic_manifest(tmp_path, 1, image_size=(320, 180))
    s = find_sample(m, line_no=1)
    images = resolve_image_paths(s, m)
    grid = render_cameras(fake_prediction(s.sample_id), images, s.calibration(), tile_width=200)
    th = round(180 * 200 / 320)
    assert grid.size == (3 * 200 + 4, 2 * th + 2)
    a = np.asarray(grid)
    top, bottom = a[:th], a[th + 2 :]
    # FRONT (top middle) sees the crossing ahead in blue; BACK (bottom middle) does not
    assert _mask(Image.fromarray(top[:, 202:402]), COLOURS["ped_crossing"], 60).sum() > 20
    assert _mask(Image.fromarray(bottom[:, 202:402]), COLOURS["ped_crossing"], 60).sum() == 0
    # dividers run behind the car too: red in the BACK tile
    assert _mask(Image.fromarray(bottom[:, 202:402]), COLOURS["divider"], 60).sum() > 20
    fig = render_figure(fake_prediction(s.sample_id), images=images, calibration=s.calibration(), ground_truth=s)
    assert fig.width > grid.width


def test_prediction_render_method(tmp_path):
    pred = MapPrediction.from_geojson(fake_prediction("z"))
    png = pred.render()
    assert png[:4] == b"\x89PNG"
    out = tmp_path / "p.png"
    assert pred.render(out, size=200) is None and _size(out)[1] > 200


# --- the command ---------------------------------------------------------------------------------------------------
def test_render_cli(tmp_path):
    m = write_synthetic_manifest(tmp_path / "ds", 3, image_size=(320, 180))
    pred_file = tmp_path / "p.geojson"
    pred_file.write_text(json.dumps(fake_prediction("sample-0001")))
    out = tmp_path / "o.png"
    assert cli_main(["render", "--prediction", str(pred_file), "--out", str(out)]) == 0
    bev_only = _size(out)
    assert (
        cli_main(["render", "--prediction", str(pred_file), "--sample", str(m), "--ground-truth", "--out", str(out)])
        == 0
    )  # sample id from the prediction
    full = _size(out)
    assert full[0] > 3 * 300 and full[0] > bev_only[0]
    assert cli_main(["render", "--prediction", str(pred_file), "--sample", f"{m}:2", "--out", str(out)]) == 0
    assert (
        cli_main(
            [
                "render",
                "--prediction",
                str(pred_file),
                "--sample",
                str(m.parent),
                "--sample-id",
                "sample-0002",
                "--no-cameras",
                "--ground-truth",
                "--out",
                str(out),
            ]
        )
        == 0
    )


@pytest.mark.parametrize(
    "args, msg",
    [
        (["--sample", "{m}:99"], "no line 99"),
        (["--sample", "{m}", "--sample-id", "nope"], "no sample_id"),
        (["--ground-truth"], "needs --sample"),
        (["--sample", "{d}/missing"], "no manifest"),
    ],
)
def test_render_cli_errors(tmp_path, capsys, args, msg):
    m = write_synthetic_manifest(tmp_path / "ds", 2)
    pred_file = tmp_path / "p.geojson"
    pred_file.write_text(json.dumps(fake_prediction("sample-0001")))
    args = [a.format(m=m, d=tmp_path) for a in args]
    assert cli_main(["render", "--prediction", str(pred_file), *args, "--out", str(tmp_path / "o.png")]) == 2
    assert msg in capsys.readouterr().err


def test_render_cli_bad_prediction(tmp_path, capsys):
    bad = tmp_path / "bad.geojson"
    bad.write_text('{"type": "Feature"}')
    assert cli_main(["render", "--prediction", str(bad), "--out", str(tmp_path / "o.png")]) == 2
    assert "FeatureCollection" in capsys.readouterr().err


def test_rendering_does_not_need_matplotlib():
    code = (
        "import sys, tempfile; from scalablemap.client.render import render_bev_png, render_cameras; "
        "from scalablemap.client.testing import fake_prediction, write_synthetic_manifest; "
        "from scalablemap.client._manifest import find_sample, resolve_image_paths; "
        "render_bev_png(fake_prediction('a')); m = write_synthetic_manifest(tempfile.mkdtemp(), 1); "
        "s = find_sample(m, line_no=1); render_cameras(fake_prediction('a'), resolve_image_paths(s, m), "
        "s.calibration()); "
        "assert 'matplotlib' not in sys.modules and 'torch' not in sys.modules"
    )
    subprocess.run([sys.executable, "-c", code], check=True, timeout=60)


def test_render_cli_draws_a_wgs84_file_like_its_ego_original(tmp_path):
    """`scalablemap render` takes a `--crs wgs84` label file: it is converted back to the ego frame with the
    georeference the file records, so the picture is the ego file's (pixel for pixel)."""
    pytest.importorskip("pyproj")
    from scalablemap.formats.geojson import to_wgs84
    from scalablemap.geo import georeference

    ego = fake_prediction("sample-0001")
    pose = {"translation": [420.0, 1337.0, 0.0], "rotation": [0.8, 0.0, 0.0, 0.6]}
    wgs = to_wgs84(ego, georeference(pose, location="singapore-onenorth"))
    assert wgs["features"][0]["geometry"]["coordinates"][0][0] > 100  # longitude, degrees east
    (tmp_path / "ego.geojson").write_text(json.dumps(ego))
    (tmp_path / "wgs.geojson").write_text(json.dumps(wgs))
    for name in ("ego", "wgs"):
        assert (
            cli_main(
                ["render", "--prediction", str(tmp_path / f"{name}.geojson"), "--out", str(tmp_path / f"{name}.png")]
            )
            == 0
        )
    with Image.open(tmp_path / "ego.png") as a, Image.open(tmp_path / "wgs.png") as b:
        assert a.size == b.size
        diff = np.abs(np.asarray(a, dtype=int) - np.asarray(b, dtype=int))
    assert (
        diff.max(axis=-1) > 0
    ).mean() < 0.001  # a millimetre round trip moves no pixel (a few anti-aliased edges at most)


def test_an_answer_of_the_top_k_rule_draws_each_query_once():
    """A prediction written before answers had one element per query (contract 1) lists one query as a boundary
    (0.4) and as a divider (0.6): the picture is that of the divider alone."""
    doc = _doc([("boundary", [[-25, -10], [-20, -10]], False), ("divider", [[20, 10], [25, 10]], False)])
    doc["features"][0]["properties"].update(query_id=3, score=0.4)
    doc["features"][1]["properties"].update(query_id=3, score=0.6)
    kw = {"x_range": (-30, 30), "y_range": (-15, 15), "size": 300}
    alone = {**doc, "features": doc["features"][1:]}
    assert np.array_equal(np.asarray(render_bev(doc, **kw)), np.asarray(render_bev(alone, **kw)))
    doc["features"][1]["properties"]["query_id"] = 4  # two queries: both drawn
    assert not np.array_equal(np.asarray(render_bev(doc, **kw)), np.asarray(render_bev(alone, **kw)))
