"""Depth evaluation of prediction sets over a test set: per-frame rows and per-method summaries.

A prediction source gives the predicted depth of a frame at model resolution:
  - a folder of `<rgb timestamp>.npy` (INTERFACES.md; `PredictionDir`),
  - a mapping {timestamp: float [h, w] array},
  - any callable `predict_fn(frame: EvalFrame) -> float [h, w] array or None` (None means "no
    prediction for this frame"); `image_predict_fn(depth_fn, h, w)` builds one from a model
    that maps a resized colour image to depth (a SavedModel, an ELWF pipeline),
  - `ConstantPrediction()`: the constant-depth baseline every table carries.
`evaluate_predictions(frames, source, config)` applies the protocol of metrics.py to each frame
and returns (summary, rows). Bad frames never enter the averages: each is a row with a status
other than 'ok' (a missing or unreadable prediction, a wrong shape or size, non-finite or
non-positive values, missing or unreadable ground truth, a ground-truth depth map of another size
than its colour frame, an empty valid mask) and is counted in the summary.
Predictions must all have the set's model resolution (EvalConfig.img_height/img_width, or the
most common size among the set's predictions); a frame of another size is a 'size_mismatch',
since it cannot have come from the same model and image preprocessing.

Scaling (EvalConfig.scaling): 'median' (per image), 'gt_mean' (one factor for the whole set: the
mean ground-truth median over the mean prediction median, both over the set's good frames; it
needs a first pass over the set) or 'none'.
"""

from __future__ import annotations

import collections
import csv
import dataclasses
import os
from typing import Callable, Dict, Iterable, List, Mapping, Optional, Sequence, Tuple, Union

import numpy as np

from vid2depth_indoor.config import EvalConfig
from vid2depth_indoor.data import format as data_format
from vid2depth_indoor.evaluation import metrics
from vid2depth_indoor.evaluation.rgbd import EvalFrame, FormatError

CONSTANT_BASELINE_NAME = 'constant depth (median-scaled)'

STATUS_OK = 'ok'
STATUS_MISSING_PREDICTION = 'missing_prediction'
STATUS_UNREADABLE_PREDICTION = 'unreadable_prediction'
STATUS_BAD_SHAPE = 'bad_shape'
STATUS_SIZE_MISMATCH = 'size_mismatch'
STATUS_NON_FINITE = 'non_finite_prediction'
STATUS_NON_POSITIVE = 'non_positive_prediction'
STATUS_MISSING_GROUND_TRUTH = 'missing_ground_truth'
STATUS_UNREADABLE_GROUND_TRUTH = 'unreadable_ground_truth'
STATUS_GROUND_TRUTH_SIZE = 'ground_truth_size_mismatch'
STATUS_EMPTY_MASK = 'empty_mask'
STATUS_EVALUATION_ERROR = 'evaluation_error'

CSV_COLUMNS = ('method', 'timestamp', 'status', 'detail', 'valid_pixels', 'scale') + \
    metrics.METRIC_NAMES


class PredictionError(ValueError):
  """A prediction exists but cannot be used (unreadable file); the message says which."""


PredictFn = Callable[[EvalFrame], Optional[np.ndarray]]


class PredictionDir:
  """A prediction set on disk: `<dir>/<rgb timestamp>.npy`, float depth at model resolution."""

  def __init__(self, directory: str):
    if not os.path.isdir(directory):
      raise FormatError(f'{directory}: prediction folder not found (it should hold one '
                        '<rgb timestamp>.npy per test frame)')
    self.directory = directory

  def path(self, timestamp: str) -> str:
    return os.path.join(self.directory, f'{timestamp}.npy')

  def __call__(self, frame: EvalFrame) -> Optional[np.ndarray]:
    path = self.path(frame.timestamp)
    if not os.path.exists(path):
      return None
    try:
      return np.load(path, allow_pickle=False)
    except (OSError, ValueError, EOFError) as e:
      raise PredictionError(f'{path}: not a readable .npy array ({e})') from e

  def shape_of(self, frame: EvalFrame) -> Optional[Tuple[int, ...]]:
    """The stored array's shape, read from the .npy header only (None if absent/unreadable)."""
    try:
      return tuple(np.load(self.path(frame.timestamp), mmap_mode='r',
                           allow_pickle=False).shape)
    except (OSError, ValueError, EOFError):
      return None


class ConstantPrediction:
  """The constant-depth baseline: a 1x1 map of 1 m, i.e. the same depth everywhere.

  Under per-image median scaling it becomes the ground truth's median of each image, the score
  a model has to beat to have learnt any structure.
  """

  shape = (1, 1)

  def __call__(self, frame: EvalFrame) -> np.ndarray:
    del frame
    return np.ones(self.shape, dtype=np.float32)


