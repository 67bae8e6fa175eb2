"""gen_data's engine: split a sequence, cut and write vid2depth snippets, write the lists.

Output (spec section 1 plus the test list, INTERFACES.md):
  <data_dir>/<folder>/<frame_id>.jpg      horizontal strip of seq_length frames (PIL JPEG)
  <data_dir>/<folder>/<frame_id>_cam.txt  K scaled to img_width x img_height
  <data_dir>/<folder>/<frame_id>_rot.txt  --rectify only: the rotation removed per strip frame
  <data_dir>/<folder>/<frame_id>_trans.txt  --rectify=estimated only: the unit direction of the
                                          translation per strip frame and its length in units
                                          of the target's mean inverse depth (zero where unknown)
  <data_dir>/train.txt (and val.txt)      `<folder> <frame_id>` per snippet
  <data_dir>/test.txt                     format.write_test_list
  <data_dir>/gen_data.json                the options and counts of the run (depth_scale, ...)
frame_id is the target frame's rgb timestamp, so snippets and test.txt name frames alike (plus
`_s<N>` for a snippet of --snippet_stride N > 1). Several sequences (--dataset_dir=A,B) each get
their own folder (the sequence name, `_2`, `_3`, ... added where two names coincide), are split
on their own, and each writes its own block of test.txt.

--rectify (weak rectification, gen_data/rectify.py) warps each non-middle frame of a strip at
source resolution, after undistortion and before the one resize, by K_src R_mi K_src^-1: the
rotation is estimated there (so K_src is the camera it was estimated with), the interpolation
blur of the warp is then shrunk by the downsampling, and K_src is exact where the scaled K is
not (the scaling has no half-pixel term). A frame serves several snippets with a different
middle frame each, so it is warped per snippet; the middle frame is not warped.

OpenCV is used only for single-threaded calls (imwrite, remap maps; frames are decoded with PIL,
by format.read_image): once OpenCV's thread pool has started in a process, forked children that
touch it deadlock.

Speed: PNG decoding dominates, so each worker process owns a contiguous run of snippets and
decodes each of its frames once, although a frame appears in up to seq_length snippets (only the
seq_length - 1 frames shared by two neighbouring runs are decoded twice). Test frames are
checked (signature and end marker, O(1)) but not decoded. No TensorFlow here: the pool forks.
"""

import concurrent.futures
from concurrent.futures.process import BrokenProcessPool
import dataclasses
import math
import multiprocessing
import os
import sys
import time
from typing import Any, Dict, List, Optional, Sequence as SequenceType, Tuple

import cv2
import numpy as np

from gen_data import rectify as rectify_lib
from gen_data import snippets as snippets_lib
from gen_data import tum
from gen_data import video as video_lib
from gen_data.common import Frame, GenDataError, Reporter, Sequence
from vid2depth_indoor import output_dirs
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
    folder: the sub-folder holding the strips (the sequence name; comma-separated for several
      sequences).
    num_sequences: source sequences.
    num_listed: frames the source lists.
    num_frames: readable frames (the ones indexed).
    num_train_frames: training frames (index % sample_every == 0, outside a test block).
    num_planned: snippets the split defines.
    num_static_skipped: snippets skipped as static (--static_min_translation).
    num_rectify_skipped: snippets skipped by --rectify=groundtruth (a frame without a pose).
    rotations_groundtruth: non-middle strip frames rectified with a ground-truth rotation.
    rotations_estimated: non-middle strip frames rectified with an estimated rotation.
    rotations_pure_rotation: of those, the ones the pure-rotation model gave (no parallax).
    rotations_fallback: --rectify=estimated pairs with too few inliers, left unrotated.
    num_train: snippets in train.txt.
    num_val: snippets in val.txt.
    num_test: lines of test.txt.
    num_test_with_depth: test lines with a depth path.
    num_test_with_pose: test lines with a pose.
    num_test_depth_wrong_size: test frames whose depth PNG is not their colour frame's size
      (listed with depth '-').
    decoded: frame decodes done (each training frame about once).
    dropped: rgb path -> reason, for every frame that could not be used.
    seconds: wall time.
    threads: worker processes used.
    warnings: the warnings printed.
  """
  data_dir: str
  folder: str
  num_sequences: int = 1
  num_listed: int = 0
  num_frames: int = 0
  num_train_frames: int = 0
  num_planned: int = 0
  num_static_skipped: int = 0
  num_rectify_skipped: int = 0
  rotations_groundtruth: int = 0
  rotations_estimated: int = 0
  rotations_pure_rotation: int = 0
  rotations_fallback: int = 0
  num_train: int = 0
  num_val: int = 0
  num_test: int = 0
  num_test_with_depth: int = 0
  num_test_with_pose: int = 0
  num_test_depth_wrong_size: int = 0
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

  def add_rotation_counts(self, counts: Dict[str, int]) -> None:
    """Adds a worker's {'essential', 'rotation', 'fallback', 'groundtruth': n} counts."""
    self.rotations_groundtruth += counts.get('groundtruth', 0)
    self.rotations_estimated += counts.get('essential', 0) + counts.get('rotation', 0)
    self.rotations_pure_rotation += counts.get('rotation', 0)
    self.rotations_fallback += counts.get('fallback', 0)

  def rotation_note(self) -> str:
    """'; rotations: ...' for the progress and summary lines ('' without rectification)."""
    done = []
    if self.rotations_groundtruth:
      done.append(f'{self.rotations_groundtruth} from ground truth')
    if self.rotations_estimated or self.rotations_fallback:
      done.append(f'{self.rotations_estimated} estimated ({self.rotations_pure_rotation} by the '
                  f'pure-rotation model), {self.rotations_fallback} fell back to identity')
    if self.num_rectify_skipped:
      done.append(f'{self.num_rectify_skipped} snippets skipped without a pose')
    return '; rotations: ' + ', '.join(done) if done else ''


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


