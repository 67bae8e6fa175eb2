"""The training loop: optimizer, checkpoints (atomic, resumable), summaries, progress, NaN guard.

`train(experiment)` is what `train.py` runs. A checkpoint directory holds the checkpoints (model
and optimizer state, step counter), `config.json` and the TensorBoard events (INTERFACES.md).
Restarting with the same checkpoint directory resumes from the latest checkpoint with the step
count and Adam's moments intact (vid2depth saved neither optimizer slot; see the README).
With TrainConfig.val_list the loop also validates against ground-truth depth (validation.py),
keeping `best/`, `val_history.csv` and `learning_curve.png` in the checkpoint directory.
"""

from __future__ import annotations

import contextlib
import dataclasses
import glob
import json
import math
import os
import random
import shutil
import threading
import time
from typing import Callable, Dict, Iterator, List, Optional

import numpy as np
import tensorflow as tf

from vid2depth_indoor import checkpoint_import
from vid2depth_indoor import checkpoints
from vid2depth_indoor import config as config_lib
from vid2depth_indoor import distribute
from vid2depth_indoor import model as model_lib
from vid2depth_indoor import output_dirs
from vid2depth_indoor import run_lock
from vid2depth_indoor import validation
from vid2depth_indoor.data import reader
from vid2depth_indoor.networks import conv_backward
from vid2depth_indoor.ops import icp

# Set by train.py's SIGTERM / first Ctrl-C handler: the loop stops after the step it is in, saves
# and raises KeyboardInterrupt. A KeyboardInterrupt raised by the handler itself can land inside
# TensorFlow's Python (a summary write, a checkpoint save), the likely cause of the aborts
# (SIGABRT) seen on the way out; between two steps nothing of TensorFlow's is half done.
STOP_REQUESTED = threading.Event()
DISTRIBUTED_ITERATORS = []
"""The input iterators of distributed runs, kept alive to the end of the process: destroying one
waited for tf.data's threads, idle, for 36-38 s in about half of the 2-step mirrored runs
measured (2 logical CPU devices; never with one device, and with autotuning off as well).
train.py ends such a process with app_flags.exit_at_once, so they are never destroyed."""

LogFn = Callable[[str], None]

# Config fields that fix what the weights are: a resumed run must agree on them.
_SHAPE_FIELDS = checkpoints.WEIGHT_FIELDS


# Defined in checkpoints.py (load_trained_model raises it); train() raises it too, and train.py
# and the tests catch it as train_lib.TrainingError. build_model is re-exported for the many
# scripts and tests that build a model through train_lib.
TrainingError = checkpoints.TrainingError
build_model = checkpoints.build_model


class TrainingDivergedError(TrainingError):
  """A loss term, gradient or variable became NaN or Inf (the message names the first and the
  last finite checkpoint); no non-finite update was applied and nothing non-finite was saved."""


@dataclasses.dataclass
class TrainResult:
  """What a finished (or stopped) run reports."""
  checkpoint_dir: str
  start_step: int
  final_step: int
  last_checkpoint: Optional[str]
  last_terms: Dict[str, float]
  steps_per_second: float
  batch_norm_gap_before: Optional[float] = None
  batch_norm_gap_after: Optional[float] = None


def set_seeds(seed: int) -> None:
  """vid2depth seeds TF, NumPy and Python's random with the same number (8964)."""
  random.seed(seed)
  np.random.seed(seed)
  tf.random.set_seed(seed)


def check_icp_available(experiment: config_lib.ExperimentConfig) -> None:
  """With icp_weight > 0 the 3D loss needs the compiled ICP op: fail at start-up, not mid-run."""
  if experiment.loss.icp_weight <= 0:
    return
  try:
    icp.icp_library()
  except ImportError as e:
    raise TrainingError(f'--icp_weight={experiment.loss.icp_weight} needs the ICP op: {e} '
                        '(or train with --icp_weight=0)') from e


