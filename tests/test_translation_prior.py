"""The translation-direction prior: gen_data's essential-matrix directions (`_trans.txt`), their
mapping onto the egomotion vectors, the reader, and the loss term, against independent
references (projected 3D points, the evaluation's ground-truth motion, numpy by hand)."""

import cv2
import numpy as np
import pytest
import tensorflow as tf

from gen_data import rectify
from vid2depth_indoor import config as config_lib
from vid2depth_indoor import model as model_lib
from vid2depth_indoor.data import format as data_format
from vid2depth_indoor.data import reader
from vid2depth_indoor.evaluation import egomotion
from vid2depth_indoor.geometry.intrinsics import intrinsics_pyramid, invert_intrinsics
from vid2depth_indoor.losses import total as total_loss
from vid2depth_indoor.losses import translation_prior

K = data_format.intrinsics_matrix(250.0, 250.0, 160.0, 120.0)


def _features_of_points(points_cam: np.ndarray, descriptors: np.ndarray) -> rectify.Features:
  pixels = (K @ points_cam.T).T
  return rectify.Features((pixels[:, :2] / pixels[:, 2:]).astype(np.float32), descriptors)


def _scene(seed=0, n=400):
  rng = np.random.default_rng(seed)
  x = np.c_[rng.uniform(-1.5, 1.5, n), rng.uniform(-1.0, 1.0, n), rng.uniform(2.0, 5.0, n)]
  return x, rng.standard_normal((n, 128)).astype(np.float32)


def test_the_essential_matrix_gives_the_direction_of_t_mi():
  points_i, descriptors = _scene()
  r_mi = cv2.Rodrigues(np.array([0.01, -0.02, 0.005]))[0]
  t_mi = np.array([0.06, -0.01, 0.02])
  points_m = points_i @ r_mi.T + t_mi  # X_m = R_mi X_i + t_mi
  estimate = rectify.estimate_rotation(_features_of_points(points_i, descriptors),
                                       _features_of_points(points_m, descriptors), K)
  assert estimate.method == 'essential'
  np.testing.assert_allclose(estimate.rotation, r_mi, atol=2e-3)
  assert estimate.translation.shape == (3,)
  assert abs(np.linalg.norm(estimate.translation) - 1.0) < 1e-9
  assert estimate.translation @ t_mi / np.linalg.norm(t_mi) > 0.999
  # The length, in units of frame m's mean inverse depth over the points: |t| mean(1 / Z_m).
  want = np.linalg.norm(t_mi) * np.mean(1.0 / points_m[:, 2])
  assert estimate.length == pytest.approx(want, rel=1e-2)


def test_the_normalised_length_by_hand():
  # R = I, t = (1, 0, 0): Z_m = Z_i; points at 2 and 4 give mean(1/2, 1/4); one behind m is 0.
  points = np.array([[0.0, 0.0, 2.0], [1.0, -1.0, 4.0], [0.0, 0.0, -3.0]])
  value = rectify.normalised_length(np.eye(3), np.array([1.0, 0.0, 0.0]), points)
  assert value == pytest.approx((0.5 + 0.25 + 0.0) / 3)
  # A rotation about y by 90 degrees turns x_i into -z_m: Z_m = -X_i + t_z.
  r = cv2.Rodrigues(np.array([0.0, np.pi / 2, 0.0]))[0]
  value = rectify.normalised_length(r, np.array([0.0, 0.0, 1.0]), np.array([[-3.0, 0.0, 5.0]]))
  assert value == pytest.approx(1.0 / 4.0)


def test_a_pure_rotation_gives_no_direction():
  points_i, descriptors = _scene(1)
  r_mi = cv2.Rodrigues(np.array([0.0, 0.03, 0.0]))[0]
  estimate = rectify.estimate_rotation(_features_of_points(points_i, descriptors),
                                       _features_of_points(points_i @ r_mi.T, descriptors), K)
  assert estimate.method == 'rotation' and estimate.translation is None


def _pose(center, rotvec):
  r = cv2.Rodrigues(np.asarray(rotvec, np.float64))[0]
  return np.r_[center, egomotion.matrix_to_quaternion(r)], r


