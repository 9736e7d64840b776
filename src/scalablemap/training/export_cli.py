"""`scalablemap export`: write the network as ONNX or a torch.export ExportedProgram (docs/export.md).

    scalablemap export --checkpoint embedded --format onnx --out nano.onnx [--batch 1|dynamic] [--opset 18]
    scalablemap export --checkpoint random --preset paper-r50-long --format exported-program --out r50.pt2
    scalablemap export --checkpoint embedded --format onnx --quantize int8 --calibration DATA --out nano-int8.onnx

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
    _add_quantize_arguments(parser)


def _add_quantize_arguments(parser: argparse.ArgumentParser) -> None:
    from scalablemap.model.quantize import DEFAULT_QUANTIZER, DEFAULT_SCOPE, QUANTIZERS, SCOPES

    q = parser.add_argument_group("int8 (the [quantize] extra; docs/export.md)")
    q.add_argument("--quantize", choices=("int8",), help="write a QDQ int8 graph calibrated on --calibration")
    q.add_argument(
        "--calibration",
        nargs="+",
        metavar="DIR",
        help="dataset folder(s) as `scalablemap synth` writes them (manifest.jsonl); their scenes in turn",
    )
    q.add_argument("--calibration-scenes", type=int, default=300, help="most calibration scenes read (default 300)")
    q.add_argument("--quantizer", choices=QUANTIZERS, default=DEFAULT_QUANTIZER, help=f"default {DEFAULT_QUANTIZER}")
    q.add_argument(
        "--quantize-scope",
        choices=sorted(SCOPES),
        default=DEFAULT_SCOPE,
        help=f"which convolutions / linear layers go int8 (default {DEFAULT_SCOPE}; the sampling path never)",
    )
    q.add_argument(
        "--full-range",
        dest="reduce_range",
        action="store_false",
        help="8-bit weights; the default is 7-bit (reduce range): without VNNI (AVX2 only) the uint8 x int8 "
        "products saturate their int16 sums, which moved elements by up to 1.3 m here; 7-bit does not overflow",
    )
    q.add_argument(
        "--symmetric-activations",
        action="store_true",
        help="int8 activations with zero point 0 (what TensorRT takes; default uint8 for the CPU backends)",
    )


def _out_problem(out: Path) -> str | None:
    parent = out.resolve().parent
    if out.is_dir():
        return f"--out {out} is a folder; give a file name"
    if not parent.is_dir():
        return f"--out {out}: the folder {parent} does not exist"
    if not os.access(parent, os.W_OK):
        return f"--out {out}: the folder {parent} is not writable"
    return None


def _quantize_problem(args) -> str | None:
    """What is wrong with the --quantize options (before any work), or None."""
    if not args.quantize:
        given = (("--calibration", args.calibration), ("--full-range", not args.reduce_range))
        extra = [f for f, v in (*given, ("--symmetric-activations", args.symmetric_activations)) if v]
        return f"{', '.join(extra)} only applies with --quantize int8" if extra else None
    if args.fmt != "onnx":
        return f"--quantize int8 writes a QDQ ONNX graph: give --format onnx, not --format {args.fmt}"
    if args.checkpoint == "random":
        return (
            "--quantize int8 needs trained weights: --checkpoint random is an untrained init, whose calibration "
            "ranges would describe no served model; give a .safetensors file or 'embedded'"
        )
    if not args.calibration:
        return "--quantize int8 needs --calibration DIR: a dataset folder of scenes (`scalablemap synth --out DIR`)"
    if args.calibration_scenes < 1:
        return f"--calibration-scenes {args.calibration_scenes}: give a positive count"
    if args.quantizer == "nncf" and (not args.reduce_range or args.symmetric_activations):
        return "--full-range and --symmetric-activations are options of --quantizer onnxruntime"
    return None


def _calibration(args, cfg):
    from scalablemap.data.calibration import read_calibration
    from scalablemap.model.quantize import RECOMMENDED_CALIBRATION_SCENES

    calib = read_calibration(args.calibration, cfg, max_scenes=args.calibration_scenes)
    if calib.scenes < RECOMMENDED_CALIBRATION_SCENES:
        log.warning(
            "calibrating on %d scenes; about %d of the served styles is the goal",
            calib.scenes,
            RECOMMENDED_CALIBRATION_SCENES,
        )
    return calib


def _write(args, model, cfg, sha, out: Path, calib) -> None:
    """The export itself; with a calibration set, the fp32 graph goes to a temporary file beside `out` first."""
    from scalablemap.model.export import export_onnx, export_program

    if args.fmt != "onnx":
        export_program(model, cfg, out, sha, batch=args.batch)
        return
    if calib is None:
        export_onnx(model, cfg, out, sha, batch=args.batch, opset=args.opset)
        return
    from scalablemap.model.quantize import quantize_onnx

    fp32 = out.with_name(f".{out.name}.{os.getpid()}.fp32.onnx")
    try:
        export_onnx(model, cfg, fp32, sha, batch=args.batch, opset=args.opset)
        quantize_onnx(
            fp32, out, calib, args.quantizer, args.quantize_scope, args.reduce_range, args.symmetric_activations
        )
    finally:
        fp32.unlink(missing_ok=True)


def main(args: argparse.Namespace) -> int:
    from scalablemap._extras import MissingDependency, require
    from scalablemap.model.export import OPSETS, load_for_export

    out = Path(args.out)
    problem = _out_problem(out)
    if args.opset not in OPSETS:
        problem = f"--opset {args.opset}: give {OPSETS[0]} to {OPSETS[-1]} (GridSample needs 16; 20 is the newest)"
    problem = problem or _quantize_problem(args)
    if problem:
        print(error_line("export", problem), file=sys.stderr)
        return 2
    from scalablemap.model.quantize import CalibrationError

    try:
        if args.fmt == "onnx":
            require("onnx", extra="onnx", what="scalablemap export --format onnx")
        if args.quantize:
            from scalablemap.model.quantize import require_quantizer

            require_quantizer(args.quantizer)
        model, cfg, sha = load_for_export(args.checkpoint, args.preset, args.seed)
        calib = _calibration(args, cfg) if args.quantize else None
    except (MissingDependency, ValueError, CalibrationError) as e:
        print(error_line("export", str(e)), file=sys.stderr)
        return 2
    from scalablemap.model.export import read_metadata

    try:
        _write(args, model, cfg, sha, out, calib)
    except OSError as e:
        print(error_line("export", f"cannot write --out {out}: {e}"), file=sys.stderr)
        return 2
    meta = read_metadata(out)
    summary = {k.removeprefix("scalablemap."): v for k, v in meta.items() if k != "scalablemap.config"}
    print(json.dumps({"out": str(out), "bytes": out.stat().st_size, **summary}, indent=2))
    return 0


__all__ = ["add_arguments", "main"]
