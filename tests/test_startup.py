"""startup.import_tensorflow: TensorFlow and Keras load without scipy and matplotlib, which stay
importable afterwards; VID2DEPTH_GRAPH_OPTIMIZATION turns Grappler off or leaves it on."""

import os
import subprocess
import sys
import textwrap

import pytest

from tests.conftest import REPO_ROOT


def _run(code, env=None):
  proc = subprocess.run([sys.executable, '-c', textwrap.dedent(code)], capture_output=True,
                        text=True, timeout=300, cwd=REPO_ROOT, env=env)
  assert proc.returncode == 0, proc.stderr[-3000:]
  return dict(line.split('=', 1) for line in proc.stdout.splitlines() if '=' in line)


_GRAPPLER = '''
    from vid2depth_indoor import startup
    tf = startup.import_tensorflow()
    options = tf.config.optimizer.get_experimental_options()
    print('disabled=' + str(options.get('disable_meta_optimizer', False)))
'''


@pytest.mark.parametrize('value, disabled', [('off', 'True'), ('on', 'False'), ('', 'False'),
                                             (None, 'False')])
def test_graph_optimization_env_turns_grappler_off_only_when_asked(value, disabled):
  from vid2depth_indoor import startup  # pylint: disable=import-outside-toplevel
  env = {k: v for k, v in os.environ.items() if k != startup.GRAPH_OPTIMIZATION_ENV}
  if value is not None:
    env[startup.GRAPH_OPTIMIZATION_ENV] = value
  assert _run(_GRAPPLER, env) == {'disabled': disabled}


def test_graph_optimization_env_rejects_other_values_in_one_line():
  from vid2depth_indoor import startup  # pylint: disable=import-outside-toplevel

  class NoTf:  # Never reached: the value is checked first.
    config = None

  message = (r"^error: VID2DEPTH_GRAPH_OPTIMIZATION='fast': expected on or off "
             r'\(off: no graph optimisation, for short runs\)$')
  with pytest.raises(SystemExit, match=message):
    startup.configure_graph_optimization(NoTf, {startup.GRAPH_OPTIMIZATION_ENV: 'fast'})
  assert startup.configure_graph_optimization(
      NoTf, {startup.GRAPH_OPTIMIZATION_ENV: ' ON '}) == 'on'


def test_tensorflow_loads_without_scipy_and_matplotlib_which_import_afterwards():
  pytest.importorskip('scipy')
  pytest.importorskip('matplotlib')
  out = _run('''
      import sys
      from vid2depth_indoor import startup
      tf = startup.import_tensorflow()
      print('loaded=' + ','.join(n for n in ('scipy', 'matplotlib', 'keras') if n in sys.modules))
      print('finders=' + str(sum(type(f).__name__ == '_Hide' for f in sys.meta_path)))
      print('tf=' + str(float(tf.reduce_sum(tf.ones([2, 3])))))
      import scipy.ndimage, scipy.signal
      print('scipy=' + str(scipy.ndimage.uniform_filter([0.0, 3.0, 0.0], 3, mode='constant')[1]))
      from matplotlib.figure import Figure
      figure = Figure(figsize=(1, 1), dpi=10)
      figure.add_subplot().plot([0, 1])
      import io; buffer = io.BytesIO(); figure.savefig(buffer, format='png')
      print('png=' + str(buffer.getvalue()[:4] == b'\\x89PNG'))
      print('again=' + str(startup.import_tensorflow() is tf))
  ''')
  assert out == {'loaded': 'keras', 'finders': '0', 'tf': '6.0', 'scipy': '1.0', 'png': 'True',
                 'again': 'True'}


def test_packages_imported_before_stay_whole():
  pytest.importorskip('scipy')
  out = _run('''
      import sys
      import scipy
      from vid2depth_indoor import startup
      startup.import_tensorflow()
      # scipy was there first: Keras saw it (its audio utilities imported scipy.signal).
      print('signal=' + str('scipy.signal' in sys.modules))
      print('matplotlib=' + str('matplotlib' in sys.modules))
  ''')
  assert out == {'signal': 'True', 'matplotlib': 'False'}


def test_a_hidden_package_raises_module_not_found_only_while_hidden():
  from vid2depth_indoor import startup  # pylint: disable=import-outside-toplevel
  finder = startup._Hide(['nosuchpackage_xyz'])  # pylint: disable=protected-access
  with pytest.raises(ModuleNotFoundError, match='hidden while TensorFlow loads'):
    finder.find_spec('nosuchpackage_xyz.sub')
  assert finder.find_spec('numpy') is None
