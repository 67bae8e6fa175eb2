"""Tests of networks.depth_net: shapes, sizes, spec parameter counts and TF1 names, a functional
re-implementation of disp_net from the spec table, and mixed precision."""

import keras
import numpy as np
import pytest
import tensorflow as tf

from vid2depth_indoor import config
from vid2depth_indoor.networks import DepthNet, tf1_variable_map

PREFIX = 'depth_prediction/depth_net'

# Spec section 3, "Weight shapes": (layer, kh, kw, dim2, dim3) as stored by TF1 (conv
# [kh, kw, in, out], conv2d_transpose [kh, kw, out, in]).
SPEC_WEIGHTS = [
    ('cnv1', 7, 7, 3, 32), ('cnv1b', 7, 7, 32, 32), ('cnv2', 5, 5, 32, 64),
    ('cnv2b', 5, 5, 64, 64), ('cnv3', 3, 3, 64, 128), ('cnv3b', 3, 3, 128, 128),
    ('cnv4', 3, 3, 128, 256), ('cnv4b', 3, 3, 256, 256), ('cnv5', 3, 3, 256, 512),
    ('cnv5b', 3, 3, 512, 512), ('cnv6', 3, 3, 512, 512), ('cnv6b', 3, 3, 512, 512),
    ('cnv7', 3, 3, 512, 512), ('cnv7b', 3, 3, 512, 512), ('upcnv7', 3, 3, 512, 512),
    ('icnv7', 3, 3, 1024, 512), ('upcnv6', 3, 3, 512, 512), ('icnv6', 3, 3, 1024, 512),
    ('upcnv5', 3, 3, 256, 512), ('icnv5', 3, 3, 512, 256), ('upcnv4', 3, 3, 128, 256),
    ('icnv4', 3, 3, 256, 128), ('disp4', 3, 3, 128, 1), ('upcnv3', 3, 3, 64, 128),
    ('icnv3', 3, 3, 129, 64), ('disp3', 3, 3, 64, 1), ('upcnv2', 3, 3, 32, 64),
    ('icnv2', 3, 3, 65, 32), ('disp2', 3, 3, 32, 1), ('upcnv1', 3, 3, 16, 32),
    ('icnv1', 3, 3, 17, 16), ('disp1', 3, 3, 16, 1),
]
HEADS = ('disp1', 'disp2', 'disp3', 'disp4')


def _out_channels(name, d2, d3):
  return d2 if name.startswith('upcnv') else d3


@pytest.fixture(scope='module')
def net():
  model = DepthNet()
  model.build()
  return model


def test_parameter_counts_from_the_layer_table(net):
  trainable = moving = 0
  for name, kh, kw, d2, d3 in SPEC_WEIGHTS:
    trainable += kh * kw * d2 * d3 + _out_channels(name, d2, d3)  # + beta or bias
    if name not in HEADS:
      moving += 2 * _out_channels(name, d2, d3)
  assert (trainable, moving) == (31_596_900, 14_144)  # the spec's derived counts
  assert sum(int(np.prod(v.shape)) for v in net.trainable_variables) == trainable
  assert sum(int(np.prod(v.shape)) for v in net.non_trainable_variables) == moving


def test_tf1_variable_map_names_and_shapes(net):
  expected = {}
  for name, kh, kw, d2, d3 in SPEC_WEIGHTS:
    expected[f'{PREFIX}/{name}/weights'] = (kh, kw, d2, d3)
    out = _out_channels(name, d2, d3)
    if name in HEADS:
      expected[f'{PREFIX}/{name}/biases'] = (out,)
    else:
      for var in ('beta', 'moving_mean', 'moving_variance'):
        expected[f'{PREFIX}/{name}/BatchNorm/{var}'] = (out,)
  names = tf1_variable_map(net)
  assert {k: tuple(v.shape) for k, v in names.items()} == expected
  # One to one: every variable of the network appears exactly once.
  assert len({id(v) for v in names.values()}) == len(names) == len(net.variables)
  assert tf1_variable_map(DepthNet()).keys() == names.keys()  # builds an unbuilt net


