"""ELWF (ensemble learning with flipping strategy), post-processing and filters: pure functions.

The paper ("General Improvements") averages the disparity maps of a model trained on unflipped
frames and one trained on flipped frames (ELWF), then median-filters the result (size 35). Here:

- `run_member`: one member's disparity of a batch. A flipped-trained member (its config's
  data.flip_images) sees, with flip_mode 'mirror' (default), the mirrored image, and its
  disparity is mirrored back; with 'direct' it sees the image as is.
- `normalize_disparity`: optional per-image median normalisation of a member ('none' is the
  paper's).
- `average_disparities`: the cross-member mean (of disparity, not depth: the paper's choice).
- `post_process`: monodepth's post-processing of one model with its mirrored input (combine
  'pp'), with the paper's edge rule (see its docstring).
- `median_filter` / `max_filter` (INTERFACES.md, "Filters"; re-exported from ops/filters.py)
  and `apply_filter`, on the combined disparity at model resolution.
- `combine_members`: all of the above for one batch, as one graph: called inside one
  tf.function, the members' signatures run concurrently (TensorFlow's executor runs independent
  function calls in parallel), not one after the other from Python.
- `load_members` / `make_pipeline` / `export_pipeline`: the same over SavedModels only (never
  training code), and the whole pipeline as ONE SavedModel with the `depth` signature. A
  pipeline with a median filter contains the project's native MedianFilter2D op: load it with
  `export_lib.load_saved_model` (or call vid2depth_indoor.ops.filters.load_filters_library()
  before tf.saved_model.load); stock TensorFlow Serving cannot serve it (a max filter or no
  filter keeps it stock).

Shapes: image uint8 [B, H, W, 3]; disparity float32 [B, H, W, 1], > 0. Mirroring is along W
(pixel x -> W - 1 - x, INTERFACES.md).
"""

import dataclasses
import json
import os
import tempfile
from typing import Callable, List, Optional, Sequence

import numpy as np
import tensorflow as tf

from vid2depth_indoor import config as config_lib
from vid2depth_indoor import export_lib
# INTERFACES.md's filters, re-exported: float32 [B, H, W, C] in and out, per channel, borders
# exactly scipy.ndimage's mode='reflect'. median_filter is the project's native op (it loads the
# filters library on first use); max_filter is stock TensorFlow.
from vid2depth_indoor.ops.filters import max_filter
from vid2depth_indoor.ops.filters import median_filter

DepthFn = Callable[[tf.Tensor], tf.Tensor]
"""uint8 image [B, H, W, 3] -> float32 disparity [B, H, W, 1]."""

PIPELINE_ASSET = 'pipeline.json'
EDGE_FRACTION = 0.05
"""Share of the width at each side that post_process takes from one input only (monodepth)."""


class EnsembleError(ValueError):
  """Members or options that cannot be combined (the message says which and why)."""


@dataclasses.dataclass
class Member:
  """One ensemble member.

  Attributes:
    name: for messages (e.g. its SavedModel folder).
    depth_fn: uint8 image [B, H, W, 3] -> float32 disparity [B, H, W, 1].
    flipped: trained on mirrored frames (data.flip_images).
    height: input H it takes.
    width: input W it takes.
    source: what keeps depth_fn's variables alive (e.g. the loaded SavedModel), or None.
  """
  name: str
  depth_fn: DepthFn
  flipped: bool
  height: int
  width: int
  source: object = None


# ----------------------------------------------------------------------------------------------
# Filters (INTERFACES.md): float32 [B, H, W, C] in and out, scipy.ndimage mode='reflect'.


def apply_filter(disparity: tf.Tensor, kind: str, size: int) -> tf.Tensor:
  """The post-filter: 'median', 'max' or 'none' with a size x size window.

  Args:
    disparity: float32 [B, H, W, 1].
    kind: 'median', 'max' or 'none'.
    size: window side (ignored for 'none').

  Returns:
    float32 [B, H, W, 1].
  """
  if kind == 'none':
    return disparity
  if kind == 'median':
    return median_filter(disparity, size)
  if kind == 'max':
    return max_filter(disparity, size)
  raise EnsembleError(f'filter={kind!r} is not one of median, max, none')


