"""vid2depth's two networks in Keras 3: the depth tower (disp_net) and the pose tower.

Networks take plain arguments (no configs). `tf1_variable_map(net)` names every variable the way
vid2depth's TF1 checkpoints do, for the checkpoint importer.
"""

from typing import Dict, Union

import keras

from vid2depth_indoor.networks.depth_net import DepthNet
from vid2depth_indoor.networks.egomotion_net import EgomotionNet

__all__ = ['DepthNet', 'EgomotionNet', 'tf1_variable_map']


def tf1_variable_map(net: Union[DepthNet, EgomotionNet]) -> Dict[str, keras.Variable]:
  """{TF1 checkpoint variable name: keras variable} for either network (built if needed).

  Names are spec section 3's: 'depth_prediction/depth_net/<layer>/weights',
  '.../<layer>/BatchNorm/{beta,moving_mean,moving_variance}', heads '.../disp<k>/{weights,biases}';
  'pose_exp_net/cnv1/weights', ..., 'pose_exp_net/pose/cnv7/...', 'pose_exp_net/pose/pred/
  {weights,biases}'. Shapes equal the TF1 ones (copy without transposing).

  Raises:
    TypeError: for anything but a DepthNet or EgomotionNet.
  """
  if not isinstance(net, (DepthNet, EgomotionNet)):
    raise TypeError(f'tf1_variable_map expects a DepthNet or EgomotionNet, got {type(net)}')
  return net.tf1_variable_map()
