"""Multi-host training: two processes on localhost train one model together.

Both run the real command (`python -m experiments.vonet --config ...:smoke`) into one workdir
with the standard JAX cluster variables (`JAX_COORDINATOR_ADDRESS` on 127.0.0.1 and a free port,
`JAX_NUM_PROCESSES=2`, `JAX_PROCESS_ID`), so `jtopo.launch` calls `jax.distributed.initialize`
and the mesh spans both processes' CPU devices. Checked: both finish; only process 0 printed
the results and wrote `metrics.jsonl` (one line a step, not two); Orbax wrote the checkpoint
collectively (the data-iterator position of each process is in it) and it restores.
"""

from __future__ import annotations

import json
import os
import pathlib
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


def _free_port() -> int:
  with socket.socket() as s:
    s.bind(("127.0.0.1", 0))
    return s.getsockname()[1]


@pytest.mark.slow
def test_two_processes_on_localhost(tmp_path):
  route = synthetic_routes.make_route(tmp_path / "route", n_map=24, n_query=8, step_m=0.5)
  workdir = tmp_path / "run"
  port = _free_port()
  procs = []
  for pid in range(2):
    env = dict(os.environ, JAX_PLATFORMS="cpu", JAX_COORDINATOR_ADDRESS=f"127.0.0.1:{port}",
               JAX_NUM_PROCESSES="2", JAX_PROCESS_ID=str(pid))
    env.pop("XLA_FLAGS", None)  # one CPU device a process: 2 devices in all
    procs.append(subprocess.Popen(
        [sys.executable, "-m", "experiments.vonet", "--config",
         "experiments/configs/vonet.py:smoke", "--workdir", str(workdir),
         f"--config.route={route}"], cwd=REPO, env=env, stdout=subprocess.PIPE,
        stderr=subprocess.PIPE, text=True))
  outs = []
  deadline = time.monotonic() + TIMEOUT_S
  try:
    for p in procs:
      outs.append(p.communicate(timeout=max(1.0, deadline - time.monotonic())))
  finally:
    for p in procs:  # one process failing leaves the other waiting for it: end both
      if p.poll() is None:
        p.kill()
        p.communicate()
  for p, (out, err) in zip(procs, outs):
    assert p.returncode == 0, err[-3000:]
  (out0, _), (out1, _) = outs
  assert "on 2 device(s)" in out0
  # Only process 0 reports (Gloo, the CPU collectives library, prints its own line).
  assert "t_err_percent" in out0
  assert [l for l in out1.splitlines() if l.strip() and not l.startswith("[Gloo]")] == []

  rows = [json.loads(l) for l in (workdir / "metrics.jsonl").read_text().splitlines()]
  assert [r["step"] for r in rows if r["kind"] == "train"] == [1, 2, 3, 4]
  assert not list(workdir.glob("*tmp*"))

  step_dir = workdir / "checkpoints" / "4"
  assert sorted(p.name for p in (step_dir / "data").glob("process_*")) == [
      "process_0-of-2.json", "process_1-of-2.json"]
  net = checkpoints.load(workdir)
  assert net.step == 4
  assert all(np.all(np.isfinite(np.asarray(x))) for x in
             jax.tree.leaves(net.params))
  results = json.loads((workdir / "results.json").read_text())
  assert results["train_steps"] == 4
