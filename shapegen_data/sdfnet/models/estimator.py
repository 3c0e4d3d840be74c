"""The 2.5D sketch estimator: a U-Net with a ResNet-18 encoder (MarrNet / GenRe's U-ResNet18)
that predicts normalized depth, surface normals and the silhouette from an RGB image, and
:class:`SketchFromEstimate`, the ``est`` input SDFNet is fed from it."""

from __future__ import annotations

import torch
from torch import nn
from torch.nn import functional as F

from ..inputs import compose_sketch
from .resnet import ResNet18


def _conv_bn_relu(c_in: int, c_out: int) -> nn.Sequential:
    return nn.Sequential(nn.Conv2d(c_in, c_out, 3, 1, 1, bias=False), nn.BatchNorm2d(c_out),
                         nn.ReLU(inplace=True))


class UpBlock(nn.Module):
    """Upsample to the skip's size, concatenate the skip, two 3x3 conv-BN-ReLU."""

    def __init__(self, c_in: int, c_skip: int, c_out: int):
        super().__init__()
        self.conv = nn.Sequential(_conv_bn_relu(c_in + c_skip, c_out), _conv_bn_relu(c_out, c_out))

    def forward(self, x: torch.Tensor, skip: torch.Tensor | None, size=None) -> torch.Tensor:
        size = skip.shape[-2:] if skip is not None else size
        x = F.interpolate(x, size=size, mode="bilinear", align_corners=False)
        if skip is not None:
            x = torch.cat([x, skip], dim=1)
        return self.conv(x)


class SketchEstimator(nn.Module):
    """RGB (B, 3, H, W), ImageNet-normalized -> (B, 5, H, W): channel 0 the normalized depth
    in [0, 1] (the view's planar depth mapped from its (min, max) over the silhouette, as
    GenRe and the original; a sigmoid), channels 1-3 the camera-frame surface normal
    (unit-normalized), channel 4 the silhouette logit."""

    out_channels = 5

    def __init__(self, in_channels: int = 3):
        super().__init__()
        self.encoder = ResNet18(in_channels=in_channels, num_classes=None)
        self.up4 = UpBlock(512, 256, 256)  # stride 32 -> 16
        self.up3 = UpBlock(256, 128, 128)  # -> 8
        self.up2 = UpBlock(128, 64, 64)    # -> 4
        self.up1 = UpBlock(64, 64, 64)     # -> 2
        self.up0 = UpBlock(64, 0, 32)      # -> 1
        self.head = nn.Conv2d(32, self.out_channels, 1)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        x0, x1, x2, x3, x4 = self.encoder.features(x)
        y = self.up4(x4, x3)
        y = self.up3(y, x2)
        y = self.up2(y, x1)
        y = self.up1(y, x0)
        y = self.up0(y, None, size=x.shape[-2:])
        out = self.head(y)
        depth = torch.sigmoid(out[:, :1])
        normal = F.normalize(out[:, 1:4], dim=1)
        return torch.cat([depth, normal, out[:, 4:]], dim=1)


class SketchFromEstimate(nn.Module):
    """The ``est`` input made on the device: a frozen estimator's normalized depth turned into
    absolute depth with the ground-truth silhouette and the view's depth range, and its
    normals there (background as in the ``gt`` input)."""

    def __init__(self, estimator: nn.Module, depth_8bit: bool = False):
        super().__init__()
        self.estimator = estimator.eval().requires_grad_(False)
        self.depth_8bit = bool(depth_8bit)  # the original's 8-bit depth files

    def train(self, mode: bool = True):  # the estimator stays in eval mode
        return self

    @torch.no_grad()
    def forward(self, rgb: torch.Tensor, mask: torch.Tensor, depth_range: torch.Tensor
                ) -> torch.Tensor:
        return compose_sketch(self.estimator(rgb).float(), mask, depth_range,
                              self.depth_8bit)
