"""`dqnrobot bench orders`: find, by experiment, the order in which oneDNN sums each product the AMX
kernels replace, so that a torch upgrade that changes it is seen (docs/choices/speed.md).

The AMX kernels (``agent/engine/csrc/*_amx.cpp``) give oneDNN's bits because they sum in the
order of particular oneDNN kernels. bf16 x bf16 products are exact in fp32, so only the order and
grouping of the fp32 additions decides the bits. Each function below (one per kernel family):

1. computes the reference with the PyTorch operator the kernel replaces: bf16 operands, the
   oneDNN path of this CPU, one thread, on a random probe batch at the network's shapes, and
   records which oneDNN implementation ran (``ONEDNN_VERBOSE``);
2. recomputes it in plain numpy float32 arithmetic for each candidate order of a short list:
   the documented one, the rejected ones that speed.md names, a plain running sum;
3. counts, per candidate, the outputs whose bf16 bits differ from the reference.

The arithmetic of one AMX tile op (``TDPBF16PS``): Intel's pseudo-code keeps one fp32 sum per
bf16 lane and adds the two lanes at the end, and that is what this CPU computes (measured against
the instruction's fp32 accumulators when this module was written; the searches confirm it, as
the documented orders match on every output under this model and a plain running sum matches
nowhere): the products of the even K positions of the op (the low bf16 of each VNNI pair) are
summed in one fp32 running sum from zero, those of the odd positions in another, and the
accumulator gets ``acc + (even + odd)``, each addition rounded to nearest even. So the number of
K values per tile op matters, not only their order. ``VDPBF16PS`` (AVX512-BF16) adds a pair's
odd product, then its even one, to the accumulator; oneDNN's bias gradients sum like it, as a
dot product of the output gradient's column pairs with ones. (The instructions flush denormals,
which the probes' magnitudes never produce.)

A plan, the order a candidate sums in, is a list of steps over term ids (one id = one product
per output, e.g. a (channel, tap) of a convolution); ``None`` is a zero padding slot:

    ("tile", (id, id, ...))   one tile op: acc + (sum of the even slots + sum of the odd slots)
    ("add", id)               acc + the term: a plain fp32 running sum
    ("part", [steps])         the steps summed from zero, then added to acc

The reductions keep their real length (K decides the order); only the batch is a probe's.
"""

from __future__ import annotations

import contextlib
import ctypes
import os
import re
import sys
import tempfile
import time
from collections.abc import Callable, Hashable, Iterable, Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch
import torch.nn.functional as F

from dqnrobot.errors import DqnRobotError

_CL = torch.channels_last
#: The scale of the network's input layer (QNetwork's 1 / 255).
_SCALE = 1.0 / 255.0
#: The paper's minibatch: oneDNN's order of the first conv's weight-gradient sums is the one it
#: takes at this batch size (at B = 7 one weight of 4,096 differs, speed.md).
BATCH = 32

Step = tuple[str, Any]
Term = Callable[[Hashable], np.ndarray]


# ---------------------------------------------------------------------------- results
@dataclass
class Candidate:
    """One order of the sums and how many outputs it gets wrong.

    Attributes:
        label: the order in words.
        documented: True for the order the kernel follows (docs/choices/speed.md).
        mismatches: outputs whose bf16 bits differ from the reference's.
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
        reference: the PyTorch operator it replaces (the reference).
        onednn: the oneDNN implementations the reference ran (``ONEDNN_VERBOSE``), if known.
        outputs: outputs compared per candidate.
        candidates: the orders tried, the documented one among them.
        note: anything else the search found (e.g. a second reference that disagrees).
        seconds: wall time of the search.
    """

    family: str
    kernel: str
    reference: str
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
        """True when the documented order gives the reference's bits on every output."""
        return self.documented.mismatches == 0

    @property
    def matching(self) -> list[Candidate]:
        """Every candidate with no mismatch."""
        return [c for c in self.candidates if c.mismatches == 0]


@dataclass
class _Probe:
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


def _np(t: torch.Tensor) -> np.ndarray:
    """A bf16 tensor's values as a C-contiguous float32 array (exact)."""
    return t.float().contiguous().numpy()


