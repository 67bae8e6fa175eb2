"""README.md and docs/*.md: the commands they give run programs with flags those programs define.

Checked without running any program:
  * every command line (in a fenced block, or an inline code span that names a program) that
    runs one of the project's programs names only flags that program defines: an absl program's
    flags are read from absl's registry after importing the program in a child process (one
    subprocess for all programs, a fork per program, no TensorFlow); an argparse script's from
    its add_argument calls (read with `ast`); absl's built-in flags (--flagfile, --helpfull, ...)
    and --noNAME for a boolean NAME are allowed;
  * every `--flag` in an inline code span of the prose is a flag of some program;
  * every repository path named in code (programs, scripts, flagfiles, tests, sources) exists,
    and every flag inside a flagfile given with --flagfile is its program's;
  * every relative link and picture resolves, a #fragment to a heading of its target;
  * no sentence speaks of how the work was organised (sessions, rounds, "the fourth run").

The checks are functions of a document's text, and the last tests feed them README.md with one
flag renamed (every flag of every README command in turn), a flagfile, a script, a picture, a
link and an anchor broken: each must be reported.
"""

import ast
import functools
import json
import pathlib
import re
import shlex
import subprocess
import sys
from typing import Dict, Iterator, List, Optional, Set, Tuple

import pytest

ROOT = pathlib.Path(__file__).resolve().parents[1]
DOCS = [ROOT / 'README.md'] + sorted((ROOT / 'docs').glob('*.md'))
PROGRAM_DIRS = ('vid2depth_indoor', 'gen_data', 'scripts')
# Where a path named in the docs must exist when it starts with one of these.
REPO_TOP = ('scripts/', 'vid2depth_indoor/', 'gen_data/', 'tests/', 'third_party/', 'docs/',
            '.ci/')
REPO_FILES = ('README.md', 'setup.py', 'pytest.ini')
# absl's own flags, handled by its parser rather than registered by the program.
ABSL_BUILTIN = {'flagfile', 'undefok', 'help', 'helpshort', 'helpfull', 'helpxml', 'h'}
# Flags of other tools that the prose names in inline code (pip, saved_model_cli, TensorBoard,
# the SfMLearner anchor script).
EXTERNAL_FLAGS = {'logdir', 'dir', 'all', 'anchor_dir'}
# Stand-ins for any flag in the prose (`--flag=value`, `flag --x=...`).
PLACEHOLDER_FLAGS = {'flag', 'x'}
SEPARATORS = {'|', '||', '&&', ';', '&'}
PLACEHOLDER = re.compile(r'[<>*{}$]|\.\.\.')
FLAG_AT_START = re.compile(r'^[\[(]*--([A-Za-z][A-Za-z0-9_]*)(?![\w-])')
FLAG_ANYWHERE = re.compile(r'(?<![\w-])--([A-Za-z][A-Za-z0-9_]*)(?![\w-])')


# ---------------------------------------------------------------------------------------------
# The programs and their flags.

def _source(path: pathlib.Path) -> str:
  return path.read_text(encoding='utf-8')


@functools.lru_cache(maxsize=None)
def programs() -> Dict[str, str]:
  """Repository-relative path -> 'absl', 'argparse' or 'shell', for every program."""
  found = {}
  for top in PROGRAM_DIRS:
    for path in sorted((ROOT / top).glob('*.py')):
      text = _source(path)
      rel = path.relative_to(ROOT).as_posix()
      if 'app.run(' in text:
        found[rel] = 'absl'
      elif 'argparse.ArgumentParser' in text:
        found[rel] = 'argparse'
  for path in sorted((ROOT / 'scripts').glob('*.sh')):
    found[path.relative_to(ROOT).as_posix()] = 'shell'
  return found


@functools.lru_cache(maxsize=None)
def console_scripts() -> Dict[str, str]:
  """setup.py's console-script names -> program paths (from its PROGRAMS dict, read by ast)."""
  tree = ast.parse(_source(ROOT / 'setup.py'))
  out = {}
  for node in ast.walk(tree):
    if (isinstance(node, ast.Assign) and any(isinstance(t, ast.Name) and t.id == 'PROGRAMS'
                                             for t in node.targets)):
      for name, target in ast.literal_eval(node.value).items():
        module = target.split(':')[0]
        out[name] = module.replace('.', '/') + '.py'
  return out


