"""The protocol pinned on real RGB-D frames: the constant median-scaled depth's AbsRel.

Every depth PNG of each shared sequence (depth.txt), depth range (0.1, 10) m (the 'tum' and
'7scenes' presets), per-image median scaling. Measured with this protocol: fr3 0.131, 7-Scenes
0.227; asserted within +-0.01, so a change in the mask, the scaling or the averaging shows up.
"""

import pytest

from vid2depth_indoor.config import EvalConfig
from vid2depth_indoor.evaluation import depth, rgbd

TOLERANCE = 0.01


@pytest.mark.parametrize('fixture,dataset,expected,frames', [
    ('fr3_dir', 'tum', 0.13, 16), ('seven_scenes_dir', '7scenes', 0.23, 200)])
def test_constant_depth_abs_rel(request, fixture, dataset, expected, frames):
  dataset_dir = request.getfixturevalue(fixture)
  frame_list = rgbd.frames_from_depth_list(str(dataset_dir))
  summary, _ = depth.evaluate_constant_baseline(frame_list, EvalConfig.for_dataset(dataset))
  assert summary.frames_used == frames and summary.frames_skipped == 0
  assert summary.errors['abs_rel'] == pytest.approx(expected, abs=TOLERANCE)
  # The deltas differ from one another on real data (unlike the paper's tables).
  assert summary.errors['a1'] < summary.errors['a2'] < summary.errors['a3']
