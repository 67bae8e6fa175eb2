"""Evaluates predicted depth (and ego-motion) against RGB-D ground truth; prints the tables.

  python vid2depth_indoor/evaluate.py --test_list=<data_dir>/test.txt
      --predictions=ours=<dir>,vid2depth=<dir> [--dataset=tum|xtion|7scenes|synthetic]
      [--scaling=median|gt_mean|none] [--output_csv=frames.csv] [--markdown=table.md]

Frames: --test_list (gen_data's test.txt), or --associations (TUM associate.py output) with
--dataset_dir, or, with --dataset_dir alone, every frame of its depth.txt (useful for the
prediction-free baseline). A prediction set is a folder of `<rgb timestamp>.npy` float32 depth at
model resolution (INTERFACES.md). The protocol (vid2depth_indoor/evaluation/metrics.py): resize
to the ground truth's size, mask the ground truth to the depth range (--dataset's preset, or
--min_depth/--max_depth), scale (per-image median by default), clamp, per image, mean over
images. The table always carries the constant-depth median-scaled baseline row. Frames that
cannot be evaluated (missing prediction, wrong size, non-finite values, no valid ground truth)
are listed per frame in the CSV and counted in the table, never averaged in.

Ego-motion (optional): --egomotion_predictions=name=dir, folders of
`<first frame's rgb timestamp>.npy` float32 [S-1, 6] (vid2depth's vectors: egomotion[k] maps
camera k+1 into camera k), as vid2depth_indoor/predict_egomotion.py writes them. The .npy file
of frame i holds the snippet of frames i, i+k, ..., i+(S-1)k of a frame list, and its ground
truth is those frames' poses, where
  - k is --egomotion_stride if given, else the sample_every that the folder's egomotion.json
    records (predict_egomotion.py: the training stride), else 1 (consecutive frames);
  - S is the json's seq_length, else the file's rows + 1;
  - the frame list is every frame of the sequence's rgb.txt in order, with its nearest
    ground-truth pose within 0.02 s (gen_data's indexing and look-up, gen_data/tum.py), for a
    folder with an egomotion.json or with --dataset_dir alone; the sequence is --dataset_dir,
    else the test list's (or association file's) folder. A folder without egomotion.json,
    evaluated with --test_list or --associations, takes the frames of that list (poses from
    test.txt).
Names listed in --flipped_egomotion were trained on flipped frames and are mirrored back.
Defaults come from vid2depth_indoor/config.py (EvalConfig).
"""

import os
import sys

if __package__ in (None, ''):
  # `python vid2depth_indoor/evaluate.py`: make the repository root importable.
  sys.path[0] = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))

from typing import Any, Dict, List, Optional, Tuple

from absl import app
from absl import flags
import numpy as np

from vid2depth_indoor import app_flags
from vid2depth_indoor import config as config_lib
from vid2depth_indoor import output_dirs
from vid2depth_indoor.data import format as data_format
from vid2depth_indoor.evaluation import depth as depth_eval
from vid2depth_indoor.evaluation import egomotion as ego_eval
from vid2depth_indoor.evaluation import egomotion_predictions as ego_io
from vid2depth_indoor.evaluation import rgbd
from vid2depth_indoor.evaluation import tables

FLAGS = flags.FLAGS

flags.DEFINE_string('test_list', '', 'gen_data test list (<data_dir>/test.txt or its folder).')
flags.DEFINE_string('associations', '', 'instead of --test_list: a TUM association file '
                    '(rgb_ts rgb_path depth_ts depth_path), paths relative to --dataset_dir.')
flags.DEFINE_string('dataset_dir', '', 'the sequence folder: overrides a one-sequence '
                    'test.txt\'s header; the root of --associations; alone, every frame of its '
                    'depth.txt is evaluated.')
flags.DEFINE_list('predictions', [], 'prediction sets, name=dir[,name=dir...] (a bare dir is '
                  'named after its folder); each dir holds <rgb timestamp>.npy depth maps.')
flags.DEFINE_enum('dataset', config_lib.EvalConfig.dataset, tuple(config_lib.DEPTH_RANGES),
                  'depth-range preset (config.DEPTH_RANGES); --min_depth/--max_depth override it.')
app_flags.define_flags(config_lib.EvalConfig, ('min_depth', 'max_depth', 'scaling',
                                               'depth_scale', 'img_height', 'img_width'))
flags.DEFINE_string('output_csv', '', 'per-frame results (one row per method and frame).')
flags.DEFINE_string('markdown', '', 'also write the tables as Markdown to this file.')
flags.DEFINE_list('egomotion_predictions', [], 'ego-motion prediction sets, name=dir[,...]: '
                  '<first frame timestamp>.npy float32 [S-1, 6] per snippet.')
