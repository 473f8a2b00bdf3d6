"""Fuzzing the readers of user files and the `--config.x=` override parser.

Random bytes, random numbers and random field counts go into each reader; what comes out is a
value or a `JtopoError` (a `ConfigError` for the overrides), never another exception. The
examples are few per reader (`hypothesis.settings` below) so that the file runs in seconds.
"""

from __future__ import annotations

import os
import tempfile

import hypothesis
import hypothesis.strategies as st
import ml_collections
import pytest

from jtopo import configs, poses, topometric
from jtopo.data import convert
from jtopo.data.convert import tum as tum_convert
from jtopo.data import route as route_lib
from jtopo.errors import ConfigError, JtopoError
from jtopo.train import checks

SETTINGS = hypothesis.settings(max_examples=120, deadline=None, derandomize=True,
                               suppress_health_check=list(hypothesis.HealthCheck))

# Tokens a hostile or careless user writes where a number belongs.
NUMBERS = st.one_of(
    st.sampled_from(["0", "-1", "1", "nan", "NaN", "inf", "-inf", "1e300", "-1e300", "1e-300",
                     "1e200", "", " ", "abc", "0x10", "1_000", "9.007199254740993e15",
                     "100000000000000000000", "9223372036854775807", "-0", "1e", ".", "+",
                     "１", "\u00e9", "1,5", "true", "None", "[]", "{}", "'1'"]),
    st.floats(allow_nan=True, allow_infinity=True).map(repr),
    st.integers(min_value=-2**70, max_value=2**70).map(str))


def _row(n_fields, sep):
  return st.lists(NUMBERS, min_size=0, max_size=n_fields + 3).map(sep.join)


def _text(header: str | None, n_fields: int, sep: str):
  """Files: a header (sometimes), then rows of random field counts and tokens."""
  rows = st.lists(st.one_of(_row(n_fields, sep), st.sampled_from(["", "#", "# c", "\ufeff"])),
                  min_size=0, max_size=6)
  head = st.sampled_from([header, header, "", "x"]) if header is not None else st.just(None)
  return st.tuples(head, rows).map(
      lambda hr: "\n".join(([hr[0]] if hr[0] is not None else []) + hr[1]))


def _file_content(header, n_fields, sep):
  """Text as above, or random bytes (not UTF-8, NULs, a lone CR)."""
  return st.one_of(_text(header, n_fields, sep).map(lambda t: t.encode("utf-8")),
                   _text(header, n_fields, sep).map(lambda t: t.encode("latin-1", "replace")),
                   st.binary(max_size=200))


def _only_jtopo_errors(read, content: bytes, name: str = "f.txt"):
  with tempfile.TemporaryDirectory(prefix="jtopo_fuzz_") as d:
    path = os.path.join(d, name)
    with open(path, "wb") as f:
      f.write(content)
    try:
      read(path)
    except JtopoError as e:
      message = str(e)
      assert "\n" not in message.strip(), message
      assert message.startswith(path) or path in message, message  # it names the file


READERS = {
    # name: (reader, header, fields a row, separator)
    "route_csv": (poses.read_route_csv, ",".join(poses.ROUTE_CSV_HEADER), 5, ","),
    "kitti": (poses.read_kitti, None, 12, " "),
    "kitti_13": (poses.read_kitti, None, 13, " "),
    "tum": (poses.read_tum, "# timestamp tx ty tz qx qy qz qw", 8, " "),
    "guess_format": (lambda p: poses.read_trajectory(p), None, 12, " "),
    "nodes": (topometric.read_nodes_csv, "node,x_m,y_m,yaw_rad", 4, ","),
    "detections": (topometric.read_detections_csv, "frame,node,probability", 3, ","),
    "metric_detections": (topometric.read_detections_csv,
                          "frame,node,probability,x_m,y_m,yaw_rad", 6, ","),
    "kitti_times": (poses.read_timestamps, None, 1, " "),
    "kitti_calib": (convert.read_kitti_calib, "P0:", 12, " "),
    "tum_list": (tum_convert._read_tum_list, "# timestamp filename", 2, " "),
    "floc_nodes": (convert.read_floc_nodes, ",".join(convert.FLOC_HEADER), 9, ","),
    "cambridge": (convert.read_cambridge_split, "Visual Landmark Dataset V1\nImageFile\n", 8,
                  " "),
}