# ---------------------------------------------------------------------------- the arithmetic
def _tile(slots: Sequence[Hashable | None], term: Term, shape: tuple[int, ...]) -> np.ndarray:
    """One TDPBF16PS's contribution: even slots and odd slots in two running sums, then added."""
    even, odd = np.zeros(shape, np.float32), np.zeros(shape, np.float32)
    for i, slot in enumerate(slots):
        if slot is not None:  # a zero slot adds +-0: no bit changes
            np.add(odd if i % 2 else even, term(slot), out=odd if i % 2 else even)
    return even + odd


def evaluate(
    steps: Iterable[Step], term: Term, shape: tuple[int, ...], start: np.ndarray | None = None
) -> np.ndarray:
    """The fp32 sum a plan computes (module docstring), from ``start`` (default zeros).

    Args:
        steps: the plan.
        term: term id -> the exact fp32 products of that term, one per output (``shape``).
        shape: the outputs' shape.
        start: the accumulators' start value (broadcast to ``shape``).
    """
    acc = np.zeros(shape, np.float32)
    if start is not None:
        acc += start  # 0 + x = x exactly
    for kind, arg in steps:
        if kind == "add":
            np.add(acc, term(arg), out=acc)
        elif kind == "tile":
            np.add(acc, _tile(arg, term, shape), out=acc)
        elif kind == "part":
            np.add(acc, evaluate(arg, term, shape), out=acc)
        else:
            raise ValueError(f"unknown step {kind!r}")
    return acc


def tiles(order: Sequence[Hashable | None], per_op: int) -> list[Step]:
    """``order`` in tile ops of ``per_op`` bf16 values each, the last one zero padded."""
    steps = []
    for i in range(0, len(order), per_op):
        chunk = list(order[i : i + per_op])
        steps.append(("tile", tuple(chunk + [None] * (per_op - len(chunk)))))
    return steps


def running(order: Iterable[Hashable | None]) -> list[Step]:
    """``order`` as one plain fp32 running sum."""
    return [("add", t) for t in order if t is not None]


def mismatches(reference: torch.Tensor, fp32: np.ndarray) -> int:
    """Outputs where ``fp32`` rounded to bf16 (nearest even, as the kernels and oneDNN round)
    differs in any bit from the bf16 ``reference``."""
    mine = torch.from_numpy(np.ascontiguousarray(fp32)).to(torch.bfloat16)
    want = reference.contiguous()
    if mine.shape != want.shape:
        raise ValueError(f"shapes differ: {tuple(mine.shape)} vs {tuple(want.shape)}")
    return int((mine.view(torch.int16) != want.view(torch.int16)).sum())


# ---------------------------------------------------------------------------- the reference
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


def _reference(fn: Callable[[], Any]) -> tuple[Any, list[str]]:
    """``fn()`` on one torch thread, and the oneDNN implementations it ran (convolutions and
    matmuls, in order of first use; empty where the verbose log cannot be read)."""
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
    flags: set[str] = set()
    with contextlib.suppress(OSError):
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("flags"):
                flags = set(line.split(":", 1)[1].split())
                break
    if "amx_bf16" not in flags:
        return (
            "no AMX-BF16 on this CPU: oneDNN runs other kernels (other orders) and the AMX "
            "kernels are not used"
        )
    return ""


def _search(
    family: str,
    kernel: str,
    reference: str,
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
        family, kernel, reference, impls, want.numel(), candidates, note, time.perf_counter() - t0
    )


