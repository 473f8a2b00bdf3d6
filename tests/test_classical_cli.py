"""`python -m experiments.classical` on a rendered ViZDoom route."""

import json
import math

import pytest

from experiments import classical
from experiments.configs import vonet


@pytest.fixture(scope="module")
def route():
  from jtopo.data import vizdoom
  return vizdoom.default_route(**dict(vonet.get_config("smoke").route_kwargs))


def test_mapping_run_against_itself_is_placed_exactly(route):
  # Known answer: every frame of the mapping run matches itself.
  out = classical.run(route, "map_run", say=lambda *a: None)
  rows = {r["method"]: r for r in out["rows"]}
  assert rows["HOG NN"]["accuracy_1m_percent"] == 100.0
  assert rows["SeqSLAM"]["accuracy_1m_percent"] == 100.0
  vo = rows["ORB mono (GT scale, optimistic)"]
  assert math.isfinite(vo["t_err_percent"]) and vo["t_err_percent"] >= 0


def test_cli_writes_json_for_the_query_run(route, tmp_path):
  out = tmp_path / "c.json"
  assert classical.main(["--route", str(route.root), "--no-vo", "--json", str(out)]) == 0
  res = json.loads(out.read_text())
  assert res["run"] == "query_run" and [r["method"] for r in res["rows"]] == ["HOG NN", "SeqSLAM"]
  assert all(0 <= r["accuracy_1m_percent"] <= 100 for r in res["rows"])


def test_missing_route_is_one_line_error(tmp_path, capsys):
  assert classical.main(["--route", str(tmp_path / "nope")]) == 2
  assert "route folder not found" in capsys.readouterr().err
