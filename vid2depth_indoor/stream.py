"""Depth of a continuous video stream: a video file or a camera, frame by frame, in real time.

  python vid2depth_indoor/stream.py --input=<video file | camera index> \
      --model_dirs=<unflipped>[,<flipped>] [--filter=median --filter_size=35] \
      [--output_video=side_by_side.mp4] [--arrays_dir=<folder>] [--batch_size=4]
  python vid2depth_indoor/stream.py --input=0 --pipeline_dir=<elwf_inference.py --export_dir>
  python vid2depth_indoor/stream.py --input=0 --tflite_path=<export.py or elwf_inference.py
      --tflite_path> [--threads=4]

The pipeline is one model (one --model_dirs entry), ELWF (several), with or without a filter
(ensemble.py options), or an exported pipeline SavedModel (--pipeline_dir). Either way it is ONE
compiled function per batch: the ELWF members' signatures are called inside one tf.function, so
TensorFlow runs them concurrently. Three threads overlap the work: a reader (OpenCV decode,
BGR -> RGB, format.resize_image to the model size) feeding a queue, the model on batches of up
to --batch_size frames (a file source waits for full batches, for throughput; a camera takes
what has arrived, for latency, and drops its oldest queued frame when the queue is full rather
than fall behind), and a writer (colour map, side-by-side video input | depth, per-frame
arrays).

Outputs: --output_video, a video of (2 W) x H frames at model resolution (input | disparity
colour-mapped over its 95th percentile, --colormap); --arrays_dir, `<frame index %06d>.npy`
float32 depth [H, W], with stream.json recording the settings (a rerun of a video file with the
same settings rewrites it; other settings, or earlier arrays of a camera, are refused unless
--overwrite, which deletes this program's .npy files there first: those stream.files lists, and
only from a folder that holds nothing else; another program's files there, or a user's .npy,
are refused). No output is one of the inputs (--input, the models) or the other output. The
program prints frames/s (overall and sustained after the first batch), the model's time per
batch, and the latency from capture to written output.

With --tflite_path the model is a TensorFlow Lite file run by tflite_runner.py's interpreter
(num_threads = --threads, XNNPACK its default delegate for float models); it takes one frame
per call, so a batch runs frame by frame; everything else is as above.
"""

import os
import sys

if __package__ in (None, ''):
  # `python vid2depth_indoor/stream.py`: make the repository root importable.
  sys.path[0] = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))

import dataclasses
import math
import queue
import re
import threading
import time
from typing import Callable, List, Optional

from absl import app
from absl import flags
from absl import logging
import numpy as np

from vid2depth_indoor import app_flags
from vid2depth_indoor import config as config_lib
from vid2depth_indoor import cpu_path
from vid2depth_indoor import output_dirs
from vid2depth_indoor import startup
from vid2depth_indoor.data import format as format_lib

FLAGS = flags.FLAGS

MAX_BATCH = 8
_ENSEMBLE_FIELDS = ('flip_mode', 'member_normalization', 'combine', 'filter', 'filter_size',
                    'batch_size', 'preview_percentile', 'colormap', 'queue_size')

flags.DEFINE_string('input', '', 'A video file, or a camera index (e.g. 0).')
flags.DEFINE_list('model_dirs', [], 'SavedModels (export.py): one model, or ELWF members.')
flags.DEFINE_string('pipeline_dir', '', 'An exported pipeline SavedModel '
                    '(elwf_inference.py --export_dir) instead of --model_dirs.')
flags.DEFINE_string('tflite_path', '', 'A TensorFlow Lite model (export.py or elwf_inference.py '
                    '--tflite_path) instead of --model_dirs, run with the TFLite interpreter.')
flags.DEFINE_integer('threads', 0, 'Threads of the TFLite interpreter (--tflite_path; 0: one '
                     'per core).')
flags.DEFINE_string('output_video', '', 'Side-by-side video to write (.mp4 or .avi).')
flags.DEFINE_string('arrays_dir', '', 'Write each frame\'s float32 depth [H, W] here as .npy.')
flags.DEFINE_integer('max_frames', 0, 'Stop after this many frames (0: until the stream ends; '
                     'a camera runs until Ctrl-C).')
