"""Training throughput of VONet and LocNet-121, jtopo against the same network in PyTorch.

    python -m experiments.benchmarks.train_throughput                 # all four models
    python -m experiments.benchmarks.train_throughput --models vonet_quick --repeats 9
    python -m experiments.benchmarks.train_throughput --quick         # tiny, seconds

For each model it builds jtopo's real train step (`jtopo.train.steps.Trainer`: the pure jitted
step with the loss of Eq. 1 or cross-entropy and the paper's optimiser) and the identical
network in PyTorch (`torch_models.py`, CPU, channels_last, same batch, same optimiser, same
threads), then times their steps alternately in one process and reports examples/s of each,
`ratio_jtopo_over_torch` (> 1: jtopo faster), the FLOPs per step from XLA's cost analysis, the
fraction of the machine's float32 matmul peak (measured in the same run) each reaches, and the
RSS each framework's training adds. Each model runs in its own subprocess (unless
`--in-process`), so one model's memory does not inflate the next one's.

Threads: by default PyTorch gets as many threads as there are cores, like XLA. On a machine
other processes load beyond its cores, PyTorch's OpenMP threads wait on each other and its 2-thread
step ran 9-17x slower than its 1-thread step here (XLA's thread pool does not collapse that way),
which flatters jtopo; `--threads 1` gives the fair comparison there (measured 2026-12-14).
"""

from __future__ import annotations

import argparse
import json
import sys
import time

import numpy as np

from experiments.benchmarks import common

# name -> (jtopo model, config module:variant for the architecture, image HxW, batch).
# VONet's batch is pairs; the paper trains with batch 2 at 384x512.
MODELS = {
    "vonet_quick": ("vonet", "vonet:quick", (96, 128), 8),
    "vonet_paper": ("vonet", "vonet:paper", (384, 512), 2),
    "locnet121_224": ("locnet121", "locnet:quick", (224, 224), 8),
    "locnet121_128x96": ("locnet121", "locnet:quick", (96, 128), 8),
    "locnet121_quick": ("locnet121", "locnet:quick", (48, 64), 16),  # the quick runs' input
}
QUICK_MODELS = {
    "vonet_smoke": ("vonet", "vonet:smoke", (32, 32), 2),
    "locnet_smoke": ("locnet121", "locnet:smoke", (32, 32), 2),
}
NUM_PLACES = 100


def model_kwargs(config_spec: str) -> dict:
  """The architecture fields of an experiment config (`"vonet:quick"`)."""
  import importlib  # pylint: disable=g-import-not-at-top
  module, variant = config_spec.split(":")
  cfg = importlib.import_module(f"experiments.configs.{module}").get_config(variant)
  kw = {k: (tuple(v) if isinstance(v, list) else v) for k, v in cfg.model_kwargs.items()}
  return kw, cfg


def _batch(kind: str, hw, batch: int, channels: int = 3, seed: int = 0) -> dict:
  rng = np.random.default_rng(seed)
  img = lambda: rng.uniform(0, 1, (batch, *hw, channels)).astype(np.float32)
  if kind == "vo":
    th = rng.uniform(-0.3, 0.3, batch)
    tgt = np.stack([rng.normal(0, 1, batch), rng.normal(0, 0.2, batch), np.sin(th),
                    np.cos(th)], -1).astype(np.float32)
    return {"img_prev": img(), "img_cur": img(), "target": tgt}
  return {"image": img(), "label": rng.integers(0, NUM_PLACES, batch).astype(np.int32)}


def jtopo_side(name: str, hw, batch: int, kw: dict, cfg, impl: str | None = None):
  """Builds jtopo's train step; returns `(step_fn, info)` where `step_fn()` runs one update.

  `impl` picks the dense blocks' implementation (`"buffer"`, the default, or the textbook
  `"concat"`), for measuring what the preallocated buffer gains.
  """
  import jax  # pylint: disable=g-import-not-at-top
  import optax  # pylint: disable=g-import-not-at-top
  from jtopo import models, pure  # pylint: disable=g-import-not-at-top
  from jtopo.train import steps  # pylint: disable=g-import-not-at-top
  task = models.MODELS[name].task
  if task == "place":
    kw = dict(kw, num_places=NUM_PLACES)
  if impl:
    kw = dict(kw, impl=impl)
  model = models.init_model(name, seed=0, **kw)  # as the training runs build it
  model_def, params, model_state = pure.split_model(model, task)
  del model
  tx = (optax.adam(cfg.learning_rate) if cfg.optimizer == "adam" else
        optax.sgd(cfg.learning_rate, momentum=cfg.momentum, nesterov=cfg.nesterov))
  trainer = steps.Trainer(model_def, tx, steps.make_loss_fn(task, cfg.loss, cfg.beta),
                          learning_rate=cfg.learning_rate)
  box = [trainer.init_state(params, model_state)]
  data = trainer.shard_batch(_batch(task, hw, batch))
  t0 = time.perf_counter()
  compiled = trainer.train_step.lower(box[0], data).compile()
  compile_s = time.perf_counter() - t0
  flops = common.compiled_flops(compiled)

  def step():
    box[0], metrics = compiled(box[0], data)
    jax.block_until_ready(metrics["loss"])

  return step, {"params": pure.count_params(params), "flops_per_step": flops,
                "compile_s": compile_s}


