"""Examples per second out of the Grain pipelines at 128x96, with 0 and 2 worker processes.

    python -m experiments.benchmarks.pipeline --frames 1500 --json /tmp/pipeline.json
    python -m experiments.benchmarks.pipeline --route ROUTE_DIR --workers 0,2,4

Without `--route` it renders a ViZDoom route of `--frames` frames at 128x96 (or, with
`--synthetic`, writes pose-dependent textures), builds the TFDS datasets into a temporary
data_dir and times the training pipelines (decode + resize + augmentation + batching), on a
route with intrinsics also with turned views (`--turn-deg`), and the eval pipeline. The first
batch (worker start-up, compilation-free) is timed apart from the steady state.
`data_vs_train` compares these rates with the training step's consumption.
"""

from __future__ import annotations

import argparse
import json
import os
import pathlib
import platform
import resource
import shutil
import sys
import tempfile
import time

import numpy as np
import psutil

from jtopo.data import pipeline
from jtopo.data import tfds_builders
from jtopo.data.route import Route, RouteWriter
from jtopo.errors import ArgumentError, JtopoError


def synthetic_route(out: pathlib.Path, frames: int, size=(128, 96)) -> Route:
  """A route of smooth pose-dependent textures (no engine needed)."""
  w, h = size
  yy, xx = np.mgrid[0:h, 0:w].astype(np.float32)
  rng = np.random.default_rng(0)
  f = rng.uniform(0.02, 0.15, size=(4, 2)).astype(np.float32)
  with RouteWriter(out, name="bench", source="synthetic", overwrite=True) as wr:
    for run, n in (("map_run", frames), ("query_run", max(frames // 2, 2))):
      with wr.traversal(run) as t:
        for i in range(n):
          s = i * 0.2 * frames / n
          img = sum(np.sin(f[k, 0] * xx + f[k, 1] * yy + s * (k + 1)) for k in range(4))
          rgb = np.stack([img, np.roll(img, 7, 1), np.roll(img, 13, 0)], -1)
          rgb = ((rgb + 4) * 31).clip(0, 255).astype(np.uint8)
          t.add(rgb, (s, 0.1 * np.sin(s), 0.05 * np.cos(s)), timestamp_s=0.1 * i)
  return Route.open(out)


def peak_rss_mb() -> float:
  return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def cpu_seconds() -> float:
  """CPU time of this process and its live children (the worker processes)."""
  me = psutil.Process()
  procs = [me] + me.children(recursive=True)
  total = 0.0
  for proc in procs:
    try:
      t = proc.cpu_times()
      total += t.user + t.system
    except psutil.NoSuchProcess:
      pass
  return total


def time_pipeline(ds, batch_size: int, batches: int, workers: int, warmup: int) -> dict:
  it = pipeline.make_iterator(ds, worker_count=workers)
  t0 = time.perf_counter()
  next(it)
  first_s = time.perf_counter() - t0
  for _ in range(warmup):  # workers fill their buffers: time the steady state only
    next(it)
  t0, c0 = time.perf_counter(), cpu_seconds()
  n = 0
  for _ in range(batches):
    try:
      next(it)
    except StopIteration:
      break
    n += 1
  dt, cpu = time.perf_counter() - t0, cpu_seconds() - c0
  if workers:
    it.close()
  # On a shared machine wall-clock rates depend on the load; examples per CPU-second do not
  # (much), and say what a free core would deliver. Prefetching workers may run ahead of
  # the timed window, so with workers the CPU figure is approximate.
  return {"first_batch_s": first_s, "batches": n,
          "examples_per_s": n * batch_size / dt if dt > 0 else float("nan"),
          "examples_per_cpu_s": n * batch_size / cpu if cpu > 0 else float("nan")}


def main(argv=None) -> int:
  p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
  p.add_argument("--route", help="an existing route folder (else one is made)")
  p.add_argument("--frames", type=int, default=1500, help="frames of the route to make")
  p.add_argument("--synthetic", action="store_true", help="textures instead of ViZDoom")
  p.add_argument("--data-dir", help="TFDS data_dir (default: a temporary folder)")
  p.add_argument("--image-hw", default="96x128", help="HxW the pipeline resizes to")
  p.add_argument("--batch-size", type=int, default=16)
  p.add_argument("--batches", type=int, default=40, help="timed batches per measurement")
  p.add_argument("--warmup", type=int, default=5, help="untimed batches after the first")
  p.add_argument("--workers", default="0,2", help="comma-separated worker counts")
  p.add_argument("--turn-deg", type=float, default=3.0,
                 help="the turned pipelines' turn_deg (rows only for routes with intrinsics)")
  p.add_argument("--json", help="write the results here")
  args = p.parse_args(argv)
  try:
    hw = tuple(int(v) for v in args.image_hw.lower().split("x"))
    tmp = pathlib.Path(tempfile.mkdtemp(prefix="jtopo-bench-"))
    t0 = time.perf_counter()
    if args.route:
      route, made = Route.open(args.route), "given"
    elif args.synthetic:
      route, made = synthetic_route(tmp / "route", args.frames), "synthetic"
    else:
      from jtopo import sim  # pylint: disable=g-import-not-at-top
      route = sim.make_route(tmp / "route", frames=args.frames, size=(128, 96),
                             progress=False)
      made = "vizdoom"
    make_s = time.perf_counter() - t0
    t0 = time.perf_counter()
    data = tfds_builders.build_datasets(route.root, args.data_dir or tmp / "data")
    build_s = time.perf_counter() - t0
    n_examples = sum(len(s) for s in data.vo.values()) + sum(len(s) for s in data.places.values())
    rows = []
    for workers in (int(v) for v in args.workers.split(",")):
      for kind, make in (
          ("vo train", lambda: pipeline.vo_dataset(
              data.vo["map_run"], batch_size=args.batch_size, image_hw=hw, seed=0, train=True)),
          ("places train", lambda: pipeline.place_dataset(
              data.places["map_run"], batch_size=args.batch_size, image_hw=hw, seed=0,
              train=True)),
          ("places eval", lambda: pipeline.place_eval_dataset(
              data.places["map_run"], batch_size=args.batch_size, image_hw=hw)),
      ) + ((
          ("vo turned", lambda: pipeline.vo_dataset(
              data.vo["map_run"], batch_size=args.batch_size, image_hw=hw, seed=0, train=True,
              turn_deg=args.turn_deg, intrinsics=route.intrinsics)),
          ("places turned", lambda: pipeline.place_dataset(
              data.places["map_run"], batch_size=args.batch_size, image_hw=hw, seed=0,
              train=True, turn_deg=args.turn_deg, intrinsics=route.intrinsics)),
      ) if route.intrinsics else ()):
        r = time_pipeline(make(), args.batch_size, args.batches, workers, args.warmup)
        rows.append(dict(r, pipeline=kind, workers=workers))
  except ArgumentError as e:  # the command's own flags, by their names
    print(f"error: --{e.arg.replace('_', '-')}: {e.reason}", file=sys.stderr)
    return 1
  except JtopoError as e:
    print(f"error: {e}", file=sys.stderr)
    return 1
  frame_w, frame_h = route.map_run.image_size
  print(f"route: {made}, {len(route.map_run)} + {len(route.query_run)} frames at "
        f"{frame_w}x{frame_h} (made in {make_s:.1f} s); TFDS build {build_s:.1f} s for "
        f"{n_examples} examples; batches {args.batch_size}x{hw[0]}x{hw[1]}")
  print(f"{'pipeline':<14} {'workers':>7} {'first batch s':>13} {'examples/s':>11} "
        f"{'examples/CPU-s':>14}")
  for r in rows:
    print(f"{r['pipeline']:<14} {r['workers']:>7} {r['first_batch_s']:>13.2f} "
          f"{r['examples_per_s']:>11.1f} {r['examples_per_cpu_s']:>14.1f}")
  load = os.getloadavg()
  print(f"load average during the run: {load[0]:.1f} on {os.cpu_count()} CPUs")
  print(f"peak RSS of this process: {peak_rss_mb():.0f} MB")
  shutil.rmtree(tmp, ignore_errors=True)  # the made route and build (a given one is kept)
  if args.json:
    out = {"route": {"made": made, "frames": [len(t) for t in route.traversals.values()],
                     "size": [frame_w, frame_h]},
           "image_hw": list(hw), "batch_size": args.batch_size, "build_s": build_s,
           "examples_built": n_examples, "results": rows, "peak_rss_mb": peak_rss_mb(),
           "machine": platform.platform(), "cpus": os.cpu_count(),
           "load_average_1min": os.getloadavg()[0]}
    pathlib.Path(args.json).write_text(json.dumps(out, indent=2) + "\n")
  return 0


if __name__ == "__main__":
  sys.exit(main())
