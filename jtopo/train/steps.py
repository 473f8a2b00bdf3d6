"""The pure, jitted train step, and the prediction functions, data-parallel over a device mesh.

* `Trainer.train_step(state, batch) -> (state, metrics)`: one optimiser update; `metrics` is a
  dict of scalars (`loss`, the loss terms, `grad_norm`, `learning_rate`, `finite`), left on
  the device (the loop fetches them at log steps);
* `sharded_predict(predict)`: a prediction function of `jtopo.inference` (`[B, 4]` Euler6
  predictions or `[B, K]` place probabilities, in eval mode) jitted for the mesh, so that
  evaluation after training and inference from a loaded workdir run the same function;

plain `jax.jit` functions of pytrees (`TrainState` and a dict of arrays). They are designed
for `jax.sharding` from the start: a 1-D `Mesh` with a `"data"` axis over all devices, the batch
sharded along it, the state replicated. The same step serves 1 or N devices (and N hosts, each
passing its own share of the global batch to `shard_batch`); under `jit` XLA inserts the
gradient all-reduce, and BatchNorm's batch statistics cover the global batch, so N devices
compute what one device computes on the same global batch.

Batches have static shapes, so each step compiles once per run; `Trainer.num_traces` counts the
traces and the loop asserts it stays at one.

A non-finite loss or gradient leaves the state unchanged (the update is masked out) and reports
`finite = False`; the host raises `NumericalError` naming the step.
"""

from __future__ import annotations

import collections
from typing import Any, Callable

import flax.struct
import jax
import jax.numpy as jnp
import numpy as np
import optax
from jax.sharding import Mesh, NamedSharding, PartitionSpec as P

from jtopo import pure
from jtopo.train import losses, tasks

DATA_AXIS = "data"


@flax.struct.dataclass
class TrainState:
  """Everything a train step reads and writes, as one pytree.

  Attributes:
    step: `int32 []`, the number of updates done.
    params: nested dict of the `nnx.Param` arrays.
    model_state: nested dict of the other mutable variables (BatchNorm statistics).
    opt_state: the optax state.
  """
  step: jax.Array
  params: Any
  model_state: Any
  opt_state: Any

  @property
  def variables(self) -> dict:
    """`{"params", "model_state"}`: the network's state as `jtopo.inference` takes it."""
    return {"params": self.params, "model_state": self.model_state}


def make_mesh(devices=None) -> Mesh:
  """A 1-D mesh over `devices` (all devices of all processes by default) with axis `"data"`."""
  devices = jax.devices() if devices is None else devices
  return Mesh(np.asarray(devices), (DATA_AXIS,))


def make_loss_fn(task: str, loss: str = "eq1", beta: float = losses.DEFAULT_BETA
                 ) -> Callable[[jax.Array, jax.Array], tuple[jax.Array, dict]]:
  """`(outputs, targets) -> (loss, terms)` for a task and a loss name (`tasks.Task.loss_fn`)."""
  return tasks.get(task).loss_fn(loss, beta)


def sharded_predict(predict: Callable, input_keys, mesh: Mesh | None = None) -> Callable:
  """`predict(variables, *inputs)` jitted for `mesh`, as `(variables, batch) -> outputs`.

  `variables` (`{"params", "model_state"}`) are replicated; the batch's `input_keys` fields
  (host arrays, each process its own part) are sharded along `"data"`, as are the outputs.
  """
  mesh = mesh if mesh is not None else make_mesh()
  replicated, sharded = NamedSharding(mesh, P()), NamedSharding(mesh, P(DATA_AXIS))
  jitted = jax.jit(predict, in_shardings=(replicated, *[sharded] * len(input_keys)),
                   out_shardings=sharded)

  def run(variables, batch: dict):
    return jitted(variables, *(jax.make_array_from_process_local_data(sharded,
                                                                       np.asarray(batch[k]))
                               for k in input_keys))

  return run


