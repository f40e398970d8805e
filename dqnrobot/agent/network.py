"""The Q-network of §4.3: two gray 30x50 frames in, one Q-value per action out.

    input (B, 2, 30, 50)  uint8 0..255 (or float already on the same 0..255 scale)
    /255                  -> float in [0, 1]
    conv 32@8x8, stride 1, no padding   -> (B, 32, 23, 43)   ReLU
    max-pool 2x2, stride 2              -> (B, 32, 11, 21)
    conv 32@8x8, stride 1, no padding   -> (B, 32, 4, 14)    ReLU
    max-pool 2x2, stride 2              -> (B, 32, 2, 7)
    flatten                             -> (B, 448)
    fully connected 256                 -> (B, 256)          ReLU
    fully connected num_actions         -> (B, 4)            (no activation: Q-values are unbounded)

The paper gives the filter counts and sizes, the pooling and the 256 hidden units but not the
padding, stride or input scaling; docs/choices/agent.md records what we chose and why.

How the CPU computes this function fast, with the same numbers, is the engine's business
(agent/engine/); this module is the function.
"""

from __future__ import annotations

from typing import cast

import torch
from torch import nn

from dqnrobot.actions import NUM_ACTIONS
from dqnrobot.errors import DqnRobotError

#: Side of the square convolution filters (§4.3: "8x8 weight filters").
KERNEL = 8
#: Filters in each convolution layer (§4.3: 32 in both).
FILTERS = 32
#: Nodes of the hidden fully connected layer (§4.3: 256).
HIDDEN = 256


def _after_conv_pool(size: int) -> int:
    """Spatial size after one 'valid' 8x8 convolution and one 2x2 max-pool (floor)."""
    conv = size - KERNEL + 1
    if conv < 2:
        raise DqnRobotError(f"an input side of {size} px is too small for 8x8 conv + 2x2 pool")
    return conv // 2


class QNetwork(nn.Module):
    """Convolutional Q-network of Sasaki, Horiuchi & Kato (2017) §4.3.

    Args:
        num_actions: number of discrete actions, one output each (paper: 4).
        in_frames: stacked gray frames per state, the input channels (paper: 2, {phi_t, phi_t-1}).
        height: frame height in pixels (paper: 30).
        width: frame width in pixels (paper: 50).

    ``forward`` takes ``(B, in_frames, height, width)`` uint8 pixels or floats on the same 0..255
    scale and divides by 255 itself, so callers (the replay memory, the loop) keep states as
    compact uint8 and never have to remember the scaling.
    """

    def __init__(
        self,
        num_actions: int = NUM_ACTIONS,
        in_frames: int = 2,
        height: int = 30,
        width: int = 50,
    ) -> None:
        super().__init__()
        if num_actions < 1 or in_frames < 1:
            raise DqnRobotError(
                f"num_actions and in_frames must be >= 1, got {num_actions}, {in_frames}"
            )
        self.num_actions = num_actions
        self.input_shape = (in_frames, height, width)
        h = _after_conv_pool(_after_conv_pool(height))
        w = _after_conv_pool(_after_conv_pool(width))
        if h < 1 or w < 1:
            raise DqnRobotError(f"input {height}x{width} leaves no pixels after the second pool")
        self.flat_features = FILTERS * h * w  # 32 * 2 * 7 = 448 for 30x50
        self.features = nn.Sequential(
            nn.Conv2d(in_frames, FILTERS, KERNEL),
            nn.ReLU(),
            nn.MaxPool2d(2),
            nn.Conv2d(FILTERS, FILTERS, KERNEL),
            nn.ReLU(),
            nn.MaxPool2d(2),
            nn.Flatten(),
        )
        self.head = nn.Sequential(
            nn.Linear(self.flat_features, HIDDEN),
            nn.ReLU(),
            nn.Linear(HIDDEN, num_actions),
        )

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """Q-values ``(B, num_actions)`` of a batch of states ``(B, in_frames, height, width)``."""
        if x.dim() != 4 or tuple(x.shape[1:]) != self.input_shape:
            raise DqnRobotError(
                f"QNetwork expects (B, {', '.join(map(str, self.input_shape))}), "
                f"got {tuple(x.shape)}"
            )
        # Scale inside the network so uint8 and float callers see the same function.
        x = x.to(cast(nn.Conv2d, self.features[0]).weight.dtype) / 255.0
        return self.head(self.features(x))
