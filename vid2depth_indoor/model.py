"""The trainable model: the two networks, the forward pass over a snippet, and the train step.

Thin on purpose (STYLE.md 2.3): the networks live in networks/, the loss maths in losses/,
checkpoints, summaries and the loop in train_lib.py.
"""

from __future__ import annotations

from typing import Dict, List, NamedTuple, Optional

import keras
import tensorflow as tf

from vid2depth_indoor import config as config_lib
from vid2depth_indoor.losses import total as total_loss
from vid2depth_indoor.losses import translation_prior
from vid2depth_indoor.networks import depth_net as depth_net_lib
from vid2depth_indoor.networks import egomotion_net as egomotion_net_lib


class ModelOutput(NamedTuple):
  """What one forward pass over a snippet gives.

  Attributes:
    disparities: per frame (S), per scale (4): float32 [B, H/2^s, W/2^s, 1], in
      (min_disp, min_disp + disp_scaling).
    egomotion: float32 [B, S-1, 6]; vector k is [tx, ty, tz, rx, ry, rz] of T_{k <- k+1}.
  """
  disparities: List[List[tf.Tensor]]
  egomotion: tf.Tensor


def split_frames(image_stack: tf.Tensor, seq_length: int) -> List[tf.Tensor]:
  """[B, H, W, 3S] -> S tensors [B, H, W, 3] (frame i occupies channels 3i..3i+2)."""
  return [image_stack[..., 3 * i:3 * (i + 1)] for i in range(seq_length)]


