"""An independent reference of vid2depth's TF1 networks and a writer of TF1 checkpoints.

Written from the spec (../shared/spec/vid2depth-reference.md, section 3) alone, with plain
tf.nn ops and numpy, and importing NOTHING from vid2depth_indoor: the checkpoint-import tests
compare the imported Keras networks against this forward pass, so a mistake shared by the
importer and the networks (a transposed kernel, a swapped concat, half-pixel resizes, gamma in
batch norm) cannot pass.

Conventions, as in the original:
  * every conv / deconv: SAME padding; conv -> batch norm (no gamma, epsilon 1e-3) -> ReLU;
    convs with batch norm have no bias; the heads (disp1..4, pose/pred) have a bias, no BN;
  * slim conv2d weights [kh, kw, in, out]; slim conv2d_transpose weights [kh, kw, out, in];
  * the resizes inside disp_net are TF1's legacy ones (align_corners=False, no half-pixel
    centres), implemented here in numpy.

`write_tf1_checkpoint` saves a dict of named arrays through tf.compat.v1 (graph, get_variable,
Saver), so the checkpoint has exactly the names, dtypes and layout a TF1 vid2depth run writes.
"""

import contextlib
import os
from typing import Dict, List, Mapping, Optional, Sequence, Tuple

import numpy as np
import tensorflow as tf

DEPTH_PREFIX = 'depth_prediction/depth_net/'
EGOMOTION_PREFIX = 'pose_exp_net/'
BN_EPSILON = 1e-3
DISP_SCALING = 10.0
MIN_DISP = 0.01
EGOMOTION_SCALING = 0.01

# disp_net encoder: (scope, kernel, stride, out channels), in call order (spec section 3).
DEPTH_ENCODER = (
    ('cnv1', 7, 2, 32), ('cnv1b', 7, 1, 32),
    ('cnv2', 5, 2, 64), ('cnv2b', 5, 1, 64),
    ('cnv3', 3, 2, 128), ('cnv3b', 3, 1, 128),
    ('cnv4', 3, 2, 256), ('cnv4b', 3, 1, 256),
    ('cnv5', 3, 2, 512), ('cnv5b', 3, 1, 512),
    ('cnv6', 3, 2, 512), ('cnv6b', 3, 1, 512),
    ('cnv7', 3, 2, 512), ('cnv7b', 3, 1, 512),
)
# disp_net decoder level: (deconv scope, deconv out, skip encoder layer or None, nearest-resize
# to the skip?, iconv scope, iconv out, disp head that feeds the NEXT level or None).
DEPTH_DECODER = (
    ('upcnv7', 512, 'cnv6b', True, 'icnv7', 512, None),
    ('upcnv6', 512, 'cnv5b', True, 'icnv6', 512, None),
    ('upcnv5', 256, 'cnv4b', True, 'icnv5', 256, None),
    ('upcnv4', 128, 'cnv3b', False, 'icnv4', 128, 'disp4'),
    ('upcnv3', 64, 'cnv2b', False, 'icnv3', 64, 'disp3'),
    ('upcnv2', 32, 'cnv1b', False, 'icnv2', 32, 'disp2'),
    ('upcnv1', 16, None, False, 'icnv1', 16, 'disp1'),
)
# egomotion_net: (scope, kernel, stride, out channels); then pose/pred (1x1, 6(S-1), bias).
EGOMOTION_LAYERS = (
    ('cnv1', 7, 2, 16), ('cnv2', 5, 2, 32), ('cnv3', 3, 2, 64), ('cnv4', 3, 2, 128),
    ('cnv5', 3, 2, 256), ('pose/cnv6', 3, 2, 256), ('pose/cnv7', 3, 2, 256),
)
# Head -> the input-size fraction 1/f it is bilinearly resized to for the next level's concat.
_HEAD_UPSAMPLE_TO = {'disp4': 4, 'disp3': 2, 'disp2': 1}
BN_SUFFIXES = ('BatchNorm/beta', 'BatchNorm/moving_mean', 'BatchNorm/moving_variance')


# ---------------------------------------------------------------------------------------------
# Variable names and shapes, derived from the layer tables.
# ---------------------------------------------------------------------------------------------

