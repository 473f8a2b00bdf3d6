"""Data-parallel training: 4 devices compute what 1 device computes.

A child process sees 4 CPU devices (`--xla_force_host_platform_device_count=4`, which must be
set before JAX starts, hence the subprocess). It trains the smoke VONet (BatchNorm and dropout
included) for a few steps with `jtopo.train.steps.Trainer` on a 1-device mesh and on a
4-device mesh, with the same initial parameters and the same global batches, and reports:

  * how the batch and the state are laid out (the batch split along `"data"`, one example a
    device; the parameters replicated),
  * whether the compiled step all-reduces (the gradient sum XLA inserts for the sharded batch),
  * the largest parameter difference between the two runs.
"""

from __future__ import annotations

import json
import os
import pathlib
import subprocess
import sys

import pytest

REPO = pathlib.Path(__file__).resolve().parent.parent
TOLERANCE = 1e-5  # float32 reductions over 4 shards add in another order than over one

_CHILD = r"""
import json
import jax, numpy as np, optax
from flax import nnx
from jax.sharding import PartitionSpec as P
import jtopo
from jtopo import models, pure
from jtopo.train import steps

jtopo.enable_compilation_cache()

assert jax.device_count() == 4, jax.devices()
KW = dict(stem_features=(4, 8), block_layers=(1, 1, 1), fusion_layers=1, growth_rate=4,
          spp_levels=(1, 2), hidden=16, head_hidden=8, dropout=0.2)
B, HW = 4, (24, 32)

def batch(i):
  rng = np.random.default_rng(i)
  return {"img_prev": rng.random((B, *HW, 3), np.float32),
          "img_cur": rng.random((B, *HW, 3), np.float32),
          "target": rng.normal(size=(B, 4)).astype(np.float32)}

def train(devices):
  net = models.build_model("vonet", rngs=nnx.Rngs(0), **KW)
  model_def, params, model_state = pure.split_model(net, "vo")
  trainer = steps.Trainer(model_def, optax.adam(1e-3), steps.make_loss_fn("vo"),
                          mesh=steps.make_mesh(devices))
  state = trainer.init_state(params, model_state)
  info = {}
  for i in range(4):
    b = trainer.shard_batch(batch(i))
    if i == 0:
      x = b["img_prev"]
      info["batch_along_data"] = x.sharding.spec == P("data")
      info["batch_shards"] = sorted(s.data.shape[0] for s in x.addressable_shards)
      info["params_replicated"] = all(l.sharding.is_fully_replicated
                                      for l in jax.tree.leaves(state.params))
      # The trainer's jitted step, compiled once here and then called: its HLO is what runs.
      step = trainer.train_step.lower(state, b).compile()
      info["all_reduce"] = "all-reduce" in step.as_text()
    state, m = step(state, b)
    assert bool(m["finite"])
  info["params_replicated_after"] = all(l.sharding.is_fully_replicated
                                        for l in jax.tree.leaves(state.params))
  info["loss"] = float(m["loss"])
  return jax.device_get((state.params, state.model_state)), info

(p1, s1), one = train(jax.devices()[:1])
(p4, s4), four = train(jax.devices())
diff = max(float(np.max(np.abs(np.asarray(a) - np.asarray(b))))
           for a, b in zip(jax.tree.leaves((p1, s1)), jax.tree.leaves((p4, s4)), strict=True))
moved = max(float(np.max(np.abs(np.asarray(a) - np.asarray(b))))
            for a, b in zip(jax.tree.leaves(p1), jax.tree.leaves(
                pure.split_model(models.build_model("vonet", rngs=nnx.Rngs(0), **KW),
                                 "vo")[1]), strict=True))
print(json.dumps({"one": one, "four": four, "max_abs_diff": diff, "moved": moved}))
"""


@pytest.mark.slow
def test_four_devices_train_to_the_parameters_of_one():
  env = dict(os.environ, JAX_PLATFORMS="cpu",
             XLA_FLAGS=(os.environ.get("XLA_FLAGS", "")
                        + " --xla_force_host_platform_device_count=4").strip())
  p = subprocess.run([sys.executable, "-c", _CHILD], cwd=REPO, env=env, capture_output=True,
                     text=True, timeout=300)
  assert p.returncode == 0, p.stderr[-3000:]
  out = json.loads(p.stdout.strip().splitlines()[-1])
  four, one = out["four"], out["one"]
  # The global batch of 4 is split along the mesh's data axis: one example per device.
  assert four["batch_along_data"] and one["batch_along_data"]
  assert four["batch_shards"] == [1, 1, 1, 1]
  assert one["batch_shards"] == [4]
  assert four["params_replicated"] and four["params_replicated_after"]
  assert four["all_reduce"] and not one["all_reduce"]
  # Training moved the parameters, and 4 devices moved them where 1 device did.
  assert out["moved"] > 1e-4
  assert out["max_abs_diff"] < TOLERANCE, out
  print(f"max |params_4 - params_1| = {out['max_abs_diff']:.3g}")
