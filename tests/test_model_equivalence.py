"""The CPU-optimised model code computes what the plain textbook code computes.

Speed work may change how a network is computed (a preallocated dense-block buffer instead of
repeated concatenation, 1x1 convolutions as matrix products), never what: on tiny networks in
training mode (BatchNorm batch statistics, dropout on) the optimised and the plain forms must
give the same outputs, the same new BatchNorm statistics and the same gradients.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from flax import nnx

from jtopo import models, pure
from jtopo.models import layers as L

TINY = {
    "vonet": dict(block_layers=(2, 1, 2), fusion_layers=2, growth_rate=4, stem_features=(8, 8),
                  hidden=16, head_hidden=8, spp_levels=(1, 2), dropout=0.2),
    "locnet121": dict(num_places=5, block_layers=(2, 1, 2, 1), growth_rate=4, init_features=8,
                      hidden=16, dense_dropout=0.1),
}


def _inputs(name, b=2, hw=(64, 96)):
  # Not smaller: at 32x48 the deepest maps are 2x3 (VONet /16) or 1x1 (LocNet /32), BatchNorm
  # divides by a near-zero batch variance and float32 rounding alone changes the gradients by
  # tens of percent (even between jit and no-jit of one implementation).
  rng = np.random.default_rng(0)
  img = lambda: jnp.asarray(rng.uniform(0, 1, (b, *hw, 3)), jnp.float32)
  return (img(), img()) if name == "vonet" else (img(),)


def _split(name, impl):
  net = models.build_model(name, impl=impl, seed=3, **TINY[name])
  return pure.split_model(net, models.MODELS[name].task)


@pytest.mark.parametrize("name", ["vonet", "locnet121"])
def test_buffer_and_concat_dense_blocks_agree_on_outputs_and_gradients(name):
  fast_def, params, model_state = _split(name, "buffer")
  plain_def, plain_params, _ = _split(name, "concat")
  # Same seed, same module tree: the parameters are the same arrays.
  jax.tree.map(np.testing.assert_array_equal, params, plain_params)
  inputs = _inputs(name)

  def loss(p, model_def):
    out, new_state = pure.apply_model(model_def, p, model_state, inputs, train=True, step=5)
    return jnp.sum(jnp.sin(out)), (out, new_state)

  # The shipped form runs jitted, as training runs it; the textbook reference runs op by op:
  # under jit, XLA:CPU (jax 0.10) computes wrong gradients for the concatenating form with
  # dropout on (the same form op by op, and the buffer form either way, agree).
  grad_fn = lambda d: jax.value_and_grad(lambda p: loss(p, d), has_aux=True)
  results = {"fast": jax.jit(grad_fn(fast_def))(params), "plain": grad_fn(plain_def)(params)}
  (l_fast, (out_fast, st_fast)), g_fast = results["fast"]
  (l_plain, (out_plain, st_plain)), g_plain = results["plain"]
  np.testing.assert_allclose(out_fast, out_plain, rtol=1e-5, atol=1e-5)
  np.testing.assert_allclose(l_fast, l_plain, rtol=1e-5, atol=1e-5)
  def close(a, b):  # float32 sums in another order: tolerance relative to the leaf's scale
    np.testing.assert_allclose(a, b, rtol=1e-4, atol=1e-5 * (float(np.max(np.abs(b))) + 1))

  jax.tree.map(close, st_fast, st_plain)
  jax.tree.map(close, g_fast, g_plain)
  # The gradients are not all zero (the test could not fail otherwise).
  assert max(float(jnp.max(jnp.abs(g))) for g in jax.tree.leaves(g_fast)) > 1e-3


def test_conv1x1_matmul_equals_lax_convolution_with_gradients():
  graphdef, state = nnx.split(L.Conv1x1(6, 5, rngs=nnx.Rngs(0)))
  x = jnp.asarray(np.random.default_rng(1).normal(size=(2, 7, 9, 6)), jnp.float32)

  def fast(x, state):
    return nnx.merge(graphdef, state)(x)

  def ref(x, state):  # the same kernel [1, 1, C_in, C_out] as a 1x1 convolution
    return jax.lax.conv_general_dilated(x, state["kernel"][...], (1, 1), "VALID",
                                        dimension_numbers=("NHWC", "HWIO", "NHWC"))

  np.testing.assert_allclose(fast(x, state), ref(x, state), rtol=1e-5, atol=1e-5)
  grads = [jax.grad(lambda x, s, f=f: jnp.sum(jnp.tanh(f(x, s))), argnums=(0, 1))(x, state)
           for f in (fast, ref)]
  for a, b in zip(jax.tree.leaves(grads[0]), jax.tree.leaves(grads[1])):
    np.testing.assert_allclose(a, b, rtol=1e-4, atol=1e-5)


@pytest.mark.parametrize("hw,cin,cout,k,stride", [((2, 2), 16, 8, 3, 1), ((3, 4), 8, 16, 3, 2),
                                                  ((1, 2), 12, 4, 3, 1), ((5, 6), 3, 8, 7, 2)])
def test_tiny_image_conv_equals_the_xla_convolution(hw, cin, cout, k, stride):
  # `layers.Conv` computes images smaller than the kernel by `patch_conv` (a speed fix):
  # outputs and both gradients equal XLA's convolution.
  conv = L.conv(cin, cout, k, stride, use_bias=True, rngs=nnx.Rngs(0))
  x = jax.random.normal(jax.random.key(1), (3, *hw, cin))
  w, b = conv.kernel[...], jax.random.normal(jax.random.key(2), (cout,))
  pad = ((k // 2, k // 2),) * 2

  def ours(x, w):
    conv.kernel[...] = w
    conv.bias[...] = b
    return conv(x)

  def plain(x, w):
    return jax.lax.conv_general_dilated(x, w, (stride, stride), pad,
                                        dimension_numbers=("NHWC", "HWIO", "NHWC")) + b

  y, y_ref = ours(x, w), plain(x, w)
  assert y.shape == y_ref.shape
  np.testing.assert_allclose(y, y_ref, rtol=1e-5, atol=1e-5)
  g = jax.random.normal(jax.random.key(3), y.shape)
  loss = lambda f: (lambda x, w: jnp.sum(f(x, w) * g))
  gx, gw = jax.grad(loss(lambda x, w: L.patch_conv(x, w, (stride, stride), pad) + b),
                    (0, 1))(x, w)
  rx, rw = jax.grad(loss(plain), (0, 1))(x, w)
  np.testing.assert_allclose(gx, rx, rtol=1e-5, atol=1e-5)
  np.testing.assert_allclose(gw, rw, rtol=1e-5, atol=1e-4)
  # The dispatch takes the plain convolution on images larger than the kernel.
  big = jax.random.normal(jax.random.key(4), (1, 12, 12, cin))
  np.testing.assert_allclose(conv(big), jax.lax.conv_general_dilated(
      big, conv.kernel[...], (stride, stride), pad,
      dimension_numbers=("NHWC", "HWIO", "NHWC")) + conv.bias[...], rtol=1e-5, atol=1e-5)
