"""Exact median and max filters of disparity/depth maps (the paper's "Filtering" section).

Both equal scipy.ndimage's filters per channel with `mode='reflect'`, i.e. the boundary
`d c b a | a b c d | d c b a` (TensorFlow's SYMMETRIC padding, not its REFLECT), repeated with
period 2n when the window is larger than the image, and scipy's window placement: output pixel
i covers input offsets -(size // 2) .. size - 1 - size // 2 (so an even window reaches one pixel
further up/left than down/right). Both are graph ops that work in tf.function and SavedModels.

- `max_filter` is built from stock TensorFlow ops only (a reflect gather and log2(size)
  elementwise maxima per axis), so a SavedModel that only max-filters needs nothing of this
  project to load.
- `median_filter` is the native op `MedianFilter2D` of the `filters` library
  (`vid2depth_indoor/ops/_filters_ops.so`, built by setup.py; see filters_median_op.cc): exact,
  the window's element of rank size*size // 2 (scipy's choice, the upper middle for an even
  count). A SavedModel containing it loads only after the library is loaded in that process:

      from vid2depth_indoor.ops import filters
      filters.load_filters_library()      # registers MedianFilter2D with TensorFlow
      model = tf.saved_model.load(export_dir)

  Stock TensorFlow Serving cannot load such a SavedModel (it lacks the op).

NaN: the median orders NaN above +inf (numpy.sort's order): an output is NaN iff at least
size*size - size*size // 2 elements of its window are NaN. The max filter gives NaN for any
window holding a NaN on CPU (tf.maximum propagates NaN there; other devices may differ).
The median registers no gradient (it is for inference); the max filter's is TensorFlow's.
"""

from __future__ import annotations

import operator
import threading
from typing import Optional

import tensorflow as tf

from vid2depth_indoor.ops._loader import OpLibraryError, load_op_library

__all__ = ['OpLibraryError', 'load_filters_library', 'median_filter', 'max_filter',
           'reflect_indices', 'box_filter3', 'bilinear_sample', 'native_cpu_kernels']

MEDIAN_OP_NAME = 'MedianFilter2D'
tf.no_gradient(MEDIAN_OP_NAME)

_LIBRARY = None
_LIBRARY_LOCK = threading.Lock()


@tf.autograph.experimental.do_not_convert
def load_filters_library():
  """Loads the `filters` op library once (registering MedianFilter2D) and returns it.

  Call it before tf.saved_model.load of a SavedModel that contains a median filter.

  Raises:
    OpLibraryError: the library is missing, was built for another TensorFlow or fails to load
      (the message says how to rebuild it). There is no fallback.
  """
  global _LIBRARY
  with _LIBRARY_LOCK:
    if _LIBRARY is None:
      _LIBRARY = load_op_library('filters')
    return _LIBRARY


_native_unavailable: Optional[str] = None  # None: not decided yet; '': usable; else why not.
_NO_GPU_KERNELS = 'the process has a GPU'
_fallbacks_said = set()


def native_cpu_kernels(user: str, kernel: str, instead: str) -> bool:
  """Whether `user` should run this library's CPU kernels (box filter, bilinear sampler).

  Yes on processes without a GPU where the library loads (decided once per process). On a GPU
  the stock ops run on the device instead, silently (these kernels are CPU-only). Where the
  library is missing or stale the stock ops give the same values to rounding, only slower; one
  line per `user` says so: '[<user>] <kernel> is not available (<why>); <instead>'.
  """
  global _native_unavailable
  if _native_unavailable is None:
    if tf.config.list_logical_devices('GPU'):
      _native_unavailable = _NO_GPU_KERNELS
    else:
      try:
        load_filters_library()
        _native_unavailable = ''
      except OpLibraryError as e:
        _native_unavailable = str(e).splitlines()[0] if str(e) else type(e).__name__
  if not _native_unavailable:
    return True
  if _native_unavailable != _NO_GPU_KERNELS and user not in _fallbacks_said:
    _fallbacks_said.add(user)
    print(f'[{user}] {kernel} is not available ({_native_unavailable}); {instead}', flush=True)
  return False


