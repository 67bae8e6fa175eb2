"""Pixel grid, back-projection, projection and vid2depth's inverse warp (spec section 4).

The warp of the paper's equation (1): a target pixel p_t with depth D_t(p_t) lands in the
source image at p_s ~ K . T_{s<-t} . D_t(p_t) K^-1 p_t; the source image is sampled there
bilinearly. Conventions: see vid2depth_indoor.geometry.
"""

from typing import Optional, Tuple, Union

import numpy as np
import tensorflow as tf

from vid2depth_indoor.geometry import checks
from vid2depth_indoor.geometry import sampling
from vid2depth_indoor.geometry import transforms

PROJECTION_EPSILON = 1e-10
"""Added to the projected z before dividing (vid2depth's value; there is no z > 0 test)."""


@tf.autograph.experimental.do_not_convert
def pixel_grid(height: Union[int, tf.Tensor], width: Union[int, tf.Tensor],
               dtype: tf.dtypes.DType = tf.float32) -> tf.Tensor:
  """Homogeneous pixel coordinates (x, y, 1) of every pixel, exactly integer.

  Args:
    height: H (a Python int or a scalar int32 tensor).
    width: W.
    dtype: float32 (or float64).

  Returns:
    [H, W, 3]: grid[y, x] = (x, y, 1); reshaped to [H*W, 3] it is row-major (index y*W + x),
    the order of vid2depth's flattened grid.
  """
  if isinstance(height, int) and isinstance(width, int):
    # Static size (training graphs): one constant instead of a chain of ops per call.
    ys, xs = np.mgrid[0:height, 0:width]
    grid = np.stack([xs, ys, np.ones_like(xs)], axis=-1)
    return tf.constant(grid, dtype=dtype)  # [H, W, 3]
  xs = tf.cast(tf.range(width), dtype)  # [W]
  ys = tf.cast(tf.range(height), dtype)  # [H]
  x_grid, y_grid = tf.meshgrid(xs, ys)  # [H, W] each ('xy' indexing)
  return tf.stack([x_grid, y_grid, tf.ones_like(x_grid)], axis=-1)  # [H, W, 3]


def _pixel_rows(height: Union[int, tf.Tensor], width: Union[int, tf.Tensor],
                dtype: tf.dtypes.DType) -> tf.Tensor:
  """pixel_grid in planar layout: [3, H*W], rows x, y, 1 (row-major pixel order)."""
  if isinstance(height, int) and isinstance(width, int):
    ys, xs = np.mgrid[0:height, 0:width]
    rows = np.stack([xs.ravel(), ys.ravel(), np.ones(height * width)], axis=0)
    return tf.constant(rows, dtype=dtype)
  return tf.transpose(tf.reshape(pixel_grid(height, width, dtype), [-1, 3]))


@tf.autograph.experimental.do_not_convert
def backproject(depth: tf.Tensor, intrinsics_inv: tf.Tensor) -> tf.Tensor:
  """Camera-frame point of every pixel: X = depth * K^-1 (x, y, 1)^T (vid2depth's pixel2cam).

  Args:
    depth: float32 [B, H, W, 1], metres (the z coordinate), > 0.
    intrinsics_inv: float32 [B, 3, 3], inverse intrinsics of this H x W image.

  Returns:
    float32 [B, H, W, 3], an organised cloud: x right, y down, z = depth forward.
  """
  depth = checks.check_float('depth', depth)
  intrinsics_inv = checks.check_float('intrinsics_inv', intrinsics_inv)
  checks.check_same_dtype('backproject', [('depth', depth), ('intrinsics_inv', intrinsics_inv)])
  checks.check_shapes('backproject', [('depth', depth, ('B', 'H', 'W', 1)),
                                      ('intrinsics_inv', intrinsics_inv, ('B', 3, 3))])
  shape = tf.shape(depth)
  height = depth.shape[1] if depth.shape[1] is not None else shape[1]
  width = depth.shape[2] if depth.shape[2] is not None else shape[2]
  grid = tf.reshape(pixel_grid(height, width, depth.dtype), [1, -1, 3])  # [1, H*W, 3]
  # Row vectors times K^-1 transposed; the batch dimension of 1 broadcasts against B.
  rays = tf.linalg.matmul(grid, intrinsics_inv, transpose_b=True)  # [B, H*W, 3]
  rays = tf.reshape(rays, tf.concat([shape[:3], [3]], axis=0))  # [B, H, W, 3]
  return rays * depth


