"""End to end: trained networks on a query run, topometric fusion, the paper's Table 5, figures.

`run_topometric(config, workdir)` is what `python -m experiments.topometric` calls:

1. the route (`config.route`, else the default ViZDoom route) and its topological map;
2. VONet, LocNet and the VO baselines, each trained by `jtopo.train.train_and_evaluate` in its
   own workdir under `config.networks_dir` (default `<workdir>/../networks`), or reused when that
   workdir already holds finished results for the same config: changing only fusion settings
   never retrains a network;
3. each VO method's query-run predictions (relative poses) fused with LocNet's place
   probabilities by `jtopo.topometric.fuse_offline` in the default mode and in the paper's
   literal procedure, and beside them the classical inputs: VONet with HOG places (HOG nearest
   neighbour over the mapping frames of each place), and ORB RGB-D odometry with HOG places (on
   routes with depth); with depth, LocNet's and HOG's candidates are also verified by ORB
   RGB-D PnP against the mapping frame of the candidate's place nearest in HOG (metric
   detections, the "verified" rows); every input is also written to
   `fuse_inputs_<run>/` in `experiments.fuse`'s formats, so the CLI can re-fuse it;
4. the KITTI error of the metric (VO only) and topometric trajectories at segment lengths
   scaled to the route, the improvement factor, the shares of frames within 1 m and 2 m of the
   truth, ATE, the matches used, `results.json` and the figures.

The query run starts at its ground-truth first pose in the map's frame (the paper's setting:
localization starts from a known place); after that only VO and place matches are used.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import os
import pathlib
import time

import ml_collections
import numpy as np

from jtopo import atomic, configs, geometry, metrics, plots, tables
from jtopo.errors import ConfigError, RouteError

VO_PREDICTIONS = "vo_predictions_{run}.csv"
PLACE_PROBABILITIES = "place_probabilities_{run}.npy"


def _config_key(config: ml_collections.ConfigDict) -> str:
  """A short digest of a network config: its workdir name, so a changed config retrains."""
  text = json.dumps(configs.to_dict(config), sort_keys=True)
  return hashlib.sha256(text.encode()).hexdigest()[:10]


def network_workdir(config, name: str, net_config) -> pathlib.Path:
  """Where the network `name` of a topometric run trains (or was trained)."""
  explicit = config.workdirs.get(name, "") if "workdirs" in config else ""
  if explicit:
    return pathlib.Path(explicit).absolute()
  return pathlib.Path(config.networks_dir).absolute() / f"{name}-{_config_key(net_config)}"


def train_or_load(net_config, workdir: pathlib.Path, say=print, explicit: bool = False) -> dict:
  """`results.json` of a finished run in `workdir`, else trains (resuming any checkpoint).

  A run is reused when its `config.json` equals `net_config`, or, for a workdir the user named
  (`explicit`), whenever it has finished: its own config then stands (a differing one is
  reported, not retrained).
  """
  res_path = workdir / "results.json"
  cfg_path = workdir / "config.json"
  if res_path.exists() and cfg_path.exists():
    stored = json.loads(cfg_path.read_text())
    wanted = configs.to_dict(net_config)
    if stored == wanted or explicit:
      if stored != wanted:
        diff = sorted(k for k in set(stored) | set(wanted) if stored.get(k) != wanted.get(k))
        say(f"reusing {workdir} ({net_config.method}) as given; its config differs in {diff}")
      else:
        say(f"reusing {workdir} ({net_config.method})")
      return json.loads(res_path.read_text())
  from jtopo.train import loop
  say(f"training {net_config.method} in {workdir}")
  return loop.train_and_evaluate(net_config, workdir)


def _read_vo_predictions(workdir: pathlib.Path, run: str, num_frames: int) -> np.ndarray:
  path = workdir / VO_PREDICTIONS.format(run=run)
  if not path.exists():
    raise RouteError(path, "missing: the VO run did not evaluate on this run")
  data = np.loadtxt(path, delimiter=",", skiprows=1, ndmin=2)
  if data.shape != (num_frames - 1, 5):
    raise RouteError(path, f"expected {num_frames - 1} rows of frame,dx,dy,sin,cos for a run of "
                     f"{num_frames} frames, got {data.shape}")
  return data[:, 1:]


def _vo_predictions(workdir: pathlib.Path, route, run: str, num_frames: int, *, mirror: bool,
                    say=print) -> np.ndarray:
  """A VO network's relative poses on `run`: those written by its training's evaluation, or
  with `mirror` its checkpoint re-evaluated with `jtopo.inference.mirror_averaged`."""
  if not mirror:
    return _read_vo_predictions(workdir, run, num_frames)
  from jtopo.train import reevaluation
  say(f"mirror-averaged predictions of {workdir} on {run}")
  out = reevaluation.evaluate_workdir(workdir, route=route.root, eval_run=run,
                                      mirror_average=True)
  return _read_vo_predictions(workdir, out["tag"], num_frames)


def _read_place_probs(workdir: pathlib.Path, run: str, num_frames: int,
                      num_nodes: int) -> np.ndarray:
  path = workdir / PLACE_PROBABILITIES.format(run=run)
  if not path.exists():
    raise RouteError(path, "missing: the place network did not evaluate on this run")
  probs = np.load(path)
  if probs.shape != (num_frames, num_nodes):
    raise RouteError(path, f"expected probabilities [{num_frames}, {num_nodes}] (frames x "
                     f"nodes of the topological map), got {list(probs.shape)}")
  return probs.astype(np.float64)


def fusion_params(config):
  from jtopo import topometric
  fields = {f.name for f in dataclasses.fields(topometric.FusionParams)}
  kw = dict(config.fusion)
  unknown = sorted(set(kw) - fields)
  if unknown:
    raise ConfigError(None, f"unknown fusion parameter(s) {unknown}; known: {sorted(fields)}",
                      key="fusion")
  try:
    return topometric.FusionParams(**kw).validate()
  except ValueError as e:
    # validate's message starts with the field: `delta: must be in [0, 1], got -1`.
    field, sep, reason = str(e).partition(": ")
    if sep and field in fields:
      raise ConfigError(None, reason, key=f"fusion.{field}") from None
    raise ConfigError(None, str(e), key="fusion") from None


def check_config(config: ml_collections.ConfigDict) -> None:
  """Checks what `run_topometric` checks before any work: the fusion parameters and each
  network's config (`ConfigError` naming the key)."""
  from jtopo.train import checks

  fusion_params(config)
  nets = {"vonet": config.vonet, "locnet": config.locnet}
  for name in config.vo_baselines:
    if name not in config.baseline_configs:
      raise ConfigError(None, f"no config for the VO baseline {name!r}", key="vo_baselines")
    nets[f"baseline_configs.{name}"] = config.baseline_configs[name]
  for name, net in nets.items():
    try:
      checks.check_config(net)
    except ConfigError as e:
      raise ConfigError(e.path, e.reason, key=f"{name}.{e.key}" if e.key else name) from None


