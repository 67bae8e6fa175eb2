"""Output paths and folders: one-line errors for impossible paths; folders record their settings.

No TensorFlow here (gen_data imports it and forks workers).

Paths. `make_dir` and `check_output_file` turn a path that cannot be written (under an existing
file, no permission, a full disk) into an OutputDirError whose one-line message names the flag,
the path and the reason, instead of a FileExistsError / NotADirectoryError traceback.

Settings records. A program that writes a folder of outputs (gen_data's --data_dir,
elwf_inference's --output_dir, stream's --arrays_dir) calls `prepare_output_dir`, which keeps a
small JSON record in the folder: the program and the settings that change its outputs.
  - None of the program's files there: a new folder (other files are left alone; a record
    without outputs, from a run that failed early, is replaced).
  - A record with the same settings: the program writes into it again, resuming or redoing what
    is there, as before.
  - A record with other settings, or the program's files with no record: refused with one line
    naming the folder, the differing settings and the fix, unless overwrite, which first deletes
    the program's own files (the record and what `owned_files` lists; never other files).
Settings a record does not name are not compared (a record from an older version stays usable).
"""

from __future__ import annotations

import errno
import json
import os
from typing import Any, Callable, Dict, List, Optional

OwnedFn = Callable[[str, Optional[Dict[str, Any]]], List[str]]


class OutputDirError(ValueError):
  """An output path that cannot be used (one line: the flag, the path, the reason, the fix)."""


def describe_os_error(e: OSError) -> str:
  """A short reason for an OSError ('the disk is full' for ENOSPC)."""
  if getattr(e, 'errno', None) in (errno.ENOSPC, errno.EDQUOT):
    return 'the disk is full'
  return e.strerror or str(e) or type(e).__name__


def path_problem(path: str) -> Optional[str]:
  """Why `path` (absent) cannot be created: an ancestor is a file, or is not writable; else None.

  An existing `path` returns None: the caller checks its type.
  """
  path = os.path.abspath(path)
  if os.path.exists(path):
    return None
  parent = path
  while True:
    up = os.path.dirname(parent)
    if up == parent:
      return None
    parent = up
    if os.path.lexists(parent):
      break
  if not os.path.isdir(parent):
    return f'{parent} is a file, not a folder'
  if not os.access(parent, os.W_OK | os.X_OK):
    return f'no permission to write in {parent}'
  return None


def make_dir(path: str, what: str) -> str:
  """Creates folder `path` (and its parents) or raises OutputDirError naming `what` (a flag).

  Returns:
    path.
  """
  if os.path.exists(path) and not os.path.isdir(path):
    raise OutputDirError(f'{what}={path} is a file, not a folder; choose another {what}')
  problem = path_problem(path)
  if problem:
    raise OutputDirError(f'{what}={path}: cannot create this folder: {problem}; choose another '
                         f'{what}')
  try:
    os.makedirs(path, exist_ok=True)
  except OSError as e:
    raise OutputDirError(f'{what}={path}: cannot create this folder '
                         f'({describe_os_error(e)}); choose another {what}') from None
  if not os.access(path, os.W_OK | os.X_OK):
    raise OutputDirError(f'{what}={path}: no permission to write in this folder; choose another '
                         f'{what}')
  return path


def check_output_file(path: str, what: str) -> None:
  """Raises OutputDirError unless the file `path` can be created (or replaced) where it is."""
  if os.path.isdir(path):
    raise OutputDirError(f'{what}={path} is a folder; give a file name')
  parent = os.path.dirname(os.path.abspath(path))
  if os.path.exists(parent) and not os.path.isdir(parent):
    raise OutputDirError(f'{what}={path}: {parent} is a file, not a folder; choose another '
                         f'{what}')
  problem = path_problem(parent)
  if problem:
    raise OutputDirError(f'{what}={path}: cannot write here: {problem}; choose another {what}')
  if os.path.isdir(parent) and not os.access(parent, os.W_OK | os.X_OK):
    raise OutputDirError(f'{what}={path}: no permission to write in {parent}; choose another '
                         f'{what}')


def check_saved_model_dir(export_dir: str, overwrite: bool, what: str = '--export_dir') -> None:
  """Raises OutputDirError unless export_dir is absent, empty, or (with overwrite) a SavedModel.

  A SavedModel folder is replaced whole (export_lib.save_module), so anything else in a
  non-empty folder is refused rather than deleted.
  """
  if not export_dir:
    raise OutputDirError(f'no export directory given ({what})')
  problem = path_problem(export_dir)  # e.g. under a file: one line, no traceback
  if problem:
    raise OutputDirError(f'{what}={export_dir}: cannot create this folder: {problem}; '
                         f'choose another {what}')
  if os.path.exists(export_dir):
    if not os.path.isdir(export_dir):
      raise OutputDirError(f'{export_dir} exists and is not a directory; choose another {what}')
    if os.listdir(export_dir):
      if not overwrite:
        raise OutputDirError(f'{export_dir} is not empty; remove it or pass --overwrite')
      if not os.path.exists(os.path.join(export_dir, 'saved_model.pb')):
        raise OutputDirError(f'{export_dir} is not empty and is not a SavedModel; refusing to '
                             f'overwrite it: choose another {what}')


