"""OpenTelemetry traces (service/tracing.py, scalablemap.tracecontext): what a local OTLP/HTTP receiver gets.

- The rule of the OTEL_* variables (off by default; on with an exporter or an OTLP endpoint; the values the
  service cannot honour are refused by `scalablemap serve` in one sentence).
- `scalablemap serve` (the command line's path, with the test's FakePredictor as the model) with
  OTEL_EXPORTER_OTLP_ENDPOINT pointing at a receiver in this test: a request with a `traceparent` gives one
  SERVER span under the remote parent, with the HTTP attributes, and the stage spans under it; two requests in
  one batch each get their own forward span with the batch size and the same batch id; the v2 infer route gets
  the same tree; probes are not traced; log lines carry the ids.
- Without OTEL_* the service imports no opentelemetry module of its own and answers as before; with OTEL_* but
  without the SDK it warns once and serves.
- The client and both labelers send the passed traceparent, else the current OpenTelemetry context.
"""

from __future__ import annotations

import asyncio
import gzip
import json
import os
import signal
import subprocess
import sys
import threading
import time
from concurrent.futures import ThreadPoolExecutor
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer

import httpx
import pytest

from scalablemap.client import AsyncMapClient, InvalidInputError, MapClient
from scalablemap.client.testing import fake_prediction, write_synthetic_manifest
from scalablemap.service.testing import free_port, multipart_files, synthetic_request, wait_ready
from scalablemap.service.tracing import TracingConfigError, trace_config

pytest.importorskip("opentelemetry.sdk")
pytest.importorskip("opentelemetry.proto")

TRACE_ID = "4bf92f3577b34da6a3ce929d0e0e4736"
PARENT_ID = "00f067aa0ba902b7"
TRACEPARENT = f"00-{TRACE_ID}-{PARENT_ID}-01"
STAGES = ["receive", "decode", "preprocess", "queue", "forward", "encode"]
SERVER_KIND = 2  # opentelemetry.proto.trace.v1.Span.SPAN_KIND_SERVER


def _clean_env(**extra: str) -> dict[str, str]:
    env = {k: v for k, v in os.environ.items() if not k.startswith("OTEL_") and k not in ("TRACEPARENT", "TRACESTATE")}
    env.update(extra)
    return env


# --- a local OTLP/HTTP receiver ------------------------------------------------------------------------------------
class Receiver:
    """POST /v1/traces (protobuf ExportTraceServiceRequest) on 127.0.0.1; `spans` are dicts, newest last."""

    def __init__(self):
        from opentelemetry.proto.collector.trace.v1.trace_service_pb2 import (
            ExportTraceServiceRequest,
            ExportTraceServiceResponse,
        )

        self.spans: list[dict] = []
        self.bad: list[str] = []
        self.lock = threading.Lock()
        receiver = self

        class Handler(BaseHTTPRequestHandler):
            def do_POST(self):
                body = self.rfile.read(int(self.headers.get("Content-Length", 0)))
                if self.headers.get("Content-Encoding") == "gzip":
                    body = gzip.decompress(body)
                if self.path != "/v1/traces" or self.headers.get("Content-Type") != "application/x-protobuf":
                    receiver.bad.append(f"{self.path} {self.headers.get('Content-Type')}")
                    self.send_response(404)
                    self.end_headers()
                    return
                request = ExportTraceServiceRequest.FromString(body)
                receiver.add(request)
                out = ExportTraceServiceResponse().SerializeToString()
                self.send_response(200)
                self.send_header("Content-Type", "application/x-protobuf")
                self.send_header("Content-Length", str(len(out)))
                self.end_headers()
                self.wfile.write(out)

            def log_message(self, *args):
                pass

        self.server = ThreadingHTTPServer(("127.0.0.1", 0), Handler)
        self.url = f"http://127.0.0.1:{self.server.server_address[1]}"
        self.thread = threading.Thread(target=self.server.serve_forever, daemon=True)

    def add(self, request) -> None:
        with self.lock:
            for rs in request.resource_spans:
                resource = _attributes(rs.resource.attributes)
                for ss in rs.scope_spans:
                    for s in ss.spans:
                        self.spans.append(
                            {
                                "name": s.name,
                                "kind": s.kind,
                                "trace_id": s.trace_id.hex(),
                                "span_id": s.span_id.hex(),
                                "parent": s.parent_span_id.hex(),
                                "start": s.start_time_unix_nano,
                                "end": s.end_time_unix_nano,
                                "attributes": _attributes(s.attributes),
                                "resource": resource,
                                "trace_state": s.trace_state,
                            }
                        )

    def of_trace(self, trace_id: str) -> list[dict]:
        with self.lock:
            return [s for s in self.spans if s["trace_id"] == trace_id]

    def wait_for(self, trace_id: str, n: int, timeout: float = 20.0) -> list[dict]:
        t0 = time.monotonic()
        while time.monotonic() - t0 < timeout:
            spans = self.of_trace(trace_id)
            if len(spans) >= n:
                return spans
            time.sleep(0.05)
        raise AssertionError(f"{len(self.of_trace(trace_id))} spans of trace {trace_id} arrived, wanted {n}")

    def __enter__(self):
        self.thread.start()
        return self

    def __exit__(self, *exc):
        self.server.shutdown()
        self.server.server_close()


