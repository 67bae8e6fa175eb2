"""Convolution gradients computed by the fastest kernel this machine has, chosen by timing.

Why: on CPU the training step is mostly convolution gradients, and TensorFlow's own gradient
kernels are far slower than its forward convolution for many of DispNet's shapes. Measured on
the AVX2-only AMD EPYC (2 cores, TF 2.22, batch 4, milliseconds per call, README "Benchmarks"):
with oneDNN off, Conv2DBackpropFilter of cnv1b (7x7, 32 -> 32 at 160x96) takes 250 ms where a
forward convolution computing the same numbers takes 77; with oneDNN on, that of cnv7b (3x3,
512 -> 512 at 3x2) takes 396 ms against 10; and at 160x96 without oneDNN, Conv2DBackpropInput
of the deep 3x3 layers takes 30-70 ms against 11-19 ms by a forward convolution. Which kernel
wins depends on the shape, the CPU and the oneDNN setting, so it is measured, not guessed.

For a stride-1, SAME, odd square-kernel float32 convolution y = conv(x, w) (every such layer
of both networks) the gradients have two exact forms each:
  dx: 'native' Conv2DBackpropInput, or 'forward': the correlation of dy with w rotated by 180
      degrees and its input/output channels swapped, conv2d(dy, flip(w)^T, SAME);
  dw: 'native' Conv2DBackpropFilter, or 'transposed': a VALID forward convolution with the
      batch and channel axes of x swapped and dy as the filter:
      dw[i, j, c, o] = sum_{n, y, x} xpad[n, y + i, x + j, c] dy[n, y, x, o]
                     = conv2d(xpad^[c, H, W, n], dy^[h, w, n, o], VALID)[c, i, j, o].
Both forms are the same sums in another order (float32 rounding apart: about 1e-6 relative).
The forward pass is unchanged, so inference and export do not depend on the choice.

Convention: NHWC; kernels [kh, kw, in, out] (Keras' and slim's layout).

The plan for each (input shape, kernel shape) is timed once, eagerly, on random tensors of that
shape, when the training step is first traced (about 0.2-0.5 s a shape at 320x192), and kept
in `<cache dir>/conv_backward.json` per machine (CPU model and kind, TensorFlow version,
oneDNN setting, thread count): later runs reuse it. An alternative replaces a native kernel only
when it is at least `MARGIN` faster, so noise does not swap kernels. Mode 'native' (train.py
--conv_backward=native, or VID2DEPTH_CONV_BACKWARD=native) keeps TensorFlow's own gradients
everywhere, as do GPUs, bfloat16, any shape not known when the step is traced, and every call
that no gradient tape records (inference, export, building the layers).
"""

from __future__ import annotations

import json
import os
import platform
import sys
import threading
import time
from typing import Callable, Dict, Optional, Sequence, Tuple

import tensorflow as tf

from vid2depth_indoor import config as config_lib
from vid2depth_indoor import cpu_path

MODES = config_lib.CONV_BACKWARD_MODES
CACHE_ENV = 'VID2DEPTH_CACHE_DIR'
CACHE_FILE = 'conv_backward.json'
# An alternative kernel replaces the native one only when at least this much faster.
MARGIN = 0.9
DX_METHODS = ('native', 'forward')
DW_METHODS = ('native', 'transposed')
Plan = Tuple[str, str]
NATIVE: Plan = ('native', 'native')

_mode = config_lib.TrainConfig.conv_backward  # the environment's default, read once there
_lock = threading.Lock()


def set_mode(mode: str) -> None:
  """'auto': the timed plan; 'native': TensorFlow's own convolution gradients."""
  global _mode
  if mode not in MODES:
    raise ValueError(f'conv_backward={mode!r}: choose one of {", ".join(MODES)}')
  _mode = mode


def get_mode() -> str:
  return _mode


def _flip_swap(w: tf.Tensor) -> tf.Tensor:
  """[kh, kw, in, out] -> the 180-degree rotated kernel with in and out swapped [kh, kw, out, in]."""
  return tf.transpose(tf.reverse(w, [0, 1]), [0, 1, 3, 2])


def input_gradient(dy: tf.Tensor, w: tf.Tensor, x_shape: Sequence[int], method: str) -> tf.Tensor:
  """d loss / d x of y = conv2d(x, w, 1, SAME) -- dy [B, H, W, out], w [k, k, in, out]."""
  if method == 'forward':
    return tf.nn.conv2d(dy, _flip_swap(w), 1, 'SAME')
  return tf.raw_ops.Conv2DBackpropInput(input_sizes=list(x_shape), filter=w, out_backprop=dy,
                                        strides=[1, 1, 1, 1], padding='SAME')


