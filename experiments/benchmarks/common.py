"""Shared pieces of the speed benchmarks: timing, RSS, the matmul peak, tables, JSON.

The benchmarks expect a shared machine whose load changes from second to second (a 2-core CPU
beside other jobs), so they never compare absolute times taken at different moments: the jtopo
side and the reference side run interleaved in one process (`interleaved`), each timing is the
median of several repeats, and the figure reported is their ratio.
"""

from __future__ import annotations

import argparse
import datetime
import json
import os
import pathlib
import platform
import resource
import statistics
import subprocess
import sys
import threading
import time
from typing import Callable, Sequence

import numpy as np

from jtopo import tables

DEFAULT_DIR = pathlib.Path("runs") / "benchmarks"
REPO = pathlib.Path(__file__).resolve().parents[2]


def add_common_args(p: argparse.ArgumentParser, name: str) -> None:
  """`--json` (default `runs/benchmarks/<name>.json`), `--quick`, `--repeats`."""
  p.add_argument("--json", default=str(DEFAULT_DIR / f"{name}.json"),
                 help="where to write the results (default: %(default)s)")
  p.add_argument("--quick", action="store_true",
                 help="tiny sizes and few repeats: seconds, for tests and a first look")
  p.add_argument("--repeats", type=int, default=None, help="timed repeats (median reported)")


def machine() -> dict:
  """What the numbers were measured on, written into every JSON."""
  info = {"date_utc": datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds"),
          "platform": platform.platform(), "python": platform.python_version(),
          "cpus": os.cpu_count(), "processor": _cpu_model()}
  try:
    info["load_avg_1m"] = os.getloadavg()[0]
  except OSError:
    pass
  try:
    import jax  # pylint: disable=g-import-not-at-top
    info["jax"] = jax.__version__
    info["jax_backend"] = jax.default_backend()
    info["devices"] = [str(d) for d in jax.devices()]
  except ImportError:
    pass
  return info


def _cpu_model() -> str:
  try:
    for line in pathlib.Path("/proc/cpuinfo").read_text().splitlines():
      if line.startswith("model name"):
        return line.split(":", 1)[1].strip()
  except OSError:
    pass
  return platform.processor()


def write_json(path, payload: dict) -> pathlib.Path:
  """Writes `payload` plus `machine` as indented JSON, creating the folder."""
  path = pathlib.Path(path)
  path.parent.mkdir(parents=True, exist_ok=True)
  payload = {"machine": machine(), **payload}
  path.write_text(json.dumps(payload, indent=2, default=_jsonable) + "\n")
  return path


def _jsonable(x):
  if isinstance(x, (np.floating, np.integer)):
    return x.item()
  if isinstance(x, np.ndarray):
    return x.tolist()
  return str(x)


def print_table(rows: Sequence[dict], columns: Sequence[tuple[str, str, str]],
                title: str = "") -> None:
  """Prints `rows` as an aligned table; `columns` are `(key, header, format)` triples."""
  cells = [["-" if v is None or (isinstance(v, float) and np.isnan(v)) else format(v, fmt)
            for v, fmt in ((r.get(key), fmt) for key, _, fmt in columns)] for r in rows]
  print(tables.format_table([h for _, h, _ in columns], cells,
                            align=">", title=title), flush=True)


# ----------------------------------------------------------------------------- timing

def time_call(fn: Callable[[], object], repeats: int, warmup: int = 1) -> list[float]:
  """Wall seconds of `repeats` calls of `fn` (which must block until its result is ready)."""
  for _ in range(warmup):
    fn()
  out = []
  for _ in range(repeats):
    t0 = time.perf_counter()
    fn()
    out.append(time.perf_counter() - t0)
  return out


def interleaved(fns: dict[str, Callable[[], object]], repeats: int, warmup: int = 1
                ) -> dict[str, list[float]]:
  """Times several functions alternately (a, b, a, b, ...) so load changes hit all alike."""
  for _ in range(warmup):
    for fn in fns.values():
      fn()
  times = {k: [] for k in fns}
  for _ in range(repeats):
    for k, fn in fns.items():
      t0 = time.perf_counter()
      fn()
      times[k].append(time.perf_counter() - t0)
  return times


def median(xs: Sequence[float]) -> float:
  return float(statistics.median(xs)) if xs else float("nan")


