"""Rules of the test suite itself: a test skips only through `tests/conftest.py`'s helpers.

`pytest.importorskip` turns a broken project module (or a missing hard dependency) into a
skip, and a bare `pytest.skip` or `skipif` skips in CI too. Only `conftest.missing` may skip:
it fails instead under the `JTOPO_REQUIRE_*` variables that CI sets.
"""

from __future__ import annotations

import pathlib
import re

TESTS = pathlib.Path(__file__).resolve().parent
SKIPS = re.compile(r"importorskip|pytest\.skip\b|mark\.skip|skipif|unittest\.skip")


def test_no_test_module_skips_outside_the_conftest_helpers():
  found = []
  for path in sorted(TESTS.glob("*.py")):
    if path.name in ("conftest.py", pathlib.Path(__file__).name):
      continue
    for lineno, line in enumerate(path.read_text().splitlines(), 1):
      if SKIPS.search(line):
        found.append(f"{path.name}:{lineno}: {line.strip()}")
  assert not found, "skips outside tests/conftest.py:\n" + "\n".join(found)


def test_the_helpers_skip_on_a_users_machine_and_fail_under_ci(monkeypatch):
  import pytest

  from tests import conftest

  monkeypatch.delenv("JTOPO_REQUIRE_TORCH", raising=False)
  with pytest.raises(pytest.skip.Exception, match="needs no_such_module_xyz"):
    conftest.require_module("no_such_module_xyz", "JTOPO_REQUIRE_TORCH")
  monkeypatch.setenv("JTOPO_REQUIRE_TORCH", "1")
  with pytest.raises(pytest.fail.Exception, match="JTOPO_REQUIRE_TORCH=1 forbids skipping"):
    conftest.require_module("no_such_module_xyz", "JTOPO_REQUIRE_TORCH")
  monkeypatch.setenv("JTOPO_SHARED", "/nonexistent-jtopo-shared")
  monkeypatch.setenv("JTOPO_REQUIRE_SHARED", "1")
  with pytest.raises(pytest.fail.Exception, match="JTOPO_REQUIRE_SHARED=1 forbids skipping"):
    conftest.require_shared("data")
  monkeypatch.delenv("JTOPO_REQUIRE_SHARED")
  with pytest.raises(pytest.skip.Exception, match="needs the shared data"):
    conftest.require_shared("data")
