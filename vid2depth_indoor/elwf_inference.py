"""ELWF + filter inference: SavedModels -> a prediction set (and optionally a pipeline SavedModel).

  python vid2depth_indoor/elwf_inference.py --model_dirs=<unflipped>,<flipped> \
      --input=<image folder | video file | gen_data test.txt> --output_dir=<folder> \
      [--flip_mode=mirror|direct] [--member_normalization=none|median] [--combine=mean|pp] \
      [--filter=median|max|none] [--filter_size=35] [--batch_size=4] [--depth_png] \
      [--export_dir=<pipeline SavedModel>]

The members are SavedModels (export.py's) and only SavedModels: which of them were trained on
flipped frames comes from each one's config asset (data.flip_images). ELWF averages the members'
disparities (with --flip_mode=mirror a flipped-trained member sees the mirrored image and its
disparity is mirrored back), then filters the average at model resolution (ensemble.py).
--combine=pp post-processes ONE model with its mirrored input (monodepth) instead.

Input frames are resized to the members' size with format.resize_image (PIL bilinear, uint8).
Outputs under --output_dir (INTERFACES.md "Predictions"): `<name>.npy`, float32 depth [H, W] at
model resolution, named by the rgb timestamp (test.txt), the file stem (image folder) or the
frame index (video, %06d); with --preview, `preview/<name>.png` (disparity over its 95th
percentile, plasma, as vid2depth's inference); with --depth_png, `depth_png/<name>.png`, 16-bit,
value = depth x --depth_scale, where the depth is first scaled by median(ground truth) /
median(prediction) for test.txt frames that list a depth PNG (--png_scaling=gt_median; monocular
depth has no metric scale), clipped to 0..65535 (the count of clipped pixels is reported).
--output_dir records the settings that made it in elwf_inference.json (models, input, ensemble
and filter options): a rerun with the same settings rewrites its files; a folder of predictions
made with other settings is refused (evaluate.py would score a mixture) unless --overwrite,
which first deletes this program's files there (those elwf_inference.files lists: .npy,
preview/, depth_png/; and the records), and only from a folder that holds nothing else. No
output is one of the inputs (--model_dirs, --input) or holds one.

--tflite_path (with --tflite_quantization, --representative_data as export.py's) also writes the
pipeline as ONE TensorFlow Lite file with the same `depth` signature at batch 1, in stock TFLite
ops: --filter=max or --filter=none only (the median is the project's native op, which TFLite
lacks: refused with a one-line error; median-filter the .tflite's disparity on the host).

--export_dir also (or, without --input, only) writes the whole pipeline as ONE SavedModel with
the `depth` signature. With --filter=median it contains the project's MedianFilter2D op: load
it with vid2depth_indoor.export_lib.load_saved_model, or run
vid2depth_indoor.ops.filters.load_filters_library() before tf.saved_model.load.
"""

import os
import sys

if __package__ in (None, ''):
  # `python vid2depth_indoor/elwf_inference.py`: make the repository root importable.
  sys.path[0] = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))

import dataclasses
import glob
import time
from typing import Iterator, List, Optional, Tuple

from absl import app
from absl import flags
from absl import logging
import numpy as np

from vid2depth_indoor import app_flags
from vid2depth_indoor import config as config_lib
from vid2depth_indoor import cpu_path
from vid2depth_indoor import output_dirs
from vid2depth_indoor import startup
from vid2depth_indoor import tflite_options
from vid2depth_indoor.data import format as format_lib

FLAGS = flags.FLAGS

IMAGE_EXTENSIONS = ('.png', '.jpg', '.jpeg', '.bmp', '.ppm', '.tif', '.tiff')

flags.DEFINE_list('model_dirs', None, 'SavedModels (export.py): <unflipped>,<flipped>[,...].')
flags.DEFINE_string('input', '', 'A folder of images, a video file, or a gen_data test.txt.')
flags.DEFINE_string('output_dir', '', 'Where the prediction set goes (needed with --input).')
flags.DEFINE_string('export_dir', '', 'Also write the pipeline as one SavedModel here.')
flags.DEFINE_bool('overwrite', False, 'Replace an existing SavedModel at --export_dir and an '
                  'existing --tflite_path, and delete the earlier predictions in --output_dir '
                  '(the .npy, preview/ and depth_png/ files elwf_inference.files lists, and '
                  'the records; refused while the folder holds any other file). Without it, '
                  'an --output_dir whose elwf_inference.json records other settings (models, '
                  'input, filter, ...) is refused; the same settings rewrite it.')
