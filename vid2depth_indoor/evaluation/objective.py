"""Does the training objective prefer the true depth to a constant one on a given sequence?

A check that needs no training: on RGB-D frames with ground-truth depth and poses, it evaluates
losses.total.compute_losses (the loss the model trains with, the 3D loss left out) twice per
snippet, with the ground-truth ego-motion:
  - 'true': disparities made from the ground-truth depth;
  - 'constant': one disparity everywhere (the collapse a short run tends to).
Depth and translation are only known up to one scale factor for a monocular model: both runs
scale them so that the snippet's mean disparity is D. The warps, hence the reconstruction and
SSIM terms, do not depend on D (a depth c*z with a translation c*t projects every point to the
same pixel). The smoothness term of the true disparity does: without normalisation it is
exactly linear in D (|grad(c*d)| = c*|grad d|), with smooth_normalization='mean' it does not
depend on D. So one evaluation at D = 1 gives, for every scale,
  photometric gain G = P(constant) - P(true)          (weighted reconstruction + SSIM)
  smoothness cost  S(D) = D * S1 ('none') or S1 ('mean')  (weighted smoothness of the truth)
and the objective prefers the true depth exactly where G > S(D): below the break-even mean
disparity D* = G / S1 without normalisation. A freshly initialised depth net starts near
D = min_disp + disp_scaling / 2 (sigmoid heads at 0.5): if that is above D*, a constant depth is
the better solution at the net's starting scale, and nothing in the loss pulls D down once
the depth is constant (a constant disparity has zero smoothness at every scale).

The ground truth is approximate: depth holes are inpainted (OpenCV Telea), and on data whose
depth is not registered to the colour (7-Scenes) the true depth's edges miss the image edges,
which adds to S1 and lowers G. Exactly registered data (gen_data/synthetic.py) has neither.
"""

from __future__ import annotations

import dataclasses
from typing import Callable, Dict, List, Optional, Sequence

import cv2
import numpy as np

from vid2depth_indoor import config as config_lib
from vid2depth_indoor.data import format as data_format
from vid2depth_indoor.evaluation import egomotion
from vid2depth_indoor.evaluation import egomotion_predictions

FormatError = data_format.FormatError


@dataclasses.dataclass(frozen=True)
class ObjectiveReport:
  """What objective_report measured (means over the usable snippets).

  Attributes:
    snippets: snippets evaluated.
    skipped: snippets left out (a frame without depth, pose or readable files).
    photometric_true: weighted reconstruction + SSIM with the true disparity.
    photometric_constant: the same with a constant disparity.
    smooth_unit: weighted smoothness of the true disparity at mean disparity 1 (with
      smooth_normalization='mean', its value at every scale).
    normalization: the LossConfig's smooth_normalization.
    start_disparity: the depth net's mean disparity at initialisation (measured on the
      first snippet's frames), or None when not measured.
  """
  snippets: int
  skipped: int
  photometric_true: float
  photometric_constant: float
  smooth_unit: float
  normalization: str
  start_disparity: Optional[float] = None

  @property
  def gain(self) -> float:
    """How much lower the photometric terms are with the true depth (G)."""
    return self.photometric_constant - self.photometric_true

  def smooth_cost(self, mean_disparity: float) -> float:
    """The true depth's weighted smoothness at mean disparity D (S(D))."""
    return self.smooth_unit * (mean_disparity if self.normalization == 'none' else 1.0)

  def advantage(self, mean_disparity: float) -> float:
    """Objective(constant) - objective(true) at mean disparity D; > 0: the truth is preferred."""
    return self.gain - self.smooth_cost(mean_disparity)

  @property
  def break_even(self) -> Optional[float]:
    """D* = G / S1 (normalization 'none'; the truth is preferred below it), else None."""
    if self.normalization != 'none' or self.smooth_unit <= 0:
      return None
    return max(self.gain, 0.0) / self.smooth_unit