def _row(name: str, gt, est, lengths) -> dict:
  err = np.linalg.norm(est[:, :2] - gt[:, :2], axis=1)
  return {"method": name, "max_error_m": float(np.max(err)),
          **metrics.error_row(gt, est, lengths, within_m=(1, 2), segments=True)}


def format_table5(rows: list[dict]) -> str:
  """The paper's Table 5: metric (VO) vs topometric, with the localization shares and ATE."""
  header = ["inputs", "metric t %", "r deg/m", "topo t %", "r deg/m", "improv. x", "<=1 m %",
            "<=2 m %", "ATE m", "matches", "paper t %"]
  cells = []
  for r in rows:
    m, t = r["metric"], r["topometric"]
    cells.append([r["method"], f"{m['t_err_percent']:.2f}", f"{m['r_err_deg_per_m']:.3f}",
                  f"{t['t_err_percent']:.2f}", f"{t['r_err_deg_per_m']:.3f}",
                  f"{r['improvement_t']:.2f}", f"{t['within_1m_percent']:.1f}",
                  f"{t['within_2m_percent']:.1f}", f"{t['ate_m']:.2f}", r["accepted_matches"],
                  f"{r['paper_mode']['t_err_percent']:.2f}"])
  return tables.format_table(header, cells, align="<" + ">" * 10, sep=" ", rule=True,
                             min_widths=(22, 10, 8, 9, 8, 9, 8, 8, 7, 8, 9))


