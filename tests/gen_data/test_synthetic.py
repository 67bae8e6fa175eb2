"""gen_data/synthetic.py: TUM conventions, determinism, geometry and trainability of its frames."""

import json

import numpy as np
import pytest
from PIL import Image
from scipy.spatial.transform import Rotation

from gen_data import synthetic, tum
from vid2depth_indoor import config as config_lib
from vid2depth_indoor.data import format as data_format

FR3 = np.array([[535.4, 0, 320.1], [0, 539.2, 247.6], [0, 0, 1]])


def _lists(seq):
  rgb = tum.read_file_list(str(seq / 'rgb.txt'))
  depth = tum.read_file_list(str(seq / 'depth.txt'))
  gt = tum.read_groundtruth(str(seq / 'groundtruth.txt'))
  return rgb, depth, gt


def test_tum_layout_and_conventions(synthetic_sequence):
  seq = synthetic_sequence
  rgb, depth, gt = _lists(seq)
  assert len(rgb) == len(depth) == 30
  for header in ('rgb.txt', 'depth.txt', 'groundtruth.txt'):
    lines = (seq / header).read_text().splitlines()
    assert all(ln.startswith('#') for ln in lines[:3]) and not lines[3].startswith('#')
  for e in rgb:
    assert e.path == f'rgb/{e.stamp}.png' and (seq / e.path).exists()
  with Image.open(seq / rgb[0].path) as im:
    assert im.mode == 'RGB' and im.size == (640, 480)
  for e in depth:
    assert e.path == f'depth/{e.stamp}.png'
  with Image.open(seq / depth[0].path) as im:
    assert im.mode == 'I;16' and im.size == (640, 480)
  times = np.array([e.time for e in rgb])
  # 30 Hz on average, each frame on the 100 Hz ground-truth grid (30 or 40 ms apart).
  assert set(np.round(np.diff(times), 4)) <= {0.03, 0.04}
  assert (times[-1] - times[0]) / 29 == pytest.approx(1 / 30, abs=4e-4)
  offsets = np.array([d.time - r.time for r, d in zip(rgb, depth)])
  assert np.all((offsets > 0.0004) & (offsets < 0.0061))  # depth a few ms after colour
  assert tum.associate(times, [d.time for d in depth], 0.02) == [(i, i) for i in range(30)]
  # Ground truth: 100 Hz, covering every frame, unit quaternions.
  assert np.median(np.diff(gt[:, 0])) == pytest.approx(0.01, abs=1e-6)
  assert gt[0, 0] < times[0] and gt[-1, 0] > times[-1]
  nearest = np.abs(gt[:, 0][None, :] - times[:, None]).min(axis=1)
  assert nearest.max() < 1e-4  # every colour frame has its own exact pose
  np.testing.assert_allclose(np.linalg.norm(gt[:, 4:8], axis=1), 1.0, atol=1e-5)
  meta = json.loads((seq / 'synthetic.json').read_text())
  np.testing.assert_allclose(meta['intrinsics'], FR3)


def test_depth_values(synthetic_sequence):
  _, depth, _ = _lists(synthetic_sequence)
  holes, spread = [], []
  for e in depth[::5]:
    d = data_format.read_depth_png(str(synthetic_sequence / e.path), 5000.0)
    valid = d[d > 0]
    assert valid.min() >= 0.45 and valid.max() <= 8.0  # the sensor's range
    assert not d[:, :12].any() and not d[:, -30:].any()  # registration margins
    holes.append((d == 0).mean())
    spread.append(np.percentile(valid, 90) / np.percentile(valid, 10))
  assert 0.08 < min(holes) and max(holes) < 0.3  # Kinect-like holes (TUM fr3: ~18 %)
  assert max(spread) > 1.4  # varied depths


