"""Which of the CPU engine's C++ kernels run: each one is run beside the PyTorch operators it
replaces on a probe batch (``CHECKS``), once per process, when the first caller asks
(:func:`ok`).

Each kernel reproduces the bits of the operators it replaces (but ``pooled_grads``, the fp32
engine's layer gradients, whose sums run in another order: it is held to float32's rounding
bound against float64 sums instead): the AMX ones follow the order of
sums of particular oneDNN kernels (docs/choices/speed.md), which another torch may change
(``dqnrobot bench orders`` finds those orders again: engine/orders/). A kernel that differs in
any bit is not used and its caller takes the operators; one warning line names it the first time
a caller asks for it (so an fp32 run does not warn about a bf16 kernel it would never call).
The outcomes are kept beside the built kernels for the next process on the same machine
(engine/check_cache.py). ``dqnrobot bench verify`` runs the checks afresh and prints one line per
kernel.
"""

from __future__ import annotations

import warnings
from collections.abc import Callable
from typing import Any

import torch
import torch.nn.functional as F

from dqnrobot.agent.engine import check_cache, kernels, switches
from dqnrobot.agent.engine.cpuinfo import cpu_features
from dqnrobot.agent.engine.rmsprop import FlatRMSprop

#: False: the AMX kernels are not used even where the CPU has AMX-BF16 (``DQNROBOT_AMX=0``).
AMX_ENABLED = switches.on("DQNROBOT_AMX")
_CL = torch.channels_last

_results: dict[str, str] | None = None  # check name -> "ok" | why not
_warned: set[str] = set()  # the differing kernels already named in this process
# Why a check did not run (nothing to match here): no warning for these
_NO_TILES = "no AMX-BF16 on this CPU (or the OS denies the tile state)"
_AMX_CAPPED = "no AMX: capped (ONEDNN_MAX_CPU_ISA, ATEN_CPU_CAPABILITY, DQNROBOT_AMX)"
_NO_VMS_SQRT = "this torch has no MKL vmsSqrt to reproduce"
_SKIPS = (_NO_TILES, _AMX_CAPPED, _NO_VMS_SQRT, "not built")


# ---------------------------------------------------------------------------- which run
def ok(*names: str) -> bool:
    """True when the kernels of every named check are built and passed their check here (and,
    for the AMX ones, ``AMX_ENABLED``). A named kernel that differs is named in one warning line,
    the first time a caller asks for it: a kernel nobody here would use (the bf16 engine's, in an
    fp32 run) is not worth a warning."""
    if kernels.module() is None:
        return False
    results = check_results()
    for name in names:
        outcome = results.get(name, "ok")
        if outcome != "ok" and outcome not in _SKIPS:
            _warn_once(name, outcome)
    return all(results.get(n) == "ok" and (AMX_ENABLED or n not in _AMX_CHECKS) for n in names)


def check_results() -> dict[str, str]:
    """Each check's outcome, run once per process: ``"ok"``, or why its kernels are not used.
    Outcomes saved by an earlier process under the same key are reused (engine/check_cache.py:
    the same binary, checks, CPU, torch, threads and environment)."""
    global _results
    if _results is None:
        saved = check_cache.saved_path(kernels.binary())
        _results = check_cache.load(saved, set(CHECKS))
        if _results is None:
            _results = run_checks(warn=False)
            check_cache.save(saved, _results)
    return _results


def _warn_once(name: str, differs: str) -> None:
    if name in _warned:
        return
    _warned.add(name)
    warnings.warn(
        f"fast-path kernel {name} differs from the PyTorch operators here ({differs}); "
        "using the operators",
        RuntimeWarning,
        stacklevel=3,
    )


