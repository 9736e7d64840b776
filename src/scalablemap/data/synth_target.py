"""What `scalablemap synth --out DIR` may do to DIR: start a dataset, extend one, or (with --overwrite) replace one.

A run never shrinks, reseeds or duplicates an existing dataset silently. Without `--overwrite` it may only
write into a new or empty folder, or extend the synthetic dataset already there: the same seed, range, image
size, jitter, scene style and effects, and a `--start` at or after the next free index (a gap is allowed: it is
how a run goes on after a sample that failed). Anything else is refused with a sentence that names the folder, what it holds and
what to do. `--overwrite` removes the dataset's own files (images, masks, previews, manifest, dataset.json)
before writing, so no image of the old dataset is left behind; a folder that holds no dataset is never cleared.
"""

from __future__ import annotations

import json
import re
import shutil
from dataclasses import dataclass
from pathlib import Path

from scalablemap.data.manifest import DATASET_INFO_NAME
from scalablemap.formats.manifest import MANIFEST_NAME

GENERATOR = "scalablemap.synth"
# the files and folders a synthetic dataset consists of (what --overwrite removes)
DATASET_ENTRIES = ("samples", "masks", "preview", MANIFEST_NAME, MANIFEST_NAME + ".tmp", DATASET_INFO_NAME)
_SYNTH_ID = re.compile(r"^synth-(-?\d+)-(\d+)$")


class TargetError(ValueError):
    """The output folder cannot take this run; the message is a sentence naming the folder and what to do."""


@dataclass(frozen=True)
class ExistingDataset:
    """A synthetic dataset found in the output folder."""

    folder: Path
    info: dict  # dataset.json
    indices: list[int]  # the sample indices in manifest.jsonl, in file order

    @property
    def next_index(self) -> int:
        return max(self.indices) + 1 if self.indices else 0

    def describe(self) -> str:
        seed = self.info.get("seed")
        if not self.indices:
            return f"a synthetic dataset of seed {seed} with no samples yet"
        return (
            f"{len(self.indices)} synthetic samples of seed {seed} (indices {min(self.indices)}..{max(self.indices)})"
        )


def _manifest_indices(folder: Path) -> list[int] | None:
    """Sample indices of a synthetic manifest; None when some line is not a synthetic sample."""
    path = folder / MANIFEST_NAME
    if not path.is_file():
        return []
    out = []
    with path.open("r", encoding="utf-8") as fh:
        for line_no, text in enumerate(fh, start=1):
            if not text.strip():
                continue
            try:
                sid = json.loads(text).get("sample_id")
            except (ValueError, AttributeError):
                raise TargetError(
                    f"--out {folder}: line {line_no} of {path.name} is not a JSON object; the dataset is damaged: "
                    "repair it, write to a new folder, or pass --overwrite to replace it"
                ) from None
            m = _SYNTH_ID.match(sid) if isinstance(sid, str) else None
            if m is None:
                return None
            out.append(int(m.group(2)))
    return out


def _read_info(folder: Path) -> dict | None:
    path = folder / DATASET_INFO_NAME
    if not path.is_file():
        return None
    try:
        info = json.loads(path.read_text(encoding="utf-8"))
    except ValueError:
        return None
    return info if isinstance(info, dict) else None


def existing_dataset(folder) -> ExistingDataset | None:
    """The synthetic dataset in `folder`, or None when there is none (a missing or empty folder, or other files:
    `check_target` tells those apart)."""
    folder = Path(folder)
    info = _read_info(folder)
    if info is None or info.get("generator") != GENERATOR:
        return None
    indices = _manifest_indices(folder)
    if indices is None:
        return None
    return ExistingDataset(folder, info, indices)


