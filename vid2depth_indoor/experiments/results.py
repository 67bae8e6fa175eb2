"""Results of the paper's experiments: the paper's numbers, aggregation over seeds, the tables,
the comparison notes and the filter chart (pure functions; no TensorFlow)."""

import csv
import dataclasses
import math
import os
from typing import Dict, List, Optional, Sequence, Tuple

import numpy as np

from vid2depth_indoor.experiments import plan as plan_lib

CHART_SIZE_PX = (800, 450)
METRIC_KEYS = ('rmse', 'abs_rel', 'sq_rel', 'rmse_log', 'a1', 'a2', 'a3')
METRIC_TITLES = ('RMSE', 'AbsRel', 'SqRel', 'RMSE(log)', 'd<1.25', 'd<1.25^2', 'd<1.25^3')
PAPER_KEYS = ('rmse', 'abs_rel', 'sq_rel', 'a1', 'a2', 'a3')

# ----------------------------------------------------------------------------------------------
# The paper's published numbers (Feng et al.; ../shared/paper/indoor-depth-paper.tex), quoted for
# reference only: TUM fr3/long_office_household (500 training frames, 627 epochs, 320x192) and
# their own X-tion recording, with their evaluation. Their three delta columns are identical in
# every row (spec section 8 suspects a masking artefact). (rmse, abs_rel, sq_rel, a1, a2, a3).

PAPER_TABLE1 = {  # Table 1, TUM-freiburg3.
    'vid2depth': (1.067, 0.308, 0.915, 0.710, 0.710, 0.710),
    'vid2depth_elwf': (0.910, 0.275, 0.649, 0.711, 0.711, 0.711),
    'vid2depth_elwf_median': (0.877, 0.268, 0.604, 0.715, 0.715, 0.715),
    'ours': (0.920, 0.285, 0.656, 0.697, 0.697, 0.697),
    'ours_elwf': (0.837, 0.270, 0.564, 0.703, 0.703, 0.703),
    'ours_elwf_median': (0.812, 0.264, 0.527, 0.707, 0.707, 0.707),
}
PAPER_TABLE2 = {  # Table 2, X-tion data.
    'vid2depth': (1.475, 0.217, 0.450, 0.688, 0.688, 0.688),
    'ours': (1.402, 0.206, 0.400, 0.712, 0.712, 0.712),
    'ours_elwf_median': (1.412, 0.200, 0.409, 0.726, 0.726, 0.726),
}
PAPER_FILTER_FILTERS = plan_lib.PAPER_FILTERS
PAPER_FILTER_RMSE = {  # The filter figure: RMSE of vid2depth (a) alone, (b) max 15, (c, d) median.
    'TUM fr3': (1.067, 0.947, 1.028, 0.981),
    'X-tion': (1.4378, 1.456, 1.419, 1.404),
}
PAPER_NOTE = ('Paper columns: the published numbers of Feng et al. (their TUM fr3 or X-tion data, '
              '627 epochs at 320x192, their evaluation), quoted for reference only; they are not '
              'comparable with ours (other data, steps and protocol). The paper\'s row '
              'differences are about 0.01-0.1 in RMSE.')



# ----------------------------------------------------------------------------------------------
# Aggregation over seeds and the tables (pure functions; the tests call them directly).


@dataclasses.dataclass
class Aggregate:
  """One method's results over the seeds of one split.

  Attributes:
    key: method key.
    label: row name.
    values: {metric: [value per seed]} (NaN where a seed had no usable frame).
    frames_used: minimum over seeds of the frames evaluated.
    frames_skipped: maximum over seeds of the frames skipped.
    seed_ids: the seeds, in the order of `values` (empty where unknown).
  """
  key: str
  label: str
  values: Dict[str, List[float]]
  frames_used: int
  frames_skipped: int
  seed_ids: Tuple[int, ...] = ()

  @property
  def seeds(self) -> int:
    return len(next(iter(self.values.values()), []))

  def mean(self, metric: str) -> float:
    v = np.asarray(self.values[metric], np.float64)
    return float(np.mean(v)) if v.size else float('nan')

  def std(self, metric: str) -> float:
    """Sample standard deviation over seeds (NaN for one seed)."""
    v = np.asarray(self.values[metric], np.float64)
    return float(np.std(v, ddof=1)) if v.size > 1 else float('nan')


