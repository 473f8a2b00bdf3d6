"""Converts a public dataset on disk to a route folder.

  python -m experiments.convert kitti --root KITTI/dataset --sequence 06 --out routes/kitti06 \
      [--frames 0:1000] [--query-sequence 06 --query-frames 1000:2000] [--camera gray|color]
  python -m experiments.convert tum --sequence DIR [--sequence DIR2] --out DIR [--no-depth]
  python -m experiments.convert cambridge --scene KingsCollege --out DIR
  python -m experiments.convert floc --root DIR [--runs map_run query_run] --out DIR

Common: [--size 320x240] [--overwrite]. Bad input prints jtopo's message (naming the file,
line or frame) and exits with status 2.
"""

from __future__ import annotations

import argparse
import pathlib
import sys

from experiments import cli
from jtopo.errors import JtopoError


def _range(text: str | None):
  if text is None:
    return None
  parts = text.split(":")
  if len(parts) not in (2, 3):
    raise argparse.ArgumentTypeError(f"{text!r}: expected START:STOP[:STEP]")
  return tuple(int(p) if p else None for p in parts)


def _size(text: str | None):
  if text is None:
    return None
  try:
    w, h = (int(v) for v in text.lower().split("x"))
  except ValueError:
    raise argparse.ArgumentTypeError(f"{text!r}: expected WIDTHxHEIGHT") from None
  return w, h


def parse_args(argv=None) -> argparse.Namespace:
  return build_parser().parse_args(argv)


def build_parser() -> argparse.ArgumentParser:
  p = argparse.ArgumentParser(prog="python -m experiments.convert",
                              description=__doc__.split("\n")[0])
  sub = p.add_subparsers(dest="dataset", required=True)
  common = argparse.ArgumentParser(add_help=False)
  common.add_argument("--out", required=True, type=cli.path, help="the route folder to write")
  common.add_argument("--size", type=_size, help="resize frames to WIDTHxHEIGHT")
  common.add_argument("--overwrite", action="store_true")
  k = sub.add_parser("kitti", parents=[common], help="KITTI odometry")
  k.add_argument("--root", required=True, type=cli.path,
                 help="holds sequences/ and poses/ (or a clip folder)")
  k.add_argument("--sequence", required=True)
  k.add_argument("--frames", type=_range, help="START:STOP[:STEP] of the mapping run")
  k.add_argument("--query-sequence", help="sequence of the query run (may be the same)")
  k.add_argument("--query-frames", type=_range)
  k.add_argument("--camera", choices=("gray", "color"), default="gray")
  t = sub.add_parser("tum", parents=[common], help="TUM RGB-D (one traversal a sequence)")
  t.add_argument("--sequence", action="append", required=True, type=cli.path,
                 help="a sequence folder")
  t.add_argument("--no-depth", action="store_true")
  t.add_argument("--max-diff-s", type=float, default=0.02, help="association tolerance")
  c = sub.add_parser("cambridge", parents=[common], help="Cambridge Landmarks (train/test)")
  c.add_argument("--scene", required=True, type=cli.path)
  c.add_argument("--no-level", action="store_true", help="keep the SfM world's z as up")
  f = sub.add_parser("floc", parents=[common], help="FLOC-like <root>/<run>/nodes.csv")
  f.add_argument("--root", required=True, type=cli.path)
  f.add_argument("--runs", nargs="+", default=["map_run", "query_run"])
  return p


def main(argv=None) -> int:
  a = parse_args(argv)
  from jtopo.data import convert
  from jtopo.errors import RouteError

  try:
    out = pathlib.Path(a.out)
    if out.is_dir() and any(out.iterdir()) and not a.overwrite:
      raise RouteError(out, "exists and is not empty (pass --overwrite to replace it)")
    if a.dataset == "kitti":
      route = convert.convert_kitti(a.root, a.sequence, a.out, frames=a.frames,
                                    query_sequence=a.query_sequence,
                                    query_frames=a.query_frames, camera=a.camera, size=a.size,
                                    overwrite=a.overwrite)
    elif a.dataset == "tum":
      route = convert.convert_tum(a.sequence, a.out, depth=not a.no_depth,
                                  max_diff_s=a.max_diff_s, size=a.size, overwrite=a.overwrite)
    elif a.dataset == "cambridge":
      route = convert.convert_cambridge(a.scene, a.out, size=a.size, level=not a.no_level,
                                        overwrite=a.overwrite)
    else:
      route = convert.convert_floc(a.root, a.out, runs=a.runs, size=a.size,
                                   overwrite=a.overwrite)
  except JtopoError as e:
    print(f"error: {cli.as_flag(e, build_parser())}", file=sys.stderr)
    return 2
  from jtopo import metrics

  for name, t in route.traversals.items():
    print(f"{name}: {len(t)} frames, {metrics.trajectory_distances(t.poses)[-1]:.1f} m")
  print(f"wrote {route.root}")
  return 0


if __name__ == "__main__":
  sys.exit(main())
