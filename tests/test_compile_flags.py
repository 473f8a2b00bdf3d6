"""The XLA flags jtopo sets for faster compiles: added once, never over the user's own."""

from __future__ import annotations

import os
import subprocess
import sys

import pytest

SCRIPT = """
import os, warnings
warnings.simplefilter("error")
import jtopo
jtopo.enable_compilation_cache(os.environ["CACHE"])
import jax, jax.numpy as jnp
jnp.ones(2).block_until_ready()
print(os.environ.get("XLA_FLAGS", ""))
"""


def _flags(tmp_path, **env) -> str:
  e = {k: v for k, v in os.environ.items() if k not in ("XLA_FLAGS", "JTOPO_XLA_DEFAULTS")}
  e.update(env, CACHE=str(tmp_path / "cache"))
  r = subprocess.run([sys.executable, "-c", SCRIPT], capture_output=True, text=True, env=e,
                     timeout=120)
  assert r.returncode == 0, r.stderr[-2000:]
  return r.stdout.strip().splitlines()[-1] if r.stdout.strip() else ""


def test_fast_compile_flag_is_added_unless_the_user_sets_it(tmp_path):
  assert _flags(tmp_path) == "--xla_backend_optimization_level=1"
  assert _flags(tmp_path, XLA_FLAGS="--xla_cpu_use_xnnpack=false") == (
      "--xla_cpu_use_xnnpack=false --xla_backend_optimization_level=1")
  assert _flags(tmp_path, XLA_FLAGS="--xla_backend_optimization_level=3") == (
      "--xla_backend_optimization_level=3")
  assert _flags(tmp_path, JTOPO_XLA_DEFAULTS="off") == ""


def test_too_late_is_a_warning_not_a_silent_no_op(monkeypatch):
  import jax.numpy as jnp

  import jtopo

  jnp.ones(1).block_until_ready()  # the backend is running (the tests started it)
  monkeypatch.setenv("XLA_FLAGS", "")
  with pytest.warns(UserWarning, match="already running"):
    assert jtopo.fast_compile_flags() == ""
