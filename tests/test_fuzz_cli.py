"""Every command-line tool with each flag at 0, -1, NaN, 1e300 and an empty string.

List-valued flags also get one bad element, range flags (`a:b`) an empty, a reversed and a
zero-step range, enumerated flags a misspelled name, and the JSON and CSV files a tool reads a
malformed field. Each try must end in a valid result (status 0) or in status 2 with one line
that names the flag as typed (or, for a config override, `[field]`) or the file; never a
traceback, never another status, and the input files are left as they were.

The argparse tools run in-process (`main(argv)`), each flag found in the tool's own parser so
that a new flag is tried too. The training entry points run in-process through
`jtopo.launch.execute`, with each config field overridden; a config they accept stops where
training would start (`jtopo.train.loop._train_and_evaluate` is replaced by a stub), since the
checks of a config all come before it. The absl tools that define their own flags
(`experiments.sweep`, `experiments.evaluate_nets`) run in one subprocess each, every try in it.
"""

from __future__ import annotations

import argparse
import contextlib
import hashlib
import io
import json
import math
import os
import pathlib
import subprocess
import sys
import traceback

import ml_collections
import numpy as np
import pytest

from experiments import (classical, convert, export_trajectory, fuse, make_routes, report,
                         trajectory_error)
from jtopo import configs, launch, poses
from tests.conftest import REPO
from tests.synthetic_routes import make_route
from tests.test_bad_input_messages import _kitti_sequence
from tests.test_convert import _make_cambridge, _make_floc, _make_tum
from tests.test_fuse_cli import _write_inputs

BAD = ("0", "-1", "nan", "1e300", "")
LIST_BAD = ("{good},nan", "{good},-1", "{good},", ",{good}", "{good},1e300")
RANGE_BAD = ("5:5", "5:2", "0:4:0", "a:b", ":", "1:2:3:4")


def _misspelled(choice: str) -> str:
  return choice[:-1] + ("x" if choice[-1] != "x" else "y")


def _parser_of(main, argv) -> argparse.ArgumentParser:
  """The parser `main(argv)` builds (caught at its `parse_args`)."""
  class Got(Exception):
    pass

  orig = argparse.ArgumentParser.parse_args

  def grab(self, *args, **kwargs):
    raise Got(self)

  argparse.ArgumentParser.parse_args = grab
  try:
    main(argv)
  except Got as g:
    return g.args[0]
  finally:
    argparse.ArgumentParser.parse_args = orig
  raise AssertionError("main did not parse its arguments")


def _options(parser: argparse.ArgumentParser, sub: str | None = None):
  """`(flag, action)` of every option that takes a value, of `sub`'s parser if given."""
  if sub is not None:
    subs = next(a for a in parser._actions if isinstance(a, argparse._SubParsersAction))
    parser = subs.choices[sub]
  for a in parser._actions:
    if a.option_strings and a.nargs != 0 and not isinstance(a, argparse._HelpAction):
      yield max(a.option_strings, key=len), a


def _digest(folder: pathlib.Path) -> dict:
  return {os.fspath(p.relative_to(folder)): hashlib.sha256(p.read_bytes()).hexdigest()
          for p in sorted(folder.rglob("*")) if p.is_file()}


def _call(main, argv) -> tuple[int, str, str]:
  out, err = io.StringIO(), io.StringIO()
  with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
    try:
      rc = main(argv)
    except SystemExit as e:
      rc = e.code if isinstance(e.code, int) else (0 if e.code is None else 1)
    except Exception:  # noqa: BLE001 - any exception is the defect being looked for
      return -1, out.getvalue(), traceback.format_exc(limit=-4)
  return rc, out.getvalue(), err.getvalue()


def _error_lines(err: str) -> list[str]:
  """stderr less argparse's usage lines (`usage: ...` and its indented continuation)."""
  lines, usage = [], False
  for line in err.splitlines():
    if line.startswith("usage:"):
      usage = True
      continue
    if usage and line.startswith(" "):
      continue
    usage = False
    if line.strip() and not line.startswith(("note:", "warning:", "WARNING:")):
      lines.append(line)
  return lines


def _judge(rc, err, names) -> str | None:
  """Why a try's outcome breaks the rule, or None."""
  if rc == 0:
    return None
  if rc != 2:
    return f"status {rc}: {err.strip()[-600:]}"
  lines = _error_lines(err)
  if len(lines) != 1:
    return f"{len(lines)} lines on stderr: {err.strip()[-600:]}"
  if "error:" not in lines[0]:
    return f"not an error line: {lines[0]}"
  if not any(n and n in lines[0] for n in names):
    return f"names neither {names[0]} nor a file: {lines[0]}"
  return None


