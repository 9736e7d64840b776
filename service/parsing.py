"""Request parsing: a streaming multipart reader with hard limits, calibration validation, image decoding.

- The body is read chunk by chunk from the ASGI stream and fed to python-multipart's `MultipartParser`;
  the total size is counted while streaming, so a body over `max_body_bytes` gets 413 without reading the
  rest, whether Content-Length is absent (chunked), honest or too small. Each part has its own cap.
- Parts: the six cameras (CAM_FRONT, ...) as files and `calibration` (file or text field, JSON). Unknown,
  unnamed or repeated parts are reported by name; their bytes are discarded, never buffered.
- Images: JPEG or PNG by content sniffing (not by the declared type). Dimensions are read from the header
  and checked against `max_image_pixels` / `max_image_side` BEFORE any pixel is decoded (decompression
  bombs). JPEGs larger than the network input are decoded at reduced scale with `Image.draft` (1/2, 1/4,
  1/8 in the DCT); the size the intrinsics refer to is returned alongside so the projection stays exact.
"""

from __future__ import annotations

import io
from collections.abc import AsyncIterator, Callable, Mapping
from dataclasses import dataclass, field

import numpy as np
import orjson
from PIL import Image, UnidentifiedImageError
from pydantic import ValidationError
from python_multipart.multipart import MultipartParseError, MultipartParser, parse_options_header

from scalablemap.geometry import CAMERA_ORDER
from scalablemap.imaging import draft_reduced
from scalablemap.schema import Calibration

from .errors import ProblemError, field_error, pydantic_errors

CALIBRATION_PART = "calibration"
_CAMERAS = frozenset(CAMERA_ORDER)


@dataclass(frozen=True)
class Limits:
    max_body_bytes: int = 64 * 1024 * 1024
    max_image_bytes: int = 16 * 1024 * 1024
    max_calibration_bytes: int = 256 * 1024
    max_image_pixels: int = 40_000_000
    max_image_side: int = 8192

    @classmethod
    def from_settings(cls, s) -> Limits:
        return cls(s.max_body_bytes, s.max_image_bytes, s.max_calibration_bytes, s.max_image_pixels, s.max_image_side)


@dataclass
class _Part:
    name: str | None = None
    chunks: list = field(default_factory=list)
    size: int = 0
    keep: bool = False


@dataclass
class RawRequest:
    """The parts of a prediction request: name -> bytes, in arrival order."""

    images: dict[str, bytes]
    calibration: bytes
    body_bytes: int


def _too_large(field_name: str, what: str, limit: int) -> ProblemError:
    return ProblemError(
        413,
        "content-too-large",
        f"{what} exceeds the limit of {limit} bytes",
        [field_error(field_name, f"larger than {limit} bytes")],
    )


def check_content_type(headers: Mapping[str, str]) -> bytes:
    """Return the multipart boundary or raise 415/400."""
    ctype = headers.get("content-type")
    if not ctype:
        raise ProblemError(
            415,
            "unsupported-media-type",
            "Content-Type must be multipart/form-data",
            [field_error("header.Content-Type", "missing; expected multipart/form-data")],
        )
    main, opts = parse_options_header(ctype)
    if main.lower() != b"multipart/form-data":
        raise ProblemError(
            415,
            "unsupported-media-type",
            f"Content-Type must be multipart/form-data, got {main.decode('latin-1')!r}",
            [field_error("header.Content-Type", "expected multipart/form-data")],
        )
    boundary = opts.get(b"boundary")
    if not boundary:
        raise ProblemError(
            400,
            "malformed-multipart",
            "multipart/form-data without a boundary parameter",
            [field_error("header.Content-Type", "missing boundary")],
        )
    return boundary


def check_content_length(headers: Mapping[str, str], limits: Limits) -> int | None:
    cl = headers.get("content-length")
    if cl is None:
        return None
    try:
        n = int(cl)
        if n < 0:
            raise ValueError
    except ValueError:
        raise ProblemError(
            400, "bad-request", "invalid Content-Length", [field_error("header.Content-Length", "not an integer")]
        ) from None
    if n > limits.max_body_bytes:
        raise _too_large("body", "request body (Content-Length)", limits.max_body_bytes)
    return n


