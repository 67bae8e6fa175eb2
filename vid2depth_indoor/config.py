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
import os
from typing import Any, Mapping, Optional, Tuple

NUM_SCALES = 4
"""Disparity scales of the depth network (vid2depth's NUM_SCALES)."""

LOSS_MODES = ('paper', 'vid2depth')
PRECISIONS = ('float32', 'mixed_bfloat16')
BATCH_NORM_MODES = ('inference', 'batch_stats')


class ConfigError(ValueError):
  """A configuration value is out of range or inconsistent (the message says which and why)."""


def _check(condition: bool, message: str) -> None:
  if not condition:
    raise ConfigError(message)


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
    check_image_size(self.img_height, self.img_width)


@dataclasses.dataclass(frozen=True)
class ModelConfig:
  """The two networks (vid2depth's nets.py; spec section 3).

  Attributes:
    legacy_mode: SfMLearner-compatible ego-motion ordering (middle frame first; spec section 5).
    precision: 'float32', or 'mixed_bfloat16' to run only the networks in bfloat16 (geometry,
      sampling, losses and ICP inputs stay float32: bfloat16 resolves pixel coordinates near 300
      only to 2 px).
    disp_scaling: sigmoid output scaling of the disparity heads (DISP_SCALING).
    min_disp: disparity offset (MIN_DISP); disparity lies in (min_disp, min_disp + disp_scaling).
    egomotion_scaling: factor on the pose net's mean-pooled output (0.01 in vid2depth).
    batch_norm_decay: slim batch-norm moving-average decay (Keras momentum).
    batch_norm_epsilon: slim batch-norm epsilon.
    weight_decay: L2 scale on conv weights (WEIGHT_REG). vid2depth declares it but never adds
      it to the loss; LossConfig.apply_weight_decay decides.
  """
  legacy_mode: bool = False
  precision: str = 'float32'
  disp_scaling: float = 10.0
  min_disp: float = 0.01
  egomotion_scaling: float = 0.01
  batch_norm_decay: float = 0.999
  batch_norm_epsilon: float = 0.001
  weight_decay: float = 0.05

  def __post_init__(self):
    _check_choice('precision', self.precision, PRECISIONS)
    _check(self.disp_scaling > 0 and self.min_disp > 0, 'disp_scaling and min_disp must be > 0')
    _check(0.0 < self.batch_norm_decay < 1.0, 'batch_norm_decay must lie in (0, 1)')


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

  def __post_init__(self):
    _check_choice('loss_mode', self.loss_mode, LOSS_MODES)
    _check_choice('ssim_mask_pool', self.ssim_mask_pool, ('avg', 'min'))
    _check_choice('mask_edge_rule', self.mask_edge_rule, ('original', 'inclusive'))
    _check_choice('inverse_motion', self.inverse_motion, ('negate', 'matrix'))
    _check_choice('icp_decomposition', self.icp_decomposition, ('original', 'exact'))
    for name in ('reconstr_weight', 'ssim_weight', 'smooth_weight', 'icp_weight'):
      _check(getattr(self, name) >= 0, f'{name}={getattr(self, name)} must be >= 0')


@dataclasses.dataclass(frozen=True)
class TrainConfig:
  """The training loop (train_lib.py).

  Attributes:
    checkpoint_dir: where checkpoints, config.json and TensorBoard events go.
    pretrained_ckpt: optional checkpoint (ours, or an original vid2depth one) to start from.
    train_steps: total steps; a resumed run continues up to this count.
    epochs: if > 0, train this many epochs instead (steps = epochs * steps_per_epoch).
    learning_rate: Adam learning rate (2e-4, paper and vid2depth).
    beta1: Adam beta1.
    beta2: Adam beta2.
    adam_epsilon: 1e-8, TF1's Adam default (Keras' default is 1e-7).
    summary_freq: TensorBoard summaries and the progress line every this many steps.
    save_freq: checkpoint every this many steps (0: once per epoch, as vid2depth).
    keep_checkpoints: checkpoints kept by the manager.
    seed: TF, NumPy and Python seeds (8964 in vid2depth).
    recalibrate_bn_steps: after training, recompute the batch-norm moving statistics over this
      many training batches (0: off). Decay 0.999 needs thousands of steps to settle.
  """
  checkpoint_dir: str = ''
  pretrained_ckpt: str = ''
  train_steps: int = 200000
  epochs: int = 0
  learning_rate: float = 2e-4
  beta1: float = 0.9
  beta2: float = 0.999
  adam_epsilon: float = 1e-8
  summary_freq: int = 100
  save_freq: int = 0
  keep_checkpoints: int = 5
  seed: int = 8964
  recalibrate_bn_steps: int = 0

  def __post_init__(self):
    _check(self.train_steps >= 0, f'train_steps={self.train_steps} must be >= 0')
    _check(self.epochs >= 0, f'epochs={self.epochs} must be >= 0')
    _check(self.learning_rate > 0, f'learning_rate={self.learning_rate} must be > 0')
    _check(self.summary_freq >= 1, f'summary_freq={self.summary_freq} must be >= 1')
    _check(self.save_freq >= 0, f'save_freq={self.save_freq} must be >= 0')
    _check(self.keep_checkpoints >= 1, f'keep_checkpoints={self.keep_checkpoints} must be >= 1')


@dataclasses.dataclass(frozen=True)
class ExportConfig:
  """SavedModel export (export_lib.py).

  Attributes:
    batch_norm: 'inference' (moving statistics; the default) or 'batch_stats' (statistics of the
      current batch, as the original vid2depth inference always ran).
  """
  batch_norm: str = 'inference'

  def __post_init__(self):
    _check_choice('batch_norm', self.batch_norm, BATCH_NORM_MODES)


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
  """
  flip_mode: str = 'mirror'
  member_normalization: str = 'none'
  combine: str = 'mean'
  filter: str = 'median'
  filter_size: int = 35

  def __post_init__(self):
    _check_choice('flip_mode', self.flip_mode, ('mirror', 'direct'))
    _check_choice('member_normalization', self.member_normalization, ('none', 'median'))
    _check_choice('combine', self.combine, ('mean', 'pp'))
    _check_choice('filter', self.filter, ('median', 'max', 'none'))
    _check(self.filter_size >= 1, f'filter_size={self.filter_size} must be >= 1')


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
  """
  dataset: str = 'tum'
  min_depth: float = 0.1
  max_depth: float = 10.0
  scaling: str = 'median'
  depth_scale: float = 5000.0

  def __post_init__(self):
    _check_choice('scaling', self.scaling, ('median', 'gt_mean', 'none'))
    _check(0 < self.min_depth < self.max_depth, 'need 0 < min_depth < max_depth')
    _check(self.depth_scale > 0, f'depth_scale={self.depth_scale} must be > 0')

  @classmethod
  def for_dataset(cls, dataset: str, **overrides: Any) -> 'EvalConfig':
    _check_choice('dataset', dataset, tuple(DEPTH_RANGES))
    lo, hi = DEPTH_RANGES[dataset]
    return cls(dataset=dataset, min_depth=lo, max_depth=hi, **overrides)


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
  except (json.JSONDecodeError, TypeError) as e:
    raise ConfigError(f'{path}: not a valid vid2depth_indoor config ({e})') from e


def replace(config, **changes):
  """dataclasses.replace, re-running validation."""
  return dataclasses.replace(config, **changes)


def optional_str(value: str) -> Optional[str]:
  return value or None
