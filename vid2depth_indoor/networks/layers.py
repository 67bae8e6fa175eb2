"""Building blocks of vid2depth's networks: slim-style conv blocks and TF1-legacy resizes.

slim's arg scope in nets.py (spec section 3) gives every conv and transposed conv SAME padding,
ReLU, Glorot-uniform weights, zero biases, an L2 regulariser of scale WEIGHT_REG, and batch norm
without gamma; with batch norm the conv has no bias and the order is conv -> BN -> ReLU.
"""

from typing import Optional, Sequence, Tuple, Union

import keras
import tensorflow as tf

from vid2depth_indoor import config as config_lib
from vid2depth_indoor.networks import conv_backward


def slim_l2_regularizer(weight_decay: float) -> Optional[keras.regularizers.Regularizer]:
  """slim.l2_regularizer(scale) is scale * tf.nn.l2_loss(w) = scale * sum(w^2) / 2.

  Keras' L2(l2) is l2 * sum(w^2), hence the half. vid2depth declares the regulariser but never
  adds it to the loss (spec section 5), so these terms only appear in `net.losses`, for a model
  that opts in.
  """
  if weight_decay <= 0:
    return None
  return keras.regularizers.L2(0.5 * weight_decay)


class SlimBatchNormalization(keras.layers.BatchNormalization):
  """keras BatchNormalization computed like slim.batch_norm's default fused path (NHWC, 4-D).

  slim (fused=None -> fused) normalises with the biased batch variance but updates the moving
  variance with the UNBIASED one (FusedBatchNorm's batch_variance, Bessel-corrected by
  N/(N-1), N = B*H*W); keras' own call uses the biased one, so a short run's moving variances
  would differ from the original's by up to 7% on the 1x4 cnv7 maps. The fused kernel is also
  about 4x cheaper (forward and gradient) than keras' moments + batch_normalization. The
  moving-average update is keras' (moving * momentum + batch * (1 - momentum)), so `momentum`
  keeps its meaning. Other configurations (masks, renorm, other ranks or axes) fall back to
  keras' implementation.
  """

  def call(self, inputs, training=None, mask=None):
    axis = self.axis[0] if isinstance(self.axis, (list, tuple)) else self.axis
    if (mask is not None or self.renorm or len(inputs.shape) != 4
        or axis not in (-1, 3)):
      return super().call(inputs, training=training, mask=mask)
    channels = inputs.shape[-1]
    scale = (tf.convert_to_tensor(self.gamma) if self.scale
             else tf.ones([channels], tf.float32))
    offset = (tf.convert_to_tensor(self.beta) if self.center
              else tf.zeros([channels], tf.float32))
    if training and self.trainable:
      empty = tf.zeros([0], tf.float32)
      outputs, batch_mean, batch_variance, _, _, _ = tf.raw_ops.FusedBatchNormV3(
          x=inputs, scale=scale, offset=offset, mean=empty, variance=empty,
          epsilon=self.epsilon, exponential_avg_factor=1.0, data_format='NHWC',
          is_training=True)
      # Under tf.distribute each replica normalises with its own batch's statistics (as one
      # tower of the original would), and the moving averages take the mean of the replicas'
      # statistics, so that every copy of them stays the same (and a checkpoint holds them).
      context = tf.distribute.get_replica_context()
      if context is not None and context.num_replicas_in_sync > 1:
        batch_mean, batch_variance = context.all_reduce(tf.distribute.ReduceOp.MEAN,
                                                        [batch_mean, batch_variance])
      self.moving_mean.assign(self.moving_mean * self.momentum
                              + batch_mean * (1.0 - self.momentum))
      self.moving_variance.assign(self.moving_variance * self.momentum
                                  + batch_variance * (1.0 - self.momentum))
    else:
      outputs = tf.raw_ops.FusedBatchNormV3(
          x=inputs, scale=scale, offset=offset, mean=tf.convert_to_tensor(self.moving_mean),
          variance=tf.convert_to_tensor(self.moving_variance), epsilon=self.epsilon,
          exponential_avg_factor=1.0, data_format='NHWC', is_training=False)[0]
    return tf.cast(outputs, self.compute_dtype)


class Conv2D(keras.layers.Conv2D):
  """keras Conv2D whose gradients use this machine's fastest kernels (conv_backward).

  The forward pass, the variables and their names are keras Conv2D's.
  """

  def convolution_op(self, inputs, kernel):
    inputs, kernel = tf.convert_to_tensor(inputs), tf.convert_to_tensor(kernel)
    return conv_backward.conv2d(inputs, kernel, self.strides, self.padding, self.dilation_rate,
                                fallback=lambda: super(Conv2D, self).convolution_op(inputs,
                                                                                    kernel))


