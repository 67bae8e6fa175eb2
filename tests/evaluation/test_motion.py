"""evaluation/motion.py (scripts/motion_report.py): true directions, the resultant length, and the
agreement of gen_data's essential-matrix directions with the synthetic sequence's poses."""

import subprocess
import sys

import cv2
import numpy as np
import pytest

from gen_data import pipeline
from gen_data import rectify
from gen_data.common import Reporter
from vid2depth_indoor.config import GenDataConfig
from vid2depth_indoor.data import reader
from vid2depth_indoor.evaluation import egomotion
from vid2depth_indoor.evaluation import motion


def test_strip_frames_and_stamps():
  assert motion.strip_frame_indices('12.5', 40, 3, 5) == [35, 40, 45]
  assert motion.strip_frame_indices('12.5_s2', 40, 3, 5) == [30, 40, 50]
  assert motion.strip_frame_indices('12.5_s3', 40, 5, 2) == [28, 34, 40, 46, 52]
  assert motion.strip_stamp('12.5_s2') == '12.5' and motion.strip_stamp('12.5') == '12.5'
  assert motion.strip_stamp('a_sb') == 'a_sb'


def test_resultant_length_by_hand():
  assert motion.resultant_length(np.array([[1.0, 0, 0], [1.0, 0, 0]])) == pytest.approx(1.0)
  assert motion.resultant_length(np.array([[1.0, 0, 0], [-1.0, 0, 0]])) == pytest.approx(0.0)
  assert motion.resultant_length(np.array([[1.0, 0, 0], [0, 1.0, 0]])) == pytest.approx(
      np.sqrt(0.5))


def test_true_directions_in_rectified_frames_are_the_priors_mapping():
  rng = np.random.default_rng(3)
  poses = []
  for _ in range(3):
    r = cv2.Rodrigues(rng.normal(0, 0.05, 3))[0]
    poses.append(np.r_[rng.normal(0, 0.1, 3), egomotion.matrix_to_quaternion(r)])
  rotations = np.stack([rectify.rotation_from_poses(poses[1], p) for p in poses])
  r_wm = egomotion.pose_to_matrix(poses[1])[:3, :3]
  t_mi = np.stack([r_wm.T @ (p[:3] - poses[1][:3]) for p in poses])
  units = np.stack([t / n if (n := np.linalg.norm(t)) > 0 else t for t in t_mi])
  np.testing.assert_allclose(motion.true_directions(poses, rotations),
                             reader.translation_prior_directions(units), atol=1e-6)
  raw = egomotion.snippet_egomotion_from_poses(np.array(poses))[:, :3]
  np.testing.assert_allclose(motion.true_directions(poses, None),
                             raw / np.linalg.norm(raw, axis=1, keepdims=True), atol=1e-12)


@pytest.fixture(scope='module')
def rectified_synthetic(synthetic_sequence, module_tmp):
  out = module_tmp('motion') / 'data'
  pipeline.generate(GenDataConfig(dataset_dir=str(synthetic_sequence), data_dir=str(out),
                                  img_width=64, img_height=32, seq_length=3, sample_every=2,
                                  num_threads=1, rectify='estimated'), Reporter(quiet=True))
  return out


def test_the_essential_matrix_directions_follow_the_synthetic_camera(rectified_synthetic):
  constant = np.array([[[1.0, 0.0, 0.0, 0.0, 0.0, 0.0]] * 2])
  (report,) = motion.motion_report(str(rectified_synthetic),
                                   egomotion_fn=lambda stack: constant)
  assert report.strips == 13
  cos = np.array(report.estimated_cos)
  assert len(cos) == 26 and np.median(cos) > 0.8 and np.all(cos > 0)
  truth = np.concatenate(report.truth)
  # The "model" predicts +x everywhere: its cosine is each true direction's x component.
  np.testing.assert_allclose(report.model_cos, truth[:, 0], atol=1e-9)
  assert 0 <= motion.resultant_length(truth) <= 1
  table = motion.summary_lines([report])
  assert table[2].startswith(f'| {report.folder} | 13 |')
  # The triangulated lengths against |t| x mean(1 / depth) of the rendered middle frame.
  ratio = np.array(report.length_ratio)
  print('length ratios', np.round(np.percentile(ratio, [0, 25, 50, 75, 100]), 3))
  assert len(ratio) == 26 and 0.85 < np.median(ratio) < 1.15
  assert f'{np.median(ratio):.2f} (' in table[2]


def test_mean_inverse_depth_by_hand():
  depth = np.array([[2.0, 4.0], [0.0, np.inf]])  # 0 (no reading) and inf are left out
  assert motion.mean_inverse_depth(depth) == pytest.approx((0.5 + 0.25) / 2)
  assert np.isnan(motion.mean_inverse_depth(np.zeros((2, 2))))


def test_the_program_prints_the_table_and_refuses_a_folder_without_a_record(
    rectified_synthetic, tmp_path):
  run = subprocess.run([sys.executable, 'scripts/motion_report.py',
                        f'--data_dir={rectified_synthetic}'], capture_output=True, text=True,
                       check=False)
  assert run.returncode == 0, run.stderr
  assert '| sequence | strips |' in run.stdout
  bad = subprocess.run([sys.executable, 'scripts/motion_report.py', f'--data_dir={tmp_path}'],
                       capture_output=True, text=True, check=False)
  assert bad.returncode == 1
  lines = [ln for ln in bad.stderr.splitlines() if ln.strip()]
  assert len(lines) == 1 and 'gen_data.json' in lines[0] and '--data_dir' in lines[0]


def test_the_direction_plot_has_a_row_per_sequence(rectified_synthetic, tmp_path):
  from PIL import Image  # pylint: disable=import-outside-toplevel
  (report,) = motion.motion_report(str(rectified_synthetic),
                                   egomotion_fn=lambda stack: np.ones((1, 2, 6)))
  assert report.strides == [1] * 13 and len(report.model) == 13
  path = tmp_path / 'directions.png'
  motion.direction_plot(str(path), [report, report])
  with Image.open(path) as im:
    assert im.size == (750, 380)  # 7.5 x 1.9 inches a row at 100 dpi
