"""Issue 12, images: one colour-image reader for every program, and damaged files named.

Expected pixels are built by hand with numpy: 16-bit grey keeps its top 8 bits (v >> 8, the
rule gen_data has always applied: 65535 -> 255, 32768 -> 128), alpha is dropped, a palette
gives its colours. The damaged JPEGs keep their header and end marker (they pass the cheap
check_image_file) and are broken in the middle of their entropy-coded data.
"""

import os
import shutil

import numpy as np
import pytest
from PIL import Image
import tensorflow as tf

from tests.test_elwf_inference import run_program
from tests.test_ensemble import member_dirs  # pylint: disable=unused-import
from tests.test_train import make_experiment
from vid2depth_indoor import config as config_lib
from vid2depth_indoor import tflite_export
from vid2depth_indoor import train_lib
from vid2depth_indoor.data import format as data_format
from vid2depth_indoor.data import reader
from vid2depth_indoor.evaluation import rgbd

HEIGHT, WIDTH = 32, 64


def damage_middle(path, seed=0):
  """Overwrites the middle third of a JPEG's scan data with seeded garbage; the headers (up to
  and with the start-of-scan segment) and the end marker stay intact. The file is replaced
  atomically, so a concurrent reader sees the old or the damaged file, never half of it."""
  data = bytearray(path.read_bytes())
  sos = data.find(b'\xff\xda')
  first = sos + 2 + int.from_bytes(data[sos + 2:sos + 4], 'big')  # Entropy-coded data from here.
  third = (len(data) - 2 - first) // 3
  start, stop = first + third, first + 2 * third
  data[start:stop] = np.random.default_rng(seed).integers(0, 256, stop - start,
                                                          dtype=np.uint8).tobytes()
  temp = path.with_name(path.name + '.tmp')
  temp.write_bytes(bytes(data))
  os.replace(temp, path)
  assert data_format.check_image_file(str(path)) is None  # The cheap check sees nothing.


