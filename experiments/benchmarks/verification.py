"""How often geometric verification confirms the right key-frame, and how often a wrong one.

The metric detections of the fusion (`places_*_pnp.csv`) are a recogniser's candidates checked
by ORB RGB-D PnP against their key-frames (`jtopo.models.classical.orb_rgbd_relative_poses`).
What a failed check says depends on how often the check passes on the right place: this
benchmark measures it. For every `--step`-th frame of a route's query run it verifies, without
tracking, the key-frame nearest the frame's true position (the right place) and a far one (the
node half the map's node count away, at least `--far-m` from the frame: a wrong place), and
reports per route:

  power %        frames whose nearest key-frame verifies
  false %        frames whose far key-frame verifies
  error m        median position error of the verified right poses (node pose composed with the
                 measured relative pose, against the true pose); > 2 m %: the share off by more
  power by contrast quartile, and by distance-to-key-frame quartile: whether a property of the
                 frame tells a frame that cannot be verified from one that is refuted

With `--workdir` (a `fusion_routes` workdir) it also reads each workload's metric detection
files (`fusion_workloads/*/places_*_pnp.csv`, a recogniser's candidates as verified) and prints
the position error of their verified poses against `gt.csv`, by the measured offset of the
query from the key-frame (0-1, 1-2, 2-3, 3-4 m): how far from its key-frame a pose can be
trusted; and `wrong %`, the share of the verified poses more than 4 m from the truth or 30
degrees off its heading: a recogniser's wrong candidates that verified (places that look alike
and share their geometry, unlike the far key-frame above). `--detections-only` reads only
these files.

  python -m experiments.benchmarks.verification ROUTE [ROUTE ...] [--step 3] [--run query_run]
  python -m experiments.benchmarks.verification --workdir runs/fusion_routes   # its routes/*
  python -m experiments.benchmarks.verification --workdir runs/fusion_routes --detections-only

Routes need depth on the mapping run (`make_routes --depth`) and camera intrinsics.
"""

from __future__ import annotations

import argparse
import pathlib
import sys
import time

import numpy as np

from experiments.benchmarks import common
from jtopo.errors import ConfigError, JtopoError, RouteError

QUARTILES = ("q1", "q2", "q3", "q4")
OFFSET_BINS_M = (0.0, 1.0, 2.0, 3.0, 4.0)
# A verified pose this far from the truth, or this far off its heading, verified a wrong place.
WRONG_M, WRONG_DEG = 4.0, 30.0


def _quartile_power(values, verified) -> list[float]:
  """The share verified (%) within each quartile of `values` (NaN where a quartile is empty)."""
  edges = np.quantile(values, [0.25, 0.5, 0.75])
  which = np.searchsorted(edges, values, side="right")
  return [float(100 * verified[which == q].mean()) if np.any(which == q) else float("nan")
          for q in range(4)]


