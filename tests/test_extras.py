"""What each extra must hold, and what happens when an optional dependency is missing.

The clean-environment installs (tests/test_install.py) prove the extras for real; these tests pin the import
boundaries in the dev environment, where every dependency is installed, by hiding modules in a subprocess.
"""

from __future__ import annotations

import json
import re
import subprocess
import sys
import tomllib
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
TRAINING_ONLY = ["scipy", "matplotlib", "tqdm"]  # the [model] extra's dependencies that serving must not need
GRAPH_BACKENDS = ["onnx", "onnxruntime", "openvino"]  # the [onnx] / [openvino] extras: the default serve needs neither
TRAINING_MODULES = [
    "scalablemap.model.targets",
    "scalablemap.model.criterion",
    "scalablemap.model.matcher",
    "scalablemap.training",
    "scalablemap.data.synth",
]


def _run(code: str, hide: list[str], timeout: float = 300) -> subprocess.CompletedProcess:
    """Run `code` in a fresh interpreter where the modules in `hide` cannot be imported."""
    prelude = f"import sys\nfor _m in {hide!r}: sys.modules[_m] = None\n"
    return subprocess.run(
        [sys.executable, "-c", prelude + code], capture_output=True, text=True, timeout=timeout, cwd=ROOT
    )


def _extra_requirements() -> dict[str, set[str]]:
    project = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]
    out = {"base": {re.split(r"[<>=!~; \[]", d, maxsplit=1)[0].lower() for d in project["dependencies"]}}
    for extra, deps in project["optional-dependencies"].items():
        out[extra] = {re.split(r"[<>=!~; \[]", d, maxsplit=1)[0].lower() for d in deps}
    return out


def test_extras_table_matches_pyproject():
    from scalablemap._extras import EXTRAS

    reqs = _extra_requirements()
    for extra, modules in EXTRAS.items():
        for _module, dist in modules.items():
            if dist == "starlette":  # comes with fastapi, pinned in constraints.txt
                continue
            assert dist in reqs[extra], f"_extras says [{extra}] installs {dist}, pyproject.toml does not"
    # serving carries no training dependency; the base install carries neither torch nor the web stack
    assert not set(TRAINING_ONLY) & reqs["serve"]
    assert not {"torch", "fastapi", "uvicorn", "safetensors"} & reqs["base"]
    assert "shapely" in reqs["base"]  # evaluation of prediction files and synth are base features


def test_quantizer_has_an_extra_of_its_own():
    """`export --quantize int8` needs [quantize] (nncf, onnx, onnxruntime's quantization tools); [serve] never
    carries a quantizer, and serving an int8 file needs only [onnx] or [openvino]."""
    from scalablemap._extras import EXTRAS, extra_for

    reqs = _extra_requirements()
    assert {"nncf", "onnx", "onnxruntime"} <= reqs["quantize"] and set(EXTRAS["quantize"]) == {
        "nncf",
        "onnx",
        "onnxruntime",
    }
    assert "nncf" not in reqs["serve"] and "nncf" not in reqs["onnx"] and "nncf" not in reqs["openvino"]
    assert extra_for("nncf") == "quantize" and extra_for("onnx") == "onnx"


def test_serving_path_runs_without_training_dependencies():
    """The embedded checkpoint loads, predicts and the app answers /readyz with scipy, matplotlib and tqdm hidden
    (and onnx, onnxruntime, openvino: the default backend is torch),
    and no training module is imported on the way."""
    code = f"""
import json
from fastapi.testclient import TestClient
from scalablemap.service.app import create_app
from scalablemap.service.config import Settings
from scalablemap.service.testing import multipart_files, synthetic_request

app = create_app(Settings(device="cpu"))
with TestClient(app) as client:
    import time
    for _ in range(600):
        if client.get("/readyz").status_code == 200:
            break
        time.sleep(0.1)
    images, calib = synthetic_request(size=(800, 450))
    r = client.post("/v1/predict?score_threshold=0.05", files=multipart_files(images, calib))
    assert r.status_code == 200, r.text
    body = r.json()
assert body["type"] == "FeatureCollection", body
bad = [m for m in {TRAINING_MODULES!r} if m in sys.modules]
print(json.dumps({{"features": len(body["features"]), "training_modules": bad}}))
"""
    res = _run(code, TRAINING_ONLY + GRAPH_BACKENDS)
    assert res.returncode == 0, res.stdout[-3000:] + res.stderr[-3000:]
    out = json.loads(res.stdout.strip().splitlines()[-1])
    assert out["training_modules"] == []


def test_untrained_predictor_needs_no_training_dependencies():
    code = f"""
from scalablemap.model.inference import Predictor
p = Predictor.load(preset="nano", device="cpu", use_default_checkpoint=False, seed=3)
assert p.weights == "untrained"
bad = [m for m in {TRAINING_MODULES!r} if m in sys.modules]
assert not bad, bad
print("ok")
"""
    res = _run(code, TRAINING_ONLY)
    assert res.returncode == 0, res.stdout[-3000:] + res.stderr[-3000:]


def _cli(args: list[str], hide: list[str]) -> subprocess.CompletedProcess:
    return _run(f"from scalablemap.cli import main\nsys.exit(main({args!r}))", hide)


def test_cli_names_the_extra_when_torch_is_missing(tmp_path):
    res = _cli(
        ["train", "--preset", "nano", "--data", str(tmp_path), "--out", str(tmp_path / "o"), "--steps", "1"], ["torch"]
    )
    assert res.returncode == 2, res.stdout + res.stderr
    assert "'torch'" in res.stderr and "pip install 'scalablemap-serve[model]'" in res.stderr
    assert "Traceback" not in res.stderr


def test_cli_names_the_serve_extra(tmp_path):
    res = _cli(["serve", "--port", "0"], ["fastapi"])
    assert res.returncode == 2, res.stdout + res.stderr
    assert "'fastapi'" in res.stderr and "[serve]" in res.stderr and "Traceback" not in res.stderr
    res = _cli(["serve", "--port", "0"], ["torch"])
    assert res.returncode == 2 and "'torch'" in res.stderr and "[serve]" in res.stderr, res.stderr


def test_eval_of_a_checkpoint_names_the_model_extra(tmp_path):
    """`eval` itself is a base command (prediction files); with --checkpoint it needs torch, and says so."""
    from synth_util import make_synth

    make_synth(tmp_path / "d", 1, 5)
    res = _cli(["eval", "--data", str(tmp_path / "d"), "--checkpoint", "x.safetensors"], ["torch"])
    assert res.returncode == 2, res.stdout + res.stderr
    assert "'torch'" in res.stderr and "[model]" in res.stderr


def test_library_import_names_the_extra():
    res = _run("import scalablemap.model", ["torch"])
    assert res.returncode != 0 and "pip install 'scalablemap-serve[model]'" in res.stderr, res.stderr
    res = _run("import scalablemap.model.matcher", ["scipy"])
    assert res.returncode != 0 and "[model]" in res.stderr and "'scipy'" in res.stderr, res.stderr


def test_an_unrelated_import_error_is_not_disguised():
    """A missing module that no extra installs is a bug and keeps its traceback."""
    from scalablemap._extras import explain

    assert explain(ModuleNotFoundError("No module named 'nonexistent_xyz'", name="nonexistent_xyz"), "x") is None
