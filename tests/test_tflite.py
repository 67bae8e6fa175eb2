"""TensorFlow Lite export (vid2depth_indoor/tflite_export.py, tflite_runner.py; export.py,
elwf_inference.py and stream.py --tflite_path).

One tiny 64x32 model (seeded, batch-norm statistics perturbed, its last disparity conv's kernel
scaled so that a fresh model's depth has structure) is exported once as a SavedModel and once
per quantisation; each .tflite is compared per pixel with the SavedModel on real 7-Scenes frames.
The ELWF tests use test_ensemble's small fake members (known outputs, tiny files).
"""

import json
import os
import subprocess
import sys

import numpy as np
import pytest
import scipy.ndimage
import tensorflow as tf

from tests.conftest import REPO_ROOT, startup_line
from tests.test_ensemble import member_dirs  # pylint: disable=unused-import
from tests.test_export import HEIGHT, WIDTH, perturb_batch_norm, tiny_experiment
from tests.test_stream import check_outputs, video  # pylint: disable=unused-import
from vid2depth_indoor import config as config_lib
from vid2depth_indoor import ensemble
from vid2depth_indoor import export_lib
from vid2depth_indoor import model as model_lib
from vid2depth_indoor import tflite_export
from vid2depth_indoor import tflite_runner
from vid2depth_indoor import train_lib
from vid2depth_indoor.evaluation import metrics

QUANTIZATIONS = tflite_runner.QUANTIZATIONS
DISP_KERNEL_SCALE = 5.0  # A fresh model's disparity is nearly flat; this gives it structure.
FRAMES = 8


def median_scaled_abs_rel(reference, depth):
  """Mean over frames of AbsRel(reference, depth * median(reference) / median(depth))."""
  values = []
  for ref, pred in zip(reference, depth):
    ref, pred = ref.ravel().astype(np.float64), pred.ravel().astype(np.float64)
    values.append(metrics.compute_errors(ref, pred * np.median(ref) / np.median(pred))['abs_rel'])
  return float(np.mean(values))


@pytest.fixture(scope='module')
def rgb_dir(seven_scenes_dir):
  return str(seven_scenes_dir / 'rgb')


@pytest.fixture(scope='module')
def frames(rgb_dir):
  return tflite_export.representative_frames(rgb_dir, WIDTH, HEIGHT, FRAMES)


@pytest.fixture(scope='module')
def tiny(module_tmp):
  """(model, experiment, checkpoint dir, SavedModel dir) of the tiny model."""
  experiment = tiny_experiment()
  train_lib.set_seeds(1)
  model = train_lib.build_model(experiment)
  perturb_batch_norm(model)
  kernel = model.depth_net.disp1.conv.kernel
  kernel.assign(kernel * DISP_KERNEL_SCALE)
  root = module_tmp('tiny')
  checkpoint_dir = str(root / 'ckpt')
  config_lib.save_config(experiment, checkpoint_dir)
  step = tf.Variable(0, dtype=tf.int64)
  optimizer = model_lib.make_optimizer(experiment.train)
  tf.train.CheckpointManager(train_lib.make_checkpoint(model, optimizer, step), checkpoint_dir,
                             max_to_keep=1, checkpoint_name='model').save(checkpoint_number=0)
  saved_model = export_lib.export_saved_model(model, experiment, str(root / 'saved_model'))
  return model, experiment, checkpoint_dir, saved_model


@pytest.fixture(scope='module')
def reference(tiny, frames):
  depth = export_lib.load(tiny[3]).depth(frames)['depth']
  # The comparisons below mean something only if the depth has structure.
  assert np.log(depth).std() >= 0.1
  return depth


@pytest.fixture(scope='module')
def tflites(tiny, rgb_dir, module_tmp):
  """{quantisation: .tflite path} of the tiny model (int8 calibrated on 7-Scenes frames)."""
  model, experiment, checkpoint_dir, _ = tiny
  root = module_tmp('tflite')
  paths = {}
  for quantization in QUANTIZATIONS:
    paths[quantization] = str(root / f'depth_{quantization}.tflite')
    tflite_export.export_model(model, experiment, experiment.export, paths[quantization],
                               quantization, rgb_dir if quantization == 'int8' else '',
                               checkpoint=checkpoint_dir, max_frames=16, log=lambda _: None)
  return paths


TOLERANCE = {'none': 1e-4, 'float16': 1e-2}  # maximum relative difference per pixel
ABS_REL_LIMIT = 0.05  # median-scaled AbsRel vs the SavedModel (dynamic_range, int8)


