"""Position-aware branch: a BEVFormer-style encoder without temporal input.

Each layer runs (spatial cross-attention, norm, BEV deformable self-attention, norm, FFN, norm), post-norm.
BEV grid (H, W): row r along x from x_range[0], column c along y from y_range[0]; flat index r * W + c.
Spatial cross-attention (SCA) is computed densely for all cameras with per-sample masks and static shapes
(fixes OD-08: the official code reuses batch element 0's hit list for the whole batch).
"""

from __future__ import annotations

import numpy as np
import torch
from torch import nn

from scalablemap import geometry
from scalablemap.model.config import ModelConfig
from scalablemap.model.msda import MSDeformableAttention, deformable_init, ms_deform_attn, xavier_linear_

DEPTH_EPS = 1e-5
_FAR = -1e3  # reference for anchors behind a camera: far outside the image, like the official cam / eps


def bev_cell_centres(cfg: ModelConfig) -> torch.Tensor:
    """(H*W, 2) ego (x, y) metres of the BEV cell centres, flat index r * W + c."""
    H, W = cfg.bev_size
    return torch.from_numpy(geometry.bev_cell_centres(cfg.bev_size, cfg.x_range, cfg.y_range)).view(H * W, 2).float()


def bev_anchor_points(cfg: ModelConfig) -> torch.Tensor:
    """(H*W, Z, 4) homogeneous ego points: every cell centre at the Z anchor heights (fractions (k + 0.5) / Z)."""
    xy = bev_cell_centres(cfg)  # (HW, 2)
    Z = cfg.num_z_anchors
    z0, z1 = cfg.z_range
    zs = z0 + (torch.arange(Z, dtype=torch.float32) + 0.5) / Z * (z1 - z0)  # (Z,)
    HW = xy.shape[0]
    pts = torch.ones(HW, Z, 4)
    pts[..., :2] = xy[:, None, :]
    pts[..., 2] = zs[None, :]
    return pts


def bev_ref_2d(cfg: ModelConfig) -> torch.Tensor:
    """(H*W, 2) cell centres in grid_sample order: ((c + 0.5) / W, (r + 0.5) / H)."""
    H, W = cfg.bev_size
    uv = geometry.bev_cell_centres(cfg.bev_size)  # (H, W, 2) normalised (u, v)
    return torch.from_numpy(np.ascontiguousarray(uv[..., ::-1])).view(H * W, 2).float()


def image_scale(padded_size: tuple[int, int]) -> torch.Tensor:
    """(4, 4) diag(1 / W_p, 1 / H_p, 1, 1): pixel -> normalised image coordinates."""
    hp, wp = padded_size
    return torch.diag(torch.tensor([1.0 / wp, 1.0 / hp, 1.0, 1.0]))


def project_anchors(
    anchors: torch.Tensor, ego2img: torch.Tensor, padded_size: tuple[int, int], img_scale: torch.Tensor | None = None
):
    """Project the BEV anchors into every camera of every sample (fp32, outside autocast).

    Args:
        anchors: (Q, Z, 4) homogeneous ego points.
        ego2img: (B, N, 4, 4) image-from-ego of the padded (resized) image.
        padded_size: (H_p, W_p) the normalisation size.
        img_scale: optional precomputed diag(1 / W_p, 1 / H_p, 1, 1) on the device (avoids a host tensor).

    Returns:
        ref: (B, N, Q, Z, 2) normalised (u / W_p, v / H_p); anchors behind a camera are sent far outside.
        mask: (B, N, Q, Z) bool, visible: d > 1e-5 and 0 < u < 1 and 0 < v < 1.
    """
    with torch.autocast(device_type=ego2img.device.type, enabled=False):
        if img_scale is None:
            img_scale = image_scale(padded_size).to(ego2img.device)
        mats = img_scale.float() @ ego2img.float()  # (B, N, 4, 4): rows u / W_p, v / H_p, d, 1
        cam = torch.einsum("bnij,qzj->bnqzi", mats, anchors.float())  # (B, N, Q, Z, 4)
        d = cam[..., 2:3]
        uv = cam[..., :2] / d.clamp(min=DEPTH_EPS)  # normalised by the padded size
        front = d > DEPTH_EPS
        mask = front[..., 0] & (uv > 0).all(-1) & (uv < 1).all(-1)
        ref = torch.where(front, uv.clamp(_FAR, -_FAR), _FAR)
    return ref, mask


