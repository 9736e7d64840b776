"""`MapDataset`: a manifest dataset folder as a torch Dataset (ego frame: x forward, y left, z up, metres).

Each item: {"images" (6, 3, Hp, Wp) float32 normalised, "ego2img" (6, 4, 4) float32 for the resized image,
"vectors" list of {"category", "points" [[x, y], ...] ego metres, "closed"}, "drivable" (H, W) long in the
BEV layout (row along x from x0, column along y from y0) or None, "sample_id"}.
"""

from __future__ import annotations

import logging
from pathlib import Path

import numpy as np
import torch
from PIL import Image
from torch.utils.data import Dataset

from scalablemap.data.manifest import (
    ManifestError,
    drivable_png_to_bev,
    load_dataset_info,
    read_manifest,
    sample_image_paths,
    sample_mask_path,
)
from scalablemap.imaging import draft_reduced
from scalablemap.model.preprocess import preprocess_sample

log = logging.getLogger("scalablemap.data")


def load_image(path, target_hw: tuple[int, int] | None = None) -> tuple[np.ndarray, tuple[int, int]]:
    """Decode an image to uint8 (H, W, 3) RGB. Returns (array, source size (W, H) of the file).

    For JPEGs, PIL's `draft()` decodes at a reduced scale (1/2, 1/4, 1/8) when the target still gets at least
    as many pixels; the caller passes the returned source size so the intrinsics stay right. Size rule:
    `scalablemap.imaging.draft_reduced` (the service's too).
    """
    with Image.open(path) as im:
        src = draft_reduced(im, target_hw)  # (W, H) the intrinsics refer to
        arr = np.array(im.convert("RGB"))  # writable copy
    return arr, (int(src[0]), int(src[1]))


def check_render_fits(info: dict, cfg, path) -> None:
    """ManifestError when a dataset's render (dataset.json: image_size [W, H], rendered_from_row) does not fit
    the preset: rows the network sees were not rendered, or a training-view render made for another input size.
    Full-frame renders fit every preset (the loader resizes them, decoding JPEGs at a reduced scale where it
    can; smaller than the input, they are upscaled, with a warning). A render made for the preset's view is
    read as it is, with no resize."""
    size = info.get("image_size")
    if not (isinstance(size, (list, tuple)) and len(size) == 2):
        return
    w, h = (int(v) for v in size)
    ht, wt = (int(v) for v in cfg.image_size)
    row0, crop = int(info.get("rendered_from_row", 0)), int(getattr(cfg, "crop_top", 0))
    name = getattr(cfg, "name", "the model")
    fix = f"render it for this preset (`scalablemap synth --preset {name}`) or at full frame (1600x900)"
    if row0 > 0 and (w, h) != (wt, ht):
        why = f"rendered for a {w}x{h} input from row {row0} (synth --preset), but preset {name} takes {wt}x{ht}"
    elif row0 > crop:
        why = f"rows above {row0} of its images are not rendered, but preset {name} sees rows from {crop} on"
    else:
        if w < wt or h < ht:
            log.warning("%s: %dx%d images are smaller than preset %s's %dx%d input: upscaled", path, w, h, name, wt, ht)
        return
    raise ManifestError(path, None, "image_size", f"dataset {why}; {fix}")


# ---------------------------------------------------------------- photometric augmentation

_LUMA = np.array([0.299, 0.587, 0.114], np.float32)
# RGB <-> YIQ: a hue shift is a rotation of the (I, Q) chroma plane around the luma (gray) axis
_RGB2YIQ = np.array([[0.299, 0.587, 0.114], [0.596, -0.274, -0.322], [0.211, -0.523, 0.312]], np.float64)
_YIQ2RGB = np.linalg.inv(_RGB2YIQ)


def _hue_matrix(deg: float) -> np.ndarray:
    c, s = np.cos(np.radians(deg)), np.sin(np.radians(deg))
    rot = np.array([[1, 0, 0], [0, c, -s], [0, s, c]])
    return (_YIQ2RGB @ rot @ _RGB2YIQ).astype(np.float32)


