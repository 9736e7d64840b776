"""Structure-guided feature fusion (SGFF), the drivable-area head and the decoder memory.

F_fused = F_pos + F_mlp; drivable logits = Conv3x3(F_fused) (channel 1 = drivable);
memory = merge(concat[F_pos, F_fused]) flattened to (B, H*W, C) + Linear(2 -> C)(normalised cell centres),
merge = Conv1x1(2C -> C) - BN(eps 1e-3, momentum 0.01) - LeakyReLU - Conv1x1(C -> C).
Without SGFF (`use_sgff=False`) the memory is F_pos flattened + the same position embedding, and there is no
drivable head.
"""

from __future__ import annotations

import torch
from torch import nn

from scalablemap import geometry
from scalablemap.model.config import ModelConfig


def bev_norm_centres(bev_size: tuple[int, int]) -> torch.Tensor:
    """(H*W, 2) normalised cell centres (u, v) = ((r + 0.5) / H, (c + 0.5) / W), flat index r * W + c."""
    H, W = bev_size
    return torch.from_numpy(geometry.bev_cell_centres(bev_size)).view(H * W, 2).float()


class SGFF(nn.Module):
    def __init__(self, embed_dims: int, bev_size: tuple[int, int], use_sgff: bool = True):
        super().__init__()
        C = embed_dims
        self.use_sgff = use_sgff
        if use_sgff:
            self.seg_head = nn.Conv2d(C, 2, 3, padding=1)
            self.merge = nn.Sequential(
                nn.Conv2d(2 * C, C, 1),
                nn.BatchNorm2d(C, eps=1e-3, momentum=0.01),
                nn.LeakyReLU(0.01),
                nn.Conv2d(C, C, 1),
            )
        self.pos_embedding = nn.Linear(2, C)
        self.register_buffer("centres", bev_norm_centres(bev_size), persistent=False)  # (HW, 2)
        self.reset_parameters()

    def reset_parameters(self) -> None:
        """Official: xavier-uniform on every dim > 1 weight (biases keep the PyTorch default)."""
        convs = [self.seg_head, self.merge[0], self.merge[3]] if self.use_sgff else []
        for m in convs + [self.pos_embedding]:
            nn.init.xavier_uniform_(m.weight)

    def forward(self, bev_pos: torch.Tensor, bev_mlp: torch.Tensor | None):
        """
        Args:
            bev_pos: (B, C, H, W) position-aware F_pos.
            bev_mlp: (B, C, H, W) instance-aware F_mlp, or None without SGFF.

        Returns:
            memory (B, H*W, C), drivable_logits (B, 2, H, W) or None.
        """
        B, C, H, W = bev_pos.shape
        pos = self.pos_embedding(self.centres.to(bev_pos.dtype))[None]  # (1, HW, C)
        if not self.use_sgff:
            return bev_pos.flatten(2).transpose(1, 2) + pos, None  # (B, HW, C)
        fused = bev_pos + bev_mlp
        drivable = self.seg_head(fused)  # (B, 2, H, W)
        bev = self.merge(torch.cat([bev_pos, fused], 1))  # (B, C, H, W)
        return bev.flatten(2).transpose(1, 2) + pos, drivable  # (B, HW, C)


def build_fusion(cfg: ModelConfig) -> SGFF:
    return SGFF(cfg.embed_dims, cfg.bev_size, cfg.use_sgff)