def aggregate(key: str, label: str, summaries: Sequence,
              seed_ids: Sequence[int] = ()) -> Aggregate:
  """DepthSummary objects (one per seed, in the order of seed_ids) -> Aggregate."""
  if not summaries:
    raise ValueError(f'{key}: no results to aggregate')
  if seed_ids and len(seed_ids) != len(summaries):
    raise ValueError(f'{key}: {len(summaries)} results for {len(seed_ids)} seeds')
  values = {m: [float(s.errors.get(m, float('nan'))) for s in summaries] for m in METRIC_KEYS}
  return Aggregate(key, label, values, min(s.frames_used for s in summaries),
                   max(s.frames_skipped for s in summaries), tuple(seed_ids))


def format_cell(mean: float, std: float, digits: int = 3) -> str:
  """'0.912' for one seed, '0.912 ± 0.011' for several; '-' for NaN."""
  if not math.isfinite(mean):
    return '-'
  if not math.isfinite(std):
    return f'{mean:.{digits}f}'
  return f'{mean:.{digits}f} ± {std:.{digits}f}'


def paper_values(table: str, key: str, compare_filters: Sequence[Tuple[str, int]]
                 ) -> Dict[str, Optional[float]]:
  """The paper's numbers for a row of one of our tables ({} where the paper has none)."""
  if table == 'table1' and key in PAPER_TABLE1:
    return dict(zip(PAPER_KEYS, PAPER_TABLE1[key]))
  if table == 'table2' and key in PAPER_TABLE2:
    return dict(zip(PAPER_KEYS, PAPER_TABLE2[key]))
  if table == 'filters' and tuple(compare_filters) == PAPER_FILTER_FILTERS:
    names = ['vid2depth'] + [f'vid2depth_{k}{s}' for k, s in PAPER_FILTER_FILTERS]
    if key in names:
      i = names.index(key)
      return {f'rmse ({d})': values[i] for d, values in PAPER_FILTER_RMSE.items()}
  return {}


def paper_columns(table: str) -> List[Tuple[str, str]]:
  """(value key, column title) of the paper's numbers in one table."""
  if table == 'filters':
    return [(f'rmse ({d})', f'paper RMSE ({d})') for d in PAPER_FILTER_RMSE]
  source = 'TUM fr3' if table == 'table1' else 'X-tion'
  return [(k, f'paper {t} ({source})' if k == 'rmse' else f'paper {t}')
          for k, t in zip(PAPER_KEYS, ('RMSE', 'AbsRel', 'SqRel', 'd<1.25', 'd<1.25^2',
                                       'd<1.25^3'))]


def table_rows(table: str, aggregates: Sequence[Aggregate],
               compare_filters: Sequence[Tuple[str, int]]) -> Tuple[List[str], List[List[str]]]:
  """(columns, rows of cells) of one results table: ours, then the paper's numbers."""
  columns = ['Method'] + list(METRIC_TITLES) + ['frames used / skipped', 'seeds']
  extra = paper_columns(table)
  columns += [title for _, title in extra]
  rows = []
  for a in aggregates:
    paper = paper_values(table, a.key, compare_filters)
    row = [a.label] + [format_cell(a.mean(m), a.std(m)) for m in METRIC_KEYS]
    row += [f'{a.frames_used} / {a.frames_skipped}', str(a.seeds)]
    row += ['-' if paper.get(k) is None else f'{paper[k]:.3f}' for k, _ in extra]
    rows.append(row)
  return columns, rows


def csv_records(table: str, split: str, aggregates: Sequence[Aggregate],
                compare_filters: Sequence[Tuple[str, int]]) -> List[dict]:
  """One dict per row: means, stds, counts and the paper's numbers (empty where none)."""
  records = []
  for a in aggregates:
    record = {'table': table, 'split': split, 'method_key': a.key, 'method': a.label,
              'seeds': a.seeds, 'frames_used': a.frames_used, 'frames_skipped': a.frames_skipped}
    for m in METRIC_KEYS:
      record[f'{m}_mean'] = a.mean(m)
      record[f'{m}_std'] = a.std(m)
    paper = paper_values(table, a.key, compare_filters)
    for k, _ in paper_columns(table):
      record[f'paper_{k}'] = '' if paper.get(k) is None else paper[k]
    records.append(record)
  return records


