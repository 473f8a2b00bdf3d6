"""An installed jtopo brings its experiments: the CLIs and their configs work from any directory."""

from __future__ import annotations

import fnmatch
import os
import subprocess
import sys
import tomllib

from jtopo import configs
from tests.conftest import REPO


def _packages(include) -> set[str]:
  """The packages setuptools' `find` with these `include` patterns collects from the checkout."""
  tops = [d for d in REPO.iterdir() if (d / "__init__.py").is_file()]
  names = {".".join(p.parent.relative_to(REPO).parts) for d in tops for p in d.rglob("__init__.py")}
  return {n for n in names if any(fnmatch.fnmatchcase(n, pattern) for pattern in include)}


def test_the_package_ships_the_experiments_and_their_configs():
  find = tomllib.loads((REPO / "pyproject.toml").read_text())["tool"]["setuptools"]["packages"]
  found = _packages(find["find"]["include"])
  assert {"jtopo", "jtopo.sim", "jtopo.topometric", "experiments", "experiments.configs",
          "experiments.benchmarks"} <= found
  assert not any(p.startswith("tests") for p in found)


def test_a_config_path_resolves_outside_the_checkout(tmp_path, monkeypatch):
  monkeypatch.chdir(tmp_path)
  config = configs.load_config_file("experiments/configs/vonet.py:smoke")
  assert config.model == "vonet"


def test_a_cli_runs_from_another_directory(tmp_path):
  # The user's own folder: relative --config and --workdir paths; the package is on the path
  # as an installed one is, but the working directory holds nothing of it.
  env = {**os.environ, "PYTHONPATH": str(REPO)}
  r = subprocess.run([sys.executable, "-m", "experiments.vonet", "--config",
                      "experiments/configs/vonet.py:smoke", "--config.nonexistent=1"],
                     cwd=tmp_path, capture_output=True, text=True, env=env, timeout=300)
  # The config file was found and read: the override is refused by name, not the file.
  assert r.returncode == 2, r.stderr[-2000:]
  assert r.stderr.startswith("error: [nonexistent]: unknown config field"), r.stderr