PredictionSource = Union[str, os.PathLike, Mapping[str, np.ndarray], PredictFn]


def image_predict_fn(depth_fn: Callable[[np.ndarray], np.ndarray], img_height: int,
                     img_width: int) -> PredictFn:
  """A predict_fn from a model that maps one image to depth (a SavedModel, an ELWF pipeline).

  The frame's colour image is resized to the model resolution with the project's one image
  resize (vid2depth_indoor.data.format.resize_image, PIL bilinear on uint8, as gen_data).

  Args:
    depth_fn: uint8 [img_height, img_width, 3] -> float depth [img_height, img_width] (or with
      a trailing 1), metres.
    img_height: the model's input height.
    img_width: the model's input width.

  Returns:
    predict_fn(frame) for evaluate_predictions.
  """
  def predict(frame: EvalFrame) -> np.ndarray:
    image = data_format.resize_image(frame.load_rgb(), img_width, img_height)
    return np.asarray(depth_fn(image))

  return predict


def as_predict_fn(source: PredictionSource) -> PredictFn:
  """A callable for any accepted prediction source (folder path, mapping or callable)."""
  if isinstance(source, (str, os.PathLike)):
    return PredictionDir(os.fspath(source))
  if isinstance(source, Mapping):
    return lambda frame: source.get(frame.timestamp)
  if callable(source):
    return source
  raise TypeError(f'a prediction source is a folder, a mapping or a callable, got {source!r}')


@dataclasses.dataclass
class FrameRow:
  """One frame's outcome for one method (a CSV row).

  Attributes:
    method: the prediction set's name.
    timestamp: the frame's rgb timestamp.
    status: 'ok' or the reason the frame was skipped (STATUS_* constants).
    detail: a human-readable explanation for a skipped frame.
    valid_pixels: ground-truth pixels in the depth range.
    scale: the factor applied to the prediction.
    errors: compute_errors' dict (empty when skipped).
  """
  method: str
  timestamp: str
  status: str
  detail: str = ''
  valid_pixels: int = 0
  scale: float = float('nan')
  errors: Dict[str, float] = dataclasses.field(default_factory=dict)

  def as_csv(self) -> Dict[str, object]:
    row = {'method': self.method, 'timestamp': self.timestamp, 'status': self.status,
           'detail': self.detail, 'valid_pixels': self.valid_pixels,
           'scale': '' if np.isnan(self.scale) else f'{self.scale:.6g}'}
    for key in metrics.METRIC_NAMES:
      row[key] = f'{self.errors[key]:.6f}' if key in self.errors else ''
    return row


@dataclasses.dataclass
class DepthSummary:
  """A method's figures over a test set.

  Attributes:
    method: the prediction set's name.
    errors: {metric: mean over the used frames} (NaN when none was used).
    frames_used: frames that entered the averages.
    frames_skipped: frames reported and left out.
    skipped: {status: count} of the skipped frames.
    scaling: the scaling mode applied.
    global_scale: the 'gt_mean' factor (NaN for other modes).
  """
  method: str
  errors: Dict[str, float]
  frames_used: int
  frames_skipped: int
  skipped: Dict[str, int]
  scaling: str
  global_scale: float = float('nan')


def _normalise_prediction(array) -> np.ndarray:
  """float [h, w] from [h, w], [h, w, 1], [1, h, w] or [1, h, w, 1]; PredictionError otherwise."""
  array = np.asarray(array)
  shape = array.shape
  if array.ndim == 4 and shape[0] == 1 and shape[3] == 1:
    array = array[0, :, :, 0]
  elif array.ndim == 3 and shape[2] == 1:
    array = array[:, :, 0]
  elif array.ndim == 3 and shape[0] == 1:
    array = array[0]
  if array.ndim != 2 or min(array.shape) < 1:
    raise PredictionError(f'shape {shape} is not a depth map [h, w] (or [h, w, 1])')
  if not np.issubdtype(array.dtype, np.floating):
    raise PredictionError(f'dtype {array.dtype} is not floating point depth in metres')
  return array


class _Checked:
  """A frame's prediction after the checks that do not need ground truth."""

  def __init__(self, status: str, detail: str = '', depth: Optional[np.ndarray] = None):
    self.status = status
    self.detail = detail
    self.depth = depth


def _expected_shape(frames: Sequence[EvalFrame], predict_fn: PredictFn, config: EvalConfig,
                    explicit: Optional[Tuple[int, int]]) -> Optional[Tuple[int, int]]:
  if explicit is not None:
    return tuple(explicit)
  if config.img_height > 0:
    return (config.img_height, config.img_width)
  if isinstance(predict_fn, ConstantPrediction):
    return predict_fn.shape
  if isinstance(predict_fn, PredictionDir):
    # The most common size, read from the .npy headers (cheap), so that one odd file cannot
    # make every other frame a mismatch.
    shapes = collections.Counter()
    for frame in frames:
      shape = predict_fn.shape_of(frame)
      if shape is None:
        continue
      try:
        shapes[_normalise_prediction(np.empty(shape, np.float32)).shape] += 1
      except PredictionError:
        continue
    return shapes.most_common(1)[0][0] if shapes else None
  return None  # A callable: the first good prediction decides.


