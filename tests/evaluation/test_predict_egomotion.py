"""vid2depth_indoor/predict_egomotion.py and evaluate.py's strided ego-motion snippets.

The synthetic fixture (30 frames, each frame's nearest ground-truth pose exactly its own) gives
20 snippets of 3 frames 5 apart. References are computed here independently: frames decoded and
resized with PIL, poses read with numpy from groundtruth.txt.
"""

import json
import os
import shutil
import subprocess
import sys

import numpy as np
import pytest
from PIL import Image

from tests.conftest import REPO_ROOT
from vid2depth_indoor import output_dirs
from vid2depth_indoor.data import format as data_format
from vid2depth_indoor.evaluation import egomotion as ego
from vid2depth_indoor.evaluation import egomotion_predictions as pe

HEIGHT, WIDTH, SEQ, STRIDE = 32, 64, 3, 5
NUM_FRAMES = 30  # tests.conftest.SYNTHETIC_FIXTURE_FRAMES


def run_program(module, args):
  env = dict(os.environ, PYTHONPATH=str(REPO_ROOT))
  return subprocess.run([sys.executable, '-m', module] + args, capture_output=True, text=True,
                        env=env, timeout=300, cwd=str(REPO_ROOT))


def rgb_list(sequence):
  """[(timestamp as written, absolute path)] of rgb.txt, read by hand."""
  out = []
  with open(os.path.join(sequence, 'rgb.txt')) as f:
    for line in f:
      if line.strip() and not line.startswith('#'):
        stamp, path = line.split()[:2]
        out.append((stamp, os.path.join(sequence, path)))
  return out


def frame_poses(sequence):
  """The ground-truth pose of every rgb frame (the synthetic grid puts each exactly on one)."""
  gt = np.loadtxt(os.path.join(sequence, 'groundtruth.txt'), comments='#')
  times = np.array([float(stamp) for stamp, _ in rgb_list(sequence)])
  nearest = np.abs(gt[:, None, 0] - times[None]).argmin(axis=0)
  assert np.allclose(gt[nearest, 0], times, atol=1e-6)
  return gt[nearest, 1:]


def pil_frame(path):
  with Image.open(path) as image:
    return np.asarray(image.convert('RGB').resize((WIDTH, HEIGHT), Image.BILINEAR))


# ----------------------------------------------------------------------------------------------
# (a) The files written, with a fake model that reports which frames it was given.


class FakeModel:
  """Row j of a snippet's output: [mean of frame j, mean of frame j+1, 0, 0, 0, B]."""

  def __init__(self):
    self.batches = []

  def __call__(self, stack):
    assert stack.dtype == np.uint8 and stack.shape[1:] == (HEIGHT, WIDTH, 3 * SEQ)
    self.batches.append(stack.shape[0])
    means = stack.reshape(stack.shape[0], HEIGHT, WIDTH, SEQ, 3).astype(np.float64).mean(
        axis=(1, 2, 4))  # [B, S]
    out = np.zeros((stack.shape[0], SEQ - 1, 6), np.float32)
    out[..., 0], out[..., 1] = means[:, :-1], means[:, 1:]
    out[..., 5] = stack.shape[0]
    return out


def test_files_names_shapes_and_frames(synthetic_sequence, tmp_path):
  frames = pe.load_sequence(str(synthetic_sequence))
  fake = FakeModel()
  model = pe.EgomotionModel(fake, HEIGHT, WIDTH, SEQ)
  stats = pe.predict_sequence(frames, model, STRIDE, str(tmp_path), batch_size=7,
                              log=lambda _: None)
  listed = rgb_list(str(synthetic_sequence))
  count = NUM_FRAMES - (SEQ - 1) * STRIDE
  assert stats['snippets'] == count and stats['skipped'] == 0
  assert fake.batches == [7, 7, 6]
  written = sorted(f'{stamp}.npy' for stamp, _ in listed[:count])
  # Beside them, the record of the files it wrote (output_dirs.py): exactly those.
  assert sorted(os.listdir(tmp_path)) == sorted(written + ['egomotion.files'])
  assert sorted(os.path.basename(p) for p in output_dirs.recorded_files(
      str(tmp_path), 'egomotion.json')) == written
  means = [pil_frame(path).astype(np.float64).mean() for _, path in listed]
  for i in range(count):
    motion = np.load(tmp_path / f'{listed[i][0]}.npy')
    assert motion.dtype == np.float32 and motion.shape == (SEQ - 1, 6)
    expected = [means[i + j * STRIDE] for j in range(SEQ)]  # frames i, i+5, i+10
    np.testing.assert_allclose(motion[:, 0], expected[:-1], atol=1e-4)
    np.testing.assert_allclose(motion[:, 1], expected[1:], atol=1e-4)


