"""Synthetic towns and drives (`synth --town`, issue 19 item 1) and edited towns (`--town-edits`, issue 20 item 1).

The town model and the drives are checked without rendering on the default-size town; the files on a small
town (300 x 250 m) with a few small frames. Map frame: x east, y north, metres; frames: the ego frame.
"""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
import shapely
from shapely.geometry import LineString, Point, Polygon

from scalablemap.cli import main as cli_main
from scalablemap.data.gt import MARGIN
from scalablemap.data.town import build_town, draw_plan, realise
from scalablemap.data.town_drives import FRAME_INTERVAL_US, plan_drives, pose_noise, window
from scalablemap.data.town_edits import edit_spread, edit_town
from scalablemap.data.town_render import to_ego
from scalablemap.shapes import range_box

pytest.importorskip("pyproj")

SMALL = ["--town-size", "300x250", "--drives", "2", "--frames", "2", "--image-size", "160x90"]
XR, YR = (-60.0, 60.0), (-15.0, 15.0)


@pytest.fixture(scope="module")
def town():
    return build_town(0)


def _run(*args) -> int:
    try:
        return cli_main(["synth", *map(str, args)])
    except SystemExit as e:  # argparse usage errors
        return int(e.code)


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    root = tmp_path_factory.mktemp("towns")
    out = {}
    for name, extra in (
        ("a", []),
        ("b", []),
        ("workers_noise", ["--workers", "2", "--pose-noise", "0.5,0.5"]),
        ("edits", ["--town-edits", "4"]),
    ):
        assert _run("--town", 3, "--out", root / name, *SMALL, *extra) == 0
        out[name] = root / name
    return out


def _lines(path):
    return [json.loads(x) for x in path.read_text().splitlines()]


# ---------------------------------------------------------------- the town model (no rendering)


def test_default_town_is_large_and_varied(town):
    assert town.area_km2 >= 0.5
    streets = [s for s in town.plan.streets if s.b is not None]
    heading = [np.unwrap(np.arctan2(*np.diff(s.road.center, axis=0).T[::-1])) for s in streets]
    turn = [float(np.ptp(h)) for h in heading]
    assert max(turn) > math.radians(15) and min(turn) < math.radians(2)  # curved and straight streets
    lanes = {len(s.road.right_widths) for s in streets} | {len(s.road.left_widths) for s in streets}
    assert {1, 2}.issubset(lanes) and max(lanes) <= 3
    widths = [s.road.left_edge - s.road.right_edge for s in streets]
    assert max(widths) - min(widths) > 4.0
    degrees = [len([s for s in town.plan.streets if k in (s.a, s.b)]) for k in range(len(town.plan.nodes))]
    assert {3, 4}.issubset(set(degrees))
    styles = {e.style for e in town.by_category("divider")}
    assert {"solid", "dashed"}.issubset(styles)


def test_crossings_lie_at_most_intersection_arms(town):
    plan = town.plan
    slots = [sl for sl in plan.slots if plan.streets[sl.street].b is not None]
    assert sum(sl.painted for sl in slots) / len(slots) > 0.6
    crossings = town.by_category("ped_crossing")
    zones = shapely.union_all(list(plan.zones.values()))
    near = [c for c in crossings if c.geom.distance(zones) < 8.0]
    assert len(near) >= 0.8 * len(crossings) and len(near) < len(crossings) + 1
    for c in crossings:
        assert c.closed and c.geom.exterior.is_ccw and town.truth_area.buffer(0.01).contains(c.geom)


def test_boundaries_are_long_kerb_rings(town):
    rings = town.by_category("boundary")
    closed = [e for e in rings if e.closed]
    assert len(closed) >= 6 and all(e.geom.coords[0] == e.geom.coords[-1] for e in closed)
    assert np.median([e.geom.length for e in closed]) > 200.0
    edge = [e for e in rings if not e.closed]  # broken by the town's edge
    assert edge and all(Point(e.geom.coords[0]).distance(town.truth_area.exterior) < 1.0 for e in edge)


# ---------------------------------------------------------------- drives (no rendering)


def test_drives_run_at_street_speed_every_half_second_on_the_road(town):
    drives = plan_drives(town, 3, 40, 0)
    bounds = shapely.box(*town.bounds)
    for d in drives:
        assert np.all(np.diff(d.timestamps) == FRAME_INTERVAL_US)
        speed = np.linalg.norm(np.diff(d.xy, axis=0), axis=1) / (FRAME_INTERVAL_US / 1e6)
        assert speed.min() >= 7.5 and speed.max() <= 14.5
        assert all(town.world_area.contains(Point(p)) for p in d.xy)
        assert all(bounds.contains(window(x, y, a, XR, YR)) for (x, y), a in zip(d.xy, d.yaw))
    stamps = [t for d in plan_drives(town, 3, 2000, 0) for t in d.timestamps]
    assert all(np.diff(stamps) > 0)  # through the manifest's order, even for drives longer than their spacing