def measure(route_dir, run_name: str = "query_run", step: int = 3, far_m: float = 10.0,
            say=print) -> dict:
  """One row of the benchmark for the route folder `route_dir` (see the module docstring)."""
  import cv2

  from jtopo import geometry, localization
  from jtopo.data import keyframes
  from jtopo.data import route as route_lib
  from jtopo.models import classical

  if step < 1:
    raise ConfigError(None, f"must be at least 1, got {step}", key="--step")
  t0 = time.time()
  route = route_lib.Route.open(route_dir)
  if not route.map_run.has_depth:
    raise RouteError(pathlib.Path(route_dir) / "route.json",
                     "the mapping run has no depth; render the route with --depth")
  intrinsics = localization.camera_intrinsics(route)
  run = route[run_name]
  topomap = keyframes.load_or_select(route)
  frames = np.arange(0, len(run), step)
  truth = np.asarray(run.poses, np.float64)[frames]
  right, dist = topomap.nearest_node(truth)
  right = np.asarray(right, np.int64)
  far = (right + topomap.num_nodes // 2) % topomap.num_nodes
  far_ok = np.linalg.norm(topomap.node_poses[far, :2] - truth[:, :2], axis=1) >= far_m
  candidates = np.stack([right, np.where(far_ok, far, -1)], axis=1)
  images = [run.load_rgb(int(i)) for i in frames]
  keys = [route.map_run.load_rgb(int(i)) for i in topomap.node_frames]
  depths = [route.map_run.load_depth_m(int(i)) for i in topomap.node_frames]
  _, rel, _ = classical.orb_rgbd_relative_poses(images, keys, depths, candidates, intrinsics,
                                                axes=route.camera_se2, track=0)
  verified = np.isfinite(rel[:, 0, 0])
  false = np.isfinite(rel[:, 1, 0])[far_ok]
  measured = geometry.compose_np(topomap.node_poses[right[verified]], rel[verified, 0])
  err = np.linalg.norm(measured[:, :2] - truth[verified, :2], axis=1)
  yaw_err = np.abs(np.angle(np.exp(1j * (measured[:, 2] - truth[verified, 2]))))
  contrast = np.array([cv2.cvtColor(np.ascontiguousarray(im[..., :3]), cv2.COLOR_RGB2GRAY)
                       .std() for im in images])
  row = {"route": pathlib.Path(route_dir).name, "run": run_name, "frames_tested": len(frames),
         "power_percent": float(100 * verified.mean()),
         "false_percent": float(100 * false.mean()) if false.size else float("nan"),
         "far_tested": int(far_ok.sum()),
         "error_median_m": float(np.median(err)) if err.size else float("nan"),
         "error_over_2m_percent": float(100 * np.mean(err > 2.0)) if err.size else float("nan"),
         "yaw_error_median_deg": (float(np.degrees(np.median(yaw_err))) if err.size
                                  else float("nan")),
         "contrast_median": float(np.median(contrast)),
         "distance_median_m": float(np.median(dist))}
  for name, values in (("contrast", contrast), ("distance", np.asarray(dist, np.float64))):
    for q, p in zip(QUARTILES, _quartile_power(values, verified)):
      row[f"power_{name}_{q}_percent"] = p
  say(f"{row['route']}: {row['power_percent']:.1f} % verified, {row['false_percent']:.1f} % "
      f"false ({time.time() - t0:.0f} s)")
  return row


def detection_errors(inputs_dir) -> list[dict]:
  """Per metric detection file of a fusion workload (`places_*_pnp.csv` beside `gt.csv` and
  `nodes.csv`): its verified poses' position error by the measured offset from the key-frame,
  and the share of them that verified a wrong place (`WRONG_M` from the truth or `WRONG_DEG`
  off its heading)."""
  from jtopo import geometry, poses, topometric

  inputs_dir = pathlib.Path(inputs_dir)
  gt = poses.read_route_csv(inputs_dir / "gt.csv")
  nodes = topometric.read_nodes_csv(inputs_dir / "nodes.csv")
  rows = []
  for path in sorted(inputs_dir.glob("places_*_pnp.csv")):
    det = topometric.read_detections_csv(path)
    fi, ni, _, rel = topometric.inputs.resolve_detections(det, gt.frames, nodes)
    ok = np.isfinite(rel[:, 0])
    measured = geometry.compose_np(nodes.poses[ni[ok]], rel[ok])
    err = np.linalg.norm(measured[:, :2] - gt.poses[fi[ok], :2], axis=1)
    offset = np.linalg.norm(rel[ok, :2], axis=1)
    yaw = np.degrees(np.abs(np.asarray(geometry.angle_diff(measured[:, 2],
                                                           gt.poses[fi[ok], 2]))))
    wrong = (err > WRONG_M) | (yaw > WRONG_DEG)
    row = {"workload": inputs_dir.name, "places": path.stem[len("places_"):],
           "verified": int(ok.sum()),
           "wrong_percent": 100 * float(np.mean(wrong)) if ok.any() else float("nan")}
    for lo, hi in zip(OFFSET_BINS_M[:-1], OFFSET_BINS_M[1:]):
      sel = (offset >= lo) & ((offset < hi) | (hi == OFFSET_BINS_M[-1]))
      row[f"n_{lo:g}_{hi:g}m"] = int(sel.sum())
      row[f"error_{lo:g}_{hi:g}m"] = float(np.median(err[sel])) if sel.any() else float("nan")
    rows.append(row)
  return rows


COLUMNS = [("route", "route", "s"), ("frames_tested", "frames", "d"),
           ("power_percent", "power %", ".1f"), ("false_percent", "false %", ".1f"),
           ("error_median_m", "error m", ".2f"), ("error_over_2m_percent", "> 2 m %", ".1f"),
           ("yaw_error_median_deg", "yaw err deg", ".2f"),
           ("contrast_median", "contrast", ".1f")]
COLUMNS += [(f"power_contrast_{q}_percent", f"power, contrast {q} %", ".1f") for q in QUARTILES]
COLUMNS += [(f"power_distance_{q}_percent", f"power, distance {q} %", ".1f") for q in QUARTILES]
ERROR_COLUMNS = [("workload", "workload", "s"), ("places", "places", "s"),
                 ("verified", "verified", "d"), ("wrong_percent", "wrong %", ".1f")]
for _lo, _hi in zip(OFFSET_BINS_M[:-1], OFFSET_BINS_M[1:]):
  ERROR_COLUMNS += [(f"n_{_lo:g}_{_hi:g}m", f"n {_lo:g}-{_hi:g} m", "d"),
                    (f"error_{_lo:g}_{_hi:g}m", f"error m, {_lo:g}-{_hi:g} m", ".2f")]


def main(argv=None) -> int:
  p = argparse.ArgumentParser(prog="python -m experiments.benchmarks.verification",
                              description=__doc__.split("\n\n")[0])
  p.add_argument("routes", nargs="*", help="route folders (with depth)")
  p.add_argument("--workdir", default=None,
                 help="a fusion_routes workdir: every route folder under its routes/")
  p.add_argument("--run", default="query_run", help="the traversal to verify (default: "
                 "%(default)s)")
  p.add_argument("--step", type=int, default=3, help="every step-th frame (default: 3)")
  p.add_argument("--far-m", type=float, default=10.0,
                 help="the wrong key-frame's least distance from the frame (default: 10)")
  p.add_argument("--detections-only", action="store_true",
                 help="with --workdir: only the workloads' metric detection files (no "
                      "verification of the nearest and a far key-frame)")
  p.add_argument("--json", default=str(common.DEFAULT_DIR / "verification.json"),
                 help="where to write the results (default: %(default)s)")
  args = p.parse_args(argv)
  routes = [pathlib.Path(r) for r in args.routes]
  if args.workdir is not None:
    routes += sorted(d for d in (pathlib.Path(args.workdir) / "routes").glob("*")
                     if (d / "route.json").exists())
  rows, errors = [], []
  try:
    if args.detections_only and args.workdir is None:
      raise ConfigError(None, "--detections-only reads a fusion_routes workdir: give --workdir",
                        key="detections_only")
    if not routes and not args.detections_only:
      raise ConfigError(None, "no route folders given (ROUTE ... or --workdir with routes/)",
                        key="routes")
    for r in ([] if args.detections_only else routes):
      rows.append(measure(r, args.run, args.step, args.far_m))
    if args.workdir is not None:
      for d in sorted((pathlib.Path(args.workdir) / "fusion_workloads").glob("*")):
        if (d / "gt.csv").exists():
          errors += detection_errors(d)
  except JtopoError as e:
    print(f"error: {e}", file=sys.stderr)
    return 2
  if rows:
    print()
    common.print_table(rows, COLUMNS, title=f"geometric verification of the nearest and a "
                       f"far key-frame (one frame in {args.step} of {args.run})")
  if errors:
    print()
    common.print_table(errors, ERROR_COLUMNS, title="position error (median) of the verified "
                       "detections by the measured offset from the key-frame")
  path = common.write_json(args.json, {"benchmark": "verification", "run": args.run,
                                       "step": args.step, "far_m": args.far_m, "rows": rows,
                                       "detection_errors": errors})
  print(f"wrote {path}")
  return 0


if __name__ == "__main__":
  sys.exit(main())
