"""`scalablemap export`: write the network as ONNX or a torch.export ExportedProgram (docs/export.md).

    scalablemap export --checkpoint embedded --format onnx --out nano.onnx [--batch 1|dynamic] [--opset 18]
    scalablemap export --checkpoint random --preset paper-r50-long --format exported-program --out r50.pt2

The graph takes preprocessed images and ego->image matrices (nuScenes ego frame: x forward, y left, z up, metres)
and returns the raw head outputs; post-processing stays in the project. `--checkpoint` is a .safetensors file
(its own config wins; a different --preset is an error), `embedded` (the nano weights in the package) or `random`
(an untrained random init of --preset with --seed: for exporting and timing a preset without trained weights).
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import sys
from pathlib import Path

from scalablemap.console import error_line

log = logging.getLogger("scalablemap.model.export")


def add_arguments(parser: argparse.ArgumentParser) -> None:
    from scalablemap.model.config import PRESETS
    from scalablemap.model.export import BATCH_MODES, DEFAULT_OPSET, FORMATS

    parser.add_argument(
        "--checkpoint",
        required=True,
        help="a .safetensors checkpoint, 'embedded' (the packaged nano weights) or 'random' (untrained init)",
    )
    parser.add_argument("--preset", choices=sorted(PRESETS), default=None, help="preset (with --checkpoint random)")
    parser.add_argument("--format", dest="fmt", choices=FORMATS, required=True, help="onnx | exported-program")
    parser.add_argument("--out", required=True, help="the file to write (.onnx or .pt2)")
    parser.add_argument("--batch", choices=BATCH_MODES, default="1", help="1 (static, default) | dynamic")
    parser.add_argument(
        "--opset", type=int, default=DEFAULT_OPSET, help=f"ONNX opset, 16 to 20 (default {DEFAULT_OPSET})"
    )
    parser.add_argument("--seed", type=int, default=0, help="random-init seed for --checkpoint random (default 0)")


def load_for_export(checkpoint: str, preset: str | None, seed: int = 0):
    """(model, cfg, checkpoint_sha256 or None) for `--checkpoint` (a path, 'embedded' or 'random').

    Raises ValueError with a sentence naming the option when the checkpoint cannot be used."""
    import torch

    from scalablemap.model import checkpoint as ckpt
    from scalablemap.model.config import get_preset

    if checkpoint == "random":
        from scalablemap.model.network import ScalableMap

        cfg = get_preset(preset or "nano")
        torch.manual_seed(seed)
        return ScalableMap(cfg).eval(), cfg, None
    if checkpoint == "embedded":
        path = ckpt.default_checkpoint_path()
        if path is None or not Path(path).is_file():
            raise ValueError("--checkpoint embedded: this install has no embedded nano checkpoint")
    else:
        path = Path(checkpoint)
        if not path.is_file():
            what = "is a folder" if path.is_dir() else "does not exist"
            raise ValueError(f"--checkpoint {path} {what}; give a .safetensors file, 'embedded' or 'random'")
    try:
        model, cfg, _meta = ckpt.load_checkpoint(path, map_location="cpu")
    except Exception as e:  # a truncated or foreign file: say which and why
        raise ValueError(f"--checkpoint {path}: not a loadable checkpoint ({type(e).__name__}: {e})") from None
    if preset is not None and preset != cfg.name:
        raise ValueError(f"--preset {preset} disagrees with the checkpoint {path}, which holds preset {cfg.name!r}")
    return model.eval(), cfg, ckpt.file_sha256(path)


def _out_problem(out: Path) -> str | None:
    parent = out.resolve().parent
    if out.is_dir():
        return f"--out {out} is a folder; give a file name"
    if not parent.is_dir():
        return f"--out {out}: the folder {parent} does not exist"
    if not os.access(parent, os.W_OK):
        return f"--out {out}: the folder {parent} is not writable"
    return None


def main(args: argparse.Namespace) -> int:
    from scalablemap._extras import MissingDependency, require
    from scalablemap.model.export import OPSETS

    out = Path(args.out)
    problem = _out_problem(out)
    if args.opset not in OPSETS:
        problem = f"--opset {args.opset}: give {OPSETS[0]} to {OPSETS[-1]} (GridSample needs 16; 20 is the newest)"
    if problem:
        print(error_line("export", problem), file=sys.stderr)
        return 2
    try:
        if args.fmt == "onnx":
            require("onnx", extra="onnx", what="scalablemap export --format onnx")
        model, cfg, sha = load_for_export(args.checkpoint, args.preset, args.seed)
    except MissingDependency as e:
        print(error_line("export", str(e)), file=sys.stderr)
        return 2
    except ValueError as e:
        print(error_line("export", str(e)), file=sys.stderr)
        return 2
    from scalablemap.model.export import export_onnx, export_program, read_metadata

    try:
        if args.fmt == "onnx":
            export_onnx(model, cfg, out, sha, batch=args.batch, opset=args.opset)
        else:
            export_program(model, cfg, out, sha, batch=args.batch)
    except OSError as e:
        print(error_line("export", f"cannot write --out {out}: {e}"), file=sys.stderr)
        return 2
    meta = read_metadata(out)
    summary = {k.removeprefix("scalablemap."): v for k, v in meta.items() if k != "scalablemap.config"}
    print(json.dumps({"out": str(out), "bytes": out.stat().st_size, **summary}, indent=2))
    return 0


__all__ = ["add_arguments", "load_for_export", "main"]
