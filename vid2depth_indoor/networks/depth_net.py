"""vid2depth's disp_net (DispNet-style encoder-decoder, 4 sigmoid disparity heads) in Keras.

Layer for layer the table of spec section 3 (nets.py @c76bfcf): kernel sizes, strides,
channels, concat orders, the TF1-legacy nearest resizes of up7/up6 and bilinear upsamplings of
the coarser disparities, so an original checkpoint (imported through `tf1_variable_map`) gives
the original's outputs.
"""

from typing import Dict, List

import keras
import tensorflow as tf

from vid2depth_indoor import config as config_lib
from vid2depth_indoor.networks import layers

TF1_SCOPE = 'depth_prediction/depth_net'
"""Variable scope of disp_net in vid2depth's training and test graphs."""

# (name, transposed, kernel, stride, output channels, input channels, batch norm)
LAYER_TABLE = (
    ('cnv1', False, 7, 2, 32, 3, True),
    ('cnv1b', False, 7, 1, 32, 32, True),
    ('cnv2', False, 5, 2, 64, 32, True),
    ('cnv2b', False, 5, 1, 64, 64, True),
    ('cnv3', False, 3, 2, 128, 64, True),
    ('cnv3b', False, 3, 1, 128, 128, True),
    ('cnv4', False, 3, 2, 256, 128, True),
    ('cnv4b', False, 3, 1, 256, 256, True),
    ('cnv5', False, 3, 2, 512, 256, True),
    ('cnv5b', False, 3, 1, 512, 512, True),
    ('cnv6', False, 3, 2, 512, 512, True),
    ('cnv6b', False, 3, 1, 512, 512, True),
    ('cnv7', False, 3, 2, 512, 512, True),
    ('cnv7b', False, 3, 1, 512, 512, True),
    ('upcnv7', True, 3, 2, 512, 512, True),
    ('icnv7', False, 3, 1, 512, 1024, True),  # [up7, cnv6b]
    ('upcnv6', True, 3, 2, 512, 512, True),
    ('icnv6', False, 3, 1, 512, 1024, True),  # [up6, cnv5b]
    ('upcnv5', True, 3, 2, 256, 512, True),
    ('icnv5', False, 3, 1, 256, 512, True),  # [up5, cnv4b]
    ('upcnv4', True, 3, 2, 128, 256, True),
    ('icnv4', False, 3, 1, 128, 256, True),  # [up4, cnv3b]
    ('disp4', False, 3, 1, 1, 128, False),
    ('upcnv3', True, 3, 2, 64, 128, True),
    ('icnv3', False, 3, 1, 64, 129, True),  # [up3, cnv2b, disp4 up]
    ('disp3', False, 3, 1, 1, 64, False),
    ('upcnv2', True, 3, 2, 32, 64, True),
    ('icnv2', False, 3, 1, 32, 65, True),  # [up2, cnv1b, disp3 up]
    ('disp2', False, 3, 1, 1, 32, False),
    ('upcnv1', True, 3, 2, 16, 32, True),
    ('icnv1', False, 3, 1, 16, 17, True),  # [up1, disp2 up]
    ('disp1', False, 3, 1, 1, 16, False),
)


