"""Model configuration: one frozen dataclass, presets as plain named functions.

Frame: nuScenes ego frame (x forward, y left, z up, metres). The BEV grid has H rows along x (row 0 at
x_range[0], the rear) and W columns along y (column 0 at y_range[0], the right side). Normalised point
coordinates are u = (x - x0) / (x1 - x0), v = (y - y0) / (y1 - y0).
"""

from __future__ import annotations

import dataclasses
import json
from dataclasses import dataclass, field

from scalablemap.geometry import CAMERA_ORDER, CLASSES


@dataclass(frozen=True)
class LossWeights:
    cls: float = 2.0  # sigmoid focal classification
    pts: float = 5.0  # L1 on vertices (+ added-vertex edge distance), normalised coordinates
    dir: float = 0.005  # edge-direction cosine, metres
    angle: float = 0.005  # angle between consecutive edges, normalised coordinates
    drivable: float = 5.0  # drivable-area focal loss


@dataclass(frozen=True)
class CostWeights:
    cls: float = 2.0  # focal class cost
    pts: float = 5.0  # ordered L1 point cost (sum over points and coordinates, normalised)


@dataclass(frozen=True)
class OptimConfig:
    """The official recipe: AdamW 6e-4 (backbone x 0.1), weight decay 0.01, clip 35, 500 warm-up iterations from
    lr / 3, cosine to 1e-3 x lr, 110 epochs at a global batch of 64 (8 per GPU x 8 GPUs)."""

    lr: float = 6e-4
    weight_decay: float = 0.01
    backbone_lr_mult: float = 0.1
    grad_clip: float = 35.0
    warmup_iters: int = 500
    warmup_ratio: float = 1.0 / 3.0
    min_lr_ratio: float = 1e-3
    batch_size: int = 64  # global batch (all processes together); `train --batch-size` is per process
    epochs: float = 110.0  # the run length when `train` gets neither --steps nor --epochs


@dataclass(frozen=True)
class AugmentConfig:
    """Training-time augmentation (never applied at inference). Photometric jitter: brightness, contrast,
    saturation, hue (official PhotoMetricDistortion). GridMask as in the official config: rotate 1 (no
    rotation), ratio 0.5, mode 1 (the grid squares are dropped, the lines between them kept), prob 0.7, no
    offset, on the normalised padded images. Both are functions of (seed, epoch, sample index)."""

    photometric: bool = True
    grid_mask: bool = True
    grid_mask_prob: float = 0.7
    grid_mask_ratio: float = 0.5
    grid_mask_mode: int = 1  # 1 = drop the squares (official), 0 = drop the lines

    def __post_init__(self):
        if not 0.0 <= self.grid_mask_prob <= 1.0:
            raise ValueError("augment.grid_mask_prob must be in [0, 1]")
        if not 0.0 < self.grid_mask_ratio < 1.0:
            raise ValueError("augment.grid_mask_ratio must be in (0, 1)")
        if self.grid_mask_mode not in (0, 1):
            raise ValueError("augment.grid_mask_mode must be 0 or 1")


BACKBONES = ("resnet18", "resnet34", "resnet50", "efficientnet-lite0")
TF_INPUT_MEAN, TF_INPUT_STD = (127.0, 127.0, 127.0), (128.0, 128.0, 128.0)  # (x - 127) / 128


