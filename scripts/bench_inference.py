#!/usr/bin/env python
"""Inference benchmark at 320x192 on this machine's CPU: one model, ELWF, ELWF + median 35.

  .venv/bin/python scripts/bench_inference.py [--rounds=5] [--calls=4] [--threads=N] [--quick]

Builds two untrained models (random weights, train_lib.build_model, batch-norm statistics set
to non-trivial values as after training; the second with data.flip_images, as ELWF's second
member), exports each as a SavedModel in float32 and in
bfloat16 (batch norm in inference mode, folded), and times, interleaved round by round so that
machine load hits every configuration alike:

- one model, ELWF (2 members, mirror mode) and ELWF + median 35, batch 1 and batch 8, float32
  and bfloat16 (the ELWF pipeline is ensemble.make_pipeline: ONE tf.function per batch);
- the median-35 filter alone (the project's op) against scipy.ndimage.median_filter, with
  identical outputs checked.

Prints one table: ms per frame and frames/s (median over rounds), and for bfloat16 the mean
relative depth difference from float32 on the same frames (real frames from ../shared/data
when present, else smooth synthetic ones). Targets (the "Serving and ELWF" issue): one model
batch 1 <= 32 ms; ELWF + median 35 >= 15 frames/s sustained; median 35 >= 20x scipy.
"""

import argparse
import glob
import os
import resource
import shutil
import sys
import tempfile
import time

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, ROOT)
os.environ.setdefault('TF_CPP_MIN_LOG_LEVEL', '2')

import numpy as np  # pylint: disable=wrong-import-position

HEIGHT, WIDTH = 192, 320


