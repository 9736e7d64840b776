"""The model card: what a checkpoint was trained on, how long, and how well it did on held-out data.

The one owner of the card's schema. A card is a JSON object stored in the checkpoint's safetensors header
metadata under `model_card` (`scalablemap.model.checkpoint` writes and rewrites the header):

    schema          "scalablemap-model-card/1"
    preset          the model preset (nano, paper-r50-long, ...)
    steps           optimisation steps over every run of the lineage (warm starts included)
    training_data   the data of the last run: kind (synthetic | nuscenes | other), samples, path (folder name),
                    seeds, generator, generator_version, style (synth's scene_style; `clean` where synth
                    records none), effects, image_size, range (synthetic); version, split (nuScenes); parts
                    (one such description per folder of a run over several)
    training        {"runs": [...]}: one record per run, oldest first (steps, samples, seed, init, precision, ema,
                    batch_size, processes, lr, warmup_iters, photometric, grid_mask, wall_time_s, torch, machine,
                    date; the recipe members a run's writer did not record are absent)
    heldout         measured results, each: mAP, AP (class -> {threshold: AP, "mean": AP}), bands, protocol
                    (evaluator, thresholds in metres, x_range / y_range in the ego frame), data (as
                    training_data), date
    intended_use, limitations, real_model    plain text: what the weights are good for, what not, and how to
                    get weights for real cameras

Every AP is a fraction in [0, 1]; ranges are in the nuScenes ego frame (x forward, y left, metres). Members
beyond these are kept (a newer writer may add some); the named ones are checked by `card_problems`, which names
each wrong field by its path (`model_card.heldout[0].mAP: ...`).

A malformed card never stops the weights from loading: the card is documentation, not part of the model.
Readers that only show it (`scalablemap info`, the service's /v1/model) report the problem (a WARNING and
`model_card_error`) and show no card; `scalablemap eval --record`, which would write over it, refuses.
"""

from __future__ import annotations

import json
import math
import os
import platform
from datetime import UTC, datetime
from pathlib import Path

SCHEMA = "scalablemap-model-card/1"
METADATA_KEY = "model_card"
KINDS = ("synthetic", "nuscenes", "other")
MAX_CARD_BYTES = 256 * 1024  # the card is shown at /v1/model: bounded well below the header cap
MAX_TEXT = 8000
MAX_LIST = 1000
MAX_HELDOUT = 200
MAX_PROBLEMS = 12

SYNTHETIC_USE = (
    "Synthetic surround-view scenes like those `scalablemap synth` writes (the nuScenes camera rig; maps in the "
    "ego frame: x forward, y left, metres): demos, tests, benchmarks, and as the starting point of a longer run "
    "(`scalablemap train --init`)."
)
SYNTHETIC_LIMITS = (
    "Trained on synthetic scenes only. It is not for real camera images: on a real frame it misses what a person "
    "sees at once, and its maps of real roads are not usable. The held-out figures are measured on synthetic "
    "scenes of the same generator and say nothing about real roads."
)
NUSCENES_USE = (
    "Surround-view frames from a six-camera rig like nuScenes' (maps in the ego frame: x forward, y left, metres), "
    "within the ranges and conditions of its training data."
)
NUSCENES_LIMITS = (
    "Measured only where `heldout` says; other cities, rigs, weather or night scenes may score lower. Check it on "
    "your own data (`scalablemap eval --record`) before relying on it."
)
OTHER_USE = "The data it was trained on (`training_data`); its dataset folder did not say what kind it is."
OTHER_LIMITS = "Unknown beyond the held-out results recorded here."
REAL_MODEL = (
    "Weights for real cameras come from nuScenes: convert it (`scalablemap convert-nuscenes --dataroot D "
    "--version v1.0-trainval --split train --out data/nuscenes-long`, and `--split val` into data/nuscenes-val), "
    "train (`torchrun --nproc-per-node 8 -m scalablemap.cli train --preset paper-r50-long --data "
    "data/nuscenes-long --out runs/r50 --backbone-weights resnet50-imagenet.pth --device cuda`), then measure "
    "and record (`scalablemap eval --data data/nuscenes-val --checkpoint runs/r50/model_final.safetensors "
    "--record`). See docs/training.md."
)
_TEXTS = {
    "synthetic": (SYNTHETIC_USE, SYNTHETIC_LIMITS),
    "nuscenes": (NUSCENES_USE, NUSCENES_LIMITS),
    "other": (OTHER_USE, OTHER_LIMITS),
}


class CardError(ValueError):
    """A model card that is not JSON, too large, or has wrong fields; the message names where and what."""


