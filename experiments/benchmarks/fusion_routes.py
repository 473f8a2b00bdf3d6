"""Topometric fusion on rendered ViZDoom routes, with the classical methods' real outputs.

    python -m experiments.benchmarks.fusion_routes [--maps freedoom1:E1M6 ...] \\
        [--conditions clean both] [--workdir DIR] [--json OUT] [--frames N] [--quick]

For every map and query condition it renders a route (128x96, depth, seed 0, one loop of the
map; `--frames N` shortens the mapping run to N frames), writes its fusion inputs with
`python -m experiments.classical --fuse-inputs` (`experiments.classical.write_fusion_inputs`),
and fuses every odometry (ORB RGB-D, true steps x1.5 with yaw noise) with every place
recogniser (HOG against the nodes' key-frames; as extras SeqSLAM, HOG against all mapping
frames of a node's place, `hog_pnp` and `seqslam_pnp`, HOG's and SeqSLAM's candidates verified
by ORB RGB-D PnP against their key-frames (metric detections), `hog_frames_pnp`, HOG's
candidates against all mapping frames verified against the frame of each place it matched
best, and `oracle`, the node nearest
the true position: the bound of any recogniser of these key-frames) by
`experiments.fuse.fuse_files` in the default and the paper mode, with the default parameters
(no per-route tuning). The table and the JSON give, per row: the odometry's KITTI errors, each
mode's fused KITTI errors, the improvement (VO t % over fused t %), the share of frames within
1 m and 2 m of the truth, the ATE and the matches used. KITTI errors are at segment lengths
scaled to the route (`jtopo.train.evaluation.segment_lengths` of its path length, as Table 5),
the ATE is `jtopo.metrics.ate` without alignment.

The work folder holds `routes/<wad>_<map>_<condition>` (the rendered routes),
`fusion_workloads/<...>` (the inputs, complete when `READY` is there) and `fused/<...>` (the
fused trajectories); both of the first two are reused when present, so `--workdir /work` fuses
the workloads rendered there. The default maps are the ones to tune on; `--maps
freedoom2:MAP02 freedoom1:E1M5` (`HELD_OUT_MAPS`) check the result. Bad input (an unknown
map, a malformed `--maps` entry, bad fusion inputs) is one line `error: ...` and exit
status 2.
"""

from __future__ import annotations

import argparse
import json
import os
import pathlib
import shutil
import sys
import tempfile

import numpy as np

from experiments.benchmarks import common
from jtopo import atomic
from jtopo.errors import ConfigError, JtopoError

DEFAULT_MAPS = ("freedoom1:E1M6", "freedoom1:E1M9", "freedoom2:MAP29")
# Maps to check the default parameters on, never to tune them on.
HELD_OUT_MAPS = ("freedoom2:MAP02", "freedoom1:E1M5")
CONDITIONS = ("clean", "both")
ODOMETRY = {"orb_rgbd": "ORB RGB-D", "truth_scale1.5": "truth x1.5"}
PLACES = {"hog": "HOG against the key-frames",
          "hog_pnp": "HOG, each candidate verified by ORB RGB-D PnP against its key-frame "
                     "(metric detections: the query's pose where verified)",
          "seqslam": "SeqSLAM",
          "seqslam_pnp": "SeqSLAM, each candidate verified as hog_pnp's",
          "hog_frames": "HOG against all frames of a place",
          "hog_frames_pnp": "HOG against all frames of a place, each candidate verified by ORB "
                            "RGB-D PnP against the frame of its place HOG matched best",
          "oracle": "the node nearest the true position (a perfect recogniser)"}
ORACLE_PROBABILITY = 0.9
MODES = ("default", "paper")
SIZE = (128, 96)
# --quick: one map, a short stretch of it, the clean query run, HOG only.
QUICK = {"maps": ("freedoom1:E1M6",), "conditions": ("clean",), "frames": 120,
         "places": ("hog",)}
READY = "READY"


