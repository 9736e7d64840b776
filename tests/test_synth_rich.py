"""The rich and distractors scene styles of `scalablemap synth` (issue 25): ground truth unchanged, deterministic,
every effect family visible where it should be, the clean style unchanged, option errors, town frames.

"The same sample" across machines: its ground truth (vectors, drivable mask) and metadata are exact, on every
CPU; its images are the same within a tolerance (`image_differences`), since the drawing's float arithmetic
rounds differently on another instruction set. Comparisons inside one process (deterministic, another style)
stay exact.

Frame: nuScenes ego frame (x forward, y left, z up, metres). Small images keep this file well under a minute.
"""

from __future__ import annotations

import hashlib
import json
from pathlib import Path

import numpy as np
import pytest

from scalablemap.data.rich_effects import EFFECTS, EffectsError, parse_effects, resolve_effects
from scalablemap.data.synth import make_sample, random_scene, rig_cameras

SIZE = (320, 180)
SEED, INDEX = 11, 2
# make_sample(7, 3, ...) of the clean style, made by the code before the styles existed (commit 960f7f9):
# the ground truth and the metadata exactly (they do not depend on the image size), and the six images at
# 160 x 90 as one PNG (row 1: the cameras 0-2 of CAMERA_ORDER, row 2: 3-5), drawn on a 2-core AVX2-only EPYC
CLEAN_VECTORS_SHA = "410a24b9850cdc88a931560ca1366ba57758509398ad4697e4d243736ccdf60f"
CLEAN_DRIVABLE_SHA = "cd9efc53af7b9eceecfe4c85c435bfcd3b407a072cab376187b4bf0f0575098c"
CLEAN_META = {"generator": "scalablemap.synth", "seed": 7, "index": 3, "traffic": "left", "junction": False,
              "lanes": [1, 1], "median": "dashed_yellow", "vehicles": 4, "buildings": 19, "crossings": 1,
              "surround": "sidewalk"}  # fmt: skip
CLEAN_IMAGES = Path(__file__).with_name("golden_synth_clean.png")
# images are the same within these: another CPU rounds the drawing's float arithmetic differently, which moves
# a pixel's edge blend by a grey level or two; a changed drawing (an element moved, recoloured, gone) does not
MEAN_GREY = 0.5  # the largest mean absolute difference, in grey levels (0-255)
FAR_GREY, FAR_FRACTION = 8, 0.001  # at most 0.1 % of the pixel values may differ by more than 8 grey levels


def _digest(images) -> str:
    return hashlib.sha256(b"".join(a.tobytes() for a in images)).hexdigest()


@pytest.fixture(scope="module")
def variants():
    """One sample in the clean style, the rich style, and with each effect family alone."""
    out = {"clean": make_sample(SEED, INDEX, SIZE), "rich": make_sample(SEED, INDEX, SIZE, style="rich")}
    for e in EFFECTS:
        out[e] = make_sample(SEED, INDEX, SIZE, style="rich", effects=(e,))
    return out


def test_ground_truth_is_the_clean_samples_with_every_effect(variants):
    clean = variants["clean"]
    for name, s in variants.items():
        assert s["vectors"] == clean["vectors"], f"{name}: the ground truth changed"
        assert np.array_equal(s["drivable"], clean["drivable"]), f"{name}: the drivable mask changed"
        assert s["cameras"] == clean["cameras"]
    assert {v["category"] for v in clean["vectors"]} <= {"divider", "ped_crossing", "boundary"}


def test_every_effect_changes_the_images_and_is_recorded(variants):
    clean = _digest(variants["clean"]["images"])
    for e in EFFECTS + ("rich",):
        s = variants[e]
        assert _digest(s["images"]) != clean, f"{e}: the images equal the clean style's"
        assert s["meta"]["scene_style"] == "rich"
    assert variants["traffic"]["meta"]["effects"] == ["traffic"]
    assert variants["rich"]["meta"]["effects"] == list(EFFECTS)
    assert "scene_style" not in variants["clean"]["meta"]


