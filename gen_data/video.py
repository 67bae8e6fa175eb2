"""Self-recorded indoor video (like the paper's X-tion recordings): a video file or image folder.

- A video file (anything OpenCV reads): frame i gets the timestamp i / fps (--video_fps, else
  the file's rate, else 30). Its test frames are extracted as PNG into
  `<data_dir>/video_frames/<timestamp>.png`; test.txt's `# dataset_dir=` is then data_dir.
- A folder of PNG/JPEG images, in natural sort order ('frame9' before 'frame10'): a file whose
  stem is a number uses it as its timestamp (OpenNI-style names), otherwise i / fps. test.txt's
  `# dataset_dir=` is the image folder itself.
- --depth_dir (optional) holds 16-bit depth PNGs: matched to the frames by identical stem, else
  by timestamp (numeric stems, TUM association with --max_difference), else, for a video file
  or equal counts, by sorted position. Depth paths in test.txt are relative to dataset_dir.

Intrinsics come from --intrinsics at source resolution (required: there is no preset).
No TensorFlow here (gen_data forks workers).
"""

import os
import re
from typing import Iterator, List, Optional, Tuple

import cv2
import numpy as np

from gen_data import tum
from gen_data.common import Frame, GenDataError, Sequence

IMAGE_EXTENSIONS = ('.png', '.jpg', '.jpeg')
VIDEO_FRAMES_DIR = 'video_frames'
DEFAULT_FPS = 30.0


def natural_key(name: str):
  return [int(t) if t.isdigit() else t.lower() for t in re.split(r'(\d+)', name)]


def _numeric(stem: str) -> Optional[float]:
  try:
    return float(stem)
  except ValueError:
    return None


def list_images(folder: str, extensions=IMAGE_EXTENSIONS) -> List[str]:
  names = [n for n in os.listdir(folder) if n.lower().endswith(extensions)
           and os.path.isfile(os.path.join(folder, n))]
  return sorted(names, key=natural_key)


def open_video(path: str) -> cv2.VideoCapture:
  cap = cv2.VideoCapture(path)
  if not cap.isOpened():
    raise GenDataError(f'{path}: OpenCV cannot open this video; convert it (e.g. to MP4/H.264) '
                       'or extract its frames into a folder and pass that folder')
  return cap


def count_video_frames(path: str) -> int:
  """Counts the frames by reading them (the container's frame count is often wrong)."""
  cap = open_video(path)
  n = 0
  while cap.grab():
    n += 1
  cap.release()
  return n


def iterate_video(path: str) -> Iterator[Tuple[int, np.ndarray]]:
  """Yields (index, uint8 RGB [H, W, 3]) for every frame of a video file."""
  cap = open_video(path)
  i = 0
  while True:
    ok, frame = cap.read()
    if not ok:
      break
    yield i, np.ascontiguousarray(frame[..., ::-1])  # BGR -> RGB without OpenCV's threads
    i += 1
  cap.release()


def _video_fps(path: str, fps_flag: float, reporter) -> float:
  if fps_flag > 0:
    return fps_flag
  cap = open_video(path)
  fps = cap.get(cv2.CAP_PROP_FPS)
  cap.release()
  if fps and 1.0 <= fps <= 1000.0:
    return float(fps)
  reporter.warning(f'{path}: no usable frame rate in the file; timestamps assume {DEFAULT_FPS} '
                   'fps (set --video_fps)')
  return DEFAULT_FPS


