"""The train step (one compilation, determinism, NaN handling) and checkpoints (round trip,
resume = uninterrupted run, restore errors)."""

from __future__ import annotations

import json
import pathlib

import chex
import grain
import jax
import jax.numpy as jnp
import ml_collections
import numpy as np
import optax
import pytest
from flax import nnx

from jtopo import checkpoints, configs, models, pure
from jtopo.errors import CheckpointError, ConfigError, NumericalError
from jtopo.train import checks, hooks, input_pipeline, loop, optim, steps
from jtopo.train import workdir as workdir_lib
from tests import synthetic_routes

REPO = pathlib.Path(__file__).resolve().parent.parent
TINY_VONET = dict(stem_features=(4, 8), block_layers=(1, 1, 1), fusion_layers=1, growth_rate=4,
                  spp_levels=(1, 2), hidden=16, head_hidden=8)
HW = (24, 32)


def make_trainer(kwargs=TINY_VONET, lr=1e-3, seed=0):
  net = models.build_model("vonet", rngs=nnx.Rngs(seed), **kwargs)
  model_def, params, model_state = pure.split_model(net, "vo")
  trainer = steps.Trainer(model_def, optax.adam(lr), steps.make_loss_fn("vo"),
                          learning_rate=lr)
  return trainer, params, model_state


def make_batch(i, b=2, hw=HW, nan=False):
  rng = np.random.default_rng(i)
  target = rng.normal(size=(b, 4)).astype(np.float32)
  if nan:
    target[0, 0] = np.nan
  return {"img_prev": rng.random((b, *hw, 3), np.float32),
          "img_cur": rng.random((b, *hw, 3), np.float32), "target": target,
          "frame": np.arange(b, dtype=np.int32)}


@pytest.fixture(scope="module")
def tiny():
  return make_trainer()


def _equal(a, b):
  return all(jax.tree.leaves(jax.tree.map(lambda x, y: bool(np.array_equal(x, y)), a, b)))


def test_train_step_compiles_once_per_run(tiny):
  trainer, params, model_state = tiny
  state = trainer.init_state(params, model_state)
  counted = jax.jit(chex.assert_max_traces(trainer._train_step, n=1))
  for i in range(3):
    state, m = trainer.train_step(state, trainer.shard_batch(make_batch(i)))
    assert set(m) >= {"loss", "loss_translation", "loss_rotation", "grad_norm", "finite"}
    counted(state, trainer.shard_batch(make_batch(i)))
  assert trainer.num_traces["train_step"] == 2  # ours and the chex-wrapped copy, once each
  assert int(state.step) == 3
  # The counter would catch a retrace: another batch shape traces again.
  trainer.train_step(state, trainer.shard_batch(make_batch(9, b=4)))
  assert trainer.num_traces["train_step"] == 3


def test_train_step_is_reproducible_and_dropout_follows_the_step():
  t1, p1, s1 = make_trainer()
  t2, p2, s2 = make_trainer()
  a, b = t1.init_state(p1, s1), t2.init_state(p2, s2)
  for i in range(2):
    a, ma = t1.train_step(a, t1.shard_batch(make_batch(i)))
    b, mb = t2.train_step(b, t2.shard_batch(make_batch(i)))
  assert _equal(a.params, b.params) and float(ma["loss"]) == float(mb["loss"])
  # The dropout keys are a function of the step: equal at one step, different at another.
  data = lambda step: [np.asarray(jax.random.key_data(x)) for x in jax.tree.leaves(
      pure.step_rngs(t1.model_def.rng_state, step)) if jax.dtypes.issubdtype(
          x.dtype, jax.dtypes.prng_key)]
  assert data(5) and all(np.array_equal(x, y) for x, y in zip(data(5), data(5)))
  assert not any(np.array_equal(x, y) for x, y in zip(data(5), data(6)))


def test_non_finite_step_keeps_state_and_reports(tiny):
  trainer, params, model_state = tiny
  state = trainer.init_state(params, model_state)
  before = jax.device_get(state.params)
  new, m = trainer.train_step(state, trainer.shard_batch(make_batch(0, nan=True)))
  assert not bool(m["finite"])
  assert int(new.step) == 0 and _equal(jax.device_get(new.params), before)


class ListIterator:
  """A checkpointable iterator over fixed batches (the data-iterator protocol of the loop)."""

  def __init__(self, batches):
    self.batches, self.i = batches, 0

  def __next__(self):
    b = self.batches[self.i]
    self.i += 1
    return b

  def get_state(self):
    return {"i": self.i}

  def set_state(self, s):
    self.i = int(s["i"])


