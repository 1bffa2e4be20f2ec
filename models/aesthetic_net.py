"""A compact CNN for image aesthetics, trained from scratch on PARA (no pretrained weights exist here).

Why this shape: aesthetics is mostly global (composition, colour, light) with a strong low-level quality part (blur,
noise, exposure). So the network is a small depthwise-separable pyramid (MobileNet-style, cheap on a 2-core CPU) whose
head pools at several scales: global average + global max of the last stage (content / salient parts), a 2x2 average
grid of the last stage (coarse layout: where things are, for composition), and the global average and standard deviation
of an early stage (low-level statistics: sharpness, noise, contrast). Two regression heads: aesthetic mean and quality
mean (both 1..5).
"""

from __future__ import annotations

import torch
from torch import nn


def conv_bn(cin: int, cout: int, k: int = 3, stride: int = 1, groups: int = 1) -> nn.Sequential:
    return nn.Sequential(
        nn.Conv2d(cin, cout, k, stride, k // 2, groups=groups, bias=False), nn.BatchNorm2d(cout), nn.ReLU(inplace=True)
    )


class SepBlock(nn.Module):
    """Depthwise 3x3 + pointwise 1x1, with a residual connection when the shape is kept."""

    def __init__(self, cin: int, cout: int, stride: int = 1):
        super().__init__()
        self.dw = conv_bn(cin, cin, 3, stride, groups=cin)
        self.pw = nn.Sequential(nn.Conv2d(cin, cout, 1, bias=False), nn.BatchNorm2d(cout))
        self.residual = stride == 1 and cin == cout
        self.act = nn.ReLU(inplace=True)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        y = self.pw(self.dw(x))
        return self.act(y + x if self.residual else y)


class AestheticNet(nn.Module):
    """Input: (N, 3, S, S) float, RGB, (x/255 - mean) / std. Output: (N, 2) = (aesthetic mean, quality mean) on 1..5."""

    MEAN = (0.485, 0.456, 0.406)
    STD = (0.229, 0.224, 0.225)

    def __init__(self, width: float = 1.0, dropout: float = 0.2, channels: tuple[int, ...] = (16, 32, 80, 160, 320)):
        super().__init__()
        c = [max(8, int(round(v * width))) for v in channels]
        self.stem = conv_bn(3, c[0], 3, 2)  # /2 (one conv: full-resolution layers dominate CPU time)
        self.stage1 = nn.Sequential(SepBlock(c[0], c[1], 2), SepBlock(c[1], c[1]))  # /4
        self.stage2 = nn.Sequential(SepBlock(c[1], c[2], 2), SepBlock(c[2], c[2]))  # /8
        self.stage3 = nn.Sequential(SepBlock(c[2], c[3], 2), SepBlock(c[3], c[3]), SepBlock(c[3], c[3]))  # /16
        self.stage4 = nn.Sequential(SepBlock(c[3], c[4], 2), SepBlock(c[4], c[4]))  # /32
        feat = c[4] * 2 + c[4] * 4 + c[1] * 2 + c[2] * 2
        self.head = nn.Sequential(nn.Linear(feat, 256), nn.ReLU(inplace=True), nn.Dropout(dropout))
        self.out = nn.Linear(256, 2)
        nn.init.zeros_(self.out.weight)
        with torch.no_grad():
            self.out.bias.copy_(torch.tensor([2.9, 3.0]))  # PARA label means, so training starts centred

    def features(self, x: torch.Tensor) -> torch.Tensor:
        x = self.stem(x)
        s1 = self.stage1(x)
        s2 = self.stage2(s1)
        s4 = self.stage4(self.stage3(s2))
        low = []
        for s in (s1, s2):
            mu = s.mean(dim=(2, 3))
            sd = (s.pow(2).mean(dim=(2, 3)) - mu.pow(2)).clamp_min(1e-6).sqrt()
            low += [mu, sd]
        grid = nn.functional.adaptive_avg_pool2d(s4, 2).flatten(1)
        return torch.cat([s4.mean(dim=(2, 3)), s4.amax(dim=(2, 3)), grid] + low, dim=1)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.out(self.head(self.features(x)))