def _names(argv, flag: str, extra=()) -> list[str]:
  """What an error line of a try may name: the flag, a path in `argv` (as typed, absolute, or
  inside `A=B,C` values), or one of `extra`."""
  value = argv[argv.index(flag) + 1] if flag in argv[:-1] else ""
  typed = [f"error: {v}{end}" for v in (value, os.path.abspath(value))
           for end in (":", "/", " [")] if value else []
  parts = [part for a in argv for part in a.replace("=", ",").split(",")]
  return [flag, *typed, *[os.fspath(p) for p in extra], *[a for a in parts if os.sep in a]]


class Tries:
  """Runs tries and collects the broken ones, to report them all at once."""

  def __init__(self, inputs: pathlib.Path):
    self.inputs = inputs
    self.broken: list[str] = []
    self.count = 0

  def run(self, main, argv, flag: str, paths=()):
    before = _digest(self.inputs)
    rc, _, err = _call(main, list(argv))
    self.count += 1
    names = _names(argv, flag, paths)
    why = _judge(rc, err, names)
    after = _digest(self.inputs)
    if after != before:
      changed = sorted(k for k in set(before) | set(after) if before.get(k) != after.get(k))
      why = (why + "; " if why else "") + f"changed the inputs {changed}"
    if why:
      self.broken.append(f"{' '.join(argv)}\n    -> {why}")

  def check(self):
    assert not self.broken, f"{len(self.broken)} of {self.count} tries broke the rule:\n" + \
        "\n".join(self.broken)


def _replace(argv: list[str], flag: str, value: str | None) -> list[str]:
  """`argv` with `flag`'s value set to `value` (added if absent; removed if None)."""
  out, i = [], 0
  while i < len(argv):
    if argv[i] == flag:
      i += 2
      continue
    out.append(argv[i])
    i += 1
  return out if value is None else out + [flag, value]


def _values(flag: str, action, base: list[str], kinds: dict) -> list[str]:
  kind = kinds.get(flag)
  good = base[base.index(flag) + 1] if flag in base else None
  values = list(BAD)
  if action.choices:
    values.append(_misspelled(sorted(action.choices)[0]))
  if kind == "list" and good is not None:
    values += [v.format(good=good) for v in LIST_BAD]
  if kind == "range":
    values += list(RANGE_BAD)
  return values


def _fuzz_flags(tries: Tries, main, base: list[str], options, *, kinds=None, skip=(),
                without=None, fresh=None):
  """Each option of `options` at each bad value, the rest of `base` as it is.

  `without[flag]` lists the flags dropped from `base` for that flag (mutually exclusive ones);
  `fresh()` gives a new output path for `--out` before each try.
  """
  kinds, without = kinds or {}, without or {}
  for flag, action in options:
    if flag in skip:
      continue
    for value in _values(flag, action, base, kinds):
      argv = list(base)
      for other in without.get(flag, ()):
        argv = _replace(argv, other, None)
      if fresh is not None and "--out" in argv and flag != "--out":
        argv = _replace(argv, "--out", fresh())
      many = action.nargs in ("+", "*") and flag in argv
      tries.run(main, _replace_nargs(argv, flag, value) if many else
                _replace(argv, flag, value), flag)


def _replace_nargs(argv, flag, value):
  """`argv` with the values of an `nargs="+"` flag replaced by the one `value`."""
  i = argv.index(flag)
  j = i + 1
  while j < len(argv) and not argv[j].startswith("--"):
    j += 1
  return argv[:i] + argv[j:] + [flag, value]


@pytest.fixture
def workspace(tmp_path, monkeypatch):
  """`inputs/` (checked unchanged after every try) and `out/`; the working directory is
  `out/`, so relative outputs such as `--out 0` land there."""
  (tmp_path / "inputs").mkdir()
  (tmp_path / "out").mkdir()
  monkeypatch.chdir(tmp_path / "out")
  return tmp_path / "inputs", tmp_path / "out"


def _counter(out: pathlib.Path, stem: str):
  n = iter(range(10**6))
  return lambda: os.fspath(out / f"{stem}{next(n)}")


