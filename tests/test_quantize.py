"""int8 exports (scalablemap.model.quantize, `scalablemap export --quantize int8`) judged by the map they draw.

A tiny calibration set (six `scalablemap synth` scenes at nano's 384x216, seed 606060) keeps the test fast; the measured
figures (64+ scenes, mAP on held-out sets) are in docs/export.md and docs/benchmarks.md. The int8 answers are
compared with torch's by the decoded map (ego frame, metres), not by raw outputs: every element torch is sure of
(score >= SURE) is, for at least a share FOUND of them, in the int8 answer with the same query id and class,
within CHAMFER_MAX_M metres chamfer, and their median distance is within CHAMFER_M.
"""

from __future__ import annotations

import json
import shutil
import subprocess
import sys
from pathlib import Path

import httpx
import numpy as np
import pytest

torch = pytest.importorskip("torch")
pytest.importorskip("onnx")
pytest.importorskip("onnxruntime.quantization")

ROOT = Path(__file__).resolve().parents[1]
CHAMFER_M = 0.3  # the median distance of the same query's element (the goal for every element: docs/export.md)
CHAMFER_MAX_M = 1.0  # no element may move past the middle AP threshold (1.0 m)
FOUND = 0.8  # the share of torch's sure elements the int8 answer must keep (same query and class)
SURE = 0.5  # torch elements scored this high must survive int8 (lower ones may cross the threshold)
CALIB_SCENES = 6


@pytest.fixture(scope="module")
def nano():
    from scalablemap.model.inference import Predictor

    return Predictor.load(preset="nano", device="cpu", batch_mode="sequential")


@pytest.fixture(scope="module")
def calib_dir(tmp_path_factory):
    from synth_util import make_synth

    root = tmp_path_factory.mktemp("calib")
    make_synth(root, CALIB_SCENES, 606060, image_size="384x216")
    return root


@pytest.fixture(scope="module")
def int8_file(calib_dir, tmp_path_factory):
    """The real command: `scalablemap export --checkpoint embedded --quantize int8 --calibration DIR`."""
    from scalablemap.cli import main

    out = tmp_path_factory.mktemp("int8") / "nano-int8.onnx"
    argv = ["export", "--checkpoint", "embedded", "--format", "onnx", "--quantize", "int8"]
    assert main([*argv, "--calibration", str(calib_dir), "--out", str(out)]) == 0
    return out


def _chamfer(a, b) -> float:
    a, b = np.asarray(a, float), np.asarray(b, float)
    d = np.linalg.norm(a[:, None, :] - b[None, :, :], axis=-1)
    return float((d.min(1).mean() + d.min(0).mean()) / 2)


def same_map(ref: list[dict], got: list[dict]) -> tuple[list[float], int]:
    """(chamfer distances of the elements of `ref` scored >= SURE found in `got` with the same query id and class,
    how many were not found so)."""
    by_query = {e["query_id"]: e for e in got}
    sure = [e for e in ref if e["score"] >= SURE]
    assert sure, "the reference answer has no confident element: the comparison would be empty"
    found = [(e, by_query.get(e["query_id"])) for e in sure]
    dist = [_chamfer(e["points"], o["points"]) for e, o in found if o is not None and o["category"] == e["category"]]
    return dist, len(sure) - len(dist)


def assert_same_map(pairs) -> None:
    """Over (torch answer, int8 answer) pairs: at least FOUND of torch's sure elements are in the int8 answer (same
    query, same class), none of them beyond CHAMFER_MAX_M, their median (of 5 or more) within CHAMFER_M."""
    dist, lost = [], 0
    for ref, got in pairs:
        d, n = same_map(ref, got)
        dist, lost = dist + d, lost + n
    assert len(dist) >= FOUND * (len(dist) + lost), (len(dist), lost)
    assert max(dist) <= CHAMFER_MAX_M, sorted(dist)
    if len(dist) >= 5:  # a median of fewer elements is one element's luck
        assert np.median(dist) <= CHAMFER_M, sorted(dist)


def test_int8_file_says_what_it_is(nano, int8_file, calib_dir):
    from scalablemap.data.calibration import read_calibration
    from scalablemap.model.export import graph_identity, read_metadata

    meta = read_metadata(int8_file)
    ident = graph_identity(meta)
    assert ident["checkpoint_sha256"] == nano.checkpoint_sha256 and ident["precision"] == "int8"
    assert ident["calibration_sha256"] == read_calibration([calib_dir], nano.cfg).digest
    assert meta["scalablemap.calibration_scenes"] == str(CALIB_SCENES)
    import onnx

    proto = onnx.load(str(int8_file))
    ops = {n.op_type for n in proto.graph.node}
    assert {"QuantizeLinear", "DequantizeLinear", "GridSample", "Softmax"} <= ops
    # the sampling path stays float: no node of the offsets / attention weights / reference points is fed by a
    # DequantizeLinear
    producer = {o: n for n in proto.graph.node for o in n.output}
    for node in proto.graph.node:
        if any(k in node.name for k in ("sampling_offsets", "attention_weights", "reference_points")):
            fed = [producer[i].op_type for i in node.input if i in producer]
            assert "DequantizeLinear" not in fed, node.name


