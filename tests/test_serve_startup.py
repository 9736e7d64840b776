"""`scalablemap serve` says why it cannot serve, and `info` and `/v1/model` describe the input the same way.

- A --checkpoint that is not a file, or --device cuda without CUDA: exit 2 with one sentence, before the port is
  bound, no traceback.
- Before binding, cheap checks of the files: the checkpoint's safetensors header, an --onnx that parses and is an
  export of the checkpoint (exit 2, one sentence naming the file).
- A model load that fails anyway: one log line, the files being loaded and the reason in words (`model load
  failed: checkpoint not found: ...`), no traceback (the type names an unexpected error).
- `scalablemap info` and `GET /v1/model` both give `input_size` (what each camera is resized to), `crop_top` and
  `padded_size` (the network's input), from the one `ModelConfig.input_description`.
"""

from __future__ import annotations

import json
import logging
import subprocess
import sys

import httpx
import pytest

from scalablemap.model.config import get_preset
from scalablemap.service.logs import JsonFormatter
from scalablemap.service.testing import FakePredictor, ServerThread


def _serve(*argv: str) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, "-m", "scalablemap.cli", "serve", "--port", "1", *argv],
        capture_output=True,
        text=True,
        timeout=120,
    )


def test_serve_refuses_a_missing_checkpoint_in_one_sentence(tmp_path):
    missing = tmp_path / "nope.safetensors"
    r = _serve("--checkpoint", str(missing))
    out = r.stdout + r.stderr
    assert r.returncode == 2, out
    assert f"--checkpoint {missing} does not exist" in out and "Traceback" not in out
    r = _serve("--checkpoint", str(tmp_path))  # a folder
    assert r.returncode == 2 and "is a folder" in r.stdout + r.stderr


def test_serve_refuses_cuda_without_cuda():
    torch = pytest.importorskip("torch")
    if torch.cuda.is_available():
        pytest.skip("this machine has CUDA")
    r = _serve("--device", "cuda")
    out = r.stdout + r.stderr
    assert r.returncode == 2, out
    assert "--device cuda: CUDA is not available" in out and "Traceback" not in out


def _failed_load(exc: Exception, caplog) -> tuple[str, logging.LogRecord]:
    def factory(settings):
        raise exc

    st = ServerThread(predictor_factory=factory)
    with caplog.at_level(logging.ERROR, logger="scalablemap.service"):
        st.start(wait_ready=False)
        assert not st.runtime.wait_loaded(30)
        st.stop()
    records = [r for r in caplog.records if r.getMessage().startswith("model load failed")]
    assert len(records) == 1, [r.getMessage() for r in caplog.records]
    assert st.runtime.reason == records[0].getMessage()
    return st.server.exit_code, records[0]


def test_a_failed_model_load_logs_its_reason_first_in_words(caplog):
    code, record = _failed_load(FileNotFoundError("checkpoint not found: /models/x.safetensors"), caplog)
    assert code == 3  # the runner exits non-zero
    assert record.getMessage() == "model load failed: checkpoint not found: /models/x.safetensors"
    assert record.exc_info is None
    line = json.loads(JsonFormatter().format(record))
    assert line["msg"] == record.getMessage() and "exc" not in line and line["error"] == "FileNotFoundError"


def test_an_unexpected_load_error_is_one_line_with_its_type_and_no_traceback(caplog):
    _, record = _failed_load(KeyError("backbone.stem.weight"), caplog)
    assert record.getMessage() == "model load failed: KeyError: 'backbone.stem.weight'"
    line = json.loads(JsonFormatter().format(record))
    assert "exc" not in line and record.exc_info is None


def test_a_failed_load_names_the_files_it_was_loading(caplog, tmp_path):
    onnx = tmp_path / "m.onnx"

    def factory(settings):
        raise RuntimeError("[ONNXRuntimeError] : 7 : INVALID_PROTOBUF : Load model failed")

    from scalablemap.service.config import Settings

    st = ServerThread(settings=Settings(port=0, backend="onnxruntime", onnx=str(onnx)), predictor_factory=factory)
    with caplog.at_level(logging.ERROR, logger="scalablemap.service"):
        st.start(wait_ready=False)
        assert not st.runtime.wait_loaded(30)
        st.stop()
    msg = st.runtime.reason
    assert msg == f"model load failed (--onnx {onnx}): [ONNXRuntimeError] : 7 : INVALID_PROTOBUF : Load model failed"
    assert len(msg.splitlines()) == 1