def _bn_layer_shapes(scope: str, kernel_shape: Tuple[int, ...], out_ch: int):
  shapes = {f'{scope}/weights': kernel_shape}
  for suffix in BN_SUFFIXES:
    shapes[f'{scope}/{suffix}'] = (out_ch,)
  return shapes


def depth_variable_shapes() -> Dict[str, Tuple[int, ...]]:
  """Full TF1 name -> shape of every disp_net variable (in channels follow the concats)."""
  shapes: Dict[str, Tuple[int, ...]] = {}
  channels = {'image': 3}
  previous = 'image'
  for scope, k, _, out_ch in DEPTH_ENCODER:
    shapes.update(_bn_layer_shapes(scope, (k, k, channels[previous], out_ch), out_ch))
    channels[scope] = out_ch
    previous = scope
  head_in = None  # The disp head of the previous level feeds this level's concat (1 channel).
  for up, up_ch, skip, _, icnv, icnv_ch, head in DEPTH_DECODER:
    # conv2d_transpose weights are [kh, kw, out, in].
    shapes.update(_bn_layer_shapes(up, (3, 3, up_ch, channels[previous]), up_ch))
    concat_ch = up_ch + (channels[skip] if skip else 0) + (1 if head_in else 0)
    shapes.update(_bn_layer_shapes(icnv, (3, 3, concat_ch, icnv_ch), icnv_ch))
    channels[icnv] = icnv_ch
    previous = icnv
    if head:
      shapes[f'{head}/weights'] = (3, 3, icnv_ch, 1)
      shapes[f'{head}/biases'] = (1,)
    head_in = head
  return {DEPTH_PREFIX + name: shape for name, shape in shapes.items()}


def egomotion_variable_shapes(seq_length: int) -> Dict[str, Tuple[int, ...]]:
  """Full TF1 name -> shape of every egomotion_net variable for S = seq_length."""
  shapes: Dict[str, Tuple[int, ...]] = {}
  in_ch = 3 * seq_length
  for scope, k, _, out_ch in EGOMOTION_LAYERS:
    shapes.update(_bn_layer_shapes(scope, (k, k, in_ch, out_ch), out_ch))
    in_ch = out_ch
  shapes['pose/pred/weights'] = (1, 1, in_ch, 6 * (seq_length - 1))
  shapes['pose/pred/biases'] = (6 * (seq_length - 1),)
  return {EGOMOTION_PREFIX + name: shape for name, shape in shapes.items()}


# ---------------------------------------------------------------------------------------------
# TF1 legacy resizes in numpy (align_corners=False, half_pixel_centers=False).
# ---------------------------------------------------------------------------------------------

def _legacy_source(out_size: int, in_size: int) -> np.ndarray:
  # TF1 computes scale = in / out in float32 and the source coordinate dst * scale, no 0.5 shift.
  scale = np.float32(in_size) / np.float32(out_size)
  return np.arange(out_size, dtype=np.float32) * scale


def resize_nearest_tf1(x: np.ndarray, out_h: int, out_w: int) -> np.ndarray:
  """TF1 resize_nearest_neighbor (legacy): src = min(floor(dst * in / out), in - 1).

  Args:
    x: [B, H, W, C].
    out_h, out_w: output size.

  Returns:
    [B, out_h, out_w, C], same dtype.
  """
  _, in_h, in_w, _ = x.shape
  ys = np.minimum(np.floor(_legacy_source(out_h, in_h)).astype(np.int64), in_h - 1)
  xs = np.minimum(np.floor(_legacy_source(out_w, in_w)).astype(np.int64), in_w - 1)
  return x[:, ys][:, :, xs]