def filter_gradient(x: tf.Tensor, dy: tf.Tensor, w_shape: Sequence[int], method: str) -> tf.Tensor:
  """d loss / d w of y = conv2d(x, w, 1, SAME) -- x [B, H, W, in], dy [B, H, W, out]."""
  if method == 'transposed':
    k = int(w_shape[0])
    before = (k - 1) // 2  # SAME, stride 1, odd k: (k - 1) / 2 zeros on each side.
    padded = tf.pad(x, [[0, 0], [before, k - 1 - before], [before, k - 1 - before], [0, 0]])
    grad = tf.nn.conv2d(tf.transpose(padded, [3, 1, 2, 0]),  # [in, H + k - 1, W + k - 1, B]
                        tf.transpose(dy, [1, 2, 0, 3]),      # [H, W, B, out]
                        1, 'VALID')                          # [in, k, k, out]
    return tf.transpose(grad, [1, 2, 0, 3])                  # [k, k, in, out]
  return tf.raw_ops.Conv2DBackpropFilter(input=x, filter_sizes=list(w_shape), out_backprop=dy,
                                         strides=[1, 1, 1, 1], padding='SAME')


def planned_conv2d(x: tf.Tensor, w: tf.Tensor, plan: Plan) -> tf.Tensor:
  """conv2d(x, w, 1, SAME) whose gradients use `plan` = (dx method, dw method)."""
  x_shape, w_shape = x.shape.as_list(), w.shape.as_list()

  @tf.custom_gradient
  def conv(x, w):
    def grad(dy):
      return (input_gradient(dy, w, x_shape, plan[0]),
              filter_gradient(x, dy, w_shape, plan[1]))
    return tf.nn.conv2d(x, w, 1, 'SAME'), grad

  return conv(x, w)


def eligible(x: tf.Tensor, w: tf.Tensor, strides, padding: str, dilation_rate) -> bool:
  """True for the convolutions the alternatives compute exactly (see the module docstring)."""
  shape, k = x.shape, w.shape
  return (shape.rank == 4 and shape.is_fully_defined() and k.is_fully_defined()
          and x.dtype == tf.float32 and w.dtype == tf.float32
          and tuple(strides) == (1, 1) and str(padding).lower() == 'same'
          and tuple(dilation_rate) == (1, 1) and k[0] == k[1] and k[0] % 2 == 1)


def machine_key(cpuinfo: str = '/proc/cpuinfo', environ=os.environ) -> str:
  """What a plan depends on besides the shapes: the CPU (its model name and its kind, because
  a virtual machine may call an AVX2-only and an AVX-512 EPYC alike, and oneDNN falls back to a
  reference kernel on AVX2 for a shape that it computes fast on AVX-512), a cap on oneDNN's
  instruction set if one is set, TensorFlow's version, the oneDNN setting and the threads."""
  model = (cpu_path.cpuinfo_field(('model name',), cpuinfo) or platform.processor()
           or platform.machine())
  kind = cpu_path.cpu_kind(cpu_path.cpu_flags(cpuinfo))
  isa = environ.get('ONEDNN_MAX_CPU_ISA') or environ.get('DNNL_MAX_CPU_ISA')
  if isa:
    kind += f', oneDNN ISA {isa}'
  threads = len(os.sched_getaffinity(0)) if hasattr(os, 'sched_getaffinity') else os.cpu_count()
  onednn = environ.get('TF_ENABLE_ONEDNN_OPTS', 'default')
  return f'{model} ({kind}) | TF {tf.__version__} | oneDNN {onednn} | {threads} threads'


def default_cache_path() -> str:
  root = os.environ.get(CACHE_ENV) or os.path.join(
      os.environ.get('XDG_CACHE_HOME') or os.path.join(os.path.expanduser('~'), '.cache'),
      'vid2depth_indoor')
  return os.path.join(root, CACHE_FILE)


def time_call(fn: Callable[[], tf.Tensor], repeats: int = 3) -> float:
  """Best of `repeats` wall times of an eager call (after one warm-up), in seconds."""
  fn().numpy()
  best = float('inf')
  for _ in range(repeats):
    start = time.perf_counter()
    fn().numpy()
    best = min(best, time.perf_counter() - start)
  return best


