"""One verdict per claim of the paper, from the per-seed differences of our rows.

The rule (VERDICT_RULE, also written into results.md): every comparison is "row B is better than
row A" for an error metric (lower is better). Its difference is taken seed by seed, B_k - A_k
(relative for claim 4: (B_k - A_k) / A_k), then averaged over the seeds; its spread is the
sample standard deviation of those per-seed differences (results.difference_over_seeds). Then
  |mean| <= spread       -> 'within the seed spread'
  mean < 0 beyond it     -> 'holds'     (B has the lower error)
  mean > 0 beyond it     -> 'reversed'  (A has the lower error)
and with one seed there is no spread: 'no spread (one seed)'. A claim's word is the common word
of its comparisons, or 'mixed (...)' with the count of each word when they differ.

The claims (the issue's wording, the paper's Table 1 on TUM fr3 and its filter figure):
  1. the upsampled-disparity loss (--loss_mode=paper) beats vid2depth's own loss;
  2. ELWF beats one model, for both losses, and beats a plain two-seed ensemble of unflipped
     models (otherwise the gain is ensembling, not flipping);
  3. the median filter after ELWF helps further; and max 15 is the best of the compared filters
     (the paper's figure, on TUM);
  4. the combination (ours + ELWF + median) beats vid2depth, by the paper's margin (-14.3% AbsRel,
     -23.9% RMSE).
"""

import dataclasses
import math
from typing import Dict, List, Mapping, Optional, Sequence, Tuple

from vid2depth_indoor.experiments import plan as plan_lib
from vid2depth_indoor.experiments import results as results_lib

HOLDS = 'holds'
REVERSED = 'reversed'
WITHIN = 'within the seed spread'
ONE_SEED = 'no spread (one seed)'
NOT_RUN = 'not run'
WORDS = (HOLDS, REVERSED, WITHIN)

VERDICT_RULE = (
    'Each comparison reads "B beats A" for an error metric (lower is better). ' +
    results_lib.SPREAD_RULE[0].upper() + results_lib.SPREAD_RULE[1:] +
    ' The verdict: "within the seed spread" when |mean difference| <= its spread; otherwise '
    '"holds" when the mean difference is negative (B has the lower error) and "reversed" when '
    'it is positive. Claim 4 uses relative differences, (B - A) / A per seed. A claim\'s '
    'verdict is the common verdict of its comparisons, or "mixed" with the count of each.')

PAPER_BEST_FILTER = ('max', 15)
"""The lowest RMSE of the paper's filter figure on TUM fr3 (vid2depth alone: 0.947)."""


@dataclasses.dataclass(frozen=True)
class Comparison:
  """'better' beats 'baseline' on one error metric.

  Attributes:
    better: the method key claimed better.
    baseline: the method key it is compared with.
    metric: an error metric of results.METRIC_KEYS (lower is better).
    relative: compare (better - baseline) / baseline instead of the difference.
  """
  better: str
  baseline: str
  metric: str
  relative: bool = False


@dataclasses.dataclass(frozen=True)
class Claim:
  number: int
  text: str
  comparisons: Tuple[Comparison, ...]


def _both(better: str, baseline: str, relative: bool = False) -> Tuple[Comparison, ...]:
  return (Comparison(better, baseline, 'abs_rel', relative),
          Comparison(better, baseline, 'rmse', relative))


def claims(compare_filters: Sequence[Tuple[str, int]], scale: str = 'cpu') -> List[Claim]:
  """The four claims as comparisons of method keys (plan.plan_methods' keys).

  Claim 3's filter ranking compares max 15 with each other compared filter on RMSE (the figure's
  metric), on the filter comparison's rows (plan.filter_bases: after ELWF at the CPU scale);
  it is left out when max 15 is not among compare_filters.
  """
  filter_part: Tuple[Comparison, ...] = ()
  if tuple(PAPER_BEST_FILTER) in [tuple(f) for f in compare_filters]:
    best = '%s%d' % PAPER_BEST_FILTER
    filter_part = tuple(Comparison(f'{base}_{best}', f'{base}_{k}{s}', 'rmse')
                        for base in plan_lib.filter_bases(scale)
                        for k, s in compare_filters if (k, s) != tuple(PAPER_BEST_FILTER))
  return [
      Claim(1, 'the upsampled-disparity loss (--loss_mode=paper) beats vid2depth\'s own loss',
            _both('ours', 'vid2depth')),
      Claim(2, 'ELWF beats one model, for both losses, and beats a two-seed ensemble of '
            'unflipped models (the flip, not the ensembling)',
            _both('vid2depth_elwf', 'vid2depth') + _both('ours_elwf', 'ours') +
            _both('ours_elwf', 'ours_unflipped_ensemble')),
      Claim(3, 'the median filter after ELWF helps further, and max 15 is the best filter',
            _both('vid2depth_elwf_median', 'vid2depth_elwf') +
            _both('ours_elwf_median', 'ours_elwf') + filter_part),
      Claim(4, 'the combination (Ours + ELWF + median) beats vid2depth by the paper\'s margin',
            _both('ours_elwf_median', 'vid2depth', relative=True)),
  ]


