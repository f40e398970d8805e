"""`dqnrobot bench orders`: find, by experiment, the order in which oneDNN sums each product the AMX
kernels replace, so that a torch upgrade that changes it is seen (docs/choices/speed.md). A tool
for maintaining the kernels beside it (``agent/engine/csrc/*_amx.cpp``), not a benchmark.

The AMX kernels give oneDNN's bits because they sum in the order of particular oneDNN kernels.
bf16 x bf16 products are exact in fp32, so only the order and grouping of the fp32 additions
decides the bits. Each family's search (one per kernel family: first_conv.py, second_conv.py,
linear.py):

1. runs the PyTorch operator the kernel replaces: bf16 operands, the oneDNN path of this CPU,
   one thread, on a random probe batch at the network's shapes, and records which oneDNN
   implementation ran (``ONEDNN_VERBOSE``; search.py); its output is what the kernel must give;
2. recomputes it in plain numpy float32 arithmetic for each candidate order of a short list
   (arithmetic.py, which also models one tile op): the documented one, the rejected ones that
   speed.md names, a plain running sum;
3. counts, per candidate, the outputs whose bf16 bits differ from the operator's.

The reductions keep their real length (K decides the order); only the batch is a probe's.
"""

from __future__ import annotations

import re
from collections.abc import Callable, Sequence

import torch

from dqnrobot.agent.engine.orders.arithmetic import evaluate, mismatches, running, tiles
from dqnrobot.agent.engine.orders.first_conv import (
    conv1_bias_grad,
    conv1_forward,
    conv1_weight_grad,
)
from dqnrobot.agent.engine.orders.linear import (
    linear_forward,
    linear_input_grad,
    linear_weight_grad,
)
from dqnrobot.agent.engine.orders.search import Candidate, FamilyResult, unavailable
from dqnrobot.agent.engine.orders.second_conv import (
    conv2_bias_grad,
    conv2_forward,
    conv2_input_grad,
    conv2_weight_grad,
)
from dqnrobot.errors import DqnRobotError

__all__ = [
    "FAMILIES",
    "Candidate",
    "FamilyResult",
    "bench_orders",
    "describe",
    "evaluate",
    "mismatches",
    "running",
    "tiles",
    "unavailable",
]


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
        f"  [{r.kernel} vs {r.operator} = oneDNN {impl}; {r.outputs:,} outputs, {r.seconds:.1f} s]"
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
        True when every documented order gave the operator's bits (or the search does not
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
