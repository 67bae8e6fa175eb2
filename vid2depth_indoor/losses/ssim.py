"""vid2depth's SSIM error (paper eq. 3-4): 3x3 average pooling, VALID, c1 = 0.01^2, c2 = 0.03^2."""

from typing import Dict, Tuple

import numpy as np
import tensorflow as tf

from vid2depth_indoor.geometry import checks
from vid2depth_indoor.ops import filters

SSIM_C1 = 0.01 ** 2
SSIM_C2 = 0.03 ** 2
MASK_POOLS = ('avg', 'min')


def _depthwise_box_filter3(x: tf.Tensor) -> tf.Tensor:
  """The same window mean as a depthwise convolution (GPUs; no filters library)."""
  if x.shape[-1] is None:
    raise ValueError(f'ssim: the channel count of {x.shape} must be static')
  kernel = tf.constant(np.full((3, 3, x.shape[-1], 1), 1.0 / 9.0), dtype=x.dtype)
  return tf.nn.depthwise_conv2d(x, kernel, strides=[1, 1, 1, 1], padding='VALID')


def _box_filter3(x: tf.Tensor) -> tf.Tensor:
  """3x3 VALID average pool, [B, H, W, C] -> [B, H-2, W-2, C].

  The same window mean as slim.avg_pool2d(x, 3, 1, 'VALID') (to rounding). On CPU the native
  op (ops/filters.py box_filter3; SSIM forward and backward at 160x96, batch 4: 2.5 ms against
  26 ms for Eigen's depthwise convolution without oneDNN, 2.6 against 2.9 with it); bfloat16 and
  GPUs take the depthwise convolution, which was about 3x cheaper than AvgPool and its gradient.
  """
  if x.dtype in (tf.float32, tf.float64) and filters.native_cpu_kernels(
      'ssim', 'the native box filter', "SSIM's 3x3 window means run as a depthwise convolution "
      '(same values, slower without oneDNN)'):
    return filters.box_filter3(x)
  return _depthwise_box_filter3(x)


@tf.autograph.experimental.do_not_convert
@tf.custom_gradient
def _clip_unit(x: tf.Tensor):
  """tf.clip_by_value(x, 0, 1) with the same gradient (1 on [0, 1], else 0), but one multiply.

  TF's own gradient of the clip goes through two broadcasting selects, several times slower on
  full-resolution maps.
  """
  def grad(upstream):
    inside = tf.logical_and(x >= 0.0, x <= 1.0)
    return upstream * tf.cast(inside, upstream.dtype)
  return tf.clip_by_value(x, 0.0, 1.0), grad


@tf.autograph.experimental.do_not_convert
def ssim_error_map(x: tf.Tensor, y: tf.Tensor) -> tf.Tensor:
  """clip((1 - SSIM(x, y)) / 2, 0, 1) per pixel and channel.

  mu, sigma^2, sigma_xy come from 3x3 VALID average pools of x, y, x^2, y^2, xy;
  sigma_x^2 = pool(x^2) - mu_x^2 (biased); SSIM = ((2 mu_x mu_y + c1)(2 sigma_xy + c2)) /
  ((mu_x^2 + mu_y^2 + c1)(sigma_x^2 + sigma_y^2 + c2)). The paper's eq. 3 writes
  sigma_x + sigma_y in the denominator; the code (and SSIM) uses the variances. Since the pool
  is linear, pool(x^2) + pool(y^2) is taken as one pool(x^2 + y^2).

  Args:
    x: float32 [B, H, W, C] (the warped image).
    y: float32 [B, H, W, C] (the target image).

  Returns:
    float32 [B, H-2, W-2, C] in [0, 1]; 0 where the patches agree.
  """
  x = checks.check_float('x', x)
  y = checks.check_float('y', y)
  checks.check_same_dtype('ssim_error_map', [('x', x), ('y', y)])
  checks.check_shapes('ssim_error_map', [('x', x, ('B', 'H', 'W', 'C')),
                                         ('y', y, ('B', 'H', 'W', 'C'))])
  mu_x = _box_filter3(x)  # [B, H-2, W-2, C]
  mu_y = _box_filter3(y)
  pool_xx_yy = _box_filter3(x * x + y * y)
  pool_xy = _box_filter3(x * y)
  mu_xy = mu_x * mu_y
  mu_xx_yy = mu_x * mu_x + mu_y * mu_y
  numerator = (2.0 * mu_xy + SSIM_C1) * (2.0 * (pool_xy - mu_xy) + SSIM_C2)
  denominator = (mu_xx_yy + SSIM_C1) * ((pool_xx_yy - mu_xx_yy) + SSIM_C2)
  return _clip_unit((1.0 - numerator / denominator) / 2.0)


@tf.autograph.experimental.do_not_convert
def pool_mask(mask: tf.Tensor, mask_pool: str = 'avg') -> tf.Tensor:
  """The warp mask brought to the SSIM map's VALID 3x3 footprint.

  Args:
    mask: float32 [B, H, W, 1].
    mask_pool: 'avg' (vid2depth: average pool, so a partly valid window counts partly) or 'min'
      (the original's TODO: a window counts only if all 9 pixels are valid; a deviation).

  Returns:
    float32 [B, H-2, W-2, 1].
  """
  if mask_pool not in MASK_POOLS:
    raise ValueError(f'mask_pool={mask_pool!r} is not one of {MASK_POOLS}')
  if mask_pool == 'avg':
    return _box_filter3(mask)
  return -tf.nn.max_pool2d(-mask, ksize=3, strides=1, padding='VALID')


@tf.autograph.experimental.do_not_convert
def ssim_loss(warped: tf.Tensor, target: tf.Tensor, mask: tf.Tensor,
              mask_pool: str = 'avg') -> Tuple[Dict[str, tf.Tensor], Dict[str, tf.Tensor]]:
  """mean(ssim_error_map(warped, target) * pooled mask) over all elements (vid2depth).

  SSIM sees the whole warped image, so the sampler's garbage at invalid pixels leaks into the
  windows at the mask border (as in the original).

  Args:
    warped: float32 [B, H, W, C].
    target: float32 [B, H, W, C].
    mask: float32 [B, H, W, 1], the warp mask.
    mask_pool: 'avg' or 'min' (see pool_mask).

  Returns:
    terms: {'ssim': float32 scalar}, unweighted.
    maps: {'error': float32 [B, H-2, W-2, C], 'mask': float32 [B, H-2, W-2, 1]}.
  """
  warped = checks.check_float('warped', warped)
  mask = checks.check_float('mask', mask)
  checks.check_same_dtype('ssim_loss', [('warped', warped), ('mask', mask)])
  checks.check_shapes('ssim_loss', [('warped', warped, ('B', 'H', 'W', 'C')),
                                    ('mask', mask, ('B', 'H', 'W', 1))])
  error = ssim_error_map(warped, target)
  pooled = pool_mask(mask, mask_pool)
  return {'ssim': tf.reduce_mean(error * pooled)}, {'error': error, 'mask': pooled}
