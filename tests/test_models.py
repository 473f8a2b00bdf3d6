"""Shapes, weight sharing, parameter counts and the optimised-vs-plain identity of jtopo.models.

Every network is built tiny (growth 4, one or two layers a block) so each compiles in seconds on
the 2-core CI machine; the full-size ones are only instantiated abstractly (`nnx.eval_shape`).
"""

from __future__ import annotations

import warnings

import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from flax import nnx

from jtopo import models, pure
from jtopo.models import layers as L

TINY_DENSE = dict(block_layers=(1, 1, 1, 1), growth_rate=4, init_features=8, hidden=16)
TINY = {
    "vonet": dict(stem_features=(8, 8), block_layers=(1, 1, 1), fusion_layers=1, growth_rate=4,
                  hidden=16, head_hidden=8),
    "vonet_rgbd": dict(stem_features=(8, 8), block_layers=(1, 1, 1), fusion_layers=1,
                       growth_rate=4, hidden=16, head_hidden=8),
    "deepvo": dict(widths=(8, 8, 8, 8, 8), hidden=(16, 8), pool_size=2),
    "cnnbspp": dict(widths=(8, 8, 8, 8, 8), hidden=16, head_hidden=8),
    "depthvo": dict(widths=(4, 8), hidden=16),
    "locnet121": dict(num_places=5, **TINY_DENSE),
    "locnet169": dict(num_places=5, **TINY_DENSE),
    "locnet201": dict(num_places=5, **TINY_DENSE),
    "resnet34": dict(num_places=5, widths=(4, 8, 8, 8), stage_blocks=(1, 2, 1, 1)),
    "resnet50": dict(num_places=5, widths=(4, 4, 8, 8), stage_blocks=(1, 1, 2, 1)),
    "resnet101": dict(num_places=5, widths=(4, 4, 4, 4), stage_blocks=(1, 1, 1, 1)),
    "resnet152": dict(num_places=5, widths=(4, 4, 4, 4), stage_blocks=(1, 1, 1, 1)),
}
# AlexNet streams need >= 63 px a side; the DenseNets take anything /32.
RESOLUTIONS = {"deepvo": [(64, 64), (72, 96)], "cnnbspp": [(64, 64), (72, 96)]}
DEFAULT_RESOLUTIONS = [(32, 32), (48, 64)]


def n_params(model) -> int:
  return sum(int(np.prod(x.shape)) for x in jax.tree.leaves(nnx.state(model, nnx.Param)))


def pure_apply(model):
  """The boundary the training code uses: a jitted function of (state, inputs)."""
  graphdef, state = nnx.split(model)

  @jax.jit
  def apply(state, *inputs):
    m = nnx.merge(graphdef, state)
    out = m(*inputs)
    return out, nnx.state(m)

  return apply, state


def test_model_kinds_cover_every_builder():
  assert set(models.MODELS) == set(TINY)
  assert {s.task for s in models.MODELS.values()} == {"vo", "place"}
  with pytest.raises(ValueError, match="unknown model"):
    models.build_model("alexnet")


@pytest.mark.parametrize("name", sorted(TINY))
def test_output_shapes_at_two_resolutions(name):
  """Runs (compiled) at the first resolution; the second only traces (`jax.eval_shape`), which
  is enough for shapes and saves a compile per model."""
  model = models.build_model(name, rngs=nnx.Rngs(0), **TINY[name])
  apply, state = pure_apply(model)
  rng = np.random.default_rng(0)
  spec = models.MODELS[name]
  b, want = 2, (2, 4) if spec.task == "vo" else (2, 5)
  keys = pure.INPUT_KEYS[spec.task, spec.inputs]
  for i, (h, w) in enumerate(RESOLUTIONS.get(name, DEFAULT_RESOLUTIONS)):
    xs = [rng.uniform(0, 1, (b, h, w, 1 if k.startswith("depth") else 3)).astype(np.float32)
          for k in keys]
    if i == 0:
      out, _ = apply(state, *xs)
      assert np.all(np.isfinite(np.asarray(out))), name
    else:
      out, _ = jax.eval_shape(apply, state, *xs)
    assert out.shape == want, (name, (h, w), out.shape)


