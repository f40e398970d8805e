"""The CPU engine's C++ kernels (``csrc/``): their build, and the self-checks that decide which
of them run.

The kernels are compiled with ``torch.utils.cpp_extension`` the first time a process needs them
(~40 s, then cached by torch under ``TORCH_EXTENSIONS_DIR``, by default
``~/.cache/torch_extensions``), under a name that carries the CPU's instruction sets, the
sources' digest and the torch version. Where that cannot happen (no C++ compiler, or
``DQNROBOT_FUSED=0``) the plain operators run instead, with one warning when a build failed.

Each kernel reproduces the bits of the PyTorch operators it replaces: the AMX ones follow the
order of sums of particular oneDNN kernels (docs/choices/speed.md), which another torch may
change. So when the extension is loaded, every kernel is run beside the reference operators on a
probe batch (``CHECKS``); one that differs in any bit is not used, with one warning line naming
it, and its caller takes the reference operators. ``dqnrobot bench
verify`` runs the checks and prints one line per kernel.
"""

from __future__ import annotations

import contextlib
import hashlib
import os
import platform
import re
import shutil
import sys
import warnings
from collections.abc import Callable
from pathlib import Path
from typing import Any

import torch
import torch.nn.functional as F

from dqnrobot.agent.engine.select import cpu_features

