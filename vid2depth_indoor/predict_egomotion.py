"""Writes a SavedModel's ego-motion on a TUM-layout sequence, for evaluate.py's ego-motion table.

  python vid2depth_indoor/predict_egomotion.py --model_dir=<SavedModel> \
      --dataset_dir=<TUM sequence (rgb.txt)> --output_dir=<folder> [--sample_every=5] \
      [--batch_size=4] [--overwrite]

With k = --sample_every (the training stride: gen_data's training snippets are S consecutive
training frames, k source frames apart) and S the model's seq_length, the snippet starting at
frame i (rgb.txt order) is frames i, i+k, ..., i+(S-1)k, for EVERY i where those frames exist,
not only the multiples of k: N frames give N - (S-1)k snippets. Frames are decoded and resized
as gen_data does (format.read_image, format.resize_image) to the model's size. Snippets with an
undecodable frame are skipped (one warning, counted). The format, the frame indexing and the
loading are vid2depth_indoor/evaluation/egomotion_predictions.py's.

The model is a SavedModel from export.py (its `egomotion` signature, image_stack uint8
[B, H, W, 3S] -> egomotion float32 [B, S-1, 6]); its size and seq_length come from its config
asset (a SavedModel without one needs --img_height/--img_width and takes S from --seq_length,
else its signature's channels / 3, else 3). A model trained on flipped frames is fed the frames
as they are: mirroring its motion back is evaluate.py's job (--flipped_egomotion).

Output in --output_dir: `<rgb timestamp of frame i>.npy`, float32 [S-1, 6] (vid2depth's
vectors: row j maps camera j+1 into camera j), and egomotion.json (sample_every, seq_length,
dataset_dir, model, counts; written first with "complete": false), from which evaluate.py takes
the stride. Evaluate with
  python vid2depth_indoor/evaluate.py --dataset_dir=<same sequence> \
      --egomotion_predictions=ours=<output_dir> [--flipped_egomotion=ours]"""

import os
import sys

if __package__ in (None, ''):
  # `python vid2depth_indoor/predict_egomotion.py`: make the repository root importable.
  sys.path[0] = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))

from absl import app
from absl import flags
from absl import logging

from vid2depth_indoor import app_flags
from vid2depth_indoor import config as config_lib
from vid2depth_indoor import output_dirs
from vid2depth_indoor import startup
from vid2depth_indoor.evaluation import egomotion_predictions as ego_io

FLAGS = flags.FLAGS

flags.DEFINE_string('model_dir', '', 'SavedModel written by export.py (egomotion signature).')
flags.DEFINE_string('dataset_dir', '', 'TUM-layout sequence folder (rgb.txt, rgb/; '
                    'groundtruth.txt is read by evaluate.py, not here).')
flags.DEFINE_string('output_dir', '', 'Folder for <rgb timestamp>.npy and egomotion.json.')
app_flags.define_flags(config_lib.GenDataConfig, ('sample_every',))
flags.DEFINE_integer('seq_length', 0, 'Frames per snippet S; 0: the SavedModel\'s (its config '
                     'asset, else its signature\'s channels / 3, else 3). Must match the model.')
flags.DEFINE_integer('img_height', 0, 'Only for a SavedModel without a config asset: its input '
                     'height (0: from the config asset).')
flags.DEFINE_integer('img_width', 0, 'Only for a SavedModel without a config asset: its input '
                     'width (0: from the config asset).')
flags.DEFINE_integer('batch_size', config_lib.field_default(config_lib.EnsembleConfig,
                                                            'batch_size'),
                     'Snippets per call of the egomotion signature.')
flags.DEFINE_bool('overwrite', False, 'Delete the .npy files this program wrote in --output_dir '
                  '(egomotion.files lists them) and egomotion.json first; refused while the '
                  'folder holds any other file (without it, a folder of its predictions is an '
                  'error).')


