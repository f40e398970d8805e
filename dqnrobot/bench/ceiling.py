"""What an update computes and what this core computes at most, measured in the same run.

The update's FLOPs are counted from the network's shapes (:func:`update_flops`): the *nominal*
count of a dense update. It is not what every engine does: the fp32 CPU engine's layer gradients
(``pooled_grads``, agent/engine/csrc/pooled_grads.cpp) compute only where the 2x2 max-pool and the
ReLU pass a gradient, at most a quarter of the convolutions' output gradients, and the bf16 engine
multiplies bf16 on AMX tiles. The yardstick an achieved rate is held against is measured, not
assumed from a nominal clock (the clock moves with the load of a shared machine): the best
GFLOP/s of a large single-thread fp32 GEMM (``torch.mm``), run by the bench beside the updates
(:func:`gemm_ceiling`). A share of it above 100 % is printed with its reason
(:func:`above_ceiling_reason`).
"""

from __future__ import annotations

import time
from dataclasses import asdict, dataclass
from typing import Any

import torch

#: The paper's network, as the yardstick builds it: a state of 2 frames of 30 x 50, conv 32@8x8
#: (valid) -> 2x2 max-pool -> conv 32@8x8 -> 2x2 max-pool -> fc 448 -> 256 -> fc 256 -> 4.
STATE_SHAPE = (2, 30, 50)
CHANNELS, KERNEL, POOL, HIDDEN, ACTIONS = 32, 8, 2, 256, 4
#: The GEMM of the ceiling: square fp32 matrices of this size (2 n^3 FLOPs, ~2.1 GFLOP), large
#: enough for the BLAS kernel to run at its rate, small enough for a few repetitions in a second.
GEMM_N = 1024
GEMM_REPS = 5


def layer_macs(state_shape: tuple[int, int, int] = STATE_SHAPE) -> dict[str, int]:
    """Multiply-adds of each weighted layer's forward for one state, from the network's shapes
    (conv1 23 x 43 outputs of 2 x 8 x 8 inputs each, conv2 4 x 14 of 32 x 8 x 8, fc1, fc2)."""
    c, h, w = state_shape
    macs = {}
    h, w = h - KERNEL + 1, w - KERNEL + 1
    macs["conv1"] = CHANNELS * h * w * c * KERNEL * KERNEL
    h, w = h // POOL - KERNEL + 1, w // POOL - KERNEL + 1
    macs["conv2"] = CHANNELS * h * w * CHANNELS * KERNEL * KERNEL
    flat = CHANNELS * (h // POOL) * (w // POOL)
    macs["fc1"] = flat * HIDDEN
    macs["fc2"] = HIDDEN * ACTIONS
    return macs


def update_flops(batch_size: int, target_forwards: float) -> float:
    """The nominal FLOPs of one DQN update of the paper's network, counted as a dense update
    does them, 2 per multiply-add of its conv and linear layers (F = the sum of
    :func:`layer_macs`, ~7.84 M multiply-adds per state):

    - the online network's forward of the ``batch_size`` states: F each;
    - its backward: every layer's weight gradient (F) and every layer's input gradient but
      conv1's (its input is the observation, which needs none): 2F - conv1 each;
    - the target network's forwards: ``target_forwards`` states. Without a target-value cache
      that is the minibatch's next states (``batch_size``); with one, what its fills and misses
      forwarded per update (the bench's ``target_forwards_per_update``, ~20 in the paper's run).

    Biases, ReLUs, pooling, the loss and RMSProp (a few FLOPs for each of ~0.19 M parameters) are
    left out, under 1 % of the total; so is Double DQN's online forward of the next states (the
    paper's config has none). At a batch of 32: 1.75 GFLOP with 32 target states, 1.56 with 20.
    An engine that skips the zero gradients (``pooled_grads``) computes fewer.
    """
    macs = layer_macs()
    forward = sum(macs.values())
    online = batch_size * (forward + 2 * forward - macs["conv1"])
    return 2.0 * (online + target_forwards * forward)


@dataclass(frozen=True)
class Ceiling:
    """One measurement of the single-thread fp32 GEMM ceiling.

    Attributes:
        gflops: the best repetition's rate, 2 n^3 FLOPs over its CPU seconds.
        wall_gflops: the same over wall seconds (lower when the core was shared).
        n: the matrices' size.
        reps: timed repetitions (after one warm-up).
        threads: torch threads it ran with.
    """

    gflops: float
    wall_gflops: float
    n: int
    reps: int
    threads: int

    def as_dict(self) -> dict[str, Any]:
        """The fields, for the bench's JSON."""
        return asdict(self)


def gemm_ceiling(n: int = GEMM_N, reps: int = GEMM_REPS) -> Ceiling:
    """The best rate of ``torch.mm`` on two n x n fp32 matrices with the current torch thread
    count, over ``reps`` repetitions after a warm-up: what this core computes at most in fp32,
    measured now (the bench calls it with one thread, before and after the updates).

    Args:
        n: the matrices' size.
        reps: timed repetitions.
    """
    g = torch.Generator().manual_seed(0)
    a, b = torch.randn(n, n, generator=g), torch.randn(n, n, generator=g)
    out = torch.empty(n, n)
    torch.mm(a, b, out=out)  # warm-up: the BLAS kernel's buffers, the pages of ``out``
    best_cpu = best_wall = float("inf")
    for _ in range(max(1, reps)):
        c0, w0 = time.process_time(), time.perf_counter()
        torch.mm(a, b, out=out)
        best_cpu = min(best_cpu, time.process_time() - c0)
        best_wall = min(best_wall, time.perf_counter() - w0)
    flop = 2.0 * n**3
    return Ceiling(
        gflops=flop / max(best_cpu, 1e-9) / 1e9,
        wall_gflops=flop / max(best_wall, 1e-9) / 1e9,
        n=n,
        reps=max(1, reps),
        threads=torch.get_num_threads(),
    )


def above_ceiling_reason(engine: dict[str, Any] | None) -> str:
    """Why an engine's nominal GFLOP/s can pass the measured fp32 GEMM ceiling.

    Args:
        engine: the engine's ``describe()`` (name, kernels), or None.

    Returns:
        The reason the bench prints beside a share above 100 %.
    """
    engine = engine or {}
    if engine.get("name") == "cpu-bf16":
        return (
            "its products are bf16 (on AMX tiles where the CPU has them), which an fp32 GEMM "
            "does not bound"
        )
    if "pooled_grads" in (engine.get("kernels") or []):
        return (
            "the count is nominal: pooled_grads computes the layer gradients only where the "
            "pool and the ReLU pass one, at most a quarter of the dense work"
        )
    return (
        "unexplained: the ceiling was measured at a busier moment than the update, or the "
        "count is wrong"
    )


def ceiling_share(gflops: float | None, ceiling: float | None) -> float | None:
    """``gflops`` over ``ceiling``, None where either is missing."""
    if not gflops or not ceiling:
        return None
    return gflops / ceiling
