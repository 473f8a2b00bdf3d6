"""Can a network fit a handful of examples? An overfitting check for a training recipe.

`overfit_check(config, num_pairs, iterations)` trains the config's network on `num_pairs`
examples of the training run (consecutive VO pairs, or place images; unaugmented, fixed
batches, the config's loss and optimiser at the constant rate `config.learning_rate`) and reports, every few passes, the training-mode loss, the eval-mode
loss (BatchNorm's running statistics, no dropout) and the loss of the best constant
prediction: for VO the per-component median motion, for places the frequencies of the labels.
A recipe whose eval-mode loss stays above the constant's cannot learn at all: its networks
collapse to one constant prediction. The examples are the first ones of the run, or with
`spread=True` ones spread evenly over it (so that they differ in motion or place).
"""

from __future__ import annotations

import json
import pathlib

import jax.numpy as jnp
import numpy as np

from jtopo import models, pure
from jtopo.errors import ConfigError
from jtopo.train import loop, steps


def _pick(n_total: int, num: int, spread: bool) -> list[int]:
  if not spread:
    return list(range(num))
  return [int(round(i)) for i in np.linspace(0, n_total - 1, num)]


def overfit_check(config, num_pairs: int = 32, iterations: int = 60, every: int = 10,
                  say=print, spread: bool = False) -> list[dict]:
  """Returns one row a report: `{"pass", "train_loss", "eval_loss", "constant_loss", ...}`,
  with `"prediction_std"` and `"target_std"` (of the sin dθ component) for VO and the
  eval-mode `"accuracy"` for places."""
  loop.check_config(config)
  task = loop._task(config)
  if num_pairs < config.batch_size or num_pairs % config.batch_size:
    raise ConfigError(None, f"num_pairs must be a positive multiple of batch_size "
                      f"{config.batch_size}, got {num_pairs}", key="num_pairs")
  from jtopo.data import pipeline

  hw = tuple(config.image_hw)
  route = loop.resolve_route(config)
  ds = loop.open_data(config, route)
  src = loop.training_source(ds, config, task, pairs=False)
  if len(src) < num_pairs:
    raise ConfigError(None, f"the training run has only {len(src)} examples", key="num_pairs")
  sub = [src[i] for i in _pick(len(src), num_pairs, spread)]
  depth = loop._inputs(config) == "depth"
  make_eval = pipeline.vo_eval_dataset if task == "vo" else pipeline.place_eval_dataset
  batches = list(pipeline.make_iterator(make_eval(sub, batch_size=config.batch_size,
                                                  image_hw=hw, depth=depth)))
  kwargs = {k: (tuple(v) if isinstance(v, list) else v) for k, v in config.model_kwargs.items()}
  if task == "place":
    kwargs["num_places"] = int(ds.topomap.num_nodes)
  model = models.init_model(config.model, key=loop.model_key(config.seed), **kwargs)
  model_def, params, model_state = pure.split_model(model, task, loop._inputs(config))
  loss_fn = steps.make_loss_fn(task, config.loss, config.beta)
  tx = loop.OPTIMIZERS[config.optimizer](config, config.learning_rate)
  trainer = steps.Trainer(model_def, tx, loss_fn, learning_rate=config.learning_rate)
  state = trainer.init_state(params, model_state)
  key = pure.TARGET_KEYS[task]
  target = np.concatenate([b[key] for b in batches])

  if task == "vo":
    const = np.broadcast_to(np.median(target, axis=0), target.shape)
    loss_of = lambda pred: float(loss_fn(jnp.asarray(pred), jnp.asarray(target))[0])
    constant_loss = loss_of(const)
  else:
    # Cross-entropy of the probabilities `eval_step` gives (its softmax), and of the best
    # constant distribution, the labels' frequencies.
    loss_of = lambda probs: float(-np.mean(np.log(np.maximum(
        np.asarray(probs, np.float64)[np.arange(len(target)), target], 1e-30))))
    freq = np.bincount(target) / len(target)
    constant_loss = float(-np.mean(np.log(freq[target])))

  rows = []
  for it in range(1, iterations + 1):
    for b in batches:
      state, metrics = trainer.train_step(state, trainer.shard_batch(b))
    if it % every == 0 or it == iterations:
      pred = np.concatenate([np.asarray(trainer.eval_step(state, trainer.shard_inputs(b)))
                             for b in batches])
      row = {"pass": it, "train_loss": float(metrics["loss"]), "eval_loss": loss_of(pred),
             "constant_loss": constant_loss}
      if task == "vo":
        row.update(prediction_std=float(pred[:, 2].std()), target_std=float(target[:, 2].std()))
        detail = (f"sin std {row['prediction_std']:.4f} (target {row['target_std']:.4f})")
      else:
        row["accuracy"] = float(np.mean(np.argmax(pred, axis=-1) == target))
        detail = f"accuracy {row['accuracy']:.2f}"
      rows.append(row)
      say(f"pass {it:4d}  train {row['train_loss']:.4f}  eval {row['eval_loss']:.4f}  "
          f"constant {row['constant_loss']:.4f}  {detail}")
  return rows


def fits(row: dict) -> bool:
  """The verdict: the eval-mode loss is below half the best constant prediction's."""
  return row["eval_loss"] < 0.5 * row["constant_loss"]


def main(config, workdir, num_pairs: int = 32, iterations: int = 60,
         spread: bool = False) -> list[dict]:
  """`overfit_check`, its rows also written to `<workdir>/overfit.json`."""
  rows = overfit_check(config, num_pairs, iterations, spread=spread)
  path = pathlib.Path(workdir).absolute()
  path.mkdir(parents=True, exist_ok=True)
  last = rows[-1]
  (path / "overfit.json").write_text(json.dumps(
      {"model": config.model, "loss": config.loss, "learning_rate": config.learning_rate,
       "num_pairs": num_pairs, "spread": spread, "fits": fits(last), "rows": rows},
      indent=2) + "\n")
  what = "pairs" if loop._task(config) == "vo" else "examples"
  verdict = "fits" if fits(last) else "does NOT fit"
  print(f"{config.method}: {verdict} {num_pairs} {what} after {last['pass']} passes (eval-mode "
        f"loss {last['eval_loss']:.4f}, best constant {last['constant_loss']:.4f}); "
        f"wrote {path / 'overfit.json'}")
  return rows
