"""The frame window of a label file: recorded by the model that labelled it, read by the map tools.

Each label file's `model` member records the model's range (`x_range`, `y_range`, ego metres): the service and
the Ray labeler put it there, and the map build takes each frame's window (what it saw, and so where an element
it did not see counts against that element) from it. A label file written before the window was recorded is
read with the assumed 120 x 30 m window, and the build's summary says how many frames that was. A recorded window
that is malformed is refused, naming the file.
"""

from __future__ import annotations

import json

import pytest
from map_util import drives, town_features, write_world

from scalablemap.cli import main as cli_main
from scalablemap.formats import mapworld
from scalablemap.maps.frames import load_frames

pytest.importorskip("pyproj")


@pytest.fixture(scope="module")
def world(tmp_path_factory):
    root = tmp_path_factory.mktemp("world")
    feats = town_features(length=160.0)
    write_world(root, feats=feats, frames=drives(feats, n_frames=6, step=10.0)[:12])
    return root


def _labels(root):
    return sorted((root / "labels").glob("*.geojson"))


def _rewrite(src, dst, change):
    dst.mkdir(parents=True, exist_ok=True)
    (dst / "index.jsonl").write_text((src / "index.jsonl").read_text())
    for f in sorted(src.glob("*.geojson")):
        doc = json.loads(f.read_text())
        change(doc)
        (dst / f.name).write_text(json.dumps(doc))
    return dst


def _build(labels, world, out, capsys) -> tuple[int, str, str, dict | None]:
    rc = cli_main(
        ["map", "build", "--labels", str(labels), "--manifest", str(world / "manifest.jsonl"), "--out", str(out)]
    )
    cap = capsys.readouterr()
    return rc, cap.out, cap.err, json.loads(out.read_text()) if out.exists() else None


def test_label_window_reads_the_model_member():
    assert mapworld.label_window({"model": {"x_range": [-30, 30.5], "y_range": [-15.0, 15.0]}}) == (
        (-30.0, 30.5),
        (-15.0, 15.0),
        True,
    )
    assert mapworld.label_window({"model": {"preset": "nano"}}) == (*mapworld.ASSUMED_WINDOW, False)
    assert mapworld.label_window({}) == (*mapworld.ASSUMED_WINDOW, False)
    for bad in ([30, -30], [0, "60"], [-60], [-60, float("nan")], None, [True, 60]):
        with pytest.raises(ValueError, match="model.x_range"):
            mapworld.label_window({"model": {"x_range": bad, "y_range": [-15, 15]}})


def test_recorded_windows_are_the_frames_windows(world, tmp_path, capsys):
    frames = load_frames([world / "labels"], world / "manifest.jsonl")
    assert frames and all(f.window_recorded is True for f in frames)
    assert {(f.window_x, f.window_y) for f in frames} == {mapworld.ASSUMED_WINDOW}  # what simulate recorded
    rc, out, err, doc = _build(world / "labels", world, tmp_path / "m.geojson", capsys)
    assert rc == 0, err
    fw = doc["map"]["frame_windows"]
    assert fw["recorded"] == len(frames) and fw["assumed"] == 0 and fw["note"] is None
    assert "note:" not in out

    # a model of a shorter range: its 60 x 30 m windows are what the frames saw (the seen area shrinks)
    def short(d):
        d["model"].update(x_range=[-30.0, 30.0])

    short_labels = _rewrite(world / "labels", tmp_path / "short", short)
    frames = load_frames([short_labels], world / "manifest.jsonl")
    assert {f.window_x for f in frames} == {(-30.0, 30.0)}
    rc, _, err, short_doc = _build(short_labels, world, tmp_path / "s.geojson", capsys)
    assert rc == 0, err
    assert short_doc["coverage"]["area_m2"] < 0.8 * doc["coverage"]["area_m2"], (short_doc["coverage"], doc["coverage"])


def test_label_files_without_a_window_are_read_with_120_by_30_and_the_summary_says_so(world, tmp_path, capsys):
    old = _rewrite(world / "labels", tmp_path / "old", lambda d: d.pop("model"))
    frames = load_frames([old], world / "manifest.jsonl")
    assert all(f.window_recorded is False and (f.window_x, f.window_y) == mapworld.ASSUMED_WINDOW for f in frames)
    rc, out, err, doc = _build(old, world, tmp_path / "m.geojson", capsys)
    assert rc == 0, err
    fw = doc["map"]["frame_windows"]
    assert fw["assumed"] == len(frames) and fw["recorded"] == 0
    assert fw["assumed_window"] == {"x_range": [-60.0, 60.0], "y_range": [-15.0, 15.0]}
    assert f"note: {len(frames)} label file(s) record no window" in out and "120 x 30 m" in out, out


def test_a_malformed_window_is_refused_naming_the_file(world, tmp_path, capsys):
    def bad(d):
        d["model"]["y_range"] = [15.0, -15.0]

    labels = _rewrite(world / "labels", tmp_path / "bad", bad)
    rc, _, err, doc = _build(labels, world, tmp_path / "m.geojson", capsys)
    assert rc == 2 and doc is None
    assert "model.y_range" in err and ".geojson" in err and "Traceback" not in err, err


def test_the_service_and_the_ray_labeler_record_the_models_window():
    from scalablemap.fleet.engine import resolve_model
    from scalablemap.model.config import ModelConfig
    from scalablemap.service.testing import FakePredictor, ServerThread, multipart_files, synthetic_request

    member = resolve_model(None, "nano").member
    cfg = ModelConfig.from_dict(json.loads(resolve_model(None, "nano").cfg_json))
    assert member["x_range"] == list(cfg.x_range) and member["y_range"] == list(cfg.y_range)
    fake = FakePredictor()
    with ServerThread(predictor_factory=lambda s: fake) as server:
        import httpx

        images, calib = synthetic_request(size=(320, 180))
        r = httpx.post(f"{server.url}/v1/predict", files=multipart_files(images, calib), timeout=60)
        assert r.status_code == 200, r.text
        model = r.json()["model"]
        info = httpx.get(f"{server.url}/v1/model", timeout=10).json()
    assert mapworld.label_window(r.json())[2] is True
    assert (model["x_range"], model["y_range"]) == (info["x_range"], info["y_range"])