# ---------------------------------------------------------------------------- first conv
def conv1_forward(batch: int = BATCH, seed: int = 0) -> FamilyResult:
    """The first conv's forward (``first_layer_fwd``): ``F.conv2d`` of the scaled uint8 frames,
    2 x 30 x 50, with 32 @ 8x8 weights and a bias; K = 128 = (2 channels, 8 x 8 taps).

    Args:
        batch: probe images (the outputs that differ are rare, ~1e-5: keep the paper's 32).
        seed: the probe's seed.
    """
    t0 = time.perf_counter()
    p = _Probe(torch.Generator().manual_seed(seed))
    x = (p.pixels(batch).to(torch.bfloat16) * _SCALE).contiguous(memory_format=_CL)
    w, b = p.bf16((32, 2, 8, 8), 0.05, cl=True), p.bf16((32,), 0.1)
    want, impls = _reference(lambda: F.conv2d(x, w, b))
    X, W, B = _np(x), _np(w), _np(b)[None, :, None, None]
    shape = tuple(want.shape)

    def term(k: Hashable) -> np.ndarray:
        c, ky, kx = k
        return X[:, None, c, ky : ky + 23, kx : kx + 43] * W[None, :, c, ky, kx, None, None]

    yxc = [(c, ky, kx) for ky in range(8) for kx in range(8) for c in range(2)]
    cyx = [(c, ky, kx) for c in range(2) for ky in range(8) for kx in range(8)]
    plans = [
        ("(ky, kx, c), 16 per tile op, bias last", True,
         lambda: evaluate(tiles(yxc, 16), term, shape) + B),
        ("(ky, kx, c), 32 per tile op", False, lambda: evaluate(tiles(yxc, 32), term, shape) + B),
        ("bias first", False, lambda: evaluate(tiles(yxc, 16), term, shape, start=B)),
        ("(c, ky, kx), 16 per tile op", False, lambda: evaluate(tiles(cyx, 16), term, shape) + B),
        ("one running sum (ky, kx, c)", False, lambda: evaluate(running(yxc), term, shape) + B),
    ]  # fmt: skip
    return _search("conv1 forward", "first_layer_fwd", "F.conv2d", want, impls, plans, t0=t0)


def _conv1_backward_probe(
    batch: int, seed: int, kind: str = "dense"
) -> tuple[np.ndarray, np.ndarray, torch.Tensor, torch.Tensor, list[str], str]:
    """The first conv's weight and bias gradients as ``ops.first_conv_weight_grad`` takes them
    (``aten.convolution_backward`` of the 8x1 conv over the 16 row-unfolded channels), for an
    output gradient of ``kind`` (``_Probe.grad``), and the operands in the layout the plans
    read."""
    p = _Probe(torch.Generator().manual_seed(seed + 1))
    x = (p.pixels(batch).to(torch.bfloat16) * _SCALE).contiguous(memory_format=_CL)
    grad = p.grad((batch, 32, 23, 43), 0.01, kind)
    # rows[b, c * 8 + j, y, x] = x[b, c, y, x + j] (what kernels.unfold_rows writes)
    rows = torch.stack([x[:, :, :, j : j + 43] for j in range(8)], dim=2)
    rows = rows.reshape(batch, 16, 30, 43).contiguous(memory_format=_CL)
    shape_only = torch.empty((32, 16, 8, 1), dtype=torch.bfloat16, memory_format=_CL)

    def reference() -> tuple[torch.Tensor, torch.Tensor]:
        _, gw, gb = torch.ops.aten.convolution_backward(
            grad, rows, shape_only, [32], [1, 1], [0, 0], [1, 1], False, [0, 0], 1,
            [False, True, True],
        )  # fmt: skip
        return gw, gb

    def reference_8x8() -> torch.Tensor:
        # The 8x8 conv's own weight gradient, which the kernels' self-check compares with
        w8 = torch.zeros((32, 2, 8, 8), dtype=torch.bfloat16).contiguous(memory_format=_CL)
        with torch.enable_grad():
            w8.requires_grad_(True)
            F.conv2d(x, w8, None).backward(grad)
        return w8.grad

    (gw, gb), impls = _reference(reference)
    gw8, _ = _reference(reference_8x8)
    unfolded = gw.reshape(32, 2, 8, 8).permute(0, 1, 3, 2)  # (o, c, j, kh) -> (o, c, kh, kw)
    differ = mismatches(gw8, _np(unfolded))
    note = (
        "the 8x8 conv's own weight gradient (another oneDNN kernel) has the same bits"
        if differ == 0
        else f"the 8x8 conv's own weight gradient (another oneDNN kernel) differs from it in "
        f"{differ} weights"
    )
    G = np.ascontiguousarray(_np(grad).transpose(0, 2, 3, 1))  # [b, oh, ow, o]
    R = np.ascontiguousarray(_np(rows).transpose(0, 3, 1, 2))  # [b, ow, m, y]
    return G, R, gw[..., 0], gb, impls, note