def test_rich_sample_is_deterministic(variants):
    again = make_sample(SEED, INDEX, SIZE, style="rich")
    assert _digest(again["images"]) == _digest(variants["rich"]["images"])
    assert again["jpeg_quality"] == variants["rich"]["jpeg_quality"]
    assert again["meta"] == variants["rich"]["meta"]


def image_differences(recorded: np.ndarray, got: np.ndarray) -> list[str]:
    """Why two pictures are not the same within the tolerances ([] when they are)."""
    if recorded.shape != got.shape or recorded.dtype != got.dtype:
        return [f"shape {recorded.shape} {recorded.dtype} became {got.shape} {got.dtype}"]
    d = np.abs(recorded.astype(np.int16) - got.astype(np.int16))
    out = []
    if d.mean() > MEAN_GREY:
        out.append(f"mean absolute difference {d.mean():.3f} grey levels > {MEAN_GREY}")
    if (d > FAR_GREY).mean() > FAR_FRACTION:
        out.append(f"{(d > FAR_GREY).mean():.4%} of the values differ by more than {FAR_GREY} (> {FAR_FRACTION:.1%})")
    return out


def _mosaic(images) -> np.ndarray:
    return np.concatenate([np.concatenate(images[:3], axis=1), np.concatenate(images[3:], axis=1)], axis=0)


def test_clean_style_is_unchanged():
    from PIL import Image

    s = make_sample(7, 3, (160, 90))
    assert hashlib.sha256(json.dumps(s["vectors"]).encode()).hexdigest() == CLEAN_VECTORS_SHA
    assert hashlib.sha256(np.ascontiguousarray(s["drivable"]).tobytes()).hexdigest() == CLEAN_DRIVABLE_SHA
    assert s["meta"] == CLEAN_META and s["jpeg_quality"] == [90] * 6
    assert image_differences(np.asarray(Image.open(CLEAN_IMAGES)), _mosaic(s["images"])) == []
    assert make_sample(7, 3, SIZE)["vectors"] == s["vectors"]  # the ground truth does not depend on the size


def test_the_image_tolerance_sees_a_real_change():
    from PIL import Image

    recorded = np.asarray(Image.open(CLEAN_IMAGES))
    rng = np.random.default_rng(0)
    jitter = recorded.astype(np.int16) + rng.integers(-1, 2, recorded.shape) * (rng.random(recorded.shape) < 0.2)
    assert image_differences(recorded, np.clip(jitter, 0, 255).astype(np.uint8)) == []  # another CPU's rounding
    moved = recorded.copy()
    moved[100:112, 200:220] = 255 - moved[100:112, 200:220]  # a small element redrawn: 240 pixels of 86 400
    assert image_differences(recorded, moved)
    assert image_differences(recorded, np.roll(recorded, 1, axis=1))  # everything shifted by one pixel
    assert image_differences(recorded, recorded[:, :-1])


def _layer(seed, index, effects):
    from scalablemap.data.rich_effects import effect_streams
    from scalablemap.data.rich_render import build_layer

    scene = random_scene(np.random.default_rng([seed, index]))
    layer = build_layer(effect_streams([seed, index, 0]), effects, scene.roads, scene.area, scene.crossings,
                        scene.boxes, scene.style, 6)  # fmt: skip
    return scene, layer


def _project(cam, pts):
    from scalablemap.geometry import quat_to_rot

    K = np.asarray(cam["intrinsics"])
    R = quat_to_rot(cam["sensor2ego"]["rotation"])
    t = np.asarray(cam["sensor2ego"]["translation"])
    c = (np.asarray(pts, dtype=np.float64) - t) @ R
    return (c @ K.T)[:, :2] / c[:, 2:3], c[:, 2]


