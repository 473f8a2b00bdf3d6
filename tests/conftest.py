"""Shared test fixtures: the compilation cache and the location of ../shared.

Tests that read the real data in ../shared find it through `shared_path`. Where it is absent
(a user's fresh clone) they skip with a reason; with `JTOPO_REQUIRE_SHARED=1` (set by
`.ci/run`) they fail instead.
"""

from __future__ import annotations

import os
import pathlib

import pytest

import jtopo

jtopo.enable_compilation_cache()

REPO = pathlib.Path(__file__).resolve().parent.parent


def shared_root() -> pathlib.Path:
  return pathlib.Path(os.environ.get("JTOPO_SHARED", REPO.parent / "shared"))


def require_shared(*parts: str) -> pathlib.Path:
  """Returns `../shared/<parts>`, skipping (or failing under JTOPO_REQUIRE_SHARED=1) if absent."""
  path = shared_root().joinpath(*parts)
  if not path.exists():
    msg = (f"needs the shared data {path} (set JTOPO_SHARED to the folder holding data/)")
    if os.environ.get("JTOPO_REQUIRE_SHARED") == "1":
      pytest.fail(msg + "; JTOPO_REQUIRE_SHARED=1 forbids skipping")
    pytest.skip(msg)
  return path


@pytest.fixture
def shared_path():
  """`shared_path("data", "kitti_gt", "00.txt")` -> the file, or skip/fail as above."""
  return require_shared