def _tiny_onnx(path, checkpoint_sha256=None):
    """A one-node ONNX graph (Identity), with the export's identity metadata when given."""
    onnx = pytest.importorskip("onnx")
    from onnx import TensorProto, helper

    x = helper.make_tensor_value_info("x", TensorProto.FLOAT, [1])
    y = helper.make_tensor_value_info("y", TensorProto.FLOAT, [1])
    model = helper.make_model(helper.make_graph([helper.make_node("Identity", ["x"], ["y"])], "g", [x], [y]))
    if checkpoint_sha256 is not None:
        helper.set_model_props(model, {"scalablemap.checkpoint_sha256": checkpoint_sha256})
    onnx.save(model, str(path))
    return path


def test_serve_checks_the_files_before_binding(tmp_path):
    """A corrupt checkpoint, a corrupt --onnx, an --onnx of another checkpoint or of no checkpoint: exit 2 and
    one sentence naming the file, before the port is bound (--port 1 would fail to bind as non-root anyway: the
    sentence is the check's, not the bind's)."""
    pytest.importorskip("onnxruntime")
    bad_ckpt = tmp_path / "bad.safetensors"
    bad_ckpt.write_bytes(b"\x10\x00\x00\x00\x00\x00\x00\x00not json at all!")
    corrupt = tmp_path / "corrupt.onnx"
    corrupt.write_bytes(b"\xff\xff\xff\xff this is not a protobuf" * 10)
    other = _tiny_onnx(tmp_path / "other.onnx", "f" * 64)
    foreign = _tiny_onnx(tmp_path / "foreign.onnx")
    cases = [
        (["--checkpoint", str(bad_ckpt)], f"--checkpoint {bad_ckpt}", "safetensors"),
        (["--backend", "onnxruntime", "--onnx", str(corrupt)], f"--onnx {corrupt} is not an ONNX file", "parse"),
        (["--backend", "onnxruntime", "--onnx", str(other)], f"--onnx {other} was exported from checkpoint", "f" * 64),
        (["--backend", "onnxruntime", "--onnx", str(foreign)], f"--onnx {foreign} carries no", "scalablemap export"),
    ]
    for argv, named, detail in cases:
        r = _serve(*argv)
        err = r.stderr.strip()
        assert r.returncode == 2, (argv, r.stdout[-1500:], err[-1500:])
        assert err.startswith("scalablemap serve: error: ") and len(err.splitlines()) == 1, err
        assert named in err and detail in err and "Traceback" not in err, err
        assert "Uvicorn running" not in r.stdout + err  # refused before binding


def test_info_and_v1_model_describe_the_input_alike(capsys):
    pytest.importorskip("torch")
    from scalablemap.cli import main as cli_main

    cfg = get_preset("nano")
    assert cli_main(["info", "--preset", "nano", "--json"]) == 0
    info = json.loads(capsys.readouterr().out)
    fake = FakePredictor(cfg)
    with ServerThread(predictor_factory=lambda s: fake) as st:
        model = httpx.get(st.url + "/v1/model", timeout=10).json()
    want = {
        "input_size": {"height": cfg.image_size[0], "width": cfg.image_size[1]},
        "crop_top": cfg.crop_top,
        "padded_size": {"height": cfg.image_size[0] - cfg.crop_top, "width": cfg.image_size[1]},
    }
    assert cfg.crop_top > 0 and want["padded_size"] == dict(zip(("height", "width"), cfg.padded_size))
    for key, value in want.items():
        assert info[key] == value == model[key], key
    assert cli_main(["info", "--preset", "nano"]) == 0
    table = capsys.readouterr().out
    rows = dict(line.split("  ", 1) for line in table.splitlines())
    assert rows["crop_top (rows dropped at the top)"].strip() == str(cfg.crop_top)
    assert f"{cfg.image_size[0]} x {cfg.image_size[1]} (height x width)" in table


def test_the_real_predictor_states_the_same_input_description():
    pytest.importorskip("torch")
    from scalablemap.model.inference import Predictor

    predictor = Predictor.load(preset="nano", device="cpu")
    info = predictor.info()
    assert {k: info[k] for k in ("input_size", "crop_top", "padded_size")} == predictor.cfg.input_description()


def test_v1_model_and_the_ready_line_say_whether_tracing_is_on_and_state_the_streams_once(caplog):
    pytest.importorskip("torch")
    fake = FakePredictor(get_preset("nano"))
    with caplog.at_level(logging.INFO, logger="scalablemap.service"):
        with ServerThread(predictor_factory=lambda s: fake) as st:
            model = httpx.get(st.url + "/v1/model", timeout=10).json()
    assert model["service"]["tracing"] == {"enabled": False}
    ready = [r for r in caplog.records if r.getMessage() == "model ready"]
    assert len(ready) == 1
    assert ready[0].tracing == {"enabled": False} and ready[0].onnx_file is None
    assert ready[0].inference_streams == fake.streams and "inference_streams" not in ready[0].threads
