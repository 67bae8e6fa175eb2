"""Original vid2depth TF1 checkpoints -> our Keras networks (and our checkpoint format).

An original checkpoint (`model-<step>`, written by vid2depth's train.py through a TF1 Saver)
holds the depth net under `depth_prediction/depth_net/`, the pose net under `pose_exp_net/`
and a step counter (`train_op/global_step`). The names and shapes expected here are spec
section 3's checkpoint table, written out below independently of networks/, and checked before
anything is assigned: missing, unexpected or mis-shaped variables raise ONE
CheckpointImportError listing them all. Variables outside the two networks (the step counter,
optimizer slots such as `<variable>/Adam`) are ignored and reported.

Kernels copy without transposing: slim conv2d weights [kh, kw, in, out] are Keras Conv2D
kernels and slim conv2d_transpose weights [kh, kw, out, in] Keras Conv2DTranspose kernels. slim
batch norm has no gamma (scale=False): beta, moving_mean and moving_variance map one to one.

Batch norm at test time: vid2depth's inference graphs ran batch norm in training mode, with the
statistics of the current batch (spec section 7), so an original checkpoint's moving averages
were never used to make its published results. `import_checkpoint` therefore records an
EXPLICIT batch-norm mode in the imported config (and SavedModel): 'batch_stats' by default,
'inference' (moving averages) on request, and prints which one it chose.
"""

import dataclasses
import json
import os
from typing import Callable, Dict, List, Mapping, Optional, Sequence, Tuple

import numpy as np
import tensorflow as tf

from vid2depth_indoor import checkpoints
from vid2depth_indoor import config as config_lib
from vid2depth_indoor import export_lib
from vid2depth_indoor.networks import tf1_variable_map

LogFn = Callable[[str], None]
Shape = Tuple[int, ...]

DEPTH_SCOPE = 'depth_prediction/depth_net/'
EGOMOTION_SCOPE = 'pose_exp_net/'
NETWORK_SCOPES = {'depth': DEPTH_SCOPE, 'egomotion': EGOMOTION_SCOPE}
GLOBAL_STEP_NAMES = ('train_op/global_step', 'global_step')
SAVEDMODEL_SUBDIR = 'savedmodel'
REPORT_FILENAME = 'import_report.json'

_BN_SUFFIXES = ('BatchNorm/beta', 'BatchNorm/moving_mean', 'BatchNorm/moving_variance')
_MAX_LISTED = 40  # Names listed per category in an error; the count is always complete.

# Spec section 3, "Checkpoint variable names" and "Weight shapes": layer -> weights shape.
# conv layers [kh, kw, in, out]; conv2d_transpose layers (upcnv*) [kh, kw, out, in].
_DEPTH_BN_LAYERS: Dict[str, Shape] = {
    'cnv1': (7, 7, 3, 32), 'cnv1b': (7, 7, 32, 32),
    'cnv2': (5, 5, 32, 64), 'cnv2b': (5, 5, 64, 64),
    'cnv3': (3, 3, 64, 128), 'cnv3b': (3, 3, 128, 128),
    'cnv4': (3, 3, 128, 256), 'cnv4b': (3, 3, 256, 256),
    'cnv5': (3, 3, 256, 512), 'cnv5b': (3, 3, 512, 512),
    'cnv6': (3, 3, 512, 512), 'cnv6b': (3, 3, 512, 512),
    'cnv7': (3, 3, 512, 512), 'cnv7b': (3, 3, 512, 512),
    'upcnv7': (3, 3, 512, 512), 'icnv7': (3, 3, 1024, 512),
    'upcnv6': (3, 3, 512, 512), 'icnv6': (3, 3, 1024, 512),
    'upcnv5': (3, 3, 256, 512), 'icnv5': (3, 3, 512, 256),
    'upcnv4': (3, 3, 128, 256), 'icnv4': (3, 3, 256, 128),
    'upcnv3': (3, 3, 64, 128), 'icnv3': (3, 3, 129, 64),
    'upcnv2': (3, 3, 32, 64), 'icnv2': (3, 3, 65, 32),
    'upcnv1': (3, 3, 16, 32), 'icnv1': (3, 3, 17, 16),
}
_DEPTH_HEADS: Dict[str, Shape] = {
    'disp4': (3, 3, 128, 1), 'disp3': (3, 3, 64, 1), 'disp2': (3, 3, 32, 1),
    'disp1': (3, 3, 16, 1),
}
# Pose net layers after cnv1 (whose input has 3S channels) and before pose/pred (6(S-1) out).
_EGOMOTION_BN_LAYERS: Dict[str, Shape] = {
    'cnv2': (5, 5, 16, 32), 'cnv3': (3, 3, 32, 64), 'cnv4': (3, 3, 64, 128),
    'cnv5': (3, 3, 128, 256), 'pose/cnv6': (3, 3, 256, 256), 'pose/cnv7': (3, 3, 256, 256),
}


