"""Smoke runs of the speed benchmarks: each `main(["--quick", ...])` runs and writes valid JSON.

Speed is never asserted here: a shared CI machine cannot promise a number.
These only check that the scripts a user runs still work end to end on tiny sizes.
"""

from __future__ import annotations

import json

from experiments.benchmarks import (common, compile_time, data_vs_train, localizer_latency,
                                    suite, train_throughput)
from tests.conftest import require_torch


def _read(path):
  out = json.loads(path.read_text())
  assert out["machine"]["cpus"] >= 1
  assert out["results"], out
  return out


def test_train_throughput_quick_writes_ratios(tmp_path):
  require_torch()
  path = tmp_path / "tt.json"
  assert train_throughput.main(["--quick", "--models", "vonet_smoke", "--repeats", "1",
                                "--json", str(path)]) == 0
  row = _read(path)["results"][0]
  assert row["jtopo_params"] == row["torch_params"]  # the same architecture on both sides
  for key in ("ratio_jtopo_over_torch", "flops_per_step", "jtopo_peak_fraction",
              "jtopo_rss_mb", "torch_rss_mb"):
    assert row[key] == row[key] and row[key] is not None, key  # present, not NaN


def test_localizer_latency_quick(tmp_path):
  path = tmp_path / "ll.json"
  assert localizer_latency.main(["--quick", "--frames", "2", "--places", "8",
                                 "--json", str(path)]) == 0
  row = _read(path)["results"][0]
  assert row["frame_ms"] >= row["vonet_ms"] > 0


def test_data_vs_train_quick(tmp_path):
  path = tmp_path / "dvt.json"
  assert data_vs_train.main(["--quick", "--repeats", "1", "--json", str(path)]) == 0
  assert _read(path)["results"][0]["data_over_train"] > 0


def test_suite_targets_table_from_partial_results(tmp_path):
  # The summary copes with benchmarks that did not run (None, never a crash or a false "met").
  rows = suite.targets({"localizer_latency": {"results": [{"frame_ms": 12.0}]}})
  met = {r["target"]: r["met"] for r in rows}
  assert met["localizer latency 128x96 (ms/frame)"] is True
  assert met["VONet quick cold compile (s)"] is None


def test_compile_time_child_reports_phases():
  # The parent's subprocess plumbing runs in the suite; here the child's measurement only.
  res = compile_time.child("vonet_smoke")
  assert res["compile_s"] > 0 and res["first_step_s"] >= res["compile_s"]


def test_table_and_json_helpers(tmp_path, capsys):
  common.print_table([{"a": "x", "b": 1.5}, {"a": "yy", "b": float("nan")}],
                     [("a", "A", "s"), ("b", "B", ".1f")])
  assert "1.5" in capsys.readouterr().out
  out = common.write_json(tmp_path / "sub" / "x.json", {"results": [1]})
  assert json.loads(out.read_text())["results"] == [1]


def test_the_torch_reference_standardises_images_as_jtopo():
  require_torch()
  import numpy as np
  import torch
  from experiments.benchmarks import torch_models
  from jtopo.models import layers
  x = np.random.default_rng(0).uniform(0, 1, (2, 12, 16, 3)).astype(np.float32)
  x[1] = 0.5  # a flat image: the std floor
  for mode in ("dataset", "image"):
    ours = np.asarray(layers.normalize_image(x, mode))
    theirs = torch_models._normalize(torch.from_numpy(x).permute(0, 3, 1, 2), mode)
    np.testing.assert_allclose(theirs.permute(0, 2, 3, 1).numpy(), ours, rtol=1e-5, atol=1e-5)
