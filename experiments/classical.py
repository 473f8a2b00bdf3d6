r"""The classical (no learning) baselines on a route's query run, as rows of the paper's tables:

  python -m experiments.classical [--route DIR] [--run query_run] [--json OUT] [--no-vo]
  python -m experiments.classical --route DIR --fuse-inputs OUT_DIR [--seed S] [--json OUT]

Place recognition against the mapping run (HOG nearest neighbour, SeqSLAM): a query frame is
placed at the pose of its matched mapping frame; accuracy within 1 m (Tables 3-4). Odometry:
monocular ORB + essential matrix with the step lengths of the ground truth (optimistic: scale
comes from the truth) and, on routes with depth, RGB-D ORB + PnP (metric); KITTI errors at
lengths scaled to the route (Tables 1-2). Without `--route` the default ViZDoom route of the
`quick` configs is used.

`--fuse-inputs OUT_DIR` writes the same methods' outputs for the query run as the files
`python -m experiments.fuse` reads (see `write_fusion_inputs`):
  nodes.csv            the route's topological map, node ids 0..K-1
  gt.csv               the query run's true poses (route CSV)
  vo_orb_rgbd.csv      ORB RGB-D + PnP odometry (routes with depth), absolute from the true start
  vo_orb_mono.csv      ORB mono odometry with the TRUE step lengths (optimistic)
  vo_truth_scale1.5.csv  the true increments with translation x1.5 and N(0, 0.01 rad) yaw noise
                       a frame (seeded by --seed): a VO whose steps are 50 % too long
  places_hog.csv       HOG distances to the nodes' key-frames as probabilities, top 5 a frame
  places_seqslam.csv   SeqSLAM scores of the nodes' places as probabilities, top 5 a frame
  places_hog_frames.csv  as places_hog.csv, a node's distance the smallest to the mapping
                       frames of its place (LocNet's class) instead of its key-frame's
  places_hog_pnp.csv   places_hog.csv as metric detections (routes with depth): each candidate
                       verified by ORB + PnP against its key-frame's depth; where at least
                       20 keypoints agree, the query's pose in the node's frame (x_m, y_m,
                       yaw_rad; empty where not verified)
  places_seqslam_pnp.csv  places_seqslam.csv verified in the same way
  places_hog_frames_pnp.csv  places_hog_frames.csv verified against the mapping frame of each
                       candidate's place that HOG matched best (it may face the other way than
                       the key-frame), the pose given in the node's frame
  inputs.json          what was written, the route, its conditions and the inputs' quality
"""

from __future__ import annotations

import argparse
import json
import os
import pathlib
import sys
import time

import numpy as np

from experiments import cli
from jtopo import atomic, geometry, metrics
from jtopo.errors import JtopoError


def run(route, run_name: str = "query_run", vo: bool = True, say=print) -> dict:
  from jtopo import localization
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
    K = localization.camera_intrinsics(route)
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
      row = metrics.error_row(gt, est, lengths)
      rows.append({"method": name, "task": "vo", **row, "lengths_m": list(lengths),
                   "time_s": time.time() - t0})
      say(f"{name}: t_err_percent {row['t_err_percent']:.2f}, r_err_deg_per_m "
          f"{row['r_err_deg_per_m']:.4f} ({time.time() - t0:.0f} s)")
  return {"route": os.fspath(route.root), "route_name": route.name, "run": run_name,
          "conditions": route.meta.get("query_conditions"), "rows": rows}


# --- fusion inputs --------------------------------------------------------------------------

TOP_K = 5
TRUTH_SCALE = 1.5
TRUTH_YAW_NOISE_RAD = 0.01
INPUTS_JSON = "inputs.json"
# Place recognisers of `places_<key>.csv` (see `_place_distances`).
PLACES = {"hog": "HOG", "seqslam": "SeqSLAM", "hog_frames": "HOG (all frames of a place)"}


