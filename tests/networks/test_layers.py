"""Tests of networks.layers: TF1-legacy resizes vs numpy, slim batch norm, conv blocks."""

import keras
import numpy as np
import pytest
import tensorflow as tf

from tests.geometry import numpy_reference
from vid2depth_indoor.networks import layers


@pytest.mark.parametrize('in_size,out_size', [((2, 3), (4, 6)), ((3, 5), (4, 6)), ((4, 6), (2, 3)),
                                              ((5, 7), (5, 7))])
def test_legacy_resizes_match_numpy(in_size, out_size):
  images = np.random.default_rng(0).uniform(size=(2,) + in_size + (3,)).astype(np.float32)
  nearest = layers.resize_nearest_legacy(images, out_size).numpy()
  np.testing.assert_array_equal(nearest, numpy_reference.resize_nearest_legacy(images, *out_size))
  bilinear = layers.resize_bilinear_legacy(images, out_size).numpy()
  np.testing.assert_allclose(bilinear, numpy_reference.resize_bilinear_legacy(images, *out_size),
                             atol=1e-6)


def test_legacy_resize_differs_from_half_pixel_resize():
  images = np.random.default_rng(1).uniform(size=(1, 3, 5, 1)).astype(np.float32)
  legacy = layers.resize_bilinear_legacy(images, (6, 10)).numpy()
  modern = tf.image.resize(images, (6, 10), method='bilinear').numpy()
  assert np.abs(legacy - modern).max() > 1e-2
  # Legacy bilinear keeps the input dtype (the raw op computes in float32).
  assert layers.resize_bilinear_legacy(tf.cast(images, tf.bfloat16), (6, 10)).dtype == tf.bfloat16


def test_resize_like_only_resizes_on_mismatch():
  x = tf.random.uniform([1, 4, 6, 2])
  assert layers.resize_like(x, tf.zeros([1, 4, 6, 5])) is x
  np.testing.assert_array_equal(layers.resize_like(x, tf.zeros([1, 3, 5, 1])).numpy(),
                                numpy_reference.resize_nearest_legacy(x.numpy(), 3, 5))


def test_slim_batch_norm_matches_slim_semantics():
  rng = np.random.default_rng(2)
  x = (rng.normal(size=(3, 4, 5, 6)) * 2 + 1).astype(np.float32)
  bn = layers.SlimBatchNormalization(momentum=0.9, epsilon=1e-3, center=True, scale=False)
  bn.build(x.shape)
  assert [v.name for v in bn.trainable_variables] == ['beta']  # no gamma
  bn.beta.assign(np.arange(6, dtype=np.float32))
  out = bn(x, training=True).numpy()
  flat = x.reshape(-1, 6).astype(np.float64)
  expected = (x - flat.mean(0)) / np.sqrt(flat.var(0) + 1e-3) + np.arange(6)
  np.testing.assert_allclose(out, expected, atol=1e-4)
  # Moving averages: keras' momentum update, with slim's (fused) unbiased batch variance.
  np.testing.assert_allclose(bn.moving_mean.numpy(), 0.1 * flat.mean(0), atol=1e-5)
  np.testing.assert_allclose(bn.moving_variance.numpy(), 0.9 + 0.1 * flat.var(0, ddof=1),
                             rtol=1e-5)
  inference = bn(x, training=False).numpy()
  expected = ((x - bn.moving_mean.numpy()) / np.sqrt(bn.moving_variance.numpy() + 1e-3)
              + np.arange(6))
  np.testing.assert_allclose(inference, expected, atol=1e-4)
  assert isinstance(bn, keras.layers.BatchNormalization)


def test_slim_batch_norm_gradient_matches_keras():
  x = tf.constant(np.random.default_rng(3).normal(size=(2, 3, 4, 5)).astype(np.float32))
  ours = layers.SlimBatchNormalization(epsilon=1e-3, scale=False)
  theirs = keras.layers.BatchNormalization(epsilon=1e-3, scale=False)
  ours.build(x.shape)
  theirs.build(x.shape)
  weights = tf.constant(np.random.default_rng(4).normal(size=(2, 3, 4, 5)).astype(np.float32))
  grads = []
  for bn in (ours, theirs):
    with tf.GradientTape() as tape:
      tape.watch(x)
      loss = tf.reduce_sum(bn(x, training=True) * weights)
    grads.append(tape.gradient(loss, [x, bn.beta]))
  np.testing.assert_allclose(grads[0][0].numpy(), grads[1][0].numpy(), atol=1e-4)
  np.testing.assert_allclose(grads[0][1].numpy(), grads[1][1].numpy(), atol=1e-4)


def test_conv_block_structure_and_tf1_names():
  block = layers.ConvBlock(8, 3, 2, weight_decay=0.05, name='cnv1')
  block.build((None, None, None, 4))
  names = block.tf1_variables('scope/cnv1')
  assert {k: tuple(v.shape) for k, v in names.items()} == {
      'scope/cnv1/weights': (3, 3, 4, 8), 'scope/cnv1/BatchNorm/beta': (8,),
      'scope/cnv1/BatchNorm/moving_mean': (8,), 'scope/cnv1/BatchNorm/moving_variance': (8,)}
  assert block.conv.bias is None
  out = block(tf.random.uniform([2, 8, 10, 4]), training=True)
  assert out.shape == (2, 4, 5, 8) and float(tf.reduce_min(out)) >= 0.0
  # slim's l2_regularizer: 0.05 * sum(w^2) / 2.
  expected = 0.05 * 0.5 * float(tf.reduce_sum(tf.square(block.conv.kernel)))
  assert float(tf.add_n(block.losses)) == pytest.approx(expected, rel=1e-5)
  head = layers.ConvBlock(1, 3, 1, batch_norm=False, relu=False, name='disp1')
  head.build((None, None, None, 16))
  assert set(head.tf1_variables('s/disp1')) == {'s/disp1/weights', 's/disp1/biases'}
  deconv = layers.ConvBlock(16, 3, 2, transpose=True)
  deconv.build((None, None, None, 32))
  assert tuple(deconv.conv.kernel.shape) == (3, 3, 16, 32)  # slim's [kh, kw, out, in]
  assert deconv(tf.zeros([1, 3, 5, 32])).shape == (1, 6, 10, 16)