def source_frame(image: np.ndarray, settings: Dict[str, Any]) -> np.ndarray:
  """Decoded frame -> the frame K_src describes: undistorted where the sequence is."""
  if settings['distortion'] is not None:
    image = _undistort(image, settings)
  return image


def prepare_frame(image: np.ndarray, settings: Dict[str, Any]) -> np.ndarray:
  """Source frame -> output frame: optional undistortion, then the project's one resize."""
  return data_format.resize_image(source_frame(image, settings), settings['width'],
                                  settings['height'])


def snippet_frames(snippet: Tuple[int, ...], resized: Dict[int, np.ndarray],
                   sources: Dict[int, np.ndarray], settings: Dict[str, Any],
                   rotations: Optional[np.ndarray], estimator: Optional[rectify_lib.PairEstimator],
                   counts: Dict[str, int]
                   ) -> Tuple[List[np.ndarray], Optional[np.ndarray], Optional[np.ndarray]]:
  """The output frames of one snippet, weakly rectified where settings['rectify'] asks.

  Args:
    snippet: S frame indices in time order; the middle one (target_position) is the target m.
    resized: index -> output frame uint8 [h, w, 3] (prepare_frame).
    sources: index -> source frame uint8 [H, W, 3] (source_frame); read only when rectifying.
    settings: the run's settings (rectify, intrinsics_src, width, height).
    rotations: 'groundtruth': R_mi float [S, 3, 3] of this snippet; None to estimate them.
    estimator: 'estimated': the PairEstimator of this run of frames.
    counts: incremented per non-middle frame: 'essential', 'rotation' or 'fallback'.

  Returns:
    (S frames uint8 [h, w, 3], the rotations removed float64 [S, 3, 3] or None for 'none', and
    for 'estimated' the essential matrices' translations float64 [S, 4], per frame the unit
    direction of t_mi and its length (rectify.RotationEstimate.length), zero where none was
    estimated, else None). Frame i is resize(rectify_image(source_i, K_src, R_mi));
    the middle one is resized[m].
  """
  if settings['rectify'] == 'none':
    return [resized[i] for i in snippet], None, None
  middle = snippet[snippets_lib.target_position(len(snippet))]
  translations = None
  if rotations is None:
    estimated, directions = [], []
    for i in snippet:
      if i == middle:
        estimated.append(np.eye(3))
        directions.append(np.zeros(4))
        continue
      estimate = estimator.estimate(i, sources[i], middle, sources[middle])
      counts[estimate.method] = counts.get(estimate.method, 0) + 1
      estimated.append(estimate.rotation)
      directions.append(np.zeros(4) if estimate.translation is None else
                        np.r_[estimate.translation, estimate.length])
    rotations = np.stack(estimated)
    translations = np.stack(directions)
  frames = [resized[i] if i == middle else data_format.resize_image(
      rectify_lib.rectify_image(sources[i], settings['intrinsics_src'], r), settings['width'],
      settings['height']) for i, r in zip(snippet, rotations)]
  return frames, np.asarray(rotations, dtype=np.float64), translations


def _check_files(paths: SequenceType[str]) -> List[Optional[str]]:
  return [data_format.check_image_file(p) for p in paths]


DEPTH_SIZE_MISMATCH = 'size'  # _check_depths' reason prefix for a depth map of another size