def main(argv):
  logging.set_verbosity(logging.WARNING)  # TensorFlow's INFO lines would bury the progress.
  app_flags.reject_extra_arguments(argv)
  for name in ('model_dir', 'dataset_dir', 'output_dir'):
    if not FLAGS[name].value:
      app_flags.fail(f'--{name} is required')
  if not os.path.isdir(FLAGS.model_dir):
    app_flags.fail(f'--model_dir={FLAGS.model_dir}: no such directory (expected a SavedModel '
                   'written by vid2depth_indoor/export.py)')
  if not os.path.exists(os.path.join(FLAGS.model_dir, 'saved_model.pb')):
    app_flags.fail(f'--model_dir={FLAGS.model_dir}: not a SavedModel (no saved_model.pb); '
                   'export a checkpoint with vid2depth_indoor/export.py first')
  for name in ('sample_every', 'batch_size'):
    if FLAGS[name].value < 1:
      app_flags.fail(f'--{name}={FLAGS[name].value} must be at least 1')
  for name in ('seq_length', 'img_height', 'img_width'):
    if FLAGS[name].value < 0 or (name == 'seq_length' and FLAGS[name].value == 1):
      app_flags.fail(f'--{name}={FLAGS[name].value}: give 0 (the model\'s) or a valid size')
  try:
    # Before TensorFlow: a wrong folder fails fast.
    output_dirs.check_distinct([('--output_dir', FLAGS.output_dir)],
                               [('--model_dir', FLAGS.model_dir),
                                ('--dataset_dir', FLAGS.dataset_dir)])
    frames = ego_io.load_sequence(FLAGS.dataset_dir)
    ego_io.check_output_dir(FLAGS.output_dir, FLAGS.overwrite)  # Raises, naming the fix.
  except output_dirs.OutputDirError as e:
    app_flags.fail(str(e))
  except ego_io.PredictionError as e:
    app_flags.fail(str(e))
  print(f'{FLAGS.dataset_dir}: {len(frames)} frames (rgb.txt order), '
        f'{sum(f.pose is not None for f in frames)} with a ground-truth pose', flush=True)
  startup.import_tensorflow()  # Without Keras' optional scipy and matplotlib.
  import tensorflow as tf  # pylint: disable=import-outside-toplevel
  try:
    model = ego_io.open_model(FLAGS.model_dir, FLAGS.seq_length, FLAGS.img_height,
                              FLAGS.img_width)
    stride = FLAGS.sample_every
    count = len(ego_io.snippet_starts(len(frames), model.seq_length, stride))
    print(f'model {FLAGS.model_dir}: {model.width}x{model.height}, seq_length '
          f'{model.seq_length}, flip_images {model.flip_images}; {count} snippets of frames '
          f'{stride} apart', flush=True)
    if count == 0:
      raise ego_io.PredictionError(
          f'{len(frames)} frames: a snippet of {model.seq_length} frames {stride} apart needs '
          f'{(model.seq_length - 1) * stride + 1}; lower --sample_every or use a longer '
          'sequence')
    if model.flip_images:
      print('note: trained on flipped frames; its motions are written as predicted: evaluate '
            'with --flipped_egomotion=<its name>', flush=True)
    ego_io.prepare_output_dir(FLAGS.output_dir, FLAGS.overwrite)
    info = {'sample_every': stride, 'seq_length': model.seq_length,
            'dataset_dir': os.path.abspath(FLAGS.dataset_dir),
            'model_dir': os.path.abspath(FLAGS.model_dir), 'img_height': model.height,
            'img_width': model.width, 'flip_images': model.flip_images, 'snippets': 0,
            'skipped': 0, 'complete': False}
    # Written first: an interrupted run still tells evaluate.py its stride.
    ego_io.write_info(FLAGS.output_dir, info)
    stats = ego_io.predict_sequence(frames, model, stride, FLAGS.output_dir, FLAGS.batch_size)
  except ego_io.PredictionError as e:
    app_flags.fail(str(e))
  except tf.errors.InvalidArgumentError as e:
    app_flags.fail(e.message.strip().splitlines()[0])
  if stats['bad_frames']:
    sys.stderr.write(f'warning: {len(stats["bad_frames"])} frames could not be decoded (first: '
                     f'{stats["bad_frames"][0]}); the {stats["skipped"]} snippets containing '
                     'them were skipped\n')
  if stats['snippets'] == 0:
    app_flags.fail(f'--dataset_dir={FLAGS.dataset_dir}: no snippet could be predicted (every '
                   'one contains an undecodable frame)')
  info.update(snippets=stats['snippets'], skipped=stats['skipped'], complete=True)
  path = ego_io.write_info(FLAGS.output_dir, info)
  print(f'wrote {stats["snippets"]} snippets (float32 [{model.seq_length - 1}, 6] each) to '
        f'{FLAGS.output_dir} in {stats["seconds"]:.1f} s; {path}')


def run():
  app.run(main, argv=app_flags.expand_flagfiles(sys.argv))


if __name__ == '__main__':
  run()