def _loop_config(**kw):
  c = ml_collections.ConfigDict(dict(log_every_steps=1, checkpoint_every_steps=2, batch_size=2,
                                     progress=False, method="VONet"))
  c.update(kw)
  return c


def test_nan_stops_the_run_naming_the_step_and_keeps_the_last_good_checkpoint(tmp_path):
  trainer, params, model_state = make_trainer()
  meta = checkpoints.checkpoint_meta("vonet", TINY_VONET, "vo", params)
  ckpts = checkpoints.Checkpoints(tmp_path / "ckpt", meta=meta, max_to_keep=5)
  batches = [make_batch(i, nan=(i == 4)) for i in range(8)]  # step 5 sees a NaN target
  log = hooks.MetricsLog(tmp_path, enabled=True)
  with pytest.raises(NumericalError, match=r"step 5: non-finite loss.*last good checkpoint is "
                     r"step 4"):
    loop.train_loop(_loop_config(), trainer, trainer.init_state(params, model_state),
                    ListIterator(batches), ckpts=ckpts, log=log, total_steps=8,
                    steps_per_epoch=4)
  assert ckpts.all_steps() == [2, 4]
  restored = ckpts.restore(trainer.abstract_state(params, model_state))
  assert int(restored.step) == 4
  assert all(np.all(np.isfinite(x)) for x in jax.tree.leaves(restored.params))
  good = trainer.init_state(params, model_state)
  for b in batches[:4]:
    good, _ = trainer.train_step(good, trainer.shard_batch(b))
  assert _equal(jax.device_get(restored.params), jax.device_get(good.params))
  rows = [json.loads(l) for l in (tmp_path / "metrics.jsonl").read_text().splitlines()]
  assert [r["step"] for r in rows] == [1, 2, 3, 4]


def test_metrics_are_fetched_at_log_steps_and_a_nan_between_them_is_named(tmp_path):
  """Logging every 3 steps and saving every 2: the NaN of step 5 is found at the save of step
  6, before it is written, and named; the rows are the means of steps 1-3 only."""
  trainer, params, model_state = make_trainer()
  meta = checkpoints.checkpoint_meta("vonet", TINY_VONET, "vo", params)
  ckpts = checkpoints.Checkpoints(tmp_path / "ckpt", meta=meta, max_to_keep=5)
  batches = [make_batch(i, nan=(i == 4)) for i in range(8)]
  log = hooks.MetricsLog(tmp_path, enabled=True)
  with pytest.raises(NumericalError, match=r"step 5: non-finite loss.*last good checkpoint is "
                     r"step 4"):
    loop.train_loop(_loop_config(log_every_steps=3), trainer,
                    trainer.init_state(params, model_state), ListIterator(batches),
                    ckpts=ckpts, log=log, total_steps=8, steps_per_epoch=4)
  assert ckpts.all_steps() == [2, 4]
  rows = [json.loads(l) for l in (tmp_path / "metrics.jsonl").read_text().splitlines()]
  assert [r["step"] for r in rows] == [3]
  state, losses_seen = trainer.init_state(params, model_state), []
  for b in batches[:3]:
    state, m = trainer.train_step(state, trainer.shard_batch(b))
    losses_seen.append(float(m["loss"]))
  assert rows[0]["loss"] == pytest.approx(np.mean(losses_seen), rel=1e-12)


def test_async_checkpoints_are_complete_with_their_manifest(tmp_path):
  trainer, params, model_state = make_trainer()
  meta = checkpoints.checkpoint_meta("vonet", TINY_VONET, "vo", params)
  ckpts = checkpoints.Checkpoints(tmp_path / "ckpt", meta=meta, max_to_keep=5, async_save=True)
  batches = [make_batch(i) for i in range(4)]
  state, seconds = loop.train_loop(_loop_config(), trainer,
                                   trainer.init_state(params, model_state),
                                   ListIterator(batches), ckpts=ckpts,
                                   log=hooks.MetricsLog(tmp_path, enabled=True), total_steps=4,
                                   steps_per_epoch=4)
  assert int(state.step) == 4 and seconds > 0
  assert ckpts.all_steps() == [2, 4]
  for step in (2, 4):
    assert (tmp_path / "ckpt" / str(step) / checkpoints.MANIFEST).exists()
    assert checkpoints.verify_step(tmp_path / "ckpt" / str(step)) is None
  restored = ckpts.restore(trainer.abstract_state(params, model_state))
  assert int(restored.step) == 4 and _equal(jax.device_get(restored.params),
                                            jax.device_get(state.params))
  ckpts.close()


def _grain_iterator(n=32):
  ds = grain.MapDataset.range(n).map(lambda i: make_batch(int(i)))
  return iter(ds.to_iter_dataset())