def conv1_weight_grad(batch: int = BATCH, seed: int = 0) -> FamilyResult:
    """The first conv's weight gradient (``first_layer_wgrad``), over the row-unfolded input:
    ``dW[o, m, kh] = sum over (image, row oh, column ow) of dY[o, oh, ow] * rows[m, oh + kh, ow]``,
    K = batch x 23 x 43.

    Args:
        batch: probe images (oneDNN's order depends on it: keep the paper's 32).
        seed: the probe's seed.
    """
    t0 = time.perf_counter()
    G, R, want, _, impls, note = _conv1_backward_probe(batch, seed)
    shape = (32, 16, 8)

    def term(k: Hashable) -> np.ndarray:
        b, oh, ow = k
        return G[b, oh, ow][:, None, None] * R[b, ow, None, :, oh : oh + 8]

    def cols(b: int, oh: int, split: Sequence[int]) -> list[Step]:
        # the 43 columns padded to 44, in pairs, ``split`` pairs per tile op
        ids: list[Hashable | None] = [(b, oh, ow) for ow in range(43)] + [None]
        steps, i = [], 0
        for pairs in split:
            steps += tiles(ids[i : i + 2 * pairs], 2 * pairs)
            i += 2 * pairs
        return steps

    def carried(split: Sequence[int]) -> list[Step]:
        return [s for b in range(nb) for oh in range(23) for s in cols(b, oh, split)]

    def per_image(split: Sequence[int]) -> list[Step]:
        return [("part", [s for oh in range(23) for s in cols(b, oh, split)]) for b in range(nb)]

    nb = len(G)
    flat = [(b, oh, ow) for b in range(nb) for oh in range(23) for ow in range(43)]
    plans = [
        ("accumulators carried across images, per row 11 + 11 column pairs per tile op", True,
         lambda: evaluate(carried((11, 11)), term, shape)),
        ("16 + 6 pairs per tile op", False, lambda: evaluate(carried((16, 6)), term, shape)),
        ("zero then added per image", False, lambda: evaluate(per_image((11, 11)), term, shape)),
        ("one running sum (image, row, column)", False,
         lambda: evaluate(running(flat), term, shape)),
    ]  # fmt: skip
    return _search(
        "conv1 weight gradient", "first_layer_wgrad", "aten.convolution_backward (8x1 over 16 "
        "row-unfolded channels)", want, impls, plans, note=note, t0=t0,
    )  # fmt: skip


def conv1_bias_grad(batch: int = BATCH, seed: int = 0) -> FamilyResult:
    """The first conv's bias gradient (``first_layer_wgrad``): ``db[o] = sum over (image, row,
    column) of dY[o, oh, ow]``, K = batch x 23 x 43; oneDNN computes it with the weight gradient.

    Args:
        batch: probe images.
        seed: the probe's seed.
    """
    t0 = time.perf_counter()
    G, _, _, want, impls, _ = _conv1_backward_probe(batch, seed, "cancelling")
    Gp, _, _, want_pooled, _, _ = _conv1_backward_probe(batch, seed, "pooled")
    return _bias_search(
        "conv1 bias gradient", "first_layer_wgrad", (G, want), (Gp, want_pooled), impls, t0
    )


def _bias_search(
    family: str,
    kernel: str,
    probe: tuple[np.ndarray, torch.Tensor],
    pooled: tuple[np.ndarray, torch.Tensor],
    impls: list[str],
    t0: float,
) -> FamilyResult:
    """The bias gradient's candidates over ``G[b, oh, ow, o]``, a cancelling output gradient,
    and the kernels' own order also over a pooled one (``_Probe.grad``)."""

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


