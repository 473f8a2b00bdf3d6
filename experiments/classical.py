r"""The classical (no learning) baselines on a route's query run, as rows of the paper's tables:

  python -m experiments.classical [--route DIR] [--run query_run] [--json OUT] [--no-vo]

Place recognition against the mapping run (HOG nearest neighbour, SeqSLAM): a query frame is
placed at the pose of its matched mapping frame; accuracy within 1 m (Tables 3-4). Odometry:
monocular ORB + essential matrix with the step lengths of the ground truth (optimistic: scale
comes from the truth) and, on routes with depth, RGB-D ORB + PnP (metric); KITTI errors at
lengths scaled to the route (Tables 1-2). Without `--route` the default ViZDoom route of the
`quick` configs is used.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time

import numpy as np

from jtopo import geometry, metrics
from jtopo.errors import JtopoError


def _intrinsics(route):
  k = route.intrinsics
  if not k:
    raise JtopoError(f"{route.root}/route.json: no camera intrinsics; ORB VO needs fx, fy, cx, cy")
  return (k["fx"], k["fy"], k["cx"], k["cy"])


def run(route, run_name: str = "query_run", vo: bool = True, say=print) -> dict:
  from jtopo.models import classical
  from jtopo.train import evaluation

  mapping, query = route.map_run, route[run_name]
  gt = np.asarray(query.poses, np.float64)
  map_frames = list(mapping.iter_rgb())
  query_frames = list(query.iter_rgb())
  rows = []
  for name, fn in (("HOG NN", classical.hog_nearest_neighbour), ("SeqSLAM", classical.seqslam)):
    t0 = time.time()
    idx = fn(map_frames, query_frames)
    acc = metrics.place_accuracy(mapping.poses[idx, :2], gt[:, :2])
    rows.append({"method": name, "task": "place", "accuracy_1m_percent": 100 * acc,
                 "time_s": time.time() - t0})
    say(f"{name}: {100 * acc:.1f} % within 1 m ({time.time() - t0:.0f} s)")
  if vo:
    lengths = evaluation.segment_lengths(float(metrics.trajectory_distances(gt)[-1]))
    K = _intrinsics(route)
    runs = [("ORB mono (GT scale, optimistic)",
             lambda: classical.orb_mono_vo(query_frames, K, classical.step_lengths(gt),
                                           axes=route.camera_se2))]
    if query.has_depth:
      depths = [query.load_depth_m(i) for i in range(len(query))]
      runs.append(("ORB RGB-D + PnP", lambda: classical.orb_rgbd_vo(query_frames, depths, K,
                                                                     axes=route.camera_se2)))
    for name, fn in runs:
      t0 = time.time()
      inc = np.asarray(fn(), np.float64)
      est = np.array(geometry.compose(gt[0], geometry.accumulate(inc)), np.float64)
      r = metrics.kitti_errors(gt, est, lengths=lengths)
      rows.append({"method": name, "task": "vo", "t_err_percent": r.t_err_percent,
                   "r_err_deg_per_m": r.r_err_deg_per_m, "ate_m": metrics.ate(gt, est),
                   "lengths_m": list(lengths), "time_s": time.time() - t0})
      say(f"{name}: t_err_percent {r.t_err_percent:.2f}, r_err_deg_per_m "
          f"{r.r_err_deg_per_m:.4f} ({time.time() - t0:.0f} s)")
  return {"route": os.fspath(route.root), "route_name": route.name, "run": run_name,
          "conditions": route.meta.get("query_conditions"), "rows": rows}


def main(argv=None) -> int:
  p = argparse.ArgumentParser(prog="python -m experiments.classical", description=__doc__,
                              formatter_class=argparse.RawDescriptionHelpFormatter)
  p.add_argument("--route", default="", help="route folder (default: the quick default route)")
  p.add_argument("--run", default="query_run")
  p.add_argument("--no-vo", action="store_true", help="place recognition only")
  p.add_argument("--json", default="", help="write the rows to this JSON file")
  args = p.parse_args(argv)
  try:
    from jtopo.data import route as route_lib
    if args.route:
      route = route_lib.Route.open(args.route)
    else:
      from experiments.configs import vonet
      from jtopo.data import vizdoom
      route = vizdoom.default_route(**dict(vonet.get_config("quick").route_kwargs))
    out = run(route, args.run, vo=not args.no_vo)
  except JtopoError as e:
    print(f"error: {e}", file=sys.stderr)
    return 2
  if args.json:
    os.makedirs(os.path.dirname(os.path.abspath(args.json)), exist_ok=True)
    with open(args.json, "w") as f:
      json.dump(out, f, indent=2)
  return 0


if __name__ == "__main__":
  sys.exit(main())
