"""SavedModel export (vid2depth_indoor/export_lib.py, export.py): round trips against Keras.

A tiny 64x32 model with non-trivial batch-norm statistics (so that folding and the two modes
matter) is exported, reloaded and compared with the Keras networks it came from.
"""

import os
import subprocess
import sys

import numpy as np
import pytest
import tensorflow as tf

from tests.conftest import REPO_ROOT, startup_line
from vid2depth_indoor import config as config_lib
from vid2depth_indoor import export_lib
from vid2depth_indoor import model as model_lib
from vid2depth_indoor import train_lib

HEIGHT, WIDTH, SEQ = 32, 64, 3


def tiny_experiment(**data):
  return config_lib.ExperimentConfig(
      data=config_lib.DataConfig(img_height=HEIGHT, img_width=WIDTH, seq_length=SEQ, **data))


def perturb_batch_norm(model, seed=0):
  """Moving statistics and betas away from their initial 0/1/0, as after training."""
  rng = np.random.default_rng(seed)
  for layer in (model_lib.batch_norm_layers(model.depth_net) +
                model_lib.batch_norm_layers(model.egomotion_net)):
    layer.moving_mean.assign(rng.normal(0, 0.2, layer.moving_mean.shape).astype(np.float32))
    layer.moving_variance.assign(
        rng.uniform(0.3, 3.0, layer.moving_variance.shape).astype(np.float32))
    layer.beta.assign(rng.normal(0, 0.2, layer.beta.shape).astype(np.float32))


@pytest.fixture(scope='module')
def tiny_model():
  experiment = tiny_experiment()
  train_lib.set_seeds(1)
  model = train_lib.build_model(experiment)
  perturb_batch_norm(model)
  return model, experiment


@pytest.fixture(scope='module')
def images():
  rng = np.random.default_rng(7)
  return (rng.integers(0, 256, (3, HEIGHT, WIDTH, 3), dtype=np.uint8),
          rng.integers(0, 256, (3, HEIGHT, WIDTH, 3 * SEQ), dtype=np.uint8))


def keras_outputs(model, image, stack, training):
  """The Keras networks' disparity and ego-motion; training=True runs without BN updates."""
  layers = (model_lib.batch_norm_layers(model.depth_net) +
            model_lib.batch_norm_layers(model.egomotion_net))
  saved = [layer.momentum for layer in layers]
  try:
    for layer in layers:
      layer.momentum = 1.0  # moving = 1 * moving + 0 * batch: unchanged.
    disparity = model.depth_net(tf.constant(image, tf.float32) / 255.0, training=training)[0]
    egomotion = model.egomotion_net(tf.constant(stack, tf.float32) / 255.0, training=training)
  finally:
    for layer, momentum in zip(layers, saved):
      layer.momentum = momentum
  return disparity.numpy(), egomotion.numpy()


@pytest.fixture(scope='module')
def exports(tiny_model, module_tmp):
  model, experiment = tiny_model
  root = module_tmp('exports')
  dirs = {}
  for batch_norm, precision in (('inference', 'float32'), ('inference', 'bfloat16'),
                                ('batch_stats', 'float32')):
    dirs[batch_norm, precision] = export_lib.export_saved_model(
        model, experiment, str(root / f'{batch_norm}_{precision}'), batch_norm=batch_norm,
        precision=precision)
  return dirs


@pytest.mark.parametrize('batch_norm', config_lib.BATCH_NORM_MODES)
def test_round_trip_equals_keras(tiny_model, exports, images, batch_norm):
  model, _ = tiny_model
  image, stack = images
  loaded = export_lib.load(exports[batch_norm, 'float32'])
  expected_disp, expected_ego = keras_outputs(model, image, stack, batch_norm == 'batch_stats')
  out = loaded.depth(image)
  assert out['disparity'].shape == (3, HEIGHT, WIDTH, 1) and out['disparity'].dtype == np.float32
  # Folding (inference) or a different variance formula (batch_stats) reorders float32 sums.
  np.testing.assert_allclose(out['disparity'], expected_disp, rtol=2e-4)
  np.testing.assert_allclose(out['depth'], 1.0 / out['disparity'], rtol=1e-6)
  np.testing.assert_allclose(loaded.egomotion(stack), expected_ego, rtol=2e-3, atol=1e-7)


def test_inference_mode_is_per_image_and_batch_stats_is_not(exports, images):
  image, _ = images
  inference = export_lib.load(exports['inference', 'float32'])
  np.testing.assert_allclose(inference.depth(image[:1])['disparity'],
                             inference.depth(image)['disparity'][:1], rtol=1e-5)
  batch_stats = export_lib.load(exports['batch_stats', 'float32'])
  alone = batch_stats.depth(image[:1])['disparity']
  together = batch_stats.depth(image)['disparity'][:1]
  assert np.abs(alone - together).max() > 1e-4  # Statistics of the batch, as vid2depth's.
  # ... and never updated by serving calls: the same batch gives the same output again.
  np.testing.assert_array_equal(batch_stats.depth(image)['disparity'][:1], together)