@pytest.mark.parametrize('seq_length', [3, 5])
def test_directions_are_those_of_the_rectified_ground_truth_motion(seq_length):
  rng = np.random.default_rng(seq_length)
  poses = [_pose(rng.normal(0, 0.05, 3), rng.normal(0, 0.03, 3)) for _ in range(seq_length)]
  m = seq_length // 2
  r_wm, c_m = poses[m][1], poses[m][0][:3]
  directions, rectified = [], []
  for pose, r_wi in poses:
    r_mi = rectify.rotation_from_poses(poses[m][0], pose)
    t_mi = r_wm.T @ (pose[:3] - c_m)  # X_m = R_mi X_i + t_mi
    directions.append(t_mi / np.linalg.norm(t_mi) if np.linalg.norm(t_mi) > 0 else np.zeros(3))
    # Rectified frame i: i's centre, m's orientation (R_wi R_mi^T = R_wm).
    rectified.append(np.r_[pose[:3], egomotion.matrix_to_quaternion(r_wi @ r_mi.T)])
  truth = egomotion.snippet_egomotion_from_poses(np.array(rectified))[:, :3]
  prior = reader.translation_prior_directions(np.array(directions))
  assert prior.shape == (seq_length - 1, 3)
  for k in range(seq_length - 1):
    if k in (m - 1, m):  # the vectors that have the middle frame at one end
      np.testing.assert_allclose(prior[k], truth[k] / np.linalg.norm(truth[k]), atol=1e-6)
    else:
      np.testing.assert_array_equal(prior[k], 0.0)
  # The lengths map the same way: |t_mi| of frame i onto the vector that joins i and m.
  lengths = reader.translation_prior_lengths(
      np.array([np.linalg.norm(r_wm.T @ (pose[:3] - c_m)) for pose, _ in poses]))
  assert lengths.shape == (seq_length - 1,)
  for k in range(seq_length - 1):
    want = np.linalg.norm(truth[k]) if k in (m - 1, m) else 0.0
    assert lengths[k] == pytest.approx(want, abs=1e-6)


def test_translation_files_round_trip_and_refuse_bad_rows(tmp_path):
  rows = np.array([[0.6, 0.0, 0.8], [0, 0, 0], [0.0, -1.0, 0.0]])
  path = data_format.write_translations(str(tmp_path), '', 'a', rows)
  assert path.endswith('a' + data_format.TRANS_SUFFIX)
  np.testing.assert_allclose(data_format.read_translations(path, 3), rows, atol=1e-9)
  with pytest.raises(data_format.FormatError, match='expected 5 lines'):
    data_format.read_translations(path, 5)
  bad = tmp_path / 'b_trans.txt'
  bad.write_text('0.5,0,0\n0,0,0\n0,0,1\n')
  with pytest.raises(data_format.FormatError, match='neither a unit vector nor zero'):
    data_format.read_translations(str(bad), 3)
  with pytest.raises(data_format.FormatError, match='--rectify=estimated'):
    data_format.read_translations(str(tmp_path / 'missing_trans.txt'), 3)
  # Directions only (as written before lengths): no lengths to read, and the fix named.
  with pytest.raises(data_format.FormatError, match='no translation lengths.*--rectify=estimated'):
    data_format.read_translation_lengths(path, 3)
  # With lengths: one more column, both read back.
  lengths = np.array([0.03, 0.0, 0.125])
  path = data_format.write_translations(str(tmp_path), '', 'c', rows, lengths)
  assert len(open(path).readline().split(',')) == 4
  np.testing.assert_allclose(data_format.read_translations(path, 3), rows, atol=1e-9)
  np.testing.assert_allclose(data_format.read_translation_lengths(path, 3), lengths, atol=1e-9)
  negative = tmp_path / 'd_trans.txt'
  negative.write_text('1,0,0,-0.5\n0,0,0,0\n0,0,1,0.2\n')
  with pytest.raises(data_format.FormatError, match='negative translation length'):
    data_format.read_translation_lengths(str(negative), 3)
  with pytest.raises(data_format.FormatError, match='expected 3 lengths'):
    data_format.write_translations(str(tmp_path), '', 'e', rows, lengths[:2])