@pytest.mark.parametrize("name", sorted(READERS))
def test_a_reader_raises_only_jtopo_errors(name):
  read, header, n_fields, sep = READERS[name]

  @SETTINGS
  @hypothesis.given(content=_file_content(header, n_fields, sep))
  def run(content):
    _only_jtopo_errors(read, content)

  run()


def test_route_json_raises_only_route_errors():
  """`route.json` with any field of any JSON type, or any bytes."""
  values = st.one_of(st.none(), st.booleans(), st.integers(-2**70, 2**70),
                     st.floats(allow_nan=True), st.text(max_size=5),
                     st.lists(st.text(max_size=5), max_size=2),
                     st.dictionaries(st.sampled_from(["fx", "fy", "cx", "cy", "width"]),
                                     st.one_of(st.floats(), st.text(max_size=3)), max_size=5))
  keys = st.sampled_from(["name", "traversals", "complete", "format_version", "source",
                          "metres_per_unit", "intrinsics"])
  import json

  base = {"name": "r", "traversals": ["map_run"], "complete": True, "format_version": 1}

  @SETTINGS
  @hypothesis.given(fields=st.dictionaries(keys, values, max_size=4),
                    raw=st.one_of(st.none(), st.binary(max_size=60)))
  def run(fields, raw):
    with tempfile.TemporaryDirectory(prefix="jtopo_fuzz_") as d:
      with open(os.path.join(d, "route.json"), "wb") as f:
        f.write(raw if raw is not None else json.dumps({**base, **fields}).encode())
      try:
        route_lib.read_route_json(d)
      except JtopoError as e:
        assert "route.json" in str(e)

  run()


def _smoke_config(name: str) -> ml_collections.ConfigDict:
  return configs.load_config_file(f"experiments/configs/{name}.py:smoke")


def _leaf_keys(c: ml_collections.ConfigDict, prefix: str = "") -> list[str]:
  out = []
  for k in sorted(c.keys()):
    if isinstance(c[k], ml_collections.ConfigDict):
      out += _leaf_keys(c[k], f"{prefix}{k}.")
    else:
      out.append(f"{prefix}{k}")
  return out


OVERRIDE_VALUES = st.one_of(NUMBERS, st.sampled_from([
    "(1,2)", "(0,0)", "(-1,5)", "(1e300,1)", "1,", ",", "()", "(nan,nan)", "a,b", "[1]",
    "True", "False", "map_run,nope", "query_run", "map_run", "{'a': 1}", "1 2", "=", "x=y"]),
    st.text(max_size=8))


@pytest.mark.parametrize("name", ["vonet", "locnet", "deepvo"])
def test_config_overrides_raise_only_config_errors(name):
  """`field=value` for random fields and values, then the training checks: a checked config or
  a `ConfigError` naming the field, nothing else."""
  spec = {"deepvo": ("baselines", "deepvo,smoke")}.get(name, (name, "smoke"))
  base = configs.load_config_file(f"experiments/configs/{spec[0]}.py:{spec[1]}")
  keys = _leaf_keys(base) + ["nonexistent", "model_kwargs.nope", "", "."]

  @hypothesis.settings(SETTINGS, max_examples=200)
  @hypothesis.given(items=st.lists(st.tuples(st.sampled_from(keys), OVERRIDE_VALUES),
                                   min_size=1, max_size=2))
  def run(items):
    config = configs.load_config_file(f"experiments/configs/{spec[0]}.py:{spec[1]}")
    overrides = [f"{k}={v}" for k, v in items]
    try:
      configs.apply_overrides(config, overrides)
      checks.check_config(config)
    except ConfigError as e:
      assert "\n" not in str(e), str(e)

  run()