def mode_samples(folder):
  """{name: (file, expected uint8 [H, W, 3], exact)} for one file per mode, made by hand."""
  rng = np.random.default_rng(0)
  rgb = rng.integers(0, 256, (HEIGHT, WIDTH, 3), dtype=np.uint8)
  grey8 = rng.integers(0, 256, (HEIGHT, WIDTH), dtype=np.uint8)
  grey16 = rng.integers(0, 65536, (HEIGHT, WIDTH), dtype=np.uint16)
  grey16[0, :4] = [65535, 32768, 32767, 255]
  alpha = rng.integers(0, 256, (HEIGHT, WIDTH, 1), dtype=np.uint8)
  palette = np.array([[255, 0, 0], [0, 128, 255], [10, 20, 30], [250, 250, 0]], np.uint8)
  index = rng.integers(0, 4, (HEIGHT, WIDTH), dtype=np.uint8)
  samples = {}

  def add(name, image, expected, exact=True, fmt='PNG'):
    path = folder / f'{name}.{"jpg" if fmt == "JPEG" else "png"}'
    image.save(path, format=fmt)
    samples[name] = (path, expected, exact)

  add('grey8', Image.fromarray(grey8, 'L'), np.repeat(grey8[..., None], 3, axis=2))
  grey16_image = Image.fromarray(grey16)
  assert grey16_image.mode == 'I;16'
  expected16 = (grey16 // 256).astype(np.uint8)
  assert list(expected16[0, :4]) == [255, 128, 127, 0]
  add('grey16', grey16_image, np.repeat(expected16[..., None], 3, axis=2))
  add('rgb', Image.fromarray(rgb, 'RGB'), rgb)
  add('rgba', Image.fromarray(np.concatenate([rgb, alpha], axis=2), 'RGBA'), rgb)
  pal = Image.fromarray(index, 'P')
  pal.putpalette(palette.ravel().tolist())
  add('palette', pal, palette[index])
  flat = np.zeros((HEIGHT, WIDTH, 3), np.uint8) + np.array([200, 100, 50], np.uint8)
  add('jpeg', Image.fromarray(flat), flat, exact=False, fmt='JPEG')
  return samples


def check(name, got, expected, exact):
  assert got.dtype == np.uint8 and got.shape == (HEIGHT, WIDTH, 3), name
  if exact:
    np.testing.assert_array_equal(got, expected, err_msg=name)
  else:  # JPEG is lossy: a flat colour comes back within a few levels.
    assert np.abs(got.astype(int) - expected).max() <= 3, name


def test_gen_data_reader_converts_every_mode_and_names_damaged_files(tmp_path):
  for name, (path, expected, exact) in mode_samples(tmp_path).items():
    check(name, data_format.read_image(str(path)), expected, exact)
  strip = tmp_path / 'damaged.jpg'
  Image.fromarray(np.random.default_rng(1).integers(0, 256, (96, 160, 3), np.uint8)).save(strip)
  damage_middle(strip)
  # OpenCV, gen_data's decoder before, returned this file as a partly garbled image.
  with pytest.raises(data_format.FormatError, match='damaged.jpg'):
    data_format.read_image(str(strip))
  (tmp_path / 'junk.png').write_bytes(b'not an image')
  with pytest.raises(data_format.FormatError, match='junk.png'):
    data_format.read_image(str(tmp_path / 'junk.png'))


def test_evaluation_frames_read_like_gen_data(tmp_path):
  # evaluate.py, validation and the figures read colour through EvalFrame.load_rgb.
  for name, (path, expected, exact) in mode_samples(tmp_path).items():
    frame = rgbd.EvalFrame(timestamp='0', rgb_path=str(path), depth_path=None)
    check(name, frame.load_rgb(), expected, exact)


def test_tflite_calibration_frames_read_like_gen_data(tmp_path):
  # export.py --representative_data (a folder, frames already at model size: no resize).
  samples = mode_samples(tmp_path)
  frames = tflite_export.representative_frames(str(tmp_path), WIDTH, HEIGHT, max_frames=0)
  for (name, (_, expected, exact)), got in zip(sorted(samples.items(), key=lambda s: s[1][0]),
                                               frames):
    check(name, got, expected, exact)


def test_elwf_on_16bit_grey_png_matches_the_8bit_picture(member_dirs, tmp_path):
  # The fake members' depth follows the red channel: a white input would give another depth.
  grey8 = np.random.default_rng(2).integers(0, 256, (HEIGHT, WIDTH), dtype=np.uint8)
  folder = tmp_path / 'images'
  folder.mkdir()
  Image.fromarray(grey8, 'L').save(folder / 'grey8.png')
  Image.fromarray(grey8.astype(np.uint16) * 257).save(folder / 'grey16.png')  # v -> v*257
  Image.fromarray(np.full((HEIGHT, WIDTH), 255, np.uint8), 'L').save(folder / 'white.png')
  out = tmp_path / 'out'
  result = run_program(f'--model_dirs={",".join(member_dirs)}', f'--input={folder}',
                       f'--output_dir={out}', '--filter=none', '--batch_size=3')
  assert result.returncode == 0, result.stderr[-3000:]
  depth8, depth16, white = (np.load(out / f'{n}.npy') for n in ('grey8', 'grey16', 'white'))
  np.testing.assert_allclose(depth16, depth8, rtol=1e-6)
  assert np.abs(depth16 - white).max() > 1e-3


def copy_data(synthetic_data_dir, tmp_path):
  data = tmp_path / 'data'
  shutil.copytree(synthetic_data_dir, data)
  strips = sorted(data.glob('*/*.jpg'))
  assert strips
  return data, strips


def test_prescan_names_a_strip_damaged_in_the_middle(synthetic_data_dir, tmp_path):
  data, strips = copy_data(synthetic_data_dir, tmp_path)
  damage_middle(strips[4])
  config = config_lib.DataConfig(data_dir=str(data), img_height=32, img_width=64, batch_size=2)
  with pytest.raises(reader.DataError) as info:
    reader.make_dataset(config)
  message = str(info.value)
  assert str(strips[4]) in message and 'does not decode' in message and '\n' not in message


@pytest.mark.slow  # Four or five training steps of the full-size networks at 64x32.
def test_training_names_a_strip_damaged_mid_run_after_saving_a_checkpoint(synthetic_data_dir,
                                                                          tmp_path):
  data, strips = copy_data(synthetic_data_dir, tmp_path)
  experiment = make_experiment(data, tmp_path / 'run', train_steps=40, save_freq=1000)
  # A small read-ahead, so the damage is met a few steps after it is done.
  experiment = config_lib.replace(experiment, data=config_lib.replace(
      experiment.data, shuffle_buffer=2, num_parallel_calls=1))

  def log(line):
    if line.startswith('step 1/'):  # The pre-scan passed; now every strip gets damaged.
      for i, strip in enumerate(strips):
        damage_middle(strip, seed=i)

  with pytest.raises(train_lib.TrainingError) as info:
    train_lib.train(experiment, log=log)
  message = str(info.value)
  saved = tf.train.latest_checkpoint(str(tmp_path / 'run'))
  assert saved is not None and f'saved checkpoint {saved} ' in message
  step = int(saved.rsplit('-', 1)[1])
  assert 1 <= step < 40 and f'step {step + 1}: reading training data failed' in message
  assert any(str(s) in message for s in strips) and 'does not decode' in message
  assert '\n' not in message