flags.DEFINE_list('flipped_egomotion', [], 'names of --egomotion_predictions trained on flipped '
                  'frames (their motions are mirrored back before evaluation).')
flags.DEFINE_integer('egomotion_stride', 0, 'frames k between consecutive frames of an ego-motion '
                     'snippet (i, i+k, ...); 0: the sample_every of each folder\'s '
                     'egomotion.json (predict_egomotion.py), else 1 (consecutive frames).')

EGOMOTION_INFO = ego_io.INFO_FILENAME


def config_from_flags() -> config_lib.EvalConfig:
  """The one place where this program's flags become an EvalConfig."""
  overrides = {name: FLAGS[name].value for name in ('scaling', 'depth_scale', 'img_height',
                                                     'img_width')}
  # The dataset's range unless a bound is given explicitly.
  for name in ('min_depth', 'max_depth'):
    if FLAGS[name].present:
      overrides[name] = FLAGS[name].value
  return config_lib.EvalConfig.for_dataset(FLAGS.dataset, **overrides)


def parse_named_dirs(entries: List[str], flag: str) -> Dict[str, str]:
  """'name=dir' entries (or bare dirs, named after their folder) -> {name: dir}."""
  out = {}
  for entry in entries:
    name, sep, path = entry.partition('=')
    if not sep:
      path = entry
      name = os.path.basename(os.path.normpath(entry))
    if not name or not path:
      app_flags.fail(f'--{flag}: {entry!r} is not name=dir')
    if name in out:
      app_flags.fail(f'--{flag}: the name {name!r} is used twice')
    out[name] = path
  return out


def load_frames() -> Tuple[str, List[rgbd.EvalFrame], str]:
  """(description, frames, sequence folder) from --test_list, --associations or --dataset_dir."""
  if FLAGS.test_list and FLAGS.associations:
    app_flags.fail('give --test_list or --associations, not both')
  if FLAGS.test_list:
    # One block per source sequence; --dataset_dir (an override) is refused for several.
    blocks = rgbd.load_test_blocks(FLAGS.test_list, FLAGS.dataset_dir or None)
    frames = [frame for _, block_frames in blocks for frame in block_frames]
    if len(blocks) == 1:
      return f'{FLAGS.test_list} ({blocks[0][0]})', frames, blocks[0][0]
    # No one sequence folder: ego-motion folders use their egomotion.json's dataset_dir.
    return f'{FLAGS.test_list} ({len(blocks)} sequences)', frames, ''
  if FLAGS.associations:
    root = FLAGS.dataset_dir or os.path.dirname(os.path.abspath(FLAGS.associations))
    return FLAGS.associations, rgbd.frames_from_associations(FLAGS.associations, root), root
  if FLAGS.dataset_dir:
    return (f'{FLAGS.dataset_dir}/depth.txt (every depth frame)',
            rgbd.frames_from_depth_list(FLAGS.dataset_dir), FLAGS.dataset_dir)
  app_flags.fail('no frames: give --test_list=<data_dir>/test.txt, --associations=<file> or '
                 '--dataset_dir=<TUM sequence>')
  return '', [], ''


def check_outputs_against_frames(frames: List[rgbd.EvalFrame], sequence_dir: str) -> None:
  """Refuses an --output_csv or --markdown that is one of the files the frames were read from
  (a frame, a depth map, the sequence's lists): output_dirs.check_distinct, one line."""
  source = ('--test_list' if FLAGS.test_list else
            '--associations' if FLAGS.associations else '--dataset_dir')
  inputs = [(f"{source}'s frame", path) for frame in frames
            for path in (frame.rgb_path, frame.depth_path) if path]
  if sequence_dir:
    inputs += [(f"{source}'s sequence list", os.path.join(sequence_dir, name))
               for name in ('rgb.txt', 'depth.txt', 'groundtruth.txt')]
  try:
    output_dirs.check_distinct(
        [('--output_csv', FLAGS.output_csv), ('--markdown', FLAGS.markdown)], inputs)
  except output_dirs.OutputDirError as e:
    app_flags.fail(str(e))


def read_egomotion_info(directory: str) -> Optional[Dict[str, Any]]:
  """The folder's egomotion.json (predict_egomotion.py), checked, or None if there is none."""
  try:
    info = ego_io.read_info(directory)
  except ego_io.PredictionError as e:
    app_flags.fail(str(e))
  if info is not None and info.get('complete') is False:
    sys.stderr.write(f'note: {directory}/{EGOMOTION_INFO} says its run did not finish; '
                     'evaluating the snippets written\n')
  return info


