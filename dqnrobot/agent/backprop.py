"""The CPU fast path's minibatch gradient written out: QNetwork's bf16 forward and its backward,
operator for operator what autograd runs for that forward, but without autograd.

Why: for this small network autograd's own work (recording ~25 graph nodes, casting eight fp32
weights to bf16 on every forward and their gradients back, accumulating into ``.grad``) was about
an eighth of an update, ~0.6 of ~4.9 ms (docs/choices/speed.md). The arithmetic is unchanged:
each gradient below is the formula autograd applies to that operator (torch's derivatives.yaml),
called with the same arguments in the same memory layouts, so every number is the same bits
(tests/test_backprop.py trains a learner each way, side by side). The fully connected layers'
products are AMX kernels with oneDNN's bits too (kernels/linear_amx.cpp), as the convolutions'
already were; together with them the update went from ~3.9 to ~3.3 ms and a greedy action from
~0.32 to ~0.07 ms (A/B in one process).

    forward (bf16, channels-last)              backward, in reverse
    h1 = pool_relu(conv1(pixels / 255))        gw1, gb1 = first_layer_wgrad(pixels, gh1, argmax1)
    h2 = pool_relu(conv2(h1))                  gh1 = conv2 input grad(gc2); gw2, gb2 = its weight
                                               grads(h1, gc2); gc2 = pool_relu_bwd(gh2, argmax2)
    x3 = flatten(h2)                           gh2 = gx3 viewed as h2
    h3 = relu(x3 @ w3.T + b3)                  gz3 = threshold_backward(gh3, h3); gw3 = gz3.T @ x3;
                                               gb3 = gz3 summed over the batch; gx3 = gz3 @ w3
    q  = h3 @ w4.T + b4, then to fp32          gq = grad of q cast to bf16; gw4 = gq.T @ h3;
                                               gb4 = gq summed; gh3 = gq @ w4

The weights come in as bf16 (``FlatParameters.bf16``: the same values autocast's casts give) and
the gradients go out as bf16, the dtype autograd hands to the casts' backward, which then only
widens them to fp32. It runs where the first and second layers have their AMX kernels
(``fused.amx_available``); elsewhere the learner takes autograd. ``DQNROBOT_BACKPROP=0`` switches
it off.
"""

from __future__ import annotations

import os
from dataclasses import dataclass

import torch
from torch import nn

from dqnrobot.agent import fused

#: False: the learner always takes autograd (``DQNROBOT_BACKPROP=0``; tests switch it to compare).
ENABLED = os.environ.get("DQNROBOT_BACKPROP", "1") != "0"
#: The network geometry the kernels are written for (the paper's).
_INPUT = (2, 30, 50)
#: ``torch.nn.functional``'s reduction codes, as ATen's loss backward functions take them.
_MEAN = 1


def available(net: nn.Module) -> bool:
    """True when ``net`` (a QNetwork) can be trained through this module here: the bf16 fast path
    on the CPU, the paper's geometry, and the AMX kernels built and allowed."""
    params = list(net.parameters())
    return (
        ENABLED
        and getattr(net, "precision", None) == "bf16"
        and getattr(net, "input_shape", None) == _INPUT
        and len(params) == 8
        and params[0].device.type == "cpu"
        and fused.amx_available()
    )


@dataclass
class Tape:
    """What the backward needs of one forward (the tensors autograd would have saved).

    Attributes:
        pixels: the uint8 input ``(B, 2, 30, 50)``.
        argmax1: the first pool's window argmax (one byte per output).
        h1: the first layer's output ``(B, 32, 11, 21)``, bf16 channels-last.
        argmax2: the second pool's window argmax.
        h2_shape: the second layer's output shape ``(B, 32, 2, 7)``.
        x3: the flattened features ``(B, 448)``, bf16.
        h3: the hidden layer's output ``(B, 256)``, bf16 (after ReLU).
    """

    pixels: torch.Tensor
    argmax1: torch.Tensor
    h1: torch.Tensor
    argmax2: torch.Tensor
    h2_shape: torch.Size
    x3: torch.Tensor
    h3: torch.Tensor


