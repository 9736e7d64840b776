"""A matrix of hostile and malformed requests against a real `scalablemap serve` subprocess (embedded nano model,
CPU, default settings but a 2 s body stall timeout so that a body that never arrives costs 2 s, not 10), sent from
this process over real sockets to 127.0.0.1.

The acceptance rules, held for every case (none of them names an expected status per case):

- no 5xx other than 503/504, and no hang: every case is answered (or its connection closed) within 20 s;
- every 4xx (and 503/504) is problem+json: Content-Type application/problem+json, a JSON object with `status`
  equal to the HTTP status, `title`, `detail` and a `type` under https://scalablemap.dev/problems/;
- the refusals of the HTTP layer (no X-Request-Id: the application never saw them) are 400/414/431 problem
  documents with Connection: close; the framing errors docs/security.md names (a bad request line, bad chunked
  encoding, a TLS hello, bytes after a short Content-Length) get their 400; a connection closed or reset
  without an answer is accepted only for framing garbage and for clients that hang up themselves;
- a valid prediction (six JPEGs at the model's input size and their calibration) is answered 200 with a
  FeatureCollection after every case;
- the server's VmRSS (/proc/PID/status) after the matrix (and 2 s idle) is less than 100 MB above the reading
  after five warm-up predictions; /metrics counts no 5xx other than 503/504; the server is still running.

All failures are collected and reported together, case by case (family/name: what came back). The cases are
built from families: HTTP framing over raw sockets, clients that hang up, multipart bodies, images, calibration
JSON, query parameters, request headers, routes and the Open Inference Protocol's v2 routes (whose errors are
checked for that protocol's shape, JSON `{"error": "..."}`, instead of problem+json). Every coordinate the server answers is in the nuScenes ego
frame (x forward, y left, metres).
"""

from __future__ import annotations

import base64
import copy
import gzip
import io
import json
import os
import re
import socket
import struct
import sys
import threading
import time
import zlib
from collections import Counter
from dataclasses import dataclass

import httpx
import orjson
import pytest
from PIL import Image

from scalablemap.geometry import CAMERA_ORDER
from scalablemap.service import v2_protocol as v2
from scalablemap.service.testing import free_port, synthetic_request, wait_ready

pytest.importorskip("torch")

from test_service_e2e import _start, _stop

pytestmark = [
    pytest.mark.slow,
    pytest.mark.skipif(not sys.platform.startswith("linux"), reason="reads /proc/PID/status"),
]

MIN_CASES = 120
HANG_S = 20.0  # a case not answered (nor its connection closed) within this is a hang
IDLE_AFTER_ANSWER_S = 1.0  # a connection kept open this long after complete answers is done with
VALID_TIMEOUT_S = 60.0  # the valid prediction after each case (a loaded 2-core machine: ~0.3-1.5 s)
RSS_GROWTH_LIMIT = 100e6  # bytes (100 MB)
STALL_S = 2.0  # SCALABLEMAP_BODY_STALL_TIMEOUT_S: a body that never arrives gets its 408 after 2 s
PROBLEM = "application/problem+json"
PROBLEM_TYPE = "https://scalablemap.dev/problems/"
SIZE = (384, 216)  # (W, H): nano's input size, so the valid prediction is cheap
MiB = 1024 * 1024
BOUNDARY = b"hostile0matrix0boundary0123"
CTYPE = b"multipart/form-data; boundary=" + BOUNDARY
HOST = b"Host: 127.0.0.1"
CLOSE = b"Connection: close"
V2_INFER = b"/v2/models/scalablemap/infer"


# --- the cases --------------------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class Case:
    family: str
    name: str
    payload: bytes
    # read: send, read the answer(s); half_close: send, shut the write side, read; hang_up: send and close without
    # reading; reset: send and close with an RST (SO_LINGER 0)
    mode: str = "read"
    framing: bool = False  # framing garbage: a close or reset without an answer is acceptable
    documented_400: bool = False  # a framing error docs/security.md promises a problem+json 400 for
    head: bool = False  # a HEAD request: its answers carry no body
    v2: bool = False  # a route of the Open Inference Protocol: its errors are {"error": ...}, not problem+json

    @property
    def label(self) -> str:
        return f"{self.family}/{self.name}"


def _http(start: bytes, headers: list[bytes], body: bytes = b"") -> bytes:
    return start + b"\r\n" + b"".join(h + b"\r\n" for h in headers) + b"\r\n" + body


def _get(target: bytes = b"/healthz", *extra: bytes, method: bytes = b"GET") -> bytes:
    return _http(method + b" " + target + b" HTTP/1.1", [HOST, *extra, CLOSE])


def _post(
    body: bytes, *extra: bytes, ctype: bytes | None = CTYPE, target: bytes = b"/v1/predict", length: bool = True
) -> bytes:
    headers = [HOST]
    if ctype is not None:
        headers.append(b"Content-Type: " + ctype)
    if length:
        headers.append(b"Content-Length: %d" % len(body))
    return _http(b"POST " + target + b" HTTP/1.1", [*headers, *extra, CLOSE], body)


def _chunked(body: bytes, size: int = 8192, ext: bytes = b"", trailer: bytes = b"") -> bytes:
    out = bytearray()
    for i in range(0, len(body), size):
        piece = body[i : i + size]
        out += b"%x" % len(piece) + ext + b"\r\n" + piece + b"\r\n"
    return bytes(out) + b"0\r\n" + trailer + b"\r\n"


def _part(name: bytes | None, data: bytes, extra: bytes = b"", disposition: bytes | None = None) -> bytes:
    """One part: its header lines, the blank line, its data (`disposition` b"" sends no Content-Disposition)."""
    if disposition is None:
        disposition = b'form-data; name="' + (name or b"") + b'"; filename="' + (name or b"x") + b'"'
    head = b"Content-Disposition: " + disposition + b"\r\n" if disposition else b""
    return head + extra + b"\r\n" + data


