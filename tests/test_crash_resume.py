"""Crash-safe training: the real `experiments.vonet` CLI, killed, interrupted, damaged and rerun.

One uninterrupted run of the smoke config is the reference. A second workdir is trained by
the same command over and over:

  1. SIGKILL inside the checkpoint write of step 4: every item is written to Orbax's temporary
     folder but the folder is not yet renamed (the last moment a save can be lost);
  2. rerun: resumes from step 2, SIGKILL between two checkpoints (step 7, the last save is 6);
  3. rerun: resumes from step 6 (the rows of steps 7 and later leave `metrics.jsonl`), SIGTERM
     at step 9: saves step 9 and exits 143, no traceback;
  4. rerun: resumes from step 9; three Ctrl-C in 40 ms at step 10: one line, exit 130;
  5. rerun: resumes and finishes;
  6. bytes of the last checkpoint's largest array file flipped: a one-line `CheckpointError`
     naming the step and the intact earlier ones; `--resume_step` resumes from one;
  7. rerun with another architecture: a one-line `ConfigError` naming the field, and the
     finished checkpoint still loads unchanged.

The final parameters, BatchNorm statistics and every step's loss (which depends on the batch,
so on the data order restored from the Grain iterator state) equal the reference run's, and
`metrics.jsonl` holds each step once.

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
#   "burst:<step>"          from another thread, three SIGINTs 20 ms apart after that write
#                           (a user pressing Ctrl-C repeatedly while the run goes on)
_FAULT_HOOK = r"""
import os, runpy, signal, sys, threading, time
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
  from jtopo.train import hooks
  orig = hooks.MetricsLog.write
  def burst():
    for _ in range(3):
      os.kill(os.getpid(), signal.SIGINT)
      time.sleep(0.02)
  def write(self, s, *a, **k):
    orig(self, s, *a, **k)
    if int(s) == step and kind == "burst":
      threading.Thread(target=burst).start()
    elif int(s) == step:
      os.kill(os.getpid(), getattr(signal, sig[0]))
  hooks.MetricsLog.write = write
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


def _run(route, workdir, fault=None, extra=()):
  env = dict(os.environ, JAX_PLATFORMS="cpu")
  if fault:
    cmd = [sys.executable, "-c", _FAULT_HOOK, *_args(route, workdir), *extra]
    env["JTOPO_TEST_FAULT"] = fault
  else:
    cmd = [sys.executable, "-m", "experiments.vonet", *_args(route, workdir), *extra]
  return subprocess.run(cmd, cwd=REPO, env=env, capture_output=True, text=True, timeout=300)


def _complete_steps(workdir) -> list[int]:
  ckpts = checkpoints.Checkpoints(pathlib.Path(workdir) / "checkpoints", read_only=True,
                                  keep_best=False)
  try:
    return ckpts.all_steps()
  finally:
    ckpts.close()


def _train_rows(workdir) -> list[dict]:
  rows = [json.loads(l) for l in (pathlib.Path(workdir) / "metrics.jsonl").read_text()
          .splitlines()]
  return [r for r in rows if r["kind"] == "train"]


def _losses(workdir) -> dict[int, float]:
  """The loss of each step."""
  return {r["step"]: r["loss"] for r in _train_rows(workdir)}


