"""vid2depth_indoor/experiments/results.py: aggregation over seeds, the spread rule, tables,
notes and the filter chart."""

import math
from types import SimpleNamespace

import numpy as np
import pytest
from PIL import Image

from vid2depth_indoor.experiments import plan
from vid2depth_indoor.experiments import results


def summary(errors, used=10, skipped=0):
  return SimpleNamespace(errors=errors, frames_used=used, frames_skipped=skipped)


def metrics(rmse, abs_rel=0.2):
  return dict(rmse=rmse, abs_rel=abs_rel, sq_rel=0.1, rmse_log=0.3, a1=0.7, a2=0.9, a3=0.95)


def row(key, rmse_values, abs_rel_values=None, seeds=None):
  abs_rel_values = abs_rel_values or [0.2] * len(rmse_values)
  return results.aggregate(key, key, [summary(metrics(r, a)) for r, a in
                                      zip(rmse_values, abs_rel_values)], seeds or ())


def test_aggregate_mean_and_sample_std():
  a = results.aggregate('ours', 'Ours', [summary(metrics(1.0), used=9), summary(metrics(1.2)),
                                         summary(metrics(1.4), skipped=2)], (1, 2, 3))
  assert a.seeds == 3 and a.seed_ids == (1, 2, 3)
  assert a.mean('rmse') == pytest.approx(1.2)
  assert a.std('rmse') == pytest.approx(0.2)  # sample std of 1.0, 1.2, 1.4
  assert (a.frames_used, a.frames_skipped) == (9, 2)
  assert math.isnan(results.aggregate('ours', 'Ours', [summary(metrics(1.0))]).std('rmse'))
  with pytest.raises(ValueError, match='2 results for 3 seeds'):
    results.aggregate('ours', 'Ours', [summary(metrics(1.0))] * 2, (1, 2, 3))
  assert results.format_cell(1.2, 0.2) == '1.200 ± 0.200'
  assert results.format_cell(1.2, float('nan')) == '1.200'
  assert results.format_cell(float('nan'), float('nan')) == '-'


def test_paired_differences_and_the_spread_rule():
  a = row('a', [1.0, 1.2, 1.4], seeds=(1, 2, 3))
  b = row('b', [0.9, 1.0, 1.35], seeds=(1, 2, 3))
  diffs = results.paired_differences(a, b, 'rmse')
  np.testing.assert_allclose(diffs, [-0.1, -0.2, -0.05])
  mean, std, within = results.difference_over_seeds(diffs)
  # Hand-computed: mean -0.35/3; deviations 0.01667, -0.08333, 0.06667.
  assert mean == pytest.approx(-0.116667, abs=1e-6)
  assert std == pytest.approx(np.sqrt((0.0166667**2 + 0.0833333**2 + 0.0666667**2) / 2), abs=1e-6)
  assert not within  # |-0.117| > 0.076
  rel = results.paired_differences(a, b, 'rmse', relative=True)
  np.testing.assert_allclose(rel, [-0.1, -0.2 / 1.2, -0.05 / 1.4])
  # Within: differences of both signs.
  assert results.difference_over_seeds([0.1, -0.05, 0.02])[2]
  # One seed: no spread; none: no mean. NaN seeds are left out.
  assert results.difference_over_seeds([0.1])[1:] == (pytest.approx(float('nan'), nan_ok=True),
                                                      False)
  assert math.isnan(results.difference_over_seeds([])[0])
  assert results.difference_over_seeds([0.1, float('nan'), 0.3])[0] == pytest.approx(0.2)
  with pytest.raises(ValueError, match='other seeds'):
    results.paired_differences(row('a', [1.0], seeds=(1,)), row('b', [1.0], seeds=(2,)), 'rmse')


