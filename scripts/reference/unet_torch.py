"""The tutorial's U-Net decoder in PyTorch, shared by the reference scripts.

Five stages, each: nearest ×2 upsampling, concatenation of the encoder skip (stages 1-4), two
3×3 conv + ReLU; then a 1×1 conv to one channel. Parameter names (`stages.{i}.conv{1,2}`,
`head`) match depthkit's `decoder.*` names.
"""

import torch
import torch.nn.functional as F
from torch import nn


class Stage(nn.Module):
    def __init__(self, c_in, width):
        super().__init__()
        self.conv1 = nn.Conv2d(c_in, width, 3, padding=1)
        self.conv2 = nn.Conv2d(width, width, 3, padding=1)

    def forward(self, x, skip=None):
        x = F.interpolate(x, scale_factor=2, mode="nearest")
        if skip is not None:
            x = torch.cat([x, skip], 1)
        return F.relu(self.conv2(F.relu(self.conv1(x))))


class Decoder(nn.Module):
    def __init__(self, enc_channels, widths):
        super().__init__()
        skips = [enc_channels[3], enc_channels[2], enc_channels[1], enc_channels[0], 0]
        c_prev, stages = enc_channels[4], []
        for w, s in zip(widths, skips):
            stages.append(Stage(c_prev + s, w))
            c_prev = w
        self.stages = nn.ModuleList(stages)
        self.head = nn.Conv2d(c_prev, 1, 1)

    def forward(self, f):
        y = f[4]
        for stage, skip in zip(self.stages, [f[3], f[2], f[1], f[0], None]):
            y = stage(y, skip)
        return self.head(y)