def word(mean: float, std: float, within: bool) -> str:
  """The verdict of one comparison from its mean per-seed difference and spread."""
  if not math.isfinite(mean):
    return 'n/a'
  if not math.isfinite(std):
    return ONE_SEED
  if within:
    return WITHIN
  return HOLDS if mean < 0 else REVERSED


def claim_word(words: Sequence[str]) -> str:
  """A claim's verdict: its comparisons' common word, else 'mixed (n word, ...)'."""
  if not words:
    return NOT_RUN
  if len(set(words)) == 1:
    return words[0]
  counts = {w: words.count(w) for w in dict.fromkeys(words)}
  return 'mixed (' + ', '.join(f'{n} {w}' for w, n in counts.items()) + ')'


def paper_difference(c: Comparison) -> Tuple[Optional[float], str]:
  """The paper's difference for a comparison (None where it has no such rows) and its source."""
  i = results_lib.PAPER_KEYS.index(c.metric) if c.metric in results_lib.PAPER_KEYS else None
  table = results_lib.PAPER_TABLE1
  if i is not None and c.better in table and c.baseline in table:
    b, a = table[c.better][i], table[c.baseline][i]
    return ((b - a) / a if c.relative else b - a), 'Table 1'
  # The filter figure (RMSE of vid2depth alone on TUM fr3): quoted for any of our bases.
  names = ['none'] + ['%s%d' % f for f in results_lib.PAPER_FILTER_FILTERS]
  suffix = lambda key: key.rsplit('_', 1)[-1]  # pylint: disable=unnecessary-lambda-assignment
  if c.metric == 'rmse' and suffix(c.better) in names[1:] and suffix(c.baseline) in names[1:]:
    values = results_lib.PAPER_FILTER_RMSE['TUM fr3']
    b, a = values[names.index(suffix(c.better))], values[names.index(suffix(c.baseline))]
    return b - a, 'filter figure, vid2depth alone'
  return None, ''


@dataclasses.dataclass(frozen=True)
class ComparisonResult:
  comparison: Comparison
  label: str
  mean: float
  std: float
  seeds: int
  word: str
  paper: Optional[float]
  paper_source: str


@dataclasses.dataclass(frozen=True)
class ClaimResult:
  claim: Claim
  results: Tuple[ComparisonResult, ...]
  word: str
  extra: Tuple[str, ...] = ()


def _metric_title(metric: str) -> str:
  return results_lib.METRIC_TITLES[results_lib.METRIC_KEYS.index(metric)]


def judge(aggregates: Mapping[str, 'results_lib.Aggregate'],
          compare_filters: Sequence[Tuple[str, int]], scale: str = 'cpu') -> List[ClaimResult]:
  """Every claim's comparisons that our rows allow (the others are left out), with verdicts.

  Args:
    aggregates: {method key: Aggregate} of one split (every table's rows).
    compare_filters: the filter comparison's filters.
    scale: 'paper' or 'cpu' (which rows the filter ranking compares).
  """
  out = []
  for claim in claims(compare_filters, scale):
    rows = []
    for c in claim.comparisons:
      if c.better not in aggregates or c.baseline not in aggregates:
        continue
      a, b = aggregates[c.baseline], aggregates[c.better]
      diffs = results_lib.paired_differences(a, b, c.metric, c.relative)
      mean, std, within = results_lib.difference_over_seeds(diffs)
      paper, source = paper_difference(c)
      rows.append(ComparisonResult(c, f'{b.label} vs {a.label}', mean, std, int(diffs.size),
                                   word(mean, std, within), paper, source))
    extra = []
    if claim.number == 3:
      extra += best_filter_lines(aggregates, compare_filters, scale)
    if claim.number == 4:
      for r in rows:
        if math.isfinite(r.mean) and r.paper is not None:
          reached = 'reached' if r.mean <= r.paper else 'not reached'
          extra.append(f'{_metric_title(r.comparison.metric)} margin: ours {r.mean:+.1%} against '
                       f'the paper\'s {r.paper:+.1%}: {reached} (by the mean)')
    out.append(ClaimResult(claim, tuple(rows), claim_word([r.word for r in rows]), tuple(extra)))
  return out


def best_filter_lines(aggregates: Mapping[str, 'results_lib.Aggregate'],
                      compare_filters: Sequence[Tuple[str, int]], scale: str) -> List[str]:
  """Which compared filter has the lowest mean RMSE and AbsRel, per filtered row."""
  lines = []
  for base in plan_lib.filter_bases(scale):
    keys = [(f'{base}_{k}{s}', plan_lib.filter_label(k, s)) for k, s in compare_filters]
    keys = [(k, name) for k, name in keys if k in aggregates]
    if not keys or base not in aggregates:
      continue
    parts = []
    for metric in ('rmse', 'abs_rel'):
      means = [(aggregates[k].mean(metric), name) for k, name in keys]
      finite = [m for m in means if math.isfinite(m[0])]
      if finite:
        best = min(finite)
        parts.append(f'{_metric_title(metric)} {best[1]} ({best[0]:.3f})')
    lines.append(f'best filter on {aggregates[base].label}, by the mean: ' + ', '.join(parts) +
                 '; the paper\'s figure: max 15 (vid2depth alone on TUM fr3, RMSE 0.947)')
  return lines


