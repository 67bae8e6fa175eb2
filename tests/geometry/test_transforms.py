"""Tests of geometry.transforms: Euler convention vs scipy, round trips, inverses, gradients."""

import numpy as np
import pytest
import tensorflow as tf
from scipy.spatial.transform import Rotation

from tests.geometry import numpy_reference
from vid2depth_indoor import geometry
from vid2depth_indoor.geometry import transforms


def _random_vectors(n, seed, max_angle=1.2):
  rng = np.random.default_rng(seed)
  vec = np.concatenate([rng.uniform(-2, 2, (n, 3)), rng.uniform(-max_angle, max_angle, (n, 3))],
                       axis=1)
  return vec.astype(np.float32)


def test_euler_matches_scipy_intrinsic_xyz():
  # R = Rx . Ry . Rz is scipy's intrinsic 'XYZ' sequence.
  angles = _random_vectors(20, 0, max_angle=3.0)[:, 3:]
  ours = transforms.euler_to_matrix(angles[:, 0], angles[:, 1], angles[:, 2]).numpy()
  expected = Rotation.from_euler('XYZ', angles.astype(np.float64)).as_matrix()
  np.testing.assert_allclose(ours, expected, atol=2e-6)


def test_euler_single_axes_are_the_spec_matrices():
  c, s = np.cos(0.3), np.sin(0.3)
  zero = tf.zeros([])
  angle = tf.constant(0.3)
  np.testing.assert_allclose(transforms.euler_to_matrix(angle, zero, zero),
                             [[1, 0, 0], [0, c, -s], [0, s, c]], atol=1e-7)
  np.testing.assert_allclose(transforms.euler_to_matrix(zero, angle, zero),
                             [[c, 0, s], [0, 1, 0], [-s, 0, c]], atol=1e-7)
  np.testing.assert_allclose(transforms.euler_to_matrix(zero, zero, angle),
                             [[c, -s, 0], [s, c, 0], [0, 0, 1]], atol=1e-7)


def test_euler_angles_are_clipped_to_pi():
  big = transforms.euler_to_matrix(tf.constant(4.0), tf.constant(-5.0), tf.constant(0.0))
  clipped = transforms.euler_to_matrix(tf.constant(np.pi, tf.float32),
                                       tf.constant(-np.pi, tf.float32), tf.constant(0.0))
  np.testing.assert_allclose(big, clipped, atol=1e-7)
  with tf.GradientTape() as tape:
    angle = tf.constant(4.0)
    tape.watch(angle)
    out = tf.reduce_sum(transforms.euler_to_matrix(angle, tf.zeros([]), tf.zeros([])))
  assert float(tape.gradient(out, angle)) == 0.0


def test_vec_to_mat_matches_reference_and_maps_points():
  vec = _random_vectors(5, 1)
  mats = transforms.egomotion_vec_to_mat(vec).numpy()
  for v, m in zip(vec, mats):
    np.testing.assert_allclose(m, numpy_reference.egomotion_matrix(v), atol=2e-6)
    np.testing.assert_array_equal(m[3], [0, 0, 0, 1])
    np.testing.assert_allclose(m[:3, 3], v[:3])


def test_vec_mat_vec_round_trip():
  vec = _random_vectors(50, 2, max_angle=1.4)
  back = transforms.mat_to_egomotion_vec(transforms.egomotion_vec_to_mat(vec)).numpy()
  np.testing.assert_allclose(back, vec, atol=2e-5)


def test_mat_to_vec_is_exact_away_from_the_first_order_regime():
  # Large angles: an Rz.Ry.Rx read-back (the ICP op's) would be off; ours inverts Rx.Ry.Rz.
  vec = np.array([[0.1, -0.2, 0.3, 1.0, -0.9, 2.5]], np.float32)
  back = transforms.mat_to_egomotion_vec(transforms.egomotion_vec_to_mat(vec)).numpy()
  np.testing.assert_allclose(back, vec, atol=2e-5)


def test_invert_and_compose():
  vec = _random_vectors(4, 3)
  mats = transforms.egomotion_vec_to_mat(vec)
  inv = transforms.invert_transform(mats)
  np.testing.assert_allclose(inv.numpy(), np.linalg.inv(mats.numpy()), atol=2e-5)
  np.testing.assert_allclose(transforms.compose(mats, inv).numpy(), np.tile(np.eye(4), (4, 1, 1)),
                             atol=2e-5)
  # compose(a, b) applies b first.
  a, b = mats[:2], mats[2:]
  point = np.array([0.3, -1.0, 2.0, 1.0])
  expected = np.einsum('bij,bj->bi', a.numpy(), np.einsum('bij,j->bi', b.numpy(), point))
  np.testing.assert_allclose(np.einsum('bij,j->bi', transforms.compose(a, b).numpy(), point),
                             expected, atol=2e-5)


def test_negated_vector_is_only_a_first_order_inverse():
  vec = np.array([[0.2, 0.0, 0.1, 0.3, 0.2, -0.1]], np.float32)
  forward = transforms.egomotion_vec_to_mat(vec)
  negated = transforms.egomotion_vec_to_mat(-vec)
  exact = transforms.invert_transform(forward)
  assert np.abs(negated.numpy() - exact.numpy()).max() > 1e-3
  small = vec * 1e-3
  np.testing.assert_allclose(transforms.egomotion_vec_to_mat(-small).numpy(),
                             transforms.invert_transform(
                                 transforms.egomotion_vec_to_mat(small)).numpy(), atol=1e-6)


def test_dynamic_batch():
  fn = tf.function(transforms.egomotion_vec_to_mat,
                   input_signature=[tf.TensorSpec([None, 6], tf.float32)])
  for batch in (1, 3):
    assert fn(tf.zeros([batch, 6])).shape == (batch, 4, 4)


def test_float64_gradients():
  vec = tf.constant(_random_vectors(2, 4).astype(np.float64))
  theoretical, numerical = tf.test.compute_gradient(tf.function(
      lambda v: transforms.mat_to_egomotion_vec(transforms.egomotion_vec_to_mat(v))), [vec])
  np.testing.assert_allclose(theoretical[0], numerical[0], atol=1e-6)
  theoretical, numerical = tf.test.compute_gradient(tf.function(
      lambda v: transforms.invert_transform(transforms.egomotion_vec_to_mat(v))), [vec])
  np.testing.assert_allclose(theoretical[0], numerical[0], atol=1e-6)


def test_refuses_half_precision_and_bad_shapes():
  with pytest.raises(geometry.GeometryInputError, match='bfloat16'):
    transforms.egomotion_vec_to_mat(tf.zeros([1, 6], tf.bfloat16))
  with pytest.raises(ValueError, match='egomotion_vec_to_mat'):
    transforms.egomotion_vec_to_mat(tf.zeros([1, 5]))
