"""networks/conv_backward.py: the alternative convolution gradients, the planner and its cache."""

import json
import os

import numpy as np
import pytest
import tensorflow as tf

from vid2depth_indoor.networks import conv_backward
from vid2depth_indoor.networks import depth_net


def numpy_conv_same(x, w):
  """conv2d(x, w, 1, SAME) for odd square w, by explicit windows -- [B, H, W, out]."""
  k = w.shape[0]
  p = (k - 1) // 2
  xp = np.pad(x, [(0, 0), (p, p), (p, p), (0, 0)])
  b, h, wd, _ = x.shape
  out = np.zeros((b, h, wd, w.shape[3]))
  for i in range(k):
    for j in range(k):
      out += np.einsum('bhwc,co->bhwo', xp[:, i:i + h, j:j + wd, :], w[i, j])
  return out


def numpy_gradients(x, w, dy):
  """d(sum(y * dy))/dx and /dw of y = conv(x, w), by the definition (float64)."""
  k = w.shape[0]
  p = (k - 1) // 2
  xp = np.pad(x, [(0, 0), (p, p), (p, p), (0, 0)])
  b, h, wd, _ = x.shape
  dxp = np.zeros_like(xp)
  dw = np.zeros_like(w)
  for i in range(k):
    for j in range(k):
      dw[i, j] = np.einsum('bhwc,bhwo->co', xp[:, i:i + h, j:j + wd, :], dy)
      dxp[:, i:i + h, j:j + wd, :] += np.einsum('bhwo,co->bhwc', dy, w[i, j])
  return dxp[:, p:p + h, p:p + wd, :], dw


@pytest.mark.parametrize('plan', [('native', 'native'), ('forward', 'native'),
                                  ('native', 'transposed'), ('forward', 'transposed')])
@pytest.mark.parametrize('shape,k', [((2, 5, 7, 3), 3), ((1, 6, 4, 2), 5), ((3, 4, 5, 6), 1),
                                     ((2, 9, 8, 3), 7)])
def test_planned_gradients_equal_the_definition(plan, shape, k):
  rng = np.random.default_rng(k)
  x = rng.normal(size=shape)
  w = rng.normal(size=(k, k, shape[3], 4))
  dy = rng.normal(size=shape[:3] + (4,))
  xt, wt = tf.constant(x, tf.float32), tf.constant(w, tf.float32)
  with tf.GradientTape() as tape:
    tape.watch([xt, wt])
    y = conv_backward.planned_conv2d(xt, wt, plan)
    loss = tf.reduce_sum(y * tf.constant(dy, tf.float32))
  dx, dw = tape.gradient(loss, [xt, wt])
  want_dx, want_dw = numpy_gradients(x, w, dy)
  np.testing.assert_allclose(y.numpy(), numpy_conv_same(x, w), rtol=1e-4, atol=1e-4)
  np.testing.assert_allclose(dx.numpy(), want_dx, rtol=1e-4, atol=1e-4)
  np.testing.assert_allclose(dw.numpy(), want_dw, rtol=1e-4, atol=1e-4)


def test_alternatives_match_tensorflow_at_a_dispnet_shape():
  """icnv3's shape at 160x96: both alternatives within float32 rounding of TF's own kernels."""
  x = tf.random.normal([4, 24, 40, 129], seed=1)
  w = tf.random.normal([3, 3, 129, 64], seed=2) * 0.05
  dy = tf.random.normal([4, 24, 40, 64], seed=3)
  native_dx = conv_backward.input_gradient(dy, w, x.shape, 'native')
  native_dw = conv_backward.filter_gradient(x, dy, w.shape, 'native')
  dx = conv_backward.input_gradient(dy, w, x.shape, 'forward')
  dw = conv_backward.filter_gradient(x, dy, w.shape, 'transposed')
  for got, want in ((dx, native_dx), (dw, native_dw)):
    scale = float(tf.reduce_max(tf.abs(want)))
    assert float(tf.reduce_max(tf.abs(got - want))) < 2e-5 * scale


def fake_timer(times):
  """A timer returning `times` in order: (dx native, dx other, dw native, dw other) per shape."""
  it = iter(times)

  def timer(fn):
    return next(it)
  return timer


