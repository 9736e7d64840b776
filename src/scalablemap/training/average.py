"""A weight-space average of a fine-tuned checkpoint and the checkpoint it started from.

    python -m scalablemap.training.average --tuned runs/nano-h/model_ema_final.safetensors \
        --start embedded --alpha 0.5 --out runs/nano-h/average.safetensors

Each floating-point tensor becomes `alpha * tuned + (1 - alpha) * start` (integer buffers, the BatchNorm
counters, are the tuned ones). Fine-tuning on a new kind of scene (here: rich synthetic scenes) moves the weights
away from what they did well before; a point on the straight line between the two often keeps most of both (the
"WiSE-FT" observation for fine-tuned image models). `alpha` is chosen on a validation set, never on the held-out
one. The result carries the tuned checkpoint's model card with a `note` on its last run saying how it was made;
its held-out results are dropped (they measured other weights: `scalablemap eval --record` adds new ones), and
its `training_data` also names the start's data (the average learned from both).
Both checkpoints must be of the same network (their training recipes, `optim` and `augment`, may differ;
the result keeps the tuned one's).
"""

from __future__ import annotations

import argparse
import sys

import torch

from scalablemap.model.card import lineage_data, read_card
from scalablemap.model.checkpoint import CheckpointError, checkpoint_argument, load_checkpoint, save_checkpoint
from scalablemap.training.card import init_label

RECIPE_FIELDS = ("optim", "augment")  # how a checkpoint was trained, not what the network is


def _network(cfg) -> dict:
    return {k: v for k, v in cfg.to_dict().items() if k not in RECIPE_FIELDS}


def average(tuned: str, start: str, alpha: float, out: str, dtype: torch.dtype = torch.float16) -> str:
    """Write the average to `out`; raises CheckpointError for checkpoints that do not fit each other."""
    if not 0.0 <= alpha <= 1.0:
        raise CheckpointError(f"--alpha {alpha}: must be in [0, 1] (1 = the tuned weights, 0 = the start)")
    m_tuned, cfg, meta = load_checkpoint(tuned)
    m_start, cfg_start, _ = load_checkpoint(start)
    if _network(cfg_start) != _network(cfg):
        raise CheckpointError(f"{start}: its network differs from {tuned}'s; only checkpoints of one network average")
    a, b = m_tuned.state_dict(), m_start.state_dict()
    mixed = {k: alpha * v + (1.0 - alpha) * b[k] if v.is_floating_point() else v for k, v in a.items()}
    m_tuned.load_state_dict(mixed)
    card = read_card(tuned)
    if card is not None:
        runs = card["training"]["runs"]
        runs[-1]["note"] = (
            f"weights: {alpha:g} x this run's result + {1.0 - alpha:g} x {init_label(start)} "
            "(a weight-space average, python -m scalablemap.training.average)"
        )
        card["heldout"] = []
        start_card = read_card(start)
        if start_card is not None:
            card["training_data"] = lineage_data(start_card["training_data"], card["training_data"])
    meta = {**{k: str(v) for k, v in meta.items()}, "average_alpha": f"{alpha:g}"}
    save_checkpoint(out, m_tuned, cfg, meta=meta, dtype=dtype, card=card)
    return out


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python -m scalablemap.training.average", description=__doc__.split("\n\n")[0])
    p.add_argument("--tuned", required=True, help="the fine-tuned checkpoint")
    p.add_argument("--start", required=True, help="the checkpoint it started from (`embedded`: the packaged one)")
    p.add_argument("--alpha", type=float, required=True, help="weight of --tuned, 0 to 1")
    p.add_argument("--out", required=True)
    p.add_argument("--save-dtype", choices=("float32", "float16"), default="float16")
    args = p.parse_args(argv)
    try:
        tuned, start = checkpoint_argument(args.tuned), checkpoint_argument(args.start)
        average(str(tuned), str(start), args.alpha, args.out, getattr(torch, args.save_dtype))
    except CheckpointError as e:
        print(f"{p.prog}: {e}", file=sys.stderr)
        return 2
    print(f"wrote {args.out} (alpha {args.alpha:g})")
    return 0


if __name__ == "__main__":
    sys.exit(main())
