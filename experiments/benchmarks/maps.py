"""Survey of the Freedoom maps as routes: loop length, open area, brightness (bright vs dark).

  python -m experiments.benchmarks.maps [--wad freedoom2] [--maps MAP01 MAP02 ...] [--json OUT]

Brightness is the mean 8-bit luma of clean 128x96 frames spread over each map's planned loop;
dark maps (under about 40) starve feature-based methods.
"""

from __future__ import annotations

import argparse
import json
import math


def main(argv=None):
  p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
  p.add_argument("--wad", nargs="+", default=["freedoom1", "freedoom2"])
  p.add_argument("--maps", nargs="*", help="default: every map of the wad")
  p.add_argument("--frames", type=int, default=48)
  p.add_argument("--json", help="write the results here")
  args = p.parse_args(argv)
  from jtopo import sim
  from jtopo.errors import JtopoError

  rows = []
  print(f"{'map':<18} {'loop m':>7} {'open m2':>8} {'brightness':>10} {'refused':>8}")
  for wad in args.wad:
    for m in args.maps or sim.map_names(wad):
      try:
        r = sim.survey_map(wad, m, frames=args.frames)
      except JtopoError as e:
        r = {"wad": wad, "map": m, "error": str(e)}
        print(f"{wad + '/' + m:<18} error: {e}")
        rows.append(r)
        continue
      rows.append(r)
      print(f"{wad + '/' + m:<18} {r['loop_length_m']:>7.1f} {r['open_area_m2']:>8.1f} "
            f"{r['mean_brightness']:>10.1f} {r['refused_fraction']:>8.3f}", flush=True)
  ok = [r for r in rows if "error" not in r and not math.isnan(r["mean_brightness"])]
  ok.sort(key=lambda r: r["mean_brightness"])
  if ok:
    print("darkest:", ", ".join(f"{r['wad']}/{r['map']} {r['mean_brightness']}" for r in ok[:5]))
    print("brightest:", ", ".join(f"{r['wad']}/{r['map']} {r['mean_brightness']}"
                                  for r in ok[::-1][:5]))
  if args.json:
    with open(args.json, "w") as f:
      json.dump(rows, f, indent=2)
  return rows


if __name__ == "__main__":
  main()