@pytest.mark.slow
def test_each_quantization_against_saved_model(tflites, frames, reference):
  report = []
  for quantization in QUANTIZATIONS:
    model = tflite_runner.TFLiteDepthModel(tflites[quantization], num_threads=1)
    out = model.depth(frames)
    depth = out['depth']
    assert depth.shape == reference.shape and depth.dtype == np.float32
    np.testing.assert_allclose(out['depth'], 1.0 / out['disparity'], rtol=1e-5)
    relative = np.abs(depth - reference) / reference
    abs_rel = median_scaled_abs_rel(reference, depth)
    report.append(f'{quantization}: max rel {relative.max():.2e}, mean rel {relative.mean():.2e}'
                  f', median-scaled AbsRel {abs_rel:.4f}, '
                  f'{os.path.getsize(tflites[quantization]) / 2**20:.1f} MiB')
    if quantization in TOLERANCE:
      assert relative.max() <= TOLERANCE[quantization], report[-1]
    else:
      assert abs_rel <= ABS_REL_LIMIT, report[-1]
    assert relative.max() > 0 or quantization == 'none'
  print('\n' + '\n'.join(report))


def test_signature_names_dtypes_shapes(tflites):
  for quantization, path in tflites.items():
    model = tflite_runner.TFLiteDepthModel(path, num_threads=1)
    assert model.interpreter.get_signature_list() == {
        'depth': {'inputs': ['image'], 'outputs': ['depth', 'disparity']}}
    assert model.describe() == {
        'inputs': {'image': ('uint8', (1, HEIGHT, WIDTH, 3))},
        'outputs': {'depth': ('float32', (1, HEIGHT, WIDTH, 1)),
                    'disparity': ('float32', (1, HEIGHT, WIDTH, 1))}}, quantization
    settings = json.loads(open(tflite_export.settings_path(path)).read())
    assert settings['quantization'] == quantization
    assert settings['size_bytes'] == os.path.getsize(path)
    assert settings['checkpoint'] and settings['img_width'] == WIDTH


def test_int8_is_full_integer_inside(tflites):
  model = tflite_runner.TFLiteDepthModel(tflites['int8'], num_threads=1)
  ops = model.interpreter._get_ops_details()  # pylint: disable=protected-access
  dtypes = {t['index']: np.dtype(t['dtype']).name
            for t in model.interpreter.get_tensor_details()}
  convs = [op for op in ops if op['op_name'] == 'CONV_2D']
  assert convs and all(dtypes[op['inputs'][0]] == 'int8' and dtypes[op['inputs'][1]] == 'int8'
                       for op in convs)
  settings = json.loads(open(tflite_export.settings_path(tflites['int8'])).read())
  assert settings['representative_frames'] == 16


def test_bad_inputs_are_one_line_errors(tflites):
  model = tflite_runner.TFLiteDepthModel(tflites['none'], num_threads=1)
  good = np.zeros((1, HEIGHT, WIDTH, 3), np.uint8)
  with pytest.raises(tflite_runner.TFLiteError, match='dtype float32'):
    model.depth(good.astype(np.float32))
  with pytest.raises(tflite_runner.TFLiteError, match='add the batch axis'):
    model.depth(good[0])
  with pytest.raises(tflite_runner.TFLiteError, match=r'uint8 \[B, 32, 64, 3\].*resize frames'):
    model.depth(np.zeros((1, HEIGHT, WIDTH + 16, 3), np.uint8))
  assert model.depth(np.zeros((3, HEIGHT, WIDTH, 3), np.uint8))['depth'].shape == (
      3, HEIGHT, WIDTH, 1)  # A batch runs frame by frame.
  with pytest.raises(tflite_runner.TFLiteError, match='no such file'):
    tflite_runner.TFLiteDepthModel(tflites['none'] + '.missing')
  with pytest.raises(tflite_runner.TFLiteError, match='not a TensorFlow Lite model'):
    tflite_runner.TFLiteDepthModel(tflite_export.settings_path(tflites['none']))


def test_refusals(tiny, tmp_path):
  model, experiment, _, _ = tiny
  target = str(tmp_path / 'x.tflite')
  with pytest.raises(tflite_export.TFLiteExportError, match='bfloat16'):
    tflite_export.export_model(model, experiment,
                               config_lib.replace(experiment.export, precision='bfloat16'),
                               target)
  with pytest.raises(tflite_export.TFLiteExportError, match='--representative_data'):
    tflite_export.export_model(model, experiment, experiment.export, target, 'int8')
  open(target, 'w').write('mine')
  with pytest.raises(tflite_export.TFLiteExportError, match='--overwrite'):
    tflite_export.export_model(model, experiment, experiment.export, target)
  assert open(target).read() == 'mine'
  assert not os.path.exists(tflite_export.settings_path(target))


def run_program(name, *args):
  return subprocess.run([sys.executable, str(REPO_ROOT / 'vid2depth_indoor' / name),
                         *map(str, args)], capture_output=True, text=True, timeout=600,
                        cwd=REPO_ROOT)


def one_line_error(result, *needles):
  assert result.returncode == 1, result.stderr[-2000:]
  last = result.stderr.strip().splitlines()[-1]
  assert last.startswith('error: ') and 'Traceback' not in result.stderr, result.stderr[-2000:]
  for needle in needles:
    assert needle in last, last


