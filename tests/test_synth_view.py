"""Training data at training resolution: `synth --preset` renders the network's view (input size, the rows its
crop keeps, supersampled), with the ground truth of the 1600x900 render and intrinsics that stay right."""

from __future__ import annotations

import json

import numpy as np
import pytest

from scalablemap.data.synth import make_sample
from scalablemap.data.synth_cli import generate, resolve_view, view_for_preset
from scalablemap.data.synth_render import GroundColours, RenderView, finish_view
from scalablemap.formats.manifest import ManifestError
from scalablemap.model.config import get_preset

SEED, INDEX = 11, 2
NANO = get_preset("nano")


def _nano_view(ss: int = 2) -> RenderView:
    return view_for_preset("nano", ss)


def test_the_preset_view_is_the_networks_input():
    v = _nano_view()
    h, w = NANO.image_size
    assert v.size == (w, h) and v.row0 == NANO.crop_top and v.supersample == 2
    assert v.info() == {"image_size": [w, h], "rendered_from_row": NANO.crop_top, "supersample": 2}
    assert RenderView((1600, 900)).info() == {"image_size": [1600, 900]}  # full frame: as before
    with pytest.raises(ValueError, match="leave out --image-size"):
        resolve_view((320, 180), "nano", None)
    with pytest.raises(ValueError, match="--preset: unknown preset 'tiny'"):
        resolve_view(None, "tiny", None)
    with pytest.raises(ValueError, match="--supersample must be in 1..8"):
        resolve_view(None, None, 9)
    assert resolve_view(None, None, None) == RenderView((1600, 900))


@pytest.mark.parametrize("style", ["clean", "rich"])
def test_training_view_has_the_1600x900_ground_truth_and_looks_like_it_shrunk(style):
    from scalablemap.data.synth_speed import network_view, sample_record
    from scalablemap.schema import ManifestSample

    full = make_sample(SEED, INDEX, (1600, 900), style=style)
    view = make_sample(SEED, INDEX, _nano_view(), style=style)
    assert view["vectors"] == full["vectors"]  # exact: the same scene, whatever the pixels
    assert np.array_equal(view["drivable"], full["drivable"])
    assert view["meta"] == full["meta"] and view["jpeg_quality"] == full["jpeg_quality"]
    h, w = NANO.image_size
    assert all(im.shape == (h, w, 3) for im in view["images"])
    # the pixels: against what the loader feeds the network from the 1600x900 render (by tolerance, any CPU)
    views = [
        network_view(
            s["images"], s["jpeg_quality"], ManifestSample.model_validate(sample_record(s)).calibration(), NANO
        )
        for s in (full, view)
    ]
    diff = np.abs(views[0] - views[1])
    assert diff.mean() < 8.0, diff.mean()  # measured about 4 (sensor noise and JPEG differ); 1 px shifts: 15+
    per_camera = diff.reshape(6, -1).mean(axis=1)
    assert per_camera.max() < 12.0, per_camera


def test_distractors_style_at_the_view_keeps_its_ground_truth():
    small, view = RenderView((480, 270)), RenderView((384, 216), 88, 2)
    a, b = make_sample(SEED, INDEX, small, style="distractors"), make_sample(SEED, INDEX, view, style="distractors")
    assert a["vectors"] == b["vectors"] and np.array_equal(a["drivable"], b["drivable"])
    assert not any(v["category"] == "divider" for v in b["vectors"])


def test_rows_above_the_crop_are_copied_not_rendered():
    view = RenderView((192, 108), 44, 2)
    s = make_sample(SEED, INDEX, view, style="clean")  # (the rich style's sensor effects then act on every row)
    for im in s["images"]:
        assert (im[:44] == im[44]).all()  # every unrendered row is the first rendered one
        assert im[44:].std() > 5  # the rendered rows hold a picture


def test_supersampling_is_the_rounded_mean_of_each_block():
    rng = np.random.default_rng(0)
    block = rng.integers(0, 256, (2 * 6, 2 * 8, 3), dtype=np.uint8)
    out = finish_view(block, RenderView((8, 10), 4, 2))
    want = np.floor(block.reshape(6, 2, 8, 2, 3).astype(np.float64).mean(axis=(1, 3)) + 0.5).astype(np.uint8)
    assert np.array_equal(out[4:], want) and (out[:4] == want[0]).all()


def test_per_pixel_colouring_gives_the_bytes_of_whole_raster_colouring(monkeypatch):
    """The training view colours only the ground points it looks up; the same arithmetic as colouring the whole
    raster, so the images are identical (rich style: overlays and cast shadows included)."""
    import scalablemap.data.synth_render as sr

    view = RenderView((192, 108), 44, 2)
    lazy = make_sample(SEED, INDEX, view, style="rich")
    orig = sr.GroundColours.__init__

    def whole(self, labels, look, keep=None, full=False, layers=()):
        orig(self, labels, look, keep, True, layers)

    monkeypatch.setattr(sr.GroundColours, "__init__", whole)
    eager = make_sample(SEED, INDEX, view, style="rich")
    assert all(np.array_equal(a, b) for a, b in zip(lazy["images"], eager["images"]))
    assert GroundColours(np.zeros((2, 2, 3), np.uint8), None).take(np.array([3])).shape == (1, 3)