def test_traffic_changes_pixels_inside_a_placed_vehicle(variants):
    scene, layer = _layer(SEED, INDEX, ("traffic",))
    cams = rig_cameras(None, SIZE)
    cam = cams["CAM_FRONT"]
    W, H = SIZE
    # the object nearest to the front camera whose centre it sees: nothing can hide it
    seen = []
    for o in layer.objects:
        b = o.parts[0]
        uv, depth = _project(cam, [[b.x, b.y, b.z0 + b.height / 2]])
        if depth[0] > 3 and 2 <= uv[0, 0] < W - 2 and 2 <= uv[0, 1] < H - 2:
            seen.append((depth[0], o, uv[0]))
    assert seen, "no object in front of the camera"
    depth, obj, (u, v) = min(seen, key=lambda s: s[0])
    assert obj.kind != "building" and obj not in layer.objects[: len(scene.boxes)], "the nearest is a clean box"
    a = variants["clean"]["images"][0].astype(int)
    b = variants["traffic"]["images"][0].astype(int)
    patch = (slice(int(v) - 1, int(v) + 2), slice(int(u) - 1, int(u) + 2))
    assert np.abs(a[patch] - b[patch]).mean() > 10, "the vehicle did not change the pixels at its centre"


def test_traffic_is_never_on_the_ego_and_never_overlaps():
    from scalablemap.data.rich_scene import EGO_BOX

    for index in range(3):
        scene, layer = _layer(5, index, ("traffic",))
        fps = [o.footprint for o in layer.objects[len(scene.boxes) :]]
        assert len(fps) > 5
        assert not any(fp.intersects(EGO_BOX) for fp in fps)
        for i, a in enumerate(fps):
            assert not any(a.intersects(b) for b in fps[i + 1 :])


def test_a_cast_shadow_darkens_the_ground():
    from shapely.geometry import Point

    from scalablemap.data.synth_render import FINE

    scene, layer = _layer(SEED, INDEX, ("traffic", "shadows"))
    if layer.light.mode == "overcast":  # pick a sample with sun
        scene, layer = _layer(SEED, INDEX + 1, ("traffic", "shadows"))
    assert layer.light.shadow > 0 and layer.shadows
    h, w = 2560, 1440
    rgb = np.full((h, w, 3), 120, np.uint8)
    out = layer.shade(rgb, FINE)
    fps = [o.footprint for o in layer.objects]
    inside = None
    for p in layer.shadows:
        pt = p.buffer(-0.5).representative_point() if not p.buffer(-0.5).is_empty else None
        if pt is not None and abs(pt.x) < 60 and abs(pt.y) < 34 and not any(f.contains(pt) for f in fps):
            inside = pt
            break
    assert inside is not None
    row, col = int((FINE["x"][1] - inside.x) / FINE["res"]), int((FINE["y"][1] - inside.y) / FINE["res"])
    assert out[row, col, 0] < 120 * (1 - 0.8 * layer.light.shadow)
    lit = [Point(x, y) for x in range(-60, 61, 3) for y in range(-34, 35, 3)]
    far = next(q for q in lit if all(q.distance(p) > 1.0 for p in layer.shadows))
    row, col = int((FINE["x"][1] - far.x) / FINE["res"]), int((FINE["y"][1] - far.y) / FINE["res"])
    assert out[row, col, 0] == 120


def test_distractor_style_has_no_dividers_and_paints_on_the_road():
    from scalablemap.data.rich_render import WORN
    from scalablemap.data.synth_render import ASPHALT, FINE, PATCH, WHITE, YELLOW, scene_rasters

    s = make_sample(SEED, INDEX, SIZE, style="distractors")
    clean = make_sample(SEED, INDEX, SIZE)
    assert any(v["category"] == "divider" for v in clean["vectors"])
    assert not any(v["category"] == "divider" for v in s["vectors"])
    assert [v for v in s["vectors"] if v["category"] != "divider"] == [
        v for v in clean["vectors"] if v["category"] != "divider"
    ]
    assert s["meta"]["effects"] == ["distractors"] and s["meta"]["distractor_markings"] > 0
    scene, layer = _layer(SEED, INDEX, ("distractors",))
    rng = np.random.default_rng([SEED, INDEX, 99])
    scene.paint = []
    base, _ = scene_rasters(scene, rng)
    painted = layer.overlay(base, FINE)
    added = (painted != base) & np.isin(painted, [WHITE, YELLOW, WORN])
    assert added.sum() > 1000, "no distractor paint in the ground raster"  # an arrow is ~500 pixels
    assert np.isin(base[added], [ASPHALT, PATCH]).all(), "paint outside the road"


