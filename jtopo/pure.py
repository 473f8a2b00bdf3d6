"""The pure boundary between Flax NNX modules and jitted functions of pytrees.

Training (`jtopo.train.steps`) and inference (`jtopo.inference`) never call an NNX module
directly inside `jit`: the module is split once, on the host, into

* a `ModelDef` (static: the graph definitions of the train-mode and eval-mode module and the
  model's initial RNG state, which is a constant), and
* two pytrees of arrays, plain nested dicts: `params` (the `nnx.Param` variables) and
  `model_state` (everything else that changes: BatchNorm statistics).

`apply_model(model_def, params, model_state, inputs, train=..., step=...)` merges them inside
the trace, calls the module and returns the output and the new `model_state`, so any JAX program
can `jit`, `vmap` or `grad` through it without knowing about NNX.

Dropout randomness is explicit: every RNG key of the model is folded with the step
(`fold_in(key, step)`) and its counter reset, so the masks of step `t` depend only on the seed
the model was built with and on `t`; a resumed run draws the same masks as an uninterrupted one.
"""

from __future__ import annotations

import dataclasses
from typing import Any

import jax
import jax.numpy as jnp
from flax import nnx

TASKS = ("vo", "place")  # the tasks of `jtopo.models.ModelSpec`

# Which batch fields feed a network, in call order, by task and by what it reads
# (`jtopo.models.ModelSpec.inputs`: "image", "depth" or "rgbd"). Inference and checkpoints read
# them here, without the training code; the targets are the training tasks' (`jtopo.train.tasks`).
INPUT_KEYS = {("vo", "image"): ("img_prev", "img_cur"),
              ("vo", "depth"): ("depth_prev", "depth_cur"),
              ("vo", "rgbd"): ("img_prev", "img_cur", "depth_prev", "depth_cur"),
              ("place", "image"): ("image",), ("place", "depth"): ("depth",)}
# The `inputs` that read the route's depth images.
DEPTH_INPUTS = ("depth", "rgbd")


@dataclasses.dataclass(frozen=True, eq=False)
class ModelDef:
  """The static half of a split model.

  Attributes:
    train_graph, eval_graph: `nnx.GraphDef`s of the module after `model.train()` and
      `model.eval()` (dropout on/off, BatchNorm batch/running statistics).
    rng_state: pure dict of the model's RNG variables (keys and counters), a constant.
    task: `"vo"` (`model(img_prev, img_cur) -> [B, 4]`) or `"place"` (`model(img) -> logits`).
    input_keys: the batch fields the network is called with, in order.
  """
  train_graph: Any
  eval_graph: Any
  rng_state: Any
  task: str
  input_keys: tuple[str, ...]


def split_model(model: nnx.Module, task: str, inputs: str = "image"):
  """Splits `model` into `(ModelDef, params, model_state)` (pure nested dicts of arrays).

  Args:
    model: the NNX network.
    task: `"vo"` or `"place"`.
    inputs: `"image"`, `"depth"` or (VO) `"rgbd"`: which batch fields it reads.
  """
  if (task, inputs) not in INPUT_KEYS:
    known = sorted(i for t, i in INPUT_KEYS if t == task) or ["image"]
    raise ValueError(f"task must be one of {TASKS} and inputs one of {known}, got "
                     f"{task!r}, {inputs!r}")
  model.eval()
  eval_graph, _, _, _ = nnx.split(model, nnx.Param, nnx.RngState, ...)
  model.train()
  train_graph, params, rngs, rest = nnx.split(model, nnx.Param, nnx.RngState, ...)
  return (ModelDef(train_graph, eval_graph, nnx.to_pure_dict(rngs), task,
                   INPUT_KEYS[task, inputs]),
          nnx.to_pure_dict(params), nnx.to_pure_dict(rest))


def _is_key(x) -> bool:
  return jax.dtypes.issubdtype(x.dtype, jax.dtypes.prng_key)


def step_rngs(rng_state, step):
  """The model's RNG state for step `step`: keys `fold_in(key, step)`, counters 0."""
  return jax.tree.map(
      lambda x: jax.random.fold_in(x, step) if _is_key(x) else jnp.zeros_like(x), rng_state)


def merge(model_def: ModelDef, params, model_state, *, train: bool, step=0) -> nnx.Module:
  """The NNX module for `params`/`model_state` (call inside the trace that uses it)."""
  graph = model_def.train_graph if train else model_def.eval_graph
  return nnx.merge(graph, params, step_rngs(model_def.rng_state, step), model_state)


def apply_model(model_def: ModelDef, params, model_state, inputs, *, train: bool, step=0):
  """Runs the network on `inputs` (a tuple, in `model_def.input_keys` order).

  Returns:
    `(output, new_model_state)`: `[B, 4]` Euler6 predictions for `"vo"`, `[B, K]` logits for
    `"place"`; the model state after the call (updated BatchNorm statistics in training).
  """
  model = merge(model_def, params, model_state, train=train, step=step)
  out = model(*inputs)
  new_state = nnx.to_pure_dict(nnx.state(model, nnx.Not(nnx.Any(nnx.Param, nnx.RngState))))
  return out, new_state


def count_params(params) -> int:
  """Number of scalars in a params pytree."""
  return int(sum(x.size for x in jax.tree.leaves(params)))


def flat_shapes(tree) -> dict[str, list[int]]:
  """`{"a/b/kernel": [3, 3, 8, 16], ...}` for a nested dict of arrays (or shape structs)."""
  out = {}
  for path, leaf in jax.tree_util.tree_flatten_with_path(tree)[0]:
    out["/".join(_key_str(k) for k in path)] = [int(d) for d in leaf.shape]
  return out


def _key_str(k) -> str:
  for attr in ("key", "name", "idx"):
    if hasattr(k, attr):
      return str(getattr(k, attr))
  return str(k)
