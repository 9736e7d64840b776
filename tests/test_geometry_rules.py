"""One owner per geometry rule, each tested once here, and its callers checked to use it.

Rules: cell centres of a grid (`scalablemap.geometry.cell_centres` / `bev_cell_centres`), polyline interpolation
(`geometry.interpolate_polylines`), clipping to the range and polygon rings (`scalablemap.shapes`), the
reduced-scale JPEG size (`scalablemap.imaging`), and the float32 cast shared by training and inference.
"""

from __future__ import annotations

import io

import numpy as np
import pytest
import torch
from PIL import Image
from shapely.geometry import LineString, MultiLineString, Polygon

from scalablemap import geometry, imaging, shapes
from scalablemap.data import gt, manifest
from scalablemap.data.dataset import load_image
from scalablemap.evaluation import chamfer, evaluate
from scalablemap.model import encoder, fusion, hsmr, targets
from scalablemap.model.config import get_preset
from scalablemap.service.parsing import Limits, decode_image

CFG = get_preset("nano")
XR, YR = (-30.0, 30.0), (-10.0, 10.0)


# ---------------------------------------------------------------- cell centres


def test_cell_centres_rule_and_every_grid_uses_it():
    np.testing.assert_array_equal(geometry.cell_centres(4, -60.0, 60.0), [-45.0, -15.0, 15.0, 45.0])
    np.testing.assert_array_equal(geometry.cell_centres(4, -60.0, 60.0, descending=True), [45.0, 15.0, -15.0, -45.0])
    H, W = 6, 3
    xy = geometry.bev_cell_centres((H, W), (-60.0, 60.0), (-15.0, 15.0))
    assert xy.shape == (H, W, 2)
    assert xy[0, 0].tolist() == [-50.0, -10.0] and xy[H - 1, W - 1].tolist() == [50.0, 10.0]  # row along x
    uv = geometry.bev_cell_centres((H, W))
    assert uv[1, 2].tolist() == [1.5 / H, 2.5 / W]
    # the model's torch grids are the numpy owner, cast to float32, flat index r * W + c
    for name in ("nano", "paper-r50-long"):
        cfg = get_preset(name)
        h, w = cfg.bev_size
        own = geometry.bev_cell_centres(cfg.bev_size, cfg.x_range, cfg.y_range).reshape(h * w, 2).astype(np.float32)
        assert torch.equal(encoder.bev_cell_centres(cfg), torch.from_numpy(own))
        unit = geometry.bev_cell_centres(cfg.bev_size).reshape(h * w, 2).astype(np.float32)
        assert torch.equal(fusion.bev_norm_centres(cfg.bev_size), torch.from_numpy(unit))
        assert torch.equal(encoder.bev_ref_2d(cfg), torch.from_numpy(unit[:, ::-1].copy()))  # grid_sample order
    # the same centres, counted from the front / left, place a drivable PNG's pixels ...
    png = gt.rasterize_polygons_png([Polygon([(0, 0), (30, 0), (30, 10), (0, 10)])], XR, YR, resolution=5.0)
    xs, ys = geometry.cell_centres(12, *XR, descending=True), geometry.cell_centres(4, *YR, descending=True)
    expect = (xs[:, None] > 0) & (xs[:, None] < 30) & (ys[None, :] > 0) & (ys[None, :] < 10)
    np.testing.assert_array_equal(png == 255, expect)
    # ... and a mask of another size is sampled at the BEV cells' centres (nearest cell, in source pixels)
    a = np.arange(7 * 5).reshape(7, 5)
    r = manifest._resize_nearest(a, (3, 2))
    rows = np.floor(geometry.cell_centres(3, 0, 7)).astype(int)
    cols = np.floor(geometry.cell_centres(2, 0, 5)).astype(int)
    np.testing.assert_array_equal(r, a[rows[:, None], cols[None, :]])


# ---------------------------------------------------------------- polyline interpolation


