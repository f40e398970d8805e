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

Two ways to compute the same function (``precision``, docs/choices/speed.md has the timings):
    "fp32"  the layers above as written: contiguous NCHW, float32 throughout (the reference).
    "bf16"  the fast path: channels-last tensors, max-pool *before* ReLU (ReLU is monotone, so
            relu(maxpool(x)) == maxpool(relu(x))), both in one fused pass (with AMX-BF16 the
            first conv too), the first conv's weight gradient taken over row-unfolded pixels
            (agent/fused.py: small C++ kernels, plain operators with the same numbers where
            they cannot be built), and on the CPU
            bf16 autocast (oneDNN runs the convolutions on the AMX / AVX-512-bf16 units); weights
            stay float32 masters, Q-values come out as float32. On a GPU it is the same layout
            and pool order in float32 (no autocast: the GPU is fast enough without it).
"""

from __future__ import annotations

import torch
from torch import nn

from dqnrobot.agent.fused import first_layer, pool_relu, second_layer
from dqnrobot.errors import DqnRobotError

#: Side of the square convolution filters (§4.3: "8x8 weight filters").
KERNEL = 8
#: Filters in each convolution layer (§4.3: 32 in both).
FILTERS = 32
#: Nodes of the hidden fully connected layer (§4.3: 256).
HIDDEN = 256
#: Pixels 0..255 -> [0, 1].
_SCALE = 1.0 / 255.0
_CL = torch.channels_last
#: The ways ``QNetwork`` can compute its function (see the module docstring).
PRECISIONS = ("fp32", "bf16")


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
        precision: ``"fp32"`` (reference) or ``"bf16"`` (fast path); the parameters, their names
            and the function are the same for both, so state dicts move freely between them.

    ``forward`` takes ``(B, in_frames, height, width)`` uint8 pixels or floats on the same 0..255
    scale and divides by 255 itself, so callers (the replay memory, the loop) keep states as
    compact uint8 and never have to remember the scaling.
    """

    def __init__(
        self,
        num_actions: int = 4,
        in_frames: int = 2,
        height: int = 30,
        width: int = 50,
        precision: str = "fp32",
    ) -> None:
        super().__init__()
        if precision not in PRECISIONS:
            raise DqnRobotError(f"precision = {precision!r}; choose one of {', '.join(PRECISIONS)}")
        self.precision = precision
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
        if precision == "bf16":
            # oneDNN's convolutions and CPU max-pool are several times faster on NHWC tensors;
            # ``Module.to(device)`` keeps this layout.
            self.to(memory_format=torch.channels_last)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """Q-values ``(B, num_actions)`` of a batch of states ``(B, in_frames, height, width)``."""
        if x.dim() != 4 or tuple(x.shape[1:]) != self.input_shape:
            raise DqnRobotError(
                f"QNetwork expects (B, {', '.join(map(str, self.input_shape))}), "
                f"got {tuple(x.shape)}"
            )
        if self.precision == "bf16":
            return self._fast_forward(x)
        # Scale inside the network so uint8 and float callers see the same function; the dtype
        # follows the first conv's weights (fp32 here, whatever a faster path casts them to).
        x = x.to(self.features[0].weight.dtype) / 255.0
        return self.head(self.features(x))

    def _fast_forward(self, x: torch.Tensor) -> torch.Tensor:
        """The same function as the reference layers, computed the fast way (module docstring)."""
        conv1, _, _, conv2, _, _, _ = self.features
        cpu = x.device.type == "cpu"
        with torch.autocast("cpu", dtype=torch.bfloat16, enabled=cpu):
            if cpu:
                # The casts autocast would make, spelled out: the kernels take bf16 weights.
                # first_layer scales the pixels itself (uint8 0..255 is exact in bf16; one
                # multiply by 1/255 then rounds once).
                w, b = conv1.weight.to(torch.bfloat16), conv1.bias.to(torch.bfloat16)
                x = first_layer(x, w, b, _SCALE)
                w, b = conv2.weight.to(torch.bfloat16), conv2.bias.to(torch.bfloat16)
                x = second_layer(x, w, b)
            else:
                x = (x.to(conv1.weight.dtype) * _SCALE).contiguous(memory_format=_CL)
                x = pool_relu(conv2(pool_relu(conv1(x))))
            # flatten(1) of an NHWC tensor copies into NCHW order: the same 448 features, in the
            # same order, as the reference, so fc weights mean the same in both paths.
            q = self.head(x.flatten(1))
        return q.float()
