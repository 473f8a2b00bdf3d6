"""What the command-line entry points share: flags, multi-host start-up, clean errors.

`experiments/vonet.py` and friends are three lines: they call `run(default_config)`, which
parses `--config FILE[:ARG]`, any number of `--config.field=value` overrides (typed, checked by
`jtopo.configs`), `--workdir` and the resume controls `--allow_config_change` and
`--resume_step`, starts `jax.distributed` when a cluster environment is present, and calls
`jtopo.train.train_and_evaluate`. A `JtopoError` (bad config, route, checkpoint, a
NaN loss, an interruption) is printed as one line, without a traceback, and the process exits
non-zero (2; 128 + signal number for SIGTERM/Ctrl-C).

Multi-host: on SLURM (`srun`, more than one task), Open MPI (`mpirun`), or with
`JAX_COORDINATOR_ADDRESS`, `JAX_NUM_PROCESSES` and `JAX_PROCESS_ID` set, every process calls
`jax.distributed.initialize()`; each reads its own shard of the data, only process 0 writes
logs and results, and Orbax writes the checkpoints collectively.
"""

from __future__ import annotations

import os
import sys
from typing import Callable, Sequence

from absl import app, flags, logging

from jtopo.errors import ConfigError, JtopoError

_CLUSTER_VARS = ("JAX_COORDINATOR_ADDRESS", "COORDINATOR_ADDRESS")


def cluster_environment() -> str | None:
  """The name of the cluster environment this process runs in, or None (a single process)."""
  if any(os.environ.get(v) for v in _CLUSTER_VARS):
    return "jax"
  if int(os.environ.get("SLURM_NTASKS", "1") or 1) > 1 and "SLURM_PROCID" in os.environ:
    return "slurm"
  if int(os.environ.get("OMPI_COMM_WORLD_SIZE", "1") or 1) > 1:
    return "mpi"
  return None


def maybe_initialize_distributed() -> bool:
  """Calls `jax.distributed.initialize()` when a cluster environment is present."""
  env = cluster_environment()
  if env is None:
    return False
  import jax

  if env == "jax":
    addr = os.environ.get("JAX_COORDINATOR_ADDRESS") or os.environ["COORDINATOR_ADDRESS"]
    ids = {}
    for var in ("JAX_NUM_PROCESSES", "JAX_PROCESS_ID"):
      try:
        ids[var] = int(os.environ[var])
      except (KeyError, ValueError):
        # A half-set cluster environment would otherwise end in a KeyError traceback.
        raise ConfigError(None, f"the coordinator address is set ({addr}), so {var} must be "
                          f"an integer, got {os.environ.get(var)!r}", key=var) from None
    jax.distributed.initialize(coordinator_address=addr,
                               num_processes=ids["JAX_NUM_PROCESSES"],
                               process_id=ids["JAX_PROCESS_ID"])
  else:
    jax.distributed.initialize()  # SLURM / Open MPI are detected by JAX itself
  return True


_FLAGS = ("config", "workdir", "allow_config_change", "resume_step")


def _define_flags(default_config: str):
  if "config" not in flags.FLAGS:
    flags.DEFINE_string("config", default_config,
                        "config file and variant, e.g. experiments/configs/vonet.py:quick; "
                        "override fields with --config.field=value")
    flags.DEFINE_string("workdir", None, "where checkpoints, metrics and results go")
    flags.DEFINE_bool("allow_config_change", False,
                      "let a resumed run change num_steps, num_epochs or the evaluation fields "
                      "(recorded in config_changes.jsonl); other fields cannot change")
    flags.DEFINE_integer("resume_step", None,
                         "resume from this saved step instead of the latest (e.g. the last "
                         "intact one before a damaged checkpoint)")
  # absl's --help lists the main module's key flags: make these the entry point's own.
  for name in _FLAGS:
    flags.FLAGS.register_key_flag_for_module(sys.argv[0], flags.FLAGS[name])


def run(default_config: str, main: Callable | None = None, argv: Sequence[str] | None = None):
  """Parses flags and runs `main(config, workdir)` (default: `train_and_evaluate`); exits."""
  _define_flags(default_config)
  overrides: list[str] = []

  def parse(args):
    from jtopo import configs
    rest, found = configs.split_argv(args)
    overrides.extend(found)
    return flags.FLAGS(rest)

  def app_main(_):
    if not flags.FLAGS["verbosity"].present:
      logging.set_verbosity(logging.WARNING)  # Orbax logs every save at INFO
    resume = {"allow_config_change": flags.FLAGS.allow_config_change,
              "resume_step": flags.FLAGS.resume_step}
    sys.exit(execute(flags.FLAGS.config, overrides, flags.FLAGS.workdir, main, resume))

  app.run(app_main, argv=list(argv) if argv is not None else None, flags_parser=parse)


def execute(config_spec: str, overrides: Sequence[str], workdir: str | None,
            main: Callable | None = None, resume: dict | None = None) -> int:
  """Loads the config, starts JAX (distributed if needed) and runs; returns the exit status.

  `resume` (`allow_config_change`, `resume_step`) goes to `train_and_evaluate` when `main` is
  the default; a custom `main` trains nothing to resume and takes none.
  """
  try:
    from jtopo import configs

    config = configs.load(config_spec, overrides)
    if not workdir:
      name = os.path.splitext(os.path.basename(config_spec.partition(":")[0]))[0]
      variant = config_spec.partition(":")[2].replace(",", "_") or "default"
      workdir = os.path.join("runs", f"{name}_{variant}")
    maybe_initialize_distributed()
    import jtopo

    jtopo.enable_compilation_cache()
    if main is None:
      from jtopo.train import train_and_evaluate

      train_and_evaluate(config, workdir, **(resume or {}))
    else:
      given = [k for k, v in (resume or {}).items() if v not in (None, False)]
      if given:
        raise ConfigError(None, "this command resumes no training run", key=given[0])
      main(config, workdir)
    return 0
  except JtopoError as e:
    print(f"error: {e}", file=sys.stderr)
    signum = getattr(e, "signum", None)
    return 128 + int(signum) if signum else 2
  except KeyboardInterrupt:
    print("error: interrupted", file=sys.stderr)
    return 130
