"""vid2depth_indoor: unsupervised monocular depth for indoor video (a TF2/Keras port of vid2depth)."""

__version__ = "0.1.0"