# ---------------------------------------------------------------------------------------------- field checks


def _text(v, where, out, optional=False):
    if v is None and optional:
        return
    if not isinstance(v, str):
        out.append(f"{where}: expected a string, got {_kind(v)}")
    elif len(v) > MAX_TEXT:
        out.append(f"{where}: {len(v)} characters, more than the {MAX_TEXT} allowed")


def _opt_text(v, where, out):
    _text(v, where, out, optional=True)


def _count(v, where, out):
    if isinstance(v, bool) or not isinstance(v, int) or v < 0:
        out.append(f"{where}: expected a whole number >= 0, got {v!r}"[:300])


def _int(v, where, out):
    if isinstance(v, bool) or not isinstance(v, int):
        out.append(f"{where}: expected a whole number, got {v!r}"[:300])


def _bool(v, where, out):
    if not isinstance(v, bool):
        out.append(f"{where}: expected true or false, got {v!r}"[:300])


def _number(v, where, out, optional=False):
    if v is None and optional:
        return
    if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
        out.append(f"{where}: expected a finite number{' or null' if optional else ''}, got {v!r}"[:300])


def _opt_number(v, where, out):
    _number(v, where, out, optional=True)


def _fraction(v, where, out):
    """An AP: a fraction in [0, 1], or null (no GT of that class)."""
    _opt_number(v, where, out)
    if isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v) and not 0 <= v <= 1:
        out.append(f"{where}: an AP is a fraction in [0, 1], got {v!r}")


def _list_of(check, length=None):
    def run(v, where, out):
        if not isinstance(v, list):
            out.append(f"{where}: expected a list, got {_kind(v)}")
            return
        if len(v) > MAX_LIST:
            out.append(f"{where}: {len(v)} entries, more than the {MAX_LIST} allowed")
            return
        if length is not None and len(v) != length:
            out.append(f"{where}: expected {length} entries, got {len(v)}")
        for i, item in enumerate(v):
            check(item, f"{where}[{i}]", out)

    return run


def _one_of(values):
    def run(v, where, out):
        if v not in values:
            out.append(f"{where}: must be one of {', '.join(map(repr, values))}, got {v!r}"[:300])

    return run


def _kind(v) -> str:
    return {dict: "an object", list: "a list", str: "a string", bool: "a boolean"}.get(type(v), repr(v)[:40])


def _object(fields: dict, required: tuple = ()):
    """A checker of an object whose named members have checkers (unknown members are kept unchecked)."""

    def run(v, where, out):
        if not isinstance(v, dict):
            out.append(f"{where}: expected an object, got {_kind(v)}")
            return
        for name in required:
            if name not in v:
                out.append(f"{where}.{name}: missing")
        for name, check in fields.items():
            if name in v:
                check(v[name], f"{where}.{name}", out)

    return run


def _ap_table(v, where, out):
    """class -> {"mean": AP, threshold: AP, ...}."""
    if not isinstance(v, dict):
        out.append(f"{where}: expected an object (class -> APs), got {_kind(v)}")
        return
    for cls, aps in v.items():
        if not isinstance(aps, dict):
            out.append(f"{where}.{cls}: expected an object of APs ('mean' and thresholds), got {_kind(aps)}")
            continue
        if "mean" not in aps:
            out.append(f"{where}.{cls}.mean: missing")
        for key, ap in aps.items():
            _fraction(ap, f"{where}.{cls}.{key}", out)


def _bands(v, where, out):
    if not isinstance(v, dict):
        out.append(f"{where}: expected an object (band -> mAP), got {_kind(v)}")
        return
    for band, value in v.items():
        _fraction(value, f"{where}.{band}", out)


_DATA = _object(
    {
        "kind": _one_of(KINDS),
        "samples": _count,
        "path": _text,
        "seeds": _list_of(_int),
        "generator": _text,
        "generator_version": _opt_text,
        "style": _opt_text,
        "effects": _list_of(_text),
        "image_size": _list_of(_count, 2),
        "range": _text,
        "version": _text,
        "split": _text,
    },
    required=("kind", "samples"),
)
_RUN = _object(
    {
        "steps": _count,
        "samples": _count,
        "seed": _int,
        "init": _opt_text,
        "precision": _text,
        "ema": _opt_number,
        "batch_size": _count,
        "processes": _count,
        "lr": _number,
        "warmup_iters": _count,
        "photometric": _bool,
        "grid_mask": _bool,
        "wall_time_s": _opt_number,
        "torch": _text,
        "machine": _text,
        "date": _text,
        "note": _text,
    },
    required=("steps",),
)
_PROTOCOL = _object(
    {
        "evaluator": _text,
        "thresholds": _list_of(_number),
        "x_range": _list_of(_number, 2),
        "y_range": _list_of(_number, 2),
    },
    required=("evaluator", "thresholds", "x_range", "y_range"),
)
_HELDOUT = _object(
    {"mAP": _fraction, "AP": _ap_table, "bands": _bands, "protocol": _PROTOCOL, "data": _DATA, "date": _text},
    required=("mAP", "AP", "protocol", "data", "date"),
)