def _format(value: float, relative: bool) -> str:
  if value is None or not math.isfinite(value):
    return '-'
  return f'{value:+.1%}' if relative else f'{value:+.3f}'


def markdown_lines(results: Sequence[ClaimResult], title: str) -> List[str]:
  """The verdict section of results.md: the rule, then per claim its word and comparisons."""
  lines = [f'## {title}', '', f'Rule: {VERDICT_RULE}', '']
  for r in results:
    lines.append(f'### Claim {r.claim.number}: {r.claim.text}: **{r.word}**')
    lines.append('')
    if not r.results:
      lines += ['(its rows were not run: add --tables=table1,filters)', '']
      continue
    lines.append('| comparison | metric | ours: mean difference ± spread | seeds | paper | '
                 'verdict |')
    lines.append('| --- | --- | --- | --- | --- | --- |')
    for c in r.results:
      rel = c.comparison.relative
      spread = '' if not math.isfinite(c.std) else (
          f' ± {c.std:.1%}' if rel else f' ± {c.std:.3f}')
      paper = _format(c.paper, rel) + (f' ({c.paper_source})' if c.paper is not None and
                                       c.paper_source != 'Table 1' else '')
      lines.append(f'| {c.label} | {_metric_title(c.comparison.metric)}'
                   f'{" (relative)" if rel else ""} | {_format(c.mean, rel)}{spread} | '
                   f'{c.seeds} | {paper} | {c.word} |')
    lines.append('')
    lines += [f'- {e}' for e in r.extra] + ([''] if r.extra else [])
  return lines


def text_lines(results: Sequence[ClaimResult]) -> List[str]:
  """One line per claim for the console: 'claim N (...): word'."""
  return [f'claim {r.claim.number} ({r.claim.text}): {r.word}' for r in results]


PAPER_SETTING = {
    'dataset': 'TUM RGB-D fr3/long_office_household (Table 1; 500 training frames), their own '
               'X-tion recording (Table 2)',
    'resolution': '320x192',
    'training': '627 epochs (about 200000 steps) with the 3D (ICP) loss, weight 0.1',
    'evaluation': 'their protocol on all test frames; one model per row, no seed spread',
}


def setting_lines(settings: 'plan_lib.ExperimentSettings',
                  run_config: Optional[dict], test_frames: Dict[str, int]) -> List[str]:
  """What differs from the paper's setting: ours beside the paper's, one line per aspect.

  Args:
    settings: the experiment's settings.
    run_config: config.json of one of our runs (resolution and steps as trained), or None.
    test_frames: {split: test frames evaluated}.
  """
  if run_config:
    d, tr, lo = run_config['data'], run_config['train'], run_config['loss']
    resolution = f'{d["img_width"]}x{d["img_height"]}'
    steps = tr['train_steps']
    training = (f'{steps} step{"" if steps == 1 else "s"}, batch {d["batch_size"]}, 3D loss '
                f'weight {lo["icp_weight"]}')
  else:
    resolution = f'{settings.img_width}x{settings.img_height}'
    training = 'as the commands say (no run config read)'
  if settings.scale == 'cpu':
    levers = (f'the indoor CPU recipe, read from {settings.recipe.train_flagfile}: '
              f'{" ".join(settings.recipe.train_args)}; gen_data from '
              f'{settings.recipe.gen_data_flagfile}: {" ".join(settings.recipe.gen_data_args)}'
              ' (every run: the recipe with its --loss_mode, flip and seed replaced)')
  else:
    levers = f'the paper\'s flagfile {settings.paper_flagfile} ' + (
        ' '.join(settings.train_overrides) or '(no overrides)')
  frames = ', '.join(f'{n} test frames ({split} split)' for split, n in test_frames.items())
  return [
      f'- dataset: ours {settings.dataset_label} ({settings.dataset_name}, depth range '
      f'{settings.eval_dataset}); paper {PAPER_SETTING["dataset"]}',
      f'- resolution: ours {resolution}; paper {PAPER_SETTING["resolution"]}',
      f'- training: ours {training}; paper {PAPER_SETTING["training"]}',
      f'- levers: ours {levers}; paper: its own loss weights (tum_paper.flags)',
      f'- evaluation: ours {frames}, {settings.scaling} scaling, {len(settings.seeds)} seed(s) '
      f'({",".join(map(str, settings.seeds))}); paper {PAPER_SETTING["evaluation"]}',
  ]
