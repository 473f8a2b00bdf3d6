"""`python -m experiments.report`: the docs' tables from the runs' JSON, and its bad inputs."""

import doctest
import json
import pathlib
import subprocess
import sys

from experiments import report
from tests.conftest import REPO


def _metrics(t, r, w1, w2, ate):
  return {"t_err_percent": t, "r_err_deg_per_m": r, "within_1m_percent": w1,
          "within_2m_percent": w2, "ate_m": ate}


def _routes_row(map_name, places, t):
  row = {"map": map_name, "condition": "clean", "odometry": "orb_rgbd", "places": places,
         "place_accuracy_1m_percent": 41.2, "frames": 1647, "default_matches_used": 1132,
         "default_improvement": 5.4 / t}
  for prefix, m in (("vo", _metrics(5.4, 0.18, 3.0, 5.0, 6.8)),
                    ("default", _metrics(t, 0.16, 76.0, 97.0, 0.9)),
                    ("paper", _metrics(52.6, 1.0, 10.0, 33.0, 20.0))):
    row.update({f"{prefix}_{k}": v for k, v in m.items()})
  return row


def test_docstring_examples():
  assert doctest.testmod(report).failed == 0


def test_fusion_routes_rows_in_order_and_filtered():
  rows = [_routes_row("freedoom1:E1M6", "hog", 4.6), _routes_row("freedoom1:E1M6", "seqslam", 3.0),
          _routes_row("freedoom2:MAP29", "hog", float("nan"))]
  text = report.fusion_routes({"rows": rows}).splitlines()
  assert text[0].startswith("| map | query | odometry |") and len(text) == 5
  assert text[2] == ("| freedoom1:E1M6 | clean | orb_rgbd | hog (41 %) | 5.4 / 0.18 | 4.6 / 0.16 "
                     "| 1.17x | 76 / 97 % | 6.8 / 0.9 | 1132 of 1647 | 52.6 | 33 % |")
  assert "| - / 0.16 | -x |" in text[4]  # an undefined error is a dash, never "nan"
  only = report.fusion_routes({"rows": rows}, places=["seqslam"]).splitlines()
  assert len(only) == 3 and "seqslam (41 %)" in only[2]
  assert len(report.fusion_routes({"rows": rows}, maps=["freedoom2:MAP29"]).splitlines()) == 3


def test_update_replaces_only_its_block_and_keeps_the_file_on_error(tmp_path):
  results = {"table5": [{
      "method": "VONet + LocNet", "num_frames": 1647, "improvement_t": 2.966,
      "accepted_matches": 1449, "metric": _metrics(78.9, 2.31, 3.0, 5.0, 30.0),
      "topometric": _metrics(26.6, 1.31, 57.2, 82.1, 2.94),
      "paper_mode": _metrics(55.9, 1.9, 10.0, 20.0, 9.0)}]}
  (tmp_path / "results.json").write_text(json.dumps(results))
  doc = tmp_path / "results.md"
  text = ("# Results\n\n<!-- report:table5 -->\n| old |\n<!-- /report:table5 -->\n\nprose\n"
          "<!-- report:fusion_routes -->\n| keep |\n<!-- /report:fusion_routes -->\n")
  doc.write_text(text)
  assert report.main(["table5", str(tmp_path / "results.json"), "--update", str(doc)]) == 0
  new = doc.read_text()
  assert "| old |" not in new and "| keep |" in new and new.startswith("# Results\n\n")
  assert ("| VONet + LocNet | 78.9 / 2.31 | 26.6 / 1.31 | 2.97x | 57 / 82 % | 2.9 | 1,449 | "
          "55.9 |") in new
  assert "| matches (of 1,647) |" in new
  # A block the file lacks: one line, and the file as it was.
  proc = subprocess.run([sys.executable, "-m", "experiments.report", "table5",
                         str(tmp_path / "results.json"), "--block", "table9", "--update",
                         str(doc)], cwd=REPO, capture_output=True, text=True, timeout=120)
  assert proc.returncode == 2 and proc.stderr.count("\n") == 1
  assert proc.stderr.startswith(f"error: {doc}: expected one block <!-- report:table9 -->")
  assert doc.read_text() == new and sorted(p.name for p in tmp_path.iterdir()) == [
      "results.json", "results.md"]


