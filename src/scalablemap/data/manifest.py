"""Dataset manifest (`manifest.jsonl`), `dataset.json` and the drivable-area PNG convention (torch-free).

The manifest's reader and writer are `scalablemap.formats.manifest` (re-exported here: `read_manifest`,
`write_manifest`, `parse_manifest_line`, `sample_to_json`, `ManifestError`); this module adds `dataset.json`,
the drivable PNG and the image / mask paths of a sample.

A dataset folder holds `manifest.jsonl` (one `scalablemap.schema.ManifestSample` JSON object per line, paths
relative to the folder), an optional `dataset.json` ({"x_range", "y_range", "range", "frame", "generator", ...})
and the image / mask files. All coordinates are in the nuScenes ego frame (x forward, y left, z up, metres,
origin at the rear axle on the ground).

Drivable PNG: 8-bit grayscale, 255 = drivable, covering exactly the dataset's x/y range, row 0 at the front
(x = x1), column 0 at the left (y = y1) - a top-down picture, forward up. The model's BEV layout is (H, W)
with row r along x from x0 (rear) and column c along y from y0 (right): both axes flipped.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from scalablemap.formats.manifest import (
    MANIFEST_NAME,
    ManifestError,
    parse_manifest_line,
    read_manifest,
    sample_to_json,
    write_manifest,
)
from scalablemap.geometry import CAMERA_ORDER, EGO_FRAME, cell_centres
from scalablemap.schema import ManifestSample

DATASET_INFO_NAME = "dataset.json"

RANGES = {
    "long": {"x_range": (-60.0, 60.0), "y_range": (-15.0, 15.0)},
    "regular": {"x_range": (-30.0, 30.0), "y_range": (-15.0, 15.0)},
}


def _check_range(v, path, name):
    if (
        not isinstance(v, (list, tuple))
        or len(v) != 2
        or not all(isinstance(c, (int, float)) for c in v)
        or not v[0] < v[1]
    ):
        raise ManifestError(path, None, name, f"must be [min, max] numbers with min < max, got {v!r}")
    return (float(v[0]), float(v[1]))


def load_dataset_info(root) -> dict | None:
    """Read `dataset.json` of a dataset folder; None if absent. Validates x_range / y_range / range."""
    path = Path(root) / DATASET_INFO_NAME
    if not path.is_file():
        return None
    try:
        info = json.loads(path.read_text(encoding="utf-8"))
    except json.JSONDecodeError as e:
        raise ManifestError(path, e.lineno, None, f"invalid JSON ({e.msg})") from None
    if not isinstance(info, dict):
        raise ManifestError(path, None, None, "expected a JSON object")
    if "range" in info and info["range"] not in RANGES:
        raise ManifestError(path, None, "range", f"must be one of {sorted(RANGES)}, got {info['range']!r}")
    default = RANGES[info.get("range", "long")]
    info["x_range"] = _check_range(info.get("x_range", default["x_range"]), path, "x_range")
    info["y_range"] = _check_range(info.get("y_range", default["y_range"]), path, "y_range")
    return info


def dataset_range(root) -> tuple[tuple[float, float], tuple[float, float]] | None:
    """(x_range, y_range) that a dataset folder's `dataset.json` names, or None when there is no dataset.json or
    it names no range (neither `range` nor `x_range` / `y_range`); validated as `load_dataset_info` does."""
    path = Path(root) / DATASET_INFO_NAME
    if not path.is_file():
        return None
    info = load_dataset_info(root)
    raw = json.loads(path.read_text(encoding="utf-8"))
    if not any(k in raw for k in ("range", "x_range", "y_range")):
        return None
    return info["x_range"], info["y_range"]


def write_dataset_info(root, x_range, y_range, range_name: str, generator: str, **extra) -> Path:
    """Write `dataset.json` (frame = the ego frame description)."""
    info = {
        "x_range": list(map(float, x_range)),
        "y_range": list(map(float, y_range)),
        "range": range_name,
        "frame": EGO_FRAME,
        "generator": generator,
        **extra,
    }
    path = Path(root) / DATASET_INFO_NAME
    path.write_text(json.dumps(info, indent=2) + "\n", encoding="utf-8")
    return path


def _resize_nearest(a: np.ndarray, size: tuple[int, int]) -> np.ndarray:
    """Nearest-neighbour (cell-centre) resample of a 2-D array to (H, W)."""
    H, W = size
    h, w = a.shape
    if (h, w) == (H, W):
        return a
    rows = np.minimum(cell_centres(H, 0, h).astype(np.int64), h - 1)  # the source cell under each centre
    cols = np.minimum(cell_centres(W, 0, w).astype(np.int64), w - 1)
    return a[rows[:, None], cols[None, :]]


def drivable_png_to_bev(array, bev_size: tuple[int, int]) -> np.ndarray:
    """Drivable PNG (rows from the front, columns from the left) -> (H, W) uint8 {0, 1} in the BEV layout.

    BEV layout: row r along x from x_range[0] (rear), column c along y from y_range[0] (right). The PNG may
    have any resolution (it covers the same range): an integer multiple of bev_size is averaged per cell
    (drivable if >= half the cell), other sizes are sampled at cell centres (nearest).
    """
    a = np.asarray(array)
    if a.ndim == 3:
        a = a[..., 0]
    if a.ndim != 2:
        raise ValueError(f"drivable mask must be 2-D grayscale, got shape {a.shape}")
    bev = (a[::-1, ::-1] >= 128).astype(np.float32)  # row 0 = rear, column 0 = right
    H, W = int(bev_size[0]), int(bev_size[1])
    h, w = bev.shape
    if h % H == 0 and w % W == 0:  # integer factor: a cell is drivable if at least half its area is
        bev = bev.reshape(H, h // H, W, w // W).mean(axis=(1, 3))
        return (bev >= 0.5).astype(np.uint8)
    return (_resize_nearest(bev, (H, W)) >= 0.5).astype(np.uint8)


def bev_to_drivable_png(bev) -> np.ndarray:
    """(H, W) BEV mask (nonzero = drivable; row 0 rear, column 0 right) -> uint8 PNG array (0/255, forward up)."""
    b = np.asarray(bev)
    if b.ndim != 2:
        raise ValueError(f"BEV mask must be 2-D, got shape {b.shape}")
    return np.where(b[::-1, ::-1] > 0, 255, 0).astype(np.uint8)


def sample_image_paths(root, sample: ManifestSample) -> list[Path]:
    """Absolute image paths of a sample, in CAMERA_ORDER (relative paths resolve against the dataset folder)."""
    root = Path(root)
    out = []
    for cam in CAMERA_ORDER:
        p = Path(sample.images[cam])
        out.append(p if p.is_absolute() else root / p)
    return out


def sample_mask_path(root, sample: ManifestSample) -> Path | None:
    if not sample.drivable_mask:
        return None
    p = Path(sample.drivable_mask)
    return p if p.is_absolute() else Path(root) / p


__all__ = [
    "DATASET_INFO_NAME",
    "MANIFEST_NAME",
    "RANGES",
    "ManifestError",
    "bev_to_drivable_png",
    "dataset_range",
    "drivable_png_to_bev",
    "load_dataset_info",
    "parse_manifest_line",
    "read_manifest",
    "sample_image_paths",
    "sample_mask_path",
    "sample_to_json",
    "write_dataset_info",
    "write_manifest",
]