def _argparse_flags(path: pathlib.Path) -> Tuple[Set[str], Set[str]]:
  names = {'help', 'h'}
  for node in ast.walk(ast.parse(_source(path))):
    if (isinstance(node, ast.Call) and isinstance(node.func, ast.Attribute) and
        node.func.attr == 'add_argument'):
      for arg in node.args:
        if isinstance(arg, ast.Constant) and isinstance(arg.value, str):
          if arg.value.startswith('--'):
            names.add(arg.value[2:])
  return names, set()


# Runs in one subprocess: for each absl program, a forked child imports it (as a module, so its
# app.run is not reached), calls the define*() functions its `if __name__ == '__main__':` block
# calls before app.run, and reports absl's registry. The parent imports absl and numpy once.
_ABSL_READER = r'''
import ast, importlib, importlib.util, json, os, sys
root, paths = sys.argv[1], sys.argv[2:]
sys.path.insert(0, root)
os.environ.setdefault('TF_CPP_MIN_LOG_LEVEL', '3')
from absl import flags
import numpy  # shared by every program: imported once, before the forks
baseline = set(flags.FLAGS)

def main_block_defines(path):
  tree = ast.parse(open(path, encoding='utf-8').read())
  calls = []
  for node in tree.body:
    if (isinstance(node, ast.If) and isinstance(node.test, ast.Compare) and
        isinstance(node.test.left, ast.Name) and node.test.left.id == '__name__'):
      for stmt in node.body:
        if (isinstance(stmt, ast.Expr) and isinstance(stmt.value, ast.Call) and
            isinstance(stmt.value.func, ast.Name) and not stmt.value.args and
            stmt.value.func.id.startswith('define')):
          calls.append(stmt.value.func.id)
  return calls

def read(rel):
  path = os.path.join(root, rel)
  if rel.startswith('scripts/'):
    sys.path.insert(0, os.path.dirname(path))
    spec = importlib.util.spec_from_file_location('_docs_program', path)
    module = importlib.util.module_from_spec(spec)
    sys.modules['_docs_program'] = module
    spec.loader.exec_module(module)
  else:
    module = importlib.import_module(rel[:-3].replace('/', '.'))
  for name in main_block_defines(path):
    getattr(module, name)()
  names = set(flags.FLAGS)
  return {'flags': sorted(names),
          'bools': sorted(n for n in names if isinstance(flags.FLAGS[n], flags.BooleanFlag)),
          'own': len(names - baseline),
          'tensorflow': 'tensorflow' in sys.modules}

result = {}
for rel in paths:
  r, w = os.pipe()
  pid = os.fork()
  if pid == 0:
    os.close(r)
    try:
      out = read(rel)
    except BaseException as e:  # reported, not raised: the parent goes on
      out = {'error': '%s: %s' % (type(e).__name__, e)}
    os.write(w, json.dumps(out).encode())
    os._exit(0)
  os.close(w)
  chunks = []
  while True:
    chunk = os.read(r, 65536)
    if not chunk:
      break
    chunks.append(chunk)
  os.close(r)
  os.waitpid(pid, 0)
  result[rel] = json.loads(b''.join(chunks).decode() or '{"error": "no output"}')
print(json.dumps(result))
'''


@functools.lru_cache(maxsize=None)
def program_flags() -> Dict[str, Tuple[Set[str], Set[str]]]:
  """Program path -> (flag names, boolean flag names); shell scripts are not listed."""
  absl_paths = [p for p, kind in programs().items() if kind == 'absl']
  proc = subprocess.run([sys.executable, '-c', _ABSL_READER, str(ROOT)] + absl_paths,
                        capture_output=True, text=True, timeout=120, cwd=str(ROOT))
  assert proc.returncode == 0, proc.stderr[-3000:]
  read = json.loads(proc.stdout.strip().splitlines()[-1])
  out = {}
  for path, info in read.items():
    assert 'error' not in info, f'reading the flags of {path}: {info["error"]}'
    assert info['own'] > 0, f'{path}: no flags of its own were defined on import'
    out[path] = (set(info['flags']) | ABSL_BUILTIN, set(info['bools']))
  for path, kind in programs().items():
    if kind == 'argparse':
      out[path] = _argparse_flags(ROOT / path)
  return out