def _mismatches(info: dict, wanted: dict) -> list[str]:
    """The settings of this run that differ from the dataset's (keys that dataset.json records)."""
    names = {"seed": "--seed", "range": "--range", "image_size": "--image-size", "jitter": "--jitter"}
    out = []
    # the style and effects: a dataset.json without them is a clean dataset (written before styles existed)
    have_style, have_fx = info.get("scene_style", "clean"), list(info.get("effects", []))
    if have_style != wanted["scene_style"]:
        out.append(f"--scene-style {wanted['scene_style']} (the dataset has {have_style})")
    elif have_fx != list(wanted["effects"]):
        want = ",".join(wanted["effects"]) or "none"
        out.append(f"--effects {want} (the dataset has {','.join(have_fx) or 'none'})")
    for key, flag, default in (("rendered_from_row", "--preset", 0), ("supersample", "--supersample", 1)):
        if key in wanted and info.get(key, default) != wanted[key]:
            out.append(f"{flag}: {key} {wanted[key]} (the dataset has {info.get(key, default)})")
    for key, flag in names.items():
        if key in info and info[key] != wanted[key]:
            have = "x".join(map(str, info[key])) if key == "image_size" else info[key]
            want = "x".join(map(str, wanted[key])) if key == "image_size" else wanted[key]
            out.append(f"{flag} {want} (the dataset has {have})")
    return out


def _check_foreign(folder: Path, overwrite: bool) -> str:
    """A non-empty folder that holds no synthetic dataset: replace only a dataset, never unknown files."""
    is_dataset = (folder / MANIFEST_NAME).is_file() or (folder / DATASET_INFO_NAME).is_file()
    if overwrite and is_dataset:
        return "replace"
    names = sorted(p.name for p in folder.iterdir())
    shown = ", ".join(names[:3]) + (", ..." if len(names) > 3 else "")
    if is_dataset:
        raise TargetError(
            f"--out {folder} already holds a dataset that `scalablemap synth` did not write ({shown}); "
            "write to a new folder, or pass --overwrite to replace it"
        )
    raise TargetError(
        f"--out {folder} is not empty and holds no dataset ({shown}); choose a new or empty folder "
        "(--overwrite replaces only a dataset)"
    )


def check_target(
    folder,
    *,
    seed: int,
    start: int,
    range_name: str,
    image_size,
    jitter: bool,
    overwrite: bool,
    scene_style: str = "clean",
    effects=(),
    rendered_from_row: int = 0,
    supersample: int = 1,
) -> str:
    """What this run does to `folder`: "new", "extend" or "replace" (only with overwrite); TargetError otherwise.
    `scene_style` and `effects` (the resolved families) must match the dataset's too, and so must the render
    (`rendered_from_row`, `supersample`: synth_render.RenderView)."""
    folder = Path(folder)
    if folder.exists() and not folder.is_dir():
        raise TargetError(f"--out {folder} is a file, not a folder; choose a folder for the dataset")
    above = next((p for p in folder.absolute().parents if p.exists()), None)
    if above is not None and not above.is_dir():
        raise TargetError(f"--out {folder}: {above} is a file, so the folder cannot be made there")
    if not folder.exists() or not any(folder.iterdir()):
        return "new"
    ds = existing_dataset(folder)
    if ds is None:
        return _check_foreign(folder, overwrite)
    if overwrite:
        return "replace"
    seed_flag = f"--seed {ds.info.get('seed')} " if "seed" in ds.info else ""
    extend = f"to extend it use {seed_flag}--start {ds.next_index}"
    wanted = {"seed": seed, "range": range_name, "image_size": list(image_size), "jitter": bool(jitter),
              "scene_style": scene_style, "effects": list(effects), "rendered_from_row": int(rendered_from_row),
              "supersample": int(supersample)}  # fmt: skip
    bad = _mismatches(ds.info, wanted)
    if bad:
        raise TargetError(
            f"--out {folder} already holds {ds.describe()}, and this run's {'; '.join(bad)} would mix datasets; "
            f"{extend} and the dataset's settings, write to a new folder, or pass --overwrite to replace it"
        )
    if start < ds.next_index:
        what = "would write their samples again" if start > 0 else "would rewrite it from index 0"
        raise TargetError(
            f"--out {folder} already holds {ds.describe()}; --start {start} {what}; "
            f"{extend}, or pass --overwrite to replace the dataset"
        )
    return "extend"


def clear_dataset(folder) -> None:
    """Remove a dataset's own files and folders (DATASET_ENTRIES) from `folder`; other files stay."""
    folder = Path(folder)
    for name in DATASET_ENTRIES:
        p = folder / name
        if p.is_dir() and not p.is_symlink():
            shutil.rmtree(p)
        elif p.exists() or p.is_symlink():
            p.unlink()


__all__ = [
    "DATASET_ENTRIES",
    "GENERATOR",
    "ExistingDataset",
    "TargetError",
    "check_target",
    "clear_dataset",
    "existing_dataset",
]