def test_checkpoint_round_trip_with_optimizer_and_grain_position(tmp_path):
  trainer, params, model_state = make_trainer()
  meta = checkpoints.checkpoint_meta("vonet", TINY_VONET, "vo", params)
  ckpts = checkpoints.Checkpoints(tmp_path, meta=meta, max_to_keep=1)
  it = _grain_iterator()
  state = trainer.init_state(params, model_state)
  losses_seen = []
  for step in range(1, 4):
    state, m = trainer.train_step(state, trainer.shard_batch(next(it)))
    # Step 1 has the lowest recorded metric: kept as the best beside the latest one.
    ckpts.save(step, state, data_iter=it, metrics={"loss": -1.0 if step == 1 else 1.0 * step})
    losses_seen.append(float(m["loss"]))
  assert ckpts.all_steps() == [1, 3]
  expected_next = next(it)
  it2 = _grain_iterator()
  restored = ckpts.restore(trainer.abstract_state(params, model_state), data_iter=it2)
  assert int(restored.step) == 3
  assert _equal(jax.device_get(restored.params), jax.device_get(state.params))
  assert _equal(jax.device_get(restored.opt_state), jax.device_get(state.opt_state))
  assert _equal(jax.device_get(restored.model_state), jax.device_get(state.model_state))
  np.testing.assert_array_equal(next(it2)["target"], expected_next["target"])
  saved_params = jax.device_get(state.params)
  # Continuing from the restored state equals continuing from the original.
  b = trainer.shard_batch(expected_next)
  s1, _ = trainer.train_step(restored, b)
  s2, _ = trainer.train_step(state, trainer.shard_batch(expected_next))
  assert _equal(jax.device_get(s1.params), jax.device_get(s2.params))
  ckpts.close()
  # Inference loads only the model part.
  net = checkpoints.load(tmp_path)
  assert net.step == 3 and _equal(net.params, saved_params)


def test_restoring_another_architecture_names_the_key(tmp_path):
  trainer, params, model_state = make_trainer()
  meta = checkpoints.checkpoint_meta("vonet", TINY_VONET, "vo", params)
  ckpts = checkpoints.Checkpoints(tmp_path, meta=meta)
  ckpts.save(1, trainer.init_state(params, model_state))
  wider = dict(TINY_VONET, growth_rate=6)
  t2, p2, s2 = make_trainer(wider)
  other = checkpoints.Checkpoints(tmp_path, meta=checkpoints.checkpoint_meta(
      "vonet", wider, "vo", p2))
  with pytest.raises(CheckpointError, match=r"\[params/[^\]]+\].*shape"):
    other.restore(t2.abstract_state(p2, s2))
  deepvo = models.build_model("deepvo", rngs=nnx.Rngs(0), widths=(4, 8, 8, 8, 8),
                              hidden=(16, 8), pool_size=2)
  _, p3, s3 = pure.split_model(deepvo, "vo")
  third = checkpoints.Checkpoints(tmp_path, meta=checkpoints.checkpoint_meta(
      "deepvo", {}, "vo", p3))
  with pytest.raises(CheckpointError, match=r"params/.*holds model 'vonet', this run builds "
                     r"'deepvo'"):
    third.check(1)


def test_restoring_a_newer_format_names_the_key(tmp_path):
  trainer, params, model_state = make_trainer()
  meta = checkpoints.checkpoint_meta("vonet", TINY_VONET, "vo", params)
  ckpts = checkpoints.Checkpoints(tmp_path, meta=meta)
  ckpts.save(1, trainer.init_state(params, model_state))
  ckpts.close()
  meta_file = tmp_path / "1" / "meta" / "metadata"
  obj = json.loads(meta_file.read_text())
  obj["format_version"] = checkpoints.FORMAT_VERSION + 1
  meta_file.write_text(json.dumps(obj))
  checkpoints.write_manifest(tmp_path / "1")  # as the newer jtopo that wrote it would
  with pytest.raises(CheckpointError, match=r"\[format_version\].*newer"):
    checkpoints.Checkpoints(tmp_path, meta=meta).restore(
        trainer.abstract_state(params, model_state))
  with pytest.raises(CheckpointError, match="format_version"):
    checkpoints.load(tmp_path)


@pytest.fixture(scope="module")
def smoke_route(tmp_path_factory):
  root = tmp_path_factory.mktemp("route") / "route"
  return synthetic_routes.make_route(root, n_map=24, n_query=16, step_m=0.5, hw=(48, 64))


def _smoke_config(route, **overrides):
  c = configs.load(str(REPO / "experiments/configs/vonet.py") + ":smoke",
                   [f"route={route}"] + [f"{k}={v}" for k, v in overrides.items()])
  return c


