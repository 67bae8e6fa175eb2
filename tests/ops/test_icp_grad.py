"""The ICP op's gradient (the original's mapping) and the 3D loss built on it (losses/icp_loss.py).

The gradient is deliberately approximate (d p = -d residual, d ego = -d transform), so besides
the exact mapping we only check that near the identity it points downhill: a positive cosine
with a central finite-difference gradient of the 3D loss (computed in one batched op call).
"""

import sys

import numpy as np
import pytest
import tensorflow as tf

from tests.conftest import REPO_ROOT, require_op_library
from vid2depth_indoor.geometry.checks import GeometryInputError

sys.path.insert(0, str(REPO_ROOT / 'scripts'))
import icp_reference as ref  # pylint: disable=wrong-import-position

NEAR_IDENTITY_MOTION = np.array([0.01, -0.005, 0.01, np.deg2rad(0.3), np.deg2rad(-0.5),
                                 np.deg2rad(0.2)])


@pytest.fixture(scope='module')
def icp_module():
  require_op_library('icp')
  from vid2depth_indoor.ops import icp as module  # pylint: disable=import-outside-toplevel
  return module


@pytest.fixture(scope='module')
def icp_loss():
  require_op_library('icp')
  from vid2depth_indoor.losses import icp_loss as module  # pylint: disable=import-outside-toplevel
  return module


def _pair(height=12, width=16, motion=NEAR_IDENTITY_MOTION):
  depth = ref.synthetic_depth(height, width)
  return ref.frame_pair(depth, ref.intrinsics(height, width), motion)


@pytest.mark.parametrize('dtype', [tf.float32, tf.float64])
def test_gradient_mapping_is_exactly_the_originals(icp_module, dtype):
  cloud_target, cloud_source = _pair()
  p = tf.constant(np.stack([cloud_target, cloud_source]), dtype)
  q = tf.constant(np.stack([cloud_source, cloud_target]), dtype)
  ego = tf.constant([[0.01, 0, 0, 0, 0.01, 0], [0, 0, 0, 0, 0, 0]], dtype)
  rng = np.random.default_rng(0)
  w_residual = tf.constant(rng.normal(size=p.shape), dtype)
  w_transform = tf.constant(rng.normal(size=(2, 6)), dtype)

  @tf.function
  def graph_gradients(p, ego, q):
    with tf.GradientTape() as tape:
      tape.watch([p, ego, q])
      transform, residual = icp_module.icp(p, ego, q)
      loss = tf.reduce_sum(w_residual * residual) + tf.reduce_sum(w_transform * transform)
    return tape.gradient(loss, [p, ego, q])

  with tf.GradientTape() as tape:
    tape.watch([p, ego, q])
    transform, residual = icp_module.icp(p, ego, q)
    loss = tf.reduce_sum(w_residual * residual) + tf.reduce_sum(w_transform * transform)
  for d_p, d_ego, d_q in (tape.gradient(loss, [p, ego, q]), graph_gradients(p, ego, q)):
    np.testing.assert_array_equal(d_p.numpy(), -w_residual.numpy())
    np.testing.assert_array_equal(d_ego.numpy(), -w_transform.numpy())
    assert d_q is None


def _loss_per_item(icp_module, p, ego, q):
  """The 3D loss mean|transform| + mean|residual| of every batch item, float64 [B]."""
  transform, residual = icp_module.icp(p, ego, q)
  return (tf.reduce_mean(tf.abs(transform), axis=1)
          + tf.reduce_mean(tf.abs(residual), axis=[1, 2, 3]))


def _cosine(a, b):
  a, b = np.ravel(a), np.ravel(b)
  return float(a @ b / (np.linalg.norm(a) * np.linalg.norm(b)))


@pytest.mark.parametrize('ego_fraction', [0.0, 0.5])
def test_gradient_points_downhill_near_identity(icp_module, ego_fraction):
  # Central differences (step 1e-6, float64) of the loss w.r.t. every coordinate of the
  # source cloud p and of the ego-motion, all perturbations in one batch. Tolerances: the
  # ego-motion gradient is nearly the true one (transform ~ motion - ego near the identity),
  # cosine > 0.9; the cloud gradient ignores how each point moves ICP's estimate, cosine > 0.3
  # (about 0.6 here).
  cloud_target, cloud_source = _pair()
  height, width, _ = cloud_target.shape
  p = tf.constant(cloud_target[None])
  q = tf.constant(cloud_source[None])
  ego = tf.constant(ego_fraction * NEAR_IDENTITY_MOTION[None])
  with tf.GradientTape() as tape:
    tape.watch([p, ego])
    loss = _loss_per_item(icp_module, p, ego, q)[0]
  grad_p, grad_ego = tape.gradient(loss, [p, ego])

  step = 1e-6
  n = cloud_target.size
  shifts = np.eye(n).reshape(n, height, width, 3) * step
  tile_q = tf.tile(q, [n, 1, 1, 1])
  tile_ego = tf.tile(ego, [n, 1])
  fd_p = (_loss_per_item(icp_module, tf.constant(cloud_target + shifts), tile_ego, tile_q) -
          _loss_per_item(icp_module, tf.constant(cloud_target - shifts), tile_ego, tile_q))
  fd_p = fd_p.numpy().reshape(height, width, 3) / (2 * step)
  shifts = np.eye(6) * step
  tile_p = tf.tile(p, [6, 1, 1, 1])
  tile_q = tf.tile(q, [6, 1, 1, 1])
  fd_ego = (_loss_per_item(icp_module, tile_p, ego + shifts, tile_q) -
            _loss_per_item(icp_module, tile_p, ego - shifts, tile_q)).numpy() / (2 * step)

  assert _cosine(grad_ego.numpy(), fd_ego) > 0.9
  assert _cosine(grad_p.numpy(), fd_p) > 0.3


