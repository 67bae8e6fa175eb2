"""vid2depth's bilinear sampler and its validity mask (spec section 4).

Coordinates are absolute pixels (pixel (0, 0) is the centre of the top-left pixel). vid2depth
normalises them to [-1, 1] and immediately maps them back; that round trip only adds rounding,
so it is left out here.

On CPU-only processes the sampler is the native BilinearSample op of the `filters` library
(ops/filters.py bilinear_sample: one op forward and one backward, where the stock-op version
below takes about 100 graph ops per warp); on a GPU or without the library the stock-op
version runs. The two agree to float rounding (tests/geometry/test_sampling.py).
"""

from typing import Optional, Tuple

import tensorflow as tf

from vid2depth_indoor.geometry import checks
from vid2depth_indoor.ops import filters

MASK_EDGE_RULES = ('original', 'inclusive')
"""'original': valid iff all four bilinear neighbours lie inside, so x = W-1 or y = H-1 exactly
is invalid (vid2depth). 'inclusive': a coordinate exactly on the last column/row is valid too."""

STOCK_OPS = False
"""Set True (tests, comparisons) to run the stock-op sampler even where the native op would."""


def native_sampler(dtype: tf.dtypes.DType) -> bool:
  """Whether bilinear_sample_xy runs the native op for this dtype in this process (it then
  needs no corner table)."""
  return (not STOCK_OPS and dtype in filters.SAMPLE_DTYPES and filters.native_cpu_kernels(
      'sampler', 'the native bilinear sampler',
      'the warps run as stock TensorFlow ops (same values, a larger graph, a slower step)'))


@tf.autograph.experimental.do_not_convert
def corner_table(image: tf.Tensor) -> tf.Tensor:
  """Every pixel's four bilinear corners side by side, for one gather per sample.

  Row (y, x) holds I(x, y), I(x, y+1), I(x+1, y), I(x+1, y+1) (C channels each), with the last
  row/column replicated where y+1 or x+1 would leave the image: exactly the values vid2depth's
  clamped x1 = min(x0 + 1, W-1), y1 = min(y0 + 1, H-1) read. Building it once per source frame
  lets several warps of that frame share it.

  Args:
    image: float32 [B, H, W, C].

  Returns:
    float32 [B, H, W, 4C].
  """
  image = checks.check_float('image', image)
  checks.check_shapes('corner_table', [('image', image, ('B', 'H', 'W', 'C'))])
  next_x = tf.concat([image[:, :, 1:], image[:, :, -1:]], axis=2)  # I(x+1, y)
  next_y = tf.concat([image[:, 1:], image[:, -1:]], axis=1)  # I(x, y+1)
  next_xy = tf.concat([next_x[:, 1:], next_x[:, -1:]], axis=1)  # I(x+1, y+1)
  return tf.concat([image, next_y, next_x, next_xy], axis=-1)  # [B, H, W, 4C]


@tf.autograph.experimental.do_not_convert
def bilinear_sample(image: tf.Tensor, coords: tf.Tensor,
                    mask_edge_rule: str = 'original') -> Tuple[tf.Tensor, tf.Tensor]:
  """Samples `image` bilinearly at absolute pixel coordinates, with vid2depth's mask.

  See bilinear_sample_xy for the rule; this form takes the coordinates stacked.

  Args:
    image: float32 [B, H, W, C], the image to sample from (C static).
    coords: float32 [B, h, w, 2], (x, y) pixel coordinates into `image` for every output pixel.
    mask_edge_rule: one of MASK_EDGE_RULES.

  Returns:
    sampled: float32 [B, h, w, C].
    mask: float32 [B, h, w, 1], 1.0 where the sample is valid, else 0.0.
  """
  coords = checks.check_float('coords', coords)
  checks.check_shapes('bilinear_sample', [('coords', coords, ('B', 'h', 'w', 2))])
  x, y = tf.unstack(coords, num=2, axis=-1)  # [B, h, w] each
  return bilinear_sample_xy(image, x, y, mask_edge_rule)


