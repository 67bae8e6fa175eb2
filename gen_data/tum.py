"""TUM RGB-D sequences: file lists, rgb/depth association, ground-truth poses, camera presets.

A sequence folder holds rgb.txt, depth.txt, groundtruth.txt, rgb/ and depth/ (spec section 8);
synthetic.py writes the same layout. The association follows the TUM tools' associate.py:
candidate pairs closer than max_difference seconds, accepted greedily by time difference, each
timestamp used at most once. No TensorFlow here (gen_data forks workers).
"""

import dataclasses
import math
import os
from typing import Dict, List, Optional, Sequence, Tuple

import numpy as np

from vid2depth_indoor.data import format as data_format

RGB_LIST = 'rgb.txt'
DEPTH_LIST = 'depth.txt'
GROUNDTRUTH = 'groundtruth.txt'


@dataclasses.dataclass(frozen=True)
class Camera:
  """A pinhole camera at its native resolution, with Brown-Conrady distortion (k1 k2 p1 p2 k3)."""
  fx: float
  fy: float
  cx: float
  cy: float
  width: int = 640
  height: int = 480
  distortion: Tuple[float, ...] = (0.0, 0.0, 0.0, 0.0, 0.0)

  def matrix(self) -> np.ndarray:
    return data_format.intrinsics_matrix(self.fx, self.fy, self.cx, self.cy)


# TUM's published colour-camera calibrations (spec section 8; 640x480). freiburg3 images are
# already undistorted, so its coefficients are zero.
TUM_CAMERAS: Dict[str, Camera] = {
    'freiburg1': Camera(517.306408, 516.469215, 318.643040, 255.313989,
                        distortion=(0.262383, -0.953104, -0.005358, 0.002628, 1.163314)),
    'freiburg2': Camera(520.908620, 521.007327, 325.141442, 249.701764,
                        distortion=(0.231222, -0.784899, -0.003257, -0.000105, 0.917205)),
    'freiburg3': Camera(535.4, 539.2, 320.1, 247.6),
}


class SequenceError(Exception):
  """A fatal problem with a source sequence (the message names the file and the fix)."""


@dataclasses.dataclass(frozen=True)
class Entry:
  """One data line of rgb.txt / depth.txt.

  Attributes:
    stamp: the timestamp exactly as written (frame ids and file names keep it verbatim).
    time: the timestamp in seconds.
    path: the file, relative to the sequence folder.
  """
  stamp: str
  time: float
  path: str


def read_file_list(path: str) -> List[Entry]:
  """Reads a TUM `timestamp filename` list in file order.

  As associate.py: commas and tabs count as spaces; '#' lines and lines with fewer than two
  fields are ignored. Unlike it, the order of the lines is kept (frames are indexed in it).

  Raises:
    SequenceError: the file is missing or a timestamp is not a number.
  """
  if not os.path.exists(path):
    raise SequenceError(f'{path}: not found; a TUM RGB-D sequence folder needs rgb.txt and '
                        'depth.txt (use --dataset_name=video for a video or an image folder)')
  entries = []
  with open(path) as f:
    for number, line in enumerate(f, start=1):
      line = line.replace(',', ' ').replace('\t', ' ').strip()
      if not line or line.startswith('#'):
        continue
      fields = line.split()
      if len(fields) < 2:
        continue
      try:
        time = float(fields[0])
      except ValueError:
        raise SequenceError(f'{path}:{number}: timestamp {fields[0]!r} is not a number; expected '
                            '"timestamp filename" lines') from None
      if not math.isfinite(time):  # 'nan' parses: it would name a test frame and match nothing.
        raise SequenceError(f'{path}:{number}: timestamp {fields[0]!r} is not finite; expected '
                            '"timestamp filename" lines')
      entries.append(Entry(fields[0], time, fields[1]))
  return entries


def associate(first: Sequence[float], second: Sequence[float], max_difference: float,
              offset: float = 0.0) -> List[Tuple[int, int]]:
  """TUM associate.py on two timestamp lists: index pairs, each index used at most once.

  Candidates are all pairs with |a - (b + offset)| < max_difference; they are accepted greedily
  from the smallest difference up (ties by first index, then second). Vectorised with a sorted
  search instead of the tool's all-pairs loop; the result is the same.

  Args:
    first: timestamps (seconds) of the first list.
    second: timestamps of the second list.
    max_difference: seconds.
    offset: added to the second list's timestamps.

  Returns:
    [(i, j)] sorted by i: first[i] is associated with second[j].
  """
  a = np.asarray(first, dtype=np.float64)
  b = np.asarray(second, dtype=np.float64) + offset
  if a.size == 0 or b.size == 0:
    return []
  order = np.argsort(b, kind='stable')
  b_sorted = b[order]
  lo = np.searchsorted(b_sorted, a - max_difference, side='left')
  hi = np.searchsorted(b_sorted, a + max_difference, side='right')
  cand_i, cand_j = [], []
  for i in np.nonzero(hi > lo)[0]:
    js = order[lo[i]:hi[i]]
    cand_i.append(np.full(js.shape, i))
    cand_j.append(js)
  if not cand_i:
    return []
  ci = np.concatenate(cand_i)
  cj = np.concatenate(cand_j)
  diff = np.abs(a[ci] - b[cj])
  keep = diff < max_difference
  ci, cj, diff = ci[keep], cj[keep], diff[keep]
  used_a = np.zeros(a.size, dtype=bool)
  used_b = np.zeros(b.size, dtype=bool)
  pairs = []
  for k in np.lexsort((cj, ci, diff)):
    i, j = ci[k], cj[k]
    if not used_a[i] and not used_b[j]:
      used_a[i] = used_b[j] = True
      pairs.append((int(i), int(j)))
  pairs.sort()
  return pairs


