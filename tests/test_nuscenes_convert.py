"""convert-nuscenes on a hand-built nuScenes-format fixture: GT in the ego frame vs hand-computed values."""

import json
import math

import numpy as np
import pytest
from PIL import Image

from scalablemap.data.manifest import drivable_png_to_bev, read_manifest, sample_image_paths
from scalablemap.data.nuscenes import NuScenesFormatError, convert, split_scenes
from scalablemap.geometry import CAMERA_ORDER, nuscenes_rig

RIG = nuscenes_rig()["cameras"]


def _yaw_q(yaw):
    return [math.cos(yaw / 2), 0.0, 0.0, math.sin(yaw / 2)]


def build_fixture(root):
    """Scene-0061 (mini train, 2 samples) and scene-0103 (mini val, 1 sample) on one straight road.

    Map (global frame): road y in [96.5, 103.5] along x in [0, 300]; road divider y = 100 (nodes along +x);
    crossing x in [120, 124]; drivable area = the road.
    """
    v = root / "v1.0-mini"
    v.mkdir(parents=True)
    sensors = [{"token": f"sen-{c}", "channel": c, "modality": "camera"} for c in CAMERA_ORDER]
    sensors.append({"token": "sen-lidar", "channel": "LIDAR_TOP", "modality": "lidar"})
    calib = [
        {
            "token": f"cs-{c}",
            "sensor_token": f"sen-{c}",
            "translation": RIG[c]["sensor2ego"]["translation"],
            "rotation": RIG[c]["sensor2ego"]["rotation"],
            "camera_intrinsic": RIG[c]["intrinsics"],
        }
        for c in CAMERA_ORDER
    ]
    calib.append(
        {
            "token": "cs-lidar",
            "sensor_token": "sen-lidar",
            "translation": [0.94, 0, 1.84],
            "rotation": [0.70711, 0, 0, -0.70711],
            "camera_intrinsic": [],
        }
    )
    poses = {"s1": ((100.0, 100.0), 0.0), "s2": ((130.0, 98.0), math.pi / 2), "s3": ((200.0, 100.0), 0.0)}
    samples, sample_data, ego_poses = [], [], []
    order = {"sc1": ["s1", "s2"], "sc2": ["s3"]}
    for scene, toks in order.items():
        for k, s in enumerate(toks):
            samples.append(
                {
                    "token": s,
                    "scene_token": scene,
                    "timestamp": 1000 + k,
                    "prev": toks[k - 1] if k else "",
                    "next": toks[k + 1] if k + 1 < len(toks) else "",
                }
            )
            (x, y), yaw = poses[s]
            for ch in [*CAMERA_ORDER, "LIDAR_TOP"]:
                # CAM_FRONT of s1 fires when the car is 1 m further along global +x
                dx = 1.0 if (s == "s1" and ch == "CAM_FRONT") else 0.0
                ego_poses.append({"token": f"ep-{s}-{ch}", "translation": [x + dx, y, 0.0], "rotation": _yaw_q(yaw)})
                fn = f"samples/{ch}/{s}.jpg"
                sample_data.append(
                    {
                        "token": f"sd-{s}-{ch}",
                        "sample_token": s,
                        "ego_pose_token": f"ep-{s}-{ch}",
                        "calibrated_sensor_token": "cs-lidar" if ch == "LIDAR_TOP" else f"cs-{ch}",
                        "filename": fn,
                        "is_key_frame": True,
                        "width": 1600,
                        "height": 900,
                    }
                )
                if ch != "LIDAR_TOP":
                    (root / fn).parent.mkdir(parents=True, exist_ok=True)
                    Image.new("RGB", (16, 9)).save(root / fn)
            # a non-key-frame sweep must be ignored
            sample_data.append(
                {
                    "token": f"sweep-{s}",
                    "sample_token": s,
                    "ego_pose_token": f"ep-{s}-CAM_FRONT",
                    "calibrated_sensor_token": "cs-CAM_FRONT",
                    "filename": "sweeps/x.jpg",
                    "is_key_frame": False,
                }
            )
    tables = {
        "sample": samples,
        "sample_data": sample_data,
        "ego_pose": ego_poses,
        "calibrated_sensor": calib,
        "sensor": sensors,
        "log": [{"token": "log1", "location": "singapore-onenorth"}],
        "scene": [
            {"token": "sc1", "name": "scene-0061", "log_token": "log1", "first_sample_token": "s1"},
            {"token": "sc2", "name": "scene-0103", "log_token": "log1", "first_sample_token": "s3"},
        ],
    }
    for name, recs in tables.items():
        (v / f"{name}.json").write_text(json.dumps(recs))
    nodes = {
        "a": (0, 96.5),
        "b": (300, 96.5),
        "c": (300, 103.5),
        "d": (0, 103.5),
        "m0": (0, 100),
        "m1": (300, 100),
        "p0": (120, 96.5),
        "p1": (124, 96.5),
        "p2": (124, 103.5),
        "p3": (120, 103.5),
    }
    m = {
        k: []
        for k in (
            "polygon",
            "line",
            "node",
            "drivable_area",
            "road_segment",
            "road_block",
            "lane",
            "ped_crossing",
            "walkway",
            "stop_line",
            "carpark_area",
            "road_divider",
            "lane_divider",
            "traffic_light",
            "lane_connector",
        )
    }
    m.update(version="1.3", canvas_edge=[1585.6, 2025.0], arcline_path_3={}, connectivity={})
    m["node"] = [{"token": k, "x": float(x), "y": float(y)} for k, (x, y) in nodes.items()]
    m["polygon"] = [
        {"token": "road", "exterior_node_tokens": ["a", "b", "c", "d"], "holes": []},
        {"token": "cross", "exterior_node_tokens": ["p0", "p1", "p2", "p3"], "holes": []},
    ]
    m["line"] = [{"token": "mid", "node_tokens": ["m0", "m1"]}]
    m["road_segment"] = [
        {"token": "rs", "polygon_token": "road", "is_intersection": False, "drivable_area_token": "da"}
    ]
    m["drivable_area"] = [{"token": "da", "polygon_tokens": ["road"]}]
    m["ped_crossing"] = [{"token": "pc", "polygon_token": "cross", "road_segment_token": "rs"}]
    m["road_divider"] = [{"token": "rd", "line_token": "mid", "road_segment_token": "rs"}]
    (root / "maps" / "expansion").mkdir(parents=True)
    (root / "maps" / "expansion" / "singapore-onenorth.json").write_text(json.dumps(m))
    return root