def run_checks(warn: bool = True) -> dict[str, str]:
    """Run every kernel beside the PyTorch operators it replaces on a probe batch; a kernel that
    differs is reported (one warning line naming it, with ``warn``)."""
    ext = kernels.module()
    if ext is None:
        return dict.fromkeys(CHECKS, "not built")
    results = {}
    for name, check in CHECKS.items():
        if name in _AMX_CHECKS and not ext.first_layer_ready():
            results[name] = _NO_TILES
            continue
        if name in _AMX_CHECKS and not cpu_features()["AMX-BF16"]:
            # ONEDNN_MAX_CPU_ISA / ATEN_CPU_CAPABILITY below AMX: the operators the kernel
            # follows are then not oneDNN's AMX ones, so there is nothing to match
            results[name] = _AMX_CAPPED
            continue
        if name.startswith("rmsprop") and not ext.rmsprop_ready():
            results[name] = _NO_VMS_SQRT
            continue
        try:
            with torch.no_grad():
                differs = check()
        except Exception as e:  # a kernel that raises is not used either
            differs = f"raised {type(e).__name__}: {str(e).strip().splitlines()[0]}"
        results[name] = differs or "ok"
        if differs and warn:
            _warn_once(name, differs)
    return results


# ---------------------------------------------------------------------------- self-checks
def _same(a: torch.Tensor, b: torch.Tensor | None) -> bool:
    """Same shape, dtype and bits (so -0 != +0, and NaN == NaN only with the same payload)."""
    assert b is not None  # b is an operator's output or autograd's .grad, set by backward()
    if a.shape != b.shape or a.dtype != b.dtype:
        return False
    view = {torch.float32: torch.int32, torch.bfloat16: torch.int16}[a.dtype]
    return torch.equal(a.contiguous().view(view), b.contiguous().view(view))


def _diff(**pairs: tuple[torch.Tensor, torch.Tensor | None]) -> str:
    """'' when every pair has the same bits, else the names of those that differ (the second of
    a pair may be a leaf's ``.grad``, typed optional but always set after ``backward()``)."""
    bad = [name for name, (a, b) in pairs.items() if not _same(a, b)]
    return f"{', '.join(bad)} differ" if bad else ""


def _probe_pixels(batch: int = 32) -> torch.Tensor:
    # The paper's minibatch: oneDNN's order of the first conv's weight-gradient sums, which
    # first_layer_amx follows, is the one it takes at this batch size (at B = 7 one weight of
    # 4,096 differs by one bf16 step)
    g = torch.Generator().manual_seed(0)
    return torch.randint(0, 256, (batch, 2, 30, 50), dtype=torch.uint8, generator=g)


def _bf16(shape: tuple[int, ...], scale: float, seed: int, cl: bool = False) -> torch.Tensor:
    g = torch.Generator().manual_seed(seed)
    t = (torch.randn(shape, generator=g) * scale).to(torch.bfloat16)
    return t.contiguous(memory_format=_CL) if cl else t


def _torch_layer(
    x: torch.Tensor, w: torch.Tensor, b: torch.Tensor, grad: torch.Tensor
) -> tuple[torch.Tensor | None, ...]:
    """relu(max_pool2d(conv2d(x, w, b), 2)) and the gradients autograd gives for ``grad``."""
    with torch.enable_grad():
        leaves = [t.detach().requires_grad_(True) for t in (x, w, b)]
        # ignore: mypy cannot match conv2d's overloads to a star-unpacked list (of 3 tensors)
        y = torch.relu(F.max_pool2d(F.conv2d(*leaves), 2))  # type: ignore[call-overload]
        y.backward(grad)
    return (y.detach(), *(t.grad for t in leaves))


def _check_pool_relu() -> str:
    # bf16 for the bf16 engine, float32 for the fp32 one: one kernel, templated on the type
    ext = kernels.module()
    pairs: dict[str, tuple[torch.Tensor, torch.Tensor | None]] = {}
    for dtype in (torch.bfloat16, torch.float32):
        x = _bf16((7, 32, 23, 43), 1.0, 1, cl=True).to(dtype)
        y, argmax = ext.pool_relu_fwd(x, True)
        grad = _bf16(tuple(y.shape), 1.0, 2, cl=True).to(dtype)
        with torch.enable_grad():
            xr = x.detach().requires_grad_(True)
            yr = torch.relu(F.max_pool2d(xr, 2))
            yr.backward(grad)
        gx = ext.pool_relu_bwd(grad, argmax, x.shape[2], x.shape[3])
        name = str(dtype).removeprefix("torch.")
        pairs[f"forward {name}"] = (y, yr.detach())
        pairs[f"input_grad {name}"] = (gx, xr.grad)
    return _diff(**pairs)


