"""CPU shortcuts of the fast path (``precision = "bf16"``), each with the same numbers as the
plain PyTorch operators it replaces, bit for bit (tests/test_fused.py):

    pool_relu(x)                 relu(max_pool2d(x, 2)) in one pass, forward and backward
    first_conv(x, w, b, pixels)  conv2d(x, w, b) whose weight gradient is taken over row-unfolded
                                 uint8 ``pixels`` (an 8x1 convolution over 16 channels, which
                                 oneDNN runs 2x faster than the 8x8 one over 2 channels)
    first_layer(pixels, w, b)    pool_relu(first_conv(pixels / 255, w, b)): on CPUs with AMX-BF16
                                 one pass over the pixels that never writes the conv activation,
                                 and a weight gradient taken straight from the pooled gradient
                                 and the argmax (kernels/first_layer_amx.cpp); else the two above
    second_conv(x, w, b)         conv2d(x, w, b) whose gradients come from AMX kernels
                                 (kernels/second_conv_amx.cpp) where there is AMX-BF16
    second_layer(x, w, b)        pool_relu(second_conv(x, w, b)): with AMX-BF16 the forward in
                                 one pass too
    rmsprop_step(optimizer)      ``optimizer.step()`` of the learner's RMSprop over its one flat
                                 tensor, in one pass (kernels/rmsprop.cpp)
    rmsprop_step_from_grads(...) the same from bf16 gradients, also writing the bf16 weight copy

``kernels()`` hands out the compiled module itself; agent/backprop.py calls its AMX kernels
directly, among them the fully connected layers' matrix products (kernels/linear_amx.cpp:
``linear_fwd``, ``mm_tn``, ``mm_nn``, the bits of ``addmm`` / ``mm``).

The kernels (kernels/fast_path.cpp and the files beside it) are compiled with
``torch.utils.cpp_extension`` the first time a process needs them (~40 s, then cached by torch
under ``TORCH_EXTENSIONS_DIR``, by default ``~/.cache/torch_extensions``). Where that cannot
happen (no C++ compiler, a CUDA tensor, or ``DQNROBOT_FUSED=0`` in the environment) the plain
operators run instead, with one warning when a build failed. ``available()`` says which one
this process has; ``amx_available()`` whether the first layer runs in one AMX pass
(``DQNROBOT_AMX=0`` switches just that off).
"""

from __future__ import annotations

import contextlib
import hashlib
import os
import platform
import shutil
import sys
import warnings
from pathlib import Path
from typing import Any

import torch
import torch.nn.functional as F

_KERNELS = Path(__file__).with_name("kernels")
_SOURCES = [
    _KERNELS / n
    for n in (
        "fast_path.cpp",
        "first_layer_amx.cpp",
        "second_conv_amx.cpp",
        "linear_amx.cpp",
        "rmsprop.cpp",
    )
]
#: False: never build or use the kernels (``DQNROBOT_FUSED=0``; tests switch it to compare).
ENABLED = os.environ.get("DQNROBOT_FUSED", "1") != "0"
#: False: the first layer takes first_conv + pool_relu even where AMX could run it in one pass
#: (``DQNROBOT_AMX=0``; tests switch it to compare).
AMX_ENABLED = os.environ.get("DQNROBOT_AMX", "1") != "0"
_module: Any = None
_tried = False
_CL = torch.channels_last


def _load() -> Any:
    """The compiled extension, or None (a build is tried at most once per process)."""
    global _module, _tried
    if not ENABLED:
        return None
    if not _tried:
        _tried = True
        try:
            from torch.utils.cpp_extension import load

            name = f"dqnrobot_fast_path_{_cpu_tag()}_{_source_tag()}"
            _ensure_ninja_on_path()
            _say_if_building(name)
            _module = load(
                name=name,
                sources=[str(src) for src in _SOURCES],
                extra_cflags=["-O3", "-march=native"],
                verbose=False,
            )
        except Exception as e:  # any build failure: the plain operators give the same numbers
            first = str(e).strip().splitlines()[0] if str(e).strip() else ""
            warnings.warn(
                f"fast-path CPU kernels not built ({type(e).__name__}: {first}); using plain "
                "PyTorch operators (same numbers, slower)",
                RuntimeWarning,
                stacklevel=3,
            )
    return _module


def _ensure_ninja_on_path() -> None:
    # torch runs ``ninja`` from PATH; pip's ninja (a dependency) lies in the venv's bin folder,
    # which is not on PATH when the venv is used without being activated (.venv/bin/dqnrobot).
    if shutil.which("ninja") is not None:
        return
    with contextlib.suppress(ImportError):
        import ninja

        os.environ["PATH"] = ninja.BIN_DIR + os.pathsep + os.environ.get("PATH", "")