@pytest.mark.parametrize('height,width', [(192, 320), (128, 416), (96, 160), (32, 64)])
def test_output_shapes_and_range(net, height, width):
  disps = net(tf.random.uniform([2, height, width, 3]), training=False)
  assert [tuple(d.shape) for d in disps] == [
      (2, height // 2 ** s, width // 2 ** s, 1) for s in range(4)]
  for d in disps:
    assert d.dtype == tf.float32
    assert float(tf.reduce_min(d)) > 0.01 and float(tf.reduce_max(d)) < 10.01


def test_rejects_sizes_not_divisible_by_16(net):
  with pytest.raises(ValueError, match='divisible by 16'):
    net(tf.zeros([1, 40, 64, 3]))
  with pytest.raises(config.ConfigError):
    net(tf.zeros([1, 32, 72, 3]))
  with pytest.raises(ValueError, match='channels'):
    net(tf.zeros([1, 32, 64, 4]))


def _reference_disp_net(image, weights, centered=False):
  """disp_net written from the spec table with plain tf.nn ops and training-mode batch norm
  (centered: every head's logits minus their per-image spatial mean, the indoor lever)."""

  def w(name, kind):
    return weights[f'{PREFIX}/{name}/{kind}']

  def bn_relu(x, name):
    mean, var = tf.nn.moments(x, [0, 1, 2])
    return tf.nn.relu((x - mean) / tf.sqrt(var + 1e-3) + w(name, 'BatchNorm/beta'))

  def conv(x, name, stride=1):
    return bn_relu(tf.nn.conv2d(x, w(name, 'weights'), stride, 'SAME'), name)

  def deconv(x, name):
    kernel = w(name, 'weights')
    shape = tf.shape(x)
    out = tf.nn.conv2d_transpose(x, kernel, [shape[0], 2 * shape[1], 2 * shape[2],
                                             kernel.shape[2]], 2, 'SAME')
    return bn_relu(out, name)

  def head(x, name):
    logits = tf.nn.conv2d(x, w(name, 'weights'), 1, 'SAME') + w(name, 'biases')
    if centered:
      logits -= tf.reduce_mean(logits, axis=[1, 2], keepdims=True)
    return tf.sigmoid(logits) * 10.0 + 0.01

  def like(x, ref):
    if x.shape[1:3] == ref.shape[1:3]:
      return x
    return tf.compat.v1.image.resize_nearest_neighbor(x, ref.shape[1:3])

  h, w_ = image.shape[1], image.shape[2]
  c1 = conv(conv(image, 'cnv1', 2), 'cnv1b')
  c2 = conv(conv(c1, 'cnv2', 2), 'cnv2b')
  c3 = conv(conv(c2, 'cnv3', 2), 'cnv3b')
  c4 = conv(conv(c3, 'cnv4', 2), 'cnv4b')
  c5 = conv(conv(c4, 'cnv5', 2), 'cnv5b')
  c6 = conv(conv(c5, 'cnv6', 2), 'cnv6b')
  c7 = conv(conv(c6, 'cnv7', 2), 'cnv7b')
  i7 = conv(tf.concat([like(deconv(c7, 'upcnv7'), c6), c6], 3), 'icnv7')
  i6 = conv(tf.concat([like(deconv(i7, 'upcnv6'), c5), c5], 3), 'icnv6')
  i5 = conv(tf.concat([like(deconv(i6, 'upcnv5'), c4), c4], 3), 'icnv5')
  i4 = conv(tf.concat([deconv(i5, 'upcnv4'), c3], 3), 'icnv4')
  d4 = head(i4, 'disp4')
  up = tf.compat.v1.image.resize_bilinear(d4, [h // 4, w_ // 4])
  i3 = conv(tf.concat([deconv(i4, 'upcnv3'), c2, up], 3), 'icnv3')
  d3 = head(i3, 'disp3')
  up = tf.compat.v1.image.resize_bilinear(d3, [h // 2, w_ // 2])
  i2 = conv(tf.concat([deconv(i3, 'upcnv2'), c1, up], 3), 'icnv2')
  d2 = head(i2, 'disp2')
  up = tf.compat.v1.image.resize_bilinear(d2, [h, w_])
  i1 = conv(tf.concat([deconv(i2, 'upcnv1'), up], 3), 'icnv1')
  return [head(i1, 'disp1'), d2, d3, d4]


@pytest.mark.parametrize('height,width,activation', [(32, 64, 'sigmoid'), (128, 416, 'sigmoid'),
                                                    (32, 64, 'centered_sigmoid')])
def test_matches_functional_reference_of_the_spec(height, width, activation):
  net = DepthNet(disp_activation=activation)
  names = tf1_variable_map(net)
  rng = np.random.default_rng(0)
  for name, var in names.items():
    # Random betas/biases too, so that a head or beta mapped to the wrong layer shows.
    if 'moving' not in name:
      var.assign(rng.normal(0, 0.05 if 'weights' in name else 0.3, var.shape))
  image = rng.uniform(size=(2, height, width, 3)).astype(np.float32)
  ours = net(image, training=True)
  ref = _reference_disp_net(tf.constant(image), {k: tf.convert_to_tensor(v)
                                                 for k, v in names.items()},
                            centered=activation == 'centered_sigmoid')
  for s, (a, b) in enumerate(zip(ours, ref)):
    np.testing.assert_allclose(a.numpy(), b.numpy(), rtol=2e-3, atol=2e-3, err_msg=f'scale {s}')
    assert float(tf.math.reduce_std(b)) > 1e-3  # a non-trivial comparison


def test_centered_sigmoid_ignores_a_uniform_shift_of_the_logits(net):
  centered = DepthNet(disp_activation='centered_sigmoid')
  centered.build()
  for a, b in zip(centered.variables, net.variables):
    a.assign(b)
  image = tf.random.uniform([2, 32, 64, 3], seed=5)
  plain = net(image, training=False)
  ours = centered(image, training=False)
  assert not np.allclose(ours[0].numpy(), plain[0].numpy(), atol=1e-3)
  # A shift of every head's bias moves the original maps, not the centred ones.
  for name in HEADS:
    getattr(centered, name).conv.bias.assign_add([3.0])
    getattr(net, name).conv.bias.assign_add([3.0])
  for a, b in zip(centered(image, training=False), ours):
    np.testing.assert_allclose(a.numpy(), b.numpy(), rtol=1e-5, atol=1e-5)
  assert not np.allclose(net(image, training=False)[0].numpy(), plain[0].numpy(), atol=1e-3)
  for name in HEADS:
    getattr(net, name).conv.bias.assign_add([-3.0])
  with pytest.raises(ValueError, match='centered_sigmoid'):
    DepthNet(disp_activation='exp')


def test_training_flag_controls_batch_norm(net):
  image = tf.random.uniform([2, 32, 64, 3])
  before = net.cnv1.bn.moving_mean.numpy().copy()
  a = net(image, training=False)[0]
  np.testing.assert_array_equal(net.cnv1.bn.moving_mean.numpy(), before)
  b = net(image, training=True)[0]
  assert not np.allclose(net.cnv1.bn.moving_mean.numpy(), before)
  assert not np.allclose(a.numpy(), b.numpy())


def test_weight_decay_losses_follow_slim():
  net = DepthNet(weight_decay=0.05)
  net.build()
  kernels = [v for v in net.trainable_variables if v.path.endswith('kernel')]
  assert len(kernels) == len(SPEC_WEIGHTS)
  expected = sum(0.5 * 0.05 * float(tf.reduce_sum(tf.square(k))) for k in kernels)
  assert float(tf.add_n(net.losses)) == pytest.approx(expected, rel=1e-5)
  assert not DepthNet(weight_decay=0.0).losses


@pytest.fixture
def bfloat16_policy():
  previous = keras.config.dtype_policy()
  keras.config.set_dtype_policy('mixed_bfloat16')
  try:
    yield
  finally:
    keras.config.set_dtype_policy(previous)


def test_mixed_bfloat16_computes_in_bfloat16_and_outputs_float32(bfloat16_policy):
  net16 = DepthNet()
  names16 = tf1_variable_map(net16)
  keras.config.set_dtype_policy('float32')
  net32 = DepthNet()
  names32 = tf1_variable_map(net32)
  for name, var in names32.items():
    names16[name].assign(var)
    assert names16[name].dtype == 'float32'  # variables stay float32
  assert net16.cnv1.conv.compute_dtype == 'bfloat16'
  assert net16.icnv1.bn.compute_dtype == 'bfloat16'
  image = tf.random.uniform([2, 32, 64, 3])
  for training in (False, True):
    out16 = net16(image, training=training)
    out32 = net32(image, training=training)
    for a, b in zip(out16, out32):
      assert a.dtype == tf.float32
      relative = np.abs(a.numpy() - b.numpy()) / b.numpy()
      assert relative.max() > 0  # bfloat16 maths, not float32
      # Batch statistics of the tiny deep maps at initialisation amplify bfloat16 rounding.
      assert np.median(relative) < (0.15 if training else 0.01)
