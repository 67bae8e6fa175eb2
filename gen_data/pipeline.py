"""gen_data's engine: split a sequence, cut and write vid2depth snippets, write the lists.

Output (spec section 1 plus the test list, INTERFACES.md):
  <data_dir>/<folder>/<frame_id>.jpg      horizontal strip of seq_length frames (PIL JPEG)
  <data_dir>/<folder>/<frame_id>_cam.txt  K scaled to img_width x img_height
  <data_dir>/train.txt (and val.txt)      `<folder> <frame_id>` per snippet
  <data_dir>/test.txt                     format.write_test_list
  <data_dir>/gen_data.json                the options and counts of the run (depth_scale, ...)
frame_id is the target frame's rgb timestamp, so snippets and test.txt name frames alike.

OpenCV is used only for single-threaded calls (imdecode, imencode, remap maps): once OpenCV's
thread pool has started in a process, forked children that touch it deadlock.

Speed: PNG decoding dominates, so each worker process owns a contiguous run of snippets and
decodes each of its frames once, although a frame appears in up to seq_length snippets (only the
seq_length - 1 frames shared by two neighbouring runs are decoded twice). Test frames are
checked (signature and end marker, O(1)) but not decoded. No TensorFlow here: the pool forks.
"""

import concurrent.futures
from concurrent.futures.process import BrokenProcessPool
import dataclasses
import json
import math
import multiprocessing
import os
import sys
import time
from typing import Any, Dict, List, Optional, Sequence as SequenceType, Tuple

import cv2
import numpy as np

from gen_data import snippets as snippets_lib
from gen_data import tum
from gen_data import video as video_lib
from gen_data.common import Frame, GenDataError, Reporter, Sequence
from vid2depth_indoor.config import GenDataConfig
from vid2depth_indoor.data import format as data_format

# Snippets per worker task: large enough that re-decoding the seq_length - 1 frames two runs
# share costs little (2 of ~50), small enough for progress lines and load balance.
_MAX_TASK_SNIPPETS = 48
_PROGRESS_SECONDS = 2.0
RECORD_NAME = 'gen_data.json'


@dataclasses.dataclass
class Summary:
  """What one gen_data run did (also printed).

  Attributes:
    data_dir: the output folder.
    folder: the sub-folder holding the strips (the sequence name).
    num_listed: frames the source lists.
    num_frames: readable frames (the ones indexed).
    num_train_frames: training frames (index % sample_every == 0, outside a test block).
    num_planned: snippets the split defines.
    num_static_skipped: snippets skipped as static (--static_min_translation).
    num_train: snippets in train.txt.
    num_val: snippets in val.txt.
    num_test: lines of test.txt.
    num_test_with_depth: test lines with a depth path.
    num_test_with_pose: test lines with a pose.
    decoded: frame decodes done (each training frame about once).
    dropped: rgb path -> reason, for every frame that could not be used.
    seconds: wall time.
    threads: worker processes used.
    warnings: the warnings printed.
  """
  data_dir: str
  folder: str
  num_listed: int = 0
  num_frames: int = 0
  num_train_frames: int = 0
  num_planned: int = 0
  num_static_skipped: int = 0
  num_train: int = 0
  num_val: int = 0
  num_test: int = 0
  num_test_with_depth: int = 0
  num_test_with_pose: int = 0
  decoded: int = 0
  dropped: Dict[str, str] = dataclasses.field(default_factory=dict)
  seconds: float = 0.0
  threads: int = 1
  warnings: List[str] = dataclasses.field(default_factory=list)

  @property
  def frames_per_second(self) -> float:
    """Source frames (every listed frame: decoded, or checked as a test frame) per second."""
    return self.num_listed / max(self.seconds, 1e-9)

  @property
  def decoded_per_second(self) -> float:
    return self.decoded / max(self.seconds, 1e-9)


# ----------------------------------------------------------------------------------------------
# Worker side (module-level functions: they must pickle for the pool).

