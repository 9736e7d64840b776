"""Multi-scale deformable attention (Deformable DETR) in plain PyTorch.

`ms_deform_attn` is the canonical implementation: one `F.grid_sample` per level (bilinear, zero padding,
`align_corners=False`, grid = 2 * loc - 1), then a weighted sum over the sampling points. It is what mmcv's
pure-PyTorch fallback computes, i.e. the official CPU behaviour. `ms_deform_attn_reference` computes the same
thing with explicit per-point bilinear interpolation in Python loops, independently of `grid_sample`; it is
slow and only used by the tests.

Location convention: sampling locations (..., 2) are (x, y) normalised to [0, 1] over a level's (W, H), i.e.
the `grid_sample` order (along the width first). Pixel centres sit at (i + 0.5) / W.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import torch
import torch.nn.functional as F
from torch import nn

SpatialShapes = Sequence[tuple[int, int]]  # per level (H_l, W_l), static Python ints


def ms_deform_attn(
    value: torch.Tensor,
    spatial_shapes: SpatialShapes,
    sampling_locations: torch.Tensor,
    attention_weights: torch.Tensor,
) -> torch.Tensor:
    """Deformable attention core on `F.grid_sample`.

    Args:
        value: (B, S, M, D) per-head values, S = sum_l H_l * W_l (levels concatenated, row-major).
        spatial_shapes: per level (H_l, W_l).
        sampling_locations: (B, Q, M, L, P, 2) normalised (x, y) in [0, 1] (outside samples zeros).
        attention_weights: (B, Q, M, L, P), normally soft-maxed over L * P.

    Returns:
        (B, Q, M * D)
    """
    B, S, M, D = value.shape
    _, Q, _, L, P, _ = sampling_locations.shape
    assert len(spatial_shapes) == L, "one spatial shape per level"
    assert sum(h * w for h, w in spatial_shapes) == S, "spatial_shapes do not match the value length"
    assert attention_weights.shape == (B, Q, M, L, P)
    out_dtype = value.dtype
    dtype = torch.promote_types(value.dtype, sampling_locations.dtype)  # sample in the locations' precision
    value, attention_weights = value.to(dtype), attention_weights.to(dtype)
    values = value.split([h * w for h, w in spatial_shapes], dim=1)
    grids = 2.0 * sampling_locations.to(dtype) - 1.0
    samples = []
    for lvl, (h, w) in enumerate(spatial_shapes):
        v = values[lvl].flatten(2).transpose(1, 2).reshape(B * M, D, h, w)  # (B*M, D, H_l, W_l)
        g = grids[:, :, :, lvl].transpose(1, 2).flatten(0, 1)  # (B*M, Q, P, 2)
        samples.append(F.grid_sample(v, g, mode="bilinear", padding_mode="zeros", align_corners=False))
    sampled = samples[0] if L == 1 else torch.cat(samples, dim=-1)  # (B*M, D, Q, L*P)
    w = attention_weights.transpose(1, 2).reshape(B * M, 1, Q, L * P)  # (B*M, 1, Q, L*P)
    out = (sampled * w).sum(-1)  # (B*M, D, Q)
    return out.view(B, M * D, Q).transpose(1, 2).contiguous().to(out_dtype)  # (B, Q, M*D)


def ms_deform_attn_reference(
    value: torch.Tensor,
    spatial_shapes: SpatialShapes,
    sampling_locations: torch.Tensor,
    attention_weights: torch.Tensor,
) -> torch.Tensor:
    """Loop reference of `ms_deform_attn`: explicit bilinear interpolation, zero outside the map.

    Same arguments and result. Pixel (i, j) has its centre at ((j + 0.5) / W, (i + 0.5) / H); a location maps to
    the continuous pixel coordinate x = loc_x * W - 0.5, y = loc_y * H - 0.5 (align_corners=False).
    Differentiable in all three tensors (the corner indices are piecewise constant).
    """
    B, S, M, D = value.shape
    _, Q, _, L, P, _ = sampling_locations.shape
    starts = [0]
    for h, w in spatial_shapes:
        starts.append(starts[-1] + h * w)
    rows = []
    for b in range(B):
        per_q = []
        for q in range(Q):
            per_m = []
            for m in range(M):
                acc = value.new_zeros(D)
                for lvl, (h, w) in enumerate(spatial_shapes):
                    vl = value[b, starts[lvl] : starts[lvl + 1], m].view(h, w, D)  # (H_l, W_l, D)
                    for p in range(P):
                        x = sampling_locations[b, q, m, lvl, p, 0] * w - 0.5
                        y = sampling_locations[b, q, m, lvl, p, 1] * h - 0.5
                        x0 = math.floor(x.item())
                        y0 = math.floor(y.item())
                        fx = x - x0
                        fy = y - y0
                        corners = (
                            (y0, x0, (1 - fy) * (1 - fx)),
                            (y0, x0 + 1, (1 - fy) * fx),
                            (y0 + 1, x0, fy * (1 - fx)),
                            (y0 + 1, x0 + 1, fy * fx),
                        )
                        sample = value.new_zeros(D)
                        for yi, xi, wt in corners:
                            if 0 <= yi < h and 0 <= xi < w:
                                sample = sample + wt * vl[yi, xi]
                        acc = acc + attention_weights[b, q, m, lvl, p] * sample
                per_m.append(acc)
            per_q.append(torch.cat(per_m))
        rows.append(torch.stack(per_q))
    return torch.stack(rows)  # (B, Q, M*D)


def deformable_init(
    sampling_offsets: nn.Linear, attention_weights: nn.Linear, num_heads: int, num_levels: int, num_points: int
) -> None:
    """Deformable-DETR init: zero offset weights, offset biases on a per-head direction grid scaled by (point + 1),
    zero attention weights and biases."""
    nn.init.zeros_(sampling_offsets.weight)
    thetas = torch.arange(num_heads, dtype=torch.float32) * (2.0 * math.pi / num_heads)
    grid = torch.stack([thetas.cos(), thetas.sin()], -1)  # (M, 2)
    grid = grid / grid.abs().max(-1, keepdim=True)[0]
    grid = grid.view(num_heads, 1, 1, 2).repeat(1, num_levels, num_points, 1)  # (M, L, P, 2)
    grid = grid * torch.arange(1, num_points + 1, dtype=torch.float32).view(1, 1, -1, 1)
    with torch.no_grad():
        if sampling_offsets.bias.device.type != "meta":
            sampling_offsets.bias.copy_(grid.flatten())
    nn.init.zeros_(attention_weights.weight)
    nn.init.zeros_(attention_weights.bias)


def xavier_linear_(layer: nn.Linear) -> None:
    nn.init.xavier_uniform_(layer.weight)
    nn.init.zeros_(layer.bias)


class MSDeformableAttention(nn.Module):
    """Deformable attention block with value/output projections, dropout and the residual (batch first).

    Offsets and weights come from `query + query_pos`; the value carries no positional term. Offsets are divided
    by each level's (W_l, H_l). This is BEVFormer's `CustomMSDeformableAttention` (BEV self-attention and the
    decoder's cross-attention).
    """

    def __init__(
        self, embed_dims: int, num_heads: int, spatial_shapes: SpatialShapes, num_points: int = 4, dropout: float = 0.1
    ):
        super().__init__()
        if embed_dims % num_heads:
            raise ValueError(f"embed_dims {embed_dims} not divisible by num_heads {num_heads}")
        num_levels = len(spatial_shapes)
        self.embed_dims, self.num_heads = embed_dims, num_heads
        self.num_levels, self.num_points = num_levels, num_points
        self.spatial_shapes = [(int(h), int(w)) for h, w in spatial_shapes]
        self.sampling_offsets = nn.Linear(embed_dims, num_heads * num_levels * num_points * 2)
        self.attention_weights = nn.Linear(embed_dims, num_heads * num_levels * num_points)
        self.value_proj = nn.Linear(embed_dims, embed_dims)
        self.output_proj = nn.Linear(embed_dims, embed_dims)
        self.dropout = nn.Dropout(dropout)
        # (L, 2) per level (W_l, H_l), a buffer so that forward creates no host tensors (no H2D copy / sync)
        norm = torch.tensor([[w, h] for h, w in self.spatial_shapes], dtype=torch.float32)
        self.register_buffer("offset_normalizer", norm, persistent=False)
        self.reset_parameters()

    def reset_parameters(self) -> None:
        deformable_init(self.sampling_offsets, self.attention_weights, self.num_heads, self.num_levels, self.num_points)
        xavier_linear_(self.value_proj)
        xavier_linear_(self.output_proj)

    def forward(
        self,
        query: torch.Tensor,
        value: torch.Tensor,
        reference_points: torch.Tensor,
        query_pos: torch.Tensor | None = None,
    ) -> torch.Tensor:
        """
        Args:
            query: (B, Q, C).
            value: (B, S, C), S = sum_l H_l * W_l over the construction-time spatial shapes.
            reference_points: (B, Q, 2) or (B, Q, L, 2), normalised (x along W, y along H) in [0, 1].
            query_pos: (B, Q, C) or (1, Q, C), added to the query for offsets and weights.

        Returns:
            (B, Q, C) = query + dropout(output_proj(attention)).
        """
        B, Q, C = query.shape
        S = value.shape[1]
        M, L, P = self.num_heads, self.num_levels, self.num_points
        q = query if query_pos is None else query + query_pos
        v = self.value_proj(value).view(B, S, M, C // M)  # (B, S, M, D)
        offsets = self.sampling_offsets(q).view(B, Q, M, L, P, 2)
        weights = self.attention_weights(q).view(B, Q, M, L * P).softmax(-1).view(B, Q, M, L, P)
        if reference_points.dim() == 3:
            reference_points = reference_points.unsqueeze(2).expand(B, Q, L, 2)  # (B, Q, L, 2)
        norm = self.offset_normalizer.to(offsets.dtype)[:, None, :]  # (L, 1, 2)
        locs = reference_points[:, :, None, :, None, :] + offsets / norm  # (B, Q, M, L, P, 2)
        out = ms_deform_attn(v, self.spatial_shapes, locs, weights)  # (B, Q, C)
        return query + self.dropout(self.output_proj(out))