def test_bad_inputs_are_one_line_errors(tmp_path, capsys):
  bad = tmp_path / "bad.json"
  bad.write_text("{not json")
  assert report.main(["table5", str(bad)]) == 2
  assert capsys.readouterr().err.startswith(f"error: {bad}: not JSON")
  assert report.main(["fusion-routes", str(tmp_path / "missing.json")]) == 2
  assert "missing.json: cannot read" in capsys.readouterr().err
  (tmp_path / "routes.json").write_text(json.dumps({"rows": [{"map": "freedoom1:E1M6"}]}))
  assert report.main(["fusion-routes", str(tmp_path / "routes.json")]) == 2
  err = capsys.readouterr().err
  assert err.count("\n") == 1 and "row 0 has no field 'condition'" in err
  (tmp_path / "r5.json").write_text(json.dumps({"rows": []}))
  assert report.main(["table5", str(tmp_path / "r5.json")]) == 2
  assert "no 'table5' rows" in capsys.readouterr().err


def test_fusion_routes_of_several_files_in_their_order(tmp_path, capsys):
  (tmp_path / "a.json").write_text(json.dumps({"rows": [_routes_row("freedoom1:E1M6", "oracle",
                                                                    3.7)]}))
  (tmp_path / "b.json").write_text(json.dumps({"rows": [
      _routes_row("freedoom2:MAP02", "hog", 21.8), _routes_row("freedoom2:MAP02", "oracle", 10.1)]}))
  assert report.main(["fusion-routes", str(tmp_path / "a.json"), str(tmp_path / "b.json"),
                      "--places", "oracle"]) == 0
  lines = capsys.readouterr().out.splitlines()
  assert [line.split(" | ")[0] for line in lines[2:4]] == ["| freedoom1:E1M6", "| freedoom2:MAP02"]
  assert len(lines) == 4
  assert report.main(["fusion-routes", str(tmp_path / "a.json"), "--places", "hog"]) == 2
  assert "a.json: no rows for places ['hog']" in capsys.readouterr().err


def test_fusion_summary_by_hand(tmp_path, capsys):
  """Geometric means of the improvement and mean shares within 2 m, one row per --rows."""
  a = [_routes_row("freedoom1:E1M6", "hog", 2.7), _routes_row("freedoom1:E1M9", "hog", 1.35),
       _routes_row("freedoom1:E1M9", "oracle", 1.0)]
  a[1]["condition"] = "both"
  a[1]["default_within_2m_percent"] = 50.0
  b = [_routes_row("freedoom1:E1M6", "hog", 5.4)]
  for name, rows in (("a.json", a), ("b.json", b)):
    (tmp_path / name).write_text(json.dumps({"rows": rows}))
  assert report.main(["fusion-summary", "--rows", f"new={tmp_path / 'a.json'}",
                      "--rows", f"old={tmp_path / 'b.json'}", "--places", "hog"]) == 0
  lines = capsys.readouterr().out.splitlines()
  assert lines[0] == "| rows | orb_rgbd, clean | orb_rgbd, both |"
  # 5.4 / 2.7 = 2x and 5.4 / 1.35 = 4x; the oracle row is left out by --places.
  assert lines[2] == "| new | 2.00x / 97.0 % (1 rows) | 4.00x / 50.0 % (1 rows) |"
  assert lines[3] == "| old | 1.00x / 97.0 % (1 rows) | - |"
  assert report.main(["fusion-summary", "--rows", "new"]) == 2
  assert capsys.readouterr().err == "error: --rows: expected LABEL=A.json,B.json, got 'new'\n"