_UNDISTORT_CACHE: Dict[Tuple, Tuple[np.ndarray, np.ndarray]] = {}


def _undistort(image: np.ndarray, settings: Dict[str, Any]) -> np.ndarray:
  """Removes lens distortion, keeping K as the output camera (cv2 remap, bilinear)."""
  key = (image.shape, tuple(settings['intrinsics_src'].ravel()), settings['distortion'])
  if key not in _UNDISTORT_CACHE:
    h, w = image.shape[:2]
    _UNDISTORT_CACHE[key] = cv2.initUndistortRectifyMap(
        settings['intrinsics_src'], np.array(settings['distortion']), None,
        settings['intrinsics_src'], (w, h), cv2.CV_16SC2)
  map1, map2 = _UNDISTORT_CACHE[key]
  return cv2.remap(image, map1, map2, cv2.INTER_LINEAR)


def prepare_frame(image: np.ndarray, settings: Dict[str, Any]) -> np.ndarray:
  """Source frame -> output frame: optional undistortion, then the project's one resize."""
  if settings['distortion'] is not None:
    image = _undistort(image, settings)
  return data_format.resize_image(image, settings['width'], settings['height'])


def _check_files(paths: SequenceType[str]) -> List[Optional[str]]:
  return [data_format.check_image_file(p) for p in paths]


def _check_depths(paths: SequenceType[str]) -> List[Optional[str]]:
  return [data_format.check_depth_png(p) for p in paths]


def _process_task(task: Tuple[Dict[str, Any], Dict[int, str], List[Tuple[Tuple[int, ...], str]]]):
  """Decodes a run of frames once each and writes the snippets made of them.

  Returns:
    (frame ids written, {frame index: reason} of unusable frames, decodes done).
  """
  settings, paths, work = task
  resized: Dict[int, np.ndarray] = {}
  bad: Dict[int, str] = {}
  src_w, src_h = settings['source_size']
  for index in sorted(paths):
    path = paths[index]
    try:
      image = data_format.read_image(path)
    except data_format.FormatError as e:
      bad[index] = str(e)
      continue
    if image.shape[:2] != (src_h, src_w):
      bad[index] = (f'{path}: {image.shape[1]}x{image.shape[0]}, but the sequence is '
                    f'{src_w}x{src_h} (intrinsics are per sequence)')
      continue
    resized[index] = prepare_frame(image, settings)
  written = []
  for frame_indices, frame_id in work:
    if any(i in bad for i in frame_indices):
      continue
    strip = data_format.make_strip([resized[i] for i in frame_indices])
    data_format.write_snippet(settings['data_dir'], settings['folder'], frame_id, strip,
                              settings['intrinsics_out'])
    written.append(frame_id)
  return written, bad, len(paths)


# ----------------------------------------------------------------------------------------------
# Main side.


def _make_pool(num_threads: int):
  """A process pool, or None for one thread (work then runs in this process).

  Forks when TensorFlow is not loaded in this process (cheap start); otherwise spawns, since a
  forked copy of a process running TensorFlow's thread pools is not safe. A
  ProcessPoolExecutor, not multiprocessing.Pool: a worker that dies raises BrokenProcessPool
  instead of being restarted forever.
  """
  if num_threads <= 1:
    return None
  methods = multiprocessing.get_all_start_methods()
  method = 'fork' if 'fork' in methods and 'tensorflow' not in sys.modules else 'spawn'
  return concurrent.futures.ProcessPoolExecutor(num_threads,
                                                mp_context=multiprocessing.get_context(method))


def _map_chunks(pool, fn, items: List[Any], num_threads: int) -> List[Any]:
  """fn over items in chunks (in the pool if any); results in item order."""
  if not items:
    return []
  if pool is None:
    return list(fn(items))
  size = max(1, math.ceil(len(items) / (num_threads * 4)))
  chunks = [items[i:i + size] for i in range(0, len(items), size)]
  out: List[Any] = []
  for part in pool.map(fn, chunks):
    out.extend(part)
  return out