def scaled_truth_increments(gt, scale: float = TRUTH_SCALE,
                            yaw_noise_rad: float = TRUTH_YAW_NOISE_RAD,
                            seed: int = 0) -> np.ndarray:
  """A synthetic failing VO: the true increments `[N-1, 3]` with the translation times `scale`
  and N(0, `yaw_noise_rad`) added to every step's yaw (seeded), as a learned VO whose steps
  are too long behaves."""
  inc = np.array(geometry.increments(np.asarray(gt, np.float64)), np.float64)
  inc[:, :2] *= scale
  inc[:, 2] += np.random.default_rng(seed).normal(0.0, yaw_noise_rad, len(inc))
  return inc


def _absolute(gt: np.ndarray, inc: np.ndarray) -> np.ndarray:
  """Increments chained from the true first pose `[N, 3]`."""
  return np.array(geometry.compose(gt[0], geometry.accumulate(inc)), np.float64)


def write_detections_csv(path, frames, nodes, probabilities):
  """`frame,node,probability`, `nodes`/`probabilities` `[N, k]` for the N `frames`."""
  from jtopo import topometric
  nodes = np.asarray(nodes)
  topometric.write_detections_csv(path, np.repeat(np.asarray(frames), nodes.shape[1]), nodes,
                                  probabilities)


VERIFIED_SUFFIX = "_pnp"
# The recognisers whose candidates `write_fusion_inputs` verifies (routes with depth).
VERIFIED_SOURCES = ("hog", "seqslam", "hog_frames")
# Those verified against the mapping frame of each candidate's place that the recogniser
# matched best, instead of the node's key-frame: a place the mapping run passed twice, in
# opposite directions, keeps one key-frame, but its frames face both ways.
FRAME_VERIFIED = ("hog_frames",)


def write_verified_places(route, out_dir, source: str = "hog", run_name: str = "query_run",
                          say=print) -> dict:
  """Geometric verification of `places_<source>.csv` in `out_dir`: `places_<source>_pnp.csv`.

  Every candidate node of every frame is verified by `jtopo.models.classical.
  orb_rgbd_relative_poses` against the node's key-frame (the mapping run needs depth). Returns
  the summary entry of the new file: the best node's accuracy within 1 m, the share of frames
  with a verified candidate, and the position and heading errors of the verified poses
  (`node ⊕ relative` against the truth: what the fusion is told).
  """
  from jtopo import localization, topometric
  from jtopo.data import keyframes

  query = route[run_name]
  t0 = time.time()
  src = os.path.join(os.fspath(out_dir), f"places_{source}.csv")
  det = topometric.read_detections_csv(src)
  topomap = keyframes.load_or_select(route)
  node_map = topometric.Nodes(np.arange(topomap.num_nodes), topomap.node_poses)
  fi, ni, p = topometric.inputs.resolve_detections(det, query.frames, node_map)
  n = len(query)
  top = int(np.max(np.bincount(fi, minlength=n))) if len(fi) else 1
  given, probs = topometric.placefilter.observations_from_detections(fi, ni, p, n, top)
  if source in FRAME_VERIFIED:
    cand, rel = _verify_against_best_frames(route, query, topomap, source, given)
  else:
    cand, rel, _ = localization.verify_candidates(route, query, topomap, given)
  # The tracked candidates the recogniser did not propose get probability 0 (the recogniser
  # said nothing of them); the fusion weighs a verified detection by the verification.
  proposed = (cand[:, :, None] == given[:, None, :]) & (given[:, None, :] >= 0)
  probs = np.where(proposed, probs[:, None, :], 0.0).max(-1)
  name = f"places_{source}{VERIFIED_SUFFIX}.csv"
  fi, j = np.nonzero(cand >= 0)
  topometric.write_detections_csv(os.path.join(os.fspath(out_dir), name),
                                  np.asarray(query.frames)[fi], cand[fi, j], probs[fi, j],
                                  rel[fi, j])
  gt = np.asarray(query.poses, np.float64)
  ok = np.isfinite(rel[..., 0]) & (cand >= 0)
  measured = geometry.compose_np(topomap.node_poses[np.maximum(cand, 0)],
                                 np.where(ok[..., None], rel, 0.0))[ok]
  truth = np.broadcast_to(gt[:, None], cand.shape + (3,))[ok]
  pos_err = np.linalg.norm(measured[:, :2] - truth[:, :2], axis=1)
  d_yaw = measured[:, 2] - truth[:, 2]
  yaw_err = np.degrees(np.abs(np.arctan2(np.sin(d_yaw), np.cos(d_yaw))))
  best = np.maximum(cand[:, 0], 0)
  acc = metrics.place_accuracy(topomap.node_poses[best, :2], gt[:, :2])
  entry = {"method": f"{PLACES.get(source, source)}, verified by ORB RGB-D PnP",
           "file": name, "accuracy_1m_percent": 100 * acc,
           "verified_frames_percent": 100 * float(np.mean(ok.any(1))),
           "verified_candidates": int(ok.sum()),
           "verified_error_m_median": float(np.median(pos_err)) if len(pos_err) else None,
           "verified_error_m_p90": float(np.percentile(pos_err, 90)) if len(pos_err) else None,
           "verified_over_2m_percent": 100 * float(np.mean(pos_err > 2)) if len(pos_err)
                                       else None,
           "verified_yaw_error_deg_median": float(np.median(yaw_err)) if len(yaw_err) else None,
           "time_s": time.time() - t0}
  say(f"{entry['method']}: {entry['verified_frames_percent']:.1f} % of frames verified, "
      f"position error median {entry['verified_error_m_median'] or float('nan'):.2f} m "
      f"({entry['time_s']:.0f} s)")
  return entry


