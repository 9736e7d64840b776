"""The OpenAPI document is the service (service/contract.py): schemathesis, with all of its checks, fuzzes a live
`scalablemap serve` subprocess from its own /openapi.json and finds no failure; real answers of every route
validate against the documented schemas and media types.

The fuzzing is bounded (a fixed seed, a few dozen cases per operation, no example database) so it runs in the
suite in well under a minute; one check is narrowed for one operation, with the reason in SCHEMATHESIS_TOML.
"""

from __future__ import annotations

import shutil
import subprocess
import sys

import httpx
import jsonschema
import pytest

from scalablemap.service.testing import free_port, multipart_files, synthetic_request, wait_ready

pytest.importorskip("torch")

from test_service_e2e import _start, _stop

MAX_EXAMPLES = 40
SEED = 20261216

SCHEMATHESIS_TOML = """
[[operations]]
include-name = "POST /v1/predict"
# positive_data_acceptance ("schema-valid requests are accepted") cannot fully apply here: JSON Schema cannot say
# "a decodable JPEG or PNG of at least 2x2 pixels whose size fits the intrinsics" nor "a unit quaternion", so
# the fuzzer's schema-valid bodies (1x1 PNGs, zero quaternions) are rightly answered 422 (problem+json naming the
# field). The check still runs with 422 added to its expected statuses (an explicit `enabled = false` here would
# be overridden by `--checks all`): a 400, 413, 415 or 5xx on schema-valid data still fails it.
# test_real_answers_match_the_document sends real valid requests.
checks.positive_data_acceptance.expected-statuses = ["2xx", "422"]
"""


@pytest.fixture(scope="module")
def served(tmp_path_factory):
    port = free_port()
    log_path = tmp_path_factory.mktemp("contract") / "server.log"
    with open(log_path, "wb") as log:
        proc = _start(port, env={"SCALABLEMAP_DEVICE": "cpu"}, stdout=log)
    url = f"http://127.0.0.1:{port}"
    try:
        wait_ready(url, proc, log_path=log_path)
        yield url
    finally:
        _stop(proc)


def _schemathesis() -> list[str]:
    exe = shutil.which("schemathesis") or shutil.which("st")
    if exe is not None:
        return [exe]
    return [sys.executable, "-m", "schemathesis.cli"]


def test_schemathesis_all_checks_find_nothing(served, tmp_path):
    config = tmp_path / "schemathesis.toml"
    config.write_text(SCHEMATHESIS_TOML)
    cmd = [
        *_schemathesis(),
        "--config-file",
        str(config),
        "run",
        served + "/openapi.json",
        "--checks",
        "all",
        "--max-examples",
        str(MAX_EXAMPLES),
        "--seed",
        str(SEED),
        "--workers",
        "1",
        "--generation-database",
        "none",
        "--request-timeout",
        "30",
        "--no-color",
        "--report-dir",
        str(tmp_path / "report"),
    ]
    out = subprocess.run(cmd, capture_output=True, text=True, timeout=300, cwd=tmp_path)
    text = out.stdout + out.stderr
    assert out.returncode == 0, text[-8000:]
    assert "Tested: 5" in text, text[-3000:]  # every documented operation was fuzzed
    assert "No issues found" in text or "passed" in text, text[-3000:]


def _document(url: str) -> dict:
    return httpx.get(url + "/openapi.json").json()


def _validate(doc: dict, path: str, method: str, status: int, response: httpx.Response) -> None:
    """`response` has a media type and a body the document lists for (path, method, status)."""
    resp = doc["paths"][path][method]["responses"][str(status)]
    media = response.headers["content-type"].split(";")[0].strip()
    assert media in resp["content"], (path, status, media, list(resp["content"]))
    schema = resp["content"][media].get("schema")
    if schema is None or media not in ("application/json", "application/problem+json"):
        return
    full = {**schema, "components": doc["components"]}
    jsonschema.validate(response.json(), full, cls=jsonschema.Draft202012Validator)
    for name, h in resp.get("headers", {}).items():
        if h.get("required"):
            assert name.lower() in response.headers, (path, status, name)


def test_real_answers_match_the_document(served):
    doc = _document(served)
    with httpx.Client(timeout=60) as c:
        _validate(doc, "/healthz", "get", 200, c.get(served + "/healthz"))
        _validate(doc, "/readyz", "get", 200, c.get(served + "/readyz"))
        _validate(doc, "/v1/model", "get", 200, c.get(served + "/v1/model"))
        m = c.get(served + "/metrics")
        _validate(doc, "/metrics", "get", 200, m)
        assert m.headers["content-type"].startswith("text/plain; version=")
        images, calib = synthetic_request(size=(800, 450), sample_id="contract")
        r = c.post(served + "/v1/predict", files=multipart_files(images, calib), params={"score_threshold": 0.0})
        assert r.status_code == 200 and r.headers["content-type"] == "application/json"
        _validate(doc, "/v1/predict", "post", 200, r)
        assert r.json()["features"]
        png = c.post(served + "/v1/predict", files=multipart_files(images, calib), headers={"accept": "image/png"})
        _validate(doc, "/v1/predict", "post", 200, png)
        bad = c.post(served + "/v1/predict", files=multipart_files(images, b'{"cameras": {}}'))
        assert bad.status_code == 422
        _validate(doc, "/v1/predict", "post", 422, bad)
        _validate(doc, "/v1/predict", "post", 415, c.post(served + "/v1/predict", content=b"x"))
        slow = c.post(served + "/v1/predict", content=b"x", headers={"x-request-timeout-ms": "-1"})
        _validate(doc, "/v1/predict", "post", 400, slow)


def test_document_states_the_request_contract(served):
    doc = _document(served)
    op = doc["paths"]["/v1/predict"]["post"]
    body = op["requestBody"]["content"]["multipart/form-data"]
    assert body["encoding"]["calibration"]["contentType"] == "application/json"
    calib = body["schema"]["properties"]["calibration"]
    cam = calib["properties"]["cameras"]["properties"]["CAM_FRONT"]
    assert cam["properties"]["sensor2ego"]["properties"]["translation"]["items"]["maximum"] == 20.0
    fx = cam["properties"]["intrinsics"]["prefixItems"][0]["prefixItems"][0]
    assert fx["minimum"] == 0.1 and fx["maximum"] == 1e6
    assert body["schema"]["additionalProperties"] is False
    params = {p["name"]: p for p in op["parameters"]}
    assert params["score_threshold"]["schema"]["type"] == "number"  # no `null` alternative in a query
    assert params["X-Request-Timeout-Ms"]["in"] == "header"
    statuses = set(op["responses"])
    assert {"200", "400", "406", "408", "413", "415", "422", "503", "504"} <= statuses
    for status in statuses - {"200"}:
        assert list(op["responses"][status]["content"]) == ["application/problem+json"], status
    assert "HTTPValidationError" not in doc["components"]["schemas"]
    assert list(doc["paths"]["/metrics"]["get"]["responses"]["200"]["content"]) == ["text/plain"]
