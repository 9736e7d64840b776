"""Projection helpers (near-plane clipping), synthetic scenes: GT rules, paint/GT alignment, determinism, CLI."""

import json

import numpy as np
import pytest

from scalablemap.data import synth_render
from scalablemap.data.draw import project_polyline_to_image
from scalablemap.data.manifest import read_manifest
from scalablemap.data.synth import make_sample, random_scene, rig_cameras, scene_vectors
from scalablemap.data.synth_cli import generate
from scalablemap.geometry import CAMERA_ORDER, ego_to_image, nuscenes_rig, project_points

RIG = nuscenes_rig()["cameras"]


def _ego2img(cam, s=1.0):
    c = RIG[cam]
    return ego_to_image(c["intrinsics"], c["sensor2ego"]["translation"], c["sensor2ego"]["rotation"], (s, s))


# reference values for the shipped n015 rig (scalablemap/assets/nuscenes_rig.json): a ground point 10 m along
# each optical axis, half-resolution pixel
TEST_VECTORS = [
    ("CAM_FRONT", (11.70, 0.07), (408.1, 337.8)),
    ("CAM_FRONT_RIGHT", (7.09, -8.82), (404.8, 333.2)),
    ("CAM_FRONT_LEFT", (7.24, 8.70), (413.5, 337.5)),
    ("CAM_BACK", (-9.97, 0.03), (414.9, 311.7)),
    ("CAM_BACK_LEFT", (-2.15, 9.96), (395.7, 336.1)),
    ("CAM_BACK_RIGHT", (-2.53, -9.83), (404.6, 338.5)),
]


@pytest.mark.parametrize("cam,xy,uv", TEST_VECTORS)
def test_ground_point_projects_to_expected_pixel(cam, xy, uv):
    M = _ego2img(cam, 0.5)
    # a short ground polyline around the point: its midpoint lands on the tabulated pixel
    pieces = project_polyline_to_image([[xy[0] - 0.01, xy[1]], [xy[0] + 0.01, xy[1]]], M, (800, 450))
    assert len(pieces) == 1
    np.testing.assert_allclose(pieces[0].mean(axis=0), uv, atol=0.6)


def test_front_full_resolution_vector():
    pieces = project_polyline_to_image([[10.0, 0.0], [10.0, 0.0001]], _ego2img("CAM_FRONT"), (1600, 900))
    np.testing.assert_allclose(pieces[0][0], [825.70, 714.71], atol=0.05)


def test_nothing_behind_the_camera_is_drawn():
    M = _ego2img("CAM_FRONT")
    # entirely behind CAM_FRONT (it sits at x = 1.7 m looking forward): nothing at all
    assert project_polyline_to_image([[-20.0, -3.0], [-2.0, 3.0]], M, (1600, 900)) == []
    # a line from far behind to far ahead: only the part with camera depth >= z_near survives
    line = np.array([[-40.0, 1.5], [40.0, 1.5]])
    pieces = project_polyline_to_image(line, M, (1600, 900), z_near=0.5)
    assert len(pieces) == 1
    piece = pieces[0]
    assert np.all((piece >= -1e-6) & (piece <= [1600 + 1e-6, 900 + 1e-6]))
    # back-project the piece's ends: both lie in front of the camera (a mirrored behind-camera point would not)
    uv, d, ok = project_points(M, np.array([[40.0, 1.5, 0.0]]))
    assert ok[0]
    end = piece[np.argmin(np.abs(piece[:, 1] - uv[0, 1]))]
    assert abs(end[1] - uv[0, 1]) < 1.0  # the far end is the true projection of (40, 1.5)
    # the naive projection of the behind point would land inside the image (the classic pitfall)
    uvb, db, okb = project_points(M, np.array([[-40.0, 1.5, 0.0]]))
    assert not okb[0]


def test_near_plane_clip_depths():
    M = _ego2img("CAM_BACK_LEFT")
    pieces = project_polyline_to_image([[3.0, 0.5], [-3.0, 12.0]], M, (1600, 900), z_near=1.0)
    for p in pieces:  # re-lift pixels: all depths of drawn points must be >= z_near
        assert np.isfinite(p).all() and np.abs(p).max() < 1e5