def resize_bilinear_tf1(x: np.ndarray, out_h: int, out_w: int) -> np.ndarray:
  """TF1 resize_bilinear (legacy): from floor/ceil of src = dst * in / out, clamped to the edge.

  Args:
    x: [B, H, W, C].
    out_h, out_w: output size.

  Returns:
    [B, out_h, out_w, C], same dtype (computed in float64).
  """
  _, in_h, in_w, _ = x.shape
  dtype = x.dtype
  x = x.astype(np.float64)

  def axis(out_size, in_size):
    src = _legacy_source(out_size, in_size).astype(np.float64)
    lower = np.maximum(np.floor(src).astype(np.int64), 0)
    upper = np.minimum(np.ceil(src).astype(np.int64), in_size - 1)
    return lower, upper, src - np.floor(src)

  y0, y1, fy = axis(out_h, in_h)
  x0, x1, fx = axis(out_w, in_w)
  fx = fx[None, None, :, None]
  fy = fy[None, :, None, None]
  top = x[:, y0][:, :, x0] + (x[:, y0][:, :, x1] - x[:, y0][:, :, x0]) * fx
  bottom = x[:, y1][:, :, x0] + (x[:, y1][:, :, x1] - x[:, y1][:, :, x0]) * fx
  return (top + (bottom - top) * fy).astype(dtype)


# ---------------------------------------------------------------------------------------------
# Forward passes.
# ---------------------------------------------------------------------------------------------

def _conv_bn_relu(x, weights: Mapping[str, np.ndarray], scope: str, stride: int,
                  batch_norm: str, stats: Optional[Dict], transpose: bool = False):
  """conv (or conv2d_transpose) -> batch norm without gamma -> ReLU.

  batch_norm 'calibrate' (test set-up only) normalises with this batch's moments randomly
  perturbed by stats['rng'] and records the values used in stats[scope].
  """
  kernel = weights[scope + '/weights']
  if transpose:
    batch, h, w, _ = x.shape
    # SAME padding: a stride-2 conv2d_transpose doubles the size ([kh, kw, out, in] kernel).
    y = tf.nn.conv2d_transpose(x, kernel, output_shape=[batch, h * stride, w * stride,
                                                         kernel.shape[2]],
                               strides=stride, padding='SAME')
  else:
    y = tf.nn.conv2d(x, kernel, strides=stride, padding='SAME')
  if batch_norm == 'batch_stats':
    # slim is_training=True: moments of this batch over B, H, W (biased variance).
    mean, var = tf.nn.moments(y, axes=[0, 1, 2])
  elif batch_norm == 'calibrate':
    mean, var = (m.numpy() for m in tf.nn.moments(y, axes=[0, 1, 2]))
    rng = stats['rng']
    mean = (mean + 0.2 * np.sqrt(var) * rng.standard_normal(mean.shape)).astype(mean.dtype)
    var = (var * rng.uniform(0.7, 1.4, var.shape) + 1e-4).astype(var.dtype)
    stats[scope] = (mean, var)
  elif batch_norm == 'inference':
    mean = weights[scope + '/BatchNorm/moving_mean']
    var = weights[scope + '/BatchNorm/moving_variance']
  else:
    raise ValueError(f'batch_norm={batch_norm!r}')
  y = (y - mean) / tf.sqrt(var + BN_EPSILON) + weights[scope + '/BatchNorm/beta']
  return tf.nn.relu(y)


def _disp_head(x, weights: Mapping[str, np.ndarray], scope: str) -> np.ndarray:
  logits = tf.nn.conv2d(x, weights[scope + '/weights'], strides=1, padding='SAME')
  logits = logits + weights[scope + '/biases']
  return (tf.sigmoid(logits) * DISP_SCALING + MIN_DISP).numpy()


def _strip(weights: Mapping[str, np.ndarray], prefix: str, dtype) -> Dict[str, np.ndarray]:
  return {k[len(prefix):]: np.asarray(v, dtype) for k, v in weights.items()
          if k.startswith(prefix)}


