"""Exported graphs (scalablemap.model.export) and the backends behind the Predictor (scalablemap.model.engines).

ONNX Runtime and OpenVINO must give PyTorch's raw outputs on held-out synthetic scenes (seed 424242, the README's
held-out seed, never used in training), and the same decoded elements (ego frame, metres). Tolerances, stated
once: raw logits within 2e-3, normalised points within 2e-4 (2.4 cm along the 120 m x range at most; the measured
figures in docs/export.md are smaller); decoded elements: same count, scores within 1e-3, chamfer <= 1 cm.
"""

from __future__ import annotations

import concurrent.futures
import json
import os
import subprocess
import sys
from pathlib import Path

import httpx
import numpy as np
import pytest

torch = pytest.importorskip("torch")
pytest.importorskip("onnx")
pytest.importorskip("onnxruntime")

ROOT = Path(__file__).resolve().parents[1]
LOGIT_ATOL, POINT_ATOL, SCORE_ATOL, CHAMFER_M = 2e-3, 2e-4, 1e-3, 0.01


@pytest.fixture(scope="module")
def nano():
    from scalablemap.model.inference import Predictor

    return Predictor.load(preset="nano", device="cpu", batch_mode="batched")


@pytest.fixture(scope="module")
def heldout(nano, tmp_path_factory):
    """Three prepared held-out synthetic samples (the real `scalablemap synth`, seed 424242)."""
    from PIL import Image
    from synth_util import make_synth

    from scalablemap.data.manifest import read_manifest

    root = tmp_path_factory.mktemp("heldout")
    make_synth(root, 3, 424242, image_size="384x216")
    out = []
    for _line, sample in read_manifest(root / "manifest.jsonl"):
        images = [np.asarray(Image.open(root / sample.images[c]).convert("RGB")) for c in sample.images]
        out.append(nano.prepare(images, sample.calibration()))
    return out


@pytest.fixture(scope="module")
def onnx_files(nano, tmp_path_factory):
    from scalablemap.model.export import export_onnx

    folder = tmp_path_factory.mktemp("onnx")
    sha = nano.checkpoint_sha256
    return {b[0]: export_onnx(nano.model, nano.cfg, folder / f"nano-{b}.onnx", sha, b) for b in ("1", "dynamic")}


def _batch(samples):
    from scalablemap.model.preprocess import collate

    return collate(samples)


def _assert_raw_close(ref: dict, got: dict) -> None:
    np.testing.assert_allclose(got["pred_logits"], ref["pred_logits"], rtol=0, atol=LOGIT_ATOL)
    np.testing.assert_allclose(got["pred_points"], ref["pred_points"], rtol=0, atol=POINT_ATOL)
    np.testing.assert_allclose(got["drivable_logits"], ref["drivable_logits"], rtol=0, atol=LOGIT_ATOL)


def _chamfer(a: np.ndarray, b: np.ndarray) -> float:
    d = np.linalg.norm(a[:, None, :] - b[None, :, :], axis=-1)
    return float((d.min(1).mean() + d.min(0).mean()) / 2)


def assert_same_elements(ref: list[dict], got: list[dict]) -> None:
    """Same count; each element matched by (query id, category) (a query may give one element per class): score
    within 1e-3, chamfer <= 1 cm."""
    assert len(got) == len(ref), (len(got), len(ref))
    by_query = {(e["query_id"], e["category"]): e for e in got}
    assert len(by_query) == len(got)
    for e in ref:
        g = by_query[(e["query_id"], e["category"])]
        assert abs(g["score"] - e["score"]) <= SCORE_ATOL, (g["score"], e["score"])
        assert _chamfer(np.asarray(g["points"]), np.asarray(e["points"])) <= CHAMFER_M


