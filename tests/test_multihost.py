"""Multi-host training: two processes on localhost train one model together, and stop together.

Both run the real command (`python -m experiments.vonet --config ...:smoke`) into one workdir
with the standard JAX cluster variables (`JAX_COORDINATOR_ADDRESS` on 127.0.0.1 and a free port,
`JAX_NUM_PROCESSES=2`, `JAX_PROCESS_ID`), so `jtopo.launch` calls `jax.distributed.initialize`
and the mesh spans both processes' CPU devices.

The run is preempted the way a cluster does it to one host: SIGTERM to process 1 alone, in
the middle of training. Both processes must agree on one step, save it collectively and exit
143; rerunning both resumes from that step and finishes. Only process 0 prints and writes
`metrics.jsonl` (one line a step).

The reference is one process with two CPU devices whose pipeline feeds the global batch that
the two hosts build together (host 0's shard, then host 1's): every step's loss and the final
parameters must equal it. A host that read the other's shard, or both the same one, would
train on other batches and fail that comparison.
"""

from __future__ import annotations

import json
import os
import pathlib
import re
import signal
import socket
import subprocess
import sys
import time

import jax
import numpy as np
import pytest

from jtopo import checkpoints
from tests import synthetic_routes

REPO = pathlib.Path(__file__).resolve().parent.parent
TIMEOUT_S = 400
STEPS = 24

# One process, two devices: the global batch of every step is host 0's batch of its shard
# followed by host 1's, as `Trainer.shard_batch` assembles it across two processes.
_TWO_HOSTS_IN_ONE = r"""
import runpy, sys
import grain, numpy as np
from jtopo.data import pipeline
orig = pipeline.vo_dataset
def vo_dataset(source, *, batch_size, train, shard_index=0, shard_count=1, **kw):
  if not train:
    return orig(source, batch_size=batch_size, train=train, shard_index=shard_index,
                shard_count=shard_count, **kw)
  hosts = [orig(source, batch_size=batch_size // 2, train=True, shard_index=i, shard_count=2,
                **kw) for i in range(2)]
  def both(k):
    parts = [h[k] for h in hosts]
    return {key: np.concatenate([p[key] for p in parts]) for key in parts[0]}
  return grain.MapDataset.range(len(hosts[0])).map(both)
pipeline.vo_dataset = vo_dataset
sys.argv = ["experiments.vonet"] + sys.argv[1:]
runpy.run_module("experiments.vonet", run_name="__main__", alter_sys=True)
"""


def _free_port() -> int:
  with socket.socket() as s:
    s.bind(("127.0.0.1", 0))
    return s.getsockname()[1]


def _args(route, workdir):
  return ["--config", "experiments/configs/vonet.py:smoke", "--workdir", str(workdir),
          f"--config.route={route}", f"--config.num_steps={STEPS}",
          "--config.checkpoint_every_steps=100"]


def _start_two(route, workdir):
  port = _free_port()
  procs = []
  for pid in range(2):
    env = dict(os.environ, JAX_PLATFORMS="cpu", JAX_COORDINATOR_ADDRESS=f"127.0.0.1:{port}",
               JAX_NUM_PROCESSES="2", JAX_PROCESS_ID=str(pid))
    env.pop("XLA_FLAGS", None)  # one CPU device a process: 2 devices in all
    procs.append(subprocess.Popen([sys.executable, "-m", "experiments.vonet",
                                   *_args(route, workdir)], cwd=REPO, env=env,
                                  stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True))
  return procs


def _finish(procs, deadline):
  outs = []
  try:
    for p in procs:
      outs.append(p.communicate(timeout=max(1.0, deadline - time.monotonic())))
  finally:
    for p in procs:  # one process failing leaves the other waiting for it: end both
      if p.poll() is None:
        p.kill()
        p.communicate()
  return outs


def _train_rows(workdir):
  path = workdir / "metrics.jsonl"
  if not path.exists():
    return []
  rows = []
  for line in path.read_text().splitlines():
    try:
      rows.append(json.loads(line))
    except json.JSONDecodeError:  # being written
      continue
  return [r for r in rows if r["kind"] == "train"]


