"""Renders a ViZDoom route folder (a `map_run` and a `query_run` of one loop through a map).

  python -m experiments.make_routes --wad freedoom2 --map MAP01 --out routes/doom01 \
      [--frames N | --length-m L] [--size 128x96] [--depth] [--seed S] [--conditions both]

Bad input (an unknown map, a size that is not 4:3, an existing folder) prints jtopo's message,
which names what is wrong, and exits with status 2.
"""

from __future__ import annotations

import argparse
import sys

from jtopo.errors import JtopoError


def parse_args(argv=None) -> argparse.Namespace:
  from jtopo.data import vizdoom

  p = argparse.ArgumentParser(prog="python -m experiments.make_routes",
                              description=__doc__.split("\n")[0])
  p.add_argument("--wad", default="freedoom2", help=f"one of {', '.join(vizdoom.WADS)}")
  p.add_argument("--map", dest="map_name", default="MAP01", help="e.g. MAP01 or E1M1")
  p.add_argument("--out", required=True, help="the route folder to write")
  n = p.add_mutually_exclusive_group()
  n.add_argument("--frames", type=int, help="frames of the mapping run")
  n.add_argument("--length-m", type=float, help="route length in metres (default: one lap)")
  p.add_argument("--size", default="128x96", help="WIDTHxHEIGHT, 4:3")
  p.add_argument("--depth", action="store_true", help="also write depth/ (16-bit mm)")
  p.add_argument("--seed", type=int, default=0)
  p.add_argument("--conditions", default="both",
                 help=f"query-run conditions: {', '.join(vizdoom.CONDITIONS)}")
  p.add_argument("--map-conditions", default="clean", help="mapping-run conditions")
  p.add_argument("--closed-doors", action="store_true",
                 help="render the map as shipped (default: manual doors open for good)")
  p.add_argument("--overwrite", action="store_true", help="replace an existing route folder")
  p.add_argument("--no-progress", action="store_true")
  return p.parse_args(argv)


def main(argv=None) -> int:
  args = parse_args(argv)
  from jtopo.data import vizdoom

  try:
    route = vizdoom.make_route(
        args.out, wad=args.wad, map_name=args.map_name, frames=args.frames,
        length_m=args.length_m, size=args.size, depth=args.depth, seed=args.seed,
        query_conditions=args.conditions, map_conditions=args.map_conditions,
        open_doors=not args.closed_doors, overwrite=args.overwrite,
        progress=not args.no_progress)
  except JtopoError as e:
    print(f"error: {e}", file=sys.stderr)
    return 2
  stats = {n: route.meta["runs"][n]["stats"] for n in ("map_run", "query_run")}
  print(f"wrote {route.root}: map_run {len(route.map_run)} frames, query_run "
        f"{len(route.query_run)} frames ({stats['query_run']['refused_frames']} refused), "
        f"route {route.meta['renderer']['route_length_m']:.1f} m")
  return 0


if __name__ == "__main__":
  sys.exit(main())