def test_deterministic_by_seed(tmp_path):
  for name, seed in (('a', 3), ('b', 3), ('c', 4)):
    synthetic.generate_sequence(str(tmp_path / name), num_frames=3, seed=seed, width=64,
                                height=48, num_workers=1, log=None)
  for sub in ('rgb.txt', 'depth.txt', 'groundtruth.txt'):
    assert (tmp_path / 'a' / sub).read_text() == (tmp_path / 'b' / sub).read_text()
  files_a = sorted((tmp_path / 'a' / 'rgb').iterdir())
  files_b = sorted((tmp_path / 'b' / 'rgb').iterdir())
  assert [f.read_bytes() for f in files_a] == [f.read_bytes() for f in files_b]
  files_c = sorted((tmp_path / 'c' / 'rgb').iterdir())
  assert files_a[0].read_bytes() != files_c[0].read_bytes()
  # Scaled freiburg3 intrinsics at 64x48.
  meta = json.loads((tmp_path / 'a' / 'synthetic.json').read_text())
  np.testing.assert_allclose(meta['intrinsics'][0], [535.4 / 10, 0, 320.1 / 10])


def test_held_out_seed_is_one_documented_constant():
  assert synthetic.HELD_OUT_SEED == config_lib.SYNTHETIC_HELD_OUT_SEED
  from tests import conftest  # pylint: disable=import-outside-toplevel
  assert conftest.SYNTHETIC_FIXTURE_SEED != synthetic.HELD_OUT_SEED


def test_quaternions_match_scipy():
  rots = Rotation.random(50, random_state=0)
  q = synthetic.rotation_to_quaternion(rots.as_matrix())
  ref = rots.as_quat()  # (x, y, z, w)
  ref[ref[:, 3] < 0] *= -1
  np.testing.assert_allclose(q, ref, atol=1e-9)
  np.testing.assert_allclose(synthetic.quaternion_to_rotation(q), rots.as_matrix(), atol=1e-9)


def _pose(gt, time):
  pose = tum.nearest_poses(gt, [time], 0.02)[0]
  rot = synthetic.quaternion_to_rotation(np.array(pose[3:]))
  return rot, np.array(pose[:3])


def _reproject(depth_a, k, pose_a, pose_b):
  """Pixels of frame a moved into frame b with a's depth: (u_b, v_b, z_b, valid), [H, W]."""
  h, w = depth_a.shape
  v, u = np.mgrid[0:h, 0:w].astype(float)
  rays = np.stack([(u - k[0, 2]) / k[0, 0], (v - k[1, 2]) / k[1, 1], np.ones_like(u)])
  cam_a = rays * depth_a[None]
  world = np.einsum('ij,jhw->ihw', pose_a[0], cam_a) + pose_a[1][:, None, None]
  cam_b = np.einsum('ji,jhw->ihw', pose_b[0], world - pose_b[1][:, None, None])
  z = cam_b[2]
  ub = k[0, 0] * cam_b[0] / z + k[0, 2]
  vb = k[1, 1] * cam_b[1] / z + k[1, 2]
  valid = (depth_a > 0) & (z > 0.1) & (ub >= 0) & (ub <= w - 1) & (vb >= 0) & (vb <= h - 1)
  return ub, vb, z, valid


def test_depth_and_poses_are_consistent_camera_to_world(synthetic_sequence):
  # Frame 0's depth moved by the ground-truth poses lands on frame 5's depth: the poses are
  # camera to world and the depth is z-depth in metres. Poses are the nearest 100 Hz samples
  # (up to 5 ms off the frame), so allow ~1 %.
  rgb, depth, gt = _lists(synthetic_sequence)
  d = [data_format.read_depth_png(str(synthetic_sequence / depth[i].path), 5000.0) for i in (0, 5)]
  pa, pb = _pose(gt, rgb[0].time), _pose(gt, rgb[5].time)
  assert np.linalg.norm(pa[1] - pb[1]) > 0.04  # several cm of motion in five frames
  ub, vb, z, valid = _reproject(d[0], FR3, pa, pb)
  target = d[1][np.rint(vb[valid]).astype(int), np.rint(ub[valid]).astype(int)]
  ok = target > 0
  rel = np.abs(z[valid][ok] - target[ok]) / target[ok]
  assert valid.mean() > 0.7
  assert np.median(rel) < 0.01 and np.mean(rel < 0.03) > 0.9
  # The inverse reading (world to camera) does not fit.
  inverse = lambda p: (p[0].T, -p[0].T @ p[1])  # pylint: disable=unnecessary-lambda-assignment
  ub, vb, z, valid = _reproject(d[0], FR3, inverse(pa), inverse(pb))
  if valid.any():
    target = d[1][np.rint(vb[valid]).astype(int), np.rint(ub[valid]).astype(int)]
    ok = target > 0
    assert np.median(np.abs(z[valid][ok] - target[ok]) / target[ok]) > 0.03


