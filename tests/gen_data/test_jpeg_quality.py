"""gen_data --jpeg_quality: the strips' JPEG quality (75, PIL's default, is the original's)."""

import io

import numpy as np
import pytest
from PIL import Image

from tests.gen_data import fakes
from vid2depth_indoor import config as config_lib
from vid2depth_indoor.data import format as data_format


def _pil_jpeg(strip, **options):
  buf = io.BytesIO()
  Image.fromarray(strip).save(buf, format='JPEG', **options)
  return buf.getvalue()


def _textured_strip(width=96, height=32):
  rng = np.random.default_rng(3)
  return rng.integers(0, 256, (height, width, 3), dtype=np.uint8)


def test_the_default_writes_the_bytes_of_pils_default_as_the_original(tmp_path):
  strip = _textured_strip()
  jpg, _ = data_format.write_snippet(str(tmp_path), 'seq', '1.0', strip, np.eye(3))
  with open(jpg, 'rb') as f:
    assert f.read() == _pil_jpeg(strip)  # scipy.misc.imsave: PIL with no options


@pytest.mark.parametrize('quality', [30, 95])
def test_a_quality_writes_pils_bytes_at_that_quality(tmp_path, quality):
  strip = _textured_strip()
  jpg, _ = data_format.write_snippet(str(tmp_path), 'seq', '1.0', strip, np.eye(3),
                                     quality=quality)
  with open(jpg, 'rb') as f:
    assert f.read() == _pil_jpeg(strip, quality=quality)


def test_gen_data_writes_its_strips_at_the_quality_asked(tmp_path):
  seq = fakes.write_sequence(tmp_path / 'seq', 12)
  names = fakes.stamps(seq)
  written = {}
  for quality in (75, 95):
    out = tmp_path / f'q{quality}'
    # The fake frames are at the output size and unrectified: the strip is the frames as they are.
    fakes.generate(seq, out, jpeg_quality=quality, img_width=64, img_height=48)
    name = fakes.read_lines(out / 'train.txt')[0].split()[1]
    index = names.index(name)
    strip = np.concatenate([fakes.frame_image(i) for i in (index - 5, index, index + 5)], axis=1)
    written[quality] = (out / 'seq' / f'{name}.jpg').read_bytes()
    assert written[quality] == _pil_jpeg(strip, quality=quality)
  assert written[75] != written[95]


@pytest.mark.parametrize('quality', [0, 101, -5])
def test_a_quality_outside_1_to_100_is_a_one_line_error(quality):
  with pytest.raises(config_lib.ConfigError, match=f'jpeg_quality={quality} must be in 1..100'):
    config_lib.GenDataConfig(jpeg_quality=quality)