def flag_problem(program: str, flag: str) -> Optional[str]:
  """None when `program` accepts --flag, else why not."""
  names, bools = program_flags()[program]
  if flag in names or (flag.startswith('no') and flag[2:] in bools):
    return None
  return f'{program} defines no --{flag}'


# ---------------------------------------------------------------------------------------------
# Reading the Markdown.

def fenced_blocks(text: str) -> Iterator[Tuple[int, str, str]]:
  """(first line number, info string, body) of every fenced code block."""
  lines = text.splitlines()
  i = 0
  while i < len(lines):
    m = re.match(r'^\s*(```+|~~~+)\s*(\S*)', lines[i])
    if m:
      fence, info, start, body = m.group(1), m.group(2), i + 1, []
      i += 1
      while i < len(lines) and not lines[i].strip().startswith(fence):
        body.append(lines[i])
        i += 1
      yield start + 1, info, '\n'.join(body)
    i += 1


def prose(text: str) -> str:
  """The text with its fenced blocks blanked (line numbers kept)."""
  lines = text.splitlines()
  out, fence = [], None
  for line in lines:
    m = re.match(r'^\s*(```+|~~~+)', line)
    if fence is None and m:
      fence = m.group(1)
      out.append('')
    elif fence is not None:
      if line.strip().startswith(fence):
        fence = None
      out.append('')
    else:
      out.append(line)
  return '\n'.join(out)


def inline_spans(text: str) -> Iterator[Tuple[int, str]]:
  """(line number, content) of every inline code span outside fenced blocks."""
  body = prose(text)
  for m in re.finditer(r'(`+)(.+?)\1', body, flags=re.S):
    yield body.count('\n', 0, m.start()) + 1, m.group(2).replace('\n', ' ').strip()


def tokens(command: str) -> List[str]:
  try:
    return shlex.split(command, comments=True)
  except ValueError:
    return command.split()


def block_commands(body: str) -> Iterator[Tuple[int, str]]:
  """(line offset, command) for each line of a block, backslash continuations joined."""
  pending, start = '', 0
  for k, line in enumerate(body.splitlines()):
    if not pending:
      start = k
    if line.rstrip().endswith('\\'):
      pending += line.rstrip()[:-1] + ' '
      continue
    yield start, pending + line
    pending = ''
  if pending:
    yield start, pending


def program_of(token: str) -> Optional[str]:
  """The program a command token runs, or None."""
  token = token.strip('"\'')
  if token.startswith('./'):
    token = token[2:]
  if token in programs():
    return token
  if token in console_scripts():
    return console_scripts()[token]
  if '/' not in token and token.endswith(('.py', '.sh')):
    matches = [p for p in programs() if p.rsplit('/', 1)[-1] == token]
    if len(matches) == 1:
      return matches[0]
  return None


def segments(words: List[str]) -> Iterator[Tuple[str, List[str]]]:
  """(program, its arguments) for each program a command line runs."""
  current, args = None, []
  k = 0
  while k < len(words):
    word = words[k]
    program = None
    if word == '-m' and k + 1 < len(words):
      candidate = words[k + 1].replace('.', '/') + '.py'
      program = candidate if candidate in programs() else None
      if program:
        k += 1
    else:
      program = program_of(word)
    if program or word in SEPARATORS:
      if current:
        yield current, args
      current, args = program, []
    elif current:
      args.append(word)
    k += 1
  if current:
    yield current, args


def read(doc: pathlib.Path, text: Optional[str] = None) -> str:
  """The document's text, or `text` in its place (a mutated copy read as if it were `doc`)."""
  return doc.read_text(encoding='utf-8') if text is None else text


def commands(doc: pathlib.Path, text: Optional[str] = None) -> Iterator[Tuple[int, str, List[str]]]:
  """(line, program, arguments) of every command in a document that runs a program."""
  text = read(doc, text)
  for start, info, body in fenced_blocks(text):
    if info.lower() in ('python', 'py'):
      continue
    for offset, line in block_commands(body):
      for program, args in segments(tokens(line)):
        yield start + offset, program, args
  for line, span in inline_spans(text):
    for program, args in segments(tokens(span)):
      yield line, program, args