def test_digest_changes_with_the_scenes(nano, calib_dir, tmp_path):
    from scalablemap.data.calibration import read_calibration

    a = read_calibration([calib_dir], nano.cfg)
    b = read_calibration([calib_dir], nano.cfg, max_scenes=CALIB_SCENES - 1)
    copy = tmp_path / "copy"
    shutil.copytree(calib_dir, copy)
    image = sorted((copy / "samples").rglob("*.jpg"))[0]
    image.write_bytes(image.read_bytes() + b"\0")  # one byte more in one image
    c = read_calibration([copy], nano.cfg)
    assert len({a.digest, b.digest, c.digest}) == 3


def test_int8_backends_draw_torch_map(nano, int8_file, calib_dir):
    """Held-out synthetic scenes (seed 424242, not the calibration's): ONNX Runtime and OpenVINO on the int8 file
    give torch's map within the tolerance, behind the same Predictor."""
    from synth_util import make_synth

    from scalablemap.data.manifest import read_manifest
    from scalablemap.model.inference import Predictor

    root = calib_dir.parent / "heldout-q"
    make_synth(root, 2, 424242, image_size="384x216")
    from PIL import Image

    items = []
    for _line, s in read_manifest(root / "manifest.jsonl"):
        images = [np.asarray(Image.open(root / s.images[c]).convert("RGB")) for c in s.images]
        items.append((images, s.calibration(), None))
    ref = nano.predict(items, score_threshold=0.2)
    backends = ["onnxruntime"] + (["openvino"] if _has("openvino") else [])
    for backend in backends:
        p = Predictor(nano.cfg, nano.model, "cpu", nano.checkpoint_sha256, batch_mode="sequential")
        p.use_backend(backend, int8_file)
        assert p.info()["precision"] == "int8" and p.engine.name == backend
        assert_same_map(zip(ref, p.predict(items, score_threshold=0.2)))


def _has(module: str) -> bool:
    import importlib.util

    return importlib.util.find_spec(module) is not None


def test_serve_int8_answers_torch_geojson(nano, int8_file, tmp_path):
    """A real server on the int8 file: the same GeoJSON map as the torch server; /v1/model says int8."""
    from scalablemap.service.testing import ServerThread, multipart_files, synthetic_request

    request = synthetic_request(size=(800, 450), seed=3)
    answers, infos = {}, {}
    for backend, onnx in (("torch", None), ("onnxruntime", int8_file)):
        with ServerThread(backend=backend, onnx=onnx, device="cpu", max_batch_size=1) as st:
            files, params = multipart_files(*request), {"score_threshold": 0.2}
            r = httpx.post(st.url + "/v1/predict", files=files, params=params, timeout=300)
            assert r.status_code == 200, r.text
            answers[backend] = [_element(f) for f in r.json()["features"]]
            infos[backend] = httpx.get(st.url + "/v1/model", timeout=60).json()
    assert infos["onnxruntime"]["precision"] == "int8" and infos["torch"]["precision"] == "fp32"
    assert_same_map([(answers["torch"], answers["onnxruntime"])])


def _element(feature: dict) -> dict:
    coords = feature["geometry"]["coordinates"]
    props = feature["properties"]
    points = coords[0] if feature["geometry"]["type"] == "Polygon" else coords
    return {"query_id": props["query_id"], "category": props["category"], "score": props["score"], "points": points}


def test_int8_file_of_another_checkpoint_is_refused(nano, int8_file, tmp_path):
    import onnx

    from scalablemap.model.export import graph_identity_problem
    from scalablemap.model.inference import Predictor

    proto = onnx.load(str(int8_file))
    for p in proto.metadata_props:
        if p.key == "scalablemap.checkpoint_sha256":
            p.value = "ab" * 32
    other = tmp_path / "other-int8.onnx"
    onnx.save(proto, str(other))
    problem = graph_identity_problem(other, nano.checkpoint_sha256)
    assert (
        "was exported from checkpoint " + "ab" * 32 in problem
        and "(precision int8)" in problem
        and nano.checkpoint_sha256 in problem
    )
    assert graph_identity_problem(int8_file, nano.checkpoint_sha256) is None
    assert "untrained" in graph_identity_problem(int8_file, None)  # an untrained init never takes an int8 file
    p = Predictor(nano.cfg, nano.model, "cpu", nano.checkpoint_sha256, batch_mode="sequential")
    with pytest.raises(ValueError, match="was exported from checkpoint"):
        p.use_backend("onnxruntime", other)
    with pytest.raises(ValueError, match="auto never serves an int8 graph"):
        p.use_backend("auto", int8_file)
    assert p.engine.name == "torch"  # refused: the predictor keeps serving on torch