def fill_depth_holes(depth: np.ndarray) -> np.ndarray:
  """Ground-truth depth with its holes (0) inpainted: float32 [H, W], metres, all > 0.

  Raises:
    FormatError: the map has no valid pixel.
  """
  holes = depth <= 0
  if holes.all():
    raise FormatError('depth map without a single valid pixel')
  if not holes.any():
    return depth.astype(np.float32)
  filled = cv2.inpaint(depth.astype(np.float32), holes.astype(np.uint8), 3, cv2.INPAINT_TELEA)
  # Telea can leave values near 0 inside large holes: clamp to the valid range.
  valid = depth[~holes]
  return np.clip(filled, valid.min(), valid.max()).astype(np.float32)


def _area(image: np.ndarray, width: int, height: int) -> np.ndarray:
  return cv2.resize(image, (width, height), interpolation=cv2.INTER_AREA)


def snippet_inputs(frames: Sequence, intrinsics: np.ndarray, img_width: int, img_height: int,
                   depth_scale: float, num_scales: int = config_lib.NUM_SCALES) -> Dict:
  """One snippet's inputs at the network size, scaled to mean disparity 1.

  Args:
    frames: the snippet's gen_data.common.Frame objects (rgb_file, depth_file, pose).
    intrinsics: float [3, 3] at the source resolution.
    img_width: network width W.
    img_height: network height H.
    depth_scale: depth PNG value per metre.
    num_scales: disparity scales.

  Returns:
    {'image_stack': float32 [1, H, W, 3S] in [0, 1], 'disparities': per frame, per scale
    float32 [1, H/2^s, W/2^s, 1] with mean 1 over the snippet's full-resolution maps,
    'egomotion': float32 [1, S-1, 6] (ground truth, translation scaled alike),
    'intrinsics': float32 [1, num_scales, 3, 3]}.

  Raises:
    FormatError: a frame lacks depth or pose, or a file cannot be read.
  """
  images, disparities, poses = [], [], []
  source_size = None
  for frame in frames:
    if frame.depth_file is None or frame.pose is None:
      raise FormatError(f'frame {frame.stamp}: no ground-truth '
                        f'{"depth" if frame.depth_file is None else "pose"}')
    image = data_format.read_image(frame.rgb_file)
    source_size = image.shape[1], image.shape[0]
    images.append(data_format.resize_image(image, img_width, img_height))
    depth = fill_depth_holes(data_format.read_depth_png(frame.depth_file, depth_scale))
    disparities.append(_area(1.0 / depth, img_width, img_height))
    poses.append(frame.pose)
  scale = float(np.mean(disparities))  # disparity' = disparity / scale has mean 1
  ego = egomotion.snippet_egomotion_from_poses(np.array(poses))  # [S-1, 6]
  ego[:, :3] *= scale  # depth' = depth * scale, so translations scale alike
  k = data_format.scale_intrinsics(intrinsics, img_width / source_size[0],
                                   img_height / source_size[1])
  pyramid = np.stack([data_format.scale_intrinsics(k, 2.0 ** -s, 2.0 ** -s)
                      for s in range(num_scales)])
  stack = np.concatenate(images, axis=-1).astype(np.float32) / 255.0
  return {
      'image_stack': stack[np.newaxis],
      'disparities': [[_area(d / scale, img_width >> s, img_height >> s)[np.newaxis, ..., np.newaxis]
                       .astype(np.float32) for s in range(num_scales)] for d in disparities],
      'egomotion': ego[np.newaxis].astype(np.float32),
      'intrinsics': pyramid[np.newaxis].astype(np.float32),
  }


def weighted_terms(inputs: Dict, loss: config_lib.LossConfig, constant: bool) -> Dict[str, float]:
  """compute_losses on snippet_inputs (true or constant disparity 1): weighted terms."""
  import tensorflow as tf  # pylint: disable=import-outside-toplevel
  from vid2depth_indoor.losses import total  # pylint: disable=import-outside-toplevel
  disparities = inputs['disparities']
  if constant:
    disparities = [[np.ones_like(d) for d in frame] for frame in disparities]
  intrinsics = tf.constant(inputs['intrinsics'])
  out = total.compute_losses(
      tf.constant(inputs['image_stack']), [[tf.constant(d) for d in frame] for frame in disparities],
      tf.constant(inputs['egomotion']), intrinsics, tf.linalg.inv(intrinsics),
      dataclasses.replace(loss, icp_weight=0.0))
  return {'photometric': float(loss.reconstr_weight * out.terms['reconstr']
                               + loss.ssim_weight * out.terms['ssim']),
          'smooth': float(loss.smooth_weight * out.terms['smooth'])}