class Vid2DepthModel(keras.Model):
  """vid2depth's depth and ego-motion towers with the paper's or vid2depth's loss.

  The depth network runs once per frame, not once on the frames folded into the batch: batch
  norm then normalises each frame-batch of B images separately and updates its moving averages
  S times per step, as the original does (spec section 3, "Weight sharing / BN calls").
  """

  def __init__(self, experiment: config_lib.ExperimentConfig, **kwargs):
    super().__init__(name='vid2depth', **kwargs)
    self.experiment = experiment
    m = experiment.model
    self.seq_length = experiment.data.seq_length
    self.depth_net = depth_net_lib.DepthNet(
        disp_scaling=m.disp_scaling, min_disp=m.min_disp, batch_norm_decay=m.batch_norm_decay,
        batch_norm_epsilon=m.batch_norm_epsilon, weight_decay=m.weight_decay,
        disp_activation=m.disp_activation)
    self.egomotion_net = egomotion_net_lib.EgomotionNet(
        seq_length=self.seq_length, legacy_mode=m.legacy_mode,
        egomotion_scaling=m.egomotion_scaling, batch_norm_decay=m.batch_norm_decay,
        batch_norm_epsilon=m.batch_norm_epsilon, weight_decay=m.weight_decay)
    self.loss_tracker = keras.metrics.Mean(name='loss')

  def build_networks(self) -> None:
    """Creates every variable by running both networks once on zeros (eagerly).

    No variable depends on the spatial size, so the pass runs at the smallest size the depth
    network takes (any multiple of 16): at 320x192 an eager pass took 55 s with oneDNN on an
    AVX2-only CPU (its eager convolutions are slow there) and 1.3 s without.
    """
    stack = tf.zeros([1, 16, 16, 3 * self.seq_length])
    self.depth_net(stack[..., :3], training=False)
    self.egomotion_net(stack, training=False)

  def call(self, image_stack: tf.Tensor, training: bool = False) -> ModelOutput:
    frames = split_frames(image_stack, self.seq_length)
    disparities = [self.depth_net(frame, training=training) for frame in frames]
    egomotion = self.egomotion_net(image_stack, training=training)
    return ModelOutput(disparities=disparities, egomotion=egomotion)

  def predict_depth(self, image: tf.Tensor, training: bool = False) -> tf.Tensor:
    """Full-resolution depth of single frames: float32 [B, H, W, 1] = 1 / disparity."""
    return 1.0 / self.depth_net(image, training=training)[0]

  def weight_decay_loss(self) -> tf.Tensor:
    """WEIGHT_REG * sum of squared conv weights (slim's l2_regularizer: 0.5 * scale * sum w^2)."""
    scale = self.experiment.model.weight_decay
    kernels = [v for v in self.trainable_variables if v.path.endswith('kernel')]
    return tf.add_n([0.5 * scale * tf.reduce_sum(tf.square(tf.cast(k, tf.float32)))
                     for k in kernels])

  def compute_losses(self, batch: Dict[str, tf.Tensor],
                     training: bool = True) -> total_loss.LossOutput:
    """Forward pass and every loss term on one reader batch."""
    outputs = self(batch['image_stack'], training=training)
    egomotion = outputs.egomotion
    if self.experiment.loss.translation_direction == 'estimated' and 'translation_prior' in batch:
      if self.experiment.loss.translation_length == 'estimated' and 'translation_length' in batch:
        egomotion = translation_prior.with_estimated_translations(
            egomotion, batch['translation_prior'], batch['translation_length'])
      else:
        egomotion = translation_prior.with_estimated_directions(egomotion,
                                                                batch['translation_prior'])
    losses = total_loss.compute_losses(
        batch['image_stack'], outputs.disparities, egomotion, batch['intrinsics'],
        batch['intrinsics_inv'], self.experiment.loss,
        legacy_mode=self.experiment.model.legacy_mode)
    weight = self.experiment.loss.translation_prior_weight
    if weight > 0 and 'translation_prior' in batch:
      prior = translation_prior.translation_prior_loss(outputs.egomotion,
                                                       batch['translation_prior'])
      losses = losses._replace(total=losses.total + weight * prior,
                               terms={**losses.terms, 'translation_prior': prior})
    return losses, outputs

  def compute_gradients(self, batch: Dict[str, tf.Tensor], num_replicas: int = 1):
    """The forward pass, every loss term and the gradients of the objective; applies nothing.

    Args:
      batch: one reader batch (under tf.distribute: this replica's).
      num_replicas: replicas in sync. The gradients are those of objective / num_replicas, so
        that the optimizer's sum over the replicas (Keras all-reduces with SUM) is the gradient
        of the mean objective; the returned terms are this replica's, unscaled.

    Returns:
      (terms, maps, outputs, gradients, gradients_finite, terms_finite): terms {'total',
      unweighted terms...} (scalars), the diagnostic maps, the ModelOutput, one gradient per
      trainable variable, bool [len(trainable_variables)] (per variable whether its gradient is
      all finite) and a bool scalar (whether every term is finite).
    """
    with tf.GradientTape() as tape:
      losses, outputs = self.compute_losses(batch, training=True)
      objective = losses.total
      if self.experiment.loss.apply_weight_decay:
        objective = objective + self.weight_decay_loss()
      scaled = objective / num_replicas if num_replicas > 1 else objective
    gradients = tape.gradient(scaled, self.trainable_variables)
    terms = {'total': objective, **losses.terms}
    # One reduction per gradient (as Keras' LossScaleOptimizer); the terms are scalars.
    gradients_finite = tf.stack([tf.reduce_all(tf.math.is_finite(g)) for g in gradients])
    terms_finite = tf.reduce_all(tf.stack([tf.reduce_all(tf.math.is_finite(t))
                                           for t in terms.values()]))
    return terms, losses.maps, outputs, gradients, gradients_finite, terms_finite

  def train_step(self, batch: Dict[str, tf.Tensor]):
    """One optimisation step on one device, applied only when every term and gradient is finite.

    (distribute.make_train_step runs compute_gradients per replica under a strategy.)

    Returns:
      (terms, maps, outputs, gradients_finite): as compute_gradients. When a term or a gradient
      is NaN or Inf the optimizer is not applied at all (weights, Adam's moments and its step
      count stay as they were); the caller raises (train_lib.train).
    """
    terms, maps, outputs, gradients, gradients_finite, terms_finite = (
        self.compute_gradients(batch))

    def apply():
      self.optimizer.apply(gradients, self.trainable_variables)
      return tf.constant(True)

    tf.cond(tf.logical_and(terms_finite, tf.reduce_all(gradients_finite)), apply,
            lambda: tf.constant(False))
    self.loss_tracker.update_state(terms['total'])
    return terms, maps, outputs, gradients_finite

  def test_step(self, batch: Dict[str, tf.Tensor]):
    losses, _ = self.compute_losses(batch, training=False)
    return {'total': losses.total, **losses.terms}

  @property
  def metrics(self):
    return [self.loss_tracker]


def make_optimizer(train: config_lib.TrainConfig,
                   total_steps: int = 0) -> keras.optimizers.Optimizer:
  """Adam (FusedAdam, below) with TF1's epsilon 1e-8 (Keras' default is 1e-7; spec section 9.6).

  The same "epsilon hat" update as TF1's AdamOptimizer:
  lr_t = lr * sqrt(1 - b2^t) / (1 - b1^t); w -= lr_t * m / (sqrt(v) + eps).
  With train.learning_rate_decay='cosine', lr at step t (the optimizer's iteration count, which
  checkpoints keep, so a resumed run continues the schedule) is
  learning_rate * 0.5 * (1 + cos(pi * min(t, total_steps) / total_steps)).
  """
  learning_rate = train.learning_rate
  if train.learning_rate_decay == 'cosine':
    if total_steps < 1:
      raise ValueError(f'learning_rate_decay=cosine needs the run\'s step count, got {total_steps}')
    learning_rate = keras.optimizers.schedules.CosineDecay(train.learning_rate, total_steps)
  return FusedAdam(learning_rate=learning_rate, beta_1=train.beta1, beta_2=train.beta2,
                   epsilon=train.adam_epsilon)


def _tf_variable(variable):
  """The tf.Variable behind a Keras variable (a tf.Variable stays itself)."""
  return variable.value if isinstance(variable, keras.Variable) else variable