def _say_if_building(name: str) -> None:
    # The first build takes ~40 s with nothing on screen (a progress bar would sit at 0): say why.
    try:
        from torch.utils.cpp_extension import _get_build_directory

        built = (Path(_get_build_directory(name, verbose=False)) / f"{name}.so").is_file()
    except Exception:  # a private helper of torch's: if it moved, just say nothing
        return
    if not built:
        print(
            "dqnrobot: compiling the fast path's CPU kernels (once per machine, ~40 s) ...",
            file=sys.stderr,
            flush=True,
        )


def _cpu_tag() -> str:
    # -march=native code runs only on CPUs with the builder's instruction sets: the build name
    # carries them, so a cache shared between different machines never hands over a wrong binary.
    flags = platform.machine()
    with contextlib.suppress(OSError):
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith(("flags", "Features")):
                flags = line.split(":", 1)[1]
                break
    return hashlib.sha1(flags.encode()).hexdigest()[:10]


def _source_tag() -> str:
    # A changed source gets a new build name, so the "compiling" notice shows for it too (torch
    # would otherwise rebuild silently under the old name).
    digest = hashlib.sha1()
    for src in [*_SOURCES, _KERNELS / "amx.h"]:  # torch does not see a changed header
        digest.update(src.read_bytes())
    return digest.hexdigest()[:8]


def available() -> bool:
    """True when this process runs ``pool_relu`` and ``first_conv`` with the compiled kernels."""
    return _load() is not None


def kernels() -> Any:
    """The compiled extension module (its functions are the kernels named in the module
    docstring); None where it is not built (``available()``)."""
    return _load()


def amx_available() -> bool:
    """True when ``first_layer`` runs in one AMX pass here: the kernels are built, the CPU and the
    compiler have AMX-BF16 and the OS grants this process the tile state."""
    return AMX_ENABLED and _load() is not None and bool(_module.first_layer_ready())


# ---------------------------------------------------------------------------- pool + ReLU
class _PoolReLU(torch.autograd.Function):
    @staticmethod
    def forward(ctx: Any, x: torch.Tensor) -> torch.Tensor:
        want_grad = bool(ctx.needs_input_grad[0])
        y, argmax = _module.pool_relu_fwd(x, want_grad)
        if want_grad:
            ctx.save_for_backward(argmax)
            ctx.in_hw = (x.shape[2], x.shape[3])
        return y

    @staticmethod
    def backward(ctx: Any, grad: torch.Tensor) -> torch.Tensor:
        (argmax,) = ctx.saved_tensors
        return _module.pool_relu_bwd(grad, argmax, *ctx.in_hw)


def pool_relu(x: torch.Tensor) -> torch.Tensor:
    """``relu(max_pool2d(x, 2))`` of a ``(B, C, H, W)`` tensor, differentiable.

    The kernel takes channels-last bf16 / float32 CPU tensors; anything else goes to ATen.
    """
    if (
        x.device.type == "cpu"
        and x.dtype in (torch.bfloat16, torch.float32)
        and x.dim() == 4
        and x.is_contiguous(memory_format=_CL)
        and _load() is not None
    ):
        return _PoolReLU.apply(x)
    return torch.relu(F.max_pool2d(x, 2))


# ---------------------------------------------------------------------------- first conv
_pixel_tables: dict[float, torch.Tensor] = {}


def _pixel_table(scale: float) -> torch.Tensor:
    # The 256 bf16 values ``uint8.to(bf16) * scale`` takes, computed by those very torch ops, so
    # the unfolded input holds the same bits as the one the forward convolution saw.
    if scale not in _pixel_tables:
        _pixel_tables[scale] = torch.arange(256, dtype=torch.uint8).to(torch.bfloat16) * scale
    return _pixel_tables[scale]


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
        grad_weight, grad_bias = _first_conv_weight_grad(grad, pixels, ctx.weight_shape, ctx.scale)
        return None, grad_weight, grad_bias, None, None