def test_undecodable_frame_skips_its_snippets(synthetic_sequence, tmp_path):
  sequence = tmp_path / 'sequence'
  shutil.copytree(synthetic_sequence, sequence)
  broken = rgb_list(str(sequence))[7][1]
  with open(broken, 'wb') as f:
    f.write(b'not an image')
  out = tmp_path / 'out'
  out.mkdir()
  stats = pe.predict_sequence(pe.load_sequence(str(sequence)),
                              pe.EgomotionModel(FakeModel(), HEIGHT, WIDTH, SEQ), STRIDE,
                              str(out), batch_size=4, log=lambda _: None)
  # Frame 7 is in the snippets starting at 2 (2, 7, 12) and 7 (7, 12, 17) only.
  assert stats['skipped'] == 2 and stats['snippets'] == 18
  assert len(stats['bad_frames']) == 1 and broken in stats['bad_frames'][0]
  stamps = [stamp for stamp, _ in rgb_list(str(sequence))]
  assert not (out / f'{stamps[2]}.npy').exists() and (out / f'{stamps[3]}.npy').exists()


def test_too_short_sequence(synthetic_sequence, tmp_path):
  frames = pe.load_sequence(str(synthetic_sequence))
  assert len(pe.snippet_starts(NUM_FRAMES, SEQ, 14)) == 2  # 0..28 and 1..29
  with pytest.raises(pe.PredictionError, match='lower --sample_every'):
    pe.predict_sequence(frames, pe.EgomotionModel(FakeModel(), HEIGHT, WIDTH, SEQ), 15,
                        str(tmp_path), batch_size=4, log=lambda _: None)


@pytest.mark.slow
def test_tiny_export_end_to_end(synthetic_sequence, tmp_path):
  """A real 64x32 SavedModel through the program; outputs equal the model on PIL frames."""
  from vid2depth_indoor import config as config_lib
  from vid2depth_indoor import export_lib
  from vid2depth_indoor import train_lib
  experiment = config_lib.ExperimentConfig(
      data=config_lib.DataConfig(img_height=HEIGHT, img_width=WIDTH, seq_length=SEQ))
  train_lib.set_seeds(1)
  model_dir = export_lib.export_saved_model(train_lib.build_model(experiment), experiment,
                                            str(tmp_path / 'model'))
  out = tmp_path / 'ego'
  args = [f'--model_dir={model_dir}', f'--dataset_dir={synthetic_sequence}',
          f'--output_dir={out}', '--batch_size=6']
  result = run_program('vid2depth_indoor.predict_egomotion', args)
  assert result.returncode == 0, result.stderr
  assert 'wrote 20 snippets' in result.stdout and '20/20 snippets' in result.stdout
  with open(out / 'egomotion.json') as f:
    info = json.load(f)
  assert (info['sample_every'], info['seq_length'], info['snippets'], info['complete']) == (
      STRIDE, SEQ, 20, True)
  assert info['flip_images'] is False
  listed = rgb_list(str(synthetic_sequence))
  assert len([n for n in os.listdir(out) if n.endswith('.npy')]) == 20
  loaded = export_lib.load(model_dir)
  for i in (0, 13, 19):
    stack = np.concatenate([pil_frame(listed[i + j * STRIDE][1]) for j in range(SEQ)], axis=2)
    expected = loaded.egomotion(stack[None])[0]
    np.testing.assert_allclose(np.load(out / f'{listed[i][0]}.npy'), expected, atol=1e-5)
  # A second run into the same folder needs --overwrite.
  result = run_program('vid2depth_indoor.predict_egomotion', args)
  assert result.returncode == 1 and '--overwrite' in result.stderr.strip().splitlines()[-1]
  # --seq_length must agree with the model.
  result = run_program('vid2depth_indoor.predict_egomotion', args + ['--overwrite',
                                                                     '--seq_length=5'])
  assert result.returncode == 1
  assert result.stderr.strip().splitlines()[-1].startswith('error: --seq_length=5, but')