def repo_paths(doc: pathlib.Path, text: Optional[str] = None) -> Iterator[Tuple[int, str]]:
  """(line, path) of every repository path named in the document's code."""
  text = read(doc, text)
  pieces = []
  for start, _, body in fenced_blocks(text):
    for k, line in enumerate(body.splitlines()):
      pieces.append((start + k, line))
  pieces += list(inline_spans(text))
  for line, piece in pieces:
    for word in re.split(r'[\s,]+', piece):
      word = word.strip('"\'()[]`;')
      if word.startswith('--') and '=' in word:
        word = word.split('=', 1)[1]
      word = word.split(':', 1)[0].rstrip('.')
      if PLACEHOLDER.search(word) or not word:
        continue
      if word.startswith(REPO_TOP) or word in REPO_FILES:
        yield line, word


def flagfile_flags(path: pathlib.Path, seen=()) -> Iterator[Tuple[str, str]]:
  """(flagfile, flag name) of every flag line of a flagfile and the flagfiles it nests."""
  for raw in path.read_text(encoding='utf-8').splitlines():
    line = raw.strip()
    if not line or line.startswith(('#', '//')):
      continue
    m = FLAG_AT_START.match(line)
    if not m:
      continue
    if m.group(1) == 'flagfile':
      nested = (path.parent / line.split('=', 1)[1]).resolve()
      if nested not in seen:
        yield from flagfile_flags(nested, seen + (nested,))
    else:
      yield str(path.relative_to(ROOT)), m.group(1)


def slug(heading: str) -> str:
  """GitHub's anchor for a heading."""
  text = re.sub(r'!?\[([^\]]*)\]\([^)]*\)', r'\1', heading)  # links: their text
  text = text.replace('`', '').strip().lower()
  text = re.sub(r'[^\w\- ]', '', text)
  return text.replace(' ', '-')


@functools.lru_cache(maxsize=None)
def anchors(doc: pathlib.Path) -> Set[str]:
  return anchors_in(doc.read_text(encoding='utf-8'))


def anchors_in(text: str) -> Set[str]:
  seen: Dict[str, int] = {}
  out = set()
  for line in prose(text).splitlines():
    m = re.match(r'^#{1,6}\s+(.*?)\s*#*\s*$', line)
    if not m:
      continue
    base = slug(m.group(1))
    n = seen.get(base, 0)
    seen[base] = n + 1
    out.add(base if n == 0 else f'{base}-{n}')
  return out


def links(doc: pathlib.Path, text: Optional[str] = None) -> Iterator[Tuple[int, str]]:
  body = prose(read(doc, text))
  body = re.sub(r'`[^`\n]*`', lambda m: ' ' * len(m.group(0)), body)  # not inside code spans
  for m in re.finditer(r'!?\[[^\]]*\]\(\s*<?([^)\s>]+)>?(?:\s+"[^"]*")?\s*\)', body):
    yield body.count('\n', 0, m.start()) + 1, m.group(1)


# ---------------------------------------------------------------------------------------------
# The tests.

def _name(doc: pathlib.Path) -> str:
  return doc.relative_to(ROOT).as_posix()


def test_docs_exist():
  names = {_name(d) for d in DOCS}
  for required in ('README.md', 'docs/results.md', 'docs/benchmarks.md', 'docs/faithfulness.md',
                   'docs/bad-input.md', 'docs/testing.md', 'docs/design.md'):
    assert required in names, f'{required} is missing'
  assert (ROOT / 'README.md').stat().st_size <= 20 * 1024, 'README.md is over 20 KB'


# Each check returns (problems, how many things it checked) for one document; `text` replaces
# the document's own text (the mutation tests below feed it altered copies).

def flag_problems(doc: pathlib.Path, text: Optional[str] = None) -> Tuple[List[str], int]:
  problems, checked = [], 0
  for line, program, args in commands(doc, text):
    if programs()[program] == 'shell':
      continue  # its arguments go elsewhere (pytest, train.py, a folder)
    for arg in args:
      m = FLAG_AT_START.match(arg)
      if not m:
        continue
      checked += 1
      problem = flag_problem(program, m.group(1))
      if problem:
        problems.append(f'{_name(doc)}:{line}: {problem} ({arg})')
  return problems, checked


@functools.lru_cache(maxsize=None)
def known_flags() -> Set[str]:
  known = EXTERNAL_FLAGS | PLACEHOLDER_FLAGS
  for names, bools in program_flags().values():
    known |= names | {'no' + b for b in bools}
  return known