def write_csv(path: str, records: Sequence[dict]) -> None:
  fields: List[str] = []
  for r in records:
    fields += [k for k in r if k not in fields]
  with open(path + '.tmp', 'w', newline='') as f:
    writer = csv.DictWriter(f, fieldnames=fields)
    writer.writeheader()
    writer.writerows(records)
  os.replace(path + '.tmp', path)


COMPARISONS = {
    # table: (from, to, what the difference measures)
    'table1': (('vid2depth', 'ours', 'the paper\'s loss vs vid2depth\'s (same weights)'),
               ('vid2depth', 'vid2depth_elwf', 'ELWF on vid2depth'),
               ('vid2depth_elwf', 'vid2depth_elwf_median', 'the median filter after ELWF'),
               ('ours', 'ours_elwf', 'ELWF on ours'),
               ('ours_elwf', 'ours_elwf_median', 'the median filter after ELWF'),
               ('ours_unflipped_ensemble', 'ours_elwf',
                'the flip itself: ELWF vs an ensemble of two unflipped models'),
               ('vid2depth_defaults', 'vid2depth', 'smoothness 0.15 vs vid2depth\'s 0.05')),
    'table2': (('vid2depth', 'ours', 'the paper\'s loss vs vid2depth\'s'),
               ('ours', 'ours_elwf_median', 'ELWF + median filter on ours')),
}


SPREAD_RULE = ('the difference of two rows is taken seed by seed (row B of seed k minus row A of '
               'seed k: the same seed trains both, and an ensemble contains its own seed\'s '
               'member), then averaged over the seeds; its spread is the sample standard '
               'deviation (ddof=1) of those per-seed differences; |mean difference| <= spread '
               'means "within the seed spread". One seed has no spread.')


def paired_differences(a: 'Aggregate', b: 'Aggregate', metric: str,
                       relative: bool = False) -> np.ndarray:
  """Per-seed differences b - a of one metric (relative: (b - a) / a), seeds with both finite.

  Raises:
    ValueError: the rows were evaluated over other seeds.
  """
  if a.seed_ids and b.seed_ids and a.seed_ids != b.seed_ids:
    raise ValueError(f'{a.key} and {b.key} have other seeds ({a.seed_ids} vs {b.seed_ids})')
  va = np.asarray(a.values[metric], np.float64)
  vb = np.asarray(b.values[metric], np.float64)
  if va.shape != vb.shape:
    raise ValueError(f'{a.key} has {va.size} seeds, {b.key} {vb.size}')
  diff = (vb - va) / va if relative else vb - va
  return diff[np.isfinite(diff)]


def difference_over_seeds(differences: Sequence[float]) -> Tuple[float, float, bool]:
  """(mean, sample std, within the spread) of per-seed differences (SPREAD_RULE).

  With fewer than two finite values the std is NaN and `within` is False (there is no spread);
  with none the mean is NaN too.
  """
  d = np.asarray(differences, np.float64)
  d = d[np.isfinite(d)]
  if d.size == 0:
    return float('nan'), float('nan'), False
  mean = float(np.mean(d))
  if d.size < 2:
    return mean, float('nan'), False
  std = float(np.std(d, ddof=1))
  return mean, std, abs(mean) <= std


def comparison_notes(table: str, aggregates: Sequence[Aggregate],
                     metrics: Sequence[str] = ('rmse', 'abs_rel'),
                     filter_bases: Sequence[str] = ('vid2depth', 'ours')) -> List[str]:
  """One line per comparison: the change of each metric, its spread and whether the change is
  within it (SPREAD_RULE); with one seed there is no spread to compare with.

  Args:
    table: 'table1', 'table2' or 'filters'.
    aggregates: the table's rows.
    metrics: the metrics to report.
    filter_bases: the filters table's unfiltered rows (plan.filter_bases).
  """
  by_key = {a.key: a for a in aggregates}
  pairs = list(COMPARISONS.get(table, ()))
  if table == 'filters':
    for base in filter_bases:
      for a in aggregates:
        if a.key.startswith(base + '_') and a.key != base and base in by_key:
          pairs.append((base, a.key, 'the filter alone'))
  lines = []
  single_seed = False
  for source, target, what in pairs:
    if source not in by_key or target not in by_key:
      continue
    a, b = by_key[source], by_key[target]
    parts = []
    for m in metrics:
      mean, std, within = difference_over_seeds(paired_differences(a, b, m))
      title = METRIC_TITLES[METRIC_KEYS.index(m)]
      if not math.isfinite(mean):
        parts.append(f'{title} n/a')
      elif math.isfinite(std):
        word = 'within the seed spread' if within else 'beyond the seed spread'
        parts.append(f'{title} {mean:+.3f} ± {std:.3f} ({word})')
      else:
        single_seed = True
        parts.append(f'{title} {mean:+.3f}')
    lines.append(f'{b.label} vs {a.label} [{what}]: ' + '; '.join(parts))
  if single_seed:
    lines.insert(0, 'one seed: no spread to compare these differences with (the paper\'s are '
                 'about 0.01); rerun with --seeds=3 or more before reading them')
  return lines


