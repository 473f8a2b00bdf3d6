r"""Results tables in Markdown from the runs' JSON, written into the docs' tables.

  python -m experiments.report table5 runs/topometric_quick/results.json [--update docs/results.md]
  python -m experiments.report fusion-routes runs/fusion_routes.json [MORE.json ...] \
      [--places hog seqslam] [--maps freedoom1:E1M6 ...] [--block NAME] [--update docs/results.md]
  python -m experiments.report fusion-summary --rows "defaults=a.json,b.json" \
      --rows "ablation=c.json,d.json" [--places hog seqslam] [--block NAME] [--update FILE]
  python -m experiments.report seeds --runs "VONet=runs/vonet_s0,runs/vonet_s1,runs/vonet_s2" \
      [--runs LABEL=W0,W1,...] [--json seeds.json] [--block NAME] [--update FILE]

`table5` lays out the `table5` rows of `python -m experiments.topometric`'s `results.json`;
`fusion-routes` the rows of `python -m experiments.benchmarks.fusion_routes --json` (of several
files, one after the other), optionally only some recognisers or maps; `fusion-summary` one row
per `--rows LABEL=FILES` (comma-separated JSON of that benchmark): for each odometry and query
condition, the geometric mean of the improvement and the mean share of frames within 2 m over
the files' rows (of `--places`); `seeds` one row per `--runs LABEL=WORKDIRS` (the workdirs of
one recipe trained with different seeds) and mirror averaging, one column per query condition:
the mean ± sample std over the workdirs of each evaluation they all have (the `results_*.json`
of `experiments.evaluate_nets`; t % for VO, the share within 1 m for places), `--json` the
per-seed values beside them. The table is printed; with `--update FILE` it also replaces the
lines between `<!-- report:NAME -->` and `<!-- /report:NAME -->` in FILE (NAME: `--block`, by
default the sub-command's name with `_` for `-`), so the numbers in the docs are the runs' own.
The file is rewritten atomically: a failure leaves it as it was. Bad input (a missing or
malformed JSON file, rows without the fields of their table, a file without the block) prints
one line `error: ...` and exits with status 2.
"""

from __future__ import annotations

import argparse
import json
import math
import pathlib
import re
import sys
from typing import Sequence

from jtopo import atomic
from jtopo.errors import JtopoError

TABLE5_HEADER = ("inputs", "metric t % / r °/m", "topometric t % / r °/m", "improvement",
                 "within 1 m / 2 m", "ATE m", "matches (of {frames})", "paper mode t %")
ROUTES_HEADER = ("map", "query", "odometry", "places (best node within 1 m)",
                 "VO t % / r °/m", "default t % / r °/m", "improvement", "within 1 m / 2 m",
                 "ATE m: VO / default", "matches", "paper t %", "paper within 2 m")


class ReportError(JtopoError):
  """Bad input of the report: the message names the file and the field or block."""


def _num(value, fmt: str) -> str:
  if value is None or (isinstance(value, float) and not math.isfinite(value)):
    return "-"
  return format(value, fmt)


def _cell(text) -> str:
  """A Markdown table cell: a `|` of the text escaped, so it stays in its column; line breaks
  become spaces."""
  return " ".join(str(text).replace("|", "\\|").split())


def _markdown(header: Sequence[str], rows: Sequence[Sequence[str]]) -> str:
  lines = ["| " + " | ".join(map(_cell, header)) + " |",
           "| " + " | ".join("---" for _ in header) + " |"]
  lines += ["| " + " | ".join(map(_cell, r)) + " |" for r in rows]
  return "\n".join(lines)


def _field(row: dict, path: str, source: str, index: int):
  value = row
  for key in path.split("."):
    if not isinstance(value, dict) or key not in value:
      raise ReportError(f"{source}: row {index} has no field {path!r}")
    value = value[key]
  return value


def _number_field(row: dict, path: str, source: str, index: int):
  """A field that must be a number, or null (an undefined value)."""
  value = _field(row, path, source, index)
  if value is not None and (isinstance(value, bool) or not isinstance(value, (int, float))):
    raise ReportError(f"{source}: row {index}: {path!r} is {value!r}, not a number"[:200])
  return value


