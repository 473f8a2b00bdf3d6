"""Exports a trajectory for other tools (evo, the KITTI devkit): route CSV -> KITTI or TUM.

    python -m experiments.export_trajectory --traj runs/vonet/vo_trajectory_query_run.csv \\
        --format tum --out vonet.tum [--axes kitti|z_up]

Reads any route CSV a jtopo tool writes (a route's `poses.csv`, `vo_trajectory_<run>.csv` of a
VO workdir, `topometric_<run>.csv`, the output of `experiments.fuse`) and writes it as a KITTI
file (12 columns, one line a frame) or a TUM file (`timestamp tx ty tz qx qy qz qw`). The SE(2)
poses become SE(3) poses in KITTI's camera frame (`--axes kitti`: x_m forward along t_z, y_m
along t_x) or in a z-up world (`--axes z_up`, TUM's default). Errors print one line naming the
file and exit with status 2; nothing is written then.
"""

from __future__ import annotations

import argparse
import os
import sys

from experiments import cli
from jtopo import geometry, poses
from jtopo.errors import JtopoError

EXPORT_FORMATS = ("tum", "kitti", "route")


def parse_args(argv=None) -> argparse.Namespace:
  p = argparse.ArgumentParser(prog="python -m experiments.export_trajectory",
                              description=__doc__.split("\n\n")[0])
  p.add_argument("--traj", required=True, type=cli.path,
                 help="route CSV to export (frame,timestamp_s,x_m,y_m,yaw_rad)")
  p.add_argument("--format", required=True, choices=EXPORT_FORMATS, help="the file to write")
  p.add_argument("--out", required=True, type=cli.path, help="file to write")
  p.add_argument("--axes", choices=sorted(geometry.PROJECTIONS), default=None,
                 help="SE(2) -> SE(3) embedding (default: kitti for --format kitti, z_up for tum)")
  return p.parse_args(argv)


def _check_out(args) -> str | None:
  """Why `--out` cannot be written, or None (checked before anything is read)."""
  out = os.path.abspath(args.out)
  if os.path.isdir(out):
    return f"error: {args.out}: --out is a directory; name the file to write"
  if os.path.exists(args.traj) and os.path.exists(out) and os.path.samefile(args.traj, out):
    return f"error: {args.out}: --out is the input file; choose another path"
  parent = os.path.dirname(out)
  if not os.path.isdir(parent):
    above = parent
    while not os.path.exists(above):
      above = os.path.dirname(above)
    if not os.path.isdir(above):
      return f"error: {args.out}: {above} is a file, not a folder"
    return f"error: {args.out}: the folder {parent} does not exist"
  if not os.access(parent, os.W_OK):
    return f"error: {args.out}: the folder {parent} is not writable"
  return None


def main(argv=None) -> int:
  args = parse_args(argv)
  problem = _check_out(args)
  if problem:
    print(problem, file=sys.stderr)
    return 2
  try:
    traj = poses.read_route_csv(args.traj)
    poses.write_trajectory(args.out, traj, args.format, axes=args.axes)
  except (JtopoError, OSError) as e:
    print(f"error: {e}", file=sys.stderr)
    return 2
  axes = args.axes or poses.EXPORT_AXES[args.format]
  print(f"wrote {args.out}: {len(traj)} poses, {args.format}"
        + (f" (SE(3) axes {axes})" if axes else ""))
  return 0


if __name__ == "__main__":
  sys.exit(main())
