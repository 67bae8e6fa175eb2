"""Tests of the single loss terms: masked L1, SSIM (vs an independent scipy version), smoothness."""

import numpy as np
import pytest
import tensorflow as tf

from tests.geometry import numpy_reference
from vid2depth_indoor import geometry
from vid2depth_indoor.losses import photometric
from vid2depth_indoor.losses import smoothness
from vid2depth_indoor.losses import ssim


def _rand(shape, seed):
  return np.random.default_rng(seed).uniform(size=shape).astype(np.float32)


def test_reconstruction_hand_value_and_mask():
  warped = np.zeros((1, 2, 2, 1), np.float32)
  target = np.array([1.0, 2.0, 3.0, 4.0], np.float32).reshape(1, 2, 2, 1)
  mask = np.array([1.0, 0.0, 1.0, 1.0], np.float32).reshape(1, 2, 2, 1)
  terms, maps = photometric.reconstruction_loss(warped, target, mask)
  # Masked pixels count as zeros in the mean's denominator (vid2depth): (1 + 3 + 4) / 4.
  assert float(terms['reconstr']) == pytest.approx(2.0)
  np.testing.assert_array_equal(maps['error'].numpy(), target)
  terms, _ = photometric.reconstruction_loss(target, target, np.ones_like(mask))
  assert float(terms['reconstr']) == 0.0


def test_ssim_matches_scipy_reference():
  x, y = _rand((2, 9, 12, 3), 0), _rand((2, 9, 12, 3), 1)
  ours = ssim.ssim_error_map(x, y).numpy()
  assert ours.shape == (2, 7, 10, 3)
  np.testing.assert_allclose(ours, numpy_reference.ssim_error(x, y), atol=1e-5)
  # Correlated images give smaller errors; identical ones exactly 0.
  near = np.clip(x + 0.05 * _rand(x.shape, 2), 0, 1)
  assert ssim.ssim_error_map(x, near).numpy().mean() < ours.mean()
  np.testing.assert_allclose(ssim.ssim_error_map(x, x).numpy(), 0.0, atol=1e-6)


@pytest.mark.parametrize('pool', ['avg', 'min'])
def test_ssim_loss_mask_pooling(pool):
  x, y = _rand((1, 8, 10, 3), 3), _rand((1, 8, 10, 3), 4)
  mask = np.ones((1, 8, 10, 1), np.float32)
  mask[0, 2:4, 5:9] = 0.0
  terms, maps = ssim.ssim_loss(x, y, mask, pool)
  pooled = numpy_reference.pool_mask(mask, pool)
  np.testing.assert_allclose(maps['mask'].numpy(), pooled, atol=1e-6)
  expected = np.mean(numpy_reference.ssim_error(x, y) * pooled)
  assert float(terms['ssim']) == pytest.approx(expected, abs=1e-5)
  with pytest.raises(ValueError, match='mask_pool'):
    ssim.ssim_loss(x, y, mask, 'max')


def test_ssim_gradient_float64():
  x = tf.constant(np.random.default_rng(5).uniform(0.2, 0.8, (1, 5, 6, 2)))
  y = tf.constant(np.random.default_rng(6).uniform(0.2, 0.8, (1, 5, 6, 2)))
  theoretical, numerical = tf.test.compute_gradient(
      tf.function(lambda a: ssim.ssim_error_map(a, y)), [x], delta=1e-6)
  np.testing.assert_allclose(theoretical[0], numerical[0], atol=1e-6)


def test_ssim_clip_gradient_is_zero_outside():
  # Errors clipped at 0 or 1 pass no gradient, like tf.clip_by_value.
  values = tf.constant([-0.5, 0.0, 0.3, 1.0, 1.5])
  with tf.GradientTape() as tape:
    tape.watch(values)
    out = tf.reduce_sum(ssim._clip_unit(values))  # pylint: disable=protected-access
  np.testing.assert_array_equal(tape.gradient(out, values).numpy(), [0, 1, 1, 1, 0])


def test_smoothness_matches_reference_and_is_edge_aware():
  disparity = _rand((2, 6, 7, 1), 7) * 3
  image = _rand((2, 6, 7, 3), 8)
  terms, _ = smoothness.smoothness_loss(disparity, image)
  assert float(terms['smooth']) == pytest.approx(numpy_reference.smoothness(disparity, image),
                                                 rel=1e-5)
  # Hand value: a step of 1 in disparity between columns 1 and 2 of a 2x3 map, flat image.
  step = np.array([[0, 0, 1], [0, 0, 1]], np.float32).reshape(1, 2, 3, 1)
  flat = np.zeros((1, 2, 3, 3), np.float32)
  terms, _ = smoothness.smoothness_loss(step, flat)
  assert float(terms['smooth']) == pytest.approx(2 / 4)  # x: |d| = 1 on 2 of 4 differences
  # The same step under an image edge of height 1 in every channel is damped by e^-1.
  edge = np.repeat(step, 3, axis=3)
  terms, _ = smoothness.smoothness_loss(step, edge)
  assert float(terms['smooth']) == pytest.approx(np.exp(-1) * 2 / 4)
  terms, _ = smoothness.smoothness_loss(np.ones_like(disparity), image)
  assert float(terms['smooth']) == 0.0


def test_mean_normalised_smoothness_is_scale_invariant():
  disparity = _rand((2, 6, 7, 1), 9) * 3 + 0.5
  image = _rand((2, 6, 7, 3), 10)
  # Independent reference: the numpy smoothness of each map divided by its own mean.
  normalised = disparity / disparity.mean(axis=(1, 2), keepdims=True)
  terms, _ = smoothness.smoothness_loss(disparity, image, 'mean')
  assert float(terms['smooth']) == pytest.approx(numpy_reference.smoothness(normalised, image),
                                                 rel=1e-5)
  # The original's term grows with the global scale of disparity; the normalised one does not.
  raw_1, _ = smoothness.smoothness_loss(disparity, image)
  raw_5, _ = smoothness.smoothness_loss(5 * disparity, image)
  norm_5, _ = smoothness.smoothness_loss(5 * disparity, image, 'mean')
  assert float(raw_5['smooth']) == pytest.approx(5 * float(raw_1['smooth']), rel=1e-5)
  assert float(norm_5['smooth']) == pytest.approx(float(terms['smooth']), rel=1e-5)
  with pytest.raises(ValueError, match='normalization'):
    smoothness.smoothness_loss(disparity, image, 'max')


def test_terms_refuse_bfloat16():
  x = tf.zeros([1, 4, 4, 3], tf.bfloat16)
  with pytest.raises(geometry.GeometryInputError, match='bfloat16'):
    ssim.ssim_error_map(x, x)
  with pytest.raises(geometry.GeometryInputError, match='bfloat16'):
    smoothness.smoothness_loss(tf.zeros([1, 4, 4, 1], tf.bfloat16), tf.zeros([1, 4, 4, 3]))
  with pytest.raises(geometry.GeometryInputError, match='bfloat16'):
    photometric.reconstruction_loss(x, x, tf.zeros([1, 4, 4, 1], tf.bfloat16))
  with pytest.raises(ValueError, match='reconstruction_loss: mask'):
    photometric.reconstruction_loss(tf.zeros([1, 4, 4, 3]), tf.zeros([1, 4, 4, 3]),
                                    tf.zeros([1, 4, 4, 3]))