class CheckpointImportError(ValueError):
  """The checkpoint is not a vid2depth one, or does not fit the networks (message says which)."""


def _bn_layer(scope: str, weights_shape: Shape, out_channels: int) -> Dict[str, Shape]:
  names = {f'{scope}/weights': weights_shape}
  names.update({f'{scope}/{suffix}': (out_channels,) for suffix in _BN_SUFFIXES})
  return names


def expected_depth_variables() -> Dict[str, Shape]:
  """Full TF1 name -> shape of every depth-net variable (120 names)."""
  names: Dict[str, Shape] = {}
  for layer, shape in _DEPTH_BN_LAYERS.items():
    # A transposed conv's output channels are its kernel's third axis.
    out_channels = shape[2] if layer.startswith('upcnv') else shape[3]
    names.update(_bn_layer(layer, shape, out_channels))
  for head, shape in _DEPTH_HEADS.items():
    names[f'{head}/weights'] = shape
    names[f'{head}/biases'] = (1,)
  return {DEPTH_SCOPE + name: shape for name, shape in names.items()}


def expected_egomotion_variables(seq_length: int) -> Dict[str, Shape]:
  """Full TF1 name -> shape of every pose-net variable for S = seq_length (30 names)."""
  if seq_length < 2:
    raise CheckpointImportError(f'seq_length={seq_length} must be at least 2')
  names = _bn_layer('cnv1', (7, 7, 3 * seq_length, 16), 16)
  for layer, shape in _EGOMOTION_BN_LAYERS.items():
    names.update(_bn_layer(layer, shape, shape[3]))
  names['pose/pred/weights'] = (1, 1, 256, 6 * (seq_length - 1))
  names['pose/pred/biases'] = (6 * (seq_length - 1),)
  return {EGOMOTION_SCOPE + name: shape for name, shape in names.items()}


@dataclasses.dataclass(frozen=True)
class CheckpointContents:
  """What a TF1 checkpoint holds, as far as the import is concerned.

  Attributes:
    path: the resolved checkpoint prefix.
    shapes: every variable name -> shape.
    networks: 'depth' and/or 'egomotion', the networks with variables in the checkpoint.
    seq_length: S inferred from the pose net (None without one).
    global_step: the step counter's value (None if absent).
  """
  path: str
  shapes: Mapping[str, Shape]
  networks: Tuple[str, ...]
  seq_length: Optional[int]
  global_step: Optional[int]


@dataclasses.dataclass(frozen=True)
class ImportReport:
  """What `load_into_networks` did.

  Attributes:
    checkpoint: the checkpoint prefix read.
    networks: the networks imported ('depth', 'egomotion').
    absent: networks passed in that the checkpoint does not hold (left unchanged).
    seq_length: S of the imported pose net (None if it was not imported).
    global_step: the checkpoint's step counter (None if absent).
    num_variables: variables assigned.
    num_values: scalar values assigned.
    ignored: checkpoint variables outside the networks (step counter, optimizer slots).
  """
  checkpoint: str
  networks: Tuple[str, ...]
  absent: Tuple[str, ...]
  seq_length: Optional[int]
  global_step: Optional[int]
  num_variables: int
  num_values: int
  ignored: Tuple[str, ...]

  def to_dict(self) -> dict:
    return dataclasses.asdict(self)