class DepthNet(keras.Model):
  """vid2depth's depth tower: one RGB frame -> disparities at 4 scales.

  Every head is sigmoid(conv) * disp_scaling + min_disp, so disparity lies in
  (min_disp, min_disp + disp_scaling) = (0.01, 10.01) by default and depth = 1 / disparity.
  With disp_activation='centered_sigmoid' (an indoor lever, not the original) each head's
  logits lose their per-image spatial mean before the sigmoid: a uniform shift of the logits,
  which a scale-free loss (--disp_normalization=mean) does not see, can then no longer push the
  whole map against the sigmoid's top and squeeze its contrast.
  Under a mixed_bfloat16 policy the convolutions compute in bfloat16; each head's logits are
  cast to float32 before the sigmoid, so every output is float32.

  `self.losses` holds slim's L2 terms (0.5 * weight_decay * sum w^2 per kernel), which vid2depth
  never adds to its loss.
  """

  def __init__(self, disp_scaling: float = 10.0, min_disp: float = 0.01,
               batch_norm_decay: float = 0.999, batch_norm_epsilon: float = 1e-3,
               weight_decay: float = 0.05, disp_activation: str = 'sigmoid',
               name: str = 'depth_net'):
    """Creates the layers (variables are created on the first call or `build`).

    Args:
      disp_scaling: DISP_SCALING, the sigmoid's output scale.
      min_disp: MIN_DISP, the disparity offset.
      batch_norm_decay: slim batch-norm decay (Keras momentum).
      batch_norm_epsilon: slim batch-norm epsilon.
      weight_decay: WEIGHT_REG of slim's l2_regularizer (only reflected in `self.losses`).
      disp_activation: 'sigmoid' (the original) or 'centered_sigmoid' (see the class
        docstring).
      name: Keras name.
    """
    super().__init__(name=name)
    self.disp_scaling = float(disp_scaling)
    self.min_disp = float(min_disp)
    if disp_activation not in config_lib.DISP_ACTIVATIONS:
      raise ValueError(f'disp_activation={disp_activation!r}: expected one of '
                       f'{", ".join(config_lib.DISP_ACTIVATIONS)}')
    self.disp_activation = disp_activation
    self._input_channels = {}
    for (layer_name, transposed, kernel, stride, filters, in_channels,
         batch_norm) in LAYER_TABLE:
      block = layers.ConvBlock(
          filters, kernel, stride, transpose=transposed, batch_norm=batch_norm,
          relu=batch_norm, batch_norm_decay=batch_norm_decay,
          batch_norm_epsilon=batch_norm_epsilon, weight_decay=weight_decay, name=layer_name)
      setattr(self, layer_name, block)
      self._input_channels[layer_name] = in_channels

  def build(self, input_shape=None):
    """Creates every variable; shapes do not depend on the image size."""
    for layer_name, in_channels in self._input_channels.items():
      getattr(self, layer_name).build((None, None, None, in_channels))

  def _head(self, layer_name: str, features: tf.Tensor) -> tf.Tensor:
    """sigmoid(conv) * scaling + offset, computed in float32 whatever the policy."""
    logits = tf.cast(getattr(self, layer_name)(features), tf.float32)
    if self.disp_activation == 'centered_sigmoid':
      logits -= tf.reduce_mean(logits, axis=[1, 2], keepdims=True)
    return tf.sigmoid(logits) * self.disp_scaling + self.min_disp

  def call(self, image: tf.Tensor, training: bool = False) -> List[tf.Tensor]:
    """Predicts disparity at 4 scales.

    Args:
      image: float32 [B, H, W, 3] in [0, 1]; H and W divisible by 16.
      training: batch norm with batch statistics (and moving-average updates) if True.

    Returns:
      [disp1, disp2, disp3, disp4]: float32 [B, H/2^s, W/2^s, 1] for s = 0..3 (index = scale).

    Raises:
      ValueError: wrong rank/channels, or H, W not divisible by 16.
    """
    height, width = layers.check_input(image, 3, self.name)
    if height is None or width is None:
      dynamic = tf.shape(image)
      height = dynamic[1] if height is None else height
      width = dynamic[2] if width is None else width
    dtype = self.compute_dtype

    def block(layer_name, x):
      return getattr(self, layer_name)(x, training=training)

    cnv1b = block('cnv1b', block('cnv1', image))
    cnv2b = block('cnv2b', block('cnv2', cnv1b))
    cnv3b = block('cnv3b', block('cnv3', cnv2b))
    cnv4b = block('cnv4b', block('cnv4', cnv3b))
    cnv5b = block('cnv5b', block('cnv5', cnv4b))
    cnv6b = block('cnv6b', block('cnv6', cnv5b))
    cnv7b = block('cnv7b', block('cnv7', cnv6b))

    # Odd sizes (e.g. 3x5 at cnv6 for 192x320) make the deconvolutions overshoot; the original
    # nearest-resizes up7..up5 to the skip connection (up4..up1 always match for H, W % 16 == 0).
    up7 = layers.resize_like(block('upcnv7', cnv7b), cnv6b)
    icnv7 = block('icnv7', tf.concat([up7, cnv6b], axis=3))
    up6 = layers.resize_like(block('upcnv6', icnv7), cnv5b)
    icnv6 = block('icnv6', tf.concat([up6, cnv5b], axis=3))
    up5 = layers.resize_like(block('upcnv5', icnv6), cnv4b)
    icnv5 = block('icnv5', tf.concat([up5, cnv4b], axis=3))

    up4 = block('upcnv4', icnv5)
    icnv4 = block('icnv4', tf.concat([up4, cnv3b], axis=3))
    disp4 = self._head('disp4', icnv4)
    disp4_up = tf.cast(layers.resize_bilinear_legacy(disp4, [height // 4, width // 4]), dtype)

    up3 = block('upcnv3', icnv4)
    icnv3 = block('icnv3', tf.concat([up3, cnv2b, disp4_up], axis=3))
    disp3 = self._head('disp3', icnv3)
    disp3_up = tf.cast(layers.resize_bilinear_legacy(disp3, [height // 2, width // 2]), dtype)

    up2 = block('upcnv2', icnv3)
    icnv2 = block('icnv2', tf.concat([up2, cnv1b, disp3_up], axis=3))
    disp2 = self._head('disp2', icnv2)
    disp2_up = tf.cast(layers.resize_bilinear_legacy(disp2, [height, width]), dtype)

    up1 = block('upcnv1', icnv2)
    icnv1 = block('icnv1', tf.concat([up1, disp2_up], axis=3))
    disp1 = self._head('disp1', icnv1)
    return [disp1, disp2, disp3, disp4]

  def compute_output_shape(self, input_shape):
    batch, height, width = input_shape[0], input_shape[1], input_shape[2]
    return [(batch, None if height is None else height // 2**s,
             None if width is None else width // 2**s, 1) for s in range(4)]

  def tf1_variable_map(self) -> Dict[str, keras.Variable]:
    """{vid2depth TF1 checkpoint name: our variable}.

    E.g. 'depth_prediction/depth_net/cnv1/weights'. Builds the network first if needed.
    Kernels have slim's layouts (conv [kh, kw, in, out], transposed conv [kh, kw, out, in]):
    copy values without transposing.
    """
    if not self.built:
      self.build()
    names = {}
    for layer_name, *_ in LAYER_TABLE:
      names.update(getattr(self, layer_name).tf1_variables(f'{TF1_SCOPE}/{layer_name}'))
    return names
