"""The CPU engine's autograd path, for CPUs where the update by hand cannot run (no AMX-BF16, a
kernel that failed its check, ``DQNROBOT_AMX=0``): the bf16 network's layers as differentiable
functions, each the plain PyTorch operators' bits, with a C++ kernel where one passed its check
(``checks.ok``):

    pool_relu(x)                  relu(max_pool2d(x, 2)) in one pass, forward and backward
    first_conv(x, weight, bias, pixels, scale)
                                  conv2d(x, weight, bias) whose weight gradient is taken over
                                  row-unfolded uint8 ``pixels`` (``kernels.first_conv_weight_grad``:
                                  an 8x1 convolution over 16 channels, which oneDNN runs faster
                                  than the 8x8 one over 2 channels)
    first_layer(pixels, weight, bias, scale)
                                  pool_relu(first_conv(pixels * scale, weight, bias)), in one AMX
                                  pass where ``first_layer_amx`` passed its check
    second_layer(x, weight, bias) pool_relu(conv2d(x, weight, bias)), in one AMX pass and with
                                  AMX gradients where ``second_layer_amx`` passed
    scale_pixels(pixels, scale, dtype)
                                  (pixels.to(dtype) * scale).contiguous(channels_last)
    pooled_conv_layer(x, weight, bias)
                                  pool_relu(conv2d(x, weight, bias)) in float32, its backward
                                  from the pooled gradient (``pooled_grads``)

The fp32 engine runs the same functions on fp32 tensors: both layers are pooled_conv_layer (the
operators' forward, the gradients only where the pool and the ReLU pass them), the bf16-only
kernels (the AMX layers, the first conv's row-unfolded weight gradient) step aside.
"""

from __future__ import annotations

from typing import Any

import torch
import torch.nn.functional as F

from dqnrobot.agent.engine import checks, kernels
from dqnrobot.agent.engine.kernels import SCALE, pixel_table

_CL = torch.channels_last


# ---------------------------------------------------------------------------- pool + ReLU
class _PoolReLU(torch.autograd.Function):
    @staticmethod
    def forward(ctx: Any, x: torch.Tensor) -> torch.Tensor:
        want_grad = bool(ctx.needs_input_grad[0])
        y, argmax = kernels.module().pool_relu_fwd(x, want_grad)
        if want_grad:
            ctx.save_for_backward(argmax)
            ctx.in_hw = (x.shape[2], x.shape[3])
        return y

    @staticmethod
    def backward(ctx: Any, grad: torch.Tensor) -> torch.Tensor:
        (argmax,) = ctx.saved_tensors
        return kernels.module().pool_relu_bwd(grad, argmax, *ctx.in_hw)


def pool_relu(x: torch.Tensor) -> torch.Tensor:
    """``relu(max_pool2d(x, 2))`` of a ``(B, C, H, W)`` tensor, differentiable.

    The kernel takes channels-last bf16 / float32 CPU tensors; anything else goes to ATen.
    """
    if (
        x.device.type == "cpu"
        and x.dtype in (torch.bfloat16, torch.float32)
        and x.dim() == 4
        and x.is_contiguous(memory_format=_CL)
        and checks.ok("pool_relu")
    ):
        return _PoolReLU.apply(x)
    return torch.relu(F.max_pool2d(x, 2))


# ---------------------------------------------------------------------------- fp32 layer
class _PooledConvLayer(torch.autograd.Function):
    """pool_relu(conv2d(x, weight, bias)) in float32 whose backward takes the gradients only
    where the pool and the ReLU pass them (``kernels.pooled_conv_grads``)."""

    @staticmethod
    def forward(
        ctx: Any, x: torch.Tensor, weight: torch.Tensor, bias: torch.Tensor
    ) -> torch.Tensor:
        want_grad = any(ctx.needs_input_grad)
        y, argmax = kernels.module().pool_relu_fwd(F.conv2d(x, weight, bias), want_grad)
        if want_grad:
            ctx.save_for_backward(x, weight, argmax)
        return y

    @staticmethod
    def backward(ctx: Any, grad: torch.Tensor) -> tuple[Any, ...]:
        x, weight, argmax = ctx.saved_tensors
        grad_x, grad_weight, grad_bias = kernels.module().pooled_conv_grads(
            x, weight, grad, argmax, bool(ctx.needs_input_grad[0])
        )
        return (grad_x if ctx.needs_input_grad[0] else None), grad_weight, grad_bias


