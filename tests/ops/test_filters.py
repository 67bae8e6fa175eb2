"""median_filter / max_filter against scipy.ndimage (mode='reflect') and numpy references.

scipy is the reference wherever it is well defined. Its rank (median) filter maps reflected
offsets with a formula that returns -1, an index outside the array, for offsets that are exact
multiples of -4n (scipy/ndimage/src/ni_support.c, NI_InitFilterOffsets, NI_EXTEND_REFLECT), so
where size // 2 >= 4n on an axis of length n > 1 it reads memory outside the image; there the
reference is numpy (np.pad(mode='symmetric'), which reflects repeatedly) and scipy is not used.
"""

import os
import subprocess
import sys
import textwrap

import numpy as np
import pytest
import scipy.ndimage as ndi
import tensorflow as tf

from tests.conftest import REPO_ROOT, require_op_library
from vid2depth_indoor.ops import filters

SIZES = (1, 2, 3, 4, 5, 15, 35, 55)


@pytest.fixture(scope='module', autouse=True)
def _library():
  require_op_library('filters')


def scipy_median(x: np.ndarray, size: int) -> np.ndarray:
  return ndi.median_filter(x, size=(1, size, size, 1), mode='reflect')


def scipy_max(x: np.ndarray, size: int) -> np.ndarray:
  return ndi.maximum_filter(x, size=(1, size, size, 1), mode='reflect')


def numpy_windows(x: np.ndarray, size: int) -> np.ndarray:
  """[B, H, W, C, size*size] windows with scipy's placement, numpy's repeated symmetric pad."""
  before, after = size // 2, size - 1 - size // 2
  padded = np.pad(x, ((0, 0), (before, after), (before, after), (0, 0)), mode='symmetric')
  windows = np.lib.stride_tricks.sliding_window_view(padded, (size, size), axis=(1, 2))
  return windows.reshape(windows.shape[:4] + (size * size,))


