"""Everything of the map client that does no I/O (httpx style): servers and their cooldown, headers, request
building, image encoding and response parsing. `MapClient` and `AsyncMapClient` add only the I/O loop.

The retry and failover decision (which statuses and errors are retried, the delay honouring `Retry-After`, when to
fail over to another server, which error ends a call) is `_retry.py`'s, which both loops consult after every try.
One `X-Request-Id` per call, kept across its retries. Each try carries the call's W3C trace context
(`scalablemap.tracecontext`): the `traceparent=` the caller passed, else the current OpenTelemetry context when
opentelemetry-api is installed, else none.
"""

from __future__ import annotations

import io
import json
import os
import stat
import threading
import time
import uuid
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Union

import httpx
import numpy as np
from pydantic import ValidationError

from scalablemap import __version__
from scalablemap.client import _constants as C
from scalablemap.client import _retry
from scalablemap.client._errors import APIResponseValidationError, InvalidInputError, MapClientError
from scalablemap.client._types import MapPrediction, ModelInfo, parse_timing_headers
from scalablemap.geometry import CAMERA_ORDER, bilinear_taps
from scalablemap.schema import Calibration, ManifestSample
from scalablemap.tracecontext import TRACEPARENT_HEADER, trace_headers


class NotGiven:
    """Sentinel for 'use the client default' (distinct from None, which means 'no timeout')."""

    _instance: NotGiven | None = None

    def __new__(cls):
        if cls._instance is None:
            cls._instance = super().__new__(cls)
        return cls._instance

    def __bool__(self) -> bool:
        return False

    def __repr__(self) -> str:
        return "NOT_GIVEN"


NOT_GIVEN = NotGiven()

ImageInput = Union[str, os.PathLike, bytes, bytearray, memoryview, np.ndarray, "PIL.Image.Image"]  # noqa: F821
TimeoutTypes = float | httpx.Timeout | None | NotGiven


# --- images ------------------------------------------------------------------------------------------------------
def sniff_image_type(data: bytes) -> str | None:
    """'image/jpeg', 'image/png' or None, from the magic bytes."""
    if data[:3] == b"\xff\xd8\xff":
        return "image/jpeg"
    if data[:8] == b"\x89PNG\r\n\x1a\n":
        return "image/png"
    return None


def _encode_pil(img, fmt: str, quality: int) -> tuple[bytes, str]:
    buf = io.BytesIO()
    if fmt == "png":
        img.save(buf, format="PNG", compress_level=1)
        return buf.getvalue(), "image/png"
    img.convert("RGB").save(buf, format="JPEG", quality=quality)
    return buf.getvalue(), "image/jpeg"


_FILE_KINDS = (
    (stat.S_ISDIR, "a folder"),
    (stat.S_ISFIFO, "a FIFO (named pipe)"),
    (stat.S_ISCHR, "a character device"),
    (stat.S_ISBLK, "a block device"),
    (stat.S_ISSOCK, "a socket"),
)


def _not_regular(mode: int) -> str | None:
    if stat.S_ISREG(mode):
        return None
    return next((what for test, what in _FILE_KINDS if test(mode)), "not a regular file")


