"""Import torchvision/timm DenseNet and ResNet weights (e.g. ImageNet) into jtopo's Flax models.

The paper initialises its networks from ImageNet. Checkpoints come as a local file:
`.safetensors` (read with `safetensors.numpy`, no PyTorch needed) or `.pth`/`.pt` (needs
PyTorch). Keys follow torchvision's layout (`features.denseblock1.denselayer1.norm1.weight`,
`layer1.0.downsample.0.weight`, ...), which timm's DenseNet and ResNet share.

Conversion: convolution weights OIHW -> HWIO, linear weights transposed, BatchNorm
`weight/bias/running_mean/running_var` -> `scale/bias/mean/var`. A one-channel (grey) model
takes the RGB stem filter summed over its input channels. Every parameter and statistic of the
target must be found with the right shape, and (with `strict`) every source key must be used;
otherwise a `CheckpointError` names the key.

>>> from flax import nnx
>>> from jtopo.models import DenseNet
>>> net = DenseNet((1, 1), 4, init_features=8, num_classes=3, rngs=nnx.Rngs(0))
>>> sd = to_torch_state_dict(net)           # the torchvision-layout dict of numpy arrays
>>> sd["features.denseblock1.denselayer1.conv2.weight"].shape
(4, 16, 3, 3)
>>> load_torch_weights(DenseNet((1, 1), 4, init_features=8, num_classes=3,
...                             rngs=nnx.Rngs(1)), sd)["loaded"]
36
"""

from __future__ import annotations

import os
import re
from typing import Any, Mapping

import jax.numpy as jnp
import numpy as np
from flax import nnx

from jtopo.errors import CheckpointError
from jtopo.models.baselines import ResNet
from jtopo.models.densenet import DenseNet
from jtopo.models.locnet import LocNet

_LEAF = {"kernel": "weight", "scale": "weight", "bias": "bias", "mean": "running_mean",
         "var": "running_var"}
_WEIGHTS = nnx.Any(nnx.Param, nnx.BatchStat)
_IGNORED_SOURCE = re.compile(r"(^|\.)num_batches_tracked$")
# torchvision < 0.4 DenseNet checkpoints spell `norm1` as `norm.1`.
_LEGACY_DENSE = re.compile(r"^(.*denselayer\d+\.(?:norm|relu|conv))\.((?:[12])\.(?:weight|bias|"
                           r"running_mean|running_var))$")


def read_state_dict(path: str | os.PathLike) -> dict[str, np.ndarray]:
  """Reads a `.safetensors` or `.pth`/`.pt` checkpoint into `{key: numpy array}`.

  `.pth` files may hold the state dict itself or wrap it under `state_dict`/`model`; a
  `module.` prefix (DataParallel) is dropped.
  """
  path = os.fspath(path)
  if not os.path.exists(path):
    raise CheckpointError(path, "no such weight file")
  if path.endswith(".safetensors"):
    from safetensors.numpy import load_file
    try:
      sd = load_file(path)
    except Exception as e:  # safetensors raises its own error types
      raise CheckpointError(path, f"not a readable safetensors file: {e}") from e
  elif path.endswith((".pth", ".pt", ".bin")):
    try:
      import torch
    except ImportError as e:
      raise CheckpointError(path, "reading .pth needs PyTorch (pip install torch); convert the "
                            "file to .safetensors to import without it") from e
    obj = torch.load(path, map_location="cpu", weights_only=True)
    for wrapper in ("state_dict", "model"):
      if isinstance(obj, Mapping) and wrapper in obj and isinstance(obj[wrapper], Mapping):
        obj = obj[wrapper]
    if not isinstance(obj, Mapping):
      raise CheckpointError(path, f"expected a state dict, found {type(obj).__name__}")
    sd = {k: v.detach().cpu().numpy() for k, v in obj.items() if hasattr(v, "detach")}
  else:
    raise CheckpointError(path, "unknown weight file type (expected .safetensors or .pth)")
  return _canonical(sd)


def _canonical(sd: Mapping[str, Any]) -> dict[str, np.ndarray]:
  out = {}
  for k, v in sd.items():
    k = k[len("module."):] if k.startswith("module.") else k
    m = _LEGACY_DENSE.match(k)
    if m:
      k = m.group(1) + m.group(2)
    out[k] = np.asarray(v)
  return out


def _torch_key(model, path: tuple) -> str:
  """The torchvision key of an NNX state path of `model` (a DenseNet or a ResNet)."""
  *mods, leaf = [str(p) for p in path]
  if isinstance(model, DenseNet):
    if mods[0] == "classifier":
      name = "classifier"
    elif mods[0] == "blocks":  # blocks.i.layers.j.<m> -> features.denseblock{i+1}.denselayer{j+1}
      name = (f"features.denseblock{int(mods[1]) + 1}.denselayer{int(mods[3]) + 1}."
              + ".".join(mods[4:]))
    elif mods[0] == "transitions":
      name = f"features.transition{int(mods[1]) + 1}." + ".".join(mods[2:])
    else:
      name = "features." + ".".join(mods)
  else:
    name = ".".join(mods)
  return f"{name}.{_LEAF[leaf]}"