def parse_map(text: str) -> tuple[str, str]:
  """`"freedoom1:E1M6"` -> `("freedoom1", "E1M6")`."""
  wad, sep, name = text.partition(":")
  if not sep or not wad or not name:
    raise ConfigError(None, f"{text!r} is not WAD:MAP (e.g. freedoom1:E1M6)", key="--maps")
  return wad, name.upper()


def workload_key(wad: str, map_name: str, condition: str, frames: int | None = None) -> str:
  """The folder name of one route and its inputs: `<wad>_<map>_<condition>[_f<frames>]`."""
  return f"{wad}_{map_name}_{condition}" + (f"_f{frames}" if frames else "")


def ensure_route(path: pathlib.Path, wad: str, map_name: str, condition: str,
                 frames: int | None = None):
  """Opens the route at `path`, rendering it first (into a temporary folder renamed into
  place, so a crash never leaves half a route) when it is not there."""
  from jtopo.data import route as route_lib
  from jtopo import sim

  if (path / route_lib.ROUTE_JSON).exists():
    return route_lib.Route.open(path)
  path.parent.mkdir(parents=True, exist_ok=True)
  tmp = pathlib.Path(tempfile.mkdtemp(prefix=f".{path.name}-", dir=path.parent))
  try:
    sim.make_route(tmp / "route", wad=wad, map_name=map_name, frames=frames, size=SIZE,
                   depth=True, seed=0, query_conditions=condition, progress=False)
    os.rename(tmp / "route", path)
  finally:
    shutil.rmtree(tmp, ignore_errors=True)
  return route_lib.Route.open(path)


def ensure_inputs(inputs_dir: pathlib.Path, route_dir: pathlib.Path, wad: str, map_name: str,
                  condition: str, frames: int | None = None, say=print) -> dict:
  """The `inputs.json` summary of a complete inputs folder, writing the inputs when `READY`
  is missing (rendering the route when that is missing too)."""
  from experiments import classical

  if not (inputs_dir / READY).exists():
    route = ensure_route(route_dir, wad, map_name, condition, frames)
    classical.write_fusion_inputs(route, inputs_dir, say=say)
    (inputs_dir / READY).touch()
  summary = json.loads((inputs_dir / classical.INPUTS_JSON).read_text())
  for source in classical.VERIFIED_SOURCES:
    key = f"{source}{classical.VERIFIED_SUFFIX}"
    if key in summary["places"] or source not in summary["places"]:
      continue
    # A workload written before these verified detections.
    route = ensure_route(route_dir, wad, map_name, condition, frames)
    if route.map_run.has_depth:
      summary["places"][key] = classical.write_verified_places(route, inputs_dir, source,
                                                               say=say)
      atomic.write_text(inputs_dir / classical.INPUTS_JSON,
                        json.dumps(summary, indent=2) + "\n")
  return summary


def _ratio(vo_t: float, fused_t: float) -> float:
  """VO t % over fused t %: inf for a perfect fusion, NaN where a route has no segment."""
  if fused_t == 0:
    return float("inf") if vo_t > 0 else float("nan")
  return vo_t / fused_t


def write_oracle_places(path: pathlib.Path, frames, node_ids, nearest) -> pathlib.Path:
  """Writes `path`: for every frame, its nearest node (`node_ids[nearest]`) with probability
  `ORACLE_PROBABILITY`. The fusion of these detections bounds what any recogniser of these
  key-frames can give (its node may still face the other way, and lies up to half a spacing
  along the route and the query's lateral offset across it)."""
  from experiments import classical

  path.parent.mkdir(parents=True, exist_ok=True)
  classical.write_detections_csv(path, frames, np.asarray(node_ids)[nearest][:, None],
                                 np.full((len(frames), 1), ORACLE_PROBABILITY))
  return path