def _place_distances(name, map_frames, query_frames, topomap, best_frames: bool = False):
  """`[Nq, K]` distances (lower is better) of every query frame to every node; with
  `best_frames` also `[Nq, K]` the mapping frame each distance is to.

  `hog`: the Euclidean HOG distance to the node's key-frame. `hog_frames`: the HOG distance to
  every mapping frame, a node's the smallest among the frames of its place (the mapping frames
  labelled with the node, as LocNet's class holds them). `seqslam`: SeqSLAM against the whole
  mapping run, whose dense frames are the sequence it is designed for (its slopes are in map
  frames per query frame), a node's score the best among the frames of its place.
  """
  from jtopo.models import classical

  if name == "hog":
    d = classical.hog_distances([map_frames[i] for i in topomap.node_frames], query_frames)
    return (d, np.broadcast_to(topomap.node_frames, d.shape)) if best_frames else d
  if name == "hog_frames":
    d = classical.hog_distances(map_frames, query_frames)
  else:
    d = classical.seqslam_scores(map_frames, query_frames)
  dist, best = topomap.best_in_place(d)
  return (dist, best) if best_frames else dist


def _verify_against_best_frames(route, query, topomap, source, candidates):
  """`jtopo.localization.verify_candidates` against the mapping frame of each candidate's
  place that `source` matched best: `(nodes, relative)`."""
  from jtopo import localization

  _, best = _place_distances(source, list(route.map_run.iter_rgb()), list(query.iter_rgb()),
                             topomap, best_frames=True)
  nodes, rel, _ = localization.verify_candidates(route, query, topomap, candidates,
                                                 best_frames=best)
  return nodes, rel


