"""train.py's model levers (--disp_scaling, --batch_norm_decay, --disp_activation), loss levers
(--min_reprojection, --automask) and --learning_rate_decay through a tiny training run,
load_trained_model and the SavedModel export.

64x32, batch 2, 2 steps on the session's synthetic gen_data output (tests/test_train.py).
"""

import math

import numpy as np
import pytest
import tensorflow as tf

from tests.test_train import make_experiment
from vid2depth_indoor import checkpoints
from vid2depth_indoor import config as config_lib
from vid2depth_indoor import export_lib
from vid2depth_indoor import model as model_lib
from vid2depth_indoor import train_lib
from vid2depth_indoor.losses import total


@pytest.mark.slow  # training + export: about a minute on a loaded 2-core machine
def test_levers_survive_training_checkpoint_and_export(synthetic_data_dir, tmp_path):
  run_dir = tmp_path / 'run'
  experiment = config_lib.replace(
      make_experiment(synthetic_data_dir, run_dir, train_steps=2),
      model=config_lib.ModelConfig(disp_scaling=2.0, batch_norm_decay=0.9,
                                   disp_activation='centered_sigmoid'),
      loss=config_lib.LossConfig(min_reprojection=True, automask=True))
  experiment = config_lib.replace(
      experiment, train=config_lib.replace(experiment.train, learning_rate_decay='cosine'))
  result = train_lib.train(experiment, log=lambda _: None)
  assert result.final_step == 2
  assert all(np.isfinite(v) for v in result.last_terms.values())
  assert 0.0 <= result.last_terms[total.AUTOMASK_SHARE] <= 1.0

  # The checkpoint directory's config.json rebuilds the networks with the same settings.
  model, restored, _ = checkpoints.load_trained_model(str(run_dir))
  assert restored == experiment
  assert model.depth_net.disp_scaling == 2.0
  assert model.depth_net.disp_activation == 'centered_sigmoid'
  layers = (model_lib.batch_norm_layers(model.depth_net)
            + model_lib.batch_norm_layers(model.egomotion_net))
  assert layers and all(layer.momentum == 0.9 for layer in layers)

  # So does the export: its disparity stays inside (min_disp, min_disp + disp_scaling).
  export_dir = export_lib.export_checkpoint(str(run_dir), str(tmp_path / 'sm'),
                                            log=lambda _: None)
  loaded = export_lib.load(export_dir)
  assert loaded.experiment.model.disp_scaling == 2.0
  image = np.random.default_rng(3).integers(0, 256, (2, 32, 64, 3), dtype=np.uint8)
  disparity = np.asarray(loaded.depth(image)['disparity'])
  min_disp = experiment.model.min_disp
  assert disparity.shape == (2, 32, 64, 1)
  assert disparity.min() > min_disp and disparity.max() < 2.0 + min_disp
  expected = model.depth_net(tf.constant(image, tf.float32) / 255.0, training=False)[0]
  np.testing.assert_allclose(disparity, expected.numpy(), rtol=2e-4)


@pytest.mark.parametrize('steps', [0, 1, 3, 5, 10, 12])
def test_cosine_learning_rate_follows_the_formula(steps):
  train = config_lib.TrainConfig(learning_rate=1e-3, learning_rate_decay='cosine')
  optimizer = model_lib.make_optimizer(train, total_steps=10)
  optimizer.iterations.assign(steps)
  expected = 1e-3 * 0.5 * (1.0 + math.cos(math.pi * min(steps, 10) / 10))
  assert float(optimizer.learning_rate) == pytest.approx(expected, abs=1e-9)
  constant = model_lib.make_optimizer(config_lib.TrainConfig(learning_rate=1e-3), 10)
  constant.iterations.assign(steps)
  assert float(constant.learning_rate) == pytest.approx(1e-3)


def test_learning_rate_decay_choices():
  with pytest.raises(ValueError, match='step count'):
    model_lib.make_optimizer(config_lib.TrainConfig(learning_rate_decay='cosine'), 0)
  with pytest.raises(config_lib.ConfigError, match='learning_rate_decay'):
    config_lib.TrainConfig(learning_rate_decay='linear')
  with pytest.raises(config_lib.ConfigError, match='disp_activation'):
    config_lib.ModelConfig(disp_activation='exp')
