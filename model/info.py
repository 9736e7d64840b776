"""`scalablemap info`: a model summary of a preset (and optionally a checkpoint).

The model is built on the `meta` device to count parameters, so no weights are allocated. Two recipes, never
mixed: the preset's (`preset_recipe`, under the preset's name: what `train --preset NAME` starts from) and, for a
checkpoint, the runs that trained it, from its model card (`trained_with`, one line per run).
"""

from __future__ import annotations

import argparse
import json
import sys

from scalablemap.console import error_line, readable
from scalablemap.geometry import EGO_FRAME
from scalablemap.model.config import PRESETS, ModelConfig, get_preset


def _count(module) -> int:
    return 0 if module is None else sum(p.numel() for p in module.parameters())


def summarize(cfg: ModelConfig) -> dict:
    """The info dict of a config (parameters counted on the meta device)."""
    import torch

    from scalablemap.model.network import ScalableMap

    with torch.device("meta"):
        model = ScalableMap(cfg)
    total = _count(model)
    trainable = sum(p.numel() for p in model.parameters() if p.requires_grad)
    model.backbone.set_freeze(cfg.frozen_stages, cfg.freeze_bn)  # what --backbone-weights does (OD-35)
    trainable_pretrained = sum(p.numel() for p in model.parameters() if p.requires_grad)
    frozen = model.backbone.frozen_names()  # stem, layer1 / stage1, ...
    if cfg.freeze_bn:
        frozen.append("every backbone BatchNorm (eval mode)")
    components = {
        "backbone": _count(model.backbone),
        "neck": _count(model.neck),
        "encoder": _count(model.encoder),
        "instance_branch": _count(model.instance),
        "fusion": _count(model.fusion),
        "decoder": _count(model.decoder),
    }
    if model.instance is not None:
        components["instance_global_linear"] = _count(model.instance.global_linear)
    assert sum(v for k, v in components.items() if k != "instance_global_linear") == total
    return {
        "preset": cfg.name,
        "parameters": total,
        "trainable_parameters": trainable,
        "components": components,
        "bev_shape": list(cfg.bev_size),
        "vertex_schedule": list(cfg.points_schedule),
        "effective_schedule": list(cfg.effective_schedule),
        "num_instances": cfg.num_instances,
        "x_range": list(cfg.x_range),
        "y_range": list(cfg.y_range),
        "z_range": list(cfg.z_range),
        **cfg.input_description(),  # input_size, crop_top, padded_size: as GET /v1/model says it
        "feature_size": list(cfg.feat_size),
        "backbone": cfg.backbone,
        "backbone_imagenet": _imagenet(cfg.backbone),
        "input_normalisation": {"mean": list(cfg.input_mean), "std": list(cfg.input_std)},
        "embed_dims": cfg.embed_dims,
        "decoder_layers": cfg.num_decoder_layers,
        "classes": list(cfg.classes),
        "cameras": list(cfg.cameras),
        "ablation": {"hsmr": cfg.use_hsmr, "sqg": cfg.use_sqg, "sgff": cfg.use_sgff},
        "backbone_init": {
            "from_scratch": {"frozen": [], "trainable_parameters": trainable},
            "with_backbone_weights": {"frozen": frozen, "trainable_parameters": trainable_pretrained},
        },
        "preset_recipe": preset_recipe(cfg.name),
        "frame": EGO_FRAME,
    }


def preset_recipe(name: str) -> dict | None:
    """The built-in preset `name`'s training recipe (what `scalablemap train --preset NAME` starts from), or None
    for a config of another name. Never a checkpoint's: a checkpoint was trained by the runs its model card records
    (`trained_with`), and the config it stores holds only the last run's optimiser settings."""
    if name not in PRESETS:
        return None
    cfg = get_preset(name)
    return {
        "preset": name,
        "batch_size": cfg.optim.batch_size,
        "lr": cfg.optim.lr,
        "epochs": cfg.optim.epochs,
        "warmup_iters": cfg.optim.warmup_iters,
        "photometric": cfg.augment.photometric,
        "grid_mask": cfg.augment.grid_mask,
    }


def _recipe_text(recipe: dict | None, name: str) -> str:
    if recipe is None:
        return f"none: {name!r} is not a built-in preset"
    return (
        f"batch {recipe['batch_size']} (global), lr {recipe['lr']:g}, {recipe['epochs']:g} epochs by default, "
        f"warm-up {recipe['warmup_iters']}, photometric jitter {'on' if recipe['photometric'] else 'off'}, "
        f"GridMask {'on' if recipe['grid_mask'] else 'off'}"
    )


def _imagenet(arch: str) -> dict | None:
    """Where `train --backbone-weights imagenet` takes this backbone's weights from (None: no package ships them)."""
    from scalablemap.model.backbone import imagenet_source

    src = imagenet_source(arch)
    return None if src is None else {k: src[k] for k in ("package", "licence", "origin", "extra")}


