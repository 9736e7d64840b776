"""uvicorn's HTTP/1.1 protocols with one request-head limit for both parsers and problem+json framing errors.

The request head (request line + header lines + the blank line) is fed to the parser at most
`max_header_bytes` at a time: a head that has not ended within that budget is answered before the parser
buffers more of it, `414 URI Too Long` when the request line itself has not ended, `431 Request Header Fields
Too Large` otherwise; a head of more than `max_headers` header lines is answered 431 too. Framing errors the
parser detects (bad request line, invalid header bytes, invalid chunked encoding, a TLS ClientHello on the
plain-HTTP port) are answered `400 Bad Request`. Every such answer is a problem+json body (the application's
shape, `scalablemap.formats.problem`) with `Connection: close`, and the connection is then closed: none of
these requests reaches the application. (Pipelined requests fed in the same read as an earlier request's body
are still bounded: by the header count, the head size at `on_header` / h11's incomplete-event limit.)

Why subclasses at all: uvicorn has no public hook before its parser sees the bytes, and its plain-text 400 is
written by the protocol itself; only `h11_max_incomplete_event_size` is a public option (set by server.py, it
bounds h11's buffer too). So the subclasses stay, kept to what the limits need, each internal named below with
why. Written against uvicorn==0.56.0 (`UVICORN_VERSION`, pinned in constraints.txt; tests/test_uvicorn_pin.py
checks the pin and these names); the uvicorn internals relied upon are checked at import (`_require`), so an
upgrade that removes one fails loudly here instead of silently dropping the limits. Each behaviour is covered by
tests/test_http_limits.py and tests/test_hostile_matrix.py on both parsers. The limits are bound to a subclass
by `protocol_class(http, max_header_bytes, max_headers)`, so nothing is hung on uvicorn's Config.
"""

from __future__ import annotations

import http
import logging

from uvicorn.protocols.http import h11_impl

from scalablemap.formats.problem import PROBLEM_MEDIA_TYPE, problem_bytes

try:
    import httptools
    from uvicorn.protocols.http import httptools_impl
except ImportError:  # h11 only
    httptools = None
    httptools_impl = None

log = logging.getLogger("scalablemap.service")

UVICORN_VERSION = "0.56.0"
"""The uvicorn release these subclasses are written against (constraints.txt pins it)."""
DEFAULT_MAX_HEADER_BYTES = 32 * 1024
DEFAULT_MAX_HEADERS = 100
LINGER_S = 2.0  # after a refusal: at most this long reading (and dropping) the rest of the request

_SLUGS = {
    400: "bad-request",
    414: "uri-too-long",
    431: "request-header-fields-too-large",
}
# h11 hints 501 for a transfer coding other than chunked (RFC 9112's suggestion); it is answered 400 like every
# other framing error, as httptools does, so a client's malformed request never shows in the 5xx series.

# uvicorn internals these subclasses use (checked at import: a missing one is an ImportError naming it), and why:
# - data_received: the one entry of the bytes; wrapped to feed the head within its budget.
# - handle_events / the parser's feed_data: what data_received does after feeding (called as uvicorn does).
# - send_400_response: uvicorn's plain-text answer to a framing error; replaced by the problem+json one.
# - _unset_keepalive_if_required: the keep-alive timer data_received cancels first (kept in step with it).
# - httptools' callbacks (on_message_begin, on_url, on_header, on_headers_complete, on_message_complete) and the
#   upgrade helpers: the head limits for heads pipelined after a body, and uvicorn's own upgrade handling.
# - the protocol's `conn` (an h11.Connection it builds) and `cycle.disconnected` (set when a refusal cuts a
#   request the application is running, so it sends nothing more on a connection being closed).
_H11_NEEDS = ("data_received", "handle_events", "send_400_response", "_unset_keepalive_if_required")
_HTTPTOOLS_NEEDS = (
    "data_received",
    "send_400_response",
    "_unset_keepalive_if_required",
    "_should_upgrade",
    "handle_websocket_upgrade",
    "_unsupported_upgrade_warning",
    "on_message_begin",
    "on_url",
    "on_header",
    "on_headers_complete",
    "on_message_complete",
)


def _require(cls: type, names: tuple[str, ...]) -> None:
    missing = [n for n in names if not callable(getattr(cls, n, None))]
    if missing:
        raise ImportError(
            f"service.http_protocol: {cls.__module__}.{cls.__qualname__} lacks {', '.join(missing)}; "
            "these protocol subclasses are written against uvicorn==0.56.0 (constraints.txt)"
        )