def numpy_median(x: np.ndarray, size: int) -> np.ndarray:
  """Rank size*size // 2 of each window; np.sort puts NaN last (above +inf)."""
  return np.sort(numpy_windows(x, size), axis=-1)[..., (size * size) // 2]


def scipy_is_defined(shape, size: int) -> bool:
  return all(n == 1 or size // 2 < 4 * n for n in shape[1:3])


def random_images(shape, seed: int) -> np.ndarray:
  return np.random.default_rng(seed).standard_normal(shape).astype(np.float32)


def test_numpy_reference_pads_like_scipy():
  # The reference's padding, pinned against scipy where scipy is defined.
  x = random_images((1, 5, 7, 1), 0)
  for size in (3, 8, 15):
    assert np.array_equal(numpy_median(x, size), scipy_median(x, size))


@pytest.mark.parametrize('size', SIZES)
def test_median_equals_scipy(size):
  x = random_images((2, 32, 64, 2), size)
  np.testing.assert_array_equal(filters.median_filter(x, size).numpy(), scipy_median(x, size))


@pytest.mark.parametrize('size', SIZES)
def test_max_equals_scipy(size):
  x = random_images((2, 32, 64, 2), 100 + size)
  np.testing.assert_array_equal(filters.max_filter(x, size).numpy(), scipy_max(x, size))


@pytest.mark.parametrize('size', (3, 4, 15, 35))
def test_median_several_tiles(size):
  # 100x130 spans several of the kernel's tiles in each direction (tiles of max(2 size, 48)).
  x = random_images((1, 100, 130, 1), 7)
  np.testing.assert_array_equal(filters.median_filter(x, size).numpy(), scipy_median(x, size))


@pytest.mark.parametrize('shape,size', [((1, 7, 9, 3), 15), ((2, 7, 9, 1), 35),
                                        ((1, 16, 24, 1), 55), ((1, 1, 5, 1), 4),
                                        ((1, 4, 1, 2), 3), ((1, 1, 1, 1), 55)])
def test_windows_larger_than_the_image(shape, size):
  x = random_images(shape, size)
  assert scipy_is_defined(shape, size)
  np.testing.assert_array_equal(filters.median_filter(x, size).numpy(), scipy_median(x, size))
  np.testing.assert_array_equal(filters.max_filter(x, size).numpy(), scipy_max(x, size))


@pytest.mark.parametrize('shape,size', [((1, 3, 2, 1), 35), ((1, 7, 5, 2), 55),
                                        ((1, 2, 9, 1), 20)])
def test_windows_far_larger_than_the_image(shape, size):
  # Beyond scipy's reliable range (see the module docstring): numpy's repeated reflection.
  x = random_images(shape, size)
  assert not scipy_is_defined(shape, size)
  np.testing.assert_array_equal(filters.median_filter(x, size).numpy(), numpy_median(x, size))
  np.testing.assert_array_equal(filters.max_filter(x, size).numpy(),
                                numpy_windows(x, size).max(axis=-1))


@pytest.mark.parametrize('size', (2, 3, 4, 15))
def test_ties(size):
  rng = np.random.default_rng(size)
  x = rng.integers(0, 4, (2, 20, 30, 3)).astype(np.float32)
  np.testing.assert_array_equal(filters.median_filter(x, size).numpy(), scipy_median(x, size))
  np.testing.assert_array_equal(filters.max_filter(x, size).numpy(), scipy_max(x, size))
  constant = np.full((1, 9, 11, 1), 2.5, np.float32)
  np.testing.assert_array_equal(filters.median_filter(constant, size).numpy(), constant)


def test_even_window_placement_by_hand():
  # 1 x 4 image, size 2: window of output x = inputs x-1, x (scipy's placement) in both axes;
  # reflect makes row -1 = row 0, so each window holds each of its two columns twice, and the
  # rank-2 (upper middle) element of {a, a, b, b} is max(a, b).
  x = np.array([1, 5, 2, 7], np.float32).reshape(1, 1, 4, 1)
  expected = np.array([1, 5, 5, 7], np.float32).reshape(1, 1, 4, 1)
  np.testing.assert_array_equal(filters.median_filter(x, 2).numpy(), expected)
  np.testing.assert_array_equal(filters.max_filter(x, 2).numpy(), expected)


def test_nan_sorts_above_inf():
  rng = np.random.default_rng(3)
  x = rng.standard_normal((1, 12, 14, 1)).astype(np.float32)
  x[rng.random(x.shape) < 0.3] = np.nan
  x[0, 0, 0, 0] = np.inf
  x[0, 5, 5, 0] = -np.inf
  for size in (3, 4, 5):
    np.testing.assert_array_equal(filters.median_filter(x, size).numpy(),
                                  numpy_median(x, size))
  all_nan = np.full((1, 4, 4, 1), np.nan, np.float32)
  assert np.all(np.isnan(filters.median_filter(all_nan, 3).numpy()))


def test_max_propagates_nan_on_cpu():
  x = random_images((1, 9, 10, 1), 4)
  x[0, 4, 4, 0] = np.nan
  with tf.device('/CPU:0'):
    out = filters.max_filter(x, 3).numpy()
  np.testing.assert_array_equal(out, numpy_windows(x, 3).max(axis=-1))
  assert np.isnan(out[0, 3:6, 3:6, 0]).all() and np.isnan(out).sum() == 9


def test_large_image_size_35():
  x = random_images((1, 192, 320, 1), 35)
  np.testing.assert_array_equal(filters.median_filter(x, 35).numpy(), scipy_median(x, 35))


def test_empty_batch():
  x = np.zeros((0, 8, 8, 1), np.float32)
  assert filters.median_filter(x, 3).shape == (0, 8, 8, 1)


def test_tf_function_dynamic_shapes():
  spec = tf.TensorSpec([None, None, None, None], tf.float32)
  median = tf.function(lambda x: filters.median_filter(x, 5), input_signature=[spec])
  maximum = tf.function(lambda x: filters.max_filter(x, 5), input_signature=[spec])
  for shape in ((1, 10, 12, 1), (3, 6, 4, 2)):
    x = random_images(shape, 11)
    np.testing.assert_array_equal(median(x).numpy(), scipy_median(x, 5))
    np.testing.assert_array_equal(maximum(x).numpy(), scipy_max(x, 5))


def test_median_has_no_gradient():
  x = tf.constant(random_images((1, 6, 6, 1), 1))
  with tf.GradientTape() as tape:
    tape.watch(x)
    y = tf.reduce_sum(filters.median_filter(x, 3))
  assert tape.gradient(y, x) is None


def test_bad_arguments():
  x = np.zeros((1, 4, 4, 1), np.float32)
  with pytest.raises(ValueError, match='size=0'):
    filters.median_filter(x, 0)
  with pytest.raises(TypeError, match='size must be an int'):
    filters.max_filter(x, 3.0)
  with pytest.raises(ValueError, match=r'\[B, H, W, C\]'):
    filters.median_filter(np.zeros((4, 4, 1), np.float32), 3)
  with pytest.raises(TypeError, match='float32'):
    filters.max_filter(np.zeros((1, 4, 4, 1), np.int32), 3)


class _Median(tf.Module):

  @tf.function(input_signature=[tf.TensorSpec([None, None, None, 1], tf.float32)])
  def median(self, x):
    return filters.median_filter(x, 5)


class _Max(tf.Module):

  @tf.function(input_signature=[tf.TensorSpec([None, None, None, 1], tf.float32)])
  def maximum(self, x):
    return filters.max_filter(x, 4)


def test_savedmodel_round_trip(tmp_path):
  """Saves median and max filters; a fresh process loads the max-only model without the
  library, fails clearly on the median model until load_filters_library(), then matches."""
  median_dir, max_dir = str(tmp_path / 'median'), str(tmp_path / 'max')
  median_module, max_module = _Median(), _Max()
  tf.saved_model.save(median_module, median_dir, signatures={'median': median_module.median})
  tf.saved_model.save(max_module, max_dir, signatures={'maximum': max_module.maximum})
  x = random_images((2, 9, 13, 1), 5)
  np.save(tmp_path / 'x.npy', x)
  np.save(tmp_path / 'median.npy', scipy_median(x, 5))
  np.save(tmp_path / 'max.npy', scipy_max(x, 4))
  script = textwrap.dedent(f'''
      import sys
      import numpy as np
      import tensorflow as tf
      x = np.load({str(tmp_path / 'x.npy')!r})
      maximum = tf.saved_model.load({max_dir!r}).signatures['maximum']
      out = list(maximum(x=tf.constant(x)).values())[0].numpy()
      assert np.array_equal(out, np.load({str(tmp_path / 'max.npy')!r})), 'max differs'
      try:
        tf.saved_model.load({median_dir!r})
        sys.exit('the median SavedModel loaded without the filters library')
      except Exception as e:  # the op is unknown to this process
        assert 'MedianFilter2D' in str(e), str(e)
      from vid2depth_indoor.ops import filters
      filters.load_filters_library()
      median = tf.saved_model.load({median_dir!r}).signatures['median']
      out = list(median(x=tf.constant(x)).values())[0].numpy()
      assert np.array_equal(out, np.load({str(tmp_path / 'median.npy')!r})), 'median differs'
      print('ROUND TRIP OK')
  ''')
  env = dict(os.environ, TF_CPP_MIN_LOG_LEVEL='2', PYTHONPATH=str(REPO_ROOT))
  result = subprocess.run([sys.executable, '-c', script], capture_output=True, text=True,
                          env=env, cwd=str(tmp_path), timeout=300)
  assert 'ROUND TRIP OK' in result.stdout, result.stdout + result.stderr


def test_max_filter_graph_has_only_stock_ops():
  graph = _Max().maximum.get_concrete_function().graph
  op_types = {op.type for op in graph.get_operations()}
  assert 'Maximum' in op_types and 'GatherV2' in op_types
  assert filters.MEDIAN_OP_NAME not in op_types


# ----------------------------------------------------------------------------------------------
# box_filter3 (SSIM's 3x3 VALID window mean) and its gradient.

@pytest.mark.parametrize('shape', [(2, 7, 9, 3), (1, 3, 3, 1), (3, 4, 11, 2), (1, 24, 40, 5)])
def test_box_filter3_equals_scipy_uniform_filter(shape):
  x = np.random.default_rng(1).normal(size=shape)
  # scipy centres the 3-window: its interior [1:-1] is the VALID mean.
  expected = ndi.uniform_filter(x, size=(1, 3, 3, 1), mode='constant')[:, 1:-1, 1:-1]
  np.testing.assert_allclose(filters.box_filter3(x).numpy(), expected, rtol=0, atol=1e-14)
  got32 = filters.box_filter3(x.astype(np.float32)).numpy()
  assert got32.dtype == np.float32
  np.testing.assert_allclose(got32, expected, rtol=0, atol=2e-6)


def test_box_filter3_by_hand():
  x = np.arange(16, dtype=np.float64).reshape(1, 4, 4, 1)
  # Window means of a linear ramp are its centre values: 5, 6, 9, 10.
  np.testing.assert_array_equal(filters.box_filter3(x).numpy()[0, :, :, 0], [[5, 6], [9, 10]])


@pytest.mark.parametrize('shape', [(2, 5, 6, 3), (1, 3, 3, 1), (1, 3, 8, 2), (2, 9, 4, 1)])
def test_box_filter3_gradient_is_the_transpose(shape):
  rng = np.random.default_rng(2)
  x = tf.constant(rng.normal(size=shape))
  upstream = rng.normal(size=(shape[0], shape[1] - 2, shape[2] - 2, shape[3]))
  with tf.GradientTape() as tape:
    tape.watch(x)
    y = filters.box_filter3(x)
  grad = tape.gradient(y, x, output_gradients=tf.constant(upstream)).numpy()
  # The transpose by hand: each window spreads a ninth of its upstream value over its 9 pixels.
  expected = np.zeros(shape)
  for i in range(shape[1] - 2):
    for j in range(shape[2] - 2):
      expected[:, i:i + 3, j:j + 3] += upstream[:, i:i + 1, j:j + 1] / 9.0
  np.testing.assert_allclose(grad, expected, rtol=0, atol=1e-14)
  graph = tf.function(lambda t: tf.gradients(filters.box_filter3(t), t)[0]).get_concrete_function(
      tf.TensorSpec(shape, tf.float64)).graph
  assert 'BoxFilter3x3Grad' in {op.type for op in graph.get_operations()}


def test_box_filter3_bad_arguments():
  with pytest.raises(ValueError, match=r'H, W >= 3'):
    filters.box_filter3(np.zeros((1, 2, 5, 1), np.float32))
  with pytest.raises(ValueError, match=r'\[B, H, W, C\]'):
    filters.box_filter3(np.zeros((5, 5, 1), np.float32))
  with pytest.raises(TypeError, match='float32 or float64'):
    filters.box_filter3(np.zeros((1, 5, 5, 1), np.int32))
  # Shapes unknown at trace time reach the kernel's own check.
  fn = tf.function(filters.box_filter3, input_signature=[tf.TensorSpec(None, tf.float32)])
  with pytest.raises(tf.errors.InvalidArgumentError, match='H, W >= 3'):
    fn(tf.zeros((1, 2, 2, 1)))


def test_ssim_uses_the_native_box_filter_on_cpu():
  from vid2depth_indoor.losses import ssim  # pylint: disable=import-outside-toplevel
  spec = tf.TensorSpec((2, 8, 10, 3), tf.float32)
  graph = tf.function(ssim.ssim_error_map).get_concrete_function(spec, spec).graph
  types = [op.type for op in graph.get_operations()]
  assert types.count('BoxFilter3x3') == 4 and 'DepthwiseConv2dNative' not in types
  rng = np.random.default_rng(3)
  x, y = (rng.uniform(size=(2, 8, 10, 3)).astype(np.float32) for _ in range(2))
  # The depthwise convolution (GPUs, no library) gives the same map to rounding.
  box = ssim._box_filter3  # pylint: disable=protected-access
  try:
    ssim._box_filter3 = ssim._depthwise_box_filter3  # pylint: disable=protected-access
    depthwise = ssim.ssim_error_map(x, y).numpy()
  finally:
    ssim._box_filter3 = box  # pylint: disable=protected-access
  np.testing.assert_allclose(ssim.ssim_error_map(x, y).numpy(), depthwise, rtol=0, atol=1e-5)


def test_without_the_library_ssim_and_the_sampler_say_so_once_and_use_stock_ops(tmp_path):
  rng = np.random.default_rng(4)
  x, y = (rng.uniform(size=(2, 8, 10, 3)).astype(np.float32) for _ in range(2))
  np.save(tmp_path / 'x.npy', x)
  np.save(tmp_path / 'y.npy', y)
  from vid2depth_indoor.losses import ssim  # pylint: disable=import-outside-toplevel
  np.save(tmp_path / 'native.npy', ssim.ssim_error_map(x, y).numpy())
  script = textwrap.dedent(f'''
      import numpy as np
      import tensorflow as tf
      from vid2depth_indoor.losses import ssim
      x, y = np.load({str(tmp_path / 'x.npy')!r}), np.load({str(tmp_path / 'y.npy')!r})
      spec = tf.TensorSpec(x.shape, tf.float32)
      graph = tf.function(ssim.ssim_error_map).get_concrete_function(spec, spec).graph
      types = [op.type for op in graph.get_operations()]
      assert 'BoxFilter3x3' not in types and 'DepthwiseConv2dNative' in types, types
      out = ssim.ssim_error_map(x, y).numpy()
      np.testing.assert_allclose(out, np.load({str(tmp_path / 'native.npy')!r}), atol=1e-5)
      # The sampler falls back to its stock ops too, and says so once.
      from vid2depth_indoor.geometry import sampling
      xs = tf.fill([2, 8, 10], 2.5)
      for _ in range(2):
        sampled, _ = sampling.bilinear_sample_xy(tf.constant(x), xs, xs)
      # At (2.5, 2.5) every sample is the mean of pixels (2, 2), (2, 3), (3, 2) and (3, 3).
      mean = 0.25 * (x[:, 2, 2] + x[:, 2, 3] + x[:, 3, 2] + x[:, 3, 3])
      np.testing.assert_allclose(sampled.numpy(), np.broadcast_to(mean[:, None, None],
                                                                  sampled.shape), rtol=1e-6)
      print('FALLBACK OK')
  ''')
  env = dict(os.environ, TF_CPP_MIN_LOG_LEVEL='2', PYTHONPATH=str(REPO_ROOT),
             VID2DEPTH_OPS_DIR=str(tmp_path / 'no_ops_here'))
  result = subprocess.run([sys.executable, '-c', script], capture_output=True, text=True,
                          env=env, cwd=str(tmp_path), timeout=300)
  assert 'FALLBACK OK' in result.stdout, result.stdout + result.stderr
  lines = [line for line in result.stdout.splitlines() if line.startswith('[ssim]')]
  assert len(lines) == 1 and 'depthwise convolution' in lines[0], result.stdout
  lines = [line for line in result.stdout.splitlines() if line.startswith('[sampler]')]
  assert len(lines) == 1 and 'stock TensorFlow ops' in lines[0], result.stdout