def test_vonet_shares_one_stream_and_is_order_sensitive():
  net = models.VONet(rngs=nnx.Rngs(0), **TINY["vonet"])
  paths = {p[0] for p, _ in nnx.to_flat_state(nnx.state(net, nnx.Param))}
  assert paths == {"stream", "fusion", "norm", "fc", "translation_head", "rotation_head"}
  # One stream's parameters, not two: the total is the stream once plus the rest.
  rest = sum(n_params(getattr(net, k)) for k in paths - {"stream"})
  assert n_params(net) == n_params(net.stream) + rest
  net.eval()
  rng = np.random.default_rng(1)
  a = jnp.asarray(rng.uniform(0, 1, (2, 32, 48, 3)), jnp.float32)
  b = jnp.asarray(rng.uniform(0, 1, (2, 32, 48, 3)), jnp.float32)

  @nnx.jit
  def run(net, a, b):
    return (net(a, b), net(b, a), net.stream(L.normalize_image(a)),
            net.stream(L.normalize_image(jnp.concatenate([a, b]))))

  ab, ba, feats, both = run(net, a, b)
  assert float(jnp.max(jnp.abs(ab - ba))) > 1e-4
  # Each image's stream features are those of the stream module applied to it alone.
  np.testing.assert_allclose(both[:2], feats, rtol=1e-5, atol=1e-5)


def test_vo_baselines_are_siamese():
  for name in ("deepvo", "cnnbspp"):
    net = models.build_model(name, rngs=nnx.Rngs(0), **TINY[name])
    top = {p[0] for p, _ in nnx.to_flat_state(nnx.state(net, nnx.Param))}
    assert sum(k.startswith("stream") for k in top) == 1, (name, top)
    net.eval()
    rng = np.random.default_rng(2)
    a, b = (jnp.asarray(rng.uniform(0, 1, (1, 64, 64, 3)), jnp.float32) for _ in range(2))
    ab, ba = nnx.jit(lambda net, a, b: (net(a, b), net(b, a)))(net, a, b)
    assert float(jnp.max(jnp.abs(ab - ba))) > 1e-6, name


def test_train_and_eval_modes_through_the_pure_boundary():
  net = models.VONet(rngs=nnx.Rngs(0), dropout=0.5, **TINY["vonet"])
  x = jnp.asarray(np.random.default_rng(3).uniform(0, 1, (2, 32, 32, 3)), jnp.float32)
  apply, state = pure_apply(net)
  out1, state1 = apply(state, x, x[::-1])
  out2, _ = apply(state1, x, x[::-1])
  assert not np.allclose(out1, out2)  # fresh dropout masks from the advanced rng state
  bn_mean = lambda s: s["norm"]["mean"][...]
  assert not np.allclose(bn_mean(state1), bn_mean(state))  # running statistics moved
  net.eval()
  apply, state = pure_apply(net)
  e1, s1 = apply(state, x, x[::-1])
  e2, _ = apply(s1, x, x[::-1])
  np.testing.assert_array_equal(e1, e2)
  np.testing.assert_array_equal(bn_mean(s1), bn_mean(state))


def test_pure_apply_compiles_once_per_shape():
  net = models.LocNet(rngs=nnx.Rngs(0), num_places=3, **TINY_DENSE)
  graphdef, state = nnx.split(net)

  @jax.jit
  @chex.assert_max_traces(n=1)
  def logits(state, x):
    return nnx.merge(graphdef, state)(x)

  x = np.zeros((2, 32, 32, 3), np.float32)
  for _ in range(3):
    logits(state, x)


def _block_pair(bn_size):
  kw = dict(num_layers=3, in_features=6, growth_rate=4, bn_size=bn_size, dropout=0.0)
  return (models.DenseBlock(**kw, impl="buffer", rngs=nnx.Rngs(7)),
          models.DenseBlock(**kw, impl="concat", rngs=nnx.Rngs(7)))