@pytest.fixture()
def converted(tmp_path):
    root = build_fixture(tmp_path / "nuscenes")
    out = tmp_path / "out"
    n = convert(root, "v1.0-mini", "train", out, "long")
    return root, out, n


def _by_cat(sample, cat):
    return [np.asarray(v.points) for v in sample.vectors if v.category == cat]


def test_split_and_images(converted):
    root, out, n = converted
    assert n == 2
    rows = {s.sample_id: s for _, s in read_manifest(out)}
    assert set(rows) == {"s1", "s2"}  # scene-0103 is in mini val
    paths = sample_image_paths(out, rows["s1"])
    assert all(p.resolve() == (root / f"samples/{c}/s1.jpg").resolve() for p, c in zip(paths, CAMERA_ORDER))
    assert json.loads((out / "dataset.json").read_text())["x_range"] == [-60.0, 60.0]
    val = convert(root, "v1.0-mini", "val", out.parent / "val", "long")
    assert val == 1


def test_camera_calibration_relative_to_reference_pose(converted):
    _, out, _ = converted
    s1 = {s.sample_id: s for _, s in read_manifest(out)}["s1"]
    left = s1.cameras["CAM_FRONT_LEFT"].sensor2ego
    np.testing.assert_allclose(left.translation, RIG["CAM_FRONT_LEFT"]["sensor2ego"]["translation"], atol=1e-9)
    front = s1.cameras["CAM_FRONT"].sensor2ego  # fired 1 m further along: +1 m in the reference ego frame
    expected = np.array(RIG["CAM_FRONT"]["sensor2ego"]["translation"]) + [1.0, 0.0, 0.0]
    np.testing.assert_allclose(front.translation, expected, atol=1e-9)
    np.testing.assert_allclose(np.abs(front.rotation), np.abs(RIG["CAM_FRONT"]["sensor2ego"]["rotation"]), atol=1e-6)