def test_export_cache_keys_on_precision_and_calibration(nano):
    from scalablemap.model.engines import export_cache_key

    keys = {
        export_cache_key("sha", nano.cfg, 18, "1"),
        export_cache_key("sha", nano.cfg, 18, "1", "int8", "c1"),
        export_cache_key("sha", nano.cfg, 18, "1", "int8", "c2"),
        export_cache_key("other", nano.cfg, 18, "1", "int8", "c1"),
    }
    assert len(keys) == 4


def test_eval_scores_an_exported_graph_with_the_checkpoint_table(int8_file, calib_dir, tmp_path, capsys):
    from scalablemap.cli import main

    out = tmp_path / "m.json"
    assert main(["eval", "--data", str(calib_dir), "--onnx", str(int8_file), "--json", str(out)]) == 0
    table = capsys.readouterr().out
    assert "mAP (fraction)" in table and f"{CALIB_SCENES} samples" in table
    doc = json.loads(out.read_text())
    assert 0.0 <= doc["mAP"] <= 1.0 and set(doc["AP"]) == {"divider", "ped_crossing", "boundary"}


def test_bad_calibration_and_options_name_themselves(calib_dir, tmp_path, capsys):
    from scalablemap.cli import main

    few = tmp_path / "few"
    few.mkdir()
    lines = (calib_dir / "manifest.jsonl").read_text().splitlines()[:2]
    (few / "manifest.jsonl").write_text("\n".join(lines) + "\n")
    for name in ("samples", "masks", "dataset.json"):
        src = calib_dir / name
        if src.is_dir():
            shutil.copytree(src, few / name)
        elif src.exists():
            shutil.copy(src, few / name)
    out = tmp_path / "q.onnx"
    base = ["export", "--checkpoint", "embedded", "--format", "onnx", "--out", str(out), "--quantize", "int8"]
    cases = {
        ("--calibration", str(tmp_path)): "is not a dataset folder: it has no manifest.jsonl",
        ("--calibration", str(tmp_path / "none")): "does not exist",
        ("--calibration", str(few)): "2 scene(s), too few to calibrate on",
        (): "needs --calibration DIR",
        ("--calibration", str(calib_dir), "--format", "exported-program"): "give --format onnx",
        ("--calibration", str(calib_dir), "--checkpoint", "random"): "--checkpoint random is an untrained init",
    }
    for extra, message in cases.items():
        assert main([*base, *extra]) == 2, extra
        assert message in capsys.readouterr().err, extra
    assert main(["export", "--checkpoint", "embedded", "--format", "onnx", "--out", str(out), "--calibration", "x"])
    assert "only applies with --quantize int8" in capsys.readouterr().err
    assert not out.exists()


@pytest.mark.parametrize(("hidden", "quantizer"), [("onnxruntime.quantization", "onnxruntime"), ("nncf", "nncf")])
def test_quantize_without_its_extra_names_it(calib_dir, tmp_path, hidden, quantizer):
    prelude = f"import sys\nsys.modules[{hidden!r}] = None\nfrom scalablemap.cli import main\n"
    argv = ["export", "--checkpoint", "embedded", "--format", "onnx", "--quantize", "int8", "--quantizer", quantizer]
    argv += ["--calibration", str(calib_dir), "--out", str(tmp_path / "q.onnx")]
    code = prelude + f"sys.exit(main({argv!r}))"
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300, cwd=ROOT)
    assert r.returncode == 2, r.stderr
    assert "pip install 'scalablemap-serve[quantize]'" in r.stderr and "--quantize int8" in r.stderr
    assert not (tmp_path / "q.onnx").exists()


def test_bench_int8_backends_need_an_int8_file_of_the_checkpoint(nano, int8_file, tmp_path):
    from scalablemap.bench.backend_bench import int8_graph, parse_backends
    from scalablemap.model import checkpoint as ckpt
    from scalablemap.model.export import export_onnx

    assert parse_backends("onnxruntime-int8,openvino-int8") == ["torch", "onnxruntime-int8", "openvino-int8"]
    embedded = str(ckpt.default_checkpoint_path())
    assert int8_graph(str(int8_file), ["onnxruntime-int8"], embedded) == Path(int8_file)
    fp32 = export_onnx(nano.model, nano.cfg, tmp_path / "fp32.onnx", nano.checkpoint_sha256)
    with pytest.raises(ValueError, match="is not an int8 graph"):
        int8_graph(str(fp32), ["openvino-int8"], embedded)
    with pytest.raises(ValueError, match="give --checkpoint"):
        int8_graph(str(int8_file), ["openvino-int8"], None)
    with pytest.raises(ValueError, match="need --int8-onnx"):
        int8_graph(None, ["onnxruntime-int8"], embedded)
