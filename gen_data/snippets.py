"""Which frames are training frames, which snippets they form, and which frames are tested.

INTERFACES.md: frames are indexed in source order (after unreadable frames are dropped); the
training frames are those with index % sample_every == 0; a snippet is seq_length consecutive
training frames with the target in the middle; --test_split=interleaved tests every other frame,
--test_split=block the last test_fraction of the sequence, which no training snippet touches.
--snippet_stride=N (a deviation; N=1 is the above) makes a snippet seq_length training frames N
training frames apart; a list of strides gives the union of their snippets.
"""

import dataclasses
from typing import List, Optional, Sequence, Tuple

import numpy as np


def target_position(seq_length: int) -> int:
  """Index of the target inside a snippet: the middle, or the later of the two middle frames.

  vid2depth cuts a snippet around target t as end = t + floor((S-1)/2)*k, start = end - (S-1)*k
  (spec section 1), which puts t at position S - 1 - floor((S-1)/2) = S // 2.
  """
  return seq_length // 2


def min_frames(seq_length: int, sample_every: int, snippet_stride: int = 1) -> int:
  """Frames one snippet spans: (S - 1) * snippet_stride * sample_every + 1."""
  return (seq_length - 1) * snippet_stride * sample_every + 1


def snippet_name(target_stamp: str, snippet_stride: int) -> str:
  """A snippet's frame_id: the target's rgb timestamp, plus `_s<N>` for a stride N > 1.

  The suffix keeps the strips of several strides apart (their targets coincide); stride 1 keeps
  vid2depth's name, the target's timestamp, as test.txt names frames.
  """
  return target_stamp if snippet_stride == 1 else f'{target_stamp}_s{snippet_stride}'


@dataclasses.dataclass(frozen=True)
class SplitPlan:
  """The split of a sequence of num_frames frames.

  Attributes:
    train_frames: indices of the training frames (index % sample_every == 0, outside the block).
    snippets: per snippet, its seq_length frame indices in time order.
    test_frames: indices of the test frames, increasing.
    strides: per snippet, its snippet stride N (its frames are N training frames apart).
  """
  train_frames: Tuple[int, ...]
  snippets: Tuple[Tuple[int, ...], ...]
  test_frames: Tuple[int, ...]
  strides: Tuple[int, ...] = ()

  def targets(self, seq_length: int) -> List[int]:
    return [s[target_position(seq_length)] for s in self.snippets]


def plan_split(num_frames: int, seq_length: int, sample_every: int,
               test_split: str = 'interleaved', test_fraction: float = 0.2,
               snippet_strides: Sequence[int] = (1,)) -> SplitPlan:
  """Training frames, snippets and test frames of a sequence.

  Args:
    num_frames: frames in the sequence.
    seq_length: frames per snippet S >= 2.
    sample_every: k >= 1.
    test_split: 'interleaved' or 'block'.
    test_fraction: share of the sequence held out at its end by 'block'.
    snippet_strides: distinct strides N >= 1; the snippets of stride N are
      (t_j, t_{j+N}, ..., t_{j+(S-1)N}) over the training frames t, one per start j; the plan
      lists stride by stride in the order given, each by start. The training and test frames do
      not depend on them.

  Returns:
    The SplitPlan. 200 frames with S=3, k=5 give training frames 0, 5, ..., 195 (40), 38 snippets
    and, interleaved, 160 test frames; snippet_strides=(2,) gives 36 snippets (0, 10, 20),
    (5, 15, 25), ..., (175, 185, 195).
  """
  if test_split == 'interleaved':
    limit = num_frames
    test = tuple(i for i in range(num_frames) if i % sample_every != 0)
  elif test_split == 'block':
    n_test = min(num_frames, max(1, int(round(test_fraction * num_frames))))
    limit = num_frames - n_test
    test = tuple(range(limit, num_frames))
  else:
    raise ValueError(f'test_split={test_split!r} is not one of interleaved, block')
  if not snippet_strides or any(n < 1 for n in snippet_strides) or \
      len(set(snippet_strides)) != len(snippet_strides):
    raise ValueError(f'snippet_strides={tuple(snippet_strides)} must be distinct integers >= 1')
  train = tuple(range(0, limit, sample_every))
  snippets, strides = [], []
  for n in snippet_strides:
    span = (seq_length - 1) * n  # training frames from a snippet's first to its last
    for j in range(len(train) - span):
      snippets.append(train[j:j + span + 1:n])
      strides.append(n)
  return SplitPlan(train, tuple(snippets), test, tuple(strides))


def translation_between(pose_a: Optional[Sequence[float]],
                        pose_b: Optional[Sequence[float]]) -> Optional[float]:
  """Distance in metres between two (tx, ty, tz, ...) poses, or None if either is missing."""
  if pose_a is None or pose_b is None:
    return None
  return float(np.linalg.norm(np.asarray(pose_a[:3]) - np.asarray(pose_b[:3])))
