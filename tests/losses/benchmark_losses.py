"""Benchmark: the loss graph against the networks, at 320x192, batch 4, 3 frames (not a test).

Times, interleaved round by round in one process (the machine is shared, so only ratios within
one run mean much), the forward + backward pass of
  nets/<precision>: the depth net on each of the 3 frames plus the pose net (random data, BN in
    training mode), and the same depth net built with keras' own BatchNormalization
    (nets_keras_bn/<precision>) as the reference for SlimBatchNormalization's fused kernel;
  loss/<mode>: losses.total.compute_losses with the gradient to every disparity and the
    ego-motion (no networks), for loss_mode paper and vid2depth.
Prints median wall seconds and process CPU seconds (all threads) per item and the ratios.

  .venv/bin/python -m tests.losses.benchmark_losses [--rounds=5] [--skip_keras_bn]
"""

import argparse
import contextlib
import os
import time
from unittest import mock

os.environ.setdefault('TF_CPP_MIN_LOG_LEVEL', '2')

import keras  # pylint: disable=g-import-not-at-top
import numpy as np
import tensorflow as tf

from vid2depth_indoor import config
from vid2depth_indoor import geometry
from vid2depth_indoor.losses import total
from vid2depth_indoor.networks import DepthNet, EgomotionNet
from vid2depth_indoor.networks import layers

HEIGHT, WIDTH, BATCH, SEQ = 192, 320, 4, 3


def _nets_step(precision: str, keras_bn: bool):
  previous = keras.config.dtype_policy()
  keras.config.set_dtype_policy(precision)
  try:
    patch = (mock.patch.object(layers, 'SlimBatchNormalization', keras.layers.BatchNormalization)
             if keras_bn else contextlib.nullcontext())
    with patch:
      depth_net, pose_net = DepthNet(), EgomotionNet(seq_length=SEQ)
      depth_net.build()
      pose_net.build()
  finally:
    keras.config.set_dtype_policy(previous)
  variables = depth_net.trainable_variables + pose_net.trainable_variables

  @tf.function
  def step(stack):
    with tf.GradientTape() as tape:
      disparities = [depth_net(stack[..., 3 * i:3 * i + 3], training=True) for i in range(SEQ)]
      egomotion = pose_net(stack, training=True)
      objective = (tf.add_n([tf.reduce_mean(d) for f in disparities for d in f])
                   + tf.reduce_mean(egomotion))
    return tape.gradient(objective, variables)[0]

  return step


def _loss_step(mode: str):
  cfg = config.LossConfig(loss_mode=mode)
  rng = np.random.default_rng(0)
  disparities = [[tf.Variable(rng.uniform(0.2, 1.0, (BATCH, HEIGHT >> s, WIDTH >> s, 1))
                              .astype(np.float32)) for s in range(4)] for _ in range(SEQ)]
  egomotion = tf.Variable(rng.normal(0, 0.01, (BATCH, SEQ - 1, 6)).astype(np.float32))
  variables = [egomotion] + [d for f in disparities for d in f]

  @tf.function
  def step(stack, intrinsics, intrinsics_inv):
    with tf.GradientTape() as tape:
      out = total.compute_losses(stack, [[tf.identity(d) for d in f] for f in disparities],
                                 tf.identity(egomotion), intrinsics, intrinsics_inv, cfg)
    return tape.gradient(out.total, variables)[0]

  return step


def main():
  parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
  parser.add_argument('--rounds', type=int, default=5)
  parser.add_argument('--skip_keras_bn', action='store_true')
  args = parser.parse_args()

  stack = tf.random.uniform([BATCH, HEIGHT, WIDTH, 3 * SEQ])
  k = np.tile(np.array([[267.7, 0, 160.0], [0, 269.6, 98.8], [0, 0, 1]], np.float32),
              (BATCH, 1, 1))
  intrinsics = geometry.intrinsics_pyramid(tf.constant(k), 4)
  intrinsics_inv = geometry.invert_intrinsics(intrinsics)

  items = {}
  for precision in ('float32', 'mixed_bfloat16'):
    step = _nets_step(precision, keras_bn=False)
    items[f'nets/{precision}'] = lambda step=step: step(stack)
    if not args.skip_keras_bn:
      step = _nets_step(precision, keras_bn=True)
      items[f'nets_keras_bn/{precision}'] = lambda step=step: step(stack)
  for mode in ('paper', 'vid2depth'):
    step = _loss_step(mode)
    items[f'loss/{mode}'] = lambda step=step: step(stack, intrinsics, intrinsics_inv)

  for name, fn in items.items():
    start = time.perf_counter()
    fn().numpy()
    print(f'{name}: first call (trace + warm-up) {time.perf_counter() - start:.1f} s', flush=True)
  wall = {name: [] for name in items}
  cpu = {name: [] for name in items}
  for _ in range(args.rounds):
    for name, fn in items.items():
      start_wall, start_cpu = time.perf_counter(), time.process_time()
      fn().numpy()
      wall[name].append(time.perf_counter() - start_wall)
      cpu[name].append(time.process_time() - start_cpu)

  med = {name: (float(np.median(wall[name])), float(np.median(cpu[name]))) for name in items}
  print(f'\nforward + backward at {WIDTH}x{HEIGHT}, batch {BATCH}, {SEQ} frames, median of '
        f'{args.rounds} interleaved rounds, {os.cpu_count()} CPUs:')
  for name, (w, c) in med.items():
    print(f'  {name:28s} wall {w:6.3f} s   cpu {c:6.3f} s')
  print('ratios (cpu):')
  for precision in ('float32', 'mixed_bfloat16'):
    nets = med[f'nets/{precision}'][1]
    if f'nets_keras_bn/{precision}' in med:
      keras_bn = med[f'nets_keras_bn/{precision}'][1]
      print(f'  nets_keras_bn / nets ({precision}): {keras_bn / nets:.2f}')
    for mode in ('paper', 'vid2depth'):
      loss = med[f'loss/{mode}'][1]
      print(f'  loss/{mode} / nets/{precision}: {loss / nets:.2f}   '
            f'(step estimate {(loss + nets) / max(1, os.cpu_count()):.2f} s wall if both cores '
            'are busy and free)')


if __name__ == '__main__':
  main()
