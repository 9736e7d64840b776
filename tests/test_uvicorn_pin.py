"""The uvicorn internals `service/http_protocol.py` relies on are those of the pinned uvicorn.

The protocol subclasses are written against one uvicorn release (`UVICORN_VERSION`): constraints.txt pins it,
the installed one is it, and every internal they name exists on the classes they subclass. What those internals
do is exercised on both parsers by tests/test_http_limits.py and tests/test_hostile_matrix.py; this file checks the
seams themselves: the head limits reach the protocol without attributes hung on uvicorn's Config, and h11's event
stream goes through the watched connection.
"""

from __future__ import annotations

import re
from importlib.metadata import version
from pathlib import Path

import pytest

pytest.importorskip("uvicorn")

from uvicorn.protocols.http import h11_impl

from scalablemap.service import http_protocol as hp
from scalablemap.service.config import Settings
from scalablemap.service.server import build_server
from scalablemap.service.testing import FakePredictor

ROOT = Path(__file__).resolve().parents[1]


def test_constraints_pin_the_uvicorn_the_subclasses_are_written_against():
    pins = re.findall(r"^uvicorn==(\S+)", (ROOT / "constraints.txt").read_text(), re.M)
    assert pins == [hp.UVICORN_VERSION]
    assert version("uvicorn") == hp.UVICORN_VERSION


@pytest.mark.parametrize("name", hp._H11_NEEDS)
def test_h11_protocol_has_each_internal_used(name):
    assert callable(getattr(h11_impl.H11Protocol, name, None))


@pytest.mark.parametrize("name", hp._HTTPTOOLS_NEEDS)
def test_httptools_protocol_has_each_internal_used(name):
    httptools_impl = pytest.importorskip("uvicorn.protocols.http.httptools_impl")
    assert callable(getattr(httptools_impl.HttpToolsProtocol, name, None))


@pytest.mark.parametrize("http", ["h11", "httptools"])
def test_limits_are_bound_to_the_protocol_class_not_to_uvicorns_config(http):
    if http == "httptools":
        pytest.importorskip("httptools")
    fake = FakePredictor()
    server = build_server(Settings(http=http, max_header_bytes=12345, max_headers=42, port=0), lambda s: fake)
    cls = server.config.http
    assert cls.max_header_bytes == 12345 and cls.max_headers == 42
    assert issubclass(cls, hp.H11LimitedProtocol if http == "h11" else hp.HttpToolsLimitedProtocol)
    assert not [a for a in vars(server.config) if a.startswith("scalablemap")]
    assert server.config.h11_max_incomplete_event_size == 12345  # uvicorn's public option bounds h11's buffer
    other = hp.protocol_class(http)
    assert other.max_header_bytes == hp.DEFAULT_MAX_HEADER_BYTES  # one server's limits are not another's


def test_h11_events_go_through_the_watched_connection():
    """uvicorn's H11Protocol builds `self.conn` (an h11.Connection) and its handle_events reads events from it;
    the subclass replaces it with a public-API subclass that sees where each head ends."""
    assert issubclass(hp._WatchedConnection, h11_impl.h11.Connection)
    seen = []

    class Probe:
        _protocol_error = None
        max_headers = 2

        def _head_done(self):
            seen.append("head")

        def _count_header(self, n):
            seen.append(n)
            if n > self.max_headers:
                raise hp._HeadLimitError(431, "too many")

        def _head_reset(self):
            seen.append("end")

    c = hp._WatchedConnection(Probe(), 16384)
    c.receive_data(b"GET / HTTP/1.1\r\nHost: a\r\n\r\n")
    assert type(c.next_event()).__name__ == "Request" and type(c.next_event()).__name__ == "EndOfMessage"
    assert seen == ["head", 1, "end"]
    probe = Probe()
    c = hp._WatchedConnection(probe, 16384)
    c.receive_data(b"GET / HTTP/1.1\r\nHost: a\r\nA: 1\r\nB: 2\r\n\r\n")
    with pytest.raises(h11_impl.h11.RemoteProtocolError):
        c.next_event()
    assert isinstance(probe._protocol_error, hp._HeadLimitError) and probe._protocol_error.status == 431