def _grey(image):
  return image.astype(float) @ np.array([0.299, 0.587, 0.114])


@pytest.mark.parametrize('size,block', [((160, 96), 4), ((320, 192), 8)])
def test_texture_at_training_resolutions(synthetic_sequence, size, block):
  rgb, _, _ = _lists(synthetic_sequence)
  for index in (0, 15, 29):
    image = data_format.resize_image(data_format.read_image(str(synthetic_sequence /
                                                                 rgb[index].path)), *size)
    grey = _grey(image)
    h, w = grey.shape
    blocks = grey[:h // block * block, :w // block * block].reshape(h // block, block,
                                                                    w // block, block)
    std = blocks.std(axis=(1, 3))
    assert np.mean(std < 1.5) < 0.05, f'frame {index}: flat {block}x{block} blocks at {size}'


def _bilinear(image, u, v):
  u0, v0 = np.floor(u).astype(int), np.floor(v).astype(int)
  u1, v1 = np.minimum(u0 + 1, image.shape[1] - 1), np.minimum(v0 + 1, image.shape[0] - 1)
  a, b = (u - u0)[..., None], (v - v0)[..., None]
  return ((1 - a) * (1 - b) * image[v0, u0] + a * (1 - b) * image[v0, u1] +
          (1 - a) * b * image[v1, u0] + a * b * image[v1, u1])


def test_photometric_error_identifies_depth(synthetic_sequence):
  # What training relies on: at the team's training size (160x96) and the one-in-five frame
  # gap, warping frame i+5 into frame i with the true depth and pose reconstructs frame i
  # better than a constant (median) depth or the depth scaled by 0.7 or 1.3.
  rgb, depth, gt = _lists(synthetic_sequence)
  width, height = 160, 96
  k = data_format.scale_intrinsics(FR3, width / 640, height / 480)
  rows, cols = np.arange(height) * 480 // height, np.arange(width) * 640 // width
  totals = {'true': 0.0, 'constant': 0.0, 'x0.7': 0.0, 'x1.3': 0.0}
  for a in (0, 10, 20):
    b = a + 5
    image_a, image_b = [data_format.resize_image(data_format.read_image(
        str(synthetic_sequence / rgb[i].path)), width, height).astype(float) for i in (a, b)]
    depth_a = data_format.read_depth_png(str(synthetic_sequence / depth[a].path),
                                         5000.0)[rows[:, None], cols[None, :]]  # nearest
    pa, pb = _pose(gt, rgb[a].time), _pose(gt, rgb[b].time)
    median = np.median(depth_a[depth_a > 0])
    hypotheses = {'true': depth_a, 'constant': np.where(depth_a > 0, median, 0.0),
                  'x0.7': 0.7 * depth_a, 'x1.3': 1.3 * depth_a}
    results = {}
    for name, d in hypotheses.items():
      ub, vb, _, valid = _reproject(d, k, pa, pb)
      warped = _bilinear(image_b, np.clip(ub, 0, width - 1), np.clip(vb, 0, height - 1))
      results[name] = (valid, np.abs(warped - image_a).mean(axis=-1))
    common = np.logical_and.reduce([v for v, _ in results.values()])
    assert common.mean() > 0.5
    for name, (_, err) in results.items():
      totals[name] += err[common].mean()
  assert totals['true'] < 0.95 * totals['constant'], totals
  assert totals['true'] < 0.85 * totals['x1.3'], totals
  assert totals['true'] < 0.65 * totals['x0.7'], totals
