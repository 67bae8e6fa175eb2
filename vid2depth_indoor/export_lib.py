"""SavedModel export of a trained model: the `depth` and `egomotion` signatures and the config.

A SavedModel written here (INTERFACES.md, "SavedModels") has

- `depth` (also `serving_default`): input `image`, uint8 [B, H, W, 3] -> outputs `depth` and
  `disparity`, float32 [B, H, W, 1] (depth = 1 / disparity, in the model's unknown scale);
- `egomotion`: input `image_stack`, uint8 [B, H, W, 3S] (frames in time order) -> output
  `egomotion`, float32 [B, S-1, 6] ([tx, ty, tz, rx, ry, rz] of T_{k <- k+1});
- the training config as the asset `assets/config.json` (`read_config`), with its `export`
  section set to the options the SavedModel was written with;

any batch size, and only stock TensorFlow ops, so stock TensorFlow Serving loads it.

Input checks: the dtype, the rank and the channel count are part of the signatures (checked
before anything runs); the image size is checked in-graph with a message naming the expected
size (the signatures leave H and W open so that the check is not folded away).

How the networks are exported: each slim conv block (conv -> batch norm -> ReLU) is frozen into
a plain `tf.nn.conv2d` whose weights are graph constants (so oneDNN caches their reordered form;
a stride-2 transposed conv becomes an exactly equal sub-pixel conv + depth_to_space), and the
network's own `call` is traced over those frozen blocks (one architecture definition:
networks/). The weights therefore live in saved_model.pb, not in variables/. In the default
batch-norm mode 'inference' the moving statistics are folded into the conv weights and a bias
(w' = w / sqrt(var + eps), b = beta - mean / sqrt(var + eps)), which leaves conv + bias + ReLU,
the pattern oneDNN fuses. 'batch_stats' normalises with the statistics of the current batch, as
vid2depth's inference always did (spec section 7; a depth map then depends on the other images
of its batch), without ever updating the moving averages. Precision 'bfloat16' stores the conv
weights in bfloat16 and runs the convolutions in bfloat16 (AMX on recent Intel CPUs); batch
statistics, the sigmoid heads and all outputs stay float32.
"""

import dataclasses
import os
import shutil
import tempfile
from typing import Any, Callable, Dict, List, Optional

import keras
import numpy as np
import tensorflow as tf
from google.protobuf import message
from tensorflow.core.protobuf import saved_model_pb2

from vid2depth_indoor import checkpoints
from vid2depth_indoor import config as config_lib
from vid2depth_indoor import output_dirs
from vid2depth_indoor import tflite_runner
from vid2depth_indoor.networks import layers as layers_lib
from vid2depth_indoor.ops import filters

DEPTH_SIGNATURE = 'depth'
EGOMOTION_SIGNATURE = 'egomotion'
SERVING_DEFAULT = 'serving_default'
MEDIAN_OP = 'MedianFilter2D'
"""The project's native median op (ops/filters.py): the one non-stock op a pipeline may hold."""
CONFIG_ASSET = config_lib.CONFIG_FILENAME
"""The config's file name inside `<export_dir>/assets/`."""

LogFn = Callable[[str], None]


class ExportError(ValueError):
  """An export cannot be written or a SavedModel cannot be used (the message says why)."""


# ----------------------------------------------------------------------------------------------
# Input specs and checks.


def image_spec(channels: int, name: str) -> tf.TensorSpec:
  """uint8 [None, None, None, channels]: batch and size open, channels fixed (see module doc)."""
  return tf.TensorSpec([None, None, None, channels], tf.uint8, name=name)


