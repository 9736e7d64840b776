"""Calibration sets for int8 exports (`scalablemap export --quantize int8 --calibration DIR`): dataset folders
read through `MapDataset`, as training and evaluation read them, into `scalablemap.model.quantize.CalibrationSet`.

The data layer owns dataset folders (their manifest, dataset.json, the range and render-size checks); the model
layer's quantizer only sees the prepared arrays and the digest.
"""

from __future__ import annotations

import hashlib
from pathlib import Path

from scalablemap.model.quantize import (
    MIN_CALIBRATION_SCENES,
    RECOMMENDED_CALIBRATION_SCENES,
    CalibrationError,
    CalibrationSet,
)


def _dataset_problem(root: Path) -> str | None:
    from scalablemap.formats.manifest import MANIFEST_NAME

    if not root.exists():
        return f"--calibration {root} does not exist"
    if not root.is_dir():
        return f"--calibration {root} is a file, not a dataset folder (one written by `scalablemap synth`)"
    if not (root / MANIFEST_NAME).is_file():
        return (
            f"--calibration {root} is not a dataset folder: it has no {MANIFEST_NAME} "
            "(make one with `scalablemap synth --out DIR --samples 200`)"
        )
    return None


def calibration_digest(folders, sample_ids_images) -> str:
    """sha256 over each folder's manifest bytes and, in order, every calibration sample's id and image bytes."""
    from scalablemap.formats.manifest import MANIFEST_NAME

    h = hashlib.sha256()
    for folder in folders:
        h.update((Path(folder) / MANIFEST_NAME).read_bytes())
    for sample_id, paths in sample_ids_images:
        h.update(sample_id.encode())
        for p in paths:
            h.update(Path(p).read_bytes())
    return h.hexdigest()


def read_calibration(folders, cfg, max_scenes: int | None = None, min_scenes: int = MIN_CALIBRATION_SCENES):
    """The CalibrationSet of dataset `folders` (their samples in turn, at most `max_scenes` in all), read through
    `MapDataset` as training and evaluation read them. CalibrationError names a folder that is not a dataset, a
    bad manifest line, or a set with fewer than `min_scenes` scenes."""
    from scalablemap.data.dataset import MapDataset
    from scalablemap.data.manifest import sample_image_paths
    from scalablemap.formats.manifest import ManifestError

    datasets = []
    for folder in folders:
        root = Path(folder)
        problem = _dataset_problem(root)
        if problem:
            raise CalibrationError(problem)
        try:
            datasets.append(MapDataset(root, cfg, augment=False))
        except ManifestError as e:
            raise CalibrationError(f"--calibration {root}: {e}") from None
    picks = _interleave([len(ds) for ds in datasets], max_scenes)
    if len(picks) < min_scenes:
        found = sum(len(ds) for ds in datasets)
        raise CalibrationError(
            f"--calibration {', '.join(map(str, folders))}: {found} scene(s), too few to calibrate on; give at least "
            f"{min_scenes} (about {RECOMMENDED_CALIBRATION_SCENES} of the served styles is the goal)"
        )
    inputs, ids = [], []
    for d, i in picks:
        item = datasets[d][i]
        inputs.append({"imgs": item["images"][None].numpy(), "ego2img": item["ego2img"][None].numpy()})
        ids.append((item["sample_id"], sample_image_paths(datasets[d].root, datasets[d].samples[i])))
    return CalibrationSet(inputs, calibration_digest(folders, ids), tuple(str(f) for f in folders))


def _interleave(sizes: list[int], limit: int | None) -> list[tuple[int, int]]:
    """(dataset, index) pairs taking the folders in turn (so a limit keeps every style), at most `limit`."""
    out = []
    for i in range(max(sizes, default=0)):
        out.extend((d, i) for d, n in enumerate(sizes) if i < n)
    return out[:limit] if limit is not None else out


__all__ = ["calibration_digest", "read_calibration"]