def prose_flag_problems(doc: pathlib.Path, text: Optional[str] = None) -> Tuple[List[str], int]:
  problems, checked = [], 0
  for line, span in inline_spans(read(doc, text)):
    if list(segments(tokens(span))):
      continue  # a command: checked against its program by flag_problems
    for flag in FLAG_ANYWHERE.findall(span):
      checked += 1
      if flag not in known_flags():
        problems.append(f'{_name(doc)}:{line}: no program defines --{flag} (`{span}`)')
  return problems, checked


def path_problems(doc: pathlib.Path, text: Optional[str] = None) -> Tuple[List[str], int]:
  problems, checked = [], 0
  for line, path in repo_paths(doc, text):
    checked += 1
    if not (ROOT / path).exists():
      problems.append(f'{_name(doc)}:{line}: {path} does not exist')
  return problems, checked


def flagfile_problems(doc: pathlib.Path, text: Optional[str] = None) -> Tuple[List[str], int]:
  problems, checked = [], 0
  for line, program, args in commands(doc, text):
    for arg in args:
      if not arg.startswith('--flagfile='):
        continue
      value = arg.split('=', 1)[1]
      if PLACEHOLDER.search(value):
        continue
      path = ROOT / value
      if not path.is_file():
        problems.append(f'{_name(doc)}:{line}: flagfile {value} does not exist')
        continue
      if programs()[program] == 'shell':
        continue
      for flagfile, flag in flagfile_flags(path.resolve()):
        checked += 1
        problem = flag_problem(program, flag)
        if problem:
          problems.append(f'{_name(doc)}:{line}: {flagfile}: {problem}')
  return problems, checked


def link_problems(doc: pathlib.Path, text: Optional[str] = None) -> Tuple[List[str], int]:
  problems, checked = [], 0
  for line, target in links(doc, text):
    if re.match(r'^[a-z][a-z0-9+.-]*:', target):
      continue  # http:, https:, mailto:
    checked += 1
    path_part, _, fragment = target.partition('#')
    dest = (doc.parent / path_part).resolve() if path_part else doc
    if not dest.exists():
      problems.append(f'{_name(doc)}:{line}: {target}: no such file')
      continue
    if fragment and dest.suffix == '.md':
      heads = anchors(dest) if (path_part or text is None) else anchors_in(read(doc, text))
      if fragment not in heads:
        problems.append(f'{_name(doc)}:{line}: {target}: no heading with that anchor')
  return problems, checked


def over_docs(check) -> Tuple[List[str], int]:
  problems, checked = [], 0
  for doc in DOCS:
    p, c = check(doc)
    problems += p
    checked += c
  return problems, checked


def test_every_program_flag_is_defined():
  problems, checked = over_docs(flag_problems)
  assert checked > 50, f'only {checked} flags found in command lines: is the parser broken?'
  assert not problems, '\n'.join(problems)


def test_flags_in_prose_are_defined():
  problems, _ = over_docs(prose_flag_problems)
  assert not problems, '\n'.join(problems)


def test_named_paths_exist():
  problems, checked = over_docs(path_problems)
  assert checked > 20
  assert not problems, '\n'.join(problems)


def test_flagfiles_hold_their_programs_flags():
  problems, checked = over_docs(flagfile_problems)
  assert checked > 0
  assert not problems, '\n'.join(problems)


def test_links_resolve():
  problems, checked = over_docs(link_problems)
  assert checked > 10
  assert not problems, '\n'.join(problems)


# ---------------------------------------------------------------------------------------------
# The checks catch what they are for: each feeds them README.md with one thing broken.

README = ROOT / 'README.md'


def readme_command_flags() -> List[Tuple[str, str]]:
  """(program, flag) for every distinct flag of a non-shell program in README's commands."""
  out = []
  for _, program, args in commands(README):
    if programs()[program] == 'shell':
      continue
    for arg in args:
      m = FLAG_AT_START.match(arg)
      if m and m.group(1) not in ABSL_BUILTIN and (program, m.group(1)) not in out:
        out.append((program, m.group(1)))
  return out


def test_a_renamed_flag_in_the_readme_fails():
  text = README.read_text(encoding='utf-8')
  renamed = text.replace('--checkpoint_dir=runs/office', '--checkpoint_directory=runs/office', 1)
  assert renamed != text, 'README.md no longer trains into runs/office: pick another flag here'
  problems, _ = flag_problems(README, renamed)
  assert problems, 'a renamed flag went unnoticed'
  assert all('train.py defines no --checkpoint_directory' in p for p in problems), problems


