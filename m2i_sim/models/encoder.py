"""The fused scene context: VectorNet's target embedding and the raster CNN's, through one MLP layer."""

from __future__ import annotations

import torch
from torch import nn

from m2i_sim.models.config import ModelConfig
from m2i_sim.models.raster_cnn import RasterCNN
from m2i_sim.models.vectornet import VectorNet, attendable


class ContextEncoder(nn.Module):
    """Tensors of one batch -> (context (B, H), polyline embeddings (B, P, H), polyline mask (B, P))."""

    def __init__(self, config: ModelConfig) -> None:
        super().__init__()
        self.vectornet = VectorNet(config)
        self.raster = RasterCNN(config)
        self.fuse = nn.Sequential(nn.Linear(2 * config.hidden, config.hidden), nn.LayerNorm(config.hidden),
                                  nn.ReLU())

    def forward(self, t: dict[str, torch.Tensor]) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        target, polylines = self.vectornet(t["vectors"], t["vector_mask"], t["polyline_mask"])  # (B, H), (B, P, H)
        raster = self.raster(t["raster"])  # (B, H)
        context = self.fuse(torch.cat([target, raster], dim=-1))  # (B, H)
        mask = attendable(t["polyline_mask"], t["vector_mask"])  # (B, P)
        return context, polylines, mask