@pytest.mark.parametrize("bn_size", [None, 2])
def test_buffered_dense_block_equals_concatenation(bn_size):
  """The preallocated-buffer block computes the textbook block: outputs and gradients."""
  fast, plain = _block_pair(bn_size)
  x = jnp.asarray(np.random.default_rng(4).normal(size=(2, 8, 6, 6)), jnp.float32)

  def loss(block, x):
    y = block(x)
    return jnp.sum(jnp.sin(y) * jnp.arange(y.shape[-1])), y

  grad_fn = nnx.jit(nnx.value_and_grad(loss, has_aux=True, argnums=(0, 1)))
  (lf, yf), gf = grad_fn(fast, x)
  (lp, yp), gp = grad_fn(plain, x)
  assert yf.shape == (2, 8, 6, 6 + 3 * 4)
  np.testing.assert_allclose(yf, yp, rtol=1e-6, atol=1e-6)
  np.testing.assert_allclose(lf, lp, rtol=1e-6)
  for a, b in zip(jax.tree.leaves(gf), jax.tree.leaves(gp)):
    scale = float(np.max(np.abs(b))) + 1e-6  # float32 sums in another order
    np.testing.assert_allclose(a, b, rtol=1e-5, atol=1e-6 * scale)
  # The shared batch statistics update every layer's running averages as its own would.
  stats_f = jax.tree.leaves(nnx.state(fast, nnx.BatchStat))
  stats_p = jax.tree.leaves(nnx.state(plain, nnx.BatchStat))
  assert len(stats_f) == len(stats_p) == (12 if bn_size else 6)
  for a, b in zip(stats_f, stats_p):
    np.testing.assert_allclose(a, b, rtol=1e-5, atol=1e-6)
  assert not np.allclose(stats_f[0], 0.0)  # they did move (training mode)
  # Eval mode: running averages, no statistics of the batch.
  fast.eval(), plain.eval()
  apply = nnx.jit(lambda block, x: block(x))
  np.testing.assert_allclose(apply(fast, x), apply(plain, x), rtol=1e-5, atol=1e-5)


def test_conv1x1_is_a_1x1_convolution():
  conv = models.Conv1x1(5, 7, use_bias=True, rngs=nnx.Rngs(0))
  conv.bias[...] = jnp.arange(7.0)
  ref = nnx.Conv(5, 7, (1, 1), rngs=nnx.Rngs(1))
  ref.kernel[...] = conv.kernel[...]
  ref.bias[...] = conv.bias[...]
  x = jnp.asarray(np.random.default_rng(5).normal(size=(2, 4, 3, 5)), jnp.float32)
  np.testing.assert_allclose(conv(x), ref(x), rtol=1e-5, atol=1e-5)


def _adaptive_max_reference(x, n):
  b, h, w, c = x.shape
  out = np.zeros((b, n, n, c), x.dtype)
  for i in range(n):
    for j in range(n):
      r0, r1 = (i * h) // n, -((-(i + 1) * h) // n)
      c0, c1 = (j * w) // n, -((-(j + 1) * w) // n)
      out[:, i, j] = x[:, r0:r1, c0:c1].max(axis=(1, 2))
  return out


@pytest.mark.parametrize("hw", [(1, 1), (3, 5), (8, 8), (7, 12)])
def test_spp_fixed_length_and_matches_reference(hw):
  spp = models.SpatialPyramidPooling((1, 2, 4))
  x = np.random.default_rng(6).normal(size=(2, *hw, 3)).astype(np.float32)
  v = np.asarray(spp(jnp.asarray(x)))
  assert v.shape == (2, spp.output_features(3)) == (2, 63)
  ref = np.concatenate([_adaptive_max_reference(x, n).reshape(2, -1) for n in (1, 2, 4)], -1)
  np.testing.assert_allclose(v, ref)


