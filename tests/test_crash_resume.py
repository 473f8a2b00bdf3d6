"""Crash-safe training: the real `experiments.vonet` CLI, killed and rerun.

One uninterrupted run of the smoke config is the reference. A second workdir is trained by
the same command four times over:

  1. SIGKILL inside the checkpoint write of step 4: every item is written to Orbax's temporary
     folder but the folder is not yet renamed (the last moment a save can be lost);
  2. rerun: resumes from step 2, SIGKILL between two checkpoints (step 7, the last save is 6);
  3. rerun: resumes from step 6, SIGTERM at step 9: saves step 9 and exits 143, no traceback;
  4. rerun: resumes from step 9 and finishes;
  5. rerun with another architecture: a one-line `CheckpointError` naming the parameter, and
     the finished checkpoint still loads unchanged.

The final parameters, BatchNorm statistics and every step's loss (which depends on the batch,
so on the data order restored from the Grain iterator state) equal the reference run's.

The kill moments are chosen by `_FAULT_HOOK`, run with `python -c` before the CLI's own
`__main__`: it wraps one function (Orbax's commit of a step, or the loop's metrics writer) so
that the process sends itself the real signal at that point. Everything else is the command a
user types.
"""

from __future__ import annotations

import json
import os
import pathlib
import re
import signal
import subprocess
import sys

import jax
import numpy as np
import pytest

from jtopo import checkpoints
from tests import synthetic_routes

REPO = pathlib.Path(__file__).resolve().parent.parent
STEPS = 12

# Runs `experiments.vonet` as `__main__` after arming one fault from $JTOPO_TEST_FAULT:
#   "commit:<step>"         SIGKILL when Orbax is about to commit checkpoint <step>
#   "log:<step>:<SIGNAL>"   send <SIGNAL> right after the metrics of <step> are written
_FAULT_HOOK = r"""
import os, runpy, signal, sys
kind, step, *sig = os.environ["JTOPO_TEST_FAULT"].split(":")
step = int(step)
if kind == "commit":
  from orbax.checkpoint._src.path import atomicity
  for cls in (atomicity.AtomicRenameTemporaryPath, atomicity.CommitFileTemporaryPath):
    def wrap(orig):
      async def finalize(self, *a, **k):
        if self.get_final().name == str(step):
          os.kill(os.getpid(), signal.SIGKILL)
        return await orig(self, *a, **k)
      return finalize
    cls.finalize = wrap(cls.finalize)
else:
  from jtopo.train import loop
  orig = loop.MetricsLog.write
  def write(self, s, *a, **k):
    orig(self, s, *a, **k)
    if int(s) == step:
      os.kill(os.getpid(), getattr(signal, sig[0]))
  loop.MetricsLog.write = write
sys.argv = ["experiments.vonet"] + sys.argv[1:]
runpy.run_module("experiments.vonet", run_name="__main__", alter_sys=True)
"""


@pytest.fixture(scope="module")
def route(tmp_path_factory):
  root = tmp_path_factory.mktemp("crash") / "route"
  return synthetic_routes.make_route(root, n_map=24, n_query=8, step_m=0.5)


def _args(route, workdir):
  return ["--config", "experiments/configs/vonet.py:smoke", "--workdir", str(workdir),
          f"--config.route={route}", f"--config.num_steps={STEPS}",
          "--config.checkpoint_every_steps=2", "--config.keep_checkpoints=2"]


def _run(route, workdir, fault=None):
  env = dict(os.environ, JAX_PLATFORMS="cpu")
  if fault:
    cmd = [sys.executable, "-c", _FAULT_HOOK, *_args(route, workdir)]
    env["JTOPO_TEST_FAULT"] = fault
  else:
    cmd = [sys.executable, "-m", "experiments.vonet", *_args(route, workdir)]
  return subprocess.run(cmd, cwd=REPO, env=env, capture_output=True, text=True, timeout=300)


