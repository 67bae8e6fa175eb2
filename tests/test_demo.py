"""scripts/demo.sh (the README's main command): structure checks that need no training.

The demo itself runs for minutes (timed by hand, see the lead's notes); here: it parses as bash,
sets up the environment the way scripts/test.sh does before anything else, and the flagfiles it
reads its network size from give a size the depth network accepts.
"""

import re
import subprocess

from tests.conftest import REPO_ROOT
from vid2depth_indoor import config as config_lib

DEMO = REPO_ROOT / 'scripts' / 'demo.sh'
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
  assert any('under 15 minutes' in ln for ln in demo[:first])


def test_demo_flagfiles_give_a_valid_network_size():
  text = (FLAGFILES / 'synthetic_demo.flags').read_text()
  width = int(re.search(r'^--img_width=(\d+)$', text, re.M).group(1))
  height = int(re.search(r'^--img_height=(\d+)$', text, re.M).group(1))
  config_lib.check_image_size(height, width)
  flipped = (FLAGFILES / 'synthetic_demo_flipped.flags').read_text()
  assert '--flagfile=synthetic_demo.flags' in flipped and '--flip_images' in flipped
