"""Tests of networks.egomotion_net: shapes, counts and TF1 names from the spec, the output
scaling, legacy re-ordering, a functional reference, and mixed precision."""

import keras
import numpy as np
import pytest
import tensorflow as tf

from vid2depth_indoor.networks import EgomotionNet, tf1_variable_map

# Spec section 3 (S=3): (TF1 layer, kh, kw, in, out).
SPEC_WEIGHTS = [
    ('cnv1', 7, 7, 9, 16), ('cnv2', 5, 5, 16, 32), ('cnv3', 3, 3, 32, 64),
    ('cnv4', 3, 3, 64, 128), ('cnv5', 3, 3, 128, 256), ('pose/cnv6', 3, 3, 256, 256),
    ('pose/cnv7', 3, 3, 256, 256), ('pose/pred', 1, 1, 256, 12),
]


@pytest.fixture(scope='module')
def net():
  model = EgomotionNet(seq_length=3)
  model.build()
  return model


def test_parameter_counts_from_the_layer_table(net):
  trainable = sum(kh * kw * i * o + o for _, kh, kw, i, o in SPEC_WEIGHTS)
  moving = sum(2 * o for name, _, _, _, o in SPEC_WEIGHTS if name != 'pose/pred')
  assert (trainable, moving) == (1_590_668, 2_016)
  assert sum(int(np.prod(v.shape)) for v in net.trainable_variables) == trainable
  assert sum(int(np.prod(v.shape)) for v in net.non_trainable_variables) == moving


def test_tf1_variable_map_names_and_shapes(net):
  expected = {}
  for name, kh, kw, i, o in SPEC_WEIGHTS:
    expected[f'pose_exp_net/{name}/weights'] = (kh, kw, i, o)
    if name == 'pose/pred':
      expected['pose_exp_net/pose/pred/biases'] = (o,)
    else:
      for var in ('beta', 'moving_mean', 'moving_variance'):
        expected[f'pose_exp_net/{name}/BatchNorm/{var}'] = (o,)
  names = tf1_variable_map(net)
  assert {k: tuple(v.shape) for k, v in names.items()} == expected
  assert len({id(v) for v in names.values()}) == len(net.variables)
  five = tf1_variable_map(EgomotionNet(seq_length=5))
  assert tuple(five['pose_exp_net/cnv1/weights'].shape) == (7, 7, 15, 16)
  assert tuple(five['pose_exp_net/pose/pred/weights'].shape) == (1, 1, 256, 24)


@pytest.mark.parametrize('height,width', [(192, 320), (128, 416), (32, 64)])
def test_output_shape(net, height, width):
  out = net(tf.random.uniform([2, height, width, 9]), training=False)
  assert out.shape == (2, 2, 6) and out.dtype == tf.float32


def test_bad_inputs(net):
  with pytest.raises(ValueError, match='channels'):
    net(tf.zeros([1, 32, 64, 6]))
  with pytest.raises(ValueError, match='divisible by 16'):
    net(tf.zeros([1, 40, 64, 9]))
  with pytest.raises(ValueError, match='legacy_mode'):
    EgomotionNet(seq_length=2, legacy_mode=True)


def test_output_is_scaled_mean_of_the_prediction():
  # Zero kernels: every feature map is 0 (BN of zeros is 0 with beta 0), so the prediction is
  # its bias, averaged over H x W, reshaped to [S-1, 6] and multiplied by 0.01.
  net = EgomotionNet(seq_length=3)
  for name, var in tf1_variable_map(net).items():
    if name.endswith('weights'):
      var.assign(tf.zeros(var.shape))
  bias = np.arange(12, dtype=np.float32) - 5
  net.pose_pred.conv.bias.assign(bias)
  out = net(tf.random.uniform([2, 64, 128, 9]), training=True).numpy()
  np.testing.assert_allclose(out, np.tile(0.01 * bias.reshape(1, 2, 6), (2, 1, 1)), atol=1e-7)


def _reference(stack, weights):
  x = stack
  for name, _, _, _, _ in SPEC_WEIGHTS[:-1]:
    x = tf.nn.conv2d(x, weights[f'pose_exp_net/{name}/weights'], 2, 'SAME')
    mean, var = tf.nn.moments(x, [0, 1, 2])
    beta = weights[f'pose_exp_net/{name}/BatchNorm/beta']
    x = tf.nn.relu((x - mean) / tf.sqrt(var + 1e-3) + beta)
  x = tf.nn.conv2d(x, weights['pose_exp_net/pose/pred/weights'], 1, 'SAME')
  x = x + weights['pose_exp_net/pose/pred/biases']
  return 0.01 * tf.reshape(tf.reduce_mean(x, [1, 2]), [-1, 2, 6])


def _randomise(names, seed):
  rng = np.random.default_rng(seed)
  for name, var in names.items():
    if 'moving' not in name:
      var.assign(rng.normal(0, 0.05 if 'weights' in name else 0.3, var.shape))


def test_matches_functional_reference_and_legacy_reorders():
  net = EgomotionNet(seq_length=3)
  names = tf1_variable_map(net)
  _randomise(names, 0)
  legacy = EgomotionNet(seq_length=3, legacy_mode=True)
  for name, var in tf1_variable_map(legacy).items():
    var.assign(names[name])
  stack = np.random.default_rng(1).uniform(size=(2, 64, 128, 9)).astype(np.float32)
  weights = {k: tf.convert_to_tensor(v) for k, v in names.items()}
  np.testing.assert_allclose(net(stack, training=True).numpy(),
                             _reference(tf.constant(stack), weights).numpy(), rtol=1e-3,
                             atol=1e-5)
  # Legacy: the net sees [middle, before, after] = frames [1, 0, 2].
  reordered = np.concatenate([stack[..., 3:6], stack[..., 0:3], stack[..., 6:9]], axis=-1)
  np.testing.assert_allclose(legacy(stack, training=True).numpy(),
                             net(reordered, training=True).numpy(), rtol=1e-4, atol=1e-6)
  assert not np.allclose(legacy(stack, training=True).numpy(), net(stack, training=True).numpy())


def test_mixed_bfloat16_outputs_float32():
  previous = keras.config.dtype_policy()
  keras.config.set_dtype_policy('mixed_bfloat16')
  try:
    net16 = EgomotionNet()
  finally:
    keras.config.set_dtype_policy(previous)
  net32 = EgomotionNet()
  names32 = tf1_variable_map(net32)
  _randomise(names32, 2)
  for name, var in tf1_variable_map(net16).items():
    var.assign(names32[name])
  assert net16.cnv1.conv.compute_dtype == 'bfloat16'
  stack = tf.random.uniform([2, 64, 128, 9])
  out16 = net16(stack, training=False)
  out32 = net32(stack, training=False)
  assert out16.dtype == tf.float32
  diff = np.abs(out16.numpy() - out32.numpy())
  assert 0 < diff.max() < 0.05 * np.abs(out32.numpy()).max()