@pytest.mark.parametrize('batch', [1, 2, 5])
def test_any_batch_size(exports, batch):
  loaded = export_lib.load(exports['inference', 'float32'])
  image = np.full((batch, HEIGHT, WIDTH, 3), 128, np.uint8)
  assert loaded.depth(image)['depth'].shape == (batch, HEIGHT, WIDTH, 1)
  stack = np.full((batch, HEIGHT, WIDTH, 3 * SEQ), 128, np.uint8)
  assert loaded.egomotion(stack).shape == (batch, SEQ - 1, 6)


def test_config_asset_reads_back(tiny_model, exports):
  _, experiment = tiny_model
  export_dir = exports['inference', 'bfloat16']
  stored = export_lib.read_config(export_dir)
  assert stored.data == experiment.data and stored.model == experiment.model
  assert stored.export.batch_norm == 'inference' and stored.export.precision == 'bfloat16'
  assert os.path.exists(os.path.join(export_dir, 'assets', 'config.json'))
  assert export_lib.read_config_asset(tf.saved_model.load(export_dir)) == stored


def test_bfloat16_depth_within_one_percent(exports, images):
  image, _ = images
  depth32 = export_lib.load(exports['inference', 'float32']).depth(image)['depth']
  depth16 = export_lib.load(exports['inference', 'bfloat16']).depth(image)['depth']
  relative = np.mean(np.abs(depth16 - depth32) / depth32)
  assert 0 < relative < 0.01  # > 0: it really ran in bfloat16.
  assert 'Conv2D' in export_lib.op_types(exports['inference', 'bfloat16'])


def test_bfloat16_with_batch_stats_is_refused(tiny_model, tmp_path):
  model, experiment = tiny_model
  with pytest.raises(export_lib.ExportError, match='more than 1%'):
    export_lib.export_saved_model(model, experiment, str(tmp_path / 'sm'),
                                  batch_norm='batch_stats', precision='bfloat16')
  assert not (tmp_path / 'sm').exists()


def test_wrong_inputs_give_clear_errors(exports):
  loaded = export_lib.load(exports['inference', 'float32'])
  good = np.zeros((1, HEIGHT, WIDTH, 3), np.uint8)
  with pytest.raises(export_lib.ExportError, match='dtype float32'):
    loaded.depth(good.astype(np.float32))
  with pytest.raises(export_lib.ExportError, match='add the batch axis'):
    loaded.depth(good[0])
  with pytest.raises(export_lib.ExportError, match='resize frames'):
    loaded.depth(np.zeros((1, HEIGHT, WIDTH + 16, 3), np.uint8))
  with pytest.raises(export_lib.ExportError, match=r'uint8 \[B, 32, 64, 9\]'):
    loaded.egomotion(np.zeros((1, HEIGHT, WIDTH, 6), np.uint8))
  # The raw signature: dtype, rank and channels are checked before anything runs ...
  signature = loaded.signature('depth')
  refused = (TypeError, ValueError, tf.errors.InvalidArgumentError)
  with pytest.raises(refused, match='uint8'):
    signature(image=tf.zeros((1, HEIGHT, WIDTH, 3), tf.float32))
  with pytest.raises(refused, match='3'):
    signature(image=tf.zeros((1, HEIGHT, WIDTH, 4), tf.uint8))
  with pytest.raises(refused):
    signature(image=tf.zeros((HEIGHT, WIDTH, 3), tf.uint8))
  # ... and the size in-graph, with a message naming the expected size.
  with pytest.raises(tf.errors.InvalidArgumentError, match=r'uint8 \[B, 32, 64, 3\]'):
    signature(image=tf.zeros((1, HEIGHT + 16, WIDTH, 3), tf.uint8))


def test_saved_model_cli_lists_signatures(exports):
  export_dir = exports['inference', 'float32']
  result = subprocess.run(
      [sys.executable, '-m', 'tensorflow.python.tools.saved_model_cli', 'show', '--all',
       '--dir', export_dir], capture_output=True, text=True, timeout=300)
  assert result.returncode == 0, result.stderr[-2000:]
  text = result.stdout
  for name in ('depth', 'serving_default', 'egomotion'):
    assert f"signature_def['{name}']" in text
  assert "inputs['image'] tensor_info:\n        dtype: DT_UINT8" in text
  assert "inputs['image_stack'] tensor_info:\n        dtype: DT_UINT8" in text
  signatures = export_lib.describe_signatures(export_dir)
  assert signatures['depth']['inputs'] == {'image': ('uint8', (-1, -1, -1, 3))}
  assert signatures['depth']['outputs'] == {'depth': ('float32', (-1, HEIGHT, WIDTH, 1)),
                                            'disparity': ('float32', (-1, HEIGHT, WIDTH, 1))}
  assert signatures['serving_default'] == signatures['depth']
  assert signatures['egomotion']['outputs'] == {'egomotion': ('float32', (-1, SEQ - 1, 6))}