def test_the_loss_by_hand():
  ego = np.zeros((2, 2, 6), np.float32)
  ego[0, 0, :3] = [2, 0, 0]     # along d: 1 - 1 = 0
  ego[0, 1, :3] = [0, 3, 0]     # against d: 1 - (-1) = 2
  ego[1, 0, :3] = [1, 1, 0]     # 45 degrees: 1 - cos 45
  ego[1, 1, :3] = [5, 5, 5]     # no direction known: left out
  d = np.zeros((2, 2, 3), np.float32)
  d[0, 0] = [1, 0, 0]
  d[0, 1] = [0, -1, 0]
  d[1, 0] = [1, 0, 0]
  value = float(translation_prior.translation_prior_loss(tf.constant(ego), tf.constant(d)))
  assert value == pytest.approx((0 + 2 + (1 - np.sqrt(0.5))) / 3, abs=1e-6)
  assert float(translation_prior.translation_prior_loss(tf.constant(ego),
                                                        tf.zeros_like(d))) == 0.0
  # The gradient of 1 - cos points the translation towards d, and ignores its length.
  t = tf.Variable([[[1.0, 1.0, 0.0, 0, 0, 0]]])
  with tf.GradientTape() as tape:
    loss = translation_prior.translation_prior_loss(t, tf.constant([[[1.0, 0.0, 0.0]]]))
  grad = tape.gradient(loss, t).numpy()[0, 0]
  np.testing.assert_allclose(grad[:3], [-0.5 / np.sqrt(2) * 1, 0.5 / np.sqrt(2), 0], atol=1e-6)
  np.testing.assert_array_equal(grad[3:], 0.0)
  # A zero prediction: cosine 0 (loss 1) and a finite gradient.
  zero = tf.Variable(tf.zeros((1, 1, 6)))
  with tf.GradientTape() as tape:
    loss = translation_prior.translation_prior_loss(zero, tf.constant([[[1.0, 0.0, 0.0]]]))
  assert float(loss) == 1.0 and np.all(np.isfinite(tape.gradient(loss, zero).numpy()))


def _data_dir(tmp_path, directions, lengths=None):
  rng = np.random.default_rng(0)
  entries = []
  for n, rows in enumerate(directions):
    strip = rng.integers(0, 256, (16, 96, 3), dtype=np.uint8)
    data_format.write_snippet(str(tmp_path), 'seq', f'{n}.0', strip,
                              data_format.intrinsics_matrix(20, 20, 16, 8))
    data_format.write_translations(str(tmp_path), 'seq', f'{n}.0', np.array(rows),
                                   None if lengths is None else np.array(lengths[n]))
    entries.append(('seq', f'{n}.0'))
  data_format.write_split_list(str(tmp_path / 'train.txt'), entries)
  return config_lib.DataConfig(data_dir=str(tmp_path), img_height=16, img_width=32, batch_size=2)


@pytest.mark.parametrize('flip', [False, True])
def test_the_reader_yields_the_directions_mirrored_with_the_strip(tmp_path, flip):
  rows = [[[0.6, 0.8, 0], [0, 0, 0], [0, 0, 1]], [[0, 0, 0], [0, 0, 0], [-1, 0, 0]]]
  config = _data_dir(tmp_path, rows)
  config = config_lib.replace(config, flip_images=flip)
  batch = next(iter(reader.make_dataset(config, training=False, translation_priors=True)))
  want = np.stack([reader.translation_prior_directions(np.array(r)) for r in rows])
  want[0, 0] = [-0.6, -0.8, 0]  # -t_m0
  want[0, 1] = [0, 0, 1]        # t_m2
  want[1, 1] = [-1, 0, 0]
  if flip:
    want[..., 0] *= -1
  np.testing.assert_allclose(batch['translation_prior'].numpy(), want, atol=1e-6)
  plain = next(iter(reader.make_dataset(config, training=False)))
  assert 'translation_prior' not in plain


@pytest.mark.parametrize('flip', [False, True])
def test_the_reader_yields_the_lengths_unchanged_by_a_mirror(tmp_path, flip):
  rows = [[[0.6, 0.8, 0], [0, 0, 0], [0, 0, 1]], [[0, 0, 0], [0, 0, 0], [-1, 0, 0]]]
  config = config_lib.replace(_data_dir(tmp_path, rows, [[0.02, 0, 0.05], [0, 0, 0.01]]),
                              flip_images=flip)
  batch = next(iter(reader.make_dataset(config, training=False, translation_priors=True,
                                        translation_lengths=True)))
  # Vector 0 joins frames 0 and 1 (|t_m0|), vector 1 frames 1 and 2 (|t_m2|).
  np.testing.assert_allclose(batch['translation_length'].numpy(), [[0.02, 0.05], [0.0, 0.01]],
                             atol=1e-7)
  assert 'translation_length' not in next(iter(reader.make_dataset(
      config, training=False, translation_priors=True)))


def test_directions_without_lengths_name_the_file_and_the_fix(tmp_path):
  config = _data_dir(tmp_path, [[[0, 0, 1], [0, 0, 0], [0, 0, 1]]] * 2)
  with pytest.raises(reader.DataError, match=r'0\.0_trans\.txt: directions only.*'
                     r'--rectify=estimated.*--translation_length=estimated'):
    reader.make_dataset(config, training=False, translation_priors=True,
                        translation_lengths=True)