def depth_forward(weights: Mapping[str, np.ndarray], image: np.ndarray, batch_norm: str,
                  stats: Optional[Dict] = None, dtype=np.float32) -> List[np.ndarray]:
  """vid2depth's disp_net.

  Args:
    weights: full TF1 name -> array (only names under DEPTH_PREFIX are used).
    image: float32 [B, H, W, 3] in [0, 1]; H, W divisible by 16.
    batch_norm: 'inference' (moving statistics) or 'batch_stats' (this batch's moments).
    stats: only for batch_norm='calibrate' (see calibrate_moving_statistics).
    dtype: computation dtype (float64 gives a reference free of float32 round-off).

  Returns:
    [disp1, disp2, disp3, disp4]: [B, H/2^s, W/2^s, 1] of `dtype`, s = 0..3.
  """
  w = _strip(weights, DEPTH_PREFIX, dtype)
  image = np.asarray(image, dtype)
  height, width = image.shape[1:3]
  x = tf.constant(image)
  features = {}
  for scope, _, stride, _ in DEPTH_ENCODER:
    x = _conv_bn_relu(x, w, scope, stride, batch_norm, stats)
    features[scope] = x
  disps = {}
  previous_head = None
  for up, _, skip, resize, icnv, _, head in DEPTH_DECODER:
    up_x = _conv_bn_relu(x, w, up, 2, batch_norm, stats, transpose=True)
    if skip and tuple(up_x.shape[1:3]) != tuple(features[skip].shape[1:3]):
      if not resize:
        raise ValueError(f'{up} gives {tuple(up_x.shape[1:3])} but {skip} is '
                         f'{tuple(features[skip].shape[1:3])}: H and W must divide by 16')
      up_x = tf.constant(resize_nearest_tf1(up_x.numpy(), *features[skip].shape[1:3]))
    parts = [up_x] + ([features[skip]] if skip else [])
    if previous_head:
      # The original resizes the previous head to int(H / f) x int(W / f) of the INPUT size.
      factor = _HEAD_UPSAMPLE_TO[previous_head]
      parts.append(tf.constant(resize_bilinear_tf1(disps[previous_head], int(height / factor),
                                                   int(width / factor))))
    x = _conv_bn_relu(tf.concat(parts, axis=3), w, icnv, 1, batch_norm, stats)
    if head:
      disps[head] = _disp_head(x, w, head)
    previous_head = head
  return [disps['disp1'], disps['disp2'], disps['disp3'], disps['disp4']]


def egomotion_forward(weights: Mapping[str, np.ndarray], image_stack: np.ndarray,
                      batch_norm: str, legacy_mode: bool = False,
                      stats: Optional[Dict] = None, dtype=np.float32) -> np.ndarray:
  """vid2depth's egomotion_net.

  Args:
    weights: full TF1 name -> array (only names under EGOMOTION_PREFIX are used).
    image_stack: float32 [B, H, W, 3S], frames in time order.
    batch_norm: 'inference' or 'batch_stats'.
    legacy_mode: re-order the stack to [middle, frames before, frames after] first.
    stats: only for batch_norm='calibrate' (see calibrate_moving_statistics).
    dtype: computation dtype.

  Returns:
    [B, S-1, 6] of `dtype`: [tx, ty, tz, rx, ry, rz] * 0.01.
  """
  w = _strip(weights, EGOMOTION_PREFIX, dtype)
  image_stack = np.asarray(image_stack, dtype)
  seq_length = image_stack.shape[3] // 3
  if legacy_mode:
    mid = seq_length - 1 - (seq_length - 1) // 2
    image_stack = np.concatenate([image_stack[..., 3 * mid:3 * mid + 3],
                                  image_stack[..., :3 * mid], image_stack[..., 3 * mid + 3:]],
                                 axis=3)
  x = tf.constant(image_stack)
  for scope, _, stride, _ in EGOMOTION_LAYERS:
    x = _conv_bn_relu(x, w, scope, stride, batch_norm, stats)
  pred = tf.nn.conv2d(x, w['pose/pred/weights'], strides=1, padding='SAME') + w['pose/pred/biases']
  mean = tf.reduce_mean(pred, axis=[1, 2]).numpy()  # [B, 6(S-1)]
  return EGOMOTION_SCALING * mean.reshape(-1, seq_length - 1, 6)  # [B, S-1, 6]


# ---------------------------------------------------------------------------------------------
# Random checkpoints.
# ---------------------------------------------------------------------------------------------

def random_variables(rng: np.random.Generator,
                     shapes: Mapping[str, Sequence[int]]) -> Dict[str, np.ndarray]:
  """Glorot-uniform kernels, random betas / biases, moving mean 0 and variance 1 (calibrate)."""
  values = {}
  for name, shape in shapes.items():
    if name.endswith('/weights'):
      kh, kw, a, b = shape
      limit = np.sqrt(6.0 / (kh * kw * (a + b)))
      values[name] = rng.uniform(-limit, limit, shape)
    elif name.endswith('/moving_variance'):
      values[name] = np.ones(shape)
    elif name.endswith('/moving_mean'):
      values[name] = np.zeros(shape)
    else:  # beta, biases
      values[name] = rng.normal(0.0, 0.2, shape)
  return {k: v.astype(np.float32) for k, v in values.items()}


