"""tf.distribute for training: the strategy of --distribution_strategy and the replicated step.

- 'default': TensorFlow's default strategy, one device; the step is exactly Model.train_step.
- 'mirrored': tf.distribute.MirroredStrategy over this machine's GPUs, or, with --cpu_replicas=N,
  over N logical CPU devices (CPU-only runs and the tests).
- 'multi_worker_mirrored': tf.distribute.MultiWorkerMirroredStrategy, one process per machine,
  the cluster read from TF_CONFIG (TF Model Garden's flag name and convention). Worker 0 is the
  chief: it writes config.json, the summaries, validation and the checkpoints that count; the
  other workers save theirs into a private temporary folder that is removed (every worker must
  take part in a save), and resume from the chief's checkpoint directory (so it must be on a
  filesystem every worker reads).

--batch_size is per replica. Each replica normalises with its own batch's statistics (batch norm
per tower, as the original's per-GPU towers would); the moving averages take the replicas' mean
(networks/layers.py), so every copy stays identical. The gradients are those of the mean
objective over the replicas. A step is applied only when every replica's terms and gradients
are finite: the NaN guard decides once, for all of them, in cross-replica context.
"""

from __future__ import annotations

import dataclasses
import json
import os
import shutil
import tempfile
from typing import Callable, Optional

import tensorflow as tf

from vid2depth_indoor import config as config_lib


class DistributionError(ValueError):
  """The strategy cannot be set up (one line: the flag or TF_CONFIG, and the fix)."""


def _split_cpu(replicas: int) -> None:
  """Makes `replicas` logical CPU devices, which must happen before TensorFlow's runtime starts."""
  cpu = tf.config.list_physical_devices('CPU')[0]
  try:
    tf.config.set_logical_device_configuration(
        cpu, [tf.config.LogicalDeviceConfiguration() for _ in range(replicas)])
  except RuntimeError:  # Already initialised: enough devices (made by the caller) will do.
    have = len(tf.config.list_logical_devices('CPU'))
    if have < replicas:
      raise DistributionError(
          f'--cpu_replicas={replicas}: TensorFlow has already started with {have} CPU '
          'device(s), and logical devices can only be made before it does; start a fresh '
          'process (train.py makes them first)') from None


def read_tf_config(environ=None) -> dict:
  """TF_CONFIG as a dict, checked for a worker list and this process's task."""
  environ = os.environ if environ is None else environ
  text = environ.get('TF_CONFIG', '')
  if not text.strip():
    raise DistributionError(
        '--distribution_strategy=multi_worker_mirrored reads the cluster from TF_CONFIG, which '
        'is not set; set it in every worker, e.g. TF_CONFIG=\'{"cluster": {"worker": '
        '["host1:12345", "host2:12345"]}, "task": {"type": "worker", "index": 0}}\'')
  try:
    value = json.loads(text)
  except ValueError as e:
    raise DistributionError(f'TF_CONFIG is not valid JSON ({e}): {text[:80]!r}') from None
  workers = value.get('cluster', {}).get('worker') if isinstance(value, dict) else None
  task = value.get('task', {}) if isinstance(value, dict) else {}
  if not isinstance(workers, list) or not workers:
    raise DistributionError('TF_CONFIG has no cluster.worker list of "host:port" addresses')
  index = task.get('index') if isinstance(task, dict) else None
  if task.get('type') not in ('worker', 'chief') or not isinstance(index, int) or not (
      0 <= index < len(workers) or task.get('type') == 'chief'):
    raise DistributionError(
        f'TF_CONFIG task {task!r}: give {{"type": "worker", "index": i}} with 0 <= i < '
        f'{len(workers)} (this process\'s place in cluster.worker)')
  return value


def make_strategy(train: config_lib.TrainConfig) -> tf.distribute.Strategy:
  """The strategy of train.distribution_strategy; call it before any other TensorFlow op."""
  name = train.distribution_strategy
  if name == 'default':
    return tf.distribute.get_strategy()
  if name == 'mirrored':
    if train.cpu_replicas > 0:
      _split_cpu(train.cpu_replicas)
      devices = [d.name for d in tf.config.list_logical_devices('CPU')[:train.cpu_replicas]]
      return tf.distribute.MirroredStrategy(devices)
    return tf.distribute.MirroredStrategy()
  read_tf_config()
  return tf.distribute.MultiWorkerMirroredStrategy()


_DEFAULT_STRATEGY = tf.distribute.get_strategy()  # Outside any scope: the default singleton.


def is_distributed(strategy: tf.distribute.Strategy) -> bool:
  return strategy is not _DEFAULT_STRATEGY


def task(strategy: tf.distribute.Strategy):
  """(task_type, task_id) of this process; ('worker', 0) outside multi-worker training."""
  resolver = getattr(strategy, 'cluster_resolver', None)
  if resolver is None or not resolver.task_type:
    return 'worker', 0
  return resolver.task_type, int(resolver.task_id or 0)


def is_chief(strategy: tf.distribute.Strategy) -> bool:
  """The task that writes: TF_CONFIG's 'chief' if the cluster has one, else worker 0."""
  task_type, task_id = task(strategy)
  if task_type == 'chief':
    return True
  return task_type == 'worker' and task_id == 0 and not _has_chief_task(strategy)