def _seed_run(folder, seed, values, task="vo"):
  """A workdir with evaluate_nets' results: `values` maps (condition, mirrored) to the metric."""
  folder.mkdir()
  metric = report.SEED_METRICS[task][0]
  for (cond, mirrored), v in values.items():
    r = {"task": task, metric: v, "query_conditions": cond, "mirror_average": mirrored,
         "seed": seed, "train_time_s": 900.0 + seed}
    (folder / f"results_{cond}{'_mirror' if mirrored else ''}.json").write_text(json.dumps(r))
  return str(folder)


def test_seeds_mean_and_sample_std_by_hand(tmp_path, capsys):
  """Means and sample stds over the seeds, a row per recipe and mirroring, the conditions in
  their named order, and only the evaluations every seed has."""
  vo = [_seed_run(tmp_path / f"vo{s}", s, {("both", False): b, ("clean", False): c,
                                           ("clean", True): m})
        for s, (b, c, m) in enumerate([(30.0, 20.0, 18.0), (34.0, 22.0, 18.0),
                                       (32.0, 27.0, 21.0)])]
  # A fourth condition that only one seed has is left out.
  (pathlib.Path(vo[0]) / "results_light.json").write_text(json.dumps(
      {"task": "vo", "t_err_percent": 1.0, "query_conditions": "light"}))
  places = [_seed_run(tmp_path / f"loc{s}", s, {("clean", False): a}, task="places")
            for s, a in enumerate([80.0, 84.0])]
  out = tmp_path / "seeds.json"
  assert report.main(["seeds", "--runs", "VONet=" + ",".join(vo), "--runs",
                      "LocNet=" + ",".join(places), "--json", str(out)]) == 0
  lines = capsys.readouterr().out.splitlines()
  assert lines[0] == "| network | seeds | clean | both |"
  # clean: mean 23, sample std sqrt(((-3)^2 + (-1)^2 + 4^2) / 2) = sqrt(13) = 3.61.
  assert lines[2] == "| VONet | 3 | 23.0 ± 3.6 (20.0, 22.0, 27.0) | 32.0 ± 2.0 (30.0, 34.0, 32.0) |"
  assert lines[3] == "| VONet, mirror-averaged | 3 | 19.0 ± 1.7 (18.0, 18.0, 21.0) | - |"
  assert lines[4] == "| LocNet | 2 | 82.0 ± 2.8 (80.0, 84.0) | - |"
  values = json.loads(out.read_text())
  assert values["VONet"]["both"]["per_seed"] == [30.0, 34.0, 32.0]
  assert values["VONet"]["both"]["seeds"] == [0, 1, 2]
  assert values["LocNet"]["clean"]["metric"] == "accuracy_1m_percent"
  assert "light" not in values["VONet"]


def test_seeds_bad_inputs_are_one_line_errors(tmp_path, capsys):
  empty = tmp_path / "empty"
  empty.mkdir()
  assert report.main(["seeds", "--runs", f"VONet={empty}"]) == 2
  err = capsys.readouterr().err
  assert err.count("\n") == 1 and f"{empty}: no results_*.json" in err
  (empty / "results_clean.json").write_text(json.dumps({"t_err_percent": 3.0}))
  assert report.main(["seeds", "--runs", f"VONet={empty}"]) == 2
  assert "results_clean.json: no 'task'" in capsys.readouterr().err
  a = _seed_run(tmp_path / "a", 0, {("clean", False): 20.0})
  b = _seed_run(tmp_path / "b", 1, {("both", False): 30.0})
  assert report.main(["seeds", "--runs", f"VONet={a},{b}"]) == 2
  assert "no evaluation that every workdir has" in capsys.readouterr().err
  assert report.main(["seeds", "--runs", "VONet"]) == 2
  assert capsys.readouterr().err == "error: --runs: expected LABEL=W0,W1,W2, got 'VONet'\n"