flags.DEFINE_string('tflite_path', '', 'Also write the pipeline as ONE TensorFlow Lite file here '
                    '(--filter=max or none; settings in <file>.json).')
flags.DEFINE_enum('tflite_quantization', 'none', ['none', 'float16', 'dynamic_range', 'int8'],
                  'Quantisation of --tflite_path (int8 needs --representative_data).')
flags.DEFINE_string('representative_data', '', 'int8 calibration frames: a folder of images or a '
                    'gen_data test.txt.')
flags.DEFINE_integer('representative_frames', 100, 'At most this many calibration frames.')
flags.DEFINE_integer('max_frames', 0, 'Stop after this many frames (0: all).')
flags.DEFINE_float('depth_scale', config_lib.field_default(config_lib.EvalConfig, 'depth_scale'),
                   'Depth PNG value per depth unit (metres after gt_median scaling): TUM 5000. '
                   'Also reads the ground-truth depth PNGs of a test.txt.')
_OPTION_FIELDS = ('flip_mode', 'member_normalization', 'combine', 'filter', 'filter_size',
                  'batch_size', 'depth_png', 'png_scaling', 'preview', 'preview_percentile',
                  'colormap')
app_flags.define_flags(config_lib.EnsembleConfig, _OPTION_FIELDS)
flags.mark_flags_as_required(['model_dirs'])


@dataclasses.dataclass
class Frame:
  """One input frame: its output name, pixels at source size, optional ground-truth depth."""
  name: str
  image: np.ndarray  # uint8 [H_src, W_src, 3], RGB
  depth_path: Optional[str] = None


class InputError(ValueError):
  """An input that cannot be read (the message names it)."""


def _read_image(path: str) -> np.ndarray:
  """uint8 RGB [H, W, 3]: the project's one reader (format.read_image), as gen_data reads it."""
  try:
    return format_lib.read_image(path)
  except format_lib.FormatError as e:
    raise InputError(str(e)) from None


def image_folder_frames(folder: str) -> Tuple[int, Iterator[Frame]]:
  paths = sorted(p for p in glob.glob(os.path.join(folder, '*'))
                 if os.path.splitext(p)[1].lower() in IMAGE_EXTENSIONS)
  if not paths:
    raise InputError(f'{folder}: no images here (looked for {", ".join(IMAGE_EXTENSIONS)})')
  stems = [os.path.splitext(os.path.basename(p))[0] for p in paths]
  duplicates = sorted({s for s in stems if stems.count(s) > 1})
  if duplicates:
    raise InputError(f'{folder}: several images share the name {duplicates[0]!r} (e.g. .png '
                     'and .jpg); predictions are named by stem: keep one of them')
  return len(paths), (Frame(s, _read_image(p)) for s, p in zip(stems, paths))


def test_list_frames(path: str) -> Tuple[int, Iterator[Frame]]:
  try:
    dataset_dir, entries = format_lib.read_test_list(path)
  except format_lib.FormatError as e:
    raise InputError(str(e)) from e
  if not entries:
    raise InputError(f'{path}: the test list has no frames')

  def frames():
    for entry in entries:
      depth = os.path.join(dataset_dir, entry.depth_path) if entry.depth_path else None
      yield Frame(entry.timestamp, _read_image(os.path.join(dataset_dir, entry.rgb_path)), depth)

  return len(entries), frames()


def video_frames(path: str) -> Tuple[int, Iterator[Frame]]:
  import cv2  # pylint: disable=import-outside-toplevel
  capture = cv2.VideoCapture(path)
  if not capture.isOpened():
    raise InputError(f'{path}: OpenCV cannot open this video')
  count = int(capture.get(cv2.CAP_PROP_FRAME_COUNT))

  def frames():
    index = 0
    try:
      while True:
        ok, bgr = capture.read()
        if not ok:
          break
        yield Frame(f'{index:06d}', cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB))
        index += 1
    finally:
      capture.release()
    if index == 0:
      raise InputError(f'{path}: no frame could be decoded')

  return count, frames()


def open_input(path: str) -> Tuple[int, Iterator[Frame]]:
  """(number of frames, or an estimate for videos; frames) of a folder, test.txt or video."""
  if not path:
    raise InputError('no --input given (an image folder, a video file or a test.txt)')
  if os.path.isdir(path):
    return image_folder_frames(path)
  if not os.path.exists(path):
    raise InputError(f'--input={path}: no such file or folder')
  if path.endswith('.txt'):
    return test_list_frames(path)
  return video_frames(path)


