"""vid2depth's egomotion_net (pose tower) in Keras (spec section 3, nets.py @c76bfcf)."""

from typing import Dict

import keras
import tensorflow as tf

from vid2depth_indoor import config as config_lib
from vid2depth_indoor.networks import layers

TF1_SCOPE = 'pose_exp_net'
"""Variable scope of egomotion_net (the name scope egomotion_prediction leaves names alone)."""

EGOMOTION_VEC_SIZE = 6

# (Keras name, TF1 name, kernel, stride, output channels); input channels follow the chain.
ENCODER_TABLE = (
    ('cnv1', 'cnv1', 7, 2, 16),
    ('cnv2', 'cnv2', 5, 2, 32),
    ('cnv3', 'cnv3', 3, 2, 64),
    ('cnv4', 'cnv4', 3, 2, 128),
    ('cnv5', 'cnv5', 3, 2, 256),
    ('pose_cnv6', 'pose/cnv6', 3, 2, 256),
    ('pose_cnv7', 'pose/cnv7', 3, 2, 256),
)
PRED_NAME = ('pose_pred', 'pose/pred')


class EgomotionNet(keras.Model):
  """vid2depth's pose tower: a stack of S frames -> S-1 ego-motion vectors.

  Seven stride-2 conv-BN-ReLU layers, a 1x1 prediction conv with bias (no BN, no activation)
  with 6 (S-1) channels, a mean over H and W, a reshape to [B, S-1, 6] and a factor 0.01.
  Vector k is [tx, ty, tz, rx, ry, rz] (metres, radians). Non-legacy: vector k is T_{k<-k+1}
  (it maps frame k+1's camera coordinates into frame k's). Legacy (SfMLearner) mode re-orders
  the stack to [middle frame, frames before it, frames after it] before cnv1; the loss then
  reads the outputs as "each non-middle frame -> middle" (spec section 5). Under a
  mixed_bfloat16 policy the convolutions compute in bfloat16; the output is float32 (the mean is
  taken in float32).
  """

  def __init__(self, seq_length: int = 3, legacy_mode: bool = False,
               egomotion_scaling: float = 0.01, batch_norm_decay: float = 0.999,
               batch_norm_epsilon: float = 1e-3, weight_decay: float = 0.05,
               name: str = 'pose_exp_net'):
    """Creates the layers.

    Args:
      seq_length: frames per snippet S (>= 2; legacy mode needs >= 3).
      legacy_mode: SfMLearner input ordering (middle frame first).
      egomotion_scaling: factor on the mean-pooled prediction (0.01).
      batch_norm_decay: slim batch-norm decay (Keras momentum).
      batch_norm_epsilon: slim batch-norm epsilon.
      weight_decay: WEIGHT_REG of slim's l2_regularizer (only reflected in `self.losses`).
      name: Keras name.

    Raises:
      ValueError: seq_length < 2, or legacy_mode with seq_length < 3.
    """
    super().__init__(name=name)
    if seq_length < 2:
      raise ValueError(f'seq_length={seq_length} must be at least 2')
    if legacy_mode and seq_length < 3:
      raise ValueError('legacy_mode needs seq_length >= 3 (as in vid2depth)')
    self.seq_length = int(seq_length)
    self.legacy_mode = bool(legacy_mode)
    self.egomotion_scaling = float(egomotion_scaling)
    self.num_vectors = self.seq_length - 1
    common = dict(batch_norm_decay=batch_norm_decay, batch_norm_epsilon=batch_norm_epsilon,
                  weight_decay=weight_decay)
    for layer_name, _, kernel, stride, filters in ENCODER_TABLE:
      setattr(self, layer_name, layers.ConvBlock(filters, kernel, stride, name=layer_name,
                                                 **common))
    self.pose_pred = layers.ConvBlock(EGOMOTION_VEC_SIZE * self.num_vectors, 1, 1,
                                      batch_norm=False, relu=False, name=PRED_NAME[0], **common)

  def build(self, input_shape=None):
    """Creates every variable; shapes depend only on seq_length."""
    channels = 3 * self.seq_length
    for layer_name, _, _, _, filters in ENCODER_TABLE:
      getattr(self, layer_name).build((None, None, None, channels))
      channels = filters
    self.pose_pred.build((None, None, None, channels))

  def call(self, image_stack: tf.Tensor, training: bool = False) -> tf.Tensor:
    """Predicts the ego-motion vectors of a snippet.

    Args:
      image_stack: float32 [B, H, W, 3S] in [0, 1], frames in time order (frame i in channels
        3i..3i+2) whatever the mode; H and W divisible by 16.
      training: batch norm with batch statistics (and moving-average updates) if True.

    Returns:
      float32 [B, S-1, 6], [tx, ty, tz, rx, ry, rz] per vector.

    Raises:
      ValueError: wrong rank or channel count, or H, W not divisible by 16.
    """
    layers.check_input(image_stack, 3 * self.seq_length, self.name)
    x = image_stack
    if self.legacy_mode:
      mid = config_lib.middle_frame_index(self.seq_length)
      x = tf.concat([x[..., 3 * mid:3 * (mid + 1)], x[..., :3 * mid], x[..., 3 * (mid + 1):]],
                    axis=3)
    for layer_name, *_ in ENCODER_TABLE:
      x = getattr(self, layer_name)(x, training=training)
    pred = tf.cast(self.pose_pred(x, training=training), tf.float32)  # [B, h, w, 6(S-1)]
    mean = tf.reduce_mean(pred, axis=[1, 2])  # [B, 6(S-1)]
    vectors = tf.reshape(mean, [-1, self.num_vectors, EGOMOTION_VEC_SIZE])  # [B, S-1, 6]
    return self.egomotion_scaling * vectors

  def compute_output_shape(self, input_shape):
    return (input_shape[0], self.num_vectors, EGOMOTION_VEC_SIZE)

  def tf1_variable_map(self) -> Dict[str, keras.Variable]:
    """{vid2depth TF1 checkpoint name: our variable}, e.g. 'pose_exp_net/pose/cnv6/weights'.

    Builds the network first if needed; kernels copy without transposing.
    """
    if not self.built:
      self.build()
    names = {}
    for layer_name, tf1_name in [row[:2] for row in ENCODER_TABLE] + [PRED_NAME]:
      names.update(getattr(self, layer_name).tf1_variables(f'{TF1_SCOPE}/{tf1_name}'))
    return names
