"""Types shared by gen_data's loaders and pipeline: frames, sequences, errors and reporting.

No TensorFlow here (gen_data forks workers).
"""

import dataclasses
import sys
from typing import List, Optional, Sequence as SequenceType, TextIO, Tuple

import numpy as np


class GenDataError(Exception):
  """A fatal gen_data problem; the message names the file or value and the fix."""


@dataclasses.dataclass
class Frame:
  """One source frame, in source order.

  Attributes:
    stamp: the rgb timestamp as written (it becomes the snippet's frame_id and test.txt's key).
    time: the timestamp in seconds.
    rgb_file: absolute path to decode, or None for a frame inside a video file.
    rgb_rel: the frame's path relative to the sequence's list_dir (test.txt).
    depth_file: absolute path of the associated depth PNG, or None.
    depth_rel: depth_file relative to list_dir, or None.
    pose: (tx, ty, tz, qx, qy, qz, qw) camera to world, or None.
    video_index: position in the video file (video files only).
  """
  stamp: str
  time: float
  rgb_file: Optional[str]
  rgb_rel: str
  depth_file: Optional[str] = None
  depth_rel: Optional[str] = None
  pose: Optional[Tuple[float, ...]] = None
  video_index: int = -1


@dataclasses.dataclass
class Sequence:
  """A source sequence ready for splitting.

  Attributes:
    name: output folder name (the sequence folder's or the video file's name).
    list_dir: the folder test.txt's paths are relative to (its `# dataset_dir=` header).
    frames: the frames in source order.
    intrinsics: float64 [3, 3] at source resolution.
    distortion: (k1, k2, p1, p2, k3) used when undistorting, or None for no undistortion.
    video_file: the video file the frames come from, or None.
  """
  name: str
  list_dir: str
  frames: List[Frame]
  intrinsics: np.ndarray
  distortion: Optional[Tuple[float, ...]] = None
  video_file: Optional[str] = None


class Reporter:
  """Prints progress (stdout) and warnings (stderr) with a 'gen_data:' prefix; keeps warnings.

  Tests read `warnings`; a long list of files is shortened to its first few names and a count.
  """

  def __init__(self, prefix: str = 'gen_data', out: Optional[TextIO] = None,
               err: Optional[TextIO] = None, quiet: bool = False):
    self.prefix = prefix
    self.out = out
    self.err = err
    self.quiet = quiet
    self.warnings: List[str] = []

  def info(self, message: str) -> None:
    if not self.quiet:
      print(f'{self.prefix}: {message}', file=self.out or sys.stdout, flush=True)

  def warning(self, message: str) -> None:
    self.warnings.append(message)
    print(f'{self.prefix}: warning: {message}', file=self.err or sys.stderr, flush=True)

  def warn_files(self, names: SequenceType[str], what: str, fix: str, shown: int = 3) -> None:
    """One warning line for many files: '<n> <what>: a, b, c, ... (<fix>)'."""
    if not names:
      return
    listed = ', '.join(names[:shown]) + (', ...' if len(names) > shown else '')
    self.warning(f'{len(names)} {what}: {listed} ({fix})')
