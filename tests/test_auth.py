"""Auth (issue 15, item 7): with keys configured every route but /healthz and /readyz needs `Authorization: Bearer
<key>`; keys come from the environment or a file (never argv); the token is matched exactly; a repeated
Authorization field is refused; the OpenAPI document names the bearer scheme."""

from __future__ import annotations

import argparse
import socket

import httpx
import pytest
from pydantic import ValidationError

from scalablemap.service import cli
from scalablemap.service.app import create_app
from scalablemap.service.config import Settings, read_keys_file
from scalablemap.service.deps import check_authorization
from scalablemap.service.testing import FakePredictor, ServerThread, multipart_files, synthetic_request

KEYS = ["secret-key-1", "secret-key-2"]
GOOD = {"Authorization": "Bearer secret-key-2"}
PROTECTED_GET = ["/metrics", "/v1/model", "/", "/docs", "/redoc", "/openapi.json", "/docs/oauth2-redirect"]


@pytest.fixture(scope="module")
def server():
    with ServerThread(predictor_factory=lambda s: FakePredictor(), api_keys=KEYS) as st:
        yield st


@pytest.fixture(scope="module")
def client(server):
    with httpx.Client(base_url=server.url, timeout=20) as c:
        yield c


@pytest.fixture(scope="module")
def sample():
    return synthetic_request()


def unauthorized(r, path, status=401):
    assert r.status_code == status, (path, r.status_code, r.text)
    assert r.headers["content-type"] == "application/problem+json"
    doc = r.json()
    assert doc["status"] == status and doc["instance"] == path and doc["request_id"] == r.headers["x-request-id"]
    assert [e["field"] for e in doc["errors"]] == ["header.Authorization"]
    if status == 401:
        assert doc["type"].endswith("/unauthorized")
        assert r.headers["www-authenticate"] == 'Bearer realm="scalablemap"'
    return doc


def raw_request(url: str, head_lines: list[bytes]) -> tuple[int, bytes]:
    """One GET /v1/model over a raw socket with the given extra header lines; (status, body)."""
    host, port = url.removeprefix("http://").split(":")
    req = b"GET /v1/model HTTP/1.1\r\nHost: 127.0.0.1\r\nConnection: close\r\n" + b"".join(
        h + b"\r\n" for h in head_lines
    )
    with socket.create_connection((host, int(port)), timeout=10) as s:
        s.sendall(req + b"\r\n")
        data = b""
        for _ in range(1000):
            chunk = s.recv(65536)
            if not chunk:
                break
            data += chunk
    status = int(data.split(b" ", 2)[1])
    return status, data.partition(b"\r\n\r\n")[2]


def test_every_route_but_probes_is_protected(client, sample):
    for path in PROTECTED_GET:
        unauthorized(client.get(path), path)
        assert client.get(path, headers=GOOD).status_code == 200, path
    unauthorized(client.get("/no-such-route"), "/no-such-route")
    assert client.get("/no-such-route", headers=GOOD).status_code == 404
    assert client.head("/metrics").status_code == 401
    r = client.post("/v1/predict", files=multipart_files(*sample))
    doc = unauthorized(r, "/v1/predict")
    # the body shape the predict route's dependency gave before the middleware existed
    assert set(doc) == {"type", "title", "status", "detail", "instance", "request_id", "errors"}
    assert doc["detail"] == "a valid API key is required (Authorization: Bearer <key>)"
    assert client.post("/v1/predict", files=multipart_files(*sample), headers=GOOD).status_code == 200
    for path in ("/healthz", "/readyz"):
        assert client.get(path).status_code == 200, path
    metrics = client.get("/metrics", headers={"Authorization": "Bearer secret-key-1"}).text
    assert 'scalablemap_rejected_total{reason="unauthorized"}' in metrics
    assert 'scalablemap_rejected_total{reason="unauthorized"} 0.0' not in metrics


@pytest.mark.parametrize(
    "value",
    [
        b"Bearer secret-key-1\xc2\xa0",  # a non-breaking space after the key (UTF-8)
        b"Bearer secret-key-1\xa0",  # the same as latin-1
        b"Bearer \xc2\xa0secret-key-1",
        b"Bearer  secret-key-1",  # two spaces: the token starts with a space
        b"Bearer secret-key",  # a prefix
        b"Bearer secret-key-12",  # longer
        b"Bearer SECRET-KEY-1",  # keys are case-sensitive
        b"Bearersecret-key-1",
        b"Basic secret-key-1",
        b"secret-key-1",
        b"Bearer ",
        b"Bearer",
        b"",
    ],
)
def test_token_is_matched_exactly(server, value):
    status, body = raw_request(server.url, [b"Authorization: " + value])
    assert status == 401, (value, body)
    assert b'"unauthorized"' in body or b"/unauthorized" in body


def test_scheme_is_case_insensitive(server):
    assert raw_request(server.url, [b"Authorization: bearer secret-key-1"])[0] == 200
    assert raw_request(server.url, [b"Authorization: BEARER secret-key-2"])[0] == 200


@pytest.mark.parametrize(
    "values",
    [
        [b"Bearer secret-key-1", b"Bearer wrong-key-123"],  # valid then wrong: was let in
        [b"Bearer wrong-key-123", b"Bearer secret-key-1"],
        [b"Bearer secret-key-1", b"Bearer secret-key-1"],
        [b"Bearer secret-key-1", b""],
    ],
)
def test_repeated_authorization_is_refused(server, values):
    status, body = raw_request(server.url, [b"Authorization: " + v for v in values])
    assert status == 400, body
    assert b"duplicate-header" in body and b"header.Authorization" in body


