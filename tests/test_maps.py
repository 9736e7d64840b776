"""The map tools on a simulated world (known town, simulated per-frame labels; no model): build, eval, diff,
update, the tile seams, WGS 84 labels, and bad input that names itself."""

from __future__ import annotations

import json
import subprocess
import sys

import numpy as np
import pytest
from map_util import ORIGIN, drives, town_features, write_world

from scalablemap.maps import extract
from scalablemap.maps.build import BuildOptions, build_elements
from scalablemap.maps.draw import CHANGE_COLOURS
from scalablemap.maps.evaluate import evaluate_map
from scalablemap.maps.frames import MapInputError, load_frames
from scalablemap.maps.grid import CELL, TILE
from scalablemap.maps.mapfile import read_map
from scalablemap.maps.pipeline import build_map


def run(*args, cwd=None):
    return subprocess.run(
        [sys.executable, "-m", "scalablemap.cli", *map(str, args)], capture_output=True, text=True, cwd=cwd, timeout=300
    )


@pytest.fixture(scope="module")
def world(tmp_path_factory):
    root = tmp_path_factory.mktemp("world")
    write_world(root)
    r = run(
        "map",
        "build",
        "--labels",
        root / "labels",
        "--manifest",
        root / "manifest.jsonl",
        "--out",
        root / "map.geojson",
    )
    assert r.returncode == 0, r.stderr
    return root


def test_fused_map_beats_single_looks_and_finds_every_element(world):
    rep = evaluate_map(
        world / "map.geojson", world / "town.geojson", world / "manifest.jsonl", labels=[world / "labels"]
    )
    assert rep["map"]["mAP"] >= rep["per_frame"]["mAP"] + 0.10
    whole = rep["map"]["whole_map"]
    assert whole["precision"] >= 0.99 and whole["recall"] >= 0.99
    for c in ("divider", "boundary"):
        assert whole["per_class"][c]["length_covered"] > 0.9


def test_map_is_rfc7946_with_properties_and_a_map_frame_copy(world):
    doc = json.loads((world / "map.geojson").read_text())
    assert doc["type"] == "FeatureCollection" and doc["map_frame"]["origin"]["lat"] == ORIGIN["lat"]
    lon, lat = doc["features"][0]["geometry"]["coordinates"][0]
    assert abs(lon - ORIGIN["lon"]) < 0.01 and abs(lat - ORIGIN["lat"]) < 0.01  # [lon, lat] degrees
    for f in doc["features"]:
        p = f["properties"]
        assert {"category", "observations", "support", "score", "first_seen", "last_seen"} <= set(p)
        assert 0 < p["support"] <= 1 and 0 < p["score"] <= 1 and p["observations"] >= 2
        assert p["first_seen"] <= p["last_seen"]
    # dividers are long polylines along the street, not 120 m pieces per frame
    lengths = [
        np.linalg.norm(np.diff(f["map_geometry"]["coordinates"], axis=0), axis=1).sum()
        for f in doc["features"]
        if f["properties"]["category"] == "divider"
    ]
    assert len(lengths) == 2 and min(lengths) > 250
    mf = json.loads((world / "map.map-frame.geojson").read_text())
    assert [f["geometry"] for f in mf["features"]] == [f["map_geometry"] for f in doc["features"]]


def test_pose_noise_costs_little_with_alignment(tmp_path):
    feats = town_features()
    clean = tmp_path / "clean"
    noisy = tmp_path / "noisy"
    write_world(clean, feats=feats)
    write_world(noisy, feats=feats, pose_noise=(0.7, 0.7), seed=0)  # drive offsets centred: see perturb()
    scores = {}
    for name, root, align in (("clean", clean, True), ("noisy", noisy, True), ("raw", noisy, False)):
        doc, _ = build_map([root / "labels"], manifest=root / "manifest.jsonl", options=BuildOptions(align=align))
        from scalablemap.maps.mapfile import write_document

        write_document(root / f"{name}.geojson", doc)
        scores[name] = evaluate_map(root / f"{name}.geojson", root / "town.geojson", root / "manifest.jsonl")["map"]
    assert scores["noisy"]["mAP"] >= scores["clean"]["mAP"] - 0.05
    assert scores["raw"]["mAP"] < scores["noisy"]["mAP"] - 0.1  # without alignment the drives disagree