# ---------------------------------------------------------------------------- second conv
def conv2_forward(batch: int = BATCH, seed: int = 0) -> FamilyResult:
    """The second conv's forward (``second_layer_fwd``): ``F.conv2d`` of a ReLU'd 32 x 11 x 21
    input with 32 @ 8x8 weights and a bias; K = 2,048 = (32 channels, 8 x 8 taps).

    Args:
        batch: probe images.
        seed: the probe's seed.
    """
    t0 = time.perf_counter()
    p = _Probe(torch.Generator().manual_seed(seed + 2))
    x = torch.relu(p.bf16((batch, 32, 11, 21), 1.0, cl=True))
    w, b = p.bf16((32, 32, 8, 8), 0.02, cl=True), p.bf16((32,), 0.1)
    want, impls = _reference(lambda: F.conv2d(x, w, b))
    X, W, B = _np(x), _np(w), _np(b)[None, :, None, None]
    shape = tuple(want.shape)

    def term(k: Hashable) -> np.ndarray:
        c, ky, kx = k
        return X[:, None, c, ky : ky + 4, kx : kx + 14] * W[None, :, c, ky, kx, None, None]

    yxc = [(c, ky, kx) for ky in range(8) for kx in range(8) for c in range(32)]
    xyc = [(c, ky, kx) for kx in range(8) for ky in range(8) for c in range(32)]
    cyx = [(c, ky, kx) for c in range(32) for ky in range(8) for kx in range(8)]
    plans = [
        ("taps (ky, kx) ascending, ky outer, a tap's 32 channels in one tile op, bias last", True,
         lambda: evaluate(tiles(yxc, 32), term, shape) + B),
        ("kx outer", False, lambda: evaluate(tiles(xyc, 32), term, shape) + B),
        ("two tile ops of 16 channels", False, lambda: evaluate(tiles(yxc, 16), term, shape) + B),
        ("bias first", False, lambda: evaluate(tiles(yxc, 32), term, shape, start=B)),
        ("(c, ky, kx), 32 per tile op", False, lambda: evaluate(tiles(cyx, 32), term, shape) + B),
    ]  # fmt: skip
    return _search("conv2 forward", "second_layer_fwd", "F.conv2d", want, impls, plans, t0=t0)


def conv2_input_grad(batch: int = BATCH, seed: int = 0) -> FamilyResult:
    """The second conv's input gradient (``second_conv_input_grad``):
    ``aten.convolution_backward`` (input only), which oneDNN runs as a forward conv of the
    7-padded output gradient with the flipped kernel; K = 2,048 = (32 output channels, 8 x 8
    taps).

    Args:
        batch: probe images.
        seed: the probe's seed.
    """
    t0 = time.perf_counter()
    p = _Probe(torch.Generator().manual_seed(seed + 3))
    x = torch.relu(p.bf16((batch, 32, 11, 21), 1.0, cl=True))  # only its shape is read
    w = p.bf16((32, 32, 8, 8), 0.02, cl=True)
    grad = p.bf16((batch, 32, 4, 14), 0.01, cl=True)
    want, impls = _reference(
        lambda: torch.ops.aten.convolution_backward(
            grad, x, w, None, [1, 1], [0, 0], [1, 1], False, [0, 0], 1, [True, False, False]
        )[0]
    )
    Gp = np.pad(_np(grad), ((0, 0), (0, 0), (7, 7), (7, 7)))  # (B, O, 18, 28)
    W = _np(w)
    shape = tuple(want.shape)

    def term(k: Hashable) -> np.ndarray:
        o, ky, kx = k
        return (
            Gp[:, None, o, 7 - ky : 18 - ky, 7 - kx : 28 - kx] * W[None, o, :, ky, kx, None, None]
        )

    def taps(ky_desc: bool, kx_desc: bool, kx_outer: bool = False) -> list[Hashable]:
        ys = range(7, -1, -1) if ky_desc else range(8)
        xs = range(7, -1, -1) if kx_desc else range(8)
        if kx_outer:
            return [(o, ky, kx) for kx in xs for ky in ys for o in range(32)]
        return [(o, ky, kx) for ky in ys for kx in xs for o in range(32)]

    plans = [
        ("taps (ky, kx) both descending, ky outer, a tap's 32 channels in one tile op", True,
         lambda: evaluate(tiles(taps(True, True), 32), term, shape)),
        ("taps ascending", False, lambda: evaluate(tiles(taps(False, False), 32), term, shape)),
        ("ky descending, kx ascending", False,
         lambda: evaluate(tiles(taps(True, False), 32), term, shape)),
        ("kx outer", False, lambda: evaluate(tiles(taps(True, True, True), 32), term, shape)),
        ("two tile ops of 16 channels", False,
         lambda: evaluate(tiles(taps(True, True), 16), term, shape)),
    ]  # fmt: skip
    return _search(
        "conv2 input gradient", "second_conv_input_grad", "aten.convolution_backward (input)",
        want, impls, plans, t0=t0,
    )  # fmt: skip