def check_resume_config(experiment: config_lib.ExperimentConfig, checkpoint_dir: str,
                        log: LogFn) -> None:
  """Refuses to resume a run whose weights need other settings than this run's.

  The reference is the config stored in the latest checkpoint (checkpoints.config_variable);
  a config.json that disagrees with it is refused (edited, or another run's), and a missing one
  is written again from this run's config once it agrees with the checkpoint. A checkpoint
  that stores no config (written before they did) is checked against config.json, and refused
  where that is missing or unreadable too: nothing would tell its image size.

  A config.json with no checkpoint beside it (a first run that stopped before its first save,
  e.g. on strips of another size) protects nothing: it is rewritten.
  """
  latest = tf.train.latest_checkpoint(checkpoint_dir)
  if latest is None:
    return
  path = os.path.join(checkpoint_dir, config_lib.CONFIG_FILENAME)
  saved = None
  if os.path.lexists(path):
    try:
      with open(path) as f:
        saved = json.load(f)
      if not isinstance(saved, dict):
        raise ValueError('not a JSON object')
    except (OSError, ValueError) as e:
      log(f'warning: {path} is unreadable ({e}); it will be rewritten')
      saved = None
  stored = checkpoints.stored_config(latest)
  if stored is not None:
    if saved is not None:
      differences = checkpoints.weight_field_differences(saved, stored)
      if differences:
        raise TrainingError(checkpoints.config_json_disagreement(
            path, latest, differences,
            'put back the config.json written with it, or delete it (train.py writes it again '
            'from the checkpoint\'s config)'))
    else:
      log(f'note: {checkpoint_dir} has no readable {config_lib.CONFIG_FILENAME}; this run is '
          f'checked against the config stored in {latest} and writes it again')
    reference, source = stored, f'the config stored in {latest}'
  elif saved is not None:
    log(f'note: {latest} stores no config (written before checkpoints stored theirs); this run '
        f'is checked against {path}')
    reference, source = saved, path
  else:
    raise TrainingError(
        f'{path}: missing or unreadable, and {latest} stores no config (it was written before '
        'checkpoints stored theirs): the image size its weights were trained at is unknown; '
        'put back the config.json written with it, or use another --checkpoint_dir')
  new = experiment.to_dict()
  differences = checkpoints.weight_field_differences(new, reference)
  if differences:
    names = ', '.join(d[0] for d in differences)
    raise TrainingError(
        f'{checkpoint_dir} holds a run with {checkpoints.describe_values(differences, 2)} '
        f'({source}), but this run has {checkpoints.describe_values(differences, 1)}; use '
        f'another --checkpoint_dir or the same {names}')
  changed = sorted(f'{s}.{k}' for s in new for k in new[s]
                   if s in reference and isinstance(reference[s], dict) and k in reference[s]
                   and reference[s][k] != new[s][k])
  if changed:
    log(f'note: config differs from the saved run in {", ".join(changed)}; '
        'config.json is rewritten with this run\'s values')


def total_steps(experiment: config_lib.ExperimentConfig, steps_per_epoch: int) -> int:
  t = experiment.train
  return t.epochs * steps_per_epoch if t.epochs > 0 else t.train_steps


def _format_eta(seconds: float) -> str:
  if not math.isfinite(seconds):
    return '?'
  seconds = int(seconds)
  h, rem = divmod(seconds, 3600)
  m, s = divmod(rem, 60)
  return f'{h}h{m:02d}m' if h else f'{m}m{s:02d}s'


def _normalise_for_image(x: tf.Tensor) -> tf.Tensor:
  """Scales a [B, H, W, C] map to [0, 1] per image for tf.summary.image."""
  x = tf.cast(x, tf.float32)
  lo = tf.reduce_min(x, axis=[1, 2, 3], keepdims=True)
  hi = tf.reduce_max(x, axis=[1, 2, 3], keepdims=True)
  return (x - lo) / tf.maximum(hi - lo, 1e-12)