class Trainer:
  """The compiled train step of one run.

  Args:
    model_def: from `jtopo.pure.split_model`.
    tx: the optax optimiser.
    loss_fn: `(outputs, targets) -> (loss, terms)`, e.g. from `make_loss_fn`.
    mesh: the device mesh (`make_mesh()` by default).
    learning_rate: the schedule (`step -> lr`) or constant, reported in the metrics.

  Example (a tiny VONet, one update on a batch of two pairs):
    >>> from jtopo import models
    >>> net = models.init_model("vonet", stem_features=(4, 4), block_layers=(1, 1, 1),
    ...                         fusion_layers=1, growth_rate=2, spp_levels=(1,), hidden=4,
    ...                         head_hidden=4)
    >>> model_def, params, model_state = pure.split_model(net, "vo")
    >>> trainer = Trainer(model_def, optax.adam(1e-3), make_loss_fn("vo"))
    >>> state = trainer.init_state(params, model_state)
    >>> images = np.zeros((2, 32, 32, 3), np.float32)
    >>> batch = {"img_prev": images, "img_cur": images,
    ...          "target": np.array([[1.0, 0.0, 0.0, 1.0]] * 2, np.float32)}
    >>> state, metrics = trainer.train_step(state, trainer.shard_batch(batch))
    >>> int(state.step), bool(metrics["finite"]), sorted(metrics)[:3]
    (1, True, ['finite', 'grad_norm', 'learning_rate'])
  """

  def __init__(self, model_def: pure.ModelDef, tx: optax.GradientTransformation,
               loss_fn: Callable, *, mesh: Mesh | None = None,
               learning_rate: Callable | float | None = None):
    self.model_def = model_def
    self.tx = tx
    self.loss_fn = loss_fn
    self.mesh = mesh if mesh is not None else make_mesh()
    self.learning_rate = learning_rate
    self.input_keys = model_def.input_keys
    self.target_key = tasks.get(model_def.task).target_key
    self.replicated = NamedSharding(self.mesh, P())
    self.batch_sharding = NamedSharding(self.mesh, P(DATA_AXIS))
    self.num_traces: collections.Counter = collections.Counter()
    self.train_step = jax.jit(self._train_step,
                              in_shardings=(self.replicated, self.batch_sharding),
                              out_shardings=self.replicated, donate_argnums=(0,))

  @property
  def num_devices(self) -> int:
    return self.mesh.devices.size

  def init_state(self, params, model_state) -> TrainState:
    """A fresh `TrainState` at step 0, replicated over the mesh.

    The arrays are copied: the train step donates its input state, and `params` stays usable.
    """
    # Jitted: eagerly, every distinct parameter shape's zeros would be an XLA compile.
    state = TrainState(step=jnp.zeros((), jnp.int32), params=params, model_state=model_state,
                       opt_state=jax.jit(self.tx.init)(params))
    return jax.device_put(state, self.replicated, may_alias=False)

  def abstract_state(self, params, model_state) -> TrainState:
    """The shapes, dtypes and shardings of `init_state(...)` (for restoring checkpoints)."""
    state = jax.eval_shape(lambda p, s: TrainState(jnp.zeros((), jnp.int32), p, s,
                                                   self.tx.init(p)), params, model_state)
    return jax.tree.map(lambda x: jax.ShapeDtypeStruct(x.shape, x.dtype,
                                                       sharding=self.replicated), state)

  def shard_batch(self, batch: dict) -> dict:
    """The step's fields of a host batch as global arrays sharded along `"data"`.

    On several processes each passes its own part; the global batch is their concatenation.
    """
    out = {}
    for k in (*self.input_keys, self.target_key):
      if k not in batch:
        raise KeyError(f"batch has no field {k!r} (has {sorted(batch)})")
      out[k] = jax.make_array_from_process_local_data(self.batch_sharding, np.asarray(batch[k]))
    return out

  def _lr(self, step):
    if self.learning_rate is None:
      return jnp.float32(jnp.nan)
    if callable(self.learning_rate):
      return jnp.asarray(self.learning_rate(step), jnp.float32)
    return jnp.float32(self.learning_rate)

  def _train_step(self, state: TrainState, batch: dict):
    self.num_traces["train_step"] += 1
    inputs = tuple(batch[k] for k in self.input_keys)

    def objective(params):
      out, new_model_state = pure.apply_model(self.model_def, params, state.model_state, inputs,
                                              train=True, step=state.step)
      loss, terms = self.loss_fn(out, batch[self.target_key])
      return loss, (terms, new_model_state)

    (loss, (terms, new_model_state)), grads = jax.value_and_grad(
        objective, has_aux=True)(state.params)
    grad_norm = optax.tree.norm(grads)
    updates, new_opt_state = self.tx.update(grads, state.opt_state, state.params)
    new_params = optax.apply_updates(state.params, updates)
    new = TrainState(step=state.step + 1, params=new_params, model_state=new_model_state,
                     opt_state=new_opt_state)
    # A NaN/inf anywhere keeps the last good state: the host then stops the run, naming the
    # step, with the last good checkpoint intact.
    finite = jnp.isfinite(loss) & jnp.isfinite(grad_norm)
    new = jax.tree.map(lambda n, o: jnp.where(finite, n, o), new, state)
    metrics = {"loss": loss, **terms, "grad_norm": grad_norm,
               "learning_rate": self._lr(state.step), "finite": finite}
    return new, metrics

  def predictor(self, predict: Callable) -> Callable:
    """`sharded_predict(predict, ...)` on this trainer's mesh and network inputs."""
    return sharded_predict(predict, self.input_keys, self.mesh)