def _metric_steps(workdir, kind="train"):
  rows = [json.loads(l) for l in (workdir / "metrics.jsonl").read_text().splitlines()]
  return [r["step"] for r in rows if r["kind"] == kind]


def test_resumed_run_equals_uninterrupted_run(smoke_route, tmp_path):
  full = loop.train_and_evaluate(_smoke_config(smoke_route, num_steps=4), tmp_path / "full")
  split = tmp_path / "split"
  loop.train_and_evaluate(_smoke_config(smoke_route, num_steps=2), split)
  recorded = (split / "config.json").read_bytes()
  # A longer run is a config change: refused unless allowed, then recorded beside config.json.
  with pytest.raises(ConfigError, match=r"config.json \[num_steps\]: the checkpoint \(step 2\) "
                     r"was trained with another config: num_steps 2 -> 4; pass "
                     r"--allow_config_change"):
    loop.train_and_evaluate(_smoke_config(smoke_route, num_steps=4), split)
  resumed = loop.train_and_evaluate(_smoke_config(smoke_route, num_steps=4), split,
                                    allow_config_change=True)
  assert full["train_steps"] == resumed["train_steps"] == 4
  a, b = checkpoints.load(tmp_path / "full"), checkpoints.load(split)
  assert a.step == b.step == 4
  assert _equal(a.params, b.params) and _equal(a.model_state, b.model_state)
  assert full["t_err_percent"] == resumed["t_err_percent"]
  assert json.loads((tmp_path / "full" / "config.json").read_text())["num_steps"] == 4
  assert (split / "config.json").read_bytes() == recorded  # how steps 1-2 were trained
  changes = [json.loads(l) for l in (split / "config_changes.jsonl").read_text().splitlines()]
  assert [(c["step"], c["changes"]) for c in changes] == [(2, {"num_steps": [2, 4]})]
  assert workdir_lib.read_config(split)["num_steps"] == 4
  # The same command again: the config in force is config.json with the recorded change.
  again = loop.train_and_evaluate(_smoke_config(smoke_route, num_steps=4), split)
  assert again["train_steps"] == 4
  assert _metric_steps(split) == [1, 2, 3, 4]


def test_resume_with_another_config_is_refused_naming_the_keys(smoke_route, tmp_path):
  wd = tmp_path / "run"
  loop.train_and_evaluate(_smoke_config(smoke_route, num_steps=2), wd)
  files = lambda: {p.name: p.read_bytes() for p in wd.iterdir() if p.is_file()
                   and p.name != ".lock"}
  before = files()
  before_steps = checkpoints.saved_steps(wd / "checkpoints")
  for allow in (False, True):  # the learning rate and batch size never change on a resume
    with pytest.raises(ConfigError) as e:
      loop.train_and_evaluate(_smoke_config(smoke_route, num_steps=2, learning_rate=0.1,
                                            batch_size=4), wd, allow_config_change=allow)
    msg = str(e.value)
    assert "\n" not in msg and msg.startswith(f"{wd / 'config.json'} [batch_size]: ")
    assert "batch_size 2 -> 4, learning_rate 0.001 -> 0.1" in msg and "another --workdir" in msg
  assert files() == before and checkpoints.saved_steps(wd / "checkpoints") == before_steps
  # Bookkeeping fields (how often to log, save or keep) change freely.
  again = loop.train_and_evaluate(_smoke_config(smoke_route, num_steps=2, log_every_steps=2,
                                                keep_checkpoints=5), wd)
  assert again["train_steps"] == 2 and not (wd / "config_changes.jsonl").exists()


def test_bad_config_fields_are_config_errors(smoke_route, tmp_path):
  with pytest.raises(ConfigError, match=r"\[batch_szie\].*unknown config field"):
    _smoke_config(smoke_route, batch_szie=2)
  with pytest.raises(ConfigError, match=r"\[batch_size\].*expected a value of type int"):
    _smoke_config(smoke_route, batch_size="two")
  with pytest.raises(ConfigError, match=r"\[model\].*unknown model"):
    loop.train_and_evaluate(_smoke_config(smoke_route, model="vonet2"), tmp_path)
  with pytest.raises(ConfigError, match=r"\[loss\]"):
    loop.train_and_evaluate(_smoke_config(smoke_route, loss="xent"), tmp_path)