def write_summaries(writer, step: int, terms: Dict[str, float], maps: Dict[str, tf.Tensor],
                    outputs: model_lib.ModelOutput, image_stack: tf.Tensor,
                    steps_per_second: Optional[float], max_images: int = 2) -> None:
  """Scalars for every loss term; disparity, warp and mask images; ego-motion histograms.

  steps_per_second is None before the speed is measured (a run's first step): no speed scalar.
  """
  with writer.as_default(step=step):
    for name, value in terms.items():
      tf.summary.scalar(f'loss/{name}', value)
    if steps_per_second is not None:
      tf.summary.scalar('speed/steps_per_second', steps_per_second)
    seq_length = len(outputs.disparities)
    for i in range(seq_length):
      tf.summary.image(f'input/frame{i}', image_stack[:max_images, ..., 3 * i:3 * i + 3],
                       max_outputs=max_images)
      for s, disp in enumerate(outputs.disparities[i]):
        tf.summary.image(f'disparity/frame{i}/s{s}', _normalise_for_image(disp[:max_images]),
                         max_outputs=max_images)
        tf.summary.histogram(f'disparity_hist/frame{i}/s{s}', disp)
    for name, value in sorted(maps.items()):
      if value.shape.rank == 4 and value.shape[-1] in (1, 3):
        image = value[:max_images]
        image = tf.clip_by_value(image, 0.0, 1.0) if value.shape[-1] == 3 else (
            _normalise_for_image(image))
        tf.summary.image(name, image, max_outputs=max_images)
      else:
        tf.summary.histogram(name, value)
    names = ('tx', 'ty', 'tz', 'rx', 'ry', 'rz')
    for k in range(outputs.egomotion.shape[1]):
      for j, name in enumerate(names):
        tf.summary.histogram(f'egomotion/{k}/{name}', outputs.egomotion[:, k, j])
  writer.flush()


def make_checkpoint(model: model_lib.Vid2DepthModel, optimizer, step: tf.Variable,
                    config: Optional[tf.Variable] = None):
  """The training checkpoint; with `config` (checkpoints.config_variable) it stores the run's
  config beside the weights, in the same atomic save (restore without it: never restored)."""
  if config is None:
    return tf.train.Checkpoint(model=model, optimizer=optimizer, step=step)
  return tf.train.Checkpoint(model=model, optimizer=optimizer, step=step,
                             **{checkpoints.CONFIG_ATTRIBUTE: config})


def save_finite(manager: tf.train.CheckpointManager, checkpoint_number: int, model, optimizer,
                verified: set) -> str:
  """manager.save, after checking every model and optimizer variable is finite.

  Raises:
    TrainingDivergedError: a variable is NaN or Inf; nothing is written. The message names the
      variable and the last checkpoint that really is finite.
  """
  bad = checkpoints.first_non_finite_variable(list(model.variables) + list(optimizer.variables))
  if bad is not None:
    last_finite = (checkpoints.last_finite_checkpoint(manager.checkpoints, frozenset(verified))
                   or '(none)')
    raise TrainingDivergedError(
        f'step {checkpoint_number}: variable {bad!r} is NaN/Inf; not saving a checkpoint. The '
        f'last finite checkpoint is {last_finite}; lower --learning_rate or check the data, '
        'then rerun to resume from it')
  path = save_checkpoint(manager, checkpoint_number)
  verified.add(path)
  return path