def read_groundtruth(path: str) -> np.ndarray:
  """Reads groundtruth.txt (`timestamp tx ty tz qx qy qz qw`) as float64 [N, 8], time-sorted.

  A missing file gives an empty array (poses are optional: test.txt then has '-').

  Raises:
    SequenceError: a data line without eight numbers.
  """
  if not os.path.exists(path):
    return np.zeros((0, 8))
  rows = []
  with open(path) as f:
    for number, line in enumerate(f, start=1):
      line = line.replace(',', ' ').replace('\t', ' ').strip()
      if not line or line.startswith('#'):
        continue
      try:
        values = [float(v) for v in line.split()]
      except ValueError:
        values = []
      if len(values) != 8:
        raise SequenceError(f'{path}:{number}: expected "timestamp tx ty tz qx qy qz qw", got '
                            f'{line[:80]!r}')
      if not all(math.isfinite(v) for v in values):  # Would reach test.txt and the ATE as NaN.
        raise SequenceError(f'{path}:{number}: non-finite value in {line[:80]!r}; every '
                            'timestamp, position and quaternion must be a finite number')
      if sum(v * v for v in values[4:]) < 1e-12:
        raise SequenceError(f'{path}:{number}: the quaternion qx qy qz qw is zero, not a '
                            f'rotation: {line[:80]!r}')
      rows.append(values)
  if not rows:
    return np.zeros((0, 8))
  gt = np.array(rows, dtype=np.float64)
  return gt[np.argsort(gt[:, 0], kind='stable')]


def nearest_poses(groundtruth: np.ndarray, times: Sequence[float],
                  max_difference: float) -> List[Optional[Tuple[float, ...]]]:
  """The nearest ground-truth pose of each time, if closer than max_difference seconds.

  Args:
    groundtruth: float64 [N, 8] sorted by time (read_groundtruth).
    times: query times in seconds.
    max_difference: seconds.

  Returns:
    per time, (tx, ty, tz, qx, qy, qz, qw) or None.
  """
  out: List[Optional[Tuple[float, ...]]] = []
  if groundtruth.shape[0] == 0:
    return [None] * len(times)
  stamps = groundtruth[:, 0]
  for t in times:
    k = int(np.searchsorted(stamps, t))
    best, best_diff = None, max_difference
    for c in (k - 1, k):
      if 0 <= c < stamps.size and abs(stamps[c] - t) < best_diff:
        best, best_diff = c, abs(stamps[c] - t)
    out.append(None if best is None else tuple(float(v) for v in groundtruth[best, 1:]))
  return out


def parse_intrinsics(text: str) -> Tuple[float, float, float, float]:
  """Parses '--intrinsics=fx,fy,cx,cy'.

  Raises:
    SequenceError: not four finite numbers with positive focal lengths
      (data_format.check_intrinsics; the principal point is checked against the source size by
      check_source_intrinsics).
  """
  fix = ('expected fx,fy,cx,cy in pixels at the source resolution, e.g. '
         '--intrinsics=585,585,320,240')
  try:
    values = tuple(float(v) for v in text.split(','))
  except ValueError:
    values = ()
  if len(values) != 4:
    raise SequenceError(f'--intrinsics={text!r}: {fix}')
  try:
    data_format.check_intrinsics(data_format.intrinsics_matrix(*values), f'--intrinsics={text!r}',
                                 fix=fix)
  except data_format.FormatError as e:
    raise SequenceError(str(e)) from None
  return values  # type: ignore[return-value]


def check_source_intrinsics(k: np.ndarray, camera: str, intrinsics: str, width: int, height: int,
                            dataset_dir: str) -> None:
  """Refuses a K (from --intrinsics or --camera) whose principal point is outside the frames.

  Raises:
    SequenceError: data_format.check_intrinsics' message, naming the flag and the sequence.
  """
  flag = f'--intrinsics={intrinsics!r}' if intrinsics else f'--camera={camera}'
  try:
    data_format.check_intrinsics(k, f'{flag} for {dataset_dir}', width, height,
                                 fix='pass fx,fy,cx,cy in pixels at the source resolution '
                                 f'{width}x{height} (cx near {width / 2:g}, cy near '
                                 f'{height / 2:g})')
  except data_format.FormatError as e:
    raise SequenceError(str(e)) from None


