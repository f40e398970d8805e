"""The arithmetic the searches model: one AMX tile op, and plans (orders of the sums) over
the products of a reduction, computed in plain numpy float32.

The arithmetic of one AMX tile op (``TDPBF16PS``): Intel's pseudo-code keeps one fp32 sum per
bf16 lane and adds the two lanes at the end, and that is what this CPU computes (measured against
the instruction's fp32 accumulators when this was written; the searches confirm it, as the
documented orders match on every output under this model and a plain running sum matches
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
"""

from __future__ import annotations

from collections.abc import Callable, Hashable, Iterable, Sequence
from typing import Any

import numpy as np
import torch

Step = tuple[str, Any]
#: term id -> its products; a family's ids are its own hashable keys (a tap, an index, ...)
Term = Callable[[Any], np.ndarray]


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


def mismatches(want: torch.Tensor, fp32: np.ndarray) -> int:
    """Outputs where ``fp32`` rounded to bf16 (nearest even, as the kernels and oneDNN round)
    differs in any bit from the bf16 ``want`` (the operator's output)."""
    mine = torch.from_numpy(np.ascontiguousarray(fp32)).to(torch.bfloat16)
    want = want.contiguous()
    if mine.shape != want.shape:
        raise ValueError(f"shapes differ: {tuple(mine.shape)} vs {tuple(want.shape)}")
    return int((mine.view(torch.int16) != want.view(torch.int16)).sum())
