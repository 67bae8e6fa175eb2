"""vid2depth_indoor: unsupervised monocular depth for indoor video (TF2/Keras port of vid2depth).

Install with `pip install --no-build-isolation -e .` (the README's commands do this in `.venv/`):
without build isolation the native ops in vid2depth_indoor/ops/ are compiled against the very
TensorFlow that will load them. A failed op build does not fail the install; it is recorded in
vid2depth_indoor/ops/_build_status.json and importing the op then raises an error saying why.
"""

import glob
import json
import os
import shlex
import sys

import setuptools
from setuptools.command.build_ext import build_ext

HERE = os.path.dirname(os.path.abspath(__file__))
OPS_DIR = os.path.join('vid2depth_indoor', 'ops')
# One shared library per op family: every vid2depth_indoor/ops/<family>_*.cc goes into it.
OP_FAMILIES = ('icp', 'filters')
BUILD_STATUS = os.path.join(HERE, OPS_DIR, '_build_status.json')


def _op_extensions():
  extensions = []
  for family in OP_FAMILIES:
    sources = sorted(glob.glob(os.path.join(OPS_DIR, f'{family}_*.cc')))
    if sources:
      # Headers as dependencies, so that editing one rebuilds the library.
      headers = sorted(glob.glob(os.path.join(OPS_DIR, f'{family}_*.h')) +
                       [os.path.join(OPS_DIR, 'version_stamp.h')])
      extensions.append(setuptools.Extension(f'vid2depth_indoor.ops._{family}_ops', sources,
                                             depends=headers, language='c++'))
  return extensions


class BuildTensorFlowOps(build_ext):
  """Compiles the op libraries with tf.sysconfig's flags; records failures instead of aborting."""

  def finalize_options(self):
    super().finalize_options()
    # The libraries compile side by side (one thread per family, capped by the cores) unless
    # -j/--parallel says otherwise.
    if self.parallel is None:
      self.parallel = max(1, min(len(OP_FAMILIES), os.cpu_count() or 1))
    self._status = {}

  def get_ext_filename(self, fullname):
    # A TF op library, not a Python extension module: a plain `_<family>_ops.so` name.
    return os.path.join(*fullname.split('.')) + '.so'

  def run(self):
    super().run()
    os.makedirs(os.path.dirname(BUILD_STATUS), exist_ok=True)
    with open(BUILD_STATUS, 'w') as f:
      json.dump(self._status, f, indent=2, sort_keys=True)

  def build_extension(self, ext):
    family = self._family(ext)
    try:
      import tensorflow as tf  # pylint: disable=import-outside-toplevel
    except ImportError as e:
      self._fail(family, f'TensorFlow is not importable at build time ({e}); install it first '
                 'and build without isolation (pip install --no-build-isolation -e .)')
      return
    ext.include_dirs = [HERE] + list(ext.include_dirs)
    march = os.environ.get('VID2DEPTH_OPS_MARCH', 'native')
    ext.extra_compile_args = (list(tf.sysconfig.get_compile_flags()) +
                              [f'-DVID2DEPTH_TF_VERSION={tf.__version__}', '-O3', '-fPIC', '-fvisibility=hidden', '-Wno-sign-compare',
                               '-Wno-unused-function', '-Wno-deprecated-declarations', '-g0'] +
                              ([f'-march={march}'] if march else []) +
                              shlex.split(os.environ.get('VID2DEPTH_OPS_CXXFLAGS', '')))
    ext.extra_link_args = list(tf.sysconfig.get_link_flags()) + ['-pthread']
    try:
      super().build_extension(ext)
    except Exception as e:  # pylint: disable=broad-except
      text = str(e)
      if 'No such file or directory' in text or 'not found' in text:
        message = f'no C++ compiler found ({self.compiler.compiler_cxx[0]!r}: {text.strip()})'
      else:
        message = (f'compiling {", ".join(ext.sources)} failed ({type(e).__name__}); run '
                   '`.venv/bin/python setup.py build_ext --inplace` to see the compiler output')
      self._fail(family, message)
      return
    self._status[family] = {'ok': True, 'tensorflow': tf.__version__}

  # A failed library has no output to copy; leave it out of what setuptools copies or installs.
  def _built(self):
    return [e for e in self.extensions if self._status.get(self._family(e), {}).get('ok')]

  def get_outputs(self):
    return [self.get_ext_fullpath(e.name) for e in self._built()]

  def get_output_mapping(self):
    mapping = super().get_output_mapping()
    failed = {self.get_ext_fullpath(e.name) for e in self.extensions} - set(self.get_outputs())
    return {k: v for k, v in mapping.items() if v not in failed}

  def copy_extensions_to_source(self):
    all_extensions, self.extensions = self.extensions, self._built()
    try:
      super().copy_extensions_to_source()
    finally:
      self.extensions = all_extensions

  @staticmethod
  def _family(ext):
    return ext.name.rsplit('._', 1)[-1][:-len('_ops')]

  def _fail(self, family, message):
    self._status[family] = {'ok': False, 'error': message}
    sys.stderr.write(f'\nWARNING: vid2depth_indoor op library "{family}" not built: {message}\n'
                     '  Importing it will raise OpLibraryError with this reason.\n\n')


