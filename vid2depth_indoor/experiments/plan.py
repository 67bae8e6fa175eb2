"""The plan of the paper's experiments: settings, training runs, rows, and the commands.

Two scales:
  'paper': the paper's flagfiles (tum_paper.flags; tum_vid2depth.flags for the vid2depth-defaults
    control) with the program's own image size and overrides (--train_steps, --batch_size, ...).
  'cpu': the indoor CPU recipe, READ from its two flagfiles (vid2depth_indoor/flagfiles/
    indoor_cpu.flags for train.py, gen_data/flagfiles/indoor_cpu.flags for gen_data) when the
    settings are made. Every run takes the recipe's flags as they are; the runner replaces only
    --loss_mode, the flip, the seed, --data_dir, --checkpoint_dir and (when given) --train_steps,
    so the vid2depth and ours rows differ in --loss_mode alone and each flipped member in
    --flip_images alone. A re-tuned recipe changes the commands, hence the stamps: old runs are
    then refused, never silently mixed with new ones.
"""

import dataclasses
import os
import sys
from typing import Dict, Iterable, List, Mapping, Optional, Sequence, Tuple

REPO_ROOT = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
FLAGFILE_DIR = os.path.join(REPO_ROOT, 'vid2depth_indoor', 'flagfiles')
TRAIN_PROGRAM = os.path.join(REPO_ROOT, 'vid2depth_indoor', 'train.py')
GEN_DATA_PROGRAM = os.path.join(REPO_ROOT, 'gen_data', 'gen_data.py')
CPU_TRAIN_FLAGFILE = os.path.join(FLAGFILE_DIR, 'indoor_cpu.flags')
CPU_GEN_DATA_FLAGFILE = os.path.join(REPO_ROOT, 'gen_data', 'flagfiles', 'indoor_cpu.flags')
PAPER_FLAGFILE = os.path.join(FLAGFILE_DIR, 'tum_paper.flags')
VID2DEPTH_FLAGFILE = os.path.join(FLAGFILE_DIR, 'tum_vid2depth.flags')

SCALES = ('paper', 'cpu')
TABLES = ('table1', 'table2', 'filters')
CPU_DEFAULT_TABLES = ('table1', 'filters')
PAPER_FILTERS = (('max', 15), ('median', 35), ('median', 55))
"""The filters of the paper's filter figure (--compare_filters' default)."""
CPU_DEFAULT_SEEDS = 3
CONTROL_SEED_OFFSET = 500
"""The unflipped-ensemble control's second model trains with seed + this (any other seed)."""

# train.py flags the runner sets itself on every run of the CPU preset (the recipe's are replaced).
CPU_RUN_FLAGS = ('loss_mode', 'flip_images', 'seed', 'data_dir', 'checkpoint_dir', 'train_steps')
# gen_data flags the runner sets itself (the recipe's are replaced).
GEN_DATA_RUN_FLAGS = ('dataset_name', 'dataset_dir', 'data_dir', 'test_split', 'overwrite')
# The flags both halves of the recipe must agree on.
SHARED_RECIPE_FLAGS = ('img_height', 'img_width', 'seq_length')


class ExperimentError(RuntimeError):
  """A stage failed or the inputs are unusable (one line; says what to do)."""


# ----------------------------------------------------------------------------------------------
# Flagfiles.


def read_flagfile(path: str) -> Tuple[str, ...]:
  """The flags of an absl flagfile, in file order ('#' and '//' comments and blank lines dropped).

  Raises:
    ExperimentError: no such file, a line that is not a flag, or a nested --flagfile.
  """
  try:
    with open(path) as f:
      lines = f.read().splitlines()
  except OSError as e:
    raise ExperimentError(f'flagfile {path}: {e.strerror or e}') from e
  out = []
  for number, line in enumerate(lines, start=1):
    text = line.strip()
    if not text or text.startswith(('#', '//')):
      continue
    if not text.startswith('--') or len(text) < 3:
      raise ExperimentError(f'{path}:{number}: {text!r} is not a flag (--name=value)')
    if flag_name(text) == 'flagfile':
      raise ExperimentError(f'{path}:{number}: nested --flagfile is not supported here')
    out.append(text)
  return tuple(out)