def test_surfaces_add_labels_and_sensor_sets_jpeg_quality(variants):
    from scalablemap.data.rich_render import CRACK, KERB_FACE, TAR
    from scalablemap.data.synth_render import FINE, scene_rasters

    scene, layer = _layer(SEED, INDEX, ("surfaces",))
    base, _ = scene_rasters(scene, np.random.default_rng(0))
    labels = set(np.unique(layer.overlay(base, FINE)).tolist())
    assert {TAR, KERB_FACE} <= labels or {CRACK, KERB_FACE} <= labels
    q = variants["sensor"]["jpeg_quality"]
    assert len(q) == 6 and all(50 <= v <= 95 for v in q) and len(set(q)) > 1
    assert variants["traffic"]["jpeg_quality"] == [90] * 6


def test_effects_validation():
    assert parse_effects("shadows,traffic") == ("traffic", "shadows")
    assert parse_effects(None) is None
    for bad, words in (("traffic,,sensor", "empty"), ("trafic", "unknown effect 'trafic'")):
        with pytest.raises(EffectsError, match=words):
            parse_effects(bad)
    with pytest.raises(EffectsError, match="needs --scene-style rich"):
        resolve_effects("clean", ("traffic",))
    with pytest.raises(EffectsError, match="must include distractors"):
        resolve_effects("distractors", ("traffic",))
    with pytest.raises(EffectsError, match="choose one of"):
        resolve_effects("fancy", None)
    assert resolve_effects("rich", None) == EFFECTS
    assert resolve_effects("distractors", None) == ("distractors",)


@pytest.mark.parametrize(
    "argv, words",
    [
        (["--effects", "traffic"], "--effects needs --scene-style rich"),
        (["--scene-style", "rich", "--effects", "rain"], "unknown effect 'rain'"),
        (["--scene-style", "distractors", "--effects", "sensor"], "must include distractors"),
        (["--town", "3", "--scene-style", "distractors"], "does not apply to town mode"),
    ],
)
def test_cli_rejects_bad_effects(tmp_path, caplog, argv, words):
    from scalablemap.cli import main

    if "--town" in argv:
        pytest.importorskip("pyproj")
    extra = [] if "--town" in argv else ["--samples", "1"]
    assert main(["synth", "--out", str(tmp_path / "d"), *extra, *argv]) == 2
    assert words in caplog.text
    assert not (tmp_path / "d").exists()


def test_extension_refuses_another_style(tmp_path):
    from scalablemap.data.synth_target import TargetError, check_target

    (tmp_path / "dataset.json").write_text(
        json.dumps(
            {
                "generator": "scalablemap.synth",
                "seed": 1,
                "range": "long",
                "image_size": [320, 180],
                "jitter": False,
                "scene_style": "rich",
                "effects": ["traffic"],
            }
        )  # fmt: skip
    )
    (tmp_path / "manifest.jsonl").write_text(json.dumps({"sample_id": "synth-1-000000"}) + "\n")
    kw = dict(seed=1, start=1, range_name="long", image_size=(320, 180), jitter=False, overwrite=False)
    assert check_target(tmp_path, **kw, scene_style="rich", effects=("traffic",)) == "extend"
    with pytest.raises(TargetError, match="--scene-style clean \\(the dataset has rich\\)"):
        check_target(tmp_path, **kw)
    with pytest.raises(TargetError, match="--effects traffic,shadows \\(the dataset has traffic\\)"):
        check_target(tmp_path, **kw, scene_style="rich", effects=("traffic", "shadows"))


def test_cli_writes_the_style_into_dataset_json(tmp_path):
    from scalablemap.data.synth_cli import generate

    generate(tmp_path / "r", 1, seed=4, image_size=SIZE, scene_style="rich", effects=("sensor",))
    info = json.loads((tmp_path / "r" / "dataset.json").read_text())
    assert info["scene_style"] == "rich" and info["effects"] == ["sensor"]
    line = json.loads((tmp_path / "r" / "manifest.jsonl").read_text())
    assert line["meta"]["scene_style"] == "rich"