def test_lines_cross_tile_borders_as_one_element():
    # a circle of 60 m radius spans four tiles: one closed ring comes out, in both tile orders
    a = np.linspace(0, 2 * np.pi, 400)
    ring = np.stack([60 * np.cos(a), 60 * np.sin(a)], axis=1) + [TILE * CELL, TILE * CELL]
    from scalablemap.maps.grid import sample_line

    mask_cells = np.unique(np.floor(sample_line(ring, 0.1) / CELL).astype(int), axis=0)
    pieces = []
    for ti in (0, 1):
        for tj in (0, 1):
            i0, j0 = ti * TILE - extract.HALO, tj * TILE - extract.HALO
            n = TILE + 2 * extract.HALO
            m = np.zeros((n, n), bool)
            for i, j in mask_cells:
                for di in (-1, 0, 1):
                    for dj in (-1, 0, 1):
                        ii, jj = i + di - i0, j + dj - j0
                        if 0 <= ii < n and 0 <= jj < n:
                            m[ii, jj] = True
            pieces.extend(extract.tile_pieces(m, i0, j0, (ti, tj)))
    assert len(pieces) >= 4
    for order in (pieces, pieces[::-1]):
        lines = extract.stitch(order)
        assert len(lines) == 1 and np.array_equal(lines[0][0], lines[0][-1])
        r = np.linalg.norm(lines[0] - [TILE * CELL, TILE * CELL], axis=1)
        assert np.abs(r - 60).max() < 0.3


def test_wgs84_labels_give_the_same_map(world, tmp_path):
    from scalablemap.formats.geojson import to_wgs84
    from scalablemap.geo import GeoReference, MapOrigin
    from scalablemap.labelfolder import read_label_folder

    out = tmp_path / "wgs"
    out.mkdir()
    for rec in read_label_folder(world / "labels"):
        ref = GeoReference(rec.ego_pose, MapOrigin(ORIGIN["lat"], ORIGIN["lon"]))
        (out / rec.path.name).write_text(json.dumps(to_wgs84(rec.document, ref)))
    a, _ = build_map([world / "labels"], manifest=world / "manifest.jsonl")
    b, _ = build_map([out], manifest=world / "manifest.jsonl")
    assert len(a.features) == len(b.features)
    for fa, fb in zip(a.features, b.features):
        assert fa.category == fb.category and len(fa.points) == len(fb.points)
        assert np.abs(fa.points - fb.points).max() < 0.01


def test_prior_update_keeps_ids_and_adds_observations(world, tmp_path):
    out = tmp_path / "updated.geojson"
    r = run(
        "map",
        "build",
        "--labels",
        world / "labels",
        "--manifest",
        world / "manifest.jsonl",
        "--prior",
        world / "map.geojson",
        "--out",
        out,
    )
    assert r.returncode == 0, r.stderr
    prior, new = read_map(world / "map.geojson"), read_map(out)
    assert [f.element_id for f in new.features] == [f.element_id for f in prior.features]
    for p, n in zip(prior.features, new.features):
        assert n.properties["observations"] == 2 * p.properties["observations"]


def test_bad_input_names_itself(world, tmp_path):
    empty = tmp_path / "empty"
    empty.mkdir()
    r = run("map", "build", "--labels", empty, "--out", tmp_path / "m.geojson")
    assert r.returncode == 2 and "no labelled samples" in r.stderr and "Traceback" not in r.stderr
    # labels without poses and no manifest
    nopose = tmp_path / "nopose"
    nopose.mkdir()
    for p in sorted((world / "labels").glob("*.geojson"))[:3]:
        d = json.loads(p.read_text())
        d.pop("global_frame")
        (nopose / p.name).write_text(json.dumps(d))
    r = run("map", "build", "--labels", nopose, "--out", tmp_path / "m.geojson")
    assert r.returncode == 2 and "no ego pose" in r.stderr and "--manifest" in r.stderr
    # a truth file that is not a town
    r = run(
        "map",
        "eval",
        "--map",
        world / "map.geojson",
        "--truth",
        world / "map.geojson",
        "--manifest",
        world / "manifest.jsonl",
    )
    assert r.returncode == 2 and "not a town truth" in r.stderr
    # a manifest that does not match the labels
    other = tmp_path / "other.jsonl"
    lines = (world / "manifest.jsonl").read_text().splitlines()[:5]
    other.write_text("\n".join(lines) + "\n")
    r = run("map", "build", "--labels", world / "labels", "--manifest", other, "--out", tmp_path / "m.geojson")
    assert r.returncode == 2 and "does not match the labels" in r.stderr
    r = run("map", "build", "--labels", world / "labels", "--out", tmp_path / "nofolder" / "m.geojson")
    assert r.returncode == 2 and "does not exist" in r.stderr