def flag_name(arg: str) -> str:
  """'--name=value' or '--name' -> 'name' (a '--noname' boolean stays 'noname')."""
  return arg[2:].split('=', 1)[0]


def sets_flag(arg: str, name: str) -> bool:
  """Whether an argument sets flag `name` (--name, --name=..., or the boolean --noname)."""
  return flag_name(arg) in (name, 'no' + name)


def flag_value(args: Sequence[str], name: str) -> Optional[str]:
  """The last value `args` give flag `name` ('true'/'false' for booleans; None if unset)."""
  value = None
  for arg in args:
    if flag_name(arg) == name:
      value = arg.split('=', 1)[1] if '=' in arg else 'true'
    elif flag_name(arg) == 'no' + name:
      value = 'false'
  return value


def without_flags(args: Sequence[str], names: Iterable[str]) -> List[str]:
  names = tuple(names)
  return [a for a in args if not any(sets_flag(a, n) for n in names)]


@dataclasses.dataclass(frozen=True)
class Recipe:
  """The CPU preset: the two halves of the indoor recipe as read from their flagfiles.

  Attributes:
    train_flagfile: path of train.py's half.
    gen_data_flagfile: path of gen_data's half.
    train_args: its flags, minus those the runner sets on every run (CPU_RUN_FLAGS).
    gen_data_args: gen_data's flags, minus GEN_DATA_RUN_FLAGS.
    img_height, img_width, seq_length: what both halves say (they must agree).
    train_steps: the recipe's --train_steps (None if it has none).
  """
  train_flagfile: str
  gen_data_flagfile: str
  train_args: Tuple[str, ...]
  gen_data_args: Tuple[str, ...]
  img_height: int
  img_width: int
  seq_length: int
  train_steps: Optional[int]


def read_recipe(train_flagfile: str = CPU_TRAIN_FLAGFILE,
                gen_data_flagfile: str = CPU_GEN_DATA_FLAGFILE) -> Recipe:
  """Reads the indoor recipe's flagfiles (nothing of them is copied into this code).

  Raises:
    ExperimentError: unreadable flagfile, or the halves disagree on the image size or snippet
      length, or a size is missing or not an integer.
  """
  train_all = read_flagfile(train_flagfile)
  gen_all = read_flagfile(gen_data_flagfile)
  sizes = {}
  for name in SHARED_RECIPE_FLAGS:
    a, b = flag_value(train_all, name), flag_value(gen_all, name)
    if a != b:
      raise ExperimentError(f'the recipe\'s halves disagree on --{name}: {a} in '
                            f'{train_flagfile}, {b} in {gen_data_flagfile}')
    if a is None or not a.isdigit():
      raise ExperimentError(f'{train_flagfile}: --{name} must be set to an integer (is {a})')
    sizes[name] = int(a)
  steps = flag_value(train_all, 'train_steps')
  return Recipe(train_flagfile, gen_data_flagfile,
                tuple(without_flags(train_all, CPU_RUN_FLAGS)),
                tuple(without_flags(gen_all, GEN_DATA_RUN_FLAGS)),
                sizes['img_height'], sizes['img_width'], sizes['seq_length'],
                int(steps) if steps and steps.isdigit() else None)


# ----------------------------------------------------------------------------------------------
# Settings.