def _check_depths(items: SequenceType[Tuple[str, Optional[str], Optional[Tuple[int, int]]]]
                  ) -> List[Optional[str]]:
  """Header checks of test frames' depth PNGs: None where usable, else the reason.

  Each item is (depth PNG, its colour frame's file or None, the colour frame's size or None:
  read from the file's header then). A depth map of another size than its colour frame is not
  registered to it (the reason then starts with DEPTH_SIZE_MISMATCH).
  """
  reasons: List[Optional[str]] = []
  for depth_path, rgb_path, rgb_size in items:
    reason = data_format.check_depth_png(depth_path)
    if reason is None:
      try:
        depth_size = data_format.image_size(depth_path)
        rgb_size = rgb_size or data_format.image_size(rgb_path)
      except data_format.FormatError:
        rgb_size = depth_size = None  # An unreadable colour frame is dropped elsewhere.
      if depth_size != rgb_size:
        reason = (f'{DEPTH_SIZE_MISMATCH} {depth_size[0]}x{depth_size[1]}, its colour frame '
                  f'{rgb_size[0]}x{rgb_size[1]}')
    reasons.append(reason)
  return reasons


def _process_task(task: Tuple[Dict[str, Any], Dict[int, str], List[Tuple[Tuple[int, ...], str]],
                              Dict[str, np.ndarray]]):
  """Decodes a run of frames once each and writes the snippets made of them.

  The task is (settings, {frame index: path}, [(snippet, frame_id)], {frame_id: ground-truth
  R_mi [S, 3, 3]} (--rectify=groundtruth only)).

  Returns:
    (frame ids written, {frame index: reason} of unusable frames, decodes done, rotation counts
    {'essential' | 'rotation' | 'fallback' | 'groundtruth': n}).
  """
  settings, paths, work, gt_rotations = task
  rectify = settings['rectify'] != 'none'
  estimator = (rectify_lib.PairEstimator(settings['intrinsics_src'])
               if settings['rectify'] == 'estimated' else None)
  counts: Dict[str, int] = {}
  sources: Dict[int, np.ndarray] = {}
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
    image = source_frame(image, settings)
    if rectify:
      sources[index] = image
    resized[index] = data_format.resize_image(image, settings['width'], settings['height'])
  written = []
  for frame_indices, frame_id in work:
    if any(i in bad for i in frame_indices):
      continue
    _write_strip(frame_indices, frame_id, resized, sources, settings, gt_rotations.get(frame_id),
                 estimator, counts)
    written.append(frame_id)
  return written, bad, len(paths), counts


def _write_strip(frame_indices: Tuple[int, ...], frame_id: str, resized: Dict[int, np.ndarray],
                 sources: Dict[int, np.ndarray], settings: Dict[str, Any],
                 gt_rotation: Optional[np.ndarray],
                 estimator: Optional[rectify_lib.PairEstimator], counts: Dict[str, int]) -> None:
  """Writes one snippet's strip and K (and, rectified, its `_rot.txt`; estimated, `_trans.txt`)."""
  frames, rotations, translations = snippet_frames(frame_indices, resized, sources, settings, gt_rotation,
                                     estimator, counts)
  data_format.write_snippet(settings['data_dir'], settings['folder'], frame_id,
                            data_format.make_strip(frames), settings['intrinsics_out'],
                            quality=settings['jpeg_quality'])
  if rotations is not None:
    data_format.write_rotations(settings['data_dir'], settings['folder'], frame_id, rotations)
    if translations is not None:
      data_format.write_translations(settings['data_dir'], settings['folder'], frame_id,
                                     translations[:, :3], translations[:, 3])
    if gt_rotation is not None:
      counts['groundtruth'] = counts.get('groundtruth', 0) + len(frame_indices) - 1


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
  pool = concurrent.futures.ProcessPoolExecutor(num_threads,
                                                mp_context=multiprocessing.get_context(method))
  # The first job forks every worker now, before this process runs any threaded OpenCV call
  # (a video's decoding and rectification run here; a child forked after that could deadlock).
  pool.submit(int).result()
  return pool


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
           settings: Dict[str, Any], num_threads: int,
           gt_rotations: Dict[str, np.ndarray]):
  """Contiguous runs of snippets, each with the paths of exactly the frames it needs."""
  n = len(plan_work)
  size = max(1, min(_MAX_TASK_SNIPPETS, math.ceil(n / max(1, 2 * num_threads))))
  for start in range(0, n, size):
    work = plan_work[start:start + size]
    needed = sorted({i for snippet, _ in work for i in snippet})
    yield (settings, {i: frames[i].rgb_file for i in needed}, work,
           {fid: gt_rotations[fid] for _, fid in work if fid in gt_rotations})


