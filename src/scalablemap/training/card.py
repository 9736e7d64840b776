"""What `scalablemap train` writes into the model card of every checkpoint it saves (the card's schema and
constructors are `scalablemap.model.card`'s).

The card of a run's weights: the data (what its dataset folder's dataset.json says about itself, and the sample
count), this run's record (steps so far, seed, warm-start source, precision, EMA decay of these weights, global
batch, processes, learning rate, warm-up iterations, photometric jitter and GridMask on or off, ImageNet backbone
weights with their source and licence, wall time across
resumes, torch version, machine, date) after the runs of the
--init checkpoint's own card, so a chain of warm starts keeps its whole history. Held-out results are not carried
over from --init: they measured other weights (`scalablemap eval --record` adds new ones).
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from pathlib import Path

log = logging.getLogger("scalablemap.training")


@dataclass
class CardBase:
    """What a run's cards share, fixed at set-up: the data, the --init card and label, the run's settings."""

    preset: str
    data: dict
    prior: dict | None
    init: str | None
    settings: dict


def init_label(path: str | None) -> str | None:
    """'<file name> (sha256 <first 16>)', with 'embedded' for the checkpoint inside the package."""
    if path is None:
        return None
    from scalablemap.model.checkpoint import default_checkpoint_path, file_sha256

    default = default_checkpoint_path()
    embedded = default is not None and Path(path).resolve() == default.resolve()
    return f"{'embedded ' if embedded else ''}{Path(path).name} (sha256 {file_sha256(path)[:16]})"


def _init_card(path: str | None) -> dict | None:
    """The --init checkpoint's card; a missing or malformed one starts the history afresh (with a WARNING)."""
    if path is None:
        return None
    from scalablemap.model.card import card_for_display

    card, problem = card_for_display(path)
    if problem:
        log.warning("--init %s: its model card is not usable (%s); the new card starts its history here", path, problem)
    return card


def card_base(cfg, opts, sizes: list[int], batch_per_process: int, world: int, amp: bool) -> CardBase:
    """Read once at set-up (a bad dataset.json is a ValueError naming it, before any step); `sizes`: the samples
    of each --data folder, in order."""
    import torch

    from scalablemap.data.manifest import load_dataset_info
    from scalablemap.model.card import data_description, machine_description, mixed_description
    from scalablemap.training.loop import data_folders

    parts = [data_description(load_dataset_info(f), n, f) for f, n in zip(data_folders(opts.data), sizes)]
    data = parts[0] if len(parts) == 1 else mixed_description(parts)
    samples = sum(sizes)
    precision = "bf16 autocast" if amp else {"fp64": "fp64"}.get(opts.precision, "fp32")
    settings = {
        "samples": int(samples),
        "seed": int(opts.seed),
        "precision": precision,
        "batch_size": int(batch_per_process * world),
        "processes": int(world),
        "lr": float(cfg.optim.lr),
        "warmup_iters": int(cfg.optim.warmup_iters),
        "photometric": bool(cfg.augment.photometric),
        "grid_mask": bool(cfg.augment.grid_mask),
        "torch": torch.__version__,
        "machine": machine_description(opts.device),
    }
    if opts.backbone_weights:
        settings["backbone_weights"] = backbone_weights_description(cfg.backbone, opts.backbone_weights)
    return CardBase(cfg.name, data, _init_card(opts.init), init_label(opts.init), settings)


def backbone_weights_description(arch: str, path: str) -> dict:
    """The run record's `backbone_weights`: the file (name, sha256) and, for the ImageNet file of an installed
    weights package (`--backbone-weights imagenet`), where it comes from and under which licence."""
    from scalablemap.model.backbone import imagenet_source, imagenet_weights_path
    from scalablemap.model.checkpoint import file_sha256

    out = {"file": Path(path).name, "sha256": file_sha256(path)[:16]}
    src = imagenet_source(arch)
    if src is not None:
        try:
            shipped = imagenet_weights_path(arch).resolve() == Path(path).resolve()
        except (ValueError, ModuleNotFoundError):
            shipped = False
        if shipped:
            out.update(source=f"PyPI package {src['package']}", licence=src["licence"], origin=src["origin"])
    return out


def run_card(base: CardBase, step: int, wall_time_s: float, ema: float | None = None) -> dict:
    """The card of the weights at `step` (`ema`: the decay, for the weight average's checkpoints)."""
    from scalablemap.model.card import continued_card, today

    run = {
        "steps": int(step),
        **base.settings,
        "init": base.init,
        "ema": ema,
        "wall_time_s": round(float(wall_time_s), 1),
        "date": today(),
    }
    return continued_card(base.prior, base.preset, base.data, run)


__all__ = ["CardBase", "backbone_weights_description", "card_base", "run_card"]
