"""Trains vid2depth_indoor: the paper's loss (default) or vid2depth's own (--loss_mode=vid2depth).

  python vid2depth_indoor/train.py --flagfile=vid2depth_indoor/flagfiles/tum_paper.flags \
      --data_dir=<gen_data output> --checkpoint_dir=<where checkpoints go>

Flags keep vid2depth's names; defaults come from vid2depth_indoor/config.py (INTERFACES.md).
Rerunning with the same --checkpoint_dir resumes from its latest checkpoint. Ctrl-C and SIGTERM
(kill, Slurm, docker stop) stop after the current step and save a checkpoint first (a second one
stops at once). A NaN/Inf loss term or gradient stops the run
before the update is applied, and no checkpoint with a NaN/Inf variable is ever saved; the error
names the last finite checkpoint.
"""

import os
import signal
import sys

if __package__ in (None, ''):
  # `python vid2depth_indoor/train.py`: make the repository root importable, not this folder.
  sys.path[0] = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))

from absl import app
from absl import flags
from absl import logging as absl_logging

from vid2depth_indoor import app_flags
from vid2depth_indoor import config as config_lib
from vid2depth_indoor import cpu_path
from vid2depth_indoor import output_dirs
from vid2depth_indoor import run_lock
from vid2depth_indoor import startup
from vid2depth_indoor.data import train_list

FLAGS = flags.FLAGS

_DATA_FIELDS = ('data_dir', 'img_height', 'img_width', 'seq_length', 'batch_size', 'flip_images',
                'augment', 'shuffle_buffer', 'num_parallel_calls')
_MODEL_FIELDS = ('legacy_mode', 'precision', 'disp_scaling', 'batch_norm_decay',
                 'disp_activation')
app_flags.define_flags(config_lib.DataConfig, _DATA_FIELDS)
app_flags.define_flags(config_lib.ModelConfig, _MODEL_FIELDS)
app_flags.define_flags(config_lib.LossConfig)
app_flags.define_flags(config_lib.TrainConfig)


def experiment_from_flags() -> config_lib.ExperimentConfig:
  """The one place where train.py's flags become a config."""
  data = app_flags.section_from_flags(config_lib.DataConfig, _DATA_FIELDS, seed=FLAGS.seed)
  model = app_flags.section_from_flags(config_lib.ModelConfig, _MODEL_FIELDS)
  loss = app_flags.section_from_flags(config_lib.LossConfig)
  train = app_flags.section_from_flags(config_lib.TrainConfig)
  return config_lib.ExperimentConfig(data=data, model=model, loss=loss, train=train)


def saved_model_dir(path: str) -> str:
  """The SavedModel folder that `path` is or lies in (its variables/ prefix), else ''."""
  if not path:
    return ''
  folder = os.path.abspath(path if os.path.isdir(path) else os.path.dirname(path) or '.')
  candidates = [folder]
  if os.path.basename(folder) == 'variables':  # <SavedModel>/variables/variables
    candidates.append(os.path.dirname(folder))
  for candidate in candidates:
    if any(os.path.isfile(os.path.join(candidate, name))
           for name in ('saved_model.pb', 'saved_model.pbtxt')):
      return candidate
  return ''


def lock_checkpoint_dir(experiment: config_lib.ExperimentConfig) -> run_lock.DirectoryLock:
  """Creates --checkpoint_dir and locks it for this run (run_lock.py), or fail()s in one line
  naming the training that holds it. Under multi_worker_mirrored the lock is train_lib's: only
  the chief takes it, and which task is the chief is known once TensorFlow has read TF_CONFIG.
  """
  lock = run_lock.DirectoryLock(experiment.train.checkpoint_dir, '--checkpoint_dir', print)
  if experiment.train.distribution_strategy == 'multi_worker_mirrored':
    return lock
  try:
    output_dirs.make_dir(experiment.train.checkpoint_dir, '--checkpoint_dir')
    lock.acquire()
  except (output_dirs.OutputDirError, run_lock.LockError) as e:
    app_flags.fail(str(e))
  return lock


