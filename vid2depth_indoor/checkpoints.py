"""Building the model and reading our checkpoints back: the layer below train_lib and exporting.

The import layers (tests/test_import_layers.py keeps them acyclic):

  model, config  <-  checkpoints  <-  export_lib  <-  checkpoint_import  <-  train_lib

export_lib loads trained checkpoints, checkpoint_import builds a model to import into (and
exports it through export_lib), train_lib trains, resumes and initialises through the importer;
what they all need from one another lives here. TrainingError is defined here because
load_trained_model raises it; train_lib re-exports it as train_lib.TrainingError, the error of
train() that train.py and the tests catch (the same class, so catching either catches both).
"""

from __future__ import annotations

import contextlib
import json
import os
from typing import Any, Callable, Dict, List, Optional, Tuple

import keras
import numpy as np
import tensorflow as tf

from vid2depth_indoor import config as config_lib
from vid2depth_indoor import model as model_lib


class TrainingError(RuntimeError):
  """Training cannot start or had to stop (the message says why and what to do)."""


# Config fields that fix what the weights are: the image size (DispNet's variables do not depend
# on it, so a checkpoint cannot tell it by itself), the frames per snippet and the ego-motion
# ordering. A resumed run must agree on them, and so must a config.json beside a checkpoint.
WEIGHT_FIELDS = (('data', 'img_height'), ('data', 'img_width'), ('data', 'seq_length'),
                 ('model', 'legacy_mode'))
# What a restored model computes from its weights besides: an export (load_trained_model) also
# refuses a config.json that changes these from the checkpoint's (a resumed training may change
# them, and then stores its own values with its checkpoints).
MODEL_FIELDS = WEIGHT_FIELDS + (('model', 'disp_scaling'), ('model', 'min_disp'),
                                ('model', 'disp_activation'), ('model', 'egomotion_scaling'),
                                ('model', 'batch_norm_epsilon'))

# Every checkpoint that train.py, validation's best/ and the importer write holds the config of
# its weights as this string variable (the config's JSON): saved in the same atomic save as the
# weights, so the two cannot disagree after a crash. Checkpoints written before it have none.
CONFIG_ATTRIBUTE = 'config'
_CONFIG_TENSOR = f'{CONFIG_ATTRIBUTE}/.ATTRIBUTES/VARIABLE_VALUE'


def config_variable(experiment: config_lib.ExperimentConfig) -> tf.Variable:
  """The string variable a checkpoint stores `experiment` in (as tf.train.Checkpoint(config=...)).

  Never restored into: a resumed run stores its own config in its next checkpoint.
  """
  with tf.device('/cpu:0'):
    return tf.Variable(experiment.to_json(), dtype=tf.string, trainable=False,
                       name='training_config')


def stored_config(path: str) -> Optional[Dict[str, Any]]:
  """The config stored in checkpoint `path` (nested dicts, as config.json), or None if it has
  none (written before configs were stored, or not by this project).

  Raises:
    TrainingError: `path` is not a readable checkpoint, or its stored config is not JSON.
  """
  try:
    reader = tf.train.load_checkpoint(path)
  except (tf.errors.OpError, RuntimeError, ValueError) as e:  # RuntimeError: a damaged index
    reason = (getattr(e, 'message', '') or str(e)).strip().splitlines()[0]
    raise TrainingError(f'{path}: not a readable checkpoint ({reason})') from None
  if not reader.has_tensor(_CONFIG_TENSOR):
    return None
  value = reader.get_tensor(_CONFIG_TENSOR)
  try:
    stored = json.loads(value.decode('utf-8') if isinstance(value, bytes) else str(value))
  except (ValueError, UnicodeDecodeError) as e:
    raise TrainingError(f'{path}: the config stored in this checkpoint is not valid JSON '
                        f'({e})') from None
  if not isinstance(stored, dict):
    raise TrainingError(f'{path}: the config stored in this checkpoint is not a JSON object')
  return stored


def weight_field_differences(config: Dict[str, Any], reference: Dict[str, Any],
                             fields=WEIGHT_FIELDS) -> List[Tuple[str, Any, Any]]:
  """(name, value in config, value in reference) of each `fields` entry set in both and
  different (nested dicts as config.json holds them)."""
  differences = []
  for section, name in fields:
    value = (config.get(section) or {}).get(name)
    expected = (reference.get(section) or {}).get(name)
    if value is not None and expected is not None and value != expected:
      differences.append((name, value, expected))
  return differences


def describe_values(differences: List[Tuple[str, Any, Any]], which: int) -> str:
  """'img_height=64, img_width=128' from weight_field_differences (which: 1 or 2)."""
  return ', '.join(f'{d[0]}={d[which]}' for d in differences)


def config_json_disagreement(config_path: str, checkpoint_path: str,
                             differences: List[Tuple[str, Any, Any]], fix: str) -> str:
  """The one-line refusal of a config.json that disagrees with its checkpoint's stored config."""
  return (f'{config_path} says {describe_values(differences, 1)}, but {checkpoint_path} was '
          f'trained with {describe_values(differences, 2)} (the config stored in the '
          f'checkpoint); config.json was edited or belongs to another run: {fix}')