def test_a_missing_directions_file_names_it_and_the_fix(tmp_path):
  config = _data_dir(tmp_path, [[[0, 0, 1], [0, 0, 0], [0, 0, 1]]] * 2)
  (tmp_path / 'seq' / ('1.0' + data_format.TRANS_SUFFIX)).unlink()
  with pytest.raises(reader.DataError, match=r'1\.0_trans\.txt.*--rectify=estimated'):
    reader.make_dataset(config, training=False, translation_priors=True)


def _batch(directions, seed):
  """A reader-like batch of 2 random 16x32 snippets with the given directions [2, 2, 3]."""
  rng = np.random.default_rng(seed)
  k = data_format.intrinsics_matrix(20, 20, 16, 8)
  mats = intrinsics_pyramid(tf.constant(np.stack([k, k]).astype(np.float32)),
                            config_lib.NUM_SCALES)
  return {'image_stack': tf.constant(rng.uniform(size=(2, 16, 32, 9)).astype(np.float32)),
          'intrinsics': mats, 'intrinsics_inv': invert_intrinsics(mats),
          'translation_prior': tf.constant(directions)}


def test_the_objective_adds_the_weighted_term():
  directions = np.zeros((2, 2, 3), np.float32)
  directions[:, 0] = [0, 0, 1]
  directions[1, 1] = [1, 0, 0]
  batch = _batch(directions, 0)
  data = config_lib.DataConfig(img_height=16, img_width=32, batch_size=2)
  totals = {}
  for weight in (0.0, 0.5):
    tf.keras.utils.set_random_seed(1)
    model = model_lib.Vid2DepthModel(config_lib.ExperimentConfig(
        data=data, loss=config_lib.LossConfig(translation_prior_weight=weight)))
    losses, outputs = model.compute_losses(batch, training=False)
    totals[weight] = float(losses.total)
    t = outputs.egomotion.numpy()[..., :3]
    if weight:
      valid = np.linalg.norm(directions, axis=-1) > 0.5
      cos = (t * directions).sum(-1) / np.linalg.norm(t, axis=-1)
      want = (1 - cos)[valid].mean()
      assert float(losses.terms['translation_prior']) == pytest.approx(want, rel=1e-4)
    else:
      assert 'translation_prior' not in losses.terms
  assert totals[0.5] - totals[0.0] == pytest.approx(0.5 * want, rel=1e-3, abs=1e-6)


@pytest.mark.parametrize('weight', [-0.1, float('nan')])
def test_a_bad_weight_is_a_one_line_error(weight):
  with pytest.raises(config_lib.ConfigError, match='translation_prior_weight'):
    config_lib.LossConfig(translation_prior_weight=weight)


def test_estimated_directions_keep_the_length_and_the_rotation():
  ego = np.array([[[3.0, 0.0, 4.0, 0.1, 0.2, 0.3], [1.0, 2.0, 2.0, -0.1, 0.0, 0.5]]], np.float32)
  d = np.array([[[0.0, 1.0, 0.0], [0.0, 0.0, 0.0]]], np.float32)
  out = translation_prior.with_estimated_directions(tf.constant(ego), tf.constant(d)).numpy()
  np.testing.assert_allclose(out[0, 0], [0.0, 5.0, 0.0, 0.1, 0.2, 0.3], atol=1e-6)  # |t| = 5
  np.testing.assert_allclose(out[0, 1], ego[0, 1], atol=1e-7)  # no direction: unchanged
  # Only the length is the network's: its gradient has no component across the length.
  t = tf.Variable(ego)
  with tf.GradientTape() as tape:
    y = translation_prior.with_estimated_directions(t, tf.constant(d))[0, 0, 1]
  np.testing.assert_allclose(tape.gradient(y, t).numpy()[0, 0, :3], [0.6, 0.0, 0.8], atol=1e-6)


