"""Result tables as aligned text or Markdown: depth (the paper's Tables 1-2) and ego-motion.

`depth_table(summaries)` has one row per method in the paper's column order
  Method | RMSE | AbsRel | SqRel | RMSE(log) | d<1.25 | d<1.25^2 | d<1.25^3 | frames used / skipped
and `egomotion_table(summaries)` the same style for ATE/RPE. `format_table` is the generic
printer both use (the experiments script prints its tables with it too).
"""

from __future__ import annotations

import math
from typing import Optional, Sequence

DEPTH_COLUMNS = ('Method', 'RMSE', 'AbsRel', 'SqRel', 'RMSE(log)', 'd<1.25', 'd<1.25^2',
                 'd<1.25^3', 'frames used / skipped')
DEPTH_KEYS = ('rmse', 'abs_rel', 'sq_rel', 'rmse_log', 'a1', 'a2', 'a3')
"""compute_errors keys of DEPTH_COLUMNS[1:8]."""

EGOMOTION_COLUMNS = ('Method', 'ATE (SfMLearner)', 'ATE RMSE', 'RPE trans RMSE',
                     'RPE rot RMSE (deg)', 'snippets used / skipped')


def format_number(value: float, digits: int = 3) -> str:
  """A metric with fixed decimals; '-' for NaN (e.g. a method with no usable frame)."""
  if value is None or (isinstance(value, float) and math.isnan(value)):
    return '-'
  return f'{value:.{digits}f}'


def format_table(columns: Sequence[str], rows: Sequence[Sequence[str]], markdown: bool = False,
                 title: Optional[str] = None) -> str:
  """Aligned plain-text (or Markdown) table of string cells; numbers are right-aligned.

  Args:
    columns: header cells.
    rows: rows of cells (str), as many as columns.
    markdown: a GitHub-Markdown table instead of plain text.
    title: an optional line above the table (bold in Markdown).

  Returns:
    The table, lines joined by newlines, no trailing newline.
  """
  for row in rows:
    if len(row) != len(columns):
      raise ValueError(f'a table row has {len(row)} cells, the header {len(columns)}')
  widths = [max([len(c)] + [len(str(row[i])) for row in rows]) for i, c in enumerate(columns)]
  numeric = [bool(rows) and all(_is_number(str(row[i])) for row in rows)
             for i in range(len(columns))]

  def cell(text: str, i: int) -> str:
    return str(text).rjust(widths[i]) if numeric[i] else str(text).ljust(widths[i])

  lines = []
  if title:
    lines += [f'**{title}**' if markdown else title, '']
  if markdown:
    lines.append('| ' + ' | '.join(cell(c, i) for i, c in enumerate(columns)) + ' |')
    lines.append('| ' + ' | '.join(('-' * (widths[i] - 1) + ':') if numeric[i] else '-' * widths[i]
                                   for i in range(len(columns))) + ' |')
    lines += ['| ' + ' | '.join(cell(v, i) for i, v in enumerate(row)) + ' |' for row in rows]
  else:
    lines.append('  '.join(cell(c, i) for i, c in enumerate(columns)).rstrip())
    lines.append('  '.join('-' * w for w in widths))
    lines += ['  '.join(cell(v, i) for i, v in enumerate(row)).rstrip() for row in rows]
  return '\n'.join(lines)


def _is_number(text: str) -> bool:
  if text == '-':
    return True
  try:
    float(text)
    return True
  except ValueError:
    return False


def depth_table(summaries: Sequence, markdown: bool = False, title: Optional[str] = None,
                digits: int = 3, dataset: Optional[str] = None) -> str:
  """The depth results table, one row per DepthSummary (vid2depth_indoor.evaluation.depth).

  Args:
    summaries: DepthSummary objects (method, errors, frames_used, frames_skipped).
    markdown: Markdown instead of plain text.
    title: optional caption line.
    digits: decimals of the metrics.
    dataset: if given, a 'Dataset' column after 'Method' with this value (the paper's layout).
  """
  columns = list(DEPTH_COLUMNS)
  if dataset is not None:
    columns.insert(1, 'Dataset')
  rows = []
  for s in summaries:
    row = [s.method] + [format_number(s.errors.get(k, float('nan')), digits)
                        for k in DEPTH_KEYS] + [f'{s.frames_used} / {s.frames_skipped}']
    if dataset is not None:
      row.insert(1, dataset)
    rows.append(row)
  return format_table(columns, rows, markdown=markdown, title=title)


def skipped_note(summaries: Sequence) -> str:
  """One line per method that skipped frames, with the reasons and counts ('' if none)."""
  lines = []
  for s in summaries:
    if s.frames_skipped:
      reasons = ', '.join(f'{status}: {count}' for status, count in sorted(s.skipped.items()))
      lines.append(f'{s.method}: {s.frames_skipped} frames skipped ({reasons})')
  return '\n'.join(lines)


def egomotion_table(summaries: Sequence, markdown: bool = False, title: Optional[str] = None,
                    digits: int = 4) -> str:
  """The ego-motion table, one row per EgomotionSummary (vid2depth_indoor.evaluation.egomotion).

  'ATE (SfMLearner)' is SfMLearner's snippet figure sqrt(sum ||e||^2) / N (mean +- std over
  snippets), not an RMSE; 'ATE RMSE' is the true RMSE after the same alignment.
  """
  rows = []
  for s in summaries:
    rows.append([
        s.method,
        f'{format_number(s.ate_sfmlearner_mean, digits)} +- '
        f'{format_number(s.ate_sfmlearner_std, digits)}',
        format_number(s.ate_rmse_mean, digits),
        format_number(s.rpe_trans_rmse, digits),
        format_number(s.rpe_rot_rmse_deg, digits),
        f'{s.snippets_used} / {s.snippets_skipped}',
    ])
  return format_table(EGOMOTION_COLUMNS, rows, markdown=markdown, title=title)