def test_table_rows_quote_the_paper():
  rows = [results.aggregate('ours_elwf_median', 'Ours + ELWF + median 35',
                            [summary(metrics(0.5)), summary(metrics(0.7))]),
          results.aggregate('ours_unflipped_ensemble', 'control', [summary(metrics(0.6))] * 2)]
  columns, cells = results.table_rows('table1', rows, plan.PAPER_FILTERS)
  assert columns[:9] == ['Method', 'RMSE', 'AbsRel', 'SqRel', 'RMSE(log)', 'd<1.25',
                         'd<1.25^2', 'd<1.25^3', 'frames used / skipped']
  paper_rmse = columns.index('paper RMSE (TUM fr3)')
  assert cells[0][1] == '0.600 ± 0.141'  # sample std of 0.5, 0.7: 0.1 * sqrt(2)
  assert cells[0][paper_rmse] == '0.812'  # the paper's Table 1, last row
  assert cells[1][paper_rmse] == '-'  # the paper has no control rows
  _, cells2 = results.table_rows('table2', rows[:1], plan.PAPER_FILTERS)
  assert '1.412' in cells2[0]  # Table 2 (X-tion)
  records = results.csv_records('table1', 'block', rows, plan.PAPER_FILTERS)
  assert records[0]['rmse_mean'] == pytest.approx(0.6)
  assert records[0]['rmse_std'] == pytest.approx(np.std([0.5, 0.7], ddof=1))
  assert records[0]['paper_rmse'] == 0.812 and records[1]['paper_rmse'] == ''


def test_filter_rows_quote_the_figure():
  assert results.paper_values('filters', 'vid2depth_median35', plan.PAPER_FILTERS) == {
      'rmse (TUM fr3)': 1.028, 'rmse (X-tion)': 1.419}
  assert results.paper_values('filters', 'ours_median35', plan.PAPER_FILTERS) == {}
  # After ELWF (the CPU scale) the figure has no such row.
  assert results.paper_values('filters', 'vid2depth_elwf_median35', plan.PAPER_FILTERS) == {}
  assert results.paper_values('filters', 'vid2depth', [('max', 3)]) == {}


def test_comparison_notes_use_the_per_seed_spread():
  base = row('ours', [1.00, 1.10])
  small = row('ours_elwf', [1.01, 1.08])   # differences +0.01, -0.02: within
  big = row('ours_elwf_median', [0.50, 0.52])  # -0.51, -0.56 from ours_elwf: beyond
  notes = results.comparison_notes('table1', [base, small, big])
  assert len(notes) == 2
  assert notes[0].startswith('ours_elwf vs ours [ELWF on ours]: RMSE -0.005 ± 0.021 '
                             '(within the seed spread)')  # std of +0.01, -0.02: 0.0212
  assert notes[1].startswith('ours_elwf_median vs ours_elwf [the median filter after ELWF]: '
                             'RMSE -0.535 ± 0.035 (beyond the seed spread)')
  single = results.comparison_notes('table1', [row('ours', [1.0]), row('ours_elwf', [0.9])])
  assert single[0].startswith('one seed: no spread')
  assert 'RMSE -0.100' in single[1] and '±' not in single[1]
  filters = results.comparison_notes('filters', [base, row('ours_max15', [2.0, 2.0])])
  assert len(filters) == 1 and 'ours_max15 vs ours [the filter alone]' in filters[0]
  after = results.comparison_notes(
      'filters', [row('ours_elwf', [1.0, 1.1]), row('ours_elwf_max15', [0.9, 1.0])],
      filter_bases=plan.filter_bases('cpu'))
  assert len(after) == 1 and 'RMSE -0.100 ± 0.000 (beyond the seed spread)' in after[0]


@pytest.mark.parametrize('scale', ['paper', 'cpu'])
def test_bar_chart_png(tmp_path, scale):
  rows = []
  for name in plan.filter_bases(scale):
    for suffix in ('', '_max15', '_median35', '_median55'):
      rows.append(row(name + suffix, [1.0, 1.2]))
  path = tmp_path / 'chart.png'
  size = results.bar_chart(str(path), rows, plan.PAPER_FILTERS, 'test chart',
                           bases=plan.filter_bases(scale))
  with Image.open(path) as image:
    assert image.size == size == results.CHART_SIZE_PX
    pixels = np.asarray(image.convert('RGB'))
  assert pixels.std() > 10  # something was drawn


def test_subsample_keeps_the_ends_and_spreads_evenly():
  frames = list(range(160))
  assert results.subsample(frames, 0) == frames and results.subsample(frames, 500) == frames
  assert results.subsample(frames, 5) == [0, 40, 80, 119, 159]
  assert results.subsample(frames, 1) == [0]