def _match_depth(stamps: List[str], times: List[float], stems: List[str],
                 depth_dir: str, max_difference: float, by_order_ok: bool,
                 reporter) -> List[Optional[str]]:
  """Absolute depth path per frame (None where unmatched); see the module docstring's rules."""
  if not os.path.isdir(depth_dir):
    raise GenDataError(f'--depth_dir={depth_dir}: not a folder of 16-bit depth PNGs')
  names = list_images(depth_dir, ('.png',))
  if not names:
    raise GenDataError(f'--depth_dir={depth_dir}: holds no .png depth images')
  depth_stems = [os.path.splitext(n)[0] for n in names]
  by_stem = dict(zip(depth_stems, names))
  out: List[Optional[str]] = [None] * len(stamps)
  if stems and any(s in by_stem for s in stems):
    for i, s in enumerate(stems):
      if s in by_stem:
        out[i] = os.path.join(depth_dir, by_stem[s])
    how = 'identical file names'
  elif stems and all(_numeric(s) is not None for s in depth_stems) and \
      all(_numeric(s) is not None for s in stems):
    pairs = tum.associate(times, [float(s) for s in depth_stems], max_difference)
    for i, j in pairs:
      out[i] = os.path.join(depth_dir, names[j])
    how = f'timestamps within {max_difference} s'
  elif by_order_ok or len(names) == len(stamps):
    for i in range(min(len(names), len(stamps))):
      out[i] = os.path.join(depth_dir, names[i])
    how = 'sorted position'
    if len(names) != len(stamps):
      reporter.warning(f'--depth_dir={depth_dir} has {len(names)} PNGs for {len(stamps)} '
                       'frames; matched by position, the extra ones are ignored')
  else:
    raise GenDataError(f'--depth_dir={depth_dir}: cannot match its {len(names)} PNGs to the '
                       f'{len(stamps)} frames (no identical names, no numeric timestamps, '
                       'different counts); name depth files like their colour frames')
  missing = [stamps[i] for i in range(len(stamps)) if out[i] is None]
  reporter.info(f'depth matched by {how}: {len(stamps) - len(missing)} of {len(stamps)} frames')
  reporter.warn_files(missing, 'frames have no depth PNG', 'their test lines get depth "-"')
  return out


def load_video_sequence(source: str, data_dir: str, depth_dir: str, fps_flag: float,
                        max_difference: float, reporter) -> Sequence:
  """A video file or an image folder as a Sequence (intrinsics filled in by the pipeline).

  Raises:
    GenDataError: the source does not exist, holds no images, or cannot be opened.
  """
  source = os.path.abspath(source)
  if os.path.isdir(source):
    names = list_images(source)
    if not names:
      raise GenDataError(f'--dataset_dir={source}: no .png/.jpg images in this folder')
    stems = [os.path.splitext(n)[0] for n in names]
    numeric = [_numeric(s) for s in stems]
    if all(v is not None for v in numeric) and len(set(numeric)) == len(numeric):
      stamps, times = stems, [float(v) for v in numeric]
    else:
      fps = fps_flag or DEFAULT_FPS
      times = [i / fps for i in range(len(names))]
      stamps = ['%.6f' % t for t in times]
    depth = (_match_depth(stamps, times, stems, depth_dir, max_difference, False, reporter)
             if depth_dir else [None] * len(names))
    frames = [Frame(stamp=stamps[i], time=times[i], rgb_file=os.path.join(source, n), rgb_rel=n,
                    depth_file=depth[i],
                    depth_rel=os.path.relpath(depth[i], source) if depth[i] else None)
              for i, n in enumerate(names)]
    return Sequence(name=os.path.basename(os.path.normpath(source)), list_dir=source,
                    frames=frames, intrinsics=np.zeros((3, 3)))
  if not os.path.isfile(source):
    raise GenDataError(f'--dataset_dir={source}: no such video file or image folder')
  fps = _video_fps(source, fps_flag, reporter)
  n = count_video_frames(source)
  if n == 0:
    raise GenDataError(f'{source}: OpenCV read no frames from this video')
  times = [i / fps for i in range(n)]
  stamps = ['%.6f' % t for t in times]
  depth = (_match_depth(stamps, times, [], depth_dir, max_difference, True, reporter)
           if depth_dir else [None] * n)
  list_dir = os.path.abspath(data_dir)
  frames = [Frame(stamp=stamps[i], time=times[i], rgb_file=None,
                  rgb_rel=f'{VIDEO_FRAMES_DIR}/{stamps[i]}.png', depth_file=depth[i],
                  depth_rel=os.path.relpath(depth[i], list_dir) if depth[i] else None,
                  video_index=i)
            for i in range(n)]
  name = os.path.splitext(os.path.basename(source))[0]
  return Sequence(name=name, list_dir=list_dir, frames=frames, intrinsics=np.zeros((3, 3)),
                  video_file=source)
