r"""An example grid PNG of prediction sets: input | ground truth | each set's depth, a row a frame.

  python scripts/example_grid.py --test_list=<gen_data test.txt> --output=examples.png \
      --predictions="Ours=<folder>,Ours + ELWF + median=<folder>" [--num_examples=4] \
      [--dataset=synthetic] [--depth_scale=5000]

Rows are --num_examples test frames with ground-truth depth, spread evenly over the list; the
drawing is evaluation/figures.example_grid's (paper_experiments.py's examples_<split>.png):
inverse depth, each prediction median-scaled to the frame's ground truth first, one colour range
per row from the ground truth's valid pixels (the dataset's depth range), holes black. Prediction
folders hold `<rgb timestamp>.npy` (INTERFACES.md); the model resolution is read from them.
Without matplotlib (the `charts` extra) it says so and exits with status 3, drawing nothing.
"""

from __future__ import annotations

import argparse
import os
import sys

if __package__ in (None, ''):
  # `python scripts/example_grid.py`: make the repository root importable.
  sys.path[0] = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))

import numpy as np

from vid2depth_indoor import config as config_lib
from vid2depth_indoor.evaluation import figures
from vid2depth_indoor.evaluation import rgbd

NO_MATPLOTLIB_STATUS = 3


def parse_columns(text: str):
  """'Label=folder,Label 2=folder2' -> [(label, folder), ...]."""
  columns = []
  for item in filter(None, (part.strip() for part in text.split(','))):
    label, sep, folder = item.partition('=')
    if not sep or not label.strip() or not folder.strip():
      raise ValueError(f'--predictions: "{item}" is not LABEL=FOLDER')
    columns.append((label.strip(), folder.strip()))
  if not columns:
    raise ValueError('--predictions: give at least one LABEL=FOLDER')
  return columns


def main(argv=None) -> int:
  parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
  parser.add_argument('--test_list', required=True, help='gen_data test.txt')
  parser.add_argument('--output', required=True, help='PNG to write')
  parser.add_argument('--predictions', required=True,
                      help='comma-separated LABEL=FOLDER, one column each, in order')
  parser.add_argument('--num_examples', type=int, default=4, help='rows (test frames)')
  parser.add_argument('--dataset', default='synthetic', choices=sorted(config_lib.DEPTH_RANGES),
                      help='depth-range preset of the ground truth (config.DEPTH_RANGES)')
  parser.add_argument('--depth_scale', type=float,
                      default=config_lib.field_default(config_lib.EvalConfig, 'depth_scale'),
                      help='ground-truth PNG value per metre')
  args = parser.parse_args(argv)
  if not figures.have_matplotlib():
    print(f'{args.output} not drawn: {figures.NO_MATPLOTLIB}', file=sys.stderr)
    return NO_MATPLOTLIB_STATUS
  try:
    columns = parse_columns(args.predictions)
    _, frames = rgbd.load_test_frames(args.test_list)
  except (ValueError, rgbd.FormatError) as e:
    print(f'example_grid: {e}', file=sys.stderr)
    return 1
  examples = figures.pick_examples(frames, args.num_examples)
  if not examples:
    print(f'example_grid: no frame of {args.test_list} has ground-truth depth', file=sys.stderr)
    return 1
  missing = [os.path.join(folder, f'{frame.timestamp}.npy') for _, folder in columns
             for frame in examples
             if not os.path.exists(os.path.join(folder, f'{frame.timestamp}.npy'))]
  if missing:
    print(f'example_grid: {len(missing)} predictions missing, first {missing[0]}',
          file=sys.stderr)
    return 1
  height, width = np.load(os.path.join(columns[0][1], f'{examples[0].timestamp}.npy')).shape[:2]
  eval_config = config_lib.EvalConfig.for_dataset(args.dataset, depth_scale=args.depth_scale)
  try:
    size = figures.example_grid(args.output, examples, columns, height, width,
                                eval_config.depth_scale, eval_config.min_depth,
                                eval_config.max_depth)
  except (OSError, ValueError, rgbd.FormatError) as e:
    print(f'example_grid: {e}', file=sys.stderr)
    return 1
  print(f'{args.output}: {size[0]}x{size[1]}, {len(examples)} test frames '
        f'({", ".join(f.timestamp for f in examples)}) x {len(columns)} prediction sets')
  return 0


if __name__ == '__main__':
  sys.exit(main())
