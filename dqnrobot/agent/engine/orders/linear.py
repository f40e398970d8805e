"""The fully connected layers' families (linear_amx.cpp): the forward ``addmm`` and the two
gradient products of both layers."""

from __future__ import annotations

import time
from collections.abc import Callable, Sequence

import numpy as np
import torch
import torch.nn.functional as F

from dqnrobot.agent.engine.orders.arithmetic import Step, Term, evaluate, mismatches, running, tiles
from dqnrobot.agent.engine.orders.search import (
    BATCH,
    Candidate,
    FamilyResult,
    Probe,
    as_fp32,
    run_operator,
)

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
    operator: str,
    cases: Sequence[tuple[torch.Tensor, int, Term, tuple[int, ...], np.ndarray | None]],
    impls: list[str],
    t0: float,
) -> FamilyResult:
    """Both layers' cases (the operator's output, K, term, shape, bias) against one list of
    candidates,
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
        family, kernel, operator, impls, outputs, candidates, seconds=time.perf_counter() - t0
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
    p = Probe(torch.Generator().manual_seed(seed + 5))
    cases, impls = [], []
    for _ in range(rounds):
        for k, n in _LINEAR:
            x, w, b = p.bf16((batch, k), 1.0), p.bf16((n, k), 0.05), p.bf16((n,), 0.1)
            want, used = run_operator(lambda x=x, w=w, b=b: F.linear(x, w, b))
            X, Wt = as_fp32(x), np.ascontiguousarray(as_fp32(w).T)
            term = _outer(X.T, Wt)
            cases.append((want, k, term, (batch, n), as_fp32(b)))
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
    p = Probe(torch.Generator().manual_seed(seed + 6))
    cases, impls = [], []
    for _ in range(rounds):
        for k, n in _LINEAR:
            x, g = p.bf16((batch, k), 1.0), p.bf16((batch, n), 0.01)
            want, used = run_operator(lambda x=x, g=g: g.t().mm(x))
            cases.append((want, batch, _outer(as_fp32(g), as_fp32(x)), (n, k), None))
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
    p = Probe(torch.Generator().manual_seed(seed + 7))
    cases, impls = [], []
    for _ in range(rounds):
        for k, n in _LINEAR:
            w, g = p.bf16((n, k), 0.05), p.bf16((batch, n), 0.01)
            want, used = run_operator(lambda w=w, g=g: g.mm(w))
            G = np.ascontiguousarray(as_fp32(g).T)
            cases.append((want, n, _outer(G, as_fp32(w)), (batch, k), None))
            impls += [i for i in used if i not in impls]
    return _linear_search("linear input gradient", "mm_nn", "g.mm(W)", cases, impls, t0)


def _outer(a: np.ndarray, b: np.ndarray) -> Term:
    """The terms of ``a.T @ b`` over its reduction index j: ``outer(a[j], b[j])``."""
    return lambda j: a[j][:, None] * b[j][None, :]