def read_image_file(path: str | os.PathLike, *, max_bytes: int | None = None, name: str = "image") -> bytes:
    """The bytes of an image file, read only if it is a regular file (a FIFO, a device such as /dev/zero, a folder
    or a socket is refused without blocking: the file is opened with O_NONBLOCK and checked with fstat) and, with
    `max_bytes`, only if it is at most that long (at most max_bytes + 1 bytes are ever read, so a file that grows
    meanwhile cannot hold memory). Raises InvalidInputError naming the camera and the path."""
    p = Path(path)
    flags = os.O_RDONLY | getattr(os, "O_NONBLOCK", 0) | getattr(os, "O_NOCTTY", 0) | getattr(os, "O_BINARY", 0)
    try:
        kind = _not_regular(os.stat(p).st_mode)  # before opening: opening a device can have side effects
        fd = None if kind is not None else os.open(p, flags)
    except (OSError, ValueError) as e:  # ValueError: an embedded NUL byte
        raise InvalidInputError(f"{name}: cannot read image file {p}: {getattr(e, 'strerror', None) or e}") from e
    if fd is None:
        raise InvalidInputError(f"{name}: image path {p} is {kind}, not a regular file")
    try:
        st = os.fstat(fd)
        kind = _not_regular(st.st_mode)  # it may have been swapped since the stat
        if kind is not None:
            raise InvalidInputError(f"{name}: image path {p} is {kind}, not a regular file")
        if max_bytes is not None and st.st_size > max_bytes:
            raise InvalidInputError(f"{name}: image file {p} is {st.st_size} bytes, over the limit of {max_bytes}")
        limit = None if max_bytes is None else max_bytes + 1
        chunks, total = [], 0
        while limit is None or total < limit:
            want = 1 << 20 if limit is None else min(1 << 20, limit - total)
            try:
                b = os.read(fd, want)
            except OSError as e:
                raise InvalidInputError(f"{name}: cannot read image file {p}: {e.strerror or e}") from e
            if not b:
                break
            chunks.append(b)
            total += len(b)
        if max_bytes is not None and total > max_bytes:
            raise InvalidInputError(f"{name}: image file {p} is over the limit of {max_bytes} bytes")
        return b"".join(chunks)
    finally:
        os.close(fd)


def encode_image(
    image: Any, *, image_format: str = C.DEFAULT_IMAGE_FORMAT, quality: int = C.JPEG_QUALITY, name: str = "image"
) -> tuple[bytes, str]:
    """One camera image -> (bytes, content type). Files and bytes in JPEG/PNG are sent as they are; other encoded
    formats, PIL images and uint8 arrays (H, W, 3) RGB, (H, W) grey or (H, W, 4) RGBA are encoded as JPEG
    (quality `quality`) or PNG (`image_format`)."""
    from PIL import Image, UnidentifiedImageError

    if image_format not in ("jpeg", "png"):
        raise InvalidInputError(f"image_format must be 'jpeg' or 'png', got {image_format!r}")
    if isinstance(image, (str, os.PathLike)):
        p = Path(image)
        data = read_image_file(p, name=name)
        what = f"{name} ({p})"
    elif isinstance(image, (bytes, bytearray, memoryview)):
        data = bytes(image)
        what = name
    elif isinstance(image, np.ndarray):
        if image.dtype != np.uint8:
            raise InvalidInputError(f"{name}: array must be uint8, got {image.dtype}")
        if not (image.ndim == 2 or (image.ndim == 3 and image.shape[2] in (3, 4))):
            raise InvalidInputError(f"{name}: array must be (H, W, 3) RGB, (H, W, 4) or (H, W), got {image.shape}")
        if image.shape[0] < 1 or image.shape[1] < 1:
            raise InvalidInputError(f"{name}: empty image {image.shape}")
        arr = image[..., :3] if image.ndim == 3 else image
        return _encode_pil(Image.fromarray(np.ascontiguousarray(arr)), image_format, quality)
    elif isinstance(image, Image.Image):
        return _encode_pil(image if image.mode in ("RGB", "L") else image.convert("RGB"), image_format, quality)
    else:
        raise InvalidInputError(
            f"{name}: unsupported image type {type(image).__name__} (path, bytes, PIL image or uint8 array)"
        )
    if not data:
        raise InvalidInputError(f"{what}: empty image")
    ctype = sniff_image_type(data)
    if ctype is not None:
        return data, ctype
    try:  # another format PIL reads (webp, bmp, ...): re-encode
        with Image.open(io.BytesIO(data)) as im:
            im.load()
            return _encode_pil(im if im.mode in ("RGB", "L") else im.convert("RGB"), image_format, quality)
    except (UnidentifiedImageError, OSError) as e:
        raise InvalidInputError(f"{what}: not a decodable image") from e


# --- light uploads ------------------------------------------------------------------------------------------------
MAX_REDUCTION = 8  # the largest integer pre-reduction, as the JPEG DCT offers (1/2, 1/4, 1/8)


