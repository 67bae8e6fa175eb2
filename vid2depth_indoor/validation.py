"""Validation against ground-truth depth while training (SfMLearner-PyTorch's --with-gt).

`train.py --val_list=<gen_data test.txt>` makes train_lib's loop call `Validator.validate` every
`--val_freq` steps and at the last step. A validation runs the depth network in inference mode
(batch norm on its moving statistics, `training=False`, as export.py's SavedModel does) on
`--val_max_frames` frames with ground-truth depth spread evenly over the list, decoded and resized
once at start-up with the project's one resize (data/format.resize_image, as
evaluation/depth.image_predict_fn does). The predictions are scored by
evaluation/depth.evaluate_predictions (median scaling, the metric protocol of INTERFACES.md)
beside the constant-depth baseline, scored once per run. Each validation:
  - logs one line: `val step 500 | AbsRel 0.201 (constant 0.227) | RMSE 0.450 (0.480) |
    d<1.25 0.610 (0.580) | best 0.195 at 400 | 64 frames, 2.1 s`;
  - writes TensorBoard scalars val/<metric> and val/constant_<metric> (metrics.METRIC_NAMES);
  - appends a row to <checkpoint_dir>/val_history.csv, which a resumed run reads back;
  - keeps the best model by AbsRel in <checkpoint_dir>/best/ (a checkpoint and config.json:
    export.py --checkpoint_dir=<checkpoint_dir>/best and checkpoints.load_trained_model load it);
  - redraws <checkpoint_dir>/learning_curve.png (needs matplotlib: the `charts` extra).
Every file is replaced atomically (written aside, then renamed; the best checkpoint through a
CheckpointManager, whose state file points at a complete checkpoint only).
"""

from __future__ import annotations

import csv
import dataclasses
import math
import os
import time
from typing import Callable, Dict, List, Optional, Sequence

import numpy as np
import tensorflow as tf

from vid2depth_indoor import checkpoints
from vid2depth_indoor import config as config_lib
from vid2depth_indoor.data import format as data_format
from vid2depth_indoor.evaluation import depth as depth_eval
from vid2depth_indoor.evaluation import metrics
from vid2depth_indoor.evaluation import rgbd

LogFn = Callable[[str], None]

BEST_DIRNAME = 'best'
HISTORY_FILENAME = 'val_history.csv'
CURVE_FILENAME = 'learning_curve.png'
BATCH_SIZE = 8
"""Frames per depth-network call: one fixed shape, so the tf.function traces once."""

HISTORY_COLUMNS = (('step',) + metrics.METRIC_NAMES + ('frames',) +
                   tuple(f'constant_{name}' for name in metrics.METRIC_NAMES))
NO_MATPLOTLIB = (f'{CURVE_FILENAME} not drawn: matplotlib is not installed '
                 '(pip install -e .[charts])')


class ValidationError(ValueError):
  """The validation set cannot be used (one line: the file and the fix)."""


@dataclasses.dataclass
class ValidationSet:
  """The frames validated on, with their images decoded once.

  Attributes:
    test_list: the list they come from.
    frames: the chosen frames (those with a ground-truth depth path), list order.
    images: uint8 [N, H, W, 3], each frame's colour image at the model resolution; a frame whose
      image could not be read holds zeros and is left out (see `unreadable`).
    unreadable: {timestamp: one-line reason} of the frames whose image could not be read.
    frames_with_depth: how many frames of the list have ground-truth depth.
  """
  test_list: str
  frames: List[rgbd.EvalFrame]
  images: np.ndarray
  unreadable: Dict[str, str]
  frames_with_depth: int