def _check_size(size: int, name: str) -> int:
  if isinstance(size, bool):
    raise TypeError(f'{name}: size must be an int, got {size!r}')
  try:
    size = operator.index(size)  # ints and numpy integers; floats are refused, not truncated
  except TypeError:
    raise TypeError(f'{name}: size must be an int, got {size!r}') from None
  if size < 1:
    raise ValueError(f'{name}: size={size} must be >= 1')
  return size


def _check_input(x, name: str) -> tf.Tensor:
  x = tf.convert_to_tensor(x)
  if x.dtype != tf.float32:
    raise TypeError(f'{name}: x must be float32 [B, H, W, C], got {x.dtype.name}')
  if x.shape.rank is not None and x.shape.rank != 4:
    raise ValueError(f'{name}: x must be float32 [B, H, W, C], got shape {x.shape}')
  return x


def reflect_indices(n, before: int, after: int) -> tf.Tensor:
  """Source indices of scipy's 'reflect' extension of an axis of length n (period 2n).

  Args:
    n: int32 scalar (Python int or tensor), the axis length, >= 1.
    before: elements added before index 0.
    after: elements added after index n - 1.

  Returns:
    int32 [before + n + after]: index i of the padded axis reads element result[i].
  """
  n = tf.cast(n, tf.int32)
  offsets = tf.range(-before, n + after, dtype=tf.int32)
  period = 2 * n
  m = tf.math.floormod(offsets, period)
  return tf.where(m < n, m, period - 1 - m)


def _window_max(x: tf.Tensor, size: int, axis: int) -> tf.Tensor:
  """out[i] = max(x[i : i + size]) along axis 1 or 2 (length n - size + 1).

  Doubling: after k steps out[i] covers [i, i + 2^k); a last step with an overlapping shift
  completes [i, i + size). log2(size) elementwise maxima: on CPU 2-4x faster than MaxPool,
  whose cost grows with the window.
  """
  def head(t, drop):  # all but the last `drop` elements
    return t[:, :-drop] if axis == 1 else t[:, :, :-drop]

  def tail(t, drop):  # all but the first `drop` elements
    return t[:, drop:] if axis == 1 else t[:, :, drop:]

  span = 1
  while 2 * span <= size:
    x = tf.maximum(head(x, span), tail(x, span))
    span *= 2
  if span < size:
    x = tf.maximum(head(x, size - span), tail(x, size - span))
  return x


def max_filter(x, size: int, name: Optional[str] = None) -> tf.Tensor:
  """scipy.ndimage.maximum_filter(mode='reflect') of each channel, with stock TF ops.

  Args:
    x: float32 [B, H, W, C].
    size: window side (>= 1); even sizes are placed as scipy places them.
    name: optional name scope.

  Returns:
    float32 [B, H, W, C].
  """
  size = _check_size(size, 'max_filter')
  with tf.name_scope(name or 'max_filter'):
    x = _check_input(x, 'max_filter')
    if size == 1:
      return tf.identity(x)
    before, after = size // 2, size - 1 - size // 2
    shape = tf.shape(x)
    # A gather rather than tf.pad(SYMMETRIC): SYMMETRIC refuses pads larger than the axis,
    # while scipy keeps reflecting. The max is separable: columns, then rows.
    padded = tf.gather(x, reflect_indices(shape[2], before, after), axis=2)
    x = _window_max(padded, size, axis=2)
    padded = tf.gather(x, reflect_indices(shape[1], before, after), axis=1)
    return _window_max(padded, size, axis=1)


def median_filter(x, size: int, name: Optional[str] = None) -> tf.Tensor:
  """scipy.ndimage.median_filter(mode='reflect') of each channel: the native MedianFilter2D.

  Exact (the output is the window's element of rank size*size // 2, equal to scipy's) and
  fast: per tile of the output, a radix-sort rank transform of the padded region, then a
  presence map over ranks slid with O(size) updates per pixel; tiles, images and channels run
  in parallel on TensorFlow's CPU thread pool. At 192x320, size 35, it is over 100x faster than
  scipy.ndimage.median_filter (scripts/bench_filters.py prints both). NaN sorts above +inf. No
  gradient. On a GPU machine the op runs on the CPU (it has no GPU kernel).

  Args:
    x: float32 [B, H, W, C].
    size: window side (>= 1); even sizes are placed as scipy places them.
    name: optional name scope.

  Returns:
    float32 [B, H, W, C].

  Raises:
    OpLibraryError: the filters library is not built or is stale (see load_filters_library).
  """
  size = _check_size(size, 'median_filter')
  library = load_filters_library()
  with tf.name_scope(name or 'median_filter'):
    x = _check_input(x, 'median_filter')
    return library.median_filter2d(x, size=size)