# ----------------------------------------------------------------------------------------------
# Members, reduction, post-processing.


def mirror(x: tf.Tensor) -> tf.Tensor:
  """Horizontal flip of [B, H, W, C]: pixel x -> W - 1 - x."""
  return tf.reverse(x, axis=[2])


def _check_disparity(disparity: tf.Tensor, what: str) -> None:
  tf.debugging.assert_rank(disparity, 4, message=f'{what} must be [B, H, W, 1]')
  if disparity.shape[-1] is not None and disparity.shape[-1] != 1:
    raise EnsembleError(f'{what} must be [B, H, W, 1], got shape {disparity.shape}')


def run_member(member: Member, image: tf.Tensor, flip_mode: str = 'mirror') -> tf.Tensor:
  """One member's disparity of a batch, mirrored in and out if it is flipped-trained.

  Args:
    member: the member (member.flipped decides whether it mirrors).
    image: uint8 [B, H, W, 3].
    flip_mode: 'mirror' (a flipped-trained member sees mirror(image) and its output is mirrored
      back, so every member's disparity is aligned with the image) or 'direct' (it sees the
      image as is).

  Returns:
    float32 [B, H, W, 1].
  """
  if flip_mode not in ('mirror', 'direct'):
    raise EnsembleError(f'flip_mode={flip_mode!r} is not one of mirror, direct')
  if member.flipped and flip_mode == 'mirror':
    disparity = mirror(member.depth_fn(mirror(image)))
  else:
    disparity = member.depth_fn(image)
  disparity = tf.cast(disparity, tf.float32)
  _check_disparity(disparity, f'member {member.name}: disparity')
  return disparity