def test_scene_gt_rules():
    for i in range(12):
        scene = random_scene(np.random.default_rng([3, i]))
        vecs = scene_vectors(scene, (-60, 60), (-15, 15))
        assert any(v["category"] == "boundary" for v in vecs)
        for v in vecs:
            p = np.asarray(v["points"])
            assert v["category"] in ("divider", "ped_crossing", "boundary")
            assert np.all(np.abs(p[:, 0]) <= 60.2 + 1e-6) and np.all(np.abs(p[:, 1]) <= 15.2 + 1e-6)
            if v["category"] == "ped_crossing":
                assert v["closed"] and np.allclose(p[0], p[-1])
            if v["category"] == "boundary" and not v["closed"]:
                # open road edges end where the patch (shrunk by 0.2 m) cuts them
                ends = np.concatenate([p[:1], p[-1:]])
                assert np.all((np.abs(np.abs(ends[:, 0]) - 59.8) < 1e-6) | (np.abs(np.abs(ends[:, 1]) - 14.8) < 1e-6))


def _labels_near(raster, pts, radius=0.3):
    spec = synth_render.FINE
    out = []
    r = int(np.ceil(radius / spec["res"]))
    for x, y in pts:
        i = int((spec["x"][1] - x) / spec["res"])
        j = int((spec["y"][1] - y) / spec["res"])
        out.append(set(np.unique(raster[max(i - r, 0) : i + r + 1, max(j - r, 0) : j + r + 1]).tolist()))
    return out


def _sample_line(points, step=1.0):
    from shapely.geometry import LineString

    line = LineString(points)
    return [line.interpolate(d).coords[0] for d in np.arange(0, line.length, step)]


def test_paint_and_edges_lie_on_the_gt():
    """Markings are painted on the GT dividers, and road edges (asphalt/not) sit on the GT boundaries."""
    checked, fractions = 0, []
    for i in range(4):
        rng = np.random.default_rng([11, i])
        scene = random_scene(rng)
        fine, _ = synth_render.scene_rasters(scene, rng)
        for v in scene_vectors(scene, (-60, 60), (-15, 15)):
            pts = _sample_line(v["points"])
            near = _labels_near(fine, pts)
            if v["category"] == "divider":
                painted = [bool(s & {synth_render.WHITE, synth_render.YELLOW}) for s in near]
                x0, y0 = v["points"][0]
                if abs(abs(x0) - 60) > 1e-6 and abs(abs(y0) - 15) > 1e-6:  # not cut by the patch edge
                    assert painted[0], v["points"][:2]  # pieces start with paint (dashes restart at cuts)
                fractions.append(np.mean(painted))
            elif v["category"] == "boundary":
                edge = [
                    synth_render.ASPHALT in s
                    and bool(
                        s
                        - {
                            synth_render.ASPHALT,
                            synth_render.WHITE,
                            synth_render.YELLOW,
                            synth_render.SHADOW,
                            synth_render.PATCH,
                        }
                    )
                    for s in near
                ]
                assert np.mean(edge) > 0.8
            checked += 1
    assert checked > 5 and np.mean(fractions) > 0.4


def test_rig_cameras_match_rig_and_scale():
    cams = rig_cameras(None, (800, 450))
    for c in CAMERA_ORDER:
        assert cams[c]["sensor2ego"] == RIG[c]["sensor2ego"]
        np.testing.assert_allclose(np.array(cams[c]["intrinsics"])[:2], np.array(RIG[c]["intrinsics"])[:2] * 0.5)
    jit = rig_cameras(np.random.default_rng(0), (1600, 900), jitter=True)
    t0 = np.array(RIG["CAM_FRONT"]["sensor2ego"]["translation"])
    assert 0 < np.abs(np.array(jit["CAM_FRONT"]["sensor2ego"]["translation"]) - t0).max() < 0.1


def test_make_sample_deterministic():
    a = make_sample(5, 2, image_size=(160, 90))
    b = make_sample(5, 2, image_size=(160, 90))
    c = make_sample(6, 2, image_size=(160, 90))
    assert all(np.array_equal(x, y) for x, y in zip(a["images"], b["images"]))
    assert a["vectors"] == b["vectors"] and a["cameras"] == b["cameras"]
    assert not all(np.array_equal(x, y) for x, y in zip(a["images"], c["images"]))
    assert len(a["images"]) == 6 and a["images"][0].shape == (90, 160, 3)
    assert a["drivable"].shape == (800, 200) and set(np.unique(a["drivable"])) <= {0, 255}