def photometric_jitter(img: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """Brightness +-32, contrast 0.5-1.5, saturation 0.5-1.5, hue +-18 deg, each with p = 0.5 (official order:
    contrast before or after the colour steps, at random). Colour steps act in RGB: saturation blends with the
    luma, hue rotates the YIQ chroma plane (a cheap stand-in for the HSV hue shift).

    img: uint8 (H, W, 3) RGB; returns float32 (H, W, 3) on the 0-255 scale. Random draws are made in a fixed
    order, so the result depends only on the generator state.
    """
    x = np.asarray(img, dtype=np.float32)
    do_b, delta = rng.random() < 0.5, float(rng.uniform(-32, 32))
    contrast_first = rng.random() < 0.5
    do_c, alpha = rng.random() < 0.5, float(rng.uniform(0.5, 1.5))
    do_s, sat = rng.random() < 0.5, float(rng.uniform(0.5, 1.5))
    do_h, hue = rng.random() < 0.5, float(rng.uniform(-18, 18))
    if do_b:
        x = np.clip(x + delta, 0, 255)
    if do_c and contrast_first:
        x = np.clip(x * alpha, 0, 255)
    if do_s or do_h:
        M = np.eye(3, dtype=np.float32)
        if do_s:  # x' = gray + sat * (x - gray)
            M = sat * M + (1 - sat) * np.outer(np.ones(3, np.float32), _LUMA)
        if do_h:
            M = _hue_matrix(hue) @ M
        x = np.clip(x @ M.T, 0, 255)
    if do_c and not contrast_first:
        x = np.clip(x * alpha, 0, 255)
    return x


# ---------------------------------------------------------------- dataset


class MapDataset(Dataset):
    """Manifest dataset folder -> model-ready samples.

    Args:
        root: dataset folder with `manifest.jsonl` (and optionally `dataset.json`).
        cfg: ModelConfig (image_size, padded_size, bev_size, x_range / y_range).
        augment: photometric jitter (deterministic given `seed` and the index).
        seed: augmentation seed.
        reduced_decode: decode JPEGs at reduced scale with PIL draft() when the network needs fewer pixels.
    """

    def __init__(self, root, cfg, augment: bool = False, seed: int = 0, reduced_decode: bool = True):
        self.root = Path(root)
        self.cfg = cfg
        self.augment = augment
        self.seed = int(seed)
        self.reduced_decode = reduced_decode
        self.info = load_dataset_info(self.root)
        if self.info is not None:
            for key in ("x_range", "y_range"):
                if tuple(self.info[key]) != tuple(map(float, getattr(cfg, key))):
                    raise ManifestError(
                        self.root / "dataset.json",
                        None,
                        key,
                        f"dataset {key} {self.info[key]} does not match the model config {getattr(cfg, key)}",
                    )
            check_render_fits(self.info, cfg, self.root / "dataset.json")
        self.samples = [s for _, s in read_manifest(self.root)]
        if not self.samples:
            raise ManifestError(self.root / "manifest.jsonl", None, None, "manifest holds no samples")

    def __len__(self) -> int:
        return len(self.samples)

    def __getitem__(self, index: int) -> dict:
        s = self.samples[index]
        target = tuple(self.cfg.image_size) if self.reduced_decode else None
        rng = np.random.default_rng([self.seed, index]) if self.augment else None
        images, sizes = [], []
        for path in sample_image_paths(self.root, s):
            arr, src = load_image(path, target)
            if rng is not None:
                arr = photometric_jitter(arr, rng)
            images.append(arr)
            sizes.append(src)
        imgs, ego2img = preprocess_sample(images, s.calibration(), self.cfg, source_sizes=sizes)
        drivable = None
        mask_path = sample_mask_path(self.root, s)
        if mask_path is not None:
            with Image.open(mask_path) as im:
                png = np.asarray(im.convert("L"))
            drivable = torch.from_numpy(drivable_png_to_bev(png, self.cfg.bev_size)).long()  # (H, W)
        vectors = [v.model_dump() for v in (s.vectors or [])]
        return {"images": imgs, "ego2img": ego2img, "vectors": vectors, "drivable": drivable, "sample_id": s.sample_id}


def collate_fn(batch: list[dict]) -> dict:
    """Stack images (B,6,3,Hp,Wp) and ego2img (B,6,4,4); vectors / sample ids as lists; drivable (B,H,W) or None."""
    out = {
        "images": torch.stack([b["images"] for b in batch]),  # (B, 6, 3, Hp, Wp)
        "ego2img": torch.stack([b["ego2img"] for b in batch]),  # (B, 6, 4, 4)
        "vectors": [b["vectors"] for b in batch],
        "sample_id": [b["sample_id"] for b in batch],
    }
    masks = [b["drivable"] for b in batch]
    out["drivable"] = torch.stack(masks) if all(m is not None for m in masks) else None  # (B, H, W)
    return out


__all__ = ["MapDataset", "check_render_fits", "collate_fn", "load_image", "photometric_jitter"]