flags.DEFINE_float('fps', 0.0, 'Frame rate of --output_video (0: the input\'s, else 30).')
flags.DEFINE_bool('overwrite', False, 'Delete the earlier arrays in --arrays_dir first (the .npy '
                  'files stream.files lists, and the records; refused while the folder holds any '
                  'other file). Without it, an --arrays_dir whose '
                  'stream.json records other settings (input, model, filter, ...), or any earlier '
                  'arrays of a camera, is refused; a video file with the same settings rewrites '
                  'it.')
app_flags.define_flags(config_lib.EnsembleConfig, _ENSEMBLE_FIELDS)

_END = object()


class StreamError(ValueError):
  """A stream, pipeline or output that cannot be used (the message says which and why)."""


RECORD_NAME = 'stream.json'


def arrays_settings(options: config_lib.EnsembleConfig) -> dict:
  """What makes the arrays of --arrays_dir (its stream.json; batch and queue sizes excluded)."""
  settings = {name: getattr(options, name) for name in _ENSEMBLE_FIELDS
              if name not in ('batch_size', 'queue_size', 'preview_percentile', 'colormap')}
  settings.update(
      input=FLAGS.input if FLAGS.input.isdigit() else os.path.abspath(FLAGS.input),
      model_dirs=[os.path.abspath(d) for d in FLAGS.model_dirs],
      pipeline_dir=os.path.abspath(FLAGS.pipeline_dir) if FLAGS.pipeline_dir else '',
      tflite_path=os.path.abspath(FLAGS.tflite_path) if FLAGS.tflite_path else '',
      max_frames=FLAGS.max_frames)
  return settings


def legacy_arrays(arrays_dir: str, record) -> List[str]:
  """The arrays of an --arrays_dir written before files records existed (output_dirs.py):
  `<frame index %06d>.npy` only, so a user's precious.npy is never one of them. Since then,
  stream.files lists this program's files."""
  del record  # The names do not depend on the settings.
  return [p for p in output_dirs.files_matching(arrays_dir, '', ('.npy',))
          if re.fullmatch(r'\d{6}\.npy', os.path.basename(p))]


def prepare_outputs(options: config_lib.EnsembleConfig) -> None:
  """Checks --output_video's path and prepares --arrays_dir (output_dirs.py); StreamError."""
  try:
    # No output is an input, holds one, or is the other output.
    output_dirs.check_distinct(
        [('--output_video', FLAGS.output_video), ('--arrays_dir', FLAGS.arrays_dir)],
        [('--input', '' if FLAGS.input.isdigit() else FLAGS.input),
         ('--pipeline_dir', FLAGS.pipeline_dir), ('--tflite_path', FLAGS.tflite_path)]
        + [('--model_dirs', d) for d in FLAGS.model_dirs])
    if FLAGS.output_video:
      output_dirs.check_output_file(FLAGS.output_video, '--output_video')
    if not FLAGS.arrays_dir:
      return
    owned = legacy_arrays
    if FLAGS.input.isdigit() and not FLAGS.overwrite and output_dirs.folder_contents(
        FLAGS.arrays_dir, 'stream', RECORD_NAME, owned).own:
      # A camera's frames differ on every run, whatever the settings: never mix two runs.
      raise StreamError(f'--arrays_dir={FLAGS.arrays_dir} holds the arrays of an earlier run and '
                        'a camera stream cannot resume one; pass --overwrite to delete them (only '
                        'this program\'s .npy files) or choose another --arrays_dir')
    output_dirs.prepare_output_dir(FLAGS.arrays_dir, '--arrays_dir', 'stream', RECORD_NAME,
                                   arrays_settings(options), owned, FLAGS.overwrite)
  except output_dirs.OutputDirError as e:
    raise StreamError(str(e)) from None


@dataclasses.dataclass
class FrameItem:
  index: int
  captured: float  # time.perf_counter() when read
  image: np.ndarray  # uint8 [H, W, 3] RGB at model size
  started: float = 0.0  # time.perf_counter() when its batch went to the model


