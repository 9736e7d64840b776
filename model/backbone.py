"""ResNet-18/34/50 backbone (torchvision parameter names, `style='pytorch'`) and the single-level FPN neck.

With `width == 64` and all four stages built, `ResNet.state_dict()` has exactly torchvision's keys and shapes minus
`fc.*`, so a torchvision checkpoint loads with `strict=True` after dropping `fc`. `width` scales every stage
proportionally (stage widths w, 2w, 4w, 8w); stages beyond `out_stage` are not built.
"""

from __future__ import annotations

import torch
from torch import nn

from scalablemap.model.config import ModelConfig


def _conv3x3(cin: int, cout: int, stride: int = 1) -> nn.Conv2d:
    return nn.Conv2d(cin, cout, 3, stride=stride, padding=1, bias=False)


class BasicBlock(nn.Module):
    expansion = 1

    def __init__(self, cin: int, width: int, stride: int = 1, downsample: nn.Module | None = None):
        super().__init__()
        self.conv1 = _conv3x3(cin, width, stride)
        self.bn1 = nn.BatchNorm2d(width)
        self.relu = nn.ReLU(inplace=True)
        self.conv2 = _conv3x3(width, width)
        self.bn2 = nn.BatchNorm2d(width)
        self.downsample = downsample

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        identity = x if self.downsample is None else self.downsample(x)
        out = self.relu(self.bn1(self.conv1(x)))
        out = self.bn2(self.conv2(out))
        return self.relu(out + identity)


class Bottleneck(nn.Module):
    """`style='pytorch'`: the stride sits on the 3x3 conv (torchvision v1.5)."""

    expansion = 4

    def __init__(self, cin: int, width: int, stride: int = 1, downsample: nn.Module | None = None):
        super().__init__()
        self.conv1 = nn.Conv2d(cin, width, 1, bias=False)
        self.bn1 = nn.BatchNorm2d(width)
        self.conv2 = _conv3x3(width, width, stride)
        self.bn2 = nn.BatchNorm2d(width)
        self.conv3 = nn.Conv2d(width, width * self.expansion, 1, bias=False)
        self.bn3 = nn.BatchNorm2d(width * self.expansion)
        self.relu = nn.ReLU(inplace=True)
        self.downsample = downsample

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        identity = x if self.downsample is None else self.downsample(x)
        out = self.relu(self.bn1(self.conv1(x)))
        out = self.relu(self.bn2(self.conv2(out)))
        out = self.bn3(self.conv3(out))
        return self.relu(out + identity)


ARCHS: dict[str, tuple[type[nn.Module], tuple[int, int, int, int]]] = {
    "resnet18": (BasicBlock, (2, 2, 2, 2)),
    "resnet34": (BasicBlock, (3, 4, 6, 3)),
    "resnet50": (Bottleneck, (3, 4, 6, 3)),
}