def _source_size(seq: Sequence) -> Tuple[int, int]:
  if seq.video_file:
    cap = video_lib.open_video(seq.video_file)
    size = (int(cap.get(cv2.CAP_PROP_FRAME_WIDTH)), int(cap.get(cv2.CAP_PROP_FRAME_HEIGHT)))
    cap.release()
    return size
  return data_format.image_size(seq.frames[0].rgb_file)


def _tasks(plan_work: List[Tuple[Tuple[int, ...], str]], frames: List[Frame],
           settings: Dict[str, Any], num_threads: int):
  """Contiguous runs of snippets, each with the paths of exactly the frames it needs."""
  n = len(plan_work)
  size = max(1, min(_MAX_TASK_SNIPPETS, math.ceil(n / max(1, 2 * num_threads))))
  for start in range(0, n, size):
    work = plan_work[start:start + size]
    needed = sorted({i for snippet, _ in work for i in snippet})
    yield settings, {i: frames[i].rgb_file for i in needed}, work


def _process_video_file(seq: Sequence, work: List[Tuple[Tuple[int, ...], str]],
                        test_frames: SequenceType[int], settings: Dict[str, Any],
                        reporter: Reporter, summary: Summary) -> List[str]:
  """One sequential pass over a video file: strips for the snippets, PNGs of the test frames.

  A video file cannot be split between processes without seeking (inexact in many codecs),
  so it is decoded here, in order, once; frames are released as soon as no snippet needs them.
  """
  last_use: Dict[int, int] = {}
  ends: Dict[int, List[int]] = {}
  for k, (snippet, _) in enumerate(work):
    for i in snippet:
      last_use[i] = max(last_use.get(i, -1), snippet[-1])
    ends.setdefault(snippet[-1], []).append(k)
  tests = set(test_frames)
  frames_dir = os.path.join(seq.list_dir, video_lib.VIDEO_FRAMES_DIR)
  if tests:
    os.makedirs(frames_dir, exist_ok=True)
  src_w, src_h = settings['source_size']
  resized: Dict[int, np.ndarray] = {}
  seen = set()
  written = []
  for index, image in video_lib.iterate_video(seq.video_file):
    seen.add(index)
    if image.shape[:2] != (src_h, src_w):
      summary.dropped[f'frame {index}'] = f'size {image.shape[1]}x{image.shape[0]} changed'
      continue
    if index in last_use:
      resized[index] = prepare_frame(image, settings)
      summary.decoded += 1
    if index in tests:
      out = os.path.join(frames_dir, seq.frames[index].stamp + '.png')
      cv2.imwrite(out, np.ascontiguousarray(image[..., ::-1]), [cv2.IMWRITE_PNG_COMPRESSION, 1])
    for k in ends.get(index, []):
      snippet, frame_id = work[k]
      if all(i in resized for i in snippet):
        strip = data_format.make_strip([resized[i] for i in snippet])
        data_format.write_snippet(settings['data_dir'], settings['folder'], frame_id, strip,
                                  settings['intrinsics_out'])
        written.append(frame_id)
    for i in [i for i in resized if last_use[i] <= index]:
      del resized[i]
  missing = [f'frame {i}' for i in range(len(seq.frames)) if i not in seen]
  reporter.warn_files(missing, 'video frames could not be decoded', 'their snippets are '
                      'dropped; re-encode the video')
  return written


def _check_depth_scale(frames: List[Frame], depth_scale: float, reporter: Reporter) -> None:
  """Warns when one test depth map's median is implausible indoors for --depth_scale."""
  for f in frames:
    if f.depth_rel is None:
      continue
    try:
      depth = data_format.read_depth_png(f.depth_file, depth_scale)
    except data_format.FormatError:
      continue
    valid = depth[depth > 0]
    if valid.size:
      median = float(np.median(valid))
      if not 0.3 <= median <= 12.0:
        reporter.warning(f'{f.depth_file}: median depth {median:.2f} m at --depth_scale='
                         f'{depth_scale:g} is implausible indoors; TUM uses 5000, OpenNI '
                         'millimetres 1000 (evaluation reads the scale from its own config)')
    return


