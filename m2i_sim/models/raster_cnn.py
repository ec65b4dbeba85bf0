"""Raster CNN: (B, R, H, W) rasters -> (B, hidden) context, trained from scratch.

No pretrained weights can be downloaded here, so both backbones start from random weights.
`small` (cpu preset): a few stride-2 3x3 convs for a ~64x64 raster. `vgg16` (paper preset): the
VGG16 conv stack (13 convs in 5 blocks, max-pool after each) with the first conv taking R channels.
Both end in a global average pool, so any H x W works; the config's raster size is checked upstream.
"""

from __future__ import annotations

import torch
from torch import nn

from m2i_sim.models.config import ModelConfig

# VGG16's conv widths ("M" = 2x2 max-pool), as in Simonyan & Zisserman, configuration D.
VGG16_LAYOUT = (64, 64, "M", 128, 128, "M", 256, 256, 256, "M", 512, 512, 512, "M", 512, 512, 512, "M")


def small_backbone(in_channels: int, widths: tuple[int, ...]) -> tuple[nn.Sequential, int]:
    layers: list[nn.Module] = []
    for width in widths:
        layers += [nn.Conv2d(in_channels, width, 3, stride=2, padding=1), nn.BatchNorm2d(width), nn.ReLU()]
        in_channels = width
    return nn.Sequential(*layers), in_channels


def vgg16_backbone(in_channels: int) -> tuple[nn.Sequential, int]:
    layers: list[nn.Module] = []
    for item in VGG16_LAYOUT:
        if item == "M":
            layers.append(nn.MaxPool2d(2))
        else:
            layers += [nn.Conv2d(in_channels, int(item), 3, padding=1), nn.ReLU()]
            in_channels = int(item)
    return nn.Sequential(*layers), in_channels


class RasterCNN(nn.Module):
    def __init__(self, config: ModelConfig) -> None:
        super().__init__()
        if config.raster_backbone == "vgg16":
            self.backbone, width = vgg16_backbone(config.raster_channels)
        else:
            self.backbone, width = small_backbone(config.raster_channels, config.raster_widths)
        self.head = nn.Sequential(nn.Linear(width, config.hidden), nn.LayerNorm(config.hidden), nn.ReLU())

    def forward(self, raster: torch.Tensor) -> torch.Tensor:
        x = self.backbone(raster)  # (B, W', H', W')
        x = x.mean(dim=(2, 3))  # (B, W')
        return self.head(x)  # (B, H)
