"""A tiny fake gen_data test set written into a temporary folder (shared by the tests here).

Frames (ground truth 8x12 uint16 PNGs, value / 5000 = metres; predictions at 4x6):
  t0, t1, t2: good frames with known predictions;
  t3: no prediction file;            t4: prediction at the wrong size (8x12);
  t5: a NaN in the prediction;       t6: ground truth all zeros (empty mask);
  t7: no depth in the test list;     t8: a zero (non-positive) predicted depth.
"""

import dataclasses
import os
from typing import Dict, List

import numpy as np
from PIL import Image

from vid2depth_indoor.data import format as data_format

GT_SHAPE = (8, 12)
PRED_SHAPE = (4, 6)
GOOD = ('t0', 't1', 't2')
EXPECTED_STATUS = {
    't0': 'ok', 't1': 'ok', 't2': 'ok', 't3': 'missing_prediction', 't4': 'size_mismatch',
    't5': 'non_finite_prediction', 't6': 'empty_mask', 't7': 'missing_ground_truth',
    't8': 'non_positive_prediction',
}


@dataclasses.dataclass
class FakeTestSet:
  data_dir: str
  dataset_dir: str
  test_list: str
  pred_dir: str
  gt: Dict[str, np.ndarray]     # metres, as read back from the PNGs
  pred: Dict[str, np.ndarray]   # what was saved


def _ground_truth(seed: int) -> np.ndarray:
  rng = np.random.default_rng(seed)
  depth = rng.uniform(0.5, 4.0, GT_SHAPE)
  depth[0, :3] = 0.0      # no reading
  depth[1, 0] = 12.0      # beyond max_depth
  return depth


def write(root: str) -> FakeTestSet:
  dataset_dir = os.path.join(root, 'sequence')
  data_dir = os.path.join(root, 'data')
  pred_dir = os.path.join(root, 'pred')
  for d in (os.path.join(dataset_dir, 'depth'), os.path.join(dataset_dir, 'rgb'), data_dir,
            pred_dir):
    os.makedirs(d, exist_ok=True)
  rng = np.random.default_rng(0)
  frames: List[data_format.TestFrame] = []
  gt, pred = {}, {}
  for i, name in enumerate(EXPECTED_STATUS):
    depth = np.zeros(GT_SHAPE) if name == 't6' else _ground_truth(i)
    depth_rel = None if name == 't7' else f'depth/{name}.png'
    if depth_rel:
      png = np.round(depth * 5000).astype(np.uint16)
      Image.fromarray(png).save(os.path.join(dataset_dir, depth_rel))
      gt[name] = png.astype(np.float32) / 5000
    rgb_rel = f'rgb/{name}.png'
    Image.fromarray(rng.integers(0, 255, GT_SHAPE + (3,), dtype=np.uint8)).save(
        os.path.join(dataset_dir, rgb_rel))
    frames.append(data_format.TestFrame(timestamp=name, rgb_path=rgb_rel, depth_path=depth_rel,
                                        pose=(0.0, 0.0, 0.1 * i, 0.0, 0.0, 0.0, 1.0)))
    if name == 't3':
      continue
    shape = GT_SHAPE if name == 't4' else PRED_SHAPE
    p = rng.uniform(0.2, 2.0, shape).astype(np.float32)
    if name == 't5':
      p[1, 1] = np.nan
    if name == 't8':
      p[2, 3] = 0.0
    pred[name] = p
    np.save(os.path.join(pred_dir, f'{name}.npy'), p)
  test_list = os.path.join(data_dir, data_format.TEST_LIST_NAME)
  data_format.write_test_list(test_list, dataset_dir, frames)
  return FakeTestSet(data_dir, dataset_dir, test_list, pred_dir, gt, pred)
