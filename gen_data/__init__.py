"""gen_data: turns TUM RGB-D sequences, videos and synthetic scenes into vid2depth training data.

Imports no TensorFlow (it forks workers); shares vid2depth_indoor/data/format.py with the reader.
"""