def _interrupt(signum, frame):  # pylint: disable=unused-argument
  """SIGTERM or Ctrl-C: stop after the current step (train_lib saves, then exit code 130).

  A second signal stops at once (a KeyboardInterrupt wherever the program is; train_lib still
  saves when it can)."""
  from vid2depth_indoor import train_lib  # pylint: disable=import-outside-toplevel
  if train_lib.STOP_REQUESTED.is_set():
    raise KeyboardInterrupt
  train_lib.STOP_REQUESTED.set()
  sys.stderr.write(f'{signal.Signals(signum).name}: stopping after this step and saving a '
                   'checkpoint (send it again to stop at once)\n')
  sys.stderr.flush()


def main(argv):
  app_flags.reject_extra_arguments(argv)
  for name in ('data_dir', 'checkpoint_dir'):
    if not FLAGS[name].value:
      app_flags.fail(f'--{name} is required')
  try:
    experiment = experiment_from_flags()
  except config_lib.ConfigError as e:
    app_flags.fail(str(e))
  try:  # The checkpoints never go over or among the inputs.
    output_dirs.check_distinct([('--checkpoint_dir', experiment.train.checkpoint_dir)],
                               [('--data_dir', experiment.data.data_dir),
                                ('--pretrained_ckpt', experiment.train.pretrained_ckpt),
                                ('--val_list', experiment.train.val_list)])
  except output_dirs.OutputDirError as e:
    app_flags.fail(str(e))
  try:  # A wrong --data_dir or image size before TensorFlow's start-up (seconds).
    train_list.check_start(experiment.data)
  except train_list.DataError as e:
    app_flags.fail(str(e))
  saved_model = saved_model_dir(experiment.train.pretrained_ckpt)
  if saved_model:
    app_flags.fail(f'--pretrained_ckpt={experiment.train.pretrained_ckpt}: {saved_model} is '
                   'an exported SavedModel (export.py), not a training checkpoint; pass the '
                   'training checkpoint folder it was exported from (train.py\'s '
                   '--checkpoint_dir, holding model-<step> files)')
  cpu_path.choose('train', experiment.data.img_height * experiment.data.img_width)
  lock = lock_checkpoint_dir(experiment)  # Before TensorFlow: a second training stops at once.
  startup.import_tensorflow()  # Without Keras' optional scipy and matplotlib.
  if not FLAGS['verbosity'].present:  # TensorFlow's INFO lines (a saver's timings, every
    absl_logging.set_verbosity(absl_logging.WARNING)  # all-reduce under tf.distribute): -v 0.
  # TensorFlow is imported only once the flags are known to be good: --help stays fast.
  from vid2depth_indoor import train_lib  # pylint: disable=import-outside-toplevel
  signal.signal(signal.SIGTERM, _interrupt)  # kill, Slurm, docker stop: save as Ctrl-C does.
  signal.signal(signal.SIGINT, _interrupt)
  try:
    try:
      result = train_lib.train(experiment)  # Nests in `lock` (train_lib takes it otherwise).
    finally:  # Before the exits below, which skip the interpreter's clean-up.
      lock.release()
  except train_lib.TrainingError as e:
    app_flags.fail_at_once(str(e))
  except KeyboardInterrupt:  # train_lib saved (or had nothing to save) before re-raising.
    app_flags.fail_at_once('interrupted; rerun the same command to resume from the saved '
                           'checkpoint', 130)
  print('final losses: ' + ' '.join(f'{k}={v:.4f}' for k, v in result.last_terms.items()))
  if train_lib.DISTRIBUTED_ITERATORS:
    app_flags.exit_at_once(0)


def run():
  app.run(main, argv=app_flags.expand_flagfiles(sys.argv))


if __name__ == '__main__':
  run()