def check_image_tensor(image: tf.Tensor, height: int, width: int, channels: int,
                       signature: str) -> tf.Tensor:
  """In-graph size check of a signature input; returns it with its static shape set.

  Args:
    image: uint8 [B, ?, ?, channels].
    height: expected H.
    width: expected W.
    channels: expected C.
    signature: the signature's name, for the message.

  Returns:
    uint8 [B, height, width, channels], the same tensor.
  """
  expected = f'uint8 [B, {height}, {width}, {channels}]'
  # The rank first: a single [H, W, C] frame does reach a loaded signature, and its H, W would
  # read as [W, C]. Counted through tf.where, whose output size depends on the data, since
  # tf.rank and tf.size of the shape are folded to the signature's static rank 4 (by the
  # tracer, then by Grappler).
  rank = tf.shape(tf.where(tf.shape(image) >= 0), out_type=tf.int32)[0]
  rank_check = tf.debugging.assert_equal(
      rank, tf.constant(4, tf.int32),
      message=(f'{signature}: image must be {expected}, rank 4; a batch axis is missing where '
               f'a single [H, W, {channels}] frame is passed: add it (image[None]). Got rank'))
  with tf.control_dependencies([rank_check]):
    size = tf.shape(tf.identity(image))[1:3]
  check = tf.debugging.assert_equal(
      size, tf.constant([height, width], tf.int32),
      message=(f'{signature}: image must be {expected} (the size the model was trained at); '
               'resize frames with vid2depth_indoor.data.format.resize_image. Got H, W ='),
      summarize=2)
  with tf.control_dependencies([check]):
    image = tf.identity(image)
  # Static shapes from here on: downstream ops (and oneDNN) see the real sizes.
  return tf.ensure_shape(image, [None, height, width, channels])


def check_image_array(image: Any, height: int, width: int, channels: int,
                      what: str = 'image') -> np.ndarray:
  """Python-side check of a batch before it is fed to a signature (one-line errors).

  Args:
    image: array-like uint8 [B, H, W, C] (a single [H, W, C] frame is refused: add the batch
      axis).
    height: expected H.
    width: expected W.
    channels: expected C.
    what: what the array is, for the message.

  Returns:
    The array as a numpy uint8 array.

  Raises:
    ExportError: wrong dtype, rank or size.
  """
  array = image.numpy() if isinstance(image, tf.Tensor) else np.asarray(image)
  problem = tflite_runner.uint8_batch_problem(array, height, width, channels, what)
  if problem:
    raise ExportError(problem)
  return array


def to_unit_float(image: tf.Tensor) -> tf.Tensor:
  """uint8 pixels -> float32 in [0, 1], the networks' input (vid2depth: convert_image_dtype)."""
  return tf.cast(image, tf.float32) * (1.0 / 255.0)


# ----------------------------------------------------------------------------------------------
# Frozen networks.


def subpixel_kernel(kernel: np.ndarray) -> np.ndarray:
  """A stride-2, 3x3, SAME conv2d_transpose kernel as a 2x2 conv kernel for depth_to_space.

  With TensorFlow's SAME padding (nothing before, one pixel after), transposed output row
  2m takes input rows m (tap 0) and m - 1 (tap 2), row 2m + 1 takes row m (tap 1); columns
  alike. So conv2d(x padded by one row/column before, k', VALID) with k'[dy, dx, in,
  (p * 2 + r) * out + c] = kernel[tap(p, dy), tap(r, dx), c, in], then depth_to_space(2), is
  exactly the transposed conv, as a plain convolution (whose weights oneDNN caches; it
  reorders a transposed conv's weights on every call).

  Args:
    kernel: [3, 3, out, in], Keras Conv2DTranspose / slim conv2d_transpose layout.

  Returns:
    [2, 2, in, 4 * out].
  """
  _, _, out_channels, in_channels = kernel.shape
  taps = {(0, 1): 0, (0, 0): 2, (1, 1): 1}  # (output phase, offset row of k') -> kernel tap
  result = np.zeros((2, 2, in_channels, 2, 2, out_channels), kernel.dtype)
  for (p, dy), a in taps.items():
    for (r, dx), b in taps.items():
      result[dy, dx, :, p, r, :] = kernel[a, b].T
  return result.reshape(2, 2, in_channels, 4 * out_channels)