def test_collapsed_vo_predictions_are_flagged():
  from jtopo import geometry
  from jtopo.train import evaluation

  rng = np.random.default_rng(0)
  inc = np.stack([rng.uniform(0.1, 0.3, 50), rng.normal(0, 0.02, 50), rng.normal(0, 0.1, 50)], -1)
  gt = np.asarray(geometry.accumulate(jnp.asarray(inc, jnp.float32),
                                      jnp.asarray([100.0, -40.0, 0.3], jnp.float32)), np.float64)
  truth = np.asarray(geometry.euler6_encode(geometry.increments(jnp.asarray(gt, jnp.float32))))
  res, _ = evaluation.vo_results(truth, gt)
  assert res["prediction_spread"] == pytest.approx(1.0, abs=0.02)
  assert evaluation.collapse_warning(res) is None
  const = np.repeat(truth.mean(0, keepdims=True), len(truth), 0)
  res, _ = evaluation.vo_results(const, gt)
  assert res["prediction_spread"] < 1e-3
  assert "collapsed" in evaluation.collapse_warning(dict(res, method="VONet"))


def test_cosine_schedule_decays_to_zero_over_the_run():
  from experiments.configs import locnet

  from jtopo.errors import ConfigError

  c = locnet.get_config("quick")
  assert c.lr_schedule == "cosine" and c.learning_rate == pytest.approx(0.02)
  _, schedule = optim.make_optimizer(c, steps_per_epoch=10, total_steps=100)
  assert float(schedule(0)) == pytest.approx(0.02)
  assert float(schedule(50)) == pytest.approx(0.01, rel=1e-5)
  assert float(schedule(100)) == pytest.approx(0.0, abs=1e-9)
  with pytest.raises(ConfigError, match="lr_schedule"):
    optim.make_optimizer(c, steps_per_epoch=10, total_steps=0)
  with c.unlocked():
    c.lr_schedule = "linear"
  with pytest.raises(ConfigError, match="unknown schedule 'linear'"):
    optim.make_optimizer(c, steps_per_epoch=10, total_steps=100)


def test_pair_sampling_config_is_checked():
  from experiments.configs import locnet, vonet

  from jtopo.errors import ConfigError

  c = vonet.get_config("smoke")
  assert checks.pair_sampling(c) == ((1,), False, False)  # the paper's consecutive pairs
  with c.unlocked():
    c.pair_gaps, c.pair_reverse, c.pair_mirror = (0, 1, 2), True, True
  checks.check_config(c)
  assert checks.pair_sampling(c) == ((0, 1, 2), True, True)
  for field, value, match in [("pair_gaps", (1, -2), "non-negative"),
                              ("pair_gaps", (), "non-negative"),
                              ("pair_reverse", "yes", "expected bool"),
                              ("pair_mirror", 0, "expected bool")]:
    bad = vonet.get_config("smoke")
    with bad.unlocked():   # a config file of the user's own, with its own types
      del bad[field]
      bad[field] = value
    with pytest.raises(ConfigError, match=match) as e:
      checks.check_config(bad)
    assert e.value.key == field
  places = locnet.get_config("smoke")
  with places.unlocked():
    places.pair_reverse = True
  with pytest.raises(ConfigError, match="pair sampling is for VO models") as e:
    checks.check_config(places)
  assert e.value.key == "pair_gaps"
  # Turned views, for VO and place models alike, by at most pipeline.MAX_TURN_DEG.
  for cfg in (vonet.get_config("smoke"), locnet.get_config("smoke")):
    with cfg.unlocked():
      cfg.turn_deg = 3.0
    checks.check_config(cfg)
  for value, match in [(-1.0, r"in \[0, 15\]"), (16.0, r"in \[0, 15\]"), ("3", "expected float")]:
    bad = vonet.get_config("smoke")
    with bad.unlocked():
      del bad["turn_deg"]
      bad["turn_deg"] = value
    with pytest.raises(ConfigError, match=match) as e:
      checks.check_config(bad)
    assert e.value.key == "turn_deg"
  # Against the route, before any data is built: its intrinsics.
  c = vonet.get_config("smoke")
  with c.unlocked():
    c.turn_deg = 3.0
  pinhole = {"fx": 32.0, "fy": 38.4, "cx": 31.5, "cy": 23.5, "width": 64, "height": 48}
  with_camera = type("R", (), {"intrinsics": pinhole})()
  assert input_pipeline.turn_options(c, with_camera) == {"turn_deg": 3.0, "intrinsics": pinhole}
  with pytest.raises(ConfigError, match="intrinsics") as e:
    input_pipeline.turn_options(c, type("R", (), {"intrinsics": None})())
  assert e.value.key == "turn_deg"
  assert input_pipeline.turn_options(vonet.get_config("smoke"), None) == {}