def _num_field(row: dict, path: str, source: str, index: int, fmt: str) -> str:
  """`_num` of a field that must be a number (or null, or NaN: printed as a dash)."""
  value = _number_field(row, path, source, index)
  if "," in fmt and isinstance(value, float) and math.isfinite(value):
    if value != int(value):
      raise ReportError(f"{source}: row {index}: {path!r} is {value!r}, not a whole number")
    value = int(value)
  return _num(value, fmt)


def table5(results: dict, source: str = "results.json") -> str:
  """The Markdown Table 5 of a topometric run's `results.json` (as a dict).

  >>> m = {"t_err_percent": 78.9, "r_err_deg_per_m": 2.31, "within_1m_percent": 3.0,
  ...      "within_2m_percent": 5.0, "ate_m": 30.0}
  >>> t = dict(m, t_err_percent=26.6, r_err_deg_per_m=1.31, within_1m_percent=57.2,
  ...          within_2m_percent=82.1, ate_m=2.94)
  >>> row = {"method": "VONet + LocNet", "metric": m, "topometric": t, "num_frames": 1647,
  ...        "paper_mode": dict(m, t_err_percent=55.9), "improvement_t": 2.966,
  ...        "accepted_matches": 1449}
  >>> print(table5({"table5": [row]}).splitlines()[2])
  | VONet + LocNet | 78.9 / 2.31 | 26.6 / 1.31 | 2.97x | 57 / 82 % | 2.9 | 1,449 | 55.9 |
  """
  rows = results.get("table5") if isinstance(results, dict) else None
  if not isinstance(rows, list) or not rows:
    raise ReportError(f"{source}: no 'table5' rows (is it a topometric run's results.json?)")
  cells = []
  for i, r in enumerate(rows):
    f = lambda path: _field(r, path, source, i)  # pylint: disable=cell-var-from-loop
    n = lambda path, fmt: _num_field(r, path, source, i, fmt)  # noqa: E731
    cells.append([
        str(f("method")),
        f"{n('metric.t_err_percent', '.1f')} / {n('metric.r_err_deg_per_m', '.2f')}",
        f"{n('topometric.t_err_percent', '.1f')} / "
        f"{n('topometric.r_err_deg_per_m', '.2f')}",
        f"{n('improvement_t', '.2f')}x",
        f"{n('topometric.within_1m_percent', '.0f')} / "
        f"{n('topometric.within_2m_percent', '.0f')} %",
        n('topometric.ate_m', ".1f"),
        n('accepted_matches', ","),
        n('paper_mode.t_err_percent', ".1f")])
  header = list(TABLE5_HEADER)
  header[6] = header[6].format(frames=_num_field(rows[0], "num_frames", source, 0, ","))
  return _markdown(header, cells)


def fusion_routes(results: dict, places: Sequence[str] = (), maps: Sequence[str] = (),
                  source: str = "fusion_routes.json") -> str:
  """The Markdown table of a `fusion_routes` benchmark's JSON, its rows in their order,
  optionally only those of some recognisers (`places`) and maps."""
  rows = results.get("rows") if isinstance(results, dict) else None
  if not isinstance(rows, list):
    raise ReportError(f"{source}: no 'rows' (is it the JSON of benchmarks.fusion_routes?)")
  return fusion_routes_rows([(source, i, r) for i, r in enumerate(rows)], places, maps)


