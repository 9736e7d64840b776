"""`scalablemap serve` says why it cannot serve, and `info` and `/v1/model` describe the input the same way.

- A --checkpoint that is not a file, or --device cuda without CUDA: exit 2 with one sentence, before the port is
  bound, no traceback.
- A model load that fails anyway: the log line is the reason in words (`model load failed: checkpoint not found:
  ...`), with no traceback for the loader's worded errors and one for anything else.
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


def test_an_unexpected_load_error_keeps_its_traceback_after_the_reason(caplog):
    _, record = _failed_load(KeyError("backbone.stem.weight"), caplog)
    assert record.getMessage() == "model load failed: 'backbone.stem.weight'"
    line = json.loads(JsonFormatter().format(record))
    assert list(line).index("msg") < list(line).index("exc") and "KeyError" in line["exc"]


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
