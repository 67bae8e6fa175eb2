"""Benchmark: the training step on one device against MirroredStrategy over N replicas, same work.

Every configuration does the same global batch (--batch_size snippets, split evenly over the
replicas, so the per-replica batch is batch_size / N) of the float32 paper-mode step on random
smooth images, all in one process and one run: the default strategy (train.py's plain
single-device step) and, for each N in --replicas, MirroredStrategy over N logical CPU devices
(train.py --distribution_strategy=mirrored --cpu_replicas=N) or, with --gpus, over the GPUs.
It prints seconds per step (median of --steps after one untimed trace), snippets/s and the
ratio to the single device.

  .venv/bin/python scripts/bench_distribute.py [--replicas=2] [--steps=3]
      [--height=192 --width=320 --batch_size=4] [--gpus]

On a CPU the replicas share the same cores (TensorFlow's thread pools are per process), so
expect no gain there: mirroring is for several GPUs or several machines.
"""

import argparse
import os
import sys
import time

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
os.environ.setdefault('TF_CPP_MIN_LOG_LEVEL', '2')

from vid2depth_indoor import cpu_path  # pylint: disable=g-import-not-at-top
from vid2depth_indoor import startup  # pylint: disable=g-import-not-at-top


def _parser() -> argparse.ArgumentParser:
  parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
  parser.add_argument('--replicas', default='2', help='comma-separated replica counts')
  parser.add_argument('--steps', type=int, default=3)
  parser.add_argument('--height', type=int, default=192)
  parser.add_argument('--width', type=int, default=320)
  parser.add_argument('--batch_size', type=int, default=4, help='global batch (all replicas)')
  parser.add_argument('--gpus', action='store_true', help='mirror over the GPUs, not CPU devices')
  return parser


if __name__ == '__main__':  # The start-up line, and oneDNN decided before TensorFlow loads.
  _early, _ = _parser().parse_known_args()
  cpu_path.choose('bench_distribute', _early.height * _early.width)
  startup.import_tensorflow()  # Without Keras' optional scipy and matplotlib.

import numpy as np  # pylint: disable=g-import-not-at-top,wrong-import-position
import tensorflow as tf  # pylint: disable=wrong-import-position

from bench_train import random_batch  # pylint: disable=wrong-import-position
from vid2depth_indoor import config as config_lib  # pylint: disable=wrong-import-position
from vid2depth_indoor import distribute  # pylint: disable=wrong-import-position
from vid2depth_indoor import train_lib  # pylint: disable=wrong-import-position


def time_step(strategy, args) -> dict:
  replicas = strategy.num_replicas_in_sync
  experiment = config_lib.ExperimentConfig(data=config_lib.DataConfig(
      img_height=args.height, img_width=args.width, batch_size=args.batch_size // replicas))
  with strategy.scope():
    model = train_lib.build_model(experiment)
    model.compile(optimizer=train_lib.model_lib.make_optimizer(experiment.train))
    model.optimizer.build(model.trainable_variables)
  batch = random_batch(args.height, args.width, 3, args.batch_size)
  if distribute.is_distributed(strategy):
    per = args.batch_size // replicas
    batch = strategy.experimental_distribute_values_from_function(
        lambda ctx: {k: v[per * ctx.replica_id_in_sync_group:per * (ctx.replica_id_in_sync_group
                                                                     + 1)]
                     for k, v in batch.items()})
  step = distribute.make_train_step(model, strategy)
  t0 = time.perf_counter()
  float(step(batch)[0]['total'])
  first = time.perf_counter() - t0
  times = []
  for _ in range(args.steps):
    t0 = time.perf_counter()
    float(step(batch)[0]['total'])
    times.append(time.perf_counter() - t0)
  return {'first': first, 'median': float(np.median(times))}


def main():
  args = _parser().parse_args()
  counts = [int(n) for n in args.replicas.split(',')]
  for n in counts:
    if n < 1 or args.batch_size % n:
      sys.exit(f'error: --batch_size={args.batch_size} does not split over {n} replicas; give a '
               'multiple of every --replicas count')
  if not args.gpus:
    cpu = tf.config.list_physical_devices('CPU')[0]
    tf.config.set_logical_device_configuration(
        cpu, [tf.config.LogicalDeviceConfiguration() for _ in range(max(counts))])
  devices = [d.name for d in tf.config.list_logical_devices('GPU' if args.gpus else 'CPU')]
  print(f'TensorFlow {tf.__version__}; {os.cpu_count()} CPUs; {args.width}x{args.height}, '
        f'global batch {args.batch_size}, 3 frames, float32 paper mode; devices: '
        f'{", ".join(devices)}')
  rows = [('default (one device)', 1, time_step(tf.distribute.get_strategy(), args))]
  print(f'  default done ({args.steps} timed steps)', flush=True)
  for n in counts:
    if n > len(devices):
      sys.exit(f'error: {n} replicas asked for, {len(devices)} devices here')
    rows.append((f'mirrored, {n} replica{"s" if n > 1 else ""}', n,
                 time_step(tf.distribute.MirroredStrategy(devices[:n]), args)))
    print(f'  mirrored {n} done', flush=True)
  base = rows[0][2]['median']
  print()
  print('| strategy | replicas | batch per replica | s/step (median) | snippets/s | '
        'vs one device | first step (trace) s |')
  print('|---|---|---|---|---|---|---|')
  for name, n, r in rows:
    print(f'| {name} | {n} | {args.batch_size // n} | {r["median"]:.3f} | '
          f'{args.batch_size / r["median"]:.2f} | {base / r["median"]:.2f}x | {r["first"]:.1f} |')


if __name__ == '__main__':
  main()