def _multipart(parts: list[bytes], boundary: bytes = BOUNDARY, nl: bytes = b"\r\n") -> bytes:
    body = b"".join(b"--" + boundary + nl + p.replace(b"\r\n", nl) + nl for p in parts)
    return body + b"--" + boundary + b"--" + nl


def _png_chunk(kind: bytes, data: bytes) -> bytes:
    return struct.pack(">I", len(data)) + kind + data + struct.pack(">I", zlib.crc32(kind + data))


def _png_header(w: int, h: int, idat: bytes, before_idat: bytes = b"") -> bytes:
    ihdr = struct.pack(">IIBBBBB", w, h, 8, 2, 0, 0, 0)  # 8-bit RGB
    return (
        b"\x89PNG\r\n\x1a\n"
        + _png_chunk(b"IHDR", ihdr)
        + before_idat
        + _png_chunk(b"IDAT", idat)
        + _png_chunk(b"IEND", b"")
    )


def _encode(im: Image.Image, fmt: str, **kw) -> bytes:
    buf = io.BytesIO()
    im.save(buf, format=fmt, **kw)
    return buf.getvalue()


def _jpeg_declaring(jpeg: bytes, w: int, h: int) -> bytes:
    """`jpeg` with its baseline frame header (SOF0) claiming w x h."""
    i = jpeg.index(b"\xff\xc0")
    return jpeg[: i + 5] + struct.pack(">HH", h, w) + jpeg[i + 9 :]