def sample_frames(count: int) -> np.ndarray:
  """uint8 [count, 192, 320, 3]: shared RGB-D frames if available, else smooth noise."""
  from vid2depth_indoor.data import format as format_lib  # pylint: disable=import-outside-toplevel
  shared = os.environ.get('VID2DEPTH_SHARED_DATA', os.path.join(ROOT, '..', 'shared', 'data'))
  paths = sorted(glob.glob(os.path.join(shared, '*', 'rgb', '*.png')) +
                 glob.glob(os.path.join(shared, '*', 'rgb', '*.jpg')))
  if paths:
    from PIL import Image  # pylint: disable=import-outside-toplevel
    step = max(1, len(paths) // count)
    frames = [format_lib.resize_image(np.asarray(Image.open(p).convert('RGB')), WIDTH, HEIGHT)
              for p in paths[::step][:count]]
    return np.stack(frames), 'shared RGB-D frames'
  import scipy.ndimage  # pylint: disable=import-outside-toplevel
  rng = np.random.default_rng(0)
  noise = scipy.ndimage.gaussian_filter(rng.normal(0, 1, (count, HEIGHT, WIDTH, 3)),
                                        (0, 6, 6, 0))
  noise = (noise - noise.min()) / (noise.max() - noise.min())
  return (noise * 255).astype(np.uint8), 'smooth synthetic frames'


def process_cpu_seconds() -> float:
  usage = resource.getrusage(resource.RUSAGE_SELF)
  return usage.ru_utime + usage.ru_stime


def trained_like_batch_norm(model, seed: int) -> None:
  """Non-trivial batch-norm statistics, as after training.

  An untrained model has moving means 0, variances 1 and betas 0, so every folded bias is 0 and
  TensorFlow's constant folding deletes the bias adds; oneDNN then no longer fuses the ReLUs
  into the convolutions, which a trained model's graph does. This keeps the benchmark's graph
  like a trained model's.
  """
  from vid2depth_indoor import model as model_lib  # pylint: disable=import-outside-toplevel
  rng = np.random.default_rng(seed)
  for layer in (model_lib.batch_norm_layers(model.depth_net) +
                model_lib.batch_norm_layers(model.egomotion_net)):
    layer.moving_mean.assign(rng.normal(0, 0.1, layer.moving_mean.shape).astype(np.float32))
    layer.moving_variance.assign(
        rng.uniform(0.5, 2.0, layer.moving_variance.shape).astype(np.float32))
    layer.beta.assign(rng.normal(0, 0.1, layer.beta.shape).astype(np.float32))


def main():
  parser = argparse.ArgumentParser(description=__doc__.split('\n\n')[0])
  parser.add_argument('--rounds', type=int, default=5, help='interleaved timing rounds')
  parser.add_argument('--calls', type=int, default=4, help='timed calls per config per round')
  parser.add_argument('--quick', action='store_true', help='1 round of 2 calls (smoke test)')
  parser.add_argument('--threads', type=int, default=0,
                      help='TensorFlow intra- and inter-op threads (0: its default, one per '
                      'core); 1 gives figures that other processes on the machine disturb less')
  args = parser.parse_args()
  if args.quick:
    args.rounds, args.calls = 1, 2

  import tensorflow as tf  # pylint: disable=import-outside-toplevel
  if args.threads:
    tf.config.threading.set_intra_op_parallelism_threads(args.threads)
    tf.config.threading.set_inter_op_parallelism_threads(args.threads)

  tmp = tempfile.mkdtemp(prefix='bench_inference_')
  try:
    run(args, tmp)
  finally:
    shutil.rmtree(tmp, ignore_errors=True)  # About 0.5 GB of SavedModels.


def run(args, tmp: str) -> None:
  """Exports, times and prints (see the module docstring); SavedModels go under tmp."""
  import scipy.ndimage  # pylint: disable=import-outside-toplevel
  import tensorflow as tf  # pylint: disable=import-outside-toplevel
  from vid2depth_indoor import config as config_lib  # pylint: disable=import-outside-toplevel
  from vid2depth_indoor import ensemble  # pylint: disable=import-outside-toplevel
  from vid2depth_indoor import export_lib  # pylint: disable=import-outside-toplevel
  from vid2depth_indoor import train_lib  # pylint: disable=import-outside-toplevel

  members = {}
  tic = time.perf_counter()
  for flipped in (False, True):
    experiment = config_lib.ExperimentConfig(
        data=config_lib.DataConfig(img_height=HEIGHT, img_width=WIDTH, flip_images=flipped))
    train_lib.set_seeds(8964 + flipped)
    model = train_lib.build_model(experiment)
    trained_like_batch_norm(model, seed=int(flipped))
    for precision in config_lib.EXPORT_PRECISIONS:
      export_dir = os.path.join(tmp, f'{"flipped" if flipped else "unflipped"}_{precision}')
      export_lib.export_saved_model(model, experiment, export_dir, precision=precision)
      members.setdefault(precision, []).append(
          ensemble.member_from_saved_model(export_lib.load(export_dir)))
  print(f'exported and loaded 4 SavedModels in {time.perf_counter() - tic:.0f} s ({tmp})',
        flush=True)

  none = config_lib.EnsembleConfig(filter='none')
  median = config_lib.EnsembleConfig(filter='median', filter_size=35)
  pipelines = {}
  for precision, pair in members.items():
    pipelines['one model', precision] = ensemble.make_pipeline(pair[:1], none)
    pipelines['ELWF', precision] = ensemble.make_pipeline(pair, none)
    pipelines['ELWF + median 35', precision] = ensemble.make_pipeline(pair, median)

  frames, source = sample_frames(8)
  inputs = {1: tf.constant(frames[:1]), 8: tf.constant(frames)}
  configs = [(name, precision, batch) for (name, precision) in pipelines for batch in (1, 8)]
  outputs = {}
  tic = time.perf_counter()
  for name, precision, batch in configs:  # Warm-up: tracing, oneDNN primitives, weight caches.
    for _ in range(2):
      outputs[name, precision, batch] = pipelines[name, precision](inputs[batch])['depth'].numpy()
  print(f'warm-up {time.perf_counter() - tic:.0f} s', flush=True)

  disparity = outputs['ELWF', 'float32', 1][..., :1] ** -1.0
  filter_input = tf.constant(disparity.astype(np.float32))
  ours = scipy_out = None

  def run_ours():
    return ensemble.median_filter(filter_input, 35).numpy()

  def run_scipy():
    return scipy.ndimage.median_filter(disparity[0, ..., 0].astype(np.float32), size=35,
                                       mode='reflect')

  ours, scipy_out = run_ours(), run_scipy()
  identical = np.array_equal(ours[0, ..., 0], scipy_out)

  times = {c: [] for c in configs}
  cpu_times = {c: [] for c in configs}
  filter_times = {'ours': [], 'scipy': []}
  for round_index in range(args.rounds):
    for config in configs:
      name, precision, batch = config
      pipeline, x = pipelines[name, precision], inputs[batch]
      cpu, tic = process_cpu_seconds(), time.perf_counter()
      for _ in range(args.calls):
        pipeline(x)['depth'].numpy()
      times[config].append((time.perf_counter() - tic) / (args.calls * batch))
      cpu_times[config].append((process_cpu_seconds() - cpu) / (args.calls * batch))
    for key, fn in (('ours', run_ours), ('scipy', run_scipy)):
      tic = time.perf_counter()
      fn()
      filter_times[key].append(time.perf_counter() - tic)
    print(f'round {round_index + 1}/{args.rounds} done', flush=True)

  load = os.getloadavg()[0] if hasattr(os, 'getloadavg') else float('nan')
  threads = args.threads or 'default'
  print(f'\n320x192 inference on {os.cpu_count()} CPU cores ({threads} TF threads), TensorFlow '
        f'{tf.__version__}, {args.rounds} rounds x {args.calls} calls, load average {load:.1f} '
        f'at the end; depth difference on {source}; "cpu ms" is this process\'s CPU time per '
        'frame (all its threads)')
  header = (f'{"pipeline":<18} {"precision":<9} {"batch":>5} {"ms/frame":>9} {"frames/s":>9} '
            f'{"cpu ms":>7} {"vs float32":>10} {"depth diff":>10}')
  print(header)
  print('-' * len(header))
  for name, precision, batch in configs:
    seconds = float(np.median(times[name, precision, batch]))
    base = float(np.median(times[name, 'float32', batch]))
    diff = ''
    if precision != 'float32':
      d32 = outputs[name, 'float32', batch]
      d16 = outputs[name, precision, batch]
      diff = f'{100 * np.mean(np.abs(d16 - d32) / d32):.2f}%'
    cpu = float(np.median(cpu_times[name, precision, batch]))
    print(f'{name:<18} {precision:<9} {batch:>5} {1000 * seconds:>9.1f} {1 / seconds:>9.1f} '
          f'{1000 * cpu:>7.1f} {base / seconds:>9.2f}x {diff:>10}')
  ours_s, scipy_s = np.median(filter_times['ours']), np.median(filter_times['scipy'])
  print(f'{"median 35 alone":<18} {"float32":<9} {1:>5} {1000 * ours_s:>9.1f} '
        f'{1 / ours_s:>9.1f}   scipy {1000 * scipy_s:.0f} ms: {scipy_s / ours_s:.0f}x faster, '
        f'output {"identical" if identical else "DIFFERENT"}')
  one = float(np.median(times['one model', 'bfloat16', 1]))
  best_elwf = max(1 / float(np.median(times['ELWF + median 35', p, b]))
                  for p in config_lib.EXPORT_PRECISIONS for b in (1, 8))
  print(f'\ntargets: one model batch 1 <= 32 ms: bfloat16 {1000 * one:.1f} ms; ELWF + median 35 '
        f'>= 15 frames/s: best {best_elwf:.1f} frames/s; median 35 >= 20x scipy: '
        f'{scipy_s / ours_s:.0f}x')


if __name__ == '__main__':
  main()
