"""ImageNet weight import: torchvision-layout PyTorch models -> jtopo's Flax models, same outputs.

The PyTorch side is `experiments/benchmarks/torch_models.py` (torchvision's layout). Tests that
need torch skip without it, and fail instead under `JTOPO_REQUIRE_TORCH=1` (CI).
"""

from __future__ import annotations

import numpy as np
import pytest
from flax import nnx

from jtopo.errors import CheckpointError
from jtopo.models import DenseNet, LocNet, ResNet
from jtopo.models import layers as L
from jtopo.models import pretrained
from tests.conftest import require_torch

TINY_DENSE = dict(block_layers=(2, 1, 2), growth_rate=4, init_features=8)


def _images(seed, shape=(2, 64, 48, 3)):
  return np.random.default_rng(seed).uniform(0, 1, shape).astype(np.float32)


def _torch_logits(torch, net, x, features=False):
  mean, std = np.array(L.IMAGENET_MEAN, np.float32), np.array(L.IMAGENET_STD, np.float32)
  xt = torch.from_numpy(((x - mean) / std).transpose(0, 3, 1, 2).copy())
  with torch.no_grad():
    y = net.forward_features(xt) if features else net(xt)
  y = y.numpy()
  return y.transpose(0, 2, 3, 1) if features else y


def _save_both(torch, net, tmp_path):
  from safetensors.torch import save_file
  st, pth = tmp_path / "w.safetensors", tmp_path / "w.pth"
  save_file({k: v.contiguous() for k, v in net.state_dict().items()}, str(st))
  torch.save(net.state_dict(), str(pth))
  return st, pth


@pytest.mark.parametrize("fmt", ["safetensors", "pth"])
def test_densenet_import_matches_torch(tmp_path, fmt):
  torch = require_torch()
  from experiments.benchmarks import torch_models as tr
  ref = tr.DenseNet(TINY_DENSE["block_layers"], TINY_DENSE["growth_rate"],
                    TINY_DENSE["init_features"], bn_size=2, num_classes=7)
  tr.randomize_batchnorm(ref)
  ref.eval()
  st, pth = _save_both(torch, ref, tmp_path)
  net = DenseNet(TINY_DENSE["block_layers"], TINY_DENSE["growth_rate"],
                 init_features=TINY_DENSE["init_features"], bn_size=2, num_classes=7,
                 act="relu", rngs=nnx.Rngs(0))
  report = pretrained.load_torch_weights(net, st if fmt == "safetensors" else pth)
  assert report["skipped"] == []
  net.eval()
  x = _images(0)
  err = np.max(np.abs(np.asarray(nnx.jit(lambda m, x: m(x))(net, x)) -
                      _torch_logits(torch, ref, x)))
  assert err < 1e-4, err


@pytest.mark.parametrize("depth", [34, 50])
def test_resnet_import_matches_torch(tmp_path, depth):
  torch = require_torch()
  from experiments.benchmarks import torch_models as tr
  block = tr.BasicBlock if depth == 34 else tr.Bottleneck
  ref = tr.ResNet(block, (1, 2, 1, 1), widths=(8, 8, 16, 16), num_classes=5)
  tr.randomize_batchnorm(ref, seed=depth)
  ref.eval()
  st, _ = _save_both(torch, ref, tmp_path)
  net = ResNet(5, depth, widths=(8, 8, 16, 16), stage_blocks=(1, 2, 1, 1), rngs=nnx.Rngs(0))
  pretrained.load_torch_weights(net, st)
  net.eval()
  x = _images(1, (2, 64, 64, 3))
  err = np.max(np.abs(np.asarray(nnx.jit(lambda m, x: m(x))(net, x)) -
                      _torch_logits(torch, ref, x)))
  assert err < 1e-4, err


def test_locnet_backbone_takes_imagenet_weights_and_keeps_its_head(tmp_path):
  torch = require_torch()
  from experiments.benchmarks import torch_models as tr
  ref = tr.DenseNet((1, 1, 1, 1), 4, 8, num_classes=1000)
  tr.randomize_batchnorm(ref)
  st, _ = _save_both(torch, ref, tmp_path)
  net = LocNet(6, block_layers=(1, 1, 1, 1), growth_rate=4, init_features=8, hidden=16,
               rngs=nnx.Rngs(0))
  head_before = np.asarray(net.classifier.kernel[...]).copy()
  report = pretrained.load_torch_weights(net, st)
  assert report["skipped"] == ["classifier.bias", "classifier.weight"]
  sd = ref.state_dict()
  np.testing.assert_array_equal(
      np.asarray(net.backbone.blocks[2].layers[0].conv2.kernel[...]),
      sd["features.denseblock3.denselayer1.conv2.weight"].numpy().transpose(2, 3, 1, 0))
  np.testing.assert_array_equal(np.asarray(net.backbone.norm5.var[...]),
                                sd["features.norm5.running_var"].numpy())
  np.testing.assert_array_equal(np.asarray(net.classifier.kernel[...]), head_before)