def spread(xs: Sequence[float]) -> float:
  """Interquartile range over the median: how noisy a timing was."""
  if len(xs) < 2:
    return 0.0
  q1, q3 = np.percentile(xs, [25, 75])
  return float((q3 - q1) / max(np.median(xs), 1e-12))


# ----------------------------------------------------------------------------- memory

def rss_mb() -> float:
  """The process's current resident set size in MB (Linux `/proc`, else the peak)."""
  try:
    with open("/proc/self/statm") as f:
      return int(f.read().split()[1]) * os.sysconf("SC_PAGE_SIZE") / 2**20
  except OSError:
    return peak_rss_mb()


def peak_rss_mb() -> float:
  """The process's peak resident set size in MB since it started."""
  return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


class RssSampler:
  """Samples the RSS every `interval_s` in a thread; `peak_mb` is the highest seen.

  `ru_maxrss` only knows the whole process's high-water mark; the sampler gives the peak while
  one framework's steps run, after the other's have run in the same process.
  """

  def __init__(self, interval_s: float = 0.01):
    self.interval_s = interval_s
    self.peak_mb = 0.0
    self._stop = threading.Event()
    self._thread = threading.Thread(target=self._run, daemon=True)

  def _run(self):
    while not self._stop.is_set():
      self.peak_mb = max(self.peak_mb, rss_mb())
      self._stop.wait(self.interval_s)

  def __enter__(self):
    self.peak_mb = rss_mb()
    self._thread.start()
    return self

  def __exit__(self, *exc):
    self._stop.set()
    self._thread.join()
    self.peak_mb = max(self.peak_mb, rss_mb())


# ----------------------------------------------------------------------------- matmul peak

def matmul_peak(n: int = 1024, repeats: int = 7, torch_too: bool = True) -> dict:
  """float32 GFLOP/s of an `n x n` matrix product in XLA (and PyTorch), measured now.

  The achieved fraction of this peak is the honest measure of a network's speed on a machine
  whose clock and load are unknown: both are measured in the same minute.
  """
  import jax  # pylint: disable=g-import-not-at-top
  import jax.numpy as jnp  # pylint: disable=g-import-not-at-top
  a = jax.random.normal(jax.random.key(0), (n, n), jnp.float32)
  b = jax.random.normal(jax.random.key(1), (n, n), jnp.float32)
  mm = jax.jit(jnp.dot)
  fns = {"jax": lambda: mm(a, b).block_until_ready()}
  if torch_too:
    try:
      import torch  # pylint: disable=g-import-not-at-top
      ta, tb = torch.from_numpy(np.array(a)), torch.from_numpy(np.array(b))
      fns["torch"] = lambda: torch.mm(ta, tb)
    except ImportError:
      pass
  times = interleaved(fns, repeats, warmup=2)
  flops = 2.0 * n ** 3
  out = {f"{k}_gflops": flops / min(v) / 1e9 for k, v in times.items()}
  out["peak_gflops"] = max(out.values())
  out["n"] = n
  return out


def compiled_flops(compiled) -> float:
  """FLOPs XLA counts for one call of a compiled function (`cost_analysis()`), NaN if absent."""
  try:
    cost = compiled.cost_analysis()
  except Exception:  # pylint: disable=broad-except
    return float("nan")
  if isinstance(cost, (list, tuple)):
    cost = cost[0] if cost else {}
  return float((cost or {}).get("flops", float("nan")))


# ----------------------------------------------------------------------------- subprocesses

def run_module(module: str, args: Sequence[str], env: dict | None = None,
               timeout: float | None = None) -> subprocess.CompletedProcess:
  """Runs `python -m module args...` from the repository root (so `experiments` imports)."""
  full_env = dict(os.environ)
  full_env.update(env or {})
  full_env["PYTHONPATH"] = os.pathsep.join(
      [str(REPO), *filter(None, [full_env.get("PYTHONPATH")])])
  return subprocess.run([sys.executable, "-m", module, *args], cwd=REPO, env=full_env,
                        capture_output=True, text=True, timeout=timeout, check=False)


def set_threads(threads: int | None) -> int:
  """Makes PyTorch use as many threads as XLA (all cores unless `threads`)."""
  n = threads or os.cpu_count() or 1
  try:
    import torch  # pylint: disable=g-import-not-at-top
    torch.set_num_threads(n)
  except ImportError:
    pass
  return n