def _jsonable(settings: Dict[str, Any]) -> Dict[str, Any]:
  """The settings as they read back from JSON (tuples become lists), for comparison."""
  return json.loads(json.dumps(settings, sort_keys=True))


def read_record(directory: str, record_name: str) -> Optional[Dict[str, Any]]:
  """The folder's record, {} if unreadable (settings unknown), None if there is none."""
  path = os.path.join(directory, record_name)
  if not os.path.exists(path):
    return None
  try:
    with open(path) as f:
      record = json.load(f)
  except (OSError, ValueError):
    return {}
  return record if isinstance(record, dict) else {}


def write_record(directory: str, record_name: str, program: str, settings: Dict[str, Any],
                 **extra: Any) -> str:
  """Writes {program, settings, **extra} as the folder's record, atomically; returns its path.

  Raises:
    OutputDirError: it cannot be written (e.g. the disk is full).
  """
  path = os.path.join(directory, record_name)
  record = dict(extra, program=program, settings=_jsonable(settings))
  try:
    with open(path + '.tmp', 'w') as f:
      json.dump(record, f, indent=2, sort_keys=True)
      f.write('\n')
    os.replace(path + '.tmp', path)
  except OSError as e:
    raise OutputDirError(f'{path}: cannot write it ({describe_os_error(e)})') from None
  return path


def differences(recorded: Dict[str, Any], settings: Dict[str, Any]) -> List[str]:
  """'name: <recorded> there, <new> now' per setting the record names with another value."""
  new = _jsonable(settings)
  return [f'{k}: {recorded[k]!r} there, {new[k]!r} now' for k in sorted(new)
          if k in recorded and recorded[k] != new[k]]


def clear_owned(directory: str, files: List[str]) -> int:
  """Deletes `files` (paths inside directory), then the folders they leave empty; returns count."""
  directory = os.path.abspath(directory)
  parents = set()
  for path in files:
    try:
      os.remove(path)
    except FileNotFoundError:
      continue
    parents.add(os.path.dirname(os.path.abspath(path)))
  for parent in sorted(parents, key=len, reverse=True):
    while parent.startswith(directory + os.sep):
      try:
        os.rmdir(parent)  # Only when empty: other files there stay.
      except OSError:
        break
      parent = os.path.dirname(parent)
  return len(files)


def prepare_output_dir(directory: str, what: str, program: str, record_name: str,
                       settings: Dict[str, Any], owned_files: OwnedFn,
                       overwrite: bool) -> str:
  """Checks an output folder against its record; clears it (overwrite); records the settings.

  Args:
    directory: the output folder.
    what: the flag that names it ('--data_dir'), for messages.
    program: the program's name, for messages and the record.
    record_name: the record's file name in the folder (e.g. 'gen_data.json').
    settings: JSON-able {name: value} of everything that changes the outputs.
    owned_files: (directory, record or None) -> existing paths of the program's own outputs
      there (the record itself excluded): what overwrite deletes.
    overwrite: delete the program's own outputs there first (whatever settings made them).

  Returns:
    'new' (nothing of the program's there), 'same' (made with these settings) or 'cleared'.

  Raises:
    OutputDirError: an impossible path, or output made with other (or unrecorded) settings
      and not overwrite.
  """
  make_dir(directory, what)
  record = read_record(directory, record_name)
  owned = owned_files(directory, record)
  status = 'new'
  if owned:  # A record alone (a run that failed before writing anything) protects nothing.
    recorded = (record or {}).get('settings')
    if isinstance(recorded, dict):
      changed = differences(recorded, settings)
      status = 'cleared' if changed or overwrite else 'same'
      if changed and not overwrite:
        shown = '; '.join(changed[:4]) + (f'; and {len(changed) - 4} more'
                                          if len(changed) > 4 else '')
        raise OutputDirError(
            f'{what}={directory} holds {program} output made with other settings ({shown}); '
            f'pass --overwrite to delete it (only {program}\'s own files) or choose another '
            f'{what}')
    else:
      status = 'cleared'
      if not overwrite:
        raise OutputDirError(
            f'{what}={directory} holds {len(owned)} {program} output files but no readable '
            f'record of the settings that made them ({record_name}); pass --overwrite to delete '
            f'them (only {program}\'s own files) or choose another {what}')
  if status == 'cleared':
    clear_owned(directory, owned + [os.path.join(directory, record_name)])
  write_record(directory, record_name, program, settings, complete=False)
  return status


def files_matching(directory: str, sub: str = '',
                   suffixes: tuple = ('.npy',)) -> List[str]:
  """Existing files directly in directory/sub whose names end with one of `suffixes`."""
  folder = os.path.join(directory, sub) if sub else directory
  if not os.path.isdir(folder):
    return []
  return sorted(os.path.join(folder, n) for n in os.listdir(folder)
                if n.endswith(suffixes) and os.path.isfile(os.path.join(folder, n)))