def test_a_flag_renamed_in_its_program_fails(monkeypatch):
  """The other side: train.py's --checkpoint_dir renamed in the program, README.md unchanged."""
  flags_now = dict(program_flags())
  names, bools = flags_now['vid2depth_indoor/train.py']
  assert 'checkpoint_dir' in names
  flags_now['vid2depth_indoor/train.py'] = (names - {'checkpoint_dir'} | {'ckpt_dir'}, bools)
  monkeypatch.setattr(sys.modules[__name__], 'program_flags', lambda: flags_now)
  problems, _ = flag_problems(README)
  assert problems and all('train.py defines no --checkpoint_dir' in p for p in problems), problems


def test_every_flag_of_the_readme_is_checked():
  """Renaming any one flag occurrence of any README command is reported."""
  text = README.read_text(encoding='utf-8')
  pairs = readme_command_flags()
  assert len(pairs) > 20, pairs
  missed = []
  for program, flag in pairs:
    pattern = re.compile(r'(?<![\w-])--' + re.escape(flag) + r'(?![\w-])')
    for m in pattern.finditer(text):
      renamed = text[:m.start()] + '--' + flag + '_renamed' + text[m.end():]
      problems, _ = flag_problems(README, renamed)
      if any(f'defines no --{flag}_renamed' in p for p in problems):
        break
    else:
      missed.append(f'{program} --{flag}')
  assert not missed, 'renaming these went unnoticed: ' + ', '.join(missed)


def test_a_missing_flagfile_script_or_picture_in_the_readme_fails():
  text = README.read_text(encoding='utf-8')
  cases = [
      (flagfile_problems, 'vid2depth_indoor/flagfiles/tum_paper.flags',
       'vid2depth_indoor/flagfiles/tum_papers.flags',
       'flagfile vid2depth_indoor/flagfiles/tum_papers.flags does not exist'),
      (path_problems, 'scripts/train_elwf.sh', 'scripts/train_ensemble.sh',
       'scripts/train_ensemble.sh does not exist'),
      (link_problems, 'docs/figures/depth_preview.png', 'docs/figures/depth_previews.png',
       'docs/figures/depth_previews.png: no such file'),
      (link_problems, '(docs/testing.md)', '(docs/tests.md)', 'docs/tests.md: no such file'),
      (link_problems, 'results.md#learning-with-the-faithful-defaults',
       'results.md#learning-with-the-paper-defaults', 'no heading with that anchor'),
  ]
  for check, old, new, expected in cases:
    assert old in text, f'{old} is no longer in README.md: pick another case here'
    assert not [p for p in check(README)[0]], f'{check.__name__} fails on README.md itself'
    problems, _ = check(README, text.replace(old, new, 1))
    assert any(expected in p for p in problems), (check.__name__, old, new, problems)


@pytest.mark.parametrize('pattern', [
    r'\b(first|second|third|fourth|fifth|sixth|seventh|eighth|ninth|last|previous|next|this|'
    r'earlier|later|same) session\b',
    r'\bsessions?\b(?<!clear_session)',
    r'\b(work|working) rounds?\b', r'\bround(s)? of (work|the work)\b',
    # ordinals of a chronology ("the fourth run"), and the diary's own words
    r'\b(fourth|fifth|sixth|seventh|eighth|ninth|tenth)\b',
    r'\b(today|yesterday|this time|of the day|earlier run|previous run|last run)\b',
])
def test_no_word_about_how_the_work_is_organised(pattern):
  problems = []
  for doc in DOCS:
    for k, line in enumerate(doc.read_text(encoding='utf-8').splitlines(), 1):
      cleaned = re.sub(r'\w*clear_session\w*', '', line)
      if re.search(pattern, cleaned, flags=re.I):
        problems.append(f'{_name(doc)}:{k}: {line.strip()}')
  assert not problems, '\n'.join(problems)


def test_readme_first_screen_gives_the_two_commands():
  first = '\n'.join((ROOT / 'README.md').read_text(encoding='utf-8').splitlines()[:40])
  assert 'scripts/demo.sh' in first and 'scripts/test.sh' in first
