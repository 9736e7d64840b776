"""`scalablemap eval`: chamfer-distance AP (MapTR / ScalableMap protocol) of a prediction file or a checkpoint.

    scalablemap eval --data DIR --predictions preds.jsonl [--json metrics.json]
    scalablemap eval --data DIR --predictions labels/          (a `scalablemap label` folder, ego or WGS 84)
    scalablemap eval --data DIR --checkpoint model.safetensors [--save-predictions preds.jsonl] [--per-query]
    scalablemap eval --data DIR --onnx nano-int8.onnx --backend onnxruntime|openvino   (an exported graph)
    scalablemap eval --data DIR --checkpoint model.safetensors --record [--out copy.safetensors]
    scalablemap eval --data CLEAN RICH --checkpoint model.safetensors [--json metrics.json]   (one table per set)

Every score is a fraction in [0, 1] (the table, --json and the docs alike). A sample of the dataset without a
prediction is an error (the count is reported) unless `--allow-missing`, which scores only the samples that
have predictions and says how many were left out.

GT comes from DIR/manifest.jsonl (every sample needs `vectors`). The evaluation range is, first found:
`--range`, DIR/dataset.json (x_range, y_range), the checkpoint's config, the long range (x +-60 m, y +-15 m).
Torch is imported only for `--checkpoint` and `--onnx`.

Elements scored with `--checkpoint`: by default the MapTR evaluation protocol, the top k over query x class
(one query may be scored twice, under two categories: it hedges for mAP), which is what published mAPs use;
`--per-query` scores the service's answer instead (each query once, its best category; `PostProcess` mode
"per_query"). `--predictions` scores the elements given (a label folder holds the service's answers). `--record` adds the result to the checkpoint's model card
(`scalablemap.evaluation.record`: header only, tensor bytes unchanged; the packaged checkpoint only into an
`--out` copy).
"""

from __future__ import annotations

import sys

from scalablemap.console import usage_error
from scalablemap.evaluation.scoring import (
    EvalError,
    format_table,
    json_doc,
    load_ground_truth,
    parse_range,
    record_result,
    run,
    write_json,
)

# ----------------------------------------------------------------------------------------------------------------
# command
# ----------------------------------------------------------------------------------------------------------------


def add_arguments(parser) -> None:
    parser.add_argument(
        "--data",
        required=True,
        action="extend",
        nargs="+",
        metavar="DIR",
        help="dataset folder with manifest.jsonl (GT vectors); several (--data A B, or --data A --data B) with "
        "--checkpoint: a table per folder, and mAP ratios to the first in --json",
    )
    src = parser.add_mutually_exclusive_group(required=True)
    src.add_argument(
        "--checkpoint",
        help="run this checkpoint (.safetensors, or `embedded` for the default one inside the package) over the "
        "dataset (needs torch)",
    )
    src.add_argument(
        "--onnx",
        help="run this exported graph (fp32 or int8, `scalablemap export`; its metadata gives the config) on "
        "--backend over the dataset",
    )
    src.add_argument(
        "--predictions",
        help="predictions: a label folder written by `scalablemap label` (either engine, ego or WGS 84), a JSONL "
        "file (elements lines or the service's FeatureCollections) or GeoJSON documents concatenated in one file",
    )
    parser.add_argument(
        "--allow-missing",
        action="store_true",
        help="--predictions: score only the samples that have a prediction (default: a missing one is an error)",
    )
    parser.add_argument("--json", dest="json_out", help="write the metrics as JSON to this file")
    parser.add_argument(
        "--range",
        help="evaluation patch: long (x +-60 m), regular (x +-30 m) or x0,x1,y0,y1 "
        "(default: dataset.json, then the checkpoint's config, then long)",
    )
    parser.add_argument("--batch-size", type=int, default=1, help="--checkpoint: batch size (default 1)")
    parser.add_argument("--device", default="cpu", help="--checkpoint: torch device (default cpu)")
    _add_graph_arguments(parser)
    parser.add_argument("--score-threshold", type=float, help="--checkpoint: override the config's score threshold")
    parser.add_argument("--save-predictions", help="--checkpoint: also write the predictions (JSONL)")
    parser.add_argument(
        "--per-query",
        action="store_true",
        help="--checkpoint: score the service's answer (each query once, its best category) instead of the top "
        "k over query x class (the MapTR protocol, default)",
    )
    parser.add_argument(
        "--record",
        action="store_true",
        help="--checkpoint: add the result to the checkpoint's model card (only its header is rewritten; the "
        "tensor bytes stay as they are)",
    )
    parser.add_argument(
        "--out",
        help="--record: write the checkpoint with the updated card here instead of rewriting --checkpoint (needed "
        "for the packaged checkpoint, `embedded`)",
    )


def _add_graph_arguments(parser) -> None:
    parser.add_argument(
        "--backend", choices=("onnxruntime", "openvino"), default="onnxruntime", help="--onnx: the engine"
    )
    parser.add_argument(
        "--openvino-precision",
        choices=("f32", "bf16"),
        default="f32",
        help="--onnx --backend openvino: the float parts' inference precision (bf16 needs AVX512_BF16 or AMX)",
    )


def main(args) -> int:
    folders = args.data if isinstance(args.data, list) else [args.data]
    if len(folders) > 1:
        from scalablemap.evaluation.several import main_several

        return main_several(args, folders)
    args.data = folders[0]
    try:
        result = run(args)
    except (EvalError, ValueError, OSError) as e:
        return usage_error("eval", str(e))
    sys.stdout.write(format_table(result) + "\n")
    if getattr(args, "record", False) and record_result(args, result) is None:
        return 2
    if args.json_out:
        write_json(args.json_out, json_doc(result))
    return 0


__all__ = ["EvalError", "add_arguments", "format_table", "load_ground_truth", "main", "parse_range", "run"]