def test_crossings_are_fused_polygons():
    feats = town_features()
    from scalablemap.maps.simulate import LabelNoise, observe

    frames = drives(feats)
    rng = np.random.default_rng(3)
    for f in frames:
        f.elements = observe(f, feats, rng, LabelNoise())
    els = build_elements(frames, BuildOptions())
    cr = [e for e in els if e.category == "ped_crossing"]
    assert len(cr) == 1 and cr[0].closed
    truth = feats[-1].points[:-1].mean(axis=0)
    assert np.linalg.norm(cr[0].points[:-1].mean(axis=0) - truth) < 0.5
    with pytest.raises(MapInputError):
        load_frames([])


def _edited_world(root):
    """The town of map_util with three edits, and a street far away that the drives never see."""
    from map_util import _offset, street

    from scalablemap.maps.mapfile import CHANGES_PROFILE, TOWN_PROFILE, MapDocument, MapFeature, write_document

    prior = town_features()
    far = MapFeature("divider", street(y0=400.0), False, {"element_id": "far"})
    prior_doc = MapDocument(TOWN_PROFILE, ORIGIN, [*prior, far], {})
    c = street()
    moved = MapFeature("boundary", _offset(c, -10.0), False, {"element_id": "e3"})
    added = MapFeature("divider", _offset(c, -3.5), False, {"element_id": "new0"})
    now = [prior[0], prior[1], prior[2], moved, added]  # the crossing e4 is gone
    write_world(root, feats=now, frames=drives(now))
    write_document(root / "town-prior.geojson", prior_doc)
    truth = [
        MapFeature("ped_crossing", prior[4].points, True, {"change": "removed", "element_id": "e4"}),
        MapFeature("boundary", moved.points, False, {"change": "moved", "element_id": "e3", "distance_m": 3.0}),
        MapFeature("divider", added.points, False, {"change": "added", "element_id": "new0"}),
    ]
    write_document(root / "changes.geojson", MapDocument(CHANGES_PROFILE, ORIGIN, truth, {}))


def test_diff_finds_the_edits_and_never_calls_unseen_removed(tmp_path):
    _edited_world(tmp_path)
    r = run(
        "map",
        "build",
        "--labels",
        tmp_path / "labels",
        "--manifest",
        tmp_path / "manifest.jsonl",
        "--out",
        tmp_path / "map.geojson",
    )
    assert r.returncode == 0, r.stderr
    r = run(
        "map",
        "diff",
        "--prior",
        tmp_path / "town-prior.geojson",
        "--map",
        tmp_path / "map.geojson",
        "--manifest",
        tmp_path / "manifest.jsonl",
        "--out",
        tmp_path / "changes-found.geojson",
        "--truth-changes",
        tmp_path / "changes.geojson",
        "--json",
        tmp_path / "score.json",
    )
    assert r.returncode == 0, r.stderr
    score = json.loads((tmp_path / "score.json").read_text())
    assert score["precision"] >= 0.9 and score["recall"] == 1.0, score
    assert score["by_kind"]["removed"]["still_in_new_map"] == 0  # the crossing's paint is gone from the new map
    found = json.loads((tmp_path / "changes-found.geojson").read_text())["features"]
    kinds = {(f["properties"]["change"], f["properties"]["category"]) for f in found}
    assert {("removed", "ped_crossing"), ("moved", "boundary"), ("added", "divider")} <= kinds
    assert not any(f["properties"].get("element_id") == "far" for f in found)  # never seen: never removed
    moved = [f for f in found if f["properties"]["change"] == "moved"]
    assert all(2.5 <= f["properties"]["distance_m"] <= 3.5 for f in moved)
    assert all("observations" in f["properties"]["evidence"] for f in found)
    # without a manifest the map's own coverage bounds what is judged
    r = run(
        "map",
        "diff",
        "--prior",
        tmp_path / "town-prior.geojson",
        "--map",
        tmp_path / "map.geojson",
        "--out",
        tmp_path / "c2.geojson",
    )
    assert r.returncode == 0 and "far" not in (tmp_path / "c2.geojson").read_text()
    # the picture
    r = run(
        "render",
        "--map",
        tmp_path / "map.geojson",
        "--changes",
        tmp_path / "changes-found.geojson",
        "--out",
        tmp_path / "changes.png",
    )
    assert r.returncode == 0, r.stderr
    from PIL import Image

    with Image.open(tmp_path / "changes.png") as im:
        px = np.asarray(im.convert("RGB")).reshape(-1, 3)
    assert ((px == CHANGE_COLOURS["removed"]).all(axis=1)).sum() > 50  # removed, in its own colour


