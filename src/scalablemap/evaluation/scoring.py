"""Scoring one dataset folder as `scalablemap eval` does: the argument checks, the run (a checkpoint over the
dataset, or a prediction file or label folder), the table, the --json document and --record.

`scalablemap.evaluation.cli` (one folder) and `scalablemap.evaluation.several` (`--data A B ...`) both build on
these public names; neither imports the other's internals. Every score is a fraction in [0, 1]; every coordinate
is in the nuScenes ego frame (x forward, y left, metres). Torch is imported only for `--checkpoint`.
"""

from __future__ import annotations

import json
import math
import sys
from pathlib import Path
from typing import Any

from scalablemap.console import usage_error
from scalablemap.data.manifest import RANGES as _DATASET_RANGES
from scalablemap.data.manifest import dataset_range
from scalablemap.formats.manifest import ManifestError, manifest_path, read_manifest
from scalablemap.geometry import CLASSES, EGO_FRAME

RANGES = {name: (r["x_range"], r["y_range"]) for name, r in _DATASET_RANGES.items()}


class EvalError(RuntimeError):
    """A problem with the eval inputs, reported without a traceback."""


# ----------------------------------------------------------------------------------------------------------------
# inputs
# ----------------------------------------------------------------------------------------------------------------


def load_ground_truth(root) -> dict[str, list[dict]]:
    """sample_id -> GT elements ({category, points, closed}) from a dataset folder's manifest (ManifestError names
    the line and field of a bad sample, a repeated id, or a sample without `vectors`)."""
    path = manifest_path(root)
    gts: dict[str, list[dict]] = {}
    for line_no, s in read_manifest(path):
        if s.vectors is None:
            raise ManifestError(path, line_no, "vectors", f"sample {s.sample_id!r} has no GT vectors", s.sample_id)
        gts[s.sample_id] = [{"category": v.category, "points": v.points, "closed": v.closed} for v in s.vectors]
    if not gts:
        raise ManifestError(path, None, None, "no samples")
    return gts


def parse_range(text: str):
    """'long' | 'regular' | 'x0,x1,y0,y1' -> ((x0, x1), (y0, y1))."""
    if text in RANGES:
        return RANGES[text]
    try:
        x0, x1, y0, y1 = (float(v) for v in text.split(","))
    except ValueError:
        raise EvalError(f"--range: expected long, regular or x0,x1,y0,y1, got {text!r}") from None
    if not (x0 < x1 and y0 < y1):
        raise EvalError(f"--range: empty range {text!r}")
    return (x0, x1), (y0, y1)


def resolve_range(args, root: Path, cfg=None):
    """(x_range, y_range, source) by precedence: --range, dataset.json, checkpoint config, long range."""
    if getattr(args, "range", None):
        xr, yr = parse_range(args.range)
        return xr, yr, "--range"
    ds = dataset_range(root)
    if ds is not None:
        return ds[0], ds[1], "dataset.json"
    if cfg is not None:
        return tuple(map(float, cfg.x_range)), tuple(map(float, cfg.y_range)), "checkpoint config"
    xr, yr = RANGES["long"]
    return xr, yr, "default (long range)"


# ----------------------------------------------------------------------------------------------------------------
# running a checkpoint
# ----------------------------------------------------------------------------------------------------------------


ELEMENT_RULES = {
    "topk": "top k over query x class (the MapTR evaluation protocol)",
    "per_query": "one per query, its best category (the service's answer)",
}


def predict_with_checkpoint(
    root: Path, checkpoint: str, device: str, batch_size: int, score_threshold=None, mode: str = "topk"
):
    """Run a checkpoint over the dataset: (cfg, {sample_id: elements}). Post-processing as the official eval:
    the config's score threshold (unless given) with the 0.9 decay when nothing passes, and `mode` "topk" (the
    MapTR rule) or "per_query" (the service's answer; `scalablemap.model.postprocess.MODES`)."""
    from scalablemap.model.checkpoint import load_checkpoint

    model, cfg, _meta = load_checkpoint(checkpoint, map_location=device)
    model = model.to(device).eval()
    forward = lambda x, e: model(x.to(device), e.to(device))  # noqa: E731
    return cfg, predict_with_forward(root, cfg, forward, batch_size, score_threshold, mode)


