"""Topometric fusion on KITTI 00's real ground truth with simulated VO and place matches.

The workload: the ground truth of KITTI odometry sequence 00 (4541 poses, 3.7 km),
projected to SE(2); odometry made by adding per-step drift noise (a scale bias, a yaw bias and
white noise; about 3 % translation error over 100-800 m); a map of key-frame nodes every 10
frames, each within 1 m of the truth; detections at one frame in ten, 90 % of them the right
node and 10 % a wrong node far from the truth. Two variants: `low` (wrong matches carry lower
probabilities than right ones, as a calibrated recogniser's would) and `confident` (wrong
matches as probable as right ones, so only the gate can reject them).

    python -m experiments.benchmarks.fusion_kitti --json /tmp/fusion_kitti.json

prints odometry vs default vs paper mode (t_err_percent, r_err_deg_per_m, ate_m) per variant.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import pathlib
import sys
import time

import numpy as np

from jtopo import geometry, metrics, poses, tables, topometric

REPO = pathlib.Path(__file__).resolve().parents[2]
DEFAULT_GT = pathlib.Path(os.environ.get("JTOPO_SHARED", REPO.parent / "shared")) / "data" / \
    "kitti_gt" / "00.txt"
VARIANTS = ("low", "confident")


@dataclasses.dataclass(frozen=True)
class WorkloadConfig:
  """The simulated odometry and place recogniser (defaults: the issue's workload)."""
  scale_bias: float = 0.045  # VO translation scale error (3.0 % t_err over 100-800 m)
  scale_noise: float = 0.02  # per-step relative translation noise
  lateral_noise: float = 0.005  # per-step lateral noise per metre
  yaw_bias_rad_per_m: float = 4e-5
  yaw_noise_rad_per_sqrt_m: float = 2e-3
  keyframe_every: int = 10  # one node and one detection every 10 frames
  node_radius_m: float = 1.0  # nodes lie within this distance of the truth
  node_yaw_noise_rad: float = 0.02
  wrong_fraction: float = 0.1
  wrong_min_dist_m: float = 20.0  # a wrong node is at least this far from the truth
  right_prob: tuple[float, float] = (0.55, 1.0)
  wrong_prob_low: tuple[float, float] = (0.05, 0.45)


@dataclasses.dataclass(frozen=True)
class Workload:
  gt: np.ndarray  # [N, 3]
  vo: np.ndarray  # [N, 3] absolute odometry, starting at gt[0]
  node_poses: np.ndarray  # [K, 3]
  det_frames: np.ndarray  # [D] frame indices
  det_nodes: np.ndarray  # [D] node indices
  det_probs: np.ndarray  # [D]
  det_wrong: np.ndarray  # [D] bool


def load_gt(path=DEFAULT_GT) -> np.ndarray:
  """KITTI ground truth -> SE(2) `[N, 3]` (camera z forward becomes +x)."""
  se3, _ = poses.read_kitti(path)
  return geometry.se3_to_se2(se3, "kitti")


def make_workload(gt, variant: str = "low", seed: int = 0,
                  cfg: WorkloadConfig = WorkloadConfig()) -> Workload:
  """Simulated VO and detections over the ground truth `gt` `[N, 3]` (seeded)."""
  if variant not in VARIANTS:
    raise ValueError(f"variant must be one of {VARIANTS}, got {variant!r}")
  rng = np.random.default_rng(seed)
  gt = np.asarray(gt, np.float64)
  inc = np.asarray(geometry.between(gt[:-1], gt[1:]))
  step_m = np.abs(inc[:, 0]) + 1e-9
  n = len(inc)
  vo_inc = inc.copy()
  vo_inc[:, 0] *= 1.0 + cfg.scale_bias + cfg.scale_noise * rng.standard_normal(n)
  vo_inc[:, 1] += cfg.lateral_noise * step_m * rng.standard_normal(n)
  vo_inc[:, 2] += (cfg.yaw_bias_rad_per_m * step_m
                   + cfg.yaw_noise_rad_per_sqrt_m * np.sqrt(step_m) * rng.standard_normal(n))
  vo = _accumulate_np(vo_inc, gt[0])
  key = np.arange(cfg.keyframe_every, len(gt), cfg.keyframe_every)
  r = cfg.node_radius_m * np.sqrt(rng.uniform(size=len(key)))
  phi = rng.uniform(0, 2 * np.pi, len(key))
  node_poses = gt[key].copy()
  node_poses[:, 0] += r * np.cos(phi)
  node_poses[:, 1] += r * np.sin(phi)
  node_poses[:, 2] = geometry.wrap_angle(node_poses[:, 2] + cfg.node_yaw_noise_rad
                                         * rng.standard_normal(len(key)))
  node_poses[:, 2] = np.asarray(node_poses[:, 2])
  det_frames = key
  det_nodes = np.arange(len(key))
  wrong = rng.uniform(size=len(key)) < cfg.wrong_fraction
  for i in np.nonzero(wrong)[0]:
    far = np.linalg.norm(node_poses[:, :2] - gt[key[i], :2], axis=1) > cfg.wrong_min_dist_m
    det_nodes[i] = rng.choice(np.nonzero(far)[0])
  probs = rng.uniform(*cfg.right_prob, size=len(key))
  if variant == "low":
    probs[wrong] = rng.uniform(*cfg.wrong_prob_low, size=int(wrong.sum()))
  return Workload(gt, vo, np.asarray(node_poses, np.float64), det_frames, det_nodes, probs,
                  wrong)


def _accumulate_np(inc, origin):
  out = np.empty((len(inc) + 1, 3))
  out[0] = origin
  for i, (dx, dy, dt) in enumerate(inc):
    x, y, t = out[i]
    c, s = np.cos(t), np.sin(t)
    out[i + 1] = (x + c * dx - s * dy, y + s * dx + c * dy, np.arctan2(np.sin(t + dt),
                                                                       np.cos(t + dt)))
  return out


def fuse(w: Workload, mode: str, params=None):
  """Runs the fusion of `w` in `mode`; returns (poses [N, 3], accepted [N], seconds)."""
  params = params or (topometric.FusionParams() if mode == "default" else paper_params())
  inc = np.asarray(geometry.increments(w.vo), np.float64)
  t0 = time.perf_counter()
  res = topometric.fuse_offline(inc, w.node_poses, detections=(w.det_frames, w.det_nodes,
                                                                w.det_probs),
                                origin=w.vo[0], params=params, mode=mode)
  return res.poses, res.accepted, time.perf_counter() - t0


def paper_params():
  """The paper mode's parameters (its own delta, t_w, lambdas; no gate, no ambiguity test)."""
  return topometric.FusionParams()


def run(gt, seed: int = 0, variants=VARIANTS, lengths=metrics.KITTI_LENGTHS_M,
        params=None) -> dict:
  """All rows of the table: {variant: {"odometry"|"default"|"paper": metrics dict}}.

  `params` (`FusionParams`; the defaults if None) is used by both modes.
  """
  results = {}
  for variant in variants:
    w = make_workload(gt, variant, seed)
    rows = {"odometry": metrics.error_row(w.gt, w.vo, lengths)}
    for mode in ("default", "paper"):
      est, accepted, secs = fuse(w, mode, params)
      row = metrics.error_row(w.gt, est, lengths)
      row["accepted"] = int(accepted.sum())
      row["accepted_wrong"] = int(np.isin(w.det_frames[w.det_wrong],
                                          np.nonzero(accepted)[0]).sum())
      row["seconds"] = secs
      rows[mode] = row
    rows["detections"] = {"total": int(len(w.det_frames)), "wrong": int(w.det_wrong.sum())}
    results[variant] = rows
  return results


def format_table(results: dict) -> str:
  cells = []
  for variant, rows in results.items():
    for method in ("odometry", "default", "paper"):
      r = rows[method]
      cells.append([variant, method, f"{r['t_err_percent']:.3f}", f"{r['r_err_deg_per_m']:.5f}",
                    f"{r['ate_m']:.2f}", r.get("accepted", ""), r.get("accepted_wrong", "")])
  return tables.format_table(["variant", "method", "t_err_percent", "r_err_deg_per_m", "ate_m",
                              "accepted", "wrong_used"], cells, align="<<>>>>>", sep=" ",
                             min_widths=(10, 9, 13, 15, 8, 9, 10))


def main(argv=None):
  ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
  ap.add_argument("--gt", default=str(DEFAULT_GT), help="KITTI ground-truth pose file")
  ap.add_argument("--seed", type=int, default=0)
  ap.add_argument("--json", default=None, help="write the results here")
  ap.add_argument("--set", nargs="+", default=[], metavar="NAME=VALUE",
                  help="fusion parameters other than the defaults (FusionParams fields, e.g. "
                  "lambda_smooth=10): for ablations")
  args = ap.parse_args(argv)
  from experiments import fuse
  from jtopo.errors import JtopoError
  try:
    params = fuse.params_from_settings(args.set) if args.set else None
  except JtopoError as e:
    print(f"error: {e}", file=sys.stderr)
    return 2
  if not pathlib.Path(args.gt).exists():
    print(f"error: {args.gt} not found (set JTOPO_SHARED or pass --gt)", file=sys.stderr)
    return 2
  results = run(load_gt(args.gt), args.seed, params=params)
  print(format_table(results))
  if args.json:
    pathlib.Path(args.json).write_text(json.dumps({"gt": args.gt, "seed": args.seed,
                                                   "params": args.set, "results": results},
                                                  indent=2))
  return 0


if __name__ == "__main__":
  sys.exit(main())
