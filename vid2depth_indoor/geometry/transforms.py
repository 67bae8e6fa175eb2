"""Rigid transforms: Euler angles <-> rotation matrices, 6-DoF vectors <-> 4x4 matrices.

Convention (see vid2depth_indoor.geometry): R = Rx(rx) . Ry(ry) . Rz(rz), vectors
[tx, ty, tz, rx, ry, rz], p' = R . p + t. This is vid2depth's project.py composition (and the ICP
op's), with each angle clipped to [-pi, pi] first.
"""

import math

import tensorflow as tf

from vid2depth_indoor.geometry import checks


@tf.autograph.experimental.do_not_convert
def euler_to_matrix(rx: tf.Tensor, ry: tf.Tensor, rz: tf.Tensor) -> tf.Tensor:
  """Rotation matrix R = Rx(rx) . Ry(ry) . Rz(rz) (Rz applied first).

  Rx = [[1, 0, 0], [0, c, -s], [0, s, c]], Ry = [[c, 0, s], [0, 1, 0], [-s, 0, c]],
  Rz = [[c, -s, 0], [s, c, 0], [0, 0, 1]]; written out in closed form (one stack instead of two
  3x3 matmuls). Angles are clipped to [-pi, pi] first, as vid2depth does, so their gradient is
  zero outside that range.

  Args:
    rx: float32 [...], radians about x.
    ry: float32 [...], radians about y.
    rz: float32 [...], radians about z.

  Returns:
    float32 [..., 3, 3].
  """
  rx = checks.check_float('rx', rx)
  ry = checks.check_float('ry', ry)
  rz = checks.check_float('rz', rz)
  checks.check_same_dtype('euler_to_matrix', [('rx', rx), ('ry', ry), ('rz', rz)])
  rx = tf.clip_by_value(rx, -math.pi, math.pi)
  ry = tf.clip_by_value(ry, -math.pi, math.pi)
  rz = tf.clip_by_value(rz, -math.pi, math.pi)
  cx, sx = tf.cos(rx), tf.sin(rx)
  cy, sy = tf.cos(ry), tf.sin(ry)
  cz, sz = tf.cos(rz), tf.sin(rz)
  row0 = tf.stack([cy * cz, -cy * sz, sy], axis=-1)
  row1 = tf.stack([cx * sz + sx * sy * cz, cx * cz - sx * sy * sz, -sx * cy], axis=-1)
  row2 = tf.stack([sx * sz - cx * sy * cz, sx * cz + cx * sy * sz, cx * cy], axis=-1)
  return tf.stack([row0, row1, row2], axis=-2)  # [..., 3, 3]


@tf.autograph.experimental.do_not_convert
def egomotion_vec_to_mat(vec: tf.Tensor) -> tf.Tensor:
  """6-DoF vector -> homogeneous transform T = [[R, t], [0, 0, 0, 1]].

  Args:
    vec: float32 [B, 6] (any leading dimensions), [tx, ty, tz, rx, ry, rz], metres/radians.

  Returns:
    float32 [B, 4, 4].
  """
  vec = checks.check_float('vec', vec)
  checks.check_shapes('egomotion_vec_to_mat', [('vec', vec, ('*', 6))])
  rotation = euler_to_matrix(vec[..., 3], vec[..., 4], vec[..., 5])  # [..., 3, 3]
  translation = vec[..., :3, tf.newaxis]  # [..., 3, 1]
  top = tf.concat([rotation, translation], axis=-1)  # [..., 3, 4]
  bottom = tf.broadcast_to(tf.constant([0.0, 0.0, 0.0, 1.0], dtype=vec.dtype),
                           tf.concat([tf.shape(vec)[:-1], [1, 4]], axis=0))  # [..., 1, 4]
  return tf.concat([top, bottom], axis=-2)  # [..., 4, 4]


@tf.autograph.experimental.do_not_convert
def mat_to_egomotion_vec(mat: tf.Tensor) -> tf.Tensor:
  """Homogeneous transform -> [tx, ty, tz, rx, ry, rz], the exact inverse of the Rx.Ry.Rz build.

  From R = Rx.Ry.Rz: R[0,2] = sin(ry), R[1,2] = -sin(rx)cos(ry), R[2,2] = cos(rx)cos(ry),
  R[0,1] = -cos(ry)sin(rz), R[0,0] = cos(ry)cos(rz). With cos(ry) >= 0 (ry in [-pi/2, pi/2])
  this recovers every angle; at |ry| = pi/2 (gimbal lock) only rx + rz is determined. Note the
  ICP op's 'original' read-back inverts Rz.Ry.Rx instead (spec section 6): not this function.

  Args:
    mat: float32 [B, 4, 4] (any leading dimensions), a rigid transform (the last row ignored).

  Returns:
    float32 [B, 6]; rx, rz in [-pi, pi], ry in [-pi/2, pi/2].
  """
  mat = checks.check_float('mat', mat)
  checks.check_shapes('mat_to_egomotion_vec', [('mat', mat, ('*', 4, 4))])
  r00, r01, r02 = mat[..., 0, 0], mat[..., 0, 1], mat[..., 0, 2]
  r12, r22 = mat[..., 1, 2], mat[..., 2, 2]
  ry = tf.atan2(r02, tf.sqrt(r00 * r00 + r01 * r01))
  rx = tf.atan2(-r12, r22)
  rz = tf.atan2(-r01, r00)
  return tf.concat([mat[..., :3, 3], tf.stack([rx, ry, rz], axis=-1)], axis=-1)  # [..., 6]


@tf.autograph.experimental.do_not_convert
def invert_transform(mat: tf.Tensor) -> tf.Tensor:
  """Exact inverse of a rigid transform: [[R^T, -R^T t], [0, 0, 0, 1]].

  Args:
    mat: float32 [B, 4, 4] (any leading dimensions), rotation block orthonormal.

  Returns:
    float32 [B, 4, 4].
  """
  mat = checks.check_float('mat', mat)
  checks.check_shapes('invert_transform', [('mat', mat, ('*', 4, 4))])
  rotation_inv = tf.linalg.matrix_transpose(mat[..., :3, :3])  # [..., 3, 3]
  translation_inv = -tf.linalg.matmul(rotation_inv, mat[..., :3, 3:])  # [..., 3, 1]
  top = tf.concat([rotation_inv, translation_inv], axis=-1)  # [..., 3, 4]
  return tf.concat([top, mat[..., 3:, :]], axis=-2)  # [..., 4, 4]


@tf.autograph.experimental.do_not_convert
def compose(mat_a: tf.Tensor, mat_b: tf.Tensor) -> tf.Tensor:
  """The transform that applies mat_b first, then mat_a: mat_a . mat_b.

  E.g. compose(T_{0<-1}, T_{1<-2}) = T_{0<-2}.

  Args:
    mat_a: float32 [B, 4, 4].
    mat_b: float32 [B, 4, 4].

  Returns:
    float32 [B, 4, 4].
  """
  mat_a = checks.check_float('mat_a', mat_a)
  mat_b = checks.check_float('mat_b', mat_b)
  checks.check_same_dtype('compose', [('mat_a', mat_a), ('mat_b', mat_b)])
  checks.check_shapes('compose', [('mat_a', mat_a, ('B', 4, 4)), ('mat_b', mat_b, ('B', 4, 4))])
  return tf.linalg.matmul(mat_a, mat_b)
