"""TUM list parsing, rgb/depth association (TUM associate.py semantics) and pose look-up."""

import numpy as np
import pytest

from gen_data import tum


def _reference_associate(first, second, max_difference, offset=0.0):
  """TUM associate.py written out literally: all pairs, sorted by difference, greedy."""
  candidates = [(abs(a - (b + offset)), i, j) for i, a in enumerate(first)
                for j, b in enumerate(second) if abs(a - (b + offset)) < max_difference]
  candidates.sort()
  used_a, used_b, out = set(), set(), []
  for _, i, j in candidates:
    if i not in used_a and j not in used_b:
      used_a.add(i)
      used_b.add(j)
      out.append((i, j))
  return sorted(out)


def test_missing_depth_frame_leaves_its_rgb_unmatched():
  rgb = [0.000, 0.033, 0.066, 0.100]
  depth = [0.001, 0.036, 0.102]  # no depth near 0.066
  assert tum.associate(rgb, depth, 0.02) == [(0, 0), (1, 1), (3, 2)]


def test_greedy_one_to_one_prefers_the_closest_pair():
  # Depth 0.008 is within 0.02 of both rgb stamps; the closer one (0.010) takes it.
  assert tum.associate([0.000, 0.010], [0.008], 0.02) == [(1, 0)]
  # Strict inequality, as associate.py: exactly max_difference apart is no match.
  assert tum.associate([0.0], [0.25], 0.25) == []
  assert tum.associate([0.0], [0.1], 0.02, offset=-0.1) == [(0, 0)]


def test_associate_matches_the_literal_algorithm_on_random_stamps():
  rng = np.random.default_rng(4)
  for _ in range(20):
    first = np.sort(rng.uniform(0, 2, rng.integers(1, 40)))
    second = np.sort(rng.uniform(0, 2, rng.integers(1, 40)))
    assert tum.associate(first, second, 0.03) == _reference_associate(first, second, 0.03)


def test_file_list_keeps_order_and_stamp_text(tmp_path):
  path = tmp_path / 'rgb.txt'
  path.write_text('# color images\n# timestamp filename\n'
                  '1305031102.175304 rgb/1305031102.175304.png\n'
                  '1305031102.211214,rgb/1305031102.211214.png\n\n'
                  '1305031102.143342\trgb/1305031102.143342.png\nbadline\n')
  entries = tum.read_file_list(str(path))
  assert [e.stamp for e in entries] == ['1305031102.175304', '1305031102.211214',
                                        '1305031102.143342']
  assert entries[1].path == 'rgb/1305031102.211214.png'
  assert entries[0].time == pytest.approx(1305031102.175304)
  with pytest.raises(tum.SequenceError, match='rgb.txt'):
    tum.read_file_list(str(tmp_path / 'missing' / 'rgb.txt'))


def test_nearest_pose_within_window(tmp_path):
  path = tmp_path / 'groundtruth.txt'
  path.write_text('# ground truth\n2.00 1 2 3 0 0 0 1\n1.00 0 0 0 0 0 0 1\n1.01 0.5 0 0 0 0 0 1\n')
  gt = tum.read_groundtruth(str(path))
  assert gt[:, 0].tolist() == [1.0, 1.01, 2.0]  # sorted by time
  poses = tum.nearest_poses(gt, [1.004, 1.006, 1.5, 1.985, 0.9], 0.02)
  assert poses[0] == (0, 0, 0, 0, 0, 0, 1)
  assert poses[1] == (0.5, 0, 0, 0, 0, 0, 1)
  assert poses[2] is None and poses[4] is None
  assert poses[3] == (1, 2, 3, 0, 0, 0, 1)


def test_intrinsics_flag_and_presets():
  k, dist, preset = tum.camera_intrinsics('freiburg3', '')
  assert preset and not any(dist)
  np.testing.assert_allclose(k, [[535.4, 0, 320.1], [0, 539.2, 247.6], [0, 0, 1]])
  k, dist, preset = tum.camera_intrinsics('freiburg1', '')
  assert dist[0] == pytest.approx(0.262383)
  k, _, preset = tum.camera_intrinsics('freiburg3', '585,585,320,240')
  assert not preset and k[0, 0] == 585 and k[1, 2] == 240
  with pytest.raises(tum.SequenceError, match='fx,fy,cx,cy'):
    tum.camera_intrinsics('freiburg3', '585,585,320')
