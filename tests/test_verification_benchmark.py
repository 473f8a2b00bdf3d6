"""`experiments.benchmarks.verification` on a tiny rendered route with depth."""

import json
import math

import pytest

from experiments.benchmarks import verification
from experiments.configs import vonet
from jtopo import sim


@pytest.fixture(scope="module")
def route():
  return sim.default_route(**dict(vonet.get_config("smoke").route_kwargs), depth=True,
                           progress=False)


def test_the_mapping_run_verifies_against_its_own_key_frames(route):
  row = verification.measure(route.root, "map_run", step=1, far_m=0.0, say=lambda *a: None)
  assert row["frames_tested"] == len(route.map_run)
  # The quarter of the frames nearest their key-frame include the key-frames themselves: the
  # same image and depth, so every one verifies, at the key-frame's pose.
  assert row["power_distance_q1_percent"] == 100.0
  assert 0.0 < row["power_percent"] <= 100.0
  assert row["error_median_m"] < 0.2 and row["error_over_2m_percent"] == 0.0
  assert row["far_tested"] == len(route.map_run)  # far_m 0: every frame has a far candidate
  assert 0.0 <= row["false_percent"] <= 100.0
  for name in ("contrast", "distance"):
    shares = [row[f"power_{name}_{q}_percent"] for q in verification.QUARTILES]
    assert all(math.isnan(s) or 0.0 <= s <= 100.0 for s in shares)


def test_cli_writes_a_row_a_route(route, tmp_path, capsys):
  out = tmp_path / "v.json"
  assert verification.main([str(route.root), "--run", "map_run", "--step", "2",
                            "--json", str(out)]) == 0
  res = json.loads(out.read_text())
  assert res["benchmark"] == "verification" and res["step"] == 2
  assert [r["route"] for r in res["rows"]] == [route.root.name]
  assert res["rows"][0]["frames_tested"] == len(range(0, len(route.map_run), 2))
  assert "power %" in capsys.readouterr().out


def test_bad_input_is_one_line_naming_it(route, tmp_path, capsys):
  missing = tmp_path / "no_route"
  assert verification.main([str(missing), "--json", str(tmp_path / "v.json")]) == 2
  err = capsys.readouterr().err.strip()
  assert err.startswith("error: ") and str(missing) in err and "\n" not in err
  assert verification.main([str(route.root), "--step", "0"]) == 2
  assert "--step" in capsys.readouterr().err
  assert verification.main(["--workdir", str(tmp_path)]) == 2
  assert "no route folders" in capsys.readouterr().err
  assert not (tmp_path / "v.json").exists()
  flat = sim.default_route(**dict(vonet.get_config("smoke").route_kwargs), progress=False)
  assert verification.main([str(flat.root)]) == 2
  err = capsys.readouterr().err
  assert "route.json" in err and "depth" in err