def remove_stale_temp_files(checkpoint_dir: str, started: float, log: LogFn) -> List[str]:
  """Deletes `*_temp*` leftovers older than `started` in checkpoint_dir (and its best/).

  TensorFlow writes a checkpoint into `model-N_temp/` and merges it into `model-N.*` at the end;
  a save killed by SIGKILL or stopped by a full disk leaves that folder behind and no later
  save removes it. Only entries last modified before this run started go: a newer one belongs
  to a save in flight. Under distributed training only the chief may call this (a worker's save
  in progress looks the same).

  Returns:
    The paths deleted.
  """
  removed = []
  for folder in (checkpoint_dir, os.path.join(checkpoint_dir, 'best')):
    for path in sorted(glob.glob(os.path.join(glob.escape(folder), '*_temp*'))):
      try:
        if os.lstat(path).st_mtime >= started:
          continue
        if os.path.isdir(path) and not os.path.islink(path):
          shutil.rmtree(path)
        else:
          os.remove(path)
      except OSError as e:
        log(f'warning: cannot remove the stale checkpoint leftover {path} ({e.strerror})')
        continue
      removed.append(path)
  if removed:
    log(f'removed {len(removed)} stale checkpoint leftover{"s" if len(removed) > 1 else ""} of '
        f'an interrupted save: {", ".join(os.path.basename(p) for p in removed)}')
  return removed


def write_failure_reason(error: Exception) -> str:
  """One short line for a failed write: an OSError's reason ('the disk is full' for ENOSPC) or
  the first line of TensorFlow's message."""
  if isinstance(error, OSError):
    return output_dirs.describe_os_error(error)
  return (getattr(error, 'message', '') or type(error).__name__).strip().splitlines()[0]


class CheckpointSaveError(TrainingError):
  """A checkpoint could not be written (full disk, no permission); the message names the last
  intact checkpoint."""


def save_checkpoint(manager: tf.train.CheckpointManager, checkpoint_number: int) -> str:
  """manager.save, with a full disk (OSError ENOSPC, or ResourceExhaustedError as TensorFlow
  raises it) or a refused write as a one-line CheckpointSaveError naming the last intact
  checkpoint; the failed save's partial files are removed."""
  last_intact = manager.latest_checkpoint
  try:
    return manager.save(checkpoint_number=checkpoint_number)
  except (OSError, tf.errors.ResourceExhaustedError, tf.errors.PermissionDeniedError) as e:
    reason = write_failure_reason(e)
    prefix = os.path.join(manager.directory, f'model-{checkpoint_number}')
    if prefix != last_intact and prefix not in manager.checkpoints:
      for path in glob.glob(glob.escape(prefix) + '_temp*') + glob.glob(
          glob.escape(prefix) + '.*'):  # Not referenced by the checkpoint state: garbage.
        if os.path.isdir(path):
          shutil.rmtree(path, ignore_errors=True)
        else:
          with contextlib.suppress(OSError):
            os.remove(path)
    raise CheckpointSaveError(
        f'saving checkpoint {prefix} at step {checkpoint_number} failed ({reason}); training '
        f'stopped. The last intact checkpoint is {last_intact or "(none)"}; free disk space, '
        'then rerun the same command to resume from it') from None


def data_read_error(error: tf.errors.OpError, data_config: config_lib.DataConfig, step: int,
                    checkpoint: Optional[str], saved_now: bool) -> TrainingError:
  """The one-line error for a batch the input pipeline could not read.

  TensorFlow's message ('jpeg::Uncompress failed') names no file, so every strip of train.txt
  is decode-checked again (reader.bad_strips, about 1 ms each) to name the failing ones.

  Args:
    error: what next(batches) raised.
    data_config: the run's data config.
    step: steps done.
    checkpoint: the newest checkpoint (saved just before, if saved_now), or None.
    saved_now: whether `checkpoint` was saved for this failure (steps were done in this run).
  """
  try:
    bad = reader.bad_strips(data_config)
  except (ValueError, OSError) as e:
    what = str(e)
  else:
    if bad:
      what = reader.describe_bad_strips(bad)
    else:
      what = (f'{(error.message or type(error).__name__).splitlines()[0]}; every strip in '
              'train.txt decodes when read again (a file changed, or a transient read error)')
  if saved_now:
    kept = f'saved checkpoint {checkpoint} (step {step}) first'
  else:
    kept = f'no step was done in this run; the last checkpoint is {checkpoint or "(none)"}'
  return TrainingError(
      f'step {step + 1}: reading training data failed: {what}; {kept}. Rerun gen_data to '
      'rewrite the strip (or delete its line from train.txt), then rerun the same command to '
      'resume from the checkpoint')