@dataclass(frozen=True)
class ModelConfig:
    name: str
    # --- frame and grid ---
    x_range: tuple[float, float] = (-60.0, 60.0)
    y_range: tuple[float, float] = (-15.0, 15.0)
    z_range: tuple[float, float] = (-1.16, 2.84)  # pillar anchor span (ego z), anchors at fractions (k+0.5)/n
    num_z_anchors: int = 4
    bev_size: tuple[int, int] = (200, 100)  # (H along x, W along y)
    classes: tuple[str, ...] = CLASSES
    cameras: tuple[str, ...] = CAMERA_ORDER
    # --- input ---
    image_size: tuple[int, int] = (450, 800)  # (H, W) every camera is resized to
    crop_top: int = 0  # rows of the resized image dropped at the top (sky) before padding; 0 = none
    pad_multiple: int = 32  # bottom/right zero padding (after normalisation) to a multiple of this
    # per-channel (x - mean) / std on the 0-255 RGB scale, applied before padding: what the backbone's weights
    # expect (ImageNet statistics for the ResNets; (x - 127) / 128 for the TensorFlow-trained EfficientNet-Lite).
    # Checkpoints record it with the rest of the config, so serving, export and evaluation apply the same one.
    input_mean: tuple[float, float, float] = (123.675, 116.28, 103.53)
    input_std: tuple[float, float, float] = (58.395, 57.12, 57.375)
    # --- backbone / neck ---
    backbone: str = "resnet50"  # resnet18 | resnet34 | resnet50 | efficientnet-lite0
    backbone_width: int = 64  # ResNet stem width; 64 = torchvision (EfficientNet-Lite0's widths are fixed: 32)
    backbone_out_stage: int = 4  # output stride 2 ** (out_stage + 1): 4 = C5 (stride 32), 3 = C4 (16), 2 = C3 (8)
    # Freezing applies only when ImageNet weights are loaded (`train --backbone-weights FILE`, OD-35): then
    # frozen_stages 1 freezes the stem and layer1 and freeze_bn keeps every backbone BatchNorm in eval mode with
    # fixed affine parameters. A from-scratch run trains every stage and every BatchNorm.
    frozen_stages: int = 1
    freeze_bn: bool = True
    # --- transformer sizes ---
    embed_dims: int = 256
    ffn_dims: int = 512
    num_heads: int = 8
    dropout: float = 0.1
    num_encoder_layers: int = 1
    sca_points: int = 8  # per head, split evenly over the z anchors
    bev_sa_points: int = 4
    dec_points: int = 4
    # --- instance-aware branch ---
    mlp_topview: int = 1250  # per camera top-view tokens; 6 * mlp_topview -> H * W
    # --- decoder ---
    num_instances: int = 50
    points_schedule: tuple[int, ...] = (3, 5, 9, 17, 17, 17)
    head_offset: str = "double"  # "double" = official (OD-13), "single" = MapTR style
    # --- ablation switches (paper Table 3) ---
    use_hsmr: bool = True  # hierarchical sparse map representation GT (else uniform sampling)
    use_sqg: bool = True  # structural query generation + dynamic query insertion (else fixed density)
    use_sgff: bool = True  # structure-guided feature fusion (else position-aware BEV only)
    # --- targets / loss ---
    rdp_eps: float = 0.05
    legacy_inside_test: bool = False  # official inside test (OD-23), ablation only
    loss_weights: LossWeights = field(default_factory=LossWeights)
    cost_weights: CostWeights = field(default_factory=CostWeights)
    focal_alpha: float = 0.25
    focal_gamma: float = 2.0
    # --- post-processing ---
    score_threshold: float = 0.1
    max_dets: int = 50
    # --- optimisation ---
    optim: OptimConfig = field(default_factory=OptimConfig)
    augment: AugmentConfig = field(default_factory=AugmentConfig)

    def __post_init__(self):
        sched = self.points_schedule
        if not sched:
            raise ValueError("points_schedule must not be empty")
        for a, b in zip(sched, sched[1:]):
            if b not in (a, 2 * a - 1):
                raise ValueError(f"points_schedule step {a} -> {b} must keep P or go to 2P - 1")
        if self.sca_points % self.num_z_anchors:
            raise ValueError("sca_points must be a multiple of num_z_anchors")
        if self.embed_dims % self.num_heads:
            raise ValueError("embed_dims must be divisible by num_heads")
        if self.backbone not in BACKBONES:
            raise ValueError(f"unknown backbone {self.backbone!r}; choose from {', '.join(BACKBONES)}")
        if self.backbone == "efficientnet-lite0" and self.backbone_width != 32:
            raise ValueError("backbone_width: EfficientNet-Lite0 has a fixed 32-channel stem; leave it at 32")
        if len(self.input_mean) != 3 or len(self.input_std) != 3 or min(self.input_std) <= 0:
            raise ValueError("input_mean and input_std need 3 values each (RGB, 0-255 scale), std positive")
        if not 0 <= self.crop_top < self.image_size[0]:
            raise ValueError("crop_top must be in [0, image height)")
        if self.backbone_out_stage not in (2, 3, 4):
            raise ValueError("backbone_out_stage must be 2 (stride 8), 3 (C4, stride 16) or 4 (C5, stride 32)")

    # ---- derived sizes ----
    @property
    def num_classes(self) -> int:
        return len(self.classes)

    @property
    def num_points(self) -> int:
        """GT / final-layer vertex count."""
        return self.points_schedule[-1]

    @property
    def effective_schedule(self) -> tuple[int, ...]:
        """The schedule actually run: without SQG&DQI every layer uses the final density."""
        if self.use_sqg:
            return self.points_schedule
        return (self.points_schedule[-1],) * len(self.points_schedule)

    @property
    def num_decoder_layers(self) -> int:
        return len(self.points_schedule)

    @property
    def padded_size(self) -> tuple[int, int]:
        m = self.pad_multiple
        h, w = self.image_size
        h -= self.crop_top
        return (-(-h // m) * m, -(-w // m) * m)

    def input_description(self) -> dict:
        """How a camera image becomes the network's input, as `scalablemap info` and `GET /v1/model` both state
        it: resized to `input_size` (what a client downscales to), `crop_top` rows dropped at the top, then
        zero-padded at the bottom/right to `padded_size`, the tensor the backbone sees. Sizes are {height, width}
        pixels."""
        (h, w), (ph, pw) = self.image_size, self.padded_size
        return {
            "input_size": {"height": h, "width": w},
            "crop_top": self.crop_top,
            "padded_size": {"height": ph, "width": pw},
        }

    @property
    def stride(self) -> int:
        return 2 ** (self.backbone_out_stage + 1)

    @property
    def feat_size(self) -> tuple[int, int]:
        h, w = self.padded_size
        return (h // self.stride, w // self.stride)

    # ---- (de)serialisation ----
    def to_dict(self) -> dict:
        return dataclasses.asdict(self)

    def to_json(self) -> str:
        return json.dumps(self.to_dict(), indent=2, sort_keys=True)

    @classmethod
    def from_dict(cls, d: dict) -> ModelConfig:
        d = dict(d)
        known = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(d) - known)
        if unknown:
            raise ValueError(f"unknown config keys {unknown}")
        sub = {
            "loss_weights": LossWeights,
            "cost_weights": CostWeights,
            "optim": OptimConfig,
            "augment": AugmentConfig,
        }
        for k, typ in sub.items():
            if k in d and isinstance(d[k], dict):
                d[k] = typ(**d[k])
        for f in dataclasses.fields(cls):
            if f.name in d and isinstance(d[f.name], list):
                d[f.name] = tuple(tuple(x) if isinstance(x, list) else x for x in d[f.name])
        return cls(**d)

    def replace(self, **kw) -> ModelConfig:
        return dataclasses.replace(self, **kw)


# ------------------------------------------------------------------ presets


def paper_r50_long() -> ModelConfig:
    """The paper's long-range setting: x in [-60, 60], y in [-15, 15], BEV 200x100, input 480x800 (padded).

    Recipe (official): global batch 64, AdamW 6e-4, 500 warm-up iterations, cosine over 110 epochs, GridMask
    and photometric jitter. Backbone: with `--backbone-weights` (ImageNet ResNet-50, torchvision format) the stem,
    layer1 and every backbone BatchNorm stay frozen; without, everything trains (OD-35).
    """
    return ModelConfig(name="paper-r50-long")


def paper_r50_regular() -> ModelConfig:
    """The regular range x in [-30, 30]: BEV 200x100 cells of 0.3 x 0.3 m; recipe and freezing as paper-r50-long."""
    return ModelConfig(name="paper-r50-regular", x_range=(-30.0, 30.0))


def nano() -> ModelConfig:
    """Small enough to train on a 2-core CPU in about an hour on the synthetic data (long range).

    Its own recipe: batch 4, lr 1e-3, 100 warm-up steps, 10 epochs by default, no GridMask (the small crops
    lose too much to it), nothing frozen (frozen_stages 0, freeze_bn off) with or without backbone weights.
    """
    return ModelConfig(
        name="nano",
        bev_size=(80, 20),  # 1.5 m x 1.5 m cells over 120 m x 30 m
        image_size=(216, 384),  # 0.24 x 1600x900
        crop_top=88,  # the horizon sits near row 116: keep 28 rows above it, drop the sky -> 128 x 384
        backbone="resnet18",
        backbone_width=32,
        backbone_out_stage=3,  # C4, stride 16 -> 12 x 20 features
        frozen_stages=0,
        freeze_bn=False,
        embed_dims=64,
        ffn_dims=128,
        num_heads=4,
        dropout=0.0,
        mlp_topview=200,
        num_instances=30,
        optim=OptimConfig(lr=1e-3, backbone_lr_mult=1.0, warmup_iters=100, batch_size=4, epochs=10.0),
        augment=AugmentConfig(grid_mask=False),
    )


def lite() -> ModelConfig:
    """nano with an ImageNet EfficientNet-Lite0 trunk to stride 16 (112 channels, 8 x 24 features per 128 x 384
    crop) in place of the from-scratch half-width ResNet-18; everything after the neck as in nano.

    Inputs scaled as the TensorFlow-trained weights expect, (x - 127) / 128. With `--backbone-weights imagenet`
    the stem and the first two stages (to stride 4) stay frozen, BatchNorm there in eval mode, and the rest of
    the trunk trains at 0.1 x the learning rate; without weights everything trains. docs/benchmarks.md has the
    measurements behind these choices.
    """
    return nano().replace(
        name="lite",
        input_mean=TF_INPUT_MEAN,
        input_std=TF_INPUT_STD,
        backbone="efficientnet-lite0",
        backbone_width=32,
        backbone_out_stage=3,  # stride 16
        frozen_stages=2,
        freeze_bn=False,
        optim=dataclasses.replace(nano().optim, backbone_lr_mult=0.1),
    )


PRESETS = {
    "paper-r50-long": paper_r50_long,
    "paper-r50-regular": paper_r50_regular,
    "nano": nano,
    "lite": lite,
}


def get_preset(name: str) -> ModelConfig:
    try:
        return PRESETS[name]()
    except KeyError:
        raise ValueError(f"unknown preset {name!r}; choose from {sorted(PRESETS)}") from None


# Table 3 of the paper, row by row: (use_hsmr, use_sqg, use_sgff)
ABLATION_ROWS: dict[str, tuple[bool, bool, bool]] = {
    "baseline": (False, False, False),
    "hsmr": (True, False, False),
    "hsmr-sqg": (True, True, False),
    "full": (True, True, True),
}


def ablation(cfg: ModelConfig, *, hsmr: bool = True, sqg: bool = True, sgff: bool = True) -> ModelConfig:
    """Switch the three ablated components of the paper's Table 3 on or off."""
    return cfg.replace(use_hsmr=hsmr, use_sqg=sqg, use_sgff=sgff, name=f"{cfg.name}+abl")


def ablation_row(cfg: ModelConfig, row: str) -> ModelConfig:
    """One row of Table 3 (`baseline`, `hsmr`, `hsmr-sqg`, `full`); the name gains `+row`."""
    if row not in ABLATION_ROWS:
        raise ValueError(f"unknown ablation row {row!r}; choose from {', '.join(ABLATION_ROWS)}")
    hsmr, sqg, sgff = ABLATION_ROWS[row]
    return cfg.replace(use_hsmr=hsmr, use_sqg=sqg, use_sgff=sgff, name=f"{cfg.name}+{row}")


# ------------------------------------------------------------------ KEY=VALUE overrides


class ConfigOverrideError(ValueError):
    """A `--set KEY=VALUE` that names no config field or whose value does not fit the field's type."""

    def __init__(self, key: str, message: str):
        super().__init__(f"--set {key}: {message}")
        self.key = key


_TRUE, _FALSE = ("true", "1", "yes", "on"), ("false", "0", "no", "off")


def _type_name(tp) -> str:
    import typing

    origin = typing.get_origin(tp)
    if origin is tuple:
        args = typing.get_args(tp)
        if len(args) == 2 and args[1] is Ellipsis:
            return f"a comma-separated list of {_type_name(args[0])}"
        return f"{len(args)} comma-separated values ({', '.join(_type_name(a) for a in args)})"
    return {bool: "bool (true/false)", int: "int", float: "float", str: "str"}.get(tp, str(tp))


def _parse_scalar(text: str, tp, key: str):
    t = text.strip()
    if tp is bool:
        if t.lower() in _TRUE:
            return True
        if t.lower() in _FALSE:
            return False
    elif tp is int:
        try:
            return int(t)
        except ValueError:
            pass
    elif tp is float:
        try:
            v = float(t)
        except ValueError:
            pass
        else:
            if v == v and abs(v) != float("inf"):
                return v
    elif tp is str:
        if t:
            return t
    raise ConfigOverrideError(key, f"expected {_type_name(tp)}, got {text!r}")


def _parse_value(text: str, tp, key: str):
    import typing

    if typing.get_origin(tp) is tuple:
        args = typing.get_args(tp)
        body = text.strip()
        if body.startswith(("[", "(")) and body.endswith(("]", ")")):
            body = body[1:-1]
        parts = [x for x in (p.strip() for p in body.split(",")) if x]
        if len(args) == 2 and args[1] is Ellipsis:
            if not parts:
                raise ConfigOverrideError(key, f"expected {_type_name(tp)}, got {text!r}")
            return tuple(_parse_scalar(x, args[0], key) for x in parts)
        if len(parts) != len(args):
            raise ConfigOverrideError(key, f"expected {_type_name(tp)}, got {text!r}")
        return tuple(_parse_scalar(x, a, key) for x, a in zip(parts, args))
    return _parse_scalar(text, tp, key)


def _parse_override(cls, path: list[str], text: str, full_key: str, changes: dict) -> None:
    """Check KEY against the dataclass `cls`, parse VALUE as the field's type, record it in `changes` (nested
    dicts for the groups)."""
    import typing

    hints = typing.get_type_hints(cls)
    name = path[0]
    fields = [f.name for f in dataclasses.fields(cls)]
    if name not in fields:
        parts = full_key.split(".")
        where = ".".join(parts[: len(parts) - len(path)]) or "the model config"
        raise ConfigOverrideError(full_key, f"unknown key {name!r} in {where}; known keys: {', '.join(fields)}")
    tp = hints[name]
    if dataclasses.is_dataclass(tp):
        if len(path) == 1:
            sub = ", ".join(f"{name}.{f.name}" for f in dataclasses.fields(tp))
            raise ConfigOverrideError(full_key, f"{name!r} is a group of settings; set one of {sub}")
        _parse_override(tp, path[1:], text, full_key, changes.setdefault(name, {}))
    else:
        if len(path) > 1:
            raise ConfigOverrideError(full_key, f"{name!r} is a {_type_name(tp)}, it has no sub-keys")
        changes[name] = _parse_value(text, tp, full_key)


def _apply_changes(obj, changes: dict):
    kw = {k: (_apply_changes(getattr(obj, k), v) if isinstance(v, dict) else v) for k, v in changes.items()}
    return dataclasses.replace(obj, **kw)


def apply_overrides(cfg: ModelConfig, items: list[str] | tuple[str, ...]) -> ModelConfig:
    """Apply `KEY=VALUE` overrides (a later one wins over an earlier one for the same key). KEY is a field of
    ModelConfig or a dotted path into one of its groups (`optim.lr`, `augment.grid_mask`, `loss_weights.pts`);
    VALUE is parsed as the field's type (bool: true/false/1/0/yes/no/on/off; tuples: comma-separated). The config's
    own checks run once on the result, so fields that depend on each other (image_size and crop_top) can be set
    together. Unknown keys, groups set as a whole, values of the wrong type and values the checks refuse raise
    ConfigOverrideError naming the key(s)."""
    changes: dict = {}
    keys: list[str] = []
    for item in items:
        key, sep, text = item.partition("=")
        key = key.strip()
        if not sep or not key:
            raise ConfigOverrideError(item, "expected KEY=VALUE")
        if key == "name":
            raise ConfigOverrideError(key, "the name follows the preset; it cannot be set")
        _parse_override(type(cfg), key.split("."), text, key, changes)
        keys.append(key)
    if not changes:
        return cfg
    try:
        return _apply_changes(cfg, changes)
    except ValueError as e:
        raise ConfigOverrideError(", ".join(dict.fromkeys(keys)), str(e)) from None