def _check_scale_pixels() -> str:
    ext = kernels.module()
    pixels = torch.arange(256, dtype=torch.uint8).repeat(2 * 2 * 30 * 50 // 256 + 1)
    pixels = pixels[: 2 * 2 * 30 * 50].reshape(2, 2, 30, 50)
    want = (pixels.to(torch.bfloat16) * kernels.SCALE).contiguous(memory_format=_CL)
    return _diff(scaled=(ext.scale_pixels(pixels, kernels.pixel_table()), want))


def _check_first_conv() -> str:
    pixels = _probe_pixels()
    x = (pixels.to(torch.bfloat16) * kernels.SCALE).contiguous(memory_format=_CL)
    w, b = _bf16((32, 2, 8, 8), 0.05, 3, cl=True), _bf16((32,), 0.1, 4)
    grad = _bf16((32, 32, 23, 43), 1.0, 5, cl=True)
    with torch.enable_grad():
        wr, br = w.detach().requires_grad_(True), b.detach().requires_grad_(True)
        F.conv2d(x, wr, br).backward(grad)
    gw, gb = kernels.first_conv_weight_grad(grad, pixels, tuple(w.shape), kernels.SCALE)
    return _diff(weight_grad=(gw, wr.grad), bias_grad=(gb, br.grad))


def _check_first_layer() -> str:
    ext = kernels.module()
    pixels = _probe_pixels()
    x = (pixels.to(torch.bfloat16) * kernels.SCALE).contiguous(memory_format=_CL)
    w, b = _bf16((32, 2, 8, 8), 0.05, 3, cl=True), _bf16((32,), 0.1, 4)
    y, argmax = ext.first_layer_fwd(pixels, w, b, True)
    grad = _bf16(tuple(y.shape), 0.01, 5, cl=True)
    gw, gb = ext.first_layer_wgrad(pixels, grad, argmax)
    yr, _, gwr, gbr = _torch_layer(x, w, b, grad)
    return _diff(forward=(y, yr), weight_grad=(gw, gwr), bias_grad=(gb, gbr))


def _check_second_layer() -> str:
    ext = kernels.module()
    x = torch.relu(_bf16((7, 32, 11, 21), 1.0, 6, cl=True))
    w, b = _bf16((32, 32, 8, 8), 0.02, 7, cl=True), _bf16((32,), 0.1, 8)
    y, argmax = ext.second_layer_fwd(x, w, b, True)
    y_only, _ = ext.second_layer_fwd(x, w, b, False)
    grad = _bf16(tuple(y.shape), 0.01, 9, cl=True)
    gc = ext.pool_relu_bwd(grad, argmax, 4, 14)
    gx = ext.second_conv_input_grad(gc, w)
    gw, gb = ext.second_conv_weight_grad(x, gc)
    yr, gxr, gwr, gbr = _torch_layer(x, w, b, grad)
    return _diff(
        forward=(y, yr), forward_no_grad=(y_only, yr), input_grad=(gx, gxr),
        weight_grad=(gw, gwr), bias_grad=(gb, gbr),
    )  # fmt: skip


def _check_linear() -> str:
    ext = kernels.module()
    pairs: dict[str, tuple[torch.Tensor, torch.Tensor | None]] = {}
    for m in (1, 7, 32, 128):
        for k, n in ((448, 256), (256, 4)):
            x, w, b = _bf16((m, k), 1.0, m), _bf16((n, k), 0.05, k), _bf16((n,), 0.1, n)
            grad = _bf16((m, n), 0.01, m + n)
            with torch.enable_grad():
                xr, wr = x.detach().requires_grad_(True), w.detach().requires_grad_(True)
                y = F.linear(xr, wr, b)
                y.backward(grad)
            pairs[f"linear_fwd {m}x{k}x{n}"] = (ext.linear_fwd(x, w, b), y.detach())
            pairs[f"mm_tn {m}x{k}x{n}"] = (ext.mm_tn(grad, x), wr.grad)
            pairs[f"mm_nn {m}x{k}x{n}"] = (ext.mm_nn(grad, w), xr.grad)
    return _diff(**pairs)


def pooled_grads_outside_bound(
    x: torch.Tensor,
    weight: torch.Tensor,
    grad: torch.Tensor,
    argmax: torch.Tensor,
    grads: tuple[torch.Tensor | None, torch.Tensor, torch.Tensor],
) -> list[str]:
    """Which of a pooled layer's gradients ``grads`` = (input or None, weight, bias), for the
    pooled gradient ``grad`` and ``pool_relu_fwd``'s ``argmax``, lie outside float32's rounding
    bound of the exact sums.

    A float32 sum computed by a summation tree of depth d lies within gamma(d + 1) =
    (d + 1) u / (1 - (d + 1) u) (u = 2^-24) of the exact sum, relative to the sum of the
    products' magnitudes (Higham, Accuracy and Stability of Numerical Algorithms, §4.2). An
    input gradient sums at most O * K * K products; the kernel sums a weight's or a bias's
    gradient per batch element over its windows, then over the batch elements, so d <= Ho * Wo +
    B (csrc/pooled_grads.cpp). The exact sums are float64 convolution gradients of the same
    float32 numbers (2^-53 from exact). Measured: a wrong window code misses by far more than
    this bound, and so does leaving out the window with one filter's largest gradient among
    the first layer's 7,392 at batch 32 (tests/test_kernels.py)."""
    ext = kernels.module()
    o, _, kh, kw = weight.shape
    h, w = x.shape[2] - kh + 1, x.shape[3] - kw + 1
    # the convolution's output gradient, scattered exactly (pool_relu_bwd copies each value)
    grad_conv = ext.pool_relu_bwd(grad, argmax, h, w).double()
    mask = [grads[0] is not None, True, True]

    def conv_grads(g: torch.Tensor, xd: torch.Tensor, wd: torch.Tensor) -> Any:
        return torch.ops.aten.convolution_backward(
            g, xd, wd, [o], [1, 1], [0, 0], [1, 1], False, [0, 0], 1, mask
        )

    exact = conv_grads(grad_conv, x.double(), weight.double())
    size = conv_grads(grad_conv.abs(), x.double().abs(), weight.double().abs())
    depth = grad.shape[2] * grad.shape[3] + x.shape[0]
    terms = {"input": o * kh * kw, "weight": depth, "bias": depth}
    outside = []
    for part, mine, want, mag in zip(terms, grads, exact, size, strict=True):
        if mine is None:
            continue
        u = 2.0**-24 * (terms[part] + 1)
        bound = u / (1 - u) * mag
        if mine.shape != want.shape or not bool(((mine.double() - want).abs() <= bound).all()):
            outside.append(f"{part}_grad")
    return outside


def _check_pooled_grads() -> str:
    """The fp32 layers' gradients within float32's rounding bound of the exact sums
    (:func:`pooled_grads_outside_bound`), on both layers' shapes; the operators give other bits
    (oneDNN sums in another order), so bits are not what is compared here."""
    ext = kernels.module()
    differs = []
    for name, batch, x_shape, w_shape, input_grad in (
        ("first layer", 32, (2, 30, 50), (32, 2, 8, 8), False),
        ("second layer", 7, (32, 11, 21), (32, 32, 8, 8), True),
    ):
        g = torch.Generator().manual_seed(batch)
        x = torch.rand((batch, *x_shape), generator=g).contiguous(memory_format=_CL)
        w = (torch.randn(w_shape, generator=g) * 0.05).contiguous(memory_format=_CL)
        b = torch.randn(w_shape[0], generator=g) * 0.1
        pooled, argmax = ext.pool_relu_fwd(F.conv2d(x, w, b), True)
        grad = torch.randn(pooled.shape, generator=g).contiguous(memory_format=_CL)
        gx, gw, gb = ext.pooled_conv_grads(x, w, grad, argmax, input_grad)
        grads = (gx if input_grad else None, gw, gb)
        differs += [f"{name} {p}" for p in pooled_grads_outside_bound(x, w, grad, argmax, grads)]
    return f"{', '.join(differs)} beyond float32's rounding bound" if differs else ""


def _check_rmsprop() -> str:
    """RMSProp's operators (FlatRMSprop: torch.optim.RMSprop's, tests/test_rmsprop.py) and the
    kernel side by side on awkward data (wide magnitudes, exact zeros, tiny and huge averages)
    for a few steps."""
    ext = kernels.module()
    g = torch.Generator().manual_seed(0)
    n = 10_001  # not a multiple of 16: the tail path too
    param = torch.randn(n, generator=g)
    opt = FlatRMSprop(param, lr=0.00025, alpha=0.95, eps=0.01)
    for step in range(3):
        grad = torch.randn(n, generator=g) * torch.logspace(-12, 6, n)
        grad[100:200] = 0.0
        param.grad = grad
        if step == 0:
            opt.step()  # the first step makes the state; copy it, with awkward averages
            opt.state[param]["square_avg"].mul_(torch.logspace(-30, 20, n))[:100] = 0.0
            mine_p, mine_s = param.detach().clone(), opt.state[param]["square_avg"].clone()
            continue
        opt.step()
        ext.rmsprop_step(mine_p, grad, mine_s, 0.00025, 0.95, 0.01)
    return _diff(
        param=(mine_p, param.detach()), square_avg=(mine_s, opt.state[param]["square_avg"])
    )


def _check_rmsprop_bf16_grads() -> str:
    """The one pass from bf16 gradients against .grad = 0 + g, RMSProp's operators' step
    (FlatRMSprop) and .to(bf16), over parameters shaped and laid out like the network's."""
    ext = kernels.module()
    shapes = [(32, 2, 8, 8), (32,), (32, 32, 8, 8), (32,), (256, 448), (256,), (4, 256), (4,)]
    total = sum(torch.Size(s).numel() for s in shapes)
    g = torch.Generator().manual_seed(1)
    ref_p = torch.randn(total, generator=g) * 0.05
    mine_p, mine_g = ref_p.clone(), torch.zeros(total)
    opt = FlatRMSprop(ref_p, lr=0.00025, alpha=0.95, eps=0.01)
    ref_p.grad = torch.zeros(total)
    opt.step()  # creates the state
    mine_s = opt.state[ref_p]["square_avg"].clone()
    bf16 = torch.empty(total, dtype=torch.bfloat16)
    for seed in range(2):
        grads = [_bf16(s, 10.0 ** (seed - 3), 10 + seed, cl=len(s) == 4) for s in shapes]
        grads[1][:7] = -0.0  # AccumulateGrad's 0 + g makes these +0
        ref_p.grad.zero_()
        offset = 0
        for gi in grads:
            ref_p.grad.as_strided(gi.size(), gi.stride(), offset).add_(gi)
            offset += gi.numel()
        opt.step()
        ext.rmsprop_step_bf16_grads(mine_p, mine_g, mine_s, grads, bf16, 0.00025, 0.95, 0.01)
    return _diff(
        param=(mine_p, ref_p.detach()),
        grad=(mine_g, ref_p.grad),
        square_avg=(mine_s, opt.state[ref_p]["square_avg"]),
        bf16_copy=(bf16, ref_p.detach().bfloat16()),
    )


#: Check name -> the check: "" when its kernels give the PyTorch operators' bits on the probe.
CHECKS: dict[str, Callable[[], str]] = {
    "pool_relu": _check_pool_relu,
    "scale_pixels": _check_scale_pixels,
    "first_conv": _check_first_conv,
    "first_layer_amx": _check_first_layer,
    "second_layer_amx": _check_second_layer,
    "linear_amx": _check_linear,
    "pooled_grads": _check_pooled_grads,
    "rmsprop": _check_rmsprop,
    "rmsprop_bf16_grads": _check_rmsprop_bf16_grads,
}
_AMX_CHECKS = ("first_layer_amx", "second_layer_amx", "linear_amx")