def test_onnxruntime_matches_torch_on_heldout_samples(nano, heldout, onnx_files):
    """Fixed batch 1 sample by sample, dynamic batch with all three at once: raw outputs and decoded elements."""
    from scalablemap.model.engines import OnnxRuntimeEngine, TorchEngine

    imgs, ego2img = _batch(heldout)
    assert not any(m.training for m in nano.model.modules())  # the exports left the model in eval mode
    with torch.inference_mode():
        ref = TorchEngine(nano.model, nano.device).forward(imgs, ego2img)
    fixed, dynamic = OnnxRuntimeEngine(onnx_files["1"]), OnnxRuntimeEngine(onnx_files["d"])
    assert (fixed.static_batch, dynamic.static_batch) == (1, None)
    for engine in (fixed, dynamic):  # the fixed graph runs the batch of three sample by sample
        got = engine.forward(imgs, ego2img)
        _assert_raw_close(ref, got)
        decoded_ref = nano.postprocess(ref, decay=False)
        decoded = nano.postprocess(got, decay=False)
        assert sum(len(e) for e in decoded_ref) > 0  # the trained model finds elements in these scenes
        for r, g in zip(decoded_ref, decoded):
            assert_same_elements(r, g)


def test_onnx_metadata_and_ops(nano, onnx_files):
    import onnx

    from scalablemap.model.export import read_metadata

    meta = read_metadata(onnx_files["d"])
    assert meta["scalablemap.preset"] == "nano"
    assert meta["scalablemap.checkpoint_sha256"] == nano.checkpoint_sha256
    assert json.loads(meta["scalablemap.inputs"])["imgs"] == ["batch", 6, 3, *nano.cfg.padded_size]
    assert json.loads(meta["scalablemap.outputs"])["pred_points"] == ["batch", 30, nano.cfg.num_points, 2]
    assert json.loads(meta["scalablemap.frame"])["axes"] == {"x": "forward", "y": "left", "z": "up"}
    proto = onnx.load(str(onnx_files["1"]))
    assert proto.opset_import[0].version == 18
    assert "GridSample" in {n.op_type for n in proto.graph.node}  # the deformable attention (TensorRT >= 8.6)
    assert [d.dim_value for d in proto.graph.input[0].type.tensor_type.shape.dim] == [1, 6, 3, *nano.cfg.padded_size]


def test_openvino_matches_torch(nano, heldout, onnx_files):
    pytest.importorskip("openvino")
    from scalablemap.model.engines import OpenVinoEngine, TorchEngine

    imgs, ego2img = _batch(heldout[:2])
    with torch.inference_mode():
        ref = TorchEngine(nano.model, nano.device).forward(imgs, ego2img)
    for key in "1d":
        _assert_raw_close(ref, OpenVinoEngine(onnx_files[key]).forward(imgs, ego2img))


@pytest.mark.parametrize("backend", ["onnxruntime", "openvino"])
def test_two_streams_run_concurrent_calls_to_the_same_answers(nano, heldout, onnx_files, backend):
    """An engine built for two inference streams (OpenVINO: two streams and an infer request each) answers two
    calls made at once from two threads as it answers them one by one."""
    pytest.importorskip(backend)
    from scalablemap.model.engines import GRAPH_ENGINES

    engine = GRAPH_ENGINES[backend](onnx_files["1"], 1, 2)
    inputs = [_batch([s]) for s in heldout[:2]]
    alone = [engine.forward(*x) for x in inputs]
    with concurrent.futures.ThreadPoolExecutor(2) as pool:
        together = list(pool.map(lambda x: engine.forward(*x), inputs * 2))
    for ref, got in zip(alone * 2, together):
        for key in ref:
            if ref[key] is not None:
                torch.testing.assert_close(got[key], ref[key], rtol=0, atol=1e-5, msg=key)


def test_exported_program_round_trips(nano, heldout, tmp_path):
    """A batch-1 .pt2 loads back (torch.export.load) and gives the module's outputs on each held-out sample (the
    dynamic-batch program is the same call with batch="dynamic": minutes on 2 busy cores, run by hand, see
    docs/export.md)."""
    from scalablemap.model.export import RawHeads, export_program, load_program, read_metadata

    path = export_program(nano.model, nano.cfg, tmp_path / "nano.pt2", nano.checkpoint_sha256, batch="1")
    assert read_metadata(path)["scalablemap.checkpoint_sha256"] == nano.checkpoint_sha256
    program = load_program(path)
    for sample in heldout[:2]:
        imgs, ego2img = _batch([sample])
        with torch.inference_mode():
            ref = RawHeads(nano.model, nano.cfg)(imgs, ego2img)
            got = program(imgs, ego2img)
        for r, g in zip(ref, got):
            torch.testing.assert_close(g, r, rtol=1e-5, atol=1e-5)