class _FrozenBlock:
  """One networks.layers.ConvBlock for inference, its weights frozen into graph constants.

  Called as the block is (`block(x, training=...)`); `training` is ignored, the batch-norm mode
  having been fixed at export. Constants rather than variables: oneDNN then reorders the
  weights into its blocked layout once and caches them, instead of on every call (about half of
  the time of a 320x192 inference). A stride-2 3x3 transposed conv becomes a sub-pixel conv
  (subpixel_kernel) for the same reason.
  """

  def __init__(self, block, batch_norm: str, fold: bool, dtype: tf.DType, prefix: str):
    conv = block.conv
    if not isinstance(conv, (keras.layers.Conv2D, keras.layers.Conv2DTranspose)):
      raise ExportError(f'{prefix}: unexpected conv layer {type(conv).__name__}')
    self.transposed = isinstance(conv, keras.layers.Conv2DTranspose)
    if tuple(conv.dilation_rate) != (1, 1) or conv.padding != 'same' or \
        conv.data_format != 'channels_last' or getattr(conv, 'groups', 1) != 1:
      raise ExportError(f'{prefix}: only SAME-padded NHWC convs without dilation are exported')
    self.name = prefix
    self.strides = tuple(int(s) for s in conv.strides)
    self.relu = bool(block.relu)
    self.dtype = dtype
    kernel = np.asarray(keras.ops.convert_to_numpy(conv.kernel), np.float64)
    out_axis = 2 if self.transposed else 3  # conv [kh, kw, in, out]; transpose [kh, kw, out, in]
    channels = kernel.shape[out_axis]
    bias = None
    if conv.use_bias:
      bias = np.asarray(keras.ops.convert_to_numpy(conv.bias), np.float64)
    self.bn = None
    bn = block.bn
    if bn is not None:
      if bias is not None:
        raise ExportError(f'{prefix}: a conv bias before batch norm is not expected')
      beta = (np.asarray(keras.ops.convert_to_numpy(bn.beta), np.float64) if bn.center
              else np.zeros(channels))
      gamma = (np.asarray(keras.ops.convert_to_numpy(bn.gamma), np.float64) if bn.scale
               else np.ones(channels))
      mean = np.asarray(keras.ops.convert_to_numpy(bn.moving_mean), np.float64)
      variance = np.asarray(keras.ops.convert_to_numpy(bn.moving_variance), np.float64)
      if batch_norm == 'inference' and fold:
        # y = (conv(x, w) - mean) * s + beta with s = gamma / sqrt(var + eps) per channel
        #   = conv(x, w * s) + (beta - mean * s): exact in float64 before the cast.
        scale = gamma / np.sqrt(variance + bn.epsilon)
        shape = [1, 1, 1, 1]
        shape[out_axis] = channels
        kernel = kernel * scale.reshape(shape)
        bias = beta - mean * scale
      else:
        self.bn = dict(mode=batch_norm, epsilon=float(bn.epsilon), beta=beta.astype(np.float32),
                       gamma=gamma.astype(np.float32), mean=mean.astype(np.float32),
                       variance=variance.astype(np.float32))
    self.channels = channels
    self.subpixel = (self.transposed and self.strides == (2, 2) and
                     tuple(kernel.shape[:2]) == (3, 3))
    if self.subpixel:
      kernel = subpixel_kernel(kernel)
    self.kernel = kernel.astype(np.float32)
    self.bias = None if bias is None else bias.astype(np.float32)

  def _constant(self, value: np.ndarray, dtype: tf.DType) -> tf.Tensor:
    # Created while tracing: a Const node of the graph (not a captured tensor or variable).
    return tf.constant(value, dtype=dtype)

  def __call__(self, x: tf.Tensor, training: bool = False) -> tf.Tensor:
    del training  # Fixed at export.
    with tf.name_scope(self.name.replace('/', '_')):
      x = tf.cast(x, self.dtype)
      kernel = self._constant(self.kernel, self.dtype)
      bias = None if self.bias is None else self._constant(self.bias, self.dtype)
      if self.subpixel:
        y = tf.nn.conv2d(x, kernel, strides=1, padding=[[0, 0], [1, 0], [1, 0], [0, 0]])
        if bias is not None:
          # The 4 sub-pixel phases are 4 channel groups of `channels`: tile the bias to match.
          y = tf.nn.bias_add(y, tf.tile(bias, [4]))
        if self.bn is None and self.relu:
          y = tf.nn.relu(y)  # Commutes with depth_to_space; here oneDNN fuses it with the conv.
        y = tf.nn.depth_to_space(y, 2)  # [B, 2h, 2w, channels]
        if self.bn is not None:
          y = self._normalise(y)
          if self.relu:
            y = tf.nn.relu(y)
        return y
      if self.transposed:
        shape = tf.shape(x)
        out_shape = tf.stack([shape[0], shape[1] * self.strides[0], shape[2] * self.strides[1],
                              self.channels])
        y = tf.nn.conv2d_transpose(x, kernel, out_shape, strides=self.strides, padding='SAME')
        static = x.shape
        y = tf.ensure_shape(y, [static[0],
                                None if static[1] is None else static[1] * self.strides[0],
                                None if static[2] is None else static[2] * self.strides[1],
                                self.channels])
      else:
        y = tf.nn.conv2d(x, kernel, strides=self.strides, padding='SAME')
      if bias is not None:
        y = tf.nn.bias_add(y, bias)
      if self.bn is not None:
        y = self._normalise(y)
      if self.relu:
        y = tf.nn.relu(y)
      return y

  def _normalise(self, y: tf.Tensor) -> tf.Tensor:
    # Keras computes batch norm in float32 for bfloat16 inputs; so does this.
    bn = self.bn
    y32 = tf.cast(y, tf.float32)
    if bn['mode'] == 'batch_stats':
      mean, variance = tf.nn.moments(y32, axes=[0, 1, 2])
    else:
      mean = self._constant(bn['mean'], tf.float32)
      variance = self._constant(bn['variance'], tf.float32)
    out = tf.nn.batch_normalization(y32, mean, variance, self._constant(bn['beta'], tf.float32),
                                    self._constant(bn['gamma'], tf.float32), bn['epsilon'])
    return tf.cast(out, self.dtype)