def evaluate_workload(inputs_dir, fused_dir, odometry=tuple(ODOMETRY), places=tuple(PLACES),
                      modes=MODES, params=None) -> list[dict]:
  """Fuses every odometry x places of one inputs folder in every mode; one row each.

  `params` (`FusionParams`, the defaults if None) is used by every mode.

  Row fields: `odometry`, `places`, `frames`, `nodes`, `nodes_within_1m_percent` (frames
  with a node within 1 m: a perfect recogniser's accuracy), `path_length_m`, `lengths_m`,
  `vo_<metric>`, and per mode `<mode>_<metric>`, `<mode>_improvement` (VO t % / fused t %)
  and `<mode>_matches_used`; a metric is `t_err_percent`, `r_err_deg_per_m`, `ate_m`,
  `within_1m_percent` or `within_2m_percent`.
  """
  from scipy import spatial

  from experiments import fuse
  from jtopo import metrics, poses, topometric
  from jtopo.train import evaluation

  inputs_dir, fused_dir = pathlib.Path(inputs_dir), pathlib.Path(fused_dir)
  fused_dir.mkdir(parents=True, exist_ok=True)
  gt_file = poses.read_route_csv(inputs_dir / "gt.csv")
  nodes_file = topometric.read_nodes_csv(inputs_dir / "nodes.csv")
  gt, nodes = gt_file.poses, nodes_file.poses
  path_length_m = float(metrics.trajectory_distances(gt)[-1])
  lengths = evaluation.segment_lengths(path_length_m)
  # What a perfect place recogniser reaches: the share of frames with a node within 1 m.
  nearest_m, nearest = spatial.cKDTree(nodes[:, :2]).query(gt[:, :2])
  coverage = 100.0 * float(np.mean(nearest_m <= 1.0))
  oracle_path = fused_dir / "places_oracle.csv"
  if "oracle" in places:
    write_oracle_places(oracle_path, gt_file.frames, nodes_file.ids, nearest)
  rows = []
  for odo in odometry:
    vo_path = inputs_dir / f"vo_{odo}.csv"
    if not vo_path.exists():
      continue  # no ORB RGB-D on a route without depth
    vo = metrics.error_row(gt, poses.read_route_csv(vo_path).poses, lengths, within_m=(1, 2))
    for place in places:
      places_path = oracle_path if place == "oracle" else inputs_dir / f"places_{place}.csv"
      if not places_path.exists():
        continue  # an inputs folder without this recogniser's file
      row = {"odometry": odo, "places": place, "frames": len(gt), "nodes": len(nodes),
             "nodes_within_1m_percent": coverage, "path_length_m": path_length_m,
             "lengths_m": list(lengths)}
      row.update({f"vo_{k}": v for k, v in vo.items()})
      for mode in modes:
        out = fused_dir / f"{odo}_{place}_{mode}.csv"
        result = fuse.fuse_files(vo_path, inputs_dir / "nodes.csv", places_path, out,
                                 mode=mode, params=params or topometric.FusionParams())
        fused = metrics.error_row(gt, poses.read_route_csv(out).poses, lengths,
                                       within_m=(1, 2))
        row.update({f"{mode}_{k}": v for k, v in fused.items()})
        row[f"{mode}_improvement"] = _ratio(vo["t_err_percent"], fused["t_err_percent"])
        row[f"{mode}_matches_used"] = int(np.asarray(result.accepted).sum())
      rows.append(row)
  return rows


def run(maps, conditions, workdir, frames=None, odometry=tuple(ODOMETRY),
        places=tuple(PLACES), say=print, params=None) -> dict:
  """Every row of the benchmark, and each workload's `inputs.json` summary."""
  workdir = pathlib.Path(workdir)
  rows, inputs = [], {}
  for wad, map_name in maps:
    for cond in conditions:
      key = workload_key(wad, map_name, cond, frames)
      say(f"== {key}")
      summary = ensure_inputs(workdir / "fusion_workloads" / key, workdir / "routes" / key,
                              wad, map_name, cond, frames, say=say)
      inputs[key] = summary
      for row in evaluate_workload(workdir / "fusion_workloads" / key, workdir / "fused" / key,
                                   odometry, places, params=params):
        if row["places"] == "oracle":
          place_acc = row["nodes_within_1m_percent"]
        else:
          place_acc = summary["places"][row["places"]]["accuracy_1m_percent"]
        rows.append({"map": f"{wad}:{map_name}", "condition": cond,
                     "place_accuracy_1m_percent": place_acc, **row})
  return {"rows": rows, "inputs": inputs}


