"""The tutorial's ResNet U-Net and its loss in PyTorch, shared by the reference scripts.

Decoder: five stages, each nearest ×2 upsampling, concatenation of the encoder skip (stages
1-4), two 3×3 conv + ReLU; then a 1×1 conv to one channel. Parameter names (`encoder.*`,
`decoder.stages.{i}.conv{1,2}`, `decoder.head`) match depthkit's.
"""

import torch
import torch.nn.functional as F
import torchvision
from torch import nn

IMAGENET_MEAN = [0.485, 0.456, 0.406]
IMAGENET_STD = [0.229, 0.224, 0.225]
DECODER_WIDTHS = [1024, 512, 256, 128, 64]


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


class ResNetUNet(nn.Module):
    """torchvision ResNet encoder (no fc) + the decoder, ImageNet normalisation inside."""

    def __init__(self, encoder="resnet18", widths=DECODER_WIDTHS):
        super().__init__()
        enc = getattr(torchvision.models, encoder)(weights=None)
        enc.fc = nn.Identity()  # encoder only: no fc parameters
        self.encoder = enc
        channels = [64, 256, 512, 1024, 2048] if encoder == "resnet50" else [64, 64, 128, 256, 512]
        self.decoder = Decoder(channels, widths)
        self.register_buffer("mean", torch.tensor(IMAGENET_MEAN).view(1, 3, 1, 1), persistent=False)
        self.register_buffer("std", torch.tensor(IMAGENET_STD).view(1, 3, 1, 1), persistent=False)

    def encode(self, x):
        """The normalised input's encoder features [stem, layer1, ..., layer4]."""
        e = self.encoder
        x = (x - self.mean) / self.std
        stem = e.relu(e.bn1(e.conv1(x)))
        l1 = e.layer1(e.maxpool(stem))
        l2 = e.layer2(l1)
        l3 = e.layer3(l2)
        return [stem, l1, l2, l3, e.layer4(l3)]

    def forward(self, x):
        return self.decoder(self.encode(x))


def huber(d):
    a = d.abs()
    return torch.where(a <= 1.0, 0.5 * d * d, a - 0.5)


def masked_loss(pred, target, mask):
    """MSE + 0.1 × Huber (δ = 1), both averaged over the valid pixels."""
    valid = mask > 0.5
    d = torch.where(valid, pred - target, torch.zeros_like(pred))
    n = valid.float().sum().clamp(min=1.0)
    return (d * d).sum() / n + 0.1 * huber(d).sum() / n