def _first_conv_weight_grad(
    grad: torch.Tensor, pixels: torch.Tensor, weight_shape: tuple[int, ...], scale: float
) -> tuple[torch.Tensor, torch.Tensor]:
    """Weight and bias gradients of ``conv2d(pixels * scale, w, b)`` for the output gradient
    ``grad``, taken over the row-unfolded pixels."""
    out_ch, in_ch, kh, kw = weight_shape
    # rows[b, c * kw + j, y, x] = pixel[b, c, y, x + j] * scale: conv(rows, w_rows) with
    # w_rows[o, c * kw + j, i, 0] = w[o, c, i, j] is the same sum as conv(x, w).
    rows = _module.unfold_rows(pixels, _pixel_table(scale), kw)
    shape_only = torch.empty(
        (out_ch, in_ch * kw, kh, 1), dtype=rows.dtype, memory_format=_CL
    )  # convolution_backward reads only the weight's shape when no input gradient is asked
    _, grad_rows, grad_bias = torch.ops.aten.convolution_backward(
        grad.contiguous(memory_format=_CL),
        rows,
        shape_only,
        [out_ch],
        [1, 1],
        [0, 0],
        [1, 1],
        False,
        [0, 0],
        1,
        [False, True, True],
    )
    grad_weight = grad_rows.reshape(out_ch, in_ch, kw, kh).permute(0, 1, 3, 2)
    return grad_weight.contiguous(memory_format=_CL), grad_bias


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
            the weight gradient is computed from them (same sums, half the time).
        scale: the factor ``x`` was made with (1 / 255).
    """
    if (
        weight.requires_grad
        and pixels.dtype == torch.uint8
        and x.dtype == torch.bfloat16
        and x.device.type == "cpu"
        and _load() is not None
    ):
        return _FirstConv.apply(x, weight, bias, pixels, scale)
    return F.conv2d(x, weight, bias)


# ---------------------------------------------------------------------------- first layer
#: The first layer's geometry that the AMX kernel is written for (the paper's network).
_AMX_INPUT = (2, 30, 50)
_AMX_WEIGHT = (32, 2, 8, 8)
#: The scale the AMX kernel divides the pixels by (QNetwork's 1 / 255).
_AMX_SCALE = 1.0 / 255.0


class _FirstLayer(torch.autograd.Function):
    @staticmethod
    def forward(
        ctx: Any, pixels: torch.Tensor, weight: torch.Tensor, bias: torch.Tensor
    ) -> torch.Tensor:
        want_grad = bool(ctx.needs_input_grad[1] or ctx.needs_input_grad[2])
        y, argmax = _module.first_layer_fwd(pixels, weight, bias, want_grad)
        if want_grad:
            ctx.save_for_backward(pixels, argmax)
        return y

    @staticmethod
    def backward(ctx: Any, grad: torch.Tensor) -> tuple[Any, ...]:
        pixels, argmax = ctx.saved_tensors
        # Straight from the pooled gradient (bf16, as the bf16 output makes autograd hand it)
        # and the argmax, in oneDNN's order of the sums: the bits of pool_relu_bwd followed by
        # _first_conv_weight_grad (first_layer_amx.cpp).
        grad_weight, grad_bias = _module.first_layer_wgrad(pixels, grad, argmax)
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
        and scale == _AMX_SCALE
        and amx_available()
    ):
        return _FirstLayer.apply(pixels, weight, bias)
    x = scale_pixels(pixels, scale)
    return pool_relu(first_conv(x, weight, bias, pixels, scale))


# ---------------------------------------------------------------------------- second conv
#: The second conv's geometry that the AMX kernel is written for (the paper's network).
_AMX_SECOND_INPUT = (32, 11, 21)
_AMX_SECOND_WEIGHT = (32, 32, 8, 8)


class _SecondConv(torch.autograd.Function):
    @staticmethod
    def forward(
        ctx: Any, x: torch.Tensor, weight: torch.Tensor, bias: torch.Tensor
    ) -> torch.Tensor:
        ctx.save_for_backward(x, weight)
        return F.conv2d(x, weight, bias)

    @staticmethod
    def backward(ctx: Any, grad: torch.Tensor) -> tuple[Any, ...]:
        x, weight = ctx.saved_tensors
        return _second_conv_grads(ctx, grad, x, weight)


def _second_conv_grads(
    ctx: Any, grad: torch.Tensor, x: torch.Tensor, weight: torch.Tensor
) -> tuple[Any, ...]:
    """The second conv's input, weight and bias gradients (those asked for), AMX kernels."""
    grad = grad.contiguous(memory_format=_CL)
    grad_x = grad_weight = grad_bias = None
    if ctx.needs_input_grad[0]:
        # oneDNN's order of the sums, so the bits of its backward_data (second_conv_amx.cpp)
        grad_x = _module.second_conv_input_grad(grad, weight)
    if ctx.needs_input_grad[1] or ctx.needs_input_grad[2]:
        # the same for its backward_weights (brgconv_bwd_w)
        grad_weight, grad_bias = _module.second_conv_weight_grad(x, grad)
    return grad_x, grad_weight, grad_bias