def test_interpolation_matches_geos_and_is_the_one_used():
    rng = np.random.default_rng(0)
    for _ in range(50):
        p = rng.uniform(-50, 50, (int(rng.integers(2, 9)), 2))
        p = np.insert(p, int(rng.integers(1, len(p))), p[0] if rng.random() < 0.5 else p[-1], axis=0)  # 0-length
        line = LineString(p)
        s = np.concatenate([[-3.0, 0.0], rng.uniform(0, line.length, 20), [line.length, line.length + 7.0]])
        got = geometry.interpolate_polyline(p, s)
        ref = np.array([line.interpolate(min(max(d, 0.0), line.length)).coords[0] for d in s])
        np.testing.assert_allclose(got, ref, atol=1e-9)
        assert got[-1].tolist() == p[-1].tolist() and got[1].tolist() == p[0].tolist()  # exact ends
        np.testing.assert_array_equal(hsmr.interpolate_polyline(p, s), got)  # training targets
        even = np.linspace(0.0, np.cumsum(np.hypot(*np.diff(p, axis=0).T))[-1], 100)
        np.testing.assert_allclose(
            chamfer.resample_polylines([p])[0], geometry.interpolate_polyline(p, even), atol=1e-9
        )
    assert geometry.interpolate_polyline([[1.0, 2.0]], [0.0, 5.0]).tolist() == [[1.0, 2.0], [1.0, 2.0]]
    with pytest.raises(ValueError):
        geometry.resample_polylines([np.zeros((1, 2))], 10)


# ---------------------------------------------------------------- clipping to the range and rings


def test_clip_lines_merge_margin_min_length():
    box = shapes.range_box(XR, YR)
    assert box.bounds == (-30.0, -10.0, 30.0, 10.0)
    assert shapes.range_box(XR, YR, -0.5).bounds == (-29.5, -9.5, 29.5, 9.5)
    assert shapes.inside_range([[-30, -10], [30, 10]], XR, YR) and not shapes.inside_range([[30.1, 0]], XR, YR)
    # touches the edge y = 10 from inside: GEOS splits the line there; merged it is one line again
    touch = [[0.0, 0.0], [5.0, 10.0], [10.0, 0.0], [40.0, 0.0]]
    (one,) = shapes.clip_lines(touch, XR, YR)
    np.testing.assert_array_equal(one, [[0, 0], [5, 10], [10, 0], [30, 0]])
    assert len(shapes.clip_lines(touch, XR, YR, merge=False)) == 2  # the dividers' rule: every part
    # the same, plus an isolated touch of the corner from outside (a GeometryCollection with a point): merged too
    corner = [*touch, [40.0, 20.0], [20.0, 20.0], [30.0, 10.0], [40.0, 11.0]]
    assert LineString(corner).intersection(box).geom_type == "GeometryCollection"
    (one_too,) = shapes.clip_lines(corner, XR, YR)
    np.testing.assert_array_equal(one_too, one)
    # parts of a multi-line stay apart without merge even where they meet
    multi = MultiLineString([[(0, 0), (5, 0)], [(5, 0), (50, 0)]])
    assert [len(q) for q in shapes.clip_lines(multi, XR, YR, merge=False)] == [2, 2]
    assert len(shapes.clip_lines(multi, XR, YR)) == 1
    # a 0.5 mm sliver inside the range is dropped with min_length 1 mm; margin grows the box
    sliver = [[29.9995, 0.0], [31.0, 0.0]]
    assert len(shapes.clip_lines(sliver, XR, YR)) == 1 and shapes.clip_lines(sliver, XR, YR, min_length=1e-3) == []
    (grown,) = shapes.clip_lines([[0.0, 0.0], [40.0, 0.0]], XR, YR, margin=0.2)
    assert grown[-1].tolist() == [30.2, 0.0]