def test_vonet_rejects_mismatched_pair():
  net = models.VONet(rngs=nnx.Rngs(0), **TINY["vonet"])
  with pytest.raises(ValueError, match="one shape"):
    net(jnp.zeros((1, 32, 32, 3)), jnp.zeros((1, 32, 48, 3)))



def test_normalize_image_takes_uint8_as_its_float_image():
  rng = np.random.default_rng(0)
  u8 = rng.integers(0, 256, (2, 4, 6, 3), dtype=np.uint8)
  out = L.normalize_image(jnp.asarray(u8))
  assert out.dtype == jnp.float32 and np.all(np.isfinite(out))
  np.testing.assert_allclose(out, L.normalize_image(jnp.asarray(u8, jnp.float32) / 255.0),
                             rtol=1e-6, atol=1e-6)
  with pytest.raises(TypeError, match="uint8 .* or floating point .* got int32"):
    L.normalize_image(jnp.zeros((1, 4, 4, 3), jnp.int32))


def test_a_network_gives_the_same_output_for_uint8_and_float_images():
  net = models.VONet(rngs=nnx.Rngs(0), **TINY["vonet"])
  net.eval()
  rng = np.random.default_rng(1)
  a, b = (rng.integers(0, 256, (2, 32, 32, 3), dtype=np.uint8) for _ in range(2))
  out = net(jnp.asarray(a), jnp.asarray(b))
  assert np.all(np.isfinite(out))
  np.testing.assert_allclose(out, net(jnp.asarray(a / 255.0, jnp.float32),
                                      jnp.asarray(b / 255.0, jnp.float32)), rtol=1e-5, atol=1e-6)


def test_float_images_outside_the_unit_range_warn():
  x = jnp.full((1, 4, 4, 3), 0.5)
  with pytest.warns(UserWarning, match=r"expected in \[0, 1\], got values in \[0.5, 255\].*uint8"):
    L.normalize_image(x.at[0, 0, 0, 0].set(255.0))
  with warnings.catch_warnings():
    warnings.simplefilter("error")
    L.normalize_image(x)
    L.normalize_image(jnp.clip(x + 1e-4, 0, 1 + 1e-4))  # rounding beyond 1 is fine


@pytest.mark.parametrize("name", ["vonet", "deepvo", "locnet121"])
def test_an_unbatched_image_is_refused_by_name(name):
  net = models.build_model(name, rngs=nnx.Rngs(0), **TINY[name])
  img = jnp.zeros((64, 64, 3))
  args = (img,) if models.MODELS[name].task == "place" else (img, img)
  with pytest.raises(ValueError, match=r"must be a batch \[B, H, W, C\], got shape "
                     r"\(64, 64, 3\) \(one image: add a batch axis"):
    net(*args)


# Full-size parameter counts, abstractly (no compile, no memory).
TORCHVISION_DENSENET = {121: 7_978_856, 169: 14_149_480, 201: 20_013_928}  # 1000 classes


@pytest.mark.parametrize("depth,paper_m", [(121, 9.0), (169, 15.0), (201, 20.0)])
def test_locnet_parameter_counts_near_paper(depth, paper_m):
  net = nnx.eval_shape(lambda: models.LocNet(100, depth, rngs=nnx.Rngs(0)))
  millions = n_params(net) / 1e6
  assert abs(millions - paper_m) / paper_m < 0.10, millions
  # Its backbone is torchvision's DenseNet (which adds a 1000-class classifier).
  c = net.backbone.out_features
  assert n_params(net.backbone) + c * 1000 + 1000 == TORCHVISION_DENSENET[depth]


def test_densenet_with_classifier_has_torchvision_count():
  blocks, growth, init = models.densenet.DENSENET_CONFIGS[121]
  net = nnx.eval_shape(lambda: models.DenseNet(blocks, growth, init_features=init,
                                               num_classes=1000, rngs=nnx.Rngs(0)))
  assert n_params(net) == TORCHVISION_DENSENET[121]


@pytest.mark.parametrize("depth,expected", [(34, 21_797_672), (50, 25_557_032),
                                            (101, 44_549_160), (152, 60_192_808)])