def fusion_routes_rows(rows: Sequence[tuple[str, int, dict]], places: Sequence[str] = (),
                       maps: Sequence[str] = ()) -> str:
  """`fusion_routes` of `(source, index, row)` triples, from one file or several."""
  cells = []
  for source, i, r in rows:
    f = lambda path: _field(r, path, source, i)  # pylint: disable=cell-var-from-loop
    n = lambda path, fmt: _num_field(r, path, source, i, fmt)  # noqa: E731
    if (places and f("places") not in places) or (maps and f("map") not in maps):
      continue
    cells.append([
        str(f("map")), str(f("condition")), str(f("odometry")),
        f"{f('places')} ({n('place_accuracy_1m_percent', '.0f')} %)",
        f"{n('vo_t_err_percent', '.1f')} / {n('vo_r_err_deg_per_m', '.2f')}",
        f"{n('default_t_err_percent', '.1f')} / "
        f"{n('default_r_err_deg_per_m', '.2f')}",
        f"{n('default_improvement', '.2f')}x",
        f"{n('default_within_1m_percent', '.0f')} / "
        f"{n('default_within_2m_percent', '.0f')} %",
        f"{n('vo_ate_m', '.1f')} / {n('default_ate_m', '.1f')}",
        f"{f('default_matches_used')} of {f('frames')}",
        n('paper_t_err_percent', ".1f"),
        f"{n('paper_within_2m_percent', '.0f')} %"])
  if not cells:
    sources = ", ".join(dict.fromkeys(src for src, _, _ in rows)) or "the input"
    raise ReportError(f"{sources}: no rows for places {list(places) or 'any'} and maps "
                      f"{list(maps) or 'any'}")
  return _markdown(ROUTES_HEADER, cells)


def fusion_summary(runs: Sequence[tuple[str, Sequence[tuple[str, int, dict]]]],
                   places: Sequence[str] = ()) -> str:
  """One row per `(label, rows)`: per odometry and condition, `geo-mean improvement x / mean
  within 2 m %` over the rows (of `places`), the columns in the order the rows first show them."""
  columns, cells = [], []
  for label, rows in runs:
    groups = {}
    for source, i, r in rows:
      f = lambda path: _field(r, path, source, i)  # pylint: disable=cell-var-from-loop
      if places and f("places") not in places:
        continue
      key = (str(f("odometry")), str(f("condition")))
      if key not in columns:
        columns.append(key)
      groups.setdefault(key, []).append(
          (float(_number_field(r, "default_improvement", source, i)),
           float(_number_field(r, "default_within_2m_percent", source, i))))
    if not groups:
      raise ReportError(f"{label}: no rows for places {list(places) or 'any'}")
    cells.append((label, groups))
  out = []
  for label, groups in cells:
    row = [label]
    for key in columns:
      vals = groups.get(key)
      if not vals:
        row.append("-")
        continue
      geo = math.exp(sum(math.log(v) for v, _ in vals) / len(vals))
      row.append(f"{geo:.2f}x / {sum(w for _, w in vals) / len(vals):.1f} % ({len(vals)} rows)")
    out.append(row)
  return _markdown(["rows", *(f"{o}, {c}" for o, c in columns)], out)


SEED_METRICS = {"vo": ("t_err_percent", "t %"), "places": ("accuracy_1m_percent", "within 1 m %")}


def _evaluations(workdir: str) -> dict[tuple[str, bool], dict]:
  """A workdir's `evaluate_nets` results by `(condition, mirror averaged)`."""
  folder = pathlib.Path(workdir)
  files = sorted(folder.glob("results_*.json"))
  if not files:
    raise ReportError(f"{folder}: no results_*.json (run python -m experiments.evaluate_nets "
                      f"--workdir {folder} first)")
  out = {}
  for path in files:
    r = _load_json(str(path))
    if not isinstance(r, dict) or r.get("task") not in SEED_METRICS:
      raise ReportError(f"{path}: no 'task' of {sorted(SEED_METRICS)} (is it evaluate_nets' "
                        "results?)")
    key = SEED_METRICS[r["task"]][0]
    if key not in r:
      raise ReportError(f"{path}: has no field {key!r}")
    out[(str(r.get("query_conditions") or r.get("eval_run", "-")),
         bool(r.get("mirror_average", False)))] = r
  return out