def predict_with_graph(
    root: Path, onnx: str, backend: str, batch_size: int, score_threshold=None, ov_precision="f32", mode="topk"
):
    """Run an exported graph (fp32 or int8, `scalablemap export`) over the dataset on `backend` (onnxruntime or
    openvino): (cfg, {sample_id: elements}), decoded by the same post-processing as `predict_with_checkpoint`; the
    config is the one the file's metadata carries."""
    from scalablemap.model.config import ModelConfig
    from scalablemap.model.engines import GRAPH_ENGINES, backend_problem
    from scalablemap.model.export import graph_identity_problem, read_metadata

    problem = backend_problem(backend)
    if problem:
        raise EvalError(problem)
    meta = read_metadata(onnx)
    problem = graph_identity_problem(onnx, meta.get("scalablemap.checkpoint_sha256"), meta)
    if problem or "scalablemap.config" not in meta:
        raise EvalError(problem or f"--onnx {onnx}: its metadata holds no config; export it with `scalablemap export`")
    cfg = ModelConfig.from_dict(json.loads(meta["scalablemap.config"]))
    extra = (ov_precision,) if backend == "openvino" else ()
    engine = GRAPH_ENGINES[backend](onnx, None, 1, *extra)
    return cfg, predict_with_forward(root, cfg, engine.forward, batch_size, score_threshold, mode)


def predict_with_forward(root: Path, cfg, forward, batch_size: int, score_threshold=None, mode="topk") -> dict:
    """{sample_id: elements} of `forward(imgs, ego2img) -> the network's output dict` over the dataset."""
    import torch

    from scalablemap.data.dataset import MapDataset, collate_fn
    from scalablemap.model.postprocess import PostProcess

    post = PostProcess(cfg)
    thr = cfg.score_threshold if score_threshold is None else float(score_threshold)
    ds = MapDataset(root, cfg, augment=False)
    preds: dict[str, list[dict]] = {}
    with torch.no_grad():
        for start in range(0, len(ds), batch_size):
            batch = collate_fn([ds[i] for i in range(start, min(start + batch_size, len(ds)))])
            out = forward(batch["images"], batch["ego2img"])
            dets = post(out, score_threshold=thr, decay=True, mode=mode)
            for sid, els in zip(batch["sample_id"], dets):
                preds[sid] = [
                    {
                        "category": e["category"],
                        "score": float(e["score"]),
                        "points": e["points"],
                        "closed": bool(e.get("closed", False)),
                        "query_id": e.get("query_id"),
                    }
                    for e in els
                ]
    return preds


# ----------------------------------------------------------------------------------------------------------------
# output
# ----------------------------------------------------------------------------------------------------------------


