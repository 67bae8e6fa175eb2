"""Benchmark: one training step at 320x192, batch 4, 3 frames (issue "Training", part 5).

For each loss mode (paper, vid2depth) and precision (float32, mixed_bfloat16) it times the
compiled train step on random data (the reader is not involved: scripts/bench_data.py measures
it), and prints seconds/step, images/s, peak memory, the step's FLOPs counted from the traced
graph (every Conv2D, Conv2DBackpropInput, Conv2DBackpropFilter and MatMul, forward and backward),
and the share of this machine's matmul peak, measured in the same run.

  .venv/bin/python scripts/bench_train.py [--steps=5] [--modes=paper,vid2depth]
      [--precisions=float32,mixed_bfloat16] [--height=192 --width=320 --batch_size=4]
      [--icp_weight=0.1]   # also time the step with the 3D loss on, and print the ratio
      [--conv_backward=auto|native|both]   # both: TensorFlow's own convolution gradients and
                           # the timed plan (networks/conv_backward.py) in one run, and the ratio
      [--compare_sfm=/tmp/torchvenv/bin/python]   # SfMLearner-PyTorch before and after ours

The variants of one loss mode and precision (the 3D loss on and off, TensorFlow's convolution
gradients and the timed plan) are all traced first and then timed in turn, one step each per
round, so that a drift in the machine's speed moves them alike and their ratios hold.

--compare_sfm runs ../shared/anchors/sfm_train_step.py (unmodified, --anchor_dir) with that
Python before and after our steps, with OMP_NUM_THREADS set to the thread count TensorFlow uses
here, and prints our paper float32 median over the faster of the two anchor medians.
"""

import argparse
import os
import re
import resource
import subprocess
import sys
import time

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
os.environ.setdefault('TF_CPP_MIN_LOG_LEVEL', '2')

from vid2depth_indoor import cpu_path  # pylint: disable=g-import-not-at-top
from vid2depth_indoor import startup  # pylint: disable=g-import-not-at-top


def _parser() -> argparse.ArgumentParser:
  parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
  parser.add_argument('--steps', type=int, default=5)
  parser.add_argument('--modes', default='paper,vid2depth')
  parser.add_argument('--precisions', default='float32,mixed_bfloat16')
  parser.add_argument('--height', type=int, default=192)
  parser.add_argument('--width', type=int, default=320)
  parser.add_argument('--batch_size', type=int, default=4)
  parser.add_argument('--icp_weight', type=float, default=0.0)
  parser.add_argument('--xla', action='store_true', help='compile the step with XLA')
  parser.add_argument('--conv_backward', default='auto', choices=('auto', 'native', 'both'),
                      help="convolution gradients: the timed plan (train.py's default), "
                           "TensorFlow's own, or both, timed in turn, with their ratio")
  parser.add_argument('--compare_sfm', default='',
                      help='a Python with torch: time SfMLearner-PyTorch before and after ours')
  parser.add_argument('--anchor_dir', default=os.path.join(
      os.path.dirname(os.path.dirname(os.path.abspath(__file__))), '..', 'shared', 'anchors'))
  parser.add_argument('--sfm_steps', type=int, default=5)
  parser.add_argument('--peak_size', type=int, default=4096,
                      help='n of the n x n x n matmul whose best time is the peak (the tests '
                           'shrink it; figures are quoted at 4096)')
  return parser


if __name__ == '__main__':  # The start-up line, and oneDNN decided before TensorFlow loads.
  _early, _ = _parser().parse_known_args()
  cpu_path.choose('bench_train', _early.height * _early.width)
  startup.import_tensorflow()  # Without Keras' optional scipy and matplotlib.

import numpy as np  # pylint: disable=g-import-not-at-top,wrong-import-position
import tensorflow as tf  # pylint: disable=wrong-import-position

from vid2depth_indoor import config as config_lib
from vid2depth_indoor import train_lib
from vid2depth_indoor import model as model_lib
from vid2depth_indoor.geometry import intrinsics as intrinsics_lib
from vid2depth_indoor.networks import conv_backward


def matmul_peak(dtype, n=4096, repeats=8) -> float:
  """Best-of-repeats FLOP/s of an n x n x n matmul (the roofline we compare against)."""
  a = tf.cast(tf.random.normal([n, n]), dtype)
  b = tf.cast(tf.random.normal([n, n]), dtype)
  f = tf.function(lambda x, y: tf.matmul(x, y))
  f(a, b).numpy()
  best = float('inf')
  for _ in range(repeats):
    t0 = time.perf_counter()
    f(a, b).numpy()
    best = min(best, time.perf_counter() - t0)
  return 2.0 * n ** 3 / best