_CSRC = Path(__file__).with_name("csrc")
_SOURCES = [
    _CSRC / n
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
#: False: the AMX kernels are not used even where the CPU has AMX-BF16 (``DQNROBOT_AMX=0``).
AMX_ENABLED = os.environ.get("DQNROBOT_AMX", "1") != "0"
#: The scale of the network's input layer (QNetwork's 1 / 255).
SCALE = 1.0 / 255.0
_CL = torch.channels_last

_module: Any = None
_tried = False
_results: dict[str, str] | None = None  # check name -> "ok" | why not


# ---------------------------------------------------------------------------- build
def _load() -> Any:
    """The compiled extension, or None (a build is tried at most once per process)."""
    global _module, _tried
    if not ENABLED:
        return None
    if not _tried:
        _tried = True
        try:
            from torch.utils.cpp_extension import load

            name = build_name()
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


def build_name() -> str:
    """The extension's name: the CPU's instruction sets (``-march=native`` code runs only on CPUs
    that have the builder's, so a cache shared between machines never hands over a wrong
    binary), the sources' digest (a changed source gets a new name, so the "compiling" notice
    shows for it too), the torch version (the kernels link against torch's ABI, and their
    bits are checked against its operators) and where that torch is installed: the build file
    names the installation's include folders, so two venvs of the same torch sharing one build
    folder would each rewrite the other's, and ninja would then rebuild (~40 s) in every process
    of the other venv (seen: a checkout's test run and a study run from another checkout)."""
    flags = platform.machine()
    with contextlib.suppress(OSError):
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith(("flags", "Features")):
                flags = line.split(":", 1)[1]
                break
    cpu = hashlib.sha1(flags.encode()).hexdigest()[:10]
    digest = hashlib.sha1()
    for src in [*_SOURCES, _CSRC / "amx.h"]:  # torch does not see a changed header
        digest.update(src.read_bytes())
    version = re.sub(r"\W", "_", torch.__version__)
    place = hashlib.sha1(str(Path(torch.__file__).resolve().parent).encode()).hexdigest()[:6]
    return f"dqnrobot_fast_path_{cpu}_{digest.hexdigest()[:8]}_torch{version}_{place}"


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


def module() -> Any:
    """The compiled extension (its functions are the kernels), or None where it is not built."""
    return _load()


def ok(*names: str) -> bool:
    """True when the kernels of every named check are built and passed their check here (and,
    for the AMX ones, ``AMX_ENABLED``)."""
    if _load() is None:
        return False
    results = check_results()
    return all(results.get(n) == "ok" and (AMX_ENABLED or n not in _AMX_CHECKS) for n in names)


def check_results() -> dict[str, str]:
    """Each check's outcome, run once per process: ``"ok"``, or why its kernels are not used."""
    global _results
    if _results is None:
        _results = run_checks()
    return _results


def run_checks(warn: bool = True) -> dict[str, str]:
    """Run every kernel beside its reference operators on a probe batch; a kernel that differs
    is reported (one warning line naming it, with ``warn``)."""
    if _load() is None:
        return dict.fromkeys(CHECKS, "not built")
    results = {}
    for name, check in CHECKS.items():
        if name in _AMX_CHECKS and not _module.first_layer_ready():
            results[name] = "no AMX-BF16 on this CPU (or the OS denies the tile state)"
            continue
        if name in _AMX_CHECKS and not cpu_features()["AMX-BF16"]:
            # ONEDNN_MAX_CPU_ISA / ATEN_CPU_CAPABILITY below AMX: the operators the kernel
            # follows are then not oneDNN's AMX ones, so there is nothing to match
            results[name] = "no AMX: capped (ONEDNN_MAX_CPU_ISA, ATEN_CPU_CAPABILITY, DQNROBOT_AMX)"
            continue
        if name.startswith("rmsprop") and not _module.rmsprop_ready():
            results[name] = "this torch has no MKL vmsSqrt to reproduce"
            continue
        try:
            with torch.no_grad():
                differs = check()
        except Exception as e:  # a kernel that raises is not used either
            differs = f"raised {type(e).__name__}: {str(e).strip().splitlines()[0]}"
        results[name] = differs or "ok"
        if differs and warn:
            warnings.warn(
                f"fast-path kernel {name} differs from the PyTorch operators here ({differs}); "
                "using the operators",
                RuntimeWarning,
                stacklevel=2,
            )
    return results


# ---------------------------------------------------------------------------- self-checks
def _same(a: torch.Tensor, b: torch.Tensor) -> bool:
    """Same shape, dtype and bits (so -0 != +0, and NaN == NaN only with the same payload)."""
    if a.shape != b.shape or a.dtype != b.dtype:
        return False
    view = {torch.float32: torch.int32, torch.bfloat16: torch.int16}[a.dtype]
    return torch.equal(a.contiguous().view(view), b.contiguous().view(view))


def _diff(**pairs: tuple[torch.Tensor, torch.Tensor]) -> str:
    """'' when every pair has the same bits, else the names of those that differ."""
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


def _reference_layer(
    x: torch.Tensor, w: torch.Tensor, b: torch.Tensor, grad: torch.Tensor
) -> tuple[torch.Tensor, ...]:
    """relu(max_pool2d(conv2d(x, w, b), 2)) and the gradients autograd gives for ``grad``."""
    with torch.enable_grad():
        leaves = [t.detach().requires_grad_(True) for t in (x, w, b)]
        y = torch.relu(F.max_pool2d(F.conv2d(*leaves), 2))
        y.backward(grad)
    return (y.detach(), *(t.grad for t in leaves))


def _check_pool_relu() -> str:
    # bf16 for the bf16 engine, float32 for the fp32 one: one kernel, templated on the type
    pairs = {}
    for dtype in (torch.bfloat16, torch.float32):
        x = _bf16((7, 32, 23, 43), 1.0, 1, cl=True).to(dtype)
        y, argmax = _module.pool_relu_fwd(x, True)
        grad = _bf16(tuple(y.shape), 1.0, 2, cl=True).to(dtype)
        with torch.enable_grad():
            xr = x.detach().requires_grad_(True)
            yr = torch.relu(F.max_pool2d(xr, 2))
            yr.backward(grad)
        gx = _module.pool_relu_bwd(grad, argmax, x.shape[2], x.shape[3])
        name = str(dtype).removeprefix("torch.")
        pairs[f"forward {name}"] = (y, yr.detach())
        pairs[f"input_grad {name}"] = (gx, xr.grad)
    return _diff(**pairs)


def _check_scale_pixels() -> str:
    pixels = torch.arange(256, dtype=torch.uint8).repeat(2 * 2 * 30 * 50 // 256 + 1)
    pixels = pixels[: 2 * 2 * 30 * 50].reshape(2, 2, 30, 50)
    want = (pixels.to(torch.bfloat16) * SCALE).contiguous(memory_format=_CL)
    return _diff(scaled=(_module.scale_pixels(pixels, pixel_table()), want))


def _check_first_conv() -> str:
    from dqnrobot.agent.engine.ops import first_conv_weight_grad

    pixels = _probe_pixels()
    x = (pixels.to(torch.bfloat16) * SCALE).contiguous(memory_format=_CL)
    w, b = _bf16((32, 2, 8, 8), 0.05, 3, cl=True), _bf16((32,), 0.1, 4)
    grad = _bf16((32, 32, 23, 43), 1.0, 5, cl=True)
    with torch.enable_grad():
        wr, br = w.detach().requires_grad_(True), b.detach().requires_grad_(True)
        F.conv2d(x, wr, br).backward(grad)
    gw, gb = first_conv_weight_grad(grad, pixels, tuple(w.shape), SCALE)
    return _diff(weight_grad=(gw, wr.grad), bias_grad=(gb, br.grad))


def _check_first_layer() -> str:
    pixels = _probe_pixels()
    x = (pixels.to(torch.bfloat16) * SCALE).contiguous(memory_format=_CL)
    w, b = _bf16((32, 2, 8, 8), 0.05, 3, cl=True), _bf16((32,), 0.1, 4)
    y, argmax = _module.first_layer_fwd(pixels, w, b, True)
    grad = _bf16(tuple(y.shape), 0.01, 5, cl=True)
    gw, gb = _module.first_layer_wgrad(pixels, grad, argmax)
    yr, _, gwr, gbr = _reference_layer(x, w, b, grad)
    return _diff(forward=(y, yr), weight_grad=(gw, gwr), bias_grad=(gb, gbr))


def _check_second_layer() -> str:
    x = torch.relu(_bf16((7, 32, 11, 21), 1.0, 6, cl=True))
    w, b = _bf16((32, 32, 8, 8), 0.02, 7, cl=True), _bf16((32,), 0.1, 8)
    y, argmax = _module.second_layer_fwd(x, w, b, True)
    y_only, _ = _module.second_layer_fwd(x, w, b, False)
    grad = _bf16(tuple(y.shape), 0.01, 9, cl=True)
    gc = _module.pool_relu_bwd(grad, argmax, 4, 14)
    gx = _module.second_conv_input_grad(gc, w)
    gw, gb = _module.second_conv_weight_grad(x, gc)
    yr, gxr, gwr, gbr = _reference_layer(x, w, b, grad)
    return _diff(
        forward=(y, yr), forward_no_grad=(y_only, yr), input_grad=(gx, gxr),
        weight_grad=(gw, gwr), bias_grad=(gb, gbr),
    )  # fmt: skip


def _check_linear() -> str:
    pairs = {}
    for m in (1, 7, 32, 128):
        for k, n in ((448, 256), (256, 4)):
            x, w, b = _bf16((m, k), 1.0, m), _bf16((n, k), 0.05, k), _bf16((n,), 0.1, n)
            grad = _bf16((m, n), 0.01, m + n)
            with torch.enable_grad():
                xr, wr = x.detach().requires_grad_(True), w.detach().requires_grad_(True)
                y = F.linear(xr, wr, b)
                y.backward(grad)
            pairs[f"linear_fwd {m}x{k}x{n}"] = (_module.linear_fwd(x, w, b), y.detach())
            pairs[f"mm_tn {m}x{k}x{n}"] = (_module.mm_tn(grad, x), wr.grad)
            pairs[f"mm_nn {m}x{k}x{n}"] = (_module.mm_nn(grad, w), xr.grad)
    return _diff(**pairs)


def _check_rmsprop() -> str:
    """torch's RMSprop and the kernel side by side on awkward data (wide magnitudes, exact
    zeros, tiny and huge averages) for a few steps."""
    g = torch.Generator().manual_seed(0)
    n = 10_001  # not a multiple of 16: the tail path too
    param = torch.randn(n, generator=g)
    opt = torch.optim.RMSprop([param.requires_grad_(True)], lr=0.00025, alpha=0.95, eps=0.01)
    for step in range(3):
        grad = torch.randn(n, generator=g) * torch.logspace(-12, 6, n)
        grad[100:200] = 0.0
        param.grad = grad
        if step == 0:
            opt.step()  # torch creates its state; copy it, with awkward averages
            opt.state[param]["square_avg"].mul_(torch.logspace(-30, 20, n))[:100] = 0.0
            mine_p, mine_s = param.detach().clone(), opt.state[param]["square_avg"].clone()
            continue
        opt.step()
        _module.rmsprop_step(mine_p, grad, mine_s, 0.00025, 0.95, 0.01)
    return _diff(
        param=(mine_p, param.detach()), square_avg=(mine_s, opt.state[param]["square_avg"])
    )


def _check_rmsprop_bf16_grads() -> str:
    """The one pass from bf16 gradients against .grad = 0 + g, torch's step, and .to(bf16), over
    parameters shaped and laid out like the network's."""
    shapes = [(32, 2, 8, 8), (32,), (32, 32, 8, 8), (32,), (256, 448), (256,), (4, 256), (4,)]
    total = sum(torch.Size(s).numel() for s in shapes)
    g = torch.Generator().manual_seed(1)
    ref_p = torch.randn(total, generator=g) * 0.05
    mine_p, mine_g = ref_p.clone(), torch.zeros(total)
    opt = torch.optim.RMSprop([ref_p.requires_grad_(True)], lr=0.00025, alpha=0.95, eps=0.01)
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
        _module.rmsprop_step_bf16_grads(mine_p, mine_g, mine_s, grads, bf16, 0.00025, 0.95, 0.01)
    return _diff(
        param=(mine_p, ref_p.detach()),
        grad=(mine_g, ref_p.grad),
        square_avg=(mine_s, opt.state[ref_p]["square_avg"]),
        bf16_copy=(bf16, ref_p.detach().bfloat16()),
    )


#: Check name -> the check: "" when its kernels give the reference operators' bits on the probe.
CHECKS: dict[str, Callable[[], str]] = {
    "pool_relu": _check_pool_relu,
    "scale_pixels": _check_scale_pixels,
    "first_conv": _check_first_conv,
    "first_layer_amx": _check_first_layer,
    "second_layer_amx": _check_second_layer,
    "linear_amx": _check_linear,
    "rmsprop": _check_rmsprop,
    "rmsprop_bf16_grads": _check_rmsprop_bf16_grads,
}
_AMX_CHECKS = ("first_layer_amx", "second_layer_amx", "linear_amx")

_pixel_tables: dict[float, torch.Tensor] = {}


def pixel_table(scale: float = SCALE) -> torch.Tensor:
    """The 256 bf16 values ``uint8.to(bf16) * scale`` takes, computed by those very torch ops,
    so a kernel that looks them up writes the bits the operators would."""
    if scale not in _pixel_tables:
        _pixel_tables[scale] = torch.arange(256, dtype=torch.uint8).to(torch.bfloat16) * scale
    return _pixel_tables[scale]
