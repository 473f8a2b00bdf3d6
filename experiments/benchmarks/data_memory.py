"""Peak memory of key-frame selection, the TFDS builds and streaming, against route length.

    python -m experiments.benchmarks.data_memory --frames 2000,100000 --json /tmp/mem.json

For each length it writes a synthetic 128x96 route (a bank of pose-dependent textures, so
writing 100,000 frames takes a minute, not an engine's hour), then runs each stage in its own
process and reports that process's peak RSS: `keyframes` (select + save the topological map),
`build` (the TFDS ArrayRecord build of the frames) and `stream` (`--stream-batches`
training batches plus a whole in-order eval pass over the places of the query run). Memory
that stays flat as the route grows 50x is memory that does not hold the route.

With `--render` the route is rendered by the ViZDoom engine instead (`jtopo.sim.make_route`
at `--render-size`, a `render` stage in its own process), so the whole path a user runs
(render -> build -> stream) is measured:

    python -m experiments.benchmarks.data_memory --frames 100000 --render --render-size 64x48
"""

from __future__ import annotations

import argparse
import json
import pathlib
import resource
import shutil
import subprocess
import sys
import tempfile
import time

import numpy as np

STAGES = ("keyframes", "build", "stream")


def write_route(out: pathlib.Path, frames: int, size=(128, 96), bank: int = 97):
  """A route of `frames` mapping frames 0.2 m apart and a query run of a tenth of them."""
  from jtopo.data.route import RouteWriter  # pylint: disable=g-import-not-at-top
  w, h = size
  yy, xx = np.mgrid[0:h, 0:w].astype(np.float32)
  rng = np.random.default_rng(0)
  f = rng.uniform(0.02, 0.15, size=(4, 2)).astype(np.float32)
  textures = []
  for j in range(bank):  # frames cycle through a bank, shifted with the pose
    img = sum(np.sin(f[k, 0] * xx + f[k, 1] * yy + 0.3 * j * (k + 1)) for k in range(4))
    rgb = np.stack([img, np.roll(img, 7, 1), np.roll(img, 13, 0)], -1)
    textures.append(((rgb + 4) * 31).clip(0, 255).astype(np.uint8))
  with RouteWriter(out, name="memory", source="synthetic", overwrite=True) as wr:
    for run, n in (("map_run", frames), ("query_run", max(frames // 10, 2))):
      step = 0.2 * frames / n
      with wr.traversal(run) as t:
        for i in range(n):
          s = i * step
          t.add(np.roll(textures[i % bank], i % w, axis=1), (s, 0.0, 0.0), timestamp_s=0.1 * i)


def run_stage(stage: str, route: str, data_dir: str, batches: int, frames: int = 0,
              size: str = "64x48") -> dict:
  """Runs one stage in this process; returns its time and this process's peak RSS."""
  from jtopo.data import keyframes, pipeline, tfds_builders  # pylint: disable=g-import-not-at-top
  from jtopo.data.route import Route  # pylint: disable=g-import-not-at-top
  t0 = time.perf_counter()
  info = {}
  if stage == "render":
    from jtopo import sim  # pylint: disable=g-import-not-at-top
    r = sim.make_route(route, frames=frames, size=size, query_conditions="clean",
                       overwrite=True, progress=False)
    info["map_frames"], info["query_frames"] = len(r.map_run), len(r.query_run)
  elif stage == "keyframes":
    r = Route.open(route)
    tm = keyframes.select_keyframes(r)
    tm.save(r.root)
    info["nodes"] = tm.num_nodes
  elif stage == "build":
    ds = tfds_builders.build_datasets(route, data_dir)
    info["examples"] = sum(len(s) for s in ds.frames.values())
  elif stage == "stream":
    ds = tfds_builders.open_datasets(route, data_dir)
    it = pipeline.make_iterator(pipeline.vo_dataset(ds.vo["map_run"], batch_size=16,
                                                    image_hw=(96, 128), seed=0, train=True))
    for _ in range(batches):
      next(it)
    n = 0
    for b in pipeline.make_iterator(pipeline.place_eval_dataset(
        ds.places["query_run"], batch_size=16, image_hw=(96, 128))):
      n += int(b["valid"].sum())
    info["train_examples"], info["eval_examples"] = batches * 16, n
  else:
    raise ValueError(stage)
  info["seconds"] = time.perf_counter() - t0
  info["peak_rss_mb"] = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0
  return info


def main(argv=None) -> int:
  p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
  p.add_argument("--frames", default="2000,100000", help="comma-separated route lengths")
  p.add_argument("--workdir", help="where routes and builds go (default: temporary, removed)")
  p.add_argument("--stream-batches", type=int, default=300)
  p.add_argument("--json", help="write the results here")
  p.add_argument("--render", action="store_true",
                 help="render the route with ViZDoom (a `render` stage) instead of writing "
                 "synthetic textures")
  p.add_argument("--render-size", default="64x48", help="ViZDoom frame size with --render")
  p.add_argument("--stage", help=argparse.SUPPRESS)  # internal: run one stage in a child
  p.add_argument("--route", help=argparse.SUPPRESS)
  p.add_argument("--data-dir", help=argparse.SUPPRESS)
  p.add_argument("--stage-frames", type=int, default=0, help=argparse.SUPPRESS)
  args = p.parse_args(argv)
  if args.stage:
    print(json.dumps(run_stage(args.stage, args.route, args.data_dir, args.stream_batches,
                               args.stage_frames, args.render_size)))
    return 0
  work = pathlib.Path(args.workdir or tempfile.mkdtemp(prefix="jtopo-mem-"))
  rows = []
  for frames in (int(v) for v in args.frames.split(",")):
    route, data = work / f"route{frames}", work / f"data{frames}"
    if not args.render:
      t0 = time.perf_counter()
      write_route(route, frames)
      rows.append({"frames": frames, "stage": "write_route",
                   "seconds": time.perf_counter() - t0,
                   "peak_rss_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0})
    for stage in (("render",) if args.render else ()) + STAGES:
      out = subprocess.run(
          [sys.executable, "-m", "experiments.benchmarks.data_memory", "--stage", stage,
           "--route", str(route), "--data-dir", str(data),
           "--stream-batches", str(args.stream_batches), "--stage-frames", str(frames),
           "--render-size", args.render_size],
          capture_output=True, text=True, check=False)
      if out.returncode:
        print(out.stderr[-3000:], file=sys.stderr)
        return 1
      rows.append(dict(json.loads(out.stdout.strip().splitlines()[-1]), frames=frames,
                       stage=stage))
      print(f"{frames:>8} {stage:<13} {rows[-1]['seconds']:>8.1f} s "
            f"{rows[-1]['peak_rss_mb']:>8.0f} MB", flush=True)
    disk = sum(f.stat().st_size for f in data.rglob("*") if f.is_file())
    rows.append({"frames": frames, "stage": "tfds_on_disk", "bytes": disk})
    if not args.workdir:
      shutil.rmtree(route)
      shutil.rmtree(data)
  print(f"\n{'frames':>8} {'stage':<13} {'seconds':>8} {'peak RSS MB':>12}")
  for r in rows:
    if "peak_rss_mb" in r:
      print(f"{r['frames']:>8} {r['stage']:<13} {r['seconds']:>8.1f} {r['peak_rss_mb']:>12.0f}")
    else:
      print(f"{r['frames']:>8} {r['stage']:<13} {r['bytes'] / 2**20:>8.0f} MB on disk")
  if args.json:
    pathlib.Path(args.json).write_text(json.dumps(rows, indent=2) + "\n")
  if not args.workdir:
    shutil.rmtree(work, ignore_errors=True)
  return 0


if __name__ == "__main__":
  sys.exit(main())