@dataclass(frozen=True)
class LightImage:
    """One camera image prepared for a light upload: the encoded bytes, their content type, the (W, H) sent and
    the per-axis factors (sx, sy) from the pixel grid of the caller's intrinsics to the grid of the image sent
    (1.0 when the image was sent as it was)."""

    data: bytes
    content_type: str
    size: tuple[int, int]
    scale: tuple[float, float]


def _open_pil(image: Any, name: str):
    """An opened (not yet loaded) PIL image of any `ImageInput`, and the encoded bytes when it came encoded."""
    from PIL import Image, UnidentifiedImageError

    if isinstance(image, (str, os.PathLike)):
        data = read_image_file(Path(image), name=name)
    elif isinstance(image, (bytes, bytearray, memoryview)):
        data = bytes(image)
    elif isinstance(image, np.ndarray):
        if image.dtype != np.uint8 or not (image.ndim == 2 or (image.ndim == 3 and image.shape[2] in (3, 4))):
            raise InvalidInputError(f"{name}: array must be uint8 (H, W, 3) RGB, (H, W, 4) or (H, W)")
        if image.shape[0] < 1 or image.shape[1] < 1:
            raise InvalidInputError(f"{name}: empty image {image.shape}")
        arr = image[..., :3] if image.ndim == 3 else image
        return Image.fromarray(np.ascontiguousarray(arr)), None
    elif isinstance(image, Image.Image):
        return image, None
    else:
        raise InvalidInputError(
            f"{name}: unsupported image type {type(image).__name__} (path, bytes, PIL image or uint8 array)"
        )
    if not data:
        raise InvalidInputError(f"{name}: empty image")
    try:
        return Image.open(io.BytesIO(data)), data
    except (UnidentifiedImageError, OSError) as e:
        raise InvalidInputError(f"{name}: not a decodable image") from e


def bilinear_resize(image: np.ndarray, size_hw: tuple[int, int]) -> np.ndarray:
    """(H, W[, C]) uint8 -> (h, w[, C]) uint8, bilinear with `scalablemap.geometry.bilinear_taps`, rounded."""
    a = np.asarray(image, dtype=np.float32)
    h, w = int(size_hw[0]), int(size_hw[1])
    r0, r1, wr = bilinear_taps(a.shape[0], h)
    c0, c1, wc = bilinear_taps(a.shape[1], w)
    shape = (-1, 1) + (1,) * (a.ndim - 2)
    rows = a[r0] * (1 - wr).reshape(shape) + a[r1] * wr.reshape(shape)
    shape = (1, -1) + (1,) * (a.ndim - 2)
    out = rows[:, c0] * (1 - wc).reshape(shape) + rows[:, c1] * wc.reshape(shape)
    return np.clip(np.rint(out), 0, 255).astype(np.uint8)


def _encode_light(arr: np.ndarray, fmt: str, quality: int) -> tuple[bytes, str]:
    """A light upload's encoding: PNG, or JPEG at `quality` without chroma subsampling (4:4:4; at the model's
    input size 4:2:0 would halve the colour resolution the network sees)."""
    from PIL import Image

    img = Image.fromarray(arr)
    buf = io.BytesIO()
    if fmt == "png":
        img.save(buf, format="PNG", compress_level=1)
        return buf.getvalue(), "image/png"
    img.convert("RGB").save(buf, format="JPEG", quality=quality, subsampling=0)
    return buf.getvalue(), "image/jpeg"