BOX_OP_NAME = 'BoxFilter3x3'


@tf.RegisterGradient(BOX_OP_NAME)
def _box_filter3_grad(op: tf.Operation, grad: tf.Tensor) -> tf.Tensor:
  """dx: each input pixel gets a ninth of the gradient of every window it lies in."""
  del op  # The box filter is linear: its gradient does not depend on x.
  return load_filters_library().box_filter3x3_grad(grad)


def box_filter3(x, name: Optional[str] = None) -> tf.Tensor:
  """The 3x3 VALID box filter (slim.avg_pool2d(x, 3, 1, 'VALID')): the native BoxFilter3x3.

  SSIM's window means (losses/ssim.py). A CPU op with its gradient op; without oneDNN it is
  about 10x faster than the depthwise convolution TensorFlow would run for it (Eigen's), and
  with oneDNN about as fast (README "SSIM's window means"). Sums in a fixed order: the result
  equals avg_pool2d to rounding (float64: 3e-16).

  Args:
    x: float32 or float64 [B, H, W, C], H and W >= 3.
    name: optional name scope.

  Returns:
    [B, H - 2, W - 2, C], x's dtype.

  Raises:
    OpLibraryError: the filters library is not built or is stale (see load_filters_library).
  """
  library = load_filters_library()
  with tf.name_scope(name or 'box_filter3'):
    x = tf.convert_to_tensor(x)
    if x.dtype not in (tf.float32, tf.float64):
      raise TypeError(f'box_filter3: x must be float32 or float64, got {x.dtype.name}')
    if x.shape.rank is not None and (x.shape.rank != 4 or any(
        d is not None and d < 3 for d in x.shape[1:3])):
      raise ValueError(f'box_filter3: x must be [B, H, W, C] with H, W >= 3, got {x.shape}')
    return library.box_filter3x3(x)


SAMPLE_OP_NAME = 'BilinearSample'
SAMPLE_DTYPES = (tf.float32, tf.float64)


@tf.RegisterGradient(SAMPLE_OP_NAME)
def _bilinear_sample_grad(op: tf.Operation, grad_sampled: tf.Tensor, grad_mask: tf.Tensor):
  """(d image, d x, d y); the mask has no gradient (as the stock version's stop_gradient)."""
  del grad_mask
  image, x, y = op.inputs
  return load_filters_library().bilinear_sample_grad(
      grad_sampled, image, x, y, mask_edge_rule=op.get_attr('mask_edge_rule'))


def bilinear_sample(image, x, y, mask_edge_rule: str = 'original',
                    name: Optional[str] = None):
  """vid2depth's bilinear sampler with its mask as the native BilinearSample (one op each way).

  The same values and gradients as geometry.sampling's stock-op version (that file states the
  rule; filters_sample_op.cc restates it), to float rounding: the sums run in another order.
  CPU only; float32 or float64.

  Args:
    image: [B, H, W, C].
    x: [B, h, w] column coordinates, image's dtype.
    y: [B, h, w] row coordinates.
    mask_edge_rule: 'original' or 'inclusive' (geometry.sampling.MASK_EDGE_RULES).
    name: optional name scope.

  Returns:
    (sampled [B, h, w, C], mask [B, h, w, 1]).

  Raises:
    OpLibraryError: the filters library is not built or is stale (see load_filters_library).
  """
  library = load_filters_library()
  with tf.name_scope(name or 'bilinear_sample'):
    sampled, mask = library.bilinear_sample(image, x, y, mask_edge_rule=mask_edge_rule)
    return sampled, tf.stop_gradient(mask)