class _FrozenNetwork:
  """Stands in for a DepthNet / EgomotionNet as `self` of its own `call`.

  The network's `call` only reads its blocks by attribute and a few plain settings, so tracing
  `type(net).call(frozen, x)` runs the network's own architecture code over the frozen blocks:
  the export cannot drift from the training network.
  """

  def __init__(self, net, batch_norm: str, fold: bool, dtype: tf.DType):
    self._call = type(net).call
    self.name = net.name
    self.compute_dtype = dtype.name
    self.blocks: Dict[str, _FrozenBlock] = {}
    for attr, value in vars(net).items():
      if isinstance(value, layers_lib.ConvBlock):
        self.blocks[attr] = _FrozenBlock(value, batch_norm, fold, dtype, f'{net.name}/{attr}')
      elif not attr.startswith('_') and isinstance(value, (bool, int, float, str)):
        setattr(self, attr, value)  # disp_scaling, seq_length, legacy_mode, ...
    if not self.blocks:
      raise ExportError(f'{net.name}: no conv blocks found to export')
    for attr, block in self.blocks.items():
      setattr(self, attr, block)
    # Helper methods the network's call uses (e.g. DepthNet._head) run with this `self`.
    for attr in dir(type(net)):
      if attr.startswith('_') and not attr.startswith('__') and attr not in vars(self):
        member = getattr(type(net), attr, None)
        if callable(member) and getattr(member, '__qualname__', '').startswith(
            type(net).__name__ + '.'):
          setattr(self, attr, member.__get__(self))

  def __call__(self, x: tf.Tensor):
    return self._call(self, x, training=False)


# ----------------------------------------------------------------------------------------------
# The exported module.


class InferenceModule(tf.Module):
  """The root object of a SavedModel of this project: the config asset and the model size.

  The signatures (build_signatures) are saved beside it, not as attributes: an attribute
  tf.function would be traced and stored a second time, doubling saved_model.pb (the weights
  are graph constants).
  """

  def __init__(self, experiment: config_lib.ExperimentConfig, config_path: str):
    super().__init__(name='vid2depth_indoor')
    data = experiment.data
    self.config_asset = tf.saved_model.Asset(config_path)
    self.img_height = tf.constant(data.img_height, tf.int32)
    self.img_width = tf.constant(data.img_width, tf.int32)
    self.seq_length = tf.constant(data.seq_length, tf.int32)