# ----------------------------------------------------------------------------------------------
# Figures (matplotlib's object API, no global pyplot state; exact pixel sizes).


def bar_chart(path: str, aggregates: Sequence[Aggregate],
              compare_filters: Sequence[Tuple[str, int]], title: str,
              bases: Sequence[str] = ('vid2depth', 'ours')) -> Tuple[int, int]:
  """The paper's filter figure: RMSE without / with each filter, per model, as grouped bars.

  Our vid2depth and ours rows (`bases`: the single models, or their ELWF ensembles) are the
  bars (with one-std error bars for several seeds); the paper's published RMSE of vid2depth alone
  on TUM fr3 and X-tion are marked beside them when the filters are the paper's. Returns the
  PNG's (width, height): CHART_SIZE_PX.
  """
  from matplotlib.figure import Figure  # pylint: disable=import-outside-toplevel
  by_key = {a.key: a for a in aggregates}
  categories = ['none'] + [plan_lib.filter_label(k, s) for k, s in compare_filters]
  suffixes = [''] + [f'_{k}{s}' for k, s in compare_filters]
  width_px, height_px = CHART_SIZE_PX
  fig = Figure(figsize=(width_px / 100.0, height_px / 100.0), dpi=100)
  ax = fig.add_axes([0.08, 0.12, 0.90, 0.76])
  x = np.arange(len(categories), dtype=np.float64)
  series = [(name, f'{by_key[name].label} (trained here)') for name in bases if name in by_key]
  bar_width = 0.8 / max(1, len(series) + 1)
  top = 0.0
  for i, (name, label) in enumerate(series):
    means = [by_key[name + s].mean('rmse') if name + s in by_key else float('nan')
             for s in suffixes]
    stds = [by_key[name + s].std('rmse') if name + s in by_key else float('nan')
            for s in suffixes]
    errors = [s if math.isfinite(s) else 0.0 for s in stds]
    positions = x + (i - (len(series) - 1) / 2.0) * bar_width
    bars = ax.bar(positions, means, bar_width, yerr=errors if any(errors) else None,
                  capsize=3, label=label)
    ax.bar_label(bars, labels=[f'{m:.3f}' if math.isfinite(m) else '' for m in means],
                 fontsize=7, padding=2)
    top = max([top] + [m + e for m, e in zip(means, errors) if math.isfinite(m)])
  if tuple(compare_filters) == PAPER_FILTER_FILTERS:
    for (dataset, values), marker in zip(PAPER_FILTER_RMSE.items(), ('o', 's')):
      ax.plot(x, values, linestyle=':', marker=marker, color='0.35' if marker == 's' else 'k',
              label=f'paper: vid2depth alone on {dataset} (other data)')
      top = max([top] + list(values))
  ax.set_xticks(x)
  ax.set_xticklabels([f'({chr(97 + i)}) {c}' for i, c in enumerate(categories)])
  ax.set_ylabel('RMSE [m]')
  ax.set_ylim(0.0, top * 1.25 if top > 0 else 1.0)
  ax.legend(fontsize=7, loc='upper right')
  fig.suptitle(title, fontsize=9)
  fig.savefig(path, dpi=100)
  return width_px, height_px


def subsample(frames: Sequence, count: int) -> List:
  """At most `count` frames, evenly spread over the list (0: all of them)."""
  if count <= 0 or len(frames) <= count:
    return list(frames)
  idx = np.unique(np.linspace(0, len(frames) - 1, count).round().astype(int))
  return [frames[i] for i in idx]

