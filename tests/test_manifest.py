"""Manifest I/O, error locations, dataset.json and the drivable PNG convention."""

import json

import numpy as np
import pytest

from scalablemap.data.manifest import (
    ManifestError,
    bev_to_drivable_png,
    drivable_png_to_bev,
    load_dataset_info,
    read_manifest,
    sample_image_paths,
    write_manifest,
)
from scalablemap.geometry import CAMERA_ORDER, nuscenes_rig


def _sample(sid="s0"):
    return {
        "sample_id": sid,
        "images": {c: f"samples/{c}/{sid}.jpg" for c in CAMERA_ORDER},
        "cameras": nuscenes_rig()["cameras"],
        "vectors": [{"category": "divider", "points": [[0, 0], [10, 0]]}],
    }


def test_round_trip(tmp_path):
    path = tmp_path / "manifest.jsonl"
    assert write_manifest(path, [_sample("a"), _sample("b")]) == 2
    rows = list(read_manifest(tmp_path))
    assert [(n, s.sample_id) for n, s in rows] == [(1, "a"), (2, "b")]
    assert rows[0][1].vectors[0].points[1] == (10.0, 0.0)
    paths = sample_image_paths(tmp_path, rows[0][1])
    assert paths[0] == tmp_path / "samples/CAM_FRONT/a.jpg" and len(paths) == 6


def test_error_names_line_and_field(tmp_path):
    bad = _sample("b")
    bad["cameras"] = dict(bad["cameras"])
    bad["cameras"]["CAM_BACK"] = {**bad["cameras"]["CAM_BACK"], "intrinsics": [[1, 0], [0, 1]]}
    lines = [json.dumps(_sample("a")), "", json.dumps(bad)]
    path = tmp_path / "manifest.jsonl"
    path.write_text("\n".join(lines) + "\n")
    with pytest.raises(ManifestError) as e:
        list(read_manifest(path))
    assert e.value.line_no == 3
    assert e.value.field.startswith("cameras.CAM_BACK.intrinsics")
    assert "manifest.jsonl line 3, field cameras.CAM_BACK.intrinsics" in str(e.value)


def test_invalid_json_and_duplicates(tmp_path):
    path = tmp_path / "manifest.jsonl"
    path.write_text(json.dumps(_sample("a")) + "\n{not json\n")
    with pytest.raises(ManifestError, match=r"manifest.jsonl line 2: invalid JSON"):
        list(read_manifest(path))
    path.write_text(json.dumps(_sample("a")) + "\n" + json.dumps(_sample("a")) + "\n")
    with pytest.raises(ManifestError, match="duplicate sample_id") as e:
        list(read_manifest(path))
    assert e.value.line_no == 2 and e.value.field == "sample_id"


def test_bad_vector_field_path(tmp_path):
    s = _sample()
    s["vectors"] = [
        {"category": "divider", "points": [[0, 0], [1, 1]]},
        {"category": "lane", "points": [[0, 0], [1, 1]]},
    ]
    path = tmp_path / "manifest.jsonl"
    path.write_text(json.dumps(s) + "\n")
    with pytest.raises(ManifestError) as e:
        list(read_manifest(path))
    assert e.value.field == "vectors[1].category" and e.value.line_no == 1


def test_dataset_info(tmp_path):
    assert load_dataset_info(tmp_path) is None
    (tmp_path / "dataset.json").write_text(json.dumps({"range": "regular"}))
    info = load_dataset_info(tmp_path)
    assert info["x_range"] == (-30.0, 30.0) and info["y_range"] == (-15.0, 15.0)
    (tmp_path / "dataset.json").write_text(json.dumps({"x_range": [5, 1]}))
    with pytest.raises(ManifestError, match="x_range"):
        load_dataset_info(tmp_path)


def test_drivable_png_orientation():
    # PNG: row 0 = front (x1), column 0 = left (y1). Mark the front-left corner.
    png = np.zeros((40, 10), np.uint8)
    png[0, 0] = 255
    bev = drivable_png_to_bev(png, (40, 10))
    # BEV: row along x from the rear, column along y from the right -> the last row and column
    assert bev[-1, -1] == 1 and bev.sum() == 1
    assert np.array_equal(bev_to_drivable_png(bev), png)
    # resampling to a coarser grid keeps the quadrant
    png = np.zeros((400, 100), np.uint8)
    png[:200, :50] = 255  # front-left quadrant
    bev = drivable_png_to_bev(png, (8, 4))
    assert bev[4:, 2:].all() and bev[:4].sum() == 0 and bev[:, :2].sum() == 0