def pooled_conv_layer(x: torch.Tensor, weight: torch.Tensor, bias: torch.Tensor) -> torch.Tensor:
    """``relu(max_pool2d(conv2d(x, weight, bias), 2))`` (stride 1, no padding), differentiable;
    for float32 channels-last CPU tensors with the pooled gradients kernel where it passed its
    check (the fp32 engine's layers: the forward is the operators', the backward skips the 3/4
    or more of the convolution's output gradient that the pool and the ReLU make zero), else the
    operators (``pool_relu(conv2d(...))``).

    Args:
        x: ``(B, C, H, W)`` input; weight ``(O, C, K, K)``; bias ``(O,)``.
    """
    if (
        x.device.type == "cpu"
        and x.dtype == weight.dtype == bias.dtype == torch.float32
        and x.dim() == 4
        and x.is_contiguous(memory_format=_CL)
        and weight.is_contiguous(memory_format=_CL)
        and checks.ok("pool_relu", "pooled_grads")
        and torch.is_grad_enabled()
        and (x.requires_grad or weight.requires_grad)
    ):
        return _PooledConvLayer.apply(x, weight, bias)
    # no backward through x or weight to come (Q-values, target values): pool_relu writes no
    # argmax then, and the forward is the same operators either way
    return pool_relu(F.conv2d(x, weight, bias))


# ---------------------------------------------------------------------------- first conv
class _FirstConv(torch.autograd.Function):
    @staticmethod
    def forward(
        ctx: Any,
        x: torch.Tensor,
        weight: torch.Tensor,
        bias: torch.Tensor,
        pixels: torch.Tensor,
        scale: float,
    ) -> torch.Tensor:
        ctx.save_for_backward(pixels)
        ctx.weight_shape, ctx.scale = tuple(weight.shape), scale
        return F.conv2d(x, weight, bias)

    @staticmethod
    def backward(ctx: Any, grad: torch.Tensor) -> tuple[Any, ...]:
        (pixels,) = ctx.saved_tensors
        grad_weight, grad_bias = kernels.first_conv_weight_grad(
            grad, pixels, ctx.weight_shape, ctx.scale
        )
        return None, grad_weight, grad_bias, None, None


def first_conv(
    x: torch.Tensor,
    weight: torch.Tensor,
    bias: torch.Tensor,
    pixels: torch.Tensor,
    scale: float,
) -> torch.Tensor:
    """``conv2d(x, weight, bias)`` (stride 1, no padding) of the network's input layer.

    Args:
        x: ``(B, C, H, W)`` bf16 channels-last input, ``pixels.to(bf16) * scale``.
        weight: ``(O, C, kh, kw)`` bf16 weights; bias ``(O,)`` bf16.
        pixels: the uint8 ``(B, C, H, W)`` frames ``x`` was made from; with the kernels built,
            the weight gradient is computed from them (the same sums, faster).
        scale: the factor ``x`` was made with (1 / 255).
    """
    if (
        weight.requires_grad
        and pixels.dtype == torch.uint8
        and x.dtype == torch.bfloat16
        and x.device.type == "cpu"
        and checks.ok("first_conv")
    ):
        return _FirstConv.apply(x, weight, bias, pixels, scale)
    return F.conv2d(x, weight, bias)


# ---------------------------------------------------------------------------- first layer
#: The first layer's geometry that the AMX kernel is written for (the paper's network).
_AMX_INPUT = (2, 30, 50)
_AMX_WEIGHT = (32, 2, 8, 8)


class _FirstLayer(torch.autograd.Function):
    @staticmethod
    def forward(
        ctx: Any, pixels: torch.Tensor, weight: torch.Tensor, bias: torch.Tensor
    ) -> torch.Tensor:
        want_grad = bool(ctx.needs_input_grad[1] or ctx.needs_input_grad[2])
        y, argmax = kernels.module().first_layer_fwd(pixels, weight, bias, want_grad)
        if want_grad:
            ctx.save_for_backward(pixels, argmax)
        return y

    @staticmethod
    def backward(ctx: Any, grad: torch.Tensor) -> tuple[Any, ...]:
        pixels, argmax = ctx.saved_tensors
        # Straight from the pooled gradient (bf16, as the bf16 output makes autograd hand it)
        # and the argmax, in oneDNN's order of the sums: the bits of pool_relu_bwd followed by
        # kernels.first_conv_weight_grad (first_layer_amx.cpp).
        grad_weight, grad_bias = kernels.module().first_layer_wgrad(pixels, grad, argmax)
        return None, grad_weight, grad_bias