def _process_video_file(seq: Sequence, work: List[Tuple[Tuple[int, ...], str]],
                        test_frames: SequenceType[int], settings: Dict[str, Any],
                        reporter: Reporter, summary: Summary,
                        gt_rotations: Dict[str, np.ndarray]) -> List[str]:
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
  sources: Dict[int, np.ndarray] = {}
  estimator = (rectify_lib.PairEstimator(settings['intrinsics_src'])
               if settings['rectify'] == 'estimated' else None)
  counts: Dict[str, int] = {}
  seen = set()
  written = []
  for index, image in video_lib.iterate_video(seq.video_file):
    seen.add(index)
    if image.shape[:2] != (src_h, src_w):
      summary.dropped[f'frame {index}'] = f'size {image.shape[1]}x{image.shape[0]} changed'
      continue
    if index in last_use:
      source = source_frame(image, settings)
      if settings['rectify'] != 'none':
        sources[index] = source
      resized[index] = data_format.resize_image(source, settings['width'], settings['height'])
      summary.decoded += 1
    if index in tests:
      out = os.path.join(frames_dir, seq.frames[index].stamp + '.png')
      cv2.imwrite(out, np.ascontiguousarray(image[..., ::-1]), [cv2.IMWRITE_PNG_COMPRESSION, 1])
    for k in ends.get(index, []):
      snippet, frame_id = work[k]
      if all(i in resized for i in snippet):
        _write_strip(snippet, frame_id, resized, sources, settings, gt_rotations.get(frame_id),
                     estimator, counts)
        written.append(frame_id)
    for i in [i for i in resized if last_use[i] <= index]:
      del resized[i]
      sources.pop(i, None)
      if estimator is not None:
        estimator.forget(i)
  summary.add_rotation_counts(counts)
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
  """gen_data.json: the options and counts of the run, for whoever evaluates the test set, and
  the settings a rerun is checked against (output_dirs.py)."""
  try:
    output_dirs.write_record(
        data_dir, RECORD_NAME, 'gen_data', record_settings(config), complete=True,
        folders=summary.folder.split(','), config=dataclasses.asdict(config),
        summary={k: v for k, v in dataclasses.asdict(summary).items() if k not in ('warnings',)})
  except output_dirs.OutputDirError as e:
    raise GenDataError(str(e)) from None


def _record_files(data_dir: str, paths: List[str]) -> None:
  """Lists paths (relative to data_dir, or absolute) in gen_data's files record."""
  try:
    output_dirs.record_files(data_dir, RECORD_NAME, paths)
  except output_dirs.OutputDirError as e:
    raise GenDataError(str(e)) from None


# GenDataConfig fields that do not change the output (not compared on a rerun).
_UNRECORDED_FIELDS = ('data_dir', 'num_threads', 'overwrite')


def record_settings(config: GenDataConfig) -> Dict[str, Any]:
  """The settings that made a --data_dir (its gen_data.json 'settings'): paths made absolute."""
  settings = {k: v for k, v in dataclasses.asdict(config).items() if k not in _UNRECORDED_FIELDS}
  settings['dataset_dir'] = ','.join(os.path.abspath(d) for d in config.dataset_dirs())
  if config.depth_dir:
    settings['depth_dir'] = os.path.abspath(config.depth_dir)
  return settings


def owned_files(data_dir: str, record: Optional[Dict[str, Any]],
                folders: SequenceType[str] = ()) -> List[str]:
  """gen_data's files in a data_dir written before files records existed (output_dirs.py): the
  lists, the strips of the recorded folders and of `folders` (.jpg, _cam.txt, _rot.txt,
  _trans.txt), a
  video's test frames. A data_dir with gen_data.files lists its own files there instead."""
  names = list(folders) + [f for f in ((record or {}).get('folders') or [])
                           if isinstance(f, str) and f and os.sep not in f and f not in folders]
  files = [os.path.join(data_dir, n) for n in (data_format.TRAIN_LIST_NAME,
                                               data_format.VAL_LIST_NAME,
                                               data_format.TEST_LIST_NAME)
           if os.path.isfile(os.path.join(data_dir, n))]
  for name in names:
    files += output_dirs.files_matching(data_dir, name,
                                        ('.jpg', '_cam.txt', '_rot.txt', '_trans.txt'))
  files += output_dirs.files_matching(data_dir, video_lib.VIDEO_FRAMES_DIR, ('.png',))
  return files


def _load_sequence(dataset_dir: str, config: GenDataConfig, data_dir: str,
                   reporter: Reporter) -> Sequence:
  """Reads one source (TUM folder, video file or image folder) into a Sequence."""
  try:
    if config.dataset_name == 'tum':
      return tum.load_tum_sequence(dataset_dir, config.max_difference, reporter)
    if not config.intrinsics:
      raise GenDataError('--dataset_name=video needs --intrinsics=fx,fy,cx,cy (pixels at '
                         'the source resolution; e.g. an X-tion at 640x480 is about '
                         '570,570,319.5,239.5)')
    return video_lib.load_video_sequence(dataset_dir, data_dir, config.depth_dir,
                                         config.video_fps, config.max_difference, reporter)
  except tum.SequenceError as e:
    raise GenDataError(str(e)) from None