async def read_multipart(
    headers: Mapping[str, str],
    stream: AsyncIterator[bytes],
    limits: Limits,
    on_image: Callable[[str, bytes], None] | None = None,
) -> RawRequest:
    """Stream-parse the prediction request. Raises ProblemError (400/413/415/422) naming the field.

    Args:
        on_image: called on the event loop with (camera, bytes) as soon as each camera part is complete and
            within its limit, while the rest of the body is still arriving (the service starts decoding
            there). The request may still fail afterwards; the caller owns whatever it started.
    """
    boundary = check_content_type(headers)
    check_content_length(headers, limits)

    errors: list[dict] = []
    parts: dict[str, bytes] = {}
    seen: set[str] = set()
    cur = _Part()
    hdr_field = bytearray()
    hdr_value = bytearray()
    hdrs: dict[bytes, bytes] = {}
    size_error: list[ProblemError] = []

    def on_part_begin():
        nonlocal cur
        cur = _Part()
        hdrs.clear()

    def on_header_field(data, start, end):
        hdr_field.extend(data[start:end])

    def on_header_value(data, start, end):
        hdr_value.extend(data[start:end])

    def on_header_end():
        hdrs[bytes(hdr_field).lower()] = bytes(hdr_value)
        hdr_field.clear()
        hdr_value.clear()

    def on_headers_finished():
        disp = hdrs.get(b"content-disposition")
        name = None
        if disp is not None:
            kind, opts = parse_options_header(disp)
            if kind.lower() == b"form-data" and b"name" in opts:
                name = opts[b"name"].decode("utf-8", "replace")
        cur.name = name
        if name is None:
            errors.append(field_error("body", "a part without a Content-Disposition form-data name"))
        elif name in seen:
            errors.append(field_error(name, "duplicate part"))
        elif name in _CAMERAS or name == CALIBRATION_PART:
            seen.add(name)
            cur.keep = True
        else:
            seen.add(name)
            errors.append(field_error(name, f"unknown part; expected {', '.join(CAMERA_ORDER)} and {CALIBRATION_PART}"))

    def on_part_data(data, start, end):
        if not cur.keep or size_error:
            return
        cur.size += end - start
        cap = limits.max_calibration_bytes if cur.name == CALIBRATION_PART else limits.max_image_bytes
        if cur.size > cap:
            what = "calibration part" if cur.name == CALIBRATION_PART else f"image part {cur.name}"
            size_error.append(_too_large(cur.name, what, cap))
            return
        cur.chunks.append(memoryview(data)[start:end])  # no copy until the final join

    def on_part_end():
        if cur.keep and not size_error:
            data = parts[cur.name] = b"".join(cur.chunks)  # the one copy of the part's bytes
            if on_image is not None and cur.name in _CAMERAS:
                on_image(cur.name, data)
        cur.chunks = []

    callbacks = {
        "on_part_begin": on_part_begin,
        "on_part_data": on_part_data,
        "on_part_end": on_part_end,
        "on_header_field": on_header_field,
        "on_header_value": on_header_value,
        "on_header_end": on_header_end,
        "on_headers_finished": on_headers_finished,
    }
    try:
        parser = MultipartParser(boundary, callbacks)
    except Exception as e:  # e.g. a boundary over 256 bytes
        raise ProblemError(
            400,
            "malformed-multipart",
            f"bad multipart boundary: {e}",
            [field_error("header.Content-Type", "bad boundary")],
        ) from None
    total = 0
    try:
        async for chunk in stream:
            if not chunk:
                continue
            if not isinstance(chunk, bytes):  # parts keep memoryviews of the chunks: they must be immutable
                chunk = bytes(chunk)
            total += len(chunk)
            if total > limits.max_body_bytes:
                raise _too_large("body", "request body", limits.max_body_bytes)
            parser.write(chunk)
            if size_error:
                raise size_error[0]
        parser.finalize()
    except MultipartParseError as e:
        raise ProblemError(
            400,
            "malformed-multipart",
            f"malformed multipart body: {e}",
            [field_error("body", "malformed multipart/form-data")],
        ) from None
    if parser.state != _END_STATE:
        raise ProblemError(
            400,
            "malformed-multipart",
            "multipart body ended before its closing boundary",
            [field_error("body", "truncated multipart/form-data")],
        )

    for cam in CAMERA_ORDER:
        if cam not in parts and cam not in seen:
            errors.append(field_error(cam, "missing image part"))
    if CALIBRATION_PART not in parts and CALIBRATION_PART not in seen:
        errors.append(field_error(CALIBRATION_PART, "missing calibration part (JSON)"))
    if errors:
        raise ProblemError(
            422,
            "invalid-parts",
            "the request's parts are not exactly the six cameras and the calibration",
            errors,
        )
    images = {cam: parts[cam] for cam in CAMERA_ORDER}
    return RawRequest(images=images, calibration=parts[CALIBRATION_PART], body_bytes=total)


def _end_state():
    from python_multipart.multipart import MultipartState

    return MultipartState.END


_END_STATE = _end_state()