def _tensorflow_requirement():
  """tensorflow-cpu by default; keeps whichever TensorFlow build is already installed.

  The native ops are compiled against the installed TensorFlow, so a GPU user installs
  `tensorflow[and-cuda]` first (scripts/test.sh does with VID2DEPTH_GPU=1) and this setup keeps it
  instead of pulling tensorflow-cpu in beside it (both would write the same `tensorflow/` folder).
  """
  from importlib import metadata  # pylint: disable=import-outside-toplevel
  for dist in ('tensorflow-cpu', 'tensorflow', 'tf-nightly', 'tf-nightly-cpu'):
    try:
      metadata.version(dist)
      return f'{dist}>=2.16'
    except metadata.PackageNotFoundError:
      continue
  return 'tensorflow-cpu>=2.16'


PROGRAMS = {
    'vid2depth-train': 'vid2depth_indoor.train:run',
    'vid2depth-export': 'vid2depth_indoor.export:run',
    'vid2depth-elwf': 'vid2depth_indoor.elwf_inference:run',
    'vid2depth-stream': 'vid2depth_indoor.stream:run',
    'vid2depth-evaluate': 'vid2depth_indoor.evaluate:run',
    'vid2depth-predict-egomotion': 'vid2depth_indoor.predict_egomotion:run',
    'vid2depth-import': 'vid2depth_indoor.import_vid2depth:run',
    'vid2depth-gen-data': 'gen_data.gen_data:run',
    'vid2depth-synthetic': 'gen_data.synthetic:run',
}

setuptools.setup(
    name='vid2depth_indoor',
    version='0.1.0',
    description='Unsupervised monocular depth for indoor video: a TF2/Keras port of vid2depth '
                'with the upsampled-disparity loss, ELWF and median filtering.',
    long_description=open(os.path.join(HERE, 'README.md')).read()
    if os.path.exists(os.path.join(HERE, 'README.md')) else '',
    long_description_content_type='text/markdown',
    license='Apache-2.0',
    python_requires='>=3.10',
    packages=setuptools.find_packages(include=['vid2depth_indoor', 'vid2depth_indoor.*',
                                               'gen_data', 'gen_data.*']),
    package_data={'vid2depth_indoor': ['flagfiles/*.flags', 'ops/*.so', 'ops/*.h',
                                       'ops/_build_status.json']},
    install_requires=[
        _tensorflow_requirement(),
        'numpy>=1.24',
        'opencv-python-headless>=4.8',
        'absl-py>=1.4',
        'pillow>=10.0',
        'pytest>=7.4',
        # tf.summary's writers live in the tensorboard package, which TensorFlow >= 2.20 no longer
        # pulls in; training writes TensorBoard scalars, images and histograms.
        'tensorboard>=2.16',
    ],
    extras_require={
        # TensorFlow comes as tensorflow-cpu by default; `.[gpu]` on a machine whose TensorFlow is
        # the CUDA build keeps it (see _tensorflow_requirement).
        'gpu': ['tensorflow[and-cuda]>=2.16'],
        'test': ['scipy>=1.10'],
        'charts': ['matplotlib>=3.7'],
    },
    ext_modules=_op_extensions(),
    cmdclass={'build_ext': BuildTensorFlowOps},
    entry_points={'console_scripts': [f'{name}={target}' for name, target in PROGRAMS.items()]},
    zip_safe=False,
)