def test_grey_model_sums_the_rgb_stem(tmp_path):
  torch = require_torch()
  from experiments.benchmarks import torch_models as tr
  ref = tr.DenseNet((1, 1), 4, 8, num_classes=3)
  net = DenseNet((1, 1), 4, init_features=8, num_classes=3, in_channels=1, rngs=nnx.Rngs(0))
  pretrained.load_torch_weights(net, ref.state_dict())
  np.testing.assert_allclose(
      np.asarray(net.conv0.kernel[...])[:, :, 0],
      ref.state_dict()["features.conv0.weight"].numpy().sum(1).transpose(1, 2, 0), rtol=1e-6)


# Without torch: the round trip through the exported torchvision layout, and the errors.

def _tiny_densenet(seed, **kw):
  return DenseNet((1, 2), 4, init_features=8, num_classes=3, rngs=nnx.Rngs(seed), **kw)


def test_export_import_round_trip_without_torch(tmp_path):
  src = _tiny_densenet(0)
  src.eval()
  path = tmp_path / "densenet.safetensors"
  pretrained.save_safetensors(pretrained.to_torch_state_dict(src), path)
  dst = _tiny_densenet(1)
  dst.eval()
  x = _images(2, (1, 32, 32, 3))
  assert not np.allclose(src(x), dst(x))
  assert pretrained.load_torch_weights(dst, path)["loaded"] == len(
      pretrained.to_torch_state_dict(src))
  np.testing.assert_array_equal(np.asarray(src(x)), np.asarray(dst(x)))


def test_missing_key_is_named(tmp_path):
  sd = pretrained.to_torch_state_dict(_tiny_densenet(0))
  del sd["features.denseblock2.denselayer2.norm2.running_var"]
  with pytest.raises(CheckpointError, match=r"denseblock2\.denselayer2\.norm2\.running_var"):
    pretrained.load_torch_weights(_tiny_densenet(1), sd)


def test_shape_mismatch_is_named_and_leaves_the_model_untouched(tmp_path):
  sd = pretrained.to_torch_state_dict(DenseNet((1, 2), 6, init_features=8, num_classes=3,
                                               rngs=nnx.Rngs(0)))
  path = tmp_path / "other.safetensors"
  pretrained.save_safetensors(sd, path)
  net = _tiny_densenet(1)
  before = np.asarray(net.conv0.kernel[...]).copy()
  with pytest.raises(CheckpointError, match="shape mismatch") as e:
    pretrained.load_torch_weights(net, path)
  assert e.value.key.startswith("features.denseblock1.denselayer1.")
  assert str(path) in str(e.value)
  np.testing.assert_array_equal(np.asarray(net.conv0.kernel[...]), before)


def test_unexpected_keys_are_refused_when_strict():
  sd = pretrained.to_torch_state_dict(_tiny_densenet(0))
  sd["features.denseblock9.denselayer1.conv1.weight"] = np.zeros((1, 1, 1, 1), np.float32)
  with pytest.raises(CheckpointError, match="no place") as e:
    pretrained.load_torch_weights(_tiny_densenet(1), sd)
  assert e.value.key == "features.denseblock9.denselayer1.conv1.weight"
  report = pretrained.load_torch_weights(_tiny_densenet(1), sd, strict=False)
  assert report["skipped"] == ["features.denseblock9.denselayer1.conv1.weight"]


def test_unreadable_files(tmp_path):
  with pytest.raises(CheckpointError, match="no such weight file"):
    pretrained.load_torch_weights(_tiny_densenet(0), tmp_path / "absent.safetensors")
  bad = tmp_path / "bad.safetensors"
  bad.write_bytes(b"not a safetensors file")
  with pytest.raises(CheckpointError, match="safetensors"):
    pretrained.load_torch_weights(_tiny_densenet(0), bad)