@tf.autograph.experimental.do_not_convert
def get_cloud(depth: tf.Tensor, intrinsics_inv: tf.Tensor) -> tf.Tensor:
  """vid2depth's name for `backproject` (the ICP loss's clouds); identical results.

  Args:
    depth: float32 [B, H, W, 1], metres, > 0.
    intrinsics_inv: float32 [B, 3, 3].

  Returns:
    float32 [B, H, W, 3].
  """
  return backproject(depth, intrinsics_inv)


@tf.autograph.experimental.do_not_convert
def project(points: tf.Tensor, intrinsics: tf.Tensor) -> tf.Tensor:
  """Pixel coordinates of camera-frame points: (u/(w+1e-10), v/(w+1e-10)), (u,v,w) = K X.

  As vid2depth's cam2pixel: no test for points behind the camera.

  Args:
    points: float32 [B, ..., 3] (e.g. [B, H, W, 3] or [B, N, 3]), camera frame.
    intrinsics: float32 [B, 3, 3].

  Returns:
    float32 [B, ..., 2], (x, y) in pixels.
  """
  points = checks.check_float('points', points)
  intrinsics = checks.check_float('intrinsics', intrinsics)
  checks.check_same_dtype('project', [('points', points), ('intrinsics', intrinsics)])
  rank = points.shape.rank
  if rank is None or rank < 2:
    raise ValueError(f'project: points must be [B, ..., 3] with a known rank, got {points.shape}')
  checks.check_shapes('project', [('points', points, ('B',) + ('.',) * (rank - 2) + (3,)),
                                  ('intrinsics', intrinsics, ('B', 3, 3))])
  shape = tf.shape(points)
  flat = tf.reshape(points, [shape[0], -1, 3])  # [B, N, 3]
  uvw = tf.linalg.matmul(flat, intrinsics, transpose_b=True)  # [B, N, 3]
  coords = _perspective_divide(uvw)  # [B, N, 2]
  return tf.reshape(coords, tf.concat([shape[:-1], [2]], axis=0))  # [B, ..., 2]


def _perspective_divide(uvw: tf.Tensor) -> tf.Tensor:
  """[..., 3] homogeneous -> [..., 2] with vid2depth's 1e-10 (no z > 0 test)."""
  w = uvw[..., 2:] + tf.constant(PROJECTION_EPSILON, dtype=uvw.dtype)
  return uvw[..., :2] / w


def _as_transform(egomotion: tf.Tensor, function: str) -> tf.Tensor:
  """[B, 6] vector or [B, 4, 4] matrix -> [B, 4, 4] matrix."""
  rank = egomotion.shape.rank
  if rank == 2:
    checks.check_shapes(function, [('egomotion', egomotion, ('B', 6))])
    return transforms.egomotion_vec_to_mat(egomotion)
  if rank == 3:
    checks.check_shapes(function, [('egomotion', egomotion, ('B', 4, 4))])
    return egomotion
  raise ValueError(f'{function}: egomotion must be a [B, 6] vector or a [B, 4, 4] matrix, got '
                   f'shape {egomotion.shape}')


