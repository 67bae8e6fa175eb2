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

Files records. Beside its settings record the program keeps `<record stem>.files` (e.g.
elwf_inference.files): one JSON string a line, the folder-relative path of every file it writes
there, appended BEFORE the file is written (`record_files`), so an interrupted run's files are
listed too. A program's own files are exactly those; everything else in the folder is either
another program's (listed by that program's files record, see RECORD_NAMES) or the user's:
  - files of another program, or the user's files with the program's own naming (a `.npy` in a
    prediction folder), are refused with or without --overwrite (they would be mixed with, or
    replaced by, the outputs); the one line names a few of them and whose they are;
  - with --overwrite, the program deletes exactly its own files, and only from a folder that
    holds nothing else: any other file there is refused (named), never deleted.
Backward compatibility: a folder written before files records existed has the settings record
and no `.files`. Its files with the program's naming (`legacy_files`: what the record-keeping
version's --overwrite deleted) count as the program's own, since that record says the program
wrote there; files with that naming and NO record of the program are never its own.

Inputs and outputs. `check_distinct` refuses, before any work, an output path that is one of
the run's inputs, contains one, or is (or contains, or lies in) another output of the run:
paths compared after resolving links (and hard links by inode), one line naming both flags.
"""

from __future__ import annotations

import dataclasses
import errno
import json
import os
from typing import Any, Callable, Dict, Iterable, List, Optional, Sequence, Tuple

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


# What tf.saved_model.save (and Keras) put at the top of a SavedModel folder.
SAVED_MODEL_ENTRIES = ('saved_model.pb', 'saved_model.pbtxt', 'variables', 'assets',
                       'assets.extra', 'fingerprint.pb', 'keras_metadata.pb')


def check_saved_model_dir(export_dir: str, overwrite: bool, what: str = '--export_dir') -> None:
  """Raises OutputDirError unless export_dir is absent, empty, or (with overwrite) a SavedModel.

  A SavedModel folder is replaced whole (export_lib.save_module), so anything else in a
  non-empty folder, or beside a SavedModel's own entries, is refused rather than deleted.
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
      # The folder goes whole: anything beside the SavedModel's own entries is the user's.
      others = sorted(set(os.listdir(export_dir)) - set(SAVED_MODEL_ENTRIES))
      if others:
        raise OutputDirError(
            f'--overwrite: {what}={export_dir} holds {len(others)} files beside the SavedModel '
            f'({", ".join(others[:_SHOWN])}{" and more" if len(others) > _SHOWN else ""}), '
            f'which replacing it would delete: move them out or choose another {what}')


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


# Record names of the programs that keep a settings record in their output folder -> program.
RECORD_NAMES = {'gen_data.json': 'gen_data', 'elwf_inference.json': 'elwf_inference',
                'stream.json': 'stream', 'egomotion.json': 'predict_egomotion'}

# Each program's output naming, as (subfolder, suffixes): what a folder written before files
# records existed counts as the program's (gen_data's strips also need its record's folders),
# and which of a user's files would be mixed with the outputs. Subfolder None: any subfolder.
NAMING = {
    'elwf_inference': (('', ('.npy',)), ('preview', ('.png',)), ('depth_png', ('.png',))),
    'stream': (('', ('.npy',)),),
    'predict_egomotion': (('', ('.npy',)),),
    'gen_data': (('', ('train.txt', 'val.txt', 'test.txt')),
                 (None, ('.jpg', '_cam.txt', '_rot.txt', '_trans.txt')),
                 ('video_frames', ('.png',))),
}

_SHOWN = 3  # Files named in a refusal.


def files_record_name(record_name: str) -> str:
  """The files record beside a settings record: 'elwf_inference.json' -> 'elwf_inference.files'."""
  return os.path.splitext(record_name)[0] + '.files'


