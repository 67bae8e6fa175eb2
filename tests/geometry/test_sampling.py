"""Tests of geometry.sampling: vid2depth's bilinear sampler and mask vs a numpy reference.

Every test runs both samplers: the native BilinearSample op (CPU processes with the filters
library) and the stock-op version (GPUs, no library); the last tests compare the two directly.
"""

import numpy as np
import pytest
import tensorflow as tf

from tests.conftest import require_op_library
from tests.geometry import numpy_reference
from vid2depth_indoor import geometry
from vid2depth_indoor.geometry import sampling

H, W = 6, 8


@pytest.fixture(autouse=True, params=['native', 'stock'])
def sampler(request, monkeypatch):
  if request.param == 'native':
    require_op_library('filters')
  monkeypatch.setattr(sampling, 'STOCK_OPS', request.param == 'stock')
  return request.param


def _op_types(fn, *specs):
  return [op.type for op in tf.function(fn).get_concrete_function(*specs).graph.get_operations()]


def test_the_chosen_sampler_runs(sampler):
  spec = tf.TensorSpec([1, H, W], tf.float32)
  types = _op_types(lambda img, x, y: sampling.bilinear_sample_xy(img, x, y),
                    tf.TensorSpec([1, H, W, 3], tf.float32), spec, spec)
  assert ('BilinearSample' in types) == (sampler == 'native'), types
  assert ('GatherV2' in types) == (sampler == 'stock'), types


def _coords(batch, seed):
  """Random coordinates in and around the image, plus exact integers on every edge."""
  rng = np.random.default_rng(seed)
  x = rng.uniform(-2.0, W + 1.0, (batch, H, W))
  y = rng.uniform(-2.0, H + 1.0, (batch, H, W))
  x[:, 0, :4] = [0.0, W - 1.0, W - 1.0, 3.0]
  y[:, 0, :4] = [2.0, 2.0, H - 1.0, H - 1.0]
  x[:, 1, :3] = [-0.5, W - 1.5, W - 0.5]
  y[:, 1, :3] = [1.5, 0.0, 1.0]
  return x.astype(np.float32), y.astype(np.float32)


@pytest.mark.parametrize('rule', ['original', 'inclusive'])
def test_matches_numpy_reference(rule):
  rng = np.random.default_rng(0)
  image = rng.uniform(size=(2, H, W, 3)).astype(np.float32)
  x, y = _coords(2, 1)
  sampled, mask = sampling.bilinear_sample(image, np.stack([x, y], axis=-1), rule)
  assert sampled.shape == (2, H, W, 3) and mask.shape == (2, H, W, 1)
  for b in range(2):
    ref, ref_mask = numpy_reference.bilinear_sample(image[b], x[b], y[b], rule)
    np.testing.assert_allclose(sampled[b].numpy(), ref, atol=2e-5)  # garbage included
    np.testing.assert_array_equal(mask[b, ..., 0].numpy(), ref_mask)


def test_edge_rules_on_the_last_row_and_column():
  image = np.arange(H * W, dtype=np.float32).reshape(1, H, W, 1)
  x = np.array([[[W - 1.0, 0.0, W - 1.0, W - 1.5, 0.0]]], np.float32)
  y = np.array([[[0.0, H - 1.0, H - 1.0, 1.0, 0.0]]], np.float32)
  _, original = sampling.bilinear_sample_xy(image, x, y, 'original')
  sampled, inclusive = sampling.bilinear_sample_xy(image, x, y, 'inclusive')
  # x = W-1 or y = H-1 exactly: invalid in vid2depth (x1 = W would be outside), valid if inclusive.
  np.testing.assert_array_equal(original[0, 0, :, 0], [0, 0, 0, 1, 1])
  np.testing.assert_array_equal(inclusive[0, 0, :, 0], [1, 1, 1, 1, 1])
  # And the inclusive values are the pixels themselves (weights from the clamped x1, y1).
  np.testing.assert_allclose(sampled[0, 0, :3, 0], [W - 1, (H - 1) * W, H * W - 1])


def test_integer_coordinates_reproduce_the_image():
  rng = np.random.default_rng(2)
  image = rng.uniform(size=(1, H, W, 3)).astype(np.float32)
  ys, xs = np.mgrid[0:H, 0:W].astype(np.float32)
  sampled, mask = sampling.bilinear_sample_xy(image, xs[None], ys[None])
  valid = mask[0, ..., 0].numpy() == 1
  assert valid[:H - 1, :W - 1].all() and not valid[H - 1].any() and not valid[:, W - 1].any()
  np.testing.assert_allclose(sampled[0].numpy()[valid], image[0][valid], atol=1e-6)


def test_gradients_float64_and_mask_has_none():
  rng = np.random.default_rng(3)
  image = tf.constant(rng.uniform(size=(1, 4, 5, 2)))
  # Keep away from integer coordinates, where the sampler has kinks.
  x = tf.constant(rng.integers(0, 4, (1, 3, 3)) + rng.uniform(0.2, 0.8, (1, 3, 3)))
  y = tf.constant(rng.integers(0, 3, (1, 3, 3)) + rng.uniform(0.2, 0.8, (1, 3, 3)))
  sample = tf.function(lambda img, xx, yy: sampling.bilinear_sample_xy(img, xx, yy)[0])
  theoretical, numerical = tf.test.compute_gradient(sample, [image, x, y])
  for t, n in zip(theoretical, numerical):
    np.testing.assert_allclose(t, n, atol=1e-6)
  with tf.GradientTape() as tape:
    tape.watch(x)
    mask = sampling.bilinear_sample_xy(image, x, y)[1]
  assert tape.gradient(mask, x) is None