def test_resnet_parameter_counts_are_torchvision(depth, expected):
  net = nnx.eval_shape(lambda: models.ResNet(1000, depth, rngs=nnx.Rngs(0)))
  assert n_params(net) == expected


def test_rbg_dropout_keeps_nnx_dropout_semantics():
  drop = L.Dropout(0.25, rngs=nnx.Rngs(dropout=3))
  x = jnp.ones((200, 100))
  y = np.asarray(drop(x))
  kept = y != 0
  assert abs(kept.mean() - 0.75) < 0.01
  np.testing.assert_allclose(y[kept], 1 / 0.75, rtol=1e-6)
  assert not np.array_equal(y, np.asarray(drop(x)))  # the stream advances
  again = L.Dropout(0.25, rngs=nnx.Rngs(dropout=3))
  np.testing.assert_array_equal(np.asarray(again(x)), y)  # a function of the seed
  drop.eval()
  np.testing.assert_array_equal(np.asarray(drop(x)), np.asarray(x))


@pytest.mark.parametrize("name", ["vonet", "locnet121", "resnet34", "deepvo"])
def test_init_model_equals_the_eager_build(name):
  # One compiled program for all initialisers, the same numbers as building op by op.
  key = jax.random.fold_in(jax.random.key(3), 0)
  eager = nnx.state(models.build_model(name, rngs=nnx.Rngs(key), **TINY[name]))
  jitted = nnx.state(models.init_model(name, key=key, **TINY[name]))
  a, b = nnx.to_pure_dict(eager), nnx.to_pure_dict(jitted)
  assert jax.tree.structure(a) == jax.tree.structure(b)
  for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b)):
    if jax.dtypes.issubdtype(x.dtype, jax.dtypes.prng_key):
      x, y = jax.random.key_data(x), jax.random.key_data(y)
    np.testing.assert_allclose(np.asarray(x), np.asarray(y), rtol=1e-6, atol=1e-7)
  shapes = jax.tree.map(lambda s: (s.shape, s.dtype),
                        nnx.to_pure_dict(nnx.state(models.abstract_model(name, **TINY[name]))))
  assert shapes == jax.tree.map(lambda x: (x.shape, x.dtype), b)


@pytest.mark.parametrize("name", ["vonet", "deepvo", "cnnbspp", "depthvo"])
def test_fc_norm_is_a_batchnorm_before_the_first_fc_layer(name):
  # The plain network's weights copied in: in eval mode a fresh BatchNorm (mean 0, var 1) is
  # the identity, so the outputs match the plain network's; in training mode it normalises
  # with the batch statistics, so they differ.
  hw = RESOLUTIONS.get(name, DEFAULT_RESOLUTIONS)[0]
  c = 1 if name == "depthvo" else 3
  rng = np.random.default_rng(0)
  a, b = (jnp.asarray(rng.uniform(0, 1, (4, *hw, c)), jnp.float32) for _ in range(2))
  kw = dict(TINY[name], dropout=0.0)
  plain = models.build_model(name, rngs=nnx.Rngs(0), **kw)
  normed = models.build_model(name, rngs=nnx.Rngs(0), fc_norm=True, **kw)
  assert plain.fc_norm is None
  assert normed.fc_norm.num_features == normed.fc.layers[0].in_features
  assert n_params(normed) == n_params(plain) + 2 * normed.fc_norm.num_features
  nnx.update(normed, nnx.state(plain, nnx.Param))
  plain.eval()
  normed.eval()
  np.testing.assert_allclose(normed(a, b), plain(a, b), rtol=1e-4, atol=1e-5)
  plain.train()
  normed.train()
  assert not np.allclose(normed(a, b), plain(a, b), atol=1e-3)