class FusedAdam(keras.optimizers.Adam):
  """Keras' Adam whose per-variable update is TensorFlow's fused ApplyAdam kernel.

  The kernel is what TF1's AdamOptimizer (the original vid2depth's) runs, with the same
  arithmetic as Keras' update_step: m += (g - m)(1 - b1); v += (g^2 - v)(1 - b2);
  w -= lr_t m / (sqrt(v) + eps), lr_t = lr sqrt(1 - b2^t) / (1 - b1^t). One kernel pass over
  each variable instead of about ten element-wise ops (80 variables): the train step's trace at
  64x32 took 9.7 s instead of 14.2 s (README, Benchmarks). The variables, their names and
  checkpoints are Keras Adam's. AMSGrad and sparse gradients keep Keras' update.
  """

  def __init__(self, *args, name: str = 'adam', **kwargs):
    super().__init__(*args, name=name, **kwargs)  # Keras Adam's variable paths (adam/...)

  def update_step(self, gradient, variable, learning_rate):
    if self.amsgrad or isinstance(gradient, tf.IndexedSlices):
      return super().update_step(gradient, variable, learning_rate)
    dtype = variable.dtype
    step = tf.cast(self.iterations + 1, dtype)
    beta_1 = tf.cast(self.beta_1, dtype)
    beta_2 = tf.cast(self.beta_2, dtype)
    index = self._get_variable_index(variable)
    return tf.raw_ops.ResourceApplyAdam(
        var=variable.handle, m=_tf_variable(self._momentums[index]).handle,
        v=_tf_variable(self._velocities[index]).handle, beta1_power=tf.pow(beta_1, step),
        beta2_power=tf.pow(beta_2, step), lr=tf.cast(learning_rate, dtype), beta1=beta_1,
        beta2=beta_2, epsilon=tf.cast(self.epsilon, dtype), grad=tf.cast(gradient, dtype))


def batch_norm_layers(module) -> List[keras.layers.BatchNormalization]:
  return [layer for layer in module._flatten_layers(include_self=False, recursive=True)  # pylint: disable=protected-access
          if isinstance(layer, keras.layers.BatchNormalization)]


def recalibrate_batch_norm(model: Vid2DepthModel, batches, num_batches: int,
                           log_fn=None) -> int:
  """Recomputes every batch-norm moving statistic as the plain average over training batches.

  With decay 0.999 the moving averages need thousands of steps to forget their initial values
  (mean 0, variance 1), so a short run evaluated in inference mode sees statistics unlike its
  training-mode ones. This runs both networks in training mode exactly as a train step calls
  them (the depth net once per frame), with each layer's momentum set to 1 - 1/k on its k-th
  update, so that after n updates the moving statistic is the mean of the n batch statistics.
  No weights change.

  Args:
    model: a built Vid2DepthModel.
    batches: an iterator of reader batches (dicts with 'image_stack').
    num_batches: how many batches to average over.
    log_fn: optional callable(str) for progress.

  Returns:
    The number of batches used.
  """
  layers = batch_norm_layers(model.depth_net) + batch_norm_layers(model.egomotion_net)
  saved = [layer.momentum for layer in layers]
  depth_updates = 0
  used = 0
  try:
    for used in range(1, num_batches + 1):
      batch = next(batches)
      for frame in split_frames(batch['image_stack'], model.seq_length):
        depth_updates += 1
        for layer in batch_norm_layers(model.depth_net):
          layer.momentum = 1.0 - 1.0 / depth_updates
        model.depth_net(frame, training=True)
      for layer in batch_norm_layers(model.egomotion_net):
        layer.momentum = 1.0 - 1.0 / used
      model.egomotion_net(batch['image_stack'], training=True)
      if log_fn and (used % 10 == 0 or used == num_batches):
        log_fn(f'batch-norm recalibration: {used}/{num_batches} batches')
  except StopIteration:
    used -= 1
  finally:
    for layer, momentum in zip(layers, saved):
      layer.momentum = momentum
  return used


def train_inference_gap(model: Vid2DepthModel, image: tf.Tensor) -> float:
  """Mean relative difference of full-resolution disparity, batch statistics vs moving ones.

  Runs the depth net on `image` [B, H, W, 3] in both batch-norm modes without updating any
  moving statistic (the training-mode call is made with momentum 1).
  """
  layers = batch_norm_layers(model.depth_net)
  saved = [layer.momentum for layer in layers]
  try:
    for layer in layers:
      layer.momentum = 1.0
    batch_stats = model.depth_net(image, training=True)[0]
  finally:
    for layer, momentum in zip(layers, saved):
      layer.momentum = momentum
  moving = model.depth_net(image, training=False)[0]
  return float(tf.reduce_mean(tf.abs(batch_stats - moving) / batch_stats))


def count_parameters(module) -> Dict[str, int]:
  trainable = sum(int(tf.size(v)) for v in module.trainable_variables)
  total = sum(int(tf.size(v)) for v in module.variables)
  return {'trainable': trainable, 'non_trainable': total - trainable}


def optional(value):
  return value if value else None
