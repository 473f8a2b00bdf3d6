"""All speed benchmarks in a row, then one summary against the speed targets.

    python -m experiments.benchmarks.suite              # the full suite (an hour on 2 cores)
    python -m experiments.benchmarks.suite --quick      # tiny sizes, a few minutes
    python -m experiments.benchmarks.suite --only train_throughput,compile_time

Each benchmark runs as its own `python -m experiments.benchmarks.<name>` process (a crash or
a memory peak of one cannot touch the next) and writes `<out>/<name>.json`; the suite writes
`<out>/suite.json` with every result and the targets met. The fusion benchmark belongs to the
topometric code (`experiments/benchmarks/fusion_speed.py`); the suite calls it, and records it
as missing where that module is absent.
"""

from __future__ import annotations

import argparse
import importlib.util
import json
import pathlib
import sys
import time

from experiments.benchmarks import common

BENCHMARKS = ("train_throughput", "compile_time", "localizer_latency", "data_vs_train",
              "fusion_speed", "fusion_routes")
# fusion_speed.py (the topometric code's) has its own flags: no --quick, a size limit instead.
QUICK_ARGS = {"fusion_speed": ["--max-poses", "1e4", "--repeats", "1"]}
# Arguments of the full suite. fusion_routes on its own renders three whole maps; the suite
# fuses one stretch of one map (its accuracy on whole maps is a separate run, see its doc).
FULL_ARGS = {"fusion_routes": ["--maps", "freedoom1:E1M6", "--frames", "400"]}


def _get(results, model, key):
  for r in results or []:
    if r.get("model") == model:
      return r.get(key)
  return None


def targets(res: dict) -> list[dict]:
  """The speed targets, with the measured value where the suite has it."""
  tt = (res.get("train_throughput") or {}).get("results")
  ct = (res.get("compile_time") or {}).get("results")
  ll = (res.get("localizer_latency") or {}).get("results") or [{}]
  dv = (res.get("data_vs_train") or {}).get("results") or []
  out = [
      ("VONet quick throughput ratio jtopo/torch", ">= 1.0",
       _get(tt, "vonet_quick", "ratio_jtopo_over_torch"), lambda v: v >= 1.0),
      ("LocNet-121 224x224 throughput ratio", ">= 0.8",
       _get(tt, "locnet121_224", "ratio_jtopo_over_torch"), lambda v: v >= 0.8),
      ("VONet quick cold compile (s)", "< 10", _get(ct, "vonet_quick", "cold_compile_s"),
       lambda v: v < 10),
      ("VONet quick warm-cache compile (s)", "< 2", _get(ct, "vonet_quick", "warm_compile_s"),
       lambda v: v < 2),
      ("localizer latency 128x96 (ms/frame)", "< 50", ll[0].get("frame_ms"), lambda v: v < 50),
      ("data pipeline / train consumption", ">= 3",
       min((r["data_over_train"] for r in dv), default=None), lambda v: v >= 3),
  ]
  fs = res.get("fusion_speed") or {}
  fusion_s = None
  for r in fs.get("offline", fs.get("results", [])):  # fusion_speed.py's rows
    if int(r.get("poses", 0)) == 10**6 and r.get("config", "default") == "default":
      fusion_s = r.get("seconds")
  out.append(("offline fusion of 1e6 poses (s)", "< 5", fusion_s, lambda v: v < 5))
  return [{"target": n, "goal": g, "measured": v, "met": None if v is None else bool(ok(v))}
          for n, g, v, ok in out]


def main(argv=None) -> int:
  p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
  p.add_argument("--quick", action="store_true", help="pass --quick to every benchmark")
  p.add_argument("--only", default="", help=f"comma-separated subset of {BENCHMARKS}")
  p.add_argument("--out", default=str(common.DEFAULT_DIR), help="folder for the JSON files")
  p.add_argument("--json", default=None, help="the summary (default: <out>/suite.json)")
  args = p.parse_args(argv)
  out = pathlib.Path(args.out)
  names = [n for n in args.only.split(",") if n] or list(BENCHMARKS)
  results, runs = {}, []
  for name in names:
    module = f"experiments.benchmarks.{name}"
    path = out / f"{name}.json"
    if importlib.util.find_spec(module) is None:
      runs.append({"benchmark": name, "status": "missing"})
      print(f"== {name}: not there yet (skipped)")
      continue
    print(f"== {name}", flush=True)
    t0 = time.perf_counter()
    extra = QUICK_ARGS.get(name, ["--quick"]) if args.quick else FULL_ARGS.get(name, [])
    r = common.run_module(module, ["--json", str(path.resolve()), *extra])
    dt = time.perf_counter() - t0
    print(r.stdout, end="")
    ok = r.returncode == 0 and path.exists()
    runs.append({"benchmark": name, "status": "ok" if ok else "failed",
                 "returncode": r.returncode, "wall_s": dt})
    if ok:
      results[name] = json.loads(path.read_text())
    else:
      print(r.stderr[-3000:], file=sys.stderr)
  rows = targets(results)
  print()
  common.print_table([dict(r, measured=r["measured"] if r["measured"] is not None else None,
                           met={True: "yes", False: "no", None: "-"}[r["met"]]) for r in rows],
                     [("target", "target", "s"), ("goal", "goal", "s"),
                      ("measured", "measured", ".2f"), ("met", "met", "s")],
                     title="speed targets" + (" (--quick: tiny sizes, not the targets' "
                                                "models)" if args.quick else ""))
  path = common.write_json(args.json or out / "suite.json",
                           {"benchmark": "suite", "quick": args.quick, "runs": runs,
                            "targets": rows, "results": results})
  print(f"wrote {path}")
  return 0 if all(r["status"] != "failed" for r in runs) else 1


if __name__ == "__main__":
  sys.exit(main())