def _conv2_backward_probe(
    batch: int, seed: int, kind: str = "dense"
) -> tuple[np.ndarray, np.ndarray, torch.Tensor, torch.Tensor, list[str]]:
    """The second conv's weight and bias gradients (``aten.convolution_backward``) for an
    output gradient of ``kind`` (``_Probe.grad``), and the operands in the layout the plans
    read."""
    p = _Probe(torch.Generator().manual_seed(seed + 4))
    x = torch.relu(p.bf16((batch, 32, 11, 21), 1.0, cl=True))
    w = p.bf16((32, 32, 8, 8), 0.02, cl=True)  # only its shape is read
    grad = p.grad((batch, 32, 4, 14), 0.01, kind)
    (gw, gb), impls = _reference(
        lambda: torch.ops.aten.convolution_backward(
            grad, x, w, [32], [1, 1], [0, 0], [1, 1], False, [0, 0], 1, [False, True, True]
        )[1:]
    )
    G = np.ascontiguousarray(_np(grad).transpose(0, 2, 3, 1))  # [b, oh, ow, o]
    return G, _np(x), gw, gb, impls


def conv2_weight_grad(batch: int = BATCH, seed: int = 0) -> FamilyResult:
    """The second conv's weight gradient (``second_conv_weight_grad``):
    ``dW[o, c, kh, kw] = sum over (image, row, column) of dY[o, oh, ow] * x[c, oh + kh, ow + kw]``,
    K = batch x 4 x 14.

    Args:
        batch: probe images.
        seed: the probe's seed.
    """
    t0 = time.perf_counter()
    G, X, want, _, impls = _conv2_backward_probe(batch, seed)
    shape = (32, 32, 8, 8)

    def term(k: Hashable) -> np.ndarray:
        b, oh, ow = k
        return G[b, oh, ow][:, None, None, None] * X[b, None, :, oh : oh + 8, ow : ow + 8]

    nb = len(G)
    row = {(b, oh): [(b, oh, ow) for ow in range(14)] for b in range(nb) for oh in range(4)}
    carried = [s for b in range(nb) for oh in range(4) for s in tiles(row[b, oh], 14)]
    per_image = [("part", [s for oh in range(4) for s in tiles(row[b, oh], 14)]) for b in range(nb)]
    flat_image = [s for b in range(nb) for s in tiles(sum((row[b, oh] for oh in range(4)), []), 32)]
    plans = [
        ("accumulators carried across images, per (image, row) one tile op of 7 column pairs",
         True, lambda: evaluate(carried, term, shape)),
        ("zero then added per image", False, lambda: evaluate(per_image, term, shape)),
        ("an image's 56 positions in tile ops of 16 pairs", False,
         lambda: evaluate(flat_image, term, shape)),
        ("one running sum (image, row, column)", False,
         lambda: evaluate(running(sum(row.values(), [])), term, shape)),
    ]  # fmt: skip
    return _search(
        "conv2 weight gradient", "second_conv_weight_grad", "aten.convolution_backward (weight)",
        want, impls, plans, t0=t0,
    )  # fmt: skip


def conv2_bias_grad(batch: int = BATCH, seed: int = 0) -> FamilyResult:
    """The second conv's bias gradient (``second_conv_weight_grad``): ``db[o] = sum over (image,
    row, column) of dY[o, oh, ow]``, K = batch x 4 x 14; oneDNN computes it with the weight
    gradient.

    Args:
        batch: probe images.
        seed: the probe's seed.
    """
    t0 = time.perf_counter()
    G, _, _, want, impls = _conv2_backward_probe(batch, seed, "cancelling")
    Gp, _, _, want_pooled, _ = _conv2_backward_probe(batch, seed, "pooled")
    return _bias_search(
        "conv2 bias gradient", "second_conv_weight_grad", (G, want), (Gp, want_pooled), impls, t0
    )


# ---------------------------------------------------------------------------- linear layers
#: The network's fully connected layers: (in, out) of fc1 and fc2.
_LINEAR = ((448, 256), (256, 4))


def _chunked(n: int, per_op: int, descending: bool = False) -> list[Step]:
    ops = tiles(list(range(n)), per_op)
    return ops[::-1] if descending else ops


