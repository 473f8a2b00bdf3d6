"""PyTorch reference networks in torchvision's module layout (torchvision itself is unavailable).

Written from the DenseNet-BC and ResNet papers with torchvision's attribute names, so their
`state_dict()` keys are those of torchvision checkpoints. Used by tests/test_pretrained.py to
check the weight import end to end, and available to benchmarks as the PyTorch side. Importing
this module needs torch; callers guard it.
"""

from __future__ import annotations

from collections import OrderedDict

import torch
from torch import nn
import torch.nn.functional as F


class _DenseLayer(nn.Module):

  def __init__(self, in_features, growth_rate, bn_size):
    super().__init__()
    self.norm1 = nn.BatchNorm2d(in_features)
    self.relu1 = nn.ReLU()
    self.conv1 = nn.Conv2d(in_features, bn_size * growth_rate, 1, bias=False)
    self.norm2 = nn.BatchNorm2d(bn_size * growth_rate)
    self.relu2 = nn.ReLU()
    self.conv2 = nn.Conv2d(bn_size * growth_rate, growth_rate, 3, padding=1, bias=False)

  def forward(self, x):
    return self.conv2(self.relu2(self.norm2(self.conv1(self.relu1(self.norm1(x))))))


class _DenseBlock(nn.ModuleDict):

  def __init__(self, num_layers, in_features, growth_rate, bn_size):
    super().__init__()
    for i in range(num_layers):
      self.add_module(f"denselayer{i + 1}",
                      _DenseLayer(in_features + i * growth_rate, growth_rate, bn_size))

  def forward(self, x):
    feats = [x]
    for layer in self.values():
      feats.append(layer(torch.cat(feats, 1)))
    return torch.cat(feats, 1)


class _Transition(nn.Sequential):

  def __init__(self, in_features, out_features):
    super().__init__()
    self.norm = nn.BatchNorm2d(in_features)
    self.relu = nn.ReLU()
    self.conv = nn.Conv2d(in_features, out_features, 1, bias=False)
    self.pool = nn.AvgPool2d(2, 2)


class DenseNet(nn.Module):
  """torchvision.models.DenseNet: `[B, C, H, W]` (normalised) -> logits `[B, num_classes]`."""

  def __init__(self, block_layers=(6, 12, 24, 16), growth_rate=32, init_features=64,
               bn_size=4, num_classes=1000, in_channels=3):
    super().__init__()
    mods = OrderedDict([
        ("conv0", nn.Conv2d(in_channels, init_features, 7, 2, 3, bias=False)),
        ("norm0", nn.BatchNorm2d(init_features)),
        ("relu0", nn.ReLU()),
        ("pool0", nn.MaxPool2d(3, 2, 1)),
    ])
    c = init_features
    for i, n in enumerate(block_layers):
      mods[f"denseblock{i + 1}"] = _DenseBlock(n, c, growth_rate, bn_size)
      c += n * growth_rate
      if i < len(block_layers) - 1:
        mods[f"transition{i + 1}"] = _Transition(c, c // 2)
        c //= 2
    mods["norm5"] = nn.BatchNorm2d(c)
    self.features = nn.Sequential(mods)
    self.classifier = nn.Linear(c, num_classes)

  def forward_features(self, x):
    return F.relu(self.features(x))

  def forward(self, x):
    x = F.adaptive_avg_pool2d(self.forward_features(x), 1).flatten(1)
    return self.classifier(x)


class BasicBlock(nn.Module):
  expansion = 1

  def __init__(self, in_features, width, stride=1, downsample=None):
    super().__init__()
    self.conv1 = nn.Conv2d(in_features, width, 3, stride, 1, bias=False)
    self.bn1 = nn.BatchNorm2d(width)
    self.relu = nn.ReLU()
    self.conv2 = nn.Conv2d(width, width, 3, 1, 1, bias=False)
    self.bn2 = nn.BatchNorm2d(width)
    self.downsample = downsample

  def forward(self, x):
    y = self.relu(self.bn1(self.conv1(x)))
    y = self.bn2(self.conv2(y))
    return self.relu(y + (x if self.downsample is None else self.downsample(x)))


class Bottleneck(nn.Module):
  expansion = 4

  def __init__(self, in_features, width, stride=1, downsample=None):
    super().__init__()
    self.conv1 = nn.Conv2d(in_features, width, 1, bias=False)
    self.bn1 = nn.BatchNorm2d(width)
    self.conv2 = nn.Conv2d(width, width, 3, stride, 1, bias=False)
    self.bn2 = nn.BatchNorm2d(width)
    self.conv3 = nn.Conv2d(width, width * 4, 1, bias=False)
    self.bn3 = nn.BatchNorm2d(width * 4)
    self.relu = nn.ReLU()
    self.downsample = downsample

  def forward(self, x):
    y = self.relu(self.bn1(self.conv1(x)))
    y = self.relu(self.bn2(self.conv2(y)))
    y = self.bn3(self.conv3(y))
    return self.relu(y + (x if self.downsample is None else self.downsample(x)))


class ResNet(nn.Module):
  """torchvision.models.ResNet (v1.5): `[B, C, H, W]` (normalised) -> `[B, num_classes]`."""

  def __init__(self, block, stage_blocks, widths=(64, 128, 256, 512), num_classes=1000,
               in_channels=3):
    super().__init__()
    self.conv1 = nn.Conv2d(in_channels, widths[0], 7, 2, 3, bias=False)
    self.bn1 = nn.BatchNorm2d(widths[0])
    self.relu = nn.ReLU()
    self.maxpool = nn.MaxPool2d(3, 2, 1)
    c = widths[0]
    for i, (w, n) in enumerate(zip(widths, stage_blocks)):
      blocks = []
      for j in range(n):
        stride = 2 if (j == 0 and i > 0) else 1
        down = None
        if stride != 1 or c != w * block.expansion:
          down = nn.Sequential(nn.Conv2d(c, w * block.expansion, 1, stride, bias=False),
                               nn.BatchNorm2d(w * block.expansion))
        blocks.append(block(c, w, stride, down))
        c = w * block.expansion
      setattr(self, f"layer{i + 1}", nn.Sequential(*blocks))
    self.num_stages = len(widths)
    self.avgpool = nn.AdaptiveAvgPool2d(1)
    self.fc = nn.Linear(c, num_classes)

  def forward(self, x):
    x = self.maxpool(self.relu(self.bn1(self.conv1(x))))
    for i in range(self.num_stages):
      x = getattr(self, f"layer{i + 1}")(x)
    return self.fc(self.avgpool(x).flatten(1))


def randomize_batchnorm(model: nn.Module, seed: int = 0) -> None:
  """Gives every BatchNorm non-trivial statistics and affine terms, so eval-mode outputs test
  the import of all four tensors (fresh ones are mean 0, var 1, weight 1, bias 0)."""
  g = torch.Generator().manual_seed(seed)
  with torch.no_grad():
    for m in model.modules():
      if isinstance(m, nn.BatchNorm2d):
        n = m.num_features
        m.running_mean.copy_(torch.randn(n, generator=g) * 0.1)
        m.running_var.copy_(torch.rand(n, generator=g) + 0.5)
        m.weight.copy_(torch.rand(n, generator=g) + 0.5)
        m.bias.copy_(torch.randn(n, generator=g) * 0.1)