def _heldout_list(v, where, out):
    if isinstance(v, list) and len(v) > MAX_HELDOUT:
        out.append(f"{where}: {len(v)} results, more than the {MAX_HELDOUT} allowed")
        return
    _list_of(_HELDOUT)(v, where, out)


_CARD = _object(
    {
        "schema": _one_of((SCHEMA,)),
        "preset": _text,
        "steps": _count,
        "training_data": _DATA,
        "training": _object({"runs": _list_of(_RUN)}, required=("runs",)),
        "heldout": _heldout_list,
        "intended_use": _text,
        "limitations": _text,
        "real_model": _text,
    },
    required=("schema", "preset", "steps", "training_data", "training", "heldout", "intended_use", "limitations"),
)


def card_problems(card, where: str = METADATA_KEY) -> list[str]:
    """Every wrong field of `card`, each as '<path>: <what is wrong>' (empty: a valid card)."""
    out: list[str] = []
    _CARD(card, where, out)
    return out


def check_card(card, where: str = METADATA_KEY) -> dict:
    """`card` if it is valid, else CardError naming the first few wrong fields."""
    problems = card_problems(card, where)
    if problems:
        shown = "; ".join(problems[:MAX_PROBLEMS])
        more = f"; ... ({len(problems) - MAX_PROBLEMS} more)" if len(problems) > MAX_PROBLEMS else ""
        raise CardError(f"invalid model card: {shown}{more}")
    return card


def card_json(card) -> str:
    """The checked card as the compact JSON stored in the metadata (CardError: invalid or over MAX_CARD_BYTES)."""
    text = json.dumps(check_card(card), separators=(",", ":"), allow_nan=False)
    if len(text.encode()) > MAX_CARD_BYTES:
        raise CardError(f"model card is {len(text.encode())} bytes, more than the {MAX_CARD_BYTES} allowed")
    return text


def parse_card(text, where: str = METADATA_KEY) -> dict:
    """The card stored as `text` (CardError: not a string, too large, not JSON, not an object, wrong fields)."""
    if not isinstance(text, str):
        raise CardError(f"{where}: expected JSON text in the metadata, got {_kind(text)}")
    size = len(text.encode("utf-8", "surrogatepass"))
    if size > MAX_CARD_BYTES:
        raise CardError(f"{where}: {size} bytes, more than the {MAX_CARD_BYTES} a model card may hold")
    try:
        card = json.loads(text, parse_constant=_no_constant)
    except (json.JSONDecodeError, ValueError) as e:
        raise CardError(f"{where}: not JSON ({e})") from None
    except RecursionError:
        raise CardError(f"{where}: not JSON (nested too deeply)") from None
    return check_card(card, where)


def _no_constant(name: str):
    raise ValueError(f"{name} is not a JSON number")


def read_card(path: str | Path) -> dict | None:
    """The card of a checkpoint file, None when it has none (CardError: malformed; CheckpointError: not a
    checkpoint)."""
    from scalablemap.model.checkpoint import read_header

    meta = read_header(path).get("__metadata__") or {}
    if METADATA_KEY not in meta:
        return None
    return parse_card(meta[METADATA_KEY], where=f"{Path(path).name}: {METADATA_KEY}")


def card_for_display(path: str | Path) -> tuple[dict | None, str | None]:
    """(card or None, the problem or None) for readers that only show a card: a malformed one is a problem
    to report, never a reason to refuse the weights."""
    try:
        return read_card(path), None
    except CardError as e:
        return None, str(e)


# ---------------------------------------------------------------------------------------------- constructors


def today() -> str:
    return datetime.now(UTC).strftime("%Y-%m-%d")


def _dropped_none(d: dict) -> dict:
    return {k: v for k, v in d.items() if v is not None}


GENERATOR_KINDS = {
    "scalablemap.synth": "synthetic",
    "scalablemap.data.town": "synthetic",
    "scalablemap.convert-nuscenes": "nuscenes",
}