@tf.autograph.experimental.do_not_convert
def inverse_warp(image_source: tf.Tensor, depth_target: tf.Tensor, egomotion: tf.Tensor,
                 intrinsics: tf.Tensor, intrinsics_inv: tf.Tensor,
                 mask_edge_rule: str = 'original',
                 corners_source: Optional[tf.Tensor] = None,
                 padding: str = 'zeros') -> Tuple[tf.Tensor, tf.Tensor]:
  """vid2depth's inverse warp: the source image resampled into the target camera.

  For every target pixel p = (x, y, 1): X = depth(p) K^-1 p (backproject), (u, v, w) =
  K (R X + t), source coordinates (u/(w+1e-10), v/(w+1e-10)) (no test for w <= 0), then the
  bilinear sample with vid2depth's mask. Computed as (K R K^-1 p) depth(p) + K t, one 3x3 per
  batch item, in planar [B, 3, H*W] layout (the same maps, rounded in a different order, and
  far cheaper to differentiate than interleaved [..., 3] points).

  Args:
    image_source: float32 [B, H, W, C], the frame to sample pixels from.
    depth_target: float32 [B, H, W, 1], metres, > 0, depth of the target frame.
    egomotion: float32 [B, 6] ([tx, ty, tz, rx, ry, rz], target -> source: maps target-camera
      points into the source camera) or the matrix T_{source <- target}, [B, 4, 4].
    intrinsics: float32 [B, 3, 3] of this H x W image.
    intrinsics_inv: float32 [B, 3, 3], its inverse.
    mask_edge_rule: 'original' (vid2depth) or 'inclusive' (see sampling.MASK_EDGE_RULES).
    corners_source: optional sampling.corner_table(image_source) [B, H, W, 4C], when one source
      frame is warped several times (the loss warps each frame for 2 pairs and 4 scales).
    padding: 'zeros' (vid2depth: samples outside the source image are masked) or 'border' (the
      coordinates are clamped into the image first, as grid_sample's padding_mode='border':
      the mask is 1 wherever the coordinates are finite, and no gradient pushes a sample
      further out).

  Returns:
    warped: float32 [B, H, W, C].
    mask: float32 [B, H, W, 1], 1.0 where all bilinear neighbours are inside (no gradient).
  """
  image_source = checks.check_float('image_source', image_source)
  depth_target = checks.check_float('depth_target', depth_target)
  egomotion = checks.check_float('egomotion', egomotion)
  intrinsics = checks.check_float('intrinsics', intrinsics)
  intrinsics_inv = checks.check_float('intrinsics_inv', intrinsics_inv)
  checks.check_same_dtype('inverse_warp', [
      ('image_source', image_source), ('depth_target', depth_target), ('egomotion', egomotion),
      ('intrinsics', intrinsics), ('intrinsics_inv', intrinsics_inv)])
  checks.check_shapes('inverse_warp', [('image_source', image_source, ('B', 'H', 'W', 'C')),
                                       ('depth_target', depth_target, ('B', 'H', 'W', 1)),
                                       ('intrinsics', intrinsics, ('B', 3, 3)),
                                       ('intrinsics_inv', intrinsics_inv, ('B', 3, 3))])
  dtype = depth_target.dtype
  transform = _as_transform(egomotion, 'inverse_warp')  # [B, 4, 4]
  proj = tf.linalg.matmul(intrinsics, transform[:, :3, :])  # [B, 3, 4] = K [R | t]
  pixel_to_source = tf.linalg.matmul(proj[:, :, :3], intrinsics_inv)  # [B, 3, 3] = K R K^-1
  shape = tf.shape(depth_target)
  height = depth_target.shape[1] if depth_target.shape[1] is not None else shape[1]
  width = depth_target.shape[2] if depth_target.shape[2] is not None else shape[2]
  grid = _pixel_rows(height, width, dtype)  # [3, H*W]
  rays = tf.linalg.matmul(pixel_to_source, grid[tf.newaxis])  # [B, 3, H*W]
  ray_u, ray_v, ray_w = tf.unstack(rays, num=3, axis=1)  # [B, H*W] each
  offset_u, offset_v, offset_w = tf.unstack(proj[:, :, 3:], num=3, axis=1)  # [B, 1] each (K t)
  depth = tf.reshape(depth_target, [shape[0], -1])  # [B, H*W]
  u = ray_u * depth + offset_u
  v = ray_v * depth + offset_v
  w = ray_w * depth + offset_w + tf.constant(PROJECTION_EPSILON, dtype=dtype)
  x = tf.reshape(u / w, shape[:3])  # [B, H, W]
  y = tf.reshape(v / w, shape[:3])  # [B, H, W]
  if padding == 'border':
    source_shape = tf.shape(image_source)
    x = tf.clip_by_value(x, 0.0, tf.cast(source_shape[2] - 1, dtype))
    y = tf.clip_by_value(y, 0.0, tf.cast(source_shape[1] - 1, dtype))
    mask_edge_rule = 'inclusive'  # The last row and column are inside.
  elif padding != 'zeros':
    raise ValueError(f"padding={padding!r} is not one of 'zeros', 'border'")
  return sampling.bilinear_sample_xy(image_source, x, y, mask_edge_rule, corners_source)