def test_check_authorization_unit():
    hdr = [(b"host", b"x"), (b"authorization", b"Bearer secret-key-1")]
    assert check_authorization(hdr, KEYS) is None
    assert check_authorization([], []) is None  # no keys: no check at all
    assert check_authorization([(b"authorization", b"Bearer x"), (b"authorization", b"y")], []) is None
    assert check_authorization([], KEYS).status == 401
    assert check_authorization(hdr + hdr[1:], KEYS).status == 400


def test_openapi_documents_bearer_scheme(client):
    schema = client.get("/openapi.json", headers=GOOD).json()
    scheme = schema["components"]["securitySchemes"]["bearerAuth"]
    assert scheme["type"] == "http" and scheme["scheme"] == "bearer"
    for path, item in schema["paths"].items():
        for method, op in item.items():
            if path in ("/healthz", "/readyz"):
                assert "security" not in op, path
            else:
                assert op["security"] == [{"bearerAuth": []}], (path, method)
                assert "401" in op["responses"]
    assert "/v1/predict" in schema["paths"] and "/metrics" in schema["paths"]


def test_no_keys_leaves_schema_and_routes_open():
    app = create_app(Settings(), predictor_factory=lambda s: FakePredictor())
    schema = app.openapi()
    assert "securitySchemes" not in schema.get("components", {})
    assert not any("security" in op for item in schema["paths"].values() for op in item.values())
    with ServerThread(predictor_factory=lambda s: FakePredictor()) as st, httpx.Client(base_url=st.url) as c:
        for path in ("/metrics", "/v1/model", "/openapi.json", "/docs"):
            assert c.get(path).status_code == 200, path
        # even a repeated or odd Authorization is ignored when auth is off
        assert raw_request(st.url, [b"Authorization: a", b"Authorization: b"])[0] == 200


def test_keys_file(tmp_path, monkeypatch):
    f = tmp_path / "keys"
    f.write_bytes(b"# rotated 2026-01\r\n\r\nfile-key-0001\r\n  file-key-0002\t\n# old: nope\nfile-key-0001\n")
    assert read_keys_file(f) == ["file-key-0001", "file-key-0002"]
    s = Settings(api_keys_file=f, api_keys=["env-key-0001"])
    assert s.api_keys == ["env-key-0001", "file-key-0001", "file-key-0002"]
    monkeypatch.setenv("SCALABLEMAP_API_KEYS_FILE", str(f))
    assert Settings().api_keys == ["file-key-0001", "file-key-0002"]
    monkeypatch.delenv("SCALABLEMAP_API_KEYS_FILE")

    bad = tmp_path / "bad"
    bad.write_bytes(b"good-key-0001\n\ngood-key-0002\xc2\xa0\n")
    with pytest.raises(ValueError, match=r"bad line 3: .*non-ASCII"):
        read_keys_file(bad)
    bad.write_bytes(b"good-key-0001\nshort\n")
    with pytest.raises(ValueError, match=r"bad line 2: .*fewer than 8"):
        read_keys_file(bad)
    bad.write_bytes(b"good-key-0001\n\xff\xfe-not-utf8\n")
    with pytest.raises(ValueError, match=r"bad line 2: not valid UTF-8"):
        read_keys_file(bad)
    bad.write_bytes(b"# only comments\n\n")
    with pytest.raises(ValueError, match=r"bad: no key"):
        read_keys_file(bad)
    with pytest.raises(ValidationError, match="cannot read"):
        Settings(api_keys_file=tmp_path / "missing")


def test_env_keys_are_not_unicode_stripped(monkeypatch):
    monkeypatch.setenv("SCALABLEMAP_API_KEYS", "good-key-0001,good-key-0002\u00a0")
    with pytest.raises(ValidationError, match="key #2 contains"):
        Settings()
    monkeypatch.setenv("SCALABLEMAP_API_KEYS", " good-key-0001 , good-key-0002 ")
    assert Settings().api_keys == ["good-key-0001", "good-key-0002"]


def _parse(argv):
    p = argparse.ArgumentParser()
    cli.add_arguments(p)
    return p.parse_args(argv)


@pytest.mark.parametrize("argv", [["--api-key", "sekret-1234"], ["--api-keys=a,b"], ["--api-key"]])
def test_keys_on_argv_are_refused(argv, capsys):
    args = _parse(argv)
    assert "sekret" not in repr(vars(args))  # the value is not kept
    assert cli.main(args) == 2
    out = capsys.readouterr().err
    assert "not accepted" in out and "SCALABLEMAP_API_KEYS" in out and "--api-keys-file" in out


def test_keys_file_flag(tmp_path, capsys):
    missing = tmp_path / "nope.keys"
    assert cli.main(_parse(["--api-keys-file", str(missing)])) == 2
    out = capsys.readouterr().err
    assert str(missing) in out and "cannot read" in out
    f = tmp_path / "k"
    f.write_text("flag-key-0001\n")
    assert cli.settings_from_args(_parse(["--api-keys-file", str(f)])).api_keys == ["flag-key-0001"]