def test_planner_takes_an_alternative_only_when_clearly_faster(tmp_path):
  lines = []
  planner = conv_backward.Planner(str(tmp_path / 'plans.json'),
                                  timer=fake_timer([1.0, 0.5, 1.0, 0.95, 1.0, 1.2, 1.0, 0.2]),
                                  log=lines.append)
  assert planner.plan([1, 4, 4, 2], [3, 3, 2, 2]) == ('forward', 'native')  # 0.95: inside margin
  assert planner.plan([1, 4, 4, 2], [3, 3, 2, 2]) == ('forward', 'native')  # cached: not timed
  assert planner.plan([1, 4, 6, 2], [3, 3, 2, 2]) == ('native', 'transposed')
  assert len(lines) == 1 and 'timing' in lines[0]
  # A new planner (a later run) reads the plans back without timing anything.
  def no_timer(fn):
    raise AssertionError('timed a cached shape')
  again = conv_backward.Planner(str(tmp_path / 'plans.json'), timer=no_timer, log=lines.append)
  assert again.plan([1, 4, 6, 2], [3, 3, 2, 2]) == ('native', 'transposed')
  stored = json.loads((tmp_path / 'plans.json').read_text())
  assert list(stored) == [conv_backward.machine_key()]
  assert stored[conv_backward.machine_key()]['1x4x4x2 * 3x3x2x2'] == ['forward', 'native']


def test_planner_ignores_other_machines_and_a_corrupt_cache(tmp_path):
  path = tmp_path / 'plans.json'
  path.write_text(json.dumps({'another CPU | TF 0 | oneDNN 1 | 64 threads':
                              {'1x4x4x2 * 3x3x2x2': ['forward', 'transposed']}}))
  planner = conv_backward.Planner(str(path), timer=fake_timer([1.0, 1.0, 1.0, 1.0]),
                                  log=lambda line: None)
  assert planner.plan([1, 4, 4, 2], [3, 3, 2, 2]) == conv_backward.NATIVE
  stored = json.loads(path.read_text())
  assert len(stored) == 2  # the other machine's plans are kept
  path.write_text('{not json')
  lines = []
  planner = conv_backward.Planner(str(path), timer=fake_timer([1.0, 0.1, 1.0, 1.0]),
                                  log=lines.append)
  assert planner.plan([1, 4, 4, 2], [3, 3, 2, 2]) == ('forward', 'native')
  assert 'unreadable plan cache' in lines[0] and str(path) in lines[0]
  assert json.loads(path.read_text())  # rewritten readable


def test_machine_key_tells_cpu_kinds_with_one_model_name_apart(tmp_path):
  # KVM guests name an AVX2-only and an AVX-512 EPYC alike ("AMD EPYC"); a plan timed on one
  # (where oneDNN computes cnv7b's filter gradient fast) must not be reused on the other (where
  # it falls back to its reference kernel, 0.3 s a call).
  def cpuinfo(name, flags):
    path = tmp_path / name
    path.write_text(f'processor\t: 0\nmodel name\t: AMD EPYC\nflags\t\t: {flags}\n')
    return str(path)
  avx2 = cpuinfo('avx2', 'fpu sse2 avx avx2 fma')
  bf16 = cpuinfo('bf16', 'fpu sse2 avx avx2 fma avx512f avx512_vnni avx512_bf16')
  keys = {conv_backward.machine_key(avx2, {}), conv_backward.machine_key(bf16, {}),
          conv_backward.machine_key(bf16, {'ONEDNN_MAX_CPU_ISA': 'AVX2'}),
          conv_backward.machine_key(bf16, {'TF_ENABLE_ONEDNN_OPTS': '1'})}
  assert len(keys) == 4
  assert conv_backward.machine_key(avx2, {}).startswith('AMD EPYC (AVX2) | TF ')
  assert '(AVX-512 BF16, oneDNN ISA AVX2)' in conv_backward.machine_key(
      bf16, {'ONEDNN_MAX_CPU_ISA': 'AVX2'})
  assert conv_backward.machine_key(avx2, {}) == conv_backward.machine_key(avx2, {})


def test_real_timing_returns_a_valid_plan(tmp_path):
  planner = conv_backward.Planner(None, log=lambda line: None)
  dx, dw = planner.plan([2, 8, 8, 4], [3, 3, 4, 8])
  assert dx in conv_backward.DX_METHODS and dw in conv_backward.DW_METHODS