@tf.autograph.experimental.do_not_convert
def bilinear_sample_xy(image: tf.Tensor, x: tf.Tensor, y: tf.Tensor,
                       mask_edge_rule: str = 'original',
                       corners: Optional[tf.Tensor] = None) -> Tuple[tf.Tensor, tf.Tensor]:
  """Samples `image` bilinearly at pixel coordinates (x, y), with vid2depth's mask.

  x0 = floor(x), x1 = x0 + 1 (same for y). The mask is computed before clamping: under
  'original' it is 1 iff x0 >= 0, x1 <= W-1, y0 >= 0 and y1 <= H-1; under 'inclusive' iff
  0 <= x <= W-1 and 0 <= y <= H-1. Then the indices are clamped into the image and the weights
  use the CLAMPED x1, y1 with the unclamped x, y: w(x0,y0) = (x1-x)(y1-y),
  w(x0,y1) = (x1-x)(1-(y1-y)), w(x1,y0) = (1-(x1-x))(y1-y), w(x1,y1) = (1-(x1-x))(1-(y1-y)).
  Inside the valid region that is ordinary bilinear interpolation; outside it gives finite
  garbage that only the mask hides (as vid2depth; the SSIM term sees it at the mask border).
  The mask carries no gradient; the sample is differentiable in the image and in the
  coordinates (piecewise, through the weights).

  The four corners come from one gather into corner_table(image). Where x0 < 0, vid2depth's
  clamped x0 and x1 are both column 0, which the table's (0, 1) pair is not; there the weight of
  column x0 is set to x1 - x + (1 - (x1 - x)) = 1, which is the same sum (and, as there, no
  gradient in x). Likewise for y0 < 0.

  Args:
    image: float32 [B, H, W, C], the image to sample from (C static).
    x: float32 [B, h, w], column coordinates into `image`.
    y: float32 [B, h, w], row coordinates.
    mask_edge_rule: one of MASK_EDGE_RULES.
    corners: optional corner_table(image), when the caller samples one image several times
      (the native sampler reads the image itself and ignores it).

  Returns:
    sampled: float32 [B, h, w, C].
    mask: float32 [B, h, w, 1], 1.0 where the sample is valid, else 0.0.

  Raises:
    ValueError: on an unknown mask_edge_rule, mismatched shapes or an unknown channel count.
    GeometryInputError: on a non-float input or mixed precisions.
  """
  if mask_edge_rule not in MASK_EDGE_RULES:
    raise ValueError(f'mask_edge_rule={mask_edge_rule!r} is not one of {MASK_EDGE_RULES}')
  image = checks.check_float('image', image)
  x = checks.check_float('x', x)
  y = checks.check_float('y', y)
  checks.check_same_dtype('bilinear_sample', [('image', image), ('x', x), ('y', y)])
  checks.check_shapes('bilinear_sample', [('image', image, ('B', 'H', 'W', 'C')),
                                          ('x', x, ('B', 'h', 'w')), ('y', y, ('B', 'h', 'w'))])
  channels = image.shape[-1]
  if channels is None:
    raise ValueError(f'bilinear_sample: the channel count of image {image.shape} must be static')
  if corners is not None:
    corners = checks.check_float('corners', corners)
    checks.check_shapes('bilinear_sample', [('image', image, ('B', 'H', 'W', 'C')),
                                            ('corners', corners, ('B', 'H', 'W', 4 * channels))])
  if native_sampler(image.dtype):
    return filters.bilinear_sample(image, x, y, mask_edge_rule)
  if corners is None:
    corners = corner_table(image)
  dtype = image.dtype
  image_shape = tf.shape(image)
  batch_size, height, width = image_shape[0], image_shape[1], image_shape[2]
  max_x = width - 1
  max_y = height - 1

  x0 = tf.cast(tf.floor(x), tf.int32)  # [B, h, w]
  y0 = tf.cast(tf.floor(y), tf.int32)
  x1 = x0 + 1
  y1 = y0 + 1
  if mask_edge_rule == 'original':
    valid = tf.logical_and(tf.logical_and(x0 >= 0, x1 <= max_x),
                           tf.logical_and(y0 >= 0, y1 <= max_y))
  else:
    max_x_f = tf.cast(max_x, dtype)
    max_y_f = tf.cast(max_y, dtype)
    valid = tf.logical_and(tf.logical_and(x >= 0, x <= max_x_f),
                           tf.logical_and(y >= 0, y <= max_y_f))
  mask = tf.stop_gradient(tf.cast(valid, dtype))[..., tf.newaxis]  # [B, h, w, 1]

  x0_clamped = tf.clip_by_value(x0, 0, max_x)
  y0_clamped = tf.clip_by_value(y0, 0, max_y)
  one = tf.ones_like(x)
  dx = tf.where(x0 < 0, one, tf.cast(tf.clip_by_value(x1, 0, max_x), dtype) - x)  # [B, h, w]
  dy = tf.where(y0 < 0, one, tf.cast(tf.clip_by_value(y1, 0, max_y), dtype) - y)
  one_minus_dx = 1.0 - dx
  one_minus_dy = 1.0 - dy
  weights = (dx * dy, dx * one_minus_dy, one_minus_dx * dy, one_minus_dx * one_minus_dy)

  # One gather of each sample's (x0, y0) row of the corner table: b*H*W + y0*W + x0.
  base = tf.reshape(tf.range(batch_size) * (height * width), [-1, 1, 1])  # [B, 1, 1]
  indices = tf.reshape(base + y0_clamped * width + x0_clamped, [-1])  # [M], M = B*h*w
  rows = tf.gather(tf.reshape(corners, [-1, 4 * channels]), indices)  # [M, 4C]
  # The arithmetic runs on [M] planes, so the gradient of each weight is a plain sum over
  # channels (a broadcast [..., 1] weight would need a slow innermost-axis reduction). Planes
  # are split off and joined along axis 0 after a transpose: splitting or stacking along the
  # innermost axis (and their gradients) are several times slower strided copies.
  planes = tf.unstack(tf.transpose(rows), num=4 * channels)  # 4C x [M], corner-major
  flat_weights = [tf.reshape(w, [-1]) for w in weights]  # 4 x [M]
  sampled = tf.transpose(tf.stack([
      tf.add_n([flat_weights[k] * planes[k * channels + c] for k in range(4)])
      for c in range(channels)]))  # [M, C]
  out_shape = tf.concat([tf.shape(x), [channels]], axis=0)
  return tf.reshape(sampled, out_shape), mask  # [B, h, w, C]
