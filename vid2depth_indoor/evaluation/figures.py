"""Figures of depth predictions: the example grid (input | ground truth | each method's depth).

Used by scripts/paper_experiments.py (examples_<split>.png) and scripts/example_grid.py (the
demo's examples.png). Drawing needs matplotlib (the `charts` extra); `have_matplotlib()` tells
whether it is there. Figures are drawn on a matplotlib Figure (no pyplot, no global backend).
"""

from __future__ import annotations

import math
import os
from typing import List, Sequence, Tuple

import numpy as np

MIN_CELL_WIDTH = 160
"""Example grid: each cell is the model resolution times the smallest integer k >= 1 that makes it
at least this many pixels wide."""
GRID_HEADER_PX = 30
EXAMPLES_COLORMAP = 'plasma'
NO_MATPLOTLIB = 'matplotlib is not installed (pip install -e .[charts])'


def have_matplotlib() -> bool:
  try:
    import matplotlib  # pylint: disable=import-outside-toplevel,unused-import
  except ImportError:
    return False
  return True


def grid_layout(num_columns: int, num_rows: int, img_height: int, img_width: int
                ) -> Tuple[int, int, int, int]:
  """(cell_width, cell_height, png_width, png_height) of the example grid."""
  k = max(1, math.ceil(MIN_CELL_WIDTH / img_width))
  cell_w, cell_h = k * img_width, k * img_height
  return cell_w, cell_h, num_columns * cell_w, GRID_HEADER_PX + num_rows * cell_h


def colorize(values: np.ndarray, valid: np.ndarray, lo: float, hi: float) -> np.ndarray:
  import matplotlib  # pylint: disable=import-outside-toplevel
  cmap = matplotlib.colormaps[EXAMPLES_COLORMAP]
  levels = np.clip((values - lo) / max(hi - lo, 1e-9), 0.0, 1.0)
  rgb = cmap(levels)[..., :3]
  rgb[~valid] = 0.0
  return rgb


def sample_nearest(depth: np.ndarray, height: int, width: int) -> np.ndarray:
  """Nearest-neighbour resample at pixel centres (depth is never interpolated across holes)."""
  src_h, src_w = depth.shape
  rows = np.minimum(((np.arange(height) + 0.5) * src_h / height).astype(int), src_h - 1)
  cols = np.minimum(((np.arange(width) + 0.5) * src_w / width).astype(int), src_w - 1)
  return depth[rows[:, None], cols[None, :]]


def example_grid(path: str, frames: Sequence, columns: Sequence[Tuple[str, str]],
                 img_height: int, img_width: int, depth_scale: float, min_depth: float,
                 max_depth: float) -> Tuple[int, int]:
  """Rows of test frames: input | ground truth | each method's depth, one colour scale per row.

  Every map is shown as inverse depth (near is bright, as vid2depth's previews), each prediction
  median-scaled to the frame's ground truth first (the evaluation's scaling), on the row's
  ground-truth range; pixels without ground truth are black in the ground-truth cell.

  Args:
    path: PNG to write.
    frames: EvalFrame objects with depth.
    columns: (label, prediction folder) per method.
    img_height: model resolution H.
    img_width: model resolution W.
    depth_scale: ground-truth PNG value per metre.
    min_depth: metres; the valid ground-truth range.
    max_depth: metres.

  Returns:
    (width, height) of the PNG, as grid_layout says.
  """
  from matplotlib.figure import Figure  # pylint: disable=import-outside-toplevel
  from vid2depth_indoor.data import format as format_lib  # pylint: disable=import-outside-toplevel
  labels = ['input', 'ground truth'] + [label for label, _ in columns]
  cell_w, cell_h, width_px, height_px = grid_layout(len(labels), len(frames), img_height,
                                                    img_width)
  fig = Figure(figsize=(width_px / 100.0, height_px / 100.0), dpi=100)
  for c, label in enumerate(labels):
    fig.text((c + 0.5) * cell_w / width_px, 1.0 - 0.5 * GRID_HEADER_PX / height_px,
             wrap_label(label, max(8, cell_w // 6)), ha='center', va='center', fontsize=7)

  def place(image, row, col):
    ax = fig.add_axes([col * cell_w / width_px,
                       1.0 - (GRID_HEADER_PX + (row + 1) * cell_h) / height_px,
                       cell_w / width_px, cell_h / height_px])
    ax.imshow(image, interpolation='nearest', aspect='auto')
    ax.set_axis_off()

  for r, frame in enumerate(frames):
    place(format_lib.resize_image(frame.load_rgb(), cell_w, cell_h), r, 0)
    gt = sample_nearest(frame.load_depth(depth_scale), cell_h, cell_w)
    valid = (gt > min_depth) & (gt < max_depth)
    inverse_gt = np.where(valid, 1.0 / np.maximum(gt, 1e-6), 0.0)
    if valid.any():
      lo, hi = np.percentile(inverse_gt[valid], [2, 98])
    else:
      lo, hi = 0.0, 1.0
    place(colorize(inverse_gt, valid, lo, hi), r, 1)
    for c, (_, folder) in enumerate(columns):
      prediction = np.load(os.path.join(folder, f'{frame.timestamp}.npy'))
      depth = sample_nearest(prediction, cell_h, cell_w)
      scale = np.median(gt[valid]) / np.median(depth[valid]) if valid.any() else 1.0
      inverse = 1.0 / np.maximum(depth * scale, 1e-6)
      place(colorize(inverse, np.ones_like(valid), lo, hi), r, c + 2)
  fig.savefig(path, dpi=100)
  return width_px, height_px


def wrap_label(text: str, width: int) -> str:
  words, lines, line = text.split(), [], ''
  for word in words:
    if line and len(line) + 1 + len(word) > width:
      lines.append(line)
      line = word
    else:
      line = f'{line} {word}'.strip()
  lines.append(line)
  return '\n'.join(lines[:3])


def pick_examples(frames: Sequence, count: int) -> List:
  """`count` frames with ground-truth depth, evenly spread over the test list."""
  with_depth = [f for f in frames if f.depth_path and os.path.exists(f.depth_path)]
  if not with_depth or count <= 0:
    return []
  if len(with_depth) <= count:
    return list(with_depth)
  idx = np.linspace(0, len(with_depth) - 1, count).round().astype(int)
  return [with_depth[i] for i in idx]