def batches(frames: Iterator[Frame], batch_size: int, max_frames: int) -> Iterator[List[Frame]]:
  batch = []
  for count, frame in enumerate(frames, start=1):
    batch.append(frame)
    if len(batch) == batch_size:
      yield batch
      batch = []
    if max_frames and count >= max_frames:
      break
  if batch:
    yield batch


def write_outputs(frame: Frame, depth: np.ndarray, disparity: np.ndarray,
                  options: config_lib.EnsembleConfig, lut, stats: dict) -> None:
  """`<name>.npy`, and optionally the preview and the 16-bit depth PNG of one frame."""
  from PIL import Image  # pylint: disable=import-outside-toplevel
  from vid2depth_indoor import ensemble  # pylint: disable=import-outside-toplevel
  output_dir = FLAGS.output_dir
  output_dirs.record_files(  # Listed as this program's before they are written.
      output_dir, RECORD_NAME, [frame.name + '.npy']
      + ([os.path.join('preview', frame.name + '.png')] if options.preview else [])
      + ([os.path.join('depth_png', frame.name + '.png')] if options.depth_png else []))
  np.save(os.path.join(output_dir, frame.name + '.npy'), depth.astype(np.float32))
  if options.preview:
    rgb = ensemble.colorize_disparity(disparity, lut, options.preview_percentile)
    Image.fromarray(rgb).save(os.path.join(output_dir, 'preview', frame.name + '.png'))
  if options.depth_png:
    factor = 1.0
    if options.png_scaling == 'gt_median' and frame.depth_path:
      try:
        ground_truth = format_lib.read_depth_png(frame.depth_path, FLAGS.depth_scale)
      except format_lib.FormatError as e:
        raise InputError(str(e)) from e
      factor = ensemble.scale_to_ground_truth(depth, ground_truth)
      if np.isfinite(factor):
        stats['gt_scaled'] += 1
      else:
        factor = 1.0
        stats['no_gt'] += 1
    values, clipped = ensemble.depth_to_png(depth * factor, FLAGS.depth_scale)
    stats['clipped'] += clipped
    stats['clipped_frames'] += int(clipped > 0)
    Image.fromarray(values).save(os.path.join(output_dir, 'depth_png', frame.name + '.png'))


RECORD_NAME = 'elwf_inference.json'


def output_settings(options: config_lib.EnsembleConfig) -> dict:
  """What makes the files of --output_dir (its elwf_inference.json; batch size excluded)."""
  settings = {name: getattr(options, name) for name in _OPTION_FIELDS if name != 'batch_size'}
  settings.update(model_dirs=[os.path.abspath(d) for d in FLAGS.model_dirs],
                  input=os.path.abspath(FLAGS.input), max_frames=FLAGS.max_frames,
                  depth_scale=FLAGS.depth_scale if options.depth_png else None)
  return settings


def owned_files(output_dir: str, record) -> List[str]:
  """This program's files in an output_dir written before files records existed
  (output_dirs.py): `<name>.npy`, preview/<name>.png, depth_png/<name>.png for the frame names
  of the input that the record names (a user's precious.npy is no frame's name, so never its
  own); none if that input is gone. Since then, elwf_inference.files lists them."""
  names = _recorded_frame_names(record)
  if names is None:
    return []
  return [p for p in (output_dirs.files_matching(output_dir, '', ('.npy',))
                      + output_dirs.files_matching(output_dir, 'preview', ('.png',))
                      + output_dirs.files_matching(output_dir, 'depth_png', ('.png',)))
          if os.path.splitext(os.path.basename(p))[0] in names]


def _recorded_frame_names(record) -> Optional[set]:
  """The output names of the input a record names (its frames), or None if unknown."""
  settings = (record or {}).get('settings')
  source = settings.get('input') if isinstance(settings, dict) else None
  if not isinstance(source, str) or not os.path.exists(source):
    return None
  try:
    if os.path.isdir(source):
      return {os.path.splitext(os.path.basename(p))[0] for p in glob.glob(
          os.path.join(source, '*')) if os.path.splitext(p)[1].lower() in IMAGE_EXTENSIONS}
    if source.endswith('.txt'):
      return {entry.timestamp for entry in format_lib.read_test_list(source)[1]}
  except (format_lib.FormatError, OSError):
    return None
  frames = record.get('frames')  # A video: frames 000000, 000001, ... (the count if complete).
  if isinstance(frames, int) and frames > 0:
    return {f'{i:06d}' for i in range(frames)}
  return None


def ensemble_from_flags() -> config_lib.EnsembleConfig:
  return app_flags.section_from_flags(config_lib.EnsembleConfig, _OPTION_FIELDS)