def _check_prediction(frame: EvalFrame, predict_fn: PredictFn,
                      expected: List[Optional[Tuple[int, int]]]) -> _Checked:
  try:
    raw = predict_fn(frame)
  except PredictionError as e:
    return _Checked(STATUS_UNREADABLE_PREDICTION, str(e))
  if raw is None:
    where = (f' ({predict_fn.path(frame.timestamp)} not found)'
             if isinstance(predict_fn, PredictionDir) else '')
    return _Checked(STATUS_MISSING_PREDICTION, f'no prediction for {frame.timestamp}{where}')
  try:
    depth = _normalise_prediction(raw)
  except PredictionError as e:
    return _Checked(STATUS_BAD_SHAPE, str(e))
  if expected[0] is None:
    expected[0] = depth.shape
  if depth.shape != expected[0]:
    return _Checked(STATUS_SIZE_MISMATCH,
                    f'prediction is {depth.shape[1]}x{depth.shape[0]} (WxH), the set is '
                    f'{expected[0][1]}x{expected[0][0]}')
  if not np.all(np.isfinite(depth)):
    return _Checked(STATUS_NON_FINITE,
                    f'{int(np.sum(~np.isfinite(depth)))} non-finite prediction values')
  if not np.all(depth > 0):
    return _Checked(STATUS_NON_POSITIVE,
                    f'{int(np.sum(depth <= 0))} prediction values <= 0 (depth must be > 0)')
  return _Checked(STATUS_OK, depth=depth)


def _load_ground_truth(frame: EvalFrame, config: EvalConfig):
  """(gt, mask) or (None, (status, detail)).

  No depth listed or no such file: missing; a file that does not decode as a 16-bit PNG (e.g.
  truncated): unreadable; a depth map of another size than the frame's colour image (read from
  its header; not checked without one): not registered to it, so not scored.
  """
  if frame.depth_path is not None and not os.path.exists(frame.depth_path):
    return None, (STATUS_MISSING_GROUND_TRUTH, f'{frame.depth_path}: no such depth PNG')
  try:
    gt = frame.load_depth(config.depth_scale)
  except FormatError as e:
    status = STATUS_MISSING_GROUND_TRUTH if frame.depth_path is None else \
        STATUS_UNREADABLE_GROUND_TRUTH
    return None, (status, str(e))
  if frame.rgb_path is not None:
    try:
      width, height = data_format.image_size(frame.rgb_path)
    except FormatError:
      width, height = gt.shape[1], gt.shape[0]  # No colour image to compare with.
    if (height, width) != gt.shape:
      return None, (STATUS_GROUND_TRUTH_SIZE,
                    f'{frame.depth_path}: depth map is {gt.shape[1]}x{gt.shape[0]}, its colour '
                    f'frame {frame.rgb_path} {width}x{height} (not registered to it)')
  mask = metrics.valid_mask(gt, config.min_depth, config.max_depth)
  if not mask.any():
    return None, (STATUS_EMPTY_MASK, f'no ground-truth pixel in ({config.min_depth}, '
                                     f'{config.max_depth}) m')
  return (gt, mask), None


def _frame_medians(gt, mask, depth) -> Tuple[float, float]:
  pred = metrics.resize_prediction(depth, gt.shape[0], gt.shape[1])
  return float(np.median(gt[mask])), float(np.median(pred[mask]))


