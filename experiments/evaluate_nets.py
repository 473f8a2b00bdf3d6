r"""Evaluates trained workdirs on other runs, routes or ViZDoom conditions, printing one table:

  python -m experiments.evaluate_nets --workdir runs/quick/vonet --workdir runs/quick/deepvo \
      [--conditions clean,monsters,light,both | --route ROUTE_DIR] [--run query_run] \
      [--mirror_average]

`--mirror_average` also evaluates each VO network with every prediction averaged with that of
the pair mirrored left to right (`jtopo.inference.mirror_averaged`), a row beside its plain
one.
"""

import sys

from absl import app, flags, logging

from jtopo.errors import JtopoError

flags.DEFINE_multi_string("workdir", [], "trained workdirs (repeat)")
flags.DEFINE_string("route", None, "route folder to evaluate on (default: the training route)")
flags.DEFINE_list("conditions", [], "ViZDoom query conditions to render and evaluate on")
flags.DEFINE_string("run", "query_run", "traversal to evaluate on")
flags.DEFINE_bool("mirror_average", False, "also evaluate VO networks with their predictions "
                  "averaged with those of the mirrored pairs")
FLAGS = flags.FLAGS


def main(_):
  if not FLAGS["verbosity"].present:
    logging.set_verbosity(logging.WARNING)
  import jtopo
  from jtopo.train import evaluation, reevaluation

  jtopo.enable_compilation_cache()
  rows = []
  try:
    if not FLAGS.workdir:
      raise JtopoError("--workdir: give at least one trained workdir (repeat --workdir for "
                       "more)")
    if FLAGS.conditions:
      from jtopo import sim
      for cond in FLAGS.conditions:
        sim.conditions.resolve_conditions(cond, "--conditions")
    for wd in FLAGS.workdir:
      for cond in (FLAGS.conditions or [None]):
        r = reevaluation.evaluate_workdir(wd, route=FLAGS.route, eval_run=FLAGS.run,
                                          query_conditions=cond)
        r["overrides"] = {"condition": cond or "-", "mirror": "-"}
        rows.append(r)
        if FLAGS.mirror_average and r["task"] == "vo":
          r = reevaluation.evaluate_workdir(wd, route=FLAGS.route, eval_run=FLAGS.run,
                                            query_conditions=cond, mirror_average=True)
          r["overrides"] = {"condition": cond or "-", "mirror": "yes"}
          rows.append(r)
  except JtopoError as e:
    print(f"error: {e}", file=sys.stderr)
    sys.exit(2)
  extra = ["condition"] + (["mirror"] if FLAGS.mirror_average else [])
  print(evaluation.format_tables(rows, extra_columns=extra))
  for r in rows:
    if r.get("warning"):
      print(f"warning: {r['tag']}: {r['warning']}", file=sys.stderr)
    warning = evaluation.collapse_warning(r)
    if warning:
      print(f"{warning} [{r['overrides']['condition']}]")


if __name__ == "__main__":
  app.run(main)