def _check_listable(source: str, seq: Sequence, folder: str) -> None:
  """Refuses names the lists cannot hold, before anything is written (GenDataError).

  train.txt holds a folder name with spaces (format.check_folder_name), but test.txt's lines
  are white-space separated: a frame or depth path with white space in it (relative to the
  sequence folder, which itself may hold spaces) cannot be listed.
  """
  try:
    data_format.check_folder_name(folder, f'--dataset_dir={source}')
  except data_format.FormatError as e:
    raise GenDataError(str(e)) from None
  for f in seq.frames:
    for path in (f.rgb_rel, f.depth_rel or ''):
      if any(c.isspace() for c in path):
        raise GenDataError(f'{os.path.join(seq.list_dir, path)}: test.txt lists frames by '
                           f'their path relative to {seq.list_dir}, and this one holds white '
                           'space; rename the file or folder (the sequence folder itself may '
                           'hold spaces)')


def folder_names(names: SequenceType[str]) -> List[str]:
  """Distinct output folders for the sequences' names: a repeat gets `_2`, `_3`, ... added."""
  out: List[str] = []
  for name in names:
    candidate, k = name, 1
    while candidate in out or (candidate != name and candidate in names):
      k += 1
      candidate = f'{name}_{k}'
    out.append(candidate)
  return out


def _groundtruth_rotations(work: List[Tuple[Tuple[int, ...], str]], frames: List[Frame],
                           tpos: int) -> Tuple[List[Tuple[Tuple[int, ...], str]],
                                               Dict[str, np.ndarray], int]:
  """--rectify=groundtruth: R_mi [S, 3, 3] per snippet from the poses; snippets lacking one skip.

  Returns:
    (the snippets kept, {frame_id: rotations}, snippets skipped for a frame without a pose).
  """
  kept, rotations, skipped = [], {}, 0
  for snippet, frame_id in work:
    poses = [frames[i].pose for i in snippet]
    if any(p is None for p in poses):
      skipped += 1
      continue
    r = np.stack([rectify_lib.rotation_from_poses(poses[tpos], p) for p in poses])
    r[tpos] = np.eye(3)  # R_wm^T R_wm, exactly
    rotations[frame_id] = r
    kept.append((snippet, frame_id))
  return kept, rotations, skipped


