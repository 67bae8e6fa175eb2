"""model.FusedAdam: TensorFlow's fused ApplyAdam inside Keras' Adam, against a numpy reference."""

import subprocess
import sys
import textwrap

import keras
import numpy as np
import pytest
import tensorflow as tf

from tests.conftest import REPO_ROOT
from vid2depth_indoor import config as config_lib
from vid2depth_indoor import model as model_lib

SHAPES = [(3, 4), (5,)]


def _problem(steps=3, seed=0):
  rng = np.random.default_rng(seed)
  weights = [rng.standard_normal(s).astype(np.float32) for s in SHAPES]
  grads = [[rng.standard_normal(s).astype(np.float32) for s in SHAPES] for _ in range(steps)]
  return weights, grads


def _tf1_adam(weights, grads, lr, b1, b2, eps):
  """TF1's AdamOptimizer (ApplyAdam), the original vid2depth's update, in float64 arithmetic on
  the float32 hyper-parameters that a float32 kernel sees (1 - float32(0.999) is 1.00005e-3)."""
  lr, b1, b2, eps = (float(np.float32(x)) for x in (lr, b1, b2, eps))
  w = [x.astype(np.float64) for x in weights]
  m = [np.zeros_like(x) for x in w]
  v = [np.zeros_like(x) for x in w]
  for t, step_grads in enumerate(grads, start=1):
    lr_t = lr * np.sqrt(1 - b2**t) / (1 - b1**t)
    for i, g in enumerate(step_grads):
      m[i] = b1 * m[i] + (1 - b1) * g
      v[i] = b2 * v[i] + (1 - b2) * g * g
      w[i] = w[i] - lr_t * m[i] / (np.sqrt(v[i]) + eps)
  return w, m, v


def _run(optimizer, weights, grads):
  variables = [tf.Variable(w) for w in weights]
  optimizer.build(variables)
  apply = tf.function(lambda g: optimizer.apply(g, variables))
  for step_grads in grads:
    apply([tf.constant(g) for g in step_grads])
  return variables, apply


def test_fused_adam_is_tf1_adam():
  train = config_lib.TrainConfig(learning_rate=0.01)
  weights, grads = _problem()
  optimizer = model_lib.make_optimizer(train)
  assert isinstance(optimizer, model_lib.FusedAdam)
  variables, _ = _run(optimizer, weights, grads)
  w, m, v = _tf1_adam(weights, grads, 0.01, train.beta1, train.beta2, train.adam_epsilon)
  for i, variable in enumerate(variables):
    moved = np.abs(w[i] - weights[i]).max()
    assert moved > 0.02  # three steps of about lr each
    np.testing.assert_allclose(variable.numpy(), w[i], rtol=0, atol=1e-6 * moved + 1e-7)
    np.testing.assert_allclose(optimizer._momentums[i].numpy(), m[i], rtol=1e-6, atol=1e-9)  # pylint: disable=protected-access
    np.testing.assert_allclose(optimizer._velocities[i].numpy(), v[i], rtol=1e-6, atol=1e-12)  # pylint: disable=protected-access
  assert int(optimizer.iterations.numpy()) == 3


def test_fused_adam_matches_keras_adam_variables_and_updates():
  train = config_lib.TrainConfig(learning_rate=2e-4)
  weights, grads = _problem(seed=1)
  fused = model_lib.make_optimizer(train)
  keras_adam = keras.optimizers.Adam(2e-4, beta_1=train.beta1, beta_2=train.beta2,
                                     epsilon=train.adam_epsilon)
  fused_vars, apply = _run(fused, weights, grads)
  keras_vars, _ = _run(keras_adam, weights, grads)
  for a, b, w in zip(fused_vars, keras_vars, weights):
    moved = np.abs(b.numpy() - w).max()
    np.testing.assert_allclose(a.numpy(), b.numpy(), rtol=0, atol=1e-4 * moved)
  # The same optimizer variables (checkpoints are interchangeable with Keras Adam's).
  assert [v.path for v in fused.variables] == [v.path for v in keras_adam.variables]
  # One fused kernel per variable, none of Keras' element-wise updates.
  graph = apply.get_concrete_function([tf.TensorSpec(s, tf.float32) for s in SHAPES]).graph
  types = [op.type for op in graph.get_operations()]
  assert types.count('ResourceApplyAdam') == len(SHAPES)
  assert 'AssignSubVariableOp' not in types and 'Sqrt' not in types


def test_amsgrad_keeps_keras_update():
  weights, grads = _problem(steps=2, seed=2)
  fused = model_lib.FusedAdam(0.01, amsgrad=True)
  reference = keras.optimizers.Adam(0.01, amsgrad=True)
  for a, b in zip(_run(fused, weights, grads)[0], _run(reference, weights, grads)[0]):
    np.testing.assert_array_equal(a.numpy(), b.numpy())


_MIRRORED = textwrap.dedent('''
    import numpy as np, tensorflow as tf
    tf.config.set_logical_device_configuration(
        tf.config.list_physical_devices('CPU')[0], [tf.config.LogicalDeviceConfiguration()] * 2)
    from vid2depth_indoor import config as config_lib, model as model_lib
    rng = np.random.default_rng(3)
    weights = [rng.standard_normal(s).astype(np.float32) for s in [(3, 4), (5,)]]
    grads = [[rng.standard_normal(w.shape).astype(np.float32) for w in weights] for _ in range(3)]
    def run(strategy):
      with strategy.scope():
        variables = [tf.Variable(w) for w in weights]
        optimizer = model_lib.make_optimizer(config_lib.TrainConfig(learning_rate=0.01))
        optimizer.build(variables)
      n = strategy.num_replicas_in_sync
      for step_grads in grads:
        # Each replica holds half the gradient: Keras all-reduces with SUM.
        tf.function(lambda: strategy.run(lambda: optimizer.apply(
            [tf.constant(g) / n for g in step_grads], variables)))()
      return [strategy.experimental_local_results(v) for v in variables]
    single = run(tf.distribute.get_strategy())
    mirrored = run(tf.distribute.MirroredStrategy(['/cpu:0', '/cpu:1']))
    print('COPIES', sum(len(m) for m in mirrored))
    print('DIFF', max(float(np.max(np.abs(c.numpy() - s[0].numpy())))
                      for s, m in zip(single, mirrored) for c in m))
''')


def test_fused_adam_under_mirrored_strategy_equals_one_device():
  proc = subprocess.run([sys.executable, '-c', _MIRRORED], capture_output=True, text=True,
                        timeout=300, cwd=REPO_ROOT)
  assert proc.returncode == 0, proc.stderr[-3000:]
  values = dict(line.split() for line in proc.stdout.splitlines()
                if line.startswith(('COPIES', 'DIFF')))
  assert values == {'COPIES': '4', 'DIFF': '0.0'}, proc.stdout
