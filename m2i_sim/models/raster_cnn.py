"""Raster CNN: (B, R, H, W) rasters -> (B, hidden) context, trained from scratch.

No pretrained weights can be downloaded here, so both backbones start from random weights.
`small` (cpu preset): a few stride-2 3x3 convs for a ~64x64 raster. `vgg16` (paper preset): the
VGG16 conv stack (13 convs in 5 blocks, max-pool after each) with the first conv taking R channels.
Both end in a global average pool, so any H x W works; the config's raster size is checked upstream.
Without autograd, in eval mode, the `small` backbone runs each conv with its batch norm folded into
it (`FoldedConvs`: the same function up to float rounding, a third fewer ops at batch 1).
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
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


class FoldedConvs:
    """The eval-mode (conv, batch norm, ReLU) triples of a `small_backbone` as convs with the norm folded in:
    w' = w * gamma / sqrt(var + eps), b' = (b - mean) * gamma / sqrt(var + eps) + beta.

    The folded weights are kept with the (storage, version) of every tensor they came from and made again
    when any of those changed (an optimiser step, `load_state_dict`, `.to(device)`), so they always match
    the module's parameters.
    """

    def __init__(self) -> None:
        self._key: tuple[tuple[int, int], ...] = ()
        self._layers: list[tuple[torch.Tensor, torch.Tensor, tuple[int, ...], tuple[int, ...]]] = []

    @staticmethod
    def _triples(backbone: nn.Sequential) -> list[tuple[nn.Conv2d, nn.BatchNorm2d]]:
        layers = list(backbone)
        return [(layers[i], layers[i + 1]) for i in range(0, len(layers), 3)]  # type: ignore[misc]

    def layers(self, backbone: nn.Sequential) -> list[tuple[torch.Tensor, torch.Tensor, tuple[int, ...], tuple[int, ...]]]:
        triples = self._triples(backbone)
        sources = [t for conv, norm in triples
                   for t in (conv.weight, conv.bias, norm.weight, norm.bias, norm.running_mean, norm.running_var)]
        key = tuple((t.data_ptr(), t._version) for t in sources)
        if key != self._key:
            with torch.no_grad():
                self._layers = []
                for conv, norm in triples:
                    scale = norm.weight * torch.rsqrt(norm.running_var + norm.eps)  # (W,)
                    self._layers.append((conv.weight * scale[:, None, None, None],
                                         (conv.bias - norm.running_mean) * scale + norm.bias,
                                         tuple(conv.stride), tuple(conv.padding)))
            self._key = key
        return self._layers


class RasterCNN(nn.Module):
    def __init__(self, config: ModelConfig) -> None:
        super().__init__()
        self.folds_norms = config.raster_backbone != "vgg16"  # the small backbone's (conv, norm, ReLU) triples
        if config.raster_backbone == "vgg16":
            self.backbone, width = vgg16_backbone(config.raster_channels)
        else:
            self.backbone, width = small_backbone(config.raster_channels, config.raster_widths)
        self.head = nn.Sequential(nn.Linear(width, config.hidden), nn.LayerNorm(config.hidden), nn.ReLU())
        self.folded = FoldedConvs()

    def forward(self, raster: torch.Tensor) -> torch.Tensor:
        if self.folds_norms and not self.training and not torch.is_grad_enabled():
            x = raster
            for weight, bias, stride, padding in self.folded.layers(self.backbone):
                x = torch.relu_(F.conv2d(x, weight, bias, stride, padding))  # (B, W_i, H_i, W_i)
        else:
            x = self.backbone(raster)  # (B, W', H', W')
        x = x.mean(dim=(2, 3))  # (B, W')
        return self.head(x)  # (B, H)