def write_fusion_inputs(route, out_dir, run_name: str = "query_run", vo: bool = True,
                        seed: int = 0, say=print) -> dict:
  """Writes the classical methods' outputs on `run_name` as `experiments.fuse` inputs.

  Files in `out_dir` (created; files of the same names are replaced, each atomically):
  `nodes.csv`, `gt.csv`, `vo_orb_rgbd.csv` (with depth), `vo_orb_mono.csv`,
  `vo_truth_scale1.5.csv`, `places_hog.csv`, `places_seqslam.csv`, `places_hog_frames.csv`
  and `inputs.json` (module docstring). Odometry files are absolute route CSVs starting at the true first
  pose, on the run's frames and timestamps. Place files hold the `TOP_K` most probable nodes
  of every frame, probabilities by `jtopo.models.classical.place_probabilities`.

  Returns:
    The `inputs.json` summary: files, route, conditions, the place accuracy within 1 m of each
    recogniser's best node and the KITTI errors of each odometry; `rows` as `run` gives them.
  """
  from jtopo import localization, poses, topometric
  from jtopo.data import keyframes
  from jtopo.models import classical
  from jtopo.train import evaluation

  out = os.fspath(out_dir)
  if os.path.exists(out) and not os.path.isdir(out):
    raise JtopoError(f"{out}: exists and is not a folder (--fuse-inputs needs a folder)")
  try:
    os.makedirs(out, exist_ok=True)
  except OSError as e:
    raise JtopoError(f"{out}: cannot create the folder ({e.strerror})") from None
  query = route[run_name]
  gt = np.asarray(query.poses, np.float64)
  if len(gt) < 2:
    raise JtopoError(f"{query.root}: run {run_name!r} has {len(gt)} frame(s); fusion needs 2")
  try:
    topomap = keyframes.load_or_select(route)
  except OSError as e:
    raise JtopoError(f"{route.root}: cannot write the topological map ({e.strerror})") from None
  frames, stamps = query.frames, query.trajectory.timestamps_s
  files, places, odometry, rows = [], {}, {}, []

  def put(name, write, *args):
    path = os.path.join(out, name)
    try:
      write(path, *args)
    except OSError as e:
      raise JtopoError(f"{path}: cannot write ({e.strerror})") from None
    files.append(name)

  put("nodes.csv", topometric.write_nodes_csv, topomap.node_poses)
  put("gt.csv", poses.write_route_csv, poses.RouteTrajectory(frames, stamps, gt))
  say(f"{len(topomap.node_poses)} nodes, {len(gt)} {run_name} frames -> {out}")

  map_frames = list(route.map_run.iter_rgb())
  query_frames = list(query.iter_rgb())
  for key, method in PLACES.items():
    t0 = time.time()
    nodes, probs = classical.place_probabilities(
        _place_distances(key, map_frames, query_frames, topomap), TOP_K)
    put(f"places_{key}.csv", write_detections_csv, frames, nodes, probs)
    acc = metrics.place_accuracy(topomap.node_poses[nodes[:, 0], :2], gt[:, :2])
    places[key] = {"method": method, "file": f"places_{key}.csv",
                   "accuracy_1m_percent": 100 * acc,
                   "top1_probability_median": float(np.median(probs[:, 0])),
                   "top5_probability_sum_median": float(np.median(probs.sum(1)))}
    rows.append({"method": f"{method} (best node)", "task": "place",
                 "accuracy_1m_percent": 100 * acc, "time_s": time.time() - t0})
    say(f"{method}: best node within 1 m on {100 * acc:.1f} % of frames "
        f"({time.time() - t0:.0f} s)")

  if vo:
    lengths = evaluation.segment_lengths(float(metrics.trajectory_distances(gt)[-1]))
    K = localization.camera_intrinsics(route)
    runs = []
    if query.has_depth:
      runs.append(("orb_rgbd", "ORB RGB-D + PnP", lambda: classical.orb_rgbd_vo(
          query_frames, [query.load_depth_m(i) for i in range(len(query))], K,
          axes=route.camera_se2)))
    runs.append(("orb_mono", "ORB mono (GT scale, optimistic)", lambda: classical.orb_mono_vo(
        query_frames, K, classical.step_lengths(gt), axes=route.camera_se2)))
    runs.append((f"truth_scale{TRUTH_SCALE:g}",
                 f"truth x{TRUTH_SCALE:g}, yaw noise {TRUTH_YAW_NOISE_RAD:g} rad (synthetic)",
                 lambda: scaled_truth_increments(gt, seed=seed)))
    for key, method, fn in runs:
      t0 = time.time()
      est = _absolute(gt, np.asarray(fn(), np.float64))
      put(f"vo_{key}.csv", poses.write_route_csv, poses.RouteTrajectory(frames, stamps, est))
      row = {"method": method, "task": "vo", **metrics.error_row(gt, est, lengths),
             "lengths_m": list(lengths)}
      odometry[key] = {"file": f"vo_{key}.csv", **row}
      rows.append({**row, "time_s": time.time() - t0})
      say(f"{method}: t_err_percent {row['t_err_percent']:.2f}, r_err_deg_per_m "
          f"{row['r_err_deg_per_m']:.4f}, ATE {row['ate_m']:.2f} m ({time.time() - t0:.0f} s)")

  for source in VERIFIED_SOURCES:
    if not (route.map_run.has_depth and source in places):
      continue
    key = f"{source}{VERIFIED_SUFFIX}"
    places[key] = write_verified_places(route, out, source, run_name, say=say)
    files.append(places[key]["file"])
    rows.append({"method": places[key]["method"], "task": "place",
                 "accuracy_1m_percent": places[key]["accuracy_1m_percent"],
                 "verified_frames_percent": places[key]["verified_frames_percent"],
                 "time_s": places[key]["time_s"]})

  summary = {
      "route": os.fspath(route.root), "route_name": route.name, "run": run_name,
      "conditions": route.meta.get("runs", {}).get(run_name, {}).get("conditions"),
      "map_conditions": route.meta.get("runs", {}).get("map_run", {}).get("conditions"),
      "renderer": route.meta.get("renderer"),
      "frames": len(gt), "nodes": int(topomap.num_nodes),
      "path_length_m": float(metrics.trajectory_distances(gt)[-1]),
      "files": [*files, INPUTS_JSON],
      "places": places, "odometry": odometry, "top_k": TOP_K, "seed": int(seed),
      "probabilities": "softmax over all nodes of -(d - d_min) / tau, tau = (median d - d_min)"
                       " / (2 ln K) per frame (jtopo.models.classical.place_probabilities)",
      "place_accuracy": "best node within 1 m of the true position",
      "rows": rows,
  }
  put(INPUTS_JSON, atomic.write_text, json.dumps(summary, indent=2) + "\n")
  return summary