def test_fuse_every_flag(workspace):
  inputs, out = workspace
  _write_inputs(inputs)
  (inputs / "metric.csv").write_text("frame,node,probability,x_m,y_m,yaw_rad\n"
                                     "110,110,0.9,0.1,0.0,0.05\n120,120,0.8,,,\n")
  base = ["--odometry", str(inputs / "vo.csv"), "--nodes", str(inputs / "nodes.csv"),
          "--detections", str(inputs / "det.csv"), "--out", str(out / "fused.csv"),
          "--window", "16", "--stride", "4"]
  tries = Tries(inputs)
  _fuzz_flags(tries, fuse.main, base, _options(fuse.build_parser()))
  # Malformed fields of each input file, one at a time.
  for name, line, col, in (("vo.csv", 3, 2), ("vo.csv", 4, 4), ("nodes.csv", 2, 1),
                           ("nodes.csv", 3, 3), ("det.csv", 3, 0), ("det.csv", 3, 2),
                           ("metric.csv", 1, 5), ("metric.csv", 2, 3)):
    src = inputs / name
    for value in BAD + ("abc", "1e20"):
      rows = src.read_text().splitlines()
      fields = rows[line].split(",")
      fields[col] = value
      rows[line] = ",".join(fields)
      bad = out / f"bad_{name}"
      bad.write_text("\n".join(rows) + "\n")
      flag = {"vo.csv": "--odometry", "nodes.csv": "--nodes"}.get(name, "--detections")
      tries.run(fuse.main, _replace(base, flag, str(bad)), flag, paths=[bad])
  tries.check()


def test_export_trajectory_and_trajectory_error_every_flag(workspace):
  inputs, out = workspace
  _write_inputs(inputs)
  poses.write_trajectory(inputs / "gt.tum", poses.read_route_csv(inputs / "vo.csv"), "tum")
  tries = Tries(inputs)
  base = ["--traj", str(inputs / "vo.csv"), "--format", "tum", "--out", str(out / "x.tum")]
  _fuzz_flags(tries, export_trajectory.main, base,
              _options(_parser_of(export_trajectory.main, base)))
  base = ["--gt", str(inputs / "vo.csv"), "--est", str(inputs / "vo.csv"), "--json",
          str(out / "r.json"), "--lengths", "5,10", "--within", "1"]
  _fuzz_flags(tries, trajectory_error.main, base,
              _options(_parser_of(trajectory_error.main, base)),
              kinds={"--lengths": "list", "--within": "list"})
  tries.check()


def test_convert_every_dataset_and_flag(workspace):
  inputs, out = workspace
  _kitti_sequence(inputs / "kitti")
  (inputs / "kitti" / "times.txt").write_text("0.0\n0.1\n0.2\n0.3\n")
  _make_tum(inputs / "tum")
  _make_cambridge(inputs / "cambridge", np.eye(3))
  _make_floc(inputs / "floc")
  tries = Tries(inputs)
  fresh = _counter(out, "route")
  bases = {
      "kitti": ["kitti", "--root", str(inputs / "kitti"), "--sequence", "00", "--frames",
                "0:4", "--query-sequence", "00", "--query-frames", "1:4", "--size", "32x24"],
      "tum": ["tum", "--sequence", str(inputs / "tum"), "--max-diff-s", "0.02"],
      "cambridge": ["cambridge", "--scene", str(inputs / "cambridge")],
      "floc": ["floc", "--root", str(inputs / "floc"), "--runs", "map_run", "query_run"],
  }
  parser = convert.build_parser()
  unchanged = inputs.parent / "unchanged"
  unchanged.mkdir()
  for dataset, base in bases.items():
    base = base + ["--out", fresh()]
    _fuzz_flags(tries, convert.main, base, _options(parser, dataset), fresh=fresh,
                kinds={"--frames": "range", "--query-frames": "range", "--runs": "list"})
  # Malformed fields of each dataset's pose file.
  for dataset, rel, line, sep, col in (("kitti", "kitti/poses.txt", 1, " ", 3),
                                       ("kitti", "kitti/times.txt", 2, " ", 0),
                                       ("kitti", "kitti/calib.txt", 0, " ", 2),
                                       ("tum", "tum/groundtruth.txt", 5, " ", 4),
                                       ("tum", "tum/rgb.txt", 4, " ", 0),
                                       ("cambridge", "cambridge/dataset_train.txt", 4, " ", 2),
                                       ("floc", "floc/map_run/nodes.csv", 2, ",", 3)):
    src = inputs / rel
    keep = src.read_bytes()
    for value in BAD + ("abc",):
      rows = keep.decode().splitlines()
      fields = rows[line].split(sep)
      fields[col] = value
      rows[line] = sep.join(fields)
      src.write_text("\n".join(rows) + "\n")
      tries.inputs = unchanged  # the input is edited on purpose here
      tries.run(convert.main, bases[dataset] + ["--out", fresh()], rel, paths=[src])
      tries.inputs = inputs
    src.write_bytes(keep)
  tries.check()