def _backbone_row(info: dict) -> str:
    src = info.get("backbone_imagenet")
    where = f"ImageNet weights: PyPI {src['package']} ({src['licence']})" if src else "no ImageNet weights on PyPI"
    return f"{info['backbone']} ({where})"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--preset", choices=sorted(PRESETS), help="model preset (default: the checkpoint's config)")
    parser.add_argument(
        "--checkpoint",
        help="a .safetensors checkpoint (`embedded`: the default one inside the package): load it and report its "
        "sha256 and model card",
    )
    parser.add_argument("--json", action="store_true", help="print one JSON object")


def _hw(size: dict) -> str:
    return f"{size['height']} x {size['width']} (height x width)"


def _table(info: dict) -> str:
    rows = [
        ("preset", info["preset"]),
        (
            "parameters",
            f"{info['parameters']:,} ({info['parameters'] / 1e6:.2f} M, {info['trainable_parameters']:,} trainable)",
        ),
    ]
    rows += [(f"  {k}", f"{v:,}") for k, v in info["components"].items()]
    rows += [
        ("bev_shape [H, W]", info["bev_shape"]),
        ("x_range (m, forward)", info["x_range"]),
        ("y_range (m, left)", info["y_range"]),
        ("input_size (each camera resized to)", _hw(info["input_size"])),
        ("crop_top (rows dropped at the top)", info["crop_top"]),
        ("padded_size (the network's input)", _hw(info["padded_size"])),
        ("feature_size [H, W]", info["feature_size"]),
        ("backbone", _backbone_row(info)),
        ("input normalisation", f"(x - {info['input_normalisation']['mean']}) / {info['input_normalisation']['std']}"),
        ("vertex_schedule", info["vertex_schedule"]),
        (
            "ablation (Table 3)",
            ", ".join(f"{k} {'on' if v else 'off'}" for k, v in info["ablation"].items()),
        ),
        ("from scratch", "every stage and BatchNorm trains"),
        (
            "with --backbone-weights",
            f"frozen: {', '.join(info['backbone_init']['with_backbone_weights']['frozen']) or 'nothing'}; "
            f"{info['backbone_init']['with_backbone_weights']['trainable_parameters']:,} trainable",
        ),
        (f"recipe of preset {info['preset']}", _recipe_text(info["preset_recipe"], info["preset"])),
        ("num_instances", info["num_instances"]),
        ("classes", ", ".join(info["classes"])),
        ("frame", "ego: x forward, y left, z up, metres, origin rear axle on the ground"),
    ]
    for k in ("checkpoint", "sha256", "checkpoint_meta"):
        if k in info:
            rows.append((k, readable(info[k])))  # a dict in words, not its repr
    rows += _card_rows(info)
    width = max(len(k) for k, _ in rows)
    return "\n".join(f"{k:<{width}}  {v}" for k, v in rows)


def _card_rows(info: dict) -> list[tuple[str, str]]:
    """The model card's summary (`scalablemap.model.card.summary`), or why there is none."""
    if "checkpoint" not in info:
        return []
    if info.get("model_card_error"):
        return [("model card", f"not shown: {info['model_card_error']}")]
    if info.get("model_card") is None:
        return [
            ("model card", "none (the checkpoint records no training data or held-out results)"),
            ("model card: trained", "not recorded (no model card: the recipe that trained these weights is unknown)"),
        ]
    from scalablemap.model.card import summary

    return [(f"model card: {k}", v) for k, v in summary(info["model_card"])]


def main(args: argparse.Namespace) -> int:
    if args.preset is None and args.checkpoint is None:
        print(error_line("info", "give --preset NAME and/or --checkpoint PATH"), file=sys.stderr)
        return 2
    extra = {}
    if args.checkpoint:
        from scalablemap.model.card import card_for_display
        from scalablemap.model.checkpoint import CheckpointError, checkpoint_argument, file_sha256, load_checkpoint

        cfg = get_preset(args.preset) if args.preset else None
        try:
            args.checkpoint = str(checkpoint_argument(args.checkpoint))  # `embedded`: the package's own checkpoint
            _, cfg, meta = load_checkpoint(args.checkpoint, cfg=cfg)
        except CheckpointError as e:  # a missing or unreadable file: a usage error naming the option
            print(error_line("info", f"--checkpoint {e}"), file=sys.stderr)
            return 2
        extra = {"checkpoint": str(args.checkpoint), "sha256": file_sha256(args.checkpoint), "checkpoint_meta": meta}
        extra["model_card"], problem = card_for_display(args.checkpoint)
        if problem:  # the weights load; the card is only documentation
            print(f"scalablemap info: warning: --checkpoint {problem}", file=sys.stderr)
            extra["model_card_error"] = problem
        card = extra["model_card"]
        extra["trained_with"] = None if card is None else card["training"]["runs"]  # the recipe that made them
    else:
        cfg = get_preset(args.preset)
    info = {**summarize(cfg), **extra}
    print(json.dumps(info) if args.json else _table(info))
    return 0
