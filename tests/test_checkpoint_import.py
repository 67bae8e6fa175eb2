"""Import of original vid2depth TF1 checkpoints (checkpoint_import.py, import_vid2depth.py).

Checkpoints are written here through tf.compat.v1 with exactly the original names and shapes
(tests/reference_tf1_nets.py) and random values; the imported Keras networks must reproduce an
independent forward pass built from the spec's layer table with plain tf.nn ops and numpy
legacy resizes (also in reference_tf1_nets.py, which imports nothing from vid2depth_indoor).

Tolerance: the networks run in float32, the reference in float64; disparities agree to 2e-4
relative at every pixel and 2e-5 in the median (measured: max ~6e-5, median ~3e-6), ego-motion
to 2e-4 of its largest magnitude (its entries cross zero).
"""

import json
import os
import pathlib
import subprocess
import sys

import numpy as np
import pytest
import tensorflow as tf

from tests import reference_tf1_nets as ref
from vid2depth_indoor import checkpoint_import
from vid2depth_indoor import checkpoints
from vid2depth_indoor import config as config_lib
from vid2depth_indoor.networks import DepthNet, EgomotionNet, tf1_variable_map

REPO_ROOT = pathlib.Path(__file__).resolve().parents[1]
RTOL = 2e-4  # max relative error of float32 vs the float64 reference; typical ~3e-6
MEDIAN_RTOL = 2e-5
GLOBAL_STEP = 199160
SIZES = [(128, 416), (64, 192)]