def restore_for_resume(checkpoint: tf.train.Checkpoint, model: model_lib.Vid2DepthModel,
                       path: str, log: LogFn) -> None:
  """Restores model, optimizer and step; a checkpoint without optimizer state (e.g. written by
  import_vid2depth.py from an original checkpoint, which saved none) restores the model and
  step and says that Adam's moments start at zero."""
  status = checkpoint.restore(path)
  try:
    status.assert_existing_objects_matched()
  except AssertionError:
    saved = tf.train.load_checkpoint(path)
    if any(k.startswith('optimizer/') for k in saved.get_variable_to_shape_map()):
      raise TrainingError(f'{path} does not match this model (was it written by another '
                          'version or with other network settings?)') from None
    tf.train.Checkpoint(model=model).restore(path).assert_existing_objects_matched()
    log(f'note: {path} holds no optimizer state; Adam\'s moments start at zero')


def restore_pretrained(model: model_lib.Vid2DepthModel, path: str, log: LogFn) -> None:
  """Starts from the variables of `path`: one of our checkpoints (or its directory)."""
  if os.path.isdir(path):
    latest = tf.train.latest_checkpoint(path)
    if latest is None:
      raise TrainingError(f'--pretrained_ckpt={path}: no checkpoint in this directory')
    path = latest
  try:
    saved = tf.train.load_checkpoint(path)
  except (tf.errors.NotFoundError, tf.errors.DataLossError, ValueError) as e:
    raise TrainingError(f'--pretrained_ckpt={path}: not a readable checkpoint ({e})') from e
  keys = saved.get_variable_to_shape_map()
  if any(k.startswith('depth_prediction/') or k.startswith('pose_exp_net/') for k in keys):
    try:
      checkpoint_import.load_into_networks(path, model.depth_net, model.egomotion_net, log=log)
    except checkpoint_import.CheckpointImportError as e:
      raise TrainingError(f'--pretrained_ckpt={path}: {e}') from e
    return
  status = tf.train.Checkpoint(model=model).restore(path)
  status.expect_partial()
  log(f'initialised from {path} (model variables; optimizer and step start fresh)')


def _saved_at(manager: tf.train.CheckpointManager, step: int) -> bool:
  """Whether the manager already holds this run's checkpoint of `step`."""
  return os.path.join(manager.directory, f'model-{step}') in manager.checkpoints


def train(experiment: config_lib.ExperimentConfig, log: LogFn = print,
          max_steps_this_run: Optional[int] = None) -> TrainResult:
  """Trains (or resumes training) as the experiment config says.

  Args:
    experiment: the full config; experiment.train.checkpoint_dir must be set.
    log: where progress lines go.
    max_steps_this_run: stop after this many steps even if train_steps is not reached (tests
      use it to simulate an interrupted run).

  Returns:
    A TrainResult.

  Raises:
    TrainingError: bad configuration or data (one-line message).
    TrainingDivergedError: a loss term, gradient or variable became NaN or Inf (or the
      checkpoint to resume from holds one).
  """
  t = experiment.train
  if not t.checkpoint_dir:
    raise TrainingError('no checkpoint directory given (--checkpoint_dir)')
  conv_backward.set_mode(t.conv_backward)
  checkpoint_dir = t.checkpoint_dir
  started = time.time()
  try:  # Before any other TensorFlow op: logical CPU devices and collectives are set up first.
    strategy = distribute.make_strategy(t)
  except distribute.DistributionError as e:
    raise TrainingError(str(e)) from None
  chief = distribute.is_chief(strategy)
  try:
    output_dirs.make_dir(checkpoint_dir, '--checkpoint_dir')  # e.g. under a file: one line
  except output_dirs.OutputDirError as e:
    raise TrainingError(str(e)) from None
  # One training per checkpoint directory, held until train() returns or raises (the kernel
  # drops it if the process dies). Only the chief writes there, so only the chief locks it.
  lock = run_lock.DirectoryLock(checkpoint_dir, '--checkpoint_dir', log)
  if chief:
    try:
      lock.acquire()
    except run_lock.LockError as e:
      raise TrainingError(str(e)) from None
  try:
    return _train_in_locked_dir(experiment, log, max_steps_this_run, strategy, started)
  finally:
    lock.release()