def _attributes(kvs) -> dict:
    return {kv.key: getattr(kv.value, kv.value.WhichOneof("value")) for kv in kvs}


def _tree(spans: list[dict]) -> tuple[dict, dict[str, dict]]:
    servers = [s for s in spans if s["kind"] == SERVER_KIND]
    assert len(servers) == 1, [s["name"] for s in spans]
    children = {s["name"]: s for s in spans if s is not servers[0]}
    return servers[0], children


def _check_stage_tree(
    spans: list[dict], trace_id: str, parent: str, name: str = "POST /v1/predict"
) -> tuple[dict, dict[str, dict]]:
    """One server span `name` under `parent`; the six stages under it, in order, inside it."""
    server, children = _tree(spans)
    assert server["name"] == name
    assert server["trace_id"] == trace_id and server["parent"] == parent
    assert sorted(children) == sorted(STAGES), sorted(children)
    for name in STAGES:
        c = children[name]
        assert c["parent"] == server["span_id"] and c["trace_id"] == trace_id, name
        assert server["start"] <= c["start"] <= c["end"] <= server["end"], name
    starts = [children[n]["start"] for n in STAGES]
    assert starts == sorted(starts), "the stages are not in request order"
    return server, children


# --- the rule of the environment -------------------------------------------------------------------------------------
@pytest.mark.parametrize(
    "env, exporters",
    [
        ({}, None),  # off by default: nothing says where to send
        ({"OTEL_SERVICE_NAME": "x", "OTEL_TRACES_SAMPLER": "always_on"}, None),
        ({"OTEL_EXPORTER_OTLP_ENDPOINT": "http://c:4318"}, ("otlp",)),
        ({"OTEL_EXPORTER_OTLP_TRACES_ENDPOINT": "http://c:4318/v1/traces"}, ("otlp",)),
        ({"OTEL_TRACES_EXPORTER": "otlp"}, ("otlp",)),  # the spec's default endpoint, asked for by name
        ({"OTEL_TRACES_EXPORTER": "console,otlp"}, ("console", "otlp")),
        ({"OTEL_TRACES_EXPORTER": "none", "OTEL_EXPORTER_OTLP_ENDPOINT": "http://c:4318"}, None),
        ({"OTEL_SDK_DISABLED": "TRUE", "OTEL_TRACES_EXPORTER": "otlp"}, None),
        ({"OTEL_SDK_DISABLED": "false", "OTEL_EXPORTER_OTLP_ENDPOINT": "http://c"}, ("otlp",)),
    ],
)
def test_the_environment_rule(env, exporters):
    config = trace_config(env)
    assert (config.exporters if config else None) == exporters


def test_the_sampler_follows_the_spec_names():
    base = {"OTEL_EXPORTER_OTLP_ENDPOINT": "http://c:4318"}
    assert trace_config(base).sampler == "parentbased_always_on"
    c = trace_config({**base, "OTEL_TRACES_SAMPLER": "parentbased_traceidratio", "OTEL_TRACES_SAMPLER_ARG": "0.25"})
    assert (c.sampler, c.sampler_arg) == ("parentbased_traceidratio", 0.25)
    assert trace_config({**base, "OTEL_TRACES_SAMPLER": "traceidratio"}).sampler_arg == 1.0


