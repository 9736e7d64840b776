"""Image decoding with its limits (Pillow, torch-free): one owner for the service, the Ray engine and the dataset.

`ImageLimits` holds the per-image limits (file bytes, pixels and side read from the header, the full-size
decode cap) and `decode_image` applies them: JPEG or PNG sniffed from the content, the header's size checked
BEFORE any pixel is decoded (decompression bombs), a PNG or progressive JPEG (decoded at full size whatever the
output scale) refused above `ImageLimits.decode_pixel_cap`, a baseline JPEG decoded at reduced scale, RGB. A
refused image raises `ImageRefused` (HTTP status, problem type, messages); the service turns it into its 413/422
problem, the Ray engine into the sample's failure record, so both refuse the same images with the same words.

Reduced-scale JPEG decoding, the one size rule:

A JPEG much larger than the network input can be decoded at 1/2, 1/4 or 1/8 scale straight from the DCT
(`PIL.Image.draft`): Pillow picks the largest scale s in (8, 4, 2, 1) with s <= min(W // w, H // h) for the
target (h, w), so the decoded image keeps at least the target's pixels in both directions. The decoded image
is ceil(W / s) x ceil(H / s): its pixel i covers the source pixels [i * s, (i + 1) * s), the last one reaching
past the edge when s does not divide the size. The intrinsics' pixel grid is therefore the decoded grid scaled
by exactly s, i.e. a virtual source of ceil(W / s) * s x ceil(H / s) * s pixels; that, not W x H, is the size
the camera matrices must be rescaled from (the two agree only when s divides W and H).
"""

from __future__ import annotations

import io
from dataclasses import dataclass

import numpy as np
from PIL import Image, UnidentifiedImageError

# The per-image defaults (the service's settings start from these; the labelers read at most this many bytes).
DEFAULT_MAX_IMAGE_BYTES = 16 * 1024 * 1024
DEFAULT_MAX_IMAGE_PIXELS = 40_000_000  # W * H read from the header, before decoding
DEFAULT_MAX_IMAGE_SIDE = 8192
FULL_DECODE_FACTOR = 64  # default full-size decode cap: 64 x the model input's pixels (8x per side)


def reduced_source_size(decoded_size: tuple[int, int], scale: int) -> tuple[int, int]:
    """(W, H) of the source grid that a decoded image of `decoded_size` (W, H) at 1/`scale` stands for."""
    return (int(decoded_size[0]) * int(scale), int(decoded_size[1]) * int(scale))


def draft_reduced(im: Image.Image, target_hw: tuple[int, int] | None) -> tuple[int, int]:
    """Ask Pillow to decode an opened image at reduced scale for a network input of `target_hw` (H, W).

    Only JPEGs are drafted (other formats, or no target: nothing changes). Call before the pixels are loaded.
    Returns the (W, H) that the caller passes as the image's source size (`preprocess_sample(source_sizes=...)`):
    the file's size when nothing was reduced, else `reduced_source_size(im.size, s)`.
    """
    w, h = im.size
    if target_hw is None or im.format != "JPEG":
        return (w, h)
    th, tw = int(target_hw[0]), int(target_hw[1])
    res = im.draft("RGB", (tw, th))
    if res is None:
        return (w, h)
    scale = int(round(w / res[1][2]))  # Pillow reports the box of the source at the reduced scale: W / s
    return reduced_source_size(im.size, scale)


@dataclass(frozen=True)
class ImageLimits:
    """The limits of one image: file bytes, pixels and side (from the header, before decoding) and the cap on
    full-size decodes (PNG, progressive JPEG; None: 64 x the model input)."""

    max_image_bytes: int = DEFAULT_MAX_IMAGE_BYTES
    max_image_pixels: int = DEFAULT_MAX_IMAGE_PIXELS
    max_image_side: int = DEFAULT_MAX_IMAGE_SIDE
    max_decode_pixels: int | None = None

    def decode_pixel_cap(self, target_hw: tuple[int, int] | None) -> int:
        """Most pixels one image may be decoded at full size (PNG, progressive JPEG) for a network input of
        `target_hw` (H, W): `max_decode_pixels`, or by default 64 x the input (an image 8x the input per side,
        what a baseline JPEG is reduced from at 1/8 scale), never above max_image_pixels."""
        if self.max_decode_pixels is not None:
            return min(self.max_decode_pixels, self.max_image_pixels)
        if target_hw is None:
            return self.max_image_pixels
        return min(FULL_DECODE_FACTOR * int(target_hw[0]) * int(target_hw[1]), self.max_image_pixels)

    def size_fits(self, size: tuple[int, int] | None) -> bool:
        """True for a header size (W, H) within the pixel and side limits and at least 2 x 2."""
        return (
            size is not None
            and min(size) >= 2
            and max(size) <= self.max_image_side
            and (size[0] * size[1] <= self.max_image_pixels)
        )