def test_make_routes_every_flag(workspace):
  inputs, out = workspace
  tries = Tries(inputs)
  fresh = _counter(out, "route")
  base = ["--wad", "freedoom1", "--map", "E1M6", "--frames", "2", "--size", "64x48",
          "--no-progress", "--out", fresh()]
  parser = make_routes.build_parser()
  _fuzz_flags(tries, make_routes.main, base, _options(parser), fresh=fresh,
              without={"--length-m": ["--frames"]})
  tries.check()


def test_classical_and_report_every_flag_and_json_field(workspace):
  inputs, out = workspace
  route = make_route(inputs / "route", n_map=8, n_query=6)
  tries = Tries(inputs)
  base = ["--route", str(route), "--no-vo", "--json", str(out / "rows.json")]
  _fuzz_flags(tries, classical.main, base, _options(_parser_of(classical.main, base)))
  meta = json.loads((route / "route.json").read_text())
  for key in ("name", "traversals", "complete", "intrinsics", "metres_per_unit",
              "format_version", "source"):
    for value in (0, -1, math.nan, 1e300, "", None, [], {}):
      bad = inputs.parent / "bad_route"
      if bad.exists():
        import shutil
        shutil.rmtree(bad)
      import shutil
      shutil.copytree(route, bad)
      (bad / "route.json").write_text(json.dumps({**meta, key: value}))
      tries.run(classical.main, _replace(base, "--route", str(bad)), "--route",
                paths=[bad / "route.json"])
  # report: each field of a Table 5 row and of a fusion_routes row malformed.
  row5 = {"method": "VONet + LocNet", "num_frames": 10, "improvement_t": 2.0,
          "accepted_matches": 5,
          **{part: {"t_err_percent": 10.0, "r_err_deg_per_m": 1.0, "within_1m_percent": 5.0,
                    "within_2m_percent": 9.0, "ate_m": 3.0}
             for part in ("metric", "topometric", "paper_mode")}}
  for key in list(row5) + ["metric.t_err_percent"]:
    for value in (0, -1, math.nan, 1e300, "", None, [], {}, "x|y"):
      row = json.loads(json.dumps(row5))
      if "." in key:
        part, field = key.split(".")
        row[part][field] = value
      else:
        row[key] = value
      path = out / "results.json"
      path.write_text(json.dumps({"table5": [row]}))
      tries.run(report.main, ["table5", str(path)], "table5", paths=[path])
  for text in ("", "{", "[]", '{"table5": 3}', '{"table5": [3]}', "\xe9"):
    path = out / "results.json"
    path.write_text(text, encoding="latin-1")
    tries.run(report.main, ["table5", str(path)], "table5", paths=[path])
    tries.run(report.main, ["fusion-routes", str(path)], "fusion-routes", paths=[path])
    tries.run(report.main, ["fusion-summary", "--rows", f"a={path}"], "--rows", paths=[path])
  for flag_args in (["seeds", "--runs"], ["fusion-summary", "--rows"]):
    for value in BAD + ("a=", "=b", "a=,", f"a={out}"):
      tries.run(report.main, flag_args + [value], flag_args[1])
  tries.check()


def _leaves(c: ml_collections.ConfigDict, prefix: str = "") -> list[str]:
  out = []
  for k in sorted(c.keys()):
    if isinstance(c[k], ml_collections.ConfigDict):
      out += _leaves(c[k], f"{prefix}{k}.")
    else:
      out.append(f"{prefix}{k}")
  return out


@pytest.mark.parametrize("spec", ["experiments/configs/vonet.py:smoke",
                                  "experiments/configs/locnet.py:smoke",
                                  "experiments/configs/baselines.py:deepvo,smoke",
                                  "experiments/configs/topometric.py:smoke"])