@contextlib.contextmanager
def precision_policy(precision: str):
  """Sets Keras' global dtype policy while the networks are built (then restores it).

  Under 'mixed_bfloat16' only layers built inside the block compute in bfloat16; their
  variables stay float32 and the networks cast their outputs to float32, so the geometry, the
  sampler, the losses and the ICP inputs stay float32.
  """
  previous = keras.config.dtype_policy()
  keras.config.set_dtype_policy('mixed_bfloat16' if precision == 'mixed_bfloat16' else 'float32')
  try:
    yield
  finally:
    keras.config.set_dtype_policy(previous)


def build_model(experiment: config_lib.ExperimentConfig) -> model_lib.Vid2DepthModel:
  """Builds both networks (all variables created) under the experiment's precision."""
  with precision_policy(experiment.model.precision):
    model = model_lib.Vid2DepthModel(experiment)
    model.build_networks()
  return model


def first_non_finite_variable(variables) -> Optional[str]:
  """The path of the first floating-point variable holding a NaN or Inf, or None."""
  for v in variables:
    value = np.asarray(v.numpy())
    if value.dtype.kind == 'f' and not np.isfinite(value).all():
      return v.path
  return None


def first_non_finite_tensor(path: str) -> Optional[str]:
  """The name of the first floating-point tensor of a checkpoint file holding NaN or Inf."""
  reader = tf.train.load_checkpoint(path)
  for name, dtype in sorted(reader.get_variable_to_dtype_map().items()):
    if dtype.is_floating and not np.all(np.isfinite(reader.get_tensor(name))):
      return name
  return None


def last_finite_checkpoint(paths, verified: frozenset = frozenset()) -> Optional[str]:
  """The newest of `paths` (oldest first, as CheckpointManager.checkpoints) whose every tensor is
  finite; None if none is.

  `verified` are paths known to be finite (saved by train_lib.save_finite in this run): not
  re-read.
  """
  for path in reversed(list(paths)):
    if path in verified:
      return path
    try:
      if first_non_finite_tensor(path) is None:
        return path
    except (tf.errors.NotFoundError, tf.errors.DataLossError, ValueError):
      continue
  return None


def checkpoint_experiment(checkpoint_dir: str, path: str,
                          log: Optional[Callable[[str], None]] = None
                          ) -> config_lib.ExperimentConfig:
  """The config to rebuild checkpoint `path` of `checkpoint_dir` with.

  config.json, checked against the config stored in the checkpoint (MODEL_FIELDS); without a
  config.json, the stored config; a checkpoint with no stored config (an older one) falls back
  to config.json, and `log` is told so.

  Raises:
    TrainingError: config.json disagrees with the checkpoint (naming the field and both
      values), is unreadable, or is missing where the checkpoint stores no config either.
  """
  stored = stored_config(path)
  config_path = os.path.join(checkpoint_dir, config_lib.CONFIG_FILENAME)
  if not os.path.lexists(config_path):
    if stored is None:
      raise TrainingError(
          f'{config_path}: missing, and {path} stores no config (it was written before '
          'checkpoints stored theirs): the image size its weights were trained at is unknown; '
          'put back the config.json written with it')
    try:
      experiment = config_lib.ExperimentConfig.from_dict(stored)
    except (config_lib.ConfigError, TypeError) as e:
      raise TrainingError(f'{path}: the config stored in this checkpoint is not valid '
                          f'({e})') from None
    if log:
      log(f'note: {checkpoint_dir} has no {config_lib.CONFIG_FILENAME}; using the config stored '
          f'in {path}')
    return experiment
  try:
    experiment = config_lib.load_config(checkpoint_dir)
  except config_lib.ConfigError as e:
    raise TrainingError(str(e)) from e
  if stored is None:
    if log:
      log(f'note: {path} stores no config (written before checkpoints stored theirs); using '
          f'{config_path} as it is')
    return experiment
  differences = weight_field_differences(experiment.to_dict(), stored, MODEL_FIELDS)
  if differences:
    raise TrainingError(config_json_disagreement(
        config_path, path, differences,
        f'put back the config.json written with it, or delete it (the checkpoint\'s own config '
        'is used then)'))
  return experiment


def load_trained_model(checkpoint_dir: str,
                       checkpoint_path: Optional[str] = None,
                       log: Optional[Callable[[str], None]] = None
                       ) -> tuple[model_lib.Vid2DepthModel, config_lib.ExperimentConfig, str]:
  """Rebuilds the model of a checkpoint directory from its config and restores it.

  The config is checkpoint_experiment's: config.json, checked against the config stored in
  the checkpoint, or the stored one where config.json is missing; `log` gets its notes.

  Returns:
    (model, experiment config, checkpoint path restored).

  Raises:
    TrainingError: no config or no checkpoint there, or a config.json that disagrees with the
      checkpoint.
  """
  path = checkpoint_path or tf.train.latest_checkpoint(checkpoint_dir)
  if path is None:
    try:
      config_lib.load_config(checkpoint_dir)
    except config_lib.ConfigError as e:
      raise TrainingError(str(e)) from e
    raise TrainingError(f'{checkpoint_dir}: no checkpoint here (train.py writes model-<step>)')
  experiment = checkpoint_experiment(checkpoint_dir, path, log)
  model = build_model(experiment)
  status = tf.train.Checkpoint(model=model).restore(path)
  status.expect_partial()
  status.assert_existing_objects_matched()
  return model, experiment, path
