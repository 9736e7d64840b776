"""Progressive decoder with structural query generation, dynamic query insertion and the per-layer heads.

Queries are point queries in instance-major order (token n * P + m). Layer l runs at P_l = schedule[l] points per
instance; after every layer where the schedule goes P -> 2P - 1 a midpoint is inserted between neighbours in the
refined reference points (normalised space), the positional queries and the content queries.
Points are normalised (u, v) = ((x - x0) / (x1 - x0), (y - y0) / (y1 - y0)); the BEV memory is sampled with the
grid_sample order (v, u).
"""

from __future__ import annotations

import copy

import torch
from torch import nn

from scalablemap.model.config import ModelConfig
from scalablemap.model.encoder import FFN
from scalablemap.model.msda import MSDeformableAttention

CLS_PRIOR_BIAS = -4.595  # -log((1 - 0.01) / 0.01)


def insert_midpoints(x: torch.Tensor) -> torch.Tensor:
    """(B, N, P, C) -> (B, N, 2P - 1, C): (p0, (p0 + p1) / 2, p1, ..., p_{P-1}). Keeps the official rule."""
    mid = 0.5 * (x[:, :, :-1] + x[:, :, 1:])  # (B, N, P-1, C)
    out = torch.stack([x[:, :, :-1], mid], dim=3).flatten(2, 3)  # (B, N, 2P-2, C)
    return torch.cat([out, x[:, :, -1:]], dim=2)


def inverse_sigmoid(x: torch.Tensor, eps: float = 1e-5) -> torch.Tensor:
    x = x.clamp(0, 1)
    return torch.log(x.clamp(min=eps) / (1 - x).clamp(min=eps))


def insertion_steps(schedule: tuple[int, ...]) -> tuple[bool, ...]:
    """For each layer but the last: insert midpoints after it (P -> 2P - 1) or keep the density (P -> P)."""
    steps = []
    for a, b in zip(schedule, schedule[1:]):
        if b == a:
            steps.append(False)
        elif b == 2 * a - 1:
            steps.append(True)
        else:
            raise ValueError(f"schedule step {a} -> {b} must keep P or go to 2P - 1")
    return tuple(steps)


class DecoderLayer(nn.Module):
    """self_attn -> norm -> deformable cross_attn -> norm -> ffn -> norm (post-norm, batch first)."""

    def __init__(
        self, embed_dims: int, num_heads: int, ffn_dims: int, num_points: int, dropout: float, bev_size: tuple[int, int]
    ):
        super().__init__()
        self.self_attn = nn.MultiheadAttention(embed_dims, num_heads, dropout=dropout, batch_first=True)
        self.drop = nn.Dropout(dropout)
        self.norm1 = nn.LayerNorm(embed_dims)
        self.cross_attn = MSDeformableAttention(embed_dims, num_heads, [tuple(bev_size)], num_points, dropout)
        self.norm2 = nn.LayerNorm(embed_dims)
        self.ffn = FFN(embed_dims, ffn_dims, dropout)
        self.norm3 = nn.LayerNorm(embed_dims)

    def forward(self, x: torch.Tensor, pos: torch.Tensor, memory: torch.Tensor, ref: torch.Tensor) -> torch.Tensor:
        """
        Args:
            x, pos: (B, T, C) content and positional queries, T = N * P.
            memory: (B, H*W, C) BEV memory.
            ref: (B, T, 2) normalised (u, v) reference points.
        """
        q = x + pos
        x = self.norm1(x + self.drop(self.self_attn(q, q, x, need_weights=False)[0]))
        x = self.norm2(self.cross_attn(x, memory, ref.flip(-1), pos))  # (v, u): grid_sample order
        return self.norm3(self.ffn(x))


def _cls_branch(C: int, num_classes: int) -> nn.Sequential:
    head = nn.Sequential(
        nn.Linear(C, C),
        nn.LayerNorm(C),
        nn.ReLU(inplace=True),
        nn.Linear(C, C),
        nn.LayerNorm(C),
        nn.ReLU(inplace=True),
        nn.Linear(C, num_classes),
    )
    nn.init.constant_(head[-1].bias, CLS_PRIOR_BIAS)
    return head


def _reg_branch(C: int) -> nn.Sequential:
    return nn.Sequential(
        nn.Linear(C, C), nn.ReLU(inplace=True), nn.Linear(C, C), nn.ReLU(inplace=True), nn.Linear(C, 2)
    )