def data_description(info: dict | None, samples: int, path: str | Path | None = None) -> dict:
    """`training_data` / a held-out `data` from what a dataset folder says about itself (its dataset.json as a
    dict, None when it has none) and its sample count; `path` is recorded by its folder name only."""
    info = info or {}
    generator = info.get("generator")
    kind = GENERATOR_KINDS.get(generator, "other")
    seed = info.get("seed")
    size = info.get("image_size")
    return _dropped_none(
        {
            "kind": kind,
            "samples": int(samples),
            "path": Path(path).name if path is not None else None,
            "seeds": [int(seed)] if isinstance(seed, int) and not isinstance(seed, bool) else None,
            "generator": generator if isinstance(generator, str) else None,
            "generator_version": _str_or_none(info.get("generator_version")),
            "style": _str_or_none(info.get("scene_style", "clean" if generator == "scalablemap.synth" else None)),
            "effects": [str(e) for e in info["effects"]] if isinstance(info.get("effects"), list) else None,
            "image_size": [int(v) for v in size] if _is_size(size) else None,
            "range": _str_or_none(info.get("range")),
            "version": _str_or_none(info.get("version")) if kind == "nuscenes" else None,
            "split": _str_or_none(info.get("split")) if kind == "nuscenes" else None,
        }
    )


def mixed_description(parts: list[dict]) -> dict:
    """`training_data` of a run over several dataset folders (each described by `data_description`): the common
    kind (else `other`), the total samples, every seed, the styles joined with '+', and the folders in `parts`."""
    kinds = {p["kind"] for p in parts}
    seeds = sorted({s for p in parts for s in p.get("seeds", [])})
    styles = list(dict.fromkeys(p.get("style") or "clean" for p in parts))
    return _dropped_none(
        {
            "kind": kinds.pop() if len(kinds) == 1 else "other",
            "samples": sum(int(p["samples"]) for p in parts),
            "path": "+".join(p.get("path", "?") for p in parts),
            "seeds": seeds or None,
            "style": "+".join(styles),
            "parts": parts,
        }
    )


def lineage_data(earlier: dict | None, later: dict) -> dict:
    """`training_data` of weights trained on `later` starting from weights trained on `earlier` (None: from
    scratch): every distinct dataset folder either saw, in order (a folder a run named twice, to weight it, is
    listed once), so a warm-started or averaged checkpoint's card says all it learned from, not its last run's
    data only."""
    if not earlier:
        return later
    parts: list[dict] = []
    for data in (earlier, later):
        for part in data.get("parts", [data]):
            if part not in parts:
                parts.append(part)
    return parts[0] if len(parts) == 1 else mixed_description(parts)


def _str_or_none(v):
    return str(v) if isinstance(v, (str, int, float)) and not isinstance(v, bool) else None


def _is_size(v) -> bool:
    return isinstance(v, list) and len(v) == 2 and all(isinstance(x, int) and x >= 0 for x in v)


def machine_description(device: str = "cpu") -> str:
    """'cpu: <processor model>, N cores' or 'cuda: <GPU name> x N'."""
    if str(device).startswith("cuda"):
        import torch

        n = torch.cuda.device_count()
        return f"cuda: {torch.cuda.get_device_name(0) if n else 'unavailable'} x {n}"
    model = platform.processor() or platform.machine()
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                model = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    return f"cpu: {model}, {os.cpu_count()} cores"


def new_card(preset: str, training_data: dict, runs: list[dict], heldout: list[dict] | None = None) -> dict:
    """A checked card: steps summed over `runs`, the use and limitation texts of the data's kind."""
    use, limits = _TEXTS.get(training_data.get("kind"), _TEXTS["other"])
    card = {
        "schema": SCHEMA,
        "preset": preset,
        "steps": sum(int(r.get("steps", 0)) for r in runs),
        "training_data": training_data,
        "training": {"runs": list(runs)},
        "heldout": list(heldout or []),
        "intended_use": use,
        "limitations": limits,
        "real_model": REAL_MODEL,
    }
    return check_card(card)


def continued_card(prior: dict | None, preset: str, training_data: dict, run: dict) -> dict:
    """The card of weights trained by `run` from weights whose card is `prior` (None: from scratch, or a start
    without a card): the earlier runs are kept, the data is theirs and this run's (`lineage_data`), the held-out
    results are not kept (they measured other weights)."""
    runs = list(prior["training"]["runs"]) if prior else []
    return new_card(preset, lineage_data(prior["training_data"] if prior else None, training_data), runs + [run])