def _target(model):
  if isinstance(model, LocNet):
    return model.backbone
  if isinstance(model, (DenseNet, ResNet)):
    return model
  raise TypeError(f"torchvision weights import into DenseNet, LocNet or ResNet, not "
                  f"{type(model).__name__}")


def _is_head(key: str) -> bool:
  return key.startswith(("classifier.", "fc."))


def _to_flax(src: np.ndarray, like_shape: tuple, key: str, where) -> np.ndarray:
  if src.ndim == 4:  # conv OIHW -> HWIO
    w = src.transpose(2, 3, 1, 0)
    if w.shape != like_shape and w.shape[2] == 3 and like_shape[2] == 1:
      w = w.sum(axis=2, keepdims=True)  # grey model: the RGB filter summed over its channels
  elif src.ndim == 2:  # linear [out, in] -> [in, out]
    w = src.T
  else:
    w = src
  if w.shape != tuple(like_shape):
    raise CheckpointError(where, f"shape mismatch: file has {src.shape} (-> {w.shape} in Flax "
                          f"layout), the model needs {tuple(like_shape)}", key=key)
  return w


def load_torch_weights(model, weights, *, include_head: bool | None = None,
                       strict: bool = True) -> dict:
  """Loads torchvision-layout weights into `model` in place; returns a small report.

  Args:
    model: `DenseNet`, `ResNet`, or `LocNet` (weights go into its `backbone`; its own
      fused head stays freshly initialised).
    weights: a path (`.safetensors`, `.pth`) or a `{key: array}` mapping.
    include_head: import the classifier (`classifier.*` / `fc.*`). `None`: only when the model
      has one of the same shape (ImageNet's 1000 classes into a 1000-class model).
    strict: refuse source keys the model has no place for (other than the head).

  Returns:
    `{"loaded": n, "skipped": [keys of the file not imported]}`.

  Raises:
    CheckpointError: naming the key that is missing from the file, has the wrong shape, or
      (strict) has no place in the model.
  """
  where = os.fspath(weights) if isinstance(weights, (str, os.PathLike)) else "<state dict>"
  sd = read_state_dict(weights) if isinstance(weights, (str, os.PathLike)) else _canonical(weights)
  target = _target(model)
  state = nnx.state(target, _WEIGHTS)
  flat = list(nnx.to_flat_state(state))
  wanted = {}
  for path, var in flat:
    wanted[_torch_key(target, path)] = (path, var)

  def head_matches():
    return all(k in sd and _to_flax_shape_ok(sd[k], v[1].shape)
               for k, v in wanted.items() if _is_head(k))

  use_head = include_head if include_head is not None else head_matches()
  values, used = [], set()
  for key, (path, var) in wanted.items():
    if _is_head(key) and not use_head:
      continue
    if key not in sd:
      raise CheckpointError(where, f"missing from the file (needed by {'.'.join(map(str, path))}"
                            f" of {type(target).__name__})", key=key)
    values.append((var, _to_flax(sd[key], var.shape, key, where)))
    used.add(key)
  skipped = sorted(k for k in sd if k not in used and not _IGNORED_SOURCE.search(k))
  unexpected = [k for k in skipped if not _is_head(k)]
  if strict and unexpected:
    raise CheckpointError(where, f"{len(unexpected)} key(s) of the file have no place in "
                          f"{type(target).__name__} (architecture mismatch?)", key=unexpected[0])
  for var, value in values:  # only once every key checked out: no half-loaded model
    var.set_value(jnp.asarray(value, jnp.float32))
  nnx.update(target, state)
  return {"loaded": len(values), "skipped": skipped}


def _to_flax_shape_ok(src, like_shape) -> bool:
  try:
    _to_flax(src, like_shape, "", None)
    return True
  except CheckpointError:
    return False


def to_torch_state_dict(model) -> dict[str, np.ndarray]:
  """The torchvision-layout state dict of a Flax `DenseNet`/`ResNet`/`LocNet` backbone.

  The inverse of `load_torch_weights` (BatchNorm's `num_batches_tracked` is not written), for
  exporting weights or testing the import without PyTorch.
  """
  target = _target(model)
  out = {}
  for path, var in nnx.to_flat_state(nnx.state(target, _WEIGHTS)):
    w = np.asarray(var.get_value())
    if w.ndim == 4:
      w = w.transpose(3, 2, 0, 1)
    elif w.ndim == 2:
      w = w.T
    out[_torch_key(target, path)] = np.ascontiguousarray(w)
  return out


def save_safetensors(state_dict: Mapping[str, np.ndarray], path: str | os.PathLike) -> None:
  """Writes `{key: array}` as a `.safetensors` file (no PyTorch needed)."""
  from safetensors.numpy import save_file
  save_file({k: np.ascontiguousarray(v) for k, v in state_dict.items()}, os.fspath(path))