def test_image_input_norm_standardises_each_image_and_channel():
  rng = np.random.default_rng(3)
  x = jnp.asarray(rng.uniform(0.2, 0.8, (2, 6, 8, 3)), jnp.float32)
  out = L.normalize_image(x, "image")
  np.testing.assert_allclose(out.mean(axis=(1, 2)), 0.0, atol=1e-5)
  np.testing.assert_allclose(out.std(axis=(1, 2)), 1.0, atol=1e-4)
  # Dusk: darker, lower contrast and a colour cast per channel; the output does not change.
  dusk = x * jnp.asarray([0.6, 0.5, 0.4]) + jnp.asarray([0.05, 0.02, 0.0])
  np.testing.assert_allclose(L.normalize_image(dusk, "image"), out, atol=1e-5)
  assert not np.allclose(L.normalize_image(dusk), L.normalize_image(x), atol=0.1)
  # A flat image is centred, not blown up: its noise is divided by the std floor.
  flat = jnp.full((1, 4, 4, 1), 0.3).at[0, 0, 0, 0].add(1e-3)
  assert float(jnp.max(jnp.abs(L.normalize_image(flat, "image")))) <= 1e-3 / L.IMAGE_STD_FLOOR
  with pytest.raises(ValueError, match=r"input_norm must be one of \('dataset', 'image'\), "
                     r"got 'imagenet'"):
    L.normalize_image(x, "imagenet")


@pytest.mark.parametrize("name", ["vonet", "deepvo", "cnnbspp", "locnet121", "resnet34"])
def test_networks_with_image_input_norm_ignore_a_global_light_change(name):
  hw = RESOLUTIONS.get(name, DEFAULT_RESOLUTIONS)[0]
  rng = np.random.default_rng(4)
  imgs = [jnp.asarray(rng.uniform(0.1, 0.9, (2, *hw, 3)), jnp.float32) for _ in range(2)]
  darker = [0.55 * im + 0.03 for im in imgs]
  n = 2 if name in ("vonet", "deepvo", "cnnbspp") else 1
  kw = dict(TINY[name])
  outs = {}
  for mode in ("dataset", "image"):
    net = models.build_model(name, rngs=nnx.Rngs(0), input_norm=mode, **kw)
    net.eval()
    outs[mode] = (net(*imgs[:n]), net(*darker[:n]))
  np.testing.assert_allclose(*outs["image"], rtol=1e-4, atol=1e-4)
  assert not np.allclose(*outs["dataset"], atol=1e-3)
  with pytest.raises(ValueError, match="input_norm: must be one of 'dataset', 'image', got "
                     "'per-pixel'"):
    models.build_model(name, rngs=nnx.Rngs(0), input_norm="per-pixel", **kw)


def test_rgbd_vonet_reads_depth_through_the_one_stream():
  # The RGB-D VONet is VONet with a fourth input channel: one stream, whose first convolution
  # takes the image's three channels and its depth; the rest is VONet's.
  rgb = models.build_model("vonet", rngs=nnx.Rngs(0), **TINY["vonet"])
  rgbd = models.build_model("vonet_rgbd", rngs=nnx.Rngs(0), **TINY["vonet_rgbd"])
  assert rgbd.stream.conv7.in_features == 4 and rgb.stream.conv7.in_features == 3
  assert n_params(rgbd) == n_params(rgb) + 7 * 7 * rgbd.stream.conv7.out_features
  rgbd.eval()
  rng = np.random.default_rng(5)
  a, b = (jnp.asarray(rng.uniform(0, 1, (2, 32, 48, 3)), jnp.float32) for _ in range(2))
  da, db = (jnp.asarray(rng.uniform(0.5, 8.0, (2, 32, 48, 1)), jnp.float32) for _ in range(2))
  out = rgbd(a, b, da, db)
  assert out.shape == (2, 4)
  # The depth matters, in metres: twice as far is another input (below the 10 m saturation).
  assert float(jnp.max(jnp.abs(rgbd(a, b, 0.5 * da, 0.5 * db) - out))) > 1e-4
  # [B, H, W] depth is the same as [B, H, W, 1].
  np.testing.assert_allclose(rgbd(a, b, da[..., 0], db[..., 0]), out, rtol=1e-5, atol=1e-6)
  # Beyond max_depth_m the channel saturates.
  far = rgbd(a, b, jnp.full_like(da, 20.0), jnp.full_like(db, 20.0))
  np.testing.assert_allclose(rgbd(a, b, jnp.full_like(da, 30.0), jnp.full_like(db, 30.0)), far,
                             rtol=1e-5, atol=1e-6)