@dataclasses.dataclass(frozen=True)
class ExperimentSettings:
  """Everything the runner needs (the script makes one from its flags).

  Attributes:
    dataset_name: gen_data --dataset_name ('tum' or 'video').
    dataset_dirs: absolute source folders (several: gen_data cuts each into snippets on its own).
    output_dir: absolute; data, runs, tables and figures go there.
    scale: 'paper' or 'cpu' (see the module docstring).
    recipe: the CPU preset's recipe (scale 'cpu' only).
    img_height, img_width, seq_length: network and gen_data size (scale 'cpu': the recipe's).
    sample_every: gen_data --sample_every (scale 'paper'; the recipe has its own).
    gen_data_passthrough: more gen_data arguments (--camera=..., --intrinsics=..., ...).
    test_splits: gen_data --test_split values, each with its own data and runs.
    seeds: train.py --seed of each repetition.
    split_seeds: {split: n}: that split runs only the first n seeds.
    tables: subset of TABLES.
    paper_flagfile, vid2depth_flagfile: scale 'paper''s flagfiles.
    train_overrides: train.py arguments after the flagfile on every run (scale 'cpu': at most
      --train_steps).
    batch_norm: export's batch-norm mode.
    elwf_filter: the '+ ELWF + median' rows' filter (kind, size).
    compare_filters: the filter comparison's filters.
    inference_batch_size: frames per inference batch.
    eval_dataset, scaling, depth_scale: evaluation settings (config.EvalConfig).
    max_test_frames: evaluate at most this many test frames (0: all).
    num_examples: rows of the example grid.
    dry_run: print the plan and stop.
  """
  dataset_name: str
  dataset_dirs: Tuple[str, ...]
  output_dir: str
  scale: str = 'paper'
  recipe: Optional[Recipe] = None
  img_height: int = 192
  img_width: int = 320
  seq_length: int = 3
  sample_every: int = 5
  gen_data_passthrough: Tuple[str, ...] = ()
  test_splits: Tuple[str, ...] = ('interleaved',)
  seeds: Tuple[int, ...] = (8964,)
  split_seeds: Tuple[Tuple[str, int], ...] = ()
  tables: Tuple[str, ...] = TABLES
  paper_flagfile: str = PAPER_FLAGFILE
  vid2depth_flagfile: str = VID2DEPTH_FLAGFILE
  train_overrides: Tuple[str, ...] = ()
  batch_norm: str = 'inference'
  elwf_filter: Tuple[str, int] = ('median', 35)
  compare_filters: Tuple[Tuple[str, int], ...] = PAPER_FILTERS
  inference_batch_size: int = 4
  eval_dataset: str = 'tum'
  scaling: str = 'median'
  depth_scale: float = 5000.0
  max_test_frames: int = 0
  num_examples: int = 4
  dry_run: bool = False

  def __post_init__(self):
    if self.scale not in SCALES:
      raise ExperimentError(f'--scale={self.scale}: choose from {", ".join(SCALES)}')
    if self.scale == 'cpu' and self.recipe is None:
      raise ExperimentError('scale cpu needs the recipe (read_recipe)')
    if not self.seeds:
      raise ExperimentError('no seeds: give at least one')
    if len(set(self.seeds)) != len(self.seeds):
      raise ExperimentError(f'seeds {",".join(map(str, self.seeds))} repeat a seed')
    for split, n in self.split_seeds:
      if split not in self.test_splits:
        raise ExperimentError(f'--split_seeds={split}:{n}: {split} is not one of the test '
                              f'splits ({",".join(self.test_splits)})')
      if not 1 <= n <= len(self.seeds):
        raise ExperimentError(f'--split_seeds={split}:{n}: the count must be 1 to '
                              f'{len(self.seeds)} (the number of seeds)')

  @property
  def dataset_dir(self) -> str:
    """gen_data's --dataset_dir: the folders, comma-separated."""
    return ','.join(self.dataset_dirs)

  @property
  def dataset_label(self) -> str:
    """The sequences' folder names, '+'-joined (for titles)."""
    return '+'.join(os.path.basename(os.path.normpath(d)) for d in self.dataset_dirs)

  def seeds_for(self, split: str) -> List[int]:
    """The seeds a split runs: all, or the first n of --split_seeds."""
    return list(self.seeds[:dict(self.split_seeds).get(split, len(self.seeds))])


