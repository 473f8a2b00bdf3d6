"""Stopping a training run cleanly: SIGTERM and Ctrl-C on one host or many.

The loop asks `StopRequest.should_stop(step)` after every step; when it says yes, the loop
saves a checkpoint of that step and raises `Interrupted`.

One process: SIGTERM or SIGINT sets the request. A second signal, outside a checkpoint save,
stops the step in progress (`KeyboardInterrupt`, and the loop saves the last completed step);
every later one is only counted, so a burst of Ctrl-C never breaks into the save that ends the
run (a `KeyboardInterrupt` inside Orbax's writer threads ends in pages of asyncio errors).

Several processes: a signal usually reaches one host, or reaches them at different steps, and
the checkpoint save is collective, so a host that saved alone would wait forever for the
others. The hosts therefore agree on the step first. `jax.distributed` starts JAX's preemption
service, which catches SIGTERM itself; `reached_preemption_sync_point(step)` (through Orbax's
`CheckpointManager.reached_preemption`) turns true on every host at the same step, the one after
the highest step any host had reached when the notice came. Ctrl-C is forwarded to that service
as a SIGTERM, so it stops all hosts too. Without the service (`jax_enable_preemption_service`
off) the hosts share their requests with an all-gather every step instead.
"""

from __future__ import annotations

import contextlib
import os
import signal
import threading

import jax
import numpy as np
from jax.experimental import multihost_utils

from jtopo.errors import JtopoError


class Interrupted(JtopoError):
  """The run was stopped by SIGTERM or Ctrl-C after saving a checkpoint."""

  def __init__(self, message: str, signum: int):
    super().__init__(message)
    self.signum = signum


class StopRequest:
  """The signals this process caught, and how the hosts agree on when to stop.

  Attributes:
    signals: the signal numbers caught, in order.
    saving: True while a checkpoint is written (no signal breaks into it).
  """

  def __init__(self, agree_on_step=None):
    self.signals: list[int] = []
    self.saving = False
    self._agree = agree_on_step

  def should_stop(self, step: int) -> bool:
    """Whether every process stops after `step` (called by all processes at every step)."""
    if self._agree is None:
      return bool(self.signals)
    return bool(self._agree(step, bool(self.signals)))

  def reason(self, step: int) -> str:
    """`"stopped by SIGINT at step 9"`; where JAX's preemption service caught the signal
    (SIGTERM on some host of the run), that it did."""
    if self.signals:
      return f"stopped by {signal.Signals(self.signals[0]).name} at step {step}"
    return (f"stopped at step {step}, agreed by all processes: a process of the run received "
            f"SIGTERM (preemption)")

  @contextlib.contextmanager
  def saving_checkpoint(self):
    self.saving = True
    try:
      yield
    finally:
      self.saving = False


def _preemption_service_agreement(manager):
  """`(step, requested) -> bool` through JAX's preemption service, or None without one."""
  try:
    multihost_utils.reached_preemption_sync_point(-1)
  except RuntimeError:  # the service is off (jax_enable_preemption_service)
    return None
  return lambda step, requested: manager.reached_preemption(step)


def _all_gather_agreement(step: int, requested: bool) -> bool:
  return bool(np.any(multihost_utils.process_allgather(np.int32(requested))))


@contextlib.contextmanager
def stop_signals(manager=None):
  """Installs the handlers for the duration of the block and yields the `StopRequest`.

  Args:
    manager: the Orbax `CheckpointManager` of the run, whose `reached_preemption` tells a
      multi-process run where to stop.
  """
  multihost = jax.process_count() > 1
  agree, service = None, False
  if multihost:
    agree = _preemption_service_agreement(manager)
    service = agree is not None
    if not service:
      agree = _all_gather_agreement
  request = StopRequest(agree)
  handlers = {}

  def on_signal(signum, frame):
    request.signals.append(signum)
    if service:
      if len(request.signals) == 1:
        os.kill(os.getpid(), signal.SIGTERM)  # to the preemption service's own handler
      return
    if len(request.signals) == 2 and not request.saving and not multihost:
      raise KeyboardInterrupt  # the second signal: stop the step in progress

  if threading.current_thread() is threading.main_thread():
    # With the preemption service SIGTERM stays with it (its handler is not Python's).
    for s in (signal.SIGINT,) if service else (signal.SIGTERM, signal.SIGINT):
      handlers[s] = signal.signal(s, on_signal)
  try:
    yield request
  finally:
    for s, h in handlers.items():
      signal.signal(s, h)