def main(argv):
  logging.set_verbosity(logging.WARNING)  # TensorFlow's INFO lines would bury the progress.
  app_flags.reject_extra_arguments(argv)
  try:
    options = ensemble_from_flags()
  except config_lib.ConfigError as e:
    app_flags.fail(str(e))
  if not FLAGS.input and not FLAGS.export_dir and not FLAGS.tflite_path:
    app_flags.fail('nothing to do: give --input (with --output_dir), --export_dir and/or '
                   '--tflite_path')
  if FLAGS.input and not FLAGS.output_dir:
    app_flags.fail('--input needs --output_dir (where the predictions go)')
  if FLAGS.max_frames < 0:  # -1 would silently stop after the first frame.
    app_flags.fail(f'--max_frames={FLAGS.max_frames} must be >= 0 (0: every frame)')
  if not (FLAGS.depth_scale > 0 and np.isfinite(FLAGS.depth_scale)):
    app_flags.fail(f'--depth_scale={FLAGS.depth_scale} must be > 0 (and finite)')
  if FLAGS.representative_frames < 1:
    app_flags.fail(f'--representative_frames={FLAGS.representative_frames} must be at least 1')
  for model_dir in FLAGS.model_dirs:
    if not os.path.isdir(model_dir):
      app_flags.fail(f'--model_dirs: {model_dir}: no such directory')
  if options.combine == 'pp' and len(FLAGS.model_dirs) != 1:
    app_flags.fail(f'--combine=pp post-processes ONE model with its mirrored input; got '
                   f'{len(FLAGS.model_dirs)} --model_dirs (use --combine=mean for ELWF)')
  try:  # No output is an input, holds one, or is another output (output_dirs.check_distinct).
    output_dirs.check_distinct(
        [('--output_dir', FLAGS.output_dir if FLAGS.input else ''),
         ('--export_dir', FLAGS.export_dir), ('--tflite_path', FLAGS.tflite_path)],
        [('--model_dirs', d) for d in FLAGS.model_dirs]
        + [('--input', FLAGS.input), ('--representative_data', FLAGS.representative_data)])
  except output_dirs.OutputDirError as e:
    app_flags.fail(str(e))
  total, frames = 0, iter(())
  if FLAGS.input:
    try:
      total, frames = open_input(FLAGS.input)  # Before TensorFlow: bad input fails fast.
      # Also before TensorFlow: predictions of other settings are never mixed with these.
      output_dirs.prepare_output_dir(FLAGS.output_dir, '--output_dir', 'elwf_inference',
                                     RECORD_NAME, output_settings(options), owned_files,
                                     FLAGS.overwrite)
    except (InputError, output_dirs.OutputDirError) as e:
      app_flags.fail(str(e))
  if FLAGS.export_dir:
    try:  # Before TensorFlow and the predictions: a user's file beside a SavedModel is refused.
      output_dirs.check_saved_model_dir(FLAGS.export_dir, FLAGS.overwrite)
    except output_dirs.OutputDirError as e:
      app_flags.fail(str(e))
  if FLAGS.tflite_path:
    try:
      tflite_options.check_pipeline_filter(options)
      tflite_options.check_options(FLAGS.tflite_path, FLAGS.tflite_quantization,
                                   FLAGS.representative_data, overwrite=FLAGS.overwrite)
    except tflite_options.TFLiteExportError as e:
      app_flags.fail(str(e))
  cpu_path.choose('elwf_inference', cpu_path.saved_model_pixels(FLAGS.model_dirs))
  startup.import_tensorflow()  # Without Keras' optional scipy and matplotlib.
  # TensorFlow is imported only once the flags are known to be good: --help stays fast.
  import tensorflow as tf  # pylint: disable=import-outside-toplevel
  from vid2depth_indoor import ensemble  # pylint: disable=import-outside-toplevel
  from vid2depth_indoor import tflite_export  # pylint: disable=import-outside-toplevel
  from vid2depth_indoor import export_lib  # pylint: disable=import-outside-toplevel
  from vid2depth_indoor.ops import OpLibraryError  # pylint: disable=import-outside-toplevel
  try:
    members = ensemble.load_members(FLAGS.model_dirs)
    ensemble.check_members(members, options)
    lut = ensemble.colormap_lut(options.colormap) if options.preview else None
    print(f'members: {ensemble.describe_members(members)}; combine={options.combine}, '
          f'flip_mode={options.flip_mode}, member_normalization={options.member_normalization}'
          f', filter={options.filter}'
          + (f' {options.filter_size}' if options.filter != 'none' else ''))
    if options.flip_mode == 'mirror' and options.combine == 'mean' and len(members) > 1 and \
        len({m.flipped for m in members}) == 1:
      print('note: every member has the same data.flip_images; ELWF expects one of each')
    pipeline = ensemble.make_pipeline(members, options)
    if FLAGS.export_dir:
      ensemble.export_pipeline(members, options, FLAGS.export_dir, overwrite=FLAGS.overwrite)
      print(f'wrote pipeline SavedModel {FLAGS.export_dir}'
            + (' (contains MedianFilter2D: load the filters library first, see '
               'export_lib.load_saved_model)' if options.filter == 'median' else ''))
    if FLAGS.tflite_path:
      settings = tflite_export.export_pipeline(
          members, options, FLAGS.tflite_path, FLAGS.tflite_quantization,
          FLAGS.representative_data, overwrite=FLAGS.overwrite,
          max_frames=FLAGS.representative_frames)
      print(f'wrote pipeline TensorFlow Lite model {FLAGS.tflite_path} '
            f'({FLAGS.tflite_quantization}, {settings["size_bytes"] / 2**20:.1f} MiB; settings '
            f'in {tflite_export.settings_path(FLAGS.tflite_path)})')
    if not FLAGS.input:
      return
    height, width = members[0].height, members[0].width
    for sub, wanted in (('preview', options.preview), ('depth_png', options.depth_png)):
      if wanted:
        output_dirs.make_dir(os.path.join(FLAGS.output_dir, sub), '--output_dir')
    if FLAGS.max_frames:
      total = min(total, FLAGS.max_frames) if total > 0 else FLAGS.max_frames
    stats = dict(frames=0, clipped=0, clipped_frames=0, gt_scaled=0, no_gt=0)
    tic = time.perf_counter()
    # The first call traces the graph and lets TensorFlow optimise it: not timed below.
    pipeline(tf.zeros([options.batch_size, height, width, 3], tf.uint8))
    print(f'pipeline ready in {time.perf_counter() - tic:.1f} s (tracing and graph optimisation)',
          flush=True)
    start = time.perf_counter()
    compute = 0.0
    for batch in batches(frames, options.batch_size, FLAGS.max_frames):
      images = np.stack([format_lib.resize_image(f.image, width, height) for f in batch])
      tic = time.perf_counter()
      out = pipeline(tf.constant(images))
      depth, disparity = out['depth'].numpy()[..., 0], out['disparity'].numpy()[..., 0]
      compute += time.perf_counter() - tic
      for i, frame in enumerate(batch):
        ensemble.check_finite_depth(depth[i], frame.name)  # Not silently all-zero PNGs.
        write_outputs(frame, depth[i], disparity[i], options, lut, stats)
      stats['frames'] += len(batch)
      elapsed = time.perf_counter() - start
      print(f'{stats["frames"]}/{total if total > 0 else "?"} frames | '
            f'{stats["frames"] / elapsed:.1f} frames/s overall, '
            f'{stats["frames"] / max(compute, 1e-9):.1f} frames/s model', flush=True)
  except (ensemble.EnsembleError, export_lib.ExportError, InputError, OpLibraryError,
          config_lib.ConfigError, tflite_export.TFLiteExportError,
          output_dirs.OutputDirError) as e:
    app_flags.fail(str(e))
  except tf.errors.InvalidArgumentError as e:
    app_flags.fail(e.message.strip().splitlines()[0])
  except OSError as e:  # e.g. the disk filled up while writing the predictions
    app_flags.fail(f'--output_dir={FLAGS.output_dir}: writing failed '
                   f'({output_dirs.describe_os_error(e)}: {e.filename or ""})')
  if stats['frames'] == 0:
    app_flags.fail(f'--input={FLAGS.input}: no frames were read')
  try:
    output_dirs.write_record(FLAGS.output_dir, RECORD_NAME, 'elwf_inference',
                             output_settings(options), complete=True, frames=stats['frames'])
  except output_dirs.OutputDirError as e:
    app_flags.fail(str(e))
  print(f'wrote {stats["frames"]} predictions (float32 depth {width}x{height}) to '
        f'{FLAGS.output_dir}')
  if options.depth_png:
    print(f'depth PNGs: {stats["gt_scaled"]} scaled to ground-truth medians, '
          f'{stats["frames"] - stats["gt_scaled"]} by --depth_scale={FLAGS.depth_scale} only; '
          f'{stats["clipped"]} pixels clipped at 65535 in {stats["clipped_frames"]} frames')


def run():
  app.run(main, argv=app_flags.expand_flagfiles(sys.argv))


if __name__ == '__main__':
  run()