class Planner:
  """Times the gradient kernels of each new shape once and remembers the fastest.

  Args:
    cache_path: the JSON file of plans ({machine key: {shape key: [dx, dw]}}); None: memory only.
    timer: fn(callable) -> seconds (tests inject one); default `time_call`.
    log: where the one-line notices go.
  """

  def __init__(self, cache_path: Optional[str] = None, timer=time_call,
               log: Callable[[str], None] = print):
    self.cache_path = cache_path
    self.timer = timer
    self.log = log
    self.machine = machine_key()
    self.plans: Dict[str, Plan] = {}
    self.timed = 0
    self._loaded = False

  @staticmethod
  def shape_key(x_shape, w_shape) -> str:
    return 'x'.join(map(str, x_shape)) + ' * ' + 'x'.join(map(str, w_shape))

  def _load(self) -> None:
    self._loaded = True
    if not self.cache_path or not os.path.exists(self.cache_path):
      return
    try:
      with open(self.cache_path) as f:
        stored = json.load(f).get(self.machine, {})
      self.plans.update({key: (dx, dw) for key, (dx, dw) in stored.items()
                         if dx in DX_METHODS and dw in DW_METHODS})
    except (OSError, ValueError, TypeError, AttributeError) as e:
      self.log(f'[conv_backward] ignoring the unreadable plan cache {self.cache_path} ({e}); '
               'timing again (delete the file to silence this)')

  def _save(self) -> None:
    if not self.cache_path:
      return
    try:
      os.makedirs(os.path.dirname(self.cache_path) or '.', exist_ok=True)
      try:
        with open(self.cache_path) as f:
          stored = json.load(f)
        if not isinstance(stored, dict):
          stored = {}
      except (OSError, ValueError):
        stored = {}
      stored.setdefault(self.machine, {}).update({k: list(v) for k, v in self.plans.items()})
      tmp = f'{self.cache_path}.{os.getpid()}.tmp'
      with open(tmp, 'w') as f:
        json.dump(stored, f, indent=1, sort_keys=True)
      os.replace(tmp, self.cache_path)
    except OSError as e:  # A read-only home: plans stay in memory for this run.
      self.log(f'[conv_backward] could not write the plan cache {self.cache_path} ({e}); '
               f'set {CACHE_ENV} to a writable folder to keep the plans between runs')

  def _measure(self, x_shape, w_shape) -> Plan:
    with tf.init_scope():  # Eager, also while a tf.function is being traced.
      x = tf.random.normal(x_shape, seed=1)
      w = tf.random.normal(w_shape, seed=2)
      dy = tf.random.normal(list(x_shape[:3]) + [w_shape[3]], seed=3)
      plan = []
      for methods, run in ((DX_METHODS, lambda m: input_gradient(dy, w, x_shape, m)),
                           (DW_METHODS, lambda m: filter_gradient(x, dy, w_shape, m))):
        native = self.timer(lambda: run(methods[0]))
        other = self.timer(lambda: run(methods[1]))
        plan.append(methods[1] if other < MARGIN * native else methods[0])
    return tuple(plan)

  def plan(self, x_shape: Sequence[int], w_shape: Sequence[int]) -> Plan:
    """(dx method, dw method) for conv2d of an x_shape input with a w_shape kernel."""
    key = self.shape_key(x_shape, w_shape)
    with _lock:
      if not self._loaded:
        self._load()
      if key not in self.plans:
        if self.timed == 0:
          self.log('[conv_backward] timing the convolution gradient kernels for this machine\'s '
                   f'new layer shapes (once; kept in {self.cache_path or "memory"})')
        self.timed += 1
        self.plans[key] = self._measure(list(x_shape), list(w_shape))
        self._save()
      return self.plans[key]


_planner: Optional[Planner] = None


def planner() -> Planner:
  """The process's planner (cache at `default_cache_path()`), made on first use."""
  global _planner
  if _planner is None:
    _planner = Planner(default_cache_path(), log=lambda line: print(line, file=sys.stdout,
                                                                     flush=True))
  return _planner


def _recorded(*tensors: tf.Tensor) -> bool:
  """True when a gradient tape records these tensors (a training step being traced or run)."""
  try:
    from tensorflow.python.eager import record  # pylint: disable=g-import-not-at-top
  except ImportError:  # A TensorFlow without the module: plan every eligible call.
    return True
  return bool(record.should_record_backprop(list(tensors)))


def _gpu_present() -> bool:
  return bool(tf.config.list_logical_devices('GPU'))


def conv2d(x: tf.Tensor, w: tf.Tensor, strides, padding: str, dilation_rate,
           fallback: Callable[[], tf.Tensor]) -> tf.Tensor:
  """The convolution with the timed gradient plan where eligible, else `fallback()`."""
  if (_mode != 'auto' or not eligible(x, w, strides, padding, dilation_rate)
      or not _recorded(x, w) or _gpu_present()):
    return fallback()
  plan = planner().plan(x.shape.as_list(), w.shape.as_list())
  if plan == NATIVE:
    return fallback()
  return planned_conv2d(x, w, plan)