def test_export_cli_errors_name_the_problem(tmp_path, capsys):
    from scalablemap.cli import main

    bad = tmp_path / "bad.safetensors"
    bad.write_bytes(b"not a checkpoint")
    out = ["--format", "onnx", "--out", str(tmp_path / "x.onnx")]
    cases = {
        ("--checkpoint", str(tmp_path / "none.safetensors"), *out): "does not exist",
        ("--checkpoint", str(bad), *out): "not a loadable checkpoint",
        ("--checkpoint", "embedded", "--preset", "paper-r50-long", *out): "disagrees with the checkpoint",
        ("--checkpoint", "embedded", "--format", "onnx", "--out", str(tmp_path / "no" / "x.onnx")): "--out",
    }
    for args, message in cases.items():
        assert main(["export", *args]) == 2
        assert message in capsys.readouterr().err, args
    with pytest.raises(SystemExit) as exit_:
        main(["export", "--checkpoint", "embedded", "--format", "tflite", "--out", str(tmp_path / "x.onnx")])
    assert exit_.value.code == 2 and "invalid choice: 'tflite'" in capsys.readouterr().err
    assert not (tmp_path / "x.onnx").exists()


def test_missing_onnx_extra_is_named():
    """With onnx hidden, `export --format onnx` and `serve --backend onnxruntime` name the extra to install."""
    prelude = "import sys\nfor m in ('onnx', 'onnxruntime'): sys.modules[m] = None\nfrom scalablemap.cli import main\n"
    for argv, hint in (
        (["export", "--checkpoint", "embedded", "--format", "onnx", "--out", "/tmp/never.onnx"], "[onnx]"),
        (["serve", "--backend", "onnxruntime", "--port", "1"], "pip install 'scalablemap-serve[onnx]'"),
    ):
        code = prelude + f"sys.exit(main({argv!r}))"
        r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300, cwd=ROOT)
        assert r.returncode == 2 and hint in r.stderr, r.stderr
    r = subprocess.run(
        [sys.executable, "-m", "scalablemap.cli", "serve", "--backend", "tensorrt"], capture_output=True, text=True
    )
    assert r.returncode == 2 and "invalid choice: 'tensorrt'" in r.stderr


def _features(url: str, request) -> list[dict]:
    from scalablemap.service.testing import multipart_files

    params = {"score_threshold": 0.2, "max_elements": 100}
    r = httpx.post(url + "/v1/predict", files=multipart_files(*request), params=params, timeout=120)
    assert r.status_code == 200, r.text
    return r.json()["features"]


def _as_elements(features: list[dict]) -> list[dict]:
    out = []
    for f in features:
        coords = f["geometry"]["coordinates"]
        points = coords[0] if f["geometry"]["type"] == "Polygon" else coords
        props = f["properties"]
        out.append(
            {
                "query_id": props["query_id"],
                "category": props["category"],
                "score": props["score"],
                "points": np.asarray(points, dtype=float),
            }
        )
    return out


def test_serve_backends_answer_the_same_geojson(nano, tmp_path):
    """A real server per backend (the default factory: checkpoint, export to the cache, warm-up): the same request
    gives the same elements as the torch server, and /v1/model names the backend and its version."""
    from scalablemap.model.engines import cached_onnx
    from scalablemap.service.testing import ServerThread, synthetic_request

    cache = tmp_path / "cache"
    cached_onnx(nano.model, nano.cfg, nano.checkpoint_sha256, "1", cache)  # what serve's start-up would export
    request = synthetic_request(size=(800, 450), seed=3)
    answers, infos = {}, {}
    backends = ["torch", "onnxruntime"] + (["openvino"] if _has("openvino") else [])
    for backend in backends:
        with ServerThread(backend=backend, export_cache_dir=cache, device="cpu", max_batch_size=1) as st:
            answers[backend] = _as_elements(_features(st.url, request))
            infos[backend] = httpx.get(st.url + "/v1/model").json()
    assert answers["torch"]
    for backend in backends:
        assert infos[backend]["backend"] == backend and infos[backend]["backend_version"]
        assert_same_elements(answers["torch"], answers[backend])
    assert len(list(cache.iterdir())) == 1  # the one cached export, reused by both graph backends