def test_diff_refuses_what_is_not_a_map(world, tmp_path):
    r = run(
        "map",
        "diff",
        "--prior",
        world / "manifest.jsonl",
        "--map",
        world / "map.geojson",
        "--out",
        tmp_path / "c.geojson",
    )
    assert r.returncode == 2 and "not JSON" in r.stderr and "Traceback" not in r.stderr
    other = json.loads((world / "map.geojson").read_text())
    other["map_frame"]["origin"] = {"lat": 1.0, "lon": 2.0, "ellipsoid": "wgs84"}
    (tmp_path / "other.geojson").write_text(json.dumps(other))
    r = run(
        "map",
        "diff",
        "--prior",
        tmp_path / "other.geojson",
        "--map",
        world / "map.geojson",
        "--out",
        tmp_path / "c.geojson",
    )
    assert r.returncode == 2 and "different origins" in r.stderr


def test_ray_build_equals_local_even_when_a_worker_dies(world, tmp_path):
    """One Ray worker process is killed (SIGKILL) in its first tile task; Ray runs the task again elsewhere and
    the map is the local build's."""
    pytest.importorskip("ray")
    import os

    once = tmp_path / "worker-killed"
    env = dict(os.environ, SCALABLEMAP_MAP_FAULT="ray-tile", SCALABLEMAP_MAP_FAULT_ONCE=str(once))
    argv = ["map", "build", "--engine", "ray", "--labels", world / "labels", "--manifest", world / "manifest.jsonl"]
    r = subprocess.run(
        [sys.executable, "-m", "scalablemap.cli", *map(str, argv), "--out", str(tmp_path / "ray.geojson")],
        capture_output=True,
        text=True,
        timeout=600,
        env=env,
    )
    assert r.returncode == 0, r.stderr
    assert once.exists()  # the fault fired: a worker died mid-build
    a = json.loads((world / "map.geojson").read_text())["features"]
    b = json.loads((tmp_path / "ray.geojson").read_text())["features"]
    assert len(a) == len(b)
    for fa, fb in zip(a, b):
        assert fa["properties"] == fb["properties"]
        pa, pb = fa["map_geometry"]["coordinates"], fb["map_geometry"]["coordinates"]
        assert np.abs(np.asarray(pa, dtype=float) - np.asarray(pb, dtype=float)).max() <= 0.01


def test_more_frames_of_one_area_give_the_same_map_and_bench_reports_memory(tmp_path):
    from types import SimpleNamespace

    from scalablemap.bench.map_bench import run

    args = SimpleNamespace(streets=1, length=160.0, scales=[1, 2], ray=False, workdir=str(tmp_path), json=None)
    out = run(args, log=lambda *_: None)
    assert out["frames_ratio"] == 2.0
    assert all(r["peak_rss_mb"] > 20 and r["frames_per_s"] > 0 for r in out["results"])
    one, two = (json.loads((tmp_path / f"map-x{k}-local.geojson").read_text())["features"] for k in (1, 2))
    cats = [sorted(f["properties"]["category"] for f in m) for m in (one, two)]
    assert cats[0] == cats[1] and "ped_crossing" in cats[0]  # twice the drives over one street: the same map


def test_a_removal_the_new_map_still_has_is_counted_apart():
    """A removed divider the new build still draws is invisible against any prior: the score counts it apart."""
    from shapely.geometry import box

    from scalablemap.formats.mapworld import CHANGES_PROFILE, MAP_PROFILE
    from scalablemap.maps.diff import SeenArea, score_changes
    from scalablemap.maps.mapfile import MapDocument, MapFeature

    line = np.array([[0.0, 0.0], [40.0, 0.0]])
    gone = MapFeature("divider", line, False, {"change": "removed", "element_id": "d1"})
    other = MapFeature("divider", line + [0.0, 50.0], False, {"change": "removed", "element_id": "d2"})
    truth = MapDocument(CHANGES_PROFILE, ORIGIN, [gone, other], {})
    seen = SeenArea(box(-50, -50, 100, 100))
    still = MapDocument(MAP_PROFILE, ORIGIN, [MapFeature("divider", line + [0.0, 0.4], False, {})], {})
    removed = score_changes([], truth, seen, still)["by_kind"]["removed"]
    assert removed["known_in_area_seen"] == 2 and removed["still_in_new_map"] == 1
    assert removed["still_in_new_map_recalled"] == 0
    assert "still_in_new_map" not in score_changes([], truth, seen)["by_kind"]["removed"]