def test_the_losses_warp_with_the_estimated_direction():
  directions = np.zeros((2, 2, 3), np.float32)
  directions[0, 0] = [0, 0, 1]
  directions[1, 1] = [0.6, 0.8, 0]
  batch = _batch(directions, 1)
  mats = batch['intrinsics']
  loss = config_lib.LossConfig(translation_direction='estimated')
  tf.keras.utils.set_random_seed(2)
  model = model_lib.Vid2DepthModel(config_lib.ExperimentConfig(
      data=config_lib.DataConfig(img_height=16, img_width=32, batch_size=2), loss=loss))
  losses, outputs = model.compute_losses(batch, training=False)
  ego = outputs.egomotion.numpy().copy()
  for b, k_ in ((0, 0), (1, 1)):  # numpy: |t| along d
    ego[b, k_, :3] = np.linalg.norm(ego[b, k_, :3]) * directions[b, k_]
  want = total_loss.compute_losses(batch['image_stack'], outputs.disparities, tf.constant(ego),
                                   mats, invert_intrinsics(mats), loss)
  assert float(losses.total) == pytest.approx(float(want.total), rel=1e-5)
  plain = total_loss.compute_losses(batch['image_stack'], outputs.disparities, outputs.egomotion,
                                    mats, invert_intrinsics(mats), loss)
  assert abs(float(plain.total) - float(want.total)) > 1e-6  # the replacement mattered
  assert loss.uses_translation_directions()
  assert not config_lib.LossConfig().uses_translation_directions()
  with pytest.raises(config_lib.ConfigError, match='translation_direction'):
    config_lib.LossConfig(translation_direction='mocap')


def test_estimated_translations_by_hand():
  ego = np.array([[[3.0, 0.0, 4.0, 0.1, 0.2, 0.3], [1.0, 2.0, 2.0, -0.1, 0.0, 0.5],
                   [0.5, 0.5, 0.5, 0.0, 0.0, 0.1]]], np.float32)
  d = np.array([[[0.0, 1.0, 0.0], [0.6, 0.0, 0.8], [0.0, 0.0, 0.0]]], np.float32)
  lengths = np.array([[0.25, 0.0, 0.7]], np.float32)
  out = translation_prior.with_estimated_translations(tf.constant(ego), tf.constant(d),
                                                      tf.constant(lengths)).numpy()
  np.testing.assert_allclose(out[0, 0], [0.0, 0.25, 0.0, 0.1, 0.2, 0.3], atol=1e-7)  # l d
  np.testing.assert_allclose(out[0, 1], [1.8, 0.0, 2.4, -0.1, 0.0, 0.5], atol=1e-6)  # |t| d
  np.testing.assert_allclose(out[0, 2], ego[0, 2], atol=1e-7)  # no direction: the network's
  # Where both are known the translation gets no gradient; the rotation keeps its own.
  t = tf.Variable(ego)
  with tf.GradientTape() as tape:
    y = tf.reduce_sum(translation_prior.with_estimated_translations(
        t, tf.constant(d), tf.constant(lengths))[0, 0])
  grad = tape.gradient(y, t).numpy()[0, 0]
  np.testing.assert_array_equal(grad[:3], 0.0)
  np.testing.assert_array_equal(grad[3:], 1.0)


def test_the_losses_warp_with_the_estimated_translation():
  directions = np.zeros((2, 2, 3), np.float32)
  directions[0, 0] = [0, 0, 1]
  directions[1, 1] = [0.6, 0.8, 0]
  lengths = np.array([[0.05, 0.0], [0.0, 0.02]], np.float32)
  batch = dict(_batch(directions, 3), translation_length=tf.constant(lengths))
  mats = batch['intrinsics']
  loss = config_lib.LossConfig(translation_direction='estimated', translation_length='estimated')
  assert loss.uses_translation_lengths() and not config_lib.LossConfig().uses_translation_lengths()
  tf.keras.utils.set_random_seed(4)
  model = model_lib.Vid2DepthModel(config_lib.ExperimentConfig(
      data=config_lib.DataConfig(img_height=16, img_width=32, batch_size=2), loss=loss))
  losses, outputs = model.compute_losses(batch, training=False)
  ego = outputs.egomotion.numpy().copy()
  ego[0, 0, :3] = 0.05 * directions[0, 0]  # numpy: l d where both are known
  ego[1, 1, :3] = 0.02 * directions[1, 1]
  want = total_loss.compute_losses(batch['image_stack'], outputs.disparities, tf.constant(ego),
                                   mats, invert_intrinsics(mats), loss)
  assert float(losses.total) == pytest.approx(float(want.total), rel=1e-5)
  with pytest.raises(config_lib.ConfigError, match='needs translation_direction=estimated'):
    config_lib.LossConfig(translation_length='estimated')
  with pytest.raises(config_lib.ConfigError, match='translation_length'):
    config_lib.LossConfig(translation_direction='estimated', translation_length='mocap')