def parse_calibration(data: bytes) -> Calibration:
    """The calibration part (JSON) -> Calibration, or 422 naming the path of each bad value."""
    try:
        obj = orjson.loads(data)
    except orjson.JSONDecodeError as e:
        raise ProblemError(
            422,
            "invalid-calibration",
            "calibration is not valid JSON (NaN and Infinity are not JSON)",
            [field_error(CALIBRATION_PART, f"not valid JSON: {e}")],
        ) from None
    if not isinstance(obj, dict):
        raise ProblemError(
            422,
            "invalid-calibration",
            "calibration must be a JSON object",
            [field_error(CALIBRATION_PART, "expected a JSON object with 'cameras'")],
        )
    try:
        return Calibration.model_validate(obj)
    except ValidationError as e:
        errs = pydantic_errors(e.errors(include_url=False, include_input=False), prefix=CALIBRATION_PART)
        raise ProblemError(
            422,
            "invalid-calibration",
            "calibration failed validation: " + "; ".join(f"{x['field']}: {x['message']}" for x in errs[:5]),
            errs,
        ) from None


@dataclass(frozen=True)
class DecodedImage:
    array: np.ndarray  # (H, W, 3) uint8 RGB, possibly at reduced scale
    source_size: tuple[int, int]  # (W, H) in the pixel grid the intrinsics refer to


def decode_image(name: str, data: bytes, limits: Limits, target_size: tuple[int, int] | None = None) -> DecodedImage:
    """Decode one camera image (JPEG/PNG) into RGB uint8. Raises ProblemError naming `name`.

    Args:
        target_size: (H, W) the network resizes to; JPEGs at least twice as large are decoded at reduced
            scale (never below the target).
    """
    bio = io.BytesIO(data)  # shares the bytes object (copy-on-write), no copy
    try:
        im = Image.open(bio, formats=("JPEG", "PNG"))
    except UnidentifiedImageError:
        raise ProblemError(
            422, "invalid-image", f"{name} is not a JPEG or PNG image", [field_error(name, "not a JPEG or PNG image")]
        ) from None
    except Image.DecompressionBombError:
        raise ProblemError(
            413,
            "image-too-large",
            f"{name} has too many pixels",
            [field_error(name, f"more than {limits.max_image_pixels} pixels")],
        ) from None
    except Exception as e:  # truncated headers etc.
        raise ProblemError(
            422, "invalid-image", f"{name} could not be read: {e}", [field_error(name, "corrupt image header")]
        ) from None
    with im:
        w, h = im.size
        if w * h > limits.max_image_pixels or max(w, h) > limits.max_image_side:
            raise ProblemError(
                413,
                "image-too-large",
                f"{name} is {w}x{h}; the limits are {limits.max_image_pixels} pixels and "
                f"{limits.max_image_side} per side",
                [field_error(name, f"{w}x{h} exceeds the pixel limit")],
            )
        if w < 2 or h < 2:
            raise ProblemError(
                422, "invalid-image", f"{name} is {w}x{h}; too small", [field_error(name, "image smaller than 2x2")]
            )
        try:
            # JPEGs at reduced scale; the size the intrinsics refer to is the reduced grid scaled by exactly s
            # (ceil(W/s) * s), the rule of scalablemap.imaging, shared with the dataset
            src = draft_reduced(im, target_size)
            im.load()
            if im.mode != "RGB":
                im = im.convert("RGB")
            arr = np.asarray(im)
        except ProblemError:
            raise
        except Exception as e:  # truncated / corrupt data, unsupported modes
            raise ProblemError(
                422,
                "invalid-image",
                f"{name} could not be decoded: {e}",
                [field_error(name, f"corrupt or unsupported image data: {e}")],
            ) from None
    return DecodedImage(arr, src)


_CAMERA_INDEX = {cam: i for i, cam in enumerate(CAMERA_ORDER)}


def decode_into(builder, name: str, data: bytes, limits: Limits, target_size=None) -> DecodedImage:
    """Decode camera `name` and add it to an input builder (`add(index, array, source_size)`, index in
    CAMERA_ORDER). Runs in a decode thread; raises ProblemError naming the camera."""
    img = decode_image(name, data, limits, target_size)
    try:
        builder.add(_CAMERA_INDEX[name], img.array, img.source_size)
    except ValueError as e:
        raise ProblemError(
            422, "invalid-image", f"{name} could not be preprocessed: {e}", [field_error(name, str(e))]
        ) from None
    return img


__all__ = [
    "CALIBRATION_PART",
    "DecodedImage",
    "Limits",
    "RawRequest",
    "check_content_length",
    "check_content_type",
    "decode_image",
    "decode_into",
    "parse_calibration",
    "read_multipart",
]