def build_signatures(model, experiment: config_lib.ExperimentConfig,
                     export: config_lib.ExportConfig) -> Dict[str, Any]:
  """{'depth', 'serving_default', 'egomotion'}: concrete functions of the frozen networks.

  With export.jit_compile the networks run in an XLA-compiled inner function; the size check
  stays outside it (XLA drops in-graph asserts).
  """
  dtype = tf.bfloat16 if export.precision == 'bfloat16' else tf.float32
  fold = export.fold_batch_norm
  depth_net = _FrozenNetwork(model.depth_net, export.batch_norm, fold, dtype)
  egomotion_net = _FrozenNetwork(model.egomotion_net, export.batch_norm, fold, dtype)
  data = experiment.data
  height, width, seq_length = data.img_height, data.img_width, data.seq_length

  def depth_core(image):
    disparity = tf.cast(depth_net(to_unit_float(image))[0], tf.float32)
    return {'depth': 1.0 / disparity, 'disparity': disparity}

  def egomotion_core(image_stack):
    return {'egomotion': tf.cast(egomotion_net(to_unit_float(image_stack)), tf.float32)}

  if export.jit_compile:
    depth_core = tf.function(depth_core, jit_compile=True, autograph=False)
    egomotion_core = tf.function(egomotion_core, jit_compile=True, autograph=False)

  @tf.function(input_signature=[image_spec(3, 'image')], autograph=False)
  def depth(image):
    return depth_core(check_image_tensor(image, height, width, 3, DEPTH_SIGNATURE))

  @tf.function(input_signature=[image_spec(3 * seq_length, 'image_stack')], autograph=False)
  def egomotion(image_stack):
    return egomotion_core(check_image_tensor(image_stack, height, width, 3 * seq_length,
                                             EGOMOTION_SIGNATURE))

  depth_concrete = depth.get_concrete_function()
  return {DEPTH_SIGNATURE: depth_concrete, SERVING_DEFAULT: depth_concrete,
          EGOMOTION_SIGNATURE: egomotion.get_concrete_function()}


def depth_function(model, export: config_lib.ExportConfig) -> Callable[[tf.Tensor], dict]:
  """The frozen depth network alone: uint8 image [B, H, W, 3] -> {'depth', 'disparity'}.

  The core of build_signatures' `depth` (same frozen blocks, no size check, no XLA), for
  callers that trace their own fixed-shape function around it (tflite_export.py).
  """
  dtype = tf.bfloat16 if export.precision == 'bfloat16' else tf.float32
  depth_net = _FrozenNetwork(model.depth_net, export.batch_norm, export.fold_batch_norm, dtype)

  def depth_core(image):
    disparity = tf.cast(depth_net(to_unit_float(image))[0], tf.float32)
    return {'depth': 1.0 / disparity, 'disparity': disparity}

  return depth_core


def check_export_options(export: config_lib.ExportConfig) -> None:
  """Refuses bfloat16 with batch statistics.

  bfloat16 is allowed where its depth stays within 1% (mean relative difference) of float32's.
  With moving statistics it does (about 0.2% at 320x192; scripts/bench_inference.py measures
  it, tests/test_export.py tests it). With batch statistics it does not: normalising bfloat16
  conv outputs by the statistics of a few deep-layer values (2x3 pixels at cnv7 for 320x192)
  amplifies their rounding, 2-6% mean relative depth difference measured.
  """
  if export.precision == 'bfloat16' and export.batch_norm == 'batch_stats':
    raise ExportError('precision=bfloat16 with batch_norm=batch_stats is refused: its depth '
                      'differs from float32 by more than 1% (batch statistics of bfloat16 '
                      'values); use --precision=float32 with --batch_norm=batch_stats')


def _prepare_export_dir(export_dir: str, overwrite: bool) -> None:
  """Raises ExportError unless export_dir is absent, empty, or (with overwrite) a SavedModel."""
  try:
    output_dirs.check_saved_model_dir(export_dir, overwrite)
  except output_dirs.OutputDirError as e:
    raise ExportError(str(e)) from None


def save_module(module: tf.Module, export_dir: str, signatures: Dict[str, Any],
                overwrite: bool = False) -> str:
  """Saves `module` with `signatures` into export_dir atomically (write aside, then rename).

  Args:
    module: the tf.Module (its Asset attributes become assets/ files).
    export_dir: target folder; must be absent, empty, or (with overwrite) a SavedModel.
    signatures: {name: tf.function or concrete function}.
    overwrite: replace an existing SavedModel.

  Returns:
    export_dir.
  """
  _prepare_export_dir(export_dir, overwrite)
  parent = os.path.dirname(os.path.abspath(export_dir))
  try:
    os.makedirs(parent, exist_ok=True)
    staging = tempfile.mkdtemp(prefix='.export-', dir=parent)
  except OSError as e:
    raise ExportError(f'--export_dir={export_dir}: cannot write in {parent} '
                      f'({output_dirs.describe_os_error(e)})') from None
  try:
    tf.saved_model.save(module, staging, signatures=signatures)
    if os.path.exists(export_dir):
      shutil.rmtree(export_dir)
    os.replace(staging, export_dir)
  except BaseException as e:
    shutil.rmtree(staging, ignore_errors=True)
    if isinstance(e, (OSError, tf.errors.ResourceExhaustedError)):  # e.g. the disk is full
      reason = (output_dirs.describe_os_error(e) if isinstance(e, OSError)
                else e.message.strip().splitlines()[0])
      raise ExportError(f'writing the SavedModel {export_dir} failed ({reason}); free space or '
                        'choose another --export_dir') from None
    raise
  return export_dir