def test_a_drive_does_not_depend_on_how_many_drives_there_are(town):
    few, many = plan_drives(town, 4, 30, 2), plan_drives(town, 9, 30, 2)
    for a, b in zip(few, many):
        assert np.array_equal(a.xy, b.xy) and np.array_equal(a.yaw, b.yaw) and a.timestamps == b.timestamps
    assert [d.direction for d in many[:4]] == ["forward", "backward", "forward", "branch"]


def test_three_drives_overlap_in_both_directions(town):
    drives = plan_drives(town, 3, 40, 0)
    seen = []
    for d in drives:
        wins = shapely.union_all([window(x, y, a, XR, YR) for (x, y), a in zip(d.xy, d.yaw)])
        shapely.prepare(wins)
        seen.append(wins)
    pts = np.concatenate([s.road.center[::2] for s in town.plan.streets])
    counts = sum(shapely.contains_xy(w, pts[:, 0], pts[:, 1]).astype(int) for w in seen)
    covered = counts > 0
    assert covered.sum() > 100
    assert (counts[covered] >= 2).mean() > 0.6
    # opposite directions over the same place: drive 1 drives the corridor against drive 0
    tree = shapely.STRtree([Point(p) for p in drives[0].xy])
    opposite = 0
    for p, a in zip(drives[1].xy, drives[1].yaw):
        j = tree.nearest(Point(p))
        if math.dist(p, drives[0].xy[j]) < 6.0 and math.cos(a - drives[0].yaw[j]) < -0.9:
            opposite += 1
    assert opposite >= 10


def test_pose_noise_is_slow_and_about_the_asked_size(town):
    drives = plan_drives(town, 60, 40, 1)
    errs = [pose_noise(d, 0.5, 0.5, 1) for d in drives]
    dxy = np.concatenate([e[0] for e in errs])
    dyaw = np.degrees(np.concatenate([e[1] for e in errs]))
    rms = np.sqrt((dxy**2).mean(axis=0))
    assert np.all((rms > 0.3) & (rms < 0.75))
    assert 0.3 < np.sqrt((dyaw**2).mean()) < 0.75
    steps = np.concatenate([np.abs(np.diff(e[0], axis=0)).ravel() for e in errs])
    assert steps.max() < 0.2  # metres per 0.5 s: a drift, not jitter
    again = pose_noise(drives[3], 0.5, 0.5, 1)
    assert np.array_equal(again[0], errs[3][0])


# ---------------------------------------------------------------- edits (no rendering)


def test_edits_are_many_spread_and_of_every_kind(town):
    plan = draw_plan(0)
    edited, changes = edit_town(plan, 5)
    spread = edit_spread(changes, edited.bounds)
    assert spread["count"] >= 20
    assert set(spread["kinds"]) == {"removed", "added", "moved"}
    assert min(spread["quadrants"]) >= 2
    moved = [c for c in changes if c["change"] == "moved"]
    assert {c["category"] for c in moved} == {"divider", "boundary"}
    for c in moved:
        assert c["distance_m"] >= 2.0
        part = c["moved_part"]
        assert part.length > 20 and part.hausdorff_distance(c["prior_geom"]) >= 2.0 - 0.05
    before = {e.element_id: e for e in town.elements}
    after = {e.element_id: e for e in edited.elements}
    touched = {c["element_id"] for c in changes}
    assert {k for k in before if k not in after} <= touched and {k for k in after if k not in before} <= touched
    same = [k for k in before.keys() & after.keys() if k not in touched]
    assert same and all(before[k].geom.equals_exact(after[k].geom, 1e-9) for k in same)
    assert realise(plan).elements[0].geom.equals(town.elements[0].geom)  # the prior plan is untouched


# ---------------------------------------------------------------- files (a small rendered town)


def test_runs_are_deterministic_and_independent_of_workers(runs):
    a, b, w = runs["a"], runs["b"], runs["workers_noise"]
    for name in ("manifest.jsonl", "town.geojson", "truth-poses.jsonl"):
        assert (a / name).read_bytes() == (b / name).read_bytes()
    for rec_a, rec_w in zip(_lines(a / "manifest.jsonl"), _lines(w / "manifest.jsonl")):
        for rel in rec_a["images"].values():
            assert (a / rel).read_bytes() == (w / rel).read_bytes()  # noise never touches the images
        assert rec_a.pop("ego_pose") != rec_w.pop("ego_pose")  # the recorded pose is the only difference
        assert rec_a == rec_w
    assert (a / "truth-poses.jsonl").read_bytes() == (w / "truth-poses.jsonl").read_bytes()


def test_manifest_and_dataset_describe_drives(runs):
    a = runs["a"]
    recs = _lines(a / "manifest.jsonl")
    assert [r["drive_id"] for r in recs] == ["town-3-d00", "town-3-d00", "town-3-d01", "town-3-d01"]
    assert recs[0]["sample_id"] == "town-3-d00-f000"
    assert _lines(runs["edits"] / "manifest.jsonl")[0]["sample_id"] == "town-3-e4-d00-f000"  # towns never mix
    assert recs[1]["timestamp"] - recs[0]["timestamp"] == FRAME_INTERVAL_US
    truth = _lines(a / "truth-poses.jsonl")
    assert [t["sample_id"] for t in truth] == [r["sample_id"] for r in recs]
    assert all(t["ego_pose"] == r["ego_pose"] for t, r in zip(truth, recs))
    info = json.loads((a / "dataset.json").read_text())
    assert info["town"]["seed"] == 3 and info["town"]["bounds"] == [0.0, 0.0, 300.0, 250.0]
    assert info["town"]["origin"]["ellipsoid"] == "wgs84" and info["town"]["pose_noise"] is None
    noisy = json.loads((runs["workers_noise"] / "dataset.json").read_text())
    assert noisy["town"]["pose_noise"] == [0.5, 0.5]


