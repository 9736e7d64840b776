"""`scalablemap eval --data A B ... --checkpoint C`: one checkpoint on several dataset folders in one command.

Each folder is scored as `--data` alone would score it (its own range by the same precedence, its own table,
headed by the folder), then one line per later folder gives its mAP as a ratio to the first one's: with
`--data clean rich`, `mAP rich/clean` says how much of its clean-set score the model keeps on the rich set.
--json writes {"sets": [{"data": folder, <the single-folder document>}, ...], "ratio_to": the first folder,
"mAP_ratio": {"B/A": ...}, "AP_ratio": {"B/A": {class: ratio of the mean APs}}} (null where the first set's
figure is 0 or n/a). Every folder is checked before the first is scored.

With --record each result goes into the card (with --out, the first result writes the copy and the later ones
are added to it). --predictions and --save-predictions name one folder's files and take one --data.
"""

from __future__ import annotations

import copy
import math
import sys
from pathlib import Path

from scalablemap.console import usage_error


def _ratio(a, b):
    """a / b, or None when either is n/a or b is 0."""
    if a is None or b is None or (isinstance(a, float) and math.isnan(a)) or (isinstance(b, float) and math.isnan(b)):
        return None
    return None if b == 0 else a / b


def _names(folders: list[str]) -> list[str]:
    """Each folder's name, or the path as given where two names are the same."""
    names = [Path(f).name or str(f) for f in folders]
    return [n if names.count(n) == 1 else str(f) for n, f in zip(names, folders)]


def ratios(results: list[dict], names: list[str]) -> dict:
    """The --json ratio members: every later set's mAP and per-class mean AP over the first set's."""
    first = results[0]
    out = {"ratio_to": names[0], "mAP_ratio": {}, "AP_ratio": {}}
    for name, res in zip(names[1:], results[1:]):
        key = f"{name}/{names[0]}"
        out["mAP_ratio"][key] = _ratio(res["mAP"], first["mAP"])
        out["AP_ratio"][key] = {
            cls: _ratio(aps["mean"], first["AP"].get(cls, {}).get("mean")) for cls, aps in res["AP"].items()
        }
    return out


def _per_folder(args, folders: list[str]) -> list:
    """A copy of the arguments per folder, each checked (EvalError / ValueError before any scoring)."""
    from scalablemap.evaluation.scoring import EvalError, check_args

    if getattr(args, "predictions", None):
        raise EvalError("several --data folders need --checkpoint or --onnx (a --predictions file covers one dataset)")
    if getattr(args, "save_predictions", None):
        raise EvalError("--save-predictions writes one dataset's predictions: give one --data")
    copies = []
    for folder in folders:
        a = copy.copy(args)
        a.data = str(folder)
        check_args(a)
        copies.append(a)
    return copies


def main_several(args, folders: list[str]) -> int:
    from scalablemap.evaluation.scoring import EvalError, format_table, json_doc, record_result, run, write_json

    names = _names(folders)
    results = []
    try:
        copies = _per_folder(args, folders)
        for i, a in enumerate(copies):
            if i and results and getattr(args, "record", False) and getattr(args, "out", None):
                a.checkpoint = args.out  # the copy the first result went into gets the later ones too
            result = run(a)
            sys.stdout.write(("\n" if i else "") + f"data: {folders[i]}\n" + format_table(result) + "\n")
            if getattr(args, "record", False) and record_result(a, result) is None:
                return 2
            results.append(result)
    except (EvalError, ValueError, OSError) as e:
        return usage_error("eval", str(e))
    extra = ratios(results, names)
    sys.stdout.write("\n")
    for key, r in extra["mAP_ratio"].items():
        sys.stdout.write(f"mAP {key}: {'n/a' if r is None else f'{r:.3f}'} (ratio of the mAPs)\n")
    if args.json_out:
        sets = [{"data": str(f), **json_doc(r)} for f, r in zip(folders, results)]
        write_json(args.json_out, {"sets": sets, **extra})
    return 0


__all__ = ["main_several", "ratios"]
