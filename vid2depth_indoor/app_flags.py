"""absl flag glue for the programs: flags defined from config.py's fields, and back.

Only the programs (vid2depth_indoor/*.py apps, gen_data) import this; library code never sees
FLAGS. A flag's default and help text come from the dataclass field it sets, so there is one
source of defaults (STYLE.md 2.2).
"""

from __future__ import annotations

import dataclasses
import os
import sys
from typing import Dict, Iterable, Optional

from absl import flags

from vid2depth_indoor import config as config_lib

_CHOICES = {
    'loss_mode': config_lib.LOSS_MODES,
    'translation_direction': config_lib.TRANSLATION_DIRECTIONS,
    'translation_length': config_lib.TRANSLATION_LENGTHS,
    'precision': config_lib.PRECISIONS,
    'batch_norm': config_lib.BATCH_NORM_MODES,
    'ssim_mask_pool': ('avg', 'min'),
    'mask_edge_rule': ('original', 'inclusive'),
    'inverse_motion': ('negate', 'matrix'),
    'icp_decomposition': ('original', 'exact'),
    'smooth_normalization': config_lib.SMOOTH_NORMALIZATIONS,
    'disp_activation': config_lib.DISP_ACTIVATIONS,
    'learning_rate_decay': config_lib.LEARNING_RATE_DECAYS,
    'flip_mode': ('mirror', 'direct'),
    'member_normalization': ('none', 'median'),
    'combine': ('mean', 'pp'),
    'filter': ('median', 'max', 'none'),
    'scaling': ('median', 'gt_mean', 'none'),
}


def define_flags(section_cls, names: Optional[Iterable[str]] = None,
                 rename: Optional[Dict[str, str]] = None,
                 flag_values: flags.FlagValues = flags.FLAGS) -> None:
  """Defines one absl flag per dataclass field (all fields, or `names`).

  Args:
    section_cls: a config.py dataclass.
    names: the fields to expose (default: all).
    rename: field name -> flag name, where the two differ.
    flag_values: the FlagValues to define into.
  """
  rename = rename or {}
  for field in dataclasses.fields(section_cls):
    if names is not None and field.name not in names:
      continue
    flag_name = rename.get(field.name, field.name)
    help_text = config_lib.field_doc(section_cls, field.name)
    default = field.default
    if field.name in _CHOICES:
      flags.DEFINE_enum(flag_name, default, _CHOICES[field.name], help_text,
                        flag_values=flag_values)
    elif isinstance(default, bool):
      flags.DEFINE_bool(flag_name, default, help_text, flag_values=flag_values)
    elif isinstance(default, int):
      flags.DEFINE_integer(flag_name, default, help_text, flag_values=flag_values)
    elif isinstance(default, float):
      flags.DEFINE_float(flag_name, default, help_text, flag_values=flag_values)
    else:
      flags.DEFINE_string(flag_name, default, help_text, flag_values=flag_values)


def section_from_flags(section_cls, names: Optional[Iterable[str]] = None,
                       rename: Optional[Dict[str, str]] = None,
                       flag_values: flags.FlagValues = flags.FLAGS, **overrides):
  """Builds a config section from the flags `define_flags` made (plus explicit overrides)."""
  rename = rename or {}
  values = {}
  for field in dataclasses.fields(section_cls):
    if names is not None and field.name not in names:
      continue
    values[field.name] = flag_values[rename.get(field.name, field.name)].value
  values.update(overrides)
  return section_cls(**values)


def fail(message: str, code: int = 1) -> None:
  """Ends a program with one line on stderr and no traceback."""
  sys.stderr.write(f'error: {message}\n')
  sys.stderr.flush()
  sys.exit(code)


def exit_at_once(code: int = 0) -> None:
  """Ends the program now, without the interpreter's shutdown (fail_at_once's reason, and
  train_lib.DISTRIBUTED_ITERATORS'); everything that must survive has been written."""
  sys.stdout.flush()
  sys.stderr.flush()
  os._exit(code)  # pylint: disable=protected-access


def fail_at_once(message: str, code: int = 1) -> None:
  """fail(), but without the interpreter's shutdown: for programs that stop while TensorFlow's
  own threads (a tf.data prefetch, a summary writer) are still live, where tearing down the
  interpreter under them has aborted the process (SIGABRT, exit -6, after the work was saved).
  Callers have already written everything that must survive (checkpoints, summaries)."""
  sys.stdout.flush()
  sys.stderr.write(f'error: {message}\n')
  exit_at_once(code)


def reject_extra_arguments(argv) -> None:
  """fail()s when absl left positional arguments in argv (a flag written without --)."""
  if len(argv) > 1:
    fail(f'unexpected arguments {argv[1:]}; flags look like --name=value')


def expand_flagfiles(argv, _depth: int = 0):
  """Inlines every --flagfile=F argument, resolving a flagfile named INSIDE a flagfile relative
  to that file's folder (absl resolves it against the working directory, so the shipped
  `*_flipped.flags`, which include their unflipped twin, would only work from their folder).

  Lines starting with '#' or '//' and blank lines are skipped, as absl does.
  """
  if _depth > 20:
    fail('--flagfile nesting deeper than 20 levels (a flagfile including itself?)')
  out = []
  args = list(argv)
  i = 0
  while i < len(args):
    arg = args[i]
    path = None
    if arg.startswith('--flagfile=') or arg.startswith('-flagfile='):
      path = arg.split('=', 1)[1]
    elif arg in ('--flagfile', '-flagfile') and i + 1 < len(args):
      path = args[i + 1]
      i += 1
    if path is None:
      out.append(arg)
    else:
      path = os.path.expanduser(path.strip())
      try:
        with open(path) as f:
          lines = [ln.strip() for ln in f]
      except OSError as e:
        fail(f'--flagfile={path}: cannot read it ({e.strerror})')
      base = os.path.dirname(os.path.abspath(path))
      nested = []
      for line in lines:
        if not line or line.startswith('#') or line.startswith('//'):
          continue
        if line.startswith('--flagfile='):
          inner = os.path.expanduser(line.split('=', 1)[1].strip())
          if not os.path.isabs(inner):
            inner = os.path.join(base, inner)
          line = '--flagfile=' + inner
        nested.append(line)
      out.extend(expand_flagfiles(nested, _depth + 1))
    i += 1
  return out