def graph_flops(concrete_fn) -> float:
  """FLOPs of the conv/matmul work in a traced function (2 per multiply-add)."""
  total = 0.0

  def shape(t):
    return [int(d) if d is not None else 0 for d in t.shape.as_list()]

  graphs = [concrete_fn.graph] + [f.graph for f in getattr(concrete_fn.graph, '_functions', {}).values()
                                  if hasattr(f, 'graph')]
  for graph in graphs:
    for op in graph.get_operations():
      if op.type == 'Conv2D':
        kh, kw, cin, _ = shape(op.inputs[1])
        total += 2.0 * np.prod(shape(op.outputs[0])) * kh * kw * cin
      elif op.type in ('Conv2DBackpropInput', 'Conv2DBackpropFilter'):
        # BackpropInput: (input_sizes, filter, out_backprop); BackpropFilter: (input,
        # filter_sizes, out_backprop) and its output has the filter's shape.
        filt = shape(op.inputs[1]) if op.type == 'Conv2DBackpropInput' else shape(op.outputs[0])
        kh, kw, cin, _ = filt
        total += 2.0 * np.prod(shape(op.inputs[2])) * kh * kw * cin
      elif op.type in ('MatMul', 'BatchMatMulV2', 'BatchMatMulV3'):
        a = shape(op.inputs[0])
        b = shape(op.inputs[1])
        ta = op.get_attr('transpose_a') if op.type == 'MatMul' else op.get_attr('adj_x')
        tb = op.get_attr('transpose_b') if op.type == 'MatMul' else op.get_attr('adj_y')
        m = a[-1] if ta else a[-2]
        k = a[-2] if ta else a[-1]
        n = b[-2] if tb else b[-1]
        batch = np.prod(a[:-2]) if len(a) > 2 else 1
        total += 2.0 * batch * m * k * n
  return total