def _fuse_row(label, gt, origin, inc, nodes, params, lengths, *, place_probs=None,
              detections=None) -> tuple[dict, dict]:
  """One Table 5 row: the VO `inc` fused with places in both modes; (row, trajectories)."""
  from jtopo import topometric
  vo = geometry.accumulate_np(inc, origin)
  kw = dict(place_probs=place_probs, detections=detections, origin=origin)
  fused = topometric.fuse_offline(inc, nodes, params=params, mode="default", **kw)
  paper = topometric.fuse_offline(inc, nodes, params=params, mode="paper", **kw)
  row = {"method": label, "metric": _row("metric", gt, vo, lengths),
         "topometric": _row("topometric", gt, fused.poses, lengths),
         "paper_mode": _row("paper mode", gt, paper.poses, lengths),
         "accepted_matches": int(np.sum(fused.accepted)),
         "accepted_matches_paper_mode": int(np.sum(paper.accepted)),
         "num_frames": int(len(gt))}
  row["improvement_t"] = row["metric"]["t_err_percent"] / max(
      row["topometric"]["t_err_percent"], 1e-12)
  row["improvement_r"] = row["metric"]["r_err_deg_per_m"] / max(
      row["topometric"]["r_err_deg_per_m"], 1e-12)
  accepted = np.nonzero(fused.accepted)[0]
  return row, {"metric": vo, "topometric": fused.poses, "paper": paper.poses,
               "accepted": accepted}


def write_fuse_inputs(folder, run, vo_poses: dict, node_poses, place_probs: dict,
                      top_k: int = 8, verified: dict | None = None) -> list[str]:
  """Writes a run's fusion inputs in `experiments.fuse`'s formats, so the CLI can re-fuse them.

  `vo_<name>.csv` (absolute route CSVs), `places_<name>.csv` (the `top_k` most probable nodes
  of every frame), `places_<name>_pnp.csv` for the metric detections `verified[name]`
  (`verified_detections`), `nodes.csv` and `gt.csv`. Returns the file names.
  """
  from jtopo import poses as poses_lib
  from jtopo import topometric
  folder = pathlib.Path(folder)
  folder.mkdir(parents=True, exist_ok=True)
  frames, stamps = np.asarray(run.frames), np.asarray(run.trajectory.timestamps_s)
  names = ["nodes.csv"]
  topometric.write_nodes_csv(folder / "nodes.csv", node_poses)
  for name, p in {"gt": np.asarray(run.poses, np.float64), **vo_poses}.items():
    fname = "gt.csv" if name == "gt" else f"vo_{name}.csv"
    poses_lib.write_route_csv(folder / fname, poses_lib.RouteTrajectory(frames, stamps, p))
    names.append(fname)
  for name, probs in place_probs.items():
    k = min(top_k, probs.shape[1])
    idx = np.argsort(-probs, axis=1, kind="stable")[:, :k]
    fi, j = np.nonzero(np.take_along_axis(probs, idx, 1) > 0)
    ni = idx[fi, j]
    topometric.write_detections_csv(folder / f"places_{name}.csv", frames[fi], ni,
                                    probs[fi, ni])
    names.append(f"places_{name}.csv")
  for name, (fi, ni, p, rel) in (verified or {}).items():
    topometric.write_detections_csv(folder / f"places_{name}_pnp.csv", frames[fi], ni, p, rel)
    names.append(f"places_{name}_pnp.csv")
  return names


def camera_intrinsics(route) -> tuple[float, float, float, float]:
  """`(fx, fy, cx, cy)` of a route's camera, for the ORB methods."""
  k = route.intrinsics
  if not k:
    raise RouteError(os.path.join(os.fspath(route.root), "route.json"),
                     "no camera intrinsics; the ORB methods need fx, fy, cx, cy")
  return (k["fx"], k["fy"], k["cx"], k["cy"])


