"""Benchmark: frames per second the ViZDoom route renderer renders AND writes to disk.

  python -m experiments.benchmarks.render [--frames 600] [--size 128x96] [--json OUT]

Renders a route (both runs) into a temporary folder for each setting and prints a table of
frames/s counted over everything `make_route` does: planning, engine start, teleports, settling
tics, the photometric transform, PNG encoding and writing (in a writer thread), and the CPU
seconds spent (this process and the engine), which do not depend on what else runs.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import shutil
import tempfile
import time

SETTINGS = (
    ("clean", dict(query_conditions="clean", depth=False)),
    ("both (monsters + dusk/fog)", dict(query_conditions="both", depth=False)),
    ("both + depth", dict(query_conditions="both", depth=True)),
)


def _cpu_s() -> float:
  """CPU seconds of this process and its reaped children (the engine runs in a child)."""
  t = os.times()
  return t.user + t.system + t.children_user + t.children_system


def main(argv=None):
  p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
  p.add_argument("--frames", type=int, default=600, help="mapping-run frames per setting")
  p.add_argument("--size", default="128x96")
  p.add_argument("--map", dest="map_name", default="MAP01")
  p.add_argument("--wad", default="freedoom2")
  p.add_argument("--json", help="write the results here")
  args = p.parse_args(argv)
  from jtopo import sim

  load = os.getloadavg()
  rows = []
  tmp = tempfile.mkdtemp(prefix="jtopo-render-bench-")
  try:
    for name, kw in SETTINGS:
      out = os.path.join(tmp, "route")
      c0 = _cpu_s()
      t0 = time.perf_counter()
      route = sim.make_route(out, wad=args.wad, map_name=args.map_name,
                             frames=args.frames, size=args.size, seed=0, overwrite=True,
                             progress=False, **kw)
      dt = time.perf_counter() - t0
      cpu = _cpu_s() - c0
      n = len(route.map_run) + len(route.query_run)
      rows.append({"setting": name, "frames": n, "seconds": round(dt, 3),
                   "frames_per_s": round(n / dt, 1), "cpu_s": round(cpu, 3),
                   "frames_per_cpu_s": round(n / cpu, 1), **kw})
      shutil.rmtree(out)
  finally:
    shutil.rmtree(tmp, ignore_errors=True)
  print(f"ViZDoom route rendering, {args.wad}/{args.map_name} at {args.size} "
        f"({os.cpu_count()} CPUs, {platform.processor() or platform.machine()})")
  print(f"load average before: {load[0]:.2f} (wall-clock frames/s fall when other work shares "
        "the CPUs; frames per CPU-second do not)")
  print(f"{'setting':<30} {'frames':>7} {'seconds':>8} {'frames/s':>9} {'cpu s':>7} "
        f"{'frames/cpu-s':>13}")
  for r in rows:
    print(f"{r['setting']:<30} {r['frames']:>7} {r['seconds']:>8.2f} {r['frames_per_s']:>9.1f} "
          f"{r['cpu_s']:>7.2f} {r['frames_per_cpu_s']:>13.1f}")
  if args.json:
    with open(args.json, "w") as f:
      json.dump({"size": args.size, "map": f"{args.wad}/{args.map_name}",
                 "cpus": os.cpu_count(), "load_average": load[0], "results": rows}, f,
                indent=2)
  return rows


if __name__ == "__main__":
  main()