def _problem_response(status: int, detail: str) -> bytes:
    title = http.HTTPStatus(status).phrase
    body = problem_bytes(status, _SLUGS.get(status, "bad-request"), detail, title=title)
    head = (
        f"HTTP/1.1 {status} {title}\r\n"
        f"content-type: {PROBLEM_MEDIA_TYPE}\r\n"
        f"content-length: {len(body)}\r\n"
        "connection: close\r\n\r\n"
    )
    return head.encode("ascii") + body


class _HeadLimitError(Exception):
    def __init__(self, status: int, detail: str):
        super().__init__(detail)
        self.status = status
        self.detail = detail


class _HeadLimits:
    """Mixin: budgeted feeding of the request head, and the problem+json answer that closes the connection."""

    transport: object
    cycle: object

    max_header_bytes = DEFAULT_MAX_HEADER_BYTES  # bound per server by protocol_class()
    max_headers = DEFAULT_MAX_HEADERS

    def _limits_init(self) -> None:
        self._lingering = False
        self._head_reset()

    def _head_reset(self) -> None:
        self._awaiting_head = True
        self._head_bytes = 0
        self._head_started = False  # a byte other than leading CR/LF seen
        self._line_done = False  # the request line has ended

    def _head_done(self) -> None:
        self._awaiting_head = False

    def _count_header(self, n_headers: int) -> None:
        """Called as each header line completes, with the number of header lines so far."""
        if n_headers > self.max_headers:
            raise _HeadLimitError(431, f"more than {self.max_headers} header lines in the request head")

    def data_received(self, data: bytes) -> None:
        if self._lingering:  # answered and refused: what still arrives is read and dropped
            return
        while data:
            if self.transport.is_closing():
                return
            if not self._awaiting_head:
                self._feed(data)
                return
            budget = self.max_header_bytes - self._head_bytes
            if budget <= 0:
                self._reject_head_size()
                return
            piece, data = data[:budget], data[budget:]
            self._head_bytes += len(piece)
            if not self._line_done:
                scan = piece if self._head_started else piece.lstrip(b"\r\n")
                if scan:
                    self._head_started = True
                    self._line_done = b"\n" in scan
            self._feed(piece)
            if self._awaiting_head and self._head_bytes >= self.max_header_bytes and not self.transport.is_closing():
                self._reject_head_size()
                return

    def _reject_head_size(self) -> None:
        if not self._line_done:
            self._reject(414, f"the request line is longer than {self.max_header_bytes} bytes")
        else:
            self._reject(
                431, f"the request head (request line and headers) is longer than {self.max_header_bytes} bytes"
            )

    def _reject(self, status: int, detail: str) -> None:
        """Answer a request the HTTP layer refuses (problem+json, Connection: close) and close the connection."""
        if self._lingering or self.transport.is_closing():
            return
        log.warning("HTTP layer refused a request: %s %s", status, detail, extra={"status": status})
        cycle = self.cycle
        in_flight = cycle is not None and not getattr(cycle, "response_complete", True)
        started = in_flight and bool(getattr(cycle, "response_started", False))
        if in_flight:
            cycle.disconnected = True  # the application (if it runs) sends nothing more on this connection
        if started:  # an answer already under way cannot be replaced: just close
            self.transport.close()
            return
        self.transport.write(_problem_response(status, detail))
        # Lingering close (as nginx does): closing with unread request bytes in the socket sends a TCP reset,
        # which can destroy the answer before the client reads it. So: send FIN after the answer, drop what
        # still arrives, close when the client closes (eof_received) or after LINGER_S at the latest.
        self._lingering = True
        try:
            self.transport.write_eof()
        except (NotImplementedError, AttributeError, RuntimeError, OSError):  # e.g. TLS transports
            self.transport.close()
            return
        self.loop.call_later(LINGER_S, self.transport.close)

    def send_400_response(self, msg: str) -> None:  # uvicorn's plain-text answer, replaced
        self._reject(400, f"malformed HTTP request: {msg}")


class _WatchedConnection(h11_impl.h11.Connection):
    """h11's public Connection, telling its protocol where a request head ends (and counting its header lines)
    and keeping the parser's error, which uvicorn's handle_events reduces to a message string."""

    def __init__(self, protocol: H11LimitedProtocol, max_incomplete_event_size: int):
        super().__init__(h11_impl.h11.SERVER, max_incomplete_event_size=max_incomplete_event_size)
        self._protocol = protocol

    def next_event(self):
        p = self._protocol
        try:
            event = super().next_event()
        except h11_impl.h11.RemoteProtocolError as e:
            p._protocol_error = e
            raise
        if isinstance(event, h11_impl.h11.Request):
            p._head_done()
            try:
                p._count_header(len(event.headers))
            except _HeadLimitError as e:
                p._protocol_error = e
                raise h11_impl.h11.RemoteProtocolError(e.detail, error_status_hint=431) from None
        elif isinstance(event, h11_impl.h11.EndOfMessage):
            p._head_reset()
        return event