def image_median(x: tf.Tensor) -> tf.Tensor:
  """Per-image median of [B, H, W, C] over H, W, C (numpy's: mean of the two middle values).

  Returns:
    float32 [B, 1, 1, 1].
  """
  flat = tf.reshape(x, [tf.shape(x)[0], -1])  # [B, N]
  n = tf.shape(flat)[1]
  ordered = tf.sort(flat, axis=1)
  low = tf.gather(ordered, (n - 1) // 2, axis=1)
  high = tf.gather(ordered, n // 2, axis=1)
  return tf.reshape(0.5 * (low + high), [-1, 1, 1, 1])


def normalize_disparity(disparity: tf.Tensor, mode: str) -> tf.Tensor:
  """Member normalisation before averaging.

  Args:
    disparity: float32 [B, H, W, 1], > 0.
    mode: 'none' (the paper's: members are averaged as they are) or 'median' (each image is
      divided by its own median, so members of different global scale weigh alike).

  Returns:
    float32 [B, H, W, 1].
  """
  if mode == 'none':
    return disparity
  if mode == 'median':
    return disparity / image_median(disparity)
  raise EnsembleError(f'member_normalization={mode!r} is not one of none, median')


def average_disparities(disparities: Sequence[tf.Tensor],
                        normalization: str = 'none') -> tf.Tensor:
  """ELWF's reduction: the mean of the members' (optionally normalised) disparities.

  Args:
    disparities: M >= 1 tensors float32 [B, H, W, 1], all aligned with the input image.
    normalization: 'none' or 'median' (see normalize_disparity).

  Returns:
    float32 [B, H, W, 1].
  """
  if not disparities:
    raise EnsembleError('no members to average')
  for i, disparity in enumerate(disparities):
    _check_disparity(disparity, f'member {i}: disparity')
  normalised = [normalize_disparity(d, normalization) for d in disparities]
  return tf.add_n(normalised) / float(len(normalised))


def edge_weights(width: int, edge_fraction: float = EDGE_FRACTION) -> tuple:
  """monodepth's post-processing ramps: (left, right) float32 [W], see post_process.

  left(x) = 1 - clip((u - f) / f, 0, 1) with u = x / (W - 1) and f = edge_fraction: 1 on the
  left 5% of the width, falling linearly to 0 at 10%; right(x) = left(W - 1 - x).
  """
  u = np.linspace(0.0, 1.0, width) if width > 1 else np.zeros(1)
  left = 1.0 - np.clip((u - edge_fraction) / edge_fraction, 0.0, 1.0)
  return left.astype(np.float32), left[::-1].astype(np.float32).copy()


def post_process(disparity: tf.Tensor, disparity_flipped: tf.Tensor) -> tf.Tensor:
  """monodepth's post-processing with the edge rule as the paper states it.

  The rule, per pixel column x of a W-wide map, with u = x / (W - 1):
    left(x)  = 1 - clip(20 (u - 0.05), 0, 1)       (1 for u <= 5%, 0 from 10%, linear between)
    right(x) = left(W - 1 - x)
    out = left * d + right * d_ff + (1 - left - right) * (d + d_ff) / 2
  where d is the disparity of the image and d_ff the disparity of the mirrored image mirrored
  back. So the left 5% comes from d (unflipped input), the right 5% from d_ff, the middle is the
  average, with monodepth's linear ramps over the next 5% on each side.

  Note: monodepth's own code (post_process_disparity) assigns the sides the other way round (its
  left ramp weights the mirrored-back map); the paper's text, followed here, takes the left
  edge from the unflipped input.

  Args:
    disparity: float32 [B, H, W, 1], of the image.
    disparity_flipped: float32 [B, H, W, 1], of the mirrored image, already mirrored back.

  Returns:
    float32 [B, H, W, 1].
  """
  _check_disparity(disparity, 'post_process: disparity')
  _check_disparity(disparity_flipped, 'post_process: disparity_flipped')
  width = disparity.shape[2]
  if width is None:
    raise EnsembleError('post_process needs a static width')
  left, right = edge_weights(int(width))
  left = tf.constant(left.reshape(1, 1, -1, 1))
  right = tf.constant(right.reshape(1, 1, -1, 1))
  middle = 0.5 * (disparity + disparity_flipped)
  return left * disparity + right * disparity_flipped + (1.0 - left - right) * middle


def combine_members(members: Sequence[Member], image: tf.Tensor,
                    ensemble: config_lib.EnsembleConfig) -> tf.Tensor:
  """The combined, filtered disparity of a batch (ELWF mean or pp, then the filter).

  Args:
    members: M >= 1 members of the same input size ('pp' takes exactly one).
    image: uint8 [B, H, W, 3].
    ensemble: flip_mode, member_normalization, combine, filter, filter_size.

  Returns:
    float32 [B, H, W, 1].
  """
  check_members(members, ensemble)
  if ensemble.combine == 'pp':
    member = members[0]
    # The model on the image and on its mirror image, whatever it was trained on.
    plain = tf.cast(member.depth_fn(image), tf.float32)
    flipped = mirror(tf.cast(member.depth_fn(mirror(image)), tf.float32))
    combined = post_process(plain, flipped)
  else:
    disparities = [run_member(m, image, ensemble.flip_mode) for m in members]
    combined = average_disparities(disparities, ensemble.member_normalization)
  return apply_filter(combined, ensemble.filter, ensemble.filter_size)


def check_members(members: Sequence[Member], ensemble: config_lib.EnsembleConfig) -> None:
  """Raises EnsembleError for an empty list, mixed sizes, or 'pp' with several members."""
  if not members:
    raise EnsembleError('no members given (--model_dirs)')
  sizes = {(m.height, m.width) for m in members}
  if len(sizes) > 1:
    raise EnsembleError('members take different image sizes: ' + ', '.join(
        f'{m.name} {m.width}x{m.height}' for m in members) + '; export them at one size')
  if ensemble.combine == 'pp' and len(members) != 1:
    raise EnsembleError(f'combine=pp post-processes ONE model with its mirrored input; got '
                        f'{len(members)} members (use combine=mean for ELWF)')


# ----------------------------------------------------------------------------------------------
# SavedModels.


def member_from_saved_model(loaded: export_lib.LoadedModel) -> Member:
  """A member calling a loaded SavedModel's `depth` signature."""
  signature = loaded.signature(export_lib.DEPTH_SIGNATURE)

  def depth_fn(image):
    return signature(image=image)['disparity']

  return Member(name=loaded.export_dir, depth_fn=depth_fn, flipped=loaded.flipped,
                height=loaded.height, width=loaded.width, source=loaded)


def load_members(model_dirs: Sequence[str]) -> List[Member]:
  """Loads SavedModels (export.py's, or exported pipelines) as members.

  Whether a member is flipped-trained comes from its config asset (data.flip_images).

  Raises:
    export_lib.ExportError: a folder that is not a SavedModel of this project.
  """
  if not model_dirs:
    raise EnsembleError('no SavedModels given (--model_dirs)')
  return [member_from_saved_model(export_lib.load(d)) for d in model_dirs]


def describe_members(members: Sequence[Member]) -> str:
  return ', '.join(f'{m.name} ({"flipped" if m.flipped else "unflipped"}-trained)'
                   for m in members)


class PipelineModule(tf.Module):
  """The root of a pipeline SavedModel: the members (their signatures) and the assets.

  The `depth` signature (make_pipeline) is saved beside it, not as an attribute, so that it is
  stored once.
  """

  def __init__(self, members: Sequence[Member], ensemble: config_lib.EnsembleConfig,
               config_path: str, pipeline_path: str):
    super().__init__(name='vid2depth_indoor_pipeline')
    check_members(members, ensemble)
    # Tracking the members' SavedModel objects saves their variables and functions with us.
    self.members = [m.source.module for m in members]
    self.config_asset = tf.saved_model.Asset(config_path)
    self.pipeline_asset = tf.saved_model.Asset(pipeline_path)
    self.img_height = tf.constant(members[0].height, tf.int32)
    self.img_width = tf.constant(members[0].width, tf.int32)


def make_pipeline(members: Sequence[Member], ensemble: config_lib.EnsembleConfig):
  """ONE tf.function: uint8 image [B, H, W, 3] -> {'depth', 'disparity'} float32 [B, H, W, 1].

  Every member's signature is called inside this one function, so TensorFlow runs the members
  concurrently and the filter right after, without a Python round trip per member.
  """
  check_members(members, ensemble)
  height, width = members[0].height, members[0].width
  members = list(members)

  @tf.function(input_signature=[export_lib.image_spec(3, 'image')], autograph=False)
  def pipeline(image):
    image = export_lib.check_image_tensor(image, height, width, 3, export_lib.DEPTH_SIGNATURE)
    disparity = combine_members(members, image, ensemble)
    return {'depth': 1.0 / disparity, 'disparity': disparity}

  return pipeline


def pipeline_description(members: Sequence[Member],
                         ensemble: config_lib.EnsembleConfig) -> dict:
  return {'ensemble': dataclasses.asdict(ensemble),
          'members': [{'name': m.name, 'flipped': m.flipped} for m in members]}


def export_pipeline(members: Sequence[Member], ensemble: config_lib.EnsembleConfig,
                    export_dir: str, overwrite: bool = False) -> str:
  """Writes the ELWF + filter pipeline as ONE SavedModel with the `depth` signature.

  Its assets: config.json (the first member's config with data.flip_images False: the pipeline
  takes the image as is) and pipeline.json (the ensemble options and the members). Members must
  come from SavedModels (load_members). With filter 'median' the SavedModel contains the
  native MedianFilter2D op; load it with export_lib.load_saved_model, which loads the op library
  first.

  Returns:
    export_dir.
  """
  check_members(members, ensemble)
  for m in members:
    if not isinstance(m.source, export_lib.LoadedModel):
      raise EnsembleError(f'member {m.name}: only members loaded from SavedModels '
                          '(load_members) can be exported in a pipeline')
  experiment = members[0].source.experiment
  experiment = dataclasses.replace(
      experiment, data=dataclasses.replace(experiment.data, flip_images=False))
  with tempfile.TemporaryDirectory() as tmp:
    config_path = config_lib.save_config(experiment, tmp)
    pipeline_path = os.path.join(tmp, PIPELINE_ASSET)
    with open(pipeline_path, 'w') as f:
      json.dump(pipeline_description(members, ensemble), f, indent=2, sort_keys=True)
    module = PipelineModule(members, ensemble, config_path, pipeline_path)
    concrete = make_pipeline(members, ensemble).get_concrete_function()
    return export_lib.save_module(
        module, export_dir, {export_lib.DEPTH_SIGNATURE: concrete,
                             export_lib.SERVING_DEFAULT: concrete}, overwrite=overwrite)


def read_pipeline_description(export_dir: str) -> Optional[dict]:
  """pipeline.json of an exported pipeline, or None for a plain model SavedModel."""
  path = export_lib.root_asset_path(export_dir, 'pipeline_asset')
  if path is None:
    return None
  with open(path) as f:
    return json.load(f)


# ----------------------------------------------------------------------------------------------
# Previews and depth PNGs (numpy; shared by elwf_inference.py and stream.py).


def colormap_lut(name: str) -> np.ndarray:
  """uint8 [256, 3]: a matplotlib colormap sampled at 256 levels (alpha dropped)."""
  import matplotlib  # pylint: disable=import-outside-toplevel
  try:
    cmap = matplotlib.colormaps[name]
  except KeyError:
    raise EnsembleError(f'colormap={name!r} is not a matplotlib colormap (e.g. plasma, '
                        'magma, viridis)') from None
  return (cmap(np.linspace(0.0, 1.0, 256))[:, :3] * 255.0 + 0.5).astype(np.uint8)


def colorize_disparity(disparity: np.ndarray, lut: np.ndarray,
                       percentile: float = 95.0) -> np.ndarray:
  """vid2depth's preview: disparity / (its percentile + 1e-6), clipped to [0, 1], colour-mapped.

  Args:
    disparity: float [H, W] or [H, W, 1].
    lut: uint8 [256, 3] (colormap_lut).
    percentile: normaliser (vid2depth: the 95th percentile).

  Returns:
    uint8 [H, W, 3], RGB.
  """
  disparity = np.asarray(disparity, np.float32).reshape(np.shape(disparity)[:2])
  scale = np.percentile(disparity, percentile) + 1e-6
  levels = np.clip(disparity / scale, 0.0, 1.0) * 255.0 + 0.5
  return lut[levels.astype(np.uint8)]


def scale_to_ground_truth(depth: np.ndarray, ground_truth: np.ndarray) -> float:
  """median(valid ground truth) / median(prediction there), the evaluation's median scaling.

  The ground truth (metres, 0 = no reading) is sampled at the prediction's pixel centres
  (nearest; depth is never interpolated across holes).

  Args:
    depth: float [H, W], the prediction.
    ground_truth: float [H_gt, W_gt], metres.

  Returns:
    The factor, or NaN when no ground-truth pixel is valid.
  """
  height, width = depth.shape
  gt_h, gt_w = ground_truth.shape
  rows = np.minimum(((np.arange(height) + 0.5) * gt_h / height).astype(int), gt_h - 1)
  cols = np.minimum(((np.arange(width) + 0.5) * gt_w / width).astype(int), gt_w - 1)
  sampled = ground_truth[rows[:, None], cols[None, :]]
  valid = np.isfinite(sampled) & (sampled > 0)
  if not valid.any():
    return float('nan')
  return float(np.median(sampled[valid]) / np.median(depth[valid]))


def depth_to_png(depth: np.ndarray, scale: float) -> tuple:
  """uint16 depth PNG values round(depth * scale), clipped to [0, 65535].

  Returns:
    (uint16 [H, W], number of pixels clipped above 65535).
  """
  values = np.rint(np.asarray(depth, np.float64) * scale)
  clipped = int(np.count_nonzero(values > 65535))
  return np.clip(values, 0, 65535).astype(np.uint16), clipped


def check_finite_depth(depth: np.ndarray, frame: str) -> None:
  """Refuses a non-finite prediction: it would be written as NaN arrays and all-zero PNGs.

  A finite model's depth is 1 / disparity with disparity in (min_disp, min_disp + scaling), so
  any NaN or Inf pixel means the model itself is broken (a diverged checkpoint, exported).

  Args:
    depth: float [H, W] (or any shape), one frame's depth.
    frame: the frame's name, for the message.

  Raises:
    EnsembleError: naming the frame and how many pixels are non-finite.
  """
  bad = int(np.count_nonzero(~np.isfinite(depth)))
  if bad:
    raise EnsembleError(f'frame {frame}: the model\'s depth is NaN/Inf at {bad} of {depth.size} '
                        'pixels; the SavedModel holds non-finite weights (a diverged checkpoint?): '
                        're-export a finite checkpoint')
