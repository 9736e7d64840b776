"""The map tools meet damaged input and crashes: one kind at a time inside an otherwise good label folder (each
skipped and named, or refused with exit 2 naming the file; never a traceback, nothing written outside --out, no
temporary file left), a SIGKILL at every stage of `map build` (the previous map stays as it was), towns that must
not mix, and an evaluation whose truth scored as the map gives 1."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from map_util import drives, town_features, write_world

from scalablemap.cli import main as cli_main

TINY = {"length": 100.0, "frames": 5, "step": 15.0}


@pytest.fixture(scope="module")
def tiny(tmp_path_factory):
    """A tiny simulated town (3 drives x 5 frames), its labels and the map built from them, once per module."""
    root = tmp_path_factory.mktemp("tiny")
    feats = town_features(TINY["length"])
    write_world(root / "w", feats=feats, frames=drives(feats, TINY["frames"], TINY["step"]))
    assert cli_main(_build_args(root / "w", root / "w" / "map.geojson")) == 0
    return root / "w"


def _build_args(w: Path, out: Path, labels: Path | None = None, *extra) -> list[str]:
    return ["map", "build", "--labels", str(labels or w / "labels"), "--manifest", str(w / "manifest.jsonl"),
            "--out", str(out), *map(str, extra)]  # fmt: skip


def _label(folder: Path, k: int = 3) -> Path:
    return sorted(p for p in folder.glob("*.geojson") if not p.is_symlink())[k]


def _doc(path: Path) -> dict:
    return json.loads(path.read_text())


def _set_first_line(path: Path, coords) -> None:
    d = _doc(path)
    d["features"][0]["geometry"] = {"type": "LineString", "coordinates": coords}
    path.write_text(json.dumps(d, allow_nan=True))


def _damage(kind: str, labels: Path, outside: Path, manifest: Path) -> str:
    """Damage the folder one way; returns the name the summary (or the error) must name."""
    f = _label(labels)
    if kind == "truncated":
        f.write_bytes(f.read_bytes()[:50])
    elif kind in ("nan", "inf", "1e12"):
        _set_first_line(f, [[0.0, 0.0], [float(kind), 1.0]])
    elif kind == "200k-points":
        _set_first_line(f, np.stack([np.linspace(0, 50, 200_000), np.zeros(200_000)], 1).round(4).tolist())
    elif kind == "point":
        d = _doc(f)
        d["features"][0]["geometry"] = {"type": "Point", "coordinates": [1.0, 2.0]}
        f.write_text(json.dumps(d))
    elif kind == "no-geometry":
        d = _doc(f)
        d["features"][0].pop("geometry")
        f.write_text(json.dumps(d))
    elif kind == "unknown-category":
        d = _doc(f)
        d["features"][0]["properties"]["category"] = "tree"
        f.write_text(json.dumps(d))
    elif kind == "empty":
        f.write_bytes(b"")
    elif kind == "not-in-manifest":
        d = _doc(f)
        d["sample_id"] = "drive-09-f999"
        f = labels / "drive-09-f999.geojson"
        f.write_text(json.dumps(d))
    elif kind == "wgs84-in-ego":
        from scalablemap.formats.geojson import to_wgs84
        from scalablemap.geo import GeoReference, MapOrigin

        d = _doc(f)
        ref = GeoReference(d["global_frame"]["ego_pose"], MapOrigin(42.3365, -71.0577))
        f.write_text(json.dumps(to_wgs84(d, ref)))
    elif kind == "garbage-index":
        with (labels / "index.jsonl").open("a") as idx:
            idx.write("this is not json {\n")
        return "index.jsonl line"
    elif kind == "symlink-out":
        target = outside / "secret.geojson"
        shutil.copy(f, target)
        d = _doc(target)
        d["sample_id"] = "drive-00-f000"
        target.write_text(json.dumps(d))
        f = labels / "zz-link.geojson"
        f.symlink_to(target)
    elif kind == "two-files-one-sample":
        f2 = labels / ("zz-" + f.name)
        shutil.copy(f, f2)
        f = f2
    return f.name


SKIPPED = ["truncated", "nan", "inf", "1e12", "200k-points", "point", "no-geometry", "unknown-category", "empty",
           "wgs84-in-ego", "garbage-index", "symlink-out", "two-files-one-sample"]  # fmt: skip
REFUSED = ["not-in-manifest"]


def _listing(folder: Path) -> dict:
    return {p.relative_to(folder).as_posix(): p.lstat().st_size for p in sorted(folder.rglob("*"))}


@pytest.mark.parametrize("kind", SKIPPED + REFUSED)
def test_a_damaged_label_folder_is_skipped_and_named_or_refused(tiny, tmp_path, capsys, kind):
    labels, outside, out = tmp_path / "labels", tmp_path / "outside", tmp_path / "out"
    shutil.copytree(tiny / "labels", labels)
    outside.mkdir()
    out.mkdir()
    name = _damage(kind, labels, outside, tiny / "manifest.jsonl")
    before = {"labels": _listing(labels), "outside": _listing(outside)}
    capsys.readouterr()
    runs = {
        "build": _build_args(tiny, out / "map.geojson", labels),
        "eval": ["map", "eval", "--map", str(tiny / "map.geojson"), "--truth", str(tiny / "town.geojson"),
                 "--manifest", str(tiny / "manifest.jsonl"), "--labels", str(labels), "--json", str(out / "s.json"),
                 "--allow-missing"],
        "diff": ["map", "diff", "--prior", str(tiny / "map.geojson"), "--map", str(tiny / "map.geojson"),
                 "--manifest", str(tiny / "manifest.jsonl"), "--labels", str(labels), "--out", str(out / "c.geojson")],
    }  # fmt: skip
    for cmd, argv in runs.items():
        rc = cli_main(argv)
        cap = capsys.readouterr()
        if kind in REFUSED:
            assert rc == 2 and name in cap.err, (cmd, cap.err)
            assert not any(out.iterdir()), cmd  # a refused command leaves no output
        else:
            assert rc == 0, (cmd, cap.err)
            assert name in cap.out and "skipped" in cap.out, (cmd, cap.out)
    assert {"labels": _listing(labels), "outside": _listing(outside)} == before  # nothing written outside --out
    assert not [p for p in out.iterdir() if p.name.endswith(".tmp")]
    if kind in SKIPPED:
        doc = _doc(out / "map.geojson")
        assert any(name in s["path"] for s in doc["map"]["skipped"]["files"])
        assert len(doc["features"]) == len(_doc(tiny / "map.geojson")["features"])


def test_a_200k_point_line_keeps_memory_bounded(tiny, tmp_path):
    labels = tmp_path / "labels"
    shutil.copytree(tiny / "labels", labels)
    _set_first_line(_label(labels), np.stack([np.linspace(0, 50, 200_000), np.zeros(200_000)], 1).tolist())
    from scalablemap.bench.label_bench import CHILD_PEAK  # the child's own VmHWM, not the suite's RSS it forked from

    code = CHILD_PEAK + "import sys\nfrom scalablemap.cli import main\nrc = main(sys.argv[1:])\n"
    code += "print('peak_mb', _peak_mb())\nsys.exit(rc)\n"
    r = subprocess.run([sys.executable, "-c", code, *_build_args(tiny, tmp_path / "m.geojson", labels)],
                       capture_output=True, text=True, timeout=300)  # fmt: skip
    assert r.returncode == 0, r.stderr
    peak_mb = float(r.stdout.split("peak_mb")[-1])
    assert peak_mb < 2048 and "more than 10000" in r.stdout


PRIORS = {
    "not-a-map": lambda d, p: p.write_text(json.dumps({"type": "FeatureCollection", "features": []})),
    "truncated": lambda d, p: p.write_text(json.dumps(d)[:200]),
    "nan": lambda d, p: p.write_text(json.dumps(_with(d, "nan"), allow_nan=True)),
    "another-origin": lambda d, p: p.write_text(json.dumps(_with(d, "origin"))),
}


def _with(d: dict, what: str) -> dict:
    d = json.loads(json.dumps(d))
    if what == "nan":
        d["features"][0]["map_geometry"]["coordinates"][0] = [float("nan"), 0.0]
    else:
        d["map_frame"]["origin"] = {"lat": 1.0, "lon": 2.0, "ellipsoid": "wgs84"}
    return d


@pytest.mark.parametrize("kind", sorted(PRIORS))
def test_a_hostile_prior_is_refused_before_any_work_and_never_written(tiny, tmp_path, capsys, kind):
    prior = tmp_path / "prior.geojson"
    PRIORS[kind](_doc(tiny / "map.geojson"), prior)
    before = prior.read_bytes()
    out = tmp_path / "out"
    out.mkdir()
    capsys.readouterr()
    assert cli_main([*_build_args(tiny, out / "m.geojson"), "--prior", str(prior)]) == 2
    err = capsys.readouterr().err
    assert "prior.geojson" in err and "Traceback" not in err
    assert prior.read_bytes() == before and not any(out.iterdir())


def test_a_hostile_manifest_line_is_refused_naming_it(tiny, tmp_path, capsys):
    m = tmp_path / "manifest.jsonl"
    lines = (tiny / "manifest.jsonl").read_text().splitlines()
    lines[4] = '{"sample_id": 12, "images": "no"}'
    m.write_text("\n".join(lines) + "\n")
    capsys.readouterr()
    argv = [
        "map",
        "build",
        "--labels",
        str(tiny / "labels"),
        "--manifest",
        str(m),
        "--out",
        str(tmp_path / "m.geojson"),
    ]
    assert cli_main(argv) == 2
    err = capsys.readouterr().err
    assert "manifest.jsonl line 5" in err and not (tmp_path / "m.geojson").exists()


def test_two_builds_to_one_out_one_is_refused(tiny, tmp_path, capsys):
    import fcntl

    fd = os.open(tmp_path, os.O_RDONLY)
    try:
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)  # as a running build holds it
        capsys.readouterr()
        assert cli_main(_build_args(tiny, tmp_path / "m.geojson")) == 2
        assert "another `map build`" in capsys.readouterr().err and not (tmp_path / "m.geojson").exists()
    finally:
        os.close(fd)
    assert cli_main(_build_args(tiny, tmp_path / "m.geojson")) == 0  # the lock went with its holder


@pytest.mark.parametrize("point", ["read", "align", "tiles", "write"])
def test_a_sigkill_mid_build_keeps_the_previous_map(tiny, tmp_path, point):
    out = tmp_path / "map.geojson"
    shutil.copy(tiny / "map.geojson", out)
    shutil.copy(tiny / "map.map-frame.geojson", tmp_path / "map.map-frame.geojson")
    old = out.read_bytes()
    env = dict(os.environ, SCALABLEMAP_MAP_FAULT=point)
    argv = [sys.executable, "-m", "scalablemap.cli", *_build_args(tiny, out, tiny / "labels")]
    r = subprocess.run(argv, env=env, capture_output=True, text=True, timeout=300)
    assert r.returncode == -9, r.stderr  # killed at that point
    assert out.read_bytes() == old
    if point == "write":
        assert [p.name for p in tmp_path.iterdir() if p.name.endswith(".tmp")]  # killed between write and rename
    r = subprocess.run(argv, capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr
    assert not [p.name for p in tmp_path.iterdir() if p.name.endswith(".tmp")]  # the rerun cleans up
    assert out.read_bytes() == old  # the same inputs: the same bytes


def test_the_truth_scored_as_the_map_gives_one_on_a_real_town(tmp_path):
    """A synthetic town's truth (closed kerb rings, islands, crossings) cut by `map eval`'s one routine on both
    sides: every class scores 1 on the windows and in GlobalMapNet's protocol."""
    from map_util import ORIGIN

    from scalablemap.data.town import build_town
    from scalablemap.data.town_drives import plan_drives
    from scalablemap.data.town_io import town_document, town_member, write_json
    from scalablemap.formats.mapworld import yaw_quaternion
    from scalablemap.geo import MapOrigin
    from scalablemap.maps.evaluate import evaluate_map

    town = build_town(3, (300.0, 250.0))
    origin = MapOrigin(ORIGIN["lat"], ORIGIN["lon"], "wgs84")
    write_json(tmp_path / "town.geojson", town_document(town, origin, town_member(town, origin, 2, 10, None, None)))
    with (tmp_path / "manifest.jsonl").open("w") as m:
        for d, run in enumerate(plan_drives(town, 2, 10, 3)):
            for k in range(len(run.yaw)):
                pose = {"translation": [*map(float, run.xy[k]), 0.0], "rotation": yaw_quaternion(float(run.yaw[k]))}
                m.write(json.dumps(_manifest_line(f"town-3-d{d:02d}-f{k:03d}", pose, run.timestamps[k])) + "\n")
    rep = evaluate_map(tmp_path / "town.geojson", tmp_path / "town.geojson", tmp_path / "manifest.jsonl")
    assert rep["map"]["AP"] == {"divider": 1.0, "ped_crossing": 1.0, "boundary": 1.0} and rep["map"]["mAP"] == 1.0
    assert rep["map"]["num_gt"] == rep["map"]["num_pred"]
    for name in ("0.5/1.0/1.5", "1.0/1.5/2.0"):
        assert rep["gap"][name]["mAP"] == 1.0
    assert rep["map"]["num_gt"]["boundary"] > 0