def test_label_sigma_config_is_checked(tmp_path):
  from experiments.configs import locnet, vonet

  from jtopo.errors import ConfigError

  c = locnet.get_config("smoke")
  assert c.label_sigma_m == 0.0  # one-hot targets, the paper's
  with c.unlocked():
    c.label_sigma_m = 0.75
  checks.check_config(c)
  for get, value, match in [(locnet.get_config, -1.0, "label_sigma_m"),
                            (vonet.get_config, 0.75, "soft place targets are for place models")]:
    bad = get("smoke")
    with bad.unlocked():
      bad.label_sigma_m = value
    with pytest.raises(ConfigError, match=match) as e:
      checks.check_config(bad)
    assert e.value.key == "label_sigma_m"
  # A recorded config without the field trained on one-hot targets: it resumes with 0.
  configs.write_json(c, tmp_path / "config.json")
  recorded = json.loads((tmp_path / "config.json").read_text())
  del recorded["label_sigma_m"]
  (tmp_path / "config.json").write_text(json.dumps(recorded))
  assert workdir_lib.read_config(tmp_path)["label_sigma_m"] == 0.0


def test_varied_protocol_configs():
  """`varied` in a config arg: the mapping run and four training traversals, the step budget
  of the mapping-run protocol, soft targets for place networks only."""
  runs = ("map_run", "train_run_1", "train_run_2", "train_run_3", "train_run_4")
  for spec, places in [("locnet.py:quick,varied", True), ("locnet.py:169,quick,varied", True),
                       ("baselines.py:resnet34,quick,varied", True),
                       ("vonet.py:quick,varied", False),
                       ("baselines.py:deepvo,quick,varied", False)]:
    c = configs.load(str(REPO / "experiments/configs" / spec))
    paper = configs.load(str(REPO / "experiments/configs" / spec.replace(",varied", "")))
    assert c.train_runs == runs and paper.train_runs == ("map_run",), spec
    assert c.label_sigma_m == (0.75 if places else 0.0), spec
    # The same number of steps as the mapping-run protocol on the default route.
    assert c.num_steps == (2880 if places else paper.num_steps), spec
    checks.check_config(c)
    assert input_pipeline.default_route_train_runs(c) == 4
  topo = configs.load(str(REPO / "experiments/configs/topometric.py:quick,varied"))
  assert topo.vonet.train_runs == runs and topo.locnet.label_sigma_m == 0.75
  assert topo.baseline_configs.deepvo.train_runs == runs
  assert topo.baseline_configs.vonet_rgbd.train_runs == runs
  assert topo.baseline_configs.vonet_rgbd.model == "vonet_rgbd"
  with pytest.raises(ConfigError, match="varied"):
    configs.load(str(REPO / "experiments/configs/vonet.py:quick,fast"))


def test_train_runs_config(tmp_path):
  """`train_runs`: the mapping run by default; run names on the command line; bad lists
  refused naming the key; the default route renders the training runs a config names."""
  spec = str(REPO / "experiments/configs/vonet.py") + ":smoke"
  c = configs.load(spec)
  assert c.train_runs == ("map_run",) and input_pipeline.default_route_train_runs(c) == 0
  c = configs.load(spec, ["train_runs=map_run,train_run_1,train_run_3"])
  assert c.train_runs == ("map_run", "train_run_1", "train_run_3")
  assert checks.check_train_runs(c) == c.train_runs and input_pipeline.default_route_train_runs(c) == 3
  assert configs.load(spec, ["train_runs=('map_run', 'train_run_2')"]).train_runs == (
      "map_run", "train_run_2")
  for value, message in [(("map_run", "map_run"), "names a run twice"),
                         (("map_run", "query_run"), "includes the evaluation run 'query_run'"),
                         ((), "expected run names"), ((1, 2), "expected run names")]:
    bad = configs.load(spec)
    with bad.unlocked():  # a config file of the user's own
      bad.train_runs = value
    with pytest.raises(ConfigError, match=message) as e:
      checks.check_config(bad)
    assert e.value.key == "train_runs" and "\n" not in str(e.value)
  # A workdir whose config.json names its one training run `train_run` resumes with the
  # config that says `train_runs = (that run,)`.
  configs.write_json(configs.load(spec), tmp_path / "config.json")
  recorded = json.loads((tmp_path / "config.json").read_text())
  recorded["train_run"] = recorded.pop("train_runs")[0]
  del recorded["turn_deg"]  # and records no `turn_deg` (views as rendered, which 0 means)
  (tmp_path / "config.json").write_text(json.dumps(recorded))
  assert workdir_lib.config_differences(workdir_lib.read_config(tmp_path),
                                        configs.load(spec)) == {}
  assert workdir_lib.check_resume_config(tmp_path, configs.load(spec), 4) == {}


