"""Entry checks shared by the geometry and loss functions: dtypes and shapes, with clear errors.

Shapes are checked with tf.debugging.assert_shapes, which raises at trace time when the static
shapes disagree and adds a runtime assertion only for dimensions that are unknown (the batch
size of a SavedModel signature, say).
"""

from typing import Iterable, Sequence, Tuple, Union

import tensorflow as tf

FLOAT_DTYPES = (tf.float32, tf.float64)
_HALF_DTYPES = (tf.bfloat16, tf.float16)

ShapeSpec = Sequence[Union[int, str]]


class GeometryInputError(TypeError):
  """A geometry or loss input has the wrong dtype (the message names it and the fix)."""


def check_float(name: str, tensor: tf.Tensor,
                allowed: Tuple[tf.dtypes.DType, ...] = FLOAT_DTYPES) -> tf.Tensor:
  """Converts `tensor` to a tensor and refuses any dtype outside `allowed`.

  Half precision is refused with the reason: under a mixed_bfloat16 policy only the networks
  compute in bfloat16 (their outputs are float32); bfloat16 has 8 significant bits, so a pixel
  coordinate near 300 would be resolved only to 2 px.

  Args:
    name: the argument's name, for the message.
    tensor: anything tf.convert_to_tensor accepts.
    allowed: accepted dtypes (float32 and float64 by default; float64 serves gradient checks).

  Returns:
    The tensor.

  Raises:
    GeometryInputError: on any other dtype.
  """
  tensor = tf.convert_to_tensor(tensor)
  if tensor.dtype in allowed:
    return tensor
  wanted = ' or '.join(d.name for d in allowed)
  if tensor.dtype in _HALF_DTYPES:
    raise GeometryInputError(
        f'{name} is {tensor.dtype.name}, but geometry and losses need {wanted}: under '
        'mixed_bfloat16 only the networks run in bfloat16 (bfloat16 resolves pixel coordinates '
        'near 300 only to 2 px); cast it first, e.g. tf.cast(x, tf.float32)')
  raise GeometryInputError(f'{name} is {tensor.dtype.name}, expected {wanted}')


def check_same_dtype(function: str, tensors: Iterable[Tuple[str, tf.Tensor]]) -> None:
  """Raises GeometryInputError unless every named tensor has the first one's dtype."""
  tensors = list(tensors)
  first_name, first = tensors[0]
  for name, tensor in tensors[1:]:
    if tensor.dtype != first.dtype:
      raise GeometryInputError(f'{function}: {name} is {tensor.dtype.name} but {first_name} is '
                               f'{first.dtype.name}; pass both in the same precision')


def _format_spec(spec: ShapeSpec) -> str:
  return '[' + ', '.join('...' if d == '*' else str(d) for d in spec) + ']'


def _check_static(function: str, name: str, tensor: tf.Tensor, spec: ShapeSpec) -> None:
  """Rank and fixed sizes against the static shape, naming the offending argument."""
  shape = tensor.shape
  if shape.rank is None:
    return
  dims = list(spec)
  if dims and dims[0] == '*':
    dims = dims[1:]
    if shape.rank < len(dims):
      raise ValueError(f'{function}: {name} must have shape {_format_spec(spec)}, got {shape}')
    actual = shape.as_list()[shape.rank - len(dims):]
  else:
    if shape.rank != len(dims):
      raise ValueError(f'{function}: {name} must have shape {_format_spec(spec)}, got {shape}')
    actual = shape.as_list()
  for want, have in zip(dims, actual):
    if isinstance(want, int) and have is not None and want != have:
      raise ValueError(f'{function}: {name} must have shape {_format_spec(spec)}, got {shape}')


def check_shapes(function: str, shapes: Sequence[tuple]) -> None:
  """Shape checks at entry, naming the argument: static first, then tf.debugging.assert_shapes.

  Args:
    function: the public function's name, for the message.
    shapes: (name, tensor, spec) triples (or (tensor, spec) pairs); a spec names each dimension
      with an int (fixed), a letter (B, H, W, C, N...: equal wherever the same letter appears)
      or '.' (any), and may start with '*' (any leading dimensions).

  Raises:
    ValueError: a rank or size is wrong, or letter-named sizes disagree (at trace time when the
      shapes are static; unknown sizes are asserted when the graph runs).
  """
  entries = []
  for index, item in enumerate(shapes):
    if len(item) == 3:
      name, tensor, spec = item
    else:
      tensor, spec = item
      name = f'argument {index}'
    if not tf.is_tensor(tensor):
      tensor = tf.convert_to_tensor(tensor)
    _check_static(function, name, tensor, spec)
    entries.append((name, tensor, spec))
  expected = ', '.join(f'{name} {_format_spec(spec)}' for name, _, spec in entries)
  if _check_letters_statically(entries, function, expected):
    return
  # Some size is unknown until the graph runs (a SavedModel's batch size, say): assert then.
  tf.debugging.assert_shapes([(tensor, spec) for _, tensor, spec in entries],
                             message=f'{function}: expected {expected}. ')


def _check_letters_statically(entries, function: str, expected: str) -> bool:
  """Checks letter-named sizes in Python; False if an unknown size needs a runtime check.

  With static shapes (training graphs) this avoids tf.debugging.assert_shapes, whose Python
  bookkeeping and no-op/constant nodes made tracing the loss several times slower.
  """
  bound = {}
  for name, tensor, spec in entries:
    shape = tensor.shape
    if shape.rank is None:
      return False
    dims = list(spec)
    actual = shape.as_list()
    if dims and dims[0] == '*':
      dims = dims[1:]
      actual = actual[len(actual) - len(dims):]
    for want, have in zip(dims, actual):
      if isinstance(want, int) or want in ('.', None):
        continue
      if have is None:
        return False
      if bound.setdefault(want, (have, name))[0] != have:
        other = bound[want][1]
        raise ValueError(f'{function}: size {want} of {name} is {have} but {bound[want][0]} in '
                         f'{other}; expected {expected}')
  return True