def seeds(runs: Sequence[tuple[str, Sequence[str]]]) -> tuple[str, dict]:
  """One row per `(label, workdirs)` and mirror averaging: the mean ± sample std over the
  workdirs of each evaluation they all have; returns the Markdown table and the per-seed values.

  >>> import tempfile
  >>> folders = []
  >>> for seed, t in enumerate((20.0, 22.0, 27.0)):
  ...   folders.append(tempfile.mkdtemp())
  ...   r = {"task": "vo", "t_err_percent": t, "query_conditions": "clean", "seed": seed}
  ...   _ = (pathlib.Path(folders[-1]) / "results_clean.json").write_text(json.dumps(r))
  >>> table, values = seeds([("VONet", folders)])
  >>> print(table.splitlines()[2])
  | VONet | 3 | 23.0 ± 3.6 (20.0, 22.0, 27.0) |
  >>> values["VONet"]["clean"]["per_seed"]
  [20.0, 22.0, 27.0]
  """
  columns, cells, values = [], [], {}
  for label, workdirs in runs:
    if not workdirs:
      raise ReportError(f"--runs {label}: no workdirs")
    evals = [_evaluations(w) for w in workdirs]
    shared = [k for k in evals[0] if all(k in e for e in evals[1:])]
    if not shared:
      raise ReportError(f"--runs {label}: no evaluation that every workdir has "
                        f"({', '.join(workdirs)})")
    for mirrored in (False, True):
      keys = [k for k in shared if k[1] == mirrored]
      if not keys:
        continue
      name = f"{label}, mirror-averaged" if mirrored else label
      row = {}
      for cond, _ in keys:
        if cond not in columns:
          columns.append(cond)
        rs = [e[(cond, mirrored)] for e in evals]
        metric = SEED_METRICS[rs[0]["task"]][0]
        vals = [float(r[metric]) for r in rs]
        mean = sum(vals) / len(vals)
        std = (math.sqrt(sum((v - mean) ** 2 for v in vals) / (len(vals) - 1))
               if len(vals) > 1 else float("nan"))
        row[cond] = {"metric": metric, "mean": mean, "std": std, "per_seed": vals,
                     "seeds": [r.get("seed") for r in rs], "workdirs": list(workdirs),
                     "train_time_s": [r.get("train_time_s") for r in rs]}
      values[name] = row
      cells.append((name, len(workdirs), row))
  # The query conditions in their named order (clean, monsters, light, both), others after.
  from jtopo.sim.conditions import CONDITIONS  # pylint: disable=import-outside-toplevel
  order = list(CONDITIONS)
  columns.sort(key=lambda c: order.index(c) if c in order else len(order))
  lines = []
  for name, n, row in cells:
    line = [name, str(n)]
    for cond in columns:
      v = row.get(cond)
      line.append("-" if v is None else
                  f"{_num(v['mean'], '.1f')} ± {_num(v['std'], '.1f')} "
                  f"({', '.join(_num(x, '.1f') for x in v['per_seed'])})")
    lines.append(line)
  return _markdown(["network", "seeds", *columns], lines), values


def update_block(text: str, name: str, table: str, source: str = "the file") -> str:
  """`text` with the lines between `<!-- report:name -->` and `<!-- /report:name -->` replaced.

  >>> doc = "intro\\n<!-- report:t -->\\nold\\n<!-- /report:t -->\\nafter\\n"
  >>> print(update_block(doc, "t", "| new |"), end="")
  intro
  <!-- report:t -->
  | new |
  <!-- /report:t -->
  after
  """
  begin, end = f"<!-- report:{name} -->", f"<!-- /report:{name} -->"
  pattern = re.compile(rf"^{re.escape(begin)}\n.*?^{re.escape(end)}$", re.M | re.S)
  found = pattern.findall(text)
  if len(found) != 1:
    raise ReportError(f"{source}: expected one block {begin} ... {end}, found {len(found)}")
  return pattern.sub(lambda _: f"{begin}\n{table}\n{end}", text)


def _load_json(path: str):
  try:
    return json.loads(pathlib.Path(path).read_text())
  except OSError as e:
    raise ReportError(f"{path}: cannot read ({e.strerror})") from None
  except (json.JSONDecodeError, UnicodeDecodeError) as e:
    raise ReportError(f"{path}: not JSON ({e})") from None


def _routes_rows(paths: Sequence[str]) -> list[tuple[str, int, dict]]:
  """The `(source, index, row)` triples of `fusion_routes` JSON files, one after the other."""
  rows = []
  for path in paths:
    results = _load_json(path)
    if not isinstance(results, dict) or not isinstance(results.get("rows"), list):
      raise ReportError(f"{path}: no 'rows' (is it the JSON of benchmarks.fusion_routes?)")
    rows += [(path, i, r) for i, r in enumerate(results["rows"])]
  return rows


