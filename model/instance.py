"""Instance-aware branch: per-camera view MLPs, then one global linear to the BEV grid.

For camera i the (h_f * w_f) feature grid is mapped to `mlp_topview` top-view tokens by Linear + LeakyReLU(0.01),
with weights shared across channels (six separate MLPs, one per camera). The six outputs are stacked camera-major
to (B, C, N * mlp_topview) and a Linear(N * mlp_topview -> H * W), without activation, gives the BEV map
(flat index r * W + c). Paper presets: 6 x Linear(375 -> 1250), then Linear(7500 -> 20000) (~150 M parameters).
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import nn

from scalablemap.model.config import ModelConfig


class InstanceBranch(nn.Module):
    """The six per-camera MLPs are held as one (N, T, S) weight and applied in one einsum."""

    def __init__(self, num_cams: int, feat_tokens: int, topview: int, bev_size: tuple[int, int]):
        super().__init__()
        self.num_cams, self.feat_tokens, self.topview = num_cams, feat_tokens, topview
        self.bev_size = tuple(bev_size)
        self.view_weight = nn.Parameter(torch.empty(num_cams, topview, feat_tokens))  # per camera Linear(S -> T)
        self.view_bias = nn.Parameter(torch.empty(num_cams, topview))
        self.global_linear = nn.Linear(num_cams * topview, bev_size[0] * bev_size[1])
        self.reset_parameters()

    def reset_parameters(self) -> None:
        """Official: xavier-uniform on every weight (per camera for the view MLPs); biases PyTorch default."""
        bound = math.sqrt(6.0 / (self.feat_tokens + self.topview))
        nn.init.uniform_(self.view_weight, -bound, bound)
        b = 1.0 / math.sqrt(self.feat_tokens)
        nn.init.uniform_(self.view_bias, -b, b)
        nn.init.xavier_uniform_(self.global_linear.weight)

    def forward(self, feats: torch.Tensor) -> torch.Tensor:
        """(B, N, C, h_f, w_f) image features -> (B, C, H, W) instance-aware BEV features F_mlp."""
        B, N, C, hf, wf = feats.shape
        assert N == self.num_cams and hf * wf == self.feat_tokens, (feats.shape, self.feat_tokens)
        x = feats.flatten(3)  # (B, N, C, S)
        x = torch.einsum("bncs,nts->bnct", x, self.view_weight.to(x.dtype)) + self.view_bias[None, :, None, :]
        x = F.leaky_relu(x, 0.01)  # (B, N, C, T)
        x = x.permute(0, 2, 1, 3).reshape(B, C, N * self.topview)  # (B, C, N*T) camera-major
        x = self.global_linear(x)  # (B, C, H*W)
        return x.view(B, C, *self.bev_size)  # (B, C, H, W)


def build_instance_branch(cfg: ModelConfig) -> InstanceBranch:
    hf, wf = cfg.feat_size
    return InstanceBranch(len(cfg.cameras), hf * wf, cfg.mlp_topview, cfg.bev_size)