def _train_in_locked_dir(experiment: config_lib.ExperimentConfig, log: LogFn,
                         max_steps_this_run: Optional[int], strategy, started: float
                         ) -> TrainResult:
  """train() once the strategy is set up and the checkpoint directory is locked."""
  t = experiment.train
  checkpoint_dir = t.checkpoint_dir
  chief = distribute.is_chief(strategy)
  replicas = strategy.num_replicas_in_sync
  check_icp_available(experiment)
  try:
    steps_per_epoch = reader.steps_per_epoch(distribute.global_data_config(experiment.data,
                                                                           strategy))
  except (ValueError, OSError) as e:
    raise TrainingError(str(e)) from e
  if steps_per_epoch < 1:
    per_step = experiment.data.batch_size * replicas
    raise TrainingError(f'{experiment.data.data_dir}/train.txt has fewer snippets than one step '
                        f'of {per_step} (--batch_size x {replicas} replicas); lower --batch_size '
                        'or add data')
  goal = total_steps(experiment, steps_per_epoch)
  validation_set = None
  if t.val_list:  # Read (and its images decoded) before the model is built: errors come fast.
    try:
      validation_set = validation.load_validation_set(
          t.val_list, t.val_max_frames, experiment.data.img_height, experiment.data.img_width)
    except validation.ValidationError as e:
      raise TrainingError(str(e)) from e
  check_resume_config(experiment, checkpoint_dir, log)
  if chief:  # Under multi-worker training only the chief writes into checkpoint_dir.
    try:
      config_lib.save_config(experiment, checkpoint_dir)
    except OSError as e:
      raise TrainingError(f'{checkpoint_dir}: cannot write {config_lib.CONFIG_FILENAME} '
                          f'({output_dirs.describe_os_error(e)})') from None
    remove_stale_temp_files(checkpoint_dir, started, log)

  set_seeds(t.seed)
  with strategy.scope():
    model = checkpoints.build_model(experiment)
    # A run of 0 steps takes no step, so its schedule is never read (cosine needs a length).
    optimizer = model_lib.make_optimizer(t, max(goal, 1))
    model.compile(optimizer=optimizer)
    optimizer.build(model.trainable_variables)
    step = tf.Variable(0, dtype=tf.int64, trainable=False, name='global_step')
  checkpoint = make_checkpoint(model, optimizer, step)
  save_dir = distribute.checkpoint_dir_for(strategy, checkpoint_dir)
  manager = tf.train.CheckpointManager(
      make_checkpoint(model, optimizer, step, checkpoints.config_variable(experiment)), save_dir,
      max_to_keep=t.keep_checkpoints, checkpoint_name='model')
  resume_from = tf.train.latest_checkpoint(checkpoint_dir)  # Every worker reads the chief's.
  if resume_from:
    restore_for_resume(checkpoint, model, resume_from, log)
    bad = checkpoints.first_non_finite_variable(list(model.variables) + list(optimizer.variables))
    if bad is not None:
      last_finite = checkpoints.last_finite_checkpoint(manager.checkpoints) or '(none)'
      raise TrainingDivergedError(
          f'{resume_from}: variable {bad!r} is NaN/Inf, so training cannot resume from it; the '
          f'last finite checkpoint is {last_finite}: delete the later ones (or use another '
          '--checkpoint_dir)')
    log(f'resuming from {resume_from} at step {int(step.numpy())}')
  elif t.pretrained_ckpt:
    restore_pretrained(model, t.pretrained_ckpt, log)
  start_step = int(step.numpy())

  # Reseed per start so that a resumed run does not replay the first run's batches.
  data_config = dataclasses.replace(experiment.data, seed=experiment.data.seed + start_step)

  def training_dataset(config: config_lib.DataConfig) -> tf.data.Dataset:
    return reader.make_dataset(config, num_scales=config_lib.NUM_SCALES, training=True, log=log,
                               translation_priors=experiment.loss.uses_translation_directions(),
                               translation_lengths=experiment.loss.uses_translation_lengths())

  try:
    if distribute.is_distributed(strategy):
      batches: Iterator = iter(distribute.distributed_dataset(strategy, data_config,
                                                              training_dataset))
      DISTRIBUTED_ITERATORS.append(batches)
    else:
      batches = iter(training_dataset(data_config))
  except (ValueError, OSError) as e:
    raise TrainingError(str(e)) from e

  train_step = distribute.make_train_step(model, strategy)
  writer = (tf.summary.create_file_writer(checkpoint_dir) if chief
            else tf.summary.create_noop_writer())
  save_freq = t.save_freq if t.save_freq > 0 else steps_per_epoch
  stop_at = goal if max_steps_this_run is None else min(goal, start_step + max_steps_this_run)
  batches_described = distribute.describe(strategy, t, experiment.data.batch_size)
  log(f'training {experiment.loss.loss_mode} mode at {experiment.data.img_width}x'
      f'{experiment.data.img_height}, {batches_described}, {experiment.data.seq_length} frames, '
      f'precision {experiment.model.precision}: steps '
      f'{start_step} -> {goal} ({steps_per_epoch} steps/epoch, checkpoint every {save_freq})')
  validator = None
  if validation_set is not None and chief:
    try:
      validator = validation.Validator(model, validation_set, experiment, checkpoint_dir, writer,
                                       step, log)
    except validation.ValidationError as e:
      raise TrainingError(str(e)) from e

  last_terms: Dict[str, float] = {}
  last_saved = manager.latest_checkpoint
  verified: set = set()  # Checkpoints this run saved after checking every variable is finite.
  timer_start = time.perf_counter()
  timed_steps = 0
  rate = float('nan')
  current = start_step
  try:
    while current < stop_at:
      try:
        batch = next(batches)
      except (tf.errors.InvalidArgumentError, tf.errors.NotFoundError,
              tf.errors.DataLossError) as e:
        # A strip damaged, truncated or removed since the decode check: keep the steps done, then
        # name the file, which TensorFlow's decode error does not.
        saved_now = current > start_step
        if saved_now and not _saved_at(manager, current):
          last_saved = save_finite(manager, current, model, optimizer, verified)
        raise data_read_error(e, data_config, current, last_saved, saved_now) from e
      terms, maps, outputs, gradients_finite = train_step(batch)
      step.assign_add(1)
      current += 1
      values = {name: float(v) for name, v in terms.items()}
      bad = [name for name, v in values.items() if not math.isfinite(v)]
      gradients_finite = gradients_finite.numpy()
      if bad or not gradients_finite.all():
        # train_step applied no update; name what went wrong and the last finite checkpoint.
        last_finite = (checkpoints.last_finite_checkpoint(manager.checkpoints,
                                                          frozenset(verified)) or '(none)')
        if bad:
          what = (f'loss term{"s" if len(bad) > 1 else ""} {", ".join(repr(b) for b in bad)} '
                  f'became {"/".join(sorted({str(values[b]) for b in bad}))}')
        else:
          names = [v.path for v, ok in zip(model.trainable_variables, gradients_finite)
                   if not ok]
          what = (f'the gradient of {names[0]!r} ({len(names)} of '
                  f'{len(gradients_finite)} variables) became NaN/Inf while every loss term is '
                  f'finite ({", ".join(f"{k} {v:.4g}" for k, v in values.items())})')
        raise TrainingDivergedError(
            f'step {current}: {what}; stopped before the update, without saving. The last '
            f'finite checkpoint is {last_finite}; lower --learning_rate or check the data '
            '(e.g. the intrinsics in its _cam.txt files), then rerun to resume from it')
      last_terms = values
      if current == start_step + 1:
        timer_start = time.perf_counter()  # The first step traces the graph: not timed.
        timed_steps = 0
      else:
        timed_steps += 1
        rate = timed_steps / max(time.perf_counter() - timer_start, 1e-9)
      if current % t.summary_freq == 0 or current == start_step + 1 or current == stop_at:
        detail = ' '.join(f'{k} {v:.4f}' for k, v in values.items() if k != 'total')
        speed = eta = ''
        if math.isfinite(rate):  # Measured from the second step of a run on (see above).
          speed = f' | {rate:.2f} steps/s'
          eta = f' | ETA {_format_eta((stop_at - current) / rate if rate > 0 else math.inf)}'
        log(f'step {current}/{goal}{speed} | loss {values["total"]:.4f} ({detail}){eta}')
        write_summaries(writer, current, values, maps, outputs,
                        distribute.first_local(strategy, batch['image_stack']),
                        rate if math.isfinite(rate) else None)
      if validator is not None and validator.due(current, stop_at):
        try:
          validator.validate(current)
        except (OSError, tf.errors.ResourceExhaustedError) as e:
          if not isinstance(e, OSError) and 'space' not in (e.message or '').lower():
            raise  # Out of memory, not out of disk.
          raise CheckpointSaveError(
              f'validation at step {current} could not write its files '
              f'({write_failure_reason(e)}); training stopped. The last intact '
              f'checkpoint is {manager.latest_checkpoint or "(none)"}; free disk space, then '
              'rerun the same command to resume from it') from None
      if current % save_freq == 0 and current < stop_at:
        last_saved = save_finite(manager, current, model, optimizer, verified)
      if STOP_REQUESTED.is_set():  # A signal asked to stop: here, between steps, it is safe.
        raise KeyboardInterrupt
  except KeyboardInterrupt:
    STOP_REQUESTED.clear()
    log(f'interrupted at step {current}; saving a checkpoint before exiting')
    if current > start_step and not _saved_at(manager, current):  # A stop right after a save.
      last_saved = save_finite(manager, current, model, optimizer, verified)
    raise
  if current > start_step or manager.latest_checkpoint is None:
    last_saved = save_finite(manager, current, model, optimizer, verified)

  result = TrainResult(checkpoint_dir=checkpoint_dir, start_step=start_step, final_step=current,
                       last_checkpoint=last_saved, last_terms=last_terms,
                       steps_per_second=rate if math.isfinite(rate) else 0.0)
  if t.recalibrate_bn_steps > 0 and current >= goal:
    if distribute.is_distributed(strategy):  # Recalibration runs on one device, in this process.
      batches = iter(training_dataset(data_config))
    probe = next(batches)['image_stack'][..., 3:6]
    result.batch_norm_gap_before = model_lib.train_inference_gap(model, probe)
    used = model_lib.recalibrate_batch_norm(model, batches, t.recalibrate_bn_steps, log)
    result.batch_norm_gap_after = model_lib.train_inference_gap(model, probe)
    log(f'batch-norm recalibrated over {used} batches: train-mode vs inference-mode disparity '
        f'differs by {100 * result.batch_norm_gap_before:.1f}% before, '
        f'{100 * result.batch_norm_gap_after:.1f}% after')
    result.last_checkpoint = save_finite(manager, current, model, optimizer, verified)
  if not chief:
    distribute.remove_worker_dir(strategy, save_dir, checkpoint_dir)
    result.last_checkpoint = None
    log(f'done at step {current}; {distribute.chief_name(strategy)} writes the checkpoints '
        f'into {checkpoint_dir}')
    return result
  log(f'done at step {current}; checkpoint {result.last_checkpoint}')
  return result
