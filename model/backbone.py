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


def load_torchvision_weights(backbone: ResNet, state_dict: dict) -> None:
    """Load a torchvision ResNet state dict (e.g. from `torch.load(path, weights_only=True)`) into `backbone`.

    Drops `fc.*` and the stages that `backbone` does not build; everything else must match (strict).
    """
    built = {f"layer{i}." for i in range(backbone.out_stage + 1, 5)}
    sd = {k: v for k, v in state_dict.items() if not k.startswith("fc.") and not any(k.startswith(p) for p in built)}
    expected = backbone.state_dict()
    bad = sorted(k for k in sd.keys() & expected.keys() if tuple(sd[k].shape) != tuple(expected[k].shape))
    if bad:
        raise ValueError(f"torchvision weights do not fit the backbone: shape mismatches in {bad[:10]}")
    backbone.load_state_dict(sd, strict=True)


def build_backbone(cfg: ModelConfig) -> tuple[ResNet, FPNNeck]:
    backbone = ResNet(cfg.backbone, cfg.backbone_width, cfg.backbone_out_stage, cfg.frozen_stages, cfg.freeze_bn)
    assert backbone.stride == cfg.stride, (backbone.stride, cfg.stride)
    return backbone, FPNNeck(backbone.out_channels, cfg.embed_dims)
