"""`scalablemap render`: one parser for both pictures, each refusing the other's files and options by name; the
whole-map picture cropped to the area seen with legible text, changes in colours of their own, a moved
crossing's prior place drawn (the diff records it)."""

from __future__ import annotations

import json
import subprocess
import sys

import numpy as np
import pytest
from map_util import ORIGIN, drives, town_features, write_world
from PIL import Image

from scalablemap.client.testing import fake_prediction
from scalablemap.maps.draw import CHANGE_COLOURS, TRUTH, draw_map
from scalablemap.maps.mapfile import TOWN_PROFILE, MapDocument, MapFeature, read_changes, read_map, write_document
from scalablemap.render import COLOURS


def run(*args):
    return subprocess.run(
        [sys.executable, "-m", "scalablemap.cli", *map(str, args)], capture_output=True, text=True, timeout=300
    )


@pytest.fixture(scope="module")
def moved_crossing(tmp_path_factory):
    """The map_util town with its crossing moved 4.8 m along the street, a street far away never driven, a map
    built from the drives and its diff against the prior town."""
    from map_util import street

    root = tmp_path_factory.mktemp("moved")
    prior = town_features()
    far = MapFeature("divider", street(y0=400.0), False, {"element_id": "far"})
    crossing = prior[4]
    moved = MapFeature("ped_crossing", crossing.points + [4.8, 0.0], True, {"element_id": "e4"})
    now = [*prior[:4], moved]
    write_world(root, feats=now, frames=drives(now))
    write_document(root / "town-prior.geojson", MapDocument(TOWN_PROFILE, ORIGIN, [*prior, far], {}))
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
    r = run(
        "map", "diff", "--prior", root / "town-prior.geojson", "--map", root / "map.geojson",
        "--manifest", root / "manifest.jsonl", "--out", root / "changes.geojson",
    )  # fmt: skip
    assert r.returncode == 0, r.stderr
    return root, crossing.points


def test_a_moved_crossing_records_and_draws_its_prior_place(moved_crossing):
    root, prior_ring = moved_crossing
    changes = read_changes(root / "changes.geojson")
    moved = [f for f in changes.features if f.properties.get("change") == "moved" and f.category == "ped_crossing"]
    assert len(moved) == 1, [(f.properties.get("change"), f.category) for f in changes.features]
    prior = moved[0].extra["prior_map_geometry"]
    assert prior["type"] == "Polygon"
    assert np.allclose(np.asarray(prior["coordinates"][0]), prior_ring, atol=0.01)
    img = draw_map(read_map(root / "map.geojson"), None, changes)
    a = np.asarray(img.convert("RGB")).astype(int)
    cyan = np.abs(a - np.array(CHANGE_COLOURS["moved"])).sum(-1) < 40
    # the prior ring's west edge (x = 148 m) lies 4.8 m west of the new one: moved-colour pixels there
    from scalablemap.maps.draw import Canvas, bounds_of

    tracks = (read_map(root / "map.geojson").members.get("map") or {}).get("tracks") or {}
    cv = Canvas(bounds_of([read_map(root / "map.geojson"), changes], tracks))
    u, v = np.round(cv.px(prior_ring[:1] + [0.0, 3.5])[0]).astype(int)
    assert cyan[v - 3 : v + 4, u - 3 : u + 4].any(), "the prior place is not drawn"


def test_change_colours_are_none_of_the_elements_nor_the_truth():
    taken = [*COLOURS.values(), TRUTH]
    for kind, c in CHANGE_COLOURS.items():
        assert min(np.abs(np.array(c) - np.array(t)).sum() for t in taken) > 120, kind
    assert len(set(CHANGE_COLOURS.values())) == 3


def test_the_map_picture_is_cropped_to_the_area_seen_and_its_text_is_legible(moved_crossing, tmp_path):
    root, _ = moved_crossing
    for crop in ("seen", "all"):
        r = run(
            "render", "--map", root / "map.geojson", "--truth", root / "town-prior.geojson", "--changes",
            root / "changes.geojson", "--crop", crop, "--out", tmp_path / f"{crop}.png",
        )  # fmt: skip
        assert r.returncode == 0, r.stderr
    with Image.open(tmp_path / "seen.png") as seen, Image.open(tmp_path / "all.png") as whole:
        # the far street (400 m north) is outside the area seen: the crop is a wide strip, the whole one is tall
        assert seen.width > 2 * seen.height and whole.height > whole.width
        grey = np.abs(np.asarray(seen.convert("RGB")).astype(int) - np.array(TRUTH)).sum(-1) < 10
        assert grey.any()  # the truth is drawn where it is in the crop
        text = np.asarray(seen.convert("L"))[: seen.height // 12] < 100  # the legend band: dark text pixels
    rows = np.nonzero(text.any(axis=1))[0]
    assert rows.size and rows.max() - rows.min() >= 20, "legend text under 20 px tall"  # 10 px before


def test_render_refuses_a_file_of_the_other_kind_naming_the_option(moved_crossing, tmp_path):
    root, _ = moved_crossing
    pred = tmp_path / "p.geojson"
    pred.write_text(json.dumps(fake_prediction("s1")))
    out = tmp_path / "o.png"
    cases = [
        (["--prediction", root / "map.geojson"], "--prediction", "--map"),
        (["--prediction", root / "changes.geojson"], "--prediction", "--changes"),
        (["--map", pred], "--map", "--prediction"),
        (["--map", root / "map.geojson", "--truth", root / "map.geojson"], "--truth", "town"),
        (["--map", root / "map.geojson", "--changes", root / "town-prior.geojson"], "--changes", "change set"),
        (["--map", root / "map.geojson", "--sample", "x"], "--sample", "--prediction"),
        (["--prediction", pred, "--truth", root / "town-prior.geojson"], "--truth", "--map"),
        (["--prediction", pred, "--crop", "all"], "--crop", "--map"),
        (["--prediction", pred, "--map", root / "map.geojson"], "--map", "not allowed with"),
    ]
    for argv, named, hint in cases:
        r = run("render", *argv, "--out", out)
        err = r.stderr.strip()
        assert r.returncode == 2 and "Traceback" not in err, err
        assert err.startswith("scalablemap render: error: ") and len(err.splitlines()) == 1, err
        assert named in err and hint in err, (argv, err)
        assert not out.exists()


def test_render_help_shows_both_pictures_options():
    r = run("render", "--help")
    assert r.returncode == 0
    usage = r.stdout.split("\n\n")[0]
    assert "(--prediction FILE.geojson | --map MAP.geojson)" in " ".join(usage.split())  # one of them, required
    for flag in ("--prediction", "--map", "--truth", "--changes", "--crop", "--sample", "--out"):
        assert flag in r.stdout, flag