def spread_evenly(count: int, max_count: int) -> List[int]:
  """`max_count` indices spread evenly over range(count), first and last included (0: all)."""
  if max_count <= 0 or max_count >= count:
    return list(range(count))
  if max_count == 1:
    return [count // 2]
  return sorted({int(round(i)) for i in np.linspace(0, count - 1, max_count)})


def load_validation_set(test_list: str, max_frames: int, img_height: int,
                        img_width: int) -> ValidationSet:
  """Chooses the frames with ground-truth depth and decodes their images at model resolution.

  Raises:
    ValidationError: the list is missing or malformed, or no frame has ground-truth depth.
  """
  where = f'--val_list={test_list}'
  if not os.path.exists(test_list):
    raise ValidationError(f'{where}: no such file; pass a gen_data test list '
                          '(<data_dir>/test.txt) or leave --val_list empty to train without '
                          'validation')
  try:
    _, frames = rgbd.load_test_frames(test_list)  # every block's frames, absolute paths
  except rgbd.FormatError as e:
    raise ValidationError(f'{where}: {e}') from e
  with_depth = [frame for frame in frames if frame.depth_path is not None]
  if not with_depth:
    raise ValidationError(f'{where}: none of its {len(frames)} frames has ground-truth depth; '
                          'validate on a test list of a sequence with depth (gen_data writes '
                          'the depth path of each test frame it can associate)')
  chosen = [with_depth[i] for i in spread_evenly(len(with_depth), max_frames)]
  images = np.zeros([len(chosen), img_height, img_width, 3], np.uint8)
  unreadable = {}
  for i, frame in enumerate(chosen):
    try:
      images[i] = data_format.resize_image(frame.load_rgb(), img_width, img_height)
    except rgbd.FormatError as e:
      unreadable[frame.timestamp] = str(e)
  return ValidationSet(test_list, chosen, images, unreadable, len(with_depth))


@dataclasses.dataclass
class HistoryRow:
  """One validation: the step, the model's errors, frames used and the constant's errors."""
  step: int
  errors: Dict[str, float]
  frames: int
  constant: Dict[str, float]

  def as_csv(self) -> Dict[str, str]:
    row = {'step': str(self.step), 'frames': str(self.frames)}
    for name in metrics.METRIC_NAMES:
      row[name] = f'{self.errors[name]:.6f}'
      row[f'constant_{name}'] = f'{self.constant[name]:.6f}'
    return row


def read_history(path: str) -> List[HistoryRow]:
  """The rows of val_history.csv ([] if there is none); malformed rows are skipped."""
  if not os.path.exists(path):
    return []
  rows = []
  with open(path, newline='') as f:
    for record in csv.DictReader(f):
      try:
        rows.append(HistoryRow(
            step=int(record['step']), frames=int(record['frames']),
            errors={name: float(record[name]) for name in metrics.METRIC_NAMES},
            constant={name: float(record[f'constant_{name}']) for name in metrics.METRIC_NAMES}))
      except (KeyError, TypeError, ValueError):
        continue
  return rows


def write_history(path: str, rows: Sequence[HistoryRow]) -> None:
  """Rewrites val_history.csv atomically (rows are few: one per validation)."""
  depth_eval.write_csv(path, HISTORY_COLUMNS, rows)


def best_row(rows: Sequence[HistoryRow]) -> Optional[HistoryRow]:
  """The row with the lowest finite AbsRel (the earliest among equals), or None."""
  finite = [row for row in rows if math.isfinite(row.errors['abs_rel'])]
  return min(finite, key=lambda row: row.errors['abs_rel']) if finite else None


def _import_figure():
  """matplotlib's Figure and its Agg canvas (no pyplot, no global backend); None if absent."""
  try:
    from matplotlib.backends.backend_agg import FigureCanvasAgg  # pylint: disable=import-outside-toplevel
    from matplotlib.figure import Figure  # pylint: disable=import-outside-toplevel
  except ImportError:
    return None
  return Figure, FigureCanvasAgg


def draw_learning_curve(path: str, rows: Sequence[HistoryRow]) -> bool:
  """AbsRel and delta<1.25 against step, the constant's as horizontal lines; atomic.

  A step validated twice (a resumed run repeats the steps after its last checkpoint) is drawn
  with its latest value.

  Returns:
    False (and draws nothing) when matplotlib is not installed.
  """
  imported = _import_figure()
  if imported is None:
    return False
  figure_cls, canvas_cls = imported
  latest = {row.step: row for row in rows}
  steps = sorted(latest)
  figure = figure_cls(figsize=(9, 3.6), dpi=100)
  canvas_cls(figure)
  panels = (('abs_rel', 'AbsRel (lower is better)'), ('a1', 'δ < 1.25 (higher is better)'))
  for k, (name, title) in enumerate(panels):
    axes = figure.add_subplot(1, 2, k + 1)
    axes.plot(steps, [latest[s].errors[name] for s in steps], 'o-', color='tab:blue',
              markersize=3, label='model (inference mode)')
    axes.axhline(latest[steps[-1]].constant[name], color='tab:gray', linestyle='--',
                 label='constant depth')
    axes.set_title(title)
    axes.set_xlabel('step')
    axes.grid(True, alpha=0.3)
    axes.legend(fontsize='small')
  figure.tight_layout()
  tmp = path + '.tmp'
  figure.savefig(tmp, format='png')
  os.replace(tmp, path)
  return True


def format_line(row: HistoryRow, best: HistoryRow, seconds: float) -> str:
  """The console line of one validation."""
  e, c = row.errors, row.constant
  return (f'val step {row.step} | AbsRel {e["abs_rel"]:.3f} (constant {c["abs_rel"]:.3f}) | '
          f'RMSE {e["rmse"]:.3f} ({c["rmse"]:.3f}) | d<1.25 {e["a1"]:.3f} ({c["a1"]:.3f}) | '
          f'best {best.errors["abs_rel"]:.3f} at {best.step} | {row.frames} frames, '
          f'{seconds:.1f} s')


def _skipped_note(summary: depth_eval.DepthSummary, rows: Sequence[depth_eval.FrameRow],
                  total: int) -> Optional[str]:
  """One line naming the frames the evaluation library left out, or None."""
  bad = [row for row in rows if row.status != depth_eval.STATUS_OK]
  if not bad:
    return None
  counts = ', '.join(f'{status} {n}' for status, n in sorted(summary.skipped.items()))
  return (f'validation: {len(bad)} of {total} frames left out ({counts}); first: '
          f'{bad[0].timestamp}: {bad[0].detail}')


class Validator:
  """Validates one model during one run; owns the history, best/ and the learning curve."""

  def __init__(self, model, validation_set: ValidationSet,
               experiment: config_lib.ExperimentConfig, checkpoint_dir: str, writer,
               step: tf.Variable, log: LogFn, eval_config: Optional[config_lib.EvalConfig] = None):
    """Scores the constant baseline and reads back the history of a resumed run.

    Raises:
      ValidationError: no chosen frame can be evaluated (unreadable images or depth).
    """
    data = experiment.data
    self._model = model
    self._set = validation_set
    self._experiment = experiment
    self._writer = writer
    self._log = log
    self._shape = (data.img_height, data.img_width)
    self._eval_config = eval_config or config_lib.EvalConfig(
        img_height=data.img_height, img_width=data.img_width)
    self.checkpoint_dir = checkpoint_dir
    self.best_dir = os.path.join(checkpoint_dir, BEST_DIRNAME)
    self.history_path = os.path.join(checkpoint_dir, HISTORY_FILENAME)
    self.curve_path = os.path.join(checkpoint_dir, CURVE_FILENAME)
    self._warned_no_matplotlib = False
    self._best_manager = tf.train.CheckpointManager(  # The config beside the weights too.
        tf.train.Checkpoint(model=model, step=step, **{
            checkpoints.CONFIG_ATTRIBUTE: checkpoints.config_variable(experiment)}),
        self.best_dir, max_to_keep=1, checkpoint_name='model')

    frames = validation_set.frames
    # The constant is scored on the frames the model can be scored on: those with an image.
    constant, rows = depth_eval.evaluate_constant_baseline(
        [f for f in frames if f.timestamp not in validation_set.unreadable], self._eval_config)
    if not any(row.status == depth_eval.STATUS_OK for row in rows):
      first = next((r for r in rows if r.status != depth_eval.STATUS_OK), None)
      reason = (f'{first.timestamp}: {first.detail}' if first else
                next(iter(validation_set.unreadable.values())))
      raise ValidationError(f'--val_list={validation_set.test_list}: none of the {len(frames)} '
                            f'validation frames can be evaluated ({reason}); check the paths of '
                            'the list\'s sequence folder')
    self.constant = constant.errors
    self.history = read_history(self.history_path)
    self.best = best_row(self.history)
    if self.best is not None and not self._same_frames(self.history[-1]):
      log(f'note: {self.history_path} was scored on other frames (constant AbsRel '
          f'{self.history[-1].constant["abs_rel"]:.4f} there, {self.constant["abs_rel"]:.4f} now); '
          'the best so far starts afresh')
      self.best = None
    elif self.best is not None and self._best_manager.latest_checkpoint is None:
      log(f'note: {self.best_dir} holds no checkpoint; the best so far starts afresh')
      self.best = None
    self._predict_batch = tf.function(
        self._depth_of_batch, autograph=False,
        input_signature=[tf.TensorSpec([BATCH_SIZE, *self._shape, 3], tf.uint8)])
    with_depth = validation_set.frames_with_depth
    log(f'validating on {len(frames)} of the {with_depth} frames with depth in '
        f'{validation_set.test_list} every {experiment.train.val_freq} steps; constant depth: '
        f'AbsRel {self.constant["abs_rel"]:.3f}, RMSE {self.constant["rmse"]:.3f}, '
        f'd<1.25 {self.constant["a1"]:.3f}'
        + (f'; best so far {self.best.errors["abs_rel"]:.3f} at step {self.best.step}'
           if self.best else ''))
    self._note_left_out(constant, rows)

  def _same_frames(self, row: HistoryRow) -> bool:
    return math.isclose(row.constant['abs_rel'], self.constant['abs_rel'], rel_tol=1e-4,
                        abs_tol=1e-6)

  def _note_left_out(self, summary, rows) -> None:
    unreadable = self._set.unreadable
    if unreadable:
      first = next(iter(unreadable.items()))
      self._log(f'validation: {len(unreadable)} of {len(self._set.frames)} frames have no '
                f'readable image and are left out; first: {first[0]}: {first[1]}')
    note = _skipped_note(summary, rows, len(rows))
    if note:
      self._log(note)

  def _depth_of_batch(self, images: tf.Tensor) -> tf.Tensor:
    """uint8 [BATCH_SIZE, H, W, 3] -> float32 depth [BATCH_SIZE, H, W], batch norm frozen."""
    unit = tf.cast(images, tf.float32) * (1.0 / 255.0)  # export_lib.to_unit_float
    depth = self._model.predict_depth(unit, training=False)
    return tf.cast(depth, tf.float32)[..., 0]

  def predict(self) -> Dict[str, np.ndarray]:
    """{timestamp: float32 depth [H, W]} of every frame with a readable image."""
    images = self._set.images
    count = len(images)
    padded = -count % BATCH_SIZE  # The last batch repeats its last frame: one traced shape.
    if padded:
      images = np.concatenate([images, np.repeat(images[-1:], padded, axis=0)])
    depths = np.concatenate([self._predict_batch(images[i:i + BATCH_SIZE]).numpy()
                             for i in range(0, len(images), BATCH_SIZE)])[:count]
    return {frame.timestamp: depth for frame, depth in zip(self._set.frames, depths)
            if frame.timestamp not in self._set.unreadable}

  def due(self, step: int, last_step: int) -> bool:
    return step % self._experiment.train.val_freq == 0 or step == last_step

  def validate(self, step: int) -> HistoryRow:
    """Scores the model now; logs, writes the scalars, the history, best/ and the curve."""
    start = time.perf_counter()
    summary, _ = depth_eval.evaluate_predictions(
        self._set.frames, self.predict(), self._eval_config, name=f'step {step}',
        expected_shape=self._shape)
    row = HistoryRow(step=step, errors=summary.errors, frames=summary.frames_used,
                     constant=self.constant)
    if math.isfinite(row.errors['abs_rel']) and (
        self.best is None or row.errors['abs_rel'] < self.best.errors['abs_rel']):
      config_lib.save_config(self._experiment, self.best_dir)
      self._best_manager.save(checkpoint_number=step)
      self.best = row
    self.history.append(row)
    write_history(self.history_path, self.history)
    with self._writer.as_default(step=step):
      for name in metrics.METRIC_NAMES:
        tf.summary.scalar(f'val/{name}', row.errors[name])
        tf.summary.scalar(f'val/constant_{name}', self.constant[name])
      if self.best is not None:
        tf.summary.scalar('val/best_abs_rel', self.best.errors['abs_rel'])
    self._writer.flush()
    if not draw_learning_curve(self.curve_path, self.history) and (
        not self._warned_no_matplotlib):
      self._log(NO_MATPLOTLIB)
      self._warned_no_matplotlib = True
    self._log(format_line(row, self.best or row, time.perf_counter() - start))
    return row