def _write_record(data_dir: str, config: GenDataConfig, summary: 'Summary') -> None:
  """gen_data.json: the options and counts of the run, for whoever evaluates the test set."""
  record = {'config': dataclasses.asdict(config),
            'summary': {k: v for k, v in dataclasses.asdict(summary).items()
                        if k not in ('warnings',)}}
  path = os.path.join(data_dir, RECORD_NAME)
  with open(path + '.tmp', 'w') as f:
    json.dump(record, f, indent=2, sort_keys=True)
  os.replace(path + '.tmp', path)


def generate(config: GenDataConfig, reporter: Optional[Reporter] = None) -> Summary:
  """Runs gen_data: source sequence -> snippets, train.txt (val.txt) and test.txt.

  Args:
    config: what to read and write (dataset_dir and data_dir are required).
    reporter: progress and warning output; a default one prints to stdout/stderr.

  Returns:
    A Summary of the run.

  Raises:
    GenDataError: a fatal problem (missing lists, too few frames, bad depth format, ...); the
      message names the file or value and the fix.
  """
  start_time = time.perf_counter()
  reporter = reporter or Reporter()
  if not config.dataset_dir:
    raise GenDataError('--dataset_dir is required (a TUM RGB-D folder, a video or images)')
  if not config.data_dir:
    raise GenDataError('--data_dir (the output folder) is required')
  data_dir = os.path.abspath(config.data_dir)
  num_threads = config.num_threads or os.cpu_count() or 1

  try:
    if config.dataset_name == 'tum':
      seq = tum.load_tum_sequence(config.dataset_dir, config.max_difference, reporter)
    else:
      if not config.intrinsics:
        raise GenDataError('--dataset_name=video needs --intrinsics=fx,fy,cx,cy (pixels at '
                           'the source resolution; e.g. an X-tion at 640x480 is about '
                           '570,570,319.5,239.5)')
      seq = video_lib.load_video_sequence(config.dataset_dir, data_dir, config.depth_dir,
                                          config.video_fps, config.max_difference, reporter)
    k_src, distortion, is_preset = tum.camera_intrinsics(config.camera, config.intrinsics)
  except tum.SequenceError as e:
    raise GenDataError(str(e)) from None
  seq.intrinsics = k_src
  if config.undistort:
    if not any(distortion):
      reporter.info(f'--undistort: {config.camera if is_preset else "--intrinsics"} has no '
                    'distortion coefficients; frames are used as recorded')
    else:
      seq.distortion = tuple(distortion)
  elif any(distortion):
    reporter.info(f'{config.camera} frames carry lens distortion; they are used as recorded '
                  '(as vid2depth); pass --undistort to remove it with TUM\'s coefficients')

  summary = Summary(data_dir=data_dir, folder=seq.name, num_listed=len(seq.frames),
                    threads=num_threads)
  os.makedirs(data_dir, exist_ok=True)
  pool = _make_pool(num_threads)
  try:
    # 1. Drop unreadable frames before indexing (INTERFACES.md).
    if seq.video_file is None:
      reasons = _map_chunks(pool, _check_files, [f.rgb_file for f in seq.frames], num_threads)
      bad = [(f, r) for f, r in zip(seq.frames, reasons) if r is not None]
      for f, r in bad:
        summary.dropped[f.rgb_rel] = r
      reporter.warn_files([f'{f.rgb_rel} ({r})' for f, r in bad],
                          'rgb frames are unreadable and dropped before indexing',
                          're-extract or delete them; the other frames are used')
      frames = [f for f, r in zip(seq.frames, reasons) if r is None]
    else:
      frames = seq.frames
    summary.num_frames = len(frames)
    need = snippets_lib.min_frames(config.seq_length, config.sample_every)
    if len(frames) < need:
      raise GenDataError(
          f'{config.dataset_dir}: {len(frames)} readable frames, but one snippet of '
          f'--seq_length={config.seq_length} at --sample_every={config.sample_every} spans '
          f'{need}; lower --sample_every or --seq_length, or use a longer sequence')

    # 2. Source size and output intrinsics.
    try:
      src_w, src_h = _source_size(dataclasses.replace(seq, frames=frames))
      tum.check_preset_size(config.camera, is_preset, src_w, src_h, config.dataset_dir)
    except (data_format.FormatError, tum.SequenceError) as e:
      raise GenDataError(str(e)) from None
    k_out = data_format.scale_intrinsics(k_src, config.img_width / src_w,
                                         config.img_height / src_h)

    # 3. The split.
    plan = snippets_lib.plan_split(len(frames), config.seq_length, config.sample_every,
                                   config.test_split, config.test_fraction)
    summary.num_train_frames = len(plan.train_frames)
    summary.num_planned = len(plan.snippets)
    if not plan.snippets:
      raise GenDataError(f'{config.dataset_dir}: the {config.test_split} split leaves '
                         f'{len(plan.train_frames)} training frames, fewer than one snippet '
                         f'of {config.seq_length}; lower --sample_every or use a longer sequence')
    tpos = snippets_lib.target_position(config.seq_length)
    work = []
    for snippet in plan.snippets:
      if config.static_min_translation > 0:
        moved = snippets_lib.translation_between(frames[snippet[0]].pose,
                                                 frames[snippet[-1]].pose)
        if moved is not None and moved < config.static_min_translation:
          summary.num_static_skipped += 1
          continue
      work.append((snippet, frames[snippet[tpos]].stamp))
    if not work:
      raise GenDataError(f'{config.dataset_dir}: every one of the {len(plan.snippets)} snippets '
                         f'is static (camera moves less than --static_min_translation='
                         f'{config.static_min_translation} m); lower it or set it to 0')
    if summary.num_static_skipped:
      reporter.info(f'skipped {summary.num_static_skipped} static snippets (camera moved less '
                    f'than {config.static_min_translation} m)')
    rng = np.random.RandomState(config.val_seed)
    is_val = {frame_id: rng.random_sample() < config.val_fraction for _, frame_id in work}

    # 4. Snippets.
    settings = dict(data_dir=data_dir, folder=seq.name, width=config.img_width,
                    height=config.img_height, source_size=(src_w, src_h), intrinsics_src=k_src,
                    intrinsics_out=k_out, distortion=seq.distortion)
    reporter.info(f'{seq.name}: {len(frames)} frames, {len(plan.train_frames)} training frames '
                  f'-> {len(work)} snippets of {config.seq_length} at '
                  f'{config.img_width}x{config.img_height}, {len(plan.test_frames)} test frames '
                  f'({config.test_split}); {num_threads} threads')
    written: List[str] = []
    if seq.video_file:
      written = _process_video_file(seq, work, plan.test_frames, settings, reporter, summary)
    else:
      tasks = list(_tasks(work, frames, settings, num_threads))
      results = (map(_process_task, tasks) if pool is None else
                 (f.result() for f in concurrent.futures.as_completed(
                     [pool.submit(_process_task, t) for t in tasks])))
      last_print = time.perf_counter()
      bad_frames: Dict[int, str] = {}
      for ids, bad, decoded in results:
        written.extend(ids)
        bad_frames.update(bad)
        summary.decoded += decoded
        now = time.perf_counter()
        if now - last_print > _PROGRESS_SECONDS:
          last_print = now
          elapsed = now - start_time
          reporter.info(f'{len(written)}/{len(work)} snippets, {summary.decoded} frames decoded, '
                        f'{summary.decoded / elapsed:.1f} decoded frames/s, {num_threads} threads')
      for index, reason in sorted(bad_frames.items()):
        summary.dropped[frames[index].rgb_rel] = reason
      reporter.warn_files([frames[i].rgb_rel for i in sorted(bad_frames)],
                          'training frames could not be decoded; their snippets are dropped',
                          f'first: {bad_frames[min(bad_frames)]}' if bad_frames else '')

    # 5. Depth of the test frames: header checks only.
    tests = [frames[i] for i in plan.test_frames]
    with_depth = [f for f in tests if f.depth_file]
    depth_reasons = _map_chunks(pool, _check_depths, [f.depth_file for f in with_depth],
                                num_threads)
  except BrokenProcessPool as e:
    raise GenDataError(f'a gen_data worker process died ({e}); rerun with --num_threads=1 to '
                       'see its error') from None
  finally:
    if pool is not None:
      pool.shutdown(wait=True, cancel_futures=True)

  unusable = []
  for f, reason in zip(with_depth, depth_reasons):
    if reason is None:
      continue
    if reason.startswith('not a 16-bit'):
      raise GenDataError(f'{f.depth_file}: depth must be a 16-bit PNG (metres x '
                         f'--depth_scale={config.depth_scale:g}), but it is {reason[6:]}; '
                         'point --depth_dir / depth.txt at the raw 16-bit depth')
    unusable.append(f'{f.depth_rel} ({reason})')
    f.depth_rel = None
  reporter.warn_files(unusable, 'depth PNGs of test frames are unreadable',
                      'their test lines get depth "-"')

  _check_depth_scale(with_depth, config.depth_scale, reporter)

  # 6. Lists. Snippets keep the split's order, whatever order the workers finished in.
  done = set(written)
  ordered = [frame_id for _, frame_id in work if frame_id in done]
  train = [(seq.name, fid) for fid in ordered if not is_val[fid]]
  val = [(seq.name, fid) for fid in ordered if is_val[fid]]
  data_format.write_split_list(os.path.join(data_dir, data_format.TRAIN_LIST_NAME), train)
  val_path = os.path.join(data_dir, data_format.VAL_LIST_NAME)
  if config.val_fraction > 0:
    data_format.write_split_list(val_path, val)
  elif os.path.exists(val_path):
    os.remove(val_path)  # A stale val.txt from an earlier run would contradict this one.
  test_lines = [data_format.TestFrame(timestamp=f.stamp, rgb_path=f.rgb_rel,
                                      depth_path=f.depth_rel, pose=f.pose) for f in tests]
  for t in test_lines:
    for p in (t.rgb_path, t.depth_path or ''):
      if any(c.isspace() for c in p):
        raise GenDataError(f'{p}: test.txt paths cannot contain spaces; rename the files')
  data_format.write_test_list(os.path.join(data_dir, data_format.TEST_LIST_NAME), seq.list_dir,
                              test_lines)
  summary.num_train, summary.num_val = len(train), len(val)
  summary.num_test = len(test_lines)
  summary.num_test_with_depth = sum(t.depth_path is not None for t in test_lines)
  summary.num_test_with_pose = sum(t.pose is not None for t in test_lines)
  summary.seconds = time.perf_counter() - start_time
  summary.warnings = list(reporter.warnings)
  if not written:
    raise GenDataError(f'{config.dataset_dir}: no snippet could be written (every one contains '
                       'an unreadable frame); see the warnings above')
  _write_record(data_dir, config, summary)
  reporter.info(
      f'wrote {len(written)} snippets (train {len(train)}, val {len(val)}) to '
      f'{os.path.join(data_dir, seq.name)} and {len(test_lines)} test frames '
      f'({summary.num_test_with_depth} with depth, {summary.num_test_with_pose} with pose) in '
      f'{summary.seconds:.1f} s: {summary.frames_per_second:.1f} source frames/s, '
      f'{summary.decoded} decoded ({summary.decoded_per_second:.1f} decoded frames/s), '
      f'{num_threads} threads' + (f'; {len(summary.dropped)} frames dropped'
                                  if summary.dropped else ''))
  return summary
