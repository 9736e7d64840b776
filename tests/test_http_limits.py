"""Protocol limits of the HTTP layer (service/http_protocol.py), against a real `scalablemap serve` subprocess
for both parsers, over raw sockets to 127.0.0.1: oversized heads -> 414/431, framing errors -> 400, all
problem+json with Connection: close, and the server still answers a valid request afterwards."""

from __future__ import annotations

import importlib
import json
import socket
import time

import pytest

from scalablemap.service.testing import free_port, wait_ready

pytest.importorskip("torch")

from test_service_e2e import _start, _stop

PROBLEM = "application/problem+json"
TIMEOUT = 20.0  # every socket operation is bounded


def _exchange(port: int, payload: bytes) -> bytes:
    """Send `payload` (ignoring a reset while sending: the server may close early), read until the server closes
    or TIMEOUT passes; return what came back."""
    out = bytearray()
    with socket.create_connection(("127.0.0.1", port), timeout=TIMEOUT) as s:
        s.settimeout(TIMEOUT)
        try:
            s.sendall(payload)
        except (BrokenPipeError, ConnectionResetError):
            pass
        deadline = time.monotonic() + TIMEOUT
        while time.monotonic() < deadline:
            try:
                chunk = s.recv(65536)
            except ConnectionResetError:
                break
            if not chunk:
                break
            out += chunk
    return bytes(out)


def _parse(raw: bytes) -> tuple[int, dict, bytes]:
    head, sep, body = raw.partition(b"\r\n\r\n")
    assert sep, f"no complete HTTP answer: {raw[:300]!r}"
    lines = head.decode("latin-1").split("\r\n")
    status = int(lines[0].split()[1])
    headers = {}
    for line in lines[1:]:
        k, _, v = line.partition(":")
        headers[k.strip().lower()] = v.strip()
    return status, headers, body


def _assert_problem(raw: bytes, status: int, slug: str) -> dict:
    code, headers, body = _parse(raw)
    assert code == status, raw[:500]
    assert headers["content-type"] == PROBLEM
    assert headers["connection"].lower() == "close"
    assert int(headers["content-length"]) == len(body)
    doc = json.loads(body)
    assert doc["status"] == status
    assert doc["type"] == "https://scalablemap.dev/problems/" + slug
    assert doc["title"] and doc["detail"]
    assert isinstance(doc["errors"], list)
    return doc


def _get(path: str = "/healthz", extra: bytes = b"") -> bytes:
    return b"GET " + path.encode() + b" HTTP/1.1\r\nHost: 127.0.0.1\r\n" + extra + b"Connection: close\r\n\r\n"


def _assert_still_serving(port: int) -> None:
    code, _, _ = _parse(_exchange(port, _get()))
    assert code == 200


# The first bytes of a TLS 1.2 ClientHello (record header, handshake header, version, random...).
TLS_HELLO = bytes.fromhex("160301020001000" + "1fc0303") + bytes(range(32)) + b"\x00\x00\x02\x13\x01\x01\x00"


@pytest.fixture(scope="module", params=["httptools", "h11"])
def server(request):
    port = free_port()
    proc = _start(port, "--http", request.param)
    try:
        wait_ready(f"http://127.0.0.1:{port}", proc)
        yield port, request.param
    finally:
        _stop(proc)


def test_valid_request_ok(server):
    port, _ = server
    _assert_still_serving(port)
    # a head just under the limit (32 KiB default) is accepted
    code, _, _ = _parse(_exchange(port, _get(extra=b"X-Pad: " + b"a" * 30_000 + b"\r\n")))
    assert code == 200


def test_one_mib_header_431(server):
    port, _ = server
    doc = _assert_problem(
        _exchange(port, _get(extra=b"X-Big: " + b"a" * (1 << 20) + b"\r\n")), 431, "request-header-fields-too-large"
    )
    assert "32768" in doc["detail"]
    _assert_still_serving(port)


def test_ten_thousand_headers_431(server):
    port, _ = server
    many = b"".join(b"X-H%d: v\r\n" % i for i in range(10_000))
    _assert_problem(_exchange(port, _get(extra=many)), 431, "request-header-fields-too-large")
    _assert_still_serving(port)


def test_too_many_small_headers_431(server):
    port, _ = server
    # 101 tiny headers: under the byte limit, over the count limit (100)
    many = b"".join(b"X-%d: v\r\n" % i for i in range(101))
    doc = _assert_problem(_exchange(port, _get(extra=many)), 431, "request-header-fields-too-large")
    assert "100" in doc["detail"]
    _assert_still_serving(port)


