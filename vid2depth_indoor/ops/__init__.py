"""The project's native TensorFlow ops (built by setup.py against the installed TensorFlow).

`icp` is vid2depth's ICP op (our own kernel, no PCL); `filters` holds the exact median filter.
Importing this package loads nothing; `vid2depth_indoor.ops.icp` and the filters load their
libraries on first use and raise `OpLibraryError` with the fix when they cannot.
"""

from vid2depth_indoor.ops._loader import OpLibraryError, load_op_library

__all__ = ['OpLibraryError', 'load_op_library']
