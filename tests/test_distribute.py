"""tf.distribute training: the config and TF_CONFIG checks, a mirrored step against a single-device
reference, the NaN guard under a strategy, and train.py mirrored (2 logical CPU devices) and
multi-worker (2 processes on 127.0.0.1) runs whose checkpoints single-device code loads.

Logical CPU devices can only be made before TensorFlow's runtime starts, so every distributed run
is a fresh process; all at 64x32, a few steps.
"""

import json
import os
import socket
import subprocess
import sys
import textwrap

import numpy as np
import pytest
import tensorflow as tf

from tests.conftest import REPO_ROOT
from vid2depth_indoor import checkpoints
from vid2depth_indoor import config as config_lib
from vid2depth_indoor import distribute
from vid2depth_indoor import model as model_lib
from vid2depth_indoor import train_lib

ENV = dict(os.environ, TF_CPP_MIN_LOG_LEVEL='2')
SIZE = ['--img_height=32', '--img_width=64', '--batch_size=2']


@pytest.mark.parametrize('cluster,task_type,task_id,chief,name', [
    ({'worker': ['a:1', 'b:2']}, 'worker', 0, True, 'the chief (worker 0)'),
    ({'worker': ['a:1', 'b:2']}, 'worker', 1, False, 'the chief (worker 0)'),
    ({'chief': ['c:0'], 'worker': ['a:1']}, 'worker', 0, False, 'the chief task'),
    ({'chief': ['c:0'], 'worker': ['a:1']}, 'chief', 0, True, 'the chief task'),
])
def test_the_writing_task_follows_tf_config(cluster, task_type, task_id, chief, name):
  resolver = tf.distribute.cluster_resolver.SimpleClusterResolver(
      tf.train.ClusterSpec(cluster), task_type=task_type, task_id=task_id)
  strategy = type('Strategy', (), {'cluster_resolver': resolver})()
  assert distribute.is_chief(strategy) == chief
  assert distribute.chief_name(strategy) == name


def test_config_rejects_unknown_strategy_and_cpu_replicas_without_mirrored():
  with pytest.raises(config_lib.ConfigError, match="distribution_strategy='tpu' is not one of"):
    config_lib.TrainConfig(distribution_strategy='tpu')
  with pytest.raises(config_lib.ConfigError, match='cpu_replicas=2 needs '
                     '--distribution_strategy=mirrored'):
    config_lib.TrainConfig(cpu_replicas=2)
  assert config_lib.TrainConfig(distribution_strategy='mirrored', cpu_replicas=2).cpu_replicas == 2


@pytest.mark.parametrize('tf_config, message', [
    (None, 'TF_CONFIG, which is not set'),
    ('{"cluster": ', 'TF_CONFIG is not valid JSON'),
    ('{"cluster": {}, "task": {"type": "worker", "index": 0}}', 'no cluster.worker list'),
    ('{"cluster": {"worker": ["a:1", "b:2"]}, "task": {"type": "worker", "index": 2}}',
     '0 <= i < 2'),
    ('{"cluster": {"worker": ["a:1"]}, "task": {"type": "ps", "index": 0}}', 'give {"type"'),
])
def test_tf_config_errors_name_the_problem(tf_config, message):
  environ = {} if tf_config is None else {'TF_CONFIG': tf_config}
  with pytest.raises(distribute.DistributionError, match=message.replace('(', r'\(')):
    distribute.read_tf_config(environ)
  good = '{"cluster": {"worker": ["a:1", "b:2"]}, "task": {"type": "worker", "index": 1}}'
  assert distribute.read_tf_config({'TF_CONFIG': good})['task']['index'] == 1