class _SecondLayer(torch.autograd.Function):
    @staticmethod
    def forward(
        ctx: Any, x: torch.Tensor, weight: torch.Tensor, bias: torch.Tensor
    ) -> torch.Tensor:
        want_grad = any(ctx.needs_input_grad)
        y, argmax = _module.second_layer_fwd(x, weight, bias, want_grad)
        if want_grad:
            ctx.save_for_backward(x, weight, argmax)
            ctx.conv_hw = (x.shape[2] - weight.shape[2] + 1, x.shape[3] - weight.shape[3] + 1)
        return y

    @staticmethod
    def backward(ctx: Any, grad: torch.Tensor) -> tuple[Any, ...]:
        x, weight, argmax = ctx.saved_tensors
        # The conv output's gradient from the pooled one and the argmax, as _PoolReLU.backward
        grad_conv = _module.pool_relu_bwd(grad, argmax, *ctx.conv_hw)
        return _second_conv_grads(ctx, grad_conv, x, weight)


def second_layer(x: torch.Tensor, weight: torch.Tensor, bias: torch.Tensor) -> torch.Tensor:
    """``pool_relu(conv2d(x, weight, bias))`` of the network's second layer, differentiable; on
    CPUs with AMX-BF16 in one pass forward and with AMX gradients (oneDNN's bits), else
    ``pool_relu(second_conv(...))``.

    Args:
        x: ``(B, 32, 11, 21)`` bf16 channels-last input (the first layer's output).
        weight: ``(32, 32, 8, 8)`` bf16 weights; bias ``(32,)`` bf16.
    """
    if (
        x.device.type == "cpu"
        and x.dtype == weight.dtype == bias.dtype == torch.bfloat16
        and tuple(x.shape[1:]) == _AMX_SECOND_INPUT
        and tuple(weight.shape) == _AMX_SECOND_WEIGHT
        and amx_available()
    ):
        return _SecondLayer.apply(x, weight, bias)
    return pool_relu(second_conv(x, weight, bias))


def second_conv(x: torch.Tensor, weight: torch.Tensor, bias: torch.Tensor) -> torch.Tensor:
    """``conv2d(x, weight, bias)`` (stride 1, no padding) of the network's second layer; on CPUs
    with AMX-BF16 its gradients come from AMX kernels with oneDNN's bits.

    Args:
        x: ``(B, 32, 11, 21)`` bf16 channels-last input (the first layer's output).
        weight: ``(32, 32, 8, 8)`` bf16 weights; bias ``(32,)`` bf16.
    """
    if (
        torch.is_grad_enabled()
        and (x.requires_grad or weight.requires_grad)
        and x.device.type == "cpu"
        and x.dtype == weight.dtype == bias.dtype == torch.bfloat16
        and tuple(x.shape[1:]) == _AMX_SECOND_INPUT
        and tuple(weight.shape) == _AMX_SECOND_WEIGHT
        and amx_available()
    ):
        return _SecondConv.apply(x, weight, bias)
    return F.conv2d(x, weight, bias)


# ---------------------------------------------------------------------------- input
def scale_pixels(pixels: torch.Tensor, scale: float) -> torch.Tensor:
    """``(pixels.to(bf16) * scale).contiguous(channels_last)`` of uint8 ``(B, C, H, W)`` frames,
    in one pass where the kernels are built (the same bits either way)."""
    if pixels.dtype == torch.uint8 and pixels.device.type == "cpu" and _load() is not None:
        return _module.scale_pixels(pixels, _pixel_table(scale))
    return (pixels.to(torch.bfloat16) * scale).contiguous(memory_format=_CL)


# ---------------------------------------------------------------------------- RMSProp
_rmsprop_exact: bool | None = None


