"""Image preprocessing shared by training, evaluation and the service.

Six RGB images (CAMERA_ORDER, any size each) -> resized to `cfg.image_size` (bilinear, in float),
ImageNet-normalised, zero-padded bottom/right to `cfg.padded_size`; plus the ego->image matrices of the
resized images (ego frame: x forward, y left, z up, metres, origin at the rear axle on the ground).

Resizing and the per-channel affine normalisation commute (bilinear weights sum to 1), so we resize first
and normalise the smaller image: cheaper, and identical up to float rounding.
"""

from __future__ import annotations

from typing import Sequence

import numpy as np
import torch
import torch.nn.functional as F

from scalablemap.geometry import CAMERA_ORDER
from scalablemap.schema import Calibration

IMAGENET_MEAN = (123.675, 116.28, 103.53)  # RGB, 0-255 scale
IMAGENET_STD = (58.395, 57.12, 57.375)

_MEAN = torch.tensor(IMAGENET_MEAN, dtype=torch.float32).view(3, 1, 1)
_INV_STD = (1.0 / torch.tensor(IMAGENET_STD, dtype=torch.float32)).view(3, 1, 1)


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
    if len(images) != len(CAMERA_ORDER):
        raise ValueError(f"expected {len(CAMERA_ORDER)} images in {CAMERA_ORDER}, got {len(images)}")
    if source_sizes is not None and len(source_sizes) != len(CAMERA_ORDER):
        raise ValueError(f"source_sizes must have {len(CAMERA_ORDER)} entries, got {len(source_sizes)}")
    Ht, Wt = (int(v) for v in cfg.image_size)
    Hp, Wp = (int(v) for v in cfg.padded_size)
    crop = int(getattr(cfg, "crop_top", 0))  # rows dropped at the top of the resized image
    out = torch.zeros(len(images), 3, Hp, Wp, dtype=torch.float32)
    scales = []
    for i, image in enumerate(images):
        x = _to_chw_float(image)  # (1, 3, H, W)
        h, w = x.shape[-2:]
        if (h, w) != (Ht, Wt):
            x = F.interpolate(x, size=(Ht, Wt), mode="bilinear", align_corners=False, antialias=False)
        out[i, :, : Ht - crop, :Wt] = (x[0, :, crop:] - _MEAN) * _INV_STD
        src_w, src_h = (w, h) if source_sizes is None or source_sizes[i] is None else source_sizes[i]
        scales.append((Wt / float(src_w), Ht / float(src_h)))
    mats = calibration.ego2img_array(scales)  # (6, 4, 4) for the resized images
    if crop:
        mats[:, 1, :] -= crop * mats[:, 2, :]  # v' = v - crop: pixel rows of the cropped image
    ego2img = torch.from_numpy(mats).to(torch.float32)  # (6, 4, 4)
    return out, ego2img


def collate(samples: Sequence[tuple[torch.Tensor, torch.Tensor]]) -> tuple[torch.Tensor, torch.Tensor]:
    """List of (imgs (6,3,Hp,Wp), ego2img (6,4,4)) -> (B,6,3,Hp,Wp), (B,6,4,4)."""
    if not samples:
        raise ValueError("collate needs at least one sample")
    imgs = torch.stack([s[0] for s in samples])  # (B, 6, 3, Hp, Wp)
    ego2img = torch.stack([torch.as_tensor(s[1], dtype=torch.float32) for s in samples])  # (B, 6, 4, 4)
    return imgs, ego2img


__all__ = ["IMAGENET_MEAN", "IMAGENET_STD", "collate", "preprocess_sample"]
