"""Compile time of the default train steps, cold and with the persistent cache warm.

    python -m experiments.benchmarks.compile_time
    python -m experiments.benchmarks.compile_time --models vonet_quick --quick

Each measurement runs in a fresh subprocess, so nothing is left in memory between them: the
cold one points `JTOPO_JAX_CACHE` at an empty temporary folder, the warm one at the same folder
after the cold run has filled it. Trace+lower (Python and JAX) and compile (XLA, or the cache
read) are timed apart; `first_step_s` is what a training run waits for before its first update.
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time

from experiments.benchmarks import common

# The train steps the experiments run by default: (network, config, image HxW, batch).
MODELS = {
    "vonet_quick": ("vonet", "vonet:quick", (96, 128), 8),
    "locnet121_quick": ("locnet121", "locnet:quick", (48, 64), 16),
    "vonet_paper": ("vonet", "vonet:paper", (384, 512), 2),
}
QUICK_MODELS = {"vonet_smoke": ("vonet", "vonet:smoke", (24, 32), 2)}


def child(key: str) -> dict:
  """Builds, lowers and compiles one train step in this (fresh) process."""
  t_start = time.perf_counter()
  import jax  # pylint: disable=g-import-not-at-top
  import jtopo  # pylint: disable=g-import-not-at-top
  from experiments.benchmarks import train_throughput as tt  # pylint: disable=g-import-not-at-top
  jtopo.enable_compilation_cache()
  name, config_spec, hw, batch = {**MODELS, **QUICK_MODELS}[key]
  kw, cfg = tt.model_kwargs(config_spec)
  import_s = time.perf_counter() - t_start
  t0 = time.perf_counter()
  # Builds the model and the Trainer and compiles through `lower().compile()`; the helper
  # times the compile itself, the rest is model construction + tracing + lowering.
  step, info = tt.jtopo_side(name, hw, batch, kw, cfg)
  build_s = time.perf_counter() - t0
  t0 = time.perf_counter()
  step()
  run_s = time.perf_counter() - t0
  del jax
  return {"model": key, "import_s": import_s, "compile_s": info["compile_s"],
          "trace_lower_s": build_s - info["compile_s"], "first_step_s": build_s + run_s,
          "step_s": run_s}


def main(argv=None) -> int:
  p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
  common.add_common_args(p, "compile_time")
  p.add_argument("--models", default="", help=f"comma-separated subset of {sorted(MODELS)}")
  p.add_argument("--child", help=argparse.SUPPRESS)
  args = p.parse_args(argv)
  if args.child:
    print("RESULT " + json.dumps(child(args.child)))
    return 0
  table = QUICK_MODELS if args.quick else MODELS
  keys = [k for k in args.models.split(",") if k] or list(table)
  repeats = args.repeats or 1
  rows = []
  for key in keys:
    row = {"model": key}
    for rep in range(repeats):
      with tempfile.TemporaryDirectory(prefix="jtopo-cache-") as cache:
        for state in ("cold", "warm"):
          r = common.run_module("experiments.benchmarks.compile_time", ["--child", key],
                                env={"JTOPO_JAX_CACHE": cache})
          lines = [l for l in r.stdout.splitlines() if l.startswith("RESULT ")]
          if r.returncode or not lines:
            print(r.stdout + r.stderr, file=sys.stderr)
            return r.returncode or 1
          res = json.loads(lines[-1][len("RESULT "):])
          for k in ("compile_s", "trace_lower_s", "first_step_s"):
            row.setdefault(f"{state}_{k}", []).append(res[k])
    for k in list(row):
      if isinstance(row[k], list):
        row[k] = common.median(row[k])
    rows.append(row)
    common.print_table(rows[-1:], COLUMNS)
  print()
  common.print_table(rows, COLUMNS, title="train step compile time (s), fresh process each")
  path = common.write_json(args.json, {"benchmark": "compile_time", "repeats": repeats,
                                       "results": rows})
  print(f"wrote {path}")
  return 0


COLUMNS = [("model", "model", "s"), ("cold_trace_lower_s", "cold build+trace", ".1f"),
           ("cold_compile_s", "cold compile", ".1f"), ("cold_first_step_s", "cold 1st step", ".1f"),
           ("warm_trace_lower_s", "warm build+trace", ".1f"),
           ("warm_compile_s", "warm compile", ".2f"), ("warm_first_step_s", "warm 1st step", ".1f")]

if __name__ == "__main__":
  sys.exit(main())