def _images(seed, height, width, channels, batch=2):
  rng = np.random.default_rng(seed)
  # Smooth-ish random images: a coarse random field plus noise, in [0, 1].
  coarse = rng.uniform(0, 1, (batch, height // 8, width // 8, channels))
  image = np.repeat(np.repeat(coarse, 8, axis=1), 8, axis=2)
  image = 0.7 * image + 0.3 * rng.uniform(0, 1, image.shape)
  return image.astype(np.float32)


def _make_variables(seed, seq_length=3, depth=True, egomotion=True):
  rng = np.random.default_rng(seed)
  shapes = {}
  if depth:
    shapes.update(ref.depth_variable_shapes())
  if egomotion:
    shapes.update(ref.egomotion_variable_shapes(seq_length))
  variables = ref.random_variables(rng, shapes)
  # Calibrated at the larger test size: statistics from 64x192 would let the deep layers'
  # activations grow at 128x416 (few spatial positions, other padding share) and saturate.
  ref.calibrate_moving_statistics(
      rng, variables,
      image=_images(seed + 1, 128, 416, 3) if depth else None,
      image_stack=_images(seed + 2, 128, 416, 3 * seq_length) if egomotion else None)
  return variables


@pytest.fixture(scope='module')
def full_variables():
  return _make_variables(seed=11)


@pytest.fixture(scope='module')
def full_checkpoint(full_variables, module_tmp):
  """A TF1 checkpoint with both networks (S = 3) and train_op/global_step."""
  return ref.write_tf1_checkpoint(str(module_tmp('tf1_full')), full_variables,
                                  global_step=GLOBAL_STEP)


@pytest.fixture(scope='module')
def depth_only_variables():
  return _make_variables(seed=23, egomotion=False)


@pytest.fixture(scope='module')
def depth_only_checkpoint(depth_only_variables, module_tmp):
  return ref.write_tf1_checkpoint(str(module_tmp('tf1_depth')),
                                  depth_only_variables, global_step=None)


@pytest.fixture(scope='module')
def egomotion_variables():
  return _make_variables(seed=31, depth=False)


def _assert_depth_matches(depth_net, variables, image, batch_norm):
  expected = ref.depth_forward(variables, image, batch_norm, dtype=np.float64)
  actual = [d.numpy() for d in depth_net(tf.constant(image), training=batch_norm == 'batch_stats')]
  assert len(actual) == 4
  for s, (a, e) in enumerate(zip(actual, expected)):
    assert a.shape == e.shape, f'scale {s}'
    np.testing.assert_allclose(a, e, rtol=RTOL, atol=0, err_msg=f'disparity scale {s}')
    assert np.median(np.abs(a - e) / e) < MEDIAN_RTOL, f'disparity scale {s}'
  return expected


def _assert_egomotion_matches(egomotion_net, variables, stack, batch_norm, legacy_mode=False):
  expected = ref.egomotion_forward(variables, stack, batch_norm, legacy_mode=legacy_mode,
                                   dtype=np.float64)
  actual = egomotion_net(tf.constant(stack), training=batch_norm == 'batch_stats').numpy()
  assert actual.shape == expected.shape
  np.testing.assert_allclose(actual, expected, rtol=0, atol=RTOL * np.abs(expected).max())
  return expected


def _mismatch_message(call) -> str:
  with pytest.raises(checkpoint_import.CheckpointImportError) as info:
    call()
  assert isinstance(info.value, ValueError)
  return str(info.value)


# --------------------------------------------------------------------------------------------
# The reference itself (so that it is not trusted blindly).
# --------------------------------------------------------------------------------------------

def test_reference_legacy_resizes_hand_values():
  row = np.arange(4, dtype=np.float32).reshape(1, 1, 4, 1)
  # Nearest, TF1 legacy: src = floor(dst * in / out).
  np.testing.assert_array_equal(ref.resize_nearest_tf1(row, 1, 2)[0, 0, :, 0], [0, 2])
  np.testing.assert_array_equal(ref.resize_nearest_tf1(row[..., :3, :], 1, 5)[0, 0, :, 0],
                                [0, 0, 1, 1, 2])
  eight = np.arange(8, dtype=np.float32).reshape(1, 1, 8, 1)
  np.testing.assert_array_equal(ref.resize_nearest_tf1(eight, 1, 7)[0, 0, :, 0], np.arange(7))
  # Bilinear, TF1 legacy: src = dst / 2 for a x2 upsampling; the last sample clamps.
  pair = np.array([1.0, 3.0], np.float32).reshape(1, 1, 2, 1)
  np.testing.assert_allclose(ref.resize_bilinear_tf1(pair, 1, 4)[0, 0, :, 0], [1, 2, 3, 3])
  column = np.array([0.0, 4.0], np.float32).reshape(1, 2, 1, 1)
  np.testing.assert_allclose(ref.resize_bilinear_tf1(column, 4, 1)[0, :, 0, 0], [0, 2, 4, 4])


@pytest.mark.parametrize('in_size,out_size', [((2, 8), (2, 7)), ((4, 14), (4, 13)),
                                              ((4, 13), (8, 26)), ((3, 5), (6, 10))])
def test_reference_legacy_resizes_match_tf1_kernels(in_size, out_size):
  x = np.random.default_rng(0).standard_normal((2, *in_size, 3)).astype(np.float32)
  nearest = tf.raw_ops.ResizeNearestNeighbor(images=x, size=out_size, align_corners=False,
                                             half_pixel_centers=False)
  bilinear = tf.raw_ops.ResizeBilinear(images=x, size=out_size, align_corners=False,
                                       half_pixel_centers=False)
  np.testing.assert_array_equal(ref.resize_nearest_tf1(x, *out_size), nearest.numpy())
  np.testing.assert_allclose(ref.resize_bilinear_tf1(x, *out_size), bilinear.numpy(), atol=1e-6)


def test_variable_tables_match_the_spec():
  depth = ref.depth_variable_shapes()
  pose = ref.egomotion_variable_shapes(3)

  def count(shapes, moving):
    return sum(int(np.prod(s)) for n, s in shapes.items() if ('/moving_' in n) == moving)

  # Spec section 3's derived counts and a few of its literal shapes.
  assert (count(depth, False), count(depth, True)) == (31_596_900, 14_144)
  assert (count(pose, False), count(pose, True)) == (1_590_668, 2_016)
  assert depth['depth_prediction/depth_net/icnv3/weights'] == (3, 3, 129, 64)
  assert depth['depth_prediction/depth_net/upcnv5/weights'] == (3, 3, 256, 512)
  assert depth['depth_prediction/depth_net/disp1/biases'] == (1,)
  assert pose['pose_exp_net/pose/pred/weights'] == (1, 1, 256, 12)
  assert ref.egomotion_variable_shapes(5)['pose_exp_net/cnv1/weights'] == (7, 7, 15, 16)
  # The importer's table (written out literally) and the reference's (derived from the layer
  # table and the concats) are independent: they must agree.
  assert checkpoint_import.expected_depth_variables() == depth
  for seq_length in (2, 3, 5):
    assert (checkpoint_import.expected_egomotion_variables(seq_length) ==
            ref.egomotion_variable_shapes(seq_length))


def test_written_checkpoint_has_tf1_names(full_checkpoint, full_variables):
  reader = tf.train.load_checkpoint(full_checkpoint)
  shapes = reader.get_variable_to_shape_map()
  assert set(shapes) == set(full_variables) | {'train_op/global_step'}
  assert int(reader.get_tensor('train_op/global_step')) == GLOBAL_STEP
  name = 'depth_prediction/depth_net/upcnv6/BatchNorm/moving_variance'
  np.testing.assert_array_equal(reader.get_tensor(name), full_variables[name])


# --------------------------------------------------------------------------------------------
# Imported networks vs the reference.
# --------------------------------------------------------------------------------------------

@pytest.mark.parametrize('batch_norm', ['inference', 'batch_stats'])
@pytest.mark.parametrize('height,width', SIZES)
def test_imported_networks_match_reference(full_checkpoint, full_variables, height, width,
                                           batch_norm):
  depth_net, egomotion_net = DepthNet(), EgomotionNet(seq_length=3)
  lines = []
  report = checkpoint_import.load_into_networks(full_checkpoint, depth_net, egomotion_net,
                                                log=lines.append)
  assert report.networks == ('depth', 'egomotion') and report.absent == ()
  image = _images(100 + height, height, width, 3)
  stack = _images(200 + height, height, width, 9)

  disparities = _assert_depth_matches(depth_net, full_variables, image, batch_norm)
  egomotion = _assert_egomotion_matches(egomotion_net, full_variables, stack, batch_norm)

  # The comparison must be able to fail: the outputs are informative, and the two batch-norm
  # modes differ by far more than the tolerance.
  assert disparities[0].std() > 0.3 and np.abs(egomotion).max() > 1e-3
  other = 'inference' if batch_norm == 'batch_stats' else 'batch_stats'
  other_disp = ref.depth_forward(full_variables, image, other)[0]
  assert np.median(np.abs(other_disp - disparities[0]) / disparities[0]) > 100 * RTOL
  other_ego = ref.egomotion_forward(full_variables, stack, other)
  assert np.abs(other_ego - egomotion).max() > 100 * RTOL * np.abs(egomotion).max()


def test_import_report_and_log(full_checkpoint, full_variables):
  lines = []
  report = checkpoint_import.load_into_networks(full_checkpoint, DepthNet(), EgomotionNet(),
                                                log=lines.append)
  assert report.checkpoint == full_checkpoint
  assert report.seq_length == 3 and report.global_step == GLOBAL_STEP
  assert report.num_variables == len(full_variables) == 150
  assert report.num_values == sum(v.size for v in full_variables.values())
  assert report.ignored == ('train_op/global_step',)
  log = '\n'.join(lines)
  assert 'global_step 199160' in log and 'train_op/global_step' in log


def test_train_lib_pretrained_restore_uses_the_importer(full_checkpoint, full_variables):
  from vid2depth_indoor import train_lib  # pylint: disable=import-outside-toplevel
  experiment = config_lib.ExperimentConfig(
      data=config_lib.DataConfig(img_height=64, img_width=192, seq_length=3))
  model = train_lib.build_model(experiment)
  lines = []
  train_lib.restore_pretrained(model, full_checkpoint, lines.append)
  assert any('imported the depth and egomotion networks' in line for line in lines)
  _assert_depth_matches(model.depth_net, full_variables, _images(8, 64, 192, 3), 'inference')
  _assert_egomotion_matches(model.egomotion_net, full_variables, _images(9, 64, 192, 9),
                            'inference')


def test_directory_and_file_paths_resolve(full_checkpoint):
  folder = os.path.dirname(full_checkpoint)
  for path in (folder, full_checkpoint + '.index',
               full_checkpoint + '.data-00000-of-00001'):
    assert checkpoint_import.resolve_checkpoint_path(path) == full_checkpoint


def test_depth_only_checkpoint_imports_depth_only(depth_only_checkpoint, depth_only_variables):
  depth_net, egomotion_net = DepthNet(), EgomotionNet()
  before = {n: v.numpy().copy() for n, v in
            tf1_variable_map(egomotion_net).items()}
  lines = []
  report = checkpoint_import.load_into_networks(depth_only_checkpoint, depth_net, egomotion_net,
                                                log=lines.append)
  assert report.networks == ('depth',) and report.absent == ('egomotion',)
  assert report.seq_length is None and report.global_step is None and report.ignored == ()
  assert any('no egomotion network' in line for line in lines)
  after = tf1_variable_map(egomotion_net)
  for name, value in before.items():
    np.testing.assert_array_equal(after[name].numpy(), value)
  _assert_depth_matches(depth_net, depth_only_variables, _images(5, 64, 192, 3), 'inference')

  message = _mismatch_message(lambda: checkpoint_import.load_into_networks(
      depth_only_checkpoint, egomotion_net=EgomotionNet(), log=lambda _: None))
  assert 'only the depth network' in message


def test_optimizer_slots_and_counters_are_ignored(egomotion_variables, tmp_path):
  extra = {name + suffix: value for name, value in list(egomotion_variables.items())[:3]
           for suffix in ('/Adam', '/Adam_1')}
  extra['train_op/beta1_power'] = np.float32(0.9)
  path = ref.write_tf1_checkpoint(str(tmp_path), {**egomotion_variables, **extra},
                                  global_step=7)
  net = EgomotionNet()
  lines = []
  report = checkpoint_import.load_into_networks(path, egomotion_net=net, log=lines.append)
  assert set(report.ignored) == set(extra) | {'train_op/global_step'}
  assert report.global_step == 7 and report.num_variables == 30
  assert any('ignored 8 variables' in line for line in lines)
  _assert_egomotion_matches(net, egomotion_variables, _images(3, 64, 192, 9), 'inference')


# --------------------------------------------------------------------------------------------
# Bad checkpoints: one error listing every problem, networks untouched.
# --------------------------------------------------------------------------------------------

def test_missing_unexpected_and_misshaped_egomotion_variables(egomotion_variables, tmp_path):
  variables = dict(egomotion_variables)
  del variables['pose_exp_net/cnv3/BatchNorm/moving_mean']
  del variables['pose_exp_net/pose/pred/biases']
  variables['pose_exp_net/pose/cnv8/weights'] = np.zeros((3, 3, 256, 256), np.float32)
  variables['pose_exp_net/cnv4/weights'] = np.zeros((3, 3, 128, 64), np.float32)  # transposed
  path = ref.write_tf1_checkpoint(str(tmp_path), variables)
  net = EgomotionNet()
  before = tf1_variable_map(net)['pose_exp_net/cnv1/weights']
  before = before.numpy().copy()

  message = _mismatch_message(lambda: checkpoint_import.load_into_networks(
      path, egomotion_net=net, log=lambda _: None))
  for name in ('pose_exp_net/cnv3/BatchNorm/moving_mean', 'pose_exp_net/pose/pred/biases',
               'pose_exp_net/pose/cnv8/weights'):
    assert name in message
  assert 'pose_exp_net/cnv4/weights: checkpoint [3, 3, 128, 64], expected [3, 3, 64, 128]' in (
      message)
  assert 'missing (2)' in message and 'unexpected (1)' in message and 'wrong shape (1)' in message
  after = tf1_variable_map(net)['pose_exp_net/cnv1/weights']
  np.testing.assert_array_equal(after.numpy(), before)


def test_bad_depth_checkpoint_lists_every_problem(depth_only_variables, tmp_path):
  variables = dict(depth_only_variables)
  del variables['depth_prediction/depth_net/disp3/biases']
  variables['depth_prediction/depth_net/cnv1/biases'] = np.zeros((32,), np.float32)
  # A conv2d_transpose kernel stored [kh, kw, in, out] instead of slim's [kh, kw, out, in].
  variables['depth_prediction/depth_net/upcnv5/weights'] = np.zeros((3, 3, 512, 256), np.float32)
  path = ref.write_tf1_checkpoint(str(tmp_path), variables)
  message = _mismatch_message(lambda: checkpoint_import.load_into_networks(
      path, DepthNet(), EgomotionNet(), log=lambda _: None))
  assert 'depth_prediction/depth_net/disp3/biases' in message
  assert 'depth_prediction/depth_net/cnv1/biases' in message
  assert ('depth_prediction/depth_net/upcnv5/weights: checkpoint [3, 3, 512, 256], expected '
          '[3, 3, 256, 512]') in message
  assert '--use_bn=False' in message


def test_seq_length_is_inferred_and_mismatch_reported(tmp_path):
  variables = _make_variables(seed=41, seq_length=5, depth=False)
  path = ref.write_tf1_checkpoint(str(tmp_path / 'ckpt'), variables)
  assert checkpoint_import.inspect_checkpoint(path).seq_length == 5

  net = EgomotionNet(seq_length=5)
  report = checkpoint_import.load_into_networks(path, egomotion_net=net, log=lambda _: None)
  assert report.seq_length == 5
  stack = _images(9, 64, 192, 15)
  for batch_norm in ('inference', 'batch_stats'):
    _assert_egomotion_matches(net, variables, stack, batch_norm)

  message = _mismatch_message(lambda: checkpoint_import.load_into_networks(
      path, egomotion_net=EgomotionNet(seq_length=3), log=lambda _: None))
  assert 'seq_length=5' in message and 'seq_length=3' in message

  message = _mismatch_message(lambda: checkpoint_import.import_checkpoint(
      path, str(tmp_path / 'out'), 64, 192, seq_length=3, networks='egomotion',
      log=lambda _: None))
  assert '--seq_length=3' in message and 'seq_length=5' in message


def test_legacy_mode_egomotion_matches_reference(egomotion_variables, tmp_path):
  path = ref.write_tf1_checkpoint(str(tmp_path), egomotion_variables)
  net = EgomotionNet(seq_length=3, legacy_mode=True)
  checkpoint_import.load_into_networks(path, egomotion_net=net, log=lambda _: None)
  _assert_egomotion_matches(net, egomotion_variables, _images(4, 64, 192, 9), 'inference',
                            legacy_mode=True)


def test_inconsistent_pose_head_is_reported(egomotion_variables, tmp_path):
  variables = dict(egomotion_variables)
  variables['pose_exp_net/pose/pred/weights'] = np.zeros((1, 1, 256, 24), np.float32)  # S = 5
  path = ref.write_tf1_checkpoint(str(tmp_path), variables)
  message = _mismatch_message(lambda: checkpoint_import.inspect_checkpoint(path))
  assert 'S=5' in message and 'S=3' in message


def test_not_a_vid2depth_checkpoint(tmp_path):
  module = tf.Module()
  module.weights = tf.Variable(tf.zeros([3]))
  ours = tf.train.Checkpoint(model=module).save(str(tmp_path / 'ours' / 'model'))
  message = _mismatch_message(lambda: checkpoint_import.inspect_checkpoint(ours))
  assert 'no vid2depth variables' in message and 'load_trained_model' in message
  missing = str(tmp_path / 'nothing' / 'model-1')
  message = _mismatch_message(lambda: checkpoint_import.inspect_checkpoint(missing))
  assert missing in message and 'not a readable' in message
  (tmp_path / 'empty').mkdir()
  message = _mismatch_message(lambda: checkpoint_import.inspect_checkpoint(
      str(tmp_path / 'empty')))
  assert 'checkpoint prefix' in message and 'empty' in message


# --------------------------------------------------------------------------------------------
# import_checkpoint and the program.
# --------------------------------------------------------------------------------------------

def test_import_checkpoint_needs_the_networks_asked_for(depth_only_checkpoint,
                                                        depth_only_variables, tmp_path):
  message = _mismatch_message(lambda: checkpoint_import.import_checkpoint(
      depth_only_checkpoint, str(tmp_path / 'a'), 64, 192, log=lambda _: None))
  assert '--networks=depth' in message
  with pytest.raises(config_lib.ConfigError, match='divisible by 16'):
    checkpoint_import.import_checkpoint(depth_only_checkpoint, str(tmp_path / 'b'), 100, 192,
                                        networks='depth', log=lambda _: None)

  lines = []
  result = checkpoint_import.import_checkpoint(depth_only_checkpoint, str(tmp_path / 'c'), 64,
                                               192, networks='depth', log=lines.append)
  assert result.batch_norm == 'batch_stats' and result.report.networks == ('depth',)
  assert any('egomotion network was NOT imported' in line for line in lines)
  model, experiment, _ = checkpoints.load_trained_model(str(tmp_path / 'c'))
  assert experiment.data.seq_length == 3 and experiment.export.batch_norm == 'batch_stats'
  _assert_depth_matches(model.depth_net, depth_only_variables, _images(6, 64, 192, 3),
                        'inference')
  provenance = json.loads((tmp_path / 'c' / checkpoint_import.REPORT_FILENAME).read_text())
  assert provenance['not_imported_networks'] == ['egomotion']
  message = _mismatch_message(lambda: checkpoint_import.import_checkpoint(
      depth_only_checkpoint, str(tmp_path / 'c'), 64, 192, networks='depth',
      log=lambda _: None))
  assert 'already holds a checkpoint' in message


def _run_program(args, module=False):
  command = ([sys.executable, '-m', 'vid2depth_indoor.import_vid2depth'] if module else
             [sys.executable, str(REPO_ROOT / 'vid2depth_indoor' / 'import_vid2depth.py')])
  env = dict(os.environ, TF_CPP_MIN_LOG_LEVEL='2')
  return subprocess.run(command + args, cwd=REPO_ROOT, env=env, capture_output=True, text=True,
                        timeout=600)


@pytest.mark.parametrize('batch_norm', ['batch_stats', 'inference'])
def test_program_writes_a_restorable_checkpoint(full_checkpoint, full_variables, tmp_path,
                                                batch_norm):
  output_dir = tmp_path / 'imported'
  args = [f'--checkpoint={full_checkpoint}', f'--output_dir={output_dir}',
          '--img_height=64', '--img_width=192']
  if batch_norm != 'batch_stats':  # batch_stats is the default and must be printed as such.
    args.append(f'--batch_norm={batch_norm}')
  result = _run_program(args)
  assert result.returncode == 0, result.stderr[-3000:]
  assert f'batch norm mode of the imported model: {batch_norm}' in result.stdout

  model, experiment, path = checkpoints.load_trained_model(str(output_dir))
  assert os.path.basename(path) == f'model-{GLOBAL_STEP}'
  assert (experiment.data.img_height, experiment.data.img_width) == (64, 192)
  assert experiment.data.seq_length == 3 and experiment.export.batch_norm == batch_norm
  # The restored networks reproduce the reference, hence the imported networks.
  image, stack = _images(61, 64, 192, 3), _images(62, 64, 192, 9)
  _assert_depth_matches(model.depth_net, full_variables, image, 'inference')
  _assert_egomotion_matches(model.egomotion_net, full_variables, stack, 'inference')
  _assert_depth_matches(model.depth_net, full_variables, image, 'batch_stats')


def test_program_errors_are_one_line(tmp_path):
  result = _run_program([f'--checkpoint={tmp_path / "missing" / "model-5"}',
                         f'--output_dir={tmp_path / "out"}'], module=True)
  assert result.returncode == 1
  # TensorFlow's own start-up log lines may precede it: the program's message is the last line.
  last = result.stderr.strip().splitlines()[-1]
  assert last.startswith('error: ') and 'Traceback' not in result.stderr
  assert 'missing/model-5' in last
  result = _run_program([f'--checkpoint={tmp_path}', f'--output_dir={tmp_path / "out"}',
                         '--img_height=100'])
  assert result.returncode == 1 and 'divisible by 16' in result.stderr
  assert 'Traceback' not in result.stderr
  result = _run_program([f'--output_dir={tmp_path / "out"}'])
  assert result.returncode == 1 and '--checkpoint is required' in result.stderr


@pytest.mark.parametrize('batch_norm', ['batch_stats', 'inference'])
def test_savedmodel_of_an_import_matches_reference(full_checkpoint, full_variables, tmp_path,
                                                   batch_norm):
  from vid2depth_indoor import export_lib  # pylint: disable=import-outside-toplevel
  lines = []
  result = checkpoint_import.import_checkpoint(full_checkpoint, str(tmp_path / 'out'), 64, 192,
                                               export_savedmodel=True, batch_norm=batch_norm,
                                               log=lines.append)
  assert result.savedmodel_dir == str(tmp_path / 'out' / checkpoint_import.SAVEDMODEL_SUBDIR)
  assert any(f'batch norm mode of the imported model: {batch_norm}' in line for line in lines)
  loaded = export_lib.load(result.savedmodel_dir)
  assert loaded.experiment.export.batch_norm == batch_norm
  rng = np.random.default_rng(71)
  image = rng.integers(0, 256, (2, 64, 192, 3), dtype=np.uint8)
  stack = rng.integers(0, 256, (2, 64, 192, 9), dtype=np.uint8)
  disparity = loaded.depth(image)['disparity']
  expected = ref.depth_forward(full_variables, image / 255.0, batch_norm, dtype=np.float64)[0]
  np.testing.assert_allclose(disparity, expected, rtol=RTOL)
  egomotion = loaded.egomotion(stack)
  expected = ref.egomotion_forward(full_variables, stack / 255.0, batch_norm, dtype=np.float64)
  np.testing.assert_allclose(egomotion, expected, atol=RTOL * np.abs(expected).max())
