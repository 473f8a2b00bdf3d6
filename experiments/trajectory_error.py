r"""Evaluates an estimated trajectory against ground truth with the KITTI odometry metric.

  python -m experiments.trajectory_error --gt ../shared/data/kitti_gt/00.txt \
      --est ../shared/data/kitti_gt/KITTI_00_ORB.txt [--format kitti|tum|route] [--se2] \
      [--lengths 10,20,...] [--align se2|se3] [--within 1,2] [--decompose] [--json OUT]

Prints the overall and per-length errors (t_err_percent, r_err_deg_per_m) and the ATE, and
with `--json` writes them as an object with at least `t_err_percent`, `r_err_deg_per_m`,
`ate_m`, `num_segments` (standard JSON: an undefined value, such as the error of a length no
segment reaches, is `null`).

Poses are paired by timestamp whenever both files have timestamps (TUM, 13-column KITTI, route
CSV) and they do not already agree pose by pose within `--max-dt`; by index otherwise, which
needs files of equal length. Bad input prints one line `error: ...` and exits with status 2.

SE(3) poses go to SE(2) (`--se2`, or a route CSV against a KITTI or TUM file) with `--axes`, by
default each file's format's: KITTI's camera axes for KITTI files, a z-up world for TUM files,
as `experiments.export_trajectory` writes them (the JSON's `axes` says which).

`--decompose` (SE(2) trajectories) tells whether the heading or the step lengths limit an
odometry: it also scores the estimate's per-frame translations turned by the true heading
changes (`true_heading`) and the true translations turned by the estimate's heading changes
(`true_steps`), each as `t_err_percent` / `r_err_deg_per_m` under that key.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import sys

import numpy as np

from experiments import cli
from jtopo import atomic, geometry, metrics, poses
from jtopo.errors import JtopoError, LocatedError, PoseFileError


def _metres(flag: str, finite: bool = False):
  """An argparse type: comma-separated positive metres (finite ones only if `finite`)."""

  def parse(text: str) -> tuple[float, ...]:
    try:
      vals = tuple(float(v) for v in text.split(",") if v.strip())
    except ValueError:
      raise argparse.ArgumentTypeError(f"{flag} must be comma-separated metres, got {text!r}")
    if not vals or any(v <= 0 or (finite and not math.isfinite(v)) for v in vals):
      raise argparse.ArgumentTypeError(f"{flag} must be positive metres, got {text!r}")
    return vals

  return parse


def _positive_int(text: str) -> int:
  try:
    v = int(text)
  except ValueError:
    raise argparse.ArgumentTypeError(f"expected a positive integer, got {text!r}") from None
  if v < 1:
    raise argparse.ArgumentTypeError(f"must be a positive integer (frames between segment "
                                     f"starts), got {v}")
  return v


def _seconds(text: str) -> float:
  try:
    v = float(text)
  except ValueError:
    raise argparse.ArgumentTypeError(f"expected seconds, got {text!r}") from None
  if not (math.isfinite(v) and v >= 0):
    raise argparse.ArgumentTypeError(f"must be finite seconds >= 0, got {text}")
  return v


def parse_args(argv=None):
  p = argparse.ArgumentParser(prog="python -m experiments.trajectory_error", description=__doc__,
                              formatter_class=argparse.RawDescriptionHelpFormatter)
  p.add_argument("--gt", required=True, type=cli.path, help="ground-truth pose file")
  p.add_argument("--est", required=True, type=cli.path, help="estimated pose file (same frames)")
  p.add_argument("--format", choices=poses.FORMATS, default=None,
                 help="pose file format of both files (default: guessed from each file)")
  p.add_argument("--se2", action="store_true",
                 help="project SE(3) poses to SE(2) before evaluating (see --axes)")
  p.add_argument("--axes", choices=sorted(geometry.PROJECTIONS), default=None,
                 help="SE(3)->SE(2) projection: kitti (camera z forward, y down) or z_up "
                      "(default: each file's format's, as export_trajectory writes it: kitti "
                      "for KITTI files, z_up for TUM files)")
  p.add_argument("--lengths", type=_metres("--lengths"), default=metrics.KITTI_LENGTHS_M,
                 help="segment lengths in metres, comma-separated (default 100,...,800)")
  p.add_argument("--step", type=_positive_int, default=10,
                 help="a segment starts every STEP frames")
  p.add_argument("--align", choices=("se2", "se3"), default=None,
                 help="rigidly align the estimate before computing the ATE")
  p.add_argument("--max-dt", type=_seconds, default=0.02,
                 help="max timestamp difference (s) of two poses paired by timestamp")
  p.add_argument("--within", type=_metres("--within", finite=True), default=(),
                 help="radii in metres, comma-separated: the share of poses that close to the "
                      "truth on the ground plane (within_<r>m_percent)")
  p.add_argument("--decompose", action="store_true",
                 help="also score the estimate with the true heading changes and with the true "
                      "translations (SE(2) trajectories)")
  p.add_argument("--json", default=None, type=cli.path, help="write the results to this JSON file")
  return p.parse_args(argv)


def _associate(gt_path, est_path, gt, gt_t, est, est_t, max_dt):
  """Pairs each estimate with the ground-truth pose closest in time (for TUM-style files)."""
  idx = np.clip(np.searchsorted(gt_t, est_t), 1, len(gt_t) - 1)
  left_closer = np.abs(gt_t[idx - 1] - est_t) <= np.abs(gt_t[idx] - est_t)
  idx = np.where(left_closer, idx - 1, idx)
  ok = np.abs(gt_t[idx] - est_t) <= max_dt
  if ok.sum() < 2:
    raise PoseFileError(est_path, f"only {int(ok.sum())} of its {len(est_t)} timestamps "
                        f"({est_t[0]:.3f}..{est_t[-1]:.3f} s) lie within {max_dt} s of one of "
                        f"{gt_path} ({gt_t[0]:.3f}..{gt_t[-1]:.3f} s); at least 2 are needed "
                        "(see --max-dt)")
  return gt[idx[ok]], est[ok]


def _pair(args, gt, gt_t, est, est_t):
  """`(gt, est, pairing)`: the poses paired by index or, when both have them, by timestamp."""
  if gt_t is not None and est_t is not None:
    if len(gt) == len(est) and np.all(np.abs(np.asarray(gt_t) - est_t) <= args.max_dt):
      return gt, est, "index"
    gt, est = _associate(args.gt, args.est, gt, np.asarray(gt_t), est, np.asarray(est_t),
                         args.max_dt)
    return gt, est, "timestamp"
  if len(gt) != len(est):
    raise PoseFileError(args.est, f"has {len(est)} poses but {args.gt} has {len(gt)}, and "
                        "without timestamps in both files the poses cannot be associated")
  return gt, est, "index"


def _axes(args, path) -> str | None:
  """The SE(3) -> SE(2) projection of the file `path`: `--axes`, else its format's."""
  fmt = args.format or poses.guess_format(path)
  return args.axes or poses.EXPORT_AXES[fmt]