def resolve_checkpoint_path(path: str) -> str:
  """A checkpoint prefix from a prefix, one of its files, or a folder with a `checkpoint` file.

  Raises:
    CheckpointImportError: nothing readable there.
  """
  path = os.path.expanduser(path)
  if not path:
    raise CheckpointImportError('no checkpoint given (e.g. --checkpoint=.../model-199160)')
  if os.path.isdir(path):
    latest = tf.train.latest_checkpoint(path)
    if latest is None:
      raise CheckpointImportError(
          f'{path}: a folder without a `checkpoint` file; pass the checkpoint prefix itself, '
          'e.g. .../model-199160 (the part before .index / .data-00000-of-00001)')
    return latest
  for suffix in ('.index', '.meta'):
    if path.endswith(suffix):
      return path[:-len(suffix)]
  if '.data-' in os.path.basename(path):
    return path[:path.rindex('.data-')]
  return path


def _read_checkpoint(path: str):
  try:
    return tf.train.load_checkpoint(path)
  except (tf.errors.NotFoundError, tf.errors.DataLossError, tf.errors.InvalidArgumentError,
          ValueError) as e:
    first = str(getattr(e, 'message', e)).strip().splitlines()[0] if str(e).strip() else ''
    raise CheckpointImportError(
        f'{path}: not a readable TF checkpoint ({first}); expected a prefix like '
        '.../model-199160 with .index and .data-* files beside it') from e


def _infer_seq_length(path: str, shapes: Mapping[str, Shape]) -> Optional[int]:
  """S from pose/pred [1, 1, 256, 6(S-1)] and cnv1 [7, 7, 3S, 16]; they must agree."""
  pred = shapes.get(EGOMOTION_SCOPE + 'pose/pred/weights')
  cnv1 = shapes.get(EGOMOTION_SCOPE + 'cnv1/weights')
  guesses = {}
  if pred is not None and len(pred) == 4:
    if pred[3] % 6 or pred[3] < 6:
      raise CheckpointImportError(
          f'{path}: {EGOMOTION_SCOPE}pose/pred/weights has shape {list(pred)}; its last axis '
          'must be 6 (S-1) for S frames')
    guesses['pose/pred/weights'] = pred[3] // 6 + 1
  if cnv1 is not None and len(cnv1) == 4:
    if cnv1[2] % 3 or cnv1[2] < 6:
      raise CheckpointImportError(
          f'{path}: {EGOMOTION_SCOPE}cnv1/weights has shape {list(cnv1)}; its input channels '
          'must be 3S for S >= 2 RGB frames')
    guesses['cnv1/weights'] = cnv1[2] // 3
  if len(set(guesses.values())) > 1:
    raise CheckpointImportError(
        f'{path}: the pose net disagrees with itself about seq_length: pose/pred/weights '
        f'{list(pred)} means S={guesses["pose/pred/weights"]}, cnv1/weights {list(cnv1)} means '
        f'S={guesses["cnv1/weights"]}')
  return next(iter(guesses.values()), None)


def inspect_checkpoint(path: str) -> CheckpointContents:
  """Reads a checkpoint's variable names and shapes (no values) and infers seq_length.

  Raises:
    CheckpointImportError: unreadable, or no vid2depth network in it.
  """
  path = resolve_checkpoint_path(path)
  reader = _read_checkpoint(path)
  shapes = {name: tuple(int(d) for d in shape)
            for name, shape in reader.get_variable_to_shape_map().items()}
  networks = tuple(net for net, scope in NETWORK_SCOPES.items()
                   if any(name.startswith(scope) for name in shapes))
  if not networks:
    sample = ', '.join(sorted(shapes)[:5]) or 'nothing'
    hint = (' It looks like one of our own (TF2) checkpoints: restore it with '
            'checkpoints.load_trained_model or pass it as --pretrained_ckpt.'
            if '_CHECKPOINTABLE_OBJECT_GRAPH' in shapes else '')
    raise CheckpointImportError(
        f'{path}: no vid2depth variables ({DEPTH_SCOPE}..., {EGOMOTION_SCOPE}...) in this '
        f'checkpoint; it holds {len(shapes)} variables such as {sample}.{hint}')
  seq_length = _infer_seq_length(path, shapes) if 'egomotion' in networks else None
  global_step = None
  for name in GLOBAL_STEP_NAMES:
    if name in shapes and shapes[name] == ():
      global_step = int(reader.get_tensor(name))
      break
  return CheckpointContents(path=path, shapes=shapes, networks=networks, seq_length=seq_length,
                            global_step=global_step)