def _labelled(specs: Sequence[str], flag: str, form: str) -> list[tuple[str, list[str]]]:
  """`LABEL=A,B,...` arguments of `flag` as `(label, [A, B, ...])`."""
  out = []
  for spec in specs:
    label, sep, items = spec.partition("=")
    names = [item for item in items.split(",") if item.strip()]
    if not sep or not label or not names:
      raise ReportError(f"{flag}: expected {form}, got {spec!r}")
    out.append((label, names))
  return out


def main(argv=None) -> int:
  p = argparse.ArgumentParser(prog="python -m experiments.report",
                              description=__doc__.split("\n\n")[1].strip(),
                              formatter_class=argparse.RawDescriptionHelpFormatter)
  sub = p.add_subparsers(dest="table", required=True)
  t5 = sub.add_parser("table5", help="Table 5 of a topometric run's results.json")
  t5.add_argument("json", help="results.json of python -m experiments.topometric")
  fr = sub.add_parser("fusion-routes", help="the fusion_routes benchmark's JSON")
  fr.add_argument("json", nargs="+",
                  help="the JSON of python -m experiments.benchmarks.fusion_routes (one or more)")
  fr.add_argument("--places", nargs="+", default=[], help="only these recognisers' rows")
  fr.add_argument("--maps", nargs="+", default=[], metavar="WAD:MAP", help="only these maps")
  fs = sub.add_parser("fusion-summary", help="geometric means over fusion_routes JSON files")
  fs.add_argument("--rows", action="append", required=True, metavar="LABEL=A.json,B.json",
                  help="one table row: its label and the benchmark JSON files it sums up")
  fs.add_argument("--places", nargs="+", default=[], help="only these recognisers' rows")
  sd = sub.add_parser("seeds", help="mean ± std over the seeds of evaluate_nets' results")
  sd.add_argument("--runs", action="append", required=True, metavar="LABEL=W0,W1,W2",
                  help="one recipe: its label and the workdirs of its seeds")
  sd.add_argument("--json", dest="out_json", metavar="FILE",
                  help="also write the means, stds and per-seed values here")
  for sp in (t5, fr, fs, sd):
    sp.add_argument("--update", metavar="FILE", help="replace the table's block in FILE")
    sp.add_argument("--block", help="the block's name (default: the sub-command's, _ for -)")
  args = p.parse_args(argv)
  try:
    if args.table == "table5":
      table, block = table5(_load_json(args.json), args.json), args.block or "table5"
    elif args.table == "fusion-summary":
      runs = [(label, _routes_rows(files))
              for label, files in _labelled(args.rows, "--rows", "LABEL=A.json,B.json")]
      table, block = fusion_summary(runs, args.places), args.block or "fusion_summary"
    elif args.table == "seeds":
      runs = [(label, [d for d in dirs if d])
              for label, dirs in _labelled(args.runs, "--runs", "LABEL=W0,W1,W2")]
      table, values = seeds(runs)
      block = args.block or "seeds"
      if args.out_json:
        atomic.write_text(pathlib.Path(args.out_json),
                          json.dumps(values, indent=2, sort_keys=True) + "\n")
    else:
      table = fusion_routes_rows(_routes_rows(args.json), args.places, args.maps)
      block = args.block or "fusion_routes"
    if args.update:
      path = pathlib.Path(args.update)
      try:
        # Read and written with the file's own line endings (a CRLF file stays CRLF).
        text = path.read_bytes().decode("utf-8")
      except OSError as e:
        raise ReportError(f"{path}: cannot read ({e.strerror})") from None
      except UnicodeDecodeError as e:
        raise ReportError(f"{path}: not UTF-8 text ({e.reason} at byte {e.start})") from None
      crlf = "\r\n" in text
      updated = update_block(text.replace("\r\n", "\n"), block, table, str(path))
      atomic.write_text(path, updated.replace("\n", "\r\n") if crlf else updated)
  except ReportError as e:
    print(f"error: {e}", file=sys.stderr)
    return 2
  print(table)
  if args.update:
    print(f"updated the block {block!r} of {args.update}")
  return 0


if __name__ == "__main__":
  sys.exit(main())