def sequence_frames(dataset_dir: str) -> List[rgbd.EvalFrame]:
  """Every frame of a TUM-layout sequence's rgb.txt in order, with its nearest ground-truth pose
  (gen_data's indexing and look-up, as predict_egomotion.py's)."""
  try:
    return ego_io.eval_frames(dataset_dir)
  except ego_io.PredictionError as e:
    app_flags.fail(f'ego-motion frames: {e}')
  return []


def egomotion_frames(info: Optional[Dict[str, Any]], frames: List[rgbd.EvalFrame],
                     description: str, sequence_dir: str,
                     cache: Dict[str, List[rgbd.EvalFrame]]
                     ) -> Tuple[str, List[rgbd.EvalFrame]]:
  """(description, frame list) of one ego-motion folder (see the module docstring)."""
  if info is None and (FLAGS.test_list or FLAGS.associations):
    return description, frames
  directory = sequence_dir or str(info.get('dataset_dir', ''))
  written_for = info.get('dataset_dir') if info else None
  if written_for and os.path.realpath(str(written_for)) != os.path.realpath(directory):
    sys.stderr.write(f'note: these ego-motion predictions were written for {written_for}; '
                     f'evaluating them against {directory}\n')
  if directory not in cache:
    cache[directory] = sequence_frames(directory)
  return f'{directory}/rgb.txt (every frame)', cache[directory]


def egomotion_snippets(frames: List[rgbd.EvalFrame], directory: str, stride: int = 1,
                       seq_length: int = 0):
  """(gt poses per snippet, predictions per snippet, unknown count) for one prediction folder.

  Args:
    frames: the frame list the snippets index.
    directory: the folder of `<first frame's timestamp>.npy` files.
    stride: k: the snippet starting at frame i is frames i, i+k, ..., i+(S-1)k.
    seq_length: S (a file with other than S-1 rows is then bad_shape); 0: each file's rows + 1.
  """
  index = {frame.timestamp: i for i, frame in enumerate(frames)}
  gt, pred, unknown = [], [], 0
  if not os.path.isdir(directory):
    app_flags.fail(f'--egomotion_predictions: {directory} is not a folder')
  for name in sorted(os.listdir(directory)):
    if not name.endswith('.npy'):
      continue
    timestamp = name[:-len('.npy')]
    if timestamp not in index:
      unknown += 1
      continue
    try:
      motion = np.load(os.path.join(directory, name), allow_pickle=False)
    except (OSError, ValueError) as e:
      app_flags.fail(f'{os.path.join(directory, name)}: not a readable .npy ({e})')
    motion = np.asarray(motion).reshape(-1, 6) if np.size(motion) % 6 == 0 else motion
    first = index[timestamp]
    steps = seq_length - 1 if seq_length else len(motion)
    snippet = frames[first:first + steps * stride + 1:stride]
    poses = [f.pose for f in snippet]
    if len(snippet) != steps + 1 or any(p is None for p in poses):
      gt.append(None)
    else:
      gt.append(np.array(poses))
    pred.append(motion)
  return gt, pred, unknown


