"""vid2depth_indoor/experiments/verdicts.py: the verdict rule and the four claims."""

import numpy as np
import pytest

from vid2depth_indoor.experiments import plan
from vid2depth_indoor.experiments import results
from vid2depth_indoor.experiments import verdicts
from tests.experiments.test_results import summary

SEEDS = (1, 2, 3)


def rows(values):
  """{key: (rmse per seed, abs_rel per seed)} -> {key: Aggregate}."""
  out = {}
  for key, (rmse, abs_rel) in values.items():
    errors = [dict(rmse=r, abs_rel=a, sq_rel=0.1, rmse_log=0.3, a1=0.7, a2=0.9, a3=0.95)
              for r, a in zip(rmse, abs_rel)]
    out[key] = results.aggregate(key, key, [summary(e) for e in errors], SEEDS)
  return out


def test_word_rule():
  assert verdicts.word(-0.2, 0.1, False) == 'holds'
  assert verdicts.word(0.2, 0.1, False) == 'reversed'
  assert verdicts.word(0.05, 0.1, True) == 'within the seed spread'
  assert verdicts.word(-0.2, float('nan'), False) == 'no spread (one seed)'
  assert verdicts.claim_word(['holds', 'holds']) == 'holds'
  assert verdicts.claim_word(['holds', 'reversed', 'holds']) == 'mixed (2 holds, 1 reversed)'
  assert verdicts.claim_word([]) == 'not run'


def test_paper_differences():
  c = verdicts.Comparison('ours', 'vid2depth', 'abs_rel')
  assert verdicts.paper_difference(c)[0] == pytest.approx(0.285 - 0.308)
  c = verdicts.Comparison('ours_elwf_median', 'vid2depth', 'abs_rel', relative=True)
  assert verdicts.paper_difference(c)[0] == pytest.approx(-0.1429, abs=1e-4)  # -14.3%
  c = verdicts.Comparison('ours_elwf_median', 'vid2depth', 'rmse', relative=True)
  assert verdicts.paper_difference(c)[0] == pytest.approx(-0.239, abs=1e-3)  # -23.9%
  c = verdicts.Comparison('vid2depth_elwf_max15', 'vid2depth_elwf_median35', 'rmse')
  value, source = verdicts.paper_difference(c)
  assert value == pytest.approx(0.947 - 1.028) and 'figure' in source
  assert verdicts.paper_difference(
      verdicts.Comparison('ours_elwf', 'ours_unflipped_ensemble', 'rmse'))[0] is None


def test_judge_the_four_claims_against_numpy():
  base = np.array([1.0, 1.1, 1.2])
  data = rows({
      'vid2depth': (base, base / 4),
      'ours': (base - [0.10, 0.12, 0.08], base / 4 - 0.01),      # claim 1 holds
      'vid2depth_elwf': (base + [0.01, -0.02, 0.005], base / 4),  # within
      'ours_elwf': (base - [0.20, 0.22, 0.18], base / 4 - 0.02),
      'ours_unflipped_ensemble': (base - [0.30, 0.31, 0.29], base / 4 - 0.03),  # reversed
      'vid2depth_elwf_median': (base - 0.05, base / 4 - 0.001),
      'ours_elwf_median': (base - [0.25, 0.27, 0.26], base / 4 - 0.03),
      'vid2depth_elwf_max15': (base - 0.2, base / 4),
      'vid2depth_elwf_median35': (base - 0.1, base / 4),
      'vid2depth_elwf_median55': (base - 0.3, base / 4),
  })
  judged = {r.claim.number: r for r in verdicts.judge(data, plan.PAPER_FILTERS, 'cpu')}
  c1 = judged[1]
  assert [r.comparison.metric for r in c1.results] == ['abs_rel', 'rmse']
  d = np.array([-0.10, -0.12, -0.08])
  assert c1.results[1].mean == pytest.approx(d.mean())
  assert c1.results[1].std == pytest.approx(d.std(ddof=1))
  assert c1.results[1].paper == pytest.approx(0.920 - 1.067)
  # AbsRel: a constant -0.01 on every seed (spread 0): holds.
  assert c1.word == 'holds' and c1.results[0].seeds == 3
  c2 = {(r.comparison.better, r.comparison.baseline, r.comparison.metric): r.word
        for r in judged[2].results}
  assert c2[('vid2depth_elwf', 'vid2depth', 'rmse')] == 'within the seed spread'
  assert c2[('ours_elwf', 'ours', 'rmse')] == 'holds'
  assert c2[('ours_elwf', 'ours_unflipped_ensemble', 'rmse')] == 'reversed'
  assert judged[2].word.startswith('mixed (')
  # Claim 3: max 15 vs median 35 holds, vs median 55 is reversed (every seed -0.1 / +0.1);
  # the ours filter rows were not run, so they are left out.
  c3 = {(r.comparison.better, r.comparison.baseline): r.word for r in judged[3].results
        if 'max15' in r.comparison.better}
  assert c3 == {('vid2depth_elwf_max15', 'vid2depth_elwf_median35'): 'holds',
                ('vid2depth_elwf_max15', 'vid2depth_elwf_median55'): 'reversed'}
  assert any('best filter on vid2depth_elwf, by the mean: RMSE median 55' in e
             for e in judged[3].extra)
  # Claim 4: relative differences per seed, and the margin by the mean.
  rel = (data['ours_elwf_median'].values['rmse'] - base) / base
  c4 = judged[4].results[1]
  assert c4.comparison.relative and c4.mean == pytest.approx(rel.mean())
  assert c4.std == pytest.approx(np.std(rel, ddof=1))
  assert judged[4].word == 'holds'
  reached = 'reached' if rel.mean() <= (0.812 - 1.067) / 1.067 else 'not reached'
  assert f'RMSE margin: ours {rel.mean():+.1%} against the paper\'s -23.9%: {reached}' in \
      judged[4].extra[1]
  md = '\n'.join(verdicts.markdown_lines(list(judged.values()), 'Verdicts'))
  assert 'Rule: ' in md and '|mean difference| <= its spread' in md
  assert '### Claim 1: ' in md and '**holds**' in md
  assert f'| ours vs vid2depth | RMSE | {d.mean():+.3f} ± {d.std(ddof=1):.3f} | 3 | -0.147 | ' \
         'holds |' in md
  text = verdicts.text_lines(list(judged.values()))
  assert text[0].startswith('claim 1 (') and text[0].endswith(': holds')


def test_claims_without_max15_leave_the_ranking_out():
  c3 = verdicts.claims([('median', 35), ('median', 55)], 'cpu')[2]
  assert all('max' not in c.better for c in c3.comparisons)
  c3 = verdicts.claims(plan.PAPER_FILTERS, 'paper')[2]
  assert ('vid2depth_max15', 'vid2depth_median35') in [(c.better, c.baseline)
                                                      for c in c3.comparisons]
