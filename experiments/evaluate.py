r"""Evaluates an estimated trajectory against ground truth with the KITTI odometry metric.

  python -m experiments.evaluate --gt ../shared/data/kitti_gt/00.txt \
      --est ../shared/data/kitti_gt/KITTI_00_ORB.txt [--format kitti|tum|route] [--se2] \
      [--lengths 10,20,...] [--align se2|se3] [--json OUT]

Prints the overall and per-length errors (t_err_percent, r_err_deg_per_m) and the ATE, and
with `--json` writes them as an object with at least `t_err_percent`, `r_err_deg_per_m`,
`ate_m`, `num_segments`.
"""

from __future__ import annotations

import argparse
import json
import os
import sys

import numpy as np

from jtopo import geometry, metrics, poses
from jtopo.errors import JtopoError, PoseFileError


def _lengths(text: str) -> tuple[float, ...]:
  try:
    vals = tuple(float(v) for v in text.split(",") if v.strip())
  except ValueError:
    raise argparse.ArgumentTypeError(f"--lengths must be comma-separated metres, got {text!r}")
  if not vals or any(v <= 0 for v in vals):
    raise argparse.ArgumentTypeError(f"--lengths must be positive metres, got {text!r}")
  return vals


def parse_args(argv=None):
  p = argparse.ArgumentParser(prog="python -m experiments.evaluate", description=__doc__,
                              formatter_class=argparse.RawDescriptionHelpFormatter)
  p.add_argument("--gt", required=True, help="ground-truth pose file")
  p.add_argument("--est", required=True, help="estimated pose file (same frames)")
  p.add_argument("--format", choices=poses.FORMATS, default=None,
                 help="pose file format of both files (default: guessed from each file)")
  p.add_argument("--se2", action="store_true",
                 help="project SE(3) poses to SE(2) before evaluating (see --axes)")
  p.add_argument("--axes", choices=sorted(geometry.PROJECTIONS), default="kitti",
                 help="SE(3)->SE(2) projection: kitti (camera z forward, y down) or z_up")
  p.add_argument("--lengths", type=_lengths, default=metrics.KITTI_LENGTHS_M,
                 help="segment lengths in metres, comma-separated (default 100,...,800)")
  p.add_argument("--step", type=int, default=10, help="a segment starts every STEP frames")
  p.add_argument("--align", choices=("se2", "se3"), default=None,
                 help="rigidly align the estimate before computing the ATE")
  p.add_argument("--max-dt", type=float, default=0.02,
                 help="max timestamp difference (s) when associating files of unequal length")
  p.add_argument("--json", default=None, help="write the results to this JSON file")
  return p.parse_args(argv)


def _associate(gt_path, est_path, gt, gt_t, est, est_t, max_dt):
  """Pairs each estimate with the ground-truth pose closest in time (for TUM-style files)."""
  if gt_t is None or est_t is None:
    raise PoseFileError(est_path, f"has {len(est)} poses but {gt_path} has {len(gt)}, and "
                        "without timestamps the poses cannot be associated")
  idx = np.clip(np.searchsorted(gt_t, est_t), 1, len(gt_t) - 1)
  left_closer = np.abs(gt_t[idx - 1] - est_t) <= np.abs(gt_t[idx] - est_t)
  idx = np.where(left_closer, idx - 1, idx)
  ok = np.abs(gt_t[idx] - est_t) <= max_dt
  if ok.sum() < 2:
    raise PoseFileError(est_path, f"fewer than 2 timestamps within {max_dt} s of {gt_path}")
  return gt[idx[ok]], est[ok]


def evaluate(args) -> dict:
  gt, gt_t = poses.read_trajectory(args.gt, args.format)
  est, est_t = poses.read_trajectory(args.est, args.format)
  if (gt.ndim == 2) != (est.ndim == 2):
    # One SE(2) route CSV, one SE(3) file: compare in SE(2).
    gt = geometry.se3_to_se2(gt, args.axes) if gt.ndim == 3 else gt
    est = geometry.se3_to_se2(est, args.axes) if est.ndim == 3 else est
  elif args.se2 and gt.ndim == 3:
    gt, est = geometry.se3_to_se2(gt, args.axes), geometry.se3_to_se2(est, args.axes)
  if len(gt) != len(est):
    gt, est = _associate(args.gt, args.est, gt, gt_t, est, est_t, args.max_dt)
  result = metrics.kitti_errors(gt, est, lengths=args.lengths, step=args.step)
  ate_m = metrics.ate(gt, est, align=args.align)
  out = result.as_dict()
  out.update(ate_m=ate_m, ate_align=args.align, num_poses=int(len(gt)),
             path_length_m=float(metrics.trajectory_distances(gt)[-1]),
             gt=os.path.abspath(args.gt), est=os.path.abspath(args.est),
             space="se2" if gt.ndim == 2 else "se3")
  return out


def main(argv=None) -> int:
  args = parse_args(argv)
  try:
    out = evaluate(args)
  except JtopoError as e:
    print(f"error: {e}", file=sys.stderr)
    return 2
  except ValueError as e:
    print(f"error: {e}", file=sys.stderr)
    return 2
  result = metrics.KittiResult(
      out["t_err_percent"], out["r_err_deg_per_m"], out["num_segments"],
      tuple(metrics.LengthError(**p) for p in out["per_length"]), tuple(out["lengths_m"]))
  print(metrics.format_kitti_table(
      result, out["ate_m"],
      title=f"{out['est']} vs {out['gt']} ({out['num_poses']} poses, "
      f"{out['path_length_m']:.1f} m, {out['space'].upper()})"))
  if out["num_segments"] == 0:
    print(f"warning: the route ({out['path_length_m']:.1f} m) is shorter than every segment "
          "length; pass shorter --lengths", file=sys.stderr)
  if args.json:
    os.makedirs(os.path.dirname(os.path.abspath(args.json)), exist_ok=True)
    tmp = args.json + ".tmp"
    with open(tmp, "w") as f:
      json.dump(out, f, indent=2)
    os.replace(tmp, args.json)
  return 0


if __name__ == "__main__":
  sys.exit(main())
