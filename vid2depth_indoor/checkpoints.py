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
from typing import Optional

import keras
import numpy as np
import tensorflow as tf

from vid2depth_indoor import config as config_lib
from vid2depth_indoor import model as model_lib


class TrainingError(RuntimeError):
  """Training cannot start or had to stop (the message says why and what to do)."""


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


def load_trained_model(checkpoint_dir: str,
                       checkpoint_path: Optional[str] = None
                       ) -> tuple[model_lib.Vid2DepthModel, config_lib.ExperimentConfig, str]:
  """Rebuilds the model of a checkpoint directory from its config.json and restores it.

  Returns:
    (model, experiment config, checkpoint path restored).

  Raises:
    TrainingError: no config or no checkpoint there.
  """
  try:
    experiment = config_lib.load_config(checkpoint_dir)
  except config_lib.ConfigError as e:
    raise TrainingError(str(e)) from e
  path = checkpoint_path or tf.train.latest_checkpoint(checkpoint_dir)
  if path is None:
    raise TrainingError(f'{checkpoint_dir}: no checkpoint here (train.py writes model-<step>)')
  model = build_model(experiment)
  status = tf.train.Checkpoint(model=model).restore(path)
  status.expect_partial()
  status.assert_existing_objects_matched()
  return model, experiment, path