def record_files(directory: str, record_name: str, paths: Iterable[str]) -> None:
  """Appends `paths` (absolute, or relative to directory) to the folder's files record.

  Call it BEFORE writing the files: a run stopped half-way leaves its files listed.

  Raises:
    OutputDirError: the record cannot be written (e.g. the disk is full).
  """
  directory = os.path.abspath(directory)
  lines = ''.join(json.dumps(os.path.relpath(os.path.join(directory, p), directory)) + '\n'
                  for p in paths)
  path = os.path.join(directory, files_record_name(record_name))
  try:
    with open(path, 'a') as f:
      f.write(lines)
  except OSError as e:
    raise OutputDirError(f'{path}: cannot write it ({describe_os_error(e)})') from None


def recorded_files(directory: str, record_name: str) -> Optional[List[str]]:
  """Absolute paths the files record lists (existing or not; inside directory), None if none."""
  path = os.path.join(directory, files_record_name(record_name))
  if not os.path.exists(path):
    return None
  directory = os.path.abspath(directory)
  out = []
  try:
    with open(path) as f:
      for line in f:
        try:
          name = json.loads(line)
        except ValueError:
          continue  # A line cut short by a crash.
        if not isinstance(name, str):
          continue
        full = os.path.normpath(os.path.join(directory, name))
        if full.startswith(directory + os.sep):  # Never anything outside the folder.
          out.append(full)
  except OSError:
    return []
  return sorted(set(out))


def _matches(directory: str, path: str, program: str,
             record: Optional[Dict[str, Any]] = None) -> bool:
  """Whether `path` (in directory) has the naming of `program`'s outputs (NAMING)."""
  sub, name = os.path.split(os.path.relpath(path, directory))
  for folder, endings in NAMING.get(program, ()):
    # '.npy', '_cam.txt': a suffix; 'train.txt': a whole name.
    if not any(name == e or (e[0] in '._' and name.endswith(e)) for e in endings):
      continue
    if folder is None:  # gen_data's sequence folders: the record's, else any one level down.
      folders = [f for f in ((record or {}).get('folders') or []) if isinstance(f, str)]
      if sub and os.sep not in sub and (sub in folders or record is None):
        return True
    elif sub == folder:
      return True
  return False


def legacy_files(directory: str, program: str, record: Optional[Dict[str, Any]]) -> List[str]:
  """The files with `program`'s naming in directory (the record names gen_data's folders)."""
  directory = os.path.abspath(directory)
  return [p for p in all_files(directory) if _matches(directory, p, program, record or {})]


def all_files(directory: str) -> List[str]:
  """Every file (and link) under directory, absolute, sorted; links to folders not followed."""
  out = []
  for root, dirs, names in os.walk(os.path.abspath(directory)):
    out += [os.path.join(root, n) for n in names]
    out += [os.path.join(root, d) for d in dirs if os.path.islink(os.path.join(root, d))]
  return sorted(out)


@dataclasses.dataclass
class Contents:
  """Whose files a folder holds (absolute paths)."""
  own: List[str]  # The program's outputs (its files record; or legacy_files, see above).
  own_records: List[str]  # Its settings record and files record, where present.
  others: Dict[str, List[str]]  # Another program -> its files here (records included).
  unknown: List[str]  # Files no record claims: the user's.


def _claimed(directory: str, record_name: str, program: str,
             legacy: Optional[OwnedFn]) -> Optional[List[str]]:
  """The files `program` wrote in directory, or None if it keeps no record there."""
  listed = recorded_files(directory, record_name)
  if listed is not None:
    return [p for p in listed if os.path.lexists(p)]
  record = read_record(directory, record_name)
  if record is None:
    return None
  if record.get('program') not in (None, program):
    return None
  # A settings record without a files record: written before files records existed.
  if legacy is not None:
    return [os.path.abspath(p) for p in legacy(directory, record)]
  return legacy_files(directory, program, record)


