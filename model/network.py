"""The ScalableMap network: backbone + FPN, position-aware encoder, instance-aware branch, SGFF, decoder.

Stateless: per-sample geometry (`ego2img`) is an input, so samples from different rigs share a batch. There is no
CAN-bus input (deployable config). Output contract (train and eval alike):

    pred_logits      (B, N, num_classes)   final decoder layer, sigmoid scores
    pred_points      (B, N, P, 2)          final layer, normalised (u, v) in [0, 1]
    aux_outputs      list over the earlier layers of {"pred_logits", "pred_points"} (layer order)
    drivable_logits  (B, 2, H, W) (channel 1 = drivable), or None without SGFF
"""

from __future__ import annotations

import torch
from torch import nn

from scalablemap.model.backbone import build_backbone
from scalablemap.model.config import ModelConfig
from scalablemap.model.decoder import build_decoder
from scalablemap.model.encoder import build_encoder
from scalablemap.model.fusion import build_fusion
from scalablemap.model.instance import build_instance_branch


class ScalableMap(nn.Module):
    def __init__(self, cfg: ModelConfig):
        super().__init__()
        self.cfg = cfg
        self.num_cams = len(cfg.cameras)
        self.padded_size = tuple(cfg.padded_size)
        hp, wp = self.padded_size
        if hp % cfg.stride or wp % cfg.stride:
            raise ValueError(f"padded size {self.padded_size} must be a multiple of the backbone stride {cfg.stride}")
        self.backbone, self.neck = build_backbone(cfg)
        self.encoder = build_encoder(cfg)
        self.instance = build_instance_branch(cfg) if cfg.use_sgff else None
        self.fusion = build_fusion(cfg)
        self.decoder = build_decoder(cfg)

    def extract_features(self, images: torch.Tensor) -> torch.Tensor:
        """(B, N, 3, H_p, W_p) normalised images -> (B, N, C, H_f, W_f) FPN features."""
        B, N = images.shape[:2]
        assert N == self.num_cams and tuple(images.shape[3:]) == self.padded_size, (images.shape, self.padded_size)
        x = self.neck(self.backbone(images.flatten(0, 1)))  # (B*N, C, H_f, W_f)
        return x.view(B, N, *x.shape[1:])

    def encode_position(self, feats: torch.Tensor, ego2img: torch.Tensor) -> torch.Tensor:
        """(B, N, C, H_f, W_f), (B, N, 4, 4) -> F_pos (B, C, H, W)."""
        return self.encoder(feats, ego2img)

    def fuse(self, feats: torch.Tensor, bev_pos: torch.Tensor):
        """-> memory (B, H*W, C), drivable_logits (B, 2, H, W) or None."""
        bev_mlp = self.instance(feats) if self.instance is not None else None
        return self.fusion(bev_pos, bev_mlp)

    def decode(self, memory: torch.Tensor) -> dict:
        """(B, H*W, C) -> {"pred_logits", "pred_points", "aux_outputs"}."""
        return self.decoder(memory)

    def forward(self, images: torch.Tensor, ego2img: torch.Tensor) -> dict:
        """
        Args:
            images: (B, 6, 3, H_p, W_p) normalised by `cfg.input_mean` / `input_std`, zero-padded to `cfg.padded_size`.
            ego2img: (B, 6, 4, 4) image-from-ego matrices of the padded images.
        """
        feats = self.extract_features(images)
        bev_pos = self.encode_position(feats, ego2img)
        memory, drivable = self.fuse(feats, bev_pos)
        out = self.decode(memory)
        out["drivable_logits"] = drivable
        return out


def build_model(cfg: ModelConfig):
    """-> (model, criterion, postprocess)."""
    from scalablemap.model.criterion import SetCriterion  # lazy: written separately
    from scalablemap.model.postprocess import PostProcess

    return ScalableMap(cfg), SetCriterion(cfg), PostProcess(cfg)