@dataclasses.dataclass
class Stats:
  frames: int = 0
  dropped: int = 0
  batches: int = 0
  compute: List[float] = dataclasses.field(default_factory=list)
  latency: List[float] = dataclasses.field(default_factory=list)
  processing: List[float] = dataclasses.field(default_factory=list)
  start: float = 0.0
  first_written: Optional[float] = None
  first_batch_frames: int = 0
  last_written: Optional[float] = None


def open_capture(source: str):
  import cv2  # pylint: disable=import-outside-toplevel
  camera = source.isdigit()
  capture = cv2.VideoCapture(int(source) if camera else source)
  if not capture.isOpened():
    raise StreamError(f'--input={source}: OpenCV cannot open this '
                      + ('camera' if camera else 'video file'))
  return capture, camera


class Reader(threading.Thread):
  """Decodes frames into a bounded queue (a camera drops the oldest when it is full)."""

  def __init__(self, capture, camera: bool, width: int, height: int, frames: 'queue.Queue',
               max_frames: int, stats: Stats):
    super().__init__(name='stream-reader', daemon=True)
    self.capture, self.camera = capture, camera
    self.width, self.height = width, height
    self.frames, self.max_frames, self.stats = frames, max_frames, stats
    self.stop = threading.Event()
    self.error: Optional[BaseException] = None

  def run(self):
    import cv2  # pylint: disable=import-outside-toplevel
    index = 0
    try:
      while not self.stop.is_set() and (not self.max_frames or index < self.max_frames):
        ok, bgr = self.capture.read()
        if not ok:
          break
        captured = time.perf_counter()
        rgb = format_lib.resize_image(cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB), self.width,
                                      self.height)
        item = FrameItem(index, captured, rgb)
        index += 1
        if self.camera:
          self._put_dropping_oldest(item)
        else:
          while not self.stop.is_set():
            try:
              self.frames.put(item, timeout=0.5)
              break
            except queue.Full:
              continue
    except BaseException as e:  # pylint: disable=broad-except
      self.error = e
    finally:
      self.capture.release()
      if self.camera or self.stop.is_set():  # Stopped: the consumer may be gone, never block.
        self._put_dropping_oldest(_END)
      else:
        self.frames.put(_END)

  def _put_dropping_oldest(self, item) -> None:
    while True:
      try:
        self.frames.put_nowait(item)
        return
      except queue.Full:
        try:
          self.frames.get_nowait()  # A live camera cannot wait: drop the oldest frame.
          self.stats.dropped += 1
        except queue.Empty:
          pass


class Writer(threading.Thread):
  """Colour-maps, writes the side-by-side video and the arrays, and records latencies."""

  def __init__(self, video, arrays_dir: str, lut, percentile: float, stats: Stats):
    super().__init__(name='stream-writer', daemon=True)
    self.video, self.arrays_dir, self.lut, self.percentile = video, arrays_dir, lut, percentile
    self.stats = stats
    self.batches: 'queue.Queue' = queue.Queue(maxsize=4)
    self.error: Optional[BaseException] = None

  def run(self):
    import cv2  # pylint: disable=import-outside-toplevel
    from vid2depth_indoor import ensemble  # pylint: disable=import-outside-toplevel
    while True:
      job = self.batches.get()
      if job is _END:
        return
      if self.error is not None:
        continue  # Keep draining so that the model thread never blocks.
      items, depth, disparity = job
      try:
        for i, item in enumerate(items):
          if self.video is not None:
            colour = ensemble.colorize_disparity(disparity[i], self.lut, self.percentile)
            panel = np.concatenate([item.image, colour], axis=1)
            self.video.write(cv2.cvtColor(panel, cv2.COLOR_RGB2BGR))
          if self.arrays_dir:
            output_dirs.record_files(self.arrays_dir, RECORD_NAME, [f'{item.index:06d}.npy'])
            np.save(os.path.join(self.arrays_dir, f'{item.index:06d}.npy'),
                    depth[i].astype(np.float32))
          now = time.perf_counter()
          self.stats.latency.append(now - item.captured)
          self.stats.processing.append(now - item.started)
          if self.stats.first_written is None:
            self.stats.first_written = now
            self.stats.first_batch_frames = len(items)
          self.stats.last_written = now
          self.stats.frames += 1
      except BaseException as e:  # pylint: disable=broad-except
        self.error = e


