"""The lite backbone: a thin ResNet-FPN with a coarse (1/8) and a fine (1/2) output.

Every stride-2 convolution has a centred odd kernel and the upsampling keeps the stride-2 grids
nested, so cell ``k`` of a map at stride ``s`` sits on input pixel ``s k`` (pixel centres, (0, 0)
the centre of the top-left pixel); :mod:`training.model` relies on that for its coordinates.
The ``full`` config uses kornia's ``ResNetFPN_8_2`` instead.
"""

from __future__ import annotations

import torch.nn.functional as F
from kornia.feature.loftr.backbone.resnet_fpn import BasicBlock, conv1x1, conv3x3
from torch import Tensor, nn


def _upsample2(x: Tensor, like: Tensor) -> Tensor:
    """Upsample by 2 so that output cell ``k`` reads input position ``k / 2`` exactly (the stride-2
    grids are nested: cell ``k`` of the finer map sits on the same pixel as ``k / 2`` of the coarser),
    then crop/pad to the shape of ``like``."""
    h, w = x.shape[2], x.shape[3]
    up = F.interpolate(x, size=(2 * h - 1, 2 * w - 1), mode="bilinear", align_corners=True)
    up = F.pad(up, (0, 1, 0, 1), mode="replicate")
    return up[..., : like.shape[2], : like.shape[3]]


class LiteFPN(nn.Module):
    """Thin ResNet-FPN with outputs at 1/8 (coarse, ``d_coarse`` channels) and 1/2 (fine,
    ``fine_dim`` channels). Most pixels are at 1/2 resolution, so that stage is kept very narrow."""

    def __init__(self, dims: list[int], fine_dim: int, d_coarse: int) -> None:
        super().__init__()
        c2, c4, c8 = dims
        self.stem = nn.Sequential(nn.Conv2d(1, c2, 5, stride=2, padding=2, bias=False),
                                  nn.BatchNorm2d(c2), nn.ReLU(inplace=True))
        self.layer1 = BasicBlock(c2, c2, stride=1)                                        # 1/2
        self.layer2 = nn.Sequential(BasicBlock(c2, c4, stride=2), BasicBlock(c4, c4))     # 1/4
        self.layer3 = nn.Sequential(BasicBlock(c4, c8, stride=2), BasicBlock(c8, c8))     # 1/8
        self.out8 = conv1x1(c8, d_coarse)
        self.lat4 = conv1x1(c4, c4)
        self.top4 = conv1x1(c8, c4)
        self.smooth4 = nn.Sequential(conv3x3(c4, c4), nn.BatchNorm2d(c4), nn.LeakyReLU(), conv3x3(c4, c4))
        self.lat2 = conv1x1(c2, fine_dim)
        self.top2 = conv1x1(c4, fine_dim)
        # one 3x3 conv at 1/2 resolution: a second one would cost as much as the whole 1/8 stage
        self.smooth2 = nn.Sequential(nn.BatchNorm2d(fine_dim), nn.LeakyReLU(), conv3x3(fine_dim, fine_dim))
        for m in self.modules():
            if isinstance(m, nn.Conv2d):
                nn.init.kaiming_normal_(m.weight, mode="fan_out", nonlinearity="relu")
            elif isinstance(m, nn.BatchNorm2d):
                nn.init.constant_(m.weight, 1)
                nn.init.constant_(m.bias, 0)

    def forward(self, x: Tensor) -> list[Tensor]:
        """(B, 1, H, W) -> [coarse (B, d_coarse, H/8, W/8), fine (B, fine_dim, H/2, W/2)]."""
        x1 = self.layer1(self.stem(x))
        x2 = self.layer2(x1)
        x3 = self.layer3(x2)
        c8 = self.out8(x3)
        f4 = self.smooth4(self.lat4(x2) + _upsample2(self.top4(x3), x2))
        f2 = self.smooth2(self.lat2(x1) + _upsample2(self.top2(f4), x1))
        return [c8, f2]