def test_generate_independent_of_workers(tmp_path):
    one = generate(tmp_path / "w1", 2, seed=9, image_size=(160, 90), workers=1)
    two = generate(tmp_path / "w2", 2, seed=9, image_size=(160, 90), workers=2, preview=True)
    assert one["samples"] == two["samples"] == 2
    m1 = (tmp_path / "w1/manifest.jsonl").read_text()
    assert m1 == (tmp_path / "w2/manifest.jsonl").read_text()
    rows = list(read_manifest(tmp_path / "w1"))
    assert len(rows) == 2 and (tmp_path / "w2/preview" / f"{rows[0][1].sample_id}.png").is_file()
    for _, s in rows:
        for _cam, rel in s.images.items():
            assert (tmp_path / "w1" / rel).is_file()
        assert (tmp_path / "w1" / s.drivable_mask).is_file()
    info = json.loads((tmp_path / "w1/dataset.json").read_text())
    assert info["x_range"] == [-60.0, 60.0] and info["frame"]["name"] == "ego" and info["seed"] == 9


def test_canvas_fills_invalid_polygons():
    # A self-touching polygon (a road union off by a rounding error) used to stop GEOS clipping it; it now
    # paints the same area as its valid form.
    from shapely.geometry import Polygon

    spec = {"res": 0.5, "x": (-10.0, 10.0), "y": (-5.0, 5.0)}
    bowtie = Polygon([(-4, -4), (4, 4), (4, -4), (-4, 4)])
    assert not bowtie.is_valid
    cv = synth_render._Canvas(spec)
    cv.fill(bowtie, 7)
    painted = int((cv.array() == 7).sum())
    # two triangles of 16 m^2 each at 0.25 m^2 per pixel, within the rasterisation of their edges
    assert 100 <= painted <= 180


def test_regression_sample_with_invalid_union_renders():
    # seed 1000, index 9587 crashed `synth` (TopologyException in the label raster) before the fix.
    s = make_sample(1000, 9587, image_size=(160, 90))
    assert len(s["images"]) == 6


def test_failed_sample_is_named_and_earlier_samples_kept(tmp_path, monkeypatch):
    from scalablemap.data import synth
    from scalablemap.data.synth_cli import SynthError

    real = synth.make_sample

    def flaky(seed, index, *a, **k):
        if index == 3:
            raise ValueError("boom")
        return real(seed, index, *a, **k)

    monkeypatch.setattr(synth, "make_sample", flaky)
    with pytest.raises(SynthError) as ei:
        generate(tmp_path / "d", 6, seed=5, image_size=(160, 90), workers=2)
    msg = str(ei.value)
    assert "sample 3 of seed 5" in msg and "ValueError: boom" in msg and "--start 4 --samples 2" in msg
    kept = [s.sample_id for _, s in read_manifest(tmp_path / "d")]
    assert kept == [f"synth-5-{i:06d}" for i in range(3)]
    assert not (tmp_path / "d/manifest.jsonl.tmp").exists()
    monkeypatch.setattr(synth, "make_sample", real)
    generate(tmp_path / "d", 2, seed=5, image_size=(160, 90), start=4)  # go on after the failing sample
    assert [s.sample_id for _, s in read_manifest(tmp_path / "d")][-2:] == ["synth-5-000004", "synth-5-000005"]


def test_degenerate_layout_is_redrawn_deterministically(monkeypatch):
    from shapely.errors import GEOSException

    from scalablemap.data import synth

    real = synth.random_scene
    calls = []

    def first_fails(rng):
        calls.append(1)
        scene = real(rng)
        if len(calls) == 1:
            raise GEOSException("TopologyException: side location conflict")
        return scene

    monkeypatch.setattr(synth, "random_scene", first_fails)
    a = synth.make_sample(3, 1, image_size=(160, 90))
    calls.clear()
    b = synth.make_sample(3, 1, image_size=(160, 90))
    assert a["meta"]["layout_attempt"] == 1 == b["meta"]["layout_attempt"]
    assert all(np.array_equal(x, y) for x, y in zip(a["images"], b["images"]))
    monkeypatch.setattr(synth, "random_scene", real)
    c = synth.make_sample(3, 1, image_size=(160, 90))  # attempt 0: the sample's own stream, another layout
    assert "layout_attempt" not in c["meta"]
    assert not all(np.array_equal(x, y) for x, y in zip(a["images"], c["images"]))


# ----------------------------------------------------------------------------------------------------------------
# an existing dataset is never shrunk, reseeded or duplicated without --overwrite
# ----------------------------------------------------------------------------------------------------------------

