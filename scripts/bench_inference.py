#!/usr/bin/env python
"""Inference benchmark at 320x192 on this machine's CPU: one model, ELWF, ELWF + median 35.

  .venv/bin/python scripts/bench_inference.py [--rounds=5] [--calls=4] [--threads=N] [--quick]
      [--size=320x192] [--no_tflite]

Builds two untrained models (random weights, train_lib.build_model, batch-norm statistics set
to non-trivial values as after training; the second with data.flip_images, as ELWF's second
member), exports each as a SavedModel in float32 and, where the CPU has native bfloat16
(avx512_bf16 / amx_bf16, or aarch64 bf16, in /proc/cpuinfo), in bfloat16 (batch norm in
inference mode, folded), the unflipped one also as a .tflite per quantisation (tflite_export.py;
int8 calibrated on the benchmark frames), and times, interleaved round by round so that
machine load hits every configuration alike:

- one model, ELWF (2 members, mirror mode) and ELWF + median 35, batch 1 and batch 8, float32
  and bfloat16 (the ELWF pipeline is ensemble.make_pipeline: ONE tf.function per batch);
- one model as TensorFlow Lite (none, float16, dynamic_range, int8), batch 1, with the TFLite
  interpreter (--threads threads, XNNPACK), its depth difference from the float32 SavedModel's on
  the same frames: mean relative difference and median-scaled AbsRel (evaluation/metrics);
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

HEIGHT, WIDTH = 192, 320  # --size sets them (e.g. 64x32 for a smoke test).


def native_bfloat16() -> bool:
  """The CPU has bfloat16 arithmetic (x86 avx512_bf16 / amx_bf16, aarch64 bf16): /proc/cpuinfo."""
  try:
    with open('/proc/cpuinfo') as f:
      words = set(f.read().split())
  except OSError:
    return False
  return bool(words & {'avx512_bf16', 'amx_bf16', 'bf16'})


def sample_frames(count: int) -> np.ndarray:
  """uint8 [count, 192, 320, 3]: shared RGB-D frames if available, else smooth noise."""
  from vid2depth_indoor.data import format as format_lib  # pylint: disable=import-outside-toplevel
  shared = os.environ.get('VID2DEPTH_SHARED_DATA', os.path.join(ROOT, '..', 'shared', 'data'))
  paths = sorted(glob.glob(os.path.join(shared, '*', 'rgb', '*.png')) +
                 glob.glob(os.path.join(shared, '*', 'rgb', '*.jpg')))
  if paths:
    step = max(1, len(paths) // count)
    frames = [format_lib.resize_image(format_lib.read_image(p), WIDTH, HEIGHT)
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
  global WIDTH, HEIGHT  # pylint: disable=global-statement
  parser = argparse.ArgumentParser(description=__doc__.split('\n\n')[0])
  parser.add_argument('--rounds', type=int, default=5, help='interleaved timing rounds')
  parser.add_argument('--calls', type=int, default=4, help='timed calls per config per round')
  parser.add_argument('--quick', action='store_true', help='1 round of 2 calls (smoke test)')
  parser.add_argument('--size', default=f'{WIDTH}x{HEIGHT}', help='WxH of the models')
  parser.add_argument('--no_tflite', action='store_true', help='skip the TensorFlow Lite rows')
  parser.add_argument('--bfloat16', choices=('auto', 'yes', 'no'), default='auto',
                      help='bfloat16 rows: auto (only where the CPU has native bfloat16)')
  parser.add_argument('--threads', type=int, default=0,
                      help='TensorFlow intra- and inter-op threads (0: its default, one per '
                      'core); 1 gives figures that other processes on the machine disturb less')
  args = parser.parse_args()
  if args.quick:
    args.rounds, args.calls = 1, 2
  WIDTH, HEIGHT = (int(v) for v in args.size.lower().split('x'))

  from vid2depth_indoor import cpu_path  # pylint: disable=import-outside-toplevel
  from vid2depth_indoor import startup  # pylint: disable=import-outside-toplevel
  cpu_path.choose('bench_inference', WIDTH * HEIGHT)
  startup.import_tensorflow()  # Without Keras' optional scipy and matplotlib.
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
  from vid2depth_indoor.evaluation import metrics  # pylint: disable=import-outside-toplevel

  bfloat16 = args.bfloat16 == 'yes' or (args.bfloat16 == 'auto' and native_bfloat16())
  precisions = [p for p in config_lib.EXPORT_PRECISIONS if p != 'bfloat16' or bfloat16]
  frames, source = sample_frames(8)
  members = {}
  tflite_paths = {}
  tic = time.perf_counter()
  for flipped in (False, True):
    experiment = config_lib.ExperimentConfig(
        data=config_lib.DataConfig(img_height=HEIGHT, img_width=WIDTH, flip_images=flipped))
    train_lib.set_seeds(8964 + flipped)
    model = train_lib.build_model(experiment)
    trained_like_batch_norm(model, seed=int(flipped))
    for precision in precisions:
      export_dir = os.path.join(tmp, f'{"flipped" if flipped else "unflipped"}_{precision}')
      export_lib.export_saved_model(model, experiment, export_dir, precision=precision)
      members.setdefault(precision, []).append(
          ensemble.member_from_saved_model(export_lib.load(export_dir)))
    if not flipped and not args.no_tflite:
      from vid2depth_indoor import tflite_export  # pylint: disable=import-outside-toplevel
      frame_dir = os.path.join(tmp, 'calibration')
      os.makedirs(frame_dir)
      from PIL import Image  # pylint: disable=import-outside-toplevel
      for i, frame in enumerate(frames):
        Image.fromarray(frame).save(os.path.join(frame_dir, f'{i:03d}.png'))
      for quantization in tflite_export.QUANTIZATIONS:
        path = os.path.join(tmp, f'unflipped_{quantization}.tflite')
        tflite_export.export_model(model, experiment, experiment.export, path, quantization,
                                   frame_dir if quantization == 'int8' else '',
                                   log=lambda _: None)
        tflite_paths[quantization] = path
  print(f'exported and loaded {2 * len(precisions)} SavedModels and {len(tflite_paths)} .tflite '
        f'files in {time.perf_counter() - tic:.0f} s ({tmp})' + (
            '' if bfloat16 else '; no bfloat16 rows: this CPU has no native bfloat16'),
        flush=True)

  none = config_lib.EnsembleConfig(filter='none')
  median = config_lib.EnsembleConfig(filter='median', filter_size=35)
  pipelines = {}
  for precision, pair in members.items():
    pipelines['one model', precision] = ensemble.make_pipeline(pair[:1], none)
    pipelines['ELWF', precision] = ensemble.make_pipeline(pair, none)
    pipelines['ELWF + median 35', precision] = ensemble.make_pipeline(pair, median)

  inputs = {1: tf.constant(frames[:1]), 8: tf.constant(frames)}
  configs = [(name, precision, batch) for (name, precision) in pipelines for batch in (1, 8)]
  outputs = {}
  tic = time.perf_counter()
  for name, precision, batch in configs:  # Warm-up: tracing, oneDNN primitives, weight caches.
    for _ in range(2):
      outputs[name, precision, batch] = pipelines[name, precision](inputs[batch])['depth'].numpy()
  from vid2depth_indoor import tflite_runner  # pylint: disable=import-outside-toplevel
  tflite_models = {q: tflite_runner.TFLiteDepthModel(p, num_threads=args.threads)
                   for q, p in tflite_paths.items()}
  tflite_configs = [('one model', f'tflite {q}', 1) for q in tflite_models]
  float_depth = pipelines['one model', 'float32'](inputs[8])['depth'].numpy()
  tflite_diff = {}
  for quantization, model in tflite_models.items():
    depth = model.depth(frames)['depth']  # also the warm-up
    abs_rel = np.mean([
        metrics.compute_errors(ref.ravel().astype(np.float64),
                               (d * np.median(ref) / np.median(d)).ravel().astype(np.float64)
                               )['abs_rel'] for ref, d in zip(float_depth, depth)])
    tflite_diff[quantization] = (float(np.mean(np.abs(depth - float_depth) / float_depth)),
                                 float(abs_rel))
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

  times = {c: [] for c in configs + tflite_configs}
  cpu_times = {c: [] for c in configs + tflite_configs}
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
    for config in tflite_configs:
      model, x = tflite_models[config[1].split(' ', 1)[1]], frames[:1]
      cpu, tic = process_cpu_seconds(), time.perf_counter()
      for _ in range(args.calls):
        model.depth(x)
      times[config].append((time.perf_counter() - tic) / args.calls)
      cpu_times[config].append((process_cpu_seconds() - cpu) / args.calls)
    for key, fn in (('ours', run_ours), ('scipy', run_scipy)):
      tic = time.perf_counter()
      fn()
      filter_times[key].append(time.perf_counter() - tic)
    print(f'round {round_index + 1}/{args.rounds} done', flush=True)

  load = os.getloadavg()[0] if hasattr(os, 'getloadavg') else float('nan')
  threads = args.threads or 'default'
  print(f'\n{WIDTH}x{HEIGHT} inference on {os.cpu_count()} CPU cores ({threads} TF threads), TensorFlow '
        f'{tf.__version__}, {args.rounds} rounds x {args.calls} calls, load average {load:.1f} '
        f'at the end; depth difference on {source}; "cpu ms" is this process\'s CPU time per '
        'frame (all its threads)')
  header = (f'{"pipeline":<18} {"precision":<20} {"batch":>5} {"ms/frame":>9} {"frames/s":>9} '
            f'{"cpu ms":>7} {"vs float32":>10} {"depth diff":>10} {"AbsRel":>7}')
  print(header)
  print('-' * len(header))
  for name, precision, batch in configs + tflite_configs:
    seconds = float(np.median(times[name, precision, batch]))
    base = float(np.median(times[name, 'float32', batch]))
    diff, abs_rel = '', ''
    if precision.startswith('tflite'):
      mean_rel, median_scaled = tflite_diff[precision.split(' ', 1)[1]]
      diff, abs_rel = f'{100 * mean_rel:.2f}%', f'{median_scaled:.4f}'
    elif precision != 'float32':
      d32 = outputs[name, 'float32', batch]
      d16 = outputs[name, precision, batch]
      diff = f'{100 * np.mean(np.abs(d16 - d32) / d32):.2f}%'
    cpu = float(np.median(cpu_times[name, precision, batch]))
    print(f'{name:<18} {precision:<20} {batch:>5} {1000 * seconds:>9.1f} {1 / seconds:>9.1f} '
          f'{1000 * cpu:>7.1f} {base / seconds:>9.2f}x {diff:>10} {abs_rel:>7}')
  ours_s, scipy_s = np.median(filter_times['ours']), np.median(filter_times['scipy'])
  print(f'{"median 35 alone":<18} {"float32":<20} {1:>5} {1000 * ours_s:>9.1f} '
        f'{1 / ours_s:>9.1f}   scipy {1000 * scipy_s:.0f} ms: {scipy_s / ours_s:.0f}x faster, '
        f'output {"identical" if identical else "DIFFERENT"}')
  best = min(precisions, key=lambda p: float(np.median(times['one model', p, 1])))
  one = float(np.median(times['one model', best, 1]))
  best_elwf = max(1 / float(np.median(times['ELWF + median 35', p, b]))
                  for p in precisions for b in (1, 8))
  print(f'\ntargets: one model batch 1 <= 32 ms: {best} {1000 * one:.1f} ms; ELWF + median 35 '
        f'>= 15 frames/s: best {best_elwf:.1f} frames/s; median 35 >= 20x scipy: '
        f'{scipy_s / ours_s:.0f}x')


if __name__ == '__main__':
  main()