def _has_chief_task(strategy: tf.distribute.Strategy) -> bool:
  resolver = getattr(strategy, 'cluster_resolver', None)
  return resolver is not None and 'chief' in resolver.cluster_spec().as_dict()


def chief_name(strategy: tf.distribute.Strategy) -> str:
  """How progress lines name the task that writes: 'the chief task' or 'the chief (worker 0)'."""
  return 'the chief task' if _has_chief_task(strategy) else 'the chief (worker 0)'


def describe(strategy: tf.distribute.Strategy, train: config_lib.TrainConfig,
             batch_size: int) -> str:
  """E.g. 'batch 4 per replica x 2 replicas (mirrored: /job:localhost/.../CPU:0, ...)'."""
  if not is_distributed(strategy):
    return f'batch {batch_size}'
  replicas = strategy.num_replicas_in_sync
  devices = ', '.join(getattr(strategy.extended, 'worker_devices', ()))
  where = train.distribution_strategy
  if where == 'multi_worker_mirrored':
    task_type, task_id = task(strategy)
    where += f', {task_type} {task_id}{" (chief)" if is_chief(strategy) else ""}'
  return (f'batch {batch_size} per replica x {replicas} replica{"s" if replicas > 1 else ""} '
          f'({where}: {devices})')


def checkpoint_dir_for(strategy: tf.distribute.Strategy, checkpoint_dir: str) -> str:
  """Where this process saves: the checkpoint directory for the chief, else a private folder."""
  if is_chief(strategy):
    return checkpoint_dir
  _, task_id = task(strategy)
  return tempfile.mkdtemp(prefix=f'vid2depth_worker{task_id}_')


def remove_worker_dir(strategy: tf.distribute.Strategy, directory: str,
                      checkpoint_dir: str) -> None:
  """Removes a non-chief worker's private checkpoint folder (checkpoint_dir_for)."""
  if not is_chief(strategy) and os.path.abspath(directory) != os.path.abspath(checkpoint_dir):
    shutil.rmtree(directory, ignore_errors=True)


def global_data_config(data: config_lib.DataConfig,
                       strategy: tf.distribute.Strategy) -> config_lib.DataConfig:
  """The data config of one step over all replicas (for steps per epoch)."""
  return dataclasses.replace(data, batch_size=data.batch_size * strategy.num_replicas_in_sync)


def distributed_dataset(strategy: tf.distribute.Strategy, data: config_lib.DataConfig,
                        make_dataset: Callable[[config_lib.DataConfig], tf.data.Dataset]):
  """One input pipeline per worker, each of per-replica batches and its own shuffling seed."""

  def dataset_fn(context: tf.distribute.InputContext) -> tf.data.Dataset:
    seed = data.seed + 1000003 * context.input_pipeline_id
    return make_dataset(dataclasses.replace(data, seed=seed))

  # No per-replica prefetch buffer (the pipeline computes its batches ahead itself, see
  # reader.make_dataset): tf.data's PrefetchDataset logs "SEVERE STARVATION" for every batch that
  # waits there more than 10 s for a slow step.
  return strategy.distribute_datasets_from_function(
      dataset_fn, options=tf.distribute.InputOptions(experimental_per_replica_buffer_size=0))


def first_local(strategy: tf.distribute.Strategy, value):
  """The first local replica's part of a per-replica value (for summaries); under the default
  strategy the value itself."""
  return tf.nest.map_structure(lambda v: strategy.experimental_local_results(v)[0], value)


def make_train_step(model, strategy: tf.distribute.Strategy) -> Callable:
  """A tf.function(batch) -> (terms, maps, outputs, gradients_finite), as Model.train_step.

  Under a strategy: compute_gradients on every replica; the NaN guard's verdict is the sum over
  the replicas of each one's non-finite flags (the same on all replicas); the update runs in a
  cond in cross-replica context (a cond around Keras' all-reduce inside a replica is not
  supported); the terms are the replicas' means, the maps and outputs the first replica's.
  """
  if not is_distributed(strategy):
    return tf.function(model.train_step, autograph=False)
  replicas = strategy.num_replicas_in_sync
  variables = model.trainable_variables

  def replica_step(batch):
    terms, maps, outputs, gradients, gradients_finite, terms_finite = model.compute_gradients(
        batch, num_replicas=replicas)
    flags = tf.concat([gradients_finite, [terms_finite]], axis=0)
    return terms, maps, outputs, gradients, tf.cast(tf.logical_not(flags), tf.int32)

  def apply(gradients):
    model.optimizer.apply(gradients, variables)

  @tf.function(autograph=False)
  def step(batch):
    terms, maps, outputs, gradients, bad = strategy.run(replica_step, args=(batch,))
    bad = strategy.reduce(tf.distribute.ReduceOp.SUM, bad, axis=None)
    finite = tf.equal(bad, 0)

    def run_apply():
      strategy.run(apply, args=(gradients,))
      return tf.constant(True)

    tf.cond(tf.reduce_all(finite), run_apply, lambda: tf.constant(False))
    terms = {k: strategy.reduce(tf.distribute.ReduceOp.MEAN, v, axis=None)
             for k, v in terms.items()}
    return terms, first_local(strategy, maps), first_local(strategy, outputs), finite[:-1]

  return step