class SpatialCrossAttention(nn.Module):
    """BEVFormer SCA with a dense, per-sample masked formulation (static shapes, batchable, exportable).

    out_q = output_proj(sum over cameras hitting q of MSDA_c(q) / max(#hits_q, 1)); camera c hits q if any of q's
    Z anchors is visible in c. The masking is folded into the attention weights, and all cameras go through one
    `grid_sample` call per level (cameras folded into the batch). Offsets and weights come from the query only
    and are shared across cameras; the `num_points` of a head are split evenly over the Z anchors
    (point p belongs to anchor p % Z) and divided by the feature map's (W_f, H_f).
    """

    def __init__(
        self,
        embed_dims: int,
        num_heads: int,
        num_points: int,
        num_anchors: int,
        dropout: float,
        feat_shape: tuple[int, int],
    ):
        super().__init__()
        if num_points % num_anchors:
            raise ValueError(f"num_points {num_points} must be a multiple of num_anchors {num_anchors}")
        self.embed_dims, self.num_heads = embed_dims, num_heads
        self.num_points, self.num_anchors = num_points, num_anchors
        self.sampling_offsets = nn.Linear(embed_dims, num_heads * num_points * 2)
        self.attention_weights = nn.Linear(embed_dims, num_heads * num_points)
        self.value_proj = nn.Linear(embed_dims, embed_dims)
        self.output_proj = nn.Linear(embed_dims, embed_dims)
        self.dropout = nn.Dropout(dropout)
        self.feat_shape = (int(feat_shape[0]), int(feat_shape[1]))
        self.register_buffer(
            "offset_normalizer", torch.tensor([feat_shape[1], feat_shape[0]], dtype=torch.float32), persistent=False
        )  # (W_f, H_f)
        deformable_init(self.sampling_offsets, self.attention_weights, num_heads, 1, num_points)
        xavier_linear_(self.value_proj)
        xavier_linear_(self.output_proj)

    def forward(self, query: torch.Tensor, value: torch.Tensor, ref: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
        """
        Args:
            query: (B, Q, C) BEV queries.
            value: (B, N, S, C) image tokens per camera, S = H_f * W_f.
            ref: (B, N, Q, Z, 2) normalised image reference points per anchor.
            mask: (B, N, Q, Z) anchor visibility.

        Returns:
            (B, Q, C) = query + dropout(output_proj(mean over hit cameras)).
        """
        B, Q, C = query.shape
        N, S = value.shape[1:3]
        M, P, Z = self.num_heads, self.num_points, self.num_anchors
        hf, wf = self.feat_shape
        assert S == hf * wf, (value.shape, self.feat_shape)
        v = self.value_proj(value).view(B * N, S, M, C // M)  # (B*N, S, M, D)
        offsets = self.sampling_offsets(query).view(B, 1, Q, M, P // Z, Z, 2)
        offsets = offsets / self.offset_normalizer.to(offsets.dtype)
        locs = ref[:, :, :, None, None, :, :] + offsets  # (B, N, Q, M, P/Z, Z, 2)
        locs = locs.reshape(B * N, Q, M, 1, P, 2)
        weights = self.attention_weights(query).view(B, Q, M, P).softmax(-1)  # (B, Q, M, P)
        hit = mask.any(-1).to(weights.dtype)  # (B, N, Q)
        cam_w = hit / hit.sum(1, keepdim=True).clamp(min=1.0)  # (B, N, Q)
        weights = weights[:, None] * cam_w[..., None, None]  # (B, N, Q, M, P)
        out = ms_deform_attn(v, [(hf, wf)], locs, weights.view(B * N, Q, M, 1, P))  # (B*N, Q, C)
        out = out.view(B, N, Q, C).sum(1)  # (B, Q, C)
        return query + self.dropout(self.output_proj(out))


class FFN(nn.Module):
    """x + dropout(Linear(dropout(ReLU(Linear(x)))))."""

    def __init__(self, embed_dims: int, ffn_dims: int, dropout: float):
        super().__init__()
        self.layers = nn.Sequential(
            nn.Linear(embed_dims, ffn_dims),
            nn.ReLU(inplace=True),
            nn.Dropout(dropout),
            nn.Linear(ffn_dims, embed_dims),
            nn.Dropout(dropout),
        )

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return x + self.layers(x)


class EncoderLayer(nn.Module):
    """cross_attn -> norm -> self_attn -> norm -> ffn -> norm (post-norm)."""

    def __init__(self, cfg: ModelConfig):
        super().__init__()
        C = cfg.embed_dims
        self.cross_attn = SpatialCrossAttention(
            C, cfg.num_heads, cfg.sca_points, cfg.num_z_anchors, cfg.dropout, cfg.feat_size
        )
        self.norm1 = nn.LayerNorm(C)
        self.self_attn = MSDeformableAttention(C, cfg.num_heads, [tuple(cfg.bev_size)], cfg.bev_sa_points, cfg.dropout)
        self.norm2 = nn.LayerNorm(C)
        self.ffn = FFN(C, cfg.ffn_dims, cfg.dropout)
        self.norm3 = nn.LayerNorm(C)

    def forward(self, query, pos, value, ref_cam, mask, ref_2d):
        """query (B, HW, C), pos (1, HW, C), value (B, N, S, C), ref_cam (B, N, HW, Z, 2), mask (B, N, HW, Z),
        ref_2d (1, HW, 2) -> (B, HW, C)."""
        B = query.shape[0]
        query = self.norm1(self.cross_attn(query, value, ref_cam, mask))
        query = self.norm2(self.self_attn(query, query, ref_2d.expand(B, -1, -1), pos))
        return self.norm3(self.ffn(query))


class PositionEncoder(nn.Module):
    """Learned BEV queries + learned row/column positional encoding, camera and level embeddings, encoder layers.

    The positional encoding holds the column embedding in channels [0, C/2) and the row embedding in [C/2, C).
    """

    def __init__(self, cfg: ModelConfig):
        super().__init__()
        C, (H, W) = cfg.embed_dims, cfg.bev_size
        if C % 2:
            raise ValueError("embed_dims must be even for the row/column positional encoding")
        self.bev_shape, self.feat_shape, self.padded_size = (H, W), tuple(cfg.feat_size), tuple(cfg.padded_size)
        self.num_cams = len(cfg.cameras)
        self.bev_embedding = nn.Embedding(H * W, C)
        self.row_embed = nn.Embedding(H, C // 2)
        self.col_embed = nn.Embedding(W, C // 2)
        self.cams_embeds = nn.Parameter(torch.empty(self.num_cams, C))
        self.level_embeds = nn.Parameter(torch.empty(1, C))  # one level; the official 4 rows used only row 0 (OD-11)
        self.layers = nn.ModuleList(EncoderLayer(cfg) for _ in range(cfg.num_encoder_layers))
        self.register_buffer("anchors", bev_anchor_points(cfg), persistent=False)  # (HW, Z, 4)
        self.register_buffer("ref_2d", bev_ref_2d(cfg)[None], persistent=False)  # (1, HW, 2)
        self.register_buffer("img_scale", image_scale(cfg.padded_size), persistent=False)  # (4, 4)
        self.reset_parameters()

    def reset_parameters(self) -> None:
        """Official transformer init: xavier on every dim > 1 weight of the layers (FFN linears), then the
        deformable attentions re-initialised; camera / level embeddings N(0, 1); embeddings PyTorch default."""
        for layer in self.layers:
            for lin in layer.ffn.layers:
                if isinstance(lin, nn.Linear):
                    xavier_linear_(lin)
        nn.init.normal_(self.cams_embeds)
        nn.init.normal_(self.level_embeds)

    def positional_encoding(self) -> torch.Tensor:
        """(1, H*W, C)."""
        H, W = self.bev_shape
        col = self.col_embed.weight[None, :, :].expand(H, W, -1)  # (H, W, C/2)
        row = self.row_embed.weight[:, None, :].expand(H, W, -1)  # (H, W, C/2)
        return torch.cat([col, row], -1).view(1, H * W, -1)

    def forward(self, feats: torch.Tensor, ego2img: torch.Tensor) -> torch.Tensor:
        """
        Args:
            feats: (B, N, C, H_f, W_f) image features.
            ego2img: (B, N, 4, 4) image-from-ego of the padded image.

        Returns:
            (B, C, H, W) position-aware BEV features F_pos.
        """
        B, N, C, hf, wf = feats.shape
        assert N == self.num_cams and (hf, wf) == self.feat_shape, (feats.shape, self.feat_shape)
        assert ego2img.shape == (B, N, 4, 4), ego2img.shape
        H, W = self.bev_shape
        value = feats.flatten(3).transpose(2, 3)  # (B, N, S, C)
        value = value + self.cams_embeds[None, :, None, :] + self.level_embeds[None, None]
        # (B, N, HW, Z, 2), (B, N, HW, Z)
        ref_cam, mask = project_anchors(self.anchors, ego2img, self.padded_size, self.img_scale)
        query = self.bev_embedding.weight[None].expand(B, -1, -1)  # (B, HW, C)
        pos = self.positional_encoding()  # (1, HW, C)
        for layer in self.layers:
            query = layer(query, pos, value, ref_cam, mask, self.ref_2d)
        return query.transpose(1, 2).reshape(B, C, H, W)  # (B, C, H, W)


def build_encoder(cfg: ModelConfig) -> PositionEncoder:
    return PositionEncoder(cfg)
