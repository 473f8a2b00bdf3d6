"""Fuses any odometry with any place recogniser: the topometric fusion as a command.

    python -m experiments.fuse --odometry VO.csv --nodes NODES.csv --detections DET.csv \\
        --out FUSED.csv [--mode default|paper] [--delta D] [--window W] ...

* VO.csv: the odometry as absolute poses, route CSV `frame,timestamp_s,x_m,y_m,yaw_rad`.
* NODES.csv: the map, `node,x_m,y_m,yaw_rad` (integer node ids).
* DET.csv: `frame,node,probability`, zero or more rows a frame (frames as in VO.csv), or
  metric detections `frame,node,probability,x_m,y_m,yaw_rad`: the frame's pose in the node's
  frame where the node's key-frame verified the detection (empty fields where it did not), as
  `python -m experiments.classical --fuse-inputs` writes them (`places_hog_pnp.csv`). The
  default mode then matches the verified pose instead of the node's.
* FUSED.csv: route CSV with one row per odometry frame (same frames and timestamps).

The first odometry pose is the fixed start. Every field of `jtopo.topometric.FusionParams` is a
flag (`lambda_tr` is `--lambda-tr`), its default the tuned value of the default mode. Errors
are printed as one line and the command exits with status 2: `error: file:line: message` for
the inputs, `error: --flag: message` for a parameter, `error: FUSED.csv [--out]: message` for
an output path that is missing its folder, is a folder or is one of the inputs (checked before
the fusion runs).
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import re
import sys


from experiments import cli
from jtopo import geometry, poses, topometric
from jtopo.errors import ConfigError, FusionInputError, JtopoError

_DEFAULTS = topometric.FusionParams()
_SCALARS = {"int": int, "float": float, "str": str, "bool": bool}


def _flag(name: str) -> str:
  return "--" + name.replace("_", "-")


def _bool(text: str) -> bool:
  if text.lower() in ("1", "true", "yes"):
    return True
  if text.lower() in ("0", "false", "no"):
    return False
  raise argparse.ArgumentTypeError(f"expected true or false, got {text!r}")


def _param_fields():
  """The `FusionParams` fields that take one number or word: one flag each.

  The flag's type is the field's annotation where it names a scalar type, else the type of its
  default (`3` for a float field would otherwise make `--gate-m 2.5` an error).
  """
  for f in dataclasses.fields(topometric.FusionParams):
    default = getattr(_DEFAULTS, f.name)
    kind = _SCALARS.get(f.type if isinstance(f.type, str) else getattr(f.type, "__name__", ""),
                        type(default))
    if kind in (int, float, str, bool) and isinstance(default, (int, float, str)):
      yield f, kind, default


def build_parser() -> argparse.ArgumentParser:
  ap = argparse.ArgumentParser(prog="python -m experiments.fuse",
                               description=__doc__.split("\n\n")[0])
  ap.add_argument("--odometry", required=True, type=cli.path,
                  help="VO.csv, absolute poses (route CSV)")
  ap.add_argument("--nodes", required=True, type=cli.path, help="NODES.csv: node,x_m,y_m,yaw_rad")
  ap.add_argument("--detections", required=True, type=cli.path,
                  help="DET.csv: frame,node,probability")
  ap.add_argument("--out", required=True, type=cli.path, help="FUSED.csv to write (route CSV)")
  ap.add_argument("--mode", choices=topometric.solver.MODES, default="default")
  params = ap.add_argument_group("fusion parameters (jtopo.topometric.FusionParams)")
  for f, kind, default in _param_fields():
    text = f.metadata.get("help", "")
    params.add_argument(_flag(f.name), dest=f.name, type=_bool if kind is bool else kind,
                        default=default, choices=f.metadata.get("choices"),
                        help=f"{text} (default {default})".strip())
  return ap


def _flag_message(message: str) -> str:
  """`FusionParams.validate`'s message with the field it names spelled as the flag.

  `delta: must be in [0, 1], got nan` -> `--delta: must be in [0, 1], got nan`. The field is
  the one named first in the message (a message may name others, `stride ... divide window`).
  """
  found = []
  for f, _, _ in _param_fields():
    m = re.search(rf"(?<![\w-]){re.escape(f.name)}(?![\w-])", message)
    if m:
      found.append((m.start(), -len(f.name), f.name))
  if not found:
    return message
  start, _, name = min(found)
  if start == 0:
    message = message[len(name):].lstrip(" :")
  return f"{_flag(name)}: {message}"


def params_from_args(args) -> topometric.FusionParams:
  values = {f.name: getattr(args, f.name) for f, _, _ in _param_fields()}
  try:
    return topometric.FusionParams(**values).validate()
  except ValueError as e:
    raise FusionInputError(None, _flag_message(str(e))) from None


def params_from_settings(items=(), key: str = "--set") -> topometric.FusionParams:
  """`FusionParams` from `NAME=VALUE` strings (the benchmarks' `--set`), the defaults elsewhere.

  Raises:
    ConfigError naming `key` for an unknown field, a value of the wrong type, or one that
    `FusionParams.validate` refuses.
  """
  kinds = {f.name: kind for f, kind, _ in _param_fields()}
  values = {}
  for item in items:
    name, sep, text = item.partition("=")
    if not sep or name not in kinds:
      raise ConfigError(None, f"expected NAME=VALUE with NAME a FusionParams field, got "
                        f"{item!r}", key=key)
    kind = kinds[name]
    try:
      values[name] = _bool(text) if kind is bool else kind(text)
    except (ValueError, argparse.ArgumentTypeError):
      what = {int: "an integer", float: "a number", bool: "true or false"}.get(kind, "a word")
      raise ConfigError(None, f"{name}: expected {what}, got {text!r}", key=key) from None
  try:
    return topometric.FusionParams(**values).validate()
  except ValueError as e:
    raise ConfigError(None, str(e), key=key) from None


def check_output(out, inputs: dict) -> None:
  """Refuses an output path that cannot be written, or that is one of the `inputs`.

  Args:
    out: the file to write.
    inputs: flag -> path of each input file (`{"--odometry": "vo.csv", ...}`).

  Raises:
    FusionInputError naming `out` and `--out`, before any work is done.
  """
  real = os.path.realpath(out)
  for flag, path in inputs.items():
    same = real == os.path.realpath(path)
    if not same and os.path.exists(out) and os.path.exists(path):
      same = os.path.samefile(out, path)  # hard links
    if same:
      raise FusionInputError(out, f"is also the {flag} input; write the result to another file",
                             key="--out")
  if os.path.isdir(out):
    raise FusionInputError(out, "is a directory; give the path of the CSV file to write",
                           key="--out")
  folder = os.path.dirname(os.path.abspath(out))
  if not os.path.exists(folder):
    raise FusionInputError(out, f"the folder {folder} does not exist", key="--out")
  if not os.path.isdir(folder):
    raise FusionInputError(out, f"{folder} is a file, not a folder", key="--out")
  if not os.access(folder, os.W_OK | os.X_OK):
    raise FusionInputError(out, f"cannot write into the folder {folder}", key="--out")


def fuse_files(odometry, nodes, detections, out, mode: str = "default",
               params: topometric.FusionParams = _DEFAULTS) -> topometric.FusionResult:
  """Reads the three files, fuses, writes `out`; returns the `FusionResult`.

  `out` is checked first (`check_output`), so a bad output path costs no fusion.
  """
  inputs = {"--odometry": odometry, "--nodes": nodes, "--detections": detections}
  check_output(out, inputs)
  for flag, path in inputs.items():
    if not os.path.isfile(path):
      what = "is a directory, expected a CSV file" if os.path.isdir(path) else "file not found"
      raise FusionInputError(path, what, key=flag)
  vo = poses.read_route_csv(odometry)
  if len(vo) < 2:
    raise FusionInputError(odometry, "needs at least 2 poses to fuse")
  node_map = topometric.read_nodes_csv(nodes)
  det = topometric.read_detections_csv(detections)
  resolved = topometric.inputs.resolve_detections(det, vo.frames, node_map)
  increments = geometry.increments_np(vo.poses)
  result = topometric.fuse_offline(increments, node_map.poses, detections=resolved,
                                   origin=vo.poses[0], params=params, mode=mode)
  try:
    poses.write_route_csv(out, poses.RouteTrajectory(vo.frames, vo.timestamps_s, result.poses))
  except OSError as e:
    raise FusionInputError(out, f"cannot write the result: {e.strerror or e}",
                           key="--out") from None
  return result


def main(argv=None) -> int:
  args = build_parser().parse_args(argv)
  try:
    params = params_from_args(args)
    result = fuse_files(args.odometry, args.nodes, args.detections, args.out, args.mode, params)
  except JtopoError as e:
    print(f"error: {e}", file=sys.stderr)
    return 2
  print(f"fused {len(result.poses)} poses ({args.mode} mode, {int(result.accepted.sum())} "
        f"matches used) -> {args.out}")
  return 0


if __name__ == "__main__":
  sys.exit(main())