def main(argv):
  app_flags.reject_extra_arguments(argv)
  try:
    config = config_from_flags()
  except config_lib.ConfigError as e:
    app_flags.fail(str(e))
  test_list = FLAGS.test_list
  if test_list and os.path.isdir(test_list):  # A gen_data folder: its test.txt is the input.
    test_list = os.path.join(test_list, data_format.TEST_LIST_NAME)
  try:  # No output is an input or the other output (output_dirs.check_distinct).
    output_dirs.check_distinct(
        [('--output_csv', FLAGS.output_csv), ('--markdown', FLAGS.markdown)],
        [('--test_list', test_list), ('--associations', FLAGS.associations),
         ('--dataset_dir', FLAGS.dataset_dir)]
        + [('--predictions', entry.partition('=')[2] or entry) for entry in FLAGS.predictions]
        + [('--egomotion_predictions', entry.partition('=')[2] or entry)
           for entry in FLAGS.egomotion_predictions])
  except output_dirs.OutputDirError as e:
    app_flags.fail(str(e))
  for name in ('output_csv', 'markdown'):  # Checked before the work: no traceback at the end.
    if FLAGS[name].value:
      try:
        output_dirs.check_output_file(FLAGS[name].value, f'--{name}')
      except output_dirs.OutputDirError as e:
        app_flags.fail(str(e))
  sources = parse_named_dirs(FLAGS.predictions, 'predictions')
  ego_sources = parse_named_dirs(FLAGS.egomotion_predictions, 'egomotion_predictions')
  unknown_flipped = set(FLAGS.flipped_egomotion) - set(ego_sources)
  if unknown_flipped:
    app_flags.fail(f'--flipped_egomotion names {sorted(unknown_flipped)} that are not in '
                   '--egomotion_predictions')
  try:
    description, frames, sequence_dir = load_frames()
    check_outputs_against_frames(frames, sequence_dir)
    if not frames:  # A table of dashes and exit 0 would pass for an evaluation.
      app_flags.fail(f'{description}: no frames to evaluate (an empty test list?)')
    for name, path in sources.items():
      if not os.path.isdir(path):
        app_flags.fail(f'--predictions: {name}={path}: not a folder (expected one '
                       '<rgb timestamp>.npy per test frame)')
    summaries, rows = depth_eval.evaluate_methods(frames, sources, config)
  except rgbd.FormatError as e:
    app_flags.fail(str(e))

  title = (f'Depth: {len(frames)} frames of {description}; depth range ({config.min_depth}, '
           f'{config.max_depth}) m; scaling {config.scaling}')
  text = [tables.depth_table(summaries, title=title)]
  markdown = [tables.depth_table(summaries, markdown=True, title=title)]
  note = tables.skipped_note(summaries)
  if note:
    text.append(note)
    markdown.append(note.replace('\n', '  \n'))

  ego_summaries, ego_lists, cache = [], [], {}
  if FLAGS.egomotion_stride < 0:
    app_flags.fail(f'--egomotion_stride={FLAGS.egomotion_stride} must be >= 1 (or 0: from '
                   'egomotion.json)')
  for name, path in ego_sources.items():
    if not os.path.isdir(path):
      app_flags.fail(f'--egomotion_predictions: {path} is not a folder')
    info = read_egomotion_info(path)
    stride = FLAGS.egomotion_stride or (info['sample_every'] if info else 1)
    if info and FLAGS.egomotion_stride and FLAGS.egomotion_stride != info['sample_every']:
      sys.stderr.write(f'note: --egomotion_stride={FLAGS.egomotion_stride} overrides the '
                       f'sample_every {info["sample_every"]} of {path}/{EGOMOTION_INFO}\n')
    list_description, ego_frames = egomotion_frames(info, frames, description, sequence_dir,
                                                    cache)
    ego_lists.append(f'frames {stride} apart in {list_description}')
    gt, pred, unknown = egomotion_snippets(ego_frames, path, stride,
                                           info['seq_length'] if info else 0)
    summary, _ = ego_eval.evaluate_snippets(gt, pred, name, flipped=name in FLAGS.flipped_egomotion)
    if unknown:
      summary.skipped['not_in_frame_list'] = unknown
      summary.snippets_skipped += unknown
    ego_summaries.append(summary)
  if ego_summaries:
    if len(set(ego_lists)) == 1:
      snippets = f'snippets of {ego_lists[0]}'
    else:
      snippets = '; '.join(f'{name}: {what}' for name, what in zip(ego_sources, ego_lists))
    title = (f'Ego-motion ({snippets}; ATE (SfMLearner) = sqrt(sum |e|^2) / N, '
             'mean +- std)')
    text.append(tables.egomotion_table(ego_summaries, title=title))
    markdown.append(tables.egomotion_table(ego_summaries, markdown=True, title=title))

  print('\n\n'.join(text))
  if FLAGS.output_csv:
    depth_eval.write_frame_csv(FLAGS.output_csv, rows)
    print(f'\nper-frame results: {FLAGS.output_csv}')
  if FLAGS.markdown:
    directory = os.path.dirname(os.path.abspath(FLAGS.markdown))
    os.makedirs(directory, exist_ok=True)
    with open(FLAGS.markdown, 'w') as f:
      f.write('\n\n'.join(markdown) + '\n')
    print(f'tables (Markdown): {FLAGS.markdown}')
  # A method that scored no frame is a mistake (predictions of another sequence, ground truth
  # that cannot be read), not a result: the tables above show it, the exit status says so.
  # The baseline counts only where it is all that was asked for.
  for summary in summaries:
    if summary.frames_used == 0 and (summary.method in sources or
                                     not (sources or ego_sources)):
      app_flags.fail(zero_frames_message(summary, len(frames), description,
                                         sources.get(summary.method)))


def zero_frames_message(summary, num_frames: int, description: str,
                        directory: Optional[str]) -> str:
  """The one error line of a method that evaluated none of the frames: why, and the fix."""
  reasons = ', '.join(f'{status}: {count}' for status, count in sorted(summary.skipped.items()))
  line = f'{summary.method}: 0 of {num_frames} frames evaluated ({reasons})'
  if set(summary.skipped) == {depth_eval.STATUS_MISSING_PREDICTION} and directory:
    return (f'{line}: no file in {directory} is named <rgb timestamp>.npy after a frame of '
            f'{description}; are they predictions of another sequence? Run elwf_inference.py '
            '--input=<this test list> for predictions of these frames')
  return f'{line}; --output_csv lists the reason of each frame'


def run():
  app.run(main)


if __name__ == '__main__':
  run()
