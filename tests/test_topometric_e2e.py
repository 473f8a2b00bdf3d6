"""`python -m experiments.topometric` end to end on the smoke config, and the notebook."""

import json
import os
import pathlib
import subprocess
import sys

import nbclient
import nbformat
import pytest

from experiments import report
from tests.conftest import REPO

CONFIG = "experiments/configs/topometric.py:smoke"


# One learned VO baseline beside VONet (none by default), so its row is tested too.
BASELINE = "--config.vo_baselines=deepvo"


def _run(workdir, *overrides, check=True):
  proc = subprocess.run([sys.executable, "-m", "experiments.topometric", "--config", CONFIG,
                         "--workdir", str(workdir), BASELINE, *overrides], cwd=REPO, capture_output=True,
                        text=True, timeout=900)
  if check and proc.returncode != 0:
    raise AssertionError(f"exit {proc.returncode}\n{proc.stdout[-3000:]}\n{proc.stderr[-3000:]}")
  return proc


@pytest.fixture(scope="module")
def finished_run(tmp_path_factory):
  root = tmp_path_factory.mktemp("topometric")
  proc = _run(root / "run")
  return root, proc


def test_end_to_end_writes_table5_results_and_figures(finished_run):
  root, proc = finished_run
  assert "Table 5" in proc.stdout and "topo t %" in proc.stdout
  res = json.loads((root / "run" / "results.json").read_text())
  methods = [r["method"] for r in res["table5"]]
  # The smoke route has no depth: no ORB RGB-D row.
  assert methods == ["VONet + LocNet", "DeepVO + LocNet", "VONet + HOG"]
  for row in res["table5"]:
    for kind in ("metric", "topometric", "paper_mode"):
      assert row[kind]["num_segments"] > 0
      assert row[kind]["t_err_percent"] >= 0 and row[kind]["r_err_deg_per_m"] >= 0
      assert 0 <= row[kind]["within_1m_percent"] <= row[kind]["within_2m_percent"] <= 100
  # The fusion used place matches and changed the trajectory (not the VO returned unchanged).
  used = [r for r in res["table5"] if r["accepted_matches"] > 0]
  assert used, [r["accepted_matches"] for r in res["table5"]]
  assert any(r["topometric"]["ate_m"] != r["metric"]["ate_m"] for r in used)
  # The inputs of every row, re-fusable by experiments.fuse.
  inputs = root / "run" / "fuse_inputs_query_run"
  assert {"nodes.csv", "gt.csv", "vo_vonet.csv", "vo_deepvo.csv", "places_locnet.csv",
          "places_hog.csv"} <= {p.name for p in inputs.iterdir()}
  for fig in ("trajectories.png", "error_vs_distance.png"):
    assert (root / "run" / fig).stat().st_size > 10_000
  # The fused trajectory of VONet is written as a route CSV, one row a query frame.
  lines = (root / "run" / "topometric_query_run.csv").read_text().splitlines()
  assert lines[0] == "frame,timestamp_s,x_m,y_m,yaw_rad" and len(lines) == res["num_frames"] + 1
  assert set(res["networks"]) == {"vonet", "locnet", "deepvo"}
  # The docs' Markdown table of the run: one line a row, under its header.
  table = report.table5(res).splitlines()
  assert len(table) == 2 + len(methods) and table[2].startswith("| VONet + LocNet | ")


def test_changing_fusion_settings_reuses_the_networks(finished_run):
  root, first = finished_run
  proc = _run(root / "run_delta", "--config.fusion.delta=0.2")
  assert proc.stdout.count("reusing") == 3 and "training" not in proc.stdout
  a = json.loads((root / "run" / "results.json").read_text())
  b = json.loads((root / "run_delta" / "results.json").read_text())
  assert b["fusion"]["delta"] == 0.2 and a["networks"] == b["networks"]
  # The metric (VO-only) rows are the same networks' predictions: identical.
  assert a["table5"][0]["metric"] == b["table5"][0]["metric"]


def test_mirror_averaged_vo_rows_reuse_the_networks(finished_run):
  root, _ = finished_run
  proc = _run(root / "run_mirror", "--config.vo_mirror_average=True")
  assert proc.stdout.count("reusing") == 3 and "training" not in proc.stdout
  assert proc.stdout.count("mirror-averaged predictions of") == 2  # VONet and DeepVO
  a = json.loads((root / "run" / "results.json").read_text())
  b = json.loads((root / "run_mirror" / "results.json").read_text())
  assert not a["vo_mirror_average"] and b["vo_mirror_average"]
  # The learned VO rows fuse other odometry; the classical places are the same.
  assert a["table5"][0]["metric"] != b["table5"][0]["metric"]
  preds = sorted(p.name for p in pathlib.Path(b["networks"]["vonet"]).glob("vo_predictions_*"))
  assert any(p.endswith("_query_run_mirror.csv") for p in preds), preds


def test_fusion_sweep_without_retraining(finished_run):
  root, _ = finished_run
  proc = subprocess.run(
      [sys.executable, "-m", "experiments.sweep", "--config", CONFIG, "--sweep",
       "fusion.lambda_smooth=0.01,1.0", f"--config.networks_dir={root / 'networks'}", BASELINE,
       "--workdir", str(root / "sweep")], cwd=REPO, capture_output=True, text=True, timeout=900)
  assert proc.returncode == 0, proc.stderr[-3000:]
  assert "training" not in proc.stdout and proc.stdout.count("reusing") == 6
  out = json.loads((root / "sweep" / "sweep.json").read_text())
  assert [r["overrides"]["fusion.lambda_smooth"] for r in out["runs"]] == ["0.01", "1.0"]
  assert all("t_err_percent_topometric" in r["results"] for r in out["runs"])
  assert "t_err_percent_topometric" in proc.stdout  # the comparison table


def test_bad_fusion_setting_is_a_clear_error(finished_run):
  root, _ = finished_run
  proc = _run(root / "bad", "--config.fusion.stride=5", check=False)
  assert proc.returncode == 2
  assert "stride" in proc.stderr and "Traceback" not in proc.stderr
  proc = _run(root / "bad", "--config.fusion.no_such_thing=1", check=False)
  assert proc.returncode == 2 and "no_such_thing" in proc.stderr


def test_notebook_runs_on_the_finished_run(finished_run):
  root, _ = finished_run
  nb = nbformat.read(REPO / "notebooks" / "topometric_demo.ipynb", as_version=4)
  os.environ["JTOPO_RUN"] = str(root / "run")
  try:
    nbclient.NotebookClient(nb, timeout=600, kernel_name="python3",
                            resources={"metadata": {"path": str(REPO)}}).execute()
  finally:
    del os.environ["JTOPO_RUN"]
  text = "".join(o.get("text", "") for c in nb.cells if c.cell_type == "code"
                 for o in c.get("outputs", []))
  assert "max |streamed - offline|" in text and "topometric: t_err_percent" in text
  images = [o for c in nb.cells for o in c.get("outputs", []) if "image/png" in o.get("data", {})]
  assert len(images) == 2