def calibrate_moving_statistics(rng: np.random.Generator, variables: Dict[str, np.ndarray],
                                image: Optional[np.ndarray] = None,
                                image_stack: Optional[np.ndarray] = None) -> None:
  """Sets every moving mean / variance near the moments its layer sees in inference mode.

  Random moving statistics would make the inference-mode activations explode or vanish through
  the 28 layers (and saturate the sigmoids); so the forward pass runs layer by layer with
  moving statistics taken from the batch moments at that layer, randomly perturbed (mean by
  0.2 std, variance by a factor in [0.7, 1.4]) so that inference mode and batch-statistics
  mode still give clearly different outputs.

  Args:
    rng: random generator.
    variables: full TF1 name -> array; the moving statistics are replaced in place.
    image: calibration batch for the depth net [B, H, W, 3] (None: leave it).
    image_stack: calibration batch for the pose net [B, H, W, 3S] (None: leave it).
  """
  runs = []
  if image is not None:
    runs.append((DEPTH_PREFIX, lambda stats: depth_forward(variables, image, 'calibrate', stats)))
  if image_stack is not None:
    runs.append((EGOMOTION_PREFIX, lambda stats: egomotion_forward(
        variables, image_stack, 'calibrate', stats=stats)))
  for prefix, run in runs:
    stats: Dict = {'rng': rng}
    run(stats)
    del stats['rng']
    for scope, (mean, var) in stats.items():
      variables[f'{prefix}{scope}/BatchNorm/moving_mean'] = mean.astype(np.float32)
      variables[f'{prefix}{scope}/BatchNorm/moving_variance'] = var.astype(np.float32)


# ---------------------------------------------------------------------------------------------
# TF1 checkpoint writer.
# ---------------------------------------------------------------------------------------------

def write_tf1_checkpoint(directory: str, variables: Mapping[str, np.ndarray],
                         global_step: Optional[int] = 199160,
                         name: str = 'model') -> str:
  """Saves `variables` as a TF1 (tf.compat.v1.train.Saver) checkpoint.

  Each variable is created with tf.compat.v1.get_variable inside the variable scopes its name
  spells (so the saved names are exactly the keys), plus an int64 `train_op/global_step`
  counter as vid2depth's train.py saves it.

  Args:
    directory: output folder (created).
    variables: full TF1 name -> array; float arrays are saved as float32.
    global_step: the step counter's value (None: no counter, as in an inference export).
    name: checkpoint base name.

  Returns:
    The checkpoint prefix, e.g. <directory>/model-199160.
  """
  os.makedirs(directory, exist_ok=True)
  variables = dict(variables)
  if global_step is not None:
    variables['train_op/global_step'] = np.int64(global_step)
  graph = tf.compat.v1.Graph()
  with graph.as_default():
    assigns = []
    feeds = {}
    for full_name, value in sorted(variables.items()):
      value = np.asarray(value)
      if value.dtype.kind == 'f':
        value = value.astype(np.float32)
      *scopes, leaf = full_name.split('/')
      with contextlib.ExitStack() as stack:
        for scope in scopes:
          stack.enter_context(tf.compat.v1.variable_scope(scope))
        var = tf.compat.v1.get_variable(leaf, shape=value.shape, dtype=tf.as_dtype(value.dtype),
                                        initializer=tf.compat.v1.zeros_initializer())
      assert var.op.name == full_name, (var.op.name, full_name)
      placeholder = tf.compat.v1.placeholder(var.dtype.base_dtype, value.shape)
      assigns.append(tf.compat.v1.assign(var, placeholder))
      feeds[placeholder] = value
    saver = tf.compat.v1.train.Saver(max_to_keep=100)
    with tf.compat.v1.Session(graph=graph) as sess:
      sess.run(tf.compat.v1.global_variables_initializer())
      sess.run(assigns, feed_dict=feeds)
      return saver.save(sess, os.path.join(directory, name), global_step=global_step,
                        write_meta_graph=False)