def test_only_stock_ops(exports):
  for export_dir in exports.values():
    ops = export_lib.op_types(export_dir)
    assert 'Conv2D' in ops and export_lib.MEDIAN_OP not in ops
    # Stock ops are the ones TensorFlow itself exposes; a loaded custom library's are not.
    assert [op for op in ops if not hasattr(tf.raw_ops, op)] == []


def test_refuses_to_overwrite(tiny_model, exports, tmp_path):
  model, experiment = tiny_model
  with pytest.raises(export_lib.ExportError, match='not empty'):
    export_lib.export_saved_model(model, experiment, exports['inference', 'float32'])
  (tmp_path / 'notes.txt').write_text('mine')
  with pytest.raises(export_lib.ExportError, match='not a SavedModel'):
    export_lib.export_saved_model(model, experiment, str(tmp_path), overwrite=True)
  assert (tmp_path / 'notes.txt').exists()


def test_read_config_errors(tmp_path):
  with pytest.raises(export_lib.ExportError, match='no such directory'):
    export_lib.read_config(str(tmp_path / 'missing'))
  config_lib.save_config(tiny_experiment(), str(tmp_path))
  with pytest.raises(export_lib.ExportError, match='checkpoint directory'):
    export_lib.read_config(str(tmp_path))


@pytest.fixture(scope='module')
def checkpoint_dir(tiny_model, module_tmp):
  """A checkpoint directory as train.py writes it (checkpoint + config.json)."""
  model, experiment = tiny_model
  directory = str(module_tmp('ckpt'))
  config_lib.save_config(experiment, directory)
  step = tf.Variable(0, dtype=tf.int64)
  optimizer = model_lib.make_optimizer(experiment.train)
  tf.train.CheckpointManager(train_lib.make_checkpoint(model, optimizer, step), directory,
                             max_to_keep=1, checkpoint_name='model').save(checkpoint_number=0)
  return directory


def run_program(*args):
  return subprocess.run([sys.executable, str(REPO_ROOT / 'vid2depth_indoor' / 'export.py'),
                         *args], capture_output=True, text=True, timeout=600, cwd=REPO_ROOT)


@pytest.mark.slow
def test_export_program(tiny_model, checkpoint_dir, images, tmp_path):
  model, _ = tiny_model
  image, stack = images
  export_dir = str(tmp_path / 'sm')
  result = run_program(f'--checkpoint_dir={checkpoint_dir}', f'--export_dir={export_dir}',
                       '--batch_norm=batch_stats')
  assert result.returncode == 0, result.stderr[-3000:]
  assert 'batch_norm=batch_stats' in result.stdout and 'signature egomotion' in result.stdout
  assert result.stdout.splitlines()[0] == startup_line('export', HEIGHT * WIDTH)
  loaded = export_lib.load(export_dir)
  expected_disp, expected_ego = keras_outputs(model, image, stack, training=True)
  np.testing.assert_allclose(loaded.depth(image)['disparity'], expected_disp, rtol=2e-4)
  np.testing.assert_allclose(loaded.egomotion(stack), expected_ego, rtol=2e-3, atol=1e-7)


def test_export_program_errors(tmp_path):
  result = run_program(f'--checkpoint_dir={tmp_path}', f'--export_dir={tmp_path / "sm"}')
  assert result.returncode == 1
  assert result.stderr.strip().splitlines()[-1].startswith('error: ')
  assert 'config.json' in result.stderr and 'Traceback' not in result.stderr
  result = run_program(f'--checkpoint_dir={tmp_path / "none"}', f'--export_dir={tmp_path}/sm')
  assert result.returncode == 1 and 'no such directory' in result.stderr


@pytest.mark.slow
def test_jit_compiled_export_equals_and_keeps_size_check(tiny_model, exports, images, tmp_path):
  model, experiment = tiny_model
  image, _ = images
  export_dir = export_lib.export_saved_model(
      model, experiment, str(tmp_path / 'jit'),
      export=config_lib.ExportConfig(jit_compile=True))
  loaded = export_lib.load(export_dir)
  plain = export_lib.load(exports['inference', 'float32'])
  np.testing.assert_allclose(loaded.depth(image)['disparity'], plain.depth(image)['disparity'],
                             rtol=1e-4)
  # XLA drops in-graph asserts: the size check runs outside the compiled part.
  with pytest.raises(tf.errors.InvalidArgumentError, match=r'uint8 \[B, 32, 64, 3\]'):
    loaded.signature('depth')(image=tf.zeros((1, HEIGHT + 16, WIDTH, 3), tf.uint8))