class ResNet(nn.Module):
    """ResNet trunk returning the last built stage (C4: stride 16, or C5: stride 32).

    Args:
        arch: resnet18 | resnet34 | resnet50.
        width: stem width (64 = torchvision).
        out_stage: 3 (C4) or 4 (C5); later stages are not built.
        frozen_stages: 0 = nothing frozen, 1 = stem + layer1, ... (requires_grad False, kept in eval mode).
        freeze_bn: every BatchNorm frozen (eval mode, requires_grad False), also after `.train()`.
    """

    def __init__(
        self,
        arch: str = "resnet50",
        width: int = 64,
        out_stage: int = 4,
        frozen_stages: int = 1,
        freeze_bn: bool = True,
    ):
        super().__init__()
        if arch not in ARCHS:
            raise ValueError(f"unknown backbone {arch!r}; choose from {sorted(ARCHS)}")
        if out_stage not in (1, 2, 3, 4):
            raise ValueError("out_stage must be in 1..4")
        if not 0 <= frozen_stages <= out_stage:
            raise ValueError(f"frozen_stages {frozen_stages} must be in 0..{out_stage}")
        block, depths = ARCHS[arch]
        self.frozen_stages, self.freeze_bn = frozen_stages, freeze_bn
        self.conv1 = nn.Conv2d(3, width, 7, stride=2, padding=3, bias=False)
        self.bn1 = nn.BatchNorm2d(width)
        self.relu = nn.ReLU(inplace=True)
        self.maxpool = nn.MaxPool2d(3, stride=2, padding=1)
        cin = width
        for i in range(out_stage):
            w, stride = width * 2**i, 1 if i == 0 else 2
            downsample = None
            if stride != 1 or cin != w * block.expansion:
                downsample = nn.Sequential(
                    nn.Conv2d(cin, w * block.expansion, 1, stride=stride, bias=False),
                    nn.BatchNorm2d(w * block.expansion),
                )
            blocks = [block(cin, w, stride, downsample)]
            cin = w * block.expansion
            blocks += [block(cin, w) for _ in range(1, depths[i])]
            self.add_module(f"layer{i + 1}", nn.Sequential(*blocks))
        self.out_stage = out_stage
        self.out_channels = cin
        self.stride = 2 ** (out_stage + 1)
        self.reset_parameters()
        self._freeze()

    def reset_parameters(self) -> None:
        """torchvision init: kaiming-normal (fan_out, relu) convs, BN weight 1 / bias 0."""
        for m in self.modules():
            if isinstance(m, nn.Conv2d):
                nn.init.kaiming_normal_(m.weight, mode="fan_out", nonlinearity="relu")
            elif isinstance(m, nn.BatchNorm2d):
                nn.init.ones_(m.weight)
                nn.init.zeros_(m.bias)

    def _frozen_modules(self) -> list[nn.Module]:
        mods: list[nn.Module] = []
        if self.frozen_stages >= 1:
            mods += [self.conv1, self.bn1]
        mods += [getattr(self, f"layer{i}") for i in range(1, self.frozen_stages + 1)]
        return mods

    def _freeze(self) -> None:
        for m in self._frozen_modules():
            for p in m.parameters():
                p.requires_grad_(False)
        if self.freeze_bn:
            for m in self.modules():
                if isinstance(m, nn.BatchNorm2d):
                    for p in m.parameters():
                        p.requires_grad_(False)

    def set_freeze(self, frozen_stages: int, freeze_bn: bool) -> None:
        """Re-apply freezing: every parameter trainable again, then `frozen_stages` and `freeze_bn` as in the
        constructor. Training calls it after loading ImageNet weights (OD-35); `set_freeze(0, False)` unfreezes."""
        if not 0 <= frozen_stages <= self.out_stage:
            raise ValueError(f"frozen_stages {frozen_stages} must be in 0..{self.out_stage}")
        self.frozen_stages, self.freeze_bn = int(frozen_stages), bool(freeze_bn)
        for p in self.parameters():
            p.requires_grad_(True)
        self._freeze()
        self.train(self.training)

    def train(self, mode: bool = True) -> ResNet:
        super().train(mode)
        if mode:
            for m in self._frozen_modules():
                m.eval()
            if self.freeze_bn:
                for m in self.modules():
                    if isinstance(m, nn.BatchNorm2d):
                        m.eval()
        return self

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """(N, 3, H, W) -> (N, out_channels, H / stride, W / stride)."""
        x = self.maxpool(self.relu(self.bn1(self.conv1(x))))
        for i in range(1, self.out_stage + 1):
            x = getattr(self, f"layer{i}")(x)
        return x


class FPNNeck(nn.Module):
    """Single-level FPN: 1x1 lateral conv C -> E, then a 3x3 conv E -> E; both with bias, no norm/activation."""

    def __init__(self, in_channels: int, embed_dims: int):
        super().__init__()
        self.lateral_conv = nn.Conv2d(in_channels, embed_dims, 1)
        self.fpn_conv = nn.Conv2d(embed_dims, embed_dims, 3, padding=1)
        for conv in (self.lateral_conv, self.fpn_conv):
            nn.init.xavier_uniform_(conv.weight)
            nn.init.zeros_(conv.bias)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.fpn_conv(self.lateral_conv(x))


class BackboneWeightsError(ValueError):
    """Backbone weights that cannot be read or do not fit the configured backbone (the message names the file
    and the first mismatching keys)."""