def test_long_request_line_414(server):
    port, _ = server
    doc = _assert_problem(_exchange(port, _get("/healthz?q=" + "a" * (1 << 20))), 414, "uri-too-long")
    assert "request line" in doc["detail"]
    _assert_still_serving(port)


def test_chunked_garbage_400(server):
    port, _ = server
    req = (
        b"POST /v1/predict HTTP/1.1\r\nHost: 127.0.0.1\r\nContent-Type: multipart/form-data; boundary=x\r\n"
        b"Transfer-Encoding: chunked\r\n\r\nzz-not-a-chunk-size\r\n\r\n"
    )
    doc = _assert_problem(_exchange(port, req), 400, "bad-request")
    assert doc["detail"].startswith("malformed HTTP request")
    _assert_still_serving(port)


def test_unknown_transfer_coding_400(server):
    """h11 hints 501 for a transfer coding other than chunked; both parsers answer 400, never a 5xx."""
    port, _ = server
    req = (
        b"POST /v1/predict HTTP/1.1\r\nHost: 127.0.0.1\r\nContent-Type: multipart/form-data; boundary=x\r\n"
        b"Transfer-Encoding: gzip\r\nConnection: close\r\n\r\n\x1f\x8b\x08\x00garbage"
    )
    raw = _exchange(port, req)
    assert raw.startswith(b"HTTP/1.1 400"), raw[:300]
    _assert_problem(raw, 400, "bad-request")
    _assert_still_serving(port)


def test_bad_request_line_400(server):
    port, _ = server
    _assert_problem(_exchange(port, b"\x00\x01 garbage\r\n\r\n"), 400, "bad-request")
    _assert_still_serving(port)


def test_tls_hello_on_http_port(server):
    port, _ = server
    raw = _exchange(port, TLS_HELLO)  # bounded: the exchange returns within TIMEOUT
    doc = _assert_problem(raw, 400, "bad-request")  # a TLS client cannot read it, but it is logged and bounded
    assert doc["detail"].startswith("malformed HTTP request")
    _assert_still_serving(port)


def test_content_length_shorter_than_body(server):
    port, _ = server
    # The bytes after the declared body are parsed as a next request, which is garbage: a 400 problem, and the
    # connection closes (the parser may see the garbage before the first request's answer is written: the 400
    # can come first, and then it is the only answer).
    req = b"GET /healthz HTTP/1.1\r\nHost: 127.0.0.1\r\nContent-Length: 2\r\n\r\nabGARBAGE \x01\r\n\r\n"
    raw = _exchange(port, req)
    idx = raw.find(b"HTTP/1.1 400")
    assert idx >= 0, raw[:500]
    assert idx == 0 or raw.startswith(b"HTTP/1.1 200")
    _assert_problem(raw[idx:], 400, "bad-request")
    _assert_still_serving(port)


def test_missing_uvicorn_internal_fails_loudly(monkeypatch):
    from uvicorn.protocols.http import h11_impl

    import scalablemap.service.http_protocol as hp

    monkeypatch.delattr(h11_impl.H11Protocol, "handle_events")
    with pytest.raises(ImportError, match="uvicorn==0.56.0"):
        importlib.reload(hp)
    monkeypatch.undo()
    importlib.reload(hp)


def test_v2_routes_behind_the_same_limits(server):
    """The Open Inference Protocol's routes (service/routes/v2.py) sit behind the same HTTP layer: its refusals
    come before any route is known, so they stay problem+json there too; the application's own limits answer v2
    requests in the protocol's shape, {"error": ...}, with /v1's status and Connection: close."""
    port, _ = server
    big = _get("/v2/health/ready", extra=b"X-Big: " + b"a" * (1 << 20) + b"\r\n")
    _assert_problem(_exchange(port, big), 431, "request-header-fields-too-large")
    req = (
        b"POST /v2/models/scalablemap/infer HTTP/1.1\r\nHost: 127.0.0.1\r\nContent-Type: application/octet-stream\r\n"
        b"Inference-Header-Content-Length: 2\r\nContent-Length: %d\r\nConnection: close\r\n\r\n{}" % (200 << 20)
    )
    code, headers, body = _parse(_exchange(port, req))
    assert code == 413 and headers["content-type"] == "application/json", body[:300]
    assert headers["connection"].lower() == "close"
    assert "exceeds the limit" in json.loads(body)["error"]
    code, _, body = _parse(_exchange(port, _get("/v2/health/ready")))
    assert code == 200 and json.loads(body) == {"ready": True}
