"""Image preprocessing shared by training, evaluation and the service.

Six RGB images (CAMERA_ORDER, any size each) -> resized to `cfg.image_size` (bilinear, in float),
normalised as the preset says (`cfg.input_mean` / `cfg.input_std`: ImageNet statistics for the ResNet presets,
(x - 127) / 128 for `lite`; `input_normalisation`), zero-padded bottom/right to `cfg.padded_size`; plus the ego->image matrices of the
resized images (ego frame: x forward, y left, z up, metres, origin at the rear axle on the ground).

Resizing and the per-channel affine normalisation commute (bilinear weights sum to 1), so we resize first
and normalise the smaller image: cheaper, and identical up to float rounding.

Two implementations of the same function:
- `preprocess_sample`: the PyTorch reference (F.interpolate, bilinear, align_corners=False, no antialias);
  training and evaluation use it.
- `ImagePlan` / `prepare_image_into` / `InputBuilder` / `preprocess_sample_fast`: the service's fast path, per
  camera, in NumPy (no intra-op threads, so it runs inside the per-image decode threads without competing with
  the model's thread pool). It samples exactly the reference's bilinear taps, computes only the rows that survive
  `crop_top`, and writes straight into the (6, 3, Hp, Wp) input buffer. tests/test_preprocess.py checks that
  both agree.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import torch
import torch.nn.functional as F

from scalablemap.geometry import CAMERA_ORDER, bilinear_taps
from scalablemap.schema import Calibration

IMAGENET_MEAN = (123.675, 116.28, 103.53)  # RGB, 0-255 scale
IMAGENET_STD = (58.395, 57.12, 57.375)


def input_normalisation(cfg) -> tuple[tuple[float, ...], tuple[float, ...]]:
    """(mean, std) per RGB channel on the 0-255 scale that `cfg` asks for (ImageNet's for a config without them)."""
    mean = tuple(float(v) for v in getattr(cfg, "input_mean", IMAGENET_MEAN))
    std = tuple(float(v) for v in getattr(cfg, "input_std", IMAGENET_STD))
    return mean, std


def _mean_inv_std(cfg) -> tuple[torch.Tensor, torch.Tensor]:
    mean, std = input_normalisation(cfg)
    return (
        torch.tensor(mean, dtype=torch.float32).view(3, 1, 1),
        (1.0 / torch.tensor(std, dtype=torch.float32)).view(3, 1, 1),
    )


def _to_chw_float(image) -> torch.Tensor:
    """uint8/float HxWx3 ndarray or 3xHxW tensor -> float32 (1, 3, H, W) on the 0-255 scale."""
    if isinstance(image, torch.Tensor):
        t = image
        if t.ndim != 3:
            raise ValueError(f"image tensor must be 3-D (3, H, W), got shape {tuple(t.shape)}")
        if t.shape[0] != 3 and t.shape[-1] == 3:
            t = t.permute(2, 0, 1)  # HWC -> CHW
    else:
        a = np.asarray(image)
        if a.ndim != 3 or a.shape[2] != 3:
            raise ValueError(f"image array must be (H, W, 3) RGB, got shape {a.shape}")
        if not a.flags.writeable:  # e.g. np.asarray(PIL image): torch wants writable memory
            a = a.copy()
        t = torch.from_numpy(np.ascontiguousarray(a)).permute(2, 0, 1)  # (3, H, W)
    if t.shape[0] != 3:
        raise ValueError(f"image must have 3 channels, got shape {tuple(t.shape)}")
    return t.to(torch.float32).unsqueeze(0)  # (1, 3, H, W)


def _check_counts(images: Sequence, source_sizes) -> None:
    if len(images) != len(CAMERA_ORDER):
        raise ValueError(f"expected {len(CAMERA_ORDER)} images in {CAMERA_ORDER}, got {len(images)}")
    if source_sizes is not None and len(source_sizes) != len(CAMERA_ORDER):
        raise ValueError(f"source_sizes must have {len(CAMERA_ORDER)} entries, got {len(source_sizes)}")


def preprocess_sample(
    images: Sequence,
    calibration: Calibration,
    cfg,
    source_sizes: Sequence[tuple[int, int]] | None = None,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Resize, normalise and pad six camera images; compute ego->image matrices for the resized images.

    Args:
        images: six RGB images in CAMERA_ORDER: uint8 (H, W, 3) arrays or (3, H, W) tensors; sizes may differ.
        calibration: the six cameras' intrinsics (of the source images) and sensor2ego poses.
        cfg: a ModelConfig (uses `image_size` (H, W) and `padded_size`).
        source_sizes: per camera (W, H) that the intrinsics refer to; default: each array's own size
            (pass it when an image was decoded at reduced scale).

    Returns:
        imgs (6, 3, Hp, Wp) float32, normalised, zero-padded bottom/right;
        ego2img (6, 4, 4) float32, ego frame -> pixels of the resized (and top-cropped, when cfg.crop_top > 0)
        image; bottom/right padding does not change it.
    """
    _check_counts(images, source_sizes)
    Ht, Wt = (int(v) for v in cfg.image_size)
    Hp, Wp = (int(v) for v in cfg.padded_size)
    crop = int(getattr(cfg, "crop_top", 0))  # rows dropped at the top of the resized image
    out = torch.zeros(len(images), 3, Hp, Wp, dtype=torch.float32)
    mean, inv_std = _mean_inv_std(cfg)
    sizes = []
    for i, image in enumerate(images):
        x = _to_chw_float(image)  # (1, 3, H, W)
        h, w = x.shape[-2:]
        if (h, w) != (Ht, Wt):
            x = F.interpolate(x, size=(Ht, Wt), mode="bilinear", align_corners=False, antialias=False)
        out[i, :, : Ht - crop, :Wt] = (x[0, :, crop:] - mean) * inv_std
        sizes.append((w, h))
    return out, ego2img_matrices(calibration, cfg, sizes, source_sizes)


def ego2img_matrices(
    calibration: Calibration,
    cfg,
    image_sizes: Sequence[tuple[int, int]],
    source_sizes: Sequence[tuple[int, int]] | None = None,
) -> torch.Tensor:
    """(6, 4, 4) ego->image matrices of the resized, top-cropped images, as `preprocess_sample` returns them.

    Args:
        image_sizes: per camera (W, H) of the array that was resized.
        source_sizes: per camera (W, H) the intrinsics refer to (default: image_sizes).
    """
    Ht, Wt = (int(v) for v in cfg.image_size)
    crop = int(getattr(cfg, "crop_top", 0))
    scales = []
    for i, (w, h) in enumerate(image_sizes):
        src_w, src_h = (w, h) if source_sizes is None or source_sizes[i] is None else source_sizes[i]
        scales.append((Wt / float(src_w), Ht / float(src_h)))
    mats = calibration.ego2img_array(scales)  # (6, 4, 4) for the resized images
    if crop:
        mats[:, 1, :] -= crop * mats[:, 2, :]  # v' = v - crop: pixel rows of the cropped image
    return torch.from_numpy(mats).to(torch.float32)  # (6, 4, 4)


class ImagePlan:
    """Precomputed bilinear taps for one (source H, W) -> cfg.image_size resize, rows after crop_top only."""

    def __init__(self, src_hw: tuple[int, int], cfg):
        h, w = (int(v) for v in src_hw)
        Ht, Wt = (int(v) for v in cfg.image_size)
        self.crop = int(getattr(cfg, "crop_top", 0))
        self.out_hw = (Ht - self.crop, Wt)
        self.identity = (h, w) == (Ht, Wt)
        self.y0, self.y1, ly = bilinear_taps(h, Ht, self.crop)
        self.x0, self.x1, lx = bilinear_taps(w, Wt)
        self.ly = ly[:, None, None]
        self.lx = lx[None, :, None]
        # (x - mean) / std as x * a + b, per channel (HWC order: last axis)
        mean, std = input_normalisation(cfg)
        inv = 1.0 / np.asarray(std, dtype=np.float32)
        self.a = inv
        self.b = (-np.asarray(mean, dtype=np.float32) * inv).astype(np.float32)


_PLANS: dict = {}


def image_plan(src_hw: tuple[int, int], cfg) -> ImagePlan:
    key = (tuple(src_hw), tuple(cfg.image_size), int(getattr(cfg, "crop_top", 0)), input_normalisation(cfg))
    plan = _PLANS.get(key)
    if plan is None:
        if len(_PLANS) > 64:  # many distinct camera sizes: keep the cache bounded
            _PLANS.clear()
        plan = _PLANS[key] = ImagePlan(src_hw, cfg)
    return plan


def prepare_image_into(image: np.ndarray, cfg, out: np.ndarray) -> None:
    """Fast path for one camera: uint8 (H, W, 3) RGB -> normalised, resized, top-cropped (3, H', W') written
    into the top-left of `out` (a (3, Hp, Wp) float32 view whose padding is already zero). NumPy only."""
    a = np.asarray(image)
    if a.ndim != 3 or a.shape[2] != 3:
        raise ValueError(f"image array must be (H, W, 3) RGB, got shape {a.shape}")
    plan = image_plan(a.shape[:2], cfg)
    hc, wt = plan.out_hw
    if plan.identity:
        res = a[plan.crop :].astype(np.float32)
    else:
        top = a[plan.y0].astype(np.float32)  # (hc, W, 3)
        bot = a[plan.y1].astype(np.float32)
        bot -= top
        bot *= plan.ly
        top += bot  # vertical blend: top + ly * (bot - top)
        left = top[:, plan.x0]  # (hc, Wt, 3)
        right = top[:, plan.x1]
        right -= left
        right *= plan.lx
        left += right
        res = left
    res *= plan.a
    res += plan.b
    out[:, :hc, :wt] = res.transpose(2, 0, 1)


class InputBuilder:
    """One sample's network input, filled camera by camera (each camera from its own thread).

    `add(i, image, source_size)` resizes/normalises camera i (CAMERA_ORDER index) into the (6, 3, Hp, Wp)
    buffer with `prepare_image_into`; `finish(calibration)` returns (imgs, ego2img) exactly as
    `preprocess_sample` does (up to float rounding). Distinct cameras may be added concurrently; each writes
    only its own slice.
    """

    def __init__(self, cfg):
        self.cfg = cfg
        hp, wp = (int(v) for v in cfg.padded_size)
        self.buffer = np.zeros((len(CAMERA_ORDER), 3, hp, wp), dtype=np.float32)
        self.image_sizes: list = [None] * len(CAMERA_ORDER)
        self.source_sizes: list = [None] * len(CAMERA_ORDER)

    def add(self, i: int, image, source_size=None) -> None:
        a = np.asarray(image)
        prepare_image_into(a, self.cfg, self.buffer[i])
        self.image_sizes[i] = (a.shape[1], a.shape[0])
        self.source_sizes[i] = tuple(source_size) if source_size is not None else None

    def finish(self, calibration: Calibration) -> tuple[torch.Tensor, torch.Tensor]:
        missing = [CAMERA_ORDER[i] for i, s in enumerate(self.image_sizes) if s is None]
        if missing:
            raise ValueError(f"images missing for {', '.join(missing)}")
        return torch.from_numpy(self.buffer), ego2img_matrices(
            calibration, self.cfg, self.image_sizes, self.source_sizes
        )


def preprocess_sample_fast(
    images: Sequence,
    calibration: Calibration,
    cfg,
    source_sizes: Sequence[tuple[int, int]] | None = None,
) -> tuple[torch.Tensor, torch.Tensor]:
    """`preprocess_sample` on the NumPy fast path (uint8 (H, W, 3) arrays only); same outputs up to float
    rounding."""
    _check_counts(images, source_sizes)
    builder = InputBuilder(cfg)
    for i, image in enumerate(images):
        builder.add(i, image, None if source_sizes is None else source_sizes[i])
    return builder.finish(calibration)


def collate(samples: Sequence[tuple[torch.Tensor, torch.Tensor]]) -> tuple[torch.Tensor, torch.Tensor]:
    """List of (imgs (6,3,Hp,Wp), ego2img (6,4,4)) -> (B,6,3,Hp,Wp), (B,6,4,4)."""
    if not samples:
        raise ValueError("collate needs at least one sample")
    imgs = torch.stack([s[0] for s in samples])  # (B, 6, 3, Hp, Wp)
    ego2img = torch.stack([torch.as_tensor(s[1], dtype=torch.float32) for s in samples])  # (B, 6, 4, 4)
    return imgs, ego2img


__all__ = [
    "IMAGENET_MEAN",
    "IMAGENET_STD",
    "ImagePlan",
    "InputBuilder",
    "collate",
    "ego2img_matrices",
    "image_plan",
    "input_normalisation",
    "prepare_image_into",
    "preprocess_sample",
    "preprocess_sample_fast",
]