class H11LimitedProtocol(_HeadLimits, h11_impl.H11Protocol):
    def __init__(self, config, server_state, app_state, _loop=None) -> None:
        super().__init__(config, server_state, app_state, _loop)
        self._limits_init()
        self._protocol_error = None
        # uvicorn's handle_events reads `self.conn`; ours is the same h11 Connection with the same event-size bound
        size = config.h11_max_incomplete_event_size or h11_impl.DEFAULT_MAX_INCOMPLETE_EVENT_SIZE
        self.conn = _WatchedConnection(self, size)

    def _feed(self, data: bytes) -> None:  # what H11Protocol.data_received does
        self._unset_keepalive_if_required()
        self.conn.receive_data(data)
        self.handle_events()

    def send_400_response(self, msg: str) -> None:
        e, self._protocol_error = self._protocol_error, None
        if isinstance(e, _HeadLimitError):
            self._reject(e.status, e.detail)
        elif e is not None and getattr(e, "error_status_hint", 400) == 431:
            self._reject(431, f"the request head is longer than {self.max_header_bytes} bytes")
        elif e is not None:
            status = getattr(e, "error_status_hint", 400)
            self._reject(status if status in _SLUGS else 400, f"malformed HTTP request: {e}")
        else:
            self._reject(400, f"malformed HTTP request: {msg}")


_require(h11_impl.H11Protocol, _H11_NEEDS)


if httptools_impl is not None:
    _require(httptools_impl.HttpToolsProtocol, _HTTPTOOLS_NEEDS)

    class HttpToolsLimitedProtocol(_HeadLimits, httptools_impl.HttpToolsProtocol):
        def __init__(self, config, server_state, app_state, _loop=None) -> None:
            super().__init__(config, server_state, app_state, _loop)
            self._limits_init()
            self._url_bytes = 0
            self._header_bytes = 0

        def _feed(self, data: bytes) -> None:  # HttpToolsProtocol.data_received, with the error's reason kept
            self._unset_keepalive_if_required()
            try:
                self.parser.feed_data(data)
            except httptools.HttpParserUpgrade:
                if self._should_upgrade():
                    self.handle_websocket_upgrade()
                else:
                    self._unsupported_upgrade_warning()
            except httptools.HttpParserError as e:
                cause = e.__context__
                if isinstance(cause, _HeadLimitError):
                    self._reject(cause.status, cause.detail)
                else:
                    self._reject(400, f"malformed HTTP request: {e}")

        # Backstops for heads fed after an earlier request's body in the same read (pipelining).
        def on_message_begin(self) -> None:
            self._url_bytes = 0
            self._header_bytes = 0
            super().on_message_begin()

        def on_url(self, url: bytes) -> None:
            self._url_bytes += len(url)
            if self._url_bytes > self.max_header_bytes:
                raise _HeadLimitError(414, f"the request target is longer than {self.max_header_bytes} bytes")
            super().on_url(url)

        def on_header(self, name: bytes, value: bytes) -> None:
            self._header_bytes += len(name) + len(value) + 4
            if self._url_bytes + self._header_bytes > self.max_header_bytes:
                raise _HeadLimitError(
                    431, f"the request head (request line and headers) is longer than {self.max_header_bytes} bytes"
                )
            self._count_header(len(self.headers) + 1)
            super().on_header(name, value)

        def on_headers_complete(self) -> None:
            self._head_done()
            super().on_headers_complete()

        def on_message_complete(self) -> None:
            self._head_reset()
            super().on_message_complete()

else:  # pragma: no cover - httptools is a dependency
    HttpToolsLimitedProtocol = None


def protocol_class(
    http_setting: str, max_header_bytes: int = DEFAULT_MAX_HEADER_BYTES, max_headers: int = DEFAULT_MAX_HEADERS
) -> type:
    """The protocol class for the `http` setting (auto: httptools when installed, else h11), with these head
    limits bound to it (a subclass per server; uvicorn's Config is left as uvicorn defines it)."""
    if http_setting == "h11" or (http_setting == "auto" and HttpToolsLimitedProtocol is None):
        base = H11LimitedProtocol
    elif HttpToolsLimitedProtocol is None:
        raise ImportError("http=httptools: the httptools package is not installed (pip install httptools)")
    else:
        base = HttpToolsLimitedProtocol
    limits = {"max_header_bytes": int(max_header_bytes), "max_headers": int(max_headers)}
    return type(base.__name__, (base,), {**limits, "__module__": __name__})


__all__ = [
    "DEFAULT_MAX_HEADERS",
    "DEFAULT_MAX_HEADER_BYTES",
    "H11LimitedProtocol",
    "HttpToolsLimitedProtocol",
    "UVICORN_VERSION",
    "protocol_class",
]
