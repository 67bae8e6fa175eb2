"""How much of the camera's motion the training strips, gen_data's estimates and a pose network
carry (scripts/motion_report.py; docs/results.md, "Why TUM does not learn: the pose network").

For every strip of a gen_data folder whose frames have ground-truth poses, the true direction
of each egomotion vector's translation (T_{k <- k+1}, as the model predicts it) in the strip's
own frames: a rectified frame i has the middle frame's orientation (its pose turned by R_mi^T,
the rotation gen_data removed, `_rot.txt`). Against it:
  - the resultant length of the true unit directions: 1 if the camera always moves the same way,
    0 if it goes back and forth; a pose network that learns only the mean motion is right by
    about this much;
  - the cosine of gen_data's essential-matrix directions (`_trans.txt`, --rectify=estimated),
    and the ratio of its triangulated lengths to the true ones (|t| in units of the middle
    frame's mean inverse depth, from the ground-truth depth map);
  - the cosine of a SavedModel's `egomotion` signature on the strips.
"""

from __future__ import annotations

import dataclasses
import json
import os
from typing import Dict, List, Optional, Sequence, Tuple

import numpy as np

from vid2depth_indoor.data import format as data_format
from vid2depth_indoor.data import reader
from vid2depth_indoor.evaluation import egomotion


class MotionReportError(Exception):
  """A data_dir, sequence or model the report cannot use (the message names it and the fix)."""


def parse_strip_id(frame_id: str) -> Tuple[str, int]:
  """(target stamp, snippet stride) of a strip's frame id: gen_data/snippets.py's snippet_name
  appends `_s<N>` for a stride N > 1."""
  stem, sep, suffix = frame_id.rpartition('_s')
  if sep and stem and suffix.isdigit():
    return stem, int(suffix)
  return frame_id, 1