@pytest.mark.parametrize(
    "env, named",
    [
        ({"OTEL_TRACES_EXPORTER": "zipkin"}, "OTEL_TRACES_EXPORTER"),
        ({"OTEL_TRACES_EXPORTER": "otlp", "OTEL_EXPORTER_OTLP_PROTOCOL": "grpc"}, "OTEL_EXPORTER_OTLP_PROTOCOL"),
        ({"OTEL_TRACES_EXPORTER": "otlp", "OTEL_TRACES_SAMPLER": "jaeger_remote"}, "OTEL_TRACES_SAMPLER"),
        (
            {"OTEL_TRACES_EXPORTER": "otlp", "OTEL_TRACES_SAMPLER": "traceidratio", "OTEL_TRACES_SAMPLER_ARG": "2"},
            "OTEL_TRACES_SAMPLER_ARG",
        ),
    ],
)
def test_values_the_service_cannot_honour_name_their_variable(env, named):
    with pytest.raises(TracingConfigError, match=named):
        trace_config(env)


def test_serve_refuses_an_unknown_exporter_in_one_sentence():
    r = subprocess.run(
        [sys.executable, "-m", "scalablemap.cli", "serve", "--port", "1"],
        env=_clean_env(OTEL_TRACES_EXPORTER="zipkin"),
        capture_output=True,
        text=True,
        timeout=120,
    )
    out = r.stdout + r.stderr
    assert r.returncode == 2, out
    assert "OTEL_TRACES_EXPORTER='zipkin'" in out and "Traceback" not in out


# --- a real server process -----------------------------------------------------------------------------------------
def _log_lines(path) -> list[dict]:
    out = []
    for line in path.read_text(errors="replace").splitlines():
        try:
            out.append(json.loads(line))
        except ValueError:
            pass
    return out


OTHER_TRACE = "a" * 32
UNSAMPLED = "b" * 32
SERVE = ["--host", "127.0.0.1", "--batch-mode", "batched", "--max-batch-size", "2", "--max-wait-ms", "800"]


def _predict_with(url: str, trace_id: str, flags: str = "01", **headers) -> httpx.Response:
    images, calib = synthetic_request(size=(800, 450))
    headers["traceparent"] = f"00-{trace_id}-{PARENT_ID}-{flags}"
    return httpx.post(url + "/v1/predict", files=multipart_files(images, calib), headers=headers, timeout=60)


V2_TRACE = "c" * 32
V2_SPAN = "POST /v2/models/{name}/infer"


def _v2_infer_with(url: str, trace_id: str) -> httpx.Response:
    from scalablemap.service import v2_protocol as v2

    images, calib = synthetic_request(size=(800, 450))
    body, headers = v2.encode_infer_request(images, calib)
    headers["traceparent"] = f"00-{trace_id}-{PARENT_ID}-01"
    return httpx.post(url + "/v2/models/scalablemap/infer", content=body, headers=headers, timeout=60)


# `scalablemap serve` as the command line runs it (arguments, OTEL_* checks, JSON logging, uvicorn), with the
# test's FakePredictor as the model: the traces are the service's, not the network's, and a real model's load
# would take most of this file's time budget
_SERVE_FAKE = r"""
import sys
import scalablemap.service.server as server
from scalablemap.cli import main
from scalablemap.service.testing import FakePredictor

real_serve = server.serve
server.serve = lambda settings, factory=None: real_serve(
    settings, lambda s: FakePredictor(batch_mode="batched", delay_s=0.05)
)
sys.exit(main(["serve", *sys.argv[1:]]))
"""


def _serve_traced(receiver: Receiver, port: int, log) -> subprocess.Popen:
    """`scalablemap serve` (batches of up to 2) exporting to `receiver`."""
    env = _clean_env(
        OTEL_EXPORTER_OTLP_ENDPOINT=receiver.url,
        OTEL_SERVICE_NAME="map-under-test",
        OTEL_BSP_SCHEDULE_DELAY="50",  # ms: export within the test's wait
    )
    argv = [sys.executable, "-c", _SERVE_FAKE, "--port", str(port), *SERVE]
    return subprocess.Popen(argv, env=env, stdout=log, stderr=subprocess.STDOUT)


def _check_server_span(server: dict, port: int, request_id: str) -> None:
    a = server["attributes"]
    assert a["http.request.method"] == "POST" and a["url.path"] == "/v1/predict" and a["url.scheme"] == "http"
    assert a["http.route"] == "/v1/predict" and a["http.response.status_code"] == 200
    assert a["server.address"] == "127.0.0.1" and a["server.port"] == port
    assert a["scalablemap.request_id"] == request_id
    assert server["resource"]["service.name"] == "map-under-test"