class MapDecoder(nn.Module):
    """Query generation, the decoder layers with iterative refinement and midpoint insertion, and the heads.

    Args:
        embed_dims, num_heads, ffn_dims, num_points (deformable points), dropout: layer sizes.
        num_instances: N instance queries.
        points_schedule: P_l per layer (each step P or 2P - 1).
        num_classes: classification outputs.
        bev_size: (H, W) of the memory.
        head_offset: "double" (official, OD-13: points = sigmoid(logit(ref_{l+1}) + delta_l)) or "single"
            (MapTR: points = sigmoid(logit(ref_l) + delta_l)).
    """

    def __init__(
        self,
        embed_dims: int,
        num_heads: int,
        ffn_dims: int,
        num_points: int,
        dropout: float,
        num_instances: int,
        points_schedule: tuple[int, ...],
        num_classes: int,
        bev_size: tuple[int, int],
        head_offset: str = "double",
    ):
        super().__init__()
        if head_offset not in ("double", "single"):
            raise ValueError(f"head_offset must be 'double' or 'single', got {head_offset!r}")
        C = embed_dims
        self.embed_dims, self.num_instances = C, num_instances
        self.schedule = tuple(points_schedule)
        self.inserts = insertion_steps(self.schedule)
        self.double_offset = head_offset == "double"
        P0 = self.schedule[0]
        self.instance_embedding = nn.Embedding(num_instances, 2 * C)
        self.pts_embedding = nn.Embedding(num_instances * P0, 2 * C)
        self.reference_points = nn.Linear(C, 2)
        self.layers = nn.ModuleList(
            DecoderLayer(C, num_heads, ffn_dims, num_points, dropout, bev_size) for _ in self.schedule
        )
        cls, reg = _cls_branch(C, num_classes), _reg_branch(C)  # deep copies: identical init, as official
        self.cls_branches = nn.ModuleList(copy.deepcopy(cls) for _ in self.schedule)
        self.reg_branches = nn.ModuleList(copy.deepcopy(reg) for _ in self.schedule)
        self.reset_parameters()

    def reset_parameters(self) -> None:
        """Official: xavier on the layers' dim > 1 weights (MHA, FFN) and the reference Linear (bias 0); the
        deformable attentions keep their Deformable-DETR init; embeddings and heads the PyTorch default."""
        for layer in self.layers:
            nn.init.xavier_uniform_(layer.self_attn.in_proj_weight)
            nn.init.xavier_uniform_(layer.self_attn.out_proj.weight)
            for lin in layer.ffn.layers:
                if isinstance(lin, nn.Linear):
                    nn.init.xavier_uniform_(lin.weight)
        nn.init.xavier_uniform_(self.reference_points.weight)
        nn.init.zeros_(self.reference_points.bias)

    def initial_queries(self, batch_size: int) -> tuple[torch.Tensor, torch.Tensor]:
        """Structural queries: instance row + point row, split into (query_pos, content), each (B, N * P0, C)."""
        N, P, C = self.num_instances, self.schedule[0], self.embed_dims
        query = self.instance_embedding.weight[:, None, :] + self.pts_embedding.weight.view(N, P, 2 * C)
        query = query.view(1, N * P, 2 * C).expand(batch_size, -1, -1)  # (B, N*P, 2C)
        return query[..., :C], query[..., C:]

    def forward(self, memory: torch.Tensor) -> dict:
        """
        Args:
            memory: (B, H*W, C) BEV memory.

        Returns:
            {"pred_logits": (B, N, num_classes), "pred_points": (B, N, P_last, 2) in [0, 1],
             "aux_outputs": [{"pred_logits", "pred_points"} for the earlier layers, in layer order]}
        """
        B, _, C = memory.shape
        N = self.num_instances
        pos, x = self.initial_queries(B)
        pos, x = pos.to(memory.dtype), x.to(memory.dtype)
        ref = self.reference_points(pos).float().sigmoid()  # (B, T, 2), fp32 also under autocast
        outputs = []
        for lid, layer in enumerate(self.layers):
            assert x.shape[1] == N * self.schedule[lid], (x.shape, self.schedule[lid])
            x = layer(x, pos, memory, ref)  # (B, T, C)
            delta = self.reg_branches[lid](x).float()  # (B, T, 2); refinement kept in fp32
            new_ref = (delta + inverse_sigmoid(ref)).sigmoid().detach()
            base = new_ref if self.double_offset else ref
            points = (inverse_sigmoid(base) + delta).sigmoid()
            P = self.schedule[lid]
            logits = self.cls_branches[lid](x.view(B, N, P, C).mean(2)).float()  # (B, N, num_classes)
            outputs.append({"pred_logits": logits, "pred_points": points.view(B, N, P, 2)})
            ref = new_ref
            if lid < len(self.inserts) and self.inserts[lid]:
                ref, pos, x = (insert_midpoints(t.reshape(B, N, P, -1)).flatten(1, 2) for t in (ref, pos, x))
        final = outputs[-1]
        return {"pred_logits": final["pred_logits"], "pred_points": final["pred_points"], "aux_outputs": outputs[:-1]}


def build_decoder(cfg: ModelConfig) -> MapDecoder:
    schedule = tuple(cfg.effective_schedule)
    assert len(schedule) == cfg.num_decoder_layers and schedule[-1] == cfg.num_points, (schedule, cfg.num_points)
    return MapDecoder(
        cfg.embed_dims,
        cfg.num_heads,
        cfg.ffn_dims,
        cfg.dec_points,
        cfg.dropout,
        cfg.num_instances,
        schedule,
        cfg.num_classes,
        cfg.bev_size,
        cfg.head_offset,
    )
