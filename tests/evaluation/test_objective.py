"""vid2depth_indoor/evaluation/objective.py and scripts/check_objective.py.

The check rests on two facts of the loss, tested here against the real compute_losses: the
photometric terms do not change when depth and translation are scaled together, and the
unnormalised smoothness of c * disparity is c times that of the disparity (normalised: the
same). The break-even arithmetic is checked on hand-made numbers; the program on the 7-Scenes
frames of ../shared/data.
"""

import dataclasses
import io
import os
import re
import subprocess
import sys

import numpy as np
import pytest

from gen_data import common
from gen_data import tum
from tests.conftest import REPO_ROOT
from vid2depth_indoor import config as config_lib
from vid2depth_indoor.evaluation import objective

WIDTH, HEIGHT, STRIDE = 160, 96, 5


def sequence_frames(path):
  reporter = common.Reporter(prefix='test', err=io.StringIO(), quiet=True)
  return tum.load_tum_sequence(str(path), 0.02, reporter).frames


def synthetic_intrinsics(frames):
  """freiburg3 scaled to the fixture's 640x480: the preset itself."""
  k, _, _ = tum.camera_intrinsics('freiburg3', '')
  return k


def scaled(inputs, c):
  """Disparity x c, translation / c: the same scene seen by a model with another scale."""
  out = dict(inputs)
  out['disparities'] = [[d * c for d in frame] for frame in inputs['disparities']]
  ego = inputs['egomotion'].copy()
  ego[..., :3] /= c
  out['egomotion'] = ego
  return out


@pytest.fixture(scope='module')
def synthetic_inputs(synthetic_sequence):
  frames = sequence_frames(synthetic_sequence)
  snippet = [frames[i] for i in (10, 10 + STRIDE, 10 + 2 * STRIDE)]
  return objective.snippet_inputs(snippet, synthetic_intrinsics(frames), WIDTH, HEIGHT, 5000.0)


def test_snippet_inputs_are_scaled_to_mean_disparity_one(synthetic_inputs):
  full = [frame[0] for frame in synthetic_inputs['disparities']]
  assert np.mean(full) == pytest.approx(1.0, rel=1e-4)
  assert synthetic_inputs['image_stack'].shape == (1, HEIGHT, WIDTH, 9)
  assert [d.shape for d in synthetic_inputs['disparities'][0]] == [
      (1, HEIGHT >> s, WIDTH >> s, 1) for s in range(4)]
  k = synthetic_inputs['intrinsics'][0]
  assert k[1, 0, 0] == pytest.approx(k[0, 0, 0] / 2) and k[3, 1, 2] == pytest.approx(k[0, 1, 2] / 8)


@pytest.mark.parametrize('loss_mode', ['paper', 'vid2depth'])
def test_photometric_terms_ignore_the_scale_and_smoothness_is_linear_in_it(synthetic_inputs,
                                                                          loss_mode):
  loss = config_lib.LossConfig(loss_mode=loss_mode)
  base = objective.weighted_terms(synthetic_inputs, loss, constant=False)
  for c in (0.2, 5.0):
    other = objective.weighted_terms(scaled(synthetic_inputs, c), loss, constant=False)
    assert other['photometric'] == pytest.approx(base['photometric'], rel=2e-3)
    assert other['smooth'] == pytest.approx(c * base['smooth'], rel=1e-4)
  mean = dataclasses.replace(loss, smooth_normalization='mean')
  base = objective.weighted_terms(synthetic_inputs, mean, constant=False)
  other = objective.weighted_terms(scaled(synthetic_inputs, 5.0), mean, constant=False)
  assert other['smooth'] == pytest.approx(base['smooth'], rel=1e-4)


def test_constant_disparity_has_no_smoothness_and_the_truth_explains_rendered_frames_better(
    synthetic_inputs):
  loss = config_lib.LossConfig()
  true = objective.weighted_terms(synthetic_inputs, loss, constant=False)
  const = objective.weighted_terms(synthetic_inputs, loss, constant=True)
  assert const['smooth'] == 0.0 and true['smooth'] > 0
  # The synthetic depth is rendered from the colour frame's own pose: exactly registered.
  assert true['photometric'] < 0.97 * const['photometric']


def test_break_even_and_advantage_arithmetic():
  report = objective.ObjectiveReport(snippets=3, skipped=0, photometric_true=0.50,
                                     photometric_constant=0.56, smooth_unit=0.04,
                                     normalization='none')
  assert report.gain == pytest.approx(0.06)
  assert report.break_even == pytest.approx(1.5)
  assert report.advantage(1.0) == pytest.approx(0.02)
  assert report.advantage(5.0) == pytest.approx(-0.14)
  assert report.advantage(1.5) == pytest.approx(0.0, abs=1e-12)
  mean = dataclasses.replace(report, normalization='mean')
  assert mean.break_even is None
  assert mean.advantage(0.1) == mean.advantage(10.0) == pytest.approx(0.02)
  worse = dataclasses.replace(report, photometric_true=0.6)
  assert worse.break_even == 0.0