def test_rgbd_vonet_refuses_missing_or_misshapen_depth():
  rgbd = models.build_model("vonet_rgbd", rngs=nnx.Rngs(0), **TINY["vonet_rgbd"])
  rgb = models.build_model("vonet", rngs=nnx.Rngs(0), **TINY["vonet"])
  x = jnp.zeros((2, 32, 32, 3))
  d = jnp.ones((2, 32, 32, 1))
  with pytest.raises(ValueError, match="needs depth_prev"):
    rgbd(x, x)
  with pytest.raises(ValueError, match=r"depth_cur must be \[B, H, W, 1\]"):
    rgbd(x, x, d, jnp.ones((2, 16, 16, 1)))
  with pytest.raises(ValueError, match="reads images only"):
    rgb(x, x, d, d)
  with pytest.raises(models.checks.ModelArgError, match="with_depth"):
    models.build_model("vonet", with_depth=True, **TINY["vonet"])
  with pytest.raises(models.checks.ModelArgError, match="max_depth_m: must be a positive"):
    models.build_model("vonet_rgbd", max_depth_m=0.0, **TINY["vonet_rgbd"])


def test_cost_volume_peaks_at_the_shift_between_the_maps():
  rng = np.random.default_rng(6)
  a = jnp.asarray(rng.normal(size=(2, 9, 12, 5)), jnp.float32)
  b = jnp.roll(a, shift=(1, -2), axis=(1, 2))  # b[y + 1, x - 2] = a[y, x]
  ry, rx = 2, 3
  cv = models.vonet.cost_volume(a, b, (ry, rx))
  assert cv.shape == (2, 9, 12, (2 * ry + 1) * (2 * rx + 1))
  want = (1 + ry) * (2 * rx + 1) + (-2 + rx)
  inner = cv[:, 2:-2, 3:-3]  # away from the borders the rolled pixels wrap around
  assert np.all(np.asarray(jnp.argmax(inner, axis=-1)) == want)
  np.testing.assert_allclose(inner[..., want], 1.0, rtol=1e-5)  # cosine of equal vectors
  # Shifts past the border compare with zeros.
  assert float(cv[0, 0, 0, 0]) == 0.0
  with pytest.raises(ValueError, match="radius"):
    models.vonet.cost_volume(a, b, (-1, 2))


def test_vonet_with_a_correlation_joins_its_cost_volume_at_any_size():
  net = models.build_model("vonet_rgbd", rngs=nnx.Rngs(0), correlation=(1, 2),
                           correlation_features=6, **TINY["vonet_rgbd"])
  plain = models.build_model("vonet_rgbd", rngs=nnx.Rngs(0), **TINY["vonet_rgbd"])
  assert n_params(net) > n_params(plain) and n_params(net.correlation) > 0
  assert plain.correlation is None
  net.eval()
  rng = np.random.default_rng(7)
  for h, w in ((32, 48), (37, 53)):  # the branch pools as the transitions do, odd sides too
    a, b = (jnp.asarray(rng.uniform(0, 1, (2, h, w, 3)), jnp.float32) for _ in range(2))
    d = jnp.asarray(rng.uniform(0.5, 8.0, (2, h, w, 1)), jnp.float32)
    ab, ba = net(a, b, d, d), net(b, a, d, d)
    assert ab.shape == (2, 4) and np.all(np.isfinite(np.asarray(ab)))
    assert float(jnp.max(jnp.abs(ab - ba))) > 1e-4
  with pytest.raises(models.checks.ModelArgError, match="correlation: must be None or two"):
    models.build_model("vonet", correlation=(2,), **TINY["vonet"])