def next_batch(frames: 'queue.Queue', batch_size: int, wait_for_full: bool):
  """Up to batch_size frames; None at the end of the stream (after any last frames)."""
  first = frames.get()
  if first is _END:
    return None
  batch = [first]
  while len(batch) < batch_size:
    try:
      item = frames.get() if wait_for_full else frames.get_nowait()
    except queue.Empty:
      break
    if item is _END:
      frames.put(_END)  # Seen again by the next call, which then ends.
      break
    batch.append(item)
  return batch


def build_pipeline(options: config_lib.EnsembleConfig):
  """(pipeline: uint8 numpy [B, H, W, 3] -> numpy {'depth', 'disparity'}, H, W, description)."""
  if FLAGS.tflite_path:
    from vid2depth_indoor import tflite_runner  # pylint: disable=import-outside-toplevel
    model = tflite_runner.TFLiteDepthModel(FLAGS.tflite_path, num_threads=FLAGS.threads)
    return (model.depth, model.height, model.width,
            f'TensorFlow Lite {FLAGS.tflite_path} ({model.num_threads} threads)')
  import tensorflow as tf  # pylint: disable=import-outside-toplevel
  from vid2depth_indoor import ensemble  # pylint: disable=import-outside-toplevel
  from vid2depth_indoor import export_lib  # pylint: disable=import-outside-toplevel

  def numpy_outputs(fn):
    return lambda image: {k: v.numpy() for k, v in fn(tf.constant(image)).items()}

  if FLAGS.pipeline_dir:
    loaded = export_lib.load(FLAGS.pipeline_dir)
    signature = loaded.signature(export_lib.DEPTH_SIGNATURE)
    description = ensemble.read_pipeline_description(FLAGS.pipeline_dir)
    what = (f'pipeline {FLAGS.pipeline_dir} ({description["ensemble"]["combine"]}, filter '
            f'{description["ensemble"]["filter"]})' if description else
            f'model {FLAGS.pipeline_dir}')
    return (numpy_outputs(lambda image: signature(image=image)), loaded.height, loaded.width,
            what)
  members = ensemble.load_members(FLAGS.model_dirs)
  pipeline = numpy_outputs(ensemble.make_pipeline(members, options))
  kind = 'one model' if len(members) == 1 and options.combine == 'mean' else (
      'post-processing' if options.combine == 'pp' else 'ELWF')
  what = (f'{kind}: {ensemble.describe_members(members)}, filter {options.filter}'
          + (f' {options.filter_size}' if options.filter != 'none' else ''))
  return pipeline, members[0].height, members[0].width, what


def percentile(values, q):
  return 1000.0 * float(np.percentile(values, q)) if len(values) else float('nan')


def report(stats: Stats, batch_size: int, camera: bool,
           log: Callable[[str], None] = print) -> None:
  if not stats.frames:
    return
  total = stats.last_written - stats.start
  sustained_frames = stats.frames - stats.first_batch_frames
  sustained_time = stats.last_written - stats.first_written
  sustained = (f'{sustained_frames / sustained_time:.1f} frames/s sustained (after the first '
               'batch)' if sustained_frames > 0 and sustained_time > 0 else
               'sustained rate: n/a (one batch)')
  compute = np.asarray(stats.compute[1:] or stats.compute)
  log(f'{stats.frames} frames in {total:.1f} s: {stats.frames / total:.1f} frames/s overall, '
      f'{sustained}; model {1000 * compute.mean():.1f} ms per batch of up to {batch_size} '
      f'({stats.frames / max(sum(stats.compute), 1e-9):.1f} frames/s of model time); latency '
      f'capture -> output median {percentile(stats.latency, 50):.0f} ms, p95 '
      f'{percentile(stats.latency, 95):.0f}, max {1000 * np.max(stats.latency):.0f} ms'
      + ('' if camera else ' (a file is read ahead: this includes its queueing)')
      + f', batch start -> output median '
      f'{percentile(stats.processing, 50):.0f} ms, p95 {percentile(stats.processing, 95):.0f} '
      f'ms; {stats.dropped} frames dropped')