class ImageRefused(ValueError):
    """An image that is not decoded: `status` (413 too large, 422 invalid), `kind` (the problem type:
    image-too-large or invalid-image), `message` (the sentence, naming the image) and `field_message` (the short
    text of the image's field error)."""

    def __init__(self, status: int, kind: str, message: str, field_message: str):
        self.status = status
        self.kind = kind
        self.message = message
        self.field_message = field_message
        super().__init__(message)


@dataclass(frozen=True)
class DecodedImage:
    array: np.ndarray  # (H, W, 3) uint8 RGB, possibly at reduced scale
    source_size: tuple[int, int]  # (W, H) in the pixel grid the intrinsics refer to


def _open(name: str, data: bytes, limits: ImageLimits) -> Image.Image:
    try:
        return Image.open(io.BytesIO(data), formats=("JPEG", "PNG"))  # BytesIO shares the bytes, no copy
    except UnidentifiedImageError:
        raise ImageRefused(
            422, "invalid-image", f"{name} is not a JPEG or PNG image", "not a JPEG or PNG image"
        ) from None
    except Image.DecompressionBombError:
        raise ImageRefused(
            413, "image-too-large", f"{name} has too many pixels", f"more than {limits.max_image_pixels} pixels"
        ) from None
    except Exception as e:  # truncated headers etc.
        raise ImageRefused(422, "invalid-image", f"{name} could not be read: {e}", "corrupt image header") from None


def _check_size(name: str, im: Image.Image, limits: ImageLimits, target_hw: tuple[int, int] | None) -> None:
    w, h = im.size
    if w * h > limits.max_image_pixels or max(w, h) > limits.max_image_side:
        raise ImageRefused(
            413,
            "image-too-large",
            f"{name} is {w}x{h}; the limits are {limits.max_image_pixels} pixels and {limits.max_image_side} per side",
            f"{w}x{h} exceeds the pixel limit",
        )
    if w < 2 or h < 2:
        raise ImageRefused(422, "invalid-image", f"{name} is {w}x{h}; too small", "image smaller than 2x2")
    # Full-size decodes cost memory in proportion to the source: a PNG, and a progressive JPEG (libjpeg keeps the
    # whole image's DCT coefficients, whatever the output scale), must fit the decode cap.
    cap = limits.decode_pixel_cap(target_hw)
    full_size = im.format != "JPEG" or bool(im.info.get("progressive") or im.info.get("progression"))
    if full_size and w * h > cap:
        kind = "a progressive JPEG" if im.format == "JPEG" else f"a {im.format}"
        raise ImageRefused(
            413,
            "image-too-large",
            f"{name} is {kind} of {w}x{h} = {w * h} pixels, decoded at full size; the limit for such images is "
            f"{cap} pixels (max_decode_pixels, by default 64 x the model input); send a smaller image or a "
            "baseline JPEG, which is decoded at reduced scale",
            f"{w}x{h} exceeds the full-size decode limit of {cap} pixels",
        )


def decode_image(name: str, data: bytes, limits: ImageLimits, target_hw: tuple[int, int] | None = None) -> DecodedImage:
    """Decode one camera image (JPEG/PNG) into RGB uint8 within `limits`; ImageRefused naming `name` otherwise.

    `target_hw` (H, W) is the network input: JPEGs at least twice as large are decoded at reduced scale (never
    below the target), and it sets the default full-size decode cap."""
    im = _open(name, data, limits)
    with im:
        _check_size(name, im, limits, target_hw)
        try:
            # JPEGs at reduced scale; the size the intrinsics refer to is the reduced grid scaled by exactly s
            # (ceil(W/s) * s), the rule above, shared with the dataset
            src = draft_reduced(im, target_hw)
            im.load()
            if im.mode != "RGB":
                im = im.convert("RGB")
            arr = np.asarray(im)
        except Exception as e:  # truncated / corrupt data, unsupported modes
            raise ImageRefused(
                422, "invalid-image", f"{name} could not be decoded: {e}", f"corrupt or unsupported image data: {e}"
            ) from None
    return DecodedImage(arr, src)


__all__ = [
    "DEFAULT_MAX_IMAGE_BYTES",
    "DEFAULT_MAX_IMAGE_PIXELS",
    "DEFAULT_MAX_IMAGE_SIDE",
    "FULL_DECODE_FACTOR",
    "DecodedImage",
    "ImageLimits",
    "ImageRefused",
    "decode_image",
    "draft_reduced",
    "reduced_source_size",
]