def check_json_path(route, path) -> None:
  """Refuses a `--json` path that is one of the route's files (`route.json`, `topomap.json`,
  anything in a traversal's folder) or that cannot be written, before any work is done."""
  from experiments import trajectory_error
  from jtopo.data import keyframes
  from jtopo.data import route as route_lib
  from jtopo.errors import LocatedError

  real = pathlib.Path(os.path.realpath(path))
  root = pathlib.Path(os.path.realpath(route.root))
  own = {root / route_lib.ROUTE_JSON: "the route's route.json",
         root / keyframes.TOPOMAP_JSON: "the route's topological map"}
  if real in own:
    raise LocatedError(path, f"is {own[real]}; write the results to a file outside the route",
                       key="--json")
  for name in route.traversals:
    folder = root / name
    if real == folder or folder in real.parents:
      raise LocatedError(path, f"lies in the route's traversal {name}/; write the results to a "
                         "file outside the route", key="--json")
  trajectory_error.check_json_path(path, {})


def main(argv=None) -> int:
  p = argparse.ArgumentParser(prog="python -m experiments.classical", description=__doc__,
                              formatter_class=argparse.RawDescriptionHelpFormatter)
  p.add_argument("--route", default=None, type=cli.path,
                 help="route folder (default: the quick default route)")
  p.add_argument("--run", default="query_run")
  p.add_argument("--no-vo", action="store_true", help="place recognition only")
  p.add_argument("--json", default=None, type=cli.path, help="write the rows to this JSON file")
  p.add_argument("--fuse-inputs", default=None, type=cli.path, metavar="DIR",
                 help="write the run's odometry and place probabilities as experiments.fuse "
                      "inputs into DIR (see above; --json also gets their summary); "
                      "vo_orb_mono.csv takes its step lengths from the ground truth, so it "
                      "is optimistic")
  p.add_argument("--seed", type=int, default=0,
                 help="seed of the yaw noise of vo_truth_scale1.5.csv (--fuse-inputs)")
  args = p.parse_args(argv)
  try:
    from jtopo.data import route as route_lib
    if args.route:
      route = route_lib.Route.open(args.route)
    else:
      from experiments.configs import vonet
      from jtopo import sim
      route = sim.default_route(**dict(vonet.get_config("quick").route_kwargs))
    if args.json:
      check_json_path(route, args.json)
    if args.fuse_inputs:
      out = write_fusion_inputs(route, args.fuse_inputs, args.run, vo=not args.no_vo,
                                seed=args.seed)
    else:
      out = run(route, args.run, vo=not args.no_vo)
  except JtopoError as e:
    print(f"error: {e}", file=sys.stderr)
    return 2
  if args.json:
    os.makedirs(os.path.dirname(os.path.abspath(args.json)), exist_ok=True)
    atomic.write_text(args.json, json.dumps(out, indent=2) + "\n")
  return 0


if __name__ == "__main__":
  sys.exit(main())