class Matrix:
    """The valid request and every hostile case, built once."""

    def __init__(self):
        self.images, self.calib = synthetic_request(size=SIZE, sample_id="hostile-matrix")
        self.cal = orjson.loads(self.calib)
        self.cases: list[Case] = []
        self.valid_body = self.body()
        self.valid = _post(self.valid_body)
        self._framing()
        self._hang_ups()
        self._multipart()
        self._images()
        self._calibration()
        self._query()
        self._headers()
        self._routes()
        self._v2()

    # helpers
    def add(self, family: str, name: str, payload: bytes, **kw) -> None:
        self.cases.append(Case(family, name, payload, **kw))

    def cam_parts(self, images: dict[str, bytes] | None = None) -> list[bytes]:
        images = self.images if images is None else images
        return [_part(cam.encode(), images[cam], b"Content-Type: image/jpeg\r\n") for cam in CAMERA_ORDER]

    def calib_part(self, calib: bytes | None = None) -> bytes:
        return _part(b"calibration", self.calib if calib is None else calib, b"Content-Type: application/json\r\n")

    def body(self, images: dict[str, bytes] | None = None, calib: bytes | None = None, extra=()) -> bytes:
        return _multipart([*self.cam_parts(images), self.calib_part(calib), *extra])

    def all_images(self, data: bytes) -> bytes:
        return self.body(dict.fromkeys(CAMERA_ORDER, data))

    def one_image(self, data: bytes, cam: str = "CAM_FRONT") -> bytes:
        return self.body({**self.images, cam: data})

    def calib_with(self, mutate) -> bytes:
        obj = copy.deepcopy(self.cal)
        mutate(obj)
        return json.dumps(obj).encode()  # the stdlib writes NaN and Infinity literals (not JSON)

    def calib_for(self, size: tuple[int, int]) -> bytes:
        """The valid calibration with the intrinsics scaled to images of `size` (W, H)."""
        sx, sy = size[0] / SIZE[0], size[1] / SIZE[1]

        def mutate(obj):
            for cam in obj["cameras"].values():
                k = cam["intrinsics"]
                k[0] = [v * sx for v in k[0]]
                k[1] = [v * sy for v in k[1]]

        return self.calib_with(mutate)

    def calib_set(self, path: tuple, value) -> bytes:
        """The valid calibration with the entry at `path` (keys and indices) set to `value`."""

        def mutate(obj):
            for key in path[:-1]:
                obj = obj[key]
            obj[path[-1]] = value

        return self.calib_with(mutate)

    # families
    def _framing(self) -> None:
        f = "framing"
        valid = self.valid_body
        add = self.add
        te = b"Transfer-Encoding: chunked"
        add(f, "garbage request line", b"GARBAGE\r\n\r\n", framing=True, documented_400=True)
        add(f, "control bytes request line", b"\x00\x01 garbage\r\n\r\n", framing=True, documented_400=True)
        add(f, "4 KiB of NUL bytes", b"\x00" * 4096, framing=True)
        add(f, "HTTP/0.9 request", b"GET /healthz\r\n\r\n", framing=True)
        add(f, "unknown method", _get(method=b"BREW"), framing=True)
        add(f, "CR-only line endings", _get().replace(b"\r\n", b"\r"), mode="half_close", framing=True)
        add(f, "1 MiB request line", _get(b"/healthz?q=" + b"a" * MiB), framing=True)
        add(f, "40 KiB header", _get(b"/healthz", b"X-Big: " + b"a" * 40_000), framing=True)
        add(f, "101 headers", _get(b"/healthz", *(b"X-%d: v" % i for i in range(101))), framing=True)
        add(f, "10,000 headers", _get(b"/healthz", *(b"X-H%d: v" % i for i in range(10_000))), framing=True)
        add(f, "obs-fold continuation line", _get(b"/healthz", b"X-A: one", b"  folded"), framing=True)
        add(f, "NUL in a header value", _get(b"/healthz", b"X-A: a\x00b"), framing=True)
        short = b"GET /healthz HTTP/1.1\r\nHost: 127.0.0.1\r\nContent-Length: 2\r\n\r\nabGARBAGE \x01\r\n\r\n"
        add(f, "Content-Length shorter than the body", short, framing=True, documented_400=True)
        cl_long = _http(
            b"POST /v1/predict HTTP/1.1",
            [HOST, b"Content-Type: " + CTYPE, b"Content-Length: %d" % (len(valid) + 1000), CLOSE],
            valid,
        )
        add(f, "Content-Length longer than the body", cl_long)  # the body stalls: 408 after STALL_S
        add(f, "Content-Length longer than the body, half-closed", cl_long, mode="half_close")
        for bad in (b"-1", b"99999999999999999999999"):
            add(f, f"Content-Length {bad.decode()}", _post(b"", b"Content-Length: " + bad, length=False), framing=True)
        n = b"%d" % len(valid)
        two = _post(valid, b"Content-Length: 10", b"Content-Length: " + n, length=False)
        add(f, "two different Content-Length fields", two, framing=True)
        declared = _http(
            b"POST /v1/predict HTTP/1.1",
            [HOST, b"Content-Type: " + CTYPE, b"Content-Length: %d" % (200 * MiB), CLOSE],
            valid[:1000],
        )
        add(f, "declared 200 MiB body", declared)
        for name, body in (
            ("chunk size not hex", b"zz-not-a-chunk-size\r\n\r\n"),
            ("chunk size overflows", b"ffffffffffffffffffff\r\nabc\r\n0\r\n\r\n"),
            ("chunk data without its CRLF", b"3\r\nabcdef\r\n0\r\n\r\n"),
        ):
            add(f, name, _post(body, te, length=False), framing=True, documented_400=True)
        add(f, "valid chunked body", _post(_chunked(valid, 4096, b";ext=1"), te, length=False))
        add(f, "chunked and Content-Length", _post(_chunked(valid), te), framing=True)
        gz = _post(gzip.compress(valid), b"Transfer-Encoding: gzip", length=False)
        add(f, "Transfer-Encoding gzip", gz, framing=True)
        spaced = _post(_chunked(valid), b"Transfer-Encoding : chunked", length=False)
        add(f, "space before the colon of Transfer-Encoding", spaced, framing=True)
        tls = bytes.fromhex("1603010200010001fc0303") + bytes(range(32)) + b"\x00\x00\x02\x13\x01\x01\x00"
        add(f, "TLS ClientHello", tls, framing=True, documented_400=True)
        garbage = _http(b"GET /healthz HTTP/1.1", [HOST]) + b"\x16\x03garbage\r\n\r\n"
        add(f, "pipelined garbage after a request", garbage, framing=True)
        pipelined = b"".join(_http(b"GET /healthz HTTP/1.1", [HOST]) for _ in range(9)) + _get()
        add(f, "ten pipelined requests", pipelined)
        h2c = _post(valid, b"Connection: Upgrade, HTTP2-Settings", b"Upgrade: h2c", b"HTTP2-Settings: AAMAAABkAAQAAP__")
        add(f, "Upgrade: h2c on a prediction", h2c, framing=True)
        add(f, "Expect: 100-continue", _post(valid, b"Expect: 100-continue"))

    def _hang_ups(self) -> None:
        f = "hang-up"
        valid = self.valid
        head_end = valid.index(b"\r\n\r\n") + 4
        chunked = _post(_chunked(self.valid_body), b"Transfer-Encoding: chunked", length=False)
        add = self.add
        add(f, "connect and close", b"", mode="hang_up")
        add(f, "after the head", valid[:head_end], mode="hang_up")
        add(f, "mid part header", valid[: valid.index(b"Content-Disposition", head_end) + 10], mode="hang_up")
        add(f, "reset mid-body", valid[: len(valid) // 2], mode="reset")
        add(f, "after the whole request", valid, mode="hang_up")
        add(f, "mid-chunk", chunked[: len(chunked) // 2], mode="hang_up")
        add(f, "half-close mid-head", valid[: head_end // 2], mode="half_close")
        add(f, "half-close after the whole request", valid, mode="half_close")

    def _multipart(self) -> None:
        f = "multipart"
        add = self.add
        valid = self.valid_body
        cams, calp = self.cam_parts(), self.calib_part()
        extras = [_part(b"extra%d" % i, b"") for i in range(200)]
        long_b = b"b" * 300
        bodies = {
            "wrong boundary": _post(valid, ctype=b"multipart/form-data; boundary=not-the-boundary"),
            "no boundary parameter": _post(valid, ctype=b"multipart/form-data"),
            "300-byte boundary": _post(
                _multipart([*cams, calp], long_b), ctype=b"multipart/form-data; boundary=" + long_b
            ),
            "no Content-Type": _post(valid, ctype=None),
            "Content-Type application/json": _post(b'{"cameras": {}}', ctype=b"application/json"),
            "empty body": _post(b""),
            "zero parts": _post(b"--" + BOUNDARY + b"--\r\n"),
            "no closing boundary": _post(valid[: valid.rindex(b"--" + BOUNDARY)]),
            "LF-only line endings": _post(_multipart([*cams, calp], nl=b"\n")),
            "garbage body": _post(os.urandom(4096)),
            "20 parts": _post(self.body(extra=extras[:13])),
            "200 parts": _post(_multipart(extras)),
            "duplicate camera part": _post(_multipart([*cams, cams[0], calp])),
            "missing camera": _post(_multipart([*cams[1:], calp])),
            "missing calibration": _post(_multipart(cams)),
            "part without a name": _post(_multipart([*cams, calp, _part(None, b"x", disposition=b"form-data")])),
            "part names with quotes, NUL and UTF-8": _post(
                _multipart([*cams, calp, _part(b'\\"x\x00\xc3\xa9\xff', b"x")])
            ),
            "1 MiB part header": _post(
                _multipart([*cams, calp, _part(b"big", b"x", b"X-Big: " + b"a" * MiB + b"\r\n")])
            ),
            "5,000 header lines in one part": _post(
                _multipart([*cams, calp, _part(b"many", b"x", b"".join(b"X-%d: v\r\n" % i for i in range(5000)))])
            ),
            "base64 transfer-encoded parts": _post(
                _multipart(
                    [
                        _part(
                            cam.encode(), base64.b64encode(self.images[cam]), b"Content-Transfer-Encoding: base64\r\n"
                        )
                        for cam in CAMERA_ORDER
                    ]
                    + [calp]
                )
            ),
            "gzip Content-Encoding": _post(gzip.compress(valid), b"Content-Encoding: gzip"),
            "17 MiB image part": _post(self.one_image(b"\xff\xd8\xff" + os.urandom(17 * MiB))),
        }
        for name, payload in bodies.items():
            add(f, name, payload)

    def _images(self) -> None:
        f = "image"
        jpeg = self.images["CAM_FRONT"]
        rgb = Image.new("RGB", SIZE, (90, 90, 95))
        png = _encode(rgb, "PNG")
        raw = zlib.compress(b"\x00" * (SIZE[0] * 3 + 1) * SIZE[1])
        ztxt = _png_chunk(b"zTXt", b"bomb\x00\x00" + zlib.compress(b"A" * (32 * MiB), 9))
        bomb = zlib.compressobj(9)
        idat = bomb.compress(b"\x00" * (64 * MiB)) + bomb.flush()
        prog = _encode(Image.new("RGB", (3200, 1800), (90, 90, 95)), "JPEG", progressive=True)
        cap = (4000, 3000)  # a PNG over the full-size decode cap (nano: 5,308,416 px), calibrated for its size
        images = {
            "not an image": self.one_image(b"not an image at all"),
            "empty image parts": self.all_images(b""),
            "truncated JPEG": self.all_images(jpeg[: len(jpeg) // 2]),
            "truncated PNG": self.all_images(png[: len(png) // 2]),
            "JPEG with random scan data": self.all_images(jpeg[:700] + os.urandom(len(jpeg) - 702) + b"\xff\xd9"),
            "1x1 PNG": self.all_images(_encode(Image.new("RGB", (1, 1)), "PNG")),
            "PNG declaring 100000x100000": self.all_images(_png_header(100_000, 100_000, b"x")),
            "PNG declaring 8193x16": self.all_images(_png_header(8193, 16, b"x")),
            "PNG declaring 4000x3000 (decode cap)": self.body(
                dict.fromkeys(CAMERA_ORDER, _png_header(*cap, b"x")), self.calib_for(cap)
            ),
            "JPEG declaring 65535x65535": self.all_images(_jpeg_declaring(jpeg, 65535, 65535)),
            "progressive JPEG over the decode cap": self.one_image(prog),
            "PNG with a 32 MiB zTXt bomb": self.all_images(_png_header(*SIZE, raw, ztxt)),
            "PNG with a 64 MiB IDAT stream": self.all_images(_png_header(*SIZE, idat)),
            "GIF": self.all_images(_encode(rgb, "GIF")),
            "16-bit greyscale PNG": self.all_images(_encode(Image.new("I;16", SIZE, 30000), "PNG")),
        }
        for name, body in images.items():
            self.add(f, name, _post(body))

    def _calibration(self) -> None:
        f = "calibration"
        cal, put = self.calib_with, self.calib_set
        front, back = ("cameras", "CAM_FRONT"), ("cameras", "CAM_BACK")
        cases = {
            "not JSON": b"not json at all",
            "empty": b"",
            "invalid UTF-8": b'{"cameras": "\xff\xfe"}',
            "array nested 120,000 deep": b"[" * 120_000 + b"]" * 120_000,
            "object nested 40,000 deep": b'{"a":' * 40_000 + b"1" + b"}" * 40_000,
            "20,000 unknown keys": cal(lambda o: o.update({f"k{i:05d}": 0 for i in range(20_000)})),
            "over 256 KiB": b" " * (300 * 1024) + self.calib,
            "NaN intrinsics": put((*front, "intrinsics", 0, 0), float("nan")),
            "Infinity translation": put((*front, "sensor2ego", "translation", 0), float("inf")),
            "1e400 focal length": re.sub(rb"\[\[[-+0-9.eE]+", b"[[1e400", self.calib, count=1),
            "1e300 translation": put((*front, "sensor2ego", "translation", 0), 1e300),
            "focal 1e-4": put((*back, "intrinsics", 0, 0), 1e-4),
            "principal point 1e6 px off": put((*back, "intrinsics", 0, 2), 1e6),
            "last row [0, 0, 2]": put((*back, "intrinsics", 2), [0, 0, 2]),
            "non-unit quaternion": put((*front, "sensor2ego", "rotation"), [2.0, 0.0, 0.0, 0.0]),
            "missing camera": cal(lambda o: o["cameras"].pop("CAM_BACK_LEFT")),
            "strings instead of numbers": put((*front, "sensor2ego", "rotation"), ["one", "0", "0", "0"]),
            "lone surrogate in a key": self.calib[:-1] + b',"\\ud800":1}',
            "lone surrogates in sample_id": self.calib.replace(b'"hostile-matrix"', b'"\\udfff\\ud800"'),
            "sample_id of 100,000 characters": put(("sample_id",), "s" * 100_000),
            "ego_pose 1e8 m away": put(("ego_pose",), {"translation": [1e8, 0, 0], "rotation": [1, 0, 0, 0]}),
        }
        for name, calib in cases.items():
            self.add(f, name, _post(self.body(calib=calib)))

    def _query(self) -> None:
        f = "query"
        valid = self.valid_body
        for q in (
            b"score_threshold=lots",
            b"score_threshold=nan",
            b"max_elements=-3",
            b"max_elements=99999999999999999999999",
            b"timing=maybe",
            b"crs=wgs84",
            b"crs=wgs84&location=atlantis",
            b"location=boston-seaport",
            b"crs=wgs84&origin_lat=91&origin_lon=0",
            b"crs=wgs84&location=boston-seaport",  # the calibration has no ego_pose
            b"%zz=%&score_threshold=%ff%fe",
        ):
            self.add(f, q.decode("latin-1"), _post(valid, target=b"/v1/predict?" + q))
        posed = self.calib_set(("ego_pose",), {"translation": [1e3, 2e3, 0], "rotation": [1, 0, 0, 0]})
        wgs84 = _post(self.body(calib=posed), target=b"/v1/predict?crs=wgs84&location=boston-seaport")
        self.add(f, "crs=wgs84 with an ego pose", wgs84)

    def _headers(self) -> None:
        f = "header"
        valid = self.valid_body
        add = self.add
        auth = (b"Authorization: Bearer aaaaaaaaaa", b"Authorization: Bearer bbbbbbbbbb")
        add(f, "two Authorization fields", _post(valid, *auth))
        for accept in (b"text/html", b"*/*;q=0", b", ".join(b"x/y%d;q=0.%d" % (i, i % 10) for i in range(1000))):
            add(f, "Accept: " + accept[:20].decode(), _post(valid, b"Accept: " + accept))
        add(f, "Accept: image/png", _post(valid, b"Accept: image/png"))
        for t in (b"NaN", b"0", b"600001", b"1", b"9" * 10_000, b"\xb9\xb2"):
            add(f, "X-Request-Timeout-Ms: " + t[:20].decode("latin-1"), _post(valid, b"X-Request-Timeout-Ms: " + t))
        two = _post(valid, b"X-Request-Timeout-Ms: 1000", b"X-Request-Timeout-Ms: abc")
        add(f, "two X-Request-Timeout-Ms fields", two)

    def _routes(self) -> None:
        f = "route"
        add = self.add
        valid = self.valid_body
        add(f, "unknown path", _get(b"/v1/nothing-here"))
        for method in (b"GET", b"OPTIONS"):
            add(f, method.decode() + " /v1/predict", _get(b"/v1/predict", method=method))
        add(f, "HEAD /v1/predict", _get(b"/v1/predict", method=b"HEAD"), head=True)
        add(f, "TRACE /", _get(b"/", b"Max-Forwards: 0", method=b"TRACE"))
        add(f, "OPTIONS *", _get(b"*", method=b"OPTIONS"), framing=True)
        add(f, "POST /healthz with a body", _post(valid, target=b"/healthz"))
        for target in (
            b"/../../../../etc/passwd",
            b"/%2e%2e/%2e%2e/etc/passwd",
            b"/v1/predict%00",
            b"/caf\xc3\xa9",
        ):
            add(f, "GET " + target.decode("latin-1"), _get(target), framing=b"\xc3" in target)
        add(f, "POST /v1/predict/", _post(valid, target=b"/v1/predict/"))
        add(f, "POST /V1/PREDICT", _post(valid, target=b"/V1/PREDICT"))
        add(f, "30 KB path", _get(b"/" + b"p/" * 15_000))

    def _v2(self) -> None:
        """The Open Inference Protocol's routes (service/routes/v2.py): framing, tensors, images, routes."""
        body, headers = v2.encode_infer_request(self.images, self.calib)
        self.v2_body, self.v2_length = body, headers[v2.HEADER_LENGTH].encode()
        for cases in (self._v2_framing(), self._v2_tensors(), self._v2_contents(), self._v2_routes()):
            for name, payload in cases.items():
                self.add("v2", name, payload, v2=True)

    def v2_post(self, body: bytes, header_length: bytes, *extra: bytes, target: bytes = V2_INFER, **kw) -> bytes:
        """A binary infer request: `header_length` for Inference-Header-Content-Length."""
        more = [b"Inference-Header-Content-Length: " + header_length]
        return _post(body, *more, *extra, ctype=b"application/octet-stream", target=target, **kw)

    def v2_json(self, mutate) -> bytes:
        """A JSON infer request (base64 images) with one change."""
        doc = orjson.loads(v2.encode_infer_request(self.images, self.calib, binary=False)[0])
        mutate(doc)
        return _post(orjson.dumps(doc), ctype=b"application/json", target=V2_INFER)

    def v2_sample(self, images: dict[str, bytes] | None = None, calib: bytes | None = None) -> bytes:
        b, h = v2.encode_infer_request(images or self.images, calib or self.calib)
        return self.v2_post(b, h[v2.HEADER_LENGTH].encode())

    def _v2_framing(self) -> dict[str, bytes]:
        body, length, post = self.v2_body, self.v2_length, self.v2_post
        n = int(length)
        octet = b"Content-Type: application/octet-stream"
        return {
            "valid binary request": post(body, length),
            "valid chunked binary request": post(_chunked(body), length, b"Transfer-Encoding: chunked", length=False),
            "not JSON": _post(b"{not json", ctype=b"application/json", target=V2_INFER),
            "a JSON array": _post(b"[1, 2, 3]", ctype=b"application/json", target=V2_INFER),
            "empty body": _post(b"", ctype=b"application/json", target=V2_INFER),
            "header length not a number": post(body, b"lots"),
            "header length past the body": post(body, b"%d" % (len(body) + 10)),
            "header length 0": post(body, b"0"),
            "header length inside the JSON": post(body, b"%d" % (n - 7)),
            "binary data cut short": post(body[:-100], length),
            "binary data with trailing bytes": post(body + b"x" * 100, length),
            "element length prefix of 4 GiB": post(body[:n] + b"\xff\xff\xff\xff" + body[n + 4 :], length),
            "declared 200 MiB body": _http(
                b"POST " + V2_INFER + b" HTTP/1.1",
                [HOST, octet, b"Content-Length: %d" % (200 * MiB), CLOSE],
                body[:1000],
            ),
            "Content-Length longer than the body": _http(  # the body stalls: 408 after STALL_S
                b"POST " + V2_INFER + b" HTTP/1.1",
                [
                    HOST,
                    octet,
                    b"Inference-Header-Content-Length: " + length,
                    b"Content-Length: %d" % (len(body) + 1000),
                    CLOSE,
                ],
                body,
            ),
        }

    def _v2_tensors(self) -> dict[str, bytes]:
        js = self.v2_json

        def put(k: int, key: str, value):
            return lambda d: d["inputs"][k].__setitem__(key, value)

        def params(value):
            return lambda d: d.__setitem__("parameters", value)

        lidar = {"name": "LIDAR_TOP", "datatype": "BYTES", "shape": [1]}
        return {
            "datatype UINT8": js(put(0, "datatype", "UINT8")),
            "shape [1, 3, 900, 1600]": js(put(1, "shape", [1, 3, 900, 1600])),
            "missing CAM_BACK": js(lambda d: d["inputs"].pop(3)),
            "unknown input": js(lambda d: d["inputs"].append(lidar)),
            "bad base64": js(put(2, "data", ["@@@ not base64 @@@"])),
            "data of 10,000 strings": js(put(2, "data", ["QUFB"] * 10_000)),
            "parameters not an object": js(params([1])),
            "score_threshold 5": js(params({"score_threshold": 5})),
            "crs wgs84 without a pose": js(params({"crs": "wgs84", "location": "boston-seaport"})),
        }

    def _v2_contents(self) -> dict[str, bytes]:
        jpeg = self.images["CAM_FRONT"]
        nan = self.calib_set(("cameras", "CAM_FRONT", "intrinsics", 0, 0), float("nan"))
        return {
            "truncated JPEG tensor": self.v2_sample({**self.images, "CAM_FRONT": jpeg[:500]}),
            "PNG tensor declaring 100000x100000": self.v2_sample(
                {**self.images, "CAM_BACK": _png_header(100_000, 100_000, b"x")}
            ),
            "17 MiB image tensor": self.v2_sample({**self.images, "CAM_FRONT": b"\xff\xd8\xff" + os.urandom(17 * MiB)}),
            "calibration with NaN": self.v2_sample(calib=nan),
            "calibration nested 40,000 deep": self.v2_sample(calib=b'{"a":' * 40_000 + b"1" + b"}" * 40_000),
        }

    def _v2_routes(self) -> dict[str, bytes]:
        body, length = self.v2_body, self.v2_length
        return {
            "unknown model": self.v2_post(body, length, target=b"/v2/models/resnet50/infer"),
            "unknown version": self.v2_post(body, length, target=b"/v2/models/scalablemap/versions/7/infer"),
            "GET infer": _get(V2_INFER),
            "metadata of a 10 KB model name": _get(b"/v2/models/" + b"m" * 10_000),
            "ready of a NUL model name": _get(b"/v2/models/%00/ready"),
            "POST to an unknown v2 route": _get(b"/v2/repository/index", method=b"POST"),
        }


# --- sending a case and reading what comes back -----------------------------------------------------------------------
@dataclass
class Answer:
    status: int
    headers: dict[str, str]
    body: bytes


@dataclass
class Outcome:
    answers: list[Answer]
    leftover: bytes  # bytes that are not a complete answer
    closed: bool  # the server closed (FIN) the connection
    reset: bool  # the connection was reset
    hung: bool  # neither a complete answer nor a close within HANG_S
    elapsed: float

    def summary(self) -> str:
        codes = ",".join(str(a.status) for a in self.answers) or "none"
        how = "hung" if self.hung else "reset" if self.reset else "closed" if self.closed else "open"
        extra = f" +{len(self.leftover)}B partial" if self.leftover else ""
        return f"{codes} ({how}, {self.elapsed:.1f}s){extra}"


def _answers(buf: bytes, head_only: bool) -> tuple[list[Answer], bytes]:
    """The complete HTTP answers at the start of `buf` (1xx interim answers skipped), and the rest."""
    out: list[Answer] = []
    i = 0
    while i < len(buf):
        j = buf.find(b"\r\n\r\n", i)
        if j < 0:
            break
        lines = buf[i:j].decode("latin-1").split("\r\n")
        parts = lines[0].split(" ", 2)
        if len(parts) < 2 or not parts[0].startswith("HTTP/") or not parts[1].isdigit():
            break
        status = int(parts[1])
        headers: dict[str, str] = {}
        for line in lines[1:]:
            k, _, v = line.partition(":")
            headers[k.strip().lower()] = v.strip()
        k = j + 4
        if 100 <= status < 200:
            i = k
            continue
        if head_only or status in (204, 304):
            body = b""
        elif "content-length" in headers:
            n = int(headers["content-length"]) if headers["content-length"].isdigit() else -1
            if n < 0 or len(buf) - k < n:
                break
            body, k = buf[k : k + n], k + n
        elif "chunked" in headers.get("transfer-encoding", ""):
            body, k = _dechunk(buf, k)
            if k < 0:
                break
        else:
            break  # delimited by the close: counted as complete by the caller only once closed
        out.append(Answer(status, headers, body))
        i = k
    return out, buf[i:]


def _dechunk(buf: bytes, k: int) -> tuple[bytes, int]:
    body = bytearray()
    while True:
        e = buf.find(b"\r\n", k)
        if e < 0:
            return b"", -1
        try:
            n = int(buf[k:e].split(b";")[0], 16)
        except ValueError:
            return b"", -1
        k = e + 2
        if n == 0:
            end = buf.find(b"\r\n\r\n", k - 2)
            return (bytes(body), end + 4) if end >= 0 else (b"", -1)
        if len(buf) < k + n + 2:
            return b"", -1
        body += buf[k : k + n]
        k += n + 2


def _exchange(port: int, case: Case) -> Outcome:
    t0 = time.monotonic()
    sock = socket.create_connection(("127.0.0.1", port), timeout=HANG_S)
    buf = bytearray()
    closed = reset = hung = False
    sender = None
    try:
        if case.mode == "reset":
            sock.setsockopt(socket.SOL_SOCKET, socket.SO_LINGER, struct.pack("ii", 1, 0))

        def send() -> None:
            try:
                sock.sendall(case.payload)
                if case.mode == "half_close":
                    sock.shutdown(socket.SHUT_WR)
            except OSError:  # the server may refuse and close before the whole payload is sent
                pass

        if case.mode in ("hang_up", "reset"):
            send()
            time.sleep(0.05)
            return Outcome([], b"", False, False, False, time.monotonic() - t0)
        sender = threading.Thread(target=send, daemon=True)  # reads go on while a large payload is sent
        sender.start()
        deadline = t0 + HANG_S
        while True:
            answers, rest = _answers(bytes(buf), case.head)
            complete = bool(answers) and not rest
            left = deadline - time.monotonic()
            if left <= 0:
                hung = not complete
                break
            sock.settimeout(min(left, IDLE_AFTER_ANSWER_S) if complete else left)
            try:
                chunk = sock.recv(65536)
            except TimeoutError:
                if complete:
                    break
                continue
            except OSError:
                reset = True
                break
            if not chunk:
                closed = True
                break
            buf += chunk
    finally:
        try:
            sock.shutdown(socket.SHUT_RDWR)  # wakes a sender still blocked in sendall
        except OSError:
            pass
        sock.close()
        if sender is not None:
            sender.join(HANG_S)
    answers, rest = _answers(bytes(buf), case.head)
    if rest and (closed or reset) and rest.startswith(b"HTTP/"):  # an answer delimited by the close
        head, sep, body = rest.partition(b"\r\n\r\n")
        if sep:
            more, _ = _answers(head + b"\r\ncontent-length: %d\r\n\r\n" % len(body) + body, case.head)
            answers, rest = answers + more, b""
    return Outcome(answers, rest, closed, reset, hung, time.monotonic() - t0)


# --- the rules ----------------------------------------------------------------------------------------------------
def _problem_failures(a: Answer, head: bool) -> list[str]:
    out = []
    ctype = a.headers.get("content-type", "")
    if ctype.split(";")[0].strip().lower() != PROBLEM:
        out.append(f"{a.status} with Content-Type {ctype!r}, not {PROBLEM}: {a.body[:200]!r}")
        return out
    if head:
        return out
    try:
        doc = json.loads(a.body)
    except ValueError:
        return [f"{a.status} problem body is not JSON: {a.body[:200]!r}"]
    if not isinstance(doc, dict):
        return [f"{a.status} problem body is not an object: {a.body[:200]!r}"]
    if doc.get("status") != a.status:
        out.append(f"problem status {doc.get('status')!r} != HTTP status {a.status}")
    for key in ("title", "detail"):
        if not isinstance(doc.get(key), str) or not doc[key]:
            out.append(f"{a.status} problem without a {key}: {a.body[:200]!r}")
    if not str(doc.get("type", "")).startswith(PROBLEM_TYPE):
        out.append(f"{a.status} problem type {doc.get('type')!r}")
    return out


def _v2_error_failures(a: Answer, head: bool) -> list[str]:
    """The Open Inference Protocol's error: application/json, an object with one string member `error`."""
    ctype = a.headers.get("content-type", "")
    if ctype.split(";")[0].strip().lower() != "application/json":
        return [f"{a.status} with Content-Type {ctype!r}, not application/json: {a.body[:200]!r}"]
    if head:
        return []
    try:
        doc = json.loads(a.body)
    except ValueError:
        return [f"{a.status} v2 error body is not JSON: {a.body[:200]!r}"]
    if not isinstance(doc, dict) or set(doc) != {"error"} or not isinstance(doc["error"], str) or not doc["error"]:
        return [f"{a.status} v2 error is not {{'error': '...'}}: {a.body[:200]!r}"]
    return []


def _judge(case: Case, o: Outcome) -> list[str]:
    if case.mode in ("hang_up", "reset"):
        return []  # nobody reads an answer; the server must only survive (the valid request after it)
    out = []
    if o.hung:
        out.append(f"hang: no complete answer and no close within {HANG_S:g} s")
    if not o.answers and not o.hung and case.mode != "half_close" and not case.framing:
        out.append("connection closed or reset without an answer")
    if o.leftover and not case.framing:
        out.append(f"incomplete or unparseable answer: {o.leftover[:200]!r}")
    for a in o.answers:
        if a.status >= 500 and a.status not in (503, 504):
            out.append(f"5xx other than 503/504: {a.status} {a.body[:300]!r}")
        app_answered = "x-request-id" in a.headers  # the HTTP layer's refusals know no route: problem+json
        if 400 <= a.status < 500 or a.status in (503, 504):
            out += (_v2_error_failures if case.v2 and app_answered else _problem_failures)(a, case.head)
        if a.status >= 400 and not app_answered:  # refused by the HTTP layer (docs/service.md)
            if a.status not in (400, 414, 431):
                out.append(f"HTTP-layer answer {a.status} (documented: 400, 414, 431)")
            if a.headers.get("connection", "").lower() != "close":
                out.append(f"HTTP-layer answer {a.status} without Connection: close")
    if case.documented_400:
        if not any(a.status == 400 for a in o.answers):
            out.append(f"documented framing error not answered 400 problem+json: got {o.summary()}")
        elif not (o.closed or o.reset):
            out.append("connection not closed after the framing error's 400")
    return out


def _valid_failure(client: httpx.Client, url: str, m: Matrix) -> tuple[str | None, float]:
    t0 = time.monotonic()
    try:
        r = client.post(
            url + "/v1/predict",
            content=m.valid_body,
            headers={"content-type": CTYPE.decode()},
            params={"timing": "false"},
            timeout=VALID_TIMEOUT_S,
        )
    except httpx.HTTPError as e:
        return f"valid request failed: {e!r}", time.monotonic() - t0
    dt = time.monotonic() - t0
    if r.status_code != 200:
        return f"valid request answered {r.status_code}: {r.text[:300]}", dt
    try:
        kind = r.json().get("type")
    except ValueError:
        kind = None
    if kind != "FeatureCollection":
        return f"valid request answered 200 without a FeatureCollection: {r.text[:300]}", dt
    return None, dt


def _vm_rss(pid: int) -> int:
    with open(f"/proc/{pid}/status") as f:
        for line in f:
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) * 1024
    raise AssertionError(f"VmRSS not in /proc/{pid}/status")


_SAMPLE = re.compile(r"^scalablemap_http_requests_total\{([^}]*)\} (\S+)$")
_LABEL = re.compile(r'(\w+)="([^"]*)"')


def _statuses(url: str) -> Counter:
    """scalablemap_http_requests_total by (status, route), from /metrics."""
    counts: Counter = Counter()
    for line in httpx.get(url + "/metrics", timeout=10).text.splitlines():
        m = _SAMPLE.match(line)
        if m is not None:
            labels = dict(_LABEL.findall(m.group(1)))
            counts[labels["status"], labels["route"]] += float(m.group(2))
    return counts


# --- the test ---------------------------------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def server(tmp_path_factory):
    port = free_port()
    log_path = tmp_path_factory.mktemp("hostile") / "server.log"  # a file: refusals are logged, a pipe could fill
    env = {"SCALABLEMAP_DEVICE": "cpu", "SCALABLEMAP_BODY_STALL_TIMEOUT_S": str(STALL_S)}
    with open(log_path, "wb") as log:
        proc = _start(port, env=env, stdout=log)
    url = f"http://127.0.0.1:{port}"
    try:
        wait_ready(url, proc, log_path=log_path)
        yield url, port, proc, log_path
    finally:
        _stop(proc)


def test_hostile_matrix(server):
    url, port, proc, log_path = server
    t_start = time.monotonic()
    m = Matrix()
    cases = m.cases
    labels = [c.label for c in cases]
    assert len(cases) >= MIN_CASES, len(cases)
    assert len(set(labels)) == len(labels), [x for x, n in Counter(labels).items() if n > 1]
    failures: list[str] = []
    lines: list[str] = []
    valid_s: list[float] = []
    with httpx.Client(limits=httpx.Limits(max_keepalive_connections=0)) as client:
        for _ in range(5):  # warm-up
            err, _ = _valid_failure(client, url, m)
            assert err is None, err
        time.sleep(2.0)
        rss_warm = _vm_rss(proc.pid)
        t_matrix = time.monotonic()
        for case in cases:
            try:
                outcome = _exchange(port, case)
            except OSError as e:  # e.g. the connection refused: the server is gone
                failures.append(f"{case.label}: could not send the case: {e!r}")
                break
            problems = _judge(case, outcome)
            err, dt = _valid_failure(client, url, m)
            valid_s.append(dt)
            if err is not None:
                problems.append("after this case: " + err)
            if proc.poll() is not None:
                problems.append(f"the server exited with {proc.returncode}")
            lines.append(f"{case.label}: {outcome.summary()}")
            failures += [f"{case.label}: {p}" for p in problems]
            if proc.poll() is not None:
                break
        matrix_s = time.monotonic() - t_matrix
    time.sleep(2.0)
    alive = proc.poll() is None
    rss_end = _vm_rss(proc.pid) if alive else rss_warm
    growth = rss_end - rss_warm
    if growth >= RSS_GROWTH_LIMIT:
        failures.append(f"RSS grew {growth / 1e6:.1f} MB ({rss_warm / 1e6:.1f} -> {rss_end / 1e6:.1f} MB)")
    by_route = _statuses(url) if alive else Counter()
    bad = {k: n for k, n in by_route.items() if k[0].startswith("5") and k[0] not in ("503", "504") and n}
    if bad:
        failures.append(f"/metrics counts 5xx other than 503/504 (status, route): {bad}")
    statuses: Counter = Counter()
    for (status, _), n in by_route.items():
        statuses[status] += n
    unavailable = {f"{k[0]} {k[1]}": n for k, n in sorted(by_route.items()) if k[0] in ("503", "504") and n}
    log_text = log_path.read_text(errors="replace")
    valid_s = sorted(valid_s) or [0.0]
    families = Counter(c.family for c in cases)
    report = (
        f"{len(cases)} cases {dict(families)}; matrix {matrix_s:.0f} s, whole test {time.monotonic() - t_start:.0f} s;"
        f" valid request after each case: median {valid_s[len(valid_s) // 2]:.2f} s, max {valid_s[-1]:.2f}"
        f" s; RSS {rss_warm / 1e6:.1f} -> {rss_end / 1e6:.1f} MB ({growth / 1e6:+.1f} MB); /metrics statuses "
        f"{dict(sorted(statuses.items()))} (503/504 by route: {unavailable}); tracebacks in the server log: "
        f"{log_text.count('Traceback')}"
    )
    print(report)
    print("\n".join(lines))
    assert not failures, f"{len(failures)} failure(s):\n" + "\n".join(failures) + "\n\n" + report