class ConvBlock(keras.layers.Layer):
  """One slim conv2d / conv2d_transpose: conv -> [batch norm] -> [ReLU].

  With batch norm: no conv bias, a keras BatchNormalization (SlimBatchNormalization) with
  momentum=decay, epsilon, center=True, scale=False (slim's defaults: beta, moving mean and
  variance, no gamma). Without it (the
  prediction heads): a conv bias initialised to zero and no normaliser.

  Attributes:
    conv: keras Conv2D (kernel [kh, kw, in, out]) or Conv2DTranspose (kernel [kh, kw, out, in]),
      the layouts of slim's `weights`, so checkpoints copy without transposing.
    bn: SlimBatchNormalization (a keras BatchNormalization), or None.
  """

  def __init__(self, filters: int, kernel_size: int, strides: int = 1, *,
               transpose: bool = False, batch_norm: bool = True, relu: bool = True,
               batch_norm_decay: float = 0.999, batch_norm_epsilon: float = 1e-3,
               weight_decay: float = 0.05, name: Optional[str] = None):
    super().__init__(name=name)
    self.filters = filters
    self.relu = relu
    conv_class = keras.layers.Conv2DTranspose if transpose else Conv2D
    self.conv = conv_class(
        filters, kernel_size, strides=strides, padding='same', use_bias=not batch_norm,
        kernel_initializer='glorot_uniform', bias_initializer='zeros',
        kernel_regularizer=slim_l2_regularizer(weight_decay), name='conv')
    self.bn = None
    if batch_norm:
      self.bn = SlimBatchNormalization(
          momentum=batch_norm_decay, epsilon=batch_norm_epsilon, center=True, scale=False,
          name='bn')

  def build(self, input_shape):
    self.conv.build(input_shape)
    if self.bn is not None:
      self.bn.build(tuple(input_shape[:-1]) + (self.filters,))

  def call(self, inputs, training: bool = False):
    x = self.conv(inputs)
    if self.bn is not None:
      x = self.bn(x, training=training)
    if self.relu:
      x = tf.nn.relu(x)
    return x

  def compute_output_shape(self, input_shape):
    return self.conv.compute_output_shape(input_shape)

  def tf1_variables(self, scope: str) -> dict:
    """{TF1 name: variable} of this block under slim's `scope` (e.g. '.../cnv1')."""
    names = {f'{scope}/weights': self.conv.kernel}
    if self.bn is None:
      names[f'{scope}/biases'] = self.conv.bias
    else:
      names[f'{scope}/BatchNorm/beta'] = self.bn.beta
      names[f'{scope}/BatchNorm/moving_mean'] = self.bn.moving_mean
      names[f'{scope}/BatchNorm/moving_variance'] = self.bn.moving_variance
    return names


Size = Union[Sequence[int], tf.Tensor]


def resize_nearest_legacy(images: tf.Tensor, size: Size) -> tf.Tensor:
  """TF1 tf.image.resize_nearest_neighbor: no half-pixel centres, no corner alignment.

  Output pixel i reads input min(floor(i * in / out), in - 1).

  Args:
    images: [B, h, w, C], any float dtype (bfloat16 under mixed precision).
    size: (out_h, out_w).

  Returns:
    [B, out_h, out_w, C], same dtype.
  """
  return tf.raw_ops.ResizeNearestNeighbor(images=images, size=tf.cast(size, tf.int32),
                                          align_corners=False, half_pixel_centers=False)


def resize_bilinear_legacy(images: tf.Tensor, size: Size) -> tf.Tensor:
  """TF1 tf.image.resize_bilinear: source coordinate i * in / out (no half-pixel centres).

  Args:
    images: [B, h, w, C], any float dtype.
    size: (out_h, out_w).

  Returns:
    [B, out_h, out_w, C] in the input's dtype (the raw op always computes float32).
  """
  resized = tf.raw_ops.ResizeBilinear(images=images, size=tf.cast(size, tf.int32),
                                      align_corners=False, half_pixel_centers=False)
  return tf.cast(resized, images.dtype)


def resize_like(inputs: tf.Tensor, reference: tf.Tensor) -> tf.Tensor:
  """nets.py's _resize_like: nearest-resize `inputs` to `reference`'s H x W if they differ.

  With static sizes the resize is skipped when they agree (as the original); with unknown sizes
  it is always applied, which is exact (a legacy nearest resize to the same size is identity).
  """
  in_hw = inputs.shape[1:3]
  ref_hw = reference.shape[1:3]
  if in_hw.is_fully_defined() and ref_hw.is_fully_defined():
    if in_hw == ref_hw:
      return inputs
    return resize_nearest_legacy(inputs, ref_hw.as_list())
  return resize_nearest_legacy(inputs, tf.shape(reference)[1:3])


def check_input(image: tf.Tensor, channels: int, network: str) -> Tuple[int, int]:
  """Checks a network input's rank, channels and size; returns its static (H, W) or Nones.

  Raises:
    ValueError: wrong rank or channel count, or (config.ConfigError, a ValueError) a size the
      depth network cannot take (H and W must divide by 16).
  """
  shape = image.shape
  if shape.rank != 4:
    raise ValueError(f'{network}: input must be [B, H, W, {channels}], got shape {shape}')
  if shape[-1] is not None and shape[-1] != channels:
    raise ValueError(f'{network}: input has {shape[-1]} channels, expected {channels} '
                     f'(shape {shape})')
  height, width = shape[1], shape[2]
  if height is not None and width is not None:
    config_lib.check_image_size(height, width)
  return height, width