def _ego_features(doc, pose):
    x, y, q = pose["translation"][0], pose["translation"][1], pose["rotation"]
    yaw = 2 * math.atan2(q[3], q[0])
    out = {"divider": [], "ped_crossing": [], "boundary": []}
    for f in doc["features"]:
        g = f["map_geometry"]
        geom = Polygon(g["coordinates"][0]) if g["type"] == "Polygon" else LineString(g["coordinates"])
        out[f["properties"]["category"]].append(to_ego(geom, x, y, yaw))
    return out


def test_frame_vectors_are_the_town_truth_clipped_at_the_true_pose(runs):
    a = runs["a"]
    doc = json.loads((a / "town.geojson").read_text())
    assert doc["profile"] == "scalablemap-town/1" and doc["map_frame"]["units"] == "metres"
    for rec, truth in zip(_lines(a / "manifest.jsonl"), _lines(a / "truth-poses.jsonl")):
        feats = _ego_features(doc, truth["ego_pose"])
        vec = {c: [LineString(v["points"]) for v in rec["vectors"] if v["category"] == c] for c in feats}
        patch = range_box(XR, YR)
        div = shapely.union_all([g.intersection(patch) for g in feats["divider"]])
        bnd = shapely.union_all([g.intersection(range_box(XR, YR, -MARGIN)) for g in feats["boundary"]])
        xs = shapely.union_all([g.intersection(patch) for g in feats["ped_crossing"]])
        for cat, clipped, tol in (("divider", div, 0.01), ("boundary", bnd, 0.05)):
            got = sum(v.length for v in vec[cat])
            assert got == pytest.approx(clipped.length, rel=0.01, abs=0.5), cat
            if vec[cat]:
                assert shapely.union_all(vec[cat]).hausdorff_distance(clipped) < 0.5, cat
            assert all(clipped.distance(Point(p)) < tol for v in vec[cat] for p in v.coords)
        assert len(vec["ped_crossing"]) == len([g for g in getattr(xs, "geoms", [xs]) if not g.is_empty])


def test_edited_run_writes_prior_truth_and_changes(runs):
    e, a = runs["edits"], runs["a"]
    prior = json.loads((e / "town-prior.geojson").read_text())
    now = json.loads((e / "town.geojson").read_text())
    changes = json.loads((e / "changes.geojson").read_text())
    assert prior["features"] == json.loads((a / "town.geojson").read_text())["features"]
    assert now["town"]["edits_seed"] == 4 and changes["profile"] == "scalablemap-changes/1"
    ids_prior = {f["id"] for f in prior["features"]}
    ids_now = {f["id"] for f in now["features"]}
    for f in changes["features"]:
        p = f["properties"]
        assert p["change"] in ("removed", "added", "moved") and p["description"]
        if p["change"] == "removed":
            assert p["element_id"] in ids_prior - ids_now
        elif p["change"] == "added":
            assert p["element_id"] in ids_now - ids_prior
        else:
            assert p["distance_m"] >= 2.0 and "prior_map_geometry" in f
        g = f["geometry"]
        lonlat = np.array(g["coordinates"][0] if g["type"] == "Polygon" else g["coordinates"])
        assert np.all((-72 < lonlat[:, 0]) & (lonlat[:, 0] < -70) & (42 < lonlat[:, 1]) & (lonlat[:, 1] < 43))


@pytest.mark.parametrize(
    "args, option",
    [
        (["--frames", "0"], "--frames"),
        (["--drives", "0"], "--drives"),
        (["--pose-noise", "abc"], "--pose-noise"),
        (["--pose-noise", "0.5,-1"], "--pose-noise"),
        (["--origin", "95,0"], "--origin"),
        (["--town-size", "10x10"], "--town-size"),
        (["--town-edits", "x"], "--town-edits"),
        (["--seed", "5"], "--seed"),
    ],
)
def test_bad_values_exit_2_naming_the_option(tmp_path, capsys, caplog, args, option):
    assert _run("--town", 1, "--out", tmp_path / "o", *args) == 2
    assert option in capsys.readouterr().err + caplog.text
    assert not (tmp_path / "o" / "manifest.jsonl").exists()


def test_a_non_empty_out_needs_overwrite(tmp_path, caplog):
    (tmp_path / "keep.txt").write_text("x")
    assert _run("--town", 1, "--out", tmp_path, "--frames", "1") == 2
    assert "--overwrite" in caplog.text and (tmp_path / "keep.txt").exists()