def test_gt_yaw_zero(converted):
    _, out, _ = converted
    s1 = {s.sample_id: s for _, s in read_manifest(out)}["s1"]
    # ego at (100, 100), yaw 0: ego = global - (100, 100)
    (div,) = _by_cat(s1, "divider")
    np.testing.assert_allclose(div, [[-60, 0], [60, 0]], atol=1e-9)
    (ped,) = _by_cat(s1, "ped_crossing")
    assert np.allclose(ped[0], ped[-1]) and len(ped) == 5
    np.testing.assert_allclose(sorted(map(tuple, ped[:-1])), [(20, -3.5), (20, 3.5), (24, -3.5), (24, 3.5)])
    x, y = ped[:, 0], ped[:, 1]
    assert 0.5 * np.sum(x[:-1] * y[1:] - x[1:] * y[:-1]) < 0  # clockwise ring
    bnd = sorted(_by_cat(s1, "boundary"), key=lambda p: p[0, 1])
    assert len(bnd) == 2
    for p, yy in zip(bnd, (-3.5, 3.5)):
        np.testing.assert_allclose(p[:, 1], yy, atol=1e-9)
        np.testing.assert_allclose(sorted(p[:, 0]), [-59.8, 59.8], atol=1e-9)  # open, cut 0.2 m inside
    mask = np.asarray(Image.open(out / s1.drivable_mask))
    assert mask.shape == (800, 200)
    bev = drivable_png_to_bev(mask, (200, 100))  # 0.6 m x 0.3 m cells, columns from y = -15
    cols = np.nonzero(bev[100])[0]
    assert bev[:, cols].all() and cols.min() == 38 and cols.max() == 61  # |y| < 3.5 m: centres -3.45..3.45


def test_gt_rotated_pose(converted):
    _, out, _ = converted
    s2 = {s.sample_id: s for _, s in read_manifest(out)}["s2"]
    # ego at (130, 98) facing global +y: x_ego = y_g - 98, y_ego = -(x_g - 130)
    (div,) = _by_cat(s2, "divider")
    np.testing.assert_allclose(div, [[2, 15], [2, -15]], atol=1e-9)  # map node order kept (global +x)
    (ped,) = _by_cat(s2, "ped_crossing")
    np.testing.assert_allclose(
        sorted(map(tuple, np.round(ped[:-1], 9))), [(-1.5, 6), (-1.5, 10), (5.5, 6), (5.5, 10)], atol=1e-9
    )
    bnd = sorted(_by_cat(s2, "boundary"), key=lambda p: p[0, 0])
    assert len(bnd) == 2
    for p, xx in zip(bnd, (-1.5, 5.5)):
        np.testing.assert_allclose(p[:, 0], xx, atol=1e-9)
        np.testing.assert_allclose(sorted(p[:, 1]), [-14.8, 14.8], atol=1e-9)
    png = np.asarray(Image.open(out / s2.drivable_mask))
    rows = np.nonzero(png[:, 100])[0]  # PNG row r: x = 60 - (r + 0.5) * 0.15, inside for x in (-1.5, 5.5)
    assert rows.min() == 363 and rows.max() == 409 and (png[rows] == 255).all() and png.sum() == 255 * 47 * 200


def test_errors(tmp_path):
    root = build_fixture(tmp_path / "ns")
    (root / "v1.0-mini" / "ego_pose.json").unlink()
    with pytest.raises(NuScenesFormatError, match="ego_pose.json: table not found"):
        convert(root, "v1.0-mini", "train", tmp_path / "o")
    with pytest.raises(ValueError):
        split_scenes("v1.0-mini", "test")
    try:
        import nuscenes  # noqa: F401
    except ImportError:
        with pytest.raises(RuntimeError, match="devkit"):
            split_scenes("v1.0-trainval", "train")
