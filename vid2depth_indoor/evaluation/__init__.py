"""Evaluation of predicted depth and ego-motion against RGB-D ground truth (numpy only).

- metrics: SfMLearner's depth errors and the per-image protocol steps (resize, mask, median
  scaling, clamp).
- depth: prediction sources (folders of `<rgb timestamp>.npy`, mappings, predict functions, the
  constant baseline) and `evaluate_predictions` -> (summary, per-frame rows).
- rgbd: test frames (gen_data's test.txt, TUM associations, depth.txt) and ground-truth loading.
- egomotion: poses, vid2depth's motion convention, SfMLearner's snippet ATE, TUM ATE and RPE.
- tables: the depth and ego-motion result tables (text or Markdown).
"""
