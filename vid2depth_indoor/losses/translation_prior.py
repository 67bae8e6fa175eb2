"""The translations from the images (LossConfig.translation_prior_weight,
translation_direction and translation_length; deviations).

gen_data's weak rectification estimates, for every rectified frame pair, an essential matrix
from the images; its decomposition gives the direction of the translation too (`_trans.txt`,
reader.translation_prior_directions maps it onto the egomotion vectors). This term pulls the
pose network's translation towards that direction:

  prior = sum_k valid_k * (1 - cos(t_k, d_k)) / max(sum_k valid_k, 1)

over the batch's egomotion vectors k, where d_k is the unit direction (zero where unknown:
valid_k = |d_k| > 0.5). It ignores the translation's length (the essential matrix alone gives
none; the photometric loss sets it, or with_estimated_translations takes gen_data's triangulated
one), and it is bounded (at most 2 per pair), so a wrong estimate
(a mismatched pair, a reversed cheirality) pulls no harder than a right one.
"""

import tensorflow as tf

# |t| is sqrt(|t|^2 + NORM_EPSILON^2): a zero prediction (an untrained pose net's are about 1e-5)
# has a defined cosine (0) and a finite gradient, where tf.norm's would be NaN.
NORM_EPSILON = 1e-12


def translation_prior_loss(egomotion: tf.Tensor, directions: tf.Tensor) -> tf.Tensor:
  """The prior term (unweighted).

  Args:
    egomotion: float32 [B, S-1, 6], the model's [tx, ty, tz, rx, ry, rz] per vector.
    directions: float32 [B, S-1, 3], unit directions, zero where unknown.

  Returns:
    float32 scalar: mean of 1 - cos over the vectors with a direction (0 if there is none).
  """
  t = egomotion[..., :3]
  d = tf.cast(directions, t.dtype)
  valid = tf.cast(tf.norm(d, axis=-1) > 0.5, t.dtype)
  norm = tf.sqrt(tf.reduce_sum(tf.square(t), axis=-1) + NORM_EPSILON ** 2)
  cos = tf.reduce_sum(t * d, axis=-1) / norm
  return tf.reduce_sum(valid * (1.0 - cos)) / tf.maximum(tf.reduce_sum(valid), 1.0)


def with_estimated_directions(egomotion: tf.Tensor, directions: tf.Tensor) -> tf.Tensor:
  """The egomotion with each known direction put in place of the network's (its length kept).

  LossConfig.translation_direction='estimated': where d_k is known (|d_k| > 0.5) the
  translation used is |t_k| d_k, so the network sets only its length (and the rotation); the
  others keep the network's t_k.

  Args:
    egomotion: float32 [B, S-1, 6].
    directions: float32 [B, S-1, 3], unit directions, zero where unknown.

  Returns:
    float32 [B, S-1, 6].
  """
  t, r = egomotion[..., :3], egomotion[..., 3:]
  d = tf.cast(directions, t.dtype)
  valid = tf.cast(tf.norm(d, axis=-1, keepdims=True) > 0.5, t.dtype)
  length = tf.sqrt(tf.reduce_sum(tf.square(t), axis=-1, keepdims=True) + NORM_EPSILON ** 2)
  return tf.concat([valid * length * d + (1.0 - valid) * t, r], axis=-1)


def with_estimated_translations(egomotion: tf.Tensor, directions: tf.Tensor,
                                lengths: tf.Tensor) -> tf.Tensor:
  """The egomotion with each known translation put in place of the network's.

  LossConfig.translation_length='estimated': where d_k and l_k are known (|d_k| > 0.5, l_k > 0)
  the translation used is l_k d_k, from the images alone; where only d_k is known, |t_k| d_k
  (with_estimated_directions); elsewhere the network's t_k. The rotation is the network's.

  Args:
    egomotion: float32 [B, S-1, 6].
    directions: float32 [B, S-1, 3], unit directions, zero where unknown.
    lengths: float32 [B, S-1], zero where unknown.

  Returns:
    float32 [B, S-1, 6].
  """
  directed = with_estimated_directions(egomotion, directions)
  t, r = directed[..., :3], directed[..., 3:]
  d = tf.cast(directions, t.dtype)
  size = tf.cast(lengths, t.dtype)[..., tf.newaxis]
  known = tf.cast(tf.logical_and(tf.norm(d, axis=-1, keepdims=True) > 0.5, size > 0), t.dtype)
  return tf.concat([known * size * d + (1.0 - known) * t, r], axis=-1)

