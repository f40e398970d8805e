"""What every family's search shares: the probes, the operator run on one thread with the
oneDNN implementations it ran, the candidates counted against its output, the results, and the
bias gradients' search (the same for both convolutions).
"""

from __future__ import annotations

import contextlib
import ctypes
import itertools
import os
import sys
import tempfile
import time
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch
import torch.nn.functional as F

from dqnrobot.agent.engine.cpuinfo import cpu_flags
from dqnrobot.agent.engine.orders.arithmetic import Step, Term, evaluate, mismatches, running, tiles

_CL = torch.channels_last
#: The paper's minibatch: oneDNN's order of the first conv's weight-gradient sums is the one it
#: takes at this batch size (at B = 7 one weight of 4,096 differs, speed.md).
BATCH = 32


@dataclass
class Candidate:
    """One order of the sums and how many outputs it gets wrong.

    Attributes:
        label: the order in words.
        documented: True for the order the kernel follows (docs/choices/speed.md).
        mismatches: outputs whose bf16 bits differ from the operator's.
    """

    label: str
    documented: bool
    mismatches: int = -1


@dataclass
class FamilyResult:
    """The outcome of one kernel family's search.

    Attributes:
        family: e.g. ``"conv1 forward"``.
        kernel: the project's kernel that follows the order.
        operator: the PyTorch operator it replaces, whose bits it must give.
        onednn: the oneDNN implementations the operator ran (``ONEDNN_VERBOSE``), if known.
        outputs: outputs compared per candidate.
        candidates: the orders tried, the documented one among them.
        note: anything else the search found (e.g. a second operator that disagrees).
        seconds: wall time of the search.
    """

    family: str
    kernel: str
    operator: str
    onednn: list[str]
    outputs: int
    candidates: list[Candidate]
    note: str = ""
    seconds: float = 0.0

    @property
    def documented(self) -> Candidate:
        """The documented candidate."""
        return next(c for c in self.candidates if c.documented)

    @property
    def confirmed(self) -> bool:
        """True when the documented order gives the operator's bits on every output."""
        return self.documented.mismatches == 0

    @property
    def matching(self) -> list[Candidate]:
        """Every candidate with no mismatch."""
        return [c for c in self.candidates if c.mismatches == 0]