@pytest.fixture
def forced_alternatives(monkeypatch, tmp_path):
  """The process planner replaced by one that always picks both alternatives; mode auto."""
  before = conv_backward.get_mode()
  conv_backward.set_mode('auto')
  monkeypatch.setattr(conv_backward, '_planner', conv_backward.Planner(
      None, timer=lambda fn, it=iter(range(10**6)): 1.0 if next(it) % 2 == 0 else 0.1,
      log=lambda line: None))
  yield conv_backward._planner
  conv_backward.set_mode(before)


def test_dispatch(forced_alternatives):
  x = tf.random.normal([1, 6, 6, 2])
  w = tf.random.normal([3, 3, 2, 3])
  fallback_calls = []

  def fallback():
    fallback_calls.append(1)
    return tf.nn.conv2d(x, w, 1, 'SAME')

  conv_backward.conv2d(x, w, (1, 1), 'same', (1, 1), fallback)  # no tape: TF's own op
  assert len(fallback_calls) == 1 and not forced_alternatives.plans
  with tf.GradientTape() as tape:
    tape.watch(w)
    conv_backward.conv2d(x, w, (1, 1), 'same', (1, 1), fallback)  # planned
    assert len(fallback_calls) == 1 and len(forced_alternatives.plans) == 1
    conv_backward.conv2d(x, w, (2, 2), 'same', (1, 1), fallback)  # stride 2: TF's own
    conv_backward.conv2d(tf.cast(x, tf.bfloat16), tf.cast(w, tf.bfloat16), (1, 1), 'same',
                         (1, 1), fallback)  # bfloat16: TF's own
    assert len(fallback_calls) == 3
    conv_backward.set_mode('native')
    conv_backward.conv2d(x, w, (1, 1), 'same', (1, 1), fallback)
    assert len(fallback_calls) == 4
  with pytest.raises(ValueError, match='conv_backward=.fast.: choose one of auto, native'):
    conv_backward.set_mode('fast')


def depth_gradients(image, net, mode):
  conv_backward.set_mode(mode)  # forced_alternatives restores the mode afterwards

  @tf.function
  def grads():
    with tf.GradientTape() as tape:
      loss = sum(tf.reduce_mean(tf.square(d - 1.0)) for d in net(image, training=True))
    return tape.gradient(loss, net.trainable_variables)
  return [g.numpy() for g in grads()]


def test_depth_net_gradients_with_every_alternative_equal_native(forced_alternatives):
  net = depth_net.DepthNet()
  image = tf.random.uniform([2, 32, 64, 3], seed=4)
  net(image)
  native = depth_gradients(image, net, 'native')
  assert not forced_alternatives.plans
  planned = depth_gradients(image, net, 'auto')
  assert len(forced_alternatives.plans) >= 10  # every stride-1 layer shape of DispNet
  for got, want in zip(planned, native):
    np.testing.assert_allclose(got, want, rtol=1e-3, atol=1e-5 * np.abs(want).max())


def test_default_cache_path_follows_the_environment(monkeypatch, tmp_path):
  monkeypatch.setenv(conv_backward.CACHE_ENV, str(tmp_path))
  assert conv_backward.default_cache_path() == os.path.join(str(tmp_path),
                                                            conv_backward.CACHE_FILE)
  monkeypatch.delenv(conv_backward.CACHE_ENV)
  monkeypatch.setenv('XDG_CACHE_HOME', str(tmp_path / 'xdg'))
  assert conv_backward.default_cache_path().startswith(str(tmp_path / 'xdg'))


def test_flag_default_follows_the_environment_and_bad_values_are_one_line():
  import subprocess
  import sys
  from tests.conftest import REPO_ROOT
  from vid2depth_indoor import config as config_lib
  script = ('from vid2depth_indoor import config; print(config.TrainConfig().conv_backward)')
  for value in ('auto', 'native'):
    out = subprocess.run([sys.executable, '-c', script], capture_output=True, text=True,
                         cwd=REPO_ROOT, env=dict(os.environ, VID2DEPTH_CONV_BACKWARD=value))
    assert out.stdout.strip() == value, out.stderr
  with pytest.raises(config_lib.ConfigError, match="conv_backward='fast'"):
    config_lib.TrainConfig(conv_backward='fast')