def _rmsprop_matches_torch() -> bool:
    """Run torch's RMSprop and the kernel side by side on awkward data (wide magnitudes, exact
    zeros, tiny and huge averages) for a few steps: the kernel is used only if every bit agrees,
    so a torch or CPU whose sqrt differs falls back to ``optimizer.step()``."""
    g = torch.Generator().manual_seed(0)
    n = 70_001  # not a multiple of 16: the tail path too
    param = torch.randn(n, generator=g)
    square_avg = torch.rand(n, generator=g) * torch.logspace(-30, 20, n)
    square_avg[:100] = 0.0
    opt = torch.optim.RMSprop([param.requires_grad_(True)], lr=0.00025, alpha=0.95, eps=0.01)
    for step in range(3):
        grad = torch.randn(n, generator=g) * torch.logspace(-12, 6, n)
        grad[100:200] = 0.0
        param.grad = grad
        if step == 0:
            opt.step()  # torch creates its state; copy it
            mine_p, mine_s = param.detach().clone(), opt.state[param]["square_avg"].clone()
            continue
        opt.step()
        _module.rmsprop_step(mine_p, grad, mine_s, 0.00025, 0.95, 0.01)
    state = opt.state[param]["square_avg"]
    same = lambda a, b: torch.equal(a.view(torch.int32), b.view(torch.int32))  # noqa: E731
    return same(mine_p, param.detach()) and same(mine_s, state)


def rmsprop_available() -> bool:
    """True when ``rmsprop_step`` runs the one-pass kernel here (it matched torch bit for bit)."""
    global _rmsprop_exact
    if _load() is None or not _module.rmsprop_ready():
        return False
    if _rmsprop_exact is None:
        _rmsprop_exact = _rmsprop_matches_torch()
    return _rmsprop_exact


def _one_pass_rmsprop(optimizer: torch.optim.Optimizer) -> bool:
    """True when ``optimizer``'s step can be the one-pass kernel: a ``torch.optim.RMSprop`` with
    its state made (after the first step) over one flat fp32 contiguous CPU tensor, with the
    options the kernel has, and the kernel matching torch here."""
    group = optimizer.param_groups[0]
    params = group["params"]
    state = optimizer.state[params[0]] if len(params) == 1 else {}
    param = params[0]
    return (
        isinstance(optimizer, torch.optim.RMSprop)
        and len(optimizer.param_groups) == 1
        and len(params) == 1
        and "square_avg" in state
        and param.grad is not None
        and param.dtype == param.grad.dtype == torch.float32
        and param.device.type == "cpu"
        and param.is_contiguous()
        and param.grad.is_contiguous()
        and not (group["momentum"] or group["centered"] or group["weight_decay"])
        and not (group["maximize"] or group.get("foreach") or group.get("differentiable"))
        and not isinstance(group["lr"], torch.Tensor)
        and rmsprop_available()
    )


def rmsprop_step_from_grads(
    optimizer: torch.optim.Optimizer, flat: Any, grads: list[torch.Tensor]
) -> None:
    """Set ``flat``'s gradient to ``grads`` and take ``optimizer.step()``: the update by hand's
    last step (agent/backprop.py).

    Args:
        optimizer: the learner's RMSprop over ``flat.data``.
        flat: the learner's ``FlatParameters``.
        grads: one bf16 gradient per parameter, in parameter order.

    The gradient becomes 0 + grads, what ``AccumulateGrad`` leaves in a zeroed ``.grad``. Where
    the one-pass kernel applies (``rmsprop_step``'s conditions, each gradient laid out like its
    parameter), one C++ pass writes the gradient, takes the step and writes ``flat``'s bf16 copy
    of the new weights, the bits of ``.to(torch.bfloat16)``; otherwise the same one after the other.
    """
    if _one_pass_rmsprop(optimizer) and all(
        g.dtype == torch.bfloat16 and g.stride() == p.stride()
        for g, p in zip(grads, flat.params, strict=True)
    ):
        group = optimizer.param_groups[0]
        state = optimizer.state[flat.data]
        with torch.no_grad():
            _module.rmsprop_step_bf16_grads(
                flat.data,
                flat.grad,
                state["square_avg"],
                grads,
                flat.bf16_buffer(),
                group["lr"],
                group["alpha"],
                group["eps"],
            )
            state["step"] += 1
        flat.bf16_written()
        return
    flat.zero_grad()
    for p, grad in zip(flat.params, grads, strict=True):
        p.grad.add_(grad)
    rmsprop_step(optimizer)


def rmsprop_step(optimizer: torch.optim.Optimizer) -> None:
    """``optimizer.step()`` for a ``torch.optim.RMSprop`` over one flat fp32 CPU tensor, in one
    pass where the kernel reproduces torch's bits (``rmsprop_available``); otherwise, for any
    other setting, and for the first step (which creates torch's state), ``optimizer.step()``."""
    if _one_pass_rmsprop(optimizer):
        group = optimizer.param_groups[0]
        param = group["params"][0]
        state = optimizer.state[param]
        with torch.no_grad():
            _module.rmsprop_step(
                param, param.grad, state["square_avg"], group["lr"], group["alpha"], group["eps"]
            )
            state["step"] += 1
        return
    optimizer.step()