def folder_contents(directory: str, program: str, record_name: str,
                    legacy: Optional[OwnedFn] = None) -> Contents:
  """Sorts the files of an existing folder by owner (see the module docstring)."""
  directory = os.path.abspath(directory)
  if not os.path.isdir(directory):
    return Contents([], [], {}, [])
  pool = set(all_files(directory))
  own_records = [p for p in (os.path.join(directory, record_name),
                             os.path.join(directory, files_record_name(record_name)),
                             os.path.join(directory, record_name + '.tmp')) if p in pool]
  pool -= set(own_records)
  own = sorted(pool & set(_claimed(directory, record_name, program, legacy) or []))
  pool -= set(own)
  others: Dict[str, List[str]] = {}
  for other_record, other in RECORD_NAMES.items():
    if other_record == record_name:
      continue
    theirs = sorted(pool & set(_claimed(directory, other_record, other, None) or []))
    if theirs:  # Its records go with them; a record alone counts as an unknown file.
      records = {os.path.join(directory, n) for n in (other_record,
                                                      files_record_name(other_record))}
      others[other] = theirs + sorted(pool & records)
      pool -= set(others[other])
  return Contents(own, own_records, others, sorted(pool))


def _few(directory: str, paths: Sequence[str]) -> str:
  names = [os.path.relpath(p, directory) for p in paths[:_SHOWN]]
  return ', '.join(names) + (f' and {len(paths) - _SHOWN} more' if len(paths) > _SHOWN else '')


def check_foreign(directory: str, what: str, program: str, contents: Contents,
                  clearing: bool) -> None:
  """Refuses a folder whose other files would be mixed with, replaced or deleted by the outputs.

  Args:
    contents: folder_contents(directory, ...).
    clearing: the program is about to delete its own files there (--overwrite).

  Raises:
    OutputDirError: one line naming a few of the files and whose they are.
  """
  directory = os.path.abspath(directory)
  for other, files in contents.others.items():
    outputs = [p for p in files if os.path.dirname(p) != directory or (
        os.path.basename(p) not in RECORD_NAMES and not p.endswith('.files'))]
    raise OutputDirError(
        f'{what}={directory} holds {len(outputs)} {other} output files '
        f'({_few(directory, outputs)}), which {program} did not write; its outputs '
        f'would be mixed with them (--overwrite deletes only {program}\'s own files): choose '
        f'another {what}')
  mixed = [p for p in contents.unknown if _matches(directory, p, program)]
  if mixed:
    raise OutputDirError(
        f'{what}={directory} holds {len(mixed)} files that {program} did not write '
        f'({_few(directory, mixed)}) with the names of its outputs; they would be mixed with '
        f'(or replaced by) them, and --overwrite deletes only files {program} recorded writing: '
        f'move them out or choose another {what}')
  if clearing and contents.unknown:
    raise OutputDirError(
        f'--overwrite: {what}={directory} holds {len(contents.unknown)} files that {program} '
        f'did not write ({_few(directory, contents.unknown)}); it deletes its own files only '
        f'from a folder that holds nothing else: move them out or choose another {what}')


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


def reset_files_record(directory: str, record_name: str, files: List[str]) -> None:
  """Replaces the folder's files record with `files` (none: a fresh record)."""
  path = os.path.join(directory, files_record_name(record_name))
  try:
    if os.path.exists(path):
      os.remove(path)
  except OSError as e:
    raise OutputDirError(f'{path}: cannot replace it ({describe_os_error(e)})') from None
  record_files(directory, record_name, files)