def parse_split_seeds(items: Sequence[str]) -> Tuple[Tuple[str, int], ...]:
  """['block:1'] -> (('block', 1),); raises ExperimentError with the fix."""
  out = []
  for item in items:
    split, sep, count = item.strip().partition(':')
    if not sep or not count.isdigit():
      raise ExperimentError(f'--split_seeds item {item!r} is not split:count (e.g. block:1)')
    out.append((split, int(count)))
  return tuple(out)


def parse_seed_list(items: Sequence[str]) -> Tuple[int, ...]:
  """['1', '2'] -> (1, 2); raises ExperimentError on a non-integer."""
  try:
    return tuple(int(s) for s in items)
  except ValueError as e:
    raise ExperimentError(f'--seed_list={",".join(items)}: seeds are integers, e.g. '
                          '--seed_list=8964,8965,8966') from e


# ----------------------------------------------------------------------------------------------
# Training runs and methods (rows).


@dataclasses.dataclass(frozen=True)
class Run:
  """One training run (per split and seed).

  Attributes:
    key: folder name and identifier.
    label: for messages and the settings table.
    flagfile: 'paper' or 'vid2depth' (which of the paper scale's flagfiles; the CPU preset
      always takes the recipe).
    flags: train.py flags after the flagfile (or the recipe).
    seed_offset: added to the repetition's seed.
  """
  key: str
  label: str
  flagfile: str
  flags: Tuple[str, ...] = ()
  seed_offset: int = 0


RUNS = {
    'vid2depth': Run('vid2depth', 'vid2depth loss, our weights', 'paper',
                     ('--loss_mode=vid2depth',)),
    'vid2depth_flipped': Run('vid2depth_flipped', 'vid2depth loss, our weights, flipped',
                             'paper', ('--loss_mode=vid2depth', '--flip_images')),
    'ours': Run('ours', 'paper loss', 'paper', ('--loss_mode=paper',)),
    'ours_flipped': Run('ours_flipped', 'paper loss, flipped', 'paper',
                        ('--loss_mode=paper', '--flip_images')),
    'vid2depth_defaults': Run('vid2depth_defaults', 'vid2depth loss and defaults',
                              'vid2depth', ('--loss_mode=vid2depth',)),
    'ours_seed2': Run('ours_seed2', f'paper loss, seed + {CONTROL_SEED_OFFSET}', 'paper',
                      ('--loss_mode=paper',), CONTROL_SEED_OFFSET),
}


@dataclasses.dataclass(frozen=True)
class Method:
  """One row: the members' disparities averaged (ELWF when one is flipped), then filtered.

  Attributes:
    key: folder name and identifier (also the key of the paper's numbers).
    label: the row's name.
    members: Run keys.
    filter: 'none', 'median' or 'max'.
    filter_size: window side.
  """
  key: str
  label: str
  members: Tuple[str, ...]
  filter: str = 'none'
  filter_size: int = 1


BASELINE_KEY = 'constant_baseline'


def parse_filter(text: str) -> Tuple[str, int]:
  """'median:35' -> ('median', 35); raises ExperimentError with the fix."""
  kind, sep, size = text.strip().partition(':')
  if not sep or kind not in ('median', 'max') or not size.isdigit() or int(size) < 1:
    raise ExperimentError(f'filter {text!r} is not kind:size with kind median or max and a '
                          'size >= 1 (e.g. median:35)')
  return kind, int(size)


def filter_label(kind: str, size: int) -> str:
  return f'{kind} {size}'


def filter_bases(scale: str) -> Tuple[str, ...]:
  """The rows the filter comparison filters: single models (the paper's figure) at the paper
  scale, the ELWF ensembles at the CPU scale (the filter as it is used: after ELWF)."""
  return ('vid2depth', 'ours') if scale == 'paper' else ('vid2depth_elwf', 'ours_elwf')


