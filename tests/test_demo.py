"""scripts/demo.sh (the README's main command) and its picture script, scripts/example_grid.py.

The demo itself runs for minutes (timed by hand, see the lead's notes); here: it parses as bash,
sets up the environment the way scripts/test.sh does before anything else, and the flagfiles it
reads its network size from give a size the depth network accepts; the example grid script on
a tiny fake prediction set. A whole tiny demo run (VID2DEPTH_DEMO_FLAGS_DIR,
VID2DEPTH_DEMO_FRAMES) took about 3 minutes here, too much for the suite; the chain it runs is
covered by the programs' own tests and tests/test_paper_experiments.py.
"""

import importlib.util
import re
import subprocess
import sys

import numpy as np
import pytest
from PIL import Image

from tests.conftest import REPO_ROOT
from vid2depth_indoor import config as config_lib
from vid2depth_indoor.evaluation import figures

DEMO = REPO_ROOT / 'scripts' / 'demo.sh'
EXAMPLE_GRID = REPO_ROOT / 'scripts' / 'example_grid.py'
FLAGFILES = REPO_ROOT / 'vid2depth_indoor' / 'flagfiles'


def code_lines(path):
  return [ln.strip() for ln in path.read_text().splitlines()
          if ln.strip() and not ln.strip().startswith('#')]


def test_demo_is_valid_bash():
  result = subprocess.run(['bash', '-n', str(DEMO)], capture_output=True, text=True)
  assert result.returncode == 0, result.stderr


def test_demo_sources_setup_env_like_test_sh():
  setup = 'source "$ROOT/scripts/setup_env.sh"'
  test_sh = code_lines(REPO_ROOT / 'scripts' / 'test.sh')
  demo = code_lines(DEMO)
  assert any(ln.startswith(setup) for ln in test_sh)
  # Before any program runs: only variable set-up and messages come first.
  first = next(i for i, ln in enumerate(demo) if ln.startswith(setup))
  assert all(re.match(r'^(set |ROOT=|START=|echo )', ln) for ln in demo[:first]), demo[:first]
  assert 'ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"' in demo[:first]
  assert any('minutes on a 2-core CPU' in ln for ln in demo[:first])


def test_demo_rejects_a_training_seed_that_is_not_an_integer(tmp_path):
  work = tmp_path / 'demo'
  result = subprocess.run(['bash', str(DEMO), str(work), '1.5'], capture_output=True, text=True,
                          timeout=300)
  assert result.returncode == 2, result.stderr
  errors = [ln for ln in result.stderr.splitlines() if ln.strip()]
  assert errors[-1] == ("[demo] training seed '1.5' is not a non-negative integer (usage: "
                        "scripts/demo.sh [work folder] [training seed])"), result.stderr
  assert 'Traceback' not in result.stderr
  assert not work.exists()  # Nothing was started.


def test_demo_flagfiles_give_a_valid_network_size():
  from vid2depth_indoor import app_flags  # pylint: disable=import-outside-toplevel
  # As demo.sh reads it: nested flagfiles expanded, the last value wins.
  text = '\n'.join(reversed(app_flags.expand_flagfiles(
      ['x', f'--flagfile={FLAGFILES / "synthetic_demo.flags"}'])[1:]))
  width = int(re.search(r'^--img_width=(\d+)$', text, re.M).group(1))
  height = int(re.search(r'^--img_height=(\d+)$', text, re.M).group(1))
  config_lib.check_image_size(height, width)
  flipped = (FLAGFILES / 'synthetic_demo_flipped.flags').read_text()
  assert '--flagfile=synthetic_demo.flags' in flipped and '--flip_images' in flipped


def check_png(path, size=None):
  """A PNG that decodes in full (and has `size`, when given)."""
  assert path.is_file(), f'{path} was not written'
  with Image.open(path) as image:
    assert image.format == 'PNG'
    image.load()
    if size is not None:
      assert image.size == tuple(size)


