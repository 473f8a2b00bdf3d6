"""Renders a ViZDoom route folder (a `map_run` and a `query_run` of one loop through a map).

  python -m experiments.make_routes --wad freedoom2 --map MAP01 --out routes/doom01 \
      [--frames N | --length-m L] [--size 128x96] [--depth] [--seed S] [--conditions both] \
      [--train-runs N [--train-conditions random]]

`--train-runs N` adds N training traversals `train_run_1..N` of the mapping run's stretch, each
with its own speed, frame spacing, wandering and (`random`) light, fog, noise and monsters;
`--train-conditions clean` (or another condition name) gives them all that condition.

Bad input (an unknown map, a size that is not 4:3, a negative seed or number of training runs,
unknown conditions, an existing folder, a file where the folder should be) prints jtopo's
message, which names what is wrong, and exits with status 2 before anything is rendered.

Ctrl-C or SIGTERM stops the rendering: the command prints one line and exits with status 130
or 143. A new folder is left marked incomplete (`route.json` has `"complete": false`, and
opening it is refused); with `--overwrite`, the route being replaced is left as it was, since
the new one is rendered beside it and swapped in only when complete.
"""

from __future__ import annotations

import argparse
import pathlib
import signal
import sys

_STOP_SIGNALS = (signal.SIGINT, signal.SIGTERM)


class Stopped(KeyboardInterrupt):
  """Raised in the main thread by SIGINT or SIGTERM (`signum` says which)."""

  def __init__(self, signum: int):
    super().__init__(signal.Signals(signum).name)
    self.signum = signum


def _stop_on_signals() -> dict:
  """SIGINT and SIGTERM raise `Stopped` once; later ones are ignored while the engines close.

  Returns the previous handlers, for `_restore`.
  """
  def handler(signum, _frame):
    for s in _STOP_SIGNALS:
      signal.signal(s, signal.SIG_IGN)
    raise Stopped(signum)

  return {s: signal.signal(s, handler) for s in _STOP_SIGNALS}


def _restore(handlers: dict):
  for s, h in handlers.items():
    signal.signal(s, h)


def build_parser() -> argparse.ArgumentParser:
  from experiments import cli
  from jtopo import sim

  p = argparse.ArgumentParser(prog="python -m experiments.make_routes",
                              description=__doc__.split("\n")[0])
  p.add_argument("--wad", default="freedoom2", help=f"one of {', '.join(sim.WADS)}")
  p.add_argument("--map", dest="map_name", default="MAP01", help="e.g. MAP01 or E1M1")
  p.add_argument("--out", required=True, type=cli.path, help="the route folder to write")
  n = p.add_mutually_exclusive_group()
  n.add_argument("--frames", type=int, help="frames of the mapping run")
  n.add_argument("--length-m", type=float, help="route length in metres (default: one lap)")
  p.add_argument("--size", default="128x96", help="WIDTHxHEIGHT, 4:3")
  p.add_argument("--depth", action="store_true", help="also write depth/ (16-bit mm)")
  p.add_argument("--seed", type=int, default=0, help="a non-negative integer")
  p.add_argument("--conditions", default="both",
                 help=f"query-run conditions: {', '.join(sim.CONDITIONS)}")
  p.add_argument("--map-conditions", default="clean", help="mapping-run conditions")
  p.add_argument("--train-runs", type=int, default=0,
                 help="extra training runs train_run_1..N (default 0)")
  p.add_argument("--train-conditions", default=None,
                 help=f"training-run conditions: {', '.join(sim.TRAIN_CONDITIONS)} "
                      "(random, the default: drawn per run); needs --train-runs")
  p.add_argument("--closed-doors", action="store_true",
                 help="render the map as shipped (default: manual doors open for good)")
  p.add_argument("--overwrite", action="store_true", help="replace an existing route folder")
  p.add_argument("--no-progress", action="store_true")
  return p


def parse_args(argv=None) -> argparse.Namespace:
  return build_parser().parse_args(argv)


def _left_behind(out: pathlib.Path, replacing: bool) -> str:
  """What an interrupted run leaves at `out`, for the one-line message."""
  if replacing:
    return f"{out} is left as it was"
  if (out / "route.json").exists():
    return (f"{out} is incomplete (route.json: \"complete\": false) and is refused when opened; "
            "render it again with --overwrite")
  return "nothing was written"


def main(argv=None) -> int:
  handlers = _stop_on_signals()
  replacing = False
  out = None
  try:
    # jtopo is imported here, after the handlers are set: importing JAX takes seconds.
    from jtopo.data import route as route_lib
    from jtopo import sim
    from jtopo.errors import ConfigError, JtopoError, RouteError

    parser = build_parser()
    args = parser.parse_args(argv)
    out = pathlib.Path(args.out)
    try:
      if out.is_dir() and any(out.iterdir()):
        if not args.overwrite:
          raise RouteError(out, "exists and is not empty (pass --overwrite to replace it)")
        replacing = (out / route_lib.ROUTE_JSON).exists()
      if args.train_conditions is not None and not args.train_runs:
        raise ConfigError(None, f"--train-conditions {args.train_conditions}: sets the "
                          "conditions of the training runs, and there are none; pass "
                          "--train-runs N")
      route = sim.make_route(
          args.out, wad=args.wad, map_name=args.map_name, frames=args.frames,
          length_m=args.length_m, size=args.size, depth=args.depth, seed=args.seed,
          query_conditions=args.conditions, map_conditions=args.map_conditions,
          open_doors=not args.closed_doors, train_runs=args.train_runs,
          train_conditions=args.train_conditions or "random", overwrite=args.overwrite,
          progress=not args.no_progress)
    except JtopoError as e:
      from experiments import cli
      flag = cli.as_flag(e, parser, map_name="--map", map="--map",
                         query_conditions="--conditions")
      print(f"error: {flag}", file=sys.stderr)
      return 2
  except KeyboardInterrupt as e:
    signum = getattr(e, "signum", signal.SIGINT)
    left = _left_behind(out, replacing) if out is not None else "nothing was written"
    print(f"error: interrupted by {signal.Signals(signum).name}; {left}", file=sys.stderr)
    return 128 + int(signum)
  finally:
    _restore(handlers)
  stats = {n: route.meta["runs"][n]["stats"] for n in ("map_run", "query_run")}
  train = "".join(f", {name} {len(route[name])} frames" for name in route.train_run_names)
  print(f"wrote {route.root}: map_run {len(route.map_run)} frames, query_run "
        f"{len(route.query_run)} frames ({stats['query_run']['refused_frames']} refused)"
        f"{train}, route {route.meta['renderer']['route_length_m']:.1f} m")
  return 0


if __name__ == "__main__":
  sys.exit(main())