def prepare_output_dir(directory: str, what: str, program: str, record_name: str,
                       settings: Dict[str, Any], owned_files: Optional[OwnedFn] = None,
                       overwrite: bool = False) -> str:
  """Checks an output folder against its records; clears it (overwrite); records the settings.

  Args:
    directory: the output folder.
    what: the flag that names it ('--data_dir'), for messages.
    program: the program's name, for messages and the record.
    record_name: the record's file name in the folder (e.g. 'gen_data.json').
    settings: JSON-able {name: value} of everything that changes the outputs.
    owned_files: (directory, record) -> the program's files in a folder written before files
      records existed (default: legacy_files by NAMING).
    overwrite: delete the program's own outputs there first (whatever settings made them).

  Returns:
    'new' (nothing of the program's there), 'same' (made with these settings) or 'cleared'.

  Raises:
    OutputDirError: an impossible path; another program's or the user's files that would be
      mixed with the outputs (or, with overwrite, any file not the program's); output made with
      other (or unrecorded) settings and not overwrite.
  """
  make_dir(directory, what)
  record = read_record(directory, record_name)
  contents = folder_contents(directory, program, record_name, owned_files)
  owned = contents.own
  status = 'new'
  changed: List[str] = []
  if owned:  # A record alone (a run that failed before writing anything) protects nothing.
    recorded = (record or {}).get('settings')
    if isinstance(recorded, dict):
      changed = differences(recorded, settings)
      status = 'cleared' if changed or overwrite else 'same'
    else:
      status = 'cleared'
  check_foreign(directory, what, program, contents, clearing=status == 'cleared' and overwrite)
  if status == 'cleared' and not overwrite:
    if changed:
      shown = '; '.join(changed[:4]) + (f'; and {len(changed) - 4} more'
                                        if len(changed) > 4 else '')
      raise OutputDirError(
          f'{what}={directory} holds {program} output made with other settings ({shown}); '
          f'pass --overwrite to delete it (only {program}\'s own files) or choose another '
          f'{what}')
    raise OutputDirError(
        f'{what}={directory} holds {len(owned)} {program} output files but no readable '
        f'record of the settings that made them ({record_name}); pass --overwrite to delete '
        f'them (only {program}\'s own files) or choose another {what}')
  if status == 'same':
    reset_files_record(directory, record_name, owned)  # Listed once each, old or new.
  else:
    if status == 'cleared':
      clear_owned(directory, owned)
    clear_owned(directory, contents.own_records)
    make_dir(directory, what)  # clear_owned never removes directory itself; still there.
    reset_files_record(directory, record_name, [])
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


def _resolve(path: str) -> str:
  return os.path.realpath(os.path.abspath(os.path.expanduser(path)))


def _same_path(a: str, b: str) -> bool:
  if a == b:
    return True
  try:  # Hard links (and bind mounts): one inode under two names.
    return os.path.exists(a) and os.path.exists(b) and os.path.samefile(a, b)
  except OSError:
    return False


def _inside(path: str, folder: str) -> bool:
  return path.startswith(folder.rstrip(os.sep) + os.sep)


def check_distinct(outputs: Sequence[Tuple[str, str]],
                   inputs: Sequence[Tuple[str, str]] = ()) -> None:
  """Refuses an output that is an input, contains one, or is (or holds) another output.

  Every program calls it for all its output paths before writing anything. Paths are compared
  after resolving links (`..`, symbolic links; hard links by inode).

  Args:
    outputs: (flag, path) of each output file or folder of the run ('' paths skipped).
    inputs: (flag, path) of each input file or folder of the run ('' paths skipped).

  Raises:
    OutputDirError: one line naming both flags, both paths and the fix.
  """
  outs = [(flag, path, _resolve(path)) for flag, path in outputs if path]
  ins = [(flag, path, _resolve(path)) for flag, path in inputs if path]
  for flag, path, real in outs:
    for in_flag, in_path, in_real in ins:
      if _same_path(real, in_real):
        raise OutputDirError(
            f'{flag}={path} is the input {in_flag}={in_path}: writing it would destroy the '
            f'input; choose another {flag}')
      if _inside(in_real, real):
        raise OutputDirError(
            f'{flag}={path} contains the input {in_flag}={in_path}: outputs are never written '
            f'over or among the inputs; choose an {flag} outside it')
  for i, (flag, path, real) in enumerate(outs):
    for other_flag, other_path, other_real in outs[i + 1:]:
      if _same_path(real, other_real):
        raise OutputDirError(
            f'{flag}={path} and {other_flag}={other_path} are the same path: one output would '
            f'replace the other; give each its own')
      for a, b in (((flag, path, real), (other_flag, other_path, other_real)),
                   ((other_flag, other_path, other_real), (flag, path, real))):
        if _inside(b[2], a[2]):
          raise OutputDirError(
              f'{a[0]}={a[1]} contains {b[0]}={b[1]}: one output inside another would be '
              f'mixed with (or deleted by) it; choose an {b[0]} outside {a[0]}')