def test_intrinsics_project_a_ground_truth_point_to_the_same_pixel_fraction():
    full = make_sample(SEED, INDEX, (1600, 900))
    view = make_sample(SEED, INDEX, _nano_view())
    w, h = _nano_view().size
    pts = [p for v in full["vectors"] for p in v["points"]][:40]
    assert pts
    for cam in full["cameras"]:
        fractions = []
        for s, (W, H) in ((full, (1600, 900)), (view, (w, h))):
            c = s["cameras"][cam]
            from scalablemap.geometry import quat_to_rot

            R = quat_to_rot(c["sensor2ego"]["rotation"])
            t = np.asarray(c["sensor2ego"]["translation"])
            X = (np.array([[x, y, 0.0] for x, y in pts]) - t) @ R  # ego -> camera
            uvw = X @ np.asarray(c["intrinsics"]).T
            fractions.append(uvw[:, :2] / uvw[:, 2:3] / [W, H])
        assert np.allclose(fractions[0], fractions[1], atol=1e-9)


def test_loader_reads_the_view_as_the_network_sees_the_1600x900_render(tmp_path):
    """Both datasets through MapDataset: the same ego->image matrices up to the resize (so a ground-truth point
    lands on the same network-input pixel), images at training size with no resize, close in content."""
    from scalablemap.data.dataset import MapDataset

    generate(tmp_path / "full", 1, seed=SEED, start=INDEX, image_size=(1600, 900))
    generate(tmp_path / "view", 1, seed=SEED, start=INDEX, image_size=_nano_view())
    a, b = MapDataset(tmp_path / "full", NANO)[0], MapDataset(tmp_path / "view", NANO)[0]
    assert a["images"].shape == b["images"].shape == (6, 3, *NANO.padded_size)
    assert torch_allclose(a["ego2img"], b["ego2img"])
    p = np.array([12.0, 1.5, 0.0, 1.0])  # a ground point ahead of the ego
    ua, ub = a["ego2img"][1].numpy() @ p, b["ego2img"][1].numpy() @ p
    assert np.allclose(ua[:2] / ua[2], ub[:2] / ub[2], atol=1e-3)
    assert a["vectors"] == b["vectors"]
    assert float((a["images"] - b["images"]).abs().mean()) < 0.2  # normalised units (about 8 / 57 on 0-255)


def torch_allclose(x, y) -> bool:
    return bool(np.allclose(x.numpy(), y.numpy(), rtol=1e-5, atol=1e-3))


def test_dataset_json_records_the_render_and_extension_must_match(tmp_path):
    from scalablemap.data.synth_target import TargetError

    generate(tmp_path / "v", 1, seed=3, image_size=_nano_view())
    info = json.loads((tmp_path / "v" / "dataset.json").read_text())
    assert info["image_size"] == [384, 216] and info["rendered_from_row"] == 88 and info["supersample"] == 2
    meta = json.loads((tmp_path / "v" / "manifest.jsonl").read_text().splitlines()[0])["meta"]
    assert meta["image_size"] == [384, 216]
    with pytest.raises(TargetError, match="--supersample: supersample 1 \\(the dataset has 2\\)"):
        generate(tmp_path / "v", 1, seed=3, start=1, image_size=_nano_view(1))
    generate(tmp_path / "f", 1, seed=3, image_size=(320, 180))
    info = json.loads((tmp_path / "f" / "dataset.json").read_text())
    assert "rendered_from_row" not in info and "supersample" not in info  # full frame: dataset.json as before


def test_loader_says_when_a_render_does_not_fit_the_preset(tmp_path):
    from scalablemap.data.dataset import MapDataset

    generate(tmp_path / "v", 1, seed=3, image_size=_nano_view())
    with pytest.raises(ManifestError, match="rows above 88 of its images are not rendered, but preset nano sees "
                       "rows from 40 on; render it for this preset \\(`scalablemap synth --preset nano`\\)"):  # fmt: skip
        MapDataset(tmp_path / "v", NANO.replace(crop_top=40))
    with pytest.raises(ManifestError, match="rendered for a 384x216 input from row 88 \\(synth --preset\\), but "
                       "preset nano takes 800x450"):  # fmt: skip
        MapDataset(tmp_path / "v", NANO.replace(image_size=(450, 800), crop_top=100))
    assert len(MapDataset(tmp_path / "v", NANO.replace(crop_top=100))) == 1  # fewer rows seen: fits


def test_synth_cli_preset(tmp_path, caplog):
    from scalablemap.cli import main as cli_main

    rc = cli_main(["synth", "--out", str(tmp_path / "a"), "--samples", "1", "--preset", "nano", "--image-size",
                   "320x180"])  # fmt: skip
    assert rc == 2 and "--preset sets the image size (the preset's input); leave out --image-size" in caplog.text
    rc = cli_main(["synth", "--out", str(tmp_path / "b"), "--samples", "1", "--preset", "nano",
                   "--supersample", "1", "--scene-style", "distractors"])  # fmt: skip
    assert rc == 0
    info = json.loads((tmp_path / "b" / "dataset.json").read_text())
    assert info["rendered_from_row"] == 88 and info["supersample"] == 1 and info["scene_style"] == "distractors"


def test_town_frames_render_at_the_view(tmp_path):
    pytest.importorskip("pyproj")
    from scalablemap.data.town_cli import generate_town

    view = RenderView((192, 108), 44, 2)
    for name, size in (("view", view), ("plain", (480, 270))):
        generate_town(tmp_path / name, 3, drives=1, frames=1, town_size=(300.0, 300.0), image_size=size,
                      scene_style="rich", effects=("traffic", "shadows"))  # fmt: skip
    info = json.loads((tmp_path / "view" / "dataset.json").read_text())
    assert info["image_size"] == [192, 108] and info["rendered_from_row"] == 44 and info["supersample"] == 2
    lines = [json.loads((tmp_path / n / "manifest.jsonl").read_text().splitlines()[0]) for n in ("view", "plain")]
    assert lines[0]["vectors"] == lines[1]["vectors"]  # the frame's ground truth does not depend on the render
    from PIL import Image

    with Image.open(tmp_path / "view" / lines[0]["images"]["CAM_FRONT"]) as im:
        assert im.size == (192, 108)