@pytest.mark.parametrize("override,key,message", [
    ("beta=-1", "beta", "must be >= 0, got -1.0"),
    ("beta=1e999", "beta", "must be >= 0, got inf"),
    ("learning_rate=0", "learning_rate", "must be positive"),
    ("lr_decay=1.5", "lr_decay", r"must be in \(0, 1\], got 1.5"),
    ("lr_decay_epochs=0", "lr_decay_epochs", "must be positive"),
    ("momentum=1", "momentum", r"must be in \[0, 1\), got 1.0"),
    ("grad_clip_norm=-1", "grad_clip_norm", "must be >= 0"),
    ("num_steps=-5", "num_steps", "must be >= 0"),
    ("eval_lengths_m=(5,-1)", "eval_lengths_m", "positive metres"),
    ("model_kwargs.dropout=1.5", "model_kwargs.dropout", r"rate in \[0, 1\), got 1.5"),
    ("model_kwargs.dropout=-0.1", "model_kwargs.dropout", r"rate in \[0, 1\)"),
    ("model_kwargs.growth_rate=0", "model_kwargs.growth_rate", "positive integer, got 0"),
    ("model_kwargs.spp_levels=(2,-1)", "model_kwargs.spp_levels", "positive integers"),
    ("model_kwargs.stem_features=(4,8,8)", "model_kwargs.stem_features", "two numbers"),
    ("model_kwargs.input_norm=instance", "model_kwargs.input_norm",
     "must be one of 'dataset', 'image', got 'instance'"),
    ("image_hw=2,2", "image_hw", r"vonet needs images of at least 13 pixels a side.*\(2, 2\)"),
    ("image_hw=12,64", "image_hw", "at least 13 pixels"),
])
def test_out_of_range_hyperparameters_are_refused_naming_the_key(override, key, message):
  c = configs.load(str(REPO / "experiments/configs/vonet.py") + ":smoke", [override])
  with pytest.raises(ConfigError, match=message) as e:
    checks.check_config(c)
  assert e.value.key == key
  assert "\n" not in str(e.value)


def test_in_range_hyperparameters_pass_the_checks():
  # The ends of each range that are allowed, and the smallest image VONet takes.
  c = configs.load(str(REPO / "experiments/configs/vonet.py") + ":smoke",
                   ["beta=0", "lr_decay=1", "momentum=0", "model_kwargs.dropout=0",
                    "image_hw=13,13"])
  checks.check_config(c)
  places = configs.load(str(REPO / "experiments/configs/locnet.py") + ":smoke",
                        ["model_kwargs.dropout=0.99"])
  checks.check_config(places)
  with pytest.raises(ConfigError, match="at least 29 pixels") as e:
    checks.check_config(configs.load(str(REPO / "experiments/configs/locnet.py") + ":smoke",
                                   ["image_hw=28,28"]))
  assert e.value.key == "image_hw"


@pytest.mark.parametrize("name", ["vonet", "locnet121", "depthvo"])
def test_min_input_size_is_the_smallest_image_each_network_takes(name):
  """`checks.min_input_size` (the `image_hw` check) against the network itself: at the size
  it gives the outputs are finite; one pixel less leaves a feature map empty, which fails or
  averages nothing into NaN."""
  from jtopo.models import checks
  from tests.test_models import TINY

  kw = {k: v for k, v in TINY[name].items()}
  if name == "vonet":
    kw["block_layers"] = (1, 1, 1, 1)  # three transitions: 29 px, as LocNet's four blocks
  smallest = checks.min_input_size(name, kw)
  net = models.build_model(name, rngs=nnx.Rngs(0), **kw)
  net.eval()
  channels = 1 if name == "depthvo" else 3

  def run(side):
    x = jnp.full((1, side, side + 5, channels), 0.5)
    return np.asarray(net(x, x) if models.MODELS[name].task == "vo" else net(x))

  assert np.all(np.isfinite(run(smallest)))
  try:
    out = run(smallest - 1)
  except ValueError:
    return
  assert not np.all(np.isfinite(out))


_HOLD_LOCK = """
import pathlib, sys, time
from jtopo.train import workdir
with workdir.lock(pathlib.Path(sys.argv[1])):
  print("locked", flush=True)
  time.sleep(600)
"""


