"""Fuses any odometry with any place recogniser: the topometric fusion as a command.

    python -m experiments.fuse --odometry VO.csv --nodes NODES.csv --detections DET.csv \\
        --out FUSED.csv [--mode default|paper] [--delta D] [--window W] ...

* VO.csv: the odometry as absolute poses, route CSV `frame,timestamp_s,x_m,y_m,yaw_rad`.
* NODES.csv: the map, `node,x_m,y_m,yaw_rad` (integer node ids).
* DET.csv: `frame,node,probability`, zero or more rows a frame (frames as in VO.csv).
* FUSED.csv: route CSV with one row per odometry frame (same frames and timestamps).

The first odometry pose is the fixed start. Defaults are the tuned values of the default mode
(`jtopo.topometric.FusionParams`). Errors in the inputs are printed as `file:line: message`
and the command exits with status 2.
"""

from __future__ import annotations

import argparse
import sys

import numpy as np

from jtopo import geometry, poses, topometric
from jtopo.errors import FusionInputError, JtopoError

_DEFAULTS = topometric.FusionParams()
# Flags for the float parameters: (flag, FusionParams field, help).
_FLOAT_FLAGS = (
    ("--delta", "delta", "LocNet probability above which a match is confident"),
    ("--lambda-tr", "lambda_tr", "B's translation weight decay per frame"),
    ("--lambda-theta", "lambda_theta", "B's yaw weight decay per frame"),
    ("--lambda-smooth", "lambda_smooth", "weight lambda of the LOESS smoothness term S"),
    ("--odo-weight-tr", "odo_weight_tr", "odometry term weight per step [1/m^2]"),
    ("--odo-weight-theta", "odo_weight_theta", "odometry term weight per step [1/rad^2]"),
    ("--gate-m", "gate_m", "gate radius around the VO prediction [m]"),
    ("--gate-per-m", "gate_per_m", "gate growth per metre since the last accepted match"),
    ("--gate-yaw-rad", "gate_yaw_rad", "yaw gate [rad]"),
    ("--gate-yaw-per-m", "gate_yaw_per_m", "yaw gate growth [rad/m]"),
    ("--ambiguity-ratio", "ambiguity_ratio", "rival/best probability ratio that is ambiguous"),
    ("--ambiguity-radius-m", "ambiguity_radius_m", "rivals closer than this are not ambiguous"),
)
_INT_FLAGS = (
    ("--window", "window", "t_w, free poses in the sliding window"),
    ("--stride", "stride", "frames between two window solves (divides --window)"),
    ("--iterations", "iterations", "gradient steps per window solve"),
)


def build_parser() -> argparse.ArgumentParser:
  ap = argparse.ArgumentParser(prog="python -m experiments.fuse",
                               description=__doc__.split("\n\n")[0])
  ap.add_argument("--odometry", required=True, help="VO.csv, absolute poses (route CSV)")
  ap.add_argument("--nodes", required=True, help="NODES.csv: node,x_m,y_m,yaw_rad")
  ap.add_argument("--detections", required=True, help="DET.csv: frame,node,probability")
  ap.add_argument("--out", required=True, help="FUSED.csv to write (route CSV)")
  ap.add_argument("--mode", choices=topometric.solver.MODES, default="default")
  for flag, field, text in _FLOAT_FLAGS:
    ap.add_argument(flag, type=float, default=getattr(_DEFAULTS, field),
                    help=f"{text} (default {getattr(_DEFAULTS, field)})")
  for flag, field, text in _INT_FLAGS:
    ap.add_argument(flag, type=int, default=getattr(_DEFAULTS, field),
                    help=f"{text} (default {getattr(_DEFAULTS, field)})")
  ap.add_argument("--span", type=float, default=_DEFAULTS.span, help="LOESS span in (0, 1]")
  return ap


def params_from_args(args) -> topometric.FusionParams:
  fields = {field: getattr(args, field) for _, field, _ in _FLOAT_FLAGS + _INT_FLAGS}
  fields["span"] = args.span
  try:
    return topometric.FusionParams(**fields).validate()
  except ValueError as e:
    raise FusionInputError(None, str(e), key="flags") from None


def fuse_files(odometry, nodes, detections, out, mode: str = "default",
               params: topometric.FusionParams = _DEFAULTS) -> topometric.FusionResult:
  """Reads the three files, fuses, writes `out`; returns the `FusionResult`."""
  vo = poses.read_route_csv(odometry)
  if len(vo) < 2:
    raise FusionInputError(odometry, "needs at least 2 poses to fuse")
  node_map = topometric.read_nodes_csv(nodes)
  det = topometric.read_detections_csv(detections)
  frame_index, node_index, probs = topometric.inputs.resolve_detections(det, vo.frames, node_map)
  increments = np.asarray(geometry.increments(vo.poses), np.float64)
  result = topometric.fuse_offline(increments, node_map.poses,
                                   detections=(frame_index, node_index, probs),
                                   origin=vo.poses[0], params=params, mode=mode)
  poses.write_route_csv(out, poses.RouteTrajectory(vo.frames, vo.timestamps_s, result.poses))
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