_STEP_SCRIPT = textwrap.dedent('''
    import json, sys
    import numpy as np, tensorflow as tf, keras
    tf.config.set_logical_device_configuration(
        tf.config.list_physical_devices('CPU')[0], [tf.config.LogicalDeviceConfiguration()] * 2)
    from vid2depth_indoor import checkpoints, config as config_lib, distribute
    from vid2depth_indoor.data import reader
    from vid2depth_indoor.networks import conv_backward
    conv_backward.set_mode('auto')  # the timed conv gradients under the strategy, both sides
    data = config_lib.DataConfig(data_dir=sys.argv[1], img_height=32, img_width=64, batch_size=2)
    exp = config_lib.ExperimentConfig(data=data, train=config_lib.TrainConfig(
        distribution_strategy='mirrored', cpu_replicas=2))
    strategy = distribute.make_strategy(exp.train)
    assert strategy.num_replicas_in_sync == 2
    tf.random.set_seed(1)
    with strategy.scope():
      mirrored = checkpoints.build_model(exp)
      mirrored.compile(optimizer=keras.optimizers.SGD(0.5))
      mirrored.optimizer.build(mirrored.trainable_variables)
    single = checkpoints.build_model(exp)
    single.set_weights(mirrored.get_weights())
    batch = next(iter(reader.make_dataset(config_lib.replace(data, batch_size=4), training=False)))
    halves = [{k: v[2 * i:2 * i + 2] for k, v in batch.items()} for i in range(2)]
    def per_replica(parts):
      return strategy.experimental_distribute_values_from_function(
          lambda ctx: parts[ctx.replica_id_in_sync_group])
    step = distribute.make_train_step(mirrored, strategy)
    before = [v.numpy() for v in mirrored.trainable_variables]
    # The reference: plain SGD on the mean of the two half-batch gradients, on one device.
    references = [single.compute_gradients(h) for h in halves]
    expected = [w - 0.5 * (a + b).numpy() / 2 for w, a, b in
                zip(before, references[0][3], references[1][3])]
    terms, _, _, finite = step(per_replica(halves))
    out = {'total': float(terms['total']),
           'expected_total': float(references[0][0]['total'] + references[1][0]['total']) / 2,
           'finite': bool(np.all(finite.numpy()))}
    out['max_weight_error'] = max(float(np.max(np.abs(v.numpy() - e)))
                                  for v, e in zip(mirrored.trainable_variables, expected))
    out['max_update'] = max(float(np.max(np.abs(v.numpy() - w)))
                            for v, w in zip(mirrored.trainable_variables, before))
    moving = [v for v in mirrored.variables if 'moving_mean' in v.path]
    out['moving_copies_differ'] = max(
        float(np.max(np.abs(a.numpy() - b.numpy())))
        for a, b in (strategy.experimental_local_results(v.value) for v in moving))
    out['moving_changed'] = max(float(np.max(np.abs(v.numpy()))) for v in moving)
    # The NaN guard: one replica's batch holds a NaN: no replica updates anything.
    now = [v.numpy() for v in mirrored.trainable_variables]
    poisoned = dict(halves[1], image_stack=tf.tensor_scatter_nd_update(
        halves[1]['image_stack'], [[0, 0, 0, 0]], [float('nan')]))
    terms, _, _, finite = step(per_replica([halves[0], poisoned]))
    out['nan_total'] = float(terms['total'])
    out['nan_finite'] = bool(np.all(finite.numpy()))
    out['nan_changed'] = max(float(np.max(np.abs(v.numpy() - w)))
                             for v, w in zip(mirrored.trainable_variables, now))
    print('RESULT ' + json.dumps(out))
''')


def test_mirrored_step_is_the_mean_gradient_step_and_the_nan_guard_holds(synthetic_data_dir):
  proc = subprocess.run([sys.executable, '-c', _STEP_SCRIPT, str(synthetic_data_dir)],
                        capture_output=True, text=True, timeout=600, env=ENV, cwd=REPO_ROOT)
  lines = [ln for ln in proc.stdout.splitlines() if ln.startswith('RESULT ')]
  assert proc.returncode == 0 and lines, proc.stderr[-3000:]
  out = json.loads(lines[0][len('RESULT '):])
  # Each replica's half batch, gradients averaged (not summed) over the replicas: the step equals
  # SGD on the mean of the two single-device half-batch gradients.
  assert out['finite']
  assert out['total'] == pytest.approx(out['expected_total'], rel=1e-5)
  assert out['max_update'] > 1e-4
  assert out['max_weight_error'] < 1e-5 * max(1.0, out['max_update']), out
  # The moving averages take the replicas' mean statistics: both copies stay identical.
  assert out['moving_changed'] > 0
  assert out['moving_copies_differ'] == 0.0
  # A NaN in one replica's batch: the step reports it and no replica applied anything.
  assert not np.isfinite(out['nan_total'])
  assert not out['nan_finite']
  assert out['nan_changed'] == 0.0


def _train_cli(*args, env=None, **kwargs):
  cmd = [sys.executable, 'vid2depth_indoor/train.py', *SIZE, '--summary_freq=1', *args]
  return subprocess.Popen(cmd, env=env or ENV, cwd=REPO_ROOT, stdout=subprocess.PIPE,
                          stderr=subprocess.STDOUT, text=True, **kwargs)


def _loss_lines(output):
  """'step N/M | loss ...' of each progress line, without the speed and ETA fields (the first
  step's line has neither: its speed is not measured yet)."""
  return ['|'.join(f for f in ln.split('|') if 'steps/s' not in f and 'ETA' not in f)
          for ln in output.splitlines() if ln.startswith('step ')]