# The programs' refusals (bfloat16, int8 without --representative_data, an existing file, the
# median filter) are cases of tests/test_bad_input_matrix.py, which checks that they come
# before TensorFlow loads.


@pytest.mark.slow
def test_export_program_writes_saved_model_and_tflite(tiny, frames, reference, tmp_path):
  checkpoint_dir = tiny[2]
  target = tmp_path / 'depth.tflite'
  target.write_text('old')
  result = run_program('export.py', f'--checkpoint_dir={checkpoint_dir}',
                       f'--export_dir={tmp_path / "sm"}', f'--tflite_path={target}',
                       '--tflite_quantization=float16', '--overwrite')
  assert result.returncode == 0, result.stderr[-3000:]
  assert 'wrote SavedModel' in result.stdout and 'wrote TensorFlow Lite model' in result.stdout
  # The oneDNN choice was made before TensorFlow loaded (its refusals are checked without it).
  assert result.stdout.splitlines()[0] == startup_line('export', HEIGHT * WIDTH)
  assert 'signature depth: image uint8[1, 32, 64, 3]' in result.stdout
  depth = tflite_runner.TFLiteDepthModel(str(target), num_threads=1).depth(frames)['depth']
  assert np.max(np.abs(depth - reference) / reference) <= 1e-2
  assert json.loads(open(str(target) + '.json').read())['quantization'] == 'float16'
  assert not [p for p in os.listdir(tmp_path) if p.startswith('.')]  # No temp files left.


# ----------------------------------------------------------------------------------------------
# ELWF pipelines (test_ensemble's fake members) and stream.py.


@pytest.fixture(scope='module')
def elwf_tflites(member_dirs, module_tmp):
  root = module_tmp('elwf_tflite')
  members = ensemble.load_members(member_dirs)
  paths = {}
  for kind in ('none', 'max'):
    paths[kind] = str(root / f'elwf_{kind}.tflite')
    tflite_export.export_pipeline(members, config_lib.EnsembleConfig(filter=kind, filter_size=5),
                                  paths[kind], log=lambda _: None)
  return paths


@pytest.mark.parametrize('kind', ['none', 'max'])
def test_elwf_tflite_equals_saved_model_pipeline(member_dirs, elwf_tflites, kind):
  rng = np.random.default_rng(5)
  image = rng.integers(0, 256, (2, HEIGHT, WIDTH, 3), dtype=np.uint8)
  members = ensemble.load_members(member_dirs)
  options = config_lib.EnsembleConfig(filter=kind, filter_size=5)
  expected = ensemble.make_pipeline(members, options)(tf.constant(image))
  out = tflite_runner.TFLiteDepthModel(elwf_tflites[kind], num_threads=1).depth(image)
  for key in ('depth', 'disparity'):
    np.testing.assert_allclose(out[key], expected[key].numpy(), rtol=1e-5)
  if kind == 'max':
    mean = ensemble.make_pipeline(members, config_lib.EnsembleConfig(filter='none'))(
        tf.constant(image))['disparity'].numpy()[..., 0]
    scipy_max = np.stack([scipy.ndimage.maximum_filter(m, size=5, mode='reflect') for m in mean])
    np.testing.assert_allclose(out['disparity'][..., 0], scipy_max, rtol=1e-6)
  settings = json.loads(open(tflite_export.settings_path(elwf_tflites[kind])).read())
  assert settings['kind'] == 'pipeline' and settings['pipeline']['ensemble']['filter'] == kind


def test_elwf_program_writes_tflite(member_dirs, tmp_path):
  target = tmp_path / 'elwf.tflite'
  result = run_program('elwf_inference.py', f'--model_dirs={",".join(member_dirs)}',
                       f'--tflite_path={target}', '--filter=max', '--filter_size=5')
  assert result.returncode == 0, result.stderr[-3000:]
  assert 'wrote pipeline TensorFlow Lite model' in result.stdout
  assert result.stdout.splitlines()[0] == startup_line('elwf_inference', HEIGHT * WIDTH)
  assert tflite_runner.TFLiteDepthModel(str(target)).describe()['inputs'] == {
      'image': ('uint8', (1, HEIGHT, WIDTH, 3))}


def test_stream_on_tflite(elwf_tflites, video, tmp_path):
  output_video = str(tmp_path / 'side_by_side.avi')
  arrays_dir = str(tmp_path / 'arrays')
  result = run_program('stream.py', f'--input={video}', f'--tflite_path={elwf_tflites["none"]}',
                       '--threads=1', '--batch_size=4', f'--output_video={output_video}',
                       f'--arrays_dir={arrays_dir}')
  assert result.returncode == 0, result.stderr[-3000:]
  assert 'TensorFlow Lite' in result.stdout and '(1 threads)' in result.stdout
  assert 'frames/s sustained' in result.stdout
  check_outputs(video, output_video, arrays_dir)
  result = run_program('stream.py', f'--input={video}', f'--tflite_path={tmp_path / "no.tflite"}')
  one_line_error(result, 'no such file')