def torch_side(name: str, hw, batch: int, kw: dict, cfg, threads: int):
  """The same network and optimiser in PyTorch; returns `(step_fn, info)`."""
  import torch  # pylint: disable=g-import-not-at-top
  from experiments.benchmarks import torch_models as tm  # pylint: disable=g-import-not-at-top
  common.set_threads(threads)
  torch.manual_seed(0)
  task = "vo" if name == "vonet" else "place"
  if task == "vo":
    net = tm.VONet(**kw)
  else:
    net = tm.LocNet(NUM_PLACES, depth=int(name[-3:]), **kw)
  net = net.to(memory_format=torch.channels_last).train()
  opt = (torch.optim.Adam(net.parameters(), lr=cfg.learning_rate) if cfg.optimizer == "adam"
         else torch.optim.SGD(net.parameters(), lr=cfg.learning_rate, momentum=cfg.momentum,
                              nesterov=cfg.nesterov))
  b = _batch(task, hw, batch)
  nchw = lambda a: torch.from_numpy(a.transpose(0, 3, 1, 2).copy()).contiguous(
      memory_format=torch.channels_last)
  if task == "vo":
    inputs = (nchw(b["img_prev"]), nchw(b["img_cur"]))
    target = torch.from_numpy(b["target"])
    loss_fn = lambda out: tm.vo_loss(out, target, cfg.beta)
  else:
    inputs = (nchw(b["image"]),)
    target = torch.from_numpy(b["label"]).long()
    loss_fn = lambda out: torch.nn.functional.cross_entropy(out, target)

  def step():
    opt.zero_grad(set_to_none=True)
    loss = loss_fn(net(*inputs))
    loss.backward()
    opt.step()
    return float(loss.detach())

  return step, {"params": tm.count_params(net)}


def bench_model(key: str, spec, repeats: int, threads: int, peak: dict, *,
                with_torch: bool = True, concat: bool = False) -> dict:
  """One row: both frameworks' step times (interleaved), their ratio, FLOPs, RSS."""
  name, config_spec, hw, batch = spec
  kw, cfg = model_kwargs(config_spec)
  row = {"model": key, "network": name, "config": config_spec, "image_hw": list(hw),
         "batch": batch}
  base = common.rss_mb()
  with common.RssSampler() as s:
    j_step, info = jtopo_side(name, hw, batch, kw, cfg)
    j_step()
    j_step()
  row.update(jtopo_params=info["params"], flops_per_step=info["flops_per_step"],
             jtopo_compile_s=info["compile_s"], jtopo_rss_mb=s.peak_mb - base)
  fns = {"jtopo": j_step}
  if concat:  # the same network with textbook concatenating dense blocks
    fns["jtopo_concat"], _ = jtopo_side(name, hw, batch, kw, cfg, impl="concat")
    fns["jtopo_concat"]()
  have_torch = with_torch
  try:
    import torch  # pylint: disable=g-import-not-at-top,unused-import
  except ImportError:
    have_torch = False
  if have_torch:
    base = common.rss_mb()
    with common.RssSampler() as s:
      t_step, tinfo = torch_side(name, hw, batch, kw, cfg, threads)
      t_step()
      t_step()
    row.update(torch_params=tinfo["params"], torch_rss_mb=s.peak_mb - base)
    fns["torch"] = t_step
  times = common.interleaved(fns, repeats, warmup=0)
  for k, v in times.items():
    t = common.median(v)
    row[f"{k}_step_s"] = t
    row[f"{k}_step_spread"] = common.spread(v)
    row[f"{k}_examples_per_s"] = batch / t
    row[f"{k}_gflops"] = row["flops_per_step"] / t / 1e9
    row[f"{k}_peak_fraction"] = row[f"{k}_gflops"] / peak["peak_gflops"]
  if concat:
    row["speedup_buffer_over_concat"] = row["jtopo_concat_step_s"] / row["jtopo_step_s"]
  if have_torch:
    row["ratio_jtopo_over_torch"] = row["jtopo_examples_per_s"] / row["torch_examples_per_s"]
  row["process_peak_rss_mb"] = common.peak_rss_mb()
  return row