def evaluate(args) -> dict:
  gt, gt_t = poses.read_trajectory(args.gt, args.format)
  est, est_t = poses.read_trajectory(args.est, args.format)
  gt_axes, est_axes = _axes(args, args.gt), _axes(args, args.est)
  if (gt.ndim == 2) != (est.ndim == 2):
    # One SE(2) route CSV, one SE(3) file: compare in SE(2).
    gt = geometry.se3_to_se2(gt, gt_axes) if gt.ndim == 3 else gt
    est = geometry.se3_to_se2(est, est_axes) if est.ndim == 3 else est
  elif args.se2 and gt.ndim == 3:
    gt, est = geometry.se3_to_se2(gt, gt_axes), geometry.se3_to_se2(est, est_axes)
  num_est = len(est)
  gt, est, pairing = _pair(args, gt, gt_t, est, est_t)
  result = metrics.kitti_errors(gt, est, lengths=args.lengths, step=args.step)
  ate_m = metrics.ate(gt, est, align=args.align)
  out = result.as_dict()
  out.update(ate_m=ate_m, ate_align=args.align, num_poses=int(len(gt)),
             path_length_m=float(metrics.trajectory_distances(gt)[-1]),
             gt=os.path.abspath(args.gt), est=os.path.abspath(args.est),
             space="se2" if gt.ndim == 2 else "se3", pairing=pairing,
             axes={"gt": gt_axes, "est": est_axes},
             num_est_poses=int(num_est))
  if args.decompose:
    if gt.ndim != 2:
      raise ValueError("--decompose: needs SE(2) trajectories; pass --se2 to project SE(3) poses")
    out.update(decompose(gt, est, args.lengths, args.step))
  if args.within:
    plane = lambda t, axes: t if t.ndim == 2 else geometry.se3_to_se2(t, axes)
    gt_xy, est_xy = plane(gt, gt_axes)[:, :2], plane(est, est_axes)[:, :2]
    for radius in args.within:
      out[f"within_{radius:g}m_percent"] = 100.0 * metrics.place_accuracy(est_xy, gt_xy, radius)
  return out