def test_bad_arguments():
  image = tf.zeros([1, H, W, 3])
  coords = tf.zeros([1, H, W, 2])
  with pytest.raises(ValueError, match='mask_edge_rule'):
    sampling.bilinear_sample(image, coords, 'nearest')
  with pytest.raises(ValueError, match='bilinear_sample'):
    sampling.bilinear_sample(image, tf.zeros([2, H, W, 2]))
  with pytest.raises(geometry.GeometryInputError, match='bfloat16'):
    sampling.bilinear_sample(tf.cast(image, tf.bfloat16), coords)
  with pytest.raises(geometry.GeometryInputError, match='same precision'):
    sampling.bilinear_sample(tf.cast(image, tf.float64), coords)


def test_dynamic_batch():
  fn = tf.function(sampling.bilinear_sample, input_signature=[
      tf.TensorSpec([None, H, W, 3], tf.float32), tf.TensorSpec([None, H, W, 2], tf.float32)])
  for batch in (1, 3):
    sampled, mask = fn(tf.ones([batch, H, W, 3]), tf.ones([batch, H, W, 2]))
    assert sampled.shape == (batch, H, W, 3) and mask.shape == (batch, H, W, 1)
    np.testing.assert_allclose(sampled.numpy(), 1.0)


def _sample_and_gradients(image, x, y, rule, upstream, stock, monkeypatch):
  """(sampled, mask, d image, d x, d y) of sum(sampled * upstream), one sampler."""
  monkeypatch.setattr(sampling, 'STOCK_OPS', stock)
  image, x, y = (tf.constant(v) for v in (image, x, y))
  with tf.GradientTape() as tape:
    tape.watch([image, x, y])
    sampled, mask = sampling.bilinear_sample_xy(image, x, y, rule)
    loss = tf.reduce_sum(sampled * upstream)
  grads = tape.gradient(loss, [image, x, y])
  return [t.numpy() for t in [sampled, mask] + grads]


@pytest.mark.parametrize('rule', ['original', 'inclusive'])
@pytest.mark.parametrize('dtype', [np.float32, np.float64])
def test_native_equals_stock_values_and_gradients(rule, dtype, sampler, monkeypatch):
  """Coordinates inside, on every edge, outside, far outside, +-inf and NaN; 1 and 3 channels;
  an image of one column and one row too."""
  if sampler == 'stock':
    pytest.skip('compares the two samplers once')
  rng = np.random.default_rng(7)
  for shape, channels in (((2, H, W), 3), ((1, H, W), 1), ((1, 1, W), 2), ((1, H, 1), 1)):
    b, h, w = shape
    image = rng.uniform(size=(b, h, w, channels)).astype(dtype)
    x = rng.uniform(-2.0, w + 1.0, (b, 5, 7))
    y = rng.uniform(-2.0, h + 1.0, (b, 5, 7))
    x[:, 0, :7] = [0.0, w - 1.0, w - 1.0, -1e10, 1e10, np.inf, np.nan]
    y[:, 0, :7] = [h - 1.0, 0.0, h - 1.0, 0.5, -np.inf, 0.5, 0.5]
    x[:, 1, :4] = [-0.5, w - 1.5, w - 0.5, 3e9]
    y[:, 1, :4] = [np.nan, 2.0 ** 31, -1.0, h - 1.0]
    upstream = rng.normal(size=(b, 5, 7, channels)).astype(dtype)
    native, stock = (_sample_and_gradients(image, x.astype(dtype), y.astype(dtype), rule,
                                           upstream, use_stock, monkeypatch)
                     for use_stock in (False, True))
    tolerance = 1e-5 if dtype == np.float32 else 1e-12
    for name, a, e in zip(('sampled', 'mask', 'd image', 'd x', 'd y'), native, stock):
      assert a.shape == e.shape and a.dtype == e.dtype, name
      np.testing.assert_allclose(a, e, rtol=tolerance, atol=tolerance, err_msg=name)


def test_native_sampler_is_one_op_each_way_and_traces_a_smaller_warp(sampler, monkeypatch):
  if sampler == 'stock':
    pytest.skip('counts the native graph once')
  spec = tf.TensorSpec([2, H, W], tf.float32)
  image_spec = tf.TensorSpec([2, H, W, 3], tf.float32)

  def loss(image, x, y):
    with tf.GradientTape() as tape:
      tape.watch([image, x, y])
      out = tf.reduce_sum(sampling.bilinear_sample_xy(image, x, y)[0])
    return tape.gradient(out, [image, x, y])

  native = _op_types(loss, image_spec, spec, spec)
  assert native.count('BilinearSample') == 1 and native.count('BilinearSampleGrad') == 1
  monkeypatch.setattr(sampling, 'STOCK_OPS', True)
  stock = _op_types(loss, image_spec, spec, spec)
  assert len(native) * 5 < len(stock), (len(native), len(stock))
