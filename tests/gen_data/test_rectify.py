"""--rectify (weak rectification, Bian et al. 2020): homographies, estimates, strips, _rot.txt."""

import math

import cv2
import numpy as np
import pytest
from PIL import Image

from gen_data import rectify
from gen_data.common import GenDataError
from tests.gen_data import fakes
from vid2depth_indoor.data import format as data_format
from vid2depth_indoor.evaluation.egomotion import matrix_to_quaternion

K = data_format.intrinsics_matrix(250.0, 250.0, 160.0, 120.0)  # of the 320x240 frames below
SIZE = (320, 240)
R_FIRST = cv2.Rodrigues(np.array([0.01, -0.02, 0.005]))[0]  # R_m0: about 1.3 degrees
R_LAST = cv2.Rodrigues(np.array([-0.015, 0.01, -0.012]))[0]  # R_m10


def texture(size=SIZE, seed=0) -> np.ndarray:
  """uint8 [H, W, 3]: random colour at several scales (SIFT finds hundreds of keypoints)."""
  w, h = size
  rng = np.random.default_rng(seed)
  acc = np.zeros((h, w, 3))
  for cell in (4, 8, 16, 32):
    coarse = rng.integers(0, 256, (h // cell + 2, w // cell + 2, 3), dtype=np.uint8)
    acc += np.asarray(Image.fromarray(coarse).resize((w + 2 * cell, h + 2 * cell),
                                                     Image.BICUBIC))[:h, :w]
  return np.clip(acc / 4, 0, 255).astype(np.uint8)


def rotated_view(image: np.ndarray, rotation: np.ndarray) -> np.ndarray:
  """What a camera rotated by R_mi^T from the target sees: pixel p_i = K R_mi^T K^-1 p_m."""
  h, w = image.shape[:2]
  return cv2.warpPerspective(image, K @ rotation.T @ np.linalg.inv(K), (w, h),
                             flags=cv2.INTER_LINEAR)


def interior_error(a: np.ndarray, b: np.ndarray, margin: int = 16) -> float:
  return float(np.abs(a.astype(float) - b.astype(float))[margin:-margin, margin:-margin].mean())


def degrees(rotation) -> float:
  return math.degrees(rectify.rotation_angle(rotation))


def test_homography_is_k_r_k_inverse_by_hand():
  k = data_format.intrinsics_matrix(2.0, 4.0, 1.0, 2.0)
  r = np.array([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])  # 90 degrees about z
  # K R = [[0, -2, 1], [4, 0, 2], [0, 0, 1]]; K^-1 = [[.5, 0, -.5], [0, .25, -.5], [0, 0, 1]].
  expected = np.array([[0.0, -0.5, 2.0], [2.0, 0.0, 0.0], [0.0, 0.0, 1.0]])
  np.testing.assert_allclose(rectify.rotation_homography(k, r), expected, atol=1e-12)


def test_homography_convention_pin():
  # R_mi turns camera i's optical axis (0, 0, 1) into (sin a, 0, cos a) in m's orientation:
  # the principal point of frame i lands at x = cx + fx tan a.
  a = 0.05
  r = np.array([[math.cos(a), 0, math.sin(a)], [0, 1, 0], [-math.sin(a), 0, math.cos(a)]])
  p = rectify.rotation_homography(K, r) @ np.array([160.0, 120.0, 1.0])
  np.testing.assert_allclose(p[:2] / p[2], [160 + 250 * math.tan(a), 120.0], atol=1e-9)


def test_residual_parallax_is_f_t_over_z_by_hand():
  # Points whose depth after the rotation is Z = 2 in camera m, and a sideways translation
  # t = (0.1, 0, 0): X_m = R X_i + t, so p_m - H p_i = K t / Z = (fx * 0.1 / 2, 0) = (12.5, 0)
  # (fx = 250) whatever the rotation; with no translation the residual is zero.
  r = cv2.Rodrigues(np.array([0.02, -0.05, 0.01]))[0]
  rx = np.array([[-0.3, 0.2, 2.0], [0.1, -0.1, 2.0], [0.4, 0.3, 2.0]])  # R X_i, depth 2
  x_i = rx @ r  # rows: X_i = R^T (R X_i)
  k = np.asarray(K, dtype=np.float64)

  def project(x):
    p = x @ k.T
    return p[:, :2] / p[:, 2:]

  t = np.array([0.1, 0.0, 0.0])
  np.testing.assert_allclose(rectify.residual_parallax(project(x_i), project(rx + t), k, r),
                             [250 * 0.1 / 2] * 3, atol=1e-9)
  np.testing.assert_allclose(rectify.residual_parallax(project(x_i), project(rx), k, r),
                             [0.0] * 3, atol=1e-9)
  # The raw displacement includes the rotation's share, which the residual removes.
  raw = np.linalg.norm(project(rx + t) - project(x_i), axis=1)
  assert np.abs(raw - 12.5).min() > 5
  with pytest.raises(ValueError, match='3 points in frame i, 2 in m'):
    rectify.residual_parallax(project(x_i), project(rx)[:2], k, r)


def test_rotation_from_poses_is_r_wm_transpose_r_wi():
  r_wm = cv2.Rodrigues(np.array([0.3, -0.2, 0.1]))[0]
  r_wi = cv2.Rodrigues(np.array([0.25, -0.1, 0.2]))[0]
  pose_m = (1.0, 2.0, 3.0) + tuple(matrix_to_quaternion(r_wm))
  pose_i = (1.1, 2.0, 3.0) + tuple(matrix_to_quaternion(r_wi))
  np.testing.assert_allclose(rectify.rotation_from_poses(pose_m, pose_i), r_wm.T @ r_wi,
                             atol=1e-12)
  np.testing.assert_allclose(rectify.rotation_from_poses(pose_m, pose_m), np.eye(3), atol=1e-12)


def test_known_rotation_removes_it():
  target = texture()
  source = rotated_view(target, R_FIRST)
  assert interior_error(source, target) > 20  # the rotation is there
  assert interior_error(rectify.rectify_image(source, K, R_FIRST), target) < 2
  assert rectify.rectify_image(source, K, np.eye(3)) is source


def test_estimated_rotation_removes_it():
  target = texture()
  source = rotated_view(target, R_FIRST)
  estimate = rectify.estimate_rotation(rectify.detect_features(source),
                                       rectify.detect_features(target), K)
  assert estimate.method != 'fallback' and estimate.inliers >= rectify.MIN_INLIERS
  assert degrees(estimate.rotation.T @ R_FIRST) < 0.5
  assert interior_error(rectify.rectify_image(source, K, estimate.rotation), target) < 3


def test_textureless_pair_falls_back_to_identity():
  flat = np.full((48, 64, 3), 128, np.uint8)
  estimate = rectify.estimate_rotation(rectify.detect_features(flat),
                                       rectify.detect_features(flat), K)
  assert estimate.method == 'fallback'
  np.testing.assert_array_equal(estimate.rotation, np.eye(3))


def write_rotated_sequence(root, groundtruth_frames=range(11)):
  """11 frames of 320x240: frame 5 the texture, frames 0 and 10 seen rotated by R_FIRST^T, R_LAST^T.

  Poses: frame 5 at the identity, frame i with R_wi = R_mi (so R_mi = R_wm^T R_wi).
  """
  (root / 'rgb').mkdir(parents=True)
  (root / 'depth').mkdir()
  target = texture()
  rotations = {0: R_FIRST, 10: R_LAST}
  rgb, depth, gt = [], [], []
  for i in range(11):
    stamp = '%.6f' % (100 + i / 30)
    r = rotations.get(i, np.eye(3))
    Image.fromarray(rotated_view(target, r) if i in rotations else target).save(
        root / f'rgb/{stamp}.png')
    Image.fromarray(np.full((240, 320), 10000, np.uint16)).save(root / f'depth/{stamp}.png')
    rgb.append(f'{stamp} rgb/{stamp}.png')
    depth.append(f'{stamp} depth/{stamp}.png')
    if i in groundtruth_frames:
      q = matrix_to_quaternion(r)
      gt.append(f'{stamp} {0.01 * i} 0 0 ' + ' '.join(repr(float(v)) for v in q))
  (root / 'rgb.txt').write_text('\n'.join(rgb) + '\n')
  (root / 'depth.txt').write_text('\n'.join(depth) + '\n')
  (root / 'groundtruth.txt').write_text('\n'.join(gt) + '\n')
  return root, target


def _generate(seq, out, **overrides):
  return fakes.generate(seq, out, intrinsics='250,250,160,120', img_width=320, img_height=240,
                        **overrides)


def _strip(out, seq):
  stamp = fakes.stamps(seq)[5]
  with Image.open(out / seq.name / f'{stamp}.jpg') as im:
    frames = data_format.split_strip(np.asarray(im), 3)
  return frames, out / seq.name / f'{stamp}', stamp


def test_groundtruth_rectification_in_gen_data(tmp_path):
  seq, target = write_rotated_sequence(tmp_path / 'seq')
  summary, _ = _generate(seq, tmp_path / 'gt', rectify='groundtruth')
  frames, base, _ = _strip(tmp_path / 'gt', seq)
  jpeg = interior_error(frames[1], target)  # the middle frame: JPEG's loss alone
  for frame in frames:
    assert interior_error(frame, target) < jpeg + 1.5  # plus two bilinear warps
  rotations = data_format.read_rotations(str(base) + data_format.ROT_SUFFIX)
  assert rotations.shape == (3, 3, 3)
  np.testing.assert_allclose(rotations, [R_FIRST, np.eye(3), R_LAST], atol=1e-6)
  np.testing.assert_array_equal(rotations[1], np.eye(3))
  assert summary.rotations_groundtruth == 2 and summary.rotations_estimated == 0
  assert not (base.parent / (base.name + data_format.TRANS_SUFFIX)).exists()
  # Unrectified, the outer frames are rotated views; K is the same either way.
  _generate(seq, tmp_path / 'none')
  plain, plain_base, _ = _strip(tmp_path / 'none', seq)
  assert min(interior_error(plain[0], target), interior_error(plain[2], target)) > jpeg + 10
  assert not (tmp_path / 'none' / seq.name / (plain_base.name + data_format.ROT_SUFFIX)).exists()
  assert ((base.parent / (base.name + data_format.CAM_SUFFIX)).read_text() ==
          (plain_base.parent / (plain_base.name + data_format.CAM_SUFFIX)).read_text())


def test_estimated_rectification_in_gen_data(tmp_path):
  seq, target = write_rotated_sequence(tmp_path / 'seq')
  summary, _ = _generate(seq, tmp_path / 'est', rectify='estimated', num_threads=2)
  frames, base, _ = _strip(tmp_path / 'est', seq)
  jpeg = interior_error(frames[1], target)
  for frame in frames:
    assert interior_error(frame, target) < jpeg + 2
  rotations = data_format.read_rotations(str(base) + data_format.ROT_SUFFIX)
  assert degrees(rotations[0].T @ R_FIRST) < 0.5 and degrees(rotations[2].T @ R_LAST) < 0.5
  np.testing.assert_array_equal(rotations[1], np.eye(3))
  assert summary.rotations_estimated == 2 and summary.rotations_fallback == 0
  # Pure rotations (the pure-rotation model) determine no translation: zero rows.
  trans = str(base) + data_format.TRANS_SUFFIX
  np.testing.assert_array_equal(data_format.read_translations(trans, 3), np.zeros((3, 3)))
  np.testing.assert_array_equal(data_format.read_translation_lengths(trans, 3), np.zeros(3))
  assert f'{seq.name}/{base.name}{data_format.TRANS_SUFFIX}' in (
      tmp_path / 'est' / 'gen_data.files').read_text()


def test_estimated_falls_back_and_counts(tmp_path):
  # 64x48 smooth fakes: too few SIFT features for an estimate.
  seq = fakes.write_sequence(tmp_path / 'seq', 20)
  summary, _ = fakes.generate(seq, tmp_path / 'out', rectify='estimated')
  assert summary.num_train == 2 and summary.rotations_fallback == 4
  for line in fakes.read_lines(tmp_path / 'out' / 'train.txt'):
    folder, frame_id = line.split()
    rotations = data_format.read_rotations(
        str(tmp_path / 'out' / folder / (frame_id + data_format.ROT_SUFFIX)))
    np.testing.assert_array_equal(rotations, np.broadcast_to(np.eye(3), (3, 3, 3)))


def test_missing_poses_skip_snippets_with_a_warning(tmp_path):
  seq, _ = write_rotated_sequence(tmp_path / 'seq', groundtruth_frames=range(6))
  (seq / 'rgb.txt').write_text((seq / 'rgb.txt').read_text() + ''.join(
      f'{100 + i / 30:.6f} rgb/{100 + (i - 11) / 30:.6f}.png\n' for i in range(11, 16)))
  # Frames 11..15 reuse frames 0..4's images; training frames 0, 5, 10, 15: snippets (0, 5, 10)
  # and (5, 10, 15), both with a frame (10 or 15) without a pose -> nothing left.
  with pytest.raises(GenDataError, match='--rectify=groundtruth'):
    _generate(seq, tmp_path / 'a', rectify='groundtruth')
  (seq / 'groundtruth.txt').write_text((seq / 'groundtruth.txt').read_text() + ''.join(
      f'{100 + i / 30:.6f} 0 0 0 0 0 0 1\n' for i in range(6, 11)))
  summary, reporter = _generate(seq, tmp_path / 'b', rectify='groundtruth')
  assert summary.num_rectify_skipped == 1 and summary.num_train == 1
  assert any('without a ground-truth pose' in w for w in reporter.warnings)


def test_groundtruth_without_groundtruth_file_is_an_error(tmp_path):
  seq = fakes.write_sequence(tmp_path / 'seq', 20, groundtruth=False)
  with pytest.raises(GenDataError, match='--rectify=groundtruth needs ground-truth poses') as e:
    fakes.generate(seq, tmp_path / 'out', rectify='groundtruth')
  assert '\n' not in str(e.value) and '--rectify=estimated' in str(e.value)


def test_rectify_none_is_todays_output(tmp_path):
  seq = fakes.write_sequence(tmp_path / 'seq', 30)
  fakes.generate(seq, tmp_path / 'default')
  fakes.generate(seq, tmp_path / 'none', rectify='none', snippet_stride='1')
  names = sorted(p.name for p in (tmp_path / 'default' / 'seq').iterdir())
  assert names == sorted(p.name for p in (tmp_path / 'none' / 'seq').iterdir())
  assert not [n for n in names if n.endswith(data_format.ROT_SUFFIX)]
  for name in names + ['../train.txt', '../test.txt']:
    assert ((tmp_path / 'default' / 'seq' / name).read_bytes() ==
            (tmp_path / 'none' / 'seq' / name).read_bytes())
  # Today's strip, byte for byte: the PIL-resized frames side by side, PIL's JPEG defaults.
  stamp = fakes.stamps(seq)[5]
  reference = tmp_path / 'reference.jpg'
  Image.fromarray(data_format.make_strip([data_format.resize_image(fakes.frame_image(i), 32, 16)
                                          for i in (0, 5, 10)])).save(reference, format='JPEG')
  assert (tmp_path / 'none' / 'seq' / f'{stamp}.jpg').read_bytes() == reference.read_bytes()


def test_rotation_files_round_trip(tmp_path):
  rotations = np.stack([R_FIRST, np.eye(3), R_LAST])
  (tmp_path / 'f').mkdir()
  path = data_format.write_rotations(str(tmp_path), 'f', '1.5', rotations)
  assert path.endswith('1.5_rot.txt')
  assert len((tmp_path / 'f' / '1.5_rot.txt').read_text().splitlines()) == 3
  np.testing.assert_allclose(data_format.read_rotations(path), rotations, atol=1e-9)
  (tmp_path / 'f' / 'bad_rot.txt').write_text('1,2,3\n')
  with pytest.raises(data_format.FormatError, match='bad_rot.txt'):
    data_format.read_rotations(str(tmp_path / 'f' / 'bad_rot.txt'))