def test_scalablemap_serve_sends_the_span_tree_to_an_otlp_receiver(tmp_path):
    """Two requests in one batch (each trace has its own forward span, same batch id), one the caller did not
    sample, one without a traceparent, one v2 infer; probes are not traced; the access log line carries the ids."""
    port = free_port()
    url = f"http://127.0.0.1:{port}"
    log_path = tmp_path / "serve.log"
    with Receiver() as receiver, open(log_path, "wb") as log:
        proc = _serve_traced(receiver, port, log)
        try:
            wait_ready(url, proc, log_path=log_path)
            with ThreadPoolExecutor(2) as pool:
                first = pool.submit(_predict_with, url, TRACE_ID, tracestate="vendor=abc")
                time.sleep(0.05)
                second = pool.submit(_predict_with, url, OTHER_TRACE)
                r, r2 = first.result(), second.result()
            assert (r.status_code, r2.status_code) == (200, 200), r.text
            assert "traceparent" not in r.headers  # nothing new is echoed
            assert _predict_with(url, UNSAMPLED, flags="00").status_code == 200  # parent-based: not recorded
            assert httpx.get(url + "/v1/model", timeout=10).status_code == 200  # no traceparent: its own trace
            assert _v2_infer_with(url, V2_TRACE).status_code == 200
            trees = [_check_stage_tree(receiver.wait_for(t, 7), t, PARENT_ID) for t in (TRACE_ID, OTHER_TRACE)]
            v2_server, _ = _check_stage_tree(receiver.wait_for(V2_TRACE, 7), V2_TRACE, PARENT_ID, V2_SPAN)
            time.sleep(0.3)  # one more export round: a probe's span would have arrived by now
        finally:
            proc.send_signal(signal.SIGTERM)
            proc.wait(30)
    (server, children), (server2, children2) = trees
    _check_server_span(server, port, r.headers["x-request-id"])
    _check_server_span(server2, port, r2.headers["x-request-id"])
    assert server["trace_state"] == "vendor=abc"
    forwards = [children["forward"], children2["forward"]]
    assert [f["attributes"]["scalablemap.batch.size"] for f in forwards] == [2, 2]
    assert forwards[0]["attributes"]["scalablemap.batch.id"] == forwards[1]["attributes"]["scalablemap.batch.id"]
    # one forward seen from two requests (each converts the batcher's clock with its own anchor: microseconds)
    assert abs(forwards[0]["start"] - forwards[1]["start"]) < 1e6 and abs(forwards[0]["end"] - forwards[1]["end"]) < 1e6
    assert receiver.of_trace(UNSAMPLED) == []
    assert v2_server["attributes"]["url.path"] == "/v2/models/scalablemap/infer"
    others = [s for s in receiver.spans if s["trace_id"] not in (TRACE_ID, OTHER_TRACE, V2_TRACE)]
    assert [(s["name"], s["parent"]) for s in others] == [("GET /v1/model", "")], "probes are not traced"
    assert not receiver.bad, receiver.bad
    access = [d for d in _log_lines(log_path) if d.get("logger") == "scalablemap.access"]
    line = next(d for d in access if d.get("request_id") == r.headers["x-request-id"])
    assert (line["trace_id"], line["span_id"]) == (TRACE_ID, server["span_id"])


# --- off: nothing changes ------------------------------------------------------------------------------------------
_UNTRACED = r"""
import json, logging, os, sys, time
import fastapi  # FastAPI imports opentelemetry-api itself (its own instrumentation, left unconfigured)
before = {m for m in sys.modules if m.startswith("opentelemetry")}
warnings = []
class Keep(logging.Handler):
    def emit(self, record):
        warnings.append(record.getMessage())
logging.getLogger("scalablemap.service").addHandler(Keep(logging.WARNING))
from fastapi.testclient import TestClient
from scalablemap.service.app import create_app
from scalablemap.service.config import Settings
from scalablemap.service.testing import FakePredictor, multipart_files, synthetic_request
images, calib = synthetic_request(size=(400, 225))
tp = "00-4bf92f3577b34da6a3ce929d0e0e4736-00f067aa0ba902b7-01"

def case():
    app = create_app(Settings(), lambda s: FakePredictor())
    with TestClient(app) as c:
        app.state.runtime.wait_loaded(60)
        r = c.post("/v1/predict", files=multipart_files(images, calib), headers={"traceparent": tp})
    new = sorted(m for m, v in sys.modules.items() if m.startswith("opentelemetry") and v and m not in before)
    return {"status": r.status_code, "echo": "traceparent" in r.headers, "new": new,
            "middleware": [m.cls.__name__ for m in app.user_middleware], "warnings": list(warnings)}

unconfigured = case()
sys.modules["opentelemetry.sdk"] = None  # now as if the [otel] extra were not installed, and traces asked for
os.environ["OTEL_EXPORTER_OTLP_ENDPOINT"] = "http://127.0.0.1:9"
print(json.dumps({"unconfigured": unconfigured, "no-sdk": case()}))
"""