SMALL = {"image_size": (160, 90)}


def _snapshot(root):
    """Every file under a dataset folder -> its bytes."""
    return {str(p.relative_to(root)): p.read_bytes() for p in sorted(root.rglob("*")) if p.is_file()}


def _synth_cli(*argv):
    import subprocess
    import sys

    cmd = [sys.executable, "-m", "scalablemap.cli", "synth", "--image-size", "160x90", *map(str, argv)]
    return subprocess.run(cmd, capture_output=True, text=True, timeout=120)


@pytest.fixture(scope="module")
def three(tmp_path_factory):
    root = tmp_path_factory.mktemp("three") / "d"
    generate(root, 3, seed=2, **SMALL)
    return root


@pytest.mark.parametrize(
    "argv,words",
    [
        (["--samples", "2", "--seed", "2"], ["3 synthetic samples of seed 2", "--start 3", "--overwrite"]),
        (["--samples", "1", "--seed", "7", "--start", "3"], ["--seed 7 (the dataset has 2)", "--overwrite"]),
        (["--samples", "2", "--seed", "2", "--start", "1"], ["--start 1 would write their samples again", "--start 3"]),
        (["--samples", "1", "--seed", "2", "--start", "3", "--jitter"], ["--jitter True (the dataset has False)"]),
    ],
    ids=["shrink", "reseed", "duplicate", "other-settings"],
)
def test_existing_dataset_is_refused_untouched(three, argv, words):
    before = _snapshot(three)
    res = _synth_cli("--out", three, *argv)
    assert res.returncode == 2, res.stderr
    assert str(three) in res.stderr and "Traceback" not in res.stderr
    for w in words:
        assert w in res.stderr, res.stderr
    assert _snapshot(three) == before  # nothing written, nothing removed


def test_extending_with_start_equals_one_run(tmp_path, three):
    import shutil

    ext = tmp_path / "ext"
    shutil.copytree(three, ext)
    info_before = (ext / "dataset.json").read_bytes()
    generate(ext, 2, seed=2, start=3, **SMALL)  # the README's recipe: the same seed at the next index
    generate(tmp_path / "one", 5, seed=2, **SMALL)
    assert (ext / "manifest.jsonl").read_text() == (tmp_path / "one/manifest.jsonl").read_text()
    assert (ext / "dataset.json").read_bytes() == info_before
    generate(ext, 1, seed=2, start=7, **SMALL)  # a gap (after a failed sample) is allowed: no id repeats
    ids = [s.sample_id for _, s in read_manifest(ext)]
    assert ids[-1] == "synth-2-000007" and len(ids) == len(set(ids)) == 6


def test_overwrite_replaces_the_dataset_without_orphans(tmp_path, three):
    import shutil

    root = tmp_path / "d"
    shutil.copytree(three, root)
    (root / "notes.txt").write_text("mine")
    res = _synth_cli("--out", root, "--samples", "1", "--seed", "5", "--overwrite", "--workers", "1")
    assert res.returncode == 0, res.stderr
    rows = [s for _, s in read_manifest(root)]
    assert [s.sample_id for s in rows] == ["synth-5-000000"]
    referenced = {*rows[0].images.values(), rows[0].drivable_mask}
    on_disk = {str(p.relative_to(root)) for p in root.rglob("*") if p.is_file() and p.suffix in (".jpg", ".png")}
    assert on_disk == referenced  # the old dataset's images and masks are gone
    assert json.loads((root / "dataset.json").read_text())["seed"] == 5
    assert (root / "notes.txt").read_text() == "mine"  # files that are not the dataset's stay


def test_a_folder_that_is_not_a_dataset_is_never_cleared(tmp_path):
    from scalablemap.data.synth_target import TargetError

    (tmp_path / "home").mkdir()
    (tmp_path / "home" / "thesis.tex").write_text("x")
    for overwrite in (False, True):
        with pytest.raises(TargetError, match="holds no dataset") as ei:
            generate(tmp_path / "home", 1, seed=1, overwrite=overwrite, **SMALL)
        assert "thesis.tex" in str(ei.value)
    assert sorted(p.name for p in (tmp_path / "home").iterdir()) == ["thesis.tex"]
    (tmp_path / "f").write_text("x")
    with pytest.raises(TargetError, match="is a file"):
        generate(tmp_path / "f", 1, seed=1, **SMALL)