def _error_lines(stderr: str) -> list[str]:
  return [l for l in stderr.splitlines() if l.startswith("error:")]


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

  # 3. SIGTERM at step 9: a checkpoint of step 9, a one-line message, exit 128 + 15. The
  # steps 7 the killed run logged after its checkpoint 6 are logged once, by this run.
  p = _run(route, work, fault="log:9:SIGTERM")
  assert p.returncode == 128 + signal.SIGTERM, p.stderr[-3000:]
  assert "resumed from step 6" in p.stdout
  assert "Traceback" not in p.stderr
  assert "stopped by SIGTERM at step 9" in p.stderr
  assert _complete_steps(work)[-1] == 9
  assert [r["step"] for r in _train_rows(work)] == list(range(1, 10))

  # 4. Three quick Ctrl-C: the first asks for a stop after the step, the second stops the step
  # at once, the third is only counted; one line, exit 128 + 2, and a checkpoint to resume.
  p = _run(route, work, fault="burst:10")
  assert p.returncode == 128 + signal.SIGINT, p.stderr[-3000:]
  assert "resumed from step 9" in p.stdout
  assert "Traceback" not in p.stderr and "Event loop" not in p.stderr, p.stderr[-3000:]
  errors = _error_lines(p.stderr)
  assert len(errors) == 1 and re.fullmatch(
      r"error: (stopped by SIGINT|interrupted) at step (1[01]); checkpoint saved in .*; rerun "
      r"the same command to resume", errors[0]), p.stderr[-3000:]
  stopped = int(re.search(r"at step (\d+)", errors[0]).group(1))
  assert _complete_steps(work)[-1] == stopped

  # 5. Finish.
  p = _run(route, work)
  assert p.returncode == 0, p.stderr[-3000:]
  assert f"resumed from step {stopped}" in p.stdout

  a, b = checkpoints.load(ref_dir), checkpoints.load(work)
  assert a.step == b.step == STEPS
  _assert_trees_equal(a.params, b.params)
  _assert_trees_equal(a.model_state, b.model_state)
  # Same batches in the same order: every step's loss is the reference's, logged once.
  assert _losses(work) == _losses(ref_dir)
  assert [r["step"] for r in _train_rows(work)] == list(range(1, STEPS + 1))
  assert (json.loads((work / "results.json").read_text())["t_err_percent"]
          == json.loads((ref_dir / "results.json").read_text())["t_err_percent"])

  # 6. Flipped bytes in the latest checkpoint: one line naming the step and the intact ones,
  # and the step it names resumes to the same result.
  assert _complete_steps(work)[-2:] == [10, 12]
  f = max((q for q in (work / "checkpoints" / "12" / "model").rglob("*") if q.is_file()),
          key=lambda q: q.stat().st_size)
  data = bytearray(f.read_bytes())
  data[100:140] = bytes(x ^ 0xFF for x in data[100:140])
  f.write_bytes(bytes(data))
  p = _run(route, work)
  assert p.returncode == 2 and "Traceback" not in p.stderr, p.stderr[-3000:]
  errors = _error_lines(p.stderr)
  assert len(errors) == 1 and len(errors[0]) < 600, p.stderr[-3000:]
  assert re.fullmatch(r"error: .*/checkpoints/12: checkpoint step 12 is damaged \(model/\S+ "
                      r"differs from the file that was saved\); the intact earlier checkpoints "
                      r"are steps 10(, \d+)*; rerun with --resume_step=10 to resume from step 10 "
                      r"\(the later steps move to .*checkpoints_set_aside\)", errors[0]), errors
  p = _run(route, work, extra=["--resume_step=10"])
  assert p.returncode == 0, p.stderr[-3000:]
  assert "resumed from step 10" in p.stdout
  b = checkpoints.load(work)
  _assert_trees_equal(a.params, b.params)
  assert _losses(work) == _losses(ref_dir)

  # 7. The same workdir with another architecture: refused naming the field, one line, exit 2,
  # and the trained checkpoint is untouched.
  kept, config_json = _complete_steps(work), (work / "config.json").read_bytes()
  p = _run(route, work, extra=["--config.model_kwargs.growth_rate=6"])
  assert p.returncode == 2, p.stderr[-3000:]
  assert "Traceback" not in p.stderr
  assert re.fullmatch(r"error: .*/config.json \[model_kwargs\]: the checkpoint \(step 12\) "
                      r"was trained with another config: model_kwargs.growth_rate 4 -> 6; .*",
                      _error_lines(p.stderr)[0]), p.stderr[-2000:]
  assert _complete_steps(work) == kept
  assert (work / "config.json").read_bytes() == config_json
  c = checkpoints.load(work)
  _assert_trees_equal(c.params, b.params)