def strip_frame_indices(frame_id: str, target_index: int, seq_length: int,
                        sample_every: int) -> List[int]:
  """Source-frame indices of a strip: target + (j - S//2) * stride * sample_every."""
  step = parse_strip_id(frame_id)[1] * sample_every
  return [target_index + (j - seq_length // 2) * step for j in range(seq_length)]


def strip_stamp(frame_id: str) -> str:
  """The target frame's stamp of a strip's frame id (the `_s<N>` suffix dropped)."""
  return parse_strip_id(frame_id)[0]


def true_translations(poses: Sequence[Sequence[float]],
                      rotations: Optional[np.ndarray]) -> np.ndarray:
  """Translations (metres) of a strip's egomotion vectors, float64 [S-1, 3].

  Args:
    poses: S TUM poses (tx, ty, tz, qx, qy, qz, qw), camera to world, in strip order.
    rotations: the strip's R_mi [S, 3, 3] (`_rot.txt`), or None for unrectified strips.
  """
  poses = np.asarray(poses, dtype=np.float64)
  if rotations is not None:
    turned = []
    for pose, r_mi in zip(poses, rotations):
      r_wi = egomotion.pose_to_matrix(pose)[:3, :3]
      turned.append(np.r_[pose[:3], egomotion.matrix_to_quaternion(r_wi @ np.asarray(r_mi).T)])
    poses = np.array(turned)
  return egomotion.snippet_egomotion_from_poses(poses)[:, :3]


def true_directions(poses: Sequence[Sequence[float]],
                    rotations: Optional[np.ndarray]) -> np.ndarray:
  """Unit translation directions of a strip's egomotion vectors, float64 [S-1, 3]
  (true_translations, normalised)."""
  t = true_translations(poses, rotations)
  return t / np.maximum(np.linalg.norm(t, axis=1, keepdims=True), 1e-12)


def mean_inverse_depth(depth: np.ndarray) -> float:
  """Mean of 1 / depth over the valid (> 0, finite) pixels of a depth map; NaN if none."""
  depth = np.asarray(depth, dtype=np.float64)
  valid = np.isfinite(depth) & (depth > 0)
  return float(np.mean(1.0 / depth[valid])) if valid.any() else float('nan')


def resultant_length(units: np.ndarray) -> float:
  """|mean of unit vectors [N, 3]|: 1 for one direction throughout, 0 for balanced ones."""
  units = np.asarray(units, dtype=np.float64).reshape(-1, 3)
  return float(np.linalg.norm(units.mean(axis=0))) if len(units) else float('nan')


@dataclasses.dataclass
class FolderMotion:
  """One sequence's strips: the true unit directions and the cosines against them."""
  folder: str
  strips: int = 0
  truth: List[np.ndarray] = dataclasses.field(default_factory=list)
  estimated_cos: List[float] = dataclasses.field(default_factory=list)
  model_cos: List[float] = dataclasses.field(default_factory=list)
  length_ratio: List[float] = dataclasses.field(default_factory=list)
  strides: List[int] = dataclasses.field(default_factory=list)
  model: List[np.ndarray] = dataclasses.field(default_factory=list)


def _cos(a: np.ndarray, unit: np.ndarray) -> float:
  return float(a @ unit / max(float(np.linalg.norm(a)), 1e-12))


def _length_ratios(trans_path: str, seq_length: int, translations: np.ndarray,
                   depth_file: Optional[str], depth_scale: float) -> List[float]:
  """Estimated / true normalised length per egomotion vector where both are known ([] for a
  `_trans.txt` without lengths or a middle frame without depth)."""
  if not depth_file:
    return []
  try:
    lengths = reader.translation_prior_lengths(
        data_format.read_translation_lengths(trans_path, seq_length))
    scale = mean_inverse_depth(data_format.read_depth_png(depth_file, depth_scale))
  except (data_format.FormatError, OSError, ValueError):
    return []
  true = np.linalg.norm(translations, axis=1) * scale
  return [float(e / t) for e, t in zip(lengths, true) if e > 0 and t > 0]


def motion_report(data_dir: str, model_dir: str = '', max_strips: int = 0,
                  log=None, egomotion_fn=None) -> List[FolderMotion]:
  """The report over a gen_data folder's train.txt (see the module docstring).

  Args:
    data_dir: gen_data output (its gen_data.json names the sequences and their split).
    model_dir: optional exported SavedModel (its `egomotion` signature is scored too).
    max_strips: at most this many strips per sequence, evenly spread (0: all).
    log: optional callable(str) for progress.
    egomotion_fn: instead of model_dir, a callable(uint8 [1, H, W, 3S]) -> float [1, S-1, 6].

  Raises:
    MotionReportError: no gen_data.json, a sequence that cannot be read, no strip with poses.
  """
  from gen_data import common  # pylint: disable=import-outside-toplevel
  from gen_data import tum  # pylint: disable=import-outside-toplevel
  import io  # pylint: disable=import-outside-toplevel
  record_path = os.path.join(data_dir, 'gen_data.json')
  try:
    with open(record_path) as f:
      record = json.load(f)
    config = record['config']
    folders = list(record['folders'])
  except (OSError, ValueError, KeyError, TypeError) as e:
    raise MotionReportError(f'{record_path}: cannot read gen_data\'s record ({e}); pass a '
                            '--data_dir that gen_data wrote') from None
  dataset_dirs = [d.strip() for d in str(config['dataset_dir']).split(',') if d.strip()]
  seq_length, sample_every = int(config['seq_length']), int(config['sample_every'])
  rectified = config.get('rectify', 'none') != 'none'
  depth_scale = float(config.get('depth_scale', 5000.0))
  signature = egomotion_fn
  if model_dir:
    import tensorflow as tf  # pylint: disable=import-outside-toplevel
    try:
      loaded = tf.saved_model.load(model_dir).signatures['egomotion']
    except (OSError, KeyError, ValueError) as e:
      raise MotionReportError(f'{model_dir}: not an exported model with an egomotion '
                              f'signature ({e}); pass export.py\'s --export_dir') from None

    def signature(stack):
      return loaded(image_stack=stack)['egomotion'].numpy()
  entries: Dict[str, List[str]] = {}
  for folder, frame_id in data_format.read_split_list(os.path.join(data_dir, 'train.txt')):
    entries.setdefault(folder, []).append(frame_id)
  out = []
  for folder, dataset_dir in zip(folders, dataset_dirs):
    try:
      frames = tum.load_tum_sequence(dataset_dir, float(config['max_difference']),
                                     common.Reporter(prefix='motion_report', err=io.StringIO(),
                                                     quiet=True)).frames
    except tum.SequenceError as e:
      raise MotionReportError(str(e)) from None
    index = {f.stamp: i for i, f in enumerate(frames)}
    ids = entries.get(folder, [])
    if max_strips and len(ids) > max_strips:
      ids = [ids[i] for i in np.linspace(0, len(ids) - 1, max_strips).astype(int)]
    report = FolderMotion(folder)
    for frame_id in ids:
      target = index.get(strip_stamp(frame_id))
      if target is None:
        continue
      indices = strip_frame_indices(frame_id, target, seq_length, sample_every)
      if min(indices) < 0 or max(indices) >= len(frames) or any(
          frames[i].pose is None for i in indices):
        continue
      base = os.path.join(data_dir, folder, frame_id)
      rotations = data_format.read_rotations(base + data_format.ROT_SUFFIX) if rectified else None
      translations = true_translations([frames[i].pose for i in indices], rotations)
      truth = translations / np.maximum(np.linalg.norm(translations, axis=1, keepdims=True),
                                        1e-12)
      report.strips += 1
      report.truth.append(truth)
      report.strides.append(parse_strip_id(frame_id)[1])
      trans = data_format.translations_path(data_dir, folder, frame_id)
      if os.path.exists(trans):
        prior = reader.translation_prior_directions(
            data_format.read_translations(trans, seq_length))
        report.estimated_cos += [_cos(p, u) for p, u in zip(prior, truth)
                                 if np.linalg.norm(p) > 0.5]
        report.length_ratio += _length_ratios(trans, seq_length, translations,
                                              frames[target].depth_file, depth_scale)
      if signature is not None:
        stack = np.concatenate(data_format.split_strip(
            data_format.read_image(base + data_format.STRIP_SUFFIX), seq_length), axis=-1)
        ego = np.asarray(signature(stack[np.newaxis]))[0]
        report.model.append(ego[:, :3])
        report.model_cos += [_cos(e[:3], u) for e, u in zip(ego, truth)]
    if log:
      log(f'{folder}: {report.strips} strips with poses')
    out.append(report)
  if not any(r.strips for r in out):
    raise MotionReportError(f'{data_dir}: no strip of train.txt has ground-truth poses for all '
                            'its frames; the report needs a sequence with groundtruth.txt')
  return out


def summary_lines(reports: Sequence[FolderMotion]) -> List[str]:
  """A markdown table, one row per sequence."""
  lines = ['| sequence | strips | resultant length of the true directions | essential matrix: '
           'median cosine, share > 0.8, share reversed | essential matrix: length / true, '
           'median (quartiles) | model: mean cosine |',
           '| --- | --- | --- | --- | --- | --- |']
  for r in reports:
    est = np.array(r.estimated_cos)
    est_text = (f'{np.median(est):.3f}, {np.mean(est > 0.8):.2f}, {np.mean(est < 0):.2f} '
                f'({len(est)} vectors)' if len(est) else '-')
    ratio = np.array(r.length_ratio)
    ratio_text = (f'{np.median(ratio):.2f} ({np.percentile(ratio, 25):.2f}-'
                  f'{np.percentile(ratio, 75):.2f}; {len(ratio)} vectors)' if len(ratio) else '-')
    model = f'{np.mean(r.model_cos):.3f}' if r.model_cos else '-'
    truth = resultant_length(np.concatenate(r.truth)) if r.truth else float('nan')
    lines.append(f'| {r.folder} | {r.strips} | {truth:.2f} | {est_text} | {ratio_text} | '
                 f'{model} |')
  return lines


def direction_plot(path: str, reports: Sequence[FolderMotion]) -> None:
  """PNG: per sequence, the x, y and z of the true unit direction of each stride-1 strip's
  first egomotion vector in train.txt order, and the model's (scaled to unit length) if scored.
  Needs matplotlib (the `charts` extra)."""
  from matplotlib.figure import Figure  # pylint: disable=import-outside-toplevel
  fig = Figure(figsize=(7.5, 1.9 * len(reports)), dpi=100)
  for row, r in enumerate(reports):
    picks = [i for i, s in enumerate(r.strides) if s == 1]
    truth = np.array([r.truth[i][0] for i in picks]).reshape(-1, 3)
    for col, axis in enumerate('xyz'):
      ax = fig.add_subplot(len(reports), 3, 3 * row + col + 1)
      ax.plot(truth[:, col], color='black', lw=1.0, label='true')
      if r.model:
        model = np.array([r.model[i][0] for i in picks]).reshape(-1, 3)
        model = model / np.maximum(np.linalg.norm(model, axis=1, keepdims=True), 1e-12)
        ax.plot(model[:, col], color='tab:red', lw=1.0, label='pose network')
      ax.set_ylim(-1.05, 1.05)
      ax.axhline(0.0, color='grey', lw=0.5)
      ax.tick_params(labelsize=6)
      ax.set_title(f'{r.folder}: t_{axis}', fontsize=7)
      if row == 0 and col == 0:
        ax.legend(fontsize=6, loc='lower left')
  fig.tight_layout()
  fig.savefig(path, dpi=100)
