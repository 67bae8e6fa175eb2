#!/usr/bin/env python
"""Benchmarks the data layer: synthetic rendering, gen_data, and the tf.data reader.

  .venv/bin/python scripts/bench_data.py [--frames=200] [--step_seconds=2.0] [--sequence=DIR]

1. Renders a synthetic 640x480 sequence (or uses --sequence, any TUM-layout folder).
2. gen_data on it with all cores, 320x192 strips, seq_length 3, one in five frames: source
   frames/s (every listed frame is checked, training frames are decoded) and decoded frames/s;
   interleaved in the same run with a naive reference that decodes every frame of every snippet
   with PIL, as the original loader did (on the first --naive_snippets snippets), as a ratio.
3. The reader at 320x192, batch 4, seq 3, with augmentation: batches/s after warm-up, and how
   many batches it supplies per training step of --step_seconds.
Timings on a shared machine are noisy: compare the ratios printed within one run.
"""

import argparse
import os
import shutil
import sys
import tempfile
import time

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, REPO)
os.environ.setdefault('TF_CPP_MIN_LOG_LEVEL', '2')

import numpy as np  # pylint: disable=wrong-import-position
from PIL import Image  # pylint: disable=wrong-import-position

from gen_data import pipeline, synthetic  # pylint: disable=wrong-import-position
from gen_data.common import Reporter  # pylint: disable=wrong-import-position
from vid2depth_indoor.config import GenDataConfig  # pylint: disable=wrong-import-position
from vid2depth_indoor.data import format as data_format  # pylint: disable=wrong-import-position


def _naive_snippets_per_second(sequence: str, count: int, out_dir: str) -> float:
  """The original's way: every snippet decodes its frames with PIL (no reuse), one process."""
  lines = [ln.split() for ln in open(os.path.join(sequence, 'rgb.txt'))
           if ln.strip() and not ln.startswith('#')]
  k = data_format.intrinsics_matrix(535.4 / 2, 539.2 * 0.4, 320.1 / 2, 247.6 * 0.4)
  os.makedirs(out_dir, exist_ok=True)
  start = time.perf_counter()
  done = 0
  for target in range(5, len(lines) - 5, 5):
    if done == count:
      break
    frames = []
    for i in (target - 5, target, target + 5):
      with Image.open(os.path.join(sequence, lines[i][1])) as im:
        frames.append(data_format.resize_image(np.asarray(im.convert('RGB')), 320, 192))
    data_format.write_snippet(out_dir, 'naive', lines[target][0], data_format.make_strip(frames),
                              k)
    done += 1
  return done / (time.perf_counter() - start)


def main():
  parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
  parser.add_argument('--frames', type=int, default=200, help='synthetic frames to render')
  parser.add_argument('--sequence', default='', help='use this TUM-layout folder instead')
  parser.add_argument('--step_seconds', type=float, default=2.0,
                      help='seconds one training step takes (batches it consumes per second)')
  parser.add_argument('--threads', type=int, default=0, help='gen_data processes (0: all)')
  parser.add_argument('--batches', type=int, default=40, help='reader batches to time')
  parser.add_argument('--naive_snippets', type=int, default=15,
                      help='snippets the naive reference writes')
  parser.add_argument('--keep', action='store_true', help='keep the work folder')
  args = parser.parse_args()
  from vid2depth_indoor import cpu_path  # pylint: disable=import-outside-toplevel
  from vid2depth_indoor import startup  # pylint: disable=import-outside-toplevel
  cpu_path.choose('bench_data', 320 * 192)  # Before the reader's TensorFlow loads.
  startup.import_tensorflow()  # Without Keras' optional scipy and matplotlib.
  work = tempfile.mkdtemp(prefix='bench_data_')
  try:
    sequence = args.sequence
    if not sequence:
      sequence = os.path.join(work, 'synthetic')
      info = synthetic.generate_sequence(sequence, num_frames=args.frames, seed=7, log=None)
      print(f'synthetic: {args.frames} frames 640x480 in {info.seconds:.1f} s = '
            f'{info.frames_per_second:.2f} frames/s ({os.cpu_count()} cores)')
    threads = args.threads or os.cpu_count() or 1
    config = GenDataConfig(dataset_dir=sequence, data_dir=os.path.join(work, 'data'),
                           num_threads=threads)
    # Interleave ours and the naive reference twice, so load changes hit both.
    ours, naive = [], []
    for rep in range(2):
      out = os.path.join(work, f'data{rep}')
      summary = pipeline.generate(GenDataConfig(**{**config.__dict__, 'data_dir': out}),
                                  Reporter(quiet=True))
      ours.append(summary)
      naive.append(_naive_snippets_per_second(sequence, args.naive_snippets,
                                              os.path.join(work, f'naive{rep}')))
    best = max(ours, key=lambda s: s.frames_per_second)
    snippets_per_s = [s.num_train / s.seconds for s in ours]
    print(f'gen_data: {best.num_listed} frames -> {best.num_train} snippets 320x192, '
          f'{threads} processes: {best.frames_per_second:.1f} source frames/s, '
          f'{best.decoded_per_second:.1f} decoded frames/s, '
          f'{max(snippets_per_s):.1f} snippets/s (runs: '
          + ', '.join(f'{s.frames_per_second:.1f}' for s in ours) + ' source frames/s)')
    print(f'gen_data vs naive PIL per-snippet decoding (1 process): snippets/s '
          + ', '.join(f'{a:.1f} vs {b:.1f} = {a / b:.2f}x' for a, b in zip(snippets_per_s, naive)))

    import tensorflow as tf  # pylint: disable=import-outside-toplevel
    from vid2depth_indoor.config import DataConfig  # pylint: disable=import-outside-toplevel
    from vid2depth_indoor.data import reader  # pylint: disable=import-outside-toplevel
    del tf
    data = DataConfig(data_dir=os.path.join(work, 'data0'), img_height=192, img_width=320,
                      seq_length=3, batch_size=4, augment=True)
    it = iter(reader.make_dataset(data))
    start = time.perf_counter()
    next(it)
    first = time.perf_counter() - start
    for _ in range(5):
      next(it)
    start = time.perf_counter()
    for _ in range(args.batches):
      next(it)
    rate = args.batches / (time.perf_counter() - start)
    per_step = rate * args.step_seconds
    print(f'reader: 320x192, batch 4, seq 3, augmented: first batch {first:.2f} s, then '
          f'{rate:.1f} batches/s = {per_step:.1f} batches per {args.step_seconds:g} s training '
          f'step ({"keeps up" if per_step >= 1 else "TOO SLOW"}: ratio {per_step:.1f})')
    del it  # stop the prefetching pipeline before its files are deleted
  finally:
    if args.keep:
      print(f'work folder kept: {work}')
    else:
      shutil.rmtree(work, ignore_errors=True)


if __name__ == '__main__':
  main()
