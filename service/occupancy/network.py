"""A small 3-D U-Net over the proxy lattice's feature volume: one occupancy logit per cell.

Three levels (16 / 32 / 64 channels by default), strided convolutions down, trilinear upsampling
and 1x1 fusions up, and a per-cell head that sees the decoder's features and the raw inputs. The
full-resolution stage is one 3x3x3 convolution and the fusions are 1x1: the full-resolution cells
dominate the cost, so that is where the network is thinnest (see ``bench/plan_latency.py``).
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn


def _conv(c_in: int, c_out: int, stride: int = 1) -> nn.Sequential:
    return nn.Sequential(nn.Conv3d(c_in, c_out, 3, stride=stride, padding=1), nn.ReLU(inplace=True))


class OccupancyUNet(nn.Module):
    """Args:
        in_channels: feature channels of the input volume.
        widths: channels of the three levels, finest first.
    """

    def __init__(self, in_channels: int, widths: tuple[int, int, int] = (16, 32, 64)):
        super().__init__()
        w1, w2, w3 = widths
        self.in_channels, self.widths = int(in_channels), tuple(int(w) for w in widths)
        self.enc1 = _conv(in_channels, w1)
        self.enc2 = nn.Sequential(_conv(w1, w2, stride=2), _conv(w2, w2))
        self.enc3 = nn.Sequential(_conv(w2, w3, stride=2), _conv(w3, w3))
        self.fuse2 = nn.Sequential(nn.Conv3d(w3 + w2, w2, 1), nn.ReLU(inplace=True), _conv(w2, w2))
        self.fuse1 = nn.Sequential(nn.Conv3d(w2 + w1, w1, 1), nn.ReLU(inplace=True))
        self.head = nn.Sequential(nn.Conv3d(w1 + in_channels, w1, 1), nn.ReLU(inplace=True), nn.Conv3d(w1, 1, 1))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """[B, C, X, Y, Z] features → [B, X, Y, Z] logits (any X, Y, Z ≥ 1)."""
        f1 = self.enc1(x)
        f2 = self.enc2(f1)
        f3 = self.enc3(f2)
        up3 = F.interpolate(f3, size=f2.shape[2:], mode="trilinear", align_corners=False)
        d2 = self.fuse2(torch.cat([up3, f2], 1))
        up2 = F.interpolate(d2, size=f1.shape[2:], mode="trilinear", align_corners=False)
        d1 = self.fuse1(torch.cat([up2, f1], 1))
        return self.head(torch.cat([d1, x], 1))[:, 0]


def parameter_count(model: nn.Module) -> int:
    return sum(p.numel() for p in model.parameters())