def test_town_frames_render_in_the_rich_style():
    from scalablemap.data.town import build_town
    from scalablemap.data.town_drives import plan_drives
    from scalablemap.data.town_render import frame_vectors, render_frame, render_frame_styled

    town = build_town(3, (300.0, 300.0))
    drive = plan_drives(town, 1, 2, 3)[0]
    pose = (float(drive.xy[1, 0]), float(drive.xy[1, 1]), float(drive.yaw[1]))
    words = [3, 8, 0, 1]
    clean = render_frame(town, pose, SIZE, np.random.default_rng([3, 7, 0, 1]))
    same, q, _ = render_frame_styled(town, pose, SIZE, np.random.default_rng([3, 7, 0, 1]), "clean", (), words)
    assert _digest(same) == _digest(clean) and q == [90] * 6
    rich, q, info = render_frame_styled(town, pose, SIZE, np.random.default_rng([3, 7, 0, 1]), "rich", EFFECTS, words)
    again, _, _ = render_frame_styled(town, pose, SIZE, np.random.default_rng([3, 7, 0, 1]), "rich", EFFECTS, words)
    assert _digest(rich) != _digest(clean) and _digest(rich) == _digest(again)
    assert info["rich_objects"] > 0
    assert frame_vectors(town, pose)  # the ground truth does not depend on the style (it takes none)


def test_kerb_faces_face_the_road():
    from shapely.geometry import Point

    from scalablemap.data.rich_scene import kerb_faces

    scene = random_scene(np.random.default_rng([SEED, INDEX]))
    quads = kerb_faces(scene.area, 0.14)
    assert len(quads) > 20 and np.allclose(quads[:, 2:, 2], 0.14) and np.allclose(quads[:, :2, 2], 0.0)
    inside = 0
    for q in quads[::5]:
        a, b = q[0, :2], q[1, :2]
        e = (b - a) / np.linalg.norm(b - a)
        mid, left = (a + b) / 2, np.array([-e[1], e[0]])
        inside += scene.area.contains(Point(*(mid + 0.3 * left))) and not scene.area.contains(
            Point(*(mid - 0.3 * left))
        )
    assert inside >= 0.9 * len(quads[::5]), "kerb faces must point into the road"


def test_every_painted_word_has_its_letters():
    from scalablemap.data.distractors import FONT, WORDS

    assert set("".join(WORDS).replace(" ", "")) <= set(FONT)


def test_a_frame_without_roads_renders():
    """A town frame can be far from every street: the effects then place nothing along roads, and still render."""
    from shapely.geometry import Polygon

    from scalablemap.data.rich_effects import effect_streams
    from scalablemap.data.rich_render import build_layer, render_layer
    from scalablemap.data.synth_render import random_palette, scene_rasters

    scene = random_scene(np.random.default_rng([SEED, INDEX]))
    layer = build_layer(effect_streams([1, 2, 3]), EFFECTS, [], Polygon(), [], [], scene.style, 6)
    assert layer.objects == [] and not any(lab for _, lab, tg, _ in layer.ground if tg == "road")
    rng = np.random.default_rng(0)
    fine, coarse = scene_rasters(scene, rng)
    images, quality = render_layer(layer, fine, coarse, random_palette(rng, scene), rig_cameras(None, SIZE), SIZE, rng)
    assert len(images) == 6 and images[0].shape == (SIZE[1], SIZE[0], 3) and len(quality) == 6