def test_clip_polygon_and_rings():
    # valid and inside: the ring itself, not rotated or rewound by an overlay
    ring = np.array([[1.0, 1.0], [4.0, 1.0], [4.0, 3.0], [1.0, 1.0]])
    (poly,) = shapes.clip_polygon(ring, XR, YR)
    np.testing.assert_array_equal(np.asarray(poly.exterior.coords), ring)
    # a self-crossing bow tie keeps both lobes (shapely's buffer(0) would keep one)
    bow = [[0, 0], [10, 10], [10, 0], [0, 10], [0, 0]]
    parts = shapes.clip_polygon(bow, XR, YR)
    assert len(parts) == 2 and sum(p.area for p in parts) == pytest.approx(50.0)
    # partly outside: cut at the edge
    (cut,) = shapes.clip_polygon([[20, -5], [40, -5], [40, 5], [20, 5], [20, -5]], XR, YR)
    assert cut.area == pytest.approx(100.0) and cut.bounds[2] == 30.0
    # rings: exterior clockwise, hole counter-clockwise, whatever the input winding; short rings dropped
    donut = Polygon([(0, 0), (0, 8), (8, 8), (8, 0)], [[(2, 2), (6, 2), (6, 6), (2, 6)]])
    ext, hole = shapes.polygon_rings([donut])
    assert geometry.signed_area(ext) < 0 < geometry.signed_area(hole)
    assert len(shapes.polygon_rings(donut, min_length=20.0)) == 1  # the hole is 16 m around


def test_callers_clip_alike():
    """Targets, evaluation and ground-truth extraction clip a line the same way (targets' 1 mm sliver rule aside)
    and wind crossing rings clockwise."""
    line = [[0.0, 0.0], [5.0, 10.0], [10.0, 0.0], [40.0, 0.0], [40.0, 20.0], [20.0, 20.0], [30.0, 10.0], [40.0, 11.0]]
    want = shapes.clip_lines(line, XR, YR)
    got_targets = [
        q for _, q, _ in targets.clip_vectors([{"category": "divider", "points": line}], XR, YR, CFG.classes)
    ]
    r = evaluate({"s": [{"category": "divider", "points": line}]}, {}, XR, YR)
    assert r["num_gt"]["divider"] == len(want) == 1
    assert [q.tolist() for q in got_targets] == [q.tolist() for q in want]
    dividers = gt.extract_vectors([LineString(line)], [], [], XR, YR)  # the MapTR rule: every part, unmerged
    assert [np.array(d["points"]).tolist() for d in dividers] == [
        q.tolist() for q in shapes.clip_lines(line, XR, YR, merge=False)
    ]
    assert len(dividers) == 2
    ccw = [[0, 0], [40, 0], [40, 3], [0, 3], [0, 0]]  # counter-clockwise, crossing x = 30
    ((_, ring, closed),) = targets.clip_vectors(
        [{"category": "ped_crossing", "points": ccw, "closed": True}], XR, YR, CFG.classes
    )
    assert closed and geometry.signed_area(ring) < 0 and ring[:, 0].max() == 30.0
    bow = [[0, 0], [10, 10], [10, 0], [0, 10], [0, 0]]  # self-crossing: both lobes, as in evaluation
    assert (
        len(targets.clip_vectors([{"category": "ped_crossing", "points": bow, "closed": True}], XR, YR, CFG.classes))
        == 2
    )
    crossing = gt.extract_vectors([], [Polygon(ccw)], [], XR, YR)
    assert len(crossing) == 1 and geometry.signed_area(np.array(crossing[0]["points"])) < 0


# ---------------------------------------------------------------- reduced-scale JPEG decoding


def _jpeg(w: int, h: int, stripe: int | None = None) -> bytes:
    img = np.full((h, w, 3), 40, np.uint8)
    if stripe is not None:
        img[:, stripe : stripe + 8] = 250
    bio = io.BytesIO()
    Image.fromarray(img).save(bio, format="JPEG", quality=95)
    return bio.getvalue()