def export_saved_model(model, experiment: config_lib.ExperimentConfig, export_dir: str,
                       batch_norm: Optional[str] = None, precision: Optional[str] = None,
                       export: Optional[config_lib.ExportConfig] = None,
                       overwrite: bool = False) -> str:
  """Writes a built (trained or imported) Vid2DepthModel as a SavedModel.

  Args:
    model: a Vid2DepthModel with `.depth_net` and `.egomotion_net` built.
    experiment: its config; stored as assets/config.json with `export` set to what was used.
    export_dir: where the SavedModel goes (absent or empty; see save_module).
    batch_norm: 'inference' or 'batch_stats'; overrides `export`.
    precision: 'float32' or 'bfloat16'; overrides `export`.
    export: the export options (default: experiment.export).
    overwrite: replace an existing SavedModel at export_dir.

  Returns:
    export_dir.

  Raises:
    ExportError: bad options or an unusable export_dir.
  """
  export = export or experiment.export
  try:
    changes = {}
    if batch_norm is not None:
      changes['batch_norm'] = batch_norm
    if precision is not None:
      changes['precision'] = precision
    export = config_lib.replace(export, **changes)
  except config_lib.ConfigError as e:
    raise ExportError(str(e)) from e
  check_export_options(export)
  _prepare_export_dir(export_dir, overwrite)
  stored = dataclasses.replace(experiment, export=export)
  with tempfile.TemporaryDirectory() as tmp:
    config_path = config_lib.save_config(stored, tmp)
    module = InferenceModule(stored, config_path)
    signatures = build_signatures(model, stored, export)
    return save_module(module, export_dir, signatures, overwrite=overwrite)


def export_checkpoint(checkpoint_dir: str, export_dir: str,
                      batch_norm: Optional[str] = None, precision: Optional[str] = None,
                      fold_batch_norm: Optional[bool] = None, jit_compile: Optional[bool] = None,
                      overwrite: bool = False, log: LogFn = print) -> str:
  """A training (or imported) checkpoint directory -> a SavedModel.

  Options left as None come from the checkpoint's config.json `export` section (a trained run
  has batch_norm='inference'; an imported vid2depth checkpoint records 'batch_stats').

  Returns:
    export_dir.

  Raises:
    ExportError: no usable checkpoint, bad options, or an unusable export_dir.
  """
  _prepare_export_dir(export_dir, overwrite)
  model, experiment, export, path = load_checkpoint(
      checkpoint_dir, batch_norm=batch_norm, precision=precision,
      fold_batch_norm=fold_batch_norm, jit_compile=jit_compile)
  log(f'exporting {path} ({experiment.data.img_width}x{experiment.data.img_height}, '
      f'seq_length {experiment.data.seq_length}) with batch_norm={export.batch_norm}, '
      f'precision={export.precision}, fold_batch_norm={export.fold_batch_norm}, '
      f'jit_compile={export.jit_compile}')
  return export_saved_model(model, experiment, export_dir, export=export, overwrite=overwrite)


