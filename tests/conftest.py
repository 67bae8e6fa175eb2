"""Shared test fixtures and the rules of INTERFACES.md for optional resources.

Under CI=true a test that needs ../shared/data or a compiled op library FAILS when it is missing
(CI must never pass by skipping); elsewhere it skips with the reason. The shared data's location
comes from VID2DEPTH_SHARED_DATA (default: ../shared/data beside the repository).
"""

import os
import pathlib

import pytest

REPO_ROOT = pathlib.Path(__file__).resolve().parents[1]
SHARED_DATA = pathlib.Path(
    os.environ.get('VID2DEPTH_SHARED_DATA', REPO_ROOT.parent / 'shared' / 'data')).resolve()
FR3_NAME = 'tum_fr3_long_office_household_first16'
SEVEN_SCENES_NAME = '7scenes_redkitchen_frames000-199'
SEVEN_SCENES_INTRINSICS = '585,585,320,240'

# Keep TensorFlow quiet and single-process-friendly in tests.
os.environ.setdefault('TF_CPP_MIN_LOG_LEVEL', '2')


def in_ci() -> bool:
  return os.environ.get('CI', '').lower() in ('1', 'true', 'yes')


def missing_resource(reason: str):
  """Fails under CI, skips elsewhere (INTERFACES.md, Tests)."""
  if in_ci():
    pytest.fail(f'CI=true and a required resource is missing: {reason}', pytrace=False)
  pytest.skip(reason)


def shared_sequence(name: str) -> pathlib.Path:
  path = SHARED_DATA / name
  if not (path / 'rgb.txt').exists():
    missing_resource(f'shared data {path} not found (set VID2DEPTH_SHARED_DATA)')
  return path


@pytest.fixture(scope='session')
def fr3_dir() -> pathlib.Path:
  """The first 16 frames of TUM fr3/long_office_household (read-only)."""
  return shared_sequence(FR3_NAME)


@pytest.fixture(scope='session')
def seven_scenes_dir() -> pathlib.Path:
  """200 hand-held 7-Scenes RedKitchen frames in TUM layout (read-only)."""
  return shared_sequence(SEVEN_SCENES_NAME)


def require_op_library(family: str):
  """Loads a native op library, or fails (CI) / skips (elsewhere) with the loader's reason."""
  from vid2depth_indoor.ops import OpLibraryError, load_op_library
  try:
    return load_op_library(family)
  except OpLibraryError as e:
    missing_resource(str(e))