COLUMNS = [("model", "model", "s"), ("image_hw", "HxW", "s"), ("batch", "batch", "d"),
           ("jtopo_examples_per_s", "jtopo ex/s", ".2f"),
           ("torch_examples_per_s", "torch ex/s", ".2f"),
           ("ratio_jtopo_over_torch", "ratio", ".2f"),
           ("flops_per_step", "GFLOP/step", ".1f"),
           ("jtopo_peak_fraction", "jtopo %peak", ".0%"),
           ("torch_peak_fraction", "torch %peak", ".0%"),
           ("jtopo_rss_mb", "jtopo RSS MB", ".0f"), ("torch_rss_mb", "torch RSS MB", ".0f"),
           ("jtopo_compile_s", "compile s", ".1f"),
           ("speedup_buffer_over_concat", "buffer/concat", ".2f")]


def print_rows(rows, peak):
  shown = [dict(r, image_hw="x".join(map(str, r["image_hw"])),
                flops_per_step=r["flops_per_step"] / 1e9) for r in rows]
  common.print_table(shown, COLUMNS, title=(
      f"train step throughput (median of interleaved steps); matmul peak "
      f"{peak['peak_gflops']:.0f} GFLOP/s"))


def main(argv=None) -> int:
  p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
  common.add_common_args(p, "train_throughput")
  p.add_argument("--models", default="", help=f"comma-separated subset of {sorted(MODELS)}")
  p.add_argument("--threads", type=int, default=None, help="torch threads (default: all cores)")
  p.add_argument("--in-process", action="store_true",
                 help="run every model in this process (default with --quick)")
  p.add_argument("--no-torch", action="store_true", help="time the jtopo side only")
  p.add_argument("--compare-concat", action="store_true",
                 help="also time jtopo with textbook concatenating dense blocks")
  p.add_argument("--child", action="store_true", help=argparse.SUPPRESS)
  args = p.parse_args(argv)
  import jtopo  # pylint: disable=g-import-not-at-top
  jtopo.enable_compilation_cache()
  table = QUICK_MODELS if args.quick else MODELS
  keys = [k for k in args.models.split(",") if k] or list(table)
  specs = {**MODELS, **QUICK_MODELS}
  unknown = [k for k in keys if k not in specs]
  if unknown:
    print(f"error: unknown models {unknown}; known: {sorted(specs)}", file=sys.stderr)
    return 2
  repeats = args.repeats or (2 if args.quick else 7)
  threads = common.set_threads(args.threads)
  peak = common.matmul_peak(256 if args.quick else 1024, repeats=3 if args.quick else 7)
  rows = []
  for key in keys:
    if args.in_process or args.quick or args.child:
      rows.append(bench_model(key, specs[key], repeats, threads, peak,
                              with_torch=not args.no_torch, concat=args.compare_concat))
    else:
      # One subprocess per model: its RSS and allocator state are its own.
      out = common.DEFAULT_DIR / f".train_throughput.{key}.json"
      extra = ["--threads", str(args.threads)] if args.threads else []
      extra += ["--no-torch"] * args.no_torch + ["--compare-concat"] * args.compare_concat
      r = common.run_module("experiments.benchmarks.train_throughput",
                            ["--child", "--models", key, "--repeats", str(repeats),
                             "--json", str(out), *extra])
      if r.returncode:
        print(r.stdout + r.stderr, file=sys.stderr)
        return r.returncode
      rows.extend(json.loads((common.REPO / out).read_text())["results"])
    print_rows(rows[-1:], peak)
  if not args.child:
    print()
    print_rows(rows, peak)
  path = common.write_json(args.json, {"benchmark": "train_throughput", "repeats": repeats,
                                       "threads": threads, "matmul_peak": peak,
                                       "results": rows})
  print(f"wrote {path}")
  return 0


if __name__ == "__main__":
  sys.exit(main())