def verify_candidates(route, run, topomap, candidates, best_frames=None):
  """`jtopo.models.classical.orb_rgbd_relative_poses` of `run`'s frames against the key-frames
  of `topomap` (the mapping run's frames and depth): `(candidates, relative, inliers)` for the
  candidate node indices `[N, M]` (-1: none), `relative` the query's pose in the node's frame.

  With `best_frames` `[N, K]` (a mapping frame of each node's place for each frame, e.g. the
  second output of `TopologicalMap.best_in_place`) each candidate is verified against that
  frame instead (the frame a recogniser matched best: where the mapping run passed a place
  twice, in opposite directions, its frames face both ways but its key-frame one), tracking
  the mapping frames after the best verified one, each tracked frame a candidate of the node
  it is labelled with. Each node is then a frame's candidate once, in its first column,
  holding the pose measured against the nearest mapping frame.
  """
  from jtopo.models import classical
  map_run = route.map_run
  if not map_run.has_depth:
    raise RouteError(route.root, "the mapping run has no depth; verification needs it")
  map_frames = list(map_run.iter_rgb())
  K = camera_intrinsics(route)
  if best_frames is None:
    return classical.orb_rgbd_relative_poses(
        list(run.iter_rgb()), [map_frames[i] for i in topomap.node_frames],
        [map_run.load_depth_m(i) for i in topomap.node_frames], candidates, K,
        axes=route.camera_se2)
  candidates = np.asarray(candidates, np.int64)
  ref = np.where(candidates >= 0,
                 np.take_along_axis(best_frames, np.maximum(candidates, 0), 1), -1)
  ref, rel, inliers = classical.orb_rgbd_relative_poses(
      list(run.iter_rgb()), map_frames, _Depths(map_run), ref, K, axes=route.camera_se2)
  nodes = np.where(ref >= 0, np.asarray(topomap.labels["map_run"])[np.maximum(ref, 0)], -1)
  nodes[:, :candidates.shape[1]] = candidates
  measured = geometry.compose_np(np.asarray(map_run.poses, np.float64)[np.maximum(ref, 0)], rel)
  rel_node = geometry.between_np(topomap.node_poses[np.maximum(nodes, 0)], measured)
  offset = np.where(np.isfinite(rel[..., 0]), np.hypot(rel[..., 0], rel[..., 1]), np.inf)
  for i, j in zip(*np.nonzero(nodes >= 0)):
    same = np.flatnonzero(nodes[i] == nodes[i, j])
    if nodes[i, j] >= 0 and len(same) > 1 and same[0] == j:
      k = same[np.argmin(offset[i, same])]
      rel_node[i, j], inliers[i, j] = rel_node[i, k], inliers[i, k]
      nodes[i, same[1:]] = -1
  rel_node[nodes < 0] = np.nan
  inliers[nodes < 0] = 0
  return nodes, rel_node, inliers


class _Depths:
  """A traversal's depth maps as a sequence, each read when asked for."""

  def __init__(self, traversal):
    self.traversal = traversal

  def __len__(self):
    return len(self.traversal)

  def __getitem__(self, i):
    return self.traversal.load_depth_m(int(i))


def verified_detections(route, run, topomap, probs, top_k: int = 5, say=print,
                        best_frames=None):
  """Metric detections of `run`: each frame's `top_k` most probable nodes of `probs` `[N, K]`
  verified by ORB RGB-D PnP against the nodes' key-frames, or with `best_frames` `[N, K]`
  against that mapping frame of each node's place (`verify_candidates`), with its tracking;
  `(frame_index, node_index, probabilities, relative)` for `fuse_offline`."""
  t0 = time.time()
  k = min(top_k, probs.shape[1])
  cand = np.argsort(-probs, axis=1, kind="stable")[:, :k]
  cand = np.where(np.take_along_axis(probs, cand, 1) > 0, cand, -1)
  cand, rel, _ = verify_candidates(route, run, topomap, cand, best_frames=best_frames)
  fi, j = np.nonzero(cand >= 0)
  ni = cand[fi, j]
  say(f"verified {100 * np.mean(np.isfinite(rel[..., 0]).any(1)):.1f} % of the frames "
      f"({time.time() - t0:.0f} s)")
  return fi, ni, probs[fi, ni], rel[fi, j]


def _classical_inputs(route, run, topomap, say):
  """HOG place probabilities `[N, K]` (top 5 a frame), the mapping frame of each node's place
  nearest in HOG `[N, K]`, and ORB RGB-D increments (None without depth) of `run`, from
  `jtopo.models.classical`. A node's HOG distance is the smallest to the mapping frames of its
  place (LocNet's class), not only to its key-frame."""
  from jtopo.models import classical
  map_frames = list(route.map_run.iter_rgb())
  query_frames = list(run.iter_rgb())
  t0 = time.time()
  d, best = topomap.best_in_place(classical.hog_distances(map_frames, query_frames))
  nodes, p = classical.place_probabilities(d, 5)
  probs = np.zeros((len(run), topomap.num_nodes))
  np.put_along_axis(probs, nodes, p, axis=1)
  say(f"HOG place probabilities ({time.time() - t0:.0f} s)")
  inc = None
  if run.has_depth and route.intrinsics:
    t0 = time.time()
    inc = np.asarray(classical.orb_rgbd_vo(
        query_frames, [run.load_depth_m(i) for i in range(len(run))], camera_intrinsics(route),
        axes=route.camera_se2), np.float64)
    say(f"ORB RGB-D odometry ({time.time() - t0:.0f} s)")
  return probs, best, inc


