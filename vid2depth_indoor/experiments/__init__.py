"""The paper's experiments as a library (scripts/paper_experiments.py is its absl entry point).

  plan.py      settings, the training runs and the rows (methods) built from them, the CPU-scale
               preset read from the indoor recipe's flagfiles, the gen_data and train.py commands
  results.py   the paper's published numbers, aggregation over seeds, tables, notes, the chart
  verdicts.py  one verdict per claim of the paper from the per-seed differences
  runner.py    the stages (gen_data, training, export, inference, ELWF and filters, evaluation),
               each skipped when its outputs exist with the same settings, and the outputs

No absl flags here: the script turns its flags into a plan.ExperimentSettings.
"""