def plan_methods(tables: Sequence[str], elwf_filter: Tuple[str, int],
                 compare_filters: Sequence[Tuple[str, int]],
                 scale: str = 'paper') -> Dict[str, List[Method]]:
  """The rows of each requested table, in the paper's order (the constant baseline is added by
  the evaluation).

  Args:
    tables: subset of TABLES.
    elwf_filter: the '+ ELWF + median' filter (kind, size).
    compare_filters: the filter comparison's filters.
    scale: 'paper' (Table 1 has the vid2depth-defaults control; the filters act on single
      models) or 'cpu' (the rows differ in the loss mode only; the filters act after ELWF).

  Returns:
    {table: [Method, ...]}, tables in TABLES order.
  """
  unknown = sorted(set(tables) - set(TABLES))
  if unknown or not tables:
    raise ExperimentError(f'--tables={",".join(tables)}: choose from {", ".join(TABLES)}')
  if scale not in SCALES:
    raise ExperimentError(f'--scale={scale}: choose from {", ".join(SCALES)}')
  kind, size = elwf_filter
  flt = filter_label(kind, size)
  names = (('vid2depth', 'vid2depth'), ('ours', 'Ours'))
  single = {name: Method(name, label, (name,)) for name, label in names}
  elwf = {name: Method(f'{name}_elwf', f'{label} + ELWF', (name, f'{name}_flipped'))
          for name, label in names}
  elwf_filtered = {name: Method(f'{name}_elwf_median', f'{label} + ELWF + {flt}',
                                (name, f'{name}_flipped'), kind, size)
                   for name, label in names}
  out = {}
  if 'table1' in tables:
    rows = [single['vid2depth'], elwf['vid2depth'], elwf_filtered['vid2depth'],
            single['ours'], elwf['ours'], elwf_filtered['ours']]
    if scale == 'paper':
      rows.append(Method('vid2depth_defaults',
                         'control: vid2depth, its own defaults (smoothness 0.05)',
                         ('vid2depth_defaults',)))
    rows.append(Method('ours_unflipped_ensemble', 'control: Ours, ensemble of 2 unflipped seeds',
                       ('ours', 'ours_seed2')))
    out['table1'] = rows
  if 'table2' in tables:
    out['table2'] = [single['vid2depth'], single['ours'], elwf_filtered['ours']]
  if 'filters' in tables:
    rows = []
    bases = {m.key: m for m in list(single.values()) + list(elwf.values())}
    for base in filter_bases(scale):
      rows.append(bases[base])
      for fk, fs in compare_filters:
        rows.append(Method(f'{base}_{fk}{fs}', f'{bases[base].label} + {filter_label(fk, fs)}',
                           bases[base].members, fk, fs))
    out['filters'] = rows
  return out


def unique_methods(methods_by_table: Mapping[str, Sequence[Method]]) -> List[Method]:
  seen: Dict[str, Method] = {}
  for methods in methods_by_table.values():
    for m in methods:
      if m.key in seen and seen[m.key] != m:
        raise ExperimentError(f'two different methods share the key {m.key!r}')
      seen.setdefault(m.key, m)
  return list(seen.values())


def runs_needed(methods: Iterable[Method]) -> List[Run]:
  keys = {k for m in methods for k in m.members}
  return [run for key, run in RUNS.items() if key in keys]


# ----------------------------------------------------------------------------------------------
# Commands.


def synthetic_intrinsics(dataset_dir: str) -> Optional[str]:
  """'fx,fy,cx,cy' from gen_data/synthetic.py's synthetic.json, or None if there is none."""
  import json  # pylint: disable=import-outside-toplevel
  path = os.path.join(dataset_dir, 'synthetic.json')
  try:
    with open(path) as f:
      k = json.load(f)['intrinsics']
  except (OSError, ValueError, KeyError):
    return None
  return f'{k[0][0]!r},{k[1][1]!r},{k[0][2]!r},{k[1][2]!r}'