def _generate_sequence(source: str, seq: Sequence, folder: str, config: GenDataConfig,
                       data_dir: str, pool, num_threads: int, is_preset: bool,
                       rng: np.random.RandomState, reporter: Reporter, summary: Summary,
                       start_time: float) -> Tuple[List[Tuple[str, bool]], List[Frame]]:
  """Splits one sequence and writes its strips; adds its counts to summary.

  Args:
    source: the --dataset_dir entry (for messages).
    seq: the loaded sequence (intrinsics and distortion set).
    folder: its output folder name.

  Returns:
    ([(frame_id, is_val)] of the snippets written, in the split's order; its test frames, with
    unreadable depth PNGs set to depth '-').
  """
  several = summary.num_sequences > 1
  k_src = seq.intrinsics
  # 1. Drop unreadable frames before indexing (INTERFACES.md).
  if seq.video_file is None:
    reasons = _map_chunks(pool, _check_files, [f.rgb_file for f in seq.frames], num_threads)
    bad = [(f, r) for f, r in zip(seq.frames, reasons) if r is not None]
    for f, r in bad:
      summary.dropped[f'{folder}/{f.rgb_rel}' if several else f.rgb_rel] = r
    reporter.warn_files([f'{f.rgb_rel} ({r})' for f, r in bad],
                        'rgb frames are unreadable and dropped before indexing',
                        're-extract or delete them; the other frames are used')
    frames = [f for f, r in zip(seq.frames, reasons) if r is None]
  else:
    frames = seq.frames
  summary.num_listed += len(seq.frames)
  summary.num_frames += len(frames)
  strides = config.snippet_strides()
  need = snippets_lib.min_frames(config.seq_length, config.sample_every, min(strides))
  if len(frames) < need:
    raise GenDataError(
        f'{source}: {len(frames)} readable frames, but one snippet of '
        f'--seq_length={config.seq_length} at --sample_every={config.sample_every} '
        + (f'and --snippet_stride={min(strides)} ' if min(strides) > 1 else '') +
        f'spans {need}; lower --sample_every or --seq_length, or use a longer sequence')

  # 2. Source size and output intrinsics.
  try:
    src_w, src_h = _source_size(dataclasses.replace(seq, frames=frames))
    tum.check_preset_size(config.camera, is_preset, src_w, src_h, source)
    tum.check_source_intrinsics(k_src, config.camera, config.intrinsics, src_w, src_h, source)
  except (data_format.FormatError, tum.SequenceError) as e:
    raise GenDataError(str(e)) from None
  k_out = data_format.scale_intrinsics(k_src, config.img_width / src_w,
                                       config.img_height / src_h)

  # 3. The split.
  plan = snippets_lib.plan_split(len(frames), config.seq_length, config.sample_every,
                                 config.test_split, config.test_fraction, strides)
  summary.num_train_frames += len(plan.train_frames)
  summary.num_planned += len(plan.snippets)
  if not plan.snippets:
    raise GenDataError(f'{source}: the {config.test_split} split leaves '
                       f'{len(plan.train_frames)} training frames, fewer than one snippet '
                       f'of {config.seq_length}; lower --sample_every or use a longer sequence')
  tpos = snippets_lib.target_position(config.seq_length)
  work = []
  static_skipped = 0
  for snippet, stride in zip(plan.snippets, plan.strides):
    if config.static_min_translation > 0:
      moved = snippets_lib.translation_between(frames[snippet[0]].pose,
                                               frames[snippet[-1]].pose)
      if moved is not None and moved < config.static_min_translation:
        static_skipped += 1
        continue
    work.append((snippet, snippets_lib.snippet_name(frames[snippet[tpos]].stamp, stride)))
  summary.num_static_skipped += static_skipped
  if not work:
    raise GenDataError(f'{source}: every one of the {len(plan.snippets)} snippets '
                       f'is static (camera moves less than --static_min_translation='
                       f'{config.static_min_translation} m); lower it or set it to 0')
  if static_skipped:
    reporter.info(f'skipped {static_skipped} static snippets (camera moved less '
                  f'than {config.static_min_translation} m)')
  gt_rotations: Dict[str, np.ndarray] = {}
  if config.rectify == 'groundtruth':
    if not any(f.pose is not None for f in frames):
      raise GenDataError(f'{source}: --rectify=groundtruth needs ground-truth poses, but no '
                         f'frame has one within --max_difference={config.max_difference} s '
                         f'({tum.GROUNDTRUTH} missing or empty); use --rectify=estimated')
    work, gt_rotations, rectify_skipped = _groundtruth_rotations(work, frames, tpos)
    summary.num_rectify_skipped += rectify_skipped
    if rectify_skipped:
      reporter.warning(f'{source}: {rectify_skipped} snippets have a frame without a '
                       f'ground-truth pose within {config.max_difference} s and are skipped '
                       '(--rectify=groundtruth); use --rectify=estimated to keep them')
    if not work:
      raise GenDataError(f'{source}: --rectify=groundtruth: every snippet has a frame without '
                         'a ground-truth pose; use --rectify=estimated')
  is_val = [rng.random_sample() < config.val_fraction for _ in work]

  # 4. Snippets.
  settings = dict(data_dir=data_dir, folder=folder, width=config.img_width,
                  height=config.img_height, source_size=(src_w, src_h), intrinsics_src=k_src,
                  intrinsics_out=k_out, distortion=seq.distortion, rectify=config.rectify,
                  jpeg_quality=config.jpeg_quality)
  options = []
  if strides != (1,):
    options.append(f'snippet stride {",".join(map(str, strides))}')
  if config.rectify != 'none':
    options.append(f'rectify {config.rectify}')
  reporter.info(f'{folder}: {len(frames)} frames, {len(plan.train_frames)} training frames '
                f'-> {len(work)} snippets of {config.seq_length} at '
                f'{config.img_width}x{config.img_height}'
                + (f' ({", ".join(options)})' if options else '') +
                f', {len(plan.test_frames)} test frames '
                f'({config.test_split}); {num_threads} threads')
  # Listed in gen_data's files record before they are written (output_dirs.record_files).
  _record_files(data_dir, [os.path.join(folder, fid + ending) for _, fid in work
                           for ending in ('.jpg', '_cam.txt')
                           + (('_rot.txt',) if config.rectify != 'none' else ())
                           + (('_trans.txt',) if config.rectify == 'estimated' else ())]
                + ([os.path.join(seq.list_dir, video_lib.VIDEO_FRAMES_DIR,
                                 frames[i].stamp + '.png') for i in plan.test_frames]
                   if seq.video_file else []))
  written: List[str] = []
  if seq.video_file:
    written = _process_video_file(seq, work, plan.test_frames, settings, reporter, summary,
                                  gt_rotations)
  else:
    tasks = list(_tasks(work, frames, settings, num_threads, gt_rotations))
    results = (map(_process_task, tasks) if pool is None else
               (f.result() for f in concurrent.futures.as_completed(
                   [pool.submit(_process_task, t) for t in tasks])))
    last_print = time.perf_counter()
    bad_frames: Dict[int, str] = {}
    for ids, bad, decoded, counts in results:
      written.extend(ids)
      bad_frames.update(bad)
      summary.decoded += decoded
      summary.add_rotation_counts(counts)
      now = time.perf_counter()
      if now - last_print > _PROGRESS_SECONDS:
        last_print = now
        elapsed = now - start_time
        reporter.info(f'{len(written)}/{len(work)} snippets, {summary.decoded} frames decoded, '
                      f'{summary.decoded / elapsed:.1f} decoded frames/s, {num_threads} threads'
                      + summary.rotation_note())
    for index, reason in sorted(bad_frames.items()):
      summary.dropped[f'{folder}/{frames[index].rgb_rel}' if several
                      else frames[index].rgb_rel] = reason
    reporter.warn_files([frames[i].rgb_rel for i in sorted(bad_frames)],
                        'training frames could not be decoded; their snippets are dropped',
                        f'first: {bad_frames[min(bad_frames)]}' if bad_frames else '')
  if several and not written:
    reporter.warning(f'{source}: no snippet could be written (every one contains an '
                     'unreadable frame); see the warnings above')

  # 5. Depth of the test frames: header checks only.
  tests = [frames[i] for i in plan.test_frames]
  with_depth = [f for f in tests if f.depth_file]
  depth_reasons = _map_chunks(
      pool, _check_depths,
      [(f.depth_file, f.rgb_file, (src_w, src_h) if seq.video_file else None)
       for f in with_depth], num_threads)
  unusable, other_size = [], []
  for f, reason in zip(with_depth, depth_reasons):
    if reason is None:
      continue
    if reason.startswith('not a 16-bit'):
      raise GenDataError(f'{f.depth_file}: depth must be a 16-bit PNG (metres x '
                         f'--depth_scale={config.depth_scale:g}), but it is {reason[6:]}; '
                         'point --depth_dir / depth.txt at the raw 16-bit depth')
    (other_size if reason.startswith(DEPTH_SIZE_MISMATCH) else unusable).append(
        f'{f.depth_rel} ({reason})')
    f.depth_rel = None
  reporter.warn_files(unusable, 'depth PNGs of test frames are unreadable',
                      'their test lines get depth "-"')
  # Scored, such a map would be resized onto a colour frame it is not registered to.
  summary.num_test_depth_wrong_size += len(other_size)
  reporter.warn_files(other_size, 'depth PNGs of test frames are not the size of their colour '
                      'frame', 'their test lines get depth "-" and they are not evaluated; '
                      'register the depth to the colour camera at its resolution')
  _check_depth_scale(with_depth, config.depth_scale, reporter)
  # Snippets keep the split's order, whatever order the workers finished in.
  done = set(written)
  return [(fid, val) for (_, fid), val in zip(work, is_val) if fid in done], tests