@dataclass
class Probe:
    """Random probe operands from one generator, at the network's shapes."""

    gen: torch.Generator = field(default_factory=lambda: torch.Generator().manual_seed(0))

    def bf16(self, shape: tuple[int, ...], scale: float, cl: bool = False) -> torch.Tensor:
        t = (torch.randn(shape, generator=self.gen) * scale).to(torch.bfloat16)
        return t.contiguous(memory_format=_CL) if cl else t

    def pixels(self, batch: int) -> torch.Tensor:
        return torch.randint(0, 256, (batch, 2, 30, 50), dtype=torch.uint8, generator=self.gen)

    def cancelling(self, shape: tuple[int, ...], scale: float) -> torch.Tensor:
        """A bf16 channels-last output gradient whose second half of images is the first half
        negated but for one small residual per image and channel: each channel's exact sum is
        small against the running sums on the way, so the rounding of the fp32 additions
        reaches the bf16 result and the orders of a bias gradient (32 outputs) tell apart."""
        g = self.bf16(shape, scale)
        half = shape[0] // 2
        g[half : 2 * half] = -g[:half]
        g[:, :, 0, 0] = self.bf16((shape[0], shape[1]), scale / 2**14)
        return g.contiguous(memory_format=_CL)

    def grad(self, shape: tuple[int, ...], scale: float, kind: str) -> torch.Tensor:
        """An output gradient: ``"dense"`` random, ``"cancelling"`` (above), or ``"pooled"``: the
        cancelling one with one column of each pair (2p, 2p + 1) zeroed, the same in both
        halves, as pool_relu_bwd hands the convolutions their gradient (the pair lies in one 2x2
        window, whose gradient goes to one element); pair 0 keeps the residual's column."""
        if kind == "dense":
            return self.bf16(shape, scale, cl=True)
        g = self.cancelling(shape, scale)
        if kind == "cancelling":
            return g
        if kind != "pooled":
            raise ValueError(f"unknown gradient kind {kind!r}")
        b, c, h, w = shape
        odd = torch.randint(0, 2, (b, c, h, (w + 1) // 2), generator=self.gen).bool()
        odd[..., 0] = False
        odd[b // 2 : 2 * (b // 2)] = odd[: b // 2]
        keep = odd.repeat_interleave(2, dim=3)[..., :w] == (torch.arange(w) % 2 == 1)
        return (g * keep).contiguous(memory_format=_CL)


def as_fp32(t: torch.Tensor) -> np.ndarray:
    """A bf16 tensor's values as a C-contiguous float32 array (exact)."""
    return t.float().contiguous().numpy()


# ---------------------------------------------------------------------------- the operator
@contextlib.contextmanager
def _stdout_into(path: Path) -> Iterator[None]:
    """File descriptor 1 (where oneDNN's C code prints its verbose lines) into ``path``."""
    libc = ctypes.CDLL(None)
    sys.stdout.flush()
    libc.fflush(None)
    saved = os.dup(1)
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC)
    os.dup2(fd, 1)
    os.close(fd)
    try:
        yield
    finally:
        libc.fflush(None)
        os.dup2(saved, 1)
        os.close(saved)


#: The oneDNN primitives whose implementation names a family's line reports (not reorders).
_TRACED = ("convolution", "matmul", "inner_product")


def run_operator(fn: Callable[..., Any]) -> tuple[Any, list[str]]:
    """``fn()`` on one torch thread, and the oneDNN implementations it ran (convolutions and
    matmuls, in order of first use; empty where the verbose log cannot be read)."""
    # (Callable[..., Any]: called with no arguments, but mypy cannot match a lambda that binds
    # loop variables as default arguments to Callable[[], Any])
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        with torch.no_grad():
            fn()  # once to warm up: the traced call is the second, as in training
        impls: list[str] = []
        try:
            with tempfile.TemporaryDirectory() as tmp:
                log = Path(tmp) / "onednn.log"
                with (
                    _stdout_into(log),
                    torch.backends.mkldnn.verbose(torch.backends.mkldnn.VERBOSE_ON),
                    torch.no_grad(),
                ):
                    out = fn()
                lines = log.read_text(errors="replace").splitlines()
        except OSError:
            with torch.no_grad():
                out = fn()
            lines = []
        for line in lines:
            parts = line.split(",")
            if parts[0] != "onednn_verbose" or "exec" not in parts:
                continue
            i = parts.index("exec")
            kind, impl = parts[i + 2 : i + 3], parts[i + 3 : i + 4]
            if kind and impl and kind[0] in _TRACED and impl[0] not in impls:
                impls.append(impl[0])
        return out, impls
    finally:
        torch.set_num_threads(threads)


def unavailable() -> str:
    """'' where the search means something here (oneDNN's bf16 AMX kernels), else why not."""
    if not torch.backends.mkldnn.is_available():
        return "this torch has no oneDNN"
    if not torch.ops.mkldnn._is_mkldnn_bf16_supported():
        return "oneDNN has no bf16 path on this CPU"
    if "amx_bf16" not in cpu_flags():
        return (
            "no AMX-BF16 on this CPU: oneDNN runs other kernels (other orders) and the AMX "
            "kernels are not used"
        )
    return ""


def search(
    family: str,
    kernel: str,
    operator: str,
    want: torch.Tensor,
    impls: list[str],
    plans: Sequence[tuple[str, bool, Callable[[], np.ndarray]]],
    note: str = "",
    t0: float | None = None,
) -> FamilyResult:
    """Run every candidate (label, documented, its fp32 result) against ``want``."""
    t0 = time.perf_counter() if t0 is None else t0
    candidates = []
    for label, documented, compute in plans:
        candidates.append(Candidate(label, documented, mismatches(want, compute())))
    return FamilyResult(
        family, kernel, operator, impls, want.numel(), candidates, note, time.perf_counter() - t0
    )


# ---------------------------------------------------------------------------- convolutions
def conv_forward(
    x: torch.Tensor, w: torch.Tensor, b: torch.Tensor
) -> tuple[torch.Tensor, list[str], Term, np.ndarray]:
    """``F.conv2d(x, w, b)`` run as the operator (its output and the oneDNN implementations it
    ran), its terms (``(c, ky, kx)`` -> that tap's products, one per output) and the bias as the
    outputs broadcast it."""
    want, impls = run_operator(lambda: F.conv2d(x, w, b))
    X, W = as_fp32(x), as_fp32(w)
    oh, ow = want.shape[2:]

    def term(k: tuple[int, int, int]) -> np.ndarray:
        c, ky, kx = k
        return X[:, None, c, ky : ky + oh, kx : kx + ow] * W[None, :, c, ky, kx, None, None]

    return want, impls, term, as_fp32(b)[None, :, None, None]


def taps(channels: int, order: str) -> list[tuple[int, int, int]]:
    """The ``(c, ky, kx)`` terms of an 8x8 convolution over ``channels`` in ``order``, the
    outermost first: ``"yxc"`` = ky, then kx, then the channel."""
    ranges = {"y": range(8), "x": range(8), "c": range(channels)}
    return [
        (t[order.index("c")], t[order.index("y")], t[order.index("x")])
        for t in itertools.product(*(ranges[axis] for axis in order))
    ]


def bias_search(
    family: str,
    kernel: str,
    probe: tuple[np.ndarray, torch.Tensor],
    pooled: tuple[np.ndarray, torch.Tensor],
    impls: list[str],
    t0: float,
) -> FamilyResult:
    """The bias gradient's candidates over ``G[b, oh, ow, o]``, a cancelling output gradient,
    and the kernels' own order also over a pooled one (``Probe.grad``)."""

    def plans(G: np.ndarray) -> dict[str, list[Step]]:
        nb, nh, nw, _ = G.shape
        pairs = 2 * ((nw + 1) // 2)
        flat = [(b, oh, ow) for b in range(nb) for oh in range(nh) for ow in range(nw)]
        odd_first = [
            (b, oh, ow ^ 1)
            for b in range(nb) for oh in range(nh) for ow in range(pairs) if ow ^ 1 < nw
        ]  # fmt: skip
        by_column = [(b, oh, ow) for b in range(nb) for ow in range(nw) for oh in range(nh)]
        per_image = [
            ("part", running([(b, oh, ow) for oh in range(nh) for ow in range(nw)]))
            for b in range(nb)
        ]
        rows = [(b, oh) for b in range(nb) for oh in range(nh)]
        tile_rows = [s for b, oh in rows for s in tiles([(b, oh, ow) for ow in range(nw)], pairs)]
        return {
            _BIAS_DOC: running(odd_first),
            _BIAS_KERNEL: running(flat),
            "zero then added per image": per_image,
            "(image, column, row)": running(by_column),
            "a tile op per row (column pairs)": tile_rows,
        }

    G, want = probe
    shape = (G.shape[3],)
    candidates = [
        Candidate(label, label == _BIAS_DOC, mismatches(want, evaluate(plan, G.__getitem__, shape)))
        for label, plan in plans(G).items()
    ]
    Gp, want_pooled = pooled
    kernel_order = plans(Gp)[_BIAS_KERNEL]
    differ = mismatches(want_pooled, evaluate(kernel_order, Gp.__getitem__, shape))
    note = (
        f"on a pooled gradient (one nonzero per column pair, what the kernel gets) the kernel's "
        f"order differs in {differ}"
    )
    return FamilyResult(
        family, kernel, "aten.convolution_backward", impls, want.numel(), candidates, note,
        time.perf_counter() - t0,
    )  # fmt: skip


#: oneDNN's order of a bias gradient (brgconv_bwd_w), as VDPBF16PS of the output gradient's
#: column pairs with ones sums: the odd column, then the even one, into the running sum.
_BIAS_DOC = "one running sum over (image, row, column pair), a pair's odd column first"
#: The kernels' order (first_layer_amx.cpp, second_conv_amx.cpp): even column first, the same
#: bits where one column of each pair is zero, as a pooled gradient has it.
_BIAS_KERNEL = "the kernels' order, one running sum (image, row, column), even column first"