def test_loss_terms_are_the_means_of_the_op_outputs(icp_module, icp_loss):
  cloud_target, cloud_source = _pair(24, 32, NEAR_IDENTITY_MOTION * 3)
  target = tf.constant(cloud_target[None], tf.float32)
  source = tf.constant(cloud_source[None], tf.float32)
  ego = tf.constant(NEAR_IDENTITY_MOTION[None], tf.float32)
  terms = icp_loss.icp_loss_terms(target, source, ego, decomposition='exact')
  transform, residual = icp_module.icp(target, ego, source, decomposition='exact')
  np.testing.assert_array_equal(terms['transform'].numpy(), transform.numpy())
  np.testing.assert_array_equal(terms['residual'].numpy(), residual.numpy())
  assert terms['transform_loss'].numpy() == pytest.approx(np.mean(np.abs(transform.numpy())),
                                                          rel=1e-6)
  assert terms['residual_loss'].numpy() == pytest.approx(np.mean(np.abs(residual.numpy())),
                                                         rel=1e-6)
  assert terms['transform_loss'].numpy() > 1e-4 and terms['residual_loss'].numpy() > 1e-4
  assert terms['residual'].shape == target.shape


def test_loss_is_zero_for_identical_clouds(icp_loss):
  cloud_target, _ = _pair(24, 32)
  cloud = tf.constant(cloud_target[None], tf.float32)
  terms = icp_loss.icp_loss_terms(cloud, cloud, tf.zeros((1, 6)))
  assert terms['transform_loss'].numpy() < 1e-6
  assert terms['residual_loss'].numpy() < 1e-6


def test_loss_gradient_reaches_target_cloud_and_egomotion_only(icp_loss):
  cloud_target, cloud_source = _pair()
  target = tf.Variable(cloud_target[None], dtype=tf.float32)
  source = tf.Variable(cloud_source[None], dtype=tf.float32)
  ego = tf.Variable(tf.zeros((1, 6)))

  @tf.function(input_signature=[])
  def step():
    with tf.GradientTape() as tape:
      terms = icp_loss.icp_loss_terms(target, source, ego)
      loss = terms['transform_loss'] + terms['residual_loss']
    return tape.gradient(loss, [target, source, ego])

  d_target, d_source, d_ego = step()
  assert d_source is None
  # mean|.| gives -sign(value) / count through the op's mapping.
  terms = icp_loss.icp_loss_terms(target, source, ego)
  np.testing.assert_allclose(d_ego.numpy(), -np.sign(terms['transform'].numpy()) / 6, rtol=1e-6)
  np.testing.assert_allclose(d_target.numpy(),
                             -np.sign(terms['residual'].numpy()) / cloud_target.size, rtol=1e-6)


def test_loss_refuses_half_precision_and_bad_shapes(icp_loss):
  cloud = tf.zeros((2, 4, 5, 3))
  ego = tf.zeros((2, 6))
  with pytest.raises(GeometryInputError, match='bfloat16'):
    icp_loss.icp_loss_terms(tf.cast(cloud, tf.bfloat16), cloud, ego)
  with pytest.raises(GeometryInputError, match='egomotion is float16'):
    icp_loss.icp_loss_terms(cloud, cloud, tf.cast(ego, tf.float16))
  with pytest.raises(GeometryInputError, match='same precision'):
    icp_loss.icp_loss_terms(cloud, tf.cast(cloud, tf.float64), ego)
  with pytest.raises(ValueError, match='icp_loss_terms'):
    icp_loss.icp_loss_terms(cloud, tf.zeros((2, 4, 6, 3)), ego)
  with pytest.raises(ValueError, match='icp_loss_terms'):
    icp_loss.icp_loss_terms(cloud, cloud, tf.zeros((3, 6)))
