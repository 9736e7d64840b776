"""Reduced-scale JPEG decoding (Pillow, torch-free): the one size rule, used by the dataset and the service.

A JPEG much larger than the network input can be decoded at 1/2, 1/4 or 1/8 scale straight from the DCT
(`PIL.Image.draft`): Pillow picks the largest scale s in (8, 4, 2, 1) with s <= min(W // w, H // h) for the
target (h, w), so the decoded image keeps at least the target's pixels in both directions. The decoded image
is ceil(W / s) x ceil(H / s): its pixel i covers the source pixels [i * s, (i + 1) * s), the last one reaching
past the edge when s does not divide the size. The intrinsics' pixel grid is therefore the decoded grid scaled
by exactly s, i.e. a virtual source of ceil(W / s) * s x ceil(H / s) * s pixels; that, not W x H, is the size
the camera matrices must be rescaled from (the two agree only when s divides W and H).
"""

from __future__ import annotations

from PIL import Image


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


__all__ = ["draft_reduced", "reduced_source_size"]