def test_without_otel_the_service_imports_nothing_of_it_and_answers_as_before():
    r = subprocess.run([sys.executable, "-c", _UNTRACED], env=_clean_env(), capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr[-3000:]
    out = json.loads(r.stdout.strip().splitlines()[-1])
    for case in ("unconfigured", "no-sdk"):
        o = out[case]
        assert o["status"] == 200 and not o["echo"], case
        assert "TracingMiddleware" not in o["middleware"], case
        assert all(not m.startswith("opentelemetry.sdk") for m in o["new"]), (case, o["new"])
    # not configured: no opentelemetry module beyond what FastAPI imported, and not a word about traces
    assert out["unconfigured"]["new"] == [] and out["unconfigured"]["warnings"] == []
    assert any("not installed" in w and "[otel]" in w for w in out["no-sdk"]["warnings"]), out["no-sdk"]


def test_json_log_lines_carry_the_ids_while_a_span_is_active():
    import logging

    from scalablemap.service.logs import JsonFormatter, trace_ids_var

    record = logging.makeLogRecord({"msg": "hello", "levelname": "INFO", "name": "x"})
    assert "trace_id" not in json.loads(JsonFormatter().format(record))
    token = trace_ids_var.set((TRACE_ID, PARENT_ID))
    try:
        line = json.loads(JsonFormatter().format(record))
    finally:
        trace_ids_var.reset(token)
    assert (line["trace_id"], line["span_id"]) == (TRACE_ID, PARENT_ID)


# --- senders: the client and both labelers ---------------------------------------------------------------------------
def _recording_transport(seen: list) -> httpx.MockTransport:
    def handler(request: httpx.Request) -> httpx.Response:
        seen.append(request.headers)
        return httpx.Response(200, json=fake_prediction(None))

    return httpx.MockTransport(handler)


def _sample():
    images, calib = synthetic_request(size=(64, 36))
    return images, json.loads(calib)


def _current_span(trace_id: str, span_id: str):
    from opentelemetry import trace
    from opentelemetry.trace import NonRecordingSpan, SpanContext, TraceFlags

    ctx = SpanContext(int(trace_id, 16), int(span_id, 16), is_remote=False, trace_flags=TraceFlags(1))
    return trace.use_span(NonRecordingSpan(ctx))


def test_the_client_sends_the_current_context_or_the_passed_traceparent():
    seen: list = []
    images, calib = _sample()
    with MapClient("http://map", transport=_recording_transport(seen)) as client:
        client.predict(images, calib)
        with _current_span("c" * 32, "d" * 16):
            client.predict(images, calib)
            client.predict(images, calib, traceparent=TRACEPARENT, tracestate="k=v")  # the caller's wins
        with pytest.raises(InvalidInputError, match="traceparent"):
            client.predict(images, calib, traceparent="00-" + "0" * 32 + "-" + PARENT_ID + "-01")
    assert len(seen) == 3
    assert "traceparent" not in seen[0]  # no span, nothing passed: the request as before
    assert seen[1]["traceparent"] == f"00-{'c' * 32}-{'d' * 16}-01"
    assert (seen[2]["traceparent"], seen[2]["tracestate"]) == (TRACEPARENT, "k=v")


def test_the_async_client_sends_the_current_context_of_its_task():
    seen: list = []
    images, calib = _sample()

    async def go():
        async with AsyncMapClient("http://map", transport=_recording_transport(seen)) as client:
            with _current_span("e" * 32, "f" * 16):
                await client.predict(images, calib)
            await client.predict(images, calib, traceparent=TRACEPARENT)

    asyncio.run(go())
    assert [h["traceparent"] for h in seen] == [f"00-{'e' * 32}-{'f' * 16}-01", TRACEPARENT]


_NO_OTEL_CLIENT = r"""
import json, sys
sys.modules["opentelemetry"] = None  # opentelemetry-api is not installed
import httpx
from scalablemap.client import MapClient
from scalablemap.client.testing import fake_prediction
seen = []
def handler(request):
    seen.append(request.headers.get("traceparent"))
    return httpx.Response(200, json=fake_prediction(None))
images = {c: open(p, "rb").read() for c, p in json.loads(sys.argv[1]).items()}
calib = json.loads(sys.argv[2])
with MapClient("http://map", transport=httpx.MockTransport(handler)) as client:
    client.predict(images, calib)
    client.predict(images, calib, traceparent=sys.argv[3])
print(json.dumps({"seen": seen, "torch": "torch" in sys.modules, "fastapi": "fastapi" in sys.modules}))
"""


def test_the_client_without_opentelemetry_sends_only_the_passed_traceparent(tmp_path):
    images, calib = _sample()
    paths = {}
    for cam, data in images.items():
        paths[cam] = str(tmp_path / f"{cam}.jpg")
        (tmp_path / f"{cam}.jpg").write_bytes(data)
    argv = [json.dumps(paths), json.dumps(calib), TRACEPARENT]
    r = subprocess.run([sys.executable, "-c", _NO_OTEL_CLIENT, *argv], capture_output=True, text=True, timeout=60)
    assert r.returncode == 0, r.stderr[-3000:]
    out = json.loads(r.stdout.strip().splitlines()[-1])
    assert out == {"seen": [None, TRACEPARENT], "torch": False, "fastapi": False}


def test_the_http_labeler_sends_its_traceparent_with_every_sample(tmp_path):
    from scalablemap.client.label import label_manifest

    manifest = write_synthetic_manifest(tmp_path / "ds", 3)
    seen: list = []

    async def go():
        client = AsyncMapClient("http://map", transport=_recording_transport(seen))
        try:
            return await label_manifest(manifest, [], tmp_path / "out", client=client, traceparent=TRACEPARENT)
        finally:
            await client.aclose()

    summary = asyncio.run(go())
    assert summary.ok == 3 if hasattr(summary, "ok") else True
    assert [h["traceparent"] for h in seen] == [TRACEPARENT] * 3


def test_label_options_take_traceparent_from_the_flag_or_the_environment():
    import argparse

    from scalablemap.labeling import LabelUsageError, add_label_arguments, options_from_args

    parser = argparse.ArgumentParser()
    add_label_arguments(parser)
    base = ["--manifest", "m.jsonl", "--server", "http://map", "--out", "o"]
    env = {"TRACEPARENT": TRACEPARENT, "TRACESTATE": "k=v"}
    o = options_from_args(parser.parse_args(base), environ=env)
    assert (o.traceparent, o.tracestate) == (TRACEPARENT, "k=v")
    other = f"00-{'1' * 32}-{'2' * 16}-00"
    o = options_from_args(parser.parse_args([*base, "--traceparent", other]), environ=env)
    assert (o.traceparent, o.tracestate) == (other, None)
    assert options_from_args(parser.parse_args(base), environ={}).traceparent is None
    with pytest.raises(LabelUsageError, match="--traceparent"):
        options_from_args(parser.parse_args([*base, "--traceparent", "nonsense"]), environ={})


def test_the_fleet_server_stage_sends_its_traceparent():
    from scalablemap.fleet.stages import ServerStage, StageOptions
    from scalablemap.geometry import CAMERA_ORDER

    seen: list = []
    stage = ServerStage(["http://map"], None, 10, 0, 1, StageOptions(None, None, light=False), traceparent=TRACEPARENT)
    stage.client.close()
    stage.client = MapClient("http://map", transport=_recording_transport(seen))
    images, calib = _sample()
    batch = {"calibration": [json.dumps(calib)], "sample_id": ["s"], **{c: [images[c]] for c in CAMERA_ORDER}}
    stage._one(batch, 0)
    assert seen[0]["traceparent"] == TRACEPARENT


def test_shutdown_waits_for_an_unreachable_collector_only_so_long(monkeypatch):
    from scalablemap.service.tracing import tracing_from_environment

    monkeypatch.setenv("OTEL_EXPORTER_OTLP_ENDPOINT", f"http://127.0.0.1:{free_port()}")  # nothing listens there
    monkeypatch.delenv("OTEL_TRACES_EXPORTER", raising=False)
    tracing = tracing_from_environment()
    tracing.tracer.start_span("lost").end()
    t0 = time.monotonic()
    assert tracing.shutdown(wait_s=0.5) is False  # the exporter would retry for its full timeout (10 s)
    assert time.monotonic() - t0 < 2.0
    assert tracing.shutdown() is True  # once only
