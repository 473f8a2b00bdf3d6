"""What the training loop does beside the steps: metrics, logs and checkpoint cadence.

The train step's metrics stay on the device (`PendingMetrics`): the host fetches them, all the
steps since the last fetch in one transfer, only at log steps, checkpoint steps and when the run
stops, so it never waits for the device in between. Each step's `finite` flag is kept with its
metrics and checked at the fetch, step by step in order, so a NaN/inf names the step where it
first appeared, and it is always checked before a checkpoint is written: no state after a
non-finite step is ever saved (the step itself leaves the state unchanged, see
`jtopo.train.steps`).

* `MetricsLog`: `<workdir>/metrics.jsonl`, one JSON object a line, and TensorBoard event files
  when a writer is installed (`tensorboardX` or `torch.utils.tensorboard`);
* `LogCadence`: the means over the steps since the previous log step, with examples/s, the
  epoch and the progress bar's postfix;
* `CheckpointCadence`: a checkpoint every `checkpoint_every_steps` and at the end, ranked by
  the mean training loss since the previous one.

Stopping on SIGTERM or Ctrl-C is `jtopo.train.stopping`.
"""

from __future__ import annotations

import json
import os
import pathlib
import time

import jax
import numpy as np

from jtopo.errors import NumericalError


class MetricsLog:
  """Appends one JSON object a line to `<workdir>/metrics.jsonl` (and TensorBoard if present)."""

  def __init__(self, workdir: pathlib.Path, enabled: bool):
    self.enabled = enabled
    self.path = pathlib.Path(workdir) / "metrics.jsonl"
    self._tb = _tensorboard_writer(pathlib.Path(workdir) / "tensorboard") if enabled else None

  def write(self, step: int, scalars: dict, kind: str = "train"):
    if not self.enabled:
      return
    row = {"step": int(step), "kind": kind, "time": time.time(),
           **{k: _num(v) for k, v in scalars.items()}}
    with open(self.path, "a") as f:
      f.write(json.dumps(row) + "\n")
    if self._tb is not None:
      for k in scalars:
        if isinstance(row[k], (int, float)):
          self._tb.add_scalar(f"{kind}/{k}", row[k], int(step))
      self._tb.flush()

  def close(self):
    if self._tb is not None:
      self._tb.close()


def _num(v):
  v = np.asarray(v).item() if hasattr(v, "shape") else v
  return bool(v) if isinstance(v, (bool, np.bool_)) else v


def _tensorboard_writer(logdir):
  # Optional dependencies, imported by name only here: neither is required, and torch's takes
  # seconds to import.
  for mod in ("tensorboardX", "torch.utils.tensorboard"):
    try:
      writer = __import__(mod, fromlist=["SummaryWriter"]).SummaryWriter
    except Exception:  # noqa: BLE001 - optional: not installed or broken
      continue
    return writer(os.fspath(logdir))
  return None


class PendingMetrics:
  """The metrics of the steps since the last fetch, as the device arrays the step returned."""

  def __init__(self):
    self._steps: list[int] = []
    self._metrics: list[dict] = []

  def add(self, step: int, metrics: dict) -> None:
    self._steps.append(step)
    self._metrics.append(metrics)

  def fetch(self, latest_checkpoint: str) -> list[dict]:
    """The host values of the pending steps, as floats without `finite`, in step order.

    Raises:
      NumericalError: at the first step whose loss or gradient norm is not finite, naming it
        and `latest_checkpoint` (what the last good checkpoint is).
    """
    steps, fetched = self._steps, jax.device_get(self._metrics)  # one transfer for all
    self._steps, self._metrics = [], []
    rows = []
    for step, m in zip(steps, fetched):
      if not bool(m["finite"]):
        raise NumericalError(
            f"step {step}: non-finite loss ({float(m['loss'])}) or gradient norm "
            f"({float(m['grad_norm'])}); training stopped. The last good checkpoint is "
            f"{latest_checkpoint}; lower the learning rate or check the data")
      rows.append({k: float(v) for k, v in m.items() if k != "finite"})
    return rows


class LogCadence:
  """Writes the mean metrics of every `every` steps (and of the last step) to a `MetricsLog`."""

  def __init__(self, log: MetricsLog, every: int, total_steps: int, batch_size: int,
               steps_per_epoch: int, bar):
    self.log, self.every, self.total_steps = log, every, total_steps
    self.batch_size, self.steps_per_epoch, self.bar = batch_size, steps_per_epoch, bar
    self._rows: list[dict] = []
    self._t = time.time()

  def due(self, step: int) -> bool:
    return step % self.every == 0 or step == self.total_steps

  def add(self, rows: list[dict]) -> None:
    self._rows.extend(rows)

  def write(self, step: int) -> None:
    """The means of the rows added since the last write, as the row of `step`."""
    dt = max(time.time() - self._t, 1e-9)
    examples_per_s = len(self._rows) * self.batch_size / dt
    scalars = {k: float(np.mean([r[k] for r in self._rows])) for k in self._rows[0]}
    scalars.update(examples_per_s=examples_per_s, epoch=step / self.steps_per_epoch)
    self.log.write(step, scalars)
    self.bar.set_postfix(loss=f"{scalars['loss']:.4g}", ex_s=f"{examples_per_s:.1f}")
    self._rows, self._t = [], time.time()


class CheckpointCadence:
  """Saves every `every` steps and at `total_steps`, with the data iterator's position and the
  mean training loss since the previous save (which ranks the kept checkpoints)."""

  def __init__(self, ckpts, every: int, total_steps: int, data_iter, step_meta=dict):
    self.ckpts, self.every, self.total_steps, self.data_iter = ckpts, every, total_steps, data_iter
    self.step_meta = step_meta  # () -> the fields of the step's metadata (the time so far)
    self._losses: list[float] = []

  def due(self, step: int) -> bool:
    return step % self.every == 0 or step == self.total_steps

  def add(self, rows: list[dict]) -> None:
    self._losses.extend(r["loss"] for r in rows)

  def latest(self) -> str:
    """The last saved checkpoint, in words (for `PendingMetrics.fetch`)."""
    last = self.ckpts.latest_step()
    return (f"step {last} in {self.ckpts.directory}" if last is not None
            else "none (no checkpoint was saved yet)")

  def save(self, step: int, state) -> None:
    self.ckpts.save(step, state, data_iter=self.data_iter,
                    metrics={"loss": float(np.mean(self._losses))}, meta=self.step_meta())
    self._losses = []