@pytest.mark.parametrize(
    ("size", "target", "decoded", "source"),
    [
        ((803, 451), (96, 160), (201, 113), (804, 452)),  # s = 4 does not divide the size
        ((1600, 900), (96, 160), (200, 113), (1600, 904)),  # s = 8: the height does not divide
        ((1600, 900), (216, 384), (400, 225), (1600, 900)),  # s = 4 divides: the file's size
        ((803, 451), (450, 800), (803, 451), (803, 451)),  # target too large: no reduction
        ((803, 451), None, (803, 451), (803, 451)),
    ],
)
def test_reduced_jpeg_size_rule_shared_by_dataset_and_service(tmp_path, size, target, decoded, source):
    data = _jpeg(*size)
    path = tmp_path / "cam.jpg"
    path.write_bytes(data)
    with Image.open(io.BytesIO(data)) as im:
        assert imaging.draft_reduced(im, target) == source
        assert im.size == decoded
    svc = decode_image("CAM_FRONT", data, Limits(), target)
    arr, src = load_image(path, target)
    assert svc.source_size == src == source
    assert arr.shape == svc.array.shape == (decoded[1], decoded[0], 3)
    np.testing.assert_array_equal(arr, svc.array)


def test_reduced_source_size_keeps_the_projection_exact():
    """A stripe at source column u lands at decoded column u / s; scaling intrinsics by decoded / source size
    (the rule) puts it there, the file's size (803) would be a quarter pixel off near the right edge."""
    data = _jpeg(803, 451, stripe=792)
    d = decode_image("CAM_FRONT", data, Limits(), (96, 160))
    assert d.source_size == imaging.reduced_source_size((201, 113), 4) == (804, 452)
    profile = np.maximum(d.array[50, :, 0].astype(float) - 145.0, 0.0)  # the stripe, not the background
    centre = float((profile * np.arange(len(profile))).sum() / profile.sum())  # decoded pixel index
    u = 796.0  # stripe centre in source pixel coordinates (pixel centres at k + 0.5: columns 792..799)
    rule = u * d.array.shape[1] / d.source_size[0] - 0.5
    assert abs(centre - rule) < 0.1
    assert abs(centre - (u * d.array.shape[1] / 803 - 0.5)) > 0.15


def test_png_is_never_drafted():
    bio = io.BytesIO()
    Image.fromarray(np.zeros((451, 803, 3), np.uint8)).save(bio, format="PNG")
    with Image.open(io.BytesIO(bio.getvalue())) as im:
        assert imaging.draft_reduced(im, (96, 160)) == (803, 451) and im.size == (803, 451)


# ---------------------------------------------------------------- precision


def test_as_float32_lives_in_the_model_core():
    from scalablemap.model import inference, precision
    from scalablemap.training import loop

    assert inference.as_float32 is precision.as_float32 is loop.as_float32
    out = precision.as_float32({"a": [torch.ones(2, dtype=torch.bfloat16)], "b": torch.ones(1, dtype=torch.long)})
    assert out["a"][0].dtype == torch.float32 and out["b"].dtype == torch.long


@pytest.mark.parametrize(("n_in", "n_out"), [(900, 216), (450, 216), (1600, 384), (100, 384), (216, 216)])
def test_bilinear_taps_are_torchs_and_the_one_rule_of_both_resizes(n_in, n_out):
    """`geometry.bilinear_taps` reproduces PyTorch's bilinear resize (align_corners=False) of a 1-D signal, its
    `first` is a slice of the full taps, and the service's preprocessing and the client's light uploads both
    resample through it (neither keeps a copy)."""
    torch = pytest.importorskip("torch")
    import torch.nn.functional as F

    from scalablemap.client import _base
    from scalablemap.geometry import bilinear_taps
    from scalablemap.model import preprocess

    signal = np.random.default_rng(n_in).uniform(0, 255, n_in).astype(np.float32)
    i0, i1, w = bilinear_taps(n_in, n_out)
    got = signal[i0] * (1 - w) + signal[i1] * w
    ref = F.interpolate(torch.from_numpy(signal)[None, None], size=n_out, mode="linear", align_corners=False)
    assert np.abs(got - ref[0, 0].numpy()).max() < 0.01  # float32 sums in another order; a wrong tap is off by units
    j0, j1, v = bilinear_taps(n_in, n_out, first=n_out // 3)
    assert (
        np.array_equal(j0, i0[n_out // 3 :])
        and np.array_equal(j1, i1[n_out // 3 :])
        and np.array_equal(v, w[n_out // 3 :])
    )
    assert preprocess.bilinear_taps is bilinear_taps and _base.bilinear_taps is bilinear_taps
