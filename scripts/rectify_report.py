"""How well gen_data's --rectify=estimated recovers the rotations that --rectify=groundtruth uses.

  .venv/bin/python scripts/rectify_report.py \\
      --dataset_dir=<TUM-layout sequence with groundtruth.txt> --intrinsics=585,585,320,240 \\
      [--sample_every=5] [--seq_length=3] [--snippet_stride=1]

For every snippet of gen_data's split (interleaved; the given stride) and every non-middle frame i
it prints the angle of the estimated R_mi (gen_data/rectify.py: SIFT, ratio test, essential
matrix with RANSAC or the pure-rotation model, on the source-resolution grey images with the
source K), the angle of the ground-truth R_mi = R_wm^T R_wi, and the error angle of
R_est^T R_gt, all in degrees; then the median, 90th percentile and maximum of each. Fall-backs
(identity) are counted with their error (the full ground-truth angle). Per snippet stride it also
prints the image motion measured from the images alone, scaled to --img_width: the median over
pairs of each pair's median residual parallax (rectify.residual_parallax over the ratio-test
matches: what the estimated rotation leaves, the motion that carries depth) and of its raw
displacement (docs/results.md, "The indoor recipe on TUM RGB-D"). No TensorFlow.
"""

import os
import sys

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

import numpy as np  # pylint: disable=g-import-not-at-top
from absl import app
from absl import flags

from gen_data import rectify
from gen_data import snippets
from gen_data import tum
from gen_data.common import Reporter
from vid2depth_indoor import config as config_lib
from vid2depth_indoor.data import format as data_format

flags.DEFINE_string('dataset_dir', '', 'TUM-layout sequence (rgb.txt, groundtruth.txt).')
flags.DEFINE_string('intrinsics', '', 'fx,fy,cx,cy at the source resolution.')
flags.DEFINE_integer('sample_every', 5, 'training frames: index % sample_every == 0.')
flags.DEFINE_integer('seq_length', 3, 'frames per snippet.')
flags.DEFINE_string('snippet_stride', '1', 'gen_data\'s --snippet_stride (N or a list).')
flags.DEFINE_float('max_difference', 0.02, 'seconds; ground-truth pose look-up window.')
flags.DEFINE_bool('per_snippet', True, 'print one line per snippet frame.')
flags.DEFINE_integer('img_width', 160, 'parallax and displacement are given in pixels of an image '
                     'this wide (gen_data\'s --img_width).')
flags.DEFINE_integer('max_snippets', 0, 'at most this many snippets per stride, evenly spread '
                     '(0: every one).')
FLAGS = flags.FLAGS


def _stats(values) -> str:
  v = np.asarray(values, dtype=np.float64)
  return (f'median {np.median(v):.3f}, p90 {np.percentile(v, 90):.3f}, max {v.max():.3f}'
          if v.size else 'none')


def main(argv):
  del argv
  if not FLAGS.dataset_dir or not FLAGS.intrinsics:
    sys.exit('rectify_report: error: --dataset_dir and --intrinsics are required')
  try:
    strides = config_lib.GenDataConfig(snippet_stride=FLAGS.snippet_stride).snippet_strides()
    seq = tum.load_tum_sequence(FLAGS.dataset_dir, FLAGS.max_difference, Reporter(quiet=True))
    k = tum.camera_intrinsics('freiburg3', FLAGS.intrinsics)[0]
  except (config_lib.ConfigError, tum.SequenceError) as e:
    sys.exit(f'rectify_report: error: {e}')
  plan = snippets.plan_split(len(seq.frames), FLAGS.seq_length, FLAGS.sample_every,
                             snippet_strides=strides)
  tpos = snippets.target_position(FLAGS.seq_length)
  estimator = rectify.PairEstimator(k)
  images = {}

  def image(i):
    if i not in images:
      images[i] = data_format.read_image(seq.frames[i].rgb_file)
    return images[i]

  rows, motion = [], {n: [] for n in strides}
  chosen = _spread(plan, FLAGS.max_snippets)
  if FLAGS.per_snippet:
    print('target  frame  stride  method     inliers  est_deg  gt_deg  err_deg')
  for snippet, stride in chosen:
    m = snippet[tpos]
    for i in snippet:
      if i == m or seq.frames[i].pose is None or seq.frames[m].pose is None:
        continue
      est = estimator.estimate(i, image(i), m, image(m))
      points_i, points_m = rectify.match_features(estimator.features(i, image(i)),
                                                  estimator.features(m, image(m)))
      if len(points_i):
        scale = FLAGS.img_width / image(i).shape[1]
        motion[stride].append(
            (scale * np.median(rectify.residual_parallax(points_i, points_m, k, est.rotation)),
             scale * np.median(np.linalg.norm(points_m - points_i, axis=1))))
      r_gt = rectify.rotation_from_poses(seq.frames[m].pose, seq.frames[i].pose)
      row = (np.degrees(rectify.rotation_angle(est.rotation)),
             np.degrees(rectify.rotation_angle(r_gt)),
             np.degrees(rectify.rotation_angle(est.rotation.T @ r_gt)), est.method)
      rows.append(row)
      if FLAGS.per_snippet:
        print(f'{m:6d}  {i:5d}  {stride:6d}  {est.method:9s}  {est.inliers:7d}  {row[0]:7.3f}  '
              f'{row[1]:6.3f}  {row[2]:7.3f}')
  methods = [r[3] for r in rows]
  print(f'{FLAGS.dataset_dir}: {len(plan.snippets)} snippets (sample_every {FLAGS.sample_every},'
        f' snippet stride {FLAGS.snippet_stride}), {len(rows)} frame pairs: '
        + ', '.join(f'{name} {methods.count(name)}' for name in ('essential', 'rotation',
                                                                  'fallback')))
  print(f'  estimated angle (deg):     {_stats([r[0] for r in rows])}')
  print(f'  ground-truth angle (deg):  {_stats([r[1] for r in rows])}')
  print(f'  error R_est^T R_gt (deg):  {_stats([r[2] for r in rows])}')
  kept = [r[2] for r in rows if r[3] != 'fallback']
  print(f'  error without fall-backs:  {_stats(kept)}')
  for stride in strides:
    pairs = np.asarray(motion[stride], dtype=np.float64).reshape(-1, 2)
    if len(pairs):
      print(f'  stride {stride}: parallax {np.median(pairs[:, 0]):.2f} px, displacement '
            f'{np.median(pairs[:, 1]):.2f} px at {FLAGS.img_width} px wide (medians over '
            f'{len(pairs)} pairs)')


def _spread(plan, max_snippets):
  """(snippet, stride) of the plan, at most max_snippets per stride, evenly spread (0: all)."""
  chosen = []
  for stride in sorted(set(plan.strides)):
    these = [s for s, n in zip(plan.snippets, plan.strides) if n == stride]
    if max_snippets and len(these) > max_snippets:
      these = [these[j] for j in np.linspace(0, len(these) - 1, max_snippets).astype(int)]
    chosen += [(s, stride) for s in these]
  return chosen


if __name__ == '__main__':
  app.run(main)