def test_two_inference_streams_serve_the_same_geojson(nano, tmp_path):
    """`--inference-streams 2`: the cores are split between two forwards (one thread each on two cores); auto
    (the default): two elastic streams on 2+ cores; the answers are those of one stream, and /v1/model says how
    many streams run."""
    from scalablemap.service.cpu_share import usable_cores
    from scalablemap.service.testing import ServerThread, synthetic_request

    requests = [synthetic_request(size=(800, 450), seed=s) for s in (3, 4)]
    answers, infos = {}, {}
    for streams in (1, 2, None):
        with ServerThread(inference_streams=streams, device="cpu", max_batch_size=1) as st:
            with concurrent.futures.ThreadPoolExecutor(2) as pool:  # two requests at once: both streams busy
                answers[streams] = list(pool.map(lambda r: _as_elements(_features(st.url, r)), requests * 2))
            infos[streams] = httpx.get(st.url + "/v1/model").json()
    auto = 2 if usable_cores() >= 2 else 1
    assert [i["inference_streams"] for i in infos.values()] == [1, 2, auto]
    assert "inference_threads" not in infos[2] and (
        auto == 1 or infos[None]["inference_threads"] == "elastic, 2 shared"
    )
    assert answers[1][0] and answers[1][1]
    for other in (2, None):
        for ref, got in zip(answers[1], answers[other]):
            assert_same_elements(ref, got)


def _has(module: str) -> bool:
    import importlib.util

    return importlib.util.find_spec(module) is not None


def test_auto_backend_measures_and_picks_the_fastest(nano, onnx_files, tmp_path):
    """`auto` times every installed backend on the warm-up sample and serves with the fastest; /v1/model's info
    carries the figures. An --onnx from another checkpoint is refused, naming both."""
    import shutil

    from scalablemap.model.engines import installed_backends
    from scalablemap.model.inference import Predictor

    p = Predictor(nano.cfg, nano.model, "cpu", nano.checkpoint_sha256, batch_mode="sequential")
    p.use_backend("auto", onnx=onnx_files["1"])
    figures = p.info()["backend_forward_ms"]
    assert set(figures) == set(installed_backends()) and all(v > 0 for v in figures.values())
    assert p.info()["backend"] == min(figures, key=figures.get)
    q = Predictor(nano.cfg, nano.model, "cpu", nano.checkpoint_sha256, batch_mode="sequential")
    q.use_backend("onnxruntime", onnx=onnx_files["1"])
    assert q.info()["onnx_file"] == str(onnx_files["1"])  # /v1/model and the ready line say which file is served
    other = Predictor(nano.cfg, nano.model, "cpu", "0" * 64, batch_mode="sequential")
    with pytest.raises(ValueError, match="was exported from checkpoint"):
        other.use_backend("onnxruntime", onnx=shutil.copy(onnx_files["1"], tmp_path / "copy.onnx"))


@pytest.mark.slow
@pytest.mark.skipif(not os.environ.get("SCALABLEMAP_TEST_R50"), reason="minutes and ~8 GB: SCALABLEMAP_TEST_R50=1")
def test_paper_r50_long_exports_to_both_formats(tmp_path):
    """paper-r50-long (no trained weights: a seeded random init) exports to ONNX and to an ExportedProgram; raw
    outputs match PyTorch (logits and drivable within 5e-3, points within 5e-3 of the normalised range: an
    untrained model's logits are large and its points sit near 0.5, so compare the raw outputs only)."""
    from scalablemap.model.engines import OnnxRuntimeEngine
    from scalablemap.model.export import (
        RawHeads,
        example_inputs,
        export_onnx,
        export_program,
        load_for_export,
        load_program,
    )

    model, cfg, sha = load_for_export("random", "paper-r50-long")
    x, e = example_inputs(cfg, 1, seed=11)
    with torch.inference_mode():
        ref = RawHeads(model, cfg)(x, e)
    got = OnnxRuntimeEngine(export_onnx(model, cfg, tmp_path / "r50.onnx", sha)).forward(x, e)
    for r, name in zip(ref, ("pred_logits", "pred_points", "drivable_logits")):
        np.testing.assert_allclose(got[name], r, rtol=0, atol=5e-3)
    program = load_program(export_program(model, cfg, tmp_path / "r50.pt2", sha))
    with torch.inference_mode():
        for r, g in zip(ref, program(x, e)):
            torch.testing.assert_close(g, r, rtol=1e-5, atol=1e-5)