def test_a_second_run_on_a_workdir_is_refused_until_the_first_ends(smoke_route, tmp_path):
  import os
  import signal
  import subprocess
  import sys

  wd = tmp_path / "run"
  wd.mkdir()
  holder = subprocess.Popen([sys.executable, "-c", _HOLD_LOCK, str(wd)], cwd=REPO,
                            stdout=subprocess.PIPE, text=True,
                            env=dict(os.environ, PYTHONPATH=str(REPO)))
  try:
    assert holder.stdout.readline().strip() == "locked"
    with pytest.raises(ConfigError, match=rf"\.lock \[workdir\]: another run \(pid "
                       rf"{holder.pid} on .*\) is using this workdir") as e:
      loop.train_and_evaluate(_smoke_config(smoke_route, num_steps=2), wd)
    assert "\n" not in str(e.value)
    assert sorted(p.name for p in wd.iterdir()) == [".lock"]  # nothing written
  finally:
    holder.send_signal(signal.SIGKILL)  # a dead holder: the kernel drops its lock
    holder.wait()
  assert json.loads((wd / ".lock").read_text())["pid"] == holder.pid  # the stale record...
  res = loop.train_and_evaluate(_smoke_config(smoke_route, num_steps=2), wd)  # ...is no obstacle
  assert res["train_steps"] == 2
  assert json.loads((wd / ".lock").read_text())["pid"] == os.getpid()


def test_trim_metrics_drops_the_steps_after_the_checkpoint_and_a_torn_line(tmp_path):
  rows = [{"step": s, "kind": "train", "loss": 1.0 / s} for s in range(1, 8)]
  text = "".join(json.dumps(r) + "\n" for r in rows) + '{"step": 8, "kind": "tr'
  (tmp_path / "metrics.jsonl").write_text(text)
  assert workdir_lib.trim_metrics(tmp_path, 6) == 2
  assert _metric_steps(tmp_path) == [1, 2, 3, 4, 5, 6]
  assert workdir_lib.trim_metrics(tmp_path, 6) == 0
  assert workdir_lib.trim_metrics(tmp_path, None) == 6  # no checkpoint: nothing stands
  assert (tmp_path / "metrics.jsonl").read_text() == ""


def test_train_time_is_read_from_results_and_unknown_without_them(tmp_path):
  assert workdir_lib.read_train_time(tmp_path) is None  # no results.json: not finished
  (tmp_path / "results.json").write_text('{"train_time_s": 12.5, "train_steps": 4}')
  assert workdir_lib.read_train_time(tmp_path) == 12.5
  (tmp_path / "results.json").write_text('{"train_time_s": 12.')  # torn
  assert workdir_lib.read_train_time(tmp_path) is None
  (tmp_path / "results.json").write_text('{"train_steps": 4}')
  assert workdir_lib.read_train_time(tmp_path) is None


def _damage(step_dir: pathlib.Path) -> pathlib.Path:
  """Flips bytes in the largest array file of a checkpoint step (what a bad disk does)."""
  f = max((p for p in (step_dir / "model").rglob("*") if p.is_file()),
          key=lambda p: p.stat().st_size)
  data = bytearray(f.read_bytes())
  for i in range(64, 96):
    data[i] ^= 0xFF
  f.write_bytes(bytes(data))
  return f


def test_a_damaged_checkpoint_names_the_intact_ones_and_resumes_from_one(smoke_route,
                                                                          tmp_path):
  ref, wd = tmp_path / "reference", tmp_path / "run"
  cfg = lambda: _smoke_config(smoke_route, num_steps=6, checkpoint_every_steps=2,
                              keep_checkpoints=5)
  loop.train_and_evaluate(cfg(), ref)
  loop.train_and_evaluate(cfg(), wd)
  assert checkpoints.saved_steps(wd / "checkpoints") == [2, 4, 6]
  _damage(wd / "checkpoints" / "6")
  with pytest.raises(CheckpointError) as e:
    loop.train_and_evaluate(cfg(), wd)
  msg = str(e.value)
  assert "\n" not in msg and len(msg) < 600, msg
  assert msg.startswith(f"{wd / 'checkpoints' / '6'}: checkpoint step 6 is damaged (model/")
  assert ("the intact earlier checkpoints are steps 4, 2; rerun with --resume_step=4 to "
          "resume from step 4") in msg
  with pytest.raises(CheckpointError, match=r"step 6 is damaged.*load\(workdir, step=4\)"):
    checkpoints.load(wd)
  with pytest.raises(ConfigError, match=r"\[resume_step\]: no checkpoint of step 5.*2, 4, 6"):
    loop.train_and_evaluate(cfg(), wd, resume_step=5)
  res = loop.train_and_evaluate(cfg(), wd, resume_step=4)
  assert res["train_steps"] == 6
  assert (wd / "checkpoints_set_aside" / "6").is_dir()  # kept, out of the way
  assert _metric_steps(wd) == [1, 2, 3, 4, 5, 6]
  a, b = checkpoints.load(ref), checkpoints.load(wd)
  assert a.step == b.step == 6 and _equal(a.params, b.params)