def camera_intrinsics(camera: str, intrinsics: str) -> Tuple[np.ndarray, Tuple[float, ...], bool]:
  """(K at source resolution, distortion coefficients, whether K is a 640x480 preset).

  --intrinsics overrides --camera; it then carries no distortion.
  """
  if intrinsics:
    fx, fy, cx, cy = parse_intrinsics(intrinsics)
    return data_format.intrinsics_matrix(fx, fy, cx, cy), (0.0,) * 5, False
  if camera not in TUM_CAMERAS:
    raise SequenceError(f'--camera={camera!r} is not one of {", ".join(TUM_CAMERAS)}')
  cam = TUM_CAMERAS[camera]
  return cam.matrix(), cam.distortion, True


def check_preset_size(camera: str, is_preset: bool, width: int, height: int,
                      dataset_dir: str) -> None:
  """Refuses a --camera preset (calibrated at its native size) for frames of another size.

  Raises:
    SequenceError: is_preset and the frames are not the preset camera's size.
  """
  if not is_preset:
    return
  cam = TUM_CAMERAS[camera]
  if (width, height) != (cam.width, cam.height):
    raise SequenceError(f'{dataset_dir}: frames are {width}x{height} but the --camera={camera} '
                        f'intrinsics are for {cam.width}x{cam.height}; pass '
                        '--intrinsics=fx,fy,cx,cy for this resolution')


def load_tum_sequence(dataset_dir: str, max_difference: float, reporter) -> 'Sequence':
  """Reads a TUM RGB-D folder into a Sequence (frames in rgb.txt order, depth and poses joined).

  Intrinsics are left as zeros; the pipeline fills them from --camera / --intrinsics.

  Raises:
    SequenceError: missing folder or rgb.txt, no frames, or malformed lists.
  """
  from gen_data.common import Frame, Sequence  # pylint: disable=import-outside-toplevel
  dataset_dir = os.path.abspath(dataset_dir)
  if not os.path.isdir(dataset_dir):
    raise SequenceError(f'--dataset_dir={dataset_dir}: not a folder; pass a TUM RGB-D sequence '
                        'folder (holding rgb.txt)')
  rgb = read_file_list(os.path.join(dataset_dir, RGB_LIST))
  if not rgb:
    raise SequenceError(f'{os.path.join(dataset_dir, RGB_LIST)}: no "timestamp filename" lines')
  seen, unique, duplicates = set(), [], []
  for e in rgb:
    if e.stamp in seen:
      duplicates.append(e.path)
    else:
      seen.add(e.stamp)
      unique.append(e)
  reporter.warn_files(duplicates, f'lines of {RGB_LIST} repeat an earlier timestamp and are '
                      'ignored', 'each frame needs its own timestamp')
  rgb = unique
  backwards = [e.path for previous, e in zip(rgb, rgb[1:]) if e.time < previous.time]
  reporter.warn_files(backwards, f'lines of {RGB_LIST} go back in time from the line before',
                      'frames are indexed, and snippets cut, in line order: sort the list by '
                      'timestamp if that is not intended')
  depth_list = os.path.join(dataset_dir, DEPTH_LIST)
  if os.path.exists(depth_list):
    depth = read_file_list(depth_list)
  else:
    depth = []
    reporter.warning(f'{depth_list}: not found; test.txt gets no depth, so the test frames '
                     'cannot be evaluated')
  pairs = associate([e.time for e in rgb], [e.time for e in depth], max_difference)
  depth_of = dict(pairs)
  if depth:
    reporter.warn_files([e.path for i, e in enumerate(rgb) if i not in depth_of],
                        f'rgb frames have no depth frame within {max_difference} s',
                        'their test lines get depth "-"; raise --max_difference if the clocks '
                        'drift')
    matched = set(depth_of.values())
    reporter.warn_files([e.path for j, e in enumerate(depth) if j not in matched],
                        f'depth frames have no rgb frame within {max_difference} s and are '
                        'ignored', 'check the timestamps in depth.txt and rgb.txt')
  groundtruth = read_groundtruth(os.path.join(dataset_dir, GROUNDTRUTH))
  poses = nearest_poses(groundtruth, [e.time for e in rgb], max_difference)
  frames = []
  for i, e in enumerate(rgb):
    d = depth[depth_of[i]] if i in depth_of else None
    frames.append(Frame(stamp=e.stamp, time=e.time, rgb_file=os.path.join(dataset_dir, e.path),
                        rgb_rel=e.path,
                        depth_file=os.path.join(dataset_dir, d.path) if d else None,
                        depth_rel=d.path if d else None, pose=poses[i]))
  name = os.path.basename(os.path.normpath(dataset_dir))
  return Sequence(name=name, list_dir=dataset_dir, frames=frames, intrinsics=np.zeros((3, 3)))