def _complete_steps(workdir) -> list[int]:
  ckpts = checkpoints.Checkpoints(pathlib.Path(workdir) / "checkpoints", read_only=True,
                                  keep_best=False)
  try:
    return ckpts.all_steps()
  finally:
    ckpts.close()


def _losses(workdir) -> dict[int, float]:
  """The loss of each step (the last line wins: a resumed run rewrites the lost steps)."""
  rows = [json.loads(l) for l in (pathlib.Path(workdir) / "metrics.jsonl").read_text()
          .splitlines()]
  return {r["step"]: r["loss"] for r in rows if r["kind"] == "train"}


def _assert_trees_equal(a, b):
  for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b), strict=True):
    np.testing.assert_array_equal(np.asarray(x), np.asarray(y))


@pytest.mark.slow
def test_killed_and_terminated_runs_resume_to_the_uninterrupted_result(route, tmp_path):
  ref_dir, work = tmp_path / "reference", tmp_path / "killed"
  ref = _run(route, ref_dir)
  assert ref.returncode == 0, ref.stderr[-3000:]

  # 1. SIGKILL while checkpoint 4 is written: only step 2 is complete.
  p = _run(route, work, fault="commit:4")
  assert p.returncode == -signal.SIGKILL, p.stderr[-3000:]
  assert _complete_steps(work) == [2]
  assert list((work / "checkpoints").glob("4.orbax-checkpoint-tmp*")), \
      "the kill did not happen inside the write of step 4"

  # 2. The same command resumes from step 2; SIGKILL at step 7, between two saves.
  p = _run(route, work, fault="log:7:SIGKILL")
  assert p.returncode == -signal.SIGKILL, p.stderr[-3000:]
  assert "resumed from step 2" in p.stdout
  assert _complete_steps(work)[-1] == 6
  assert not list((work / "checkpoints").glob("*tmp*"))  # the half-written step 4 was removed

  # 3. SIGTERM at step 9: a checkpoint of step 9, a one-line message, exit 128 + 15.
  p = _run(route, work, fault="log:9:SIGTERM")
  assert p.returncode == 128 + signal.SIGTERM, p.stderr[-3000:]
  assert "resumed from step 6" in p.stdout
  assert "Traceback" not in p.stderr
  assert "stopped by SIGTERM at step 9" in p.stderr
  assert _complete_steps(work)[-1] == 9

  # 4. Finish.
  p = _run(route, work)
  assert p.returncode == 0, p.stderr[-3000:]
  assert "resumed from step 9" in p.stdout

  a, b = checkpoints.load(ref_dir), checkpoints.load(work)
  assert a.step == b.step == STEPS
  _assert_trees_equal(a.params, b.params)
  _assert_trees_equal(a.model_state, b.model_state)
  # Same batches in the same order: every step's loss is the reference's.
  assert _losses(work) == _losses(ref_dir)
  assert sorted(_losses(ref_dir)) == list(range(1, STEPS + 1))
  assert (json.loads((work / "results.json").read_text())["t_err_percent"]
          == json.loads((ref_dir / "results.json").read_text())["t_err_percent"])

  # 5. The same workdir with another architecture: refused naming the parameter, one line,
  # exit 2, and the trained checkpoint is untouched.
  kept, config_json = _complete_steps(work), (work / "config.json").read_bytes()
  p = subprocess.run([sys.executable, "-m", "experiments.vonet", *_args(route, work),
                      "--config.model_kwargs.growth_rate=6"], cwd=REPO, capture_output=True,
                     text=True, timeout=300, env=dict(os.environ, JAX_PLATFORMS="cpu"))
  assert p.returncode == 2, p.stderr[-3000:]
  assert "Traceback" not in p.stderr
  assert re.search(r"^error: .*checkpoints/12/meta \[params/[^\]]+\]: parameter has shape",
                   p.stderr, re.M), p.stderr[-2000:]
  assert _complete_steps(work) == kept
  assert (work / "config.json").read_bytes() == config_json
  c = checkpoints.load(work)
  _assert_trees_equal(c.params, b.params)
