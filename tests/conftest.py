"""Shared test fixtures: the compilation cache, and the one way a test may skip.

A test that needs something a user's machine may lack (the real data in ../shared, PyTorch for
the reference models) asks for it through `require_shared` or `require_module`. Where it is
absent they skip with a reason; with the matching `JTOPO_REQUIRE_*` variable set to 1
(`.ci/run` sets `JTOPO_REQUIRE_SHARED=1` and `JTOPO_REQUIRE_TORCH=1`) they fail instead, so CI
never passes by skipping. Installed dependencies (vizdoom, scikit-misc) are imported plainly:
a test of them never skips. `tests/test_suite_rules.py` checks that no test module skips any
other way.
"""

from __future__ import annotations

import importlib
import os
import pathlib

import pytest

import jtopo

jtopo.enable_compilation_cache()

REPO = pathlib.Path(__file__).resolve().parent.parent

def missing(reason: str, env: str):
  """Skips the test with `reason`, or fails it when the environment variable `env` is 1."""
  if os.environ.get(env) == "1":
    pytest.fail(f"{reason}; {env}=1 forbids skipping")
  pytest.skip(reason)


def require_module(name: str, env: str, hint: str = ""):
  """Imports and returns the module `name`; where it cannot be imported, `missing(...)`.

  Only for optional third-party packages (e.g. `torch` with `JTOPO_REQUIRE_TORCH`); a project
  module or an installed dependency is imported directly, so that breaking it fails.
  """
  try:
    return importlib.import_module(name)
  except ImportError as e:
    missing(f"needs {name}" + (f" ({hint})" if hint else "") + f": {e}", env)


def require_torch():
  """`torch`, seeded; skips or fails (`JTOPO_REQUIRE_TORCH=1`) as `require_module`."""
  torch = require_module("torch", "JTOPO_REQUIRE_TORCH",
                         "pip install torch==2.13.0, the CPU build")
  torch.manual_seed(0)
  return torch


def shared_root() -> pathlib.Path:
  return pathlib.Path(os.environ.get("JTOPO_SHARED", REPO.parent / "shared"))


def require_shared(*parts: str) -> pathlib.Path:
  """Returns `../shared/<parts>`; where it is absent, `missing(...)` under JTOPO_REQUIRE_SHARED."""
  path = shared_root().joinpath(*parts)
  if not path.exists():
    missing(f"needs the shared data {path} (set JTOPO_SHARED to the folder holding data/)",
            "JTOPO_REQUIRE_SHARED")
  return path


@pytest.fixture
def shared_path():
  """`shared_path("data", "kitti_gt", "00.txt")` -> the file, or skip/fail as above."""
  return require_shared
