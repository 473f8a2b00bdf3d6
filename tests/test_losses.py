"""The paper's losses on hand-computed values (Eq. 1, DeepVO's L2, cross-entropy)."""

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jtopo.train import losses

PRED = jnp.array([[3.0, 4.0, 0.0, 1.0],     # translation off by (3, 4): norm 5; rotation exact
                  [0.0, 0.0, 0.6, 0.8]])    # translation exact; rotation off by (0.6, -0.2)
TARGET = jnp.array([[0.0, 0.0, 0.0, 1.0],
                    [0.0, 0.0, 0.0, 1.0]])


@pytest.mark.parametrize("beta", [1.0, 10.0, 100.0])
def test_eq1_hand_computed(beta):
  loss, terms = losses.vo_loss(PRED, TARGET, beta=beta)
  t = (5.0 + 0.0) / 2
  r = (0.0 + math.sqrt(0.6 ** 2 + 0.2 ** 2)) / 2
  np.testing.assert_allclose(terms["loss_translation"], t, rtol=1e-6)
  np.testing.assert_allclose(terms["loss_rotation"], r, rtol=1e-6)
  np.testing.assert_allclose(loss, t + beta * r, rtol=1e-6)


def test_eq1_default_beta_is_the_papers():
  assert losses.DEFAULT_BETA == 10.0
  np.testing.assert_allclose(losses.vo_loss(PRED, TARGET)[0],
                             2.5 + 10.0 * math.sqrt(0.4) / 2, rtol=1e-6)


def test_eq1_norms_are_not_squared():
  # Doubling the error doubles an L2-norm loss (a squared loss would quadruple it).
  l1, _ = losses.vo_loss(TARGET + 0.1, TARGET)
  l2, _ = losses.vo_loss(TARGET + 0.2, TARGET)
  np.testing.assert_allclose(l2, 2 * l1, rtol=1e-5)


def test_eq1_gradient_is_finite_at_a_perfect_prediction():
  g = jax.grad(lambda p: losses.vo_loss(p, TARGET)[0])(TARGET)
  assert np.all(np.isfinite(g))
  np.testing.assert_array_equal(g, 0.0)


def test_eq1_gradient_hand_computed():
  # d/dp ||p - t|| = (p - t) / ||p - t||, over the batch mean.
  g = jax.grad(lambda p: losses.vo_loss(p, TARGET, beta=10.0)[0])(PRED)
  np.testing.assert_allclose(g[0, :2], np.array([3.0, 4.0]) / 5.0 / 2, rtol=1e-6)
  np.testing.assert_allclose(g[1, 2:], 10.0 * np.array([0.6, -0.2]) / math.sqrt(0.4) / 2,
                             rtol=1e-5)


def test_deepvo_l2_equal_weights_hand_computed():
  loss, terms = losses.l2_loss(PRED, TARGET)
  # Sample 1: 9 + 16 = 25 on translation; sample 2: 0.36 + 0.04 = 0.4 on rotation.
  np.testing.assert_allclose(terms["loss_translation"], 12.5, rtol=1e-6)
  np.testing.assert_allclose(terms["loss_rotation"], 0.2, rtol=1e-6)
  np.testing.assert_allclose(loss, 12.7, rtol=1e-6)


def test_place_cross_entropy_hand_computed():
  logits = jnp.array([[2.0, 0.0, 0.0], [0.0, 1.0, 0.0]])
  labels = jnp.array([0, 2])
  loss, terms = losses.place_loss(logits, labels)
  ce0 = -math.log(math.exp(2) / (math.exp(2) + 2))
  ce1 = -math.log(1 / (math.e + 2))
  np.testing.assert_allclose(loss, (ce0 + ce1) / 2, rtol=1e-6)
  np.testing.assert_allclose(terms["accuracy"], 0.5)


def test_soft_place_targets_weigh_the_neighbours_by_distance():
  # Nodes along a line 1 m apart, and one at the origin facing back.
  nodes = np.array([[0.0, 0, 0], [1, 0, 0], [2, 0, 0], [3, 0, 0], [0, 0, math.pi]])
  soft = losses.soft_place_targets(nodes, sigma_m=1.0)
  w = np.exp(-0.5 * np.arange(4) ** 2)
  np.testing.assert_allclose(soft[0], np.append(w / w.sum(), 0.0), rtol=1e-6)
  np.testing.assert_allclose(soft.sum(axis=1), 1.0, rtol=1e-6)
  assert soft[4].tolist() == [0, 0, 0, 0, 1]  # alone in its direction
  # A narrow Gaussian is the one-hot target; the loss then equals the integer-label one.
  narrow = losses.soft_place_targets(nodes, sigma_m=0.05)
  np.testing.assert_allclose(narrow, np.eye(5), atol=1e-6)
  logits = jnp.array([[2.0, 0.5, 0.0, -1.0, 0.3], [0.0, 1.0, 0.0, 0.2, 0.1]])
  labels = jnp.array([0, 2])
  np.testing.assert_allclose(losses.place_loss(logits, labels, narrow)[0],
                             losses.place_loss(logits, labels)[0], rtol=1e-5)
  # Hand-computed: the soft cross-entropy is -sum_j q_j log p_j of the label's row.
  logp = np.asarray(jax.nn.log_softmax(logits))
  want = -np.mean([np.dot(soft[0], logp[0]), np.dot(soft[2], logp[1])])
  np.testing.assert_allclose(losses.place_loss(logits, labels, soft)[0], want, rtol=1e-5)
  with pytest.raises(ValueError, match="sigma_m must be positive"):
    losses.soft_place_targets(nodes, 0.0)


def test_shape_errors():
  with pytest.raises(ValueError, match=r"\[B, 4\]"):
    losses.vo_loss(jnp.zeros((2, 3)), jnp.zeros((2, 3)))
  with pytest.raises(ValueError, match="labels"):
    losses.place_loss(jnp.zeros((2, 3)), jnp.zeros((3,), jnp.int32))