def _linear_plans(k: int) -> list[tuple[str, bool, Callable[[], list[Step]]]]:
    """The candidate orders of a reduction of length ``k`` (the linear kernels' list)."""
    return [
        ("ascending chunks of 32, one tile op each", True, lambda: _chunked(k, 32)),
        ("chunks of 16", False, lambda: _chunked(k, 16)),
        ("chunks of 8", False, lambda: _chunked(k, 8)),
        ("descending chunks of 32" if k > 32 else "descending chunks of 16", False,
         lambda: _chunked(k, 32 if k > 32 else 16, descending=True)),
        ("one running sum", False, lambda: running(range(k))),
    ]  # fmt: skip


def _linear_search(
    family: str,
    kernel: str,
    reference: str,
    cases: list[tuple[torch.Tensor, int, Term, tuple[int, ...], np.ndarray | None]],
    impls: list[str],
    t0: float,
) -> FamilyResult:
    """Both layers' cases (reference, K, term, shape, bias) against one list of candidates,
    mismatches added up; for the forward also 'the bias as the start value'."""
    labels = [(label, doc) for label, doc, _ in _linear_plans(max(c[1] for c in cases))]
    with_bias = cases[0][4] is not None
    if with_bias:
        labels.insert(len(labels) - 1, ("the bias as the start value", False))
    counts = [0] * len(labels)
    for want, k, term, shape, bias in cases:
        plans = [plan for _, _, plan in _linear_plans(k)]
        results = [evaluate(plan(), term, shape) for plan in plans]
        if with_bias:
            results = [r + bias for r in results]
            results.insert(len(results) - 1, evaluate(plans[0](), term, shape, start=bias))
        for i, r in enumerate(results):
            counts[i] += mismatches(want, r)
    candidates = [Candidate(label, doc, n) for (label, doc), n in zip(labels, counts, strict=True)]
    outputs = sum(c[0].numel() for c in cases)
    return FamilyResult(
        family, kernel, reference, impls, outputs, candidates, seconds=time.perf_counter() - t0
    )


def linear_forward(batch: int = BATCH, seed: int = 0, rounds: int = 16) -> FamilyResult:
    """Both fully connected layers' forward (``linear_fwd``): ``F.linear(x, W, b)`` (ATen's
    ``addmm``) of fc1 (448 -> 256, K = 448) and fc2 (256 -> 4, K = 256).

    Args:
        batch: probe rows.
        seed: the probe's seed.
        rounds: probes of ``batch`` rows, each with its own weights (the outputs that differ
            are rare: ~1 in 10,000).
    """
    t0 = time.perf_counter()
    p = _Probe(torch.Generator().manual_seed(seed + 5))
    cases, impls = [], []
    for _ in range(rounds):
        for k, n in _LINEAR:
            x, w, b = p.bf16((batch, k), 1.0), p.bf16((n, k), 0.05), p.bf16((n,), 0.1)
            want, used = _reference(lambda x=x, w=w, b=b: F.linear(x, w, b))
            X, Wt = _np(x), np.ascontiguousarray(_np(w).T)
            term = _outer(X.T, Wt)
            cases.append((want, k, term, (batch, n), _np(b)))
            impls += [i for i in used if i not in impls]
    return _linear_search("linear forward", "linear_fwd", "F.linear", cases, impls, t0)


def linear_weight_grad(batch: int = BATCH, seed: int = 0, rounds: int = 8) -> FamilyResult:
    """Both fully connected layers' weight gradient (``mm_tn``): ``g.t() @ x``, K = the batch.

    Args:
        batch: probe rows (the reduction: keep the paper's 32).
        seed: the probe's seed.
        rounds: probes of ``batch`` rows.
    """
    t0 = time.perf_counter()
    p = _Probe(torch.Generator().manual_seed(seed + 6))
    cases, impls = [], []
    for _ in range(rounds):
        for k, n in _LINEAR:
            x, g = p.bf16((batch, k), 1.0), p.bf16((batch, n), 0.01)
            want, used = _reference(lambda x=x, g=g: g.t().mm(x))
            cases.append((want, batch, _outer(_np(g), _np(x)), (n, k), None))
            impls += [i for i in used if i not in impls]
    return _linear_search("linear weight gradient", "mm_tn", "g.t().mm(x)", cases, impls, t0)


