"""The only home of vid2depth_indoor's defaults.

Every program's absl flags take their defaults from the fields below, one function per program
turns its flags into an `ExperimentConfig`, and that config is written as JSON beside every
checkpoint and into every SavedModel's assets. Library code takes configs (or plain arguments),
never flags.

The defaults are the paper's (Feng et al., "Unsupervised Monocular Depth Prediction for Indoor
Continuous Video Streams") where it states them, and the original vid2depth code's otherwise
(../shared/spec/vid2depth-reference.md); INTERFACES.md fixes the ones every part relies on.
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
from typing import Any, Mapping, Optional, Tuple

NUM_SCALES = 4
"""Disparity scales of the depth network (vid2depth's NUM_SCALES)."""

TRANSLATION_DIRECTIONS = ('network', 'estimated')
TRANSLATION_LENGTHS = ('network', 'estimated')
LOSS_MODES = ('paper', 'vid2depth')
SMOOTH_NORMALIZATIONS = ('none', 'mean')
WARP_PADDINGS = ('zeros', 'border')
DISP_NORMALIZATIONS = ('none', 'mean')
DISP_ACTIVATIONS = ('sigmoid', 'centered_sigmoid')
LEARNING_RATE_DECAYS = ('none', 'cosine')
PRECISIONS = ('float32', 'mixed_bfloat16')
BATCH_NORM_MODES = ('inference', 'batch_stats')
EXPORT_PRECISIONS = ('float32', 'bfloat16')
DISTRIBUTION_STRATEGIES = ('default', 'mirrored', 'multi_worker_mirrored')
CONV_BACKWARD_MODES = ('auto', 'native')
# Sets TrainConfig.conv_backward's default (and so --conv_backward's) where it is set.
CONV_BACKWARD_ENV = 'VID2DEPTH_CONV_BACKWARD'


class ConfigError(ValueError):
  """A configuration value is out of range or inconsistent (the message says which and why)."""


def _check(condition: bool, message: str) -> None:
  if not condition:
    raise ConfigError(message)


def _finite(*values) -> bool:
  """True when every value is a finite number (NaN and +-Inf pass no range check here)."""
  return all(math.isfinite(v) for v in values)


def _check_choice(name: str, value: str, choices: Tuple[str, ...]) -> None:
  _check(value in choices, f'{name}={value!r} is not one of {", ".join(choices)}')


def check_image_size(img_height: int, img_width: int, num_scales: int = NUM_SCALES) -> None:
  """Raises ConfigError unless the depth network accepts an H x W input.

  With SAME padding the up4..up1 concatenations of disp_net have no resize, so H and W must be
  divisible by 16 (2**num_scales); 320x192, 416x128 and 160x96 qualify (spec section 3).
  """
  step = 2 ** num_scales
  _check(img_height > 0 and img_width > 0, f'image size {img_width}x{img_height} must be positive')
  _check(img_height % step == 0 and img_width % step == 0,
         f'image size {img_width}x{img_height} (WxH) is not supported: the depth network needs '
         f'width and height divisible by {step} (e.g. 320x192, 416x128, 160x96)')


def middle_frame_index(seq_length: int) -> int:
  """Index of a snippet's target frame: S-1-floor((S-1)/2) (vid2depth's util.get_seq_middle).

  S=2 -> 1, S=3 -> 1, S=5 -> 2. Shared by the ego-motion net's legacy ordering and the loss.
  """
  return seq_length - 1 - (seq_length - 1) // 2


@dataclasses.dataclass(frozen=True)
class DataConfig:
  """What the reader reads and how it augments it.

  Attributes:
    data_dir: gen_data output folder (holds train.txt and the snippet strips).
    img_height: network input height H; the strips must already have it.
    img_width: network input width W (one frame; a strip is seq_length * W wide).
    seq_length: frames per snippet S (target in the middle).
    batch_size: snippets per training batch B.
    flip_images: mirror every frame of a snippet horizontally, with the intrinsics mirrored
      (x -> W-1-x, cx -> W-1-cx); trains the ELWF's second model.
    augment: vid2depth's colour and random scale/crop augmentation (always on in the original).
    shuffle_buffer: tf.data shuffle buffer (vid2depth: min_after_dequeue 2000).
    num_parallel_calls: parallel decode calls; 0 means tf.data.AUTOTUNE.
    seed: seed of the file shuffle and the augmentation draws.
  """
  data_dir: str = ''
  img_height: int = 192
  img_width: int = 320
  seq_length: int = 3
  batch_size: int = 4
  flip_images: bool = False
  augment: bool = True
  shuffle_buffer: int = 2000
  num_parallel_calls: int = 0
  seed: int = 8964

  def __post_init__(self):
    _check(self.seq_length >= 2, f'seq_length={self.seq_length} must be at least 2')
    _check(self.batch_size >= 1, f'batch_size={self.batch_size} must be at least 1')
    _check(self.shuffle_buffer >= 1, f'shuffle_buffer={self.shuffle_buffer} must be at least 1')
    _check(self.num_parallel_calls >= 0,
           f'num_parallel_calls={self.num_parallel_calls} must be >= 0 (0: tf.data.AUTOTUNE)')
    check_image_size(self.img_height, self.img_width)


CAMERAS = ('freiburg1', 'freiburg2', 'freiburg3')
TEST_SPLITS = ('interleaved', 'block')
DATASET_NAMES = ('tum', 'video')

SYNTHETIC_HELD_OUT_SEED = 90210
"""The ONE synthetic scene seed kept out of development (gen_data/synthetic.py: HELD_OUT_SEED).

Develop, tune and train on any other seed; render this one only to check that a trained model
generalises to an unseen layout. Never tune anything on it.
"""


@dataclasses.dataclass(frozen=True)
class GenDataConfig:
  """gen_data: a TUM RGB-D sequence or a video into vid2depth snippets (INTERFACES.md).

  Attributes:
    dataset_name: 'tum' (a TUM RGB-D sequence folder, also what synthetic.py writes) or 'video'
      (a video file or a folder of images).
    dataset_dir: the source: a TUM sequence folder, a video file or an image folder; several,
      comma-separated, are each cut into snippets on their own (none across two), into one
      train.txt and a test.txt with one block per sequence (INTERFACES.md).
    data_dir: output folder (snippet strips, train.txt, test.txt).
    seq_length: frames per snippet S (target in the middle).
    img_height: output frame height.
    img_width: output frame width (a strip is seq_length * img_width wide).
    sample_every: training frames are those with index % sample_every == 0 (the paper: 5).
    num_threads: worker processes; 0 means the CPU count.
    test_split: 'interleaved' (every frame that is not a training frame; the paper's) or
      'block' (the last test_fraction of the sequence; no training snippet uses a frame there).
    test_fraction: share of the sequence that --test_split=block holds out at its end.
    max_difference: seconds; rgb/depth association and ground-truth pose look-up window (TUM).
    val_fraction: share of snippets written to val.txt instead of train.txt (0: no val.txt).
    val_seed: NumPy seed of the val draw (vid2depth's 8964), reproducible here.
    camera: TUM camera preset of the 640x480 intrinsics (freiburg1, freiburg2, freiburg3).
    intrinsics: 'fx,fy,cx,cy' at source resolution; overrides camera (required for video).
    undistort: undistort freiburg1/2 frames with TUM's published coefficients before resizing
      (off: frames are used as recorded, as vid2depth does; freiburg3 has no distortion).
    depth_scale: depth PNG value per metre (TUM 5000; OpenNI millimetres 1000).
    static_min_translation: metres; skip snippets whose ground-truth camera moves less than this
      between their first and last frame (0: off, the default).
    depth_dir: video only: folder of 16-bit depth PNGs matching the frames (makes the test set
      evaluable).
    video_fps: video only: frame rate for timestamps (0: the file's, else 30).
    snippet_stride: N, or a comma list of them ('1,2'): a snippet is seq_length training frames
      N training frames apart (N * sample_every source frames), one per possible start; a list
      takes the union (a snippet of stride N > 1 is named `<target stamp>_s<N>`). '1' is
      vid2depth's consecutive training frames. Training and test frames do not change.
    rectify: weak rectification (Bian et al. 2020): 'none' (strips as recorded), 'groundtruth'
      (each non-middle frame warped by K R K^-1 to remove its rotation relative to the middle
      frame, R from groundtruth.txt) or 'estimated' (R from the two images: SIFT, essential
      matrix); the removed rotations are written beside the strips (`<frame_id>_rot.txt`).
    jpeg_quality: JPEG quality of the strips, 1-100. 75 is PIL's default, what the original's
      scipy.misc.imsave wrote; at small sizes its 8x8-block artefacts differ from frame to
      frame and raise the photometric loss floor (a third on TUM fr1/xyz at 160x96 under the
      true motion, docs/results.md); 95 keeps most of the image for about twice the bytes.
    overwrite: a --data_dir holding gen_data output made with other settings (its gen_data.json)
      is refused unless this is set; then gen_data's own files there (those gen_data.files
      lists: lists, strips, video test frames; and the records) are deleted first, and only
      from a folder that holds nothing else (other files are refused, never deleted). Same
      settings: rewritten.
  """
  dataset_name: str = 'tum'
  dataset_dir: str = ''
  data_dir: str = ''
  seq_length: int = DataConfig.seq_length
  img_height: int = DataConfig.img_height
  img_width: int = DataConfig.img_width
  sample_every: int = 5
  num_threads: int = 0
  test_split: str = 'interleaved'
  test_fraction: float = 0.2
  max_difference: float = 0.02
  val_fraction: float = 0.0
  val_seed: int = 8964
  camera: str = 'freiburg3'
  intrinsics: str = ''
  undistort: bool = False
  depth_scale: float = 5000.0
  static_min_translation: float = 0.0
  depth_dir: str = ''
  video_fps: float = 0.0
  snippet_stride: str = '1'
  rectify: str = 'none'
  jpeg_quality: int = 75  # data_format.JPEG_QUALITY
  overwrite: bool = False

  RECTIFY_MODES = ('none', 'estimated', 'groundtruth')  # No annotation: a constant, not a field.

  def snippet_strides(self) -> Tuple[int, ...]:
    """snippet_stride parsed: the distinct strides N >= 1 in the order given.

    Raises:
      ConfigError: an empty list, a value that is not a positive integer, or a repeat.
    """
    text = str(self.snippet_stride).strip()
    fix = 'pass positive integers, e.g. --snippet_stride=1 or --snippet_stride=1,2'
    try:
      strides = tuple(int(v) for v in text.split(','))
    except ValueError:
      raise ConfigError(f'snippet_stride={text!r} is not an integer or a comma list of '
                        f'integers; {fix}') from None
    _check(all(n >= 1 for n in strides), f'snippet_stride={text!r} must be >= 1; {fix}')
    _check(len(set(strides)) == len(strides), f'snippet_stride={text!r} repeats a stride; {fix}')
    return strides

  def dataset_dirs(self) -> Tuple[str, ...]:
    """dataset_dir split at commas (empty parts dropped)."""
    return tuple(d.strip() for d in self.dataset_dir.split(',') if d.strip())

  def __post_init__(self):
    _check_choice('dataset_name', self.dataset_name, DATASET_NAMES)
    _check_choice('test_split', self.test_split, TEST_SPLITS)
    _check_choice('camera', self.camera, CAMERAS)
    _check(self.seq_length >= 2, f'seq_length={self.seq_length} must be at least 2')
    _check(self.sample_every >= 1, f'sample_every={self.sample_every} must be at least 1')
    _check(self.num_threads >= 0, f'num_threads={self.num_threads} must be >= 0')
    _check(self.img_height > 0 and self.img_width > 0,
           f'image size {self.img_width}x{self.img_height} must be positive')
    _check(0.0 < self.test_fraction < 1.0, f'test_fraction={self.test_fraction} must be in (0, 1)')
    _check(self.max_difference > 0 and _finite(self.max_difference),
           f'max_difference={self.max_difference} must be > 0 (and finite)')
    _check(0.0 <= self.val_fraction < 1.0, f'val_fraction={self.val_fraction} must be in [0, 1)')
    _check(self.depth_scale > 0 and _finite(self.depth_scale),
           f'depth_scale={self.depth_scale} must be > 0 (and finite)')
    _check(self.static_min_translation >= 0,
           f'static_min_translation={self.static_min_translation} must be >= 0')
    _check(self.video_fps >= 0 and _finite(self.video_fps),
           f'video_fps={self.video_fps} must be >= 0 (and finite)')
    self.snippet_strides()
    _check_choice('rectify', self.rectify, self.RECTIFY_MODES)
    _check(1 <= self.jpeg_quality <= 100,
           f'jpeg_quality={self.jpeg_quality} must be in 1..100 (75: the original\'s; 95: finer)')


MAX_SYNTHETIC_POSES = 1e7  # groundtruth.txt lines of one rendered sequence (about 0.6 GB)


@dataclasses.dataclass(frozen=True)
class SyntheticConfig:
  """gen_data/synthetic.py: a rendered indoor RGB-D sequence in the TUM layout.

  Attributes:
    output_dir: the sequence folder to write (rgb/, depth/, rgb.txt, depth.txt, groundtruth.txt).
    num_frames: colour (and depth) frames.
    seed: scene layout, textures, trajectory and noise (SYNTHETIC_HELD_OUT_SEED is held out).
    width: image width; the freiburg3 intrinsics are scaled from 640x480.
    height: image height.
    fps: camera frame rate (TUM: 30).
    groundtruth_rate: ground-truth poses per second (TUM mocap: 100).
    speed: mean camera speed in metres per second (a walking hand-held camera).
    num_workers: render processes; 0 means the CPU count.
  """
  output_dir: str = ''
  num_frames: int = 300
  seed: int = 0
  width: int = 640
  height: int = 480
  fps: float = 30.0
  groundtruth_rate: float = 100.0
  speed: float = 0.4
  num_workers: int = 0

  def __post_init__(self):
    _check(self.num_frames >= 1, f'num_frames={self.num_frames} must be at least 1')
    _check(self.width >= 16 and self.height >= 16,
           f'image size {self.width}x{self.height} must be at least 16x16')
    _check(self.seed >= 0, f'seed={self.seed} must be >= 0')
    _check(self.fps > 0 and self.groundtruth_rate > 0 and _finite(self.fps, self.groundtruth_rate),
           f'fps={self.fps} and groundtruth_rate={self.groundtruth_rate} must be > 0 (and finite)')
    _check(self.speed > 0 and _finite(self.speed), f'speed={self.speed} must be > 0 (and finite)')
    _check(self.num_workers >= 0, f'num_workers={self.num_workers} must be >= 0')
    # The ground truth covers the whole sequence at groundtruth_rate: a tiny fps makes it long.
    poses = self.num_frames / self.fps * self.groundtruth_rate
    _check(poses <= MAX_SYNTHETIC_POSES,
           f'num_frames={self.num_frames} at fps={self.fps} last {self.num_frames / self.fps:.3g} '
           f's: {poses:.3g} ground-truth poses at groundtruth_rate={self.groundtruth_rate} (at '
           f'most {MAX_SYNTHETIC_POSES:.0e}); raise fps or lower num_frames')


@dataclasses.dataclass(frozen=True)
class ModelConfig:
  """The two networks (vid2depth's nets.py; spec section 3).

  Attributes:
    legacy_mode: SfMLearner-compatible ego-motion ordering (middle frame first; spec section 5).
    precision: 'float32', or 'mixed_bfloat16' to run only the networks in bfloat16 (geometry,
      sampling, losses and ICP inputs stay float32: bfloat16 resolves pixel coordinates near 300
      only to 2 px).
    disp_scaling: sigmoid output scaling of the disparity heads (DISP_SCALING): disparity =
      disp_scaling * sigmoid + min_disp, so it also sets the starting disparity (about
      min_disp + disp_scaling / 2 at initialisation).
    min_disp: disparity offset (MIN_DISP); disparity lies in (min_disp, min_disp + disp_scaling).
    disp_activation: 'sigmoid' (the original's heads) or 'centered_sigmoid', an indoor lever:
      each head's logits minus their per-image spatial mean, then the sigmoid. With
      --disp_normalization=mean the loss does not see the disparity's overall scale, and the
      sigmoid heads drifted up against their top (5.1-10.0), which caps the contrast; centred
      logits keep each map's mean logit at 0 (its typical disparity near
      min_disp + disp_scaling / 2). (An exp head, start * exp(logits), was tried first: its
      logits span +-30 at initialisation on real frames and the first gradient was NaN.)
    egomotion_scaling: factor on the pose net's mean-pooled output (0.01 in vid2depth).
    batch_norm_decay: slim batch-norm moving-average decay (Keras momentum); a lower decay lets
      the moving averages follow the batch statistics within a short run.
    batch_norm_epsilon: slim batch-norm epsilon.
    weight_decay: L2 scale on conv weights (WEIGHT_REG). vid2depth declares it but never adds
      it to the loss; LossConfig.apply_weight_decay decides.
  """
  legacy_mode: bool = False
  precision: str = 'float32'
  disp_scaling: float = 10.0
  min_disp: float = 0.01
  disp_activation: str = 'sigmoid'
  egomotion_scaling: float = 0.01
  batch_norm_decay: float = 0.999
  batch_norm_epsilon: float = 0.001
  weight_decay: float = 0.05

  def __post_init__(self):
    _check_choice('precision', self.precision, PRECISIONS)
    _check(self.disp_scaling > 0 and self.min_disp > 0 and _finite(self.disp_scaling, self.min_disp),
           f'disp_scaling={self.disp_scaling} and min_disp={self.min_disp} must be > 0 (and '
           'finite)')
    _check(0.0 < self.batch_norm_decay < 1.0, 'batch_norm_decay must lie in (0, 1)')
    _check_choice('disp_activation', self.disp_activation, DISP_ACTIVATIONS)


@dataclasses.dataclass(frozen=True)
class LossConfig:
  """The loss terms, their weights, and the original's quirks (spec sections 5 and 9).

  Attributes:
    loss_mode: 'paper' (every scale's disparity upsampled to the input resolution; L1 and SSIM
      computed there) or 'vid2depth' (images area-downsampled to each scale, as the original).
    reconstr_weight: weight of the masked L1 reconstruction loss (paper alpha).
    ssim_weight: weight of the SSIM term (paper beta).
    smooth_weight: weight of the edge-aware disparity smoothness (paper gamma; vid2depth 0.05).
    icp_weight: weight of the 3D (ICP) loss (paper omega = 0.1; 0 by default since every step
      then runs ICP calls).
    ssim_mask_pool: 'avg' (the original: 3x3 average pool of the warp mask) or 'min' (the
      original's TODO; a deviation).
    mask_edge_rule: 'original' (all four bilinear neighbours inside, so x = W-1 is invalid) or
      'inclusive' (a coordinate on the last row/column is valid).
    inverse_motion: 'negate' (the original: the reverse pair uses the negated 6-vector, a
      first-order inverse) or 'matrix' (the exact inverse transform).
    apply_weight_decay: add ModelConfig.weight_decay * L2 to the loss (the original declares the
      regulariser but never applies it).
    icp_decomposition: 'original' (the op's Rz.Ry.Rx read-back, exact only near identity) or
      'exact' (the inverse of the Rx.Ry.Rz composition).
    smooth_normalization: 'none' (the original: smoothness of the raw disparity, so its cost
      grows with the disparity's global scale) or 'mean' (each disparity map divided by its own
      spatial mean first, as monodepth2 does: scale-invariant; a deviation).
    min_reprojection: monodepth2's per-pixel minimum reprojection (a deviation): per target
      frame and scale each pixel takes the source whose combined error reconstr_weight * L1 +
      ssim_weight * SSIM is smallest (a source that cannot see the pixel is never chosen);
      'reconstr' and 'ssim' are then that source's masked L1 and SSIM, one term per target
      instead of one per pair. A target with a single source is unchanged.
    automask: monodepth2's auto-masking of stationary pixels (a deviation): a pixel whose
      combined error against the unwarped source frame(s) is strictly smaller than its warped
      error (the selected source's with min_reprojection, else each pair's own) is left out of
      the L1 and SSIM means.
    warp_padding: 'zeros' (the original: a sample that falls outside the source image is masked
      out of the L1 and SSIM means, so a pixel can leave the loss by warping out of view, e.g.
      with a huge disparity) or 'border' (monodepth2's padding_mode='border': coordinates are
      clamped into the source image and every pixel counts; a deviation).
    disp_normalization: 'none' (the original) or 'mean', Wang et al.'s depth normalisation
      (CVPR 2018), where every disparity map, each frame and scale, is divided by its own spatial
      mean before the loss uses it (warps, smoothness, 3D loss), so the loss no longer depends
      on the disparity's overall scale and that scale cannot drift down during training while
      pixels stuck at the sigmoid's top (disp_scaling + min_disp) stretch the contrast; a
      deviation. The networks and inference are unchanged (depth is median-scaled anyway).
    translation_prior_weight: weight of a term that pulls the direction of each predicted
      translation towards the one gen_data's essential matrix gives for that frame pair
      (`_trans.txt`, written with --rectify=estimated): the mean over the pairs with a known
      direction of 1 - cos(t_predicted, t_estimated), bounded in [0, 2] so that a wrong estimate
      costs at most 2. 0 (the default): off, as the original. Images only, no ground truth; a
      deviation. In short runs the pose network follows a camera whose direction changes slowly
      but not one that goes back and forth (docs/results.md, TUM fr1/xyz).
    translation_direction: the translation the losses warp with, 'network' (the original: the
      pose network's) or 'estimated' (where `_trans.txt` knows a pair's direction, the pose
      network's translation length along that direction; the network still sets the length and
      the rotation, and pairs without a direction keep its translation). Needs the same data as
      translation_prior_weight; a deviation. The exported egomotion signature stays the
      network's own.
    translation_length: with translation_direction='estimated', the length of those
      translations: 'network' (the pose network's) or 'estimated' (gen_data's, from the same
      essential matrix: the inliers triangulated with a unit baseline give |t| in units of the
      target frame's mean inverse depth, the scale disp_normalization='mean' gives the depth;
      the last column of `_trans.txt`). With both estimated, the warp's translation comes from
      the images wherever the essential matrix gave one and the pose network sets only the
      rotation there, so its translation output learns nothing from those pairs (add
      translation_prior_weight to train its direction). Pairs without an estimate keep the
      network's translation. A deviation, made for video whose camera goes back and forth
      (docs/results.md, TUM fr1/xyz).
  """
  loss_mode: str = 'paper'
  reconstr_weight: float = 0.85
  ssim_weight: float = 0.15
  smooth_weight: float = 0.15
  icp_weight: float = 0.0
  ssim_mask_pool: str = 'avg'
  mask_edge_rule: str = 'original'
  inverse_motion: str = 'negate'
  apply_weight_decay: bool = False
  icp_decomposition: str = 'original'
  smooth_normalization: str = 'none'
  min_reprojection: bool = False
  automask: bool = False
  warp_padding: str = 'zeros'
  disp_normalization: str = 'none'
  translation_prior_weight: float = 0.0
  translation_direction: str = 'network'
  translation_length: str = 'network'

  def uses_translation_directions(self) -> bool:
    """Whether training reads gen_data's `_trans.txt` directions."""
    return self.translation_prior_weight > 0 or self.translation_direction == 'estimated'

  def uses_translation_lengths(self) -> bool:
    """Whether training reads `_trans.txt`'s lengths too."""
    return self.translation_length == 'estimated'

  def __post_init__(self):
    _check_choice('loss_mode', self.loss_mode, LOSS_MODES)
    _check_choice('translation_direction', self.translation_direction, TRANSLATION_DIRECTIONS)
    _check_choice('translation_length', self.translation_length, TRANSLATION_LENGTHS)
    _check(self.translation_length == 'network' or self.translation_direction == 'estimated',
           f'translation_length={self.translation_length} needs translation_direction=estimated '
           '(the length is that of the estimated direction); add --translation_direction=estimated')
    _check_choice('warp_padding', self.warp_padding, WARP_PADDINGS)
    _check_choice('disp_normalization', self.disp_normalization, DISP_NORMALIZATIONS)
    _check_choice('ssim_mask_pool', self.ssim_mask_pool, ('avg', 'min'))
    _check_choice('mask_edge_rule', self.mask_edge_rule, ('original', 'inclusive'))
    _check_choice('inverse_motion', self.inverse_motion, ('negate', 'matrix'))
    _check_choice('icp_decomposition', self.icp_decomposition, ('original', 'exact'))
    _check_choice('smooth_normalization', self.smooth_normalization, SMOOTH_NORMALIZATIONS)
    for name in ('reconstr_weight', 'ssim_weight', 'smooth_weight', 'icp_weight',
                 'translation_prior_weight'):
      _check(getattr(self, name) >= 0 and _finite(getattr(self, name)),
             f'{name}={getattr(self, name)} must be >= 0 (and finite)')


@dataclasses.dataclass(frozen=True)
class TrainConfig:
  """The training loop (train_lib.py).

  Attributes:
    checkpoint_dir: where checkpoints, config.json and TensorBoard events go.
    pretrained_ckpt: optional checkpoint (ours, or an original vid2depth one) to start from.
    train_steps: total steps; a resumed run continues up to this count.
    epochs: if > 0, train this many epochs instead (steps = epochs * steps_per_epoch).
    learning_rate: Adam learning rate (2e-4, paper and vid2depth).
    learning_rate_decay: 'none' (the original: constant) or 'cosine': from learning_rate down to
      0 over the run's steps (Loshchilov and Hutter's cosine schedule without restarts), so
      that the last checkpoint is a settled one rather than one noisy step of Adam.
    beta1: Adam beta1.
    beta2: Adam beta2.
    adam_epsilon: 1e-8, TF1's Adam default (Keras' default is 1e-7).
    summary_freq: TensorBoard summaries and the progress line every this many steps.
    save_freq: checkpoint every this many steps (0: once per epoch, as vid2depth).
    keep_checkpoints: checkpoints kept by the manager.
    seed: TF, NumPy and Python seeds (8964 in vid2depth).
    recalibrate_bn_steps: after training, recompute the batch-norm moving statistics over this
      many training batches (0: off). Decay 0.999 needs thousands of steps to settle.
    val_list: a gen_data test.txt to validate on against ground-truth depth while training
      ('' = no validation): AbsRel, RMSE and delta<1.25 (median-scaled) beside the constant-depth
      baseline, the best checkpoint by AbsRel kept in <checkpoint_dir>/best/.
    val_freq: validate every this many steps (and at the last step) when val_list is given.
    val_max_frames: validate on this many frames with ground-truth depth, spread evenly over
      val_list (0: all of them).
    distribution_strategy: 'default' (one device), 'mirrored' (tf.distribute.MirroredStrategy:
      every GPU of this machine, or --cpu_replicas logical CPU devices) or
      'multi_worker_mirrored' (one process per machine, the cluster read from TF_CONFIG).
      --batch_size is per replica: one step consumes batch_size x replicas snippets.
    cpu_replicas: with 'mirrored', split the CPU into this many logical devices and mirror over
      them (0: the GPUs, or the one CPU where there is none). For CPU-only tests and runs.
    conv_backward: 'auto': each stride-1 convolution's gradients use the kernels timed fastest
      on this machine (networks/conv_backward.py; the same sums in another order, plans cached
      per machine); 'native': TensorFlow's own gradient kernels everywhere. Speed only: the
      losses, the forward pass and the checkpoints do not depend on it. The default is
      VID2DEPTH_CONV_BACKWARD where that is set (the test suite sets 'native'), else 'auto'.
  """
  checkpoint_dir: str = ''
  pretrained_ckpt: str = ''
  train_steps: int = 200000
  epochs: int = 0
  learning_rate: float = 2e-4
  learning_rate_decay: str = 'none'
  beta1: float = 0.9
  beta2: float = 0.999
  adam_epsilon: float = 1e-8
  summary_freq: int = 100
  save_freq: int = 0
  keep_checkpoints: int = 5
  seed: int = 8964
  recalibrate_bn_steps: int = 0
  val_list: str = ''
  val_freq: int = 250
  val_max_frames: int = 128
  distribution_strategy: str = 'default'
  cpu_replicas: int = 0
  conv_backward: str = os.environ.get(CONV_BACKWARD_ENV, 'auto')

  def __post_init__(self):
    _check_choice('conv_backward', self.conv_backward, CONV_BACKWARD_MODES)
    _check_choice('distribution_strategy', self.distribution_strategy, DISTRIBUTION_STRATEGIES)
    _check_choice('learning_rate_decay', self.learning_rate_decay, LEARNING_RATE_DECAYS)
    _check(self.cpu_replicas >= 0, f'cpu_replicas={self.cpu_replicas} must be >= 0')
    _check(self.cpu_replicas == 0 or self.distribution_strategy == 'mirrored',
           f'cpu_replicas={self.cpu_replicas} needs --distribution_strategy=mirrored (it is '
           f'{self.distribution_strategy!r})')
    _check(self.train_steps >= 0, f'train_steps={self.train_steps} must be >= 0')
    _check(self.val_freq >= 1, f'val_freq={self.val_freq} must be >= 1')
    _check(self.val_max_frames >= 0, f'val_max_frames={self.val_max_frames} must be >= 0')
    _check(self.epochs >= 0, f'epochs={self.epochs} must be >= 0')
    _check(self.learning_rate > 0 and _finite(self.learning_rate),
           f'learning_rate={self.learning_rate} must be > 0 (and finite)')
    for name in ('beta1', 'beta2'):
      _check(0.0 <= getattr(self, name) < 1.0, f'{name}={getattr(self, name)} must lie in [0, 1)')
    _check(self.adam_epsilon > 0 and _finite(self.adam_epsilon),
           f'adam_epsilon={self.adam_epsilon} must be > 0 (and finite)')
    _check(self.recalibrate_bn_steps >= 0,
           f'recalibrate_bn_steps={self.recalibrate_bn_steps} must be >= 0')
    _check(self.summary_freq >= 1, f'summary_freq={self.summary_freq} must be >= 1')
    _check(self.save_freq >= 0, f'save_freq={self.save_freq} must be >= 0')
    _check(self.keep_checkpoints >= 1, f'keep_checkpoints={self.keep_checkpoints} must be >= 1')


@dataclasses.dataclass(frozen=True)
class ExportConfig:
  """SavedModel export (export_lib.py).

  Attributes:
    batch_norm: 'inference' (moving statistics; the default) or 'batch_stats' (statistics of the
      current batch, as the original vid2depth inference always ran).
    precision: 'float32', or 'bfloat16' for the convolutions of the exported networks (weights
      stored in bfloat16, AMX on recent Intel CPUs; outputs stay float32).
    fold_batch_norm: in inference mode, fold each batch norm into its conv's weights and a bias
      (exact up to float rounding; removes the normalisation ops from the serving graph).
    jit_compile: compile the exported networks with XLA (tf.function(jit_compile=True)). Off:
      on CPU, XLA's convolutions do not use oneDNN/AMX and measured 3-5x slower at 320x192.
  """
  batch_norm: str = 'inference'
  precision: str = 'float32'
  fold_batch_norm: bool = True
  jit_compile: bool = False

  def __post_init__(self):
    _check_choice('batch_norm', self.batch_norm, BATCH_NORM_MODES)
    _check_choice('precision', self.precision, EXPORT_PRECISIONS)


IMPORT_NETWORKS = ('both', 'depth', 'egomotion')


@dataclasses.dataclass(frozen=True)
class ImportConfig:
  """Import of an original vid2depth TF1 checkpoint (checkpoint_import.py, import_vid2depth.py).

  Not part of ExperimentConfig: the import writes an ordinary ExperimentConfig (config.json)
  beside the converted checkpoint.

  Attributes:
    checkpoint: the TF1 checkpoint prefix (e.g. .../model-199160) or a folder holding one.
    output_dir: where our checkpoint, config.json and the optional SavedModel go (must not
      hold a checkpoint yet).
    img_height: network input height H of the imported model (vid2depth's KITTI size 128; the
      weights do not depend on it: any multiple of 16).
    img_width: network input width W (vid2depth's KITTI size 416; any multiple of 16).
    seq_length: frames per snippet S; 0 infers it from the checkpoint's ego-motion head.
    networks: 'both', 'depth' or 'egomotion': the networks to import (a network not imported
      keeps its random initialisation, and the import says so).
    batch_norm: batch-norm mode stored in the imported config and used by its SavedModel:
      'batch_stats' (the default for imports: original checkpoints were only ever run with
      the statistics of the current batch) or 'inference' (their moving averages).
    savedmodel: also export a SavedModel into <output_dir>/savedmodel.
  """
  checkpoint: str = ''
  output_dir: str = ''
  img_height: int = 128
  img_width: int = 416
  seq_length: int = 0
  networks: str = 'both'
  batch_norm: str = 'batch_stats'
  savedmodel: bool = False

  def __post_init__(self):
    _check_choice('networks', self.networks, IMPORT_NETWORKS)
    _check_choice('batch_norm', self.batch_norm, BATCH_NORM_MODES)
    _check(self.seq_length == 0 or self.seq_length >= 2,
           f'seq_length={self.seq_length} must be 0 (infer) or at least 2')
    check_image_size(self.img_height, self.img_width)


@dataclasses.dataclass(frozen=True)
class EnsembleConfig:
  """ELWF and post-filtering (ensemble.py).

  Attributes:
    flip_mode: 'mirror' (the flipped-trained member sees the mirrored image and its disparity is
      mirrored back) or 'direct' (it sees the image as is).
    member_normalization: 'none' (the paper's) or 'median' (each member divided by its median
      first, since monocular members differ in global scale).
    combine: 'mean' (ELWF's disparity average) or 'pp' (monodepth's post-processing of one model
      with its flipped input).
    filter: 'median', 'max' or 'none', applied to the averaged disparity at model resolution.
    filter_size: filter window (35: the paper's best median).
    batch_size: frames per inference batch (elwf_inference.py, stream.py); the last batch may be
      smaller (never zero-padded, unlike vid2depth's inference).
    depth_png: also write 16-bit depth PNGs (value = depth x depth_scale, clipped to uint16).
    png_scaling: 'gt_median' (where a test list gives ground truth: scale each depth map by
      median(ground truth) / median(prediction) first, monocular depth having no metric scale)
      or 'fixed' (depth x depth_scale only).
    preview: write colour-mapped disparity previews (PNG).
    preview_percentile: previews divide disparity by this percentile (vid2depth: 95).
    colormap: matplotlib colormap of the previews and of the stream's depth panel.
    queue_size: frames the stream's reader thread may read ahead of the computation.
  """
  flip_mode: str = 'mirror'
  member_normalization: str = 'none'
  combine: str = 'mean'
  filter: str = 'median'
  filter_size: int = 35
  batch_size: int = 4
  depth_png: bool = False
  png_scaling: str = 'gt_median'
  preview: bool = True
  preview_percentile: float = 95.0
  colormap: str = 'plasma'
  queue_size: int = 32

  def __post_init__(self):
    _check_choice('flip_mode', self.flip_mode, ('mirror', 'direct'))
    _check_choice('member_normalization', self.member_normalization, ('none', 'median'))
    _check_choice('combine', self.combine, ('mean', 'pp'))
    _check_choice('filter', self.filter, ('median', 'max', 'none'))
    _check(self.filter_size >= 1, f'filter_size={self.filter_size} must be >= 1')
    _check(self.batch_size >= 1, f'batch_size={self.batch_size} must be at least 1')
    _check_choice('png_scaling', self.png_scaling, ('gt_median', 'fixed'))
    _check(0 < self.preview_percentile <= 100,
           f'preview_percentile={self.preview_percentile} must lie in (0, 100]')
    _check(self.queue_size >= 1, f'queue_size={self.queue_size} must be at least 1')


DEPTH_RANGES = {
    # dataset: (min metres, max metres) of the ground truth kept by the evaluation mask.
    'tum': (0.1, 10.0),
    'xtion': (0.8, 3.5),
    '7scenes': (0.1, 10.0),
    'synthetic': (0.1, 10.0),
}


@dataclasses.dataclass(frozen=True)
class EvalConfig:
  """Depth evaluation protocol (INTERFACES.md: resize, mask, scale, clamp, per image, average).

  Attributes:
    dataset: key into DEPTH_RANGES, naming the ground truth's valid depth range.
    min_depth: metres; ground truth below is masked out and predictions are clamped to it.
    max_depth: metres; ground truth above is masked out and predictions are clamped to it.
    scaling: 'median' (per-image median scaling), 'gt_mean' (one factor for the whole set, the
      ratio of the mean ground-truth and predicted medians) or 'none'.
    depth_scale: ground-truth PNG value per metre (5000 for TUM; 1000 for OpenNI millimetres).
    img_height: the model resolution every prediction of a set must have (a frame of another
      size is reported and skipped); 0 with img_width 0: the most common size in each set.
    img_width: see img_height.
  """
  dataset: str = 'tum'
  min_depth: float = 0.1
  max_depth: float = 10.0
  scaling: str = 'median'
  depth_scale: float = 5000.0
  img_height: int = 0
  img_width: int = 0

  def __post_init__(self):
    _check_choice('scaling', self.scaling, ('median', 'gt_mean', 'none'))
    _check(0 < self.min_depth < self.max_depth and _finite(self.max_depth),
           f'need 0 < min_depth < max_depth, both finite (min_depth={self.min_depth}, '
           f'max_depth={self.max_depth})')
    _check(self.depth_scale > 0 and _finite(self.depth_scale),
           f'depth_scale={self.depth_scale} must be > 0 (and finite)')
    _check(self.img_height >= 0 and self.img_width >= 0 and
           (self.img_height > 0) == (self.img_width > 0),
           f'img_height={self.img_height}, img_width={self.img_width}: give both (> 0) or '
           'neither (0: the most common prediction size of each set)')

  @classmethod
  def for_dataset(cls, dataset: str, **overrides: Any) -> 'EvalConfig':
    """The dataset's depth range (DEPTH_RANGES); overrides (min_depth too) win."""
    _check_choice('dataset', dataset, tuple(DEPTH_RANGES))
    lo, hi = DEPTH_RANGES[dataset]
    values = {'min_depth': lo, 'max_depth': hi, **overrides}
    return cls(dataset=dataset, **values)


@dataclasses.dataclass(frozen=True)
class ExperimentConfig:
  """Everything one training run (and what is exported from it) is made of."""
  data: DataConfig = dataclasses.field(default_factory=DataConfig)
  model: ModelConfig = dataclasses.field(default_factory=ModelConfig)
  loss: LossConfig = dataclasses.field(default_factory=LossConfig)
  train: TrainConfig = dataclasses.field(default_factory=TrainConfig)
  export: ExportConfig = dataclasses.field(default_factory=ExportConfig)

  def __post_init__(self):
    _check(not (self.model.legacy_mode and self.data.seq_length < 3),
           'legacy_mode needs seq_length >= 3 (as in vid2depth)')

  def to_dict(self) -> dict:
    return dataclasses.asdict(self)

  def to_json(self) -> str:
    return json.dumps(self.to_dict(), indent=2, sort_keys=True)

  @classmethod
  def from_dict(cls, values: Mapping[str, Any]) -> 'ExperimentConfig':
    """Builds a config from nested dicts; unknown sections or keys raise ConfigError."""
    sections = {f.name: f for f in dataclasses.fields(cls)}
    unknown = set(values) - set(sections)
    _check(not unknown, f'unknown config sections: {sorted(unknown)}')
    kwargs = {}
    for name, value in values.items():
      section_cls = sections[name].default_factory  # type: ignore[misc]
      kwargs[name] = from_section_dict(section_cls, value)
    return cls(**kwargs)

  @classmethod
  def from_json(cls, text: str) -> 'ExperimentConfig':
    return cls.from_dict(json.loads(text))


def from_section_dict(section_cls, values: Mapping[str, Any]):
  """Builds one config section from a dict; unknown keys raise ConfigError."""
  known = {f.name for f in dataclasses.fields(section_cls)}
  unknown = set(values) - known
  _check(not unknown, f'unknown {section_cls.__name__} keys: {sorted(unknown)}')
  return section_cls(**values)


def field_default(section_cls, name: str) -> Any:
  """The default of one field, for absl flag definitions (`flags.DEFINE_x(name, default, ...)`)."""
  for f in dataclasses.fields(section_cls):
    if f.name == name:
      return f.default
  raise KeyError(f'{section_cls.__name__} has no field {name!r}')


def field_doc(section_cls, name: str) -> str:
  """The Attributes line of one field, for absl flag help texts."""
  doc = section_cls.__doc__ or ''
  lines = doc.splitlines()
  for i, line in enumerate(lines):
    stripped = line.strip()
    if stripped.startswith(name + ':'):
      text = [stripped[len(name) + 1:].strip()]
      for cont in lines[i + 1:]:
        c = cont.strip()
        if not c or (':' in c.split(' ')[0]):
          break
        text.append(c)
      return ' '.join(text)
  return name


CONFIG_FILENAME = 'config.json'


def save_config(config: ExperimentConfig, directory: str) -> str:
  """Writes config.json into `directory` atomically; returns its path."""
  os.makedirs(directory, exist_ok=True)
  path = os.path.join(directory, CONFIG_FILENAME)
  tmp = path + '.tmp'
  with open(tmp, 'w') as f:
    f.write(config.to_json())
  os.replace(tmp, path)
  return path


def load_config(path_or_dir: str) -> ExperimentConfig:
  """Reads config.json (a file, or a directory holding one); a clear error if absent/corrupt."""
  path = path_or_dir
  if os.path.isdir(path):
    path = os.path.join(path, CONFIG_FILENAME)
  if not os.path.exists(path):
    raise ConfigError(f'{path}: no {CONFIG_FILENAME} here; is this a training checkpoint '
                      'directory (train.py writes one) or an exported SavedModel?')
  try:
    with open(path) as f:
      return ExperimentConfig.from_json(f.read())
  except OSError as e:  # e.g. config.json is a folder, or unreadable
    raise ConfigError(f'{path}: cannot read it ({e.strerror or e})') from None
  except (ValueError, TypeError, AttributeError) as e:  # JSON, UTF-8 or shape errors
    raise ConfigError(f'{path}: not a valid vid2depth_indoor config ({e})') from e


def replace(config, **changes):
  """dataclasses.replace, re-running validation."""
  return dataclasses.replace(config, **changes)


def optional_str(value: str) -> Optional[str]:
  return value or None