def main(argv):
  logging.set_verbosity(logging.WARNING)  # TensorFlow's INFO lines would bury the progress.
  app_flags.reject_extra_arguments(argv)
  try:
    options = app_flags.section_from_flags(config_lib.EnsembleConfig, _ENSEMBLE_FIELDS)
  except config_lib.ConfigError as e:
    app_flags.fail(str(e))
  if not FLAGS.input:
    app_flags.fail('no --input given (a video file or a camera index)')
  if bool(FLAGS.model_dirs) + bool(FLAGS.pipeline_dir) + bool(FLAGS.tflite_path) != 1:
    app_flags.fail('give one of --model_dirs (SavedModels), --pipeline_dir (an exported '
                   'pipeline) or --tflite_path (a TensorFlow Lite model)')
  if FLAGS.threads < 0:
    app_flags.fail(f'--threads={FLAGS.threads} must be >= 0 (0: one per core)')
  if FLAGS.max_frames < 0:  # -1 would stop before the first frame, blaming the input.
    app_flags.fail(f'--max_frames={FLAGS.max_frames} must be >= 0 (0: until the stream ends)')
  if not (FLAGS.fps >= 0 and math.isfinite(FLAGS.fps)):  # OpenCV's own refusal is a warning.
    app_flags.fail(f'--fps={FLAGS.fps} must be >= 0 (and finite; 0: the input\'s, else 30)')
  if FLAGS.tflite_path and not os.path.isfile(FLAGS.tflite_path):
    app_flags.fail(f'--tflite_path={FLAGS.tflite_path}: no such file')
  if not 1 <= options.batch_size <= MAX_BATCH:
    app_flags.fail(f'--batch_size={options.batch_size} must lie in 1..{MAX_BATCH}')
  if not FLAGS.input.isdigit() and not os.path.isfile(FLAGS.input):
    app_flags.fail(f'--input={FLAGS.input}: no such video file (or give a camera index)')
  saved_models = FLAGS.model_dirs + ([FLAGS.pipeline_dir] if FLAGS.pipeline_dir else [])
  for model_dir in saved_models:
    if not os.path.isdir(model_dir):
      app_flags.fail(f'{model_dir}: no such directory (expected a SavedModel)')
  if options.combine == 'pp' and len(FLAGS.model_dirs) > 1:
    app_flags.fail('--combine=pp post-processes ONE model with its mirrored input; got '
                   f'{len(FLAGS.model_dirs)} --model_dirs (use --combine=mean for ELWF)')
  try:
    prepare_outputs(options)  # Before TensorFlow: an unusable output fails fast.
  except StreamError as e:
    app_flags.fail(str(e))
  cpu_path.choose('stream', cpu_path.saved_model_pixels(saved_models))
  startup.import_tensorflow()  # Without Keras' optional scipy and matplotlib.
  import cv2  # pylint: disable=import-outside-toplevel
  import tensorflow as tf  # pylint: disable=import-outside-toplevel
  from vid2depth_indoor import ensemble  # pylint: disable=import-outside-toplevel
  from vid2depth_indoor import export_lib  # pylint: disable=import-outside-toplevel
  from vid2depth_indoor import tflite_runner  # pylint: disable=import-outside-toplevel
  from vid2depth_indoor.ops import OpLibraryError  # pylint: disable=import-outside-toplevel

  stats = Stats()
  reader = writer = video = None
  try:
    pipeline, height, width, what = build_pipeline(options)
    lut = ensemble.colormap_lut(options.colormap)
    capture, camera = open_capture(FLAGS.input)
    fps = FLAGS.fps or capture.get(cv2.CAP_PROP_FPS) or 30.0
    if FLAGS.output_video:
      output_dirs.make_dir(os.path.dirname(os.path.abspath(FLAGS.output_video)),
                           '--output_video\'s folder')
      codec = 'MJPG' if FLAGS.output_video.lower().endswith('.avi') else 'mp4v'
      video = cv2.VideoWriter(FLAGS.output_video, cv2.VideoWriter_fourcc(*codec), fps,
                              (2 * width, height))
      if not video.isOpened():
        raise StreamError(f'--output_video={FLAGS.output_video}: OpenCV cannot write this '
                          'file (use .mp4 or .avi)')
    print(f'{"camera " if camera else ""}{FLAGS.input} -> {what}; {width}x{height}, batches of '
          f'up to {options.batch_size}', flush=True)
    # Trace and warm up before the clock starts (the first call builds the graph).
    tic = time.perf_counter()
    pipeline(np.zeros([options.batch_size, height, width, 3], np.uint8))
    print(f'pipeline ready in {time.perf_counter() - tic:.1f} s', flush=True)
    # A file is read ahead (throughput); a camera keeps at most one batch waiting, since every
    # frame queued beyond that only adds latency (older ones are dropped instead).
    frames: 'queue.Queue' = queue.Queue(
        maxsize=options.batch_size if camera else max(options.queue_size, options.batch_size))
    reader = Reader(capture, camera, width, height, frames, FLAGS.max_frames, stats)
    writer = Writer(video, FLAGS.arrays_dir, lut, options.preview_percentile, stats)
    stats.start = time.perf_counter()
    reader.start()
    writer.start()
    last_print = stats.start
    while True:
      batch = next_batch(frames, options.batch_size, wait_for_full=not camera)
      if batch is None:
        break
      tic = time.perf_counter()
      for item in batch:
        item.started = tic
      out = pipeline(np.stack([item.image for item in batch]))
      depth, disparity = out['depth'][..., 0], out['disparity'][..., 0]
      for i, item in enumerate(batch):  # A broken model stops the stream with one line.
        ensemble.check_finite_depth(depth[i], f'{item.index:06d}')
      stats.compute.append(time.perf_counter() - tic)
      stats.batches += 1
      writer.batches.put((batch, depth, disparity))
      if writer.error is not None or reader.error is not None:
        break  # Reported below, as one line.
      now = time.perf_counter()
      if now - last_print > 2.0:
        last_print = now
        done = stats.frames
        print(f'{done} frames | {done / (now - stats.start):.1f} frames/s | latency '
              f'{percentile(stats.latency[-50:], 50):.0f} ms', flush=True)
  except KeyboardInterrupt:
    print('interrupted; finishing the frames in flight')
  except (StreamError, ensemble.EnsembleError, export_lib.ExportError, OpLibraryError,
          config_lib.ConfigError, tflite_runner.TFLiteError, output_dirs.OutputDirError) as e:
    app_flags.fail(str(e))
  except tf.errors.InvalidArgumentError as e:
    app_flags.fail(e.message.strip().splitlines()[0])
  finally:
    if reader is not None:
      reader.stop.set()
      # Joined before exit: a daemon thread still inside OpenCV while the interpreter shuts
      # down (after an error line) could crash the process (seen once in CI under load).
      reader.join(timeout=10.0)
    if writer is not None:
      writer.batches.put(_END)
      writer.join()
    if video is not None:
      video.release()
  if reader is not None and reader.error is not None:
    app_flags.fail(f'reading {FLAGS.input} failed: {reader.error}')
  if writer is not None and writer.error is not None:
    app_flags.fail(f'writing the outputs failed: {writer.error}')
  if stats.frames == 0:
    app_flags.fail(f'--input={FLAGS.input}: no frame could be read')
  report(stats, options.batch_size, camera)
  if FLAGS.arrays_dir:
    try:
      output_dirs.write_record(FLAGS.arrays_dir, RECORD_NAME, 'stream', arrays_settings(options),
                               complete=True, frames=stats.frames)
    except output_dirs.OutputDirError as e:
      app_flags.fail(str(e))
  if FLAGS.output_video:
    print(f'wrote {FLAGS.output_video} ({stats.frames} frames, {2 * width}x{height})')


def run():
  app.run(main, argv=app_flags.expand_flagfiles(sys.argv))


if __name__ == '__main__':
  run()