def _is_slot(name: str, known: Mapping[str, Shape]) -> bool:
  """True for `<known variable>/<anything>` (optimizer slots, moving averages of weights)."""
  parts = name.split('/')
  return any('/'.join(parts[:i]) in known for i in range(1, len(parts)))


def _listing(title: str, items: Sequence[str]) -> List[str]:
  if not items:
    return []
  lines = [f'  {title} ({len(items)}):']
  lines += [f'    {item}' for item in items[:_MAX_LISTED]]
  if len(items) > _MAX_LISTED:
    lines.append(f'    ... and {len(items) - _MAX_LISTED} more')
  return lines


def _compare(contents: CheckpointContents, network: str, expected: Mapping[str, Shape]
             ) -> Tuple[List[str], List[str], List[str], List[str]]:
  """(missing, unexpected, mis-shaped descriptions, slots) of one network's scope."""
  scope = NETWORK_SCOPES[network]
  present = {n: s for n, s in contents.shapes.items() if n.startswith(scope)}
  slots = sorted(n for n in present if n not in expected and _is_slot(n, expected))
  missing = sorted(set(expected) - set(present))
  unexpected = sorted(set(present) - set(expected) - set(slots))
  misshaped = [f'{n}: checkpoint {list(present[n])}, expected {list(expected[n])}'
               for n in sorted(set(present) & set(expected)) if present[n] != expected[n]]
  return missing, unexpected, misshaped, slots