def downscale_image(
    image: Any,
    target_hw: tuple[int, int],
    *,
    image_format: str = C.LIGHT_IMAGE_FORMAT,
    quality: int = C.LIGHT_JPEG_QUALITY,
    name: str = "image",
) -> LightImage:
    """One camera image at the served model's input size `target_hw` (H, W), for a light upload.

    An image no larger than the target in both directions is sent as `encode_image` would send it (scale 1).
    A larger one is first reduced by an integer factor s (the largest s <= min(W // w, H // h), at most 8: a JPEG
    in the DCT with `scalablemap.imaging.draft_reduced`, exactly as the service decodes a full-size upload; other
    images by a box filter, `Image.reduce`), then resized to exactly the target with the service's bilinear taps
    (`bilinear_resize`), and encoded as JPEG at `quality` (4:4:4) or PNG. Pixel i of the reduced image covers
    source pixels [i s, (i + 1) s), so the grid the intrinsics refer to is ceil(W / s) s x ceil(H / s) s
    (`scalablemap.imaging.reduced_source_size`), and the factors are sx = w / (ceil(W / s) s),
    sy = h / (ceil(H / s) s): with pixel centres at i + 0.5 (the service's and PIL's convention), a point at (u, v)
    in the original lands at (sx u, sy v) in the image sent."""
    from scalablemap.imaging import draft_reduced, reduced_source_size

    th, tw = int(target_hw[0]), int(target_hw[1])
    im, data = _open_pil(image, name)
    try:
        W, H = im.size
        if W <= tw and H <= th:
            sent, ctype = encode_image(
                data if data is not None else im, image_format=image_format, quality=quality, name=name
            )
            return LightImage(sent, ctype, (W, H), (1.0, 1.0))
        try:
            if data is not None and im.format == "JPEG":
                src = draft_reduced(im, (th, tw))
                im.load()
                work = im
            else:
                s = max(1, min(MAX_REDUCTION, W // tw, H // th))
                work = im.reduce(s) if s > 1 else im
                src = reduced_source_size(work.size, s) if s > 1 else (W, H)
            if work.mode not in ("RGB", "L"):
                work = work.convert("RGB")
            small = bilinear_resize(np.asarray(work), (th, tw))
        except (OSError, ValueError) as e:
            raise InvalidInputError(f"{name}: could not be decoded for a light upload: {e}") from e
    finally:
        if data is not None:  # opened here (a caller's PIL image stays open)
            im.close()
    sent, ctype = _encode_light(small, image_format, quality)
    return LightImage(sent, ctype, (tw, th), (tw / float(src[0]), th / float(src[1])))


def scale_intrinsics(intrinsics, sx: float, sy: float) -> tuple:
    """The 3x3 pinhole matrix of the same camera for an image resized by (sx, sy) along (u, v): the first row
    (fx, skew, cx) times sx, the second (0, fy, cy) times sy, the last [0, 0, 1] kept. Exact for the pixel-corner
    origin (pixel centres at i + 0.5) that the service and PIL use: K' = diag(sx, sy, 1) K."""
    K = np.asarray(intrinsics, dtype=np.float64)
    S = np.diag([float(sx), float(sy), 1.0])
    return tuple(tuple(float(v) for v in row) for row in S @ K)


def scaled_calibration(calibration: Calibration, scales: Mapping[str, tuple[float, float]]) -> Calibration:
    """`calibration` with each camera's intrinsics scaled by `scales[camera]` (cameras not named, or (1, 1), are
    kept as they are)."""
    cams = {}
    for cam, cc in calibration.cameras.items():
        sx, sy = scales.get(cam, (1.0, 1.0))
        if (sx, sy) == (1.0, 1.0):
            cams[cam] = cc
        else:
            cams[cam] = cc.model_copy(update={"intrinsics": scale_intrinsics(cc.intrinsics, sx, sy)})
    return calibration.model_copy(update={"cameras": cams})


def upload_size_from_info(info: ModelInfo | None) -> tuple[int, int] | None:
    """(H, W) of the served model's input (`input_size` of GET /v1/model), or None if the server does not say."""
    size = getattr(info, "input_size", None) if info is not None else None
    if not isinstance(size, Mapping):
        return None
    h, w = size.get("height"), size.get("width")
    ok = all(isinstance(v, int) and not isinstance(v, bool) and 2 <= v <= 20000 for v in (h, w))
    return (h, w) if ok else None


def coerce_calibration(calibration: Any, sample_id: str | None) -> Calibration:
    if isinstance(calibration, ManifestSample):
        calibration = calibration.calibration()
    elif isinstance(calibration, Mapping):
        try:
            calibration = Calibration.model_validate(calibration)
        except ValidationError as e:
            raise InvalidInputError(f"invalid calibration: {e}") from e
    elif not isinstance(calibration, Calibration):
        raise InvalidInputError(f"calibration must be a Calibration (or its dict), got {type(calibration).__name__}")
    if sample_id is not None:
        if not isinstance(sample_id, str) or not sample_id or len(sample_id) > 512:
            raise InvalidInputError("sample_id must be a non-empty string of at most 512 characters")
        calibration = calibration.model_copy(update={"sample_id": sample_id})
    return calibration


# --- servers -----------------------------------------------------------------------------------------------------
def _predict_params(score_threshold, max_elements) -> dict[str, str]:
    """The query parameters of /v1/predict, checked: score_threshold in [0, 1], max_elements an integer >= 0."""
    params: dict[str, str] = {}
    if score_threshold is not None:
        if not isinstance(score_threshold, (int, float)) or not 0.0 <= float(score_threshold) <= 1.0:
            raise InvalidInputError(f"score_threshold must be in [0, 1], got {score_threshold!r}")
        params["score_threshold"] = repr(float(score_threshold))
    if max_elements is not None:
        if isinstance(max_elements, bool) or not isinstance(max_elements, int) or max_elements < 0:
            raise InvalidInputError(f"max_elements must be an integer >= 0, got {max_elements!r}")
        params["max_elements"] = str(max_elements)
    return params


@dataclass
class _Server:
    url: str
    failures: int = 0
    down_until: float = 0.0


def _normalise_base_url(url: str) -> str:
    if not isinstance(url, str) or not url.strip():
        raise InvalidInputError(f"base URL must be a non-empty string, got {url!r}")
    u = httpx.URL(url.strip())
    if u.scheme not in ("http", "https") or not u.host:
        raise InvalidInputError(f"base URL must be http(s)://host[:port][/prefix], got {url!r}")
    return str(u).rstrip("/")


@dataclass
class PreparedRequest:
    """A request built once and re-sent on every try (only the server changes)."""

    method: str
    path: str
    params: dict = field(default_factory=dict)
    data: dict | None = None
    files: list | None = None
    headers: dict = field(default_factory=dict)
    timeout: Any = None
    sample_id: str | None = None


class BaseMapClient:
    """Shared state and policy of `MapClient` / `AsyncMapClient` (no I/O).

    The constructor is defined once, here, for both clients (their docstrings describe its arguments); each
    client opens its own kind of httpx client in `_open_http`."""

    def __init__(
        self,
        base_url: str | Sequence[str],
        *,
        api_key: str | None = None,
        timeout: float | httpx.Timeout | None = C.DEFAULT_TIMEOUT,
        max_retries: int = C.DEFAULT_MAX_RETRIES,
        image_format: str = C.DEFAULT_IMAGE_FORMAT,
        jpeg_quality: int = C.JPEG_QUALITY,
        headers: Mapping[str, str] | None = None,
        light_uploads: bool = False,
        upload_size: tuple[int, int] | None = None,
        light_image_format: str = C.LIGHT_IMAGE_FORMAT,
        light_jpeg_quality: int = C.LIGHT_JPEG_QUALITY,
        transport: httpx.BaseTransport | httpx.AsyncBaseTransport | None = None,
        http_client: httpx.Client | httpx.AsyncClient | None = None,
    ):
        urls = [base_url] if isinstance(base_url, str) else list(base_url)
        if not urls:
            raise InvalidInputError("at least one base URL is needed")
        self._servers = [_Server(_normalise_base_url(u)) for u in urls]
        if not isinstance(max_retries, int) or max_retries < 0:
            raise InvalidInputError(f"max_retries must be an integer >= 0, got {max_retries!r}")
        if image_format not in ("jpeg", "png"):
            raise InvalidInputError(f"image_format must be 'jpeg' or 'png', got {image_format!r}")
        if not 1 <= int(jpeg_quality) <= 100:
            raise InvalidInputError("jpeg_quality must be in 1..100")
        if light_image_format not in ("jpeg", "png"):
            raise InvalidInputError(f"light_image_format must be 'jpeg' or 'png', got {light_image_format!r}")
        if not 1 <= int(light_jpeg_quality) <= 100:
            raise InvalidInputError("light_jpeg_quality must be in 1..100")
        if upload_size is not None:
            ok = isinstance(upload_size, (tuple, list)) and len(upload_size) == 2
            if not ok or not all(isinstance(v, int) and not isinstance(v, bool) and v >= 2 for v in upload_size):
                raise InvalidInputError(f"upload_size must be (height, width) in pixels, got {upload_size!r}")
            upload_size = (int(upload_size[0]), int(upload_size[1]))
        self.light_uploads = bool(light_uploads or upload_size is not None)
        self.light_image_format = light_image_format
        self.light_jpeg_quality = int(light_jpeg_quality)
        self._upload_size = upload_size  # (H, W); None until GET /v1/model says (light_uploads without a size)
        self._upload_size_checked = upload_size is not None
        self._upload_size_retry_at = 0.0
        self.api_key = api_key
        self.timeout = timeout
        self.max_retries = max_retries
        self.image_format = image_format
        self.jpeg_quality = int(jpeg_quality)
        self._custom_headers = dict(headers or {})
        self._rr = 0
        self._lock = threading.Lock()
        self._owns_http = http_client is None  # a client given by the caller is the caller's to close
        self._http = self._open_http(transport, http_client)

    def _open_http(self, transport, http_client):
        """The httpx client this client sends with: `http_client`, else a new one on `transport` (the subclass's
        kind: httpx.Client or httpx.AsyncClient)."""
        raise NotImplementedError

    @property
    def base_urls(self) -> list[str]:
        return [s.url for s in self._servers]

    # --- httpx plumbing -----------------------------------------------------------------------------------------
    @staticmethod
    def _limits() -> httpx.Limits:
        return httpx.Limits(
            max_connections=C.MAX_CONNECTIONS,
            max_keepalive_connections=C.MAX_KEEPALIVE_CONNECTIONS,
            keepalive_expiry=C.KEEPALIVE_EXPIRY,
        )

    def _httpx_timeout(self, timeout: TimeoutTypes) -> httpx.Timeout:
        t = self.timeout if isinstance(timeout, NotGiven) else timeout
        if isinstance(t, httpx.Timeout):
            return t
        if t is None:
            return httpx.Timeout(None)
        if not isinstance(t, (int, float)) or t <= 0:
            raise InvalidInputError(f"timeout must be a positive number of seconds or None, got {t!r}")
        return httpx.Timeout(float(t), connect=min(float(t), C.DEFAULT_CONNECT_TIMEOUT))

    def default_headers(self) -> dict[str, str]:
        h = {"User-Agent": f"scalablemap-client/{__version__}", "Accept": "application/json"}
        if self.api_key:
            h["Authorization"] = f"Bearer {self.api_key}"
        h.update(self._custom_headers)
        return h

    def _headers_for_try(self, prepared: PreparedRequest, request_id: str, retries: int) -> dict[str, str]:
        h = self.default_headers()
        h.update(prepared.headers)
        h[C.REQUEST_ID_HEADER] = request_id
        if not any(k.lower() == TRACEPARENT_HEADER for k in h):  # none passed: the current OpenTelemetry context
            h.update(trace_headers())
        if retries:
            h[C.RETRY_COUNT_HEADER] = str(retries)
        return h

    def _build_httpx_request(
        self, http, prepared: PreparedRequest, server: _Server, request_id: str, retries: int
    ) -> httpx.Request:
        return http.build_request(
            prepared.method,
            server.url + prepared.path,
            params=prepared.params or None,
            data=prepared.data,
            files=prepared.files,
            headers=self._headers_for_try(prepared, request_id, retries),
            timeout=prepared.timeout,
        )

    # --- servers and failover ----------------------------------------------------------------------------------
    def _pick_server(self, now: float | None = None) -> _Server:
        """Round robin over the servers that are not cooling down after a connection failure; when all are, the
        one that recovers first."""
        now = time.monotonic() if now is None else now
        with self._lock:
            n = len(self._servers)
            for k in range(n):
                s = self._servers[(self._rr + k) % n]
                if s.down_until <= now:
                    self._rr = (self._rr + k + 1) % n
                    return s
            s = min(self._servers, key=lambda s: s.down_until)
            self._rr = (self._servers.index(s) + 1) % n
            return s

    def _server_failed(self, server: _Server, now: float | None = None) -> None:
        now = time.monotonic() if now is None else now
        with self._lock:
            server.failures += 1
            cool = min(C.SERVER_COOLDOWN * 2 ** (server.failures - 1), C.MAX_SERVER_COOLDOWN)
            server.down_until = now + cool

    def _server_ok(self, server: _Server) -> None:
        with self._lock:
            server.failures = 0
            server.down_until = 0.0

    def _other_server_available(self, server: _Server, now: float | None = None) -> bool:
        now = time.monotonic() if now is None else now
        with self._lock:
            return any(s is not server and s.down_until <= now for s in self._servers)

    # --- retry policy (the decision is `_retry.py`'s) -------------------------------------------------------------
    def _attempts(
        self, *, max_retries: Any = NOT_GIVEN, server: _Server | None = None, raise_for_status: bool = True
    ) -> _retry.Attempts:
        """The retry/failover state of one call, which the send loop consults after every try."""
        return _retry.Attempts(
            self,
            max_retries=None if isinstance(max_retries, NotGiven) else int(max_retries),
            server=server,
            raise_for_status=raise_for_status,
        )

    # --- request building ---------------------------------------------------------------------------------------
    def _prepare_predict(
        self,
        images: Mapping[str, Any],
        calibration: Any,
        *,
        score_threshold,
        max_elements,
        timeout: TimeoutTypes,
        sample_id: str | None,
        upload_size: tuple[int, int] | None = None,
        traceparent: str | None = None,
        tracestate: str | None = None,
    ) -> PreparedRequest:
        """The request of one predict call; with `upload_size` (H, W) a light upload: each image larger than it is
        downscaled to it (`downscale_image`) and its intrinsics scaled to match (`scaled_calibration`). A
        `traceparent` (W3C) is sent as given instead of the current OpenTelemetry context."""
        try:
            headers = trace_headers(traceparent, tracestate) if traceparent or tracestate else {}
        except ValueError as e:
            raise InvalidInputError(str(e)) from None
        if not isinstance(images, Mapping):
            raise InvalidInputError("images must map camera names to images")
        unknown = sorted(set(images) - set(CAMERA_ORDER))
        missing = [c for c in CAMERA_ORDER if c not in images]
        if unknown or missing:
            raise InvalidInputError(
                f"images: missing cameras {missing}, unknown cameras {unknown}; expected {list(CAMERA_ORDER)}"
            )
        calib = coerce_calibration(calibration, sample_id)
        params = _predict_params(score_threshold, max_elements)
        files, scales = self._image_parts(images, upload_size)
        if scales:
            calib = scaled_calibration(calib, scales)
        httpx_timeout = self._httpx_timeout(timeout)
        if httpx_timeout.read is not None and 0 < httpx_timeout.read * 1000 <= C.MAX_REQUEST_TIMEOUT_MS:
            headers[C.REQUEST_TIMEOUT_HEADER] = str(max(1, int(httpx_timeout.read * 1000)))
        return PreparedRequest(
            method="POST",
            path="/v1/predict",
            params=params,
            data={"calibration": calib.model_dump_json()},
            files=files,
            headers=headers,
            timeout=httpx_timeout,
            sample_id=calib.sample_id,
        )

    def _image_parts(self, images: Mapping[str, Any], upload_size: tuple[int, int] | None):
        """-> (the six multipart image parts in CAMERA_ORDER, {camera: (sx, sy)} of the light uploads' scales)."""
        files = []
        scales: dict[str, tuple[float, float]] = {}
        for cam in CAMERA_ORDER:
            if upload_size is not None:
                light = downscale_image(
                    images[cam],
                    upload_size,
                    image_format=self.light_image_format,
                    quality=self.light_jpeg_quality,
                    name=cam,
                )
                data, ctype, scales[cam] = light.data, light.content_type, light.scale
            else:
                data, ctype = encode_image(
                    images[cam], image_format=self.image_format, quality=self.jpeg_quality, name=cam
                )
            ext = "png" if ctype == "image/png" else "jpg"
            files.append((cam, (f"{cam}.{ext}", data, ctype)))
        return files, scales

    # --- light uploads: the served model's input size --------------------------------------------------------
    def _upload_size_needed(self, now: float | None = None) -> bool:
        """Whether a predict call should first ask GET /v1/model for the input size (light uploads, not known yet,
        and no failed lookup in the last UPLOAD_SIZE_RETRY seconds)."""
        now = time.monotonic() if now is None else now
        return self.light_uploads and not self._upload_size_checked and now >= self._upload_size_retry_at

    def _set_upload_size(self, info: ModelInfo | None, now: float | None = None) -> None:
        """Record the lookup's result: the size, or (server silent: full-resolution uploads from now on; lookup
        failed, info None: full resolution, ask again after UPLOAD_SIZE_RETRY seconds)."""
        if info is None:
            self._upload_size_retry_at = (time.monotonic() if now is None else now) + C.UPLOAD_SIZE_RETRY
            return
        self._upload_size = upload_size_from_info(info)
        self._upload_size_checked = True

    @property
    def upload_size(self) -> tuple[int, int] | None:
        """(H, W) images are downscaled to before upload (light uploads), or None (sent as given)."""
        return self._upload_size if self.light_uploads else None

    def _prepare_get(self, path: str, timeout: TimeoutTypes) -> PreparedRequest:
        return PreparedRequest(method="GET", path=path, timeout=self._httpx_timeout(timeout))

    @staticmethod
    def _new_request_id() -> str:
        return uuid.uuid4().hex

    # --- response parsing ---------------------------------------------------------------------------------------
    @staticmethod
    def _json_body(response: httpx.Response, what: str) -> Any:
        try:
            return json.loads(response.content)
        except (ValueError, UnicodeDecodeError) as e:
            ctype = response.headers.get("content-type", "?")
            raise APIResponseValidationError(
                f"{what}: response is not JSON (content-type {ctype})", response=response
            ) from e

    def _parse_prediction(
        self, response: httpx.Response, prepared: PreparedRequest, server: _Server, request_id: str, elapsed_ms: float
    ) -> MapPrediction:
        doc = self._json_body(response, "predict")
        try:
            pred = MapPrediction.from_geojson(
                doc,
                request_id=response.headers.get("x-request-id") or request_id,
                server=server.url,
                timings=parse_timing_headers(response.headers),
                elapsed_ms=round(elapsed_ms, 3),
            )
        except (ValueError, ValidationError) as e:
            raise APIResponseValidationError(
                f"predict: invalid prediction from {server.url}: {e}", response=response
            ) from e
        if prepared.sample_id is not None:
            if pred.sample_id is None:
                pred = pred.model_copy(update={"sample_id": prepared.sample_id})
            elif pred.sample_id != prepared.sample_id:
                raise APIResponseValidationError(
                    f"predict: server {server.url} answered for sample {pred.sample_id!r}, not {prepared.sample_id!r}",
                    response=response,
                )
        return pred

    def _parse_model_info(self, response: httpx.Response) -> ModelInfo:
        doc = self._json_body(response, "model_info")
        if not isinstance(doc, dict):
            raise APIResponseValidationError("model_info: expected a JSON object", response=response)
        try:
            return ModelInfo.model_validate(doc)
        except ValidationError as e:
            raise APIResponseValidationError(f"model_info: {e}", response=response) from e

    @staticmethod
    def _parse_health(response: httpx.Response) -> dict:
        try:
            doc = json.loads(response.content) if response.content else {}
        except (ValueError, UnicodeDecodeError):
            doc = {"detail": response.text[:200]}
        if not isinstance(doc, dict):
            doc = {"detail": doc}
        doc.setdefault("status", "ok" if response.is_success else "unavailable")
        doc["http_status"] = response.status_code
        return doc


__all__ = [
    "BaseMapClient",
    "LightImage",
    "MapClientError",
    "NOT_GIVEN",
    "NotGiven",
    "downscale_image",
    "encode_image",
    "scale_intrinsics",
    "scaled_calibration",
    "sniff_image_type",
    "upload_size_from_info",
]