def _nan_to_none(obj: Any):
    if isinstance(obj, float) and math.isnan(obj):
        return None
    if isinstance(obj, dict):
        return {k: _nan_to_none(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_nan_to_none(v) for v in obj]
    return obj


def _fmt(v: float) -> str:
    return "   n/a" if v is None or (isinstance(v, float) and math.isnan(v)) else f"{v:6.4f}"


def _samples_line(result: dict) -> str:
    left_out = result.get("samples_without_predictions", 0)
    if not left_out:
        return f"{result['samples']} samples"
    return (
        f"{result['samples']} samples scored; {left_out} of the dataset's {result['samples'] + left_out} had no "
        "prediction and are left out (--allow-missing)"
    )


def format_table(result: dict) -> str:
    """Human-readable summary: AP per class and threshold, mAP and band mAPs, all as fractions in [0, 1]."""
    thr_keys = [str(float(t)) for t in result["thresholds"]]
    head = f"{'class':14s}" + "".join(f"  {'AP@' + k:>8s}" for k in thr_keys) + f"  {'mean':>6s}     #gt   #pred"
    lines = [
        "chamfer-distance AP (fractions, 0 to 1; AP@t: threshold t metres), ScalableMap/MapTR protocol, "
        "ego-centred patch",
        f"frame: {EGO_FRAME['name']} ({EGO_FRAME['axes']['x']} x, {EGO_FRAME['axes']['y']} y, "
        f"{EGO_FRAME['units']}); x {result['x_range']} m, y {result['y_range']} m; {_samples_line(result)}",
        *([f"elements: {result['elements']}"] if result.get("elements") else []),
        head,
        "-" * len(head),
    ]
    for name in CLASSES:
        ap = result["AP"][name]
        lines.append(
            f"{name:14s}"
            + "".join(f"  {_fmt(ap[k]):>8s}" for k in thr_keys)
            + f"  {_fmt(ap['mean']):>6s}  {result['num_gt'][name]:6d}  {result['num_pred'][name]:6d}"
        )
    lines.append("-" * len(head))
    lines.append(f"{'mAP (fraction)':14s}" + " " * (10 * len(thr_keys)) + f"  {_fmt(result['mAP']):>6s}")
    if result["classes_without_gt"]:
        lines.append(f"note: no GT for {', '.join(result['classes_without_gt'])}: AP n/a, mAP averages the others")
    for band, v in result["bands"].items():
        lines.append(f"band |x| {band} m: mAP {_fmt(v).strip()} (fraction)")
    fpf = result.get("false_per_frame")
    if fpf:
        per = ", ".join(f"{name} {fpf[name]:.2f}" for name in CLASSES)
        lines.append(f"false positives per frame ({fpf['rule'].removesuffix(', per frame')}): {per}")
    return "\n".join(lines)


def _check_device(device: str) -> None:
    from scalablemap.model.inference import device_problem

    problem = device_problem(device)
    if problem:
        raise EvalError(problem)


def check_args(args) -> Path:
    """Validate paths and options before any work (EvalError names the option); returns the dataset folder."""
    root = Path(args.data)
    if not root.is_dir():
        raise EvalError(f"--data {root}: no such folder (expected a dataset folder with manifest.jsonl)")
    if not (root / "manifest.jsonl").is_file():
        raise EvalError(f"--data {root}: no manifest.jsonl in this folder (a dataset folder is expected)")
    if getattr(args, "range", None):
        parse_range(args.range)
    if args.checkpoint:
        from scalablemap.model.checkpoint import checkpoint_argument  # torch: a missing extra is reported first

        args.checkpoint = str(checkpoint_argument(args.checkpoint))  # `embedded`: the package's own checkpoint
        if not Path(args.checkpoint).is_file():
            raise EvalError(f"--checkpoint {args.checkpoint}: no such checkpoint file")
        if args.batch_size < 1:
            raise EvalError(f"--batch-size must be at least 1, got {args.batch_size}")
        if args.device != "cpu":
            _check_device(args.device)
    elif getattr(args, "onnx", None):
        if not Path(args.onnx).is_file():
            raise EvalError(f"--onnx {args.onnx}: no such file (an ONNX graph of `scalablemap export`)")
        if args.batch_size < 1:
            raise EvalError(f"--batch-size must be at least 1, got {args.batch_size}")
        if getattr(args, "record", False):
            raise EvalError("--record writes a checkpoint's model card: it needs --checkpoint, not --onnx")
    else:
        if not Path(args.predictions).exists():
            raise EvalError(f"--predictions {args.predictions}: no such file or label folder")
        if getattr(args, "per_query", False):
            raise EvalError(
                "--per-query chooses the elements a --checkpoint run scores; --predictions are scored as given"
            )
        for flag in ("save_predictions", "score_threshold"):
            if getattr(args, flag, None) is not None:
                raise EvalError(f"--{flag.replace('_', '-')} needs --checkpoint")
    for flag in ("json_out", "save_predictions"):
        target = getattr(args, flag, None)
        if target is not None and not Path(target).resolve().parent.is_dir():
            name = "--json" if flag == "json_out" else "--save-predictions"
            raise EvalError(f"{name} {target}: its folder does not exist")
    from scalablemap.evaluation.record import RecordError, check_record

    try:
        check_record(args)
    except RecordError as e:
        raise EvalError(str(e)) from None
    return root


def _failures_note(predictions) -> str:
    """', and its failures.jsonl records N failed samples (...)' for a label folder whose last run failed on some
    samples, else ''."""
    from scalablemap.labelfolder import FAILURES_NAME

    path = Path(predictions) / FAILURES_NAME
    try:
        failed = sum(1 for line in path.read_bytes().splitlines() if line.strip()) if path.is_file() else 0
    except OSError:
        return ""
    if not failed:
        return ""
    return f", and its {FAILURES_NAME} records {failed} failed samples (a rerun of `scalablemap label` resumes)"


def _given_predictions(args, gts: dict, root: Path) -> tuple[dict, dict, int]:
    """(predictions, the GT they are scored against, samples left out) for --predictions."""
    from scalablemap.evaluation.predictions import read_predictions

    preds = read_predictions(args.predictions)
    manifest = root / "manifest.jsonl"
    unknown = [sid for sid in preds if sid not in gts]
    if unknown:
        raise EvalError(
            f"--predictions {args.predictions}: {len(unknown)} sample id(s) not in {manifest}, e.g. {unknown[0]!r}"
        )
    missing = [sid for sid in gts if sid not in preds]
    if missing and (not getattr(args, "allow_missing", False) or len(missing) == len(gts)):
        raise EvalError(
            f"--predictions {args.predictions}: {len(missing)} of the {len(gts)} samples of {manifest} have no "
            f"prediction (e.g. {missing[0]!r}; {len(preds)} have one){_failures_note(args.predictions)}; label "
            "them, or pass --allow-missing to score only the samples that have one"
            + (" (here: none)" if len(missing) == len(gts) else "")
        )
    if missing:
        sys.stderr.write(
            f"scalablemap eval: warning: {len(missing)} of {len(gts)} samples have no prediction and are left out "
            f"(--allow-missing); scoring the other {len(gts) - len(missing)}\n"
        )
    return preds, {sid: g for sid, g in gts.items() if sid in preds}, len(missing)


def run(args) -> dict:
    """Evaluate as the command does and return the metrics dict (raises EvalError / ValueError)."""
    from scalablemap.evaluation.chamfer import evaluate
    from scalablemap.evaluation.predictions import write_predictions

    root = check_args(args)
    gts = load_ground_truth(root)
    cfg, left_out = None, 0
    mode = "per_query" if getattr(args, "per_query", False) else "topk"
    if args.checkpoint:
        cfg, preds = predict_with_checkpoint(
            root, args.checkpoint, args.device, args.batch_size, args.score_threshold, mode=mode
        )
    elif getattr(args, "onnx", None):
        cfg, preds = predict_with_graph(
            root, args.onnx, args.backend, args.batch_size, args.score_threshold, args.openvino_precision, mode
        )
    else:
        preds, gts, left_out = _given_predictions(args, gts, root)
    if cfg is not None and args.save_predictions:
        write_predictions(args.save_predictions, ((sid, preds.get(sid, [])) for sid in gts))
    x_range, y_range, source = resolve_range(args, root, cfg)
    result = evaluate(gts, preds, x_range=x_range, y_range=y_range)
    result["range_source"] = source
    result["elements"] = ELEMENT_RULES[mode] if cfg is not None else "as given (--predictions)"
    result["samples_without_predictions"] = left_out
    result["scores"] = "fractions in [0, 1]"
    result["frame"] = EGO_FRAME
    return result


def json_doc(result: dict) -> dict:
    """The --json document of one result: the headline figures first, then every other member."""
    return {
        "mAP": result["mAP"],
        "AP": result["AP"],
        "bands": result["bands"],
        "samples": result["samples"],
        **{k: v for k, v in result.items() if k not in ("mAP", "AP", "bands", "samples")},
    }


def write_json(path, doc: dict) -> None:
    Path(path).write_text(json.dumps(_nan_to_none(doc), indent=2) + "\n", encoding="utf-8")


def record_result(args, result: dict) -> Path | None:
    """--record: the result into the checkpoint's card; the path written (None, with the error said, on failure)."""
    from scalablemap.evaluation.record import record

    try:
        written, n = record(args, Path(args.data), result)
    except (ValueError, OSError) as e:
        usage_error("eval", f"--record: {e}")
        return None
    sys.stderr.write(f"scalablemap eval: recorded in the model card of {written} ({n} held-out results)\n")
    return written


__all__ = [
    "RANGES",
    "EvalError",
    "check_args",
    "format_table",
    "json_doc",
    "load_ground_truth",
    "parse_range",
    "predict_with_checkpoint",
    "record_result",
    "resolve_range",
    "run",
    "write_json",
]