def first_layer(
    pixels: torch.Tensor, weight: torch.Tensor, bias: torch.Tensor, scale: float
) -> torch.Tensor:
    """``relu(max_pool2d(conv2d(pixels * scale, weight, bias), 2))`` of the network's input layer
    (stride 1, no padding, bf16 channels-last out), differentiable in ``weight`` and ``bias``.

    Args:
        pixels: ``(B, C, H, W)`` uint8 frames on the CPU (or floats on the same 0..255 scale).
        weight: ``(O, C, kh, kw)`` bf16 weights; bias ``(O,)`` bf16.
        scale: the factor the pixels are scaled by (1 / 255).
    """
    if (
        pixels.dtype == torch.uint8
        and pixels.device.type == "cpu"
        and tuple(pixels.shape[1:]) == _AMX_INPUT
        and tuple(weight.shape) == _AMX_WEIGHT
        and weight.dtype == bias.dtype == torch.bfloat16
        and scale == SCALE
        and checks.ok("first_layer_amx")
    ):
        return _FirstLayer.apply(pixels, weight, bias)
    x = scale_pixels(pixels, scale, weight.dtype)
    if weight.dtype == torch.float32:
        return pooled_conv_layer(x, weight, bias)
    return pool_relu(first_conv(x, weight, bias, pixels, scale))


# ---------------------------------------------------------------------------- second conv
#: The second conv's geometry that the AMX kernel is written for (the paper's network).
_AMX_SECOND_INPUT = (32, 11, 21)
_AMX_SECOND_WEIGHT = (32, 32, 8, 8)


def _second_conv_grads(
    ctx: Any, grad: torch.Tensor, x: torch.Tensor, weight: torch.Tensor
) -> tuple[Any, ...]:
    """The second conv's input, weight and bias gradients (those asked for), AMX kernels."""
    grad = grad.contiguous(memory_format=_CL)
    grad_x = grad_weight = grad_bias = None
    if ctx.needs_input_grad[0]:
        # oneDNN's order of the sums, so the bits of its backward_data (second_conv_amx.cpp)
        grad_x = kernels.module().second_conv_input_grad(grad, weight)
    if ctx.needs_input_grad[1] or ctx.needs_input_grad[2]:
        # the same for its backward_weights (brgconv_bwd_w)
        grad_weight, grad_bias = kernels.module().second_conv_weight_grad(x, grad)
    return grad_x, grad_weight, grad_bias


class _SecondLayer(torch.autograd.Function):
    @staticmethod
    def forward(
        ctx: Any, x: torch.Tensor, weight: torch.Tensor, bias: torch.Tensor
    ) -> torch.Tensor:
        want_grad = any(ctx.needs_input_grad)
        y, argmax = kernels.module().second_layer_fwd(x, weight, bias, want_grad)
        if want_grad:
            ctx.save_for_backward(x, weight, argmax)
            ctx.conv_hw = (x.shape[2] - weight.shape[2] + 1, x.shape[3] - weight.shape[3] + 1)
        return y

    @staticmethod
    def backward(ctx: Any, grad: torch.Tensor) -> tuple[Any, ...]:
        x, weight, argmax = ctx.saved_tensors
        # The conv output's gradient from the pooled one and the argmax, as _PoolReLU.backward
        grad_conv = kernels.module().pool_relu_bwd(grad, argmax, *ctx.conv_hw)
        return _second_conv_grads(ctx, grad_conv, x, weight)


def second_layer(x: torch.Tensor, weight: torch.Tensor, bias: torch.Tensor) -> torch.Tensor:
    """``pool_relu(conv2d(x, weight, bias))`` of the network's second layer, differentiable; on
    CPUs with AMX-BF16 in one pass forward and with AMX gradients (oneDNN's bits), else
    ``pool_relu(conv2d(...))``.

    Args:
        x: ``(B, 32, 11, 21)`` bf16 channels-last input (the first layer's output).
        weight: ``(32, 32, 8, 8)`` bf16 weights; bias ``(32,)`` bf16.
    """
    if (
        x.device.type == "cpu"
        and x.dtype == weight.dtype == bias.dtype == torch.bfloat16
        and tuple(x.shape[1:]) == _AMX_SECOND_INPUT
        and tuple(weight.shape) == _AMX_SECOND_WEIGHT
        and checks.ok("second_layer_amx", "pool_relu")
    ):
        return _SecondLayer.apply(x, weight, bias)
    if weight.dtype == torch.float32:
        return pooled_conv_layer(x, weight, bias)
    return pool_relu(F.conv2d(x, weight, bias))


# ---------------------------------------------------------------------------- input
def scale_pixels(
    pixels: torch.Tensor, scale: float, dtype: torch.dtype = torch.bfloat16
) -> torch.Tensor:
    """``(pixels.to(dtype) * scale).contiguous(channels_last)`` of uint8 ``(B, C, H, W)``
    frames; for bf16 in one pass where the kernels are built (the same bits either way)."""
    if (
        dtype == torch.bfloat16
        and pixels.dtype == torch.uint8
        and pixels.device.type == "cpu"
        and checks.ok("scale_pixels")
    ):
        return kernels.module().scale_pixels(pixels, pixel_table(scale))
    return (pixels.to(dtype) * scale).contiguous(memory_format=_CL)