def _fake_test_set(root, count, height=16, width=32):
  """A sequence folder with `count` frames (the third without depth), its test.txt and two
  prediction folders of float32 depth at height x width."""
  seq = root / 'sequence'
  (seq / 'rgb').mkdir(parents=True)
  (seq / 'depth').mkdir()
  rng = np.random.default_rng(0)
  lines = [f'# dataset_dir={seq}']
  stamps = [f'{1500000000 + i / 30:.6f}' for i in range(count)]
  for i, stamp in enumerate(stamps):
    Image.fromarray(rng.integers(0, 255, (48, 64, 3), dtype=np.uint8)).save(
        seq / 'rgb' / f'{stamp}.png')
    depth = np.tile(np.linspace(1.0, 4.0, 64, dtype=np.float32), (48, 1))
    depth[:4] = 0.0  # a hole
    Image.fromarray((depth * 5000).astype(np.uint16)).save(seq / 'depth' / f'{stamp}.png')
    depth_path = '-' if i == 2 else f'depth/{stamp}.png'
    lines.append(f'{stamp} rgb/{stamp}.png {depth_path} -')
  test_list = root / 'test.txt'
  test_list.write_text('\n'.join(lines) + '\n')
  folders = []
  for name, value in (('ours', 2.0), ('ours_elwf_median', 3.0)):
    folder = root / name
    folder.mkdir()
    for stamp in stamps:
      np.save(folder / f'{stamp}.npy', np.full((height, width), value, np.float32))
    folders.append(folder)
  return test_list, folders


def test_example_grid_script_draws_the_grid(tmp_path):
  pytest.importorskip('matplotlib')
  test_list, (ours, median) = _fake_test_set(tmp_path, 7)
  out = tmp_path / 'examples.png'
  result = subprocess.run(
      [sys.executable, str(EXAMPLE_GRID), f'--test_list={test_list}', f'--output={out}',
       '--num_examples=4', '--dataset=synthetic',
       f'--predictions=Ours={ours},Ours + ELWF + median 17={median}'],
      capture_output=True, text=True, timeout=120)
  assert result.returncode == 0, result.stderr
  # 4 rows (of the 6 frames with depth) x input | ground truth | the two sets, at 32x16.
  check_png(out, figures.grid_layout(4, 4, 16, 32)[2:])
  assert '4 test frames' in result.stdout and '2 prediction sets' in result.stdout


def test_example_grid_script_without_matplotlib_draws_nothing(tmp_path, monkeypatch, capsys):
  monkeypatch.setattr(sys, 'path', list(sys.path))  # The script puts the repository first.
  spec = importlib.util.spec_from_file_location('example_grid_under_test', EXAMPLE_GRID)
  example_grid = importlib.util.module_from_spec(spec)
  spec.loader.exec_module(example_grid)
  monkeypatch.setattr(figures, 'have_matplotlib', lambda: False)
  out = tmp_path / 'examples.png'
  status = example_grid.main([f'--test_list={tmp_path}/test.txt', f'--output={out}',
                              f'--predictions=Ours={tmp_path}'])
  assert status == example_grid.NO_MATPLOTLIB_STATUS and not out.exists()
  assert 'not drawn' in capsys.readouterr().err


def test_demo_uses_the_recipes_levers():
  """The demo's members train with the indoor recipe's flags, changed only where README's demo
  section says (step count and its checkpoint cadence, smoothness weight, learning rate);
  gen_data gets the recipe's gen_data half."""
  from vid2depth_indoor import app_flags  # pylint: disable=import-outside-toplevel

  def last_values(flags):
    values = {}
    for flag in flags:
      name, _, value = flag.lstrip('-').partition('=')
      values[name] = value
    return values

  recipe = last_values(app_flags.expand_flagfiles(
      ['x', f'--flagfile={FLAGFILES / "indoor_cpu.flags"}'])[1:])
  demo = last_values(app_flags.expand_flagfiles(
      ['x', f'--flagfile={FLAGFILES / "synthetic_demo_flipped.flags"}'])[1:])
  changed = {k for k in set(recipe) | set(demo) if recipe.get(k) != demo.get(k)}
  assert changed == {'train_steps', 'summary_freq', 'save_freq', 'smooth_weight',
                     'learning_rate', 'flip_images'}, changed
  for lever in ('min_reprojection', 'noautomask'):
    assert lever in demo
  assert demo['disp_activation'] == 'centered_sigmoid' and demo['learning_rate_decay'] == 'cosine'
  demo_sh = DEMO.read_text()
  assert 'GEN_FLAGFILE="$ROOT/gen_data/flagfiles/indoor_cpu.flags"' in demo_sh
  assert '--flagfile="$GEN_FLAGFILE"' in demo_sh