def load_checkpoint(checkpoint_dir: str, log: Optional[Callable[[str], None]] = None,
                    **options) -> tuple:
  """(model, experiment, export options, checkpoint path) of a checkpoint directory.

  Options left as None (batch_norm, precision, fold_batch_norm, jit_compile) come from the
  checkpoint's config.json `export` section. The config is checkpoints.checkpoint_experiment's
  (config.json checked against the config stored in the checkpoint, or the stored one where
  config.json is missing); `log` gets its notes.

  Raises:
    ExportError: no usable checkpoint or config, a config.json that disagrees with the
      checkpoint, or bad options.
  """
  try:
    model, experiment, path = checkpoints.load_trained_model(checkpoint_dir, log=log)
  except checkpoints.TrainingError as e:  # The same class as train_lib.TrainingError.
    raise ExportError(str(e)) from e
  bad = checkpoints.first_non_finite_variable(model.variables)
  if bad is not None:  # A diverged run: its depth would be NaN for every pixel.
    state = tf.train.get_checkpoint_state(checkpoint_dir)
    earlier = [p for p in (state.all_model_checkpoint_paths if state else []) if p != path]
    finite = checkpoints.last_finite_checkpoint(earlier)
    raise ExportError(f'{path}: variable {bad!r} is NaN/Inf; refusing to export it (the run '
                      'diverged); ' + (f'the last finite checkpoint is {finite}: delete the later '
                                       'ones or retrain from it' if finite else
                                       'no checkpoint there is finite: retrain'))
  changes = {k: v for k, v in options.items() if v is not None}
  try:
    export = config_lib.replace(experiment.export, **changes)
  except config_lib.ConfigError as e:
    raise ExportError(str(e)) from e
  return model, experiment, export, path


# ----------------------------------------------------------------------------------------------
# Reading SavedModels back.


def _saved_model_proto(export_dir: str):
  proto = saved_model_pb2.SavedModel()
  with open(os.path.join(export_dir, 'saved_model.pb'), 'rb') as f:
    proto.ParseFromString(f.read())
  return proto


def root_asset_path(export_dir: str, attribute: str) -> Optional[str]:
  """The file of the Asset stored as `root.<attribute>`, read from saved_model.pb, or None.

  Read through the object graph rather than by file name: a pipeline SavedModel also holds its
  members' config.json assets, and TensorFlow renames clashing asset files.
  """
  meta_graph = _saved_model_proto(export_dir).meta_graphs[0]
  nodes = meta_graph.object_graph_def.nodes
  for child in nodes[0].children:
    if child.local_name == attribute:
      node = nodes[child.node_id]
      if node.WhichOneof('kind') != 'asset':
        return None
      filename = meta_graph.asset_file_def[node.asset.asset_file_def_index].filename
      return os.path.join(export_dir, 'assets', filename)
  return None


def config_path(export_dir: str) -> str:
  """assets/<file> of the SavedModel's own config asset (normally assets/config.json)."""
  path = root_asset_path(export_dir, 'config_asset')
  if path is None:
    raise ExportError(f'{export_dir}: this SavedModel has no config asset; was it written by '
                      'vid2depth_indoor (export.py or elwf_inference.py --export_dir)?')
  return path


def read_config(export_dir: str) -> config_lib.ExperimentConfig:
  """The config a SavedModel was exported with (its assets/config.json), without loading it.

  Raises:
    ExportError: export_dir is not a SavedModel of this project.
  """
  if not os.path.isdir(export_dir):
    raise ExportError(f'{export_dir}: no such directory (expected a SavedModel written by '
                      'vid2depth_indoor/export.py)')
  if not os.path.exists(os.path.join(export_dir, 'saved_model.pb')):
    hint = (' (it holds a config.json: a checkpoint directory? export it with '
            'vid2depth_indoor/export.py first)' if os.path.exists(
                os.path.join(export_dir, config_lib.CONFIG_FILENAME)) else '')
    raise ExportError(f'{export_dir}: not a SavedModel (no saved_model.pb){hint}')
  try:
    path = config_path(export_dir)
  except message.DecodeError as e:
    raise ExportError(f'{export_dir}/saved_model.pb is corrupt ({e}); export it again') from e
  try:
    return config_lib.load_config(path)
  except config_lib.ConfigError as e:
    raise ExportError(f'{export_dir}: not a vid2depth_indoor SavedModel ({e})') from e


def read_config_asset(loaded) -> config_lib.ExperimentConfig:
  """The config of a SavedModel already loaded with tf.saved_model.load (via its Asset)."""
  asset = getattr(loaded, 'config_asset', None)
  if asset is None:
    raise ExportError('this SavedModel has no config asset; was it written by export_lib?')
  text = tf.io.read_file(asset.asset_path).numpy().decode()
  try:
    return config_lib.ExperimentConfig.from_json(text)
  except (ValueError, TypeError) as e:
    raise ExportError(f'{asset.asset_path.numpy().decode()}: bad config asset ({e})') from e