def evaluate_predictions(frames: Sequence[EvalFrame], source: PredictionSource,
                         config: EvalConfig, name: str = 'prediction',
                         expected_shape: Optional[Tuple[int, int]] = None,
                         scaling: Optional[str] = None
                         ) -> Tuple[DepthSummary, List[FrameRow]]:
  """Evaluates one prediction set on a test set with the protocol of metrics.py.

  Args:
    frames: the test frames (rgbd.load_test_frames and friends).
    source: a prediction folder, a {timestamp: depth} mapping, a predict_fn(frame) -> depth or
      None, or ConstantPrediction().
    config: depth range, depth-PNG scale, scaling mode and model resolution.
    name: the method's name in the rows and the table.
    expected_shape: (h, w) every prediction must have; default: config's img_height/img_width,
      else the most common size in a folder, else the first prediction's.
    scaling: overrides config.scaling ('median', 'gt_mean' or 'none').

  Returns:
    (summary, one row per frame in frame order).
  """
  scaling = scaling or config.scaling
  if scaling not in ('median', 'gt_mean', 'none'):
    raise ValueError(f'scaling={scaling!r} is not one of median, gt_mean, none')
  predict_fn = as_predict_fn(source)
  expected = [_expected_shape(frames, predict_fn, config, expected_shape)]
  global_scale = float('nan')
  cache: Optional[Dict[str, np.ndarray]] = None

  if scaling == 'gt_mean':
    # First pass: the medians of every good frame; predictions other than files are kept so
    # that a model does not run twice.
    cache = None if isinstance(predict_fn, (PredictionDir, ConstantPrediction)) else {}
    gt_medians, pred_medians = [], []
    for frame in frames:
      checked = _check_prediction(frame, predict_fn, expected)
      if checked.status != STATUS_OK:
        continue
      if cache is not None:
        cache[frame.timestamp] = checked.depth
      loaded, _ = _load_ground_truth(frame, config)
      if loaded is None:
        continue
      gt_median, pred_median = _frame_medians(*loaded, checked.depth)
      gt_medians.append(gt_median)
      pred_medians.append(pred_median)
    if pred_medians:
      global_scale = float(np.mean(gt_medians)) / float(np.mean(pred_medians))
    if cache is not None:
      cached, fallback = cache, predict_fn
      predict_fn = lambda frame: cached.get(frame.timestamp) if frame.timestamp in cached \
          else fallback(frame)

  rows: List[FrameRow] = []
  used: List[Dict[str, float]] = []
  for frame in frames:
    checked = _check_prediction(frame, predict_fn, expected)
    if checked.status != STATUS_OK:
      rows.append(FrameRow(name, frame.timestamp, checked.status, checked.detail))
      continue
    loaded, failure = _load_ground_truth(frame, config)
    if loaded is None:
      rows.append(FrameRow(name, frame.timestamp, failure[0], failure[1]))
      continue
    gt, mask = loaded
    if scaling == 'median':
      factor = None
    elif scaling == 'gt_mean':
      factor = global_scale
    else:
      factor = 1.0
    try:
      result = metrics.evaluate_depth_map(gt, checked.depth, config.min_depth, config.max_depth,
                                          scale=factor)
    except metrics.EvaluationError as e:
      rows.append(FrameRow(name, frame.timestamp, STATUS_EVALUATION_ERROR, str(e)))
      continue
    errors = {key: result[key] for key in metrics.METRIC_NAMES}
    rows.append(FrameRow(name, frame.timestamp, STATUS_OK, '', result['valid_pixels'],
                         result['scale'], errors))
    used.append(errors)

  skipped = collections.Counter(row.status for row in rows if row.status != STATUS_OK)
  summary = DepthSummary(method=name, errors=metrics.mean_errors(used), frames_used=len(used),
                         frames_skipped=sum(skipped.values()), skipped=dict(skipped),
                         scaling=scaling, global_scale=global_scale)
  return summary, rows


def evaluate_constant_baseline(frames: Sequence[EvalFrame], config: EvalConfig
                               ) -> Tuple[DepthSummary, List[FrameRow]]:
  """The constant-depth baseline, always median-scaled (whatever config.scaling says)."""
  return evaluate_predictions(frames, ConstantPrediction(), config, CONSTANT_BASELINE_NAME,
                              expected_shape=ConstantPrediction.shape, scaling='median')


def evaluate_methods(frames: Sequence[EvalFrame], sources: Mapping[str, PredictionSource],
                     config: EvalConfig, include_baseline: bool = True
                     ) -> Tuple[List[DepthSummary], List[FrameRow]]:
  """Evaluates several prediction sets; the constant baseline first unless turned off.

  Returns:
    (summaries in table order, every frame row of every method).
  """
  summaries, rows = [], []
  if include_baseline:
    summary, method_rows = evaluate_constant_baseline(frames, config)
    summaries.append(summary)
    rows.extend(method_rows)
  for name, source in sources.items():
    summary, method_rows = evaluate_predictions(frames, source, config, name)
    summaries.append(summary)
    rows.extend(method_rows)
  return summaries, rows


def write_csv(path: str, columns: Sequence[str], rows: Iterable) -> None:
  """Writes rows (objects with .as_csv() -> {column: text}) under a header, atomically."""
  directory = os.path.dirname(os.path.abspath(path))
  os.makedirs(directory, exist_ok=True)
  tmp = path + '.tmp'
  with open(tmp, 'w', newline='') as f:
    writer = csv.DictWriter(f, fieldnames=list(columns))
    writer.writeheader()
    for row in rows:
      writer.writerow(row.as_csv())
  os.replace(tmp, path)


def write_frame_csv(path: str, rows: Iterable[FrameRow]) -> None:
  """Writes the per-frame rows (CSV_COLUMNS) atomically."""
  write_csv(path, CSV_COLUMNS, rows)