def _first(keys, n: int = 5) -> str:
    keys = list(keys)
    more = f" (+{len(keys) - n} more)" if len(keys) > n else ""
    return ", ".join(keys[:n]) + more


def load_torchvision_weights(backbone: ResNet, state_dict: dict, source: str = "torchvision weights") -> None:
    """Load a torchvision ResNet state dict (e.g. from `torch.load(path, weights_only=True)`) into `backbone`.

    Drops `fc.*` and the stages that `backbone` does not build; everything else must match key for key and shape
    for shape (strict). Raises BackboneWeightsError naming the first missing keys, unexpected keys and shape
    mismatches.
    """
    not_built = tuple(f"layer{i}." for i in range(backbone.out_stage + 1, 5))
    sd = {k: v for k, v in state_dict.items() if not k.startswith("fc.") and not k.startswith(not_built)}
    not_tensors = [k for k, v in sd.items() if not torch.is_tensor(v)]
    if not_tensors:
        raise BackboneWeightsError(f"{source}: entries that are not tensors: {_first(not_tensors)}")
    expected = backbone.state_dict()
    problems = []
    # in state-dict order, so the first names are the first layers
    missing = [k for k in expected if k not in sd]
    unexpected = [k for k in sd if k not in expected]
    bad = [k for k in expected if k in sd and tuple(sd[k].shape) != tuple(expected[k].shape)]
    if missing:
        problems.append(f"missing keys: {_first(missing)}")
    if unexpected:
        problems.append(f"unexpected keys: {_first(unexpected)}")
    if bad:
        first = bad[:5]
        shown = "; ".join(f"{k} {tuple(sd[k].shape)} != expected {tuple(expected[k].shape)}" for k in first)
        problems.append(f"shape mismatches: {shown}" + (f" (+{len(bad) - 5} more)" if len(bad) > 5 else ""))
    if problems:
        arch = f"{type(backbone.layer1[0]).__name__} width {backbone.conv1.out_channels}"
        raise BackboneWeightsError(f"{source} do not fit the backbone ({arch}): " + "; ".join(problems))
    with torch.no_grad():
        for k, v in expected.items():
            v.copy_(sd[k].to(v.dtype))


def read_backbone_weights(path) -> dict:
    """A torchvision-format state dict from FILE: `.pth` / `.pt` through `torch.load(weights_only=True)` (a plain
    state dict, or one wrapped as {"state_dict": ...}), or `.safetensors`."""
    from pathlib import Path

    path = Path(path)
    if not path.is_file():
        raise BackboneWeightsError(f"{path}: no such file")
    suffix = path.suffix.lower()
    try:
        if suffix == ".safetensors":
            from safetensors.torch import load_file

            sd = load_file(str(path))
        elif suffix in (".pth", ".pt"):
            sd = torch.load(str(path), map_location="cpu", weights_only=True)
        else:
            raise BackboneWeightsError(f"{path}: expected a .pth, .pt or .safetensors file")
    except BackboneWeightsError:
        raise
    except Exception as e:  # unpickling refused, truncated file, not a safetensors header ...
        raise BackboneWeightsError(f"{path}: cannot read backbone weights: {e}") from None
    if isinstance(sd, dict) and isinstance(sd.get("state_dict"), dict):
        sd = sd["state_dict"]
    if not isinstance(sd, dict) or not sd:
        raise BackboneWeightsError(f"{path}: expected a state dict (name -> tensor), got {type(sd).__name__}")
    return dict(sd)


def build_backbone(cfg: ModelConfig) -> tuple[ResNet, FPNNeck]:
    """The backbone with nothing frozen: `cfg.frozen_stages` / `cfg.freeze_bn` take effect only when ImageNet
    weights are loaded (training calls `ResNet.set_freeze` then, OD-35)."""
    backbone = ResNet(cfg.backbone, cfg.backbone_width, cfg.backbone_out_stage, frozen_stages=0, freeze_bn=False)
    assert backbone.stride == cfg.stride, (backbone.stride, cfg.stride)
    return backbone, FPNNeck(backbone.out_channels, cfg.embed_dims)