def run_topometric(config: ml_collections.ConfigDict, workdir, say=print) -> dict:
  """Trains or loads the networks, fuses, writes `results.json` and figures; returns results."""
  from jtopo.data import keyframes
  from jtopo.train import input_pipeline
  from jtopo.train import workdir as workdir_lib

  t0 = time.time()
  check_config(config)  # every network's config, before the first one trains
  workdir = workdir_lib.prepare(workdir)
  if not config.networks_dir:
    config.networks_dir = os.fspath(workdir.parent / "networks")
  configs.write_json(config, workdir / "config.json")
  params = fusion_params(config)

  vo_names = ["vonet"] + list(config.vo_baselines)
  nets = {"vonet": config.vonet, "locnet": config.locnet}
  for name in config.vo_baselines:
    if name not in config.baseline_configs:
      raise ConfigError(None, f"no config for the VO baseline {name!r}", key="vo_baselines")
    nets[name] = config.baseline_configs[name]
  # Every network sees the same route.
  route = input_pipeline.resolve_route(config.vonet)
  for net in nets.values():
    net.route = os.fspath(route.root)

  net_results, net_dirs = {}, {}
  for name, net in nets.items():
    net_dirs[name] = network_workdir(config, name, net)
    explicit = bool(config.workdirs.get(name, "")) if "workdirs" in config else False
    net_results[name] = train_or_load(net, net_dirs[name], say, explicit=explicit)
    used = net_results[name].get("route")
    if used and os.path.realpath(used) != os.path.realpath(route.root):
      raise ConfigError(None, f"{net_dirs[name]} was trained on the route {used}, not "
                        f"{route.root}", key=f"workdirs.{name}")

  run = route[config.vonet.eval_run]
  gt = np.asarray(run.poses, np.float64)
  n = len(gt)
  topomap = keyframes.TopologicalMap.load(route)
  probs = _read_place_probs(net_dirs["locnet"], run.name, n, topomap.num_nodes)
  lengths = tuple(config.eval_lengths_m) or _lengths(gt)

  origin = gt[0]
  hog_probs, hog_frames, orb_inc = _classical_inputs(route, run, topomap, say)
  rows, trajectories = [], {}
  vo_inc = {}
  mirror = bool(config.get("vo_mirror_average", False))
  for name in vo_names:
    pred = _vo_predictions(net_dirs[name], route, run.name, n, mirror=mirror, say=say)
    vo_inc[name] = np.asarray(geometry.euler6_decode(pred.astype(np.float32)), np.float64)
  # The paper's pairing first: each learned VO with LocNet; then the classical inputs.
  pairs = [(f"{nets[name].method} + LocNet", name, vo_inc[name], probs) for name in vo_names]
  pairs.append((f"{nets['vonet'].method} + HOG", "vonet+hog", vo_inc["vonet"], hog_probs))
  if orb_inc is not None:
    pairs.append(("ORB RGB-D + HOG", "orb_rgbd+hog", orb_inc, hog_probs))
    pairs.append(("ORB RGB-D + LocNet", "orb_rgbd+locnet", orb_inc, probs))
  for label, key, inc, places in pairs:
    row, traj = _fuse_row(label, gt, origin, inc, topomap.node_poses, params, lengths,
                          place_probs=places)
    rows.append(row)
    trajectories[key] = traj
  # Metric detections: the place candidates verified against the depth of the mapping frame of
  # each candidate's place nearest in HOG.
  verified = {}
  if route.intrinsics and route.map_run.has_depth and config.verify_places:
    say("LocNet's candidates:")
    verified["locnet"] = verified_detections(route, run, topomap, probs, say=say,
                                             best_frames=hog_frames)
    say("HOG's candidates:")
    verified["hog"] = verified_detections(route, run, topomap, hog_probs, say=say,
                                          best_frames=hog_frames)
    more = [(f"{nets[name].method} + LocNet, verified", f"{name}+locnet_pnp", vo_inc[name],
             verified["locnet"]) for name in vo_names]
    if orb_inc is not None:
      more.append(("ORB RGB-D + HOG, verified", "orb_rgbd+hog_pnp", orb_inc, verified["hog"]))
    for label, key, inc, det in more:
      row, traj = _fuse_row(label, gt, origin, inc, topomap.node_poses, params, lengths,
                            detections=det)
      rows.append(row)
      trajectories[key] = traj
  vo_abs = {name: geometry.accumulate_np(inc, origin) for name, inc in vo_inc.items()}
  if orb_inc is not None:
    vo_abs["orb_rgbd"] = geometry.accumulate_np(orb_inc, origin)
  fuse_dir = workdir / f"fuse_inputs_{run.name}"
  write_fuse_inputs(fuse_dir, run, vo_abs, topomap.node_poses,
                    {"locnet": probs, "hog": hog_probs}, verified=verified)
  v = trajectories["vonet"]
  accepted = v["accepted"]
  _save_csv(workdir / f"topometric_{run.name}.csv", run.frames, run.trajectory.timestamps_s,
            v["topometric"])

  figs = {}
  figs["trajectories"] = plots.plot_trajectories(
      workdir / "trajectories.png", gt, {"VO": v["metric"], "topometric": v["topometric"]},
      keyframes=topomap.node_poses, matches=v["topometric"][accepted],
      title=f"{route.name}: {run.name} (VONet + LocNet)")
  figs["error_vs_distance"] = plots.plot_error_vs_distance(
      workdir / "error_vs_distance.png", gt,
      {"VO": v["metric"], "topometric": v["topometric"], "paper mode": v["paper"]},
      keyframe_frames=accepted, title="position error: bounded between accepted key-frames")

  place = net_results["locnet"]
  results = {
      "route": os.fspath(route.root), "route_name": route.name, "run": run.name,
      "num_frames": n, "path_length_m": float(metrics.trajectory_distances(gt)[-1]),
      "lengths_m": list(lengths), "num_nodes": int(topomap.num_nodes),
      "fusion": dict(config.fusion), "table5": rows, "vo_mirror_average": mirror,
      "locnet_accuracy_1m_percent": place.get("accuracy_1m_percent"),
      "networks": {k: os.fspath(d) for k, d in net_dirs.items()},
      "fuse_inputs": os.fspath(fuse_dir),
      "figures": figs, "wall_time_s": time.time() - t0,
  }
  # Headline numbers (VONet + LocNet) at the top level, for sweep tables.
  head = rows[0]
  results.update(
      t_err_percent_metric=head["metric"]["t_err_percent"],
      r_err_deg_per_m_metric=head["metric"]["r_err_deg_per_m"],
      t_err_percent_topometric=head["topometric"]["t_err_percent"],
      r_err_deg_per_m_topometric=head["topometric"]["r_err_deg_per_m"],
      t_err_percent_paper_mode=head["paper_mode"]["t_err_percent"],
      improvement_t=head["improvement_t"], accepted_matches=head["accepted_matches"])
  atomic.write_text(workdir / "results.json",
                    json.dumps(results, indent=2, sort_keys=True, default=float) + "\n")
  say(f"\nTable 5 ({route.name}, {run.name}, {results['path_length_m']:.0f} m, lengths "
      f"{', '.join(f'{x:g}' for x in lengths)} m; LocNet accuracy within 1 m: "
      f"{place.get('accuracy_1m_percent', float('nan')):.1f} %"
      f"{'; learned VO mirror-averaged' if mirror else ''})")
  say(format_table5(rows))
  say(f"\nwrote {workdir / 'results.json'}, {figs['trajectories']}, {figs['error_vs_distance']}")
  return results


def _lengths(gt) -> tuple[float, ...]:
  from jtopo.train import evaluation
  return evaluation.segment_lengths(float(metrics.trajectory_distances(gt)[-1]))


def _save_csv(path, frames, stamps, poses):
  from jtopo import poses as poses_lib
  poses_lib.write_route_csv(path, poses_lib.RouteTrajectory(np.asarray(frames), np.asarray(
      stamps), np.asarray(poses)))