def test_fill_depth_holes():
  depth = np.full((20, 30), 2.0, np.float32)
  depth[:, 15:] = 4.0
  depth[5:9, 3:7] = 0.0  # a hole inside the 2 m half
  filled = objective.fill_depth_holes(depth)
  assert (filled > 0).all()
  assert np.allclose(filled[6:8, 4:6], 2.0, atol=1e-3)
  assert np.array_equal(filled[depth > 0], depth[depth > 0])
  assert objective.fill_depth_holes(np.ones((4, 4), np.float32)).tolist() == np.ones((4, 4)).tolist()
  with pytest.raises(objective.FormatError, match='no.*valid pixel|without a single valid'):
    objective.fill_depth_holes(np.zeros((4, 4), np.float32))


def test_snippets_without_depth_are_skipped_and_counted(synthetic_sequence):
  frames = sequence_frames(synthetic_sequence)
  holed = [dataclasses.replace(f, depth_file=None) if i == 5 else f
           for i, f in enumerate(frames)]
  report = objective.objective_report(holed, synthetic_intrinsics(frames),
                                      config_lib.LossConfig(), 64, 32, 3, STRIDE, 5000.0)
  # 30 frames: starts 0, 5, 10, 15 (start 20 would need frame 30); frame 5 is in the first two.
  assert (report.snippets, report.skipped) == (2, 2)
  no_depth = [dataclasses.replace(f, depth_file=None) for f in frames]
  with pytest.raises(objective.FormatError, match='none of the 4 snippets'):
    objective.objective_report(no_depth, synthetic_intrinsics(frames), config_lib.LossConfig(),
                               64, 32, 3, STRIDE, 5000.0)


def run_check(args):
  env = dict(os.environ, PYTHONPATH=str(REPO_ROOT))
  return subprocess.run([sys.executable, str(REPO_ROOT / 'scripts' / 'check_objective.py')] + args,
                        capture_output=True, text=True, env=env, timeout=300)


def test_program_on_7scenes_reports_the_collapse_of_the_default_loss(seven_scenes_dir):
  result = run_check([f'--dataset_dir={seven_scenes_dir}', '--intrinsics=585,585,320,240',
                      f'--img_width={WIDTH}', f'--img_height={HEIGHT}', '--max_snippets=4'])
  assert result.returncode == 0, result.stderr
  out = result.stdout
  assert '4 snippets evaluated, 0 skipped' in out
  gain = float(re.search(r'photometric gain of the true depth \(G\)\s+([-\d.]+)', out).group(1))
  unit = float(re.search(r'smoothness cost of the true depth\s+([\d.]+)', out).group(1))
  break_even = float(re.search(r'break-even mean disparity \(D\* = G/S1\)\s+([\d.]+)', out).group(1))
  start = float(re.search(r"depth net's starting mean disparity\s+([\d.]+)", out).group(1))
  assert gain > 0 and unit > 0
  assert break_even == pytest.approx(gain / unit, rel=1e-2)  # printed to 4 decimals
  # sigmoid heads near 0.5 at initialisation: 0.01 + 10 * ~0.5.
  assert 3.0 < start < 8.0
  assert break_even < start
  assert 'verdict: at the depth net\'s starting scale a CONSTANT depth' in out


def test_program_bad_input_is_one_line(tmp_path):
  result = run_check([f'--dataset_dir={tmp_path / "missing"}'])
  assert result.returncode == 1
  assert result.stderr.strip().count('\n') == 0 and 'not a folder' in result.stderr
  result = run_check(['--dataset_dir=x', '--img_width=100'])
  assert result.returncode == 1 and 'divisible by 16' in result.stderr


def test_program_refuses_a_camera_preset_at_another_size_as_gen_data_does(tmp_path):
  from gen_data import synthetic  # pylint: disable=import-outside-toplevel
  sequence = tmp_path / 'small'
  synthetic.generate_sequence(str(sequence), num_frames=12, seed=3, width=320, height=240,
                              num_workers=1, log=None)
  result = run_check([f'--dataset_dir={sequence}', '--camera=freiburg3', '--img_width=64',
                      '--img_height=32'])
  assert result.returncode == 1
  assert 'frames are 320x240 but the --camera=freiburg3 intrinsics are for 640x480' in result.stderr
