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

from jtopo import models
from jtopo.data import pipeline
from jtopo.errors import ConfigError
from jtopo.train import checks, input_pipeline, optim, steps, tasks


def _vo_scores(loss_fn, target):
  """VO: the loss of the predictions, of the per-component median motion, and the spread of
  the sin dθ component (a collapsed network predicts one motion)."""
  loss_of = lambda pred: float(loss_fn(jnp.asarray(pred), jnp.asarray(target))[0])
  constant = np.broadcast_to(np.median(target, axis=0), target.shape)

  def detail(pred):
    row = {"prediction_std": float(pred[:, 2].std()), "target_std": float(target[:, 2].std())}
    return row, f"sin std {row['prediction_std']:.4f} (target {row['target_std']:.4f})"

  return loss_of, loss_of(constant), detail


def _place_scores(loss_fn, target):
  """Places: the cross-entropy of the predicted probabilities and of the best constant
  distribution, the labels' frequencies; and the accuracy."""
  loss_of = lambda probs: float(-np.mean(np.log(np.maximum(
      np.asarray(probs, np.float64)[np.arange(len(target)), target], 1e-30))))
  freq = np.bincount(target) / len(target)

  def detail(probs):
    row = {"accuracy": float(np.mean(np.argmax(probs, axis=-1) == target))}
    return row, f"accuracy {row['accuracy']:.2f}"

  return loss_of, float(-np.mean(np.log(freq[target]))), detail


# What a report row holds beside the losses, by task.
_SCORES = {tasks.VO.name: _vo_scores, tasks.PLACES.name: _place_scores}


def _pick(n_total: int, num: int, spread: bool) -> list[int]:
  if not spread:
    return list(range(num))
  return [int(round(i)) for i in np.linspace(0, n_total - 1, num)]


def overfit_check(config, num_pairs: int = 32, iterations: int = 60, every: int = 10,
                  say=print, spread: bool = False) -> list[dict]:
  """Returns one row a report: `{"pass", "train_loss", "eval_loss", "constant_loss", ...}`,
  with `"prediction_std"` and `"target_std"` (of the sin dθ component) for VO and the
  eval-mode `"accuracy"` for places."""
  checks.check_config(config)
  task = tasks.for_model(config.model)
  if num_pairs < config.batch_size or num_pairs % config.batch_size:
    raise ConfigError(None, f"num_pairs must be a positive multiple of batch_size "
                      f"{config.batch_size}, got {num_pairs}", key="num_pairs")
  route = input_pipeline.resolve_route(config)
  ds = input_pipeline.open_data(config, route)
  src = input_pipeline.training_source(ds, config, task, pairs=False)
  if len(src) < num_pairs:
    raise ConfigError(None, f"the training run has only {len(src)} examples", key="num_pairs")
  sub = [src[i] for i in _pick(len(src), num_pairs, spread)]
  depth = models.spec(config.model).reads_depth
  with checks.config_errors():
    batches = list(pipeline.make_iterator(task.eval_dataset(
        sub, batch_size=config.batch_size, image_hw=tuple(config.image_hw), depth=depth)))
  model_def, params, model_state, _ = task.init_network(config, ds)
  loss_fn = task.train_loss_fn(config, ds)
  tx = optim.OPTIMIZERS[config.optimizer](config, config.learning_rate)
  trainer = steps.Trainer(model_def, tx, loss_fn, learning_rate=config.learning_rate)
  predict = trainer.predictor(task.predict_fn(model_def))
  state = trainer.init_state(params, model_state)
  target = np.concatenate([b[task.target_key] for b in batches])

  loss_of, constant_loss, detail_of = _SCORES[task.name](loss_fn, target)

  rows = []
  for it in range(1, iterations + 1):
    for b in batches:
      state, metrics = trainer.train_step(state, trainer.shard_batch(b))
    if it % every == 0 or it == iterations:
      pred = np.concatenate([np.asarray(predict(state.variables, b)) for b in batches])
      extra, detail = detail_of(pred)
      row = {"pass": it, "train_loss": float(metrics["loss"]), "eval_loss": loss_of(pred),
             "constant_loss": constant_loss, **extra}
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
  what = tasks.for_model(config.model).example_noun
  verdict = "fits" if fits(last) else "does NOT fit"
  print(f"{config.method}: {verdict} {num_pairs} {what} after {last['pass']} passes (eval-mode "
        f"loss {last['eval_loss']:.4f}, best constant {last['constant_loss']:.4f}); "
        f"wrote {path / 'overfit.json'}")
  return rows