def generate(config: GenDataConfig, reporter: Optional[Reporter] = None) -> Summary:
  """Runs gen_data: source sequence(s) -> snippets, train.txt (val.txt) and test.txt.

  Args:
    config: what to read and write (dataset_dir and data_dir are required; dataset_dir may
      list several sequences, comma-separated).
    reporter: progress and warning output; a default one prints to stdout/stderr.

  Returns:
    A Summary of the run (counts summed over the sequences).

  Raises:
    GenDataError: a fatal problem (missing lists, too few frames, bad depth format, ...); the
      message names the file or value and the fix.
  """
  start_time = time.perf_counter()
  reporter = reporter or Reporter()
  sources = config.dataset_dirs()
  if not sources:
    raise GenDataError('--dataset_dir is required (a TUM RGB-D folder, a video or images)')
  if not config.data_dir:
    raise GenDataError('--data_dir (the output folder) is required')
  data_dir = os.path.abspath(config.data_dir)
  try:  # The output is never an input, nor holds one (output_dirs.check_distinct).
    output_dirs.check_distinct([('--data_dir', config.data_dir)],
                               [('--dataset_dir', d) for d in sources]
                               + [('--depth_dir', config.depth_dir)])
  except output_dirs.OutputDirError as e:
    raise GenDataError(str(e)) from None
  num_threads = config.num_threads or os.cpu_count() or 1

  seqs = [_load_sequence(source, config, data_dir, reporter) for source in sources]
  if len(seqs) > 1 and config.dataset_name == 'video':
    if sum(s.video_file is not None for s in seqs) > 1:
      raise GenDataError(f'--dataset_dir={config.dataset_dir}: several video files would write '
                         f'their test frames into one {data_dir}/{video_lib.VIDEO_FRAMES_DIR}; '
                         'run gen_data once per video file, or pass image folders')
    if config.depth_dir:
      raise GenDataError(f'--depth_dir={config.depth_dir} is one depth folder, but '
                         f'--dataset_dir lists {len(seqs)} sources; run gen_data once per source')
  try:
    k_src, distortion, is_preset = tum.camera_intrinsics(config.camera, config.intrinsics)
  except tum.SequenceError as e:
    raise GenDataError(str(e)) from None
  for seq in seqs:
    seq.intrinsics = k_src
  if config.undistort:
    if not any(distortion):
      reporter.info(f'--undistort: {config.camera if is_preset else "--intrinsics"} has no '
                    'distortion coefficients; frames are used as recorded')
    else:
      for seq in seqs:
        seq.distortion = tuple(distortion)
  elif any(distortion):
    reporter.info(f'{config.camera} frames carry lens distortion; they are used as recorded '
                  '(as vid2depth); pass --undistort to remove it with TUM\'s coefficients')

  folders = folder_names([s.name for s in seqs])
  for source, seq, folder in zip(sources, seqs, folders):  # Before anything is written.
    _check_listable(source, seq, folder)
  summary = Summary(data_dir=data_dir, folder=','.join(folders), num_sequences=len(seqs),
                    threads=num_threads)
  # Before anything is written: a --data_dir made with other settings is refused (or, with
  # --overwrite, gen_data's own files there are deleted), so no stale strip or list stays.
  try:
    output_dirs.prepare_output_dir(
        data_dir, '--data_dir', 'gen_data', RECORD_NAME, record_settings(config),
        lambda d, record: owned_files(d, record), config.overwrite)
  except output_dirs.OutputDirError as e:
    raise GenDataError(str(e)) from None
  rng = np.random.RandomState(config.val_seed)
  snippets_of: List[List[Tuple[str, bool]]] = []
  blocks: List[data_format.TestBlock] = []
  pool = _make_pool(num_threads)
  try:
    for source, seq, folder in zip(sources, seqs, folders):
      written, tests = _generate_sequence(source, seq, folder, config, data_dir, pool,
                                          num_threads, is_preset, rng, reporter, summary,
                                          start_time)
      snippets_of.append(written)
      blocks.append(data_format.TestBlock(seq.list_dir, tuple(
          data_format.TestFrame(timestamp=f.stamp, rgb_path=f.rgb_rel, depth_path=f.depth_rel,
                                pose=f.pose) for f in tests)))
  except BrokenProcessPool as e:
    raise GenDataError(f'a gen_data worker process died ({e}); rerun with --num_threads=1 to '
                       'see its error') from None
  finally:
    if pool is not None:
      pool.shutdown(wait=True, cancel_futures=True)

  # 6. Lists.
  train = [(folder, fid) for folder, written in zip(folders, snippets_of)
           for fid, val in written if not val]
  val = [(folder, fid) for folder, written in zip(folders, snippets_of)
         for fid, val in written if val]
  val_path = os.path.join(data_dir, data_format.VAL_LIST_NAME)
  _record_files(data_dir, [data_format.TRAIN_LIST_NAME, data_format.TEST_LIST_NAME]
                + ([data_format.VAL_LIST_NAME] if config.val_fraction > 0 else []))
  data_format.write_split_list(os.path.join(data_dir, data_format.TRAIN_LIST_NAME), train)
  if config.val_fraction > 0:
    data_format.write_split_list(val_path, val)
  elif os.path.exists(val_path):
    os.remove(val_path)  # A stale val.txt from an earlier run would contradict this one.
  test_lines = [t for block in blocks for t in block.frames]
  seen: Dict[str, str] = {}
  for folder, block in zip(folders, blocks):
    shared = sorted({t.timestamp for t in block.frames if t.timestamp in seen})
    reporter.warn_files(shared, f'test frames of {folder} share their rgb timestamp with a test '
                        f'frame of {seen[shared[0]] if shared else ""}',
                        'a prediction folder names files <rgb timestamp>.npy, so evaluate '
                        'these sequences one at a time')
    for t in block.frames:
      seen.setdefault(t.timestamp, folder)
  data_format.write_test_blocks(os.path.join(data_dir, data_format.TEST_LIST_NAME), blocks)
  num_written = sum(len(w) for w in snippets_of)
  summary.num_train, summary.num_val = len(train), len(val)
  summary.num_test = len(test_lines)
  summary.num_test_with_depth = sum(t.depth_path is not None for t in test_lines)
  summary.num_test_with_pose = sum(t.pose is not None for t in test_lines)
  summary.seconds = time.perf_counter() - start_time
  summary.warnings = list(reporter.warnings)
  if not num_written:
    raise GenDataError(f'{config.dataset_dir}: no snippet could be written (every one contains '
                       'an unreadable frame); see the warnings above')
  _write_record(data_dir, config, summary)
  where = (os.path.join(data_dir, folders[0]) if len(folders) == 1 else
           f'{data_dir} ({len(folders)} sequences: {", ".join(folders)})')
  reporter.info(
      f'wrote {num_written} snippets (train {len(train)}, val {len(val)}) to '
      f'{where} and {len(test_lines)} test frames '
      f'({summary.num_test_with_depth} with depth, {summary.num_test_with_pose} with pose) in '
      f'{summary.seconds:.1f} s: {summary.frames_per_second:.1f} source frames/s, '
      f'{summary.decoded} decoded ({summary.decoded_per_second:.1f} decoded frames/s), '
      f'{num_threads} threads' + (f'; {len(summary.dropped)} frames dropped'
                                  if summary.dropped else '')
      + (f'; {summary.num_test_depth_wrong_size} test depth maps left out (not the size of '
         'their colour frame)' if summary.num_test_depth_wrong_size else '')
      + summary.rotation_note())
  return summary
