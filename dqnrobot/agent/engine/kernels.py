"""The CPU engine's C++ kernels (``csrc/``): their build and the loaded extension.

The kernels are compiled with ``torch.utils.cpp_extension`` the first time a process needs them
(about a minute on 2 cores, then cached by torch under ``TORCH_EXTENSIONS_DIR``, by default
``~/.cache/torch_extensions``), under a name that carries the CPU's instruction sets, the
sources' digest and the torch version. Where that cannot happen (no C++ compiler, or
``DQNROBOT_KERNELS=0``) the PyTorch operators run instead, with one warning when a build failed.
Loading takes :func:`guard_build_lock` first, so that a process killed mid-build leaves no lock
for every later one to wait on.

Which of the kernels run is decided by their self-checks (engine/checks.py: ``checks.ok``).
Below the loader, the two helpers that both the self-checks and the layers (engine/ops.py)
call: :func:`pixel_table` and :func:`first_conv_weight_grad`.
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
from pathlib import Path
from typing import Any

import torch

from dqnrobot.agent.engine import switches

_CSRC = Path(__file__).with_name("csrc")
_SOURCES = [
    _CSRC / n
    for n in (
        "fast_path.cpp",
        "first_layer_amx.cpp",
        "second_conv_amx.cpp",
        "linear_amx.cpp",
        "rmsprop.cpp",
        "pooled_grads.cpp",
    )
]
#: False: never build or use the kernels (``DQNROBOT_KERNELS=0``; tests switch it to compare).
ENABLED = switches.on("DQNROBOT_KERNELS")
#: The scale of the network's input layer (QNetwork's 1 / 255).
SCALE = 1.0 / 255.0
_CL = torch.channels_last

_module: Any = None
_tried = False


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
            guard_build_lock()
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
    folder would each rewrite the other's, and ninja would then rebuild (about a minute) in every
    process of the other venv (seen: a checkout's test run and a study run from another
    checkout)."""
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
    # The first build takes about a minute with nothing on screen (a progress bar would sit at 0):
    # say why.
    try:
        from torch.utils.cpp_extension import _get_build_directory

        built = (Path(_get_build_directory(name, verbose=False)) / f"{name}.so").is_file()
    except Exception:  # a private helper of torch's: if it moved, just say nothing
        return
    if not built:
        print(
            "dqnrobot: compiling the fast path's CPU kernels (once per machine, about a minute)...",
            file=sys.stderr,
            flush=True,
        )


def module() -> Any:
    """The compiled extension (its functions are the kernels), or None where it is not built."""
    return _load()


def binary() -> Path | None:
    """The file of the loaded extension (the built ``.so``), or None where none is loaded."""
    path = getattr(_load(), "__file__", None)
    return Path(path) if path else None


# ---------------------------------------------------------------------------- build lock
class _FlockBaton:
    """torch's ``FileBaton`` (the lock around a C++ extension's build) on ``flock``: torch's own
    is a file that exists while someone builds, so a process killed in that second (SIGKILL at a
    random moment) leaves it behind and every later run waits for it forever. An flock dies with
    its process. The ``lock`` file is still made while held, for processes without this baton;
    one found while holding the flock is a dead process's and is removed."""

    def __init__(self, lock_file_path: str, *args: Any, **kwargs: Any) -> None:
        self.lock_file_path = lock_file_path
        self.fd: int | None = None

    def _open(self) -> int:
        return os.open(f"{self.lock_file_path}.flock", os.O_RDWR | os.O_CREAT, 0o644)

    def try_acquire(self) -> bool:
        import fcntl

        fd = self._open()
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            os.close(fd)
            return False
        Path(self.lock_file_path).unlink(missing_ok=True)  # a killed builder's
        os.close(os.open(self.lock_file_path, os.O_CREAT | os.O_WRONLY, 0o644))
        self.fd = fd
        return True

    def wait(self) -> None:
        import fcntl

        fd = self._open()
        try:
            fcntl.flock(fd, fcntl.LOCK_EX)  # until the builder is done, or dead
        finally:
            os.close(fd)

    def release(self) -> None:
        if self.fd is not None:
            Path(self.lock_file_path).unlink(missing_ok=True)
            os.close(self.fd)  # drops the flock
            self.fd = None


def guard_build_lock() -> None:
    """Make torch's extension builds (these kernels, built or checked on first use in every
    process) safe against a process killed mid-build: torch's ``FileBaton`` becomes
    :class:`_FlockBaton`. Idempotent; the loader takes it before it builds or loads."""
    try:
        import torch.utils.cpp_extension as cpp_extension
    except ImportError:  # pragma: no cover - torch always has it
        return
    if hasattr(cpp_extension, "FileBaton"):
        # ignore: a duck-typed stand-in (try_acquire, wait, release), not a FileBaton subclass
        cpp_extension.FileBaton = _FlockBaton  # type: ignore[misc, assignment]


# ---------------------------------------------------------------------------- helpers
_pixel_tables: dict[float, torch.Tensor] = {}


def pixel_table(scale: float = SCALE) -> torch.Tensor:
    """The 256 bf16 values ``uint8.to(bf16) * scale`` takes, computed by those very torch ops,
    so a kernel that looks them up writes the bits the operators would."""
    if scale not in _pixel_tables:
        _pixel_tables[scale] = torch.arange(256, dtype=torch.uint8).to(torch.bfloat16) * scale
    return _pixel_tables[scale]


def first_conv_weight_grad(
    grad: torch.Tensor, pixels: torch.Tensor, weight_shape: tuple[int, ...], scale: float
) -> tuple[torch.Tensor, torch.Tensor]:
    """Weight and bias gradients of ``conv2d(pixels * scale, w, b)`` for the output gradient
    ``grad``, taken over the row-unfolded pixels."""
    out_ch, in_ch, kh, kw = weight_shape
    # rows[b, c * kw + j, y, x] = pixel[b, c, y, x + j] * scale: conv(rows, w_rows) with
    # w_rows[o, c * kw + j, i, 0] = w[o, c, i, j] is the same sum as conv(x, w).
    rows = module().unfold_rows(pixels, pixel_table(scale), kw)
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