def _reference(route, workdir):
  env = dict(os.environ, JAX_PLATFORMS="cpu",
             XLA_FLAGS="--xla_force_host_platform_device_count=2")
  for var in ("JAX_COORDINATOR_ADDRESS", "JAX_NUM_PROCESSES", "JAX_PROCESS_ID"):
    env.pop(var, None)
  return subprocess.run([sys.executable, "-c", _TWO_HOSTS_IN_ONE, *_args(route, workdir)],
                        cwd=REPO, env=env, capture_output=True, text=True, timeout=TIMEOUT_S)


def _only_gloo(out: str) -> bool:
  # Gloo, the CPU collectives library, prints its own line.
  return [l for l in out.splitlines() if l.strip() and not l.startswith("[Gloo]")] == []


@pytest.mark.slow
def test_two_processes_stop_together_resume_and_equal_one_process_on_the_same_batches(
    tmp_path):
  route = synthetic_routes.make_route(tmp_path / "route", n_map=24, n_query=8, step_m=0.5)
  ref_dir, workdir = tmp_path / "reference", tmp_path / "run"
  ref = _reference(route, ref_dir)
  assert ref.returncode == 0, ref.stderr[-3000:]
  assert "on 2 device(s)" in ref.stdout

  # 1. SIGTERM to process 1 only, mid-run: both save one agreed step and exit 128 + 15.
  deadline = time.monotonic() + TIMEOUT_S
  procs = _start_two(route, workdir)
  while not any(r["step"] >= 3 for r in _train_rows(workdir)):
    assert all(p.poll() is None for p in procs), "a process ended before the signal"
    assert time.monotonic() < deadline, "no training step logged"
    time.sleep(0.02)
  procs[1].send_signal(signal.SIGTERM)
  outs = _finish(procs, deadline)
  for p, (out, err) in zip(procs, outs):
    assert p.returncode == 128 + signal.SIGTERM, err[-3000:]
    assert "Traceback" not in err, err[-3000:]
  stops = [re.findall(r"^error: stopped at step (\d+), agreed by all processes: a process of "
                      r"the run received SIGTERM \(preemption\); checkpoint saved in .*; rerun "
                      r"the same command to resume$", err, re.M) for _, err in outs]
  assert all(len(s) == 1 for s in stops), [err[-2000:] for _, err in outs]
  steps = {int(s[0]) for s in stops}
  assert len(steps) == 1, steps  # the same step on both hosts
  stopped = steps.pop()
  assert 3 <= stopped < STEPS
  assert checkpoints.saved_steps(workdir / "checkpoints") == [stopped]
  assert sorted(p.name for p in (workdir / "checkpoints" / str(stopped) / "data").glob(
      "process_*")) == ["process_0-of-2.json", "process_1-of-2.json"]
  assert _only_gloo(outs[1][0])

  # 2. Both again: they resume from that step and finish.
  procs = _start_two(route, workdir)
  outs = _finish(procs, time.monotonic() + TIMEOUT_S)
  for p, (out, err) in zip(procs, outs):
    assert p.returncode == 0, err[-3000:]
  (out0, _), (out1, _) = outs
  assert f"resumed from step {stopped}" in out0 and "on 2 device(s)" in out0
  assert "t_err_percent" in out0 and _only_gloo(out1)  # only process 0 reports
  assert not list(workdir.glob("*tmp*"))

  # 3. The same training as one process on the same global batches.
  rows, ref_rows = _train_rows(workdir), _train_rows(ref_dir)
  assert [r["step"] for r in rows] == [r["step"] for r in ref_rows] == list(range(1, STEPS + 1))
  np.testing.assert_allclose([r["loss"] for r in rows], [r["loss"] for r in ref_rows],
                             rtol=1e-5)
  net, ref_net = checkpoints.load(workdir), checkpoints.load(ref_dir)
  assert net.step == ref_net.step == STEPS
  for x, y in zip(jax.tree.leaves(net.params), jax.tree.leaves(ref_net.params), strict=True):
    np.testing.assert_allclose(np.asarray(x), np.asarray(y), rtol=1e-4, atol=1e-6)
  results = json.loads((workdir / "results.json").read_text())
  assert results["train_steps"] == STEPS
