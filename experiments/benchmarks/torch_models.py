"""PyTorch reference networks: the other side of the speed benchmarks and of the weight tests.

* `VONet`, `LocNet`: the same architecture as `jtopo.models.VONet` / `jtopo.models.LocNet`
  (layer for layer, same widths, ELU, dropout positions, BatchNorm momentum and epsilon), so the
  FLOPs per step are the same and a throughput ratio compares the frameworks, not the networks.
  Tensors are NCHW in the API and run in `channels_last` memory format.
* `DenseNet`, `ResNet`: torchvision's models (torchvision itself is not installed), written from
  the DenseNet-BC and ResNet papers with torchvision's attribute names, so their `state_dict()`
  keys are those of torchvision checkpoints; `tests/test_pretrained.py` checks the ImageNet
  weight import end to end with them. They use ReLU and lack LocNet's taps and extra layer, so
  they cannot stand in for `LocNet`.

Importing this module needs `torch==2.13.0` (the CPU build); torch is never a jtopo dependency,
so callers guard the import.
"""

from __future__ import annotations

from collections import OrderedDict

import torch
from torch import nn
import torch.nn.functional as F

from jtopo.models import layers as L
from jtopo.models.densenet import DENSENET_CONFIGS

# PyTorch's momentum is the weight of the new batch statistic: 1 - Flax's decay.
_BN = dict(momentum=1.0 - L.BN_MOMENTUM, eps=L.BN_EPSILON)


def _act(name: str) -> nn.Module:
  return {"elu": nn.ELU, "relu": nn.ReLU}[name]()


class DenseLayer(nn.Module):
  """As `jtopo.models.DenseLayer`: (BN-act-1x1 conv-)BN-act-3x3 conv-dropout."""

  def __init__(self, in_features, growth_rate, bn_size, dropout, act):
    super().__init__()
    mods = []
    c = in_features
    if bn_size is not None:
      width = bn_size * growth_rate
      mods += [nn.BatchNorm2d(c, **_BN), _act(act), nn.Conv2d(c, width, 1, bias=False)]
      c = width
    mods += [nn.BatchNorm2d(c, **_BN), _act(act), nn.Conv2d(c, growth_rate, 3, padding=1,
                                                             bias=False)]
    if dropout:
      mods.append(nn.Dropout(dropout))
    self.body = nn.Sequential(*mods)

  def forward(self, x):
    return self.body(x)


class DenseBlock(nn.Module):
  """torchvision's dense block: each layer sees the concatenation of all earlier features."""

  def __init__(self, num_layers, in_features, growth_rate, bn_size, dropout, act):
    super().__init__()
    self.layers = nn.ModuleList([
        DenseLayer(in_features + i * growth_rate, growth_rate, bn_size, dropout, act)
        for i in range(num_layers)])
    self.out_features = in_features + num_layers * growth_rate

  def forward(self, x):
    return _dense_forward(self.layers, x)


def _dense_forward(layers, x):
  """Each of `layers` sees the concatenation of `x` and every earlier layer's output."""
  feats = [x]
  for layer in layers:
    feats.append(layer(torch.cat(feats, 1)))
  return torch.cat(feats, 1)


def _transition(in_features, out_features, dropout, act):
  mods = [nn.BatchNorm2d(in_features, **_BN), _act(act),
          nn.Conv2d(in_features, out_features, 1, bias=False)]
  if dropout:
    mods.append(nn.Dropout(dropout))
  return nn.Sequential(*mods, nn.AvgPool2d(2, 2))


def _normalize(x, mode="dataset"):
  if mode == "image":  # `jtopo.models.layers.normalize_image(x, "image")`
    mean = x.mean((2, 3), keepdim=True)
    var = (x - mean).square().mean((2, 3), keepdim=True)
    return (x - mean) * torch.rsqrt(var.clamp_min(L.IMAGE_STD_FLOOR ** 2))
  c = x.shape[1]
  mean, std = {3: (L.IMAGENET_MEAN, L.IMAGENET_STD), 1: (L.GRAY_MEAN, L.GRAY_STD)}.get(
      c, ((0.5,) * c, (0.25,) * c))
  mean = torch.tensor(mean, dtype=x.dtype).view(1, c, 1, 1)
  std = torch.tensor(std, dtype=x.dtype).view(1, c, 1, 1)
  return (x - mean) / std


def _mlp(dims, act, dropout, final_linear):
  mods = []
  for i, (a, b) in enumerate(zip(dims[:-1], dims[1:])):
    mods.append(nn.Linear(a, b))
    if i < len(dims) - 2 or not final_linear:
      mods += [_act(act), nn.Dropout(dropout)]
  return nn.Sequential(*mods)