def gen_data_args(settings: ExperimentSettings, split: str, data_dir: str) -> List[str]:
  """gen_data's arguments for one split (the recipe's at the CPU scale, then ours)."""
  head = [f'--dataset_name={settings.dataset_name}', f'--dataset_dir={settings.dataset_dir}',
          f'--data_dir={data_dir}']
  if settings.scale == 'cpu':
    args = head + list(settings.recipe.gen_data_args) + [f'--test_split={split}']
  else:
    args = head + [f'--img_height={settings.img_height}', f'--img_width={settings.img_width}',
                   f'--seq_length={settings.seq_length}',
                   f'--sample_every={settings.sample_every}', f'--test_split={split}']
  args += list(settings.gen_data_passthrough)
  given = {flag_name(a) for a in settings.gen_data_passthrough}
  if 'intrinsics' not in given and settings.dataset_name == 'tum' and \
      len(settings.dataset_dirs) == 1:
    intrinsics = synthetic_intrinsics(settings.dataset_dirs[0])
    if intrinsics:  # A synthetic sequence may have any size; its own file has the intrinsics.
      args.append(f'--intrinsics={intrinsics}')
  return args


def train_command(settings: ExperimentSettings, run: Run, data_dir: str, checkpoint_dir: str,
                  seed: int) -> List[str]:
  """train.py's command line for one run and seed."""
  if settings.scale == 'cpu':
    # The recipe as read, then only what makes this run this run; its --train_steps unless
    # the settings override it.
    steps = [] if any(sets_flag(a, 'train_steps') for a in settings.train_overrides) or \
        settings.recipe.train_steps is None else [f'--train_steps={settings.recipe.train_steps}']
    return ([sys.executable, TRAIN_PROGRAM] + list(settings.recipe.train_args) + list(run.flags) +
            [f'--data_dir={data_dir}', f'--checkpoint_dir={checkpoint_dir}',
             f'--seed={seed + run.seed_offset}'] + steps + list(settings.train_overrides))
  flagfile = settings.paper_flagfile if run.flagfile == 'paper' else settings.vid2depth_flagfile
  return ([sys.executable, TRAIN_PROGRAM, f'--flagfile={flagfile}'] + list(run.flags) +
          [f'--data_dir={data_dir}', f'--checkpoint_dir={checkpoint_dir}',
           f'--img_height={settings.img_height}', f'--img_width={settings.img_width}',
           f'--seq_length={settings.seq_length}', f'--seed={seed + run.seed_offset}'] +
          list(settings.train_overrides))


def data_dir_of(settings: ExperimentSettings, split: str) -> str:
  return os.path.join(settings.output_dir, 'data', split)


def run_dir_of(settings: ExperimentSettings, split: str, seed: int, run_key: str) -> str:
  return os.path.join(settings.output_dir, 'runs', split, f'seed{seed}', run_key)


def plan_lines(settings: ExperimentSettings) -> List[str]:
  """The dry run's plan: every gen_data and train.py command, then each table's rows."""
  methods_by_table = plan_methods(settings.tables, settings.elwf_filter,
                                  settings.compare_filters, settings.scale)
  runs = runs_needed(unique_methods(methods_by_table))
  lines = []
  if settings.scale == 'cpu':
    lines.append(f'  recipe: {settings.recipe.train_flagfile} + '
                 f'{settings.recipe.gen_data_flagfile} (read now; the runs replace only '
                 f'{", ".join("--" + n for n in CPU_RUN_FLAGS)})')
  for split in settings.test_splits:
    data_dir = data_dir_of(settings, split)
    lines.append('  ' + ' '.join([sys.executable, GEN_DATA_PROGRAM] +
                                 gen_data_args(settings, split, data_dir)))
    for seed in settings.seeds_for(split):
      for run in runs:
        checkpoint_dir = os.path.join(run_dir_of(settings, split, seed, run.key), 'checkpoints')
        lines.append('  ' + ' '.join(train_command(settings, run, data_dir, checkpoint_dir,
                                                   seed)))
  for table, rows in methods_by_table.items():
    lines.append(f'  {table}: ' + '; '.join(
        f'{m.label} = {"+".join(m.members)}' +
        (f' {m.filter} {m.filter_size}' if m.filter != 'none' else '') for m in rows))
  return lines