def test_training_entry_points_every_config_field(workspace, monkeypatch, spec):
  """`--config.<field>=<bad>` for every field of the config, through `launch.execute`."""
  inputs, out = workspace
  from jtopo import localization
  from jtopo.train import loop

  monkeypatch.setattr(loop, "_train_and_evaluate", lambda *a, **k: {})
  topometric = "topometric" in spec
  main = None
  if topometric:  # its entry point checks its config first, then trains each network and fuses
    def main(config, workdir):
      localization.check_config(config)
  tries = Tries(inputs)
  fields = _leaves(configs.load_config_file(spec))
  if topometric:
    # Its networks' configs are those of the other specs, fuzzed there: here a field of each.
    nets = ("vonet.", "locnet.", "baseline_configs.")
    fields = [f for f in fields if not f.startswith(nets)] + [
        "vonet.beta", "locnet.label_sigma_m", "baseline_configs.deepvo.learning_rate",
        "baseline_configs.vonet_rgbd.model_kwargs.growth_rate"]
  counter = iter(range(10**6))
  for field in fields:
    for value in BAD + ("(1,nan)", "map_run,nope", "abc"):
      wd = os.fspath(out / f"w{next(counter)}")
      tries.run(lambda argv: launch.execute(spec, argv, wd, main), [f"{field}={value}"],
                f"[{field}]", paths=[field, field.rsplit(".", 1)[-1]])
  tries.check()


_DRIVER = r"""
import io, contextlib, json, sys, traceback
from absl import flags
mod = __import__(sys.argv[1], fromlist=["main"])
if sys.argv[1] == "experiments.sweep":
    from jtopo.train import loop
    loop._train_and_evaluate = lambda *a, **k: {}
results = []
for argv in json.loads(sys.stdin.read()):
    err = io.StringIO()
    flags.FLAGS.unparse_flags()
    getattr(mod, "_OVERRIDES", []).clear()
    with contextlib.redirect_stderr(err), contextlib.redirect_stdout(io.StringIO()):
        try:
            rest = (mod._parse if hasattr(mod, "_parse") else flags.FLAGS)([sys.argv[1]] + argv)
            mod.main(rest)
            rc = 0
        except SystemExit as e:
            rc = e.code if isinstance(e.code, int) else 0
        except flags.Error as e:
            print(f"{sys.argv[1]}: error: {e}", file=sys.stderr)
            rc = 2
        except Exception:
            traceback.print_exc(limit=-4)
            rc = -1
    results.append([rc, err.getvalue()])
print(json.dumps(results))
"""


def _batch(module: str, argvs: list[list[str]], cwd) -> list[tuple[int, str]]:
  env = dict(os.environ, JAX_PLATFORMS="cpu", PYTHONPATH=os.fspath(REPO))
  p = subprocess.run([sys.executable, "-c", _DRIVER, module], input=json.dumps(argvs),
                     capture_output=True, text=True, cwd=cwd, env=env, timeout=600)
  assert p.returncode == 0, p.stderr[-3000:]
  return json.loads(p.stdout.strip().splitlines()[-1])


def test_sweep_and_evaluate_nets_every_flag(workspace):
  inputs, out = workspace
  (inputs / "not_a_workdir").mkdir()
  spec = "experiments/configs/vonet.py:smoke"
  tries: list[tuple[list[str], str]] = []
  for value in BAD + ("beta=1,nan", "beta=1,-1", "betta=1", "beta=", "=1", "beta=1,1e300"):
    tries.append((["--config", spec, "--sweep", value, "--workdir", os.fspath(out / "sw")],
                  "--sweep"))
  for value in BAD:
    tries.append((["--config", spec, "--sweep", "beta=1", "--workdir", value], "--workdir"))
    tries.append((["--config", value, "--sweep", "beta=1", "--workdir", "sw2"], "--config"))
  results = _batch("experiments.sweep", [a for a, _ in tries], out)
  wd = os.fspath(inputs / "not_a_workdir")
  etries = [(["--workdir", wd, "--conditions", v], "--conditions") for v in BAD + ("clen",)]
  etries += [(["--workdir", wd, "--run", v], "--run") for v in BAD]
  etries += [(["--workdir", wd, "--route", v], "--route") for v in BAD]
  etries += [(["--workdir", v], "--workdir") for v in BAD]
  eresults = _batch("experiments.evaluate_nets", [a for a, _ in etries], out)
  broken = []
  for (argv, flag), (rc, err) in zip(tries + etries, results + eresults):
    swept = [f"[{a.partition('=')[0]}]" for a in argv if "=" in a]
    # A misspelled condition is refused before the workdir is read.
    extra = [] if flag == "--conditions" else [wd, "config.json", *swept]
    why = _judge(rc, err, _names(argv, flag, extra))
    if why:
      broken.append(f"{' '.join(argv)}\n    -> {why}")
  assert not broken, f"{len(broken)} tries broke the rule:\n" + "\n".join(broken)