class VONet(nn.Module):
  """`jtopo.models.VONet` in PyTorch: `(img_prev, img_cur) [B, C, H, W] -> [B, 4]`."""

  def __init__(self, in_channels=3, *, stem_features=(32, 64), block_layers=(4, 4, 4),
               fusion_layers=4, growth_rate=16, bn_size=None, compression=0.5,
               spp_levels=(1, 2, 4), hidden=256, head_hidden=128, dropout=0.2, act="elu",
               fc_norm=False, input_norm="dataset", correlation=None, correlation_features=32):
    super().__init__()
    if correlation is not None:
      raise ValueError("the PyTorch reference VONet is the paper's network: it has no cost "
                       f"volume (correlation=None), got correlation={correlation!r}")
    del correlation_features  # the width of the cost volume's convolutions, unused without it
    self.input_norm = L.check_input_norm(input_norm)
    mods = [nn.Conv2d(in_channels, stem_features[0], 7, 2, 3, bias=False),
            nn.BatchNorm2d(stem_features[0], **_BN), _act(act),
            nn.Conv2d(stem_features[0], stem_features[1], 5, 2, 2, bias=False)]
    c = stem_features[1]
    for i, n in enumerate(block_layers):
      block = DenseBlock(n, c, growth_rate, bn_size, dropout, act)
      mods.append(block)
      c = block.out_features
      if i < len(block_layers) - 1:
        out = max(1, int(c * compression))
        mods.append(_transition(c, out, dropout, act))
        c = out
    self.stream = nn.Sequential(*mods)
    self.fusion = DenseBlock(fusion_layers, 2 * c, growth_rate, bn_size, dropout, act)
    c = self.fusion.out_features
    self.norm = nn.BatchNorm2d(c, **_BN)
    self.act = _act(act)
    self.spp_levels = tuple(spp_levels)
    d = c * sum(n * n for n in spp_levels)
    self.fc_norm = nn.BatchNorm1d(d, **_BN) if fc_norm else nn.Identity()
    self.fc = _mlp([d, hidden], act, dropout, False)
    self.translation_head = _mlp([hidden, head_hidden, 2], act, dropout, True)
    self.rotation_head = _mlp([hidden, head_hidden, 2], act, dropout, True)

  def forward(self, img_prev, img_cur):
    b = img_prev.shape[0]
    f = self.stream(_normalize(torch.cat([img_prev, img_cur], 0), self.input_norm))
    f = self.act(self.norm(self.fusion(torch.cat([f[:b], f[b:]], 1))))
    # jtopo flattens each level as [n, n, C]: the same numbers in another order.
    v = torch.cat([F.adaptive_max_pool2d(f, n).flatten(1) for n in self.spp_levels], 1)
    h = self.fc(self.fc_norm(v))
    return torch.cat([self.translation_head(h), self.rotation_head(h)], 1)


class LocNet(nn.Module):
  """`jtopo.models.LocNet` in PyTorch: `img [B, C, H, W] -> logits [B, num_places]`."""

  def __init__(self, num_places, depth=121, *, in_channels=3, hidden=1024, fuse=True,
               dropout=0.2, dense_dropout=0.0, act="elu", growth_rate=None, block_layers=None,
               init_features=None, input_norm="dataset"):
    super().__init__()
    self.input_norm = L.check_input_norm(input_norm)
    std_blocks, std_growth, std_init = DENSENET_CONFIGS.get(depth, (None, 32, 64))
    block_layers = block_layers or std_blocks
    growth_rate = growth_rate or std_growth
    c = init_features or std_init
    self.stem = nn.Sequential(nn.Conv2d(in_channels, c, 7, 2, 3, bias=False),
                              nn.BatchNorm2d(c, **_BN), _act(act), nn.MaxPool2d(3, 2, 1))
    self.blocks, self.transitions = nn.ModuleList(), nn.ModuleList()
    taps = 0
    for i, n in enumerate(block_layers):
      block = DenseBlock(n, c, growth_rate, 4, dense_dropout, act)
      self.blocks.append(block)
      c = block.out_features
      if i < len(block_layers) - 1:
        out = int(c * 0.5)
        self.transitions.append(_transition(c, out, 0.0, act))
        c = out
        taps += out
    self.norm5 = nn.BatchNorm2d(c, **_BN)
    self.act = _act(act)
    self.fuse = fuse
    self.fc = nn.Linear(c + (taps if fuse else 0), hidden)
    self.dropout = nn.Dropout(dropout)
    self.classifier = nn.Linear(hidden, num_places)

  def forward(self, img):
    x = self.stem(_normalize(img, self.input_norm))
    pooled = []
    for i, block in enumerate(self.blocks):
      x = block(x)
      if i < len(self.transitions):
        x = self.transitions[i](x)
        pooled.append(x.mean((2, 3)))
    x = self.act(self.norm5(x))
    pooled = [x.mean((2, 3))] + (pooled if self.fuse else [])
    h = self.act(self.fc(torch.cat(pooled, 1)))
    return self.classifier(self.dropout(h))


def vo_loss(pred, target, beta):
  """Eq. (1) as `jtopo.train.losses.vo_loss`."""
  t = torch.linalg.vector_norm(pred[:, :2] - target[:, :2], dim=1).mean()
  r = torch.linalg.vector_norm(pred[:, 2:] - target[:, 2:], dim=1).mean()
  return t + beta * r


def count_params(model: nn.Module) -> int:
  return sum(p.numel() for p in model.parameters())


# --- torchvision's layout: the weight import's reference ------------------------------------


class _TorchvisionDenseLayer(nn.Module):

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


class _TorchvisionDenseBlock(nn.ModuleDict):

  def __init__(self, num_layers, in_features, growth_rate, bn_size):
    super().__init__()
    for i in range(num_layers):
      self.add_module(f"denselayer{i + 1}",
                      _TorchvisionDenseLayer(in_features + i * growth_rate, growth_rate, bn_size))

  def forward(self, x):
    return _dense_forward(self.values(), x)


class _TorchvisionTransition(nn.Sequential):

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
      mods[f"denseblock{i + 1}"] = _TorchvisionDenseBlock(n, c, growth_rate, bn_size)
      c += n * growth_rate
      if i < len(block_layers) - 1:
        mods[f"transition{i + 1}"] = _TorchvisionTransition(c, c // 2)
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