def decompose(gt, est, lengths, step: int = 10) -> dict:
  """The KITTI errors of two hybrids of SE(2) trajectories `gt` and `est` (`[N, 3]`, paired).

  `true_heading`: the estimate's per-frame translations (in each frame's own axes) with the true
  heading changes; `true_steps`: the true translations with the estimate's heading changes. Each
  starts at the first true pose.
  """
  gi, ei = geometry.increments_np(gt), geometry.increments_np(est)
  out = {}
  for key, incs in (("true_heading", np.column_stack([ei[:, :2], gi[:, 2]])),
                    ("true_steps", np.column_stack([gi[:, :2], ei[:, 2]]))):
    r = metrics.kitti_errors(gt, geometry.accumulate_np(incs, gt[0]), lengths=lengths, step=step)
    out[key] = {"t_err_percent": r.t_err_percent, "r_err_deg_per_m": r.r_err_deg_per_m}
  return out


def _json_safe(value):
  """`value` with every NaN or infinite float replaced by None (JSON's null)."""
  if isinstance(value, dict):
    return {k: _json_safe(v) for k, v in value.items()}
  if isinstance(value, (list, tuple)):
    return [_json_safe(v) for v in value]
  if isinstance(value, (float, np.floating)):
    return float(value) if math.isfinite(value) else None
  if isinstance(value, np.integer):
    return int(value)
  return value


def check_json_path(path, inputs) -> None:
  """Refuses a `--json` path that is a folder, lies under a file, or is one of the `inputs`."""
  for flag, other in inputs.items():
    if os.path.realpath(path) == os.path.realpath(other):
      raise LocatedError(path, f"is also the {flag} input; write the results to another file",
                         key="--json")
  if os.path.isdir(path):
    raise LocatedError(path, "is a directory; give the path of the JSON file to write",
                       key="--json")
  folder = os.path.dirname(os.path.abspath(path))
  while not os.path.exists(folder):  # missing folders are created when writing
    folder = os.path.dirname(folder)
  if not os.path.isdir(folder):
    raise LocatedError(path, f"{folder} is a file, not a folder", key="--json")
  if not os.access(folder, os.W_OK | os.X_OK):
    raise LocatedError(path, f"cannot write into the folder {folder}", key="--json")


def write_json(path, obj) -> None:
  """Writes `obj` as standard JSON via a temporary file and a rename (no half-written file)."""
  text = json.dumps(_json_safe(obj), indent=2, allow_nan=False)
  try:
    os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
  except OSError as e:
    raise LocatedError(path, f"cannot create the file: {e.strerror or e}", key="--json") from None
  try:
    atomic.write_text(path, text)
  except OSError as e:
    raise LocatedError(path, f"cannot write: {e.strerror or e}", key="--json") from None


def main(argv=None) -> int:
  args = parse_args(argv)
  try:
    if args.json:
      check_json_path(args.json, {"--gt": args.gt, "--est": args.est})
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
  for radius in args.within:
    print(f"within_{radius:g}m_percent = {out[f'within_{radius:g}m_percent']:.2f}")
  for key in ("true_heading", "true_steps") if args.decompose else ():
    print(f"{key}: t_err_percent = {out[key]['t_err_percent']:.2f}, "
          f"r_err_deg_per_m = {out[key]['r_err_deg_per_m']:.4f}")
  if out["pairing"] == "timestamp":
    print(f"note: {out['num_poses']} of the {out['num_est_poses']} estimated poses paired with "
          f"the ground truth by timestamp (within --max-dt {args.max_dt} s)", file=sys.stderr)
  if out["num_segments"] == 0:
    print(f"warning: the route ({out['path_length_m']:.1f} m) is shorter than every segment "
          "length; pass shorter --lengths", file=sys.stderr)
  if args.json:
    try:
      write_json(args.json, out)
    except JtopoError as e:
      print(f"error: {e}", file=sys.stderr)
      return 2
  return 0


if __name__ == "__main__":
  sys.exit(main())
