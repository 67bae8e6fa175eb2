"""vid2depth's training augmentation (spec section 2, steps 3-6) and the ELWF flip, in TF.

Every random draw is stateless and takes an explicit seed (int32 [2]), so a pipeline is
deterministic given its seed whatever the parallelism. The deterministic parts take their
factors as arguments, which is what the tests check against hand-derived values.

Convention (INTERFACES.md): pixel (0, 0) is the centre of the top-left pixel. Intrinsics follow
the original's formulas with no half-pixel term: after a resize by (sx, sy), fx, cx scale by sx
and fy, cy by sy; a crop at (ox, oy) shifts cx, cy by -ox, -oy; a horizontal flip of a W-wide
frame maps x -> W - 1 - x and cx -> W - 1 - cx.
"""

from typing import Tuple

import tensorflow as tf

# The original's ranges (reader.py).
GAMMA_RANGE = (0.8, 1.2)
BRIGHTNESS_RANGE = (0.5, 2.0)
COLOR_RANGE = (0.8, 1.2)
SCALE_RANGE = (1.0, 1.15)


def _split(seed: tf.Tensor, num: int) -> tf.Tensor:
  return tf.random.experimental.stateless_split(seed, num=num)


def color_augment(strip: tf.Tensor, seed: tf.Tensor) -> tf.Tensor:
  """Gamma, brightness and per-channel gains on the whole strip (so all S frames alike).

  x <- x ** g, g ~ U(0.8, 1.2); x <- x * b, b ~ U(0.5, 2.0); channel c <- c * u_c, u_c ~
  U(0.8, 1.2) (three draws); clipped to [0, 1] (spec section 2, step 3).

  Args:
    strip: float32 [H, S*W, 3] in [0, 1] (or the [H, W, 3S] stack's frames; the gains are per
      RGB channel, so pass the strip).
    seed: int32 [2].

  Returns:
    float32, same shape, in [0, 1].
  """
  tf.debugging.assert_rank(strip, 3)
  seeds = _split(seed, 3)
  gamma = tf.random.stateless_uniform([], seeds[0], *GAMMA_RANGE)
  brightness = tf.random.stateless_uniform([], seeds[1], *BRIGHTNESS_RANGE)
  colors = tf.random.stateless_uniform([3], seeds[2], *COLOR_RANGE)
  out = tf.pow(strip, gamma) * brightness * colors
  return tf.clip_by_value(out, 0.0, 1.0)


def unpack_strip(strip: tf.Tensor, seq_length: int) -> tf.Tensor:
  """[H, S*W, 3] strip -> [H, W, 3S] stack, frame i at channels 3i..3i+2 (spec step 4)."""
  frames = tf.split(strip, seq_length, axis=1)
  return tf.concat(frames, axis=2)


def _scale_intrinsics(intrinsics: tf.Tensor, sx: tf.Tensor, sy: tf.Tensor) -> tf.Tensor:
  scale = tf.stack([tf.stack([sx, 1.0, sx]), tf.stack([1.0, sy, sy]), tf.ones([3])])
  return intrinsics * scale  # fx, cx by sx; fy, cy by sy; zeros stay zero


def scale_stack(stack: tf.Tensor, intrinsics: tf.Tensor, sx: tf.Tensor,
                sy: tf.Tensor) -> Tuple[tf.Tensor, tf.Tensor]:
  """Area-resizes [H, W, C] to (int(H*sy), int(W*sx)); fx, cx *= sx and fy, cy *= sy.

  As the original, the image size is truncated to integers while the intrinsics use the exact
  float factors (spec section 9, item 12).

  Args:
    stack: float32 [H, W, C].
    intrinsics: float32 [3, 3].
    sx: float32 scalar >= 1.
    sy: float32 scalar >= 1.

  Returns:
    (float32 [int(H*sy), int(W*sx), C], float32 [3, 3]).
  """
  shape = tf.shape(stack)
  height = tf.cast(tf.cast(shape[0], tf.float32) * sy, tf.int32)
  width = tf.cast(tf.cast(shape[1], tf.float32) * sx, tf.int32)
  resized = tf.image.resize(stack[tf.newaxis], tf.stack([height, width]), method='area')[0]
  return resized, _scale_intrinsics(intrinsics, sx, sy)


def crop_stack(stack: tf.Tensor, intrinsics: tf.Tensor, offset_y: tf.Tensor, offset_x: tf.Tensor,
               height: int, width: int) -> Tuple[tf.Tensor, tf.Tensor]:
  """Crops [H', W', C] to [height, width] at (offset_y, offset_x); cx -= ox, cy -= oy."""
  cropped = tf.image.crop_to_bounding_box(stack, offset_y, offset_x, height, width)
  shift = tf.stack([tf.stack([0.0, 0.0, tf.cast(offset_x, tf.float32)]),
                    tf.stack([0.0, 0.0, tf.cast(offset_y, tf.float32)]), tf.zeros([3])])
  return cropped, intrinsics - shift


def random_scale_crop(stack: tf.Tensor, intrinsics: tf.Tensor, seed: tf.Tensor, height: int,
                      width: int) -> Tuple[tf.Tensor, tf.Tensor]:
  """vid2depth's random scale then random crop back to height x width (spec steps 5-6).

  sx, sy ~ U(1, 1.15) independently; area resize to (int(H*sy), int(W*sx)); uniform integer
  offsets oy in [0, H' - H], ox in [0, W' - W].

  Args:
    stack: float32 [height, width, C].
    intrinsics: float32 [3, 3].
    seed: int32 [2].
    height: output height (the input's).
    width: output width (the input's).

  Returns:
    (float32 [height, width, C], float32 [3, 3]).
  """
  seeds = _split(seed, 3)
  factors = tf.random.stateless_uniform([2], seeds[0], *SCALE_RANGE)
  scaled, intrinsics = scale_stack(stack, intrinsics, factors[0], factors[1])
  shape = tf.shape(scaled)
  offset_y = tf.random.stateless_uniform([], seeds[1], 0, shape[0] - height + 1, dtype=tf.int32)
  offset_x = tf.random.stateless_uniform([], seeds[2], 0, shape[1] - width + 1, dtype=tf.int32)
  cropped, intrinsics = crop_stack(scaled, intrinsics, offset_y, offset_x, height, width)
  # Area averaging of values in [0, 1] can overshoot 1 by float rounding (~1e-5); the reader
  # promises [0, 1].
  cropped = tf.clip_by_value(cropped, 0.0, 1.0)
  return tf.ensure_shape(cropped, [height, width, stack.shape[-1]]), intrinsics


def flip_stack(stack: tf.Tensor, intrinsics: tf.Tensor) -> Tuple[tf.Tensor, tf.Tensor]:
  """Mirrors every frame of [H, W, C] horizontally; cx -> W - 1 - cx (INTERFACES.md).

  Applied to the final (post-crop) intrinsics; the snippet's true ego-motion becomes
  (-tx, ty, tz, rx, -ry, -rz) (format.flip_egomotion).
  """
  width = tf.cast(tf.shape(stack)[1], tf.float32)
  flipped = tf.reverse(stack, axis=[1])
  cx = intrinsics[0, 2]
  delta = tf.stack([tf.stack([0.0, 0.0, (width - 1.0) - 2.0 * cx]), tf.zeros([3]),
                    tf.zeros([3])])
  return flipped, intrinsics + delta
