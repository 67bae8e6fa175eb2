"""Benchmarks vid2depth_indoor's median/max filters against scipy.ndimage (identical output).

  .venv/bin/python scripts/bench_filters.py [--sizes=15,35,55] [--batches=1,8] [--reps=15]

Median sizes 15, 35 (the paper's) and 55 and max size 15 at 192x320 float32, batch 1 and 8.
Each round times ours and then scipy (interleaved, so that both see the same machine load; scipy
runs at most --scipy_reps rounds and --scipy_budget seconds per case). Prints the median wall
time of each, the ratio scipy / ours, and ours' process CPU time (all threads); asserts that the
outputs are identical. Timings on a shared machine are noisy: compare ratios within one run.
"""

import argparse
import os
import sys
import time

os.environ.setdefault('TF_CPP_MIN_LOG_LEVEL', '2')
sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

from vid2depth_indoor import cpu_path  # pylint: disable=wrong-import-position
from vid2depth_indoor import startup  # pylint: disable=wrong-import-position

if __name__ == '__main__':  # Before TensorFlow loads: the start-up line and oneDNN's choice.
  cpu_path.choose('bench_filters', 320 * 192)
  startup.import_tensorflow()  # Without Keras' optional scipy and matplotlib.

import numpy as np  # pylint: disable=wrong-import-position
import scipy.ndimage as ndi  # pylint: disable=wrong-import-position
import tensorflow as tf  # pylint: disable=wrong-import-position

from vid2depth_indoor.ops import filters  # pylint: disable=wrong-import-position


def _ints(text):
  return [int(v) for v in text.split(',') if v]


def bench_case(kind, size, batch, args, rng):
  x = rng.standard_normal((batch, args.height, args.width, 1)).astype(np.float32)
  x_tf = tf.constant(x)
  if kind == 'median':
    ours_fn = tf.function(lambda t: filters.median_filter(t, size))
    scipy_fn = lambda a: ndi.median_filter(a, size=(1, size, size, 1), mode='reflect')
  else:
    ours_fn = tf.function(lambda t: filters.max_filter(t, size))
    scipy_fn = lambda a: ndi.maximum_filter(a, size=(1, size, size, 1), mode='reflect')
  ours_out = ours_fn(x_tf).numpy()  # warm-up and trace
  ours_wall, ours_cpu, scipy_wall = [], [], []
  scipy_spent = 0.0
  scipy_out = None
  for _ in range(args.reps):
    start, cpu = time.perf_counter(), time.process_time()
    ours_fn(x_tf).numpy()
    ours_wall.append(time.perf_counter() - start)
    ours_cpu.append(time.process_time() - cpu)
    if len(scipy_wall) < args.scipy_reps and (not scipy_wall or scipy_spent < args.scipy_budget):
      start = time.perf_counter()
      scipy_out = scipy_fn(x)
      scipy_wall.append(time.perf_counter() - start)
      scipy_spent += scipy_wall[-1]
  if not np.array_equal(ours_out, scipy_out):
    raise AssertionError(f'{kind} {size} batch {batch}: output differs from scipy '
                         f'({int(np.sum(ours_out != scipy_out))} elements)')
  ours_ms, scipy_ms = np.median(ours_wall) * 1e3, np.median(scipy_wall) * 1e3
  return ours_ms, np.median(ours_cpu) * 1e3, scipy_ms, len(scipy_wall)


def main():
  parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
  parser.add_argument('--sizes', type=_ints, default=[15, 35, 55], help='median window sizes')
  parser.add_argument('--max_sizes', type=_ints, default=[15], help='max window sizes')
  parser.add_argument('--batches', type=_ints, default=[1, 8])
  parser.add_argument('--height', type=int, default=192)
  parser.add_argument('--width', type=int, default=320)
  parser.add_argument('--reps', type=int, default=15, help='timed rounds of ours per case')
  parser.add_argument('--scipy_reps', type=int, default=3, help='at most this many scipy runs')
  parser.add_argument('--scipy_budget', type=float, default=20.0,
                      help='seconds of scipy per case before it stops repeating')
  args = parser.parse_args()
  filters.load_filters_library()
  rng = np.random.default_rng(0)
  print(f'{args.height}x{args.width} float32, 1 channel; TensorFlow {tf.__version__}, '
        f'{os.cpu_count()} CPUs; median of {args.reps} rounds (scipy: up to {args.scipy_reps})')
  header = (f'{"filter":<8}{"size":>5}{"batch":>6}{"ours ms":>10}{"ours cpu ms":>13}'
            f'{"scipy ms":>11}{"scipy/ours":>12}{"ms/image":>10}  identical')
  print(header)
  print('-' * len(header))
  cases = [('median', s) for s in args.sizes] + [('max', s) for s in args.max_sizes]
  for kind, size in cases:
    for batch in args.batches:
      ours_ms, ours_cpu, scipy_ms, n = bench_case(kind, size, batch, args, rng)
      print(f'{kind:<8}{size:>5}{batch:>6}{ours_ms:>10.1f}{ours_cpu:>13.1f}{scipy_ms:>11.1f}'
            f'{scipy_ms / ours_ms:>11.1f}x{ours_ms / batch:>10.2f}  yes (scipy x{n})',
            flush=True)


if __name__ == '__main__':
  main()