def test_saved_model_without_config_asset(tmp_path):
  """A foreign SavedModel: S from its signature's channels, the size from the caller."""
  import tensorflow as tf
  module = tf.Module()

  @tf.function(input_signature=[tf.TensorSpec([None, None, None, 9], tf.uint8)])
  def egomotion(image_stack):
    # Row j: the mean of frame j, so the test sees which frames went in.
    frames = tf.reshape(tf.cast(image_stack, tf.float32), tf.concat(
        [tf.shape(image_stack)[:3], [3, 3]], 0))
    means = tf.reduce_mean(frames, axis=[1, 2, 4])  # [B, 3]
    return {'egomotion': tf.tile(means[:, :2, None], [1, 1, 6])}

  module.egomotion = egomotion
  tf.saved_model.save(module, str(tmp_path / 'foreign'), signatures={'egomotion': egomotion})
  with pytest.raises(pe.PredictionError, match='--img_height and --img_width'):
    pe.open_model(str(tmp_path / 'foreign'))
  with pytest.raises(pe.PredictionError, match='--seq_length=5'):
    pe.open_model(str(tmp_path / 'foreign'), seq_length=5, height=HEIGHT, width=WIDTH)
  model = pe.open_model(str(tmp_path / 'foreign'), height=HEIGHT, width=WIDTH)
  assert (model.seq_length, model.height, model.width, model.flip_images) == (3, HEIGHT, WIDTH,
                                                                               None)
  stack = np.zeros((2, HEIGHT, WIDTH, 9), np.uint8)
  stack[1, ..., 3:6] = 90
  out = model.predict(stack)
  assert out.shape == (2, 2, 6)
  np.testing.assert_allclose(out[1, :, 0], [0.0, 90.0])


# ----------------------------------------------------------------------------------------------
# (b) Ground-truth vectors in the writer's format through evaluate.py.


def write_ground_truth(sequence, directory, stride, flipped=False, info=True):
  """Ground-truth snippet ego-motion at `stride`, as predict_egomotion.py writes predictions."""
  os.makedirs(directory)
  poses = frame_poses(sequence)
  listed = rgb_list(sequence)
  count = len(pe.snippet_starts(len(listed), SEQ, stride))
  for i in range(count):
    motion = ego.snippet_egomotion_from_poses(poses[[i + j * stride for j in range(SEQ)]])
    if flipped:
      motion = data_format.flip_egomotion(motion)
    np.save(os.path.join(directory, f'{listed[i][0]}.npy'), motion.astype(np.float32))
  if info:
    pe.write_info(directory, {'sample_every': stride, 'seq_length': SEQ,
                              'dataset_dir': sequence, 'complete': True})
  return count


def ego_rows(stdout):
  """{method: (ATE SfMLearner, RPE rot deg, used, skipped)} from evaluate.py's ego table."""
  lines = stdout.splitlines()
  header = next(i for i, line in enumerate(lines) if line.split()[:2] == ['Method', 'ATE'])
  rows = {}
  for line in lines[header + 2:]:
    if not line.strip():
      break
    fields = line.split()
    rows[fields[0]] = (float(fields[1]), float(fields[6]), int(fields[7]), int(fields[9]))
  return rows