def _manifest_line(sid: str, pose: dict, ts: int) -> dict:
    from scalablemap.data.synth import rig_cameras
    from scalablemap.geometry import CAMERA_ORDER

    return {"sample_id": sid, "images": {c: f"img/{c}.jpg" for c in CAMERA_ORDER},
            "cameras": rig_cameras(None, (320, 180)), "ego_pose": pose, "timestamp": int(ts),
            "drive_id": sid[:-5]}  # fmt: skip


def test_towns_do_not_mix_and_missing_labels_are_counted(tiny, tmp_path, capsys):
    from scalablemap.maps.frames import town_of

    assert town_of("town-7-e99-d01-f003") == "town-7-e99" and town_of("town-7-d00-f000") == "town-7"
    # labels of town 7 with the manifest of town 7 edited by 99: refused, naming both
    m, labels = tmp_path / "manifest.jsonl", tmp_path / "labels"
    labels.mkdir()
    lines = [json.loads(x) for x in (tiny / "manifest.jsonl").read_text().splitlines()]
    for k, p in enumerate(sorted((tiny / "labels").glob("*.geojson"))[:4]):
        d = _doc(p)
        d["sample_id"] = f"town-7-d00-f{k:03d}"
        (labels / f"town-7-d00-f{k:03d}.geojson").write_text(json.dumps(d))
    m.write_text("".join(json.dumps(dict(x, sample_id=f"town-7-e99-d00-f{k:03d}")) + "\n" for k, x in enumerate(lines)))
    capsys.readouterr()
    assert cli_main(["map", "build", "--labels", str(labels), "--manifest", str(m), "--out", str(tmp_path / "x")]) == 2
    err = capsys.readouterr().err
    assert "the labels are of town-7, the manifest of town-7-e99" in err
    # frames of the manifest without labels: an error with counts, unless --allow-missing
    few = tmp_path / "few"
    few.mkdir()
    for p in sorted((tiny / "labels").glob("*.geojson"))[:5]:
        shutil.copy(p, few / p.name)
    argv = ["map", "eval", "--map", str(tiny / "map.geojson"), "--truth", str(tiny / "town.geojson"),
            "--manifest", str(tiny / "manifest.jsonl"), "--labels", str(few)]  # fmt: skip
    assert cli_main(argv) == 2
    n = len(lines)
    assert f"{n - 5} of the manifest's {n} frames have no label" in capsys.readouterr().err
    assert cli_main([*argv, "--allow-missing"]) == 0
    assert f"{n - 5} manifest frame(s) without labels" in capsys.readouterr().out


def test_a_dataset_folder_is_not_a_label_folder_and_failed_diffs_write_nothing(tiny, tmp_path, capsys):
    capsys.readouterr()
    assert cli_main(["map", "build", "--labels", str(tiny), "--out", str(tmp_path / "m.geojson")]) == 2
    assert "a dataset folder" in capsys.readouterr().err
    argv = ["map", "diff", "--prior", str(tiny / "map.geojson"), "--map", str(tiny / "map.geojson"),
            "--out", str(tmp_path / "c.geojson"), "--truth-changes", str(tiny / "map.geojson"),
            "--json", str(tmp_path / "s.json")]  # fmt: skip
    assert cli_main(argv) == 2
    assert "not a change set" in capsys.readouterr().err
    assert not (tmp_path / "c.geojson").exists() and not (tmp_path / "s.json").exists()