def _check_network_layout(network: str, net, variables: Mapping[str, object],
                          expected: Mapping[str, Shape], contents: CheckpointContents) -> None:
  """The Keras network must expose exactly the expected names and shapes."""
  shapes = {name: tuple(int(d) for d in var.shape) for name, var in variables.items()}
  if network == 'egomotion':
    cnv1 = shapes.get(EGOMOTION_SCOPE + 'cnv1/weights')
    net_seq = getattr(net, 'seq_length', None) or (cnv1[2] // 3 if cnv1 else None)
    if net_seq != contents.seq_length:
      raise CheckpointImportError(
          f'{contents.path}: the checkpoint\'s ego-motion net is for seq_length='
          f'{contents.seq_length} (pose/pred/weights '
          f'{list(contents.shapes[EGOMOTION_SCOPE + "pose/pred/weights"])}, cnv1/weights '
          f'{list(contents.shapes[EGOMOTION_SCOPE + "cnv1/weights"])}) but the network was built '
          f'for seq_length={net_seq}; build it with seq_length={contents.seq_length} '
          f'(--seq_length={contents.seq_length} or 0 to infer it)')
  missing = sorted(set(expected) - set(shapes))
  unexpected = sorted(set(shapes) - set(expected))
  misshaped = [f'{n}: network {list(shapes[n])}, checkpoint format {list(expected[n])}'
               for n in sorted(set(shapes) & set(expected)) if shapes[n] != expected[n]]
  if missing or unexpected or misshaped:
    lines = [f'{type(net).__name__} does not have vid2depth\'s {network} layout (a bug in '
             'vid2depth_indoor/networks, not in the checkpoint):']
    lines += _listing('names tf1_variable_map lacks', missing)
    lines += _listing('names tf1_variable_map has but the checkpoint format lacks', unexpected)
    lines += _listing('different shapes', misshaped)
    raise CheckpointImportError('\n'.join(lines))


def load_into_networks(path: str, depth_net=None, egomotion_net=None,
                       log: LogFn = print) -> ImportReport:
  """Copies an original vid2depth checkpoint's weights into our networks.

  Either network may be None; a network passed in whose scope is absent from the checkpoint
  (a checkpoint may hold only one) is left unchanged and listed in `absent`. All checks run
  before any value is assigned, so a failed import leaves both networks as they were. The
  weights do not depend on the image size, so any H x W the networks accept works.

  Args:
    path: checkpoint prefix (e.g. .../model-199160), one of its files, or its folder.
    depth_net: a DepthNet, or None.
    egomotion_net: an EgomotionNet (its seq_length must match the checkpoint's), or None.
    log: where the summary lines go.

  Returns:
    An ImportReport.

  Raises:
    CheckpointImportError (a ValueError): unreadable checkpoint; none of the given networks
      in it; missing, unexpected or mis-shaped variables (all listed in one message);
      seq_length mismatch; a network without vid2depth's layout.
  """
  given = {'depth': depth_net, 'egomotion': egomotion_net}
  given = {network: net for network, net in given.items() if net is not None}
  if not given:
    raise CheckpointImportError('load_into_networks needs a depth_net, an egomotion_net or both')
  contents = inspect_checkpoint(path)
  todo = {network: net for network, net in given.items() if network in contents.networks}
  absent = tuple(network for network in given if network not in todo)
  if not todo:
    raise CheckpointImportError(
        f'{contents.path}: holds only the {" and ".join(contents.networks)} network, not the '
        f'{" or ".join(given)} network asked for')

  expected: Dict[str, Dict[str, Shape]] = {}
  problems: List[str] = []
  slots: List[str] = []
  for network in todo:
    # Without pose/pred and cnv1 seq_length cannot be inferred: list the names for S = 3.
    expected[network] = (expected_depth_variables() if network == 'depth' else
                         expected_egomotion_variables(contents.seq_length or 3))
    missing, unexpected, misshaped, network_slots = _compare(contents, network,
                                                             expected[network])
    slots += network_slots
    if missing or unexpected or misshaped:
      problems.append(f' {network} network ({NETWORK_SCOPES[network]}):')
      problems += _listing('missing', missing)
      problems += _listing('unexpected', unexpected)
      problems += _listing('wrong shape', misshaped)
  if problems:
    expected_all = {name for names in expected.values() for name in names
                    if name[:-len('weights')] + 'BatchNorm/beta' in names}
    hint = ''
    # Biases on a layer that should have batch norm: trained with nets.py's --use_bn=False.
    if any(name.endswith('/biases') and name[:-len('biases')] + 'weights' in expected_all
           for name in contents.shapes):
      hint = ('\n  (biases on every layer and no BatchNorm: a checkpoint trained with '
              '--use_bn=False, which this port does not support)')
    raise CheckpointImportError(
        f'{contents.path} does not match vid2depth\'s checkpoint layout (spec section 3):\n' +
        '\n'.join(problems) + hint)

  targets = {}
  for network, net in todo.items():
    variables = tf1_variable_map(net)  # Builds the network if needed.
    _check_network_layout(network, net, variables, expected[network], contents)
    targets.update(variables)

  reader = _read_checkpoint(contents.path)
  dtypes = reader.get_variable_to_dtype_map()
  not_float = [f'{name}: {dtypes[name].name}' for name in sorted(targets)
               if not dtypes[name].is_floating]
  if not_float:
    raise CheckpointImportError('\n'.join(
        [f'{contents.path}: network variables must be floating point:'] +
        _listing('other dtypes', not_float)))
  num_values = 0
  for name, var in targets.items():
    value = reader.get_tensor(name)
    var.assign(tf.cast(value, var.dtype))
    num_values += int(np.size(value))

  network_scopes = tuple(NETWORK_SCOPES.values())
  ignored = tuple(sorted(slots + [n for n in contents.shapes if not n.startswith(network_scopes)]))
  report = ImportReport(
      checkpoint=contents.path, networks=tuple(todo), absent=absent,
      seq_length=contents.seq_length if 'egomotion' in todo else None,
      global_step=contents.global_step, num_variables=len(targets), num_values=num_values,
      ignored=ignored)
  step = '' if contents.global_step is None else f' (global_step {contents.global_step})'
  seq = '' if report.seq_length is None else f', seq_length {report.seq_length}'
  log(f'imported the {" and ".join(todo)} network{"s" if len(todo) > 1 else ""} from '
      f'{contents.path}{step}: {len(targets)} variables, {num_values:,} values{seq}')
  for network in absent:
    log(f'note: the checkpoint holds no {network} network; ours is left unchanged')
  if ignored:
    shown = ', '.join(ignored[:8]) + (f', ... ({len(ignored)} in all)' if len(ignored) > 8 else '')
    log(f'ignored {len(ignored)} variable{"s" if len(ignored) > 1 else ""} outside the '
        f'networks: {shown}')
  return report


@dataclasses.dataclass(frozen=True)
class ImportResult:
  """What `import_checkpoint` wrote.

  Attributes:
    output_dir: the new checkpoint directory.
    checkpoint_path: our checkpoint's prefix inside it.
    config_path: its config.json.
    savedmodel_dir: the SavedModel (None if not asked for).
    batch_norm: the batch-norm mode recorded in the config ('batch_stats' or 'inference').
    report: what was read from the original checkpoint.
  """
  output_dir: str
  checkpoint_path: str
  config_path: str
  savedmodel_dir: Optional[str]
  batch_norm: str
  report: ImportReport


_BATCH_NORM_EXPLAINED = {
    'batch_stats': ('batch_stats: batch norm normalises with the statistics of each input '
                    'batch, as vid2depth\'s own inference did (a depth map then depends on the '
                    'other images in its batch; use batches of several frames)'),
    'inference': ('inference: batch norm uses the checkpoint\'s moving averages, which the '
                  'original never used at test time (results may differ from the published '
                  'ones)'),
}


def import_checkpoint(path: str, output_dir: str, img_height: int, img_width: int,
                      seq_length: Optional[int] = None,
                      export_savedmodel: bool = config_lib.ImportConfig.savedmodel,
                      batch_norm: str = config_lib.ImportConfig.batch_norm,
                      networks: str = config_lib.ImportConfig.networks,
                      legacy_mode: bool = config_lib.ModelConfig.legacy_mode,
                      log: LogFn = print) -> ImportResult:
  """Converts an original vid2depth checkpoint into one of ours (plus config.json).

  Writes <output_dir>/model-<global_step> (a tf.train.Checkpoint of the model and the step
  counter; restore it with checkpoints.load_trained_model, or fine-tune from it with
  --pretrained_ckpt=<output_dir>), config.json (image size, seq_length, legacy_mode and the
  batch-norm mode under export.batch_norm), import_report.json (provenance), and with
  export_savedmodel a SavedModel in <output_dir>/savedmodel.

  Args:
    path: the TF1 checkpoint prefix, one of its files, or its folder.
    output_dir: created if needed; must not hold a checkpoint yet.
    img_height: H of the imported model (any multiple of 16; vid2depth used 128).
    img_width: W (any multiple of 16; vid2depth used 416).
    seq_length: S; None (or 0) infers it from the checkpoint's pose net (3 without one).
    export_savedmodel: also write the SavedModel.
    batch_norm: 'batch_stats' (default for imports, the original's test-time behaviour) or
      'inference'; recorded in the config and used by the SavedModel.
    networks: 'both', 'depth' or 'egomotion'; the checkpoint must hold the ones asked for. A
      network not imported keeps its random initialisation (and the log says so).
    legacy_mode: whether the checkpoint was trained with --legacy_mode (the weights do not tell).
    log: where progress lines go.

  Returns:
    An ImportResult.

  Raises:
    CheckpointImportError: bad checkpoint, networks or output directory.
    config.ConfigError: bad image size, seq_length or mode (both are ValueErrors).
  """
  # Validates the choices and the size with the config's own checks and messages.
  options = config_lib.ImportConfig(checkpoint=path, output_dir=output_dir,
                                    img_height=img_height, img_width=img_width,
                                    seq_length=seq_length or 0, networks=networks,
                                    batch_norm=batch_norm, savedmodel=export_savedmodel)
  if not output_dir:
    raise CheckpointImportError('no output directory given (--output_dir)')
  contents = inspect_checkpoint(path)
  wanted = ('depth', 'egomotion') if networks == 'both' else (networks,)
  lacking = [network for network in wanted if network not in contents.networks]
  if lacking:
    only = contents.networks[0]
    raise CheckpointImportError(
        f'{contents.path} holds no {" or ".join(lacking)} network (only the {only} one); '
        f'use --networks={only}')
  if 'egomotion' in wanted:
    if options.seq_length and options.seq_length != contents.seq_length:
      raise CheckpointImportError(
          f'--seq_length={options.seq_length}, but {contents.path} holds an ego-motion net for '
          f'seq_length={contents.seq_length} (pose/pred/weights '
          f'{list(contents.shapes[EGOMOTION_SCOPE + "pose/pred/weights"])}); pass '
          f'--seq_length={contents.seq_length} or 0 to infer it')
    seq = contents.seq_length
  else:
    seq = options.seq_length or config_lib.DataConfig.seq_length
  existing = tf.train.latest_checkpoint(output_dir) if os.path.isdir(output_dir) else None
  if existing:
    raise CheckpointImportError(f'{output_dir} already holds a checkpoint ({existing}); '
                                'import into an empty --output_dir')
  savedmodel = os.path.join(output_dir, SAVEDMODEL_SUBDIR)
  if export_savedmodel and os.path.isdir(savedmodel) and os.listdir(savedmodel):
    raise CheckpointImportError(f'{savedmodel} is not empty; import into an empty --output_dir')

  experiment = config_lib.ExperimentConfig(
      data=config_lib.DataConfig(img_height=img_height, img_width=img_width, seq_length=seq),
      model=config_lib.ModelConfig(legacy_mode=legacy_mode),
      train=config_lib.TrainConfig(checkpoint_dir=output_dir),
      export=config_lib.ExportConfig(batch_norm=batch_norm))
  log(f'batch norm mode of the imported model: {_BATCH_NORM_EXPLAINED[batch_norm]}')

  model = checkpoints.build_model(experiment)
  report = load_into_networks(
      contents.path, depth_net=model.depth_net if 'depth' in wanted else None,
      egomotion_net=model.egomotion_net if 'egomotion' in wanted else None, log=log)
  for network in ('depth', 'egomotion'):
    if network not in wanted:
      log(f'warning: the {network} network was NOT imported (--networks={networks}); it keeps '
          'its random initialisation in the written checkpoint')

  os.makedirs(output_dir, exist_ok=True)
  step = tf.Variable(contents.global_step or 0, dtype=tf.int64, trainable=False,
                     name='global_step')
  # Model and step only: the original saved no optimizer state either. train.py fine-tunes
  # from here with --pretrained_ckpt=<output_dir> (fresh Adam moments, as vid2depth's resume).
  checkpoint = tf.train.Checkpoint(model=model, step=step, **{
      checkpoints.CONFIG_ATTRIBUTE: checkpoints.config_variable(experiment)})
  manager = tf.train.CheckpointManager(checkpoint, output_dir, max_to_keep=1,
                                       checkpoint_name='model')
  checkpoint_path = manager.save(checkpoint_number=int(step.numpy()))
  config_path = config_lib.save_config(experiment, output_dir)
  provenance = {'source_checkpoint': os.path.abspath(contents.path),
                'imported_networks': list(report.networks),
                'not_imported_networks': [n for n in ('depth', 'egomotion') if n not in wanted],
                'batch_norm': batch_norm, 'legacy_mode': legacy_mode,
                'report': report.to_dict()}
  with open(os.path.join(output_dir, REPORT_FILENAME), 'w') as f:
    json.dump(provenance, f, indent=2, sort_keys=True)
  log(f'wrote {checkpoint_path} and {config_path} ({img_width}x{img_height}, seq_length {seq}, '
      f'batch_norm={batch_norm})')

  savedmodel_dir = None
  if export_savedmodel:
    savedmodel_dir = _export_savedmodel(model, experiment, output_dir, log)
  return ImportResult(output_dir=output_dir, checkpoint_path=checkpoint_path,
                      config_path=config_path, savedmodel_dir=savedmodel_dir,
                      batch_norm=batch_norm, report=report)


def _export_savedmodel(model, experiment: config_lib.ExperimentConfig, output_dir: str,
                       log: LogFn) -> str:
  """Exports the imported model through export_lib into <output_dir>/savedmodel."""
  later = (f'export it later with vid2depth_indoor/export.py --checkpoint_dir={output_dir} '
           f'--export_dir=<dir> --batch_norm={experiment.export.batch_norm}')
  export_dir = os.path.join(output_dir, SAVEDMODEL_SUBDIR)
  try:
    export_lib.export_saved_model(model, experiment, export_dir,
                                  batch_norm=experiment.export.batch_norm)
  except export_lib.ExportError as e:
    raise CheckpointImportError(f'the checkpoint was written to {output_dir}, but the '
                                f'SavedModel failed ({e}); {later}') from e
  log(f'wrote SavedModel {export_dir} (batch_norm={experiment.export.batch_norm})')
  return export_dir