def linear_input_grad(batch: int = BATCH, seed: int = 0, rounds: int = 16) -> FamilyResult:
    """Both fully connected layers' input gradient (``mm_nn``): ``g @ W``, K = 256 (fc1) and
    4 (fc2).

    Args:
        batch: probe rows.
        seed: the probe's seed.
        rounds: probes of ``batch`` rows, each with its own weights.
    """
    t0 = time.perf_counter()
    p = _Probe(torch.Generator().manual_seed(seed + 7))
    cases, impls = [], []
    for _ in range(rounds):
        for k, n in _LINEAR:
            w, g = p.bf16((n, k), 0.05), p.bf16((batch, n), 0.01)
            want, used = _reference(lambda w=w, g=g: g.mm(w))
            G = np.ascontiguousarray(_np(g).T)
            cases.append((want, n, _outer(G, _np(w)), (batch, k), None))
            impls += [i for i in used if i not in impls]
    return _linear_search("linear input gradient", "mm_nn", "g.mm(W)", cases, impls, t0)


def _outer(a: np.ndarray, b: np.ndarray) -> Term:
    """The terms of ``a.T @ b`` over its reduction index j: ``outer(a[j], b[j])``."""
    return lambda j: a[j][:, None] * b[j][None, :]


#: Every family's search, in the network's order.
FAMILIES: dict[str, Callable[..., FamilyResult]] = {
    "conv1 forward": conv1_forward,
    "conv1 weight gradient": conv1_weight_grad,
    "conv1 bias gradient": conv1_bias_grad,
    "conv2 forward": conv2_forward,
    "conv2 input gradient": conv2_input_grad,
    "conv2 weight gradient": conv2_weight_grad,
    "conv2 bias gradient": conv2_bias_grad,
    "linear forward": linear_forward,
    "linear weight gradient": linear_weight_grad,
    "linear input gradient": linear_input_grad,
}


# ---------------------------------------------------------------------------- the command
def _onednn_version() -> str:
    found = re.search(r"(?:oneDNN|MKL-DNN) v([\d.]+)", torch.__config__.show())
    return found.group(1) if found else "?"


def describe(r: FamilyResult) -> str:
    """One line: whether the documented order matches, and each rejected order's mismatches."""
    doc = r.documented
    rejected = ", ".join(
        f"{c.label}: {c.mismatches}" + (" (not told apart here)" if c.mismatches == 0 else "")
        for c in r.candidates
        if not c.documented
    )
    if r.confirmed:
        head = f"OK       matches: {doc.label}"
    else:
        others = [c.label for c in r.matching]
        instead = f"; matches instead: {' / '.join(others)}" if others else "; no candidate matches"
        head = f"DIFFERS  documented ({doc.label}) differs in {doc.mismatches}{instead}"
    impl = ", ".join(r.onednn) or "implementation not logged"
    tail = (
        f"  [{r.kernel} vs {r.reference} = oneDNN {impl}; {r.outputs:,} outputs, {r.seconds:.1f} s]"
    )
    note = f"; {r.note}" if r.note else ""
    return f"{r.family:22s} {head} | rejected: {rejected}{note}{tail}"


def bench_orders(seed: int = 0, only: Sequence[str] = ()) -> bool:
    """Search each kernel family's order of sums and print one line per family.

    Args:
        seed: the probes' seed.
        only: family names to run (default: all of ``FAMILIES``).

    Raises:
        DqnRobotError: ``only`` names an unknown family.

    Returns:
        True when every documented order gave the reference's bits (or the search does not
        apply on this CPU), False when one differs: the kernel's self-check will then fail too
        (``dqnrobot bench verify``) and the training takes the plain operators.
    """
    unknown = [name for name in only if name not in FAMILIES]
    if unknown:
        raise DqnRobotError(f"unknown kernel families {unknown}; known: {', '.join(FAMILIES)}")
    print(f"torch {torch.__version__}, oneDNN {_onednn_version()}, 1 thread, seed {seed}")
    why = unavailable()
    if why:
        print(f"skipped: {why}")
        return True
    ok = True
    for name, search in FAMILIES.items():
        if only and name not in only:
            continue
        result = search(seed=seed)
        ok &= result.confirmed
        print(describe(result), flush=True)
    return ok
