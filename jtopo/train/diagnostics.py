"""Can a VO network fit a handful of pairs? An overfitting check for a training recipe.

`overfit_check(config, num_pairs, iterations)` trains the config's network on the first
`num_pairs` pairs of the training run (unaugmented, fixed batches, the config's loss, Adam at
`config.learning_rate`) and reports, every few passes, the training-mode loss, the eval-mode
loss (BatchNorm's running statistics, no dropout) and the loss of the best constant
prediction (the per-component median motion). A recipe whose eval-mode loss stays above the
constant's cannot learn motion at all: its networks collapse to one constant prediction.
"""

from __future__ import annotations

import json
import pathlib

import jax
import jax.numpy as jnp
import numpy as np
import optax

from jtopo import models, pure
from jtopo.errors import ConfigError
from jtopo.train import loop, steps


def overfit_check(config, num_pairs: int = 32, iterations: int = 60, every: int = 10,
                  say=print) -> list[dict]:
  """Returns one row a report: `{"pass", "train_loss", "eval_loss", "constant_loss",
  "prediction_std", "target_std"}` (std of the sin dθ component)."""
  loop.check_config(config)
  task = loop._task(config)
  if task != "vo":
    raise ConfigError(None, f"the overfitting check takes VO models, not {config.model!r}",
                      key="model")
  if num_pairs < config.batch_size or num_pairs % config.batch_size:
    raise ConfigError(None, f"num_pairs must be a positive multiple of batch_size "
                      f"{config.batch_size}, got {num_pairs}", key="num_pairs")
  from jtopo.data import pipeline

  hw = tuple(config.image_hw)
  route = loop.resolve_route(config)
  ds = loop.open_data(config, route)
  src = loop._source(ds, task, config.train_run, "train_run")
  sub = [src[i] for i in range(min(num_pairs, len(src)))]
  if len(sub) < num_pairs:
    raise ConfigError(None, f"the training run has only {len(sub)} pairs", key="num_pairs")
  depth = loop._inputs(config) == "depth"
  batches = list(pipeline.make_iterator(pipeline.vo_eval_dataset(
      sub, batch_size=config.batch_size, image_hw=hw, depth=depth)))
  kwargs = {k: (tuple(v) if isinstance(v, list) else v) for k, v in config.model_kwargs.items()}
  model = models.init_model(config.model, key=loop.model_key(config.seed), **kwargs)
  model_def, params, model_state = pure.split_model(model, task, loop._inputs(config))
  loss_fn = steps.make_loss_fn(task, config.loss, config.beta)
  trainer = steps.Trainer(model_def, optax.adam(config.learning_rate), loss_fn,
                          learning_rate=config.learning_rate)
  state = trainer.init_state(params, model_state)
  target = np.concatenate([b["target"] for b in batches])
  const = np.broadcast_to(np.median(target, axis=0), target.shape)

  def loss_of(pred):
    return float(loss_fn(jnp.asarray(pred), jnp.asarray(target))[0])

  rows = []
  for it in range(1, iterations + 1):
    for b in batches:
      state, metrics = trainer.train_step(state, trainer.shard_batch(b))
    if it % every == 0 or it == iterations:
      pred = np.concatenate([np.asarray(trainer.eval_step(state, trainer.shard_inputs(b)))
                             for b in batches])
      row = {"pass": it, "train_loss": float(metrics["loss"]), "eval_loss": loss_of(pred),
             "constant_loss": loss_of(const), "prediction_std": float(pred[:, 2].std()),
             "target_std": float(target[:, 2].std())}
      rows.append(row)
      say(f"pass {it:4d}  train {row['train_loss']:.4f}  eval {row['eval_loss']:.4f}  "
          f"constant {row['constant_loss']:.4f}  sin std {row['prediction_std']:.4f} "
          f"(target {row['target_std']:.4f})")
  return rows


def main(config, workdir, num_pairs: int = 32, iterations: int = 60) -> list[dict]:
  """`overfit_check`, its rows also written to `<workdir>/overfit.json`."""
  rows = overfit_check(config, num_pairs, iterations)
  path = pathlib.Path(workdir).absolute()
  path.mkdir(parents=True, exist_ok=True)
  (path / "overfit.json").write_text(json.dumps(
      {"model": config.model, "loss": config.loss, "learning_rate": config.learning_rate,
       "num_pairs": num_pairs, "rows": rows}, indent=2) + "\n")
  last = rows[-1]
  verdict = ("fits" if last["eval_loss"] < 0.5 * last["constant_loss"] else
             "does NOT fit")
  print(f"{config.method}: {verdict} {num_pairs} pairs after {last['pass']} passes (eval-mode "
        f"loss {last['eval_loss']:.4f}, best constant {last['constant_loss']:.4f}); "
        f"wrote {path / 'overfit.json'}")
  return rows