def test_a_nearer_object_hides_a_farther_one():
    """Painter's order per camera: on the front camera's axis a red car 12 m ahead hides a blue bus at 25 m."""
    from PIL import Image

    from scalablemap.data.rich_effects import draw_lighting
    from scalablemap.data.rich_render import draw_objects
    from scalablemap.data.rich_scene import Obj, car_model
    from scalablemap.data.synth import Box3D
    from scalablemap.geometry import quat_to_rot

    cam = rig_cameras(None, SIZE)["CAM_FRONT"]
    K, R = np.asarray(cam["intrinsics"]), quat_to_rot(cam["sensor2ego"]["rotation"])
    t = np.asarray(cam["sensor2ego"]["translation"])
    far = Obj([Box3D(25.0, 0.0, 0.0, 12.0, 2.5, 3.2, (0, 0, 255))], "vehicle")
    near = car_model(12.0, 0.0, 0.0, 4.5, 1.9, 1.6, (255, 0, 0))
    light = draw_lighting(np.random.default_rng(0), False)
    uv, _ = _project(cam, [[10.0, 0.0, 0.8]])  # the near car's rear face, at body height
    for order in ([far, near], [near, far]):  # whatever the list order
        img = Image.new("RGB", SIZE, (0, 0, 0))
        draw_objects(img, K, R, t, order, light, 1.0)
        r, g, b = img.getpixel((int(uv[0, 0]), int(uv[0, 1])))
        assert r > 100 and b < 50, (r, g, b)


def test_town_dataset_records_the_style(tmp_path):
    pytest.importorskip("pyproj")
    from scalablemap.data.town_cli import generate_town

    out = tmp_path / "town"
    generate_town(out, 3, drives=1, frames=1, town_size=(300.0, 300.0), image_size=(160, 90),
                  scene_style="rich", effects=("traffic", "sensor"))  # fmt: skip
    info = json.loads((out / "dataset.json").read_text())
    assert info["scene_style"] == "rich" and info["effects"] == ["traffic", "sensor"]
    meta = json.loads((out / "manifest.jsonl").read_text().splitlines()[0])["meta"]
    assert meta["scene_style"] == "rich" and meta["effects"] == ["traffic", "sensor"]


def test_sensor_effects_vignette_blur_and_differ_per_camera():
    from scalablemap.data.rich_effects import SensorLook, apply_sensor, draw_sensor

    flat = np.full((90, 160, 3), 128, np.uint8)
    look = SensorLook(1.0, np.ones(3), 0.4, None, 0.0, 90)
    out = apply_sensor(flat, look, np.zeros((100, 200, 3), np.float32), np.random.default_rng(0)).astype(int)
    assert out[45, 80, 0] >= 127 and out[0, 0, 0] < 110, "vignetting darkens the corners, not the centre"
    edge = np.zeros((20, 40, 3), np.uint8)
    edge[:, 20:] = 200
    blurred = apply_sensor(edge, SensorLook(1.0, np.ones(3), 0.0, (4, 0), 0.0, 90), np.zeros((1, 1, 3), np.float32),
                           np.random.default_rng(0))  # fmt: skip
    assert 0 < blurred[10, 18, 0] < 200, "motion blur spreads an edge along its direction"
    sensors = draw_sensor(np.random.default_rng(5), 6)
    assert len({round(s.exposure, 4) for s in sensors}) == 6 and len({s.jpeg_quality for s in sensors}) > 1


def test_lighting_modes():
    from scalablemap.data.rich_effects import apply_lighting, draw_lighting

    modes = {}
    for k in range(40):
        light = draw_lighting(np.random.default_rng(k), True)
        modes.setdefault(light.mode, light)
        assert abs(np.linalg.norm(light.sun) - 1) < 1e-9 and light.sun[2] > 0
    assert set(modes) == {"sunny", "overcast", "dusk"}
    assert modes["dusk"].sun[2] < 0.32 < 0.42 < modes["sunny"].sun[2], "dusk: a low sun (9-18 degrees up)"
    assert modes["overcast"].shadow < modes["sunny"].shadow
    look = {"pal": np.full((9, 3), 100, np.float32), "skyline_color": np.ones(3), "gain": 1.0}
    dusk = apply_lighting(look, modes["dusk"])
    assert (dusk["pal"] < 100).all() and dusk["sky_low"][0] > dusk["sky_low"][2], "dusk: dimmer, a warm horizon"
    assert draw_lighting(np.random.default_rng(0), False).shadow == 0.0