@torch.no_grad()
def forward(
    weights: list[torch.Tensor], pixels: torch.Tensor, tape: bool = False
) -> tuple[torch.Tensor, Tape | None]:
    """Q(s, .) as float32 ``(B, 4)``: QNetwork's bf16 forward on the CPU, the same bits.

    Args:
        weights: the eight parameters as bf16, in ``QNetwork.parameters()`` order
            (``FlatParameters.bf16()``).
        pixels: ``(B, 2, 30, 50)`` uint8 states.
        tape: also return what ``backward`` needs (None otherwise).
    """
    w1, b1, w2, b2, w3, b3, w4, b4 = weights
    kernels = fused.kernels()
    h1, argmax1 = kernels.first_layer_fwd(pixels, w1, b1, tape)
    h2, argmax2 = kernels.second_layer_fwd(h1, w2, b2, tape)
    # flatten(1) of the NHWC tensor copies it into NCHW order, as in QNetwork._fast_forward
    x3 = h2.flatten(1)
    # aten::linear of a 2-D input with a bias is addmm(bias, input, weight.t()); linear_fwd
    # gives its bits (kernels/linear_amx.cpp)
    h3 = torch.relu(kernels.linear_fwd(x3, w3, b3))
    q = kernels.linear_fwd(h3, w4, b4).float()
    if not tape:
        return q, None
    return q, Tape(pixels, argmax1, h1, argmax2, h2.shape, x3, h3)


@torch.no_grad()
def loss_grad(
    loss: str, q_all: torch.Tensor, actions: torch.Tensor, y: torch.Tensor
) -> torch.Tensor:
    """d loss / d Q(s, .) as float32 ``(B, 4)``, for the learner's loss of ``q_all`` gathered at
    ``actions`` against the targets ``y`` (mean over the batch), as ``loss.backward()`` seeds and
    propagates it.

    Args:
        loss: ``"mse"`` (``F.mse_loss``) or ``"huber"`` (``F.smooth_l1_loss``, beta 1).
        q_all: ``(B, 4)`` float32 Q-values of the minibatch's states.
        actions: ``(B,)`` int64 actions taken.
        y: ``(B,)`` float32 targets.
    """
    index = actions.unsqueeze(1)
    q_taken = q_all.gather(1, index).squeeze(1)
    seed = torch.ones((), dtype=torch.float32)  # backward() of a scalar starts from 1
    if loss == "mse":
        grad_taken = torch.ops.aten.mse_loss_backward(seed, q_taken, y, _MEAN)
    elif loss == "huber":
        grad_taken = torch.ops.aten.smooth_l1_loss_backward(seed, q_taken, y, _MEAN, 1.0)
    else:
        raise ValueError(f"loss must be 'mse' or 'huber', got {loss!r}")
    # gather's backward: a zero tensor with the gradient added in at the gathered places
    return torch.zeros_like(q_all).scatter_add_(1, index, grad_taken.unsqueeze(1))


@torch.no_grad()
def backward(weights: list[torch.Tensor], tape: Tape, grad_q: torch.Tensor) -> list[torch.Tensor]:
    """The eight parameters' gradients (bf16, in ``parameters()`` order) for the float32 gradient
    ``grad_q`` of the Q-values that ``forward(weights, ..., tape=True)`` gave with ``tape``."""
    _, _, w2, _, w3, _, w4, _ = weights
    kernels = fused.kernels()
    gq = grad_q.to(torch.bfloat16)  # the backward of q.float()
    # addmm(b, x, w.t()): d b = grad summed to b's shape, d w = grad.t() @ x (the weight is the
    # transpose of a row-major tensor, so autograd takes this order), d x = grad @ w; mm_tn and
    # mm_nn give those products' bits (kernels/linear_amx.cpp)
    gw4, gb4, gh3 = kernels.mm_tn(gq, tape.h3), gq.sum(0), kernels.mm_nn(gq, w4)
    gz3 = torch.ops.aten.threshold_backward(gh3, tape.h3, 0)  # relu's backward
    gw3, gb3, gx3 = kernels.mm_tn(gz3, tape.x3), gz3.sum(0), kernels.mm_nn(gz3, w3)
    conv2_hw = (tape.h1.shape[2] - w2.shape[2] + 1, tape.h1.shape[3] - w2.shape[3] + 1)
    gc2 = kernels.pool_relu_bwd(gx3.view(tape.h2_shape), tape.argmax2, *conv2_hw)
    gh1 = kernels.second_conv_input_grad(gc2, w2)
    gw2, gb2 = kernels.second_conv_weight_grad(tape.h1, gc2)
    gw1, gb1 = kernels.first_layer_wgrad(tape.pixels, gh1, tape.argmax1)
    return [gw1, gb1, gw2, gb2, gw3, gb3, gw4, gb4]