def start_disparity(inputs: Dict, model: config_lib.ModelConfig, seed: int = 0) -> float:
  """Mean full-resolution disparity of a freshly initialised DepthNet on a snippet's frames
  (batch statistics, as in the first training steps)."""
  import keras  # pylint: disable=import-outside-toplevel
  from vid2depth_indoor import model as model_lib  # pylint: disable=import-outside-toplevel
  keras.utils.set_random_seed(seed)
  # The training model's own depth tower (built from the ModelConfig in one place).
  net = model_lib.Vid2DepthModel(config_lib.ExperimentConfig(model=model)).depth_net
  stack = inputs['image_stack']
  frames = np.concatenate([stack[..., 3 * i:3 * i + 3] for i in range(stack.shape[-1] // 3)])
  return float(np.mean(net(frames, training=True)[0]))


def objective_report(frames: Sequence, intrinsics: np.ndarray, loss: config_lib.LossConfig,
                     img_width: int, img_height: int, seq_length: int, stride: int,
                     depth_scale: float, max_snippets: int = 0,
                     model: Optional[config_lib.ModelConfig] = None,
                     log: Optional[Callable[[str], None]] = None) -> ObjectiveReport:
  """The check over the sequence's training snippets (targets every `stride` frames).

  Args:
    frames: the sequence's frames in order (gen_data.tum.load_tum_sequence(...).frames).
    intrinsics: float [3, 3] at the source resolution.
    loss: the loss configuration to check (its icp_weight is ignored).
    img_width: network width.
    img_height: network height.
    seq_length: frames per snippet S.
    stride: source frames between a snippet's frames (gen_data's sample_every).
    depth_scale: depth PNG value per metre.
    max_snippets: evaluate at most this many (evenly spread); 0: all.
    model: if given, also measure the depth net's starting mean disparity.
    log: optional callable(str) for progress.

  Raises:
    FormatError: no snippet could be evaluated.
  """
  config_lib.check_image_size(img_height, img_width)
  # Training snippets: every stride-th start (gen_data's targets are every stride-th frame).
  starts = list(egomotion_predictions.snippet_starts(len(frames), seq_length, stride))[::stride]
  if max_snippets and len(starts) > max_snippets:
    starts = [starts[i] for i in np.linspace(0, len(starts) - 1, max_snippets).astype(int)]
  rows: List[Dict[str, float]] = []
  skipped = 0
  start = None
  for n, first in enumerate(starts, start=1):
    snippet = [frames[i] for i in egomotion_predictions.snippet_frames(first, seq_length, stride)]
    try:
      inputs = snippet_inputs(snippet, intrinsics, img_width, img_height, depth_scale)
    except FormatError as e:
      skipped += 1
      if log:
        log(f'skipped the snippet at frame {first}: {e}')
      continue
    if model is not None and start is None:
      start = start_disparity(inputs, model)
    true = weighted_terms(inputs, loss, constant=False)
    const = weighted_terms(inputs, loss, constant=True)
    rows.append({'true': true['photometric'], 'constant': const['photometric'],
                 'smooth': true['smooth']})
    if log and (n % 10 == 0 or n == len(starts)):
      log(f'{n}/{len(starts)} snippets')
  if not rows:
    raise FormatError(f'none of the {len(starts)} snippets ({seq_length} frames {stride} apart '
                      f'in {len(frames)} frames) has depth and pose in every frame')
  return ObjectiveReport(
      snippets=len(rows), skipped=skipped,
      photometric_true=float(np.mean([r['true'] for r in rows])),
      photometric_constant=float(np.mean([r['constant'] for r in rows])),
      smooth_unit=float(np.mean([r['smooth'] for r in rows])),
      normalization=loss.smooth_normalization, start_disparity=start)
