"""VectorNet: polylines of vectors -> one embedding per polyline -> global attention over polylines.

Convention (shared with the feature builder): polyline 0 of every sample is the TARGET agent's
history, so its embedding after global attention is the target's vector context. Padded vectors
(`vector_mask` False) are zeroed before the MLP and can never win a max-pool; padded polylines
(`polyline_mask` False) are never attended to and come out as zeros. Without autograd (no_grad /
inference_mode) the subgraph runs on the real vectors only (`Subgraph.forward_packed`, the same outputs
up to float rounding); with autograd, the padded form (training).
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

from m2i_sim.models.config import ModelConfig


def attendable(polyline_mask: torch.Tensor, vector_mask: torch.Tensor) -> torch.Tensor:
    """(B, P) True for polylines that may be attended to: real ones, and always polyline 0 (the target),
    so that a degenerate sample never gives a fully masked (NaN) attention row."""
    mask = polyline_mask & vector_mask.any(dim=-1)  # (B, P)
    return torch.cat([torch.ones_like(mask[:, :1]), mask[:, 1:]], dim=1)  # (B, P)


class SubgraphLayer(nn.Module):
    """One round: per-vector MLP on [vector features, polyline max-pool of the last round], max-pool again.

    The concatenation [x, pooled] of VectorNet is applied as two linears (W_x x + W_p pooled), which
    is the same map without materialising the (B, P, V, 2H) tensor.
    """

    def __init__(self, in_channels: int, hidden: int, takes_pooled: bool) -> None:
        super().__init__()
        self.linear = nn.Linear(in_channels, hidden)
        self.pooled_linear = nn.Linear(hidden, hidden, bias=False) if takes_pooled else None
        self.norm = nn.LayerNorm(hidden)

    def forward(self, x: torch.Tensor, mask: torch.Tensor,
                pooled: torch.Tensor | None = None) -> tuple[torch.Tensor, torch.Tensor]:
        y = self.linear(x)  # (B, P, V, H)
        if self.pooled_linear is not None and pooled is not None:
            y = y + self.pooled_linear(pooled).unsqueeze(2)  # (B, P, V, H)
        h = F.relu(self.norm(y))  # (B, P, V, H)
        # h >= 0 after the ReLU, so zeroing padded vectors is an exact masked max-pool: a padded vector
        # can never win, and a polyline without real vectors pools to 0.
        pooled = (h * mask.unsqueeze(-1)).amax(dim=2)  # (B, P, H)
        return h, pooled


class Subgraph(nn.Module):
    """Polyline encoder: vectors (B, P, V, C) -> polyline embeddings (B, P, H)."""

    def __init__(self, config: ModelConfig) -> None:
        super().__init__()
        hidden = config.hidden
        self.layers = nn.ModuleList(
            SubgraphLayer(config.vector_channels if i == 0 else hidden, hidden, takes_pooled=i > 0)
            for i in range(config.subgraph_layers))

    def forward(self, vectors: torch.Tensor, vector_mask: torch.Tensor) -> torch.Tensor:
        if not torch.is_grad_enabled():  # inference: the same function on the real vectors only
            return self.forward_packed(vectors, vector_mask)
        x = torch.where(vector_mask.unsqueeze(-1), vectors, 0.0)  # (B, P, V, C), padding (even NaN) -> 0
        pooled = None
        for layer in self.layers:
            x, pooled = layer(x, vector_mask, pooled)  # (B, P, V, H), (B, P, H)
        assert pooled is not None
        return pooled  # (B, P, H)

    def forward_packed(self, vectors: torch.Tensor, vector_mask: torch.Tensor) -> torch.Tensor:
        """`forward` computed on the real vectors only (same outputs up to float rounding; no autograd use).

        A closed-loop sample has ~40% real vectors (agents' 10-step histories and short road pieces in
        V = 16 slots), so the per-vector linears and norms run on ~2.5x fewer rows. The max-pool becomes a
        scatter-max into zeros, which equals the masked max-pool exactly because h >= 0 after the ReLU.
        """
        B, P, V, C = vectors.shape
        real = torch.nonzero(vector_mask.reshape(-1)).squeeze(1)  # (n,) flat (b, p, v) indices of real vectors
        owner = torch.div(real, V, rounding_mode="floor")  # (n,) flat (b, p) polyline of each
        x = vectors.reshape(-1, C).index_select(0, real)  # (n, C)
        pooled = None
        scatter_index = None
        for layer in self.layers:
            y = layer.linear(x)  # (n, H)
            if layer.pooled_linear is not None and pooled is not None:
                y = y + layer.pooled_linear(pooled).index_select(0, owner)  # (n, H)
            x = F.relu(layer.norm(y))  # (n, H)
            if scatter_index is None:
                scatter_index = owner.unsqueeze(1).expand(-1, x.shape[1])  # (n, H)
            pooled = x.new_zeros(B * P, x.shape[1]).scatter_reduce_(0, scatter_index, x, "amax")  # (B P, H)
        assert pooled is not None
        return pooled.view(B, P, -1)  # (B, P, H)


class MaskedAttention(nn.Module):
    """Multi-head attention of queries over keys/values, ignoring keys where `key_mask` is False."""

    def __init__(self, hidden: int, heads: int, dropout: float = 0.0) -> None:
        super().__init__()
        self.heads = heads
        self.query = nn.Linear(hidden, hidden)
        self.key_value = nn.Linear(hidden, 2 * hidden)
        self.out = nn.Linear(hidden, hidden)
        self.dropout = dropout

    def forward(self, queries: torch.Tensor, keys: torch.Tensor, key_mask: torch.Tensor) -> torch.Tensor:
        B, Q, H = queries.shape
        K = keys.shape[1]
        q = self.query(queries).view(B, Q, self.heads, H // self.heads).transpose(1, 2)  # (B, h, Q, H/h)
        k, v = self.key_value(keys).split(H, dim=-1)  # (B, K, H) each
        k = k.view(B, K, self.heads, H // self.heads).transpose(1, 2)  # (B, h, K, H/h)
        v = v.view(B, K, self.heads, H // self.heads).transpose(1, 2)  # (B, h, K, H/h)
        attn_mask = key_mask[:, None, None, :]  # (B, 1, 1, K)
        y = F.scaled_dot_product_attention(q, k, v, attn_mask=attn_mask,
                                           dropout_p=self.dropout if self.training else 0.0)  # (B, h, Q, H/h)
        y = y.transpose(1, 2).reshape(B, Q, H)  # (B, Q, H)
        return self.out(y)


class AttentionBlock(nn.Module):
    """Pre-norm transformer block: masked self-attention over polylines, then an MLP, both residual."""

    def __init__(self, config: ModelConfig) -> None:
        super().__init__()
        hidden = config.hidden
        self.norm1 = nn.LayerNorm(hidden)
        self.attn = MaskedAttention(hidden, config.attention_heads, config.dropout)
        self.norm2 = nn.LayerNorm(hidden)
        self.mlp = nn.Sequential(nn.Linear(hidden, 2 * hidden), nn.ReLU(), nn.Linear(2 * hidden, hidden))

    def forward(self, x: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
        h = self.norm1(x)
        x = x + self.attn(h, h, mask)  # (B, P, H)
        return x + self.mlp(self.norm2(x))  # (B, P, H)


class VectorNet(nn.Module):
    """Subgraph per polyline, then global self-attention; returns (target context, polyline embeddings)."""

    def __init__(self, config: ModelConfig) -> None:
        super().__init__()
        self.subgraph = Subgraph(config)
        self.blocks = nn.ModuleList(AttentionBlock(config) for _ in range(config.attention_layers))
        self.norm = nn.LayerNorm(config.hidden)

    def forward(self, vectors: torch.Tensor, vector_mask: torch.Tensor,
                polyline_mask: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """vectors (B, P, V, C), vector_mask (B, P, V), polyline_mask (B, P) -> (B, H), (B, P, H)."""
        mask = attendable(polyline_mask, vector_mask)  # (B, P)
        x = self.subgraph(vectors, vector_mask)  # (B, P, H)
        for block in self.blocks:
            x = block(x, mask)  # (B, P, H)
        x = self.norm(x)
        x = x * mask.unsqueeze(-1)  # (B, P, H), padded polylines are zeros
        return x[:, 0], x  # (B, H), (B, P, H)