def test_mirrored_training_validates_and_its_checkpoint_resumes_on_one_device(
    synthetic_data_dir, tmp_path):
  run_dir = tmp_path / 'run'
  proc = _train_cli(f'--data_dir={synthetic_data_dir}', f'--checkpoint_dir={run_dir}',
                    '--distribution_strategy=mirrored', '--cpu_replicas=2', '--train_steps=2',
                    f'--val_list={synthetic_data_dir}/test.txt', '--val_freq=2',
                    '--val_max_frames=4')
  output = proc.communicate(timeout=600)[0]
  assert proc.returncode == 0, output[-3000:]
  assert 'batch 2 per replica x 2 replicas (mirrored: ' in output
  assert '(3 steps/epoch' in output  # 13 snippets, 4 per step.
  assert any(ln.startswith('val step 2 | AbsRel ') for ln in output.splitlines()), output
  assert tf.train.latest_checkpoint(str(run_dir)).endswith('model-2')
  assert tf.train.latest_checkpoint(str(run_dir / 'best'))
  # matplotlib was hidden while TensorFlow loaded (startup.py) and draws the curve afterwards.
  assert (run_dir / 'learning_curve.png').read_bytes()[:4] == b'\x89PNG'
  assert ' I1' not in output and '\nI1' not in output  # TensorFlow's INFO lines stay quiet.
  # The checkpoint is an ordinary one. Single-device code restores all of it for a resume: the
  # step, the weights, Adam's moments and its step count, tensor for tensor (a restored run then
  # goes on as test_train.py's resume tests show, without a second train-step trace here).
  path = tf.train.latest_checkpoint(str(run_dir))
  experiment = config_lib.load_config(str(run_dir))
  model = train_lib.build_model(experiment)
  optimizer = model_lib.make_optimizer(experiment.train)
  optimizer.build(model.trainable_variables)
  step = tf.Variable(0, dtype=tf.int64)
  checkpoint = train_lib.make_checkpoint(model, optimizer, step)
  train_lib.restore_for_resume(checkpoint, model, path, log=pytest.fail)  # No note: all there.
  assert int(step.numpy()) == 2 and int(optimizer.iterations.numpy()) == 2
  stored = tf.train.load_checkpoint(path)
  again = tf.train.load_checkpoint(checkpoint.write(str(tmp_path / 'again')))
  # The run's config is stored beside the weights (and not restored into: a resumed run stores
  # its own).
  assert config_lib.ExperimentConfig.from_dict(checkpoints.stored_config(path)) == experiment
  keys = [k for k in stored.get_variable_to_shape_map() if k.endswith('VARIABLE_VALUE')
          and not k.startswith(checkpoints.CONFIG_ATTRIBUTE + '/')]
  assert sum(k.startswith('optimizer/') for k in keys) >= 2 * len(model.trainable_variables)
  for key in keys:
    np.testing.assert_array_equal(again.get_tensor(key), stored.get_tensor(key), err_msg=key)
  # Export's loader reads it.
  model, _, path = checkpoints.load_trained_model(str(run_dir))
  assert path.endswith('model-2')
  depth = model.predict_depth(tf.zeros([1, 32, 64, 3]))
  assert depth.shape == (1, 32, 64, 1) and np.isfinite(depth.numpy()).all()


def _free_ports(count):
  sockets = [socket.socket() for _ in range(count)]
  for s in sockets:
    s.bind(('127.0.0.1', 0))
  ports = [s.getsockname()[1] for s in sockets]
  for s in sockets:
    s.close()
  return ports


def test_multi_worker_training_on_two_processes(synthetic_data_dir, tmp_path):
  run_dir = tmp_path / 'run'
  workers = [f'127.0.0.1:{p}' for p in _free_ports(2)]
  scratch = tmp_path / 'tmp'
  scratch.mkdir()
  procs = []
  for index in range(2):
    tf_config = json.dumps({'cluster': {'worker': workers},
                            'task': {'type': 'worker', 'index': index}})
    procs.append(_train_cli(f'--data_dir={synthetic_data_dir}', f'--checkpoint_dir={run_dir}',
                            '--distribution_strategy=multi_worker_mirrored', '--train_steps=2',
                            env=dict(ENV, TF_CONFIG=tf_config, TMPDIR=str(scratch))))
  outputs = []
  try:
    outputs = [p.communicate(timeout=600)[0] for p in procs]
  finally:
    for p in procs:
      p.kill()
  for p, output in zip(procs, outputs):
    assert p.returncode == 0, output[-3000:]
  assert 'x 2 replicas (multi_worker_mirrored, worker 0 (chief): ' in outputs[0]
  assert 'x 2 replicas (multi_worker_mirrored, worker 1: ' in outputs[1]
  # One synchronous model: both workers report the same (replica-mean) losses at every step.
  assert _loss_lines(outputs[0]) == _loss_lines(outputs[1]) and len(_loss_lines(outputs[0])) == 2
  assert 'the chief (worker 0) writes the checkpoints' in outputs[1]
  assert not list(scratch.iterdir())  # The non-chief's private checkpoint folder is gone.
  model, _, path = checkpoints.load_trained_model(str(run_dir))
  assert path.endswith('model-2')
  assert np.isfinite(model.predict_depth(tf.zeros([1, 32, 64, 3])).numpy()).all()


def test_bench_distribute_prints_the_table():
  proc = subprocess.run([sys.executable, 'scripts/bench_distribute.py', '--height=32',
                         '--width=64', '--batch_size=2', '--replicas=2', '--steps=1'],
                        capture_output=True, text=True, timeout=600, env=ENV, cwd=REPO_ROOT)
  assert proc.returncode == 0, proc.stderr[-3000:]
  lines = proc.stdout.splitlines()
  assert lines[0].startswith('[bench_distribute] CPU: ')
  rows = [ln for ln in lines if ln.startswith('| default (one device) | 1 | 2 |')
          or ln.startswith('| mirrored, 2 replicas | 2 | 1 |')]
  assert len(rows) == 2, proc.stdout
  assert rows[0].split('|')[6].strip() == '1.00x'