def test_evaluate_ground_truth_at_the_training_stride(synthetic_sequence, tmp_path):
  sequence = str(synthetic_sequence)
  assert write_ground_truth(sequence, str(tmp_path / 'gt'), STRIDE) == 20
  write_ground_truth(sequence, str(tmp_path / 'flip'), STRIDE, flipped=True)
  write_ground_truth(sequence, str(tmp_path / 'nojson'), STRIDE, info=False)
  sources = ','.join(f'{name}={tmp_path / name}' for name in ('gt', 'flip', 'nojson'))
  result = run_program('vid2depth_indoor.evaluate', [
      f'--dataset_dir={sequence}', f'--egomotion_predictions={sources}',
      '--flipped_egomotion=flip'])
  assert result.returncode == 0, result.stderr
  rows = ego_rows(result.stdout)
  # The json's stride: exact (float32 rounding only); mirrored back: exact too.
  for name in ('gt', 'flip'):
    ate, rot, used, skipped = rows[name]
    assert ate < 1e-4 and rot < 1e-2 and (used, skipped) == (20, 0), (name, rows[name])
  # No json: consecutive frames (stride 1), the wrong ground truth for stride-5 vectors.
  ate, rot, used, _ = rows['nojson']
  assert ate > 1e-3 and rot > 1.0 and used == 20
  # The stride flag: right for the json-less folder, wrong (and overriding) for the others.
  result = run_program('vid2depth_indoor.evaluate', [
      f'--dataset_dir={sequence}', f'--egomotion_predictions={sources}',
      '--flipped_egomotion=flip', '--egomotion_stride=1'])
  assert result.returncode == 0, result.stderr
  rows = ego_rows(result.stdout)
  assert rows['gt'][0] > 1e-3 and rows['gt'][1] > 1.0
  assert 'overrides the sample_every 5' in result.stderr
  result = run_program('vid2depth_indoor.evaluate', [
      f'--dataset_dir={sequence}', f'--egomotion_predictions=nojson={tmp_path / "nojson"}',
      f'--egomotion_stride={STRIDE}'])
  assert result.returncode == 0, result.stderr
  ate, rot, used, skipped = ego_rows(result.stdout)['nojson']
  assert ate < 1e-4 and rot < 1e-2 and (used, skipped) == (20, 0)
  assert 'snippets of frames 5 apart' in result.stdout


def test_evaluate_json_folder_with_a_test_list(synthetic_sequence, synthetic_data_dir, tmp_path):
  # test.txt holds only the odd frames; a folder with egomotion.json still indexes the whole
  # sequence (the test list's own folder).
  write_ground_truth(str(synthetic_sequence), str(tmp_path / 'gt'), STRIDE)
  result = run_program('vid2depth_indoor.evaluate', [
      f'--test_list={synthetic_data_dir}/test.txt', f'--egomotion_predictions=gt={tmp_path}/gt'])
  assert result.returncode == 0, result.stderr
  ate, rot, used, skipped = ego_rows(result.stdout)['gt']
  assert ate < 1e-4 and rot < 1e-2 and (used, skipped) == (20, 0)


def test_evaluate_bad_json_is_one_line(synthetic_sequence, tmp_path):
  directory = tmp_path / 'gt'
  write_ground_truth(str(synthetic_sequence), str(directory), STRIDE)
  (directory / 'egomotion.json').write_text('{"sample_every": 0, "seq_length": 3}')
  result = run_program('vid2depth_indoor.evaluate', [
      f'--dataset_dir={synthetic_sequence}', f'--egomotion_predictions=gt={directory}'])
  assert result.returncode == 1
  last = result.stderr.strip().splitlines()[-1]
  assert last.startswith('error: ') and 'sample_every=0' in last


# ----------------------------------------------------------------------------------------------
# (c) Bad input: one line, before TensorFlow loads.


def test_missing_model_dir_is_one_line(synthetic_sequence, tmp_path):
  result = run_program('vid2depth_indoor.predict_egomotion', [
      f'--model_dir={tmp_path}/missing', f'--dataset_dir={synthetic_sequence}',
      f'--output_dir={tmp_path}/out'])
  assert result.returncode == 1
  lines = result.stderr.strip().splitlines()
  assert len(lines) == 1 and lines[0].startswith(f'error: --model_dir={tmp_path}/missing: no such')
  assert not (tmp_path / 'out').exists()


def test_bad_dataset_dir_is_one_line(tmp_path):
  model_dir = tmp_path / 'model'
  model_dir.mkdir()
  (model_dir / 'saved_model.pb').write_bytes(b'')  # passes the cheap check; never loaded
  result = run_program('vid2depth_indoor.predict_egomotion', [
      f'--model_dir={model_dir}', f'--dataset_dir={tmp_path}/nowhere',
      f'--output_dir={tmp_path}/out'])
  assert result.returncode == 1
  lines = result.stderr.strip().splitlines()
  assert len(lines) == 1 and 'nowhere' in lines[0] and 'not a folder' in lines[0]
