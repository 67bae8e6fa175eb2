"""startup.import_tensorflow: TensorFlow and Keras load without scipy and matplotlib, which stay
importable afterwards, and without TensorFlow's load-time notices on stderr (every other line
passed on); VID2DEPTH_GRAPH_OPTIMIZATION turns Grappler off or leaves it on."""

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


# Lines as TensorFlow 2.22 printed them on the AVX-512 BF16 EPYC (2026-12-21).
_NOTICES = [
    'WARNING: All log messages before absl::InitializeLog() is called are written to STDERR',
    'I0000 00:00:1797859508.995850    7497 port.cc:153] oneDNN custom operations are on. You may '
    'see slightly different numerical results due to floating-point round-off errors from '
    'different computation orders. To turn them off, set the environment variable '
    '`TF_ENABLE_ONEDNN_OPTS=0`.',
    'I0000 00:00:1797859509.334549    7497 cpu_feature_guard.cc:227] This TensorFlow binary is '
    'optimized to use available CPU instructions in performance-critical operations.',
    'To enable the following instructions: AVX2 AVX512F AVX512_VNNI AVX512_BF16 AVX_VNNI FMA, in '
    'other operations, rebuild TensorFlow with the appropriate compiler flags.',
]


def test_only_tensorflows_load_notices_are_recognised():
  from vid2depth_indoor import startup  # pylint: disable=import-outside-toplevel
  assert all(startup.tensorflow_notice(line) for line in _NOTICES)
  for kept in ['W0000 00:00:1797859508.995850    7497 port.cc:153] oneDNN custom operations are '
               'on', 'E0000 00:00:17.1 12 cpu_feature_guard.cc:227] This TensorFlow binary is '
               'optimized', 'I0000 00:00:17.1 12 cuda_dnn.cc:8] Loaded cuDNN version 9',
               'error: --data_dir=/x: not a folder',
               'WARNING: All log messages before absl::InitializeLog() is called are written',
               '  I0000 00:00:17.1 12 port.cc:153] oneDNN custom operations are on', '']:
    assert not startup.tensorflow_notice(kept), kept


def test_import_drops_the_notices_and_passes_every_other_stderr_line_on():
  # oneDNN forced on prints its notice on every x86 CPU; a module imported with TensorFlow
  # writes to stderr through Python and through the file descriptor, before and after.
  code = textwrap.dedent('''
      import os, sys
      print('before', file=sys.stderr, flush=True)
      sys.path.insert(0, sys.argv[1])
      from vid2depth_indoor import startup
      class Noisy:
        said = False
        def find_spec(self, name, path=None, target=None):
          if name == 'keras' and not self.said:
            self.said = True
            print('python line during the import', file=sys.stderr, flush=True)
            os.write(2, b'fd line during the import\\n')
          return None
      sys.meta_path.insert(0, Noisy())
      tf = startup.import_tensorflow()
      print('after', file=sys.stderr, flush=True)
      print('ok=' + tf.__version__)
  ''')
  env = {k: v for k, v in os.environ.items() if k != 'TF_CPP_MIN_LOG_LEVEL'}
  env['TF_ENABLE_ONEDNN_OPTS'] = '1'
  proc = subprocess.run([sys.executable, '-c', code, REPO_ROOT], capture_output=True, text=True,
                        timeout=300, cwd=REPO_ROOT, env=env)
  assert proc.returncode == 0, proc.stderr[-3000:]
  assert proc.stdout.startswith('ok=')
  assert proc.stderr.splitlines() == ['before', 'python line during the import',
                                      'fd line during the import', 'after'], proc.stderr
  # Without the filter the same process prints the notices (so the test above can fail).
  raw = subprocess.run([sys.executable, '-c', 'import tensorflow'], capture_output=True,
                       text=True, timeout=300, cwd=REPO_ROOT, env=env)
  assert any('oneDNN custom operations are on' in line for line in raw.stderr.splitlines())