def heldout_entry(result: dict, data: dict, evaluator: str, date: str | None = None) -> dict:
    """A held-out result from `scalablemap.evaluation.chamfer.evaluate`'s result dict (NaN APs become null)."""

    def ap(v):
        return None if v is None or (isinstance(v, float) and math.isnan(v)) else round(float(v), 4)

    entry = {
        "mAP": ap(result["mAP"]),
        "AP": {cls: {k: ap(v) for k, v in aps.items()} for cls, aps in result["AP"].items()},
        "bands": {band: ap(v) for band, v in result.get("bands", {}).items()},
        "protocol": {
            "evaluator": evaluator,
            "thresholds": [float(t) for t in result["thresholds"]],
            "x_range": [float(v) for v in result["x_range"]],
            "y_range": [float(v) for v in result["y_range"]],
        },
        "data": data,
        "date": date or today(),
    }
    problems: list[str] = []
    _HELDOUT(entry, "heldout entry", problems)
    if problems:
        raise CardError("; ".join(problems[:MAX_PROBLEMS]))
    return entry


def _same_measurement(a: dict, b: dict) -> bool:
    keys = ("kind", "path", "samples", "seeds", "style", "effects", "image_size")
    same_data = all(a["data"].get(k) == b["data"].get(k) for k in keys)
    pa, pb = a["protocol"], b["protocol"]
    return same_data and all(pa[k] == pb[k] for k in ("thresholds", "x_range", "y_range"))


def with_heldout(card: dict, entry: dict) -> dict:
    """`card` with `entry` added to its held-out results: an earlier result on the same data (kind, folder name,
    samples, seeds, style, effects, image size) under the same thresholds and ranges is replaced, others are kept; past
    MAX_HELDOUT the oldest go."""
    kept = [e for e in card["heldout"] if not _same_measurement(e, entry)]
    return check_card({**card, "heldout": (kept + [entry])[-MAX_HELDOUT:]})


def _plural(n: int, word: str) -> str:
    return f"{n:,} {word}{'' if n == 1 else 'es' if word.endswith('s') else 's'}"


def run_recipe(run: dict) -> str:
    """One run of `training.runs` as a line: its steps, data, batch, learning rate, warm-up, augmentation,
    precision, EMA and start, each only where the run recorded it."""
    bits = [f"{run['steps']:,} steps"]
    if run.get("samples") is not None:
        bits.append(f"{run['samples']:,} samples")
    if run.get("batch_size") is not None:
        procs = run.get("processes")
        bits.append(f"batch {run['batch_size']}" + (f" ({_plural(procs, 'process')})" if procs else ""))
    if run.get("lr") is not None:
        bits.append(f"lr {run['lr']:g}")
    if run.get("warmup_iters") is not None:
        bits.append(f"warm-up {run['warmup_iters']}")
    for key, name in (("photometric", "photometric jitter"), ("grid_mask", "GridMask")):
        if key in run:
            bits.append(f"{name} {'on' if run[key] else 'off'}")
    if run.get("precision"):
        bits.append(run["precision"])
    if run.get("ema") is not None:
        bits.append(f"EMA {run['ema']:g}")
    bits.append(f"from {run['init']}" if run.get("init") else "from scratch")
    return ", ".join(bits)


def summary(card: dict) -> list[tuple[str, str]]:
    """(label, text) rows for a table: data, steps, the recipe of every run (`run_recipe`: what trained these
    weights), the latest held-out results, use and limitations."""
    data = card["training_data"]
    bits = [data["kind"], f"{data['samples']:,} samples"]
    bits += [f"seed {', '.join(map(str, data['seeds']))}"] if data.get("seeds") else []
    bits += [f"{k} {data[k]}" for k in ("style", "version", "split") if data.get(k)]
    rows = [
        ("training data", ", ".join(bits)),
        ("training", f"preset {card['preset']}, {card['steps']:,} steps in {len(card['training']['runs'])} run(s)"),
    ]
    rows += [(f"trained: run {i}", run_recipe(run)) for i, run in enumerate(card["training"]["runs"], 1)]
    for e in card["heldout"][-3:]:
        d = e["data"]
        seeds = f" seed {', '.join(map(str, d['seeds']))}" if d.get("seeds") else ""
        mAP = "n/a" if e["mAP"] is None else f"{e['mAP']:.3f}"
        rows.append(
            ("held out", f"mAP {mAP} on {d.get('path', d['kind'])}{seeds} ({d['samples']} samples, {e['date']})")
        )
    rows += [("intended use", card["intended_use"]), ("limitations", card["limitations"])]
    return rows