def load_saved_model(export_dir: str):
  """tf.saved_model.load that first loads the project's filters library when it is needed.

  A SavedModel with a median filter (an ELWF pipeline from elwf_inference.py --export_dir)
  contains the native MedianFilter2D op, which TensorFlow only knows once
  vid2depth_indoor.ops.filters.load_filters_library() has run in this process.

  Raises:
    ExportError: not a SavedModel.
    OpLibraryError: the model needs the filters library and it cannot be loaded.
  """
  read_config(export_dir)  # Clear error for a wrong folder before TensorFlow's.
  if MEDIAN_OP in op_types(export_dir):
    filters.load_filters_library()
  return tf.saved_model.load(export_dir)


@dataclasses.dataclass
class LoadedModel:
  """A loaded SavedModel with its config and checked calls.

  Attributes:
    export_dir: where it was loaded from.
    module: the object tf.saved_model.load returned.
    experiment: its config asset.
  """
  export_dir: str
  module: Any
  experiment: config_lib.ExperimentConfig

  @property
  def height(self) -> int:
    return self.experiment.data.img_height

  @property
  def width(self) -> int:
    return self.experiment.data.img_width

  @property
  def seq_length(self) -> int:
    return self.experiment.data.seq_length

  @property
  def flipped(self) -> bool:
    """Trained on mirrored frames (data.flip_images): ELWF's second kind of member."""
    return self.experiment.data.flip_images

  def signature(self, name: str = DEPTH_SIGNATURE):
    try:
      return self.module.signatures[name]
    except KeyError:
      raise ExportError(f'{self.export_dir}: no {name!r} signature (has '
                        f'{sorted(self.module.signatures)})') from None

  def depth(self, image) -> Dict[str, np.ndarray]:
    """{'depth', 'disparity'}: float32 [B, H, W, 1] of uint8 image [B, H, W, 3] (checked)."""
    image = check_image_array(image, self.height, self.width, 3)
    out = self.signature(DEPTH_SIGNATURE)(image=tf.constant(image))
    return {k: v.numpy() for k, v in out.items()}

  def egomotion(self, image_stack) -> np.ndarray:
    """float32 [B, S-1, 6] of uint8 image_stack [B, H, W, 3S] (checked)."""
    image_stack = check_image_array(image_stack, self.height, self.width, 3 * self.seq_length,
                                    'image_stack')
    out = self.signature(EGOMOTION_SIGNATURE)(image_stack=tf.constant(image_stack))
    return out['egomotion'].numpy()


def load(export_dir: str) -> LoadedModel:
  """Loads a SavedModel of this project (see load_saved_model) with its config."""
  experiment = read_config(export_dir)
  return LoadedModel(export_dir=export_dir, module=load_saved_model(export_dir),
                     experiment=experiment)


def describe_signatures(export_dir: str) -> Dict[str, Dict[str, Any]]:
  """The signatures as saved_model_cli lists them, read from saved_model.pb (no TF graph run).

  Returns:
    {signature: {'inputs': {name: (dtype, shape)}, 'outputs': {name: (dtype, shape)}}}, shapes
    with -1 for unknown dimensions.
  """
  proto = _saved_model_proto(export_dir)
  result = {}
  for name, sig in proto.meta_graphs[0].signature_def.items():
    if name.startswith('__'):
      continue  # __saved_model_init_op: TensorFlow's, not ours.

    def tensors(infos):
      return {k: (tf.dtypes.as_dtype(v.dtype).name,
                  tuple(-1 if d.size < 0 else d.size for d in v.tensor_shape.dim))
              for k, v in infos.items()}
    result[name] = {'inputs': tensors(sig.inputs), 'outputs': tensors(sig.outputs)}
  return result


def op_types(export_dir: str) -> List[str]:
  """Every op type in a SavedModel's graph and function library (sorted, unique)."""
  graph = _saved_model_proto(export_dir).meta_graphs[0].graph_def
  ops = {node.op for node in graph.node}
  for function in graph.library.function:
    ops.update(node.op for node in function.node_def)
  return sorted(ops)