def random_batch(height, width, seq_length, batch_size, seed=0):
  rng = np.random.default_rng(seed)
  # Smooth random images so that warps and SSIM see realistic gradients.
  small = rng.uniform(0, 1, size=(batch_size, height // 8, width // 8, 3 * seq_length))
  stack = tf.image.resize(small.astype(np.float32), [height, width], method='bilinear')
  k = np.array([[0.84 * width, 0, width / 2], [0, 1.12 * height, height / 2], [0, 0, 1]],
               np.float32)
  k = tf.constant(np.tile(k[None], [batch_size, 1, 1]))
  pyramid = intrinsics_lib.intrinsics_pyramid(k, config_lib.NUM_SCALES)
  return {'image_stack': tf.clip_by_value(stack, 0, 1), 'intrinsics': pyramid,
          'intrinsics_inv': intrinsics_lib.invert_intrinsics(pyramid)}


def run_anchor(args) -> float:
  """SfMLearner-PyTorch's median seconds per step (its own printout), same thread count."""
  threads = str(len(os.sched_getaffinity(0)))
  script = os.path.join(args.anchor_dir, 'sfm_train_step.py')
  proc = subprocess.run([args.compare_sfm, script, os.path.join(args.anchor_dir,
                                                                'sfmlearner_pytorch'),
                         '--steps', str(args.sfm_steps)], capture_output=True, text=True,
                        env=dict(os.environ, OMP_NUM_THREADS=threads, MKL_NUM_THREADS=threads))
  found = re.search(r'sfm step: min ([0-9.]+) s, median ([0-9.]+) s', proc.stdout)
  if proc.returncode != 0 or not found:
    sys.exit(f'error: the anchor {script} failed (rc {proc.returncode}): '
             f'{(proc.stderr or proc.stdout).strip().splitlines()[-1:]}')
  print(f'SfMLearner-PyTorch anchor ({threads} threads): {found.group(0)}', flush=True)
  return float(found.group(2))


def prepare_step(mode, precision, args, icp_weight=0.0):
  """Builds and traces one train step; returns its row (no timed steps yet) and the step."""
  experiment = config_lib.ExperimentConfig(
      data=config_lib.DataConfig(img_height=args.height, img_width=args.width,
                                 batch_size=args.batch_size, seq_length=3),
      model=config_lib.ModelConfig(precision=precision),
      loss=config_lib.LossConfig(loss_mode=mode, icp_weight=icp_weight,
                                 smooth_weight=0.15 if mode == 'paper' else 0.05))
  model = train_lib.build_model(experiment)
  optimizer = model_lib.make_optimizer(experiment.train)
  model.compile(optimizer=optimizer)
  optimizer.build(model.trainable_variables)
  batch = random_batch(args.height, args.width, 3, args.batch_size)
  step = tf.function(model.train_step, jit_compile=args.xla)
  t0 = time.perf_counter()
  step(batch)[0]['total'].numpy()
  first = time.perf_counter() - t0
  flops = graph_flops(step.get_concrete_function(batch))
  label = mode if icp_weight == 0 else f'{mode} + 3D loss {icp_weight:g}'
  return {'mode': label, 'precision': precision, 'first': first, 'flops': flops,
          'times': []}, lambda: step(batch)[0]['total'].numpy()


def time_alternately(prepared, steps):
  """Times the prepared steps in turn, one step each per round, `steps` rounds: a machine
  whose speed drifts (seen here: 1.8x within minutes) moves every row alike, so their ratios
  hold. Fills each row's median and min."""
  for _ in range(steps):
    for row, run in prepared:
      t0 = time.perf_counter()
      run()
      row['times'].append(time.perf_counter() - t0)
  for row, _ in prepared:
    row['median'] = float(np.median(row['times']))
    row['min'] = float(np.min(row['times']))


def main():
  args = _parser().parse_args()

  print(f'TensorFlow {tf.__version__}; {os.cpu_count()} CPUs; '
        f'{args.width}x{args.height}, batch {args.batch_size}, 3 frames, '
        f'icp_weight {args.icp_weight}, xla {args.xla}, conv_backward {args.conv_backward}')
  # The bfloat16 peak only when a bfloat16 row needs it (emulated on AVX2 CPUs: about 20 s).
  peaks = {'float32': matmul_peak(tf.float32, args.peak_size)}
  peak_text = f'float32 {peaks["float32"] / 1e9:.0f} GFLOP/s'
  if 'mixed_bfloat16' in args.precisions.split(','):
    peaks['mixed_bfloat16'] = matmul_peak(tf.bfloat16, args.peak_size)
    peak_text += f', bfloat16 {peaks["mixed_bfloat16"] / 1e9:.0f} GFLOP/s'
  print(f'measured matmul peak: {peak_text} ({args.peak_size}^3, best of 8)')
  anchors = [run_anchor(args)] if args.compare_sfm else []
  rows, icp_ratios, grad_ratios = [], [], []
  for mode in args.modes.split(','):
    for precision in args.precisions.split(','):
      # Every variant of this mode and precision is traced first (the convolution gradients
      # are chosen at trace time), then all are timed in turn (time_alternately).
      prepared = []
      if args.conv_backward == 'both':  # TensorFlow's own gradients, as a baseline row.
        conv_backward.set_mode('native')
        native, run = prepare_step(mode, precision, args)
        native['mode'] = f'{mode}, native conv gradients'
        prepared.append((native, run))
      conv_backward.set_mode('native' if args.conv_backward == 'native' else 'auto')
      r, run = prepare_step(mode, precision, args)
      prepared.append((r, run))
      if args.icp_weight > 0:  # The same step with the 3D loss.
        with_icp, run = prepare_step(mode, precision, args, args.icp_weight)
        prepared.append((with_icp, run))
      time_alternately(prepared, args.steps)
      rows.extend(row for row, _ in prepared)
      if args.conv_backward == 'both':
        grad_ratios.append((mode, precision, r['median'], native['median']))
      if args.icp_weight > 0:
        icp_ratios.append((mode, precision, with_icp['median'], r['median']))
      print(f'  {mode:9s} {precision:15s} done ({len(prepared)} variants, {args.steps} timed '
            f'steps each, in turn)', flush=True)
  if args.compare_sfm:
    anchors.append(run_anchor(args))
  peak_rss = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0
  print()
  print('| loss mode | precision | s/step (median) | s/step (min) | images/s | GFLOP/step | '
        'GFLOP/s | share of fp32 peak | share of own-dtype peak | first step (trace) s |')
  print('|---|---|---|---|---|---|---|---|---|---|')
  for r in rows:
    images = args.batch_size * 3 / r['median']
    rate = r['flops'] / r['median']
    print(f'| {r["mode"]} | {r["precision"]} | {r["median"]:.3f} | {r["min"]:.3f} | '
          f'{images:.1f} | {r["flops"] / 1e9:.1f} | {rate / 1e9:.0f} | '
          f'{100 * rate / peaks["float32"]:.0f}% | {100 * rate / peaks[r["precision"]]:.0f}% | '
          f'{r["first"]:.1f} |')
  for mode, precision, planned, native in grad_ratios:
    print(f'timed conv gradients (conv_backward=auto), {mode} {precision}: {planned:.3f} s '
          f'against {native:.3f} s with TensorFlow\'s own: {planned / native:.2f}x')
  for mode, precision, with_icp, without in icp_ratios:
    print(f'3D loss (--icp_weight={args.icp_weight:g}), {mode} {precision}: {with_icp:.3f} s '
          f'against {without:.3f} s without: {with_icp / without:.2f}x (target <= 1.5x)')
  ours = [r['median'] for r in rows if r['mode'] == 'paper' and r['precision'] == 'float32']
  if anchors and ours:
    print(f'SfMLearner-PyTorch medians before / after: {anchors[0]:.3f} / {anchors[1]:.3f} s; '
          f'ours / SfMLearner-PyTorch (paper float32 median over the faster anchor): '
          f'{ours[0] / min(anchors):.2f} (target <= 0.8)')
  print(f'\npeak resident memory of this process: {peak_rss:.0f} MiB')


if __name__ == '__main__':
  main()