COLUMNS = [("map", "map", "s"), ("condition", "query", "s"), ("odometry", "odometry", "s"),
           ("places", "places", "s"), ("place_accuracy_1m_percent", "places 1m %", ".1f"),
           ("vo_t_err_percent", "VO t %", ".2f"), ("vo_r_err_deg_per_m", "VO r deg/m", ".4f"),
           ("vo_ate_m", "VO ATE m", ".2f")]
for _mode in MODES:
  COLUMNS += [(f"{_mode}_t_err_percent", f"{_mode} t %", ".2f"),
              (f"{_mode}_r_err_deg_per_m", f"{_mode} r deg/m", ".4f"),
              (f"{_mode}_improvement", f"{_mode} x", ".2f"),
              (f"{_mode}_within_1m_percent", f"{_mode} 1m %", ".1f"),
              (f"{_mode}_within_2m_percent", f"{_mode} 2m %", ".1f"),
              (f"{_mode}_ate_m", f"{_mode} ATE m", ".2f"),
              (f"{_mode}_matches_used", f"{_mode} used", "d")]


def main(argv=None) -> int:
  p = argparse.ArgumentParser(prog="python -m experiments.benchmarks.fusion_routes",
                              description=__doc__.split("\n\n")[0])
  p.add_argument("--maps", nargs="+", default=list(DEFAULT_MAPS), metavar="WAD:MAP",
                 help=f"maps to render (default: {' '.join(DEFAULT_MAPS)})")
  p.add_argument("--conditions", nargs="+", default=list(CONDITIONS),
                 help="query-run conditions (default: clean both)")
  p.add_argument("--odometry", nargs="+", default=list(ODOMETRY), choices=list(ODOMETRY))
  p.add_argument("--places", nargs="+", default=list(PLACES), choices=list(PLACES))
  p.add_argument("--frames", type=int, default=None,
                 help="frames of the mapping run (default: one loop of the map)")
  p.add_argument("--workdir", default=str(common.DEFAULT_DIR / "fusion_routes"),
                 help="routes, inputs and fused trajectories (default: %(default)s)")
  p.add_argument("--json", default=str(common.DEFAULT_DIR / "fusion_routes.json"),
                 help="where to write the results (default: %(default)s)")
  p.add_argument("--set", nargs="+", default=[], metavar="NAME=VALUE",
                 help="fusion parameters other than the defaults (FusionParams fields, e.g. "
                 "window=64 odo_robust_scale=inf): for ablations")
  p.add_argument("--quick", action="store_true",
                 help=f"{QUICK['maps'][0]}, {QUICK['frames']} frames, clean, HOG only")
  args = p.parse_args(argv)
  if args.quick:
    args.maps, args.conditions = list(QUICK["maps"]), list(QUICK["conditions"])
    args.frames, args.places = QUICK["frames"], list(QUICK["places"])
  try:
    maps = [parse_map(m) for m in args.maps]
    from experiments import fuse
    params = fuse.params_from_settings(args.set)
    from jtopo import sim
    for cond in args.conditions:
      if cond not in sim.CONDITIONS:
        raise ConfigError(None, f"unknown condition {cond!r}; known: "
                          f"{', '.join(sim.CONDITIONS)}", key="--conditions")
    out = run(maps, args.conditions, args.workdir, args.frames, args.odometry, args.places,
              params=params)
  except JtopoError as e:
    print(f"error: {e}", file=sys.stderr)
    return 2
  print()
  which = " ".join(args.set) if args.set else "default parameters"
  common.print_table(out["rows"], COLUMNS, title=f"topometric fusion on rendered routes "
                     f"({which}; KITTI errors at lengths scaled to each route)")
  path = common.write_json(args.json, {
      "benchmark": "fusion_routes", "maps": args.maps, "conditions": args.conditions,
      "params": args.set,
      "frames": args.frames, "workdir": os.path.abspath(args.workdir), **out})
  print(f"wrote {path}")
  return 0


if __name__ == "__main__":
  sys.exit(main())
